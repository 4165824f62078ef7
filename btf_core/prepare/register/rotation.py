"""The quarter turn (and mirror) between two scans: :func:`rotation_matrix`, :func:`find_rotation`."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .base import _ROTATION_SIDE, _check_image, _grey, _level_size, _pearson, _resize
from .features import _chromaticity
from .phase import _phase_shift
from .quality import _sample_interior


def rotation_matrix(shape, rotation_k: int, mirrored: bool = False) -> np.ndarray:
    """3x3 mapping pixel of ``np.rot90(np.fliplr(a) if mirrored else a, rotation_k)`` -> pixel of ``a``.

    Parameters
    ----------
    shape : tuple
        ``a.shape`` (only the first two entries are used).
    rotation_k : int
        As in ``np.rot90`` (counter-clockwise quarter turns); any integer.
    mirrored : bool

    Examples
    --------
    >>> a = np.arange(12).reshape(3, 4)
    >>> m = rotation_matrix(a.shape, 1, True)
    >>> b = np.rot90(np.fliplr(a), 1)
    >>> x, y = 2, 3                                 # a pixel of b
    >>> xa, ya, _ = (m @ [x, y, 1]).astype(int)
    >>> bool(b[y, x] == a[ya, xa])
    True
    """
    h, w = int(shape[0]), int(shape[1])
    m = np.eye(3)
    if mirrored:
        m = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]])
    for _ in range(int(rotation_k) % 4):
        # np.rot90 once: out[r, c] = in[c, w - 1 - r] for an input of width w.
        m = m @ np.array([[0.0, -1, w - 1], [1, 0, 0], [0, 0, 1]])
        h, w = w, h
    return m


def _orient(a: np.ndarray, k: int, mirrored: bool) -> np.ndarray:
    return np.ascontiguousarray(np.rot90(np.fliplr(a) if mirrored else a, k))


# ----------------------------------------------------------------------------------------------
# rotation search


def _align_candidate(f_ref, cand, interior):
    """Euclidean alignment of one candidate turn at the rotation level, and its NCC over the interior."""
    h, w = f_ref.shape
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-5)
    t, peak = _phase_shift(f_ref, cand)
    m = np.array([[1.0, 0, t[0]], [0, 1, t[1]]])
    try:
        _, me = cv2.findTransformECC(f_ref, cand, m.astype(np.float32), cv2.MOTION_EUCLIDEAN, crit, None, 3)
        # Only a small turn: ECC could otherwise slide towards another quarter turn.
        if (np.all(np.isfinite(me)) and abs(math.degrees(math.atan2(me[1, 0], me[0, 0]))) < 8.0
                and math.hypot(me[0, 2] - t[0], me[1, 2] - t[1]) < 0.1 * max(h, w)):
            m = me.astype(np.float64)
    except cv2.error:
        pass
    aligned = cv2.warpAffine(cand, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    valid = cv2.warpAffine(np.ones(cand.shape, np.uint8), m, (w, h),
                           flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP).astype(bool)
    sel = valid & interior
    ncc = _pearson(f_ref, aligned, sel) if sel.sum() >= 64 else -1.0
    return m, peak, ncc, float(valid.mean())


def _rotation_candidates(g_ref, g_img, allow_mirror, interior=None, chroma=None):
    """Score every quarter turn (and mirror) of ``g_img`` against ``g_ref``, best first.

    Each candidate's translation comes from phase correlation, refined by a Euclidean ECC at this
    level: two scans can differ by 3 degrees (1.5 each), which at the periphery of a fine print is
    several pixels and cost the right turn half its NCC (0.36 against 0.94 measured). The score is
    the NCC over ``interior`` (the sample away from its outline): over the whole overlap a square
    outline matches in every turn, and ECC refined a wrong turn of leather to 0.915, the right one
    to 0.911; over the interior they scored 0.1 and 0.9.

    ``chroma``: optional (reference, image) local contrasts of the chromaticity at the same level,
    aligned and scored the same way; a candidate keeps the better of the two. Under the opposite
    lamp the shading of a relief reverses: the right turn of a wrinkled leather (40 degree slopes)
    correlated at -0.21 in grey (wrong turns up to 0.10), and the grey alignment locked half a grain
    cell off; its chromaticity, which diffuse shading leaves alone, scored 0.21 (wrong turns 0.08).
    """
    h, w = g_ref.shape
    interior = np.ones((h, w), bool) if interior is None else interior
    out = []
    for mirrored in ((False, True) if allow_mirror else (False,)):
        for k in range(4):
            m, peak, ncc, frac = _align_candidate(g_ref, _orient(g_img, k, mirrored), interior)
            feature = "grey"
            if chroma is not None:
                m_c, peak_c, ncc_c, frac_c = _align_candidate(chroma[0], _orient(chroma[1], k, mirrored), interior)
                if ncc_c > ncc:
                    m, peak, ncc, frac, feature = m_c, peak_c, ncc_c, frac_c, "chromaticity"
            # An overlap of a sliver can correlate by chance; weight the score by how much overlaps.
            score = ncc * min(1.0, frac / 0.5)
            out.append({"k": k, "mirrored": mirrored, "matrix": m, "peak": peak, "ncc": ncc, "feature": feature,
                        "overlap": frac, "score": float(score)})
    out.sort(key=lambda c: -c["score"])
    return out


def _local_contrast(grey: np.ndarray, sigma: float = 8.0) -> np.ndarray:
    """Grey values with the local mean removed and divided by the local standard deviation.

    Zero local mean matters: gradient magnitude is high all over a textured sample and near zero
    on the lid, so its correlation rewards the sample's *outline*, which matches in every quarter
    turn of a square sample (measured: a wrong turn of leather scored 0.90, the right one 0.78).
    At this coarse scale the lamp's shading is largely averaged out and the albedo pattern stays.
    """
    b = cv2.GaussianBlur(grey, (0, 0), 1.0)
    d = b - cv2.GaussianBlur(b, (0, 0), sigma)
    s = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma))
    eps = 0.1 * float(np.percentile(s, 90)) + 1e-6
    return d / (s + eps)


def _rotation_level(ref_grey, img_grey, side=_ROTATION_SIDE, ref_rgb=None, img_rgb=None):
    """Local-contrast images of both scans at one common level, the reference's interior mask
    there, the two level sizes, and (for colour scans) the local contrasts of their chromaticity."""
    # One scale factor for both, so that the two downsampled images keep the same pixel pitch.
    factor = max(1.0, max(ref_grey.shape) / side)
    sr, si = _level_size(ref_grey.shape, factor), _level_size(img_grey.shape, factor)
    ref_l = _resize(ref_grey, sr)
    interior = _sample_interior(ref_l)
    if interior.mean() < 0.05:
        interior = None
    chroma = None
    if ref_rgb is not None and img_rgb is not None and ref_rgb.ndim == 3 and img_rgb.ndim == 3:
        # (r - b) / (r + g + b): one coordinate of the chromaticity, which shading (a factor) leaves alone
        red_blue = lambda a: np.subtract(*np.moveaxis(_chromaticity(a), -1, 0))  # noqa: E731
        chroma = (_local_contrast(_resize(red_blue(ref_rgb), sr)), _local_contrast(_resize(red_blue(img_rgb), si)))
    return _local_contrast(ref_l), _local_contrast(_resize(img_grey, si)), interior, sr, si, chroma


def find_rotation(reference, image, *, allow_mirror: bool = False) -> tuple[int, bool, float]:
    """Find the quarter turn (and mirror) that brings ``image`` into the orientation of ``reference``.

    Every candidate ``np.rot90(np.fliplr(image) if mirrored else image, k)`` is compared with the
    reference on downsampled (longer side at most 256 px), locally normalised grey images, whose
    coarse albedo pattern survives the lamp's changed direction: Hann-windowed phase correlation
    gives the translation, a Euclidean ECC refines it, and the candidate's score is the
    normalised cross-correlation (NCC) over the sample's interior (away from its outline, which
    matches in every turn of a square sample), scaled down when less than half of the reference
    overlaps.

    Parameters
    ----------
    reference, image : (H, W, 3) or (H, W) array_like
        Scans, values about [0, 1]; sizes may differ.
    allow_mirror : bool
        Also try the 4 mirrored candidates.

    Returns
    -------
    rotation_k : int in 0..3
        For ``np.rot90``; ``(-k) % 4`` for a sample turned k x 90 degrees clockwise.
    mirrored : bool
    score : float
        Score of the best candidate (1 is a perfect match; unrelated images score near 0; the
        right turn of the synthetic samples scored 0.42-1.0, the best wrong one 0.12-0.47).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.random((96, 80)).astype(np.float32), (0, 0), 2)
    >>> find_rotation(ref, np.rot90(ref, 3))[:2]
    (1, False)
    """
    ref_c = _check_image("reference", reference, "find_rotation")
    img_c = _check_image("image", image, "find_rotation")
    g_ref, g_img, interior, _, _, chroma = _rotation_level(_grey(ref_c), _grey(img_c), ref_rgb=ref_c, img_rgb=img_c)
    best = _rotation_candidates(g_ref, g_img, allow_mirror, interior, chroma)[0]
    return best["k"], best["mirrored"], float(best["score"])
