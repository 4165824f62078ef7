"""A simulated flatbed scanner and a ColorChecker grey row.

The scanner renders the whole material sample the way a CCD flatbed does (docs/method.md 3): a line lamp
parallel to the CCD axis at a fixed angle from the platen normal, a top-down view, the sample turned
by 90 degrees between scans, a little misregistration each time, the scanner's response curve,
noise and 16-bit quantisation. Everything that went into a scan is kept in its :class:`ScanResult`,
so later steps (registration, colour correction, photometric normals) can be *measured*.

Frames and conventions
----------------------
* Material: ``(u, v)`` in mm, origin top-left, ``v`` down; directions in the BTF frame
  (x = +u, y = -v, z = normal), see :mod:`btf_core.synth`.
* Scan image: pixel ``(x, y)`` = (column, row), row 0 at the top, **pixel centres at integer
  coordinates** (as in scipy.ndimage and OpenCV). Directions in the scan's image frame use
  x = right, y = up, z = out of the sample face (towards the CCD); an unturned, unmisregistered
  sample has its BTF frame equal to this frame.
* ``rotation_index = k`` means the sample was turned k x 90 degrees *clockwise* on the glass, so
  the image content turns k x 90 degrees counter-clockwise: with no misregistration,
  ``scan(k=1).image == np.rot90(scan(k=0).image)``.
* ``ScannerModel.lamp_azimuth_deg`` (phi0) is the azimuth of the direction towards the lamp in the
  scan image frame, degrees counter-clockwise from +x (right). Default 90: the lamp is towards the
  top of the image. In the *material* frame, scan k is lit from azimuth
  ``phi0 - 90 k - delta_k`` (delta_k: that scan's misregistration rotation, CCW positive).
  With the default, scans 0, 1, 2, 3 are lit from material +y, +x, -y, -x, which are docs/method.md 4's
  lights I^B_270, I^B_180, I^B_90 and I^B_0.
* ``ScanResult.transform`` is a 3 x 3 homogeneous matrix mapping material mm ``(u, v, 1)`` to scan
  pixel ``(x, y, 1)``; when a warp is present the material point ``(u, v)`` first moves to
  ``(u, v) + D(u, v)`` (:class:`WarpField`), which ``ScanResult.material_to_pixel`` applies.

Lamp model
----------
Skala, Pan & Nedved (ICCSA 2014, 4): a line source parallel to the CCD axis from -l to +l, offset
``a`` along the platen and ``b`` along the normal, ``tan(alpha) = a / b``. Here ``a = c sin(alpha)``,
``b = c cos(alpha)`` with ``c = lamp_distance_mm``. Each lamp element of length dx contributes
``(n . d) r**-p dx`` (``p = lamp_falloff``; p = 0 is Skala's model, whose integral is
``I = rho s (n_y a + n_z b)``, ``s = 2 ln((l + sqrt(l^2 + c^2)) / c)``; p = 2, the default, is an
isotropic emitter with inverse-square falloff). For any p, and a point facing all of the lamp,
the odd term along the lamp integrates to zero and

    E(n) / E(flat) = n_z + tan(alpha) (n . e)      (+ a lamp-end term, see line_lamp_irradiance)

with ``e`` the unit vector towards the lamp in the platen plane. The simulation integrates the lamp
with ``lamp_samples`` directional samples (midpoints uniform in the angle under which the lamp
elements are seen), which for p = 2 is exact for any Lambertian facet that sees the whole lamp
(lamp ends included) and for any p where the lamp is symmetric about the point; it smears
speculars along the lamp. Where a facet's tangent plane cuts the lamp (attached shadow of its far
part) the quadrature converges with the number of samples: about 0.5 % low for a 12 degree tilt
along the lamp with 8 samples, 3e-5 with 48. The lamp is fixed in the scanner,
so each pixel sees it from its own position along the lamp (lamp ends included). Like a real
scanner's shading correction (white calibration strip), the response is normalised so that a
flat Lambertian surface of albedo rho gives the linear value ``exposure * rho`` everywhere; the
material's ABRDF for such a surface is ``rho / pi * cos(theta_i)``.

Not modelled: the CCD lens's perspective across the platen (the view is straight down everywhere),
depth of field, interreflection with the glass and lid, lamp flicker.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BTFCancelled, BTFFormatError, BTFValueError
from ..imageio import dpi_from_attributes, read_image, write_image

MM_PER_INCH = 25.4

#: Grey-row reflectances (Black, N3.5, N5, N6.5, N8, White) used by Steinhausen et al. 2015.
PAPER_GREYS = (0.0310, 0.0911, 0.1954, 0.3720, 0.6090, 0.9476)
#: The same patches, colour-science 0.4.7 "ColorChecker24 - After November 2014" Y (D50), as fractions.
COLOURCHECKER_2014_GREYS = (0.0315, 0.0882, 0.1906, 0.3649, 0.5900, 0.8807)
GREY_PATCH_NAMES = ("Black", "N3.5", "N5", "N6.5", "N8", "White")

#: Values of ``ScanResult.labels``: what covers each pixel centre.
LABEL_LID, LABEL_CARRIER, LABEL_MATERIAL = 0, 1, 2


# ----------------------------------------------------------------------------------------------
# parameters


def _num(name, x, *, lo=None, hi=None, lo_open=False, hi_open=False, owner="ScannerModel"):
    """``x`` as a finite float inside the given bounds, or a BTFValueError naming it."""
    try:
        f = float(x)
    except (TypeError, ValueError):
        raise BTFValueError(f"{owner}.{name} = {x!r}; expected a number") from None
    if isinstance(x, bool) or not math.isfinite(f):
        raise BTFValueError(f"{owner}.{name} = {x!r}; expected a finite number")
    bad = ((lo is not None and (f <= lo if lo_open else f < lo))
           or (hi is not None and (f >= hi if hi_open else f > hi)))
    if bad:
        lo_s = "" if lo is None else f"{lo} {'<' if lo_open else '<='} "
        hi_s = "" if hi is None else f" {'<' if hi_open else '<='} {hi}"
        raise BTFValueError(f"{owner}.{name} = {x!r}; expected {lo_s}{name}{hi_s}")
    return f


def _int(name, x, *, lo, hi=None, owner="ScannerModel"):
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < lo or (hi is not None and x > hi):
        rng = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise BTFValueError(f"{owner}.{name} = {x!r}; expected {rng}")
    return int(x)


def _triple(name, x, *, lo=None, lo_open=False, hi=None, owner="ScannerModel"):
    a = [x] * 3 if np.ndim(x) == 0 else list(x)
    if len(a) != 3:
        raise BTFValueError(f"{owner}.{name} = {x!r}; expected 3 values (R, G, B)")
    return tuple(_num(f"{name}[{i}]", v, lo=lo, lo_open=lo_open, hi=hi, owner=owner) for i, v in enumerate(a))


@dataclass(frozen=True)
class Misregistration:
    """How much a sample moves between scans.

    Parameters
    ----------
    rotation_deg : float
        Each scan's extra rotation is uniform in [-rotation_deg, rotation_deg] (CCW in the image).
    shift_mm : float
        Each scan's translation is uniform in [-shift_mm, shift_mm] per platen axis.
    axis_scale : float
        The scanner's carriage (image y) axis samples ``1 + axis_scale`` times as many pixels per mm
        as its CCD (x) axis. A fixed property of the scanner, the same in every scan, which is why a
        90-degree-turned pair cannot be aligned by a rigid or similarity transform
        (docs/sources.md, scanner photometry 1.3: 0.6 % measured on an Epson V200).

    Examples
    --------
    >>> Misregistration.none().rotation_deg
    0.0
    """

    rotation_deg: float = 1.5
    shift_mm: float = 1.0
    axis_scale: float = 0.003

    def __post_init__(self):
        for name, lo, hi in (("rotation_deg", 0.0, 45.0), ("shift_mm", 0.0, None), ("axis_scale", -0.1, 0.1)):
            object.__setattr__(self, name, _num(name, getattr(self, name), lo=lo, hi=hi, owner="Misregistration"))

    @classmethod
    def none(cls) -> "Misregistration":
        return cls(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Warp:
    """A smooth non-rigid displacement of the material (cloth, leather) drawn anew for every scan.

    Parameters
    ----------
    amplitude_mm : float
        Largest displacement over the sample, mm.
    min_wavelength_mm, max_wavelength_mm : float
        Range of the wavelengths of the ``modes`` sinusoidal modes (log-uniform).
    modes : int
        Number of sinusoidal modes.
    """

    amplitude_mm: float = 0.2
    min_wavelength_mm: float = 15.0
    max_wavelength_mm: float = 40.0
    modes: int = 4

    def __post_init__(self):
        o = "Warp"
        object.__setattr__(self, "amplitude_mm", _num("amplitude_mm", self.amplitude_mm, lo=0.0, owner=o))
        lo = _num("min_wavelength_mm", self.min_wavelength_mm, lo=0.0, lo_open=True, owner=o)
        hi = _num("max_wavelength_mm", self.max_wavelength_mm, lo=lo, owner=o)
        object.__setattr__(self, "min_wavelength_mm", lo)
        object.__setattr__(self, "max_wavelength_mm", hi)
        object.__setattr__(self, "modes", _int("modes", self.modes, lo=1, owner=o))
        if self.amplitude_mm * 2 * math.pi / lo > 0.5:
            raise BTFValueError(f"Warp: amplitude_mm = {self.amplitude_mm} with min_wavelength_mm = {lo} folds "
                                f"the material; expected 2 pi amplitude / wavelength <= 0.5")


@dataclass(frozen=True)
class Fiducial:
    """A flat, matte printed carrier framing the sample (fixed to it: it turns and shifts with the
    sample but does not follow its non-rigid warp).

    The frame is ``gap_mm`` of plain light print next to the sample, then ``width_mm`` of a random,
    non-periodic black/white cell pattern (cells of ``cell_mm``) drawn from ``seed``: the same print
    in every scan.
    """

    width_mm: float = 6.0
    cell_mm: float = 0.75
    gap_mm: float = 0.5
    dark_albedo: float = 0.04
    light_albedo: float = 0.80
    seed: int = 20150101

    def __post_init__(self):
        o = "Fiducial"
        object.__setattr__(self, "width_mm", _num("width_mm", self.width_mm, lo=0.0, lo_open=True, owner=o))
        object.__setattr__(self, "cell_mm", _num("cell_mm", self.cell_mm, lo=0.0, lo_open=True, owner=o))
        object.__setattr__(self, "gap_mm", _num("gap_mm", self.gap_mm, lo=0.0, owner=o))
        object.__setattr__(self, "dark_albedo", _num("dark_albedo", self.dark_albedo, lo=0.0, hi=1.0, owner=o))
        object.__setattr__(self, "light_albedo", _num("light_albedo", self.light_albedo, lo=0.0, hi=1.0, owner=o))
        object.__setattr__(self, "seed", _int("seed", self.seed, lo=0, owner=o))

    @property
    def extent_mm(self) -> float:
        """How far the carrier reaches beyond the sample's edge, mm."""
        return self.gap_mm + self.width_mm


@dataclass(frozen=True)
class ScannerModel:
    """A CCD flatbed scanner: geometry of its line lamp, response curve, noise and sampling.

    Parameters
    ----------
    dpi : float
        Nominal resolution, pixels per inch (both axes; see ``Misregistration.axis_scale``).
    lamp_angle_deg : float
        Angle alpha of the lamp from the platen normal, in [0, 90). Pintus et al. / Skala: 30.
    lamp_azimuth_deg : float
        Azimuth of the direction towards the lamp in the scan image frame (x right, y up), degrees
        CCW from +x. 90 (default): the lamp is towards the image top. The lamp line runs
        perpendicular to it (along the CCD x axis for 90 or 270).
    lamp_distance_mm : float
        Distance c from the scan line to the lamp axis; offsets ``a = c sin(alpha)``,
        ``b = c cos(alpha)`` in Skala's notation.
    lamp_half_length_mm : float
        Half-length l of the lamp.
    lamp_centre_offset_mm : float
        Position of the scan image's centre along the lamp, relative to the lamp's middle.
    lamp_falloff : {0, 1, 2}
        Exponent p of the per-element weight ``r**-p``; 0 is Skala's model, 2 inverse-square.
    lamp_samples : int
        Directional samples along the lamp per point (speculars need more than diffuse).
    supersampling : int
        s: each pixel averages an s x s grid of material evaluations (box filter anti-aliasing).
    response_offset, response_gain, response_gamma : 3 floats each
        The scanner's response is the inverse of the paper's correction
        ``I_cc = ((I - o) m) ** gamma`` (eq. 2): ``I = I_cc ** (1 / gamma) / m + o``, clipped to
        [0, 1]. Defaults: the paper's fitted o, m, gamma.
    exposure : float
        Linear value of a flat white (albedo 1) Lambertian surface before the response curve.
    noise : bool
        Add shot and read noise (seeded by the scan's seed).
    full_well : float
        Shot noise: variance ``linear / full_well`` (electrons at linear value 1).
    read_noise : float
        Read noise standard deviation, linear units.
    bits : int or None
        Quantise raw values to this many bits (16 for 16-bit TIFFs); None keeps floats.
    lid_albedo : 3 floats
        The scanner lid seen outside the sample and carrier (near-white matte).
    misregistration : Misregistration
        Default per-scan misregistration of :func:`scan`.

    Examples
    --------
    >>> m = ScannerModel(dpi=300, noise=False)
    >>> round(m.px_per_mm, 4), round(m.tan_alpha, 4)
    (11.811, 0.5774)
    """

    dpi: float = 600.0
    lamp_angle_deg: float = 30.0
    lamp_azimuth_deg: float = 90.0
    lamp_distance_mm: float = 12.0
    lamp_half_length_mm: float = 110.0
    lamp_centre_offset_mm: float = 0.0
    lamp_falloff: int = 2
    lamp_samples: int = 8
    supersampling: int = 2
    response_offset: tuple = (0.01, 0.01, 0.0)
    response_gain: tuple = (1.18, 1.14, 1.10)
    response_gamma: tuple = (1.71, 1.83, 1.89)
    exposure: float = 1.0
    noise: bool = True
    full_well: float = 40000.0
    read_noise: float = 2e-4
    bits: int | None = 16
    lid_albedo: tuple = (0.90, 0.90, 0.88)
    misregistration: Misregistration = Misregistration()

    def __post_init__(self):
        s = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        s("dpi", _num("dpi", self.dpi, lo=0.0, lo_open=True))
        s("lamp_angle_deg", _num("lamp_angle_deg", self.lamp_angle_deg, lo=0.0, hi=90.0, hi_open=True))
        s("lamp_azimuth_deg", _num("lamp_azimuth_deg", self.lamp_azimuth_deg))
        s("lamp_distance_mm", _num("lamp_distance_mm", self.lamp_distance_mm, lo=0.0, lo_open=True))
        s("lamp_half_length_mm", _num("lamp_half_length_mm", self.lamp_half_length_mm, lo=0.0, lo_open=True))
        s("lamp_centre_offset_mm", _num("lamp_centre_offset_mm", self.lamp_centre_offset_mm))
        s("lamp_falloff", _int("lamp_falloff", self.lamp_falloff, lo=0, hi=2))
        s("lamp_samples", _int("lamp_samples", self.lamp_samples, lo=1, hi=4096))
        s("supersampling", _int("supersampling", self.supersampling, lo=1, hi=16))
        s("response_offset", _triple("response_offset", self.response_offset, lo=-0.5, hi=0.5))
        s("response_gain", _triple("response_gain", self.response_gain, lo=0.0, lo_open=True))
        s("response_gamma", _triple("response_gamma", self.response_gamma, lo=0.0, lo_open=True))
        s("exposure", _num("exposure", self.exposure, lo=0.0, lo_open=True))
        if not isinstance(self.noise, (bool, np.bool_)):
            raise BTFValueError(f"ScannerModel.noise = {self.noise!r}; expected True or False")
        s("noise", bool(self.noise))
        s("full_well", _num("full_well", self.full_well, lo=0.0, lo_open=True))
        s("read_noise", _num("read_noise", self.read_noise, lo=0.0))
        if self.bits is not None:
            s("bits", _int("bits", self.bits, lo=1, hi=16))
        s("lid_albedo", _triple("lid_albedo", self.lid_albedo, lo=0.0, hi=1.0))
        if not isinstance(self.misregistration, Misregistration):
            raise BTFValueError(f"ScannerModel.misregistration = {self.misregistration!r}; "
                                f"expected a Misregistration")

    @property
    def px_per_mm(self) -> float:
        return self.dpi / MM_PER_INCH

    @property
    def tan_alpha(self) -> float:
        return math.tan(math.radians(self.lamp_angle_deg))

    @property
    def lamp_offset_mm(self) -> float:
        """Skala's ``a``: the lamp's offset along the platen, mm."""
        return self.lamp_distance_mm * math.sin(math.radians(self.lamp_angle_deg))

    @property
    def lamp_height_mm(self) -> float:
        """Skala's ``b``: the lamp's offset along the normal, mm."""
        return self.lamp_distance_mm * math.cos(math.radians(self.lamp_angle_deg))

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "ScannerModel":
        d = dict(d)
        if isinstance(d.get("misregistration"), dict):
            d["misregistration"] = Misregistration(**d["misregistration"])
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# response curve


def apply_response(linear, model: ScannerModel) -> np.ndarray:
    """Scanner response: linear values (..., 3) -> raw values in [0, 1].

    ``raw = max(linear, 0) ** (1 / gamma) / m + o``, clipped: the inverse of the paper's eq. 2.

    Examples
    --------
    >>> m = ScannerModel()
    >>> raw = apply_response(np.full(3, 0.5), m)
    >>> np.allclose(correct_response(raw, m), 0.5)
    True
    """
    lin = np.maximum(np.asarray(linear, dtype=np.float64), 0.0)
    o, m, g = (np.asarray(x) for x in (model.response_offset, model.response_gain, model.response_gamma))
    return np.clip(lin ** (1.0 / g) / m + o, 0.0, 1.0)


def correct_response(raw, model: ScannerModel) -> np.ndarray:
    """The paper's colour correction ``I_cc = ((I - o) m) ** gamma`` (eq. 2) with the model's o, m,
    gamma; negative bases give 0. Raw (..., 3) -> linear (..., 3)."""
    raw = np.asarray(raw, dtype=np.float64)
    o, m, g = (np.asarray(x) for x in (model.response_offset, model.response_gain, model.response_gamma))
    return np.maximum((raw - o) * m, 0.0) ** g


# ----------------------------------------------------------------------------------------------
# lamp


def _lamp_frame(phi_rad):
    e = np.array([math.cos(phi_rad), math.sin(phi_rad), 0.0])
    t = np.array([math.sin(phi_rad), -math.cos(phi_rad), 0.0])
    return e, t


def _lamp_beta(model: ScannerModel, along):
    """Sample angles (N, m) and weights (N, m) for points at ``along`` (m,) mm along the lamp."""
    c, l, p, n = model.lamp_distance_mm, model.lamp_half_length_mm, model.lamp_falloff, model.lamp_samples
    along = np.asarray(along, dtype=np.float64)
    # Midpoints uniform in the angle beta = atan(x / c) under which an element is seen: per d(beta)
    # an element contributes (n . d) c^(1-p) cos(beta)^(p-2), which for p = 2 is the smooth n . d.
    # Then the quadrature is exact for a Lambertian facet that sees the whole lamp, lamp ends
    # included (sums of sin and cos over equally spaced angles share one Dirichlet factor).
    b_lo, b_hi = np.arctan((-l - along) / c), np.arctan((l - along) / c)
    beta = b_lo[None] + ((np.arange(n) + 0.5) / n)[:, None] * (b_hi - b_lo)[None]
    cb = np.cos(beta)
    w = np.ones_like(beta) if p == 2 else cb ** (p - 2)
    # Normalised so that a flat Lambertian integrates to exactly 1 (the scanner's shading correction).
    w /= np.sum(w * cb, axis=0, keepdims=True) * math.cos(math.radians(model.lamp_angle_deg))
    return beta, w


def lamp_directions(model: ScannerModel, *, rotation_deg: float = 0.0, along_lamp_mm: float = 0.0):
    """The lamp's directional samples seen from one point.

    Parameters
    ----------
    model : ScannerModel
    rotation_deg : float
        Counter-clockwise rotation of the image content relative to the material (90 k plus the
        misregistration rotation for scan k); 0 gives directions in the scan image frame.
    along_lamp_mm : float
        The point's position along the lamp relative to the lamp's middle, mm.

    Returns
    -------
    directions : (N, 3) ndarray
        Unit vectors towards the lamp samples, in the material (BTF) frame.
    weights : (N,) ndarray
        Quadrature weights, normalised so that ``sum(weights * directions[:, 2]) == 1``: the scan's
        linear value is ``exposure * pi * sum_j weights[j] * ABRDF(directions[j], (0, 0, 1))``.

    Examples
    --------
    >>> d, w = lamp_directions(ScannerModel())
    >>> d.shape, round(float(np.sum(w * d[:, 2])), 12)
    ((8, 3), 1.0)
    """
    beta, w = _lamp_beta(model, np.array([float(along_lamp_mm)]))
    beta, w = beta[:, 0], w[:, 0]
    phi = math.radians(model.lamp_azimuth_deg - rotation_deg)
    e, t = _lamp_frame(phi)
    a = math.radians(model.lamp_angle_deg)
    d = (np.sin(beta)[:, None] * t + np.cos(beta)[:, None] * (math.sin(a) * e + math.cos(a) * np.array([0, 0, 1.0])))
    return d, w


def _lamp_antiderivatives(x, c, p):
    """G0 = int x r^(-p-1) dx and G1 = int r^(-p-1) dx, r = sqrt(x^2 + c^2)."""
    r = np.hypot(x, c)
    if p == 0:
        return r, np.arcsinh(x / c)
    if p == 1:
        return np.log(r), np.arctan(x / c) / c
    return -1.0 / r, x / (c * c * r)


def line_lamp_irradiance(normal, model: ScannerModel, *, rotation_index: int = 0, extra_rotation_deg=0.0,
                         along_lamp_mm=0.0) -> np.ndarray:
    """Exact line-lamp irradiance of a Lambertian facet, relative to a flat one (flat = 1).

    Skala et al.'s ``I = rho s (n_y a + n_z b)`` in this project's frame: with ``e`` the unit
    vector towards the lamp in the sample plane, ``t`` the lamp's axis and ``x`` the position of a
    lamp element relative to the point,

        E(n) = int_lit (n_t x + a n_e + b n_z) r^(-p-1) dx  /  (b int_lamp r^(-p-1) dx).

    Where the whole lamp lies above the facet's tangent plane and symmetric about the point this
    is ``n_z + tan(alpha) (n . e)``, independent of the falloff p; near a lamp end an extra
    ``kappa (n . t)`` appears; "lit" drops the part of the lamp below the tangent plane (attached
    shadow), so the value is exact for a Lambertian facet. A scan of a Lambertian of albedo rho and
    normal n reads ``exposure * rho * E(n)`` before the response curve.

    Parameters
    ----------
    normal : (..., 3) array_like
        Facet normals in the material (BTF) frame; normalised here.
    model : ScannerModel
    rotation_index : int
        Scan k: the lamp's azimuth in the material frame is ``lamp_azimuth_deg - 90 k - extra``.
    extra_rotation_deg : float or array_like
        The scan's misregistration rotation plus any local warp rotation (CCW), degrees.
    along_lamp_mm : float or array_like
        The point's position along the lamp relative to its middle, mm (broadcast with normal).

    Returns
    -------
    (...) ndarray

    Examples
    --------
    >>> m = ScannerModel()
    >>> t = np.radians(10.0)
    >>> n = [0.0, np.sin(t), np.cos(t)]            # facing the top of the sample
    >>> r = line_lamp_irradiance(n, m, rotation_index=0) / line_lamp_irradiance(n, m, rotation_index=2)
    >>> bool(np.isclose(r, (np.cos(t) + m.tan_alpha * np.sin(t)) / (np.cos(t) - m.tan_alpha * np.sin(t))))
    True
    """
    n = np.asarray(normal, dtype=np.float64)
    if n.shape[-1:] != (3,):
        raise BTFValueError(f"line_lamp_irradiance: normal of shape {n.shape}; expected (..., 3)")
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise BTFValueError("line_lamp_irradiance: zero or non-finite normal")
    n = n / norm
    phi = np.radians(model.lamp_azimuth_deg - 90.0 * rotation_index - np.asarray(extra_rotation_deg, dtype=float))
    n_e = n[..., 0] * np.cos(phi) + n[..., 1] * np.sin(phi)
    n_t = n[..., 0] * np.sin(phi) - n[..., 1] * np.cos(phi)
    c, l, a, b, p = (model.lamp_distance_mm, model.lamp_half_length_mm, model.lamp_offset_mm,
                     model.lamp_height_mm, model.lamp_falloff)
    x = np.asarray(along_lamp_mm, dtype=np.float64)
    x_lo, x_hi = -l - x, l - x
    big = a * n_e + b * n[..., 2]
    # n . p is linear in x: the lit part of the lamp is one interval, cut where n_t x + big = 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        cut = -big / n_t
    xa = np.where(n_t > 0, np.maximum(x_lo, cut), x_lo)
    xb = np.where(n_t < 0, np.minimum(x_hi, cut), x_hi)
    lit = (xb > xa) & ~((n_t == 0) & (big <= 0))
    xa, xb = np.where(lit, xa, 0.0), np.where(lit, xb, 0.0)
    g0a, g1a = _lamp_antiderivatives(xa, c, p)
    g0b, g1b = _lamp_antiderivatives(xb, c, p)
    _, f_lo = _lamp_antiderivatives(x_lo, c, p)
    _, f_hi = _lamp_antiderivatives(x_hi, c, p)
    e = (n_t * (g0b - g0a) + big * (g1b - g1a)) / (b * (f_hi - f_lo))
    return np.where(lit, np.maximum(e, 0.0), 0.0)


def line_lamp_strength(model: ScannerModel) -> float:
    """Skala's ``s`` generalised to the model's falloff: ``int r^(-p-1) dx`` over a lamp centred on
    the point (1/mm^p). For p = 0 it is ``2 ln((l + sqrt(l^2 + c^2)) / c)``. Only the *relative*
    irradiance matters to the scans (shading correction), this is for comparison with the paper."""
    c, l, p = model.lamp_distance_mm, model.lamp_half_length_mm, model.lamp_falloff
    r = math.hypot(l, c)
    if p == 0:
        return 2.0 * math.log((l + r) / c)
    if p == 1:
        return 2.0 * math.atan(l / c) / c
    return 2.0 * l / (c * c * r)


# ----------------------------------------------------------------------------------------------
# warp


@dataclass(frozen=True, eq=False)
class WarpField:
    """One realised warp: material point (u, v) lies at (u, v) + D(u, v) before the rigid transform,

        D_c(u, v) = sum_k A[k, c] sin(2 pi (f[k, 0] u + f[k, 1] v) + phase[k, c]),   c = u, v.

    Attributes
    ----------
    freqs : (K, 2) ndarray, cycles per mm
    phases : (K, 2) ndarray, radians
    amplitudes : (K, 2) ndarray, mm
    """

    freqs: np.ndarray
    phases: np.ndarray
    amplitudes: np.ndarray

    @classmethod
    def random(cls, warp: Warp, size_mm, rng: np.random.Generator) -> "WarpField":
        k = warp.modes
        lam = np.exp(rng.uniform(math.log(warp.min_wavelength_mm), math.log(warp.max_wavelength_mm), k))
        psi = rng.uniform(0, 2 * math.pi, k)
        freqs = np.stack([np.cos(psi), np.sin(psi)], axis=1) / lam[:, None]
        phases = rng.uniform(0, 2 * math.pi, (k, 2))
        amps = rng.standard_normal((k, 2))
        f = cls(freqs, phases, amps)
        # Scale so that the largest displacement over the sample is exactly amplitude_mm.
        w, h = size_mm
        gu, gv = np.meshgrid(np.linspace(0, w, 65), np.linspace(0, h, 65))
        du, dv = f.displacement(gu.ravel(), gv.ravel())
        peak = float(np.max(np.hypot(du, dv)))
        scale = warp.amplitude_mm / peak if peak > 0 else 0.0
        return cls(freqs, phases, amps * scale)

    def _arg(self, u, v):
        return 2 * math.pi * (np.multiply.outer(u, self.freqs[:, 0]) + np.multiply.outer(v, self.freqs[:, 1]))

    def displacement(self, u, v):
        """D(u, v): two arrays like ``u``, mm."""
        arg = self._arg(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        du = np.sin(arg + self.phases[:, 0]) @ self.amplitudes[:, 0]
        dv = np.sin(arg + self.phases[:, 1]) @ self.amplitudes[:, 1]
        return du, dv

    def jacobian(self, u, v):
        """Derivatives (dDu/du, dDu/dv, dDv/du, dDv/dv) of the displacement, each like ``u``."""
        arg = self._arg(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        cu, cv = np.cos(arg + self.phases[:, 0]), np.cos(arg + self.phases[:, 1])
        g = 2 * math.pi * self.freqs
        return (cu @ (self.amplitudes[:, 0] * g[:, 0]), cu @ (self.amplitudes[:, 0] * g[:, 1]),
                cv @ (self.amplitudes[:, 1] * g[:, 0]), cv @ (self.amplitudes[:, 1] * g[:, 1]))

    def rotation(self, u, v):
        """Local rotation of the material by the warp, radians, CCW in the image (y up): the
        rotation of the polar decomposition of the warp's Jacobian."""
        uu, uv, vu, vv = self.jacobian(u, v)
        # atan2(J10 - J01, J00 + J11) is the angle in (u, v) with v down, i.e. clockwise on screen.
        return -np.arctan2(vu - uv, 2.0 + uu + vv)

    def invert(self, wu, wv, iterations: int = 12, guess=None):
        """Material (u, v) whose warped position is (wu, wv): fixed-point iteration, which converges
        because |grad D| <= 2 pi amplitude / wavelength <= 0.5 (checked by :class:`Warp`);
        typically |grad D| < 0.1, so 12 iterations reach 1e-12 of the amplitude."""
        wu, wv = np.asarray(wu, dtype=np.float64), np.asarray(wv, dtype=np.float64)
        u, v = (wu, wv) if guess is None else guess
        for _ in range(iterations):
            du, dv = self.displacement(u, v)
            u, v = wu - du, wv - dv
        return u, v

    def fast_inverse(self, box, spacing: float = 0.25, iterations: int = 2):
        """A faster :meth:`invert` for many points inside ``box`` = (u0, u1, v0, v1) mm.

        The inverse offset is tabulated on a grid of ``spacing`` mm and interpolated bilinearly
        (error about spacing^2 |D''| / 8, < 1e-3 mm for the default warps), then refined by
        ``iterations`` exact fixed-point steps, each of which multiplies the error by |grad D|.
        """
        from scipy.ndimage import map_coordinates

        u0, u1, v0, v1 = box
        gu = u0 + spacing * np.arange(int(math.ceil((u1 - u0) / spacing)) + 2)
        gv = v0 + spacing * np.arange(int(math.ceil((v1 - v0) / spacing)) + 2)
        guu, gvv = np.meshgrid(gu, gv)
        iu, iv = self.invert(guu, gvv)
        off_u, off_v = iu - guu, iv - gvv

        def inverse(wu, wv):
            wu, wv = np.asarray(wu, dtype=np.float64), np.asarray(wv, dtype=np.float64)
            coords = np.stack([(wv - v0) / spacing, (wu - u0) / spacing])
            ou = map_coordinates(off_u, coords, order=1, mode="nearest")
            ov = map_coordinates(off_v, coords, order=1, mode="nearest")
            return self.invert(wu, wv, iterations, guess=(wu + ou, wv + ov))
        return inverse

    def to_json(self) -> dict:
        return {"formula": "D_c(u,v) = sum_k A[k,c] sin(2 pi (f[k,0] u + f[k,1] v) + phase[k,c]); "
                           "material point (u,v) [mm] lies at (u,v) + D before the rigid transform",
                "freqs_per_mm": self.freqs.tolist(), "phases_rad": self.phases.tolist(),
                "amplitudes_mm": self.amplitudes.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "WarpField":
        return cls(np.asarray(d["freqs_per_mm"], float), np.asarray(d["phases_rad"], float),
                   np.asarray(d["amplitudes_mm"], float))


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
        ``rotation_deg`` (CCW), ``shift_mm`` (platen x right, y down), ``axis_scale``.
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
    move = mis.shift_mm * math.sqrt(2) + half_diag * (math.sin(math.radians(mis.rotation_deg)) + abs(mis.axis_scale))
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
    scale = np.diag([ppm, ppm * (1.0 + mis.axis_scale)])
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
        xp = (px - cx) / ppm
        yp = -(py - cy) / (ppm * (1.0 + mis.axis_scale))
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
                         "axis_scale": mis.axis_scale},
        labels=labels, size_mm=size, margin_mm=margin, fiducial=fid, model=model, seed=seed,
        evaluations=evaluations, elapsed_s=time.perf_counter() - t_start)


def scan_rotations(material, model: ScannerModel | None = None, *, seed: int, rotations=(0, 1, 2, 3), **kwargs):
    """The usual four scans (k = 0..3) of one sample: a list of :class:`ScanResult`."""
    return [scan(material, k, model, seed=seed, **kwargs) for k in rotations]


# ----------------------------------------------------------------------------------------------
# files


def write_scan_tiff(path, result, *, dpi: float | None = None) -> Path:
    """Write a scan as a 16-bit RGB TIFF whose resolution tags carry its dpi, atomically.

    Parameters
    ----------
    path : str or Path
        Output ``.tif``/``.tiff`` file.
    result : ScanResult or (H, W, 3) array_like
        The scan; for a bare array ``dpi`` is required.
    dpi : float, optional
        Overrides ``result.dpi``.

    Examples
    --------
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "flat.tif")
    >>> _ = write_scan_tiff(path, np.full((4, 6, 3), 0.5), dpi=300)
    >>> image, dpi = read_scan_tiff(path)
    >>> image.shape, dpi
    ((4, 6, 3), 300.0)
    """
    if isinstance(result, ScanResult):
        image, dpi = result.image, result.dpi if dpi is None else dpi
    else:
        image = np.asarray(result)
    if dpi is None:
        raise BTFValueError(f"write_scan_tiff {path}: no dpi given for a bare image")
    dpi = _num("dpi", dpi, lo=0.0, lo_open=True, owner="write_scan_tiff")
    if Path(path).suffix.lower() not in (".tif", ".tiff"):
        raise BTFValueError(f"write_scan_tiff: {path}; expected a .tif or .tiff name")
    if image.ndim != 3 or image.shape[2] != 3:
        raise BTFValueError(f"write_scan_tiff {path}: image of shape {image.shape}; expected (H, W, 3)")
    attrs = {"XResolution": float(dpi), "YResolution": float(dpi), "ResolutionUnit": "inch",
             "Software": "btf_core.synth.scanner"}
    return write_image(path, image, dtype="uint16", attributes=attrs)


def read_scan_tiff(path) -> tuple[np.ndarray, float]:
    """Read a scan TIFF: (H, W, 3) float32 in [0, 1] and its dpi (from the resolution tags)."""
    img, attrs = read_image(path)
    dpi = dpi_from_attributes(attrs)
    if dpi is None:
        raise BTFFormatError(f"no usable resolution (XResolution={attrs.get('XResolution')!r}, "
                             f"ResolutionUnit={attrs.get('ResolutionUnit')!r}); expected dpi in the TIFF "
                             "resolution tags", path, "XResolution")
    return img, dpi


# ----------------------------------------------------------------------------------------------
# ColorChecker grey row


class _GreyChart:
    """Flat Lambertian patches in a grid on a card (a duck-typed material); ``grid`` is (rows, n, 3)."""

    def __init__(self, grid, patch_mm, gap_mm, card_albedo):
        self.grid = grid
        self.patch, self.gap, self.card = patch_mm, gap_mm, card_albedo
        rows, n = grid.shape[:2]
        self.size_mm = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)

    def evaluate(self, u, v, light, view):
        pitch = self.patch + self.gap
        rows, n = self.grid.shape[:2]
        i = np.floor((u - self.gap) / pitch).astype(np.int64)
        j = np.floor((v - self.gap) / pitch).astype(np.int64)
        inside = ((u - self.gap - i * pitch) < self.patch) & (i >= 0) & (i < n) \
            & ((v - self.gap - j * pitch) < self.patch) & (j >= 0) & (j < rows)
        rho = np.broadcast_to(np.asarray(self.card, dtype=np.float64), (u.size, 3)).copy()
        rho[inside] = self.grid[j[inside], i[inside]]
        cos = np.clip(np.broadcast_to(light, (u.size, 3))[:, 2], 0.0, None)
        return rho * (cos / math.pi)[:, None]


def _chart_reflectances(reflectances):
    r = np.asarray(reflectances, dtype=np.float64)
    if r.ndim == 1:
        r = np.repeat(r[:, None], 3, axis=1)
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] < 1 or np.any(~np.isfinite(r)) or np.any(r < 0) or np.any(r > 1):
        raise BTFValueError(f"colorchecker: reflectances of shape {r.shape}; expected (n,) or (n, 3) values in [0, 1]")
    return r


#: sRGB (8 bit) of the 18 coloured ColorChecker patches, rows 1-3 left to right (BabelColor's averages);
#: decoded to linear they serve as plausible reflectances for the chart framing's other rows.
COLORCHECKER_COLOUR_SRGB8 = (
    (115, 82, 68), (194, 150, 130), (98, 122, 157), (87, 108, 67), (133, 128, 177), (103, 189, 170),
    (214, 126, 44), (80, 91, 166), (193, 90, 99), (94, 60, 108), (157, 188, 64), (224, 163, 46),
    (56, 61, 150), (70, 148, 73), (175, 54, 60), (231, 199, 31), (187, 86, 149), (8, 133, 161))

#: Framings of :func:`colorchecker_scan`: the six patches only, the grey-row card, the whole 4 x 6 chart.
COLORCHECKER_CROPS = ("tight", "card", "chart")


def _chart_grid(refl, crop):
    """(rows, n, 3) reflectances: the grey row alone, or below three rows of the chart's colours."""
    if crop != "chart":
        return refl[None]
    c = np.asarray(COLORCHECKER_COLOUR_SRGB8, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).reshape(3, 6, 3)
    n = refl.shape[0]
    colours = lin[:, np.arange(n) % 6]  # other row lengths repeat the chart's columns
    return np.concatenate([colours, refl[None]], axis=0)


def _check_crop(crop, owner):
    if crop not in COLORCHECKER_CROPS:
        raise BTFValueError(f"{owner}: crop = {crop!r}; expected one of {', '.join(COLORCHECKER_CROPS)}")
    return crop


def _tight_window(n, rows, patch_mm, gap_mm, ppm):
    """(row0, row1, col0, col1) of the pixels whose centres lie on the grey row's patches (the last row)
    in an image of the card rendered without margin: what a crop to the patches keeps."""
    size = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)
    wpx, hpx = _image_size(size, 0.0, 0.0, 0, ppm)
    cx, cy = (wpx - 1) / 2.0, (hpx - 1) / 2.0

    def span(lo_mm, hi_mm, centre_px, centre_mm):
        lo = math.ceil((lo_mm - centre_mm) * ppm + centre_px - 1e-9)
        hi = math.ceil((hi_mm - centre_mm) * ppm + centre_px - 1e-9)
        return lo, hi

    v0 = gap_mm + (rows - 1) * (patch_mm + gap_mm)
    r0, r1 = span(v0, v0 + patch_mm, cy, size[1] / 2)
    c0, c1 = span(gap_mm, size[0] - gap_mm, cx, size[0] / 2)
    return r0, r1, c0, c1


def patch_boxes(model: ScannerModel | None = None, *, n: int = 6, patch_mm: float = 10.0, gap_mm: float = 3.0,
                margin_mm: float = 3.0, inset_mm: float = 1.5, crop: str = "card") -> list[tuple[int, int, int, int]]:
    """Pixel boxes inside each grey patch of :func:`colorchecker_scan`'s image (same layout arguments).

    Returns
    -------
    list of (row0, row1, col0, col1)
        Half-open index ranges, one per patch in the order of the reflectances (left to right);
        every pixel of a box lies at least ``inset_mm`` inside its patch, away from edge blur.

    Examples
    --------
    >>> boxes = patch_boxes(ScannerModel(dpi=100))
    >>> len(boxes), boxes[0]
    (6, (30, 57, 30, 57))
    """
    model = ScannerModel() if model is None else model
    n = _int("n", n, lo=1, owner="patch_boxes")
    patch_mm = _num("patch_mm", patch_mm, lo=0.0, lo_open=True, owner="patch_boxes")
    gap_mm = _num("gap_mm", gap_mm, lo=0.0, owner="patch_boxes")
    margin_mm = _num("margin_mm", margin_mm, lo=0.0, owner="patch_boxes")
    inset_mm = _num("inset_mm", inset_mm, lo=0.0, hi=patch_mm / 2, hi_open=True, owner="patch_boxes")
    crop = _check_crop(crop, "patch_boxes")
    rows = 4 if crop == "chart" else 1
    size = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)
    ppm = model.px_per_mm
    margin = 0.0 if crop == "tight" else margin_mm
    wpx, hpx = _image_size(size, 0.0, margin, 0, ppm)
    cx, cy = (wpx - 1) / 2.0, (hpx - 1) / 2.0
    dr, dc = _tight_window(n, rows, patch_mm, gap_mm, ppm)[::2] if crop == "tight" else (0, 0)
    half = 0.5 / ppm  # a pixel's half width, mm: its whole footprint must be inside

    def span(lo_mm, hi_mm, centre_px, centre_mm):
        lo = math.ceil((lo_mm + inset_mm + half - centre_mm) * ppm + centre_px - 1e-9)
        hi = math.floor((hi_mm - inset_mm - half - centre_mm) * ppm + centre_px + 1e-9) + 1
        return lo, hi

    v0 = gap_mm + (rows - 1) * (patch_mm + gap_mm)
    boxes = []
    for i in range(n):
        u0 = gap_mm + i * (patch_mm + gap_mm)
        c0, c1 = span(u0, u0 + patch_mm, cx, size[0] / 2)
        r0, r1 = span(v0, v0 + patch_mm, cy, size[1] / 2)
        if c1 <= c0 or r1 <= r0:
            raise BTFValueError(f"patch_boxes: a {patch_mm} mm patch at {model.dpi} dpi leaves no pixel "
                                f"{inset_mm} mm inside its edges; use a larger patch or dpi")
        boxes.append((r0 - dr, r1 - dr, c0 - dc, c1 - dc))
    return boxes


def colorchecker_scan(model: ScannerModel | None = None, *, seed: int, reflectances=PAPER_GREYS,
                      patch_mm: float = 10.0, gap_mm: float = 3.0, margin_mm: float = 3.0,
                      card_albedo: float = 0.03, inset_mm: float = 1.5, crop: str = "card") -> ScanResult:
    """Scan a ColorChecker grey row: flat Lambertian patches in a row on a black card.

    Same lamp, response curve, noise and quantisation as :func:`scan`; no misregistration. The
    patches run left to right in the order of ``reflectances`` (default Black ... White with the
    paper's values; :data:`COLOURCHECKER_2014_GREYS` is the alternative), each ``patch_mm`` square,
    ``gap_mm`` apart and from the card's edge.

    ``crop`` frames the picture as users do: ``"card"`` the grey-row card with ``margin_mm`` of lid
    around it; ``"tight"`` cut to the six patches (the patches touch the image's border, only the card
    between them is left); ``"chart"`` a whole 4 x 6 ColorChecker, three rows of the chart's colours
    above the grey row, with ``margin_mm`` of lid around it. (A real chart has White on the left: flip
    the image, or pass the reflectances in that order.)

    Returns
    -------
    ScanResult
        ``.image`` is the scan; ``.extra["patches"]`` lists name, reflectance and pixel box
        (as :func:`patch_boxes`) of every grey patch. Write it with :func:`write_scan_tiff`.

    Examples
    --------
    >>> r = colorchecker_scan(ScannerModel(dpi=100), seed=0)
    >>> r0, r1, c0, c1 = r.extra["patches"][5]["box"]
    >>> float(r.image[r0:r1, c0:c1].mean()) > 0.7          # white patch
    True
    >>> colorchecker_scan(ScannerModel(dpi=100), seed=0, crop="tight").image.shape
    (39, 295, 3)
    """
    model = ScannerModel() if model is None else model
    refl = _chart_reflectances(reflectances)
    card = _num("card_albedo", card_albedo, lo=0.0, hi=1.0, owner="colorchecker_scan")
    crop = _check_crop(crop, "colorchecker_scan")
    grid = _chart_grid(refl, crop)
    chart = _GreyChart(grid, patch_mm, gap_mm, card)
    # A flat Lambertian reads exposure * albedo for any lamp sampling, so one sample is exact.
    res = scan(chart, 0, dataclasses.replace(model, lamp_samples=1), seed=seed, misregistration=False,
               margin_mm=0.0 if crop == "tight" else margin_mm)
    res.model = model
    if crop == "tight":
        r0, r1, c0, c1 = _tight_window(refl.shape[0], 1, patch_mm, gap_mm, model.px_per_mm)
        t = res.transform.copy()
        t[0, 2] -= c0
        t[1, 2] -= r0
        res = dataclasses.replace(res, image=np.ascontiguousarray(res.image[r0:r1, c0:c1]),
                                  labels=np.ascontiguousarray(res.labels[r0:r1, c0:c1]), transform=t, margin_mm=0.0)
    boxes = patch_boxes(model, n=len(refl), patch_mm=patch_mm, gap_mm=gap_mm, margin_mm=margin_mm, inset_mm=inset_mm,
                        crop=crop)
    names = GREY_PATCH_NAMES if len(refl) == len(GREY_PATCH_NAMES) else tuple(f"patch{i}" for i in range(len(refl)))
    res.extra["patches"] = [{"name": nm, "reflectance": rf.tolist(), "box": list(b)}
                            for nm, rf, b in zip(names, refl, boxes)]
    res.extra["chart"] = {"patch_mm": patch_mm, "gap_mm": gap_mm, "card_albedo": card, "lamp_samples_used": 1,
                          "crop": crop, "rows": int(grid.shape[0]), "grey_row": int(grid.shape[0]) - 1,
                          "box_convention": "(row0, row1, col0, col1), half-open pixel index ranges"}
    if crop == "chart":
        res.extra["chart"]["other_rows_linear_rgb"] = grid[:-1].tolist()
    return res


def truth_json(result: ScanResult) -> str:
    """``json.dumps`` of :meth:`ScanResult.to_json`, indented (for truth.json files)."""
    return json.dumps(result.to_json(), indent=1)
