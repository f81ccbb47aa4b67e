"""Neural feature field pieces: volume sampling, rays, sampling, compositing against closed forms."""
from __future__ import annotations

import math

import pytest
import torch

from dnact_rl.config import RenderConfig
from dnact_rl.modules.nerf import (NeuralFeatureField, camera_rays, composite, pixel_centers, positional_encoding,
                                   ray_box_intersection, render_rays, sample_pdf, sample_volume, stratified_samples)

BOUNDS = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))


# ----------------------------------------------------------------------------- analytic slab
def _slab_field(z0: float, z1: float, sigma: float, colour: tuple[float, float, float], feature_dim: int = 4):
    """Constant density ``sigma`` and colour between world heights z0 and z1, empty elsewhere."""
    c = torch.tensor(colour)

    def fn(points, directions):
        inside = (points[..., 2] >= z0) & (points[..., 2] < z1)
        s = torch.where(inside, torch.full_like(points[..., 2], sigma), torch.zeros_like(points[..., 2]))
        rgb = c.expand(*points.shape[:-1], 3)
        feat = torch.arange(feature_dim, dtype=torch.float32).expand(*points.shape[:-1], feature_dim)
        return s, rgb, feat

    return fn


def test_compositing_a_constant_density_slab_matches_closed_form_exactly():
    """Samples on a grid aligned with the slab: the quadrature is exact for piecewise-constant density."""
    sigma, a, b, n = 7.0, 0.3, 0.55, 100  # slab between t = a and t = b on t in [0, 1]
    t = torch.arange(n, dtype=torch.float64) / n
    inside = (t >= a - 1e-9) & (t < b - 1e-9)
    s = torch.where(inside, torch.tensor(sigma, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64))
    colour = torch.tensor([0.2, 0.6, 0.9], dtype=torch.float64)
    out = composite(s, colour.expand(n, 3), torch.ones(n, 2, dtype=torch.float64), t, torch.tensor(1.0, dtype=torch.float64))
    opacity = 1 - math.exp(-sigma * (b - a))
    torch.testing.assert_close(out.opacity, torch.tensor(opacity, dtype=torch.float64))
    torch.testing.assert_close(out.rgb, colour * opacity)
    torch.testing.assert_close(out.feature, torch.full((2,), opacity, dtype=torch.float64))
    # transmittance after sample i is exp(-sigma * length of slab before it)
    T = 1 - torch.cumsum(out.weights, 0)
    for i in (20, 40, 54, 80):
        covered = min(max((i + 1) / n - a, 0.0), b - a)
        assert abs(float(T[i]) - math.exp(-sigma * covered)) < 1e-9


@pytest.mark.parametrize("num_importance", [0, 32])
def test_rendering_a_slab_through_render_rays_matches_closed_form(num_importance):
    """Vertical rays through a horizontal slab: colour, opacity and expected depth within quadrature error."""
    g = torch.Generator().manual_seed(0)
    sigma, z0, z1 = 12.0, 0.4, 0.6
    colour = (0.9, 0.3, 0.1)
    xy = torch.rand(64, 2, generator=g) * 0.8 - 0.4
    origins = torch.cat([xy, torch.full((64, 1), 2.0)], dim=-1)  # 1 m above the box top, looking down
    directions = torch.tensor([0.0, 0.0, -1.0]).expand(64, 3)
    coarse, fine = render_rays(_slab_field(z0, z1, sigma, colour), origins, directions, BOUNDS, num_samples=256,
                               num_importance=num_importance, perturb=True, generator=g)
    L = z1 - z0
    opacity = 1 - math.exp(-sigma * L)
    t_in = 2.0 - z1  # ray enters the slab at depth 1.4
    depth = t_in * opacity + (1 - math.exp(-sigma * L) * (1 + sigma * L)) / sigma  # ∫ t T(t) σ dt over the slab
    for out in [coarse] + ([fine] if fine is not None else []):
        assert torch.allclose(out.opacity, torch.tensor(opacity), atol=1.5e-2)
        assert torch.allclose(out.rgb, torch.tensor(colour) * opacity, atol=1.5e-2)
        assert torch.allclose(out.depth, torch.tensor(depth), atol=1e-2)
    if fine is not None:
        assert fine.t.shape[-1] == 256 + 32


def test_importance_samples_concentrate_where_the_weights_are():
    g = torch.Generator().manual_seed(0)
    origins = torch.tensor([[0.0, 0.0, 2.0]])
    directions = torch.tensor([[0.0, 0.0, -1.0]])
    coarse, fine = render_rays(_slab_field(0.45, 0.5, 200.0, (1, 1, 1)), origins, directions, BOUNDS, num_samples=32,
                               num_importance=64, perturb=True, generator=g)
    z_fine = 2.0 - fine.t[0]
    near_surface = ((z_fine > 0.4) & (z_fine < 0.52)).float().sum()
    assert near_surface >= 0.6 * 64  # the 12 cm around the opaque surface: 10 % of the ray, > 60 % of the fine samples


def test_sample_pdf_reproduces_a_step_pdf():
    bins = torch.linspace(0, 1, 5).expand(1, 5)
    weights = torch.tensor([[0.0, 3.0, 1.0, 0.0]])
    x = sample_pdf(bins, weights, 4000, perturb=True, generator=torch.Generator().manual_seed(0))[0]
    assert abs(float(((x >= 0.25) & (x < 0.5)).float().mean()) - 0.75) < 0.03
    assert float(((x < 0.25) | (x >= 0.75)).float().mean()) < 0.01


def test_stratified_samples_fill_each_bin_once():
    t = stratified_samples(torch.tensor([1.0]), torch.tensor([3.0]), 8, perturb=True, generator=torch.Generator().manual_seed(0))[0]
    bins = ((t - 1.0) / 0.25).floor()
    assert torch.equal(bins, torch.arange(8, dtype=torch.float32))


def test_ray_box_intersection_enters_and_exits_the_box():
    t0, t1 = ray_box_intersection(torch.tensor([[0.0, 0.0, 3.0], [2.0, 2.0, 3.0]]), torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, -1.0]]), BOUNDS)
    torch.testing.assert_close(t0[0], torch.tensor(1.0))
    torch.testing.assert_close(t1[0], torch.tensor(1.5))
    assert t0[1] > t1[1]  # misses


# ----------------------------------------------------------------------------- rays
def _random_camera(seed: int):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(4, generator=g), dim=0)
    w, x, y, z = q.tolist()
    R = torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = torch.eye(4)
    T[:3, :3], T[:3, 3] = R, torch.randn(3, generator=g)
    K = torch.tensor([[80.0, 0.0, 33.0], [0.0, 75.0, 22.0], [0.0, 0.0, 1.0]])
    return K, T, g


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rays_hit_the_world_points_the_depth_image_says(seed):
    """Project world points into the camera (world→camera, K); the ray of that pixel at t = depth returns them."""
    K, T, g = _random_camera(seed)
    cam_pts = torch.cat([torch.rand(50, 2, generator=g) - 0.5, 0.5 + 2 * torch.rand(50, 1, generator=g)], dim=-1)
    world = cam_pts @ T[:3, :3].T + T[:3, 3]
    # forward projection, written independently of camera_rays: x_cam = T^-1 x_world, pixel = K x_cam / z
    x_cam = (torch.linalg.inv(T) @ torch.cat([world, torch.ones(50, 1)], dim=-1).T).T[:, :3]
    depth = x_cam[:, 2]
    uv = (x_cam @ K.T)[:, :2] / depth.unsqueeze(-1)
    origins, directions = camera_rays(K, T, uv)
    torch.testing.assert_close(origins + depth.unsqueeze(-1) * directions, world, atol=1e-5, rtol=1e-5)


def test_pixel_centres_and_batched_cameras():
    K, T, _ = _random_camera(3)
    pix = pixel_centers(4, 6)
    assert pix.shape == (4, 6, 2) and pix[0, 0].tolist() == [0.5, 0.5] and pix[3, 5].tolist() == [5.5, 3.5]
    o, d = camera_rays(K.expand(2, 3, 3), T.expand(2, 4, 4), pix.reshape(1, -1, 2).expand(2, -1, -1))
    assert o.shape == d.shape == (2, 24, 3)
    # the principal point's ray is the camera z axis
    o, d = camera_rays(K, T, torch.tensor([[33.0, 22.0]]))
    torch.testing.assert_close(d[0], T[:3, 2])


# ----------------------------------------------------------------------------- volume sampling and field
def test_sample_volume_is_trilinear_in_xyz_order():
    R = 6
    vol = torch.zeros(1, 1, R, R, R)
    vol[0, 0, 1, 2, 4] = 1.0  # voxel (i, j, k) = (1, 2, 4) along (x, y, z)
    centre = torch.tensor(BOUNDS[0]) + (torch.tensor([1, 2, 4]) + 0.5) / R
    swapped = torch.tensor(BOUNDS[0]) + (torch.tensor([4, 2, 1]) + 0.5) / R
    halfway = centre + torch.tensor([0.5 / R, 0.0, 0.0])
    out = sample_volume(vol, torch.stack([centre, swapped, halfway]).view(1, 3, 3), BOUNDS)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([1.0, 0.0, 0.5]))


def test_sample_volume_reproduces_a_linear_field_and_any_point_layout():
    R = 8
    c = (torch.arange(R) + 0.5) / R
    x, y, z = torch.meshgrid(c, c, c, indexing="ij")
    vol = torch.stack([x, 2 * y - z]).unsqueeze(0).expand(2, 2, R, R, R)
    q = 0.1 + 0.8 * torch.rand(2, 5, 7, 3, generator=torch.Generator().manual_seed(0))  # interior, normalised
    world = torch.tensor(BOUNDS[0]) + q
    out = sample_volume(vol, world, BOUNDS)
    assert out.shape == (2, 5, 7, 2)
    torch.testing.assert_close(out, torch.stack([q[..., 0], 2 * q[..., 1] - q[..., 2]], dim=-1), atol=1e-5, rtol=1e-5)


def test_sample_volume_rejects_mismatched_batch():
    with pytest.raises(ValueError, match="points of shape"):
        sample_volume(torch.zeros(2, 3, 4, 4, 4), torch.zeros(3, 10, 3), BOUNDS)


def test_positional_encoding_size_and_values():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 3 * 5)
    torch.testing.assert_close(pe[0, 3:6], torch.sin(math.pi * x[0]))
    torch.testing.assert_close(pe[0, 12:15], torch.cos(2 * math.pi * x[0]))


def test_field_outputs_density_colour_feature_for_any_leading_shape():
    field = NeuralFeatureField(RenderConfig(hidden_dim=16, num_layers=3, pos_freqs=2, dir_freqs=1), volume_dim=5,
                               feature_dim=7, bounds=BOUNDS, resolution=10)
    pts = torch.rand(2, 3, 4, 3)
    sigma, rgb, feat = field(pts, torch.randn(2, 3, 4, 3), torch.randn(2, 3, 4, 5))
    assert sigma.shape == (2, 3, 4) and rgb.shape == (2, 3, 4, 3) and feat.shape == (2, 3, 4, 7)
    assert torch.all(sigma >= 0) and torch.all((rgb >= 0) & (rgb <= 1))
    with pytest.raises(ValueError, match="volume_features of shape"):
        field(pts, pts, torch.randn(2, 3, 4, 6))


@pytest.mark.parametrize("bias", [-3.0, -6.0])
def test_density_bias_init_sets_the_starting_optical_depth_per_voxel(bias):
    """At initialisation (density weights zeroed to isolate the bias) every point has σ · voxel = softplus(b)."""
    field = NeuralFeatureField(RenderConfig(hidden_dim=16, num_layers=2, pos_freqs=2, dir_freqs=1, density_bias_init=bias),
                               volume_dim=5, feature_dim=3, bounds=BOUNDS, resolution=10)
    torch.nn.init.zeros_(field.density.weight)
    pts = torch.rand(64, 3) - torch.tensor([0.5, 0.5, 0.0])
    sigma, _, _ = field(pts, torch.randn(64, 3), torch.randn(64, 5))
    torch.testing.assert_close(sigma * field.voxel_size, torch.full((64,), math.log1p(math.exp(bias))))
    # -6 leaves a ray across 10 voxels nearly transparent (< 3 % opacity); -3 does not (> 35 %)
    opacity = 1 - math.exp(-10 * math.log1p(math.exp(bias)))
    assert (opacity < 0.03) if bias == -6.0 else (opacity > 0.35)
