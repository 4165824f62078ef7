"""Find the measured sample in the prepared scans (beyond the paper).

The measured patch is usually cut from, or lies on, the scanned piece. Where it does, the scans hold
the same material as the sample texel for texel, which the calibration (:mod:`.calibrate`) and the
automatic parameters (:mod:`.autoparams`) use. The region is found by correlating the four decoded
BTF images (top view, the lights matched to the scanner's lamp) with the four scans:

* each image is reduced to linear luminance and high-passed (minus a Gaussian of ``highpass``
  texels), so that slow shading and colour differences between the dome and the scanner do not
  count, only the structure;
* the zero-mean normalised cross-correlation (NCC) of each BTF image with its scan is computed for
  every placement of the sample fully inside the scans (by FFT, with box sums for the local norms),
  and the four maps are averaged;
* the best placement is refined to sub-texel precision by a quadratic fit to the 3 x 3 scores
  around the peak, and then to an **affine** map (OpenCV's ECC on the mean of the four high-passed
  images): the patch lies on the scanner at a small angle, and a flatbed's axes are not equally
  scaled, so a translation leaves texels of error across the sample (1.3 degrees turn 3 texels
  over 128 on the synthetic data);
* the confidence figures are the NCC of the four images warped by the affine map (1 = identical up
  to gain and offset), the translation peak, the best translation score elsewhere (outside a
  neighbourhood of half the sample's size) and the margin between those two. The region counts as
  found when the warped score reaches ``min_score`` and the translation peak beats the best
  elsewhere by ``min_margin``; a separate piece of the same material gives a peak that does not
  stand out (margins of about 0.01 on the synthetic families, against 0.24 to 0.74 where the patch
  is there), and callers fall back to the paper's behaviour.

Large scan sets are searched on a block-averaged copy first (at most ``coarse_size`` texels a side)
and refined at full resolution in a window around the coarse peak, so the scans are read in bands
and never held whole.

Only translations are searched exhaustively: the prepared scans are in the BTF's texel frame up to
the patch's placement (scan 0's image frame at the BTF's pitch, which
:func:`~btf_core.extrapolate.engine.check_compatible` requires), so the affine refinement starts
close to the answer; turns beyond about 8 degrees are not searched for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, signal

from ..errors import BTFCancelled, BTFValueError
from ..prepare.colour_fit import LUMA_709

HIGHPASS_TEXELS = 8.0
MIN_SCORE = 0.5
MIN_MARGIN = 0.15
COARSE_SIZE = 1024


@dataclass
class Location:
    """Where the sample lies in the scans.

    found : whether the region counts as found (see the module docstring).
    matrix : (2, 3) affine map from sample texel coordinates (column i, row j; texel centres at
        integers) to target texel coordinates (x, y): ``[x, y] = matrix @ [i, j, 1]``. None when not
        found. ``matrix[:, 2]`` is where the sample texel (0, 0) lies.
    score : mean over the four images of the NCC of the sample's image with the scan warped onto the
        sample's grid by ``matrix`` (-1 .. 1); the translation's score where the refinement failed.
    peak : the translation search's best mean NCC; second : its best outside a neighbourhood of the
        peak (the next candidate region).
    per_image : (4,) NCC of each image at ``matrix``.
    size : (width, height) of the sample in texels.
    reason : why it was not found (empty when found).
    """

    found: bool
    matrix: np.ndarray | None
    score: float
    peak: float
    second: float
    per_image: list
    size: tuple
    reason: str = ""
    details: dict = field(default_factory=dict)

    @property
    def margin(self) -> float:
        return float(self.peak - self.second)

    @property
    def origin(self) -> tuple[float, float] | None:
        """(x, y) target position of the sample texel (0, 0), or None."""
        return None if self.matrix is None else (float(self.matrix[0, 2]), float(self.matrix[1, 2]))

    def to_target(self, i, j) -> tuple[np.ndarray, np.ndarray]:
        """Target coordinates (x, y) of sample texel coordinates (i, j) (arrays of any shape)."""
        m = self.matrix
        i, j = np.asarray(i, np.float64), np.asarray(j, np.float64)
        return m[0, 0] * i + m[0, 1] * j + m[0, 2], m[1, 0] * i + m[1, 1] * j + m[1, 2]

    def to_sample(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Sample texel coordinates (i, j) of target coordinates (x, y)."""
        A = np.linalg.inv(self.matrix[:, :2])
        x, y = np.asarray(x, np.float64) - self.matrix[0, 2], np.asarray(y, np.float64) - self.matrix[1, 2]
        return A[0, 0] * x + A[0, 1] * y, A[1, 0] * x + A[1, 1] * y

    def to_json(self) -> dict:
        m = self.matrix
        out = {"found": self.found, "matrix": None if m is None else np.round(m, 6).tolist(),
               "matrix_meaning": "sample texel (i, j, 1) -> target texel (x, y); texel centres at integers",
               "score": round(self.score, 4), "translation_peak": round(self.peak, 4),
               "second": round(self.second, 4), "margin": round(self.margin, 4),
               "per_image": [round(v, 4) for v in self.per_image], "sample_size": list(self.size),
               "score_meaning": "NCC of the high-passed luminance of the BTF images and the scans (mean of four)",
               "reason": self.reason, **self.details}
        if m is not None:
            out["rotation_deg"] = round(float(np.degrees(np.arctan2(m[1, 0], m[0, 0]))), 4)
            out["scale"] = [round(float(np.hypot(m[0, 0], m[1, 0])), 5), round(float(np.hypot(m[0, 1], m[1, 1])), 5)]
        return out


def luminance(image) -> np.ndarray:
    """Linear Rec. 709 luminance (H, W) float32 of an (H, W, 3) linear RGB image."""
    return (np.asarray(image, np.float32)[..., :3] @ np.asarray(LUMA_709, np.float32)).astype(np.float32)


def highpass(image, sigma: float = HIGHPASS_TEXELS) -> np.ndarray:
    """``image - gaussian(image, sigma)`` (float64), edges reflected."""
    im = np.asarray(image, np.float64)
    return im - ndimage.gaussian_filter(im, sigma, mode="reflect") if sigma > 0 else im


def ncc_map(image, template) -> np.ndarray:
    """Zero-mean normalised cross-correlation of ``template`` (h, w) at every placement fully inside
    ``image`` (H, W): (H - h + 1, W - w + 1) float64, entry (y, x) for the template's top-left texel at
    (x, y). Flat windows score 0."""
    im = np.asarray(image, np.float64)
    t = np.asarray(template, np.float64)
    h, w = t.shape
    if im.shape[0] < h or im.shape[1] < w:
        raise BTFValueError(f"template {w} x {h} larger than the image {im.shape[1]} x {im.shape[0]}")
    t = t - t.mean()
    tn = np.sqrt(np.sum(t * t))
    num = signal.fftconvolve(im, t[::-1, ::-1], mode="valid")
    n = h * w
    s1 = _box_sum(im, h, w)
    s2 = _box_sum(im * im, h, w)
    var = np.maximum(s2 - s1 * s1 / n, 0.0)
    den = np.sqrt(var) * tn
    ok = den > 1e-12 * max(1.0, float(den.max(initial=0.0)))
    out = np.zeros_like(num)
    out[ok] = num[ok] / den[ok]
    return np.clip(out, -1.0, 1.0)


def _box_sum(a: np.ndarray, h: int, w: int) -> np.ndarray:
    c = np.pad(np.cumsum(np.cumsum(a, axis=0), axis=1), ((1, 0), (1, 0)))
    return c[h:, w:] - c[:-h, w:] - c[h:, :-w] + c[:-h, :-w]


def subtexel_peak(score: np.ndarray, y: int, x: int) -> tuple[float, float]:
    """Sub-texel (x, y) of the maximum near integer peak (y, x) of ``score``: a separable quadratic
    fit through the peak and its neighbours (clamped to half a texel; at the map's edge the integer
    position)."""
    def vertex(a, b, c):
        d = a - 2.0 * b + c
        return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))

    H, W = score.shape
    dx = vertex(score[y, x - 1], score[y, x], score[y, x + 1]) if 0 < x < W - 1 else 0.0
    dy = vertex(score[y - 1, x], score[y, x], score[y + 1, x]) if 0 < y < H - 1 else 0.0
    return x + dx, y + dy


def _scan_luminance(scans, factor: int, *, cancel=None, band_texels: int = 1 << 18) -> list:
    """Four luminance images of the scan set, block-averaged by ``factor``, read in bands."""
    H, W = scans.shape
    Hc, Wc = H // factor, W // factor
    out = [np.empty((Hc, Wc), np.float32) for _ in range(4)]
    band = max(factor, (band_texels // max(W, 1)) // factor * factor)
    for y0 in range(0, Hc * factor, band):
        if cancel is not None and cancel():
            raise BTFCancelled("locating the sample cancelled")
        y1 = min(Hc * factor, y0 + band)
        for k, im in enumerate(scans.rows(y0, y1)):
            lum = luminance(im)[:, :Wc * factor]
            out[k][y0 // factor:y1 // factor] = lum.reshape((y1 - y0) // factor, factor, Wc, factor).mean(axis=(1, 3))
    return out


def _mean_ncc(images, templates) -> tuple[np.ndarray, list]:
    maps = [ncc_map(im, t) for im, t in zip(images, templates)]
    return np.mean(maps, axis=0), maps


def locate_sample(btf_images, scans, *, highpass_texels: float = HIGHPASS_TEXELS, min_score: float = MIN_SCORE,
                  min_margin: float = MIN_MARGIN, coarse_size: int = COARSE_SIZE, progress=None,
                  cancel=None) -> Location:
    """Locate the sample's four images in the scan set.

    Parameters
    ----------
    btf_images : four (h, w, 3) linear images of the sample, in scan order (the engine's
        :func:`~btf_core.extrapolate.matching.btf_images`).
    scans : a ScanSet or an opened scan set (``shape``, ``rows(y0, y1)``), at the BTF's pitch.
    highpass_texels : sigma (texels) of the Gaussian subtracted before correlating.
    min_score, min_margin : thresholds of "found" (mean NCC at the peak; peak minus the best elsewhere).
    coarse_size : scan sets larger than this (texels a side) are searched coarse to fine.
    progress : optional ``progress(done, total)``; cancel : optional callable returning True to stop.

    Returns
    -------
    :class:`Location`.
    """
    if len(btf_images) != 4:
        raise BTFValueError(f"{len(btf_images)} BTF images; expected four")
    h, w = np.shape(btf_images[0])[:2]
    H, W = scans.shape
    tick = _ticker(progress, cancel, 4)
    if h > H or w > W:
        return Location(False, None, 0.0, 0.0, 0.0, [0.0] * 4, (w, h),
                        f"the sample ({w} x {h} texels) is larger than the scans ({W} x {H})")
    templates = [highpass(luminance(b), highpass_texels) for b in btf_images]
    factor = max(1, int(np.ceil(max(H, W) / coarse_size)))
    details = {"coarse_factor": factor, "highpass_texels": highpass_texels}
    if factor > 1 and min(h, w) // factor >= 8:
        coarse = [highpass(im, highpass_texels / factor) for im in _scan_luminance(scans, factor, cancel=cancel)]
        tick(1)
        small = [_block_mean(highpass(luminance(b), highpass_texels), factor) for b in btf_images]
        cmap, _ = _mean_ncc(coarse, small)
        cy, cx = np.unravel_index(int(np.argmax(cmap)), cmap.shape)
        # full resolution in a window of +-2 coarse blocks (plus the template) around the coarse peak
        x0, y0 = max(0, (cx - 2) * factor), max(0, (cy - 2) * factor)
        x1, y1 = min(W, (cx + 3) * factor + w), min(H, (cy + 3) * factor + h)
        tick(1)
        # the high-pass needs context beyond the window: read a margin and cut it off afterwards
        m = int(np.ceil(3 * highpass_texels))
        ry0, ry1, rx0, rx1 = max(0, y0 - m), min(H, y1 + m), max(0, x0 - m), min(W, x1 + m)
        win = [highpass(luminance(im[:, rx0:rx1]), highpass_texels)[y0 - ry0:y1 - ry0, x0 - rx0:x1 - rx0]
               for im in scans.rows(ry0, ry1)]
        fmap, maps = _mean_ncc(win, templates)
        offset = (x0, y0)
        # the runner-up region comes from the coarse map (the fine map covers only the window)
        second = _second_peak(cmap, cy, cx, max(1, min(h, w) // (2 * factor)))
        details["coarse_peak"] = [int(cx * factor), int(cy * factor)]
    else:
        full = [highpass(luminance(im), highpass_texels) for im in scans.rows(0, H)]
        tick(2)
        fmap, maps = _mean_ncc(full, templates)
        offset = (0, 0)
        second = None
    tick(1)
    py, px = np.unravel_index(int(np.argmax(fmap)), fmap.shape)
    peak = float(fmap[py, px])
    if second is None:
        second = _second_peak(fmap, py, px, max(1, min(h, w) // 2))
    sx, sy = subtexel_peak(fmap, py, px)
    x, y = offset[0] + sx, offset[1] + sy
    details["translation"] = [round(float(x), 4), round(float(y), 4)]
    matrix = np.array([[1.0, 0.0, x], [0.0, 1.0, y]])
    matrix, score, per, how = _refine_affine(btf_images, scans, matrix, highpass_texels)
    details["refinement"] = how
    tick(1)
    reasons = []
    if score < min_score:
        reasons.append(f"correlation {score:.3f} < {min_score:g}")
    if peak - second < min_margin:
        reasons.append(f"peak {peak:.3f} does not stand out from the best elsewhere ({second:.3f}; margin "
                       f"{peak - second:.3f} < {min_margin:g})")
    found = not reasons
    if not found:
        details["best_matrix"] = np.round(matrix, 6).tolist()
    return Location(found, matrix if found else None, score, peak, float(second), per, (w, h),
                    "; ".join(reasons) + ("; a separate piece, or not on the scanned one" if reasons else ""),
                    details)


def _mean_feature(images, sigma) -> np.ndarray:
    """Mean of the four high-passed luminance images: the lamp's shading largely cancels in it."""
    return np.mean([highpass(luminance(im), sigma) for im in images], axis=0).astype(np.float32)


def warp_to_sample(image, matrix, size, *, x0: int = 0, y0: int = 0, order: int = 1) -> np.ndarray:
    """``image`` (rows from ``y0``, columns from ``x0`` of the target) resampled at the target positions
    of the sample's texels, ``matrix @ [i, j, 1]``: (h, w, ...) float32 (bilinear; edges clamped)."""
    w, h = size
    jj, ii = np.mgrid[0:h, 0:w].astype(np.float64)
    xs = matrix[0, 0] * ii + matrix[0, 1] * jj + matrix[0, 2] - x0
    ys = matrix[1, 0] * ii + matrix[1, 1] * jj + matrix[1, 2] - y0
    im = np.asarray(image, np.float32)
    if im.ndim == 2:
        return ndimage.map_coordinates(im, [ys, xs], order=order, mode="nearest").astype(np.float32)
    return np.stack([ndimage.map_coordinates(im[..., c], [ys, xs], order=order, mode="nearest")
                     for c in range(im.shape[-1])], axis=-1).astype(np.float32)


def _refine_affine(btf_images, scans, matrix, sigma):
    """ECC (affine) from the translation estimate, on the mean high-passed feature; returns the
    matrix, the mean NCC of the four images warped by it, the per-image NCC and what was done."""
    import cv2
    h, w = np.shape(btf_images[0])[:2]
    H, W = scans.shape
    margin = int(np.ceil(0.08 * max(h, w) + 3 * sigma + 4))  # an 8 % turn or scale, and the high-pass
    x0, y0 = max(0, int(np.floor(matrix[0, 2])) - margin), max(0, int(np.floor(matrix[1, 2])) - margin)
    x1, y1 = min(W, int(np.ceil(matrix[0, 2])) + w + margin), min(H, int(np.ceil(matrix[1, 2])) + h + margin)
    win = [im[:, x0:x1] for im in scans.rows(y0, y1)]
    tmpl = _mean_feature(btf_images, sigma)
    feat = _mean_feature(win, sigma)
    m0 = matrix.copy()
    m0[:, 2] -= (x0, y0)
    how = "ecc affine"
    try:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
        _, m = cv2.findTransformECC(tmpl, feat, m0.astype(np.float32), cv2.MOTION_AFFINE, crit, None, 1)
        m = m.astype(np.float64)
        lin = m[:, :2]
        # a turn beyond 8 degrees or a scale beyond 8 % is ECC sliding off, not the patch
        if not (np.all(np.isfinite(m)) and np.allclose(lin, np.eye(2), atol=0.15)
                and np.hypot(*(m[:, 2] - m0[:, 2])) < margin):
            m, how = m0, "translation only (the affine refinement went astray)"
    except cv2.error:
        m, how = m0, "translation only (the affine refinement did not converge)"
    per = []
    for b, im in zip(btf_images, win):
        a = highpass(luminance(b), sigma).ravel()
        c = highpass(warp_to_sample(luminance(im), m, (w, h)), sigma).ravel()
        per.append(float(np.corrcoef(a, c)[0, 1]))
    m = m.copy()
    m[:, 2] += (x0, y0)
    return m, float(np.mean(per)), per, how


def _block_mean(a: np.ndarray, f: int) -> np.ndarray:
    h, w = a.shape[0] // f, a.shape[1] // f
    return a[:h * f, :w * f].reshape(h, f, w, f).mean(axis=(1, 3))


def _second_peak(score: np.ndarray, y: int, x: int, radius: int) -> float:
    m = score.copy()
    m[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1] = -np.inf
    return float(m.max()) if np.isfinite(m).any() else -1.0


def _ticker(progress, cancel, total):
    done = [0]

    def tick(n):
        if cancel is not None and cancel():
            raise BTFCancelled("locating the sample cancelled")
        done[0] += n
        if progress is not None:
            progress(min(done[0], total), total)
    return tick
