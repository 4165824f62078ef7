"""Build a Dome I compressed BTF from the analytic example material with the streamed SVD.

Prints time, peak memory and the relative reconstruction error. Usage:
python bench/bench_build.py [--size 128] [--k 32] [--power-iters 1]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from btf_core import colour, dome1
from btf_core.build import build_compressed
from btf_core.example import bumpy_material
from btf_core.svd import relative_error


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--k", type=int, default=32)
    ap.add_argument("--power-iters", type=int, default=1)
    ap.add_argument("--block-size", type=int, default=512)
    args = ap.parse_args()
    s = dome1()
    n = args.size
    src = bumpy_material(n, n, s, s, seed=0)
    t0 = time.perf_counter()
    src(0, args.block_size)
    t_block = time.perf_counter() - t0
    calls = {"n": 0}

    def counted(a, b):
        calls["n"] += 1
        return src(a, b)

    t0 = time.perf_counter()
    btf = build_compressed(counted, n, n, s, s, args.k, colour_model=colour.YLOG_UDIVY_VDIVY,
                           block_size=args.block_size, power_iters=args.power_iters, dtype=np.float32)
    t = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{n} x {n} texels, Dome I ({s.count} x {s.count}), k = {args.k} per channel, "
          f"power_iters = {args.power_iters}, block {args.block_size}")
    print(f"build: {t:.1f} s for {calls['n']} source blocks (one block of the source alone: {t_block:.2f} s); "
          f"peak RSS {rss:.0f} MB")

    # error in the factorised (colour-model) space, where the SVD is optimal
    def block(a, b):
        return colour.from_rgb(src(a, b), colour.YLOG_UDIVY_VDIVY)

    from btf_core.svd import SVDFactor
    facs = [SVDFactor(btf.channel_U(c).astype(np.float64), np.zeros(args.k), btf.channel_SxV(c)) for c in range(3)]
    errs = relative_error(block, n * n, facs, block_size=args.block_size)
    print("relative Frobenius error per channel (Y', U/Y, V/Y):", ", ".join(f"{e:.4f}" for e in errs))


if __name__ == "__main__":
    main()
