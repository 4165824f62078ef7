"""Descriptors and constraint vectors (eq. 6-13) against direct, unvectorised implementations."""

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.extrapolate import constraints as con
from btf_core.extrapolate import descriptors as desc
from btf_core.prepare.colour_fit import lab_lightness


def _images(h=7, w=9, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(0.02, 0.8, (h, w, 3)).astype(np.float32) for _ in range(4)]


def _direct_c0(images, ws, wc):
    """eq. 6-11 written out texel by texel."""
    h, w = images[0].shape[:2]
    L = [[[0.0] * w for _ in range(h)] for _ in range(4)]
    for k in range(4):
        for y in range(h):
            for x in range(w):
                r, g, b = (float(c) for c in images[k][y, x])
                Y = 0.2126 * r + 0.7152 * g + 0.0722 * b
                L[k][y][x] = 116 * Y ** (1 / 3) - 16 if Y > (6 / 29) ** 3 else Y * (29 / 3) ** 3
    n1 = [[L[0][y][x] - L[2][y][x] for x in range(w)] for y in range(h)]
    n2 = [[L[3][y][x] - L[1][y][x] for x in range(w)] for y in range(h)]
    out = {}
    for n, name in ((n1, "n1"), (n2, "n2")):
        vals = [v for row in n for v in row]
        mean = sum(vals) / len(vals)
        std = (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5
        out[name] = [[(v - mean) / std for v in row] for row in n]
    c0 = {}
    for y in range(h):
        for x in range(w):
            vec = [ws * out["n1"][y][x], ws * out["n2"][y][x]]
            for k in range(4):
                vec += [wc * float(c) for c in images[k][y, x]]
            c0[(x, y)] = vec
    return c0


def _mirror(i, n):
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - i - 1
    return i


def test_c0_matches_direct_implementation():
    ims = _images()
    ws, wc = 1.5, 10.0
    direct = _direct_c0(ims, ws, wc)
    feats = con.texel_features(ims, desc.surface_descriptors(ims), ws, wc)
    h, w = ims[0].shape[:2]
    for (x, y), vec in direct.items():
        np.testing.assert_allclose(feats[y, x], vec, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("R", [0, 1, 2])
def test_window_vectors_match_direct_stacking(R):
    ims = _images(h=8, w=11, seed=R)
    ws, wc = 1.0, 10.0
    direct = _direct_c0(ims, ws, wc)
    feats = con.texel_features(ims, desc.surface_descriptors(ims), ws, wc)
    h, w = feats.shape[:2]
    # sample side: only texels with the full window, rows y-R..y+R, each x-R..x+R
    sample = con.sample_vectors(feats, R)
    cand = con.sample_candidates(w, h, R)
    assert sample.shape == ((w - 2 * R) * (h - 2 * R), 14 * (2 * R + 1) ** 2)
    for row, t in zip(sample, cand):
        x, y = t % w, t // w
        want = [v for dy in range(-R, R + 1) for dx in range(-R, R + 1) for v in direct[(x + dx, y + dy)]]
        np.testing.assert_allclose(row, want, rtol=1e-5, atol=1e-5)
    # target side: every texel, mirrored at the edges; also built in a band with a halo
    target = con.target_vectors(feats, R)
    top = 2
    band = con.target_vectors(feats[top:], R, 3, 5, halo=(top, h)) if 3 - R >= top else None
    for y in range(h):
        for x in range(w):
            want = [v for dy in range(-R, R + 1) for dx in range(-R, R + 1)
                    for v in direct[(_mirror(x + dx, w), _mirror(y + dy, h))]]
            np.testing.assert_allclose(target[y * w + x], want, rtol=1e-5, atol=1e-5)
    if band is not None:
        np.testing.assert_array_equal(band, target[3 * w:5 * w])


def test_band_must_cover_the_window():
    feats = np.zeros((6, 5, 14), np.float32)
    with pytest.raises(BTFValueError, match="not covered"):
        con.target_vectors(feats[2:], 1, 2, 4, halo=(2, 6))


def test_r_too_large_for_the_sample():
    with pytest.raises(BTFValueError, match="no sample texel has a full window"):
        con.sample_candidates(8, 6, 3)
    assert con.sample_candidates(8, 7, 3).tolist() == [3 * 8 + 3, 3 * 8 + 4]


def test_lightness_is_from_linear_rgb():
    ims = _images()
    raw = desc.raw_surface(ims)
    np.testing.assert_allclose(raw[..., 0], lab_lightness(ims[0]) - lab_lightness(ims[2]), atol=1e-9)
    np.testing.assert_allclose(raw[..., 1], lab_lightness(ims[3]) - lab_lightness(ims[1]), atol=1e-9)


def test_photometric_normals_recover_a_lambertian_surface():
    rng = np.random.default_rng(3)
    h, w = 16, 16
    n = rng.normal(0, 0.3, (h, w, 3))
    n[..., 2] = 1.0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.uniform(0.2, 0.9, (h, w, 3))
    L = desc.light_vectors([90, 0, -90, 180], 30.0)
    ims = [albedo * np.maximum(n @ l, 0)[..., None] for l in L]
    assert all((n @ l > 0).all() for l in L)  # no attached shadows: least squares is exact
    got = desc.raw_surface(ims, "normals", L)
    np.testing.assert_allclose(got, n[..., :2], atol=1e-9)
    with pytest.raises(BTFValueError, match="light directions"):
        desc.raw_surface(ims, "normals", None)


def test_moments_in_bands_equal_the_whole():
    rng = np.random.default_rng(1)
    x = rng.normal(3, 2, (1000, 2))
    m = desc.Moments(2)
    for s in range(0, 1000, 137):
        m.add(x[s:s + 137])
    np.testing.assert_allclose(m.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(m.std, x.std(0, ddof=1), rtol=1e-12)


def test_flat_images_are_an_error():
    flat = [np.full((4, 4, 3), 0.3, np.float32)] * 4
    with pytest.raises(BTFValueError, match="standard deviation"):
        desc.surface_descriptors(flat)
