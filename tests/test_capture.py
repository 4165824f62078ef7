"""Scanner capture (btf_core/capture) on SANE's real `test` backend, through a private SANE_CONFIG_DIR.

SANE reads its configuration once per process, so the in-process tests share one configuration (set
before the first ``sane.init``); the tests that need another one (a scanner that fails or is gone) run
``btf`` in a subprocess with its own SANE_CONFIG_DIR.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import messages
from btf_core.capture import acquire, devices
from btf_core.capture.acquire import OptionInfo, Scanner, choose_off_value, parse_option_value, thumbnail
from btf_core.capture.errors import CaptureError, ScannerError
from btf_core.capture.session import (STEPS, CaptureSession, read_capture, remove_stale_temporaries,
                                      write_manifest_for_files)
from btf_core.cli import main
from btf_core.errors import BTFCancelled, BTFFormatError, BTFValueError
from btf_core.publish import host as temp_host, temp_name

DATA = Path(__file__).parent / "data" / "sane"
ROOT = Path(__file__).resolve().parents[1]
FILES = [s.filename for s in STEPS]

# Small scans keep the tests fast: 20 x 10 mm at 300 dpi.
DPI, AREA = 300.0, (0.0, 0.0, 20.0, 10.0)
W, H = int(20 / 25.4 * DPI), int(10 / 25.4 * DPI)  # SANE's test backend truncates: 236 x 118


def make_sane_config(folder: Path, devices_line: str = "test", **overrides) -> Path:
    """A SANE config folder: dll.conf naming the backends, and our test.conf with lines replaced."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "dll.conf").write_text(devices_line + "\n")
    lines = []
    for line in (DATA / "test.conf").read_text().splitlines():
        key = line.split(" ", 1)[0]
        lines.append(f"{key} {overrides[key]}" if key in overrides else line)
    (folder / "test.conf").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture(scope="module", autouse=True)
def sane_config(tmp_path_factory):
    """Point this process's SANE at a private copy of tests/data/sane (before anything initialises SANE)."""
    folder = tmp_path_factory.mktemp("sane")
    shutil.copy(DATA / "dll.conf", folder / "dll.conf")
    shutil.copy(DATA / "test.conf", folder / "test.conf")
    old = os.environ.get("SANE_CONFIG_DIR")
    os.environ["SANE_CONFIG_DIR"] = str(folder)  # no trailing ':': only this folder is searched
    yield folder
    if old is None:
        os.environ.pop("SANE_CONFIG_DIR", None)
    else:
        os.environ["SANE_CONFIG_DIR"] = old


def run_btf(args, config: Path, input: str | None = None, **env):
    e = dict(os.environ, SANE_CONFIG_DIR=str(config), **env)
    return subprocess.run([sys.executable, "-m", "btf_core", *map(str, args)], input=input, text=True,
                          capture_output=True, env=e, cwd=ROOT, timeout=120)


def capture_args(out, *more, device="test:0"):
    return ["capture", "-d", device, "-o", out, "--dpi", DPI, "--area", ",".join(map(str, AREA)),
            "--option", "test-picture=Color pattern", *more]


def digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def no_temp_files(folder) -> bool:
    return not [p for p in Path(folder).iterdir() if p.name.startswith(".")]


def tiff_info(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(format=oiio.UINT16)
    inp.close()
    attrs = {a.name: a.value for a in spec.extra_attribs}
    return spec, attrs, np.asarray(pixels)


# ---- btf scanners -----------------------------------------------------------------------------

def test_scanners_lists_the_sane_test_backend(capsys):
    report = devices.list_scanners()
    names = [d.name for d in report.sane]
    assert names == ["test:0", "test:1"], report
    assert report.sane[0].vendor == "Noname" and report.sane[0].model == "frontend-tester"
    assert report.sane_error is None and report.sane_version.count(".") == 2
    assert main(["scanners"]) == 0
    out = capsys.readouterr().out
    assert "test:0  Noname frontend-tester (virtual device)" in out and "btf capture -d NAME" in out


def test_scanners_no_usb_scanner_plugged_in(capsys):
    # This machine (and CI's) has no USB scanner: the look-up works and finds none.
    assert devices.usb_scanners(devices.sane_devices()) == []
    assert main(["scanners", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["usb"] == [] and report["usb_error"] is None
    assert [d["name"] for d in report["sane"]] == ["test:0", "test:1"]
    assert "USB: no scanner without a working SANE backend is plugged in" in devices.list_scanners().lines()


@pytest.mark.parametrize("library", ["missing", "not-a-library"])
def test_scanners_libusb_cannot_be_loaded(tmp_path, sane_config, library):
    # A fresh process, because pyusb keeps the first libusb it loaded for the life of the process.
    path = tmp_path / "libusb-1.0.so.0"
    if library == "not-a-library":
        path.write_text("this is not a shared library\n")
    r = run_btf(["scanners"], sane_config, BTF_LIBUSB=str(path))
    assert r.returncode == 0, r.stderr
    assert f"libusb 1.0 is missing or could not be loaded from BTF_LIBUSB={path}" in r.stdout
    assert "apt-get install libusb-1.0-0" in r.stdout
    assert "test:0  Noname frontend-tester" in r.stdout  # SANE's list does not depend on libusb
    assert r.stderr == ""  # pyusb's own log line is not printed on top of the message
    j = run_btf(["scanners", "--json"], sane_config, BTF_LIBUSB=str(path))
    rep = json.loads(j.stdout)
    assert rep["usb"] == [] and "could not be loaded" in rep["usb_error"]


def test_usb_classification_known_unsupported_and_hwdb(tmp_path):
    sane = [devices.SaneDevice("genesys:libusb:001:007", "Canon", "LiDE 110", "flatbed scanner")]
    hwdb = devices.sane_hwdb(DATA / "nonexistent.hwdb")
    assert hwdb == {}
    (tmp_path / "x.hwdb").write_text("# Canon CanoScan LiDE 110\nusb:v04A9p1909*\n libsane_matched=yes\n")
    hwdb = devices.sane_hwdb(tmp_path / "x.hwdb")
    assert hwdb == {(0x04A9, 0x1909): "Canon CanoScan LiDE 110"}
    v550 = devices.classify_usb(0x04B8, 0x013B, 1, 5, sane, hwdb)
    assert v550.status == "unsupported" and v550.name == "Epson Perfection V550 Photo"
    assert "epkowa" in v550.advice and "iscan-perfection-v550-bundle" in v550.advice
    lide = devices.classify_usb(0x04A9, 0x1909, 1, 7, sane, hwdb)
    assert lide.status == "sane" and lide.sane_name == "genesys:libusb:001:007"
    hidden = devices.classify_usb(0x04A9, 0x1909, 2, 3, sane, hwdb)
    assert hidden.status == "not-listed" and "may access the device" in hidden.advice
    assert devices.classify_usb(0x1234, 0x5678, 1, 2, sane, hwdb) is None  # not a scanner we know
    report = devices.ScannerReport(sane=sane, usb=[v550, lide], sane_version="1.1.1")
    text = "\n".join(report.lines())
    assert "Epson Perfection V550 Photo (04b8:013b) on bus 001 device 005 is plugged in" in text
    assert "LiDE 110 (04a9:1909)" not in text  # SANE drives that one: nothing to say


def test_known_unsupported_models_are_not_in_sanes_hwdb():
    # The finding of docs/sources.md, scanner photometry 3, checked on this machine's SANE: the V550
    # (04b8:013b) and its relatives have no free backend, which is why btf scanners explains what to
    # install.
    table = devices.sane_hwdb()
    assert len(table) > 500, "SANE's hwdb (libsane1) is missing: run tools/install-system-packages.sh"
    assert not set(devices.KNOWN_UNSUPPORTED) & set(table)


# ---- acquisition ------------------------------------------------------------------------------

def test_scanner_option_discovery_and_settings():
    with Scanner("test:0") as sc:
        opts = sc.options()
        assert opts["mode"].constraint == ["Gray", "Color"] and opts["resolution"].unit == "dpi"
        assert opts["tl_x"].unit == "mm" and opts["br_x"].constraint[1] == 200.0
        cfg = sc.configure(acquire.ScanSettings(dpi=DPI, area_mm=AREA, options={"test-picture": "Grid"}))
        assert (cfg.width, cfg.height, cfg.depth, cfg.dpi) == (W, H, 16, DPI)
        assert cfg.applied["mode"] == "Color" and cfg.applied["test-picture"] == "Grid"
        assert cfg.area_mm == AREA
        # the test backend has none of the correction options: recorded as not offered
        assert "color-correction" in cfg.colour_correction["not_offered"]
        img = sc.acquire()
        assert img.dtype == np.uint16 and img.shape == (H, W, 3)
        assert len(np.unique(img)) > 1  # the grid: black and white, not a blank frame
        with pytest.raises(ScannerError, match=r"resolution 2400 dpi; it offers 1 to 1200 dpi"):
            sc.configure(acquire.ScanSettings(dpi=2400))
        with pytest.raises(ScannerError, match=r"outside the bed \(0 to 200 mm across"):
            sc.configure(acquire.ScanSettings(dpi=DPI, area_mm=(150, 0, 100, 10)))
        with pytest.raises(ScannerError, match="has no option 'colour-magic'"):
            sc.set_option("colour-magic", 1)
        with pytest.raises(ScannerError, match=r"option test-picture: value 'Plaid'; expected one of"):
            sc.set_option("test-picture", "Plaid")


#: the reader wait needs the process's list of threads (Linux's /proc)
needs_thread_list = pytest.mark.skipif(acquire._thread_ids() is None,
                                       reason="no /proc/self/task on this system: acquire waits a fixed 50 ms instead")


@needs_thread_list
def test_waiting_for_the_backends_reader_thread():
    # What Scanner.acquire does before the frame's last bytes: wait until the threads sane_start
    # started have ended (a real thread here), and never longer than the timeout for one that stays.
    go, stay = threading.Event(), threading.Event()
    ending = threading.Thread(target=go.wait)
    staying = threading.Thread(target=stay.wait)
    ending.start()
    staying.start()
    try:
        assert {ending.native_id, staying.native_id} <= acquire._thread_ids()
        threading.Timer(0.05, go.set).start()
        acquire._wait_for_exit({ending.native_id}, timeout_s=30.0)
        assert ending.native_id not in acquire._thread_ids()  # returned after the thread ended
        acquire._wait_for_exit({staying.native_id}, timeout_s=0.05)
        assert staying.is_alive()  # returned at the timeout
        acquire._wait_for_exit(set())  # nothing to wait for
    finally:
        go.set()
        stay.set()
        ending.join()
        staying.join()


@needs_thread_list
def test_a_scan_waits_for_the_test_backends_reader_before_its_last_bytes(monkeypatch):
    # The guard against SANE's test backend cancelling its reader inside free() (acquire's
    # _READER_DRAIN_BYTES): the wait runs once per frame, on the reader sane_start started, and only
    # once what is left of the frame fits in the pipe.
    calls = []
    real = acquire._wait_for_exit

    def recording(threads, *a, **k):
        real(threads, *a, **k)
        calls.append((set(threads), threads & acquire._thread_ids()))

    monkeypatch.setattr(acquire, "_wait_for_exit", recording)
    lines = []
    with Scanner("test:0") as sc:
        sc.configure(acquire.ScanSettings(dpi=300, area_mm=(0, 0, 40, 40)))  # 472 lines of 2.8 kB
        img = sc.acquire(progress=lambda done, total: lines.append((done, total, len(calls))))
    assert img.shape[0] == lines[-1][1] == len(lines)
    assert len(calls) == 1
    started, still_there = calls[0]
    assert len(started) == 1 and not still_there  # the backend's one reader, and it had ended
    waited_at = next(done for done, total, n in lines if n == 1)
    assert (lines[-1][1] - waited_at) * img.shape[1] * 6 <= acquire._READER_DRAIN_BYTES
    assert waited_at > lines[-1][1] // 2  # not at the start: the reader had most of the frame to write


#: the test backend's ways of delivering the same frame, and their defaults (it keeps option values
#: from one open to the next, so the test sets them back)
BACKEND_BEHAVIOURS = {"read-limit": (True, False), "read-limit-size": (7, 1), "non-blocking": (True, False),
                      "select-fd": (True, False), "fuzzy-parameters": (True, False)}


def _scan_with(options, area=AREA):
    lines = []
    with Scanner("test:0") as sc:
        try:
            sc.configure(acquire.ScanSettings(dpi=DPI, area_mm=area, options={"test-picture": "Color pattern",
                                                                              **options}))
            return sc.acquire(progress=lambda done, total: lines.append(total)), lines
        finally:
            defaults = {**BACKEND_BEHAVIOURS, "three-pass": (True, False), "ppl-loss": (3, 0),
                        "hand-scanner": (True, False)}
            for name in reversed(options):  # an option may be active only while the one before is set
                sc.set_option(name, defaults[name][1])


def test_frames_however_the_backend_delivers_them():
    plain, _ = _scan_with({})
    assert plain.shape == (H, W, 3) and plain.std() > 0
    # short reads, non-blocking reads, select() on the fd, parameters inexact before sane_start: the
    # same bytes
    for name, (value, _) in BACKEND_BEHAVIOURS.items():
        got, _ = _scan_with({**({"read-limit": True} if name == "read-limit-size" else {}), name: value})
        np.testing.assert_array_equal(got, plain, err_msg=name)
    # a hand scanner: the length is known only at the end; every line delivered is in the frame
    got, totals = _scan_with({"hand-scanner": True}, area=None)
    assert got.shape[0] == len(totals) > 1 and set(totals) == {None}
    # what python-sane 2.9.2 would read wrongly is refused before a line is read, and the device
    # works afterwards
    with pytest.raises(ScannerError, match=r"separate red, green and blue frames .*switch the scanner's "
                                           r"three-pass mode off"):
        _scan_with({"three-pass": True})
    with pytest.raises(ScannerError, match=rf"lines of {W * 6} bytes for {W - 3} pixels of 16-bit colour; "
                                           rf"expected {(W - 3) * 6} bytes"):
        _scan_with({"ppl-loss": 3})
    np.testing.assert_array_equal(_scan_with({})[0], plain)


def test_unknown_device_names_what_sane_sees():
    with pytest.raises(ScannerError, match=r"nosuch:0: cannot be opened .*SANE sees: test:0, test:1"):
        Scanner("nosuch:0")


def test_colour_correction_off_values():
    def opt(name, typ, constraint, value=None):
        return OptionInfo(name, name.replace("-", "_"), name, "", typ, "none", constraint, True, True, value)
    epson2 = opt("color-correction", "string", ["None", "Built in CCT profile", "User defined CCT profile"])
    epkowa = opt("color-correction", "string", ["No Correction", "User defined", "Impact-dot matrix printers"])
    other = opt("color-correction", "string", ["Vivid", "Natural"])
    wanted = dict(acquire.COLOUR_CORRECTION_OFF)["color_correction"]
    assert choose_off_value(epson2, wanted) == "None"
    assert choose_off_value(epkowa, wanted) == "No Correction"
    assert choose_off_value(other, wanted) is None
    assert choose_off_value(opt("brightness", "int", (-100, 100, 1)), 0) == 0
    assert choose_off_value(opt("brightness", "int", (1, 100, 1)), 0) is None
    assert choose_off_value(opt("swcrop", "bool", None), False) is False
    assert parse_option_value(opt("resolution", "fixed", (1, 1200, 1)), "600") == 600.0
    assert parse_option_value(opt("source", "string", ["Flatbed", "ADF"]), "flatbed") == "Flatbed"
    with pytest.raises(BTFValueError, match=r"option source='Tray': expected one of 'Flatbed', 'ADF'"):
        parse_option_value(opt("source", "string", ["Flatbed", "ADF"]), "Tray")
    assert acquire._pick_mode(["Lineart", "Gray", "24bit Color[Fast]"], "color") == "24bit Color[Fast]"


def test_thumbnail_from_file_matches_thumbnail_of_the_array(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.integers(0, 65536, (301, 517, 3), dtype=np.uint16)
    p = acquire.write_scan(tmp_path / "t.tif", a, 300.0)
    assert acquire.read_scan_header(p) == {"width": 517, "height": 301, "channels": 3, "format": "uint16",
                                           "dpi": 300.0}
    t = thumbnail(a, 64)
    assert t.shape == (301 // 9, 517 // 9, 3) and t.dtype == np.float32
    np.testing.assert_allclose(acquire.thumbnail_from_file(p, 64), t, rtol=0, atol=1e-6)
    f = 9
    np.testing.assert_allclose(t[2, 3], a[2 * f:3 * f, 3 * f:4 * f].reshape(-1, 3).mean(0) / 65535, atol=1e-5)


# ---- the guided capture -----------------------------------------------------------------------

def test_guided_capture_cli_scripted_answers(tmp_path, sane_config):
    out = tmp_path / "cap"
    r = run_btf(capture_args(out), sane_config, input="\n" * 5)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("Press Enter to scan") == 5 and "turn the sample 90 degrees clockwise" in r.stdout
    assert "capture complete" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES + ["capture.json"])
    # each file: 16-bit RGB, the size of the area at the dpi, the dpi in its resolution tags
    for name in FILES:
        spec, attrs, _ = tiff_info(out / name)
        assert (spec.width, spec.height, spec.nchannels, str(spec.format)) == (W, H, 3, "uint16"), name
        assert attrs["XResolution"] == DPI and attrs["YResolution"] == DPI and attrs["ResolutionUnit"] == "in"
        assert attrs["Make"] == "Noname" and attrs["Model"] == "frontend-tester"
    # bit-identical to SANE's own frontend at the same settings
    ref = tmp_path / "scanimage.tif"
    s = subprocess.run(["scanimage", "-d", "test:0", "--mode", "Color", "--depth", "16", "--resolution", "300",
                        "-l", "0", "-t", "0", "-x", "20", "-y", "10", "--test-picture", "Color pattern",
                        "--format=tiff", "-o", str(ref)], env=dict(os.environ, SANE_CONFIG_DIR=str(sane_config)),
                       capture_output=True, text=True, timeout=60)
    assert s.returncode == 0, s.stderr
    np.testing.assert_array_equal(tiff_info(out / "scan_0.tif")[2], tiff_info(ref)[2])
    m = json.loads((out / "capture.json").read_text())
    assert m["format"] == "btf-capture" and m["complete"] is True
    assert m["device"]["name"] == "test:0" and m["device"]["model"] == "frontend-tester"
    assert m["configuration"]["applied"]["depth"] == 16 and m["configuration"]["dpi"] == DPI
    assert m["options"]["test-picture"] == "Color pattern"
    assert [m["scans"][s.name]["file"] for s in STEPS] == FILES
    assert [m["scans"][s.name]["rotation_deg"] for s in STEPS] == [0, 90, 180, 270, None]
    assert all(m["scans"][s.name]["finished"] >= m["scans"][s.name]["started"] for s in STEPS)
    assert m["lamp"]["azimuth_deg"] is None and "unknown" in m["lamp"]["note"]
    # btf prepare takes the folder: it finds and loads all five files. The test backend's frames are
    # all one picture, without grey patches, so prepare refuses them, naming a file of the folder: as
    # copies of one scan (prepare's plausibility check), or, where that check passes, at the
    # ColorChecker fit
    btf = tmp_path / "s.btf"
    assert main(["example", "-o", str(btf), "--size", "16x16"]) == 0
    p = run_btf(["prepare", out, "--btf", btf, "-o", tmp_path / "prep"], sane_config)
    assert p.returncode == 2
    assert "scan_0.tif, scan_90.tif, scan_180.tif, scan_270.tif, colorchecker.tif" in p.stdout
    assert (f"{out / 'scan_90.tif'}: the same pixels as {out / 'scan_0.tif'}" in p.stderr
            or f"{out / 'colorchecker.tif'}: no uniform square patches found; expected 6 grey patches" in p.stderr), \
        p.stderr
    assert not (tmp_path / "prep").exists()


def test_quit_then_resume_skips_captured_scans(tmp_path, sane_config):
    out = tmp_path / "cap"
    r = run_btf(capture_args(out), sane_config, input="\n\nq\n")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "scan_180, scan_270, colorchecker still to scan" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["capture.json", "scan_0.tif", "scan_90.tif"]
    before = {n: digest(out / n) for n in ("scan_0.tif", "scan_90.tif")}
    r = run_btf(capture_args(out), sane_config, input="s\n\n\n")  # skip scan_180 this time
    assert r.returncode == 1 and "2 of 5 captured (scan_0.tif, scan_90.tif); skipping those" in r.stdout
    assert r.stdout.count("Press Enter") == 3 and not (out / "scan_180.tif").exists()
    r = run_btf(capture_args(out), sane_config, input="")  # end of input: stop, never scan unattended
    assert r.returncode == 1 and "(end of input)" in r.stdout
    r = run_btf(capture_args(out, "--yes"), sane_config)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("wrote ") == 1  # only scan_180 was missing
    assert {n: digest(out / n) for n in before} == before
    # a resume with other settings is refused; --overwrite starts again
    r = run_btf(capture_args(out, "--yes", "--dpi", "150"), sane_config)
    assert r.returncode == 2 and "dpi = 300.0; this capture asks for 150.0" in r.stderr
    r = run_btf([*capture_args(out, "--yes", "--overwrite")], sane_config)
    assert r.returncode == 0 and r.stdout.count("wrote ") == 5


def test_scanner_fails_or_vanishes_between_runs(tmp_path, sane_config):
    out = tmp_path / "cap"
    args = lambda *more: capture_args(out, *more, device="test:1")  # noqa: E731
    assert run_btf(args(), sane_config, input="\n\nq\n").returncode == 1
    before = {n: digest(out / n) for n in ("scan_0.tif", "scan_90.tif", "capture.json")}
    # the scanner's reads fail (as when it is unplugged during a scan)
    broken = make_sane_config(tmp_path / "io", **{"read-status-code": '"SANE_STATUS_IO_ERROR"'})
    r = run_btf(args("--yes"), broken)
    assert r.returncode == 2
    assert "scan_180 (Sample, turned 180 degrees) failed: test:1: scanning failed: Error during device I/O" in r.stderr
    assert "Already captured and kept" in r.stderr and "scan_0.tif, scan_90.tif" in r.stderr
    assert "Repeat scan_180" in r.stderr
    # the scanner is gone altogether: SANE lists only test:0 now
    gone = make_sane_config(tmp_path / "gone", number_of_devices="1")
    r = run_btf(args("--yes"), gone)
    assert r.returncode == 2 and "test:1: cannot be opened (Invalid argument); SANE sees: test:0" in r.stderr
    assert "Repeat scan_180" in r.stderr
    assert {n: digest(out / n) for n in before} == before and no_temp_files(out)
    # back again: the capture resumes where it stopped
    r = run_btf(args("--yes"), sane_config)
    assert r.returncode == 0 and r.stdout.count("wrote ") == 3


def test_session_api_worker_thread_progress_preview(tmp_path):
    session = CaptureSession("test:0", tmp_path / "cap", dpi=DPI, area_mm=AREA, options={"test_picture": "Grid"})
    assert [s.name for s in session.steps] == ["scan_000", "scan_090", "scan_180", "scan_270", "colorchecker"]
    assert all(s.instruction for s in session.steps) and session.next_step.name == "scan_000"
    assert session.scanner is None  # nothing opened before the first scan: constructing never blocks
    lines, result = [], {}
    worker = threading.Thread(target=lambda: result.update(path=session.scan(
        "scan_000", progress=lambda done, total: lines.append((done, total)))))
    worker.start()
    worker.join(60)
    assert result["path"] == tmp_path / "cap" / "scan_0.tif"
    assert lines[-1] == (H, H) and len(lines) == H
    thumb = session.preview("scan_000")
    assert thumb.dtype == np.float32 and thumb.shape == (H, W, 3)  # small enough already: factor 1
    _, _, pixels = tiff_info(result["path"])
    np.testing.assert_allclose(thumb, pixels / 65535.0, atol=1e-6)
    small = session.preview("scan_000", max_size=59)
    assert small.shape == (H // 4, W // 4, 3)
    with pytest.raises(BTFValueError, match="scan_090: not captured yet"):
        session.preview("scan_090")
    assert [s.name for s in session.pending] == ["scan_090", "scan_180", "scan_270", "colorchecker"]
    # a second scan while one is running is refused, not interleaved on the device
    started, release = threading.Event(), threading.Event()

    def slow(done, total):
        started.set()
        release.wait(30)
    worker = threading.Thread(target=lambda: session.scan(90, progress=slow))
    worker.start()
    assert started.wait(30)
    with pytest.raises(BTFValueError, match="another scan of this capture is still running"):
        session.scan("scan_180")
    release.set()
    worker.join(60)
    assert session.captured("scan_090") and session.captured("scan_90.tif")
    session.close()


def test_cancel_writes_nothing_and_the_device_stays_usable(tmp_path):
    folder = tmp_path / "cap"
    with CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA) as session:
        with pytest.raises(BTFCancelled, match="scan_000: scan cancelled; nothing was written"):
            session.scan("scan_000", cancel=lambda: True)
        seen = []

        def cancel_after_ten():
            return len(seen) >= 10

        with pytest.raises(BTFCancelled):
            session.scan("scan_000", progress=lambda d, t: seen.append(d), cancel=cancel_after_ten)
        assert 10 <= len(seen) < H  # stopped mid-frame
        assert not (folder / "scan_0.tif").exists() and not (folder / "capture.json").exists()
        assert no_temp_files(folder)
        # an exception raised by the progress callback stops the scan and comes back to the caller
        # (python-sane itself would crash on it)
        def boom(done, total):
            if done == 3:
                raise RuntimeError("progress display failed")
        with pytest.raises(RuntimeError, match="progress display failed"):
            session.scan("scan_000", progress=boom)
        assert session.scan("scan_000").is_file()
        assert session.manifest()["scans"]["scan_000"]["height"] == H


def test_scanner_vanishes_mid_capture_then_resume(tmp_path):
    folder = tmp_path / "cap"
    session = CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA)
    session.scan("scan_000")
    session.scan("scan_090")
    before = {n: digest(folder / n) for n in ("scan_0.tif", "scan_90.tif")}
    # the backend now fails its reads with an I/O error, as a scanner unplugged mid-scan does
    session.scanner.set_option("read_return_value", "SANE_STATUS_IO_ERROR")
    with pytest.raises(CaptureError) as err:
        session.scan("scan_180")
    session.close()
    e = err.value
    assert e.step == "scan_180" and e.captured == ["scan_0.tif", "scan_90.tif"]
    assert "Error during device I/O" in str(e) and "Repeat scan_180" in str(e)
    assert session.scanner.closed  # the next scan opens the device afresh
    assert not (folder / "scan_180.tif").exists() and no_temp_files(folder)
    assert {n: digest(folder / n) for n in before} == before
    assert sorted(json.loads((folder / "capture.json").read_text())["scans"]) == ["scan_000", "scan_090"]
    # the scanner comes back; a new session (a new run) resumes with what is missing
    with Scanner("test:0") as sc:
        sc.set_option("read_return_value", "Default")
    resumed = CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA)
    assert [s.name for s in resumed.pending] == ["scan_180", "scan_270", "colorchecker"]
    for step in resumed.pending:
        resumed.scan(step)
    assert resumed.done and resumed.manifest()["complete"]
    assert {n: digest(folder / n) for n in before} == before
    resumed.close()


@pytest.fixture
def tiny_disk(tmp_path):
    """A real 1 MiB tmpfs (needs root with CAP_SYS_ADMIN, as on this project's machines and CI)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); test_disk_full_at_our_write_boundary "
                    "covers the same handling")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_before_a_scan_then_resume(tiny_disk):
    folder = tiny_disk / "cap"
    filler = tiny_disk / "filler"
    frame = W * H * 6
    with CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA) as session:
        # leave room for two scans and the manifest, not for three
        free = shutil.disk_usage(tiny_disk).free
        filler.write_bytes(b"\0" * (free - int(2.6 * frame) - (64 << 10)))
        session.scan(0)
        session.scan(90)
        with pytest.raises(CaptureError) as err:
            session.scan(180)
        assert err.value.step == "scan_180" and "not enough free space" in str(err.value)
        assert "Repeat scan_180: free some space" in str(err.value)
        assert session.captured_files == ["scan_0.tif", "scan_90.tif"] and no_temp_files(folder)
        filler.unlink()
        for step in session.pending:
            session.scan(step)
        assert session.done


def test_disk_full_while_writing(tiny_disk):
    folder = tiny_disk / "cap"
    filler = tiny_disk / "filler"

    def fill_the_disk(done, total):
        # another program takes the remaining space while the scanner is still sending lines
        if done == total:
            with open(filler, "wb", buffering=0) as f:
                try:
                    while True:
                        f.write(b"\0" * 4096)
                except OSError as e:
                    assert e.errno == errno.ENOSPC

    with CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA) as session:
        session.scan(0)
        before = digest(folder / "scan_0.tif")
        with pytest.raises(CaptureError) as err:
            session.scan(90, progress=fill_the_disk)
        assert err.value.step == "scan_090"
        assert "scan_90.tif failed" in str(err.value) and "Repeat scan_090" in str(err.value)
        assert not (folder / "scan_90.tif").exists() and no_temp_files(folder)
        assert digest(folder / "scan_0.tif") == before and session.captured_files == ["scan_0.tif"]
        filler.unlink()
        assert session.scan(90).is_file()


def test_disk_full_at_our_write_boundary(tmp_path, monkeypatch):
    # The same handling without a small filesystem: the OS error raised where our code writes the file.
    folder = tmp_path / "cap"
    real = acquire.write_scan

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    with CaptureSession("test:0", folder, dpi=DPI, area_mm=AREA) as session:
        session.scan(0)
        monkeypatch.setattr(acquire, "write_scan", full)
        with pytest.raises(CaptureError, match=r"scan_090 .* failed: writing .*scan_90.tif failed: \[Errno 28\] No "
                                               r"space left on device.*Already captured and kept in .*: scan_0.tif\. "
                                               r"Repeat scan_090"):
            session.scan(90)
        assert session.captured_files == ["scan_0.tif"]
        monkeypatch.setattr(acquire, "write_scan", real)
        assert session.scan(90).is_file()


# ---- Ctrl-C -----------------------------------------------------------------------------------

def _sigint_default():
    # Started from a shell's background job, the test would inherit SIGINT ignored; btf keeps an
    # ignored SIGINT ignored (nohup), so give the child the default disposition a terminal gives it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class LiveBtf:
    """``btf`` in a subprocess whose stdout is read as it comes, to send SIGINT at a chosen moment."""

    def __init__(self, args, config: Path):
        env = dict(os.environ, SANE_CONFIG_DIR=str(config), PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "btf_core", *map(str, args)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT,
                                  preexec_fn=_sigint_default)
        self._out = bytearray()
        # the prompts end without a newline, so read bytes, not lines
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        while chunk := os.read(self.p.stdout.fileno(), 4096):
            self._out += chunk

    @property
    def stdout(self) -> str:
        return self._out.decode(errors="replace")

    def wait_for(self, text: str, timeout: float = 60):
        end = time.monotonic() + timeout
        while text not in self.stdout:
            assert self.p.poll() is None, f"btf ended ({self.p.returncode}) before {text!r}:\n{self.stdout}"
            assert time.monotonic() < end, f"no {text!r} after {timeout} s:\n{self.stdout}"
            time.sleep(0.01)

    def send(self, text: str):
        self.p.stdin.write(text.encode())
        self.p.stdin.flush()

    def interrupt(self) -> tuple[int, list[str], float]:
        """SIGINT; return the exit status, the lines of stderr and the seconds it took to exit."""
        t0 = time.monotonic()
        self.p.send_signal(signal.SIGINT)
        err = self.p.stderr.read().decode(errors="replace")
        rc = self.p.wait(60)
        self._reader.join(10)
        return rc, messages(err), time.monotonic() - t0


def assert_interrupted(rc, lines, folder):
    assert rc == 130, lines
    assert len(lines) == 1 and lines[0].startswith("btf capture: ") and "interrupt" in lines[0], lines
    assert no_temp_files(folder), sorted(p.name for p in folder.iterdir())


def test_ctrl_c_at_every_moment_of_btf_capture_then_resume(tmp_path, sane_config):
    """Ctrl-C at a prompt before the first scan, between scans, during a scan and while a file is
    written: exit 130, one line on stderr, no temporary; the scans completed before it stay, and
    the same command resumes to the end (removing what a killed run left)."""
    out = tmp_path / "cap"
    # 40 x 20 mm at 300 dpi: the test backend sends it in about a dozen buffers, which its read
    # delay (150 ms after each) stretches to about 2 s of scanning
    args = ["capture", "-d", "test:0", "-o", out, "--dpi", 300, "--area", "0,0,40,20",
            "--option", "test-picture=Solid white"]
    slow = ["--option", "read-delay=yes", "--option", "read-delay-duration=150000"]

    # at the prompt before the first scan
    b = LiveBtf(args, sane_config)
    b.wait_for("Press Enter to scan scan_000")
    rc, lines, _ = b.interrupt()
    assert_interrupted(rc, lines, out)
    assert list(out.iterdir()) == []

    # between scans: at the prompt after the first one
    b = LiveBtf(args, sane_config)
    b.wait_for("Press Enter to scan scan_000")
    b.send("\n")
    b.wait_for("Press Enter to scan scan_090")
    rc, lines, _ = b.interrupt()
    assert_interrupted(rc, lines, out)
    assert sorted(p.name for p in out.iterdir()) == ["capture.json", "scan_0.tif"]
    kept = digest(out / "scan_0.tif")
    assert "1 of 5 captured (scan_0.tif); run the same command again to continue" in b.stdout

    # during a scan (the second): the scan stops, nothing of it is written
    b = LiveBtf([*args, *slow, "--yes"], sane_config)
    b.wait_for("[2/5]")
    time.sleep(0.7)
    rc, lines, seconds = b.interrupt()
    assert_interrupted(rc, lines, out)
    assert "scan_090: scan cancelled; nothing was written for it" in b.stdout, b.stdout
    assert seconds < 10  # promptly (about 0.7 s: a buffer's delay and the cancel's grace), not a timing
    assert sorted(p.name for p in out.iterdir()) == ["capture.json", "scan_0.tif"] and digest(out / "scan_0.tif") == kept
    assert sorted(json.loads((out / "capture.json").read_text())["scans"]) == ["scan_000"]

    # what killed runs left: removed at the start when their process is gone; a live run's and
    # files that are not this tool's stay
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = [f".scan_180.tmp{dead.pid}.tif", f".capture.tmp{dead.pid}.140001.json"]
    live, foreign = f".scan_270.tmp{os.getpid()}.tif", f".notes.tmp{dead.pid}.txt"
    for name in [*stale, live, foreign]:
        (out / name).write_bytes(b"partial")
    r = run_btf([*args, "--yes"], sane_config)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("wrote ") == 4 and "capture complete" in r.stdout and messages(r.stderr) == []
    assert f"removed what an earlier run that was killed left half-written: {', '.join(sorted(stale))}" in r.stdout
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == sorted([live, foreign])
    assert digest(out / "scan_0.tif") == kept and read_capture(out).scans[0] == out / "scan_0.tif"


def test_ctrl_c_while_a_scan_is_written(tmp_path, sane_config):
    # 1200 dpi, 40 mm: a 21 MB TIFF, whose temporary is there long enough to be seen and interrupted
    out = tmp_path / "cap"
    args = ["capture", "-d", "test:0", "-o", out, "--dpi", 1200, "--area", "0,0,40,40",
            "--option", "test-picture=Color pattern", "--yes"]
    b = LiveBtf(args, sane_config)
    b.wait_for("[1/5]")
    end = time.monotonic() + 60
    while not [p for p in out.glob(".scan_0.tmp*.tif")]:
        assert b.p.poll() is None and time.monotonic() < end, b.stdout
        time.sleep(0.001)
    rc, lines, _ = b.interrupt()
    assert_interrupted(rc, lines, out)
    # either the stop came in time and nothing is there, or the file was complete: then it is
    # recorded in the manifest, so that it is never a file that the capture does not know
    names = sorted(p.name for p in out.iterdir())
    assert names in ([], ["capture.json", "scan_0.tif"]), names
    if names:
        assert read_capture_scans(out) == ["scan_000"]
    r = run_btf(args, sane_config)
    assert r.returncode == 0 and r.stdout.count("wrote ") == 5 - len(names) // 2, r.stdout + r.stderr
    assert no_temp_files(out)


def read_capture_scans(folder) -> list[str]:
    return sorted(json.loads((Path(folder) / "capture.json").read_text())["scans"])


def test_write_scan_cancelled_removes_its_temporary(tmp_path):
    a = np.zeros((20, 30, 3), np.uint16)
    polls = []

    def cancel_at(n):
        def cancel():
            polls.append(sorted(p.name for p in tmp_path.iterdir()))
            return len(polls) >= n
        return cancel

    # polled before the file is created, between blocks of rows, and before the (slow) fsync
    for n in (1, 2, 3):
        polls.clear()
        with pytest.raises(BTFCancelled, match="writing cancelled; the file was not written"):
            acquire.write_scan(tmp_path / "s.tif", a, 300.0, cancel=cancel_at(n))
        assert list(tmp_path.iterdir()) == []
    assert polls[-1] == [temp_name(tmp_path / "s.tif").name]  # the last poll: the pixels are in the temporary
    assert acquire.write_scan(tmp_path / "s.tif", a, 300.0, cancel=lambda: False).is_file()


def test_remove_stale_temporaries_only_ours_only_of_dead_processes(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    host = temp_host()
    names = {f".scan_0.tmp{dead.pid}.tif": False, f".colorchecker.tmp{dead.pid}.tif": False,
             f".scan_270.tmp-{host}-{dead.pid}-123.tif": False, f".capture.tmp-{host}-{dead.pid}-5.json": False,
             f".scan_90.tmp-{host}-{os.getpid()}-1.tif": True, f".scan_0.tmp-otherhost-{dead.pid}-1.tif": True,
             f".capture.tmp{dead.pid}.77.json": False, f".scan_90.tmp{os.getpid()}.tif": True,
             f".scan_0.tmp{dead.pid}.json": True, f".other.tmp{dead.pid}.tif": True, "scan_0.tif": True,
             f"scan_0.tmp{dead.pid}.tif": True}
    for n in names:
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / f".scan_180.tmp{dead.pid}.tif").mkdir()  # not a file this module writes: left alone
    removed = remove_stale_temporaries(tmp_path)
    assert sorted(removed) == sorted(n for n, keep in names.items() if not keep)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [n for n, keep in names.items() if keep] + [f".scan_180.tmp{dead.pid}.tif"])
    assert remove_stale_temporaries(tmp_path / "missing") == []


# ---- btf prepare on a capture folder ----------------------------------------------------------

def test_prepare_takes_a_capture_folder(capture, tmp_path):
    """btf synth scans placed in a capture folder with a manifest: same result as the four file names."""
    folder = tmp_path / "cap"
    folder.mkdir()
    for name in FILES:
        shutil.copy(capture / name, folder / name)
    write_manifest_for_files(folder, device={"name": "btf synth", "vendor": "btf_core", "model": "synthetic"})
    cap = read_capture(folder)
    assert [p.name for p in cap.scans] == FILES[:4] and cap.colorchecker.name == "colorchecker.tif"
    btf = capture / "sample.btf"
    assert main(["prepare", str(folder), "--btf", str(btf), "-o", str(tmp_path / "a")]) == 0
    assert main(["prepare", *(str(capture / n) for n in FILES[:4]), "--btf", str(btf), "--colorchecker",
                 str(capture / "colorchecker.tif"), "-o", str(tmp_path / "b")]) == 0
    from btf_core.prepare.pipeline import read_scanset
    a, b = read_scanset(tmp_path / "a"), read_scanset(tmp_path / "b")
    for x, y in zip(a.images, b.images):
        np.testing.assert_array_equal(x, y)
    assert a.record["colour"]["method"] == "colorchecker" and a.lamp_azimuths_deg == b.lamp_azimuths_deg
    # the lamp geometry recorded in the manifest is used; a flag given to prepare wins over it
    write_manifest_for_files(folder, lamp_azimuth_deg=0.0, lamp_angle_deg=25.0)
    assert main(["prepare", str(folder), "--btf", str(btf), "-o", str(tmp_path / "c")]) == 0
    c = read_scanset(tmp_path / "c")
    assert c.lamp_azimuths_deg[0] == pytest.approx(0.0) and c.lamp_angle_deg == pytest.approx(25.0)
    assert main(["prepare", str(folder), "--btf", str(btf), "--lamp-azimuth", "90", "-o", str(tmp_path / "d")]) == 0
    assert read_scanset(tmp_path / "d").lamp_azimuths_deg[0] == pytest.approx(90.0)


def test_prepare_capture_folder_errors(capture, tmp_path, capsys):
    btf = str(capture / "sample.btf")
    folder = tmp_path / "cap"
    folder.mkdir()
    assert main(["prepare", str(folder), "--btf", btf, "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err  # an empty folder: neither a capture nor scans named by their angle
    assert "cannot tell which scans" in err and "capture.json" in err and str(folder) in err
    for name in FILES[:2]:
        shutil.copy(capture / name, folder / name)
    write_manifest_for_files(folder, device={"name": "test:0"})
    with pytest.raises(BTFFormatError, match=r"not finished: scan_180 \(scan_180.tif\), scan_270 \(scan_270.tif\) "
                                             r"missing; run btf capture -d test:0 -o"):
        read_capture(folder)
    for name in FILES[2:4]:
        shutil.copy(capture / name, folder / name)
    write_manifest_for_files(folder)
    assert main(["prepare", str(folder), "--btf", btf, "-o", str(tmp_path / "o")]) == 2
    assert "the capture has no colorchecker.tif yet" in capsys.readouterr().err
    with open(folder / "scan_90.tif", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BTFFormatError, match=r"scan_90.tif is \d+ bytes, capture.json recorded \d+"):
        read_capture(folder)
    (folder / "capture.json").write_text('{"format": "something else"}')
    with pytest.raises(BTFFormatError, match=r"format 'something else'; expected 'btf-capture'"):
        read_capture(folder)
    assert not (tmp_path / "o").exists()
