"""Fusion decoder: per-point (v_s, v_p, language, proprio) → v_f."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.config import FusionConfig
from dnact_rl.modules.fusion import FusionDecoder

CFG = FusionConfig(language_proj_dim=8, proprio_dim=4, fused_dim=32, sa_points=(32, 8), sa_widths=(16, 24), sa_radius=(0.2, 0.4), num_neighbors=8)


def _inputs(*lead, n=64, ds=6):
    return dict(xyz=torch.rand(*lead, n, 3), point_features=torch.randn(*lead, n, 5), lang_emb=torch.randn(*lead, 10),
                proprio=torch.randn(*lead, 18), semantic_features=torch.randn(*lead, n, ds))


def test_fused_feature_shape_for_any_leading_batch():
    dec = FusionDecoder(CFG, semantic_dim=6, point_dim=5, language_embed_dim=10, proprio_in_dim=18)
    assert dec(**_inputs(3)).shape == (3, 32)
    x = _inputs(2, 3)
    out = dec(**x)
    assert out.shape == (2, 3, 32)
    one = {k: v[1, 2] for k, v in x.items()}
    assert torch.allclose(dec(**one), out[1, 2], atol=1e-5)


def test_fused_feature_depends_on_every_input():
    torch.manual_seed(0)
    dec = FusionDecoder(CFG, semantic_dim=6, point_dim=5, language_embed_dim=10, proprio_in_dim=18)
    x = {k: v.requires_grad_(k != "xyz") for k, v in _inputs(2).items()}
    dec(**x).sum().backward()
    for k in ("point_features", "lang_emb", "proprio", "semantic_features"):
        assert x[k].grad.abs().sum() > 0, k


def test_learning_from_scratch_variant_has_no_semantic_input():
    dec = FusionDecoder(CFG, semantic_dim=0, point_dim=5, language_embed_dim=10, proprio_in_dim=18)
    x = _inputs(2)
    x.pop("semantic_features")
    assert dec(**x).shape == (2, 32)
    assert dec.input_dim == 5 + 8 + 4
    with pytest.raises(ValueError, match="built without semantic features"):
        dec(**_inputs(2))


def test_bad_shapes_are_named():
    dec = FusionDecoder(CFG, semantic_dim=6, point_dim=5, language_embed_dim=10, proprio_in_dim=18)
    x = _inputs(2)
    x["lang_emb"] = torch.randn(2, 9)
    with pytest.raises(ValueError, match=r"expected lang_emb of shape \(2, 10\)"):
        dec(**x)
    x = _inputs(2)
    x["semantic_features"] = None
    with pytest.raises(ValueError, match="expects semantic_features"):
        dec(**x)
