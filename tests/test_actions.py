"""Action normalisation (invertible, bounds-based) and the padded action sequence ACTION_SEQ."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl.actions import action_sequences, denormalize_action, normalize_action

BOUNDS = ((-0.45, -0.5, -0.05), (0.55, 0.5, 0.95))


def _actions(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOUNDS[0]), torch.tensor(BOUNDS[1])
    trans = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    q = q * torch.sign(q[:, 1:2])  # the reference hemisphere: x >= 0
    flags = torch.randint(0, 2, (n, 2), generator=g).float()
    return torch.cat([trans, q, flags], -1)


def test_normalize_maps_bounds_to_unit_cube_and_flags_to_pm1():
    a = torch.tensor([[-0.45, -0.5, -0.05, 1, 0, 0, 0, 0, 1], [0.55, 0.5, 0.95, 1, 0, 0, 0, 1, 0]])
    n = normalize_action(a, BOUNDS)
    assert torch.allclose(n[0, :3], -torch.ones(3)) and torch.allclose(n[1, :3], torch.ones(3))
    assert n[0, 7:].tolist() == [-1, 1] and n[1, 7:].tolist() == [1, -1]


def test_normalize_denormalize_round_trip():
    a = _actions(100)
    back = denormalize_action(normalize_action(a, BOUNDS), BOUNDS)
    assert torch.allclose(back, a, atol=1e-6)
    assert np.allclose(denormalize_action(normalize_action(a.numpy(), BOUNDS), BOUNDS), a.numpy(), atol=1e-6)


def test_normalize_fixes_quaternion_sign():
    a = _actions(10)
    flipped = a.clone()
    flipped[:, 3:7] *= -1
    assert torch.allclose(normalize_action(flipped, BOUNDS), normalize_action(a, BOUNDS), atol=1e-6)


def test_near_top_down_quaternions_do_not_flip_sign():
    # gripper pointing down, tilted by +-0.01 rad about y: w ~ 0 changes sign between the two
    c, sn = np.cos(0.005), np.sin(0.005)
    a = torch.zeros(2, 9)
    a[0, 3:7] = torch.tensor([sn * 1e-3, c, 0.0, sn])
    a[1, 3:7] = torch.tensor([-sn * 1e-3, c, 0.0, -sn])
    a[1, 3:7] *= -1 if a[1, 3] < 0 else 1  # stored convention w >= 0
    n = normalize_action(a, BOUNDS)
    assert (n[0, 3:7] - n[1, 3:7]).norm() < 0.02


def test_denormalize_binarize_thresholds_flags():
    n = torch.tensor([0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.3, -0.2])
    out = denormalize_action(n, BOUNDS, binarize=True)
    assert out[7:].tolist() == [1.0, 0.0]
    assert torch.allclose(out[3:7], torch.tensor([1.0, 0, 0, 0]))


def test_action_sequences_are_next_T_targets_padded_with_last():
    a = _actions(5)
    seq = action_sequences(a, 4, BOUNDS)
    assert seq.shape == (5, 4, 9) and seq.dtype == torch.float32
    n = normalize_action(a, BOUNDS)
    assert torch.allclose(seq[0], n[0:4])
    assert torch.allclose(seq[2], torch.cat([n[2:5], n[4:5]]))
    assert torch.allclose(seq[4], n[4:5].expand(4, 9))
    for j in range(5):
        assert torch.allclose(seq[j, 0], n[j])  # the first entry is the sample's own target


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"expected action of shape \(\.\.\., 9\), got \(4, 8\)"):
        normalize_action(torch.zeros(4, 8), BOUNDS)
    with pytest.raises(ValueError, match="lower < upper"):
        normalize_action(torch.zeros(9), ((0, 0, 0), (1, -1, 1)))
    with pytest.raises(ValueError, match="horizon"):
        action_sequences(_actions(3), 0, BOUNDS)
    with pytest.raises(ValueError, match=r"expected targets of shape \(K, 9\)"):
        action_sequences(torch.zeros(9), 2, BOUNDS)
