from __future__ import annotations

import pytest
import torch

from dnact_rl.config import FeatureConfig, make_config
from dnact_rl.features import expected_description, extractor_key, make_extractor
from dnact_rl.features.base import check_images, orthogonal_projection, resize_for_backbone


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


def test_require_model_finds_a_local_folder_and_names_a_missing_model_at_once(tmp_path):
    import time

    from dnact_rl.features.base import FeatureModelUnavailable, require_model

    require_model(str(tmp_path), "some extractor")  # a local snapshot folder is at hand
    t0 = time.monotonic()
    with pytest.raises(FeatureModelUnavailable, match=r"'nobody/no-such-model-xyz'.*features\.model_path=/path/to/snapshot"):
        require_model("nobody/no-such-model-xyz", "some extractor")  # the tests run offline (HF_HUB_OFFLINE=1)
    assert time.monotonic() - t0 < 10


def test_the_paper_presets_models_are_checked_before_any_work(tmp_path):
    """tiny / paper-tasks use packaged models; the paper preset's Stable Diffusion and CLIP need their weights, each
    named with its own config field and offline alternative."""
    from dnact_rl.config import make_config
    from dnact_rl.features import FeatureModelUnavailable, require_feature_models

    for preset in ("tiny", "paper-tasks"):
        require_feature_models(make_config(preset))
    paper = make_config("paper")
    assert (paper.features.extractor, paper.features.language_encoder, paper.features.language_embed_dim) == ("stable-diffusion", "clip", 512)
    with pytest.raises(FeatureModelUnavailable, match="stable-diffusion feature extractor.*features.model_path"):
        require_feature_models(paper)
    with pytest.raises(FeatureModelUnavailable, match="clip language encoder.*features.language_model_path.*language_encoder=minilm"):
        require_feature_models(paper.replace(**{"features.model_path": str(tmp_path)}))
    require_feature_models(paper.replace(**{"features.model_path": str(tmp_path), "features.language_model_path": str(tmp_path)}))


@pytest.mark.timeout(120)
def test_the_main_job_at_the_paper_preset_without_weights_stops_in_seconds_on_one_line(tmp_path):
    import subprocess
    import sys
    import time

    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "flows.full_pipeline", "--preset", "paper", "--workdir", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=110)
    lines = [line for line in (out.stdout + out.stderr).splitlines() if line.strip()]
    assert out.returncode == 1 and time.monotonic() - t0 < 60
    assert lines[-1].startswith("pipeline: stable-diffusion feature extractor: model weights") and "Traceback" not in out.stderr, lines[-5:]
    assert not (tmp_path / "run" / "collect").exists()  # nothing was collected
