"""2D foundation-model feature extractors and language encoders behind one interface.

``make_extractor(cfg)`` → :class:`~dnact_rl.features.base.FeatureExtractor`
(``forward(images (B, H, W, 3) uint8, texts) → (B, feature_dim, H, W)``), the class named by
``cfg.extractor`` in :mod:`dnact_rl.features.registry`;
``dnact_rl.features.language.make_language_encoder(cfg)`` → sentence embeddings;
``dnact_rl.features.cache.build_feature_cache(demos, out, cfg)`` caches the features of demo stores
(:mod:`storage.feature_cache`) and ``open_feature_cache(out, cfg)`` opens that cache.

The names below load :mod:`dnact_rl.features.base` (and torch) on first use, so that importing one
module of the package (the stdlib-only registry, the language encoders) loads only it.
"""
from __future__ import annotations

import importlib
from typing import Any

__all__ = ["FeatureExtractor", "FeatureModelUnavailable", "expected_description", "extractor_key", "make_extractor",
           "require_feature_models"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module("dnact_rl.features.base"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
