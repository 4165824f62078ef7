"""Registration against the truth: every family x {flat, relief} x {lid, fill} x {carrier, none}.

For each case, ``btf synth`` makes a capture (256 x 256 texels of 0.1 mm, a 64 x 64 sample, 300 dpi
by default) and ``btf prepare`` registers it with its defaults. The **true** mapping error is measured
against truth.json at a 40 x 40 grid of points over the whole output (the crop, in scan 0's frame):
where the estimated mapping puts each point in scan k against where that material point is. Next to
it: the residual that ``scanset.json`` reports, and whether prepare accepted the capture. The
self-check is honest when the residual is at least half the true worst error, and a capture is
never accepted with a true error above one output texel.

    python bench/bench_registration.py [--families leather,wallpaper,wood,cloth,fibre] [--dpis 300[,600,...]]
                                       [--size 256] [--relief 40] [--seeds 0[,1,...]] [--gloss 1[,0,...]]
                                       [--skew DEG] [--lamp-angles 30[,20,45]] [--ks "8[;32]"]
                                       [--framings lid,fill] [--work DIR] [--json FILE]

More than one resolution (``--dpis 300,508,600,1200``: 508 is 2 pixels per texel, the others no
whole multiple) repeats every case at each, and more than one seed (another piece of each material,
other misregistrations and noise) at each seed, and more than one gloss (``--gloss 1,0``: each
family's own specular weight and none, ``btf synth --gloss``) at each gloss; likewise more than one lamp
angle (``--lamp-angles 20,30,45``: the lamp's displacement of a relief's shading grows with it) and more
than one sample compression (``--ks "8;32"``: the sample's trial sees the sample's lamp-dependent detail
only as faithfully as its components keep it). ``--framings fill`` runs the cases without a lid only.

Prints one row per case and scan, then a summary; exits 1 when a case breaks either rule.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from btf_core.prepare.register import flow_at  # noqa: E402

PY = sys.executable
FAMILIES = ("leather", "wallpaper", "wood", "cloth", "fibre")


def true_error(truth: dict, rec: dict, k: int, n: int = 40) -> tuple[float, float]:
    """RMS and max (scan pixels) of the estimated mapping of scan k against the truth, over an n x n
    grid of the output's crop in scan 0's frame."""
    c = rec["crop_px"]
    x, y = np.meshgrid(np.linspace(c["x0"], c["x0"] + c["width"] - 1, n),
                       np.linspace(c["y0"], c["y0"] + c["height"] - 1, n))
    ref = np.vstack([x.ravel(), y.ravel()])
    t0 = np.asarray(truth["scans"][0]["transform"])
    uv = np.linalg.inv(t0) @ np.vstack([ref, np.ones(ref.shape[1])])
    true_k = (np.asarray(truth["scans"][k]["transform"]) @ uv)[:2]
    reg = rec["registration"][k]
    q = ref + flow_at(reg, ref[0], ref[1]).T
    ours = np.asarray(reg["matrix"]) @ np.vstack([q, np.ones(q.shape[1])])
    d = np.sqrt(np.sum((ours - true_k) ** 2, axis=0))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def run_case(work: Path, family: str, relief: float, fill: bool, carrier: bool, dpi: float, seed: int,
             a, gloss: float = 1.0, lamp_deg: float = 30.0, k: str = "8") -> dict:
    tag = f"{family}-{'relief' if relief else 'flat'}-{'fill' if fill else 'lid'}-{'carrier' if carrier else 'none'}"
    if dpi != 300.0:
        tag += f"-{dpi:g}dpi"
    if seed:
        tag += f"-seed{seed}"
    if gloss != 1.0:
        tag += f"-gloss{gloss:g}"
    if a.skew:
        tag += f"-skew{a.skew:g}"
    if lamp_deg != 30.0:
        tag += f"-lamp{lamp_deg:g}"
    if k != "8":
        tag += f"-k{k.replace(',', '_')}"
    d = work / tag
    if not (d / "truth.json").is_file():
        cmd = [PY, "-m", "btf_core", "synth", family, "-o", d, "--size", f"{a.size}x{a.size}", "--sample-size",
               f"{a.size // 4}x{a.size // 4}", "--sampling", "small2", "--k", k, "--dpi", dpi,
               "--supersample", "1", "--lamp-samples", "4", "--relief", relief, "--seed", seed,
               "--axis-skew", a.skew, "--gloss", gloss, "--lamp-angle", lamp_deg]
        cmd += ["--fill"] if fill else []
        cmd += ["--fiducial"] if carrier else []
        r = subprocess.run(list(map(str, cmd)), capture_output=True, text=True)
        if r.returncode:
            return {"case": tag, "accepted": False, "scans": [],
                    "error": f"btf synth failed ({r.returncode}): " + (r.stderr.strip().splitlines() or ["?"])[-1]}
    t0 = time.perf_counter()
    p = subprocess.run([PY, "-m", "btf_core", "prepare", str(d), "--btf", str(d / "sample.btf"), "-o", str(d / "prep")],
                       capture_output=True, text=True)
    row = {"case": tag, "accepted": p.returncode == 0, "prepare_s": round(time.perf_counter() - t0, 1)}
    truth = json.loads((d / "truth.json").read_text())
    if p.returncode:
        row["error"] = p.stderr.strip().splitlines()[-1][:300] if p.stderr.strip() else f"status {p.returncode}"
        row["scans"] = []
        # Was the refusal right? The same registration accepted whatever its residual.
        q = subprocess.run([PY, "-m", "btf_core", "prepare", str(d), "--btf", str(d / "sample.btf"), "-o",
                            str(d / "prep_unchecked"), "--max-residual", "1e6"], capture_output=True, text=True)
        if q.returncode == 0:
            rec = json.loads((d / "prep_unchecked" / "scanset.json").read_text())
            texel = rec["quality"]["source_px_per_texel"]
            row["refused_true_max_texel"] = [true_error(truth, rec, k)[1] / texel for k in (1, 2, 3)]
            row["trial_texel"] = trial_errors(rec)
        return row
    rec = json.loads((d / "prep" / "scanset.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    row["scans"] = []
    for k in (1, 2, 3):
        rms, mx = true_error(truth, rec, k)
        r = rec["registration"][k]
        row["scans"].append({"k": k, "method": r["method"], "true_rms_texel": rms / texel, "true_max_texel": mx / texel,
                             "residual_texel": r["residual_px"] / texel, "correlation": r["correlation"]})
    row["kept_fraction"] = rec["crop_px"]["coverage"]["kept_fraction"]
    row["trial_texel"] = trial_errors(rec)
    return row


def trial_errors(rec: dict):
    """Per scan 1..3, where prepare ran the registration on the sample's own images (no lid:
    btf_core.prepare.sample_trial): (the lamp's part of its error in texels, whether it was taken as
    the scan's floor); None where it did not run."""
    t = rec["quality"].get("sample_trial") or {}
    if not t.get("run") or "scans" not in t:
        return None
    return [(t["scans"][str(k)].get("lamp_part_texels"), bool(t["scans"][str(k)].get("fooled")))
            for k in (1, 2, 3)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--dpis", default="300", help="scan resolutions, comma-separated")
    ap.add_argument("--size", type=int, default=256, help="side of the whole sample, texels of 0.1 mm")
    ap.add_argument("--relief", type=float, default=40.0, help="slope of the relief cases, degrees")
    ap.add_argument("--seeds", default="0", help="synthesis seeds, comma-separated")
    ap.add_argument("--gloss", default="1", help="specular weights (btf synth --gloss), comma-separated")
    ap.add_argument("--skew", type=float, default=0.0,
                    help="the scanner's carriage this many degrees off square (btf synth --axis-skew)")
    ap.add_argument("--lamp-angles", default="30",
                    help="the scanner lamp's angles from the normal (btf synth --lamp-angle), degrees, comma-separated")
    ap.add_argument("--ks", default="8", help="the sample's SVD components (btf synth --k), ';'-separated")
    ap.add_argument("--framings", default="lid,fill", help="lid (a lid around the sample), fill (the material "
                    "fills the scan), or both, comma-separated")
    ap.add_argument("--work", default="build/bench_registration")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None, help="also write the table of docs/registration.md here")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    rows, bad = [], []
    print(f"{'case':<32} {'scan':>4} {'method':<14} {'true max':>9} {'true rms':>9} {'residual':>9}  (output texels)")
    framings = [{"lid": False, "fill": True}[f] for f in a.framings.split(",")]
    cases = [(f, r, fill, c, float(d), int(sd), float(g), float(lamp), k)
             for sd in a.seeds.split(",") for d in a.dpis.split(",") for lamp in a.lamp_angles.split(",")
             for k in a.ks.split(";") for g in a.gloss.split(",") for f in a.families.split(",")
             for r in (0.0, a.relief) for fill in framings for c in (False, True)
             if not (fill and c)]  # a scan inside the sample cannot show the carrier around it
    for family, relief, fill, carrier, dpi, seed, gloss, lamp, k in cases:
        row = run_case(work, family, relief, fill, carrier, dpi, seed, a, gloss, lamp, k)
        rows.append(row)
        if not row["accepted"]:
            was = row.get("refused_true_max_texel")
            true = f" (true max {', '.join(f'{v:.2f}' for v in was)} texel)" if was else ""
            print(f"{row['case']:<32} refused{true}"
                  + f": {row['error']}", flush=True)
            continue
        for s in row["scans"]:
            honest = s["residual_texel"] >= 0.5 * s["true_max_texel"]
            if not honest or s["true_max_texel"] > 1.0:
                bad.append((row["case"], s["k"]))
            print(f"{row['case']:<32} {s['k']:>4} {s['method']:<14} {s['true_max_texel']:9.3f} "
                  f"{s['true_rms_texel']:9.3f} {s['residual_texel']:9.3f}"
                  f"{'' if honest else '  residual below half the true error'}", flush=True)
    acc = [s for r in rows if r["accepted"] for s in r["scans"]]
    if acc:
        worst = max(s["true_max_texel"] for s in acc)
        within = sum(s["true_max_texel"] <= 0.25 for s in acc)
        ratio = min(s["residual_texel"] / max(s["true_max_texel"], 1e-9) for s in acc)
        print(f"\n{sum(r['accepted'] for r in rows)}/{len(rows)} cases accepted; {within}/{len(acc)} scans within "
              f"0.25 texel (worst {worst:.3f}); lowest residual / true worst error {ratio:.2f}; "
              f"{len(bad)} scans break a rule")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    if a.markdown:
        Path(a.markdown).write_text(markdown_table(rows))
    return 1 if bad else 0


def markdown_table(rows) -> str:
    """The docs' table: per scan, true worst error / reported residual (texels); a refused case with
    the true error of the same registration accepted anyway; where there is no lid, the lamp's part
    of the error on the sample's own images (in bold where it is the scan's floor)."""
    out = ["| case | 90° scan | 180° scan | 270° scan | the sample's own images: the lamp's part |",
           "|---|---|---|---|---|"]
    for row in rows:
        if row["accepted"]:
            cells = [f"{s['true_max_texel']:.2f} / {s['residual_texel']:.2f}" for s in row["scans"]]
        else:
            was = row.get("refused_true_max_texel") or []
            cells = [f"refused ({v:.2f})" for v in was] or ["refused", "", ""]
        trial = row.get("trial_texel")
        cells.append("" if trial is None else " / ".join(
            "-" if v is None else f"**{v:.2f}**" if floor else f"{v:.2f}" for v, floor in trial))
        out.append(f"| {row['case']} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())
