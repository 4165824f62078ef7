"""The lamp model of a scan series: :func:`refine_flows` refits the flows with the chromaticity's
displacement by the lamp as a separate unknown."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ...errors import BTFValueError
from ...util import map_threads
from .base import (LAMP_MODEL_RATIO, MAX_FLOW_APERTURE_FRACTION, MAX_RESIDUAL_GRADIENT_PX, MAX_RESIDUAL_PX, _FLOW_SIDE,
                   _LAMP_ITERATIONS, _LAMP_LAMBDA, _LAMP_MIN_DISPLACEMENT, _check_image, _grey, _level_size, _poll,
                   _resize, scan_threads)
from .fiducial import _detect_fiducial
from .flow import (_aperture_rejection, _chroma_feature, _flow_aperture, _flow_factors, _gradient_feature,
                   _grid_flow_terms, _outline_masks, _pyramid_flow, _sample_with_gradient, _to_full)
from .phase import _phase_shift
from .quality import _match_correlation, _split_residual
from .result import Registration
from .warping import warp


def _chroma_shift(term) -> np.ndarray:
    """Uniform shift ``t`` (level pixels) with ``ref(p) ~ wrp(p + t)`` over a term's region, by
    phase correlation of its channels over the region's bounding box (the channel with the higher
    peak), or zeros where that fits worse than no shift."""
    ref_c, wrp_c, region = term[0], term[1], term[2]
    ys, xs = np.nonzero(region)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    best, best_peak = np.zeros(2), -np.inf
    for c in range(ref_c.shape[2]):
        t, peak = _phase_shift(ref_c[box][..., c], wrp_c[box][..., c])
        if peak > best_peak:
            best, best_peak = np.array(t, np.float64), peak
    h, w = region.shape
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))

    def misfit(t):
        moved = cv2.remap(wrp_c, xg + np.float32(t[0]), yg + np.float32(t[1]), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        return float(np.mean((moved - ref_c)[region] ** 2))

    return best if misfit(best) < misfit(np.zeros(2)) else np.zeros(2)


def _outline_level(term, total, iterations=20):
    """The level of a flow of known shape: the uniform ``b`` (level pixels) with
    ``ref(p) ~ wrp(p + total(p) - b)`` over a term's region, by Gauss-Newton. ``term`` as in
    :func:`_grid_flow_terms`; ``total``: (h, w, 2) level pixels."""
    ref_c, wrp_c, region = term[0], term[1], term[2]
    h, w = region.shape
    ys, xs = np.nonzero(region)
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    b = np.zeros(2)
    for _ in range(iterations):
        mx, my = xg + total[..., 0] - np.float32(b[0]), yg + total[..., 1] - np.float32(b[1])
        jtj, jtr = np.zeros((2, 2)), np.zeros(2)
        for c in range(ref_c.shape[2]):
            wv, dx, dy = _sample_with_gradient(wrp_c[..., c], mx, my, ys, xs)
            jx, jy = -dx, -dy  # d/db of wrp(p + total - b) is minus its gradient
            r = wv - ref_c[ys, xs, c]
            jtj += [[jx @ jx, jx @ jy], [jx @ jy, jy @ jy]]
            jtr += [jx @ r, jy @ r]
        step = -np.linalg.solve(jtj + 1e-9 * np.trace(jtj) * np.eye(2), jtr)
        b += step
        if np.abs(step).max() < 1e-3:
            break
    return b


def _nearest_inside(field, mask):
    """``field`` (h, w, ...) with each pixel outside ``mask`` given the value of the nearest pixel
    inside it."""
    iy, ix = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return field[iy, ix]


def _outline_feature(img, print_):
    """:func:`_gradient_feature` with the carrier's print (``print_`` of :func:`_outline_masks`)
    flattened."""
    if print_ is None:
        return _gradient_feature(img)
    grey = _grey(img).copy()
    grey[print_[0]] = print_[1]
    return _gradient_feature(img, grey)


def _lamp_flow(ref, warped, region, carrier, spacing_px, max_flow_px, lam=None, max_side=None):
    """Smooth residual ``f`` as :func:`_flow_field`, with the lamp's displacement of the
    chromaticity pattern as a separate unknown ``b``: ``C_ref(p) ~ C_warped(p + f(p) + b)`` over
    the sample's interior, ``G_ref(p) ~ G_warped(p + f(p))`` (grey gradient magnitude) on a band
    along its outline.

    Where the material's chromaticity is shaped by highlights and shadows rather than by its albedo
    (the synthetic leather: its hue varies over centimetres only), a chromaticity flow follows the
    lamp: measured on leather at 150 dpi, the flow between two scans was off by a uniform
    0.9-1.7 px (spatial spread 0.1-0.35 px) along the difference of their lamp directions. The
    outline against the lid (or the carrier's plain strip) does not move with the lamp; it fixes
    the flow's level while the interior's chromaticity gives its shape. The chromaticity term
    starts a few pixels inside the outline, which has a chromaticity step of its own.

    In three steps: the interior's flow with ``b`` coarse to fine (``f + b`` is what the
    chromaticity fixes), the level ``b`` that fits the outline to that shape
    (:func:`_outline_level`), and one pass of both terms over ``f`` with ``b`` held.

    Returns
    -------
    flow : (H, W, 2) float32 or None
        None when the scan shows no closed outline (then there is nothing to anchor on).
    b : (2,) float64
        The chromaticity's apparent displacement, reference pixels.
    info : dict
    """
    lam = _LAMP_LAMBDA if lam is None else lam
    factors = _flow_factors(ref.shape, _FLOW_SIDE if max_side is None else max_side, max_flow_px)

    made = {}

    def terms(r_l, w_l, fac):
        # Memoised per level: the finest level's terms also give the offset's start (below).
        if fac not in made:
            found = _outline_masks(r_l, _resize(region.astype(np.float32), r_l.shape[1::-1]) > 0.99, carrier)
            if isinstance(found, str):
                made[fac] = found
            else:
                inner, rim, print_ = found
                made[fac] = [(_chroma_feature(r_l), _chroma_feature(w_l), inner, True),
                             (_outline_feature(r_l, print_), _outline_feature(w_l, print_), rim, False)]
        return made[fac]

    # Where to start b: the lamp's shift of the chromaticity, with the warp, can be half a grain cell
    # or more (254 dpi leather, opposite lamp: about 5 px on 8.5 px cells; Gauss-Newton from zero
    # locked one cell off, 4.7 px RMS error, against 0.6 px from here), so it is first found by
    # phase correlation over the interior, and kept if it fits better than no shift.
    fine = _resize(ref, _level_size(ref.shape, factors[-1]))
    found = terms(fine, _resize(warped, fine.shape[1::-1]), factors[-1])
    if isinstance(found, str):
        return None, np.zeros(2), {"lamp_flow": found}
    b0 = _chroma_shift(found[0]) * factors[-1]
    # The interior's chromaticity alone gives the flow's shape and, with b, where its pattern is;
    # the outline alone the level (how that splits into f and b). Fitted jointly the grid traded
    # one for the other: it bulged between an outline at rest and an interior moved by the lamp
    # (1200 dpi leather on a carrier, rigid: flows 4.8-6.9 px off, b at 60 % of the lamp's shift).
    def interior(r_l, w_l, fac):
        t = terms(r_l, w_l, fac)
        return t if isinstance(t, str) else t[:1]

    f, b, its = _pyramid_flow(ref, warped, factors, spacing_px, lam, interior, _LAMP_ITERATIONS, offset0=b0)
    if isinstance(f, str):
        return None, np.zeros(2), {"lamp_flow": f}
    fac = factors[-1]
    (c_ref, c_wrp, inner, _), outline = made[fac]
    total = (f + b.astype(np.float32)) / np.float32(fac)
    # The band lies outside the interior, where the grid's bilinear flow extrapolates the slope
    # of the cells it straddles; the interior's flow at the nearest interior pixel is what the
    # outline is compared with (1200 dpi leather on a carrier, rigid: the band on the top side,
    # 0.4 cells from a node row, read a level 2.3 level px from the other sides', 1.7 from here;
    # the flows were 1.7-2.8 px off, now 1.5-2.5 px).
    b_l = _outline_level(outline, _nearest_inside(total, inner))
    # With b held, one more pass over both terms lets the outline bend the flow near it (the
    # gradient residual, dominated by the outline, fell from 1.8-2.7 px to 0.6-1.0 px at 1200 dpi).
    h, w = inner.shape
    xg, yg = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    moved = cv2.remap(c_wrp, xg + np.float32(b_l[0]), yg + np.float32(b_l[1]), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    f_l, _, it = _grid_flow_terms([(c_ref, moved, inner, False), outline], spacing_px / fac, lam, _LAMP_ITERATIONS,
                                  init=(total - b_l.astype(np.float32), np.zeros(2)))
    f, b = f_l * np.float32(fac), b_l * fac
    its = its + [it]
    aperture = _flow_aperture(c_ref, inner, spacing_px / fac)
    f, clipped = _to_full(f, ref.shape, max_flow_px)
    return f, b, {"lamp_flow_iterations": its, "flow_level_factor": factors[-1], "flow_level_factors": factors,
                  "flow_clipped_fraction": clipped, "lamp_offset_start_px": b0.tolist(), **aperture}


def refine_flows(reference, images, registrations, *, mask=None, flow_spacing_px: float | None = None,
                 max_flow_px: float | None = None, min_ratio: float = LAMP_MODEL_RATIO,
                 max_residual_px: float | None = None, progress=None, cancel=None) -> list:
    """Non-rigid residuals of a scan series with the lamp's displacement of the chromaticity removed.

    A chromaticity flow (``register(..., nonrigid=True)``) is unbiased where the colour pattern
    is the material's albedo. Where it comes from highlights and coloured shadows, it moves with
    the lamp, and for scan k the flow is off by ``(L_k^-1 - I) v``: ``L_k`` the linear part of
    its matrix (so ``L_k^-1`` turns the scanner's fixed lamp direction into the reference
    frame) and ``v`` the apparent displacement of the pattern of scan 0, one vector for the
    whole series. This function fits, per scan, the flow together with a free offset of the
    chromaticity (:func:`_lamp_flow`: the outline fixes the flow's level), and tests whether
    the three offsets ``b_k`` follow that model: ``v`` by least squares, then the ratio of the
    RMS of ``(L_k^-1 - I) v`` to the RMS of what it leaves. Offsets of unbiased materials are
    small and unstructured (ratio 0.9-1.7 measured on wallpaper, wood, cloth and fibre); the
    leather's follow the lamp (ratio 10). Only then are the flows replaced, with the model's
    offsets ``(L_k^-1 - I) v`` in place of the free ones; otherwise the
    registrations come back unchanged. The test needs the three turned scans of a series: it is
    never decided from one pair.

    Parameters
    ----------
    reference : (H, W, 3) array_like
        The reference scan, as passed to :func:`register`.
    images : sequence of (H', W', 3) array_like
        The other scans, as passed to :func:`register` (at least two, with different turns).
    registrations : sequence of Registration
        Their registrations onto ``reference`` (any flow they carry is replaced or kept).
    mask, flow_spacing_px, max_flow_px
        As in :func:`register`.
    min_ratio : float
        Smallest structured-to-unstructured ratio that accepts the lamp model.
    max_residual_px : float, optional
        Largest residual of a refitted registration; above it that scan keeps its own. Default
        as in :func:`register`.
    progress : callable ``progress(done, total)``, optional
    cancel : callable ``cancel() -> bool``, optional

    Returns
    -------
    list of Registration
        New objects; each ``details["lamp_model"]`` records the test (offsets ``b_k``, ``v``,
        the ratio, whether it was accepted).
    """
    ref = _check_image("reference", reference, "refine_flows")
    if ref.ndim != 3:
        raise BTFValueError(f"refine_flows: reference of shape {ref.shape}; expected colour (H, W, 3)")
    regs = list(registrations)
    imgs = [_check_image(f"images[{i}]", im, "refine_flows") for i, im in enumerate(images)]
    if len(imgs) != len(regs) or len(imgs) < 2:
        raise BTFValueError(f"refine_flows: {len(imgs)} images and {len(regs)} registrations; expected the "
                            f"same number, at least two")
    for i, (im, r) in enumerate(zip(imgs, regs)):
        if im.ndim != 3:
            raise BTFValueError(f"refine_flows: images[{i}] of shape {im.shape}; expected colour (H, W, 3)")
        if not isinstance(r, Registration):
            raise BTFValueError(f"refine_flows: registrations[{i}] = {r!r}; expected a Registration")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != ref.shape[:2]:
            raise BTFValueError(f"refine_flows: mask of shape {mask.shape}; expected {ref.shape[:2]} (the reference's)")
    side = max(ref.shape[:2])
    spacing = float(flow_spacing_px) if flow_spacing_px is not None else 0.08 * side
    max_flow = float(max_flow_px) if max_flow_px is not None else 0.02 * side
    fid_ref = _detect_fiducial(ref)

    def fit(i):
        img, r = imgs[i], regs[i]
        _poll(cancel, "refine_flows")
        rigid = Registration(r.rotation_k, r.mirrored, r.matrix, None, r.method, 0.0, 0.0)
        warped, valid = warp(img, rigid, ref.shape, interpolation="linear")
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if mask is not None:
            valid &= mask
        use_fid = r.method.startswith("fiducial") and fid_ref is not None
        region = valid.copy()
        if use_fid:
            inner = ndimage.binary_fill_holes(fid_ref) & ~fid_ref
            region &= ndimage.binary_erosion(inner, iterations=2)
        f, b, info = _lamp_flow(ref, warped, region, fid_ref, spacing, max_flow)
        if f is not None and use_fid:
            f[fid_ref] = 0.0
        # The rigidly warped scan is not kept: three full-size copies would cost 0.3 GB at 1200 dpi.
        del warped
        return f, b, info, valid, use_fid

    # The scans are independent until the lamp model, and OpenCV and numpy release the GIL: all at
    # once, as in btf prepare's registration.
    finished = []

    def fitted(i):
        finished.append(i)
        if progress is not None:
            progress(len(finished), len(imgs) + 1)

    fits = map_threads(fit, range(len(imgs)), threads=scan_threads(len(imgs), ref.shape), done=fitted)
    if any(f is None for f, *_ in fits):
        why = next(info["lamp_flow"] for f, _, info, *_ in fits if f is None)
        return [_with_details(r, lamp_model={"accepted": False, "reason": why}) for r in regs]
    d = np.vstack([np.linalg.inv(np.asarray(r.matrix, np.float64)[:, :2]) - np.eye(2) for r in regs])
    bs = np.concatenate([b for _, b, *_ in fits])
    v = np.linalg.lstsq(d, bs, rcond=None)[0]
    structured = float(np.sqrt(np.mean((d @ v) ** 2)))
    left = float(np.sqrt(np.mean((bs - d @ v) ** 2)))
    ratio = structured / max(left, 1e-6)
    level = fits[0][2]["flow_level_factor"]
    accepted = ratio >= min_ratio and structured >= _LAMP_MIN_DISPLACEMENT * level
    model = {"accepted": bool(accepted), "ratio": ratio, "min_ratio": float(min_ratio),
             "displacement_px": v.tolist(), "structured_rms_px": structured, "unstructured_rms_px": left,
             "offsets_px": [b.tolist() for _, b, *_ in fits]}
    ref_grey = _grey(ref)

    def refit(i):
        r, (f, b, info, valid, use_fid), img, d_k = regs[i], fits[i], imgs[i], d[2 * i:2 * i + 2]
        if not accepted:
            return _with_details(r, lamp_model=model)
        if info["flow_aperture_fraction"] > MAX_FLOW_APERTURE_FRACTION:
            return _with_details(r, lamp_model=dict(model, accepted=False, reason=_aperture_rejection(
                info, MAX_FLOW_APERTURE_FRACTION, spacing)))
        # The chromaticity fixed f + b; the outline alone fixed how that splits, per scan. The model's
        # offset, fitted on all three, splits it better (1200 dpi leather: 1.3-2.5 px -> 1.1-1.8 px).
        b_model = d_k @ v
        f = f + (b - b_model).astype(np.float32)
        if use_fid:
            f[fid_ref] = 0.0
        new = Registration(r.rotation_k, r.mirrored, r.matrix, f, r.method.split("+")[0] + "+flow", 0.0, 0.0)
        warped, valid_f = warp(img, new, ref.shape, interpolation="linear")
        valid_f = valid & cv2.erode(valid_f.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        correlation, _ = _match_correlation(ref_grey, _grey(warped), valid_f, fid_ref)
        levels = r.details.get("ecc_levels") or [1.0]
        ref_m = mask if not use_fid else (fid_ref if mask is None else fid_ref & mask)
        residual, nq = _split_residual(ref, warped, "intensity" if use_fid else "gradient", ref_m, valid_f,
                                       levels[-1])
        mag = np.hypot(f[..., 0], f[..., 1])[valid_f]
        det = dict(r.details, **info, lamp_model=model, flow="fitted with the chromaticity's lamp offset "
                   f"({b_model[0]:+.2f}, {b_model[1]:+.2f}) px (the lamp model's) removed", residual_boxes=nq,
                   flow_rms_px=float(np.sqrt(np.mean(mag ** 2))) if mag.size else 0.0,
                   flow_max_px=float(mag.max()) if mag.size else 0.0)
        limit = float(max_residual_px) if max_residual_px is not None else (
            MAX_RESIDUAL_PX if use_fid else MAX_RESIDUAL_GRADIENT_PX)
        if not (np.isfinite(residual) and residual <= limit and np.isfinite(correlation)):
            return _with_details(r, lamp_model=dict(model, accepted=False, reason=(
                f"the corrected flow left a residual of {residual:.3f} px (max {limit:g})")))
        return Registration(r.rotation_k, r.mirrored, r.matrix, f, new.method, float(residual), float(correlation),
                            det)

    out = map_threads(refit, range(len(imgs)))
    if progress is not None:
        progress(len(imgs) + 1, len(imgs) + 1)
    return out


def _with_details(r: Registration, **extra) -> Registration:
    return Registration(r.rotation_k, r.mirrored, r.matrix, r.flow, r.method, r.residual_px, r.correlation,
                        dict(r.details, **extra))
