"""btf fit: time per texel and residuals on each synthetic family, and the Cycles calibration.

    .venv/bin/python bench/bench_fit.py [--size 24] [--families leather,cloth] [--sheen auto]

For each ``btf synth`` family, a Dome I sample BTF of SIZE x SIZE texels (0.1 mm pitch, the synth
defaults for k and the colour model) is built from the ground truth, then fitted with the default
options; printed: fit time per texel, held-out RMSE and log RMSE (log(value + 0.01)) of the fitted
ABRDF against the BTF, the sheen decision, and the fitted maps' means. Last, the calibration
figures of the forward model against Cycles from btf_core/fit/principled_calibration.json
(written by bench/calibrate_principled.py in the Blender environments).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from btf_core.build import build_compressed  # noqa: E402
from btf_core.fit.fit import FitOptions, fit_btf  # noqa: E402
from btf_core.sampling import dome1  # noqa: E402
from btf_core.synth import materials as mat  # noqa: E402
from btf_core.synth.generate import SynthOptions, material_source  # noqa: E402


def sample_btf(family: str, size: int, seed: int = 0):
    o = SynthOptions()
    s = dome1()
    m = mat.make_material(family, seed=seed, size_mm=(size * o.pitch_mm * 4, size * o.pitch_mm * 4))
    src = material_source(m, size, size, size, o.pitch_mm, s, s, dtype=np.float32)
    return build_compressed(src, size, size, s, s, list(o.k), colour_model=o.colour_model, ppmm=1.0 / o.pitch_mm,
                            seed=seed, block_size=512, power_iters=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=24, help="sample texels per side (default 24)")
    ap.add_argument("--families", default=",".join(mat.FAMILIES))
    ap.add_argument("--sheen", default="auto", choices=("auto", "on", "off"))
    args = ap.parse_args(argv)
    print(f"btf fit on {args.size}^2 Dome I samples (22,801 pairs each; defaults: {FitOptions().pairs} training, "
          f"{FitOptions().holdout} held-out pairs, {FitOptions().iterations} LM iterations), sheen {args.sheen}")
    print("| family | fit s | ms / texel | held-out RMSE | held-out log RMSE | train log RMSE | sheen | "
          "mean base colour | mean roughness | mean specular |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for fam in args.families.split(","):
        btf = sample_btf(fam, args.size)
        t0 = time.perf_counter()
        res = fit_btf(btf, FitOptions(sheen=args.sheen))
        dt = time.perf_counter() - t0
        st = res.stats
        sheen = "off" if res.sheen is None else f"on (r {res.constants['sheen_roughness']})"
        print(f"| {fam} | {dt:.1f} | {1e3 * dt / btf.n_texels:.1f} | {st['holdout']['rmse']:.4f} | "
              f"{st['holdout']['log_rmse']:.3f} | {st['train']['log_rmse']:.3f} | {sheen} | "
              f"{np.round(res.base_color.reshape(-1, 3).mean(0), 3).tolist()} | {res.roughness.mean():.2f} | "
              f"{res.specular.mean():.2f} |", flush=True)
    cal = ROOT / "btf_core" / "fit" / "principled_calibration.json"
    if cal.is_file():
        rec = json.loads(cal.read_text())
        print("\nforward model against Cycles (relative error of each plane's mean radiance):")
        for version, r in sorted(rec.items()):
            rows = r["rows"]
            for label, sel in (("no sheen", lambda x: x["material"]["sheen_weight"] == 0),
                               ("sheen", lambda x: x["material"]["sheen_weight"] > 0)):
                e = np.abs([x["rel_mean_error"] for x in rows if sel(x)])
                if e.size:
                    print(f"  Blender {version}, {label}: {e.size} planes, max {100 * e.max():.2f} %, "
                          f"median {100 * np.median(e):.3f} %")
    else:
        print("\n(no calibration record: run bench/calibrate_principled.py with .venv-blender50/bin/python)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
