"""Small shared helpers: atomic outputs, fast finiteness checks, progress bars."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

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


@contextlib.contextmanager
def atomic_output(path):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    The temporary name keeps the extension last (``.name.tmp123.exr``), because OpenImageIO picks
    the image format from it.
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_folder(path):
    """Yield a temporary folder beside ``path`` that replaces ``path`` when the block succeeds.

    On an error or a cancel the temporary folder is removed and ``path`` (if it existed) is untouched.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            old = out.with_name(f".{out.name}.old{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class Progress:
    """A progress callback ``progress(done, total)`` that draws a bar on stderr.

    The bar appears only once the work has taken more than ``delay`` seconds, so quick runs stay
    quiet, and never when stderr is not a terminal unless ``force`` is set.
    """

    def __init__(self, desc: str, delay: float = 1.0, force: bool = False, stream=None):
        self.desc = desc
        self.delay = delay
        self.stream = stream or sys.stderr
        self.enabled = force or getattr(self.stream, "isatty", lambda: False)()
        self.start = time.monotonic()
        self._bar = None

    def __call__(self, done, total):
        if not self.enabled:
            return
        if self._bar is None:
            if time.monotonic() - self.start < self.delay:
                return
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=self.desc, file=self.stream, leave=False, dynamic_ncols=True)
        self._bar.total = total
        self._bar.n = done
        self._bar.refresh()

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
