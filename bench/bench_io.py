"""Open a 400 x 400 texel, Dome I, k = 64 per channel DFMF file (about 70 MB) and decode from it.

Prints figures; never fails on a time. Usage: python bench/bench_io.py [--dir DIR] [--k 64]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from btf_core import CompressedBTF, Factor, dome1, read
from btf_core.io_bonn import write_btf
from btf_core.sampling import spherical_to_cartesian


def make_file(path: Path, w: int, h: int, k: int) -> None:
    s = dome1()
    rng = np.random.default_rng(0)
    # orthonormal U like a real SVD; SxV scaled like decaying singular values
    factors = []
    for c in range(3):
        U, _ = np.linalg.qr(rng.standard_normal((s.count ** 2, k)))
        S = 50.0 * 0.8 ** np.arange(k)
        SxV = rng.standard_normal((w * h, k)) * S / np.sqrt(w * h)
        factors.append(Factor(U.astype(np.float16), SxV.astype(np.float16), S.astype(np.float16)))
    write_btf(CompressedBTF("dfmf", factors, w, h, s, s, colour_model=11, ppmm=8.0), path)


def best(f, n=5):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def drop_cache(path: Path) -> None:
    # Evict the file from the page cache where the OS allows it, so "cold" means cold.
    try:
        fd = os.open(path, os.O_RDONLY)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        os.close(fd)
    except (AttributeError, OSError):
        pass


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default=None)
    ap.add_argument("--size", type=int, default=400)
    ap.add_argument("--k", type=int, default=64)
    args = ap.parse_args()
    d = Path(args.dir or tempfile.mkdtemp(prefix="btf-bench-"))
    path = d / f"bench_{args.size}_k{args.k}.btf"
    if not path.exists():
        t0 = time.perf_counter()
        make_file(path, args.size, args.size, args.k)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.2f} s")
    size_mb = path.stat().st_size / 1e6

    drop_cache(path)
    t0 = time.perf_counter()
    btf = read(path)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    img = btf.decode_image(light=40, view=0)
    t_first = time.perf_counter() - t0
    print(f"file {size_mb:.1f} MB, {btf.width} x {btf.height}, k = {btf.ks}, {btf.n_views} x {btf.n_lights}")
    print(f"open (header + memory map + NaN scan), cold cache: {t_open * 1e3:.1f} ms")
    print(f"first decode_image after open:                     {t_first * 1e3:.1f} ms  -> open + one image "
          f"{(t_open + t_first) * 1e3:.1f} ms")
    t_open_w, _ = best(lambda: read(path))
    t_open_nocheck, _ = best(lambda: read(path, check_values=False))
    print(f"open, warm cache: {t_open_w * 1e3:.1f} ms ({t_open_nocheck * 1e3:.1f} ms without the NaN scan)")
    t, _ = best(lambda: btf.decode_image(light=77, view=12))
    print(f"decode_image (warm):  {t * 1e3:.1f} ms")
    t, ab = best(lambda: btf.decode_abrdf(123, 321), n=20)
    print(f"decode_abrdf (one texel, 22801 x 3 values): {t * 1e3:.2f} ms")
    rng = np.random.default_rng(1)
    m = 100_000
    tex, li, vi = rng.integers(0, btf.n_texels, m), rng.integers(0, 151, m), rng.integers(0, 151, m)
    t, _ = best(lambda: btf.decode_values(tex, li, vi), n=3)
    print(f"decode_values, {m} random triples: {t * 1e3:.0f} ms ({m / t / 1e6:.2f} M/s)")
    m = 10_000
    th = np.arccos(rng.uniform(0.2, 1, (2, m)))
    ph = rng.uniform(-np.pi, np.pi, (2, m))
    L, V = spherical_to_cartesian(th[0], ph[0]), spherical_to_cartesian(th[1], ph[1])
    u, v = rng.uniform(0, 399, m), rng.uniform(0, 399, m)
    t, _ = best(lambda: btf.decode_at(u, v, L, V), n=3)
    print(f"decode_at, {m} interpolated queries (36 samples each): {t * 1e3:.0f} ms ({m / t / 1e3:.0f} k/s)")
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
