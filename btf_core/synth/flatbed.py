"""One simulated flatbed scan of a material sample: geometry (turn, misregistration, warp,
carrier), lamp shading, noise and quantisation (:func:`scan`, :class:`ScanResult`). Public through
:mod:`btf_core.synth.scanner`."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import BTFCancelled, BTFValueError
from .lamp import _lamp_beta, _lamp_frame, lamp_directions
from .scanner_model import Fiducial, Misregistration, ScannerModel, Warp, _int, _num, apply_response
from .warp import WarpField

#: Values of ``ScanResult.labels``: what covers each pixel centre.
LABEL_LID, LABEL_CARRIER, LABEL_MATERIAL = 0, 1, 2


# ----------------------------------------------------------------------------------------------
# scan


@dataclass(eq=False)
class ScanResult:
    """One simulated scan and its ground truth.

    Attributes
    ----------
    image : (H, W, 3) float32 ndarray
        Raw scanner values in [0, 1] (quantised to ``model.bits`` when set).
    transform : (3, 3) ndarray
        Material mm ``(u, v, 1)`` -> pixel ``(x, y, 1)`` (pixel centres at integers), after the warp.
    warp : WarpField or None
    rotation_index : int
    dpi : float
    lamp_directions : (N, 3) ndarray
        Lamp samples in the material frame, seen from the sample's centre.
    lamp_weights : (N,) ndarray
        Their weights (see :func:`lamp_directions`).
    lamp_azimuth_deg : float
        Azimuth of the lamp in the material frame for this scan: ``phi0 - 90 k - rotation``.
    misregistration : dict
        ``rotation_deg`` (CCW), ``shift_mm`` (platen x right, y down), ``axis_scale``, ``axis_skew_deg``.
    labels : (H, W) uint8 ndarray
        LABEL_MATERIAL, LABEL_CARRIER or LABEL_LID at each pixel centre.
    size_mm, margin_mm, fiducial, model, seed
        What the scan was made from.
    evaluations : int
        Number of material point evaluations (points x lamp samples).
    elapsed_s : float
        Wall time of the scan.
    extra : dict
        More metadata (e.g. ColorChecker patches), copied into :meth:`to_json`.
    """

    image: np.ndarray
    transform: np.ndarray
    warp: WarpField | None
    rotation_index: int
    dpi: float
    lamp_directions: np.ndarray
    lamp_weights: np.ndarray
    lamp_azimuth_deg: float
    misregistration: dict
    labels: np.ndarray
    size_mm: tuple
    margin_mm: float
    fiducial: Fiducial | None
    model: ScannerModel
    seed: int
    evaluations: int
    elapsed_s: float
    extra: dict = dataclasses.field(default_factory=dict)

    def material_to_pixel(self, u, v):
        """Pixel (x, y) of material point (u, v) mm, warp included."""
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        if self.warp is not None:
            du, dv = self.warp.displacement(u, v)
            u, v = u + du, v + dv
        t = self.transform
        return t[0, 0] * u + t[0, 1] * v + t[0, 2], t[1, 0] * u + t[1, 1] * v + t[1, 2]

    def pixel_to_material(self, x, y):
        """Material point (u, v) mm seen at pixel (x, y), warp included."""
        ti = np.linalg.inv(self.transform)
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        wu, wv = ti[0, 0] * x + ti[0, 1] * y + ti[0, 2], ti[1, 0] * x + ti[1, 1] * y + ti[1, 2]
        return self.warp.invert(wu, wv) if self.warp is not None else (wu, wv)

    def to_json(self) -> dict:
        """Plain-Python metadata for truth.json (``json.dumps`` works on it); no pixels."""
        h, w = self.image.shape[:2]
        return {
            "rotation_index": self.rotation_index,
            "rotation_convention": "sample turned k*90 deg clockwise; image content turns k*90 deg CCW",
            "dpi": self.dpi,
            "image_size": [w, h],
            "pixel_convention": "x = column, y = row (row 0 top), pixel centres at integer coordinates",
            "transform": np.asarray(self.transform).tolist(),
            "transform_meaning": "material mm (u, v, 1) -> pixel (x, y, 1), applied after the warp",
            "misregistration": dict(self.misregistration),
            "warp": None if self.warp is None else self.warp.to_json(),
            "lamp_azimuth_deg_image": self.model.lamp_azimuth_deg,
            "lamp_azimuth_deg_material": self.lamp_azimuth_deg,
            "lamp_directions_material": np.asarray(self.lamp_directions).tolist(),
            "lamp_weights": np.asarray(self.lamp_weights).tolist(),
            "size_mm": list(self.size_mm),
            "margin_mm": self.margin_mm,
            "fiducial": None if self.fiducial is None else dataclasses.asdict(self.fiducial),
            "model": self.model.to_json(),
            "seed": self.seed,
            "evaluations": self.evaluations,
            "elapsed_s": self.elapsed_s,
            **{k: v for k, v in self.extra.items()},
        }


def _rot_ccw_ydown(theta):
    """2x2 matrix turning content CCW on screen by theta, in coordinates with y down."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]])


def _image_size(size_mm, ext, margin, k, ppm):
    w, h = size_mm[0] + 2 * ext, size_mm[1] + 2 * ext
    if k % 2:
        w, h = h, w
    return int(math.ceil((w + 2 * margin) * ppm - 1e-9)), int(math.ceil((h + 2 * margin) * ppm - 1e-9))


def _auto_margin(size_mm, ext, mis: Misregistration, warp: Warp | None):
    half_diag = 0.5 * math.hypot(size_mm[0] + 2 * ext, size_mm[1] + 2 * ext)
    move = mis.shift_mm * math.sqrt(2) + half_diag * (math.sin(math.radians(mis.rotation_deg)) + abs(mis.axis_scale)
                                                      + abs(math.tan(math.radians(mis.axis_skew_deg))))
    return 1.0 + move + (warp.amplitude_mm if warp is not None else 0.0)


def _check_size(material):
    try:
        w, h = (float(x) for x in material.size_mm)
    except Exception as exc:  # noqa: BLE001 (any duck-typing failure)
        raise BTFValueError(f"scan: material.size_mm = {getattr(material, 'size_mm', None)!r}; "
                            f"expected (width_mm, height_mm)") from exc
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise BTFValueError(f"scan: material.size_mm = ({w}, {h}); expected two positive finite sizes in mm")
    return w, h


def estimate_evaluations(size_mm, model: ScannerModel) -> int:
    """Approximate number of ``material.evaluate`` point evaluations of one scan of a sample of
    ``size_mm`` (width, height) mm: pixels on the sample x supersampling^2 x lamp samples."""
    w, h = size_mm
    ppm = model.px_per_mm
    return int(round(w * ppm) * round(h * ppm)) * model.supersampling ** 2 * model.lamp_samples


def scan(material, rotation_index: int, model: ScannerModel | None = None, *, seed: int,
         misregistration: bool | Misregistration = True, warp: bool | Warp | None = None,
         fiducial: bool | Fiducial | None = None, margin_mm: float | None = None, fill: bool = False,
         chunk: int = 1 << 20, progress=None, cancel=None) -> ScanResult:
    """Render one flatbed scan of the whole sample, turned ``rotation_index`` x 90 deg clockwise.

    Parameters
    ----------
    material : object
        ``material.size_mm -> (width_mm, height_mm)`` and
        ``material.evaluate(u, v, light, view) -> (m, 3)`` linear RGB ABRDF (see module docs).
    rotation_index : int in 0..3
        k: the image content turns k x 90 deg counter-clockwise.
    model : ScannerModel, optional
        Default ``ScannerModel()``.
    seed : int >= 0
        Seeds misregistration, warp and noise. Combined with ``rotation_index``, so one seed for
        all four scans still gives each its own misregistration and noise.
    misregistration : bool or Misregistration
        True: ``model.misregistration``; False/None: none at all (also no axis scale difference).
    warp : bool, Warp or None
        None/False: rigid sample; True: ``Warp()``; or the parameters of the non-rigid warp.
    fiducial : bool, Fiducial or None
        A printed carrier framing the sample; True: ``Fiducial()``.
    margin_mm : float, optional
        Lid visible around the sample (or carrier) in the unmisregistered image, mm. Default: enough
        for the largest misregistration and warp, plus 1 mm.
    fill : bool
        The material fills the scan: the scan area lies inside the sample, inset by the default
        margin on every side, so that no lid is visible in any of the four scans whatever the
        misregistration (a user scanning part of a hide). Not with ``fiducial`` or ``margin_mm``.
    chunk : int
        Point evaluations (points x lamp samples) per ``material.evaluate`` call: bounds memory
        (about 150 bytes per evaluation in the simulator itself, i.e. ~150 MB at the default,
        plus what the material needs for its temporaries).
    progress : callable ``progress(done_rows, total_rows)``, optional
    cancel : callable ``cancel() -> bool``, optional
        Polled between row blocks; True raises :class:`BTFCancelled`.

    Returns
    -------
    ScanResult

    Examples
    --------
    >>> class Grey:
    ...     size_mm = (5.0, 4.0)
    ...     def evaluate(self, u, v, light, view):
    ...         cos = np.clip(np.broadcast_to(light, (len(u), 3))[:, 2], 0, None)
    ...         return np.outer(cos, [0.5, 0.5, 0.5]) / np.pi
    >>> r = scan(Grey(), 1, ScannerModel(dpi=100, noise=False), seed=0, misregistration=False)
    >>> r.image.shape          # content turned by 90 deg: height and width swap
    (28, 24, 3)
    """
    t_start = time.perf_counter()
    model = ScannerModel() if model is None else model
    if not isinstance(model, ScannerModel):
        raise BTFValueError(f"scan: model = {model!r}; expected a ScannerModel")
    k = _int("rotation_index", rotation_index, lo=0, hi=3, owner="scan")
    seed = _int("seed", seed, lo=0, owner="scan")
    chunk = _int("chunk", chunk, lo=1, owner="scan")
    size = _check_size(material)
    W, H = size

    if misregistration is True:
        mis = model.misregistration
    elif misregistration is False or misregistration is None:
        mis = Misregistration.none()
    elif isinstance(misregistration, Misregistration):
        mis = misregistration
    else:
        raise BTFValueError(f"scan: misregistration = {misregistration!r}; expected a bool or Misregistration")
    warp_p = Warp() if warp is True else (None if warp is None or warp is False else warp)
    if warp_p is not None and not isinstance(warp_p, Warp):
        raise BTFValueError(f"scan: warp = {warp!r}; expected None, a bool or a Warp")
    fid = Fiducial() if fiducial is True else (None if fiducial is None or fiducial is False else fiducial)
    if fid is not None and not isinstance(fid, Fiducial):
        raise BTFValueError(f"scan: fiducial = {fiducial!r}; expected None, a bool or a Fiducial")
    ext = fid.extent_mm if fid is not None else 0.0
    margin = _auto_margin(size, ext, mis, warp_p) if margin_mm is None else _num("margin_mm", margin_mm, lo=0.0,
                                                                                  owner="scan")
    if fill:
        if fid is not None or margin_mm is not None:
            raise BTFValueError("scan: fill=True with a fiducial or a margin_mm; expected fill alone (a scan "
                                "inside the sample shows neither lid nor carrier)")
        # The inset that keeps the lid out of every turned, misregistered scan is the margin that
        # would otherwise keep the sample inside it.
        if min(W, H) <= 2 * margin + 1.0 / model.px_per_mm:
            raise BTFValueError(f"scan: fill=True on a {W:g} x {H:g} mm sample; expected both sides over "
                                f"{2 * margin:.3g} mm (twice the inset that keeps the lid out of every scan)")
        margin = -margin

    # Independent streams, so that e.g. turning the warp on leaves misregistration and the
    # carrier's pixels unchanged for the same seed.
    s_mis, s_warp, s_noise = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, k]).spawn(3))
    delta = s_mis.uniform(-mis.rotation_deg, mis.rotation_deg)
    shift = s_mis.uniform(-mis.shift_mm, mis.shift_mm, 2)
    wfield = WarpField.random(warp_p, size, s_warp) if warp_p is not None and warp_p.amplitude_mm > 0 else None

    if wfield is not None:
        pad = ext + warp_p.amplitude_mm + 1.0
        unwarp = wfield.fast_inverse((-pad, W + pad, -pad, H + pad))
        reach = 1.25 * warp_p.amplitude_mm + 0.05
    ppm = model.px_per_mm
    wpx, hpx = _image_size(size, ext, margin, k, ppm)
    cx, cy = (wpx - 1) / 2.0, (hpx - 1) / 2.0
    theta = math.radians(90.0 * k + delta)
    skew = math.tan(math.radians(mis.axis_skew_deg))
    scale = np.array([[ppm, ppm * skew], [0.0, ppm * (1.0 + mis.axis_scale)]])
    a2 = scale @ _rot_ccw_ydown(theta)
    t2 = np.array([cx, cy]) + scale @ shift - a2 @ np.array([W / 2, H / 2])
    T = np.eye(3)
    T[:2, :2], T[:2, 2] = a2, t2
    Ti = np.linalg.inv(T)

    if fid is not None:
        nu = int(math.ceil((W + 2 * ext) / fid.cell_mm)) + 1
        nv = int(math.ceil((H + 2 * ext) / fid.cell_mm)) + 1
        bits = np.random.default_rng(fid.seed).random((nv, nu)) < 0.5
    lid = model.exposure * np.asarray(model.lid_albedo)
    phi_img = math.radians(model.lamp_azimuth_deg)
    e_img, t_img = _lamp_frame(phi_img)
    sin_a, cos_a = math.sin(math.radians(model.lamp_angle_deg)), math.cos(math.radians(model.lamp_angle_deg))
    N, S = model.lamp_samples, model.supersampling

    def geometry(px, py):
        wu = Ti[0, 0] * px + Ti[0, 1] * py + Ti[0, 2]
        wv = Ti[1, 0] * px + Ti[1, 1] * py + Ti[1, 2]
        if wfield is None:
            u, v = wu, wv
        else:
            # Only points that can be on the material need the inverse warp (|D| <= amplitude,
            # up to the 65 x 65 grid on which it was normalised).
            near = np.flatnonzero((wu > -reach) & (wu < W + reach) & (wv > -reach) & (wv < H + reach))
            u, v = wu.copy(), wv.copy()
            u[near], v[near] = unwarp(wu[near], wv[near])
        mat = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        label = np.where(mat, LABEL_MATERIAL, LABEL_LID).astype(np.uint8)
        if fid is not None:
            car = ~mat & (wu >= -ext) & (wu < W + ext) & (wv >= -ext) & (wv < H + ext)
            label[car] = LABEL_CARRIER
        return u, v, wu, wv, label

    def carrier_albedo(wu, wv):
        plain = (wu >= -fid.gap_mm) & (wu < W + fid.gap_mm) & (wv >= -fid.gap_mm) & (wv < H + fid.gap_mm)
        iu = np.clip(((wu + ext) / fid.cell_mm).astype(np.int64), 0, bits.shape[1] - 1)
        iv = np.clip(((wv + ext) / fid.cell_mm).astype(np.int64), 0, bits.shape[0] - 1)
        dark = bits[iv, iu] & ~plain
        return np.where(dark, fid.dark_albedo, fid.light_albedo)

    view = np.array([0.0, 0.0, 1.0])
    evaluations = 0

    def shade(u, v, px, py):
        """Linear values (m, 3) of material points seen at pixel positions (px, py)."""
        nonlocal evaluations
        # Position along the (fixed) lamp: platen mm with y up, relative to the image centre.
        y_down = (py - cy) / (ppm * (1.0 + mis.axis_scale))
        xp = (px - cx) / ppm - skew * y_down
        yp = -y_down
        along = xp * t_img[0] + yp * t_img[1] + model.lamp_centre_offset_mm
        beta, wts = _lamp_beta(model, along)  # (N, m)
        rot = theta + (wfield.rotation(u, v) if wfield is not None else 0.0)
        sb, cb = np.sin(beta), np.cos(beta)
        dx = sb * t_img[0] + cb * sin_a * e_img[0]  # image frame
        dy = sb * t_img[1] + cb * sin_a * e_img[1]
        cr, sr = np.cos(rot), np.sin(rot)
        light = np.empty(beta.shape + (3,))
        light[..., 0] = cr * dx + sr * dy  # rotate by -rot into the material frame
        light[..., 1] = -sr * dx + cr * dy
        light[..., 2] = cb * cos_a
        m = u.size
        vals = np.asarray(material.evaluate(np.tile(u, N), np.tile(v, N), light.reshape(N * m, 3), view),
                          dtype=np.float64)
        if vals.shape != (N * m, 3):
            raise BTFValueError(f"scan: material.evaluate returned shape {vals.shape}; expected ({N * m}, 3)")
        evaluations += N * m
        return model.exposure * math.pi * np.einsum("nm,nmc->mc", wts, vals.reshape(N, m, 3))

    lin = np.empty((hpx, wpx, 3), dtype=np.float32)
    labels = np.empty((hpx, wpx), dtype=np.uint8)
    offs = (np.arange(S) + 0.5) / S - 0.5
    rows_per_block = max(1, chunk // (N * wpx * S * S))
    pts_per_call = max(1, chunk // N)
    cols = np.arange(wpx, dtype=np.float64)
    for r0 in range(0, hpx, rows_per_block):
        if cancel is not None and cancel():
            raise BTFCancelled("scan cancelled")
        rows = np.arange(r0, min(r0 + rows_per_block, hpx), dtype=np.float64)
        nr = rows.size
        py = np.broadcast_to(rows[:, None, None, None] + offs[None, None, :, None], (nr, wpx, S, S)).ravel()
        px = np.broadcast_to(cols[None, :, None, None] + offs[None, None, None, :], (nr, wpx, S, S)).ravel()
        u, v, wu, wv, lab = geometry(px, py)
        sub = np.empty((px.size, 3))
        sub[lab == LABEL_LID] = lid
        if fid is not None:
            ci = np.flatnonzero(lab == LABEL_CARRIER)
            sub[ci] = model.exposure * carrier_albedo(wu[ci], wv[ci])[:, None]
        mi = np.flatnonzero(lab == LABEL_MATERIAL)
        for s0 in range(0, mi.size, pts_per_call):
            idx = mi[s0:s0 + pts_per_call]
            sub[idx] = shade(u[idx], v[idx], px[idx], py[idx])
        lin[r0:r0 + nr] = sub.reshape(nr, wpx, S * S, 3).mean(axis=2)
        pyc, pxc = np.meshgrid(rows, cols, indexing="ij")
        labels[r0:r0 + nr] = geometry(pxc.ravel(), pyc.ravel())[4].reshape(nr, wpx)
        if progress is not None:
            progress(r0 + nr, hpx)

    if model.noise:
        sig = np.sqrt(np.maximum(lin, 0.0) / model.full_well + model.read_noise ** 2)
        lin = lin + sig * s_noise.standard_normal(lin.shape, dtype=np.float32)
    raw = apply_response(lin, model)
    if model.bits is not None:
        q = float(2 ** model.bits - 1)
        raw = np.round(raw * q) / q
    # The sample's centre lies at the platen position of the image centre plus its shift (y down).
    centre_along = model.lamp_centre_offset_mm + float(shift[0] * t_img[0] - shift[1] * t_img[1])
    dirs, wts = lamp_directions(model, rotation_deg=math.degrees(theta), along_lamp_mm=centre_along)
    return ScanResult(
        image=raw.astype(np.float32), transform=T, warp=wfield, rotation_index=k, dpi=model.dpi,
        lamp_directions=dirs, lamp_weights=wts,
        lamp_azimuth_deg=float((model.lamp_azimuth_deg - math.degrees(theta) + 180.0) % 360.0 - 180.0),
        misregistration={"rotation_deg": float(delta), "shift_mm": [float(shift[0]), float(shift[1])],
                         "axis_scale": mis.axis_scale, "axis_skew_deg": mis.axis_skew_deg},
        labels=labels, size_mm=size, margin_mm=margin, fiducial=fid, model=model, seed=seed,
        evaluations=evaluations, elapsed_s=time.perf_counter() - t_start)


def scan_rotations(material, model: ScannerModel | None = None, *, seed: int, rotations=(0, 1, 2, 3), **kwargs):
    """The usual four scans (k = 0..3) of one sample: a list of :class:`ScanResult`."""
    return [scan(material, k, model, seed=seed, **kwargs) for k in rotations]
