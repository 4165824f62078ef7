"""How close Blender gets to the BTF: PSNR / SSIM of Cycles renders against the core's reference render.

For every synthetic material family (``btf synth``): a Dome I sample BTF, its fitted texture set
(the real ``btf fit``: ``btf_core.fit``), and the reference renderer's cylinder image of the BTF
(``btf_core.render.render_btf``). Then, in Blender (the ``bpy`` module), the same scene
(``blender_addon.scene.create_cylinder_scene``) rendered twice with Cycles on the CPU:

* **OSL preview** (``blender_addon.preview``): the BTF itself, evaluated exactly in OSL;
* **fitted material** (``blender_addon.material``): the Principled BSDF of the texture set.

Both are compared with the reference as the previews show them (``btf_core.evaluate.image_metrics``:
the reference's preview exposure, clipped, sRGB; pixel centres sampled in both renderers). A second
table compares the fitted material and the BTF's rendering with the synthetic truth itself
(``btf_core.render.render_truth``), and the fitted material with the BTF rendered with
``beyond="clamp"`` (the renderer's default until 2026-12: the ring's value held past the outermost
light ring), so that what the reference's own error hides is in sight. Prints the tables, writes
them to ``docs/fidelity_table.md`` and the figure ``docs/fidelity.png`` (per material: reference |
OSL preview | fitted material).

Usage (needs bpy; run from the core venv it re-runs itself in ``.venv-blender50``)::

    .venv-blender50/bin/python bench/bench_fidelity.py [--materials leather,cloth] [--sample 32]
        [--size 192x192] [--work build/bench_fidelity] [--no-docs]

Synthetic data and fits are cached in ``--work`` (delete it to redo them).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MATERIALS = ("leather", "wallpaper", "wood", "cloth", "fibre")


def _reexec_with_bpy() -> int:
    for v in ("50", "42"):
        py = ROOT / f".venv-blender{v}" / "bin" / "python"
        if py.is_file():
            return subprocess.call([str(py), str(Path(__file__).resolve()), *sys.argv[1:]])
    print("bench_fidelity: needs the bpy module (make setup-blender); skipped")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--materials", default=",".join(MATERIALS))
    p.add_argument("--sample", type=int, default=32, help="sample BTF size in texels (square, default 32)")
    p.add_argument("--k", default="16,8,8", help="SVD components per channel (default 16,8,8)")
    p.add_argument("--size", default="192x192", help="render size WxH (default 192x192)")
    p.add_argument("--work", default=str(ROOT / "build" / "bench_fidelity"))
    p.add_argument("--no-docs", action="store_true", help="do not write docs/fidelity*")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import bpy
    import numpy as np

    from blender_addon import material as bmat
    from blender_addon import preview as bprev
    from blender_addon import scene as bscene
    from btf_core.colour import linear_to_srgb
    from btf_core.evaluate import image_metrics
    from btf_core.files import read
    from btf_core.fit.fit import FitOptions, fit_btf
    from btf_core.fit.textureset import write_texture_set
    from btf_core.imageio import write_image
    from btf_core.osl_export import export_osl
    from btf_core.render import Scene, preview_exposure, render_btf, render_truth
    from btf_core.synth.truth import load_truth
    from btf_core.synth.generate import SynthOptions, synthesize

    W, H = (int(x) for x in args.size.lower().split("x"))
    ks = tuple(int(x) for x in args.k.split(","))
    work = Path(args.work)
    rows, panels = [], []
    print(f"Blender {bpy.app.version_string}, Cycles CPU; sample {args.sample}^2 texels (Dome I, k = {ks}), "
          f"renders {W} x {H}, pixel centres, 1 sample")
    for m in args.materials.split(","):
        d = work / m
        t0 = time.perf_counter()
        if not (d / "sample.btf").is_file():
            synthesize(m, d, SynthOptions(size=(args.sample, args.sample), sample_size=(args.sample, args.sample),
                                          k=ks, dpi=100.0, supersample=1, lamp_samples=2), log=lambda *a: None)
        t_synth = time.perf_counter() - t0
        btf = read(d / "sample.btf")
        tj = d / "fit" / f"{m}_textureset.json"
        t0 = time.perf_counter()
        if not tj.is_file():
            res = fit_btf(btf, FitOptions(), path=d / "sample.btf")
            write_texture_set(res, d / "fit", m, source=d / "sample.btf")
        t_fit = time.perf_counter() - t0
        fit_rec = json.loads(tj.read_text())
        params = Scene.default_for(btf.width * btf.pitch_mm, btf.height * btf.pitch_mm, size=(W, H))
        t0 = time.perf_counter()
        ref = render_btf(btf, params)
        t_ref = time.perf_counter() - t0
        exposure = preview_exposure(ref, params)

        bpy.ops.wm.read_factory_settings(use_empty=True)
        export = export_osl(btf, d / "osl", m)
        s = bscene.create_cylinder_scene(params, bprev.build_preview_material(export))
        t0 = time.perf_counter()
        osl = bscene.render(s, d / "osl.exr")
        t_osl = time.perf_counter() - t0

        bpy.ops.wm.read_factory_settings(use_empty=True)
        s = bscene.create_cylinder_scene(params, bmat.build_material(tj, displacement=False))
        t0 = time.perf_counter()
        fitted = bscene.render(s, d / "fitted.exr")
        t_fitted = time.perf_counter() - t0

        mo = image_metrics(osl, ref, exposure)
        mf = image_metrics(fitted, ref, exposure)
        # the same against the synthetic truth itself, and against the BTF rendered with the value
        # (cosine of the ring included) clamped beyond the outermost light ring, as before 2026-12
        ref_clamp = render_btf(btf, params, beyond="clamp")
        truth = render_truth(load_truth(d), params)
        psnr = lambda a, b: image_metrics(a, b, exposure)["psnr_db"]  # noqa: E731
        vs = {"fit_vs_clamp": psnr(fitted, ref_clamp), "fit_vs_truth": psnr(fitted, truth),
              "btf_vs_truth": psnr(ref, truth), "btf_clamp_vs_truth": psnr(ref_clamp, truth)}
        hold = fit_rec.get("fit", {}).get("holdout", {})
        row = {"material": m, "osl_psnr": mo["psnr_db"], "osl_ssim": mo["ssim"], "fit_psnr": mf["psnr_db"],
               "fit_ssim": mf["ssim"], "fit_log_rmse": hold.get("log_rmse"), "t_ref": t_ref, "t_osl": t_osl,
               "t_fitted": t_fitted, "t_fit": t_fit, "t_synth": t_synth,
               "sheen": "sheen" in fit_rec.get("maps", {}), **vs}
        rows.append(row)
        print(f"{m:10s} OSL preview {mo['psnr_db']:6.1f} dB SSIM {mo['ssim']:.4f} | fitted {mf['psnr_db']:5.1f} dB "
              f"SSIM {mf['ssim']:.4f} | renders: reference {t_ref:.1f} s, OSL {t_osl:.1f} s, fitted {t_fitted:.2f} s",
              flush=True)
        panels.append([linear_to_srgb(np.clip(x * exposure, 0, 1)) for x in (ref, osl, fitted)])

    head = ("| material | OSL preview PSNR | OSL SSIM | fitted PSNR | fitted SSIM | fit held-out log RMSE | sheen | "
            "render: reference (numpy) | OSL (Cycles) | fitted (Cycles) |\n|---|---|---|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['material']} | {r['osl_psnr']:.1f} dB | {r['osl_ssim']:.4f} | {r['fit_psnr']:.1f} dB | "
        f"{r['fit_ssim']:.4f} | {r['fit_log_rmse'] if r['fit_log_rmse'] is None else format(r['fit_log_rmse'], '.3f')}"
        f" | {'yes' if r['sheen'] else 'no'} | {r['t_ref']:.1f} s | {r['t_osl']:.1f} s | {r['t_fitted']:.2f} s |\n"
        for r in rows)
    note = (f"\nBlender {bpy.app.version_string} (bpy module), Cycles CPU, one sample at each pixel centre; "
            f"{W} x {H} px; synthetic {args.sample}^2-texel Dome I sample BTFs (k = {ks}); the fitted materials "
            "are `btf fit` with its defaults, rendered without displacement (same geometry as the reference). "
            "PSNR and SSIM as `btf evaluate --render` computes them (the reference's preview exposure, "
            "clipped, sRGB). Measured with `bench/bench_fidelity.py` on a 2-core machine.\n")
    head2 = ("\n| material | fitted vs BTF | fitted vs truth | BTF vs truth | fitted vs BTF, value clamped | "
             "BTF, value clamped, vs truth |\n|---|---|---|---|---|---|\n")
    body2 = "".join(f"| {r['material']} | {r['fit_psnr']:.1f} dB | {r['fit_vs_truth']:.1f} dB | "
                    f"{r['btf_vs_truth']:.1f} dB | {r['fit_vs_clamp']:.1f} dB | {r['btf_clamp_vs_truth']:.1f} dB |\n"
                    for r in rows)
    note2 = ("\nThe same renders against the synthetic truth (`render_truth`: the material itself, "
             "self-shadowing and parallax included), and against the BTF rendered with `beyond=\"clamp\"`, "
             "the renderer's default before: past the outermost sampled light ring (75 deg) a BTF holds no "
             "data, and the clamp kept the ring's value, its cosine included, up to the horizon, a bright "
             "band at the terminator where the truth and the Principled BSDF fall to 0 with the cosine. "
             "The default (`beyond=\"cosine\"`, the OSL preview too) keeps the ring's BRDF and follows "
             "the light's cosine.\n")
    print()
    print(head + body + note + head2 + body2 + note2)
    if not args.no_docs and rows:
        docs = ROOT / "docs"
        (docs / "fidelity_table.md").write_text(head + body + note + head2 + body2 + note2)
        gap = 4
        strip = [np.concatenate([a, np.ones((H, gap, 3)), b, np.ones((H, gap, 3)), c], axis=1) for a, b, c in panels]
        fig = np.concatenate(sum(([x, np.ones((gap, x.shape[1], 3))] for x in strip), [])[:-1], axis=0)
        fig = _label(fig, [r["material"] for r in rows], ["reference (BTF, numpy)", "OSL preview (Cycles)",
                                                          "fitted Principled (Cycles)"], W, H, gap)
        write_image(docs / "fidelity.png", fig, dtype="uint8")
        print(f"wrote {docs / 'fidelity_table.md'} and {docs / 'fidelity.png'}")
    return 0


def _label(fig, row_names, col_names, W, H, gap):
    """Column titles above and row names on the left, if Pillow is there (else the bare grid)."""
    import numpy as np
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        return fig
    top, left = 18, 70
    img = Image.new("RGB", (fig.shape[1] + left, fig.shape[0] + top), (255, 255, 255))
    img.paste(Image.fromarray((np.clip(fig, 0, 1) * 255).astype(np.uint8)), (left, top))
    draw = ImageDraw.Draw(img)
    for j, t in enumerate(col_names):
        draw.text((left + j * (W + gap) + 4, 3), t, fill=(0, 0, 0))
    for i, t in enumerate(row_names):
        draw.text((4, top + i * (H + gap) + H // 2 - 6), t, fill=(0, 0, 0))
    return np.asarray(img, np.float32) / 255.0


if __name__ == "__main__":
    try:
        import bpy  # noqa: F401
    except ImportError:
        sys.exit(_reexec_with_bpy())
    sys.exit(main())
