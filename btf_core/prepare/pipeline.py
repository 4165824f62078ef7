"""``btf prepare``: four raw scans -> an aligned, colour-corrected scan set at the BTF's pitch.

Steps (docs/method.md sections 3-4): colour-correct each scan to linear reflectance (eq. 2, fitted on the
ColorChecker grey row or given); register scans 1-3 onto scan 0 (rotation by a multiple of 90
degrees, then an affine sub-pixel fit, on a printed fiducial when there is one; optionally a smooth
non-rigid residual on chromaticity); crop to the material that all four scans cover; resample to
the BTF's texel pitch; derive each scan's lamp azimuth in the common frame from the lamp's azimuth
in scan 0 and the transform registration found.

The common frame is scan 0's: x to the right, y up in the image, azimuths counter-clockwise from +x.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BTFCancelled, BTFError, BTFFormatError, BTFValueError
from ..util import map_threads, one_blas_thread
from . import checks, colour_fit, register, resample, rigid, sample_trial
from . import lamp_matched as lamp_matched_mod
# the scan-area geometry, here for the callers that import it from the pipeline
from .masks import (LID_BORDER_FRACTION, lamp_azimuth_in_reference, largest_rectangle,  # noqa: F401
                    lid_border_fraction, material_mask, outline_band)

FORMAT = "btf-scanset"
VERSION = 1
#: Default node spacing of the non-rigid flow, mm of the sample. A sample laid on the glass again
#: deforms over centimetres; a grid of a fixed share of the image instead resolved a small sample's
#: lamp-dependent colour shifts as motion (20 mm leather at 254 dpi with 1.9 mm nodes: 0.92 px off
#: on the scan of opposite lamp; with 4.6 mm nodes 0.70 px).
FLOW_SPACING_MM = 4.5
IMAGE_NAMES = ("scan_0.exr", "scan_90.exr", "scan_180.exr", "scan_270.exr")


@dataclass
class ScanSet:
    """Four aligned scans of the whole sample at the BTF's texel pitch, in linear reflectance.

    images : four (height, width, 3) float32 arrays, texel row 0 at the top.
    lamp_azimuths_deg : azimuth of the lamp for each image in the common frame (x right, y up).
    lamp_angle_deg : the lamp's angle from the surface normal.
    pitch_mm : texel pitch (the BTF's).
    record : everything else that goes into scanset.json (transforms, colour fit, quality).
    """

    images: list
    lamp_azimuths_deg: list
    lamp_angle_deg: float
    pitch_mm: float
    record: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.images[0].shape[:2]

    def rows(self, y0: int, y1: int) -> list:
        """Rows ``y0 .. y1 - 1`` of the four images: four (y1 - y0, W, 3) arrays (views, no copy)."""
        return [im[y0:y1, :, :3] for im in self.images]


def photometric_consistency(images, mask=None) -> dict:
    """|I0 + I180 - I90 - I270| / (I0 + I90 + I180 + I270) on luminance: near 0 for aligned scans
    of a Lambertian surface under a symmetric lamp (opposite lamps sum to the same shading)."""
    lum = [im.mean(axis=2) for im in images]
    s = lum[0] + lum[1] + lum[2] + lum[3]
    d = np.abs(lum[0] + lum[2] - lum[1] - lum[3]) / np.maximum(s, 1e-6)
    keep = s > 0.05 * np.median(s)  # away from shadows
    if mask is not None:
        keep &= mask
    v = d[keep] if keep.any() else d.reshape(-1)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


@one_blas_thread
def prepare_scans(scans, dpis, pitch_mm: float, *, colorchecker=None, colorchecker_name: str = "colorchecker",
                  correction=None, reference: str = "paper", lamp_azimuth_deg: float = 90.0,
                  lamp_angle_deg: float = 30.0, nonrigid: bool = False, allow_mirror: bool = False,
                  crop: str = "material", flow_spacing_mm: float = FLOW_SPACING_MM, names=None, progress=None,
                  cancel=None, log=None, sample=None, debug_dir=None, max_residual_px: float | None = None,
                  region=None) -> ScanSet:
    """Prepare four scans given as arrays (the library form of ``btf prepare``).

    Parameters
    ----------
    scans : four (H, W, 3) float arrays of raw scanner values in [0, 1], in the order taken
        (0, 90, 180, 270 degrees of clockwise turning).
    dpis : their resolutions, dots per inch.
    pitch_mm : the BTF's texel pitch (1 / ppmm).
    colorchecker : optional (H, W, 3) raw scan of the six grey patches; fits eq. 2 per channel.
    correction : optional ``(offset, gain, gamma)`` per channel, instead of a ColorChecker. With
        neither, the raw values are used as they are (and the record says so).
    reference : grey reflectances to fit against: "paper" or "colour-science-2014".
    lamp_azimuth_deg : azimuth of the lamp in scan 0's image frame (x right, y up), degrees.
    lamp_angle_deg : the lamp's angle from the normal, degrees.
    crop : "material" (the largest rectangle of material that all four scans cover) or "overlap"
        (the largest rectangle that all four cover, background included).
    flow_spacing_mm : node spacing of the non-rigid flow (``nonrigid``), mm of the sample.
    sample : the sample BTF (a CompressedBTF), optional: scan 0 is compared with it (:mod:`.checks`).
    max_residual_px : the largest acceptable registration residual, scan pixels (None: the method's
        default); a larger one accepts a known-imperfect capture, and the record says so.
    region : ``(x, y, width, height)`` in scan 0's pixels, or :func:`.checks.parse_region`'s tuple
        (pixels or mm), or None: register on this part of scan 0 only (the sample, when it lies on a
        printed board or under a lid with reflections).
    """
    names = list(names or [f"scan {i}" for i in range(4)])

    def step(done, total, what):
        if cancel is not None and cancel():
            raise BTFCancelled("scan preparation cancelled")
        if progress is not None:
            progress(done, total)
        if log is not None and what:
            log(what)

    if len(scans) != 4 or len(dpis) != 4:
        raise BTFValueError(f"{len(scans)} scans given; expected four (0, 90, 180, 270 degrees)")
    if pitch_mm <= 0:
        raise BTFValueError(f"BTF pitch {pitch_mm} mm: expected > 0 (is the BTF's ppmm set?)")
    dpis = [float(d) for d in dpis]
    for n, d in zip(names, dpis):
        if abs(d - dpis[0]) > 0.01 * dpis[0]:
            raise BTFValueError(f"{n}: {d:g} dpi but {names[0]} has {dpis[0]:g}; expected all four at one resolution")
    shapes = [np.asarray(s).shape for s in scans]
    for n, sh in zip(names, shapes):
        if len(sh) != 3 or sh[2] != 3:
            raise BTFValueError(f"{n}: shape {sh}; expected (H, W, 3)")
        a, b = sorted(sh[:2]), sorted(shapes[0][:2])
        if abs(a[0] - b[0]) > 0.1 * b[0] or abs(a[1] - b[1]) > 0.1 * b[1]:
            raise BTFValueError(f"{n}: {sh[1]} x {sh[0]} pixels against {shapes[0][1]} x {shapes[0][0]} for "
                                f"{names[0]}: more than a turn and a small misregistration can explain")
    if not (np.isfinite(flow_spacing_mm) and flow_spacing_mm > 0):
        raise BTFValueError(f"flow spacing {flow_spacing_mm} mm: expected a positive number of millimetres")
    # Refusals before any work; warnings go into the record and the log.
    warnings, checked = checks.check_inputs(scans, dpis, pitch_mm, lamp_azimuth_deg=lamp_azimuth_deg,
                                            lamp_angle_deg=lamp_angle_deg, flow_spacing_mm=flow_spacing_mm,
                                            max_residual_px=max_residual_px, names=names,
                                            sample_shape=None if sample is None else (sample.height, sample.width))
    # At least three nodes across the shorter side.
    spacing_px = min(flow_spacing_mm * dpis[0] / 25.4, (min(shapes[0][:2]) - 1) / 2.0)
    total = 8
    # 1. colour
    step(0, total, "colour correction")
    if colorchecker is not None:
        patches = colour_fit.find_grey_patches(np.asarray(colorchecker, np.float32), source=colorchecker_name,
                                               debug_dir=debug_dir)
        refl = colour_fit.REFERENCES.get(reference)
        if refl is None:
            raise BTFValueError(f"grey reference {reference!r}; expected one of {', '.join(colour_fit.REFERENCES)}")
        fit = colour_fit.fit_response(patches.means, refl, reference_name=reference)
        o, m, g = fit.offset, fit.gain, fit.gamma
        colour_rec = {"method": "colorchecker", "file": colorchecker_name, **fit.to_json()}
        if fit.warning and log:
            log(f"warning: {fit.warning}")
    elif correction is not None:
        o, m, g = (np.asarray(v, np.float64).reshape(3) for v in correction)
        colour_rec = {"method": "given", "offset": o.tolist(), "gain": m.tolist(), "gamma": g.tolist()}
    else:
        o, m, g = np.zeros(3), np.ones(3), np.ones(3)
        colour_rec = {"method": "none", "note": "raw scanner values used as linear; give --colorchecker or "
                                                "--correction for a measured response"}
    lin = map_threads(lambda s: colour_fit.apply_correction(np.asarray(s, np.float32), o, m, g).astype(np.float32),
                      scans)
    if sample is not None and getattr(sample, "n_channels", 3) == 3:
        w, checked["sample"] = checks.check_against_sample(sample, lin[0], dpis[0], pitch_mm, lamp_azimuth_deg,
                                                           lamp_angle_deg, names[0],
                                                           calibrated=colour_rec["method"] != "none")
        warnings += w
    if log is not None:
        for w in warnings:
            log(f"warning: {w}")

    # 2. registration onto scan 0: the three are independent, and OpenCV and numpy release the GIL
    # (1200 dpi, 2 cores: 17 s one after another, 11.4 s side by side, the same matrices).
    ref = lin[0]
    warped = [ref]
    valid = [np.ones(ref.shape[:2], bool)]
    px_per_texel = pitch_mm * dpis[0] / 25.4
    registration_region = region  # ("region" below is the crop's)
    reg_mask = None if region is None else checks.region_mask(region, ref.shape[:2], dpis[0], names[0])
    fid = register.detect_fiducial(ref)
    lid_frac = lid_border_fraction(ref)
    lid_seen = lid_frac >= LID_BORDER_FRACTION
    # Without a carrier and a flow, the opposite scan is registered onto its prediction from the
    # other three under its own lamp, and every scan is judged against its prediction (lamp_matched).
    lamp_matched = fid is None and not nonrigid
    if log is not None:
        log(f"registering {', '.join(names[1:])}" + (" (lamp-matched)" if lamp_matched else ""))

    def register_one(i):
        try:
            # With a non-rigid warp the affine alone leaves pixels of local misfit: the residual is
            # checked once the flows are final (below), not on the affine.
            # "Same sample" is decided once all four are registered (lamp_matched.accept).
            return register.register(ref, lin[i], nonrigid=nonrigid, allow_mirror=allow_mirror, mask=reg_mask,
                                     max_residual_px=float("inf") if nonrigid else max_residual_px,
                                     min_correlation=-np.inf, flow_spacing_px=spacing_px, cancel=cancel)
        except BTFCancelled:
            raise
        except BTFError as e:
            raise BTFValueError(f"{names[i]}: registration onto {names[0]} failed: {e}") from None

    finished = []

    def registered(index):
        finished.append(index)
        step(len(finished), total, None)

    trial_rec = {"run": False, "why_not": "a printed carrier or a non-rigid flow" if not lamp_matched else
                 "the lid around the sample anchors the fit" if lid_seen else "no sample BTF given"}

    def trial(found):
        # Without a lid nothing in the scans ties their texture to the sample's place: the sample's
        # own images show whether this material's shading fools the registration (sample_trial).
        if log is not None:
            log("registering the sample's own images under the scans' lamps (no lid to anchor the scans)")
        rec = sample_trial.trial_on_sample(sample, found, lamp_azimuth_deg=lamp_azimuth_deg,
                                           lamp_angle_deg=lamp_angle_deg, cancel=cancel, px_per_texel=px_per_texel)
        trial_rec.clear()
        trial_rec.update(run=True, **rec)
        floors = sample_trial.floors_px(rec, px_per_texel)
        if floors and log is not None:
            parts = ", ".join(f"{names[k]} {rec['scans'][k]['lamp_part_texels']:.2f}" for k in sorted(floors))
            log(f"the lamp moves this material's shading as a shift of its texture (on the sample's own images, "
                f"texels: {parts}): the residuals are at least {sample_trial.FLOOR_MARGIN:g} times that")
        return floors

    # Three threads even on two cores: the tasks are alike, and the third would otherwise run alone
    # (11.4 s against 13 s on two); fewer where free memory is short.
    if lamp_matched:
        usable = sample is not None and getattr(sample, "n_channels", 3) == 3
        if sample is not None and not usable:
            trial_rec["why_not"] = "the sample BTF does not have three colour channels"
        regs, warped, valid = lamp_matched_mod.register_series(
            lin, names, mask=reg_mask, outline=outline_band(ref, dpis[0]) if lid_seen else None,
            lamp_azimuth_deg=lamp_azimuth_deg,
            allow_mirror=allow_mirror, cancel=cancel, max_residual_px=max_residual_px,
            threads=register.scan_threads(3, ref.shape), px_per_texel=px_per_texel,
            trial=trial if usable else None)
        step(3, total, None)
    else:
        regs = [None] + map_threads(register_one, range(1, 4), threads=register.scan_threads(3, ref.shape),
                                    done=registered)
    # Without a carrier the residual is measured on gradient magnitude, whose own lamp bias is a
    # length on the sample (tens of micrometres), and a warped sample keeps about that much after
    # the flow: the limit is half a texel of the output where that is more than the fixed one
    # (1200 dpi leather at 0.1 mm: flows 1.2-1.8 px off, residuals 0.6-1.1 px, limit 2.4 px).
    nonrigid_limit = register.residual_limit_px(px_per_texel)
    any_fid = any(r.method.startswith("fiducial") for r in regs[1:])
    if nonrigid:
        for i in range(1, 4):
            r = regs[i]
            if r.details.get("flow_aperture_rejected"):
                # The residual is as blind along a grain as the flow (and so is the lamp flow's
                # refit): only an error is honest here.
                raise BTFValueError(f"{names[i]}: no non-rigid registration onto {names[0]} can be trusted: "
                                    f"{r.details['flow'].removeprefix('rejected: ')}. Prepare without --nonrigid "
                                    f"(the affine alone leaves a residual of {r.residual_px:.3f} px) or flatten the "
                                    f"sample")
        # The flows of the three turned scans together tell whether the chromaticity moves with the
        # lamp (leather-like materials); only then are they refitted with that displacement removed.
        try:
            regs[1:] = register.refine_flows(ref, lin[1:], regs[1:], flow_spacing_px=spacing_px,
                                             max_residual_px=None if any_fid else nonrigid_limit, cancel=cancel)
        except BTFCancelled:
            raise
        except BTFError as e:
            raise BTFValueError(f"non-rigid refinement of {', '.join(names[1:])} onto {names[0]} failed: {e}") from None
        for i in range(1, 4):
            r = regs[i]
            limit = register.MAX_RESIDUAL_PX if r.method.startswith("fiducial") else nonrigid_limit
            if not r.residual_px <= limit:
                raise BTFValueError(f"{names[i]}: registration onto {names[0]} failed: alignment residual "
                                    f"{r.residual_px:.3f} px (max {limit:.3g}) with the non-rigid flow, correlation "
                                    f"{r.correlation:.3f}, method {r.method}; {r.details.get('flow', '')}")
    if not lamp_matched:
        for w, v in map_threads(lambda i: register.warp(lin[i], regs[i], ref.shape[:2]), range(1, 4)):
            warped.append(w)
            valid.append(v)
        if not nonrigid:  # one rigid sample through one scanner (rigid.py); a flow keeps its own affine
            regs, warped, valid = rigid.apply_rigid_warped(lin, regs, warped, valid, px_per_texel, mask=reg_mask)
        regs = lamp_matched_mod.accept(regs, warped, valid, names, mask=reg_mask, lamp_matched_residual=False,
                                       carrier=fid, precision_floor=not nonrigid, max_residual_px=max_residual_px)

    checks.check_turns(regs, names)

    # 3. crop
    step(4, total, "cropping")
    all_valid = np.logical_and.reduce(valid)
    if crop == "material":
        region = material_mask(ref, fid) & all_valid
    elif crop == "overlap":
        region = all_valid
    else:
        raise BTFValueError(f"crop {crop!r}; expected 'material' or 'overlap'")
    f = 4  # the rectangle search runs on a coarser grid: O(pixels) in Python otherwise
    coarse = region[: region.shape[0] // f * f, : region.shape[1] // f * f]
    coarse = coarse.reshape(coarse.shape[0] // f, f, coarse.shape[1] // f, f).all(axis=(1, 3))
    cx, cy, cw, ch = largest_rectangle(coarse)
    x0, y0, wpx, hpx = cx * f, cy * f, cw * f, ch * f
    if wpx * hpx == 0:
        raise BTFValueError("the four scans have no common material region; check that they show the same sample")
    # What the crop kept of what all four scans cover, so that no material is dropped unsaid.
    cov = all_valid[: all_valid.shape[0] // f * f, : all_valid.shape[1] // f * f]
    cov = cov.reshape(cov.shape[0] // f, f, cov.shape[1] // f, f).all(axis=(1, 3))
    vx, vy, vw, vh = (v * f for v in largest_rectangle(cov))
    kept = wpx * hpx / max(vw * vh, 1)
    if crop == "overlap":
        why = "crop 'overlap': the largest rectangle all four scans cover"
    elif not lid_seen:
        why = (f"no lid visible ({lid_frac:.0%} of {names[0]}'s border lid-like, under "
               f"{LID_BORDER_FRACTION:.0%}): the material fills the scans, cropped to what all four cover")
    else:
        why = "lid around the sample: the largest rectangle of material that all four scans cover"
    coverage = {"common_px": {"x0": vx, "y0": vy, "width": vw, "height": vh},
                "kept_fraction": round(float(kept), 4), "lid_visible": bool(lid_seen),
                "lid_border_fraction": round(lid_frac, 4), "reason": why}
    if log is not None:
        log(f"crop: {wpx} x {hpx} px kept of the {vw} x {vh} px that all four scans cover ({kept:.0%}); {why}")

    # 4. resample to the BTF pitch
    step(5, total, "resampling")
    texel_px = pitch_mm * dpis[0] / 25.4
    out_w, out_h = int(wpx / texel_px), int(hpx / texel_px)
    if min(out_w, out_h) < 1:
        raise BTFValueError(f"the common region of {wpx} x {hpx} pixels is smaller than one texel of {pitch_mm} mm")
    images = [resample.resample_to_pitch(w[y0:y0 + hpx, x0:x0 + wpx], dpis[0], pitch_mm,
                                         out_shape=(out_h, out_w)).astype(np.float32) for w in warped]

    # 5. lamp azimuths, quality
    step(6, total, "quality checks")
    az = [float(lamp_azimuth_deg)]
    for reg in regs[1:]:
        az.append(lamp_azimuth_in_reference(lamp_azimuth_deg, reg.matrix))
    az = [((a + 180.0) % 360.0) - 180.0 for a in az]
    cons = photometric_consistency([w[y0:y0 + hpx, x0:x0 + wpx] for w in warped])
    record = {
        "format": FORMAT, "version": VERSION,
        "warnings": warnings, "checks": checked,
        "pitch_mm": pitch_mm, "size_texels": [out_w, out_h], "files": list(IMAGE_NAMES),
        "sources": names, "source_dpi": dpis[0],
        "frame": "scan 0's image frame: x right, y up; azimuths counter-clockwise from +x, degrees",
        "lamp": {"azimuth_deg_in_scan_0": float(lamp_azimuth_deg), "angle_deg": float(lamp_angle_deg)},
        "lamp_azimuths_deg": az,
        "registration": [{"method": "reference"}] + [r.to_json() for r in regs[1:]],
        "crop_px": {"x0": x0, "y0": y0, "width": wpx, "height": hpx, "mode": crop, "coverage": coverage},
        "colour": colour_rec,
        "quality": {"photometric_consistency": cons,
                    "worst_residual_px": max(r.residual_px for r in regs[1:]),
                    "max_residual_px": max_residual_px,  # given by the user (None: the method's default)
                    "registration_region": None if registration_region is None else list(registration_region),
                    "lamp_matched": lamp_matched,
                    "sample_trial": trial_rec,
                    # The output is read at the BTF's pitch: a residual matters as a share of a texel.
                    "source_px_per_texel": texel_px,
                    "worst_residual_texels": max(r.residual_px for r in regs[1:]) / texel_px,
                    "worst_correlation": min(r.correlation for r in regs[1:]),
                    "rigid": {k: v for k, v in regs[1].details.get("rigid", {}).items()
                              if k in ("applied", "axis_scale", "axis_skew_deg", "rotations_deg", "misfit_texels",
                                       "why_not")},
                    "nonrigid": (regs[1].details.get("lamp_model") if nonrigid else None),
                    "flow_spacing_mm": float(flow_spacing_mm) if nonrigid else None},
    }
    step(8, total, None)
    return ScanSet(images, az, float(lamp_angle_deg), float(pitch_mm), record)


def write_scanset(scanset: ScanSet, out_dir, *, inputs=()) -> Path:
    """Write the images (linear float EXR) and ``scanset.json`` into ``out_dir`` as one output set
    (:func:`btf_core.publish.output_set`, named ``scanset``): they appear together or not at all, and
    files in the folder that this tool did not write (``inputs`` among them) are never replaced."""
    from ..imageio import write_image
    from ..publish import output_set
    out = Path(out_dir)
    with output_set(out, "scanset", inputs=inputs) as tmp:
        for name, img in zip(IMAGE_NAMES, scanset.images):
            write_image(tmp / name, img, dtype="float")
        rec = dict(scanset.record, lamp_azimuths_deg=list(scanset.lamp_azimuths_deg),
                   lamp={**scanset.record.get("lamp", {}), "angle_deg": scanset.lamp_angle_deg},
                   pitch_mm=scanset.pitch_mm)
        (tmp / "scanset.json").write_text(json.dumps(rec, indent=1))
    return out


def _read_record(folder: Path):
    """The record of a scan set and the fields every reader uses, each checked for type and range: a
    damaged or hand-edited ``scanset.json`` is one error naming the field, never a Python exception."""
    from ..jsonfile import Fields, read_json
    path = folder / "scanset.json"
    if not path.is_file():
        raise BTFFormatError("no scanset.json: not a folder written by btf prepare", folder)
    rec = read_json(path, what="the record of a scan set written by btf prepare")
    F = Fields(path)
    F.dict(rec, None)
    if rec.get("format") != FORMAT:
        F.fail("format", rec.get("format"), repr(FORMAT))
    F.int(rec.get("version", VERSION), "version", 1, VERSION)
    files = F.list(F.get(rec, "files", "files"), "files", 4, 4)
    for i, name in enumerate(files):
        F.file_name(name, f"files[{i}]")
    az = F.reals(F.get(rec, "lamp_azimuths_deg", "lamp_azimuths_deg"), "lamp_azimuths_deg", (4,), -360.0, 360.0,
                 "lamp azimuths in degrees").tolist()
    pitch = F.real(F.get(rec, "pitch_mm", "pitch_mm"), "pitch_mm", 1e-6, 1e6, "a texel pitch in mm")
    lamp = F.dict(F.get(rec, "lamp", "lamp"), "lamp")
    angle = F.real(F.get(lamp, "angle_deg", "lamp.angle_deg"), "lamp.angle_deg", 0.0, 89.9,
                   "a lamp angle from the surface normal in degrees")
    # read by btf evaluate and btf render to place the texels in the ground truth
    if "size_texels" in rec:
        for i, n in enumerate(F.list(rec["size_texels"], "size_texels", 2, 2)):
            F.int(n, f"size_texels[{i}]", 1, 1 << 24)
    if "source_dpi" in rec:
        F.real(rec["source_dpi"], "source_dpi", 1e-3, 1e6, "a scan resolution in dpi")
    if "crop_px" in rec:
        crop = F.dict(rec["crop_px"], "crop_px")
        for key in ("x0", "y0", "width", "height"):
            F.int(F.get(crop, key, f"crop_px.{key}"), f"crop_px.{key}", 0, 1 << 31)
    return rec, files, az, pitch, angle


def read_scanset(folder) -> ScanSet:
    """Read a prepared scan set written by :func:`write_scanset` into memory."""
    from ..imageio import read_image
    folder = Path(folder)
    rec, files, az, pitch, angle = _read_record(folder)
    images = []
    for name in files:
        img, _ = read_image(folder / name)
        if images and img.shape != images[0].shape:
            raise BTFFormatError(f"{img.shape}; expected {images[0].shape} like {files[0]}", folder / name)
        images.append(img[:, :, :3])
    return ScanSet(images, az, angle, pitch, rec)


class ScanFiles:
    """A prepared scan set read lazily, in bands of rows (for targets larger than memory).

    Has the attributes of :class:`ScanSet` except ``images``; :meth:`rows` reads from the files.
    """

    def __init__(self, folder):
        import OpenImageIO as oiio
        self.folder = Path(folder)
        self.record, files, self.lamp_azimuths_deg, self.pitch_mm, self.lamp_angle_deg = _read_record(self.folder)
        self._inputs = []
        shape = None
        for name in files:
            path = self.folder / name
            inp = oiio.ImageInput.open(str(path))
            if inp is None:
                self.close()
                raise BTFFormatError(f"OpenImageIO cannot read it ({oiio.geterror()})", path)
            spec = inp.spec()
            if spec.nchannels < 3:
                inp.close()
                self.close()
                raise BTFFormatError(f"{spec.nchannels} channels; expected RGB", path)
            if shape is not None and (spec.height, spec.width) != shape:
                inp.close()
                self.close()
                raise BTFFormatError(f"{spec.width} x {spec.height}; expected {shape[1]} x {shape[0]} like "
                                     f"{files[0]}", path)
            shape = (spec.height, spec.width)
            self._inputs.append((inp, path))
        self.shape = shape
        self.files = files

    def rows(self, y0: int, y1: int) -> list:
        import OpenImageIO as oiio
        out = []
        for inp, path in self._inputs:
            data = inp.read_scanlines(0, 0, int(y0), int(y1), 0, 0, 3, oiio.FLOAT)
            if data is None:
                raise BTFFormatError(f"reading rows {y0}-{y1} failed ({inp.geterror()})", path)
            out.append(np.asarray(data, np.float32).reshape(y1 - y0, self.shape[1], 3))
        return out

    def close(self) -> None:
        for inp, _ in self._inputs:
            inp.close()
        self._inputs = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_scanset(folder) -> ScanFiles:
    """Open a prepared scan set for reading in bands (see :class:`ScanFiles`)."""
    return ScanFiles(folder)
