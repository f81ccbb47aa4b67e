"""Voxelisation: points land in the right voxel with the right means; masks, bounds and batches behave."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.data.voxelize import VOXEL_CHANNELS, voxelize, voxelize_observation

BOUNDS = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))  # 1 m cube: voxel i covers [lo + i/R, lo + (i+1)/R)


def test_known_point_lands_in_right_voxel_with_mean_colour():
    R = 10
    pts = torch.tensor([[[0.12, -0.31, 0.47], [0.18, -0.39, 0.41], [-0.45, 0.45, 0.95]]])
    rgb = torch.tensor([[[1.0, 0.0, 0.2], [0.0, 1.0, 0.4], [0.3, 0.3, 0.3]]])
    grid = voxelize(pts, rgb, None, BOUNDS, R)
    assert grid.shape == (1, 10, R, R, R) and len(VOXEL_CHANNELS) == 10
    v = grid[0, :, 6, 1, 4]  # x: 0.12, 0.18 → 6; y: -0.31, -0.39 → 1; z: 0.47, 0.41 → 4
    torch.testing.assert_close(v[0:3], torch.tensor([0.15, -0.35, 0.44]))
    torch.testing.assert_close(v[3:6], torch.tensor([0.5, 0.5, 0.3]))
    assert v[6] == 1.0
    torch.testing.assert_close(v[7:10], torch.tensor([6.5, 1.5, 4.5]) / R)
    assert grid[0, 6, 0, 9, 9] == 1.0 and grid[0, 6].sum() == 2.0  # two occupied voxels
    empty = grid[0, :, 3, 3, 3]
    assert torch.all(empty[:7] == 0) and torch.allclose(empty[7:], torch.tensor([0.35, 0.35, 0.35]))


def test_masked_and_out_of_bounds_points_are_ignored():
    pts = torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.0, 1.5], [0.01, 0.01, 0.51], [float("nan"), 0.0, 0.5]]])
    rgb = torch.ones(1, 4, 3)
    mask = torch.tensor([[True, True, False, True]])
    grid = voxelize(pts, rgb, mask, BOUNDS, 4)
    assert grid[0, 6].sum() == 1.0
    torch.testing.assert_close(grid[0, 0:3, 2, 2, 2], torch.tensor([0.0, 0.0, 0.5]))


def test_non_finite_points_leave_every_voxel_finite():
    """A NaN or infinite point, masked or not, adds nothing anywhere (it once poisoned voxel 0's mean through NaN · 0)."""
    nan, inf = float("nan"), float("inf")
    pts = torch.tensor([[[nan, nan, nan], [0.0, inf, 0.5], [-inf, 0.0, 0.5], [0.2, 0.2, 0.2], [nan, 0.0, 0.0]]])
    grid = voxelize(pts, torch.ones(1, 5, 3), torch.tensor([[True, True, True, True, False]]), BOUNDS, 4)
    assert torch.isfinite(grid).all()
    assert grid[0, 6].sum() == 1.0 and grid[0, 6, 2, 2, 0] == 1.0
    torch.testing.assert_close(grid[0, 0:3, 2, 2, 0], torch.tensor([0.2, 0.2, 0.2]))


def test_upper_face_point_goes_to_last_voxel():
    grid = voxelize(torch.tensor([[[0.5, 0.5, 1.0]]]), torch.ones(1, 1, 3), None, BOUNDS, 5)
    assert grid[0, 6, 4, 4, 4] == 1.0


def test_batch_elements_are_voxelised_independently():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 500, 3, generator=g) - torch.tensor([0.5, 0.5, 0.0])
    rgb = torch.rand(3, 500, 3, generator=g)
    mask = torch.rand(3, 500, generator=g) > 0.3
    batched = voxelize(pts, rgb, mask, BOUNDS, 8)
    for b in range(3):
        torch.testing.assert_close(batched[b], voxelize(pts[b:b + 1], rgb[b:b + 1], mask[b:b + 1], BOUNDS, 8)[0])


def test_uint8_colours_are_rescaled_to_unit_range():
    pts = torch.tensor([[[0.0, 0.0, 0.5]]])
    grid = voxelize(pts, torch.tensor([[[255, 0, 51]]], dtype=torch.uint8), None, BOUNDS, 2)
    torch.testing.assert_close(grid[0, 3:6, 1, 1, 1], torch.tensor([1.0, 0.0, 0.2]))


def test_voxelize_observation_fuses_all_cameras():
    g = torch.Generator().manual_seed(1)
    point_map = torch.rand(2, 3, 4, 5, 3, generator=g) - torch.tensor([0.5, 0.5, 0.0])  # (K, C, H, W, 3)
    mask = torch.rand(2, 3, 4, 5, generator=g) > 0.5
    rgb = torch.randint(0, 256, (2, 3, 4, 5, 3), generator=g, dtype=torch.uint8)
    grid = voxelize_observation(point_map, mask, rgb, BOUNDS, 6)
    flat = voxelize(point_map.reshape(2, -1, 3), rgb.reshape(2, -1, 3), mask.reshape(2, -1), BOUNDS, 6)
    torch.testing.assert_close(grid, flat)
    assert grid[:, 6].sum() <= mask.sum() and grid[:, 6].sum() > 0


@pytest.mark.parametrize("points,rgb,mask,match", [
    (torch.zeros(4096, 6), torch.zeros(4096, 6), None, r"points of shape \(B, N, 3\)"),
    (torch.zeros(1, 5, 3), torch.zeros(1, 4, 3), None, "rgb of shape"),
    (torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(5, dtype=torch.bool), "mask of shape"),
])
def test_bad_inputs_raise_clear_errors(points, rgb, mask, match):
    with pytest.raises(ValueError, match=match):
        voxelize(points, rgb, mask, BOUNDS, 4)


def test_bad_bounds_raise():
    with pytest.raises(ValueError, match="lower < upper"):
        voxelize(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), None, ((0, 0, 0), (1, -1, 1)), 4)


@pytest.mark.parametrize("lead", [(1,), (3,), (2, 2)])
def test_channels_last_grid_holds_the_same_values_in_channels_last_memory(lead):
    """``channels_last=True``: the values of the channel-first grid, each voxel's 10 channels adjacent in memory —
    with a batch of 1 too, whose batch stride oneDNN reads (a restrided size-1 dim made it copy the grid)."""
    g = torch.Generator().manual_seed(2)
    point_map = torch.rand(*lead, 2, 4, 5, 3, generator=g) - torch.tensor([0.5, 0.5, 0.0])
    mask = torch.rand(*lead, 2, 4, 5, generator=g) > 0.3
    rgb = torch.randint(0, 256, (*lead, 2, 4, 5, 3), generator=g, dtype=torch.uint8)
    first = voxelize_observation(point_map, mask, rgb, BOUNDS, 6)
    last = voxelize_observation(point_map, mask, rgb, BOUNDS, 6, channels_last=True)
    assert torch.equal(first, last) and first.is_contiguous()
    assert last.stride()[-4:] == (1, 10 * 36, 60, 10)  # channel, x, y, z: a voxel's channels adjacent
    if len(lead) == 1:  # the batch stride oneDNN sees too: 10·R³
        assert last.stride()[0] == 10 * 6 ** 3 and last.is_contiguous(memory_format=torch.channels_last_3d)
