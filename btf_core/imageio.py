"""Image files through OpenImageIO: float arrays in, float arrays out.

Arrays are (height, width, channels), row 0 at the top, linear values unless said otherwise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import BTFFormatError, BTFValueError
from .publish import deferred_interrupts, image_write_error
from .util import atomic_output

_FLOAT_EXT = {".exr", ".hdr", ".tif", ".tiff", ".pfm"}


def write_image(path, image, *, dtype: str | None = None, attributes: dict | None = None) -> Path:
    """Write ``image`` (H, W) or (H, W, C) to ``path``; the format follows the extension.

    ``dtype``: 'half', 'float', 'uint16' or 'uint8'; default: half for EXR, float for other
    float-capable formats, uint16 for PNG. Integer outputs take values in [0, 1] (clipped).
    """
    import OpenImageIO as oiio

    a = np.asarray(image, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] < 1:
        raise BTFValueError(f"write_image {path}: array of shape {a.shape}; expected (H, W) or (H, W, C)")
    ext = Path(path).suffix.lower()
    if dtype is None:
        dtype = "half" if ext == ".exr" else ("float" if ext in _FLOAT_EXT else "uint16")
    types = {"half": oiio.HALF, "float": oiio.FLOAT, "uint16": oiio.UINT16, "uint8": oiio.UINT8}
    if dtype not in types:
        raise BTFValueError(f"write_image: dtype {dtype!r}; expected one of {', '.join(types)}")
    if dtype == "uint16":
        data = np.round(np.clip(a, 0, 1) * 65535).astype(np.uint16)
    elif dtype == "uint8":
        data = np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)
    else:
        data = a
    h, w, c = a.shape
    with atomic_output(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise BTFValueError(f"{path}: OpenImageIO cannot write this file type ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, c, types[dtype])
        if c == 3:
            spec.channelnames = ("R", "G", "B")
        # No write time unless asked for: OpenEXR stamps one otherwise, and the same data would
        # give other bytes on every run (a library is content-hashed; a cluster run must match).
        for k, v in {"DateTime": "", **(attributes or {})}.items():
            spec.attribute(k, v)
        # A Ctrl-C between open and write left libpng to print "No IDATs written into file" under
        # btf's one line (1 of 20 interrupted fits): the image is written whole, then the interrupt.
        with deferred_interrupts():
            ok = out.open(str(tmp), spec) and out.write_image(data) and out.close()
        if not ok:
            raise image_write_error(path, out.geterror())
    return Path(path)


def _one_line(*texts) -> str:
    """OpenImageIO's error text on one line: libtiff reports a line per strip it could not read."""
    lines = [line.strip() for t in texts for line in (t or "").splitlines() if line.strip()]
    if not lines:
        return "no reason given"
    return lines[0][:300] + (f" (and {len(lines) - 1} more like it)" if len(lines) > 1 else "")


def read_image(path) -> tuple[np.ndarray, dict]:
    """Read an image as float32 (H, W, C) in [0, 1] for integer files, plus its attributes.

    Raises :class:`~btf_core.errors.BTFFormatError` naming the file, in one line, for a file
    OpenImageIO cannot open or decode (not an image, truncated, damaged).
    """
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BTFFormatError(f"OpenImageIO cannot read it ({_one_line(oiio.geterror())}); expected an image file "
                             "(TIFF, PNG, EXR, ...)", path)
    try:
        spec = inp.spec()
        data = inp.read_image(format=oiio.FLOAT)
        if data is None:
            # both error queues are read, so that OpenImageIO has no pending message to print at exit
            raise BTFFormatError(f"reading pixels failed ({_one_line(inp.geterror(), oiio.geterror())}); expected "
                                 f"{spec.width} x {spec.height} pixels (a truncated or damaged file?)", path)
        attrs = header_attributes(inp)
        attrs["oiio:format"] = str(spec.format)
    finally:
        inp.close()
    a = np.asarray(data, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    return a, attrs


def header_attributes(inp) -> dict:
    """An open OpenImageIO ``ImageInput``'s attributes, with its format's name (``oiio:format_name``)."""
    attrs = {a.name: a.value for a in inp.spec().extra_attribs}
    attrs["oiio:format_name"] = inp.format_name()
    return attrs


def dpi_from_attributes(attrs: dict) -> float | None:
    """The resolution in dots per inch from OpenImageIO attributes, or None when absent (along the
    rows, ``XResolution``; :func:`dpi_xy_from_attributes` gives both axes)."""
    xy = dpi_xy_from_attributes(attrs)
    return None if xy is None else xy[0]


def dpi_xy_from_attributes(attrs: dict) -> tuple[float, float] | None:
    """``(x, y)`` dots per inch from OpenImageIO attributes (``XResolution``, ``YResolution``,
    ``ResolutionUnit``), or None without a usable ``XResolution``; y is x where the file has none.
    A TIFF without a ResolutionUnit tag is in inches, TIFF 6.0's default (``oiio:format_name``
    "tiff", as :func:`read_image` and :func:`header_attributes` give it)."""
    unit = str(attrs.get("ResolutionUnit", "in" if attrs.get("oiio:format_name") == "tiff" else "")).lower()
    if unit in ("in", "inch", "inches", "2"):
        per_inch = 1.0
    elif unit in ("cm", "centimeter", "centimetre", "3"):
        per_inch = 2.54
    else:
        return None  # "none" or unknown: a pixel aspect only, not a physical size

    def value(name):
        try:
            v = float(attrs.get(name))
        except (TypeError, ValueError):
            return None
        return v * per_inch if np.isfinite(v) and v > 0 else None

    x = value("XResolution")
    if x is None:
        return None
    y = value("YResolution")
    return x, (x if y is None else y)


def write_image_rows(path, width: int, height: int, channels: int, rows, *, dtype: str = "uint16",
                     attributes: dict | None = None) -> Path:
    """Write an image strip by strip, for images too large to hold twice in memory.

    ``rows`` yields ``(y0, block)`` with ``block`` (n, width, channels) already in the file's type
    (``uint16``, ``uint8`` or float32 for 'float'), in increasing ``y0`` covering every row once.
    """
    import OpenImageIO as oiio

    types = {"half": oiio.HALF, "float": oiio.FLOAT, "uint16": oiio.UINT16, "uint8": oiio.UINT8}
    with atomic_output(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise BTFValueError(f"{path}: OpenImageIO cannot write this file type ({oiio.geterror()})")
        spec = oiio.ImageSpec(int(width), int(height), int(channels), types[dtype])
        if channels == 3:
            spec.channelnames = ("R", "G", "B")
        # No write time unless asked for: OpenEXR stamps one otherwise, and the same data would
        # give other bytes on every run (a library is content-hashed; a cluster run must match).
        for k, v in {"DateTime": "", **(attributes or {})}.items():
            spec.attribute(k, v)
        if not out.open(str(tmp), spec):
            raise image_write_error(path, out.geterror())
        try:
            for y0, block in rows:
                block = np.ascontiguousarray(block)
                if not out.write_scanlines(int(y0), int(y0) + block.shape[0], 0, block):
                    raise image_write_error(path, out.geterror())
        finally:
            closed = out.close()
        if not closed:
            raise image_write_error(path, out.geterror())
    return Path(path)
