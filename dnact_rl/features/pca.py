"""Feature maps as pictures: the first 3 principal components → RGB, next to the image.

:func:`fit_pca_basis` fits the basis on one map; :func:`feature_pca_rgb` applies a basis
(so a rendered feature map and its target can be shown in the same colours);
:func:`feature_pca_png` writes ``image | PCA(target) [| PCA(other maps)…]`` as one PNG.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class PCABasis:
    """Mean ``(D,)``, components ``(3, D)`` and the per-component display range ``lo, hi (3,)``."""

    mean: torch.Tensor
    components: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor


def _as_chw(features: torch.Tensor | np.ndarray) -> torch.Tensor:
    f = torch.as_tensor(np.asarray(features) if not isinstance(features, torch.Tensor) else features).detach()
    if f.dim() != 3:
        raise ValueError(f"expected features of shape (D, H, W), got {tuple(f.shape)}")
    return f.to(torch.float32).cpu()


def fit_pca_basis(features: torch.Tensor | np.ndarray) -> PCABasis:
    """Principal components of the pixels of ``features (D, H, W)``; signs fixed (largest |loading| positive)."""
    f = _as_chw(features)
    d = f.shape[0]
    x = f.reshape(d, -1).T  # (N, D)
    mean = x.mean(0)
    xc = x - mean
    _, _, vh = torch.linalg.svd(xc.to(torch.float64), full_matrices=False)
    comps = torch.zeros(3, d, dtype=torch.float64)
    k = min(3, vh.shape[0])
    comps[:k] = vh[:k]
    signs = torch.sign(comps.gather(1, comps.abs().argmax(1, keepdim=True))).squeeze(1)
    comps = (comps * torch.where(signs == 0, torch.ones_like(signs), signs)[:, None]).to(torch.float32)
    proj = xc @ comps.T  # (N, 3)
    lo = torch.quantile(proj, 0.01, dim=0)
    hi = torch.quantile(proj, 0.99, dim=0)
    return PCABasis(mean, comps, lo, torch.maximum(hi, lo + 1e-6))


def feature_pca_rgb(features: torch.Tensor | np.ndarray, basis: PCABasis | None = None) -> np.ndarray:
    """``features (D, H, W)`` → ``(H, W, 3)`` uint8, the 3 principal components as RGB."""
    f = _as_chw(features)
    basis = basis or fit_pca_basis(f)
    d, h, w = f.shape
    if basis.mean.shape[0] != d:
        raise ValueError(f"PCA basis has {basis.mean.shape[0]} dims, features have {d}")
    proj = (f.reshape(d, -1).T - basis.mean) @ basis.components.T
    rgb = ((proj - basis.lo) / (basis.hi - basis.lo)).clamp(0, 1)
    return (rgb.reshape(h, w, 3).numpy() * 255).round().astype(np.uint8)


def _resize_rgb(rgb: np.ndarray, h: int, w: int) -> np.ndarray:
    if rgb.shape[:2] == (h, w):
        return rgb
    t = torch.from_numpy(rgb).permute(2, 0, 1)[None].float()
    return F.interpolate(t, size=(h, w), mode="nearest")[0].permute(1, 2, 0).round().byte().numpy()


def feature_pca_png(image: torch.Tensor | np.ndarray, features: torch.Tensor | np.ndarray, path: str | Path,
                    others: Mapping[str, torch.Tensor | np.ndarray] | None = None, scale: int = 1) -> Path:
    """Write ``image (H, W, 3) uint8 | PCA(features (D, h, w)) | PCA(other maps, same basis)…`` as a PNG.

    ``others`` (e.g. ``{"rendered": F̂}``) are coloured with the basis fitted on ``features``,
    so equal colours mean equal features. Feature maps are shown at the image size; ``scale``
    enlarges the whole strip (nearest neighbour) for small images. Returns the path.
    """
    from PIL import Image

    img = np.asarray(image.detach().cpu() if isinstance(image, torch.Tensor) else image)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected image of shape (H, W, 3) uint8, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    basis = fit_pca_basis(features)
    panels = [img, _resize_rgb(feature_pca_rgb(features, basis), h, w)]
    for name, other in (others or {}).items():
        o = _as_chw(other)
        if o.shape[0] != basis.mean.shape[0]:
            raise ValueError(f"feature map {name!r} has {o.shape[0]} dims, expected {basis.mean.shape[0]}")
        panels.append(_resize_rgb(feature_pca_rgb(o, basis), h, w))
    gap = np.full((h, 2, 3), 255, np.uint8)
    strip = np.concatenate([p for panel in panels for p in (panel, gap)][:-1], axis=1)
    if scale > 1:
        strip = strip.repeat(scale, 0).repeat(scale, 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from storage.atomic import atomic_path

    with atomic_path(path) as tmp:
        Image.fromarray(strip).save(tmp, format="PNG")
    return path
