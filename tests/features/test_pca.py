from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from dnact_rl.features.pca import feature_pca_png, feature_pca_rgb, fit_pca_basis


def _two_region_features(d: int = 16, h: int = 12, w: int = 12) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(d, generator=g), torch.randn(d, generator=g)
    f = a[:, None, None].expand(d, h, w).clone()
    f[:, :, w // 2:] = b[:, None, None]
    return f + 0.01 * torch.randn(d, h, w, generator=g)


def test_pca_colours_separate_distinct_regions():
    rgb = feature_pca_rgb(_two_region_features())
    assert rgb.shape == (12, 12, 3) and rgb.dtype == np.uint8
    left, right = rgb[:, :6].reshape(-1, 3).astype(float).mean(0), rgb[:, 6:].reshape(-1, 3).astype(float).mean(0)
    assert np.abs(left - right).max() > 100


def test_pca_basis_is_deterministic_and_shared():
    f = _two_region_features()
    b1, b2 = fit_pca_basis(f), fit_pca_basis(f.clone())
    torch.testing.assert_close(b1.components, b2.components)
    assert np.array_equal(feature_pca_rgb(f, b1), feature_pca_rgb(f, b2))


def test_pca_png_shows_image_and_maps_side_by_side(tmp_path):
    img = np.zeros((24, 24, 3), np.uint8)
    img[:, 12:] = 255
    f = _two_region_features()
    path = feature_pca_png(img, f, tmp_path / "pca.png", others={"same": f})
    out = np.asarray(Image.open(path))
    assert out.shape == (24, 3 * 24 + 2 * 2, 3)
    assert np.array_equal(out[:, :24], img)
    assert np.array_equal(out[:, 26:50], out[:, 52:76])  # identical maps, identical colours (shared basis)
