from __future__ import annotations

import json

import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.features.efficientnet import EfficientNetExtractor
from storage.feature_cache import (
    EpisodeImages,
    FeatureCache,
    FeatureCacheError,
    FeatureCacheMismatch,
    FeatureCacheStale,
    build_from_episodes,
    demo_checksum,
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


def test_for_config_opens_the_cache_of_that_config(tmp_path):
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    from dnact_rl.features import make_extractor

    build_from_episodes(_episodes(1), tmp_path, make_extractor(cfg))
    assert FeatureCache.for_config(tmp_path, cfg).episode_ids() == ["DNAct-Test-v0/seed000000"]
    with pytest.raises(FeatureCacheMismatch):
        FeatureCache.for_config(tmp_path, cfg.replace(**{"features.feature_dim": 32}))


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


def test_build_feature_cache_reads_the_demo_store(tmp_path):
    """End to end through storage.demo_store.DemoStore: every keyframe × camera cached, reused on the second call."""
    from synthetic_demos import synthetic_episode

    from dnact_rl import keys
    from storage.demo_store import DemoStore
    from storage.feature_cache import build_feature_cache

    store = DemoStore(tmp_path / "demos")
    for seed in range(2):
        store.write_episode(**synthetic_episode(seed=seed, num_keyframes=3, size=16))
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    root = build_feature_cache(tmp_path / "demos", tmp_path / "features", cfg, progress=False)
    cache = FeatureCache.for_config(root, cfg)
    assert cache.episode_ids() == sorted(store.episode_ids())
    eid = cache.episode_ids()[0]
    ep = store.load_episode(eid)
    rgb = ep.keyframes[keys.RGB]
    cache.assert_fresh(eid, rgb, ep.meta["instruction"])
    k, c = rgb.shape[:2]
    assert cache.entry(eid)["shape"][:3] == [k, c, 16] and cache.entry(eid)["camera_names"] == ["front", "wrist"]
    assert cache.load(eid, k - 1, "wrist").shape == (16, 16, 16)
    assert cache.manifest["last_build"]["computed"] == 2
    build_feature_cache(tmp_path / "demos", tmp_path / "features", cfg, progress=False)
    second = FeatureCache.for_config(root, cfg).manifest["last_build"]
    assert (second["computed"], second["reused"], second["images"]) == (0, 2, 0)


def test_the_stores_pretraining_reads_are_cached_and_read_as_one(tmp_path):
    """The training tasks' store and the pretraining-only tasks' store: one feature cache over both, each episode read
    from the store that holds it; an episode id in both stores is an error naming them."""
    from synthetic_demos import synthetic_episode

    from dnact_rl import keys
    from storage.demo_store import DemoStore, DemoStoreError, DemoStores
    from storage.feature_cache import build_feature_cache

    a, b = DemoStore(tmp_path / "a"), DemoStore(tmp_path / "b")
    a.write_episode(**synthetic_episode(env_id="Synthetic-A-v0", seed=0, size=16))
    b.write_episode(**synthetic_episode(env_id="Synthetic-B-v0", seed=0, task_id=1, size=16))
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    root = build_feature_cache([tmp_path / "a", tmp_path / "b"], tmp_path / "features", cfg, progress=False)
    both = DemoStores([tmp_path / "a", tmp_path / "b"])
    assert FeatureCache.for_config(root, cfg).episode_ids() == sorted(both.episode_ids()) == sorted(a.episode_ids() + b.episode_ids())
    eid = b.episode_ids()[0]
    assert both.read_header(eid) == b.read_header(eid)
    FeatureCache.for_config(root, cfg).assert_fresh(eid, both.load_episode(eid).keyframes[keys.RGB], both.load_episode(eid).meta["instruction"])
    b.write_episode(**synthetic_episode(env_id="Synthetic-A-v0", seed=0, size=16))
    with pytest.raises(DemoStoreError, match="is in both"):
        DemoStores([tmp_path / "a", tmp_path / "b"])
