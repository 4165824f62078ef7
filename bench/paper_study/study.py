"""The paper's parameter study, measured (issue: measured quality).

For every synthetic material family: a Dome I sample of 128^2 texels (256^2 for the woven cloth, as
in the paper) inside a 512^2 target, four 300 dpi scans, prepared with ``btf prepare``; then the
paper's six parameter sets (R, w_s, w_c) = (0, 0, 1), (0, 1, 0), (0, 1, 1), (0, 1, 10), (0, 1, 50),
(1, 1, 10) and R = 1 with photometric normals, against the oracle and the baselines (tiled, random).

Stages (each cached under --dir; rerun to refresh):
  data     btf synth + btf prepare per material (minutes; not timed)
  run      extrapolate every parameter set, evaluate against the truth -> results.json, table.md
           (error ratios to the oracle and, beside them, every method's contrast: the top view's
           high-passed luminance std / the truth's, btf evaluate's definition)
  figures  cylinder renderings (btf_core.render) per parameter set next to the reference, one grid
           PNG per material laid out like the paper's figures 3-7, their PSNR / SSIM / MS-SSIM /
           contrast against the reference (image_metrics.md), and error against w_c (SVG)

Usage: python bench/paper_study/study.py [--stages data,run,figures] [--dir build/paper_study]
       [--materials leather,wallpaper,wood,cloth,fibre] [--texels 1024]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from btf_core.evaluate import baseline_maps, evaluate  # noqa: E402
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate  # noqa: E402
from btf_core.files import read  # noqa: E402
from btf_core.prepare.pipeline import ScanSet, prepare_scans, read_scanset, write_scanset  # noqa: E402
from btf_core.prepare.scans import load_scan  # noqa: E402
from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize  # noqa: E402
from btf_core.synth.truth import load_truth  # noqa: E402

MATERIALS = ("leather", "wallpaper", "wood", "cloth", "fibre")
TARGET = 512
SETS = [  # label, parameters
    ("R0 ws0 wc1", dict(R=0, ws=0, wc=1)),
    ("R0 ws1 wc0", dict(R=0, ws=1, wc=0)),
    ("R0 ws1 wc1", dict(R=0, ws=1, wc=1)),
    ("R0 ws1 wc10", dict(R=0, ws=1, wc=10)),
    ("R0 ws1 wc50", dict(R=0, ws=1, wc=50)),
    ("R1 ws1 wc10", dict(R=1, ws=1, wc=10)),
    ("R1 ws1 wc10 normals", dict(R=1, ws=1, wc=10, descriptor="normals")),
]
WC_SWEEP = (0.0, 1.0, 3.0, 10.0, 30.0, 50.0, 100.0)


def sample_size(material: str) -> int:
    return 256 if material == "cloth" else 128


def make_data(folder: Path, material: str) -> None:
    if (folder / "prepared" / "scanset.json").exists():
        return
    t0 = time.perf_counter()
    s = sample_size(material)
    synthesize(material, folder, SynthOptions(size=(TARGET + 24, TARGET + 24), sample_size=(s, s), dpi=300.0,
                                              supersample=1, lamp_samples=4), log=lambda *a: None)
    scans = [load_scan(folder / n) for n in SCAN_NAMES]
    cc, _, _ = load_scan(folder / "colorchecker.tif", 1.0)
    btf = read(folder / "sample.btf")
    ss = prepare_scans([a[0] for a in scans], [a[1] for a in scans], btf.pitch_mm, colorchecker=cc)
    h, w = ss.shape
    if min(h, w) < TARGET:
        raise SystemExit(f"{material}: prepared scans {w} x {h} < {TARGET}")
    # the paper's 512^2 target: the top-left 512^2 of the prepared material region
    ss = ScanSet([im[:TARGET, :TARGET] for im in ss.images], ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm,
                 dict(ss.record, size_texels=[TARGET, TARGET]))
    write_scanset(ss, folder / "prepared")
    print(f"{material}: data in {time.perf_counter() - t0:.0f} s", flush=True)


def run(folder: Path, material: str, texels: int) -> dict:
    btf, ss, truth = read(folder / "sample.btf"), read_scanset(folder / "prepared"), load_truth(folder)
    u, v = truth.target_positions_mm(ss.record)
    methods, times, maps = {}, {}, {}
    for label, kw in SETS:
        t0 = time.perf_counter()
        res = extrapolate(btf, ss, ExtrapolationParams(**kw))
        times[label] = time.perf_counter() - t0
        methods[label] = res.index_map.reshape(-1)
        maps[label] = res.index_map
    for wc in WC_SWEEP:
        label = f"sweep R1 ws1 wc{wc:g}"
        if wc == 0:
            kw = dict(R=1, ws=1, wc=0)
        else:
            kw = dict(R=1, ws=1, wc=wc)
        methods[label] = extrapolate(btf, ss, ExtrapolationParams(**kw)).index_map.reshape(-1)
    methods.update(baseline_maps(btf, TARGET, TARGET))
    t0 = time.perf_counter()
    r = evaluate(btf, methods, truth, u, v, n_texels=texels)
    out = {k: v for k, v in r.items() if k not in ("oracle_index", "texel_subset")}
    out["time_s"] = times
    out["evaluate_s"] = time.perf_counter() - t0
    out["sample_size"] = sample_size(material)
    np.savez_compressed(folder / "index_maps.npz", **{k.replace(" ", "_"): v for k, v in maps.items()})
    return out


def table(results: dict) -> str:
    labels = [label for label, _ in SETS] + ["tiled", "random"]
    head = "| material | oracle RMSE | " + " | ".join(labels) + " |"
    lines = [head, "|" + "---|" * (len(labels) + 2)]
    for mat, r in results.items():
        cells = [f"{r['ratio_to_oracle'][label]:.2f}" for label in labels]
        best = min(range(len(SETS)), key=lambda i: r["ratio_to_oracle"][SETS[i][0]])
        cells[best] = f"**{cells[best]}**"
        lines.append(f"| {mat} ({r['sample_size']}^2 sample) | {r['oracle']['rmse']:.4f} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| material | log-RMSE ratio: " + " | ".join(labels) + " |")
    lines.append("|" + "---|" * (len(labels) + 1))
    for mat, r in results.items():
        lines.append(f"| {mat} | " + " | ".join(f"{r['log_ratio_to_oracle'][label]:.2f}" for label in labels) + " |")
    lines.append("")
    lines.append("| material | contrast (top view / truth's): oracle | " + " | ".join(labels) + " |")
    lines.append("|" + "---|" * (len(labels) + 2))
    for mat, r in results.items():
        if "contrast" not in r.get("oracle", {}):  # results from before the contrast existed
            continue
        lines.append(f"| {mat} | {r['oracle']['contrast']:.2f} | "
                     + " | ".join(f"{r['methods'][label]['contrast']:.2f}" for label in labels) + " |")
    lines.append("")
    lines.append("| material | time per parameter set (s): " + " | ".join(label for label, _ in SETS) + " |")
    lines.append("|" + "---|" * (len(SETS) + 1))
    for mat, r in results.items():
        lines.append(f"| {mat} | " + " | ".join(f"{r['time_s'][label]:.1f}" for label, _ in SETS) + " |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", default="data,run,figures")
    ap.add_argument("--dir", default="build/paper_study")
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--texels", type=int, default=1024)
    args = ap.parse_args()
    base = Path(args.dir)
    stages = args.stages.split(",")
    mats = args.materials.split(",")
    if "data" in stages:
        for m in mats:
            make_data(base / m, m)
    if "run" in stages:
        path = base / "results.json"
        results = json.loads(path.read_text()) if path.exists() else {}
        for m in mats:
            t0 = time.perf_counter()
            results[m] = run(base / m, m, args.texels)
            path.write_text(json.dumps(results, indent=1))
            print(f"{m}: run in {time.perf_counter() - t0:.0f} s", flush=True)
        results = {m: results[m] for m in MATERIALS if m in results}
        (base / "table.md").write_text(table(results))
        print(table(results))
    if "figures" in stages:
        from figures import make_figures  # noqa: PLC0415
        make_figures(base, mats, SETS, WC_SWEEP)


if __name__ == "__main__":
    main()
