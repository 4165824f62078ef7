"""Hann-windowed phase correlation: the translation between two images."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage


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
