"""The one quaternion / pose library: every rotation and rigid transform in dnact-rl.

Conventions (as in :mod:`dnact_rl.keys`): quaternions are **wxyz** (SAPIEN / ManiSkill order),
a pose is ``(7,)`` = position xyz + wxyz orientation, ``T_a · T_b`` composes frames right to left.

Two kinds of callers, one set of formulas:

* **one pose at a time, NumPy float64** — the simulator, planner and the tasks' scripted experts
  (``quat_multiply``, ``quat_to_matrix``, ``slerp``, ``pose_multiply``, ``top_down_quat``, ...);
  inputs are anything ``np.asarray`` takes, outputs float64 arrays;
* **batches, torch** — the data pipeline and training (``normalize_quaternion``,
  ``canonical_quaternion``, ``quaternion_to_matrix``, ``matrix_to_quaternion``,
  ``quaternion_angle``): any leading batch shape ``(..., 4)`` / ``(..., 3, 3)``; NumPy arrays
  are accepted and NumPy arrays are returned.

:func:`to_numpy` is the one conversion of a torch tensor (ManiSkill's batched poses and states)
or array-like to a NumPy array.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = [
    "TOP_DOWN_QUAT",
    "axes_quat",
    "canonical_quaternion",
    "carried_tcp_target",
    "local_to_world",
    "matrix_to_quaternion",
    "normalize_quaternion",
    "pose_inverse",
    "pose_matrix",
    "pose_multiply",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_matrix",
    "quat_yaw",
    "quaternion_angle",
    "quaternion_to_matrix",
    "rotation_angle",
    "slerp",
    "tilt_angle",
    "to_numpy",
    "top_down_quat",
    "world_to_local",
    "wrap_angle",
    "yaw_quat",
]


def to_numpy(x: Any) -> np.ndarray:
    """A NumPy array of a torch tensor (detached, on the CPU) or of anything ``np.asarray`` takes."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _rotation_entries(w: Any, x: Any, y: Any, z: Any) -> list[Any]:
    """The nine entries, row by row, of the rotation matrix of the unit quaternion (w, x, y, z)."""
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]


# ----------------------------------------------------------------------------- one pose, NumPy float64
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of wxyz quaternions ``(..., 4)``."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion) of wxyz quaternions ``(..., 4)``."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation ``(3, 3)`` of a wxyz quaternion ``(4,)`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"expected a wxyz quaternion of shape (4,), got {q.shape}")
    return np.array(_rotation_entries(*(q / np.linalg.norm(q)))).reshape(3, 3)


def rotation_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle in radians of the rotation between two wxyz quaternions (sign-invariant).

    The one-pose form of :func:`quaternion_angle` (which is batched and in degrees)."""
    q1 = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    q2 = np.asarray(q2, dtype=np.float64) / np.linalg.norm(q2)
    d = min(abs(float(np.dot(q1, q2))), 1.0)
    return 2.0 * math.acos(d)


def slerp(q1: np.ndarray, q2: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation between wxyz quaternions (shortest arc); ``t`` in [0, 1]."""
    q1 = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    q2 = np.asarray(q2, dtype=np.float64) / np.linalg.norm(q2)
    d = float(np.dot(q1, q2))
    if d < 0:
        q2, d = -q2, -d
    if d > 0.9995:
        q = q1 + t * (q2 - q1)
        return q / np.linalg.norm(q)
    theta = math.acos(d)
    return (math.sin((1 - t) * theta) * q1 + math.sin(t * theta) * q2) / math.sin(theta)


def pose_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse of a ``(7,)`` pose (xyz + wxyz)."""
    p, q = np.asarray(pose[:3], dtype=np.float64), np.asarray(pose[3:], dtype=np.float64)
    qi = quat_conjugate(q)
    return np.concatenate([-quat_to_matrix(qi) @ p, qi])


def pose_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Composition ``a * b`` of ``(7,)`` poses."""
    return np.concatenate([quat_to_matrix(a[3:]) @ np.asarray(b[:3], dtype=np.float64) + a[:3], quat_multiply(a[3:], b[3:])])


def pose_matrix(p: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """(4, 4) homogeneous transform of position ``p`` and wxyz orientation ``q``."""
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(q)
    t[:3, 3] = np.asarray(p, dtype=np.float64)
    return t


def local_to_world(p: Sequence[float], q: Sequence[float], offset: Sequence[float]) -> np.ndarray:
    """World position of the point ``offset`` given in the frame (p, q)."""
    return np.asarray(p, dtype=np.float64) + quat_to_matrix(q) @ np.asarray(offset, dtype=np.float64)


def world_to_local(p: Sequence[float], q: Sequence[float], point: Sequence[float]) -> np.ndarray:
    """Coordinates of a world ``point`` in the frame (p, q)."""
    return quat_to_matrix(q).T @ (np.asarray(point, dtype=np.float64) - np.asarray(p, dtype=np.float64))


def carried_tcp_target(obj_pose: tuple[np.ndarray, np.ndarray], tcp_pose: tuple[np.ndarray, np.ndarray], target_pose: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose that puts a rigidly held object at ``target_pose``, from the current object and
    TCP poses (each a (position, wxyz) pair): T_tcp' = T_target · T_obj⁻¹ · T_tcp."""
    t = pose_matrix(*target_pose) @ np.linalg.inv(pose_matrix(*obj_pose)) @ pose_matrix(*tcp_pose)
    return t[:3, 3].copy(), matrix_to_quaternion(t[:3, :3])


def tilt_angle(q: Sequence[float], axis: int = 2) -> float:
    """Angle (radians) between the local ``axis`` of orientation ``q`` and world +z."""
    return float(np.arccos(np.clip(quat_to_matrix(q)[2, axis], -1.0, 1.0)))


def yaw_quat(yaw: float) -> np.ndarray:
    """wxyz quaternion of a rotation by ``yaw`` about the world z axis."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(q: np.ndarray) -> float:
    """Yaw (rotation about z) of a wxyz quaternion whose rotation is mostly about z."""
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


#: TCP orientation pointing straight down with the fingers closing along world y (yaw 0).
TOP_DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])


def top_down_quat(yaw: float, symmetry: float = np.pi) -> np.ndarray:
    """TCP quaternion (wxyz) pointing down, fingers closing along the direction ``yaw + pi/2``.

    ``yaw`` is the yaw of the object frame whose *y* axis the fingers should close along
    (yaw 0: closing along world y). Because a parallel gripper is symmetric under a half turn
    (and a square block under a quarter turn, ``symmetry=pi/2``), the equivalent yaw closest
    to 0 — the Panda's rest wrist angle — is used, which keeps the wrist far from its limits.
    """
    y = wrap_angle(yaw)
    y = (y + symmetry / 2) % symmetry - symmetry / 2
    # rotate the top-down orientation about the world z axis
    return quat_multiply(yaw_quat(y), TOP_DOWN_QUAT)


def axes_quat(approach: Sequence[float], closing: Sequence[float]) -> np.ndarray:
    """wxyz quaternion (w ≥ 0) of the TCP frame whose z axis is ``approach`` and y axis is ``closing``.

    (The Panda TCP frame: z points out of the hand between the fingers, y is the finger
    closing direction, x completes a right-handed frame.) ``closing`` is orthogonalised
    against ``approach``.
    """
    z = np.asarray(approach, dtype=float)
    z = z / np.linalg.norm(z)
    y = np.asarray(closing, dtype=float)
    y = y - z * (y @ z)
    n = np.linalg.norm(y)
    if n < 1e-6:
        raise ValueError(f"closing direction {closing} is parallel to the approach direction {approach}")
    y = y / n
    x = np.cross(y, z)
    return matrix_to_quaternion(np.stack([x, y, z], axis=1))


# ----------------------------------------------------------------------------- batches, torch (NumPy in, NumPy out)
def _as_tensor(x: torch.Tensor | np.ndarray, name: str, last: int | tuple[int, ...]) -> tuple[torch.Tensor, bool]:
    is_np = isinstance(x, np.ndarray)
    t = torch.from_numpy(np.asarray(x)) if is_np else x
    if not isinstance(t, torch.Tensor):
        t = torch.as_tensor(t)
    want = (last,) if isinstance(last, int) else last
    if t.ndim < len(want) or tuple(t.shape[t.ndim - len(want):]) != want:
        shape = "(..., " + ", ".join(map(str, want)) + ")"
        raise ValueError(f"expected {name} of shape {shape}, got {tuple(t.shape)}")
    return t, is_np


def _out(t: torch.Tensor, is_np: bool) -> torch.Tensor | np.ndarray:
    return t.numpy() if is_np else t


def normalize_quaternion(q: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Unit-normalise quaternions ``(..., 4)``; a zero quaternion is an error."""
    t, is_np = _as_tensor(q, "quaternions", 4)
    t = t.to(torch.float64) if not t.is_floating_point() else t
    n = t.norm(dim=-1, keepdim=True)
    if bool((n < 1e-12).any()):
        raise ValueError("cannot normalise a zero quaternion")
    return _out(t / n, is_np)


def canonical_quaternion(q: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Normalise and flip the sign of wxyz quaternions into the hemisphere ``w ≥ 0``.

    Ties (``w == 0``) are broken by the first non-zero of x, y, z being positive, so every
    rotation has exactly one canonical quaternion.
    """
    t, is_np = _as_tensor(normalize_quaternion(q), "quaternions", 4)
    sign = torch.ones_like(t[..., 0])
    decided = torch.zeros_like(sign, dtype=torch.bool)
    for i in range(4):
        c = t[..., i]
        pick = (~decided) & (c.abs() > 1e-12)
        sign = torch.where(pick & (c < 0), -torch.ones_like(sign), sign)
        decided = decided | pick
    return _out(t * sign.unsqueeze(-1), is_np)


def quaternion_to_matrix(q: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of wxyz quaternions ``(..., 4)`` (normalised first)."""
    t, is_np = _as_tensor(normalize_quaternion(q), "quaternions", 4)
    m = torch.stack(_rotation_entries(*t.unbind(-1)), dim=-1)
    return _out(m.reshape(*t.shape[:-1], 3, 3), is_np)


def matrix_to_quaternion(m: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Canonical (``w ≥ 0``) wxyz quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)``."""
    t, is_np = _as_tensor(m, "rotation matrices", (3, 3))
    t = t.to(torch.float64) if not t.is_floating_point() else t
    m00, m01, m02 = t[..., 0, 0], t[..., 0, 1], t[..., 0, 2]
    m10, m11, m12 = t[..., 1, 0], t[..., 1, 1], t[..., 1, 2]
    m20, m21, m22 = t[..., 2, 0], t[..., 2, 1], t[..., 2, 2]
    # four candidate solutions, pick the numerically best-conditioned one (largest |component|)
    cand = torch.stack([
        torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
        torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
    ], dim=-2)  # (..., 4, 4); row i has component i equal to 4 q_i^2
    diag = torch.stack([cand[..., 0, 0], cand[..., 1, 1], cand[..., 2, 2], cand[..., 3, 3]], -1)
    best = diag.argmax(-1, keepdim=True)
    row = torch.take_along_dim(cand, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4), dim=-2).squeeze(-2)
    return _out(canonical_quaternion(row), is_np)


def quaternion_angle(q1: torch.Tensor | np.ndarray, q2: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Geodesic angle in degrees between two rotations given as wxyz quaternions ``(..., 4)``."""
    a, is_np = _as_tensor(normalize_quaternion(q1), "quaternions", 4)
    b, _ = _as_tensor(normalize_quaternion(q2), "quaternions", 4)
    dot = (a.to(torch.float64) * b.to(torch.float64)).sum(-1).abs().clamp(max=1.0)
    return _out(torch.rad2deg(2 * torch.acos(dot)), is_np)
