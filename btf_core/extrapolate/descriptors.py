"""Per-texel surface descriptors from four images lit from four azimuths (docs/method.md section 5).

Two kinds, computed the same way for the BTF's four decoded images and for the four scans:

* ``"difference"`` (the paper, eq. 6-10): CIELAB L* of each *linear* RGB image (no second sRGB
  decode), ``d1 = L_0 - L_180`` and ``d2 = L_270 - L_90``;
* ``"normals"`` (Pan and Skala; docs/sources.md, scanner photometry 1.1): a linear least-squares
  photometric-stereo solve on linear luminance with the four actual light directions, ``g = rho n``,
  and the unit normal's x and y components in the common frame (x right, y up).

Both are standardised afterwards (zero mean, unit standard deviation with the ``n - 1``
denominator, eq. 9-10), each side with its own statistics, so that ``w_s`` has the same meaning for
both kinds. The statistics are accumulated with :class:`Moments` so that large scan sets can be
processed in bands.
"""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError
from ..params import DESCRIPTORS
from ..prepare.colour_fit import LUMA_709, lab_lightness

KINDS = tuple(v for v, _, _ in DESCRIPTORS)


def light_vectors(azimuths_deg, zenith_deg) -> np.ndarray:
    """(4, 3) unit light directions for azimuths (degrees, counter-clockwise from +x, y up) and a
    common zenith angle, or one zenith angle per light."""
    phi = np.radians(np.asarray(azimuths_deg, np.float64))
    th = np.radians(np.broadcast_to(np.asarray(zenith_deg, np.float64), phi.shape))
    return np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], axis=-1)


def raw_surface(images, kind: str = "difference", light_dirs=None) -> np.ndarray:
    """Unstandardised surface descriptor (..., 2) float64 of four linear RGB images (..., 3).

    Parameters
    ----------
    images : sequence of four arrays (..., 3), the images for the lamp at azimuth 0, 90, 180 and
        270 degrees of turning (scan order), linear RGB.
    kind : "difference" or "normals".
    light_dirs : (4, 3) light directions of the four images, needed for "normals".

    Examples
    --------
    >>> flat = [np.full((2, 2, 3), 0.2)] * 4
    >>> raw_surface(flat)[0, 0].tolist()
    [0.0, 0.0]
    """
    if len(images) != 4:
        raise BTFValueError(f"{len(images)} images; expected four (one per lamp azimuth)")
    if kind == "difference":
        L = [lab_lightness(im) for im in images]
        return np.stack([L[0] - L[2], L[3] - L[1]], axis=-1)
    if kind == "normals":
        if light_dirs is None:
            raise BTFValueError("photometric normals need the four light directions")
        Ld = np.asarray(light_dirs, np.float64).reshape(4, 3)
        if np.linalg.matrix_rank(Ld) < 3:
            raise BTFValueError(f"light directions {np.round(Ld, 3).tolist()} do not span 3-D: the four "
                                "azimuths must not all be equal or opposite pairs only in one plane")
        Y = np.stack([np.asarray(im, np.float64) @ np.asarray(LUMA_709) for im in images], axis=-1)
        g = Y @ np.linalg.pinv(Ld).T  # (..., 3) = rho * n, least squares over the four lights
        norm = np.linalg.norm(g, axis=-1, keepdims=True)
        n = np.where(norm > 1e-12, g / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))
        return n[..., :2]
    raise BTFValueError(f"descriptor {kind!r}; expected one of {', '.join(KINDS)}")


class Moments:
    """Running count, mean and variance per channel (Chan et al.'s parallel update), so that
    standardisation statistics can be gathered band by band with the result of one pass."""

    def __init__(self, channels: int):
        self.n = 0
        self.mean = np.zeros(channels)
        self.m2 = np.zeros(channels)

    def add(self, values) -> None:
        v = np.asarray(values, np.float64).reshape(-1, self.mean.size)
        if v.shape[0] == 0:
            return
        n_b = v.shape[0]
        mean_b = v.mean(axis=0)
        m2_b = ((v - mean_b) ** 2).sum(axis=0)
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * n_b / n
        self.m2 = self.m2 + m2_b + delta ** 2 * self.n * n_b / n
        self.n = n

    @property
    def std(self) -> np.ndarray:
        """Standard deviation with the ``n - 1`` denominator (MATLAB's ``std``, as in eq. 10)."""
        return np.sqrt(self.m2 / max(self.n - 1, 1))


def standardise(raw, mean, std, *, name: str = "descriptor") -> np.ndarray:
    """``(raw - mean) / std`` per channel (eq. 9-10); a constant channel is an error (flat input)."""
    std = np.asarray(std, np.float64)
    if np.any(~np.isfinite(std)) or np.any(std <= 1e-12):
        raise BTFValueError(f"{name}: standard deviation {np.round(std, 6).tolist()}; expected > 0 (the four "
                            "images show no surface relief, or are identical)")
    return ((np.asarray(raw, np.float64) - mean) / std).astype(np.float32)


def surface_descriptors(images, kind: str = "difference", light_dirs=None) -> np.ndarray:
    """Standardised surface descriptors (H, W, 2) float32 of four in-memory images (eq. 6-10).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ims = [rng.random((8, 8, 3)) for _ in range(4)]
    >>> d = surface_descriptors(ims)
    >>> np.allclose(d.reshape(-1, 2).mean(0), 0, atol=1e-6), np.allclose(d.reshape(-1, 2).std(0, ddof=1), 1)
    (True, True)
    """
    raw = raw_surface(images, kind, light_dirs)
    m = Moments(2)
    m.add(raw)
    return standardise(raw, m.mean, m.std, name=f"{kind} descriptor")
