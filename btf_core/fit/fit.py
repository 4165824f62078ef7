"""Per-texel fit of Blender's Principled BSDF to a BTF's ABRDFs (``btf fit``).

For every texel, the parameters of :mod:`.principled` (base colour, tangent-space normal,
roughness, Specular IOR Level, optionally sheen weight) that best reproduce its ABRDF over a seeded
subset of the BTF's sampled (light, view) pairs, in log space (``log(value + eps)``), so that dark
texels and the dim diffuse pairs count as much as highlights. All texels of a block are fitted at
once by a Levenberg-Marquardt iteration with one damping factor per texel (:func:`_lm`):

* **single precision** for the iterations (the model, its derivatives, the residuals; the sums and
  the solves in double), double precision for the reported residuals and the fit-error map;
* an **exact Jacobian**: the base colour enters linearly, roughness, level, sheen weight and the
  normal's slopes by their analytic derivatives (:func:`~.principled.geometry_lobes`), where the
  baseline took four or five forward differences; the material-independent geometry of a normal
  is computed once per trial (:func:`~.principled.pair_geometry`);
* **bounds** held: a parameter on its bound that descent would push out is left out of the step;
* **early stopping** per texel: a texel stops once a step it accepts lowers its cost by less than
  0.1 %, or when no step can be taken; the others go on, in a compacted block, up to ``iterations``;
* a rejected trial costs less: the texels whose last step was rejected get the next trial's cost
  first and its derivatives only if it is accepted.

Start values: the normal and the base colour from a photometric-stereo solve over the pairs whose
view is near the normal and whose light is far from the mirror direction (one pseudo-inverse for
all texels); roughness and specular level from a small grid scored on a seeded subset of 256 of the
training pairs, each point with the base colour re-solved in closed form.

``progress(done, total)`` counts texels: ``--sheen auto``'s trial fits (up to 256 texels, four
times) and then the BTF's, so that a bar starts with the trials and its rate holds throughout.

Maps the fit cannot give directly: the **height** (mm, mean zero) by integrating the fitted normal
field (Frankot-Chellappa, FFT, periodic) at the BTF's physical pitch, and an **ambient-occlusion**
map from that height (horizon-based: ``1 - mean over azimuths of sin^2(horizon elevation)``, the
cosine-weighted visible fraction of the hemisphere).

The **fit error** of every texel (:attr:`FitResult.fit_error`): the log RMSE of its fitted model
against its own ABRDF over the held-out pairs (the training pairs when none are held out), in the
units of the aggregate residuals of ``stats`` (the root mean square of the map over the fitted
texels is ``stats["holdout"]["log_rmse"]``).

Extrapolated BTFs: only the sample texels that the index map uses are fitted and the maps are
gathered through it (the copies share the sample's ABRDFs), so the cost of the fit does not grow
with the target size; the index map is the BTF's own (native files) or ``<stem>_index.png`` beside
a Bonn file written by ``btf extrapolate``.

Example
-------
>>> import pathlib, tempfile
>>> from btf_core.cli import make_example
>>> from btf_core.files import read
>>> path = pathlib.Path(tempfile.mkdtemp()) / "example.btf"
>>> _ = make_example(path, size=(4, 4))     # the built-in analytic material, 4 x 4 texels
>>> result = fit_btf(read(path), FitOptions(pairs=32, holdout=16, iterations=2))
>>> result.base_color.shape, result.normal.shape, result.roughness.shape
((4, 4, 3), (4, 4, 3), (4, 4))
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .. import metrics, params
from ..errors import BTFCancelled, BTFFormatError, BTFValueError
from ..util import matmul_rows, one_blas_thread
from ..params import FitOptions
from . import principled as pm

__all__ = ["FitOptions", "FitResult", "fit_btf", "texel_plan", "decode_block", "integrate_normals",
           "ambient_occlusion", "SHEEN_MODES"]

SHEEN_MODES = tuple(v for v, _, _ in params.SHEEN_MODES)

# bounds of the fitted parameters: slopes of the normal (|tan| <= 2, 63 deg), roughness,
# Specular IOR Level (what a 16-bit map in [0, 1] holds), sheen weight
_SLOPE = 2.0
_R_MIN, _R_MAX = 0.05, 1.0
_SHEEN_ROUGHNESS_GRID = (0.3, 0.5, 0.8)
# --sheen auto also needs the held-out log RMSE to fall by this much (natural log units)
_SHEEN_MIN_GAIN = 1e-4
# the damping's range
_LAM_MIN, _LAM_MAX = 1e-7, 1e7
# early stopping: a texel stops once an accepted step lowers its cost by less than this fraction
_TOL = 1e-3
# training pairs the start's roughness and level grid is scored on (a seeded subset)
_GRID_PAIRS = 256


@dataclass
class FitResult:
    """Fitted maps at the BTF's size (rows top to bottom) and the record of the fit.

    base_color : (H, W, 3) linear RGB in [0, 1]; normal : (H, W, 3) unit tangent-space normals
    (x right, y up, z out: OpenGL); roughness, specular : (H, W) Roughness and Specular IOR Level;
    sheen : (H, W) Sheen Weight or None; height_mm : (H, W) mm, mean zero; ao : (H, W) in [0, 1];
    texel_mm : (du, dv) mm per texel; constants : per-material scalars (ior, sheen_roughness,
    sheen_tint); stats : residuals, counts, timings; fit_error : (H, W) float64 natural-log RMSE of
    each texel's fitted model against its ABRDF over the held-out pairs (``stats["fit_error"]``
    says which pairs), >= 0, or None (a result made without it).
    """

    base_color: np.ndarray
    normal: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray
    sheen: np.ndarray | None
    height_mm: np.ndarray
    ao: np.ndarray
    texel_mm: tuple
    constants: dict
    stats: dict = field(default_factory=dict)
    fit_error: np.ndarray | None = None

    @property
    def width(self) -> int:
        return int(self.roughness.shape[1])

    @property
    def height(self) -> int:
        return int(self.roughness.shape[0])


# ---- which texels to fit ---------------------------------------------------------------------

def texel_plan(btf, path=None):
    """The SxV rows to fit and how to gather the results to the BTF's texels.

    Returns ``(rows, gather, how)``: ``rows`` (n,) int64 rows of SxV (each fitted once),
    ``gather`` (H * W,) int64 indices into ``rows`` for every texel (row-major), and a short
    description. A BTF with an index map fits the sample texels it uses; a Bonn file with
    ``<stem>_index.png`` and ``<stem>.json`` beside it (``btf extrapolate``'s outputs) fits one
    representative target texel per sample texel, after checking that the copies are exact.
    """
    n = btf.n_texels
    if btf.index_map is not None:
        rows, gather = np.unique(np.asarray(btf.index_map, np.int64), return_inverse=True)
        return rows, gather.reshape(-1), f"index map of the BTF ({rows.size} sample texels)"
    if path is not None:
        from ..extrapolate.engine import read_index_map, side_paths
        sides = side_paths(path)
        if sides["index"].is_file() and sides["record"].is_file():
            try:
                rec = json.loads(sides["record"].read_text())
                sw, sh = (int(v) for v in rec["sample"]["size_texels"])
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise BTFFormatError(f"cannot read the sample size ({e}); expected btf extrapolate's record",
                                     sides["record"], "sample.size_texels") from None
            im = read_index_map(sides["index"], sw)
            if im.shape != (btf.height, btf.width):
                raise BTFFormatError(f"index map of {im.shape[1]} x {im.shape[0]} texels; expected the BTF's "
                                     f"{btf.width} x {btf.height}", sides["index"])
            flat = im.reshape(-1)
            if flat.min() < 0 or flat.max() >= sw * sh:
                raise BTFFormatError(f"index map values in [{flat.min()}, {flat.max()}]; expected 0 to "
                                     f"{sw * sh - 1} (a {sw} x {sh} sample)", sides["index"])
            used, first, gather = np.unique(flat, return_index=True, return_inverse=True)
            rows = first.astype(np.int64)
            _check_copies(btf, rows, gather.reshape(-1), sides["index"])
            return rows, gather.reshape(-1), f"{sides['index'].name} ({rows.size} sample texels)"
    return np.arange(n, dtype=np.int64), np.arange(n, dtype=np.int64), "every texel"


def _check_copies(btf, rows, gather, path, n_check: int = 256) -> None:
    """The index map must describe the file: texels that map to one sample texel hold one SxV row."""
    rng = np.random.default_rng(0)
    t = rng.choice(gather.size, min(n_check, gather.size), replace=False)
    for fi, _ in btf._distinct_factors():
        sxv = btf.factors[fi].SxV
        a = np.asarray(sxv[np.sort(t)], np.float32)
        b = np.asarray(sxv[rows[gather[np.sort(t)]]], np.float32)
        if not np.array_equal(a, b):
            raise BTFFormatError("the index map does not match the BTF beside it (texels it maps to one sample "
                                 "texel have different eigentexture rows); expected btf extrapolate's outputs of "
                                 "this file", path)


# ---- data ------------------------------------------------------------------------------------

def _pair_dirs(btf, rows):
    lights, views = rows % btf.n_lights, rows // btf.n_lights
    return btf.lights.vectors[lights].astype(np.float64), btf.views.vectors[views].astype(np.float64), lights


def decode_block(btf, sxv_rows, pair_rows) -> np.ndarray:
    """ABRDF values including ``cos theta_light`` (n, m, 3) of SxV rows ``sxv_rows`` (n,) at BTF
    rows ``pair_rows`` (m,): :meth:`~btf_core.model.CompressedBTF.decode_sxv_rows`, with the cosine multiplied
    back in for files that divide it out."""
    v = btf.decode_sxv_rows(sxv_rows, pair_rows)
    if btf.cosine_flag:  # decoding divided it out; the ABRDF convention here includes it
        v = v * np.cos(btf.lights.theta)[np.asarray(pair_rows, np.int64) % btf.n_lights][None, :, None]
    return v


def choose_pairs(btf, n_train: int, n_holdout: int, seed: int):
    """Seeded disjoint training and held-out BTF rows (light fastest); when the BTF has fewer pairs
    than asked for, 80 % train and the rest is held out."""
    total = btf.n_rows
    rng = np.random.default_rng(seed)
    perm = rng.permutation(total)
    if n_train + n_holdout <= total:
        return np.sort(perm[:n_train]), np.sort(perm[n_train:n_train + n_holdout])
    k = max(1, int(round(0.8 * total))) if n_holdout > 0 else total
    return np.sort(perm[:k]), np.sort(perm[k:])


# ---- the model on a block --------------------------------------------------------------------

class _Model:
    """The Principled model for one block of texels against fixed pair directions (m, 3)."""

    def __init__(self, L, V, sheen_roughness=None, dtype=np.float32):
        self.L, self.V = L, V
        self.sheen_roughness = sheen_roughness
        self.dtype = np.dtype(dtype)

    @staticmethod
    def normal(slopes):
        n = np.concatenate([slopes, np.ones(slopes.shape[:-1] + (1,))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def geometry(self, slopes, dtype=None, derivatives=False) -> pm.PairGeometry:
        return pm.pair_geometry(self.normal(slopes), self.L, self.V, sheen_roughness=self.sheen_roughness,
                                dtype=self.dtype if dtype is None else dtype, slopes=derivatives)

    def lobes(self, geo, theta, sheen, derivatives=False):
        """P, Q (n, m) of parameters ``theta`` (n, p) on ``geo``; with ``derivatives`` also their
        derivatives (k, n, m) with respect to the slopes (a geometry with them), roughness, level
        (and sheen weight)."""
        _, _, r, lev, sw = _unpack(theta, sheen)
        return pm.geometry_lobes(geo, r, lev, sw, derivatives=derivatives)

    def values(self, theta, sheen, dtype=np.float64):
        """Model values (n, m, 3), the ABRDF including the cosine (double precision by default)."""
        P, Q = self.lobes(self.geometry(theta[:, 3:5], dtype), theta, sheen)
        return theta[:, None, 0:3] * P[..., None] + Q[..., None]


def _unpack(theta, sheen):
    b, slopes, r, lev = theta[:, 0:3], theta[:, 3:5], theta[:, 5], theta[:, 6]
    return b, slopes, r, lev, (theta[:, 7] if sheen else None)


def _bounds(p):
    """Lower and upper bounds (p,) of the parameters."""
    lo = np.array([0.0, 0.0, 0.0, -_SLOPE, -_SLOPE, _R_MIN, 0.0, 0.0])[:p]
    hi = np.array([1.0, 1.0, 1.0, _SLOPE, _SLOPE, _R_MAX, 1.0, 1.0])[:p]
    return lo, hi


def _luminance(x):
    """Rec. 709 luminance (...) of RGB values (..., 3), in their own precision."""
    r, g, b = metrics.LUMA_709
    return r * x[..., 0] + g * x[..., 1] + b * x[..., 2]


def _log_residual(P, Q, b, lobs, eps):
    m = b.astype(P.dtype)[:, None, :] * P[..., None] + Q[..., None]
    return np.log(np.maximum(m, 0.0) + eps) - lobs, m


def _sse(res):
    """Sum of squares (n,) of residuals (n, m, 3), accumulated in double precision."""
    return np.einsum("nmc,nmc->n", res, res, dtype=np.float64)


def _start(obs, L, V, model, sheen, eps, grid=None):
    """Robust start values (see the module docstring): (n, p) parameters. ``grid``: indices of the
    pairs the roughness and level grid is scored on, and ``model`` the model on those pairs
    (default: all pairs)."""
    n = obs.shape[0]
    lum = _luminance(obs)
    Hm = L + V
    Hm /= np.linalg.norm(Hm, axis=1, keepdims=True)
    diffuse = (V[:, 2] > np.cos(np.radians(35))) & (L[:, 2] > np.cos(np.radians(70))) & (Hm[:, 2] < np.cos(np.radians(12)))
    if diffuse.sum() < 6:  # small samplings: any pair far from the mirror direction
        diffuse = Hm[:, 2] < np.cos(np.radians(12))
    if diffuse.sum() < 3:
        diffuse = np.ones(L.shape[0], bool)
    Ls = L[diffuse]
    g = matmul_rows(lum[:, diffuse], np.linalg.pinv(Ls))  # (n, 3): lum ~ g . l
    g[:, 2] = np.maximum(g[:, 2], 1e-6)
    slopes = np.clip(g[:, :2] / g[:, 2:3], -_SLOPE, _SLOPE) * 0.7  # shading gradients overshoot
    theta = np.zeros((n, 8 if sheen else 7))
    theta[:, 3:5] = slopes
    if grid is not None:
        obs, diffuse = obs[:, grid], diffuse[grid]
    geo = model.geometry(slopes)  # the grid below changes the material only
    obs = obs.astype(model.dtype, copy=False)
    w = diffuse[None, :]

    def colour(P, Q, o):
        """The base colour (n, c) in closed form: linear least squares over the diffuse-dominated pairs."""
        num = np.einsum("nm,nmc->nc", P * w, o - Q[..., None])
        return np.clip(num / np.maximum(np.sum(P * P * w, axis=1), 1e-12)[:, None], 0.0, 1.0)

    # the grid is scored on the luminance: a third of the logarithms for the same choice of lobe
    # (the base colour is solved per channel at the chosen point)
    o = _luminance(obs)[..., None]
    lobs = np.log(np.maximum(o, 0.0) + eps)
    best = np.full(n, np.inf)
    for r in (0.15, 0.3, 0.5, 0.7, 0.9):
        for lev in (0.25, 0.5, 1.0):
            th = theta.copy()
            th[:, 5], th[:, 6] = r, lev
            if sheen:
                th[:, 7] = 0.3
            P, Q = model.lobes(geo, th, sheen)
            b = colour(P, Q, o)
            res, _ = _log_residual(P, Q, b, lobs, eps)
            cost = _sse(res)
            better = cost < best
            best[better] = cost[better]
            theta[better] = th[better]
    P, Q = model.lobes(geo, theta, sheen)
    theta[:, 0:3] = colour(P, Q, obs)
    return theta


def _normal_equations(b, P, D, inv, res):
    """J^T J (n, p, p) and J^T r (n, p) of the log residuals ``res`` (n, m, 3).

    The model is ``b_c P + Q`` with P (n, m) and the derivatives of P and Q along the k = p - 3
    non-colour parameters side by side in ``D`` (n, k, 2m): dP in ``D[..., :m]``, dQ in
    ``D[..., m:]``; ``inv`` (n, m, 3) is d log(value + eps) / d value. J never exists: the colour
    columns of channel c are ``P inv_c`` on that channel's residuals only, so one small product per
    channel gives every block of J^T J."""
    n, k, m2 = D.shape
    m = m2 // 2
    dP, dQ = D[..., :m], D[..., m:]
    p = 3 + k
    A = np.zeros((n, p, p))
    g = np.zeros((n, p))
    X = np.empty((n, 1 + k, m), D.dtype)
    b = b.astype(D.dtype)
    for c in range(3):
        w = inv[:, None, :, c]
        np.multiply(P[:, None, :], w, out=X[:, :1])
        np.multiply(b[:, c, None, None] * dP + dQ, w, out=X[:, 1:])
        M = X @ X.transpose(0, 2, 1)
        v = (X @ res[:, :, c, None])[..., 0]
        A[:, c, c] = M[:, 0, 0]
        A[:, c, 3:] = M[:, 0, 1:]
        A[:, 3:, c] = M[:, 1:, 0]
        A[:, 3:, 3:] += M[:, 1:, 1:]
        g[:, c] = v[:, 0]
        g[:, 3:] += v[:, 1:]
    return A, g


def _lm(obs, theta, model, sheen, iterations, eps, tol=0.0, cancel=None, trace=None, steps=None, values=None,
        r_floor=None):
    """Levenberg-Marquardt on log residuals for all texels at once; returns theta (n, p) and the
    costs (n,) (sums of squared log residuals).

    Single precision (``model.dtype``) and an exact Jacobian (:func:`~.principled.geometry_lobes`
    with the slopes' derivatives). A parameter on a bound that descent would push out is held there
    for the step. A rejected step keeps the Jacobian it was computed from, and a texel whose last
    step was rejected has its next trial's cost computed first, its derivatives only if it is
    accepted (on a ridge, most are not). A texel stops early once a step it accepts lowers its cost
    by less than ``tol`` (relative), or when no step can be taken (damping at its maximum, every
    parameter held); ``tol`` 0 runs every texel for all ``iterations``. The texels do not interact:
    each one's result is the same whichever others share the block.

    ``trace``: optional list; each iteration appends a dict of arrays over the texels still
    running (``rows`` their indices, ``cost`` before the step, ``trial`` the step's cost,
    ``accepted``, ``stopped``). ``steps``: optional (n,) int array, set to the steps each texel
    took (accepted or not). ``values``: optional (n, m, 3) array, set to the model values at the
    returned parameters (``model.values`` in the model's dtype, without evaluating them again).
    ``r_floor``: optional (n,) per-texel lower bound of the roughness (held like the others)."""
    lobs = np.log(np.maximum(obs, 0.0) + eps).astype(model.dtype, copy=False)
    n, m, _ = obs.shape
    p = theta.shape[1]
    theta = theta.copy()
    lo, hi = _bounds(p)
    if r_floor is not None:
        lo = np.repeat(lo[None], n, axis=0)
        lo[:, 5] = np.maximum(lo[:, 5], r_floor)
        theta[:, 5] = np.maximum(theta[:, 5], lo[:, 5])
    cost_out = np.empty(n)
    rows = np.arange(n)
    th = theta.copy()

    def derivatives(t):  # (n, p - 3, 2m): dP then dQ along the pairs
        _, _, dP, dQ = model.lobes(model.geometry(t[:, 3:5], derivatives=True), t, sheen, derivatives=True)
        return np.concatenate([dP, dQ], axis=2).transpose(1, 0, 2)

    def evaluate(t, lobs, with_derivatives):
        geo = model.geometry(t[:, 3:5], derivatives=with_derivatives)
        out = model.lobes(geo, t, sheen, derivatives=with_derivatives)
        res, mod = _log_residual(out[0], out[1], t[:, 0:3], lobs, eps)
        D = np.concatenate(out[2:], axis=2).transpose(1, 0, 2) if with_derivatives else None
        return out[0], out[1], D, res, mod, _sse(res)

    P, Q, D, res, mod, cost = evaluate(th, lobs, True)
    D = D.copy()
    lam = np.full(n, 1e-2)
    last_ok = np.ones(n, bool)
    diag_mask = np.eye(p, dtype=bool)[None]
    eye = np.eye(p)[None]
    for _ in range(int(iterations)):
        if rows.size == 0:
            break
        if cancel is not None and cancel():
            raise BTFCancelled("fit cancelled")
        inv = 1.0 / (np.maximum(mod, 0.0) + eps)  # d log(m + eps) / dm
        A, g = _normal_equations(th[:, 0:3], P, D, inv, res)
        # parameters on a bound that descent would push further out stay there: the step is a
        # Gauss-Newton step in the others, not one that clipping bends afterwards
        frozen = ((th <= lo) & (g > 0)) | ((th >= hi) & (g < 0))
        if frozen.any():
            A = np.where(frozen[:, :, None] | frozen[:, None, :], 0.0, A)
            A[frozen[:, :, None] & diag_mask] = 1.0
            g = np.where(frozen, 0.0, g)
        diag = np.einsum("npp->np", A)
        delta = -np.linalg.solve(A + (lam[:, None] * (diag + 1e-9))[:, :, None] * eye, g[..., None])[..., 0]
        # a non-finite step (an overflowing observation, single precision's range) is one that cannot
        # be taken: the texel keeps its last parameters rather than carrying NaN into the tables
        delta[~np.isfinite(delta).all(axis=1)] = 0.0
        trial = np.clip(th + delta, lo, hi)
        if steps is not None:
            steps[rows] += 1
        ok = np.zeros(rows.size, bool)
        tcost = np.empty(rows.size)
        for group, eager in ((np.nonzero(last_ok)[0], True), (np.nonzero(~last_ok)[0], False)):
            if group.size == 0:
                continue
            gP, gQ, gD, gres, gmod, gcost = evaluate(trial[group], lobs[group], eager)
            acc = gcost < cost[group]
            ok[group], tcost[group] = acc, gcost
            sel = group[acc]
            if eager and sel.size == rows.size:  # every texel accepted (often, early on): no copies
                P, Q, res, mod, D = gP, gQ, gres, gmod, gD
            elif sel.size:
                P[sel], Q[sel], res[sel], mod[sel] = gP[acc], gQ[acc], gres[acc], gmod[acc]
                D[sel] = gD[acc] if eager else derivatives(trial[sel])
        # stopped: an accepted step gained less than tol; or none can be taken (damping at its
        # maximum, or every parameter held on a bound)
        done = (ok & (cost - tcost < tol * cost)) | (~ok & ((lam >= _LAM_MAX) | np.all(trial == th, axis=1)))
        if trace is not None:
            trace.append({"rows": rows.copy(), "cost": cost.copy(), "trial": tcost, "accepted": ok, "stopped": done})
        th[ok], cost[ok] = trial[ok], tcost[ok]
        lam = np.where(ok, np.maximum(lam / 3.0, _LAM_MIN), np.minimum(lam * 4.0, _LAM_MAX))
        last_ok = ok
        if done.any():
            theta[rows[done]], cost_out[rows[done]] = th[done], cost[done]
            if values is not None:
                values[rows[done]] = mod[done]
            keep = ~done
            rows, th, lam, lobs, last_ok = rows[keep], th[keep], lam[keep], lobs[keep], last_ok[keep]
            if r_floor is not None:
                lo = lo[keep]
            P, Q, D, res, mod, cost = P[keep], Q[keep], D[keep], res[keep], mod[keep], cost[keep]
    theta[rows], cost_out[rows] = th, cost
    if values is not None:
        values[rows] = mod
    return theta, cost_out


class _Residuals:
    """Running sums of squared errors of the fitted model against the BTF (linear and log), in
    total and, for the log error, per fitted row (the fit-error map)."""

    def __init__(self, eps):
        self.eps = eps
        self.lin = self.log = 0.0
        self.count = 0
        self.row_sse, self.row_values = [], 0

    def add(self, obs, model_values):
        """``obs`` and ``model_values`` (n, m, 3): n rows of one block, m pairs."""
        self.lin += float(np.sum((model_values - obs) ** 2))
        sq = metrics.log_error(model_values, obs, self.eps) ** 2
        self.log += float(np.sum(sq))
        self.count += obs.size
        self.row_sse.append(np.sum(sq, axis=(1, 2)))
        self.row_values = int(obs.shape[1] * obs.shape[2])

    def row_log_rmse(self) -> np.ndarray:
        """(rows,) log RMSE of each row added, in the order added."""
        if not self.row_sse:
            return np.zeros(0)
        return np.sqrt(np.concatenate(self.row_sse) / self.row_values)

    def to_json(self):
        if self.count == 0:
            return {"rmse": None, "log_rmse": None, "values": 0}
        return {"rmse": float(np.sqrt(self.lin / self.count)), "log_rmse": float(np.sqrt(self.log / self.count)),
                "values": int(self.count)}


def _fit_rows(btf, rows, train, hold, opts, sheen, sheen_roughness, progress=None, cancel=None, done0=0, total=None):
    """Fit SxV rows ``rows`` block by block: parameters (n, p) and residual accumulators.

    ``progress(done0 + texels done, total)`` after each block (total: ``rows.size`` by default)."""
    L, V, _ = _pair_dirs(btf, train)
    Lh, Vh, _ = _pair_dirs(btf, hold)
    model = _Model(L, V, sheen_roughness)
    hmodel = _Model(Lh, Vh, sheen_roughness)
    # the start's roughness and level grid is scored on a seeded subset of the training pairs
    grid = None
    if train.size > _GRID_PAIRS:
        grid = np.sort(np.random.default_rng(opts.seed + 3).choice(train.size, int(_GRID_PAIRS), replace=False))
    gmodel = model if grid is None else _Model(L[grid], V[grid], sheen_roughness)
    p = 8 if sheen else 7
    out = np.empty((rows.size, p))
    rtrain, rhold = _Residuals(opts.eps), _Residuals(opts.eps)
    rtrain.steps = np.zeros(rows.size, np.int64)  # LM steps per texel, for the record
    rtrain.guarded = np.zeros(rows.size, bool)  # texels the peak guard fitted again
    probe, min_cos = _peak_probes(btf)
    for s in range(0, rows.size, int(opts.block)):
        if cancel is not None and cancel():
            raise BTFCancelled("fit cancelled")
        blk = rows[s:s + int(opts.block)]
        obs = decode_block(btf, blk, train)
        theta = _start(obs, L, V, gmodel, sheen, opts.eps, grid=grid)
        # the training residuals from the iterations' own (single-precision) model values; the
        # held-out ones, which feed the fit-error map, in double precision
        fitted = np.empty(obs.shape, model.dtype)
        theta, cost = _lm(obs, theta, model, sheen, opts.iterations, opts.eps, _TOL, cancel,
                          steps=rtrain.steps[s:s + blk.size], values=fitted)
        hobs = decode_block(btf, blk, hold) if hold.size else None
        brightest = np.max(obs.mean(axis=2), axis=1)
        if hobs is not None:
            brightest = np.maximum(brightest, np.max(hobs.mean(axis=2), axis=1))
        refitted, extra = _guard_peaks(obs, brightest, theta, cost, fitted, model, sheen, sheen_roughness, probe,
                                       min_cos, opts, cancel)
        rtrain.guarded[s:s + blk.size] = refitted
        rtrain.steps[s:s + blk.size] += extra
        out[s:s + blk.size] = theta
        rtrain.add(obs, fitted)
        if hold.size:
            rhold.add(hobs, hmodel.values(theta, sheen))
        if progress is not None:
            progress(done0 + s + blk.size, total if total is not None else rows.size)
    return out, rtrain, rhold


#: a texel's fitted peak (at the mirror direction of each sampled view, within the sampled angles)
#: may exceed the brightest value it was fitted to by this factor: a glossy lobe between the samples
#: is expected (the synthetic wood's reach 6x), a spike no sample saw is not. Above it, the texel is
#: fitted again with its roughness held at least where its peak comes within the factor, and that fit
#: is kept where the pairs cannot tell the two apart (:data:`PEAK_COST_TOLERANCE`). (Woven cloth
#: texels at the roughness floor predicted 10^5 times what any of their pairs showed: highlights
#: that neither the BTF nor the material has.)
PEAK_RATIO = 8.0
#: ... and only where that costs at most this much more (relative, the texel's training cost), unless
#: the peak was above this ratio: true Principled materials of roughness 0.2 on a sparse sampling
#: reach 32x, the cloth's spikes, which a few bright pairs pay for in the log error, 10^3-10^5x
PEAK_COST_TOLERANCE = 0.05
PEAK_LIMIT = 100.0
_PEAK_ROUNDS = 3


def _guard_peaks(obs, brightest, theta, cost, fitted, model, sheen, sheen_roughness, probe, min_cos, opts, cancel):
    """The peak guard (:data:`PEAK_RATIO`) on a fitted block: ``theta``, ``cost`` and ``fitted`` (the
    model values) are updated in place where a texel is fitted again and kept. Returns (n,) bool, the
    texels kept refitted, and (n,) int, the LM steps the refits took."""
    n = obs.shape[0]
    guarded = np.zeros(n, bool)
    extra = np.zeros(n, np.int64)
    spikes = np.arange(n)
    for _ in range(_PEAK_ROUNDS):  # a refit may move the normal or the level: check it again
        peak = _peak(theta[spikes], sheen, sheen_roughness, probe, min_cos)
        high = peak > PEAK_RATIO * brightest[spikes]
        spikes, peak = spikes[high], peak[high]
        if spikes.size == 0:
            break
        floor = _peak_floor(theta[spikes], sheen, sheen_roughness, probe, min_cos, PEAK_RATIO * brightest[spikes])
        refit = np.empty((spikes.size, *obs.shape[1:]), model.dtype)
        steps = np.zeros(spikes.size, np.int64)
        th_g, cost_g = _lm(obs[spikes], theta[spikes], model, sheen, opts.iterations, opts.eps, _TOL, cancel,
                           steps=steps, values=refit, r_floor=floor)
        extra[spikes] += steps
        # only where the pairs cannot tell the spike from the broader lobe: a glossy lobe whose
        # shoulders they sample keeps its roughness
        ok = (cost_g <= (1.0 + PEAK_COST_TOLERANCE) * cost[spikes]) | (peak > PEAK_LIMIT * brightest[spikes])
        spikes = spikes[ok]
        theta[spikes], fitted[spikes], cost[spikes] = th_g[ok], refit[ok], cost_g[ok]
        guarded[spikes] = True
    return guarded, extra


def _peak_probes(btf):
    """The views whose mirror directions probe a texel's peak (every sampled view), and the cosine of
    the most oblique sampled light (a mirror direction beyond it is not probed)."""
    return btf.views.vectors.astype(np.float64), float(np.min(btf.lights.vectors[:, 2]))


def _peak(theta, sheen, sheen_roughness, views, min_cos):
    """(n,) the model's brightest value (mean of the channels) at the mirror directions of ``views``
    about each texel's normal, where the mirror light is within the sampled angles."""
    b, slopes, r, lev, sw = _unpack(theta, sheen)
    nrm = _Model.normal(slopes)
    dn = nrm @ views.T  # (n, v)
    L = 2.0 * dn[..., None] * nrm[:, None, :] - views[None]
    ok = (L[..., 2] >= min_cos) & (dn > 0)
    kw = {"sheen_weight": sw[:, None], "sheen_roughness": sheen_roughness} if sheen else {}
    val = pm.evaluate(b[:, None, :], r[:, None], lev[:, None], nrm[:, None, :], L,
                      np.broadcast_to(views[None], L.shape), **kw)
    return np.where(ok, val.mean(axis=2), 0.0).max(axis=1)


def _peak_floor(theta, sheen, sheen_roughness, views, min_cos, bound, step=1.25):
    """(n,) the smallest roughness, in steps of ``step`` times the fitted one, at which each texel's
    peak (:func:`_peak`) is at most ``bound`` (n,); 1 where none below is."""
    floor = np.ones(len(theta))
    t = theta.copy()
    todo = np.arange(len(theta))
    while todo.size:
        t[todo, 5] = np.minimum(t[todo, 5] * step, _R_MAX)
        ok = _peak(t[todo], sheen, sheen_roughness, views, min_cos) <= bound[todo]
        last = t[todo, 5] >= _R_MAX
        floor[todo[ok]] = t[todo[ok], 5]
        todo = todo[~ok & ~last]
    return floor


def _sheen_plan(rows, opts):
    """The sheen trials: the seeded subset of up to 256 texels (sorted SxV rows) and the sheen
    roughnesses to try on it (None: a trial without sheen); none when nothing is to decide."""
    if opts.sheen == "off" or (opts.sheen == "on" and opts.sheen_roughness is not None):
        return np.zeros(0, np.int64), []
    rng = np.random.default_rng(opts.seed + 1)
    sub = np.sort(rng.choice(rows, min(256, rows.size), replace=False))
    grid = [opts.sheen_roughness] if opts.sheen_roughness is not None else list(_SHEEN_ROUGHNESS_GRID)
    return sub, grid + ([None] if opts.sheen == "auto" else [])


def _decide_sheen(btf, rows, train, hold, opts, log, progress=None, cancel=None, total=None):
    """Sheen on or off and its roughness, from the trials of :func:`_sheen_plan` (held-out log RMSE
    of each trial's fit). ``progress(done, total)`` counts the trials' texels as they finish."""
    if opts.sheen == "off":
        return False, None, None
    sub, trials = _sheen_plan(rows, opts)
    if not trials:  # sheen on at a given roughness: nothing to choose
        return True, float(opts.sheen_roughness), {"subset_texels": 0, "decision": "on"}
    scored, off = {}, None
    for k, sr in enumerate(trials):
        _, _, rh = _fit_rows(btf, sub, train, hold if hold.size else train, opts, sr is not None, sr, progress,
                             cancel, k * sub.size, total)
        if sr is None:
            off = rh.to_json()["log_rmse"]
        else:
            scored[sr] = rh.to_json()["log_rmse"]
    best = min(scored, key=scored.get)
    record = {"subset_texels": int(sub.size), "log_rmse_by_sheen_roughness": {str(k): v for k, v in scored.items()}}
    if opts.sheen == "auto":
        record["log_rmse_without_sheen"] = off
        # a gain at the single-precision floor of the iterations' residuals is no gain
        use = scored[best] < 0.97 * off and off - scored[best] > _SHEEN_MIN_GAIN
        record["decision"] = "on" if use else "off"
        if log:
            log(f"sheen auto: held-out log RMSE {scored[best]:.4f} with sheen (roughness {best}) against "
                f"{off:.4f} without: {'on' if use else 'off'}")
        return use, (best if use else None), record
    record["decision"] = "on"
    return True, best, record


# ---- height and AO ---------------------------------------------------------------------------

def integrate_normals(normal, texel_mm) -> np.ndarray:
    """Height (H, W) in mm, mean zero, whose gradient best matches the normal field (H, W, 3)
    (x right, y up, z out) in the least-squares sense over a periodic domain (Frankot-Chellappa).

    ``texel_mm`` : (du, dv) size of a texel along columns and rows, mm."""
    n = np.asarray(normal, np.float64)
    nz = np.maximum(n[..., 2], 1e-3)
    du, dv = (float(v) for v in texel_mm)
    p = -n[..., 0] / nz   # dz/du (u along columns)
    q = n[..., 1] / nz    # dz/dv with v down the rows: y is up, so dz/dv = -dz/dy = +ny/nz
    H, W = p.shape
    wu = 2.0 * np.pi * np.fft.fftfreq(W, d=du)[None, :]
    wv = 2.0 * np.pi * np.fft.fftfreq(H, d=dv)[:, None]
    denom = wu * wu + wv * wv
    denom[0, 0] = 1.0
    Z = (-1j * wu * np.fft.fft2(p) - 1j * wv * np.fft.fft2(q)) / denom
    Z[0, 0] = 0.0
    return np.real(np.fft.ifft2(Z))


def ambient_occlusion(height_mm, texel_mm, radius_mm: float | None = None, n_azimuths: int = 8) -> np.ndarray:
    """Ambient occlusion (H, W) in [0, 1] of a periodic height field (mm): per azimuth the highest
    horizon within ``radius_mm`` (default 16 texels), and ``1 - mean sin^2(elevation)``, the
    cosine-weighted fraction of the hemisphere above it."""
    h = np.asarray(height_mm, np.float64)
    du, dv = (float(v) for v in texel_mm)
    radius = 16.0 * min(du, dv) if radius_mm is None else float(radius_mm)
    steps = sorted({int(round(s)) for s in np.geomspace(1, max(1.0, radius / min(du, dv)), 8)})
    occl = np.zeros_like(h)
    for k in range(n_azimuths):
        a = 2.0 * np.pi * k / n_azimuths
        ca, sa = np.cos(a), np.sin(a)
        tan_h = np.zeros_like(h)
        for s in steps:
            dx, dy = int(round(s * ca)), int(round(s * sa))
            if dx == 0 and dy == 0:
                continue
            dist = np.hypot(dx * du, dy * dv)
            # y up: a step of +dy goes to the row above
            shifted = np.roll(h, shift=(dy, -dx), axis=(0, 1))
            np.maximum(tan_h, (shifted - h) / dist, out=tan_h)
        occl += tan_h * tan_h / (1.0 + tan_h * tan_h)
    return np.clip(1.0 - occl / n_azimuths, 0.0, 1.0)


# ---- the whole fit ---------------------------------------------------------------------------

@one_blas_thread
def fit_btf(btf, options: FitOptions | None = None, *, path=None, progress=None, cancel=None, log=None) -> FitResult:
    """Fit the Principled BSDF to every texel of ``btf`` (a :class:`~btf_core.model.CompressedBTF`).

    Parameters
    ----------
    btf : an RGB compressed BTF with a texel pitch.
    options : :class:`FitOptions`.
    path : the file ``btf`` was read from (default ``btf.source``): where ``<stem>_index.png`` is
        looked for when the BTF itself has no index map.
    progress : optional ``progress(done, total)`` callback: texels fitted, those of the sheen
        trials (``--sheen auto``: four fits of up to 256 texels) first, then the BTF's; ``done``
        rises to ``total``.
    cancel : optional callable; when it returns True the fit stops with :class:`BTFCancelled`.
    log : optional callable taking one line of text.

    BLAS runs on one thread (:func:`~btf_core.util.one_blas_thread`): the maps are the same bytes
    wherever the fit runs.
    """
    o = options or FitOptions()
    o.validate()
    name = btf.source or "BTF"
    if btf.n_channels != 3:
        raise BTFValueError(f"{name}: {btf.n_channels} channels ({', '.join(btf.channel_names)}); the Principled "
                            "fit expects RGB (3 channels)")
    if btf.pitch_mm is None:
        raise BTFValueError(f"{name}: no texel pitch (ppmm is 0); the height map needs the texels' physical size")
    t0 = time.perf_counter()
    rows, gather, how = texel_plan(btf, path if path is not None else btf.source)
    train, hold = choose_pairs(btf, int(o.pairs), int(o.holdout), o.seed)
    if log:
        log(f"fitting {rows.size} texels ({how}) over {train.size} (light, view) pairs, {hold.size} held out")
    # one progress bar for the sheen trials and the fit: both fit texels at about the same cost
    sub, trials = _sheen_plan(rows, o)
    n_trial = sub.size * len(trials)
    total = n_trial + rows.size
    sheen, sheen_r, sheen_rec = _decide_sheen(btf, rows, train, hold, o, log, progress, cancel, total)
    t_trials = time.perf_counter() - t0
    theta, rtrain, rhold = _fit_rows(btf, rows, train, hold, o, sheen, sheen_r, progress, cancel, n_trial, total)
    t_fit = time.perf_counter() - t0
    if cancel is not None and cancel():
        raise BTFCancelled("fit cancelled")

    H, W = btf.height, btf.width
    # the held-out error is the honest one; without held-out pairs the training error is all there is
    err_from = rhold if hold.size else rtrain
    fit_error = err_from.row_log_rmse()[gather].reshape(H, W)
    th = theta[gather]
    base = th[:, 0:3].reshape(H, W, 3)
    normal = _Model.normal(th[:, 3:5]).reshape(H, W, 3)
    texel_mm = (float(btf.pitch_mm), float(btf.pitch_mm))
    height = integrate_normals(normal, texel_mm)
    ao = ambient_occlusion(height, texel_mm, o.ao_radius_mm)
    constants = {"ior": 1.5}
    if sheen:
        constants.update(sheen_roughness=float(sheen_r), sheen_tint=[1.0, 1.0, 1.0])
    stats = {
        "texels_fitted": int(rows.size), "texels": int(H * W), "plan": how,
        "pairs": {"train": int(train.size), "holdout": int(hold.size), "of": int(btf.n_rows)},
        "residual_space": f"log(value + {o.eps:g}) for the fit; value = ABRDF including cos(theta_light), 1/sr",
        "train": rtrain.to_json(), "holdout": rhold.to_json(),
        "fit_error": {"pairs": "holdout" if hold.size else "train", "values_per_texel": int(err_from.row_values),
                      "unit": "natural-log RMSE per texel (the residual space)"},
        "sheen": sheen_rec or {"decision": "off"},
        "peak_guard": {"ratio": PEAK_RATIO, "texels": int(rtrain.guarded.sum()),
                       "cost_tolerance": PEAK_COST_TOLERANCE, "limit": PEAK_LIMIT,
                       "rule": "a texel whose peak at the sampled views' mirror directions exceeds this ratio times "
                               "the brightest value it was fitted to is fitted again with its roughness held at "
                               "least where the peak comes within it; kept where its training cost rises by at "
                               "most the tolerance, or where the peak was above the limit times that value"},
        "iterations": {"max": int(o.iterations), "mean": round(float(rtrain.steps.mean()), 3) if rows.size else 0.0,
                       "early_stop_tolerance": _TOL,
                       "stopped_early": round(float(np.mean(rtrain.steps < int(o.iterations))), 4) if rows.size else 0.0},
        "options": asdict(o),
        "timing_s": {"fit": round(t_fit, 3), "sheen_trials": round(t_trials, 3),
                     "per_texel_ms": round(1e3 * t_fit / max(rows.size, 1), 4),
                     "maps": round(time.perf_counter() - t0 - t_fit, 3)},
    }
    return FitResult(base, normal, th[:, 5].reshape(H, W), th[:, 6].reshape(H, W),
                     th[:, 7].reshape(H, W) if sheen else None, height, ao, texel_mm, constants, stats,
                     fit_error)
