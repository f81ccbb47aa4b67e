"""2D foundation-model feature extractors and language encoders behind one interface.

``make_extractor(cfg)`` → :class:`~dnact_rl.features.base.FeatureExtractor`
(``forward(images (B, H, W, 3) uint8, texts) → (B, feature_dim, H, W)``), the class named by
``cfg.extractor`` in :mod:`dnact_rl.features.registry`;
``dnact_rl.features.language.make_language_encoder(cfg)`` → sentence embeddings;
``storage.feature_cache`` caches the features of a demo store.

The names below load :mod:`dnact_rl.features.base` (and torch) on first use, so that
``dnact_rl.config`` can read the registry without importing torch.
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
