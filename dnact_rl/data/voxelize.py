"""Point cloud → voxel grid: the input of the 3D encoder (paper: 100³ × 10).

Channel layout of the grid returned by :func:`voxelize` (``VOXEL_CHANNELS``), following
PerAct / GNFactor:

====  =====================================================================
0-2   mean world xyz (metres) of the points that fall in the voxel
3-5   mean RGB in [0, 1] of those points
6     occupancy: 1 where at least one point fell in the voxel, else 0
7-9   normalised voxel-centre coordinates ``(i + 0.5) / R`` along x, y, z, in (0, 1)
====  =====================================================================

Empty voxels are 0 in channels 0-6; channels 7-9 are filled everywhere. The spatial axes
are ordered ``(X, Y, Z)``: ``grid[b, c, i, j, k]`` is the voxel whose lower corner is
``lower + (i, j, k) * voxel_size``. :func:`dnact_rl.modules.nerf.sample_volume` reads
volumes with that same layout.

Voxel ``i`` along an axis covers ``[lower + i·s, lower + (i+1)·s)`` with
``s = (upper - lower) / R``; a point exactly on the upper face goes to the last voxel.
Points outside the bounds, not finite or with ``mask == False`` are ignored. Everything is one
``index_add`` over the batch's points inside the grid (no python loop over points).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

#: Names of the 10 voxel channels, in order.
VOXEL_CHANNELS = ("mean_x", "mean_y", "mean_z", "mean_r", "mean_g", "mean_b", "occupancy", "index_x", "index_y", "index_z")

BoundsLike = Tensor | Sequence[Sequence[float]]


def as_bounds(bounds: BoundsLike, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """``((x0, y0, z0), (x1, y1, z1))`` (or a (2, 3) tensor) → (2, 3) tensor, checked lower < upper."""
    b = torch.as_tensor(bounds, dtype=dtype, device=device)
    if b.shape != (2, 3):
        raise ValueError(f"expected bounds of shape (2, 3) ((x0,y0,z0),(x1,y1,z1)), got {tuple(b.shape)}")
    if not bool((b[0] < b[1]).all()):
        raise ValueError(f"expected bounds with lower < upper on every axis, got {b.tolist()}")
    return b


def voxelize(points: Tensor, rgb: Tensor, mask: Tensor | None, bounds: BoundsLike, resolution: int,
             channels_last: bool = False) -> Tensor:
    """Average points and colours into a ``resolution³`` grid with 10 channels.

    Args:
        points: (B, N, 3) float world xyz.
        rgb: (B, N, 3) float colours in [0, 1] (uint8 0-255 is accepted and rescaled).
        mask: (B, N) bool, True for valid points; ``None`` = all valid.
        bounds: workspace ``((x0, y0, z0), (x1, y1, z1))`` in metres (``cfg.env.bounds``).
        resolution: R voxels per axis (``cfg.voxel.resolution``).
        channels_last: the same values in ``torch.channels_last_3d`` memory (a voxel's 10 channels adjacent), the
            layout :class:`dnact_rl.modules.voxel_unet3d.FoldedUNet3D` runs in; channel-first otherwise.

    Returns:
        (B, 10, R, R, R) float32 grid, channel layout in the module docstring.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"expected points of shape (B, N, 3), got {tuple(points.shape)}")
    if rgb.shape != points.shape:
        raise ValueError(f"expected rgb of shape {tuple(points.shape)} (like points), got {tuple(rgb.shape)}")
    if mask is None:
        mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    if mask.shape != points.shape[:2]:
        raise ValueError(f"expected mask of shape {tuple(points.shape[:2])} (B, N), got {tuple(mask.shape)}")
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution <= 0:
        raise ValueError(f"expected a positive int resolution, got {resolution!r}")
    B, N, _ = points.shape
    R = resolution
    device = points.device
    b = as_bounds(bounds, device=device)
    lower, upper = b[0], b[1]
    points = points.to(torch.float32)
    colours = rgb.to(torch.float32) / 255.0 if rgb.dtype == torch.uint8 else rgb.to(torch.float32)

    # NaN and ±inf compare False, so the bounds test also drops non-finite points
    inside = mask.to(torch.bool) & ((points >= lower) & (points <= upper)).all(-1)
    batch, point = inside.nonzero(as_tuple=True)  # only the points that land in the grid are scattered
    rows = batch * N + point
    pts = points.reshape(-1, 3).index_select(0, rows)
    idx = ((pts - lower) / (upper - lower) * R).floor().long().clamp_(0, R - 1)  # (M, 3)
    voxel = (idx[:, 0] * R + idx[:, 1]) * R + idx[:, 2]  # (M,)
    values = torch.cat([pts, colours.reshape(-1, 3).index_select(0, rows), torch.ones(len(pts), 1, device=device)], dim=-1)  # (M, 7)
    channel = torch.arange(7, device=device)
    if channels_last:  # element (b, v, c) at (b·R³ + v)·10 + c, seen as (B, 10, R, R, R)
        flat = ((batch * R ** 3 + voxel) * 10).unsqueeze(1) + channel
        grid = torch.empty(B, 10, R, R, R, device=device, memory_format=torch.channels_last_3d).zero_()
    else:  # element (b, c, v) at (b·10 + c)·R³ + v
        flat = ((batch * 10).unsqueeze(1) + channel) * R ** 3 + voxel.unsqueeze(1)
        grid = torch.zeros(B, 10, R, R, R, device=device)
    # channels 0-6 summed straight into the grid's memory (M, 7)
    grid.as_strided((grid.numel(),), (1,)).index_add_(0, flat.reshape(-1), values.reshape(-1))
    count = grid[:, 6:7]
    grid[:, :6] /= count.clamp_min(1.0)
    grid[:, 6:7] = count > 0
    centres = (torch.arange(R, device=device, dtype=torch.float32) + 0.5) / R
    grid[:, 7] = centres.view(R, 1, 1)
    grid[:, 8] = centres.view(1, R, 1)
    grid[:, 9] = centres.view(1, 1, R)
    return grid


def voxelize_observation(point_map: Tensor, point_mask: Tensor, rgb: Tensor, bounds: BoundsLike, resolution: int,
                         channels_last: bool = False) -> Tensor:
    """Voxelise every valid pixel of all cameras of a keyframe observation.

    Args:
        point_map: (..., C, H, W, 3) world xyz per pixel (``keys.POINT_MAP``).
        point_mask: (..., C, H, W) bool (``keys.POINT_MASK``).
        rgb: (..., C, H, W, 3) uint8 or float in [0, 1] (``keys.RGB``).
        bounds, resolution, channels_last: as :func:`voxelize`.

    Returns:
        (..., 10, R, R, R) grid (the leading shape of the inputs, without C, H, W).
    """
    if point_map.dim() < 4 or point_map.shape[-1] != 3:
        raise ValueError(f"expected point_map of shape (..., C, H, W, 3), got {tuple(point_map.shape)}")
    if point_mask.shape != point_map.shape[:-1]:
        raise ValueError(f"expected point_mask of shape {tuple(point_map.shape[:-1])}, got {tuple(point_mask.shape)}")
    if rgb.shape != point_map.shape:
        raise ValueError(f"expected rgb of shape {tuple(point_map.shape)} (like point_map), got {tuple(rgb.shape)}")
    lead = point_map.shape[:-4]
    pts = point_map.reshape(-1, point_map.shape[-4:-1].numel(), 3)
    cols = rgb.reshape(pts.shape)
    msk = point_mask.reshape(pts.shape[:2])
    grid = voxelize(pts, cols, msk, bounds, resolution, channels_last)
    # one leading dim: the grid itself (a reshape would restride its batch dim when it is 1, and oneDNN would copy it)
    return grid if len(lead) == 1 else grid.reshape(*lead, *grid.shape[1:])
