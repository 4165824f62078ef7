"""Scanner capture: find the flatbed scanner and acquire the four rotated scans and the ColorChecker.

* :mod:`.devices` -- ``btf scanners``: the scanners SANE sees, and USB scanners that are plugged in but
  have no working SANE backend (pyusb, read-only), with what to install.
* :mod:`.acquire` -- one SANE device: option discovery, the method's settings (resolution, 16-bit colour,
  the backend's automatic colour correction off), 16-bit frames through python-sane's ``arr_scan`` and
  16-bit TIFFs with their dpi.
* :mod:`.session` -- the guided sequence as a step-wise, cancellable object (:class:`CaptureSession`)
  that the command line, tests and the Blender panel drive alike, and the capture manifest
  (``capture.json``) that ``btf prepare`` reads.
* :mod:`.cli` -- ``btf scanners`` and ``btf capture``.

python-sane and pyusb are imported only when a scanner is actually used, so the rest of the core (and
``btf prepare`` on a capture folder) works without them.
"""

from .errors import CaptureError, ScannerError, ScannerUnavailable

__all__ = ["CaptureError", "ScannerError", "ScannerUnavailable"]
