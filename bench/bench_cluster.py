"""Scaling on a Dask cluster (btf_core.cluster): a library of N materials and one large target, in
this process and on local clusters of 1 and 2 worker processes.

* **library**: N small captures (``btf synth``, 160 x 160 texels, a 48 x 48 sample, the five
  families in turn, another seed each round), each built from its raw scans (prepare, extrapolate,
  fit with 200 pairs and 8 iterations) by ``workflow.library_build``; the Blender part is not timed;
* **extrapolate**: the 256 x 256 Dome I sample of ``bench_extrapolate.py`` extrapolated to a
  SIZE x SIZE target (its prepared scans mirrored out), R = 1, DFMF output.

Each configuration runs in a fresh process. Wall time is the step's; peak memory is the maximum
resident set of the process that ran it (in process) or of the client and of each worker. Outputs
are compared with the in-process run's (the index map of the extrapolation, the texture maps of
the library) and must be the same bytes.

Usage: python bench/bench_cluster.py [--materials 8] [--size 4096] [--workers 1,2] [--dir build/bench]
                                      [--only library|extrapolate] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

FAMILIES = ("leather", "wallpaper", "wood", "cloth", "fibre")
FIT = "[material.fit]\npairs = 200\niterations = 8\n"


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _worker_peak() -> float:
    import resource as r
    return r.getrusage(r.RUSAGE_SELF).ru_maxrss / 2 ** 20


def ensure_captures(base: Path, n: int) -> Path:
    """N captures and a catalog that builds each from its raw scans."""
    from btf_core.synth.generate import SynthOptions, synthesize
    text = ""
    for i in range(n):
        family, seed = FAMILIES[i % len(FAMILIES)], i // len(FAMILIES)
        d = base / "captures" / f"{family}{seed}"
        if not (d / "truth.json").is_file():
            synthesize(family, d, SynthOptions(size=(160, 160), sample_size=(48, 48), sampling="small2", k=(8,),
                                               dpi=300.0, supersample=1, lamp_samples=4, seed=seed),
                       log=lambda *a: None)
        text += (f'[[material]]\nname = "{family} {seed}"\nbtf = "{d / "sample.btf"}"\nscans = "{d}"\n'
                 f'colorchecker = "{d / "colorchecker.tif"}"\n{FIT}\n')
    cat = base / f"CATALOG-{n}.toml"
    cat.write_text(text)
    return cat


def one(args) -> dict:
    """One configuration, in this (fresh) process: prints its figures as JSON."""
    from btf_core import cluster, workflow
    out = Path(args.out)
    with cluster.session(workers=args.one_workers) as client:
        address = None if client is None else client.cluster.scheduler_address
        t0 = time.perf_counter()
        if args.one == "library":
            r = workflow.library_build(args.catalog, out, scheduler=address)
            status = {row.name: row.status for row in r.rows}
        else:
            r = workflow.extrapolate(args.sample, args.target, out / "full.btf", {"R": 1}, scheduler=address)
            status = {"size": r.figures["size_texels"]}
        wall = time.perf_counter() - t0
        workers = [] if client is None else sorted(client.run(_worker_peak).values())
    return {"wall_s": wall, "client_peak_gb": peak_gb(), "worker_peak_gb": workers, "status": status}


def run_config(kind: str, workers: int | None, out: Path, extra: list) -> dict:
    cmd = [sys.executable, __file__, "--one", kind, "--out", str(out), *extra]
    if workers:
        cmd += ["--one-workers", str(workers)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"{kind} on {workers} workers failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def same_outputs(a: Path, b: Path, pattern: str) -> bool:
    fa, fb = sorted(a.rglob(pattern)), sorted(b.rglob(pattern))
    return bool(fa) and [p.relative_to(a) for p in fa] == [p.relative_to(b) for p in fb] and \
        all(x.read_bytes() == y.read_bytes() for x, y in zip(fa, fb))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", type=int, default=8)
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--dir", default="build/bench")
    ap.add_argument("--only", choices=("library", "extrapolate"))
    ap.add_argument("--json")
    ap.add_argument("--one", choices=("library", "extrapolate"), help=argparse.SUPPRESS)
    ap.add_argument("--one-workers", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--catalog", help=argparse.SUPPRESS)
    ap.add_argument("--sample", help=argparse.SUPPRESS)
    ap.add_argument("--target", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args)))
        return 0
    import shutil
    base = Path(args.dir).resolve()
    counts = [None] + [int(w) for w in args.workers.split(",")]
    results = {}
    if args.only in (None, "library"):
        cat = ensure_captures(base, args.materials)
        rows = []
        for w in counts:
            out = base / "cluster" / f"library-{w or 0}"
            shutil.rmtree(out, ignore_errors=True)
            r = run_config("library", w, out, ["--catalog", str(cat)])
            r["same_maps"] = True if w is None else same_outputs(base / "cluster" / "library-0", out, "*.png")
            rows.append((w, r))
        results["library"] = rows
    if args.only in (None, "extrapolate"):
        from bench_extrapolate import ensure_sample, ensure_target
        folder = ensure_sample(base)
        target = ensure_target(folder, args.size, base)
        rows = []
        for w in counts:
            out = base / "cluster" / f"extrapolate-{w or 0}"
            shutil.rmtree(out, ignore_errors=True)
            r = run_config("extrapolate", w, out, ["--sample", str(folder / "sample.btf"), "--target", str(target)])
            r["same_maps"] = True if w is None else same_outputs(base / "cluster" / "extrapolate-0", out,
                                                                 "*_index.png")
            for p in out.glob("*.btf"):  # gigabytes: only the maps are kept for the comparison
                p.unlink()
            rows.append((w, r))
        results["extrapolate"] = rows
    for kind, rows in results.items():
        base_s = rows[0][1]["wall_s"]
        one_s = next((r["wall_s"] for w, r in rows if w == 1), None)
        what = f"{args.materials} materials" if kind == "library" else f"{args.size}² target, R = 1"
        print(f"\n{kind}: {what}")
        print("| where | wall | speed-up over in-process | over 1 worker | peak memory | same outputs |")
        print("|---|---|---|---|---|---|")
        for w, r in rows:
            if w is None:
                where, mem, over_one = "in process", f"{r['client_peak_gb']:.2f} GB", ""
            else:
                where = f"{w} worker" + ("s" if w > 1 else "")
                mem = f"client {r['client_peak_gb']:.2f} GB, workers " + \
                    ", ".join(f"{m:.2f}" for m in r["worker_peak_gb"]) + " GB"
                over_one = "" if one_s is None else f"{one_s / r['wall_s']:.2f}x"
            print(f"| {where} | {r['wall_s']:.1f} s | {base_s / r['wall_s']:.2f}x | {over_one} | {mem} | "
                  f"{'yes' if r['same_maps'] else 'NO'} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    bad = [k for k, rows in results.items() for _, r in rows if not r["same_maps"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
