from __future__ import annotations

import pytest
import torch

from dnact_rl.config import FeatureConfig, make_config
from dnact_rl.features import expected_description, extractor_key, make_extractor
from dnact_rl.features.base import check_images, orthogonal_projection, resize_for_backbone, upsample_features


def test_orthogonal_projection_is_isometry_when_widening():
    p = orthogonal_projection(40, 64, seed=3)
    assert p.shape == (64, 40)
    torch.testing.assert_close(p.T @ p, torch.eye(40), atol=1e-5, rtol=0)
    x = torch.randn(10, 40)
    torch.testing.assert_close(torch.cdist(x @ p.T, x @ p.T), torch.cdist(x, x), atol=1e-4, rtol=1e-4)


def test_orthogonal_projection_has_orthonormal_rows_when_narrowing():
    p = orthogonal_projection(200, 16, seed=0)
    assert p.shape == (16, 200)
    torch.testing.assert_close(p @ p.T, torch.eye(16), atol=1e-5, rtol=0)


def test_orthogonal_projection_is_fixed_by_seed():
    assert torch.equal(orthogonal_projection(30, 20, 7), orthogonal_projection(30, 20, 7))
    assert not torch.allclose(orthogonal_projection(30, 20, 7), orthogonal_projection(30, 20, 8))


def test_check_images_rejects_bad_shape_and_dtype():
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        check_images(torch.zeros(2, 3, 16, 16, dtype=torch.uint8))
    with pytest.raises(ValueError, match="uint8"):
        check_images(torch.zeros(2, 16, 16, 3))
    assert check_images(torch.zeros(2, 5, 8, 8, 3, dtype=torch.uint8)).shape == (10, 8, 8, 3)


def test_resize_for_backbone_keeps_aspect_and_multiple():
    x = torch.rand(1, 3, 64, 96)
    y = resize_for_backbone(x, 224, 14)
    assert y.shape[-2] == 224 and y.shape[-1] % 14 == 0 and abs(y.shape[-1] / y.shape[-2] - 1.5) < 0.07


def test_upsample_features_keeps_dtype_and_size():
    f = torch.randn(2, 4, 8, 8, 8).half()
    up = upsample_features(f, (32, 24))
    assert up.shape == (2, 4, 8, 32, 24) and up.dtype == torch.float16


def test_config_rejects_unknown_extractor():
    with pytest.raises(ValueError, match="features.extractor"):
        FeatureConfig(extractor="resnet")


def test_config_rejects_bad_feature_fields():
    with pytest.raises(ValueError, match="features.input_size"):
        FeatureConfig(input_size=-1)
    with pytest.raises(ValueError, match="features.layers"):
        FeatureConfig(layers=(1.5,))


def test_expected_description_matches_built_extractor():
    cfg = make_config("tiny", **{"features.input_size": 64, "features.layers": (2, 4)})
    ex = make_extractor(cfg)
    assert ex.describe() == expected_description(cfg)
    assert extractor_key(cfg) == (ex.name, ex.config_hash)
    other = make_config("tiny", **{"features.input_size": 96, "features.layers": (2, 4)})
    assert extractor_key(other)[1] != ex.config_hash


def test_config_layers_round_trip_through_json():
    cfg = make_config("tiny", **{"features.layers": (3, 10)})
    assert type(cfg).from_json(cfg.to_json()).features.layers == (3, 10)
