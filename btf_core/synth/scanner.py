"""A simulated flatbed scanner and a ColorChecker grey row.

The scanner renders the whole material sample the way a CCD flatbed does (docs/method.md 3): a line lamp
parallel to the CCD axis at a fixed angle from the platen normal, a top-down view, the sample turned
by 90 degrees between scans, a little misregistration each time, the scanner's response curve,
noise and 16-bit quantisation. Everything that went into a scan is kept in its :class:`ScanResult`,
so later steps (registration, colour correction, photometric normals) can be *measured*.

Frames and conventions
----------------------
* Material: ``(u, v)`` in mm, origin top-left, ``v`` down; directions in the BTF frame
  (x = +u, y = -v, z = normal), see :mod:`btf_core.synth`.
* Scan image: pixel ``(x, y)`` = (column, row), row 0 at the top, **pixel centres at integer
  coordinates** (as in scipy.ndimage and OpenCV). Directions in the scan's image frame use
  x = right, y = up, z = out of the sample face (towards the CCD); an unturned, unmisregistered
  sample has its BTF frame equal to this frame.
* ``rotation_index = k`` means the sample was turned k x 90 degrees *clockwise* on the glass, so
  the image content turns k x 90 degrees counter-clockwise: with no misregistration,
  ``scan(k=1).image == np.rot90(scan(k=0).image)``.
* ``ScannerModel.lamp_azimuth_deg`` (phi0) is the azimuth of the direction towards the lamp in the
  scan image frame, degrees counter-clockwise from +x (right). Default 90: the lamp is towards the
  top of the image. In the *material* frame, scan k is lit from azimuth
  ``phi0 - 90 k - delta_k`` (delta_k: that scan's misregistration rotation, CCW positive).
  With the default, scans 0, 1, 2, 3 are lit from material +y, +x, -y, -x, which are docs/method.md 4's
  lights I^B_270, I^B_180, I^B_90 and I^B_0.
* ``ScanResult.transform`` is a 3 x 3 homogeneous matrix mapping material mm ``(u, v, 1)`` to scan
  pixel ``(x, y, 1)``; when a warp is present the material point ``(u, v)`` first moves to
  ``(u, v) + D(u, v)`` (:class:`WarpField`), which ``ScanResult.material_to_pixel`` applies.

Lamp model
----------
See :mod:`btf_core.synth.lamp` (Skala, Pan & Nedved's line lamp, its quadrature and the
shading correction).

Not modelled: the CCD lens's perspective across the platen (the view is straight down everywhere),
depth of field, interreflection with the glass and lid, lamp flicker.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import BTFFormatError, BTFValueError
from ..imageio import dpi_from_attributes, read_image, write_image
# The implementation lives in topic modules; this module is the public face:
#   scanner_model.py  ScannerModel, Misregistration, Warp, Fiducial, the response curve
#   lamp.py           the line lamp: directional samples, exact Lambertian irradiance
#   warp.py           WarpField, a realised non-rigid warp
#   flatbed.py        scan(), ScanResult, the pixel labels
#   colorchecker.py   the ColorChecker grey-row scan and its patch boxes
# The scan files (write_scan_tiff, read_scan_tiff) and truth_json stay here.
from .colorchecker import (COLORCHECKER_COLOUR_SRGB8, COLORCHECKER_CROPS, COLOURCHECKER_2014_GREYS, GREY_PATCH_NAMES,
                           PAPER_GREYS, colorchecker_scan, patch_boxes)
from .flatbed import (LABEL_CARRIER, LABEL_LID, LABEL_MATERIAL, ScanResult, estimate_evaluations, scan,
                      scan_rotations)
from .lamp import lamp_directions, line_lamp_irradiance, line_lamp_strength
from .scanner_model import (MM_PER_INCH, Fiducial, Misregistration, ScannerModel, Warp, _num, apply_response,
                            correct_response)
from .warp import WarpField

__all__ = [
    "COLORCHECKER_COLOUR_SRGB8", "COLORCHECKER_CROPS", "COLOURCHECKER_2014_GREYS", "GREY_PATCH_NAMES", "PAPER_GREYS",
    "colorchecker_scan", "patch_boxes",
    "LABEL_CARRIER", "LABEL_LID", "LABEL_MATERIAL", "ScanResult", "estimate_evaluations", "scan", "scan_rotations",
    "lamp_directions", "line_lamp_irradiance", "line_lamp_strength",
    "MM_PER_INCH", "Fiducial", "Misregistration", "ScannerModel", "Warp", "apply_response", "correct_response",
    "WarpField",
    "write_scan_tiff", "read_scan_tiff", "truth_json",
]


# ----------------------------------------------------------------------------------------------
# files


def write_scan_tiff(path, result, *, dpi: float | None = None) -> Path:
    """Write a scan as a 16-bit RGB TIFF whose resolution tags carry its dpi, atomically.

    Parameters
    ----------
    path : str or Path
        Output ``.tif``/``.tiff`` file.
    result : ScanResult or (H, W, 3) array_like
        The scan; for a bare array ``dpi`` is required.
    dpi : float, optional
        Overrides ``result.dpi``.

    Examples
    --------
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "flat.tif")
    >>> _ = write_scan_tiff(path, np.full((4, 6, 3), 0.5), dpi=300)
    >>> image, dpi = read_scan_tiff(path)
    >>> image.shape, dpi
    ((4, 6, 3), 300.0)
    """
    if isinstance(result, ScanResult):
        image, dpi = result.image, result.dpi if dpi is None else dpi
    else:
        image = np.asarray(result)
    if dpi is None:
        raise BTFValueError(f"write_scan_tiff {path}: no dpi given for a bare image")
    dpi = _num("dpi", dpi, lo=0.0, lo_open=True, owner="write_scan_tiff")
    if Path(path).suffix.lower() not in (".tif", ".tiff"):
        raise BTFValueError(f"write_scan_tiff: {path}; expected a .tif or .tiff name")
    if image.ndim != 3 or image.shape[2] != 3:
        raise BTFValueError(f"write_scan_tiff {path}: image of shape {image.shape}; expected (H, W, 3)")
    # The scan goes through the shared image writer (btf_core.imageio.write_image: atomic, zip-compressed
    # 16-bit RGB). Not btf_core.capture.acquire.write_scan, the capture's own writer: that one writes
    # uncompressed frames of the scanner's integer type, so every synthetic TIFF would change bytes (the
    # synthetic data are to stay bit-identical), and the simulator would depend on the SANE capture layer.
    attrs = {"XResolution": float(dpi), "YResolution": float(dpi), "ResolutionUnit": "inch",
             "Software": "btf_core.synth.scanner"}
    return write_image(path, image, dtype="uint16", attributes=attrs)


def read_scan_tiff(path) -> tuple[np.ndarray, float]:
    """Read a scan TIFF: (H, W, 3) float32 in [0, 1] and its dpi (from the resolution tags)."""
    img, attrs = read_image(path)
    dpi = dpi_from_attributes(attrs)
    if dpi is None:
        raise BTFFormatError(f"no usable resolution (XResolution={attrs.get('XResolution')!r}, "
                             f"ResolutionUnit={attrs.get('ResolutionUnit')!r}); expected dpi in the TIFF "
                             "resolution tags", path, "XResolution")
    return img, dpi



def truth_json(result: ScanResult) -> str:
    """``json.dumps`` of :meth:`ScanResult.to_json`, indented (for truth.json files)."""
    return json.dumps(result.to_json(), indent=1)
