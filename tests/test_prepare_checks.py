"""btf prepare's checks of its inputs (btf_core.prepare.checks): parameters, memory, scans given twice
or not turned, scans of another material than the BTF or at a wrong dpi, on btf synth captures of
every family."""

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from conftest import messages
from btf_core import BTFError
from btf_core.cli import main
from btf_core.files import read
from btf_core.prepare import checks, colour_fit
from btf_core.prepare.pipeline import prepare_scans
from btf_core.prepare.scans import load_scan
from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize
from btf_core.synth.materials import FAMILIES

# 12.8 mm of material at 0.2 mm, scanned at 254 dpi (two pixels per texel), one lamp direction: the
# smallest captures on which the checks were measured (3-7 s each to make).
OPTS = dict(size=(64, 64), sample_size=(24, 24), pitch_mm=0.2, sampling="small0", k=(4, 2, 2), dpi=254.0,
            supersample=1, lamp_samples=1)


def _synth(args):
    family, folder = args
    synthesize(family, folder, SynthOptions(**OPTS), log=lambda *a: None)
    return folder


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """One capture per family, made side by side (synthesis is single-threaded Python)."""
    root = tmp_path_factory.mktemp("checks")
    jobs = [(f, root / f) for f in FAMILIES]
    with ProcessPoolExecutor(max_workers=3, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(_synth, jobs))
    return {f: root / f for f in FAMILIES}


_loaded = {}


def loaded(folder):
    """(raw scans, dpi, BTF, colour-corrected scan 0) of a capture."""
    if folder not in _loaded:
        scans = [load_scan(folder / n) for n in SCAN_NAMES]
        cc, _, _ = load_scan(folder / "colorchecker.tif", 1.0)
        fit = colour_fit.fit_response(colour_fit.find_grey_patches(cc).means, colour_fit.REFERENCES["paper"])
        lin0 = colour_fit.apply_correction(scans[0][0], fit.offset, fit.gain, fit.gamma).astype(np.float32)
        _loaded[folder] = ([s[0] for s in scans], scans[0][1], read(folder / "sample.btf"), lin0)
    return _loaded[folder]


def run_checks(btf_folder, scan_folder, dpi=None):
    """Every check prepare_scans makes before registering, as it makes them: (warnings, figures)."""
    scans, file_dpi, _, lin0 = loaded(scan_folder)
    btf = loaded(btf_folder)[2]
    dpi = file_dpi if dpi is None else dpi
    warnings, figures = checks.check_inputs(scans, [dpi] * 4, btf.pitch_mm, lamp_azimuth_deg=90.0,
                                            lamp_angle_deg=30.0, names=SCAN_NAMES,
                                            sample_shape=(btf.height, btf.width))
    w, figures["sample"] = checks.check_against_sample(btf, lin0, dpi, btf.pitch_mm, 90.0, 30.0, SCAN_NAMES[0])
    return warnings + w, figures


# ---- parameters ---------------------------------------------------------------------------------

@pytest.mark.parametrize("option,value", [
    ("--dpi", "nan"), ("--dpi", "inf"), ("--dpi", "0"), ("--dpi", "-300"), ("--dpi", "1"), ("--dpi", "100000"),
    ("--lamp-angle", "95"), ("--lamp-angle", "90"), ("--lamp-angle", "-1"), ("--lamp-angle", "nan"),
    ("--lamp-azimuth", "nan"), ("--lamp-azimuth", "-inf"),
])
def test_a_bad_parameter_is_one_line_and_exit_2(option, value, tmp_path, capsys):
    # Refused before any file is read: the scans need not exist.
    out = tmp_path / "out"
    rc = main(["prepare", *(str(tmp_path / n) for n in SCAN_NAMES), "--btf", str(tmp_path / "sample.btf"),
               "-o", str(out), f"{option}={value}"])
    err = messages(capsys.readouterr().err)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"btf prepare: error: {option} {value}") and "expected" in err[0], err[0]
    assert not out.exists()


def test_library_parameters_and_file_dpi_are_checked():
    scans = [np.random.default_rng(i).random((40, 40, 3), dtype=np.float32) for i in range(4)]
    with pytest.raises(BTFError, match="lamp azimuth nan"):
        prepare_scans(scans, [254.0] * 4, 0.2, lamp_azimuth_deg=float("nan"))
    with pytest.raises(BTFError, match="lamp angle 95"):
        prepare_scans(scans, [254.0] * 4, 0.2, lamp_angle_deg=95.0)
    # A resolution from the files' metadata (72 is what image editors write when they drop it).
    with pytest.raises(BTFError, match=r"^a\.tif: 1 dpi; expected a flatbed scan's resolution.*--dpi"):
        prepare_scans(scans, [1.0] * 4, 0.2, names=["a.tif", "b.tif", "c.tif", "d.tif"])


def test_memory_is_refused_before_allocating(monkeypatch):
    # 400 x 400 pixels at 254 dpi onto 2 micrometre texels: 4 x 20000 x 20000 texels, about 24 GB.
    monkeypatch.setattr(checks, "available_memory", lambda: 2_000_000_000)
    scans = [np.random.default_rng(i).random((400, 400, 3), dtype=np.float32) for i in range(4)]
    with pytest.raises(BTFError, match=r"scan 0: 400 x 400 pixels at 254 dpi make 4 x 20000 x 20000 texels of "
                                       r"0\.002 mm: about 2\d\.\d GB of memory, 2\.0 GB available; check the dpi"):
        prepare_scans(scans, [254.0] * 4, 0.002)
    assert checks.working_set_bytes((400, 400), 254.0, 0.2) < 50e6  # the same scans at a real pitch


def test_dpi_coarser_than_the_btf_is_a_warning():
    w = checks.check_geometry((300, 300), 100.0, 0.1, (128, 128), "s.tif")
    assert len(w) == 1 and "0.39 scan pixels per BTF texel" in w[0] and "254 dpi" in w[0]
    w = checks.check_geometry((300, 300), 2400.0, 0.1, (128, 128), "s.tif")
    assert len(w) == 1 and "3.2 x 3.2 mm at 2400 dpi, smaller than the BTF's sample of 12.8 x 12.8 mm" in w[0]
    assert checks.check_geometry((300, 300), 600.0, 0.1, (64, 64), "s.tif") == []


# ---- the scans among themselves -------------------------------------------------------------------

def test_four_copies_of_one_scan_are_refused(captures, tmp_path, capsys):
    s = captures["leather"]
    rc = main(["prepare", *(str(s / "scan_0.tif"),) * 4, "--btf", str(s / "sample.btf"), "-o", str(tmp_path / "o")])
    err = messages(capsys.readouterr().err)
    assert rc == 2 and len(err) == 1 and "the same pixels as" in err[0] and "scan_0.tif" in err[0], err
    scans = loaded(s)[0]
    with pytest.raises(BTFError, match="scan_90.tif: the same pixels as scan_0.tif turned by 90 degrees"):
        checks.check_distinct([scans[0], np.rot90(scans[0]), scans[2], scans[3]], SCAN_NAMES)


@pytest.mark.parametrize("family", ["leather", "cloth"])  # cloth: the closest of the measured families
def test_a_scan_repeated_without_turning_is_refused(captures, family):
    from btf_core.synth import materials, scanner
    w, h = OPTS["size"]
    m = materials.make_material(family, seed=0, size_mm=(w * OPTS["pitch_mm"], h * OPTS["pitch_mm"]))
    model = scanner.ScannerModel(dpi=OPTS["dpi"], lamp_angle_deg=30.0, supersampling=1, lamp_samples=1)
    again = scanner.scan(m, 0, model, seed=100).image  # its own misregistration and noise
    scans = loaded(captures[family])[0]
    with pytest.raises(BTFError, match="scan_180.tif shows the sample in the orientation of scan_0.tif"):
        checks.check_distinct([scans[0], scans[1], again, scans[3]], SCAN_NAMES)


class _Turned:
    def __init__(self, k, mirrored=False):
        self.rotation_k, self.mirrored = k, mirrored


def test_registrations_in_one_orientation_are_refused_naming_both():
    names = ["a.tif", "b.tif", "c.tif", "d.tif"]
    checks.check_turns([None, _Turned(3), _Turned(2), _Turned(1)], names)  # the order of taking
    checks.check_turns([None, _Turned(1), _Turned(2), _Turned(3)], names)  # turned the other way
    with pytest.raises(BTFError, match=r"c\.tif was registered in the orientation of a\.tif "
                                       r"\(not turned from a\.tif\)"):
        checks.check_turns([None, _Turned(3), _Turned(0), _Turned(1)], names)
    with pytest.raises(BTFError, match=r"d\.tif was registered in the orientation of b\.tif \(turned 90 degrees "
                                       r"clockwise from a\.tif\)"):
        checks.check_turns([None, _Turned(3), _Turned(2), _Turned(3)], names)
    checks.check_turns([None, _Turned(3, True), _Turned(2, True), _Turned(3)], names)  # a mirror is another side


def test_a_rescan_on_a_carrier_is_refused_once_registered(tmp_path, monkeypatch):
    """On a printed carrier the registration accepts any turn, so the image test alone stood between a
    rescan and a set of three lamp directions. With the image test out of the way, the turns that
    registration found refuse it."""
    from btf_core.synth import scanner
    from btf_core.synth.truth import load_truth
    opts = dict(OPTS, fiducial=True)
    synthesize("leather", tmp_path / "c", SynthOptions(**opts), log=lambda *a: None)
    scans, dpi, btf, _ = loaded(tmp_path / "c")
    model = scanner.ScannerModel(dpi=OPTS["dpi"], lamp_angle_deg=30.0, supersampling=1, lamp_samples=1)
    again = scanner.scan(load_truth(tmp_path / "c").material, 0, model, seed=100, fiducial=scanner.Fiducial()).image
    cc, _, _ = load_scan(tmp_path / "c" / "colorchecker.tif", 1.0)
    monkeypatch.setattr(checks, "SAME_ORIENTATION_REFUSE", np.inf)
    with pytest.raises(BTFError, match="scan 2 was registered in the orientation of scan 0"):
        prepare_scans([scans[0], scans[1], again, scans[3]], [dpi] * 4, btf.pitch_mm, colorchecker=cc, sample=btf)
    # the set as taken registers, on the same carrier
    ss = prepare_scans(scans, [dpi] * 4, btf.pitch_mm, colorchecker=cc, sample=btf)
    assert [r["method"] for r in ss.record["registration"][1:]] == ["fiducial"] * 3


# ---- the scans against the BTF --------------------------------------------------------------------

@pytest.mark.parametrize("family", FAMILIES)
def test_the_captures_of_every_family_pass_without_warnings(captures, family):
    warnings, figures = run_checks(captures[family], captures[family])
    assert warnings == [], warnings
    assert figures["sample"]["verdict"] in ("sample found in the scan", "colour like the sample's"), figures
    assert max(figures["same_orientation"].values()) < checks.SAME_ORIENTATION_WARN


@pytest.mark.parametrize("btf,scans", [("wood", "fibre"), ("leather", "fibre")])
def test_scans_of_another_colour_are_refused(captures, btf, scans):
    with pytest.raises(BTFError, match="scan_0.tif: no patch of the scan has the chromaticity of the BTF's"):
        run_checks(captures[btf], captures[scans])


@pytest.mark.parametrize("btf,scans", [("leather", "wood"), ("cloth", "wallpaper"), ("wallpaper", "leather")])
def test_scans_of_another_material_are_warned_about(captures, btf, scans):
    warnings, figures = run_checks(captures[btf], captures[scans])
    assert len(warnings) == 1 and "colour unlike the BTF's sample" in warnings[0], warnings
    assert figures["sample"]["colour"]["distance"] > checks.COLOUR_WARN


@pytest.mark.parametrize("family,factor", [("leather", 2.0), ("wood", 2.0), ("leather", 0.5)])
def test_a_wrong_dpi_is_refused_with_the_right_one(captures, family, factor):
    with pytest.raises(BTFError, match=rf"scan_0.tif: {254 * factor:g} dpi, but the BTF's sample is found in it at "
                                       rf"254 dpi .*give --dpi 254$"):
        run_checks(captures[family], captures[family], dpi=254.0 * factor)


def test_warnings_go_into_scanset_json_and_are_printed(capture, captures, tmp_path, capsys, monkeypatch):
    """Leather scans prepared against a wood BTF, through the command line: a warning, not a refusal."""
    from btf_core.prepare import pipeline
    real = pipeline.prepare_scans
    wood = captures["wood"] / "sample.btf"

    def with_sample(*args, **kw):  # the sample BTF reaches prepare_scans whether or not workflow passes it
        kw.setdefault("sample", read(wood))
        return real(*args, **kw)

    monkeypatch.setattr(pipeline, "prepare_scans", with_sample)
    out = tmp_path / "prepared"
    rc = main(["prepare", *(str(capture / n) for n in SCAN_NAMES), "--btf", str(wood), "--colorchecker",
               str(capture / "colorchecker.tif"), "-o", str(out)])
    err = messages(capsys.readouterr().err)
    rec = json.loads((out / "scanset.json").read_text())
    assert rc == 0 and len(rec["warnings"]) == 1 and "colour unlike the BTF's sample" in rec["warnings"][0], rec
    assert err == [f"btf prepare: warning: {rec['warnings'][0]}"], err
    assert rec["checks"]["sample"]["verdict"] == "colour unlike the sample's"
    # The fixture's own scan set was prepared without a word.
    assert json.loads((capture / "prepared" / "scanset.json").read_text())["warnings"] == []


def test_a_sample_decoding_below_zero_is_not_a_colour_to_refuse_on():
    from btf_core.prepare import checks

    class Sample:  # what check_against_sample reads of a BTF, decoding to a negative blue
        class lights:
            vectors = np.array([[0.0, 0.5, 0.866], [0.0, 0.0, 1.0]])

        class views:
            vectors = np.array([[0.0, 0.0, 1.0]])

        def decode_image(self, light, view):
            rng = np.random.default_rng(light)
            img = rng.uniform(0.1, 0.3, (16, 16, 3)).astype(np.float32)
            img[..., 2] -= 0.4
            return img

    scan = np.random.default_rng(0).uniform(0.2, 0.4, (120, 120, 3)).astype(np.float32)
    warnings, rec = checks.check_against_sample(Sample(), scan, 300.0, 0.1, 90.0, 30.0, "scan_0.tif")
    assert rec["verdict"].startswith("colour not compared") and len(warnings) == 1
    assert "scan_0.tif" in warnings[0] and "too few components" in warnings[0]
