"""Grey-patch detection and the eq. 2 colour fit (btf_core.prepare.colour_fit), on simulated scans."""

import json
import re

import numpy as np
import pytest

from btf_core import BTFValueError
from btf_core.prepare.colour_fit import (
    COLOURCHECKER_2014, PAPER_GREYS, REFERENCES, apply_correction, find_grey_patches, fit_response, lab_lightness,
    lightness, parse_correction)
from btf_core.synth import scanner as sc
from btf_core.synth.scanner import ScannerModel, colorchecker_scan, patch_boxes

DPI = 150  # 59 px patches: small enough for fast scans, large enough for sub-pixel statistics
OTHER = dict(response_offset=(0.03, 0.02, 0.04), response_gain=(1.25, 1.05, 1.12), response_gamma=(2.2, 2.0, 2.4))


def truth_labels(model, shape, **layout):
    """Label image: 1 + patch index inside each true interior box, 0 elsewhere."""
    lab = np.zeros(shape[:2], np.int32)
    for i, (r0, r1, c0, c1) in enumerate(patch_boxes(model, **layout)):
        lab[r0:r1, c0:c1] = i + 1
    return lab


def check_boxes(p, lab):
    """Every found box lies wholly inside one true box, Black ... White in order."""
    got = []
    for r0, r1, c0, c1 in p.boxes:
        ids = np.unique(lab[r0:r1, c0:c1])
        assert len(ids) == 1 and ids[0] > 0, f"box {(r0, r1, c0, c1)} leaves its patch: labels {ids}"
        got.append(int(ids[0]))
    assert got == [1, 2, 3, 4, 5, 6]


def round2(x):
    return np.round(np.asarray(x, float) + 1e-9, 2)  # + 1e-9: -0.00 is 0.00


@pytest.fixture(scope="module")
def paper_scan():
    m = ScannerModel(dpi=DPI)
    return m, colorchecker_scan(m, seed=11)


# -- references ------------------------------------------------------------------------------------


def test_references():
    assert REFERENCES["paper"] == PAPER_GREYS == (0.0310, 0.0911, 0.1954, 0.3720, 0.6090, 0.9476)
    np.testing.assert_allclose(COLOURCHECKER_2014, sc.COLOURCHECKER_2014_GREYS, atol=5e-5)
    colour = pytest.importorskip("colour")
    cc = colour.CCS_COLOURCHECKERS["ColorChecker24 - After November 2014"]
    y = [v[2] for v in list(cc.data.values())[18:24]][::-1]  # patches 19..24 are White..Black
    np.testing.assert_allclose(COLOURCHECKER_2014, y, rtol=0, atol=1e-12)


# -- finding the patches ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_find_patches_any_orientation(paper_scan, k):
    m, r = paper_scan
    lab = np.rot90(truth_labels(m, r.image.shape), k)
    p = find_grey_patches(np.rot90(r.image, k))
    check_boxes(p, lab)
    assert p.axis == ("horizontal" if k % 2 == 0 else "vertical")
    assert p.order == "dark to light" and p.means.shape == (6, 3) and p.stds.shape == (6, 3)
    # Black sits on a card of nearly its albedo (3.0 vs 3.1 %): no visible edge, placed from the spacing.
    assert p.inferred == (True, False, False, False, False, False)
    assert np.all(np.diff(p.means, axis=0) > 0)
    json.dumps(p.to_json())


@pytest.mark.parametrize("card", [0.0, 0.5, 0.94, 1.0])
def test_find_patches_card_brightness(card):
    m = ScannerModel(dpi=DPI)
    r = colorchecker_scan(m, seed=2, card_albedo=card)
    check_boxes(find_grey_patches(r.image), truth_labels(m, r.image.shape))


def test_find_patches_integer_image(paper_scan, tmp_path):
    m, r = paper_scan
    u16 = np.round(r.image * 65535).astype(np.uint16)
    p16 = find_grey_patches(u16, source="cc.tif")
    np.testing.assert_allclose(p16.means, find_grey_patches(r.image).means, atol=1e-6)
    assert p16.source == "cc.tif"


@pytest.mark.parametrize("case", ["five light", "five dark", "seven", "flat", "noise", "shuffled"])
def test_find_patches_errors(case):
    m = ScannerModel(dpi=DPI)
    refl = {"five light": PAPER_GREYS[1:], "five dark": PAPER_GREYS[:5], "seven": PAPER_GREYS + (0.99,),
            "shuffled": (0.0310, 0.3720, 0.1954, 0.0911, 0.6090, 0.9476)}.get(case)
    if refl is not None:
        img = colorchecker_scan(m, seed=1, reflectances=refl).image
    elif case == "flat":
        img = np.full((120, 400, 3), 0.4, np.float32)
    else:
        img = np.random.default_rng(0).random((120, 400, 3))
    expect = {"five light": "found 5", "five dark": "found 5", "seven": "found 7", "flat": "flat",
              "noise": "noise", "shuffled": "monotonic"}[case]
    with pytest.raises(BTFValueError, match=expect) as e:
        find_grey_patches(img, source="chart.tif")
    assert "chart.tif" in str(e.value)


@pytest.fixture(scope="module")
def framed_scans():
    m = ScannerModel(dpi=DPI)
    return m, {crop: colorchecker_scan(m, seed=13, crop=crop) for crop in ("tight", "card", "chart")}


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True], ids=["dark-to-light", "light-to-dark"])
@pytest.mark.parametrize("crop", ["tight", "card", "chart"])
def test_any_framing_recovers_paper_response(framed_scans, crop, flip, k):
    # Users crop to the patches, keep the card, or scan the whole chart; any side may be up.
    m, scans = framed_scans
    r = scans[crop]
    lab = truth_labels(m, r.image.shape, crop=crop)
    img = r.image[:, ::-1] if flip else r.image
    lab = lab[:, ::-1] if flip else lab
    p = find_grey_patches(np.rot90(img, k))
    check_boxes(p, np.rot90(lab, k))
    assert p.axis == ("horizontal" if k % 2 == 0 else "vertical")
    f = fit_response(p.means)
    for got, want in ((f.offset, m.response_offset), (f.gain, m.response_gain), (f.gamma, m.response_gamma)):
        np.testing.assert_array_equal(round2(got), want)
    assert f.max_dL < 0.5


def test_framings_as_generated():
    m = ScannerModel(dpi=100)
    tight = colorchecker_scan(m, seed=0, crop="tight")
    # Tight: nothing but the patches and the card between them; the end patches touch the border.
    assert np.all(tight.labels == sc.LABEL_MATERIAL)
    (r0, r1, c0, _), (*_, c1) = tight.extra["patches"][0]["box"], tight.extra["patches"][5]["box"]
    h, w = tight.image.shape[:2]
    assert c0 - 0 == w - c1 == r0 == h - r1  # the boxes' inset, the same from every border
    chart = colorchecker_scan(m, seed=0, crop="chart")
    assert chart.extra["chart"]["rows"] == 4 and chart.extra["chart"]["grey_row"] == 3
    other = np.array(chart.extra["chart"]["other_rows_linear_rgb"])
    assert other.shape == (3, 6, 3) and np.all(np.ptp(other, axis=2) > 0.05)  # coloured, not grey
    with pytest.raises(BTFValueError, match="expected one of tight, card, chart"):
        colorchecker_scan(m, seed=0, crop="loose")


def test_failure_says_what_was_seen(tmp_path):
    # Bands only: flat regions, none of them square.
    img = np.full((120, 400, 3), 0.1, np.float32)
    img[20:40, 10:390] = 0.6
    img[70:100, 10:390] = 0.3
    img += np.random.default_rng(0).normal(0, 0.002, img.shape).astype(np.float32)
    with pytest.raises(BTFValueError, match="no uniform square patches found") as e:
        find_grey_patches(img, source="cc.tif", debug_dir=tmp_path / "dbg")
    msg = str(e.value)
    assert "3 flat regions" in msg and "expected 6 grey patches" in msg
    assert re.search(r"3 elongated \(400x120, \d+x\d+, \d+x\d+ px\)", msg), msg
    out = tmp_path / "dbg" / "cc_candidates.png"
    assert str(out) in msg
    from btf_core.imageio import read_image
    pic, _ = read_image(out)
    assert pic.shape == (120, 400, 3)
    # Too few patches: the squares seen are listed with their sizes, and drawn.
    r = colorchecker_scan(ScannerModel(dpi=DPI), seed=1, reflectances=PAPER_GREYS[1:], crop="tight")
    with pytest.raises(BTFValueError, match=r"found 5 grey patches .*seen: .* 5 square \(\d+x\d+") as e:
        find_grey_patches(r.image, debug_dir=tmp_path)
    assert (tmp_path / "colorchecker_candidates.png").exists()


def test_synth_colorchecker_crop_option():
    from btf_core.cli import build_parser
    from btf_core.synth.generate import SynthOptions
    parse = build_parser().parse_args
    assert parse(["synth", "leather", "-o", "x"]).colorchecker_crop == "card"
    assert parse(["synth", "leather", "-o", "x", "--colorchecker-crop", "chart"]).colorchecker_crop == "chart"
    with pytest.raises(SystemExit):
        parse(["synth", "leather", "-o", "x", "--colorchecker-crop", "loose"])
    with pytest.raises(BTFValueError, match="colorchecker_crop 'loose'"):
        SynthOptions(colorchecker_crop="loose").validate()


def test_five_patches_on_a_big_card():
    # Wide card around the row: the plain card beyond the last patch must not pass for a patch.
    r = colorchecker_scan(ScannerModel(dpi=DPI), seed=1, reflectances=PAPER_GREYS[1:], gap_mm=12.0)
    with pytest.raises(BTFValueError, match="found 5"):
        find_grey_patches(r.image)


# -- the fit ---------------------------------------------------------------------------------------


def test_fit_recovers_paper_response(paper_scan):
    m, r = paper_scan
    f = fit_response(find_grey_patches(r.image).means)
    assert f.reference == "paper"
    np.testing.assert_array_equal(round2(f.offset), m.response_offset)
    np.testing.assert_array_equal(round2(f.gain), m.response_gain)
    np.testing.assert_array_equal(round2(f.gamma), m.response_gamma)
    assert f.max_dL < 0.5 and np.all(np.abs(f.residual_dL) < 0.5) and f.warning is None
    assert f.residual_dL.shape == (6,) and f.residual_dL_rgb.shape == (6, 3)
    d = json.loads(json.dumps(f.to_json()))
    assert d["reference"] == "paper" and len(d["gamma"]) == 3


@pytest.mark.parametrize("space", ["log", "lightness"])
def test_fit_recovers_other_response_rotated(space):
    m = ScannerModel(dpi=DPI, **OTHER)
    r = colorchecker_scan(m, seed=5)
    f = fit_response(find_grey_patches(np.rot90(r.image, 3)).means, space=space)
    for got, want in ((f.offset, m.response_offset), (f.gain, m.response_gain), (f.gamma, m.response_gamma)):
        np.testing.assert_array_equal(round2(got), want)
    assert f.max_dL < 0.5


def test_fit_colour_science_reference():
    m = ScannerModel(dpi=DPI)
    r = colorchecker_scan(m, seed=7, reflectances=COLOURCHECKER_2014)
    means = find_grey_patches(r.image).means
    f = fit_response(means, reference_name="colour-science-2014")
    assert f.reference == "colour-science-2014"
    np.testing.assert_array_equal(round2(f.gamma), m.response_gamma)
    np.testing.assert_array_equal(round2(f.gain), m.response_gain)
    np.testing.assert_array_equal(round2(f.offset), m.response_offset)
    assert f.max_dL < 0.5
    # The reference is recognised from its values, and a mismatch between name and values is refused.
    assert fit_response(means, COLOURCHECKER_2014).reference == "colour-science-2014"
    assert fit_response(means, np.array(PAPER_GREYS) * 0.99).reference == "custom"
    with pytest.raises(BTFValueError, match="not its values"):
        fit_response(means, PAPER_GREYS, "colour-science-2014")
    with pytest.raises(BTFValueError, match="expected one of"):
        fit_response(means, reference_name="munsell")


def test_fit_warns_on_wrong_reference():
    # Patches of a different chart fitted to the paper's values: the fit cannot follow them.
    v = np.repeat(np.array(PAPER_GREYS)[:, None], 3, axis=1)
    v[[1, 3]] *= 1.6  # bent out of any eq. 2 curve
    raw = v ** (1 / 2.0) / 1.1 + 0.01
    f = fit_response(raw)
    assert f.max_dL > 2 and "L*" in f.warning
    with pytest.raises(BTFValueError, match="means of shape"):
        fit_response(np.ones((6, 2)))


def test_apply_correction_inverts_scanner(paper_scan):
    m, r = paper_scan
    f = fit_response(find_grey_patches(r.image).means)
    lin = apply_correction(r.image, f.offset, f.gain, f.gamma)
    assert lin.dtype == np.float32 and lin.shape == r.image.shape and lin.min() >= 0
    for (r0, r1, c0, c1), rho in zip(patch_boxes(m), PAPER_GREYS):
        np.testing.assert_allclose(lin[r0:r1, c0:c1].mean(axis=(0, 1)), rho, rtol=0.01, atol=5e-4)
    raw = np.random.default_rng(1).random((50, 3))
    np.testing.assert_allclose(apply_correction(raw, m.response_offset, m.response_gain, m.response_gamma),
                               sc.correct_response(raw, m), rtol=1e-12)
    assert apply_correction(np.zeros((2, 3)), 0.01, 1.0, 2.0).tolist() == [[0.0] * 3] * 2
    with pytest.raises(BTFValueError):
        apply_correction(raw, 0.0, -1.0, 2.0)


def test_parse_correction():
    o, m, g = parse_correction("0.01,0.01,0:1.18,1.14,1.10:1.71,1.83,1.89")
    assert o.tolist() == [0.01, 0.01, 0.0] and m.tolist() == [1.18, 1.14, 1.10] and g.tolist() == [1.71, 1.83, 1.89]
    o, m, g = parse_correction(" 0.02, 1.1 ,2.2 ")
    assert o.tolist() == [0.02] * 3 and m.tolist() == [1.1] * 3 and g.tolist() == [2.2] * 3
    for bad, msg in (("", "empty"), ("1,2", "2 values"), ("0,1,x", "'x' is not a number"), ("0,1,nan", "not finite"),
                     ("0,0:1,1,1:2,2,2", "2 offset values"), ("0:1", "2 ':'-separated"), ("0,0,2", "m > 0"),
                     ("0,1,-2", "gamma > 0")):
        with pytest.raises(BTFValueError, match=msg) as e:
            parse_correction(bad)
        assert repr(bad) in str(e.value)


# -- lightness -------------------------------------------------------------------------------------


def test_lab_lightness_research_values():
    for y, want in ((0.1912, 50.827), (0.0311, 20.479), (0.90, 95.997)):
        assert round(float(lab_lightness([y, y, y])), 3) == want
    assert lightness(1.0) == pytest.approx(100.0) and lightness(0.0) == 0.0
    # Continuous at CIE's break point.
    e = 216 / 24389
    assert abs(float(lightness(e * (1 + 1e-9))) - float(lightness(e * (1 - 1e-9)))) < 1e-6


def test_lab_lightness_matches_colour_science():
    colour = pytest.importorskip("colour")
    rng = np.random.default_rng(3)
    rgb = np.concatenate([rng.random((200, 3)), np.repeat(rng.random((50, 1)) * 0.02, 3, axis=1)])
    ref = colour.XYZ_to_Lab(colour.RGB_to_XYZ(rgb, "sRGB", apply_cctf_decoding=False))[:, 0]
    np.testing.assert_allclose(lab_lightness(rgb), ref, atol=1e-6)
    assert lab_lightness(rgb.reshape(10, 25, 3)).shape == (10, 25)
