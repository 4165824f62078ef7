"""The single-channel features that ECC matches: grey values, gradient magnitude, chromaticity
gradients."""

from __future__ import annotations

import cv2
import numpy as np

from .base import _gradmag, _grey


# ----------------------------------------------------------------------------------------------
# ECC features


def _chromaticity(a: np.ndarray) -> np.ndarray:
    """(H, W, 2) float32: r / (r + g + b) and b / (r + g + b); independent of the shading's strength."""
    s = a.sum(axis=2, keepdims=True)
    return (a[..., (0, 2)] / np.maximum(s, 1e-3)).astype(np.float32)


#: Width (pixels of the image given, so of each ECC level) of the Gaussian mean that
#: "flat-gradient" divides the grey values by before taking their gradient.
FLAT_SIGMA_PX = 16.0


def _feature(a: np.ndarray, kind: str) -> np.ndarray:
    """Single-channel float32 image that ECC matches.

    "intensity": grey values (flat print only); "gradient": gradient magnitude of grey;
    "flat-gradient": the same of the grey values divided by their local mean (Gaussian,
    :data:`FLAT_SIGMA_PX`), which takes out shading that varies more slowly than that, a relief's
    wrinkles under the lamp, and keeps the texture's own edges;
    "chroma-gradient": gradient magnitude of the chromaticity, which follows albedo edges only
    and is blind to shading, but is noise where the material has little colour contrast.
    """
    if kind == "intensity":
        return _grey(a)
    if kind == "gradient":
        return _gradmag(_grey(a), 1.0)
    if kind == "flat-gradient":
        g = _grey(a)
        return _gradmag(g / np.maximum(cv2.GaussianBlur(g, (0, 0), FLAT_SIGMA_PX), 1e-3), 1.0)
    if kind == "chroma-gradient":
        c = _chromaticity(a)
        return cv2.magnitude(_gradmag(np.ascontiguousarray(c[..., 0]), 1.0),
                             _gradmag(np.ascontiguousarray(c[..., 1]), 1.0))
    raise AssertionError(kind)
