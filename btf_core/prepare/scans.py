"""Scanner files: finding the four scans in a folder, and loading them as float in [0, 1] with the dpi
from the file's metadata."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import filenames
from ..errors import BTFFormatError, BTFValueError
from ..imageio import dpi_xy_from_attributes

# Pixel formats a flatbed scanner or an image editor writes; anything else (32-bit integers,
# 1-bit, double) is far more likely a mistake than a scan.
ACCEPTED_FORMATS = {"uint8", "uint16", "half", "float"}
#: A scan whose brightest pixel is darker than this (of full scale) shows nothing: all black.
BLANK_MAX = 1.0 / 1024

#: the scan file names that ``btf synth`` and ``btf capture`` write (btf_core.filenames)
SYNTH_SCANS = filenames.SCANS
SCAN_SUFFIXES = (".tif", ".tiff", ".png", ".exr")
CAPTURE_MANIFEST = filenames.CAPTURE_MANIFEST


def _angle_of(name: str):
    """The turn angle a scan's file name states (``scan_90.tif``, ``leather-270.png``), or None."""
    hits = [int(m) for m in re.findall(r"(?<!\d)(0|90|180|270)(?!\d)", Path(name).stem)]
    return hits[-1] if hits else None


def find_scans(folder) -> tuple[list[Path], Path | None]:
    """The four scans (in the order 0, 90, 180, 270 degrees) and the ColorChecker scan in ``folder``.

    Looks, in this order, for a capture manifest (``capture.json`` of ``btf capture``, read by
    :func:`btf_core.capture.session.read_capture`), the names ``btf synth`` writes, and files whose names end in the
    turn angle (``..._0``, ``..._90``, ``..._180``, ``..._270``). The ColorChecker is a file whose name
    contains ``colorchecker`` or ``greys`` (None when there is none).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BTFFormatError("not a folder of scans", folder)
    if (folder / CAPTURE_MANIFEST).is_file():  # checked and explained by the capture module
        from ..capture.session import read_capture
        cap = read_capture(folder)
        return list(cap.scans), cap.colorchecker
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
    cc = next((p for p in files if re.search(r"colou?r.?checker|greys?", p.name, re.I)), None)
    if all((folder / n).is_file() for n in SYNTH_SCANS):
        return [folder / n for n in SYNTH_SCANS], cc
    by_angle = {}
    for p in files:
        a = _angle_of(p.name)
        if p != cc and a is not None:
            by_angle.setdefault(a, []).append(p)
    if sorted(by_angle) == [0, 90, 180, 270] and all(len(v) == 1 for v in by_angle.values()):
        return [by_angle[a][0] for a in (0, 90, 180, 270)], cc
    found = ", ".join(p.name for p in files) or "no image files"
    raise BTFFormatError(f"cannot tell which scans were taken at 0, 90, 180 and 270 degrees (found: {found}); "
                         "expected a capture.json, the names scan_0.tif ... scan_270.tif, or names ending in "
                         "the angle", folder)


#: TIFF/EXIF ``Orientation`` (TIFF 6.0: where the stored 0th row and 0th column are shown) -> what
#: turns the stored pixels into the image as shown: 5 is the transpose, 7 the anti-transpose.
ORIENTATIONS = {1: lambda a: a, 2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
                5: lambda a: a.transpose(1, 0, 2), 6: lambda a: np.rot90(a, -1),
                7: lambda a: np.rot90(a, -1)[::-1], 8: lambda a: np.rot90(a, 1)}
#: x and y resolutions closer than this (relative) are the same, as scanners round them
SQUARE_PIXELS_TOLERANCE = 1e-3


def load_scan(path, dpi: float | None = None) -> tuple[np.ndarray, float, dict]:
    """Read a scan (TIFF, PNG, EXR, ...; 8 or 16 bit or float) through OpenImageIO.

    Returns ``(image (H, W, 3) float32, dpi, info)``. ``dpi`` overrides the file's metadata; a
    file without a usable resolution and no ``dpi`` is an error that says so. Integer files are
    scaled to [0, 1]; grey files are expanded to three channels; alpha is dropped. The image is
    the one viewers show: a TIFF ``Orientation`` other than 1 is applied. Pixels that are not
    square (``YResolution`` other than ``XResolution``, e.g. a 1200 x 2400 dpi scan) are resampled
    to square ones at the lower resolution (:func:`btf_core.prepare.resample.to_square_pixels`);
    ``info`` says what was done.
    """
    from ..imageio import read_image
    path = Path(path)
    if not path.is_file():
        raise BTFFormatError("no such file", path)
    img, attrs = read_image(path)
    fmt = attrs.get("oiio:format", "")
    if fmt not in ACCEPTED_FORMATS:
        raise BTFFormatError(f"pixel format {fmt!r}; expected 8 or 16-bit integers or half/float", path, "bit depth")
    nch = img.shape[2]
    if nch in (1, 2):
        img = np.repeat(img[:, :, :1], 3, axis=2)
    elif nch >= 3:
        img = img[:, :, :3]
    try:
        orientation = int(attrs.get("Orientation", 1))
    except (TypeError, ValueError):
        orientation = 0
    if orientation not in ORIENTATIONS:
        raise BTFFormatError(f"Orientation {attrs.get('Orientation')!r}; expected 1 to 8 (TIFF 6.0)", path,
                             "Orientation")
    img = ORIENTATIONS[orientation](img)
    file_dpi_xy = dpi_xy_from_attributes(attrs)
    if file_dpi_xy is not None and orientation >= 5:  # the stored rows are shown as columns
        file_dpi_xy = file_dpi_xy[::-1]
    file_dpi = None if file_dpi_xy is None else file_dpi_xy[0]
    info = {"orientation": orientation}
    if dpi is None:
        if file_dpi_xy is None:
            raise BTFFormatError("no resolution in the file's metadata (XResolution/ResolutionUnit); "
                                 "give the scan's dpi with --dpi", path, "dpi")
        dx, dy = file_dpi_xy
        if abs(dx - dy) > SQUARE_PIXELS_TOLERANCE * max(dx, dy):
            from .resample import to_square_pixels
            img, dpi = to_square_pixels(img, dx, dy)
            info["square_pixels_from_dpi"] = [dx, dy]
        else:
            dpi = dx
    elif dpi <= 0:
        raise BTFValueError(f"dpi {dpi}: expected a positive resolution")
    if not np.all(np.isfinite(img)):
        raise BTFFormatError("non-finite pixel values", path, "pixels")
    lo, hi = float(img.min()), float(img.max())
    if hi - lo <= 0 or hi < BLANK_MAX:  # registration and the colour fit would divide by its zero contrast
        raise BTFFormatError(f"pixel values from {lo:.4g} to {hi:.4g}: a blank scan (lamp off, empty bed?); expected "
                             "a scan of the material", path, "pixels")
    return np.ascontiguousarray(img, dtype=np.float32), float(dpi), {"format": fmt, "file_dpi": file_dpi,
                                                                     "channels": nch, **info}
