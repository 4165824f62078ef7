"""Checks of ``btf prepare``'s inputs, run before the registration starts.

Three kinds, each with a message that names the file or option, the value and what was expected:

* **parameters**: every number finite and in range (dpi, lamp angle and azimuth, flow spacing);
  the output's working set against the memory that is available, before anything is allocated.
* **the scans among themselves**: one scan given twice (the same pixels, or the same pixels turned
  by a multiple of 90 degrees) is refused; two scans that show the sample in the same orientation
  (a scan repeated without turning the sample) are refused or warned about.
* **the scans against the BTF** (scan 0, colour-corrected, against the BTF's top view under the
  sampled light nearest to the scanner's lamp): where the sample is found in scan 0 at the given
  dpi, both agree; where it is found only at another resolution, the dpi is wrong and is refused
  with the one it was found at; where it is not found (a separate piece of the material), the
  colour of the BTF's sample is compared with every window of the scan of the sample's size: a
  scan whose closest window is far off in colour is warned about, far off in chromaticity refused.

Thresholds are measured on ``btf synth`` captures of every family (matching pairs against pairs
of two families, against another seed of the family, and against the right scans at a wrong
dpi); the figures are in the comments next to each threshold.

Checks return their warnings (one line each) for ``scanset.json``'s ``warnings`` and raise
:class:`~btf_core.errors.BTFValueError` for a refusal.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..errors import BTFValueError
from ..sampling import spherical_to_cartesian

MM_PER_INCH = 25.4
#: Resolutions a flatbed scan can have: below 50 dpi a 5 cm sample is 100 pixels, and 25600 is four
#: times a high-end flatbed's optical 6400 dpi.
DPI_RANGE = (50.0, 25600.0)
#: The names of the parameters in messages: the library's, and ``btf prepare``'s options.
NAMES = {"dpi": "dpi", "lamp_angle_deg": "lamp angle", "lamp_azimuth_deg": "lamp azimuth",
         "flow_spacing_mm": "flow spacing", "max_residual_px": "max residual"}
CLI_NAMES = {"dpi": "--dpi", "lamp_angle_deg": "--lamp-angle", "lamp_azimuth_deg": "--lamp-azimuth",
             "flow_spacing_mm": "--flow-spacing", "max_residual_px": "--max-residual"}
_LUMA = np.array([0.2126, 0.7152, 0.0722])


def _num(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _show(value) -> str:
    """A value as the user would have typed it (30, not 30.0; nan, inf)."""
    return f"{value:g}" if isinstance(value, (int, float, np.floating, np.integer)) else repr(value)


def check_options(*, dpi=None, lamp_angle_deg=None, lamp_azimuth_deg=None, flow_spacing_mm=None,
                  max_residual_px=None, names=None) -> None:
    """Refuse a parameter that is not a finite number in its range (None: not given, not checked).

    ``names`` maps the keyword names to what the message calls them (:data:`CLI_NAMES` for the
    command line); by default :data:`NAMES`.
    """
    names = {**NAMES, **(names or {})}
    if dpi is not None:
        d = _num(dpi)
        if not (math.isfinite(d) and d > 0):
            raise BTFValueError(f"{names['dpi']} {_show(dpi)}: expected a positive, finite resolution in dots per inch")
        if not DPI_RANGE[0] <= d <= DPI_RANGE[1]:
            raise BTFValueError(f"{names['dpi']} {_show(dpi)}: expected a flatbed scan's resolution, "
                                f"{DPI_RANGE[0]:g} to {DPI_RANGE[1]:g} dots per inch")
    if lamp_angle_deg is not None:
        a = _num(lamp_angle_deg)
        # 90 degrees is a lamp in the glass's plane: no light reaches a flat sample.
        if not (math.isfinite(a) and 0.0 <= a < 90.0):
            raise BTFValueError(f"{names['lamp_angle_deg']} {_show(lamp_angle_deg)} degrees: expected the lamp's angle "
                                f"from the normal, 0 <= angle < 90 (a flatbed's is about 30)")
    if lamp_azimuth_deg is not None and not math.isfinite(_num(lamp_azimuth_deg)):
        raise BTFValueError(f"{names['lamp_azimuth_deg']} {_show(lamp_azimuth_deg)} degrees: expected a finite "
                            f"angle (90 = the lamp towards the top of the first scan)")
    if flow_spacing_mm is not None:
        f = _num(flow_spacing_mm)
        if not (math.isfinite(f) and f > 0):
            raise BTFValueError(f"{names['flow_spacing_mm']} {_show(flow_spacing_mm)} mm: expected a positive, finite "
                                f"number of millimetres")
    if max_residual_px is not None:
        r = _num(max_residual_px)
        if not (math.isfinite(r) and r > 0):
            raise BTFValueError(f"{names['max_residual_px']} {_show(max_residual_px)} px: expected a positive, finite "
                                f"number of scan pixels")


def parse_region(text: str) -> tuple:
    """``"X,Y,W,H"`` with an optional unit, ``px`` (the default) or ``mm``: ``(x, y, w, h, unit)``.

    >>> parse_region("10,12.5,30,30mm")
    (10.0, 12.5, 30.0, 30.0, 'mm')
    """
    t = str(text).strip().lower().replace(" ", "")
    unit = "px"
    for u in ("mm", "px"):
        if t.endswith(u):
            t, unit = t[: -len(u)], u
    try:
        v = [float(x) for x in t.split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not all(math.isfinite(x) for x in v) or v[2] <= 0 or v[3] <= 0 or v[0] < 0 or v[1] < 0:
        raise BTFValueError(f"--region {text!r}; expected X,Y,W,H with a positive width and height and X, Y >= 0, "
                            f"in scan 0's pixels or, ending in mm, millimetres (e.g. 5,5,40,40mm)")
    return (*v, unit)


def region_mask(region, shape, dpi: float, name: str) -> np.ndarray:
    """The (H, W) bool mask of ``region`` (:func:`parse_region`'s tuple, or ``(x, y, w, h)`` in pixels)
    in an image of ``shape``, refused when it reaches outside the image or is too small to register on."""
    x, y, w, h, unit = (*region, "px") if len(region) == 4 else region
    f = dpi / MM_PER_INCH if unit == "mm" else 1.0
    x0, y0, x1, y1 = (int(round(c * f)) for c in (x, y, x + w, y + h))
    H, W = shape[:2]
    shown = f"{x:g},{y:g},{w:g},{h:g}{unit}"
    if x1 > W or y1 > H:
        raise BTFValueError(f"--region {shown}: reaches to pixel ({x1}, {y1}) of {name}, which has {W} x {H}; "
                            f"expected a rectangle inside it")
    if min(x1 - x0, y1 - y0) < 32:
        raise BTFValueError(f"--region {shown}: {x1 - x0} x {y1 - y0} pixels of {name}; expected at least 32 x 32")
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def check_dpis(dpis, names) -> None:
    """Refuse a scan whose resolution (from its file or given) is not a flatbed's."""
    for n, d in zip(names, dpis):
        v = _num(d)
        if not (math.isfinite(v) and DPI_RANGE[0] <= v <= DPI_RANGE[1]):
            raise BTFValueError(f"{n}: {_show(d)} dpi; expected a flatbed scan's resolution, {DPI_RANGE[0]:g} to "
                                f"{DPI_RANGE[1]:g} dots per inch (give the right one with --dpi)")


# ---- memory ---------------------------------------------------------------------------------------

#: Bytes per scan pixel that preparation holds besides the scans: the colour-corrected copies
#: (4 x 12), the three warped ones (3 x 12), the four validity masks, and one registration at a
#: time (register.BYTES_PER_PIXEL, 110).
_BYTES_PER_SCAN_PIXEL = 4 * 12 + 3 * 12 + 4 + 110
#: Bytes per output texel: the four images (4 x 12) and one float copy of one of them on writing.
_BYTES_PER_TEXEL = 4 * 12 + 12


def available_memory() -> int | None:
    """Bytes of memory that can be allocated now without swapping (None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def output_shape(shape, dpi: float, pitch_mm: float) -> tuple[int, int]:
    """(rows, columns) of texels that a scan of ``shape`` pixels at ``dpi`` gives at ``pitch_mm``, at most."""
    s = pitch_mm * dpi / MM_PER_INCH
    return int(shape[0] / s), int(shape[1] / s)


def working_set_bytes(shape, dpi: float, pitch_mm: float) -> int:
    """Bytes that preparing four scans of ``shape`` (H, W) at ``dpi`` onto ``pitch_mm`` allocates, about."""
    oh, ow = output_shape(shape, dpi, pitch_mm)
    # Resampling is separable: one intermediate of output rows x scan columns (or the transpose).
    between = 12 * max(oh * shape[1], shape[0] * ow)
    return int(_BYTES_PER_SCAN_PIXEL * shape[0] * shape[1] + _BYTES_PER_TEXEL * oh * ow + between)


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def check_memory(shape, dpi: float, pitch_mm: float, name: str, *, available: int | None = None) -> None:
    """Refuse, before anything is allocated, a scan size and dpi whose working set exceeds the
    memory available now (``available``: bytes, default :func:`available_memory`)."""
    need = working_set_bytes(shape, dpi, pitch_mm)
    free = available_memory() if available is None else available
    if free is not None and need > free:
        oh, ow = output_shape(shape, dpi, pitch_mm)
        raise BTFValueError(f"{name}: {shape[1]} x {shape[0]} pixels at {dpi:g} dpi make 4 x {ow} x {oh} texels of "
                            f"{pitch_mm:g} mm: about {_gb(need)} of memory, {_gb(free)} available; check the dpi "
                            f"(--dpi or the file's resolution)")


def check_geometry(shape, dpi: float, pitch_mm: float, sample_shape, name: str) -> list[str]:
    """Warnings for a dpi that is implausible against the BTF: scans coarser than its texels, or
    scans (lid included) smaller than its sample."""
    out = []
    texel_px = pitch_mm * dpi / MM_PER_INCH
    if texel_px < 1.0:
        out.append(f"{name}: {dpi:g} dpi is {texel_px:.2f} scan pixels per BTF texel of {pitch_mm:g} mm: the scans are "
                   f"coarser than the BTF and are interpolated; is the dpi right (at least "
                   f"{MM_PER_INCH / pitch_mm:.0f} dpi expected)?")
    if sample_shape is not None:
        w_mm, h_mm = shape[1] * MM_PER_INCH / dpi, shape[0] * MM_PER_INCH / dpi
        sw, sh = sample_shape[1] * pitch_mm, sample_shape[0] * pitch_mm
        if max(w_mm, h_mm) < max(sw, sh) or min(w_mm, h_mm) < min(sw, sh):
            out.append(f"{name}: {w_mm:.1f} x {h_mm:.1f} mm at {dpi:g} dpi, smaller than the BTF's sample of "
                       f"{sw:.1f} x {sh:.1f} mm; is the dpi right?")
    return out


# ---- the scans among themselves -------------------------------------------------------------------

#: Longest side of the images on which scans are compared with each other, and the high-pass
#: (sigma, pixels there) that keeps the sample's structure and drops the shading across it.
_COMPARE_SIDE = 128
_COMPARE_HIGHPASS = 1.5
#: Small turns tried on top of each multiple of 90 degrees: a sample put back by hand is a few
#: degrees off (the synthetic scanner's misregistration alone is up to 1.5 degrees per scan).
_COMPARE_ANGLES = (-4.0, -2.0, 0.0, 2.0, 4.0)
#: ``same - turned``: how much better two scans match as they are than turned by 90, 180 or 270
#: degrees. Measured on the 50 btf synth captures (see DPI_GAP_REFUSE): -0.77 to -0.07 for their
#: 300 pairs of turned scans; 0.20 to 0.79 for a scan repeated without turning the sample (50
#: rescans with their own misregistration, warp and noise). A glossy leather on a carrier (seed 3,
#: 400 dpi) reached +0.10 with every scan turned, its shading under the fixed lamp matching itself
#: unturned about as well as turned, and its rescan only 0.13. So between the two limits a warning,
#: and a rescan that passes here is refused once registration has found its turn (check_turns).
SAME_ORIENTATION_REFUSE = 0.2
SAME_ORIENTATION_WARN = 0.0


def _reduced_luminance(image, side: int = _COMPARE_SIDE) -> np.ndarray:
    lum = np.asarray(image, np.float32)[..., :3] @ _LUMA.astype(np.float32)
    f = max(1, int(math.ceil(max(lum.shape) / side)))
    h, w = lum.shape[0] // f, lum.shape[1] // f
    return lum[:h * f, :w * f].reshape(h, f, w, f).mean(axis=(1, 3), dtype=np.float64)


def _highpass(a: np.ndarray, sigma: float) -> np.ndarray:
    from scipy import ndimage
    return a - ndimage.gaussian_filter(a, sigma, mode="reflect")


class _Correlator:
    """Normalised cross-correlation of templates of one size with one image, the image's FFT and
    local norms computed once (the same-orientation test correlates 20 templates with each scan)."""

    def __init__(self, image: np.ndarray, size: int):
        from scipy import fft
        self.image, self.size = np.asarray(image, np.float64), size
        H, W = self.image.shape
        self.shape = (fft.next_fast_len(H + size - 1, True), fft.next_fast_len(W + size - 1, True))
        self.spectrum = fft.rfft2(self.image, self.shape)
        c1 = np.pad(np.cumsum(np.cumsum(self.image, 0), 1), ((1, 0), (1, 0)))
        c2 = np.pad(np.cumsum(np.cumsum(self.image ** 2, 0), 1), ((1, 0), (1, 0)))
        box = lambda c: c[size:, size:] - c[:-size, size:] - c[size:, :-size] + c[:-size, :-size]  # noqa: E731
        s1, s2 = box(c1), box(c2)
        self.norm = np.sqrt(np.maximum(s2 - s1 * s1 / size ** 2, 0.0))

    def best(self, template: np.ndarray) -> float:
        from scipy import fft
        t = np.asarray(template, np.float64)
        t = t - t.mean()
        tn = math.sqrt(float(np.sum(t * t)))
        if tn == 0:
            return 0.0
        H, W = self.image.shape
        s = self.size
        num = fft.irfft2(self.spectrum * fft.rfft2(t[::-1, ::-1], self.shape), self.shape)[s - 1:H, s - 1:W]
        den = self.norm * tn
        ok = den > 1e-12 * max(1.0, float(den.max(initial=0.0)))
        return float(np.max(num[ok] / den[ok])) if ok.any() else 0.0


def _turned_centre(b: np.ndarray, size: int, angle: float) -> np.ndarray:
    """The central ``size`` x ``size`` square of ``b`` turned by ``angle`` degrees about its centre."""
    import cv2
    h, w = b.shape
    if not angle:
        y0, x0 = (h - size) // 2, (w - size) // 2
        return b[y0:y0 + size, x0:x0 + size]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), angle, 1.0)
    m[:, 2] -= [(w - size) // 2, (h - size) // 2]
    return cv2.warpAffine(np.ascontiguousarray(b, np.float32), m, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT).astype(np.float64)


def placement_scores(a: np.ndarray, b: np.ndarray, angles=_COMPARE_ANGLES, correlators=None) -> list[float]:
    """For k = 0..3: the best correlation of the central square of ``b`` turned by k x 90 degrees
    (and each of ``angles`` on top), placed anywhere in ``a`` (both high-passed). The centre, half
    the shorter side, keeps the sample's outline, which any two scans share, out of it."""
    size = min(b.shape) // 2
    if size < 8 or min(a.shape) < size:
        return [float("nan")] * 4
    key = (id(a), size)
    corr = None if correlators is None else correlators.get(key)
    if corr is None:
        corr = _Correlator(a, size)
        if correlators is not None:
            correlators[key] = corr
    return [max(corr.best(_turned_centre(np.rot90(b, k), size, ang)) for ang in angles) for k in range(4)]


def check_distinct(scans, names) -> tuple[list[str], dict]:
    """Refuse a scan given twice, and two scans that show the sample in one orientation (a scan
    repeated without turning the sample: the set then has fewer than four lamp directions); warn
    in the grey zone. ``scans``: the four (H, W, 3) images. Returns the warnings and the figures."""
    names = list(names)
    reduced = [_reduced_luminance(s) for s in scans]
    for i in range(4):
        for j in range(i + 1, 4):
            for k in range(4):
                # The reduced images first: comparing every pixel of four 1200 dpi scans in four turns
                # takes seconds, and different scans differ there already.
                r = np.rot90(reduced[i], k)
                if r.shape == reduced[j].shape and np.array_equal(r, reduced[j]) \
                        and np.array_equal(np.rot90(np.asarray(scans[i]), k), np.asarray(scans[j])):
                    turned = f" turned by {90 * k} degrees" if k else ""
                    raise BTFValueError(f"{names[j]}: the same pixels as {names[i]}{turned}; expected four scans, "
                                        f"the sample turned 90 degrees on the glass between them")
    hp = [_highpass(r, _COMPARE_HIGHPASS) for r in reduced]
    warnings, figures, correlators = [], {}, {}
    for i in range(4):
        for j in range(i + 1, 4):
            s = placement_scores(hp[i], hp[j], correlators=correlators)
            if not all(math.isfinite(v) for v in s):
                continue
            g = s[0] - max(s[1:])
            figures[f"{i}-{j}"] = round(g, 4)
            what = (f"{names[j]} shows the sample in the orientation of {names[i]} (it matches {g:.2f} better "
                    f"as it is than turned; {SAME_ORIENTATION_WARN:g} at most expected): was the sample turned "
                    f"90 degrees between the scans?")
            if g > SAME_ORIENTATION_REFUSE:
                raise BTFValueError(what)
            if g > SAME_ORIENTATION_WARN:
                warnings.append(what)
    return warnings, {"same_orientation": figures}


def check_turns(regs, names) -> None:
    """Refuse a set in which registration found two scans in one orientation: fewer than four lamp
    directions on the sample. The image test above (:func:`check_distinct`) decides before any
    registration where it can; a glossy material's shading, which stays with the lamp, can leave it
    undecided, and a printed carrier's registration accepts any turn. ``regs``: the registrations
    (None for scan 0)."""
    seen = {(0, False): names[0]}
    for name, r in zip(names[1:], regs[1:]):
        key = (int(r.rotation_k) % 4, bool(r.mirrored))
        if key in seen:
            turn = 90 * ((-key[0]) % 4)
            how = f"turned {turn} degrees clockwise from {names[0]}" if turn else f"not turned from {names[0]}"
            raise BTFValueError(f"{name} was registered in the orientation of {seen[key]} ({how}"
                                f"{', mirrored' if key[1] else ''}); expected four orientations a quarter turn "
                                f"apart: was the sample turned 90 degrees between the scans?")
        seen[key] = name


# ---- the scans against the BTF --------------------------------------------------------------------

#: dpi factors at which the sample is looked for in scan 0 (true dpi = given x factor).
DPI_FACTORS = (0.5, 0.71, 1.0, 1.41, 2.0)
#: Longest side of the sample on which it is looked for: the search costs one FFT of the scan per
#: factor, and structure of a few texels is what tells a resolution from another.
_SEARCH_SIDE = 96
#: Found: the correlation (high-passed luminance) reaches FOUND_SCORE and beats the best placement
#: elsewhere by FOUND_MARGIN (:mod:`btf_core.extrapolate.locate`'s figures).
FOUND_SCORE = 0.5
FOUND_MARGIN = 0.15
#: Found at another dpi (true = given x one of DPI_FACTORS) counts where it beats the given dpi's
#: score by this much. Measured on 50 btf synth captures (the five families; 64 to 256 texels at
#: 0.1-0.2 mm, 254 to 600 dpi; plain, on a carrier, warped): where the dpi was right, 0.19 at most
#: (500 pairs: matching, another seed, two families); the right scans at twice the true dpi 0.37 to
#: 0.74 (36 of 50 found at 0.5 x, all refused), at half 0.10 to 0.58 (28 of 50 refused), at 1.41 x
#: and 0.71 x 27 of 50 refused each. A sample found at no dpi (a small sample of a periodic
#: texture: a cloth of 24 texels) makes the test say nothing.
DPI_GAP_REFUSE = 0.3
DPI_GAP_WARN = 0.15
#: Colour of the sample against the closest window of scan 0 (:func:`colour_distance`), measured on
#: the same 50 captures with the ColorChecker fit: matching pairs 0.19 at most, another seed of the
#: same family 0.59 at most, two families 0.02 to 1.60 (median 0.64; 84 % of 400 pairs above
#: COLOUR_WARN). The chromaticity alone, which an exposure or a BTF's absolute scale does not
#: change: matching pairs 0.12 at most (0.58 without the ColorChecker fit), another seed 0.42, two
#: families up to 1.0 (16 % above CHROMA_REFUSE). Without a colour correction, colour is not
#: compared (matching pairs up to 1.03).
COLOUR_WARN = 0.35
CHROMA_REFUSE = 0.7


def lamp_image(sample, azimuth_deg: float, angle_deg: float) -> tuple[np.ndarray, int, int]:
    """The sample's top view under the sampled light nearest to the scanner's lamp, as reflectance
    (the ABRDF includes cos(theta_light): divided out, times pi). Returns (image, light, view)."""
    want = spherical_to_cartesian(math.radians(angle_deg), math.radians(azimuth_deg))
    L = np.asarray(sample.lights.vectors, np.float64)
    view = int(np.argmax(np.asarray(sample.views.vectors)[:, 2]))
    # Lights within 10 degrees of the normal see the top view's mirror highlight, which no flatbed's
    # lamp does (blending them in made a glossy wood's sample 10 times brighter than its scan). The
    # BTF's frame is scan 0's (as the extrapolation requires), so scan 0's lamp azimuth applies.
    score = np.where(L[:, 2] < math.cos(math.radians(10.0)), L @ want, -2.0)
    light = int(np.argmax(score))
    img = np.asarray(sample.decode_image(light, view), np.float64)[..., :3]
    return img * (math.pi / max(L[light, 2], 1e-3)), light, view


def _block_mean(a: np.ndarray, f: int) -> np.ndarray:
    if f <= 1:
        return a
    h, w = a.shape[0] // f, a.shape[1] // f
    return a[:h * f, :w * f].reshape(h, f, w, f, *a.shape[2:]).mean(axis=(1, 3))


def find_sample(sample_lum: np.ndarray, scan_lum: np.ndarray, dpi: float, pitch_mm: float,
                factors=DPI_FACTORS) -> list[dict]:
    """Look for the sample (luminance at its pitch) in a scan (luminance at ``dpi``) resampled as if
    its true resolution were ``dpi`` x each factor. Per factor: score (best correlation of the
    high-passed luminance) and margin (over the best placement away from it; None where the scan
    leaves no room for one)."""
    from ..extrapolate.locate import ncc_map
    from .resample import resample_to_pitch
    q = max(1, int(math.ceil(max(sample_lum.shape) / _SEARCH_SIDE)))
    t = _block_mean(sample_lum, q)
    sigma = max(2.0, 8.0 / q)
    t = _highpass(t, sigma)
    out = []
    for c in factors:
        rec = {"factor": c, "dpi": dpi * c, "score": None, "margin": None}
        out.append(rec)
        s = pitch_mm * q * dpi * c / MM_PER_INCH
        if scan_lum.shape[0] < t.shape[0] * s or scan_lum.shape[1] < t.shape[1] * s:
            continue
        im = _highpass(resample_to_pitch(scan_lum, dpi * c, pitch_mm * q).astype(np.float64), sigma)
        m = ncc_map(im, t)
        y, x = np.unravel_index(int(np.argmax(m)), m.shape)
        rec["score"] = float(m[y, x])
        r = max(t.shape) // 2
        away = m.copy()
        away[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = -np.inf
        # A margin over a handful of placements says nothing: at least a sample's width of room.
        if min(m.shape) > max(t.shape) and np.isfinite(away).any():
            rec["margin"] = float(m[y, x] - away.max())
    return out


def _found(rec) -> bool:
    return rec["score"] is not None and rec["margin"] is not None and rec["score"] >= FOUND_SCORE \
        and rec["margin"] >= FOUND_MARGIN


def colour_features(image) -> np.ndarray:
    """(log luminance, log r/g, log b/g) of an image's mean colour."""
    m = np.maximum(np.asarray(image, np.float64).reshape(-1, 3).mean(axis=0), 1e-6)
    return np.array([math.log(float(m @ _LUMA)), math.log(m[0] / m[1]), math.log(m[2] / m[1])])


def colour_distance(sample_img: np.ndarray, scan_at_pitch: np.ndarray, mask: np.ndarray) -> dict:
    """Distance of the sample's mean colour to that of the closest window of the scan (windows of
    the sample's size, half overlapping, inside ``mask``): a piece of the same material has a
    patch of the sample's colour somewhere, even where the colour varies across it.

    ``distance``: of (log luminance, log r/g, log b/g), at the closest window; ``chroma_distance``:
    of the two chromaticities alone, at the window closest in them (exposure does not change it).
    """
    f0 = colour_features(sample_img)
    H, W = mask.shape
    wy, wx = min(sample_img.shape[0], H), min(sample_img.shape[1], W)
    feats, where = [], []
    for y in range(0, H - wy + 1, max(1, wy // 2)):
        for x in range(0, W - wx + 1, max(1, wx // 2)):
            if mask[y:y + wy, x:x + wx].mean() >= 0.9:
                feats.append(colour_features(scan_at_pitch[y:y + wy, x:x + wx]) - f0)
                where.append([x, y, wx, wy])
    if not feats:
        return {"distance": None, "chroma_distance": None}
    d = np.array(feats)
    full, chroma = np.sqrt(np.sum(d * d, axis=1)), np.sqrt(np.sum(d[:, 1:] ** 2, axis=1))
    i, j = int(np.argmin(full)), int(np.argmin(chroma))
    return {"distance": float(full[i]), "log_luminance": float(d[i, 0]), "log_rg": float(d[i, 1]),
            "log_bg": float(d[i, 2]), "window": where[i], "chroma_distance": float(chroma[j]),
            "chroma_window": where[j]}


def check_against_sample(sample, scan, dpi: float, pitch_mm: float, lamp_azimuth_deg: float,
                         lamp_angle_deg: float, name: str, *, calibrated: bool = True,
                         sample_name: str = "the BTF") -> tuple[list[str], dict]:
    """Compare scan 0 (linear, colour-corrected where ``calibrated``) with the sample BTF.

    Refuses a dpi under which the sample is not found while it is at another one, and a colour
    that no window of the scan comes close to; warns in the grey zone. Returns (warnings, figures).
    """
    from .masks import material_mask
    from .resample import resample_to_pitch
    img, light, view = lamp_image(sample, lamp_azimuth_deg, lamp_angle_deg)
    scan = np.asarray(scan, np.float32)[..., :3]
    scan_lum = scan @ _LUMA.astype(np.float32)
    found = find_sample(img @ _LUMA, scan_lum, dpi, pitch_mm)
    rec = {"light": light, "view": view, "found": found}
    at_dpi = next(r for r in found if r["factor"] == 1.0)
    base = at_dpi["score"] if at_dpi["score"] is not None else -1.0
    # Also where the sample is found at the given dpi: a texture alike at two scales can be found
    # at both (once in 50 captures at twice the true dpi).
    others = [r for r in found if r["factor"] != 1.0 and _found(r) and r["score"] - base >= DPI_GAP_WARN]
    warnings = []
    if others:
        b = max(others, key=lambda r: r["score"])
        given = "no placement" if at_dpi["score"] is None else f"{at_dpi['score']:.2f}"
        what = (f"{name}: {dpi:g} dpi, but {sample_name}'s sample is found in it at {b['dpi']:.0f} dpi (correlation "
                f"{b['score']:.2f}, against {given} at {dpi:g} dpi)")
        if b["score"] - base >= DPI_GAP_REFUSE:
            raise BTFValueError(f"{what}; expected the scan's true resolution: give --dpi {b['dpi']:.0f}")
        warnings.append(f"{what}: is the dpi right?")
    elif _found(at_dpi):
        rec["verdict"] = "sample found in the scan"
        return [], rec
    mean = img.reshape(-1, 3).mean(axis=0)
    if not np.all(mean > 0):
        # A compressed sample can decode to negative values under one light (a glossy, tilted patch
        # with few components: a synthetic wood with 40 degree wrinkles and 8 gave a blue of -0.10);
        # its chromaticity is then no figure to refuse a scan on.
        rec["verdict"] = "colour not compared: the sample's image under the lamp has a mean at or below 0"
        return warnings + [f"{name}: colour not compared with {sample_name}'s sample: its image under the scan's "
                           f"lamp has mean RGB {', '.join(f'{v:.3f}' for v in mean)} (light {light}); is the "
                           f"BTF compressed with too few components?"], rec
    sp = resample_to_pitch(scan, dpi, pitch_mm)
    colour = colour_distance(img, sp, material_mask(sp))
    rec["colour"] = colour
    if colour["distance"] is None:
        rec["verdict"] = "not compared: no window of the sample's size in the scan's material"
        return warnings, rec
    if not calibrated:
        rec["verdict"] = "colour not compared: the scans are not colour-corrected"
        return warnings, rec
    if colour["chroma_distance"] > CHROMA_REFUSE:
        x, y, w, h = colour["chroma_window"]
        raise BTFValueError(f"{name}: no patch of the scan has the chromaticity of {sample_name}'s sample under "
                            f"the scan's lamp (the closest, {w} x {h} texels at ({x}, {y}), is "
                            f"{colour['chroma_distance']:.2f} off in log r/g, b/g; {CHROMA_REFUSE:g} at most for "
                            f"the same material): expected scans of the BTF's material")
    if colour["distance"] > COLOUR_WARN:
        rec["verdict"] = "colour unlike the sample's"
        ratio = {k: math.exp(colour[k]) for k in ("log_luminance", "log_rg", "log_bg")}
        return warnings + [f"{name}: the closest patch of the scan has a colour unlike {sample_name}'s sample under "
                           f"the scan's lamp (luminance x{ratio['log_luminance']:.2f}, red/green "
                           f"x{ratio['log_rg']:.2f}, blue/green x{ratio['log_bg']:.2f}: distance "
                           f"{colour['distance']:.2f}, {COLOUR_WARN:g} at most for the same material); are the "
                           f"scans of the BTF's material?"], rec
    rec["verdict"] = "colour like the sample's"
    return warnings, rec


def check_inputs(scans, dpis, pitch_mm: float, *, lamp_azimuth_deg: float, lamp_angle_deg: float,
                 flow_spacing_mm: float | None = None, max_residual_px: float | None = None, names,
                 sample_shape=None) -> tuple[list[str], dict]:
    """The checks before any work: parameters, memory, plausibility of the dpi, distinct scans.
    Raises for a refusal; returns (warnings, figures)."""
    names = list(names)
    check_options(lamp_angle_deg=lamp_angle_deg, lamp_azimuth_deg=lamp_azimuth_deg, flow_spacing_mm=flow_spacing_mm,
                  max_residual_px=max_residual_px)
    check_dpis(dpis, names)
    shape = np.asarray(scans[0]).shape[:2]
    check_memory(shape, float(dpis[0]), pitch_mm, names[0])
    warnings = check_geometry(shape, float(dpis[0]), pitch_mm, sample_shape, names[0])
    w, figures = check_distinct(scans, names)
    return warnings + w, figures
