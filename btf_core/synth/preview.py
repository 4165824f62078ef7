"""A PNG contact sheet of a ``btf synth`` folder, to see at a glance what the material looks like.

Top row: the sample BTF under four lights (45 degrees from the normal, from the left, top, right
and bottom; top view). Bottom row: the four raw scans and the ColorChecker grey row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import filenames
from ..colour import linear_to_srgb
from ..files import read
from ..imageio import read_image, write_image
from ..sampling import spherical_to_cartesian

TILE = 256


def _fit(img: np.ndarray, tile: int = TILE) -> np.ndarray:
    """Box-filter or repeat ``img`` into a tile x tile square, keeping the aspect ratio (padded)."""
    h, w = img.shape[:2]
    s = tile / max(h, w)
    nh, nw = max(1, int(round(h * s))), max(1, int(round(w * s)))
    ys = np.minimum((np.arange(nh) + 0.5) / s, h - 1).astype(int)
    xs = np.minimum((np.arange(nw) + 0.5) / s, w - 1).astype(int)
    if s < 1:  # average over the source pixels of each output pixel, so the sheet does not alias
        f = int(np.floor(1 / s))
        hh, ww = (h // f) * f, (w // f) * f
        small = img[:hh, :ww].reshape(hh // f, f, ww // f, f, -1).mean(axis=(1, 3))
        ys = np.minimum((ys / f).astype(int), small.shape[0] - 1)
        xs = np.minimum((xs / f).astype(int), small.shape[1] - 1)
        img = small
    out = np.full((tile, tile, 3), 0.15, np.float32)
    oy, ox = (tile - nh) // 2, (tile - nw) // 2
    out[oy:oy + nh, ox:ox + nw] = img[ys][:, xs][..., :3]
    return out


def contact_sheet(folder, output) -> Path:
    folder = Path(folder)
    btf = read(folder / "sample.btf")
    top = []
    view = int(btf.views.nearest([0.0, 0.0, 1.0]))
    for phi in (180.0, 90.0, 0.0, -90.0):
        li = int(btf.lights.nearest(spherical_to_cartesian(np.radians(45.0), np.radians(phi))))
        img = btf.decode_image(li, view)
        top.append(linear_to_srgb(img / max(np.percentile(img, 99.5), 1e-6) * 0.9))
    top.append(np.full((TILE, TILE, 3), 0.15, np.float32))
    bottom = []
    for name in (*filenames.SCANS, filenames.COLORCHECKER):
        img, _ = read_image(folder / name)
        bottom.append(img[..., :3])  # raw scanner values are already display-like (gamma encoded)
    rows = [np.concatenate([_fit(t) for t in row], axis=1) for row in (top, bottom)]
    sheet = np.concatenate(rows, axis=0)
    return write_image(output, sheet, dtype="uint8")
