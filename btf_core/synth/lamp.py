"""The scanner's line lamp: its directional samples and the exact irradiance of a Lambertian facet
(:mod:`btf_core.synth.scanner`). Frames as in :mod:`btf_core.synth.scanner`.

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
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import BTFValueError
from .scanner_model import ScannerModel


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
