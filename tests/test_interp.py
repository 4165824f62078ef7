"""Tests of btf_core.interp: direction (barycentric), texel (bilinear) and combined BTF weights."""

from __future__ import annotations

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.interp import DirectionInterpolator, bilinear_texels, combine_weights, parabolic_projection
from btf_core.sampling import dome1, small_sampling, spherical_to_cartesian

SAMPLINGS = [dome1(), small_sampling(0), small_sampling(1), small_sampling(2)]
IDS = [s.name for s in SAMPLINGS]


def dense(idx, w, n):
    """(m, n) dense weight matrix from sparse (m, k) indices / weights (duplicates summed)."""
    out = np.zeros((idx.shape[0], n))
    np.add.at(out, (np.repeat(np.arange(idx.shape[0]), idx.shape[1]), idx.ravel()), w.ravel())
    return out


def hemisphere(rng, m, theta_max_deg, theta_min_deg=0.0):
    """m directions uniform in solid angle with theta in [theta_min, theta_max] degrees."""
    z = rng.uniform(np.cos(np.radians(theta_max_deg)), np.cos(np.radians(theta_min_deg)), m)
    phi = rng.uniform(-np.pi, np.pi, m)
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def outer_ring(sampling):
    return np.flatnonzero(np.isclose(sampling.theta, sampling.theta.max()))


# --- parabolic projection ---------------------------------------------------------------------

def test_parabolic_projection_radius_and_azimuth():
    theta = np.radians([0.0, 30.0, 60.0, 89.0])
    phi = np.radians([0.0, 40.0, -120.0, 170.0])
    p = parabolic_projection(spherical_to_cartesian(theta, phi))
    assert p.shape == (4, 2)
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), np.tan(theta / 2), atol=1e-15)
    np.testing.assert_allclose(np.arctan2(p[1:, 1], p[1:, 0]), phi[1:], atol=1e-12)
    assert parabolic_projection(np.zeros((2, 5, 3)) + [0, 0, 1]).shape == (2, 5, 2)
    with pytest.raises(BTFValueError):
        parabolic_projection(np.ones((4, 2)))


# --- DirectionInterpolator: inside the hull ---------------------------------------------------

@pytest.mark.parametrize("sampling", SAMPLINGS, ids=IDS)
def test_exact_at_sample_directions(sampling):
    interp = DirectionInterpolator(sampling.vectors)
    n = sampling.count
    for scale in (1.0, 3.7):  # queries need not be unit length
        idx, w = interp.weights(scale * sampling.vectors)
        assert idx.shape == (n, 3) and w.shape == (n, 3)
        assert idx.dtype == np.int64 and w.dtype == np.float64
        # Exactly one weight of exactly 1, on the sample's own index; the others exactly 0.
        assert np.array_equal(dense(idx, w, n), np.eye(n))
        assert np.all(np.sum(w == 1.0, axis=1) == 1)
        assert np.all(np.sum(w == 0.0, axis=1) == 2)


def test_accepts_sampling_object_and_keeps_leading_shape():
    s = small_sampling(1)
    a = DirectionInterpolator(s)
    b = DirectionInterpolator(s.vectors)
    assert a.count == 19
    q = hemisphere(np.random.default_rng(1), 10, 60).reshape(2, 5, 3)
    ia, wa = a.weights(q)
    ib, wb = b.weights(q.reshape(-1, 3))
    assert ia.shape == (2, 5, 3) and wa.shape == (2, 5, 3)
    assert np.array_equal(ia.reshape(-1, 3), ib) and np.array_equal(wa.reshape(-1, 3), wb)


@pytest.mark.parametrize("sampling,theta_max", [(SAMPLINGS[0], 74.0), (SAMPLINGS[1], 39.0),
                                                 (SAMPLINGS[2], 67.0), (SAMPLINGS[3], 72.5)], ids=IDS)
def test_random_inside_weights_and_linear_precision(sampling, theta_max):
    rng = np.random.default_rng(12345)
    interp = DirectionInterpolator(sampling.vectors)
    q = hemisphere(rng, 2000, theta_max)
    q *= rng.uniform(0.2, 5.0, (q.shape[0], 1))  # non-unit queries
    p_query = parabolic_projection(q / np.linalg.norm(q, axis=1, keepdims=True))
    # The chosen theta_max keeps every query inside the hull (the outer ring's polygon).
    assert np.all(interp.triangulation.find_simplex(p_query) >= 0)

    idx, w = interp.weights(q)
    assert np.all(w >= 0.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all((idx >= 0) & (idx < sampling.count))
    assert np.unique(idx).size > 3  # many triangles were visited, not one
    # Barycentric interpolation reproduces affine functions of the parabolic coordinates; a
    # wrong triangle (with clipped weights) or wrong weights would move the point.
    recon = np.einsum("mk,mkj->mj", w, interp.points[idx])
    np.testing.assert_allclose(recon, p_query, atol=1e-12)
    f = 0.3 + interp.points @ np.array([1.7, -2.2])
    np.testing.assert_allclose(np.sum(w * f[idx], axis=1), 0.3 + p_query @ np.array([1.7, -2.2]), atol=1e-12)


def test_zenith_and_inner_ring_neighbours():
    s = dome1()
    interp = DirectionInterpolator(s)
    # A query between the zenith and the first ring (theta 11 deg) uses the zenith and two
    # adjacent ring-1 samples (indices 1..6), straddling the query's azimuth.
    q = spherical_to_cartesian(np.radians(3.0), np.radians(30.0))[None]
    idx, w = interp.weights(q)
    assert sorted(idx[0].tolist()) == [0, 1, 2]  # ring 1 has samples at 15 and 75 deg
    assert w[0][idx[0] == 0][0] > 0.5


# --- DirectionInterpolator: outside the hull ------------------------------------------------

@pytest.mark.parametrize("sampling", [SAMPLINGS[0], SAMPLINGS[3]], ids=IDS[::3])
def test_clamp_beyond_outer_ring_uses_outer_ring_and_nearest_boundary_point(sampling):
    rng = np.random.default_rng(7)
    interp = DirectionInterpolator(sampling)
    ring = outer_ring(sampling)
    q = hemisphere(rng, 400, 89.9, 75.5)
    idx, w = interp.weights(q, beyond="clamp")
    assert np.all(w >= 0.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(np.isin(idx[w > 0], ring))
    assert np.all(np.sum(w > 0, axis=1) <= 2)

    # The clamped point must be the nearest point of the boundary polygon: compare with a
    # brute-force search over a dense sampling of the outer-ring polygon (ordered by azimuth).
    order = ring[np.argsort(sampling.phi[ring])]
    poly = interp.points[order]
    edges = np.roll(poly, -1, axis=0) - poly
    t = np.linspace(0.0, 1.0, 101)[:, None, None]
    boundary = (poly[None] + t * edges[None]).reshape(-1, 2)
    spacing = np.max(np.linalg.norm(edges, axis=1)) / 100
    p = parabolic_projection(q)
    clamped = np.einsum("mk,mkj->mj", w, interp.points[idx])
    got = np.linalg.norm(p - clamped, axis=1)
    brute = np.min(np.linalg.norm(p[:, None, :] - boundary[None], axis=2), axis=1)
    assert np.all(got <= brute + 1e-12)
    assert np.all(got >= brute - spacing)


def test_clamp_radially_outside_a_vertex_and_an_edge_midpoint():
    s = dome1()
    interp = DirectionInterpolator(s)
    ring = outer_ring(s)  # 24 directions at 75 deg, 15 deg apart
    k = ring[5]
    # Straight out from an outer sample: the nearest boundary point is that sample.
    q = spherical_to_cartesian(np.radians(85.0), s.phi[k])[None]
    idx, w = interp.weights(q)
    assert np.array_equal(dense(idx, w, s.count)[0], np.eye(s.count)[k])
    # Out from the middle of an edge: half of each end.
    q = spherical_to_cartesian(np.radians(85.0), s.phi[k] + np.radians(7.5))[None]
    idx, w = interp.weights(q)
    d = dense(idx, w, s.count)[0]
    np.testing.assert_allclose(d[[k, k + 1]], [0.5, 0.5], atol=1e-12)
    assert np.count_nonzero(d) == 2


def test_clamp_is_continuous_across_the_hull_boundary():
    s = dome1()
    interp = DirectionInterpolator(s)
    theta = np.radians(np.linspace(73.0, 78.0, 501))
    for phi_deg in (3.3, 41.0, -100.0):
        q = spherical_to_cartesian(theta, np.radians(phi_deg))
        inside = interp.triangulation.find_simplex(parabolic_projection(q)) >= 0
        assert inside[0] and not inside[-1]  # the path does cross the boundary
        d = dense(*interp.weights(q, beyond="clamp"), s.count)
        assert np.max(np.abs(np.diff(d, axis=0))) < 0.02
        # Just either side of the crossing, the weights agree closely.
        lo, hi = np.radians(73.0), np.radians(78.0)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            pm = parabolic_projection(spherical_to_cartesian(mid, np.radians(phi_deg)))[None]
            lo, hi = (mid, hi) if interp.triangulation.find_simplex(pm)[0] >= 0 else (lo, mid)
        pair = spherical_to_cartesian(np.array([lo - 1e-9, hi + 1e-9]), np.radians(phi_deg))
        dp = dense(*interp.weights(pair), s.count)
        np.testing.assert_allclose(dp[0], dp[1], atol=1e-6)


def test_zero_mode_outside_and_same_as_clamp_inside():
    s = dome1()
    interp = DirectionInterpolator(s)
    rng = np.random.default_rng(3)
    q = np.concatenate([hemisphere(rng, 300, 74.0), hemisphere(rng, 300, 89.0, 76.0)])
    inside = interp.triangulation.find_simplex(parabolic_projection(q)) >= 0
    assert inside[:300].all() and not inside[300:].any()
    iz, wz = interp.weights(q, beyond="zero")
    ic, wc = interp.weights(q, beyond="clamp")
    assert np.all(wz[300:] == 0.0)
    assert np.all((iz >= 0) & (iz < s.count))
    assert np.array_equal(iz[:300], ic[:300]) and np.array_equal(wz[:300], wc[:300])
    np.testing.assert_allclose(wc[300:].sum(axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("beyond", ["clamp", "zero"])
def test_below_horizon_gets_zero_weights(beyond):
    interp = DirectionInterpolator(dome1())
    q = np.array([[1.0, 0.0, 0.0],          # on the horizon
                  [0.3, -0.2, -0.5],        # below
                  [0.0, 0.0, -1.0],         # nadir (projection would divide by zero)
                  [0.0, 0.0, 0.0],          # no direction at all
                  [0.0, 0.0, 1.0]])         # control: the zenith
    with np.errstate(all="raise"):
        idx, w = interp.weights(q, beyond=beyond)
    assert np.all(w[:4] == 0.0)
    assert np.all((idx >= 0) & (idx < 151))
    assert np.array_equal(dense(idx[4:], w[4:], 151)[0], np.eye(151)[0])


def test_bad_queries_and_mode():
    interp = DirectionInterpolator(small_sampling(0))
    with pytest.raises(BTFValueError, match="beyond"):
        interp.weights([[0.0, 0.0, 1.0]], beyond="extrapolate")
    with pytest.raises(BTFValueError, match="finite"):
        interp.weights([[np.nan, 0.0, 1.0]])
    with pytest.raises(BTFValueError, match="shape"):
        interp.weights([[0.0, 1.0]])
    idx, w = interp.weights(np.zeros((0, 3)))
    assert idx.shape == (0, 3) and w.shape == (0, 3)


# --- DirectionInterpolator: construction ----------------------------------------------------

@pytest.mark.parametrize("dirs,msg", [
    (np.zeros((0, 3)), "at least 3"),
    ([[0.0, 0.0, 1.0]], "at least 3"),
    ([[0.0, 0.0, 1.0], [0.5, 0.0, 0.8]], "at least 3"),
    # One azimuth plane (phi = 0 and pi): collinear through the origin of the parabolic plane.
    (spherical_to_cartesian(np.radians([40.0, 0.0, 20.0, 60.0]), np.radians([180.0, 0.0, 0.0, 0.0])), "collinear"),
    # One direction repeated.
    (np.tile([0.2, 0.1, 0.9], (5, 1)), "collinear"),
    (np.ones((4, 2)), "shape"),
    ([[0.0, 0.0, 1.0], [0.5, 0.0, 0.8], [0.0, 0.5, -0.8]], "horizon"),
    ([[0.0, 0.0, 1.0], [0.5, 0.0, 0.8], [0.0, 0.0, 0.0]], "zero-length"),
    ([[0.0, 0.0, 1.0], [0.5, 0.0, 0.8], [0.0, np.inf, 0.3]], "finite"),
])
def test_degenerate_or_invalid_directions_raise(dirs, msg):
    with pytest.raises(BTFValueError, match=msg):
        DirectionInterpolator(dirs)


def test_three_directions_make_one_triangle():
    dirs = spherical_to_cartesian(np.radians([0.0, 40.0, 40.0]), np.radians([0.0, 0.0, 90.0]))
    interp = DirectionInterpolator(dirs)
    assert np.array_equal(dense(*interp.weights(dirs), 3), np.eye(3))
    centroid = interp.points.mean(axis=0)
    # Lift the centroid back to the sphere (inverse parabolic map) and query it.
    r2 = centroid @ centroid
    q = np.append(2 * centroid, 1.0 - r2) / (1.0 + r2)
    idx, w = interp.weights(q[None])
    np.testing.assert_allclose(dense(idx, w, 3)[0], [1 / 3, 1 / 3, 1 / 3], atol=1e-12)
    idx, w = interp.weights(spherical_to_cartesian(np.radians(60.0), np.radians(-90.0))[None])
    # Outside the single triangle, clamping lands on its boundary: here its corner at the zenith.
    assert np.array_equal(dense(idx, w, 3)[0], [1.0, 0.0, 0.0])


# --- bilinear_texels ------------------------------------------------------------------------

W, H = 7, 5  # deliberately not square, so swapped width/height would show


@pytest.mark.parametrize("wrap", [False, True])
def test_bilinear_exact_at_texel_centres(wrap):
    rr, cc = np.mgrid[0:H, 0:W]
    idx, w = bilinear_texels(cc.ravel().astype(float), rr.ravel().astype(float), W, H, wrap=wrap)
    assert idx.shape == (W * H, 4) and idx.dtype == np.int64 and w.dtype == np.float64
    assert np.all(np.sum(w == 1.0, axis=1) == 1)
    assert np.array_equal(dense(idx, w, W * H), np.eye(W * H))  # row-major: index = row * W + col


@pytest.mark.parametrize("wrap", [False, True])
def test_bilinear_reproduces_affine_function_in_interior(wrap):
    rng = np.random.default_rng(11)
    rr, cc = np.mgrid[0:H, 0:W]
    image = (2.0 + 3.0 * cc - 0.5 * rr).ravel()
    u = rng.uniform(0.0, W - 1.0, 1000)
    v = rng.uniform(0.0, H - 1.0, 1000)
    idx, w = bilinear_texels(u, v, W, H, wrap=wrap)
    assert np.all(w >= 0.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(w * image[idx], axis=1), 2.0 + 3.0 * u - 0.5 * v, atol=1e-12)


def test_bilinear_order_of_the_four_texels():
    idx, w = bilinear_texels([1.5], [2.25], W, H)
    assert idx.tolist() == [[2 * W + 1, 2 * W + 2, 3 * W + 1, 3 * W + 2]]
    np.testing.assert_allclose(w, [[0.375, 0.375, 0.125, 0.125]])
    # Row 0 is the top row: v = 0 only touches indices of the first row.
    idx, w = bilinear_texels([2.5], [0.0], W, H)
    assert np.all(idx[w > 0] < W)


def test_bilinear_clamp_to_edge():
    u = np.array([-0.7, -5.0, W - 1 + 0.3, W + 10.0, 2.5, 2.5])
    v = np.array([1.0, 1.0, 3.0, 3.0, -0.4, H - 1 + 0.6])
    d = dense(*bilinear_texels(u, v, W, H, wrap=False), W * H)
    ref = dense(*bilinear_texels([0.0, 0.0, W - 1.0, W - 1.0, 2.5, 2.5],
                                 [1.0, 1.0, 3.0, 3.0, 0.0, H - 1.0], W, H), W * H)
    assert np.array_equal(d, ref)
    assert d[0, 1 * W + 0] == 1.0 and d[2, 3 * W + W - 1] == 1.0
    # A single-texel-wide image puts everything on that column.
    idx, w = bilinear_texels([0.3, -2.0], [0.5, 0.5], 1, H)
    assert np.all((idx == 0) | (idx == 1)) and np.allclose(w.sum(axis=1), 1.0)


def test_bilinear_wrap_around():
    rng = np.random.default_rng(5)
    # Beyond the last column, a tileable texture blends with the first column.
    idx, w = bilinear_texels([W - 1 + 0.25], [2.0], W, H, wrap=True)
    d = dense(idx, w, W * H)[0]
    np.testing.assert_allclose(d[[2 * W + W - 1, 2 * W + 0]], [0.75, 0.25])
    assert np.count_nonzero(d) == 2
    # Same at the top edge, between the last and the first row.
    d = dense(*bilinear_texels([3.0], [-0.25], W, H, wrap=True), W * H)[0]
    np.testing.assert_allclose(d[[(H - 1) * W + 3, 3]], [0.25, 0.75])
    # Periodicity: shifting by whole image sizes changes nothing.
    u = rng.uniform(-3 * W, 3 * W, 200)
    v = rng.uniform(-3 * H, 3 * H, 200)
    a = dense(*bilinear_texels(u, v, W, H, wrap=True), W * H)
    b = dense(*bilinear_texels(np.mod(u, W), np.mod(v, H), W, H, wrap=True), W * H)
    np.testing.assert_allclose(a, b, atol=1e-9)
    # Whereas clamping differs from wrapping there.
    c = dense(*bilinear_texels([W - 1 + 0.25], [2.0], W, H, wrap=False), W * H)[0]
    assert c[2 * W + W - 1] == 1.0 and c[2 * W] == 0.0


def test_bilinear_bad_arguments():
    with pytest.raises(BTFValueError, match="width"):
        bilinear_texels([0.0], [0.0], 0, 4)
    with pytest.raises(BTFValueError, match="height"):
        bilinear_texels([0.0], [0.0], 4, 2.5)
    with pytest.raises(BTFValueError, match="finite"):
        bilinear_texels([np.nan], [0.0], 4, 4)


# --- combine_weights ------------------------------------------------------------------------

def test_combine_weights_row_order_and_products():
    light_idx = np.array([[0, 1, 2], [4, 3, 0]])
    light_w = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    view_idx = np.array([[1, 0, 2], [2, 2, 1]])
    view_w = np.array([[0.6, 0.4, 0.0], [0.1, 0.2, 0.7]])
    rows, w = combine_weights(light_idx, light_w, view_idx, view_w, n_lights=5)
    assert rows.shape == (2, 9) and w.shape == (2, 9)
    assert rows.dtype == np.int64 and w.dtype == np.float64
    assert rows[0].tolist() == [5, 6, 7, 0, 1, 2, 10, 11, 12]  # view * 5 + light, light fastest
    np.testing.assert_allclose(w[0], [0.12, 0.18, 0.30, 0.08, 0.12, 0.20, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    # Gathering from a BTF whose row r holds (view, light) = divmod(r, 5) gives the blend.
    table_view, table_light = np.divmod(np.arange(3 * 5), 5)
    np.testing.assert_allclose(np.sum(w * table_view[rows], axis=1), np.sum(view_w * view_idx, axis=1))
    np.testing.assert_allclose(np.sum(w * table_light[rows], axis=1), np.sum(light_w * light_idx, axis=1))


def test_combine_with_direction_interpolator_at_samples():
    s = small_sampling(1)
    interp = DirectionInterpolator(s)
    li, lw = interp.weights(s.vectors[[3, 18]])
    vi, vw = interp.weights(s.vectors[[0, 7]])
    rows, w = combine_weights(li, lw, vi, vw, s.count)
    d = dense(rows, w, s.count * s.count)
    assert d[0, 0 * 19 + 3] == 1.0 and d[1, 7 * 19 + 18] == 1.0
    assert np.count_nonzero(d) == 2


def test_combine_weights_bad_arguments():
    ok = (np.zeros((2, 3), dtype=np.int64), np.ones((2, 3)) / 3)
    with pytest.raises(BTFValueError, match="shape"):
        combine_weights(*ok, np.zeros((3, 3), dtype=np.int64), np.ones((3, 3)), 4)
    with pytest.raises(BTFValueError, match="light indices"):
        combine_weights(np.full((2, 3), 4), ok[1], *ok, 4)
    with pytest.raises(BTFValueError, match="n_lights"):
        combine_weights(*ok, *ok, 0)
    with pytest.raises(BTFValueError, match="integers"):
        combine_weights(ok[1], ok[1], *ok, 4)
