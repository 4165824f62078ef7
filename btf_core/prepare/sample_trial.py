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
turned, and its error is measured against the turns it should find. Where it is further off there
than its own residual says, the registration of this material is fooled by the lamp, and the
scans' residual is made at least as large as that error. On the matte leather the trial was 0.69,
0.90 and 0.64 texel off with residuals of 0.31-0.34; on a woven cloth, wallpaper and wood filling
the scan within its residual.

It measures how the lamp misleads the registration on this material, not the error of these
scans: a glossy leather with 40-degree wrinkles (seed 3, 400 dpi) was 1.2 texel off while the
sample, smaller than one wrinkle, registered within its residual. And it is only as faithful as
the sample's own images: on the bench's fibre the trial reads 0.2-0.4 texel where the scans
register within 0.1, so a fibre's residual reads higher than its error.

Conventions as in :mod:`btf_core.prepare.register`; the sample's frame is scan 0's (as the
extrapolation requires).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..errors import BTFCancelled, BTFError

__all__ = ["TRIAL_PX_PER_TEXEL", "TRIAL_MAX_TEXELS", "sample_images", "trial_on_sample", "floors_px"]

#: The sample's images are registered at two pixels a texel: below that the pipeline's corner boxes
#: and coarse levels have too little of a 64-texel sample to work on.
TRIAL_PX_PER_TEXEL = 2.0
#: At most this many texels of the sample's centre on each side (its cost grows with the area).
TRIAL_MAX_TEXELS = 128


def _lamp_direction(azimuth_deg: float, angle_deg: float) -> np.ndarray:
    t, p = math.radians(angle_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def _turn_points(x, y, width: int, height: int, quarter_turns: int):
    """Where reference pixel (x, y) of a ``width`` x ``height`` image lies after ``np.rot90(image, q)``."""
    for _ in range(quarter_turns % 4):
        x, y = y, width - 1 - x
        width, height = height, width
    return x, y


def sample_images(sample, azimuths_deg, angle_deg: float, quarter_turns, *,
                  px_per_texel: float = TRIAL_PX_PER_TEXEL, max_texels: int = TRIAL_MAX_TEXELS):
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
        img = np.clip(np.asarray(sample.decode_image_at(_lamp_direction(az, angle_deg), view), np.float32)[..., :3],
                      0.0, None)
        h, w = img.shape[:2]
        y0, x0 = max(0, (h - max_texels) // 2), max(0, (w - max_texels) // 2)
        img = img[y0:y0 + max_texels, x0:x0 + max_texels]
        img = cv2.resize(img, None, fx=px_per_texel, fy=px_per_texel, interpolation=cv2.INTER_CUBIC)
        shape = img.shape[:2]
        out.append(np.ascontiguousarray(np.rot90(np.clip(img, 0.0, None), int(q) % 4)))
    return out, shape


def trial_on_sample(sample, regs, *, lamp_azimuth_deg: float, lamp_angle_deg: float, threads=None,
                    cancel=None, px_per_texel: float = TRIAL_PX_PER_TEXEL) -> dict:
    """Run the lamp-matched registration on the sample's own images and measure its true error.

    ``regs``: the scans' registrations (None for scan 0), for the turns and the lamp azimuths they
    imply. Returns a dict: ``scans`` (per scan 1..3: ``error_texels``, the worst distance from the
    true mapping over an 8 x 8 grid of the sample; ``residual_texels``, what the registration
    reported; ``fooled``, error above residual), or ``skipped`` / ``failed`` with the reason.
    """
    from . import lamp_matched
    from .masks import lamp_azimuth_in_reference
    if any(r is None for r in regs[1:]):
        return {"skipped": "a scan has no registration"}
    if any(r.mirrored for r in regs[1:]):
        return {"skipped": "a mirrored scan"}
    az = [float(lamp_azimuth_deg)] + [lamp_azimuth_in_reference(lamp_azimuth_deg, r.matrix) for r in regs[1:]]
    turns = [0] + [(-int(r.rotation_k)) % 4 for r in regs[1:]]
    images, (h, w) = sample_images(sample, az, lamp_angle_deg, turns, px_per_texel=px_per_texel)
    names = [f"the sample under scan {i}'s lamp" for i in range(4)]
    try:
        found, _, _ = lamp_matched.register_series(images, names, lamp_azimuth_deg=lamp_azimuth_deg, cancel=cancel,
                                                   min_correlation=-np.inf, max_residual_px=np.inf,
                                                   threads=threads, px_per_texel=px_per_texel)
    except BTFCancelled:
        raise
    except (BTFError, cv2.error) as e:
        # A sample too small or too plain to register says nothing either way: no floor, and why.
        return {"failed": str(e).strip().splitlines()[-1][:300]}
    gx, gy = np.meshgrid(np.linspace(0.1, 0.9, 8) * (w - 1), np.linspace(0.1, 0.9, 8) * (h - 1))
    x, y = gx.ravel(), gy.ravel()
    scans = {}
    for k in (1, 2, 3):
        r = found[k]
        tx, ty = _turn_points(x, y, w, h, turns[k])
        if r.rotation_k != regs[k].rotation_k:
            # A sample too small or too plain to show its turn says nothing about the scans' shift.
            scans[k] = {"error_texels": None, "residual_texels": float(r.residual_px) / px_per_texel,
                        "fooled": False, "note": "found another quarter turn"}
            continue
        ox, oy = np.asarray(r.matrix) @ np.vstack([x, y, np.ones_like(x)])
        err = float(np.hypot(ox - tx, oy - ty).max()) / px_per_texel
        res = float(r.residual_px) / px_per_texel
        scans[k] = {"error_texels": err, "residual_texels": res, "fooled": bool(err > res)}
    return {"px_per_texel": px_per_texel, "sample_px": [w, h], "azimuths_deg": az, "scans": scans}


def floors_px(trial: dict, scan_px_per_texel: float) -> dict:
    """Scan index -> the least residual (reference pixels) the scans may report: the trial's error
    where the trial fooled the registration, else nothing."""
    out = {}
    for k, s in (trial.get("scans") or {}).items():
        if s["fooled"] and s["error_texels"] is not None:
            out[int(k)] = float(s["error_texels"]) * float(scan_px_per_texel)
    return out
