"""Constraint vectors (docs/method.md section 6, eq. 11-13).

Per texel, ``C_0 = [w_s d1, w_s d2, w_c I_0(rgb), w_c I_90(rgb), w_c I_180(rgb), w_c I_270(rgb)]``
(14 values); with neighbourhood radius R, ``C_R`` concatenates ``C_0`` over the (2R+1)^2 window,
rows from y-R to y+R, each row from x-R to x+R: ``14 (2R+1)^2`` values.

Border handling (the paper leaves it open):

* **sample side**: only texels whose whole window lies inside the sample are candidates, so that no
  copied texel was chosen for a neighbourhood that does not exist. There are
  ``(w - 2R) (h - 2R)`` of them; :func:`sample_candidates` gives their texel indices.
* **target side**: every texel gets a vector; beyond the image edge the window is mirrored
  (numpy's ``"symmetric"``: the edge texel is repeated once, ``... 1 0 | 0 1 ...``), which keeps
  the local statistics of the border instead of inventing a flat region.
"""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError

TEXEL_CHANNELS = 14


def texel_features(images, surface, ws: float, wc: float) -> np.ndarray:
    """``C_0`` for every texel: (H, W, 14) float32 from four (H, W, 3) images and (H, W, 2) descriptors."""
    if len(images) != 4:
        raise BTFValueError(f"{len(images)} images; expected four")
    parts = [ws * np.asarray(surface, np.float32)] + [wc * np.asarray(im, np.float32) for im in images]
    return np.concatenate(parts, axis=-1).astype(np.float32, copy=False)


def window_size(R: int) -> int:
    return (2 * R + 1) ** 2


def dimension(R: int) -> int:
    """Length of ``C_R``: 14 for R = 0, 126 for R = 1."""
    return TEXEL_CHANNELS * window_size(R)


def stack_windows(padded: np.ndarray, R: int) -> np.ndarray:
    """(h, w, C) windows of ``padded`` (h + 2R, w + 2R, C) -> (h * w, C (2R+1)^2) float32, in the order of
    eq. 13 (window rows top to bottom, each left to right, the C values of each texel together)."""
    if R == 0:
        return np.ascontiguousarray(padded.reshape(-1, padded.shape[-1]), dtype=np.float32)
    k = 2 * R + 1
    win = np.lib.stride_tricks.sliding_window_view(padded, (k, k), axis=(0, 1))  # (h, w, C, k, k)
    h, w, c = win.shape[:3]
    return np.ascontiguousarray(win.transpose(0, 1, 3, 4, 2), dtype=np.float32).reshape(h * w, c * k * k)


def sample_candidates(width: int, height: int, R: int) -> np.ndarray:
    """Texel indices (row-major in the sample) of the texels whose full window lies inside it."""
    if width - 2 * R < 1 or height - 2 * R < 1:
        raise BTFValueError(f"R = {R} needs a {2 * R + 1} x {2 * R + 1} window, but the sample is {width} x {height} "
                            f"texels: no sample texel has a full window; expected R <= {(min(width, height) - 1) // 2}")
    yy, xx = np.mgrid[R:height - R, R:width - R]
    return (yy * width + xx).reshape(-1)


def sample_vectors(features: np.ndarray, R: int) -> np.ndarray:
    """``C^B_R`` of the sample's candidate texels (in :func:`sample_candidates` order): (n, 14 (2R+1)^2)."""
    h, w = features.shape[:2]
    sample_candidates(w, h, R)  # validates
    return stack_windows(features, R)


def target_vectors(features: np.ndarray, R: int, y0: int = 0, y1: int | None = None, *, halo=None) -> np.ndarray:
    """``C^S_R`` of target rows ``y0 .. y1 - 1``: ((y1 - y0) w, 14 (2R+1)^2), windows mirrored at the edges.

    ``features`` holds the whole target (H, W, 14), or, with ``halo=(top, H)``, only the rows
    ``top .. top + features.shape[0] - 1`` of a target of height H; they must cover the rows the
    windows reach that lie inside the image.
    """
    top, H = (0, features.shape[0]) if halo is None else halo
    y1 = H if y1 is None else y1
    rows = _mirror(np.arange(y0 - R, y1 + R), H) - top
    if rows.min() < 0 or rows.max() >= features.shape[0]:
        raise BTFValueError(f"target_vectors: rows {y0 - R}..{y1 + R - 1} not covered by the band given")
    band = features[rows]
    if R:
        band = np.pad(band, ((0, 0), (R, R), (0, 0)), mode="symmetric")
    return stack_windows(band, R)


def _mirror(idx: np.ndarray, n: int) -> np.ndarray:
    """numpy 'symmetric' index mirroring: -1 -> 0, -2 -> 1, n -> n - 1, ..."""
    period = 2 * n
    i = np.mod(idx, period)
    return np.where(i < n, i, period - 1 - i)
