"""The feature cache of a config: opening it and building it from demo stores with the configured extractor.

:mod:`storage.feature_cache` is the cache itself (files, manifest, freshness) and knows extractors
only as objects with a ``name``, a ``config_hash`` and ``forward_native``; this module picks the
extractor of a config (:func:`dnact_rl.features.base.make_extractor`, or just its key without
loading a model, :func:`dnact_rl.features.base.extractor_key`) and reads the demo stores.
"""
from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from dnact_rl import keys
from dnact_rl.features.base import extractor_key, feature_section, make_extractor
from storage.demo_store import open_demo_stores
from storage.feature_cache import EpisodeImages, FeatureCache, build_from_episodes

log = logging.getLogger(__name__)

__all__ = ["build_feature_cache", "open_feature_cache"]


def open_feature_cache(root: str | Path, cfg: Any) -> FeatureCache:
    """The cache expected for ``cfg`` (``FeatureConfig`` or ``DNActConfig``) under ``root``, without loading any model;
    one of another extractor configuration raises :class:`storage.feature_cache.FeatureCacheMismatch`."""
    return FeatureCache(root, *extractor_key(cfg))


def _camera_names_of(meta: dict[str, Any], count: int, default: Sequence[str]) -> tuple[str, ...] | None:
    for names in (meta.get("camera_names"), (meta.get("env_kwargs") or {}).get("camera_names"), default):
        if names is not None and len(names) == count:
            return tuple(str(n) for n in names)
    return None


def _demo_episodes(demo_dirs: str | Path | Sequence[str | Path],
                   default_cameras: Sequence[str]) -> tuple[list[str], Iterator[EpisodeImages]]:
    store = open_demo_stores(demo_dirs)
    ids = list(store.episode_ids())

    def gen() -> Iterator[EpisodeImages]:
        for eid in ids:
            ep = store.load_episode(eid)
            rgb = torch.as_tensor(ep.keyframes[keys.RGB])
            instruction = str(ep.meta.get("instruction", ""))
            yield EpisodeImages(str(eid), rgb, instruction, _camera_names_of(ep.meta, rgb.shape[1], default_cameras))

    return [str(i) for i in ids], gen()


def build_feature_cache(demo_dir: str | Path | Sequence[str | Path], cache_dir: str | Path, cfg: Any, progress: bool = True,
                        *, rebuild: bool = False, extractor: Any = None) -> Path:
    """Compute (or reuse) the features of every keyframe image of the demo store ``demo_dir`` (or of several stores,
    :class:`storage.demo_store.DemoStores`) into ``cache_dir``.

    ``cfg`` is a ``DNActConfig`` (or a ``FeatureConfig``); ``extractor`` overrides
    ``make_extractor(cfg)``. A cache of another extractor configuration in ``cache_dir``
    raises :class:`~storage.feature_cache.FeatureCacheMismatch` unless ``rebuild=True``. Returns ``cache_dir``.
    """
    fc = feature_section(cfg)
    env = getattr(cfg, "env", None)
    default_cameras = tuple(env.camera_names) if env is not None else ()
    extractor = extractor if extractor is not None else make_extractor(fc)
    ids, episodes = _demo_episodes(demo_dir, default_cameras)
    cache, stats = build_from_episodes(episodes, cache_dir, extractor, batch_size=fc.batch_size, rebuild=rebuild,
                                       progress=progress, total=len(ids), keep_only=ids)
    log.info("feature cache %s: %d episodes computed (%d images, %.1fs), %d reused, %d removed", cache.root,
             len(stats.computed), stats.images, stats.seconds, len(stats.reused), len(stats.removed))
    return cache.root
