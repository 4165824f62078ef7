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
