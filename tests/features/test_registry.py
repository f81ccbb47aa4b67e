"""The feature-extractor registry binds every name config and the CLI accept, and no other, to its class."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from dnact_rl import config
from dnact_rl.config import FeatureConfig
from dnact_rl.features import FeatureExtractor, expected_description, make_extractor
from dnact_rl.features import registry
from dnact_rl.features.base import extractor_class


@pytest.mark.parametrize("name", list(registry.EXTRACTORS))
def test_every_entry_names_a_feature_extractor_of_that_name(name):
    cls = extractor_class(name)
    assert issubclass(cls, FeatureExtractor) and cls.name == name
    assert cls.default_model() == registry.EXTRACTORS[name].default_model


def test_config_and_cli_choices_are_the_registry():
    assert config.FEATURE_EXTRACTORS == tuple(registry.EXTRACTORS)
    from dnact_rl.cli import build_parser

    parser = build_parser()
    for name in registry.EXTRACTORS:
        args = parser.parse_args(["extract-features", "--demos", "d", "--out", "o", "--extractor", name])
        assert args.extractor == name
    with pytest.raises(SystemExit):
        parser.parse_args(["extract-features", "--demos", "d", "--out", "o", "--extractor", "resnet"])


def test_reading_the_registry_imports_no_torch():
    code = "import sys, dnact_rl.config, dnact_rl.features.registry; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_unknown_extractor_is_an_error_listing_the_registry():
    with pytest.raises(registry.UnknownExtractorError, match="available: .*efficientnet"):
        registry.extractor_entry("resnet")


class _MeanColour(FeatureExtractor):
    """A toy extractor: the image's colour, a 3-channel raw feature at 1/4 resolution."""

    name = "mean-colour"

    def __init__(self, model: str | None = None, feature_dim: int = 8, layers=(), input_size: int = 0, projection_seed: int = 0):
        super().__init__(feature_dim, 3, projection_seed=projection_seed, model_id=self.expected_model_id(model),
                         requested_layers=layers, requested_input_size=input_size)

    def raw_features(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(images, 4)


def test_a_config_name_and_one_registry_entry_add_an_extractor(monkeypatch):
    entry = registry.ExtractorEntry(f"{__name__}:_MeanColour", "toy/mean-colour")
    monkeypatch.setattr(config, "FEATURE_EXTRACTORS", (*config.FEATURE_EXTRACTORS, "mean-colour"))
    monkeypatch.setitem(registry.EXTRACTORS, "mean-colour", entry)
    cfg = FeatureConfig(extractor="mean-colour", feature_dim=8)
    ex = make_extractor(cfg)
    assert isinstance(ex, _MeanColour) and ex.model_id == "toy/mean-colour"
    assert ex.describe() == expected_description(cfg)
    out = ex(torch.zeros(2, 16, 16, 3, dtype=torch.uint8))
    assert out.shape == (2, 8, 16, 16)
