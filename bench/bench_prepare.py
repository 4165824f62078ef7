"""Prepare four 1200 dpi scans of a 5 cm x 5 cm sample (about 2400^2 pixels each).

Makes the scans with btf synth (not timed), then times btf prepare: loading, registration,
colour fit, crop, resampling and writing. Prints registration errors against the true transforms.
Usage: python bench/bench_prepare.py [--material leather] [--fiducial] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def mapping_error(truth, rec, k):
    T0, Tk = np.asarray(truth["scans"][0]["transform"]), np.asarray(truth["scans"][k]["transform"])
    M = np.asarray(rec["registration"][k]["matrix"])
    w, h = truth["material"]["size_mm"]
    u, v = np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 20), np.linspace(0.1 * h, 0.9 * h, 20))
    pts = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    ref = (T0 @ pts)[:2]
    ours = M @ np.vstack([ref, np.ones(ref.shape[1])])
    d = np.sqrt(np.sum((ours - (Tk @ pts)[:2]) ** 2, axis=0))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="leather")
    ap.add_argument("--fiducial", action="store_true")
    ap.add_argument("--warp", action="store_true")
    ap.add_argument("--dir", default=None)
    args = ap.parse_args()
    btf = str(Path(sys.executable).with_name("btf"))
    d = Path(args.dir or tempfile.mkdtemp(prefix="btf-prepare-bench-"))
    s = d / "synth"
    if not (s / "truth.json").exists():
        t0 = time.perf_counter()
        cmd = [btf, "synth", args.material, "-o", str(s), "--size", "500x500", "--sample-size", "16x16",
               "--sampling", "small0", "--k", "2,1,1", "--dpi", "1200", "--supersample", "1", "--lamp-samples", "3"]
        cmd += ["--fiducial"] if args.fiducial else []
        cmd += ["--warp"] if args.warp else []
        subprocess.run(cmd, check=True, capture_output=True)
        print(f"made the scans in {time.perf_counter() - t0:.0f} s (not part of the figure)")
    truth = json.loads((s / "truth.json").read_text())
    print(f"{args.material}, fiducial={args.fiducial}, warp={args.warp}: scans of "
          f"{truth['scans'][0]['image_size'][0]} x {truth['scans'][0]['image_size'][1]} px at 1200 dpi")
    out = d / "prepared"
    t0 = time.perf_counter()
    cmd = [btf, "prepare", *(str(s / f"scan_{a}.tif") for a in (0, 90, 180, 270)), "--btf", str(s / "sample.btf"),
           "--colorchecker", str(s / "colorchecker.tif"), "-o", str(out)]
    cmd += ["--nonrigid"] if args.warp else []
    p = subprocess.run(cmd, capture_output=True, text=True)
    t = time.perf_counter() - t0
    print(p.stdout.strip() or p.stderr.strip())
    if p.returncode:
        return
    rec = json.loads((out / "scanset.json").read_text())
    print(f"btf prepare end to end (load 4 TIFFs + colorchecker, register, fit, crop, resample, write): {t:.1f} s")
    for k in (1, 2, 3):
        rms, mx = mapping_error(truth, rec, k)
        print(f"  scan {k}: affine registration error against the truth: RMS {rms:.3f} px, max {mx:.3f} px")


if __name__ == "__main__":
    main()
