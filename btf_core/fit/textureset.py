"""Texture sets: the fitted maps as image files Node Wrangler matches, plus the JSON contract.

Files written by :func:`write_texture_set` into a folder, for a set called ``<name>``:

================================  ==============================================================
``<name>_basecolor.png``          RGB, 16-bit, sRGB-encoded (``--format exr``: linear half EXR)
``<name>_normal.png``             RGB, 16-bit, linear, tangent space, OpenGL (+Y up): ``(n + 1) / 2``
``<name>_roughness.png``          grey, 16-bit, linear: Principled Roughness
``<name>_specular.png``           grey, 16-bit, linear: Specular IOR Level (0.5 = Blender's default)
``<name>_height.exr``             grey float EXR, millimetres, mean zero
``<name>_ao.png``                 grey, 16-bit, linear, ambient occlusion in [0, 1]
``<name>_sheen.png``              grey, 16-bit, linear: Sheen Weight (only when sheen was fitted)
``<name>_fiterror.exr``           grey float EXR: per-texel held-out log RMSE of the fit (natural log)
``<name>_fiterror_view.png``      RGB, 8-bit: the fit error through viridis, 0 dark violet, yellow
                                  at ``fit_error_view_scale`` (the 99th percentile) and above
``<name>_contactsheet.png``       RGB, 8-bit: every map above side by side, labelled (below)
``<name>_textureset.json``        the contract with the Blender side (below)
================================  ==============================================================

With ``format="exr"`` every map but the height is a half-float EXR instead of a PNG (the height
stays a float EXR; the diagnostics keep their formats). The suffixes are tags of Node Wrangler's
Principled texture setup (``basecolor``, ``normal``, ``roughness``, ``specular``, ``height``,
``ao``), so Ctrl+Shift+T finds them; ``sheen`` matches no tag and is left for the add-on to
connect. The diagnostics' suffixes (``fiterror``, ``fiterror_view``, ``contactsheet``) hold no tag
either, so a matcher that is handed the whole folder drops them and picks the same maps.

The fit-error map is :attr:`~btf_core.fit.fit.FitResult.fit_error`: for an extrapolated BTF the
error of the sample texel each texel copies (gathered like the maps). The contact sheet's tiles, in
the order of :data:`SHEET_ORDER`, show the maps as stored (base colour sRGB-encoded also for an EXR
set, normal as ``(n + 1) / 2``, height from its minimum to its maximum, the fit error as its view),
each at most :data:`SHEET_TILE` pixels on its longer side (area-averaged; maps under
``SHEET_SMALL / 2`` pixels are enlarged by an integer factor instead), with its label in a band below
when OpenImageIO has a font (``contact_sheet_labelled``). The tiles' places are in the record.

``<name>_textureset.json``::

    {"format": "btf-textureset", "version": 1, "name": ..., "width": W, "height": H,
     "texel_mm": [du, dv], "size_mm": [W du, H dv],
     "maps": {"basecolor": file, "normal": ..., "roughness": ..., "specular": ..., "height": ...,
              "ao": ..., "sheen": ... (optional)},
     "colour_space": {"basecolor": "sRGB" (PNG) or "Linear Rec.709" (EXR), others "Non-Color"},
     "normal_convention": "OpenGL", "height_unit": "mm",
     "constants": {"ior": 1.5, "sheen_roughness": ..., "sheen_tint": [1, 1, 1]},
     "source": {"file", "size_bytes", "sha256"}, "fit": {residual statistics and settings},
     "diagnostics": {"fit_error": file, "fit_error_unit": "natural-log RMSE", "fit_error_pairs":
                     "holdout" or "train", "fit_error_view": file, "fit_error_view_scale": s,
                     "fit_error_view_colormap": "viridis",
                     "contact_sheet": file, "contact_sheet_labelled": true or false,
                     "contact_sheet_height_range_mm": [lo, hi],
                     "contact_sheet_tiles": [{"map", "label", "x", "y", "width", "height"}, ...]}}

The diagnostics are outside ``maps``, so nothing that builds a material from ``maps`` sees them;
the ``fit_error`` entries are absent for a result without a fit-error map.

Every file goes to a temporary name first and all are renamed at the end, the JSON last, so a
failure never leaves a half-written set that looks complete.

Presets (``preset=``, ``btf fit --preset``): the files above are the ``blender`` preset, the
default. ``gltf``, ``unreal`` and ``unity`` (Unity's HDRP Lit) write the same maps in the layout,
names, bit depth and normal convention each target expects (:data:`PRESETS`; docs/fit.md has the
table): 8-bit PNGs, a packed map (``orm``: R ambient occlusion, G roughness, B metallic; HDRP's
``mask``: R metallic, G AO, B detail mask, A smoothness = 1 - roughness), DirectX normals (green
flipped) for Unreal. The record says which preset, the normal convention, every packed map's
channels (``"packed": {key: [channel, ...]}``) and their meaning (``"channel_meanings"``), each
map's sample format, and how the height is stored (``"height_encoding"``)::

    "preset": "gltf", "packed": {"orm": ["ao", "roughness", "metallic"]},
    "channel_meanings": {"ao": ..., "roughness": ..., "metallic": ...},
    "sample_format": {"basecolor": "uint8", ...}, "normal_convention": "OpenGL" or "DirectX",
    "height_encoding": {"name": "mm", "midlevel": 0.0, "scale_m": 0.001, "range_mm": [lo, hi]}

so that :func:`read_texture_set` reads every preset back into the same maps (packed channels
unpacked, smoothness inverted, DirectX normals flipped back, the height decoded to mm), within the
files' quantisation. The height is ``height_m = (value - midlevel) * scale_m``: the Displacement
node's Midlevel and Scale. Encodings (:data:`HEIGHT_ENCODINGS`, ``btf fit --height-encoding``):
``mm`` (float EXR in mm, mean zero; the blender and gltf presets), ``node-wrangler-5`` and
``node-wrangler-4`` (float EXR, 0.5-centred, so that the Displacement node Node Wrangler's
Ctrl+Shift+T adds, with its defaults Midlevel 0.5 and Scale 0.01 in Blender 5 and 1 in Blender 4,
displaces by the fitted height in metres) and ``normalised`` (16-bit PNG from the minimum to the
maximum, the midlevel where the height is 0; the unreal and unity presets: Nanite's Displacement
Center and Magnitude, HDRP's Base and Amplitude).

``power_of_two=True`` (``--power-of-two``) resamples every map to the nearest power of two on each
axis first (:func:`periodic_resize`: the maps tile, so the filter wraps round; normals renormalised,
the height resampled as heights in mm and re-centred), records the new ``texel_mm`` (``size_mm``
stays) and the size it came from under ``"resampled"``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..colour import linear_to_srgb
from ..errors import BTFFormatError, BTFValueError

__all__ = ["MAP_SUFFIXES", "DIAGNOSTIC_SUFFIXES", "SHEET_ORDER", "SHEET_TILE", "FORMAT", "VERSION",
           "TextureSet", "map_files", "diagnostic_files", "write_texture_set", "read_texture_set",
           "srgb_to_linear", "viridis", "fit_error_view", "area_resize", "sheet_tile_size", "contact_sheet",
           "Preset", "PRESETS", "SetFormat", "HEIGHT_ENCODINGS", "NORMAL_CONVENTIONS", "CHANNEL_MEANINGS",
           "preset_files", "texture_sources", "height_encoding_of", "periodic_resize", "nearest_power_of_two", "to_power_of_two"]

FORMAT = "btf-textureset"
VERSION = 1
#: map key -> file-name suffix; the suffixes are Node Wrangler tags (its Principled setup).
MAP_SUFFIXES = {"basecolor": "basecolor", "normal": "normal", "roughness": "roughness",
                "specular": "specular", "height": "height", "ao": "ao", "sheen": "sheen"}
#: diagnostic key -> file-name suffix; no component of one is a Node Wrangler tag (nor the add-on's
#: ``sheen``): lower case and no digits, so a matcher splits them into exactly these words.
DIAGNOSTIC_SUFFIXES = {"fit_error": "fiterror", "fit_error_view": "fiterror_view", "contact_sheet": "contactsheet"}
#: the contact sheet's tiles, left to right then top to bottom: (map key, label); absent maps are skipped
SHEET_ORDER = (("basecolor", "base colour"), ("normal", "normal"), ("roughness", "roughness"),
               ("specular", "specular"), ("height", "height"), ("ao", "AO"), ("sheen", "sheen"),
               ("fit_error", "fit error"))
SHEET_TILE = 256      # px: the longer side of a tile at most
SHEET_SMALL = 128     # px: maps up to half this are enlarged (nearest, integer factor) towards it
SHEET_COLUMNS = 4
_SHEET_GAP = 4        # px between tiles and around the sheet
_SHEET_LABEL = 16     # px: the label band under each tile
_SHEET_LABEL_W = 72   # px: the narrowest cell with a label ("base colour" is 62 px at the font's size)
_SHEET_FONT = ("DroidSans", 12)   # OpenImageIO's own font (its wheel ships it)
_SHEET_BACKGROUND = 0.18
FORMATS = ("png", "exr")
_NAME_BAD = set('/\\:*?"<>|')


# ---- presets: the layouts other targets expect ----------------------------------------------

#: packed channel name -> what it holds (recorded in a set's ``channel_meanings``)
CHANNEL_MEANINGS = {
    "ao": "ambient occlusion in [0, 1], 1 unoccluded (the ao map)",
    "roughness": "Principled Roughness, perceptual (GGX alpha = roughness^2; glTF's and Unreal's roughness)",
    "metallic": "Metallic: 0 everywhere (the fit is a dielectric Principled BSDF)",
    "smoothness": "1 - Principled Roughness (Unity's perceptual smoothness)",
    "detail_mask": "HDRP detail mask: 1 everywhere (a detail map, if one is added, applies everywhere)",
}
#: packed channel name -> (the map it carries, stored inverted as 1 - x); detail_mask carries none
_CHANNEL_SOURCE = {"ao": ("ao", False), "roughness": ("roughness", False), "smoothness": ("roughness", True),
                   "metallic": ("metallic", False)}
#: what btf fit writes into the channels that hold no fitted map
_CHANNEL_CONSTANT = {"metallic": 0.0, "detail_mask": 1.0}
#: maps a record may hold besides the fitted ones (read by the add-on, not by read_texture_set)
_EXTRA = ("metallic",)
#: the logical maps of a set, in the order of MAP_SUFFIXES; sheen is optional
_LOGICAL = tuple(MAP_SUFFIXES)
NORMAL_CONVENTIONS = ("OpenGL", "DirectX")
_RGBA = "RGBA"


@dataclass(frozen=True)
class Preset:
    """How a texture set is laid out for one target.

    name : the preset's name. target : one line on what reads it.
    prefix : before the set's name in every map's file name (Unreal's ``T_``).
    suffixes : record key -> file-name suffix, for the maps (``basecolor``, ...) and packed maps.
    packed : packed record key -> channel names, R G B [A] (:data:`CHANNEL_MEANINGS`).
    normal : the normal map's convention, "OpenGL" (+Y up) or "DirectX" (-Y, green flipped).
    height : the default height encoding (:data:`HEIGHT_ENCODINGS`).
    bits : 8 for every PNG map of the preset; None: the ``fmt`` of the set (16-bit PNG or half EXR).
    """

    name: str
    target: str
    prefix: str
    suffixes: dict
    packed: dict
    normal: str
    height: str
    bits: int | None


_ORM = ("ao", "roughness", "metallic")
#: preset name -> :class:`Preset`; ``blender`` is the default and writes what btf fit always wrote
PRESETS = {
    "blender": Preset("blender", "Blender: the add-on's Build Material and Node Wrangler's Principled setup",
                      "", dict(MAP_SUFFIXES), {}, "OpenGL", "mm", None),
    "gltf": Preset("gltf", "glTF 2.0 (Blender's glTF exporter, three.js, Babylon.js, ...): the Khronos "
                   "sample models' names", "",
                   {"basecolor": "baseColor", "normal": "normal", "orm": "occlusionRoughnessMetallic",
                    "specular": "specular", "height": "height", "sheen": "sheen"},
                   {"orm": _ORM}, "OpenGL", "mm", 8),
    "unreal": Preset("unreal", "Unreal Engine 5: T_ textures, DirectX normals, ORM packed", "T_",
                     {"basecolor": "BC", "normal": "N", "orm": "ORM", "specular": "S", "height": "H",
                      "sheen": "Sheen"}, {"orm": _ORM}, "DirectX", "normalised", 8),
    "unity": Preset("unity", "Unity HDRP Lit shader: Base Color Map, Mask Map, Normal Map, Height Map", "",
                    {"basecolor": "BaseColorMap", "normal": "NormalMap", "mask": "MaskMap", "specular": "Specular",
                     "height": "HeightMap", "sheen": "Sheen"},
                    {"mask": ("metallic", "ao", "detail_mask", "smoothness")}, "OpenGL", "normalised", 8),
}
#: height encoding -> (midlevel, metres per unit of the stored value, sample format); ``normalised``
#: derives its midlevel and scale from the map's range
HEIGHT_ENCODINGS = {
    "mm": (0.0, 0.001, "float"),
    "node-wrangler-5": (0.5, 0.01, "float"),   # Blender 5.0's Displacement node defaults
    "node-wrangler-4": (0.5, 1.0, "float"),    # Blender 4.2's
    "normalised": (None, None, "uint16"),
}
_HEIGHT_UNIT = {"mm": "mm"}  # the record's height_unit; "encoded" for the rest (see height_encoding)


@dataclass(frozen=True)
class SetFormat:
    """How a texture set is written, as one value: the file format of the blender preset's maps
    (``png`` or ``exr``), the preset, the height encoding (None: the preset's) and whether every map
    is resampled to a power of two. :func:`write_texture_set` takes one as its ``fmt``, so a caller
    that passes a format through (``workflow.fit(format=...)``) passes all of it."""

    fmt: str = "png"
    preset: str = "blender"
    height_encoding: str | None = None
    power_of_two: bool = False

    @classmethod
    def of(cls, options) -> "SetFormat | str":
        """From a :class:`~btf_core.params.TextureSetOptions`: the plain format string for the blender
        preset as it always was (its files byte for byte), else a SetFormat."""
        f = cls(options.format, options.preset, options.height_encoding, options.power_of_two).validate()
        return options.format if f == cls(options.format) else f

    def validate(self) -> "SetFormat":
        """Check the combination before any work: raises BTFValueError naming what is wrong."""
        if self.fmt not in FORMATS:
            raise BTFValueError(f"texture format {self.fmt!r}; expected one of {', '.join(FORMATS)}")
        P = _preset(self.preset)
        if self.height_encoding is not None:
            _height_encoding(self.height_encoding)
        if P.bits is not None and self.fmt != "png":
            raise BTFValueError(f"texture format {self.fmt!r} with preset {self.preset!r}; expected png (the "
                                f"{self.preset} preset writes {P.bits}-bit PNGs)")
        return self


def _preset(preset: str) -> Preset:
    if preset not in PRESETS:
        raise BTFValueError(f"texture-set preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset]


def _height_encoding(encoding: str) -> str:
    if encoding not in HEIGHT_ENCODINGS:
        raise BTFValueError(f"height encoding {encoding!r}; expected one of {', '.join(HEIGHT_ENCODINGS)}")
    return encoding


def preset_files(name: str, preset: str = "blender", *, fmt: str = "png", sheen: bool = False,
                 height_encoding: str | None = None) -> dict:
    """File names of a texture set of ``preset``: record key -> file name (the packed maps under
    their own keys, ``orm`` or ``mask``). For ``blender`` with its default height encoding these are
    :func:`map_files`."""
    P = _preset(preset)
    enc = _height_encoding(height_encoding or P.height)
    if P.bits is not None:
        fmt = "png"
    ext = ".exr" if fmt == "exr" else ".png"
    height_ext = ".png" if HEIGHT_ENCODINGS[enc][2] == "uint16" else ".exr"
    return {k: f"{P.prefix}{name}_{suffix}{height_ext if k == 'height' else ext}"
            for k, suffix in P.suffixes.items() if k != "sheen" or sheen}


def nearest_power_of_two(n: int) -> int:
    """The power of two nearest ``n`` on a log scale (the least resampling): 300 -> 256, 400 -> 512.

    >>> [nearest_power_of_two(n) for n in (1, 3, 96, 300, 362, 363, 1024)]
    [1, 4, 128, 256, 256, 512, 1024]
    """
    n = int(n)
    if n < 1:
        raise BTFValueError(f"size {n}; expected a positive number of texels")
    return 1 << int(np.floor(np.log2(n) + 0.5))


def _periodic_matrix(m: int, n: int):
    """(n, m) sparse matrix resampling ``m`` samples of a periodic signal to ``n``: a triangle filter
    (linear interpolation when enlarging; as wide as an output texel when reducing, so each output
    averages its footprint), wrapping round the ends; rows sum to 1. Identity when n == m."""
    from scipy.sparse import csr_matrix
    scale = m / n
    support = max(1.0, scale)
    centres = (np.arange(n) + 0.5) * scale - 0.5   # output texel centres in input texel coordinates
    k = np.arange(-int(np.ceil(support)), int(np.ceil(support)) + 1)
    j = np.floor(centres)[:, None].astype(np.int64) + k[None, :]
    w = np.maximum(0.0, 1.0 - np.abs(j - centres[:, None]) / support)
    w /= w.sum(axis=1, keepdims=True)
    rows = np.repeat(np.arange(n), k.size)
    return csr_matrix((w.ravel(), (rows, (j % m).ravel())), shape=(n, m))


def periodic_resize(image, height: int, width: int) -> np.ndarray:
    """``image`` (H, W[, C]) of a tiling texture resampled to (height, width[, C]), float64: separable,
    :func:`_periodic_matrix` on each axis (wrapping round, as the texture repeats). The values are
    averaged as they are: resample normals as vectors and renormalise them after."""
    a = np.asarray(image, np.float64)
    if a.ndim not in (2, 3) or min(a.shape[:2]) < 1 or int(height) < 1 or int(width) < 1:
        raise BTFValueError(f"periodic_resize of shape {a.shape} to {width} x {height}; expected (H, W[, C]) and "
                            "a positive size")
    H, W = a.shape[:2]
    rest = a.shape[2:]
    out = _periodic_matrix(H, int(height)) @ a.reshape(H, -1)
    out = out.reshape((int(height), W) + rest)
    out = np.moveaxis(out, 1, 0).reshape(W, -1)
    out = (_periodic_matrix(W, int(width)) @ out).reshape((int(width), int(height)) + rest)
    return np.ascontiguousarray(np.moveaxis(out, 0, 1))


def to_power_of_two(result):
    """``result`` (a :class:`~btf_core.fit.fit.FitResult`) with every map resampled to the nearest
    power of two on each axis (:func:`periodic_resize`), the normals renormalised, the height kept in
    mm (heights, not slopes: the surface keeps its relief) and re-centred to mean zero, the texel
    size scaled so that the set covers the same millimetres. Returns ``(result, record)``, the
    record ``None`` when the size is already a power of two on both axes (the result unchanged)."""
    from dataclasses import replace
    W0, H0 = result.width, result.height
    W, H = nearest_power_of_two(W0), nearest_power_of_two(H0)
    if (W, H) == (W0, H0):
        return result, None
    rs = lambda a: None if a is None else periodic_resize(a, H, W)
    n = rs(result.normal)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    h = rs(result.height_mm)
    du, dv = (float(v) for v in result.texel_mm)
    fit_error = getattr(result, "fit_error", None)
    out = replace(result, base_color=np.clip(rs(result.base_color), 0.0, 1.0), normal=n,
                  roughness=rs(result.roughness), specular=rs(result.specular), sheen=rs(result.sheen),
                  height_mm=h - float(np.mean(h)), ao=rs(result.ao), texel_mm=(du * W0 / W, dv * H0 / H),
                  fit_error=None if fit_error is None else np.maximum(rs(fit_error), 0.0))
    return out, {"from_width": int(W0), "from_height": int(H0), "from_texel_mm": [du, dv],
                 "filter": "periodic triangle (linear when enlarging, footprint-wide when reducing); normals "
                           "renormalised, height in mm re-centred to mean zero"}


def _encode_height(h_mm: np.ndarray, encoding: str) -> tuple[np.ndarray, dict]:
    """The height map's stored values and its record: ``height_m = (value - midlevel) * scale_m``."""
    mid, scale, fmt = HEIGHT_ENCODINGS[encoding]
    lo, hi = float(np.min(h_mm)), float(np.max(h_mm))
    if encoding == "mm":
        value = h_mm  # as btf fit always wrote it, to the bit
    elif encoding == "normalised":
        if not hi - lo > 1e-9:  # flat: mid-grey over 1 mm
            lo, hi = lo - 0.5, hi + 0.5
        mid, scale = -lo / (hi - lo), (hi - lo) / 1000.0
        value = (h_mm - lo) / (hi - lo)
    else:
        value = mid + h_mm / (scale * 1000.0)
    rec = {"name": encoding, "midlevel": float(mid), "scale_m": float(scale), "sample_format": fmt,
           "range_mm": [lo, hi], "formula": "height_m = (value - midlevel) * scale_m"}
    return value, rec


def height_encoding_of(record: dict, path=None) -> tuple[float, float]:
    """``(midlevel, scale_m)`` of a texture set's height map from its record: its
    ``height_encoding``, or for a record without one (written before it existed) the mm map."""
    from ..jsonfile import Fields
    F = Fields(path)
    enc = record.get("height_encoding")
    if enc is None:
        F.str(record.get("height_unit", "mm"), "height_unit", ("mm",))
        return 0.0, 0.001
    F.dict(enc, "height_encoding")
    mid = F.real(F.get(enc, "midlevel", "height_encoding.midlevel"), "height_encoding.midlevel", -1e9, 1e9)
    scale = F.real(F.get(enc, "scale_m", "height_encoding.scale_m"), "height_encoding.scale_m", 1e-12, 1e9,
                   "a positive number of metres per unit")
    return mid, scale


def texture_sources(record: dict, path=None) -> dict:
    """Where each map of a texture set is: logical map (``basecolor``, ``normal``, ``roughness``,
    ``specular``, ``height``, ``ao``, ``sheen``, ``metallic``) -> ``(record key, channel, inverted)``, the channel an
    index into a packed map (None: the whole file) and ``inverted`` True where it stores ``1 - x``
    (smoothness). Checks the record's ``maps`` and ``packed``; errors name the file and field."""
    from ..jsonfile import Fields
    F = Fields(path)
    maps = F.dict(F.get(record, "maps", "maps"), "maps")
    packed = F.dict(record.get("packed", {}), "packed")
    for key in packed:
        if key not in maps:
            raise BTFFormatError(f"packed map {key!r} is not among the maps; expected a key of maps", path,
                                 f"packed.{key}")
    out = {}

    def put(logical, where, field):
        if logical in out:
            raise BTFFormatError(f"{logical} a second time; expected one map or packed channel for each map",
                                 path, field)
        out[logical] = where

    for key in maps:
        if key in packed:
            chans = F.list(packed[key], f"packed.{key}", 1, 4)
            for i, c in enumerate(chans):
                F.str(c, f"packed.{key}[{i}]", tuple(CHANNEL_MEANINGS))
                if c in _CHANNEL_SOURCE:
                    logical, inverted = _CHANNEL_SOURCE[c]
                    put(logical, (key, i, inverted), f"packed.{key}[{i}]")
        elif key in _LOGICAL or key in _EXTRA:
            put(key, (key, None, False), f"maps.{key}")
        else:
            F.fail(f"maps.{key}", key, f"a map ({', '.join(_LOGICAL + _EXTRA)}) or a packed map named in packed")
    for key in _LOGICAL:
        if key not in out and key != "sheen":
            raise BTFFormatError(f"no {key!r} map; expected basecolor, normal, roughness, specular, height, ao "
                                 "(maps or packed channels)", path, "maps")
    return out


def _encode_maps(P: Preset, logical: dict, files: dict, png: bool) -> tuple[dict, dict]:
    """The arrays to write for ``files`` of preset ``P`` and their sample formats, from the logical
    maps (base colour sRGB-encoded for PNG, normal as ``(n + 1) / 2`` OpenGL, height encoded)."""
    bits = {8: "uint8", 16: "uint16"}[P.bits or 16] if png else "half"
    arrays, formats = {}, {}
    for key in files:
        if key == "height":
            continue
        if key in P.packed:
            chans = []
            for c in P.packed[key]:
                if c in _CHANNEL_CONSTANT:
                    chans.append(np.full(np.shape(logical["roughness"]), _CHANNEL_CONSTANT[c]))
                else:
                    src, inverted = _CHANNEL_SOURCE[c]
                    v = np.asarray(logical[src], np.float64)
                    chans.append(1.0 - v if inverted else v)
            arrays[key] = np.stack(chans, axis=-1)
        elif key == "normal" and P.normal == "DirectX":
            arrays[key] = logical["normal"] * np.array([1.0, -1.0, 1.0]) + np.array([0.0, 1.0, 0.0])
        else:
            arrays[key] = logical[key]
        formats[key] = bits
    return arrays, formats


def srgb_to_linear(x) -> np.ndarray:
    """The sRGB transfer function inverted (IEC 61966-2-1), values in [0, 1]."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def map_files(name: str, *, fmt: str = "png", sheen: bool = False) -> dict:
    """File names of a texture set: map key -> file name."""
    ext = ".exr" if fmt == "exr" else ".png"
    keys = [k for k in MAP_SUFFIXES if k != "sheen" or sheen]
    return {k: f"{name}_{MAP_SUFFIXES[k]}{'.exr' if k == 'height' else ext}" for k in keys}


def diagnostic_files(name: str, *, fit_error: bool = True) -> dict:
    """File names of a texture set's diagnostics: key -> file name (no fit-error files when
    ``fit_error`` is False)."""
    keys = [k for k in DIAGNOSTIC_SUFFIXES if fit_error or not k.startswith("fit_error")]
    return {k: f"{name}_{DIAGNOSTIC_SUFFIXES[k]}{'.exr' if k == 'fit_error' else '.png'}" for k in keys}


# matplotlib's viridis at 17 evenly spaced points (within 6/255 of it when interpolated linearly):
# perceptually uniform and ordered, readable in grey and by most colour-blind viewers
_VIRIDIS = np.array([
    [0.2670, 0.0049, 0.3294], [0.2823, 0.0950, 0.4173], [0.2788, 0.1755, 0.4834], [0.2590, 0.2515, 0.5247],
    [0.2297, 0.3224, 0.5457], [0.1994, 0.3876, 0.5546], [0.1727, 0.4488, 0.5579], [0.1490, 0.5081, 0.5572],
    [0.1276, 0.5669, 0.5506], [0.1206, 0.6258, 0.5335], [0.1579, 0.6838, 0.5017], [0.2461, 0.7389, 0.4520],
    [0.3692, 0.7889, 0.3829], [0.5160, 0.8312, 0.2943], [0.6785, 0.8637, 0.1895], [0.8456, 0.8873, 0.0997],
    [0.9932, 0.9062, 0.1439]])


def viridis(t) -> np.ndarray:
    """The viridis colour map: ``t`` (...) in [0, 1] (clipped; NaN as 0) -> sRGB-encoded (..., 3) in [0, 1]."""
    t = np.clip(np.nan_to_num(np.asarray(t, np.float64), nan=0.0), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, _VIRIDIS.shape[0])
    return np.stack([np.interp(t, x, _VIRIDIS[:, c]) for c in range(3)], axis=-1)


def fit_error_view(error, scale: float | None = None) -> tuple[np.ndarray, float]:
    """A viewable image of a fit-error map: ``(rgb, scale)``.

    error : (H, W) log RMSE per texel (natural log, >= 0; non-finite texels are drawn as 0).
    scale : the error drawn at the top of the colour map (yellow); default its 99th percentile, so a
        few outliers do not flatten the rest (the maximum when that is 0, 1 for an all-zero map).
    Returns rgb (H, W, 3) sRGB-encoded in [0, 1] (viridis of ``error / scale``) and the scale used.
    """
    e = np.asarray(error, np.float64)
    if e.ndim != 2:
        raise BTFValueError(f"fit-error map of shape {e.shape}; expected (H, W)")
    finite = e[np.isfinite(e)]
    if scale is None:
        scale = float(np.percentile(finite, 99)) if finite.size else 0.0
        if not scale > 0:
            top = float(finite.max()) if finite.size else 0.0
            scale = top if top > 0 else 1.0
    if not (np.isfinite(scale) and scale > 0):
        raise BTFValueError(f"fit-error view scale {scale}; expected a positive log RMSE")
    return viridis(np.where(np.isfinite(e), e, 0.0) / scale), float(scale)


def _area_1d(a: np.ndarray, n: int, axis: int) -> np.ndarray:
    """Resample ``a`` to ``n`` samples along ``axis``: each output averages the input over its interval
    (the exact integral of the piecewise-constant input, from a cumulative sum)."""
    a = np.moveaxis(np.asarray(a, np.float64), axis, 0)
    m = a.shape[0]
    if n == m:
        return np.moveaxis(a, 0, axis)
    c = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)], axis=0)
    x = np.arange(n + 1) * (m / n)
    k = np.minimum(np.floor(x).astype(np.int64), m - 1)
    f = (x - k).reshape((-1,) + (1,) * (a.ndim - 1))
    integral = c[k] + f * a[k]
    return np.moveaxis((integral[1:] - integral[:-1]) * (n / m), 0, axis)


def area_resize(image, height: int, width: int) -> np.ndarray:
    """``image`` (H, W[, C]) resampled to (height, width[, C]) by area averaging (each output pixel the
    mean of the input over its footprint; an integer enlargement repeats pixels); float64."""
    a = np.asarray(image)  # float64 a band at a time (below), not a copy of a whole large map
    if a.ndim not in (2, 3) or min(a.shape[:2]) < 1 or height < 1 or width < 1:
        raise BTFValueError(f"area_resize of shape {a.shape} to {width} x {height}; expected (H, W[, C]) and a "
                            "positive size")
    # rows first, a band of columns at a time: the cumulative sum of a whole 8k map would hold GBs
    step = max(1, (1 << 22) // max(1, a.shape[0] * (a.shape[2] if a.ndim == 3 else 1)))
    cols = [_area_1d(a[:, j:j + step], int(height), 0) for j in range(0, a.shape[1], step)]
    return _area_1d(np.concatenate(cols, axis=1), int(width), 1)


def sheet_tile_size(width: int, height: int) -> tuple[int, int]:
    """(width, height) in pixels of a contact-sheet tile for a ``width`` x ``height`` map."""
    m = max(int(width), int(height))
    if m > SHEET_TILE:
        s = SHEET_TILE / m
        return max(1, int(round(width * s))), max(1, int(round(height * s)))
    k = max(1, SHEET_SMALL // m)
    return int(width) * k, int(height) * k


def _font_ok() -> bool:
    """Whether OpenImageIO renders text here (its wheel ships a font; other builds may not)."""
    import OpenImageIO as oiio
    buf = oiio.ImageBuf(oiio.ImageSpec(32, 16, 3, oiio.FLOAT))
    try:
        ok = oiio.ImageBufAlgo.render_text(buf, 1, 12, "Ag", _SHEET_FONT[1], _SHEET_FONT[0], (1.0, 1.0, 1.0),
                                           nthreads=1)
    except Exception:  # a build without FreeType raises instead of returning False
        ok = False
    buf.geterror()  # read, so that OpenImageIO has no pending message to print at exit
    return bool(ok) and float(np.max(buf.get_pixels(oiio.FLOAT))) > 0


def contact_sheet(tiles, *, columns: int = SHEET_COLUMNS, labels: bool = True) -> tuple[np.ndarray, list, bool]:
    """Maps side by side: ``(sheet, layout, labelled)``.

    tiles : list of ``(key, label, image)``, image (H, W) or (H, W, 3) display values in [0, 1]
        (sRGB-encoded or data as stored), all of one size.
    columns : tiles per row. labels : draw each label in a band under its tile, when OpenImageIO has
        a font (``labelled`` says whether it had).
    Returns sheet (h, w, 3) in [0, 1], layout: per tile ``{"map", "label", "x", "y", "width",
    "height"}`` (pixels, origin top left), and labelled.
    """
    tiles = list(tiles)
    if not tiles:
        raise BTFValueError("a contact sheet of no maps; expected at least one map")
    H, W = np.asarray(tiles[0][2]).shape[:2]
    for key, _, img in tiles:
        if np.asarray(img).shape[:2] != (H, W):
            raise BTFValueError(f"map {key!r} of {np.asarray(img).shape[1]} x {np.asarray(img).shape[0]} pixels; "
                                f"expected {W} x {H} (every map of the sheet)")
    tw, th = sheet_tile_size(W, H)
    labelled = bool(labels) and _font_ok()
    band = _SHEET_LABEL if labelled else 0
    cw = max(tw, _SHEET_LABEL_W) if labelled else tw
    ch = th + band
    cols = max(1, min(int(columns), len(tiles)))
    rows = -(-len(tiles) // cols)
    sheet = np.full((_SHEET_GAP + rows * (ch + _SHEET_GAP), _SHEET_GAP + cols * (cw + _SHEET_GAP), 3),
                    _SHEET_BACKGROUND)
    layout = []
    for i, (key, label, img) in enumerate(tiles):
        x = _SHEET_GAP + (i % cols) * (cw + _SHEET_GAP)
        y = _SHEET_GAP + (i // cols) * (ch + _SHEET_GAP)
        a = np.clip(area_resize(img, th, tw), 0.0, 1.0)
        sheet[y:y + th, x:x + tw] = a if a.ndim == 3 and a.shape[2] == 3 else np.reshape(a, (th, tw, -1))[:, :, :1]
        layout.append({"map": key, "label": label, "x": int(x), "y": int(y), "width": int(tw), "height": int(th)})
    if labelled:
        sheet = _draw_labels(sheet, layout)
    return sheet, layout, labelled


def _draw_labels(sheet: np.ndarray, layout) -> np.ndarray:
    """``sheet`` (h, w, 3) with each tile's label drawn in the band under it."""
    import OpenImageIO as oiio
    h, w, _ = sheet.shape
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(0, w, 0, h, 0, 1, 0, 3), np.ascontiguousarray(sheet, np.float32))
    for t in layout:
        # clipped to its own band, so that a long label never runs over a tile
        x0, y0 = t["x"], t["y"] + t["height"]
        roi = oiio.ROI(x0, x0 + max(t["width"], _SHEET_LABEL_W), y0, y0 + _SHEET_LABEL, 0, 1, 0, 3)
        oiio.ImageBufAlgo.render_text(buf, x0 + 1, y0 + _SHEET_LABEL - 4, t["label"], _SHEET_FONT[1], _SHEET_FONT[0],
                                      (0.95, 0.95, 0.95), roi=roi, nthreads=1)
    buf.geterror()
    return np.asarray(buf.get_pixels(oiio.FLOAT), np.float64).reshape(h, w, 3)


def _check_name(name: str) -> str:
    if not name or any(c in _NAME_BAD for c in name) or name.strip() != name or name.startswith("."):
        raise BTFValueError(f"texture set name {name!r}: expected a plain file-name stem (no path separators, "
                            "no leading dot or surrounding spaces)")
    return name


def _write(path: Path, data: np.ndarray, dtype: str) -> None:
    """Write (H, W), (H, W, 3) or (H, W, 4) ``data``; grey images get OpenImageIO's channel name 'Y'.
    A fourth channel is data of its own (HDRP's smoothness), not an alpha the others are multiplied by."""
    from ..imageio import write_image
    four = np.ndim(data) == 3 and np.shape(data)[2] == 4
    write_image(path, data, dtype=dtype, attributes={"oiio:UnassociatedAlpha": 1} if four else None)


def _source_record(path, record_dir) -> dict | None:
    from ..publish import recorded_path
    if path is None:
        return None
    p = Path(path)
    rec = {"file": recorded_path(p, record_dir)}
    try:
        size = p.stat().st_size
    except OSError:
        return rec
    rec["size_bytes"] = int(size)
    if size <= 256 << 20:  # hashing a multi-GB extrapolation would cost more than the fit
        h = hashlib.sha256()
        with open(p, "rb") as fp:
            for chunk in iter(lambda: fp.read(1 << 20), b""):
                h.update(chunk)
        rec["sha256"] = h.hexdigest()
    return rec


def _diagnostics(result, name: str, data: dict, *, srgb: bool) -> tuple[dict, dict, dict]:
    """The diagnostic files of a set: (key -> file name, key -> array to write, the JSON record).
    ``data`` holds the maps as written, the base colour sRGB-encoded when ``srgb`` (PNG sets)."""
    error = getattr(result, "fit_error", None)  # results made before the map existed have none
    files = diagnostic_files(name, fit_error=error is not None)
    arrays, rec = {}, {}
    view = None
    if error is not None:
        error = np.asarray(error, np.float64)
        if error.shape != (result.height, result.width):
            raise BTFValueError(f"fit-error map of shape {error.shape}; expected ({result.height}, {result.width}) "
                                "(the maps' size)")
        view, scale = fit_error_view(error)
        arrays["fit_error"], arrays["fit_error_view"] = error, view
        rec.update(fit_error=files["fit_error"], fit_error_unit="natural-log RMSE",
                   fit_error_pairs=str(result.stats.get("fit_error", {}).get("pairs", "holdout")),
                   fit_error_view=files["fit_error_view"], fit_error_view_scale=scale,
                   fit_error_view_colormap="viridis")
    h = np.asarray(data["height"], np.float64)
    lo, hi = float(np.min(h)), float(np.max(h))
    shown = {
        # the sheet shows colours as a screen does, whatever the set's file format
        "basecolor": data["basecolor"] if srgb else linear_to_srgb(np.clip(result.base_color, 0, 1)),
        "normal": data["normal"], "roughness": data["roughness"], "specular": data["specular"],
        "height": (h - lo) / (hi - lo) if hi > lo else np.full(h.shape, 0.5),
        "ao": data["ao"], "sheen": data.get("sheen"), "fit_error": view,
    }
    tiles = [(key, label, shown[key]) for key, label in SHEET_ORDER if shown[key] is not None]
    sheet, layout, labelled = contact_sheet(tiles)
    arrays["contact_sheet"] = sheet
    rec.update(contact_sheet=files["contact_sheet"], contact_sheet_labelled=labelled,
               contact_sheet_height_range_mm=[lo, hi], contact_sheet_tiles=layout)
    return files, arrays, rec


def write_texture_set(result, out_dir, name: str, *, fmt: str = "png", source=None, inputs=(),
                      preset: str = "blender", height_encoding: str | None = None,
                      power_of_two: bool = False) -> dict:
    """Write a :class:`~btf_core.fit.fit.FitResult` as a texture set; returns the JSON record
    (with ``"json"``: the record file's path, not stored in it).

    fmt : ``png`` or ``exr`` (the blender preset's maps), or a :class:`SetFormat` holding this and the
        three below.
    preset : the layout (:data:`PRESETS`): ``blender`` (the default: the files btf fit always wrote),
        ``gltf``, ``unreal``, ``unity``. Presets other than blender fix their own encodings (8-bit
        PNG), so ``fmt`` must be ``png`` for them.
    height_encoding : how the height map is stored (:data:`HEIGHT_ENCODINGS`); default the preset's.
    power_of_two : resample every map to the nearest power of two per axis first (:func:`to_power_of_two`).

    Besides the maps it writes the diagnostics: the fit-error map and its view (when
    ``result.fit_error`` is not None) and the contact sheet, recorded under ``"diagnostics"``.

    The maps and the record are one output set (:func:`btf_core.publish.output_set`, named
    ``<name>_textureset``): they appear together or not at all, and a file in the folder that this
    tool did not write (``inputs`` among them) is never replaced."""
    from ..publish import output_set
    _check_name(name)
    if isinstance(fmt, SetFormat):
        if (preset, height_encoding, power_of_two) != ("blender", None, False):
            raise BTFValueError("a SetFormat and preset, height_encoding or power_of_two as well; expected one "
                                "of the two")
        fmt, preset, height_encoding, power_of_two = fmt.fmt, fmt.preset, fmt.height_encoding, fmt.power_of_two
    SetFormat(fmt, preset, height_encoding, power_of_two).validate()
    P = _preset(preset)
    enc = _height_encoding(height_encoding or P.height)
    resampled = None
    if power_of_two:
        result, resampled = to_power_of_two(result)
    out = Path(out_dir)
    sheen = result.sheen is not None
    files = preset_files(name, preset, fmt=fmt, sheen=sheen, height_encoding=enc)
    png = fmt == "png"
    data = {
        "basecolor": (linear_to_srgb(np.clip(result.base_color, 0, 1)) if png else result.base_color),
        "normal": 0.5 * (np.asarray(result.normal) + 1.0),
        "roughness": result.roughness, "specular": result.specular,
        "height": result.height_mm - float(np.mean(result.height_mm)), "ao": result.ao,
    }
    if sheen:
        data["sheen"] = result.sheen
    diag_files, diag_data, diagnostics = _diagnostics(result, name, data, srgb=png)
    arrays, formats = _encode_maps(P, data, files, png)
    arrays["height"], height_rec = _encode_height(data["height"], enc)
    formats["height"] = height_rec["sample_format"]
    du, dv = (float(v) for v in result.texel_mm)
    packed = {k: list(P.packed[k]) for k in files if k in P.packed}
    record = {
        "format": FORMAT, "version": VERSION, "name": name,
        "width": int(result.width), "height": int(result.height),
        "texel_mm": [du, dv], "size_mm": [result.width * du, result.height * dv],
        "maps": files,
        "colour_space": {k: ("sRGB" if png else "Linear Rec.709") if k == "basecolor" else "Non-Color" for k in files},
        "normal_convention": P.normal, "height_unit": _HEIGHT_UNIT.get(enc, "encoded"),
        "preset": P.name, "packed": packed,
        "channel_meanings": {c: CHANNEL_MEANINGS[c] for k in packed for c in packed[k]},
        "sample_format": formats, "height_encoding": height_rec,
        "constants": dict(result.constants),
        "source": _source_record(source, out_dir),
        "fit": dict(result.stats),
        "diagnostics": diagnostics,
    }
    if resampled is not None:
        record["resampled"] = resampled
    json_path = out / f"{name}_textureset.json"
    with output_set(out, f"{name}_textureset", inputs=inputs) as tmp:
        for key, fname in files.items():
            _write(tmp / fname, arrays[key], formats[key])
        for key, fname in diag_files.items():
            _write(tmp / fname, diag_data[key], "float" if key == "fit_error" else "uint8")
        (tmp / json_path.name).write_text(json.dumps(record, indent=1))
    return dict(record, json=str(json_path))


@dataclass
class TextureSet:
    """A texture set read back: the record and the maps as float arrays (H, W[, 3]).

    base_color is linear RGB (the sRGB encoding undone for PNG sets), normal unit vectors
    (OpenGL, whatever the file's convention), height in mm (decoded from its encoding); roughness
    and ao are unpacked from a preset's packed map; sheen is None when the set has none; fit_error
    the per-texel log RMSE of the fit (H, W), None when the set has no fit-error map.
    """

    record: dict
    folder: Path
    base_color: np.ndarray
    normal: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray
    height_mm: np.ndarray
    ao: np.ndarray
    sheen: np.ndarray | None
    fit_error: np.ndarray | None = None

    @property
    def texel_mm(self) -> tuple:
        return tuple(self.record["texel_mm"])

    @property
    def preset(self) -> str:
        return str(self.record.get("preset", "blender"))


def _read_map(path: Path) -> np.ndarray:
    """A map's pixels (H, W, C) float32; a fourth channel as stored (data, not an alpha that
    OpenImageIO would multiply the others by)."""
    import OpenImageIO as oiio
    from ..imageio import read_image
    img, _ = read_image(path)
    if img.shape[2] != 4:
        return img
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), cfg)
    try:
        data = inp.read_image(format=oiio.FLOAT) if inp is not None else None
        if data is None:
            raise BTFFormatError(f"reading pixels failed ({oiio.geterror()}); expected {img.shape[1]} x "
                                 f"{img.shape[0]} pixels", path)
    finally:
        if inp is not None:
            inp.close()
    return np.asarray(data, np.float32).reshape(img.shape)


def read_texture_set(json_path) -> TextureSet:
    """Read ``<name>_textureset.json`` and its maps, of any preset; errors name the file and the field."""
    from ..jsonfile import Fields, read_json
    p = Path(json_path)
    rec = read_json(p, what=f"a texture-set record ({FORMAT} version {VERSION})")
    F = Fields(p)
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        F.fail("format", rec.get("format") if isinstance(rec, dict) else rec, repr(FORMAT))
    if rec.get("version") != VERSION:
        F.fail("version", rec.get("version"), str(VERSION))
    W = F.int(F.get(rec, "width", "width"), "width", 1, 1 << 24)
    H = F.int(F.get(rec, "height", "height"), "height", 1, 1 << 24)
    maps = F.dict(F.get(rec, "maps", "maps"), "maps")
    for key, name in maps.items():
        F.file_name(name, f"maps.{key}")
    spaces = F.dict(rec.get("colour_space", {}), "colour_space")
    F.str(spaces.get("basecolor", "sRGB"), "colour_space.basecolor", ("sRGB", "Linear Rec.709", "Linear"))
    for i, v in enumerate(F.list(F.get(rec, "texel_mm", "texel_mm"), "texel_mm", 2, 2)):
        F.real(v, f"texel_mm[{i}]", 1e-9, 1e9, "a texel size in mm")
    convention = F.str(rec.get("normal_convention", "OpenGL"), "normal_convention", NORMAL_CONVENTIONS)
    midlevel, scale_m = height_encoding_of(rec, p)
    sources = texture_sources(rec, p)
    images = {}
    for logical in _LOGICAL:
        if logical not in sources:
            continue
        key = sources[logical][0]
        if key in images:
            continue
        f = p.parent / maps[key]
        if not f.is_file():
            raise BTFFormatError(f"map {key!r}: file {f.name} is missing", p, f"maps.{key}")
        img = _read_map(f)
        if img.shape[:2] != (H, W):
            raise BTFFormatError(f"{img.shape[1]} x {img.shape[0]} pixels; expected {W} x {H} (the record's size)",
                                 f)
        if not np.all(np.isfinite(img)):
            raise BTFFormatError("non-finite pixel values; expected finite map values", f)
        images[key] = img
    arrays = {}
    for logical, (key, channel, inverted) in sources.items():
        if logical not in _LOGICAL:
            continue
        img = images[key]
        f = p.parent / maps[key]
        if channel is not None:
            if img.shape[2] <= channel:
                raise BTFFormatError(f"{img.shape[2]} channels; expected {channel + 1} (packed.{key} names "
                                     f"{_RGBA[channel]} {rec['packed'][key][channel]!r})", f)
            v = img[:, :, channel].astype(np.float64)
            arrays[logical] = 1.0 - v if inverted else v
            continue
        want = 3 if logical in ("basecolor", "normal") else 1
        if img.shape[2] < want:
            raise BTFFormatError(f"{img.shape[2]} channels; expected {want}", f)
        arrays[logical] = (img[:, :, :3] if want == 3 else img[:, :, 0]).astype(np.float64)
    fit_error = None
    diag = F.dict(rec.get("diagnostics", {}), "diagnostics")
    if "fit_error" in diag:
        from ..imageio import read_image
        f = p.parent / F.file_name(diag["fit_error"], "diagnostics.fit_error")
        if not f.is_file():
            raise BTFFormatError(f"fit-error map: file {f.name} is missing", p, "diagnostics.fit_error")
        img, _ = read_image(f)
        if img.shape[:2] != (H, W):
            raise BTFFormatError(f"{img.shape[1]} x {img.shape[0]} pixels; expected {W} x {H} (the record's size)",
                                 f)
        fit_error = img[:, :, 0].astype(np.float64)
        if not np.all(np.isfinite(fit_error) & (fit_error >= 0)):
            raise BTFFormatError("negative or non-finite values; expected log RMSEs >= 0", f)
    base = arrays["basecolor"]
    if spaces.get("basecolor") == "sRGB":
        base = srgb_to_linear(base)
    n = 2.0 * arrays["normal"] - 1.0
    if convention == "DirectX":
        n[..., 1] = -n[..., 1]
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    height = arrays["height"]
    if (midlevel, scale_m) != (0.0, 0.001):  # the mm map as it is, to the bit
        height = (height - midlevel) * (scale_m * 1000.0)
    return TextureSet(rec, p.parent, base, n, arrays["roughness"], arrays["specular"], height, arrays["ao"],
                      arrays.get("sheen"), fit_error)
