"""Procedural ground-truth materials: determinism, conventions, shadows, parallax, batch path."""

import math
import pickle

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.sampling import small_sampling, spherical_to_cartesian
from btf_core.synth.materials import FAMILIES, Material, family_defaults, make_material

SMALL = (12.8, 12.8)


def dirs(theta_deg, phi_deg):
    return spherical_to_cartesian(np.radians(theta_deg), np.radians(phi_deg))


@pytest.fixture(scope="module")
def mats():
    return {f: make_material(f, seed=1, size_mm=SMALL) for f in FAMILIES}


def ridge_paper(**kw):
    """Straight embossed stripes, nothing else: raised bands 0.3 mm high, from u = 7 k to
    u = 7 k + 1.54 mm (edges 0.1 mm either side of those), flat floor between."""
    over = dict(stripe_chirp=0.0, ornament_probability=0.0, micro_mm=0.0, emboss_mm=0.3, edge_mm=0.1,
                stripe_mm=7.0, stripe_width=0.22)
    over.update(kw)
    return make_material("wallpaper", seed=0, size_mm=SMALL, **over)


def test_family_values_finite_nonnegative_deterministic(mats):
    rng = np.random.default_rng(0)
    m = 200
    # Points in a 2 mm square keep the number of cache tiles (and the test's time) small.
    u, v = rng.uniform(5, 7, m), rng.uniform(5, 7, m)
    L = spherical_to_cartesian(np.radians(rng.uniform(0, 80, m)), rng.uniform(-np.pi, np.pi, m))
    V = spherical_to_cartesian(np.radians(rng.uniform(0, 70, m)), rng.uniform(-np.pi, np.pi, m))
    for fam, mat in mats.items():
        a = mat.evaluate(u, v, L, V)
        assert a.shape == (m, 3) and a.dtype == np.float64
        assert np.all(np.isfinite(a)) and np.all(a >= 0), fam
        assert a.mean() > 1e-3, fam
        # A fresh object with the same seed gives the same values; another seed does not.
        b = make_material(fam, seed=1, size_mm=SMALL).evaluate(u, v, L, V)
        np.testing.assert_array_equal(a, b)
        c = make_material(fam, seed=2, size_mm=SMALL).evaluate(u, v, L, V)
        assert np.abs(a - c).mean() > 0.05 * a.mean(), fam


def test_zero_below_horizon(mats):
    u = v = np.array([3.0, 5.0, 7.0])
    up, down, flat = dirs(30, 40), np.array([0.3, 0.2, -0.93]), np.array([1.0, 0.0, 0.0])
    for fam, mat in mats.items():
        for l, o in ((down, up), (up, down), (flat, up), (up, flat)):
            np.testing.assert_array_equal(mat.evaluate(u, v, l, o), 0.0)
        g = mat.evaluate_grid(u, v, np.stack([up, down]), np.stack([flat, up]))
        assert np.all(g[:, 0] == 0) and np.all(g[:, :, 1] == 0) and np.all(g[:, 1, 0] > 0), fam


def test_white_lambert_scale():
    # A flat, white, non-specular surface lit from the zenith gives 1 / pi (the BTF convention).
    mat = make_material("wood", seed=0, size_mm=SMALL, early_color=[1, 1, 1], late_color=[1, 1, 1], streak=0.0,
                        color_variation=0.0, pore_depth_mm=0.0, waviness_mm=0.0, ks=0.0, interreflection=0.0)
    u = v = np.array([4.0])
    val = mat.evaluate(u, v, [0, 0, 1.0], dirs(40, 10))
    # Pores still darken the albedo a little; outside them the albedo is exactly 1.
    assert 0.8 / np.pi < val.min() <= val.max() <= 1 / np.pi + 1e-9


def test_evaluate_grid_matches_evaluate(mats):
    s = small_sampling(1)
    L = V = s.vectors
    u, v = np.array([2.05, 6.35, 9.95]), np.array([3.15, 8.05, 4.45])
    iu = np.repeat(np.arange(u.size), V.shape[0] * L.shape[0])
    Lr = np.tile(L, (u.size * V.shape[0], 1))
    Vr = np.tile(np.repeat(V, L.shape[0], axis=0), (u.size, 1))
    for fam, mat in mats.items():
        ref = mat.evaluate(u[iu], v[iu], Lr, Vr).reshape(u.size, V.shape[0], L.shape[0], 3)
        g64 = mat.evaluate_grid(u, v, L, V, dtype=np.float64)
        np.testing.assert_allclose(g64, ref, rtol=1e-9, atol=1e-12, err_msg=fam)
        g32 = mat.evaluate_grid(u, v, L, V, dtype=np.float32)
        assert g32.dtype == np.float32
        np.testing.assert_allclose(g32, ref, rtol=2e-3, atol=1e-5, err_msg=fam)
        for flag in ({"shadows": False}, {"parallax": False}):
            r = mat.evaluate(u[iu], v[iu], Lr, Vr, **flag).reshape(ref.shape)
            np.testing.assert_allclose(mat.evaluate_grid(u, v, L, V, dtype=np.float64, **flag), r,
                                       rtol=1e-9, atol=1e-12, err_msg=f"{fam} {flag}")


def test_shadow_behind_ridge():
    mat = ridge_paper()
    # On the floor 0.3 mm right (+u, i.e. +x) of a band's foot; the band is 0.3 mm high.
    u, v = np.array([7.0 + 1.54 + 0.1 + 0.3]), np.array([5.0])
    top = np.array([0.0, 0.0, 1.0])
    assert mat.height(u - 0.6, v)[0] - mat.height(u, v)[0] > 0.29
    from_ridge = dirs(80, 180)     # light from -x, grazing: the band is between point and light
    from_open = dirs(80, 0)        # light from +x: the next band is 5 mm away
    shadowed = mat.evaluate(u, v, from_ridge, top)[0]
    unshadowed = mat.evaluate(u, v, from_ridge, top, shadows=False)[0]
    assert np.all(unshadowed > 0.02)
    assert np.all(shadowed < 0.2 * unshadowed)
    np.testing.assert_allclose(mat.evaluate(u, v, from_open, top), mat.evaluate(u, v, from_open, top, shadows=False),
                               rtol=1e-12)
    assert mat.visibility(u, v, from_ridge)[0] == 0.0 and mat.visibility(u, v, from_open)[0] == 1.0
    # A steep light clears the band: no shadow.
    assert mat.visibility(u, v, dirs(30, 180))[0] == 1.0
    # The reference march agrees.
    assert mat.shadow_march(u, v, from_ridge)[0] == 0.0 and mat.shadow_march(u, v, from_open)[0] == 1.0


def test_horizon_visibility_agrees_with_march(mats):
    rng = np.random.default_rng(3)
    u, v = rng.uniform(3, 9, 300), rng.uniform(3, 9, 300)
    for fam in ("leather", "cloth"):
        mat = mats[fam]
        for theta, phi in ((70, 30), (75, 200), (60, 112.5)):
            l = dirs(theta, phi)
            vis = mat.visibility(u, v, l)
            ref = mat.shadow_march(u, v, l)
            decided = (vis < 0.05) | (vis > 0.95)
            agree = np.mean((vis[decided] > 0.5) == (ref[decided] > 0.5))
            assert agree > 0.9, (fam, theta, phi, agree)
            assert 0.02 < ref.mean() < 0.98, (fam, theta, phi)  # the case tests something


def test_parallax_geometry():
    mat = ridge_paper()
    u = np.full(5, 7.77)                     # centre of a band's flat top
    v = np.linspace(2.0, 10.0, 5)
    h_top = mat.height(u, v)
    for theta, phi in ((60, 0), (60, 180), (45, 90), (70, 270), (30, 45)):
        o = dirs(theta, phi)
        hu, hv, hz = mat.hit_point(u, v, o)
        # The hit lies on the view ray through (u, v, 0): world point (u, -v, 0) + (z / o_z) o.
        wx, wy = u + hz / o[2] * o[0], -v + hz / o[2] * o[1]
        np.testing.assert_allclose(hu, wx, atol=1e-9)
        np.testing.assert_allclose(hv, -wy, atol=1e-9)
        # ... on the plateau (same height), displaced by h tan(theta) towards the camera's azimuth.
        np.testing.assert_allclose(hz, h_top, atol=2e-4)
        shift = np.hypot(hu - u, hv - v)
        np.testing.assert_allclose(shift, h_top * math.tan(math.radians(theta)), rtol=2e-3)
        # Shading at (u, v) seen from o is the shading of the hit point (its albedo, normal...).
        l = dirs(35, 100)
        np.testing.assert_allclose(mat.evaluate(u, v, l, o), mat.evaluate(hu, hv, l, o, parallax=False),
                                   rtol=1e-9, atol=1e-12)
    # A top view sees straight down.
    hu, hv, _ = mat.hit_point(u, v, [0, 0, 1.0])
    np.testing.assert_array_equal(hu, u)


def test_parallax_first_hit_and_masking():
    mat = ridge_paper()
    u = np.linspace(6.0, 10.0, 401)        # across the band at u in [7, 8.54]
    v = np.full(u.size, 6.0)
    lo, hi = mat.height_range
    for theta in (45, 70):
        o = dirs(theta, 0)                   # camera towards +x
        hu, hv, hz = mat.hit_point(u, v, o)
        # Nothing on the ray above the hit: it is the first crossing seen from the camera (but
        # for grazing crossings thinner than the linear search's step, a few micrometres).
        for z in np.linspace(0, 1, 40)[1:]:
            zz = hz + z * (hi - hz)
            assert np.all(mat.height(u + zz * o[0] / o[2], v) <= zz + 0.004)
        # Raised things appear shifted away from the camera: the band's image moves towards -x.
        # Its right wall faces the camera, so the point where it crosses height `thr` is seen,
        # displaced by thr * tan(theta).
        t = math.tan(math.radians(theta))
        thr = 0.5 * (lo + hi)
        right_edge = lambda mask: u[np.nonzero(mask)[0].max()]
        assert right_edge(hz > thr) == pytest.approx(right_edge(mat.height(u, v) > thr) - thr * t, abs=0.015)
        # The floor just behind the band (its -x side, hidden from a camera at +x) is never hit;
        # the floor further left, beyond the band's shadow in the view direction, is.
        floor = hz < thr
        h_top, h_floor = mat.height([7.77, 5.0], [6.0, 6.0])
        behind = 7.1 - 0.9 * (h_top - h_floor) * t
        assert not np.any(floor & (hu > behind) & (hu < 6.9))
        assert np.any(floor & (hu > behind - 0.1) & (hu < behind))
    # The texture shifts with the view angle where the relief is high, and not where it is flat.
    leather = make_material("leather", seed=4, size_mm=SMALL)
    wood = make_material("wood", seed=4, size_mm=SMALL)
    pts = np.linspace(3, 9, 50)
    for mat, lo_, hi_ in ((leather, 0.02, 1.0), (wood, 0.0, 0.005)):
        hu, hv, _ = mat.hit_point(pts, pts, dirs(60, 30))
        d = np.hypot(hu - pts, hv - pts)
        assert lo_ <= np.median(d) <= hi_


def test_large_scale_variation():
    # Two 12.8 mm patches at opposite corners of a 51.2 mm sample differ in mean colour (leather,
    # cloth) and in grain size (leather): a patch does not hold the whole material.
    a = (np.arange(32) + 0.5) * 0.4
    U, V = np.meshgrid(a, a)
    for fam in ("leather", "cloth"):
        for seed in (0, 1):
            mat = make_material(fam, seed=seed, size_mm=(51.2, 51.2))
            m1 = mat.albedo(U.ravel(), V.ravel()).mean(axis=0)
            m2 = mat.albedo(U.ravel() + 38.4, V.ravel() + 38.4).mean(axis=0)
            rel = np.abs(m1 - m2).max() / m1.mean()
            assert rel > 0.08, (fam, seed, m1, m2)


def test_leather_grain_size_varies():
    mat = make_material("leather", seed=0, size_mm=(51.2, 51.2))
    a = np.arange(0.0, 12.8, 0.05)

    def groove_fraction(u0, v0):
        # Share of a transect through a patch lying in the grooves: smaller cells, more grooves.
        h = np.concatenate([mat.height(a + u0, np.full(a.size, v0 + dv)) for dv in (2.0, 6.0, 10.0)])
        return np.mean(h < np.percentile(mat.height(a + 25.0, np.full(a.size, 25.0)), 15))

    fr = [groove_fraction(u0, v0) for u0, v0 in ((0, 0), (38.4, 0), (0, 38.4), (38.4, 38.4))]
    assert max(fr) - min(fr) > 0.03, fr


def test_wood_nearly_flat_fibre_anisotropic(mats):
    rng = np.random.default_rng(1)
    u, v = rng.uniform(1, 11, 2000), rng.uniform(1, 11, 2000)
    relief = {f: np.std(mats[f].height(u, v)) for f in ("wood", "leather")}
    assert relief["wood"] < 0.1 * relief["leather"], relief
    slopes = np.arccos(mats["wood"].normal(u, v)[:, 2])
    assert np.median(slopes) < math.radians(3)

    def rotation_change(mat):
        # Retro-reflection (light = view) tilted 25 deg from the normal towards the fibre's
        # bitangent, then towards its tangent (the azimuth rotated by 90 deg): the diffuse part is
        # the same for both, so the change is the specular lobe's anisotropy.
        mp = mat.maps(u, v)
        keep = (mp["normal"][:, 2] > 0.995) & (mp["alpha"] < 0.2)
        n, t = mp["normal"][keep], mp["tangent"][keep]
        b = np.cross(n, t)
        c, s = math.cos(math.radians(25)), math.sin(math.radians(25))
        across, along = c * n + s * b, c * n + s * t
        uu, vv = u[keep], v[keep]
        f_across = mat.evaluate(uu, vv, across, across, shadows=False, parallax=False).sum(1)
        f_along = mat.evaluate(uu, vv, along, along, shadows=False, parallax=False).sum(1)
        return np.median((f_across - f_along) / f_along), keep.sum()

    change, count = rotation_change(mats["fibre"])
    assert count > 50 and change > 0.3, (change, count)
    change_iso, count = rotation_change(mats["leather"])
    assert count > 50 and abs(change_iso) < 0.02, (change_iso, count)


def test_params_api_and_pickle():
    mat = make_material("cloth", seed=5, size_mm=(20.0, 10.0), weave="plain", pitch_mm=0.5)
    assert mat.params["weave"] == "plain" and mat.params["pitch_mm"] == 0.5
    assert set(family_defaults("cloth")) == set(mat.params)
    import json
    json.dumps(mat.params)
    same = pickle.loads(pickle.dumps(mat))
    u = v = np.array([1.0, 4.0])
    l, o = dirs(20, 0), dirs(30, 90)
    np.testing.assert_array_equal(same.evaluate(u, v, l, o), mat.evaluate(u, v, l, o))
    rebuilt = Material("cloth", 5, (20.0, 10.0), {"weave": "plain", "pitch_mm": 0.5})
    assert rebuilt.params == mat.params
    with pytest.raises(BTFValueError, match="unknown parameter"):
        make_material("wood", bogus=1)
    with pytest.raises(BTFValueError, match="family"):
        make_material("marble")
    with pytest.raises(BTFValueError, match="size_mm"):
        make_material("wood", size_mm=(0, 5))
    with pytest.raises(BTFValueError, match="shape"):
        mat.evaluate(u, v, np.ones((3, 3)), dirs(0, 0))


def test_values_independent_of_cache_fill_order():
    # Tiles of the cached grid are filled lazily: which ones were filled first must not matter.
    u, v = np.array([3.3, 9.1]), np.array([4.2, 8.8])
    l, o = dirs(70, 250), dirs(55, 20)
    a = make_material("wallpaper", seed=3, size_mm=SMALL)
    b = make_material("wallpaper", seed=3, size_mm=SMALL)
    b.evaluate(np.array([12.0, 0.5]), np.array([0.5, 12.0]), l, o)   # fill other tiles first
    b.height(np.array([9.0]), np.array([4.0]))
    np.testing.assert_array_equal(a.evaluate(u, v, l, o), b.evaluate(u, v, l, o))
