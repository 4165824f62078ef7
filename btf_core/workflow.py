"""The pipeline's steps on files: what the Blender panel, headless scripts and batch jobs call.

Each step takes paths and parameters, runs the core's array functions with a ``progress(done, total)``
callback and a ``cancel()`` flag, writes its outputs atomically (a cancel or an error leaves no
partial file) and returns a :class:`StepResult`: the paths it wrote, the figures worth showing (quality,
time, size) and a few readable lines. The steps hold no state between calls, so a caller can run them
in a worker thread and keep only the result.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> r = synth_example(d / "capture", size=(48, 48), sample_size=(24, 24), sampling="small1", k=(4,))
>>> sorted(r.outputs)
['btf', 'colorchecker', 'folder', 'scans', 'truth']
>>> find_scans(d / "capture")[1].name
'colorchecker.tif'
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import BTFCancelled, BTFError, BTFValueError
# find_scans is a workflow step's helper that front ends call (the panel's scan folder)
from .prepare.scans import CAPTURE_MANIFEST, find_scans  # noqa: F401
from .util import map_threads



@dataclass
class StepResult:
    """What a step wrote and how it went.

    outputs : name -> path (str) of each file or folder written.
    figures : name -> number or short string, for a panel or a report (units in the names).
    lines : a few readable lines summarising the result.
    seconds : wall time of the step.
    data : arrays for the caller (e.g. a scan's thumbnail); not part of :meth:`to_json`.
    """
    outputs: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    lines: list = field(default_factory=list)
    seconds: float = 0.0
    data: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"outputs": dict(self.outputs), "figures": dict(self.figures), "lines": list(self.lines),
                "seconds": round(self.seconds, 3)}


def _size_bytes(path: Path) -> int:
    path = Path(path)
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0


def human_size(n: int) -> str:
    """``1536`` -> ``'1.5 KB'`` (powers of 1000, as file managers show them)."""
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0


# ---- finding inputs ------------------------------------------------------------------------------

def settle_inputs(*paths) -> None:
    """Finish any publish that a killed run committed where the inputs lie (see btf_core.publish), so
    a step never reads half of a set."""
    from .publish import settle
    for p in paths:
        if p:
            settle(p)


def scanset_files(folder) -> list:
    """The files of a prepared scan set (inputs of a step: never to be written over)."""
    folder = Path(folder)
    try:
        names = json.loads((folder / "scanset.json").read_text()).get("files", [])
    except (OSError, ValueError, AttributeError, RecursionError):  # damaged: its reader says how
        names = []
    names = names if isinstance(names, list) else []
    return [folder / "scanset.json", *(folder / n for n in names if isinstance(n, str) and "\0" not in n)]


# ---- steps ---------------------------------------------------------------------------------------

def synth(material: str, output, options=None, *, preview: bool = False, progress=None, cancel=None,
          log=None) -> StepResult:
    """``btf synth`` on files: a synthetic capture (sample BTF, four scans, ColorChecker, ground truth)
    of ``material`` (one of ``btf_core.synth.materials.FAMILIES``), published as one set.

    options : a :class:`~btf_core.synth.generate.SynthOptions` (its defaults if None).
    """
    from .synth.generate import SynthOptions, synthesize
    from .synth.materials import FAMILIES
    if material not in FAMILIES:
        raise BTFValueError(f"material {material!r}; expected one of {', '.join(FAMILIES)}")
    t0 = time.perf_counter()
    opts = options or SynthOptions()
    opts.validate()

    def prog(done, total):
        if cancel is not None and cancel():
            raise BTFCancelled("synthesis cancelled")
        if progress is not None:
            progress(done, total)

    synthesize(material, output, opts, preview=preview, progress=prog, log=log or (lambda line: None))
    out = Path(output)
    scans, cc = find_scans(out)
    (w, h), (sw, sh) = opts.size, opts.sample_size
    return StepResult(outputs={"folder": str(out), "btf": str(out / "sample.btf"), "scans": [str(s) for s in scans],
                               "colorchecker": str(cc), "truth": str(out / "truth.json")},
                      figures={"material": material, "size_texels": f"{w} x {h}"},
                      lines=[f"synthetic {material}: {w} x {h} texels, sample {sw} x {sh}"],
                      seconds=time.perf_counter() - t0)


def synth_example(output, material: str = "leather", *, size=(160, 160), sample_size=(48, 48),
                  sampling: str = "small2", k=(8,), dpi: float = 300.0, seed: int = 0, progress=None,
                  cancel=None) -> StepResult:
    """A small synthetic capture (:func:`synth` with quick settings): the panel's example and the tests'."""
    from .synth.generate import SynthOptions
    opts = SynthOptions(size=tuple(size), sample_size=tuple(sample_size), sampling=sampling, k=tuple(k),
                        dpi=dpi, seed=seed, supersample=1, lamp_samples=4)
    return synth(material, output, opts, progress=progress, cancel=cancel)


def resolve_scans(scans, colorchecker=None, correction=None, lamp_azimuth_deg=None, lamp_angle_deg=None):
    """What :func:`prepare` will use: ``(four scan paths, ColorChecker path or None, lamp azimuth, lamp
    angle)`` from four paths or a folder (see :func:`prepare`)."""
    if colorchecker and correction is not None:
        raise BTFValueError("give either a ColorChecker scan or a correction, not both")
    if isinstance(scans, (str, os.PathLike)) and (Path(scans) / CAPTURE_MANIFEST).is_file():
        from .capture.session import read_capture
        cap = read_capture(scans)
        scans = list(cap.scans)
        if colorchecker is None and correction is None:
            if cap.colorchecker is None:
                raise BTFValueError(f"{cap.folder}: the capture has no colorchecker.tif yet; scan it (btf capture "
                                    f"-d DEVICE -o {cap.folder} --only colorchecker), or give a ColorChecker "
                                    "scan or a correction (o, m, g)")
            colorchecker = cap.colorchecker
        lamp_azimuth_deg = cap.lamp_azimuth_deg if lamp_azimuth_deg is None else lamp_azimuth_deg
        lamp_angle_deg = cap.lamp_angle_deg if lamp_angle_deg is None else lamp_angle_deg
    elif isinstance(scans, (str, os.PathLike)):
        scans, found_cc = find_scans(scans)
        if correction is None:
            colorchecker = colorchecker or found_cc
    lamp_azimuth_deg = 90.0 if lamp_azimuth_deg is None else float(lamp_azimuth_deg)
    lamp_angle_deg = 30.0 if lamp_angle_deg is None else float(lamp_angle_deg)
    scans = [Path(s) for s in scans]
    if len(scans) != 4:
        raise BTFValueError(f"{len(scans)} scans given ({', '.join(map(str, scans)) or 'none'}); expected four, "
                            "in the order SCAN_0 SCAN_90 SCAN_180 SCAN_270, or one folder")
    return scans, (Path(colorchecker) if colorchecker else None), lamp_azimuth_deg, lamp_angle_deg


def prepare(scans, btf, output, *, colorchecker=None, correction=None, reference: str = "paper",
            lamp_azimuth_deg: float | None = None, lamp_angle_deg: float | None = None, dpi: float | None = None,
            nonrigid: bool = False, mirror: bool = False, crop: str = "material", flow_spacing_mm: float | None = None,
            debug_dir=None, max_residual_px: float | None = None, region=None, progress=None, cancel=None,
            log=None) -> StepResult:
    """``btf prepare`` on files: register, colour-correct and resample four scans to the BTF's pitch.

    scans : four paths (0, 90, 180, 270 degrees) or one folder: a ``btf capture`` folder (its scans,
        ColorChecker and recorded lamp geometry are used unless given here) or any folder
        :func:`find_scans` understands (which also supplies the ColorChecker when none is given).
    btf : the sample BTF file (its pitch sets the output's).
    output : the scan set folder to write (replaced atomically).
    correction : ``(o, m, g)`` arrays or the CLI's text form, instead of a ColorChecker.
    lamp_azimuth_deg, lamp_angle_deg : the lamp in the first scan (None: the capture's record, else 90
        and 30 degrees).
    flow_spacing_mm : node spacing of the non-rigid flow (None: the library's default).
    debug_dir : a folder for diagnostic images (the ColorChecker's candidate patches), or None.
    max_residual_px : accept registration residuals up to this many scan pixels (a known-imperfect
        capture; recorded), or None for the method's limit.
    region : register on this rectangle of scan 0 only: ``"X,Y,W,H"`` (pixels, or mm with a trailing
        ``mm``) or a tuple (:func:`btf_core.prepare.checks.parse_region`); None: all of it.

    ``data["record"]`` holds the scan set's record, ``data["lamp_azimuths_deg"]`` the derived azimuths.
    """
    from .files import read
    from .prepare import checks, colour_fit
    from .prepare.pipeline import FLOW_SPACING_MM, prepare_scans, write_scanset
    from .prepare.scans import load_scan
    t0 = time.perf_counter()
    if isinstance(region, str):
        region = checks.parse_region(region)
    settle_inputs(btf, *([scans] if isinstance(scans, (str, os.PathLike)) else scans))
    scans, colorchecker, lamp_azimuth_deg, lamp_angle_deg = resolve_scans(
        scans, colorchecker, correction, lamp_azimuth_deg, lamp_angle_deg)
    sample = read(btf)
    if sample.pitch_mm is None:
        raise BTFValueError(f"{btf}: the BTF has no pitch (ppmm = 0); cannot resample the scans to it")
    # Five files of 30-40 MB at 1200 dpi: OpenImageIO decodes them side by side. The grey row needs no dpi.
    jobs = [(path, dpi) for path in scans] + ([(colorchecker, dpi or 1.0)] if colorchecker else [])
    loaded = map_threads(lambda job: load_scan(*job), jobs)
    n = len(scans)
    images, dpis = [img for img, _, _ in loaded[:n]], [d for _, d, _ in loaded[:n]]
    cc = loaded[n][0] if colorchecker else None
    if isinstance(correction, str):
        correction = colour_fit.parse_correction(correction)
    ss = prepare_scans(images, dpis, sample.pitch_mm, colorchecker=cc,
                       colorchecker_name=str(colorchecker) if colorchecker else "", correction=correction,
                       reference=reference, lamp_azimuth_deg=lamp_azimuth_deg, lamp_angle_deg=lamp_angle_deg,
                       nonrigid=nonrigid, allow_mirror=mirror, crop=crop,
                       flow_spacing_mm=FLOW_SPACING_MM if flow_spacing_mm is None else flow_spacing_mm,
                       names=[str(s) for s in scans], sample=sample, debug_dir=debug_dir,
                       max_residual_px=max_residual_px, region=region,
                       progress=progress, cancel=cancel, log=log)
    # what was done to a file before it could be used: said, and kept in scanset.json
    read_as = []
    for path, (_, d, info) in zip(scans, loaded[:n]):
        did = {"file": Path(path).name, "dpi": d, "orientation": info["orientation"]}
        if "square_pixels_from_dpi" in info:
            did["square_pixels_from_dpi"] = info["square_pixels_from_dpi"]
        read_as.append(did)
    ss.record["scan_files"] = read_as
    out = write_scanset(ss, output, inputs=[*scans, btf, *([colorchecker] if colorchecker else [])])
    r = ss.record
    data = {"record": r, "lamp_azimuths_deg": list(ss.lamp_azimuths_deg), "scans": scans,
            "colorchecker": colorchecker}
    regs = [g for g in r["registration"] if g.get("method") != "reference"]
    figures = {"size_texels": f"{ss.shape[1]} x {ss.shape[0]}", "pitch_mm": float(ss.pitch_mm),
               "registration_residual_px": max((float(g["residual_px"]) for g in regs), default=0.0),
               "registration_correlation": min((float(g["correlation"]) for g in regs), default=1.0),
               "colour_method": r["colour"]["method"],
               "photometric_consistency_median": float(r["quality"]["photometric_consistency"]["median"]),
               "output_bytes": _size_bytes(out)}
    if "max_dL" in r["colour"]:
        figures["colour_max_dL"] = float(r["colour"]["max_dL"])
    lines = [f"{ss.shape[1]} x {ss.shape[0]} texels at {ss.pitch_mm:g} mm"]
    for did in read_as:
        if did["orientation"] != 1:
            lines.append(f"{did['file']}: turned as its TIFF Orientation {did['orientation']} says, as viewers show it")
        if "square_pixels_from_dpi" in did:
            dx, dy = did["square_pixels_from_dpi"]
            lines.append(f"{did['file']}: {dx:g} x {dy:g} dpi resampled to square pixels at {did['dpi']:g} dpi")
    lines += [f"{Path(n).name}: {g['method']}, residual {g['residual_px']:.3f} px, correlation "
              f"{g['correlation']:.3f}" for n, g in zip(scans, r["registration"]) if g.get("method") != "reference"]
    rig = r["quality"].get("rigid") or {}
    if rig.get("applied"):
        figures.update(scanner_axis_scale=rig["axis_scale"], scanner_axis_skew_deg=rig["axis_skew_deg"])
    lines += [line for line in (rigid_line(r),) if line]
    if "colour_max_dL" in figures:
        lines.append(f"colour: {r['colour'].get('reference')} greys, max dL* {figures['colour_max_dL']:.2f}")
    else:
        lines.append(f"colour: {r['colour']['method']}")
    return StepResult(outputs={"scans": str(out), "record": str(out / "scanset.json")}, figures=figures,
                      lines=lines, seconds=time.perf_counter() - t0, data=data)


def rigid_line(record: dict) -> str | None:
    """What ``btf prepare`` says of the three affines as one rigid set (``quality.rigid``), or None."""
    rig = record.get("quality", {}).get("rigid") or {}
    if rig.get("applied"):
        return (f"one rigid sample: the scanner's axes differ in scale by {100 * rig['axis_scale']:+.2f} % and "
                f"stand {rig['axis_skew_deg']:+.3f} deg off square; the free affines were up to "
                f"{rig['misfit_texels']:.2f} texel from that set")
    if rig.get("why_not"):
        return f"own affine per scan: {rig['why_not']}"
    return None


#: a tile's seams: steps across them (its top view under the matching lights, ``tiling.seams``) above
#: this many times a neighbour step are said (``btf extrapolate --tileable``); the synthetic families
#: join at 0.13-1.24 per axis, a wood's rings bent into themselves at 1.37 (2.76 with --blend 4, 5.63
#: joined straight)
TILE_SEAM_WARN = 1.5


def extrapolate(btf, scans, output, params=None, *, auto: bool = False, format: str | None = None,
                band_texels: int | None = None, progress=None, cancel=None, log=None, scheduler: str | None = None,
                workers: int | None = None) -> StepResult:
    """``btf extrapolate`` on files: the BTF of the whole sample from a sample BTF and a prepared scan set.

    params : :class:`~btf_core.extrapolate.engine.ExtrapolationParams` or a dict of its fields.
    auto : ``btf extrapolate --auto``: locate the sample in the scans, calibrate on the overlap and choose
        w_s, w_c, R and the descriptor by held-out retrieval (``params`` is the fallback when the sample
        is not found; ``params.blend`` is kept).
    band_texels : target texels per band (memory and progress granularity; the engine's default if None).
    progress : reports the search and then the writing as one ``(done, total)`` sequence.
    scheduler, workers : search the bands as tasks of a Dask cluster (:mod:`btf_core.cluster`): a
        running scheduler's address, or a local cluster of N worker processes. The output is the same.
    """
    from .extrapolate.engine import ExtrapolationParams, extrapolate as run, write_extrapolation
    from .files import read
    from .prepare.pipeline import open_scanset
    t0 = time.perf_counter()
    if params is None:
        params = ExtrapolationParams()
    elif isinstance(params, dict):
        params = ExtrapolationParams(**params)
    params.validate()
    settle_inputs(btf, scans)
    sample = read(btf)

    def part(offset):  # the search counts as 0.8 of the step, the writing as 0.2
        if progress is None:
            return None
        return lambda done, total: progress(int(1000 * (offset + (0.8 if offset == 0 else 0.2) * done / max(total, 1))),
                                            1000)

    from . import cluster
    with open_scanset(scans) as s, cluster.session(scheduler, workers, log=log) as client:
        extra = {} if band_texels is None else {"band_texels": int(band_texels)}
        if client is not None:
            extra["bands"] = cluster.band_runner(client, cancel=cancel, log=log)
        if auto:
            from .extrapolate.autoparams import auto_extrapolate
            result = auto_extrapolate(sample, s, params, blend=params.blend, progress=part(0), cancel=cancel,
                                      log=log, **extra)
            params = ExtrapolationParams(**result.record["auto"]["params"])
        else:
            result = run(sample, s, params, progress=part(0), cancel=cancel, log=log, **extra)
    t1 = time.perf_counter()
    paths = write_extrapolation(result, output, format=format, progress=part(0.8), cancel=cancel,
                                inputs=[btf, *scanset_files(scans)])
    r = result.record
    w, h = r["target"]["size_texels"]
    figures = {"size_texels": f"{w} x {h}", "distance_median": r["distance"]["median"],
               "distance_p95": r["distance"]["p95"], "distinct_sample_texels": r["distinct_sample_texels_used"],
               "search": r["search"]["method"], "search_s": round(t1 - t0, 2),
               "write_s": round(time.perf_counter() - t1, 2),
               "output_bytes": sum(_size_bytes(p) for p in paths.values())}
    lines = [f"{w} x {h} texels from a {sample.width} x {sample.height} sample (R = {params.R}, ws = {params.ws:g}, "
             f"wc = {params.wc:g}, {params.descriptor})",
             f"match distance median {figures['distance_median']:.3f}, p95 {figures['distance_p95']:.3f}; "
             f"{figures['distinct_sample_texels']} sample texels used"]
    if r.get("appearance"):
        figures["appearance_weight"] = r["appearance"]["weight"]
        lines.append(f"searched by predicted appearance too (weight {r['appearance']['weight']:g}, learned on the "
                     "overlap)")
    sharpened = (r.get("blend") or {}).get("sharpen")
    if sharpened:
        figures["blend_sharpen"] = sharpened["gain"]
        lines.append(f"blend sharpen: the blend's fine detail times {sharpened['gain']:g} ({sharpened['chosen_by']})")
    if r.get("tiling"):
        t = r["tiling"]
        sx, sy = t["seams"]["columns"], t["seams"]["rows"]
        figures.update(tile_seam_step_ratio=[sx, sy])
        lines.append(f"tileable: {t['size_texels'][0]} x {t['size_texels'][1]} texels, edges joined through "
                     f"{t['overlap_texels'][0]} x {t['overlap_texels'][1]} texels; steps across the seams "
                     f"{sx:.2f} (columns) and {sy:.2f} (rows) times a neighbour step (top view under the "
                     f"matching lights)")
        for axis, wp in (t.get("warp") or {}).items():
            lines.append(f"tileable: the {axis}' seam bends the material by up to {wp['max_shift_texels']} texels "
                         f"(slope {wp['max_slope']:.2f}) so that its structure continues across the edges")
        if max(sx, sy) > TILE_SEAM_WARN:
            lines.append(f"warning: a repeat of this tile will show its seams (steps {max(sx, sy):.1f} times a "
                         "neighbour's): the material's structure (a grain, a print larger than the overlap) does "
                         "not continue across its edges; a larger --tile-overlap may help")
    if auto:
        a = r["auto"]
        figures.update(auto_found=not a.get("fallback"), ws=params.ws, wc=params.wc, R=params.R,
                       descriptor=params.descriptor)
        if a.get("fallback"):
            lines.append(f"auto: sample not found in the scans ({a['location'].get('reason')}); the parameters "
                         "given were used")
        else:
            figures.update(held_out_log_rmse=a["held_out_log_rmse"],
                           paper_held_out_log_rmse=a["paper_defaults_held_out_log_rmse"])
            lines.append(f"auto: held-out log RMSE {a['held_out_log_rmse']:.4f} (paper's defaults "
                         f"{a['paper_defaults_held_out_log_rmse']:.4f})")
    return StepResult(outputs={k: str(v) for k, v in paths.items()}, figures=figures, lines=lines,
                      seconds=time.perf_counter() - t0,
                      data={"record": r, "params": params, "sample_size": (sample.width, sample.height)})


def fit(btf, output, name: str | None = None, *, sheen: str | None = None, format: str = "png", options=None,
        textures=None, progress=None, cancel=None, log=None) -> StepResult:
    """``btf fit`` on files: a Principled-BSDF texture set fitted to a BTF, written into ``output``.

    btf : the BTF file (an extrapolation is fitted on its sample's texels and gathered through its
        index map, so the cost does not grow with the target size).
    name : the texture set's name (file prefix; default: the BTF's file name).
    sheen : "off", "on" or "auto" (cloth); None: the declared default (:class:`~btf_core.params.FitOptions`).
    options : a :class:`~btf_core.params.FitOptions` (overrides ``sheen``).
    textures : a :class:`~btf_core.params.TextureSetOptions`: preset, height encoding, power of two and
        the file format (overrides ``format``).
    """
    from .files import read
    from .fit.fit import FitOptions, fit_btf
    from .fit.textureset import SetFormat, write_texture_set
    t0 = time.perf_counter()
    path = Path(btf)
    if textures is not None:
        textures.validate()  # before the fit, which takes minutes
        format = SetFormat.of(textures)
    opts = options or (FitOptions() if sheen is None else FitOptions(sheen=sheen))
    settle_inputs(path)
    result = fit_btf(read(path), opts, path=path, progress=progress, cancel=cancel, log=log)
    if cancel is not None and cancel():
        raise BTFCancelled("fit cancelled")
    rec = write_texture_set(result, output, name or path.stem, fmt=format, source=path, inputs=[path])
    st = result.stats
    hold = st["holdout"] if st["holdout"]["values"] else st["train"]
    diag = rec["diagnostics"]
    files = [Path(output) / f for f in rec["maps"].values()] + [Path(rec["json"])] + [
        Path(output) / diag[k] for k in ("fit_error", "fit_error_view", "contact_sheet") if k in diag]
    figures = {"size_texels": f"{result.width} x {result.height}", "texels_fitted": st["texels_fitted"],
               "holdout_rmse": float(hold["rmse"]), "holdout_log_rmse": float(hold["log_rmse"]),
               "sheen": result.sheen is not None, "per_texel_ms": float(st["timing_s"]["per_texel_ms"]),
               "fit_error_p99": float(diag["fit_error_view_scale"]) if "fit_error_view_scale" in diag else None,
               "output_bytes": sum(_size_bytes(f) for f in files)}
    lines = [f"texture set {rec['name']}: {result.width} x {result.height} texels ({st['texels_fitted']} fitted)",
             f"held-out ABRDF RMSE {hold['rmse']:.4g}, log RMSE {hold['log_rmse']:.3f}"]
    guarded = st.get("peak_guard", {}).get("texels", 0)
    figures["peak_guarded_texels"] = guarded
    if guarded:
        lines.append(f"{guarded} texels fitted again with a broader highlight: their first fit peaked over "
                     f"{st['peak_guard']['ratio']:g} times the brightest value their pairs showed")
    if "fit_error" in diag:
        lines.append(f"fit-error map {diag['fit_error']} (99th percentile {diag['fit_error_view_scale']:.3f} log "
                     f"RMSE, view {diag['fit_error_view']}), contact sheet {diag['contact_sheet']}")
    return StepResult(outputs={"textureset": rec["json"], "folder": str(output)}, figures=figures, lines=lines,
                      seconds=time.perf_counter() - t0)


# ---- evaluation against the ground truth (btf evaluate) -------------------------------------------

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


def _tiling_of(btf_path) -> dict | None:
    """The ``tiling`` of the record beside ``btf_path`` (``btf extrapolate --tileable``), or None."""
    from .extrapolate.engine import side_paths
    from .jsonfile import read_json
    path = side_paths(btf_path)["record"]
    rec = read_json(path, what="the record of btf extrapolate") if path.is_file() else None
    return rec.get("tiling") if isinstance(rec, dict) and isinstance(rec.get("tiling"), dict) else None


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


def evaluate(file, truth, *, scans=None, sample=None, texels: int = 1024, seed: int = 0,
             paper_baselines: bool = True, render_size=None, contrast_window: int = 32,
             progress=None) -> StepResult:
    """``btf evaluate`` on files: the ABRDF error of an extrapolated BTF against the ground truth of
    ``btf synth`` data, next to the oracle and the baselines (the sample tiled, a random texel, and
    with ``paper_baselines`` the paper's method with colour only and surface only).

    scans : the scan set ``file`` was extrapolated from (default: the folder its record names).
    sample : the sample BTF (default: the truth folder's).
    render_size : (W, H) to also render the cylinder scene of every method and compare with the truth's
        (PSNR, SSIM, MS-SSIM, contrast; ``report["rendering_settings"]`` says how).
    contrast_window : side (texels) of the central window whose top views give every method's
        contrast (high-passed luminance std / the truth's); 0: none.
    Returns ``data["report"]``, the figures of :func:`btf_core.evaluate.evaluate`.
    """
    import numpy as np

    from .evaluate import baseline_maps, evaluate as measure
    from .files import read
    from .synth.truth import load_truth
    t0 = time.perf_counter()
    t = load_truth(truth)
    full = read(file)
    sample_btf = read(sample or Path(truth) / t.record["sample"]["file"])
    geometry = scanset_geometry(file, scans)
    u, v = t.target_positions_mm(geometry)
    tiling = _tiling_of(file)
    if tiling is not None:  # a tile: only its interior is the extrapolation's texels in place
        from .extrapolate.tiling import interior
        x0, y0, x1, y1 = interior(tiling)
        if u.shape != tuple(tiling["from_size_texels"][::-1]) or (full.width, full.height) != (x1, y1):
            raise BTFValueError(f"{file}: a tile of {full.width} x {full.height} texels from "
                                f"{tiling['from_size_texels']} but the scan set has {u.shape[1]} x {u.shape[0]}; "
                                "expected the BTF extrapolated from that scan set")
        full = full.crop(x0, y0, x1 - x0, y1 - y0)
        u, v = u[y0:y1, x0:x1], v[y0:y1, x0:x1]
    if u.shape != (full.height, full.width):
        raise BTFValueError(f"{file}: {full.width} x {full.height} texels but the scan set has "
                            f"{u.shape[1]} x {u.shape[0]}; expected the BTF extrapolated from that scan set")
    methods = {"extrapolated": full, **baseline_maps(sample_btf, full.width, full.height, seed)}
    scans_dir = scans
    if not scans_dir and geometry.get("folder"):  # as the record names it: relative to its own folder
        from .extrapolate.engine import side_paths
        from .publish import resolve_recorded
        scans_dir = resolve_recorded(geometry["folder"], side_paths(file)["record"].parent)
    if paper_baselines and scans_dir and (Path(scans_dir) / "scanset.json").exists():
        # the paper's method with colour only (w_s = 0) and surface only (w_c = 0), at FULL's other settings
        from .extrapolate.engine import ExtrapolationParams, extrapolate as run
        from .prepare.pipeline import open_scanset
        params = _params_of(file)
        with open_scanset(scans_dir) as s:
            for name, change in (("colour only", {"ws": 0.0}), ("surface only", {"wc": 0.0})):
                p = ExtrapolationParams(**{**params, **change, "tileable": False})
                if p.ws or p.wc:
                    im = run(sample_btf, s, p).index_map
                    if tiling is not None:
                        im = im[y0:y1, x0:x1]
                    methods[name] = np.ascontiguousarray(im).reshape(-1)
    r = measure(sample_btf, methods, t, u, v, n_texels=texels, seed=seed, contrast_window=contrast_window,
                progress=progress)
    if render_size:
        from .evaluate import rendering_metrics
        rb = {n: (m if not isinstance(m, np.ndarray) else sample_btf.with_index_map(m, full.width, full.height))
              for n, m in methods.items()}
        r["rendering_settings"] = {}
        r["rendering"] = rendering_metrics(rb, t, u, v, full.pitch_mm or sample_btf.pitch_mm, size=render_size,
                                           settings=r["rendering_settings"])
    m = r["methods"]["extrapolated"]
    lines = [f"{r['texels']} texels x {r['pairs']} light-view pairs: log RMSE {m['log_rmse']:.3f} "
             f"({r['log_ratio_to_oracle']['extrapolated']:.2f} x the oracle's)"
             + (f", contrast {m['contrast']:.2f} of the truth's" if "contrast" in m else "")]
    if tiling is not None:
        r["tiling_interior"] = {"x0": x0, "y0": y0, "x1": x1, "y1": y1}
        lines.append(f"a tile: the interior x {x0}-{x1}, y {y0}-{y1} was compared (the joined bands hold "
                     "texels from the opposite edges)")
    return StepResult(figures={"rmse": m["rmse"], "log_rmse": m["log_rmse"],
                               "log_ratio_to_oracle": r["log_ratio_to_oracle"]["extrapolated"],
                               "contrast": m.get("contrast")},
                      lines=lines, seconds=time.perf_counter() - t0, data={"report": r})


# ---- the reference renderer (btf render) ----------------------------------------------------------

def _read_record(path) -> dict:
    from .errors import BTFFormatError
    from .jsonfile import read_json
    rec = read_json(path, what="a JSON record")
    if not isinstance(rec, dict):
        raise BTFFormatError(f"a JSON {type(rec).__name__}; expected an object", path)
    return rec


def _render_scanset(btf_path, truth_dir, scans, size) -> dict | None:
    """The scan-set record that places a BTF's texels in the truth: ``scans``, else the scan set in the
    extrapolation record ``<BTF stem>.json``, else ``TRUTH/prepared/scanset.json`` when its size is
    the BTF's (the layout ``btf demo`` writes); None when there is none."""
    from .errors import BTFFormatError
    if scans:
        path = Path(scans) / "scanset.json"
        if not path.is_file():
            raise BTFFormatError("no scanset.json: not a folder written by btf prepare", scans)
        return _read_record(path)
    beside = Path(btf_path).with_suffix(".json")
    if beside.is_file():
        rec = _read_record(beside)
        rec = rec.get("scanset") if isinstance(rec, dict) else None
        if isinstance(rec, dict) and rec.get("size_texels"):
            return rec
    prepared = Path(truth_dir) / "prepared" / "scanset.json"
    if prepared.is_file():
        rec = _read_record(prepared)
        if isinstance(rec, dict) and list(rec.get("size_texels") or ()) == list(size):
            return rec
    return None


def render(output, btf=None, *, truth=None, scans=None, scene=None, scene_options=None, exposure=None,
           half: bool = False, beyond: str = "cosine", progress=None) -> StepResult:
    """``btf render`` on files: a BTF, the ground truth of a ``btf synth`` folder, or both, on the
    reference cylinder scene; linear EXR at ``output`` (the truth's at ``<stem>_truth.exr`` when both)
    and an sRGB PNG preview beside each, with one exposure for both.

    scene : a :class:`~btf_core.render.Scene`; None: ``Scene.default_for`` the texture's size with
        ``scene_options``. scans : the scan set the BTF was extrapolated from (which truth texels it shows).
    beyond : the BTF's directions past its outermost sampled ring (:func:`~btf_core.render.render_btf`).
    """
    from .render import Scene, render_btf, render_truth, truth_texel_mapping, write_render
    t_start = time.perf_counter()
    if not btf and not truth:
        raise BTFValueError("render: give a BTF file, --truth DIR, or both")
    if Path(output).suffix.lower() != ".exr":
        raise BTFValueError(f"{output}: expected an .exr output (the PNG preview is written beside it)")
    sample = material = None
    if btf:
        from .files import read
        sample = read(btf)
        if sample.pitch_mm is None:
            raise BTFValueError(f"{btf}: no texel pitch (ppmm is 0); rendering needs the texture's size")
        tex = (sample.width, sample.height, sample.pitch_mm)
    if truth:
        from .synth.truth import load_truth
        material = load_truth(truth)
        if sample is None:
            tex = (*material.size, material.pitch_mm)
    if scene is None:
        scene = Scene.default_for(tex[0] * tex[2], tex[1] * tex[2], **(scene_options or {}))
    texture = {"width_texels": tex[0], "height_texels": tex[1], "pitch_mm": tex[2]}
    out = Path(output)
    jobs = []
    if sample is not None:
        jobs.append(("btf", out))
    if material is not None:
        # Before any rendering, so that a scan set that does not fit writes nothing.
        rec = _render_scanset(btf, truth, scans, tex[:2]) if sample is not None else None
        mapping, how = truth_texel_mapping(material, tex[0], tex[1], rec)
        jobs.append(("truth", out.with_name(out.stem + "_truth.exr") if sample is not None else out))
    lines, outputs = [], {}
    for i, (kind, path) in enumerate(jobs):
        t0 = time.perf_counter()
        part = None if progress is None else (lambda d, t, i=i: progress(i * 1000 + int(1000 * d / max(t, 1)),
                                                                         1000 * len(jobs)))
        if kind == "btf":
            img = render_btf(sample, scene, beyond=beyond, progress=part)
            extra = {"source": str(btf), "beyond": beyond,
                     "evaluation": f"CompressedBTF.decode_at (bilinear, wrapped; barycentric directions; "
                                   f"beyond the outermost ring: {beyond})"}
        else:
            img = render_truth(material, scene, texel_to_mm=mapping, width_texels=tex[0], height_texels=tex[1],
                               pitch_mm=tex[2], progress=part)
            extra = {"source": str(truth), "evaluation": "ground truth (Material.evaluate)", "truth_texels": how}
        # One exposure for both images, so their previews compare.
        _, png, exposure = write_render(img, path, scene, exposure=exposure, texture=texture, extra=extra,
                                        dtype="half" if half else "float")
        outputs[kind], outputs[f"{kind}_preview"] = str(path), str(png)
        lines.append(f"wrote {path} and {png} ({kind}, {scene.width_px} x {scene.height_px}, "
                     f"{time.perf_counter() - t0:.1f} s, max {float(img.max()):.4g}, preview exposure {exposure:.4g}"
                     + (f", truth texels: {how}" if kind == "truth" else "") + ")")
    return StepResult(outputs=outputs, figures={"exposure": exposure}, lines=lines,
                      seconds=time.perf_counter() - t_start)


# ---- scanner capture (btf capture, one scan per call: the panel's buttons) ---------------------------

def list_scanners(progress=None, cancel=None) -> StepResult:
    """``btf scanners``: SANE's devices and plugged-in USB scanners without a working backend."""
    from .capture.devices import list_scanners as scan_bus
    t0 = time.perf_counter()
    report = scan_bus()
    return StepResult(outputs={}, figures={"devices": [d.name for d in report.sane],
                                           "report": report.to_json()},
                      lines=report.lines(), seconds=time.perf_counter() - t0)


def capture_status(folder) -> list[dict]:
    """The guided capture's steps for ``folder``: name, title, instruction, file, and whether captured.

    Reads only ``capture.json`` (no scanner is opened).
    """
    from .capture.session import MANIFEST, STEPS, read_manifest
    folder = Path(folder)
    done = {}
    if (folder / MANIFEST).is_file():
        done = read_manifest(folder).get("scans", {})
    return [{"name": s.name, "title": s.title, "instruction": s.instruction, "file": str(folder / s.filename),
             "captured": isinstance(done.get(s.name), dict) and (folder / s.filename).is_file()} for s in STEPS]


def capture_scan(device: str, output, step: str, *, dpi: float = 1200.0, area_mm=None, lamp_azimuth_deg: float | None = None, lamp_angle_deg: float | None = None, progress=None,
                 cancel=None) -> StepResult:
    """Scan one step (``scan_000`` ... ``scan_270``, ``colorchecker``) of a guided capture into ``output``.

    The capture resumes from the folder's ``capture.json``; scanning a step again replaces its file. The
    scan is written atomically (a failure or a cancel leaves the earlier scans as they were, and the
    error says which scan to repeat).
    """
    from .capture.session import CaptureSession
    t0 = time.perf_counter()
    with CaptureSession(device, output, dpi, area_mm=area_mm, lamp_azimuth_deg=lamp_azimuth_deg,
                        lamp_angle_deg=lamp_angle_deg) as session:
        path = session.scan(step, progress=progress, cancel=cancel)
        remaining = [s.name for s in session.pending]
        s = session.step(step)
        thumb = session.preview(step)
    return StepResult(outputs={"file": str(path), "folder": str(output)},
                      figures={"step": step, "remaining": remaining, "output_bytes": _size_bytes(path)},
                      lines=[f"{s.title}: {Path(path).name}" + (f"; next: {remaining[0]}" if remaining else
                                                                "; capture complete")],
                      seconds=time.perf_counter() - t0, data={"preview": thumb})


# ---- asset libraries (btf library build) ----------------------------------------------------------

def library_material(entry, library_dir, *, progress=None, cancel=None, log=None) -> dict:
    """Prepare, extrapolate and fit one entry into ``LIBRARY_DIR/<slug>/`` (replaced atomically).

    One material of :func:`library_build`. Returns the manifest record of the material (paths
    relative to ``library_dir``) without its keys.
    """
    from .library import check_material_folder
    from .params import FitOptions
    from .publish import output_set
    lib = Path(library_dir)
    t0 = time.perf_counter()
    from .params import TextureSetOptions
    fit_kw = dict(entry.fit)
    tex_fields = {f.name for f in dataclasses.fields(TextureSetOptions)}
    textures = TextureSetOptions(**{k: fit_kw.pop(k) for k in list(fit_kw) if k in tex_fields})
    steps = {}
    folder = lib / entry.slug
    check_material_folder(entry, folder)
    with output_set(folder, "material") as tmp:
        if entry.kind == "extrapolated":
            btf = entry.inputs["extrapolated"]
        else:
            scans = entry.inputs.get("scanset")
            if entry.kind == "scans":
                r = prepare(entry.inputs["scans"], entry.inputs["btf"], tmp / "scans",
                            colorchecker=entry.inputs.get("colorchecker"), progress=progress, cancel=cancel,
                            log=log, **entry.prepare)
                steps["prepare"] = r.figures
                scans = r.outputs["scans"]
            r = extrapolate(entry.inputs["btf"], scans, tmp / f"{entry.slug}.btf", dict(entry.extrapolate),
                            progress=progress, cancel=cancel, log=log)
            steps["extrapolate"] = r.figures
            btf = r.outputs["btf"]
        r = fit(btf, tmp / "textures", entry.slug, textures=textures, options=FitOptions(**fit_kw),
                progress=progress, cancel=cancel, log=log)
        steps["fit"] = r.figures
        ts_name = Path(r.outputs["textureset"]).name
    return {"name": entry.name, "slug": entry.slug, "kind": entry.kind,
            "textureset": f"{entry.slug}/textures/{ts_name}", "blend": f"{entry.slug}/{entry.slug}.blend",
            "asset": entry.metadata(), "figures": steps, "core_seconds": round(time.perf_counter() - t0, 2),
            "built": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def library_material_outcome(entry, library_dir, *, cancel=None, log=None) -> tuple[str, object, float]:
    """:func:`library_material` with the material's own failure (any :class:`~btf_core.errors.BTFError`
    or a Python error in a step) caught: ``("built", record, seconds)`` or ``("failed", message,
    seconds)``; a cancel raises. One material of a local build and of a cluster's."""
    t0 = time.perf_counter()
    try:
        rec = library_material(entry, library_dir, cancel=cancel, log=log)
    except BTFCancelled:
        raise
    except Exception as err:  # reported with the entry's name; the others go on
        msg = str(err) if isinstance(err, BTFError) else f"{type(err).__name__}: {err}"
        return "failed", msg, time.perf_counter() - t0
    return "built", rec, time.perf_counter() - t0


def library_build(catalog_path, library_dir, *, pack: bool = False, progress=None, cancel=None, log=None,
                  scheduler: str | None = None, workers: int | None = None):
    """The core part of ``btf library build``: plan, then prepare/extrapolate/fit what changed.

    One material's failure (any :class:`~btf_core.errors.BTFError` or a Python error in a step) is
    recorded in its row and the next one goes on; a cancel stops the whole build. Writes the
    manifest (after every material, so an interrupted build keeps what it finished) and the
    catalogs file. The Blender part is due for ``report.pending``.

    progress : ``progress(done, total, name)`` per material (materials done out of all to build).
    scheduler, workers : build the materials as tasks of a Dask cluster (:mod:`btf_core.cluster`): a
        running scheduler's address, or a local cluster of N worker processes; the materials then
        finish in any order, and their rows keep the catalog's.
    """
    from . import cluster
    from .library import (BuildReport, Row, load_catalog, plan, read_manifest, write_catalogs,
                          write_manifest)
    t0 = time.perf_counter()
    log = log or (lambda line: None)
    cat = load_catalog(catalog_path)
    lib = Path(library_dir).resolve()
    lib.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(lib)
    items = plan(cat, manifest, library_dir=lib, pack=pack)
    rows = [Row(name, "invalid", note=msg) for name, msg in cat.problems]
    for name, msg in cat.problems:
        log(f"skipped: {msg}")
    pending = []
    todo = [it for it in items if it.action == "build"]
    outcome = {}  # slug -> its row, in the plan's order below

    def finished(it, status, value, seconds):
        e = it.entry
        if status == "failed":
            outcome[e.slug] = Row(e.name, "failed", seconds, value)
            log(f"failed: {e.name}: {value}")
            # an earlier build's record (and folder, untouched by the failed one) stays: the old
            # asset is still valid, and its hash no longer matches, so the next build tries again
            return
        value.update(hash=it.hash, pending_asset_key=it.asset_key, pack=bool(pack))
        manifest["materials"][e.slug] = value
        write_manifest(lib, manifest)
        outcome[e.slug] = Row(e.name, "built", seconds, it.reason)
        pending.append(e.slug)

    for it in items:
        e = it.entry
        if it.action == "skip":
            outcome[e.slug] = Row(e.name, "skipped", note=it.reason)
        elif it.action == "assets":
            rec = dict(manifest["materials"][e.slug], asset=e.metadata(), name=e.name)
            rec.update(pending_asset_key=it.asset_key, pack=bool(pack))
            manifest["materials"][e.slug] = rec
            outcome[e.slug] = Row(e.name, "assets", note=it.reason)
            pending.append(e.slug)
    with cluster.session(scheduler, workers, log=log) if todo else contextlib.nullcontext() as client:
        if client is None:
            for i, it in enumerate(todo):
                if progress is not None:
                    progress(i, len(todo), it.entry.name)
                log(f"building {it.entry.name} ({it.reason})")
                finished(it, *library_material_outcome(it.entry, lib, cancel=cancel, log=log))
        else:
            by_slug = {it.entry.slug: it for it in todo}
            for it in todo:
                log(f"building {it.entry.name} ({it.reason}) on the cluster")
            run = cluster.material_runner(client, library_material_outcome, cancel=cancel)
            for n, (entry, status, value, lines, seconds) in enumerate(run([it.entry for it in todo], lib)):
                for line in lines:
                    log(line)
                finished(by_slug[entry.slug], status, value, seconds)
                if progress is not None:  # the materials finish in any order: each is named as it does
                    progress(n, len(todo), f"{entry.name}: {status} on the cluster")
    rows += [outcome[it.entry.slug] for it in items]
    if progress is not None:
        progress(len(todo), len(todo), "")
    write_manifest(lib, manifest)
    write_catalogs(lib, [m["asset"]["category"] for m in manifest["materials"].values() if m["asset"]["category"]])
    return BuildReport(lib, rows, pending, time.perf_counter() - t0)


def library_core(catalog, output, *, pack: bool = False, progress=None, cancel=None, log=None,
                 scheduler: str | None = None, workers: int | None = None) -> StepResult:
    """The core part of ``btf library build``: prepare, extrapolate and fit every material that is new
    or changed. The Blender part (materials, previews, .blend files) is due for ``data["report"].pending``.
    """
    t0 = time.perf_counter()
    report = library_build(catalog, output, pack=pack, cancel=cancel, log=log, scheduler=scheduler, workers=workers,
                           progress=None if progress is None else (lambda d, t, name: progress(d, max(t, 1))))
    counts = {}
    for row in report.rows:
        counts[row.status] = counts.get(row.status, 0) + 1
    return StepResult(outputs={"library": str(report.library_dir)},
                      figures={**counts, "pending": len(report.pending)},
                      lines=[f"{r.name}: {r.status}" + (f" ({r.note})" if r.note else "") for r in report.rows],
                      seconds=time.perf_counter() - t0, data={"report": report})
