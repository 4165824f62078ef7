"""Scanner capture on SANE's test backend: the time of one 1200 dpi, 16-bit colour step by stage, or
what Ctrl-C at random moments of ``btf capture`` leaves behind.

Timing (the default). Stages of CaptureSession.scan: SANE's arr_scan (the backend's frame generation
and python-sane's copy), writing the 16-bit TIFF (atomic, fsync'd), the 256-pixel preview, and the
whole step. A real scanner's own time (the carriage: minutes at 1200 dpi) comes on top of the
arr_scan figure.

Ctrl-C (``--sigint N``). Runs ``btf capture --yes`` N times (1200 dpi, 60 mm area by default: the
setting of issue 19), sends SIGINT at a seeded random moment of each run, then resumes the same folder
once without a signal. Counts the exit codes, tracebacks, crashes (a signal as the exit status),
runs whose stderr is not exactly one line, runs that left a temporary file (a name starting with a
dot) behind, and resumes that did not complete or left one behind. What ``btf capture`` promises:
exit 130, one line, no temporary, and a resume that completes.

Hangs (``--hangs N``). N processes each scan one frame (``--frame``, small by default) ``--scans``
times in a row through ``Scanner.acquire``, once as it is and once without its wait for the
backend's reader thread (``_wait_for_exit``, the guard against SANE's test backend cancelling its
reader inside ``free``); a process that has not finished in 120 s hung and is killed. Counts hung
processes and scans for both.
Run:

    .venv/bin/python bench/bench_capture.py
    .venv/bin/python bench/bench_capture.py --sigint 60 --seed 0 [--window 0.8,1.9] [--dpi 1200 --mm 60]
    .venv/bin/python bench/bench_capture.py --hangs 10 [--scans 20000] [--frame 100,20,10]
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import resource
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the hang bench's worker processes use their parent's folder: a worker that hangs is killed, and
#: would leave its own behind
_PARENT_CFG = os.environ.get("BTF_BENCH_SANE_CONFIG")
cfg = Path(_PARENT_CFG or tempfile.mkdtemp(prefix="btf-bench-sane-"))
if not _PARENT_CFG:
    for name in ("dll.conf", "test.conf"):
        shutil.copy(ROOT / "tests" / "data" / "sane" / name, cfg / name)
os.environ["SANE_CONFIG_DIR"] = str(cfg)  # before SANE is initialised

from btf_core.capture import acquire  # noqa: E402
from btf_core.capture.session import CaptureSession  # noqa: E402
from btf_core.util import PROGRESS_LINE  # noqa: E402


def timing():
    print(f"{'area':>12} {'pixels':>12} {'MB':>7} {'arr_scan':>9} {'write':>7} {'preview':>8} {'step':>7} {'peak RSS':>9}")
    for mm in (50, 100, 200):
        out = Path(tempfile.mkdtemp(prefix="btf-bench-capture-"))
        try:
            with CaptureSession("test:0", out, dpi=1200, area_mm=(0, 0, mm, mm),
                                options={"test_picture": "Color pattern"}) as s:
                s.open()
                t0 = time.perf_counter()
                img = s.scanner.acquire()
                t_scan = time.perf_counter() - t0
                t0 = time.perf_counter()
                acquire.write_scan(out / "x.tif", img, 1200.0)
                t_write = time.perf_counter() - t0
                t0 = time.perf_counter()
                acquire.thumbnail(img)
                t_thumb = time.perf_counter() - t0
                del img
                t0 = time.perf_counter()
                s.scan("scan_000")
                t_step = time.perf_counter() - t0
                rec = s.manifest()["scans"]["scan_000"]
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"{mm:>5} x {mm:<3}mm {rec['width']:>5}x{rec['height']:<6} {rec['bytes'] / 1e6:>7.0f} "
                  f"{t_scan:>8.2f}s {t_write:>6.2f}s {t_thumb:>7.2f}s {t_step:>6.2f}s {peak:>6.0f} MB", flush=True)
        finally:
            shutil.rmtree(out, ignore_errors=True)


def _sigint_default():
    # A shell starts background jobs with SIGINT ignored, and an ignored signal stays ignored across
    # exec: without this, a bench started with `&` would measure nothing but "ignored".
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _capture(out: Path, dpi: float, mm: float, read_delay_us: int = 0) -> list[str]:
    # The backend sends its solid pictures in pipe-sized buffers (its colour pattern in a few large
    # ones), so a read delay slows a solid picture down evenly.
    slow = (["--option", "test-picture=Solid white", "--option", "read-delay=yes", "--option",
             f"read-delay-duration={read_delay_us}"] if read_delay_us else ["--option", "test-picture=Color pattern"])
    return [sys.executable, "-m", "btf_core", "capture", "-d", "test:0", "-o", str(out), "--dpi", f"{dpi:g}",
            "--area", f"0,0,{mm:g},{mm:g}", *slow, "--yes"]


def _temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) if folder.is_dir() else []


#: always printed, so that a zero is seen as a zero
PROGRESS = re.compile(PROGRESS_LINE)  # what Progress prints off a terminal

_ALWAYS = ("a traceback on stderr (any exit)", "crashed (any signal)", "stderr not one line", "temporaries left",
           "resume failed", "temporaries left after the resume")


def sigint(tries: int, seed: int, window: tuple[float, float], dpi: float, mm: float, read_delay_us: int,
           verbose: bool):
    rng = random.Random(seed)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    counts: collections.Counter = collections.Counter({k: 0 for k in _ALWAYS})
    codes: collections.Counter = collections.Counter()
    base = Path(tempfile.mkdtemp(prefix="btf-bench-sigint-"))
    t_start = time.perf_counter()
    try:
        for i in range(tries):
            out = base / f"cap{i}"
            delay = rng.uniform(*window)
            p = subprocess.Popen(_capture(out, dpi, mm, read_delay_us), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_default)
            time.sleep(delay)
            sent = p.poll() is None
            if sent:
                p.send_signal(signal.SIGINT)
            t0 = time.perf_counter()
            try:
                stdout, err = p.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                p.kill()
                stdout, err = p.communicate()
                counts["hung (killed after 120 s)"] += 1
            latency = time.perf_counter() - t0
            rc = p.returncode
            codes[rc] += 1
            lines = [line for line in err.strip().splitlines() if not PROGRESS.match(line)]  # not messages
            tmp = _temporaries(out)
            traceback = "Traceback (most recent call last)" in err
            kind = ("finished before the signal" if not sent else f"crashed ({signal.Signals(-rc).name})" if rc < 0
                    else f"traceback (exit {rc})" if traceback
                    else f"exit 130 ({len(lines)} line(s) on stderr)" if rc == 130
                    else f"ignored (exit {rc})" if rc in (0, 1) else f"exit {rc}")
            counts[kind] += 1
            if traceback:
                counts["a traceback on stderr (any exit)"] += 1
            if rc < 0:
                counts["crashed (any signal)"] += 1
            if sent and len(lines) != 1:
                counts["stderr not one line"] += 1
            if rc == 130:  # where the signal landed, as the run's own output tells it
                counts["  of those: a scan stopped, nothing of it written" if "scan cancelled" in stdout
                       else "  of those: stopped outside a scan (start-up, or once its file was complete)"] += 1
            if tmp:
                counts["temporaries left"] += 1
            r = subprocess.run(_capture(out, dpi, mm, read_delay_us), cwd=ROOT, env=env, capture_output=True, text=True,
                               timeout=300, preexec_fn=_sigint_default)
            if r.returncode != 0:
                counts["resume failed"] += 1
                counts[f"resume failed (exit {r.returncode})"] += 1
            left = _temporaries(out)
            if left:
                counts["temporaries left after the resume"] += 1
            counts["_latency"] = max(counts["_latency"], latency)
            if verbose:
                print(f"{i:3d} t={delay:.2f}s rc={rc} {kind}; stderr {len(lines)} line(s): "
                      f"{lines[-1][:90] if lines else ''!r}; temporaries {tmp}; resume {r.returncode} {left}",
                      flush=True)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    slow = f", read delay {read_delay_us} us per buffer" if read_delay_us else ""
    print(f"btf capture --yes, {dpi:g} dpi, {mm:g} mm square{slow}, SIGINT {window[0]:g}-{window[1]:g} s after the "
          f"start, {tries} tries (seed {seed}), {time.perf_counter() - t_start:.0f} s")
    print("  exit codes: " + ", ".join(f"{c}: {n}" for c, n in sorted(codes.items())))
    kinds = sorted(k for k in counts if not k.startswith("_") and k not in _ALWAYS and not k.startswith("  "))
    for key in kinds:
        print(f"  {key}: {counts[key]}")
        if key.startswith("exit 130"):
            for sub in sorted(k for k in counts if k.startswith("  ")):
                print(f"  {sub}: {counts[sub]}")
    for key in _ALWAYS:
        print(f"  {key}: {counts[key]}")
    print(f"  longest wait from SIGINT to exit: {counts['_latency']:.2f} s")


def _scan_loop(guard: bool, scans: int, frame: tuple[float, float, float]):
    """One process of the hang bench: ``scans`` colour scans of ``frame`` (dpi, width mm, height mm)."""
    if not guard:
        acquire._wait_for_exit = lambda *a, **k: None
    dpi, w_mm, h_mm = frame
    with acquire.Scanner("test:0") as sc:
        sc.configure(acquire.ScanSettings(dpi=dpi, area_mm=(0, 0, w_mm, h_mm)))
        t0 = time.perf_counter()
        for _ in range(scans):
            sc.acquire()
    print(f"{(time.perf_counter() - t0) / scans * 1e3:.3f}")


def hangs(procs: int, scans: int, frame: tuple[float, float, float]):
    dpi, w_mm, h_mm = frame
    w, h = int(w_mm / 25.4 * dpi), int(h_mm / 25.4 * dpi)
    print(f"{procs} processes x {scans} scans of {w} x {h} px ({w * 6} bytes a line), 16-bit colour; a process "
          "hung if not done in 120 s")
    print(f"{'reader wait':>12} {'hung':>5} {'processes':>10} {'scans':>9} {'ms/scan':>8} {'time':>6}")
    for guard in (False, True):
        hung, ms, t_start = 0, [], time.perf_counter()
        for _ in range(procs):
            cmd = [sys.executable, __file__, "--_loop", "on" if guard else "off", "--scans", str(scans),
                   "--frame", ",".join(f"{v:g}" for v in frame)]
            try:
                r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                                   env=dict(os.environ, BTF_BENCH_SANE_CONFIG=str(cfg)))
                ms.append(float(r.stdout.split()[-1]))
            except subprocess.TimeoutExpired:
                hung += 1  # subprocess.run has killed it
        print(f"{'yes' if guard else 'no':>12} {hung:>5} {procs:>10} {procs * scans:>9} "
              f"{(sum(ms) / len(ms) if ms else float('nan')):>8.3f} {time.perf_counter() - t_start:>5.0f}s",
              flush=True)


def _frame(text: str) -> tuple[float, float, float]:
    dpi, w, h = (float(v) for v in text.split(","))
    return dpi, w, h


def _window(text: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in text.split(","))
    return lo, hi


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sigint", type=int, default=0, metavar="N", help="run the Ctrl-C bench with N tries")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=_window, default=(0.8, 1.9), metavar="LO,HI",
                    help="seconds after the start between which SIGINT is sent (default 0.8,1.9)")
    ap.add_argument("--dpi", type=float, default=1200.0)
    ap.add_argument("--mm", type=float, default=60.0, help="side of the square scan area")
    ap.add_argument("--read-delay", type=int, default=0, metavar="US",
                    help="the test backend's pause after each buffer it sends (1000-200000 us; default none), "
                         "to make the scans themselves slow, as a real scanner's are (scans a solid picture)")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per try")
    ap.add_argument("--hangs", type=int, default=0, metavar="N", help="run the hang bench with N processes")
    ap.add_argument("--scans", type=int, default=20000, help="scans per process of the hang bench")
    ap.add_argument("--frame", type=_frame, default=(100.0, 20.0, 10.0), metavar="DPI,W,H",
                    help="the hang bench's frame: dpi, width and height in mm (default 100,20,10: 78 x 39 px)")
    ap.add_argument("--_loop", choices=("on", "off"), help=argparse.SUPPRESS)
    try:
        args = ap.parse_args(argv)  # inside: --help and a bad option exit here, and cfg is still removed
        if args._loop:
            _scan_loop(args._loop == "on", args.scans, args.frame)
        elif args.hangs:
            hangs(args.hangs, args.scans, args.frame)
        elif args.sigint:
            sigint(args.sigint, args.seed, args.window, args.dpi, args.mm, args.read_delay, args.verbose)
        else:
            timing()
    finally:
        if not _PARENT_CFG:
            shutil.rmtree(cfg, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
