"""The three affines as one rigid sample seen through one scanner (issue 20).

Between the four scans the sample is turned on the glass and nothing else: it is rigid, and the
scanner's pixel grid is the same in every scan. With ``D = [[1, tan(a)], [0, 1 + s]]`` the scanner's
pixels against the platen (``s``: the difference in scale between its two axes, the carriage's step
against the sensor's pitch; ``a``: the carriage's skew off the perpendicular to the sensor), scan k's
pixels are ``D (R_k m + t_k)`` of the material point ``m``, so the linear part of the mapping from
scan 0's pixels to scan k's is

    L_k = D R(phi_k) D^-1                   (one grid for all three, one rotation each)

Five numbers where the three free affines have twelve. Each affine's linear part is fitted from
gradient features whose lamp, shading and noise differ between the scans, and a shear or a scale
that the texture fits is there in one scan only: the model takes it out. Measured on
``bench/bench_registration.py`` (every family x {flat, relief} x {lid, fill} x {carrier, none}, 300 dpi):
the worst accepted scan from 0.35 texel (a wood filling the scan, its opposite scan; now under 0.17)
to 0.19 (the leather's 270-degree scan with a lid, whose shear both its estimates shared, 0.28 before).

Each scan's mapping is kept where the registration fixes it best, at the centre of the material
they share (``anchor``); only its linear part changes around it.

Where the free affines are further from any such set than :data:`MAX_MISFIT_TEXELS` at a corner of
the material (the sample stretched or slipped between scans, or a registration is wrong: glossy
leather and wood filling the scan, whose texture registration the lamp biases, measured 0.26-1.5
texel), they are kept as they are and the misfit is recorded: the residual check decides then, as it
does for those made rigid (the glossy ones under half a texel are refused by their residuals), and
no residual is below that misfit (:func:`~btf_core.prepare.lamp_matched.accept`). Mirrored scans and
non-rigid flows keep their own affines (a flow is relative to its affine).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares

from ..util import map_threads
from . import register as reg_mod

__all__ = ["MAX_MISFIT_TEXELS", "RigidFit", "fit_rigid", "apply_rigid", "apply_rigid_warped"]

#: the largest distance (output texels) at a corner of the material between a free affine and its
#: rigid form for which the rigid set is taken; the accepted bench cases were 0.01-0.40 apart
MAX_MISFIT_TEXELS = 0.5


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _linear(s: float, phi: float, skew: float = 0.0) -> np.ndarray:
    D = np.array([[1.0, skew], [0.0, 1.0 + s]])
    return D @ _rot(phi) @ np.linalg.inv(D)


@dataclasses.dataclass
class RigidFit:
    """The rigid form of a set of affines.

    matrices : scan index -> (2, 3), reference pixel -> scan pixel, equal to the free one at ``anchor``.
    axis_scale : s of ``D`` (module notes).
    axis_skew_deg : a of ``D``, degrees.
    rotations_deg : scan index -> phi_k, the angle of ``R`` in pixel coordinates (x right, y down).
    misfit_px : scan index -> the largest distance (scan pixels) from the free affine over ``corners``.
    """

    matrices: dict
    axis_scale: float
    axis_skew_deg: float
    rotations_deg: dict
    misfit_px: dict

    def to_json(self) -> dict:
        return {"axis_scale": float(self.axis_scale), "axis_skew_deg": float(self.axis_skew_deg),
                "rotations_deg": {str(k): float(v) for k, v in self.rotations_deg.items()},
                "misfit_px": {str(k): float(v) for k, v in self.misfit_px.items()}}


def fit_rigid(matrices: dict, anchor, corners) -> RigidFit:
    """Least-squares rigid form (module notes) of ``matrices`` (scan index -> (2, 3) affine).

    anchor : (x, y) reference pixel where each mapping is kept.
    corners : (n, 2) reference pixels over which the misfit is measured (the material's corners).

    Examples
    --------
    >>> m = {k: np.hstack([_linear(0.003, np.radians(a), 0.002), [[3.0], [250.0]]])
    ...      for k, a in ((1, -90.4), (2, 179.8), (3, 90.1))}
    >>> f = fit_rigid(m, (100, 100), [(0, 0), (200, 200)])
    >>> round(f.axis_scale, 6), round(np.tan(np.radians(f.axis_skew_deg)), 6), round(f.rotations_deg[1], 3)
    (0.003, 0.002, -90.4)
    >>> max(f.misfit_px.values()) < 1e-6
    True
    """
    keys = sorted(matrices)
    M = {k: np.asarray(matrices[k], np.float64) for k in keys}

    def residuals(q):  # q = (s, tan a, phi_1, ...)
        return np.concatenate([(_linear(q[0], q[2 + i], q[1]) - M[k][:, :2]).ravel() for i, k in enumerate(keys)])

    q0 = [0.0, 0.0] + [float(np.arctan2(M[k][1, 0] - M[k][0, 1], M[k][0, 0] + M[k][1, 1])) for k in keys]
    q = least_squares(residuals, q0, xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    a = np.asarray(anchor, np.float64)
    pts = np.vstack([np.asarray(corners, np.float64).T, np.ones(len(corners))])
    out, misfit = {}, {}
    for i, k in enumerate(keys):
        L = _linear(q[0], q[2 + i], q[1])
        t = M[k][:, :2] @ a + M[k][:, 2] - L @ a
        out[k] = np.hstack([L, t[:, None]])
        misfit[k] = float(np.sqrt(np.sum((M[k] @ pts - out[k] @ pts) ** 2, axis=0)).max())
    return RigidFit(out, float(q[0]), float(np.degrees(np.arctan(q[1]))),
                    {k: float(np.degrees(q[2 + i])) for i, k in enumerate(keys)}, misfit)


def apply_rigid(regs, cover, px_per_texel: float, *, limit_texels: float = MAX_MISFIT_TEXELS):
    """``regs`` (four entries, None first) with the affines of scans 1..3 replaced by their rigid form
    (:func:`fit_rigid`, anchored at the centre of ``cover``, the (H, W) bool reference pixels that all
    four scans hold and the registration used, misfit at its bounding box's corners) where the misfit is
    at most
    ``limit_texels`` output texels of ``px_per_texel`` reference pixels. Every registration records
    ``details["rigid"]`` (the fit, ``applied`` and why not). Mirrored scans or flows: unchanged.

    Where applied, a scan's ``residual_px`` is at least its misfit: the free affine and the rigid one are
    two estimates, and the residual measured with the first (a carrier's) does not see the distance to
    the second. (Residuals measured again on the new alignment, as the lamp-matched ones are, replace it.)"""
    regs = list(regs)
    ys, xs = np.nonzero(cover)
    why = ("a mirrored scan" if any(r.mirrored for r in regs[1:]) else
           "a non-rigid flow" if any(r.flow is not None for r in regs[1:]) else
           "no pixels that all four scans hold" if xs.size == 0 else None)
    if why is not None:
        return [regs[0]] + [dataclasses.replace(r, details={**r.details, "rigid": {"applied": False, "why_not": why}})
                            for r in regs[1:]]
    anchor = (float(xs.mean()), float(ys.mean()))
    corners = [(x, y) for x in (xs.min(), xs.max()) for y in (ys.min(), ys.max())]
    fit = fit_rigid({k: regs[k].matrix for k in (1, 2, 3)}, anchor, corners)
    worst = max(fit.misfit_px.values()) / px_per_texel
    applied = worst <= limit_texels
    rec = {**fit.to_json(), "anchor_px": list(anchor), "misfit_texels": worst, "limit_texels": limit_texels,
           "applied": bool(applied)}
    if not applied:
        rec["why_not"] = (f"the free affines lie up to {worst:.2f} texel from any rigid set (max {limit_texels:g}): "
                          "the sample moved other than rigidly, or a registration is off")
    for k in (1, 2, 3):
        r = regs[k]
        matrix = fit.matrices[k] if applied else r.matrix
        details = {**r.details, "rigid": rec}
        if applied:
            details["free_matrix"] = np.asarray(r.matrix, np.float64).tolist()
        residual = max(r.residual_px, fit.misfit_px[k]) if applied else r.residual_px
        regs[k] = dataclasses.replace(r, matrix=matrix, residual_px=float(residual), details=details)
    return regs


def apply_rigid_warped(lin, regs, warped, valid, px_per_texel: float, *, mask=None, threads=None):
    """:func:`apply_rigid` on scans resampled into the reference frame: ``warped`` / ``valid`` (four
    entries, scan 0 first) give the cover, ``mask`` (the registration's region, or None) narrows it,
    and where the rigid set is taken scans 1..3 of ``lin`` are resampled again through it. Returns
    ``(regs, warped, valid)`` as new lists."""
    held = np.logical_and.reduce(valid)  # anchored where the registration was made: --region's part
    regs = apply_rigid(regs, held if mask is None else held & mask, px_per_texel)
    warped, valid = list(warped), list(valid)
    if regs[1].details["rigid"]["applied"]:
        shape = np.shape(valid[0])
        for i, (w, v) in zip(range(1, 4), map_threads(lambda i: reg_mod.warp(lin[i], regs[i], shape), range(1, 4),
                                                       threads=threads)):
            warped[i], valid[i] = w, v
    return regs, warped, valid
