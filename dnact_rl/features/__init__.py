"""2D foundation-model feature extractors and language encoders behind one interface.

``make_extractor(cfg)`` → :class:`~dnact_rl.features.base.FeatureExtractor`
(``forward(images (B, H, W, 3) uint8, texts) → (B, feature_dim, H, W)``);
``dnact_rl.features.language.make_language_encoder(cfg)`` → sentence embeddings;
``storage.feature_cache`` caches the features of a demo store.
"""
from __future__ import annotations

from dnact_rl.features.base import (
    FeatureExtractor,
    FeatureModelUnavailable,
    expected_description,
    extractor_key,
    make_extractor,
)

__all__ = ["FeatureExtractor", "FeatureModelUnavailable", "expected_description", "extractor_key", "make_extractor"]
