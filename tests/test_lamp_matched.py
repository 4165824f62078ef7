"""Registration that the lamp cannot bias: a relief's scans, lamp-matched predictions, honest residuals."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from btf_core.errors import BTFValueError
from btf_core.prepare import checks, lamp_matched
from btf_core.prepare.register import base
from btf_core.prepare.register.result import Registration

from conftest import make_capture

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_registration import true_error  # noqa: E402


def lamps(phi0_deg=90.0, angle_deg=30.0):
    s, c = np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))
    return [np.array([s * np.cos(np.radians(phi0_deg - 90 * k)), s * np.sin(np.radians(phi0_deg - 90 * k)), c])
            for k in range(4)]


def test_each_scan_of_a_diffuse_relief_is_its_prediction_from_the_other_three():
    rng = np.random.default_rng(1)
    n = rng.normal(0, 0.4, (32, 32, 3))
    n[..., 2] = 1.0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.uniform(0.1, 0.8, (32, 32, 3))
    scans = [albedo * np.clip(n @ l, 0, None)[..., None] for l in lamps()]
    lit = np.all([(n @ l) > 0 for l in lamps()], axis=0)  # no attached shadow: the sum is exact there
    for k in range(4):
        P, m = lamp_matched.prediction(scans, [np.ones((32, 32), bool)] * 4, k)
        assert m.all()
        np.testing.assert_allclose(P[lit], scans[k][lit], atol=1e-5)
    # the plain difference of a scan and the opposite one is not a prediction: shading reverses
    assert np.abs(scans[2] - scans[0])[lit].mean() > 0.05


def test_roles_come_from_the_quarter_turns_found():
    class R:
        def __init__(self, k):
            self.rotation_k, self.mirrored = k, False
    assert lamp_matched.opposite_and_sides([None, R(3), R(0), R(1)]) == (2, (1, 3))
    assert lamp_matched.opposite_and_sides([None, R(2), R(3), R(1)]) == (1, (2, 3))  # another order
    assert lamp_matched.opposite_and_sides([None, R(3), None, R(1)]) == (2, (1, 3))  # opposite failed
    assert lamp_matched.opposite_and_sides([None, R(3), R(3), R(0)]) is None
    # a scan of another sample found at a side's turn: the order of taking decides
    assert lamp_matched.opposite_and_sides([None, R(3), R(1), R(1)]) == (2, (1, 3))


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    """Leather with 40 degree wrinkles, 16 x 16 mm at 300 dpi: its opposite scan's shading reverses."""
    return make_capture(tmp_path_factory.mktemp("relief") / "leather", relief_slope_deg=40.0)


def test_a_relief_registers_and_its_residual_bounds_the_error(relief):
    truth = json.loads((relief / "truth.json").read_text())
    rec = json.loads((relief / "prepared" / "scanset.json").read_text())
    assert rec["quality"]["lamp_matched"] is True
    texel = rec["quality"]["source_px_per_texel"]
    methods = [r["method"] for r in rec["registration"][1:]]
    assert methods.count("lamp-matched") == 1 and methods[1] == "lamp-matched", methods
    for k in (1, 2, 3):
        _, worst = true_error(truth, rec, k)
        reported = rec["registration"][k]["residual_px"]
        # within a quarter texel: the side scans onto scan 0 were 0.27-0.30 texel off with their own
        # affines, 0.03 and 0.10 as one rigid set (rigid.py; 0.025 the opposite scan)
        assert worst / texel <= 0.25, (k, worst / texel)
        assert reported >= 0.5 * worst, (k, reported, worst)
        assert rec["registration"][k]["correlation"] >= 0.6
        assert rec["registration"][k]["details"]["rigid"]["applied"]


def test_an_untrustworthy_registration_is_refused_with_what_to_do_and_max_residual_accepts_it(relief, tmp_path):
    base = [PY, "-m", "btf_core", "prepare", str(relief), "--btf", str(relief / "sample.btf")]
    r = subprocess.run(base + ["-o", str(tmp_path / "a"), "--max-residual", "0.001"], capture_output=True, text=True)
    assert r.returncode == 2 and not (tmp_path / "a").exists()
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "residual" in err and "--max-residual" in err and "--region" in err, err
    r = subprocess.run(base + ["-o", str(tmp_path / "b"), "--max-residual", "5"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "b" / "scanset.json").read_text())
    assert rec["quality"]["max_residual_px"] == 5.0
    # the three affines were taken as one rigid set, and the scanner's axis scale it found is said
    rig = rec["quality"]["rigid"]
    assert rig["applied"] and f"differ in scale by {100 * rig['axis_scale']:+.2f} %" in r.stdout, r.stdout


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_a_bad_max_residual_is_refused_before_any_file_is_read(value, tmp_path):
    r = subprocess.run([PY, "-m", "btf_core", "prepare", str(tmp_path / "missing"), "--btf", str(tmp_path / "x.btf"),
                        "-o", str(tmp_path / "o"), "--max-residual", value], capture_output=True, text=True)
    assert r.returncode == 2 and f"--max-residual {value} px: expected a positive" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_region_registers_on_part_of_scan_0_and_is_recorded(relief, tmp_path):
    truth = json.loads((relief / "truth.json").read_text())
    w, h = truth["scans"][0]["image_size"]
    region = f"{w // 10},{h // 10},{4 * w // 5},{4 * h // 5}"
    r = subprocess.run([PY, "-m", "btf_core", "prepare", str(relief), "--btf", str(relief / "sample.btf"), "-o",
                        str(tmp_path / "p"), "--region", region], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "p" / "scanset.json").read_text())
    assert rec["quality"]["registration_region"][:4] == [float(v) for v in region.split(",")]
    texel = rec["quality"]["source_px_per_texel"]
    errs = [true_error(truth, rec, k)[1] / texel for k in (1, 2, 3)]
    assert max(errs) <= 0.25, errs  # 0.18-0.23 measured, the rigid set anchored on the region


@pytest.mark.parametrize("text,message", [("1,2,3", "X,Y,W,H"), ("0,0,-5,10", "positive"), ("a,b,c,dmm", "X,Y,W,H")])
def test_a_bad_region_is_named(text, message):
    with pytest.raises(BTFValueError, match=message):
        checks.parse_region(text)


def test_a_region_outside_the_scan_or_too_small_is_refused():
    assert checks.parse_region("1,2,30,40mm") == (1.0, 2.0, 30.0, 40.0, "mm")
    m = checks.region_mask((10, 10, 50, 40), (100, 100), 300.0, "scan_0.tif")
    assert m.sum() == 50 * 40 and m[10, 10] and not m[9, 10]
    with pytest.raises(BTFValueError, match=r"scan_0.tif, which has 100 x 50"):
        checks.region_mask((0, 0, 5, 5, "mm"), (50, 100), 300.0, "scan_0.tif")
    with pytest.raises(BTFValueError, match="at least 32 x 32"):
        checks.region_mask((0, 0, 10, 10), (100, 100), 300.0, "scan_0.tif")


def test_synth_relief_is_checked_and_recorded(tmp_path):
    r = subprocess.run([PY, "-m", "btf_core", "synth", "wood", "-o", str(tmp_path / "w"), "--relief", "80"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "relief 80" in r.stderr and not (tmp_path / "w").exists()
    from btf_core.synth.materials import make_material
    flat = make_material("wood", size_mm=(10.0, 10.0))
    wrinkled = make_material("wood", size_mm=(10.0, 10.0), relief_slope_deg=40.0)
    u, v = np.meshgrid(np.linspace(0.5, 9.5, 60), np.linspace(0.5, 9.5, 60))
    tilt = lambda m: np.degrees(np.arccos(m.normal(u.ravel(), v.ravel())[:, 2]))
    assert tilt(flat).max() < 10 and 20 < np.percentile(tilt(wrinkled), 99) < 50


@pytest.mark.parametrize("carrier", [False, True])
def test_a_scan_of_another_sample_is_refused_also_on_one_carrier(tmp_path, carrier):
    from btf_core.errors import BTFError
    from btf_core.prepare.pipeline import prepare_scans
    from btf_core.prepare.scans import load_scan
    from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize
    opts = dict(size=(128, 128), sample_size=(32, 32), sampling="small2", k=(4,), dpi=300.0, supersample=1,
                lamp_samples=4, fiducial=carrier)
    for seed in (0, 7):  # two pieces of one leather; on the carrier, the same print around both
        synthesize("leather", tmp_path / f"s{seed}", SynthOptions(**opts, seed=seed), log=lambda *a: None)
    loaded = [load_scan(tmp_path / "s0" / n) for n in SCAN_NAMES]
    scans, dpis = [s[0] for s in loaded], [s[1] for s in loaded]
    prepare_scans(scans, dpis, 0.1)  # the right four
    scans[2] = load_scan(tmp_path / "s7" / SCAN_NAMES[2])[0]
    with pytest.raises(BTFError, match="do not match"):
        prepare_scans(scans, dpis, 0.1)


def test_a_glossy_leather_filling_the_scan_is_refused_rightly(tmp_path):
    """No outline anchors it: the lamp displaces the texture of every scan alike, which the corner
    boxes cannot see; the side scans' two estimates disagree, and that refuses it."""
    d = tmp_path / "fill"
    synth = [PY, "-m", "btf_core", "synth", "leather", "-o", str(d), "--size", "160x160", "--sample-size", "48x48",
             "--sampling", "small2", "--k", "8", "--dpi", "300", "--supersample", "1", "--lamp-samples", "4", "--fill"]
    assert subprocess.run(synth, capture_output=True).returncode == 0
    base = [PY, "-m", "btf_core", "prepare", str(d), "--btf", str(d / "sample.btf")]
    r = subprocess.run(base + ["-o", str(d / "p")], capture_output=True, text=True)
    assert r.returncode == 2 and "cannot be trusted" in r.stderr and "carrier" in r.stderr, r.stderr
    assert not (d / "p").exists()
    # the refusal was right: accepted as it is, some scan is more than a texel off
    r = subprocess.run(base + ["-o", str(d / "q"), "--max-residual", "1e6"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    truth = json.loads((d / "truth.json").read_text())
    rec = json.loads((d / "q" / "scanset.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    assert max(true_error(truth, rec, k)[1] for k in (1, 2, 3)) / texel > 1.0
    assert rec["crop_px"]["coverage"]["lid_visible"] is False
    # taken as one rigid set or not, it is said
    assert ("own affine per scan" if not rec["quality"]["rigid"]["applied"] else "one rigid sample") in r.stdout


def refused_fill_accepted_anyway(tmp_path, family, size, dpi, *extra, message):
    """A capture of ``family`` with 40 degree relief filling the scan: prepared as it is it must be
    refused with ``message``; returns (truth, scanset record) of it accepted with --max-residual."""
    d = tmp_path / family
    synth = [PY, "-m", "btf_core", "synth", family, "-o", str(d), "--size", f"{size}x{size}", "--sample-size",
             f"{size // 4}x{size // 4}", "--sampling", "small2", "--k", "8", "--dpi", dpi, "--supersample", "1",
             "--lamp-samples", "4", "--relief", "40", "--fill", *extra]
    assert subprocess.run(synth, capture_output=True).returncode == 0
    base = [PY, "-m", "btf_core", "prepare", str(d), "--btf", str(d / "sample.btf")]
    r = subprocess.run(base + ["-o", str(d / "p")], capture_output=True, text=True)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (d / "p").exists()
    r = subprocess.run(base + ["-o", str(d / "q"), "--max-residual", "1e6"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads((d / "truth.json").read_text()), json.loads((d / "q" / "scanset.json").read_text())


def test_a_glossy_leather_whose_wrinkles_outsize_the_sample_is_not_accepted_with_a_residual_that_hides_it(tmp_path):
    """Seed 3 at 400 dpi: wrinkles larger than the sample, filling the scan. On gradient magnitude
    it was accepted 1.23 and 1.16 texels off with residuals of 0.49 and 0.56; on the gradients of
    the shading-flattened grey values (no lid: ``texture_feature="flat-gradient"``) it is 0.78 off
    at worst, reported as 0.77, and refused. Accepted or not, each residual bounds its scan's error."""
    truth, rec = refused_fill_accepted_anyway(tmp_path, "leather", 256, "400", "--seed", "3",
                                              message="cannot be trusted")
    texel = rec["quality"]["source_px_per_texel"]
    for k in (1, 2, 3):
        reg = rec["registration"][k]
        worst = true_error(truth, rec, k)[1]
        assert reg["residual_px"] >= 0.5 * worst, (k, reg["residual_px"] / texel, worst / texel)
        assert worst / texel < 1.0, (k, worst / texel)
        assert reg["details"]["ecc_feature"] in ("flat-gradient", "chroma-gradient")
    assert any(rec["registration"][k]["details"]["ecc_feature"] == "flat-gradient" for k in (1, 2, 3))


def test_affines_far_from_any_rigid_set_raise_every_residual_to_that_distance(tmp_path):
    """A 16 mm wood with relief filling the scan: its free affines lie 7.8 texels from any rigid
    set and its scans were 2.6, 8.3 and 12.2 texels off, read as 5.4, 7.5 and 5.7. One rigid sample
    cannot be mapped right by affines that far from every rigid set, so each residual is at least
    that distance, and the refusal says so."""
    truth, rec = refused_fill_accepted_anyway(tmp_path, "wood", 160, "300", message="px from any rigid set")
    texel = rec["quality"]["source_px_per_texel"]
    rigid = rec["quality"]["rigid"]
    assert rigid["applied"] is False and rigid["misfit_texels"] > 0.5
    floor = rigid["misfit_texels"] * texel
    for k in (1, 2, 3):
        reg = rec["registration"][k]
        assert reg["details"]["unrigid_floor_px"] == pytest.approx(floor)
        assert reg["residual_px"] >= floor * (1 - 1e-9)
        worst = true_error(truth, rec, k)[1]
        assert reg["residual_px"] >= 0.5 * worst, (k, reg["residual_px"] / texel, worst / texel)


def test_a_relief_on_a_printed_carrier_registers_on_the_carrier(tmp_path):
    cap = make_capture(tmp_path / "leather", relief_slope_deg=40.0, fiducial=True)
    truth = json.loads((cap / "truth.json").read_text())
    rec = json.loads((cap / "prepared" / "scanset.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    assert [r["method"] for r in rec["registration"][1:]] == ["fiducial"] * 3
    for k in (1, 2, 3):
        assert true_error(truth, rec, k)[1] / texel <= 0.25
        assert rec["registration"][k]["correlation"] >= 0.6  # against its prediction (0.05-0.43 against scan 0)


def test_the_lamp_displacement_is_fitted_from_the_two_estimates():
    # texture estimates displaced by (R(phi_k) - R(phi_0)) d, outline estimates exact
    d = np.array([0.3, -0.1])
    az = {0: 90.0, 1: 0.0, 3: 180.0}
    y_down = np.diag([1.0, -1.0])
    true = {1: np.array([[0.0, 1.0, 2.0], [-1.0, 0.0, 150.0]]), 3: np.array([[0.0, -1.0, 148.0], [1.0, 0.0, 1.0]])}
    tex = {}
    for k, M in true.items():
        shift = y_down @ (lamp_matched._rot(az[k]) - lamp_matched._rot(az[0])) @ d
        tex[k] = M.copy()
        tex[k][:, 2] -= M[:, :2] @ shift  # x -> M (x - shift)
    fit = lamp_matched.lamp_displacement(tex, true, az, (75.0, 75.0))
    np.testing.assert_allclose(fit["d_px"], d, atol=1e-9)
    assert fit["scatter_px"] < 1e-9
    for k in true:  # the correction brings the texture estimate onto the truth
        M = tex[k].copy()
        M[:, 2] += M[:, :2] @ np.asarray(fit["shift_px"][k])
        np.testing.assert_allclose(M, true[k], atol=1e-9)


@pytest.mark.parametrize("dpi,axis_scale,skew", [(508.0, 0.006, 0.0), (450.0, 0.0, 0.3), (300.0, -0.004, -0.2)])
def test_resolutions_and_axis_scales_of_the_scanner_register(tmp_path, dpi, axis_scale, skew):
    """508 dpi is 2 pixels per 0.1 mm texel, 450 none; the scanner's axes differ by 0.6 % or -0.4 %, and
    stand 0.3 or -0.2 degrees off square."""
    cap = make_capture(tmp_path / "wallpaper", "wallpaper", size=(128, 128), sample_size=(32, 32), dpi=dpi,
                       axis_scale=axis_scale, axis_skew_deg=skew)
    truth = json.loads((cap / "truth.json").read_text())
    assert truth["scanner"]["misregistration"]["axis_scale"] == axis_scale
    rec = json.loads((cap / "prepared" / "scanset.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    assert texel == pytest.approx(dpi / 254.0)
    for k in (1, 2, 3):
        worst = true_error(truth, rec, k)[1]
        assert worst / texel <= 0.25 and rec["registration"][k]["residual_px"] >= 0.5 * worst, (k, worst / texel)
    # the rigid set's grid is the scanner's
    assert rec["quality"]["rigid"]["axis_scale"] == pytest.approx(axis_scale, abs=0.001)
    assert rec["quality"]["rigid"]["axis_skew_deg"] == pytest.approx(skew, abs=0.06)


@pytest.mark.parametrize("lid", [True, False])
def test_turns_found_wrong_are_named_and_without_a_lid_what_to_do(lid):
    """Scan 1 registers as not turned (here: it is scan 0 shifted, past the checks that catch a scan
    taken again): the turns found are said; without a lid the message adds that the material alone may
    not show the turn (a glossy leather filling the scan was found not turned)."""
    import cv2
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.random((120, 120, 3)).astype(np.float32), (0, 0), 2.0)
    lin = [a, np.roll(a, 3, axis=1), np.rot90(a, 2).copy(), np.rot90(a, 1).copy()]
    outline = np.zeros((120, 120), bool) if lid else None
    if lid:
        outline[5:15] = True
    with pytest.raises(BTFValueError) as e:
        lamp_matched.register_series(lin, ["s0", "s90", "s180", "s270"], outline=outline)
    msg = str(e.value)
    assert "s90 0 degrees" in msg and "expected one scan each at 90 and 270" in msg, msg
    assert ("this material alone does not show the turn" in msg) != lid, msg


def test_on_a_carrier_affines_far_from_any_rigid_set_raise_the_residual_and_refuse():
    """The carrier's print fixes each scan well, so free affines that no rigid turn of one sample
    through one scanner fits (``details["rigid"]["applied"]`` False) mean a scan went wrong: its
    residual is at least their distance from that set, and over the carrier's limit it is refused
    with that figure and what to do."""
    rng = np.random.default_rng(3)
    img = ndimage.gaussian_filter(rng.uniform(0, 1, (96, 96, 3)), (1.5, 1.5, 0)).astype(np.float32)
    warped, valid = [img] * 4, [np.ones((96, 96), bool)] * 4
    carrier = np.ones((96, 96), bool)
    carrier[24:72, 24:72] = False
    names = [f"scan_{90 * k}.tif" for k in range(4)]

    def regs(misfit_px):
        rigid = {"applied": False, "misfit_px": {"1": misfit_px, "2": misfit_px / 3, "3": 0.0}}
        return [None] + [Registration((-k) % 4, False, np.eye(2, 3), None, "fiducial", 0.05, 0.99,
                                      {"rigid": rigid}) for k in (1, 2, 3)]

    out = lamp_matched.accept(regs(0.2), warped, valid, names, lamp_matched_residual=False, carrier=carrier)
    for k in (1, 2, 3):
        assert out[k].residual_px >= 0.2 * (1 - 1e-9), (k, out[k].residual_px)
        assert out[k].details["unrigid_floor_px"] == pytest.approx(0.2)
    assert base.MAX_RESIDUAL_PX < 0.9
    with pytest.raises(BTFValueError, match=r"0\.900 px from any one rigid turn.*--max-residual"):
        lamp_matched.accept(regs(0.9), warped, valid, names, lamp_matched_residual=False, carrier=carrier)
    out = lamp_matched.accept(regs(0.9), warped, valid, names, lamp_matched_residual=False, carrier=carrier,
                              max_residual_px=1e6)
    assert min(out[k].residual_px for k in (1, 2, 3)) >= 0.9 * (1 - 1e-9)


def test_without_a_carrier_the_limit_is_a_pixel_or_half_an_output_texel_whichever_is_more():
    """With residuals at least half the true error, half a texel accepts nothing more than a texel
    off at any resolution; one pixel alone is 0.21 texel at 1200 dpi and 0.1 mm, and refused fibres
    filling the scan 0.01-0.02 texel off. The same residual of 1.5 px is refused at 1.18 pixels a
    texel (300 dpi) and accepted at 4.72 (1200 dpi)."""
    assert base.residual_limit_px(1.18) == base.MAX_RESIDUAL_GRADIENT_PX
    assert base.residual_limit_px(4.72) == pytest.approx(2.36)
    rng = np.random.default_rng(4)
    img = ndimage.gaussian_filter(rng.uniform(0, 1, (96, 96, 3)), (1.5, 1.5, 0)).astype(np.float32)
    warped, valid = [img] * 4, [np.ones((96, 96), bool)] * 4
    names = [f"scan_{90 * k}.tif" for k in range(4)]
    regs = [None] + [Registration((-k) % 4, False, np.eye(2, 3), None, "gradient-ecc", 0.05, 0.99, {})
                     for k in (1, 2, 3)]
    floors = {k: 1.5 for k in (1, 2, 3)}  # as the sample's trial sets them
    with pytest.raises(BTFValueError, match=r"lamp-matched residual 1\.500 px \(max 1;"):
        lamp_matched.accept(regs, warped, valid, names, trial_floors_px=floors, px_per_texel=1.18)
    out = lamp_matched.accept(regs, warped, valid, names, trial_floors_px=floors, px_per_texel=4.72)
    assert [out[k].residual_px for k in (1, 2, 3)] == pytest.approx([1.5] * 3)
    # a limit the user gives is the limit
    with pytest.raises(BTFValueError, match=r"max 1\.2;"):
        lamp_matched.accept(regs, warped, valid, names, trial_floors_px=floors, px_per_texel=4.72,
                            max_residual_px=1.2)
