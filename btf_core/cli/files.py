"""``btf info``, ``decode``, ``example``, ``convert``, ``crop``: one BTF file at a time."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .. import colour
from ..util import Progress
from . import args as argtypes


def summary(btf) -> dict:
    """A JSON-friendly summary of a BTF's header."""
    h = btf.header
    bytes_per = h.scalar_sizes or ()
    d = {
        "file": btf.source, "format": (h.signature or btf.layout), "layout": btf.layout,
        "width": btf.width, "height": btf.height, "texels": btf.n_texels,
        "channels": list(btf.channel_names), "k": list(btf.ks),
        "colour_model": btf.colour_model, "colour_model_name": colour.model_name(btf.colour_model),
        "dynamic_range": btf.dynamic_range, "cosine_flag": bool(btf.cosine_flag),
        "lights": btf.n_lights, "views": btf.n_views, "sampling": btf.lights.name,
        "max_theta_deg": float(np.degrees(max(btf.lights.theta.max(), btf.views.theta.max()))),
        "ppmm": btf.ppmm, "pitch_mm": btf.pitch_mm,
        "size_mm": [btf.width / btf.ppmm, btf.height / btf.ppmm] if btf.ppmm > 0 else None,
        "scalar_bytes": list(bytes_per),
        "index_map": None if btf.index_map is None else {"sample_width": btf.sample_width,
                                                           "sample_height": btf.sample_height},
        "measurement_setup": h.measurement_setup.rstrip(b"\0").decode("latin-1"),
        "image_sensor": h.image_sensor.rstrip(b"\0").decode("latin-1"),
        "light_source": h.light_source.rstrip(b"\0").decode("latin-1"),
        "rgb_scale_factor": list(h.rgb_scale_factor), "xml_bytes": len(h.xml),
        "rotations": int(np.asarray(h.rotations).reshape(-1, 9).shape[0]),
    }
    if h.height_map is not None:
        d["height_map"] = list(h.height_map.shape[::-1])
    return d


def _json_safe(v):
    """``v`` with every non-finite float as None: JSON has no NaN or infinity, and strict parsers refuse them."""
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def cmd_info(args) -> int:
    from ..files import read
    btf = read(args.file)
    d = summary(btf)
    d["file_bytes"] = Path(args.file).stat().st_size
    if args.json:
        print(json.dumps(_json_safe(d), indent=1, allow_nan=False))
        return 0
    print(f"{args.file}")
    print(f"  format      {d['format']} ({btf.layout.upper()})")
    print(f"  size        {btf.width} x {btf.height} texels"
          + (f" = {d['size_mm'][0]:.1f} x {d['size_mm'][1]:.1f} mm" if d["size_mm"] else ""))
    print("  pitch       " + (f"{btf.ppmm:g} texels/mm ({btf.pitch_mm:.4f} mm per texel, "
                               f"{btf.ppmm * 25.4:.0f} dpi)" if btf.ppmm > 0 else "unknown (ppmm = 0)"))
    print(f"  directions  {btf.n_views} views x {btf.n_lights} lights ({btf.lights.name}), "
          f"up to {d['max_theta_deg']:.1f} deg")
    print(f"  channels    {', '.join(btf.channel_names)}; k = {', '.join(map(str, btf.ks))}")
    print(f"  colour      model {btf.colour_model} ({d['colour_model_name']}), dynamic range method "
          f"{btf.dynamic_range}, cosine in data: {'yes' if btf.cosine_flag else 'no'}")
    if d["scalar_bytes"]:
        print(f"  storage     {', '.join(map(str, d['scalar_bytes']))} bytes per number, "
              f"{d['file_bytes'] / 1e6:.1f} MB on disk")
    if btf.index_map is not None:
        print(f"  index map   copies texels of a {btf.sample_width} x {btf.sample_height} sample")
    for key in ("measurement_setup", "image_sensor", "light_source"):
        if d[key]:
            print(f"  {key.replace('_', ' '):<11} {d[key]}")
    return 0


# ---- decode ----------------------------------------------------------------------------------

def cmd_decode(args) -> int:
    from ..files import read
    from ..imageio import write_image
    from ..sampling import spherical_to_cartesian
    btf = read(args.file)
    lt, lp = np.radians(args.light)
    vt, vp = np.radians(args.view)
    ldir = spherical_to_cartesian(lt, lp)
    vdir = spherical_to_cartesian(vt, vp)
    with np.errstate(over="ignore", invalid="ignore"):  # overflows are counted below, once
        if args.nearest:
            li, vi = int(btf.lights.nearest(ldir)), int(btf.views.nearest(vdir))
            img = btf.decode_image(li, vi)
            print(f"light {li} ({np.degrees(btf.lights.theta[li]):.1f}, {np.degrees(btf.lights.phi[li]):.1f}) "
                  f"view {vi} ({np.degrees(btf.views.theta[vi]):.1f}, {np.degrees(btf.views.phi[vi]):.1f})")
        else:
            img = btf.decode_image_at(ldir, vdir)
        if Path(args.output).suffix.lower() in (".png", ".jpg", ".jpeg"):
            img = colour.linear_to_srgb(img * args.exposure)
    bad = int(np.count_nonzero(~np.isfinite(img)))
    if bad:  # a damaged or extreme file: say it once instead of numpy's warnings
        print(f"btf decode: warning: {bad} values overflowed (not finite); the file's factors are extreme",
              file=sys.stderr)
    write_image(args.output, img)
    print(f"wrote {args.output} ({btf.width} x {btf.height}, min {img.min():.4g}, max {img.max():.4g})")
    return 0


# ---- example, convert, crop ------------------------------------------------------------------

def make_example(output, size=(64, 64), sampling="small2", k=(8,), colour_model=11, layout="dfmf",
                 ppmm=10.0, seed=0, fmt=None, quiet=False):
    """Build the built-in analytic material and write it: the demo's and benchmarks' input."""
    from ..build import build_compressed
    from ..example import bumpy_material
    from ..files import write
    from ..sampling import sampling_by_name
    s = sampling_by_name(sampling)
    w, h = size
    src = bumpy_material(w, h, s, s, seed=seed)
    with Progress("compressing", force=False) as bar:
        btf = build_compressed(src, w, h, s, s, k if len(k) > 1 else k[0], colour_model=colour_model,
                               layout=layout, dynamic_range=1 if layout == "fmf" else 0, ppmm=ppmm,
                               seed=seed, progress=None if quiet else bar)
    with Progress("writing") as bar:
        write(btf, output, format=fmt, progress=bar)
    return btf


def cmd_example(args) -> int:
    t0 = time.perf_counter()
    layout = "fmf" if args.format == "fmf" else "dfmf"
    make_example(args.output, args.size, args.sampling, args.k, 0 if layout == "fmf" else args.colour_model,
                 layout, args.ppmm, args.seed, args.format)
    print(f"wrote {args.output} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_convert(args) -> int:
    from ..files import read, write
    btf = read(args.input)
    kwargs = {}
    if args.scalar_size:
        kwargs["scalar_size"] = args.scalar_size
    if args.materialise:
        kwargs["materialise"] = True
    with Progress("writing") as bar:
        write(btf, args.output, format=args.format, progress=bar, **kwargs)
    print(f"wrote {args.output}")
    return 0


def cmd_crop(args) -> int:
    from ..files import read, write
    btf = read(args.input)
    x, y = args.origin
    w, h = args.size
    out = btf.crop(x, y, w, h)
    write(out, args.output, format=args.format)
    print(f"wrote {args.output} ({w} x {h} texels from ({x}, {y}))")
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("info", help="summarise a BTF file's header",
                       description="Print the header of a Bonn .btf (DFMF, FMF) or native .btfn file.")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("decode", help="decode one image for a light and a view direction",
                       description="Decode the image of a BTF for one light and one view direction. "
                                   "Sampled directions are exact; others are interpolated over the sampling "
                                   "(barycentric on a Delaunay triangulation, clamped beyond the outer ring).")
    s.add_argument("file")
    s.add_argument("--light", type=argtypes.angles, required=True, metavar="THETA,PHI", help="light direction, degrees")
    s.add_argument("--view", type=argtypes.angles, required=True, metavar="THETA,PHI", help="view direction, degrees")
    s.add_argument("--nearest", action="store_true", help="use the nearest sampled directions, no interpolation")
    s.add_argument("--exposure", type=float, default=1.0, help="scale before sRGB encoding of PNG/JPEG output")
    s.add_argument("-o", "--output", required=True, help="image file (EXR keeps linear values; PNG is sRGB)")
    s.set_defaults(func=cmd_decode)

    s = sub.add_parser("example", help="write the built-in analytic example material as a BTF",
                       description="Compress the built-in bumpy analytic material with the streamed SVD.")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--size", type=argtypes.size, default=(64, 64), metavar="WxH")
    s.add_argument("--sampling", default="small2", help="dome1, small0, small1 or small2 (default small2)")
    s.add_argument("--k", type=argtypes.ks, default=[8], metavar="K[,K,K]", help="components per channel")
    s.add_argument("--colour-model", type=int, default=11, help="Bonn colour model for DFMF (0, 1, 11, ...)")
    s.add_argument("--ppmm", type=float, default=10.0, help="texels per millimetre")
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_example)

    s = sub.add_parser("convert", help="rewrite a BTF in another container format",
                       description="Rewrite a BTF as DFMF, FMF (same factorisation only) or native.")
    s.add_argument("input")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None,
                   help="default: native for .btfn, else the input's layout")
    s.add_argument("--scalar-size", type=int, choices=(2, 4, 8), help="bytes per number in Bonn output")
    s.add_argument("--materialise", action="store_true",
                   help="native output: store target-size eigentextures instead of sample + index map")
    s.set_defaults(func=cmd_convert)

    s = sub.add_parser("crop", help="cut a sample out of a BTF (rows of SxV only)")
    s.add_argument("input")
    s.add_argument("--origin", type=argtypes.origin, required=True, metavar="X,Y", help="top-left texel")
    s.add_argument("--size", type=argtypes.size, required=True, metavar="WxH")
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None)
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=cmd_crop)
