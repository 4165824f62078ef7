"""Beyond the paper, measured: every synthetic family through the whole pipeline from raw scans.

For each material: ``btf synth`` (a Dome I sample of 128^2 texels, 256^2 for the woven cloth, cut
from the scanned piece) and ``btf prepare`` of its four raw 300 dpi scans (both exactly as the paper
study's data stage, whose cache this shares: ``--dir``), cropped to the 512^2 target; then

* ``paper``: ``btf extrapolate`` with the paper's defaults (R = 1, w_s = 1, w_c = 10, differences);
* ``auto``: ``btf extrapolate --auto`` (locate, calibrate, held-out parameters, extrapolate);
* ``auto blend K``: ``btf extrapolate --auto --blend K --blend-sharpen 1`` (the blend unsharpened, as
  before 2026-12-24);
* ``auto blend K sharpened``: ``btf extrapolate --auto --blend K``, its default now: the same blend with
  the fine detail given back at the gain that matches the contrast of its nearest texels' copy
  (:mod:`btf_core.extrapolate.sharpen`);

each evaluated with ``btf_core.evaluate`` (1024 target texels x all 22,801 light-view pairs) as a
ratio to the oracle's linear and log RMSE, beside its contrast (the top view's high-passed luminance
std / the truth's on the central 32^2 texels, ``btf evaluate``'s definition: averaging texels lowers
the error and flattens the texture, so neither figure counts alone), with the sample tiled as a
baseline and the wall time of each extrapolation (library calls, the same code as the command line;
evaluation not included); and the cylinder renderings of each against the truth's (``btf evaluate
--render``'s metrics: PSNR, SSIM, MS-SSIM, contrast). Writes ``docs/beyond_table.md`` (and
``beyond_results.json`` under --dir). Prints figures; never fails on a time.

With ``--variants``, instead: captures the study does not make (other seeds, relief, a 64² sample,
384² targets; :data:`VARIANTS`), each with ``--auto`` and ``--auto --blend 4``, with and without the
appearance term, beside the copy's contrast that ``--auto``'s check read on the overlap: the
self-check against the truth's contrast. Writes ``docs/beyond_variants.md``.

Usage: python bench/bench_beyond.py [--dir build/bench_beyond (the study's build/paper_study shares its data)] [--materials leather,...] [--blend 4]
       [--texels 1024] [--render 256 (0: none)] [--table docs/beyond_table.md]
       python bench/bench_beyond.py --variants [--dir build/bench_beyond_variants] [--table docs/beyond_variants.md]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench" / "paper_study"))

from btf_core.evaluate import baseline_maps, evaluate, rendering_metrics  # noqa: E402
from btf_core.extrapolate.autoparams import auto_extrapolate  # noqa: E402
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate  # noqa: E402
from btf_core.extrapolate.sharpen import choose_gain_for, sharpen_btf  # noqa: E402
from btf_core.files import read  # noqa: E402
from btf_core.prepare.pipeline import read_scanset  # noqa: E402
from btf_core.synth.truth import load_truth  # noqa: E402
from study import MATERIALS, make_data, sample_size  # noqa: E402

#: name: (family, btf synth options), on 384^2 targets from raw 300 dpi scans
VARIANTS = {"leather-relief-seed1": ("leather", {"relief_slope_deg": 40.0, "seed": 1}),
            "wallpaper-seed2-sample64": ("wallpaper", {"seed": 2, "sample_size": (64, 64)}),
            "cloth-seed1-sample128": ("cloth", {"seed": 1, "sample_size": (128, 128)}),
            "fibre-seed1-relief25": ("fibre", {"seed": 1, "relief_slope_deg": 25.0}),
            "wood-seed2": ("wood", {"seed": 2})}
VARIANT_TARGET = 384
GOAL = 1.0  # issue 22: below the copy oracle's log error
CONTRAST_GOAL = (0.95, 1.05)  # ... with the contrast within this of the truth's


def run(folder: Path, blend: int, texels: int, render: int = 256) -> dict:
    btf, ss, truth = read(folder / "sample.btf"), read_scanset(folder / "prepared"), load_truth(folder)
    u, v = truth.target_positions_mm(ss.record)
    methods, times, records = {}, {}, {}
    t0 = time.perf_counter()
    methods["paper"] = extrapolate(btf, ss, ExtrapolationParams()).btf
    times["paper"] = time.perf_counter() - t0
    for name, K, off in (("auto, no appearance", None, True), ("auto", None, False),
                         (f"auto blend {blend}, no appearance", blend, True), (f"auto blend {blend}", blend, False)):
        t0 = time.perf_counter()
        # the blend as it was (no sharpening); its sharpened form, --auto --blend's default, below.
        # "no appearance": the search without the learned appearance term (as before 2026-12-25)
        given = {**({"blend_sharpen": 1.0} if K else {}), **({"appearance_weight": 0.0} if off else {})}
        res = auto_extrapolate(btf, ss, ExtrapolationParams(**given), blend=K)
        times[name] = time.perf_counter() - t0
        if not (K and off):
            methods[name] = res.btf  # the unsharpened blend without the term: in the table before
        if K:
            t1 = time.perf_counter()
            gain, srec = choose_gain_for(btf, res)
            sharp = f"auto blend {blend} sharpened" + (", no appearance" if off else "")
            methods[sharp] = sharpen_btf(res.btf, gain)
            times[sharp] = times[name] + time.perf_counter() - t1
            records[sharp] = {"gain": gain, "contrast_ratio_by_gain": srec["contrast_ratio_by_gain"]}
        a = res.record["auto"]
        records[name] = {"chosen": a.get("chosen"), "held_out_log_rmse": a.get("held_out_log_rmse"),
                         "appearance": a.get("appearance"),
                         "paper_held_out_log_rmse": a.get("paper_defaults_held_out_log_rmse"),
                         "fallback": a["fallback"], "timing_s": a["timing_s"],
                         "location": {k: a["location"].get(k) for k in ("found", "score", "margin", "rotation_deg")},
                         "calibration": None if "calibration" not in res.record else {
                             "blur_sigma": res.record["calibration"]["blur"]["sigma_texels"],
                             "colour_model": res.record["calibration"]["colour"]["model"],
                             "colour_held_out_rmse": {m: r["held_out_rmse"] for m, r in
                                                      res.record["calibration"]["colour"]["residuals"]["models"].items()},
                             "descriptor_model": {k: d["model"] for k, d in
                                                  res.record["calibration"]["descriptors"].items()}}}
    H, W = u.shape
    tiled = baseline_maps(btf, W, H)["tiled"]
    t0 = time.perf_counter()
    r = evaluate(btf, {**methods, "tiled": tiled}, truth, u, v, n_texels=texels)
    out = {"ratio_to_oracle": r["ratio_to_oracle"], "log_ratio_to_oracle": r["log_ratio_to_oracle"],
           "oracle": r["oracle"], "methods": r["methods"], "contrast": r["contrast"], "time_s": times,
           "auto": records, "evaluate_s": time.perf_counter() - t0, "sample_size": sample_size(folder.name)}
    if render:
        t0 = time.perf_counter()
        settings = {}
        out["rendering"] = rendering_metrics({**methods, "tiled": btf.with_index_map(tiled, W, H)}, truth, u, v,
                                             btf.pitch_mm, size=(render, render), settings=settings)
        out["rendering_settings"] = settings
        out["render_s"] = time.perf_counter() - t0
    return out


def make_variant(folder: Path, material: str, options: dict) -> None:
    """A variant capture: btf synth with ``options`` and btf prepare of its raw scans, cropped to
    :data:`VARIANT_TARGET`^2 (as the study's data stage)."""
    from btf_core.prepare.pipeline import ScanSet, prepare_scans, write_scanset
    from btf_core.prepare.scans import load_scan
    from btf_core.synth.generate import SynthOptions, synthesize
    from study import SCAN_NAMES
    if (folder / "prepared" / "scanset.json").exists():
        return
    n = VARIANT_TARGET
    synthesize(material, folder, SynthOptions(**{"size": (n + 24, n + 24), "dpi": 300.0, "supersample": 1,
                                                 "lamp_samples": 4, **options}), log=lambda *a: None)
    scans = [load_scan(folder / name) for name in SCAN_NAMES]
    cc, _, _ = load_scan(folder / "colorchecker.tif", 1.0)
    ss = prepare_scans([a[0] for a in scans], [a[1] for a in scans], read(folder / "sample.btf").pitch_mm,
                       colorchecker=cc)
    n = min(n, *ss.shape)
    write_scanset(ScanSet([im[:n, :n] for im in ss.images], ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm,
                          dict(ss.record, size_texels=[n, n])), folder / "prepared")


def run_variant(folder: Path, blend: int, texels: int) -> dict:
    """Copy and blend with and without the appearance term: log ratio, contrast, the weight taken and
    the copy contrast its check read on the overlap (plain search and the weight taken)."""
    btf, ss, truth = read(folder / "sample.btf"), read_scanset(folder / "prepared"), load_truth(folder)
    u, v = truth.target_positions_mm(ss.record)
    methods, checks = {}, {}
    for name, K, off in (("copy, no appearance", None, True), ("copy", None, False),
                         ("blend, no appearance", blend, True), ("blend", blend, False)):
        res = auto_extrapolate(btf, ss, ExtrapolationParams(**({"appearance_weight": 0.0} if off else {})), blend=K)
        methods[name] = res.btf
        if not off:
            a = res.record["auto"].get("appearance") or {}
            sc = a.get("scores_by_weight", {})
            wt = a.get("weight", 0.0)
            checks[name] = {"weight": wt, "overlap_contrast_plain": sc.get("0", {}).get("copy_contrast"),
                            "overlap_contrast_taken": sc.get(f"{wt:g}", {}).get("copy_contrast"),
                            "overlap_contrast_by_weight": {k: x.get("copy_contrast") for k, x in sc.items()}}
    r = evaluate(btf, methods, truth, u, v, n_texels=texels)
    return {"log_ratio_to_oracle": r["log_ratio_to_oracle"], "ratio_to_oracle": r["ratio_to_oracle"],
            "contrast": {n: r["methods"][n]["contrast"] for n in methods}, "checks": checks,
            "sample_size": [btf.width, btf.height], "target": list(ss.shape)}


def variants_table(results: dict) -> str:
    lines = ["# The appearance term on captures the bench does not make", "",
             "`python bench/bench_beyond.py --variants` (`VARIANTS`: 384² targets from raw 300 dpi scans).", "",
             "| capture | copy: log ratio / contrast, without → with the term (weight) | overlap check of the copy: "
             "without → with | blend 4 (sharpened): without → with (weight) | overlap check: without → with |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        cells = []
        for m in ("copy", "blend"):
            lr, c, ch = r["log_ratio_to_oracle"], r["contrast"], r["checks"][m]
            cells.append(f"{lr[m + ', no appearance']:.3f} / {c[m + ', no appearance']:.3f} → {lr[m]:.3f} / "
                         f"{c[m]:.3f} ({ch['weight']:g})")
            a, b = ch["overlap_contrast_plain"], ch["overlap_contrast_taken"]
            cells.append("-" if a is None else f"{a:.3f} → {b:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Contrast: the top view's high-passed luminance std over the truth's (`btf evaluate`, central "
              "32² window); the overlap check: the same for the copy of a held-out block of the overlap "
              "(`auto.appearance.scores_by_weight`), which `--auto` requires to be no lower with the term "
              "than without. Weight 0: the term not taken (then both columns are the same run)."]
    return "\n".join(lines) + "\n"


def _get(d: dict, *keys, fmt: str = ".2f") -> str:
    """``d[k0][k1]...`` formatted, or "-" where an older results file lacks it."""
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return "-"
        d = d[k]
    return format(d, fmt)


def table(results: dict, blend: int) -> str:
    names = ["paper", "auto, no appearance", "auto", f"auto blend {blend}",
             f"auto blend {blend} sharpened, no appearance", f"auto blend {blend} sharpened"]
    cols = names + ["tiled"]
    lines = ["| material | oracle RMSE / log RMSE / contrast | "
             + " | ".join(f"{n}: ratio / log ratio / contrast" for n in cols)
             + " | time (s): " + " / ".join(names) + " |",
             "|" + "---|" * (len(cols) + 3)]
    for mat, r in results.items():
        def log_cell(x):
            return f"**{x:.2f}**" if x < GOAL else f"{x:.2f}"

        def contrast_cell(n):
            c = r.get("methods", {}).get(n, {}).get("contrast")
            return "-" if c is None else (f"**{c:.2f}**" if CONTRAST_GOAL[0] <= c <= CONTRAST_GOAL[1] else f"{c:.2f}")
        cells = [f"{_get(r, 'ratio_to_oracle', n)} / "
                 + (log_cell(r['log_ratio_to_oracle'][n]) if n in r["log_ratio_to_oracle"] else "-")
                 + f" / {contrast_cell(n)}" for n in cols]
        lines.append(f"| {mat} ({r['sample_size']}^2 sample) | {r['oracle']['rmse']:.4f} / "
                     f"{r['oracle']['log_rmse']:.3f} / {_get(r, 'oracle', 'contrast')} | " + " | ".join(cells) + " | "
                     + " / ".join(f"{r['time_s'][n]:.1f}" for n in names) + " |")
    lines += ["", f"In bold: log ratios below the copy oracle's ({GOAL:g}) and contrasts within {CONTRAST_GOAL[0]:g}-"
              f"{CONTRAST_GOAL[1]:g} of the truth's, issue 22's goal. Contrast: the top view's high-passed "
              "luminance std / the truth's (`btf evaluate`; 1: the truth's, below: flatter). \"no appearance\": "
              "`--appearance-weight 0`, the search without the learned term.", "",
              "| material (cylinder rendering) | "
              + " | ".join(f"{n}: PSNR / SSIM / MS-SSIM / contrast" for n in cols) + " |",
              "|" + "---|" * (len(cols) + 1)]
    for mat, r in results.items():
        ren = r.get("rendering", {})
        lines.append(f"| {mat} | " + " | ".join(
            f"{_get(ren, n, 'psnr_db', fmt='.1f')} / {_get(ren, n, 'ssim', fmt='.3f')} / "
            f"{_get(ren, n, 'ms_ssim', fmt='.3f')} / {_get(ren, n, 'contrast')}" for n in cols) + " |")
    lines += ["",
              "| material | found (NCC, turn) | blur (texels) | colour model (held-out RMSE; paper's ratio) | "
              "descriptor calibration | auto: chosen (held-out log RMSE; paper's defaults) | auto blend: chosen |",
              "|---|---|---|---|---|---|---|"]
    for mat, r in results.items():
        a, b = r["auto"]["auto"], r["auto"][f"auto blend {blend}"]
        if a["fallback"]:
            lines.append(f"| {mat} | not found | - | - | - | paper's defaults | paper's defaults |")
            continue
        c, loc, cal = a["chosen"], a["location"], a["calibration"]
        cb = b["chosen"]
        lines.append(
            f"| {mat} | yes ({loc['score']:.2f}, {loc['rotation_deg']:.2f} deg) | {cal['blur_sigma']:g} | "
            f"{cal['colour_model']} ({cal['colour_held_out_rmse'][cal['colour_model']]:.4f}; "
            f"{cal['colour_held_out_rmse']['paper']:.4f}) | {cal['descriptor_model'][c['descriptor']]} | "
            f"R {c['R']}, ws {c['ws']:g}, wc {c['wc']:g}, {c['descriptor']}, appearance "
            f"{c.get('appearance_weight', 0):g} ({a['held_out_log_rmse']:.4f}; "
            f"{a['paper_held_out_log_rmse']:.4f}) | R {cb['R']}, ws {cb['ws']:g}, wc {cb['wc']:g}, "
            f"{cb['descriptor']}, K {cb['blend']}, bandwidth {cb['blend_bandwidth']:g}"
            + f", appearance {cb.get('appearance_weight', 0):g}"
            + (f", sharpen {r['auto'][f'auto blend {blend} sharpened']['gain']:g}"
               if f"auto blend {blend} sharpened" in r["auto"] else "") + " |")
    lines += ["", "| material | auto: locate / calibrate / choose / extrapolate (s) | auto blend: the same (s) |",
              "|---|---|---|"]
    for mat, r in results.items():
        cells = [" / ".join(f"{r['auto'][n]['timing_s'].get(k, 0):.1f}"
                            for k in ("locate_s", "calibrate_s", "choose_s", "extrapolate_s"))
                 for n in ("auto", f"auto blend {blend}")]
        lines.append(f"| {mat} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dir", default="build/bench_beyond")
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--blend", type=int, default=4)
    ap.add_argument("--texels", type=int, default=1024)
    ap.add_argument("--render", type=int, default=256, help="cylinder renderings of N x N px (0: none)")
    ap.add_argument("--table", default=None, help="default: docs/beyond_table.md (docs/beyond_variants.md)")
    ap.add_argument("--variants", action="store_true", help="the variant captures instead (VARIANTS)")
    args = ap.parse_args()
    if args.variants:
        base = Path(args.dir if args.dir != "build/bench_beyond" else "build/bench_beyond_variants")
        results = {}
        for name, (material, options) in VARIANTS.items():
            make_variant(base / name, material, options)
            results[name] = run_variant(base / name, args.blend, args.texels)
            print(name, json.dumps({k: results[name][k] for k in ("log_ratio_to_oracle", "contrast", "checks")}),
                  flush=True)
        base.mkdir(parents=True, exist_ok=True)
        (base / "variants_results.json").write_text(json.dumps(results, indent=1))
        text = variants_table(results)
        Path(args.table or ROOT / "docs" / "beyond_variants.md").write_text(text)
        print(text)
        return
    args.table = args.table or str(ROOT / "docs" / "beyond_table.md")
    base = Path(args.dir)
    path = base / "beyond_results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    for m in args.materials.split(","):
        t0 = time.perf_counter()
        make_data(base / m, m)
        t_data = time.perf_counter() - t0
        results[m] = run(base / m, args.blend, args.texels, args.render)
        results[m]["data_s"] = t_data
        base.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=1))
        r = results[m]
        print(f"{m}: " + "; ".join(f"{n} {r['ratio_to_oracle'][n]:.2f} / log {r['log_ratio_to_oracle'][n]:.2f} "
                                   f"/ contrast {r['methods'][n]['contrast']:.2f} ({r['time_s'][n]:.1f} s)"
                                   for n in r["time_s"] if n in r["methods"])
              + f"  [data {t_data:.0f} s, evaluation {r['evaluate_s']:.0f} s, renderings {r.get('render_s', 0):.0f} s]",
              flush=True)
    results = {m: results[m] for m in MATERIALS if m in results}
    text = table(results, args.blend)
    Path(args.table).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
