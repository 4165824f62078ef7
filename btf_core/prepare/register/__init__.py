"""Automatic, sub-pixel, affine registration of the four flatbed scans (docs/method.md 3).

Scan k shows the sample turned k x 90 degrees, lit by a lamp that is fixed in the scanner, so the
shading of every bump differs between scans. Intensity-based matching is biased by that change
(docs/sources.md, scanner photometry 2.3: raw-grey ECC converges about 6 px off). This module
therefore matches

* the **printed carrier** (fiducial) when there is one: flat and matte, it looks the same under
  every lamp position and does not follow the material's non-rigid warp, so masked ECC on its
  grey values is both unbiased and precise (``method="fiducial"``);
* otherwise the **gradient magnitude** of the grey image (``method="gradient-ecc"``), which keeps
  the sample's outline and its albedo edges and is far less sensitive to the light direction;
  where no lid shows an outline, that of the grey image divided by its local mean
  (``texture_feature="flat-gradient"``), which a relief's slowly varying shading does not move.

Steps: (1) the quarter turn (and optionally a mirror): every ``np.rot90`` candidate is scored by
Hann-windowed phase correlation plus NCC of downsampled, locally normalised grey images; (2) the
coarse translation from the same correlation; (3) coarse-to-fine ``cv2.findTransformECC`` with an
affine model (a flatbed's axes are not equally scaled, docs/sources.md, scanner photometry 1.3, so a
rigid model leaves pixels of error after a 90-degree turn); for colour scans without a carrier, ECC
is tried on the gradient magnitude of the chromaticity as well and the feature that matches better
is kept;
(4) optionally a smooth non-rigid residual, fitted on **chromaticity** (never luminance: shading
would be read as motion), cross-checked on gradient magnitude and dropped where the texture varies
in one direction only over most of the sample (a grain: along it neither the flow nor the
residual sees anything); (5) quality figures, a
:class:`~btf_core.errors.BTFValueError` naming them when they say the result cannot be trusted.
For a series of turned scans, :func:`refine_flows` then tests whether the chromaticity pattern
itself moves with the lamp (highlights and coloured shadows rather than albedo: leather) and, if
so, refits the flows with that displacement as a separate unknown: the interior's chromaticity
gives their shape, the sample's outline their level.

Measured on the synthetic scanner (:mod:`btf_core.synth.scanner`, 150-200 dpi, 20-22 mm samples;
RMS over the material of the mapping error against the known transforms): 0.01-0.04 px with the
carrier, 0.02-0.07 px without it (leather, wallpaper, wood; 0.1-0.3 px when the scan is rendered
without anti-aliasing), 0.15-0.25 px with the default 0.2 mm warp and the flow on wallpaper and
cloth. On leather the pairwise chromaticity flow follows the lamp (1.2-1.7 px off, worse than the
affine alone); with :func:`refine_flows` it is 0.14-0.41 px (0.4-1.2 px with the affine only).
A 2688 x 2688 scan (50 mm at 1200 dpi) registers in about 5 s without the carrier (0.06-0.09 px;
1.8 s and 0.3 px with ``max_ecc_side=1400``) and in about 2 s with it (0.01-0.02 px), on two cores.

Conventions
-----------
Pixel ``(x, y)`` = (column, row), pixel centres at integer coordinates (as in OpenCV, scipy and
:mod:`btf_core.synth.scanner`). :attr:`Registration.matrix` maps a *reference* pixel to a pixel of
the *original* scan as it was passed in (not rotated, not mirrored)::

    [x_s, y_s] = matrix @ [x_r + flow[y_r, x_r, 0], y_r + flow[y_r, x_r, 1], 1]

so resampling a scan into the reference frame is sampling it at those positions
(:func:`warp`). ``rotation_k`` and ``mirrored`` only describe the coarse turn that the matrix
contains: ``np.rot90(np.fliplr(scan) if mirrored else scan, rotation_k)`` is the scan roughly in
the reference orientation. For scan k of the usual series (sample turned k x 90 degrees
clockwise, content counter-clockwise) ``rotation_k == (-k) % 4``.
"""


# One algorithm per module; what other modules and the tests use is re-exported here, by submodule:
# base (constants, small helpers), result (Registration, flow_at), phase (phase correlation), rotation
# (quarter turn), fiducial (printed carrier), features and ecc (affine ECC), quality (figures), flow
# (non-rigid residual), lamp (refine_flows), warping (warp), core (register).
from .base import (BYTES_PER_PIXEL, LAMP_MODEL_RATIO, MAX_FLOW_APERTURE_FRACTION, MAX_FLOW_DISAGREEMENT_PX,
                   MAX_RESIDUAL_GRADIENT_PX, MAX_RESIDUAL_PX, MIN_CORRELATION, _FIDUCIAL_MIN_AXIALITY, _FLOW_BASIN_PX,
                   _NULL_FLOOR, _NULL_MARGIN, _grey, residual_limit_px, scan_threads)
from .result import Registration, flow_at
from .rotation import find_rotation, rotation_matrix
from .fiducial import detect_fiducial
from .features import _feature
from .quality import _match_correlation, _split_residual, correlation_accepted
from .flow import _flow_aperture, _flow_factors, _flow_field
from .lamp import _nearest_inside, refine_flows
from .warping import warp
from .core import register

__all__ = ["Registration", "find_rotation", "register", "refine_flows", "warp", "detect_fiducial",
           "rotation_matrix", "flow_at", "MIN_CORRELATION", "MAX_RESIDUAL_PX", "MAX_RESIDUAL_GRADIENT_PX",
           "LAMP_MODEL_RATIO", "MAX_FLOW_DISAGREEMENT_PX", "MAX_FLOW_APERTURE_FRACTION", "residual_limit_px"]

# Names outside __all__ that other modules (btf_core.prepare.pipeline, lamp_matched, precision, checks) and the
# tests read from this package, public and private.
_ALSO_EXPORTED = (BYTES_PER_PIXEL, scan_threads, correlation_accepted, _FIDUCIAL_MIN_AXIALITY, _FLOW_BASIN_PX,
                  _NULL_FLOOR, _NULL_MARGIN, _grey, _feature, _match_correlation, _split_residual, _flow_aperture,
                  _flow_factors, _flow_field, _nearest_inside)
