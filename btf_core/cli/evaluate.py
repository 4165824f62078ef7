"""``btf evaluate``: an extrapolated BTF against the ground truth of ``btf synth`` data."""

from __future__ import annotations

import json
from pathlib import Path

from ..util import Progress
from . import args as argtypes


def cmd_evaluate(args) -> int:
    from ..workflow import evaluate
    with Progress("evaluating") as bar:
        res = evaluate(args.file, args.truth, scans=args.scans, sample=args.sample, texels=args.texels,
                       seed=args.seed, paper_baselines=args.paper_baselines, render_size=args.render,
                       contrast_window=args.contrast_window, progress=bar)
    r = res.data["report"]
    print(f"{args.file}: ABRDF error against the ground truth over {r['texels']} texels x {r['pairs']} light-view "
          f"pairs (oracle in {r['oracle_space']}; {res.seconds:.1f} s)")
    # contrast last, so that the error columns keep their places for whatever reads them
    print(f"  {'method':<14} {'RMSE':>8} {'/ oracle':>9} {'log RMSE':>9} {'/ oracle':>9} {'specular':>9} {'diffuse':>9}"
          f" {'contrast':>9}")
    rows = [("oracle", r["oracle"], 1.0, 1.0)] + [(n, m, r["ratio_to_oracle"][n], r["log_ratio_to_oracle"][n])
                                                   for n, m in r["methods"].items()]
    for name, m, ratio, lratio in rows:
        c = f"{m['contrast']:9.2f}" if "contrast" in m else f"{'-':>9}"
        print(f"  {name:<14} {m['rmse']:8.4f} {ratio:9.2f} {m['log_rmse']:9.3f} {lratio:9.2f} "
              f"{m['rmse_specular']:9.4f} {m['rmse_diffuse']:9.4f} {c}")
    c = r.get("contrast")
    if c:
        w, v = c["window"], c["view"]
        lights = ", ".join(f"{li['theta_deg']:g}/{li['phi_deg']:g}" for li in c["lights"])
        print(f"  contrast: high-passed (Gaussian {c['highpass_sigma_texels']:g} texels) luminance std / the truth's, "
              f"top view (theta {v['theta_deg']:g} deg) of the central {w['size']} x {w['size']} texels, mean over "
              f"lights theta/phi {lights} deg (1: the truth's; below: flatter)")
    if "tiling_interior" in r:
        print("  " + res.lines[-1])
    for name, m in r.get("rendering", {}).items():
        print(f"  cylinder rendering, {name}: PSNR {m['psnr_db']:.1f} dB, SSIM {m['ssim']:.3f} against the truth's; "
              f"MS-SSIM {m['ms_ssim']:.3f}, contrast {m['contrast']:.2f}")
    if args.json:
        from ..util import atomic_output
        out = {k: v for k, v in r.items() if k not in ("oracle_index", "texel_subset")}
        with atomic_output(args.json) as tmp:
            Path(tmp).write_text(json.dumps(dict(out, file=str(args.file), truth=str(args.truth)), indent=1))
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("evaluate", help="measure an extrapolated BTF against the ground truth of btf synth data",
                       description="ABRDF error (linear and log RMSE, near-specular and diffuse pairs) of an "
                                   "extrapolated BTF against the true ABRDF, over a seeded subset of target texels "
                                   "and all light-view pairs, and its contrast (the top view's fine detail against "
                                   "the truth's), next to the oracle (the best sample texel per target "
                                   "texel) and the baselines (the sample tiled, a random sample texel).")
    s.add_argument("file", help="the extrapolated BTF")
    s.add_argument("--truth", required=True, help="the btf synth folder (truth.json)")
    s.add_argument("--scans", default=None, help="the scan set it was extrapolated from (default: from <stem>.json)")
    s.add_argument("--sample", default=None, help="the sample BTF (default: the truth folder's sample.btf)")
    s.add_argument("--texels", type=int, default=1024, help="target texels in the seeded subset (default 1024)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-paper-baselines", dest="paper_baselines", action="store_false",
                   help="skip the baselines that rerun the extrapolation with colour only (ws = 0) and surface "
                        "only (wc = 0); they need the scan set (--scans, or the folder in <stem>.json)")
    s.add_argument("--render", type=argtypes.size, nargs="?", const=(256, 256), default=None, metavar="WxH",
                   help="also render the cylinder scene (btf render's default) of each method and of the truth, "
                        "and report PSNR, SSIM, MS-SSIM and the contrast (high-passed luminance std) against the "
                        "truth's (default size 256x256)")
    s.add_argument("--contrast-window", type=int, default=32, metavar="N",
                   help="every method's contrast (high-passed luminance std of the top view under five lights / "
                        "the truth's) on the central N x N target texels; the oracle there costs about as much as "
                        "N^2 error texels (default 32; 0: no contrast)")
    s.add_argument("--json", default=None, help="also write the figures to this JSON file")
    s.set_defaults(func=cmd_evaluate)
