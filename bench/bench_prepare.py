"""Prepare four 1200 dpi scans of a 5 cm x 5 cm sample (about 2400^2 pixels each).

Makes the scans with btf synth (not timed), then times btf prepare: loading, registration,
colour fit, crop, resampling and writing. Prints registration errors against the true transforms.
With --warp the scans get btf synth's non-rigid warp, prepare runs with --nonrigid, and the error
includes the warp and the estimated flow; --nonrigid alone runs it on rigid scans. Usage:
python bench/bench_prepare.py [--material leather] [--fiducial] [--warp] [--nonrigid] [--dpi 1200] [--size-mm 50]
[--seed 0] [--dir DIR]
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
    """RMS and max distance (px) between where the registration puts material points of scan k and
    where they are: the truth's transforms and its warp (when the scans have one) against the
    estimated matrix and non-rigid flow (from scanset.json), over 20 x 20 points 10 % inside the
    sample."""
    from btf_core.prepare.register import flow_at
    from btf_core.synth.scanner import WarpField

    def to_pixel(scan, u, v):
        if scan.get("warp"):
            du, dv = WarpField.from_json(scan["warp"]).displacement(u, v)
            u, v = u + du, v + dv
        return (np.asarray(scan["transform"]) @ np.stack([u, v, np.ones_like(u)]))[:2]

    w, h = truth["material"]["size_mm"]
    u, v = np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 20), np.linspace(0.1 * h, 0.9 * h, 20))
    u, v = u.ravel(), v.ravel()
    ref = to_pixel(truth["scans"][0], u, v)
    reg = rec["registration"][k]
    q = ref + flow_at(reg, ref[0], ref[1]).T
    ours = np.asarray(reg["matrix"]) @ np.vstack([q, np.ones(q.shape[1])])
    d = np.sqrt(np.sum((ours - to_pixel(truth["scans"][k], u, v)) ** 2, axis=0))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="leather")
    ap.add_argument("--fiducial", action="store_true")
    ap.add_argument("--warp", action="store_true")
    ap.add_argument("--nonrigid", action="store_true", help="prepare with --nonrigid (implied by --warp)")
    ap.add_argument("--dpi", type=float, default=1200.0)
    ap.add_argument("--size-mm", type=float, default=50.0, help="side of the (square) sample, mm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", default=None)
    args = ap.parse_args()
    btf = str(Path(sys.executable).with_name("btf"))
    d = Path(args.dir or tempfile.mkdtemp(prefix="btf-prepare-bench-"))
    s = d / "synth"
    if not (s / "truth.json").exists():
        t0 = time.perf_counter()
        n = int(round(args.size_mm / 0.1))
        cmd = [btf, "synth", args.material, "-o", str(s), "--size", f"{n}x{n}", "--sample-size", "16x16",
               "--sampling", "small0", "--k", "2,1,1", "--dpi", f"{args.dpi:g}", "--supersample", "1",
               "--lamp-samples", "3", "--seed", str(args.seed)]
        cmd += ["--fiducial"] if args.fiducial else []
        cmd += ["--warp"] if args.warp else []
        subprocess.run(cmd, check=True, capture_output=True)
        print(f"made the scans in {time.perf_counter() - t0:.0f} s (not part of the figure)")
    truth = json.loads((s / "truth.json").read_text())
    print(f"{args.material}, fiducial={args.fiducial}, warp={args.warp}: scans of "
          f"{truth['scans'][0]['image_size'][0]} x {truth['scans'][0]['image_size'][1]} px at {truth['scans'][0]['dpi']:g} dpi")
    out = d / "prepared"
    t0 = time.perf_counter()
    cmd = [btf, "prepare", *(str(s / f"scan_{a}.tif") for a in (0, 90, 180, 270)), "--btf", str(s / "sample.btf"),
           "--colorchecker", str(s / "colorchecker.tif"), "-o", str(out)]
    cmd += ["--nonrigid"] if args.warp or args.nonrigid else []
    p = subprocess.run(cmd, capture_output=True, text=True)
    t = time.perf_counter() - t0
    print(p.stdout.strip() or p.stderr.strip())
    if p.returncode:
        return
    rec = json.loads((out / "scanset.json").read_text())
    print(f"btf prepare end to end (load 4 TIFFs + colorchecker, register, fit, crop, resample, write): {t:.1f} s")
    um_per_px = 25400.0 / truth["scans"][0]["dpi"]
    texel_px = rec["quality"]["source_px_per_texel"]
    for k in (1, 2, 3):
        rms, mx = mapping_error(truth, rec, k)
        r = rec["registration"][k]
        print(f"  scan {k}: registration error against the truth{' (warp and flow included)' if args.warp else ''}: "
              f"RMS {rms:.3f} px = {rms * um_per_px:.1f} um = {rms / texel_px:.3f} output texel, max {mx:.3f} px "
              f"({r['method']})")
    lm = rec["quality"].get("nonrigid")
    if lm:
        print(f"  lamp model: {'accepted' if lm.get('accepted') else 'rejected'}"
              + (f", ratio {lm['ratio']:.1f}, displacement {np.round(lm['displacement_px'], 2).tolist()} px"
                 if "ratio" in lm else f" ({lm.get('reason')})"))


if __name__ == "__main__":
    main()
