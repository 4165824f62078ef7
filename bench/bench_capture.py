"""Scanner capture: time of one 1200 dpi, 16-bit colour step on SANE's test backend, by stage.

Stages of CaptureSession.scan: SANE's arr_scan (the backend's frame generation and python-sane's copy),
writing the 16-bit TIFF (atomic, fsync'd), the 256-pixel preview, and the whole step. A real scanner's
own time (the carriage: minutes at 1200 dpi) comes on top of the arr_scan figure. Run:

    .venv/bin/python bench/bench_capture.py
"""

from __future__ import annotations

import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
cfg = Path(tempfile.mkdtemp(prefix="btf-bench-sane-"))
for name in ("dll.conf", "test.conf"):
    shutil.copy(ROOT / "tests" / "data" / "sane" / name, cfg / name)
os.environ["SANE_CONFIG_DIR"] = str(cfg)  # before SANE is initialised

from btf_core.capture import acquire  # noqa: E402
from btf_core.capture.session import CaptureSession  # noqa: E402


def main():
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
    shutil.rmtree(cfg, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
