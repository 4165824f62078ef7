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
           "srgb_to_linear", "viridis", "fit_error_view", "area_resize", "sheet_tile_size", "contact_sheet"]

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


def write_texture_set(result, out_dir, name: str, *, fmt: str = "png", source=None, inputs=()) -> dict:
    """Write a :class:`~btf_core.fit.fit.FitResult` as a texture set; returns the JSON record
    (with ``"json"``: the record file's path, not stored in it).

    Besides the maps it writes the diagnostics: the fit-error map and its view (when
    ``result.fit_error`` is not None) and the contact sheet, recorded under ``"diagnostics"``.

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
    diag_files, diag_data, diagnostics = _diagnostics(result, name, data, srgb=png)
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
        "diagnostics": diagnostics,
    }
    json_path = out / f"{name}_textureset.json"
    with output_set(out, f"{name}_textureset", inputs=inputs) as tmp:
        for key, fname in files.items():
            _write(tmp / fname, data[key], "float" if key == "height" else ("uint16" if png else "half"))
        for key, fname in diag_files.items():
            _write(tmp / fname, diag_data[key], "float" if key == "fit_error" else "uint8")
        (tmp / json_path.name).write_text(json.dumps(record, indent=1))
    return dict(record, json=str(json_path))


@dataclass
class TextureSet:
    """A texture set read back: the record and the maps as float arrays (H, W[, 3]).

    base_color is linear RGB (the sRGB encoding undone for PNG sets), normal unit vectors
    (OpenGL), height in mm; sheen is None when the set has none; fit_error the per-texel log RMSE
    of the fit (H, W), None when the set has no fit-error map.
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
    fit_error = None
    diag = F.dict(rec.get("diagnostics", {}), "diagnostics")
    if "fit_error" in diag:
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
    base = arrays["basecolor"].astype(np.float64)
    if spaces.get("basecolor") == "sRGB":
        base = srgb_to_linear(base)
    n = 2.0 * arrays["normal"].astype(np.float64) - 1.0
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return TextureSet(rec, p.parent, base, n, arrays["roughness"].astype(np.float64),
                      arrays["specular"].astype(np.float64), arrays["height"].astype(np.float64),
                      arrays["ao"].astype(np.float64),
                      arrays["sheen"].astype(np.float64) if "sheen" in arrays else None, fit_error)
