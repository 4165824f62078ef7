"""The simulated flatbed scanner's parameters (:class:`ScannerModel`, :class:`Misregistration`,
:class:`Warp`, :class:`Fiducial`) and its response curve. Public through :mod:`btf_core.synth.scanner`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..errors import BTFValueError

MM_PER_INCH = 25.4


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
    axis_skew_deg : float
        The carriage runs this many degrees off the perpendicular to the CCD line: a platen point
        ``(x, y)`` (mm, y along the carriage) is imaged at column ``x + tan(skew) y``. Also a fixed
        property of the scanner; 0 (the default) is a square grid.

    Examples
    --------
    >>> Misregistration.none().rotation_deg
    0.0
    """

    rotation_deg: float = 1.5
    shift_mm: float = 1.0
    axis_scale: float = 0.003
    axis_skew_deg: float = 0.0

    def __post_init__(self):
        for name, lo, hi in (("rotation_deg", 0.0, 45.0), ("shift_mm", 0.0, None), ("axis_scale", -0.1, 0.1),
                             ("axis_skew_deg", -5.0, 5.0)):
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
