"""The three affines as one rigid sample through one scanner (btf_core/prepare/rigid.py)."""

import dataclasses

import numpy as np
import pytest

from btf_core.prepare.register import Registration
from btf_core.prepare.rigid import _linear, apply_rigid, fit_rigid

ANCHOR = np.array([150.0, 140.0])
CORNERS = [(x, y) for x in (20.0, 280.0) for y in (10.0, 270.0)]


def rigid_set(s=0.004, phis_deg=(-90.3, 179.6, 90.2), seed=0, skew_deg=0.15):
    """Scans 1..3 of one rigid sample: (2, 3) matrices reference pixel -> scan pixel."""
    rng = np.random.default_rng(seed)
    t = np.tan(np.radians(skew_deg))
    return {k: np.hstack([_linear(s, np.radians(p), t), rng.uniform(-300, 300, (2, 1))])
            for k, p in zip((1, 2, 3), phis_deg)}


def worst_px(a, b, corners=CORNERS):
    pts = np.vstack([np.asarray(corners).T, np.ones(len(corners))])
    return float(np.sqrt(np.sum((np.asarray(a) @ pts - np.asarray(b) @ pts) ** 2, axis=0)).max())


def test_a_rigid_set_is_its_own_rigid_form():
    true = rigid_set()
    fit = fit_rigid(true, ANCHOR, CORNERS)
    assert fit.axis_scale == pytest.approx(0.004, abs=1e-9)
    assert fit.axis_skew_deg == pytest.approx(0.15, abs=1e-7)
    assert [fit.rotations_deg[k] for k in (1, 2, 3)] == pytest.approx([-90.3, 179.6, 90.2], abs=1e-7)
    for k in (1, 2, 3):
        np.testing.assert_allclose(fit.matrices[k], true[k], atol=1e-7)
        assert fit.misfit_px[k] < 1e-6


def test_the_rigid_form_takes_out_what_one_scan_s_texture_fit_added():
    """Each affine's linear part off by up to 0.3 % (a shear, a scale in one scan): the rigid form is
    nearer the truth at the worst corner, and keeps each mapping at the anchor."""
    rng = np.random.default_rng(3)
    better = 0
    for trial in range(40):
        true = rigid_set(seed=trial)
        free = {k: m + np.hstack([rng.normal(0, 0.0015, (2, 2)), np.zeros((2, 1))]) for k, m in true.items()}
        fit = fit_rigid(free, ANCHOR, CORNERS)
        for k in (1, 2, 3):
            a = np.append(ANCHOR, 1.0)
            np.testing.assert_allclose(fit.matrices[k] @ a, free[k] @ a, atol=1e-8)
        before = max(worst_px(free[k], true[k]) for k in (1, 2, 3))
        after = max(worst_px(fit.matrices[k], true[k]) for k in (1, 2, 3))
        better += after < before
    assert better >= 36, better


def regs_of(mats, mirrored=False):
    reg = lambda m: Registration(3, mirrored, np.asarray(m), None, "gradient-ecc", 0.2, 0.9)  # noqa: E731
    return [None] + [reg(mats[k]) for k in (1, 2, 3)]


def cover():
    c = np.zeros((300, 300), bool)
    c[10:271, 20:281] = True
    return c


def test_applied_where_it_fits_and_recorded():
    true = rigid_set()
    free = {k: m + np.array([[0.002, -0.001, 0.0], [0.0, 0.001, 0.0]]) for k, m in true.items()}
    out = apply_rigid(regs_of(free), cover(), px_per_texel=1.18)
    rec = out[1].details["rigid"]
    assert rec["applied"] and rec["misfit_texels"] <= 0.5
    assert rec["anchor_px"] == pytest.approx([150.0, 140.0])
    for k in (1, 2, 3):
        assert worst_px(out[k].matrix, true[k]) < worst_px(free[k], true[k])
        np.testing.assert_array_equal(out[k].details["free_matrix"], free[k])
        # the residual is at least the distance between the two estimates
        assert out[k].residual_px == pytest.approx(max(0.2, rec["misfit_px"][str(k)]))


def test_a_sample_that_stretched_keeps_its_own_affines_and_says_why():
    mats = rigid_set()
    mats[2] = mats[2] @ np.diag([1.02, 1.0, 1.0])  # 2 % along x in one scan: no rigid set does that
    out = apply_rigid(regs_of(mats), cover(), px_per_texel=1.18)
    rec = out[3].details["rigid"]
    assert not rec["applied"] and rec["misfit_texels"] > 0.5 and "rigid set" in rec["why_not"]
    for k in (1, 2, 3):
        np.testing.assert_array_equal(out[k].matrix, mats[k])
        assert "free_matrix" not in out[k].details


@pytest.mark.parametrize("why", ["mirror", "flow", "cover"])
def test_mirrors_flows_and_no_cover_are_left_alone(why):
    regs = regs_of(rigid_set(), mirrored=why == "mirror")
    c = cover()
    if why == "flow":
        regs[2] = dataclasses.replace(regs[2], flow=np.zeros((300, 300, 2), np.float32))
    if why == "cover":
        c[:] = False
    out = apply_rigid(regs, c, px_per_texel=1.18)
    for k in (1, 2, 3):
        assert out[k].matrix is regs[k].matrix and not out[k].details["rigid"]["applied"]
