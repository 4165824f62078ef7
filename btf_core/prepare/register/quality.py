"""The quality figures of a registration: the match correlation, its null, and the local residual."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

from ...errors import BTFValueError
from .base import (MIN_CORRELATION, _CORRELATION_SIDE, _NULL_FLOOR, _NULL_MARGIN, _NULL_RADII, _gradmag, _level_size,
                   _pearson, _resize)
from .ecc import _ecc_level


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
