from __future__ import annotations

import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.features import FeatureModelUnavailable, make_extractor
from dnact_rl.features.stable_diffusion import StableDiffusionExtractor, default_up_blocks


@pytest.fixture(scope="module")
def sd(tiny_sd):
    unet, vae, text, tok = tiny_sd
    return StableDiffusionExtractor(unet, vae, text, tok, feature_dim=16, input_size=32)


def test_default_up_blocks_are_the_last_decoder_blocks():
    assert default_up_blocks(4) == (1, 2, 3)
    assert default_up_blocks(2) == (1,)


def test_sd_features_have_contract_shape(sd, make_images):
    f = sd(make_images(2, 24), ["pick up the red block", "open the drawer"])
    assert f.shape == (2, 16, 24, 24) and f.dtype == torch.float32 and torch.isfinite(f).all()
    # 32-px input -> VAE latent 16 (factor 2) -> last up block at the latent resolution
    assert sd.forward_native(make_images(1, 24), ["x"]).shape == (1, 16, 16, 16)
    assert sd.raw_dim == 32  # reversed block_out_channels (64, 32)[1]


def test_sd_features_are_deterministic_single_pass(sd, make_images):
    imgs = make_images(2, 24)
    texts = ["pick up the red block", "open the drawer"]
    assert torch.equal(sd(imgs, texts), sd(imgs, texts))


def test_sd_features_depend_on_instruction_and_image(sd, make_images):
    imgs = make_images(2, 24)
    base = sd(imgs, ["pick up the red block", "open the drawer"])
    other_text = sd(imgs, ["stack the green cups", "open the drawer"])
    assert not torch.allclose(base[0], other_text[0])
    torch.testing.assert_close(base[1], other_text[1])  # per-image conditioning, no cross-talk
    assert not torch.allclose(base[0], base[1])


def test_sd_hooks_capture_all_requested_up_blocks(tiny_sd, make_images):
    unet, vae, text, tok = tiny_sd
    ex = StableDiffusionExtractor(unet, vae, text, tok, feature_dim=16, layers=(0, 1), input_size=32)
    assert ex.raw_dim == 64 + 32
    assert ex(make_images(1, 24), ["x"]).shape == (1, 16, 24, 24)
    assert not unet.up_blocks[0]._forward_hooks  # hooks removed after the pass


def test_sd_unavailable_weights_name_model_and_fix():
    cfg = make_config("tiny", **{"features.extractor": "stable-diffusion", "features.model_path": "no-such-org/no-such-sd"})
    with pytest.raises(FeatureModelUnavailable, match=r"no-such-org/no-such-sd.*features\.model_path=/path/to/snapshot"):
        make_extractor(cfg)


def test_sd_incomplete_local_snapshot_is_reported(tmp_path):
    cfg = make_config("tiny", **{"features.extractor": "stable-diffusion", "features.model_path": str(tmp_path)})
    with pytest.raises(ValueError, match="not a complete diffusers snapshot"):
        make_extractor(cfg)
