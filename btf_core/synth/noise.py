"""Hashed-lattice noise for the procedural materials (:mod:`btf_core.synth.materials`).

Gradient (Perlin) noise, fractal sums of it, Worley cells and the hashes they are built from:
every field is a pure function of the absolute position in mm and a salt derived from the seed.
"""

from __future__ import annotations

import math
import zlib

import numpy as np


# --------------------------------------------------------------------------------------------
# Noise: hashed lattices, so that every field is a pure function of the absolute position and
# the seed (tiles computed in any order agree on their borders).
# --------------------------------------------------------------------------------------------

_M32 = 0xFFFFFFFF


def _salt(seed: int, name: str) -> int:
    return (zlib.crc32(name.encode()) ^ (int(seed) * 0x9E3779B1)) & _M32


def _mix(h):
    """Avalanche a uint32 array (the lowbias32 finaliser)."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


def _hash(ix, iy, salt: int):
    ix = (np.atleast_1d(np.asarray(ix, dtype=np.int64)) & _M32).astype(np.uint32)
    iy = (np.atleast_1d(np.asarray(iy, dtype=np.int64)) & _M32).astype(np.uint32)
    return _mix(_mix(ix * np.uint32(0x8DA6B343) ^ np.uint32(salt)) ^ (iy * np.uint32(0xD8163841)))


def _u01(h, k: int = 0):
    """Uniform [0, 1) from a hash; ``k`` picks an independent stream."""
    if k:
        h = _mix(h ^ np.uint32((0x68E31DA4 * k) & _M32))
    return (h >> np.uint32(8)).astype(np.float64) * (1.0 / 16777216.0)


_GA = 2 * np.pi * (np.arange(16) + 0.5) / 16
_GX, _GY = np.cos(_GA), np.sin(_GA)


def _perlin(x, y, salt: int):
    """2-D gradient noise, roughly in [-1, 1], zero mean, unit feature size."""
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    ix = x0.astype(np.int64)
    iy = y0.astype(np.int64)
    sx = fx * fx * fx * (fx * (fx * 6 - 15) + 10)
    sy = fy * fy * fy * (fy * (fy * 6 - 15) + 10)

    def corner(dx, dy):
        g = (_hash(ix + dx, iy + dy, salt) & np.uint32(15)).reshape(np.shape(x))
        return _GX[g] * (fx - dx) + _GY[g] * (fy - dy)

    a = corner(0, 0)
    b = corner(1, 0)
    c = corner(0, 1)
    d = corner(1, 1)
    ab = a + (b - a) * sx
    cd = c + (d - c) * sx
    return 1.45 * (ab + (cd - ab) * sy)


def _noise(u, v, scale_mm: float, salt: int, octaves: int = 1, gain: float = 0.5):
    """Fractal gradient noise of feature size ``scale_mm`` at positions in mm."""
    # An offset per salt keeps the lattice's zero crossings away from the sample origin, and a
    # rotation per octave hides the lattice axes.
    ox = _u01(np.uint32(salt) * np.ones(1, np.uint32), 1)[0] * 1000.0
    oy = _u01(np.uint32(salt) * np.ones(1, np.uint32), 2)[0] * 1000.0
    total = 0.0
    amp = 1.0
    norm = 0.0
    x = u / scale_mm
    y = v / scale_mm
    for k in range(octaves):
        c, s = math.cos(0.9 * k), math.sin(0.9 * k)
        total = total + amp * _perlin(c * x - s * y + ox, s * x + c * y + oy, (salt + 7919 * k) & _M32)
        norm += amp
        amp *= gain
        x = x * 2.03
        y = y * 2.03
    return total / norm if octaves > 1 else total


def _worley(x, y, salt: int, jitter: float = 0.75):
    """Cellular noise in cell units: distances to the nearest and second-nearest feature points,
    and the hash of the nearest one's cell (a per-cell random id)."""
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    ix = x0.astype(np.int64)
    iy = y0.astype(np.int64)
    f1 = np.full(np.shape(x), np.inf)
    f2 = np.full(np.shape(x), np.inf)
    ident = np.zeros(np.shape(x), np.uint32)
    lo = 0.5 - 0.5 * jitter
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            h = _hash(ix + dx, iy + dy, salt).reshape(np.shape(x))
            px = dx + lo + jitter * _u01(h, 1) - fx
            py = dy + lo + jitter * _u01(h, 2) - fy
            d = px * px + py * py
            closer = d < f1
            f2 = np.where(closer, f1, np.minimum(f2, d))
            f1 = np.where(closer, d, f1)
            ident = np.where(closer, h, ident)
    return np.sqrt(f1), np.sqrt(f2), ident


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _lerp(a, b, t):
    return a + (b - a) * t
