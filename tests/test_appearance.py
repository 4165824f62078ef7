"""The learned appearance term of ``--auto``'s search: the regression, the sample's features, the
joined vectors, and that retrieval by predicted appearance finds what the constraint vectors miss."""

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.extrapolate import appearance as apm
from btf_core.extrapolate.autoparams import _Decoder


def test_the_regression_matches_the_spread_of_what_it_predicts():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2000, 6))
    y = x[:, :2] @ np.array([[1.0, 0.5], [-0.3, 2.0]]) + rng.normal(scale=1.5, size=(2000, 2))
    xm, c, ym = apm.fit_map(x, y, match_spread=False)
    shrunk = np.std((x - xm) @ c + ym, axis=0)
    assert np.all(shrunk < 0.9 * np.std(y, axis=0))  # noise: a plain regression is shrunk
    xm, c, ym = apm.fit_map(x, y)
    np.testing.assert_allclose(np.std((x - xm) @ c + ym, axis=0), np.std(y, axis=0), rtol=1e-4)
    with pytest.raises(BTFValueError, match="training pairs"):
        apm.fit_map(x[:1], y[:1])
    with pytest.raises(BTFValueError, match="expected"):
        apm.fit_map(x, y[:10])


def test_sample_features_are_the_principal_components_of_the_log_abrdf(capture):
    from btf_core.files import read
    btf = read(capture / "sample.btf")
    rows = np.arange(0, btf.n_rows, 7)
    dec = _Decoder(btf, rows)
    n = btf.width * btf.height
    feats, kept = apm.sample_features(dec, n, 8, chunk=97)
    again, kept2 = apm.sample_features(dec, n, 8, chunk=n)
    np.testing.assert_allclose(feats, again, atol=2e-4)  # chunking changes nothing
    assert kept == pytest.approx(kept2, rel=1e-6) and 0.5 < kept <= 1.0
    # components from a third of the texels keep nearly as much of every texel's variance
    sub, _ = apm.sample_features(dec, n, 8, basis_texels=n // 3)
    assert sub.var(0).sum() == pytest.approx(feats.var(0).sum(), rel=0.02)
    L = np.log(np.maximum(dec.values(dec.coefficients(np.arange(n)[:, None], np.ones((n, 1), np.float32))), 0)
               + apm.LOG_OFFSET).reshape(n, -1)
    Lc = L - L.mean(0)
    # the features' variance is the share of the log ABRDF's that they report, and they are uncorrelated
    assert feats.var(0).sum() / Lc.var(0).sum() == pytest.approx(kept, rel=1e-3)
    cov = np.cov(feats.T)
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 1e-3 * cov.max()


def test_retrieval_by_predicted_appearance_finds_what_the_constraint_vectors_miss():
    """Scans that see the material through a mixing the sample's vectors do not share (blur, a
    moved lamp): the plain nearest neighbour rarely finds the true texel, the joined one mostly."""
    rng = np.random.default_rng(2)
    n, d = 3000, 12
    v = rng.normal(size=(n, d)).astype(np.float32)  # the sample's constraint vectors
    feats = (v @ rng.normal(size=(d, 6))).astype(np.float32)  # its appearance, a function of the texel
    mix = np.eye(d) + 0.6 * rng.normal(size=(d, d))
    truth = rng.integers(0, n, 4000)
    q = (v[truth] @ mix.T + 0.05 * rng.normal(size=(truth.size, d))).astype(np.float32)
    train, test = slice(0, 3000), slice(3000, None)
    fitted = apm.fit_map(q[train], feats[truth[train]])
    s_c, s_a = apm.scales(q[train], feats[truth[train]], v[truth[train]], fitted)
    model = apm.AppearanceModel(0.9, apm.gamma_for(0.9, s_c, s_a), *fitted, feats)

    def hits(base, queries):
        d2 = (queries ** 2).sum(1)[:, None] - 2 * queries @ base.T + (base ** 2).sum(1)[None]
        return float(np.mean(np.argmin(d2, axis=1) == truth[test]))

    plain = hits(v, q[test])
    joined = hits(model.sample_vectors(v, np.arange(n)), model.target_vectors(q[test]))
    assert joined > 0.8 and plain < 0.3, (plain, joined)
    # weight 0 adds nothing: the joined vectors' distances are the plain ones
    zero = apm.AppearanceModel(0.0, apm.gamma_for(0.0, s_c, s_a), *fitted, feats)
    assert hits(zero.sample_vectors(v, np.arange(n)), zero.target_vectors(q[test])) == plain


def test_bad_weights_and_shapes_are_refused():
    with pytest.raises(BTFValueError, match="0 <= weight < 1"):
        apm.gamma_for(1.0, 1.0, 1.0)
    m = apm.AppearanceModel(0.5, 1.0, np.zeros(3, np.float32), np.zeros((3, 2), np.float32), np.zeros(2, np.float32),
                            np.zeros((4, 2), np.float32))
    with pytest.raises(BTFValueError, match=r"expected \(m, 3\)"):
        m.predict(np.zeros((5, 4)))
