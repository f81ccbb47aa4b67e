"""Keyframe actions: normalisation for the diffusion target and the action sequence ``a^0_T``.

A keyframe action is ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` (see
:mod:`dnact_rl.keys`). The normalised form used by the diffusion objective maps

* the translation to ``[-1, 1]`` by the workspace bounds (``cfg.env.bounds``):
  ``2 (p - lo) / (hi - lo) - 1``; positions outside the bounds map outside ``[-1, 1]``
  (never clipped, so the mapping is exactly invertible);
* the quaternion to unit norm, its sign chosen in the hemisphere of :data:`QUAT_REFERENCE`
  (the gripper pointing straight down, wxyz ``(0, 1, 0, 0)``): ``q`` and ``−q`` are one
  rotation, and a regression target must not flip sign between two samples of nearly the same
  pose. The storage convention ``w ≥ 0`` would flip exactly there — a top-down grasp has
  ``w ≈ 0`` — whereas the boundary of the reference hemisphere lies 180° away from top-down
  (gripper pointing up), which no task uses;
* open and ignore_collisions from ``{0, 1}`` to ``{-1, 1}``: ``2 a - 1``.

:func:`action_sequences` builds the diffusion target ``ACTION_SEQ`` of every keyframe sample:
the next ``T`` keyframe actions starting with the sample's own target (the next keyframe),
normalised, and padded by repeating the episode's last keyframe action. Repeating the last
action means "stay at the final pose", which is what the robot does once the task is done; it
keeps padded entries inside the action distribution (zero padding would put them at the
workspace centre with a half-open gripper), as Diffusion Policy does at episode ends.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from dnact_rl.geometry import canonical_quaternion, normalize_quaternion

__all__ = ["ACTION_DIM", "QUAT_REFERENCE", "action_sequences", "as_bounds", "denormalize_action", "normalize_action"]

#: size of a keyframe action (translation 3, quaternion 4, open 1, ignore_collisions 1)
ACTION_DIM = 9
#: wxyz reference rotation whose hemisphere normalised quaternions are put in (gripper pointing down)
QUAT_REFERENCE = (0.0, 1.0, 0.0, 0.0)


def _reference_hemisphere(q: torch.Tensor) -> torch.Tensor:
    q = normalize_quaternion(q)
    ref = torch.tensor(QUAT_REFERENCE, dtype=q.dtype)
    sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -torch.ones((), dtype=q.dtype), torch.ones((), dtype=q.dtype))
    return q * sign



def as_bounds(bounds: torch.Tensor | np.ndarray | Sequence[Sequence[float]], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Workspace bounds as a ``(2, 3)`` tensor ``[[x0, y0, z0], [x1, y1, z1]]`` with lower < upper."""
    b = torch.as_tensor(np.asarray(bounds, dtype=np.float64) if not isinstance(bounds, torch.Tensor) else bounds, dtype=dtype)
    if b.shape != (2, 3):
        raise ValueError(f"expected bounds of shape (2, 3) ((x0,y0,z0),(x1,y1,z1)), got {tuple(b.shape)}")
    if not bool((b[0] < b[1]).all()):
        raise ValueError(f"bounds must have lower < upper on every axis, got {b.tolist()}")
    return b


def _check_action(action: torch.Tensor, name: str = "action") -> None:
    if action.ndim < 1 or action.shape[-1] != ACTION_DIM:
        raise ValueError(f"expected {name} of shape (..., {ACTION_DIM}), got {tuple(action.shape)}")


def _tensor(x: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, bool]:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x), True
    return torch.as_tensor(x), False


def normalize_action(action: torch.Tensor | np.ndarray, bounds) -> torch.Tensor | np.ndarray:
    """Normalised keyframe actions ``(..., 9)`` (see the module docstring); same type as the input."""
    a, is_np = _tensor(action)
    _check_action(a)
    a = a if a.is_floating_point() else a.float()
    b = as_bounds(bounds, a.dtype)
    lo, hi = b[0], b[1]
    trans = 2 * (a[..., :3] - lo) / (hi - lo) - 1
    quat = _reference_hemisphere(a[..., 3:7])
    flags = 2 * a[..., 7:9] - 1
    out = torch.cat([trans, quat.to(a.dtype), flags], -1)
    return out.numpy() if is_np else out


def denormalize_action(action: torch.Tensor | np.ndarray, bounds, binarize: bool = False) -> torch.Tensor | np.ndarray:
    """Inverse of :func:`normalize_action`.

    With ``binarize=True`` (for executing a sampled action) open / ignore_collisions are
    thresholded at 0 to {0, 1} and the quaternion is renormalised; otherwise the mapping is the
    exact affine inverse.
    """
    a, is_np = _tensor(action)
    _check_action(a)
    a = a if a.is_floating_point() else a.float()
    b = as_bounds(bounds, a.dtype)
    lo, hi = b[0], b[1]
    trans = (a[..., :3] + 1) / 2 * (hi - lo) + lo
    quat = a[..., 3:7]
    flags = (a[..., 7:9] + 1) / 2
    if binarize:
        quat = canonical_quaternion(quat).to(a.dtype)
        flags = (a[..., 7:9] > 0).to(a.dtype)
    out = torch.cat([trans, quat, flags], -1)
    return out.numpy() if is_np else out


def action_sequences(targets: torch.Tensor | np.ndarray, horizon: int, bounds) -> torch.Tensor:
    """Diffusion targets ``(K, T, 9)`` float32 of an episode's keyframe targets ``(K, 9)``.

    Row ``j`` is ``normalize(targets[j : j + T])`` padded with ``normalize(targets[K - 1])``.
    """
    t, _ = _tensor(targets)
    if t.ndim != 2 or t.shape[-1] != ACTION_DIM:
        raise ValueError(f"expected targets of shape (K, {ACTION_DIM}), got {tuple(t.shape)}")
    if not (isinstance(horizon, int) and horizon > 0):
        raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    K = t.shape[0]
    if K == 0:
        raise ValueError("an episode needs at least one keyframe target")
    norm = normalize_action(t.to(torch.float32), bounds)
    idx = (torch.arange(K).unsqueeze(1) + torch.arange(horizon).unsqueeze(0)).clamp(max=K - 1)  # (K, T)
    return norm[idx]
