"""The precision floor under the reported residual: calibrated on noise, honest on small scans."""

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from btf_core.prepare import precision
from btf_core.prepare import register as reg_mod

from conftest import make_capture

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_registration import true_error  # noqa: E402


def texture(rng, n=128, blur_px=1.5):
    return cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), blur_px)


def ecc_worst_corner_px(a, b):
    """Worst corner error of ECC's affine between two noisy copies of one image (truth: identity)."""
    fa, fb = reg_mod._feature(a, "gradient"), reg_mod._feature(b, "gradient")
    _, w = cv2.findTransformECC(fa, fb, np.eye(2, 3, dtype=np.float32), cv2.MOTION_AFFINE,
                                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-7), None, 3)
    n = a.shape[0]
    pts = np.array([[10, 10, 1], [n - 11, 10, 1], [10, n - 11, 1], [n - 11, n - 11, 1]], float).T
    return float(np.sqrt(((w.astype(float) @ pts - pts[:2]) ** 2).sum(0)).max())


@pytest.mark.parametrize("noise", [0.002, 0.01])
def test_the_bound_agrees_with_the_spread_of_ecc_on_noise(noise):
    rng = np.random.default_rng(1)
    base = texture(rng)
    errors, bounds = [], []
    for _ in range(12):
        a = base + noise * rng.standard_normal(base.shape).astype(np.float32)
        b = base + noise * rng.standard_normal(base.shape).astype(np.float32)
        errors.append(ecc_worst_corner_px(a, b))
        bounds.append(precision.affine_precision_px(a, b, np.ones(a.shape, bool)))
    # a two-sigma figure: most trials lie below it, and it is not a wild overestimate
    assert np.mean(np.array(errors) <= np.array(bounds)) >= 0.5, (errors, bounds)
    assert np.median(bounds) <= 4 * np.percentile(errors, 90), (errors, bounds)


def test_the_bound_grows_with_noise_and_with_a_smaller_area():
    rng = np.random.default_rng(2)
    base = texture(rng)
    full = np.ones(base.shape, bool)
    figures = [precision.affine_precision_px(base, base + s * rng.standard_normal(base.shape).astype(np.float32),
                                             full) for s in (0.001, 0.004, 0.016)]
    assert figures[0] < figures[1] < figures[2]
    noisy = base + 0.004 * rng.standard_normal(base.shape).astype(np.float32)
    small = np.zeros(base.shape, bool)
    small[40:88, 40:88] = True
    assert precision.affine_precision_px(base, noisy, small) > 2 * precision.affine_precision_px(base, noisy, full)


def test_a_smooth_misfit_counts_as_few_samples():
    rng = np.random.default_rng(3)
    mask = np.ones((96, 96), bool)
    white = rng.standard_normal(mask.shape)
    smooth = cv2.GaussianBlur(white, (0, 0), 2.0)
    assert precision.correlation_area_px(white, mask) < 2.0
    assert precision.correlation_area_px(smooth, mask) > 10.0


def test_too_little_to_measure_is_nan():
    rng = np.random.default_rng(4)
    a = texture(rng, 64)
    tiny = np.zeros(a.shape, bool)
    tiny[:10, :10] = True
    assert np.isnan(precision.affine_precision_px(a, a, tiny))
    flat = np.full((64, 64), 0.5, np.float32)
    assert np.isnan(precision.affine_precision_px(flat, flat, np.ones(flat.shape, bool)))


def test_a_small_cloth_filling_the_scan_reports_a_residual_that_bounds_its_error(tmp_path):
    # 16 mm at 300 dpi: the corner boxes read 0.12-0.16 px where the opposite scan was 0.51 px off.
    cap = make_capture(tmp_path / "cloth", "cloth", fill=True)
    truth = json.loads((cap / "truth.json").read_text())
    rec = json.loads((cap / "prepared" / "scanset.json").read_text())
    for k in (1, 2, 3):
        reg = rec["registration"][k]
        _, worst = true_error(truth, rec, k)
        assert reg["residual_px"] >= 0.5 * worst, (k, reg["residual_px"], worst)
        assert reg["residual_px"] >= reg["details"]["precision_px"] > 0


def test_on_a_carrier_the_print_sets_the_floor(tmp_path):
    cap = make_capture(tmp_path / "leather", fiducial=True)
    truth = json.loads((cap / "truth.json").read_text())
    rec = json.loads((cap / "prepared" / "scanset.json").read_text())
    for k in (1, 2, 3):
        reg = rec["registration"][k]
        assert reg["method"] == "fiducial"
        assert reg["residual_px"] >= 0.5 * true_error(truth, rec, k)[1]
        assert 0 < reg["details"]["precision_px"] <= reg_mod.MAX_RESIDUAL_PX
