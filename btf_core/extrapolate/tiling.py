"""Seamless output (``btf extrapolate --tileable``): join the target's opposite edges with minimum-error cuts.

The extrapolated BTF covers the scanned piece, whose left and right (top and bottom) edges are
different parts of the material: repeated, it shows a seam. As in image quilting (Efros and Freeman
2001), the last ``m`` columns are laid over the first ``m`` and a cut runs through that overlap where
the two agree best; left of the cut the texels come from the last columns, right of it from the
first. The last ``m`` columns are then dropped, so the tile's right edge continues into its left
edge through texels that were neighbours in the extrapolation. The same is done for the rows, with a
cut that is itself periodic across the columns, so the corners tile too.

Where the opposite edges' structure meets out of phase along the seam (a wood's rings a few texels
higher, a print's stripes a little to the side), no cut joins them: each axis also matches the two
strips along the seam (:func:`_shift`) and takes that displacement up across the band, moving texels
along the seam so that both strips meet where the cut runs (:func:`_try_overlap`).

The output is ``(W - m) x (H - m)`` texels. Outside the two bands ``[0, m)`` (columns and rows) every
texel is the extrapolation's texel at the same position, bit for bit; inside them texels come from the
opposite edge, so a ground truth matches only the interior (:func:`interior`). Nothing is averaged: a
cut chooses between two texels, so the material keeps its contrast.

A cut's cost is Kwatra et al.'s (2003): how much the texels on either side of the seam differ from
those that would have been there, for the pairs it puts side by side and, where it moves a column
from one row to the next, one above the other; two texels differ by the squared difference of their
top views under scanner-like lights (:func:`appearance_features`, in two spaces, each tried, the tile
whose repeat shows less kept; :func:`texel_features`, the ABRDF's own L2 difference, is dominated by
a glossy material's highlights). Without an overlap given, each axis searches half to twice the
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

__all__ = ["TilePlan", "default_overlap", "tile_plan", "texel_features", "appearance_features", "FEATURE_SPACES",
           "feature_function", "seam_figure", "seams_measured", "measure_seams", "interior",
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
    warp : per axis (``columns``, ``rows``) whose seam was bent: the largest and the mean displacement
        taken up along it (texels) and the largest slope; None where both were joined straight.
    """

    source: np.ndarray
    overlap: tuple
    column_cut: np.ndarray
    row_cut: np.ndarray
    cost: dict
    search: dict | None = None
    warp: dict | None = None

    @property
    def shape(self) -> tuple:
        return tuple(self.source.shape)

    def to_json(self) -> dict:
        h, w = self.shape
        mx, my = self.overlap
        return {"overlap_texels": [mx, my], "size_texels": [w, h],
                "interior": {"x0": mx, "y0": my, "x1": w, "y1": h},
                **({"overlap_search": self.search} if self.search else {}),
                "method": "minimum-error cuts through an overlap of the opposite edges (image quilting), "
                          "the edges' displacement along a seam taken up across its band; texels chosen, "
                          "never averaged",
                "warp": self.warp or {},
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


#: The spaces a tile's cuts are planned in (:func:`appearance_features`): each is tried and the tile
#: whose repeat shows the smaller steps (:func:`seam_figure`, measured as :func:`measure_seams` does)
#: is kept. "log": the log top view under the sampled lights nearest 37.5 deg at four azimuths and the
#: normal, which joins a wood's dim grain and a print's stripes; "sqrt": the square root of the top
#: view under the matching lights (the scans' lamps), which weighs the bright strands of a chaotic
#: fibre as the measured steps do (its seams 1.16 / 1.10 neighbour steps in the log space, 0.94 / 0.92
#: in this one; the wallpaper's bends 0.96 against 2.06 the other way).
FEATURE_SPACES = ("log", "sqrt")


def appearance_features(btf, texels, space: str = "log", matching=None) -> np.ndarray:
    """Per texel, what a seam is seen by: its top view under a few lights, (n, lights x channels)
    float32, in one of :data:`FEATURE_SPACES`.

    btf : a BTF without index map (the sample, or materialised eigentextures); texels : (n,) its texels.
    space : "log" (the log of the top view under the sampled lights nearest the scanner-like
        directions, :func:`btf_core.evaluate.contrast_pairs`) or "sqrt" (the square root of the top
        view under ``matching``, (lights, view) indices: the extrapolation's matching lights).
    The ABRDF's L2 difference over all directions (:func:`texel_features`) is the highlights' on a
    glossy material: on a wood it found joins a hundredth of a neighbour step that showed as seams
    14 times one in the top view (the grain's colour).
    """
    from ..evaluate import contrast_pairs, decode_pairs
    from ..metrics import LOG_EPS
    if space == "log":
        lights, view = contrast_pairs(btf)
    elif space == "sqrt":
        if matching is None:
            raise BTFValueError("appearance features in the 'sqrt' space need the matching lights (lights, view)")
        lights, view = np.asarray(matching[0], np.int64), int(matching[1])
    else:
        raise BTFValueError(f"appearance feature space {space!r}; expected one of {', '.join(FEATURE_SPACES)}")
    v = np.maximum(decode_pairs(btf, np.asarray(texels, np.int64), view * btf.n_lights + lights), 0.0)
    v = np.log(v + LOG_EPS) if space == "log" else np.sqrt(v)
    return v.reshape(len(v), -1).astype(np.float32)


def feature_function(btf, texels, space: str = "log", matching=None):
    """The features :func:`tile_plan` takes, as a function of target indices: ``idx`` (any shape) ->
    (``idx.shape + (d,)``) :func:`appearance_features` of ``btf``'s rows ``texels[idx]`` (the sample's
    rows through an index map), or of its rows ``idx`` themselves (``texels`` None: materialised
    eigentextures)."""
    def feat(idx):
        rows = idx.reshape(-1) if texels is None else texels[idx.reshape(-1)]
        return appearance_features(btf, rows, space, matching).reshape(*idx.shape, -1)
    return feat


def seams_measured(seams: dict, n_lights: int) -> dict:
    """:func:`seam_ratio`'s result as the record's ``tiling.seams`` holds it."""
    return {**seams, "measured_on": f"the tile's top view under the {n_lights} matching lights, repeated"}


def seam_figure(seams: dict) -> float:
    """One figure for what a repeat shows, from :func:`seam_ratio`'s result: the mean step over every
    pair that was not a natural neighbour (seam and bent pairs together) over the natural pairs'."""
    n_s, n_b = int(seams["pairs"]), int(seams.get("bent_pairs", 0))
    total = (seams["ratio"] * n_s if n_s else 0.0) + (seams["bent_ratio"] * n_b if n_b else 0.0)
    return float(total / (n_s + n_b)) if n_s + n_b else 0.0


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
#: the largest displacement along a seam that a join takes up (texels), and its largest slope across
#: the overlap band (texels along per texel across)
MAX_SHIFT = 32
SHIFT_SLOPE = 0.25
#: the texels each side along the seam over which a displacement is compared
SHIFT_WINDOW = 6
#: a displacement's cost per texel of it (up to the largest) and per texel it moves along the seam, in
#: the median comparison's units: rings or stripes repeat, and of two matches the nearer one bends less
SHIFT_PRIOR = 0.3
SHIFT_MOVE = 0.3
#: a warped join is taken only where its cut costs at most this fraction of the straight one's. (Its
#: bent rows are not charged: Kwatra's measure counts each texel moved by one along a wood's rings as
#: a step across them, and found a 5.6x seam cheaper than rings bent into each other.)
WARP_GAIN = 0.8


def _axis_cut(first, last, overlaps, closed: bool):
    """The overlap and cut of one axis. ``first``, ``last`` (n, M, d): features of the first and last M
    columns (M = the largest overlap tried); ``overlaps``: the m to try. Returns (m, cut, step cost
    along the cut per row, {m: cost per row}, warp: None or the (n, m) rows of each strip)."""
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
    return m, tried[m][1], tried[m][2], {k: round(v[0], 6) for k, v in sorted(tried.items())}, tried[m][3]


def _try_overlap(first, last, M, m, closed):
    """(cost per row, cut, mean step cost along it, warp) of the overlap m (:func:`_axis_cut`).

    warp : None (a straight join), or (ia, ib, shift): the (n, m) positions along the seam in the first
    and the last strip of each band texel, and the (n,) displacement taken up. The last strip's texel
    i lies at i + s_i in the first (:func:`_shift`); across the band (x = 0 .. m - 1, t = x / (m - 1))
    the first strip is read at i + s_i (1 - t) and the last at i - s_i t, so both meet wherever the
    cut runs, and each is itself at its pinned edge: the last strip where it continues the tile's far
    edge (t = 0), the first where the untouched interior begins (t = 1). Texels are moved, never mixed.
    The warp is kept where its cut costs at most :data:`WARP_GAIN` of the straight one's.
    """
    A, B = first[:, :m], last[:, M - m:]
    straight = _cut_through(A, B, closed)
    S = min(MAX_SHIFT, int(SHIFT_SLOPE * (m - 1)))
    if S < 1:
        return straight
    shift = _shift(A, B, S, closed)
    if not shift.any():
        return straight
    n = A.shape[0]
    t = np.arange(m) / (m - 1)
    i = np.arange(n)[:, None]
    wrap = (lambda k: k % n) if closed else (lambda k: np.clip(k, 0, n - 1))
    taken = np.rint(shift[:, None] * t[None, :]).astype(np.int64)  # so that ia - ib is the shift itself
    ia = wrap(i + shift[:, None] - taken)
    ib = wrap(i - taken)
    warped = _cut_through(A, B, closed, (ia, ib, wrap))
    if warped[0] < WARP_GAIN * straight[0]:
        return (*warped[:3], (ia, ib, shift))
    return straight


def _cut_through(A, B, closed, warp=None):
    """(cost per row, cut, mean step cost along it, None) of the strips A (from the cut on) and B, read
    straight or through ``warp`` = (ia, ib, wrap) (:func:`_try_overlap`)."""
    step, up, down = _cost(A, B) if warp is None else _warped_cost(A, B, *warp)
    m = A.shape[1]
    cut = _cut(step, 1, m, up, down, closed=closed)
    n = len(cut)
    moves = np.diff(cut)
    total = step[np.arange(n), cut].sum() + up[np.arange(n - 1), cut[:-1]][moves == 1].sum() \
        + down[np.arange(n - 1), cut[:-1]][moves == -1].sum()
    return float(total / n), cut, float(step[np.arange(n), cut].mean()), None


def _warped_cost(A, B, ia, ib, wrap):
    """:func:`_cost` of the strips read through a warp: each side's texel against the one that would
    have been beside (above, below) the other side's in *its* strip. Read straight this is ``_cost``;
    bent, it charges a cut that falls where a strip's source row moves (a step across the rings) and
    not one that falls where the two sides are aligned."""
    m = A.shape[1]
    x = np.arange(m)[None, :]
    Aw, Bw = A[ia, x], B[ib, x]
    step = np.full(Aw.shape[:2], np.inf)
    step[:, 1:] = _sq(B[ib[:, :-1], x[:, 1:]], Aw[:, 1:]) + _sq(A[ia[:, 1:], x[:, :-1]], Bw[:, :-1])
    # up, at [i, j]: column j, A's texel in row i above B's in row i + 1
    up = _sq(A[wrap(ia[:-1] + 1), x], Bw[1:]) + _sq(B[wrap(ib[1:] - 1), x], Aw[:-1])
    # down, at [i, j]: column j - 1, B's texel in row i above A's in row i + 1
    down = np.zeros_like(up)
    xl = x[:, :-1]
    down[:, 1:] = _sq(B[wrap(ib[:-1, :-1] + 1), xl], Aw[1:, :-1]) + _sq(A[wrap(ia[1:, :-1] - 1), xl], Bw[:-1, :-1])
    return step, up, down


def _shift(A, B, S, closed):
    """Per texel i along the seam, the displacement s_i (|s_i| <= S, moving at most one texel per
    texel along the seam) by which the last strip's texels lie from the first's: ``B[i] ~ A[i + s_i]``,
    compared over the whole overlap and a window of :data:`SHIFT_WINDOW` texels each side. A wood's
    rings meet the opposite edge a few texels higher or lower, a print's stripes a little to the side:
    no cut joins those, a shift taken up across the band does."""
    from scipy import ndimage
    n = A.shape[0]
    ks = np.arange(-S, S + 1)
    a = A.reshape(n, -1).astype(np.float64)
    b = B.reshape(n, -1).astype(np.float64)
    rows = (np.arange(-S, n + S) % n) if closed else np.clip(np.arange(-S, n + S), 0, n - 1)
    windows = np.lib.stride_tricks.sliding_window_view(a[rows], len(ks), axis=0)  # (n, m d, 2S + 1)
    # |b_i - a_(i+k)|^2 over the overlap, as norms and one correlation per shift
    norms_a = np.einsum("if,if->i", a, a)[rows][np.arange(n)[:, None] + np.arange(len(ks))[None, :]]
    D = (np.einsum("if,if->i", b, b)[:, None] + norms_a - 2 * np.einsum("if,ifk->ik", b, windows)) / A.shape[1]
    D = ndimage.uniform_filter1d(D, 2 * SHIFT_WINDOW + 1, axis=0, mode="wrap" if closed else "nearest")
    scale = float(np.median(D)) or 1.0
    D = D + SHIFT_PRIOR * scale * np.abs(ks)[None, :] / S  # of two equal matches, the smaller shift
    move = np.full((n - 1, len(ks)), SHIFT_MOVE * scale)
    return _cut(D, 0, len(ks), move, move, closed=closed) - S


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
    mx, col_cut, cost_c, tried_x, warp_x = _axis_cut(feat(rows * W + x), feat(rows * W + W - hi + x), overlaps,
                                                     False)
    Wt = W - mx
    xt = np.arange(Wt)
    left = xt[None, :] < col_cut[:, None]
    col_src = np.where(left, Wt + xt[None, :], xt[None, :])  # (H, Wt) column in E
    row_src = np.broadcast_to(rows, (H, Wt)).copy()
    if warp_x is not None:  # the band's rows, shifted along the seam
        ia, ib, _ = warp_x
        row_src[:, :mx] = np.where(left[:, :mx], ib, ia)
    comp = row_src * W + col_src  # (H, Wt): flat index into E of the column-joined image
    # rows: the last m rows of the column-joined image over its first m, with a periodic cut
    my, row_cut, cost_r, tried_y, warp_y = _axis_cut(np.swapaxes(feat(comp[:hi]), 0, 1),
                                                     np.swapaxes(feat(comp[H - hi:]), 0, 1), overlaps, True)
    Ht = H - my
    y = np.arange(Ht)
    top = y[:, None] < row_cut[None, :]
    row_src = np.where(top, Ht + y[:, None], y[:, None])  # (Ht, Wt)
    col_in = np.broadcast_to(xt[None, :], (Ht, Wt)).copy()
    if warp_y is not None:  # the band's columns (of the periodic column-joined image), shifted
        ia, ib, _ = warp_y  # (Wt, my), along the seam first
        col_in[:my] = np.where(top[:my], ib.T, ia.T)
    source = comp[row_src, col_in]
    rng = np.random.default_rng(seed)
    n = int(min(n_neighbours, H * (W - 1)))
    py, px = rng.integers(0, H, n), rng.integers(0, W - 1, n)
    scale_x = np.mean(np.sum((feat(py * W + px + 1) - feat(py * W + px)) ** 2, axis=1, dtype=np.float64))
    py, px = rng.integers(0, H - 1, n), rng.integers(0, W, n)
    scale_y = np.mean(np.sum((feat((py + 1) * W + px) - feat(py * W + px)) ** 2, axis=1, dtype=np.float64))
    # the steps across the cuts themselves, against a neighbour step: what a repeat shows (1: a seam
    # like any two neighbours)
    ys, xs = np.arange(H), np.arange(Wt)
    seam_x = np.mean(np.sum((feat(comp[ys, col_cut - 1]) - feat(comp[ys, col_cut])) ** 2, axis=-1))
    seam_y = np.mean(np.sum((feat(source[row_cut - 1, xs]) - feat(source[row_cut, xs])) ** 2, axis=-1))
    dtype = np.int32 if H * W < 2 ** 31 else np.int64
    cost = {"column_cut": cost_c, "row_cut": cost_r, "neighbours_x": float(scale_x), "neighbours_y": float(scale_y),
            "seam_step_ratio_x": float(seam_x / scale_x) if scale_x > 0 else float("nan"),
            "seam_step_ratio_y": float(seam_y / scale_y) if scale_y > 0 else float("nan")}
    warp = {name: {"max_shift_texels": int(np.abs(w[2]).max()), "mean_shift_texels": float(np.abs(w[2]).mean()),
                   "max_slope": float(np.abs(w[2]).max() / max(m - 1, 1))}
            for name, w, m in (("columns", warp_x, mx), ("rows", warp_y, my)) if w is not None}
    plan = TilePlan(source.astype(dtype), (mx, my), col_cut, row_cut, cost, warp=warp or None)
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

    image : (H', W') or (H', W', c), a map of the tile, or a sequence of such (a top view under several
        lights, decoded one at a time: a step is then the mean over all of their channels); source :
        :attr:`TilePlan.source` (H', W'); width : W, the extrapolation's width. Pairs are taken
        periodically (the tile repeated). A pair is
    *natural* where the second texel's source is the first's neighbour in that direction; *bent* where
    it is within one texel of that neighbour (a warp moved it along the seam: a diagonal neighbour, the
    same texel, or one texel further on); a *seam* pair otherwise. Returns ``ratio`` (mean squared step
    over seam pairs / over natural pairs, both axes), ``pairs`` (how many seam pairs), the same per
    axis (``columns``, ``rows``), and for the bent pairs ``bent_pairs`` and ``bent_ratio`` (their mean
    step over the natural pairs', what a bend adds across the rings or stripes it bends).
    """
    images = (image,) if isinstance(image, np.ndarray) else image
    src = np.asarray(source, np.int64)
    sy, sx = np.divmod(src, int(width))
    steps = {"columns": np.zeros(src.shape), "rows": np.zeros(src.shape)}
    channels = 0
    for img in images:  # one at a time: a 2048^2 top view under four lights would be 200 MB at once
        a = np.asarray(img)
        a = (a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)).reshape(*a.shape[:2], -1)
        channels += a.shape[2]
        for axis, name in ((1, "columns"), (0, "rows")):
            steps[name] += np.sum(np.square(np.roll(a, -1, axis=axis) - a, dtype=np.float64), axis=2)
    out = {"pairs": 0, "bent_pairs": 0}
    sums = {"seam": [0.0, 0], "natural": [0.0, 0], "bent": [0.0, 0]}
    for axis, (ey, ex), name in ((1, (0, 1), "columns"), (0, (1, 0), "rows")):
        dy = np.roll(sy, -1, axis=axis) - sy - ey
        dx = np.roll(sx, -1, axis=axis) - sx - ex
        d = steps[name] / max(channels, 1)
        natural = (dy == 0) & (dx == 0)
        bent = ~natural & (np.abs(dy) <= 1) & (np.abs(dx) <= 1)
        seam = ~natural & ~bent
        out[name] = float(d[seam].mean() / d[natural].mean()) if seam.any() and natural.any() else float("nan")
        for key, sel in (("seam", seam), ("natural", natural), ("bent", bent)):
            sums[key][0] += d[sel].sum()
            sums[key][1] += int(sel.sum())
        out["pairs"] += int(seam.sum())
        out["bent_pairs"] += int(bent.sum())
    mean = {k: v[0] / v[1] if v[1] else float("nan") for k, v in sums.items()}
    out["ratio"] = float(mean["seam"] / mean["natural"]) if sums["seam"][1] and sums["natural"][1] else float("nan")
    out["bent_ratio"] = float(mean["bent"] / mean["natural"]) if sums["bent"][1] and sums["natural"][1] \
        else float("nan")
    return out


def measure_seams(result) -> dict:
    """The seams a repeat of the tile shows, measured on the output itself and recorded as the record's
    ``tiling.seams``: :func:`seam_ratio` of its top view under the matching lights (the scans' lamps).

    result : an :class:`~.engine.Extrapolation` made ``tileable`` (its ``tile_source`` set). Measured
    again by :func:`.sharpen.sharpen_result`, which changes the texels. The cut's own figure
    (``tiling.cut_cost``) compares the texels' features, and under-read these steps on the synthetic
    families (the log features: 0.02 for 0.15 on the wallpaper, 0.64 for 0.87 on the leather, 1.15 for
    1.37 on the wood)."""
    rec = result.record
    lights, view = rec["matching_lights"]["lights"], rec["matching_lights"]["view"]
    seams = seam_ratio((result.btf.decode_image(li, view) for li in lights), result.tile_source,
                       rec["tiling"]["from_size_texels"][0])
    rec["tiling"]["seams"] = seams = seams_measured(seams, len(lights))
    return seams
