"""The guided capture: four scans of the sample turned 90 degrees clockwise between scans, and the
ColorChecker grey row, as a step-wise, resumable, cancellable object.

One object drives every front end: ``btf capture`` (prompts on stdin), the tests, and the Blender panel
(one button per step, scanning in a worker thread so the UI never blocks)::

    session = CaptureSession("test:0", "capture/", dpi=1200)
    for step in session.pending:           # steps not yet captured (a later run resumes)
        print(step.instruction)            # what to tell the user before this scan
        path = session.scan(step, progress=lambda done, total: ..., cancel=lambda: False)
        thumb = session.preview(step)      # (h, w, 3) float32 in [0, 1], for a thumbnail
    session.done                           # True once all five files are there
    session.close()

From a UI thread::

    stop = threading.Event()
    worker = threading.Thread(target=session.scan, args=("scan_090",),
                              kwargs={"progress": on_progress, "cancel": stop.is_set})
    worker.start()                         # poll worker.is_alive() from a timer; stop.set() cancels

:meth:`CaptureSession.scan` is safe to run in a worker thread: it holds the session's lock, touches
only SANE, numpy and the files, and writes each TIFF under a temporary name that is renamed once it is
complete and flushed, then updates the manifest (``capture.json``) the same way. A failure (the scanner
unplugged, a full disk) raises :class:`CaptureError` naming the step to repeat; the files already
captured are never touched. A new session on the same folder skips what is captured, unless
``overwrite``, and removes the temporaries that killed runs left (:func:`remove_stale_temporaries`).
Cancelling raises :class:`btf_core.errors.BTFCancelled` and writes nothing. A process that exits
(Ctrl-C) must first wait for a scan's thread to end: leaving while it is inside SANE or the TIFF
writer crashes the interpreter and leaves the temporary behind (``btf capture`` does so).

Files (the names ``btf synth`` writes and ``btf prepare`` reads): ``scan_0.tif``, ``scan_90.tif``,
``scan_180.tif``, ``scan_270.tif``, ``colorchecker.tif`` (16-bit RGB TIFF, XResolution/YResolution in
dpi) and ``capture.json``.

Examples
--------
>>> [s.name for s in STEPS]
['scan_000', 'scan_090', 'scan_180', 'scan_270', 'colorchecker']
>>> [s.filename for s in STEPS][:2]
['scan_0.tif', 'scan_90.tif']
"""

from __future__ import annotations

import copy
import datetime as _dt
import json
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..filenames import CAPTURE_MANIFEST, COLORCHECKER as COLORCHECKER_FILE, SCANS as SYNTH_SCANS
from ..publish import host as temp_host
from ..errors import BTFCancelled, BTFFormatError, BTFValueError
from . import acquire
from .acquire import Configuration, Scanner, ScanSettings
from .errors import CaptureError, ScannerError

MANIFEST = CAPTURE_MANIFEST
FORMAT = "btf-capture"
VERSION = 1


@dataclass(frozen=True)
class Step:
    """One scan of the guided sequence.

    ``kind`` is ``"sample"`` (``rotation_deg``: how far the sample has been turned clockwise, seen from
    above, since the first scan) or ``"colorchecker"``; ``instruction`` is the text to show the user
    before scanning.
    """

    name: str
    filename: str
    kind: str
    rotation_deg: int | None
    title: str
    instruction: str

    def to_json(self) -> dict:
        return {"name": self.name, "file": self.filename, "kind": self.kind, "rotation_deg": self.rotation_deg,
                "title": self.title}


_TURN = ("Lift the lid, turn the sample 90 degrees clockwise as seen from above (about its centre, flat on the "
         "glass, not flipped over: the marked edge moves from {prev} to {next}), keep it within the scan area, "
         "close the lid gently.")

STEPS: tuple[Step, ...] = (
    Step("scan_000", SYNTH_SCANS[0], "sample", 0, "Sample, 0 degrees",
         "Put the sample face down on the glass, in the middle of the scan area, flat, with nothing else on the "
         "glass. Mark one edge of the sample on its back (e.g. with tape) and put that edge towards the back of "
         "the scanner (the lid's hinge). Close the lid gently; do not move the scanner until all four scans are "
         "done."),
    Step("scan_090", SYNTH_SCANS[1], "sample", 90, "Sample, turned 90 degrees",
         _TURN.format(prev="the back", next="the right")),
    Step("scan_180", SYNTH_SCANS[2], "sample", 180, "Sample, turned 180 degrees",
         _TURN.format(prev="the right", next="the front")),
    Step("scan_270", SYNTH_SCANS[3], "sample", 270, "Sample, turned 270 degrees",
         _TURN.format(prev="the front", next="the left")),
    Step("colorchecker", COLORCHECKER_FILE, "colorchecker", None, "ColorChecker grey row",
         "Take the sample off. Put the X-Rite ColorChecker face down with its bottom row of six grey patches "
         "(White, N8, N6.5, N5, N3.5, Black) inside the scan area and in one straight row; cover the other "
         "rows with plain white card, so that only the grey row is seen. Close the lid gently."),
)

SAMPLE_STEPS = tuple(s for s in STEPS if s.kind == "sample")

LAMP_NOTE = ("The scanner's lamp geometry is not measured by the capture: azimuth_deg is the lamp's direction in "
             "the first scan's image (x right, y up; 90 = towards the top of the image), angle_deg its angle from "
             "the glass's normal. null means unknown: btf prepare then uses --lamp-azimuth/--lamp-angle or its "
             "defaults (90 and 30 degrees).")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


def write_json_atomic(path, data: dict) -> Path:
    """Write JSON under a temporary name beside ``path``, flush it to disk, rename it to ``path``
    (:func:`btf_core.publish.atomic_file`)."""
    from ..publish import atomic_file
    path = Path(path)
    with atomic_file(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2, default=str)
            f.write("\n")
    return path


#: What a killed run (SIGKILL, a power cut) can leave: acquire.write_scan's ``.<stem>.tmp<pid><suffix>``
#: and write_json_atomic's ``.<stem>.tmp<pid>.<thread><suffix>``.
#: the temporaries of the files this module writes: publish.temp_name's form, and the earlier versions'
_TEMPORARY = re.compile(r"^\.(?P<stem>[^/]+?)\.tmp(?:-(?P<host>[A-Za-z0-9]+)-)?(?P<pid>\d+)(?:[-.]\d+)?"
                        r"(?P<suffix>\.[A-Za-z]+)$")


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if os.name != "posix":  # there os.kill(pid, 0) would end the process instead of probing it
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process
        return True
    return True


def remove_stale_temporaries(folder) -> list[str]:
    """Remove the temporaries that capture runs killed before they could clean up left in ``folder``.

    Only the names this module writes (a step's file or the manifest, as temporaries) and only those
    of processes that no longer exist: a capture still running into the same folder keeps its own.
    Returns the names removed.
    """
    ours = {(Path(n).stem, Path(n).suffix) for n in [*(s.filename for s in STEPS), MANIFEST]}
    removed = []
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return removed
    for name in names:
        m = _TEMPORARY.match(name)
        if m is None or (m["stem"], m["suffix"]) not in ours or _process_alive(int(m["pid"])):
            continue
        if m["host"] is not None and m["host"] != temp_host():  # another machine's run on a shared folder
            continue
        try:
            os.unlink(Path(folder) / name)
        except (FileNotFoundError, IsADirectoryError, PermissionError):
            continue
        removed.append(name)
    return removed


def _step_of(step) -> Step:
    if isinstance(step, Step):
        return step
    for s in STEPS:
        if step in (s.name, s.filename) or (isinstance(step, int) and not isinstance(step, bool)
                                             and s.rotation_deg == step):
            return s
    raise BTFValueError(f"step {step!r}; expected one of {', '.join(s.name for s in STEPS)}")


class CaptureSession:
    """A guided capture into one folder (see the module's docstring).

    Parameters
    ----------
    device : str or Scanner
        SANE device name (``btf scanners`` lists them) or an open :class:`Scanner`. A name is opened
        on the first :meth:`scan` (or :meth:`open`), so that constructing a session never blocks.
    out_dir : path-like
        The capture folder; created if needed. When it holds a ``capture.json`` the capture resumes.
    dpi : float
        Scan resolution in dots per inch (the method: 1200).
    depth : int
        Bits per sample (the method: 16).
    area_mm : (left, top, width, height), optional
        Scan area on the bed in mm; default: the whole bed.
    options : dict, optional
        Extra SANE options, by name (applied after the method's settings).
    overwrite : bool
        Start again: every step is pending and scanning replaces the folder's files.
    lamp_azimuth_deg, lamp_angle_deg : float, optional
        The scanner's lamp geometry, if known (recorded for ``btf prepare``).
    colour_correction_off : bool
        Switch off the backend's automatic corrections (:data:`acquire.COLOUR_CORRECTION_OFF`).

    Raises
    ------
    BTFValueError
        The folder holds a capture made with other settings (and not ``overwrite``).
    BTFFormatError
        Its ``capture.json`` is not a capture manifest.
    """

    def __init__(self, device, out_dir, dpi: float = 1200.0, *, depth: int = 16, area_mm=None, options=None,
                 overwrite: bool = False, lamp_azimuth_deg: float | None = None,
                 lamp_angle_deg: float | None = None, colour_correction_off: bool = True):
        if not (float(dpi) > 0):
            raise BTFValueError(f"dpi {dpi}: expected a positive resolution")
        if area_mm is not None:
            area_mm = tuple(float(v) for v in area_mm)
            if len(area_mm) != 4:
                raise BTFValueError(f"area {area_mm}: expected (left, top, width, height) in mm")
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise BTFValueError(f"{self.out_dir}: exists and is not a folder; expected a capture folder")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        #: temporaries of earlier runs that were killed, removed now (:func:`remove_stale_temporaries`)
        self.removed_temporaries = remove_stale_temporaries(self.out_dir)
        self.settings = ScanSettings(dpi=float(dpi), depth=int(depth), area_mm=area_mm, options=dict(options or {}),
                                     colour_correction_off=bool(colour_correction_off))
        self.overwrite = bool(overwrite)
        self._scanner: Scanner | None = device if isinstance(device, Scanner) else None
        self.device = device.device if isinstance(device, Scanner) else str(device)
        self._config: Configuration | None = None
        self._lock = threading.Lock()  # one scan at a time
        self._mlock = threading.RLock()  # the manifest, read by other threads while a scan updates it
        self._thumbs: dict[str, np.ndarray] = {}
        self._manifest = self._load_or_new(lamp_azimuth_deg, lamp_angle_deg)

    # ---- state ----------------------------------------------------------------------------------

    @property
    def steps(self) -> tuple[Step, ...]:
        """The five steps in order: scan_000, scan_090, scan_180, scan_270, colorchecker."""
        return STEPS

    def step(self, step) -> Step:
        """A step by :class:`Step`, name (``scan_090``), file name (``scan_90.tif``) or rotation (90)."""
        return _step_of(step)

    def path(self, step) -> Path:
        """Where the step's file is (or will be) written."""
        return self.out_dir / _step_of(step).filename

    def captured(self, step) -> bool:
        """Whether the step's file is recorded in the manifest and on disk with the recorded size."""
        s = _step_of(step)
        rec = self._manifest["scans"].get(s.name)
        if rec is None:
            return False
        p = self.out_dir / rec["file"]
        try:
            return p.stat().st_size == rec["bytes"]
        except OSError:
            return False

    @property
    def pending(self) -> list[Step]:
        """Steps still to scan, in order."""
        return [s for s in STEPS if not self.captured(s)]

    @property
    def next_step(self) -> Step | None:
        p = self.pending
        return p[0] if p else None

    @property
    def done(self) -> bool:
        """True once all five steps are captured."""
        return not self.pending

    @property
    def captured_files(self) -> list[str]:
        return [s.filename for s in STEPS if self.captured(s)]

    def manifest(self) -> dict:
        """A copy of the capture manifest (what ``capture.json`` holds once a scan has been written)."""
        with self._mlock:
            m = copy.deepcopy(self._manifest)
        m["complete"] = self.done
        return m

    # ---- scanning -------------------------------------------------------------------------------

    @property
    def scanner(self) -> Scanner | None:
        """The open scanner, or None before the first scan (or after a failure closed it)."""
        return self._scanner

    def open(self) -> Configuration:
        """Open (if needed) and configure the scanner; return what was set. :meth:`scan` calls it."""
        if self._scanner is None or self._scanner.closed:
            self._scanner = Scanner(self.device)
            self._config = None
        if self._config is None:
            self._check_same_scanner(self._scanner)
            self._config = self._scanner.configure(self.settings)
            self._record_configuration(self._scanner, self._config)
        return self._config

    def scan(self, step, progress=None, cancel=None) -> Path:
        """Scan one step and write its file; return the file's path.

        Scanning a step that is already captured scans it again and replaces its file.

        Parameters
        ----------
        step : Step, str or int
            Which step (see :meth:`step`).
        progress : callable(done, total), optional
            Scan lines received and expected (``total`` may be None); called from this thread.
        cancel : callable() -> bool, optional
            Polled during the scan and while its file is written; returning true stops it
            (BTFCancelled, nothing written). Once the file is complete the step finishes.

        Raises
        ------
        CaptureError
            The scanner failed or vanished, or the file could not be written (disk full ...). Earlier
            files are intact; ``err.step`` is the step to repeat.
        BTFCancelled
            ``cancel`` returned true.
        BTFValueError
            Another scan of this session is running.
        """
        s = _step_of(step)
        if not self._lock.acquire(blocking=False):
            raise BTFValueError(f"{s.name}: another scan of this capture is still running; wait for it to finish")
        try:
            return self._scan_locked(s, progress, cancel)
        finally:
            self._lock.release()

    def _fail(self, s: Step, what: str, advice: str) -> CaptureError:
        kept = self.captured_files
        kept_txt = (f"Already captured and kept in {self.out_dir}: {', '.join(kept)}."
                    if kept else f"Nothing captured yet in {self.out_dir}.")
        return CaptureError(f"{s.name} ({s.title}) failed: {what}. {kept_txt} Repeat {s.name}: {advice}",
                            s.name, kept, self.out_dir)

    def _cancelled(self, s: Step) -> BTFCancelled:
        return BTFCancelled(f"{s.name}: scan cancelled; nothing was written for it, captured files are kept "
                            f"({', '.join(self.captured_files) or 'none yet'})")

    def _scan_locked(self, s: Step, progress, cancel) -> Path:
        reconnect = ("check that the scanner is connected and switched on (`btf scanners`), then scan it again "
                     "(btf capture with the same -o resumes and skips the captured scans)")
        try:
            config = self.open()
        except ScannerError as e:
            self._drop_scanner()
            raise self._fail(s, str(e), reconnect) from None
        path = self.path(s)
        try:
            acquire.check_free_space(self.out_dir, config.width * max(config.height, 1) * 3 * (config.depth // 8 or 1),
                                     f"{s.filename} ({config.width} x {config.height} pixels)")
        except OSError as e:
            raise self._fail(s, f"not enough free space in {self.out_dir}: {e.strerror}",
                             "free some space (or choose another -o), then scan it again") from None
        started = _now()
        t0 = time.perf_counter()
        try:
            image = self._scanner.acquire(progress=progress, cancel=cancel)
        except BTFCancelled:
            raise self._cancelled(s) from None
        except ScannerError as e:
            # A failed device is closed, so the next scan opens it afresh (after a replug, too).
            self._drop_scanner()
            raise self._fail(s, str(e), reconnect) from None
        seconds = time.perf_counter() - t0
        if image.ndim != 3 or image.shape[1] != config.width or image.shape[2] != 3:
            raise self._fail(s, f"the scanner returned a frame of shape {image.shape}; expected "
                                f"({config.height}, {config.width}, 3) for a colour scan", reconnect)
        if cancel is not None and cancel():  # asked while the last lines came in: not worth writing
            raise self._cancelled(s)
        attrs = {"Make": self._scanner.info.vendor, "Model": self._scanner.info.model,
                 "Software": f"btf capture {__version__}", "DateTime": _dt.datetime.fromisoformat(started).strftime("%Y:%m:%d %H:%M:%S"),
                 "ImageDescription": f"{s.name}: {s.title}; SANE device {self.device}"}
        try:
            # Cancellable until the file is complete; after its rename the manifest is updated even
            # when a stop was asked meanwhile, so the folder never holds a scan the manifest lacks.
            acquire.write_scan(path, image, config.dpi, attrs, cancel=cancel)
            header = acquire.read_scan_header(path)
        except BTFCancelled:
            raise self._cancelled(s) from None
        except OSError as e:
            raise self._fail(s, f"writing {path} failed: {e}", "free some space (or choose another -o), check "
                                "the folder is writable, then scan it again") from None
        if (header["width"], header["height"], header["dpi"]) != (image.shape[1], image.shape[0], config.dpi):
            raise self._fail(s, f"{path} reads back as {header}, not {image.shape[1]} x {image.shape[0]} at "
                                f"{config.dpi:g} dpi", "scan it again")
        self._thumbs[s.name] = acquire.thumbnail(image)
        rec = {"file": s.filename, "kind": s.kind, "rotation_deg": s.rotation_deg, "started": started,
               "finished": _now(), "seconds": round(seconds, 3), "width": int(image.shape[1]),
               "height": int(image.shape[0]), "channels": int(image.shape[2]), "bits": int(image.dtype.itemsize * 8),
               "dpi": config.dpi, "bytes": path.stat().st_size, "device": self.device}
        with self._mlock:
            previous = self._manifest["scans"].get(s.name)
            self._manifest["scans"][s.name] = rec
            self._manifest["updated"] = rec["finished"]
        try:
            self._write_manifest()
        except OSError as e:
            with self._mlock:
                if previous is None:
                    self._manifest["scans"].pop(s.name, None)
                else:
                    self._manifest["scans"][s.name] = previous
            raise self._fail(s, f"{s.filename} was written but {self.out_dir / MANIFEST} could not be updated ({e})",
                             "free some space, then scan it again") from None
        return path

    def preview(self, step, max_size: int = 256) -> np.ndarray:
        """A small (h, w, 3) float32 preview of a captured step, values in [0, 1] as scanned (not linear).

        Raises
        ------
        BTFValueError
            The step is not captured yet.
        """
        s = _step_of(step)
        if not self.captured(s):
            raise BTFValueError(f"{s.name}: not captured yet; nothing to preview")
        if max_size == 256 and s.name in self._thumbs:  # the default size is kept from the scan itself
            return self._thumbs[s.name].copy()
        t = acquire.thumbnail_from_file(self.path(s), max_size)
        if max_size == 256:
            self._thumbs[s.name] = t
        return t.copy()

    def close(self):
        """Close the scanner (the capture folder stays as it is; a new session resumes it)."""
        self._drop_scanner()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- manifest -------------------------------------------------------------------------------

    def _drop_scanner(self):
        if self._scanner is not None:
            self._scanner.close()
        self._config = None

    def _load_or_new(self, lamp_azimuth_deg, lamp_angle_deg) -> dict:
        path = self.out_dir / MANIFEST
        fresh = {"format": FORMAT, "version": VERSION, "software": f"btf_core {__version__}",
                 "created": _now(), "updated": None, "device": {"name": self.device},
                 "settings": self.settings.to_json(), "configuration": None, "options": None,
                 "lamp": {"azimuth_deg": lamp_azimuth_deg, "angle_deg": lamp_angle_deg, "note": LAMP_NOTE},
                 "steps": [s.to_json() for s in STEPS], "scans": {}}
        if self.overwrite or not path.exists():
            return fresh
        m = read_manifest(self.out_dir)
        old, new = m.get("settings", {}), self.settings.to_json()
        for key in ("dpi", "depth", "area_mm"):
            if old.get(key) != new[key]:
                raise BTFValueError(f"{path}: the scans there were taken with {key} = {old.get(key)}; this capture "
                                    f"asks for {new[key]}. Resume with the same settings, start again with "
                                    "--overwrite, or use another folder")
        for key, value in (("azimuth_deg", lamp_azimuth_deg), ("angle_deg", lamp_angle_deg)):
            if value is not None:
                m.setdefault("lamp", {})[key] = value
        return m

    def _check_same_scanner(self, scanner: Scanner):
        rec = self._manifest.get("device", {})
        if not self._manifest["scans"] or not rec.get("model"):
            return
        if (rec.get("vendor"), rec.get("model")) != (scanner.info.vendor, scanner.info.model):
            raise ScannerError(f"is a {scanner.info.vendor} {scanner.info.model}, but the scans in {self.out_dir} "
                               f"were taken with a {rec.get('vendor')} {rec.get('model')}: the four scans and the "
                               "ColorChecker must come from one scanner. Use that scanner, or --overwrite",
                               scanner.device)

    def _record_configuration(self, scanner: Scanner, config: Configuration):
        info = scanner.info
        options = {o.name: o.value for o in scanner.options().values() if o.active and o.type not in ("button",)}
        with self._mlock:
            self._record(info, config, options)

    def _record(self, info, config: Configuration, options: dict):
        from .devices import sane_version
        self._manifest["device"] = {"name": self.device, "vendor": info.vendor, "model": info.model,
                                    "type": info.type, "sane_version": sane_version(),
                                    "python_sane": _python_sane_version()}
        self._manifest["configuration"] = config.to_json()
        self._manifest["options"] = options

    def _write_manifest(self):
        m = self.manifest()
        write_json_atomic(self.out_dir / MANIFEST, m)


def _python_sane_version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("python-sane")
    except PackageNotFoundError:
        return None


# ---- reading a capture folder (btf prepare) ---------------------------------------------------

def read_manifest(folder) -> dict:
    """The capture manifest of ``folder`` (``capture.json``), checked for its format and version."""
    path = Path(folder) / MANIFEST
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BTFFormatError(f"no {MANIFEST}: not a capture folder (btf capture writes one)", folder) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BTFFormatError(f"unreadable ({e}); expected the JSON manifest btf capture writes", path) from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise BTFFormatError(f"format {m.get('format') if isinstance(m, dict) else type(m).__name__!r}; "
                             f"expected {FORMAT!r}", path, "format")
    if m.get("version") != VERSION:
        raise BTFFormatError(f"version {m.get('version')!r}; this tool reads version {VERSION}", path, "version")
    if not isinstance(m.get("scans"), dict):
        raise BTFFormatError("no 'scans' table", path, "scans")
    return m


@dataclass
class CaptureFolder:
    """What ``btf prepare`` takes from a capture folder: the four scans in order, the ColorChecker (or
    None when it was not captured), the lamp geometry if recorded, and the manifest."""

    folder: Path
    scans: list[Path]
    colorchecker: Path | None
    lamp_azimuth_deg: float | None
    lamp_angle_deg: float | None
    manifest: dict


def read_capture(folder) -> CaptureFolder:
    """Open a capture folder for ``btf prepare``.

    Raises
    ------
    BTFFormatError
        No manifest, a bad one, or sample scans that are missing or changed since they were recorded;
        the message names them and how to finish the capture.
    """
    folder = Path(folder)
    m = read_manifest(folder)
    missing, scans = [], []
    for s in SAMPLE_STEPS:
        rec = m["scans"].get(s.name)
        p = folder / (rec.get("file", s.filename) if isinstance(rec, dict) else s.filename)
        if not isinstance(rec, dict) or not p.is_file():
            missing.append(f"{s.name} ({s.filename})")
        elif isinstance(rec.get("bytes"), int) and p.stat().st_size != rec["bytes"]:
            raise BTFFormatError(f"{p.name} is {p.stat().st_size} bytes, {MANIFEST} recorded {rec['bytes']}: the "
                                 f"file changed after the capture; scan {s.name} again", folder)
        scans.append(p)
    if missing:
        dev = m.get("device", {}).get("name", "DEVICE")
        raise BTFFormatError(f"the capture is not finished: {', '.join(missing)} missing; run btf capture -d {dev} "
                             f"-o {folder} to scan what is missing (captured scans are skipped)", folder, "scans")
    cc_rec = m["scans"].get("colorchecker")
    cc = folder / cc_rec.get("file", "colorchecker.tif") if isinstance(cc_rec, dict) else None
    if cc is not None and not cc.is_file():
        cc = None
    lamp = m.get("lamp") or {}
    return CaptureFolder(folder, scans, cc, lamp.get("azimuth_deg"), lamp.get("angle_deg"), m)


def write_manifest_for_files(folder, *, device: dict | None = None, dpi: float | None = None,
                             lamp_azimuth_deg: float | None = None, lamp_angle_deg: float | None = None) -> Path:
    """Describe scan files already in ``folder`` (named as :data:`STEPS` names them) in a capture manifest.

    For scans taken with other software (e.g. the vendor's, for a scanner SANE cannot drive), so that
    ``btf prepare FOLDER`` reads them like a ``btf capture`` folder. Each file's size and dpi come from
    its header (``dpi`` overrides a file without one).
    """
    folder = Path(folder)
    scans = {}
    for s in STEPS:
        p = folder / s.filename
        if not p.is_file():
            continue
        h = acquire.read_scan_header(p)
        file_dpi = h["dpi"] or dpi
        if file_dpi is None:
            raise BTFFormatError("no resolution in the file and no dpi given", p, "dpi")
        scans[s.name] = {"file": s.filename, "kind": s.kind, "rotation_deg": s.rotation_deg, "width": h["width"],
                         "height": h["height"], "channels": h["channels"], "format": h["format"], "dpi": file_dpi,
                         "bytes": p.stat().st_size, "imported": _now()}
    m = {"format": FORMAT, "version": VERSION, "software": f"btf_core {__version__}", "created": _now(),
         "updated": _now(), "device": dict(device or {"name": "unknown"}),
         "settings": {"dpi": dpi, "depth": None, "area_mm": None}, "configuration": None, "options": None,
         "lamp": {"azimuth_deg": lamp_azimuth_deg, "angle_deg": lamp_angle_deg, "note": LAMP_NOTE},
         "steps": [s.to_json() for s in STEPS], "scans": scans,
         "complete": all(s.name in scans for s in STEPS)}
    return write_json_atomic(folder / MANIFEST, m)
