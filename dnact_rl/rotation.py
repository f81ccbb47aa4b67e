"""Rotation discretisation: unit quaternions (wxyz) ↔ 72 bins × 3 Euler axes (paper: 5° each).

The paper's rotation target is ``a_rot ∈ R^{(360/5)×3}``: one 72-way classification per Euler
axis. Conventions (tested in ``tests/test_rotation.py``):

* quaternions are **wxyz** (SAPIEN / ManiSkill order, see :mod:`dnact_rl.keys`); feeding xyzw
  silently rotates about the wrong axes — a bug that distorted published results (3D Diffuser
  Actor issues #3, #26), so the order is pinned by tests against known rotations;
* Euler angles are **extrinsic xyz** (SciPy's lowercase ``"xyz"``, PerAct's choice):
  ``R = Rz(γ) · Ry(β) · Rx(α)`` with α, γ ∈ [-180°, 180°], β ∈ [-90°, 90°];
* bin ``b`` of an axis stands for the angle ``b · 5° − 180°``; angles are shifted by 180°,
  divided by the bin size and rounded, and bin 72 wraps to 0 (±180° are the same angle);
* ``q`` and ``−q`` are the same rotation and give the same bins; decoded quaternions are
  returned in the canonical hemisphere ``w ≥ 0`` (:func:`dnact_rl.geometry.canonical_quaternion`).

Per-axis rounding alone can be up to 5.4° away from the input rotation near gimbal lock
(β → ±90°, where the x and z axes align and their rounding errors add up).
:func:`quaternion_to_bins` therefore refines the rounded triple over its 3×3×3 neighbourhood
and returns the bins whose decoded rotation is *nearest* to the input (geodesic angle); this
keeps the round trip within 4.3° everywhere (measured on 200k random rotations) and never
moves an axis by more than one bin from plain rounding.

At gimbal lock itself (the β bin at exactly ±90°) the triple is not unique: with β = −90° only
α + γ matters, with β = +90° only γ − α, so a whole line of (α, γ) bin pairs decodes to the same
rotation, and which pair the refinement returns depends on noise in α and γ of the input. A
classifier trained on such targets sees the same gripper orientation under different labels
(PutInSafe's pitched insertions: rotation within one bin stayed at 43 % even on training demos).
:func:`quaternion_to_bins` therefore returns the **canonical** triple there: α = 0° (bin
``num_bins // 2``) and the whole residual rotation in γ. The decoded rotation is unchanged.

Everything is plain torch and accepts any leading batch shape; NumPy arrays are accepted and
NumPy arrays are returned.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import torch

from dnact_rl.geometry import _as_tensor, _out, canonical_quaternion, quaternion_angle, quaternion_to_matrix

__all__ = [
    "bins_to_euler",
    "bins_to_quaternion",
    "canonical_bins",
    "euler_to_bins",
    "euler_to_quaternion",
    "quaternion_to_bins",
    "quaternion_to_euler",
]

_NEIGHBOURS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.int64)  # (27, 3)


def _check_bins(num_bins: int) -> None:
    if not isinstance(num_bins, int) or num_bins <= 0 or 360 % num_bins != 0:
        raise ValueError(f"num_bins must be a positive divisor of 360, got {num_bins!r}")


def quaternion_to_euler(q: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Extrinsic xyz Euler angles in degrees ``(..., 3)`` of wxyz quaternions ``(..., 4)``.

    α (x) and γ (z) lie in [-180, 180], β (y) in [-90, 90]. At gimbal lock (|β| = 90°) α is
    set to 0 and the whole residual rotation goes to γ.
    """
    t, is_np = _as_tensor(q, "quaternions", 4)
    m = quaternion_to_matrix(t.to(torch.float64))
    sy = torch.sqrt(m[..., 0, 0] ** 2 + m[..., 1, 0] ** 2)
    beta = torch.atan2(-m[..., 2, 0], sy)
    regular = sy > 1e-9
    alpha = torch.where(regular, torch.atan2(m[..., 2, 1], m[..., 2, 2]), torch.zeros_like(sy))
    gamma = torch.where(regular, torch.atan2(m[..., 1, 0], m[..., 0, 0]), torch.atan2(-m[..., 0, 1], m[..., 1, 1]))
    e = torch.rad2deg(torch.stack([alpha, beta, gamma], -1))
    return _out(e.to(t.dtype) if t.is_floating_point() else e, is_np)


def euler_to_quaternion(euler_deg: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Canonical wxyz quaternions ``(..., 4)`` of extrinsic xyz Euler angles in degrees ``(..., 3)``."""
    t, is_np = _as_tensor(euler_deg, "Euler angles", 3)
    h = torch.deg2rad(t.to(torch.float64)) / 2
    ca, cb, cg = torch.cos(h).unbind(-1)
    sa, sb, sg = torch.sin(h).unbind(-1)
    # q = qz(γ) ⊗ qy(β) ⊗ qx(α)
    w = cg * cb * ca + sg * sb * sa
    x = cg * cb * sa - sg * sb * ca
    y = cg * sb * ca + sg * cb * sa
    z = sg * cb * ca - cg * sb * sa
    q = canonical_quaternion(torch.stack([w, x, y, z], -1))
    return _out(q.to(t.dtype) if t.is_floating_point() else q, is_np)


def euler_to_bins(euler_deg: torch.Tensor | np.ndarray, num_bins: int = 72) -> torch.Tensor | np.ndarray:
    """Per-axis rounding of Euler angles (degrees) to bins ``(..., 3)`` int64 (bin ``num_bins`` wraps to 0)."""
    _check_bins(num_bins)
    t, is_np = _as_tensor(euler_deg, "Euler angles", 3)
    res = 360.0 / num_bins
    b = torch.round((t.to(torch.float64) + 180.0) / res).to(torch.int64)
    return _out(torch.remainder(b, num_bins), is_np)


def bins_to_euler(bins: torch.Tensor | np.ndarray, num_bins: int = 72) -> torch.Tensor | np.ndarray:
    """Euler angles in degrees ``(..., 3)`` float64 that bins ``(..., 3)`` stand for."""
    _check_bins(num_bins)
    t, is_np = _as_tensor(bins, "rotation bins", 3)
    if t.is_floating_point() or t.dtype == torch.bool:
        raise ValueError(f"expected integer rotation bins, got dtype {t.dtype}")
    if bool(((t < 0) | (t >= num_bins)).any()):
        raise ValueError(f"rotation bins must lie in [0, {num_bins}), got values in [{int(t.min())}, {int(t.max())}]")
    return _out(t.to(torch.float64) * (360.0 / num_bins) - 180.0, is_np)


def bins_to_quaternion(bins: torch.Tensor | np.ndarray, num_bins: int = 72) -> torch.Tensor | np.ndarray:
    """Canonical (``w ≥ 0``) wxyz quaternions ``(..., 4)`` float32 of rotation bins ``(..., 3)``."""
    is_np = isinstance(bins, np.ndarray)
    q = euler_to_quaternion(bins_to_euler(bins, num_bins))
    q = q.astype(np.float32) if is_np else q.to(torch.float32)
    return q


def quaternion_to_bins(q: torch.Tensor | np.ndarray, num_bins: int = 72) -> torch.Tensor | np.ndarray:
    """Rotation bins ``(..., 3)`` int64 of wxyz quaternions ``(..., 4)`` (``q`` and ``−q`` agree).

    Per-axis rounding of the extrinsic xyz Euler angles, refined to the nearest rotation among
    the 27 neighbouring bin triples (see the module docstring).
    """
    _check_bins(num_bins)
    t, is_np = _as_tensor(q, "quaternions", 4)
    t = canonical_quaternion(t.to(torch.float64))
    base = euler_to_bins(quaternion_to_euler(t), num_bins)  # (..., 3)
    cand = torch.remainder(base.unsqueeze(-2) + _NEIGHBOURS, num_bins)  # (..., 27, 3)
    cq = euler_to_quaternion(bins_to_euler(cand, num_bins))  # (..., 27, 4)
    err = quaternion_angle(cq, t.unsqueeze(-2).expand_as(cq))  # (..., 27)
    # β bins outside [-90°, 90°] alias in-range triples (α+180°, 180°−β, γ+180°): never pick them
    beta = cand[..., 1]
    err = torch.where((beta < num_bins // 4) | (beta > 3 * num_bins // 4), torch.full_like(err, math.inf), err)
    # prefer plain rounding (index 13 = (0, 0, 0)) on ties so the refinement only acts when it helps
    err = err - 1e-9 * (torch.arange(27) == 13).to(err.dtype)
    best = err.argmin(-1, keepdim=True)
    out = torch.take_along_dim(cand, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 3), dim=-2).squeeze(-2)
    return _out(canonical_bins(out, num_bins), is_np)


def canonical_bins(bins: torch.Tensor, num_bins: int = 72) -> torch.Tensor:
    """The canonical representative ``(..., 3)`` int64 of rotation bins ``(..., 3)`` at gimbal lock.

    Where the β bin is exactly −90° (bin ``num_bins // 4``) the rotation depends on α + γ only,
    where it is +90° (bin ``3 num_bins // 4``) on γ − α only: α is set to 0° (bin ``num_bins // 2``)
    and γ takes the sum / difference, so every triple on such a line maps to one triple that decodes
    to the same rotation. Other triples are returned as they are. ``num_bins`` not divisible by 4
    has no bin at ±90° and nothing to fold.
    """
    if num_bins % 4:
        return bins
    a, b, g = bins.unbind(-1)
    zero = num_bins // 2
    down, up = b == num_bins // 4, b == 3 * num_bins // 4
    g = torch.where(down, torch.remainder(a + g - zero, num_bins), g)
    g = torch.where(up, torch.remainder(g - a + zero, num_bins), g)
    a = torch.where(down | up, torch.full_like(a, zero), a)
    return torch.stack([a, b, g], -1)

