"""The printed carrier (fiducial) framing the sample: :func:`detect_fiducial`."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ...errors import BTFValueError
from .base import (_FIDUCIAL_DETECT_SIDE, _FIDUCIAL_MIN_AXIALITY, _FIDUCIAL_MIN_CELLS, _FIDUCIAL_SIDE, _check_image,
                   _grey, _level_size, _resize)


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
