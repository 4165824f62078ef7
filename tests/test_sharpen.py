"""Fine detail given back after blending (--blend-sharpen; --auto --blend chooses it): gain 1 changes
nothing, the gain scales the detail over a Gaussian, a tile stays periodic, the chosen gain brings the
top-view contrast nearest the sample's, and the engine, --auto and the CLI record it."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from btf_core.errors import BTFValueError
from btf_core.extrapolate import sharpen as sh
from btf_core.extrapolate.autoparams import auto_extrapolate
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate
from btf_core.extrapolate.tiling import wrap_ratio
from btf_core.files import read
from btf_core.model import Factor
from btf_core.prepare.pipeline import read_scanset


@pytest.fixture(scope="module")
def parts(capture):
    return read(capture / "sample.btf"), read_scanset(capture / "prepared")


def test_gain_one_changes_nothing_and_a_gain_scales_the_detail():
    rng = np.random.default_rng(0)
    rows = rng.standard_normal((12 * 20, 5)).astype(np.float32)
    assert sh.sharpen_rows(rows, 20, 12, 1.0).tobytes() == rows.tobytes()
    img = rows.reshape(12, 20, 5)
    low = ndimage.gaussian_filter(img, (1, 1, 0), mode="nearest")
    for g in (1.2, 2.0):
        out = sh.sharpen_rows(rows, 20, 12, g).reshape(12, 20, 5)
        np.testing.assert_allclose(out - low, g * (img - low), rtol=1e-5, atol=1e-5)
    with pytest.raises(BTFValueError, match="gain 0.5"):
        sh.sharpen_rows(rows, 20, 12, 0.5)
    with pytest.raises(BTFValueError, match="240 rows for a 10 x 12 target"):
        sh.sharpen_rows(rows, 10, 12, 1.5)


def test_a_sharpened_tile_stays_periodic():
    rng = np.random.default_rng(1)
    f = np.fft.ifft2(np.fft.fft2(rng.standard_normal((32, 48))) * np.exp(-np.add.outer(
        np.fft.fftfreq(32) ** 2, np.fft.fftfreq(48) ** 2) * 200)).real  # a periodic texture
    rows = f.reshape(-1, 1).astype(np.float32)
    tile = sh.sharpen_rows(rows, 48, 32, 1.5, wrap=True).reshape(32, 48)
    edged = sh.sharpen_rows(rows, 48, 32, 1.5).reshape(32, 48)
    assert wrap_ratio(f)["columns"] < 1.5 and wrap_ratio(tile)["columns"] < 1.5  # the edges still join
    assert not np.allclose(tile[:, :2], edged[:, :2])  # the plain mode would not know its neighbours


def test_the_chosen_gain_gives_back_the_contrast_a_blur_took(parts):
    btf, _ = parts
    blurred_rows = [ndimage.gaussian_filter(np.asarray(f.SxV, np.float32).reshape(btf.height, btf.width, -1),
                                            (0.7, 0.7, 0), mode="nearest").reshape(f.SxV.shape) for f in btf.factors]
    from dataclasses import replace
    blurred = replace(btf, factors=[Factor(f.U, r, f.S) for f, r in zip(btf.factors, blurred_rows)])
    target = sh.top_view_contrast(btf)
    assert sh.top_view_contrast(blurred) < 0.9 * target
    gain, rec = sh.choose_gain(btf, blurred)
    assert gain > 1.0 and rec["gain"] == gain
    ratios = {float(k): v for k, v in rec["contrast_ratio_by_gain"].items()}
    assert abs(ratios[gain] - 1) == min(abs(v - 1) for v in ratios.values())
    assert abs(sh.top_view_contrast(sh.sharpen_btf(blurred, gain)) / target - 1) < abs(ratios[1.0] - 1)
    assert sh.choose_gain(btf, btf)[0] == 1.0  # nothing to give back


def test_engine_and_auto_record_the_sharpening(parts):
    btf, ss = parts
    plain = extrapolate(btf, ss, ExtrapolationParams(blend=2))
    one = extrapolate(btf, ss, ExtrapolationParams(blend=2, blend_sharpen=1.0))
    for a, b in zip(plain.btf.factors, one.btf.factors):
        assert np.asarray(a.SxV).tobytes() == np.asarray(b.SxV).tobytes()
    assert "sharpen" not in plain.record["blend"] and "sharpen" not in one.record["blend"]
    given = extrapolate(btf, ss, ExtrapolationParams(blend=2, blend_sharpen=1.3))
    assert given.record["blend"]["sharpen"]["gain"] == 1.3 and given.record["blend"]["sharpen"]["chosen_by"] == "given"
    np.testing.assert_array_equal(given.index_map, plain.index_map)
    for a, b in zip(given.btf.factors, plain.btf.factors):
        np.testing.assert_allclose(a.SxV, sh.sharpen_rows(b.SxV, plain.btf.width, plain.btf.height, 1.3),
                                   rtol=1e-6, atol=1e-6)
    res = auto_extrapolate(btf, ss, blend=2, n_queries=128)
    rec = res.record["blend"]["sharpen"]
    assert rec["chosen_by"] == "auto" and rec["gain"] in sh.GAINS
    assert res.record["auto"]["params"]["blend_sharpen"] == rec["gain"] == res.record["params"]["blend_sharpen"]
    assert "sharpen_s" in res.record["auto"]["timing_s"]
    copy = auto_extrapolate(btf, ss, n_queries=128)  # copying keeps the sample's own detail
    assert "blend" not in copy.record and copy.record["auto"]["params"]["blend_sharpen"] is None
    with pytest.raises(BTFValueError, match="without --blend"):
        extrapolate(btf, ss, ExtrapolationParams(blend_sharpen=1.2))


def test_cli_blend_sharpen(capture, tmp_path):
    out = tmp_path / "full.btf"
    r = subprocess.run([sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
                        "--scans", str(capture / "prepared"), "-o", str(out), "--blend", "2", "--blend-sharpen",
                        "1.25"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "blend sharpen: fine detail times 1.25 (given)" in r.stdout
    assert json.loads(out.with_suffix(".json").read_text())["blend"]["sharpen"]["gain"] == 1.25
    r = subprocess.run([sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
                        "--scans", str(capture / "prepared"), "-o", str(tmp_path / "bad.btf"), "--blend-sharpen",
                        "0.5"], capture_output=True, text=True)
    assert r.returncode == 2 and "0.5" in r.stderr and not (tmp_path / "bad.btf").exists()


def test_the_workflow_reports_the_gain(capture, tmp_path):
    from btf_core import workflow
    r = workflow.extrapolate(capture / "sample.btf", capture / "prepared", tmp_path / "full.btf",
                             {"blend": 2, "blend_sharpen": 1.2})
    assert r.figures["blend_sharpen"] == 1.2
    assert "blend sharpen: the blend's fine detail times 1.2 (given)" in r.lines
    plain = workflow.extrapolate(capture / "sample.btf", capture / "prepared", tmp_path / "plain.btf", {"blend": 2})
    assert "blend_sharpen" not in plain.figures
