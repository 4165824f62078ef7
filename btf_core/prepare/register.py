"""Automatic, sub-pixel, affine registration of the four flatbed scans (docs/method.md 3).

Scan k shows the sample turned k x 90 degrees, lit by a lamp that is fixed in the scanner, so the
shading of every bump differs between scans. Intensity-based matching is biased by that change
(docs/sources.md, scanner photometry 2.3: raw-grey ECC converges about 6 px off). This module
therefore matches

* the **printed carrier** (fiducial) when there is one: flat and matte, it looks the same under
  every lamp position and does not follow the material's non-rigid warp, so masked ECC on its
  grey values is both unbiased and precise (``method="fiducial"``);
* otherwise the **gradient magnitude** of the grey image (``method="gradient-ecc"``), which keeps
  the sample's outline and its albedo edges and is far less sensitive to the light direction.

Steps: (1) the quarter turn (and optionally a mirror): every ``np.rot90`` candidate is scored by
Hann-windowed phase correlation plus NCC of downsampled, locally normalised grey images; (2) the
coarse translation from the same correlation; (3) coarse-to-fine ``cv2.findTransformECC`` with an
affine model (a flatbed's axes are not equally scaled, docs/sources.md, scanner photometry 1.3, so a
rigid model leaves pixels of error after a 90-degree turn); for colour scans without a carrier, ECC
is tried on the gradient magnitude of the chromaticity as well and the feature that matches better
is kept;
(4) optionally a smooth non-rigid residual, fitted on **chromaticity** (never luminance: shading
would be read as motion), cross-checked on gradient magnitude and dropped where the texture varies
in one direction only over most of the sample (a grain: along it neither the flow nor the
residual sees anything); (5) quality figures, a
:class:`~btf_core.errors.BTFValueError` naming them when they say the result cannot be trusted.
For a series of turned scans, :func:`refine_flows` then tests whether the chromaticity pattern
itself moves with the lamp (highlights and coloured shadows rather than albedo: leather) and, if
so, refits the flows with that displacement as a separate unknown: the interior's chromaticity
gives their shape, the sample's outline their level.

Measured on the synthetic scanner (:mod:`btf_core.synth.scanner`, 150-200 dpi, 20-22 mm samples;
RMS over the material of the mapping error against the known transforms): 0.01-0.04 px with the
carrier, 0.02-0.07 px without it (leather, wallpaper, wood; 0.1-0.3 px when the scan is rendered
without anti-aliasing), 0.15-0.25 px with the default 0.2 mm warp and the flow on wallpaper and
cloth. On leather the pairwise chromaticity flow follows the lamp (1.2-1.7 px off, worse than the
affine alone); with :func:`refine_flows` it is 0.14-0.41 px (0.4-1.2 px with the affine only).
A 2688 x 2688 scan (50 mm at 1200 dpi) registers in about 5 s without the carrier (0.06-0.09 px;
1.8 s and 0.3 px with ``max_ecc_side=1400``) and in about 2 s with it (0.01-0.02 px), on two cores.

Conventions
-----------
Pixel ``(x, y)`` = (column, row), pixel centres at integer coordinates (as in OpenCV, scipy and
:mod:`btf_core.synth.scanner`). :attr:`Registration.matrix` maps a *reference* pixel to a pixel of
the *original* scan as it was passed in (not rotated, not mirrored)::

    [x_s, y_s] = matrix @ [x_r + flow[y_r, x_r, 0], y_r + flow[y_r, x_r, 1], 1]

so resampling a scan into the reference frame is sampling it at those positions
(:func:`warp`). ``rotation_k`` and ``mirrored`` only describe the coarse turn that the matrix
contains: ``np.rot90(np.fliplr(scan) if mirrored else scan, rotation_k)`` is the scan roughly in
the reference orientation. For scan k of the usual series (sample turned k x 90 degrees
clockwise, content counter-clockwise) ``rotation_k == (-k) % 4``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage, sparse

from ..errors import BTFCancelled, BTFValueError
from ..util import map_threads, threads_for

__all__ = ["Registration", "find_rotation", "register", "refine_flows", "warp", "detect_fiducial",
           "rotation_matrix", "flow_at", "MIN_CORRELATION", "MAX_RESIDUAL_PX", "MAX_RESIDUAL_GRADIENT_PX",
           "LAMP_MODEL_RATIO", "MAX_FLOW_DISAGREEMENT_PX", "MAX_FLOW_APERTURE_FRACTION"]

#: Default lowest acceptable :attr:`Registration.correlation`. Scans of the same sample measured
#: 0.78-1.0 on the synthetic families, different samples of one family and size -0.2-0.34.
MIN_CORRELATION = 0.6
# A correlation below MIN_CORRELATION is still accepted when it stands out from the same images'
# correlation at wrong positions (_match_correlation's null) by this much, and is at least this share
# of MIN_CORRELATION. Small pieces need it: a 12.8 mm leather at 300-600 dpi measured 0.50 under the
# opposite lamp (its groove shading reverses, and the level's 2 px blur is only 0.2 mm there against
# 0.5 mm on a 51 mm piece), 0.10 above its null median (0.37-0.34 under the side lamps); other samples,
# of the same family or another, scored -0.16-0.13, within 0.01 of theirs (0.06 on a level of 100 px).
_NULL_MARGIN = 0.07
_NULL_FLOOR = 0.75
# Shifts (level pixels) at which the null is measured, 8 directions each: several blur widths, and
# not multiples of one another, so that a periodic texture cannot line up at most of them.
_NULL_RADII = (6, 9, 13)
#: Default largest acceptable :attr:`Registration.residual_px` on the printed carrier, pixels.
MAX_RESIDUAL_PX = 0.3
#: The same without a carrier, where local shifts of gradient magnitude also carry the shading's bias.
MAX_RESIDUAL_GRADIENT_PX = 1.0
#: Peak memory of one :func:`register` (and of one scan's refit in :func:`refine_flows`) per pixel of
#: the reference, bytes: what decides how many scans are registered at once (measured at 1200 dpi).
BYTES_PER_PIXEL = 110


def scan_threads(n: int, shape) -> int:
    """How many of ``n`` scans to register (or refit) at once for a reference of ``shape``."""
    return threads_for(n, BYTES_PER_PIXEL * shape[0] * shape[1])

# Longest side of the images on which the 90-degree turn is searched: a few hundred pixels keep the
# sample's texture recognisable while 8 candidates cost a few milliseconds.
_ROTATION_SIDE = 256
# Pixels at the image border that ECC ignores (reach of the Gaussian and Sobel filters).
_FEATURE_BORDER = 4
# Longest side of the coarsest ECC level: large enough that the outline and the print pattern
# dominate, small enough that the coarse translation (+- 1 px there) is inside ECC's basin.
_COARSE_SIDE = 160
# Longest side of the finest ECC level on the printed carrier: its cells are large and flat, so
# half resolution of a 2568 px scan already gave 0.014-0.019 px (0.009 px at full resolution, at
# 8 times the cost).
_FIDUCIAL_SIDE = 1400
# ECC iterations at full resolution (started from the level above).
_FINEST_ITERATIONS = 4
# Longest side of the level on which detect_fiducial looks at window statistics and topology.
_FIDUCIAL_DETECT_SIDE = 640
# Fewest separate dark cells, and light ones, that a printed carrier must show.
_FIDUCIAL_MIN_CELLS = 12
# Smallest |mean exp(4i theta)| of the edge directions in a print (gradient-magnitude weighted):
# measured 0.64 on the synthetic carrier at 1200 dpi, 0.03-0.04 on the fibre sample.
_FIDUCIAL_MIN_AXIALITY = 0.3
# Longest side of the finest level of the non-rigid flow's pyramid: the flow is smooth, so a
# reduced level suffices (1200 px took 3 times as long for 10-30 % less error on 1200 dpi leather).
_FLOW_SIDE = 600
# Coarsest level of the flow's pyramid (longer side, pixels), and the largest displacement at the
# coarsest level that Gauss-Newton on the blurred features reliably pulls in, level pixels.
_FLOW_COARSE_SIDE = 150
_FLOW_BASIN_PX = 2.0
# Samples per side of the flow stored by Registration.to_json.
_FLOW_SAMPLES = 33
# Longest side of the level on which Registration.correlation is measured.
_CORRELATION_SIDE = 200
# Membrane penalty of the flow grid, relative to the data term.
_FLOW_LAMBDA = 0.1
# The plain flow's penalty is _FLOW_LAMBDA for nodes up to this far apart (level pixels), the
# spacing its checks were calibrated on at 150 dpi, and falls as (this / spacing)^2 beyond: a
# node's data weigh with the pixels it covers, and the fixed penalty shrank the shorter modes of a
# 1200 dpi warp (47 px nodes: wallpaper 1.2-2.1 px off, now 0.85-1.7; cloth 0.80-0.98, now
# 0.67-0.84). Not for the lamp flow, which then follows more of the lamp's own displacement
# (254 dpi leather 0.30-0.49 px off, 0.35-0.58 with it).
_FLOW_NODE_PX = 27.0
#: Largest accepted RMS disagreement between the chromaticity flow and its gradient cross-check,
#: pixels of the flow's finest level (at most 600 px long, so full pixels up to about 300 dpi):
#: measured at 150-200 dpi 0.2-1.03 px on cloth and wallpaper, 2.0-3.0 px on leather, whose
#: chromaticity moves with the light. The features' biases come from the material's relief, and in
#: scan pixels they grow with the dpi.
MAX_FLOW_DISAGREEMENT_PX = 1.5
#: Largest share of the sample where the flow's feature varies in one direction only (over a node's
#: square, the smaller eigenvalue of its structure tensor under :data:`_APERTURE_RATIO` of the
#: larger). There the flow along the grain is the membrane's guess, and the residual is as blind to
#: it as the flow: a 1200 dpi wood was 3.6-4.2 px off with residuals of 0.24-0.33 px. Measured with
#: 4.5 mm nodes (254 and 1200 dpi): wood 81-95 %, wallpaper 16-30 %, leather, cloth and fibre 0 %.
MAX_FLOW_APERTURE_FRACTION = 0.5
_APERTURE_RATIO = 0.1
# The lamp model of refine_flows, in pixels of the flow's level: the chromaticity term starts this
# far inside the sample's outline (blur, gradient and Sobel reach about 4 px: the outline's own
# chromaticity step must stay out of it; 4 px left the leather 0.5-0.65 px off, 6 px 0.18-0.34 px),
# and the outline band reaches this far outside and inside it.
_LAMP_INTERIOR_MARGIN = 6
_LAMP_BAND_OUT = 4
_LAMP_BAND_IN = 3
#: Smallest ratio of the lamp-structured part of the chromaticity offsets to the rest that makes
#: refine_flows accept the lamp model (measured at 150 dpi: leather 10; wallpaper, wood, cloth,
#: fibre 0.9-1.7).
LAMP_MODEL_RATIO = 3.0
# ... and the smallest structured offset, RMS pixels of the flow's level (unbiased materials'
# offsets were 0.06-0.16 px).
_LAMP_MIN_DISPLACEMENT = 0.25
# Gauss-Newton iterations of the lamp model (it stops earlier when the step is below 0.002 px).
_LAMP_ITERATIONS = 12
# Membrane penalty of the lamp model's grid, relative to the data term (as _FLOW_LAMBDA: 0.01 and
# 0.001 left the 150 dpi leather 0.3-1.3 px and 0.4-1.7 px off, against 0.14-0.41 px).
_LAMP_LAMBDA = 0.1


# ----------------------------------------------------------------------------------------------
# result


@dataclass(eq=False)
class Registration:
    """How one scan maps onto the reference scan.

    Attributes
    ----------
    rotation_k : int
        ``np.rot90(img, rotation_k)`` (after ``np.fliplr`` when ``mirrored``) brings the scan near
        the reference orientation; ``(-k) % 4`` for a sample turned k x 90 degrees clockwise.
    mirrored : bool
        The scan is a mirror image of the reference (its matrix has a negative determinant).
    matrix : (2, 3) float64 ndarray
        Reference pixel ``(x, y, 1)`` -> pixel of the original (unrotated) scan.
    flow : (H_ref, W_ref, 2) float32 ndarray or None
        Non-rigid residual displacement ``(dx, dy)`` in reference pixels, added to the reference
        position before ``matrix``. Meaningful over the material only (extended smoothly beyond
        it); zero on a detected carrier, which is rigid.
    method : str
        ``"fiducial"`` (masked ECC on the printed carrier) or ``"gradient-ecc"`` (ECC on gradient
        magnitude), with ``"+flow"`` appended when ``flow`` is set.
    residual_px : float
        Local misfit, reference pixels: RMS over the four corner boxes of the image of the
        translation that ECC finds in that box alone between the reference and the aligned scan
        (on the carrier's grey values, or on grey gradient magnitude). Noise of that estimate is
        included (it read 0.03-0.3 px where the true error was 0.01-0.07 px): an upper-side estimate.
    correlation : float
        Pearson correlation of the aligned grey values, smoothed over 2 px of a level of at most
        200 px (1 % of the image's side), over the interior of the sample (lid, outline and
        carrier left out), in [-1, 1]. The same sample measured 0.74-1.0, a different sample of
        the same family and size -0.4-0.4. (Gradient
        magnitude over the whole overlap is in ``details["gradient_correlation_overlap"]``; it is
        dominated by the outline and scored 0.96 for two different leather samples.)
    details : dict
        Diagnostics: rotation scores and margin, ECC levels and correlation coefficients, the ECC
        feature, scale (singular values of the affine), flow statistics or why the flow was
        rejected, the figures line used in error messages, cumulative timings per step.
    """

    rotation_k: int
    mirrored: bool
    matrix: np.ndarray
    flow: np.ndarray | None
    method: str
    residual_px: float
    correlation: float
    details: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """Plain-Python summary (``json.dumps`` works on it); the flow field is summarised, not stored.

        Examples
        --------
        >>> r = Registration(0, False, np.eye(2, 3), None, "fiducial", 0.03, 0.9)
        >>> r.to_json()["matrix"]
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
        """
        flow = None
        if self.flow is not None:
            mag = np.hypot(self.flow[..., 0], self.flow[..., 1])
            h, w = self.flow.shape[:2]
            # The flow is smooth (bilinear between nodes 8 % of the side apart): 33 x 33 samples,
            # interpolated bilinearly by flow_at, reproduce it to a few hundredths of a pixel (0.06 px
            # at most measured on a 154 px scan, where the magnitude limit bends it).
            xs = np.linspace(0, w - 1, min(w, _FLOW_SAMPLES))
            ys = np.linspace(0, h - 1, min(h, _FLOW_SAMPLES))
            gx, gy = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
            dx = cv2.remap(np.ascontiguousarray(self.flow[..., 0]), gx, gy, cv2.INTER_LINEAR)
            dy = cv2.remap(np.ascontiguousarray(self.flow[..., 1]), gx, gy, cv2.INTER_LINEAR)
            flow = {"shape": list(self.flow.shape), "max_px": float(mag.max()),
                    "rms_px": float(np.sqrt(np.mean(mag ** 2))),
                    "samples": {"x": np.round(xs, 3).tolist(), "y": np.round(ys, 3).tolist(),
                                "dx": np.round(dx, 4).tolist(), "dy": np.round(dy, 4).tolist(),
                                "meaning": "flow (dx, dy) at reference pixels x (columns) and y (rows); "
                                           "bilinear between samples"}}
        return {"rotation_k": int(self.rotation_k), "mirrored": bool(self.mirrored),
                "matrix": np.asarray(self.matrix, dtype=float).tolist(),
                "matrix_meaning": "reference pixel (x, y, 1) [+ flow] -> pixel of the original scan; "
                                  "x = column, y = row, pixel centres at integers",
                "flow": flow, "method": self.method, "residual_px": float(self.residual_px),
                "correlation": float(self.correlation), "details": _plain(self.details)}


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def flow_at(doc: dict, x, y) -> np.ndarray:
    """The non-rigid flow of a :meth:`Registration.to_json` document at reference pixels.

    Parameters
    ----------
    doc : dict
        ``Registration.to_json()`` (e.g. an entry of ``scanset.json``'s ``registration``).
    x, y : array_like
        Reference pixel positions (column, row), any matching shapes.

    Returns
    -------
    (..., 2) float64 ndarray
        ``(dx, dy)`` in reference pixels, bilinear between the stored samples (constant beyond
        them); zeros when the registration has no flow.

    Examples
    --------
    >>> f = np.zeros((20, 30, 2), np.float32); f[..., 0] = np.arange(30) / 10
    >>> doc = Registration(0, False, np.eye(2, 3), f, "x+flow", 0.0, 1.0).to_json()
    >>> flow_at(doc, [14.5], [3.0]).round(3).tolist()
    [[1.45, 0.0]]
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape:
        raise BTFValueError(f"flow_at: x of shape {x.shape} and y of shape {y.shape}; expected the same shape")
    flow = doc.get("flow") if isinstance(doc, dict) else None
    if flow is None:
        return np.zeros(x.shape + (2,))
    try:
        smp = flow["samples"]
        xs, ys = np.asarray(smp["x"], float), np.asarray(smp["y"], float)
        grids = [np.asarray(smp[c], float) for c in ("dx", "dy")]
    except (KeyError, TypeError, ValueError) as e:
        raise BTFValueError(f"flow_at: the registration's flow has no readable samples ({e}); expected "
                            f"Registration.to_json() output") from None
    if any(g.shape != (ys.size, xs.size) for g in grids):
        raise BTFValueError(f"flow_at: flow samples of shape {grids[0].shape}; expected ({ys.size}, {xs.size})")
    # Fractional sample indices (the samples are evenly spaced), clamped to the sampled area.
    fx = np.clip(np.interp(x, xs, np.arange(xs.size)), 0, xs.size - 1)
    fy = np.clip(np.interp(y, ys, np.arange(ys.size)), 0, ys.size - 1)
    return np.stack([ndimage.map_coordinates(g, [fy.ravel(), fx.ravel()], order=1, mode="nearest").reshape(x.shape)
                     for g in grids], axis=-1)


# ----------------------------------------------------------------------------------------------
# small helpers


def _check_image(name: str, img, owner: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise BTFValueError(f"{owner}: {name} of shape {a.shape}; expected (H, W) or (H, W, 3)")
    if min(a.shape[:2]) < 16:
        raise BTFValueError(f"{owner}: {name} of shape {a.shape}; expected at least 16 x 16 pixels")
    if a.dtype.kind not in "fui" or a.dtype == np.bool_:
        raise BTFValueError(f"{owner}: {name} of dtype {a.dtype}; expected a numeric image")
    a = a.astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise BTFValueError(f"{owner}: {name} contains NaN or infinite values; expected finite values")
    return a


def _grey(a: np.ndarray) -> np.ndarray:
    if a.ndim == 2:
        return a
    return cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.dtype == np.float32 else a.mean(axis=2, dtype=np.float32)


def _gradmag(grey: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    g = cv2.GaussianBlur(grey, (0, 0), sigma) if sigma > 0 else grey
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return cv2.magnitude(gx, gy)


def _resize(a: np.ndarray, size_wh) -> np.ndarray:
    w, h = int(size_wh[0]), int(size_wh[1])
    if (w, h) == (a.shape[1], a.shape[0]):
        return a
    return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)


def _level_size(shape, factor: float):
    h, w = shape[:2]
    return max(1, int(round(w / factor))), max(1, int(round(h / factor)))


def _to_level(shape_full, size_wh):
    """3x3 mapping full-resolution pixel -> pixel of the image resized to ``size_wh``
    (cv2.resize aligns pixel edges: x_l = (x + 0.5) / s - 0.5)."""
    sx, sy = shape_full[1] / size_wh[0], shape_full[0] / size_wh[1]
    return np.array([[1 / sx, 0, 0.5 / sx - 0.5], [0, 1 / sy, 0.5 / sy - 0.5], [0, 0, 1]])


def _h(m) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    return m if m.shape == (3, 3) else np.vstack([m, [0, 0, 1]])


def rotation_matrix(shape, rotation_k: int, mirrored: bool = False) -> np.ndarray:
    """3x3 mapping pixel of ``np.rot90(np.fliplr(a) if mirrored else a, rotation_k)`` -> pixel of ``a``.

    Parameters
    ----------
    shape : tuple
        ``a.shape`` (only the first two entries are used).
    rotation_k : int
        As in ``np.rot90`` (counter-clockwise quarter turns); any integer.
    mirrored : bool

    Examples
    --------
    >>> a = np.arange(12).reshape(3, 4)
    >>> m = rotation_matrix(a.shape, 1, True)
    >>> b = np.rot90(np.fliplr(a), 1)
    >>> x, y = 2, 3                                 # a pixel of b
    >>> xa, ya, _ = (m @ [x, y, 1]).astype(int)
    >>> bool(b[y, x] == a[ya, xa])
    True
    """
    h, w = int(shape[0]), int(shape[1])
    m = np.eye(3)
    if mirrored:
        m = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]])
    for _ in range(int(rotation_k) % 4):
        # np.rot90 once: out[r, c] = in[c, w - 1 - r] for an input of width w.
        m = m @ np.array([[0.0, -1, w - 1], [1, 0, 0], [0, 0, 1]])
        h, w = w, h
    return m


def _orient(a: np.ndarray, k: int, mirrored: bool) -> np.ndarray:
    return np.ascontiguousarray(np.rot90(np.fliplr(a) if mirrored else a, k))


def _poll(cancel, what="register"):
    if cancel is not None and cancel():
        raise BTFCancelled(f"{what} cancelled")


def _pearson(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    if mask is not None:
        a, b = a[mask], b[mask]
    a = a.astype(np.float64).ravel()
    b = b.astype(np.float64).ravel()
    if a.size < 16:
        return float("nan")
    a -= a.mean()
    b -= b.mean()
    d = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b / d) if d > 0 else 0.0


# ----------------------------------------------------------------------------------------------
# phase correlation


def _phase_shift(a: np.ndarray, b: np.ndarray):
    """Translation ``t = (dx, dy)`` with ``a(p) ~ b(p + t)``, and the peak height.

    Both images are mean-removed and Hann-windowed over their own extent, then zero-padded to a
    common size: without the window the image borders dominate the spectrum and the peak locks to
    zero shift on one axis (docs/sources.md, scanner photometry 2.3).
    """
    hh = max(a.shape[0], b.shape[0])
    ww = max(a.shape[1], b.shape[1])
    fh, fw = cv2.getOptimalDFTSize(hh), cv2.getOptimalDFTSize(ww)
    spec = []
    for im in (a, b):
        win = cv2.createHanningWindow((im.shape[1], im.shape[0]), cv2.CV_32F)
        x = im.astype(np.float32)
        x = (x - float((x * win).sum() / win.sum())) * win
        spec.append(np.fft.rfft2(x, s=(fh, fw)))
    cross = spec[0] * np.conj(spec[1])
    cross /= np.abs(cross) + 1e-12 * np.abs(cross).max()
    r = np.fft.irfft2(cross, s=(fh, fw))
    # A little smoothing makes the peak of phase-only correlation robust to texture noise.
    r = ndimage.gaussian_filter(r, 1.0, mode="wrap")
    iy, ix = np.unravel_index(int(np.argmax(r)), r.shape)
    peak = float(r[iy, ix])

    def sub(v_m, v0, v_p):
        den = v_m - 2 * v0 + v_p
        return 0.0 if den >= 0 else 0.5 * (v_m - v_p) / den

    dy = iy + sub(r[(iy - 1) % fh, ix], r[iy, ix], r[(iy + 1) % fh, ix])
    dx = ix + sub(r[iy, (ix - 1) % fw], r[iy, ix], r[iy, (ix + 1) % fw])
    dy = dy - fh if dy > fh / 2 else dy
    dx = dx - fw if dx > fw / 2 else dx
    # The peak sits at d where a(p) ~ b(p - d).
    return (-dx, -dy), peak


# ----------------------------------------------------------------------------------------------
# rotation search


def _align_candidate(f_ref, cand, interior):
    """Euclidean alignment of one candidate turn at the rotation level, and its NCC over the interior."""
    h, w = f_ref.shape
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-5)
    t, peak = _phase_shift(f_ref, cand)
    m = np.array([[1.0, 0, t[0]], [0, 1, t[1]]])
    try:
        _, me = cv2.findTransformECC(f_ref, cand, m.astype(np.float32), cv2.MOTION_EUCLIDEAN, crit, None, 3)
        # Only a small turn: ECC could otherwise slide towards another quarter turn.
        if (np.all(np.isfinite(me)) and abs(math.degrees(math.atan2(me[1, 0], me[0, 0]))) < 8.0
                and math.hypot(me[0, 2] - t[0], me[1, 2] - t[1]) < 0.1 * max(h, w)):
            m = me.astype(np.float64)
    except cv2.error:
        pass
    aligned = cv2.warpAffine(cand, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    valid = cv2.warpAffine(np.ones(cand.shape, np.uint8), m, (w, h),
                           flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP).astype(bool)
    sel = valid & interior
    ncc = _pearson(f_ref, aligned, sel) if sel.sum() >= 64 else -1.0
    return m, peak, ncc, float(valid.mean())


def _rotation_candidates(g_ref, g_img, allow_mirror, interior=None, chroma=None):
    """Score every quarter turn (and mirror) of ``g_img`` against ``g_ref``, best first.

    Each candidate's translation comes from phase correlation, refined by a Euclidean ECC at this
    level: two scans can differ by 3 degrees (1.5 each), which at the periphery of a fine print is
    several pixels and cost the right turn half its NCC (0.36 against 0.94 measured). The score is
    the NCC over ``interior`` (the sample away from its outline): over the whole overlap a square
    outline matches in every turn, and ECC refined a wrong turn of leather to 0.915, the right one
    to 0.911; over the interior they scored 0.1 and 0.9.

    ``chroma``: optional (reference, image) local contrasts of the chromaticity at the same level,
    aligned and scored the same way; a candidate keeps the better of the two. Under the opposite
    lamp the shading of a relief reverses: the right turn of a wrinkled leather (40 degree slopes)
    correlated at -0.21 in grey (wrong turns up to 0.10), and the grey alignment locked half a grain
    cell off; its chromaticity, which diffuse shading leaves alone, scored 0.21 (wrong turns 0.08).
    """
    h, w = g_ref.shape
    interior = np.ones((h, w), bool) if interior is None else interior
    out = []
    for mirrored in ((False, True) if allow_mirror else (False,)):
        for k in range(4):
            m, peak, ncc, frac = _align_candidate(g_ref, _orient(g_img, k, mirrored), interior)
            feature = "grey"
            if chroma is not None:
                m_c, peak_c, ncc_c, frac_c = _align_candidate(chroma[0], _orient(chroma[1], k, mirrored), interior)
                if ncc_c > ncc:
                    m, peak, ncc, frac, feature = m_c, peak_c, ncc_c, frac_c, "chromaticity"
            # An overlap of a sliver can correlate by chance; weight the score by how much overlaps.
            score = ncc * min(1.0, frac / 0.5)
            out.append({"k": k, "mirrored": mirrored, "matrix": m, "peak": peak, "ncc": ncc, "feature": feature,
                        "overlap": frac, "score": float(score)})
    out.sort(key=lambda c: -c["score"])
    return out


def _local_contrast(grey: np.ndarray, sigma: float = 8.0) -> np.ndarray:
    """Grey values with the local mean removed and divided by the local standard deviation.

    Zero local mean matters: gradient magnitude is high all over a textured sample and near zero
    on the lid, so its correlation rewards the sample's *outline*, which matches in every quarter
    turn of a square sample (measured: a wrong turn of leather scored 0.90, the right one 0.78).
    At this coarse scale the lamp's shading is largely averaged out and the albedo pattern stays.
    """
    b = cv2.GaussianBlur(grey, (0, 0), 1.0)
    d = b - cv2.GaussianBlur(b, (0, 0), sigma)
    s = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma))
    eps = 0.1 * float(np.percentile(s, 90)) + 1e-6
    return d / (s + eps)


def _rotation_level(ref_grey, img_grey, side=_ROTATION_SIDE, ref_rgb=None, img_rgb=None):
    """Local-contrast images of both scans at one common level, the reference's interior mask
    there, the two level sizes, and (for colour scans) the local contrasts of their chromaticity."""
    # One scale factor for both, so that the two downsampled images keep the same pixel pitch.
    factor = max(1.0, max(ref_grey.shape) / side)
    sr, si = _level_size(ref_grey.shape, factor), _level_size(img_grey.shape, factor)
    ref_l = _resize(ref_grey, sr)
    interior = _sample_interior(ref_l)
    if interior.mean() < 0.05:
        interior = None
    chroma = None
    if ref_rgb is not None and img_rgb is not None and ref_rgb.ndim == 3 and img_rgb.ndim == 3:
        # (r - b) / (r + g + b): one coordinate of the chromaticity, which shading (a factor) leaves alone
        red_blue = lambda a: np.subtract(*np.moveaxis(_chromaticity(a), -1, 0))  # noqa: E731
        chroma = (_local_contrast(_resize(red_blue(ref_rgb), sr)), _local_contrast(_resize(red_blue(img_rgb), si)))
    return _local_contrast(ref_l), _local_contrast(_resize(img_grey, si)), interior, sr, si, chroma


def find_rotation(reference, image, *, allow_mirror: bool = False) -> tuple[int, bool, float]:
    """Find the quarter turn (and mirror) that brings ``image`` into the orientation of ``reference``.

    Every candidate ``np.rot90(np.fliplr(image) if mirrored else image, k)`` is compared with the
    reference on downsampled (longer side at most 256 px), locally normalised grey images, whose
    coarse albedo pattern survives the lamp's changed direction: Hann-windowed phase correlation
    gives the translation, a Euclidean ECC refines it, and the candidate's score is the
    normalised cross-correlation (NCC) over the sample's interior (away from its outline, which
    matches in every turn of a square sample), scaled down when less than half of the reference
    overlaps.

    Parameters
    ----------
    reference, image : (H, W, 3) or (H, W) array_like
        Scans, values about [0, 1]; sizes may differ.
    allow_mirror : bool
        Also try the 4 mirrored candidates.

    Returns
    -------
    rotation_k : int in 0..3
        For ``np.rot90``; ``(-k) % 4`` for a sample turned k x 90 degrees clockwise.
    mirrored : bool
    score : float
        Score of the best candidate (1 is a perfect match; unrelated images score near 0; the
        right turn of the synthetic samples scored 0.42-1.0, the best wrong one 0.12-0.47).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.random((96, 80)).astype(np.float32), (0, 0), 2)
    >>> find_rotation(ref, np.rot90(ref, 3))[:2]
    (1, False)
    """
    ref_c = _check_image("reference", reference, "find_rotation")
    img_c = _check_image("image", image, "find_rotation")
    g_ref, g_img, interior, _, _, chroma = _rotation_level(_grey(ref_c), _grey(img_c), ref_rgb=ref_c, img_rgb=img_c)
    best = _rotation_candidates(g_ref, g_img, allow_mirror, interior, chroma)[0]
    return best["k"], best["mirrored"], float(best["score"])


# ----------------------------------------------------------------------------------------------
# fiducial detection


def detect_fiducial(image, *, window_px: int | None = None) -> np.ndarray | None:
    """Find the printed carrier (a flat black/white cell pattern framing the sample).

    A pixel belongs to the print where, in a window around it, both near-black and near-white
    neutral pixels are common and little else is (a binary print has few intermediate values),
    and the largest such region must frame something: it has to enclose a hole (the sample) of
    at least 5 % of its filled area. Materials with a fine black-and-white texture of their own
    could pass the first test but rarely form a frame around the rest of the scan.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) array_like
        A raw scan, values about [0, 1].
    window_px : int, optional
        Side of the statistics window; default ``max(9, min(H, W) // 24)`` (a few print cells at
        the usual sample/carrier proportions).

    Returns
    -------
    (H, W) bool ndarray or None
        True on the printed band (not on the plain strip next to the sample), or None.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> img = np.full((200, 200), 0.9, np.float32)
    >>> cells = rng.random((30, 30)) < 0.5
    >>> img[20:180, 20:180] = np.where(np.kron(cells, np.ones((6, 6)))[:160, :160], 0.15, 0.8)
    >>> img[60:140, 60:140] = 0.45                   # the sample
    >>> m = detect_fiducial(img)
    >>> bool(m[30, 100]), bool(m[100, 100]), bool(m[5, 5])
    (True, False, False)
    """
    return _detect_fiducial(_check_image("image", image, "detect_fiducial"), window_px)


def _detect_fiducial(a: np.ndarray, window_px=None):
    h, w = a.shape[:2]
    win = int(window_px) if window_px is not None else max(9, min(h, w) // 24)
    if win < 3:
        raise BTFValueError(f"detect_fiducial: window_px = {window_px}; expected >= 3")
    # Classify pixels on a level of at most _FIDUCIAL_SIDE px: print cells stay many pixels wide
    # there (17 px for 0.75 mm cells of a 1200 dpi scan), and full-size arrays cost memory passes.
    a = _resize(a, _level_size(a.shape, max(1.0, max(h, w) / _FIDUCIAL_SIDE)))
    grey = _grey(a)
    if a.ndim == 3:
        r, g, b = cv2.split(a)
        spread = cv2.max(cv2.max(r, g), b) - cv2.min(cv2.min(r, g), b)
        neutral = (spread < 0.12 + 0.1 * grey).view(np.uint8)
    else:
        neutral = np.ones(grey.shape, np.uint8)
    dark = cv2.multiply(neutral, (grey < 0.33).view(np.uint8), dtype=cv2.CV_32F)
    light = cv2.multiply(neutral, (grey > 0.55).view(np.uint8), dtype=cv2.CV_32F)
    # The window statistics and the topology run on a coarser level still (a few hundred px).
    factor = max(1.0, max(h, w) / _FIDUCIAL_DETECT_SIDE)
    size = _level_size((h, w), factor)
    win_l = max(3, int(round(win / factor)))
    f_dark = cv2.blur(_resize(dark, size), (win_l, win_l))
    f_light = cv2.blur(_resize(light, size), (win_l, win_l))
    f_mid = 1.0 - f_dark - f_light
    printed = (f_dark > 0.12) & (f_light > 0.12) & (f_mid < 0.35)
    if printed.mean() < 0.02:
        return None
    printed = ndimage.binary_closing(printed, structure=np.ones((3, 3)), iterations=max(1, win_l // 4),
                                     border_value=0)
    lab, n = ndimage.label(printed)
    if n == 0:
        return None
    sizes = np.bincount(lab.ravel())[1:]
    comp = lab == (1 + int(np.argmax(sizes)))
    if comp.sum() < 0.03 * comp.size:
        return None
    filled = ndimage.binary_fill_holes(comp)
    holes, nh = ndimage.label(filled & ~comp)
    if nh == 0:
        return None
    hole_area = np.bincount(holes.ravel())[1:].max()
    if hole_area < 0.05 * filled.sum():
        return None
    # A print has many separate dark cells and many separate light ones; the band along a dark
    # sample's outline on a light lid (which passes the tests above for grey input) has one light
    # piece, the lid.
    for phase in (dark, light):
        cells, nc = ndimage.label((_resize(phase, size) > 0.5) & comp)
        if nc < _FIDUCIAL_MIN_CELLS or np.sum(np.bincount(cells.ravel())[1:] >= 2) < _FIDUCIAL_MIN_CELLS:
            return None
    # A print's cell edges lie along two perpendicular directions; a fibrous or grainy sample of
    # dark and light neutral strands passes the tests above (the synthetic fibre at 254 dpi did)
    # but its edges point every way. The magnitude-weighted mean of exp(4i angle) tells them apart.
    g = cv2.GaussianBlur(_resize(grey, size), (0, 0), 1.0)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)[comp]
    ang = np.arctan2(gy, gx)[comp]
    if float(np.abs(np.sum(mag * np.exp(4j * ang)))) < _FIDUCIAL_MIN_AXIALITY * float(mag.sum()):
        return None
    # Only the print itself: windows straddling its edges reach into the plain strip and the lid.
    comp = ndimage.binary_erosion(comp, iterations=max(1, win_l // 4), border_value=0)
    if size != (w, h):
        comp = cv2.resize(comp.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
    return comp


# ----------------------------------------------------------------------------------------------
# ECC


def _chromaticity(a: np.ndarray) -> np.ndarray:
    """(H, W, 2) float32: r / (r + g + b) and b / (r + g + b); independent of the shading's strength."""
    s = a.sum(axis=2, keepdims=True)
    return (a[..., (0, 2)] / np.maximum(s, 1e-3)).astype(np.float32)


def _feature(a: np.ndarray, kind: str) -> np.ndarray:
    """Single-channel float32 image that ECC matches.

    "intensity": grey values (flat print only); "gradient": gradient magnitude of grey;
    "chroma-gradient": gradient magnitude of the chromaticity, which follows albedo edges only
    and is blind to shading, but is noise where the material has little colour contrast.
    """
    if kind == "intensity":
        return _grey(a)
    if kind == "gradient":
        return _gradmag(_grey(a), 1.0)
    if kind == "chroma-gradient":
        c = _chromaticity(a)
        return cv2.magnitude(_gradmag(np.ascontiguousarray(c[..., 0]), 1.0),
                             _gradmag(np.ascontiguousarray(c[..., 1]), 1.0))
    raise AssertionError(kind)


def _ecc_levels(shape, finest_side=None, coarse_side=_COARSE_SIDE):
    """Downsampling factors, coarse to fine: powers of two from a level whose longer side is
    about ``coarse_side`` down to 1, or to the first level with a side of at most ``finest_side``."""
    side = max(shape[:2])
    n = max(0, int(math.floor(math.log2(side / coarse_side))))
    finest = 0 if finest_side is None or side <= finest_side else int(math.ceil(math.log2(side / finest_side)))
    return [2.0 ** i for i in range(n, min(finest, n) - 1, -1)]


def _level_mask(sr, sc, m_l, ref_mask, cand_mask, border=_FEATURE_BORDER):
    """ECC's input mask at one level: the candidate's mask, the reference's carried into the
    candidate's frame, both without a ``border`` of pixels where the feature filters reflected
    the image edge (two crops of one texture then differ there; left in, they biased the scale
    of a 160 px test by 0.07 %)."""
    mask_l = np.zeros((sc[1], sc[0]), np.uint8)
    mask_l[border:-border, border:-border] = 1
    if cand_mask is not None:
        mask_l &= (_resize(cand_mask.astype(np.float32), sc) > 0.99).astype(np.uint8)
    rm = np.zeros((sr[1], sr[0]), np.uint8)
    rm[border:-border, border:-border] = 1
    if ref_mask is not None:
        rm &= (_resize(ref_mask.astype(np.float32), sr) > 0.99).astype(np.uint8)
    # ECC (OpenCV 4) masks only its input image: carry the reference's mask into the
    # candidate's frame with the current estimate.
    mask_l &= cv2.warpAffine(rm, m_l[:2], sc, flags=cv2.INTER_NEAREST, borderValue=0)
    return mask_l


def _ecc_level(ref_img, cand_img, m, factor, kind, ref_mask, cand_mask, iterations, motion=cv2.MOTION_AFFINE):
    """One ECC run at 1/factor resolution. ``m``: 3x3 full-resolution reference -> candidate.
    Returns the refined full-resolution matrix and ECC's correlation coefficient."""
    sr, sc = _level_size(ref_img.shape, factor), _level_size(cand_img.shape, factor)
    lr, lc = _to_level(ref_img.shape, sr), _to_level(cand_img.shape, sc)
    ref_l, cand_l = _feature(_resize(ref_img, sr), kind), _feature(_resize(cand_img, sc), kind)
    m_l = lc @ m @ np.linalg.inv(lr)
    mask_l = _level_mask(sr, sc, m_l, ref_mask, cand_mask)
    if mask_l.sum() < 64:
        raise BTFValueError(f"register: only {int(mask_l.sum())} usable pixels at ECC level 1/{factor:g}; "
                            f"the mask or the overlap is too small")
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), 1e-6 if factor > 1 else 1e-5)
    try:
        # Gradient features are already smoothed; the print's grey values get ECC's own 5 x 5.
        cc, w2 = cv2.findTransformECC(ref_l, cand_l, m_l[:2].astype(np.float32), motion, crit,
                                      mask_l, 5 if kind == "intensity" else 3)
    except cv2.error as exc:
        raise BTFValueError(f"register: ECC did not converge at level 1/{factor:g} ({kind}, "
                            f"{sr[0]}x{sr[1]} px): {str(exc).strip().splitlines()[-1]}") from None
    return np.linalg.inv(lc) @ _h(w2) @ lr, float(cc)


def _ecc_pyramid(ref_img, cand_img, m0, *, kind, levels, ref_mask=None, cand_mask=None, cancel=None,
                 finest_iterations=_FINEST_ITERATIONS):
    """Coarse-to-fine affine ECC from ``m0`` (3x3 reference -> candidate pixel, full resolution)
    over the downsampling factors ``levels``. Returns the matrix and ECC's cc per level."""
    m = _h(m0)
    ccs = []
    for li, factor in enumerate(levels):
        _poll(cancel)
        # From the level above, full resolution converges in a few steps (measured: the error at
        # 2688 px was the same after 5 and 20), and each step there costs ~0.3 s.
        iters = finest_iterations if (li > 0 and li == len(levels) - 1 and factor == 1.0) else 60
        m, cc = _ecc_level(ref_img, cand_img, m, factor, kind, ref_mask, cand_mask, iters)
        ccs.append(cc)
    return m, ccs


# ----------------------------------------------------------------------------------------------
# quality figures


def _sample_interior(grey: np.ndarray, exclude=None, margin: int = 10) -> np.ndarray:
    """Pixels inside the sample, at least ``margin`` pixels away from its outline.

    The lid is flat, so a gradient-magnitude correlation over the whole overlap mostly measures
    that the *outline* matches: two different leather samples of one size scored 0.96, the same
    sample 0.95. The sample is the region enclosed by the image's strongest edges (over 30 % of
    the 99.5th percentile of gradient magnitude: the outline against the lid, which a texture
    threshold could not separate from a narrow lid); ``exclude`` (a carrier) is removed first,
    so that the material's own outline against the carrier's plain strip is the one enclosing.
    Without a closed outline (a sample larger than the scan) the whole image is used. The
    margin keeps the correlation's 2 px smoothing of the outline's step away; the largest
    remaining piece is returned.
    """
    gm = _gradmag(grey, 1.0)
    keep = np.ones(grey.shape, bool) if exclude is None else ~exclude
    if keep.sum() < 64:
        return np.zeros(grey.shape, bool)
    strong = (gm > 0.3 * float(np.percentile(gm[keep], 99.5))) & keep
    region = ndimage.binary_fill_holes(cv2.morphologyEx(strong.astype(np.uint8), cv2.MORPH_CLOSE,
                                                        np.ones((5, 5), np.uint8)))
    if region.mean() < 0.05:
        region = np.ones(grey.shape, bool)
    region &= keep
    # Outside the image counts as "not sample": a sample touching the border is not interior there.
    inner = cv2.erode(region.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    lab, n = ndimage.label(inner)
    if n > 1:
        inner = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
    return inner


def _shifted_pearson(a, b, m, dx, dy):
    h, w = a.shape
    ys, yd = slice(max(0, dy), h + min(0, dy)), slice(max(0, -dy), h + min(0, -dy))
    xs, xd = slice(max(0, dx), w + min(0, dx)), slice(max(0, -dx), w + min(0, -dx))
    mm = m[ys, xs] & m[yd, xd]
    return _pearson(a[ys, xs], b[yd, xd], mm) if mm.sum() >= 64 else float("nan")


def correlation_accepted(correlation: float, null_median: float, min_correlation: float = MIN_CORRELATION) -> bool:
    """Whether :func:`register`'s match figures say "the same sample, in place".

    ``correlation`` at or above ``min_correlation`` passes as before (a slowly varying wood grain
    correlates at 0.95 also at wrong positions, and 0.994 in place); below it, it must lie
    ``_NULL_MARGIN`` above ``null_median`` (the median correlation of the same two images with one
    shifted by several blur widths: what this material and lamp give by chance, which a small piece
    with few independent texture cells puts high) and be at least ``_NULL_FLOOR`` of the minimum.
    """
    if not np.isfinite(correlation):
        return False
    if correlation >= min_correlation:
        return True
    return bool(np.isfinite(null_median) and correlation >= _NULL_FLOOR * min_correlation
                and correlation - null_median >= _NULL_MARGIN)


def _match_correlation(ref_grey, warped_grey, valid, carrier=None, side=_CORRELATION_SIDE, with_null=False,
                       outline_grey=None):
    """Pearson correlation of the aligned scans' grey values, smoothed over 2 px of a level whose
    longer side is at most ``side``, over the textured interior of the sample (outline, lid and
    carrier left out). Returns (correlation, number of pixels).

    Smoothed grey values are the figure that separates "same sample" from "different sample":
    measured on leather, wallpaper and wood at 150-300 dpi 0.74-1.0 for the same sample (also
    under opposite lamps, also 1 px off under a warp), -0.4-0.4 for different samples of one
    family and size, where gradient magnitude over the overlap scored 0.96 (the outline matches)
    and gradient magnitude over the interior only 0.13 / -0.26 for the *same* leather (its
    groove walls swap light and shadow). Smoothing over 1 % of the image's side keeps that
    figure independent of the resolution (2 px at full resolution gave 0.4 for the same leather
    at 300 dpi). With no usable interior (tiny images) the whole overlap is used.

    With ``with_null`` also returns the median correlation at 24 wrong positions (the warped image
    shifted by ``_NULL_RADII`` level pixels in 8 directions): what :func:`correlation_accepted`
    compares with. ``outline_grey``: the image whose outline bounds the interior, when that is not
    ``ref_grey`` (a prediction is zero where it is unknown, and that edge is no outline).
    """
    factor = max(1.0, max(ref_grey.shape) / side)
    size = _level_size(ref_grey.shape, factor)
    a = _resize(ref_grey, size)
    b = _resize(warped_grey, size)
    v = _resize(valid.astype(np.float32), size) > 0.99
    exclude = None
    if carrier is not None:
        exclude = cv2.dilate((_resize(carrier.astype(np.float32), size) > 0.01).astype(np.uint8),
                             np.ones((5, 5), np.uint8)).astype(bool)
    m = _sample_interior(a if outline_grey is None else _resize(outline_grey, size), exclude) & v
    if m.sum() < 256:
        m = v
        if exclude is not None:
            m &= ~exclude
    if m.sum() < 64:
        return (float("nan"), int(m.sum())) + ((float("nan"),) if with_null else ())
    a, b = cv2.GaussianBlur(a, (0, 0), 2.0), cv2.GaussianBlur(b, (0, 0), 2.0)
    r = _pearson(a, b, m)
    if not with_null:
        return r, int(m.sum())
    null = [_shifted_pearson(a, b, m, int(round(rad * math.cos(t))), int(round(rad * math.sin(t))))
            for rad in _NULL_RADII for t in (rad + np.arange(8) * (math.pi / 4))]
    null = np.asarray(null, np.float64)
    null = null[np.isfinite(null)]
    return r, int(m.sum()), float(np.median(null)) if null.size >= 8 else float("nan")


def _split_residual(ref_img, warped_img, kind, ref_mask, valid, factor=1.0, iterations=10, frac=0.35):
    """Local misfit left by the registration, reference pixels: RMS over the four corner boxes
    (``frac`` of each side) of the translation that a translation-only ECC on that box alone
    finds between the reference and the scan already resampled into its frame.

    Returns (rms, number of boxes used). Where the mapping is right, each box's translation is
    estimator noise, and an affine misfit is largest at the corners. Each corner box holds a
    corner of a sample that fills most of the scan, so its own outline anchors it as it anchors
    the whole fit; boxes of pure interior would instead report how far the lamp's shading
    displaces the texture (measured on 1200 dpi leather: 0.5-2 px on gradient magnitude, 3 px
    on chromaticity, with the registration itself 0.08 px off).
    """
    h, w = ref_img.shape[:2]
    base = valid if ref_mask is None else (valid & ref_mask)
    bw, bh = int(round(frac * w)), int(round(frac * h))
    errs = []
    for y0 in (0, h - bh):
        for x0 in (0, w - bw):
            sl = (slice(y0, y0 + bh), slice(x0, x0 + bw))
            q = base[sl]
            if q.sum() < 0.1 * q.size or min(q.shape) < 16 * factor:
                continue
            try:
                m_q, _ = _ecc_level(ref_img[sl], warped_img[sl], np.eye(3), factor, kind, q, valid[sl],
                                    iterations, cv2.MOTION_TRANSLATION)
            except BTFValueError:
                continue
            errs.append(float(m_q[0, 2] ** 2 + m_q[1, 2] ** 2))
    if not errs:
        return float("nan"), 0
    return float(np.sqrt(np.mean(errs))), len(errs)


# ----------------------------------------------------------------------------------------------
# non-rigid residual


def _sample_with_gradient(channel, mx, my, ys, xs):
    """One channel resampled at ``(mx, my)`` (bilinear, edges replicated), and its value and
    Sobel gradient (dx, dy) at pixels ``(ys, xs)``, float64."""
    wc = cv2.remap(np.ascontiguousarray(channel), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dx = cv2.Sobel(wc, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)[ys, xs].astype(np.float64)
    dy = cv2.Sobel(wc, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)[ys, xs].astype(np.float64)
    return wc[ys, xs].astype(np.float64), dx, dy


def _grid_flow_terms(terms, spacing, lam, iterations=8, init=None, node_px=None):
    """Smooth displacement ``f`` with ``ref(p) ~ wrp(p + f(p))`` for several data terms, by Gauss-Newton.

    ``f`` is bilinear between the nodes of a grid of about ``spacing`` pixels, with a membrane
    penalty ``lam`` on differences of neighbouring nodes, relative to the first term's mean
    data curvature per node (relative to all terms', and with terms weighted per term rather
    than per pixel, an outline band's few heavy nodes stiffened the interior: a 1200 dpi leather
    kept 3.3-5 px RMS per axis of its 9 px warp, now 0.6-1.6 px). Fitting all nodes jointly solves the
    aperture problem of local flow (an edge only tells the displacement across it; DIS on a
    striped wallpaper left the along-stripe component at random, measured 2 px RMS error) and
    fills texture-free places from their neighbours. The residuals are not robustly weighted:
    Cauchy weights at 3 robust sigmas left a 1200 dpi wallpaper's flow 4.8-5.4 px off (the few
    pixels on ink edges, which carry the displacement, have the largest residuals while it is
    wrong), against 1.2-2.1 px without.

    Each term ``(ref, wrp, region, offset)`` asks for ``ref(p) ~ wrp(p + f(p) [+ b])`` over its
    region ((h, w, C) float32 images, (h, w) bool); where ``offset`` is True the term also sees
    ``b``, one 2-vector shared by those terms and fitted with the grid. Each term is normalised
    by its residuals' robust scale, so that terms of different units weigh alike per pixel.
    ``init``, optional: ``(flow, b)`` to start from, an (h, w, 2) flow and a 2-vector (a coarser
    level's result). ``node_px``, optional: nodes further apart than this (pixels) get the
    penalty ``lam (node_px / spacing)^2``, as their data weigh with the pixels they cover.
    Returns the (h, w, 2) float32 flow, ``b`` (zeros when no term has an offset), and the
    number of iterations run.
    """
    h, w = terms[0][0].shape[:2]
    nx = max(2, int(math.ceil((w - 1) / spacing)) + 1)
    ny = max(2, int(math.ceil((h - 1) / spacing)) + 1)
    sx, sy = (w - 1) / (nx - 1), (h - 1) / (ny - 1)
    n = nx * ny
    lam_n = lam if node_px is None else lam * min(1.0, (node_px / spacing) ** 2)
    use_b = any(t[3] for t in terms)
    nb = 2 if use_b else 0
    size = 2 * n + nb

    def bilinear(region):
        ys, xs = np.nonzero(region)
        gx, gy = xs / sx, ys / sy
        ix, iy = np.minimum(gx.astype(np.int64), nx - 2), np.minimum(gy.astype(np.int64), ny - 2)
        fx, fy = gx - ix, gy - iy
        nodes = np.stack([iy * nx + ix, iy * nx + ix + 1, (iy + 1) * nx + ix, (iy + 1) * nx + ix + 1], 1)
        wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
        # The interpolation as sparse matrices, built once: ``jt`` (nodes x pixels) gathers the
        # gradient, ``quad`` (node pairs x pixels) the Gauss-Newton blocks, each one product per
        # iteration (16 bincounts per block took 0.6 s a call at 1200 dpi).
        m = len(xs)
        jt = sparse.csr_matrix((wts.ravel(), (nodes.ravel(), np.repeat(np.arange(m), 4))), shape=(n, m))
        pair = (nodes[:, :, None] * n + nodes[:, None, :]).ravel()
        quad = sparse.csr_matrix(((wts[:, :, None] * wts[:, None, :]).ravel(), (pair, np.repeat(np.arange(m), 16))),
                                 shape=(n * n, m))
        return ys, xs, jt, quad

    geo = [bilinear(t[2]) for t in terms]
    m_all = max(1, max(len(g[0]) for g in geo))
    # Membrane penalty: the graph Laplacian of the node grid.
    idx = np.arange(n).reshape(ny, nx)
    lap = np.zeros((n, n))
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1], idx[1:])):
        a, b = a.ravel(), b.ravel()
        np.add.at(lap, (a, a), 1.0)
        np.add.at(lap, (b, b), 1.0)
        np.add.at(lap, (a, b), -1.0)
        np.add.at(lap, (b, a), -1.0)
    big_lap = np.zeros((size, size))
    big_lap[:2 * n, :2 * n] = np.kron(np.eye(2), lap)
    p = np.zeros(size)
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    node_x, node_y = xg / np.float32(sx), yg / np.float32(sy)
    if init is not None:
        f0, b0 = init
        gx, gy = np.meshgrid(np.arange(nx, dtype=np.float32) * np.float32(sx),
                             np.arange(ny, dtype=np.float32) * np.float32(sy))
        for i in (0, 1):
            p[i * n:(i + 1) * n] = cv2.remap(np.ascontiguousarray(f0[..., i], np.float32), gx, gy, cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REPLICATE).ravel()
        if use_b:
            p[2 * n:] = b0

    def dense(q):
        grid = [np.ascontiguousarray(q[i * n:(i + 1) * n].reshape(ny, nx).astype(np.float32)) for i in (0, 1)]
        return np.stack([cv2.remap(g, node_x, node_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                         for g in grid], axis=-1)

    it = 0
    for it in range(1, iterations + 1):
        f = dense(p)
        hess = np.zeros((size, size))
        grad = np.zeros(size)
        s = None
        for ti, ((ref_ch, wrp_ch, _, offset), (ys, xs, jt, quad)) in enumerate(zip(terms, geo)):
            if ti == 1:
                s = float(np.mean(np.diag(hess)[:2 * n])) + 1e-12
            if len(xs) == 0:
                continue
            bx, by = (float(p[2 * n]), float(p[2 * n + 1])) if offset else (0.0, 0.0)
            mx, my = xg + f[..., 0] + np.float32(bx), yg + f[..., 1] + np.float32(by)
            m = len(xs)
            gxx, gxy, gyy, rx, ry = (np.zeros(m) for _ in range(5))
            scales = []
            for c in range(ref_ch.shape[2]):
                wv, dx, dy = _sample_with_gradient(wrp_ch[..., c], mx, my, ys, xs)
                r = wv - ref_ch[ys, xs, c]
                scales.append(1.4826 * float(np.median(np.abs(r))) + 1e-9)
                gxx += dx * dx
                gxy += dx * dy
                gyy += dy * dy
                rx += dx * r
                ry += dy * r
            # Per pixel, not per term: an outline band weighted like the whole interior concentrates
            # its weight on a few nodes, and the penalty relative to it stiffened the interior.
            norm = 1.0 / (m_all * float(np.mean(scales)) ** 2)
            gxx, gxy, gyy, rx, ry = (a * norm for a in (gxx, gxy, gyy, rx, ry))
            grad[:n] += jt @ rx
            grad[n:2 * n] += jt @ ry
            hess[:n, :n] += (quad @ gxx).reshape(n, n)
            hess[:n, n:2 * n] += (quad @ gxy).reshape(n, n)
            hess[n:2 * n, n:2 * n] += (quad @ gyy).reshape(n, n)
            if offset:
                o = 2 * n
                hess[:n, o] += jt @ gxx
                hess[:n, o + 1] += jt @ gxy
                hess[n:2 * n, o] += jt @ gxy
                hess[n:2 * n, o + 1] += jt @ gyy
                hess[o:, o:] += [[gxx.sum(), gxy.sum()], [gxy.sum(), gyy.sum()]]
                grad[o:] += [rx.sum(), ry.sum()]
        hess[n:2 * n, :n] = hess[:n, n:2 * n].T
        if use_b:
            hess[2 * n:, :2 * n] = hess[:2 * n, 2 * n:].T
        if s is None:
            s = float(np.mean(np.diag(hess)[:2 * n])) + 1e-12
        a_mat = hess + lam_n * s * big_lap + 1e-4 * s * np.eye(size)
        delta = np.linalg.solve(a_mat, -(grad + lam_n * s * (big_lap @ p)))
        p += delta
        if float(np.abs(delta).max()) < 2e-3:
            break
    b = p[2 * n:].copy() if use_b else np.zeros(2)
    return dense(p), b, it


def _flow_factors(shape, max_side, max_flow_px):
    """Level factors of the flow's pyramid, coarse to fine (full-resolution pixels per level pixel).

    The finest level has the longer side ``max_side``; each coarser one halves it, added while the
    largest flow (``max_flow_px``) is more than :data:`_FLOW_BASIN_PX` level pixels, down to
    :data:`_FLOW_COARSE_SIDE`. One level of 600 px left a 1200 dpi leather's warp (9 px) 3.5-4.9 px
    off: Gauss-Newton on a fine texture locks onto the nearest match of its grain.
    """
    side = max(shape[:2])
    factors = [max(1.0, side / max_side)]
    while max_flow_px / factors[0] > _FLOW_BASIN_PX and side / (2 * factors[0]) >= _FLOW_COARSE_SIDE:
        factors.insert(0, 2 * factors[0])
    return factors


def _pyramid_flow(ref, warped, factors, spacing_px, lam, make_terms, iterations, offset0=None, node_px=None):
    """:func:`_grid_flow_terms` coarse to fine.

    ``make_terms(ref_l, wrp_l, factor)`` gives the terms at one level (images resized by
    ``factor``), or a string saying why there are none; a coarse level without terms is skipped,
    the finest one must have them. Each level starts from the flow and offset of the coarser
    one; ``offset0`` (full-resolution pixels), optional, is where ``b`` starts. Returns the finest
    level's flow in full-resolution pixels (at that level's size) and offset ``b`` (full-resolution
    pixels), the iterations run per level, or (reason, None, None). ``node_px`` as in
    :func:`_grid_flow_terms`, in level pixels.
    """
    flow, b, its = None, np.zeros(2) if offset0 is None else np.asarray(offset0, np.float64), []
    for i, fac in enumerate(factors):
        size = _level_size(ref.shape, fac)
        terms = make_terms(_resize(ref, size), _resize(warped, size), fac)
        if isinstance(terms, str):
            if i == len(factors) - 1:
                return terms, None, None
            its.append(0)
            continue
        init = None
        if flow is not None:
            init = (cv2.resize(flow, size, interpolation=cv2.INTER_LINEAR) / np.float32(fac), b / fac)
        elif offset0 is not None:
            init = (np.zeros(terms[0][0].shape[:2] + (2,), np.float32), b / fac)
        f_l, b_l, it = _grid_flow_terms(terms, spacing_px / fac, lam, iterations, init=init, node_px=node_px)
        flow, b = f_l * np.float32(fac), b_l * fac
        its.append(it)
    return flow, b, its


def _to_full(flow, shape, max_flow_px):
    """A level's flow (full-resolution pixels) resized to ``shape`` and clipped to ``max_flow_px``."""
    h, w = shape[:2]
    f = flow if flow.shape[:2] == (h, w) else cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
    mag = np.hypot(f[..., 0], f[..., 1])
    clip = mag > max_flow_px
    if clip.any():
        f[clip] *= (max_flow_px / mag[clip])[:, None]
    return f.astype(np.float32), float(clip.mean())


# Gaussian blur of the flow's features, level pixels (widens Gauss-Newton's basin).
_smooth = lambda a: cv2.GaussianBlur(a, (0, 0), 1.0)  # noqa: E731


def _chroma_feature(img):
    """The flow's chromaticity feature of an image at one level: (h, w, 2) float32."""
    return _smooth(_chromaticity(img))


def _gradient_feature(img, grey=None):
    """The flow's grey gradient-magnitude feature of an image at one level: (h, w, 1) float32
    (of ``grey``, when given, instead of the image's own grey)."""
    return _smooth(_gradmag(_grey(img) if grey is None else grey, 1.0))[..., None]


def _flow_aperture(feature, region, window_px) -> dict:
    """How far a feature fixes a flow in both directions: the share of ``region`` where, over a
    square of ``window_px`` (a node's), the smaller eigenvalue of the feature's structure tensor
    is under :data:`_APERTURE_RATIO` of the larger, and the median direction there along which it
    gives nothing (degrees counter-clockwise from the image's x axis, y up, in [0, 180)).

    ``feature``: (h, w, C) float32; ``region``: (h, w) bool.
    """
    jxx, jxy, jyy = (np.zeros(region.shape, np.float32) for _ in range(3))
    for c in range(feature.shape[2]):
        gx = cv2.Sobel(feature[..., c], cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(feature[..., c], cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        jxx += gx * gx
        jxy += gx * gy
        jyy += gy * gy
    k = max(3, int(round(window_px)))
    inside = region.astype(np.float32)
    a, b, d = (cv2.blur(t * inside, (k, k))[region].astype(np.float64) for t in (jxx, jxy, jyy))
    half = np.sqrt(np.maximum((a - d) ** 2 / 4 + b * b, 0.0))
    big, small = (a + d) / 2 + half, (a + d) / 2 - half
    flat = small < _APERTURE_RATIO * np.maximum(big, 1e-30)
    # The strong gradient's direction, doubled so that opposite directions agree; the blind one is
    # across it. Image rows run down: the angle's sign flips for y up.
    along = float("nan")
    if flat.any():
        doubled = np.arctan2(2 * b[flat], (a - d)[flat])
        along = (-np.degrees(np.angle(np.mean(np.exp(1j * doubled)))) / 2 + 90.0) % 180.0
    return {"flow_aperture_fraction": float(flat.mean()) if flat.size else 0.0, "flow_aperture_along_deg": along}


def _aperture_rejection(info, limit, spacing_px) -> str:
    return (f"rejected: the material's chromaticity varies in one direction only (a grain) over "
            f"{100 * info['flow_aperture_fraction']:.0f} % of it (max {100 * limit:.0f} %, in squares of "
            f"{spacing_px:.0f} scan px): along the grain, about {info['flow_aperture_along_deg']:.0f} deg from the x "
            f"axis, the flow could not be measured, and neither could its residual")


def _flow_field(ref, warped, region, spacing_px, max_flow_px, lam=None, max_side=None, carrier=None):
    """Smooth non-rigid residual ``f`` with ``ref(p) ~ warped(p + f(p))``, reference pixels.

    Fitted on chromaticity (docs/sources.md, scanner photometry 2.3: flow on luminance reads the
    lamp's shading as motion). Where the chromaticity itself changes with the light (materials of
    one colour with highlights and coloured shadows, such as the synthetic leather: its interior
    chromaticity appears 2 px displaced between opposite lamps) the flow would be wrong, so a
    second flow is fitted on grey gradient magnitude as a cross-check: the two have independent
    shading biases, and their disagreement is returned for the caller to reject the flow. Both
    run coarse to fine (:func:`_flow_factors`).

    Returns
    -------
    flow : (H, W, 2) float32 or None
    info : dict
        ``flow_disagreement_px`` is in pixels of the finest level (``flow_level_factor``
        full-resolution pixels each), where the two features' own biases are alike at any dpi.
    """
    lam = _FLOW_LAMBDA if lam is None else lam
    factors = _flow_factors(ref.shape, _FLOW_SIDE if max_side is None else max_side, max_flow_px)

    def region_at(size):
        reg = _resize(region.astype(np.float32), size) > 0.99
        return reg if reg.sum() >= 256 else "the material region is too small"

    levels = {}  # factor -> (reference at that level, its chromaticity feature), for the aperture

    def chroma_terms(r_l, w_l, fac):
        reg = region_at(r_l.shape[1::-1])
        if isinstance(reg, str):
            return reg
        levels[fac] = (r_l, _chroma_feature(r_l))
        return [(levels[fac][1], _chroma_feature(w_l), reg, False)]

    def gradient_terms(r_l, w_l, fac):
        reg = region_at(r_l.shape[1::-1])
        return reg if isinstance(reg, str) else [(_gradient_feature(r_l), _gradient_feature(w_l), reg, False)]

    f_c, _, it_c = _pyramid_flow(ref, warped, factors, spacing_px, lam, chroma_terms, 8, node_px=_FLOW_NODE_PX)
    if isinstance(f_c, str):
        return None, {"flow": f"rejected: {f_c}"}
    f_g, _, it_g = _pyramid_flow(ref, warped, factors, spacing_px, lam, gradient_terms, 8, node_px=_FLOW_NODE_PX)
    fac = factors[-1]
    reg = region_at(f_c.shape[1::-1])
    disagree = float(np.sqrt(np.mean(np.sum((f_c - f_g)[reg] ** 2, axis=1)))) / fac
    f, clipped = _to_full(f_c, ref.shape, max_flow_px)
    # Over the interior: the outline is a chromaticity step in one direction, the lid none at all.
    ref_l, c_ref = levels[fac]
    found = _outline_masks(ref_l, reg, carrier)
    aperture = _flow_aperture(c_ref, reg if isinstance(found, str) else found[0], spacing_px / fac)
    return f, {"flow_level_factor": fac, "flow_level_factors": factors, "flow_iterations": [it_c, it_g],
               "flow_disagreement_px": disagree, "flow_clipped_fraction": clipped, **aperture}


def _chroma_shift(term) -> np.ndarray:
    """Uniform shift ``t`` (level pixels) with ``ref(p) ~ wrp(p + t)`` over a term's region, by
    phase correlation of its channels over the region's bounding box (the channel with the higher
    peak), or zeros where that fits worse than no shift."""
    ref_c, wrp_c, region = term[0], term[1], term[2]
    ys, xs = np.nonzero(region)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    best, best_peak = np.zeros(2), -np.inf
    for c in range(ref_c.shape[2]):
        t, peak = _phase_shift(ref_c[box][..., c], wrp_c[box][..., c])
        if peak > best_peak:
            best, best_peak = np.array(t, np.float64), peak
    h, w = region.shape
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))

    def misfit(t):
        moved = cv2.remap(wrp_c, xg + np.float32(t[0]), yg + np.float32(t[1]), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        return float(np.mean((moved - ref_c)[region] ** 2))

    return best if misfit(best) < misfit(np.zeros(2)) else np.zeros(2)


def _outline_level(term, total, iterations=20):
    """The level of a flow of known shape: the uniform ``b`` (level pixels) with
    ``ref(p) ~ wrp(p + total(p) - b)`` over a term's region, by Gauss-Newton. ``term`` as in
    :func:`_grid_flow_terms`; ``total``: (h, w, 2) level pixels."""
    ref_c, wrp_c, region = term[0], term[1], term[2]
    h, w = region.shape
    ys, xs = np.nonzero(region)
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    b = np.zeros(2)
    for _ in range(iterations):
        mx, my = xg + total[..., 0] - np.float32(b[0]), yg + total[..., 1] - np.float32(b[1])
        jtj, jtr = np.zeros((2, 2)), np.zeros(2)
        for c in range(ref_c.shape[2]):
            wv, dx, dy = _sample_with_gradient(wrp_c[..., c], mx, my, ys, xs)
            jx, jy = -dx, -dy  # d/db of wrp(p + total - b) is minus its gradient
            r = wv - ref_c[ys, xs, c]
            jtj += [[jx @ jx, jx @ jy], [jx @ jy, jy @ jy]]
            jtr += [jx @ r, jy @ r]
        step = -np.linalg.solve(jtj + 1e-9 * np.trace(jtj) * np.eye(2), jtr)
        b += step
        if np.abs(step).max() < 1e-3:
            break
    return b


def _nearest_inside(field, mask):
    """``field`` (h, w, ...) with each pixel outside ``mask`` given the value of the nearest pixel
    inside it."""
    iy, ix = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return field[iy, ix]


def _morph(op, m, r):
    return op(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def _outline_masks(r_img, reg_l, carrier=None):
    """The sample's interior and the band along its outline at one level (``r_img``, within
    ``reg_l``), and the carrier's print to flatten (``(mask, value)``, None without a carrier),
    or a reason why there are none. ``carrier``: the reference's full-resolution carrier mask."""
    exclude, print_, rim_reg = None, None, reg_l
    grey = _grey(r_img)
    if carrier is not None:
        # The sample lies in the carrier frame's central opening; outside it, print cells that
        # the carrier mask missed would be the strongest edges and hide the sample's outline.
        car = _resize(carrier.astype(np.float32), r_img.shape[1::-1]) > 0.01
        lab, nl = ndimage.label(ndimage.binary_fill_holes(car) & ~car)
        if nl == 0:
            return "no opening in the carrier"
        hole = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
        exclude = ~ndimage.binary_erosion(hole, iterations=1)
        # The print is rigid with the carrier, not with the sample: it is flattened beyond 2 px
        # of the opening (the carrier mask also covers parts of the plain strip), so that the
        # outline band reaches across the strip. Kept inside the sample, the band read the
        # material's own lamp-shifted texture: the flows' level was off by 0.6 px per lamp.
        print_ = (car & (ndimage.distance_transform_edt(~hole) > 2), float(np.percentile(grey[car], 90)))
        rim_reg = _morph(cv2.dilate, reg_l, _LAMP_BAND_OUT + 1)
    material = _sample_interior(grey, exclude, margin=0)
    if material.all() or material.mean() < 0.05:
        return "no closed outline of the sample to anchor on"
    inner = _morph(cv2.erode, material, _LAMP_INTERIOR_MARGIN) & reg_l
    rim = _morph(cv2.dilate, material, _LAMP_BAND_OUT) & ~_morph(cv2.erode, material, _LAMP_BAND_IN) & rim_reg
    if inner.sum() < 256 or rim.sum() < 64:
        return "the sample's interior or outline is too small at the flow's level"
    return inner, rim, print_


def _outline_feature(img, print_):
    """:func:`_gradient_feature` with the carrier's print (``print_`` of :func:`_outline_masks`)
    flattened."""
    if print_ is None:
        return _gradient_feature(img)
    grey = _grey(img).copy()
    grey[print_[0]] = print_[1]
    return _gradient_feature(img, grey)


def _lamp_flow(ref, warped, region, carrier, spacing_px, max_flow_px, lam=None, max_side=None):
    """Smooth residual ``f`` as :func:`_flow_field`, with the lamp's displacement of the
    chromaticity pattern as a separate unknown ``b``: ``C_ref(p) ~ C_warped(p + f(p) + b)`` over
    the sample's interior, ``G_ref(p) ~ G_warped(p + f(p))`` (grey gradient magnitude) on a band
    along its outline.

    Where the material's chromaticity is shaped by highlights and shadows rather than by its albedo
    (the synthetic leather: its hue varies over centimetres only), a chromaticity flow follows the
    lamp: measured on leather at 150 dpi, the flow between two scans was off by a uniform
    0.9-1.7 px (spatial spread 0.1-0.35 px) along the difference of their lamp directions. The
    outline against the lid (or the carrier's plain strip) does not move with the lamp; it fixes
    the flow's level while the interior's chromaticity gives its shape. The chromaticity term
    starts a few pixels inside the outline, which has a chromaticity step of its own.

    In three steps: the interior's flow with ``b`` coarse to fine (``f + b`` is what the
    chromaticity fixes), the level ``b`` that fits the outline to that shape
    (:func:`_outline_level`), and one pass of both terms over ``f`` with ``b`` held.

    Returns
    -------
    flow : (H, W, 2) float32 or None
        None when the scan shows no closed outline (then there is nothing to anchor on).
    b : (2,) float64
        The chromaticity's apparent displacement, reference pixels.
    info : dict
    """
    lam = _LAMP_LAMBDA if lam is None else lam
    factors = _flow_factors(ref.shape, _FLOW_SIDE if max_side is None else max_side, max_flow_px)

    made = {}

    def terms(r_l, w_l, fac):
        # Memoised per level: the finest level's terms also give the offset's start (below).
        if fac not in made:
            found = _outline_masks(r_l, _resize(region.astype(np.float32), r_l.shape[1::-1]) > 0.99, carrier)
            if isinstance(found, str):
                made[fac] = found
            else:
                inner, rim, print_ = found
                made[fac] = [(_chroma_feature(r_l), _chroma_feature(w_l), inner, True),
                             (_outline_feature(r_l, print_), _outline_feature(w_l, print_), rim, False)]
        return made[fac]

    # Where to start b: the lamp's shift of the chromaticity, with the warp, can be half a grain cell
    # or more (254 dpi leather, opposite lamp: about 5 px on 8.5 px cells; Gauss-Newton from zero
    # locked one cell off, 4.7 px RMS error, against 0.6 px from here), so it is first found by
    # phase correlation over the interior, and kept if it fits better than no shift.
    fine = _resize(ref, _level_size(ref.shape, factors[-1]))
    found = terms(fine, _resize(warped, fine.shape[1::-1]), factors[-1])
    if isinstance(found, str):
        return None, np.zeros(2), {"lamp_flow": found}
    b0 = _chroma_shift(found[0]) * factors[-1]
    # The interior's chromaticity alone gives the flow's shape and, with b, where its pattern is;
    # the outline alone the level (how that splits into f and b). Fitted jointly the grid traded
    # one for the other: it bulged between an outline at rest and an interior moved by the lamp
    # (1200 dpi leather on a carrier, rigid: flows 4.8-6.9 px off, b at 60 % of the lamp's shift).
    def interior(r_l, w_l, fac):
        t = terms(r_l, w_l, fac)
        return t if isinstance(t, str) else t[:1]

    f, b, its = _pyramid_flow(ref, warped, factors, spacing_px, lam, interior, _LAMP_ITERATIONS, offset0=b0)
    if isinstance(f, str):
        return None, np.zeros(2), {"lamp_flow": f}
    fac = factors[-1]
    (c_ref, c_wrp, inner, _), outline = made[fac]
    total = (f + b.astype(np.float32)) / np.float32(fac)
    # The band lies outside the interior, where the grid's bilinear flow extrapolates the slope
    # of the cells it straddles; the interior's flow at the nearest interior pixel is what the
    # outline is compared with (1200 dpi leather on a carrier, rigid: the band on the top side,
    # 0.4 cells from a node row, read a level 2.3 level px from the other sides', 1.7 from here;
    # the flows were 1.7-2.8 px off, now 1.5-2.5 px).
    b_l = _outline_level(outline, _nearest_inside(total, inner))
    # With b held, one more pass over both terms lets the outline bend the flow near it (the
    # gradient residual, dominated by the outline, fell from 1.8-2.7 px to 0.6-1.0 px at 1200 dpi).
    h, w = inner.shape
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    moved = cv2.remap(c_wrp, xg + np.float32(b_l[0]), yg + np.float32(b_l[1]), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    f_l, _, it = _grid_flow_terms([(c_ref, moved, inner, False), outline], spacing_px / fac, lam, _LAMP_ITERATIONS,
                                  init=(total - b_l.astype(np.float32), np.zeros(2)))
    f, b = f_l * np.float32(fac), b_l * fac
    its = its + [it]
    aperture = _flow_aperture(c_ref, inner, spacing_px / fac)
    f, clipped = _to_full(f, ref.shape, max_flow_px)
    return f, b, {"lamp_flow_iterations": its, "flow_level_factor": factors[-1], "flow_level_factors": factors,
                  "flow_clipped_fraction": clipped, "lamp_offset_start_px": b0.tolist(), **aperture}


def refine_flows(reference, images, registrations, *, mask=None, flow_spacing_px: float | None = None,
                 max_flow_px: float | None = None, min_ratio: float = LAMP_MODEL_RATIO,
                 max_residual_px: float | None = None, progress=None, cancel=None) -> list:
    """Non-rigid residuals of a scan series with the lamp's displacement of the chromaticity removed.

    A chromaticity flow (``register(..., nonrigid=True)``) is unbiased where the colour pattern
    is the material's albedo. Where it comes from highlights and coloured shadows, it moves with
    the lamp, and for scan k the flow is off by ``(L_k^-1 - I) v``: ``L_k`` the linear part of
    its matrix (so ``L_k^-1`` turns the scanner's fixed lamp direction into the reference
    frame) and ``v`` the apparent displacement of the pattern of scan 0, one vector for the
    whole series. This function fits, per scan, the flow together with a free offset of the
    chromaticity (:func:`_lamp_flow`: the outline fixes the flow's level), and tests whether
    the three offsets ``b_k`` follow that model: ``v`` by least squares, then the ratio of the
    RMS of ``(L_k^-1 - I) v`` to the RMS of what it leaves. Offsets of unbiased materials are
    small and unstructured (ratio 0.9-1.7 measured on wallpaper, wood, cloth and fibre); the
    leather's follow the lamp (ratio 10). Only then are the flows replaced, with the model's
    offsets ``(L_k^-1 - I) v`` in place of the free ones; otherwise the
    registrations come back unchanged. The test needs the three turned scans of a series: it is
    never decided from one pair.

    Parameters
    ----------
    reference : (H, W, 3) array_like
        The reference scan, as passed to :func:`register`.
    images : sequence of (H', W', 3) array_like
        The other scans, as passed to :func:`register` (at least two, with different turns).
    registrations : sequence of Registration
        Their registrations onto ``reference`` (any flow they carry is replaced or kept).
    mask, flow_spacing_px, max_flow_px
        As in :func:`register`.
    min_ratio : float
        Smallest structured-to-unstructured ratio that accepts the lamp model.
    max_residual_px : float, optional
        Largest residual of a refitted registration; above it that scan keeps its own. Default
        as in :func:`register`.
    progress : callable ``progress(done, total)``, optional
    cancel : callable ``cancel() -> bool``, optional

    Returns
    -------
    list of Registration
        New objects; each ``details["lamp_model"]`` records the test (offsets ``b_k``, ``v``,
        the ratio, whether it was accepted).
    """
    ref = _check_image("reference", reference, "refine_flows")
    if ref.ndim != 3:
        raise BTFValueError(f"refine_flows: reference of shape {ref.shape}; expected colour (H, W, 3)")
    regs = list(registrations)
    imgs = [_check_image(f"images[{i}]", im, "refine_flows") for i, im in enumerate(images)]
    if len(imgs) != len(regs) or len(imgs) < 2:
        raise BTFValueError(f"refine_flows: {len(imgs)} images and {len(regs)} registrations; expected the "
                            f"same number, at least two")
    for i, (im, r) in enumerate(zip(imgs, regs)):
        if im.ndim != 3:
            raise BTFValueError(f"refine_flows: images[{i}] of shape {im.shape}; expected colour (H, W, 3)")
        if not isinstance(r, Registration):
            raise BTFValueError(f"refine_flows: registrations[{i}] = {r!r}; expected a Registration")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != ref.shape[:2]:
            raise BTFValueError(f"refine_flows: mask of shape {mask.shape}; expected {ref.shape[:2]} (the reference's)")
    side = max(ref.shape[:2])
    spacing = float(flow_spacing_px) if flow_spacing_px is not None else 0.08 * side
    max_flow = float(max_flow_px) if max_flow_px is not None else 0.02 * side
    fid_ref = _detect_fiducial(ref)

    def fit(i):
        img, r = imgs[i], regs[i]
        _poll(cancel, "refine_flows")
        rigid = Registration(r.rotation_k, r.mirrored, r.matrix, None, r.method, 0.0, 0.0)
        warped, valid = warp(img, rigid, ref.shape, interpolation="linear")
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if mask is not None:
            valid &= mask
        use_fid = r.method.startswith("fiducial") and fid_ref is not None
        region = valid.copy()
        if use_fid:
            inner = ndimage.binary_fill_holes(fid_ref) & ~fid_ref
            region &= ndimage.binary_erosion(inner, iterations=2)
        f, b, info = _lamp_flow(ref, warped, region, fid_ref, spacing, max_flow)
        if f is not None and use_fid:
            f[fid_ref] = 0.0
        # The rigidly warped scan is not kept: three full-size copies would cost 0.3 GB at 1200 dpi.
        del warped
        return f, b, info, valid, use_fid

    # The scans are independent until the lamp model, and OpenCV and numpy release the GIL: all at
    # once, as in btf prepare's registration.
    finished = []

    def fitted(i):
        finished.append(i)
        if progress is not None:
            progress(len(finished), len(imgs) + 1)

    fits = map_threads(fit, range(len(imgs)), threads=scan_threads(len(imgs), ref.shape), done=fitted)
    if any(f is None for f, *_ in fits):
        why = next(info["lamp_flow"] for f, _, info, *_ in fits if f is None)
        return [_with_details(r, lamp_model={"accepted": False, "reason": why}) for r in regs]
    d = np.vstack([np.linalg.inv(np.asarray(r.matrix, np.float64)[:, :2]) - np.eye(2) for r in regs])
    bs = np.concatenate([b for _, b, *_ in fits])
    v = np.linalg.lstsq(d, bs, rcond=None)[0]
    structured = float(np.sqrt(np.mean((d @ v) ** 2)))
    left = float(np.sqrt(np.mean((bs - d @ v) ** 2)))
    ratio = structured / max(left, 1e-6)
    level = fits[0][2]["flow_level_factor"]
    accepted = ratio >= min_ratio and structured >= _LAMP_MIN_DISPLACEMENT * level
    model = {"accepted": bool(accepted), "ratio": ratio, "min_ratio": float(min_ratio),
             "displacement_px": v.tolist(), "structured_rms_px": structured, "unstructured_rms_px": left,
             "offsets_px": [b.tolist() for _, b, *_ in fits]}
    ref_grey = _grey(ref)

    def refit(i):
        r, (f, b, info, valid, use_fid), img, d_k = regs[i], fits[i], imgs[i], d[2 * i:2 * i + 2]
        if not accepted:
            return _with_details(r, lamp_model=model)
        if info["flow_aperture_fraction"] > MAX_FLOW_APERTURE_FRACTION:
            return _with_details(r, lamp_model=dict(model, accepted=False, reason=_aperture_rejection(
                info, MAX_FLOW_APERTURE_FRACTION, spacing)))
        # The chromaticity fixed f + b; the outline alone fixed how that splits, per scan. The model's
        # offset, fitted on all three, splits it better (1200 dpi leather: 1.3-2.5 px -> 1.1-1.8 px).
        b_model = d_k @ v
        f = f + (b - b_model).astype(np.float32)
        if use_fid:
            f[fid_ref] = 0.0
        new = Registration(r.rotation_k, r.mirrored, r.matrix, f, r.method.split("+")[0] + "+flow", 0.0, 0.0)
        warped, valid_f = warp(img, new, ref.shape, interpolation="linear")
        valid_f = valid & cv2.erode(valid_f.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        correlation, _ = _match_correlation(ref_grey, _grey(warped), valid_f, fid_ref)
        levels = r.details.get("ecc_levels") or [1.0]
        ref_m = mask if not use_fid else (fid_ref if mask is None else fid_ref & mask)
        residual, nq = _split_residual(ref, warped, "intensity" if use_fid else "gradient", ref_m, valid_f,
                                       levels[-1])
        mag = np.hypot(f[..., 0], f[..., 1])[valid_f]
        det = dict(r.details, **info, lamp_model=model, flow="fitted with the chromaticity's lamp offset "
                   f"({b_model[0]:+.2f}, {b_model[1]:+.2f}) px (the lamp model's) removed", residual_boxes=nq,
                   flow_rms_px=float(np.sqrt(np.mean(mag ** 2))) if mag.size else 0.0,
                   flow_max_px=float(mag.max()) if mag.size else 0.0)
        limit = float(max_residual_px) if max_residual_px is not None else (
            MAX_RESIDUAL_PX if use_fid else MAX_RESIDUAL_GRADIENT_PX)
        if not (np.isfinite(residual) and residual <= limit and np.isfinite(correlation)):
            return _with_details(r, lamp_model=dict(model, accepted=False, reason=(
                f"the corrected flow left a residual of {residual:.3f} px (max {limit:g})")))
        return Registration(r.rotation_k, r.mirrored, r.matrix, f, new.method, float(residual), float(correlation),
                            det)

    out = map_threads(refit, range(len(imgs)))
    if progress is not None:
        progress(len(imgs) + 1, len(imgs) + 1)
    return out


def _with_details(r: Registration, **extra) -> Registration:
    return Registration(r.rotation_k, r.mirrored, r.matrix, r.flow, r.method, r.residual_px, r.correlation,
                        dict(r.details, **extra))


# ----------------------------------------------------------------------------------------------
# resampling


def _sample_maps(matrix, out_shape, flow=None):
    h, w = int(out_shape[0]), int(out_shape[1])
    m = np.asarray(matrix, dtype=np.float64)
    xs = np.arange(w, dtype=np.float32)
    ys = np.arange(h, dtype=np.float32)
    gx, gy = np.meshgrid(xs, ys)
    if flow is not None:
        gx = gx + flow[..., 0]
        gy = gy + flow[..., 1]
    mx = (m[0, 0] * gx + m[0, 1] * gy + m[0, 2]).astype(np.float32)
    my = (m[1, 0] * gx + m[1, 1] * gy + m[1, 2]).astype(np.float32)
    return mx, my


def warp(image, registration: Registration, out_shape, *, interpolation: str = "cubic",
         fill: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Resample a scan into the reference frame.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) array_like
        The original scan (as passed to :func:`register`, not rotated).
    registration : Registration
    out_shape : tuple
        The reference's shape; only ``(H_ref, W_ref)`` are used.
    interpolation : {"cubic", "linear"}
        Cubic keeps more of the texture's contrast (the reference is not resampled at all);
        linear never overshoots.
    fill : float
        Value outside the scan (e.g. ``np.nan``).

    Returns
    -------
    warped : (H_ref, W_ref[, 3]) float32 ndarray
    valid : (H_ref, W_ref) bool ndarray
        True where the sample position lies inside the scan (pixel centres 0 .. W-1, 0 .. H-1).

    Examples
    --------
    >>> img = np.random.default_rng(0).random((40, 50)).astype(np.float32)
    >>> reg = Registration(0, False, np.array([[1.0, 0, 3], [0, 1, 0]]), None, "fiducial", 0, 1)
    >>> out, valid = warp(img, reg, (40, 50))
    >>> bool(np.allclose(out[:, :10], img[:, 3:13], atol=1e-6)), bool(valid[:, -3:].any())
    (True, False)
    """
    a = _check_image("image", image, "warp")
    if not isinstance(registration, Registration):
        raise BTFValueError(f"warp: registration = {registration!r}; expected a Registration")
    try:
        h, w = int(out_shape[0]), int(out_shape[1])
    except (TypeError, ValueError, IndexError):
        raise BTFValueError(f"warp: out_shape = {out_shape!r}; expected (H, W[, C])") from None
    if h < 1 or w < 1:
        raise BTFValueError(f"warp: out_shape = {out_shape!r}; expected positive sizes")
    interp = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}.get(interpolation)
    if interp is None:
        raise BTFValueError(f"warp: interpolation = {interpolation!r}; expected 'cubic' or 'linear'")
    flow = registration.flow
    if flow is not None and flow.shape != (h, w, 2):
        raise BTFValueError(f"warp: registration.flow of shape {flow.shape}; expected ({h}, {w}, 2) "
                            f"for out_shape {tuple(out_shape)}")
    m = np.asarray(registration.matrix, dtype=np.float64)
    mx, my = _sample_maps(m, (h, w), flow)
    hs, ws = a.shape[:2]
    valid = (mx >= -1e-3) & (mx <= ws - 1 + 1e-3) & (my >= -1e-3) & (my <= hs - 1 + 1e-3)
    if flow is None:
        out = cv2.warpAffine(a, m.astype(np.float64), (w, h), flags=interp | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE)
    else:
        out = cv2.remap(a, mx, my, interp, borderMode=cv2.BORDER_REPLICATE)
    out = out.astype(np.float32, copy=False)
    out[~valid] = fill
    return out, valid


# ----------------------------------------------------------------------------------------------
# register


def register(reference, image, *, fiducial="auto", nonrigid: bool = False, allow_mirror: bool = False,
             mask=None, progress=None, cancel=None, min_correlation: float = MIN_CORRELATION,
             max_residual_px: float | None = None, flow_spacing_px: float | None = None,
             max_flow_px: float | None = None,
             max_flow_disagreement_px: float = MAX_FLOW_DISAGREEMENT_PX,
             max_flow_aperture_fraction: float = MAX_FLOW_APERTURE_FRACTION,
             max_ecc_side: int | None = None) -> Registration:
    """Register a scan onto the reference scan: quarter turn, affine, optional non-rigid residual.

    Parameters
    ----------
    reference : (H_r, W_r, 3) or (H_r, W_r) array_like
        The reference scan (usually scan 0), raw values about [0, 1].
    image : (H, W, 3) or (H, W) array_like
        The scan to register, same scanner and resolution (the affine absorbs small scale
        differences, not a different dpi).
    fiducial : {"auto", True, False}
        Register on the printed carrier (:func:`detect_fiducial`): "auto" when both scans show
        one, True to require it (BTFValueError when missing), False to ignore it.
    nonrigid : bool
        Also estimate a smooth residual flow on chromaticity over the material (colour only).
    allow_mirror : bool
        Accept a mirror-image scan (e.g. a sample scanned face down and turned over).
    mask : (H_r, W_r) bool array_like, optional
        Reference pixels that may be used (e.g. excluding a ruler or tape); passed on to ECC.
    progress : callable ``progress(done, total)``, optional
    cancel : callable ``cancel() -> bool``, optional
        Polled between steps; True raises :class:`~btf_core.errors.BTFCancelled`.
    min_correlation : float
        Lowest acceptable :attr:`Registration.correlation`; ``-inf``: not checked here (the caller
        judges the match, as :func:`btf_core.prepare.lamp_matched.accept` does).
    max_residual_px : float, optional
        Largest acceptable :attr:`Registration.residual_px`, pixels; default
        :data:`MAX_RESIDUAL_PX` for the carrier and :data:`MAX_RESIDUAL_GRADIENT_PX` without
        one (there the estimate includes the shading's bias on local shifts).
    flow_spacing_px : float, optional
        Node spacing of the flow's grid, reference pixels; default 8 % of the longer side
        (the flow is bilinear between nodes, with a smoothness penalty).
    max_flow_px : float, optional
        Flow magnitude limit, reference pixels; default 2 % of the longer side.
    max_flow_disagreement_px : float
        The flow is dropped (``flow=None``, reason in ``details["flow"]``) when the chromaticity
        flow and its cross-check on gradient magnitude disagree by more than this, RMS pixels.
    max_flow_aperture_fraction : float
        The flow is dropped, and ``details["flow_aperture_rejected"]`` set, when the material's
        chromaticity varies in one direction only (a grain) over more than this share of it.
    max_ecc_side : int, optional
        Longest side of the finest ECC level: None runs the gradient path up to full resolution
        and the carrier path up to 1400 px. A 2688 px scan without carrier took about 5 s at full
        resolution (0.06-0.09 px off) and about 2.5 s with ``max_ecc_side=1400`` (0.3 px off).

    Returns
    -------
    Registration

    Raises
    ------
    BTFValueError
        When ECC does not converge or the figures say the result cannot be trusted (correlation
        below ``min_correlation``, residual above ``max_residual_px``, an implausible scale); the
        message names the values.
    BTFCancelled
        When ``cancel()`` returned True.

    Notes
    -----
    Without a carrier, ECC runs on gradient magnitude and, for colour scans, once more at full
    resolution on the gradient magnitude of the chromaticity; the one whose ECC correlation is
    higher is kept (the more lighting-invariant signal: chromaticity on strongly coloured
    patterns, grey gradients on materials of one colour). Gradient magnitude is robust but not
    immune to the lamp's change and can lock half a period off on periodic weaves
    (docs/sources.md, scanner photometry 2.3); a printed carrier fixed to the sample is the
    precise choice.

    Examples
    --------
    Two views of one random texture, the second turned by 90 degrees and shifted by 3 px:

    >>> rng = np.random.default_rng(0)
    >>> big = cv2.GaussianBlur(rng.random((240, 240)).astype(np.float32), (0, 0), 2.0)
    >>> ref = big[40:200, 40:200]
    >>> img = np.rot90(big)[37:197, 40:200]
    >>> reg = register(ref, img, fiducial=False)
    >>> reg.rotation_k, np.abs(np.round(reg.matrix, 1)).tolist()      # (x, y) -> (y, 162 - x)
    (3, [[0.0, 1.0, 0.0], [1.0, 0.0, 162.0]])
    """
    t0 = time.perf_counter()
    ref = _check_image("reference", reference, "register")
    img = _check_image("image", image, "register")
    if fiducial not in ("auto", True, False):
        raise BTFValueError(f"register: fiducial = {fiducial!r}; expected 'auto', True or False")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != ref.shape[:2]:
            raise BTFValueError(f"register: mask of shape {mask.shape}; expected {ref.shape[:2]} (the reference's)")
        mask = mask.astype(bool)
        if mask.sum() < 256:
            raise BTFValueError(f"register: mask selects {int(mask.sum())} pixels; expected at least 256")
    min_correlation = float(min_correlation)
    colour = ref.ndim == 3 and img.ndim == 3
    if nonrigid and not colour:
        raise BTFValueError("register: nonrigid=True needs colour (H, W, 3) images (the flow runs on chromaticity)")
    steps = 5
    done = [0]
    timings = {}

    def step(name):
        done[0] += 1
        timings[name] = round(time.perf_counter() - t0, 4)
        if progress is not None:
            progress(done[0], steps)
        _poll(cancel)

    _poll(cancel)
    if not colour:
        ref, img = _grey(ref), _grey(img)
    ref_grey, img_grey = _grey(ref), _grey(img)
    details: dict = {"timings_s": timings}

    # 1. the printed carrier: detected even when not registered on, since the correlation figure must
    # leave a carrier out (two different samples on one carrier would match)
    use_fid = False
    fid_img = None
    fid_ref = _detect_fiducial(ref)
    if fiducial is not False:
        fid_img = _detect_fiducial(img) if fid_ref is not None else None
        use_fid = fid_ref is not None and fid_img is not None
        if fiducial is True and not use_fid:
            which = "reference" if fid_ref is None else "image"
            raise BTFValueError(f"register: fiducial=True but no printed carrier was found in the {which}")
    step("fiducial")

    # 2. quarter turn and coarse translation on downsampled local-contrast images
    f_ref, f_img, interior, sr, si, chroma = _rotation_level(ref_grey, img_grey, ref_rgb=ref, img_rgb=img)
    if use_fid:
        # The carrier's random print is the same under every lamp and tells every turn from the
        # others; a wood's grain under a relief looked alike turned by half a turn (chromaticity
        # 0.61 for the wrong turn, 0.60 for the right one).
        interior, chroma = _resize(fid_ref.astype(np.float32), sr) > 0.99, None
    cands = _rotation_candidates(f_ref, f_img, allow_mirror, interior, chroma)
    best = cands[0]
    k, mirrored = best["k"], best["mirrored"]
    details["rotation_scores"] = [{"k": c["k"], "mirrored": c["mirrored"], "score": round(c["score"], 4)}
                                  for c in cands]
    details["rotation_margin"] = float(best["score"] - cands[1]["score"]) if len(cands) > 1 else 1.0
    p = rotation_matrix(img.shape, k, mirrored)  # candidate pixel -> original pixel
    cand = _orient(img, k, mirrored)
    # The coarse (Euclidean) estimate carried to full resolution (edge-aligned resizing commutes with
    # np.rot90, so the candidate's level size is si, turned).
    lr = _to_level(ref.shape, sr)
    lc = _to_level(cand.shape, si if k % 2 == 0 else si[::-1])
    t_l = _h(best["matrix"])
    m0 = np.linalg.inv(lc) @ t_l @ lr
    step("rotation")

    # 3. affine ECC, coarse to fine
    if use_fid:
        ref_m = fid_ref if mask is None else (fid_ref & mask)
        side = _FIDUCIAL_SIDE if max_ecc_side is None else min(_FIDUCIAL_SIDE, max_ecc_side)
        levels = _ecc_levels(ref.shape, side)
        m_ecc, ccs = _ecc_pyramid(ref, cand, m0, kind="intensity", levels=levels, ref_mask=ref_m,
                                  cand_mask=_orient(fid_img, k, mirrored), cancel=cancel)
        kind, method = "intensity", "fiducial"
    else:
        ref_m = mask
        levels = _ecc_levels(ref.shape, max_ecc_side)
        # All but the finest level on grey gradients; then, for colour, the same level once more
        # on chromaticity gradients, and the finest level only on the feature that matched better.
        upper = levels[:-1] if len(levels) > 1 else levels
        m_ecc, ccs = _ecc_pyramid(ref, cand, m0, kind="gradient", levels=upper, ref_mask=mask, cancel=cancel)
        kind, method = "gradient", "gradient-ecc"
        if colour:
            _poll(cancel)
            try:
                # From the grey-gradient optimum at the same level: a few dozen steps suffice.
                m_c, cc_c = _ecc_level(ref, cand, m_ecc, upper[-1], "chroma-gradient", mask, None, 30)
            except BTFValueError:
                m_c, cc_c = None, float("nan")
            details["ecc_cc_chroma"] = cc_c
            if m_c is not None and cc_c > ccs[-1]:
                m_ecc, kind = m_c, "chroma-gradient"
                ccs[-1] = cc_c
        if len(levels) > 1:
            _poll(cancel)
            m_ecc, cc = _ecc_level(ref, cand, m_ecc, levels[-1], kind, mask, None, _FINEST_ITERATIONS)
            ccs.append(cc)
    details["ecc_levels"] = levels
    details["ecc_cc"] = ccs
    details["ecc_feature"] = kind
    matrix = (p @ m_ecc)[:2]
    step("ecc")

    # 4. the scan in the reference frame, and the optional non-rigid residual on chromaticity
    reg = Registration(k, mirrored, matrix, None, method, float("nan"), float("nan"), details)
    warped, valid = warp(img, reg, ref.shape, interpolation="linear")
    # Keep away from the overlap's edge, where the filters see the fill value.
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if mask is not None:
        valid &= mask
    flow = None
    if nonrigid:
        side = max(ref.shape[:2])
        spacing = float(flow_spacing_px) if flow_spacing_px is not None else 0.08 * side
        max_flow = float(max_flow_px) if max_flow_px is not None else 0.02 * side
        region = valid.copy()
        if use_fid:
            # The material: inside the carrier's frame, away from the print.
            inner = ndimage.binary_fill_holes(fid_ref) & ~fid_ref
            region &= ndimage.binary_erosion(inner, iterations=2)
        f, fdet = _flow_field(ref, warped, region, spacing, max_flow, carrier=fid_ref if use_fid else None)
        details.update(fdet)
        # First: along a grain the cross-check is as blind as the flow.
        if f is not None and fdet["flow_aperture_fraction"] > max_flow_aperture_fraction:
            details["flow"] = _aperture_rejection(fdet, max_flow_aperture_fraction, spacing)
            details["flow_aperture_rejected"] = True
            f = None
        if f is not None and fdet["flow_disagreement_px"] > max_flow_disagreement_px:
            details["flow"] = (f"rejected: chromaticity and gradient flows disagree by "
                               f"{fdet['flow_disagreement_px']:.2f} px RMS at the flow's level of "
                               f"{fdet['flow_level_factor']:.2f} scan px (max {max_flow_disagreement_px:g}); "
                               f"the material's colour changes with the light")
            f = None
        if f is not None:
            if use_fid:
                f[fid_ref] = 0.0  # the carrier is rigid: the affine is its whole mapping
            # Keep the flow only if it makes the chromaticity agree better over the material.
            c_ref = _chromaticity(ref)
            before = float(np.mean(np.abs(c_ref - _chromaticity(warped))[region]))
            warped_f, valid_f = warp(img, Registration(k, mirrored, matrix, f, method, 0.0, 0.0), ref.shape,
                                     interpolation="linear")
            after = float(np.mean(np.abs(c_ref - _chromaticity(warped_f))[region]))
            details.update({"flow_chroma_mad_before": before, "flow_chroma_mad_after": after})
            if after < before:
                flow, warped = f, warped_f
                valid &= cv2.erode(valid_f.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
                method += "+flow"
                mag = np.hypot(f[..., 0], f[..., 1])[region]
                details.update({"flow_rms_px": float(np.sqrt(np.mean(mag ** 2))), "flow_max_px": float(mag.max())})
            else:
                details["flow"] = "rejected: it did not improve the chromaticity match"
    step("warp")

    # 5. quality figures on the aligned images, and the checks
    overlap = float(valid.mean())
    correlation, n_corr, null_median = _match_correlation(ref_grey, _grey(warped), valid, fid_ref, with_null=True)
    details["correlation_null_median"] = null_median
    details["gradient_correlation_overlap"] = (_pearson(_gradmag(ref_grey, 1.0), _gradmag(_grey(warped), 1.0), valid)
                                               if valid.sum() >= 256 else float("nan"))
    details["correlation_pixels"] = n_corr
    # On the scan already resampled into the reference frame, so that the flow is included.
    # Grey gradients also where chromaticity registered: a corner box of a striped wallpaper has
    # almost no chromaticity edge across the stripes, and its shift along them is noise (1.9 px
    # measured, with the registration 0.04 px off).
    residual, nq = _split_residual(ref, warped, "intensity" if use_fid else "gradient", ref_m, valid, levels[-1])
    sv = np.linalg.svd(m_ecc[:2, :2], compute_uv=False)
    details.update({"overlap_fraction": overlap, "residual_boxes": nq,
                    "scale": sv.tolist()})
    max_res = float(max_residual_px) if max_residual_px is not None else (
        MAX_RESIDUAL_PX if use_fid else MAX_RESIDUAL_GRADIENT_PX)
    figures = (f"correlation {correlation:.3f} (min {min_correlation:g}, or {_NULL_FLOOR * min_correlation:g} and "
               f"{_NULL_MARGIN:g} above {null_median:.3f} at wrong positions), residual {residual:.3f} px "
               f"(max {max_res:g}, {nq} boxes), ECC cc {ccs[-1]:.3f} on {kind}, rotation k={k}"
               f"{' mirrored' if mirrored else ''} score {best['score']:.3f}, overlap {overlap:.2f}, "
               f"scale {sv[0]:.4f}/{sv[1]:.4f}, method {method}")
    details["figures"] = figures
    if min_correlation > -np.inf and not correlation_accepted(correlation, null_median, min_correlation):
        raise BTFValueError(f"register: the scans do not match well enough: {figures}; expected scans of one "
                            f"sample (check the files and their order)")
    if not np.isfinite(residual) or residual > max_res:
        raise BTFValueError(f"register: alignment residual too large or not measurable: {figures}")
    if sv.min() < 0.8 or sv.max() > 1.25:
        raise BTFValueError(f"register: implausible scale between the scans: {figures}")
    step("checks")

    details["elapsed_s"] = time.perf_counter() - t0
    return Registration(k, mirrored, matrix, flow, method, float(residual), float(correlation), details)
