"""Decoding: images, ABRDFs, triples and interpolated values agree; crops and index maps."""

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BTFValueError, colour
from btf_core.sampling import spherical_to_cartesian


@pytest.mark.parametrize("layout,model", [("dfmf", 11), ("dfmf", 0), ("dfmf", 1), ("dfmf", 9), ("fmf", 0)])
def test_image_abrdf_and_triples_agree(layout, model):
    btf = random_btf(layout=layout, colour_model=model, ks=(4, 3, 2) if layout == "dfmf" else (5,))
    img = btf.decode_image(light=7, view=3)
    assert img.shape == (6, 8, 3)
    ab = btf.decode_abrdf(x=5, y=2)
    assert ab.shape == (btf.n_views, btf.n_lights, 3)
    np.testing.assert_allclose(ab[3, 7], img[2, 5], rtol=1e-5, atol=1e-7)
    t = np.arange(48)
    np.testing.assert_allclose(btf.decode_values(t, 7, 3).reshape(6, 8, 3), img, rtol=1e-5, atol=1e-7)


def test_decoding_follows_the_published_model_11_formula():
    btf = random_btf(colour_model=11)
    t, light, view = 17, 4, 9
    row = view * btf.n_lights + light
    raw = [float(btf.factors[c].U[row].astype(np.float64) @ btf.factors[c].SxV[t].astype(np.float64)) for c in range(3)]
    y = np.exp(raw[0]) - 1e-5
    u, v = raw[1] * (y + 1e-5), raw[2] * (y + 1e-5)
    rgb = [y + 1.13983 * v, y - 0.39465 * u - 0.5806 * v, y + 2.03211 * u]
    np.testing.assert_allclose(btf.decode_values([t], [light], [view])[0], rgb, rtol=1e-5)


@pytest.mark.parametrize("model", [0, 1, 4, 9, 11, 12])
def test_colour_models_invert(model):
    rgb = np.random.default_rng(0).uniform(0.01, 2.0, (100, 3))
    np.testing.assert_allclose(colour.to_rgb(colour.from_rgb(rgb, model), model), rgb, rtol=1e-9, atol=1e-9)


def test_decode_at_reproduces_samples_and_interpolates_between_them():
    btf = random_btf(colour_model=0, level=2)
    L, V = btf.lights.vectors, btf.views.vectors
    # at texel centres and sampled directions: exact
    u = np.array([0.0, 3.0, 7.0])
    v = np.array([0.0, 2.0, 5.0])
    li, vi = np.array([0, 12, 40]), np.array([5, 0, 30])
    got = btf.decode_at(u, v, L[li], V[vi])
    want = btf.decode_values((v * 8 + u).astype(int), li, vi)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8)
    # half-way between two texels along x: the mean of both (RGB model is linear)
    mid = btf.decode_at([2.5], [1.0], L[[3]], V[[4]])
    ends = btf.decode_values([1 * 8 + 2, 1 * 8 + 3], [3, 3], [4, 4])
    np.testing.assert_allclose(mid[0], ends.mean(0), rtol=1e-6)
    # a direction between samples is a convex combination: within the samples' range
    d = spherical_to_cartesian(np.radians(30.0), np.radians(40.0))[None]
    val = btf.decode_at([3.0], [3.0], d, V[[0]])
    around = btf.decode_values(np.full(btf.n_lights, 27), np.arange(btf.n_lights), 0)
    assert np.all(val >= around.min(0) - 1e-9) and np.all(val <= around.max(0) + 1e-9)


def test_decode_at_beyond_the_outer_ring_and_below_the_horizon():
    btf = random_btf(colour_model=0, level=2)
    V = btf.views.vectors[[0]]
    grazing = spherical_to_cartesian(np.radians(85.0), 0.3)[None]
    below = np.array([[0.3, 0.1, -0.2]])
    clamp = btf.decode_at([1.0], [1.0], grazing, V)
    assert np.all(np.isfinite(clamp)) and np.any(clamp != 0)
    assert np.all(btf.decode_at([1.0], [1.0], grazing, V, beyond="zero") == 0)
    assert np.all(btf.decode_at([1.0], [1.0], below, V) == 0)


def test_crop_keeps_u_and_the_window_texels():
    btf = random_btf(width=8, height=6)
    c = btf.crop(2, 1, 4, 3)
    assert (c.width, c.height) == (4, 3)
    np.testing.assert_array_equal(c.decode_image(2, 5), btf.decode_image(2, 5)[1:4, 2:6])
    assert c.factors[0].U is btf.factors[0].U
    with pytest.raises(BTFValueError, match="does not fit"):
        btf.crop(6, 0, 4, 3)


def test_index_maps_compose_and_crop():
    sample = random_btf(width=4, height=3)
    rng = np.random.default_rng(5)
    a = sample.with_index_map(rng.integers(0, 12, 50), 10, 5)
    b = a.with_index_map(rng.integers(0, 50, 6), 3, 2)  # texels of a
    assert b.sample_width == 4 and np.asarray(b.index_map).max() < 12
    np.testing.assert_array_equal(b.decode_image(1, 1).reshape(-1, 3),
                                  sample.decode_image(1, 1).reshape(-1, 3)[np.asarray(b.index_map)])
    c = a.crop(1, 1, 3, 2)
    np.testing.assert_array_equal(c.decode_image(0, 2), a.decode_image(0, 2)[1:3, 1:4])
    m = a.materialise()
    assert m.index_map is None
    np.testing.assert_array_equal(m.decode_image(6, 6), a.decode_image(6, 6))


def test_bad_indices_and_index_maps_are_errors():
    btf = random_btf()
    with pytest.raises(BTFValueError, match="out of range"):
        btf.decode_image(btf.n_lights, 0)
    with pytest.raises(BTFValueError, match="outside"):
        btf.decode_abrdf(8, 0)
    with pytest.raises(BTFValueError, match="index_map"):
        btf.with_index_map(np.array([0, 48]), 2, 1)


def test_decode_image_at_matches_decode_at_on_texel_centres():
    btf = random_btf(colour_model=0, level=2)
    L, V = btf.lights.vectors, btf.views.vectors
    np.testing.assert_allclose(btf.decode_image_at(L[9], V[3]), btf.decode_image(9, 3), rtol=1e-6, atol=1e-7)
    ld = spherical_to_cartesian(np.radians(33.0), np.radians(20.0))
    vd = spherical_to_cartesian(np.radians(12.0), np.radians(-70.0))
    img = btf.decode_image_at(ld, vd)
    yy, xx = np.mgrid[0:btf.height, 0:btf.width]
    m = xx.size
    ref = btf.decode_at(xx.ravel(), yy.ravel(), np.tile(ld, (m, 1)), np.tile(vd, (m, 1)))
    np.testing.assert_allclose(img.reshape(-1, 3), ref, rtol=1e-5, atol=1e-6)
