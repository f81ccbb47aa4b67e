"""RenderingLoss: the paper's L_recon terms, PSNR metric, gradients into the encoder, configurable keys."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from dnact_rl.config import EncoderConfig, RenderConfig
from dnact_rl.modules.nerf import NeuralFeatureField
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.objectives.rendering_loss import RenderingLoss, psnr, total_loss

BOUNDS = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))
D = 6


def _loss(feature_weight: float = 0.01, num_importance: int = 4) -> RenderingLoss:
    torch.manual_seed(0)
    cfg = RenderConfig(hidden_dim=16, num_layers=2, pos_freqs=2, dir_freqs=1, num_samples=8, num_importance=num_importance,
                       feature_weight=feature_weight, ray_batch=32)
    enc = VoxelUNet3D(EncoderConfig(widths=(2, 2, 4, 4, 8, 8), out_channels=4))
    return RenderingLoss(enc, NeuralFeatureField(cfg, 4, D, BOUNDS, 20), cfg, BOUNDS)


def _batch(n: int = 32) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    origins = torch.tensor([0.0, 0.0, 2.0]).expand(2, n, 3).clone()
    directions = torch.cat([0.3 * torch.rand(2, n, 2, generator=g) - 0.15, -torch.ones(2, n, 1)], dim=-1)
    return TensorDict({
        "voxels": torch.rand(2, 10, 20, 20, 20, generator=g),
        "ray_origin": origins, "ray_direction": directions,
        "ray_rgb": torch.rand(2, n, 3, generator=g), "ray_feature": torch.randn(2, n, D, generator=g),
        "ray_depth": torch.full((2, n), 1.5),
    }, batch_size=[2])


def test_loss_terms_match_mse_of_the_rendered_rays():
    loss_fn = _loss(num_importance=0).eval()
    td = _batch()
    out = loss_fn(td)
    assert set(out.keys()) >= {"loss_rgb", "loss_feature", "psnr", "mse_rgb", "mse_feature", "depth_abs_error"}
    coarse, fine = loss_fn.render(td["voxels"], td["ray_origin"], td["ray_direction"])
    assert fine is None
    torch.testing.assert_close(out["loss_rgb"], ((coarse.rgb - td["ray_rgb"]) ** 2).mean())
    torch.testing.assert_close(out["loss_feature"], 0.01 * ((coarse.feature - td["ray_feature"]) ** 2).mean())
    torch.testing.assert_close(out["psnr"], psnr(out["mse_rgb"]))
    torch.testing.assert_close(out["depth_abs_error"], (coarse.depth - 1.5).abs().mean())
    assert not out["psnr"].requires_grad and out["loss_rgb"].requires_grad


def test_fine_pass_adds_its_own_terms():
    with_fine = _loss(num_importance=4).eval()
    td = _batch()
    out = with_fine(td)
    coarse, fine = with_fine.render(td["voxels"], td["ray_origin"], td["ray_direction"])
    expected = ((coarse.rgb - td["ray_rgb"]) ** 2).mean() + ((fine.rgb - td["ray_rgb"]) ** 2).mean()
    torch.testing.assert_close(out["loss_rgb"], expected)
    torch.testing.assert_close(out["psnr"], psnr(((fine.rgb - td["ray_rgb"]) ** 2).mean()))


def test_feature_weight_scales_the_feature_term():
    a = _loss(feature_weight=0.01, num_importance=0).eval()(_batch())
    b = _loss(feature_weight=1.0, num_importance=0).eval()(_batch())
    torch.testing.assert_close(b["loss_feature"], 100 * a["loss_feature"])


def test_gradients_flow_into_the_encoder_and_field():
    loss_fn = _loss()
    out = loss_fn(_batch())
    (out["loss_rgb"] + out["loss_feature"]).backward()
    assert loss_fn.encoder.conv0.conv.weight.grad.abs().sum() > 0
    assert loss_fn.field.feature_head[-1].weight.grad.abs().sum() > 0


def test_set_keys_renames_the_inputs():
    loss_fn = _loss(num_importance=0).eval()
    td = _batch()
    renamed = td.rename_key_("ray_rgb", ("target", "rgb"))
    loss_fn.set_keys(ray_rgb=("target", "rgb"))
    assert ("target", "rgb") in loss_fn.in_keys
    out = loss_fn(renamed)
    assert torch.isfinite(out["loss_rgb"])


def test_wrong_feature_size_raises():
    td = _batch()
    td["ray_feature"] = torch.zeros(2, 32, D + 1)
    with pytest.raises(ValueError, match="ray_feature of shape"):
        _loss()(td)


def _loss_with(**render) -> RenderingLoss:
    torch.manual_seed(0)
    stats = render.pop("feature_stats", None)
    cfg = RenderConfig(hidden_dim=16, num_layers=2, pos_freqs=2, dir_freqs=1, num_samples=8, num_importance=4, ray_batch=32, **render)
    enc = VoxelUNet3D(EncoderConfig(widths=(2, 2, 4, 4, 8, 8), out_channels=4))
    return RenderingLoss(enc, NeuralFeatureField(cfg, 4, D, BOUNDS, 20), cfg, BOUNDS, feature_stats=stats)


def test_normalized_features_are_the_target_of_the_feature_term():
    mean, std = torch.linspace(-2, 2, D), torch.linspace(0.5, 3, D)
    loss_fn = _loss_with(normalize_features=True, feature_stats=(mean, std)).eval()
    td = _batch()
    out = loss_fn(td)
    coarse, fine = loss_fn.render(td["voxels"], td["ray_origin"], td["ray_direction"])
    target = (td["ray_feature"] - mean) / std
    expected = 0.01 * (((coarse.feature - target) ** 2).mean() + ((fine.feature - target) ** 2).mean())
    torch.testing.assert_close(out["loss_feature"], expected)
    torch.testing.assert_close(out["mse_feature"], ((fine.feature - target) ** 2).mean())
    # off (the paper's objective): the raw feature is the target, whatever stats are passed
    raw = _loss_with(feature_stats=(mean, std)).eval()
    torch.testing.assert_close(raw.normalize_feature(td["ray_feature"]), td["ray_feature"])


def test_normalize_features_without_valid_stats_raises():
    with pytest.raises(ValueError, match="no feature_stats"):
        _loss_with(normalize_features=True)
    with pytest.raises(ValueError, match="std > 0"):
        _loss_with(normalize_features=True, feature_stats=(torch.zeros(D), torch.zeros(D)))
    with pytest.raises(ValueError, match=f"shape \\({D},\\)"):
        _loss_with(normalize_features=True, feature_stats=(torch.zeros(D + 1), torch.ones(D + 1)))


def test_depth_weight_adds_an_l1_depth_term_per_pass_and_needs_the_depth():
    loss_fn = _loss_with(depth_weight=0.5).eval()
    td = _batch()
    out = loss_fn(td)
    coarse, fine = loss_fn.render(td["voxels"], td["ray_origin"], td["ray_direction"])
    torch.testing.assert_close(out["loss_depth"], 0.5 * ((coarse.depth - 1.5).abs().mean() + (fine.depth - 1.5).abs().mean()))
    torch.testing.assert_close(total_loss(out), out["loss_rgb"] + out["loss_feature"] + out["loss_depth"])
    assert "loss_depth" not in _loss_with().eval()(td).keys()  # off at the paper preset
    with pytest.raises(ValueError, match="needs the observed depth"):
        loss_fn(td.exclude("ray_depth"))


@pytest.mark.parametrize("field,value", [("render.density_bias_init", "x"), ("render.density_bias_init", 50.0),
                                         ("render.normalize_features", 1), ("render.depth_weight", -1.0)])
def test_new_render_fields_are_validated_by_name(field, value):
    from dnact_rl.config import ConfigError, make_config

    with pytest.raises(ConfigError, match=field.replace(".", "\\.")):
        make_config("tiny", **{field: value})
