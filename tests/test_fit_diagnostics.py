"""btf fit's diagnostics: the per-texel fit-error map, its view and the contact sheet of a texture set.

The fits are the small exactly-representable BTFs of tests/test_fit.py (a fraction of a second each).
"""

import errno
import json
from dataclasses import replace

import numpy as np
import pytest

from btf_core.fit import principled as pm
from btf_core.fit import textureset as ts
from btf_core.fit.fit import FitOptions, choose_pairs, decode_block, fit_btf
from btf_core.fit.textureset import (DIAGNOSTIC_SUFFIXES, SHEET_ORDER, area_resize, contact_sheet,
                                     diagnostic_files, fit_error_view, map_files, read_texture_set, viridis,
                                     write_texture_set)
from btf_core.imageio import read_image
from btf_core.model import CompressedBTF, Factor
from btf_core.publish import BTFWriteError, is_temporary
from btf_core.texture_names import SOCKET_TAGS, match_texture_set, split_into_components, texture_set_from_folder
from test_fit import NW_TAGS, fake_result, model_btf

OPTS = FitOptions(pairs=300, holdout=100, iterations=8, sheen="off")
BAD = 5  # the texel whose ABRDF no Principled BSDF reproduces


def spoiled_btf(W=4, H=3, seed=2, texel=BAD, sigma=0.5):
    """model_btf with one texel's ABRDF multiplied by seeded log-normal noise per (light, view) pair."""
    btf, p = model_btf(W, H, seed=seed)
    noise = np.exp(sigma * np.random.default_rng(11).standard_normal(btf.n_rows)).astype(np.float32)
    factors = []
    for f in btf.factors:
        U = np.array(f.U)
        U[:, texel] *= noise  # SxV is the identity: column t of U is texel t's ABRDF
        factors.append(Factor(U, f.SxV, f.S))
    return CompressedBTF("dfmf", factors, W, H, btf.lights, btf.views, colour_model=0, ppmm=10.0), p


def held_out_log_rmse(btf, res, opts):
    """The held-out log RMSE per texel, from the fitted maps and the forward model (not the fit's code)."""
    _, hold = choose_pairs(btf, int(opts.pairs), int(opts.holdout), opts.seed)
    obs = decode_block(btf, np.arange(btf.n_texels), hold)
    L, V = btf.lights.vectors[hold % btf.n_lights], btf.views.vectors[hold // btf.n_lights]
    model = pm.evaluate(res.base_color.reshape(-1, 1, 3), res.roughness.reshape(-1, 1),
                        res.specular.reshape(-1, 1), res.normal.reshape(-1, 1, 3), L[None], V[None])
    e = np.log(np.maximum(model, 0) + opts.eps) - np.log(np.maximum(obs, 0) + opts.eps)
    return np.sqrt(np.mean(e * e, axis=(1, 2))).reshape(btf.height, btf.width)


@pytest.fixture(scope="module")
def spoiled_fit():
    btf, _ = spoiled_btf()
    return btf, fit_btf(btf, OPTS)


# ---- the fit-error map -----------------------------------------------------------------------

def test_fit_error_is_each_texels_held_out_log_rmse(spoiled_fit):
    btf, res = spoiled_fit
    err = res.fit_error
    assert err.shape == (btf.height, btf.width) and np.all(np.isfinite(err)) and np.all(err >= 0)
    np.testing.assert_allclose(err, held_out_log_rmse(btf, res, OPTS), rtol=1e-6, atol=1e-9)
    # the aggregate of the record is the map's root mean square (every texel has the same pairs)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(res.stats["holdout"]["log_rmse"], rel=1e-9)
    assert res.stats["fit_error"]["pairs"] == "holdout" and res.stats["fit_error"]["values_per_texel"] == 300
    # the spoilt texel stands out: the noise (sigma 0.5 in log) is what no parameters can follow
    bad = np.unravel_index(BAD, err.shape)
    others = np.delete(err.reshape(-1), BAD)
    assert np.argmax(err) == BAD and err[bad] > 0.2 and others.max() < 1e-3, (err[bad], others.max())


def test_fit_error_without_held_out_pairs_is_the_training_error():
    btf, _ = spoiled_btf()
    res = fit_btf(btf, replace(OPTS, holdout=0, iterations=4))
    assert res.stats["fit_error"]["pairs"] == "train"
    assert np.sqrt(np.mean(res.fit_error ** 2)) == pytest.approx(res.stats["train"]["log_rmse"], rel=1e-9)
    assert np.argmax(res.fit_error) == BAD


def test_fit_error_of_an_extrapolation_is_its_sample_texels_error(tmp_path, spoiled_fit):
    sample, s = spoiled_fit
    rng = np.random.default_rng(4)
    im = rng.integers(0, sample.n_texels, (5, 7))
    im[2, 3] = BAD
    target = sample.with_index_map(im.reshape(-1), 7, 5)
    res = fit_btf(target, OPTS)
    assert res.stats["texels_fitted"] == np.unique(im).size
    np.testing.assert_allclose(res.fit_error, s.fit_error.reshape(-1)[im], rtol=1e-9, atol=1e-12)
    rec = write_texture_set(res, tmp_path, "ext")
    img, _ = read_image(tmp_path / rec["diagnostics"]["fit_error"])
    assert img.shape == (5, 7, 1)  # the texture set's size, not the sample's
    np.testing.assert_allclose(img[:, :, 0], res.fit_error, rtol=1e-6)  # float, not half
    t = read_texture_set(rec["json"])
    np.testing.assert_allclose(t.fit_error, res.fit_error, rtol=1e-6)
    assert t.fit_error[2, 3] == t.fit_error.max() > 0.2


# ---- the view and the colour map -------------------------------------------------------------

def luminance(srgb):
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return lin @ np.array([0.2126, 0.7152, 0.0722])


def test_viridis_is_perceptually_ordered_and_matches_matplotlib():
    t = np.linspace(0, 1, 256)
    c = viridis(t)
    assert c.shape == (256, 3) and np.all(np.diff(luminance(c)) > 0)  # brighter with every step
    mpl = pytest.importorskip("matplotlib")
    np.testing.assert_allclose(c, mpl.colormaps["viridis"](t)[:, :3], atol=6 / 255)


def test_fit_error_view_scale_is_the_99th_percentile():
    e = np.linspace(0, 1, 10000).reshape(100, 100)
    rgb, scale = fit_error_view(e)
    assert scale == pytest.approx(0.99, abs=1e-3)
    np.testing.assert_allclose(rgb[0, 0], viridis(0.0))
    np.testing.assert_allclose(rgb[-1, -1], viridis(1.0))  # above the scale: clipped to the top
    np.testing.assert_allclose(fit_error_view(np.zeros((3, 3)))[0], np.broadcast_to(viridis(0.0), (3, 3, 3)))
    with pytest.raises(ts.BTFValueError, match="expected"):
        fit_error_view(e, scale=0.0)


def test_view_file_is_the_map_through_the_recorded_scale(tmp_path):
    r = fake_result(W=40, H=30)
    rec = write_texture_set(r, tmp_path, "v")
    d = rec["diagnostics"]
    assert d["fit_error_view_scale"] == pytest.approx(np.percentile(r.fit_error, 99))
    img, attrs = read_image(tmp_path / d["fit_error_view"])
    assert img.shape == (30, 40, 3) and "uint8" in attrs["oiio:format"]
    np.testing.assert_allclose(img, viridis(r.fit_error / d["fit_error_view_scale"]), atol=0.51 / 255)


# ---- the contact sheet -----------------------------------------------------------------------

def test_area_resize_averages_areas():
    a = np.random.default_rng(0).uniform(size=(12, 9, 3))
    np.testing.assert_allclose(area_resize(a, 4, 3), a.reshape(4, 3, 3, 3, 3).mean(axis=(1, 3)), atol=1e-12)
    np.testing.assert_allclose(area_resize(a[:, :, 0], 24, 27), np.repeat(np.repeat(a[:, :, 0], 2, 0), 3, 1),
                               atol=1e-12)
    odd = area_resize(a, 5, 4)  # fractional footprints keep the mean
    np.testing.assert_allclose(odd.mean(axis=(0, 1)), a.mean(axis=(0, 1)), atol=1e-12)


def shown_maps(folder, rec):
    """Each map of a written set as the contact sheet shows it, from the files."""
    out = {}
    for key, fname in rec["maps"].items():
        img, _ = read_image(folder / fname)
        if key == "basecolor" and rec["colour_space"]["basecolor"] != "sRGB":
            img = ts.linear_to_srgb(img)
        if key == "height":
            lo, hi = rec["diagnostics"]["contact_sheet_height_range_mm"]
            img = (img - lo) / (hi - lo)
        out[key] = img
    out["fit_error"], _ = read_image(folder / rec["diagnostics"]["fit_error_view"])
    return out


@pytest.mark.parametrize("fmt", ["png", "exr"])
def test_contact_sheet_tiles_are_the_downsampled_maps(tmp_path, fmt):
    W, H = 512, 384  # tiles of 256 x 192: 2 x 2 texel means
    r = fake_result(W=W, H=H, sheen=True)
    rec = write_texture_set(r, tmp_path, "big", fmt=fmt)
    d = rec["diagnostics"]
    sheet, attrs = read_image(tmp_path / d["contact_sheet"])
    assert "uint8" in attrs["oiio:format"] and sheet.shape[2] == 3
    tiles = d["contact_sheet_tiles"]
    assert [t["map"] for t in tiles] == [k for k, _ in SHEET_ORDER]  # all eight, in the documented order
    assert {(t["width"], t["height"]) for t in tiles} == {(256, 192)}
    shown = shown_maps(tmp_path, rec)
    # the sheet's 8 bits (+ half floats); the view's own 8 bits too, averaged before the sheet's
    tol = 0.51 / 255 + (2e-3 if fmt == "exr" else 1e-5)
    for t in tiles:
        got = sheet[t["y"]:t["y"] + t["height"], t["x"]:t["x"] + t["width"]]
        want = shown[t["map"]].reshape(H // 2, 2, W // 2, 2, -1).mean(axis=(1, 3))
        np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), err_msg=t["map"],
                                   atol=tol + (0.5 / 255 if t["map"] == "fit_error" else 0.0))
    # tiles do not overlap and lie inside the sheet
    boxes = {(t["x"], t["y"]) for t in tiles}
    assert len(boxes) == len(tiles)
    assert all(t["x"] + t["width"] <= sheet.shape[1] and t["y"] + t["height"] <= sheet.shape[0] for t in tiles)
    if d["contact_sheet_labelled"]:  # text in the band under each tile
        for t in tiles:
            band = sheet[t["y"] + t["height"]:t["y"] + t["height"] + 16, t["x"]:t["x"] + t["width"]]
            assert band.max() > 0.5, t["label"]
    assert json.loads((tmp_path / "big_textureset.json").read_text())["diagnostics"] == d


def test_contact_sheet_of_a_small_set_without_sheen_or_fit_error(tmp_path):
    r = fake_result(W=6, H=4, fit_error=False)
    rec = write_texture_set(r, tmp_path, "small")
    d = rec["diagnostics"]
    assert set(d) >= {"contact_sheet", "contact_sheet_tiles"} and "fit_error" not in d
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == sorted(
        list(map_files("small").values()) + [diagnostic_files("small", fit_error=False)["contact_sheet"],
                                             "small_textureset.json"])
    tiles = d["contact_sheet_tiles"]
    assert [t["map"] for t in tiles] == ["basecolor", "normal", "roughness", "specular", "height", "ao"]
    assert {(t["width"], t["height"]) for t in tiles} == {(126, 84)}  # enlarged 21 times, pixels repeated
    sheet, _ = read_image(tmp_path / d["contact_sheet"])
    rough, _ = read_image(tmp_path / rec["maps"]["roughness"])
    t = tiles[2]
    np.testing.assert_allclose(sheet[t["y"]:t["y"] + 84, t["x"]:t["x"] + 126, 1],
                               np.repeat(np.repeat(rough[:, :, 0], 21, 0), 21, 1), atol=0.51 / 255 + 1e-5)


def test_contact_sheet_without_a_font_draws_no_text(monkeypatch):
    monkeypatch.setattr(ts, "_font_ok", lambda: False)
    img = np.full((8, 8), 0.25)
    sheet, layout, labelled = contact_sheet([("a", "a", img), ("b", "b", img)])
    assert not labelled and [t["map"] for t in layout] == ["a", "b"]
    inside = np.zeros(sheet.shape[:2], bool)
    for t in layout:
        inside[t["y"]:t["y"] + t["height"], t["x"]:t["x"] + t["width"]] = True
    np.testing.assert_allclose(sheet[inside], 0.25)
    np.testing.assert_allclose(sheet[~inside], ts._SHEET_BACKGROUND)  # no band, no text
    with pytest.raises(ts.BTFValueError, match="expected 8 x 8"):
        contact_sheet([("a", "a", img), ("b", "b", np.zeros((4, 8)))])


# ---- names: Node Wrangler and the add-on take the same maps with or without the diagnostics ------

def nw_default_tags():
    return {sock: tags.split() for sock, tags in NW_TAGS.items()}


@pytest.mark.parametrize("name", ["wool", "Red_Wool2", "leather-06", "col", "fit", "height_map", "ErrorView"])
def test_diagnostic_names_change_no_match(name):
    maps = list(map_files(name, sheen=True).values())
    extra = list(diagnostic_files(name).values()) + [f"{name}_textureset.json"]
    all_tags = {t for tags in SOCKET_TAGS.values() for t in tags} | {t for tags in NW_TAGS.values()
                                                                       for t in tags.split()}
    for suffix in DIAGNOSTIC_SUFFIXES.values():
        assert not set(split_into_components(f"x_{suffix}.png")[1:]) & all_tags, suffix
    for tags in (None, nw_default_tags()):
        want = match_texture_set(maps, tags)
        assert len(want) == (7 if tags is None else 6)  # sheen is the add-on's tag only
        for files in (maps + extra, extra + maps, sorted(maps + extra)):
            assert match_texture_set(files, tags) == want, (name, tags is None)


def test_a_written_folder_matches_like_its_record(tmp_path):
    rec = write_texture_set(fake_result(sheen=True), tmp_path, "wool")
    found = {sock: p.name for sock, p in texture_set_from_folder(tmp_path).items()}
    assert sorted(found.values()) == sorted(rec["maps"].values())
    assert not set(rec["diagnostics"]) & set(rec["maps"])


# ---- a failed write leaves no partial set ------------------------------------------------------------

def snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.parametrize("failing", ["fiterror.exr", "fiterror_view.png", "contactsheet.png"])
def test_a_failed_diagnostic_write_leaves_the_previous_set(tmp_path, monkeypatch, failing):
    out = tmp_path / "tex"
    write_texture_set(fake_result(sheen=True), out, "m")
    before = snapshot(out)
    real = ts._write

    def full_disk(path, data, dtype):
        if path.name.endswith(failing):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data, dtype)
    monkeypatch.setattr(ts, "_write", full_disk)
    other = replace(fake_result(sheen=True), roughness=np.full((4, 6), 0.5))
    with pytest.raises(BTFWriteError, match="no space left"):
        write_texture_set(other, out, "m")
    assert snapshot(out) == before  # every map, diagnostic and the record as they were
    with pytest.raises(BTFWriteError):
        write_texture_set(other, tmp_path / "new", "m")
    assert not (tmp_path / "new").exists()
    assert not [p for p in tmp_path.rglob("*") if is_temporary(p.name)]
