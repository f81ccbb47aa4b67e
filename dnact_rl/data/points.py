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


def sample_points(
    point_map: torch.Tensor | np.ndarray,
    point_mask: torch.Tensor | np.ndarray,
    rgb: torch.Tensor | np.ndarray,
    num_points: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``num_points`` valid points of a multi-camera observation.

    Args:
        point_map: ``(C, H, W, 3)`` world xyz of every pixel.
        point_mask: ``(C, H, W)`` bool, True where the pixel is a valid point.
        rgb: ``(C, H, W, 3)`` uint8 colours (float input is taken to be in [0, 1] already).
        num_points: ``N``.
        generator: torch generator (for deterministic samples).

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
    valid = mask.reshape(-1).to(torch.bool).nonzero().squeeze(1)
    n_valid = int(valid.numel())
    if n_valid == 0:
        raise ValueError("cannot sample points: the point mask has no valid pixel (empty point cloud inside the bounds)")
    n = int(num_points)
    if n_valid >= n:
        pick = valid[torch.randperm(n_valid, generator=generator)[:n]]
    else:
        extra = valid[torch.randint(n_valid, (n - n_valid,), generator=generator)]
        pick = torch.cat([valid, extra])[torch.randperm(n, generator=generator)]
    points = pm.reshape(-1, 3)[pick].to(torch.float32)
    colours = col.reshape(-1, 3)[pick]
    colours = colours.to(torch.float32) / 255.0 if not colours.is_floating_point() else colours.to(torch.float32)
    return points, colours
