"""Coefficient synthesis (``--blend K``): combine the K nearest sample texels instead of copying one.

For a target texel whose constraint vector has the K nearest sample vectors at squared distances
``d_1 <= ... <= d_K``, the output's eigentexture row is

    SxV~[t] = sum_j w_j SxV[i_j] / sum_j w_j,      w_j = exp(-(d_j / d_1 - 1) / beta)

in the file's own coefficient space, for every factor (all three channels of a DFMF file with the
same weights). ``beta`` (``bandwidth``) is relative: a neighbour whose squared distance is (1 + beta)
times the best one's weighs 1/e of it, so the weights mean the same whatever w_s, w_c and R
scale the distances to; a large beta averages the K uniformly. ``w_1 = 1`` exactly, so K = 1 gives
the nearest texel's row bit for bit (the row is multiplied by 1.0 and divided by 1.0 in float32,
which the stored float16 or float32 survives unchanged); when ``d_1 = 0`` only exact matches count.

What the combination means depends on the colour model, because decoding is linear in the
coefficients only up to the colour model and the dynamic-range reduction:

* RGB, YUV, PCA, YCoCg without the FMF dynamic-range reduction (the synthetic data's YUV): the
  decoded ABRDF is the **weighted arithmetic mean** of the K ABRDFs, for every light and view.
* log models (9: log Y, 11: log Y with U/Y, V/Y, 12: log RGB) and the FMF ``log(x + 1e-5)``
  reduction: the log-space channels combine arithmetically in log space, so the decoded values
  are a **weighted geometric mean** ``prod_j (x_j + 1e-5)^(w_j)`` (minus 1e-5) of those channels;
  in model 11 the chroma ratios U/Y, V/Y are averaged arithmetically and multiplied by the
  geometric-mean luminance. A geometric mean is never larger than the arithmetic one: highlights
  present in only some of the K are damped more, and a black (shadowed) neighbour pulls the
  result strongly towards black.

Either way the output no longer points at sample texels: it stores **materialised eigentextures**
(target texels x k per factor) instead of the sample plus an index map, and takes as much space as
a plain extrapolation written to a Bonn file; the native format then holds no ``index_map``.

K-nearest search: :func:`knn_query` over an engine :class:`~.search.NearestSearch` (kd-tree: scipy's
k-query; exact: BLAS brute force; ivf: every probed list's K best in the projected space, merged and
re-ranked by the full distance).
"""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError

DEFAULT_BANDWIDTH = 1.0


def blend_weights(d2, bandwidth: float = DEFAULT_BANDWIDTH) -> np.ndarray:
    """Normalised weights (m, K) float32 from squared distances (m, K), sorted ascending per row.

    >>> np.round(blend_weights(np.array([[1.0, 2.0, 5.0]]), 1.0).astype(float), 3).tolist()
    [[0.721, 0.265, 0.013]]
    >>> blend_weights(np.array([[0.3]])).tolist()
    [[1.0]]
    """
    d2 = np.asarray(d2, np.float64)
    if d2.ndim != 2:
        raise BTFValueError(f"distances of shape {d2.shape}; expected (m, K)")
    if not (bandwidth > 0):
        raise BTFValueError(f"blend bandwidth {bandwidth}; expected > 0")
    best = d2[:, :1]
    tiny = 1e-20
    rel = np.where(best > tiny, (d2 - best) / np.maximum(best, tiny), np.where(d2 <= tiny, 0.0, np.inf))
    w = np.exp(-rel / bandwidth)
    w[:, 0] = 1.0  # exactly, so that K = 1 is a plain copy
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def blend_rows(sxv, idx, weights, out_dtype=None) -> np.ndarray:
    """``sum_j weights[:, j] SxV[idx[:, j]]``: (m, k) rows of one factor, in ``out_dtype`` (default
    SxV's). Accumulates in float32."""
    idx = np.asarray(idx, np.int64)
    w = np.asarray(weights, np.float32)
    acc = np.asarray(sxv[idx[:, 0]], np.float32) * w[:, :1]
    for j in range(1, idx.shape[1]):
        acc += np.asarray(sxv[idx[:, j]], np.float32) * w[:, j:j + 1]
    return acc.astype(out_dtype or np.asarray(sxv[:1]).dtype, copy=False)


def knn_query(index, queries, K: int) -> tuple[np.ndarray, np.ndarray]:
    """The K nearest of ``index``'s vectors (a :class:`~.search.NearestSearch`) for each query (m, d):
    indices (m, K) int64 and squared full-space distances (m, K) float32, nearest first."""
    K = int(K)
    if K < 1:
        raise BTFValueError(f"K = {K}; expected >= 1")
    q = np.ascontiguousarray(queries, dtype=np.float32)
    n = index.data.shape[0]
    if K > n:
        raise BTFValueError(f"K = {K} nearest of {n} sample vectors; expected K <= {n}")
    if q.shape[0] == 0:
        return np.zeros((0, K), np.int64), np.zeros((0, K), np.float32)
    if index.method == "kdtree":
        d, i = index._tree.query(q, k=K, workers=-1)
        d, i = d.reshape(-1, K), i.reshape(-1, K)
        return i.astype(np.int64), (d * d).astype(np.float32)
    if index.method == "exact":
        return _brute_k(index.data, q, K)
    return _ivf_k(index, q, K)


def _rerank(data, q, cand, K):
    """Sort candidate sets (m, C) by float64 full distance; the K best (duplicates and -1 ignored)."""
    m, C = cand.shape
    out_i = np.empty((m, K), np.int64)
    out_d = np.empty((m, K), np.float32)
    step = max(1, (1 << 22) // max(1, C * data.shape[1]))
    for s in range(0, m, step):
        c = cand[s:s + step]
        valid = c >= 0
        diff = data[np.where(valid, c, 0)].astype(np.float64) - q[s:s + step, None, :].astype(np.float64)
        d2 = np.einsum("mkd,mkd->mk", diff, diff)
        d2[~valid] = np.inf
        # the same texel can come from two lists only in ivf (it cannot); still, drop repeats
        order = np.argsort(d2, axis=1, kind="stable")
        cs = np.take_along_axis(c, order, axis=1)
        ds = np.take_along_axis(d2, order, axis=1)
        out_i[s:s + step] = cs[:, :K]
        out_d[s:s + step] = ds[:, :K]
    return out_i, out_d


def _brute_k(data, q, K):
    norms = np.einsum("ij,ij->i", data, data)
    n = data.shape[0]
    C = min(n, K + 4)  # a few spare candidates absorb float32 rounding before the exact re-rank
    step = max(1, (1 << 24) // n)
    out_i = np.empty((q.shape[0], K), np.int64)
    out_d = np.empty((q.shape[0], K), np.float32)
    for s in range(0, q.shape[0], step):
        block = q[s:s + step]
        d = block @ data.T
        d *= -2.0
        d += norms[None, :]
        cand = np.argpartition(d, C - 1, axis=1)[:, :C] if C < n else np.broadcast_to(np.arange(n), d.shape).copy()
        out_i[s:s + step], out_d[s:s + step] = _rerank(data, block, cand, K)
    return out_i, out_d


def _ivf_k(index, q, K):
    """The ivf search of :class:`~.search.NearestSearch` keeping each probed list's K best (by the
    projected distance, as the 1-nearest search ranks them), merged per query; the final K get
    their full-space distances (the projection keeps all but 1e-4 of the variance)."""
    from threadpoolctl import threadpool_limits
    from .search import _nearest_centroid
    y = index._project(q)
    m = y.shape[0]
    nprobe = index._nprobe
    probe = _nearest_centroid(y, index._centroids, nprobe) if nprobe > 1 else \
        _nearest_centroid(y, index._centroids)[:, None]
    y1 = np.concatenate([y, np.ones((m, 1), np.float32)], axis=1)
    flat = probe.reshape(-1)
    order = np.argsort(flat, kind="stable")
    starts = np.searchsorted(flat[order], np.arange(len(index._lists) + 1))
    pair_i = np.zeros((flat.size, K), np.int64)
    pair_d = np.full((flat.size, K), np.inf, np.float32)

    def scan(lst):
        pos = order[starts[lst]:starts[lst + 1]]
        table = index._lists[lst]
        nl = table.shape[1]
        if pos.size == 0 or nl == 0:
            return
        kk = min(K, nl)
        for s in range(0, pos.size, 4096):
            p = pos[s:s + 4096]
            dist = y1[p // nprobe] @ table
            j = np.argpartition(dist, kk - 1, axis=1)[:, :kk] if kk < nl else np.broadcast_to(np.arange(nl), dist.shape)
            pair_i[p, :kk] = index._ids[lst][j]
            pair_d[p, :kk] = np.take_along_axis(dist, j, axis=1)

    with threadpool_limits(limits=1, user_api="blas"):
        list(index._workers().map(scan, range(len(index._lists))))
    cand_i = pair_i.reshape(m, nprobe * K)
    cand_d = pair_d.reshape(m, nprobe * K)
    top = np.argsort(cand_d, axis=1, kind="stable")[:, :K]
    idx = np.take_along_axis(cand_i, top, axis=1)
    d2 = np.empty((m, K), np.float32)
    for j in range(K):
        d2[:, j] = _sq_dist(index.data, q, idx[:, j])
    order = np.argsort(d2, axis=1, kind="stable")  # the full distance has the last word on the order
    return np.take_along_axis(idx, order, axis=1), np.take_along_axis(d2, order, axis=1)


def _sq_dist(data, q, idx):
    from .search import squared_distances
    return squared_distances(data, q, idx)
