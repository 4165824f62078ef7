"""``btf demo``: the README's main job on built-in data."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from .. import colour
from ..util import Progress
from ..prepare.scans import SYNTH_SCANS
from . import extrapolate, files, prepare


# The README demo's data: small enough to make in well under a minute, Dome I like the real thing.
DEMO_SYNTH = dict(size=(256, 256), sample_size=(64, 64), dpi=300.0, supersample=1, lamp_samples=4)


def cmd_demo(args) -> int:
    """The README's main job on built-in data: btf synth, btf prepare, btf extrapolate, a picture."""
    from ..evaluate import evaluate
    from ..extrapolate.compare import comparison_picture, tiling_index_map
    from ..files import read
    from ..imageio import write_image
    from ..prepare.pipeline import read_scanset
    from ..synth.generate import SynthOptions, synthesize
    from ..synth.truth import load_truth
    out = Path(args.output)
    t0 = time.perf_counter()
    folder = out / args.material
    print(f"1. btf synth {args.material} -o {folder}")
    with Progress("sample BTF") as bar:
        synthesize(args.material, folder, SynthOptions(**DEMO_SYNTH), preview=True, progress=bar)
    files.cmd_info(argparse.Namespace(file=str(folder / "sample.btf"), json=False))
    scans = [str(folder / n) for n in SYNTH_SCANS]
    p = argparse.ArgumentParser(prog="btf")
    sub = p.add_subparsers(dest="command", required=True)
    for m in (prepare, extrapolate):  # the commands' own options and defaults, as the user types them
        m.add_parsers(sub)
    run = p.parse_args
    print(f"2. btf prepare ... -o {folder / 'prepared'}")
    prepare.cmd_prepare(run(["prepare", *scans, "--btf", str(folder / "sample.btf"), "--colorchecker",
                             str(folder / "colorchecker.tif"), "-o", str(folder / "prepared")]))
    print(f"3. btf extrapolate ... -o {folder / 'full.btf'}")
    extrapolate.cmd_extrapolate(run(["extrapolate", "--btf", str(folder / "sample.btf"), "--scans",
                                     str(folder / "prepared"), "-o", str(folder / "full.btf")]))
    print("4. comparison with the ground truth")
    sample, full = read(folder / "sample.btf"), read(folder / "full.btf")
    truth = load_truth(folder)
    u, v = truth.target_positions_mm(read_scanset(folder / "prepared").record)
    light = np.array([np.sin(np.radians(45)) * np.cos(np.radians(135)), np.sin(np.radians(45)) * np.sin(np.radians(135)),
                      np.cos(np.radians(45))])
    img, rmse = comparison_picture(sample, full, truth, u, v, light)
    scale = 0.8 / max(float(np.nanpercentile(img, 99)), 1e-6)
    picture = folder / "extrapolation.png"
    write_image(picture, colour.linear_to_srgb(np.nan_to_num(img * scale, nan=1.0)), dtype="uint8")
    tiled = tiling_index_map(sample.width, sample.height, full.width, full.height)
    r = evaluate(sample, {"extrapolated": full, "tiled": tiled}, truth, u, v, n_texels=256)
    e_full, e_tile = r["methods"]["extrapolated"], r["methods"]["tiled"]
    print(f"  {picture}: the sample tiled | the extrapolation | the ground truth, light at 45 deg from the "
          f"top left, top view; image RMSE {rmse['tiled']:.4f} (tiled), {rmse['extrapolated']:.4f} (extrapolated)")
    print(f"  ABRDF error over {r['texels']} texels x {r['pairs']} light-view pairs (btf evaluate): RMSE "
          f"{e_tile['rmse']:.4f} tiled, {e_full['rmse']:.4f} extrapolated; log RMSE {e_tile['log_rmse']:.3f} tiled, "
          f"{e_full['log_rmse']:.3f} extrapolated; the oracle {r['oracle']['rmse']:.4f}")
    print(f"done in {time.perf_counter() - t0:.1f} s; contact sheet of the capture: {folder / 'preview.png'}")
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("demo", help="run the main job on built-in data",
                       description="Make a synthetic capture of a material (sample BTF, four scans, ColorChecker, "
                                   "ground truth), prepare the scans, extrapolate the sample to the whole "
                                   "material, and compare with the ground truth (extrapolation.png: the sample "
                                   "tiled | the extrapolation | the truth, under one light).")
    s.add_argument("-o", "--output", default="build/demo")
    s.add_argument("--material", default="leather", help="leather (default), wallpaper, wood, cloth or fibre")
    s.set_defaults(func=cmd_demo)
