"""``btf fit FULL.btf -o TEXTURE_DIR``: the Principled texture set of a BTF."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import BTFValueError


def _positive_int(text: str) -> int:
    import argparse
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected >= 0")
    return v


def add_parser(sub):
    """Add the ``fit`` subcommand to an argparse subparsers object ``sub``."""
    from .fit import FitOptions, SHEEN_MODES
    d = FitOptions()
    s = sub.add_parser(
        "fit", help="fit a Principled BSDF per texel and write a texture set for Blender",
        description="Fit Blender's Principled BSDF (base colour, tangent-space normal, roughness, Specular IOR "
                    "Level, optionally sheen) to every texel's ABRDF over a seeded subset of the BTF's (light, view) "
                    "pairs, in log space, with a forward model calibrated against Cycles. Integrates the normals "
                    "to a height map (mm) and derives an ambient-occlusion map. For an extrapolated BTF only the "
                    "sample texels its index map uses are fitted. Writes <name>_basecolor/_normal/_roughness/"
                    "_specular/_ao (16-bit PNG or EXR), <name>_height.exr, optionally <name>_sheen, and "
                    "<name>_textureset.json (names Node Wrangler matches).")
    s.add_argument("file", help="the BTF (Bonn .btf or native .btfn)")
    s.add_argument("-o", "--output", required=True, metavar="TEXTURE_DIR", help="folder for the texture set")
    s.add_argument("--name", default=None, help="texture set name (default: the BTF's file stem)")
    s.add_argument("--sheen", choices=SHEEN_MODES, default="auto",
                   help="fit a sheen layer: auto (default: when it lowers the held-out error by 3 %%), on, off")
    s.add_argument("--sheen-roughness", type=float, default=None, metavar="R",
                   help="the material's Sheen Roughness (default: chosen from 0.3, 0.5, 0.8)")
    s.add_argument("--format", choices=("png", "exr"), default="png",
                   help="map files: 16-bit PNG (default) or half-float EXR; the height is always float EXR")
    s.add_argument("--pairs", type=_positive_int, default=d.pairs, metavar="N",
                   help=f"training (light, view) pairs per texel (default {d.pairs})")
    s.add_argument("--holdout", type=_positive_int, default=d.holdout, metavar="N",
                   help=f"held-out pairs for the residual statistics (default {d.holdout})")
    s.add_argument("--iterations", type=_positive_int, default=d.iterations, metavar="N",
                   help=f"Levenberg-Marquardt iterations (default {d.iterations})")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_fit)


def cmd_fit(args) -> int:
    from ..files import read
    from ..util import Progress
    from .fit import FitOptions, fit_btf
    from .textureset import write_texture_set
    from ..workflow import settle_inputs
    path = Path(args.file)
    settle_inputs(path)
    btf = read(path)
    name = args.name if args.name is not None else path.stem
    if args.format not in ("png", "exr"):
        raise BTFValueError(f"format {args.format!r}; expected png or exr")
    opts = FitOptions(pairs=args.pairs, holdout=args.holdout, iterations=args.iterations, sheen=args.sheen,
                      sheen_roughness=args.sheen_roughness, seed=args.seed)
    t0 = time.perf_counter()
    with Progress("fit") as bar:
        result = fit_btf(btf, opts, path=path, progress=bar, log=print)
    rec = write_texture_set(result, args.output, name, fmt=args.format, source=path, inputs=[path])
    st = result.stats
    hold = st["holdout"] if st["holdout"]["values"] else st["train"]
    print(f"{rec['json']}: {result.width} x {result.height} texels ({st['texels_fitted']} fitted, "
          f"{st['timing_s']['per_texel_ms']:.2f} ms each), sheen {'on' if result.sheen is not None else 'off'}; "
          f"held-out RMSE {hold['rmse']:.4g}, log RMSE {hold['log_rmse']:.4g} ({time.perf_counter() - t0:.1f} s)")
    return 0
