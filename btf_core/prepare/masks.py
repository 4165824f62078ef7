"""Where the material is in a scan, and directions in it: the lid, the material mask, the outline
band, the largest rectangle inside a region, the lamp's azimuth carried into the reference frame.

Pure array functions, shared by the checks, the lamp-matched registration and the pipeline.
"""

from __future__ import annotations

import cv2
import numpy as np


def lamp_azimuth_in_reference(azimuth_deg: float, matrix) -> float:
    """Azimuth in the reference frame of a direction at ``azimuth_deg`` in a scan's own image frame.

    ``matrix`` (2 x 3) maps reference pixels to the scan's pixels; directions map by the inverse
    of its linear part. Image pixels have y down, azimuths are measured with y up.
    """
    a = np.asarray(matrix, dtype=np.float64)[:, :2]
    phi = np.radians(azimuth_deg)
    d_scan = np.array([np.cos(phi), -np.sin(phi)])  # to pixel axes (y down)
    d_ref = np.linalg.solve(a, d_scan)
    return float(np.degrees(np.arctan2(-d_ref[1], d_ref[0])))


def largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, width, height) of the largest axis-aligned rectangle of True in ``mask``."""
    h, w = mask.shape
    heights = np.zeros(w, np.int64)
    best = (0, 0, 0, 0)
    best_area = 0
    for y in range(h):
        heights = np.where(mask[y], heights + 1, 0)
        # largest rectangle in the histogram ``heights`` (stack algorithm)
        stack = []
        for x in range(w + 1):
            cur = heights[x] if x < w else 0
            start = x
            while stack and stack[-1][1] >= cur:
                start, hh = stack.pop()
                area = hh * (x - start)
                if area > best_area:
                    best_area = area
                    best = (int(start), int(y - hh + 1), int(x - start), int(hh))
            stack.append((start, cur))
    return best


# Least share of the image's border that must look like one uniform lid for the border to be taken
# as the lid: a lid surrounds the sample, so it covers nearly all of the border (measured 1.0 on the
# synthetic captures with a lid); material filling the scan leaves only its own flat spots there
# (0.67 of the border on the embossed wallpaper, whose flat ground is wide).
LID_BORDER_FRACTION = 0.85


def _lid_like(lum, tol):
    from scipy import ndimage
    border = np.concatenate([lum[0], lum[-1], lum[:, 0], lum[:, -1]])
    bg = float(np.median(border))
    smooth = ndimage.uniform_filter(lum, 5)
    local_sd = np.sqrt(np.maximum(ndimage.uniform_filter(lum ** 2, 5) - smooth ** 2, 0))
    return (np.abs(smooth - bg) < tol * max(bg, 1e-3) + 0.01) & (local_sd < 0.02 + 0.05 * bg)


def lid_border_fraction(image: np.ndarray, *, tol: float = 0.06) -> float:
    """Share of the image's border pixels that look like a uniform lid (see :func:`material_mask`)."""
    like_bg = _lid_like(np.asarray(image).mean(axis=2), tol)
    return float(np.concatenate([like_bg[0], like_bg[-1], like_bg[:, 0], like_bg[:, -1]]).mean())


def material_mask(image: np.ndarray, fiducial: np.ndarray | None = None, *, tol: float = 0.06) -> np.ndarray:
    """Pixels of the material: not the lid (the uniform background touching the image border) and
    not the printed carrier. ``image`` is linear (H, W, 3). When no lid is visible (under
    ``LID_BORDER_FRACTION`` of the border lid-like: the material fills the scan), every pixel off
    the carrier is material: the border's median is then a material value, and taking its flat
    neighbourhood for the lid cut the crop to 127 x 183 of about 560 x 560 texels."""
    from scipy import ndimage
    lum = image.mean(axis=2)
    like_bg = _lid_like(lum, tol)
    if np.concatenate([like_bg[0], like_bg[-1], like_bg[:, 0], like_bg[:, -1]]).mean() < LID_BORDER_FRACTION:
        mat = np.ones(lum.shape, bool)
        if fiducial is not None:
            mat &= ~ndimage.binary_dilation(fiducial, iterations=3)
        return mat
    lab, _ = ndimage.label(like_bg)
    edge_labels = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    background = np.isin(lab, edge_labels[edge_labels > 0])
    mat = ~background
    if fiducial is not None:
        mat &= ~ndimage.binary_dilation(fiducial, iterations=3)
    mat = ndimage.binary_opening(mat, iterations=2)
    lab, n = ndimage.label(mat)
    if n == 0:
        return mat
    sizes = ndimage.sum(mat, lab, index=np.arange(1, n + 1))
    return ndimage.binary_fill_holes(lab == 1 + int(np.argmax(sizes)))


def outline_band(image: np.ndarray, dpi: float, half_width_mm: float = 0.5) -> np.ndarray | None:
    """(H, W) bool: the pixels within ``half_width_mm`` of the sample's outline against the lid (a
    scan with a lid visible, :func:`lid_border_fraction`), or None when that is under 256 pixels."""
    r = max(3, int(round(half_width_mm * dpi / 25.4)))
    m = material_mask(image).astype(np.uint8)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    band = cv2.dilate(m, k).astype(bool) & ~cv2.erode(m, k).astype(bool)
    return band if band.sum() >= 256 else None
