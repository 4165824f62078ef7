"""``btf scanners`` and ``btf capture``: thin wrappers over :mod:`.devices` and :class:`.session.CaptureSession`."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading

from .. import params
from ..errors import BTFCancelled


def _area(text: str) -> tuple[float, float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 4 or v[2] <= 0 or v[3] <= 0 or min(v[:2]) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LEFT,TOP,WIDTH,HEIGHT in mm, e.g. 10,10,200,150")
    return v


def _option(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE, e.g. source=Flatbed")
    return name.strip().lstrip("-"), value


# ---- btf scanners -----------------------------------------------------------------------------

def cmd_scanners(args) -> int:
    from ..capture.devices import list_scanners
    if args.options:
        from ..capture.acquire import Scanner
        with Scanner(args.options) as sc:
            opts = sc.options()
        if args.json:
            print(json.dumps({"device": args.options, "options": [o.to_json() for o in opts.values()]}, indent=2))
            return 0
        print(f"options of {args.options}:")
        for o in opts.values():
            c = o.constraint
            allowed = ("|".join(map(str, c)) if isinstance(c, list)
                       else f"{c[0]:g}..{c[1]:g}" if isinstance(c, tuple) else "")
            state = "" if o.active else " (inactive)"
            unit = "" if o.unit == "none" else f" {o.unit}"
            print(f"  --{o.name} {allowed} [{o.value}{unit}]{state}  {o.title}")
        return 0
    report = list_scanners()
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        for line in report.lines():
            print(line)
    return 0


# ---- btf capture ------------------------------------------------------------------------------

class _Interrupt:
    """SIGINT (Ctrl-C) for ``btf capture``: while a scan runs, it only asks the scan to stop.

    Python's own handler raises KeyboardInterrupt wherever the main thread happens to be. Inside
    ``Thread.join`` on Python 3.11 that marks the worker as finished while it still runs (CPython
    gh-90882): the join returned with no result (issue 19's ``KeyError: 'path'``), and the
    interpreter then exited with the worker inside SANE or OpenImageIO (its segfaults and aborts,
    and the temporary TIFFs that nothing removed). So while a worker runs (:meth:`held`) the handler
    only records the request, which is the scan's cancel flag; the main thread raises
    KeyboardInterrupt itself once the worker is out, its temporaries removed. Elsewhere (at a prompt,
    between scans) it raises at once, as Python's handler does: nothing there is half-done.
    """

    def __init__(self):
        self.requested = threading.Event()
        self._holding = False
        self._old = None

    def __enter__(self):
        try:
            old = signal.getsignal(signal.SIGINT)
            # SIG_IGN: started in the background (nohup, `&`): stay immune, as the user asked.
            # None: a handler set outside Python, which cannot be put back afterwards.
            if old is not None and old != signal.SIG_IGN:
                signal.signal(signal.SIGINT, self._on_sigint)
                self._old = old
        except ValueError:  # not the main thread (an embedding caller): signals never reach us there
            pass
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None

    def _on_sigint(self, signum, frame):
        self.requested.set()
        if not self._holding:
            if callable(self._old):  # the handler we replaced (Python's, or btf's entry point's) decides
                self._old(signum, frame)
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def held(self):
        self._holding = True
        try:
            yield
        finally:
            self._holding = False


def _scan_in_worker(session, step, stream, interrupt: _Interrupt) -> object:
    """Run ``session.scan`` in a worker thread, as a UI would; Ctrl-C in the main thread cancels it.

    Signals reach only the main thread, so the scan's own callbacks (inside python-sane's read loop,
    where an exception would crash python-sane) never see a KeyboardInterrupt. Returns when the
    worker has ended, whatever happened: never while it is still inside SANE or writing a file.
    """
    from ..util import Progress
    result: dict = {}
    bar = Progress(step.name, stream=stream)

    def work():
        try:
            result["path"] = session.scan(step, progress=bar, cancel=interrupt.requested.is_set)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            result["error"] = e

    # Not a daemon: if the main thread ever unwound early after all, the interpreter would wait for
    # the scan to end at exit rather than finalise under a thread that is inside SANE.
    t = threading.Thread(target=work, name=f"btf-capture-{step.name}")
    try:
        with interrupt.held():
            t.start()
            # SIGINT cannot raise in here (held), so the join really waits for the end. In slices:
            # the kernel may hand the signal to the worker, and Python runs handlers only in the main
            # thread, so a join without a timeout could sleep through the request to stop.
            while t.is_alive():
                t.join(0.1)
    finally:
        bar.close()
    if "error" in result:
        raise result["error"]
    return result["path"]


def cmd_capture(args) -> int:
    from ..capture.session import CaptureSession
    out = sys.stdout
    with _Interrupt() as interrupt:
        options = dict(args.option or [])
        session = CaptureSession(args.device, args.output, dpi=args.dpi, depth=args.depth, area_mm=args.area,
                                 options=options, overwrite=args.overwrite, lamp_azimuth_deg=args.lamp_azimuth,
                                 lamp_angle_deg=args.lamp_angle, colour_correction_off=not args.keep_corrections)
        with session:
            try:
                return _capture_steps(args, session, interrupt, out)
            except KeyboardInterrupt:
                # stderr gets btf's one "interrupted" line (btf_core.cli.main); how to go on goes here
                have = session.captured_files
                print(f"\n  interrupted: {len(have)} of {len(session.steps)} captured "
                      f"({', '.join(have) or 'none'}); run the same command again to continue", file=out)
                raise


def _capture_steps(args, session, interrupt: _Interrupt, out) -> int:
    wanted = [session.step(s) for s in args.only] if args.only else list(session.steps)
    total = len(session.steps)
    shown = False
    if session.removed_temporaries:
        print(f"{args.output}: removed what an earlier run that was killed left half-written: "
              f"{', '.join(session.removed_temporaries)}", file=out)
    have = session.captured_files
    if have:
        print(f"{args.output}: {len(have)} of {total} captured ({', '.join(have)}); "
              + ("--overwrite: scanning all again" if args.overwrite else "skipping those"), file=out)
    for step in wanted:
        if session.captured(step) and not args.overwrite and not args.only:
            continue
        index = session.steps.index(step) + 1
        print(f"\n[{index}/{total}] {step.title}\n  {step.instruction}", file=out)
        if not args.yes:
            print(f"  Press Enter to scan {step.name}, s to skip it, q to stop: ", end="", file=out, flush=True)
            answer = sys.stdin.readline()
            if not answer:  # end of input: stop rather than scan unattended
                print("\n  (end of input)", file=out)
                answer = "q"
            answer = answer.strip().lower()
            if answer in ("q", "quit", "stop"):
                break
            if answer in ("s", "skip"):
                continue
            if answer not in ("", "y", "yes"):
                print(f"  {answer!r}: not an answer (Enter, s or q); stopping", file=out)
                break
        try:
            path = _scan_in_worker(session, step, sys.stderr, interrupt)
        except BaseException as e:
            if interrupt.requested.is_set():
                # whatever the cancel made the scan end with, the user asked to stop: no error on top
                print(f"  {e}" if isinstance(e, BTFCancelled) else f"  {step.name}: stopped", file=out)
                raise KeyboardInterrupt from None
            raise
        if not shown:  # the settings are the same for every scan of this run: say them once
            shown = True
            cfg = session.manifest().get("configuration") or {}
            off = (cfg.get("colour_correction") or {}).get("switched_off") or {}
            left = (cfg.get("colour_correction") or {}).get("left_on") or {}
            print(f"  settings: {cfg.get('dpi'):g} dpi, {cfg.get('depth')}-bit, area {cfg.get('area_mm')} mm; "
                  f"corrections switched off: {', '.join(f'{k}={v}' for k, v in off.items()) or 'none offered'}",
                  file=out)
            for k, v in left.items():
                print(f"  warning: {k} is {v!r} and has no value known to switch it off; set it with "
                      f"--option {k}=VALUE (btf scanners --options {args.device} lists the values)", file=out)
        rec = session.manifest()["scans"][step.name]
        print(f"  wrote {path}: {rec['width']} x {rec['height']} pixels, {rec['bits']}-bit, {rec['dpi']:g} dpi "
              f"({rec['seconds']:.1f} s)", file=out)
        if interrupt.requested.is_set():  # it came after the scan's file was complete: kept, then stop
            raise KeyboardInterrupt
    if session.done:
        print(f"\ncapture complete: {args.output} (capture.json). Next: btf prepare {args.output} --btf SAMPLE.btf "
              "-o PREPARED_DIR", file=out)
        return 0
    left = [s.name for s in session.pending]
    print(f"\ncapture not finished: {', '.join(left)} still to scan; run the same command again to continue "
          "(captured scans are skipped)", file=out)
    return 1


def add_parsers(sub):
    """Add ``btf scanners`` and ``btf capture`` to an argparse subparsers object ``sub``."""
    s = sub.add_parser("scanners", help="list the scanners SANE sees, and USB scanners it has no backend for",
                       description="List the scanners SANE sees (use the name with btf capture -d), and, through "
                                   "pyusb (read-only), scanners that are plugged in but have no working SANE "
                                   "backend, with what to install (e.g. the Epson Perfection V550, USB 04b8:013b, "
                                   "needs Epson's own backend). BTF_LIBUSB=PATH loads that libusb-1.0 instead of "
                                   "the system's.")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--options", metavar="DEVICE", help="list DEVICE's options, values and allowed values instead "
                                                      "(like scanimage -A)")
    s.set_defaults(func=cmd_scanners)

    s = sub.add_parser("capture", help="guided capture of the four rotated scans and the ColorChecker",
                       description="Scan the sample four times, turned 90 degrees clockwise between scans, then "
                                   "the ColorChecker's grey row, prompting before each scan. Scans at 1200 dpi, "
                                   "16-bit colour, with the backend's automatic corrections switched off where it "
                                   "offers such options; writes scan_0.tif, scan_90.tif, scan_180.tif, "
                                   "scan_270.tif, colorchecker.tif (16-bit RGB TIFF with dpi) and capture.json "
                                   "into CAPTURE_DIR, which btf prepare takes directly. Running it again on the "
                                   "same folder resumes: captured scans are skipped (unless --overwrite). Exit "
                                   "status 0 when complete, 1 when stopped before the end, 2 on an error (the "
                                   "message names the scan to repeat), 130 when interrupted.")
    s.add_argument("-d", "--device", required=True, help="SANE device name (btf scanners lists them), e.g. test:0")
    s.add_argument("-o", "--output", required=True, metavar="CAPTURE_DIR", help="capture folder")
    params.add_arguments(s, params.CaptureOptions)
    s.add_argument("--area", type=_area, default=None, metavar="L,T,W,H",
                   help="scan area on the bed in mm: left, top, width, height (default: the whole bed)")
    s.add_argument("--option", type=_option, action="append", metavar="NAME=VALUE",
                   help="set a backend option (repeatable), after the method's settings; "
                        "btf scanners --options DEVICE lists them")
    s.add_argument("--keep-corrections", action="store_true",
                   help="leave the backend's automatic corrections as they are (default: switch them off)")
    s.add_argument("--lamp-azimuth", type=float, default=None, metavar="DEG",
                   help="the lamp's azimuth in the first scan's image, if known (recorded for btf prepare)")
    s.add_argument("--lamp-angle", type=float, default=None, metavar="DEG",
                   help="the lamp's angle from the normal, if known (recorded for btf prepare)")
    s.add_argument("--only", nargs="+", metavar="STEP", default=None,
                   help="scan only these steps (scan_000 scan_090 scan_180 scan_270 colorchecker), again if captured")
    s.add_argument("--overwrite", action="store_true", help="scan every step again, replacing the folder's files")
    s.add_argument("-y", "--yes", action="store_true", help="do not wait for Enter before each scan")
    s.set_defaults(func=cmd_capture)
