"""``btf render``: the reference renderer on the cylinder scene."""

from __future__ import annotations

from pathlib import Path

from ..errors import BTFFormatError
from ..model import BEYOND_MODES
from ..render import Scene
from . import args as argtypes


def add_parsers(sub):
    """Add the ``render`` subcommand to an argparse subparsers object ``sub``."""
    s = sub.add_parser(
        "render", help="render a BTF (or the ground truth) on the reference cylinder scene",
        description="Reference renderer: a cylinder wrapped with the material (texels at the BTF's pitch, "
                    "wrapping round the circumference: the default radius makes the texture go round once), one "
                    "point light, a pinhole camera looking horizontally at it, a grey background. The BTF is "
                    "evaluated exactly (bilinear over texels, barycentric over directions). Writes linear float "
                    "EXR with the scene in its attributes (render:*) and an sRGB PNG preview beside it. With "
                    "--truth DIR (a btf synth folder) also renders the ground truth of the same texels to "
                    "<stem>_truth.exr, or to OUTPUT when no FILE is given (the truth's whole sample). Truth "
                    "texels for FILE: those of the scan set FILE was extrapolated from (--scans, else the "
                    "record <FILE stem>.json beside it, else DIR/prepared/scanset.json when its size is "
                    "FILE's), else the measured patch when FILE has the sample's size, else the whole sample "
                    "from its top-left corner.")
    s.add_argument("file", nargs="?", help="the BTF to render (optional with --truth)")
    s.add_argument("-o", "--output", required=True, help="output .exr (the PNG preview goes beside it)")
    s.add_argument("--size", type=argtypes.size, default=None, metavar="WxH",
                   help="image size (default 512x512, or the --scene file's)")
    s.add_argument("--truth", metavar="DIR", help="a btf synth folder (truth.json): render its ground truth too")
    s.add_argument("--scans", metavar="PREPARED_DIR", help="with --truth: the scan set FILE was extrapolated from")
    s.add_argument("--scene", metavar="JSON", help="a scene file (Scene.to_json); replaces the options below")
    s.add_argument("--radius", type=float, default=None, metavar="MM",
                   help="cylinder radius (default: circumference = the texture's width)")
    s.add_argument("--height", type=float, default=None, metavar="MM",
                   help="cylinder height (default: the texture's height)")
    s.add_argument("--fov", type=float, default=30.0, metavar="DEG", help="vertical field of view (default 30)")
    s.add_argument("--distance", type=float, default=None, metavar="MM",
                   help="camera distance from the axis (default: frames the cylinder with a 15%% margin)")
    s.add_argument("--light-azimuth", type=float, default=45.0, metavar="DEG",
                   help="light round the axis from the camera, positive to its left (default 45)")
    s.add_argument("--light-elevation", type=float, default=30.0, metavar="DEG",
                   help="light above the horizontal plane through the cylinder's centre (default 30)")
    s.add_argument("--light-distance", type=float, default=None, metavar="MM",
                   help="light distance from the cylinder's centre (default: the camera's)")
    s.add_argument("--light-intensity", type=float, default=None, metavar="I",
                   help="radiance = ABRDF * I / d_mm^2 (default pi d^2: a white Lambertian facing the light at "
                        "the centre has radiance 1)")
    s.add_argument("--background", type=float, default=0.1, help="background grey radiance (default 0.1)")
    s.add_argument("--samples", type=int, default=1, metavar="N", help="N x N rays per pixel (default 1)")
    s.add_argument("--texture-scale", type=float, default=1.0, metavar="S",
                   help="surface mm per texel = pitch x S (default 1: true size)")
    s.add_argument("--exposure", type=float, default=None,
                   help="PNG preview scale (default: the 99th percentile of the lit pixels -> 0.8)")
    s.add_argument("--half", action="store_true", help="write half-float EXR (default float)")
    s.add_argument("--beyond", choices=BEYOND_MODES, default=BEYOND_MODES[0],
                   help="a light or view past the BTF's outermost sampled ring: cosine (the ring's BRDF, "
                        "the light's own cosine; default), clamp (the ring's value), zero")
    s.set_defaults(func=cmd_render)
    return s


def cmd_render(args) -> int:
    """``btf render [FILE] -o OUT.exr [--truth DIR] ...``: see :func:`add_parsers` for the options."""
    from ..util import Progress
    from ..workflow import render
    scene = None
    if args.scene:
        try:
            text = Path(args.scene).read_text()
        except OSError as e:
            raise BTFFormatError(f"cannot read the scene ({e.strerror})", args.scene) from None
        scene = Scene.from_json(text)
        if args.size is not None:
            scene = scene.with_(width_px=args.size[0], height_px=args.size[1])
    options = dict(size=args.size or (512, 512), fov_deg=args.fov, radius_mm=args.radius,
                   cylinder_height_mm=args.height, camera_distance_mm=args.distance,
                   light_azimuth_deg=args.light_azimuth, light_elevation_deg=args.light_elevation,
                   light_distance_mm=args.light_distance, light_intensity=args.light_intensity,
                   background=args.background, samples=args.samples, texture_scale=args.texture_scale)
    with Progress("rendering") as bar:
        res = render(args.output, args.file, truth=args.truth, scans=args.scans, scene=scene,
                     scene_options=options, exposure=args.exposure, half=args.half, beyond=args.beyond,
                     progress=bar)
    for line in res.lines:
        print(line)
    return 0
