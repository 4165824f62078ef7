"""``btf prepare``: register, colour-correct and resample the four scans."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from .. import params
from ..errors import BTFValueError
from ..util import Progress, detail, info


def cmd_prepare(args) -> int:
    from .. import workflow
    from ..prepare.checks import CLI_NAMES, check_options
    # Before any file is read: a NaN dpi otherwise ends in a traceback, a tiny one in a huge allocation.
    # The flow spacing is checked where it is used (prepare_scans), in the library's words.
    opts = params.from_namespace(params.PrepareOptions, args)
    check_options(dpi=opts.dpi, lamp_angle_deg=opts.lamp_angle_deg, lamp_azimuth_deg=opts.lamp_azimuth_deg,
                  max_residual_px=opts.max_residual_px, names=CLI_NAMES)
    scans = args.scans[0] if len(args.scans) == 1 and Path(args.scans[0]).is_dir() else list(args.scans)
    if isinstance(scans, list) and len(scans) != 4:
        raise BTFValueError(f"{len(scans)} scans given ({', '.join(scans) or 'none'}); expected four, "
                            "in the order SCAN_0 SCAN_90 SCAN_180 SCAN_270, or one btf capture folder")
    if isinstance(scans, str):
        used, cc, _, _ = workflow.resolve_scans(scans, args.colorchecker, args.correction)
        info(f"folder {scans}: {', '.join(q.name for q in used)}" + (f", {cc.name}" if cc else ""))
    with Progress("preparing") as bar:
        res = workflow.prepare(scans, args.btf, args.output, colorchecker=args.colorchecker,
                               correction=args.correction, debug_dir=args.debug_dir, progress=bar, log=detail,
                               **dataclasses.asdict(opts))
    r, used = res.data["record"], res.data["scans"]
    print(f"wrote {args.output}: 4 x {res.figures['size_texels']} texels at {res.figures['pitch_mm']:g} mm "
          f"({res.seconds:.1f} s)")
    texel_px = r["quality"]["source_px_per_texel"]
    for name, reg, az in zip(used, r["registration"], res.data["lamp_azimuths_deg"]):
        if reg.get("method") == "reference":
            print(f"  {name}: reference, lamp azimuth {az:.1f} deg")
        else:
            print(f"  {name}: turned {90 * reg.get('rotation_k', 0)} deg, {reg['method']}, residual "
                  f"{reg['residual_px']:.3f} px ({reg['residual_px'] / texel_px:.3f} texel), correlation "
                  f"{reg['correlation']:.3f}, lamp azimuth {az:.1f} deg")
    rigid = workflow.rigid_line(r)
    if rigid:
        print(f"  {rigid}")
    c = r["colour"]
    if c["method"] == "colorchecker":
        print(f"  colour: fitted on {c.get('reference')} greys, max dL* {c.get('max_dL', float('nan')):.2f}")
    print(f"  photometric consistency (median, p95): {r['quality']['photometric_consistency']['median']:.3f}, "
          f"{r['quality']['photometric_consistency']['p95']:.3f}")
    for w in r.get("warnings", []):
        print(f"btf prepare: warning: {w}", file=sys.stderr)
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("prepare", help="register, colour-correct and resample the four scans",
                       description="Turn four raw flatbed scans (the sample turned 90 degrees clockwise between "
                                   "scans) into an aligned, colour-corrected scan set at the BTF's texel pitch, "
                                   "with scanset.json describing transforms, lamp azimuths, colour fit and quality.")
    s.add_argument("scans", nargs="*", metavar="SCAN", help="SCAN_0 SCAN_90 SCAN_180 SCAN_270 (TIFF, PNG or EXR), or "
                   "one capture folder written by btf capture (its four scans, colorchecker.tif and lamp geometry)")
    s.add_argument("--btf", required=True, help="the sample BTF (its pitch sets the output's)")
    s.add_argument("--colorchecker", help="scan of the six grey ColorChecker patches in a row")
    s.add_argument("--correction", metavar="O,M,G", help="given response instead: o,m,g for all channels or "
                   "o_r,o_g,o_b:m_r,m_g,m_b:g_r,g_g,g_b")
    params.add_arguments(s, params.PrepareOptions)
    s.add_argument("--debug-dir", default=None, metavar="DIR",
                   help="write diagnostic images here (the ColorChecker's candidate patches)")
    s.add_argument("-o", "--output", required=True, help="output folder")
    s.set_defaults(func=cmd_prepare)
