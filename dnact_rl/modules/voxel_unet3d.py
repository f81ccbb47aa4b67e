"""The 3D UNet voxel encoder of the paper's Appendix ("3D Encoder"): voxels → volume feature v.

Layer by layer, with the paper preset (widths ``w = (8, 16, 32, 64, 128, 256)``) and a
100³ input; every ``convN`` is Conv3d (3×3×3) → BatchNorm3d → LeakyReLU:

==========  ==================================  ===================
layer       operation                           output
==========  ==================================  ===================
conv0       conv 10 → w0, stride 1              100³ × 8
conv1/2     conv w0 → w1 stride 2; w1 → w1       50³ × 16
conv3/4     conv w1 → w2 stride 2; w2 → w2       25³ × 32
conv5/6     conv w2 → w3 stride 2; w3 → w3       13³ × 64
conv7/8     conv w3 → w4 stride 2; w4 → w4        7³ × 128
conv9/10    conv w4 → w5; w5 → w5 (stride 1)      7³ × 256
conv11      conv w5 → w4 (stride 1), + conv8      7³ × 128
conv13      transposed conv w4 → w3, + conv6     13³ × 64
conv15      transposed conv w3 → w2, + conv4     25³ × 32
conv17      transposed conv w2 → w1, + conv2     50³ × 16
conv19      transposed conv w1 → w0, + conv0    100³ × 8
conv_out    1×1×1 conv w0 → out_channels        100³ × 64
==========  ==================================  ===================

Skips are additive, as in the pseudo-code. ``conv_out`` is a plain 1×1×1 projection (no
norm or activation, so the volume feature is unbounded); with it the paper preset has
4,720,464 parameters, the paper's "4.72M". The numbering (no conv12/14/16/18) is the
paper's. The transposed convs are given the skip's spatial size as ``output_size``, so any
resolution works (odd sizes: 100 → 50 → 25 → 13 → 7 and back).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from dnact_rl.config import EncoderConfig


#: PyTorch sends a batch-1 CPU conv with ``N·C·X·Y`` at most this to its im2col path (a
#: heuristic made for 2-D convs); for the tiny preset's 3-D convs that path measured ~4×
#: slower than oneDNN here (encoder forward at 32³: 19 ms vs 5 ms, quiet machine), so
#: :func:`conv3d` calls oneDNN directly for those inputs (same maths, autograd supported).
NATIVE_CONV_LIMIT = 20480


def _native_kernel_input(conv: nn.Conv3d | nn.ConvTranspose3d, x: Tensor) -> bool:
    """Whether PyTorch would run ``conv(x)`` through its native CPU kernel although oneDNN is there: a small batch-1
    float32 CPU input (:data:`NATIVE_CONV_LIMIT`) of a zero-padded conv, with oneDNN enabled."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and conv.weight.dtype == torch.float32
            and conv.padding_mode == "zeros" and isinstance(conv.padding, tuple) and x.dim() == 5
            and x.shape[0] * x.shape[1] * x.shape[2] * x.shape[3] <= NATIVE_CONV_LIMIT
            and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled)


def conv3d(conv: nn.Conv3d, x: Tensor) -> Tensor:
    """``conv(x)``, through oneDNN for small batch-1 float32 CPU inputs (see :data:`NATIVE_CONV_LIMIT`)."""
    if _native_kernel_input(conv, x) and hasattr(torch, "mkldnn_convolution"):
        return torch.mkldnn_convolution(x.contiguous(), conv.weight, conv.bias, list(conv.padding), list(conv.stride),
                                        list(conv.dilation), conv.groups)
    return conv(x)


#: the smallest spatial size (voxels of one channel) at which oneDNN's transposed convolution beats PyTorch's native
#: kernel for the batch-1 inputs the heuristic above sends there (measured here at 32³: 16³ inputs 4.8 vs 3.2 ms a
#: block, 8³ equal, 4³ and below slower through oneDNN's fixed cost)
ONEDNN_TRANSPOSED_MIN_VOXELS = 4096


def _has_mkldnn_op(name: str) -> bool:
    try:
        getattr(torch.ops.mkldnn, name)
    except (AttributeError, RuntimeError):
        return False
    return True


#: whether this torch build has oneDNN's transposed convolution op (x86 builds do)
ONEDNN_TRANSPOSED_AVAILABLE = _has_mkldnn_op("_convolution_transpose_pointwise")


def _output_padding(x: Tensor, output_size: Sequence[int], kernel: Sequence[int], stride: Sequence[int],
                    padding: Sequence[int], dilation: Sequence[int]) -> list[int] | None:
    """The output padding that gives a transposed conv of ``x`` the spatial ``output_size``, or ``None`` where
    ConvTranspose3d would refuse that size."""
    natural = [(n - 1) * s - 2 * p + d * (k - 1) + 1 for n, k, s, p, d in zip(x.shape[2:], kernel, stride, padding, dilation)]
    extra = [int(o) - n for o, n in zip(list(output_size)[-3:], natural)]
    return extra if all(0 <= e < max(s, d) for e, s, d in zip(extra, stride, dilation)) else None


def conv_transpose3d(conv: nn.ConvTranspose3d, x: Tensor, output_size: tuple[int, ...] | None = None) -> Tensor:
    """``conv(x, output_size)``, through oneDNN for the inputs PyTorch would send to its native kernel (batch-1 float32
    CPU, :data:`NATIVE_CONV_LIMIT`) when they are large enough to pay (:data:`ONEDNN_TRANSPOSED_MIN_VOXELS`) and no
    gradient is needed (oneDNN's op has no backward): the frozen encoder's forward in the actor and the v_s cache."""
    if (ONEDNN_TRANSPOSED_AVAILABLE and not torch.is_grad_enabled() and _native_kernel_input(conv, x)
            and x.shape[2:].numel() >= ONEDNN_TRANSPOSED_MIN_VOXELS):
        s, p, d = conv.stride, conv.padding, conv.dilation
        extra = (list(conv.output_padding) if output_size is None
                 else _output_padding(x, output_size, conv.kernel_size, s, p, d))
        if extra is not None:  # what nn.ConvTranspose3d accepts
            return torch.ops.mkldnn._convolution_transpose_pointwise(x.contiguous(), conv.weight, conv.bias, list(p), extra,
                                                                      list(s), list(d), conv.groups, "none", [], "")
    return conv(x, output_size=output_size)


class ConvBlock3d(nn.Module):
    """Conv3d (or ConvTranspose3d) → BatchNorm3d → LeakyReLU. (B, C_in, X, Y, Z) → (B, C_out, X', Y', Z')."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, transposed: bool = False, negative_slope: float = 0.01) -> None:
        super().__init__()
        cls = nn.ConvTranspose3d if transposed else nn.Conv3d
        self.transposed = transposed
        self.conv = cls(in_channels, out_channels, kernel_size=3, stride=stride, padding=1)
        self.norm = nn.BatchNorm3d(out_channels)
        self.act = nn.LeakyReLU(negative_slope)

    def forward(self, x: Tensor, output_size: tuple[int, ...] | None = None) -> Tensor:
        if self.transposed:
            x = conv_transpose3d(self.conv, x, output_size)
        else:
            x = conv3d(self.conv, x)
        return self.act(self.norm(x))


def _unet_body(block, voxels: Tensor, check=None) -> Tensor:
    """The UNet's wiring (the table above) up to ``conv_out``: ``block(name, x[, output_size])`` runs one ``convN``
    (a module's block or a folded one); ``check(conv6, voxels)``, when given, before the 1/16 level."""
    conv0 = block("conv0", voxels)
    conv2 = block("conv2", block("conv1", conv0))
    conv4 = block("conv4", block("conv3", conv2))
    conv6 = block("conv6", block("conv5", conv4))
    if check is not None:
        check(conv6, voxels)
    conv8 = block("conv8", block("conv7", conv6))
    x = block("conv10", block("conv9", conv8))
    x = conv8 + block("conv11", x)
    x = conv6 + block("conv13", x, conv6.shape[2:])
    x = conv4 + block("conv15", x, conv4.shape[2:])
    x = conv2 + block("conv17", x, conv2.shape[2:])
    return conv0 + block("conv19", x, conv0.shape[2:])


class VoxelUNet3D(nn.Module):
    """3D UNet voxel encoder (paper Appendix): (B, 10, R, R, R) voxels → (B, out_channels, R, R, R).

    ``R`` may be any size ≥ 1 (the paper uses 100, the tiny preset 32); the three spatial
    sizes need not be equal. Output channels ``cfg.out_channels`` (paper: 64) form the
    volume feature ``v`` from which :func:`dnact_rl.modules.nerf.sample_volume` reads
    ``v_x``.
    """

    def __init__(self, cfg: EncoderConfig, in_channels: int = 10) -> None:
        super().__init__()
        if not isinstance(cfg, EncoderConfig):
            raise TypeError(f"expected an EncoderConfig, got {type(cfg).__name__}")
        if in_channels <= 0:
            raise ValueError(f"expected in_channels > 0, got {in_channels}")
        w0, w1, w2, w3, w4, w5 = cfg.widths
        s = cfg.negative_slope
        self.in_channels = in_channels
        self.out_channels = cfg.out_channels
        self.conv0 = ConvBlock3d(in_channels, w0, negative_slope=s)
        self.conv1 = ConvBlock3d(w0, w1, stride=2, negative_slope=s)
        self.conv2 = ConvBlock3d(w1, w1, negative_slope=s)
        self.conv3 = ConvBlock3d(w1, w2, stride=2, negative_slope=s)
        self.conv4 = ConvBlock3d(w2, w2, negative_slope=s)
        self.conv5 = ConvBlock3d(w2, w3, stride=2, negative_slope=s)
        self.conv6 = ConvBlock3d(w3, w3, negative_slope=s)
        self.conv7 = ConvBlock3d(w3, w4, stride=2, negative_slope=s)
        self.conv8 = ConvBlock3d(w4, w4, negative_slope=s)
        self.conv9 = ConvBlock3d(w4, w5, negative_slope=s)
        self.conv10 = ConvBlock3d(w5, w5, negative_slope=s)
        self.conv11 = ConvBlock3d(w5, w4, negative_slope=s)
        self.conv13 = ConvBlock3d(w4, w3, stride=2, transposed=True, negative_slope=s)
        self.conv15 = ConvBlock3d(w3, w2, stride=2, transposed=True, negative_slope=s)
        self.conv17 = ConvBlock3d(w2, w1, stride=2, transposed=True, negative_slope=s)
        self.conv19 = ConvBlock3d(w1, w0, stride=2, transposed=True, negative_slope=s)
        self.conv_out = nn.Conv3d(w0, cfg.out_channels, kernel_size=1)

    def _block(self, name: str, x: Tensor, output_size: Sequence[int] | None = None) -> Tensor:
        block = getattr(self, name)
        return block(x) if output_size is None else block(x, output_size=output_size)

    @staticmethod
    def _check_bottleneck(conv6: Tensor, voxels: Tensor) -> None:
        if conv6.shape[0] * math.prod((n + 1) // 2 for n in conv6.shape[2:]) == 1:
            raise ValueError(f"voxels of shape {tuple(voxels.shape)} leave one value per channel at the 1/16 level, which "
                             "BatchNorm cannot normalise in training: use a batch > 1 or a resolution > 16")

    def forward(self, voxels: Tensor) -> Tensor:
        """voxels (B, C_in, X, Y, Z) → volume feature (B, out_channels, X, Y, Z)."""
        if voxels.dim() != 5 or voxels.shape[1] != self.in_channels:
            raise ValueError(f"expected voxels of shape (B, {self.in_channels}, X, Y, Z), got {tuple(voxels.shape)}")
        x = _unet_body(self._block, voxels, self._check_bottleneck if self.training else None)
        return self.conv_out(x)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable + frozen parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in module.parameters())


#: whether this torch build has oneDNN's fused convolution ops (x86 builds do)
ONEDNN_POINTWISE_AVAILABLE = ONEDNN_TRANSPOSED_AVAILABLE and _has_mkldnn_op("_convolution_pointwise")


class FoldedUNet3D(nn.Module):
    """The frozen encoder's inference form: a :class:`VoxelUNet3D` in eval mode with every BatchNorm folded into its
    conv's weight and bias (once, when built) and every block one oneDNN op with its LeakyReLU fused, in
    ``torch.channels_last_3d`` memory. The same function as ``unet.eval()`` up to float32 rounding; no autograd (the
    weights are buffers, the ops have no backward), CPU only (:data:`ONEDNN_POINTWISE_AVAILABLE`).

    ``dtype``: the arithmetic of the folded weights and every block (``torch.float32``, or ``torch.bfloat16``:
    oneDNN's bf16 convolutions, ~1.4× faster where the CPU has avx512_bf16, ~0.4 % relative error in the output);
    input and output stay float32 either way.

    Where the actor's ~19 ms went (the 32³ encoder 8–10 ms of it): per block a conv, a BatchNorm pass and a LeakyReLU
    pass over the whole volume, and the first conv's 10-channel channel-first input at half oneDNN's channels-last
    rate; the folding itself costs nothing per call, unlike folding inside the forward.

    Forward: ``voxels (B, C_in, X, Y, Z)`` (channels-last memory is fastest: :func:`dnact_rl.data.voxelize.voxelize`
    with ``channels_last=True``) ``→ (B, out_channels, X, Y, Z)`` in channels-last memory.
    """

    _BLOCKS = ("conv0", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "conv7", "conv8", "conv9", "conv10",
               "conv11", "conv13", "conv15", "conv17", "conv19")

    def __init__(self, unet: VoxelUNet3D, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if not isinstance(unet, VoxelUNet3D):
            raise TypeError(f"expected a VoxelUNet3D, got {type(unet).__name__}")
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"FoldedUNet3D runs in float32 or bfloat16, got {dtype}")
        self.in_channels, self.out_channels, self.dtype = unet.in_channels, unet.out_channels, dtype
        # per block: transposed, kernel, stride, padding, dilation, groups, output padding, LeakyReLU slope
        self.blocks: dict[str, tuple] = {}
        with torch.no_grad():
            for name in self._BLOCKS:
                block: ConvBlock3d = getattr(unet, name)
                norm = block.norm
                scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
                axis = 1 if block.transposed else 0  # ConvTranspose3d weights are (C_in, C_out, k, k, k)
                shape = [1] * block.conv.weight.dim()
                shape[axis] = -1
                bias = block.conv.bias if block.conv.bias is not None else torch.zeros_like(norm.running_mean)
                weight = (block.conv.weight * scale.reshape(shape)).to(dtype).contiguous()  # folded in float32, then cast
                self.register_buffer(f"{name}_weight", weight, persistent=False)
                self.register_buffer(f"{name}_bias", ((bias - norm.running_mean) * scale + norm.bias).to(dtype), persistent=False)
                c = block.conv
                self.blocks[name] = (block.transposed, list(c.kernel_size), list(c.stride), list(c.padding), list(c.dilation),
                                     c.groups, list(getattr(c, "output_padding", (0, 0, 0))), float(block.act.negative_slope))
            self.register_buffer("out_weight", unet.conv_out.weight.detach().to(dtype, copy=True), persistent=False)
            self.register_buffer("out_bias", unet.conv_out.bias.detach().to(dtype, copy=True), persistent=False)

    def _block(self, name: str, x: Tensor, output_size: Sequence[int] | None = None) -> Tensor:
        transposed, kernel, stride, padding, dilation, groups, output_padding, slope = self.blocks[name]
        w, b = getattr(self, f"{name}_weight"), getattr(self, f"{name}_bias")
        x = x if x.is_contiguous(memory_format=torch.channels_last_3d) else x.contiguous(memory_format=torch.channels_last_3d)
        if not transposed:
            return torch.ops.mkldnn._convolution_pointwise(x, w, b, padding, stride, dilation, groups, "leaky_relu", [slope], "")
        extra = output_padding if output_size is None else _output_padding(x, output_size, kernel, stride, padding, dilation)
        if extra is None:
            raise ValueError(f"output size {tuple(output_size)} is not reachable from {tuple(x.shape)} by {name}")
        return torch.ops.mkldnn._convolution_transpose_pointwise(x, w, b, padding, extra, stride, dilation, groups,
                                                                  "leaky_relu", [slope], "")

    @torch.no_grad()
    def forward(self, voxels: Tensor) -> Tensor:
        """voxels (B, C_in, X, Y, Z) float32 → volume feature (B, out_channels, X, Y, Z) float32, channels-last memory."""
        if voxels.dim() != 5 or voxels.shape[1] != self.in_channels:
            raise ValueError(f"expected voxels of shape (B, {self.in_channels}, X, Y, Z), got {tuple(voxels.shape)}")
        if voxels.device.type != "cpu" or voxels.dtype != torch.float32:
            raise ValueError(f"FoldedUNet3D runs float32 CPU tensors, got {voxels.dtype} on {voxels.device}")
        x = _unet_body(self._block, voxels.to(self.dtype))  # .to keeps the channels-last strides
        out = torch.ops.mkldnn._convolution_pointwise(x, self.out_weight, self.out_bias, [0, 0, 0], [1, 1, 1], [1, 1, 1],
                                                      1, "none", [], "")
        return out.to(torch.float32)
