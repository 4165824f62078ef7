"""Errors of scanner capture, in the core's exception family (:class:`btf_core.errors.BTFError`)."""

from __future__ import annotations

from ..errors import BTFError


class ScannerError(BTFError):
    """A scanner could not be opened, configured or read: the message names the device and the value.

    ``device`` is the SANE device name (or None), ``status`` the SANE status text when SANE gave one.
    """

    def __init__(self, message: str, device: str | None = None, status: str | None = None):
        self.device = device
        self.status = status
        super().__init__(f"{device}: {message}" if device else message)


class ScannerUnavailable(ScannerError):
    """A piece of the scanning stack is missing: python-sane, libsane or libusb. Says what to install."""


class CaptureError(BTFError):
    """A step of a guided capture failed; earlier scans are intact on disk.

    Attributes
    ----------
    step : str
        The step to repeat (e.g. ``"scan_180"``).
    captured : list of str
        File names already captured and kept in the capture folder.
    folder : str
        The capture folder.
    """

    def __init__(self, message: str, step: str, captured: list[str], folder: str):
        self.step = step
        self.captured = list(captured)
        self.folder = str(folder)
        super().__init__(message)
