"""``btf extrapolate --tileable``, measured: the seams of a repeat, the interior, and the fitted maps.

For each synthetic family, the paper study's data (a Dome I sample of 128^2 texels, 256^2 for the
woven cloth; four raw 300 dpi scans prepared and cropped to a 512^2 target; cache shared with
bench/paper_study: ``--dir``), extrapolated with the paper's defaults (and ``--blend 4``), without and
with ``--tileable`` (overlap: the default, an eighth of the side). Figures:

* **wrap**: the mean squared step across the right/left (bottom/top) edge of the top view under the
  four scanner-like lights, over the mean step between neighbouring columns (rows) inside
  (:func:`btf_core.extrapolate.tiling.wrap_ratio`; 1.0: the edges join like any neighbours; one pair
  of edges is one sample of a spread, so its rank among the inside's steps is given too);
* **seams**: every step of a 3 x 3 repeat between texels that were not neighbours in the extrapolation
  (along the cuts and across the edges), over the steps between those that were
  (:func:`btf_core.extrapolate.tiling.seam_ratio`), tile and plain (the plain output's seams are its
  edges); pairs that a bent seam made diagonal neighbours (or one texel apart along the seam) are
  counted apart, as **bent**, with their share of all the repeat's pairs, and the largest shift and
  slope of the bend per axis;
* **interior**: the log RMSE against the ground truth (1024 texels x all pairs, as a ratio to the
  oracle's) and the contrast (standard deviation of the high-passed top view) of the interior, tile
  and plain, which are the same texels; and the contrast of the whole tile against the whole plain
  output;
* **maps**: the wrap ratios of every fitted map of the tile (a quick fit: 128 pairs, 6 iterations,
  no sheen; the seam is about which texels, not about the fit's accuracy).

Writes docs/tiling_table.md, docs/tiling.png (the leather's top view repeated 3 x 3, plain beside
tileable) and docs/tiling_wood.png (the wood's). Prints figures; never fails on a number.

Usage: python bench/bench_tiling.py [--dir build/paper_study] [--materials leather,...] [--texels 1024]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench" / "paper_study"))

from btf_core.colour import linear_to_srgb  # noqa: E402
from btf_core.evaluate import evaluate  # noqa: E402
from btf_core.extrapolate import tiling as tl  # noqa: E402
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate  # noqa: E402
from btf_core.files import read  # noqa: E402
from btf_core.fit.fit import FitOptions, fit_btf  # noqa: E402
from btf_core.imageio import write_image  # noqa: E402
from btf_core.prepare.pipeline import read_scanset  # noqa: E402
from btf_core.synth.truth import load_truth  # noqa: E402
from study import MATERIALS, make_data  # noqa: E402

HIGHPASS_TEXELS = 4.0
#: the materials whose 3 x 3 repeat is drawn (plain beside tileable): the leather, and the wood whose
#: rings the seam bends into each other
PICTURES = ("leather", "wood")
QUICK_FIT = FitOptions(pairs=128, holdout=64, iterations=6, sheen="off")


def top_view(btf, lights, view) -> np.ndarray:
    """(H, W, 3 x lights) linear top view under ``lights``."""
    return np.concatenate([np.asarray(btf.decode_image(li, view), np.float64) for li in lights], axis=2)


def contrast(img) -> float:
    lum = img.reshape(*img.shape[:2], -1, 3).mean(axis=(2, 3))
    return float(np.std(lum - ndimage.gaussian_filter(lum, HIGHPASS_TEXELS, mode="wrap")))


def run(folder: Path, texels: int, picture: Path | None) -> dict:
    btf, ss, truth = read(folder / "sample.btf"), read_scanset(folder / "prepared"), load_truth(folder)
    u, v = truth.target_positions_mm(ss.record)
    out = {}
    for label, kw in (("paper", {}), ("blend 4", {"blend": 4})):
        plain = extrapolate(btf, ss, ExtrapolationParams(**kw))
        t0 = time.perf_counter()
        tile = extrapolate(btf, ss, ExtrapolationParams(**kw, tileable=True))
        t_tile = time.perf_counter() - t0
        rec = tile.record["tiling"]
        x0, y0, x1, y1 = tl.interior(rec)
        H, W = plain.index_map.shape
        lights, view = tile.record["matching_lights"]["lights"], tile.record["matching_lights"]["view"]
        img_p, img_t = top_view(plain.btf, lights, view), top_view(tile.btf, lights, view)
        # the same texels, by construction (decoded, blended rows may differ in the last bits: BLAS blocks
        # by position)
        assert np.allclose(img_t[y0:y1, x0:x1], img_p[y0:y1, x0:x1], rtol=1e-5, atol=1e-7)
        # the engine's features, in the space it kept: the sample's texels through the map, or the blend's own
        space = rec["features"]["chosen"]
        matching = (lights, view)
        copies = plain.btf.index_map is not None
        feat = tl.feature_function(btf if copies else plain.btf,
                                   np.asarray(plain.btf.index_map).reshape(-1) if copies else None, space, matching)
        plan = tl.tile_plan(feat, tl.requested_overlap(rec), width=W, height=H, seed=0)
        inner = {"tile": tile.btf.crop(x0, y0, x1 - x0, y1 - y0), "plain": plain.btf.crop(x0, y0, x1 - x0, y1 - y0)}
        ev = evaluate(btf, inner, truth, u[y0:y1, x0:x1], v[y0:y1, x0:x1], n_texels=texels)
        row = {"overlap_texels": rec["overlap_texels"], "size": rec["size_texels"],
               "tiling_s": tile.record["timing_s"].get("tiling_s"), "extrapolate_tileable_s": round(t_tile, 2),
               "wrap_plain": tl.wrap_ratio(img_p), "wrap_tile": tl.wrap_ratio(img_t),
               "seams": tl.seam_ratio(img_t, plan.source, W), "seams_reported": rec["seams"],
               "seams_plain": tl.seam_ratio(img_p, np.arange(H * W).reshape(H, W), W),
               "interior_log_ratio": {k: ev["log_ratio_to_oracle"][k] for k in inner},
               "interior_contrast": {"tile": contrast(img_t[y0:y1, x0:x1]), "plain": contrast(img_p[y0:y1, x0:x1])},
               "contrast": {"tile": contrast(img_t), "plain": contrast(img_p)},
               "cut_cost": rec["cut_cost"], "warp": rec.get("warp") or {}, "features": rec["features"]}
        # what btf extrapolate reports is this measurement (the record's), not the cut's own estimate
        assert all(np.isclose(rec["seams"][k], row["seams"][k], rtol=1e-6) for k in ("columns", "rows", "ratio"))
        if label == "paper":
            t0 = time.perf_counter()
            fr = fit_btf(tile.btf, QUICK_FIT)
            maps = {"basecolor": fr.base_color, "normal": fr.normal, "roughness": fr.roughness,
                    "specular": fr.specular, "height": fr.height_mm, "ao": fr.ao}
            row["maps"] = {k: {**tl.wrap_ratio(m), "seams": tl.seam_ratio(m, plan.source, W)["ratio"]}
                           for k, m in maps.items()}
            row["fit_s"] = round(time.perf_counter() - t0, 1)
            if picture is not None:
                write_picture(picture, img_p[..., :3], img_t[..., :3])
        out[label] = row
        print(f"{folder.name} {label}: {json.dumps(row)}", flush=True)
    return out


def write_picture(path: Path, plain, tile, scale: int = 1):
    """The top view under one light repeated 3 x 3: plain (left) and tileable (right), sRGB."""
    def three(a):
        a = a / np.percentile(a, 99.5)
        return np.tile(a, (3, 3, 1))
    p, t = three(plain), three(tile)
    h = max(p.shape[0], t.shape[0])
    gap = np.ones((h, 24, 3))
    pad = lambda a: np.pad(a, ((0, h - a.shape[0]), (0, 0), (0, 0)), constant_values=1.0)  # noqa: E731
    img = np.concatenate([pad(p), gap, pad(t)], axis=1)
    img = linear_to_srgb(np.clip(img, 0, 1))
    img = img[::2, ::2] if img.shape[1] > 2400 else img  # a picture for the docs, not a measurement
    write_image(path, img, dtype="uint8")


def table(results: dict) -> str:
    f2 = lambda x: f"{x:.2f}"  # noqa: E731
    lines = ["| material | method | seams plain | seams tileable (cols / rows) | the cut's own estimate (cols / rows) | "
             "bent: step (share of pairs) | bend: max shift, slope (axis) | wrap tileable cols / rows (rank) | "
             "interior log RMSE / oracle: tile (plain) | contrast tile / plain | features kept (what each showed) | "
             "tiling s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for mat, rows in results.items():
        for label, r in rows.items():
            sp, st, wt = r["seams_plain"], r["seams"], r["wrap_tile"]
            n_pairs = 2 * r["size"][0] * r["size"][1]
            bent = (f"{f2(st['bent_ratio'])} ({100 * st['bent_pairs'] / n_pairs:.1f} %)"
                    if st.get("bent_pairs") else "none")
            ft = r["features"]
            feats = f"{ft['chosen']} (" + " / ".join(f"{k} {f2(v['seam_figure'])}" for k, v in ft["tried"].items()) + ")"
            bend = ", ".join(f"{w['max_shift_texels']}, {w['max_slope']:.2f} ({axis})"
                             for axis, w in (r.get("warp") or {}).items()) or "straight"
            lines.append(f"| {mat} | {label} | {f2(sp['ratio'])} | {f2(st['ratio'])} ({f2(st['columns'])} / "
                         f"{f2(st['rows'])}) | {f2(r['cut_cost']['seam_step_ratio_x'])} / "
                         f"{f2(r['cut_cost']['seam_step_ratio_y'])} | {bent} | {bend} | {f2(wt['columns'])} / {f2(wt['rows'])} "
                         f"({f2(wt['columns_rank'])}, "
                         f"{f2(wt['rows_rank'])}) | {f2(r['interior_log_ratio']['tile'])} "
                         f"({f2(r['interior_log_ratio']['plain'])}) | "
                         f"{r['contrast']['tile'] / r['contrast']['plain']:.3f} | {feats} | {r['tiling_s']:.2f} |")
    keys = ("basecolor", "normal", "roughness", "specular", "height", "ao")
    lines += ["", "Fitted maps of the tile (paper's defaults; a quick fit), seams ratio (wrap columns / rows):", "",
              "| material | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for mat, rows in results.items():
        m = rows["paper"]["maps"]
        lines.append(f"| {mat} | " + " | ".join(f"{f2(m[k]['seams'])} ({f2(m[k]['columns'])} / {f2(m[k]['rows'])})"
                                                for k in keys) + " |")
    lines += ["", "Seams: cut pairs only (bent pairs apart, their share of all the repeat's neighbour pairs), on the "
              "top view under the four matching lights; `btf extrapolate --tileable` reports these (the record's "
              "`tiling.seams`). The cut's own estimate compares the texels' features in the space kept "
              "(`tiling.cut_cost`), which the tool reported before; features: the cuts are planned with the log top "
              "view (log) and the square root of the top view under the matching lights (sqrt), and the tile whose "
              "repeat shows the smaller mean step over its seam and bent pairs is kept (`tiling.features`); "
              "wrap: one pair of edges, a sample of the spread inside (rank), and on the wood the rings run along "
              "its rows, so one row step can be the largest. Measured on a 2-core machine; tiling s: the wall "
              "time of the tile's planning."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", default=str(ROOT / "build" / "paper_study"))
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--texels", type=int, default=1024)
    ap.add_argument("--table", default=str(ROOT / "docs" / "tiling_table.md"))
    ap.add_argument("--picture", default=str(ROOT / "docs" / "tiling.png"))
    ap.add_argument("--table-from", help="write the table from this tiling_results.json, measure nothing")
    a = ap.parse_args(argv)
    if a.table_from:
        Path(a.table).write_text(table(json.loads(Path(a.table_from).read_text())))
        return 0
    results = {}
    for mat in a.materials.split(","):
        folder = Path(a.dir) / mat
        make_data(folder, mat)
        picture = Path(a.picture) if a.picture and mat != "leather" else None
        if picture is not None:  # docs/tiling.png for the leather, docs/tiling_wood.png and so on
            picture = picture.with_name(f"{picture.stem}_{mat}{picture.suffix}")
        results[mat] = run(folder, a.texels, Path(a.picture) if mat == "leather" and a.picture else
                           picture if mat in PICTURES else None)
    Path(a.dir, "tiling_results.json").write_text(json.dumps(results, indent=1))
    if a.table:
        Path(a.table).write_text(table(results))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
