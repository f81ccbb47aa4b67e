"""Neural feature field and volume rendering (paper: "3D Encoder Pre-Training with Neural Feature Fields").

Pieces, each usable alone:

* :func:`sample_volume` — trilinear ``grid_sample`` of a volume feature ``v`` (B, C, X, Y, Z)
  at world points: ``v_x``. Also used by the policy to read ``v_s`` at the sampled points.
* :func:`positional_encoding` — NeRF's sin/cos encoding.
* :class:`NeuralFeatureField` — density ``σ(x, v_x)``, colour ``c(x, d, v_x)`` and
  distilled feature ``f(x, d, v_x)`` (paper: 512-d).
* :func:`camera_rays` — rays from OpenCV pinhole intrinsics and camera-to-world extrinsics.
  Directions are **not** normalised: they have camera-z component 1, so the ray parameter
  ``t`` *is* the depth-image value (camera-z depth) and ``o + depth · d`` is the pixel's
  world point.
* :func:`stratified_samples`, :func:`sample_pdf` (importance sampling), :func:`composite`
  (alpha compositing of colour, feature and depth) and :func:`render_rays`, which ties them
  together: ``num_samples`` stratified samples between ``near`` and ``far`` clipped to the
  workspace box, then ``num_importance`` samples drawn from the coarse weights and a fine
  pass over all ``num_samples + num_importance`` samples.

Volume layout is ``(B, C, X, Y, Z)`` as produced by :func:`dnact_rl.data.voxelize.voxelize`.
There is no background colour: space outside the workspace box is empty.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dnact_rl.config import RenderConfig
from dnact_rl.data.voxelize import BoundsLike, as_bounds

#: (points (..., 3), directions (..., 3)) → (sigma (...,), rgb (..., 3), feature (..., D)).
FieldFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]


# ----------------------------------------------------------------------------- volume sampling
def normalize_points(points: Tensor, bounds: BoundsLike) -> Tensor:
    """World xyz (..., 3) → [-1, 1]³ over the workspace bounds (the box faces map to ±1)."""
    b = as_bounds(bounds, device=points.device, dtype=points.dtype)
    return 2.0 * (points - b[0]) / (b[1] - b[0]) - 1.0


def sample_volume(volume: Tensor, points: Tensor, bounds: BoundsLike) -> Tensor:
    """Trilinear interpolation of a volume feature at world points (paper: ``v_x``, ``v_s``).

    Args:
        volume: (B, C, X, Y, Z), voxel ``(i, j, k)`` centred at
            ``lower + (i + 0.5, j + 0.5, k + 0.5) · voxel_size``.
        points: (B, ..., 3) world xyz (any number of middle dims).
        bounds: the workspace bounds the volume covers.

    Returns:
        (B, ..., C); points outside the bounds read zeros (``padding_mode="zeros"``).
    """
    if volume.dim() != 5:
        raise ValueError(f"expected volume of shape (B, C, X, Y, Z), got {tuple(volume.shape)}")
    if points.dim() < 2 or points.shape[-1] != 3 or points.shape[0] != volume.shape[0]:
        raise ValueError(f"expected points of shape ({volume.shape[0]}, ..., 3) matching volume batch, got {tuple(points.shape)}")
    B, C = volume.shape[:2]
    mid = points.shape[1:-1]
    p = normalize_points(points.reshape(B, -1, 3).to(volume.dtype), bounds)
    # grid_sample's last grid dim is (W, H, D) order = (Z, Y, X) for our (X, Y, Z) volume layout.
    grid = p.flip(-1).view(B, -1, 1, 1, 3)
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, C, M, 1, 1)
    return out.view(B, C, -1).transpose(1, 2).reshape(B, *mid, C)


def positional_encoding(x: Tensor, num_freqs: int, include_input: bool = True) -> Tensor:
    """(..., D) → (..., D · (include_input + 2 · num_freqs)): ``[x, sin(2^0 π x), …, sin(2^(L-1) π x), cos(2^0 π x), …]``."""
    parts = [x] if include_input else []
    if num_freqs > 0:
        freqs = (2.0 ** torch.arange(num_freqs, device=x.device, dtype=x.dtype)) * math.pi
        xf = freqs.unsqueeze(-1) * x.unsqueeze(-2)  # (..., L, D): frequency-major, as NeRF
        parts += [torch.sin(xf).flatten(-2), torch.cos(xf).flatten(-2)]
    return torch.cat(parts, dim=-1)


# ----------------------------------------------------------------------------- the field
class NeuralFeatureField(nn.Module):
    """σ(x, v_x), c(x, d, v_x), f(x, d, v_x): the decoder rendered by :func:`render_rays`.

    A trunk MLP over ``[PE(x̂), v_x]`` (``x̂`` = x normalised to the bounds, ``pos_freqs``
    frequencies; ``num_layers`` layers of ``hidden_dim``, residual after the first) gives
    the density; colour and feature heads see the trunk output and ``PE(d)`` (unit view
    direction, ``dir_freqs`` frequencies). Colour is a sigmoid in [0, 1]; the feature is
    linear. Density is ``softplus(raw) / voxel_size`` (1/m), i.e. measured per voxel
    length, so an output near 1 makes one voxel of material mostly opaque at any
    resolution. The density head starts at bias ``cfg.density_bias_init`` (b): empty space
    starts with optical depth ``softplus(b)`` per voxel length (b = −3: 0.049, so a ray
    crossing 32 voxels is ≈ 80 % opaque before training; b = −6: 0.0025, ≈ 8 %).

    Shapes: points (..., 3), directions (..., 3), volume_features (..., C_v) →
    sigma (...,), rgb (..., 3), feature (..., feature_dim).
    """

    def __init__(self, cfg: RenderConfig, volume_dim: int, feature_dim: int, bounds: BoundsLike, resolution: int) -> None:
        super().__init__()
        if not isinstance(cfg, RenderConfig):
            raise TypeError(f"expected a RenderConfig, got {type(cfg).__name__}")
        if volume_dim <= 0 or feature_dim <= 0 or resolution <= 0:
            raise ValueError(f"expected positive volume_dim, feature_dim, resolution, got {volume_dim}, {feature_dim}, {resolution}")
        b = as_bounds(bounds)
        self.register_buffer("bounds", b, persistent=False)
        self.voxel_size = float((b[1] - b[0]).mean()) / resolution
        self.pos_freqs, self.dir_freqs = cfg.pos_freqs, cfg.dir_freqs
        self.volume_dim, self.feature_dim = volume_dim, feature_dim
        H = cfg.hidden_dim
        pos_dim = 3 * (1 + 2 * cfg.pos_freqs)
        dir_dim = 3 * (1 + 2 * cfg.dir_freqs)
        self.input = nn.Linear(pos_dim + volume_dim, H)
        self.trunk = nn.ModuleList(nn.Linear(H, H) for _ in range(cfg.num_layers - 1))
        self.density = nn.Linear(H, 1)
        self.bottleneck = nn.Linear(H, H)
        self.rgb_head = nn.Sequential(nn.Linear(H + dir_dim, H // 2), nn.ReLU(), nn.Linear(H // 2, 3))
        self.feature_head = nn.Sequential(nn.Linear(H + dir_dim, H), nn.ReLU(), nn.Linear(H, feature_dim))
        # how transparent empty space starts (see the class docstring)
        nn.init.constant_(self.density.bias, cfg.density_bias_init)

    def forward(self, points: Tensor, directions: Tensor, volume_features: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if points.shape[-1] != 3 or directions.shape != points.shape:
            raise ValueError(f"expected points and directions of shape (..., 3), got {tuple(points.shape)} and {tuple(directions.shape)}")
        if volume_features.shape != (*points.shape[:-1], self.volume_dim):
            raise ValueError(f"expected volume_features of shape {(*points.shape[:-1], self.volume_dim)}, got {tuple(volume_features.shape)}")
        x = normalize_points(points, self.bounds)
        h = F.relu(self.input(torch.cat([positional_encoding(x, self.pos_freqs), volume_features], dim=-1)))
        for layer in self.trunk:
            h = h + F.relu(layer(h))
        sigma = F.softplus(self.density(h).squeeze(-1)) / self.voxel_size
        d = F.normalize(directions, dim=-1)
        g = torch.cat([self.bottleneck(h), positional_encoding(d, self.dir_freqs)], dim=-1)
        rgb = torch.sigmoid(self.rgb_head(g))
        feature = self.feature_head(g)
        return sigma, rgb, feature


# ----------------------------------------------------------------------------- rays
def pixel_centers(height: int, width: int, device: torch.device | None = None) -> Tensor:
    """(H, W, 2) float pixel coordinates ``(u, v) = (col + 0.5, row + 0.5)``."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=torch.float32) + 0.5,
                          torch.arange(width, device=device, dtype=torch.float32) + 0.5, indexing="ij")
    return torch.stack([u, v], dim=-1)


def camera_rays(intrinsics: Tensor, extrinsics: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """World rays through pixels of a pinhole camera (OpenCV: x right, y down, z forward).

    Args:
        intrinsics: (..., 3, 3) pixel-unit pinhole matrix K.
        extrinsics: (..., 4, 4) camera-to-world pose.
        pixels: (..., P, 2) pixel coordinates ``(u, v)`` (``u`` along the width; pixel
            centres are at ``+0.5``, see :func:`pixel_centers`).

    Returns:
        origins (..., P, 3) and directions (..., P, 3) with ``d = R_cw K⁻¹ [u, v, 1]ᵀ``
        (camera-z component 1, so ``o + depth · d`` is the pixel's world point).
    """
    if intrinsics.shape[-2:] != (3, 3) or extrinsics.shape[-2:] != (4, 4):
        raise ValueError(f"expected intrinsics (..., 3, 3) and extrinsics (..., 4, 4), got {tuple(intrinsics.shape)} and {tuple(extrinsics.shape)}")
    if pixels.shape[-1] != 2 or pixels.dim() < 2:
        raise ValueError(f"expected pixels of shape (..., P, 2), got {tuple(pixels.shape)}")
    K = intrinsics.to(torch.float32)
    T = extrinsics.to(torch.float32)
    ones = torch.ones_like(pixels[..., :1])
    uv1 = torch.cat([pixels.to(torch.float32), ones], dim=-1)  # (..., P, 3)
    cam = torch.linalg.solve(K.unsqueeze(-3), uv1.unsqueeze(-1)).squeeze(-1)  # K^-1 uv1
    directions = (T[..., None, :3, :3] @ cam.unsqueeze(-1)).squeeze(-1)
    origins = T[..., None, :3, 3].expand_as(directions)
    return origins, directions


def ray_box_intersection(origins: Tensor, directions: Tensor, bounds: BoundsLike) -> tuple[Tensor, Tensor]:
    """Slab test: ``t_enter, t_exit`` (...,) of rays with the axis-aligned box; ``t_enter > t_exit`` = miss."""
    b = as_bounds(bounds, device=origins.device, dtype=origins.dtype)
    safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (b[0] - origins) / safe
    t1 = (b[1] - origins) / safe
    return torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)


# ----------------------------------------------------------------------------- sampling
def stratified_samples(t_near: Tensor, t_far: Tensor, num: int, perturb: bool, generator: torch.Generator | None = None) -> Tensor:
    """(...,) near/far → (..., num) sorted samples, one uniformly in each of ``num`` equal bins (bin centres if not ``perturb``)."""
    u = torch.arange(num, device=t_near.device, dtype=t_near.dtype)
    if perturb:
        u = u + torch.rand((*t_near.shape, num), device=t_near.device, dtype=t_near.dtype, generator=generator)
    else:
        u = (u + 0.5).expand(*t_near.shape, num)
    return t_near.unsqueeze(-1) + (t_far - t_near).unsqueeze(-1) * (u / num)


def sample_pdf(bins: Tensor, weights: Tensor, num: int, perturb: bool, generator: torch.Generator | None = None) -> Tensor:
    """Inverse-CDF sampling of ``num`` points from the piecewise-constant pdf ``weights`` over ``bins``.

    bins (..., M + 1) sorted edges, weights (..., M) ≥ 0 → (..., num) samples (not sorted, detached).
    """
    weights = weights.detach() + 1e-5
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, -1)], dim=-1)  # (..., M + 1)
    if perturb:
        u = torch.rand((*cdf.shape[:-1], num), device=cdf.device, dtype=cdf.dtype, generator=generator)
    else:
        u = torch.linspace(0.0, 1.0, num + 2, device=cdf.device, dtype=cdf.dtype)[1:-1].expand(*cdf.shape[:-1], num)
    u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    b0, b1 = bins.gather(-1, idx - 1), bins.gather(-1, idx)
    frac = (u - c0) / (c1 - c0).clamp_min(1e-8)
    return (b0 + frac * (b1 - b0)).detach()


# ----------------------------------------------------------------------------- compositing
@dataclass
class RenderOutput:
    """Per-ray rendering results; shapes for rays (..., S samples)."""

    rgb: Tensor  # (..., 3)  Ĉ(r)
    feature: Tensor  # (..., D)  F̂(r)
    depth: Tensor  # (...,)  expected camera-z depth Σ w_i t_i
    opacity: Tensor  # (...,)  Σ w_i = 1 - T(t_f)
    weights: Tensor  # (..., S)  w_i = T_i α_i
    t: Tensor  # (..., S)  sample positions


def composite(sigma: Tensor, rgb: Tensor, feature: Tensor, t: Tensor, t_far: Tensor, ray_norm: Tensor | None = None) -> RenderOutput:
    """Alpha-composite samples along rays (the quadrature of the paper's rendering integral).

    ``δ_i = t_{i+1} - t_i`` (the last sample extends to ``t_far``), scaled by ``ray_norm``
    (|d|) to metres; ``α_i = 1 - exp(-σ_i δ_i)``, ``T_i = Π_{j<i} (1 - α_j)``, ``w_i = T_i α_i``;
    ``Ĉ = Σ w_i c_i``, ``F̂ = Σ w_i f_i``, depth ``= Σ w_i t_i``. No background.

    Args:
        sigma (..., S) density in 1/m, rgb (..., S, 3), feature (..., S, D), t (..., S) sorted,
        t_far (...,), ray_norm (...,) or None (= unit directions).
    """
    if sigma.shape != t.shape or rgb.shape[:-1] != t.shape or feature.shape[:-1] != t.shape:
        raise ValueError(f"expected sigma {tuple(t.shape)}, rgb/feature {tuple(t.shape)}+(C,), got {tuple(sigma.shape)}, {tuple(rgb.shape)}, {tuple(feature.shape)}")
    delta = torch.cat([t[..., 1:] - t[..., :-1], (t_far.unsqueeze(-1) - t[..., -1:])], dim=-1).clamp_min(0.0)
    if ray_norm is not None:
        delta = delta * ray_norm.unsqueeze(-1)
    tau = sigma * delta
    alpha = 1.0 - torch.exp(-tau)
    # T_i = exp(-Σ_{j<i} σ_j δ_j), computed in log space (exact and stable)
    transmittance = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(tau[..., :1]), tau[..., :-1]], dim=-1), dim=-1))
    weights = transmittance * alpha
    return RenderOutput(
        rgb=(weights.unsqueeze(-1) * rgb).sum(-2),
        feature=(weights.unsqueeze(-1) * feature).sum(-2),
        depth=(weights * t).sum(-1),
        opacity=weights.sum(-1),
        weights=weights,
        t=t,
    )


def render_rays(field_fn: FieldFn, origins: Tensor, directions: Tensor, bounds: BoundsLike, num_samples: int,
                num_importance: int = 0, near: float = 0.0, far: float = 1e3, perturb: bool = True,
                generator: torch.Generator | None = None) -> tuple[RenderOutput, RenderOutput | None]:
    """Render rays through a field: coarse stratified pass, optional importance (fine) pass.

    Samples are drawn in ``[max(near, t_enter), min(far, t_exit)]``, the part of each ray
    inside the workspace box; rays missing the box render nothing (zero opacity).

    Args:
        field_fn: ``(points (..., S, 3), directions (..., S, 3)) → (σ, rgb, feature)``.
        origins, directions: (..., 3) rays (directions need not be unit; ``t`` is in their units).
        num_samples: stratified coarse samples per ray; num_importance: extra samples from
            the coarse weights (0 = no fine pass).

    Returns:
        (coarse, fine) :class:`RenderOutput`; ``fine`` is None when ``num_importance == 0``.
        The fine pass evaluates all ``num_samples + num_importance`` sorted samples.
    """
    if origins.shape != directions.shape or origins.shape[-1] != 3:
        raise ValueError(f"expected origins and directions of shape (..., 3), got {tuple(origins.shape)} and {tuple(directions.shape)}")
    t_enter, t_exit = ray_box_intersection(origins, directions, bounds)
    t_near = t_enter.clamp_min(near)
    t_far = t_exit.clamp_max(far)
    hit = (t_far > t_near).to(origins.dtype)
    t_far = torch.maximum(t_far, t_near + 1e-6)
    norm = directions.norm(dim=-1)

    def run(t: Tensor) -> RenderOutput:
        pts = origins.unsqueeze(-2) + t.unsqueeze(-1) * directions.unsqueeze(-2)
        dirs = directions.unsqueeze(-2).expand_as(pts)
        sigma, rgb, feature = field_fn(pts, dirs)
        return composite(sigma * hit.unsqueeze(-1), rgb, feature, t, t_far, norm)

    t_coarse = stratified_samples(t_near, t_far, num_samples, perturb, generator)
    coarse = run(t_coarse)
    if num_importance <= 0:
        return coarse, None
    mids = 0.5 * (t_coarse[..., 1:] + t_coarse[..., :-1])
    bins = torch.cat([t_near.unsqueeze(-1), mids, t_far.unsqueeze(-1)], dim=-1)  # (..., S + 1) edges of each sample's cell
    t_fine = sample_pdf(bins, coarse.weights, num_importance, perturb, generator)
    t_all, _ = torch.sort(torch.cat([t_coarse, t_fine], dim=-1), dim=-1)
    return coarse, run(t_all)


def volume_field_fn(field: NeuralFeatureField, volume: Tensor, bounds: BoundsLike) -> FieldFn:
    """Bind a volume feature (B, C, X, Y, Z) to ``field``: points (B, ..., 3) → σ, rgb, feature."""

    def fn(points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return field(points, directions, sample_volume(volume, points, bounds))

    return fn
