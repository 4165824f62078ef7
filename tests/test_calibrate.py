"""Calibration on the overlap: a known colour transform per image is recovered, the known blur of
the scans is found, descriptors of identical images calibrate to the identity, and on the synthetic
scans the chosen models beat the paper's mean ratio on held-out texels."""

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.extrapolate import descriptors as desc
from btf_core.extrapolate.calibrate import (blur, calibrate, fit_blur, fit_colour, fit_descriptors,
                                            overlap_scans)
from btf_core.extrapolate.locate import locate_sample
from btf_core.extrapolate.matching import btf_images, matching_lights
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset


@pytest.fixture(scope="module")
def parts(capture):
    btf, ss = read(capture / "sample.btf"), read_scanset(capture / "prepared")
    match = matching_lights(btf, ss.lamp_azimuths_deg)
    return btf, ss, match, btf_images(btf, match)


def _transforms(seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(4):  # scanner colour = A dome colour + b: a different colour matrix per image
        A = np.eye(3) * rng.uniform(0.6, 1.6, 3) + rng.uniform(-0.15, 0.15, (3, 3))
        out.append((A, rng.uniform(-0.02, 0.05, 3)))
    return out


def test_a_known_colour_transform_per_image_is_recovered(parts):
    _, _, _, B0 = parts
    rng = np.random.default_rng(3)
    # the material's colours span little of RGB (a 3 x 3 matrix is then ill-determined): tint them
    B = [(b * (0.5 + rng.random(b.shape))).astype(np.float32) for b in B0]
    tr = _transforms()
    S = [(b @ A.T + o + 1e-4 * rng.standard_normal(b.shape)).astype(np.float32) for b, (A, o) in zip(B, tr)]
    cal = fit_colour(B, S)
    assert cal.model == "matrix"
    models = cal.residuals["models"]
    assert models["matrix"]["held_out_rmse"] < 2e-4
    assert models["paper"]["held_out_rmse"] > 20 * models["matrix"]["held_out_rmse"]
    for k, (A, o) in enumerate(tr):  # the fit is the inverse map: dome = inv(A) (scan - o)
        Ai = np.linalg.inv(A)
        coef = np.array([c[:3] for c in cal.coefficients[k]])
        off = np.array([c[3] for c in cal.coefficients[k]])
        np.testing.assert_allclose(coef, Ai, atol=5e-3)
        np.testing.assert_allclose(off, -Ai @ o, atol=2e-3)
        np.testing.assert_allclose(cal.apply(k, S[k]), B[k], atol=1e-3)


def test_per_channel_affine_is_recovered_and_held_out_error_is_honest(parts):
    _, _, _, B = parts
    g, o = np.array([1.4, 0.8, 1.1]), np.array([0.01, -0.005, 0.02])
    S = [(b * g + o).astype(np.float32) for b in B]
    cal = fit_colour(B, S, models=("paper", "gain", "affine"))
    assert cal.model == "affine"
    for k in range(4):
        np.testing.assert_allclose([c[0] for c in cal.coefficients[k]], 1 / g, rtol=1e-4)
        np.testing.assert_allclose([c[1] for c in cal.coefficients[k]], -o / g, atol=1e-5)
    m = cal.residuals["models"]
    assert m["gain"]["held_out_rmse"] >= m["gain"]["fit_rmse"] - 1e-12  # held out can never beat the fit here


def test_the_blur_of_the_scans_is_found(parts):
    _, _, _, B = parts
    S = [(b * 0.7) for b in blur(B, 0.7)]
    sigma, rec = fit_blur(B, S, np.ones(B[0].shape[:2], bool))
    assert sigma == pytest.approx(0.7)
    res = rec["held_out_relative_residual_by_sigma"]
    assert res["0.7"] < 0.01 < res["0"]


def test_descriptors_of_the_same_images_calibrate_to_the_identity(parts):
    btf, ss, match, B = parts
    valid = np.ones(B[0].shape[:2], bool)
    d = fit_descriptors(B, B, valid, "difference", match.directions, match.directions)
    assert d.model in ("affine", "standardise")
    assert d.residuals["held_out_rmse_in_sample_std"]["affine"] < 1e-6
    raw = desc.raw_surface(B, "difference")
    if d.model == "affine":
        np.testing.assert_allclose(d.apply(raw), raw, atol=1e-6)


def test_on_the_synthetic_scans(parts):
    btf, ss, match, B = parts
    loc = locate_sample(B, ss)
    S, valid = overlap_scans(ss, loc)
    assert valid.mean() > 0.9 and S[0].shape == B[0].shape
    cal = calibrate(B, ss, loc, match.directions, desc.light_vectors(ss.lamp_azimuths_deg, ss.lamp_angle_deg))
    m = cal.colour.residuals["models"]
    assert m[cal.colour.model]["held_out_rmse"] <= m["paper"]["held_out_rmse"]
    assert 0 < cal.blur_sigma <= 1.25  # the scanner blurs more than the dome
    for kind, d in cal.descriptors.items():
        r = d.residuals["held_out_rmse_in_sample_std"]
        assert r[d.model] == min(r.values()) and r[d.model] < 1.0  # better than no relation (1.41)
    rec = cal.to_json()
    assert rec["colour"]["model"] == cal.colour.model and rec["location"]["found"]


def test_bad_input(parts):
    _, ss, _, B = parts
    with pytest.raises(BTFValueError, match="expected four"):
        fit_colour(B[:3], B)
    with pytest.raises(BTFValueError, match="at least 64"):
        fit_colour(B, B, np.zeros(B[0].shape[:2], bool))
    with pytest.raises(BTFValueError, match="colour model 'cubic'"):
        fit_colour(B, B, models=("cubic",))
    from btf_core.extrapolate.locate import Location
    with pytest.raises(BTFValueError, match="not found"):
        overlap_scans(ss, Location(False, None, 0.1, 0.1, 0.0, [0.1] * 4, (48, 48)))
