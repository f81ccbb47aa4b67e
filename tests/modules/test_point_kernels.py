"""The compiled point kernels (numba) against the torch / NumPy ops they stand in for: the same FPS indices,
``topk``'s values and indices (ties and NaN included), and the fallback used where numba is missing."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl.modules import point_kernels as pk
from dnact_rl.modules import pointnext as pn

pytestmark = pytest.mark.skipif(not pk.AVAILABLE, reason="numba is not installed")


def _distances(B: int = 3, M: int = 40, N: int = 200, grid: bool = False, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = 0.4 * torch.rand(B, N, 3, generator=g) - 0.2
    if grid:  # 1 cm grid: many equal distances
        xyz = (xyz * 100).round() / 100
    return pn._square_distances(xyz[:, :M], xyz)


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("k", [1, 3, 8, 16])
def test_rows_kernel_agrees_with_topk_where_it_does_not_flag(grid, k):
    d = _distances(grid=grid)
    v, i, flagged = pk.smallest_k_rows(d.reshape(-1, d.shape[-1]).numpy(), k)
    rv, ri = d.reshape(-1, d.shape[-1]).topk(k, dim=-1, largest=False, sorted=True)
    keep = ~flagged
    assert np.array_equal(v[keep], rv.numpy()[keep]) and np.array_equal(i[keep], ri.numpy()[keep])
    if grid and k >= 8:
        assert flagged.any()  # the grid has ties among the 9 nearest, and they are flagged for topk to redo
    # a flagged row holds a tie among its k + 1 smallest
    for r in np.flatnonzero(flagged):
        smallest = np.sort(d.reshape(-1, d.shape[-1])[r].numpy())[: k + 1]
        assert (smallest[1:] == smallest[:-1]).any()


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("k", [1, 3, 8])
def test_columns_kernel_is_the_rows_kernel_of_the_transpose(grid, k):
    """Down the columns in memory order (no transposed copy): the same flags, and the same values and indices
    wherever a column is not flagged (flagged ones are redone by topk) — ties and NaN included."""
    d = _distances(grid=grid).clone()
    d[0, 5, :7] = float("nan")
    d[1, :, 3] = float("nan")  # a whole column of NaN: too few values, flagged
    v, i, f = pk.smallest_k_columns(d.numpy(), k)
    tv, ti, tf = pk.smallest_k_rows(np.ascontiguousarray(d.transpose(1, 2).numpy()).reshape(-1, d.shape[1]), k)
    f, keep = f.reshape(-1), ~tf
    assert np.array_equal(f, tf) and f[d.shape[2] + 3]
    assert np.array_equal(v.reshape(-1, k)[keep], tv[keep]) and np.array_equal(i.reshape(-1, k)[keep], ti[keep])
    if grid and k == 8:
        assert f.any()


def test_nan_is_never_among_the_smallest_and_too_few_values_are_flagged():
    row = np.array([[np.nan, 3.0, 1.0, np.nan, 2.0, 5.0, 4.0], [np.nan, np.nan, 1.0, np.nan, np.nan, np.nan, 2.0]], dtype=np.float32)
    v, i, flagged = pk.smallest_k_rows(row, 2)
    assert v[0].tolist() == [1.0, 2.0] and i[0].tolist() == [2, 4] and not flagged[0]
    assert flagged[1]  # two non-NaN values cannot show the third smallest: topk decides
    sv, si = pn.smallest_k(torch.from_numpy(row), 2)
    rv, ri = torch.from_numpy(row).topk(2, dim=-1, largest=False, sorted=True)
    assert torch.equal(si, ri) and torch.equal(sv, rv)


@pytest.mark.parametrize("grid", [False, True])
def test_fps_kernel_picks_the_numpy_indices(grid):
    g = torch.Generator().manual_seed(1)
    xyz = 0.4 * torch.rand(3, 300, 3, generator=g) - 0.2
    if grid:
        xyz = (xyz * 100).round() / 100
    coords = xyz.permute(2, 0, 1).contiguous().numpy()
    for m in (1, 64, 300):
        assert np.array_equal(pk.fps(coords, m), pn._fps_numpy(coords, m))


@pytest.mark.parametrize("grid", [False, True])
def test_point_ops_without_numba_give_the_same_indices(grid, monkeypatch):
    g = torch.Generator().manual_seed(2)
    xyz = 0.4 * torch.rand(2, 256, 3, generator=g) - 0.2
    if grid:
        xyz = (xyz * 100).round() / 100
    d = pn._square_distances(xyz[:, :64], xyz)
    compiled = (pn.farthest_point_sample(xyz, 64), pn.smallest_k(d, 8), pn.smallest_k(d.transpose(1, 2), 3))
    monkeypatch.setattr(pk, "AVAILABLE", False)
    fallback = (pn.farthest_point_sample(xyz, 64), pn.smallest_k(d, 8), pn.smallest_k(d.transpose(1, 2), 3))
    assert torch.equal(compiled[0], fallback[0])
    for (v, i), (fv, fi) in zip(compiled[1:], fallback[1:]):
        assert torch.equal(v, fv) and torch.equal(i, fi)


def _reference_ball(d: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    v, i = d.topk(k, dim=-1, largest=False, sorted=True)
    return torch.where(v > radius * radius, i[..., :1], i)


@pytest.mark.parametrize("kind", ["uniform", "grid", "duplicates"])
@pytest.mark.parametrize("radius", [0.02, 0.05, 0.15, 1.0])
def test_ball_query_kernel_gives_the_reference_ball(kind, radius):
    g = torch.Generator().manual_seed(3)
    xyz = 0.4 * torch.rand(3, 300, 3, generator=g) - 0.2
    if kind == "grid":
        xyz = (xyz * 100).round() / 100
    elif kind == "duplicates":
        xyz[:, 150:] = xyz[:, :150]
    centres = xyz[:, :70] + 0.01  # off the points: some balls hold no point at the smallest radius
    d = pn._square_distances(centres, xyz)
    for k in (1, 8, 16):
        ref = _reference_ball(d, radius, k)
        assert torch.equal(pn.ball_query(xyz, centres, radius, k, d), ref), (kind, radius, k)
        assert torch.equal(pn.ball_query(xyz, centres, radius, k), ref), (kind, radius, k)  # distances in chunks


def test_ball_query_kernel_compares_with_the_radius_in_float32_and_flags_ties():
    r = 0.15  # float32(r * r) > r * r: torch compares the float32 distances with float32(r * r)
    r2 = np.float32(r * r)
    assert float(r2) > r * r
    rows = np.array([[0.5, r2, 0.3, np.nextafter(r2, np.float32(1)), 0.01, 0.9],  # r2 itself is inside the ball
                     [0.5, 0.4, 0.3, 0.4, 0.2, 0.9],                              # empty ball: padded with the nearest
                     [0.5, 0.4, 0.3, 0.3, 0.9, 0.8],                              # empty ball, two nearest tie: flagged
                     [0.5, 0.3, 0.3, 0.1, 0.9, 0.8]], dtype=np.float32)          # a tie, then a nearer point: not
    idx, flagged = pk.ball_rows(rows, r2, 3)
    assert idx[0].tolist() == [4, 1, 4] and idx[1].tolist() == [4, 4, 4]
    assert flagged.tolist() == [False, False, True, False]
    assert torch.equal(torch.from_numpy(idx[[0, 1, 3]]), _reference_ball(torch.from_numpy(rows[[0, 1, 3]]), r, 3))


def test_ball_query_with_nan_distances_is_the_reference():
    g = torch.Generator().manual_seed(4)
    xyz = 0.4 * torch.rand(2, 50, 3, generator=g) - 0.2
    d = pn._square_distances(xyz[:, :10], xyz)
    d[0, 3, 7] = float("nan")
    d[1, :, 2:] = float("nan")  # rows with fewer than k other values: topk keeps NaN, and `NaN > r2` is False
    assert torch.equal(pn.ball_query(xyz, xyz[:, :10], 0.05, 8, d), _reference_ball(d, 0.05, 8))


def _pool_input(dtype: torch.dtype, seed: int = 0) -> torch.Tensor:
    """(B, M, k, C) neighbour features with repeated neighbours (a padded ball), ±0, ±inf and NaN among them."""
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(3, 20, 9, 17, generator=g)
    h[:, :, 4] = h[:, :, 1]  # a padded ball repeats its nearest point: equal maxima, the first must win
    h[0, 0, :, 0] = torch.tensor([0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0])
    h[0, 1, :, 0] = torch.tensor([-0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0])
    h[0, 2, 3, 1], h[0, 2, 6, 1] = float("nan"), float("nan")
    h[0, 3, 5, 2], h[0, 4, :, 3] = float("inf"), float("-inf")
    return h.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_neighbour_max_is_torch_max_bit_for_bit_forward_and_backward(dtype):
    h = _pool_input(dtype).requires_grad_()
    grad = torch.randn(3, 20, 17, generator=torch.Generator().manual_seed(1)).to(dtype)
    ref = h.max(dim=2).values
    ref_grad, = torch.autograd.grad(ref, h, grad)
    out = pn.neighbour_max(h)
    out_grad, = torch.autograd.grad(out, h, grad)
    bits = torch.int16 if dtype == torch.bfloat16 else torch.int32
    assert out.dtype == dtype and out.shape == (3, 20, 17)
    assert torch.equal(out.view(bits), ref.view(bits))  # the same bits: −0 stays −0, NaN propagates
    assert torch.equal(out_grad.view(bits), ref_grad.view(bits))  # the gradient at the first maximum, as max's


def test_neighbour_max_falls_back_to_torch_where_the_kernel_is_off(monkeypatch):
    h = _pool_input(torch.float32)

    def kernel(*args, **kwargs):
        raise AssertionError("the kernel ran")

    monkeypatch.setattr(pk, "max_middle", kernel)
    with pytest.raises(AssertionError, match="the kernel ran"):
        pn.neighbour_max(h)
    assert torch.equal(pn.neighbour_max(h.double()).view(torch.int64), h.double().max(dim=2).values.view(torch.int64))
    monkeypatch.setattr(pk, "MAX_POOL", False)
    assert torch.equal(pn.neighbour_max(h).view(torch.int32), h.max(dim=2).values.view(torch.int32))


def test_max_middle_kernel_on_arrays():
    x = np.array([[[1.0, -2.0], [3.0, -2.0], [3.0, np.nan]]], dtype=np.float32)  # (R=1, k=3, C=2)
    values, idx = pk.max_middle(x)
    assert values[0, 0] == 3.0 and idx[0, 0] == 1 and np.isnan(values[0, 1]) and idx[0, 1] == 2
    g = np.array([[5, 7]], dtype=np.int32)
    assert pk.max_middle_backward(g, idx, 3).tolist() == [[[0, 0], [5, 0], [0, 7]]]


@pytest.mark.parametrize("shape", [(3, 40, 11, 5), (2, 64, 16, 32)])  # (B, N, M, C)
def test_interpolation_kernel_is_the_torch_ops_bit_for_bit(shape):
    B, N, M, C = shape
    g = torch.Generator().manual_seed(0)
    features = torch.randn(B, M, C, generator=g, requires_grad=True)
    idx = torch.randint(0, M, (B, N, 3), generator=g)
    idx[:, :4] = idx[:, :1]  # repeated neighbours: their gradients add into one row
    w = torch.rand(B, N, 3, generator=g)
    w = w / w.sum(-1, keepdim=True)
    grad = torch.randn(B, N, C, generator=g)
    ref = (pn.group(features, idx) * w.unsqueeze(-1)).sum(2)
    ref_grad, = torch.autograd.grad(ref, features, grad)
    out = pn.interpolate(features, idx, w)
    out_grad, = torch.autograd.grad(out, features, grad)
    assert torch.equal(out, ref) and torch.equal(out_grad, ref_grad)


def test_interpolation_falls_back_to_torch_for_other_dtypes_and_weights_with_gradients(monkeypatch):
    def kernel(*args, **kwargs):
        raise AssertionError("the kernel ran")

    monkeypatch.setattr(pk, "interpolate", kernel)
    features, idx = torch.randn(2, 8, 4), torch.randint(0, 8, (2, 5, 3))
    w = torch.rand(2, 5, 3)
    with pytest.raises(AssertionError, match="the kernel ran"):
        pn.interpolate(features, idx, w)
    for f, ww in ((features.double(), w.double()), (features.bfloat16(), w), (features, w.clone().requires_grad_())):
        ref = (pn.group(f, idx) * ww.unsqueeze(-1).to(f.dtype)).sum(2)
        assert torch.equal(pn.interpolate(f, idx, ww), ref)
