"""Constants and small helpers shared by the modules of :mod:`btf_core.prepare.register`."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ...errors import BTFCancelled, BTFValueError
from ...util import threads_for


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


def residual_limit_px(px_per_texel: float | None = None) -> float:
    """The default largest residual without a carrier, scan pixels: :data:`MAX_RESIDUAL_GRADIENT_PX`,
    or half an output texel (``px_per_texel`` scan pixels a texel) where that is more.

    A residual at least half the true error (what the benches check) and at most half a texel
    accepts nothing more than a texel off. One pixel alone is 0.21 texel at 1200 dpi and 0.1 mm,
    which refused fibres filling the scan 0.01-0.02 texel off; at 300 dpi it is 0.85 texel.

    >>> residual_limit_px(), residual_limit_px(1.18), residual_limit_px(4.72)
    (1.0, 1.0, 2.36)
    """
    return max(MAX_RESIDUAL_GRADIENT_PX, 0.5 * float(px_per_texel)) if px_per_texel else MAX_RESIDUAL_GRADIENT_PX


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
