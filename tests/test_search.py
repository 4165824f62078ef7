"""Nearest-neighbour search: exact methods against float64 brute force, the approximate index's
recall on realistic (``btf synth``) data."""

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.extrapolate.engine import ExtrapolationParams, constraint_vectors, extrapolate
from btf_core.extrapolate.search import NearestSearch, choose_method
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset

from conftest import make_capture


def brute64(data, queries):
    """Exact nearest neighbours in float64: every distance by the expansion (float64 keeps about 1e-12
    of |q|^2), the best re-computed from differences."""
    d = data.astype(np.float64)
    dn = (d * d).sum(1)
    out_i, out_d = [], []
    for s in range(0, len(queries), 2048):
        q = queries[s:s + 2048].astype(np.float64)
        d2 = (q * q).sum(1)[:, None] - 2 * q @ d.T + dn[None]
        i = d2.argmin(1)
        out_i.append(i)
        out_d.append(((q - d[i]) ** 2).sum(1))
    return np.concatenate(out_i), np.concatenate(out_d)


def vectors(folder, R):
    """Sample and target constraint vectors exactly as the engine builds them (in memory)."""
    return constraint_vectors(read(folder / "sample.btf"), read_scanset(folder / "prepared"), ExtrapolationParams(R=R))


@pytest.fixture(scope="module")
def recall_capture(tmp_path_factory):
    """A 128 x 128 sample in a 256 x 256 leather: large enough that the index scans 1/4 of its lists."""
    return make_capture(tmp_path_factory.mktemp("recall") / "leather", size=(256, 256), sample_size=(128, 128))


def test_kdtree_is_exact_for_r0(capture):
    xb, xs = vectors(capture, 0)
    assert xb.shape[1] == 14 and choose_method("auto", 14) == "kdtree"
    idx, d2 = NearestSearch(xb).query(xs)
    gi, gd = brute64(xb, xs)
    np.testing.assert_allclose(d2, gd, rtol=1e-4, atol=1e-6)
    assert np.mean(idx == gi) > 0.999  # the rest are exact ties


def test_engine_uses_these_vectors(capture):
    """The banded engine finds what a search over the in-memory vectors finds."""
    from btf_core.extrapolate.constraints import sample_candidates
    btf = read(capture / "sample.btf")
    ss = read_scanset(capture / "prepared")
    xb, xs = vectors(capture, 0)
    idx, _ = NearestSearch(xb).query(xs)
    res = extrapolate(btf, ss, ExtrapolationParams(R=0))
    np.testing.assert_array_equal(res.index_map.reshape(-1), sample_candidates(btf.width, btf.height, 0)[idx])


def test_exact_method_equals_brute_force(capture):
    xb, xs = vectors(capture, 1)
    q = xs[::7]
    idx, d2 = NearestSearch(xb, "exact").query(q)
    gi, gd = brute64(xb, q)
    np.testing.assert_allclose(d2, gd, rtol=1e-4, atol=1e-5)
    assert np.mean(idx == gi) > 0.999


def test_ivf_recall_on_realistic_data(recall_capture):
    """The approximate index must find the exact nearest neighbour for >= 99 % of the queries."""
    xb, xs = vectors(recall_capture, 1)
    assert xb.shape == (126 * 126, 126)
    index = NearestSearch(xb)
    assert index.method == "ivf" and index.params["nprobe"] < index.params["lists"]
    q = xs[::4]
    idx, d2 = index.query(q)
    _, gd = brute64(xb, q)
    recall = np.mean(d2 <= gd * (1 + 1e-5) + 1e-6)
    excess = np.mean(np.sqrt(d2) / np.sqrt(np.maximum(gd, 1e-12)) - 1)
    print(f"ivf recall {recall:.4f}, mean excess distance {excess:.2e}, {index.record}")
    assert recall >= 0.99, (recall, excess, index.record)
    assert excess < 1e-3
    # the reported distances are the true full-dimensional distances of the returned texels
    np.testing.assert_allclose(d2, ((xb[idx].astype(np.float64) - q) ** 2).sum(1), rtol=1e-4, atol=1e-5)
    # and the same seed gives the same answer
    np.testing.assert_array_equal(NearestSearch(xb).query(q[:500])[0], idx[:500])


def test_ivf_single_thread_equals_threaded(capture):
    xb, xs = vectors(capture, 1)
    a = NearestSearch(xb, "ivf", threads=1, nprobe=2).query(xs)
    b = NearestSearch(xb, "ivf", threads=2, nprobe=2).query(xs)
    np.testing.assert_array_equal(a[0], b[0])


def test_bad_search_input():
    with pytest.raises(BTFValueError, match="search method"):
        NearestSearch(np.zeros((3, 2)), "annoy")
    s = NearestSearch(np.zeros((3, 2)), "kdtree")
    with pytest.raises(BTFValueError, match="queries of shape"):
        s.query(np.zeros((2, 3)))
