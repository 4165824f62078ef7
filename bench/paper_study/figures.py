"""Figures of the paper study: cylinder renderings per parameter set next to the reference (one grid
per material, like the paper's figures 3-7), PSNR / SSIM / MS-SSIM / contrast of each rendering
against the reference (``btf evaluate --render``'s metrics), and the error against w_c as an SVG plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from btf_core import colour
from btf_core.evaluate import HIGHPASS_SIGMA, contrast_mask, cylinder_px_per_texel, image_metrics
from btf_core.files import read
from btf_core.imageio import write_image
from btf_core.prepare.pipeline import read_scanset
from btf_core.render import Scene, coverage, preview_exposure, render_btf, render_truth, truth_texel_mapping
from btf_core.synth.truth import load_truth

RENDER_PX = 512  # square renderings; the grid shows a cut-out of the cylinder's front, as the paper does


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import OpenImageIO as oiio
    h, w = img.shape[:2]
    band = 22
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h + band, 3, oiio.FLOAT))
    oiio.ImageBufAlgo.fill(buf, (1.0, 1.0, 1.0))
    buf.set_pixels(oiio.ROI(0, w, band, band + h), np.ascontiguousarray(img, np.float32))
    oiio.ImageBufAlgo.render_text(buf, 4, 16, text, 14, "", (0.0, 0.0, 0.0))
    return np.asarray(buf.get_pixels(oiio.FLOAT)).reshape(h + band, w, 3)


def svg_plot(series: dict, xs, path: Path, *, title: str, ylabel: str) -> None:
    """A small line plot (log axes: 1 + w_c across, the value up) as SVG: no plotting library needed."""
    W, H, m = 560, 320, 50
    series = {k: list(np.log10(np.asarray(v, float))) for k, v in series.items()}
    allv = [v for ys in series.values() for v in ys if np.isfinite(v)]
    lo, hi = min(allv), max(allv)
    lo, hi = lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9)
    lx = np.log10(1 + np.asarray(xs, float))
    X = lambda x: m + (x - lx.min()) / (lx.max() - lx.min()) * (W - 2 * m)  # noqa: E731
    Y = lambda y: H - m - (y - lo) / (hi - lo) * (H - 2 * m)  # noqa: E731
    colours = ["#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02"]
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="11">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{W / 2}" y="18" text-anchor="middle" font-size="13">{title}</text>',
           f'<line x1="{m}" y1="{H - m}" x2="{W - m}" y2="{H - m}" stroke="black"/>',
           f'<line x1="{m}" y1="{m}" x2="{m}" y2="{H - m}" stroke="black"/>',
           f'<text x="{W / 2}" y="{H - 12}" text-anchor="middle">w_c (R = 1, w_s = 1; log scale of 1 + w_c)</text>',
           f'<text x="14" y="{H / 2}" transform="rotate(-90 14 {H / 2})" text-anchor="middle">{ylabel}</text>']
    for x, xv in zip(lx, xs):
        out.append(f'<text x="{X(x):.1f}" y="{H - m + 14}" text-anchor="middle">{xv:g}</text>')
    for t in np.linspace(lo, hi, 5):
        out.append(f'<text x="{m - 4}" y="{Y(t) + 4:.1f}" text-anchor="end">{10 ** t:.2g}</text>')
    for i, (name, ys) in enumerate(series.items()):
        c = colours[i % len(colours)]
        pts = " ".join(f"{X(x):.1f},{Y(y):.1f}" for x, y in zip(lx, ys))
        out.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="2"/>')
        out.append(f'<text x="{W - m + 4}" y="{Y(ys[-1]) + 4:.1f}" fill="{c}">{name}</text>')
    out.append("</svg>")
    path.write_text("\n".join(out))


def plot_wc(base: Path, results: dict, materials, wc_sweep) -> None:
    series = {mat: [results[mat]["ratio_to_oracle"][f"sweep R1 ws1 wc{wc:g}"] for wc in wc_sweep]
              for mat in materials if mat in results}
    svg_plot(series, wc_sweep, base / "error_vs_wc.svg", title="ABRDF RMSE / oracle against w_c (R = 1, w_s = 1)",
             ylabel="RMSE / oracle (log scale)")


def make_figures(base: Path, materials, sets, wc_sweep) -> None:
    results_path = base / "results.json"
    results = json.loads(results_path.read_text())
    for mat in materials:
        folder = base / mat
        sample, ss, truth = read(folder / "sample.btf"), read_scanset(folder / "prepared"), load_truth(folder)
        H, W = ss.shape
        maps = np.load(folder / "index_maps.npz")
        scene = Scene.default_for(W * ss.pitch_mm, H * ss.pitch_mm, size=(RENDER_PX, RENDER_PX))
        mapping, _ = truth_texel_mapping(truth, W, H, ss.record)
        ref = render_truth(truth, scene, texel_to_mm=mapping, width_texels=W, height_texels=H, pitch_mm=ss.pitch_mm)
        scale = preview_exposure(ref, scene)
        from btf_core.extrapolate.compare import tiling_index_map
        panels = [("reference (truth)", ref),
                  ("sample tiled", render_btf(sample.with_index_map(tiling_index_map(sample.width, sample.height, W, H),
                                                                     W, H), scene))]
        for label, _ in sets:
            panels.append((label, render_btf(sample.with_index_map(maps[label.replace(" ", "_")].reshape(-1), W, H),
                                             scene)))
        # the contrast as btf evaluate --render measures it: lit cylinder pixels, 2 texels' Gaussian
        mask = contrast_mask(scene, ref)
        sigma_px = max(1.0, HIGHPASS_SIGMA * cylinder_px_per_texel(scene, ss.pitch_mm))
        metrics = {label: image_metrics(img, ref, scale, mask=mask, highpass_sigma=sigma_px)
                   for label, img in panels[1:]}
        results[mat]["image_metrics"] = metrics
        cov = coverage(scene)[RENDER_PX // 2] >= 1.0
        c0, c1 = int(np.argmax(cov)), int(RENDER_PX - np.argmax(cov[::-1]))
        r0, r1 = RENDER_PX // 2 - (c1 - c0) * 3 // 4, RENDER_PX // 2 + (c1 - c0) * 3 // 4
        tiles = []
        for label, img in panels:
            cut = colour.linear_to_srgb(np.clip(img[r0:r1, c0:c1] * scale, 0, 1))
            text = "truth" if label.startswith("reference") else label.replace("R1 ws1 wc10 ", "")
            tiles.append(_label(cut, text))
        gap = np.ones((tiles[0].shape[0], 6, 3), np.float32)
        grid = np.concatenate(sum([[t, gap] for t in tiles], [])[:-1], axis=1)
        write_image(base / f"grid_{mat}.png", grid, dtype="uint8")
        print(f"{mat}: {base / f'grid_{mat}.png'}", flush=True)
    results_path.write_text(json.dumps(results, indent=1))
    plot_wc(base, results, materials, wc_sweep)
    labels = ["sample tiled"] + [s for s, _ in sets]
    lines = ["| material | " + " | ".join(f"{label} PSNR / SSIM / MS-SSIM / contrast" for label in labels) + " |",
             "|" + "---|" * (len(sets) + 2)]
    for mat in materials:
        im = results[mat]["image_metrics"]
        lines.append(f"| {mat} | " + " | ".join(f"{im[k]['psnr_db']:.1f} / {im[k]['ssim']:.2f} / "
                                               f"{im[k]['ms_ssim']:.3f} / {im[k]['contrast']:.2f}" for k in labels)
                     + " |")
    lines += ["", "MS-SSIM: Wang, Simoncelli & Bovik 2003 (penalises blur and lost contrast); contrast: the "
              "high-passed linear luminance std / the reference's over the lit cylinder (1: the truth's)."]
    (base / "image_metrics.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
