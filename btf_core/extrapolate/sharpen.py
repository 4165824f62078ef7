"""Fine detail given back after blending (``--blend K --blend-sharpen GAIN``; ``--auto --blend K`` chooses it).

Averaging the K nearest sample texels lowers the error and flattens the texture: on the synthetic
families the top view's fine contrast (``btf evaluate``'s) fell from 0.94-0.98 of the truth's for a
copy to 0.88-0.90 for a blend of 4. Sharpening gives the blended eigentexture rows back their fine
detail, spatially over the target, for every factor:

    SxV'[t] = SxV[t] + (g - 1) (SxV[t] - (G * SxV)[t])

with ``G`` a Gaussian of :data:`SIGMA` texels (periodic for a tile). For the linear colour models
(the synthetic YUV) this is the same unsharp mask of the ABRDF at every light and view; for log
models, of its logarithm. g = 1 changes nothing.

``--auto`` chooses g from :data:`GAINS` so that the output's top-view contrast comes nearest that of
the copy of the nearest texels at the same place (the blend's own index map): what the averaging
removed, and no more. Contrast as ``btf evaluate`` measures it (the luminance's high-pass standard
deviation, Gaussian of 2 texels, under its lights), on the central window of at most :data:`WINDOW`
texels. Nothing of the truth is used. (The sample's own contrast as the target, tried first, confounds
the blur with what the sample holds: the synthetic wood's sample has three times the output's, the
wallpaper's the same although its blend had lost a tenth.)

Example
-------
>>> import numpy as np
>>> rows = np.zeros((16, 1), np.float32); rows[5] = 1.0
>>> out = sharpen_rows(rows, 4, 4, 1.5, wrap=True)  # a tile: the mean is kept
>>> bool(out[5, 0] > 1.0), bool(abs(out.sum() - rows.sum()) < 1e-5)
(True, True)
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..errors import BTFValueError

#: the Gaussian (texels) whose residual is the detail that sharpening scales
SIGMA = 1.0
#: the gains ``--auto`` chooses from (1: none)
GAINS = tuple(float(g) for g in np.round(np.arange(1.0, 1.501, 0.05), 2))
#: side (texels) of the central windows the contrasts are measured on
WINDOW = 256


def sharpen_rows(rows, width: int, height: int, gain: float, sigma: float = SIGMA, wrap: bool = False) -> np.ndarray:
    """``rows + (gain - 1) (rows - G_sigma * rows)`` of one factor's eigentexture rows (W H, k), blurred
    over the ``width x height`` target (mode ``wrap`` for a tile, else ``nearest``). float32."""
    from scipy import ndimage
    if not (np.isfinite(gain) and gain >= 1.0):
        raise BTFValueError(f"blend sharpen gain {gain}; expected a finite value >= 1 (1: none)")
    r = np.asarray(rows, np.float32)
    if r.shape[0] != width * height:
        raise BTFValueError(f"sharpen: {r.shape[0]} rows for a {width} x {height} target; expected {width * height}")
    if gain == 1.0:
        return r
    img = r.reshape(height, width, -1)
    # one array beside the input (a 2048^2 blend holds half a gigabyte of rows)
    out = ndimage.gaussian_filter(img, (sigma, sigma, 0), mode="wrap" if wrap else "nearest", output=np.float32)
    np.subtract(img, out, out=out)
    out *= np.float32(gain - 1.0)
    out += img
    return out.reshape(r.shape)


def sharpen_btf(btf, gain: float, *, wrap: bool = False):
    """A materialised BTF (no index map) with every factor's rows sharpened (:func:`sharpen_rows`)."""
    from ..model import Factor
    if btf.index_map is not None:
        raise BTFValueError("blend sharpen: the BTF points at sample texels (an index map); sharpening needs the "
                            "materialised eigentextures of --blend")
    fs = [Factor(f.U, sharpen_rows(f.SxV, btf.width, btf.height, gain, wrap=wrap), f.S) for f in btf.factors]
    return replace(btf, factors=fs)


def sharpen_result(result, gain: float, *, periodic: bool, chosen_by: str, extra: dict | None = None) -> None:
    """Sharpen an :class:`~.engine.Extrapolation` of ``--blend`` in place (its BTF; gain 1: unchanged)
    and record it under ``blend.sharpen`` (how the gain was chosen, ``extra`` beside it) and the
    time under ``timing_s.sharpen_s``; a tile's measured seams (``tiling.seams``) are measured again."""
    t0 = time.perf_counter()
    if gain != 1.0:
        result.btf = sharpen_btf(result.btf, gain, wrap=periodic)
    result.record["blend"]["sharpen"] = {
        "gain": float(gain), "sigma_texels": SIGMA, "periodic": bool(periodic), "chosen_by": chosen_by,
        "rule": "rows + (gain - 1) (rows - Gaussian(rows)) per factor, over the target", **(extra or {})}
    if gain != 1.0 and getattr(result, "tile_source", None) is not None:
        from .tiling import measure_seams
        measure_seams(result)  # what a repeat shows is now the sharpened texels' steps
    result.record.setdefault("timing_s", {})["sharpen_s"] = round(time.perf_counter() - t0, 3)


def _central(btf):
    """``btf``'s central window of at most :data:`WINDOW` texels (itself if it is no larger)."""
    from ..evaluate import central_window
    x0, y0, n = central_window(btf.width, btf.height, WINDOW)
    return btf.crop(x0, y0, n, n) if (n, n) != (btf.width, btf.height) else btf


def top_view_contrast(btf) -> float:
    """The top view's fine contrast of ``btf``'s central window (at most :data:`WINDOW` texels): the
    mean over ``btf evaluate``'s contrast lights of the luminance's high-pass standard deviation."""
    from ..evaluate import HIGHPASS_SIGMA, contrast_pairs
    from ..metrics import highpass_std, luminance
    win = _central(btf)
    lights, view = contrast_pairs(win)
    lum = np.stack([luminance(win.decode_image(int(li), view)) for li in lights])
    return float(np.mean(highpass_std(lum, HIGHPASS_SIGMA)))


def choose_gain(reference, out, gains=GAINS, *, wrap: bool = False) -> tuple[float, dict]:
    """The gain of :data:`GAINS` whose sharpened ``out`` (a materialised BTF) has the top-view contrast
    nearest ``reference``'s (the first of equals; the nearest-texel copy of the same target for
    ``--auto``); and a record of the contrasts tried."""
    target = top_view_contrast(reference)
    win = _central(out)
    tried = {float(g): top_view_contrast(sharpen_btf(win, g, wrap=wrap and win is out)) for g in gains}
    gain = min(tried, key=lambda g: (abs(tried[g] / target - 1.0), g))
    return gain, {"gain": gain, "reference_contrast": target,
                  "contrast_ratio_by_gain": {f"{g:g}": round(c / target, 4) for g, c in tried.items()},
                  "meaning": "the gain whose output's top-view contrast (central window) comes nearest the "
                             "reference's"}


def choose_gain_for(sample, result, *, wrap: bool = False) -> tuple[float, dict]:
    """:func:`choose_gain` for a ``--blend`` :class:`~.engine.Extrapolation` of ``sample``: against the
    copy of its own nearest texels (its index map), what ``--auto`` does."""
    H, W = result.index_map.shape
    return choose_gain(sample.with_index_map(result.index_map.reshape(-1), W, H), result.btf, wrap=wrap)
