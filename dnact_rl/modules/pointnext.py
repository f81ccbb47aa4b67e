"""PointNeXt point encoder (paper: v_p ∈ R^{4096×32}), pure PyTorch, no CUDA extensions.

Building blocks shared with the fusion decoder:

* :func:`farthest_point_sample` — iterative FPS (deterministic: starts at point 0),
* :func:`ball_query` — the ``k`` nearest points inside a radius (outside → the nearest),
  computed in chunks so the (M, N) distance matrix never exceeds ~32 MB,
* :func:`group` — gather per-neighbour features,
* :class:`SetAbstraction` — FPS → ball query → shared MLP on (relative xyz / r, features) → max,
* :class:`InvResMLP` — PointNeXt's inverted-residual block (local aggregation + pointwise
  expansion MLP, residual),
* :class:`FeaturePropagation` — inverse-distance 3-NN interpolation back to the finer set,
  concatenated with the skip features, then an MLP.

Speed (profiled on a 2-core CPU at the tiny preset, where a training step is many small ops):
FPS and neighbour indices are computed without autograd; on CPU, FPS and the ``k`` smallest
distances of every row run as compiled numba loops (:mod:`dnact_rl.modules.point_kernels`: the
same float32 arithmetic and first-index argmax, and ``topk``'s result — rows with a tie are
redone by ``topk``), 1.5–2× faster than ``topk`` and 3.7× than the NumPy FPS loop they replaced, which
remain the fallback without numba; :class:`PointNeXt` hands each set abstraction's centroid × point
distance matrix, transposed, to the feature propagation that interpolates back onto those
points (the same values bit for bit, so the same neighbours, without recomputing them);
:func:`group` is an ``index_select`` on the flattened points (its backward is one
``index_add_`` instead of advanced indexing's ``index_put_``); the neighbour max pool is
``max`` (a scatter backward instead of ``amax``'s mask-and-divide; where a padded ball repeats
its nearest point the gradient goes to one copy instead of being split over identical ones,
which sums to the same gradient of the shared source point), computed on CPU by a compiled kernel
(:func:`neighbour_max`: ``max``'s values and first indices bit for bit, 5–7× faster forward + backward than
torch's kernel for a max with indices over a middle axis).

Every index the forward searches depends on the points only: :meth:`PointNeXt.plan` returns them, and a forward
given that plan skips the search (``train.point_views`` computes the plans of fixed point views once, with the
training dataset).

Normalisation is ``LayerNorm`` over channels rather than PointNeXt's BatchNorm: every
sample's output then depends on that sample only, so a batch of 1 at inference behaves as
in training, resumed runs are exact, and DDP gradients equal single-process gradients.

Dimensions: ``B`` batch (any leading shape is flattened), ``N`` points, ``M`` centroids,
``k`` neighbours, ``C`` channels.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from dnact_rl.config import POOL_NORMS, PointNeXtConfig
from dnact_rl.modules import point_kernels

_CHUNK_ELEMENTS = 1 << 23  # max B*M*N distances computed at once (32 MB of float32)


def _check_xyz(name: str, xyz: Tensor) -> None:
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"expected {name} of shape (B, N, 3), got {tuple(xyz.shape)}")


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, num_samples: int) -> Tensor:
    """Farthest point sampling.

    Args:
        xyz: (B, N, 3) points.
        num_samples: M ≤ N centroids to pick.

    Returns:
        (B, M) int64 indices into N; index 0 is always first, so the result is deterministic.
    """
    _check_xyz("xyz", xyz)
    B, N, _ = xyz.shape
    if not 0 < num_samples <= N:
        raise ValueError(f"expected 0 < num_samples <= N={N}, got {num_samples}")
    if xyz.device.type == "cpu":
        coords = xyz.detach().float().permute(2, 0, 1).contiguous().numpy()
        fps = point_kernels.fps if point_kernels.AVAILABLE else _fps_numpy
        return torch.from_numpy(fps(coords, num_samples))
    return _fps_torch(xyz, num_samples)


def _fps_torch(xyz: Tensor, num_samples: int) -> Tensor:
    """FPS as torch ops (the accelerator path): xyz (B, N, 3) → (B, M) int64."""
    B, N, _ = xyz.shape
    coords = xyz.float().permute(2, 0, 1).contiguous()  # (3, B, N): per-axis slabs, fast elementwise updates
    idx = torch.zeros(B, num_samples, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device)
    farthest = torch.zeros(B, dtype=torch.long, device=xyz.device)
    rows = torch.arange(B, device=xyz.device)
    for i in range(num_samples):
        idx[:, i] = farthest
        d = coords - coords[:, rows, farthest].unsqueeze(-1)
        torch.minimum(dist, d.mul_(d).sum(0), out=dist)
        farthest = dist.argmax(-1)
    return idx


def _fps_numpy(coords: np.ndarray, num_samples: int) -> np.ndarray:
    """FPS on CPU, the arithmetic of :func:`_fps_torch`: coords (3, B, N) float32 → (B, M) int64.

    The squared distance is ``(dx² + dy²) + dz²`` in float32 (torch's sum over the axis slabs),
    the running minimum the same, and ``argmax`` returns the first maximum in both, so the
    indices are equal; an op here costs ~1 µs of overhead instead of torch's ~10.
    """
    _, B, N = coords.shape
    x, y, z = coords
    flat = coords.reshape(3, B * N)
    offsets = np.arange(B, dtype=np.int64) * N
    idx = np.zeros((B, num_samples), dtype=np.int64)
    dist = np.full((B, N), np.inf, dtype=np.float32)
    d = np.empty((B, N), dtype=np.float32)
    t = np.empty((B, N), dtype=np.float32)
    farthest = np.zeros(B, dtype=np.int64)
    for i in range(num_samples):
        idx[:, i] = farthest
        centre = flat[:, farthest + offsets, None]  # (3, B, 1)
        np.subtract(x, centre[0], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, centre[1], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.subtract(z, centre[2], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.minimum(dist, d, out=dist)
        farthest = dist.argmax(-1)
    return idx


def _square_distances(a: Tensor, b: Tensor) -> Tensor:
    """(B, M, 3), (B, N, 3) → (B, M, N) squared distances ``(|a|² + |b|²) − 2 a·b`` (clamped at 0).

    Symmetric bit for bit: ``_square_distances(b, a)`` is the transpose (``test_pointnext``
    checks it), which lets :class:`PointNeXt` reuse a matrix. In place after the first sum.
    """
    d = a.square().sum(-1, keepdim=True) + b.square().sum(-1).unsqueeze(1)
    # one pass: baddbmm's ``d + (−2)·(a bᵀ)`` rounds as ``d − 2·(a bᵀ)`` (×2 is exact), two fewer passes over (B, M, N);
    # never under autocast (train.precision="bf16"): neighbours are chosen from these in the inputs' precision
    with torch.autocast(a.device.type, enabled=False):
        return torch.baddbmm(d, a, b.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)


def distance_matrix(query: Tensor, xyz: Tensor) -> Tensor | None:
    """Squared distances query × points (B, M, N) for reuse by :func:`knn` / :func:`ball_query`,
    or ``None`` when the matrix exceeds the chunk budget (those then compute it in chunks)."""
    _check_xyz("query", query)
    _check_xyz("xyz", xyz)
    if query.shape[0] * query.shape[1] * xyz.shape[1] > _CHUNK_ELEMENTS:
        return None
    with torch.no_grad():
        return _square_distances(query.float(), xyz.float())


# smallest_k by repeated min for k <= _LOOP_K over rows of n <= _LOOP_N (measured on this 2-core CPU: 1.5-3x faster
# than topk at k=3 over 128-long rows, strided or not; slower than topk over 1024-long strided rows)
_LOOP_K, _LOOP_N = 4, 256


@torch.no_grad()
def smallest_k(values: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The ``k`` smallest entries of every row: ``values (..., n) → (values (..., k), indices (..., k) int64)``, ascending.

    Exactly ``values.topk(k, largest=False, sorted=True)``, faster where CPU ``topk`` is slow —
    small ``k`` over short rows (its select-then-sort path, ``64·k > n``) or over a strided last
    dimension (the transposed distance matrix of :class:`FeaturePropagation`): ``k + 1`` rounds
    of ``min`` (a vectorised reduction), each masking its pick with ``inf``. Where the ``k + 1``
    smallest values of a row are distinct this is the only answer; the rows with an exact tie
    among them (``topk``'s order or choice among equal values is its sort's) are redone by ``topk``.
    """
    n = values.shape[-1]
    if point_kernels.AVAILABLE and values.device.type == "cpu" and values.dtype == torch.float32 and 0 < k < n \
            and values.numel() > 0:
        return _smallest_k_compiled(values, k)
    strided = values.stride(-1) != 1
    if k > _LOOP_K or k >= n or n > _LOOP_N or (not strided and 64 * k <= n) or values.numel() == 0:
        return values.topk(k, dim=-1, largest=False, sorted=True)
    work = values.clone()  # keeps the strides: the reductions stay over the same memory order
    vals, idxs = [], []
    for j in range(k + 1):
        v, i = work.min(dim=-1, keepdim=True)
        vals.append(v)
        idxs.append(i)
        if j < k:
            work.scatter_(-1, i, float("inf"))
    v, idx = torch.cat(vals, -1), torch.cat(idxs[:k], -1)
    tied = (v[..., 1:] == v[..., :-1]).any(-1)
    v = v[..., :k]
    if tied.any():
        v[tied], idx[tied] = values[tied].topk(k, dim=-1, largest=False, sorted=True)
    return v, idx


def _smallest_k_compiled(values: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """:func:`smallest_k` by the compiled kernels (CPU float32, ``0 < k < n``): rows whose ``k + 1`` smallest hold a
    tie (or too few non-NaN values) are redone by ``topk``, so the result is ``topk``'s."""
    lead, n = values.shape[:-1], values.shape[-1]
    if values.dim() >= 2 and values.transpose(-1, -2).is_contiguous() and not values.is_contiguous():
        # the transpose of a contiguous (..., m, n) matrix (FeaturePropagation's reused distances): its columns
        base = values.transpose(-1, -2).reshape(-1, values.shape[-1], values.shape[-2])
        v, i, flagged = point_kernels.smallest_k_columns(base.detach().numpy(), k)
    else:
        v, i, flagged = point_kernels.smallest_k_rows(values.detach().reshape(-1, n).contiguous().numpy(), k)
    v, i = torch.from_numpy(v).reshape(*lead, k), torch.from_numpy(i).reshape(*lead, k)
    flagged = torch.from_numpy(flagged).reshape(lead)
    if flagged.any():
        v[flagged], i[flagged] = values[flagged].topk(k, dim=-1, largest=False, sorted=True)
    return v, i


@torch.no_grad()
def knn(xyz: Tensor, query: Tensor, k: int, sq_dist: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest points of ``xyz`` to every query point.

    Args:
        xyz: (B, N, 3) reference points.
        query: (B, M, 3) query points.
        k: neighbours (≤ N).
        sq_dist: optional (B, M, N) query × reference squared distances from
            :func:`distance_matrix` (or its transpose), used instead of computing them.

    Returns:
        ``(sq_dist (B, M, k), idx (B, M, k) int64)``, nearest first.
    """
    k = min(k, xyz.shape[1])
    dists, idxs = zip(*(smallest_k(d, k) for d in _distance_chunks(xyz, query, sq_dist)))
    if len(dists) == 1:
        return dists[0], idxs[0]
    return torch.cat(dists, 1), torch.cat(idxs, 1)


def _distance_chunks(xyz: Tensor, query: Tensor, sq_dist: Tensor | None):
    """Query × point squared distances in chunks of query rows: xyz (B, N, 3), query (B, M, 3) → (B, m, N) float32
    tensors, m·B·N within ``_CHUNK_ELEMENTS``; a given ``sq_dist`` (B, M, N) (any strides) is the one chunk."""
    _check_xyz("xyz", xyz)
    _check_xyz("query", query)
    if xyz.shape[0] != query.shape[0]:
        raise ValueError(f"xyz and query batch sizes differ: {xyz.shape[0]} vs {query.shape[0]}")
    B, N, _ = xyz.shape
    M = query.shape[1]
    if sq_dist is not None:
        if sq_dist.shape != (B, M, N):
            raise ValueError(f"expected sq_dist of shape {(B, M, N)}, got {tuple(sq_dist.shape)}")
        yield sq_dist
        return
    chunk = max(1, _CHUNK_ELEMENTS // max(1, B * N))
    for s in range(0, M, chunk):
        yield _square_distances(query[:, s:s + chunk].float(), xyz.float())


def _pad_outside(d: Tensor, idx: Tensor, radius: float) -> Tensor:
    """The ball of ``k`` nearest ``(d, idx)`` (..., k), nearest first: neighbours beyond ``radius`` become the nearest."""
    return torch.where(d > radius * radius, idx[..., :1], idx)


@torch.no_grad()
def ball_query(xyz: Tensor, centres: Tensor, radius: float, k: int, sq_dist: Tensor | None = None) -> Tensor:
    """Up to ``k`` neighbours of each centre within ``radius``.

    Neighbours are the ``k`` nearest points; those farther than ``radius`` are replaced by
    the nearest point (as PointNet++ pads a ball with its first member).

    Args:
        xyz: (B, N, 3) points.
        centres: (B, M, 3) ball centres.
        radius: ball radius (same unit as xyz, metres).
        k: neighbours per ball.
        sq_dist: optional (B, M, N) centre × point squared distances (see :func:`knn`).

    Returns:
        (B, M, k') int64 indices into N, ``k' = min(k, N)``.
    """
    N = xyz.shape[1]
    if point_kernels.AVAILABLE and xyz.device.type == "cpu" and 0 < k < N and (sq_dist is None or sq_dist.dtype == torch.float32):
        return _ball_query_compiled(xyz, centres, radius, k, sq_dist)
    return _pad_outside(*knn(xyz, centres, k, sq_dist), radius)


def _ball_query_compiled(xyz: Tensor, centres: Tensor, radius: float, k: int, sq_dist: Tensor | None) -> Tensor:
    """:func:`ball_query` by the compiled kernel (CPU, ``0 < k < N``): one pass per row keeps only the points inside
    the ball (a ``topk`` of the whole row is not needed to pad with the nearest); flagged rows (ties) and distances
    with a NaN are done by ``topk``. ``d > r²`` compares in float32, as torch compares a float32 tensor with a Python float."""
    B, N = xyz.shape[:2]
    r2 = np.float32(radius * radius)
    out = []
    for d in _distance_chunks(xyz, centres, sq_dist):
        rows = d.detach().reshape(-1, N).contiguous()
        # any NaN ⟺ a NaN sum (the distances are >= 0: no inf − inf), one reduction instead of a mask and an any();
        # then topk's handling of NaN, row by row: the reference ops
        if torch.isnan(rows.sum()):
            out.append(_pad_outside(*rows.topk(k, dim=-1, largest=False, sorted=True), radius).view(B, -1, k))
            continue
        idx, flagged = point_kernels.ball_rows(rows.numpy(), r2, k)
        idx, flagged = torch.from_numpy(idx), torch.from_numpy(flagged)
        if flagged.any():
            idx[flagged] = _pad_outside(*rows[flagged].topk(k, dim=-1, largest=False, sorted=True), radius)
        out.append(idx.view(B, -1, k))
    return out[0] if len(out) == 1 else torch.cat(out, 1)


def group(features: Tensor, idx: Tensor) -> Tensor:
    """Gather neighbour features.

    Args:
        features: (B, N, C).
        idx: (B, M, k) int64 indices into N.

    Returns:
        (B, M, k, C).
    """
    if features.dim() != 3 or idx.dim() != 3 or features.shape[0] != idx.shape[0]:
        raise ValueError(f"expected features (B, N, C) and idx (B, M, k), got {tuple(features.shape)} and {tuple(idx.shape)}")
    B, N, C = features.shape
    flat = (idx + torch.arange(0, B * N, N, device=idx.device).view(-1, 1, 1)).reshape(-1)
    return features.reshape(B * N, C).index_select(0, flat).view(*idx.shape, C)


class _NarrowLinear(torch.autograd.Function):
    """``x (..., K) @ weight (C, K)ᵀ`` for a handful of input channels K (relative xyz: K = 3), with the weight
    gradient computed as ``(xᵀ g)ᵀ``: the same sums, but BLAS is ~6× faster with the K-row operand first than
    with ``gᵀ x`` (F.linear's backward, which reduces ``B·M·k`` rows into a K = 3 wide result at ~3 GFLOP/s).
    The backward runs in float32 (it is small); the forward in the ambient autocast dtype, like ``F.linear``."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor) -> Tensor:
        ctx.save_for_backward(x, weight)
        return x @ weight.t()

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        wide = torch.promote_types(weight.dtype, torch.float32)
        g = grad.reshape(-1, grad.shape[-1]).to(wide)
        grad_x = (g @ weight.to(wide)).reshape(x.shape).to(x.dtype) if ctx.needs_input_grad[0] else None
        grad_w = (x.reshape(-1, x.shape[-1]).to(wide).t() @ g).t().to(weight.dtype) if ctx.needs_input_grad[1] else None
        return grad_x, grad_w


def narrow_linear(x: Tensor, weight: Tensor) -> Tensor:
    """``F.linear(x, weight)`` without bias for few input channels: ``x (..., K), weight (C, K) → (..., C)`` (see :class:`_NarrowLinear`)."""
    return _NarrowLinear.apply(x, weight)


_BITS = {torch.float32: torch.int32, torch.bfloat16: torch.int16}


class _NeighbourMax(torch.autograd.Function):
    """``h.max(dim=2).values`` of ``h (B, M, k, C)`` through :func:`point_kernels.max_middle` (values, first indices)
    and its gradient through :func:`point_kernels.max_middle_backward` — what ``max`` computes, bit for bit, forward
    and backward, in float32 or bfloat16 (compared on their bits, no conversion)."""

    @staticmethod
    def forward(ctx, h: Tensor) -> Tensor:
        B, M, k, C = h.shape
        x = h.detach().reshape(B * M, k, C).contiguous()
        bf16 = x.dtype == torch.bfloat16
        values, idx = point_kernels.max_middle((x.view(torch.int16) if bf16 else x).numpy(), bf16_bits=bf16)
        ctx.save_for_backward(torch.from_numpy(idx))
        ctx.shape, ctx.dtype = (B, M, k, C), h.dtype
        out = torch.from_numpy(values)
        return (out.view(torch.bfloat16) if bf16 else out).view(B, M, C)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (idx,) = ctx.saved_tensors
        B, M, k, C = ctx.shape
        g = grad.to(ctx.dtype).reshape(B * M, C).contiguous()
        out = point_kernels.max_middle_backward(g.view(_BITS[ctx.dtype]).numpy(), idx.numpy(), k)
        return torch.from_numpy(out).view(ctx.dtype).view(B, M, k, C)


class _Interpolate(torch.autograd.Function):
    """``(group(features, idx) * w.unsqueeze(-1)).sum(2)`` through :func:`point_kernels.interpolate` (float32, the
    weights without gradient), its features' gradient through :func:`point_kernels.interpolate_backward`: the same
    products and sums in the same order, bit for bit."""

    @staticmethod
    def forward(ctx, features: Tensor, idx: Tensor, w: Tensor) -> Tensor:
        idx, w = idx.contiguous(), w.contiguous()
        out = point_kernels.interpolate(features.detach().contiguous().numpy(), idx.numpy(), w.numpy())
        ctx.save_for_backward(idx, w)
        ctx.num_rows = features.shape[1]
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        idx, w = ctx.saved_tensors
        out = point_kernels.interpolate_backward(grad.to(torch.float32).contiguous().numpy(), idx.numpy(), w.numpy(), ctx.num_rows)
        return torch.from_numpy(out), None, None


def interpolate(features: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """Inverse-distance interpolation: features (B, M, C), idx (B, N, k) into M, w (B, N, k) → (B, N, C),
    ``Σ_j w_j features[idx_j]`` (the compiled kernel for float32 on CPU with weights that need no gradient)."""
    if (point_kernels.AVAILABLE and point_kernels.INTERPOLATE and features.device.type == "cpu" and features.dtype == torch.float32
            and w.dtype == torch.float32 and not w.requires_grad and idx.dim() == 3 and features.dim() == 3 and idx.numel() > 0):
        return _Interpolate.apply(features, idx.long(), w)
    return (group(features, idx) * w.unsqueeze(-1).to(features.dtype)).sum(2)


def neighbour_max(h: Tensor) -> Tensor:
    """Max pool over each ball's neighbours: h (B, M, k, C) → (B, M, C), as ``h.max(dim=2).values`` (the compiled
    kernel on CPU where numba is available and k ≤ 127, ``max`` elsewhere)."""
    if (point_kernels.AVAILABLE and point_kernels.MAX_POOL and h.device.type == "cpu" and h.dim() == 4 and h.shape[2] <= 127
            and h.dtype in _BITS and h.numel() > 0):
        return _NeighbourMax.apply(h)
    return h.max(dim=2).values


def mlp(dims: list[int] | tuple[int, ...], last_act: bool = True) -> nn.Sequential:
    """Linear → LayerNorm → ReLU for each consecutive pair of ``dims`` (the last without norm/act unless ``last_act``)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_act:
            layers += [nn.LayerNorm(dims[i + 1]), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class GroupedLinear(nn.Module):
    """``Linear(cat[rel_xyz, f_j])`` for every neighbour ``j``, computed without materialising the concat.

    ``W·[rel; f_j] + b = W_xyz·rel + (W_f·f + b)_j``: the feature part is applied once per
    point (N rows) and then gathered, instead of once per (centroid, neighbour) pair (M·k
    rows) — the same function and parameter count as the plain layer, several times cheaper.

    Forward: ``features (B, N, C_in), idx (B, M, k), rel (B, M, k, 3)[, constant (B, C_c)] → (B, M, k, C_out)``.
    With ``constant``, the input is ``[features, constant]`` with ``constant`` the same for every point of a sample
    (the fusion's language and proprio codes): ``features`` holds the first ``C_in − C_c`` channels and the constant
    part of the layer is applied once per sample, not once per point (the same function, without the concat).
    """

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.feature = nn.Linear(in_dim, out_dim)
        self.offset = nn.Linear(3, out_dim, bias=False)

    def forward(self, features: Tensor, idx: Tensor, rel: Tensor, constant: Tensor | None = None) -> Tensor:
        if constant is None:
            return group(self.feature(features), idx) + self._offset(rel)
        n, w = features.shape[-1], self.feature.weight
        if constant.shape != (features.shape[0], w.shape[1] - n):
            raise ValueError(f"expected a per-sample constant of shape {(features.shape[0], w.shape[1] - n)} beside "
                             f"{n} per-point channels, got {tuple(constant.shape)}")
        per_sample = nn.functional.linear(constant, w[:, n:], self.feature.bias)  # (B, C_out)
        return group(nn.functional.linear(features, w[:, :n]), idx) + (self._offset(rel) + per_sample[:, None, None, :])

    def _offset(self, rel: Tensor) -> Tensor:
        """``W_xyz·rel`` (B, M, k, 3) → (B, M, k, C_out): :func:`narrow_linear` (``self.offset``'s weight, its faster backward)."""
        return narrow_linear(rel, self.offset.weight)


def grouped_mlp(in_dim: int, out_dim: int, num_layers: int,
                pool_norm: str = "before") -> tuple[GroupedLinear, nn.Sequential, nn.Module]:
    """A shared MLP over each ball, as ``(first, grouped, pooled)``: the ball's features are
    ``grouped(first(...))`` (B, M, k, C_out), max-pooled over the k neighbours, then ``pooled`` (B, M, C_out).

    ``pool_norm="before"`` (PointNeXt's order): first layer as :class:`GroupedLinear`, then LayerNorm → ReLU
    (→ Linear → LayerNorm → ReLU)×(num_layers−1) on every neighbour, max, and ``pooled`` the identity.
    ``pool_norm="after"``: the last layer's LayerNorm → ReLU move behind the max (``pooled``), so they run on
    M rows instead of M·k (ReLU commutes with the max, LayerNorm does not: a different function, same parameters).
    """
    if pool_norm not in POOL_NORMS:
        raise ValueError(f"pool_norm must be one of {POOL_NORMS}, got {pool_norm!r}")
    rest: list[nn.Module] = []
    for _ in range(num_layers - 1):
        rest += [nn.LayerNorm(out_dim), nn.ReLU(inplace=True), nn.Linear(out_dim, out_dim)]
    last = [nn.LayerNorm(out_dim), nn.ReLU(inplace=True)]
    if pool_norm == "before":
        return GroupedLinear(in_dim, out_dim), nn.Sequential(*rest, *last), nn.Identity()
    return GroupedLinear(in_dim, out_dim), nn.Sequential(*rest), nn.Sequential(*last)


def _relative(xyz: Tensor, idx: Tensor, centres: Tensor, radius: float) -> Tensor:
    """Neighbour offsets from their centre in ball radii: xyz (B, N, 3), idx (B, M, k), centres (B, M, 3) → (B, M, k, 3)."""
    return (group(xyz, idx) - centres.unsqueeze(2)) / radius


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction: FPS centroids, ball-query grouping, shared MLP, max pool.

    Forward: ``xyz (B, N, 3), features (B, N, C_in) → (new_xyz (B, M, 3), new_features (B, M, C_out))``
    with ``M = num_centroids`` (or ``N // stride`` when ``stride`` is given instead).
    :meth:`sample` and :meth:`aggregate` are the two halves (indices, then features).
    """

    def __init__(self, in_dim: int, out_dim: int, radius: float, num_neighbors: int, *,
                 num_centroids: int | None = None, stride: int | None = None, num_layers: int = 2,
                 pool_norm: str = "before") -> None:
        super().__init__()
        if (num_centroids is None) == (stride is None):
            raise ValueError("SetAbstraction needs exactly one of num_centroids or stride")
        self.num_centroids, self.stride = num_centroids, stride
        self.radius, self.num_neighbors = float(radius), int(num_neighbors)
        self.first, self.mlp, self.pooled = grouped_mlp(in_dim, out_dim, num_layers, pool_norm)

    def sample(self, xyz: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Centroids and their balls (no autograd): xyz (B, N, 3) → ``(new_xyz (B, M, 3), idx (B, M, k) into N,
        sq_dist (B, M, N) centroid × point squared distances, or None when over the chunk budget)``."""
        centre_idx, idx, sq_dist = self.neighbourhood(xyz)
        return group(xyz, centre_idx.unsqueeze(-1)).squeeze(2), idx, sq_dist

    def aggregate(self, xyz: Tensor, features: Tensor, new_xyz: Tensor, idx: Tensor, constant: Tensor | None = None) -> Tensor:
        """Shared MLP over each ball, max-pooled: xyz (B, N, 3), features (B, N, C_in), new_xyz (B, M, 3), idx (B, M, k)
        [, constant (B, C_c): the last C_c input channels, equal at every point (:class:`GroupedLinear`)] → (B, M, C_out)."""
        rel = _relative(xyz, idx, new_xyz, self.radius)
        h = self.mlp(self.first(features, idx, rel, constant))  # (B, M, k, C_out)
        return self.pooled(neighbour_max(h))

    def neighbourhood(self, xyz: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`sample` as indices: xyz (B, N, 3) → ``(centre_idx (B, M) into N, idx (B, M, k) into N, sq_dist)``."""
        N = xyz.shape[1]
        m = self.num_centroids if self.num_centroids is not None else max(1, N // self.stride)
        centre_idx = farthest_point_sample(xyz, min(m, N))
        new_xyz = group(xyz, centre_idx.unsqueeze(-1)).squeeze(2)
        sq_dist = distance_matrix(new_xyz, xyz)
        return centre_idx, ball_query(xyz, new_xyz, self.radius, self.num_neighbors, sq_dist), sq_dist

    def forward(self, xyz: Tensor, features: Tensor, constant: Tensor | None = None,
                neighbours: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """``neighbours``: ``(centre_idx (B, M), idx (B, M, k))`` of :meth:`neighbourhood` computed beforehand
        (:meth:`PointNeXt.plan`, :meth:`~dnact_rl.modules.fusion.FusionDecoder.plan`), used instead of searching them again."""
        if neighbours is None:
            new_xyz, idx, _ = self.sample(xyz)
        else:
            centre_idx, idx = neighbours
            new_xyz = group(xyz, centre_idx.unsqueeze(-1)).squeeze(2)
        return new_xyz, self.aggregate(xyz, features, new_xyz, idx, constant)


class InvResMLP(nn.Module):
    """PointNeXt inverted-residual MLP block on a fixed point set.

    ``x + pointwise(local_aggregation(x))`` then ReLU; local aggregation is a one-layer
    shared MLP over (relative xyz / r, neighbour features) with max pooling, pointwise is
    ``C → expansion·C → C``; ``pool_norm`` as in :func:`grouped_mlp`.

    Forward: ``xyz (B, N, 3), features (B, N, C) → (B, N, C)``.
    """

    def __init__(self, dim: int, radius: float, num_neighbors: int, expansion: int = 4, pool_norm: str = "before") -> None:
        super().__init__()
        self.radius, self.num_neighbors = float(radius), int(num_neighbors)
        self.first, self.local, self.pooled = grouped_mlp(dim, dim, 1, pool_norm)
        self.pointwise = nn.Sequential(nn.Linear(dim, dim * expansion), nn.LayerNorm(dim * expansion), nn.ReLU(inplace=True),
                                       nn.Linear(dim * expansion, dim), nn.LayerNorm(dim))
        self.act = nn.ReLU(inplace=True)

    def neighbourhood(self, xyz: Tensor) -> Tensor:
        """The block's balls: xyz (B, N, 3) → idx (B, N, k) into N."""
        return ball_query(xyz, xyz, self.radius, self.num_neighbors)

    def forward(self, xyz: Tensor, features: Tensor, idx: Tensor | None = None) -> Tensor:
        """``idx``: (B, N, k) balls of :meth:`neighbourhood` computed beforehand, used instead of searching them."""
        if idx is None:
            idx = self.neighbourhood(xyz)
        rel = _relative(xyz, idx, xyz, self.radius)
        h = self.pooled(neighbour_max(self.local(self.first(features, idx, rel))))
        return self.act(features + self.pointwise(h))


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto fine points (inverse-distance 3-NN), concat skip, MLP.

    Forward: ``fine_xyz (B, N, 3), fine_features (B, N, C_skip), coarse_xyz (B, M, 3),
    coarse_features (B, M, C_coarse)[, sq_dist (B, N, M) fine × coarse squared distances to
    reuse] → (B, N, C_out)``.
    """

    def __init__(self, coarse_dim: int, skip_dim: int, out_dim: int, k: int = 3) -> None:
        super().__init__()
        self.k = k
        self.mlp = mlp([coarse_dim + skip_dim, out_dim, out_dim])

    def neighbourhood(self, fine_xyz: Tensor, coarse_xyz: Tensor, sq_dist: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The interpolation's neighbours: ``(sq_dist (B, N, k), idx (B, N, k) into M)``, nearest first."""
        return knn(coarse_xyz, fine_xyz, self.k, sq_dist)

    def forward(self, fine_xyz: Tensor, fine_features: Tensor, coarse_xyz: Tensor, coarse_features: Tensor,
                sq_dist: Tensor | None = None, neighbours: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """``neighbours``: :meth:`neighbourhood` computed beforehand, used instead of searching them."""
        d, idx = self.neighbourhood(fine_xyz, coarse_xyz, sq_dist) if neighbours is None else neighbours
        w = 1.0 / (d.sqrt() + 1e-8)
        w = w / w.sum(-1, keepdim=True)
        interp = interpolate(coarse_features, idx, w)
        return self.mlp(torch.cat([interp, fine_features], dim=-1))


class PointNeXt(nn.Module):
    """PointNeXt encoder-decoder producing per-point features v_p.

    Stem MLP → ``num_stages`` × (SetAbstraction with ``stride``, width doubling, radius
    doubling; ``blocks_per_stage`` InvResMLP blocks) → FeaturePropagation back up to all
    ``N`` input points → ``width`` channels per point. Each stage's centroid × point distances
    serve both its set abstraction and, transposed, the propagation back onto its input points.

    Args:
        cfg: :class:`~dnact_rl.config.PointNeXtConfig` (width = D_p, radius in metres).
        in_dim: per-point input features (default 6: RGB in [0, 1] and xyz).

    Forward: ``xyz (..., N, 3), features (..., N, in_dim) → v_p (..., N, width)``.
    """

    def __init__(self, cfg: PointNeXtConfig, in_dim: int = 6) -> None:
        super().__init__()
        self.cfg, self.in_dim = cfg, in_dim
        w = cfg.width
        widths = [w * 2 ** s for s in range(cfg.num_stages + 1)]
        self.stem = mlp([in_dim, w])
        self.down = nn.ModuleList()
        self.blocks = nn.ModuleList()
        for s in range(cfg.num_stages):
            r = cfg.radius * 2 ** s
            self.down.append(SetAbstraction(widths[s], widths[s + 1], r, cfg.num_neighbors, stride=cfg.stride, num_layers=1,
                                            pool_norm=cfg.pool_norm))
            self.blocks.append(nn.ModuleList(InvResMLP(widths[s + 1], r * 2, cfg.num_neighbors, pool_norm=cfg.pool_norm)
                                             for _ in range(cfg.blocks_per_stage)))
        self.up = nn.ModuleList(FeaturePropagation(widths[s + 1], widths[s], widths[s]) for s in reversed(range(cfg.num_stages)))
        self.head = nn.Linear(w, w)

    @torch.no_grad()
    def plan(self, xyz: Tensor) -> dict[str, Tensor]:
        """Every neighbour index the forward uses, from the points alone (no autograd).

        ``xyz (B, N, 3) →`` per stage ``s``: ``pn{s}_centres`` (B, M_s) and ``pn{s}_ball`` (B, M_s, k) (the set
        abstraction, indices into the stage's input points), ``pn{s}_block{b}`` (B, M_s, k) (each InvResMLP block),
        ``pn{s}_up_idx`` / ``pn{s}_up_d`` (B, N_s, 3) (the propagation back onto the stage's input points: indices
        into its centroids and squared distances). The forward computes exactly this when it is not given a plan.
        """
        _check_xyz("xyz", xyz)
        out: dict[str, Tensor] = {}
        p = xyz
        for s, (sa, blocks, fp) in enumerate(zip(self.down, self.blocks, reversed(self.up))):
            centres, ball, sq_dist = sa.neighbourhood(p)
            new_p = group(p, centres.unsqueeze(-1)).squeeze(2)
            out[f"pn{s}_centres"], out[f"pn{s}_ball"] = centres, ball
            for b, block in enumerate(blocks):
                out[f"pn{s}_block{b}"] = block.neighbourhood(new_p)
            out[f"pn{s}_up_d"], out[f"pn{s}_up_idx"] = fp.neighbourhood(p, new_p, sq_dist.transpose(1, 2) if sq_dist is not None else None)
            p = new_p
        return out

    def forward(self, xyz: Tensor, features: Tensor, plan: Mapping[str, Tensor] | None = None) -> Tensor:
        """``plan``: :meth:`plan` of these points computed beforehand (any leading shape, as xyz's), used instead
        of searching the neighbours again — the same output."""
        if xyz.shape[-1] != 3 or xyz.dim() < 2:
            raise ValueError(f"expected xyz of shape (..., N, 3), got {tuple(xyz.shape)}")
        if features.shape[:-1] != xyz.shape[:-1] or features.shape[-1] != self.in_dim:
            raise ValueError(f"expected features of shape {(*xyz.shape[:-1], self.in_dim)}, got {tuple(features.shape)}")
        lead = xyz.shape[:-2]
        N = xyz.shape[-2]
        xyz = xyz.reshape(-1, N, 3)
        plan = self.plan(xyz) if plan is None else flatten_plan(plan, lead, "pn")
        h = self.stem(features.reshape(-1, N, self.in_dim))
        levels = [(xyz, h)]
        for s, (sa, blocks) in enumerate(zip(self.down, self.blocks)):
            p, f = levels[-1]
            new_p, f = sa(p, f, neighbours=(plan[f"pn{s}_centres"], plan[f"pn{s}_ball"]))
            for b, block in enumerate(blocks):
                f = block(new_p, f, plan[f"pn{s}_block{b}"])
            levels.append((new_p, f))
        p, f = levels[-1]
        for s, fp, (fine_p, fine_f) in zip(reversed(range(len(self.up))), self.up, reversed(levels[:-1])):
            f = fp(fine_p, fine_f, p, f, neighbours=(plan[f"pn{s}_up_d"], plan[f"pn{s}_up_idx"]))
            p = fine_p
        return self.head(f).reshape(*lead, N, -1)


def flatten_plan(plan: Mapping[str, Tensor], lead: tuple[int, ...] | torch.Size, prefix: str = "") -> dict[str, Tensor]:
    """The plan's tensors whose names start with ``prefix`` (one module's), their ``lead`` leading dimensions
    flattened into one (indices as int64)."""
    out = {}
    for name in plan.keys():
        if not name.startswith(prefix):
            continue
        t = plan[name]
        if tuple(t.shape[:len(lead)]) != tuple(lead):
            raise ValueError(f"plan tensor {name!r} has shape {tuple(t.shape)}, expected the leading shape {tuple(lead)}")
        t = t.reshape(-1, *t.shape[len(lead):])
        out[name] = t if t.is_floating_point() else t.long()
    return out


def num_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (optionally only those with ``requires_grad``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = ["PointNeXt", "SetAbstraction", "GroupedLinear", "grouped_mlp", "neighbour_max", "interpolate", "InvResMLP", "FeaturePropagation", "farthest_point_sample", "knn",
           "smallest_k", "ball_query", "distance_matrix", "group", "mlp", "num_parameters"]
