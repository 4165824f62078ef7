"""Texture-set presets (btf fit --preset, --height-encoding, --power-of-two): names, packing, bit depths,
normal conventions, the height encodings, power-of-two resampling, and read_texture_set on all of them."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from btf_core.errors import BTFFormatError, BTFValueError
from btf_core.fit import textureset as ts
from btf_core.fit.textureset import (HEIGHT_ENCODINGS, PRESETS, SetFormat, map_files, nearest_power_of_two,
                                     periodic_resize, preset_files, read_texture_set, to_power_of_two,
                                     write_texture_set)
from test_fit import fake_result, model_btf

Q8 = 0.5 / 255 + 1e-6
Q16 = 0.5 / 65535 + 1e-6


def raw(path):
    """A file's pixels as stored (a fourth channel not folded into the others)."""
    return ts._read_map(path).astype(np.float64)


def srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


# ---- names and layouts -------------------------------------------------------------------------------

def test_each_presets_file_names():
    assert preset_files("wool", "blender", sheen=True) == map_files("wool", sheen=True)
    assert preset_files("wool", "blender", fmt="exr") == map_files("wool", fmt="exr")
    assert preset_files("wool", "gltf", sheen=True) == {
        "basecolor": "wool_baseColor.png", "normal": "wool_normal.png", "orm": "wool_occlusionRoughnessMetallic.png",
        "specular": "wool_specular.png", "height": "wool_height.exr", "sheen": "wool_sheen.png"}
    assert preset_files("wool", "unreal") == {
        "basecolor": "T_wool_BC.png", "normal": "T_wool_N.png", "orm": "T_wool_ORM.png", "specular": "T_wool_S.png",
        "height": "T_wool_H.png"}
    assert preset_files("wool", "unity") == {
        "basecolor": "wool_BaseColorMap.png", "normal": "wool_NormalMap.png", "mask": "wool_MaskMap.png",
        "specular": "wool_Specular.png", "height": "wool_HeightMap.png"}
    # the height's extension follows its encoding
    assert preset_files("wool", "blender", height_encoding="normalised")["height"] == "wool_height.png"
    assert preset_files("wool", "unity", height_encoding="mm")["height"] == "wool_HeightMap.exr"
    assert preset_files("wool", "blender", height_encoding="node-wrangler-5")["height"] == "wool_height.exr"


def test_the_cli_lists_every_preset_and_encoding():
    from btf_core import params
    table = params.by_key(params.TextureSetOptions)  # the CLI's, the panel's and the catalog's options
    assert table["preset"].values == tuple(PRESETS) and table["height_encoding"].values == tuple(HEIGHT_ENCODINGS)


def test_blender_preset_is_the_default_to_the_byte(tmp_path):
    r = fake_result(W=7, H=5, sheen=True)
    a = write_texture_set(r, tmp_path / "a", "m")
    b = write_texture_set(r, tmp_path / "b", "m", preset="blender", height_encoding="mm")
    c = write_texture_set(r, tmp_path / "c", "m", fmt=SetFormat("png", "blender"))
    for rec in (b, c):
        assert rec["maps"] == a["maps"] == map_files("m", sheen=True)
        for f in a["maps"].values():
            assert (tmp_path / "a" / f).read_bytes() == (Path(rec["json"]).parent / f).read_bytes()
    assert a["preset"] == "blender" and a["packed"] == {} and a["normal_convention"] == "OpenGL"
    assert a["height_unit"] == "mm" and a["height_encoding"]["midlevel"] == 0.0
    assert a["height_encoding"]["scale_m"] == 0.001
    assert a["sample_format"] == {**{k: "uint16" for k in a["maps"]}, "height": "float"}


def test_gltf_preset_packs_orm_in_8_bits(tmp_path):
    r = fake_result(W=6, H=4, sheen=True)
    rec = write_texture_set(r, tmp_path, "m", preset="gltf")
    disk = json.loads((tmp_path / "m_textureset.json").read_text())
    assert disk["preset"] == "gltf" and disk["normal_convention"] == "OpenGL"
    assert disk["packed"] == {"orm": ["ao", "roughness", "metallic"]}
    assert set(disk["channel_meanings"]) == {"ao", "roughness", "metallic"}
    assert disk["colour_space"] == {k: "sRGB" if k == "basecolor" else "Non-Color" for k in rec["maps"]}
    assert disk["sample_format"] == {**{k: "uint8" for k in rec["maps"]}, "height": "float"}
    orm = raw(tmp_path / rec["maps"]["orm"])
    assert orm.shape == (4, 6, 3)
    np.testing.assert_allclose(orm[..., 0], r.ao, atol=Q8)
    np.testing.assert_allclose(orm[..., 1], r.roughness, atol=Q8)
    assert np.all(orm[..., 2] == 0)  # metallic
    np.testing.assert_allclose(raw(tmp_path / rec["maps"]["basecolor"]), srgb(r.base_color), atol=Q8)
    import OpenImageIO as oiio
    for f in rec["maps"].values():  # 8-bit PNGs, the height a float EXR
        spec = oiio.ImageInput.open(str(tmp_path / f)).spec()
        assert spec.format == (oiio.FLOAT if f.endswith(".exr") else oiio.UINT8), f


def test_unreal_normals_are_directx(tmp_path):
    r = fake_result(W=6, H=4)
    rec = write_texture_set(r, tmp_path, "m", preset="unreal")
    assert rec["normal_convention"] == "DirectX"
    n = raw(tmp_path / rec["maps"]["normal"]) * 2 - 1
    np.testing.assert_allclose(n[..., 0], r.normal[..., 0], atol=2 * Q8)
    np.testing.assert_allclose(n[..., 1], -r.normal[..., 1], atol=2 * Q8)  # green flipped
    np.testing.assert_allclose(n[..., 2], r.normal[..., 2], atol=2 * Q8)
    t = read_texture_set(rec["json"])
    np.testing.assert_allclose(t.normal, r.normal, atol=6 * Q8)  # flipped back


def test_unity_mask_map_is_rgba_with_smoothness_in_alpha(tmp_path):
    r = fake_result(W=6, H=4)
    rec = write_texture_set(r, tmp_path, "m", preset="unity")
    assert rec["packed"] == {"mask": ["metallic", "ao", "detail_mask", "smoothness"]}
    mask = raw(tmp_path / rec["maps"]["mask"])
    assert mask.shape == (4, 6, 4)
    assert np.all(mask[..., 0] == 0) and np.all(mask[..., 2] == 1)  # metallic 0, detail mask 1
    np.testing.assert_allclose(mask[..., 1], r.ao, atol=Q8)  # not multiplied by the alpha
    np.testing.assert_allclose(mask[..., 3], 1 - r.roughness, atol=Q8)


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("encoding", [None, *HEIGHT_ENCODINGS])
def test_every_preset_reads_back_within_quantisation(tmp_path, preset, encoding):
    r = fake_result(W=6, H=4, sheen=True)
    rec = write_texture_set(r, tmp_path, "m", preset=preset, height_encoding=encoding)
    t = read_texture_set(rec["json"])
    assert t.preset == preset
    q = Q16 if preset == "blender" else Q8
    np.testing.assert_allclose(srgb(t.base_color), srgb(r.base_color), atol=q)
    np.testing.assert_allclose(t.normal, r.normal, atol=6 * q)
    for got, want in ((t.roughness, r.roughness), (t.specular, r.specular), (t.ao, r.ao), (t.sheen, r.sheen)):
        np.testing.assert_allclose(got, want, atol=q)
    h = r.height_mm - r.height_mm.mean()
    enc = rec["height_encoding"]
    tol = {"mm": 1e-7, "normalised": np.ptp(h) * Q16}.get(enc["name"], 2.0 ** -24 * enc["scale_m"] * 1000)
    np.testing.assert_allclose(t.height_mm, h, atol=tol + 1e-9)
    # the record's formula gives metres from the stored values
    f = tmp_path / rec["maps"]["height"]
    v = raw(f)[..., 0]
    np.testing.assert_allclose((v - enc["midlevel"]) * enc["scale_m"], h / 1000, atol=tol / 1000 + 1e-12)
    np.testing.assert_allclose(t.fit_error, r.fit_error, rtol=1e-6)


def test_height_encodings_for_node_wrangler_and_engines(tmp_path):
    r = fake_result(W=6, H=4)
    h = r.height_mm - r.height_mm.mean()
    for enc, mid, scale in (("node-wrangler-5", 0.5, 0.01), ("node-wrangler-4", 0.5, 1.0)):
        rec = write_texture_set(r, tmp_path / enc, "m", height_encoding=enc)
        assert rec["maps"]["height"] == "m_height.exr"  # Node Wrangler's tag, the one height file
        assert (rec["height_encoding"]["midlevel"], rec["height_encoding"]["scale_m"]) == (mid, scale)
        assert rec["height_unit"] == "encoded"
        v = raw(tmp_path / enc / "m_height.exr")[..., 0]
        np.testing.assert_allclose((v - 0.5) * scale, h / 1000, atol=2.0 ** -24 * scale)
    rec = write_texture_set(r, tmp_path / "n", "m", height_encoding="normalised")
    e = rec["height_encoding"]
    assert e["range_mm"] == pytest.approx([h.min(), h.max()])
    v = raw(tmp_path / "n" / "m_height.png")[..., 0]
    assert v.min() == 0 and v.max() == 1
    assert e["midlevel"] == pytest.approx(-h.min() / np.ptp(h)) and e["scale_m"] == pytest.approx(np.ptp(h) / 1000)
    flat = replace(r, height_mm=np.zeros((4, 6)))
    rec = write_texture_set(flat, tmp_path / "flat", "m", height_encoding="normalised")
    np.testing.assert_allclose(raw(tmp_path / "flat" / "m_height.png"), 0.5, atol=Q16)  # mid-grey over 1 mm
    np.testing.assert_allclose(read_texture_set(rec["json"]).height_mm, 0, atol=Q16)


# ---- power of two --------------------------------------------------------------------------------------

def test_nearest_power_of_two():
    assert [nearest_power_of_two(n) for n in (1, 2, 3, 5, 6, 300, 362, 363, 4096)] == [1, 2, 4, 4, 8, 256, 256, 512,
                                                                                        4096]
    with pytest.raises(BTFValueError, match="size 0; expected a positive"):
        nearest_power_of_two(0)


def test_periodic_resize_keeps_constants_tiles_and_band_limited_waves():
    rng = np.random.default_rng(0)
    a = rng.random((12, 10, 3))
    np.testing.assert_allclose(periodic_resize(a, 12, 10), a, atol=1e-15)  # same size: the map itself
    np.testing.assert_allclose(periodic_resize(np.full((12, 10), 0.3), 16, 8), 0.3, atol=1e-12)
    x = (np.arange(48) + 0.5) / 48
    wave = np.sin(2 * np.pi * x)[None, :] * np.ones((4, 1))
    up = periodic_resize(wave, 4, 64)
    x64 = (np.arange(64) + 0.5) / 64
    assert np.abs(up - np.sin(2 * np.pi * x64)).max() < 0.005  # wraps round: no seam at the edges
    down = periodic_resize(wave, 4, 32)
    x32 = (np.arange(32) + 0.5) / 32
    assert np.abs(down - np.sin(2 * np.pi * x32)).max() < 0.01
    assert down.mean() == pytest.approx(wave.mean(), abs=1e-12)


def test_power_of_two_resamples_every_map_consistently(tmp_path):
    r = fake_result(W=12, H=6, sheen=True)  # -> 16 x 8
    rec = write_texture_set(r, tmp_path, "m", preset="gltf", power_of_two=True)
    assert (rec["width"], rec["height"]) == (16, 8)
    assert rec["texel_mm"] == pytest.approx([0.1 * 12 / 16, 0.1 * 6 / 8])
    assert rec["size_mm"] == pytest.approx([1.2, 0.6])  # the same surface
    assert rec["resampled"]["from_width"] == 12 and rec["resampled"]["from_texel_mm"] == [0.1, 0.1]
    t = read_texture_set(rec["json"])
    for a in (t.base_color, t.normal, t.roughness, t.height_mm, t.ao, t.sheen, t.fit_error):
        assert a.shape[:2] == (8, 16)
    np.testing.assert_allclose(np.linalg.norm(t.normal, axis=-1), 1, atol=1e-9)
    assert abs(t.height_mm.mean()) < 1e-7
    want, _ = to_power_of_two(r)
    np.testing.assert_allclose(t.roughness, want.roughness, atol=Q8)
    np.testing.assert_allclose(t.height_mm, want.height_mm, atol=1e-7)  # mm, as heights (not rescaled)
    assert np.ptp(want.height_mm) == pytest.approx(np.ptp(r.height_mm), rel=0.5)
    for k in ("basecolor", "orm", "height"):
        assert raw(tmp_path / rec["maps"][k]).shape[:2] == (8, 16)
    same, note = to_power_of_two(fake_result(W=8, H=4))
    assert note is None and same.width == 8
    rec = write_texture_set(fake_result(W=8, H=4), tmp_path / "p2", "m", power_of_two=True)
    assert "resampled" not in rec


# ---- errors ---------------------------------------------------------------------------------------------

def test_bad_presets_and_formats(tmp_path):
    with pytest.raises(BTFValueError, match="texture-set preset 'godot'; expected one of blender, gltf, unreal, unity"):
        write_texture_set(fake_result(), tmp_path, "m", preset="godot")
    with pytest.raises(BTFValueError, match="texture format 'exr' with preset 'unreal'; expected png"):
        write_texture_set(fake_result(), tmp_path, "m", fmt="exr", preset="unreal")
    with pytest.raises(BTFValueError, match="height encoding 'cm'; expected one of mm, node-wrangler-5"):
        write_texture_set(fake_result(), tmp_path, "m", height_encoding="cm")
    with pytest.raises(BTFValueError, match="a SetFormat and preset"):
        write_texture_set(fake_result(), tmp_path, "m", fmt=SetFormat(), preset="gltf")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("edit,match", [
    (lambda r: r["packed"].update(orm=["ao", "gloss", "metallic"]),
     r"packed.orm\[1\]: 'gloss'; expected one of 'ao', 'roughness'"),
    (lambda r: r["packed"].update(extra=["ao"]), r"packed.extra: packed map 'extra' is not among the maps"),
    (lambda r: r["packed"].update(orm=["ao", "metallic"]), r"maps: no 'roughness' map"),
    (lambda r: r["packed"].update(orm=["ao", "roughness", "roughness"]), r"packed.orm\[2\]: roughness a second time"),
    (lambda r: r["packed"].update(orm=["ao", "roughness", "metallic", "detail_mask", "ao"]),
     r"packed.orm: .*expected a list of 1 to 4 items"),
    (lambda r: r.update(normal_convention="Vulkan"), r"normal_convention: 'Vulkan'; expected one of 'OpenGL', 'Direct"),
    (lambda r: r["height_encoding"].update(scale_m=0), r"height_encoding.scale_m: 0; expected a positive number"),
    (lambda r: r["maps"].update(gloss="m_ORM.png"), r"maps.gloss: 'gloss'; expected a map"),
])
def test_bad_preset_records_name_the_field(tmp_path, edit, match):
    rec = write_texture_set(fake_result(), tmp_path, "m", preset="unreal")
    path = tmp_path / "m_textureset.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(BTFFormatError, match=match) as e:
        read_texture_set(path)
    assert "m_textureset.json" in str(e.value)
    assert rec["maps"]["orm"] == "T_m_ORM.png"


def test_a_packed_map_with_too_few_channels(tmp_path):
    rec = write_texture_set(fake_result(), tmp_path, "m", preset="unity")
    from btf_core.imageio import write_image
    write_image(tmp_path / rec["maps"]["mask"], np.zeros((4, 6, 3)), dtype="uint8")
    with pytest.raises(BTFFormatError, match=r"m_MaskMap.png: 3 channels; expected 4 \(packed.mask names A "
                                             r"'smoothness'\)"):
        read_texture_set(rec["json"])


# ---- the command -------------------------------------------------------------------------------------

def test_cli_fit_with_a_preset(tmp_path, capsys):
    from btf_core.cli import main
    from btf_core.io_bonn import write_btf
    btf, p = model_btf(6, 3, seed=2)
    src = tmp_path / "m.btf"
    write_btf(btf, src, scalar_size=4)
    out = tmp_path / "tex"
    assert main(["fit", str(src), "-o", str(out), "--name", "wool", "--sheen", "off", "--pairs", "200",
                 "--holdout", "50", "--iterations", "6", "--preset", "unreal", "--power-of-two"]) == 0
    t = read_texture_set(out / "wool_textureset.json")
    assert t.preset == "unreal" and t.roughness.shape == (4, 8)
    assert (out / "T_wool_ORM.png").is_file() and (out / "T_wool_N.png").is_file()
    assert t.record["resampled"]["from_width"] == 6
    # a combination no preset writes is refused before the fit, naming it
    assert main(["fit", str(src), "-o", str(tmp_path / "x"), "--preset", "gltf", "--format", "exr"]) == 2
    assert "texture format 'exr' with preset 'gltf'; expected png" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
