"""Nearest-neighbour search of target constraint vectors among the sample's (eq. 16).

The structure follows the dimension (docs/sources.md, synthesis anchors 2, and measured on
``btf synth`` data in ``bench/bench_search.py``):

* ``"kdtree"``: scipy's cKDTree, exact. The default up to 32 dimensions (R = 0 has 14).
* ``"ivf"``: an inverted file over a PCA projection, searched with BLAS, approximate. The default
  above 32 dimensions (R = 1 has 126), where kd-trees degrade to brute force. The sample's
  vectors are projected onto the principal axes that keep all but 1e-4 of their variance (about
  64 of 126 for R = 1); k-means splits them into lists of about 512; each query scans the
  ``nprobe`` lists nearest to it (10, or 1/12 of the lists if more) with one matrix product per
  list and batch of queries, and keeps the nearest in the projected space. Lists are scanned by
  a small thread pool. Measured recall of the exact nearest neighbour on ``btf synth`` leather,
  256^2 sample, 126 dimensions: 0.994 (``bench/bench_search.py``).
* ``"exact"``: brute force with BLAS (``|q|^2 - 2 q.s + |s|^2`` in float32 blocks, the best few
  candidates re-ranked in float64). Exact up to float rounding; the reference for recall tests.

All methods return the index of the nearest sample vector and the squared Euclidean distance in
the full space.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..errors import BTFValueError
from ..params import SEARCHES

METHODS = tuple(v for v, _, _ in SEARCHES)
KDTREE_MAX_DIM = 32
IVF_LIST_SIZE = 512
IVF_MIN_PROBE = 10
IVF_PROBE_FRACTION = 12  # scan at least 1/12 of the lists
IVF_VARIANCE_LEFT = 1e-4


def choose_method(method: str, dim: int) -> str:
    """Resolve ``"auto"``: kd-tree up to 32 dimensions, the inverted file above."""
    if method not in METHODS:
        raise BTFValueError(f"search method {method!r}; expected one of {', '.join(METHODS)}")
    if method != "auto":
        return method
    return "kdtree" if dim <= KDTREE_MAX_DIM else "ivf"


def exact_rerank(data: np.ndarray, queries: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best of ``cand`` (m, k) sample indices per query by float64 distance: (index, squared distance).
    Negative candidates are ignored."""
    cand = np.asarray(cand, np.int64)
    m, k = cand.shape
    best = np.empty(m, np.int64)
    bestd = np.empty(m, np.float64)
    step = max(1, (1 << 22) // max(1, k * data.shape[1]))
    for s in range(0, m, step):
        c = cand[s:s + step]
        valid = c >= 0
        diff = data[np.where(valid, c, 0)].astype(np.float64) - queries[s:s + step, None, :].astype(np.float64)
        d2 = np.einsum("mkd,mkd->mk", diff, diff)
        d2[~valid] = np.inf
        j = np.argmin(d2, axis=1)
        best[s:s + step] = c[np.arange(c.shape[0]), j]
        bestd[s:s + step] = d2[np.arange(c.shape[0]), j]
    return best, bestd


def squared_distances(data: np.ndarray, queries: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``|queries[i] - data[idx[i]]|^2`` (m,) float32, computed from differences (no cancellation)."""
    out = np.empty(queries.shape[0], np.float32)
    step = 1 << 16
    for s in range(0, queries.shape[0], step):
        diff = data[idx[s:s + step]] - queries[s:s + step]
        out[s:s + step] = np.einsum("ij,ij->i", diff, diff)
    return out


def kmeans(x: np.ndarray, k: int, *, iters: int = 10, seed: int = 0, max_points: int = 64) -> np.ndarray:
    """(k, d) centroids of ``x`` (n, d) by Lloyd's algorithm on a seeded subsample of at most
    ``max_points * k`` points (as faiss does), started from distinct random points."""
    rng = np.random.default_rng(seed)
    n = x.shape[0]
    sub = x[np.sort(rng.choice(n, min(n, max_points * k), replace=False))].astype(np.float32)
    c = sub[rng.choice(sub.shape[0], k, replace=False)].copy()
    for _ in range(iters):
        a = _nearest_centroid(sub, c)
        counts = np.bincount(a, minlength=k)
        order = np.argsort(a, kind="stable")
        full = counts > 0
        sums = np.zeros_like(c, dtype=np.float64)
        sums[full] = np.add.reduceat(sub[order].astype(np.float64), np.cumsum(counts)[full] - counts[full], axis=0)
        c[full] = (sums[full] / counts[full, None]).astype(np.float32)
        if not full.all():  # restart empty clusters at points far from their centroid
            far = np.argsort(-np.einsum("ij,ij->i", sub - c[a], sub - c[a]))[: int((~full).sum())]
            c[~full] = sub[far]
    return c


def _nearest_centroid(x: np.ndarray, c: np.ndarray, k: int = 1) -> np.ndarray:
    """Index of the nearest (k = 1, shape (n,)) or the k nearest (unordered, (n, k)) centroids."""
    cn = np.einsum("ij,ij->i", c, c)
    out = np.empty((x.shape[0],) if k == 1 else (x.shape[0], k), np.int64)
    step = max(1, (1 << 24) // max(1, c.shape[0]))
    for s in range(0, x.shape[0], step):
        d = x[s:s + step] @ c.T
        d *= -2.0
        d += cn
        out[s:s + step] = d.argmin(axis=1) if k == 1 else np.argpartition(d, k - 1, axis=1)[:, :k]
    return out


class NearestSearch:
    """An index over the sample's constraint vectors ``data`` (n, d).

    Parameters
    ----------
    data : (n, d) float array.
    method : "auto", "kdtree", "ivf" or "exact" (see the module docstring).
    nprobe : lists scanned per query by "ivf" (default: 10, or 1/12 of the lists if more).
    threads : worker threads for "ivf" (default: the CPU count, at most 4).
    seed : seeds the k-means of "ivf", so results are reproducible.

    Example
    -------
    >>> rng = np.random.default_rng(0)
    >>> s = NearestSearch(rng.random((500, 14)), method="kdtree")
    >>> idx, d2 = s.query(s.data[[3, 7]])
    >>> idx.tolist(), d2.tolist()
    ([3, 7], [0.0, 0.0])
    """

    def __init__(self, data, method: str = "auto", *, nprobe: int | None = None, threads: int | None = None,
                 seed: int = 0):
        self.data = np.ascontiguousarray(data, dtype=np.float32)
        if self.data.ndim != 2 or self.data.shape[0] < 1:
            raise BTFValueError(f"search data of shape {self.data.shape}; expected (n >= 1, d)")
        self.method = choose_method(method, self.data.shape[1])
        self.params = {}
        self._threads = int(threads) if threads else None  # the kd-tree's default: every core
        t0 = time.perf_counter()
        if self.method == "kdtree":
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.data)  # the default median splits: 1.6x faster queries here than sliding
        elif self.method == "exact":
            self._norms = np.einsum("ij,ij->i", self.data, self.data)
        else:
            self._build_ivf(nprobe, threads, seed)
        self.build_s = time.perf_counter() - t0

    @property
    def record(self) -> dict:
        return {"method": self.method, **self.params, "build_s": round(self.build_s, 3)}

    # ---- inverted file ---------------------------------------------------------------------
    def _build_ivf(self, nprobe, threads, seed):
        x = self.data
        n, d = x.shape
        self._mean = x.mean(axis=0)
        sub = (x[:: max(1, n // 20000)] - self._mean).astype(np.float64)
        evals, evecs = np.linalg.eigh(sub.T @ sub)  # principal axes, ascending
        evals, evecs = np.maximum(evals[::-1], 0), evecs[:, ::-1]
        var = np.cumsum(evals) / max(float(np.sum(evals)), 1e-300)
        dims = int(min(d, np.searchsorted(var, 1.0 - IVF_VARIANCE_LEFT) + 1))
        self._proj = np.ascontiguousarray(evecs[:, :dims], dtype=np.float32)
        y = self._project(x)
        nlist = max(1, n // IVF_LIST_SIZE)
        cent = kmeans(y, nlist, seed=seed) if nlist > 1 else y.mean(axis=0, keepdims=True)
        assign = _nearest_centroid(y, cent)
        order = np.argsort(assign, kind="stable")
        starts = np.searchsorted(assign[order], np.arange(nlist + 1))
        # each list as one (dims + 1, n_l) matrix [-2 y; |y|^2], so that [q, 1] @ it = |q - y|^2 - |q|^2;
        # stored column-major (the transpose of a C array), which BLAS multiplies about 1.4x faster here
        self._lists, self._ids = [], []
        for lo, hi in zip(starts[:-1], starts[1:]):
            yl = y[order[lo:hi]]
            self._lists.append(np.ascontiguousarray(
                np.concatenate([-2.0 * yl, np.einsum("ij,ij->i", yl, yl)[:, None]], axis=1)).T)
            self._ids.append(order[lo:hi])
        self._centroids = cent
        self._nprobe = int(min(nlist, nprobe or max(IVF_MIN_PROBE, -(-nlist // IVF_PROBE_FRACTION))))
        self._threads = int(threads or min(4, os.cpu_count() or 1))
        self.params = {"pca_dims": dims, "lists": nlist, "nprobe": self._nprobe, "threads": self._threads}

    def _workers(self) -> ThreadPoolExecutor:
        # One pool for the index's lifetime: fresh threads per query would each get a new malloc
        # arena, and freed arenas are not returned to the system (measured: +0.4 GB at 8192^2).
        if getattr(self, "_pool", None) is None:
            self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="btf-ivf")
        return self._pool

    def use_threads(self, n: int) -> None:
        """Query with ``n`` threads from now on (on a cluster's worker: its share of the cores, not all
        of the machine's). The results do not depend on it."""
        n = max(1, int(n))
        if n != self._threads:
            self.close()
            self._threads = n
            if "threads" in self.params:
                self.params = {**self.params, "threads": n}

    def __getstate__(self):
        # shipped to a cluster's workers: a thread pool does not travel (each worker makes its own)
        return {**self.__dict__, "_pool": None}

    def close(self) -> None:
        """Stop the worker threads (they also stop with the index or at exit)."""
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    def _project(self, x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray((x - self._mean) @ self._proj, dtype=np.float32)

    def _query_ivf(self, q: np.ndarray) -> np.ndarray:
        from threadpoolctl import threadpool_limits
        y = self._project(q)
        m = y.shape[0]
        probe = np.empty((m, self._nprobe), np.int64)

        def probe_chunk(s):
            sl = slice(s, s + 8192)
            probe[sl] = _nearest_centroid(y[sl], self._centroids, self._nprobe) if self._nprobe > 1 else \
                _nearest_centroid(y[sl], self._centroids)[:, None]

        pool = self._workers()
        with threadpool_limits(limits=1, user_api="blas"):
            list(pool.map(probe_chunk, range(0, m, 8192)))
        y1 = np.concatenate([y, np.ones((m, 1), np.float32)], axis=1)
        flat = probe.reshape(-1)
        order = np.argsort(flat, kind="stable")  # pair positions grouped by list
        starts = np.searchsorted(flat[order], np.arange(len(self._lists) + 1))
        pair_d = np.full(flat.size, np.inf, np.float32)
        pair_i = np.zeros(flat.size, np.int64)
        nprobe = probe.shape[1]

        def scan(lst):
            pos = order[starts[lst]:starts[lst + 1]]
            table = self._lists[lst]
            if pos.size == 0 or table.shape[1] == 0:
                return
            for s in range(0, pos.size, 4096):
                p = pos[s:s + 4096]
                dist = y1[p // nprobe] @ table
                j = dist.argmin(axis=1)
                pair_d[p] = dist[np.arange(p.size), j]
                pair_i[p] = self._ids[lst][j]

        # one BLAS thread per worker: the products are small, and BLAS threads on top of ours
        # oversubscribe the cores (measured 1.5x slower on 2 cores)
        with threadpool_limits(limits=1, user_api="blas"):
            list(pool.map(scan, range(len(self._lists))))
        best = pair_d.reshape(m, nprobe).argmin(axis=1)
        return pair_i.reshape(m, nprobe)[np.arange(m), best]

    # ---- queries ---------------------------------------------------------------------------
    def query(self, queries) -> tuple[np.ndarray, np.ndarray]:
        """Nearest sample index (m,) int64 and squared distance (m,) float32 of each query (m, d)."""
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != self.data.shape[1]:
            raise BTFValueError(f"queries of shape {q.shape}; expected (m, {self.data.shape[1]})")
        if q.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        if self.method == "kdtree":
            d, i = self._tree.query(q, k=1, workers=self._threads or -1)
            return i.astype(np.int64), (d * d).astype(np.float32)
        if self.method == "exact":
            i, d2 = self._brute(q)
            return i, d2.astype(np.float32)
        i = self._query_ivf(q)
        return i, squared_distances(self.data, q, i)

    def _brute(self, q: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
        n = self.data.shape[0]
        k = min(k, n)
        step = max(1, (1 << 24) // n)
        best = np.empty(q.shape[0], np.int64)
        bestd = np.empty(q.shape[0], np.float64)
        for s in range(0, q.shape[0], step):
            block = q[s:s + step]
            d = block @ self.data.T
            d *= -2.0
            d += self._norms[None, :]
            cand = np.argpartition(d, k - 1, axis=1)[:, :k] if k < n else np.broadcast_to(np.arange(n), d.shape)
            best[s:s + step], bestd[s:s + step] = exact_rerank(self.data, block, cand)
        return best, bestd
