"""Extrapolation speed and memory: a 256 x 256 Dome I sample (k = 64 per channel) extrapolated to
targets of 512^2 to 8192^2 texels, R = 0 and R = 1, DFMF output.

Data (not timed, cached in --dir): ``btf synth leather`` with a 256^2 sample in a 512^2 sample at
300 dpi, prepared with ``btf prepare``; targets larger than the prepared 501^2 scans are the prepared
scans mirrored and repeated (real scan content at every size). Each run is ``btf extrapolate`` in a
fresh process; wall time includes Python's start-up (about 0.8 s), peak memory is the process's
maximum resident set size.

Usage: python bench/bench_extrapolate.py [--sizes 512,1024,2048] [--radii 0,1] [--dir build/bench]
       [--keep] (keep the output BTFs; they are deleted after each run by default)
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def ensure_sample(base: Path) -> Path:
    folder = base / "leather512"
    btf = str(Path(sys.executable).with_name("btf"))
    if not (folder / "truth.json").exists():
        subprocess.run([btf, "synth", "leather", "--size", "512x512", "--sample-size", "256x256", "--k", "64",
                        "--dpi", "300", "--supersample", "1", "--lamp-samples", "4", "-o", str(folder)], check=True)
    if not (folder / "prepared" / "scanset.json").exists():
        subprocess.run([btf, "prepare", *[str(folder / f"scan_{a}.tif") for a in (0, 90, 180, 270)], "--btf",
                        str(folder / "sample.btf"), "--colorchecker", str(folder / "colorchecker.tif"), "-o",
                        str(folder / "prepared")], check=True)
    return folder


def ensure_target(folder: Path, size: int, base: Path) -> Path:
    """A scan set of size x size texels: the prepared scans, mirrored and repeated."""
    from btf_core.imageio import read_image, write_image
    out = base / "targets" / f"{size}"
    if (out / "scanset.json").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    rec = json.loads((folder / "prepared" / "scanset.json").read_text())
    for name in rec["files"]:
        img, _ = read_image(folder / "prepared" / name)
        h, w = img.shape[:2]
        big = np.pad(img[:, :, :3], ((0, max(0, size - h)), (0, max(0, size - w)), (0, 0)), mode="symmetric")
        write_image(out / name, big[:size, :size], dtype="half")
        del big
    rec["size_texels"] = [size, size]
    rec["note"] = "bench target: the prepared scans mirrored and repeated"
    (out / "scanset.json").write_text(json.dumps(rec, indent=1))
    return out


def run(sample: Path, target: Path, R: int, out: Path, fmt: str | None) -> dict:
    btf = str(Path(sys.executable).with_name("btf"))
    cmd = [btf, "extrapolate", "--btf", str(sample), "--scans", str(target), "-R", str(R), "-o", str(out)]
    if fmt:
        cmd += ["--format", fmt]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB, max over children so far
    rec = json.loads(out.with_suffix(".json").read_text())
    return {"wall_s": wall, "peak_gb": peak / 2 ** 20, "peak_is_new": peak > before, "record": rec,
            "bytes": out.stat().st_size}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="512,1024,2048")
    ap.add_argument("--radii", default="0,1")
    ap.add_argument("--dir", default="build/bench")
    ap.add_argument("--format", default=None, help="output format (default: the sample's, DFMF)")
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args()
    base = Path(args.dir)
    folder = ensure_sample(base)
    sizes = [int(s) for s in args.sizes.split(",")]
    radii = [int(r) for r in args.radii.split(",")]
    print(f"sample: {folder / 'sample.btf'} (256 x 256, Dome I 151 x 151, k = 64 per channel)")
    print("| target | R | wall (s) | BTF images + statistics + index (s) | vectors (s) | search (s) | write (s) | "
          "search q/s | output | peak RSS (GB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in sizes:
        target = ensure_target(folder, size, base)
        for R in radii:
            out = base / "out" / f"full_{size}_R{R}.btf"
            out.parent.mkdir(parents=True, exist_ok=True)
            r = run(folder / "sample.btf", target, R, out, args.format)
            t = r["record"]["timing_s"]
            prep = t["btf_images_s"] + t["scan_statistics_s"] + t["index_s"]
            q = size * size / max(t["search_s"], 1e-9)
            peak = f"{r['peak_gb']:.2f}" if r["peak_is_new"] else f"<= {r['peak_gb']:.2f}"
            print(f"| {size}^2 | {R} | {r['wall_s']:.1f} | {prep:.2f} | {t['target_vectors_s']:.2f} | "
                  f"{t['search_s']:.2f} | {t['write_s']:.2f} | {q / 1000:.0f}k | {r['bytes'] / 1e9:.2f} GB | {peak} |",
                  flush=True)
            if not args.keep:
                for p in out.parent.glob(f"{out.stem}*"):
                    p.unlink()
    if not args.keep:
        shutil.rmtree(base / "out", ignore_errors=True)


if __name__ == "__main__":
    main()
