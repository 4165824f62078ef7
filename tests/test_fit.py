"""btf fit: the Principled forward model, the per-texel fit, texture sets, the command."""

import json
import re
import shutil
from os import path as osp

import numpy as np
import pytest

from btf_core.errors import BTFCancelled, BTFFormatError, BTFValueError
from btf_core.fit import principled as pm
from btf_core.fit.fit import (FitOptions, ambient_occlusion, decode_block, fit_btf, integrate_normals,
                              texel_plan)
from btf_core.fit.textureset import diagnostic_files, map_files, read_texture_set, write_texture_set
from btf_core.model import CompressedBTF, Factor
from btf_core.sampling import small_sampling


def hemisphere(n=48):
    """Midpoint quadrature of the hemisphere: directions (n*4n, 3) and solid angles."""
    mu = (np.arange(n) + 0.5) / n  # uniform in cos theta: d omega = d mu d phi
    phi = (np.arange(4 * n) + 0.5) / (4 * n) * 2 * np.pi
    M, P = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - M ** 2)
    d = np.stack([s * np.cos(P), s * np.sin(P), M], -1).reshape(-1, 3)
    return d, np.full(d.shape[0], (1.0 / n) * (2 * np.pi / (4 * n)))


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---- forward model -----------------------------------------------------------------------------

def test_level_zero_is_lambert_and_reciprocal():
    rng = np.random.default_rng(0)
    L, V = unit(rng.normal(size=(50, 3)) * [1, 1, 0] + [0, 0, 1.2]), unit(rng.normal(size=(50, 3)) * [1, 1, 0] + [0, 0, 1])
    base = np.array([0.7, 0.4, 0.1])
    v = pm.evaluate(base, 0.5, 0.0, [0, 0, 1], L, V)
    np.testing.assert_allclose(v, base * L[:, 2:3] / np.pi, rtol=1e-12)
    # the BRDF (value / cos theta_light) is then reciprocal
    np.testing.assert_allclose(v / L[:, 2:3], pm.evaluate(base, 0.5, 0.0, [0, 0, 1], V, L) / V[:, 2:3], rtol=1e-12)


def test_white_surface_conserves_energy_and_specular_is_nearly_reciprocal():
    D, w = hemisphere()
    for r in (0.2, 0.5, 0.9):
        for theta in (0.0, 40.0, 70.0):
            v = np.array([np.sin(np.radians(theta)), 0.0, np.cos(np.radians(theta))])
            val = pm.evaluate([1.0, 1.0, 1.0], r, 0.5, [0, 0, 1], D, v[None])[:, 0]
            albedo = np.sum(val * w)
            # the layering gives the diffuse what the specular layer leaves: a white surface reflects ~all
            assert 0.96 < albedo < 1.02, (r, theta, albedo)
    # low roughness: E ~ 1, so the energy compensation is ~1 and the specular BRDF ~reciprocal
    L, V = unit([[0.3, 0.1, 0.9], [-0.5, 0.2, 0.8]]), unit([[-0.2, -0.1, 0.95], [0.6, -0.1, 0.7]])
    f_lv = pm.evaluate([0, 0, 0], 0.25, 0.8, [0, 0, 1], L, V)[:, 0] / L[:, 2]
    f_vl = pm.evaluate([0, 0, 0], 0.25, 0.8, [0, 0, 1], V, L)[:, 0] / V[:, 2]
    np.testing.assert_allclose(f_lv, f_vl, rtol=0.02)


def test_specular_level_and_roughness_limits():
    L = unit([[0.4, 0.0, 0.9]])
    V = L * [-1, -1, 1]  # mirror direction
    spec = [pm.evaluate([0, 0, 0], 0.3, lev, [0, 0, 1], L, V)[0, 0] for lev in (0.25, 0.5, 1.0)]
    assert spec[0] < spec[1] < spec[2]
    np.testing.assert_allclose(pm.eta_from_level(0.5), 1.5, rtol=1e-12)
    # sharper lobes peak higher at the mirror direction and fall off faster beside it
    off = unit([[-0.1, 0.3, 0.95]])
    assert pm.evaluate([0, 0, 0], 0.2, 0.5, [0, 0, 1], L, V)[0, 0] > pm.evaluate([0, 0, 0], 0.6, 0.5, [0, 0, 1], L, V)[0, 0]
    assert pm.evaluate([0, 0, 0], 0.2, 0.5, [0, 0, 1], L, off)[0, 0] < pm.evaluate([0, 0, 0], 0.6, 0.5, [0, 0, 1], L, off)[0, 0]
    # nothing from below the shading horizon
    assert np.all(pm.evaluate([1, 1, 1], 0.5, 0.5, [0, 0, 1], unit([[1, 0, -0.1]]), unit([[0, 0, 1]])) == 0)


def test_sheen_adds_grazing_retroreflection_and_takes_from_below():
    L = unit([[0.9, 0.0, 0.3]])
    V = unit([[0.85, 0.1, 0.35]])
    plain = pm.evaluate([0.2, 0.2, 0.2], 0.6, 0.5, [0, 0, 1], L, V)
    sheen = pm.evaluate([0.2, 0.2, 0.2], 0.6, 0.5, [0, 0, 1], L, V, sheen_weight=1.0, sheen_roughness=0.5)
    assert np.all(sheen > plain)
    a, b, R = pm.sheen_ltc(np.linspace(0, 1, 5), 0.5)
    assert np.all((R > 0) & (R < 1))


def test_stored_tables_match_a_fresh_quadrature():
    t = pm.tables()
    fresh = pm.compute_tables(32)
    # away from the grazing edge (mu = 0), where the coarse quadrature itself is poor
    np.testing.assert_allclose(fresh["E"][:, 2:], t["E"][:, 2:], atol=0.02)
    np.testing.assert_allclose(fresh["E_avg"], t["E_avg"], atol=0.02)
    np.testing.assert_allclose(fresh["s"][:, 2:], t["s"][:, 2:], atol=0.02)
    assert t["E"][0, -1] == pytest.approx(1.0, abs=1e-3)  # a mirror loses nothing


def test_valid_reflection_normal_lifts_the_mirror_direction():
    n = unit([[0.6, 0.0, 0.8]])
    v = unit([[-0.9, 0.0, 0.2]])  # the mirror of v about n points below the surface
    ns = pm.valid_reflection_normal(n, v)
    r = 2 * np.sum(ns * v, -1)[:, None] * ns - v
    assert r[0, 2] >= min(0.9 * v[0, 2], 0.01) - 1e-9
    np.testing.assert_allclose(np.linalg.norm(ns, axis=-1), 1.0)
    ok = unit([[0.1, 0.0, 0.99]])
    np.testing.assert_array_equal(pm.valid_reflection_normal(ok, v), ok)


# ---- synthetic BTFs from the forward model -------------------------------------------------------

def model_btf(W, H, seed=0, sheen=None, sampling=2, index_map=None):
    """An exactly representable BTF (one SVD component per texel) of known Principled parameters."""
    s = small_sampling(sampling)
    rng = np.random.default_rng(seed)
    n = W * H
    p = {"base": rng.uniform(0.05, 0.8, (n, 3)), "r": rng.uniform(0.2, 0.8, n), "lev": rng.uniform(0.2, 1.0, n),
         "normal": unit(np.concatenate([rng.uniform(-0.35, 0.35, (n, 2)), np.ones((n, 1))], 1)),
         "sheen": None if sheen is None else rng.uniform(0.2, 0.9, n)}
    rows = np.arange(s.count ** 2)
    L, V = s.vectors[rows % s.count], s.vectors[rows // s.count]
    vals = pm.evaluate(p["base"][:, None], p["r"][:, None], p["lev"][:, None], p["normal"][:, None], L[None], V[None],
                       sheen_weight=None if sheen is None else p["sheen"][:, None], sheen_roughness=sheen or 0.5)
    f = [Factor(vals[:, :, c].T.astype(np.float32), np.eye(n, dtype=np.float32), np.ones(n)) for c in range(3)]
    return CompressedBTF("dfmf", f, W, H, s, s, colour_model=0, ppmm=10.0), p


def test_fit_recovers_known_parameters():
    btf, p = model_btf(5, 4, seed=3)
    res = fit_btf(btf, FitOptions(pairs=600, holdout=200, iterations=12))
    assert np.abs(res.base_color.reshape(-1, 3) - p["base"]).max() < 0.01
    assert np.abs(res.roughness.reshape(-1) - p["r"]).max() < 0.02
    assert np.abs(res.specular.reshape(-1) - p["lev"]).max() < 0.05
    ang = np.degrees(np.arccos(np.clip(np.sum(res.normal.reshape(-1, 3) * p["normal"], 1), -1, 1)))
    assert ang.max() < 1.0
    assert res.stats["holdout"]["log_rmse"] < 1e-3 and res.stats["pairs"]["holdout"] == 200


def test_fit_with_sheen_recovers_the_weight():
    btf, p = model_btf(3, 3, seed=5, sheen=0.5)
    res = fit_btf(btf, FitOptions(pairs=500, holdout=150, sheen="on", sheen_roughness=0.5))
    assert res.constants["sheen_roughness"] == 0.5 and res.sheen is not None
    # sheen weight and level trade off: a texel may settle in a local minimum (texel 4 here; the
    # baseline's forward differences happened to miss this one, and over 90 seeds of 3 x 3 texels,
    # half with sheen, it left 32 of 1620 texels in one, this fit 29), and the fit-error map flags it
    flagged = res.fit_error.reshape(-1) > 0.01
    assert flagged.sum() <= 1
    assert np.abs(res.sheen.reshape(-1) - p["sheen"])[~flagged].max() < 0.08
    assert np.abs(res.base_color.reshape(-1, 3) - p["base"])[~flagged].max() < 0.03


def test_fit_recovers_known_parameters_at_the_defaults():
    btf, p = model_btf(4, 4, seed=11)
    res = fit_btf(btf)  # 768 training pairs, --sheen auto, early stopping, single-precision iterations
    assert res.sheen is None and res.stats["sheen"]["decision"] == "off"  # no sheen in the truth
    assert np.abs(res.base_color.reshape(-1, 3) - p["base"]).max() < 0.01
    assert np.abs(res.roughness.reshape(-1) - p["r"]).max() < 0.02
    assert np.abs(res.specular.reshape(-1) - p["lev"]).max() < 0.05
    ang = np.degrees(np.arccos(np.clip(np.sum(res.normal.reshape(-1, 3) * p["normal"], 1), -1, 1)))
    assert ang.max() < 1.0 and res.stats["holdout"]["log_rmse"] < 1e-3
    again = fit_btf(btf)
    for k in ("base_color", "normal", "roughness", "specular", "height_mm", "ao", "fit_error"):
        assert np.array_equal(getattr(res, k), getattr(again, k)), k


def test_fit_does_not_depend_on_the_block():
    # every texel's iterations are its own (early stopping compacts the block, a lone texel is
    # computed as BLAS computes two): the maps are the same bytes for any block size
    btf, _ = model_btf(3, 2, seed=3, sheen=0.5)
    fits = [fit_btf(btf, FitOptions(pairs=200, holdout=50, block=b)) for b in (1, 4, 512)]
    for k in ("base_color", "normal", "roughness", "specular", "sheen", "fit_error"):
        assert all(np.array_equal(getattr(f, k), getattr(fits[0], k)) for f in fits[1:]), k


# ---- the fit's fast path: the geometry once per normal, exact derivatives ---------------------------

def random_geometry(n=24, m=200, seed=1, tilt=1.2):
    """Slopes (n, 2) of steep and flat normals, and light and view directions (m, 3) down to grazing."""
    rng = np.random.default_rng(seed)
    S = rng.uniform(-tilt, tilt, (n, 2))
    S[0] = 0.0
    L = unit(rng.normal(size=(m, 3)) * [1, 1, 0] + [0, 0, 0.6])
    V = unit(rng.normal(size=(m, 3)) * [1, 1, 0] + [0, 0, 0.6])
    return S, L, V, rng


def slope_normals(S):
    return unit(np.concatenate([S, np.ones((len(S), 1))], 1))


@pytest.mark.parametrize("sheen", [None, 0.5])
def test_geometry_lobes_equal_lobes_in_double_and_single_precision(sheen):
    S, L, V, rng = random_geometry()
    N = slope_normals(S)
    r, lev, sw = rng.uniform(0.05, 1, len(S)), rng.uniform(0, 1, len(S)), rng.uniform(0, 1, len(S))
    lev[:3] = 0.0
    d = pm.pair_cosines(N, L, V, sheen=sheen is not None)
    kw = {} if sheen is None else dict(sheen_weight=sw[:, None], sheen_roughness=sheen)
    P0, Q0 = pm.lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], r[:, None], lev[:, None],
                      l_dot_t=d["l_dot_t"], l_dot_b=d["l_dot_b"], s_dot_l=d["s_dot_l"], s_dot_v=d["s_dot_v"],
                      s_dot_h=d["s_dot_h"], l_z=d["l_z"], n_z=d["n_z"], **kw)
    sw_ = None if sheen is None else sw
    for dtype, tol in ((np.float64, 1e-11), (np.float32, 2e-6)):
        geo = pm.pair_geometry(N, L, V, sheen_roughness=sheen, dtype=dtype, slopes=True)
        P, Q = pm.geometry_lobes(geo, r, lev, sw_)
        assert P.dtype == Q.dtype == dtype
        assert np.abs(P - P0).max() <= tol * np.abs(P0).max() and np.abs(Q - Q0).max() <= tol * np.abs(Q0).max()
        # the derivatives come with the same values, and a subset of rows is that subset's geometry
        P1, Q1, _, _ = pm.geometry_lobes(geo, r, lev, sw_, derivatives=True)
        assert np.array_equal(P1, P) and np.array_equal(Q1, Q)
        rows = np.array([2, 5, 11])
        Pt, Qt, dPt, _ = pm.geometry_lobes(geo.take(rows), r[rows], lev[rows], None if sw_ is None else sw_[rows],
                                           derivatives=True)
        assert np.array_equal(Pt, P[rows]) and np.array_equal(Qt, Q[rows])


@pytest.mark.parametrize("sheen", [None, 0.5])
@pytest.mark.parametrize("bump", ["conty", "chiang", None])
def test_geometry_lobes_derivatives_match_central_differences(sheen, bump):
    S, L, V, rng = random_geometry(seed=2)
    n = len(S)
    # levels away from 0, where the right derivative is taken at LEVEL_DERIVATIVE_MIN
    r, lev, sw = rng.uniform(0.1, 1, n), rng.uniform(0.05, 1, n), rng.uniform(0, 1, n)
    sw_ = None if sheen is None else sw

    def lobes_at(S, r, lev, sw):
        return pm.geometry_lobes(pm.pair_geometry(slope_normals(S), L, V, sheen_roughness=sheen, bump=bump), r, lev, sw)

    P, Q, dP, dQ = pm.geometry_lobes(pm.pair_geometry(slope_normals(S), L, V, sheen_roughness=sheen, bump=bump,
                                                      slopes=True), r, lev, sw_, derivatives=True)
    assert dP.shape == (5 if sheen else 4, n, L.shape[0])
    h = 1e-6
    for k in range(dP.shape[0]):
        args = [S, r, lev, sw_]
        plus, minus = [a if a is None else a.copy() for a in args], [a if a is None else a.copy() for a in args]
        if k < 2:
            plus[0][:, k] += h
            minus[0][:, k] -= h
        else:
            plus[k - 1] += h
            minus[k - 1] -= h
        (Pp, Qp), (Pm, Qm) = lobes_at(*plus), lobes_at(*minus)
        for got, fd in ((dP[k], (Pp - Pm) / (2 * h)), (dQ[k], (Qp - Qm) / (2 * h))):
            err = np.abs(got - fd) / (np.abs(fd).max(axis=1, keepdims=True) + 1e-9)
            # the piecewise-linear tables' kinks (and Cycles' switches) are all that may differ
            assert np.quantile(err, 0.999) < 1e-5 and np.median(err) < 1e-7, (k, np.quantile(err, 0.999))


def test_a_view_in_the_plane_of_the_normals_azimuth_keeps_the_derivatives_finite():
    """The start's slopes clipped to (-1.4, 1.4) and a Dome view at azimuth 45 deg: the corrected normal's
    derivative is singular there (1e291 in double precision, inf in single), which left three texels of a
    fibre's quick fit at their start; those pairs' derivatives are now 0 and the texel's step is finite."""
    N = np.array([[-1.4, 1.4, 1.0]]) / np.linalg.norm([-1.4, 1.4, 1.0])
    V = np.array([[0.35355339178866846, 0.353553407242979, 0.8660253964992068],
                  [0.0, 0.0, 1.0]])
    L = np.array([[-2.6609807839592801e-08, -0.60876141981435528, 0.79335334734631935],
                  [0.5, 0.0, 0.8660254037844386]])
    for dt in (np.float32, np.float64):
        geo = pm.pair_geometry(N, L, V, dtype=dt, slopes=True)
        _, _, dP, dQ = pm.geometry_lobes(geo, np.array([0.5]), np.array([0.5]), derivatives=True)
        assert np.isfinite(dP).all() and np.isfinite(dQ).all()
        assert np.all(np.abs(geo.d_sv) <= pm.CORRECTED_DERIVATIVE_MAX)
        # the regular pair's derivatives are the double-precision ones, untouched
        ref = pm.pair_geometry(N, L[1:], V[1:], dtype=np.float64, slopes=True)
        assert np.allclose(geo.d_sv[:, :, 1], ref.d_sv[:, :, 0], rtol=1e-5, atol=1e-7)


def test_early_stopping_stops_only_texels_whose_cost_no_longer_falls():
    from btf_core.fit import fit as F
    btf, _ = model_btf(6, 4, seed=4)
    train, _ = F.choose_pairs(btf, 300, 0, 0)
    L, V, _ = F._pair_dirs(btf, train)
    rng = np.random.default_rng(5)
    # log-normal noise per value: no parameters fit exactly, so the costs converge to a floor > 0
    obs = decode_block(btf, np.arange(24), train) * np.exp(0.3 * rng.standard_normal((24, train.size, 3)))
    model = F._Model(L, V)
    start = F._start(obs, L, V, model, False, 0.01)
    tol, iterations = 1e-3, 30
    trace = []
    th, cost = F._lm(obs, start, model, False, iterations, 0.01, tol, trace=trace)
    full, full_cost = F._lm(obs, start, model, False, iterations, 0.01, 0.0)
    stopped = np.zeros(24, bool)
    for t in trace:
        fall = (t["cost"] - np.minimum(t["trial"], t["cost"])) / t["cost"]
        # a texel stops on a step that lowered its cost by less than tol (or that it could not take);
        # a texel whose cost still fell by more goes on
        assert np.all(fall[t["stopped"]] < tol)
        assert not np.any(t["stopped"] & t["accepted"] & (fall >= tol))
        stopped[t["rows"][t["stopped"]]] = True
    assert stopped.sum() >= 12  # most texels stop well before 30 iterations
    assert sum(t["rows"].size for t in trace) < 0.5 * iterations * 24
    # running on would have gained little: every stopped texel within a few tol of the full run's cost
    assert np.all(cost[stopped] <= full_cost[stopped] * (1 + 5 * tol))
    # and a texel's iterations do not depend on the texels beside it: the never-stopped ones match
    np.testing.assert_array_equal(th[~stopped], full[~stopped])


def lm_block(seed=6):
    """Eight texels of a model BTF over 200 pairs: (observations, model, start values)."""
    from btf_core.fit import fit as F
    btf, _ = model_btf(4, 2, seed=seed)
    train, _ = F.choose_pairs(btf, 200, 0, 0)
    L, V, _ = F._pair_dirs(btf, train)
    obs = decode_block(btf, np.arange(8), train)
    model = F._Model(L, V)
    return obs, model, F._start(obs, L, V, model, False, 0.01)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_texel_with_non_finite_observations_stops_and_leaves_the_others_alone():
    from btf_core.fit import fit as F
    obs, model, start = lm_block()
    bad = obs.copy()
    bad[3, :5] = np.inf  # its residuals, derivatives and step are inf / NaN
    th, cost = F._lm(bad, start, model, False, 6, 0.01)
    ref, _ = F._lm(obs, start, model, False, 6, 0.01)
    assert np.isfinite(th).all() and np.isfinite(np.delete(cost, 3)).all()
    np.testing.assert_array_equal(np.delete(th, 3, 0), np.delete(ref, 3, 0))


def test_decode_block_includes_the_cosine_for_cosine_flag_files():
    btf, _ = model_btf(2, 2)
    # the same stored values (ABRDF with the cosine), once flagged: the core's decoding divides the
    # cosine out, and the fit's decoding must put it back
    flagged = CompressedBTF("dfmf", btf.factors, 2, 2, btf.lights, btf.views, colour_model=0, ppmm=10.0,
                            cosine_flag=True)
    rows = np.arange(0, btf.n_rows, 7)
    lights = rows % btf.n_lights
    assert not np.allclose(flagged.decode_values(np.zeros_like(rows), lights, rows // btf.n_lights),
                           btf.decode_values(np.zeros_like(rows), lights, rows // btf.n_lights))
    np.testing.assert_allclose(decode_block(flagged, [0, 3], rows), decode_block(btf, [0, 3], rows),
                               rtol=1e-5, atol=1e-7)


def test_gather_through_index_map_equals_fitting_the_full_btf(tmp_path):
    from btf_core.extrapolate.engine import Extrapolation, write_extrapolation
    from btf_core.files import read
    sample, _ = model_btf(3, 3, seed=7)
    rng = np.random.default_rng(1)
    im = rng.integers(0, 9, (5, 4))
    im[0, :2] = [0, 8]
    target = sample.with_index_map(im.reshape(-1), 4, 5)
    opts = FitOptions(pairs=300, holdout=100, iterations=8)
    rows, gather, how = texel_plan(target)
    assert rows.size == np.unique(im).size and "index map" in how
    a = fit_btf(target, opts)
    b = fit_btf(target.materialise(), opts)
    assert a.stats["texels_fitted"] < b.stats["texels_fitted"] == 20
    for k in ("base_color", "normal", "roughness", "specular", "height_mm", "ao", "fit_error"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=1e-12)
    # the same through btf extrapolate's files beside a Bonn file (index PNG + record)
    out = tmp_path / "full.btf"
    rec = {"sample": {"size_texels": [3, 3]}}
    write_extrapolation(Extrapolation(target, im.astype(np.int32), np.zeros((5, 4), np.float32), rec), out)
    c = fit_btf(read(out), opts)
    assert c.stats["texels_fitted"] == rows.size
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(out, alone / "full.btf")
    d = fit_btf(read(alone / "full.btf"), opts)
    assert d.stats["texels_fitted"] == 20
    np.testing.assert_allclose(c.roughness, d.roughness, atol=1e-12)
    np.testing.assert_allclose(c.base_color, d.base_color, atol=1e-12)
    # an index map that does not describe the file is refused
    bad = np.roll(im, 1, axis=1)
    from btf_core.extrapolate.engine import index_map_image
    from btf_core.imageio import write_image
    write_image(tmp_path / "full_index.png", index_map_image(bad, 3).astype(np.float32) / 65535.0)
    with pytest.raises(BTFFormatError, match="does not match"):
        fit_btf(read(out), opts)


def test_progress_and_cancel():
    btf, _ = model_btf(4, 4)
    seen = []
    fit_btf(btf, FitOptions(pairs=200, holdout=0, iterations=2, block=8, sheen="off"),
            progress=lambda d, t: seen.append((d, t)))
    assert seen == [(8, 16), (16, 16)]
    # --sheen auto: the trials (three sheen roughnesses and none, each on the 16 texels) count too,
    # so the bar starts with them and rises steadily to the end
    seen = []
    fit_btf(btf, FitOptions(pairs=200, holdout=0, iterations=2, block=8), progress=lambda d, t: seen.append((d, t)))
    done = [d for d, _ in seen]
    assert {t for _, t in seen} == {4 * 16 + 16} and seen[-1] == (80, 80)
    assert done == sorted(done) and len(seen) == 10 and done[0] == 8
    with pytest.raises(BTFCancelled):
        fit_btf(btf, FitOptions(pairs=200, iterations=2, block=8), cancel=lambda: True)
    # a cancel during the sheen trials stops them too
    calls = []
    with pytest.raises(BTFCancelled):
        fit_btf(btf, FitOptions(pairs=200, iterations=2, block=8), progress=lambda d, t: calls.append(d),
                cancel=lambda: len(calls) >= 1)
    assert calls == [8]


# ---- height and AO ---------------------------------------------------------------------------------

def test_height_from_normals_recovers_a_periodic_surface():
    H, W, du = 32, 48, 0.1
    v, u = np.mgrid[0:H, 0:W] * du
    z = 0.05 * np.sin(2 * np.pi * u / (W * du)) + 0.03 * np.cos(2 * np.pi * 2 * v / (H * du))
    dzdu = 0.05 * 2 * np.pi / (W * du) * np.cos(2 * np.pi * u / (W * du))
    dzdv = -0.03 * 2 * np.pi * 2 / (H * du) * np.sin(2 * np.pi * 2 * v / (H * du))
    n = unit(np.stack([-dzdu, dzdv, np.ones_like(z)], -1))  # y up: dz/dy = -dz/dv
    h = integrate_normals(n, (du, du))
    np.testing.assert_allclose(h, z - z.mean(), atol=2e-3 * np.abs(z).max() + 1e-4)
    assert abs(h.mean()) < 1e-12


def test_ambient_occlusion_flat_and_pit():
    flat = np.zeros((16, 16))
    np.testing.assert_allclose(ambient_occlusion(flat, (0.1, 0.1)), 1.0)
    pit = flat.copy()
    pit[6:10, 6:10] = -0.5
    ao = ambient_occlusion(pit, (0.1, 0.1))
    assert ao[8, 8] < 0.5 < ao[0, 0] and ao[0, 0] > 0.99


# ---- texture sets ------------------------------------------------------------------------------

# Node Wrangler's default tags (its preferences: NWPrincipledPreferences) and its splitting rule
# (utils/paths.py: extension and digits removed, CamelCase and _ . - # split, lower case).
NW_TAGS = {"Base Color": "diffuse diff albedo base col color basecolor", "Metallic": "metallic metalness metal mtl",
           "Specular IOR Level": "specularity specular spec spc", "Normal": "normal nor nrm nrml norm",
           "Bump": "bump bmp", "Roughness": "roughness rough rgh gloss glossy glossiness",
           "Displacement": "displacement displace disp dsp height heightmap",
           "Transmission Weight": "transmission transparency", "Emission Color": "emission emissive emit",
           "Alpha": "alpha opacity", "Ambient Occlusion": "ao ambient occlusion"}


def nw_components(fname):
    stem = "".join(c for c in osp.splitext(fname)[0] if not c.isdigit())
    stem = re.sub(r"([a-z])([A-Z])", r"\g<1> \g<2>", stem)
    for sep in ("_", ".", "-", "#"):
        stem = stem.replace(sep, " ")
    return [c.lower() for c in stem.split(" ") if c]


@pytest.mark.parametrize("name", ["wool", "Red_Wool2", "leather-06"])
def test_file_names_match_node_wranglers_tags(name):
    files = map_files(name, sheen=True)
    expected = {"basecolor": "Base Color", "normal": "Normal", "roughness": "Roughness",
                "specular": "Specular IOR Level", "height": "Displacement", "ao": "Ambient Occlusion", "sheen": None}
    prefix = nw_components(name)
    for key, fname in files.items():
        comps = nw_components(fname)
        assert comps[:len(prefix)] == prefix  # the common prefix Node Wrangler strips
        rest = set(comps[len(prefix):])
        hits = [sock for sock, tags in NW_TAGS.items() if rest & set(tags.split())]
        assert hits == ([expected[key]] if expected[key] else []), (fname, hits)


def fake_result(W=6, H=4, sheen=False, fit_error=True):
    from btf_core.fit.fit import FitResult
    rng = np.random.default_rng(0)
    n = unit(np.concatenate([rng.uniform(-0.3, 0.3, (H, W, 2)), np.ones((H, W, 1))], -1))
    return FitResult(rng.uniform(0, 1, (H, W, 3)), n, rng.uniform(0.1, 1, (H, W)), rng.uniform(0, 1, (H, W)),
                     rng.uniform(0, 1, (H, W)) if sheen else None, rng.normal(0, 0.02, (H, W)),
                     rng.uniform(0.5, 1, (H, W)), (0.1, 0.1),
                     {"ior": 1.5, **({"sheen_roughness": 0.5, "sheen_tint": [1, 1, 1]} if sheen else {})},
                     {"holdout": {"rmse": 0.01, "log_rmse": 0.1, "values": 10}},
                     rng.gamma(2.0, 0.05, (H, W)) if fit_error else None)


@pytest.mark.parametrize("fmt", ["png", "exr"])
def test_texture_set_round_trip(tmp_path, fmt):
    r = fake_result(sheen=True)
    rec = write_texture_set(r, tmp_path, "mat", fmt=fmt)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(list(map_files("mat", fmt=fmt, sheen=True).values())
                                                              + list(diagnostic_files("mat").values())
                                                              + ["mat_textureset.json", ".mat_textureset.btfset.json"])
    disk = json.loads((tmp_path / "mat_textureset.json").read_text())
    assert disk["format"] == "btf-textureset" and disk["version"] == 1 and disk["size_mm"] == pytest.approx([0.6, 0.4])
    assert disk["colour_space"]["basecolor"] == ("sRGB" if fmt == "png" else "Linear Rec.709")
    assert all(v == "Non-Color" for k, v in disk["colour_space"].items() if k != "basecolor")
    assert disk["normal_convention"] == "OpenGL" and disk["height_unit"] == "mm" and rec["maps"]["sheen"]
    t = read_texture_set(tmp_path / "mat_textureset.json")
    tol = 2e-4 if fmt == "png" else 2e-3
    np.testing.assert_allclose(t.base_color, r.base_color, atol=tol)
    np.testing.assert_allclose(t.normal, r.normal, atol=3 * tol)
    np.testing.assert_allclose(t.roughness, r.roughness, atol=tol)
    np.testing.assert_allclose(t.sheen, r.sheen, atol=tol)
    np.testing.assert_allclose(t.height_mm, r.height_mm - r.height_mm.mean(), atol=1e-6)
    np.testing.assert_allclose(t.fit_error, r.fit_error, rtol=1e-6)  # a float EXR, whatever the set's format
    assert disk["diagnostics"]["fit_error"] == "mat_fiterror.exr" and "fit_error" not in disk["maps"]


def test_texture_set_bad_input(tmp_path):
    with pytest.raises(BTFValueError, match="name"):
        write_texture_set(fake_result(), tmp_path, "a/b")
    with pytest.raises(BTFValueError, match="format"):
        write_texture_set(fake_result(), tmp_path, "a", fmt="jpg")
    write_texture_set(fake_result(), tmp_path, "m")
    (tmp_path / "m_ao.png").unlink()
    with pytest.raises(BTFFormatError, match="m_ao.png is missing"):
        read_texture_set(tmp_path / "m_textureset.json")
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(BTFFormatError, match="expected 'btf-textureset'"):
        read_texture_set(tmp_path / "x.json")


def test_fit_bad_input():
    btf, _ = model_btf(2, 2)
    from dataclasses import replace
    with pytest.raises(BTFValueError, match="no texel pitch"):
        fit_btf(replace(btf, ppmm=0.0))
    with pytest.raises(BTFValueError, match="sheen"):
        fit_btf(btf, FitOptions(sheen="maybe"))
    with pytest.raises(BTFValueError, match="pairs"):
        fit_btf(btf, FitOptions(pairs=3))


def test_cli_fit(tmp_path, capsys):
    from btf_core.cli import main
    from btf_core.io_bonn import write_btf
    btf, p = model_btf(4, 3, seed=2)
    src = tmp_path / "m.btf"
    write_btf(btf, src, scalar_size=4)
    out = tmp_path / "tex"
    assert main(["fit", str(src), "-o", str(out), "--name", "wool", "--sheen", "off", "--pairs", "300",
                 "--holdout", "100", "--iterations", "8"]) == 0
    assert "held-out RMSE" in capsys.readouterr().out
    t = read_texture_set(out / "wool_textureset.json")
    assert t.record["source"]["size_bytes"] == src.stat().st_size and len(t.record["source"]["sha256"]) == 64
    assert t.record["fit"]["holdout"]["values"] == 12 * 100 * 3
    np.testing.assert_allclose(t.roughness.reshape(-1), p["r"], atol=0.03)
    (tmp_path / "junk.btf").write_bytes(b"not a btf at all")
    assert main(["fit", str(tmp_path / "junk.btf"), "-o", str(out)]) == 2
    assert "junk.btf" in capsys.readouterr().err


# ---- the peak guard: no highlight that no pair showed ---------------------------------------------

def _worst_peak(btf, res):
    """The largest ratio of a texel's fitted peak (at the sampled views' mirror directions) to the
    brightest value of its training and held-out pairs."""
    from btf_core.fit import fit as F
    o = FitOptions()
    train, hold = F.choose_pairs(btf, o.pairs, o.holdout, o.seed)
    obs = decode_block(btf, np.arange(btf.n_texels), np.concatenate([train, hold]))
    n = res.normal.reshape(-1, 3)
    theta = np.concatenate([res.base_color.reshape(-1, 3), n[:, :2] / n[:, 2:], res.roughness.reshape(-1, 1),
                            res.specular.reshape(-1, 1)] + ([res.sheen.reshape(-1, 1)] if res.sheen is not None
                                                            else []), axis=1)
    probe, min_cos = F._peak_probes(btf)
    peak = F._peak(theta, res.sheen is not None, res.constants.get("sheen_roughness"), probe, min_cos)
    return float(np.max(peak / obs.mean(axis=2).max(axis=1)))


def test_a_highlight_no_pair_showed_is_fitted_no_more(monkeypatch):
    """A woven cloth (Dome I): unguarded, texels at the roughness floor predict highlights hundreds of
    times brighter than anything their pairs showed, which also lands on some held-out pairs; the
    guard fits those texels again, broader, at about the same log error."""
    import sys
    sys.path.insert(0, osp.join(osp.dirname(osp.dirname(osp.abspath(__file__))), "bench"))
    from bench_fit import sample_btf
    from btf_core.fit import fit as F
    btf = sample_btf("cloth", 16)
    opts = FitOptions(sheen="on", sheen_roughness=0.8)
    guarded = fit_btf(btf, opts)
    monkeypatch.setattr(F, "PEAK_RATIO", np.inf)
    free = fit_btf(btf, opts)
    assert free.stats["peak_guard"]["texels"] == 0 and guarded.stats["peak_guard"]["texels"] > 10
    assert _worst_peak(btf, free) > 10 * F.PEAK_LIMIT
    assert _worst_peak(btf, guarded) < 2 * 8.0
    g, f = guarded.stats["holdout"], free.stats["holdout"]
    assert g["log_rmse"] < 1.02 * f["log_rmse"] and g["rmse"] < 0.7 * f["rmse"], (g, f)


def test_a_roughness_floor_holds_and_changes_nothing_at_the_bound():
    from btf_core.fit import fit as F
    obs, model, start = lm_block()
    free, cost = F._lm(obs, start, model, False, 8, 0.01)
    same, same_cost = F._lm(obs, start, model, False, 8, 0.01, r_floor=np.full(8, F._R_MIN))
    np.testing.assert_array_equal(same, free)
    floor = np.linspace(0.5, 0.9, 8)
    held, held_cost = F._lm(obs, start, model, False, 8, 0.01, r_floor=floor)
    assert np.all(held[:, 5] >= floor) and np.all(held_cost >= cost * (1 - 1e-6))


def test_the_peak_floor_is_the_first_roughness_step_within_the_bound():
    from btf_core.fit import fit as F
    btf, p = model_btf(4, 2, seed=6)
    theta = np.concatenate([p["base"], p["normal"][:, :2] / p["normal"][:, 2:], np.full((8, 1), 0.06),
                            p["lev"][:, None]], axis=1)
    probe, min_cos = F._peak_probes(btf)
    peak = F._peak(theta, False, None, probe, min_cos)
    bound = peak / 20  # each texel's peak must fall 20 times
    floor = F._peak_floor(theta, False, None, probe, min_cos, bound)
    at = theta.copy()
    at[:, 5] = floor
    below = theta.copy()
    below[:, 5] = floor / 1.25
    assert np.all(F._peak(at, False, None, probe, min_cos) <= bound)
    assert np.all(F._peak(below, False, None, probe, min_cos) > bound)
    assert np.all(floor > 0.06) and np.all(floor <= 1.0)
