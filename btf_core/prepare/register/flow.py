"""The smooth non-rigid residual: the flow grid's Gauss-Newton solver, its pyramid, the features and
the checks of the pairwise flow (:func:`_flow_field`)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage, sparse

from .base import (_APERTURE_RATIO, _FLOW_BASIN_PX, _FLOW_COARSE_SIDE, _FLOW_LAMBDA, _FLOW_NODE_PX, _FLOW_SIDE,
                   _LAMP_BAND_IN, _LAMP_BAND_OUT, _LAMP_INTERIOR_MARGIN, _gradmag, _grey, _level_size, _resize)
from .features import _chromaticity
from .quality import _sample_interior


# ----------------------------------------------------------------------------------------------
# non-rigid residual


def _sample_with_gradient(channel, mx, my, ys, xs):
    """One channel resampled at ``(mx, my)`` (bilinear, edges replicated), and its value and
    Sobel gradient (dx, dy) at pixels ``(ys, xs)``, float64."""
    wc = cv2.remap(np.ascontiguousarray(channel), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dx = cv2.Sobel(wc, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)[ys, xs].astype(np.float64)
    dy = cv2.Sobel(wc, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)[ys, xs].astype(np.float64)
    return wc[ys, xs].astype(np.float64), dx, dy


def _grid_flow_terms(terms, spacing, lam, iterations=8, init=None, node_px=None):
    """Smooth displacement ``f`` with ``ref(p) ~ wrp(p + f(p))`` for several data terms, by Gauss-Newton.

    ``f`` is bilinear between the nodes of a grid of about ``spacing`` pixels, with a membrane
    penalty ``lam`` on differences of neighbouring nodes, relative to the first term's mean
    data curvature per node (relative to all terms', and with terms weighted per term rather
    than per pixel, an outline band's few heavy nodes stiffened the interior: a 1200 dpi leather
    kept 3.3-5 px RMS per axis of its 9 px warp, now 0.6-1.6 px). Fitting all nodes jointly solves the
    aperture problem of local flow (an edge only tells the displacement across it; DIS on a
    striped wallpaper left the along-stripe component at random, measured 2 px RMS error) and
    fills texture-free places from their neighbours. The residuals are not robustly weighted:
    Cauchy weights at 3 robust sigmas left a 1200 dpi wallpaper's flow 4.8-5.4 px off (the few
    pixels on ink edges, which carry the displacement, have the largest residuals while it is
    wrong), against 1.2-2.1 px without.

    Each term ``(ref, wrp, region, offset)`` asks for ``ref(p) ~ wrp(p + f(p) [+ b])`` over its
    region ((h, w, C) float32 images, (h, w) bool); where ``offset`` is True the term also sees
    ``b``, one 2-vector shared by those terms and fitted with the grid. Each term is normalised
    by its residuals' robust scale, so that terms of different units weigh alike per pixel.
    ``init``, optional: ``(flow, b)`` to start from, an (h, w, 2) flow and a 2-vector (a coarser
    level's result). ``node_px``, optional: nodes further apart than this (pixels) get the
    penalty ``lam (node_px / spacing)^2``, as their data weigh with the pixels they cover.
    Returns the (h, w, 2) float32 flow, ``b`` (zeros when no term has an offset), and the
    number of iterations run.
    """
    h, w = terms[0][0].shape[:2]
    nx = max(2, int(math.ceil((w - 1) / spacing)) + 1)
    ny = max(2, int(math.ceil((h - 1) / spacing)) + 1)
    sx, sy = (w - 1) / (nx - 1), (h - 1) / (ny - 1)
    n = nx * ny
    lam_n = lam if node_px is None else lam * min(1.0, (node_px / spacing) ** 2)
    use_b = any(t[3] for t in terms)
    nb = 2 if use_b else 0
    size = 2 * n + nb

    def bilinear(region):
        ys, xs = np.nonzero(region)
        gx, gy = xs / sx, ys / sy
        ix, iy = np.minimum(gx.astype(np.int64), nx - 2), np.minimum(gy.astype(np.int64), ny - 2)
        fx, fy = gx - ix, gy - iy
        nodes = np.stack([iy * nx + ix, iy * nx + ix + 1, (iy + 1) * nx + ix, (iy + 1) * nx + ix + 1], 1)
        wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
        # The interpolation as sparse matrices, built once: ``jt`` (nodes x pixels) gathers the
        # gradient, ``quad`` (node pairs x pixels) the Gauss-Newton blocks, each one product per
        # iteration (16 bincounts per block took 0.6 s a call at 1200 dpi).
        m = len(xs)
        jt = sparse.csr_matrix((wts.ravel(), (nodes.ravel(), np.repeat(np.arange(m), 4))), shape=(n, m))
        pair = (nodes[:, :, None] * n + nodes[:, None, :]).ravel()
        quad = sparse.csr_matrix(((wts[:, :, None] * wts[:, None, :]).ravel(), (pair, np.repeat(np.arange(m), 16))),
                                 shape=(n * n, m))
        return ys, xs, jt, quad

    geo = [bilinear(t[2]) for t in terms]
    m_all = max(1, max(len(g[0]) for g in geo))
    # Membrane penalty: the graph Laplacian of the node grid.
    idx = np.arange(n).reshape(ny, nx)
    lap = np.zeros((n, n))
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1], idx[1:])):
        a, b = a.ravel(), b.ravel()
        np.add.at(lap, (a, a), 1.0)
        np.add.at(lap, (b, b), 1.0)
        np.add.at(lap, (a, b), -1.0)
        np.add.at(lap, (b, a), -1.0)
    big_lap = np.zeros((size, size))
    big_lap[:2 * n, :2 * n] = np.kron(np.eye(2), lap)
    p = np.zeros(size)
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    node_x, node_y = xg / np.float32(sx), yg / np.float32(sy)
    if init is not None:
        f0, b0 = init
        gx, gy = np.meshgrid(np.arange(nx, dtype=np.float32) * np.float32(sx),
                             np.arange(ny, dtype=np.float32) * np.float32(sy))
        for i in (0, 1):
            p[i * n:(i + 1) * n] = cv2.remap(np.ascontiguousarray(f0[..., i], np.float32), gx, gy, cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REPLICATE).ravel()
        if use_b:
            p[2 * n:] = b0

    def dense(q):
        grid = [np.ascontiguousarray(q[i * n:(i + 1) * n].reshape(ny, nx).astype(np.float32)) for i in (0, 1)]
        return np.stack([cv2.remap(g, node_x, node_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                         for g in grid], axis=-1)

    it = 0
    for it in range(1, iterations + 1):
        f = dense(p)
        hess = np.zeros((size, size))
        grad = np.zeros(size)
        s = None
        for ti, ((ref_ch, wrp_ch, _, offset), (ys, xs, jt, quad)) in enumerate(zip(terms, geo)):
            if ti == 1:
                s = float(np.mean(np.diag(hess)[:2 * n])) + 1e-12
            if len(xs) == 0:
                continue
            bx, by = (float(p[2 * n]), float(p[2 * n + 1])) if offset else (0.0, 0.0)
            mx, my = xg + f[..., 0] + np.float32(bx), yg + f[..., 1] + np.float32(by)
            m = len(xs)
            gxx, gxy, gyy, rx, ry = (np.zeros(m) for _ in range(5))
            scales = []
            for c in range(ref_ch.shape[2]):
                wv, dx, dy = _sample_with_gradient(wrp_ch[..., c], mx, my, ys, xs)
                r = wv - ref_ch[ys, xs, c]
                scales.append(1.4826 * float(np.median(np.abs(r))) + 1e-9)
                gxx += dx * dx
                gxy += dx * dy
                gyy += dy * dy
                rx += dx * r
                ry += dy * r
            # Per pixel, not per term: an outline band weighted like the whole interior concentrates
            # its weight on a few nodes, and the penalty relative to it stiffened the interior.
            norm = 1.0 / (m_all * float(np.mean(scales)) ** 2)
            gxx, gxy, gyy, rx, ry = (a * norm for a in (gxx, gxy, gyy, rx, ry))
            grad[:n] += jt @ rx
            grad[n:2 * n] += jt @ ry
            hess[:n, :n] += (quad @ gxx).reshape(n, n)
            hess[:n, n:2 * n] += (quad @ gxy).reshape(n, n)
            hess[n:2 * n, n:2 * n] += (quad @ gyy).reshape(n, n)
            if offset:
                o = 2 * n
                hess[:n, o] += jt @ gxx
                hess[:n, o + 1] += jt @ gxy
                hess[n:2 * n, o] += jt @ gxy
                hess[n:2 * n, o + 1] += jt @ gyy
                hess[o:, o:] += [[gxx.sum(), gxy.sum()], [gxy.sum(), gyy.sum()]]
                grad[o:] += [rx.sum(), ry.sum()]
        hess[n:2 * n, :n] = hess[:n, n:2 * n].T
        if use_b:
            hess[2 * n:, :2 * n] = hess[:2 * n, 2 * n:].T
        if s is None:
            s = float(np.mean(np.diag(hess)[:2 * n])) + 1e-12
        a_mat = hess + lam_n * s * big_lap + 1e-4 * s * np.eye(size)
        delta = np.linalg.solve(a_mat, -(grad + lam_n * s * (big_lap @ p)))
        p += delta
        if float(np.abs(delta).max()) < 2e-3:
            break
    b = p[2 * n:].copy() if use_b else np.zeros(2)
    return dense(p), b, it


def _flow_factors(shape, max_side, max_flow_px):
    """Level factors of the flow's pyramid, coarse to fine (full-resolution pixels per level pixel).

    The finest level has the longer side ``max_side``; each coarser one halves it, added while the
    largest flow (``max_flow_px``) is more than :data:`_FLOW_BASIN_PX` level pixels, down to
    :data:`_FLOW_COARSE_SIDE`. One level of 600 px left a 1200 dpi leather's warp (9 px) 3.5-4.9 px
    off: Gauss-Newton on a fine texture locks onto the nearest match of its grain.
    """
    side = max(shape[:2])
    factors = [max(1.0, side / max_side)]
    while max_flow_px / factors[0] > _FLOW_BASIN_PX and side / (2 * factors[0]) >= _FLOW_COARSE_SIDE:
        factors.insert(0, 2 * factors[0])
    return factors


def _pyramid_flow(ref, warped, factors, spacing_px, lam, make_terms, iterations, offset0=None, node_px=None):
    """:func:`_grid_flow_terms` coarse to fine.

    ``make_terms(ref_l, wrp_l, factor)`` gives the terms at one level (images resized by
    ``factor``), or a string saying why there are none; a coarse level without terms is skipped,
    the finest one must have them. Each level starts from the flow and offset of the coarser
    one; ``offset0`` (full-resolution pixels), optional, is where ``b`` starts. Returns the finest
    level's flow in full-resolution pixels (at that level's size) and offset ``b`` (full-resolution
    pixels), the iterations run per level, or (reason, None, None). ``node_px`` as in
    :func:`_grid_flow_terms`, in level pixels.
    """
    flow, b, its = None, np.zeros(2) if offset0 is None else np.asarray(offset0, np.float64), []
    for i, fac in enumerate(factors):
        size = _level_size(ref.shape, fac)
        terms = make_terms(_resize(ref, size), _resize(warped, size), fac)
        if isinstance(terms, str):
            if i == len(factors) - 1:
                return terms, None, None
            its.append(0)
            continue
        init = None
        if flow is not None:
            init = (cv2.resize(flow, size, interpolation=cv2.INTER_LINEAR) / np.float32(fac), b / fac)
        elif offset0 is not None:
            init = (np.zeros(terms[0][0].shape[:2] + (2,), np.float32), b / fac)
        f_l, b_l, it = _grid_flow_terms(terms, spacing_px / fac, lam, iterations, init=init, node_px=node_px)
        flow, b = f_l * np.float32(fac), b_l * fac
        its.append(it)
    return flow, b, its


def _to_full(flow, shape, max_flow_px):
    """A level's flow (full-resolution pixels) resized to ``shape`` and clipped to ``max_flow_px``."""
    h, w = shape[:2]
    f = flow if flow.shape[:2] == (h, w) else cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
    mag = np.hypot(f[..., 0], f[..., 1])
    clip = mag > max_flow_px
    if clip.any():
        f[clip] *= (max_flow_px / mag[clip])[:, None]
    return f.astype(np.float32), float(clip.mean())


# Gaussian blur of the flow's features, level pixels (widens Gauss-Newton's basin).
_smooth = lambda a: cv2.GaussianBlur(a, (0, 0), 1.0)  # noqa: E731


def _chroma_feature(img):
    """The flow's chromaticity feature of an image at one level: (h, w, 2) float32."""
    return _smooth(_chromaticity(img))


def _gradient_feature(img, grey=None):
    """The flow's grey gradient-magnitude feature of an image at one level: (h, w, 1) float32
    (of ``grey``, when given, instead of the image's own grey)."""
    return _smooth(_gradmag(_grey(img) if grey is None else grey, 1.0))[..., None]


def _flow_aperture(feature, region, window_px) -> dict:
    """How far a feature fixes a flow in both directions: the share of ``region`` where, over a
    square of ``window_px`` (a node's), the smaller eigenvalue of the feature's structure tensor
    is under :data:`_APERTURE_RATIO` of the larger, and the median direction there along which it
    gives nothing (degrees counter-clockwise from the image's x axis, y up, in [0, 180)).

    ``feature``: (h, w, C) float32; ``region``: (h, w) bool.
    """
    jxx, jxy, jyy = (np.zeros(region.shape, np.float32) for _ in range(3))
    for c in range(feature.shape[2]):
        gx = cv2.Sobel(feature[..., c], cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(feature[..., c], cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        jxx += gx * gx
        jxy += gx * gy
        jyy += gy * gy
    k = max(3, int(round(window_px)))
    inside = region.astype(np.float32)
    a, b, d = (cv2.blur(t * inside, (k, k))[region].astype(np.float64) for t in (jxx, jxy, jyy))
    half = np.sqrt(np.maximum((a - d) ** 2 / 4 + b * b, 0.0))
    big, small = (a + d) / 2 + half, (a + d) / 2 - half
    flat = small < _APERTURE_RATIO * np.maximum(big, 1e-30)
    # The strong gradient's direction, doubled so that opposite directions agree; the blind one is
    # across it. Image rows run down: the angle's sign flips for y up.
    along = float("nan")
    if flat.any():
        doubled = np.arctan2(2 * b[flat], (a - d)[flat])
        along = (-np.degrees(np.angle(np.mean(np.exp(1j * doubled)))) / 2 + 90.0) % 180.0
    return {"flow_aperture_fraction": float(flat.mean()) if flat.size else 0.0, "flow_aperture_along_deg": along}


def _aperture_rejection(info, limit, spacing_px) -> str:
    return (f"rejected: the material's chromaticity varies in one direction only (a grain) over "
            f"{100 * info['flow_aperture_fraction']:.0f} % of it (max {100 * limit:.0f} %, in squares of "
            f"{spacing_px:.0f} scan px): along the grain, about {info['flow_aperture_along_deg']:.0f} deg from the x "
            f"axis, the flow could not be measured, and neither could its residual")


def _flow_field(ref, warped, region, spacing_px, max_flow_px, lam=None, max_side=None, carrier=None):
    """Smooth non-rigid residual ``f`` with ``ref(p) ~ warped(p + f(p))``, reference pixels.

    Fitted on chromaticity (docs/sources.md, scanner photometry 2.3: flow on luminance reads the
    lamp's shading as motion). Where the chromaticity itself changes with the light (materials of
    one colour with highlights and coloured shadows, such as the synthetic leather: its interior
    chromaticity appears 2 px displaced between opposite lamps) the flow would be wrong, so a
    second flow is fitted on grey gradient magnitude as a cross-check: the two have independent
    shading biases, and their disagreement is returned for the caller to reject the flow. Both
    run coarse to fine (:func:`_flow_factors`).

    Returns
    -------
    flow : (H, W, 2) float32 or None
    info : dict
        ``flow_disagreement_px`` is in pixels of the finest level (``flow_level_factor``
        full-resolution pixels each), where the two features' own biases are alike at any dpi.
    """
    lam = _FLOW_LAMBDA if lam is None else lam
    factors = _flow_factors(ref.shape, _FLOW_SIDE if max_side is None else max_side, max_flow_px)

    def region_at(size):
        reg = _resize(region.astype(np.float32), size) > 0.99
        return reg if reg.sum() >= 256 else "the material region is too small"

    levels = {}  # factor -> (reference at that level, its chromaticity feature), for the aperture

    def chroma_terms(r_l, w_l, fac):
        reg = region_at(r_l.shape[1::-1])
        if isinstance(reg, str):
            return reg
        levels[fac] = (r_l, _chroma_feature(r_l))
        return [(levels[fac][1], _chroma_feature(w_l), reg, False)]

    def gradient_terms(r_l, w_l, fac):
        reg = region_at(r_l.shape[1::-1])
        return reg if isinstance(reg, str) else [(_gradient_feature(r_l), _gradient_feature(w_l), reg, False)]

    f_c, _, it_c = _pyramid_flow(ref, warped, factors, spacing_px, lam, chroma_terms, 8, node_px=_FLOW_NODE_PX)
    if isinstance(f_c, str):
        return None, {"flow": f"rejected: {f_c}"}
    f_g, _, it_g = _pyramid_flow(ref, warped, factors, spacing_px, lam, gradient_terms, 8, node_px=_FLOW_NODE_PX)
    fac = factors[-1]
    reg = region_at(f_c.shape[1::-1])
    disagree = float(np.sqrt(np.mean(np.sum((f_c - f_g)[reg] ** 2, axis=1)))) / fac
    f, clipped = _to_full(f_c, ref.shape, max_flow_px)
    # Over the interior: the outline is a chromaticity step in one direction, the lid none at all.
    ref_l, c_ref = levels[fac]
    found = _outline_masks(ref_l, reg, carrier)
    aperture = _flow_aperture(c_ref, reg if isinstance(found, str) else found[0], spacing_px / fac)
    return f, {"flow_level_factor": fac, "flow_level_factors": factors, "flow_iterations": [it_c, it_g],
               "flow_disagreement_px": disagree, "flow_clipped_fraction": clipped, **aperture}


def _morph(op, m, r):
    return op(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def _outline_masks(r_img, reg_l, carrier=None):
    """The sample's interior and the band along its outline at one level (``r_img``, within
    ``reg_l``), and the carrier's print to flatten (``(mask, value)``, None without a carrier),
    or a reason why there are none. ``carrier``: the reference's full-resolution carrier mask."""
    exclude, print_, rim_reg = None, None, reg_l
    grey = _grey(r_img)
    if carrier is not None:
        # The sample lies in the carrier frame's central opening; outside it, print cells that
        # the carrier mask missed would be the strongest edges and hide the sample's outline.
        car = _resize(carrier.astype(np.float32), r_img.shape[1::-1]) > 0.01
        lab, nl = ndimage.label(ndimage.binary_fill_holes(car) & ~car)
        if nl == 0:
            return "no opening in the carrier"
        hole = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
        exclude = ~ndimage.binary_erosion(hole, iterations=1)
        # The print is rigid with the carrier, not with the sample: it is flattened beyond 2 px
        # of the opening (the carrier mask also covers parts of the plain strip), so that the
        # outline band reaches across the strip. Kept inside the sample, the band read the
        # material's own lamp-shifted texture: the flows' level was off by 0.6 px per lamp.
        print_ = (car & (ndimage.distance_transform_edt(~hole) > 2), float(np.percentile(grey[car], 90)))
        rim_reg = _morph(cv2.dilate, reg_l, _LAMP_BAND_OUT + 1)
    material = _sample_interior(grey, exclude, margin=0)
    if material.all() or material.mean() < 0.05:
        return "no closed outline of the sample to anchor on"
    inner = _morph(cv2.erode, material, _LAMP_INTERIOR_MARGIN) & reg_l
    rim = _morph(cv2.dilate, material, _LAMP_BAND_OUT) & ~_morph(cv2.erode, material, _LAMP_BAND_IN) & rim_reg
    if inner.sum() < 256 or rim.sum() < 64:
        return "the sample's interior or outline is too small at the flow's level"
    return inner, rim, print_
