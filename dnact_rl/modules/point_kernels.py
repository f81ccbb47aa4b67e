"""Compiled CPU kernels for the point encoder's index work: farthest point sampling, the ``k`` smallest
entries of every row (kNN) and ball queries, with numba.

All are loops that torch runs as many small ops (FPS: ~10 per centroid) or as a general
``topk`` (a partial sort per row): profiled at the tiny preset on a 2-core CPU, the neighbour
searches were ~70 % of the PointNeXt forward pass. Here each is one compiled, serial pass:

* :func:`fps` — the float32 arithmetic of :func:`dnact_rl.modules.pointnext._fps_numpy`
  (``(dx² + dy²) + dz²``, running minimum, first maximum; no fused multiply-add, numba's
  default), so the same indices.
* :func:`smallest_k_rows` / :func:`smallest_k_columns` — the ``k + 1`` smallest values of every
  row (or column) by insertion into a sorted buffer, ascending, first occurrence first (NaN never
  enters). Where two of the ``k + 1`` are equal, or a row has fewer than ``k + 1`` non-NaN values, the
  row is flagged, and the caller redoes it with ``topk``, whose order among equal values is its
  sort's: the result is then exactly ``topk(k, largest=False, sorted=True)``.
* :func:`ball_rows` — the ball query's result (``topk``, then the points outside the radius replaced
  by the nearest) from one pass that keeps only the points inside the ball; ties flagged likewise.
* :func:`max_middle` / :func:`max_middle_backward` — the neighbour max pool and its gradient: ``torch.max(dim=1)``'s
  values and first indices in one pass (torch's CPU kernel for a max with indices over a middle axis runs ~20× slower
  than ``amax``), and the gradient scattered back as bits (no arithmetic, so any float dtype).
* :func:`interpolate` / :func:`interpolate_backward` — the feature propagation's inverse-distance 3-NN
  interpolation (gather, weight, sum) and its gradient in one pass each, the same float32 products and order.

``tests/modules/test_point_kernels.py`` checks each against the ops it replaces. Compiled on first
use and cached on disk next to this file (``cache=True``; a read-only install compiles once per
process). :data:`AVAILABLE` is False where numba cannot be imported; callers then use the torch ops.
"""
from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a declared dependency; the torch ops are the fallback
    numba = None

AVAILABLE = numba is not None
#: the neighbour max pool through :func:`max_middle` (where :data:`AVAILABLE`); False: ``torch.max`` (the benchmark's
#: "before" build)
MAX_POOL = True
#: the feature propagation's interpolation through :func:`interpolate` (where :data:`AVAILABLE`); False: torch's ops
INTERPOLATE = True


def _njit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if AVAILABLE else fn


@_njit
def _fps_kernel(coords, num_samples, out):  # pragma: no cover - compiled
    _, B, N = coords.shape
    dist = np.empty(N, dtype=np.float32)
    for b in range(B):
        x, y, z = coords[0, b], coords[1, b], coords[2, b]
        dist[:] = np.inf
        far = 0
        for i in range(num_samples):
            out[b, i] = far
            cx, cy, cz = x[far], y[far], z[far]
            for j in range(N):  # running minimum (a select, so the loop vectorises)
                dx = x[j] - cx
                dy = y[j] - cy
                dz = z[j] - cz
                d = (dx * dx + dy * dy) + dz * dz
                dj = dist[j]
                dist[j] = d if d < dj else dj
            best = dist[0]
            best_j = 0
            for j in range(1, N):  # first maximum, as argmax
                if dist[j] > best:
                    best = dist[j]
                    best_j = j
            far = best_j


def fps(coords: np.ndarray, num_samples: int) -> np.ndarray:
    """Farthest point sampling from point 0: coords (3, B, N) float32 C-contiguous → (B, M) int64."""
    out = np.zeros((coords.shape[1], num_samples), dtype=np.int64)
    _fps_kernel(coords, num_samples, out)
    return out


@_njit
def _place(buf_v, buf_i, pos, v, j):  # pragma: no cover - compiled
    """Put (v, j) at ``pos`` of the ascending buffer or before it, shifting larger entries up (equal values keep their
    arrival order); the entry at ``pos`` is overwritten."""
    while pos > 0 and v < buf_v[pos - 1]:
        buf_v[pos] = buf_v[pos - 1]
        buf_i[pos] = buf_i[pos - 1]
        pos -= 1
    buf_v[pos] = v
    buf_i[pos] = j


@_njit
def _buffer(values, k):  # pragma: no cover - compiled
    """The ascending buffer of the ``k + 1`` smallest: ``(capacity, values (k + 1,), indices (k + 1,) int64)``."""
    return k + 1, np.empty(k + 1, dtype=values.dtype), np.empty(k + 1, dtype=np.int64)


@_njit
def _has_tie(buf_v, count):  # pragma: no cover - compiled
    """Whether two of the first ``count`` (ascending) buffer values are equal."""
    for t in range(count - 1):
        if buf_v[t] == buf_v[t + 1]:
            return True
    return False


@_njit
def _rows_kernel(values, k, out_v, out_i, flagged):  # pragma: no cover - compiled
    R, n = values.shape
    cap, buf_v, buf_i = _buffer(values, k)
    for r in range(R):
        row = values[r]
        count = 0
        j = 0
        while count < cap and j < n:  # fill: the first cap non-NaN values, sorted (NaN: never among the smallest)
            v = row[j]
            if v == v:
                _place(buf_v, buf_i, count, v, j)
                count += 1
            j += 1
        if count == cap:
            thr = buf_v[cap - 1]
            for jj in range(j, n):  # the hot loop: one compare per value, an insertion only below the threshold
                v = row[jj]
                if v < thr:
                    _place(buf_v, buf_i, cap - 1, v, jj)
                    thr = buf_v[cap - 1]
        flagged[r] = count < cap or _has_tie(buf_v, count)
        for t in range(min(k, count)):
            out_v[r, t] = buf_v[t]
            out_i[r, t] = buf_i[t]


@_njit
def _ball_rows_kernel(values, r2, k, out_i, flagged):  # pragma: no cover - compiled
    cap, buf_v, buf_i = _buffer(values, k)
    n = values.shape[1]
    for r in range(values.shape[0]):
        count = 0  # kept values: those inside the ball, at most cap
        row = values[r]
        for j in range(n):
            v = row[j]
            if count < cap:  # room: any value inside the ball (d <= r2; d > r2 is padded in the reference)
                if not v <= r2:
                    continue
                pos = count
                count += 1
            elif v < buf_v[cap - 1]:  # full: only a value below the largest kept one
                pos = cap - 1
            else:
                continue
            _place(buf_v, buf_i, pos, v, j)
        bad = _has_tie(buf_v, count)
        if count > 0:
            pad = buf_i[0]
        else:  # an empty ball (rare: centres are usually points of the cloud) is padded with the nearest point
            near_v = row[0]
            pad = 0
            tied = False
            for j in range(1, n):
                v = row[j]
                if v < near_v:
                    near_v, pad, tied = v, j, False
                elif v == near_v:
                    tied = True  # which of equal nearest points topk returns first is its sort's
            bad = bad or tied
        flagged[r] = bad
        for t in range(k):
            out_i[r, t] = buf_i[t] if t < count else pad


def ball_rows(values: np.ndarray, r2: np.float32, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Ball query on distances: values (R, n) C-contiguous squared distances, r2 the squared radius (float32),
    k (< n) → (indices (R, k) int64, flagged (R,) bool). A row's indices are its ``k`` nearest within ``r2``
    ascending, the rest the nearest point — ``topk`` then ``where(d > r2, nearest, idx)`` where no row is flagged
    (flagged: a tie among the kept values or for the nearest of an empty ball — redo those rows). ``values`` must
    hold no NaN (the caller checks: ``topk`` would keep a NaN where a row has fewer than k other values)."""
    R = values.shape[0]
    out_i = np.empty((R, k), dtype=np.int64)
    flagged = np.empty(R, dtype=np.bool_)
    _ball_rows_kernel(values, np.float32(r2), k, out_i, flagged)
    return out_i, flagged


def smallest_k_rows(values: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` (< n) smallest of every row: values (R, n) C-contiguous → (values (R, k), indices (R, k) int64,
    flagged (R,) bool: a tie among the ``k + 1`` smallest, or fewer than ``k + 1`` non-NaN values — redo those rows)."""
    R = values.shape[0]
    out_v = np.empty((R, k), dtype=values.dtype)
    out_i = np.empty((R, k), dtype=np.int64)
    flagged = np.empty(R, dtype=np.bool_)
    _rows_kernel(values, k, out_v, out_i, flagged)
    return out_v, out_i, flagged


@_njit
def _columns_kernel(values, k, out_v, out_i, flagged):  # pragma: no cover - compiled
    """:func:`_rows_kernel` of every column of ``values (B, m, n)``, reading the rows in memory order: each column keeps
    its own ascending buffer, filled by the first ``k + 1`` non-NaN values down the column, then an insertion only
    below its threshold — the same buffers, so the same values, indices and flags, without a transposed copy."""
    B, m, n = values.shape
    cap = k + 1
    buf_v = np.empty((n, cap), dtype=values.dtype)
    buf_i = np.empty((n, cap), dtype=np.int64)
    count = np.empty(n, dtype=np.int64)
    thr = np.empty(n, dtype=values.dtype)  # per column: +inf while filling, then its buffer's largest value
    for b in range(B):
        count[:] = 0
        thr[:] = np.inf
        for r in range(m):
            row = values[b, r]
            for j in range(n):
                v = row[j]
                # the hot test, one contiguous compare; NaN fails both; +inf enters only while filling
                if v < thr[j] or (count[j] < cap and v == v):
                    c = count[j]
                    if c < cap:
                        _place(buf_v[j], buf_i[j], c, v, r)
                        count[j] = c + 1
                        if c + 1 == cap:
                            thr[j] = buf_v[j, cap - 1]
                    else:
                        _place(buf_v[j], buf_i[j], cap - 1, v, r)
                        thr[j] = buf_v[j, cap - 1]
        for j in range(n):
            c = count[j]
            flagged[b, j] = c < cap or _has_tie(buf_v[j], c)
            for t in range(min(k, c)):
                out_v[b, j, t] = buf_v[j, t]
                out_i[b, j, t] = buf_i[j, t]


def smallest_k_columns(values: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` (< m) smallest of every column: values (B, m, n) C-contiguous → (values (B, n, k), indices (B, n, k)
    int64 into m, flagged (B, n) bool) — :func:`smallest_k_rows` of the transpose, computed down the columns in place."""
    B, m, n = values.shape
    values = np.ascontiguousarray(values)
    out_v = np.zeros((B, n, k), dtype=values.dtype)
    out_i = np.zeros((B, n, k), dtype=np.int64)
    flagged = np.empty((B, n), dtype=np.bool_)
    _columns_kernel(values, k, out_v, out_i, flagged)
    return out_v, out_i, flagged


@_njit
def _max_middle_kernel(x, out, idx):  # pragma: no cover - compiled
    """Max over the middle axis of ``x (R, k, C)`` with its first index, as ``torch.max(dim=1)``: a NaN wins (the first)."""
    R, k, C = x.shape
    for r in range(R):
        o = out[r]
        ix = idx[r]
        row = x[r, 0]
        for c in range(C):
            o[c] = row[c]
            ix[c] = 0
        for j in range(1, k):
            row = x[r, j]
            for c in range(C):
                v = row[c]
                b = o[c]
                if v > b or (v != v and b == b):
                    o[c] = v
                    ix[c] = j


@_njit
def _bf16_key(b):  # pragma: no cover - compiled
    """An int32 whose order is that of the bfloat16 value with bits ``b`` (int16), −0 equal to +0 (NaN: not ordered)."""
    b = np.int32(b)
    return -(b & 0x7FFF) if b < 0 else b


@_njit
def _max_middle_bf16_kernel(x, out, idx):  # pragma: no cover - compiled
    """:func:`_max_middle_kernel` of bfloat16 values given as their int16 bits, compared through :func:`_bf16_key`."""
    R, k, C = x.shape
    key = np.empty(C, dtype=np.int32)
    nan = np.empty(C, dtype=np.bool_)
    for r in range(R):
        o = out[r]
        ix = idx[r]
        row = x[r, 0]
        for c in range(C):
            v = row[c]
            o[c] = v
            ix[c] = 0
            key[c] = _bf16_key(v)
            nan[c] = (np.int32(v) & 0x7FFF) > 0x7F80
        for j in range(1, k):
            row = x[r, j]
            for c in range(C):
                if nan[c]:
                    continue
                v = row[c]
                kv = _bf16_key(v)
                if (np.int32(v) & 0x7FFF) > 0x7F80:
                    nan[c] = True
                    o[c] = v
                    ix[c] = j
                elif kv > key[c]:
                    key[c] = kv
                    o[c] = v
                    ix[c] = j


@_njit
def _max_middle_backward_kernel(grad, idx, k, out):  # pragma: no cover - compiled
    """``out (R, k, C)``: ``grad (R, C)`` at each column's winning row ``idx (R, C)``, zero elsewhere (copied as bits)."""
    R, C = grad.shape
    for r in range(R):
        g = grad[r]
        ix = idx[r]
        for j in range(k):
            o = out[r, j]
            for c in range(C):
                o[c] = g[c] if ix[c] == j else 0


@_njit
def _interpolate_kernel(features, idx, w, out):  # pragma: no cover - compiled
    """``out[b, n] = Σ_j w[b, n, j] · features[b, idx[b, n, j]]``, summed in j's order (as ``(gather · w).sum(2)``)."""
    B, N, K = idx.shape
    C = features.shape[2]
    for b in range(B):
        for n in range(N):
            o = out[b, n]
            w0 = w[b, n, 0]
            f = features[b, idx[b, n, 0]]
            for c in range(C):
                o[c] = w0 * f[c]
            for j in range(1, K):
                wj = w[b, n, j]
                f = features[b, idx[b, n, j]]
                for c in range(C):
                    o[c] = o[c] + wj * f[c]


@_njit
def _interpolate_backward_kernel(grad, idx, w, out):  # pragma: no cover - compiled
    """``out[b, idx[b, n, j]] += w[b, n, j] · grad[b, n]`` in (b, n, j) order (as the gather's ``index_add_``)."""
    B, N, K = idx.shape
    C = grad.shape[2]
    for b in range(B):
        for n in range(N):
            g = grad[b, n]
            for j in range(K):
                wj = w[b, n, j]
                o = out[b, idx[b, n, j]]
                for c in range(C):
                    o[c] = o[c] + wj * g[c]


def interpolate(features: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted sum of gathered rows: features (B, M, C), idx (B, N, K) int64 into M, w (B, N, K), all float32 and
    C-contiguous → (B, N, C) float32, ``(features[idx] · w).sum(K)`` with the same products and summation order."""
    out = np.empty((idx.shape[0], idx.shape[1], features.shape[2]), dtype=np.float32)
    _interpolate_kernel(features, idx, w, out)
    return out


def interpolate_backward(grad: np.ndarray, idx: np.ndarray, w: np.ndarray, num_rows: int) -> np.ndarray:
    """The gradient of :func:`interpolate` with respect to its features: grad (B, N, C) → (B, num_rows, C), the
    products ``w · grad`` added into the gathered rows in the order the gather's ``index_add_`` adds them."""
    out = np.zeros((idx.shape[0], num_rows, grad.shape[2]), dtype=np.float32)
    _interpolate_backward_kernel(grad, idx, w, out)
    return out


def max_middle(x: np.ndarray, bf16_bits: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Max over the middle axis: x (R, k, C) C-contiguous, float32 — or with ``bf16_bits`` the int16 bits of bfloat16
    values —, k ≤ 127 → (values (R, C) of x's dtype, indices (R, C) int8): ``torch.max(x, dim=1)`` — the same values,
    the first index of equal maxima (−0 equal to +0), NaN propagated — in one pass."""
    R, k, C = x.shape
    out = np.empty((R, C), dtype=x.dtype)
    idx = np.empty((R, C), dtype=np.int8)
    (_max_middle_bf16_kernel if bf16_bits else _max_middle_kernel)(x, out, idx)
    return out, idx


def max_middle_backward(grad_bits: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """The gradient of :func:`max_middle`: grad_bits (R, C) — the output gradient's bits, int16 for bfloat16, int32 for
    float32 — and its indices (R, C) → (R, k, C) of the same dtype, the gradient at the winning row, zero elsewhere."""
    R, C = grad_bits.shape
    out = np.empty((R, k, C), dtype=grad_bits.dtype)
    _max_middle_backward_kernel(grad_bits, idx, k, out)
    return out


__all__ = ["AVAILABLE", "fps", "smallest_k_rows", "smallest_k_columns", "ball_rows", "max_middle", "max_middle_backward",
           "interpolate", "interpolate_backward"]
