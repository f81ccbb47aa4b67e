"""The feature-extractor registry: extractor name → class (by import path) and default model.

The names are :data:`dnact_rl.config.FEATURE_EXTRACTORS` (what ``features.extractor`` may be and
the CLI's ``--extractor`` / ``--features`` choices; the config sits below the extractors, so it
holds the names and this module the rest), in the same order. Stdlib only: reading it imports no
torch or backbone. :func:`dnact_rl.features.make_extractor` and
:func:`dnact_rl.features.expected_description` look the class up here and call its
``from_config`` / ``expected_model_id`` (see :class:`dnact_rl.features.base.FeatureExtractor`).

Adding an extractor is its name in ``FEATURE_EXTRACTORS``, one entry below and its module: a
``FeatureExtractor`` subclass whose ``name`` is the entry's key.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

from dnact_rl.errors import DNActError


class UnknownExtractorError(DNActError, ValueError):
    """``features.extractor`` names no registered extractor."""


@dataclass(frozen=True)
class ExtractorEntry:
    """One registered extractor.

    cls: ``"package.module:ClassName"`` of the ``FeatureExtractor`` subclass;
    default_model: the Hugging Face hub id loaded when ``features.model_path`` is unset
    (``None``: the extractor has packaged weights and no hub model).
    """

    cls: str
    default_model: str | None = None

    def load_class(self) -> type:
        module, _, name = self.cls.partition(":")
        return getattr(importlib.import_module(module), name)


#: Every extractor of ``config.FEATURE_EXTRACTORS``, in its order; the first is the offline default.
EXTRACTORS: dict[str, ExtractorEntry] = {
    "efficientnet": ExtractorEntry("dnact_rl.features.efficientnet:EfficientNetExtractor"),
    "stable-diffusion": ExtractorEntry("dnact_rl.features.stable_diffusion:StableDiffusionExtractor",
                                       "stable-diffusion-v1-5/stable-diffusion-v1-5"),
    "clip": ExtractorEntry("dnact_rl.features.clip:CLIPExtractor", "openai/clip-vit-base-patch16"),
    "dinov2": ExtractorEntry("dnact_rl.features.dinov2:DINOv2Extractor", "facebook/dinov2-base"),
}


def extractor_entry(name: str) -> ExtractorEntry:
    """The registry entry of ``name``; an unknown name is an error listing the registered ones."""
    try:
        return EXTRACTORS[name]
    except KeyError:
        raise UnknownExtractorError(f"unknown feature extractor {name!r}; available: {list(EXTRACTORS)}") from None
