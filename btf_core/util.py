"""Small shared helpers: fast finiteness checks, worker threads, progress bars, the atomic writer."""

from __future__ import annotations

import os
import sys
import time

import numpy as np

_EXP_MASKS = {2: (np.uint16, 0x7C00), 4: (np.uint32, 0x7F800000), 8: (np.uint64, 0x7FF0000000000000)}


def check_finite_bits(a: np.ndarray, chunk: int = 1 << 22):
    """Flat index of the first NaN or infinity in float array ``a``, or None.

    Tests the exponent bits as integers: much faster than ``np.isfinite`` on float16 data and
    it reads memory-mapped arrays chunk by chunk.
    """
    if a.dtype.kind != "f":
        return None
    utype, mask = _EXP_MASKS[a.dtype.itemsize]
    flat = a.reshape(-1)
    for s in range(0, flat.size, chunk):
        bits = flat[s:s + chunk].view(utype)
        bad = (bits & utype(mask)) == utype(mask)
        if bad.any():
            return s + int(np.argmax(bad))
    return None


def matmul_rows(A, B) -> np.ndarray:
    """``A @ B.T`` for A (n, k) and B (m, k), every element the same bits whatever n: BLAS answers a
    single row by a matrix-vector product whose sums differ in the last bit from the matrix
    product's, so a lone row is computed as two (a texel must come out alike whichever block it
    is in).

    >>> A, B = np.arange(6.0).reshape(2, 3), np.ones((4, 3))
    >>> np.array_equal(matmul_rows(A[:1], B), matmul_rows(A, B)[:1])
    True
    """
    if A.shape[0] == 1:
        return (np.concatenate([A, A]) @ B.T)[:1]
    return A @ B.T


def one_blas_thread(fn):
    """Run ``fn`` with BLAS on one thread (a decorator), so that its sums come out in one order and
    its results are the same bytes wherever it runs: a Dask worker has one BLAS thread, a shell as
    many as cores, and two threads changed a library's index map, 8-bit texels of its fitted maps
    and the last digits of prepare's correlations. No slower on this machine: prepare 5.1 s against
    6.1 s, a 512^2 extrapolation 7.6 against 7.7 s, a fit 13.1 against 13.2 s."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from threadpoolctl import threadpool_limits
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper


def threads_for(n: int, bytes_each: float) -> int:
    """How many of ``n`` memory-hungry tasks to run at once: all, unless the copies beyond the first
    would take more than half the memory that is free now (one at a time where that is unknown).

    Examples
    --------
    >>> threads_for(3, 0.0)
    3
    """
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows): free memory unknown
        return n if bytes_each <= 0 else 1
    if bytes_each <= 0:
        return n
    return int(max(1, min(n, 1 + free // 2 // bytes_each)))


def map_threads(fn, items, *, threads: int | None = None, done=None) -> list:
    """``[fn(x) for x in items]`` on worker threads, for work that releases the GIL (OpenCV, numpy
    on large arrays, OpenImageIO).

    Parameters
    ----------
    fn : callable of one item
    items : iterable
    threads : int, optional
        Worker threads (default: the CPU count), at most one per item; 1 runs on the calling thread.
    done : callable ``done(index)``, optional
        Called on the calling thread as each item finishes, in the order they finish; what it raises
        (a cancel) cancels the items not started and is raised once the running ones end.

    Returns
    -------
    list
        The results in the order of ``items``. If items raised, the exception of the first of them
        (in the order of ``items``) is raised, after the others ended or were cancelled.

    Examples
    --------
    >>> map_threads(lambda x: x * x, range(5), threads=2)
    [0, 1, 4, 9, 16]
    """
    from concurrent.futures import ThreadPoolExecutor, as_completed
    items = list(items)
    n = max(1, min(len(items), int(threads or os.cpu_count() or 1)))
    if n == 1:
        out = []
        for i, x in enumerate(items):
            out.append(fn(x))
            if done is not None:
                done(i)
        return out
    with ThreadPoolExecutor(n, thread_name_prefix="btf-map") as pool:
        futures = [pool.submit(fn, x) for x in items]
        index = {f: i for i, f in enumerate(futures)}
        try:
            for f in as_completed(futures):
                if f.exception() is not None:
                    break
                if done is not None:
                    done(index[f])
        finally:
            for f in futures:
                f.cancel()
    for f in futures:
        if not f.cancelled() and f.exception() is not None:
            raise f.exception()
    return [f.result() for f in futures]


def atomic_output(path, *, fsync: bool = True):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    The one atomic writer of the tool: :func:`btf_core.publish.atomic_file` (a full disk becomes one
    error naming the file; the temporary keeps the extension last, for OpenImageIO).
    """
    from .publish import atomic_file
    return atomic_file(path, fsync=fsync)


#: How much the command line says: 0 with ``-q`` (results, warnings and errors only), 1 by default,
#: 2 with ``-v`` (every step's messages, progress lines every tenth). Set by :func:`set_verbosity`.
VERBOSITY = 1


def set_verbosity(level: int) -> None:
    """Set :data:`VERBOSITY` (0 quiet, 1 normal, 2 verbose) for :class:`Progress` and :func:`info`."""
    global VERBOSITY
    VERBOSITY = int(level)


def info(line: str) -> None:
    """Print one informational line (a step's message) unless ``-q``; the ``log`` of the commands."""
    if VERBOSITY >= 1:
        print(line, flush=True)


#: a line :class:`Progress` prints when not on a terminal (what a log's reader may skip)
PROGRESS_LINE = r"^[\w ()]+: (\d+% \(\d+/\d+\), [\d.]+ s|done \(\d+\) in [\d.]+ s)$"


def detail(line: str) -> None:
    """Print one line of a step's detail only with ``-v``."""
    if VERBOSITY >= 2:
        print(line, flush=True)


class Progress:
    """A progress callback ``progress(done, total)`` for the command line, on stderr.

    On a terminal it draws a bar, once the work has taken more than ``delay`` seconds, so quick runs
    stay quiet. Elsewhere (piped, logged, a job system) it prints lines: ``desc: 50% (2/4), 3.1 s``
    at each quarter once ``delay`` has passed (each tenth with ``-v``), and ``desc: done (4) in
    6.2 s`` when the work is complete, so a log shows one line per step at least. ``-q`` silences it.
    ``force`` draws the bar on any stream.
    """

    def __init__(self, desc: str, delay: float = 1.0, force: bool = False, stream=None):
        self.desc = desc
        self.delay = delay
        self.stream = stream or sys.stderr
        tty = force or getattr(self.stream, "isatty", lambda: False)()
        self.mode = "off" if VERBOSITY <= 0 else ("bar" if tty else "lines")
        self.start = time.monotonic()
        self._bar = None
        self._shown = -1  # the last fraction step printed in line mode
        self._finished = False

    def __call__(self, done, total):
        if self.mode == "off":
            return
        elapsed = time.monotonic() - self.start
        if self.mode == "lines":
            self._line(done, total, elapsed)
            return
        if self._bar is None:
            if elapsed < self.delay:
                return
            from tqdm import tqdm
            # initial=done: the rate counts from here; counted from 0 it read millions of it/s when the
            # bar first appeared mid-way (after the fit's sheen trials)
            self._bar = tqdm(total=total, initial=done, desc=self.desc, file=self.stream, leave=False,
                             dynamic_ncols=True)
        self._bar.total = total
        self._bar.n = done
        self._bar.refresh()

    def _line(self, done, total, elapsed):
        if total and done >= total:
            if not self._finished:
                self._finished = True
                print(f"{self.desc}: done ({total}) in {elapsed:.1f} s", file=self.stream, flush=True)
            return
        if not total or elapsed < self.delay:
            return
        steps = 10 if VERBOSITY >= 2 else 4
        k = int(steps * done / total)
        if k > self._shown and k > 0:
            self._shown = k
            print(f"{self.desc}: {100 * done / total:.0f}% ({done}/{total}), {elapsed:.1f} s", file=self.stream,
                  flush=True)

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
