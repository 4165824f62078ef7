"""The error measures that the evaluation, the automatic parameters and the fit share.

ABRDF values are compared in log space, ``log(max(v, 0) + eps)``, so that dark (light, view) pairs
count as much as bright ones; ``eps`` (1/sr, the ABRDF's units) keeps a black value finite.

Images (``btf evaluate``'s top views and cylinder renderings) are also compared by their fine
contrast, :func:`highpass_std` (a copy that averages texels scores a low error but flattens the
texture, which the error rewards), and by :func:`ms_ssim`, which penalises blur and lost contrast.

Example
-------
>>> import numpy as np
>>> round(log_rmse(np.array([0.5, 1.0]), np.array([0.5, 1.0])), 6)
0.0
>>> bool(log_rmse(np.array([0.1]), np.array([0.2])) > 0.6)
True
"""

from __future__ import annotations

import numpy as np

#: the log offset of every log error in the tool (1/sr)
LOG_EPS = 0.01


def log_abrdf(values, eps: float = LOG_EPS) -> np.ndarray:
    """``log(max(values, 0) + eps)``, float64, any shape."""
    return np.log(np.maximum(np.asarray(values, np.float64), 0.0) + eps)


def log_error(values, truth, eps: float = LOG_EPS) -> np.ndarray:
    """Per-value log error of ``values`` against ``truth`` (same shapes)."""
    return log_abrdf(values, eps) - log_abrdf(truth, eps)


def log_rmse(values, truth, eps: float = LOG_EPS) -> float:
    """Root mean square of :func:`log_error` over all values."""
    return float(np.sqrt(np.mean(log_error(values, truth, eps) ** 2)))


# ---- image measures: texture contrast and multi-scale SSIM ---------------------------------------

#: Rec. 709 / sRGB primaries: linear RGB -> relative luminance Y
LUMA_709 = (0.2126, 0.7152, 0.0722)

#: MS-SSIM's exponents of the five scales, finest first (Wang, Simoncelli & Bovik 2003, table 1)
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)

# SSIM's Gaussian window (Wang et al. 2004): sigma 1.5 px, 11 taps (radius int(3.5 * 1.5 + 0.5) = 5),
# the constants K1, K2; the same as skimage's structural_similarity(gaussian_weights=True).
_SSIM_SIGMA, _SSIM_TRUNCATE, _SSIM_K1, _SSIM_K2 = 1.5, 3.5, 0.01, 0.03
_SSIM_WIN = 2 * int(_SSIM_TRUNCATE * _SSIM_SIGMA + 0.5) + 1


def luminance(rgb) -> np.ndarray:
    """Relative luminance (...,) float64 of linear RGB values (..., 3) (Rec. 709 weights)."""
    return np.asarray(rgb, np.float64)[..., :3] @ np.asarray(LUMA_709)


def highpass(image, sigma: float, mask=None) -> np.ndarray:
    """``image - gaussian(image, sigma)`` over the last two axes (..., H, W) float64; sigma in pixels.

    The blur reflects at the edges; with ``mask`` (H, W) bool it is a normalised convolution
    (``G * (I M) / G * M``), so pixels outside the mask (a background) do not bleed into it.
    """
    from scipy import ndimage
    im = np.asarray(image, np.float64)
    s = (0,) * (im.ndim - 2) + (float(sigma),) * 2  # no blur across stacked images
    if mask is None:
        return im - ndimage.gaussian_filter(im, s, mode="reflect")
    m = np.asarray(mask, np.float64)
    if m.shape != im.shape[-2:]:
        raise ValueError(f"highpass: mask of shape {m.shape}; expected {im.shape[-2:]}")
    num = ndimage.gaussian_filter(im * m, s, mode="reflect")
    den = ndimage.gaussian_filter(np.broadcast_to(m, im.shape), s, mode="reflect")
    return im - num / np.maximum(den, 1e-12)


def highpass_std(image, sigma: float, mask=None) -> np.ndarray:
    """Standard deviation of :func:`highpass` over the image (within ``mask`` when given): the
    texture's fine contrast, in the image's units. ``image`` (..., H, W) -> (...,) float64."""
    hp = highpass(image, sigma, mask)
    if mask is None:
        return hp.reshape(*hp.shape[:-2], -1).std(axis=-1)
    return hp[..., np.asarray(mask, bool)].std(axis=-1)


def _ssim_terms(x: np.ndarray, y: np.ndarray, data_range: float) -> tuple[float, float]:
    """Mean SSIM and mean contrast-structure term ``(2 s_xy + C2) / (s_x^2 + s_y^2 + C2)`` of two
    (H, W) images, over the pixels at least the window's radius from the edges."""
    from scipy import ndimage

    def g(a):
        return ndimage.gaussian_filter(a, _SSIM_SIGMA, mode="reflect", truncate=_SSIM_TRUNCATE)

    ux, uy = g(x), g(y)
    vx, vy, vxy = g(x * x) - ux * ux, g(y * y) - uy * uy, g(x * y) - ux * uy
    c1, c2 = (_SSIM_K1 * data_range) ** 2, (_SSIM_K2 * data_range) ** 2
    cs = (2 * vxy + c2) / (vx + vy + c2)
    ssim = (2 * ux * uy + c1) / (ux * ux + uy * uy + c1) * cs
    p = (_SSIM_WIN - 1) // 2
    inner = (slice(p, -p or None), slice(p, -p or None))
    return float(ssim[inner].mean()), float(cs[inner].mean())


def ms_ssim(image, reference, *, data_range: float = 1.0, weights=MS_SSIM_WEIGHTS) -> float:
    """Multi-scale SSIM (Wang, Simoncelli & Bovik, "Multiscale structural similarity for image quality
    assessment", Asilomar 2003) of two (H, W) or (H, W, C) images; 1 for identical images.

    At each of ``len(weights)`` scales the images are compared, then averaged over 2 x 2 pixels and
    halved (as the authors' reference code does); the contrast-structure terms of all scales and the
    luminance term of the coarsest are combined as ``prod cs_j ** w_j * ssim_M ** w_M``, so a blur or
    a loss of contrast at any scale lowers it. Each scale's terms are those of SSIM (Wang et al.
    2004: Gaussian window of sigma 1.5 px, K1 = 0.01, K2 = 0.03), the same as scikit-image's
    ``structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``, which
    one scale reproduces. Scales whose image would be smaller than the 11-pixel window are left
    out and the remaining weights renormalised to sum 1; negative terms (anti-correlation) count as
    0. Colour images: the mean over channels, as scikit-image's SSIM does.

    >>> import numpy as np
    >>> x = np.random.default_rng(0).random((64, 64))
    >>> ms_ssim(x, x)
    1.0
    >>> bool(ms_ssim(0.5 + 0.5 * (x - 0.5), x) < 1.0)  # half the contrast
    True
    """
    a, b = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ValueError(f"ms_ssim: images of shapes {a.shape} and {b.shape}; expected equal (H, W) or (H, W, C)")
    if a.ndim == 3:
        return float(np.mean([ms_ssim(a[..., c], b[..., c], data_range=data_range, weights=weights)
                              for c in range(a.shape[2])]))
    n = 0
    while n < len(weights) and min(a.shape) // 2 ** n >= _SSIM_WIN:
        n += 1
    if n == 0:
        raise ValueError(f"ms_ssim: images of {a.shape[1]} x {a.shape[0]} px; expected at least "
                         f"{_SSIM_WIN} x {_SSIM_WIN}")
    w = np.asarray(weights[:n], np.float64)
    if n < len(weights):
        w = w / w.sum()
    out = 1.0
    for j in range(n):
        ssim, cs = _ssim_terms(a, b, data_range)
        out *= max(ssim if j == n - 1 else cs, 0.0) ** w[j]
        if j < n - 1:
            h, wd = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
            a = a[:h, :wd].reshape(h // 2, 2, wd // 2, 2).mean(axis=(1, 3))
            b = b[:h, :wd].reshape(h // 2, 2, wd // 2, 2).mean(axis=(1, 3))
    return float(out)
