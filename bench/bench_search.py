"""Nearest-neighbour search on realistic constraint vectors: recall and speed of each method.

Vectors: the engine's own, from ``btf synth leather`` (256^2 Dome I sample, k = 64; the data of
bench_extrapolate.py, made on first use) against its prepared 501^2 scans, R = 0 (14 values) and
R = 1 (126 values). Ground truth: exact float64 brute force on a seeded subset of queries.
Recall = share of queries whose returned distance equals the exact nearest distance;
excess = mean(d_found / d_exact - 1).

Usage: python bench/bench_search.py [--queries 20000] [--dir build/bench]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_extrapolate import ensure_sample  # noqa: E402

from btf_core.extrapolate.engine import ExtrapolationParams, constraint_vectors  # noqa: E402
from btf_core.extrapolate.search import NearestSearch  # noqa: E402
from btf_core.files import read  # noqa: E402
from btf_core.prepare.pipeline import read_scanset  # noqa: E402


def vectors(folder, R):
    return constraint_vectors(read(folder / "sample.btf"), read_scanset(folder / "prepared"), ExtrapolationParams(R=R))


def exact64(data, queries):
    d = data.astype(np.float64)
    dn = (d * d).sum(1)
    out = []
    for s in range(0, len(queries), 1024):
        q = queries[s:s + 1024].astype(np.float64)
        i = ((q * q).sum(1)[:, None] - 2 * q @ d.T + dn[None]).argmin(1)
        out.append(((q - d[i]) ** 2).sum(1))
    return np.concatenate(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=20000)
    ap.add_argument("--dir", default="build/bench")
    args = ap.parse_args()
    folder = ensure_sample(Path(args.dir))
    print("| R | dims | method | parameters | build (s) | queries/s | recall | mean excess distance |")
    print("|---|---|---|---|---|---|---|---|")
    for R in (0, 1):
        xb, xs = vectors(folder, R)
        q_all = xs
        sub = _subset(len(xs), args.queries)
        q = xs[sub]
        gd = exact64(xb, q)
        configs = [("kdtree", {})] if R == 0 else []
        configs += [("ivf", {}), ("ivf", {"nprobe": 5}), ("ivf", {"nprobe": 20})]
        configs += [("exact", {})]
        for method, kw in configs:
            s = NearestSearch(xb, method, **kw)
            qq = q if method == "exact" else q_all
            t0 = time.perf_counter()
            idx = np.concatenate([s.query(qq[b:b + 65536])[0] for b in range(0, len(qq), 65536)])
            dt = time.perf_counter() - t0
            found = ((xb[idx if method == "exact" else idx[sub]].astype(np.float64) - q) ** 2).sum(1)
            recall = np.mean(found <= gd * (1 + 1e-5) + 1e-7)
            excess = np.mean(np.sqrt(found) / np.sqrt(np.maximum(gd, 1e-12)) - 1)
            params = ", ".join(f"{k} {v}" for k, v in s.params.items()) or "-"
            print(f"| {R} | {xb.shape[1]} | {method} | {params} | {s.build_s:.2f} | {len(qq) / dt / 1000:.0f}k | "
                  f"{recall:.4f} | {excess:.1e} |", flush=True)


def _subset(n, k):
    rng = np.random.default_rng(0)
    return np.sort(rng.choice(n, min(k, n), replace=False))


if __name__ == "__main__":
    main()
