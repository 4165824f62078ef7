""":func:`register`: one scan onto the reference scan (quarter turn, affine, optional non-rigid
residual), with its quality figures and checks."""

from __future__ import annotations

import time

import cv2
import numpy as np
from scipy import ndimage

from ...errors import BTFValueError
from .base import (MAX_FLOW_APERTURE_FRACTION, MAX_FLOW_DISAGREEMENT_PX, MAX_RESIDUAL_GRADIENT_PX, MAX_RESIDUAL_PX,
                   MIN_CORRELATION, _FIDUCIAL_SIDE, _FINEST_ITERATIONS, _NULL_FLOOR, _NULL_MARGIN, _check_image,
                   _gradmag, _grey, _h, _pearson, _poll, _resize, _to_level)
from .ecc import _ecc_level, _ecc_levels, _ecc_pyramid
from .features import _chromaticity
from .fiducial import _detect_fiducial
from .flow import _aperture_rejection, _flow_field
from .quality import _match_correlation, _split_residual, correlation_accepted
from .result import Registration
from .rotation import _orient, _rotation_candidates, _rotation_level, rotation_matrix
from .warping import warp


# ----------------------------------------------------------------------------------------------
# register


def register(reference, image, *, fiducial="auto", nonrigid: bool = False, allow_mirror: bool = False,
             mask=None, progress=None, cancel=None, min_correlation: float = MIN_CORRELATION,
             max_residual_px: float | None = None, flow_spacing_px: float | None = None,
             max_flow_px: float | None = None,
             max_flow_disagreement_px: float = MAX_FLOW_DISAGREEMENT_PX,
             max_flow_aperture_fraction: float = MAX_FLOW_APERTURE_FRACTION,
             max_ecc_side: int | None = None, texture_feature: str = "gradient") -> Registration:
    """Register a scan onto the reference scan: quarter turn, affine, optional non-rigid residual.

    Parameters
    ----------
    reference : (H_r, W_r, 3) or (H_r, W_r) array_like
        The reference scan (usually scan 0), raw values about [0, 1].
    image : (H, W, 3) or (H, W) array_like
        The scan to register, same scanner and resolution (the affine absorbs small scale
        differences, not a different dpi).
    fiducial : {"auto", True, False}
        Register on the printed carrier (:func:`detect_fiducial`): "auto" when both scans show
        one, True to require it (BTFValueError when missing), False to ignore it.
    nonrigid : bool
        Also estimate a smooth residual flow on chromaticity over the material (colour only).
    allow_mirror : bool
        Accept a mirror-image scan (e.g. a sample scanned face down and turned over).
    mask : (H_r, W_r) bool array_like, optional
        Reference pixels that may be used (e.g. excluding a ruler or tape); passed on to ECC.
    progress : callable ``progress(done, total)``, optional
    cancel : callable ``cancel() -> bool``, optional
        Polled between steps; True raises :class:`~btf_core.errors.BTFCancelled`.
    min_correlation : float
        Lowest acceptable :attr:`Registration.correlation`; ``-inf``: not checked here (the caller
        judges the match, as :func:`btf_core.prepare.lamp_matched.accept` does).
    max_residual_px : float, optional
        Largest acceptable :attr:`Registration.residual_px`, pixels; default
        :data:`MAX_RESIDUAL_PX` for the carrier and :data:`MAX_RESIDUAL_GRADIENT_PX` without
        one (there the estimate includes the shading's bias on local shifts).
    flow_spacing_px : float, optional
        Node spacing of the flow's grid, reference pixels; default 8 % of the longer side
        (the flow is bilinear between nodes, with a smoothness penalty).
    max_flow_px : float, optional
        Flow magnitude limit, reference pixels; default 2 % of the longer side.
    max_flow_disagreement_px : float
        The flow is dropped (``flow=None``, reason in ``details["flow"]``) when the chromaticity
        flow and its cross-check on gradient magnitude disagree by more than this, RMS pixels.
    max_flow_aperture_fraction : float
        The flow is dropped, and ``details["flow_aperture_rejected"]`` set, when the material's
        chromaticity varies in one direction only (a grain) over more than this share of it.
    max_ecc_side : int, optional
        Longest side of the finest ECC level: None runs the gradient path up to full resolution
        and the carrier path up to 1400 px. A 2688 px scan without carrier took about 5 s at full
        resolution (0.06-0.09 px off) and about 2.5 s with ``max_ecc_side=1400`` (0.3 px off).
    texture_feature : {"gradient", "flat-gradient"}
        The grey feature that ECC matches without a carrier: gradient magnitude, or that of the
        grey values divided by their local mean (``register._feature``), which a relief's slowly
        varying shading under the lamp does not move. The lamp-matched series takes the latter
        where no lid is visible (:func:`btf_core.prepare.lamp_matched.register_series`).

    Returns
    -------
    Registration

    Raises
    ------
    BTFValueError
        When ECC does not converge or the figures say the result cannot be trusted (correlation
        below ``min_correlation``, residual above ``max_residual_px``, an implausible scale); the
        message names the values.
    BTFCancelled
        When ``cancel()`` returned True.

    Notes
    -----
    Without a carrier, ECC runs on gradient magnitude (``texture_feature``) and, for colour scans,
    once more at full resolution on the gradient magnitude of the chromaticity; the one whose ECC
    correlation is higher is kept (the more lighting-invariant signal: chromaticity on strongly coloured
    patterns, grey gradients on materials of one colour). Gradient magnitude is robust but not
    immune to the lamp's change and can lock half a period off on periodic weaves
    (docs/sources.md, scanner photometry 2.3); a printed carrier fixed to the sample is the
    precise choice.

    Examples
    --------
    Two views of one random texture, the second turned by 90 degrees and shifted by 3 px:

    >>> rng = np.random.default_rng(0)
    >>> big = cv2.GaussianBlur(rng.random((240, 240)).astype(np.float32), (0, 0), 2.0)
    >>> ref = big[40:200, 40:200]
    >>> img = np.rot90(big)[37:197, 40:200]
    >>> reg = register(ref, img, fiducial=False)
    >>> reg.rotation_k, np.abs(np.round(reg.matrix, 1)).tolist()      # (x, y) -> (y, 162 - x)
    (3, [[0.0, 1.0, 0.0], [1.0, 0.0, 162.0]])
    """
    t0 = time.perf_counter()
    ref = _check_image("reference", reference, "register")
    img = _check_image("image", image, "register")
    if texture_feature not in ("gradient", "flat-gradient"):
        raise BTFValueError(f"register: texture_feature = {texture_feature!r}; expected 'gradient' or 'flat-gradient'")
    if fiducial not in ("auto", True, False):
        raise BTFValueError(f"register: fiducial = {fiducial!r}; expected 'auto', True or False")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != ref.shape[:2]:
            raise BTFValueError(f"register: mask of shape {mask.shape}; expected {ref.shape[:2]} (the reference's)")
        mask = mask.astype(bool)
        if mask.sum() < 256:
            raise BTFValueError(f"register: mask selects {int(mask.sum())} pixels; expected at least 256")
    min_correlation = float(min_correlation)
    colour = ref.ndim == 3 and img.ndim == 3
    if nonrigid and not colour:
        raise BTFValueError("register: nonrigid=True needs colour (H, W, 3) images (the flow runs on chromaticity)")
    steps = 5
    done = [0]
    timings = {}

    def step(name):
        done[0] += 1
        timings[name] = round(time.perf_counter() - t0, 4)
        if progress is not None:
            progress(done[0], steps)
        _poll(cancel)

    _poll(cancel)
    if not colour:
        ref, img = _grey(ref), _grey(img)
    ref_grey, img_grey = _grey(ref), _grey(img)
    details: dict = {"timings_s": timings}

    # 1. the printed carrier: detected even when not registered on, since the correlation figure must
    # leave a carrier out (two different samples on one carrier would match)
    use_fid = False
    fid_img = None
    fid_ref = _detect_fiducial(ref)
    if fiducial is not False:
        fid_img = _detect_fiducial(img) if fid_ref is not None else None
        use_fid = fid_ref is not None and fid_img is not None
        if fiducial is True and not use_fid:
            which = "reference" if fid_ref is None else "image"
            raise BTFValueError(f"register: fiducial=True but no printed carrier was found in the {which}")
    step("fiducial")

    # 2. quarter turn and coarse translation on downsampled local-contrast images
    f_ref, f_img, interior, sr, si, chroma = _rotation_level(ref_grey, img_grey, ref_rgb=ref, img_rgb=img)
    if use_fid:
        # The carrier's random print is the same under every lamp and tells every turn from the
        # others; a wood's grain under a relief looked alike turned by half a turn (chromaticity
        # 0.61 for the wrong turn, 0.60 for the right one).
        interior, chroma = _resize(fid_ref.astype(np.float32), sr) > 0.99, None
    cands = _rotation_candidates(f_ref, f_img, allow_mirror, interior, chroma)
    best = cands[0]
    k, mirrored = best["k"], best["mirrored"]
    details["rotation_scores"] = [{"k": c["k"], "mirrored": c["mirrored"], "score": round(c["score"], 4)}
                                  for c in cands]
    details["rotation_margin"] = float(best["score"] - cands[1]["score"]) if len(cands) > 1 else 1.0
    p = rotation_matrix(img.shape, k, mirrored)  # candidate pixel -> original pixel
    cand = _orient(img, k, mirrored)
    # The coarse (Euclidean) estimate carried to full resolution (edge-aligned resizing commutes with
    # np.rot90, so the candidate's level size is si, turned).
    lr = _to_level(ref.shape, sr)
    lc = _to_level(cand.shape, si if k % 2 == 0 else si[::-1])
    t_l = _h(best["matrix"])
    m0 = np.linalg.inv(lc) @ t_l @ lr
    step("rotation")

    # 3. affine ECC, coarse to fine
    if use_fid:
        ref_m = fid_ref if mask is None else (fid_ref & mask)
        side = _FIDUCIAL_SIDE if max_ecc_side is None else min(_FIDUCIAL_SIDE, max_ecc_side)
        levels = _ecc_levels(ref.shape, side)
        m_ecc, ccs = _ecc_pyramid(ref, cand, m0, kind="intensity", levels=levels, ref_mask=ref_m,
                                  cand_mask=_orient(fid_img, k, mirrored), cancel=cancel)
        kind, method = "intensity", "fiducial"
    else:
        ref_m = mask
        levels = _ecc_levels(ref.shape, max_ecc_side)
        # All but the finest level on grey gradients; then, for colour, the same level once more
        # on chromaticity gradients, and the finest level only on the feature that matched better.
        upper = levels[:-1] if len(levels) > 1 else levels
        m_ecc, ccs = _ecc_pyramid(ref, cand, m0, kind=texture_feature, levels=upper, ref_mask=mask, cancel=cancel)
        kind, method = texture_feature, "gradient-ecc"
        if colour:
            _poll(cancel)
            try:
                # From the grey-gradient optimum at the same level: a few dozen steps suffice.
                m_c, cc_c = _ecc_level(ref, cand, m_ecc, upper[-1], "chroma-gradient", mask, None, 30)
            except BTFValueError:
                m_c, cc_c = None, float("nan")
            details["ecc_cc_chroma"] = cc_c
            if m_c is not None and cc_c > ccs[-1]:
                m_ecc, kind = m_c, "chroma-gradient"
                ccs[-1] = cc_c
        if len(levels) > 1:
            _poll(cancel)
            m_ecc, cc = _ecc_level(ref, cand, m_ecc, levels[-1], kind, mask, None, _FINEST_ITERATIONS)
            ccs.append(cc)
    details["ecc_levels"] = levels
    details["ecc_cc"] = ccs
    details["ecc_feature"] = kind
    matrix = (p @ m_ecc)[:2]
    step("ecc")

    # 4. the scan in the reference frame, and the optional non-rigid residual on chromaticity
    reg = Registration(k, mirrored, matrix, None, method, float("nan"), float("nan"), details)
    warped, valid = warp(img, reg, ref.shape, interpolation="linear")
    # Keep away from the overlap's edge, where the filters see the fill value.
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if mask is not None:
        valid &= mask
    flow = None
    if nonrigid:
        side = max(ref.shape[:2])
        spacing = float(flow_spacing_px) if flow_spacing_px is not None else 0.08 * side
        max_flow = float(max_flow_px) if max_flow_px is not None else 0.02 * side
        region = valid.copy()
        if use_fid:
            # The material: inside the carrier's frame, away from the print.
            inner = ndimage.binary_fill_holes(fid_ref) & ~fid_ref
            region &= ndimage.binary_erosion(inner, iterations=2)
        f, fdet = _flow_field(ref, warped, region, spacing, max_flow, carrier=fid_ref if use_fid else None)
        details.update(fdet)
        # First: along a grain the cross-check is as blind as the flow.
        if f is not None and fdet["flow_aperture_fraction"] > max_flow_aperture_fraction:
            details["flow"] = _aperture_rejection(fdet, max_flow_aperture_fraction, spacing)
            details["flow_aperture_rejected"] = True
            f = None
        if f is not None and fdet["flow_disagreement_px"] > max_flow_disagreement_px:
            details["flow"] = (f"rejected: chromaticity and gradient flows disagree by "
                               f"{fdet['flow_disagreement_px']:.2f} px RMS at the flow's level of "
                               f"{fdet['flow_level_factor']:.2f} scan px (max {max_flow_disagreement_px:g}); "
                               f"the material's colour changes with the light")
            f = None
        if f is not None:
            if use_fid:
                f[fid_ref] = 0.0  # the carrier is rigid: the affine is its whole mapping
            # Keep the flow only if it makes the chromaticity agree better over the material.
            c_ref = _chromaticity(ref)
            before = float(np.mean(np.abs(c_ref - _chromaticity(warped))[region]))
            warped_f, valid_f = warp(img, Registration(k, mirrored, matrix, f, method, 0.0, 0.0), ref.shape,
                                     interpolation="linear")
            after = float(np.mean(np.abs(c_ref - _chromaticity(warped_f))[region]))
            details.update({"flow_chroma_mad_before": before, "flow_chroma_mad_after": after})
            if after < before:
                flow, warped = f, warped_f
                valid &= cv2.erode(valid_f.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
                method += "+flow"
                mag = np.hypot(f[..., 0], f[..., 1])[region]
                details.update({"flow_rms_px": float(np.sqrt(np.mean(mag ** 2))), "flow_max_px": float(mag.max())})
            else:
                details["flow"] = "rejected: it did not improve the chromaticity match"
    step("warp")

    # 5. quality figures on the aligned images, and the checks
    overlap = float(valid.mean())
    correlation, n_corr, null_median = _match_correlation(ref_grey, _grey(warped), valid, fid_ref, with_null=True)
    details["correlation_null_median"] = null_median
    details["gradient_correlation_overlap"] = (_pearson(_gradmag(ref_grey, 1.0), _gradmag(_grey(warped), 1.0), valid)
                                               if valid.sum() >= 256 else float("nan"))
    details["correlation_pixels"] = n_corr
    # On the scan already resampled into the reference frame, so that the flow is included.
    # Grey gradients also where chromaticity registered: a corner box of a striped wallpaper has
    # almost no chromaticity edge across the stripes, and its shift along them is noise (1.9 px
    # measured, with the registration 0.04 px off).
    residual, nq = _split_residual(ref, warped, "intensity" if use_fid else "gradient", ref_m, valid, levels[-1])
    sv = np.linalg.svd(m_ecc[:2, :2], compute_uv=False)
    details.update({"overlap_fraction": overlap, "residual_boxes": nq,
                    "scale": sv.tolist()})
    max_res = float(max_residual_px) if max_residual_px is not None else (
        MAX_RESIDUAL_PX if use_fid else MAX_RESIDUAL_GRADIENT_PX)
    figures = (f"correlation {correlation:.3f} (min {min_correlation:g}, or {_NULL_FLOOR * min_correlation:g} and "
               f"{_NULL_MARGIN:g} above {null_median:.3f} at wrong positions), residual {residual:.3f} px "
               f"(max {max_res:g}, {nq} boxes), ECC cc {ccs[-1]:.3f} on {kind}, rotation k={k}"
               f"{' mirrored' if mirrored else ''} score {best['score']:.3f}, overlap {overlap:.2f}, "
               f"scale {sv[0]:.4f}/{sv[1]:.4f}, method {method}")
    details["figures"] = figures
    if min_correlation > -np.inf and not correlation_accepted(correlation, null_median, min_correlation):
        raise BTFValueError(f"register: the scans do not match well enough: {figures}; expected scans of one "
                            f"sample (check the files and their order)")
    if not np.isfinite(residual) or residual > max_res:
        raise BTFValueError(f"register: alignment residual too large or not measurable: {figures}")
    if sv.min() < 0.8 or sv.max() > 1.25:
        raise BTFValueError(f"register: implausible scale between the scans: {figures}")
    step("checks")

    details["elapsed_s"] = time.perf_counter() - t0
    return Registration(k, mirrored, matrix, flow, method, float(residual), float(correlation), details)
