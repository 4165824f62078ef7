"""Anti-aliased resampling to the texel pitch and through affine maps (btf_core.prepare.resample)."""

import math
import time

import numpy as np
import pytest
from scipy import ndimage

from btf_core import BTFValueError
from btf_core.prepare.resample import prefilter_sigma, resample_affine, resample_to_pitch, texel_centres_px


def ramp(h, w, a=0.3, bx=0.01, by=-0.004):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return a + bx * x + by * y


def interior(centres, n, sigma):
    r = 1.0 + 6.0 * sigma  # the kernel's support
    return (centres - r >= 0) & (centres + r <= n - 1)


# -- resample_to_pitch -----------------------------------------------------------------------------


@pytest.mark.parametrize("dpi,pitch", [(300.0, 0.2), (254.0, 0.4), (1200.0, 0.19), (100.0, 0.05)])
def test_constant_stays_constant(dpi, pitch):
    img = np.full((120, 90, 3), 0.37, np.float32)
    out = resample_to_pitch(img, dpi, pitch, origin_px=(0.3, 1.7))
    assert out.dtype == np.float32 and out.shape[2] == 3
    np.testing.assert_allclose(out, 0.37, rtol=1e-6)


@pytest.mark.parametrize("dpi,pitch", [(300.0, 0.313), (254.0, 0.4), (100.0, 0.093)])  # 3.7x, 4x down; 2.7x up
def test_ramp_reproduced_in_interior(dpi, pitch):
    h, w = 200, 260
    img = ramp(h, w)
    origin = (1.25, 0.6)
    out = resample_to_pitch(img, dpi, pitch, origin_px=origin)
    s = pitch * dpi / 25.4
    cy = texel_centres_px(out.shape[0], dpi, pitch, origin[1])
    cx = texel_centres_px(out.shape[1], dpi, pitch, origin[0])
    want = 0.3 + 0.01 * cx[None, :] - 0.004 * cy[:, None]
    sig = prefilter_sigma(s)
    iy, ix = interior(cy, h, sig), interior(cx, w, sig)
    assert iy.sum() >= 5 and ix.sum() >= 5
    np.testing.assert_allclose(out[np.ix_(iy, ix)], want[np.ix_(iy, ix)], rtol=0, atol=1e-9)
    # Near the border the kernel is cut off: still within the ramp's range there.
    assert img.min() - 1e-12 <= out.min() and out.max() <= img.max() + 1e-12


@pytest.mark.parametrize("axis", [0, 1])
def test_antialiasing(axis):
    # A sinusoid at 0.8 of the input's Nyquist frequency, downsampled 4x: far above the output's Nyquist.
    n = 512
    t = np.arange(n)
    wave = np.sin(2 * np.pi * 0.4 * t + 0.3)
    img = 0.5 + 0.25 * (wave[:, None] if axis == 0 else wave[None, :]) * np.ones((n, n))
    out = resample_to_pitch(img, 254.0, 0.4)  # 4 px per texel
    assert out.shape == (128, 128)
    amp = np.abs(out[4:-4, 4:-4] - 0.5).max() / 0.25
    assert amp < 0.1, amp
    # Without the prefilter the same wave aliases (to 0.4 cycles per texel) with the response of
    # linear interpolation halfway between pixels, cos(0.4 pi) = 0.31: the check has teeth.
    raw = resample_to_pitch(img, 254.0, 0.4, antialias=0)
    assert np.abs(raw[4:-4, 4:-4] - 0.5).max() / 0.25 > 0.3
    # The mean (the energy at DC) is kept.
    assert abs(out.mean() - img.mean()) < 1e-3


def test_passband_and_mean_kept():
    # A slow wave (0.1 of the output's Nyquist frequency) keeps its amplitude; random detail keeps its mean.
    n = 800
    x = np.arange(n)
    img = 0.5 + 0.2 * np.sin(2 * np.pi * 0.0125 * x)[None, :] * np.ones((n, 1))
    out = resample_to_pitch(img, 254.0, 0.4)
    cx = texel_centres_px(out.shape[1], 254.0, 0.4)
    want = 0.5 + 0.2 * np.sin(2 * np.pi * 0.0125 * cx)
    ratio = np.abs(out[100, 10:-10] - 0.5).max() / np.abs(want[10:-10] - 0.5).max()
    assert 0.97 < ratio <= 1.0
    rnd = np.random.default_rng(0).random((400, 400))
    assert abs(resample_to_pitch(rnd, 254.0, 0.4).mean() - rnd.mean()) < 2e-3


def test_pitch_and_phase_convention():
    # 254 dpi = 10 px/mm, 0.4 mm texels = 4 x 4 px. A square over u = 1.2 ... 1.6 mm, v = 2.8 ... 3.2 mm
    # (pixels 12..15, 28..31) is texel (row 7, column 3) exactly.
    img = np.zeros((80, 60))
    img[28:32, 12:16] = 1.0
    out = resample_to_pitch(img, 254.0, 0.4)
    assert out.shape == (20, 15)
    assert np.unravel_index(np.argmax(out), out.shape) == (7, 3)
    assert out[6, 3] == pytest.approx(out[8, 3]) and out[7, 2] == pytest.approx(out[7, 4])
    # Grid moved 2 px right: the square now straddles texel columns 2 and 3 equally.
    sh = resample_to_pitch(img, 254.0, 0.4, origin_px=(2.0, 0.0))
    assert sh.shape == (20, 14)
    assert sh[7, 2] == pytest.approx(sh[7, 3]) and sh[7, 2] > sh[7, 1]
    # Fractional scale (600 dpi, 0.5 mm: 11.81 px per texel): a blob centred on texel (5, 9)'s centre,
    # (4.75, 2.75) mm, has its resampled centroid there.
    ppm = 600 / 25.4
    y, x = np.mgrid[0:250, 0:300]
    bx, by = 4.75 * ppm - 0.5, 2.75 * ppm - 0.5  # mm from the pixel edge -> pixel-centre coordinates
    blob = np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * 4.0 ** 2))
    out = resample_to_pitch(blob, 600.0, 0.5)
    assert np.unravel_index(np.argmax(out), out.shape) == (5, 9)
    ty, tx = np.mgrid[0:out.shape[0], 0:out.shape[1]]
    assert (out * tx).sum() / out.sum() == pytest.approx(9.0, abs=1e-3)
    assert (out * ty).sum() / out.sum() == pytest.approx(5.0, abs=1e-3)


def test_upsampling_interpolates_linearly():
    img = np.array([[0.0, 1.0], [2.0, 3.0]])
    out = resample_to_pitch(img, 25.4, 0.5)  # 1 px/mm, 0.5 mm texels: 2x up
    assert out.shape == (4, 4)
    cx = texel_centres_px(4, 25.4, 0.5)  # -0.25, 0.25, 0.75, 1.25
    np.testing.assert_allclose(cx, [-0.25, 0.25, 0.75, 1.25])
    # Inside the pixel centres: bilinear; outside (within the pixel area): the edge value's renormalised weight.
    np.testing.assert_allclose(out[1, 1:3], [0.5 + 0.25, 0.5 + 0.75])


def test_pitch_errors():
    img = np.zeros((40, 40))
    for kw in (dict(dpi=0, pitch_mm=0.1), dict(dpi=300, pitch_mm=-1), dict(dpi="x", pitch_mm=0.1)):
        with pytest.raises(BTFValueError, match="dpi"):
            resample_to_pitch(img, **kw)
    with pytest.raises(BTFValueError, match="texel column centres"):
        resample_to_pitch(img, 254.0, 0.4, out_shape=(5, 20))
    with pytest.raises(BTFValueError, match="at least one"):
        resample_to_pitch(img, 254.0, 10.0)
    with pytest.raises(BTFValueError, match="antialias"):
        resample_to_pitch(img, 254.0, 0.4, antialias=-1)


def test_pitch_speed():
    img = np.random.default_rng(0).random((2400, 2400, 3), dtype=np.float32)
    pitch = 2400 / 500 * 25.4 / 1200  # 4.8 px per texel at 1200 dpi
    best = math.inf
    for _ in range(2):
        t0 = time.perf_counter()
        out = resample_to_pitch(img, 1200.0, pitch)
        best = min(best, time.perf_counter() - t0)
    assert out.shape == (500, 500, 3) and out.dtype == np.float32
    print(f"resample_to_pitch 2400x2400x3 float32 -> 500x500: {best * 1e3:.0f} ms")
    assert best < 1.0


# -- resample_affine -------------------------------------------------------------------------------


@pytest.mark.parametrize("order", [1, 3])
def test_affine_identity(order):
    img = np.random.default_rng(1).random((40, 50, 3)).astype(np.float32)
    out, ok = resample_affine(img, np.eye(3), (40, 50), order=order)
    assert out.dtype == np.float32 and ok.all()
    np.testing.assert_allclose(out, img, atol=1e-5)


def test_affine_translation():
    h, w = 60, 80
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    f = lambda x, y: np.sin(0.11 * x + 0.05 * y) + 0.01 * x  # noqa: E731
    img = f(x, y)
    out, ok = resample_affine(img, [[1, 0, 2.5], [0, 1, 0]], (h, w))
    # Valid while x + 2.5 <= w - 1: columns 0 ... w - 4.
    assert ok[:, : w - 3].all() and not ok[:, w - 3:].any()
    assert np.all(out[:, w - 3:] == 0.0)
    np.testing.assert_allclose(out[4:-4, 4:w - 6], f(x + 2.5, y)[4:-4, 4:w - 6], atol=2e-4)
    np.testing.assert_allclose(out[:, : w - 3], ndimage.shift(img, (0, -2.5), order=3, mode="nearest")[:, : w - 3],
                               atol=1e-9)
    # A whole-pixel shift is an exact shift of the array.
    out2, ok2 = resample_affine(img, [[1, 0, 2.0], [0, 1, 0]], (h, w), fill=-1.0)
    np.testing.assert_allclose(out2[:, : w - 2], img[:, 2:], atol=1e-12)
    assert ok2[:, : w - 2].all() and np.all(out2[:, w - 2:] == -1.0)


def test_affine_valid_mask_rotation():
    h, w = 50, 70
    img = np.ones((h, w))
    a = math.radians(30)
    c, s = math.cos(a), math.sin(a)
    m = np.array([[c, -s, 20.0], [s, c, -15.0]])
    out, ok = resample_affine(img, m, (60, 60), fill=np.nan)
    y, x = np.mgrid[0:60, 0:60]
    xi, yi = c * x - s * y + 20, s * x + c * y - 15
    want = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
    edge = (np.abs(xi) < 1e-6) | (np.abs(xi - (w - 1)) < 1e-6) | (np.abs(yi) < 1e-6) | (np.abs(yi - (h - 1)) < 1e-6)
    np.testing.assert_array_equal(ok[~edge], want[~edge])  # exactly on an edge: within round-off either way
    assert 0.2 < ok.mean() < 0.9
    np.testing.assert_allclose(out[ok], 1.0, atol=1e-9)
    assert np.isnan(out[~ok]).all()


def test_affine_ramp_and_antialiasing():
    img = ramp(400, 400)
    m = np.array([[4.0, 0.0, 10.0], [0.0, 4.0, 6.0]])
    out, ok = resample_affine(img, m, (80, 80), order=1)
    y, x = np.mgrid[0:80, 0:80]
    np.testing.assert_allclose(out[5:-5, 5:-5], (0.3 + 0.01 * (4 * x + 10) - 0.004 * (4 * y + 6))[5:-5, 5:-5],
                               atol=1e-9)
    t = np.arange(400)
    wave = 0.5 + 0.25 * np.sin(2 * np.pi * 0.4 * t)[None, :] * np.ones((400, 1))
    out, ok = resample_affine(wave, m, (80, 80))
    assert np.abs(out[5:-5, 5:-5] - 0.5).max() / 0.25 < 0.1
    raw, _ = resample_affine(wave, m, (80, 80), prefilter_scale=1.0)  # prefilter off: aliases
    assert np.abs(raw[5:-5, 5:-5] - 0.5).max() / 0.25 > 0.5


def test_affine_errors():
    img = np.zeros((10, 10))
    with pytest.raises(BTFValueError, match="matrix"):
        resample_affine(img, np.eye(2), (5, 5))
    with pytest.raises(BTFValueError, match="order"):
        resample_affine(img, np.eye(3), (5, 5), order=2)
    with pytest.raises(BTFValueError, match="prefilter_scale"):
        resample_affine(img, np.eye(3), (5, 5), prefilter_scale=0)
    out, ok = resample_affine(img, [[1, 0, 100], [0, 1, 0]], (5, 5), fill=3.0)
    assert not ok.any() and np.all(out == 3.0)
