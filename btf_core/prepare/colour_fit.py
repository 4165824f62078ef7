"""Colour correction of flatbed scans from the six grey patches of a ColorChecker (docs/method.md 3, eq. 2).

The scanner's raw values ``I`` in [0, 1] are made linear per channel ``c`` by

    I_cc = ((I - o(c)) * m(c)) ** gamma(c)

with ``o, m, gamma`` fitted so that the corrected grey patches (Black, N3.5, N5, N6.5, N8, White) match
known reflectances. Two references are shipped; record which was used (:attr:`ResponseFit.reference`):

* ``"paper"``: Steinhausen et al. 2015's reflectances, 3.10 ... 94.76 %, the default for reproduction.
* ``"colour-science-2014"``: Y of the grey row of colour-science's
  ``CCS_COLOURCHECKERS["ColorChecker24 - After November 2014"]`` (xyY, D50; colour-science 0.4.6).

After correction RGB is *linear* reflectance; :func:`lab_lightness` turns it into CIE L* without a
second sRGB decode (docs/sources.md, scanner photometry 4).

Examples
--------
>>> from btf_core.synth.scanner import ScannerModel, colorchecker_scan
>>> scan = colorchecker_scan(ScannerModel(dpi=100), seed=0)
>>> patches = find_grey_patches(scan.image)
>>> fit = fit_response(patches.means)
>>> fit.reference, [round(float(x), 2) for x in fit.gamma]
('paper', [1.71, 1.83, 1.89])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from ..errors import BTFValueError

#: Grey-row reflectances (fractions) Black, N3.5, N5, N6.5, N8, White used by the paper (docs/method.md 3).
PAPER_GREYS = (0.0310, 0.0911, 0.1954, 0.3720, 0.6090, 0.9476)

#: The same patches: Y (fractions, D50) of patches 24 ... 19 of colour-science 0.4.6
#: ``colour.CCS_COLOURCHECKERS["ColorChecker24 - After November 2014"]`` ("black 2 (1.5 D)" ...
#: "white 9.5 (.05 D)"). Constants rather than an import: colour-science is not a runtime dependency.
COLOURCHECKER_2014 = (0.031513194308909767, 0.088172348283934374, 0.19062287543564713,
                      0.36486520663067878, 0.58997097019212041, 0.88069032027694327)

#: Reference name -> reflectances Black..White; ``fit_response(reference_name=...)`` looks names up here.
REFERENCES = {"paper": PAPER_GREYS, "colour-science-2014": COLOURCHECKER_2014}

GREY_PATCH_NAMES = ("Black", "N3.5", "N5", "N6.5", "N8", "White")

#: Rec. 709 / sRGB luminance weights of linear R, G, B (D65).
LUMA_709 = (0.2126, 0.7152, 0.0722)

#: Search box and start of the eq. 2 fit (docs/sources.md, scanner photometry 4).
FIT_BOUNDS = ((-0.2, 0.1, 0.2), (0.5, 5.0, 5.0))
FIT_X0 = (0.0, 1.0, 2.2)

#: A fit whose worst patch is further than this from its reference (CIE L*) comes with a warning.
WARN_DL = 2.0


# ----------------------------------------------------------------------------------------------
# CIE lightness


def lightness(Y) -> np.ndarray:
    """CIE 1976 L* of relative luminance ``Y`` (white = 1): ``116 f(Y) - 16``.

    Parameters
    ----------
    Y : array_like
        Relative luminance, any shape; 1 is the reference white.

    Returns
    -------
    ndarray of float64, same shape
        L* in [0, 100] for Y in [0, 1] (negative Y follows the linear segment below 0).

    Examples
    --------
    >>> round(float(lightness(0.1912)), 3)
    50.827
    """
    Y = np.asarray(Y, dtype=np.float64)
    eps = 216.0 / 24389.0  # (6/29)^3: CIE's exact break point, where both branches meet with equal slope
    kappa = 24389.0 / 27.0
    cube = np.cbrt(np.maximum(Y, eps))
    return np.where(Y > eps, 116.0 * cube - 16.0, kappa * Y)


def lab_lightness(linear_rgb) -> np.ndarray:
    """CIELAB L* of *linear* RGB with sRGB / Rec. 709 primaries and a D65 white.

    ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` and ``L* = 116 f(Y) - 16``. The input is linear reflectance
    (the output of :func:`apply_correction`); it is **not** sRGB-decoded again, which is what
    ``skimage.color.rgb2lab`` would do (it gives L* = 20.2 instead of 50.8 for Y = 0.19). Identical to
    ``colour.XYZ_to_Lab(colour.RGB_to_XYZ(rgb, "sRGB", apply_cctf_decoding=False))[..., 0]``.

    Parameters
    ----------
    linear_rgb : array_like, shape (..., 3)
        Linear RGB, white = (1, 1, 1).

    Returns
    -------
    ndarray of float64, shape (...)
        L* (0 black, 100 white).

    Examples
    --------
    >>> round(float(lab_lightness([0.1912, 0.1912, 0.1912])), 3)
    50.827
    """
    rgb = np.asarray(linear_rgb, dtype=np.float64)
    if rgb.ndim < 1 or rgb.shape[-1] != 3:
        raise BTFValueError(f"lab_lightness: input of shape {rgb.shape}; expected (..., 3) linear RGB")
    return lightness(rgb @ np.asarray(LUMA_709))


# ----------------------------------------------------------------------------------------------
# finding the grey patches


@dataclass
class PatchMeasurement:
    """The six grey patches found in a scan, ordered dark to light.

    Attributes
    ----------
    boxes : list of 6 (row0, row1, col0, col1)
        Half-open pixel index ranges of each patch's interior (the central part, away from edge blur),
        Black first.
    means, stds : (6, 3) float64 ndarray
        Mean and standard deviation of each channel inside each box, in the image's units scaled to
        [0, 1] (integer images are divided by their dtype's maximum).
    order : str
        ``"dark to light"``.
    axis : str
        ``"horizontal"`` or ``"vertical"``: the direction of the row in the image.
    inferred : tuple of 6 bool
        Patches that had no visible edge against the card (e.g. Black on a black card) and were
        placed from the row's spacing, then confirmed by their contrast against the card next to them.
    source : str or None
        The file or name given to :func:`find_grey_patches`.
    """

    boxes: list
    means: np.ndarray
    stds: np.ndarray
    order: str = "dark to light"
    axis: str = "horizontal"
    inferred: tuple = (False,) * 6
    source: str | None = None

    def to_json(self) -> dict:
        return {"boxes": [list(map(int, b)) for b in self.boxes], "means": self.means.tolist(),
                "stds": self.stds.tolist(), "order": self.order, "axis": self.axis,
                "inferred": [bool(x) for x in self.inferred], "source": self.source,
                "box_convention": "(row0, row1, col0, col1), half-open pixel index ranges"}


def _as_image(image, source):
    """(H, W, 3) float64 in [0, 1] and a name for messages."""
    if isinstance(image, (str, Path)):
        from ..imageio import read_image
        source = str(image) if source is None else source
        image, _ = read_image(image)
    a = np.asarray(image)
    name = source or "image"
    if a.dtype.kind in "ui":
        a = a.astype(np.float64) / np.iinfo(a.dtype).max
    elif a.dtype.kind == "b" or a.dtype.kind not in "f":
        raise BTFValueError(f"{name}: pixel type {a.dtype}; expected an integer or float image")
    a = a.astype(np.float64, copy=False)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise BTFValueError(f"{name}: image of shape {a.shape}; expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)")
    if a.shape[2] in (1, 2):  # grey (+ alpha): one response for all three channels
        a = np.repeat(a[:, :, :1], 3, axis=2)
    a = a[:, :, :3]
    if min(a.shape[:2]) < 16:
        raise BTFValueError(f"{name}: image of {a.shape[1]} x {a.shape[0]} pixels; too small to hold six patches")
    if not np.all(np.isfinite(a)):
        raise BTFValueError(f"{name}: the image has NaN or infinite values")
    return a, name


def _filter_gains(sigma):
    """Noise gain (per component) and unit-step peak of the smoothed Sobel gradient."""
    r = int(math.ceil(4 * sigma)) + 4
    d = np.zeros((2 * r + 1, 2 * r + 1))
    d[r, r] = 1.0
    gx = ndimage.sobel(ndimage.gaussian_filter(d, sigma), axis=1) / 8.0
    step = np.zeros_like(d)
    step[:, r:] = 1.0
    sx = ndimage.sobel(ndimage.gaussian_filter(step, sigma), axis=1) / 8.0
    return float(np.sqrt(np.sum(gx ** 2))), float(np.max(np.abs(sx[r])))


@dataclass
class _Blob:
    cy: float
    cx: float
    h: int
    w: int
    area: int


@dataclass
class _Region:
    box: tuple  # (row0, row1, col0, col1)
    area: int
    kind: str  # "square" (a candidate patch), "elongated", "hollow" (a frame: card, lid), "small"


def _candidates(g, name):
    """Flat, square, filled regions of the grey image ``g``, and every flat region seen (for messages)."""
    H, W = g.shape
    # Noise from second differences: edges are rare, so their median absolute value is the noise's.
    d2 = g[:, 2:] - 2 * g[:, 1:-1] + g[:, :-2]
    noise = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    sigma = 1.5
    gain, peak = _filter_gains(sigma)
    gs = ndimage.gaussian_filter(g, sigma)
    grad = np.hypot(ndimage.sobel(gs, axis=0), ndimage.sobel(gs, axis=1)) / 8.0
    lo, hi = np.percentile(g, (0.5, 99.5))
    if hi - lo <= 1e-6:
        raise BTFValueError(f"{name}: the image is flat (values {lo:.4g} ... {hi:.4g}); expected grey patches")
    if hi - lo <= 20 * noise:
        raise BTFValueError(f"{name}: the image is mostly noise (values {lo:.4g} ... {hi:.4g}, noise {noise:.3g}); "
                            f"expected uniform grey patches")
    # 5 sigma of Rayleigh-distributed noise gradients leaves almost no holes in a patch; the floor
    # (a 1 % step) keeps paper texture and faint card/patch edges from splitting regions: patches
    # with no clear edge are found from the row's spacing instead (_extend).
    thresh = max(5.0 * noise * gain, 0.01 * (hi - lo) * peak)
    labels, n = ndimage.label(grad < thresh)
    min_area = max(36.0, 5e-4 * H * W)
    blobs, regions = [], []
    kinds = np.zeros(n + 1, np.uint8)  # per label: 0 noise speck, 1 flat but rejected, 2 candidate
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        (r0, r1), (c0, c1) = (sl[0].start, sl[0].stop), (sl[1].start, sl[1].stop)
        h, w = r1 - r0, c1 - c0
        if h * w < min_area:
            continue
        # Regions touching the border are kept: in a tight crop every patch touches it, and the lid
        # or card reaching out of the picture is a frame or of another size, which the tests below
        # and the row's size check reject.
        own = labels[sl] == k
        filled = ndimage.binary_fill_holes(own)
        area = int(filled.sum())
        # A card or lid framing other regions is solid once filled: its own pixels give it away.
        hollow = area < 0.7 * h * w or own.sum() < 0.7 * area
        kind = ("small" if area < min_area else "elongated" if max(h, w) > 1.5 * min(h, w)
                else "hollow" if hollow else "square")
        regions.append(_Region((r0, r1, c0, c1), area, kind))
        kinds[k] = 2 if kind == "square" else 1
        if kind != "square":
            continue
        yy, xx = np.nonzero(filled)
        blobs.append(_Blob(r0 + float(yy.mean()), c0 + float(xx.mean()), h, w, area))
    return blobs, noise, (labels, kinds, regions, min_area)


def _rows(blobs):
    """Groups of similar blobs aligned along x or y and evenly spaced: (axis, blobs sorted along it)."""
    groups = []
    for seed in blobs:
        size = math.sqrt(seed.area)
        for axis in (0, 1):  # 0: row runs along x (horizontal), 1: along y
            cross = (lambda b: b.cy) if axis == 0 else (lambda b: b.cx)
            along = (lambda b: b.cx) if axis == 0 else (lambda b: b.cy)
            members = [b for b in blobs if abs(math.sqrt(b.area) / size - 1) < 0.3
                       and abs(cross(b) - cross(seed)) < 0.3 * size]
            members.sort(key=along)
            if len(members) < 2:
                groups.append((axis, members))
                continue
            pos = np.array([along(b) for b in members])
            diffs = np.diff(pos)
            pitch = float(np.median(diffs))
            # Split at gaps (other objects in line further away), keep the run holding the seed.
            run, runs = [members[0]], []
            for b, dd in zip(members[1:], diffs):
                if dd > 1.3 * pitch:
                    runs.append(run)
                    run = []
                run.append(b)
            runs.append(run)
            run = next(r for r in runs if seed in r)
            groups.append((axis, run))
    return groups


def _box_stats(img, g, cy, cx, half):
    r0, r1 = int(round(cy - half)), int(round(cy + half)) + 1
    c0, c1 = int(round(cx - half)), int(round(cx + half)) + 1
    H, W = g.shape
    if r0 < 0 or c0 < 0 or r1 > H or c1 > W or r1 <= r0 or c1 <= c0:
        return None
    return (r0, r1, c0, c1), g[r0:r1, c0:c1]


def _extend(img, g, axis, run, noise, n_max):
    """Patches at either end of the row that have no visible edge, placed from the spacing and kept
    when they differ significantly from the card in the gap next to them. Returns (centres, inferred)."""
    along = [(b.cx if axis == 0 else b.cy) for b in run]
    cross = [(b.cy if axis == 0 else b.cx) for b in run]
    size = float(np.median([math.sqrt(b.area) for b in run]))
    if len(run) >= 2:
        pitch = float(np.median(np.diff(along)))
        # Least-squares slope written out: polyfit warns (rank) on a pair of blobs at one position.
        da = np.asarray(along) - np.mean(along)
        slope = float(da @ (np.asarray(cross) - np.mean(cross)) / (da @ da)) if da @ da > 1e-9 else 0.0
    else:
        return [(a, c) for a, c in zip(along, cross)], [False] * len(run)
    centres = [(a, c) for a, c in zip(along, cross)]
    inferred = [False] * len(run)
    gap = pitch - size
    H, W = g.shape
    lim = (W, H) if axis == 0 else (H, W)
    stds = [float(np.std(_box_stats(img, g, *(c[::-1] if axis == 0 else c), 0.25 * size)[1]))
            for c in centres]
    while len(centres) < n_max and gap >= 4:  # no card to compare with between touching patches
        accepted = []
        for end in (0, -1):
            step = -pitch if end == 0 else pitch
            a = centres[end][0] + step
            c = centres[end][1] + slope * step
            # The whole predicted patch must be in the picture.
            if not (size / 2 <= a <= lim[0] - 1 - size / 2 and size / 2 <= c <= lim[1] - 1 - size / 2):
                continue
            yx = (c, a) if axis == 0 else (a, c)
            inside = _box_stats(img, g, *yx, 0.3 * size)
            if inside is None:
                continue
            vals = inside[1]
            # The card between the predicted patch and its neighbour (central part of the gap).
            gm = a - step / 2.0  # gap centre, along the row
            half_gap = max(1.0, 0.2 * gap)  # the flat regions' gap includes the edges' blur
            lo_a, hi_a = int(round(gm - half_gap)), int(round(gm + half_gap)) + 1
            lo_c, hi_c = int(round(c - 0.4 * size)), int(round(c + 0.4 * size)) + 1
            ring = g[lo_c:hi_c, lo_a:hi_a] if axis == 0 else g[lo_a:hi_a, lo_c:hi_c]
            if ring.size < 4:
                continue
            # Neighbouring pixels of a scan are correlated (optics, demosaicing): count 1 in 9 as independent.
            se = math.sqrt(vals.var() / (vals.size / 9.0) + ring.var() / (ring.size / 9.0))
            contrast = abs(float(vals.mean()) - float(ring.mean()))
            spread = 3.0 * max(float(np.median(stds)), noise)
            uniform = vals.std() <= spread and ring.std() <= spread
            if uniform and contrast > max(5.0 * se, 0.25 * noise):
                accepted.append((end, (a, c), float(vals.std())))
        if not accepted:
            break
        for end, ac, sd in accepted:
            if end == 0:
                centres.insert(0, ac)
                inferred.insert(0, True)
                stds.insert(0, sd)
            else:
                centres.append(ac)
                inferred.append(True)
                stds.append(sd)
    return centres, inferred



def _on_line(centres, run, axis, size):
    """Centres moved onto the straight, evenly stepped line that fits them best, and (excess, raw
    positions along the row): excess > 0 when a centre lies further from its place than allowed.

    A patch whose flat region runs on into card of its own brightness (Black on a black card in a
    tight crop) has its centre shifted by up to half of that extension: it is tolerated, and the
    robust (Theil-Sen) line keeps it from moving the others."""
    a = np.array([c[0] for c in centres], dtype=np.float64)
    c = np.array([c[1] for c in centres], dtype=np.float64)
    if len(a) < 3:
        return centres, (0.0, a)
    pitch = float(np.median(np.diff(a)))
    idx = np.round((a - a[0]) / pitch)
    i, j = np.triu_indices(len(a), 1)
    ok = idx[j] != idx[i]
    slope_a = float(np.median((a[j] - a[i])[ok] / (idx[j] - idx[i])[ok]))
    slope_c = float(np.median((c[j] - c[i])[ok] / (idx[j] - idx[i])[ok]))
    fa = float(np.median(a - slope_a * idx)) + slope_a * idx
    fc = float(np.median(c - slope_c * idx)) + slope_c * idx
    ext = {round(b.cx if axis == 0 else b.cy, 6): (b.w if axis == 0 else b.h) for b in run}
    med = float(np.median(list(ext.values())))
    tol = np.array([0.15 * size + max(0.0, ext.get(round(v, 6), med) - med) / 2.0 for v in a])
    excess = float(np.max(np.abs(a - fa) - tol))
    return [(float(x), float(y)) for x, y in zip(fa, fc)], (max(excess, 0.0), a)


def _centre_means(img, centres, axis, size):
    """(k, 3) channel means of the central part of each patch."""
    out = []
    for al, cr in centres:
        yx = (cr, al) if axis == 0 else (al, cr)
        half = max(1.0, 0.2 * size)
        r0, c0 = max(0, int(round(yx[0] - half))), max(0, int(round(yx[1] - half)))
        r1, c1 = int(round(yx[0] + half)) + 1, int(round(yx[1] + half)) + 1
        px = img[r0:r1, c0:c1].reshape(-1, 3)
        out.append(px.mean(axis=0) if px.size else np.full(3, np.nan))
    return np.array(out)


def _seen_text(seen, limit=8):
    """What the flat-region search saw, for messages: counts by kind and the largest sizes (W x H px)."""
    _, _, regions, min_area = seen
    if not regions:
        return f"no flat region of at least {min_area:.0f} px"
    parts = [f"{len(regions)} flat region{'s' if len(regions) != 1 else ''} of at least {min_area:.0f} px"]
    for kind, label in (("square", "square"), ("elongated", "elongated"), ("hollow", "frame-like"),
                        ("small", "too small once filled")):
        rs = sorted((r for r in regions if r.kind == kind), key=lambda r: -r.area)
        if not rs:
            continue
        sizes = ", ".join(f"{r.box[3] - r.box[2]}x{r.box[1] - r.box[0]}" for r in rs[:limit])
        more = f", +{len(rs) - limit} more" if len(rs) > limit else ""
        parts.append(f"{len(rs)} {label} ({sizes}{more} px)")
    return "; ".join(parts)


def _write_debug(debug_dir, g, seen, name, row=None):
    """Write the diagnostic picture (see :func:`find_grey_patches`); returns its path or None."""
    if debug_dir is None:
        return None
    from ..imageio import write_image
    labels, kinds, _, _ = seen
    lo, hi = np.percentile(g, (0.5, 99.5))
    base = np.clip((g - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = np.repeat(base[:, :, None], 3, axis=2) * 0.8
    kind = kinds[labels]
    edge = np.zeros(labels.shape, bool)
    edge[:-1] |= labels[:-1] != labels[1:]
    edge[1:] |= labels[:-1] != labels[1:]
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[:, 1:] |= labels[:, :-1] != labels[:, 1:]
    rgb[edge & (kind == 1)] = (0.2, 0.4, 1.0)
    rgb[edge & (kind == 2)] = (0.1, 1.0, 0.2)
    if row is not None:
        axis, centres, size = row
        H, W = g.shape
        for al, cr in centres:
            y, x = (cr, al) if axis == 0 else (al, cr)
            h = 0.5 * size
            r0, r1 = int(np.clip(round(y - h), 0, H - 1)), int(np.clip(round(y + h), 0, H - 1))
            c0, c1 = int(np.clip(round(x - h), 0, W - 1)), int(np.clip(round(x + h), 0, W - 1))
            for rr in (r0, r1):
                rgb[rr, c0:c1 + 1] = (1.0, 0.1, 0.1)
            for cc in (c0, c1):
                rgb[r0:r1 + 1, cc] = (1.0, 0.1, 0.1)
    folder = Path(debug_dir)
    folder.mkdir(parents=True, exist_ok=True)
    stem = Path(name).stem if name and name != "image" else "colorchecker"
    return str(write_image(folder / f"{stem}_candidates.png", rgb, dtype="uint8"))


def find_grey_patches(image, *, n: int = 6, inset: float = 0.25, source: str | None = None,
                      debug_dir=None) -> PatchMeasurement:
    """Find the grey patches of a scanned ColorChecker grey row and measure them.

    The patches must lie in one row, horizontal or vertical, in either direction, on a card or
    background of any brightness, or cropped tightly so that they touch the image's border; other
    rows of a whole chart may be in the picture (the grey row is the one whose channels all rise
    together along it, the least coloured such row). They are returned sorted by brightness, Black first. Patches are
    flat regions bounded by edges; a patch with no visible edge against the card (Black on a black
    card, White on a white one) is placed from the row's spacing and kept when its mean differs
    significantly from the card next to it.

    Parameters
    ----------
    image : (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) array, or a path
        The raw scan, float in [0, 1] or integer (divided by its dtype's maximum); a path is read with
        :func:`btf_core.imageio.read_image`. Alpha is ignored, grey is used for all channels.
    n : int
        Number of patches expected (6 for the grey row).
    inset : float
        Each box leaves this fraction of the patch's width on each side, away from edge blur and
        misregistration: 0.25 measures the central half.
    source : str, optional
        Name of the file for error messages (default: the path, or "image").
    debug_dir : path, optional
        Folder (created) that receives ``<name>_candidates.png``: the image with every flat region
        outlined (green: square candidates, blue: rejected) and the chosen row's patches in red.
        Written on failure as on success; a failure's message names it.

    Returns
    -------
    PatchMeasurement

    Raises
    ------
    BTFValueError
        When not exactly ``n`` evenly spaced patches are found (the message lists the flat regions
        seen and their sizes), when their brightness does not rise monotonically along the row, or
        when a patch is too non-uniform to be a grey patch.

    Examples
    --------
    >>> from btf_core.synth.scanner import ScannerModel, colorchecker_scan
    >>> scan = colorchecker_scan(ScannerModel(dpi=100), seed=0)
    >>> p = find_grey_patches(np.rot90(scan.image))
    >>> p.axis, len(p.boxes), bool(np.all(np.diff(p.means.mean(axis=1)) > 0))
    ('vertical', 6, True)
    """
    img, name = _as_image(image, source)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise BTFValueError(f"find_grey_patches: n = {n!r}; expected an integer >= 2")
    if not (0.0 <= float(inset) < 0.5):
        raise BTFValueError(f"find_grey_patches: inset = {inset!r}; expected 0 <= inset < 0.5")
    g = img.mean(axis=2)
    blobs, noise, seen = _candidates(g, name)

    def failed(what, expected, row=None):
        where = _write_debug(debug_dir, g, seen, name, row)
        note = f"; candidates marked in {where}" if where else ""
        return BTFValueError(f"{name}: {what} (seen: {_seen_text(seen)}{note}); expected {expected}")

    if not blobs:
        raise failed("no uniform square patches found", f"{n} grey patches in a row")
    best = None
    for axis, run in _rows(blobs):
        # Up to n + 1, so that a seventh patch is an error rather than silently left out.
        centres, inferred = _extend(img, g, axis, run, noise, n + 1)
        size = float(np.median([math.sqrt(b.area) for b in run]))
        centres, off_line = _on_line(centres, run, axis, size)
        vals = _centre_means(img, centres, axis, size)
        # A chart's other rows are six evenly spaced squares too: the grey row is the one whose
        # channels all rise (or all fall) together along it, and the least coloured among those.
        d = np.diff(vals, axis=0)
        monotonic = len(centres) >= 2 and bool(np.all(d > 0) or np.all(d < 0))
        chroma = float(np.mean(np.ptp(vals, axis=1)))
        key = (len(centres) == n, monotonic, -abs(len(centres) - n), -chroma)
        if best is None or key > best[0]:
            best = (key, axis, centres, inferred, size, off_line)
    _, axis, centres, inferred, size, off_line = best
    found = len(centres)
    axis_name = "horizontal" if axis == 0 else "vertical"
    row = (axis, centres, size)
    if found != n:
        hint = (" (a patch as dark or as light as the card around it cannot be told from it)"
                if found == n - 1 else "")
        raise failed(f"found {found} grey patches in a {axis_name} row ({sum(inferred)} without a visible edge)",
                     f"{n}{hint}", row)
    # Even spacing: the centres must lie on a line at equal steps (a stray square in line fails).
    if off_line[0] > 0:
        raise failed(f"the {n} patches found are not evenly spaced along the row (centres "
                     f"{np.round(off_line[1], 1).tolist()} px)", "a ColorChecker grey row", row)
    if debug_dir is not None:
        _write_debug(debug_dir, g, seen, name, row)
    idx = np.arange(n)
    half = (0.5 - float(inset)) * size
    boxes, means, stds = [], [], []
    for (al, cr) in centres:
        yx = (cr, al) if axis == 0 else (al, cr)
        st = _box_stats(img, g, *yx, half)
        if st is None:
            raise BTFValueError(f"{name}: a patch at pixel {tuple(round(v) for v in yx[::-1])} reaches out of the image")
        r0, r1, c0, c1 = st[0]
        boxes.append(st[0])
        px = img[r0:r1, c0:c1].reshape(-1, 3)
        means.append(px.mean(axis=0))
        stds.append(px.std(axis=0))
    means, stds = np.array(means), np.array(stds)
    grey = means.mean(axis=1)
    order = np.argsort(grey)
    if not (np.array_equal(order, idx) or np.array_equal(order, idx[::-1])):
        raise BTFValueError(f"{name}: patch brightness {np.round(grey, 4).tolist()} does not rise monotonically "
                            f"along the row; expected the grey row Black ... White")
    means, stds = means[order], stds[order]
    boxes = [boxes[i] for i in order]
    inferred = tuple(bool(inferred[i]) for i in order)
    if np.any(np.diff(means, axis=0) <= 0):
        bad = int(np.argmin(np.diff(means, axis=0).min(axis=1)))
        raise BTFValueError(f"{name}: channel means of patches {bad} and {bad + 1} (dark to light) "
                            f"{np.round(means[bad], 4).tolist()}, {np.round(means[bad + 1], 4).tolist()} do not rise "
                            f"in every channel; expected neutral grey patches")
    # Non-uniform: a patch's spread must be small against the step to its neighbours.
    step = np.diff(means.mean(axis=1)).min()
    spread = stds.mean(axis=1)
    if np.max(spread) > 0.25 * step:
        i = int(np.argmax(spread))
        raise BTFValueError(f"{name}: patch {i} (dark to light) is not uniform: standard deviation "
                            f"{spread[i]:.4g} against a step of {step:.4g} between patches; expected flat grey patches")
    return PatchMeasurement(boxes, means, stds, "dark to light", axis_name, inferred, source)


# ----------------------------------------------------------------------------------------------
# fitting eq. 2


@dataclass
class ResponseFit:
    """Result of :func:`fit_response`.

    Attributes
    ----------
    offset, gain, gamma : (3,) float64 ndarray
        o, m, gamma of eq. 2 for R, G, B.
    reference : str
        Name of the reflectances fitted to (a key of :data:`REFERENCES` or ``"custom"``).
    reflectances : (6, 3) float64 ndarray
        The reference reflectances per patch and channel (fractions).
    residual_dL : (6,) float64 ndarray
        Per patch, L* of the corrected grey (Y from linear Rec. 709 RGB) minus L* of the reference.
    residual_dL_rgb : (6, 3) float64 ndarray
        Per patch and channel, L* of the corrected channel minus L* of its reference.
    max_dL : float
        Largest ``|residual_dL_rgb|``.
    warning : str or None
        Text when ``max_dL > 2`` or a parameter ended on its bound; None otherwise.
    space : str
        Residual space of the fit, ``"log"`` or ``"lightness"``.
    """

    offset: np.ndarray
    gain: np.ndarray
    gamma: np.ndarray
    reference: str
    reflectances: np.ndarray
    residual_dL: np.ndarray
    residual_dL_rgb: np.ndarray
    max_dL: float
    warning: str | None = None
    space: str = "log"
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"method": "colorchecker", "equation": "I_cc = ((I - o) * m) ** gamma",
                "offset": self.offset.tolist(), "gain": self.gain.tolist(), "gamma": self.gamma.tolist(),
                "reference": self.reference, "reflectances": self.reflectances.tolist(),
                "residual_dL": self.residual_dL.tolist(), "residual_dL_rgb": self.residual_dL_rgb.tolist(),
                "max_dL": float(self.max_dL), "warning": self.warning, "space": self.space, **self.extra}


def _reference(reflectances, reference_name, n):
    if reflectances is None:
        name = "paper" if reference_name is None else str(reference_name)
        if name not in REFERENCES:
            raise BTFValueError(f"reference = {name!r}; expected one of {', '.join(REFERENCES)}")
        refl = np.asarray(REFERENCES[name], dtype=np.float64)
    else:
        refl = np.asarray(reflectances, dtype=np.float64)
        match = [k for k, v in REFERENCES.items() if refl.ndim == 1 and refl.shape == (len(v),)
                 and np.allclose(refl, v, rtol=0, atol=1e-12)]
        if reference_name is None:
            name = match[0] if match else "custom"
        else:
            name = str(reference_name)
            if name in REFERENCES and name not in match:
                raise BTFValueError(f"reference_name = {name!r} but the reflectances given are not its values "
                                    f"{REFERENCES[name]}; pass reference_name='custom' for others")
    if refl.ndim == 1:
        refl = np.repeat(refl[:, None], 3, axis=1)
    if refl.shape != (n, 3) or not np.all(np.isfinite(refl)) or np.any(refl <= 0) or np.any(refl > 1.5):
        raise BTFValueError(f"reflectances of shape {refl.shape}: {np.round(refl, 4).tolist()}; "
                            f"expected {n} (or {n} x 3) fractions in (0, 1.5]")
    return refl, name


def _model(v, o, m, g):
    return np.maximum((v - o) * m, 0.0) ** g


def fit_response(means, reflectances=None, reference_name: str | None = None, *, space: str = "log") -> ResponseFit:
    """Fit eq. 2, ``I_cc = ((I - o) m) ** gamma``, per channel to the grey patches.

    Least squares (``scipy.optimize.least_squares``, trust-region reflective) within
    o in [-0.2, 0.5], m in [0.1, 5], gamma in [0.2, 5], from (0, 1, 2.2). Residuals are taken in
    log reflectance (default) or CIE L*, not linearly: linear residuals give the 3 % Black patch almost
    no weight.

    Parameters
    ----------
    means : (6, 3) array_like
        Raw patch means in [0, 1], Black ... White (:attr:`PatchMeasurement.means`).
    reflectances : (6,) or (6, 3) array_like, optional
        Reference reflectances (fractions), Black ... White. Default: ``REFERENCES[reference_name]``.
    reference_name : str, optional
        ``"paper"`` (default) or ``"colour-science-2014"``, or a label for ``reflectances`` (when
        omitted, a known reference is recognised from its values, anything else is ``"custom"``).
    space : {"log", "lightness"}
        Residual space.

    Returns
    -------
    ResponseFit
        ``warning`` is set when a patch is more than 2 L* from its reference.

    Examples
    --------
    >>> raw = np.repeat(np.array(PAPER_GREYS)[:, None], 3, axis=1) ** (1 / 2.0) / 1.1 + 0.02
    >>> f = fit_response(raw)
    >>> np.round(f.offset, 3).tolist(), np.round(f.gain, 3).tolist(), np.round(f.gamma, 3).tolist()
    ([0.02, 0.02, 0.02], [1.1, 1.1, 1.1], [2.0, 2.0, 2.0])
    """
    v = np.asarray(means, dtype=np.float64)
    if v.ndim == 1:
        v = np.repeat(v[:, None], 3, axis=1)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4 or not np.all(np.isfinite(v)):
        raise BTFValueError(f"fit_response: means of shape {v.shape}; expected (6, 3) finite raw patch means")
    n = v.shape[0]
    refl, name = _reference(reflectances, reference_name, n)
    if space not in ("log", "lightness"):
        raise BTFValueError(f"fit_response: space = {space!r}; expected 'log' or 'lightness'")
    eps = 1e-6
    params = np.zeros((3, 3))
    at_bound = []
    for c in range(3):
        vc, rc = v[:, c], refl[:, c]
        if space == "log":
            target = np.log(rc)

            def res(p):
                o, m, g = p
                return g * np.log(np.maximum((vc - o) * m, eps)) - target
        else:
            target = lightness(rc)

            def res(p):
                return lightness(_model(vc, *p)) - target
        sol = least_squares(res, FIT_X0, bounds=FIT_BOUNDS, method="trf", x_scale=(0.05, 0.5, 1.0),
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
        params[c] = sol.x
        for i, nm in enumerate(("offset", "gain", "gamma")):
            lo, hi = FIT_BOUNDS[0][i], FIT_BOUNDS[1][i]
            if min(sol.x[i] - lo, hi - sol.x[i]) < 1e-6 * (hi - lo):
                at_bound.append(f"{nm}[{'RGB'[c]}] = {sol.x[i]:.4g} is on its bound [{lo}, {hi}]")
    o, m, g = params[:, 0].copy(), params[:, 1].copy(), params[:, 2].copy()
    corr = _model(v, o, m, g)
    d_rgb = lightness(corr) - lightness(refl)
    d_grey = lab_lightness(corr) - lab_lightness(refl)
    max_dl = float(np.max(np.abs(d_rgb)))
    notes = []
    if max_dl > WARN_DL:
        i, c = np.unravel_index(int(np.argmax(np.abs(d_rgb))), d_rgb.shape)
        pname = GREY_PATCH_NAMES[i] if n == len(GREY_PATCH_NAMES) else f"patch {i}"
        notes.append(f"the fit leaves {pname} {d_rgb[i, c]:+.2f} L* from the {name} reference in channel "
                     f"{'RGB'[c]} (max |dL*| {max_dl:.2f} > {WARN_DL:g}): wrong reference, a non-grey chart, "
                     f"clipped patches or a response eq. 2 cannot follow")
    notes += at_bound
    return ResponseFit(o, m, g, name, refl, d_grey, d_rgb, max_dl, "; ".join(notes) or None, space)


# ----------------------------------------------------------------------------------------------
# applying and parsing a correction


def _per_channel(x, what):
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise BTFValueError(f"{what} = {x!r}; expected one or three finite values (R, G, B)")
    return a


def apply_correction(image, offset, gain, gamma) -> np.ndarray:
    """Linearise a raw scan with eq. 2: ``((max(I - o, 0)) * m) ** gamma`` per channel.

    Parameters
    ----------
    image : (..., 3) array_like
        Raw values in [0, 1]; integer images are divided by their dtype's maximum first.
    offset, gain, gamma : float or 3 floats
        o, m, gamma for R, G, B (one value: all channels). ``gain`` and ``gamma`` must be positive.

    Returns
    -------
    ndarray, shape of ``image``
        Linear reflectance, >= 0 (values below the offset give 0); float32 for float32 (or
        smaller) input, float64 otherwise.

    Examples
    --------
    >>> raw = np.array([[0.5, 0.5, 0.5], [0.005, 0.005, 0.005]])  # R, G of row 2 are below their offset
    >>> apply_correction(raw, (0.01, 0.01, 0.0), (1.18, 1.14, 1.10), (1.71, 1.83, 1.89)).round(4).tolist()
    [[0.3919, 0.3445, 0.3231], [0.0, 0.0, 0.0001]]
    """
    a = np.asarray(image)
    if a.dtype.kind in "ui":
        a = a.astype(np.float64) / np.iinfo(a.dtype).max
    elif a.dtype.kind != "f":
        raise BTFValueError(f"apply_correction: pixel type {a.dtype}; expected an integer or float image")
    if a.ndim < 1 or a.shape[-1] != 3:
        raise BTFValueError(f"apply_correction: image of shape {a.shape}; expected (..., 3) RGB")
    o, m, g = _per_channel(offset, "offset"), _per_channel(gain, "gain"), _per_channel(gamma, "gamma")
    if np.any(m <= 0) or np.any(g <= 0):
        raise BTFValueError(f"apply_correction: gain {m.tolist()} and gamma {g.tolist()}; expected positive values")
    dt = np.float32 if a.dtype.itemsize <= 4 else np.float64
    base = np.maximum(a - o.astype(dt), 0) * m.astype(dt)
    return np.power(base, g.astype(dt), dtype=dt)


def parse_correction(text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse the CLI's ``--correction``: o, m, gamma of eq. 2.

    Parameters
    ----------
    text : str
        ``"o,m,g"`` (the same for R, G, B) or ``"o_r,o_g,o_b:m_r,m_g,m_b:g_r,g_g,g_b"``.

    Returns
    -------
    offset, gain, gamma : (3,) float64 ndarrays

    Examples
    --------
    >>> [x.tolist() for x in parse_correction("0.01,1.18,1.71")]
    [[0.01, 0.01, 0.01], [1.18, 1.18, 1.18], [1.71, 1.71, 1.71]]
    >>> parse_correction("0.01,0.01,0:1.18,1.14,1.1:1.71,1.83,1.89")[2].tolist()
    [1.71, 1.83, 1.89]
    """
    form = "expected 'o,m,g' or 'o_r,o_g,o_b:m_r,m_g,m_b:g_r,g_g,g_b'"
    if not isinstance(text, str) or not text.strip():
        raise BTFValueError(f"--correction {text!r}: empty; {form}")

    def nums(part, what):
        out = []
        for tok in part.split(","):
            try:
                x = float(tok)
            except ValueError:
                raise BTFValueError(f"--correction {text!r}: {what} {tok.strip()!r} is not a number; {form}") from None
            if not math.isfinite(x):
                raise BTFValueError(f"--correction {text!r}: {what} {tok.strip()!r} is not finite; {form}")
            out.append(x)
        return out

    parts = text.strip().split(":")
    if len(parts) == 1:
        vals = nums(parts[0], "value")
        if len(vals) != 3:
            raise BTFValueError(f"--correction {text!r}: {len(vals)} values; {form}")
        o, m, g = (np.full(3, x) for x in vals)
    elif len(parts) == 3:
        arrs = []
        for part, what in zip(parts, ("offset", "gain", "gamma")):
            vals = nums(part, what)
            if len(vals) != 3:
                raise BTFValueError(f"--correction {text!r}: {len(vals)} {what} values; expected 3 (R, G, B); {form}")
            arrs.append(np.array(vals))
        o, m, g = arrs
    else:
        raise BTFValueError(f"--correction {text!r}: {len(parts)} ':'-separated groups; {form}")
    if np.any(m <= 0):
        raise BTFValueError(f"--correction {text!r}: gain {m.tolist()}; expected m > 0")
    if np.any(g <= 0):
        raise BTFValueError(f"--correction {text!r}: gamma {g.tolist()}; expected gamma > 0")
    if np.any(np.abs(o) >= 1):
        raise BTFValueError(f"--correction {text!r}: offset {o.tolist()}; expected |o| < 1 (raw values in [0, 1])")
    return o, m, g
