"""btf synth end to end, on small data: files, truth, readers, determinism, bad options."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from btf_core import BTFValueError, read
from btf_core.imageio import read_image
from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize
from btf_core.synth.scanner import read_scan_tiff
from btf_core.synth.truth import load_truth

SMALL = dict(size=(40, 32), sample_size=(16, 12), sampling="small1", k=(12, 6, 6), dpi=127.0,
             supersample=1, lamp_samples=3)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "wallpaper"
    synthesize("wallpaper", out, SynthOptions(**SMALL, seed=3), preview=True, log=lambda *a: None)
    return out


def test_writes_every_file_with_its_metadata(synth_dir):
    for name in ("sample.btf", "colorchecker.tif", "truth.json", "preview.png", *SCAN_NAMES):
        assert (synth_dir / name).stat().st_size > 0, name
    btf = read(synth_dir / "sample.btf")
    assert (btf.width, btf.height, btf.ks) == (16, 12, (12, 6, 6))
    assert btf.ppmm == pytest.approx(10.0) and btf.n_lights == 19 and btf.colour_model == 1
    for name in SCAN_NAMES:
        img, dpi = read_scan_tiff(synth_dir / name)
        assert dpi == pytest.approx(127.0)
        # 4 mm x 3.2 mm of material at 127 dpi (5 px/mm) plus the lid margin around it
        assert img.shape[0] > 16 and img.shape[1] > 16
    _, attrs = read_image(synth_dir / SCAN_NAMES[0])
    assert attrs["oiio:format"] == "uint16"


def test_sample_reads_through_pysmtb(synth_dir):
    from pysmtb.btf import read_ubo_btf_dfmf
    meta, data = read_ubo_btf_dfmf(str(synth_dir / "sample.btf"))
    btf = read(synth_dir / "sample.btf")
    assert (meta.width, meta.height) == (16, 12)
    for c in range(3):
        np.testing.assert_array_equal(data.SxV[c], btf.factors[c].SxV)


def test_truth_evaluates_the_sample_and_the_whole(synth_dir):
    t = load_truth(synth_dir)
    rec = json.loads((synth_dir / "truth.json").read_text())
    assert t.size == (40, 32) and t.sample_region == (12, 10, 16, 12)
    assert rec["material"]["family"] == "wallpaper" and len(rec["scans"]) == 4
    assert [s["rotation_deg_clockwise"] for s in rec["scans"]] == [0, 90, 180, 270]
    btf = read(synth_dir / "sample.btf")
    x0, y0, w, h = t.sample_region
    tex = np.arange(0, w * h, 5)
    true = t.abrdf(x0 + tex % w, y0 + tex // w, btf.lights.vectors, btf.views.vectors).reshape(len(tex), -1, 3)
    rows = np.arange(btf.n_rows)
    dec = btf.decode_values(np.repeat(tex, rows.size), np.tile(rows % btf.n_lights, len(tex)),
                            np.tile(rows // btf.n_lights, len(tex))).reshape(true.shape)
    err = np.linalg.norm(dec - true) / np.linalg.norm(true)
    assert err < 0.25  # the compression error, bounded; and reported:
    assert 0 < rec["sample"]["decoded_relative_error"] < 0.25
    assert all(0 < e < 0.3 for e in rec["sample"]["svd_relative_error"])
    # outside the sample the truth is a different material realisation, not a copy of it
    other = t.abrdf(tex % w, tex // w, btf.lights.vectors, btf.views.vectors).reshape(true.shape)
    assert np.linalg.norm(other - true) / np.linalg.norm(true) > 0.1


def test_deterministic_for_a_seed(synth_dir, tmp_path):
    again = tmp_path / "again"
    synthesize("wallpaper", again, SynthOptions(**SMALL, seed=3), log=lambda *a: None)
    for name in SCAN_NAMES[:2]:
        a, _ = read_scan_tiff(synth_dir / name)
        b, _ = read_scan_tiff(again / name)
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(read(again / "sample.btf").factors[0].SxV, read(synth_dir / "sample.btf").factors[0].SxV)


def test_bad_options_are_clear_errors(tmp_path):
    with pytest.raises(BTFValueError, match="does not fit"):
        synthesize("leather", tmp_path / "x", SynthOptions(size=(32, 32), sample_size=(64, 16)))
    with pytest.raises(BTFValueError, match="outside"):
        synthesize("leather", tmp_path / "x", SynthOptions(size=(32, 32), sample_size=(16, 16), sample_pos=(20, 0)))
    btf = str(Path(sys.executable).with_name("btf"))
    r = subprocess.run([btf, "synth", "velvet", "-o", str(tmp_path / "v")], capture_output=True, text=True)
    assert r.returncode == 2 and "velvet" in r.stderr and "leather" in r.stderr


def test_cli_synth_small(tmp_path):
    btf = str(Path(sys.executable).with_name("btf"))
    out = tmp_path / "cloth"
    r = subprocess.run([btf, "synth", "cloth", "-o", str(out), "--size", "24x24", "--sample-size", "8x8",
                        "--sampling", "small0", "--k", "4,2,2", "--dpi", "100", "--supersample", "1",
                        "--lamp-samples", "2", "--fiducial", "--warp", "--preview"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads((out / "truth.json").read_text())
    assert rec["options"]["fiducial"] and rec["options"]["warp"] and rec["scans"][1]["warp"] is not None
    img, _ = read_image(out / "preview.png")
    assert img.shape[0] == 512 and img.shape[1] == 1280
