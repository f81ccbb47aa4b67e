from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dnact_rl.features.efficientnet import (
    EfficientNetExtractor,
    EfficientNetLite0,
    default_weights_path,
)


@pytest.fixture(scope="module")
def extractor():
    return EfficientNetExtractor(feature_dim=32, input_size=96)


def test_packaged_weights_match_the_network_exactly():
    sd = torch.load(default_weights_path(), map_location="cpu", weights_only=True)
    result = EfficientNetLite0().load_state_dict(sd, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert len(sd) == 296


def test_pretrained_network_recognises_imagenet_photo():
    """Grace Hopper (matplotlib's sample photo) is ImageNet class 652 "military uniform" — the classic check."""
    from matplotlib import cbook
    from PIL import Image

    img = np.asarray(Image.open(cbook.get_sample_data("grace_hopper.jpg")).convert("RGB")).copy()
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
    x = F.interpolate(x, size=(224, 224), mode="bilinear", antialias=True, align_corners=False)
    ex = EfficientNetExtractor(feature_dim=8)
    with torch.no_grad():
        probs = ex.net((x * 255 - 127) / 128).softmax(-1)
    assert probs.argmax().item() == 652
    assert probs.max().item() > 0.2


def test_features_have_contract_shape_and_dtype(extractor, make_images):
    imgs = make_images(3, 40)
    f = extractor(imgs, None)
    assert f.shape == (3, 32, 40, 40) and f.dtype == torch.float32
    assert torch.isfinite(f).all()
    native = extractor.forward_native(imgs)
    assert native.shape[:2] == (3, 32) and native.shape[-1] == 96 // 8  # stride-8 map of the 96-px input


def test_features_accept_leading_batch_dims_and_non_square(extractor, make_images):
    imgs = make_images(4, 48)[:, :, :32]  # (4, 48, 32, 3)
    f = extractor(imgs.reshape(2, 2, 48, 32, 3))
    assert f.shape == (2, 2, 32, 48, 32)
    torch.testing.assert_close(f[1, 0], extractor(imgs[2:3])[0], atol=1e-5, rtol=1e-5)


def test_features_are_deterministic(extractor, make_images):
    imgs = make_images(2, 32)
    assert torch.equal(extractor(imgs), extractor(imgs))
    again = EfficientNetExtractor(feature_dim=32, input_size=96)
    assert torch.equal(extractor(imgs), again(imgs))


def test_different_images_give_different_features(extractor, make_images):
    a, b = make_images(2, 32)
    fa, fb = extractor(a[None])[0], extractor(b[None])[0]
    rel = (fa - fb).norm() / fa.norm()
    assert rel > 0.2


def test_features_come_from_the_pretrained_weights(make_images):
    torch.manual_seed(0)
    random_net = EfficientNetLite0().eval()
    pretrained = EfficientNetExtractor(feature_dim=32, input_size=96)
    scratch = EfficientNetExtractor(feature_dim=32, weights=random_net, input_size=96)
    imgs = make_images(2, 32)
    assert not torch.allclose(pretrained(imgs), scratch(imgs), atol=1e-3)
    assert pretrained.model_id.startswith("lite0-imagenet:") and scratch.model_id.startswith("object:")


def test_isometric_projection_preserves_feature_distances(make_images):
    ex = EfficientNetExtractor(feature_dim=256, input_size=64)  # 152 raw channels -> 256: isometry
    imgs = make_images(2, 64)
    raw = ex.raw_features(imgs.permute(0, 3, 1, 2).float() / 255, ["", ""])
    proj = ex.forward_native(imgs)
    d_raw = (raw[0] - raw[1]).norm()
    d_proj = (proj[0] - proj[1]).norm()
    torch.testing.assert_close(d_proj, d_raw, rtol=1e-4, atol=1e-4)


def test_texts_must_match_batch(extractor, make_images):
    with pytest.raises(ValueError, match="one per image"):
        extractor(make_images(2, 32), ["only one"])


def test_wrong_weights_file_is_reported(tmp_path):
    bad = tmp_path / "bad.pth"
    torch.save({"conv.weight": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="missing keys"):
        EfficientNetExtractor(weights=bad)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read weights file"):
        EfficientNetExtractor(weights=junk)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        EfficientNetExtractor(weights=tmp_path / "missing.pth")


def test_layer_index_out_of_range_is_reported():
    with pytest.raises(ValueError, match="block index 16 out of range"):
        EfficientNetExtractor(layers=(4, 16))


def test_extractor_stays_frozen_in_eval_mode(extractor, make_images):
    extractor.train()
    assert not extractor.training and not extractor.net._bn0.training
    assert not any(p.requires_grad for p in extractor.parameters())
    imgs = make_images(2, 32)
    assert torch.equal(extractor(imgs), extractor(imgs))
