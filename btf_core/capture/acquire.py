"""One SANE scanner: option discovery, the method's settings, 16-bit frames, 16-bit TIFFs with their dpi.

The method (docs/method.md 3) scans at 1200 dpi, 16-bit RGB, with every automatic colour correction of the
scanner switched off. SANE option names differ between backends, so settings are found by discovery:
``mode`` is set to the backend's colour mode, ``depth`` to 16, ``resolution`` (or ``x-resolution`` and
``y-resolution``) to the dpi, the geometry ``tl-x``/``tl-y``/``br-x``/``br-y`` to the scan area, and
every option in :data:`COLOUR_CORRECTION_OFF` that the backend offers to its "off" value. What was set,
what was read back and what the backend does not offer is returned, for the capture manifest.

Frames come from python-sane's ``arr_snap`` path (:func:`_arr_snap`), which keeps 16-bit samples (its
PIL ``scan()`` is wrong at 16 bits: it reinterprets the bytes as an 8-bit image twice as tall).
Its reader ignores padding at the end of lines (``bytes_per_line``) and misreads three-pass frames,
so :func:`frame_problem` refuses both before a line is read. python-sane 2.9.2 crashes the
interpreter when its progress callback raises, so the callback here never raises: a cancel request
calls ``sane_cancel`` (allowed at any time by the SANE standard) and the scan ends with SANE's
"cancelled" status, which becomes :class:`btf_core.errors.BTFCancelled`.

Examples
--------
>>> opt = OptionInfo("color-correction", "color_correction", "Color correction", "", "string", "none",
...                  ["Built in CCT profile", "None", "User defined CCT profile"], True, True,
...                  "Built in CCT profile")
>>> choose_off_value(opt, ("None", "No Correction"))
'None'
>>> parse_option_value(OptionInfo("preview", "preview", "", "", "bool", "none", None, True, True, 0), "no")
False
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BTFCancelled, BTFValueError
from .devices import SaneDevice, sane_devices, sane_lock, sane_module
from .errors import ScannerError

MM_PER_INCH = 25.4

_TYPES = {0: "bool", 1: "int", 2: "fixed", 3: "string", 4: "button", 5: "group"}
_UNITS = {0: "none", 1: "pixel", 2: "bit", 3: "mm", 4: "dpi", 5: "percent", 6: "microsecond"}

#: Options that apply an automatic correction to the pixels, and the value that switches it off: a
#: tuple of acceptable string values (first offered one wins, case-insensitive) or a bool/number.
#: Names as SANE spells them with ``-`` replaced by ``_`` (python-sane's attribute names).
COLOUR_CORRECTION_OFF: tuple[tuple[str, object], ...] = (
    # epson2 ("None" / "Built in CCT profile" / ...), epkowa ("No Correction" / "User defined" / ...)
    ("color_correction", ("None", "No Correction", "Off", "Disabled")),
    # epkowa's tone curve; a linear (1.0) user curve is the uncorrected response
    ("gamma_correction", ("User defined (Gamma=1.0)", "None", "Off", "Linear")),
    # epson2 / epkowa: text/photo area segmentation changes pixels by content
    ("auto_area_segmentation", False),
    # backends with automatic exposure or levels (e.g. some HP, Plustek, pixma)
    ("auto_exposure", False),
    ("auto_levels", False),
    ("auto_color", False),
    # software post-processing in fujitsu, canon_dr, kodak...: deskew, crop and despeckle move or alter pixels
    ("swdeskew", False),
    ("swcrop", False),
    ("swdespeck", 0),
    # the generic SANE enhancement options; 0 is neutral when the range includes it
    ("brightness", 0),
    ("contrast", 0),
    ("sharpness", 0),
    ("preview", False),
)


@dataclass(frozen=True)
class OptionInfo:
    """A SANE option as the backend describes it, and its current value.

    ``type``: bool, int, fixed, string or button; ``unit``: none, pixel, bit, mm, dpi, percent,
    microsecond; ``constraint``: None, a ``(min, max, step)`` range or a list of allowed values.
    """

    name: str
    py_name: str
    title: str
    desc: str
    type: str
    unit: str
    constraint: object
    active: bool
    settable: bool
    value: object = None

    def to_json(self) -> dict:
        d = asdict(self)
        if isinstance(self.constraint, tuple):
            d["constraint"] = {"min": self.constraint[0], "max": self.constraint[1], "step": self.constraint[2]}
        return d


def choose_off_value(opt: OptionInfo, wanted):
    """The value of ``opt`` that switches a correction off, or None when the backend offers none.

    ``wanted`` is a tuple of acceptable strings (matched case-insensitively against a string list,
    first match wins) or a single bool/number (checked against a range constraint).
    """
    if isinstance(wanted, tuple):
        if opt.type != "string" or not isinstance(opt.constraint, list):
            return None
        offered = {str(v).lower(): v for v in opt.constraint}
        for w in wanted:
            if w.lower() in offered:
                return offered[w.lower()]
        return None
    if isinstance(wanted, bool):
        return wanted if opt.type == "bool" else None
    if opt.type in ("int", "fixed"):
        c = opt.constraint
        if isinstance(c, tuple) and not (c[0] <= wanted <= c[1]):
            return None
        if isinstance(c, list) and wanted not in c:
            return None
        return wanted
    return None


def parse_option_value(opt: OptionInfo, text: str):
    """Turn ``NAME=VALUE`` text from the command line into the option's type (bool, int, float, str)."""
    t = str(text).strip()
    if opt.type == "bool":
        low = t.lower()
        if low in ("1", "yes", "true", "on"):
            return True
        if low in ("0", "no", "false", "off"):
            return False
        raise BTFValueError(f"option {opt.name}={text!r}: expected yes or no")
    if opt.type in ("int", "fixed"):
        try:
            v = float(t)
        except ValueError:
            raise BTFValueError(f"option {opt.name}={text!r}: expected a number") from None
        return int(round(v)) if opt.type == "int" else v
    if opt.type == "string":
        if isinstance(opt.constraint, list):
            for c in opt.constraint:
                if str(c).lower() == t.lower():
                    return c
            raise BTFValueError(f"option {opt.name}={text!r}: expected one of {', '.join(map(repr, opt.constraint))}")
        return t
    raise BTFValueError(f"option {opt.name}: a {opt.type} option has no value to set")


def _describe(dev) -> dict[str, OptionInfo]:
    out = {}
    for t in dev.get_options():
        index, name, title, desc, typ, unit, _size, cap, constraint = t[:9]
        if typ == 5 or not name:  # groups, and option 0 (the option count)
            continue
        o = dev[str(name).replace("-", "_")]
        active, settable = bool(o.is_active()), bool(o.is_settable())
        value = None
        if active and typ not in (4, 5):
            with contextlib.suppress(Exception):  # some backends refuse to read write-only values
                value = getattr(dev, o.py_name)
        if isinstance(constraint, list):
            constraint = list(constraint)
        out[o.py_name] = OptionInfo(str(name), o.py_name, str(title or ""), str(desc or ""), _TYPES.get(typ, str(typ)),
                                    _UNITS.get(unit, str(unit)), constraint, active, settable,
                                    value if isinstance(value, (bool, int, float, str, type(None))) else str(value))
    return out


@dataclass
class ScanSettings:
    """What to scan: resolution (dots per inch), bits per sample, colour mode, area and extra options.

    ``area_mm`` is ``(left, top, width, height)`` on the scanner's bed in mm, None for the whole bed.
    ``options`` maps SANE option names (``-`` or ``_``) to values (typed, or text as on the command line);
    they are applied after the method's settings, so they override them.
    """

    dpi: float = 1200.0
    depth: int = 16
    mode: str = "color"
    area_mm: tuple[float, float, float, float] | None = None
    source: str | None = "flatbed"
    colour_correction_off: bool = True
    options: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"dpi": self.dpi, "depth": self.depth, "mode": self.mode,
                "area_mm": None if self.area_mm is None else list(self.area_mm), "source": self.source,
                "colour_correction_off": self.colour_correction_off,
                "options": {k: v for k, v in self.options.items()}}


@dataclass
class Configuration:
    """What :meth:`Scanner.configure` did: the options set (value read back), the colour-correction
    switches, the actual resolution and scan area, and the expected frame size."""

    applied: dict
    colour_correction: dict
    dpi: float
    area_mm: tuple[float, float, float, float] | None
    width: int
    height: int
    depth: int

    def to_json(self) -> dict:
        return {"applied": self.applied, "colour_correction": self.colour_correction, "dpi": self.dpi,
                "area_mm": None if self.area_mm is None else list(self.area_mm),
                "width": self.width, "height": self.height, "depth": self.depth}


def _status(e) -> str:
    return str(e.args[0]) if getattr(e, "args", None) else str(e)


class Scanner:
    """An open SANE device.

    Parameters
    ----------
    device : str
        SANE device name, as ``btf scanners`` lists it (e.g. ``test:0``).

    Raises
    ------
    ScannerError
        The device is not there or cannot be opened; the message lists the devices SANE sees.
    ScannerUnavailable
        python-sane or libsane is missing.
    """

    def __init__(self, device: str):
        self.device = str(device)
        sane = sane_module()
        self._sane_error = sane._sane.error
        self.info = SaneDevice(self.device, "", "", "")
        with sane_lock():
            try:
                self._dev = sane.open(self.device)
            except Exception as e:  # _sane.error: "Invalid argument" for a name no backend claims
                seen = ", ".join(d.name for d in sane_devices()) or "none"
                raise ScannerError(f"cannot be opened ({_status(e)}); SANE sees: {seen}. A USB scanner's name "
                                   "changes when it is plugged in again: `btf scanners` lists the current names",
                                   self.device, _status(e)) from None
            for d in sane_devices():
                if d.name == self.device:
                    self.info = d
        self._cancel_requested = False

    # ---- options --------------------------------------------------------------------------------

    def options(self) -> dict[str, OptionInfo]:
        """Every option of the device (keyed by python-sane's name, ``-`` as ``_``) with its current value."""
        self._check_open()
        try:
            return _describe(self._dev)
        except self._sane_error as e:
            raise ScannerError(f"options could not be read: {_status(e)}", self.device, _status(e)) from None

    def set_option(self, name: str, value):
        """Set one option and return the value the backend kept (backends round to their steps)."""
        self._check_open()
        key = str(name).replace("-", "_")
        opts = self.options()
        if key not in opts:
            raise ScannerError(f"has no option {name!r}; it has: {', '.join(sorted(o.name for o in opts.values()))}",
                               self.device)
        o = opts[key]
        if not o.active or not o.settable:
            raise ScannerError(f"option {o.name} is {'inactive' if not o.active else 'not settable by software'} "
                               "in the current mode", self.device)
        if isinstance(value, str) and o.type != "string":
            value = parse_option_value(o, value)
        elif o.type == "int":
            value = int(round(float(value)))
        elif o.type == "fixed":
            value = float(value)
        elif o.type == "bool":
            value = bool(value)
        c = o.constraint
        if isinstance(c, list) and value not in c:
            raise ScannerError(f"option {o.name}: value {value!r}; expected one of {', '.join(map(repr, c))}",
                               self.device)
        if isinstance(c, tuple) and o.type in ("int", "fixed") and not (c[0] - 1e-9 <= value <= c[1] + 1e-9):
            raise ScannerError(f"option {o.name}: value {value!r} {o.unit}; expected {c[0]:g} to {c[1]:g}", self.device)
        try:
            setattr(self._dev, key, value)
            return getattr(self._dev, key)
        except self._sane_error as e:
            raise ScannerError(f"option {o.name} = {value!r} refused: {_status(e)}", self.device, _status(e)) from None
        except (AttributeError, TypeError) as e:
            raise ScannerError(f"option {o.name} = {value!r} refused: {e}", self.device) from None

    def configure(self, settings: ScanSettings) -> Configuration:
        """Apply the method's settings, then ``settings.options``; read everything back.

        Order matters: source and mode first (they change which depths, resolutions and geometry
        ranges exist), then depth and resolution, the correction switches, the extra options, and the
        geometry last.
        """
        opts = self.options()
        applied: dict = {}

        def put(name, value):
            applied[opts[name].name] = self.set_option(name, value)

        def usable(name):
            return name in opts and opts[name].active and opts[name].settable

        if settings.source and usable("source") and isinstance(opts["source"].constraint, list):
            pick = _pick_string(opts["source"].constraint, settings.source)
            if pick is not None:
                put("source", pick)
                opts = self.options()
        if usable("mode"):
            modes = opts["mode"].constraint if isinstance(opts["mode"].constraint, list) else []
            pick = _pick_mode(modes, settings.mode)
            if pick is None:
                raise ScannerError(f"offers no {settings.mode} mode (modes: {', '.join(map(str, modes))})", self.device)
            put("mode", pick)
            opts = self.options()
        if usable("depth"):
            c = opts["depth"].constraint
            ok = (settings.depth in c) if isinstance(c, list) else (not isinstance(c, tuple) or c[0] <= settings.depth <= c[1])
            if not ok:
                raise ScannerError(f"offers bit depths {c}, not {settings.depth}; the method needs 16-bit samples "
                                   "(docs/method.md 3); pass --depth 8 to accept 8-bit scans", self.device)
            put("depth", settings.depth)
            opts = self.options()
        res_names = [n for n in ("resolution",) if usable(n)] or [n for n in ("x_resolution", "y_resolution") if usable(n)]
        if not res_names:
            raise ScannerError("has no settable resolution option (resolution, x-resolution)", self.device)
        for n in res_names:
            c = opts[n].constraint
            if isinstance(c, list) and not any(abs(float(v) - settings.dpi) < 1e-6 for v in c):
                raise ScannerError(f"resolution {settings.dpi:g} dpi not offered; it offers {', '.join(f'{v:g}' for v in c)}",
                                   self.device)
            if isinstance(c, tuple) and not (c[0] <= settings.dpi <= c[1]):
                raise ScannerError(f"resolution {settings.dpi:g} dpi; it offers {c[0]:g} to {c[1]:g} dpi", self.device)
            put(n, settings.dpi)
        opts = self.options()
        dpis = [float(getattr(self._dev, n)) for n in res_names]
        if max(dpis) - min(dpis) > 1e-6:
            raise ScannerError(f"x and y resolutions differ after setting {settings.dpi:g} dpi: {dpis}", self.device)
        dpi = dpis[0]
        colour = {"switched_off": {}, "left_on": {}, "not_offered": []}
        if settings.colour_correction_off:
            for name, wanted in COLOUR_CORRECTION_OFF:
                if not usable(name):
                    colour["not_offered"].append(name.replace("_", "-"))
                    continue
                value = choose_off_value(opts[name], wanted)
                if value is None:
                    colour["left_on"][opts[name].name] = opts[name].value
                    continue
                put(name, value)
                colour["switched_off"][opts[name].name] = applied[opts[name].name]
                opts = self.options()
        for name, value in settings.options.items():
            key = str(name).replace("-", "_")
            if key not in opts:
                self.set_option(name, value)  # raises, listing the options the device has
            put(key, value)
            opts = self.options()
        area = self._set_area(settings.area_mm, dpi, put, opts)
        w, h, depth = self._frame_size()
        return Configuration(applied, colour, dpi, area, w, h, depth)

    def _set_area(self, area_mm, dpi, put, opts):
        names = ("tl_x", "tl_y", "br_x", "br_y")
        if not all(n in opts and opts[n].active and opts[n].settable for n in names):
            if area_mm is not None:
                raise ScannerError("has no settable scan area (tl-x, tl-y, br-x, br-y); scan the whole bed "
                                   "(leave out --area)", self.device)
            return None
        units = {opts[n].unit for n in names}
        if units - {"mm", "pixel"} or len(units) > 1:
            raise ScannerError(f"scan area in unit(s) {sorted(units)}; expected mm or pixels", self.device)
        scale = 1.0 if units == {"mm"} else dpi / MM_PER_INCH  # pixel geometry at the scan resolution
        lo_x, hi_x = opts["tl_x"].constraint[:2] if isinstance(opts["tl_x"].constraint, tuple) else (0.0, math.inf)
        lo_y, hi_y = opts["tl_y"].constraint[:2] if isinstance(opts["tl_y"].constraint, tuple) else (0.0, math.inf)
        bx = opts["br_x"].constraint[1] if isinstance(opts["br_x"].constraint, tuple) else hi_x
        by = opts["br_y"].constraint[1] if isinstance(opts["br_y"].constraint, tuple) else hi_y
        if area_mm is None:
            want = (lo_x, lo_y, bx, by)
        else:
            left, top, width, height = (float(v) * scale for v in area_mm)
            want = (left, top, left + width, top + height)
            if width <= 0 or height <= 0 or want[0] < lo_x - 1e-9 or want[1] < lo_y - 1e-9 \
                    or want[2] > bx + 1e-9 or want[3] > by + 1e-9:
                raise ScannerError(f"scan area {tuple(area_mm)} mm (left, top, width, height) is outside the bed "
                                   f"({lo_x / scale:g} to {bx / scale:g} mm across, {lo_y / scale:g} to "
                                   f"{by / scale:g} mm down)", self.device)
        # br before tl would be refused by backends that keep tl <= br, so set tl to the minimum first
        put("tl_x", lo_x)
        put("tl_y", lo_y)
        put("br_x", want[2])
        put("br_y", want[3])
        put("tl_x", want[0])
        put("tl_y", want[1])
        got = [float(getattr(self._dev, n)) / scale for n in names]
        return (got[0], got[1], got[2] - got[0], got[3] - got[1])

    def _frame_size(self):
        try:
            fmt, _last, (ppl, lines), depth, _bpl = self._dev.get_parameters()
        except self._sane_error as e:
            raise ScannerError(f"scan parameters could not be read: {_status(e)}", self.device, _status(e)) from None
        return int(ppl), int(lines), int(depth)

    # ---- scanning -------------------------------------------------------------------------------

    def acquire(self, progress=None, cancel=None) -> np.ndarray:
        """Scan one frame with the current settings.

        Parameters
        ----------
        progress : callable(done, total), optional
            Called after each line (``total`` is the expected line count, or None when the backend
            does not know it). Safe to be slow; it runs in the scanning thread.
        cancel : callable() -> bool, optional
            Polled after each line; when it returns true the scan is cancelled.

        Returns
        -------
        (H, W, 3) uint16 array (or uint8 for 8-bit scans; (H, W, 1) for grey), row 0 at the top.

        Raises
        ------
        BTFCancelled
            ``cancel`` asked to stop; nothing was returned.
        ScannerError
            SANE reported an error (I/O error: the scanner was unplugged or switched off; jammed,
            cover open, no documents ...): the status names it.
        """
        self._check_open()
        if cancel is not None and cancel():
            raise BTFCancelled(f"{self.device}: scan cancelled before it started")
        state = {"cancelled": False, "error": None, "drained": False}
        before = _thread_ids()
        try:
            self._dev.start()
        except self._sane_error as e:
            raise ScannerError(f"scanning failed: {_status(e)}", self.device, _status(e)) from None
        readers = None if before is None else _thread_ids() - before  # what sane_start started
        try:
            params = self._dev.get_parameters()
        except self._sane_error:
            params = None  # snap asks again, and fails with SANE's own status
        problem = None if params is None else frame_problem(params)
        if problem is not None:
            time.sleep(_CANCEL_GRACE_S)  # the reader has just started: see _CANCEL_GRACE_S
            with contextlib.suppress(self._sane_error):
                self._dev.cancel()
            raise ScannerError(problem, self.device)
        line_bytes = 0 if params is None else int(params[4])

        def on_line(done, total):
            # Never raise here: python-sane 2.9.2 dereferences NULL when its callback raises.
            if not state["drained"] and total and total > 0 and line_bytes > 0 \
                    and (total - done) * line_bytes <= _READER_DRAIN_BYTES:
                state["drained"] = True
                _wait_for_exit(readers)
            try:
                if progress is not None:
                    progress(int(done), int(total) if total and total > 0 else None)
                if cancel is not None and not state["cancelled"] and cancel():
                    state["cancelled"] = True
            except BaseException as e:  # noqa: BLE001 - re-raised below, after SANE has stopped
                state["error"] = e
            if (state["cancelled"] or state["error"] is not None) and not state.get("sent"):
                state["sent"] = True
                self._dev.cancel()

        try:
            image = _arr_snap(self._dev, on_line, self._sane_error)
        except self._sane_error as e:
            if state["error"] is not None:
                raise state["error"] from None
            if state["cancelled"]:
                raise BTFCancelled(f"{self.device}: scan cancelled") from None
            raise ScannerError(f"scanning failed: {_status(e)}", self.device, _status(e)) from None
        except RuntimeError as e:  # "Scanner returned no data"
            raise ScannerError(f"scanning failed: {e}", self.device) from None
        if state["error"] is not None:
            raise state["error"]
        if state["cancelled"]:
            raise BTFCancelled(f"{self.device}: scan cancelled")
        return image

    def close(self):
        """Close the device (idempotent)."""
        dev, self._dev = getattr(self, "_dev", None), None
        if dev is not None:
            with contextlib.suppress(Exception):
                dev.close()

    @property
    def closed(self) -> bool:
        return getattr(self, "_dev", None) is None

    def _check_open(self):
        if self.closed:
            raise ScannerError("the device is closed", self.device)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        self.close()


#: Seconds between a failed read and ``sane_cancel``. Backends built on sanei_thread with pthreads
#: (SANE's test backend among them) cancel their reader thread asynchronously: cancelled inside
#: malloc, it deadlocks on the allocator's lock as it exits, and python-sane waits for it holding the
#: GIL, so the whole process hangs. A moment later the reader is blocked on its full pipe or done,
#: where a cancel is safe. Measured on an I/O error at the first read (sane-backends 1.2.1, test
#: backend): 4 hangs in 30 runs with neither this nor the unwinder preloaded
#: (devices._preload_unwinder), 4 in 150 with only this (0.2 s), 2 in 150 with only the preload, 1 in
#: 700 with both, none in 300 with both and 0.5 s.
_CANCEL_GRACE_S = 0.5


#: What is left of a frame, in bytes, when :meth:`Scanner.acquire` waits for the backend's reader
#: thread to end. SANE's test backend (1.2.1) stops its reader with an asynchronous pthread_cancel
#: inside the very sane_read that hands over the frame's last bytes, while the reader, just back from
#: writing them, is freeing its buffer: cancelled holding the allocator's lock, it deadlocks on that
#: lock as it exits, and python-sane joins it holding the GIL, in sane_test_read -> sanei_thread_waitpid
#: (bench_capture.py --hangs: 5 of 20 processes of 20,000 small scans hung without this wait, none with
#: it). Once the rest fits in the pipe the reader can write it all without blocking and end before it
#: is read. Half of Linux's default 64 KiB: at 64 KiB the reader of a 472-line frame was still there
#: after the wait's whole second (a pipe holds its data in pages, and one partly read still takes one). A
#: frame whose last line alone is longer (16-bit colour wider than 5,461 pixels: 116 mm at 1200 dpi)
#: gets no such moment and is not guarded; in a pipe the kernel made smaller the wait ends at its
#: timeout.
_READER_DRAIN_BYTES = 32 << 10
#: The longest wait for the reader; a backend whose reader stays (it waits to be stopped) costs this.
_READER_EXIT_WAIT_S = 1.0


def frame_problem(params) -> str | None:
    """Why python-sane 2.9.2's ``snap`` would return a wrong image for a frame with SANE parameters
    ``params`` (``get_parameters()`` after ``sane_start``), or None when it reads it right.

    ``snap`` takes lines of ``pixels_per_line`` samples and ignores ``bytes_per_line``: a backend
    that pads its lines gives a sheared image, taller than the frame. Separate red, green and blue
    frames (three-pass scanners) it reads as if each line held all three: two thirds of each
    channel's lines are dropped and the rest of the buffer is left uninitialised.

    >>> frame_problem(("color", 1, (469, 472), 16, 2814)) is None
    True
    >>> print(frame_problem(("color", 1, (469, 472), 16, 2832)))
    sends lines of 2832 bytes for 469 pixels of 16-bit colour; expected 2814 bytes (python-sane 2.9.2 reads padded lines as a sheared image)
    """
    fmt, _last, (ppl, _lines), depth, bpl = params
    if fmt not in ("gray", "color"):
        return ("sends its colour as separate red, green and blue frames (a three-pass scan); expected one "
                "RGB or grey frame, the only kinds python-sane 2.9.2 reads correctly: switch the scanner's "
                "three-pass mode off (btf scanners --options DEVICE lists its options)"
                if fmt in ("red", "green", "blue") else f"sends frames of format {fmt!r}; expected RGB or grey")
    samples = 3 if fmt == "color" else 1
    want = samples * ((ppl + 7) // 8) if depth == 1 else ppl * samples * (2 if depth == 16 else 1)
    if bpl != want:
        kind = f"{depth}-bit {'colour' if samples == 3 else 'grey'}"
        return (f"sends lines of {bpl} bytes for {ppl} pixels of {kind}; expected {want} bytes "
                "(python-sane 2.9.2 reads padded lines as a sheared image)")
    return None


def _thread_ids() -> set[int] | None:
    """This process's thread ids (Linux's /proc), or None where there is no such list."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except (OSError, ValueError):
        return None


def _wait_for_exit(threads: set[int] | None, timeout_s: float = _READER_EXIT_WAIT_S):
    """Return once none of ``threads`` runs any more, or after ``timeout_s``. Without a list of
    threads (not Linux), a short fixed wait that gives a reader on its way out time to end."""
    if threads is None:
        time.sleep(0.05)
        return
    end = time.monotonic() + timeout_s
    while threads and time.monotonic() < end:
        now = _thread_ids()
        threads = threads & now if now is not None else set()
        if threads:
            time.sleep(0.001)


def _arr_snap(dev, progress, sane_error) -> np.ndarray:
    """python-sane's ``SaneDev.arr_snap`` (16-bit samples kept), with ``sane_cancel`` called here
    rather than inside the read, so that after a failed read it comes :data:`_CANCEL_GRACE_S` later."""
    try:
        # What SaneDev.arr_snap calls (python-sane 2.9, pinned), with no cancel and 16-bit samples.
        data, width, height, samples, size = dev.dev.snap(True, True, progress)
    except sane_error:
        time.sleep(_CANCEL_GRACE_S)
        with contextlib.suppress(sane_error):
            dev.cancel()
        raise
    dev.cancel()  # the end of the frame, as arr_snap does it
    if not data:
        raise RuntimeError("Scanner returned no data")
    if size not in (1, 2):
        raise RuntimeError(f"Unexpected sample size: {size}")
    return np.frombuffer(data, np.uint8 if size == 1 else np.uint16).reshape(height, width, samples)


def _pick_string(values, wanted: str):
    for v in values:
        if str(v).lower() == wanted.lower():
            return v
    return None


def _pick_mode(modes, wanted: str):
    """The backend's name for a mode: exact (any case), else e.g. "24bit Color" for "color"."""
    exact = _pick_string(modes, wanted)
    if exact is not None:
        return exact
    if wanted.lower() in ("color", "colour", "rgb"):
        for v in modes:
            low = str(v).lower()
            if ("color" in low or "colour" in low or low == "rgb") and "gray" not in low and "grey" not in low:
                return v
    return None


# ---- files ------------------------------------------------------------------------------------

def check_free_space(folder, nbytes: int, what: str):
    """Raise OSError(ENOSPC) before a scan whose uncompressed file would not fit in ``folder``."""
    import errno
    free = shutil.disk_usage(folder).free
    need = int(nbytes * 1.02) + (64 << 10)  # TIFF header and strip offsets, the manifest
    if free < need:
        raise OSError(errno.ENOSPC, f"{what} needs about {need / 1e6:.1f} MB (uncompressed), "
                                    f"{free / 1e6:.1f} MB free", str(folder))


def write_scan(path, image: np.ndarray, dpi: float, attributes: dict | None = None, cancel=None) -> Path:
    """Write a scanner frame as a TIFF with its dpi, losslessly and atomically.

    Parameters
    ----------
    path : path-like
        Output ``.tif``.
    image : (H, W, C) uint16 or uint8 array
        The frame as the scanner delivered it (no conversion: 16-bit stays 16-bit).
    dpi : float
        Written as XResolution/YResolution with ResolutionUnit inch.
    attributes : dict, optional
        More TIFF/OpenImageIO attributes (Make, Model, ImageDescription, DateTime ...).
    cancel : callable() -> bool, optional
        Polled between blocks of rows and before the rename; when it returns true the temporary is
        removed and :class:`btf_core.errors.BTFCancelled` raised (``path`` is left as it was).

    The pixels go to a temporary name beside ``path``, are flushed to disk (``fsync``) and only then
    renamed, so a full disk or a crash leaves no partial file under the final name. Every OpenImageIO
    failure (including the one on closing, where a full disk often shows) raises OSError.
    """
    import OpenImageIO as oiio

    path = Path(path)
    a = np.ascontiguousarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    kinds = {np.dtype(np.uint16): oiio.UINT16, np.dtype(np.uint8): oiio.UINT8}
    if a.ndim != 3 or a.dtype not in kinds:
        raise BTFValueError(f"write_scan {path}: array {a.dtype} {a.shape}; expected (H, W, C) uint16 or uint8")
    h, w, c = a.shape
    from ..publish import fsync_file, temp_name
    # The tool's temporary name (a dead run's is cleaned up by the next publish in the folder); written
    # by hand rather than in publish.atomic_file, so that a cancel is honoured between the chunks.
    tmp = temp_name(path)

    def check_cancel():
        if cancel is not None and cancel():
            raise BTFCancelled(f"{path}: writing cancelled; the file was not written")

    out = None
    try:
        check_cancel()
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"OpenImageIO cannot write {path.suffix} files ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, c, kinds[a.dtype])
        if c == 3:
            spec.channelnames = ("R", "G", "B")
        spec.attribute("XResolution", float(dpi))
        spec.attribute("YResolution", float(dpi))
        spec.attribute("ResolutionUnit", "inch")
        # Uncompressed: zip saves about 20 % on noisy 16-bit scans but costs about a minute per A4 page
        # at 1200 dpi on one core, while the user waits to turn the sample.
        spec.attribute("compression", "none")
        for k, v in (attributes or {}).items():
            spec.attribute(k, v)
        if not out.open(str(tmp), spec):
            raise OSError(f"{path}: cannot be created ({out.geterror()})")
        ok = True
        step = max(1, (32 << 20) // max(1, w * c * a.itemsize))  # about 32 MB per call
        for y0 in range(0, h, step):
            check_cancel()
            if not out.write_scanlines(y0, min(h, y0 + step), 0, a[y0:y0 + step]):
                ok = False
                break
        msg = out.geterror()
        closing, out = out, None
        ok = closing.close() and ok
        msg = msg or closing.geterror()
        if not ok:
            raise OSError(f"{path}: writing failed ({msg or 'no reason given'})")
        check_cancel()  # the fsync is the slow part of a large scan; a stop asked before it is honoured
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        if out is not None:  # an open file would keep its blocks (Windows: refuse the unlink)
            with contextlib.suppress(Exception):
                out.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return path


def read_scan_header(path) -> dict:
    """Width, height, channels, pixel format and dpi of a scan file, from its header only."""
    import OpenImageIO as oiio

    from ..imageio import dpi_from_attributes, header_attributes
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: OpenImageIO cannot read it ({oiio.geterror()})")
    try:
        spec = inp.spec()
        attrs = header_attributes(inp)
        return {"width": spec.width, "height": spec.height, "channels": spec.nchannels, "format": str(spec.format),
                "dpi": dpi_from_attributes(attrs)}
    finally:
        inp.close()


def _factor(h: int, w: int, max_size: int) -> int:
    return max(1, math.ceil(max(h, w) / max(1, int(max_size))))


def _block_mean(a: np.ndarray, f: int) -> np.ndarray:
    """Mean over f x f blocks of (H, W, C) ``a`` (partial blocks at the bottom and right dropped), float32."""
    h, w, c = a.shape
    fh, fw = min(f, h), min(f, w)
    th, tw = max(1, h // fh), max(1, w // fw)
    if a.dtype.kind in "ui":  # exact integer sums: faster than a float mean over a strided 5-D view
        acc = np.uint32 if fh * fw * float(np.iinfo(a.dtype).max) < 2 ** 32 else np.uint64
    else:
        acc = np.float64
    out = np.empty((th, tw, c), np.float32)
    rows = max(1, (16 << 20) // max(1, fh * w * c * a.itemsize))  # output rows per chunk: bounded temporaries
    for r0 in range(0, th, rows):
        r1 = min(th, r0 + rows)
        # sum the fh rows of each block row first (contiguous), then the fw columns
        cols = a[r0 * fh:r1 * fh, :tw * fw].reshape(r1 - r0, fh, tw * fw * c).sum(axis=1, dtype=acc)
        out[r0:r1] = cols.reshape(r1 - r0, tw, fw, c).sum(axis=2)
    out /= np.float32(fh * fw)
    return out


def _as_rgb01(a: np.ndarray, scale: float) -> np.ndarray:
    a = a / np.float32(scale)
    if a.shape[2] < 3:
        a = np.repeat(a[:, :, :1], 3, axis=2)
    return a[:, :, :3]


def thumbnail(image: np.ndarray, max_size: int = 256) -> np.ndarray:
    """A small float32 RGB preview (values in [0, 1], as the scanner encodes them) by block averaging.

    Parameters
    ----------
    image : (H, W, C) integer or float array
        A frame; integer values are divided by their type's maximum.
    max_size : int
        The longer side of the result is at most this many pixels.

    Returns
    -------
    (h, w, 3) float32 array.

    Examples
    --------
    >>> thumbnail(np.full((1000, 500, 3), 65535, np.uint16), 100).shape
    (100, 50, 3)
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    scale = float(np.iinfo(a.dtype).max) if a.dtype.kind in "ui" else 1.0
    return _as_rgb01(_block_mean(a, _factor(a.shape[0], a.shape[1], max_size)), scale)


def thumbnail_from_file(path, max_size: int = 256) -> np.ndarray:
    """:func:`thumbnail` of a 16-bit scan file, read in strips (a 1200 dpi scan need not fit in memory)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: OpenImageIO cannot read it ({oiio.geterror()})")
    try:
        spec = inp.spec()
        h, w, c = spec.height, spec.width, spec.nchannels
        f = _factor(h, w, max_size)
        fh = min(f, h)
        usable = (h // fh) * fh
        step = fh * max(1, (32 << 20) // max(1, fh * w * c * 2))  # whole blocks, about 32 MB per read
        parts = []
        for y0 in range(0, usable, step):
            y1 = min(usable, y0 + step)
            strip = inp.read_scanlines(0, 0, y0, y1, 0, 0, c, oiio.UINT16)
            if strip is None:
                raise OSError(f"{path}: reading rows {y0}-{y1} failed ({inp.geterror()})")
            parts.append(_block_mean(np.asarray(strip).reshape(y1 - y0, w, c), f))
        return _as_rgb01(np.concatenate(parts, axis=0), 65535.0)
    finally:
        inp.close()
