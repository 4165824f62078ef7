"""The btf command line, run as users run it: console script and python -m btf_core."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import random_btf

from btf_core import read
from btf_core.imageio import read_image
from btf_core.io_bonn import write_btf

BTF = str(Path(sys.executable).with_name("btf"))


def run(*args, check=True):
    p = subprocess.run([BTF, *map(str, args)], capture_output=True, text=True, timeout=300)
    if check and p.returncode:
        raise AssertionError(f"btf {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr}")
    return p


@pytest.mark.parametrize("cmd", ["info", "decode", "example", "convert", "crop", "synth", "prepare", "extrapolate",
                                 "evaluate", "render", "demo"])
def test_every_subcommand_has_help(cmd):
    out = run(cmd, "--help").stdout
    assert out.startswith("usage: btf " + cmd)


def test_python_m_runs_the_same_tool():
    p = subprocess.run([sys.executable, "-m", "btf_core", "--version"], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.startswith("btf ")


def test_info_reports_the_header(tmp_path):
    p = tmp_path / "a.btf"
    write_btf(random_btf(ks=(4, 3, 2)), p)
    text = run("info", p).stdout
    assert "8 x 6 texels" in text and "k = 4, 3, 2" in text and "Ylog_UdivY_VdivY" in text
    assert "10.24 texels/mm" in text
    d = json.loads(run("info", p, "--json").stdout)
    assert d["k"] == [4, 3, 2] and d["width"] == 8 and d["lights"] == 19 and d["file_bytes"] == p.stat().st_size


def test_decode_writes_the_exact_image_for_sampled_directions(tmp_path):
    btf = random_btf(colour_model=0, level=1)
    p = tmp_path / "a.btf"
    write_btf(btf, p)
    light = 8  # (45 deg, 30 deg) in small_sampling(1)
    lt, lp = np.degrees(btf.lights.theta[light]), np.degrees(btf.lights.phi[light])
    out = tmp_path / "img.exr"
    run("decode", p, "--light", f"{lt},{lp}", "--view", "0,0", "-o", out)
    img, _ = read_image(out)
    np.testing.assert_allclose(img, read(p).decode_image(light, 0), rtol=2e-3, atol=1e-4)  # EXR is half
    run("decode", p, "--light", "33,10", "--view", "10,0", "-o", tmp_path / "interp.exr")
    run("decode", p, "--light", "33,10", "--view", "10,0", "--nearest", "-o", tmp_path / "near.png")
    assert (tmp_path / "interp.exr").exists() and (tmp_path / "near.png").exists()


def test_example_convert_crop_chain(tmp_path):
    a = tmp_path / "ex.btf"
    run("example", "-o", a, "--size", "20x16", "--sampling", "small1", "--k", "6,3,3")
    btf = read(a)
    assert (btf.width, btf.height, btf.ks) == (20, 16, (6, 3, 3))
    n = tmp_path / "ex.btfn"
    run("convert", a, "-o", n)
    back = tmp_path / "back.btf"
    run("convert", n, "-o", back, "--format", "dfmf")
    assert back.read_bytes() == a.read_bytes()
    c = tmp_path / "crop.btf"
    run("crop", a, "--origin", "4,2", "--size", "8x5", "-o", c)
    np.testing.assert_array_equal(read(c).decode_image(3, 3), btf.decode_image(3, 3)[2:7, 4:12])
    f = tmp_path / "ex_fmf.btf"
    run("example", "-o", f, "--size", "8x8", "--sampling", "small0", "--k", "5", "--format", "fmf")
    assert read(f).layout == "fmf" and read(f).dynamic_range == 1


def test_bad_input_is_one_clear_line_and_exit_2(tmp_path):
    p = tmp_path / "broken.btf"
    p.write_bytes(b"!DFMF08FCR\x05\x00")
    r = run("info", p, check=False)
    assert r.returncode == 2
    assert "broken.btf" in r.stderr and "meta" in r.stderr and "Traceback" not in r.stderr
    r = run("decode", p, "--light", "95,0", "--view", "0,0", "-o", tmp_path / "x.exr", check=False)
    assert r.returncode == 2 and "theta 95.0" in r.stderr
    r = run("info", tmp_path / "missing.btf", check=False)
    assert r.returncode == 2 and "no such file" in r.stderr


def test_demo_runs_the_main_job(tmp_path):
    """synth, prepare, extrapolate, picture; the extrapolation beats tiling against the ground truth."""
    import re
    r = run("demo", "-o", tmp_path / "demo")
    assert "64 x 64 texels" in r.stdout and "151 views x 151 lights (dome1)" in r.stdout
    folder = tmp_path / "demo" / "leather"
    for name in ("sample.btf", "truth.json", "preview.png", "scan_0.tif", "prepared/scanset.json", "full.btf",
                 "full_index.png", "full.json", "extrapolation.png"):
        assert (folder / name).stat().st_size > 0
    img, attrs = read_image(folder / "extrapolation.png")
    full, _ = read_image(folder / "full_index.png")
    assert img.shape[0] == full.shape[0] and img.shape[1] > 3 * full.shape[1] and attrs["oiio:format"] == "uint8"
    m = re.search(r"RMSE ([0-9.]+) tiled, ([0-9.]+) extrapolated; log RMSE ([0-9.]+) tiled, ([0-9.]+) extrapolated",
                  r.stdout)
    assert m, r.stdout
    tiled, extrapolated, log_tiled, log_extrapolated = (float(v) for v in m.groups())
    assert extrapolated < tiled and log_extrapolated < log_tiled


def test_quiet_and_verbose_on_a_pipe(tmp_path):
    """A piped run (a log, a job system) shows one progress line per step; -q only the result; -v more."""
    args = ["synth", "cloth", "--size", "64x64", "--sample-size", "32x32", "--sampling", "small1", "--k", "4"]
    normal = run(*args, "-o", tmp_path / "a")
    assert "sample BTF: done (" in normal.stderr and "scans: 4 x" in normal.stdout
    quiet = run("-q", *args, "-o", tmp_path / "b")
    assert quiet.stderr == "" and len(quiet.stdout.splitlines()) == 1
    assert quiet.stdout.startswith(f"wrote {tmp_path / 'b'} in ") and len(normal.stdout.splitlines()) > 1
    assert run(*args, "-o", tmp_path / "c", "--quiet").stderr == ""
    p = run(*args, "-o", tmp_path / "d", "-q", "-v", check=False)
    assert p.returncode == 2 and "not allowed with argument" in p.stderr
    p = run("-q", *args, "-o", tmp_path / "e", "-v", check=False)
    assert p.returncode == 2 and "-q and -v" in p.stderr
