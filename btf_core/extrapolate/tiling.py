"""Seamless output (``btf extrapolate --tileable``): join the target's opposite edges with minimum-error cuts.

The extrapolated BTF covers the scanned piece, whose left and right (top and bottom) edges are
different parts of the material: repeated, it shows a seam. As in image quilting (Efros and Freeman
2001), the last ``m`` columns are laid over the first ``m`` and a cut runs through that overlap where
the two agree best; left of the cut the texels come from the last columns, right of it from the
first. The last ``m`` columns are then dropped, so the tile's right edge continues into its left
edge through texels that were neighbours in the extrapolation. The same is done for the rows, with a
cut that is itself periodic across the columns, so the corners tile too.

The output is ``(W - m) x (H - m)`` texels. Outside the two bands ``[0, m)`` (columns and rows) every
texel is the extrapolation's texel at the same position, bit for bit; inside them texels come from the
opposite edge, so a ground truth matches only the interior (:func:`interior`). Nothing is averaged: a
cut chooses between two texels, so the material keeps its contrast.

A cut's cost is Kwatra et al.'s (2003): how much the texels on either side of the seam differ from
those that would have been there, for the pairs it puts side by side and, where it moves a column
from one row to the next, one above the other; two texels differ by the squared difference of their
log top views under scanner-like lights (:func:`appearance_features`; :func:`texel_features`, the
ABRDF's own L2 difference, is dominated by a glossy material's highlights). Without an overlap given, each axis searches half to twice the
default one and keeps the overlap whose cut costs least (the smallest within 5 %), so a weave or a
print joins in phase.

Example
-------
>>> import numpy as np
>>> plan = tile_plan(np.zeros((8, 10, 1), np.float32), 3)
>>> plan.shape, plan.overlap
((5, 7), (3, 3))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BTFValueError

__all__ = ["TilePlan", "default_overlap", "tile_plan", "texel_features", "appearance_features", "interior",
           "requested_overlap",
           "wrap_ratio",
           "seam_ratio"]

#: the overlap when none is given: an eighth of the shorter side, at least this many texels
MIN_OVERLAP = 4
#: the largest overlap searched when none is given: the bands' features are held in memory
MAX_SEARCHED_OVERLAP = 256


def default_overlap(width: int, height: int) -> int:
    """Overlap (texels) for a ``width x height`` target: an eighth of the shorter side, at least 4."""
    return max(MIN_OVERLAP, int(round(min(width, height) / 8)))


@dataclass
class TilePlan:
    """Where every texel of the tile comes from.

    source : (H', W') int, the flat (row-major) index into the ``W x H`` extrapolation of each tile texel.
    overlap : (m_x, m_y), texels; the tile is ``(W - m_x) x (H - m_y)``.
    column_cut : (H,) int, per row of the extrapolation, the first column taken from the left edge.
    row_cut : (W',) int, per column of the tile, the first row taken from the top edge.
    cost : the cuts' mean cost per row and, for scale, the mean step between horizontal and vertical
        neighbours in the extrapolation; ``seam_step_ratio_x`` (``_y``): the mean step across the
        column (row) cut over a neighbour step, 1 where a seam is like any two neighbours.
    """

    source: np.ndarray
    overlap: tuple
    column_cut: np.ndarray
    row_cut: np.ndarray
    cost: dict
    search: dict | None = None

    @property
    def shape(self) -> tuple:
        return tuple(self.source.shape)

    def to_json(self) -> dict:
        h, w = self.shape
        mx, my = self.overlap
        return {"overlap_texels": [mx, my], "size_texels": [w, h],
                "interior": {"x0": mx, "y0": my, "x1": w, "y1": h},
                **({"overlap_search": self.search} if self.search else {}),
                "method": "minimum-error cuts through an overlap of the opposite edges (image quilting); "
                          "texels chosen, never averaged",
                "cut_cost": {k: float(v) for k, v in self.cost.items()}}


def texel_features(factors, texels) -> np.ndarray:
    """Per texel, a vector whose squared distances are squared ABRDF differences.

    factors : the BTF's :class:`~btf_core.model.Factor` list; texels : (n,) flat SxV row indices.
    Returns (n, sum of k) float32: each factor's rows times the R of U's QR factorisation.
    """
    out = []
    for f in factors:
        r = np.linalg.qr(np.asarray(f.U, np.float64), mode="r")
        rows = np.asarray(f.SxV[np.asarray(texels, np.int64)], np.float64)
        out.append((rows @ r.T).astype(np.float32))
    return np.concatenate(out, axis=1)


def appearance_features(btf, texels) -> np.ndarray:
    """Per texel, what a seam is seen by: the log of its top view under the sampled lights nearest the
    scanner-like directions (:func:`btf_core.evaluate.contrast_pairs`), (n, lights x channels) float32.

    btf : a BTF without index map (the sample, or materialised eigentextures); texels : (n,) its texels.
    The ABRDF's L2 difference over all directions (:func:`texel_features`) is the highlights' on a
    glossy material: on a wood it found joins a hundredth of a neighbour step that showed as seams
    14 times one in the top view (the grain's colour).
    """
    from ..evaluate import contrast_pairs, decode_pairs
    from ..metrics import LOG_EPS
    lights, view = contrast_pairs(btf)
    v = decode_pairs(btf, np.asarray(texels, np.int64), view * btf.n_lights + lights)
    return np.log(np.maximum(v, 0.0) + LOG_EPS).reshape(len(v), -1).astype(np.float32)


def _cut(cost: np.ndarray, lo: int, hi: int, up=None, down=None, *, closed: bool = False) -> np.ndarray:
    """Minimum-cost path down ``cost`` (n, m): one column in [lo, hi) per row, moving at most one
    column between rows. ``up`` (n - 1, m): the extra cost of moving from column j in row i to j + 1
    in row i + 1 (at [i, j]); ``down`` likewise from j to j - 1. ``closed``: the last row's column is
    within one of the first's, so a cut across a periodic image is periodic too (the closing move is
    not charged). Returns (n,) int."""
    n, m = cost.shape
    c = np.full((n, m), np.inf)
    c[:, lo:hi] = cost[:, lo:hi]
    up = np.zeros((max(n - 1, 0), m)) if up is None else up
    down = np.zeros((max(n - 1, 0), m)) if down is None else down
    path = _paths(c, up, down, None)
    if not closed or abs(int(path[0]) - int(path[-1])) <= 1:
        return path
    # closed: one pass per starting column, all at once; the starts near the open path's ends, where
    # the cheapest closed one begins unless the whole overlap is alike (then any closed cut will do)
    near = {j for e in (path[0], path[-1]) for j in range(int(e) - 4, int(e) + 5) if lo <= j < hi}
    closed_path = _paths(c, up, down, np.array(sorted(near)))
    return closed_path if closed_path is not None else path


def _paths(c, up, down, starts):
    """The DP of :func:`_cut`: the cheapest path from row 0 to row n - 1 (``starts`` None), or the
    cheapest that ends within one column of where it starts, over ``starts`` (None if none can)."""
    n, m = c.shape
    big = np.inf
    if starts is None:
        acc = c[:1].copy()
    else:
        acc = np.full((len(starts), m), big)
        acc[np.arange(len(starts)), starts] = c[0, starts]
    back = np.zeros((n, *acc.shape), np.int8)
    pad = np.full((acc.shape[0], 1), big)
    for i in range(1, n):
        from_left = np.concatenate((pad, acc[:, :-1] + up[i - 1, :-1]), axis=1)  # j - 1 -> j
        from_right = np.concatenate((acc[:, 1:] + down[i - 1, 1:], pad), axis=1)  # j + 1 -> j
        stay_or_right = np.minimum(acc, from_right)
        b = np.where(acc <= from_right, 0, 1)
        back[i] = np.where(from_left <= stay_or_right, -1, b)  # ties: left, then stay (as argmin)
        acc = c[i][None, :] + np.minimum(from_left, stay_or_right)
    if starts is None:
        s, e = 0, int(np.argmin(acc[0]))
    else:
        total = np.where(np.abs(starts[:, None] - np.arange(m)[None, :]) <= 1, acc, big)
        s, e = np.unravel_index(int(np.argmin(total)), total.shape)
        if not np.isfinite(total[s, e]):
            return None
    path = np.empty(n, np.int64)
    path[-1] = e
    for i in range(n - 1, 0, -1):
        path[i - 1] = path[i] + back[i, s, path[i]]
    return path


def _sq(a, b):
    return np.sum((a - b) ** 2, axis=-1, dtype=np.float64)


def _cost(A, B):
    """The cost of a cut through an overlap, A the strip taken from the cut on and B the one taken
    before it, both (n, m, d): how much the texels on either side of the seam differ from the ones
    that would have been there, A's and B's own (Kwatra et al. 2003, graph-cut textures), from
    ``D = |A - B|^2`` (n, m). ``step`` (n, m): the cut at column j puts B's j - 1 beside A's j:
    ``D[j - 1] + D[j]``; ``up`` and ``down`` (n - 1, m): where the cut moves from j to j + 1 (column j:
    A above, B below) or to j - 1 (column j - 1: B above, A below), the same for that vertical pair.
    Zero where the strips agree, as a weave joined in phase: the steps a seam makes then are the
    texture's own. (The steps themselves as the cost, tried, preferred joining a texel to a copy of
    itself: a periodic texture joined one texel out of phase costs nothing.)"""
    D = _sq(A, B)
    step = np.full(D.shape, np.inf)
    step[:, 1:] = D[:, :-1] + D[:, 1:]
    up = D[:-1] + D[1:]
    down = np.zeros_like(up)
    down[:, 1:] = D[:-1, :-1] + D[1:, :-1]
    return step, up, down


#: a searched overlap: the smallest whose cut adds at most this much more than the best one's (a larger
#: overlap gives a cut more room but the tile less of the material)
SEARCH_TOLERANCE = 0.05


def _axis_cut(first, last, overlaps, closed: bool):
    """The overlap and cut of one axis. ``first``, ``last`` (n, M, d): features of the first and last M
    columns (M = the largest overlap tried); ``overlaps``: the m to try. Returns (m, cut, step cost
    along the cut per row, {m: cost per row})."""
    M = first.shape[1]
    tried = {}
    overlaps = list(overlaps)
    coarse = overlaps[::3] if len(overlaps) > 12 else overlaps
    for m in coarse:
        tried[m] = _try_overlap(first, last, M, m, closed)
    if coarse is not overlaps:  # then every overlap near the three best: a weave's minimum is a few wide
        best3 = sorted(tried, key=lambda k: tried[k][0])[:3]
        for m in sorted({k for b in best3 for k in range(b - 2, b + 3) if k in overlaps} - set(tried)):
            tried[m] = _try_overlap(first, last, M, m, closed)
    best = min(v[0] for v in tried.values())
    m = min(k for k, v in tried.items() if v[0] <= (1 + SEARCH_TOLERANCE) * best)
    return m, tried[m][1], tried[m][2], {k: round(v[0], 6) for k, v in sorted(tried.items())}


def _try_overlap(first, last, M, m, closed):
    """(cost per row, cut, mean step cost along it) of the overlap m (:func:`_axis_cut`)."""
    step, up, down = _cost(first[:, :m], last[:, M - m:])
    cut = _cut(step, 1, m, up, down, closed=closed)
    n = len(cut)
    moves = np.diff(cut)
    total = step[np.arange(n), cut].sum() + up[np.arange(n - 1), cut[:-1]][moves == 1].sum() \
        + down[np.arange(n - 1), cut[:-1]][moves == -1].sum()
    return float(total / n), cut, float(step[np.arange(n), cut].mean())


def tile_plan(features, overlap, *, width: int | None = None, height: int | None = None,
              n_neighbours: int = 1 << 16, seed: int = 0) -> TilePlan:
    """The tile of a ``width x height`` extrapolation.

    features : (H, W, d) array of the texels' features (:func:`texel_features`), or a function of an
        int array of flat texel indices returning their features (``idx.shape + (d,)``), so that only
        the overlap bands are ever computed (with ``width`` and ``height`` given).
    overlap : m >= 2 texels, less than half of each side; or a range (lo, hi): each axis takes the
        overlap in it whose cut adds the least (the smallest within :data:`SEARCH_TOLERANCE` of the
        least), which for a periodic texture (a weave, a print) is one that makes the tile a whole
        number of periods.
    n_neighbours : neighbouring pairs drawn (seeded) for the cost's scale.
    """
    if callable(features):
        feat, W, H = features, int(width), int(height)
    else:
        arr = np.asarray(features)
        H, W = arr.shape[:2]
        flat = arr.reshape(H * W, -1)
        feat = lambda idx: flat[idx]  # noqa: E731
    lo, hi = (int(overlap), int(overlap)) if np.ndim(overlap) == 0 else (int(overlap[0]), int(overlap[1]))
    if lo < 2 or hi < lo or 2 * hi >= min(W, H):
        what = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise BTFValueError(f"tile overlap {what} texels for a {W} x {H} target; expected 2 <= overlap < half "
                            f"the shorter side ({max(2, (min(W, H) - 1) // 2)} at most)")
    overlaps = range(lo, hi + 1)
    rows = np.arange(H)[:, None]
    x = np.arange(hi)[None, :]
    # columns: the last m columns over the first m; cut >= 1 so that column 0 of the tile comes from
    # column W - m, the neighbour of the tile's last column W - m - 1
    mx, col_cut, cost_c, tried_x = _axis_cut(feat(rows * W + x), feat(rows * W + W - hi + x), overlaps, False)
    Wt = W - mx
    xt = np.arange(Wt)
    col_src = np.where(xt[None, :] < col_cut[:, None], Wt + xt[None, :], xt[None, :])  # (H, Wt) column in E
    comp = rows * W + col_src  # (H, Wt): flat index into E of the column-joined image
    # rows: the last m rows of the column-joined image over its first m, with a periodic cut
    my, row_cut, cost_r, tried_y = _axis_cut(np.swapaxes(feat(comp[:hi]), 0, 1),
                                             np.swapaxes(feat(comp[H - hi:]), 0, 1), overlaps, True)
    Ht = H - my
    y = np.arange(Ht)
    row_src = np.where(y[:, None] < row_cut[None, :], Ht + y[:, None], y[:, None])  # (Ht, Wt)
    source = np.take_along_axis(comp, row_src, axis=0)
    rng = np.random.default_rng(seed)
    n = int(min(n_neighbours, H * (W - 1)))
    py, px = rng.integers(0, H, n), rng.integers(0, W - 1, n)
    scale_x = np.mean(np.sum((feat(py * W + px + 1) - feat(py * W + px)) ** 2, axis=1, dtype=np.float64))
    py, px = rng.integers(0, H - 1, n), rng.integers(0, W, n)
    scale_y = np.mean(np.sum((feat((py + 1) * W + px) - feat(py * W + px)) ** 2, axis=1, dtype=np.float64))
    # the steps across the cuts themselves, against a neighbour step: what a repeat shows (1: a seam
    # like any two neighbours)
    ys = np.arange(H)
    seam_x = np.mean(np.sum((feat(ys * W + Wt + col_cut - 1) - feat(ys * W + col_cut)) ** 2, axis=-1))
    xs = np.arange(Wt)
    seam_y = np.mean(np.sum((feat(comp[Ht + row_cut - 1, xs]) - feat(comp[row_cut, xs])) ** 2, axis=-1))
    dtype = np.int32 if H * W < 2 ** 31 else np.int64
    cost = {"column_cut": cost_c, "row_cut": cost_r, "neighbours_x": float(scale_x), "neighbours_y": float(scale_y),
            "seam_step_ratio_x": float(seam_x / scale_x) if scale_x > 0 else float("nan"),
            "seam_step_ratio_y": float(seam_y / scale_y) if scale_y > 0 else float("nan")}
    plan = TilePlan(source.astype(dtype), (mx, my), col_cut, row_cut, cost)
    if lo != hi:
        plan.search = {"overlaps_tried": [lo, hi], "tolerance": SEARCH_TOLERANCE,
                       "columns_cost_per_row": tried_x, "rows_cost_per_row": tried_y}
    return plan


def requested_overlap(record: dict):
    """What :func:`tile_plan` was asked for, from a record's ``tiling``: the searched range, or the
    overlap given (to plan the same tile again)."""
    if record.get("overlap_search"):
        return tuple(record["overlap_search"]["overlaps_tried"])
    return int(record["overlap_texels"][0])


def interior(plan_or_record) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the tile's texels that are the extrapolation's own (a record's
    ``tiling`` or a :class:`TilePlan`)."""
    rec = plan_or_record.to_json() if isinstance(plan_or_record, TilePlan) else plan_or_record
    i = rec["interior"]
    return int(i["x0"]), int(i["y0"]), int(i["x1"]), int(i["y1"])


def wrap_ratio(image) -> dict:
    """How a map's wrap-around steps compare with its steps inside.

    image : (H, W) or (H, W, c). Returns ``columns`` (``rows``): the mean squared difference across the
    right/left (bottom/top) edge over the mean between neighbouring columns (rows), 1.0 when the edges
    join like any two neighbours; and ``columns_rank`` (``rows_rank``): the fraction of neighbouring
    column (row) pairs inside whose step is smaller, so a seam is within the interior's own spread
    when that is below 1; ``columns_max`` (``rows_max``): the largest step inside, same units. One
    pair of edges is one sample: on a 128-texel map a joined edge's ratio varies by about +-30 %, hence
    the rank, and :func:`seam_ratio` for every seam of a tile at once.
    """
    a = np.asarray(image, np.float64)
    a = a.reshape(a.shape[0], a.shape[1], -1)
    inner_y = np.mean((a[1:] - a[:-1]) ** 2, axis=(1, 2))
    inner_x = np.mean((a[:, 1:] - a[:, :-1]) ** 2, axis=(0, 2))
    wrap_y = np.mean((a[0] - a[-1]) ** 2)
    wrap_x = np.mean((a[:, 0] - a[:, -1]) ** 2)

    def ratio(w, inner):
        return float(w / inner.mean()) if inner.mean() > 0 else float("nan")
    return {"columns": ratio(wrap_x, inner_x), "rows": ratio(wrap_y, inner_y),
            "columns_rank": float(np.mean(inner_x < wrap_x)), "rows_rank": float(np.mean(inner_y < wrap_y)),
            "columns_max": ratio(inner_x.max(), inner_x), "rows_max": ratio(inner_y.max(), inner_y)}


def seam_ratio(image, source, width: int) -> dict:
    """The steps a repeat of the tile shows where its texels were not neighbours in the extrapolation
    (along the cuts, the wrap-around included), over the steps between texels that were.

    image : (H', W') or (H', W', c), a map of the tile; source : :attr:`TilePlan.source` (H', W');
    width : W, the extrapolation's width. Pairs are taken periodically (the tile repeated). Returns
    ``ratio`` (mean squared step over seam pairs / over the others), ``pairs`` (how many seam pairs),
    and the same per axis.
    """
    a = np.asarray(image, np.float64)
    a = a.reshape(a.shape[0], a.shape[1], -1)
    src = np.asarray(source, np.int64)
    out = {"pairs": 0}
    seam_sum = seam_n = rest_sum = rest_n = 0.0
    for axis, step, name in ((1, 1, "columns"), (0, int(width), "rows")):
        nxt = np.roll(src, -1, axis=axis)
        d = np.mean((np.roll(a, -1, axis=axis) - a) ** 2, axis=2)
        seam = nxt != src + step
        out[name] = float(d[seam].mean() / d[~seam].mean()) if seam.any() and (~seam).any() else float("nan")
        seam_sum += d[seam].sum()
        seam_n += seam.sum()
        rest_sum += d[~seam].sum()
        rest_n += (~seam).sum()
        out["pairs"] += int(seam.sum())
    out["ratio"] = float((seam_sum / seam_n) / (rest_sum / rest_n)) if seam_n and rest_n else float("nan")
    return out
