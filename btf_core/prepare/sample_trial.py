"""The registration tried on the sample BTF's own images, where the right answer is known (issue 20).

With no lid and no carrier in the scans (a material filling them), nothing but the texture ties
the four scans together, and the lamp moves a texture's shading. Where a material's shading moves
like a rigid shift of its texture, the four scans fit together as well at the shifted position as
at the true one: every residual the scans allow reads small, and the registration is off all the
same. Measured on a matte leather filling the scan (``btf synth leather --fill --gloss 0``): the
three scans 0.70, 0.98 and 0.71 texel off, each read as 0.07. Its grooves' shadows are what moves;
a glossy leather's highlights break the shift's fit, which refuses it.

The sample BTF holds the same material under every light, with its texels in place by
construction. So the same registration (:func:`~btf_core.prepare.lamp_matched.register_series`)
is run on four images of the sample, each lit as one scan is lit and turned as that scan is
turned, at the scans' resolution, and its error is measured against the turns it should find. Of
that error the lamp's part counts (:func:`lamp_part`: one displacement of the texture, the same in
the scanner's frame for every scan); the rest is the small sample's own imprecision. Where the
lamp's part stands above the trial's own residual, the lamp fools this registration on this
material, and each scan's residual is made at least :data:`FLOOR_MARGIN` times that part. On the
matte leather the parts were 0.79, 1.12 and 0.79 texel, which refuses it; on a woven cloth, a
wallpaper and a wood filling the scan they lay under the trial's residuals.

It measures how the lamp misleads the registration on this material, not the error of these
scans: a glossy leather with 40-degree wrinkles (seed 3, 400 dpi) was 1.2 texel off while its
sample, smaller than one wrinkle, showed a lamp part of 0.2. And it is only as faithful as the
sample's own images, its compression and the lamp angle assumed (hence the margin): on the
bench's fibre the part reads 0.2-0.4 texel where the scans register within 0.05, so a fibre's
residual reads higher than its error; a matte leather's read 0.43-0.71 of the scans' error with 8
components (under a 45-degree lamp taken for 30, and under the lamp assumed), 1.03-1.08 with 32.

Conventions as in :mod:`btf_core.prepare.register`; the sample's frame is scan 0's (as the
extrapolation requires).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..errors import BTFCancelled, BTFError
from ..sampling import spherical_to_cartesian
from .register.rotation import rotation_matrix

__all__ = ["MIN_PX_PER_TEXEL", "MAX_TEXELS", "MAX_PX", "RETRY_FACTORS", "FLOOR_MARGIN", "sample_images",
           "trial_on_sample", "lamp_part", "floors_px"]

#: The sample's images are registered at the scans' own pixels a texel, at least this many: the
#: lamp's part depends on it (a matte leather's opposite scan 1.12, 0.93 and 0.71 texel at 1.18, 2 and
#: 4.7 pixels a texel, a fibre's 0.41, 0.27 and 0.15; the leather's scans at 1.18 were 0.98 off).
MIN_PX_PER_TEXEL = 1.0
#: At most this many texels of the sample's centre on each side, and at most MAX_PX pixels (its
#: cost grows with the area: 5 s for 64 texels at 4.7 pixels a texel).
MAX_TEXELS = 128
MAX_PX = 512
#: Where the trial's registration fails (ECC did not converge on a 64-texel matte leather under a
#: 45-degree lamp at 1.18 pixels a texel), it is run again at these multiples of the pixels a texel:
#: a failed trial sets no floor, and that capture was then accepted 1.4 texels off.
RETRY_FACTORS = (1.5, 2.0)
#: Where the lamp fools the registration, each scan's residual is at least this many times the
#: lamp's part. The part is the sample's view of the lamp's displacement, as faithful as the
#: sample's compression and the lamp angle assumed: where it fooled the registration and the
#: scans were more than a quarter texel off, it read 0.43-1.95 times their error (lamps of 20-45
#: degrees, 8 and 32 components; 0.43 a matte leather under a 45-degree lamp taken for 30, 0.59
#: and 0.71 a matte leather with relief under the assumed lamp).
FLOOR_MARGIN = 1.5


def _turn(shape, quarter_turns: int) -> np.ndarray:
    """3 x 3: pixel of an image of ``shape`` -> the same pixel after ``np.rot90(image, quarter_turns)``."""
    return np.linalg.inv(rotation_matrix(shape, quarter_turns))


def sample_images(sample, azimuths_deg, angle_deg: float, quarter_turns, *,
                  px_per_texel: float, max_texels: int = MAX_TEXELS):
    """The sample's top view under each scan's lamp, turned as that scan is turned.

    Parameters
    ----------
    sample : CompressedBTF, three channels
    azimuths_deg : four lamp azimuths in the sample's frame (scan 0's: x right, y up), degrees
    angle_deg : the lamp's angle from the normal, degrees
    quarter_turns : four counts of ``np.rot90`` turns that bring the sample's frame to each scan's
    px_per_texel : pixels per sample texel of the images (resampled bicubically)
    max_texels : the centre of at most this many texels a side is used

    Returns
    -------
    images : four (H_k, W_k, 3) float32 arrays, clipped at 0
    shape : (height, width) of the unturned images, pixels
    """
    out, shape = [], None
    view = np.array([0.0, 0.0, 1.0])
    for az, q in zip(azimuths_deg, quarter_turns):
        light = spherical_to_cartesian(math.radians(angle_deg), math.radians(az))
        img = np.clip(np.asarray(sample.decode_image_at(light, view), np.float32)[..., :3], 0.0, None)
        h, w = img.shape[:2]
        y0, x0 = max(0, (h - max_texels) // 2), max(0, (w - max_texels) // 2)
        img = img[y0:y0 + max_texels, x0:x0 + max_texels]
        img = cv2.resize(img, None, fx=px_per_texel, fy=px_per_texel, interpolation=cv2.INTER_CUBIC)
        shape = img.shape[:2]
        out.append(np.ascontiguousarray(np.rot90(np.clip(img, 0.0, None), int(q) % 4)))
    return out, shape


def trial_on_sample(sample, regs, *, lamp_azimuth_deg: float, lamp_angle_deg: float, threads=None,
                    cancel=None, px_per_texel: float) -> dict:
    """Run the lamp-matched registration on the sample's own images and measure its true error.

    ``regs``: the scans' registrations (None for scan 0), for the turns and the lamp azimuths they
    imply; ``px_per_texel``: the scans' pixels per sample texel, at which the trial runs (at least
    :data:`MIN_PX_PER_TEXEL`; where its registration fails, again at :data:`RETRY_FACTORS` times
    that, with why in ``failed_first``).

    Returns a dict: ``scans`` (per scan 1..3: ``error_texels``, the worst distance from the true
    mapping over an 8 x 8 grid of the sample; ``residual_texels``, what the registration reported;
    ``lamp_part_texels``, the part of its error that one displacement of the texture by the lamp
    explains; ``fooled``, that part above the residual), ``lamp_fools`` (some scan fooled),
    ``displacement_texels`` (that displacement, in the scanner's frame) and its misfit; or
    ``skipped`` / ``failed`` with the reason.
    """
    from . import lamp_matched
    from .masks import lamp_azimuth_in_reference
    if any(r is None for r in regs[1:]):
        return {"skipped": "a scan has no registration"}
    if any(r.mirrored for r in regs[1:]):
        return {"skipped": "a mirrored scan"}
    az = [float(lamp_azimuth_deg)] + [lamp_azimuth_in_reference(lamp_azimuth_deg, r.matrix) for r in regs[1:]]
    turns = [0] + [(-int(r.rotation_k)) % 4 for r in regs[1:]]
    base = max(float(px_per_texel), MIN_PX_PER_TEXEL)
    names = [f"the sample under scan {i}'s lamp" for i in range(4)]
    failures = []
    for factor in (1.0,) + tuple(RETRY_FACTORS):
        px_per_texel = base * factor
        images, (h, w) = sample_images(sample, az, lamp_angle_deg, turns, px_per_texel=px_per_texel,
                                       max_texels=max(16, min(MAX_TEXELS, int(MAX_PX / px_per_texel))))
        try:
            found, _, _ = lamp_matched.register_series(images, names, lamp_azimuth_deg=lamp_azimuth_deg,
                                                       cancel=cancel, min_correlation=-np.inf, max_residual_px=np.inf,
                                                       threads=threads, px_per_texel=px_per_texel)
            break
        except BTFCancelled:
            raise
        except (BTFError, cv2.error) as e:
            failures.append(f"at {px_per_texel:.2f} pixels a texel: " + str(e).strip().splitlines()[-1][:300])
    else:
        # A sample too small or too plain to register says nothing either way: no floor, and why.
        return {"failed": "; ".join(failures)}
    gx, gy = np.meshgrid(np.linspace(0.1, 0.9, 8) * (w - 1), np.linspace(0.1, 0.9, 8) * (h - 1))
    x, y = gx.ravel(), gy.ravel()
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    scans, offsets = {}, {}
    for k in (1, 2, 3):
        r = found[k]
        if r.rotation_k != regs[k].rotation_k:
            # A sample too small or too plain to show its turn says nothing about the scans' shift.
            scans[k] = {"error_texels": None, "residual_texels": float(r.residual_px) / px_per_texel,
                        "note": "found another quarter turn"}
            continue
        # the found mapping less the true turn: its error at each point, in this scan's pixels
        E = np.asarray(r.matrix, np.float64) - _turn((h, w), turns[k])[:2]
        err = E @ np.vstack([x, y, np.ones_like(x)])
        scans[k] = {"error_texels": float(np.hypot(*err).max()) / px_per_texel,
                    "residual_texels": float(r.residual_px) / px_per_texel}
        offsets[k] = E @ [c[0], c[1], 1.0] / px_per_texel
    out = {"px_per_texel": px_per_texel, "sample_px": [w, h], "azimuths_deg": az, "scans": scans,
           **({"failed_first": failures} if failures else {})}
    if len(offsets) >= 2:
        D, misfit, parts = lamp_part({k: turns[k] for k in offsets}, offsets)
        out.update(displacement_texels=D.tolist(), displacement_misfit_texels=misfit)
        for k, part in parts.items():
            scans[k].update(lamp_part_texels=part, fooled=bool(part > scans[k]["residual_texels"]))
        # One displacement errs every scan: where it shows above any scan's residual, it is the
        # lamp's on all of them (a matte leather with relief, seed 3: its opposite scan's part, 0.55
        # texel, lay under that scan's residual, and the scan was 0.82 off).
        out["lamp_fools"] = any(scans[k]["fooled"] for k in parts)
    return out


def lamp_part(turns: dict, offsets: dict):
    """The part of the registrations' errors that one displacement of the texture by the lamp explains.

    The lamp is fixed in the scanner, so it displaces the texture of every scan by one vector ``D``
    in the scanner's (each scan's image) frame; a registration that follows the texture errs scan k
    by ``(I - A_k) D``, ``A_k`` its turn (:func:`lamp_matched.lamp_displacement`'s model with the lamp
    fixed). What a small sample fixes less well (a rotation, a stripe's length) is left out: that is
    the sample's imprecision, not the lamp's bias on the scans.

    ``turns``: scan index -> ``np.rot90`` quarter turns; ``offsets``: scan index -> (2,) error at
    the centre in that scan's frame. Returns ``(D, misfit, parts)``: the fitted displacement, the
    RMS misfit per component, scan index -> ``|(I - A_k) D|`` (the units of ``offsets``).

    Examples
    --------
    >>> D = np.array([0.0, -0.5])
    >>> offs = {k: (np.eye(2) - _turn((2, 2), k)[:2, :2]) @ D for k in (1, 2, 3)}
    >>> d, misfit, parts = lamp_part({1: 1, 2: 2, 3: 3}, offs)
    >>> np.round(d, 6).tolist(), round(parts[2], 6)
    ([0.0, -0.5], 1.0)
    """
    ks = sorted(offsets)
    rows = {k: np.eye(2) - _turn((2, 2), turns[k])[:2, :2] for k in ks}  # the turn's linear part
    from .lamp_matched import fit_displacement  # lamp_matched runs this module's trial
    D, misfit = fit_displacement([rows[k] for k in ks], [offsets[k] for k in ks])
    return D, float(np.sqrt(np.mean(misfit ** 2))), {k: float(np.hypot(*(rows[k] @ D))) for k in ks}


def floors_px(trial: dict, scan_px_per_texel: float, margin: float = FLOOR_MARGIN) -> dict:
    """Scan index -> the least residual (reference pixels) the scans may report: ``margin`` times
    the lamp's part of the trial's error, where in some scan that part stands above the trial's
    own residual (the lamp fooled it); else nothing."""
    if not trial.get("lamp_fools"):
        return {}
    return {int(k): float(margin) * float(s["lamp_part_texels"]) * float(scan_px_per_texel)
            for k, s in trial["scans"].items() if s.get("lamp_part_texels") is not None}
