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
``<name>_textureset.json``        the contract with the Blender side (below)
================================  ==============================================================

With ``format="exr"`` every map but the height is a half-float EXR instead of a PNG (the height
stays a float EXR). The suffixes are tags of Node Wrangler's Principled texture setup
(``basecolor``, ``normal``, ``roughness``, ``specular``, ``height``, ``ao``), so Ctrl+Shift+T
finds them; ``sheen`` matches no tag and is left for the add-on to connect.

``<name>_textureset.json``::

    {"format": "btf-textureset", "version": 1, "name": ..., "width": W, "height": H,
     "texel_mm": [du, dv], "size_mm": [W du, H dv],
     "maps": {"basecolor": file, "normal": ..., "roughness": ..., "specular": ..., "height": ...,
              "ao": ..., "sheen": ... (optional)},
     "colour_space": {"basecolor": "sRGB" (PNG) or "Linear Rec.709" (EXR), others "Non-Color"},
     "normal_convention": "OpenGL", "height_unit": "mm",
     "constants": {"ior": 1.5, "sheen_roughness": ..., "sheen_tint": [1, 1, 1]},
     "source": {"file", "size_bytes", "sha256"}, "fit": {residual statistics and settings}}

Every file goes to a temporary name first and all are renamed at the end, the JSON last, so a
failure never leaves a half-written set that looks complete.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..colour import linear_to_srgb
from ..errors import BTFFormatError, BTFValueError

__all__ = ["MAP_SUFFIXES", "FORMAT", "VERSION", "TextureSet", "map_files", "write_texture_set",
           "read_texture_set", "srgb_to_linear"]

FORMAT = "btf-textureset"
VERSION = 1
#: map key -> file-name suffix; the suffixes are Node Wrangler tags (its Principled setup).
MAP_SUFFIXES = {"basecolor": "basecolor", "normal": "normal", "roughness": "roughness",
                "specular": "specular", "height": "height", "ao": "ao", "sheen": "sheen"}
FORMATS = ("png", "exr")
_NAME_BAD = set('/\\:*?"<>|')


def srgb_to_linear(x) -> np.ndarray:
    """The sRGB transfer function inverted (IEC 61966-2-1), values in [0, 1]."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def map_files(name: str, *, fmt: str = "png", sheen: bool = False) -> dict:
    """File names of a texture set: map key -> file name."""
    ext = ".exr" if fmt == "exr" else ".png"
    keys = [k for k in MAP_SUFFIXES if k != "sheen" or sheen]
    return {k: f"{name}_{MAP_SUFFIXES[k]}{'.exr' if k == 'height' else ext}" for k in keys}


def _check_name(name: str) -> str:
    if not name or any(c in _NAME_BAD for c in name) or name.strip() != name or name.startswith("."):
        raise BTFValueError(f"texture set name {name!r}: expected a plain file-name stem (no path separators, "
                            "no leading dot or surrounding spaces)")
    return name


def _write(path: Path, data: np.ndarray, dtype: str) -> None:
    """Write (H, W) or (H, W, 3) ``data``; grey images get OpenImageIO's channel name 'Y'."""
    from ..imageio import write_image
    write_image(path, data, dtype=dtype)


def _source_record(path) -> dict | None:
    if path is None:
        return None
    p = Path(path)
    rec = {"file": str(p)}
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


def write_texture_set(result, out_dir, name: str, *, fmt: str = "png", source=None, inputs=()) -> dict:
    """Write a :class:`~btf_core.fit.fit.FitResult` as a texture set; returns the JSON record
    (with ``"json"``: the record file's path, not stored in it).

    The maps and the record are one output set (:func:`btf_core.publish.output_set`, named
    ``<name>_textureset``): they appear together or not at all, and a file in the folder that this
    tool did not write (``inputs`` among them) is never replaced."""
    from ..publish import output_set
    _check_name(name)
    if fmt not in FORMATS:
        raise BTFValueError(f"texture format {fmt!r}; expected one of {', '.join(FORMATS)}")
    out = Path(out_dir)
    sheen = result.sheen is not None
    files = map_files(name, fmt=fmt, sheen=sheen)
    png = fmt == "png"
    data = {
        "basecolor": (linear_to_srgb(np.clip(result.base_color, 0, 1)) if png else result.base_color),
        "normal": 0.5 * (np.asarray(result.normal) + 1.0),
        "roughness": result.roughness, "specular": result.specular,
        "height": result.height_mm - float(np.mean(result.height_mm)), "ao": result.ao,
    }
    if sheen:
        data["sheen"] = result.sheen
    du, dv = (float(v) for v in result.texel_mm)
    record = {
        "format": FORMAT, "version": VERSION, "name": name,
        "width": int(result.width), "height": int(result.height),
        "texel_mm": [du, dv], "size_mm": [result.width * du, result.height * dv],
        "maps": files,
        "colour_space": {k: ("sRGB" if png else "Linear Rec.709") if k == "basecolor" else "Non-Color" for k in files},
        "normal_convention": "OpenGL", "height_unit": "mm",
        "constants": dict(result.constants),
        "source": _source_record(source),
        "fit": dict(result.stats),
    }
    json_path = out / f"{name}_textureset.json"
    with output_set(out, f"{name}_textureset", inputs=inputs) as tmp:
        for key, fname in files.items():
            _write(tmp / fname, data[key], "float" if key == "height" else ("uint16" if png else "half"))
        (tmp / json_path.name).write_text(json.dumps(record, indent=1))
    return dict(record, json=str(json_path))


@dataclass
class TextureSet:
    """A texture set read back: the record and the maps as float arrays (H, W[, 3]).

    base_color is linear RGB (the sRGB encoding undone for PNG sets), normal unit vectors
    (OpenGL), height in mm; sheen is None when the set has none.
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

    @property
    def texel_mm(self) -> tuple:
        return tuple(self.record["texel_mm"])


def read_texture_set(json_path) -> TextureSet:
    """Read ``<name>_textureset.json`` and its maps; errors name the file and the field."""
    from ..imageio import read_image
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
    arrays = {}
    for key in ("basecolor", "normal", "roughness", "specular", "height", "ao", "sheen"):
        if key not in maps:
            if key == "sheen":
                continue
            raise BTFFormatError(f"no {key!r} map; expected basecolor, normal, roughness, specular, height, ao",
                                 p, "maps")
        f = p.parent / maps[key]
        if not f.is_file():
            raise BTFFormatError(f"map {key!r}: file {f.name} is missing", p, f"maps.{key}")
        img, _ = read_image(f)
        if img.shape[:2] != (H, W):
            raise BTFFormatError(f"{img.shape[1]} x {img.shape[0]} pixels; expected {W} x {H} (the record's size)",
                                 f)
        want = 3 if key in ("basecolor", "normal") else 1
        if img.shape[2] < want:
            raise BTFFormatError(f"{img.shape[2]} channels; expected {want}", f)
        if not np.all(np.isfinite(img)):
            raise BTFFormatError("non-finite pixel values; expected finite map values", f)
        arrays[key] = img[:, :, :3] if want == 3 else img[:, :, 0]
    base = arrays["basecolor"].astype(np.float64)
    if spaces.get("basecolor") == "sRGB":
        base = srgb_to_linear(base)
    n = 2.0 * arrays["normal"].astype(np.float64) - 1.0
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return TextureSet(rec, p.parent, base, n, arrays["roughness"].astype(np.float64),
                      arrays["specular"].astype(np.float64), arrays["height"].astype(np.float64),
                      arrays["ao"].astype(np.float64),
                      arrays["sheen"].astype(np.float64) if "sheen" in arrays else None)
