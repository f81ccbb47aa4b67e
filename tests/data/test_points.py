"""Point sampling: only valid pixels, deterministic per keyframe, fixed size even when few are valid."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl.data.points import point_seed, sample_points


def _obs(C=2, H=8, W=8, seed=0):
    rng = np.random.default_rng(seed)
    pm = rng.uniform(-1, 1, (C, H, W, 3)).astype(np.float32)
    mask = rng.uniform(size=(C, H, W)) > 0.5
    rgb = rng.integers(0, 256, (C, H, W, 3), dtype=np.uint8)
    return pm, mask, rgb


def test_samples_only_valid_points_with_their_colours():
    pm, mask, rgb = _obs()
    pts, col = sample_points(pm, mask, rgb, 20, torch.Generator().manual_seed(0))
    assert pts.shape == (20, 3) and col.shape == (20, 3)
    assert pts.dtype == torch.float32 and col.dtype == torch.float32
    valid = {tuple(p): tuple(c) for p, c in zip(pm[mask].tolist(), (rgb[mask] / 255.0).tolist())}
    for p, c in zip(pts.tolist(), col.tolist()):
        key = min(valid, key=lambda v: sum((a - b) ** 2 for a, b in zip(v, p)))
        assert np.allclose(key, p) and np.allclose(valid[key], c, atol=1e-6)
    assert len({tuple(p) for p in pts.tolist()}) == 20  # without replacement
    assert 0.0 <= col.min() and col.max() <= 1.0


def test_same_seed_same_points_different_keyframe_different_points():
    pm, mask, rgb = _obs()
    g = lambda k: torch.Generator().manual_seed(point_seed("task/ep0", k))  # noqa: E731
    a, _ = sample_points(pm, mask, rgb, 16, g(0))
    b, _ = sample_points(pm, mask, rgb, 16, g(0))
    c, _ = sample_points(pm, mask, rgb, 16, g(1))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert point_seed("task/ep0", 0) == point_seed("task/ep0", 0) != point_seed("task/ep1", 0)


def test_fewer_valid_points_than_requested_uses_each_and_repeats():
    pm, _, rgb = _obs()
    mask = np.zeros(pm.shape[:-1], bool)
    mask[0, 0, :5] = True
    pts, _ = sample_points(pm, mask, rgb, 12, torch.Generator().manual_seed(0))
    assert pts.shape == (12, 3)
    got = {tuple(p) for p in pts.tolist()}
    assert got == {tuple(p) for p in pm[0, 0, :5].tolist()}


def test_bad_inputs_are_named():
    pm, mask, rgb = _obs()
    with pytest.raises(ValueError, match=r"expected point_map of shape \(C, H, W, 3\)"):
        sample_points(pm[0], mask, rgb, 4)
    with pytest.raises(ValueError, match="point_mask"):
        sample_points(pm, mask[:1], rgb, 4)
    with pytest.raises(ValueError, match="no valid pixel"):
        sample_points(pm, np.zeros_like(mask), rgb, 4)
    with pytest.raises(ValueError, match="num_points"):
        sample_points(pm, mask, rgb, 0)
