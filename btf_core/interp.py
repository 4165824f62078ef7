"""Interpolation weights for BTF look-ups: directions (light, view) and texels.

A BTF stores one row per (view, light) pair of sampled directions and one column per texel.
Evaluating it at an arbitrary light, view and texel position means blending a few stored
values; this module computes *which* values (integer indices) and *how much* of each
(weights), so that the caller can gather and blend in one vectorised step:

- :class:`DirectionInterpolator` -- barycentric weights over a Delaunay triangulation of
  the sample directions in the parabolic plane (three directions per query);
- :func:`bilinear_texels` -- bilinear weights over the four nearest texels;
- :func:`combine_weights` -- the 3 x 3 BTF rows and weights of a (light, view) pair.

Directions follow the conventions of :mod:`btf_core.sampling`: x = texel column, y = up in
the image, z = surface normal.

Example
-------
>>> from btf_core.sampling import dome1
>>> interp = DirectionInterpolator(dome1().vectors)
>>> idx, w = interp.weights([[0.0, 0.0, 1.0]])
>>> int(idx[0][w[0] == 1.0][0]), float(w.sum())
(0, 1.0)
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError

from .errors import BTFValueError

__all__ = ["parabolic_projection", "DirectionInterpolator", "bilinear_texels", "combine_weights"]

# Barycentric weights closer than this to 0 are snapped to 0 (and the rest renormalised), so
# that a query at a sample direction gets exactly weight 1 there, and one on a triangle edge
# exactly two non-zero weights, instead of round-off residues of ~1e-16 on the other vertices.
_SNAP = 1e-12

# Upper bound on (outside queries x hull edges) handled at once by the boundary projection,
# which keeps its temporaries cache-sized (~1 MB each) whatever the number of queries.
_CLAMP_BLOCK = 1 << 17


def parabolic_projection(vectors) -> np.ndarray:
    """Project unit direction vectors onto the parabolic plane.

    The map ``(x, y, z) -> (x / (1 + z), y / (1 + z))`` sends the upper hemisphere onto the
    unit disc (the zenith to the origin, the horizon to the unit circle). It is the map the
    Bonn btflib and the Tempest renderer triangulate sample directions in: it is smooth and
    nearly uniform up to the horizon, so triangles of neighbouring directions stay well shaped.

    Parameters
    ----------
    vectors : (..., 3) array_like of float
        Unit vectors (not normalised here) with ``z > -1``.

    Returns
    -------
    points : (..., 2) ndarray of float64
        Dimensionless coordinates in the parabolic plane; radius ``tan(theta / 2)``.

    Examples
    --------
    >>> parabolic_projection([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    array([[0., 0.],
           [1., 0.]])
    """
    v = np.asarray(vectors, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise BTFValueError(f"parabolic_projection: vectors have shape {v.shape}; expected (..., 3)")
    return v[..., :2] / (1.0 + v[..., 2:3])


class DirectionInterpolator:
    """Barycentric interpolation over a fixed set of sample directions.

    The sample directions are projected with :func:`parabolic_projection` and triangulated
    once with :class:`scipy.spatial.Delaunay`; :meth:`weights` then finds, for each query,
    the containing triangle and the barycentric weights of its three vertices.

    Parameters
    ----------
    directions : (n, 3) array_like of float, or a :class:`~btf_core.sampling.Sampling`
        Sample directions on the upper hemisphere (``z >= 0``), in the order the BTF stores
        them; they are normalised here. At least 3 of them must be non-collinear in the
        parabolic plane (directions of one azimuth plane are collinear there).

    Attributes
    ----------
    directions : (n, 3) ndarray of float64
        The unit sample directions.
    points : (n, 2) ndarray of float64
        Their parabolic-plane coordinates.
    triangulation : scipy.spatial.Delaunay
        The triangulation of ``points``.

    Raises
    ------
    BTFValueError
        Wrong shape, non-finite or zero-length directions, directions below the horizon,
        fewer than 3 directions, or all directions collinear in the parabolic plane.

    Notes
    -----
    Identical (duplicate) sample directions are kept out of the triangulation by Qhull; only
    one of the copies ever receives weight.

    Examples
    --------
    >>> from btf_core.sampling import small_sampling
    >>> interp = DirectionInterpolator(small_sampling(0))
    >>> interp.count
    7
    """

    def __init__(self, directions):
        if hasattr(directions, "vectors"):
            directions = directions.vectors
        d = np.asarray(directions, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise BTFValueError(f"DirectionInterpolator: directions have shape {d.shape}; expected (n, 3)")
        n = d.shape[0]
        if n < 3:
            raise BTFValueError(
                f"DirectionInterpolator: {n} direction(s); expected at least 3 non-collinear directions "
                "to triangulate (use nearest-direction look-up for smaller samplings)")
        if not np.all(np.isfinite(d)):
            raise BTFValueError("DirectionInterpolator: directions must be finite")
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if np.any(norm == 0):
            raise BTFValueError("DirectionInterpolator: a zero-length vector has no direction")
        d = d / norm
        if np.any(d[:, 2] < -1e-9):
            raise BTFValueError(
                f"DirectionInterpolator: {int(np.sum(d[:, 2] < -1e-9))} direction(s) below the horizon; "
                "expected z >= 0")
        pts = parabolic_projection(d)

        # Qhull's own complaint about flat input is cryptic, so check the spread first: the
        # second singular value of the centred points is ~0 when they all lie on one line.
        sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        if sv[1] <= 1e-9 * max(sv[0], 1e-300):
            raise BTFValueError(
                f"DirectionInterpolator: the {n} directions are collinear in the parabolic plane "
                "(e.g. all in one azimuth plane); expected at least 3 non-collinear directions")
        try:
            tri = Delaunay(pts)
        except QhullError as exc:
            raise BTFValueError(f"DirectionInterpolator: cannot triangulate the {n} directions: {exc}") from None

        self.directions = d
        self.points = pts
        self.triangulation = tri

        # Boundary edges straight from the neighbour table (facet j of simplex s is on the hull
        # when it has no neighbour), so each edge comes with the third vertex of its triangle
        # and a clamped query can report a whole triangle, just like an inside query.
        s, j = np.nonzero(tri.neighbors == -1)
        simp = tri.simplices
        self._edge_tri = np.stack(
            [simp[s, (j + 1) % 3], simp[s, (j + 2) % 3], simp[s, j]], axis=1).astype(np.int64)
        self._edge_a = pts[self._edge_tri[:, 0]]
        self._edge_d = pts[self._edge_tri[:, 1]] - self._edge_a
        self._edge_len2 = np.einsum("ij,ij->i", self._edge_d, self._edge_d)

    @property
    def count(self) -> int:
        """Number of sample directions ``n``."""
        return int(self.directions.shape[0])

    def weights(self, queries, beyond: str = "clamp", *, return_outside: bool = False) -> tuple:
        """Indices and barycentric weights of the sample directions around each query.

        Parameters
        ----------
        queries : (m, 3) array_like of float
            Query directions; need not be unit length. Any leading shape ``(..., 3)`` works
            and is kept in the outputs.
        beyond : {"clamp", "zero"}, optional
            What to do with a query above the horizon but outside the convex hull of the
            samples in the parabolic plane (e.g. theta > 75 deg for Dome I, and, between two
            outer-ring samples, a little less than that since the hull edge is a chord).
            ``"clamp"``: use the nearest point of the hull boundary in the parabolic plane,
            i.e. interpolate along the nearest boundary edge (at most two non-zero weights).
            ``"zero"``: all-zero weights, so the interpolated value is 0.

        Returns
        -------
        indices : (m, 3) ndarray of int64
            Indices into the sample directions: the vertices of the containing (or, when
            clamped, the boundary) triangle. Where a weight is 0 the index is still valid
            (in ``[0, n)``) so gathering needs no masking; it is 0 for all-zero rows.
        weights : (m, 3) ndarray of float64
            Non-negative barycentric weights summing to 1, or all 0 for queries at or below
            the horizon (``z <= 0``, zero-length included) and, with ``beyond="zero"``, for
            queries outside the hull. A query at a sample direction gets exactly weight 1
            on that direction's index.
        outside : (m,) ndarray of bool, with ``return_outside`` only
            The queries above the horizon but outside the hull (what ``beyond`` decided).

        Raises
        ------
        BTFValueError
            Wrong shape, non-finite queries, or an unknown ``beyond``.

        Examples
        --------
        >>> from btf_core.sampling import dome1
        >>> interp = DirectionInterpolator(dome1())
        >>> idx, w = interp.weights([[0.1, 0.2, 0.9], [0.0, 0.0, -1.0]])
        >>> idx.shape, w.shape
        ((2, 3), (2, 3))
        >>> w.sum(axis=1)
        array([1., 0.])
        >>> interp.weights([[0.0, 0.0, 1.0], [1.0, 0.0, 0.05]], return_outside=True)[2].tolist()
        [False, True]
        """
        if beyond not in ("clamp", "zero"):
            raise BTFValueError(f"DirectionInterpolator.weights: beyond={beyond!r}; expected 'clamp' or 'zero'")
        q = np.asarray(queries, dtype=np.float64)
        if q.shape[-1:] != (3,):
            raise BTFValueError(f"DirectionInterpolator.weights: queries have shape {q.shape}; expected (m, 3)")
        lead = q.shape[:-1]
        q = q.reshape(-1, 3)
        if not np.all(np.isfinite(q)):
            raise BTFValueError("DirectionInterpolator.weights: queries must be finite")
        m = q.shape[0]
        idx = np.zeros((m, 3), dtype=np.int64)
        w = np.zeros((m, 3), dtype=np.float64)
        outside = np.zeros(m, bool)

        # z > 0 also excludes zero-length vectors, so the normalisation below never divides by 0.
        up = np.flatnonzero(q[:, 2] > 0)
        if up.size:
            qu = q[up]
            qu = qu / np.linalg.norm(qu, axis=1, keepdims=True)
            p = parabolic_projection(qu)
            tri = self.triangulation
            s = tri.find_simplex(p)
            inside = s >= 0
            outside[up] = ~inside
            if np.any(inside):
                si = s[inside]
                t = tri.transform[si]
                b = np.einsum("kij,kj->ki", t[:, :2, :], p[inside] - t[:, 2, :])
                bw = np.column_stack([b, 1.0 - b.sum(axis=1)])
                rows = up[inside]
                idx[rows] = tri.simplices[si]
                w[rows] = _snap_normalise(bw)
            if beyond == "clamp" and not np.all(inside):
                out = ~inside
                ei, et = self._nearest_edge(p[out])
                ew = np.column_stack([1.0 - et, et, np.zeros_like(et)])
                rows = up[out]
                idx[rows] = self._edge_tri[ei]
                w[rows] = _snap_normalise(ew)
        out = idx.reshape(lead + (3,)), w.reshape(lead + (3,))
        return out + (outside.reshape(lead),) if return_outside else out

    def _nearest_edge(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hull edge of each point p (k, 2): edge index (k,) and position t in [0, 1] on it."""
        k = p.shape[0]
        n_edges = self._edge_a.shape[0]
        block = max(1, _CLAMP_BLOCK // n_edges)
        ei = np.empty(k, dtype=np.int64)
        et = np.empty(k, dtype=np.float64)
        ax, ay = self._edge_a[:, 0], self._edge_a[:, 1]
        dx, dy = self._edge_d[:, 0], self._edge_d[:, 1]
        inv_l2 = 1.0 / self._edge_len2
        # Separate x / y planes keep every step a plain 2-D elementwise op (several times faster
        # than einsum over (k, E, 2)); blocks bound the (k, E) temporaries.
        for lo in range(0, k, block):
            px = p[lo:lo + block, 0:1]
            py = p[lo:lo + block, 1:2]
            rx = px - ax
            ry = py - ay
            t = rx * dx
            t += ry * dy
            t *= inv_l2
            np.clip(t, 0.0, 1.0, out=t)
            rx -= t * dx
            ry -= t * dy
            rx *= rx
            ry *= ry
            rx += ry
            best = np.argmin(rx, axis=1)
            ei[lo:lo + block] = best
            et[lo:lo + block] = t[np.arange(best.size), best]
        return ei, et


def _snap_normalise(w: np.ndarray) -> np.ndarray:
    """Clip round-off negatives, snap near-zero weights to 0 and rescale rows to sum to 1."""
    w = np.where(w < _SNAP, 0.0, w)
    return w / w.sum(axis=1, keepdims=True)


def bilinear_texels(u, v, width: int, height: int, wrap: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Indices and weights of the four texels around continuous texel coordinates.

    Texel centres sit at integer coordinates: texel (row r, column c) is at ``(u, v) = (c, r)``,
    row 0 at the top of the image. To convert from normalised texture coordinates
    ``s, t`` in [0, 1] with t pointing up, use ``u = s * width - 0.5`` and
    ``v = (1 - t) * height - 0.5``.

    Parameters
    ----------
    u, v : (m,) array_like of float
        Column and row coordinates, in texels (broadcast against each other; any common
        shape works and is kept in the outputs).
    width, height : int
        Image size in texels, both >= 1.
    wrap : bool, optional
        ``False`` (default): clamp to the edge, coordinates beyond the image use the edge
        texels. ``True``: wrap around, as for a tileable texture (the last column blends
        with the first).

    Returns
    -------
    texel_indices : (m, 4) ndarray of int64
        Row-major texel indices ``row * width + col`` in the order (top-left, top-right,
        bottom-left, bottom-right), i.e. ``(r0, c0), (r0, c1), (r1, c0), (r1, c1)`` with
        ``r1 = r0 + 1`` and ``c1 = c0 + 1`` (clamped or wrapped).
    weights : (m, 4) ndarray of float64
        Non-negative weights summing to 1; exactly one weight is 1 at integer coordinates.

    Raises
    ------
    BTFValueError
        Non-positive or non-integer size, or non-finite coordinates.

    Examples
    --------
    >>> idx, w = bilinear_texels([0.5], [1.0], width=4, height=3)
    >>> idx
    array([[4, 5, 8, 9]])
    >>> w
    array([[0.5, 0.5, 0. , 0. ]])
    """
    width = _positive_int(width, "width")
    height = _positive_int(height, "height")
    u, v = np.broadcast_arrays(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        raise BTFValueError("bilinear_texels: texel coordinates must be finite")
    c0, c1, fu = _axis(u, width, wrap)
    r0, r1, fv = _axis(v, height, wrap)
    r0w, r1w = r0 * width, r1 * width
    idx = np.stack([r0w + c0, r0w + c1, r1w + c0, r1w + c1], axis=-1)
    gu, gv = 1.0 - fu, 1.0 - fv
    w = np.stack([gu * gv, fu * gv, gu * fv, fu * fv], axis=-1)
    return idx, w


def _axis(x: np.ndarray, size: int, wrap: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower index, upper index and fraction along one axis."""
    if not wrap:
        # Clamping the coordinate (not only the indices) puts the full weight on the edge
        # texel rather than splitting it between two copies of the same index.
        x = np.clip(x, 0.0, size - 1.0)
    f0 = np.floor(x)
    frac = x - f0
    i0 = f0.astype(np.int64)
    if wrap:
        i0 = np.mod(i0, size)
        i1 = np.mod(i0 + 1, size)
    else:
        i1 = np.minimum(i0 + 1, size - 1)
    return i0, i1, frac


def _positive_int(x, name: str) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < 1:
        raise BTFValueError(f"bilinear_texels: {name}={x!r}; expected a positive integer")
    return int(x)


def combine_weights(light_idx, light_w, view_idx, view_w, n_lights: int) -> tuple[np.ndarray, np.ndarray]:
    """BTF rows and weights of the (view, light) pairs around each query.

    Parameters
    ----------
    light_idx, light_w : (m, 3) array_like
        Light direction indices and weights, e.g. from :meth:`DirectionInterpolator.weights`.
    view_idx, view_w : (m, 3) array_like
        View direction indices and weights.
    n_lights : int
        Number of light directions of the BTF (the stride of the view index in a row).

    Returns
    -------
    rows : (m, 9) ndarray of int64
        BTF row indices ``view * n_lights + light`` (light index fastest, the BTF row order);
        column ``3 * i + j`` pairs view slot ``i`` with light slot ``j``.
    w : (m, 9) ndarray of float64
        The products ``view_w[:, i] * light_w[:, j]`` (the outer product of the weights), so
        they sum to (sum of light weights) x (sum of view weights).

    Raises
    ------
    BTFValueError
        Mismatched shapes, a non-positive ``n_lights`` or a light index outside ``[0, n_lights)``.

    Examples
    --------
    >>> rows, w = combine_weights([[0, 1, 2]], [[1.0, 0.0, 0.0]], [[3, 4, 5]], [[0.5, 0.5, 0.0]], 10)
    >>> rows[0, :4]
    array([30, 31, 32, 40])
    >>> float(w[0, 0]), float(w[0, 3]), float(w.sum())
    (0.5, 0.5, 1.0)
    """
    li = np.asarray(light_idx)
    vi = np.asarray(view_idx)
    lw = np.asarray(light_w, dtype=np.float64)
    vw = np.asarray(view_w, dtype=np.float64)
    if li.ndim != 2 or li.shape != lw.shape or vi.ndim != 2 or vi.shape != vw.shape or li.shape[0] != vi.shape[0]:
        raise BTFValueError(
            f"combine_weights: shapes light {li.shape}/{lw.shape}, view {vi.shape}/{vw.shape}; "
            "expected (m, 3) indices and weights for both, with the same m")
    if not (np.issubdtype(li.dtype, np.integer) and np.issubdtype(vi.dtype, np.integer)):
        raise BTFValueError("combine_weights: indices must be integers")
    if isinstance(n_lights, (bool, np.bool_)) or not isinstance(n_lights, (int, np.integer)) or n_lights < 1:
        raise BTFValueError(f"combine_weights: n_lights={n_lights!r}; expected a positive integer")
    # A wrong n_lights would silently read the rows of other view directions; catch it here.
    if li.size and (li.min() < 0 or li.max() >= n_lights):
        raise BTFValueError(
            f"combine_weights: light indices span [{li.min()}, {li.max()}]; expected [0, {n_lights})")
    m = li.shape[0]
    rows = (vi.astype(np.int64)[:, :, None] * int(n_lights) + li.astype(np.int64)[:, None, :]).reshape(m, -1)
    w = (vw[:, :, None] * lw[:, None, :]).reshape(m, -1)
    return rows, w
