"""Streamed randomized truncated SVD of BTF matrices that do not fit in memory.

A compressed BTF stores, per colour channel ``c``, a matrix ``A_c`` with one row per
(view, light) pair (``n_rows``, e.g. 151 * 151 = 22801) and one column per texel
(``n_texels``, possibly millions), factorised as ``A_c ~= U_c @ SxV_c.T`` with
``SxV_c = V_c @ diag(S_c)``. ``A`` is never materialised: a callable produces it in blocks
of texels, and the factorisation makes ``2 + power_iters`` passes over those blocks
(randomized range finder with power iterations, Halko, Martinsson & Tropp 2011, Alg. 4.3,
followed by a Rayleigh-Ritz step on the small Gram matrix of the projection).

Memory per channel is ``n_texels * l`` entries of ``dtype`` for the projection (``l = k +
oversample``, capped) plus a few ``n_rows * l`` float64 matrices, plus whatever one block
needs: the caller's block, and one channel of it made contiguous in ``dtype``.

Example
-------
>>> rng = np.random.default_rng(0)
>>> A = rng.standard_normal((50, 3)) @ rng.standard_normal((3, 200))   # rows x texels, rank 3
>>> cube = A.T[:, :, None]                                              # texel-major, 1 channel
>>> (f,) = streamed_svd(lambda s, e: cube[s:e], 200, 50, [3], block_size=64, dtype=np.float64)
>>> f.U.shape, f.S.shape, f.SxV.shape
((50, 3), (3,), (200, 3))
>>> bool(np.allclose(f.U @ f.SxV.T, A))
True
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import BTFCancelled, BTFValueError

__all__ = ["SVDFactor", "streamed_svd", "relative_error", "sketch_width"]

# The Gaussian test matrix is drawn in chunks of this many texels, each from its own generator
# keyed by (seed, chunk index), so that it is the same whatever block_size the caller picks.
_OMEGA_CHUNK = 1024

# Rows of SxV rotated per step of the final in-place pass, and float64 entries per temporary in
# relative_error: large enough for BLAS to be efficient, small next to the n x l output.
_ROTATE_ROWS = 16384
_RESIDUAL_ENTRIES = 1 << 20


@dataclass(frozen=True, eq=False)
class SVDFactor:
    """Truncated SVD of one channel: ``A ~= U @ SxV.T``.

    Attributes
    ----------
    U : (n_rows, k) float64 array
        Orthonormal columns (left singular vectors). Each column's largest-magnitude entry is
        positive, which fixes the sign ambiguity of the SVD deterministically.
    S : (k,) float64 array
        Singular values, non-increasing.
    SxV : (n_texels, k) array of the requested ``dtype``
        Right singular vectors scaled by ``S`` (``V @ diag(S)``), i.e. the per-texel weights.
    energy : float
        ``||A||_F**2`` of the factorised matrix, accumulated during the last pass (NaN when
        unknown), so the reconstruction error is known without another pass over the source.
    """

    U: np.ndarray
    S: np.ndarray
    SxV: np.ndarray
    energy: float = float("nan")

    @property
    def relative_error(self) -> float:
        """``||A - U @ SxV.T||_F / ||A||_F`` from ``energy`` and ``S`` (Pythagoras, since SxV = A.T U)."""
        if not np.isfinite(self.energy) or self.energy <= 0:
            return float("nan")
        return float(np.sqrt(max(0.0, 1.0 - float(np.sum(np.square(self.S))) / self.energy)))

    @property
    def k(self) -> int:
        """Number of components kept."""
        return int(self.S.shape[0])


def sketch_width(k: int, n_rows: int, n_texels: int, oversample: int = 10) -> int:
    """Number of columns ``l`` of the sketch for rank ``k``: ``min(k + oversample, n_rows, n_texels)``.

    Use it to size preallocated ``out`` arrays for :func:`streamed_svd`.

    Examples
    --------
    >>> sketch_width(32, 22801, 16384)
    42
    >>> sketch_width(5, 8, 100)
    8
    """
    return min(int(k) + int(oversample), int(n_rows), int(n_texels))


def streamed_svd(
    block: Callable[[int, int], np.ndarray],
    n_texels: int,
    n_rows: int,
    ks: Sequence[int],
    *,
    block_size: int = 4096,
    oversample: int = 10,
    power_iters: int = 2,
    seed: int = 0,
    dtype=np.float32,
    out: Sequence[np.ndarray] | None = None,
    progress: Callable[[int, int], object] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> list[SVDFactor]:
    """Truncated SVD of every channel of a matrix produced in blocks of texels.

    Parameters
    ----------
    block : callable ``block(start, stop) -> (stop - start, n_rows, n_channels) array``
        Values of texels ``start .. stop - 1`` for all rows and channels. Called
        ``2 + power_iters`` times per texel range, in increasing ``start`` order within a pass;
        it must return the same values every time (e.g. no unseeded noise). Any real dtype.
    n_texels : int
        Number of texels (columns of each channel's matrix).
    n_rows : int
        Number of (view, light) pairs (rows of each channel's matrix).
    ks : sequence of int
        Rank to keep for each channel, ``1 <= k <= min(n_rows, n_texels)``; its length must
        equal the channel count returned by ``block``.
    block_size : int, optional
        Texels per call of ``block``; the last block may be shorter.
    oversample : int, optional
        Extra sketch columns; the sketch has ``l = sketch_width(k, n_rows, n_texels,
        oversample)`` columns.
    power_iters : int, optional
        Power iterations, each one more pass over the texels; they sharpen the captured subspace
        when the spectrum decays slowly.
    seed : int, optional
        Seed (>= 0) of the Gaussian test matrix.
    dtype : {np.float32, np.float64}, optional
        Precision of the large products (block x sketch) and storage type of ``SxV``. The small
        matrices (QR, Gram, eigendecomposition, ``U``, ``S``) are always float64.
    out : sequence of arrays, optional
        One writable array per channel of shape ``(n_texels, l_c)`` and dtype ``dtype`` (e.g. an
        ``np.memmap``), used as the projection buffer. On return ``out[c][:, :k_c]`` holds
        ``SxV`` (the returned ``SxV`` is that view) and the other columns are scratch. Without
        it, buffers are allocated and the returned ``SxV`` is C-contiguous.
    progress : callable ``progress(done, total)``, optional
        Called after each block evaluation; ``total = (2 + power_iters) * ceil(n_texels /
        block_size)`` and ``done`` counts up to it.
    cancel : callable ``cancel() -> bool``, optional
        Polled before each block evaluation; when it returns True, :class:`BTFCancelled` is
        raised (the contents of ``out`` are then undefined).

    Returns
    -------
    factors : list of SVDFactor
        One per channel, with ``k_c`` components.

    Raises
    ------
    BTFValueError
        Invalid arguments, ``len(ks)`` differing from the channel count of the first block, a
        block of the wrong shape or dtype, or non-finite values in a block (the message names
        the texel range).
    BTFCancelled
        ``cancel()`` returned True.

    Notes
    -----
    Passes: one range pass ``Y = A @ Omega``; per power iteration one pass accumulating
    ``Y = sum_b A_b @ (A_b.T @ Q)`` (no ``n_texels``-sized intermediate); one final pass storing
    ``Z = A.T @ Q`` and accumulating ``Z.T @ Z``, whose eigenvectors ``W`` give
    ``U = Q @ W[:, :k]`` and ``SxV = Z @ W[:, :k]`` (rotated in place). ``Q`` is
    re-orthonormalised by a float64 QR after every pass.

    Determinism: ``Omega`` depends only on ``seed``, ``l`` and the texel index (never on
    ``block_size`` or on the other channels), so a channel's result is the same whether it is
    factorised alone or with others. For a fixed ``block_size`` (and BLAS thread count) results
    are bitwise reproducible; across block sizes they agree to rounding error only, because the
    accumulations are summed in a different order.

    Accuracy: the streamed products are rounded to ``dtype``, which perturbs the singular
    values by at most about ``eps(dtype) * S[0]`` (in practice far less: the rounding errors
    average out). The Gram matrix and its eigendecomposition are float64, which would limit
    only components with ``S[i] / S[0]`` below about 1e-8. ``block`` values are converted to
    ``dtype`` before use.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> cube = rng.standard_normal((300, 40, 2))         # 300 texels, 40 rows, 2 channels
    >>> f = streamed_svd(lambda s, e: cube[s:e], 300, 40, [4, 6], block_size=128)
    >>> [x.k for x in f], f[1].SxV.shape, f[1].SxV.dtype
    ([4, 6], (300, 6), dtype('float32'))
    """
    n_texels = _count("n_texels", n_texels, 1)
    n_rows = _count("n_rows", n_rows, 1)
    block_size = _count("block_size", block_size, 1)
    oversample = _count("oversample", oversample, 0)
    power_iters = _count("power_iters", power_iters, 0)
    seed = _count("seed", seed, 0)
    dtype = _work_dtype(dtype)
    ks = _validate_ks(ks, n_rows, n_texels)
    ls = [sketch_width(k, n_rows, n_texels, oversample) for k in ks]
    out = _validate_out(out, ks, ls, n_texels, dtype)
    n_channels = len(ks)

    stream = _BlockStream(
        block, n_texels, n_rows, n_channels, block_size, 2 + power_iters, dtype,
        progress, cancel, channel_source="ks has {n} entries (one k per channel is expected)",
    )

    # Range pass. Channels with the same l share one test matrix: nothing gained by drawing more.
    sketches = {l: _GaussianSketch(seed, l) for l in set(ls)}
    ys = [np.zeros((n_rows, l)) for l in ls]

    def range_visit(start, stop, blk):
        for c in range(n_channels):
            at = stream.channel(blk, c)
            y = at.T @ sketches[ls[c]].rows(start, stop, dtype)
            stream.require_finite(y, start, stop, blk)
            ys[c] += y
            del at, y

    stream.run_pass(range_visit)
    qs = [_orthonormal_basis(y) for y in ys]

    for _ in range(power_iters):
        q_work = [q.astype(dtype) for q in qs]
        for y in ys:
            y.fill(0.0)

        def power_visit(start, stop, blk):
            for c in range(n_channels):
                at = stream.channel(blk, c)
                z = at @ q_work[c]
                stream.require_finite(z, start, stop, blk)
                y = at.T @ z
                stream.require_finite(y, start, stop, blk)
                ys[c] += y
                del at, z, y

        stream.run_pass(power_visit)
        qs = [_orthonormal_basis(y) for y in ys]
    del ys

    # Final pass: Z = A.T Q goes straight into the n x l buffer; only its l x l Gram is kept.
    q_work = [q.astype(dtype) for q in qs]
    flats = None
    if out is None:
        # Flat buffers so that the rotated SxV can be compacted into their start, see below.
        flats = [np.empty(n_texels * l, dtype=dtype) for l in ls]
        bufs = [f.reshape(n_texels, l) for f, l in zip(flats, ls)]
    else:
        bufs = list(out)
    grams = [np.zeros((l, l)) for l in ls]
    energies = [0.0] * n_channels

    def final_visit(start, stop, blk):
        for c in range(n_channels):
            at = stream.channel(blk, c)
            energies[c] += float(np.einsum("ij,ij->", at, at, dtype=np.float64))
            z = at @ q_work[c]
            stream.require_finite(z, start, stop, blk)
            z = z.astype(dtype, copy=False)
            bufs[c][start:stop] = z
            # The Gram is taken of the rounded values actually stored, so W matches the buffer.
            z64 = z.astype(np.float64)
            grams[c] += z64.T @ z64
            del at, z, z64

    stream.run_pass(final_visit)
    stream.close()
    del q_work

    factors = []
    for c, (k, l) in enumerate(zip(ks, ls)):
        evals, evecs = np.linalg.eigh(grams[c])
        order = np.argsort(evals)[::-1][:k]
        s = np.sqrt(np.clip(evals[order], 0.0, None))
        w = evecs[:, order]
        u = qs[c] @ w
        # Sign convention: largest-magnitude entry of each U column positive; W flips with it
        # so that SxV follows.
        peak = u[np.argmax(np.abs(u), axis=0), np.arange(k)]
        signs = np.where(peak < 0, -1.0, 1.0)
        u *= signs
        w *= signs
        _rotate_rows(bufs[c], w)
        if flats is None:
            sxv = bufs[c][:, :k]
        else:
            bufs[c] = None  # drop the n x l view so the flat buffer can be shrunk in place
            sxv = _compact(flats, c, n_texels, l, k)
        factors.append(SVDFactor(U=u, S=s, SxV=sxv, energy=energies[c]))
    return factors


def relative_error(
    block: Callable[[int, int], np.ndarray],
    n_texels: int,
    factors: Sequence[SVDFactor],
    block_size: int = 4096,
) -> list[float]:
    """Streamed relative reconstruction error ``||A - U @ SxV.T||_F / ||A||_F`` per channel.

    Parameters
    ----------
    block : callable ``block(start, stop) -> (stop - start, n_rows, n_channels) array``
        As for :func:`streamed_svd`; evaluated once per texel range.
    n_texels : int
        Number of texels.
    factors : sequence of SVDFactor
        One per channel, e.g. from :func:`streamed_svd`.
    block_size : int, optional
        Texels per call of ``block``.

    Returns
    -------
    errors : list of float
        One per channel; 0.0 for an all-zero channel reconstructed exactly, inf for an all-zero
        channel that is not.

    Raises
    ------
    BTFValueError
        Factors of inconsistent shapes, a block of the wrong shape or with non-finite values.

    Notes
    -----
    The residual is formed explicitly in float64 (in slices of a block), rather than expanded
    as ``||A||^2 - 2 <A, U SxV^T> + ||SxV||^2``, which would cancel catastrophically for
    small errors.

    Examples
    --------
    >>> rng = np.random.default_rng(2)
    >>> cube = rng.standard_normal((100, 20, 1))
    >>> f = streamed_svd(lambda s, e: cube[s:e], 100, 20, [20], dtype=np.float64)
    >>> relative_error(lambda s, e: cube[s:e], 100, f)[0] < 1e-12
    True
    """
    n_texels = _count("n_texels", n_texels, 1)
    block_size = _count("block_size", block_size, 1)
    factors = list(factors)
    if not factors:
        raise BTFValueError("factors is empty; expected one SVDFactor per channel")
    us, sxvs = [], []
    n_rows = None
    for c, f in enumerate(factors):
        u = np.asarray(f.U, dtype=np.float64)
        sxv = np.asarray(f.SxV)
        if u.ndim != 2 or sxv.ndim != 2 or u.shape[1] != sxv.shape[1]:
            raise BTFValueError(
                f"factors[{c}]: U has shape {u.shape} and SxV {sxv.shape}; expected "
                "(n_rows, k) and (n_texels, k)"
            )
        if sxv.shape[0] != n_texels:
            raise BTFValueError(
                f"factors[{c}].SxV has {sxv.shape[0]} rows; expected n_texels = {n_texels}"
            )
        if n_rows is None:
            n_rows = u.shape[0]
        elif u.shape[0] != n_rows:
            raise BTFValueError(
                f"factors[{c}].U has {u.shape[0]} rows; expected {n_rows} like factors[0]"
            )
        us.append(u)
        sxvs.append(sxv)

    n_channels = len(factors)
    stream = _BlockStream(
        block, n_texels, n_rows, n_channels, block_size, 1, np.dtype(np.float64),
        None, None, channel_source="{n} factors were given (one per channel is expected)",
    )
    residual = np.zeros(n_channels)
    total = np.zeros(n_channels)
    step = max(1, _RESIDUAL_ENTRIES // n_rows)

    def visit(start, stop, blk):
        for c in range(n_channels):
            for t0 in range(0, stop - start, step):
                t1 = min(t0 + step, stop - start)
                a = blk[t0:t1, :, c].astype(np.float64)
                r = a - sxvs[c][start + t0:start + t1].astype(np.float64) @ us[c].T
                residual[c] += np.vdot(r, r)
                total[c] += np.vdot(a, a)
                del a, r
        stream.require_finite(residual, start, stop, blk)
        stream.require_finite(total, start, stop, blk)

    stream.run_pass(visit)
    errors = []
    for res, tot in zip(residual, total):
        if tot > 0:
            errors.append(float(math.sqrt(res / tot)))
        else:
            errors.append(0.0 if res == 0 else math.inf)
    return errors


class _BlockStream:
    """Calls ``block`` over all texel ranges, validating what it returns, with progress/cancel.

    Blocks are handed to a visitor function and released before the next one is requested, so
    at most one caller block is alive at a time.
    """

    def __init__(self, block, n_texels, n_rows, n_channels, block_size, passes, dtype,
                 progress, cancel, channel_source):
        if not callable(block):
            raise BTFValueError(f"block must be callable as block(start, stop); got {block!r}")
        self._block = block
        self._n_texels = n_texels
        self._n_rows = n_rows
        self._n_channels = n_channels
        self._block_size = block_size
        self._dtype = dtype
        self._progress = progress
        self._cancel = cancel
        self._channel_source = channel_source
        self.total = passes * (-(-n_texels // block_size))
        self.done = 0
        self._scratch = None

    def run_pass(self, visit):
        for start in range(0, self._n_texels, self._block_size):
            stop = min(start + self._block_size, self._n_texels)
            if self._cancel is not None and self._cancel():
                raise BTFCancelled(
                    f"cancelled before texels {start}..{stop - 1} "
                    f"({self.done} of {self.total} block evaluations done)"
                )
            blk = self._fetch(start, stop)
            # Non-finite input is reported by require_finite with the texel range; numpy's
            # warnings about the same products would only be noise.
            with np.errstate(invalid="ignore", over="ignore"):
                visit(start, stop, blk)
            del blk
            self.done += 1
            if self._progress is not None:
                self._progress(self.done, self.total)

    def _fetch(self, start, stop):
        blk = np.asarray(self._block(start, stop))
        expected = (stop - start, self._n_rows, self._n_channels)
        if blk.ndim != 3 or blk.shape[:2] != expected[:2]:
            raise BTFValueError(
                f"block({start}, {stop}) returned an array of shape {blk.shape}; expected "
                f"(stop - start, n_rows, n_channels) = {expected}"
            )
        if blk.shape[2] != self._n_channels:
            if self.done == 0:
                source = self._channel_source.format(n=self._n_channels)
                raise BTFValueError(
                    f"block({start}, {stop}) returned {blk.shape[2]} channels (shape "
                    f"{blk.shape}) but {source}"
                )
            raise BTFValueError(
                f"block({start}, {stop}) returned an array of shape {blk.shape}; expected "
                f"{expected} like the earlier blocks"
            )
        if blk.dtype.kind not in "biuf":
            raise BTFValueError(
                f"block({start}, {stop}) returned dtype {blk.dtype}; expected real numbers"
            )
        return blk

    def channel(self, blk, c):
        """Channel ``c`` of a block as a C-contiguous (texels, rows) array, so BLAS can use it.

        The result may be a scratch buffer that the next call overwrites.
        """
        view = blk[:, :, c]
        if view.dtype == self._dtype and view.flags.c_contiguous:
            return view
        # One reused buffer: a fresh allocation per channel and block costs page faults that
        # took about 40% of the time of the copy itself.
        if self._scratch is None:
            self._scratch = np.empty((min(self._block_size, self._n_texels), self._n_rows),
                                     dtype=self._dtype)
        dest = self._scratch[: view.shape[0]]
        np.copyto(dest, view, casting="unsafe")
        return dest

    def close(self):
        """Release the scratch buffer."""
        self._scratch = None

    def require_finite(self, product, start, stop, blk):
        """Raise if ``product`` (something computed from ``blk``) is not finite.

        Checking the small product instead of the whole block is nearly free, and NaN or inf
        in the block propagates into it; the block itself is inspected only to word the error.
        """
        if np.isfinite(product).all():
            return
        bad = np.argwhere(~np.isfinite(blk))
        if bad.size:
            t, r, c = (int(i) for i in bad[0])
            raise BTFValueError(
                f"block({start}, {stop}) returned non-finite values (NaN or inf) for texels "
                f"{start}..{stop - 1}, the first at texel {start + t}, row {r}, channel {c}; "
                "expected finite values"
            )
        raise BTFValueError(
            f"texels {start}..{stop - 1}: values too large for {self._dtype} (the products "
            "overflow); rescale the data or use dtype=np.float64"
        )


class _GaussianSketch:
    """Rows of an ``n_texels x l`` standard normal matrix, generated on demand.

    Chunk ``j`` (texels ``j * _OMEGA_CHUNK`` onwards) comes from a generator keyed by
    ``(seed, j)``, so any row range can be produced without the rows before it and the matrix
    does not depend on how the caller blocks the texels.
    """

    def __init__(self, seed: int, width: int):
        self._seed = seed
        self._width = width
        # Consecutive blocks mostly hit the same chunk when block_size < _OMEGA_CHUNK.
        self._cached_index = -1
        self._cached = None

    def _chunk(self, j):
        if j != self._cached_index:
            rng = np.random.default_rng([self._seed, j])
            self._cached = rng.standard_normal((_OMEGA_CHUNK, self._width))
            self._cached_index = j
        return self._cached

    def rows(self, start, stop, dtype):
        parts = []
        for j in range(start // _OMEGA_CHUNK, (stop - 1) // _OMEGA_CHUNK + 1):
            base = j * _OMEGA_CHUNK
            parts.append(self._chunk(j)[max(start, base) - base:min(stop, base + _OMEGA_CHUNK) - base])
        rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return rows.astype(dtype)


def _orthonormal_basis(y):
    q, _ = np.linalg.qr(y, mode="reduced")
    return q


def _rotate_rows(buf, w):
    """``buf[:, :k] = buf @ w`` in place, a slab of rows at a time (w is l x k, float64)."""
    k = w.shape[1]
    for r0 in range(0, buf.shape[0], _ROTATE_ROWS):
        r1 = min(r0 + _ROTATE_ROWS, buf.shape[0])
        # The product is a new array, so overwriting the slab's first columns after is safe.
        buf[r0:r1, :k] = np.asarray(buf[r0:r1], dtype=np.float64) @ w


def _compact(flats, c, n_texels, l, k):
    """Turn ``flats[c]`` (an n x l buffer whose first k columns are SxV) into an n x k array.

    Row ``i`` moves from offset ``i * l`` to ``i * k <= i * l``; going forward in slabs, a
    destination never reaches source rows not yet moved, so no second n-sized buffer is needed.
    The flat buffer is then shrunk in place so that the l - k scratch columns are released.
    """
    flat = flats[c]
    if l != k:
        for r0 in range(0, n_texels, _ROTATE_ROWS):
            r1 = min(r0 + _ROTATE_ROWS, n_texels)
            slab = flat[r0 * l:r1 * l].reshape(r1 - r0, l)[:, :k].copy()
            flat[r0 * k:r1 * k] = slab.ravel()
            del slab
    flats[c] = None
    try:
        # realloc to a smaller size keeps the data; it fails if anything else (a debugger's
        # frame snapshot, say) holds a reference, and then a copy is the safe fallback.
        flat.resize(n_texels * k, refcheck=True)
        return flat.reshape(n_texels, k)
    except ValueError:
        return flat[:n_texels * k].reshape(n_texels, k).copy()


def _count(name, value, minimum):
    if isinstance(value, (bool, np.bool_)):
        raise BTFValueError(f"{name} must be an integer >= {minimum}; got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise BTFValueError(f"{name} must be an integer >= {minimum}; got {value!r}") from None
    if v < minimum:
        raise BTFValueError(f"{name} must be an integer >= {minimum}; got {v}")
    return v


def _work_dtype(dtype):
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise BTFValueError(f"dtype must be float32 or float64; got {dtype!r}") from None
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise BTFValueError(f"dtype must be float32 or float64; got {dt}")
    return dt


def _validate_ks(ks, n_rows, n_texels):
    if np.isscalar(ks) or isinstance(ks, np.ndarray) and ks.ndim != 1:
        raise BTFValueError(f"ks must be a sequence with one int per channel; got {ks!r}")
    ks = list(ks)
    if not ks:
        raise BTFValueError("ks is empty; expected one int per channel")
    limit = min(n_rows, n_texels)
    checked = []
    for c, k in enumerate(ks):
        if isinstance(k, (bool, np.bool_)):
            raise BTFValueError(f"ks[{c}] = {k!r}; expected an integer")
        try:
            k = operator.index(k)
        except TypeError:
            raise BTFValueError(f"ks[{c}] = {k!r}; expected an integer") from None
        if not 1 <= k <= limit:
            raise BTFValueError(
                f"ks[{c}] = {k}; expected 1 <= k <= min(n_rows, n_texels) = {limit}"
            )
        checked.append(k)
    return checked


def _validate_out(out, ks, ls, n_texels, dtype):
    if out is None:
        return None
    out = list(out)
    if len(out) != len(ks):
        raise BTFValueError(f"out has {len(out)} arrays; expected one per channel ({len(ks)})")
    for c, (buf, l) in enumerate(zip(out, ls)):
        if not isinstance(buf, np.ndarray):
            raise BTFValueError(f"out[{c}] is {type(buf).__name__}; expected a numpy array")
        if buf.shape != (n_texels, l):
            raise BTFValueError(
                f"out[{c}] has shape {buf.shape}; expected (n_texels, l) = ({n_texels}, {l}) "
                "(l = sketch_width(k, n_rows, n_texels, oversample))"
            )
        if buf.dtype != dtype:
            raise BTFValueError(f"out[{c}] has dtype {buf.dtype}; expected {dtype}")
        if not buf.flags.writeable:
            raise BTFValueError(f"out[{c}] is read-only; expected a writable array")
    return out
