"""Point sampling for the policy: the ``N`` points PointNeXt reads and ``v_s`` is queried at.

The paper samples 4096 points from the fused point cloud of the four cameras
(``cfg.pointnext.num_points``). :func:`sample_points` draws them uniformly, without
replacement, from the valid pixels (``POINT_MASK``: valid depth inside the workspace) of all
cameras; when fewer than ``N`` pixels are valid it takes every valid pixel once and fills the
rest by sampling valid pixels again (with replacement), so the output shape is fixed.

For training the sample is drawn **once per keyframe** with a generator seeded by
:func:`point_seed` (a hash of the episode id, the keyframe index and a base seed), so the same
keyframe always gets the same points, independent of which other episodes are in the dataset;
the policy part can then cache the frozen 3D encoder's features ``v_s`` at those points.
"""
from __future__ import annotations

import hashlib

import numpy as np
import torch

__all__ = ["point_seed", "sample_points"]


def point_seed(episode_id: str, keyframe: int, seed: int = 0) -> int:
    """Stable 63-bit generator seed of one keyframe's point sample."""
    h = hashlib.sha256(f"{seed}/{episode_id}/{int(keyframe)}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def _t(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else torch.as_tensor(x)


def _draw(valid: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """``n`` of the indices ``valid``: without replacement, or all of them once plus a draw with replacement."""
    n_valid = int(valid.numel())
    if n_valid >= n:
        return valid[torch.randperm(n_valid, generator=generator)[:n]]
    extra = valid[torch.randint(n_valid, (n - n_valid,), generator=generator)]
    return torch.cat([valid, extra])[torch.randperm(n, generator=generator)]


def sample_points(
    point_map: torch.Tensor | np.ndarray,
    point_mask: torch.Tensor | np.ndarray,
    rgb: torch.Tensor | np.ndarray,
    num_points: int,
    generator: torch.Generator | None = None,
    above_fraction: float = 0.0,
    above_height: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``num_points`` valid points of a multi-camera observation.

    Args:
        point_map: ``(C, H, W, 3)`` world xyz of every pixel.
        point_mask: ``(C, H, W)`` bool, True where the pixel is a valid point.
        rgb: ``(C, H, W, 3)`` uint8 colours (float input is taken to be in [0, 1] already).
        num_points: ``N``.
        generator: torch generator (for deterministic samples).
        above_fraction: with ``f > 0``, ``round(f · N)`` of the points are drawn from the valid points
            higher than ``above_height`` (world z, metres; the table top is z = 0) — as many as there
            are — and the rest from the others, so objects and the arm are not drowned by the table
            (≈ 87 % of uniformly drawn points at the tiny preset). ``0`` = uniform (the paper).

    Returns:
        ``points (N, 3)`` float32 and ``point_rgb (N, 3)`` float32 in [0, 1].
    """
    pm, mask, col = _t(point_map), _t(point_mask), _t(rgb)
    if pm.ndim != 4 or pm.shape[-1] != 3:
        raise ValueError(f"expected point_map of shape (C, H, W, 3), got {tuple(pm.shape)}")
    if tuple(mask.shape) != tuple(pm.shape[:-1]):
        raise ValueError(f"expected point_mask of shape {tuple(pm.shape[:-1])} to match point_map, got {tuple(mask.shape)}")
    if tuple(col.shape) != tuple(pm.shape):
        raise ValueError(f"expected rgb of shape {tuple(pm.shape)} to match point_map, got {tuple(col.shape)}")
    if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)) or num_points <= 0:
        raise ValueError(f"num_points must be a positive int, got {num_points!r}")
    if not 0.0 <= float(above_fraction) <= 1.0:
        raise ValueError(f"above_fraction must be in [0, 1], got {above_fraction!r}")
    flat_mask = mask.reshape(-1).to(torch.bool)
    if not bool(flat_mask.any()):
        raise ValueError("cannot sample points: the point mask has no valid pixel (empty point cloud inside the bounds)")
    n = int(num_points)
    if above_fraction > 0:
        high = flat_mask & (pm.reshape(-1, 3)[:, 2] > above_height)
        n_high = min(int(round(float(above_fraction) * n)), int(high.sum()))
        parts = [_draw(high.nonzero().squeeze(1), n_high, generator)] if n_high else []
        low = (flat_mask & ~high).nonzero().squeeze(1)
        rest = low if low.numel() else high.nonzero().squeeze(1)
        parts.append(_draw(rest, n - n_high, generator))
        pick = torch.cat(parts)[torch.randperm(n, generator=generator)]
    else:
        pick = _draw(flat_mask.nonzero().squeeze(1), n, generator)
    points = pm.reshape(-1, 3)[pick].to(torch.float32)
    return points, _unit_rgb(col.reshape(-1, 3)[pick])


def _unit_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 colours → float32 in [0, 1]; float colours are taken to be in [0, 1] already."""
    return rgb.to(torch.float32) if rgb.is_floating_point() else rgb.to(torch.float32) / 255.0
