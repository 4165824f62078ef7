"""Loading scanner files: pixels as float in [0, 1] and the dpi from the file's metadata."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BTFFormatError, BTFValueError
from ..imageio import dpi_from_attributes

# Pixel formats a flatbed scanner or an image editor writes; anything else (32-bit integers,
# 1-bit, double) is far more likely a mistake than a scan.
ACCEPTED_FORMATS = {"uint8", "uint16", "half", "float"}
#: A scan whose brightest pixel is darker than this (of full scale) shows nothing: all black.
BLANK_MAX = 1.0 / 1024


def load_scan(path, dpi: float | None = None) -> tuple[np.ndarray, float, dict]:
    """Read a scan (TIFF, PNG, EXR, ...; 8 or 16 bit or float) through OpenImageIO.

    Returns ``(image (H, W, 3) float32, dpi, info)``. ``dpi`` overrides the file's metadata; a
    file without a usable resolution and no ``dpi`` is an error that says so. Integer files are
    scaled to [0, 1]; grey files are expanded to three channels; alpha is dropped.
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
    file_dpi = dpi_from_attributes(attrs)
    if dpi is None:
        if file_dpi is None:
            raise BTFFormatError("no resolution in the file's metadata (XResolution/ResolutionUnit); "
                                 "give the scan's dpi with --dpi", path, "dpi")
        dpi = file_dpi
    elif dpi <= 0:
        raise BTFValueError(f"dpi {dpi}: expected a positive resolution")
    if not np.all(np.isfinite(img)):
        raise BTFFormatError("non-finite pixel values", path, "pixels")
    lo, hi = float(img.min()), float(img.max())
    if hi - lo <= 0 or hi < BLANK_MAX:  # registration and the colour fit would divide by its zero contrast
        raise BTFFormatError(f"pixel values from {lo:.4g} to {hi:.4g}: a blank scan (lamp off, empty bed?); expected "
                             "a scan of the material", path, "pixels")
    return np.ascontiguousarray(img, dtype=np.float32), float(dpi), {"format": fmt, "file_dpi": file_dpi,
                                                                     "channels": nch}
