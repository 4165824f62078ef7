"""Ground-truth metrics: the oracle, baselines, invariances, contrast and MS-SSIM."""

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from btf_core.errors import BTFValueError
from btf_core.evaluate import (BTFTruth, Oracle, baseline_maps, contrast_pairs, decode_pairs, decode_rows, evaluate,
                               image_metrics, specular_mask)
from btf_core.metrics import highpass_std, ms_ssim
from btf_core.model import Factor
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset
from btf_core.synth.truth import load_truth

from conftest import random_btf


@pytest.fixture(scope="module")
def setup(capture):
    btf, ss, truth = read(capture / "sample.btf"), read_scanset(capture / "prepared"), load_truth(capture)
    u, v = truth.target_positions_mm(ss.record)
    return btf, ss, truth, u, v


def test_oracle_is_never_worse_than_any_method(setup):
    btf, ss, truth, u, v = setup
    H, W = u.shape
    methods = baseline_maps(btf, W, H)
    for name, p in (("paper", ExtrapolationParams()), ("colour only", ExtrapolationParams(ws=0, wc=1)),
                    ("surface only", ExtrapolationParams(ws=1, wc=0)), ("R0", ExtrapolationParams(R=0))):
        methods[name] = extrapolate(btf, ss, p).index_map.reshape(-1)
    r = evaluate(btf, methods, truth, u, v, n_texels=200)
    for name, m in r["methods"].items():
        assert m["rmse"] >= r["oracle"]["rmse"] and r["ratio_to_oracle"][name] >= 1.0, name
    # and per texel: no copied texel is nearer to the truth than the oracle's
    tex = r["texel_subset"][:20]
    tv = truth.values_mm(u.reshape(-1)[tex], v.reshape(-1)[tex], btf.lights.vectors, btf.views.vectors)
    tv = tv.reshape(len(tex), btf.n_rows, 3)
    every = decode_rows(btf, np.arange(btf.n_texels))
    for i in range(len(tex)):
        d = ((every - tv[i]) ** 2).sum(axis=(1, 2))
        assert d[r["oracle_index"][i]] == pytest.approx(d.min(), rel=1e-9)
    # the paper's method is much better than the baselines on leather
    assert r["methods"]["paper"]["rmse"] < 0.8 * r["methods"]["tiled"]["rmse"]


def test_tiling_against_its_own_tiled_truth_is_exact():
    btf = random_btf(width=6, height=5, ks=(3, 2, 2), level=1, colour_model=1, dtype=np.float32)
    W, H = 15, 11
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    u, v = (jj + 0.5) * btf.pitch_mm, (ii + 0.5) * btf.pitch_mm
    maps = baseline_maps(btf, W, H)
    r = evaluate(btf, maps, BTFTruth(btf), u, v, n_texels=None)
    assert r["methods"]["tiled"]["rmse"] < 1e-6 and r["oracle"]["rmse"] < 1e-6
    assert r["methods"]["random"]["rmse"] > 1e-3
    assert r["texels"] == W * H


def test_metrics_do_not_depend_on_texel_order(setup):
    btf, ss, truth, u, v = setup
    H, W = 12, 10  # a small target: every texel counts
    uu, vv = u[:H, :W], v[:H, :W]
    tiled = baseline_maps(btf, W, H)["tiled"]
    perm = np.random.default_rng(1).permutation(W * H)
    a = evaluate(btf, {"m": tiled}, truth, uu, vv, n_texels=None)
    b = evaluate(btf, {"m": tiled[perm]}, truth, uu.reshape(-1)[perm].reshape(H, W), vv.reshape(-1)[perm].reshape(H, W),
                 n_texels=None)
    for key in ("rmse", "log_rmse", "rmse_specular", "rmse_diffuse"):
        assert a["methods"]["m"][key] == pytest.approx(b["methods"]["m"][key], rel=1e-9)
    assert a["oracle"]["rmse"] == pytest.approx(b["oracle"]["rmse"], rel=1e-9)


def test_oracle_of_a_log_model_uses_the_factor_space():
    btf = random_btf(width=5, height=4, ks=(3, 2, 2), level=1, colour_model=11, dtype=np.float32)
    o = Oracle(btf)
    assert not o.exact and "factor" in o.space
    vals = decode_rows(btf, np.arange(btf.n_texels))
    assert (o.nearest(vals[[3, 7]]) == [3, 7]).all()


def test_specular_mask():
    btf = random_btf(level=2)
    m = specular_mask(btf).reshape(btf.n_views, btf.n_lights)
    L, V = btf.lights.vectors, btf.views.vectors
    top = int(np.argmax(V[:, 2]))
    assert m[top, int(np.argmax(L[:, 2]))]  # light and view at the normal: the mirror configuration
    assert not m[top, int(np.argmin(L[:, 2]))]


def test_cli(capture, tmp_path):
    import json
    import subprocess
    import sys
    out = tmp_path / "full.btf"
    base = [sys.executable, "-m", "btf_core"]
    r = subprocess.run([*base, "extrapolate", "--btf", str(capture / "sample.btf"), "--scans",
                        str(capture / "prepared"), "-R", "0", "-o", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    js = tmp_path / "eval.json"
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "64", "--json", str(js),
                        "--render", "96x96"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads(js.read_text())
    assert rec["texels"] == 64
    assert set(rec["methods"]) == {"extrapolated", "tiled", "random", "colour only", "surface only"}
    assert rec["ratio_to_oracle"]["extrapolated"] < rec["ratio_to_oracle"]["tiled"]
    assert "oracle" in r.stdout and "extrapolated" in r.stdout
    ren = rec["rendering"]
    assert ren["extrapolated"]["ssim"] > ren["tiled"]["ssim"] and ren["extrapolated"]["psnr_db"] > 10
    # a contrast for every method, the oracle and the baselines included, on the top view and the cylinder
    for m in [rec["oracle"], *rec["methods"].values()]:
        assert 0 < m["contrast"] < 3
    assert rec["contrast"]["window"]["size"] == 32 and len(rec["contrast"]["lights"]) == 5
    for name in rec["methods"]:
        assert 0 < ren[name]["ms_ssim"] <= 1 and 0 < ren[name]["contrast"] < 3
    assert rec["rendering_settings"]["highpass_sigma_px"] >= 1 and rec["rendering_settings"]["contrast_pixels"] > 100
    head = next(line for line in r.stdout.splitlines() if "RMSE" in line and "method" in line)
    assert head.split()[-1] == "contrast" and "cylinder rendering, tiled: PSNR" in r.stdout and "MS-SSIM" in r.stdout
    # the record beside the BTF is what locates its texels; without it, --scans is needed
    out.with_suffix(".json").unlink()
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "8"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--scans" in r.stderr
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "8", "--scans",
                        str(capture / "prepared")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _grid(btf):
    jj, ii = np.meshgrid(np.arange(btf.width), np.arange(btf.height))
    return (jj + 0.5) * btf.pitch_mm, (ii + 0.5) * btf.pitch_mm


def _averaged(btf):
    """``btf`` with every texel's coefficient rows replaced by the mean over its 3 x 3 neighbourhood
    (wrapped): in a linear colour model, each ABRDF the mean of its neighbours'."""
    H, W = btf.height, btf.width
    fs = []
    for f in btf.factors:
        s = np.asarray(f.SxV, np.float64).reshape(H, W, -1)
        a = sum(np.roll(s, (dy, dx), axis=(0, 1)) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9
        fs.append(Factor(f.U, a.reshape(H * W, -1).astype(np.float32), f.S))
    return replace(btf, factors=fs)


@pytest.fixture(scope="module")
def linear_btf():
    return random_btf(width=24, height=20, ks=(3, 2, 2), level=2, colour_model=1, dtype=np.float32)


def test_contrast_of_a_copy_of_the_truth_is_one(linear_btf):
    btf = linear_btf
    u, v = _grid(btf)
    methods = dict(baseline_maps(btf, btf.width, btf.height), copy=btf)
    r = evaluate(btf, methods, BTFTruth(btf), u, v, n_texels=50, contrast_window=16)
    for name in ("copy", "tiled"):  # the BTF itself, and the index map that copies each texel in place
        assert r["methods"][name]["contrast"] == pytest.approx(1.0, abs=1e-6), name
        assert r["contrast"]["per_method"][name]["per_light"] == pytest.approx([1.0] * 5, abs=1e-6)
    assert r["oracle"]["contrast"] == pytest.approx(1.0, abs=1e-6)  # exact for an affine colour model
    assert 0.7 < r["methods"]["random"]["contrast"] < 1.3  # texels of the same statistics
    c = r["contrast"]
    assert c["window"] == {"x0": 4, "y0": 2, "size": 16} and c["view"]["theta_deg"] == 0
    assert [li["theta_deg"] for li in c["lights"]] == [37.5] * 4 + [0.0] and c["highpass_sigma_texels"] == 2.0
    assert all(s > 0 for s in c["truth_highpass_std"])


def test_averaging_lowers_the_error_and_the_contrast(linear_btf):
    """The failure issue 22 describes: averaging texels beats a worse copy in RMSE and flattens the texture."""
    btf = linear_btf
    u, v = _grid(btf)
    methods = {"random": baseline_maps(btf, btf.width, btf.height)["random"], "averaged": _averaged(btf)}
    r = evaluate(btf, methods, BTFTruth(btf), u, v, n_texels=None, contrast_window=16)["methods"]
    assert r["averaged"]["rmse"] < r["random"]["rmse"]
    assert r["averaged"]["contrast"] < 0.5 < r["random"]["contrast"]


def test_contrast_pairs_and_decoding(linear_btf):
    btf = linear_btf
    lights, view = contrast_pairs(btf)
    assert view == 0 and lights[-1] == 0 and len(set(lights.tolist())) == 5
    assert np.allclose(np.degrees(btf.lights.theta[lights[:4]]), 37.5)
    rows = btf.row(lights, np.full(lights.size, view))
    np.testing.assert_allclose(decode_pairs(btf, [3, 7], rows), decode_rows(btf, [3, 7])[:, rows], rtol=1e-6, atol=1e-7)
    u, v = _grid(btf)
    r = evaluate(btf, {"t": baseline_maps(btf, btf.width, btf.height)["tiled"]}, BTFTruth(btf), u, v, n_texels=10,
                 contrast_window=0)
    assert r["contrast"] is None and "contrast" not in r["methods"]["t"]
    with pytest.raises(BTFValueError, match="expected 0"):
        evaluate(btf, {}, BTFTruth(btf), u, v, n_texels=10, contrast_window=-1)


def test_highpass_std_ignores_what_the_mask_leaves_out():
    img = np.full((40, 50), 0.3)
    assert highpass_std(img, 2.0) == pytest.approx(0.0, abs=1e-12)
    img[:, :10] = 5.0  # a bright background beside a flat object: no contrast inside the mask
    mask = np.zeros(img.shape, bool)
    mask[:, 10:] = True
    assert highpass_std(img, 2.0, mask) == pytest.approx(0.0, abs=1e-9) and highpass_std(img, 2.0) > 0.1
    noise = np.random.default_rng(0).standard_normal((2, 40, 50))
    s = highpass_std(noise, 2.0)  # stacked images: one std each, no blur across them
    assert s.shape == (2,) and s[0] == pytest.approx(highpass_std(noise[0], 2.0))
    assert highpass_std(3 * noise, 2.0) == pytest.approx(3 * s)


def test_ms_ssim():
    from skimage.metrics import structural_similarity
    rng = np.random.default_rng(0)
    x = np.clip(ndimage.gaussian_filter(rng.random((96, 112)), 1.0) * 2 - 0.5, 0, 1)
    assert ms_ssim(x, x) == 1.0
    blur1, blur2 = ms_ssim(ndimage.gaussian_filter(x, 1.0), x), ms_ssim(ndimage.gaussian_filter(x, 2.0), x)
    assert blur2 < blur1 < 0.99
    flat = x.mean() + 0.5 * (x - x.mean())  # half the contrast, the same mean
    assert ms_ssim(flat, x) < 0.99
    # one scale is SSIM as Wang et al. 2004 and scikit-image compute it
    y = np.clip(x + 0.05 * rng.standard_normal(x.shape), 0, 1)
    ref = structural_similarity(x, y, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert ms_ssim(y, x, weights=(1.0,)) == pytest.approx(ref, abs=1e-10)
    rgb = np.stack([x, y, x[::-1]], axis=-1)
    assert ms_ssim(rgb, rgb) == 1.0 and ms_ssim(rgb[..., ::-1], rgb) < 1.0
    assert 0 < ms_ssim(x[:30, :30], y[:30, :30]) < 1  # two scales fit in 30 px
    with pytest.raises(ValueError, match="expected at least"):
        ms_ssim(x[:8, :8], x[:8, :8])


def test_image_metrics_of_a_blurred_rendering():
    rng = np.random.default_rng(1)
    ref = np.repeat(ndimage.gaussian_filter(rng.random((64, 64)), 1.0)[..., None], 3, axis=2) * 0.8
    with np.errstate(divide="ignore"):  # PSNR of identical images: infinite
        same = image_metrics(ref, ref)
    assert same["ms_ssim"] == 1.0 and same["contrast"] == 1.0 and same["ssim"] == pytest.approx(1.0)
    blurred = image_metrics(ndimage.gaussian_filter(ref, (1.5, 1.5, 0)), ref)
    assert blurred["ms_ssim"] < 0.98 and blurred["contrast"] < 0.6
