"""Registration and quality figures that the lamp cannot bias (docs/method.md 3; issue 20).

Scan k is lit from azimuth ``phi - 90 k`` in the material's frame. Where the material reflects
diffusely (linear values, shadows and highlights aside) a pixel's value is ``b . l_k``, with ``b``
the albedo times the normal and ``l_k`` the lamp direction. The four lamps are two opposite pairs of
one elevation, so ``l_0 + l_2 = l_1 + l_3``, and each scan is predicted by the other three::

    I_k = I_(k+1) + I_(k-1) - I_(k+2)                       (linear values, scan indices mod 4)

a prediction *under scan k's own lamp* (the leave-one-out photometric stereo solution for three
unknowns from three scans, which is this sum). Matching a scan against its prediction compares
like with like: no shading edge moves between the two.

Used when there is no printed carrier (the carrier is flat, matte and lamp-independent) and no
non-rigid flow (:func:`~btf_core.prepare.register.refine_flows` models the lamp there):

* the two side scans (turned 90 and 270 degrees) are registered onto scan 0 as before; their lamps
  are 90 degrees apart, and the shading's displacement of gradient features stays small
  (0.02-0.08 texel measured on a leather with 40 degree wrinkles). With a lid visible they are also
  registered on the band around the sample's outline, which the lamp does not move, and the lamp's
  displacement of the texture (:func:`lamp_displacement`) is fitted from the two and removed;
* the opposite scan (180 degrees), whose shading reverses, is registered onto its prediction from
  scan 0 and the two side scans. Registered onto scan 0 directly, that leather's opposite scan
  locked onto the wrong quarter turn or 30 texels off; onto its prediction it was 0.03 texel off;
* every scan's correlation and residual are measured against its own prediction (lamp-matched)
  as well as against scan 0; the better correlation counts (a flat sample matches scan 0 best),
  the residual reported is the lamp-matched one;
* each side scan is registered a second time, onto its prediction, and the residual is at least the
  distance between the two estimates. Where no outline anchors the fit (a material filling the
  scans) the lamp displaces every scan's texture by the same amount the corner boxes would have to
  measure it against: on a glossy leather the side scans were 0.9-2.2 texels off with corner boxes
  of 0.5 texel, and the two estimates 0.6-0.9 texel apart, which refuses the capture. The
  displacement itself cannot be told from a shift of the sample by the scans alone: only a lid, a
  carrier or the BTF sample can anchor it. Where the two estimates agree all the same (a matte
  leather's shadows move like its texture), the sample's own images tell (``trial``,
  :mod:`.sample_trial`).

Used also (:func:`accept`) on a printed carrier and with a non-rigid flow, for the correlation only:
a relief on a carrier scored 0.05 and 0.43 against scan 0 and 0.93-0.99 against its prediction.

Conventions as in :mod:`btf_core.prepare.register`.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ..errors import BTFCancelled, BTFError, BTFValueError
from ..util import map_threads
from . import precision, rigid
from . import register as reg_mod

__all__ = ["prediction", "opposite_and_sides", "register_onto_prediction", "lamp_matched_figures", "accept",
           "lamp_displacement", "register_series"]


def prediction(warped, valid, k: int):
    """Scan ``k`` predicted from the other three under its own lamp, in the reference frame.

    Parameters
    ----------
    warped : four (H, W, 3) float arrays
        Linear scans resampled into the reference frame (scan 0 itself first).
    valid : four (H, W) bool arrays
        Where each holds data.
    k : int in 0..3

    Returns
    -------
    P : (H, W, 3) float32, clipped at 0
    mask : (H, W) bool, where all three inputs hold data

    Examples
    --------
    >>> a = [np.full((4, 4, 3), v, np.float32) for v in (0.2, 0.3, 0.4, 0.3)]
    >>> P, m = prediction(a, [np.ones((4, 4), bool)] * 4, 2)
    >>> round(float(P[0, 0, 0]), 4), bool(m.all())
    (0.4, True)
    """
    a, b, c = (k + 1) % 4, (k + 3) % 4, (k + 2) % 4
    P = np.asarray(warped[a], np.float32) + np.asarray(warped[b], np.float32) - np.asarray(warped[c], np.float32)
    return np.clip(P, 0.0, None), np.asarray(valid[a], bool) & np.asarray(valid[b], bool) & np.asarray(valid[c], bool)


def opposite_and_sides(regs) -> tuple[int, tuple[int, int]] | None:
    """Which of scans 1..3 is the opposite one (a half turn from scan 0) and which two are the sides,
    from the quarter turns their pairwise registrations found; None unless two registered scans lie
    a quarter turn either way (the opposite one may have failed or found a wrong turn: the shading
    of a relief reverses under its lamp)."""
    quarter = {i: r.rotation_k for i, r in enumerate(regs) if i > 0 and r is not None and not r.mirrored}
    # One scan a quarter turn each way; where several are (a scan of another sample lands anywhere),
    # the one the order of taking puts there (90 degrees clockwise: rotation_k 3).
    sides = []
    for k, expected in ((3, 1), (1, 3)):
        found = [i for i, q in quarter.items() if q == k]
        if not found:
            return None
        sides.append(expected if expected in found else found[0])
    opposite = ({1, 2, 3} - set(sides)).pop()
    return opposite, (min(sides), max(sides))


def register_onto_prediction(lin, warped, valid, k: int, *, mask=None, cancel=None, **kw):
    """Register scan ``k`` onto its prediction from the other three (see the module notes).

    ``warped`` / ``valid`` must hold the other three scans in the reference frame. Returns
    the :class:`~btf_core.prepare.register.Registration`, its method ``"lamp-matched"``; its
    correlation and residual are left to :func:`lamp_matched_figures`. ``kw`` goes to
    :func:`~btf_core.prepare.register.register` (the checks are made by the caller).
    """
    P, m = prediction(warped, valid, k)
    # Outside the other scans' cover the prediction is unknown: scan 0 stands in there, so that no
    # artificial edge (a material filling the scans leaves one all round) draws the turn and the
    # coarse levels; the mask keeps the fine fit on the prediction.
    P[~m] = np.asarray(warped[0], np.float32)[~m]
    if mask is not None:
        m = m & mask
    m = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    r = reg_mod.register(P, lin[k], mask=m, min_correlation=-np.inf, max_residual_px=np.inf,
                         cancel=cancel, **kw)
    return dataclasses.replace(r, method="lamp-matched", details={**r.details, "lamp_matched_onto": "prediction"})


def lamp_matched_figures(warped, valid, k: int, *, mask=None, carrier=None, levels_factor: float = 1.0,
                         with_precision: bool = True) -> dict:
    """Correlation (with its null) and corner-box residual of scan ``k`` against its prediction.

    ``carrier``: the printed carrier's pixels in the reference frame, left out of the correlation
    (two samples on one carrier would otherwise match).

    Returns a dict: ``correlation``, ``correlation_null_median``, ``residual_px`` (RMS over the four
    corner boxes of the translation left between the scan and its prediction, reference pixels;
    never below half the largest of them), ``residual_boxes`` and ``precision_px``
    (:func:`precision.affine_precision_px` of the scan against its prediction; nan without
    ``with_precision``, where the caller has no use for it).
    """
    P, m = prediction(warped, valid, k)
    v = m & np.asarray(valid[k], bool)
    if mask is not None:
        v &= mask
    v = cv2.erode(v.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    out = {"correlation": float("nan"), "correlation_null_median": float("nan"), "residual_px": float("nan"),
           "residual_boxes": 0, "precision_px": float("nan")}
    if v.sum() < 256:
        return out
    Wk = np.asarray(warped[k], np.float32)
    corr, _, null = reg_mod._match_correlation(reg_mod._grey(P), reg_mod._grey(Wk), v, carrier, with_null=True,
                                               outline_grey=reg_mod._grey(np.asarray(warped[0], np.float32)))
    res, nq = reg_mod._split_residual(P, Wk, "gradient", None, v, levels_factor)
    out.update(correlation=float(corr), correlation_null_median=float(null), residual_px=float(res),
               residual_boxes=int(nq),
               precision_px=precision.affine_precision_px(P, Wk, v) if with_precision else float("nan"))
    return out


def accept(regs, warped, valid, names, *, mask=None, min_correlation=reg_mod.MIN_CORRELATION,
           max_residual_px=None, lamp_matched_residual: bool = True, carrier=None, precision_floor: bool = True,
           trial_floors_px=None, px_per_texel: float | None = None):
    """Figures and checks of scans 1..3 once all four are in the reference frame: returns the
    registrations with ``correlation`` (and, with ``lamp_matched_residual``, ``residual_px``)
    replaced by the figures that count, or raises BTFValueError naming them.

    "Same sample" is decided by the better of two correlations, against scan 0 (a flat sample) and
    against the scan's lamp-matched prediction (a relief, whose shading moves with the lamp): on a
    printed carrier a 40 degree relief scored 0.05 and 0.43 against scan 0. Without
    ``lamp_matched_residual`` (a carrier, a non-rigid flow) the residual is the one the registration
    checked already. ``carrier``: as for :func:`lamp_matched_figures`.

    With ``precision_floor`` (an affine, not a non-rigid flow) the residual is never below the
    precision the data allow the affine (:mod:`precision`): against the prediction, or on a carrier
    against scan 0 on its print, the part of the scan the lamp does not change.

    The lamp-matched residual's limit is ``max_residual_px``, else one pixel or half an output texel
    (``px_per_texel`` scan pixels a texel) where that is more (:func:`.register.residual_limit_px`).

    ``trial_floors_px``: scan index -> a margin times the lamp's part of the error (reference
    pixels) that the same registration made on the sample's own images
    (:func:`.sample_trial.floors_px`); the residual is never below it.

    Where the three affines were not made one rigid set (``details["rigid"]["applied"]`` False, their
    misfit recorded), the residual (lamp-matched or on a carrier) is never below the largest misfit:
    one rigid sample cannot be mapped right by affines that far from every rigid set.
    """
    limit = reg_mod.residual_limit_px(px_per_texel) if max_residual_px is None else float(max_residual_px)
    on_carrier = carrier is not None and not lamp_matched_residual
    out = [None]
    for k in range(1, 4):
        r = regs[k]
        # On a carrier the floor is measured on its print instead (below).
        f = lamp_matched_figures(warped, valid, k, mask=mask, carrier=carrier,
                                 levels_factor=r.details.get("ecc_levels", [1.0])[-1],
                                 with_precision=precision_floor and not on_carrier)
        pair_null = r.details.get("correlation_null_median", float("nan"))
        pair = (r.correlation, pair_null) if r.method != "lamp-matched" else (float("nan"), float("nan"))
        corr, null = max([pair, (f["correlation"], f["correlation_null_median"])],
                         key=lambda t: -np.inf if not np.isfinite(t[0]) else t[0])
        # With a second estimate (register_series), its distance from this one where that is larger.
        gap = r.details.get("estimates_disagreement_px")
        residual = f["residual_px"] if lamp_matched_residual else r.residual_px
        if lamp_matched_residual and gap is not None and np.isfinite(gap):
            residual = max(residual, gap)
        prec = float("nan")
        if precision_floor:
            if on_carrier:
                on_print = np.asarray(carrier, bool) & np.asarray(valid[0], bool) & np.asarray(valid[k], bool)
                prec = precision.affine_precision_px(warped[0], warped[k], on_print, kind="intensity")
            else:
                prec = f["precision_px"]
            if np.isfinite(prec) and np.isfinite(residual):
                residual = max(residual, prec)
        trial = (trial_floors_px or {}).get(k)
        if trial is not None and np.isfinite(residual):
            residual = max(residual, trial)
        # One rigid sample: where no rigid set lies within half a texel of the free affines, some
        # scan is at least that far off, and nothing says which (a glossy leather with relief
        # filling a 600 dpi scan, 1.30 texels off, read 0.56 with its free affines 0.68 from any
        # rigid set; a wood at 1200 dpi 1.25, read 0.50, 0.78 from it).
        # On a carrier as well: its print fixes each scan well, so a misfit there is a scan gone wrong.
        unrigid = _unrigid_px(r)
        if unrigid is not None and np.isfinite(residual):
            residual = max(residual, unrigid)
        unrigid_said = f"the free affines {unrigid:.3f} px from any rigid set" if unrigid is not None else None
        figures = (f"correlation {corr:.3f} (against {'scan 0' if corr == pair[0] else 'its lamp-matched prediction'}; "
                   f"min {min_correlation:g}, or {reg_mod._NULL_FLOOR * min_correlation:g} and "
                   f"{reg_mod._NULL_MARGIN:g} above {null:.3f} at wrong positions), "
                   + (f"lamp-matched residual {residual:.3f} px (max {limit:g}; corner boxes {f['residual_px']:.3f} px "
                      f"of {f['residual_boxes']}" + (f", two estimates {gap:.3f} px apart" if gap is not None else "")
                      + (f", precision {prec:.3f} px" if np.isfinite(prec) else "")
                      + (f", the lamp's part on the sample's own images with its margin {trial:.3f} px"
                         if trial is not None else "")
                      + (f", {unrigid_said}" if unrigid_said else "") + ")"
                      if lamp_matched_residual else f"residual {residual:.3f} px"
                      + (f" (precision on the carrier {prec:.3f} px)" if np.isfinite(prec) else "")
                      + (f" ({unrigid_said})" if unrigid_said else ""))
                   + f", method {r.method}")
        if not reg_mod.correlation_accepted(corr, null, min_correlation):
            raise BTFValueError(f"{names[k]}: registration onto {names[0]} failed: the scans do not match well "
                                f"enough: {figures}; expected scans of one sample (check the files and their order)")
        if not lamp_matched_residual:
            # The carrier registration checked its own residual; the floors can only raise it.
            carrier_limit = reg_mod.MAX_RESIDUAL_PX if max_residual_px is None else float(max_residual_px)
            if np.isfinite(prec) and prec > carrier_limit:
                raise BTFValueError(f"{names[k]}: registration onto {names[0]} failed: the carrier's print fixes "
                                    f"the alignment only to {prec:.3f} px (max {carrier_limit:g}): {figures}. "
                                    f"Rescan with less noise or a sharper print, or accept it with --max-residual PX")
            if unrigid is not None and unrigid > carrier_limit:
                raise BTFValueError(f"{names[k]}: registration onto {names[0]} failed: the three scans' affines lie "
                                    f"{unrigid:.3f} px from any one rigid turn of the sample (max {carrier_limit:g}): "
                                    f"{figures}. Check that the carrier lay flat on the glass, prepare with "
                                    f"--nonrigid if it bends, or accept it with --max-residual PX")
        if lamp_matched_residual and not (np.isfinite(residual) and residual <= limit):
            raise BTFValueError(f"{names[k]}: registration onto {names[0]} failed: the alignment cannot be trusted: "
                                f"{figures}. Scan with some lid or a printed carrier around the sample (a material "
                                f"filling the scan leaves nothing the lamp does not move), register on the sample "
                                f"alone (--region X,Y,W,H), or accept a known imperfect capture with --max-residual PX")
        details = {**r.details, "pairwise_residual_px": r.residual_px, "pairwise_correlation": r.correlation,
                   "lamp_matched": f, "precision_px": prec, "figures": figures,
                   **({"sample_trial_floor_px": trial} if trial is not None else {}),
                   **({"unrigid_floor_px": unrigid} if unrigid is not None else {})}
        out.append(dataclasses.replace(r, residual_px=float(residual), correlation=float(corr), details=details))
    return out


def _unrigid_px(r) -> float | None:
    """The largest distance (pixels) of the free affines from any rigid set
    (:func:`~btf_core.prepare.rigid.apply_rigid`) where that set was not taken for it; None where it
    was, or where none was fitted (a mirrored scan, a flow)."""
    rec = r.details.get("rigid") or {}
    if rec.get("applied") is not False or not rec.get("misfit_px"):
        return None
    return float(max(rec["misfit_px"].values()))


def _rot(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def lamp_displacement(matrices, outline_matrices, azimuths_deg, centre) -> dict:
    """Fit the lamp's displacement of the texture from the side scans' two estimates.

    The lamp moves a texture's shading features (a strand's lit side, a groove's shadow) by a fixed
    length in the lamp's own frame, ``d`` (along, across), in every scan alike: a scan lit from
    azimuth ``phi_k`` shows its texture displaced by ``R(phi_k) d``, and matching it onto scan 0
    errs by ``(R(phi_k) - R(phi_0)) d``. The sample's outline against the lid does not move with the
    lamp, so an estimate on the outline alone errs by noise only. The offset between the two
    estimates at the image centre, over both side scans (four equations, two unknowns), fits ``d``.

    Parameters
    ----------
    matrices, outline_matrices : dict scan index -> (2, 3) affine (reference pixel -> scan pixel),
        on the whole image and on the outline's band.
    azimuths_deg : dict scan index -> lamp azimuth in the reference frame (x right, y up), degrees;
        index 0 for scan 0.
    centre : (x, y) reference pixel at which the offsets are taken.

    Returns
    -------
    dict: ``d_px`` (the displacement in the lamp's frame, reference pixels), ``shift_px`` (scan
    index -> the correction, reference pixels, to compose with that scan's matrix: ``x -> x + shift``),
    ``offsets_px`` (the measured ones) and ``scatter_px`` (RMS misfit of the model per scan).
    """
    c = np.array([centre[0], centre[1], 1.0])
    y_down = np.diag([1.0, -1.0])  # the azimuths' frame has y up, the pixels' y down
    rows, rhs, offsets = [], [], {}
    for k, M in matrices.items():
        M = np.asarray(M, np.float64)
        off = np.linalg.solve(M[:, :2], np.asarray(outline_matrices[k], np.float64) @ c - M @ c)
        offsets[k] = off
        rows.append(y_down @ (_rot(azimuths_deg[k]) - _rot(azimuths_deg[0])))
        rhs.append(off)
    d, misfit = fit_displacement(rows, rhs)
    return {"d_px": d.tolist(), "shift_px": {k: (r @ d).tolist() for k, r in zip(matrices, rows)},
            "offsets_px": {k: v.tolist() for k, v in offsets.items()},
            "scatter_px": float(np.sqrt(np.sum(misfit ** 2) / len(matrices)))}


def fit_displacement(blocks, offsets) -> tuple[np.ndarray, np.ndarray]:
    """The one displacement ``d`` (2,) that best explains ``offsets[i] = blocks[i] @ d`` (least
    squares; ``blocks``: (2, 2) each, ``offsets``: (2,) each), and the misfit ``(2 n,)`` it leaves."""
    A = np.vstack([np.asarray(b, np.float64) for b in blocks])
    y = np.concatenate([np.asarray(o, np.float64) for o in offsets])
    d, *_ = np.linalg.lstsq(A, y, rcond=None)
    return d, A @ d - y


def _unchecked(reference, image, errors: dict, key, **kw):
    """:func:`~btf_core.prepare.register.register` with the checks left to the caller: None where it
    fails, and the error in ``errors[key]``."""
    try:
        return reg_mod.register(reference, image, min_correlation=-np.inf, max_residual_px=np.inf, **kw)
    except BTFCancelled:
        raise
    except BTFError as e:
        errors[key] = e
        return None


def register_series(lin, names, *, mask=None, outline=None, lamp_azimuth_deg: float = 90.0, allow_mirror=False,
                    cancel=None, min_correlation=reg_mod.MIN_CORRELATION, max_residual_px=None, threads=None,
                    px_per_texel: float | None = None, trial=None, **kw):
    """Register scans 1..3 onto scan 0 (the lamp-matched series; module notes).

    ``outline``: (H, W) bool band around the sample's outline against the lid in scan 0: the side
    scans are also registered on it alone, and the lamp's displacement of the texture is fitted and
    removed (:func:`lamp_displacement`); None where no lid is visible.
    ``lamp_azimuth_deg``: scan 0's lamp azimuth (x right, y up).
    ``px_per_texel``: reference pixels per output texel; given, the three affines are replaced by their
    rigid form where it fits (:func:`~btf_core.prepare.rigid.apply_rigid`) before they are judged.
    Without an outline, ECC matches the scans' shading-flattened gradients (``texture_feature``
    "flat-gradient" of :func:`~btf_core.prepare.register.register`) unless ``kw`` says otherwise.
    ``trial``: where no outline anchors the fit, ``trial(registrations)`` gives scan index -> the
    least residual (reference pixels) each may report (:mod:`.sample_trial`: the same registration
    tried on the sample BTF's own images); None: no such floor.

    Returns ``(registrations, warped, valid)``: four entries each (None, scan 0, all-true first).
    Raises BTFValueError naming the scan and the figures when a registration cannot be trusted.
    """
    ref = lin[0]
    shape = ref.shape[:2]
    if outline is None:
        # With nothing the lamp does not move, the texture's edges are all there is, and a relief's
        # slowly varying shading displaces them with the lamp: a glossy leather with wrinkles
        # larger than its sample, filling a 400 dpi scan, was accepted 1.23 texels off on gradient
        # magnitude (residual 0.49); on the grey values divided by their local mean, 0.78 off with a
        # residual of 0.77, refused. Not with a lid: a matte leather there went from 0.19 to 0.31 off.
        kw = {"texture_feature": "flat-gradient", **kw}
    errors = {}
    regs = [None] + map_threads(lambda i: _unchecked(ref, lin[i], errors, i, mask=mask, allow_mirror=allow_mirror,
                                                     cancel=cancel, **kw), range(1, 4), threads=threads)
    roles = opposite_and_sides(regs)
    if roles is None:
        if errors:
            i = min(errors)
            raise BTFValueError(f"{names[i]}: registration onto {names[0]} failed: {errors[i]}")
        turns = ", ".join(f"{names[i]} {90 * ((-r.rotation_k) % 4)} degrees"
                          for i, r in enumerate(regs) if r is not None)
        # Without a lid nothing but the texture tells the turn, and a glossy one's highlights move with
        # the lamp (a leather filling the scan, seed 2 of the bench, was found not turned at all).
        hint = ("" if outline is not None else
                "; if it was turned so, this material alone does not show the turn: scan with some lid or a "
                "printed carrier around the sample")
        raise BTFValueError(f"the scans were found turned {turns} clockwise from {names[0]}; expected one scan "
                            f"each at 90 and 270 degrees (the sample turned a quarter turn between scans){hint}")
    opposite, sides = roles
    if outline is not None:
        regs = _remove_lamp_displacement(lin, regs, sides, outline if mask is None else outline & mask,
                                         lamp_azimuth_deg, allow_mirror, cancel, threads, kw)
    warped = [ref, None, None, None]
    valid = [np.ones(shape, bool), None, None, None]
    for i in sides:
        warped[i], valid[i] = reg_mod.warp(lin[i], regs[i], shape)
    try:
        regs[opposite] = register_onto_prediction(lin, warped, valid, opposite, mask=mask, cancel=cancel,
                                           allow_mirror=allow_mirror, **kw)
    except BTFCancelled:
        raise
    except BTFError as e:
        # The registration onto scan 0 is then judged by its lamp-matched figures like the others.
        if regs[opposite] is None:
            raise BTFValueError(f"{names[opposite]}: registration onto {names[0]} ({errors[opposite]}) and onto "
                                f"its lamp-matched prediction from {names[0]}, {names[sides[0]]} and "
                                f"{names[sides[1]]} ({e}) failed") from None
        regs[opposite] = dataclasses.replace(regs[opposite], details={**regs[opposite].details,
                                                                      "lamp_matched_failed": str(e)})
    warped[opposite], valid[opposite] = reg_mod.warp(lin[opposite], regs[opposite], shape)
    if px_per_texel is not None:
        regs, warped, valid = rigid.apply_rigid_warped(lin, regs, warped, valid, px_per_texel, mask=mask,
                                                       threads=threads)
    # A second estimate of each side scan, onto its prediction: where no outline anchors the fit (a
    # material filling the scans), the lamp displaces the texture of every scan, which the corner
    # boxes cannot tell from a shift of the sample. The two estimates are biased differently: a
    # glossy leather's side scans, 0.9-2.2 texels off, put the points of the cover 0.6-0.9 texel
    # apart (corner boxes 0.5); elsewhere 0.07-0.17 texel. The opposite scan's target is made of the
    # side scans, so their spread is its too.
    cover = np.logical_and.reduce(valid)

    def second(i):
        try:
            return register_onto_prediction(lin, warped, valid, i, mask=mask, cancel=cancel,
                                            allow_mirror=allow_mirror, **kw)
        except BTFCancelled:
            raise
        except BTFError:
            return None

    gaps = dict(zip(sides, (disagreement_px(regs[i], o, cover) for i, o in zip(sides, map_threads(second, sides)))))
    gaps[opposite] = float(np.nanmax(list(gaps.values()))) if any(np.isfinite(list(gaps.values()))) else float("nan")
    for i, g in gaps.items():
        regs[i] = dataclasses.replace(regs[i], details={**regs[i].details, "estimates_disagreement_px": g})
    # With an outline the lamp's displacement is measured and removed; without one, the sample's own
    # images tell whether this material's shading fools the registration (sample_trial).
    floors = trial(regs) if trial is not None and outline is None else None
    regs = accept(regs, warped, valid, names, mask=mask, min_correlation=min_correlation,
                  max_residual_px=max_residual_px, trial_floors_px=floors, px_per_texel=px_per_texel)
    return regs, warped, valid


def _remove_lamp_displacement(lin, regs, sides, band, lamp_azimuth_deg, allow_mirror, cancel, threads, kw):
    """The side scans registered on the outline's band too, and their matrices corrected by the
    fitted lamp displacement where it is significant (measured at 300 dpi: a fibre's scans from
    0.28, 0.44 and 0.34 texel off to 0.07, 0.16 and 0.18)."""
    from .masks import lamp_azimuth_in_reference
    ref = lin[0]
    outl = dict(zip(sides, map_threads(lambda i: _unchecked(ref, lin[i], {}, i, mask=band, allow_mirror=allow_mirror,
                                                            cancel=cancel, **kw), sides, threads=threads)))
    if any(o is None or o.rotation_k != regs[i].rotation_k for i, o in outl.items()):
        return regs
    h, w = ref.shape[:2]
    az = {0: lamp_azimuth_deg, **{i: lamp_azimuth_in_reference(lamp_azimuth_deg, regs[i].matrix) for i in sides}}
    fit = lamp_displacement({i: regs[i].matrix for i in sides}, {i: o.matrix for i, o in outl.items()}, az,
                            ((w - 1) / 2.0, (h - 1) / 2.0))
    # Applied where the model explains the offsets: a displacement of at least twice the model's
    # misfit (fibre 0.18 px against 0.03). Below that the outline's own noise would be added to a
    # texture fit that is better than it (wallpaper 0.02 px against 0.07, wood 0.004 against 0.008).
    applied = float(np.hypot(*fit["d_px"])) >= 2.0 * fit["scatter_px"]
    out = list(regs)
    for i in sides:
        M = np.asarray(regs[i].matrix, np.float64).copy()
        if applied:
            M[:, 2] += M[:, :2] @ np.asarray(fit["shift_px"][i])
        rec = {"d_px": fit["d_px"], "shift_px": fit["shift_px"][i], "offset_px": fit["offsets_px"][i],
               "scatter_px": fit["scatter_px"], "applied": applied}
        out[i] = dataclasses.replace(regs[i], matrix=M, details={**regs[i].details, "lamp_displacement": rec})
    return out


def disagreement_px(a, b, cover, n: int = 24) -> float:
    """Largest distance (scan pixels) between where registrations ``a`` and ``b`` put the points of
    an n x n grid over the bounding box of ``cover`` (reference pixels); nan (not measured) when
    ``b`` is missing or found another turn."""
    if b is None or b.rotation_k != a.rotation_k or b.mirrored != a.mirrored:
        return float("nan")
    ys, xs = np.nonzero(cover)
    if xs.size == 0:
        return float("nan")
    gx, gy = np.meshgrid(np.linspace(xs.min(), xs.max(), n), np.linspace(ys.min(), ys.max(), n))
    d = (np.asarray(a.matrix) - np.asarray(b.matrix)) @ np.vstack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    return float(np.sqrt((d ** 2).sum(axis=0)).max())

