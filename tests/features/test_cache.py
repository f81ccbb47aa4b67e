"""The feature cache of a config: opened without loading a model, built from one demo store or several."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.features.cache import build_feature_cache, open_feature_cache
from storage.demo_store import DemoStore, DemoStoreError, DemoStores
from storage.feature_cache import FeatureCacheMismatch


def _synthetic_demos():
    spec = importlib.util.spec_from_file_location("synthetic_demos", Path(__file__).parents[1] / "storage" / "synthetic_demos.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_open_feature_cache_opens_the_cache_of_that_config(tmp_path):
    store = DemoStore(tmp_path / "demos")
    store.write_episode(**_synthetic_demos().synthetic_episode(seed=0, num_keyframes=2, size=16))
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    root = build_feature_cache(tmp_path / "demos", tmp_path / "features", cfg, progress=False)
    assert open_feature_cache(root, cfg).episode_ids() == store.episode_ids()
    with pytest.raises(FeatureCacheMismatch):
        open_feature_cache(root, cfg.replace(**{"features.feature_dim": 32}))


def test_build_feature_cache_reads_the_demo_store(tmp_path):
    """End to end through storage.demo_store.DemoStore: every keyframe × camera cached, reused on the second call."""
    synthetic_episode = _synthetic_demos().synthetic_episode
    store = DemoStore(tmp_path / "demos")
    for seed in range(2):
        store.write_episode(**synthetic_episode(seed=seed, num_keyframes=3, size=16))
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    root = build_feature_cache(tmp_path / "demos", tmp_path / "features", cfg, progress=False)
    cache = open_feature_cache(root, cfg)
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
    second = open_feature_cache(root, cfg).manifest["last_build"]
    assert (second["computed"], second["reused"], second["images"]) == (0, 2, 0)


def test_the_stores_pretraining_reads_are_cached_and_read_as_one(tmp_path):
    """The training tasks' store and the pretraining-only tasks' store: one feature cache over both, each episode read
    from the store that holds it; an episode id in both stores is an error naming them."""
    synthetic_episode = _synthetic_demos().synthetic_episode
    a, b = DemoStore(tmp_path / "a"), DemoStore(tmp_path / "b")
    a.write_episode(**synthetic_episode(env_id="Synthetic-A-v0", seed=0, size=16))
    b.write_episode(**synthetic_episode(env_id="Synthetic-B-v0", seed=0, task_id=1, size=16))
    cfg = make_config("tiny", **{"features.input_size": 64, "features.feature_dim": 16})
    root = build_feature_cache([tmp_path / "a", tmp_path / "b"], tmp_path / "features", cfg, progress=False)
    both = DemoStores([tmp_path / "a", tmp_path / "b"])
    assert open_feature_cache(root, cfg).episode_ids() == sorted(both.episode_ids()) == sorted(a.episode_ids() + b.episode_ids())
    eid = b.episode_ids()[0]
    assert both.read_header(eid) == b.read_header(eid)
    open_feature_cache(root, cfg).assert_fresh(eid, both.load_episode(eid).keyframes[keys.RGB], both.load_episode(eid).meta["instruction"])
    b.write_episode(**synthetic_episode(env_id="Synthetic-A-v0", seed=0, size=16))
    with pytest.raises(DemoStoreError, match="is in both"):
        DemoStores([tmp_path / "a", tmp_path / "b"])
