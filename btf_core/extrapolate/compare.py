"""Comparisons against the ground truth of ``btf synth`` data: the tiling baseline and the
side-by-side picture of the README demo (the errors themselves are :mod:`btf_core.evaluate`'s).

The target texel (x, y) of a prepared scan set lies at material position
:meth:`Truth.target_positions_mm`; the truth is evaluated there.
"""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError


def tiling_index_map(sample_width: int, sample_height: int, width: int, height: int) -> np.ndarray:
    """(height * width,) index map that repeats the sample: target (x, y) copies (x mod w, y mod h)."""
    yy, xx = np.mgrid[0:height, 0:width]
    return ((yy % sample_height) * sample_width + (xx % sample_width)).reshape(-1)


def comparison_picture(sample, full, truth, u_mm, v_mm, light_dir, view_dir=(0.0, 0.0, 1.0), *,
                       gap: int = 4) -> tuple[np.ndarray, dict]:
    """Linear image (H, 3 W + 2 gap, 3): the sample tiled | the extrapolation | the ground truth,
    each for one light and one view direction, and the RMSE of the first two against the third."""
    light_dir = np.asarray(light_dir, np.float64)
    light_dir = light_dir / np.linalg.norm(light_dir)
    view_dir = np.asarray(view_dir, np.float64)
    view_dir = view_dir / np.linalg.norm(view_dir)
    H, W = np.shape(u_mm)
    tile = sample.with_index_map(tiling_index_map(sample.width, sample.height, W, H), W, H)
    panels = [tile.decode_image_at(light_dir, view_dir), full.decode_image_at(light_dir, view_dir),
              truth.values_mm(u_mm, v_mm, light_dir[None], view_dir[None])[:, 0, 0].reshape(H, W, 3)]
    rmse = {name: float(np.sqrt(np.mean((p - panels[2]) ** 2))) for name, p in zip(("tiled", "extrapolated"), panels)}
    white = np.full((H, gap, 3), np.nan, np.float32)
    img = np.concatenate([panels[0], white, panels[1], white, panels[2]], axis=1).astype(np.float32)
    return img, rmse
