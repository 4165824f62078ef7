"""Retrieval by predicted appearance: a metric learned on the overlap (``btf extrapolate --auto``).

The paper retrieves the sample texel whose constraint vector (the four lights' colours and the
surface descriptors over a window) is nearest to the target's. But the scans are not the sample's
rendering: they are blurrier, lit by a line lamp, noisy, colour-corrected only on average. Where the
sample lies in the scans, every overlap texel pairs the scans' constraint vector ``q`` with the
true sample texel, whose whole ABRDF is known. From these pairs this module learns what the
constraint vector says about the appearance:

1. every sample texel's **appearance features** ``a_i``: the first :data:`N_FEATURES` principal
   components of its ``log(ABRDF + 0.01)`` over a seeded subset of light-view pairs (the log of the
   evaluation's error measure, so distances between features approximate its log RMSE);
2. a ridge regression ``a(q) = (q - x_mean) coef + y_mean`` from the scans' constraint vector to the
   true texel's features (:func:`fit_map`): a linear map over the whole window, so it can undo the
   scans' blur and the lamp's displacement of the shading, which no per-channel calibration can.
   Each output is scaled to the spread of the truth's: a shrunk prediction lies nearest typical
   texels, and retrieving them flattens the texture;
3. retrieval in the joined space ``[gamma a, v]`` (sample) against ``[gamma a(q), q]`` (target): the
   nearest real sample texel to what the scans predict, with the constraint distance kept beside it.
   The output is still a copy (or a blend) of real texels, so it keeps the sample's detail: the
   regression's own prediction, an average, is never written.

``weight`` (alpha, ``--appearance-weight``) is the appearance term's share of the squared distance
between a training pair's two vectors: ``gamma = sqrt(alpha / (1 - alpha)) s_c / s_a`` with ``s_c``
the RMS constraint distance and ``s_a`` the RMS prediction error over the training pairs. 0 is the
paper's search, exactly (nothing is added). ``--auto`` chooses alpha from :data:`WEIGHTS` by the
held-out score on the overlap, with the regression fitted on the other half of it, among the
weights whose copy is no flatter there than the paper's search's (:func:`.autoparams.choose_parameters`).

Measured (``bench/bench_beyond.py``, docs/beyond.md): taken on the leather, the wallpaper and the
wood's copy, 3-13 % lower log error at a contrast within -0.01 to +0.03 of the paper's search's;
not on the cloth and the fibre, whose copies it would flatten.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import BTFValueError

N_FEATURES = 16
RIDGE = 1e-3  # relative to the mean eigenvalue of the training vectors' covariance
WEIGHTS = (0.0, 0.25, 0.5, 0.75, 0.9)
LOG_OFFSET = 0.01  # the evaluation's log error: log(value + 0.01)


@dataclass
class AppearanceModel:
    """The learned term of the distance.

    weight : alpha in [0, 1), the term's share of a training pair's squared distance.
    gamma : the scale of the appearance features in the joined vectors.
    x_mean : (d,) float32; coef : (d, n) float32; y_mean : (n,) float32: the regression.
    features : (n_sample_texels, n) float32, every sample texel's appearance features (row-major).
    record : what was fitted and measured (JSON).
    """

    weight: float
    gamma: float
    x_mean: np.ndarray
    coef: np.ndarray
    y_mean: np.ndarray
    features: np.ndarray = field(repr=False)
    record: dict = field(default_factory=dict)

    def predict(self, q) -> np.ndarray:
        """Predicted appearance features (m, n) float32 of constraint vectors ``q`` (m, d)."""
        q = np.asarray(q, np.float32)
        if q.ndim != 2 or q.shape[1] != self.x_mean.size:
            raise BTFValueError(f"constraint vectors of shape {q.shape}; expected (m, {self.x_mean.size})")
        return ((q - self.x_mean) @ self.coef + self.y_mean).astype(np.float32, copy=False)

    def sample_vectors(self, vectors, candidates) -> np.ndarray:
        """The sample's joined vectors ``[gamma a_i, v_i]`` (m, n + d) for candidate texels ``candidates``."""
        return np.ascontiguousarray(np.hstack([self.gamma * self.features[np.asarray(candidates, np.int64)],
                                               np.asarray(vectors, np.float32)]), np.float32)

    def target_vectors(self, q) -> np.ndarray:
        """The target's joined vectors ``[gamma a(q), q]`` (m, n + d)."""
        q = np.asarray(q, np.float32)
        return np.ascontiguousarray(np.hstack([self.gamma * self.predict(q), q]), np.float32)

    def to_json(self) -> dict:
        return {"weight": self.weight, "gamma": round(float(self.gamma), 6), **self.record}


def sample_features(decode, n_texels: int, n: int = N_FEATURES, chunk: int = 4096, basis_texels: int = 16384):
    """Appearance features of every sample texel: the first ``n`` principal components of
    ``log(ABRDF + 0.01)`` over ``decode``'s rows (an :class:`.autoparams._Decoder`). The components
    are those of an evenly strided subset of at most ``basis_texels`` texels (a 256² sample's
    covariance from all of them cost 4 s of the 2-core machine, for the same components); the
    subset's log values are held once (float64: 200 MB at the defaults with 512 rows), every texel's
    are projected in chunks of ``chunk`` texels.

    Returns (features (n_texels, n) float32, the share of the subset's log-ABRDF variance they keep).
    """
    step = max(1, -(-n_texels // basis_texels))
    L = _log_values(decode, np.arange(0, n_texels, step))
    mean = L.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov(L, rowvar=False))
    order = np.argsort(evals)[::-1]
    evals, evecs = np.maximum(evals[order], 0), evecs[:, order]
    n = min(n, evecs.shape[1])
    basis = evecs[:, :n]
    out = np.empty((n_texels, n), np.float32)
    for s in range(0, n_texels, chunk):
        L = _log_values(decode, np.arange(s, min(n_texels, s + chunk)))
        out[s:s + L.shape[0]] = (L - mean) @ basis
    kept = float(evals[:n].sum() / max(evals.sum(), 1e-30))
    return out, kept


def _log_values(decode, texels) -> np.ndarray:
    v = decode.values(decode.coefficients(texels[:, None], np.ones((texels.size, 1), np.float32)))
    return np.log(np.maximum(v, 0) + LOG_OFFSET).reshape(texels.size, -1)


def fit_map(x, y, ridge: float = RIDGE, *, match_spread: bool = True):
    """Ridge regression from ``x`` (m, d) to ``y`` (m, n): ``(x_mean, coef, y_mean)`` with
    ``y ~ (x - x_mean) coef + y_mean``; ``ridge`` is relative to the mean eigenvalue of x's covariance
    (so it means the same whatever the weights scale the constraint vectors to). ``match_spread``:
    each output's coefficients are scaled so that its predictions over ``x`` have the standard
    deviation of ``y``'s (an exact fit is left as it is).

    >>> rng = np.random.default_rng(0); x = rng.normal(size=(500, 3)); A = rng.normal(size=(3, 2))
    >>> xm, c, ym = fit_map(x, x @ A + 1.0, 1e-9)
    >>> bool(np.allclose(c, A, atol=1e-6)) and bool(np.allclose(ym - xm @ c, 1.0, atol=1e-6))
    True
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise BTFValueError(f"regression of {x.shape} on {y.shape}; expected (m, d) and (m, n)")
    if x.shape[0] < 2:
        raise BTFValueError(f"{x.shape[0]} training pairs; expected at least 2")
    if not (ridge >= 0 and np.isfinite(ridge)):
        raise BTFValueError(f"ridge {ridge}; expected a finite value >= 0")
    xm, ym = x.mean(0), y.mean(0)
    xc = x - xm
    G = xc.T @ xc
    G[np.diag_indices_from(G)] += ridge * max(np.trace(G) / G.shape[0], 1e-30)
    coef = np.linalg.solve(G, xc.T @ (y - ym))
    if match_spread:
        # a regression's predictions are shrunk towards the mean (what the scans cannot tell is
        # averaged), and the real texel nearest a shrunk prediction is a typical one: retrieval drifts
        # to the sample's blander texels and the output loses contrast (leather: 0.94 to 0.83 of the
        # truth's for a copy). Scaling each feature's prediction to the spread of the truth's removes
        # that drift (0.95) and keeps most of the error's gain.
        pred_std = np.std(xc @ coef, axis=0)
        coef *= (np.std(y, axis=0) / np.maximum(pred_std, 1e-30))[None, :]
    return xm.astype(np.float32), coef.astype(np.float32), ym.astype(np.float32)


def scales(x, y_true, v_true, fitted) -> tuple[float, float]:
    """``(s_c, s_a)``: the RMS distance between training pairs' constraint vectors ``x`` and
    ``v_true`` (the true texels'), and the RMS error of the regression's features against ``y_true``."""
    xm, c, ym = fitted
    x = np.asarray(x, np.float32)
    pred = (x - xm) @ c + ym
    s_a = float(np.sqrt(np.mean(np.sum((pred - y_true) ** 2, axis=1))))
    s_c = float(np.sqrt(np.mean(np.sum((x - v_true) ** 2, axis=1))))
    return s_c, s_a


def gamma_for(weight: float, s_c: float, s_a: float) -> float:
    """The features' scale that gives them ``weight`` of a training pair's squared distance."""
    if not (0.0 <= weight < 1.0):
        raise BTFValueError(f"appearance weight {weight}; expected 0 <= weight < 1")
    return float(np.sqrt(weight / (1.0 - weight)) * s_c / max(s_a, 1e-30))
