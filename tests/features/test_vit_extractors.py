from __future__ import annotations

import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.features import FeatureModelUnavailable, make_extractor
from dnact_rl.features.clip import CLIPExtractor
from dnact_rl.features.dinov2 import DINOv2Extractor


def test_clip_patch_features_shape_and_grid(tiny_clip_vision, make_images):
    ex = CLIPExtractor(tiny_clip_vision, feature_dim=16, input_size=48)
    imgs = make_images(2, 24)
    assert ex.forward_native(imgs).shape == (2, 16, 6, 6)  # 48 px / patch 8, class token dropped
    f = ex(imgs)
    assert f.shape == (2, 16, 24, 24) and f.dtype == torch.float32
    assert torch.equal(f, ex(imgs))
    assert not torch.allclose(f[0], f[1])


def test_clip_penultimate_layer_is_default(tiny_clip_vision):
    ex = CLIPExtractor(tiny_clip_vision, feature_dim=8)
    assert ex.hidden == (tiny_clip_vision.config.num_hidden_layers - 1,)


def test_dinov2_patch_features_shape_and_layers(tiny_dinov2, make_images):
    ex = DINOv2Extractor(tiny_dinov2, feature_dim=16, input_size=42, layers=(-1, -2))
    assert ex.raw_dim == 64
    imgs = make_images(2, 24)
    assert ex.forward_native(imgs).shape == (2, 16, 6, 6)
    f = ex(imgs)
    assert f.shape == (2, 16, 24, 24)
    assert torch.equal(f, ex(imgs))
    assert not torch.allclose(f[0], f[1])


def test_dinov2_last_layer_is_layer_normed(tiny_dinov2, make_images):
    ex = DINOv2Extractor(tiny_dinov2, feature_dim=64, input_size=28)  # 32 raw -> 64: isometry
    imgs = make_images(1, 28)
    x = (imgs.permute(0, 3, 1, 2).float() / 255 - ex.mean) / ex.std
    ref = tiny_dinov2(pixel_values=x).last_hidden_state[:, 1:]  # (1, 16, 32)
    raw = ex.raw_features(imgs.permute(0, 3, 1, 2).float() / 255, [""])
    torch.testing.assert_close(raw.flatten(2).transpose(1, 2), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["clip", "dinov2"])
def test_vit_unavailable_weights_name_model_and_fix(name):
    cfg = make_config("tiny", **{"features.extractor": name, "features.model_path": f"no-such-org/no-such-{name}"})
    with pytest.raises(FeatureModelUnavailable, match=rf"no-such-{name}.*features\.model_path="):
        make_extractor(cfg)
