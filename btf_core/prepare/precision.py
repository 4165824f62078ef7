"""How precisely the data determine an affine registration: a floor under the reported residual.

The corner-box residual measures the translation left in four boxes. On a small scan the boxes
hold little structure, and what they report is their own noise: a 16 mm cloth filling a 300 dpi
scan read 0.13 px where the mapping was 0.51 px off at its worst point. The figure here is the
spread of the affine parameters that the misfit left between the two images allows, carried to
the corners of the compared area: the Gauss-Newton covariance ``s2 * A * inv(J^T J)`` of a
least-squares fit whose residuals (variance ``s2``) are correlated over an area of ``A`` pixels
(the integral of their normalised autocorrelation), so that a smooth misfit counts as the few
independent samples it is, not as one per pixel.

It bounds what noise and unmodelled differences can do to the estimate, not a bias that both
images share; the lamp-matched figures in ``lamp_matched`` stand for that.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import register as reg_mod

#: Standard deviations of the bound: the worst of four corners is reported, each at 2 sigma.
Z_SIGMA = 2.0
#: Lags (pixels) over which the residual's autocorrelation is summed into its correlation area.
CORRELATION_RADIUS_PX = 6


def correlation_area_px(residual: np.ndarray, mask: np.ndarray, radius: int = CORRELATION_RADIUS_PX) -> float:
    """Integral of the normalised autocorrelation of ``residual`` over ``mask`` (pixels) within
    ``radius`` lags, negative lobes left out: about 1 for white noise, the blob area of a smooth
    misfit.

    ``residual``: (H, W) float, ``mask``: (H, W) bool.
    """
    r = np.where(mask, residual, 0.0).astype(np.float64)
    shape = (2 * r.shape[0], 2 * r.shape[1])
    acf = np.fft.irfft2(np.abs(np.fft.rfft2(r, s=shape)) ** 2, s=shape)
    m = np.fft.rfft2(mask.astype(np.float64), s=shape)
    pairs = np.fft.irfft2(np.abs(m) ** 2, s=shape)
    acf = acf / np.maximum(pairs, 1.0)
    lags = np.r_[0:radius + 1, -radius:0]
    win = acf[np.ix_(lags, lags)]
    if not win[0, 0] > 0:
        return 1.0
    return float(max(1.0, np.clip(win / win[0, 0], 0.0, None).sum()))


def affine_precision_px(reference: np.ndarray, image: np.ndarray, mask: np.ndarray, *,
                        kind: str = "gradient", z: float = Z_SIGMA) -> float:
    """``z``-sigma bound (reference pixels) on the mapping error at the worst corner of ``mask``
    that the misfit between ``reference`` and ``image`` (already resampled into its frame) leaves
    an affine registration of the two.

    Parameters
    ----------
    reference, image : (H, W, 3) or (H, W) float arrays, linear values
        The images as registration compared them (``kind`` as in ``register._feature``).
    mask : (H, W) bool
        Where both are valid.

    Returns nan when fewer than 256 pixels, or too little structure to fix six parameters, remain.

    Example
    -------
    >>> rng = np.random.default_rng(0)
    >>> a = cv2.GaussianBlur(rng.random((96, 96)).astype(np.float32), (0, 0), 2)
    >>> noisy = a + 0.002 * rng.standard_normal(a.shape).astype(np.float32)
    >>> affine_precision_px(a, noisy, np.ones(a.shape, bool)) < 0.05
    True
    """
    ref = reg_mod._feature(np.asarray(reference, np.float32), kind).astype(np.float64)
    img = reg_mod._feature(np.asarray(image, np.float32), kind).astype(np.float64)
    # The feature filters and the gradient below reach 3 px; keep them inside the valid area.
    m = cv2.erode(np.asarray(mask, np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    if m.sum() < 256:
        return float("nan")
    gx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=3, scale=0.125)
    ys, xs = np.nonzero(m)
    x, y = img[m], ref[m]
    # ECC is invariant to gain and offset; so is this misfit.
    (gain, offset), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)
    res = y - gain * x - offset
    s2 = float(np.mean(res ** 2))
    full = np.zeros(ref.shape)
    full[m] = res
    area = correlation_area_px(full, m)
    # Coordinates in units of the half-extent, so that the condition number compares like with like.
    scale = max(float(np.ptp(xs)), float(np.ptp(ys)), 1.0) / 2
    xc, yc = (xs - xs.mean()) / scale, (ys - ys.mean()) / scale
    jx, jy = gain * gx[m], gain * gy[m]
    jac = np.stack([jx * xc, jx * yc, jx, jy * xc, jy * yc, jy], 1)
    normal = jac.T @ jac
    if not np.all(np.isfinite(normal)) or np.linalg.cond(normal) > 1e8:
        return float("nan")
    cov = s2 * area * np.linalg.inv(normal)
    worst = 0.0
    for px in (xc.min(), xc.max()):
        for py in (yc.min(), yc.max()):
            b = np.array([[px, py, 1.0, 0, 0, 0], [0, 0, 0, px, py, 1.0]])
            worst = max(worst, float(np.sqrt(max(np.trace(b @ cov @ b.T), 0.0))))
    return z * worst
