"""Scan files as other software writes them: a TIFF Orientation, pixels that are not square."""

from __future__ import annotations

import json
import shutil

import numpy as np
import OpenImageIO as oiio
import pytest

from btf_core import workflow
from btf_core.errors import BTFFormatError
from btf_core.prepare.resample import to_square_pixels
from btf_core.prepare.scans import load_scan
from btf_core.synth.generate import SCAN_NAMES


def write_tiff(path, pixels, dpi_x=300.0, dpi_y=None, orientation=None, unit="in"):
    """A 16-bit TIFF of ``pixels`` (float in [0, 1], (H, W, C)) as stored, with its tags."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT16)
    spec.attribute("XResolution", float(dpi_x))
    spec.attribute("ResolutionUnit", unit)
    # OpenImageIO's TIFF writer derives YResolution from XResolution and the pixel aspect (w / h)
    spec.attribute("PixelAspectRatio", float((dpi_y or dpi_x) / dpi_x))
    if orientation is not None:
        spec.attribute("Orientation", int(orientation))
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(np.round(pixels * 65535).astype(np.uint16)) and out.close()
    back = {a.name: a.value for a in oiio.ImageInput.open(str(path)).spec().extra_attribs}
    assert back["YResolution"] == pytest.approx(dpi_y or dpi_x)
    return path


#: TIFF 6.0's Orientation, in its own words: the corner where the stored first pixel is shown, and
#: the direction in which the rest of the stored first row runs there
SHOWN = {1: ("top left", "right"), 2: ("top right", "left"), 3: ("bottom right", "left"),
         4: ("bottom left", "right"), 5: ("top left", "down"), 6: ("top right", "down"),
         7: ("bottom right", "up"), 8: ("bottom left", "up")}


@pytest.mark.parametrize("orientation", sorted(SHOWN))
def test_a_tiff_orientation_is_applied_as_tiff_defines_it(tmp_path, orientation):
    h, w = 4, 6
    stored = np.zeros((h, w, 3))
    stored[0, 0], stored[0, 1] = 0.5, 0.25  # the first pixel, and the next one of the first row
    stored[..., 1] = 0.75  # not blank
    img, dpi, info = load_scan(write_tiff(tmp_path / "s.tif", stored, orientation=orientation))
    assert img.shape == ((h, w, 3) if orientation <= 4 else (w, h, 3))
    assert info["orientation"] == orientation and dpi == 300.0
    corner, run = SHOWN[orientation]
    r = 0 if corner.startswith("top") else img.shape[0] - 1
    c = 0 if corner.endswith("left") else img.shape[1] - 1
    assert img[r, c, 0] == pytest.approx(0.5, abs=1e-4)
    dr, dc = {"right": (0, 1), "left": (0, -1), "down": (1, 0), "up": (-1, 0)}[run]
    assert img[r + dr, c + dc, 0] == pytest.approx(0.25, abs=1e-4)


def _pattern(h, w, dpi_x, dpi_y):
    """A smooth pattern of the bed, sampled at pixel centres of the given resolutions (mm apart)."""
    y = (np.arange(h) + 0.5) * 25.4 / dpi_y
    x = (np.arange(w) + 0.5) * 25.4 / dpi_x
    v = 0.5 + 0.2 * np.sin(2 * np.pi * x[None, :] / 3.1) * np.cos(2 * np.pi * y[:, None] / 2.3)
    return np.repeat(v[:, :, None], 3, axis=2)


@pytest.mark.parametrize("unit", ["in", "cm"])
def test_pixels_that_are_not_square_are_resampled_to_square(tmp_path, unit):
    per = 1.0 if unit == "in" else 2.54  # dpi written in the file's unit
    square = _pattern(60, 90, 300.0, 300.0)
    tall = write_tiff(tmp_path / "tall.tif", _pattern(120, 90, 300.0, 600.0), 300.0 / per, 600.0 / per, unit=unit)
    img, dpi, info = load_scan(tall)
    assert dpi == pytest.approx(300.0) and img.shape == square.shape
    assert info["square_pixels_from_dpi"] == pytest.approx([300.0, 600.0])
    inner = (slice(3, -3), slice(3, -3))  # the kernel is cut off at the border
    assert np.abs(img[inner] - square[inner]).max() < 2e-3
    # turned by its Orientation, the finer axis is the other one
    wide = write_tiff(tmp_path / "wide.tif", np.rot90(_pattern(60, 180, 600.0, 300.0), 1), 300.0, 600.0, orientation=6)
    img, dpi, info = load_scan(wide)
    assert dpi == pytest.approx(300.0) and img.shape == square.shape
    assert info["square_pixels_from_dpi"] == pytest.approx([600.0, 300.0])
    assert np.abs(img[inner] - square[inner]).max() < 2e-3
    # a dpi given for the file is taken as it is
    assert load_scan(tall, 300.0)[0].shape == (120, 90, 3)


def test_to_square_pixels_keeps_the_mean_and_refuses_nonsense():
    a = np.random.default_rng(0).random((64, 32))
    out, dpi = to_square_pixels(a, 2400.0, 1200.0)
    assert out.shape == (64, 16) and dpi == 1200.0
    assert out.mean() == pytest.approx(a.mean(), abs=0.01) and out.min() >= a.min() and out.max() <= a.max()
    assert to_square_pixels(a, 600.0, 600.0)[0] is not a and np.array_equal(to_square_pixels(a, 600.0, 600.0)[0], a)
    from btf_core.errors import BTFValueError
    with pytest.raises(BTFValueError, match="expected positive finite resolutions"):
        to_square_pixels(a, 0.0, 600.0)


def test_prepare_takes_scans_with_rectangular_pixels_and_orientation_tags(capture, tmp_path):
    """The same capture, its scans written as a 300 x 600 dpi scanner would (every row twice as
    fine) and the 180 degree scan stored upside down with Orientation 3: prepared as the original."""
    other = tmp_path / "other"
    other.mkdir()
    for name in SCAN_NAMES:
        img, dpi, _ = load_scan(capture / name)
        assert dpi == 300.0
        h = img.shape[0]
        fine = np.clip(np.stack([np.interp((np.arange(2 * h) + 0.5) / 2 - 0.5, np.arange(h), img[:, x, ch])
                                 for x in range(img.shape[1]) for ch in range(3)], axis=1)
                       .reshape(2 * h, img.shape[1], 3), 0, 1)
        turned = name == SCAN_NAMES[2]
        write_tiff(other / name, fine[::-1, ::-1] if turned else fine, 300.0, 600.0, orientation=3 if turned else None)
    shutil.copy(capture / "colorchecker.tif", other / "colorchecker.tif")
    ref = workflow.prepare([capture / n for n in SCAN_NAMES], capture / "sample.btf", tmp_path / "ref",
                           colorchecker=capture / "colorchecker.tif")
    got = workflow.prepare([other / n for n in SCAN_NAMES], capture / "sample.btf", tmp_path / "got",
                           colorchecker=other / "colorchecker.tif")
    rec = json.loads((tmp_path / "got" / "scanset.json").read_text())
    assert [f["square_pixels_from_dpi"] for f in rec["scan_files"]] == [[300.0, 600.0]] * 4
    assert [f["orientation"] for f in rec["scan_files"]] == [1, 1, 3, 1]
    assert any("resampled to square pixels at 300 dpi" in line for line in got.lines)
    assert any("Orientation 3" in line for line in got.lines)
    assert got.figures["registration_residual_px"] < 0.5
    # the same crop but for the edge of the material mask, which a finer row sampling moves
    crops = [json.loads((tmp_path / d / "scanset.json").read_text())["crop_px"] for d in ("ref", "got")]
    assert [crops[0][k] for k in ("x0", "y0", "width")] == [crops[1][k] for k in ("x0", "y0", "width")]
    assert abs(crops[0]["height"] - crops[1]["height"]) <= 6
    from btf_core.prepare.pipeline import read_scanset
    a, b = read_scanset(tmp_path / "ref"), read_scanset(tmp_path / "got")
    for x, y in zip(a.images, b.images):
        rows = min(x.shape[0], y.shape[0]) - 4
        x, y = x[4:rows, 4:-4], y[4:rows, 4:-4]
        assert np.corrcoef(x.ravel(), y.ravel())[0, 1] > 0.98
        assert np.abs(x.mean() - y.mean()) < 0.03 * x.mean()  # 1.0 % measured: the colour fit's own


def test_a_tiff_without_a_resolution_unit_is_in_inches_and_other_files_need_theirs(tmp_path):
    # TIFF 6.0: ResolutionUnit defaults to 2 (inch); OpenImageIO writes no unit tag unless given one
    pixels = np.round(_pattern(8, 10, 300.0, 300.0) * 65535).astype(np.uint16)
    for name in ("bare.tif", "bare.png"):
        spec = oiio.ImageSpec(10, 8, 3, oiio.UINT16)
        spec.attribute("XResolution", 300.0)
        out = oiio.ImageOutput.create(str(tmp_path / name))
        assert out.open(str(tmp_path / name), spec) and out.write_image(pixels) and out.close()
    attrs = {a.name: a.value for a in oiio.ImageInput.open(str(tmp_path / "bare.tif")).spec().extra_attribs}
    assert "ResolutionUnit" not in attrs and attrs["XResolution"] == 300.0
    assert load_scan(tmp_path / "bare.tif")[1] == 300.0
    from btf_core.capture.acquire import read_scan_header
    assert read_scan_header(tmp_path / "bare.tif")["dpi"] == 300.0
    with pytest.raises(BTFFormatError, match=r"bare.png.*no resolution in the file's metadata.*--dpi"):
        load_scan(tmp_path / "bare.png")
