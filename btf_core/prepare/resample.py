"""Anti-aliased resampling of scans: to the BTF's texel pitch, and through affine maps (registration).

Conventions
-----------
* Pixel ``(x, y)`` = (column, row). In *pixel-centre coordinates* (those of scipy.ndimage, OpenCV
  and :mod:`btf_core.synth.scanner`) pixel ``(x, y)`` has its centre at ``(x, y)``; it covers
  ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``.
* In millimetres, measured from the image's top-left *pixel edge*, pixel ``j`` of a scan at ``dpi``
  has its centre at ``(j + 0.5) * 25.4 / dpi``; texel ``i`` of pitch ``p`` has its centre at
  ``origin + (i + 0.5) * p``. Hence texel ``i`` samples the scan at pixel-centre coordinate
  ``origin_px + (i + 0.5) * s - 0.5`` with ``s = p * dpi / 25.4`` scan pixels per texel.

Filter
------
Every output sample is the input's linear interpolation (a triangle kernel: exact for linear ramps,
never overshoots) smoothed by a Gaussian of standard deviation ``antialias * sqrt(s**2 - 1)`` input
pixels when the output samples more coarsely (``s > 1``; ``-1``: the input's own pixel already
averages over one pixel). With the default ``antialias = 0.5`` and ``s = 4`` the response is 0.3 at
the output's Nyquist frequency and below 0.01 from the output's sampling frequency up, so detail
finer than a texel does not alias into the texels. All weights are positive and sum to one, so
constants are kept, ramps are reproduced away from the border, the mean is kept and no value leaves
the input's range. Near the border the kernel is cut off and renormalised.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage, sparse
from scipy.special import ndtr

from ..errors import BTFValueError

MM_PER_INCH = 25.4

#: Gaussian prefilter sigma per unit of ``sqrt(scale**2 - 1)`` (input pixels).
ANTIALIAS = 0.5


def _float_image(image, who):
    a = np.asarray(image)
    if a.dtype.kind not in "uif" or a.dtype.kind == "b":
        raise BTFValueError(f"{who}: pixel type {a.dtype}; expected a numeric image")
    if a.ndim not in (2, 3) or min(a.shape[:2]) < 1:
        raise BTFValueError(f"{who}: image of shape {a.shape}; expected (H, W) or (H, W, C)")
    dt = np.float32 if a.dtype == np.float32 or a.dtype == np.float16 else np.float64
    return a.astype(dt, copy=False), dt


def _check_antialias(antialias, who):
    try:
        f = float(antialias)
    except (TypeError, ValueError):
        f = float("nan")
    if not (math.isfinite(f) and f >= 0):
        raise BTFValueError(f"{who}: antialias = {antialias!r}; expected a finite number >= 0")
    return f


def prefilter_sigma(scale, antialias: float = ANTIALIAS) -> float:
    """Standard deviation (input pixels) of the Gaussian prefilter for ``scale`` input pixels per
    output pixel: ``antialias * sqrt(scale**2 - 1)``, 0 when not shrinking.

    Examples
    --------
    >>> round(prefilter_sigma(4.0), 3), prefilter_sigma(0.5)
    (1.936, 0.0)
    """
    s = float(scale)
    return float(antialias) * math.sqrt(s * s - 1.0) if s > 1.0 else 0.0


def _kernel(u, sigma):
    """Triangle (linear interpolation) convolved with a Gaussian of ``sigma``, at offsets ``u``."""
    if sigma <= 0:
        return np.maximum(1.0 - np.abs(u), 0.0)

    # tri = second difference of the ramp max(t, 0); the ramp smoothed by the Gaussian is
    # u Phi(u / sigma) + sigma phi(u / sigma), so the whole kernel is exact in closed form.
    def ramp(t):
        z = t / sigma
        return t * ndtr(z) + sigma * np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)

    return np.maximum(ramp(u + 1.0) - 2.0 * ramp(u) + ramp(u - 1.0), 0.0)


def _weights(centres, n_in, sigma, dtype):
    """Sparse (len(centres), n_in) matrix sampling a line of ``n_in`` pixels at ``centres``
    (pixel-centre coordinates) with :func:`_kernel`, rows renormalised."""
    c = np.asarray(centres, dtype=np.float64)
    radius = 1.0 + 6.0 * sigma  # the Gaussian's tail beyond 6 sigma is 2e-9
    ntap = int(math.ceil(2 * radius)) + 2
    k = np.floor(c - radius).astype(np.int64)[:, None] + np.arange(ntap)[None, :]
    w = _kernel(c[:, None] - k, sigma)
    w[(k < 0) | (k >= n_in)] = 0.0
    total = w.sum(axis=1, keepdims=True)
    w = w / np.where(total > 0, total, 1.0)
    rows = np.repeat(np.arange(c.size), ntap)
    keep = w.ravel() > 0
    return sparse.csr_matrix((w.ravel()[keep].astype(dtype), (rows[keep], k.ravel()[keep])),
                             shape=(c.size, n_in))


def _apply_separable(a, wy, wx):
    """``wy @ a @ wx.T`` on each channel of (H, W[, C])."""
    h, w = a.shape[:2]
    ch = a.shape[2:]
    c = int(np.prod(ch)) if ch else 1
    t = wy @ a.reshape(h, w * c)                                      # (oh, W*C)
    oh = t.shape[0]
    t = np.ascontiguousarray(t.reshape(oh, w, c).transpose(1, 0, 2)).reshape(w, oh * c)
    t = wx @ t                                                        # (ow, oh*C)
    ow = t.shape[0]
    return np.ascontiguousarray(t.reshape(ow, oh, c).transpose(1, 0, 2)).reshape((oh, ow) + ch)


def texel_centres_px(n, dpi, pitch_mm, origin_px=0.0) -> np.ndarray:
    """Pixel-centre coordinates in the scan of the centres of texels ``0 ... n-1`` along one axis.

    Parameters
    ----------
    n : int
        Number of texels.
    dpi : float
        Scan resolution, pixels per inch.
    pitch_mm : float
        Texel pitch, mm.
    origin_px : float
        Position of the texel grid's first edge, in scan pixels from the scan's first pixel edge.

    Examples
    --------
    >>> texel_centres_px(3, 254.0, 0.4).round(9).tolist()      # 10 px/mm: 4 px per texel
    [1.5, 5.5, 9.5]
    """
    s = float(pitch_mm) * float(dpi) / MM_PER_INCH
    return float(origin_px) + (np.arange(int(n)) + 0.5) * s - 0.5


def resample_to_pitch(image, dpi, pitch_mm, *, out_shape=None, origin_px=(0.0, 0.0),
                      antialias: float = ANTIALIAS) -> np.ndarray:
    """Resample a scan at ``dpi`` onto a texel grid of pitch ``pitch_mm``, anti-aliased.

    Texel ``(i, j)`` (row, column) has its centre at ``(origin_x + (j + 0.5) s, origin_y + (i + 0.5) s)``
    scan pixels from the scan's top-left pixel *edge*, ``s = pitch_mm * dpi / 25.4`` (equivalently
    ``(j + 0.5) * pitch_mm`` mm from the grid's edge, while scan pixel ``j`` is centred at
    ``(j + 0.5) * 25.4 / dpi`` mm). Downsampling (``s > 1``) prefilters with a Gaussian of
    ``antialias * sqrt(s**2 - 1)`` pixels on top of linear interpolation; upsampling interpolates
    linearly. Separable, exact weights in closed form (see the module's notes).

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        The scan. float32 stays float32; other types give float64.
    dpi : float
        Scan resolution, pixels per inch (> 0).
    pitch_mm : float
        Texel pitch, mm (> 0).
    out_shape : (rows, cols), optional
        Texel grid size. Default: every whole texel that fits in the scan from ``origin_px``,
        ``floor((W - origin_x) / s)`` columns and ``floor((H - origin_y) / s)`` rows.
    origin_px : (x, y)
        Top-left corner of the texel grid, scan pixels right of and below the scan's top-left
        pixel edge (may be fractional).
    antialias : float
        Prefilter strength; 0 turns the prefilter off (plain linear interpolation, aliasing).

    Returns
    -------
    (rows, cols) or (rows, cols, C) ndarray

    Raises
    ------
    BTFValueError
        For non-positive dpi or pitch, or when a texel centre falls outside the scan.

    Examples
    --------
    >>> scan = np.arange(16.0).reshape(4, 4)     # 254 dpi = 10 px/mm; 0.2 mm texels = 2 x 2 pixels
    >>> resample_to_pitch(scan, 254.0, 0.2, antialias=0).round(9).tolist()   # at pixels 0.5, 2.5
    [[2.5, 4.5], [10.5, 12.5]]
    >>> resample_to_pitch(np.ones((1200, 1600, 3), np.float32), 600.0, 0.5).shape   # 11.8 px per texel
    (101, 135, 3)
    """
    who = "resample_to_pitch"
    a, dt = _float_image(image, who)
    try:
        dpi_f, pitch_f = float(dpi), float(pitch_mm)
    except (TypeError, ValueError):
        raise BTFValueError(f"{who}: dpi = {dpi!r}, pitch_mm = {pitch_mm!r}; expected positive numbers") from None
    if not (math.isfinite(dpi_f) and dpi_f > 0 and math.isfinite(pitch_f) and pitch_f > 0):
        raise BTFValueError(f"{who}: dpi = {dpi!r}, pitch_mm = {pitch_mm!r}; expected positive finite numbers")
    aa = _check_antialias(antialias, who)
    try:
        ox, oy = (float(v) for v in origin_px)
    except (TypeError, ValueError):
        raise BTFValueError(f"{who}: origin_px = {origin_px!r}; expected (x, y) in pixels") from None
    if not (math.isfinite(ox) and math.isfinite(oy)):
        raise BTFValueError(f"{who}: origin_px = {origin_px!r}; expected finite (x, y)")
    h, w = a.shape[:2]
    s = pitch_f * dpi_f / MM_PER_INCH
    if out_shape is None:
        out_shape = (int(math.floor((h - oy) / s + 1e-9)), int(math.floor((w - ox) / s + 1e-9)))
    try:
        oh, ow = (int(v) for v in out_shape)
    except (TypeError, ValueError):
        raise BTFValueError(f"{who}: out_shape = {out_shape!r}; expected (rows, cols)") from None
    if oh < 1 or ow < 1:
        raise BTFValueError(f"{who}: {w} x {h} pixels at {dpi_f:g} dpi hold {ow} x {oh} texels of {pitch_f:g} mm "
                            f"from origin {origin_px}; expected at least one")
    cy = texel_centres_px(oh, dpi_f, pitch_f, oy)
    cx = texel_centres_px(ow, dpi_f, pitch_f, ox)
    for name, cc, n in (("row", cy, h), ("column", cx, w)):
        if cc[0] < -0.5 - 1e-9 or cc[-1] > n - 0.5 + 1e-9:
            raise BTFValueError(f"{who}: texel {name} centres span pixels {cc[0]:.3f} ... {cc[-1]:.3f}; "
                                f"expected inside the scan's {n} pixels (-0.5 ... {n - 0.5}); "
                                f"reduce out_shape or move origin_px")
    sigma = prefilter_sigma(s, aa)
    return _apply_separable(a, _weights(cy, h, sigma, dt), _weights(cx, w, sigma, dt)).astype(dt, copy=False)


def to_square_pixels(image, dpi_x, dpi_y, *, antialias: float = ANTIALIAS) -> tuple[np.ndarray, float]:
    """Resample a scan whose pixels are not square (``dpi_x != dpi_y``, e.g. 1200 x 2400 dpi) to
    square pixels at the lower of the two resolutions: the finer axis is sampled down with the same
    anti-aliased kernel as :func:`resample_to_pitch`, the other is left as it is.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    dpi_x, dpi_y : float
        Pixels per inch along the rows (across the columns) and down the columns.

    Returns
    -------
    (image, dpi): the resampled image ((H', W) or (H, W'), every whole pixel of the new pitch that
    fits) and its resolution, ``min(dpi_x, dpi_y)``.

    Examples
    --------
    >>> img, dpi = to_square_pixels(np.ones((40, 10)), 300.0, 600.0)
    >>> img.shape, dpi
    ((20, 10), 300.0)
    """
    who = "to_square_pixels"
    a, dt = _float_image(image, who)
    dx, dy = float(dpi_x), float(dpi_y)
    if not (math.isfinite(dx) and dx > 0 and math.isfinite(dy) and dy > 0):
        raise BTFValueError(f"{who}: dpi {dpi_x!r} x {dpi_y!r}; expected positive finite resolutions")
    aa = _check_antialias(antialias, who)
    h, w = a.shape[:2]
    low = min(dx, dy)

    def axis(n, dpi):
        if dpi == low:
            return sparse.identity(n, dtype=dt, format="csr")
        s = dpi / low
        out = int(math.floor(n / s + 1e-9))
        if out < 1:
            raise BTFValueError(f"{who}: {n} pixels at {dpi:g} dpi hold no pixel at {low:g} dpi")
        return _weights(texel_centres_px(out, dpi, MM_PER_INCH / low), n, prefilter_sigma(s, aa), dt)

    return _apply_separable(a, axis(h, dy), axis(w, dx)).astype(dt, copy=False), low


def _blur(a, sy, sx):
    """Gaussian blur, edges replicated, kernel radius 4 sigma."""
    if sy <= 0 and sx <= 0:
        return a
    if a.ndim == 2 or a.shape[2] <= 4:
        import cv2  # 3x faster than ndimage for this; same result to float round-off
        ks = lambda sg: 2 * int(math.ceil(4.0 * sg)) + 1 if sg > 0 else 1  # noqa: E731
        out = cv2.GaussianBlur(np.ascontiguousarray(a), (ks(sx), ks(sy)), sigmaX=max(sx, 1e-12),
                               sigmaY=max(sy, 1e-12), borderType=cv2.BORDER_REPLICATE)
        return out.reshape(a.shape)
    sig = (sy, sx) + (0.0,) * (a.ndim - 2)
    return ndimage.gaussian_filter(a, sig, mode="nearest", truncate=4.0)


def resample_affine(image, matrix_2x3, out_shape, *, prefilter_scale=None, order: int = 3,
                    antialias: float = ANTIALIAS, fill: float = 0.0):
    """Sample ``image`` through an affine map, anti-aliased where the map shrinks.

    Output pixel ``(x, y)`` (column, row; pixel centres at integers) takes the input's value at
    ``matrix_2x3 @ [x, y, 1]`` (input pixel-centre coordinates): the matrix maps *output to input*,
    like ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)``.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    matrix_2x3 : (2, 3) array_like
        Output pixel -> input pixel. (A (3, 3) homogeneous matrix with last row (0, 0, 1) is accepted.)
    out_shape : (rows, cols)
    prefilter_scale : float, optional
        Input pixels per output pixel for the prefilter. Default: from the matrix, per input axis
        ``sqrt((J J^T)_xx)`` and ``sqrt((J J^T)_yy)`` with J its 2 x 2 part (the footprint's extent
        along x and y; exact for scale + rotation, approximate for sheared maps). 1 turns it off.
    order : {1, 3}
        Linear or cubic B-spline interpolation (scipy.ndimage; cubic may overshoot at sharp edges).
    antialias : float
        Gaussian prefilter sigma ``antialias * sqrt(scale**2 - 1)`` input pixels (0: none).
    fill : float
        Value of samples outside the input.

    Returns
    -------
    out : (rows, cols[, C]) ndarray
        float32 for float32 input, float64 otherwise.
    valid : (rows, cols) bool ndarray
        True where the sample point lies within the input's pixel centres, ``0 <= x <= W - 1`` and
        ``0 <= y <= H - 1``; elsewhere ``out`` is ``fill``.

    Examples
    --------
    >>> img = np.arange(20.0).reshape(4, 5)
    >>> out, ok = resample_affine(img, [[1, 0, 1], [0, 1, 0]], (4, 5))   # sample at x + 1
    >>> out[0].round(6).tolist(), ok[0].tolist()
    ([1.0, 2.0, 3.0, 4.0, 0.0], [True, True, True, True, False])
    """
    who = "resample_affine"
    a, dt = _float_image(image, who)
    m = np.asarray(matrix_2x3, dtype=np.float64)
    if m.shape == (3, 3) and np.allclose(m[2], (0, 0, 1)):
        m = m[:2]
    if m.shape != (2, 3) or not np.all(np.isfinite(m)):
        raise BTFValueError(f"{who}: matrix of shape {m.shape}; expected a finite (2, 3) affine matrix")
    try:
        oh, ow = (int(v) for v in out_shape)
    except (TypeError, ValueError):
        raise BTFValueError(f"{who}: out_shape = {out_shape!r}; expected (rows, cols)") from None
    if oh < 1 or ow < 1:
        raise BTFValueError(f"{who}: out_shape = {out_shape!r}; expected positive sizes")
    if order not in (1, 3):
        raise BTFValueError(f"{who}: order = {order!r}; expected 1 (linear) or 3 (cubic)")
    aa = _check_antialias(antialias, who)
    if prefilter_scale is None:
        jj = m[:, :2] @ m[:, :2].T
        sx, sy = prefilter_sigma(math.sqrt(jj[0, 0]), aa), prefilter_sigma(math.sqrt(jj[1, 1]), aa)
    else:
        try:
            ps = float(prefilter_scale)
        except (TypeError, ValueError):
            ps = float("nan")
        if not (math.isfinite(ps) and ps > 0):
            raise BTFValueError(f"{who}: prefilter_scale = {prefilter_scale!r}; expected a positive number")
        sx = sy = prefilter_sigma(ps, aa)
    h, w = a.shape[:2]
    xx, yy = np.arange(ow, dtype=np.float64)[None, :], np.arange(oh, dtype=np.float64)[:, None]
    coords = np.empty((2, oh, ow))
    yi, xi = coords  # views: map_coordinates takes (row, column) coordinates
    np.add(m[1, 0] * xx + m[1, 2], m[1, 1] * yy, out=yi)
    np.add(m[0, 0] * xx + m[0, 2], m[0, 1] * yy, out=xi)
    tol = 1e-6  # float round-off of an exact map onto the last pixel centre
    valid = (xi >= -tol) & (xi <= w - 1 + tol) & (yi >= -tol) & (yi <= h - 1 + tol)
    if not valid.any():
        shape = (oh, ow) + a.shape[2:]
        return np.full(shape, fill, dtype=dt), valid
    # Filter only the part of the input that is sampled, plus a margin where the blur (4 sigma) and
    # the cubic spline's prefilter (its influence falls by 0.27 per pixel: 1e-7 after 12) still reach.
    pad_x, pad_y = int(math.ceil(4 * sx)) + 12, int(math.ceil(4 * sy)) + 12
    x0 = max(int(math.floor(xi[valid].min())) - pad_x, 0)
    x1 = min(int(math.ceil(xi[valid].max())) + pad_x + 1, w)
    y0 = max(int(math.floor(yi[valid].min())) - pad_y, 0)
    y1 = min(int(math.ceil(yi[valid].max())) + pad_y + 1, h)
    src = _blur(a[y0:y1, x0:x1], sy, sx)
    yi -= y0
    xi -= x0
    chans = [src] if src.ndim == 2 else [np.ascontiguousarray(src[..., c]) for c in range(src.shape[2])]

    def one(ch):
        o = ndimage.map_coordinates(ch, coords, order=order, mode="nearest", prefilter=order > 1, output=dt)
        o[~valid] = fill
        return o

    if len(chans) > 1:  # ndimage releases the GIL: one thread per channel
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(min(len(chans), 8)) as pool:
            outs = list(pool.map(one, chans))
        return np.stack(outs, axis=-1), valid
    return one(chans[0]), valid
