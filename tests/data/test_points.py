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


def _table_scene(n_table: int = 900, n_object: int = 100):
    """(1, n, 1, 3) point map: a table at z = 0 and a few object points 5 cm above it."""
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(n_table + n_object, 2, generator=g) - 0.5
    z = torch.cat([torch.zeros(n_table), torch.full((n_object,), 0.05)])
    pm = torch.cat([xy, z[:, None]], -1).reshape(1, -1, 1, 3)
    return pm, torch.ones(pm.shape[:-1], dtype=torch.bool), torch.zeros(pm.shape, dtype=torch.uint8)


def test_above_table_fraction_draws_that_share_above_the_table():
    pm, mask, rgb = _table_scene()
    uniform, _ = sample_points(pm, mask, rgb, 200, torch.Generator().manual_seed(1))
    assert int((uniform[:, 2] > 0.01).sum()) < 40  # ~10 % of a uniform draw is above the table
    pts, _ = sample_points(pm, mask, rgb, 200, torch.Generator().manual_seed(1), above_fraction=0.4)
    assert int((pts[:, 2] > 0.01).sum()) == 80 and pts.unique(dim=0).shape[0] == 200  # exact share, no repeats
    again, _ = sample_points(pm, mask, rgb, 200, torch.Generator().manual_seed(1), above_fraction=0.4)
    assert torch.equal(pts, again)


def test_above_table_fraction_takes_what_exists_and_fills_from_the_table():
    pm, mask, rgb = _table_scene(n_table=900, n_object=10)
    pts, _ = sample_points(pm, mask, rgb, 100, torch.Generator().manual_seed(2), above_fraction=0.5)
    assert pts.shape == (100, 3) and int((pts[:, 2] > 0.01).sum()) == 10
    with pytest.raises(ValueError, match=r"above_fraction must be in \[0, 1\]"):
        sample_points(pm, mask, rgb, 10, above_fraction=1.5)
