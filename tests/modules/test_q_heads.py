"""Policy MLP: translation head and the shared rotation / open / collision head."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.modules.q_heads import PolicyMLP

BOUNDS = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))


def test_output_shapes_any_leading_batch():
    head = PolicyMLP(16, 32, 72, BOUNDS)
    q_trans, q_rot, q_open, q_col = head(torch.randn(2, 3, 16))
    assert q_trans.shape == (2, 3, 3) and q_rot.shape == (2, 3, 3, 72)
    assert q_open.shape == (2, 3, 2) and q_col.shape == (2, 3, 2)
    assert head(torch.randn(16))[1].shape == (3, 72)


def test_translation_and_discrete_heads_are_separate_mlps():
    head = PolicyMLP(16, 32, 72, BOUNDS)
    q_trans, q_rot, q_open, q_col = head(torch.randn(4, 16))
    q_trans.sum().backward()
    assert all(p.grad is not None for p in head.translation.parameters())
    assert all(p.grad is None for p in head.discrete.parameters())
    head.zero_grad(set_to_none=True)
    _, q_rot, q_open, q_col = head(torch.randn(4, 16))
    (q_rot.sum() + q_open.sum() + q_col.sum()).backward()
    assert all(p.grad is None for p in head.translation.parameters())


def test_translation_is_mapped_from_unit_cube_to_workspace():
    head = PolicyMLP(4, 8, 72, BOUNDS)
    with torch.no_grad():
        last = head.translation.mlp[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([1.0, -1.0, 0.0]))
    assert torch.allclose(head(torch.randn(4))[0], torch.tensor([0.5, -0.5, 0.5]))


def test_wrong_feature_size_is_named():
    with pytest.raises(ValueError, match=r"expected fused_feature of shape \(\.\.\., 16\)"):
        PolicyMLP(16, 32, 72, BOUNDS)(torch.randn(2, 15))


def _vote_head(semantic_dim: int = 0) -> PolicyMLP:
    return PolicyMLP(16, 32, 72, BOUNDS, translation="point_vote", point_dim=8, semantic_dim=semantic_dim, vote_offset=0.05)


def test_point_vote_shapes_and_any_leading_batch():
    head = _vote_head(semantic_dim=4)
    q_trans, q_rot, q_open, q_col, logits = head(torch.randn(2, 3, 16), torch.rand(2, 3, 50, 3), torch.rand(2, 3, 50, 3),
                                                 torch.randn(2, 3, 50, 8), torch.randn(2, 3, 50, 4))
    assert q_trans.shape == (2, 3, 3) and q_rot.shape == (2, 3, 3, 72) and q_open.shape == (2, 3, 2)
    assert logits.shape == (2, 3, 50)  # one vote logit per point


def test_point_vote_moves_exactly_with_the_points():
    """Same features, shifted points → the translation shifts by the same vector."""
    torch.manual_seed(0)
    head = _vote_head()
    fused, xyz, rgb, feats = torch.randn(4, 16), torch.rand(4, 30, 3), torch.rand(4, 30, 3), torch.randn(4, 30, 8)
    shift = torch.tensor([0.3, -0.2, 0.1])
    a, b = head(fused, xyz, rgb, feats)[0], head(fused, xyz + shift, rgb, feats)[0]
    assert torch.allclose(b - a, shift.expand(4, 3), atol=1e-5)


def test_point_vote_stays_within_offset_of_the_points():
    torch.manual_seed(1)
    head = _vote_head()
    xyz = torch.rand(8, 20, 3)
    q = head(torch.randn(8, 16) * 10, xyz, torch.rand(8, 20, 3), torch.randn(8, 20, 8) * 10)[0]
    assert (q >= xyz.amin(1) - 0.05 - 1e-6).all() and (q <= xyz.amax(1) + 0.05 + 1e-6).all()


def test_point_vote_gradients_reach_points_features_and_fused():
    head = _vote_head(semantic_dim=4)
    fused = torch.randn(2, 16, requires_grad=True)
    feats, sem = torch.randn(2, 10, 8, requires_grad=True), torch.randn(2, 10, 4, requires_grad=True)
    head(fused, torch.rand(2, 10, 3), torch.rand(2, 10, 3), feats, sem)[0].sum().backward()
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in (fused, feats, sem))


def test_point_vote_missing_or_wrong_inputs_are_named():
    head = _vote_head(semantic_dim=4)
    with pytest.raises(ValueError, match="needs the points"):
        head(torch.randn(2, 16))
    with pytest.raises(ValueError, match="needs semantic_features"):
        head(torch.randn(2, 16), torch.rand(2, 10, 3), torch.rand(2, 10, 3), torch.randn(2, 10, 8))
    with pytest.raises(ValueError, match=r"expected point features of shape \(2, 10, 15\)"):
        head(torch.randn(2, 16), torch.rand(2, 10, 3), torch.rand(2, 10, 3), torch.randn(2, 10, 7), torch.randn(2, 10, 4))
    with pytest.raises(ValueError, match="expected point_rgb"):
        head(torch.randn(2, 16), torch.rand(2, 10, 3), torch.rand(2, 9, 3), torch.randn(2, 10, 8), torch.randn(2, 10, 4))
    with pytest.raises(ValueError, match="translation must be"):
        PolicyMLP(16, 32, 72, BOUNDS, translation="voxel")


# ----------------------------------------------------------------------------- language that selects
def test_instruction_whitening_makes_near_parallel_instructions_equally_distinct():
    """Three embeddings at cosine ≈ 0.96 map to codes at equal pairwise distance with unit mean squared norm."""
    from dnact_rl.modules.q_heads import InstructionWhitening

    torch.manual_seed(0)
    base = torch.nn.functional.normalize(torch.randn(32), dim=0)
    raw = torch.nn.functional.normalize(base + 0.2 * torch.nn.functional.normalize(torch.randn(3, 32), dim=-1), dim=-1)
    assert (raw @ raw.T).min() > 0.9
    white = InstructionWhitening(32).fit(torch.cat([raw, raw[:1]]))  # a repeated row counts once
    codes = white(raw)
    d = torch.cdist(codes, codes)
    off = d[~torch.eye(3, dtype=torch.bool)]
    assert torch.allclose(off, off[0].expand_as(off), rtol=1e-4)
    assert torch.allclose(codes.pow(2).sum(-1).mean(), torch.tensor(1.0), rtol=1e-4)
    assert bool(white.fitted) and white(raw[0]).shape == (32,)  # any leading shape


def test_instruction_whitening_statistics_round_trip_through_the_state_dict():
    from dnact_rl.modules.q_heads import InstructionWhitening

    a = InstructionWhitening(8).fit(torch.randn(4, 8))
    b = InstructionWhitening(8)
    x = torch.randn(5, 8)
    assert torch.allclose(b(x), x)  # unfitted: identity
    b.load_state_dict(a.state_dict())
    assert torch.allclose(a(x), b(x))


def test_instruction_whitening_rejects_wrong_shapes():
    from dnact_rl.modules.q_heads import InstructionWhitening

    with pytest.raises(ValueError, match=r"expected instruction embeddings of shape \(n, 8\)"):
        InstructionWhitening(8).fit(torch.randn(3, 7))
    with pytest.raises(ValueError, match=r"expected lang_emb of shape \(\.\.\., 8\)"):
        InstructionWhitening(8)(torch.randn(2, 9))


def _film_head() -> PolicyMLP:
    return PolicyMLP(16, 32, 72, BOUNDS, translation="point_vote", point_dim=8, vote_offset=0.05, film_dim=6, pooled_heads=True)


def test_language_film_starts_neutral_and_then_lets_the_instruction_move_the_vote():
    torch.manual_seed(2)
    head = _film_head()
    fused, xyz, rgb, feats = torch.randn(2, 16), torch.rand(2, 30, 3), torch.rand(2, 30, 3), torch.randn(2, 30, 8)
    l1, l2 = torch.randn(2, 6), torch.randn(2, 6)
    assert torch.allclose(head(fused, xyz, rgb, feats, lang=l1)[0], head(fused, xyz, rgb, feats, lang=l2)[0])  # zero-init FiLM
    with torch.no_grad():
        head.translation.film.weight.normal_()
    assert not torch.allclose(head(fused, xyz, rgb, feats, lang=l1)[0], head(fused, xyz, rgb, feats, lang=l2)[0])
    q = head(fused, xyz, rgb, feats, lang=l1)
    q[0].sum().backward()
    assert head.translation.film.weight.grad.abs().sum() > 0


def test_pooled_heads_make_rotation_depend_on_the_voted_points():
    torch.manual_seed(3)
    head = _film_head()
    fused, xyz, rgb = torch.randn(2, 16), torch.rand(2, 30, 3), torch.rand(2, 30, 3)
    lang = torch.randn(2, 6)
    a = head(fused, xyz, rgb, torch.randn(2, 30, 8), lang=lang)[1]
    b = head(fused, xyz, rgb, torch.randn(2, 30, 8), lang=lang)[1]
    assert not torch.allclose(a, b)  # same v_f, other point features → other rotation logits


def test_language_film_needs_the_instruction_and_the_vote():
    with pytest.raises(ValueError, match="language code of shape"):
        _film_head()(torch.randn(2, 16), torch.rand(2, 10, 3), torch.rand(2, 10, 3), torch.randn(2, 10, 8))
    with pytest.raises(ValueError, match="need translation='point_vote'"):
        PolicyMLP(16, 32, 72, BOUNDS, film_dim=6)


def test_point_vote_translation_stays_float32_under_bf16_autocast():
    """Scores, offsets and the voted translation are float32 under autocast (only the hidden matmuls are bfloat16),
    and they stay close to the float32 forward."""
    torch.manual_seed(0)
    head = PolicyMLP(16, 32, 72, BOUNDS, translation="point_vote", point_dim=8, vote_offset=0.05, pooled_heads=True)
    args = (torch.randn(3, 16), torch.rand(3, 60, 3), torch.rand(3, 60, 3), torch.randn(3, 60, 8))
    full = head(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = head(*args)
    assert half[0].dtype == torch.float32 and half[4].dtype == torch.float32
    assert torch.allclose(half[0], full[0], atol=5e-3)  # metres: the points stay float32, only the offsets round
