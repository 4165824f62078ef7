"""Tests of btf_core.svd: the streamed randomized SVD against LAPACK on small matrices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btf_core.errors import BTFCancelled, BTFValueError
from btf_core.svd import SVDFactor, relative_error, sketch_width, streamed_svd

N_ROWS = 60
N_TEXELS = 500
SIGNAL_RANK = 8


def make_cube(seed=0, n_rows=N_ROWS, n_texels=N_TEXELS, n_channels=3, noise=1e-3):
    """Texel-major (n_texels, n_rows, n_channels) cube; each channel is rank 8 plus noise."""
    rng = np.random.default_rng(seed)
    mats = []
    for c in range(n_channels):
        u, _ = np.linalg.qr(rng.standard_normal((n_rows, SIGNAL_RANK)))
        v, _ = np.linalg.qr(rng.standard_normal((n_texels, SIGNAL_RANK)))
        s = 10.0 * 0.7 ** np.arange(SIGNAL_RANK) * (c + 1)
        mats.append(u @ np.diag(s) @ v.T + noise * rng.standard_normal((n_rows, n_texels)))
    return np.stack([a.T for a in mats], axis=-1), mats


CUBE, MATS = make_cube()


def block_of(cube, calls=None):
    def block(start, stop):
        if calls is not None:
            calls.append((start, stop))
        return cube[start:stop]

    return block


def best_rank_error(a, k):
    s = np.linalg.svd(a, compute_uv=False)
    return math.sqrt(np.sum(s[k:] ** 2))


@pytest.fixture(scope="module")
def f64_factors():
    return streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [8, 12, 5], block_size=128,
                        dtype=np.float64)


def test_singular_values_match_lapack(f64_factors):
    for a, f in zip(MATS, f64_factors):
        s_ref = np.linalg.svd(a, compute_uv=False)[: f.k]
        np.testing.assert_allclose(f.S, s_ref, rtol=1e-8 if f.k <= SIGNAL_RANK else 5e-2)
        # The signal components are resolved to near machine precision whatever k is.
        np.testing.assert_allclose(f.S[:5], s_ref[:5], rtol=1e-9)


def test_reconstruction_close_to_best_rank_k(f64_factors):
    for a, f in zip(MATS, f64_factors):
        err = np.linalg.norm(a - f.U @ f.SxV.T)
        best = best_rank_error(a, f.k)
        # Eckart-Young makes err >= best; a few percent above it is what randomized SVD allows.
        assert best * (1 - 1e-9) <= err <= 1.03 * best


def test_noise_components_need_power_iterations():
    # k = 12 > signal rank: components 9..12 are noise, where the range finder alone is poor
    # and power iterations help; guards against power passes that do nothing.
    a = MATS[1]
    errs = []
    for p in (0, 3):
        (f,) = streamed_svd(block_of(CUBE[:, :, 1:2]), N_TEXELS, N_ROWS, [12], power_iters=p,
                            oversample=2, dtype=np.float64)
        errs.append(np.linalg.norm(a - f.U @ f.SxV.T) - best_rank_error(a, 12))
    assert errs[1] < 0.5 * errs[0]


def test_u_orthonormal_and_shapes(f64_factors):
    for k, f in zip([8, 12, 5], f64_factors):
        assert isinstance(f, SVDFactor)
        assert f.U.shape == (N_ROWS, k) and f.S.shape == (k,) and f.SxV.shape == (N_TEXELS, k)
        np.testing.assert_allclose(f.U.T @ f.U, np.eye(k), atol=1e-12)
        assert np.all(np.diff(f.S) <= 0)
        # SxV = V diag(S) with V orthonormal.
        np.testing.assert_allclose(f.SxV.T @ f.SxV, np.diag(f.S**2), atol=1e-9 * f.S[0] ** 2)


def test_sign_convention(f64_factors):
    for f in f64_factors:
        peak = f.U[np.argmax(np.abs(f.U), axis=0), np.arange(f.k)]
        assert np.all(peak > 0)


def test_float32_default():
    factors = streamed_svd(block_of(CUBE.astype(np.float32)), N_TEXELS, N_ROWS, [8, 8, 8],
                           block_size=100)
    for a, f in zip(MATS, factors):
        assert f.SxV.dtype == np.float32 and f.U.dtype == np.float64
        np.testing.assert_allclose(f.S, np.linalg.svd(a, compute_uv=False)[:8], rtol=1e-4)
        np.testing.assert_allclose(f.U.T @ f.U, np.eye(8), atol=1e-12)
        assert np.linalg.norm(a - f.U @ f.SxV.T) <= 1.03 * best_rank_error(a, 8)


def test_channel_result_independent_of_other_channels(f64_factors):
    # Each channel has its own k; factorising channel 1 alone must give the same factor.
    (alone,) = streamed_svd(block_of(CUBE[:, :, 1:2]), N_TEXELS, N_ROWS, [12], block_size=128,
                            dtype=np.float64)
    np.testing.assert_allclose(alone.U, f64_factors[1].U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(alone.SxV, f64_factors[1].SxV, rtol=0, atol=1e-10)


def test_deterministic_for_seed_and_seed_matters():
    def run(seed):
        return streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [12, 12, 12], block_size=77,
                            seed=seed, power_iters=0, oversample=1, dtype=np.float64)

    a, b, c = run(3), run(3), run(4)
    for fa, fb, fc in zip(a, b, c):
        np.testing.assert_array_equal(fa.U, fb.U)
        np.testing.assert_array_equal(fa.S, fb.S)
        np.testing.assert_array_equal(fa.SxV, fb.SxV)
        # Noise components depend on the test matrix, so another seed must change them.
        assert np.max(np.abs(fa.U[:, -1] - fc.U[:, -1])) > 1e-3


def test_block_size_not_dividing_n_covers_every_texel_once_per_pass():
    calls = []
    factors = streamed_svd(block_of(CUBE, calls), N_TEXELS, N_ROWS, [12, 12, 12], block_size=77,
                           power_iters=1, dtype=np.float64)
    ranges = [(s, min(s + 77, N_TEXELS)) for s in range(0, N_TEXELS, 77)]
    assert ranges[-1] == (462, 500)
    assert calls == ranges * 3
    # The test matrix does not depend on block_size, so one block gives the same result.
    whole = streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [12, 12, 12], block_size=N_TEXELS,
                         power_iters=1, dtype=np.float64)
    for f, g in zip(factors, whole):
        np.testing.assert_allclose(f.S, g.S, rtol=1e-10)
        np.testing.assert_allclose(f.U, g.U, rtol=0, atol=1e-8)
        np.testing.assert_allclose(f.SxV, g.SxV, rtol=0, atol=1e-8 * g.S[0])


def test_progress_monotone_to_total():
    seen = []
    streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [4, 4, 4], block_size=64, power_iters=2,
                 progress=lambda done, total: seen.append((done, total)))
    total = 4 * math.ceil(N_TEXELS / 64)
    assert [d for d, _ in seen] == list(range(1, total + 1))
    assert {t for _, t in seen} == {total}


def test_cancel_raises_and_stops_evaluating():
    calls, polls = [], []

    def cancel():
        polls.append(1)
        return len(polls) > 3

    with pytest.raises(BTFCancelled):
        streamed_svd(block_of(CUBE, calls), N_TEXELS, N_ROWS, [4, 4, 4], block_size=64,
                     cancel=cancel)
    assert len(calls) == 3


def test_out_memmap(tmp_path, f64_factors):
    ks = [8, 12, 5]
    ls = [sketch_width(k, N_ROWS, N_TEXELS) for k in ks]
    out = [np.memmap(tmp_path / f"c{c}.bin", dtype=np.float64, mode="w+", shape=(N_TEXELS, l))
           for c, l in enumerate(ls)]
    factors = streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, ks, block_size=128,
                           dtype=np.float64, out=out)
    for buf, k, f, ref in zip(out, ks, factors, f64_factors):
        assert np.shares_memory(f.SxV, buf)
        np.testing.assert_array_equal(np.asarray(buf[:, :k]), f.SxV)
        np.testing.assert_allclose(f.SxV, ref.SxV, rtol=0, atol=1e-12 * ref.S[0])
    # Without out, SxV is compact and owns no scratch columns.
    assert all(f.SxV.flags.c_contiguous and f.SxV.shape[1] == f.k for f in f64_factors)


def test_out_validated():
    with pytest.raises(BTFValueError, match=r"out\[0\] has shape"):
        streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [4, 4, 4],
                     out=[np.zeros((N_TEXELS, 4), np.float32)] * 3)
    with pytest.raises(BTFValueError, match="dtype"):
        streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [4, 4, 4],
                     out=[np.zeros((N_TEXELS, 14), np.float64)] * 3)


def test_sketch_capped_and_full_rank_exact():
    # l = k + oversample exceeds n_rows = 10: the sketch is capped and k = n_rows is exact.
    cube = np.random.default_rng(5).standard_normal((300, 10, 1))
    (f,) = streamed_svd(block_of(cube), 300, 10, [10], block_size=64, dtype=np.float64)
    np.testing.assert_allclose(f.U @ f.SxV.T, cube[:, :, 0].T, atol=1e-10)
    np.testing.assert_allclose(f.S, np.linalg.svd(cube[:, :, 0].T, compute_uv=False), rtol=1e-10)
    assert sketch_width(10, 10, 300) == 10


@pytest.mark.parametrize(
    "ks, match",
    [
        ([0, 4, 4], r"ks\[0\] = 0; expected 1 <= k <= min\(n_rows, n_texels\) = 60"),
        ([4, 61, 4], r"ks\[1\] = 61"),
        ([4, 4, 2.5], r"ks\[2\] = 2.5; expected an integer"),
        ([], "ks is empty"),
        ([4, 4], "returned 3 channels .* but ks has 2 entries"),
        ([4, 4, 4, 4], "returned 3 channels .* but ks has 4 entries"),
    ],
)
def test_bad_ks(ks, match):
    calls = []
    with pytest.raises(BTFValueError, match=match):
        streamed_svd(block_of(CUBE, calls), N_TEXELS, N_ROWS, ks, block_size=64)
    # Range errors are caught before any (possibly expensive) block evaluation.
    assert len(calls) <= (1 if "channels" in match else 0)


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda a: a[:, :-1], r"block\(128, 192\) returned an array of shape \(64, 59, 3\)"),
        (lambda a: a[:-1], r"block\(128, 192\) returned an array of shape \(63, 60, 3\)"),
        (lambda a: a[:, :, 0], r"block\(128, 192\) returned an array of shape \(64, 60\)"),
        (lambda a: a[:, :, :2], r"shape \(64, 60, 2\); expected \(64, 60, 3\)"),
        (lambda a: a.astype(complex), "expected real numbers"),
    ],
)
def test_bad_block_shape(bad, match):
    def block(start, stop):
        a = CUBE[start:stop]
        return bad(a) if start == 128 else a

    with pytest.raises(BTFValueError, match=match):
        streamed_svd(block, N_TEXELS, N_ROWS, [4, 4, 4], block_size=64)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_non_finite_block_first_pass(value, dtype):
    cube = CUBE.copy()
    cube[200, 17, 2] = value
    with pytest.raises(BTFValueError, match=r"block\(192, 256\) .*texels 192\.\.255.*texel 200, "
                                            r"row 17, channel 2"):
        streamed_svd(block_of(cube), N_TEXELS, N_ROWS, [4, 4, 4], block_size=64, dtype=dtype)


@pytest.mark.parametrize("power_iters", [0, 1])
def test_non_finite_block_later_pass(power_iters):
    # A block function that turns bad only on a later pass is still caught (by the products).
    calls = []

    def block(start, stop):
        calls.append(start)
        a = CUBE[start:stop]
        if len(calls) > 8 and start == 448:
            a = a.copy()
            a[3, 0, 0] = np.nan
        return a

    with pytest.raises(BTFValueError, match=r"texels 448\.\.499"):
        streamed_svd(block, N_TEXELS, N_ROWS, [4, 4, 4], block_size=64, power_iters=power_iters)


def test_other_arguments_validated():
    for kwargs, match in [
        (dict(block_size=0), "block_size must be an integer >= 1; got 0"),
        (dict(power_iters=-1), "power_iters"),
        (dict(oversample=-2), "oversample"),
        (dict(seed=-1), "seed"),
        (dict(dtype=np.int32), "dtype must be float32 or float64"),
    ]:
        with pytest.raises(BTFValueError, match=match):
            streamed_svd(block_of(CUBE), N_TEXELS, N_ROWS, [4, 4, 4], **kwargs)


def test_relative_error_matches_direct(f64_factors):
    errs = relative_error(block_of(CUBE), N_TEXELS, f64_factors, block_size=93)
    for a, f, e in zip(MATS, f64_factors, errs):
        direct = np.linalg.norm(a - f.U @ f.SxV.T) / np.linalg.norm(a)
        assert e == pytest.approx(direct, rel=1e-9)
        best = best_rank_error(a, f.k) / np.linalg.norm(a)
        assert best * (1 - 1e-9) <= e <= 1.03 * best


def test_relative_error_of_perturbed_factor_grows(f64_factors):
    f = f64_factors[0]
    worse = SVDFactor(U=f.U, S=f.S, SxV=f.SxV * 1.01)
    (e,) = relative_error(block_of(CUBE[:, :, :1]), N_TEXELS, [worse])
    direct = np.linalg.norm(MATS[0] - f.U @ worse.SxV.T) / np.linalg.norm(MATS[0])
    assert e == pytest.approx(direct, rel=1e-9) and e > 5e-3


def test_relative_error_validation(f64_factors):
    with pytest.raises(BTFValueError, match="returned 3 channels .* but 2 factors"):
        relative_error(block_of(CUBE), N_TEXELS, f64_factors[:2])
    with pytest.raises(BTFValueError, match="SxV has 500 rows; expected n_texels = 400"):
        relative_error(block_of(CUBE), 400, f64_factors)
    cube = CUBE.copy()
    cube[450, 3, 1] = np.nan
    with pytest.raises(BTFValueError, match=r"texels 384\.\.499"):
        relative_error(block_of(cube), N_TEXELS, f64_factors, block_size=128)


def test_all_zero_channel():
    cube = np.zeros((50, 20, 1))
    (f,) = streamed_svd(block_of(cube), 50, 20, [3], dtype=np.float64)
    np.testing.assert_array_equal(f.S, 0)
    np.testing.assert_allclose(f.U.T @ f.U, np.eye(3), atol=1e-12)
    assert relative_error(block_of(cube), 50, [f]) == [0.0]


def test_energy_gives_the_reconstruction_error_without_another_pass():
    rng = np.random.default_rng(11)
    A = rng.standard_normal((60, 8)) @ rng.standard_normal((8, 300)) + 0.05 * rng.standard_normal((60, 300))
    cube = np.ascontiguousarray(A.T[:, :, None])
    (f,) = streamed_svd(lambda s, e: cube[s:e], 300, 60, [5], block_size=77, dtype=np.float64)
    direct = np.linalg.norm(A - f.U @ f.SxV.T) / np.linalg.norm(A)
    assert f.energy == pytest.approx(np.sum(A ** 2), rel=1e-10)
    assert f.relative_error == pytest.approx(direct, rel=1e-6)
    assert f.relative_error > 0.05  # rank 5 of a rank-8 matrix: a real error, not zero
