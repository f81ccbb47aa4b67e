"""The Appendix's 3D UNet: parameter count, shapes, resolution handling, gradients."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.config import EncoderConfig, paper_config, tiny_config
from dnact_rl.modules import voxel_unet3d
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D, conv3d, conv_transpose3d, count_parameters

PAPER_PARAMETERS = 4.72e6


def test_paper_preset_has_paper_parameter_count():
    n = count_parameters(VoxelUNet3D(paper_config().encoder))
    assert abs(n - PAPER_PARAMETERS) / PAPER_PARAMETERS < 0.03
    assert n == 4_720_464  # 3×3×3 convs with bias + BatchNorm affine, 1×1×1 conv_out


def test_paper_preset_maps_100_cubed_voxels_to_64_channels_with_paper_level_sizes():
    torch.manual_seed(0)
    net = VoxelUNet3D(paper_config().encoder).eval()
    sizes = {}
    for name in ("conv0", "conv2", "conv4", "conv6", "conv8", "conv10", "conv13", "conv19"):
        getattr(net, name).register_forward_hook(lambda m, i, o, name=name: sizes.__setitem__(name, tuple(o.shape[1:])))
    with torch.no_grad():
        out = net(torch.randn(1, 10, 100, 100, 100))
    assert out.shape == (1, 64, 100, 100, 100)
    assert sizes == {"conv0": (8, 100, 100, 100), "conv2": (16, 50, 50, 50), "conv4": (32, 25, 25, 25),
                     "conv6": (64, 13, 13, 13), "conv8": (128, 7, 7, 7), "conv10": (256, 7, 7, 7),
                     "conv13": (64, 13, 13, 13), "conv19": (8, 100, 100, 100)}
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("shape", [(7, 7, 7), (13, 13, 13), (25, 24, 23), (33, 20, 18)])
def test_any_resolution_keeps_its_spatial_shape(shape):
    net = VoxelUNet3D(tiny_config().encoder)
    out = net(torch.randn(2, 10, *shape))
    assert out.shape == (2, tiny_config().encoder.out_channels, *shape)


def test_gradients_reach_every_layer():
    net = VoxelUNet3D(EncoderConfig(widths=(2, 2, 4, 4, 8, 8), out_channels=3))
    net(torch.randn(2, 10, 12, 12, 12)).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing


def test_skip_connections_carry_fine_detail():
    """Changing one input voxel changes the output there more than far away (the 100³-level skip)."""
    torch.manual_seed(0)
    net = VoxelUNet3D(EncoderConfig(widths=(4, 4, 8, 8, 16, 16), out_channels=4)).eval()
    x = torch.randn(1, 10, 16, 16, 16)
    y = x.clone()
    y[0, :, 3, 3, 3] += 5.0
    with torch.no_grad():
        d = (net(y) - net(x)).abs().sum(1)[0]
    assert d[3, 3, 3] > 0 and d[3, 3, 3] > d[12, 12, 12]


def test_wrong_input_channels_raise():
    with pytest.raises(ValueError, match=r"expected voxels of shape \(B, 10, X, Y, Z\)"):
        VoxelUNet3D(tiny_config().encoder)(torch.randn(1, 9, 8, 8, 8))


def test_single_bottleneck_voxel_in_training_raises_clear_error():
    with pytest.raises(ValueError, match="resolution > 16"):
        VoxelUNet3D(tiny_config().encoder).train()(torch.randn(1, 10, 16, 16, 16))


def test_onednn_fast_path_matches_nn_conv3d_values_and_gradients():
    torch.manual_seed(0)
    conv = torch.nn.Conv3d(4, 8, 3, stride=2, padding=1)
    x = torch.randn(1, 4, 15, 16, 17, requires_grad=True)  # 1·4·15·16 ≤ limit: the oneDNN path
    fast = conv3d(conv, x)
    gx_fast, gw_fast = torch.autograd.grad(fast.square().sum(), (x, conv.weight))
    ref = conv(x)
    gx_ref, gw_ref = torch.autograd.grad(ref.square().sum(), (x, conv.weight))
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(gx_fast, gx_ref, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(gw_fast, gw_ref, atol=1e-3, rtol=1e-4)


@pytest.mark.skipif(not voxel_unet3d.ONEDNN_TRANSPOSED_AVAILABLE, reason="this torch build has no oneDNN transposed convolution")
@pytest.mark.parametrize("size", [(16, 16, 16), (17, 16, 31)])
def test_onednn_transposed_path_matches_nn_conv_transpose3d(size, monkeypatch):
    """Without autograd a large batch-1 transposed conv runs through oneDNN (odd output sizes: the output padding the
    skip's size asks for); with autograd, or below the size where it pays, through PyTorch."""
    torch.manual_seed(0)
    conv = torch.nn.ConvTranspose3d(16, 8, 3, stride=2, padding=1)
    x = torch.randn(1, 16, *size)
    out_size = tuple(2 * n - (n % 2) for n in size)  # the skip's size: 2n for even, 2n − 1 for odd parents
    calls = []
    real = torch.ops.mkldnn._convolution_transpose_pointwise
    monkeypatch.setattr(torch.ops.mkldnn, "_convolution_transpose_pointwise", lambda *a: calls.append(1) or real(*a))
    with torch.no_grad():
        fast = conv_transpose3d(conv, x, out_size)
        reference = conv(x, output_size=out_size)
        conv_transpose3d(conv, torch.randn(1, 16, 8, 8, 8))  # below ONEDNN_TRANSPOSED_MIN_VOXELS: PyTorch
    assert len(calls) == 1 and fast.shape == reference.shape == (1, 8, *out_size)
    torch.testing.assert_close(fast, reference, atol=1e-5, rtol=1e-4)
    x.requires_grad_(True)
    conv_transpose3d(conv, x, out_size).sum().backward()  # autograd: PyTorch's op, which has a backward
    assert len(calls) == 1 and x.grad is not None


def test_eval_forward_without_autograd_matches_the_autograd_forward():
    """The frozen encoder (eval, no grad: the actor, the v_s cache) takes the oneDNN transposed convs at 32³; its output
    is the autograd forward's up to rounding."""
    torch.manual_seed(0)
    encoder = VoxelUNet3D(tiny_config().encoder).eval()
    x = torch.rand(1, 10, 32, 32, 32)
    with torch.no_grad():
        fast = encoder(x)
    torch.testing.assert_close(fast, encoder(x).detach(), atol=1e-5, rtol=1e-4)


def _with_running_statistics(encoder: VoxelUNet3D, seed: int = 0) -> VoxelUNet3D:
    """Non-trivial BatchNorm statistics and affine parameters (a fresh BatchNorm folds to the identity)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in encoder.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
                m.running_var.copy_(0.5 + 1.5 * torch.rand(m.num_features, generator=g))
                m.weight.copy_(0.5 + torch.rand(m.num_features, generator=g))
                m.bias.copy_(0.4 * torch.rand(m.num_features, generator=g) - 0.2)
    return encoder.eval()


@pytest.mark.skipif(not voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE, reason="this torch build has no oneDNN fused convs")
@pytest.mark.parametrize("shape", [(1, 32, 32, 32), (2, 17, 17, 17), (1, 20, 13, 9)])
def test_folded_encoder_computes_the_eval_encoder(shape):
    """FoldedUNet3D = the eval-mode encoder up to float32 rounding, at odd sizes too (the transposed convs' output
    padding), from channel-first or channels-last input; its output is channels-last; it holds no parameters."""
    torch.manual_seed(0)
    encoder = _with_running_statistics(VoxelUNet3D(tiny_config().encoder))
    folded = voxel_unet3d.FoldedUNet3D(encoder)
    x = torch.rand(shape[0], 10, *shape[1:])
    with torch.no_grad():
        reference = encoder(x)
    for inp in (x, x.contiguous(memory_format=torch.channels_last_3d)):
        out = folded(inp)
        assert out.shape == reference.shape and out.is_contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(out, reference, atol=1e-5, rtol=1e-4)
    assert list(folded.parameters()) == [] and folded.state_dict() == {}


@pytest.mark.skipif(not voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE, reason="this torch build has no oneDNN fused convs")
@pytest.mark.parametrize("shape", [(1, 32, 32, 32), (2, 17, 13, 9)])
def test_folded_encoder_in_bfloat16_is_the_eval_encoder_to_bf16_rounding(shape):
    """FoldedUNet3D(dtype=bfloat16) (train.encoder_precision): float32 in, float32 channels-last out, its weights in
    bfloat16; the eval encoder's output to bf16's rounding through 17 layers (< 2 % relative, per channel and whole)."""
    torch.manual_seed(0)
    encoder = _with_running_statistics(VoxelUNet3D(tiny_config().encoder))
    folded = voxel_unet3d.FoldedUNet3D(encoder, torch.bfloat16)
    x = torch.rand(shape[0], 10, *shape[1:]).contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        reference = encoder(x)
    out = folded(x)
    assert out.dtype == torch.float32 and out.shape == reference.shape
    assert out.is_contiguous(memory_format=torch.channels_last_3d)
    assert {b.dtype for b in folded.buffers()} == {torch.bfloat16}
    error = (out - reference).norm() / reference.norm()
    assert 0 < error < 0.02  # not float32's result: the arithmetic did change
    per_channel = (out - reference).square().sum((0, 2, 3, 4)).sqrt() / reference.square().sum((0, 2, 3, 4)).sqrt()
    assert per_channel.max() < 0.05
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        voxel_unet3d.FoldedUNet3D(encoder, torch.float16)


@pytest.mark.skipif(not voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE, reason="this torch build has no oneDNN fused convs")
def test_folded_encoder_refuses_what_it_cannot_run():
    folded = voxel_unet3d.FoldedUNet3D(VoxelUNet3D(tiny_config().encoder).eval())
    with pytest.raises(ValueError, match="float32 CPU"):
        folded(torch.rand(1, 10, 8, 8, 8, dtype=torch.float64))
    with pytest.raises(ValueError, match="expected voxels"):
        folded(torch.rand(1, 9, 8, 8, 8))
    with pytest.raises(TypeError, match="VoxelUNet3D"):
        voxel_unet3d.FoldedUNet3D(torch.nn.Conv3d(10, 4, 1))
