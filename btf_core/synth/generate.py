"""``btf synth``: write a complete synthetic capture of one procedural material.

What a run writes to its output folder:

* ``sample.btf``: the "measured" patch, a Bonn DFMF file compressed with the streamed SVD;
* ``scan_0.tif``, ``scan_90.tif``, ``scan_180.tif``, ``scan_270.tif``: four flatbed scans of the
  whole sample, turned 90 degrees clockwise between scans (16-bit RGB TIFF with dpi);
* ``colorchecker.tif``: the six grey patches of a ColorChecker scanned through the same response;
* ``truth.json``: everything needed to evaluate the true ABRDF anywhere (see :mod:`.truth`);
* ``preview.png`` (with ``preview=True``): a contact sheet of the sample, the scans and the greys.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import argtypes, colour, filenames
from ..build import build_compressed
from ..errors import BTFValueError
from ..io_bonn import write_btf
from ..params import check_ranges, param
from ..sampling import sampling_by_name
from . import materials as mat
from . import scanner as scn

SCAN_NAMES = filenames.SCANS
TRUTH_VERSION = 1


SAMPLINGS = (("dome1", "Dome I", "the Bonn Dome I sampling of UBO2014: 151 directions up to 75 degrees"),
             *((f"small{i}", f"Small {i}", f"a small sampling of the same extent, for tests (level {i})")
               for i in range(3)))
CROPS = (("tight", "Tight", "the six grey patches only, touching the border"),
         ("card", "Card", "the grey-row card"), ("chart", "Chart", "a whole 4x6 ColorChecker"))


@dataclass
class SynthOptions:
    """Parameters of a synthetic capture (units in the names); each declared once for ``btf synth``
    and the docs (:mod:`btf_core.params`)."""

    size: tuple[int, int] = param((512, 512), key="size", label="Size", metavar="WxH", convert=argtypes.size,
                                  help="whole sample in BTF texels")
    sample_size: tuple[int, int] = param((128, 128), key="sample_size", label="Sample size", metavar="WxH",
                                         convert=argtypes.size, help="measured patch in texels")
    sample_pos: tuple[int, int] | None = param(None, key="sample_pos", label="Sample position", metavar="X,Y",
                                               convert=argtypes.origin,
                                               help="top-left texel of the patch (default: centred)")
    pitch_mm: float = param(0.1, key="pitch", label="Pitch", unit="mm", metavar="PITCH",
                            help="BTF texel pitch (the Bonn database's is about 0.1 mm)")
    sampling: str = param("dome1", key="sampling", label="Sampling", choices=SAMPLINGS,
                          help="angular sampling of the sample BTF")
    k: tuple[int, ...] = param((32, 16, 16), key="k", label="Components", metavar="K[,K,K]", convert=argtypes.ks,
                               help="SVD components per channel (Y', U/Y, V/Y)")
    # YUV: linear, so SVD truncation errors stay linear. Model 11 (log luminance, as UBO2014) turns
    # the truncation error of true-black shadows (log(1e-5)) into overshoots of 10-1000x on decoding.
    colour_model: int = param(colour.YUV, key="colour_model", label="Colour model", metavar="COLOUR_MODEL",
                              help="Bonn colour model of sample.btf: 1 YUV, 0 RGB, 11 Ylog-U/Y-V/Y as UBO2014")
    dpi: float = param(600.0, key="dpi", label="Resolution", minimum=1.0, help="scan resolution, dpi")
    lamp_angle_deg: float = param(30.0, key="lamp_angle", label="Lamp angle", unit="deg", minimum=0.0,
                                  maximum=89.9, help="scanner lamp angle from the normal")
    supersample: int = param(2, key="supersample", label="Supersampling", minimum=1,
                             help="scan anti-aliasing samples per axis")
    lamp_samples: int = param(8, key="lamp_samples", label="Lamp samples", minimum=1,
                              help="directional samples along the line lamp")
    warp: bool = param(False, key="warp", label="Warp", help="add a smooth non-rigid warp to each scan")
    fiducial: bool = param(False, key="fiducial", label="Carrier",
                           help="put the sample on a printed fiducial carrier")
    fill: bool = param(False, key="fill", label="Fill",  # no lid visible (scanner.scan's ``fill``)
                       help="the material fills the scans (the scan area lies inside the sample, no lid visible)")
    noise: bool = param(True, key="noise", label="Noise", flag="--no-noise", help="noise-free scans")
    seed: int = param(0, key="seed", label="Seed", help="seed of the material and the scanner")
    colorchecker_crop: str = param("card", key="colorchecker_crop", label="ColorChecker framing", choices=CROPS,
                                   help="framing of colorchecker.tif")
    relief_slope_deg: float = param(0.0, key="relief", label="Relief", unit="deg", minimum=0.0,
                                    maximum=mat.RELIEF_MAX_DEG, metavar="DEG",
                                    help="low-frequency wrinkles whose steepest slope is DEG degrees (about 40 "
                                         "for a hide lying unevenly), on top of the material's mesostructure; "
                                         "0: flat")
    gloss: float = param(1.0, key="gloss", label="Gloss", minimum=0.0, maximum=4.0, metavar="FACTOR",
                         help="the material's specular weight times FACTOR (0: matte, 1: the family's own)")
    axis_scale: float = param(0.003, key="axis_scale", label="Axis scale", minimum=-0.1, maximum=0.1,
                              metavar="FRACTION",
                              help="the scanner's carriage axis samples 1 + FRACTION times as many pixels per "
                                   "mm as its CCD axis")
    axis_skew_deg: float = param(0.0, key="axis_skew", label="Axis skew", unit="deg", minimum=-5.0, maximum=5.0,
                                 metavar="DEG",
                                 help="the scanner's carriage runs DEG degrees off the perpendicular to its CCD "
                                      "line (a skewed pixel grid, the same in every scan)")
    material_overrides: dict = field(default_factory=dict)

    def validate(self):
        (w, h), (sw, sh) = self.size, self.sample_size
        if min(w, h, sw, sh) < 1:
            raise BTFValueError(f"sizes {self.size} and {self.sample_size}: expected positive texel counts")
        if sw > w or sh > h:
            raise BTFValueError(f"sample {sw} x {sh} texels does not fit in the whole sample of {w} x {h}")
        x0, y0 = self.sample_origin()
        if x0 < 0 or y0 < 0 or x0 + sw > w or y0 + sh > h:
            raise BTFValueError(f"sample position ({x0}, {y0}) with size {sw} x {sh} lies outside {w} x {h}")
        if self.pitch_mm <= 0:
            raise BTFValueError(f"pitch {self.pitch_mm} mm: expected > 0")
        if self.colorchecker_crop not in ("tight", "card", "chart"):
            raise BTFValueError(f"colorchecker_crop {self.colorchecker_crop!r}; expected tight, card or chart")
        # Before any file is written, in the option's words; the material checks it too, by its name.
        if not 0.0 <= self.relief_slope_deg <= mat.RELIEF_MAX_DEG:
            raise BTFValueError(f"relief {self.relief_slope_deg:g} degrees; expected 0 (flat) to {mat.RELIEF_MAX_DEG:g}")
        if not (np.isfinite(self.gloss) and 0.0 <= self.gloss <= 4.0):
            raise BTFValueError(f"gloss {self.gloss}; expected a factor from 0 (matte) to 4 (1: the family's own)")
        if not -0.1 <= self.axis_scale <= 0.1:
            raise BTFValueError(f"axis scale {self.axis_scale}; expected a fraction in [-0.1, 0.1] (0.003: 0.3 %)")
        if not -5.0 <= self.axis_skew_deg <= 5.0:
            raise BTFValueError(f"axis skew {self.axis_skew_deg} degrees; expected -5 to 5 (0: a square pixel grid)")
        if self.fill and self.fiducial:
            raise BTFValueError("fill and fiducial together; expected one of them (a scan inside the sample "
                                "cannot show the carrier around it)")
        check_ranges(self)

    def sample_origin(self) -> tuple[int, int]:
        if self.sample_pos is not None:
            return tuple(int(v) for v in self.sample_pos)
        return ((self.size[0] - self.sample_size[0]) // 2, (self.size[1] - self.sample_size[1]) // 2)


def material_source(material, x0: int, y0: int, width: int, pitch_mm: float, lights, views, dtype=np.float64):
    """``source(start, stop)`` of true ABRDF values (n, views*lights, 3) for texels of a window whose
    top-left texel is (x0, y0) in the whole sample: the input of the streamed SVD."""
    L, V = lights.vectors, views.vectors

    def source(start, stop):
        t = np.arange(start, stop)
        x, y = x0 + t % width, y0 + t // width
        u, v = (x + 0.5) * pitch_mm, (y + 0.5) * pitch_mm
        vals = material.evaluate_grid(u, v, L, V, dtype=dtype)  # (n, nv, nl, 3)
        return vals.reshape(stop - start, V.shape[0] * L.shape[0], 3)

    return source


def decoded_error(btf, source, *, seed: int = 0, n: int = 256) -> float:
    """Relative Frobenius error of the decoded sample against its source, over all rows of a seeded
    random subset of ``n`` texels: what the compression costs in the values a renderer sees."""
    rng = np.random.default_rng(seed)
    tex = np.sort(rng.choice(btf.n_texels, min(n, btf.n_texels), replace=False))
    rows = np.arange(btf.n_rows)
    err2 = ref2 = 0.0
    for t in tex:
        true = np.asarray(source(int(t), int(t) + 1), np.float64)[0]
        dec = btf.decode_values(np.full(rows.size, t), rows % btf.n_lights, rows // btf.n_lights)
        err2 += float(np.sum((dec - true) ** 2))
        ref2 += float(np.sum(true ** 2))
    return float(np.sqrt(err2 / max(ref2, 1e-300)))


def synthesize(family: str, out_dir, options: SynthOptions | None = None, *, preview: bool = False,
               progress=None, log=print) -> dict:
    """Write a synthetic capture of material ``family`` to ``out_dir``; returns the truth record.

    The files are one output set (:func:`btf_core.publish.output_set`, named ``capture``): a cancel or
    an error leaves the folder as it was, and files in it that this tool did not write are kept.
    """
    from ..publish import output_set
    o = options or SynthOptions()
    o.validate()
    with output_set(out_dir, "capture") as tmp:
        return _synthesize(family, tmp, o, preview=preview, progress=progress, log=log)


def _material_overrides(family: str, o: SynthOptions) -> dict:
    """The material's parameters that the options set; those given in ``material_overrides`` win."""
    overrides = dict(o.material_overrides)
    if o.relief_slope_deg:
        overrides.setdefault("relief_slope_deg", o.relief_slope_deg)
    if o.gloss != 1.0:
        overrides.setdefault("ks", mat.family_defaults(family)["ks"] * o.gloss)
    return overrides


def _synthesize(family: str, out: Path, o: SynthOptions, *, preview: bool, progress, log) -> dict:
    t_start = time.perf_counter()
    w, h = o.size
    size_mm = (w * o.pitch_mm, h * o.pitch_mm)
    material = mat.make_material(family, seed=o.seed, size_mm=size_mm, **_material_overrides(family, o))
    s = sampling_by_name(o.sampling)
    x0, y0 = o.sample_origin()
    sw, sh = o.sample_size

    # 1. the measured patch
    t0 = time.perf_counter()
    # float32 is plenty for the SVD's input (it factorises in float32); truth.py evaluates in float64.
    src = material_source(material, x0, y0, sw, o.pitch_mm, s, s, dtype=np.float32)
    ks = list(o.k) if len(o.k) > 1 else int(o.k[0])
    stats = {}
    btf = build_compressed(src, sw, sh, s, s, ks, colour_model=o.colour_model, ppmm=1.0 / o.pitch_mm,
                           seed=o.seed, block_size=512, power_iters=1, progress=progress, stats=stats)
    write_btf(btf, out / "sample.btf")
    svd_err = stats["relative_error"]
    lin_err = decoded_error(btf, src, seed=o.seed)
    t_btf = time.perf_counter() - t0
    log(f"sample.btf: {sw} x {sh} texels, {s.count} x {s.count} directions, k = {btf.ks}, "
        f"relative SVD error {', '.join(f'{e:.4f}' for e in svd_err)} (factorised space), "
        f"{lin_err:.4f} (decoded linear RGB) ({t_btf:.1f} s)")

    # 2. four scans and the grey row
    t0 = time.perf_counter()
    model = scn.ScannerModel(dpi=o.dpi, lamp_angle_deg=o.lamp_angle_deg, supersampling=o.supersample,
                             lamp_samples=o.lamp_samples, noise=o.noise,
                             misregistration=scn.Misregistration(axis_scale=o.axis_scale,
                                                                 axis_skew_deg=o.axis_skew_deg))
    scans = []
    for r, name in enumerate(SCAN_NAMES):
        res = scn.scan(material, r, model, seed=o.seed, warp=scn.Warp() if o.warp else None,
                       fiducial=scn.Fiducial() if o.fiducial else None, fill=o.fill)
        scn.write_scan_tiff(out / name, res)
        scans.append({"file": name, "rotation_deg_clockwise": 90 * r, **res.to_json()})
    cc = scn.colorchecker_scan(model, seed=o.seed, crop=o.colorchecker_crop)
    scn.write_scan_tiff(out / filenames.COLORCHECKER, cc)
    t_scan = time.perf_counter() - t0
    log(f"scans: 4 x {'x'.join(map(str, scans[0]['image_size']))} at {o.dpi:g} dpi + colorchecker.tif ({t_scan:.1f} s)")

    truth = {
        "version": TRUTH_VERSION,
        "material": {"family": family, "seed": o.seed, "size_mm": list(size_mm), "params": material.params,
                     "overrides": o.material_overrides},
        "options": _jsonable(asdict(o)),
        "pitch_mm": o.pitch_mm, "size_texels": [w, h],
        "sample": {"file": "sample.btf", "origin_texels": [x0, y0], "size_texels": [sw, sh],
                   "sampling": o.sampling, "k": list(btf.ks), "colour_model": o.colour_model,
                   "svd_relative_error": [float(e) for e in svd_err],
                   "decoded_relative_error": lin_err,
                   "decoded_relative_error_meaning": "||decoded - true||_F / ||true||_F over all rows of a "
                                                     "seeded random subset of up to 256 sample texels"},
        "scanner": model.to_json(),
        "scans": scans,
        "colorchecker": {"file": filenames.COLORCHECKER, **cc.to_json()},
        "timing_s": {"sample": round(t_btf, 2), "scans": round(t_scan, 2)},
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    if preview:
        from .preview import contact_sheet
        contact_sheet(out, out / "preview.png")
    truth["timing_s"]["total"] = round(time.perf_counter() - t_start, 2)
    return truth


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x
