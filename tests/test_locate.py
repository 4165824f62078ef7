"""Finding the sample in the prepared scans: NCC against a direct computation, sub-texel accuracy
of the affine placement against the synthetic truth, coarse-to-fine equal to the full search, and
"not found" where the patch is not in the scans."""

import numpy as np
import pytest

from btf_core.errors import BTFCancelled
from btf_core.extrapolate.locate import locate_sample, ncc_map, subtexel_peak
from btf_core.extrapolate.matching import btf_images, matching_lights
from btf_core.files import read
from btf_core.prepare.pipeline import ScanSet, read_scanset
from btf_core.synth.truth import load_truth


@pytest.fixture(scope="module")
def parts(capture):
    btf, ss = read(capture / "sample.btf"), read_scanset(capture / "prepared")
    return btf, ss, load_truth(capture), btf_images(btf, matching_lights(btf, ss.lamp_azimuths_deg))


def true_matrix(truth, ss) -> np.ndarray:
    """(2, 3) sample texel (i, j, 1) -> target texel (x, y), from the truth's target positions (the test
    may read the truth; the method may not)."""
    u, v = truth.target_positions_mm(ss.record)
    h, w = u.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    A = np.stack([jj.ravel(), ii.ravel(), np.ones(h * w)], 1)
    coef, *_ = np.linalg.lstsq(A, np.stack([u.ravel(), v.ravel()], 1), rcond=None)  # (x, y, 1) -> (u, v)
    M = np.vstack([coef.T, [0, 0, 1]])
    x0, y0, _, _ = truth.sample_region
    p = truth.pitch_mm
    S = np.array([[p, 0, (x0 + .5) * p], [0, p, (y0 + .5) * p], [0, 0, 1]])
    return (np.linalg.inv(M) @ S)[:2]


def test_ncc_map_equals_direct_correlation():
    rng = np.random.default_rng(1)
    img = rng.random((40, 50))
    t = img[7:19, 21:37] * 2.5 + 0.3  # gain and offset do not matter to NCC
    m = ncc_map(img, t)
    assert m.shape == (29, 35)
    y, x = np.unravel_index(np.argmax(m), m.shape)
    assert (y, x) == (7, 21) and m[y, x] == pytest.approx(1.0, abs=1e-9)
    for (yy, xx) in [(0, 0), (3, 30), (28, 34), (15, 2)]:
        direct = np.corrcoef(img[yy:yy + 12, xx:xx + 16].ravel(), t.ravel())[0, 1]
        assert m[yy, xx] == pytest.approx(direct, abs=1e-9)


def test_subtexel_peak_of_a_quadratic():
    yy, xx = np.mgrid[0:9, 0:9]
    score = -((xx - 4.3) ** 2) - 2 * (yy - 3.8) ** 2
    assert subtexel_peak(score, 4, 4) == pytest.approx((4.3, 3.8), abs=1e-9)


def test_finds_the_sample_to_a_fraction_of_a_texel(parts):
    btf, ss, truth, B = parts
    loc = locate_sample(B, ss)
    assert loc.found, loc.reason
    assert loc.score > 0.6 and loc.margin > 0.15
    T = true_matrix(truth, ss)
    jj, ii = np.mgrid[0:btf.height, 0:btf.width]
    x, y = loc.to_target(ii, jj)
    err = np.hypot(x - (T[0, 0] * ii + T[0, 1] * jj + T[0, 2]), y - (T[1, 0] * ii + T[1, 1] * jj + T[1, 2]))
    assert err.max() < 0.35, err.max()
    # the inverse map goes back
    i2, j2 = loc.to_sample(x, y)
    np.testing.assert_allclose(i2, ii, atol=1e-9)
    np.testing.assert_allclose(j2, jj, atol=1e-9)
    rec = loc.to_json()
    assert rec["found"] and len(rec["per_image"]) == 4 and abs(rec["rotation_deg"]) < 8


def test_coarse_to_fine_agrees_with_the_full_search(parts):
    _, ss, _, B = parts
    full, coarse = locate_sample(B, ss), locate_sample(B, ss, coarse_size=60)
    assert coarse.details["coarse_factor"] > 1 and coarse.found
    np.testing.assert_allclose(coarse.matrix, full.matrix, atol=0.05)


def test_not_found_where_the_patch_is_not_in_the_scans(parts):
    btf, ss, truth, B = parts
    T = true_matrix(truth, ss)
    top = int(np.floor(T[1, 2])) - 2  # every row above the patch
    assert top > btf.height  # the strip is large enough to hold a sample
    strip = ScanSet([im[:top] for im in ss.images], ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm, ss.record)
    loc = locate_sample(B, strip)
    assert not loc.found and loc.matrix is None and loc.origin is None
    assert "does not stand out" in loc.reason or "correlation" in loc.reason
    tiny = ScanSet([im[:10, :10] for im in ss.images], ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm, ss.record)
    assert "larger than the scans" in locate_sample(B, tiny).reason


def test_progress_and_cancel(parts):
    _, ss, _, B = parts
    seen = []
    locate_sample(B, ss, progress=lambda d, t: seen.append((d, t)))
    assert seen[-1][0] == seen[-1][1]
    with pytest.raises(BTFCancelled):
        locate_sample(B, ss, cancel=lambda: True)
