"""Coarse-to-fine affine ECC (``cv2.findTransformECC``) over a pyramid of features."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ...errors import BTFValueError
from .base import _COARSE_SIDE, _FEATURE_BORDER, _FINEST_ITERATIONS, _h, _level_size, _poll, _resize, _to_level
from .features import _feature


# ----------------------------------------------------------------------------------------------
# ECC


def _ecc_levels(shape, finest_side=None, coarse_side=_COARSE_SIDE):
    """Downsampling factors, coarse to fine: powers of two from a level whose longer side is
    about ``coarse_side`` down to 1, or to the first level with a side of at most ``finest_side``."""
    side = max(shape[:2])
    n = max(0, int(math.floor(math.log2(side / coarse_side))))
    finest = 0 if finest_side is None or side <= finest_side else int(math.ceil(math.log2(side / finest_side)))
    return [2.0 ** i for i in range(n, min(finest, n) - 1, -1)]


def _level_mask(sr, sc, m_l, ref_mask, cand_mask, border=_FEATURE_BORDER):
    """ECC's input mask at one level: the candidate's mask, the reference's carried into the
    candidate's frame, both without a ``border`` of pixels where the feature filters reflected
    the image edge (two crops of one texture then differ there; left in, they biased the scale
    of a 160 px test by 0.07 %)."""
    mask_l = np.zeros((sc[1], sc[0]), np.uint8)
    mask_l[border:-border, border:-border] = 1
    if cand_mask is not None:
        mask_l &= (_resize(cand_mask.astype(np.float32), sc) > 0.99).astype(np.uint8)
    rm = np.zeros((sr[1], sr[0]), np.uint8)
    rm[border:-border, border:-border] = 1
    if ref_mask is not None:
        rm &= (_resize(ref_mask.astype(np.float32), sr) > 0.99).astype(np.uint8)
    # ECC (OpenCV 4) masks only its input image: carry the reference's mask into the
    # candidate's frame with the current estimate.
    mask_l &= cv2.warpAffine(rm, m_l[:2], sc, flags=cv2.INTER_NEAREST, borderValue=0)
    return mask_l


def _ecc_level(ref_img, cand_img, m, factor, kind, ref_mask, cand_mask, iterations, motion=cv2.MOTION_AFFINE):
    """One ECC run at 1/factor resolution. ``m``: 3x3 full-resolution reference -> candidate.
    Returns the refined full-resolution matrix and ECC's correlation coefficient."""
    sr, sc = _level_size(ref_img.shape, factor), _level_size(cand_img.shape, factor)
    lr, lc = _to_level(ref_img.shape, sr), _to_level(cand_img.shape, sc)
    ref_l, cand_l = _feature(_resize(ref_img, sr), kind), _feature(_resize(cand_img, sc), kind)
    m_l = lc @ m @ np.linalg.inv(lr)
    mask_l = _level_mask(sr, sc, m_l, ref_mask, cand_mask)
    if mask_l.sum() < 64:
        raise BTFValueError(f"register: only {int(mask_l.sum())} usable pixels at ECC level 1/{factor:g}; "
                            f"the mask or the overlap is too small")
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), 1e-6 if factor > 1 else 1e-5)
    try:
        # Gradient features are already smoothed; the print's grey values get ECC's own 5 x 5.
        cc, w2 = cv2.findTransformECC(ref_l, cand_l, m_l[:2].astype(np.float32), motion, crit,
                                      mask_l, 5 if kind == "intensity" else 3)
    except cv2.error as exc:
        raise BTFValueError(f"register: ECC did not converge at level 1/{factor:g} ({kind}, "
                            f"{sr[0]}x{sr[1]} px): {str(exc).strip().splitlines()[-1]}") from None
    return np.linalg.inv(lc) @ _h(w2) @ lr, float(cc)


def _ecc_pyramid(ref_img, cand_img, m0, *, kind, levels, ref_mask=None, cand_mask=None, cancel=None,
                 finest_iterations=_FINEST_ITERATIONS):
    """Coarse-to-fine affine ECC from ``m0`` (3x3 reference -> candidate pixel, full resolution)
    over the downsampling factors ``levels``. Returns the matrix and ECC's cc per level."""
    m = _h(m0)
    ccs = []
    for li, factor in enumerate(levels):
        _poll(cancel)
        # From the level above, full resolution converges in a few steps (measured: the error at
        # 2688 px was the same after 5 and 20), and each step there costs ~0.3 s.
        iters = finest_iterations if (li > 0 and li == len(levels) - 1 and factor == 1.0) else 60
        m, cc = _ecc_level(ref_img, cand_img, m, factor, kind, ref_mask, cand_mask, iters)
        ccs.append(cc)
    return m, ccs
