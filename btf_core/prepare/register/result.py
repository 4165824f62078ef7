""":class:`Registration`, what :func:`~btf_core.prepare.register.register` returns, and :func:`flow_at`,
which reads its JSON summary."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage

from ...errors import BTFValueError
from .base import _FLOW_SAMPLES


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
