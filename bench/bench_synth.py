"""Time btf synth: the README demo's data and the full default (Dome I, 128 x 128 sample, 512 x 512
whole sample, 600 dpi scans). Prints time, peak memory and compression errors per material.

Usage: python bench/bench_synth.py [--materials leather,cloth] [--demo-only]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMO = ["--size", "256x256", "--sample-size", "64x64", "--dpi", "300", "--supersample", "1", "--lamp-samples", "4"]


def run(material, out, extra):
    btf = str(Path(sys.executable).with_name("btf"))
    t0 = time.perf_counter()
    # a child process per run, so that peak memory is that of the run alone
    p = subprocess.run([sys.executable, "-c", "import resource, sys; from btf_core.cli import main; rc = main(sys.argv[1:]); "
                        "print('PEAK_RSS_MB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024); sys.exit(rc)",
                        "synth", material, "-o", str(out), *extra], capture_output=True, text=True)
    t = time.perf_counter() - t0
    if p.returncode:
        print(p.stderr)
        return
    peak = next(float(l.split()[1]) for l in p.stdout.splitlines() if l.startswith("PEAK_RSS_MB"))
    rec = json.loads((out / "truth.json").read_text())
    s = rec["sample"]
    print(f"{material:10s} {t:7.1f} s  peak {peak:6.0f} MB  sample {rec['timing_s']['sample']:6.1f} s  "
          f"scans {rec['timing_s']['scans']:6.1f} s  SVD err {', '.join(f'{e:.3f}' for e in s['svd_relative_error'])}"
          f"  decoded err {s['decoded_relative_error']:.3f}", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="leather,wallpaper,wood,cloth,fibre")
    ap.add_argument("--demo-only", action="store_true")
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="btf-synth-bench-"))
    print("demo settings (256 x 256, 64 x 64 Dome I sample, 300 dpi):", " ".join(DEMO))
    for m in args.materials.split(","):
        run(m, d / f"demo_{m}", DEMO)
    if args.demo_only:
        return
    print("full defaults (512 x 512, 128 x 128 Dome I sample, k = 32,16,16, 600 dpi, 2x2 supersampling):")
    for m in args.materials.split(","):
        run(m, d / f"full_{m}", [])


if __name__ == "__main__":
    main()
