"""Resampling a scan into the reference frame: :func:`warp`."""

from __future__ import annotations

import cv2
import numpy as np

from ...errors import BTFValueError
from .base import _check_image
from .result import Registration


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
