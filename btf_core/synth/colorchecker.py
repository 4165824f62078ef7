"""A simulated scan of a ColorChecker grey row (or a whole chart) (:func:`colorchecker_scan`,
:func:`patch_boxes`). Public through :mod:`btf_core.synth.scanner`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import BTFValueError
from .flatbed import ScanResult, _image_size, scan
from .scanner_model import ScannerModel, _int, _num

#: Grey-row reflectances (Black, N3.5, N5, N6.5, N8, White) used by Steinhausen et al. 2015.
PAPER_GREYS = (0.0310, 0.0911, 0.1954, 0.3720, 0.6090, 0.9476)
#: The same patches, colour-science 0.4.7 "ColorChecker24 - After November 2014" Y (D50), as fractions.
COLOURCHECKER_2014_GREYS = (0.0315, 0.0882, 0.1906, 0.3649, 0.5900, 0.8807)
GREY_PATCH_NAMES = ("Black", "N3.5", "N5", "N6.5", "N8", "White")


# ----------------------------------------------------------------------------------------------
# ColorChecker grey row


class _GreyChart:
    """Flat Lambertian patches in a grid on a card (a duck-typed material); ``grid`` is (rows, n, 3)."""

    def __init__(self, grid, patch_mm, gap_mm, card_albedo):
        self.grid = grid
        self.patch, self.gap, self.card = patch_mm, gap_mm, card_albedo
        rows, n = grid.shape[:2]
        self.size_mm = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)

    def evaluate(self, u, v, light, view):
        pitch = self.patch + self.gap
        rows, n = self.grid.shape[:2]
        i = np.floor((u - self.gap) / pitch).astype(np.int64)
        j = np.floor((v - self.gap) / pitch).astype(np.int64)
        inside = ((u - self.gap - i * pitch) < self.patch) & (i >= 0) & (i < n) \
            & ((v - self.gap - j * pitch) < self.patch) & (j >= 0) & (j < rows)
        rho = np.broadcast_to(np.asarray(self.card, dtype=np.float64), (u.size, 3)).copy()
        rho[inside] = self.grid[j[inside], i[inside]]
        cos = np.clip(np.broadcast_to(light, (u.size, 3))[:, 2], 0.0, None)
        return rho * (cos / math.pi)[:, None]


def _chart_reflectances(reflectances):
    r = np.asarray(reflectances, dtype=np.float64)
    if r.ndim == 1:
        r = np.repeat(r[:, None], 3, axis=1)
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] < 1 or np.any(~np.isfinite(r)) or np.any(r < 0) or np.any(r > 1):
        raise BTFValueError(f"colorchecker: reflectances of shape {r.shape}; expected (n,) or (n, 3) values in [0, 1]")
    return r


#: sRGB (8 bit) of the 18 coloured ColorChecker patches, rows 1-3 left to right (BabelColor's averages);
#: decoded to linear they serve as plausible reflectances for the chart framing's other rows.
COLORCHECKER_COLOUR_SRGB8 = (
    (115, 82, 68), (194, 150, 130), (98, 122, 157), (87, 108, 67), (133, 128, 177), (103, 189, 170),
    (214, 126, 44), (80, 91, 166), (193, 90, 99), (94, 60, 108), (157, 188, 64), (224, 163, 46),
    (56, 61, 150), (70, 148, 73), (175, 54, 60), (231, 199, 31), (187, 86, 149), (8, 133, 161))

#: Framings of :func:`colorchecker_scan`: the six patches only, the grey-row card, the whole 4 x 6 chart.
COLORCHECKER_CROPS = ("tight", "card", "chart")


def _chart_grid(refl, crop):
    """(rows, n, 3) reflectances: the grey row alone, or below three rows of the chart's colours."""
    if crop != "chart":
        return refl[None]
    c = np.asarray(COLORCHECKER_COLOUR_SRGB8, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).reshape(3, 6, 3)
    n = refl.shape[0]
    colours = lin[:, np.arange(n) % 6]  # other row lengths repeat the chart's columns
    return np.concatenate([colours, refl[None]], axis=0)


def _check_crop(crop, owner):
    if crop not in COLORCHECKER_CROPS:
        raise BTFValueError(f"{owner}: crop = {crop!r}; expected one of {', '.join(COLORCHECKER_CROPS)}")
    return crop


def _tight_window(n, rows, patch_mm, gap_mm, ppm):
    """(row0, row1, col0, col1) of the pixels whose centres lie on the grey row's patches (the last row)
    in an image of the card rendered without margin: what a crop to the patches keeps."""
    size = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)
    wpx, hpx = _image_size(size, 0.0, 0.0, 0, ppm)
    cx, cy = (wpx - 1) / 2.0, (hpx - 1) / 2.0

    def span(lo_mm, hi_mm, centre_px, centre_mm):
        lo = math.ceil((lo_mm - centre_mm) * ppm + centre_px - 1e-9)
        hi = math.ceil((hi_mm - centre_mm) * ppm + centre_px - 1e-9)
        return lo, hi

    v0 = gap_mm + (rows - 1) * (patch_mm + gap_mm)
    r0, r1 = span(v0, v0 + patch_mm, cy, size[1] / 2)
    c0, c1 = span(gap_mm, size[0] - gap_mm, cx, size[0] / 2)
    return r0, r1, c0, c1


def patch_boxes(model: ScannerModel | None = None, *, n: int = 6, patch_mm: float = 10.0, gap_mm: float = 3.0,
                margin_mm: float = 3.0, inset_mm: float = 1.5, crop: str = "card") -> list[tuple[int, int, int, int]]:
    """Pixel boxes inside each grey patch of :func:`colorchecker_scan`'s image (same layout arguments).

    Returns
    -------
    list of (row0, row1, col0, col1)
        Half-open index ranges, one per patch in the order of the reflectances (left to right);
        every pixel of a box lies at least ``inset_mm`` inside its patch, away from edge blur.

    Examples
    --------
    >>> boxes = patch_boxes(ScannerModel(dpi=100))
    >>> len(boxes), boxes[0]
    (6, (30, 57, 30, 57))
    """
    model = ScannerModel() if model is None else model
    n = _int("n", n, lo=1, owner="patch_boxes")
    patch_mm = _num("patch_mm", patch_mm, lo=0.0, lo_open=True, owner="patch_boxes")
    gap_mm = _num("gap_mm", gap_mm, lo=0.0, owner="patch_boxes")
    margin_mm = _num("margin_mm", margin_mm, lo=0.0, owner="patch_boxes")
    inset_mm = _num("inset_mm", inset_mm, lo=0.0, hi=patch_mm / 2, hi_open=True, owner="patch_boxes")
    crop = _check_crop(crop, "patch_boxes")
    rows = 4 if crop == "chart" else 1
    size = (n * patch_mm + (n + 1) * gap_mm, rows * patch_mm + (rows + 1) * gap_mm)
    ppm = model.px_per_mm
    margin = 0.0 if crop == "tight" else margin_mm
    wpx, hpx = _image_size(size, 0.0, margin, 0, ppm)
    cx, cy = (wpx - 1) / 2.0, (hpx - 1) / 2.0
    dr, dc = _tight_window(n, rows, patch_mm, gap_mm, ppm)[::2] if crop == "tight" else (0, 0)
    half = 0.5 / ppm  # a pixel's half width, mm: its whole footprint must be inside

    def span(lo_mm, hi_mm, centre_px, centre_mm):
        lo = math.ceil((lo_mm + inset_mm + half - centre_mm) * ppm + centre_px - 1e-9)
        hi = math.floor((hi_mm - inset_mm - half - centre_mm) * ppm + centre_px + 1e-9) + 1
        return lo, hi

    v0 = gap_mm + (rows - 1) * (patch_mm + gap_mm)
    boxes = []
    for i in range(n):
        u0 = gap_mm + i * (patch_mm + gap_mm)
        c0, c1 = span(u0, u0 + patch_mm, cx, size[0] / 2)
        r0, r1 = span(v0, v0 + patch_mm, cy, size[1] / 2)
        if c1 <= c0 or r1 <= r0:
            raise BTFValueError(f"patch_boxes: a {patch_mm} mm patch at {model.dpi} dpi leaves no pixel "
                                f"{inset_mm} mm inside its edges; use a larger patch or dpi")
        boxes.append((r0 - dr, r1 - dr, c0 - dc, c1 - dc))
    return boxes


def colorchecker_scan(model: ScannerModel | None = None, *, seed: int, reflectances=PAPER_GREYS,
                      patch_mm: float = 10.0, gap_mm: float = 3.0, margin_mm: float = 3.0,
                      card_albedo: float = 0.03, inset_mm: float = 1.5, crop: str = "card") -> ScanResult:
    """Scan a ColorChecker grey row: flat Lambertian patches in a row on a black card.

    Same lamp, response curve, noise and quantisation as :func:`scan`; no misregistration. The
    patches run left to right in the order of ``reflectances`` (default Black ... White with the
    paper's values; :data:`COLOURCHECKER_2014_GREYS` is the alternative), each ``patch_mm`` square,
    ``gap_mm`` apart and from the card's edge.

    ``crop`` frames the picture as users do: ``"card"`` the grey-row card with ``margin_mm`` of lid
    around it; ``"tight"`` cut to the six patches (the patches touch the image's border, only the card
    between them is left); ``"chart"`` a whole 4 x 6 ColorChecker, three rows of the chart's colours
    above the grey row, with ``margin_mm`` of lid around it. (A real chart has White on the left: flip
    the image, or pass the reflectances in that order.)

    Returns
    -------
    ScanResult
        ``.image`` is the scan; ``.extra["patches"]`` lists name, reflectance and pixel box
        (as :func:`patch_boxes`) of every grey patch. Write it with :func:`write_scan_tiff`.

    Examples
    --------
    >>> r = colorchecker_scan(ScannerModel(dpi=100), seed=0)
    >>> r0, r1, c0, c1 = r.extra["patches"][5]["box"]
    >>> float(r.image[r0:r1, c0:c1].mean()) > 0.7          # white patch
    True
    >>> colorchecker_scan(ScannerModel(dpi=100), seed=0, crop="tight").image.shape
    (39, 295, 3)
    """
    model = ScannerModel() if model is None else model
    refl = _chart_reflectances(reflectances)
    card = _num("card_albedo", card_albedo, lo=0.0, hi=1.0, owner="colorchecker_scan")
    crop = _check_crop(crop, "colorchecker_scan")
    grid = _chart_grid(refl, crop)
    chart = _GreyChart(grid, patch_mm, gap_mm, card)
    # A flat Lambertian reads exposure * albedo for any lamp sampling, so one sample is exact.
    res = scan(chart, 0, dataclasses.replace(model, lamp_samples=1), seed=seed, misregistration=False,
               margin_mm=0.0 if crop == "tight" else margin_mm)
    res.model = model
    if crop == "tight":
        r0, r1, c0, c1 = _tight_window(refl.shape[0], 1, patch_mm, gap_mm, model.px_per_mm)
        t = res.transform.copy()
        t[0, 2] -= c0
        t[1, 2] -= r0
        res = dataclasses.replace(res, image=np.ascontiguousarray(res.image[r0:r1, c0:c1]),
                                  labels=np.ascontiguousarray(res.labels[r0:r1, c0:c1]), transform=t, margin_mm=0.0)
    boxes = patch_boxes(model, n=len(refl), patch_mm=patch_mm, gap_mm=gap_mm, margin_mm=margin_mm, inset_mm=inset_mm,
                        crop=crop)
    names = GREY_PATCH_NAMES if len(refl) == len(GREY_PATCH_NAMES) else tuple(f"patch{i}" for i in range(len(refl)))
    res.extra["patches"] = [{"name": nm, "reflectance": rf.tolist(), "box": list(b)}
                            for nm, rf, b in zip(names, refl, boxes)]
    res.extra["chart"] = {"patch_mm": patch_mm, "gap_mm": gap_mm, "card_albedo": card, "lamp_samples_used": 1,
                          "crop": crop, "rows": int(grid.shape[0]), "grey_row": int(grid.shape[0]) - 1,
                          "box_convention": "(row0, row1, col0, col1), half-open pixel index ranges"}
    if crop == "chart":
        res.extra["chart"]["other_rows_linear_rgb"] = grid[:-1].tolist()
    return res
