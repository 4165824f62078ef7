"""The ``btf`` command-line tool. Each subcommand is a thin wrapper over library functions."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__, colour, params
from .errors import BTFError, BTFValueError
from .util import Progress


def _angles(text: str) -> tuple[float, float]:
    try:
        theta, phi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected THETA,PHI in degrees, e.g. 22,180") from None
    if not (0.0 <= theta <= 90.0):
        raise argparse.ArgumentTypeError(f"theta {theta}: expected 0 to 90 degrees")
    return theta, phi


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 128x128") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive sizes")
    return w, h


def _ks(text: str) -> list[int]:
    try:
        ks = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected K or K_R,K_G,K_B") from None
    if len(ks) not in (1, 3) or min(ks) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or three positive integers")
    return ks


# ---- info ------------------------------------------------------------------------------------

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
    from .files import read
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
    from .files import read
    from .imageio import write_image
    from .sampling import spherical_to_cartesian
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
    from .build import build_compressed
    from .example import bumpy_material
    from .files import write
    from .sampling import sampling_by_name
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
    from .files import read, write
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
    from .files import read, write
    btf = read(args.input)
    x, y = args.origin
    w, h = args.size
    out = btf.crop(x, y, w, h)
    write(out, args.output, format=args.format)
    print(f"wrote {args.output} ({w} x {h} texels from ({x}, {y}))")
    return 0


def _origin(text):
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y in texels") from None
    return x, y


# ---- synth -----------------------------------------------------------------------------------

def cmd_synth(args) -> int:
    from .synth.generate import SynthOptions, synthesize
    from .synth.materials import FAMILIES
    if args.material not in FAMILIES:
        raise BTFValueError(f"material {args.material!r}; expected one of {', '.join(FAMILIES)}")
    o = SynthOptions(size=args.size, sample_size=args.sample_size, sample_pos=args.sample_pos,
                     pitch_mm=args.pitch, sampling=args.sampling, k=tuple(args.k), colour_model=args.colour_model,
                     dpi=args.dpi,
                     lamp_angle_deg=args.lamp_angle, supersample=args.supersample, lamp_samples=args.lamp_samples,
                     warp=args.warp, fiducial=args.fiducial, fill=args.fill, noise=not args.no_noise,
                     seed=args.seed, colorchecker_crop=args.colorchecker_crop, relief_slope_deg=args.relief,
                     axis_scale=args.axis_scale)
    t0 = time.perf_counter()
    with Progress("sample BTF") as bar:
        synthesize(args.material, args.output, o, preview=args.preview, progress=bar)
    print(f"wrote {args.output} in {time.perf_counter() - t0:.1f} s")
    return 0


# ---- prepare ---------------------------------------------------------------------------------

def cmd_prepare(args) -> int:
    from . import workflow
    from .prepare.checks import CLI_NAMES, check_options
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
        print(f"folder {scans}: {', '.join(q.name for q in used)}" + (f", {cc.name}" if cc else ""))
    with Progress("preparing") as bar:
        res = workflow.prepare(scans, args.btf, args.output, colorchecker=args.colorchecker,
                               correction=args.correction, debug_dir=args.debug_dir, progress=bar,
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
    c = r["colour"]
    if c["method"] == "colorchecker":
        print(f"  colour: fitted on {c.get('reference')} greys, max dL* {c.get('max_dL', float('nan')):.2f}")
    print(f"  photometric consistency (median, p95): {r['quality']['photometric_consistency']['median']:.3f}, "
          f"{r['quality']['photometric_consistency']['p95']:.3f}")
    for w in r.get("warnings", []):
        print(f"btf prepare: warning: {w}", file=sys.stderr)
    return 0


# ---- extrapolate -----------------------------------------------------------------------------

def cmd_extrapolate(args) -> int:
    from . import workflow
    with Progress("extrapolating (auto)" if args.auto else "extrapolating") as bar:
        res = workflow.extrapolate(args.btf, args.scans, args.output,
                                   params.from_namespace(params.ExtrapolationParams, args),
                                   auto=args.auto, format=args.format, progress=bar)
    r, p, paths = res.data["record"], res.data["params"], res.outputs
    sw, sh = res.data["sample_size"]
    (w, h), s = r["target"]["size_texels"], r["search"]
    print(f"wrote {paths['btf']}: {w} x {h} texels from a {sw} x {sh} sample "
          f"(R = {p.R}, ws = {p.ws:g}, wc = {p.wc:g}, {p.descriptor}; "
          f"{res.figures['search_s']:.1f} s + {res.figures['write_s']:.1f} s writing)")
    m = r["matching_lights"]
    print(f"  BTF lights {m['lights']} at theta {m['light_theta_deg']}, phi {m['light_phi_deg']} deg; "
          f"colour factors {', '.join(f'{v:.3f}' for v in r['colour_factors'])}")
    print(f"  search: {s['method']} ({', '.join(f'{k} {v}' for k, v in s.items() if k != 'method')}); "
          f"{r['distinct_sample_texels_used']} distinct sample texels used; distance median "
          f"{r['distance']['median']:.3f}, p95 {r['distance']['p95']:.3f}")
    if p.blend is not None:
        print(f"  blend: the {p.blend} nearest combined (bandwidth {p.blend_bandwidth:g}); the output holds "
              "materialised eigentextures, the index map the nearest of each")
    if args.auto:
        a = r["auto"]
        loc = a["location"]
        if a.get("fallback"):
            print(f"  auto: sample not found in the scans ({loc['reason']}); the paper's method with the parameters "
                  "given")
        else:
            c = a["chosen"]
            cal = r["calibration"]
            print(f"  auto: sample found at ({loc['matrix'][0][2]:.2f}, {loc['matrix'][1][2]:.2f}), turned "
                  f"{loc['rotation_deg']:.2f} deg, NCC {loc['score']:.3f}; calibration: blur "
                  f"{cal['blur']['sigma_texels']:g} texels, colour model {cal['colour']['model']} (held-out RMSE "
                  f"{cal['colour']['residuals']['models'][cal['colour']['model']]['held_out_rmse']:.4f}, paper's "
                  f"ratio {cal['colour']['residuals']['models']['paper']['held_out_rmse']:.4f}), descriptors "
                  f"{cal['descriptors'][c['descriptor']]['model']}")
            print(f"  auto: chosen ws = {c['ws']:g}, wc = {c['wc']:g}, R = {c['R']}, descriptor {c['descriptor']}"
                  + (f", blend bandwidth {c['blend_bandwidth']:g}" if "blend_bandwidth" in c else "")
                  + f"; held-out score (log RMSE) {a['held_out_log_rmse']:.4f} (the paper's defaults "
                  f"{a['paper_defaults_held_out_log_rmse']:.4f}) over {a['queries']} overlap texels, exclusion "
                  f"{a['exclusion_texels']} texels")
        print(f"  auto: {', '.join(f'{k} {v:.1f} s' for k, v in a['timing_s'].items())}")
    print(f"  index map {paths['index']}, distance {paths['distance']}, record {paths['record']}")
    return 0


# ---- evaluate --------------------------------------------------------------------------------

def scanset_geometry(btf_path, scans=None) -> dict:
    """Where the texels of an extrapolated BTF lie in the scans: from ``scans``/scanset.json, else from
    the record ``<stem>.json`` that ``btf extrapolate`` wrote beside the BTF."""
    from .errors import BTFFormatError
    from .extrapolate.engine import side_paths
    if scans:
        path = Path(scans) / "scanset.json"
    else:
        path = side_paths(btf_path)["record"]
    from .jsonfile import read_json
    if not Path(path).is_file():
        raise BTFFormatError("not found; give --scans PREPARED_DIR (the scan set the BTF was extrapolated from)",
                             path)
    rec = read_json(path, what="a scan set record" if scans else "the record of btf extrapolate")
    if not isinstance(rec, dict):
        raise BTFFormatError(f"a JSON {type(rec).__name__}; expected an object", path)
    out = rec if scans else rec.get("scanset", {})
    if not isinstance(out, dict):
        raise BTFFormatError(f"scanset: a JSON {type(out).__name__}; expected an object", path)
    return out


def _params_of(btf_path) -> dict:
    """The extrapolation parameters recorded beside ``btf_path`` (defaults when there is no record)."""
    from .extrapolate.engine import ExtrapolationParams, side_paths
    from .jsonfile import read_json
    path = side_paths(btf_path)["record"]
    if not path.is_file():
        return {}
    rec = read_json(path, what="the record of btf extrapolate")
    params = rec.get("params", {}) if isinstance(rec, dict) else {}
    known = ExtrapolationParams.__dataclass_fields__
    return {k: v for k, v in params.items() if k in known} if isinstance(params, dict) else {}


def cmd_evaluate(args) -> int:
    from .evaluate import baseline_maps, evaluate
    from .files import read
    from .synth.truth import load_truth
    truth = load_truth(args.truth)
    full = read(args.file)
    sample = read(args.sample or Path(args.truth) / truth.record["sample"]["file"])
    geometry = scanset_geometry(args.file, args.scans)
    u, v = truth.target_positions_mm(geometry)
    if u.shape != (full.height, full.width):
        raise BTFValueError(f"{args.file}: {full.width} x {full.height} texels but the scan set has "
                            f"{u.shape[1]} x {u.shape[0]}; expected the BTF extrapolated from that scan set")
    methods = {"extrapolated": full, **baseline_maps(sample, full.width, full.height, args.seed)}
    scans_dir = args.scans or geometry.get("folder")
    if args.paper_baselines and scans_dir and (Path(scans_dir) / "scanset.json").exists():
        # the paper's method with colour only (w_s = 0) and surface only (w_c = 0), at FULL's other settings
        from .extrapolate.engine import ExtrapolationParams, extrapolate
        from .prepare.pipeline import open_scanset
        params = _params_of(args.file)
        with open_scanset(scans_dir) as scans:
            for name, change in (("colour only", {"ws": 0.0}), ("surface only", {"wc": 0.0})):
                p = ExtrapolationParams(**{**params, **change})
                if p.ws or p.wc:
                    methods[name] = extrapolate(sample, scans, p).index_map.reshape(-1)
    t0 = time.perf_counter()
    with Progress("evaluating") as bar:
        r = evaluate(sample, methods, truth, u, v, n_texels=args.texels, seed=args.seed, progress=bar)
    if args.render:
        from .evaluate import rendering_metrics
        rb = {n: (m if not isinstance(m, np.ndarray) else sample.with_index_map(m, full.width, full.height))
              for n, m in methods.items()}
        r["rendering"] = rendering_metrics(rb, truth, u, v, full.pitch_mm or sample.pitch_mm, size=args.render)
    print(f"{args.file}: ABRDF error against the ground truth over {r['texels']} texels x {r['pairs']} light-view "
          f"pairs (oracle in {r['oracle_space']}; {time.perf_counter() - t0:.1f} s)")
    print(f"  {'method':<14} {'RMSE':>8} {'/ oracle':>9} {'log RMSE':>9} {'/ oracle':>9} {'specular':>9} {'diffuse':>9}")
    rows = [("oracle", r["oracle"], 1.0, 1.0)] + [(n, m, r["ratio_to_oracle"][n], r["log_ratio_to_oracle"][n])
                                                   for n, m in r["methods"].items()]
    for name, m, ratio, lratio in rows:
        print(f"  {name:<14} {m['rmse']:8.4f} {ratio:9.2f} {m['log_rmse']:9.3f} {lratio:9.2f} "
              f"{m['rmse_specular']:9.4f} {m['rmse_diffuse']:9.4f}")
    for name, m in r.get("rendering", {}).items():
        print(f"  cylinder rendering, {name}: PSNR {m['psnr_db']:.1f} dB, SSIM {m['ssim']:.3f} against the truth's")
    if args.json:
        from .util import atomic_output
        out = {k: v for k, v in r.items() if k not in ("oracle_index", "texel_subset")}
        with atomic_output(args.json) as tmp:
            Path(tmp).write_text(json.dumps(dict(out, file=str(args.file), truth=str(args.truth)), indent=1))
    return 0


# ---- demo ------------------------------------------------------------------------------------

# The README demo's data: small enough to make in well under a minute, Dome I like the real thing.
DEMO_SYNTH = dict(size=(256, 256), sample_size=(64, 64), dpi=300.0, supersample=1, lamp_samples=4)


def cmd_demo(args) -> int:
    """The README's main job on built-in data: btf synth, btf prepare, btf extrapolate, a picture."""
    from .evaluate import evaluate
    from .extrapolate.compare import comparison_picture, tiling_index_map
    from .files import read
    from .imageio import write_image
    from .prepare.pipeline import read_scanset
    from .synth.generate import SynthOptions, synthesize
    from .synth.truth import load_truth
    out = Path(args.output)
    t0 = time.perf_counter()
    folder = out / args.material
    print(f"1. btf synth {args.material} -o {folder}")
    with Progress("sample BTF") as bar:
        synthesize(args.material, folder, SynthOptions(**DEMO_SYNTH), preview=True, progress=bar)
    cmd_info(argparse.Namespace(file=str(folder / "sample.btf"), json=False))
    scans = [str(folder / n) for n in ("scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif")]
    run = build_parser().parse_args
    print(f"2. btf prepare ... -o {folder / 'prepared'}")
    cmd_prepare(run(["prepare", *scans, "--btf", str(folder / "sample.btf"), "--colorchecker",
                     str(folder / "colorchecker.tif"), "-o", str(folder / "prepared")]))
    print(f"3. btf extrapolate ... -o {folder / 'full.btf'}")
    cmd_extrapolate(run(["extrapolate", "--btf", str(folder / "sample.btf"), "--scans", str(folder / "prepared"),
                         "-o", str(folder / "full.btf")]))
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="btf", description="Extrapolate and handle SVD-compressed BTFs.")
    p.add_argument("--version", action="version", version=f"btf {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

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
    s.add_argument("--light", type=_angles, required=True, metavar="THETA,PHI", help="light direction, degrees")
    s.add_argument("--view", type=_angles, required=True, metavar="THETA,PHI", help="view direction, degrees")
    s.add_argument("--nearest", action="store_true", help="use the nearest sampled directions, no interpolation")
    s.add_argument("--exposure", type=float, default=1.0, help="scale before sRGB encoding of PNG/JPEG output")
    s.add_argument("-o", "--output", required=True, help="image file (EXR keeps linear values; PNG is sRGB)")
    s.set_defaults(func=cmd_decode)

    s = sub.add_parser("example", help="write the built-in analytic example material as a BTF",
                       description="Compress the built-in bumpy analytic material with the streamed SVD.")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--size", type=_size, default=(64, 64), metavar="WxH")
    s.add_argument("--sampling", default="small2", help="dome1, small0, small1 or small2 (default small2)")
    s.add_argument("--k", type=_ks, default=[8], metavar="K[,K,K]", help="components per channel")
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
    s.add_argument("--origin", type=_origin, required=True, metavar="X,Y", help="top-left texel")
    s.add_argument("--size", type=_size, required=True, metavar="WxH")
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None)
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=cmd_crop)

    s = sub.add_parser("synth", help="make a synthetic capture: sample BTF, four scans, ColorChecker, truth",
                       description="Generate the ground truth of a procedural material: the measured patch as "
                                   "a Bonn DFMF file, four flatbed scans of the whole sample turned 90 degrees "
                                   "clockwise between scans, a ColorChecker grey row, and truth.json.")
    s.add_argument("material", help="leather, wallpaper, wood, cloth or fibre")
    s.add_argument("-o", "--output", required=True, help="output folder")
    s.add_argument("--size", type=_size, default=(512, 512), metavar="WxH",
                   help="whole sample in BTF texels (default 512x512)")
    s.add_argument("--sample-size", type=_size, default=(128, 128), metavar="WxH",
                   help="measured patch in texels (default 128x128)")
    s.add_argument("--sample-pos", type=_origin, default=None, metavar="X,Y",
                   help="top-left texel of the patch (default: centred)")
    s.add_argument("--pitch", type=float, default=0.1, help="BTF texel pitch in mm (default 0.1)")
    s.add_argument("--sampling", default="dome1", help="angular sampling: dome1 (default), small0, small1, small2")
    s.add_argument("--k", type=_ks, default=[32, 16, 16], metavar="K[,K,K]",
                   help="SVD components per channel (default 32,16,16)")
    s.add_argument("--colour-model", type=int, default=1,
                   help="Bonn colour model of sample.btf: 1 YUV (default), 0 RGB, 11 Ylog-U/Y-V/Y as UBO2014")
    s.add_argument("--dpi", type=float, default=600.0, help="scan resolution (default 600)")
    s.add_argument("--lamp-angle", type=float, default=30.0, help="scanner lamp angle from the normal, degrees")
    s.add_argument("--supersample", type=int, default=2, help="scan anti-aliasing samples per axis")
    s.add_argument("--lamp-samples", type=int, default=8, help="directional samples along the line lamp")
    s.add_argument("--warp", action="store_true", help="add a smooth non-rigid warp to each scan")
    s.add_argument("--fiducial", action="store_true", help="put the sample on a printed fiducial carrier")
    s.add_argument("--fill", action="store_true",
                   help="the material fills the scans (the scan area lies inside the sample, no lid visible)")
    s.add_argument("--relief", type=float, default=0.0, metavar="DEG",
                   help="low-frequency wrinkles whose steepest slope is DEG degrees (about 40 for a hide lying "
                        "unevenly), on top of the material's mesostructure; default 0 (flat)")
    s.add_argument("--axis-scale", type=float, default=0.003, metavar="FRACTION",
                   help="the scanner's carriage axis samples 1 + FRACTION times as many pixels per mm as its "
                        "CCD axis (default 0.003)")
    s.add_argument("--no-noise", action="store_true", help="noise-free scans")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--colorchecker-crop", choices=("tight", "card", "chart"), default="card",
                   help="framing of colorchecker.tif: tight (the six grey patches only, touching the border), "
                        "card (the grey-row card, default) or chart (a whole 4x6 ColorChecker)")
    s.add_argument("--preview", action="store_true", help="also write preview.png, a contact sheet")
    s.set_defaults(func=cmd_synth)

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

    s = sub.add_parser("extrapolate", help="extrapolate a sample BTF to the whole sample seen by the scans",
                       description="Make the BTF of the whole sample: for every texel of the prepared scans, copy "
                                   "the sample texel whose constraint vector (surface descriptors and colours under "
                                   "four lights, over a (2R+1)^2 window) is nearest. Writes the BTF, its index map "
                                   "(<stem>_index.png: R = sample column, G = sample row, 16-bit), the match "
                                   "distance (<stem>_distance.exr) and a record (<stem>.json).")
    s.add_argument("--btf", required=True, help="the sample BTF")
    s.add_argument("--scans", required=True, help="a scan set folder written by btf prepare")
    params.add_arguments(s, params.ExtrapolationParams)
    s.add_argument("--auto", action="store_true",
                   help="beyond the paper: find the sample in the scans, calibrate colours, resolution and "
                        "descriptors on the overlap, and choose ws, wc, R and the descriptor by held-out retrieval "
                        "there (overrides --ws, --wc, -R, --descriptor); falls back to the paper's method, with the "
                        "values given, when the sample is not in the scans")
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None,
                   help="output container (default: native for .btfn, else the sample's layout)")
    s.add_argument("-o", "--output", required=True, help="output BTF file")
    s.set_defaults(func=cmd_extrapolate)

    s = sub.add_parser("evaluate", help="measure an extrapolated BTF against the ground truth of btf synth data",
                       description="ABRDF error (linear and log RMSE, near-specular and diffuse pairs) of an "
                                   "extrapolated BTF against the true ABRDF, over a seeded subset of target texels "
                                   "and all light-view pairs, next to the oracle (the best sample texel per target "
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
    s.add_argument("--render", type=_size, nargs="?", const=(256, 256), default=None, metavar="WxH",
                   help="also render the cylinder scene (btf render's default) of each method and of the truth, "
                        "and report PSNR and SSIM against the truth's (default size 256x256)")
    s.add_argument("--json", default=None, help="also write the figures to this JSON file")
    s.set_defaults(func=cmd_evaluate)

    from . import render
    render.add_parser(sub)
    __import__("btf_core.library_cli", fromlist=["add_parser"]).add_parser(sub)
    __import__("btf_core.fit.cli", fromlist=["add_parser"]).add_parser(sub)
    from .capture import cli as capture_cli
    capture_cli.add_parser(sub)

    s = sub.add_parser("demo", help="run the main job on built-in data",
                       description="Make a synthetic capture of a material (sample BTF, four scans, ColorChecker, "
                                   "ground truth), prepare the scans, extrapolate the sample to the whole "
                                   "material, and compare with the ground truth (extrapolation.png: the sample "
                                   "tiled | the extrapolation | the truth, under one light).")
    s.add_argument("-o", "--output", default="build/demo")
    s.add_argument("--material", default="leather", help="leather (default), wallpaper, wood, cloth or fibre")
    s.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BTFError as e:
        print(f"btf {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"btf {args.command}: interrupted; no output was left half-written", file=sys.stderr)
        return 130
    except OSError as e:  # a file that cannot be read or written: one line, never a traceback
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"btf {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"btf {args.command}: error: out of memory; try a smaller input", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
