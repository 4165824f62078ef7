"""Coefficient synthesis (--blend K): K = 1 is plain copying bit for bit, the K-nearest search is
right for every search method, blending is the weighted mean of ABRDFs in a linear colour model and
a geometric mean in a log one, and the outputs are written (Bonn and native) with materialised
eigentextures."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.evaluate import decode_rows
from btf_core.extrapolate.blend import blend_rows, blend_weights, knn_query
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate, read_index_map, write_extrapolation
from btf_core.extrapolate.search import NearestSearch
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset


@pytest.fixture(scope="module")
def parts(capture):
    return read(capture / "sample.btf"), read_scanset(capture / "prepared")


@pytest.mark.parametrize("R", [0, 1])
def test_blend_1_equals_plain_copying_bit_for_bit(parts, R):
    btf, ss = parts
    plain = extrapolate(btf, ss, ExtrapolationParams(R=R))
    one = extrapolate(btf, ss, ExtrapolationParams(R=R, blend=1))
    assert one.btf.index_map is None and plain.btf.index_map is not None
    np.testing.assert_array_equal(one.index_map, plain.index_map)
    copied = plain.btf.materialise()
    for a, b in zip(one.btf.factors, copied.factors):
        assert a.SxV.dtype == b.SxV.dtype
        assert np.ascontiguousarray(a.SxV).tobytes() == np.ascontiguousarray(b.SxV).tobytes()
        assert a.U is b.U
    assert one.record["blend"]["K"] == 1


@pytest.mark.parametrize("method", ["kdtree", "exact", "ivf"])
def test_k_nearest_against_brute_force(method):
    rng = np.random.default_rng(0)
    centres = rng.random((40, 40)).astype(np.float32)
    data = (centres[rng.integers(0, 40, 6000)] + 0.05 * rng.standard_normal((6000, 40))).astype(np.float32)
    q = (data[rng.integers(0, 6000, 300)] + 0.05 * rng.standard_normal((300, 40))).astype(np.float32)
    index = NearestSearch(data, method)
    idx, d2 = knn_query(index, q, 5)
    d_all = ((q[:, None, :].astype(np.float64) - data[None].astype(np.float64)) ** 2).sum(-1)
    true = np.argsort(d_all, axis=1)[:, :5]
    assert np.all(np.diff(d2, axis=1) >= -1e-6)  # nearest first
    np.testing.assert_allclose(d2, np.take_along_axis(d_all, idx, 1), rtol=1e-4, atol=1e-5)
    recall = np.mean([len(set(a) & set(b)) / 5 for a, b in zip(idx, true)])
    assert recall >= (0.97 if method == "ivf" else 1.0), recall
    i1, _ = index.query(q)
    assert np.mean(idx[:, 0] == i1) >= (0.97 if method == "ivf" else 1.0)


def test_weights():
    d2 = np.array([[1.0, 1.0, 3.0], [0.0, 0.0, 2.0], [2.0, 8.0, 9.0]])
    w = blend_weights(d2, 1.0)
    np.testing.assert_allclose(w.sum(1), 1, rtol=1e-6)
    np.testing.assert_allclose(w[0, :2], 1 / (2 + np.exp(-2)), rtol=1e-5)
    np.testing.assert_allclose(w[1], [0.5, 0.5, 0.0])  # d_1 = 0: only the exact matches count
    assert w[2, 0] > w[2, 1] > w[2, 2]
    wide = blend_weights(d2[2:], 1e6)
    np.testing.assert_allclose(wide, 1 / 3, rtol=1e-4)  # a wide kernel averages uniformly
    with pytest.raises(BTFValueError, match="bandwidth"):
        blend_weights(d2, 0.0)


def test_linear_colour_model_blends_the_abrdfs(parts):
    btf, _ = parts  # YUV (model 1): decoding is affine in the coefficients
    assert btf.colour_model == 1 and not btf.dynamic_range
    rng = np.random.default_rng(1)
    src = rng.integers(0, btf.n_texels, (5, 3))
    w = blend_weights(np.sort(rng.random((5, 3)) + 0.1, axis=1), 0.5)
    from btf_core import Factor
    from dataclasses import replace
    rows = [blend_rows(f.SxV, src, w, np.float32) for f in btf.factors]
    mixed = replace(btf, factors=[Factor(f.U, r, f.S) for f, r in zip(btf.factors, rows)], width=5, height=1)
    got = decode_rows(mixed, np.arange(5))
    each = np.stack([decode_rows(btf, src[:, j]) for j in range(3)], axis=1)  # (5, 3, rows, 3)
    np.testing.assert_allclose(got, np.einsum("mk,mkrc->mrc", w, each), rtol=1e-4, atol=1e-6)


def test_log_colour_model_blends_geometrically():
    from conftest import random_btf
    from btf_core import Factor, colour
    from dataclasses import replace
    btf = random_btf(width=4, height=4, ks=(3, 2, 2), colour_model=colour.LOG_RGB, dtype=np.float32)
    src = np.array([[0, 5, 9], [3, 3, 12]])
    w = np.array([[0.5, 0.3, 0.2], [0.6, 0.4, 0.0]], np.float32)
    rows = [blend_rows(f.SxV, src, w, np.float32) for f in btf.factors]
    mixed = replace(btf, factors=[Factor(f.U, r, f.S) for f, r in zip(btf.factors, rows)], width=2, height=1)
    got = decode_rows(mixed, np.arange(2))
    each = np.stack([decode_rows(btf, src[:, j]) for j in range(3)], axis=1)
    geo = np.exp(np.einsum("mk,mkrc->mrc", w, np.log(each + colour.EPS))) - colour.EPS
    np.testing.assert_allclose(got, geo, rtol=1e-4, atol=1e-6)
    arith = np.einsum("mk,mkrc->mrc", w, each)
    assert np.all(got <= arith + 1e-6)  # never above the arithmetic mean


def test_blended_output_files(parts, tmp_path):
    btf, ss = parts
    res = extrapolate(btf, ss, ExtrapolationParams(R=0, blend=4, blend_bandwidth=0.5))
    H, W = ss.shape
    assert res.btf.index_map is None and res.btf.factors[0].SxV.shape == (H * W, btf.ks[0])
    assert res.record["blend"]["K"] == 4
    plain = extrapolate(btf, ss, ExtrapolationParams(R=0))
    np.testing.assert_array_equal(res.index_map, plain.index_map)  # the nearest is still the nearest
    assert not np.array_equal(np.asarray(res.btf.factors[0].SxV), np.asarray(plain.btf.materialise().factors[0].SxV))
    for name, fmt in (("full.btf", None), ("full.btfn", "native")):
        paths = write_extrapolation(res, tmp_path / name, format=fmt)
        back = read(paths["btf"])
        assert back.index_map is None and (back.width, back.height) == (W, H)
        for a, b in zip(back.factors, res.btf.factors):
            np.testing.assert_array_equal(np.asarray(a.SxV), np.asarray(b.SxV))
        np.testing.assert_array_equal(read_index_map(paths["index"], btf.width), res.index_map)
        assert json.loads(paths["record"].read_text())["blend"]["bandwidth"] == 0.5


def test_bad_blend(parts):
    btf, ss = parts
    with pytest.raises(BTFValueError, match="blend K = 0"):
        extrapolate(btf, ss, ExtrapolationParams(blend=0))
    with pytest.raises(BTFValueError, match="candidates"):
        extrapolate(btf, ss, ExtrapolationParams(R=1, blend=46 * 46 + 1))


def test_cli_blend(capture, tmp_path):
    out = tmp_path / "full.btf"
    r = subprocess.run([sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
                        "--scans", str(capture / "prepared"), "-R", "0", "--blend", "3", "-o", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "blend: the 3 nearest" in r.stdout and read(out).index_map is None
