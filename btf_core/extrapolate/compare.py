"""Comparisons against the ground truth of ``btf synth`` data: the tiling baseline, ABRDF errors
and the side-by-side picture of the README demo.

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


def abrdf_errors(btf, truth, u_mm, v_mm, *, n_texels: int = 256, n_pairs: int = 512, seed: int = 0) -> dict:
    """RMSE of ``btf``'s decoded values against the truth, over a seeded random subset of target
    texels and of the BTF's (light, view) pairs (the same subset for every BTF of that size).

    ``u_mm``, ``v_mm`` (H, W): the material position of each target texel. Returns linear RMSE and
    the RMSE of ``log(value + 0.01)`` (closer to what the eye sees), both over all channels.
    """
    H, W = np.shape(u_mm)
    if (W, H) != (btf.width, btf.height):
        raise BTFValueError(f"positions for {W} x {H} texels but the BTF has {btf.width} x {btf.height}")
    rng = np.random.default_rng(seed)
    tex = np.sort(rng.choice(W * H, min(n_texels, W * H), replace=False))
    pairs = rng.choice(btf.n_rows, min(n_pairs, btf.n_rows), replace=False)
    lights, views = pairs % btf.n_lights, pairs // btf.n_lights
    L, V = btf.lights.vectors, btf.views.vectors
    uu, vv = np.asarray(u_mm).reshape(-1)[tex], np.asarray(v_mm).reshape(-1)[tex]
    err2 = log2 = 0.0
    count = 0
    for t, u, v in zip(tex, uu, vv):
        true = truth.values_mm([u], [v], L, V)[0]  # (nv, nl, 3)
        true = true[views, lights]
        dec = btf.decode_values(np.full(pairs.size, t), lights, views)
        err2 += float(np.sum((dec - true) ** 2))
        log2 += float(np.sum((np.log(np.maximum(dec, 0) + 0.01) - np.log(np.maximum(true, 0) + 0.01)) ** 2))
        count += dec.size
    return {"rmse": float(np.sqrt(err2 / count)), "log_rmse": float(np.sqrt(log2 / count)),
            "texels": int(tex.size), "pairs": int(pairs.size), "seed": seed}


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
