"""btf prepare on btf synth scans with known transforms: registration, colour, lamp azimuths, errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from btf_core import BTFError
from btf_core.imageio import write_image
from btf_core.prepare.pipeline import lamp_azimuth_in_reference, largest_rectangle, read_scanset
from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize

BTF = str(Path(sys.executable).with_name("btf"))
# 20 mm of material at a 0.2 mm pitch, scanned at 254 dpi: two scan pixels per texel.
OPTS = dict(size=(100, 100), sample_size=(24, 24), pitch_mm=0.2, sampling="small0", k=(4, 2, 2), dpi=254.0,
            supersample=1, lamp_samples=3)


def run(*args, check=True):
    p = subprocess.run([BTF, *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and p.returncode:
        raise AssertionError(f"btf {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


@pytest.fixture(scope="module", params=["fiducial", "plain"])
def prepared(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param)
    synthesize("leather", d / "synth", SynthOptions(**OPTS, fiducial=request.param == "fiducial", seed=5),
               log=lambda *a: None)
    s = d / "synth"
    run("prepare", *(s / n for n in SCAN_NAMES), "--btf", s / "sample.btf", "--colorchecker", s / "colorchecker.tif",
        "-o", d / "prepared", "--debug-dir", d / "debug")
    return request.param, s, d / "prepared"


def test_debug_dir_marks_the_colorchecker_candidates(prepared):
    from btf_core.imageio import read_image
    _, _, out = prepared
    pngs = sorted((out.parent / "debug").glob("*_candidates.png"))
    assert len(pngs) == 1
    img, _ = read_image(pngs[0])
    assert img.shape[0] > 20 and img.shape[2] >= 3 and float(img.std()) > 0


def _true_mapping_error(truth, record, k):
    """RMS distance (px) between where our registration and the truth put material points of scan k."""
    T0 = np.asarray(truth["scans"][0]["transform"])
    Tk = np.asarray(truth["scans"][k]["transform"])
    M = np.asarray(record["registration"][k]["matrix"])
    u, v = np.meshgrid(np.linspace(3, 17, 8), np.linspace(3, 17, 8))
    pts = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    ref_px = (T0 @ pts)[:2]
    ours = M @ np.vstack([ref_px, np.ones(ref_px.shape[1])])
    true = (Tk @ pts)[:2]
    return float(np.sqrt(np.mean(np.sum((ours - true) ** 2, axis=0))))


def test_registration_matches_the_true_transforms(prepared):
    kind, synth, out = prepared
    truth = json.loads((synth / "truth.json").read_text())
    rec = json.loads((out / "scanset.json").read_text())
    limit = 0.1 if kind == "fiducial" else 0.5
    for k in (1, 2, 3):
        err = _true_mapping_error(truth, rec, k)
        assert err < limit, (kind, k, err, rec["registration"][k])
        assert rec["registration"][k]["rotation_k"] == (4 - k) % 4  # np.rot90 by -k undoes k clockwise turns
    # The residuals also as shares of an output texel (0.2 mm at 254 dpi: 2 scan pixels).
    q = rec["quality"]
    assert q["source_px_per_texel"] == pytest.approx(0.2 * truth["scans"][0]["dpi"] / 25.4)
    assert q["worst_residual_texels"] == pytest.approx(
        max(rec["registration"][k]["residual_px"] for k in (1, 2, 3)) / q["source_px_per_texel"])


def _warped_mapping_error(truth, record, k, *, flow=True):
    """As _true_mapping_error, with the truth's warp and (``flow``) the estimated flow from scanset.json."""
    from btf_core.prepare.register import flow_at
    from btf_core.synth.scanner import WarpField

    def to_pixel(scan, u, v):
        du, dv = WarpField.from_json(scan["warp"]).displacement(u, v)
        return (np.asarray(scan["transform"]) @ np.stack([u + du, v + dv, np.ones_like(u)]))[:2]

    u, v = np.meshgrid(np.linspace(3, 17, 8), np.linspace(3, 17, 8))
    u, v = u.ravel(), v.ravel()
    ref_px = to_pixel(truth["scans"][0], u, v)
    reg = record["registration"][k]
    q = ref_px + (flow_at(reg, ref_px[0], ref_px[1]).T if flow else 0.0)
    ours = np.asarray(reg["matrix"]) @ np.vstack([q, np.ones(q.shape[1])])
    return float(np.sqrt(np.mean(np.sum((ours - to_pixel(truth["scans"][k], u, v)) ** 2, axis=0))))


def test_nonrigid_leather_follows_the_warp(tmp_path):
    # Leather's chromaticity moves with the lamp; prepare --nonrigid finds that from the three
    # turned scans and removes it, and the flows stored in scanset.json follow the warp.
    synthesize("leather", tmp_path / "synth", SynthOptions(**OPTS, warp=True, seed=5), log=lambda *a: None)
    s = tmp_path / "synth"
    run("prepare", *(s / n for n in SCAN_NAMES), "--btf", s / "sample.btf", "--colorchecker", s / "colorchecker.tif",
        "--nonrigid", "-o", tmp_path / "prepared")
    truth = json.loads((s / "truth.json").read_text())
    rec = json.loads((tmp_path / "prepared" / "scanset.json").read_text())
    assert rec["quality"]["nonrigid"]["accepted"], rec["quality"]["nonrigid"]
    errs = [_warped_mapping_error(truth, rec, k) for k in (1, 2, 3)]
    affine = [_warped_mapping_error(truth, rec, k, flow=False) for k in (1, 2, 3)]
    for k in (1, 2, 3):
        assert rec["registration"][k]["method"].endswith("+flow")
    # These scans are point-sampled (supersample 1), which costs the flow precision: measured
    # 0.33-0.70 px here against 0.8-1.4 px for the affine alone (0.14-0.41 px on the anti-aliased
    # scans of test_register.py).
    assert max(errs) < 0.8, (errs, affine)
    assert np.mean(errs) < 0.6 * np.mean(affine), (errs, affine)


def test_nonrigid_wood_is_an_error_not_a_guess(tmp_path):
    # Along wood's grain neither the flow nor the residual sees anything: a 1200 dpi wood was
    # accepted 3.6-4.2 px off. --nonrigid on it is an error that says why and what to do instead.
    synthesize("wood", tmp_path / "synth", SynthOptions(**OPTS, warp=True, seed=0), log=lambda *a: None)
    s = tmp_path / "synth"
    p = run("prepare", *(s / n for n in SCAN_NAMES), "--btf", s / "sample.btf", "--nonrigid", "-o",
            tmp_path / "prepared", check=False)
    assert p.returncode != 0
    assert "one direction only" in p.stderr and "without --nonrigid" in p.stderr, p.stderr
    assert "scan_90.tif" in p.stderr or "scan_180.tif" in p.stderr or "scan_270.tif" in p.stderr, p.stderr
    assert not (tmp_path / "prepared").exists()


def test_fibre_is_not_a_printed_carrier(tmp_path, monkeypatch):
    # Dark and light neutral fibres look like a black-and-white print to the window statistics
    # (this sample was registered "on its carrier", 1.2 px off); the print's edges, unlike the
    # fibres', lie along two perpendicular directions.
    from btf_core.prepare import register as reg_mod
    from btf_core.synth.scanner import read_scan_tiff
    synthesize("fibre", tmp_path / "synth", SynthOptions(**OPTS, warp=True, seed=0), log=lambda *a: None)
    images = [read_scan_tiff(tmp_path / "synth" / n)[0] for n in SCAN_NAMES]
    assert all(reg_mod.detect_fiducial(im) is None for im in images)
    monkeypatch.setattr(reg_mod.fiducial, "_FIDUCIAL_MIN_AXIALITY", 0.0)  # read in fiducial.py
    assert any(reg_mod.detect_fiducial(im) is not None for im in images)


def test_colour_fit_recovers_the_scanner_response(prepared):
    _, synth, out = prepared
    truth = json.loads((synth / "truth.json").read_text())
    c = json.loads((out / "scanset.json").read_text())["colour"]
    assert c["method"] == "colorchecker" and c["reference"] == "paper"
    for key, true_key in (("offset", "response_offset"), ("gain", "response_gain"), ("gamma", "response_gamma")):
        np.testing.assert_allclose(c[key], truth["scanner"][true_key], atol=0.005)


def test_lamp_azimuths_match_the_truth(prepared):
    _, synth, out = prepared
    truth = json.loads((synth / "truth.json").read_text())
    ss = read_scanset(out)
    true = [s["lamp_azimuth_deg_material"] for s in truth["scans"]]
    for k in range(4):
        # the common frame is scan 0's, which is the material frame turned by scan 0's small misregistration
        d = (ss.lamp_azimuths_deg[k] - ss.lamp_azimuths_deg[0]) - (true[k] - true[0])
        assert abs((d + 180) % 360 - 180) < 0.5, (k, ss.lamp_azimuths_deg, true)


def test_prepared_images_are_aligned_material_at_the_btf_pitch(prepared):
    _, synth, out = prepared
    ss = read_scanset(out)
    h, w = ss.shape
    assert ss.pitch_mm == pytest.approx(0.2)
    assert 80 <= w <= 100 and 80 <= h <= 100  # the 20 mm sample, without lid or carrier
    # aligned: opposite lamps sum to the same shading, so I0 + I180 matches I90 + I270 texel for
    # texel, and stops matching when shifted by two texels
    L = [im.mean(axis=2) for im in ss.images]
    a, b = L[0] + L[2], L[1] + L[3]
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.75
    assert np.corrcoef(a[:, 2:].ravel(), b[:, :-2].ravel())[0, 1] < 0.5
    assert all(float(im.min()) >= 0.0 for im in ss.images)
    q = ss.record["quality"]["photometric_consistency"]
    assert q["median"] < 0.2


def test_geometry_helpers():
    m = np.zeros((10, 12), bool)
    m[2:7, 3:11] = True
    m[4, 5] = False
    assert largest_rectangle(m) == (6, 2, 5, 5)
    # reference (x, y) -> scan (y, 99 - x): the scan's up direction (0, -1) is the reference's +x,
    # so a lamp at the top of that scan (90) lies at azimuth 0 in the reference frame
    rot = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 99.0]])
    assert lamp_azimuth_in_reference(90.0, rot) == pytest.approx(0.0, abs=1e-9)
    rot = np.array([[0.0, -1.0, 99.0], [1.0, 0.0, 0.0]])  # the other turn: up is the reference's -x
    assert abs(lamp_azimuth_in_reference(90.0, rot)) == pytest.approx(180.0)
    assert lamp_azimuth_in_reference(30.0, np.array([[1.0, 0, 5], [0, 1.0, 7]])) == pytest.approx(30.0)


def test_bad_input_is_a_clear_error(prepared, tmp_path):
    _, synth, _ = prepared
    scans = [synth / n for n in SCAN_NAMES]
    r = run("prepare", *scans[:3], "--btf", synth / "sample.btf", "-o", tmp_path / "x", check=False)
    assert r.returncode == 2 and "3 scans given" in r.stderr and "expected four" in r.stderr
    r = run("prepare", *scans, "--btf", synth / "sample.btf", "--colorchecker", scans[0], "-o", tmp_path / "x",
            check=False)
    assert r.returncode == 2 and "scan_0.tif" in r.stderr
    nodpi = tmp_path / "nodpi.png"
    from btf_core.synth.scanner import read_scan_tiff
    img, _ = read_scan_tiff(scans[1])
    write_image(nodpi, img)
    r = run("prepare", scans[0], nodpi, scans[2], scans[3], "--btf", synth / "sample.btf", "-o", tmp_path / "x",
            check=False)
    assert r.returncode == 2 and "nodpi.png" in r.stderr and "--dpi" in r.stderr
    small = tmp_path / "small.tif"
    from btf_core.synth.scanner import write_scan_tiff
    write_scan_tiff(small, img[: img.shape[0] // 2], dpi=254.0)
    r = run("prepare", scans[0], small, scans[2], scans[3], "--btf", synth / "sample.btf", "-o", tmp_path / "x",
            check=False)
    assert r.returncode == 2 and "small.tif" in r.stderr
    noise = tmp_path / "noise.tif"
    write_scan_tiff(noise, np.random.default_rng(0).random(img.shape), dpi=254.0)
    r = run("prepare", scans[0], scans[1], noise, scans[3], "--btf", synth / "sample.btf", "-o", tmp_path / "x",
            check=False)
    assert r.returncode == 2 and "noise.tif" in r.stderr and "registration" in r.stderr
    r = run("prepare", *scans, "--btf", synth / "sample.btf", "--nonrigid", "--flow-spacing", "-2", "-o",
            tmp_path / "x", check=False)
    assert r.returncode == 2 and "flow spacing -2" in r.stderr and "millimetres" in r.stderr
    assert not (tmp_path / "x").exists()


def test_cancel_while_registering_writes_nothing(prepared, tmp_path):
    # The three registrations run side by side; a cancel reaches all of them through their own
    # polls and prepare raises before anything is written.
    from btf_core import workflow
    from btf_core.errors import BTFCancelled
    _, synth, _ = prepared
    calls, logged = [], []

    def cancel():
        calls.append(1)
        return any(m.startswith("registering") for m in logged) and len(calls) > 3

    with pytest.raises(BTFCancelled):
        workflow.prepare([synth / n for n in SCAN_NAMES], synth / "sample.btf", tmp_path / "out",
                         colorchecker=synth / "colorchecker.tif", cancel=cancel, log=logged.append)
    assert not (tmp_path / "out").exists()
    assert not any("resampling" in m for m in logged)


# ---- small captures (issue 20, sections 2 and 4) ---------------------------------------------
# 12.8 mm of material at 300 dpi: the size at which the opposite lamp's correlation fell to 0.50.
SMALL = dict(size=(128, 128), sample_size=(32, 32), pitch_mm=0.1, sampling="small0", k=(4, 2, 2), dpi=300.0,
             supersample=1, lamp_samples=3)


def _prepare_folder(folder, **kw):
    from btf_core.prepare.pipeline import prepare_scans
    from btf_core.synth.scanner import read_scan_tiff
    scans = [read_scan_tiff(folder / n) for n in SCAN_NAMES]
    pitch = json.loads((folder / "truth.json").read_text())["pitch_mm"]
    return prepare_scans([s[0] for s in scans], [s[1] for s in scans], pitch,
                         colorchecker=read_scan_tiff(folder / "colorchecker.tif")[0], **kw)


@pytest.fixture(scope="session")
def small_captures(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    for fam in ("leather", "wallpaper", "wood", "cloth", "fibre"):
        synthesize(fam, d / fam, SynthOptions(**SMALL, seed=0), log=lambda *a: None)
    return d


@pytest.mark.parametrize("family", ["leather", "wallpaper", "wood", "cloth", "fibre"])
def test_small_capture_of_every_family_prepares(small_captures, family):
    s = _prepare_folder(small_captures / family)
    regs = s.record["registration"][1:]
    assert all(r["residual_px"] < 1.0 for r in regs), regs
    truth = json.loads((small_captures / family / "truth.json").read_text())
    for k in (1, 2, 3):
        assert _true_mapping_error(truth, s.record, k) < 1.0, (family, k)
    assert s.record["crop_px"]["coverage"]["lid_visible"]


def test_small_capture_refuses_another_sample_and_a_wrong_shift(small_captures, tmp_path):
    import cv2
    from btf_core.prepare import register as R
    from btf_core.synth.scanner import read_scan_tiff
    ref = read_scan_tiff(small_captures / "leather" / SCAN_NAMES[0])[0]
    # Another sample of the same family: the hardest case for a correlation figure.
    synthesize("leather", tmp_path / "b", SynthOptions(**SMALL, seed=7), log=lambda *a: None)
    for path in (tmp_path / "b" / SCAN_NAMES[2], small_captures / "wood" / SCAN_NAMES[2]):
        with pytest.raises(BTFError, match="do not match"):
            R.register(ref, read_scan_tiff(path)[0])
    # The right sample, registered and then forced 8 px (about 7 texels) off.
    img = read_scan_tiff(small_captures / "leather" / SCAN_NAMES[2])[0]
    reg = R.register(ref, img)
    w, v = R.warp(img, reg, ref.shape[:2], interpolation="linear")
    m = np.float32([[1, 0, 8], [0, 1, 0]])
    w = cv2.warpAffine(w, m, w.shape[1::-1])
    v = cv2.warpAffine(v.astype(np.uint8), m, w.shape[1::-1]).astype(bool) & v
    r, _, null = R._match_correlation(R._grey(ref), R._grey(w), v, with_null=True)
    assert not R.correlation_accepted(r, null), (r, null)


def test_material_filling_the_scan_keeps_the_common_coverage(tmp_path):
    o = SynthOptions(**dict(SMALL, pitch_mm=0.2, dpi=254.0), fill=True, seed=3)
    synthesize("wallpaper", tmp_path / "f", o, log=lambda *a: None)
    lines = []
    s = _prepare_folder(tmp_path / "f", log=lines.append)
    cov = s.record["crop_px"]["coverage"]
    assert not cov["lid_visible"] and cov["kept_fraction"] >= 0.95, cov
    assert any(line.startswith("crop:") and "no lid visible" in line for line in lines), lines


def test_fill_refuses_a_fiducial():
    with pytest.raises(BTFError, match="fill and fiducial"):
        SynthOptions(fill=True, fiducial=True).validate()
