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
