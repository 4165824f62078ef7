"""The panel's scanner capture on SANE's real `test` backend (a private SANE_CONFIG_DIR, never /etc)."""
import json
import os
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest

import blender_addon
from blender_addon import operators, panel, steps

DATA = Path(__file__).resolve().parents[1] / "data" / "sane"


@pytest.fixture(scope="module", autouse=True)
def sane_config(tmp_path_factory):
    # SANE reads its configuration once per process: set before the first sane.init of this process
    folder = tmp_path_factory.mktemp("sane")
    for name in ("dll.conf", "test.conf"):
        shutil.copy(DATA / name, folder / name)
    old = os.environ.get("SANE_CONFIG_DIR")
    os.environ["SANE_CONFIG_DIR"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("SANE_CONFIG_DIR", None)
    else:
        os.environ["SANE_CONFIG_DIR"] = old


@pytest.fixture
def addon():
    blender_addon.register()
    yield
    blender_addon.unregister()


def small_scans(settings, tmp_path):
    """100 dpi over 20 x 10 mm, so each scan takes a fraction of a second."""
    settings.capture_dpi = 100
    settings.capture_area = (0.0, 0.0, 20.0, 10.0)
    settings.capture_dir = str(tmp_path / "capture")


def test_find_scanners_and_a_guided_capture(addon, tmp_path):
    s = bpy.context.scene.btf
    small_scans(s, tmp_path)
    assert not bpy.ops.btf.capture_scan.poll()  # no scanner yet
    assert bpy.ops.btf.find_scanners() == {"FINISHED"}
    report = json.loads(s.scanners)
    assert "test:0" in report["devices"] and any("test:0" in line for line in report["lines"])
    s.capture_device = "test:0"
    assert bpy.ops.btf.capture_refresh() == {"FINISHED"}
    state = json.loads(s.capture_state)
    assert [st["name"] for st in state] == ["scan_000", "scan_090", "scan_180", "scan_270", "colorchecker"]
    for i, name in enumerate(["scan_000", "scan_090", "scan_180", "scan_270"]):
        # the panel's path: a worker thread per scan, polled tick by tick
        step, job = operators.start(bpy.context, "capture", blocking=False, step=name)
        driver = operators.ModalDriver(step, job)
        while True:
            status, reports = driver.tick(bpy.context, "TIMER")
            if status != {"RUNNING_MODAL"}:
                break
            time.sleep(0.01)
        assert status == {"FINISHED"}, reports
        img = bpy.data.images[f"BTF capture {name}"]
        assert img.size[0] > 0 and max(img.pixels[:400]) > 0  # the thumbnail arrived
        done = [st["captured"] for st in json.loads(s.capture_state)]
        assert done == [True] * (i + 1) + [False] * (4 - i)
    files = sorted(p.name for p in (tmp_path / "capture").iterdir())
    assert files == ["capture.json", "scan_0.tif", "scan_180.tif", "scan_270.tif", "scan_90.tif"]
    import OpenImageIO as oiio
    spec = oiio.ImageInput.open(str(tmp_path / "capture" / "scan_90.tif")).spec()
    assert spec.format == oiio.UINT16 and spec.nchannels == 3
    # the area's size at 100 dpi, within the backend's one-pixel quantisation
    assert abs(spec.width - 20 / 25.4 * 100) <= 1 and abs(spec.height - 10 / 25.4 * 100) <= 1
    assert spec.get_float_attribute("XResolution") == pytest.approx(100)
    # all four sample scans: the capture folder becomes Prepare's input
    assert s.scan_source == "FOLDER" and Path(s.scans_dir) == tmp_path / "capture"
    log = []
    from test_addon import CheckedLayout
    panel.BTF_PT_capture.draw(SimpleNamespace(layout=CheckedLayout(log)), bpy.context)
    texts = [kw.get("text", "") for name, kw in log if name == "operator"]
    assert "Scan again: Sample, 0 degrees" in texts and "Scan: ColorChecker grey row" in texts
    assert any("ColorChecker" in kw.get("text", "") for name, kw in log if name == "label")  # what to do next


def test_a_vanished_scanner_is_an_error_report_and_keeps_earlier_scans(addon, tmp_path):
    s = bpy.context.scene.btf
    small_scans(s, tmp_path)
    s.capture_device = "test:0"
    assert bpy.ops.btf.capture_scan(scan="scan_000") == {"FINISHED"}
    first = (tmp_path / "capture" / "scan_0.tif").read_bytes()
    s.capture_device = "test:7"  # no such device
    with pytest.raises(RuntimeError) as e:
        bpy.ops.btf.capture_scan(scan="scan_090")
    assert "Error:" in str(e.value) and "scan_090" in str(e.value)
    assert (tmp_path / "capture" / "scan_0.tif").read_bytes() == first
    assert not (tmp_path / "capture" / "scan_90.tif").exists()
