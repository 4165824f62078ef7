"""btf_core.workflow: the file-level steps the Blender panel and the headless scripts call."""
import json
import os

import numpy as np
import pytest

from btf_core import workflow
from btf_core.publish import output_set
from btf_core.errors import BTFCancelled, BTFFormatError, BTFValueError


def touch(folder, *names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_bytes(b"x")


def test_find_scans_by_synth_names_and_by_angles(tmp_path):
    touch(tmp_path / "a", "scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif", "colorchecker.tif")
    scans, cc = workflow.find_scans(tmp_path / "a")
    assert [p.name for p in scans] == ["scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif"]
    assert cc.name == "colorchecker.tif"
    touch(tmp_path / "b", "leather-270.png", "leather-0.png", "leather-180.png", "leather-90.png", "greys.png")
    scans, cc = workflow.find_scans(tmp_path / "b")
    assert [p.name for p in scans] == ["leather-0.png", "leather-90.png", "leather-180.png", "leather-270.png"]
    assert cc.name == "greys.png"
    touch(tmp_path / "c", "x_0.tif", "x_90.tif", "x_180.tif")  # one missing
    with pytest.raises(BTFFormatError, match="cannot tell which scans.*x_0.tif"):
        workflow.find_scans(tmp_path / "c")
    touch(tmp_path / "d", "x_0.tif", "y_0.tif", "x_90.tif", "x_180.tif", "x_270.tif")  # two at 0 degrees
    with pytest.raises(BTFFormatError, match="cannot tell"):
        workflow.find_scans(tmp_path / "d")
    with pytest.raises(BTFFormatError, match="not a folder"):
        workflow.find_scans(tmp_path / "nowhere")


def test_output_set_replaces_only_on_success(tmp_path):
    out = tmp_path / "out"
    with output_set(out, "x") as tmp:
        (tmp / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(RuntimeError):
        with output_set(out, "x") as tmp:
            (tmp / "a.txt").write_text("2")
            raise RuntimeError("half way")
    assert (out / "a.txt").read_text() == "1" and os.listdir(tmp_path) == ["out"]
    assert sorted(os.listdir(out)) == [".x.btfset.json", "a.txt"]


def test_synth_example_cancelled_leaves_nothing(tmp_path):
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2  # after a few progress calls
    with pytest.raises(BTFCancelled):
        workflow.synth_example(tmp_path / "cap", size=(64, 64), sample_size=(24, 24), sampling="small1", k=(4,),
                               cancel=cancel)
    assert os.listdir(tmp_path) == []


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    return workflow.synth_example(tmp_path_factory.mktemp("wf") / "leather")


def test_prepare_and_extrapolate_report_what_they_wrote(small_capture, tmp_path):
    r = small_capture
    p = workflow.prepare(r.outputs["folder"], r.outputs["btf"], tmp_path / "prepared")
    rec = json.loads((tmp_path / "prepared" / "scanset.json").read_text())
    assert p.outputs["scans"] == str(tmp_path / "prepared")
    assert p.figures["registration_residual_px"] == pytest.approx(
        max(g["residual_px"] for g in rec["registration"] if g["method"] != "reference"))
    assert p.figures["colour_method"] == "colorchecker" and p.figures["colour_max_dL"] < 1.0
    assert p.figures["output_bytes"] > 0 and any("dL*" in line for line in p.lines)
    seen = []
    e = workflow.extrapolate(r.outputs["btf"], tmp_path / "prepared", tmp_path / "full.btf", {"R": 0},
                             progress=lambda d, t: seen.append(d / t))
    assert e.outputs["btf"] == str(tmp_path / "full.btf") and (tmp_path / "full_index.png").is_file()
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)  # one monotone sequence for both parts
    assert e.figures["size_texels"] == f"{rec['size_texels'][0]} x {rec['size_texels'][1]}"
    assert e.to_json()["figures"]["output_bytes"] == sum(os.path.getsize(v) for v in e.outputs.values())


def test_extrapolate_cancelled_and_bad_params(small_capture, tmp_path):
    r = small_capture
    workflow.prepare(r.outputs["folder"], r.outputs["btf"], tmp_path / "prepared")
    before = sorted(os.listdir(tmp_path))
    n = []
    with pytest.raises(BTFCancelled):
        workflow.extrapolate(r.outputs["btf"], tmp_path / "prepared", tmp_path / "full.btf", {"R": 1},
                             band_texels=200, cancel=lambda: n.append(1) or len(n) > 5)
    assert sorted(os.listdir(tmp_path)) == before
    with pytest.raises(BTFValueError):
        workflow.extrapolate(r.outputs["btf"], tmp_path / "prepared", tmp_path / "full.btf", {"R": -1})
    with pytest.raises(BTFValueError, match="expected four"):
        workflow.prepare([r.outputs["scans"][0]], r.outputs["btf"], tmp_path / "p2")


def test_fit_writes_a_texture_set(small_capture, tmp_path):
    from btf_core.fit.fit import FitOptions
    r = small_capture
    f = workflow.fit(r.outputs["btf"], tmp_path / "tex", "leather",
                     options=FitOptions(pairs=64, holdout=32, iterations=3))
    ts = json.loads(open(f.outputs["textureset"]).read())
    assert ts["name"] == "leather" and (ts["width"], ts["height"]) == (48, 48)
    assert all((tmp_path / "tex" / m).is_file() for m in ts["maps"].values())
    assert np.isfinite(f.figures["holdout_log_rmse"]) and f.figures["output_bytes"] > 0
    d = ts["diagnostics"]
    assert all((tmp_path / "tex" / d[k]).is_file() for k in ("fit_error", "fit_error_view", "contact_sheet"))
    assert f.figures["fit_error_p99"] == d["fit_error_view_scale"] > 0 and "fit-error map" in f.lines[-1]


def test_human_size():
    assert workflow.human_size(999) == "999 B" and workflow.human_size(1536) == "1.5 KB"
    assert workflow.human_size(2_500_000_000) == "2.5 GB"
