from __future__ import annotations

import json

import pytest
import torch

from dnact_rl.features.efficientnet import EfficientNetExtractor
from storage.feature_cache import (
    EpisodeImages,
    FeatureCache,
    FeatureCacheError,
    FeatureCacheMismatch,
    FeatureCacheStale,
    build_from_episodes,
    demo_checksum,
    upsample_features,
)


class CountingExtractor(EfficientNetExtractor):
    """The real offline extractor, counting the images it runs."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.images_seen = 0

    def raw_features(self, images, texts):
        self.images_seen += images.shape[0]
        return super().raw_features(images, texts)


def _episodes(n: int = 2, k: int = 2, c: int = 2, size: int = 32, seed: int = 0) -> list[EpisodeImages]:
    g = torch.Generator().manual_seed(seed)
    return [EpisodeImages(f"DNAct-Test-v0/seed{i:06d}", torch.randint(0, 256, (k, c, size, size, 3), generator=g, dtype=torch.uint8),
                          f"instruction {i}", ("front", "wrist")) for i in range(n)]


@pytest.fixture(scope="module")
def extractor():
    return CountingExtractor(feature_dim=16, input_size=64)


def test_cache_round_trips_features(tmp_path, extractor):
    eps = _episodes()
    cache, stats = build_from_episodes(eps, tmp_path, extractor, batch_size=3)
    assert sorted(stats.computed) == sorted(e.episode_id for e in eps) and stats.images == 8
    ep = eps[1]
    got = cache.load(ep.episode_id, 1, "wrist")
    assert got.shape == (16, 32, 32) and got.dtype == torch.float16
    want = extractor(ep.rgb[1, 1][None])[0]
    torch.testing.assert_close(got.float(), want, atol=2e-2 * want.abs().max().item(), rtol=1e-2)
    assert torch.equal(cache.load(ep.episode_id, 1, 1), got)
    native = cache.load_native(ep.episode_id)
    assert native.shape == (2, 2, 16, 8, 8) and native.dtype == torch.float16


def test_sampling_pixels_matches_the_upsampled_map(tmp_path, extractor):
    eps = _episodes(1, size=40)
    cache, _ = build_from_episodes(eps, tmp_path, extractor)
    full = cache.load(eps[0].episode_id, 1, 0).float()  # (16, 40, 40)
    g = torch.Generator().manual_seed(1)
    pix = torch.randint(0, 40, (50, 2), generator=g)
    got = cache.sample(eps[0].episode_id, 1, 0, pix)
    assert got.shape == (50, 16)
    want = full[:, pix[:, 0], pix[:, 1]].T
    torch.testing.assert_close(got, want, atol=1e-2 * full.abs().max().item(), rtol=1e-2)
    assert cache.sample(eps[0].episode_id, 1, 0, pix.reshape(5, 10, 2)).shape == (5, 10, 16)


def test_second_build_reuses_without_recompute(tmp_path, extractor):
    eps = _episodes()
    build_from_episodes(eps, tmp_path, extractor)
    files = sorted((tmp_path / "episodes").glob("*.safetensors"))
    mtimes = [f.stat().st_mtime_ns for f in files]
    before = extractor.images_seen
    _, stats = build_from_episodes(eps, tmp_path, extractor)
    assert extractor.images_seen == before
    assert stats.computed == [] and len(stats.reused) == 2
    assert [f.stat().st_mtime_ns for f in files] == mtimes


def test_changed_demo_is_recomputed_and_detected(tmp_path, extractor):
    eps = _episodes()
    cache, _ = build_from_episodes(eps, tmp_path, extractor)
    changed = EpisodeImages(eps[0].episode_id, eps[0].rgb.flip(-2), eps[0].instruction, eps[0].camera_names)
    with pytest.raises(FeatureCacheStale, match=eps[0].episode_id):
        cache.assert_fresh(changed.episode_id, changed.rgb, changed.instruction)
    with pytest.raises(FeatureCacheStale):
        cache.assert_fresh(eps[0].episode_id, eps[0].rgb, "another instruction")
    cache.assert_fresh(eps[1].episode_id, eps[1].rgb, eps[1].instruction)
    before = extractor.images_seen
    cache, stats = build_from_episodes([changed, eps[1]], tmp_path, extractor)
    assert stats.computed == [changed.episode_id] and stats.reused == [eps[1].episode_id]
    assert extractor.images_seen - before == 4
    cache.assert_fresh(changed.episode_id, changed.rgb, changed.instruction)


def test_mismatched_config_hash_is_detected(tmp_path, extractor):
    build_from_episodes(_episodes(1), tmp_path, extractor)
    with pytest.raises(FeatureCacheMismatch, match="config hash"):
        FeatureCache(tmp_path, extractor.name, "0" * 16)
    with pytest.raises(FeatureCacheMismatch, match="'dinov2'"):
        FeatureCache(tmp_path, "dinov2", extractor.config_hash)
    other = EfficientNetExtractor(feature_dim=16, input_size=64, projection_seed=1)
    assert other.config_hash != extractor.config_hash
    with pytest.raises(FeatureCacheMismatch):
        build_from_episodes(_episodes(1), tmp_path, other)
    cache, stats = build_from_episodes(_episodes(1), tmp_path, other, rebuild=True)
    assert cache.config_hash == other.config_hash and len(stats.computed) == 1
    assert len(list((tmp_path / "episodes").glob("*.safetensors"))) == 1


def test_corrupt_file_raises_on_load_and_is_rebuilt(tmp_path, extractor):
    eps = _episodes(1)
    cache, _ = build_from_episodes(eps, tmp_path, extractor)
    path = tmp_path / cache.entry(eps[0].episode_id)["file"]
    path.write_bytes(b"garbage" * 10)
    with pytest.raises(FeatureCacheError, match="corrupt"):
        cache.load(eps[0].episode_id, 0, 0)
    assert cache.verify() == [eps[0].episode_id]
    cache, stats = build_from_episodes(eps, tmp_path, extractor)
    assert stats.computed == [eps[0].episode_id]
    assert cache.load(eps[0].episode_id, 0, 0).shape == (16, 32, 32)
    path.unlink()
    with pytest.raises(FeatureCacheError, match="missing"):
        cache.load(eps[0].episode_id, 0, 0)


def test_shape_mismatch_with_manifest_is_detected(tmp_path, extractor):
    eps = _episodes(1)
    cache, _ = build_from_episodes(eps, tmp_path, extractor)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["episodes"][eps[0].episode_id]["shape"][0] = 3
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    cache = FeatureCache(tmp_path, extractor.name, extractor.config_hash)
    with pytest.raises(FeatureCacheError, match="shape"):
        cache.load(eps[0].episode_id, 0, 0)
    assert not cache.is_fresh(eps[0].episode_id, demo_checksum(eps[0].rgb, eps[0].instruction))


def test_bad_lookups_are_reported(tmp_path, extractor):
    eps = _episodes(1)
    cache, _ = build_from_episodes(eps, tmp_path, extractor)
    with pytest.raises(FeatureCacheError, match="not in feature cache"):
        cache.load("DNAct-Test-v0/seed999999", 0, 0)
    with pytest.raises(FeatureCacheError, match="camera 'left_shoulder'"):
        cache.load(eps[0].episode_id, 0, "left_shoulder")
    with pytest.raises(FeatureCacheError, match="keyframe 5 out of range"):
        cache.load(eps[0].episode_id, 5, 0)
    with pytest.raises(FeatureCacheError, match="no feature cache"):
        FeatureCache(tmp_path / "nothing", extractor.name, extractor.config_hash)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(FeatureCacheError, match="corrupt"):
        FeatureCache(tmp_path, extractor.name, extractor.config_hash)


def test_removed_episodes_are_dropped(tmp_path, extractor):
    eps = _episodes(2)
    build_from_episodes(eps, tmp_path, extractor)
    cache, stats = build_from_episodes(eps[:1], tmp_path, extractor, keep_only=[eps[0].episode_id])
    assert stats.removed == [eps[1].episode_id] and cache.episode_ids() == [eps[0].episode_id]
    assert len(list((tmp_path / "episodes").glob("*.safetensors"))) == 1


def test_demo_checksum_covers_images_and_instruction():
    rgb = torch.zeros(1, 1, 4, 4, 3, dtype=torch.uint8)
    base = demo_checksum(rgb, "a")
    assert demo_checksum(rgb.clone(), "a") == base
    assert demo_checksum(rgb, "b") != base
    rgb2 = rgb.clone()
    rgb2[0, 0, 0, 0, 0] = 1
    assert demo_checksum(rgb2, "a") != base


def test_upsample_features_keeps_dtype_and_size():
    f = torch.randn(2, 4, 8, 8, 8).half()
    up = upsample_features(f, (32, 24))
    assert up.shape == (2, 4, 8, 32, 24) and up.dtype == torch.float16
