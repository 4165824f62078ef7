"""Automatic parameters by held-out retrieval on the overlap (``btf extrapolate --auto``).

Where the sample lies in the scans (:mod:`.locate`), every scan texel of the overlap has a known
true sample texel. Each parameter set is scored by doing there what the extrapolation does
everywhere, with the answer hidden:

1. a seeded subset of overlap scan texels (``n_queries``) is queried, with the target constraint
   vectors the engine would build for them (calibrated colours and descriptors, the scans' own
   windows);
2. against the constraint vectors of the sample texels **outside** a (2 ``exclusion`` + 1)^2
   neighbourhood of the query's true texel, so that no query can find itself or the texels that
   share its window or its immediate surroundings: the situation of a target texel beyond the
   sample, which has no twin in it;
3. the ABRDF of the texel retrieved (or, with ``blend``, of the K retrieved combined) is compared
   with the true texel's ABRDF, decoded from the sample itself over a seeded subset of ``rows``
   light-view pairs: the RMSE of ``log(value + 0.01)`` (the evaluation's log error, which the goal
   is stated in) is the score; the linear RMSE is reported beside it.

Parameters searched: the descriptor (both kinds), R (0, 1, 2) and the ratio w_s / w_c. Only the ratio
matters for the nearest neighbour (``|C^B - C^S|^2 = w_s^2 D_surface + w_c^2 D_colour``), so both
distance parts are computed once per descriptor and R with one BLAS product each, and every ratio
is an argmin over their weighted sum: the whole grid costs little more than its largest R. The
chosen set is reported with w_c = 10 (the paper's scale) and w_s = 10 x the ratio (w_s = 1, w_c = 0
for "surface only"). With ``blend`` K the descriptor, R and ratio are chosen by the score of the
K-blend at the default bandwidth, then the bandwidth from :data:`BANDWIDTHS`.

The held-out search is exact (brute force); the extrapolation itself uses the engine's search. The
descriptor statistics of the scans for the "standardise" descriptor model are the overlap box's,
not the whole scans' (a close stand-in, and the affine model, which uses the sample's statistics,
is the one chosen on every synthetic family).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..errors import BTFCancelled, BTFValueError
from ..util import one_blas_thread
from ..metrics import log_error
from . import appearance as apm
from . import blend as bl
from . import constraints as con
from . import descriptors as desc
from .matching import btf_images, colour_factors, matching_lights

RATIOS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 1.0, 2.0, np.inf)
RADII = (0, 1, 2)
BANDWIDTHS = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4)
EXCLUSION = 8
N_QUERIES = 512
N_ROWS = 512
CONTRAST_BLOCK = 48  # side (texels) of each fold's block for the copy's contrast
TRAINING_PAIRS = 32768  # at most this many overlap pairs fit the appearance term's regression


@dataclass
class AutoResult:
    """The outcome of :func:`choose_parameters`.

    params : the chosen :class:`~.engine.ExtrapolationParams` (the base's other fields kept).
    score : held-out log-RMSE of the chosen set; linear : its linear RMSE.
    table : every set scored: dicts with descriptor, R, ratio, ws, wc, log_rmse, rmse (sorted, best first).
    retrieved : {(descriptor, R, ratio): (n_queries, K) sample texel indices retrieved} (for tests).
    truth_texels : (n_queries,) the queries' true sample texels; exclusion : the neighbourhood radius.
    appearance : the learned term of the distance (:mod:`.appearance`) where its chosen weight is > 0.
    """

    params: object
    score: float
    linear: float
    table: list
    retrieved: dict = field(repr=False, default_factory=dict)
    truth_texels: np.ndarray | None = field(repr=False, default=None)
    exclusion: int = EXCLUSION
    record: dict = field(default_factory=dict)
    appearance: apm.AppearanceModel | None = field(repr=False, default=None)


def _weights(ratio: float) -> tuple[float, float]:
    return (1.0, 0.0) if not np.isfinite(ratio) else (10.0 * ratio, 10.0)


def _scan_box(scans, location, h, w, halo):
    """Rows and columns of the scans that hold the overlap plus ``halo`` texels."""
    H, W = scans.shape
    jj, ii = np.mgrid[0:h, 0:w]
    x, y = location.to_target(ii, jj)
    x0, x1 = int(max(0, np.floor(x.min()) - halo)), int(min(W, np.ceil(x.max()) + halo + 1))
    y0, y1 = int(max(0, np.floor(y.min()) - halo)), int(min(H, np.ceil(y.max()) + halo + 1))
    return x0, x1, y0, y1


def choose_parameters(btf, scans, location, calibration, base=None, *, radii=RADII, kinds=desc.KINDS,
                      ratios=RATIOS, n_queries: int = N_QUERIES, exclusion: int = EXCLUSION, rows: int = N_ROWS,
                      blend: int | None = None, bandwidths=BANDWIDTHS, appearance_weights=apm.WEIGHTS,
                      seed: int = 0, progress=None, cancel=None) -> AutoResult:
    """Choose w_s, w_c, R and the descriptor by held-out retrieval on the overlap.

    Parameters
    ----------
    btf : the sample; scans : the scan set (ScanSet or opened); location : a found
        :class:`~.locate.Location`; calibration : a :class:`~.calibrate.Calibration` (or None: the
        paper's colour factors and standardisation).
    base : :class:`~.engine.ExtrapolationParams` whose theta, search, nprobe and seed are kept.
    radii, kinds, ratios : the grid (ratio = w_s / w_c; ``inf``: surface only).
    n_queries : overlap texels queried; exclusion : Chebyshev radius (texels) around each query's
        true texel that is not searched; rows : light-view pairs in the ABRDF score.
    blend : K to score K-blends (and choose their bandwidth), or None for plain copying.
    appearance_weights : the weights of the learned appearance term tried with the chosen set
        (:mod:`.appearance`; 0: the paper's search); ``base.appearance_weight``, where given, is the one
        tried. Each is scored on the same queries in two folds, the overlap's left and right halves,
        the regression fitted on the other half; the bandwidth is chosen again for each.
    progress, cancel : as the engine's.
    """
    from .engine import ExtrapolationParams
    base = base or ExtrapolationParams()
    if location is None or not location.found:
        raise BTFValueError("choose_parameters: the sample was not found in the scans; nothing to hold out")
    if exclusion < 0:
        raise BTFValueError(f"exclusion {exclusion}; expected >= 0 texels")
    t_start = time.perf_counter()
    h, w = btf.height, btf.width
    Rmax = max(radii)
    con.sample_candidates(w, h, Rmax)
    K = None if blend is None else int(blend)
    steps = len(kinds) * len(radii) + 3
    done = [0]

    def tick():
        if cancel is not None and cancel():
            raise BTFCancelled("automatic parameters cancelled")
        done[0] += 1
        if progress is not None:
            progress(min(done[0], steps), steps)

    match = matching_lights(btf, scans.lamp_azimuths_deg, base.theta_deg)
    B0 = btf_images(btf, match)
    B = B0 if calibration is None else calibration.btf_images(B0)
    scan_dirs = desc.light_vectors(scans.lamp_azimuths_deg, scans.lamp_angle_deg)
    x0, x1, y0, y1 = _scan_box(scans, location, h, w, Rmax + 2)
    box = [im[:, x0:x1] for im in scans.rows(y0, y1)]
    if calibration is None:
        f = colour_factors(np.mean([b.reshape(-1, 3).mean(0) for b in B0], 0),
                           np.mean([im.reshape(-1, 3).mean(0) for im in box], 0)).astype(np.float32)
        box = [im * f for im in box]
    else:
        box = [calibration.colour.apply(k, im) for k, im in enumerate(box)]
    bh, bw = box[0].shape[:2]

    # queries: box texels whose window lies in the box and whose true texel lies in the sample
    yy, xx = np.mgrid[Rmax:bh - Rmax, Rmax:bw - Rmax]
    si, sj = location.to_sample(xx + x0, yy + y0)
    ti, tj = np.rint(si).astype(np.int64), np.rint(sj).astype(np.int64)
    inside = (ti >= 0) & (ti < w) & (tj >= 0) & (tj < h)
    qy, qx, ti, tj = yy[inside], xx[inside], ti[inside], tj[inside]
    if qy.size < 16:
        raise BTFValueError(f"choose_parameters: only {qy.size} overlap texels to query; expected at least 16")
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(qy.size, min(n_queries, qy.size), replace=False))
    pairs = (qy, qx, ti, tj)  # every overlap texel: the appearance term's training pairs
    qy, qx, ti, tj = qy[pick], qx[pick], ti[pick], tj[pick]
    truth_tex = tj * w + ti
    row_sel = np.sort(rng.choice(btf.n_rows, min(rows, btf.n_rows), replace=False))
    decode = _Decoder(btf, row_sel)
    true_vals = decode.values(decode.coefficients(truth_tex[:, None], np.ones((truth_tex.size, 1), np.float32)))
    tick()

    table, retrieved, best_blend, descriptors = [], {}, None, {}
    for kind in kinds:
        raw_b = desc.raw_surface(B, kind, match.directions)
        mb = desc.Moments(2)
        mb.add(raw_b)
        d_b = desc.standardise(raw_b, mb.mean, mb.std, name=f"sample: {kind} descriptor")
        dcal = None if calibration is None else calibration.descriptors.get(kind)
        raw_s = desc.raw_surface(box, kind, scan_dirs)
        if dcal is not None and dcal.model == "affine":
            d_s = desc.standardise(dcal.apply(raw_s), mb.mean, mb.std, name=f"scans: {kind} descriptor")
        else:
            ms = desc.Moments(2)
            ms.add(raw_s)
            d_s = desc.standardise(raw_s, ms.mean, ms.std, name=f"scans: {kind} descriptor")
        descriptors[kind] = (d_b, d_s)
        fb = con.texel_features(B, d_b, 1.0, 1.0)
        fs = con.texel_features(box, d_s, 1.0, 1.0)
        for R in radii:
            cand = con.sample_candidates(w, h, R)
            vb = con.sample_vectors(fb, R)
            vq = _windows(fs, qy, qx, R)  # the query windows, straight from the box
            surf = np.zeros(con.TEXEL_CHANNELS, bool)
            surf[:2] = True
            surf = np.tile(surf, (2 * R + 1) ** 2)
            found = _held_out_knn(vb, vq, surf, cand % w, cand // w, ti, tj, exclusion, ratios, K or 1)
            for ratio, (idx, d2) in zip(ratios, found):
                src = cand[idx]
                retrieved[(kind, R, float(ratio))] = src
                # copying: the nearest; blending: the K at the default bandwidth
                wts = bl.blend_weights(d2, bl.DEFAULT_BANDWIDTH) if K else np.ones((idx.shape[0], 1), np.float32)
                use = src if K else src[:, :1]
                coef = decode.coefficients(use, wts)
                lg, lin = decode.scores(coef, true_vals)
                ws, wc = _weights(ratio)
                table.append({"descriptor": kind, "R": R, "ratio": float(ratio), "ws": ws, "wc": wc,
                              "log_rmse": lg, "rmse": lin})
                if K and (best_blend is None or lg < best_blend[0]):
                    best_blend = (lg, kind, R, float(ratio), src, d2)
            tick()

    table.sort(key=lambda r: r["log_rmse"])
    best = table[0]
    chosen = dict(ws=best["ws"], wc=best["wc"], R=best["R"], descriptor=best["descriptor"])
    bw_scores = {}
    if K:
        _, kind, R, ratio, src, d2 = best_blend
        for b in bandwidths:
            coef = decode.coefficients(src, bl.blend_weights(d2, b))
            bw_scores[float(b)] = decode.scores(coef, true_vals)
        bw = min(bw_scores, key=lambda b: bw_scores[b][0])
        chosen.update(blend=K, blend_bandwidth=bw)
        score, linear = bw_scores[bw]
    else:
        score, linear = best["log_rmse"], best["rmse"]
    tick()
    fixed = base.appearance_weight is not None
    weights = (base.appearance_weight,) if fixed else tuple(appearance_weights)
    model, app_record = None, None
    if any(a > 0 for a in weights):
        d_b, d_s = descriptors[chosen["descriptor"]]
        model, app_record, found = _choose_appearance(
            btf, con.texel_features(B, d_b, chosen["ws"], chosen["wc"]),
            con.texel_features(box, d_s, chosen["ws"], chosen["wc"]), chosen["R"], pairs, pick, decode, true_vals,
            exclusion, weights, K, bandwidths, fixed)
        if found is None:  # too little overlap to learn it: the paper's search, and the record says why
            chosen["appearance_weight"] = 0.0
        else:
            a, bw, score, linear = found
            chosen["appearance_weight"] = a
            if K:
                chosen["blend_bandwidth"] = bw
    tick()
    params = replace(base, **chosen)
    paper = next((r for r in table if r["descriptor"] == "difference" and r["R"] == 1 and r["ratio"] == 0.1), None)
    record = {"chosen": {k: (v if not isinstance(v, np.floating) else float(v)) for k, v in chosen.items()},
              "held_out_log_rmse": round(score, 5), "held_out_rmse": round(linear, 6),
              "paper_defaults_held_out_log_rmse": None if paper is None else round(paper["log_rmse"], 5),
              "queries": int(qy.size), "exclusion_texels": int(exclusion), "rows": int(row_sel.size),
              "score_meaning": "RMSE of log(value + 0.01) of the retrieved (or blended) sample ABRDF against the "
                               "query's true sample texel, over the rows; queries never search within the "
                               "exclusion radius of their true texel",
              "grid": {"descriptors": list(kinds), "R": list(radii),
                       "ratio_ws_over_wc": [r if np.isfinite(r) else "inf" for r in ratios]},
              "table": [{k: (round(v, 5) if isinstance(v, float) and np.isfinite(v) else v) for k, v in r.items()
                         if k != "ratio"} for r in table[:12]],
              "time_s": round(time.perf_counter() - t_start, 3)}
    if K:
        record["bandwidth_scores"] = {f"{b:g}": [round(v[0], 5), round(v[1], 6)] for b, v in bw_scores.items()}
    if app_record is not None:
        record["appearance"] = app_record
    return AutoResult(params, float(score), float(linear), table, retrieved, truth_tex, exclusion, record, model)


def _choose_appearance(btf, fb, fs, R, pairs, pick, decode, true_vals, exclusion, weights, K, bandwidths, fixed):
    """The learned appearance term (:mod:`.appearance`) for the chosen set: each weight scored by the
    held-out retrieval in two folds (queries in one half of the sample's columns, the regression
    fitted on the pairs of the other half, ``exclusion`` columns apart), then the model fitted on
    every pair (at most :data:`TRAINING_PAIRS`) for the weight taken.

    fb, fs : the sample's and the box's texel features at the chosen weights; pairs : (qy, qx, ti, tj)
    of every overlap texel; pick : the held-out queries among them; fixed : take the one weight given
    (scored beside 0) instead of the best. Returns (model or None, record, (weight, bandwidth, log
    RMSE, RMSE) of the weight taken, or None where the term could not be fitted).
    """
    t0 = time.perf_counter()
    h, w = btf.height, btf.width
    qy, qx, ti, tj = pairs
    cand = con.sample_candidates(w, h, R)
    vb = con.sample_vectors(fb, R)
    pos = np.full(w * h, -1, np.int64)
    pos[cand] = np.arange(cand.size)
    truth_pos = pos[tj * w + ti]  # the true texel's candidate row, where its window lies in the sample
    feats, kept = apm.sample_features(decode, w * h)
    rng = np.random.default_rng(1)

    def fit(rows):  # the regression on pairs ``rows`` (at most TRAINING_PAIRS of them) and its scales
        if rows.size > TRAINING_PAIRS:
            rows = np.sort(rng.choice(rows, TRAINING_PAIRS, replace=False))
        x, y, v = _windows(fs, qy[rows], qx[rows], R), feats[tj[rows] * w + ti[rows]], vb[truth_pos[rows]]
        fitted = apm.fit_map(x, y)
        return fitted, apm.scales(x, y, v, fitted), rows.size

    weights = sorted({float(a) for a in weights} | {0.0})
    record = {"weights_tried": weights, "features": int(feats.shape[1]), "feature_variance_kept": round(kept, 5),
              "ridge": apm.RIDGE, "folds": "the held-out queries in one half of the sample's columns, the "
                                           "regression fitted on the overlap pairs of the other half"}
    bws = tuple(bandwidths) if K else (None,)
    sq = {(a, b): [0.0, 0.0] for a in weights for b in bws}  # pooled squared errors: log, linear
    n_vals = 0
    mid = w // 2
    contrasts = {a: [] for a in weights}
    grid = np.full((int(qy.max()) + 1, int(qx.max()) + 1), -1, np.int64)
    grid[qy, qx] = np.arange(qy.size)
    sb = np.hstack([feats[cand], vb]).astype(np.float32)  # the sample's joined vectors, features unscaled
    surf = np.zeros(sb.shape[1], bool)
    surf[:feats.shape[1]] = True
    for test_left in (True, False):
        test = np.flatnonzero((ti[pick] < mid) if test_left else (ti[pick] >= mid))
        train = np.flatnonzero((truth_pos >= 0) & ((ti >= mid + exclusion) if test_left else (ti < mid - exclusion)))
        if test.size == 0:
            continue
        if train.size < 16:
            record["skipped"] = f"{train.size} training pairs in a fold; expected at least 16"
            return None, record, None
        (xm, coef, ym), (s_c, s_a), _ = fit(train)
        gammas = [apm.gamma_for(a, s_c, s_a) for a in weights]  # the features' scale for each weight

        def search(rows, K_):
            q = _windows(fs, qy[rows], qx[rows], R)
            return _held_out_knn(sb, np.hstack([(q - xm) @ coef + ym, q]).astype(np.float32), surf, cand % w,
                                 cand // w, ti[rows], tj[rows], exclusion, gammas, K_)

        tv = true_vals[test]
        n_vals += tv.size
        for a, (idx, d2) in zip(weights, search(pick[test], K or 1)):
            src = cand[idx]
            for b in bws:
                wts = bl.blend_weights(d2, b) if K else np.ones((idx.shape[0], 1), np.float32)
                lg, lin = decode.scores(decode.coefficients(src if K else src[:, :1], wts), tv)
                sq[(a, b)][0] += lg * lg * tv.size
                sq[(a, b)][1] += lin * lin * tv.size
        # the fine contrast of the nearest texels' copy over a block of this half, against the truth's
        block = _block(grid, ti, mid, test_left, CONTRAST_BLOCK)
        if block is not None:
            truth_block = tj[block] * w + ti[block]
            for a, (idx, _) in zip(weights, search(block.reshape(-1), 1)):
                contrasts[a].append(_copy_contrast(btf, cand[idx[:, 0]].reshape(block.shape), truth_block))
    rmse = {key: (float(np.sqrt(v[0] / n_vals)), float(np.sqrt(v[1] / n_vals))) for key, v in sq.items()}
    by_weight = {a: min(((rmse[(a, b)], b) for b in bws), key=lambda t: t[0][0]) for a in weights}
    contrast = {a: float(np.mean(c)) for a, c in contrasts.items() if c}
    record["scores_by_weight"] = {f"{a:g}": {"log_rmse": round(v[0][0], 5), "rmse": round(v[0][1], 6),
                                             **({"blend_bandwidth": v[1]} if K else {}),
                                             **({"copy_contrast": round(contrast[a], 4)} if a in contrast else {})}
                                  for a, v in by_weight.items()}
    # a weight whose copy is flatter than the paper's search's is not taken: its retrieval drifts to
    # typical texels. Only the direction counts: the overlap's level of contrast can be far from the
    # target's (a leather with 40 deg wrinkles: 1.10 of the truth's there, 0.47 in the evaluation)
    eligible = [a for a in weights if a == 0 or not contrast or contrast[a] >= contrast[0.0]]
    best = next(a for a in weights if a > 0) if fixed else min(eligible, key=lambda a: (by_weight[a][0][0], a))
    record["weight"] = best
    record["chosen_by"] = ("given" if fixed else "held-out log RMSE among the weights whose copy is no flatter than "
                           "the paper's search's copy"
                           + ("" if contrast else "; no block to measure the contrast on"))
    (lg, lin), bw = by_weight[best]
    if best == 0:
        record["time_s"] = round(time.perf_counter() - t0, 3)
        return None, record, (0.0, bw, lg, lin)
    fitted, (s_c, s_a), n_train = fit(np.flatnonzero(truth_pos >= 0))
    record.update(training_pairs=n_train, rms_constraint_distance=round(s_c, 6), rms_feature_error=round(s_a, 6),
                  time_s=round(time.perf_counter() - t0, 3))
    model = apm.AppearanceModel(best, apm.gamma_for(best, s_c, s_a), *fitted, feats, record)
    return model, record, (best, bw, lg, lin)


def _windows(features, qy, qx, R) -> np.ndarray:
    """The constraint vectors (m, 14 (2R + 1)^2) float32 of the windows of radius R around box texels
    ``(qy, qx)`` of ``features`` (all of them inside it)."""
    offs = np.arange(-R, R + 1)
    win = features[qy[:, None, None] + offs[None, :, None], qx[:, None, None] + offs[None, None, :]]
    return np.ascontiguousarray(win.reshape(qy.size, (2 * R + 1) ** 2 * con.TEXEL_CHANNELS), np.float32)


def _block(grid, ti, mid, left, size):
    """A square of overlap texels (indices into the pairs, (n, n)) of side at most ``size`` whose true
    texels all lie in one half of the sample's columns (``left``: below ``mid``), around that half's
    middle; None where no square of at least 8 fits."""
    half = np.where(grid >= 0, (ti[np.maximum(grid, 0)] < mid) == left, False)
    ys, xs = np.nonzero(half)
    if ys.size == 0:
        return None
    cy, cx = int(np.median(ys)), int(np.median(xs))
    for n in range(size, 7, -4):
        y0, x0 = cy - n // 2, cx - n // 2
        if y0 >= 0 and x0 >= 0 and y0 + n <= grid.shape[0] and x0 + n <= grid.shape[1] and \
                half[y0:y0 + n, x0:x0 + n].all():
            return grid[y0:y0 + n, x0:x0 + n]
    return None


def _copy_contrast(btf, got, truth) -> float:
    """The top view's fine contrast of sample texels ``got`` (n, n) over that of ``truth`` (n, n), as
    ``btf evaluate`` measures it (its lights, view and high-pass; the mean ratio over the lights)."""
    from ..evaluate import contrast_pairs, top_view_highpass_std
    lights, view = contrast_pairs(btf)
    rows = btf.row(lights, np.full(lights.size, view))

    def std(tex):
        return top_view_highpass_std(btf.decode_sxv_rows(tex.reshape(-1), rows), tex.shape[0])

    return float(np.mean(std(got) / np.maximum(std(truth), 1e-12)))


def _held_out_knn(vb, vq, surf, cx, cy, ti, tj, exclusion, ratios, K):
    """For every ratio, the K nearest candidates (indices into ``vb``, squared distances at w_c = 1,
    w_s = ratio) outside each query's exclusion square. Exact, in float64 per chunk of queries."""
    n = vb.shape[0]
    sb, cb = vb[:, surf].astype(np.float32), vb[:, ~surf].astype(np.float32)
    nsb, ncb = np.einsum("ij,ij->i", sb, sb), np.einsum("ij,ij->i", cb, cb)
    out = [(np.empty((vq.shape[0], K), np.int64), np.empty((vq.shape[0], K), np.float32)) for _ in ratios]
    step = max(1, (1 << 23) // n)
    for s in range(0, vq.shape[0], step):
        sq, cq = vq[s:s + step, surf], vq[s:s + step, ~surf]
        Ds = np.einsum("ij,ij->i", sq, sq)[:, None] - 2.0 * (sq @ sb.T) + nsb[None, :]
        Dc = np.einsum("ij,ij->i", cq, cq)[:, None] - 2.0 * (cq @ cb.T) + ncb[None, :]
        np.maximum(Ds, 0, out=Ds)
        np.maximum(Dc, 0, out=Dc)
        near = (np.abs(cx[None, :] - ti[s:s + step, None]) <= exclusion) & \
               (np.abs(cy[None, :] - tj[s:s + step, None]) <= exclusion)
        Ds[near] = np.inf  # the excluded neighbourhood: inf in both parts, so in every weighted sum
        Dc[near] = np.inf
        D = np.empty_like(Dc)
        rows = np.arange(Dc.shape[0])[:, None]
        for r, ratio in enumerate(ratios):
            if not np.isfinite(ratio):
                D[:] = Ds
            elif ratio == 0:
                D[:] = Dc
            else:
                np.multiply(Ds, np.float32(ratio * ratio), out=D)
                D += Dc
            if K == 1:
                part = np.argmin(D, axis=1)[:, None]
            else:
                part = np.argpartition(D, K - 1, axis=1)[:, :K] if K < n else np.broadcast_to(np.arange(n), D.shape)
            dp = D[rows, part]
            order = np.argsort(dp, axis=1, kind="stable")
            out[r][0][s:s + step] = np.take_along_axis(part, order, axis=1)
            out[r][1][s:s + step] = np.take_along_axis(dp, order, axis=1)
    return out


class _Decoder:
    """Decoded sample ABRDFs over a subset of rows, from (blended) coefficients."""

    def __init__(self, btf, rows):
        self.btf = btf
        self.rows = np.asarray(rows, np.int64)
        self.U = [btf.channel_U(c)[self.rows] for c in range(btf.n_channels)]
        self.lights = (self.rows % btf.n_lights)[None, :]

    def coefficients(self, src, weights) -> list:
        """Per factor (m, k) blended coefficient rows of sample texels ``src`` (m, K)."""
        return [bl.blend_rows(self.btf.factors[fi].SxV, src, weights, np.float32)
                for fi, _ in self.btf._distinct_factors()]

    def values(self, coef) -> np.ndarray:
        raw = np.empty((coef[0].shape[0], self.rows.size, self.btf.n_channels), np.float64)
        for fi, chans in self.btf._distinct_factors():
            for c in chans:
                raw[:, :, c] = coef[fi] @ self.U[c].T
        return self.btf._finish(raw, self.lights)

    def scores(self, coef, true_vals) -> tuple[float, float]:
        """(log RMSE, RMSE) of the decoded ``coef`` against ``true_vals`` (the evaluation's errors)."""
        v = self.values(coef)
        lg = log_error(v, true_vals)
        return float(np.sqrt(np.mean(lg ** 2))), float(np.sqrt(np.mean((v - true_vals) ** 2)))


@one_blas_thread
def auto_extrapolate(btf, scans, params=None, *, blend: int | None = None, progress=None, cancel=None, log=None,
                     band_texels: int | None = None, bands=None, n_queries: int = N_QUERIES, exclusion: int = EXCLUSION,
                     **grid):
    """``btf extrapolate --auto``: locate the sample, calibrate on the overlap, choose the parameters
    by held-out retrieval and extrapolate with them. Where the sample is not found, the paper's
    method with ``params`` (its defaults unless given) and ``blend``; the record says why.

    Returns the engine's :class:`~.engine.Extrapolation`; its record has an ``auto`` entry (the
    location, calibration residuals, chosen parameters, held-out score and table, the time of each
    step). ``progress(done, total)`` runs over all steps; ``cancel`` stops any of them. ``bands``: where
    the final extrapolation's search runs (:func:`.engine.extrapolate`).
    """
    from .calibrate import calibrate
    from .engine import BAND_TEXELS, ExtrapolationParams, check_compatible, extrapolate
    from .locate import locate_sample
    base = params or ExtrapolationParams()
    base.validate()
    check_compatible(btf, scans, base)
    H = scans.shape[0]
    pre = 3 * H  # the auto steps count as one engine pass's worth of progress
    total = pre + 3 * H

    def stage(offset, span):
        def prog(done, tot):
            if progress is not None:
                progress(offset + int(span * done / max(tot, 1)), total)
        return prog

    say = log or (lambda _line: None)
    times = {}
    t0 = time.perf_counter()
    match = matching_lights(btf, scans.lamp_azimuths_deg, base.theta_deg)
    B = btf_images(btf, match)
    loc = locate_sample(B, scans, progress=stage(0, pre // 6), cancel=cancel)
    times["locate_s"] = round(time.perf_counter() - t0, 3)
    auto = {"location": loc.to_json()}
    calibration = appearance = None
    run_params = replace(base, blend=blend if blend is not None else base.blend)
    if loc.found:
        say(f"sample found at ({loc.origin[0]:.2f}, {loc.origin[1]:.2f}), turned "
            f"{auto['location']['rotation_deg']:.2f} deg, NCC {loc.score:.3f}")
        t0 = time.perf_counter()
        scan_dirs = desc.light_vectors(scans.lamp_azimuths_deg, scans.lamp_angle_deg)
        calibration = calibrate(B, scans, loc, match.directions, scan_dirs)
        times["calibrate_s"] = round(time.perf_counter() - t0, 3)
        if cancel is not None and cancel():
            raise BTFCancelled("automatic parameters cancelled")
        stage(0, pre)(pre // 3, pre)
        t0 = time.perf_counter()
        res = choose_parameters(btf, scans, loc, calibration, base, blend=run_params.blend, n_queries=n_queries,
                                exclusion=exclusion, progress=stage(pre // 3, pre - pre // 3), cancel=cancel,
                                **grid)
        times["choose_s"] = round(time.perf_counter() - t0, 3)
        run_params, appearance = res.params, res.appearance
        auto.update(res.record, fallback=False)
        say(f"chosen: R = {run_params.R}, ws = {run_params.ws:g}, wc = {run_params.wc:g}, {run_params.descriptor}"
            + (f", blend {run_params.blend} (bandwidth {run_params.blend_bandwidth:g})" if run_params.blend else "")
            + (f", appearance weight {run_params.appearance_weight:g}" if run_params.appearance_weight is not None
               else "") + f"; held-out log RMSE {res.score:.4f}")
    else:
        auto.update(fallback=True, fallback_meaning="the sample was not found in the scans: the paper's method "
                                                    "(mean colour ratio, standardised descriptors) with the "
                                                    "parameters given")
        say(f"sample not found in the scans ({loc.reason}): the paper's method with the parameters given")
        if run_params.appearance_weight:
            say(f"appearance weight {run_params.appearance_weight:g} dropped: its term is learned where the sample "
                "lies in the scans")
        run_params = replace(run_params, appearance_weight=None)
    if progress is not None:
        progress(pre, total)
    t0 = time.perf_counter()
    result = extrapolate(btf, scans, run_params, progress=stage(pre, total - pre), cancel=cancel, log=log,
                         band_texels=band_texels or BAND_TEXELS, calibration=calibration,
                         appearance=appearance, bands=bands)
    times["extrapolate_s"] = round(time.perf_counter() - t0, 3)
    if (run_params.blend or 0) >= 2 and run_params.blend_sharpen is None:
        # the blend's fine detail back, as much as the copy of its nearest texels has at the same place
        from . import sharpen
        t0 = time.perf_counter()
        gain, rec = sharpen.choose_gain_for(btf, result, wrap=run_params.tileable)
        sharpen.sharpen_result(result, gain, periodic=run_params.tileable, chosen_by="auto", extra=rec)
        run_params = replace(run_params, blend_sharpen=gain)
        result.record["params"]["blend_sharpen"] = gain  # the gain the output has, as for a given one
        times["sharpen_s"] = round(time.perf_counter() - t0, 3)
        say(f"blend sharpen {gain:g}: the top view's contrast {rec['contrast_ratio_by_gain'][f'{gain:g}']:.3f} "
            "of the nearest texels' copy")
    auto["timing_s"] = times
    auto["params"] = asdict(run_params)
    result.record["auto"] = auto
    return result
