"""Build a compressed BTF from a dense ABRDF source that need not fit in memory.

The source is a callable ``source(start, stop) -> (stop - start, n_views * n_lights, 3)`` giving the
linear RGB values of texels ``start..stop-1`` (row-major texel order, rows ``view * n_lights + light``).
It is evaluated block by block by the streamed randomized SVD of :mod:`btf_core.svd`, after the
colour model has been applied, so the cost in memory is the output plus one block.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from . import colour
from .errors import BTFValueError
from .model import BonnHeader, CompressedBTF, Factor
from .sampling import Sampling
from .svd import streamed_svd


def build_compressed(source, width: int, height: int, lights: Sampling, views: Sampling, ks, *,
                     colour_model: int = colour.YLOG_UDIVY_VDIVY, layout: str = "dfmf",
                     dynamic_range: int = 0, ppmm: float = 0.0, block_size: int = 1024,
                     power_iters: int = 2, oversample: int = 10, seed: int = 0,
                     dtype=np.float16, progress=None, cancel=None, header: BonnHeader | None = None,
                     stats: dict | None = None) -> CompressedBTF:
    """Compress ``source`` into a :class:`CompressedBTF`.

    Parameters
    ----------
    source : callable ``(start, stop) -> (n, rows, 3)`` of linear RGB values.
    width, height : texels.
    lights, views : samplings; rows = ``views.count * lights.count``.
    ks : components, one int per channel (DFMF) or an int (both layouts; FMF uses one k).
    colour_model : Bonn colour model applied before factorising (DFMF only; 0, 1, 4, 9, 11, 12).
    layout : "dfmf" (one SVD per channel) or "fmf" (one SVD, channel index fastest in the rows).
    dynamic_range : FMF only: 0 none, 1 log(x + 1e-5) before factorising.
    dtype : storage dtype of U and SxV (float16 as the Bonn files; float32 for tests).
    stats : optional dict, filled with ``relative_error`` (per factor, in the factorised space,
        where the truncated SVD is optimal) and ``seconds``.

    Example
    -------
    >>> from btf_core.sampling import small_sampling
    >>> s = small_sampling(0)
    >>> src = lambda a, b: np.full((b - a, s.count ** 2, 3), 0.5)
    >>> btf = build_compressed(src, 4, 4, s, s, 2, colour_model=0)
    >>> bool(np.allclose(btf.decode_image(0, 0), 0.5, atol=1e-3))
    True
    """
    n_rows = lights.count * views.count
    n_tex = int(width) * int(height)
    if layout not in ("dfmf", "fmf"):
        raise BTFValueError(f"layout {layout!r}; expected 'dfmf' or 'fmf'")
    if layout == "fmf" and colour_model != colour.RGB:
        raise BTFValueError("FMF stores RGB (colour model 0); use dynamic_range=1 for a log encoding")
    if layout == "dfmf" and dynamic_range:
        raise BTFValueError("DFMF has no dynamic-range field; use a log colour model (9, 11 or 12) instead")

    def block(start, stop):
        rgb = np.asarray(source(start, stop))
        if rgb.dtype not in (np.float32, np.float64):
            rgb = rgb.astype(np.float64)
        if rgb.shape != (stop - start, n_rows, 3):
            raise BTFValueError(f"source({start}, {stop}) returned shape {rgb.shape}; expected "
                                f"({stop - start}, {n_rows}, 3)")
        if layout == "dfmf":
            return colour.from_rgb(rgb, colour_model)  # channel planes: the SVD reads each one contiguous
        v = colour.reduce_dynamic_range(rgb, dynamic_range)
        return v.reshape(stop - start, n_rows * 3, 1)  # channel fastest within a row

    if layout == "dfmf":
        ks = [int(ks)] * 3 if np.isscalar(ks) else [int(k) for k in ks]
        svd_rows = n_rows
    else:
        if not np.isscalar(ks):
            if len(set(ks)) != 1:
                raise BTFValueError(f"FMF has one k for all channels; got {list(ks)}")
            ks = ks[0]
        ks = [int(ks)]
        svd_rows = n_rows * 3
    t0 = time.perf_counter()
    res = streamed_svd(block, n_tex, svd_rows, ks, block_size=block_size, oversample=oversample,
                       power_iters=power_iters, seed=seed, dtype=np.float32, progress=progress, cancel=cancel)
    if stats is not None:
        stats["relative_error"] = [f.relative_error for f in res]
        stats["seconds"] = time.perf_counter() - t0
    factors = [Factor(np.asarray(f.U, dtype), np.asarray(f.SxV, dtype), np.asarray(f.S, dtype)) for f in res]
    for f in factors:
        if not (np.all(np.isfinite(f.SxV)) and np.all(np.isfinite(f.S))):
            raise BTFValueError(f"eigentextures overflow {np.dtype(dtype).name}; build with dtype=np.float32")
    size = np.dtype(dtype).itemsize
    hdr = header or BonnHeader()
    hdr = replace(hdr, scalar_sizes=(size,) * len(factors), transposed=None,
                  signature="!DFMF08FCR" if layout == "dfmf" else "!FMF12FCER")
    return CompressedBTF(layout, factors, int(width), int(height), lights, views, colour_model=colour_model,
                         dynamic_range=dynamic_range, ppmm=float(ppmm), header=hdr)
