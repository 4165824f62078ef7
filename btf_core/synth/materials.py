"""Procedural material families whose true ABRDF can be evaluated anywhere.

Five families stand in for the paper's Bonn materials (docs/method.md 8): ``leather``, ``wallpaper``,
``wood``, ``cloth`` and ``fibre``. Each is a deterministic function of its seed: a mesoscale height
field (mm) and per-texel reflectance parameters (albedo, GGX roughness, specular weight, sheen,
fibre tangent), built from hashed gradient noise, Worley cells, weave patterns and random strands,
with structure at scales larger than a 12.8 mm patch (so extrapolating needs more than tiling).

The ABRDF follows the convention of measured BTFs: reflected radiance for unit irradiance from a
light at normal incidence,

    ABRDF(u, v, l, o) = f_r(p, l, o) * max(0, n(p) . l) * V(p, l)  (+ a small interreflection term)

where ``p`` is the point of the height field that the view ray through the top-down position
``(u, v)`` hits first (parallax and masking), ``n(p)`` the height-field normal there and ``V`` the
soft self-shadowing of the light by the height field. A white Lambertian facet facing the light
gives ``1 / pi``. ``f_r`` is Lambert plus GGX (anisotropic GGX for ``fibre``, plus a Charlie sheen
lobe for ``cloth``).

Coordinates follow :mod:`btf_core.synth`: positions ``(u, v)`` in mm from the top-left corner of
the whole sample, ``u`` along texel columns and ``v`` along rows (down); directions in the BTF frame
``x = +u``, ``y = -v``, ``z`` = normal. Heights are in mm above the reference plane ``z = 0`` (the
mean surface), which is the plane the top-down image is rectified to: a camera looking from
direction ``o`` sees at ``(u, v)`` the surface point at ``(u + z o_x / o_z, v - z o_y / o_z)``
where ``z`` is the height there.

Everything per texel is cached on a grid (default pitch 0.05 mm) covering the sample plus a margin,
filled lazily tile by tile, and looked up bilinearly; self-shadowing uses horizon maps (the
horizon elevation along 16 azimuths, found by marching the height grid), so that a shadow test is a
lookup instead of a march per light.

Example
-------
>>> m = make_material("leather", seed=1, size_mm=(12.8, 12.8))
>>> u = v = np.array([3.0, 6.0])
>>> val = m.evaluate(u, v, [0.0, 0.0, 1.0], [0.3, 0.0, 0.954])
>>> val.shape, bool(np.all(val >= 0))
((2, 3), True)
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from ..errors import BTFValueError

__all__ = ["FAMILIES", "Material", "make_material", "family_defaults"]

FAMILIES = ("leather", "wallpaper", "wood", "cloth", "fibre")

# Grid nodes per tile side: small enough that evaluating one BTF patch fills little more than the
# patch, large enough that the Python overhead per tile stays negligible.
_TILE = 64

# Evaluation points per internal block of :meth:`Material.evaluate`, and texels per block of
# :meth:`Material.evaluate_grid`: bounds the gathered parameter arrays to a few tens of MB.
_POINT_BLOCK = 1 << 16
_GRID_TEXELS = 512

# Views steeper than this are treated as this steep for the parallax search: beyond it the ray
# runs for centimetres through the relief and the linear search would need hundreds of steps.
_MAX_TAN_VIEW = math.tan(math.radians(85.0))

# --------------------------------------------------------------------------------------------
# Default parameters. Lengths in mm, colours linear RGB, roughness as the GGX alpha.
# --------------------------------------------------------------------------------------------

_COMMON = {
    "grid_mm": 0.05,            # pitch of the cached height / parameter grid
    "f0": 0.04,                 # Fresnel reflectance at normal incidence of the dielectric top layer
    "n_azimuths": 16,           # azimuths of the horizon (shadow) maps
    "shadow_soft_deg": 4.0,     # width of the shadow terminator (light source size + penumbra)
    "interreflection": 0.5,     # strength of the one-bounce term in concavities
    "parallax_steps": 128,      # most linear-search steps of the view ray (grazing views)
    # Relief: low-frequency wrinkles (a hide lying unevenly) on top of any family's mesostructure;
    # their steepest slope in the first 48 mm is relief_slope_deg. 0: flat, as measured samples are.
    "relief_slope_deg": 0.0,
    "relief_mm": 4.0,           # feature size of the wrinkles (about a third of their wavelength)
}

_DEFAULTS = {
    "leather": {
        "base_color": [0.22, 0.105, 0.05],
        "groove_color": 0.5,          # albedo factor at the bottom of the grain grooves
        "color_variation": 0.45,      # large-scale lightness variation (relative, +-)
        "hue_variation": 0.18,        # large-scale variation of the red/blue balance
        "large_scale_mm": 28.0,       # wavelength of the large-scale variations
        "cell_mm": 0.85,              # mean grain cell size
        "cell_warp": 0.45,            # strength of the domain warp: grain size/stretch variation
        "groove_depth_mm": 0.085,
        "groove_width": 0.11,         # groove half-width in cell units
        "groove_depth_variation": 0.4,
        "dome_mm": 0.025,             # cells bulge up by this much at their centres
        "wrinkle_depth_mm": 0.05,
        "wrinkle_mm": 3.5,            # along-wrinkle length scale
        "micro_mm": 0.004,
        "alpha": 0.16, "alpha_groove": 0.4, "ks": 1.0,
    },
    "wallpaper": {
        "paper_color": [0.62, 0.56, 0.42],
        "ink_colors": [[0.38, 0.07, 0.06], [0.06, 0.16, 0.12], [0.55, 0.40, 0.12]],
        "stripe_mm": 7.0,             # mean stripe period
        "stripe_chirp": 0.3,          # relative variation of the stripe frequency across the sample
        "stripe_width": 0.22,         # raised fraction of each stripe period
        "ornament_cell_mm": 6.0,      # mean spacing of the ornaments (jittered, not periodic)
        "ornament_radius_mm": 1.6,
        "ornament_probability": 0.75,
        "emboss_mm": 0.2,
        "edge_mm": 0.25,              # width of the rounded emboss edges
        "print_shift_mm": 0.15,       # registration error between print and emboss
        "color_variation": 0.12, "large_scale_mm": 35.0,
        "micro_mm": 0.006,
        "alpha": 0.3, "alpha_ink": 0.2, "ks": 0.7,
    },
    "wood": {
        "early_color": [0.50, 0.28, 0.12],
        "late_color": [0.22, 0.09, 0.03],
        "ring_mm": 1.2,               # mean growth-ring spacing (measured in the log)
        "ring_variation": 0.35,       # relative variation of the ring spacing
        "pith_depth_mm": 22.0,        # depth of the log's axis below the board surface
        "pith_offset_mm": 18.0,       # offset of the axis across the grain from the sample centre
        "distortion_mm": 0.8,         # noise displacement of the rings
        "streak": 0.18,               # along-grain colour streaks
        "pore_depth_mm": 0.004,
        "waviness_mm": 0.003,         # clear-coat waviness
        "color_variation": 0.12, "large_scale_mm": 40.0,
        "f0": 0.05, "alpha": 0.035, "ks": 1.0,
    },
    "cloth": {
        "warp_palette": [[0.45, 0.05, 0.04], [0.05, 0.07, 0.25], [0.55, 0.48, 0.30], [0.04, 0.16, 0.07]],
        "weft_palette": [[0.60, 0.55, 0.42], [0.30, 0.04, 0.05], [0.06, 0.06, 0.08], [0.20, 0.30, 0.45]],
        "weave": "twill",             # "plain" (1/1) or "twill" (2/2)
        "pitch_mm": 0.45,             # thread spacing
        "thread_width": 0.9,          # thread width as a fraction of the pitch
        "thread_mm": 0.09,            # vertical semi-axis of a thread's cross-section
        "lift_mm": 0.045,             # how far a thread rises over / dips under a crossing
        "block_threads": 9,           # threads per colour block (each block splits into two runs)
        "meander_mm": 0.08,           # threads are not straight: displacement amplitude
        "twist": 0.35,                # brightness modulation of the ply twist
        "dye_variation": 0.25, "large_scale_mm": 30.0,
        "alpha": 0.45, "ks": 0.3, "sheen": 0.6,
    },
    "fibre": {
        "palette": [[0.70, 0.66, 0.58], [0.52, 0.38, 0.22], [0.25, 0.27, 0.36], [0.80, 0.78, 0.74]],
        "base_color": [0.05, 0.04, 0.035],
        "cell_mm": 1.5,               # strands are seeded per cell of this size
        "strands_per_cell": 9,        # mean (varies across the sample)
        "density_variation": 0.5,
        "length_mm": [2.0, 7.0],
        "radius_mm": [0.03, 0.06],
        "layer_mm": 0.12,             # spread of the strands' depths
        "curvature": 0.35,            # rad/mm, standard deviation
        "direction_spread": 0.9,      # rad, around a direction field varying across the sample
        "large_scale_mm": 25.0,
        "f0": 0.07, "alpha_t": 0.07, "alpha_b": 0.45, "alpha_base": 0.6, "ks": 1.2,
    },
}


def family_defaults(family: str) -> dict:
    """Default generator parameters of ``family`` (a fresh, JSON-serialisable dict).

    Examples
    --------
    >>> family_defaults("wood")["alpha"]
    0.035
    """
    if family not in FAMILIES:
        raise BTFValueError(f"material family {family!r}; expected one of {', '.join(FAMILIES)}")
    d = dict(_COMMON)
    d.update(_DEFAULTS[family])
    return _plain(d)


def _plain(x):
    """Deep copy with numpy scalars and tuples turned into JSON types."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x)
    return x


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


# --------------------------------------------------------------------------------------------
# Family generators: ``gen(U, V) -> dict`` of raw fields at positions (mm) of any shape S:
#   h (S) mm, albedo (S + (3,)), alpha (S), alpha_b (S), ks (S), sheen (S), tangent angle (S)
# (the tangent angle is in the BTF frame, radians from +x towards +y).
# --------------------------------------------------------------------------------------------


def _fields(shape, albedo, h, alpha, ks, *, alpha_b=None, sheen=0.0, tangent=0.0):
    full = lambda a: np.broadcast_to(np.asarray(a, dtype=np.float64), shape)
    return {"h": full(h), "albedo": np.asarray(albedo, dtype=np.float64), "alpha": full(alpha),
            "alpha_b": full(alpha if alpha_b is None else alpha_b), "ks": full(ks),
            "sheen": full(sheen), "tangent": full(tangent)}


class _Leather:
    """Grain cells (Worley, domain-warped so cell size and stretch vary across the sample) with
    grooves between cells, domed cells, long wrinkles, a glossy finish."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "leather/" + k) for k in
                  ("wx", "wy", "cell", "depth", "wr", "wrmask", "micro", "lum", "hue", "cellc")}

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        # Displacement of amplitude A over wavelength L stretches/compresses the grain locally by
        # about 1 +- A/L * |grad noise|: the grain size changes across the sample.
        A = p["cell_warp"] * L / 2.5
        qu = U + A * _noise(U, V, L, s["wx"], 2)
        qv = V + A * _noise(U, V, L, s["wy"], 2)
        c = p["cell_mm"]
        f1, f2, cid = _worley(qu / c, qv / c, s["cell"])
        edge = f2 - f1
        groove = np.exp(-(edge / p["groove_width"]) ** 2)
        depth = p["groove_depth_mm"] * (1 + p["groove_depth_variation"] * _noise(U, V, L, s["depth"], 2))
        # Wrinkles: valleys of ridged noise stretched along a direction, present only in some areas.
        ang = 0.6
        ru, rv = math.cos(ang) * U + math.sin(ang) * V, -math.sin(ang) * U + math.cos(ang) * V
        wr = np.abs(_noise(ru / 4.0, rv, p["wrinkle_mm"] / 4.0, s["wr"], 2))
        wmask = _smoothstep(-0.1, 0.5, _noise(U, V, L * 0.6, s["wrmask"]))
        wrinkle = wmask * (1 - _smoothstep(0.0, 0.18, wr))
        h = (-depth * groove - p["dome_mm"] * f1 ** 2 - p["wrinkle_depth_mm"] * wrinkle
             + p["micro_mm"] * _noise(U, V, 0.15, s["micro"], 2))
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 3)
        hue = p["hue_variation"] * _noise(U, V, L * 1.3, s["hue"], 2)
        cellv = 1 + 0.12 * (_u01(cid, 3) - 0.5)
        dark = _lerp(1.0, p["groove_color"], np.maximum(groove, 0.7 * wrinkle))
        base = np.asarray(p["base_color"], dtype=np.float64)
        tint = np.stack([1 + hue, np.ones_like(hue), 1 - hue], axis=-1)
        albedo = base * tint * (lum * cellv * dark)[..., None]
        alpha = _lerp(p["alpha"], p["alpha_groove"], np.maximum(groove, wrinkle))
        alpha = alpha * (1 + 0.3 * _noise(U, V, L * 0.5, s["lum"] ^ 1))
        return _fields(U.shape, albedo, h, alpha, p["ks"])


class _Wallpaper:
    """Embossed stripes whose frequency drifts across the sample, with raised flower ornaments
    placed on a jittered lattice; a printed pattern (slightly misregistered) and satin paint."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "wallpaper/" + k) for k in
                  ("chirp", "orn", "paper", "lum", "micro", "inkn")}

    def _ornaments(self, U, V):
        """Height (0..1) of the ornaments, ink index (-1 none) and an inner-line mask."""
        p, s = self.p, self.s
        c = p["ornament_cell_mm"]
        x, y = U / c, V / c
        ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        height = np.zeros(U.shape)
        ink = np.full(U.shape, -1, dtype=np.int64)
        line = np.zeros(U.shape)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                h = _hash(ix + dx, iy + dy, s["orn"]).reshape(U.shape)
                present = _u01(h, 1) < p["ornament_probability"]
                cu = (ix + dx + 0.2 + 0.6 * _u01(h, 2)) * c
                cv = (iy + dy + 0.2 + 0.6 * _u01(h, 3)) * c
                R = p["ornament_radius_mm"] * (0.7 + 0.6 * _u01(h, 4))
                k = 4 + (h % np.uint32(5)).astype(np.float64)
                rot = 2 * np.pi * _u01(h, 5)
                du, dv = U - cu, V - cv
                r = np.sqrt(du * du + dv * dv)
                th = np.arctan2(dv, du)
                rho = R * (0.62 + 0.38 * np.cos(k * th + rot))
                e = p["edge_mm"]
                shape = (1 - _smoothstep(rho - e, rho + e, r)) * present
                # An engraved ring inside each ornament and a raised dot at its centre.
                shape = shape * (1 - 0.55 * np.exp(-((r - 0.45 * R) / (0.35 * e)) ** 2))
                shape = np.maximum(shape, present * (1 - _smoothstep(0.1 * R, 0.1 * R + e, r)))
                better = shape > height
                height = np.where(better, shape, height)
                ink = np.where(better & (shape > 0.5), (h >> np.uint32(20)).astype(np.int64) % 2, ink)
                line = np.maximum(line, present * np.exp(-((r - 0.8 * R) / 0.12) ** 2))
        return height, ink, line

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        lam = p["stripe_mm"]
        # Stripe phase: u / lambda plus the integral of a slowly varying frequency deviation
        # (approximated by a large-scale noise), so the period drifts and never repeats exactly.
        phase = U / lam + p["stripe_chirp"] * (L / lam) * _noise(U, 0.3 * V, L, s["chirp"], 2) / (2 * np.pi)
        t = phase - np.floor(phase)
        w, e = p["stripe_width"], p["edge_mm"] / lam
        band = _smoothstep(-e, e, t) * (1 - _smoothstep(w - e, w + e, t)) + _smoothstep(1 - e, 1 + e, t)
        orn, ink, line = self._ornaments(U, V)
        # Ornaments sit between the stripes.
        orn = orn * (1 - band)
        relief = np.maximum(band, orn)
        h = p["emboss_mm"] * relief + p["micro_mm"] * _noise(U, V, 0.12, s["micro"], 3)
        # Print: paper colour with large-scale mottling; ink on the ornaments and stripes, shifted
        # by a registration error, so colour and emboss do not coincide exactly.
        sh = p["print_shift_mm"]
        porn, pink, pline = self._ornaments(U + sh, V + 0.5 * sh)
        pphase = ((U + sh) / lam
                  + p["stripe_chirp"] * (L / lam) * _noise(U + sh, 0.3 * V, L, s["chirp"], 2) / (2 * np.pi))
        pt = pphase - np.floor(pphase)
        pband = (_smoothstep(0.02, 0.05, pt) * (1 - _smoothstep(w - 0.05, w - 0.02, pt)))
        paper = np.asarray(p["paper_color"], dtype=np.float64)
        inks = np.asarray(p["ink_colors"], dtype=np.float64)
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 3)
        albedo = paper * lum[..., None] * (1 + 0.04 * _noise(U, V, 0.4, s["paper"], 2))[..., None]
        a_ink = np.where(pink >= 0, _smoothstep(0.4, 0.6, porn), 0.0)
        ink_col = np.where((pink == 1)[..., None], inks[1], inks[0])
        albedo = _lerp(albedo, ink_col, a_ink[..., None])
        albedo = _lerp(albedo, inks[2], (0.85 * pband)[..., None])
        albedo = _lerp(albedo, inks[1], (0.7 * pline * (1 - a_ink))[..., None])
        inked = np.clip(a_ink + pband, 0, 1)
        alpha = _lerp(p["alpha"], p["alpha_ink"], inked)
        return _fields(U.shape, albedo, h, alpha, p["ks"])


class _Wood:
    """Finished wood: growth rings of a log cut by a plane (distorted by noise), pores and
    along-grain streaks in the colour, a nearly flat clear coat with a sharp specular lobe."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "wood/" + k) for k in ("dist", "ring", "streak", "pore", "wave", "lum")}

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        # The log's axis runs along u at depth pith_depth below the surface, offset across the grain.
        dv = V - p["pith_offset_mm"] + p["distortion_mm"] * _noise(U / 5.0, V, 2.0, s["dist"], 2)
        depth = p["pith_depth_mm"] + 0.05 * U
        r = np.sqrt(dv * dv + depth * depth)
        # Ring spacing drifts with the radius (good and bad years) and a little along the board.
        ring = r / p["ring_mm"] + p["ring_variation"] * 6.0 * _noise(r, 0.02 * U, 6.0, s["ring"], 2)
        t = ring - np.floor(ring)
        late = _smoothstep(0.62, 0.82, t) * (1 - _smoothstep(0.93, 1.0, t))
        early = np.asarray(p["early_color"], dtype=np.float64)
        latec = np.asarray(p["late_color"], dtype=np.float64)
        streak = 1 + p["streak"] * _noise(U / 25.0, V, 0.12, s["streak"], 3)
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 2)
        f1, _, _ = _worley(U / 0.5, V / 0.06, s["pore"])
        pore = 1 - _smoothstep(0.08, 0.3, f1)
        albedo = _lerp(early, latec, late[..., None]) * (streak * lum * (1 - 0.5 * pore))[..., None]
        h = (-p["pore_depth_mm"] * pore + p["waviness_mm"] * _noise(U, V, 4.0, s["wave"], 2))
        return _fields(U.shape, albedo, h, p["alpha"], p["ks"])


class _Cloth:
    """Woven cloth: warp threads along v, weft along u, over-under in a plain or 2/2 twill
    pattern; thread colours in blocks of random widths (non-periodic), dyed unevenly."""

    def __init__(self, p, seed):
        self.p = p
        if p["weave"] not in ("plain", "twill"):
            raise BTFValueError(f"cloth weave {p['weave']!r}; expected 'plain' or 'twill'")
        self.s = {k: _salt(seed, "cloth/" + k) for k in
                  ("mu", "mv", "warp", "weft", "dye", "dye2", "thr", "twist")}

    def _warp_on_top(self, i, j):
        if self.p["weave"] == "plain":
            return ((i + j) % 2) == 0
        return ((i + j) % 4) < 2

    def _colours(self, idx, palette, salt):
        """Colour of threads ``idx``: blocks of ``block_threads`` split at a random thread into two
        runs of random palette colours."""
        B = int(self.p["block_threads"])
        blk = np.floor_divide(idx, B)
        hb = _hash(blk, 0, salt).reshape(idx.shape)
        split = (hb % np.uint32(B)).astype(np.int64)
        first = (idx - blk * B) < split
        pal = np.asarray(palette, dtype=np.float64)
        ca = pal[(hb >> np.uint32(8)) % np.uint32(len(pal))]
        cb = pal[(hb >> np.uint32(16)) % np.uint32(len(pal))]
        thread = 1 + 0.12 * (_u01(_hash(idx, 1, salt).reshape(idx.shape), 1) - 0.5)
        return np.where(first[..., None], ca, cb) * thread[..., None]

    def __call__(self, U, V):
        p, s = self.p, self.s
        P = p["pitch_mm"]
        qu = U + p["meander_mm"] * _noise(U, V, 4.0, s["mu"], 2)
        qv = V + p["meander_mm"] * _noise(U, V, 4.0, s["mv"], 2)
        xu, xv = qu / P, qv / P
        i = np.floor(xu).astype(np.int64)  # warp thread index (threads run along v)
        j = np.floor(xv).astype(np.int64)  # weft thread index (threads run along u)
        a = xu - i - 0.5                   # across the warp thread, pitch units
        b = xv - j - 0.5                   # across the weft thread
        lift, th, half = p["lift_mm"], p["thread_mm"], 0.5 * p["thread_width"]
        # Centre-line height of a thread follows the over/under states at the crossings on both
        # sides of the point, with a smooth (cosine) transition between them.
        cv = xv - 0.5
        j0 = np.floor(cv).astype(np.int64)
        fv = cv - j0
        wv = 0.5 - 0.5 * np.cos(np.pi * fv)
        z0 = np.where(self._warp_on_top(i, j0), lift, -lift)
        z1 = np.where(self._warp_on_top(i, j0 + 1), lift, -lift)
        warp_c = _lerp(z0, z1, wv)
        cu = xu - 0.5
        i0 = np.floor(cu).astype(np.int64)
        fu = cu - i0
        wu = 0.5 - 0.5 * np.cos(np.pi * fu)
        y0 = np.where(self._warp_on_top(i0, j), -lift, lift)
        y1 = np.where(self._warp_on_top(i0 + 1, j), -lift, lift)
        weft_c = _lerp(y0, y1, wu)
        prof_a = np.sqrt(np.clip(1 - (a / half) ** 2, 0, None))
        prof_b = np.sqrt(np.clip(1 - (b / half) ** 2, 0, None))
        # Ply twist: a diagonal ripple on each thread.
        tw_w = np.cos(2 * np.pi * (2.0 * xv + 1.5 * a))
        tw_f = np.cos(2 * np.pi * (2.0 * xu + 1.5 * b))
        warp_h = np.where(prof_a > 0, warp_c + th * prof_a * (1 + 0.08 * tw_w), -np.inf)
        weft_h = np.where(prof_b > 0, weft_c + th * prof_b * (1 + 0.08 * tw_f), -np.inf)
        floor = -lift - 0.2 * th
        on_warp = warp_h >= weft_h
        h = np.maximum(np.maximum(warp_h, weft_h), floor)
        col_w = self._colours(i, p["warp_palette"], s["warp"])
        col_f = self._colours(j, p["weft_palette"], s["weft"])
        L = p["large_scale_mm"]
        dye = p["dye_variation"]
        dye_c = np.stack([1 + dye * _noise(U, V, L, s["dye"], 2), 1 + 0.6 * dye * _noise(U, V, L, s["dye2"], 2),
                          1 - 0.5 * dye * _noise(U, V, L * 1.4, s["dye"] ^ 5, 2)], axis=-1)
        tw = np.where(on_warp, tw_w, tw_f)
        shade = (1 + 0.5 * p["twist"] * tw) * np.where(h > floor + 1e-9, 1.0, 0.35)
        albedo = np.where(on_warp[..., None], col_w, col_f) * dye_c * shade[..., None]
        # Tangent along the top thread: warp runs along v (the frame's y axis), weft along u (x).
        tangent = np.where(on_warp, 0.5 * np.pi, 0.0)
        return _fields(U.shape, albedo, h, p["alpha"], p["ks"], sheen=p["sheen"], tangent=tangent)


class _Fibre:
    """Chaotic fibres: many random curved strands (polylines) of varying direction and depth,
    seeded per lattice cell; the topmost strand at a point sets colour, tangent and roughness."""

    _SEGMENTS = 10

    def __init__(self, p, seed):
        self.p = p
        self.seed = int(seed)
        self.s = {k: _salt(seed, "fibre/" + k) for k in ("dir", "dens", "base", "mix")}
        self._cells: dict = {}
        self.reach = 0.5 * float(p["length_mm"][1]) + float(p["radius_mm"][1]) + 0.5 * p["cell_mm"]

    def _strands(self, cx: int, cy: int):
        key = (cx, cy)
        got = self._cells.get(key)
        if got is not None:
            return got
        p = self.p
        rng = np.random.default_rng([self.s["mix"], self.seed & _M32, cx + (1 << 24), cy + (1 << 24)])
        c = p["cell_mm"]
        centre = np.array([[(cx + 0.5) * c, (cy + 0.5) * c]])
        dens = 1 + p["density_variation"] * _noise(centre[:, 0], centre[:, 1], p["large_scale_mm"], self.s["dens"])[0]
        n = int(rng.poisson(max(p["strands_per_cell"] * dens, 0.0)))
        K = self._SEGMENTS
        p0 = (np.array([cx, cy]) + rng.random((n, 2))) * c
        field_dir = np.pi * _noise(p0[:, 0], p0[:, 1], p["large_scale_mm"], self.s["dir"])
        heading = field_dir + p["direction_spread"] * rng.standard_normal(n)
        length = rng.uniform(*p["length_mm"], size=n)
        k0 = p["curvature"] * rng.standard_normal(n)
        k1 = p["curvature"] * rng.standard_normal(n)
        sgrid = np.linspace(-0.5, 0.5, K + 1)[None, :] * length[:, None]  # arc length from p0
        # Heading along the strand: integrated curvature k0 + k1 * s (a slowly turning curve).
        ang = heading[:, None] + k0[:, None] * sgrid + 0.5 * k1[:, None] * sgrid ** 2
        ds = (length / K)[:, None]
        du = np.cos(ang[:, :-1] + 0.5 * (ang[:, 1:] - ang[:, :-1])) * ds
        dv = np.sin(ang[:, :-1] + 0.5 * (ang[:, 1:] - ang[:, :-1])) * ds
        pu = np.concatenate([np.zeros((n, 1)), np.cumsum(du, axis=1)], axis=1)
        pv = np.concatenate([np.zeros((n, 1)), np.cumsum(dv, axis=1)], axis=1)
        mid = K // 2
        pu = pu - pu[:, mid:mid + 1] + p0[:, :1]
        pv = pv - pv[:, mid:mid + 1] + p0[:, 1:]
        radius = rng.uniform(*p["radius_mm"], size=n)
        z0 = p["layer_mm"] * rng.random(n)
        pal = np.asarray(p["palette"], dtype=np.float64)
        col = pal[rng.integers(0, len(pal), size=n)] * rng.uniform(0.8, 1.15, size=(n, 1))
        at = p["alpha_t"] * rng.uniform(0.8, 1.25, size=n)
        bbox = np.stack([pu.min(1) - radius, pu.max(1) + radius, pv.min(1) - radius, pv.max(1) + radius], axis=1)
        got = (pu, pv, radius, z0, col, at, bbox)
        self._cells[key] = got
        return got

    def __call__(self, U, V):
        p = self.p
        shape = U.shape
        u = U.reshape(-1)
        v = V.reshape(-1)
        base = np.asarray(p["base_color"], dtype=np.float64)
        h = -0.01 + 0.01 * _noise(u, v, 0.3, self.s["base"], 2)
        albedo = np.broadcast_to(base, (u.size, 3)) * (1 + 0.2 * _noise(u, v, 1.0, self.s["base"] ^ 3))[:, None]
        alpha = np.full(u.size, float(p["alpha_base"]))
        alpha_b = alpha.copy()
        tangent = np.zeros(u.size)
        c = p["cell_mm"]
        ulo, uhi, vlo, vhi = u.min(), u.max(), v.min(), v.max()
        cxs = range(int(math.floor((ulo - self.reach) / c)), int(math.floor((uhi + self.reach) / c)) + 1)
        cys = range(int(math.floor((vlo - self.reach) / c)), int(math.floor((vhi + self.reach) / c)) + 1)
        parts = [self._strands(cx, cy) for cy in cys for cx in cxs]
        if parts:
            pu, pv, radius, z0, col, at, bbox = (np.concatenate([q[k] for q in parts]) for k in range(7))
            keep = np.nonzero((bbox[:, 1] >= ulo) & (bbox[:, 0] <= uhi) & (bbox[:, 3] >= vlo) & (bbox[:, 2] <= vhi))[0]
            albedo = albedo.copy()
            for k in keep:
                b = bbox[k]
                sel = np.nonzero((u >= b[0]) & (u <= b[1]) & (v >= b[2]) & (v <= b[3]))[0]
                if sel.size == 0:
                    continue
                su, sv = u[sel, None], v[sel, None]
                au, av = pu[k, :-1][None], pv[k, :-1][None]
                eu, ev = pu[k, 1:][None] - au, pv[k, 1:][None] - av
                t = np.clip(((su - au) * eu + (sv - av) * ev) / (eu * eu + ev * ev), 0, 1)
                du, dv = su - au - t * eu, sv - av - t * ev
                d2 = du * du + dv * dv
                seg = np.argmin(d2, axis=1)
                dmin2 = d2[np.arange(sel.size), seg]
                r = radius[k]
                inside = dmin2 < r * r
                cand = z0[k] + r * np.sqrt(np.clip(1 - dmin2 / (r * r), 0, None))
                top = inside & (cand > h[sel])
                if not top.any():
                    continue
                idx = sel[top]
                sg = seg[top]
                h[idx] = cand[top]
                # Darker towards the strand's edges (the cylinder turns away) and deeper strands.
                shade = 0.75 + 0.25 * np.sqrt(np.clip(1 - dmin2[top] / (r * r), 0, None))
                albedo[idx] = col[k] * shade[:, None] * (0.7 + 0.3 * z0[k] / max(p["layer_mm"], 1e-9))
                alpha[idx] = at[k]
                alpha_b[idx] = p["alpha_b"]
                # Segment direction (du, dv) in the BTF frame is (du, -dv).
                tangent[idx] = np.arctan2(-ev[0, sg], eu[0, sg])
        return _fields(shape, albedo.reshape(shape + (3,)), h.reshape(shape), alpha.reshape(shape), p["ks"],
                       alpha_b=alpha_b.reshape(shape), tangent=tangent.reshape(shape))


_GENERATORS = {"leather": _Leather, "wallpaper": _Wallpaper, "wood": _Wood, "cloth": _Cloth, "fibre": _Fibre}

#: Steepest relief (``relief_slope_deg``) a material accepts, degrees.
RELIEF_MAX_DEG = 70.0


class _Relief:
    """A family's generator with low-frequency wrinkles added to its heights.

    Two octaves of gradient noise, scaled so that the steepest slope over the first 48 mm (sampled
    every ``relief_mm / 16``) is ``relief_slope_deg``: slopes of up to about 40 degrees under a lamp
    30 degrees from the normal shade whole wrinkles, and move shading edges with the lamp, which is
    what biases a registration of scans under different lamps. Being part of the height field, the
    wrinkles also tilt the normals, cast shadows (through the horizon maps) and appear in the
    measured sample as they would on a real piece.
    """

    def __init__(self, base, p, seed):
        self.base = base
        self.scale = float(p["relief_mm"])
        self.salt = _salt(seed, "relief")
        step = self.scale / 16.0
        g = np.arange(0.0, 48.0 + step, step)
        U, V = np.meshgrid(g, g)
        r = self._raw(U, V)
        slope = np.hypot(*np.gradient(r, step))
        self.amplitude_mm = math.tan(math.radians(float(p["relief_slope_deg"]))) / float(slope.max())
        self.range_mm = (self.amplitude_mm * float(r.min()), self.amplitude_mm * float(r.max()))

    def _raw(self, U, V):
        return _noise(U, V, self.scale, self.salt, 2)

    def __call__(self, U, V):
        f = self.base(U, V)
        f["h"] = f["h"] + self.amplitude_mm * self._raw(U, V)
        return f


# --------------------------------------------------------------------------------------------
# The cached grid: heights and per-texel parameters at nodes, filled tile by tile on demand.
# --------------------------------------------------------------------------------------------

# Channels of the parameter stack; the horizon elevations (one per azimuth) follow _C_HORIZON.
_C_ALBEDO, _C_ALPHA, _C_ALPHA_B, _C_KS, _C_SHEEN, _C_TX, _C_TY = 0, 3, 4, 5, 6, 7, 8
_C_GU, _C_GV, _C_OCCL, _C_HORIZON = 9, 10, 11, 12


class _Grid:
    """Lazily filled node grid over ``[-margin, w + margin] x [-margin, h + margin]`` mm.

    Level 1 of a tile (heights and the procedural parameters) comes from the generator; level 2
    (height gradient, horizon elevations, occlusion) from the heights of the tile and its
    neighbours. Unfilled parts of the arrays are never touched, so the operating system commits
    memory only for the tiles in use.
    """

    def __init__(self, gen, size_mm, g, margin, n_az, horizon_mm, h_offset, h_lo, h_hi):
        self.gen = gen
        self.g = float(g)
        self.u0 = self.v0 = -float(margin)
        self.nx = int(math.ceil((size_mm[0] + 2 * margin) / g)) + 2
        self.ny = int(math.ceil((size_mm[1] + 2 * margin) / g)) + 2
        self.ntx = -(-self.nx // _TILE)
        self.nty = -(-self.ny // _TILE)
        self.n_az = int(n_az)
        self.h_offset, self.h_lo, self.h_hi = h_offset, h_lo, h_hi
        self.H = np.zeros((self.ny, self.nx), np.float32)
        self.S = np.zeros((self.ny, self.nx, _C_HORIZON + self.n_az), np.float32)
        self.done1 = np.zeros((self.nty, self.ntx), bool)
        self.done2 = np.zeros((self.nty, self.ntx), bool)
        # Horizon search: the distances (in nodes) along each azimuth; dense near the point, where
        # the local slope matters, then geometric out to the longest shadow that can matter.
        far = max(horizon_mm / g, 2.0)
        steps = list(np.arange(1.0, min(8.0, far + 1e-9) + 1e-9))
        while steps[-1] * 1.15 < far:
            steps.append(steps[-1] * 1.15)
        if steps[-1] < far:
            steps.append(far)
        self.steps = np.asarray(steps)
        self.reach2 = int(math.ceil(self.steps[-1])) + 2   # nodes of level 1 needed around a tile
        phi = 2 * np.pi * np.arange(self.n_az) / self.n_az
        self.az_du, self.az_dv = np.cos(phi), -np.sin(phi)   # BTF-frame azimuth -> (u, v) step

    # -- coordinates ----------------------------------------------------------------------
    def node_coords(self, u, v):
        """Fractional node coordinates, clamped into the grid (outside it, values extend the edge)."""
        gx = np.clip((np.asarray(u, np.float64) - self.u0) / self.g, 0.0, self.nx - 1.000001)
        gy = np.clip((np.asarray(v, np.float64) - self.v0) / self.g, 0.0, self.ny - 1.000001)
        return gx, gy

    # -- filling --------------------------------------------------------------------------
    def ensure(self, level: int, u, v, radius_mm: float = 0.0):
        """Fill the tiles that bilinear look-ups within ``radius_mm`` of points ``(u, v)`` touch."""
        gx, gy = self.node_coords(np.ravel(u), np.ravel(v))
        self._ensure_nodes(level, gx, gy, radius_mm / self.g + 1.0)

    def _ensure_nodes(self, level, gx, gy, radius_nodes):
        done = self.done1 if level == 1 else self.done2
        if gx.size == 0:
            return
        # Tile range of each point's box [g - r, g + r + 1] (the +1: the bilinear neighbour).
        tx0 = (np.clip(gx - radius_nodes, 0, self.nx - 1) // _TILE).astype(np.intp)
        tx1 = (np.clip(gx + radius_nodes + 1, 0, self.nx - 1) // _TILE).astype(np.intp)
        ty0 = (np.clip(gy - radius_nodes, 0, self.ny - 1) // _TILE).astype(np.intp)
        ty1 = (np.clip(gy + radius_nodes + 1, 0, self.ny - 1) // _TILE).astype(np.intp)
        need = np.zeros_like(done)
        for dy in range(int((ty1 - ty0).max()) + 1):
            for dx in range(int((tx1 - tx0).max()) + 1):
                need[np.minimum(ty0 + dy, ty1), np.minimum(tx0 + dx, tx1)] = True
        for ty, tx in np.argwhere(need & ~done):
            (self._fill1 if level == 1 else self._fill2)(int(ty), int(tx))

    def _tile_slices(self, ty, tx):
        return (slice(ty * _TILE, min((ty + 1) * _TILE, self.ny)), slice(tx * _TILE, min((tx + 1) * _TILE, self.nx)))

    def _fill1(self, ty, tx):
        sy, sx = self._tile_slices(ty, tx)
        U, V = np.meshgrid(self.u0 + self.g * np.arange(sx.start, sx.stop),
                           self.v0 + self.g * np.arange(sy.start, sy.stop))
        f = self.gen(U, V)
        self.H[sy, sx] = np.clip(f["h"] + self.h_offset, self.h_lo, self.h_hi)
        S = self.S[sy, sx]
        S[..., _C_ALBEDO:_C_ALBEDO + 3] = np.clip(f["albedo"], 0.0, 1.0)
        S[..., _C_ALPHA] = np.clip(f["alpha"], 0.02, 1.0)
        S[..., _C_ALPHA_B] = np.clip(f["alpha_b"], 0.02, 1.0)
        S[..., _C_KS] = np.clip(f["ks"], 0.0, None)
        S[..., _C_SHEEN] = np.clip(f["sheen"], 0.0, None)
        S[..., _C_TX] = np.cos(f["tangent"])
        S[..., _C_TY] = np.sin(f["tangent"])
        self.done1[ty, tx] = True

    def _fill2(self, ty, tx):
        sy, sx = self._tile_slices(ty, tx)
        r = self.reach2
        ty0, ty1 = max(0, (sy.start - r) // _TILE), min(self.nty - 1, (sy.stop - 1 + r) // _TILE)
        tx0, tx1 = max(0, (sx.start - r) // _TILE), min(self.ntx - 1, (sx.stop - 1 + r) // _TILE)
        for j in range(ty0, ty1 + 1):
            for i in range(tx0, tx1 + 1):
                if not self.done1[j, i]:
                    self._fill1(j, i)
        # Heights of the tile plus r nodes around it; beyond the grid the edge value continues.
        y0, y1, x0, x1 = sy.start - r, sy.stop + r, sx.start - r, sx.stop + r
        Hx = self.H[max(y0, 0):min(y1, self.ny), max(x0, 0):min(x1, self.nx)]
        Hx = np.pad(Hx, ((max(0, -y0), max(0, y1 - self.ny)), (max(0, -x0), max(0, x1 - self.nx))), mode="edge")
        ny, nx = sy.stop - sy.start, sx.stop - sx.start
        h0 = Hx[r:r + ny, r:r + nx]
        S = self.S[sy, sx]
        g = self.g
        # Central differences; y of the BTF frame is -v, which the normal's sign takes care of.
        S[..., _C_GU] = (Hx[r:r + ny, r + 1:r + nx + 1] - Hx[r:r + ny, r - 1:r + nx - 1]) / np.float32(2 * g)
        S[..., _C_GV] = (Hx[r + 1:r + ny + 1, r:r + nx] - Hx[r - 1:r + ny - 1, r:r + nx]) / np.float32(2 * g)
        occl = np.zeros((ny, nx), np.float32)
        f32 = np.float32
        for a in range(self.n_az):
            best = np.full((ny, nx), -np.inf, np.float32)
            for t in self.steps:
                # Bilinear sample of the heights at a fixed offset: four shifted windows.
                ou, ov = t * self.az_du[a], t * self.az_dv[a]
                iu, iv = math.floor(ou), math.floor(ov)
                fu, fv = ou - iu, ov - iv
                ya, xa = r + iv, r + iu
                w00 = Hx[ya:ya + ny, xa:xa + nx]
                w01 = Hx[ya:ya + ny, xa + 1:xa + 1 + nx]
                w10 = Hx[ya + 1:ya + 1 + ny, xa:xa + nx]
                w11 = Hx[ya + 1:ya + 1 + ny, xa + 1:xa + 1 + nx]
                hs = w00 * f32((1 - fu) * (1 - fv))
                hs += w01 * f32(fu * (1 - fv))
                hs += w10 * f32((1 - fu) * fv)
                hs += w11 * f32(fu * fv)
                hs -= h0
                hs *= f32(1 / (t * g))
                np.maximum(best, hs, out=best)
            elev = np.arctan(best)
            S[..., _C_HORIZON + a] = elev
            occl += np.sin(np.maximum(elev, 0.0)) ** 2
        # Cosine-weighted fraction of the hemisphere that the relief blocks.
        S[..., _C_OCCL] = occl / self.n_az
        self.done2[ty, tx] = True

    # -- look-ups -------------------------------------------------------------------------
    def corners(self, u, v):
        gx, gy = self.node_coords(u, v)
        x0 = gx.astype(np.intp)
        y0 = gy.astype(np.intp)
        return y0 * self.nx + x0, gx - x0, gy - y0

    def height(self, u, v):
        """Bilinear heights (float64) at (u, v); level 1 must be filled there."""
        i, fx, fy = self.corners(u, v)
        H = self.H.reshape(-1)
        a = H[i]
        b = H[i + 1]
        c = H[i + self.nx]
        d = H[i + self.nx + 1]
        ab = a + (b - a) * fx
        return ab + ((c + (d - c) * fx) - ab) * fy

    def params(self, u, v, dtype=np.float64, channels=slice(None)):
        """Bilinear parameter stack (m, C) at (u, v); the levels holding ``channels`` must be
        filled there."""
        i, fx, fy = self.corners(u, v)
        S = self.S.reshape(-1, self.S.shape[-1])[:, channels]
        fx = fx.astype(dtype)[:, None]
        fy = fy.astype(dtype)[:, None]
        a = S[i].astype(dtype, copy=False)
        b = S[i + 1].astype(dtype, copy=False)
        ab = a + (b - a) * fx
        c = S[i + self.nx].astype(dtype, copy=False)
        d = S[i + self.nx + 1].astype(dtype, copy=False)
        cd = c + (d - c) * fx
        return ab + (cd - ab) * fy


# --------------------------------------------------------------------------------------------
# Directions
# --------------------------------------------------------------------------------------------


def _unit_rows(d, m: int | None, name: str) -> np.ndarray:
    """``d`` as unit row vectors (m, 3) (a single (3,) is broadcast to m rows)."""
    a = np.asarray(d, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3 or (m is not None and a.shape[0] not in (1, m)):
        want = "(3,) or (m, 3)" if m is not None else "(n, 3)"
        raise BTFValueError(f"{name} has shape {np.shape(d)}; expected {want}"
                            + (f" with m = {m}" if m is not None else ""))
    r = np.linalg.norm(a, axis=1, keepdims=True)
    if not np.all(np.isfinite(a)) or np.any(r == 0):
        raise BTFValueError(f"{name}: directions must be finite and non-zero")
    a = a / r
    if m is not None and a.shape[0] != m:
        a = np.broadcast_to(a, (m, 3))
    return a


class _Light:
    """What the shading needs of a set of light directions, computed once per call."""

    def __init__(self, L, n_az: int, soft_rad: float):
        self.L = L
        lz = L[:, 2]
        self.valid = lz > 0
        self.lz = np.maximum(lz, 0.0)
        elev = np.arcsin(np.clip(lz, -1.0, 1.0))
        # Soft shadow: visibility = clip((elev_light - elev_horizon) / soft + 1/2, 0, 1); a light
        # below the horizon gets an offset of -inf, hence visibility 0.
        self.offset = np.where(self.valid, elev / soft_rad + 0.5, -1e30)
        self.inv_soft = 1.0 / soft_rad
        a = np.mod(np.arctan2(L[:, 1], L[:, 0]) / (2 * np.pi) * n_az, n_az)
        a0 = np.floor(a).astype(np.intp) % n_az
        self.a0, self.a1, self.w1 = a0, (a0 + 1) % n_az, a - np.floor(a)

    def azimuth_matrix(self, n_az: int) -> np.ndarray:
        """(n_az, n) weights that interpolate horizon elevations to the lights' azimuths, scaled by
        -1 / soft so that ``elev @ W + offset`` is the unclipped visibility."""
        n = self.L.shape[0]
        W = np.zeros((n_az, n))
        cols = np.arange(n)
        np.add.at(W, (self.a0, cols), 1 - self.w1)
        np.add.at(W, (self.a1, cols), self.w1)
        return -W * self.inv_soft


# --------------------------------------------------------------------------------------------
# The material
# --------------------------------------------------------------------------------------------


def _rebuild(family, seed, size_mm, params):
    return Material(family, seed, size_mm, params)


@dataclass(frozen=True)
class Material:
    """A procedural material sample with a true, evaluable ABRDF.

    Build one with :func:`make_material`. Everything is deterministic for ``(family, seed,
    params)``; a larger ``size_mm`` extends the same infinite material (the sample is the
    rectangle ``[0, w] x [0, h]`` mm of it).

    Attributes
    ----------
    family : str
        One of :data:`FAMILIES`.
    seed : int
    size_mm : (float, float)
        Width (along u) and height (along v) of the whole sample, mm.
    params : dict
        Every generator parameter (JSON-serialisable): the family defaults updated by overrides.
    height_range : (float, float)
        Bounds of the height field, mm (heights are clipped to them; the mean is about 0).

    Notes
    -----
    Heights and parameter maps are cached on a grid of pitch ``params["grid_mm"]`` (4 bytes for
    the height and ``4 * (12 + n_azimuths)`` bytes of parameters per node, committed only where
    tiles are used: 150-200 MB for a fully used 51.2 mm sample at 0.05 mm). Pickling sends only
    the parameters; a worker rebuilds its own cache.

    Examples
    --------
    >>> m = make_material("cloth", seed=3, size_mm=(20.0, 20.0))
    >>> m.albedo([1.0], [2.0]).shape
    (1, 3)
    """

    family: str
    seed: int
    size_mm: tuple
    params: dict
    _state: dict = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise BTFValueError(f"material family {self.family!r}; expected one of {', '.join(FAMILIES)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise BTFValueError(f"material seed {self.seed!r}; expected a non-negative integer")
        try:
            w, h = (float(x) for x in self.size_mm)
        except (TypeError, ValueError):
            raise BTFValueError(f"material size_mm {self.size_mm!r}; expected (width, height) in mm") from None
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise BTFValueError(f"material size_mm ({w}, {h}); expected two positive finite sizes in mm")
        full = family_defaults(self.family)
        unknown = sorted(set(self.params) - set(full))
        if unknown:
            raise BTFValueError(f"{self.family} material: unknown parameter(s) {', '.join(unknown)}; "
                                f"expected some of {', '.join(sorted(full))}")
        full.update(_plain(dict(self.params)))
        if not full["grid_mm"] > 0 or int(full["n_azimuths"]) < 4 or int(full["parallax_steps"]) < 1:
            raise BTFValueError(f"{self.family} material: grid_mm {full['grid_mm']!r} must be > 0, n_azimuths "
                                f"{full['n_azimuths']!r} >= 4, parallax_steps {full['parallax_steps']!r} >= 1")
        if not full["shadow_soft_deg"] > 0:
            raise BTFValueError(f"{self.family} material: shadow_soft_deg {full['shadow_soft_deg']!r}; expected > 0")
        if not (0.0 <= float(full["relief_slope_deg"]) <= RELIEF_MAX_DEG and float(full["relief_mm"]) > 0):
            raise BTFValueError(f"{self.family} material: relief_slope_deg {full['relief_slope_deg']!r} must lie in "
                                f"[0, {RELIEF_MAX_DEG:g}] degrees and relief_mm {full['relief_mm']!r} be > 0")
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "size_mm", (w, h))
        object.__setattr__(self, "params", full)
        gen = _GENERATORS[self.family](full, self.seed)
        relief = _Relief(gen, full, self.seed) if float(full["relief_slope_deg"]) > 0 else None
        if relief is not None:
            gen = relief
        # Height offset (so the mean surface is z = 0) and bounds, from fixed clusters of points in
        # the first 48 mm: independent of size_mm, so a larger sample extends a smaller one.
        rng = np.random.default_rng([_salt(self.seed, "stats/" + self.family), 7])
        g = float(full["grid_mm"])
        grid = (np.arange(24) * g)
        raw = []
        for ou, ov in rng.uniform(0.0, 48.0, size=(16, 2)):
            U, V = np.meshgrid(ou + grid, ov + grid)
            raw.append(np.asarray(gen(U, V)["h"]).ravel())
        raw = np.concatenate(raw)
        offset = -float(raw.mean())
        lo, hi = float(raw.min()) + offset, float(raw.max()) + offset
        pad = 0.2 * (hi - lo) + 1e-4
        lo, hi = lo - pad, hi + pad
        if relief is not None:
            # The clusters are too small to see the wrinkles' range: theirs is known.
            r_lo, r_hi = relief.range_mm
            lo, hi = lo + 1.2 * min(r_lo, 0.0), hi + 1.2 * max(r_hi, 0.0)
        horizon = float(np.clip((hi - lo) * math.tan(math.radians(80.0)), 0.3, 3.0))
        margin = min(horizon + max(-lo, hi) * _MAX_TAN_VIEW + 3 * g, 8.0)
        object.__setattr__(self, "_state", {"gen": gen, "offset": offset, "range": (lo, hi),
                                            "horizon_mm": horizon, "margin": margin, "grid": None})

    def __reduce__(self):
        return (_rebuild, (self.family, self.seed, self.size_mm, self.params))

    def __hash__(self):
        return hash((self.family, self.seed, self.size_mm, repr(sorted(self.params.items()))))

    # -- internals ------------------------------------------------------------------------
    @property
    def height_range(self) -> tuple:
        return self._state["range"]

    @property
    def _grid(self) -> _Grid:
        st = self._state
        if st["grid"] is None:
            p = self.params
            st["grid"] = _Grid(st["gen"], self.size_mm, p["grid_mm"], st["margin"], p["n_azimuths"],
                               st["horizon_mm"], st["offset"], *st["range"])
        return st["grid"]

    @property
    def _aniso(self) -> bool:
        return self.family == "fibre"

    @property
    def _has_sheen(self) -> bool:
        return self.family == "cloth"

    def _positions(self, u, v):
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        if u.shape != v.shape:
            raise BTFValueError(f"u has {u.size} values, v {v.size}; expected equal counts")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
            raise BTFValueError("u, v must be finite (mm)")
        return u, v

    def _hits(self, u, v, view):
        """Parallax search: where the view rays through (u, v, 0) first meet the height field.

        ``view`` is (k, 3) with z > 0. Returns hit positions (hu, hv) in mm (float64).
        """
        grid = self._grid
        lo, hi = self.height_range
        oz = np.maximum(view[:, 2], 1e-12)
        du, dv = view[:, 0] / oz, -view[:, 1] / oz     # (u, v) shift per mm of height
        tan = np.hypot(du, dv)
        over = tan > _MAX_TAN_VIEW
        if np.any(over):
            s = np.where(over, _MAX_TAN_VIEW / np.maximum(tan, 1e-300), 1.0)
            du, dv, tan = du * s, dv * s, tan * s
        hu, hv = u.copy(), v.copy()
        grid.ensure(1, u, v, max(-lo, hi) * (float(tan.max()) if tan.size else 0.0))
        # Steps sized so that a step moves the ray by at most a quarter grid cell sideways: a
        # linear search misses grazing crossings thinner than about a step.
        nmax = int(self.params["parallax_steps"])
        n = np.clip(np.ceil((hi - lo) * tan / (0.25 * grid.g)), 1, nmax).astype(np.int64)
        idx = np.nonzero(tan > 1e-12)[0]     # a vertical ray hits straight below: (u, v) itself
        if idx.size == 0:
            return hu, hv
        u, v, du, dv, n = u[idx], v[idx], du[idx], dv[idx], n[idx]
        dz = (hi - lo) / n
        f_of = lambda z, k: z - grid.height(u[k] + z * du[k], v[k] + z * dv[k])
        za = np.full(idx.size, hi + 1e-9)
        fa = f_of(za, slice(None))
        zb = np.empty(idx.size)
        fb = np.empty(idx.size)
        act = np.arange(idx.size)
        step = 1
        while act.size:
            z = hi - step * dz[act]
            f = f_of(z, act)
            hit = (f <= 0) | (step >= n[act])
            h_i = act[hit]
            zb[h_i] = z[hit]
            fb[h_i] = np.minimum(f[hit], 0.0)
            miss = ~hit
            za[act[miss]] = z[miss]
            fa[act[miss]] = f[miss]
            act = act[miss]
            step += 1
        # Illinois regula falsi inside the bracket (f(za) > 0 >= f(zb)).
        side = np.zeros(idx.size, np.int8)
        zs = zb.copy()
        for _ in range(6):
            den = fb - fa
            zs = np.where(den < 0, za - fa * (zb - za) / np.where(den < 0, den, -1.0), zb)
            fs = f_of(zs, slice(None))
            up = fs > 0
            # Illinois: halve the stale end's value when the same end is replaced twice.
            fb = np.where(up & (side == 1), 0.5 * fb, fb)
            fa = np.where(~up & (side == -1), 0.5 * fa, fa)
            za, fa = np.where(up, zs, za), np.where(up, fs, fa)
            zb, fb = np.where(up, zb, zs), np.where(up, fb, np.minimum(fs, 0.0))
            side = np.where(up, 1, -1).astype(np.int8)
        hu[idx] = u + zs * du
        hv[idx] = v + zs * dv
        return hu, hv

    def _hit_params(self, hu, hv, view, dtype):
        """Per-hit shading quantities (dict of arrays with a leading axis k) from the maps at the
        hit points ``(hu, hv)`` and the view directions ``view`` (k, 3)."""
        grid = self._grid
        grid.ensure(2, hu, hv)
        P = grid.params(hu, hv, dtype)
        p = self.params
        n = np.empty((P.shape[0], 3), dtype)
        n[:, 0] = -P[:, _C_GU]
        n[:, 1] = P[:, _C_GV]
        n[:, 2] = 1.0
        n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
        V = view.astype(dtype, copy=False)
        nv = np.maximum(np.einsum("ij,ij->i", n, V), 1e-3)
        albedo = P[:, _C_ALBEDO:_C_ALBEDO + 3]
        ks = P[:, _C_KS]
        f0 = float(p["f0"])
        hp = {"n": n, "nv": nv, "alb": albedo * dtype(1 / np.pi), "fa": ks * dtype(f0), "fb": ks * dtype(1 - f0),
              "kappa": dtype(p["interreflection"]) * P[:, _C_OCCL] * albedo.mean(axis=1),
              "elev": P[:, _C_HORIZON:]}
        if self._aniso:
            # Tangent frame: the stored in-plane direction, made orthogonal to the normal.
            t = np.zeros_like(n)
            t[:, 0] = P[:, _C_TX]
            t[:, 1] = P[:, _C_TY]
            t -= np.einsum("ij,ij->i", t, n)[:, None] * n
            t /= np.maximum(np.sqrt(np.einsum("ij,ij->i", t, t)), 1e-12)[:, None]
            b = np.cross(n, t)
            at, ab = P[:, _C_ALPHA], P[:, _C_ALPHA_B]
            vt, vb = np.einsum("ij,ij->i", t, V), np.einsum("ij,ij->i", b, V)
            g1v = 2 * nv / (nv + np.sqrt(at * at * vt * vt + ab * ab * vb * vb + nv * nv))
            hp.update(t=t, b=b, at2=at * at, ab2=ab * ab, dnorm=dtype(1 / np.pi) / (at * ab),
                      iat2=1 / (at * at), iab2=1 / (ab * ab))
        else:
            a2 = P[:, _C_ALPHA] ** 2
            g1v = 2 * nv / (nv + np.sqrt(a2 + (1 - a2) * nv * nv))
            hp.update(a2=a2, a2m1=a2 - 1, one_m_a2=1 - a2, dnorm=a2 * dtype(1 / np.pi))
        hp["cv"] = g1v / (4 * nv)
        if self._has_sheen:
            hp["sheen"] = P[:, _C_SHEEN:_C_SHEEN + 1] * (0.5 + 0.5 * albedo)
        return hp

    def _lobes(self, hp, NL, NH, q5, VIS, lz, TL=None, BL=None, TH=None, BH=None):
        """Per-element diffuse factor, specular value and sheen value (``None`` without sheen).

        ``hp`` entries broadcast against the element arrays (shape (k,) with (k,) elements, or
        (k, 1) with (k, nl)); ``NL``, ``NH`` and the tangent products are overwritten.
        """
        np.maximum(NL, 0, out=NL)
        np.maximum(NH, 0, out=NH)
        if self._aniso:
            x = TH * TH
            x *= hp["iat2"]
            y = BH * BH
            y *= hp["iab2"]
            x += y
            y = np.multiply(NH, NH, out=y)
            x += y
            x *= x
            D = np.divide(hp["dnorm"], x, out=x)
            s = np.multiply(TL, TL, out=TL)
            s *= hp["at2"]
            y = np.multiply(BL, BL, out=BL)
            y *= hp["ab2"]
            s += y
            y = np.multiply(NL, NL, out=y)
            s += y
        else:
            x = NH * NH
            x *= hp["a2m1"]
            x += 1
            x *= x
            D = np.divide(hp["dnorm"], x, out=x)
            s = NL * NL
            s *= hp["one_m_a2"]
            s += hp["a2"]
        np.sqrt(s, out=s)
        s += NL
        # G1(l) = 2 NL / s; s >= alpha > 0 (iso), and s > 0 when NL = 0 (aniso).
        np.divide(NL, s, out=s)
        spec = np.multiply(D, s, out=D)
        spec *= 2
        F = q5 * hp["fb"]
        F += hp["fa"]
        spec *= F
        spec *= hp["cv"]
        spec *= VIS
        sheen = None
        if self._has_sheen:
            # Charlie sheen (Estevez & Kulla 2017) with roughness 1/2: D = 2 / pi (1 - NH^2),
            # Neubelt's visibility 1 / (4 (NL + NV - NL NV)); times NL for the ABRDF.
            nv = hp["nv"]
            d = np.multiply(NH, NH, out=NH)
            np.subtract(1, d, out=d)
            den = NL * (1 - nv)
            den += nv
            den *= 4 * np.pi / 2
            sheen = np.divide(d, den, out=d)
            sheen *= NL
            sheen *= VIS
        diff = np.multiply(NL, VIS, out=NL)
        diff += hp["kappa"] * lz
        return diff, spec, sheen

    # -- public API -----------------------------------------------------------------------
    def height(self, u, v) -> np.ndarray:
        """Height of the relief above the reference plane at top-down positions (u, v).

        Parameters
        ----------
        u, v : (m,) array_like of float
            Positions, mm.

        Returns
        -------
        h : (m,) ndarray of float64
            Heights, mm (bilinear in the cached grid; the mean surface is z = 0).

        Examples
        --------
        >>> m = make_material("wood", size_mm=(10.0, 10.0))
        >>> bool(abs(m.height([5.0], [5.0])[0]) < 0.05)
        True
        """
        u, v = self._positions(u, v)
        self._grid.ensure(1, u, v)
        return self._grid.height(u, v)

    def maps(self, u, v) -> dict:
        """Per-texel parameters at surface positions (u, v) (no parallax), bilinear in the cache.

        Returns
        -------
        maps : dict of ndarray
            ``height`` (m,) mm; ``albedo`` (m, 3) linear RGB; ``alpha``, ``alpha_b`` (m,) GGX
            roughness along / across ``tangent`` (equal except for fibre); ``specular`` (m,)
            weight of the GGX lobe; ``sheen`` (m,); ``tangent`` (m, 3) and ``normal`` (m, 3) unit
            vectors in the BTF frame; ``occlusion`` (m,) fraction of the cosine-weighted
            hemisphere the relief blocks; ``horizon`` (m, n_azimuths) horizon elevations, radians,
            at azimuths ``2 pi k / n_azimuths`` of the BTF frame.
        """
        u, v = self._positions(u, v)
        g = self._grid
        g.ensure(2, u, v)
        P = g.params(u, v)
        n = np.stack([-P[:, _C_GU], P[:, _C_GV], np.ones(u.size)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        t = np.stack([P[:, _C_TX], P[:, _C_TY], np.zeros(u.size)], axis=1)
        t -= np.sum(t * n, axis=1, keepdims=True) * n
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        return {"height": g.height(u, v), "albedo": P[:, :3].copy(), "alpha": P[:, _C_ALPHA].copy(),
                "alpha_b": P[:, _C_ALPHA_B].copy(), "specular": P[:, _C_KS].copy(), "sheen": P[:, _C_SHEEN].copy(),
                "tangent": t, "normal": n, "occlusion": P[:, _C_OCCL].copy(), "horizon": P[:, _C_HORIZON:].copy()}

    def albedo(self, u, v) -> np.ndarray:
        """Diffuse albedo (m, 3), linear RGB, at surface positions (u, v) mm (no parallax).

        Examples
        --------
        >>> m = make_material("cloth", size_mm=(10.0, 10.0))
        >>> bool(np.all(m.albedo([1.0, 2.0], [3.0, 4.0]) <= 1.0))
        True
        """
        u, v = self._positions(u, v)
        g = self._grid
        g.ensure(1, u, v)
        return g.params(u, v, channels=slice(_C_ALBEDO, _C_ALBEDO + 3))

    def normal(self, u, v) -> np.ndarray:
        """Unit normals (m, 3) of the height field in the BTF frame at positions (u, v) mm."""
        return self.maps(u, v)["normal"]

    def roughness(self, u, v) -> np.ndarray:
        """GGX alpha (m,) at positions (u, v) mm (along the tangent for fibre)."""
        return self.maps(u, v)["alpha"]

    def hit_point(self, u, v, view) -> tuple:
        """The surface point a camera in direction ``view`` sees at top-down position (u, v).

        The view ray through ``(u, v, 0)`` is followed down from above the highest relief; the
        first crossing of the height field is found by a linear search (steps of at most half a
        grid cell sideways) refined by regula falsi. A raised point at height z seen from
        direction o appears at ``(u, v) = (u' - z o_x / o_z, v' + z o_y / o_z)``.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down positions, mm.
        view : (3,) or (m, 3) array_like of float
            Directions towards the camera, BTF frame, z > 0.

        Returns
        -------
        hu, hv, hz : (m,) ndarrays of float64
            Hit position (mm) and its height (mm).

        Examples
        --------
        >>> m = make_material("wallpaper", size_mm=(20.0, 20.0))
        >>> hu, hv, hz = m.hit_point([10.0], [10.0], [0.0, 0.0, 1.0])
        >>> float(hu[0]), float(hv[0])
        (10.0, 10.0)
        """
        u, v = self._positions(u, v)
        V = _unit_rows(view, u.size, "view")
        if np.any(V[:, 2] <= 0):
            raise BTFValueError("hit_point: view directions must have z > 0")
        hu, hv = self._hits(u, v, V)
        return hu, hv, self.height(hu, hv)

    def visibility(self, u, v, light) -> np.ndarray:
        """Soft self-shadowing factor (m,) in [0, 1] of the light at surface points (u, v) mm.

        From the horizon maps: the horizon elevation along the light's azimuth (interpolated
        between the ``n_azimuths`` precomputed ones) against the light's elevation, with a
        linear terminator ``shadow_soft_deg`` wide. 0 for a light with z <= 0.
        """
        u, v = self._positions(u, v)
        L = _unit_rows(light, u.size, "light")
        p = self.params
        lt = _Light(L, int(p["n_azimuths"]), math.radians(p["shadow_soft_deg"]))
        self._grid.ensure(2, u, v)
        elev = self._grid.params(u, v)[:, _C_HORIZON:]
        return self._vis_pairs(elev, lt)

    def _vis_pairs(self, elev, lt):
        r = np.arange(elev.shape[0])
        e = elev[r, lt.a0] * (1 - lt.w1) + elev[r, lt.a1] * lt.w1
        return np.clip(lt.offset - e * lt.inv_soft, 0.0, 1.0)

    def shadow_march(self, u, v, light, step_mm: float | None = None) -> np.ndarray:
        """Reference hard shadow test (m,) of surface points (u, v): 1 lit, 0 shadowed.

        Marches the height grid from the surface point towards the light in steps of
        ``step_mm`` (default half a grid cell) out to the horizon-map distance. For checking
        :meth:`visibility`, which the ABRDF uses; slow.
        """
        u, v = self._positions(u, v)
        L = _unit_rows(light, u.size, "light")
        g = self._grid
        step = 0.5 * g.g if step_mm is None else float(step_mm)
        far = self._state["horizon_mm"]
        g.ensure(1, u, v, far + step)
        h0 = g.height(u, v)
        lxy = np.maximum(np.hypot(L[:, 0], L[:, 1]), 1e-12)
        du, dv = L[:, 0] / lxy, -L[:, 1] / lxy
        rise = L[:, 2] / lxy
        lit = L[:, 2] > 0
        for t in np.arange(step, far + 1e-9, step):
            lit &= g.height(u + t * du, v + t * dv) <= h0 + t * rise + 1e-9
        return lit.astype(np.float64)

    def evaluate(self, u, v, light, view, *, shadows: bool = True, parallax: bool = True) -> np.ndarray:
        """True ABRDF values for per-point light and view directions.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down positions, mm (e.g. texel centres ``(x + 0.5) * pitch``).
        light, view : (3,) or (m, 3) array_like of float
            Directions from the surface towards the light and the camera, BTF frame (x = +u,
            y = -v, z = normal); normalised here.
        shadows : bool
            False leaves out self-shadowing (visibility 1), for comparisons.
        parallax : bool
            False shades the point at (u, v) itself instead of the view ray's hit point.

        Returns
        -------
        values : (m, 3) ndarray of float64
            Linear RGB ``f_r * max(0, n . l) * V`` (+ interreflection); 0 where the light or the
            view has z <= 0. A white Lambertian facing the light gives 1 / pi.

        Examples
        --------
        >>> m = make_material("wood", size_mm=(10.0, 10.0))
        >>> m.evaluate([5.0], [5.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
        array([[0., 0., 0.]])
        """
        u, v = self._positions(u, v)
        m = u.size
        L = _unit_rows(light, m, "light")
        V = _unit_rows(view, m, "view")
        out = np.zeros((m, 3))
        p = self.params
        n_az, soft = int(p["n_azimuths"]), math.radians(p["shadow_soft_deg"])
        for s in range(0, m, _POINT_BLOCK):
            e = min(m, s + _POINT_BLOCK)
            ok = np.nonzero((L[s:e, 2] > 0) & (V[s:e, 2] > 0))[0] + s
            if ok.size == 0:
                continue
            uu, vv, LL, VV = u[ok], v[ok], L[ok], V[ok]
            hu, hv = self._hits(uu, vv, VV) if parallax else (uu, vv)
            hp = self._hit_params(hu, hv, VV, np.float64)
            lt = _Light(LL, n_az, soft)
            Hh = LL + VV
            Hh /= np.linalg.norm(Hh, axis=1, keepdims=True)
            q5 = (1 - np.clip(np.einsum("ij,ij->i", VV, Hh), 0, 1)) ** 5
            vis = self._vis_pairs(hp["elev"], lt) if shadows else np.where(lt.valid, 1.0, 0.0)
            dot = lambda a, b: np.einsum("ij,ij->i", a, b)
            n = hp["n"]
            extra = {}
            if self._aniso:
                extra = dict(TL=dot(hp["t"], LL), BL=dot(hp["b"], LL), TH=dot(hp["t"], Hh), BH=dot(hp["b"], Hh))
            diff, spec, sheen = self._lobes(hp, dot(n, LL), dot(n, Hh), q5, vis, lt.lz, **extra)
            val = diff[:, None] * hp["alb"] + spec[:, None]
            if sheen is not None:
                val += sheen[:, None] * hp["sheen"]
            out[ok] = val
        return out

    def evaluate_grid(self, u, v, lights, views, *, shadows: bool = True, parallax: bool = True,
                      dtype=np.float64, progress=None) -> np.ndarray:
        """True ABRDF values at texels for every (view, light) pair: the rows of a BTF.

        The view ray's hit point depends only on (texel, view) and the shadowing only on (hit
        point, light), so hit points and their parameters are found once per (texel, view) and
        all lights are shaded at once with matrix products; results equal :meth:`evaluate` to
        rounding. Internally blocks of 512 texels (about 0.4 GB of temporaries and output for
        Dome I in float64); the result itself is ``m * nv * nl * 3`` values.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down texel positions, mm.
        lights : (nl, 3) array_like of float
            Light directions, BTF frame (normalised here).
        views : (nv, 3) array_like of float
            View directions, BTF frame.
        shadows, parallax : bool
            As in :meth:`evaluate`.
        dtype : numpy float type
            Of the computation and the result: float64 (default) or float32 (half the memory,
            about 1.7 times faster, relative errors up to ~1e-3 at the peaks of sharp lobes).
        progress : callable ``progress(done, total)``, optional
            Called after each block of texels.

        Returns
        -------
        values : (m, nv, nl, 3) ndarray
            Linear RGB; ``values.reshape(m, nv * nl, 3)`` has the BTF's row order (view-major,
            light fastest). 0 where a light or view has z <= 0.

        Examples
        --------
        >>> from btf_core.sampling import small_sampling
        >>> s = small_sampling(0)
        >>> m = make_material("leather", size_mm=(12.8, 12.8))
        >>> m.evaluate_grid([1.0, 2.0], [1.0, 1.0], s.vectors, s.vectors).shape
        (2, 7, 7, 3)
        """
        dtype = np.dtype(dtype).type
        if dtype not in (np.float32, np.float64):
            raise BTFValueError(f"evaluate_grid: dtype {dtype!r}; expected float32 or float64")
        u, v = self._positions(u, v)
        L = _unit_rows(lights, None, "lights")
        V = _unit_rows(views, None, "views")
        m, nl, nv = u.size, L.shape[0], V.shape[0]
        out = np.zeros((m, nv, nl, 3), dtype)
        p = self.params
        n_az = int(p["n_azimuths"])
        lt = _Light(L, n_az, math.radians(p["shadow_soft_deg"]))
        Wvis = lt.azimuth_matrix(n_az).astype(dtype)
        voff = lt.offset.astype(dtype)
        valid_l = lt.valid.astype(dtype)
        lz = lt.lz.astype(dtype)
        Lt = L.T.astype(dtype).copy()
        good_v = np.nonzero(V[:, 2] > 0)[0]
        # Per view: half vectors and the Fresnel factor (1 - v.h)^5 of every light.
        Hv, Q5 = {}, {}
        for j in good_v:
            H = L + V[j]
            H /= np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-300)
            Hv[j] = H.T.astype(dtype).copy()
            Q5[j] = ((1 - np.clip(H @ V[j], 0, 1)) ** 5).astype(dtype)
        # Texels per shading block: keeps the (block, nl) temporaries inside the CPU caches.
        kb = max(16, min(_GRID_TEXELS, (1 << 15) // max(nl, 1)))
        for s in range(0, m, _GRID_TEXELS):
            e = min(m, s + _GRID_TEXELS)
            k = e - s
            if good_v.size:
                # Rays ordered view-major, so that each view's rays are a contiguous block.
                ru = np.tile(u[s:e], good_v.size)
                rv = np.tile(v[s:e], good_v.size)
                rV = np.repeat(V[good_v], k, axis=0)
                hu, hv = self._hits(ru, rv, rV) if parallax else (ru, rv)
                hp_all = self._hit_params(hu, hv, rV, dtype)
                scalars = [key for key, a in hp_all.items() if a.ndim == 1]
            for jj, j in enumerate(good_v):
                for b0 in range(0, k, kb):
                    b1 = min(k, b0 + kb)
                    rows = slice(jj * k + b0, jj * k + b1)
                    hp = {key: hp_all[key][rows, None] for key in scalars}
                    n = hp_all["n"][rows]
                    NL = n @ Lt
                    NH = n @ Hv[j]
                    if shadows:
                        VIS = hp_all["elev"][rows] @ Wvis
                        VIS += voff
                        np.clip(VIS, 0, 1, out=VIS)
                    else:
                        VIS = valid_l
                    extra = {}
                    if self._aniso:
                        t, bb = hp_all["t"][rows], hp_all["b"][rows]
                        extra = dict(TL=t @ Lt, BL=bb @ Lt, TH=t @ Hv[j], BH=bb @ Hv[j])
                    diff, spec, sheen = self._lobes(hp, NL, NH, Q5[j], VIS, lz, **extra)
                    alb = hp_all["alb"][rows]
                    O = out[s + b0:s + b1, j]
                    for c in range(3):
                        oc = O[..., c]
                        np.multiply(diff, alb[:, c:c + 1], out=oc)
                        oc += spec
                        if sheen is not None:
                            oc += sheen * hp_all["sheen"][rows, c:c + 1]
            if progress is not None:
                progress(e, m)
        return out


def make_material(family: str, *, seed: int = 0, size_mm=(51.2, 51.2), **overrides) -> Material:
    """A procedural material of ``family`` with parameters from :func:`family_defaults`.

    Parameters
    ----------
    family : str
        One of :data:`FAMILIES`: ``"leather"``, ``"wallpaper"``, ``"wood"``, ``"cloth"``,
        ``"fibre"``.
    seed : int
        Random seed; the material is a deterministic function of it.
    size_mm : (float, float)
        Width and height of the whole sample, mm.
    **overrides
        Replacement values for any of the family's parameters (unknown names are an error).

    Returns
    -------
    Material

    Examples
    --------
    >>> m = make_material("leather", seed=2, size_mm=(25.6, 25.6), cell_mm=1.2)
    >>> m.params["cell_mm"], m.size_mm
    (1.2, (25.6, 25.6))
    """
    return Material(family, seed, tuple(size_mm), dict(overrides))
