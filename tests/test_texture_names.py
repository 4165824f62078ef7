"""Texture-set name matching (btf_core.texture_names): Node Wrangler's algorithm, without Blender.

The real-world cases are the file lists of Node Wrangler's own tests (utils/paths_test.py in
Blender's node_wrangler add-on), so a folder Node Wrangler understands maps the same way here.
"""
from pathlib import Path

import pytest

from btf_core.errors import BTFFormatError
from btf_core.texture_names import (DATA_SOCKETS, is_directx_normal, is_gloss_map, match_texture_set,
                                    split_into_components, texture_set_from_folder)


def test_split_into_components():
    assert split_into_components("WallTexture_diff_2k.jpg") == ["wall", "texture", "diff", "k"]
    assert split_into_components("WallTexture_diff_2k.002.jpg") == ["wall", "texture", "diff", "k", ""]
    assert split_into_components("dir/Metal_006_ambientOcclusion.jpg") == ["metal", "", "ambient", "occlusion"]
    assert split_into_components("a#b-c.d.png") == ["a", "b", "c", "d"]


def test_btf_fit_names_map_to_every_socket():
    names = ["wool_basecolor.png", "wool_normal.png", "wool_roughness.png", "wool_specular.png",
             "wool_height.exr", "wool_ao.png", "wool_sheen.png"]
    assert match_texture_set(names) == {
        "Base Color": "wool_basecolor.png", "Normal": "wool_normal.png", "Roughness": "wool_roughness.png",
        "Specular IOR Level": "wool_specular.png", "Displacement": "wool_height.exr",
        "Ambient Occlusion": "wool_ao.png", "Sheen Weight": "wool_sheen.png"}


def test_order_of_input_does_not_change_the_match():
    names = ["leather_ao.png", "leather_height.exr", "leather_basecolor.png", "leather_normal.png"]
    assert match_texture_set(names) == match_texture_set(list(reversed(names)))


def test_polyhaven_prefers_opengl_normal_and_strips_prefix_and_suffix():
    files = ["rusty_metal_02_ao_1k.jpg", "rusty_metal_02_arm_1k.jpg", "rusty_metal_02_diff_1k.jpg",
             "rusty_metal_02_disp_1k.png", "rusty_metal_02_nor_dx_1k.exr", "rusty_metal_02_nor_gl_1k.exr",
             "rusty_metal_02_rough_1k.exr", "rusty_metal_02_spec_1k.png"]
    assert match_texture_set(files) == {
        "Ambient Occlusion": "rusty_metal_02_ao_1k.jpg", "Base Color": "rusty_metal_02_diff_1k.jpg",
        "Displacement": "rusty_metal_02_disp_1k.png", "Normal": "rusty_metal_02_nor_gl_1k.exr",
        "Roughness": "rusty_metal_02_rough_1k.exr", "Specular IOR Level": "rusty_metal_02_spec_1k.png"}


def test_directx_normal_alone_is_never_used():
    m = match_texture_set(["brick_diff.png", "brick_nor_dx.png"])
    assert "Normal" not in m and m["Base Color"] == "brick_diff.png"
    assert is_directx_normal("brick_nor_dx.png") and is_directx_normal("x_normal_directx_1k.png")
    assert not is_directx_normal("brick_nor_gl.png")


def test_poliigon_with_directories_and_junk_files():
    files = [f"d/MetalSpottyDiscoloration001_{s}.jpg" for s in
             ("COL_2K_METALNESS", "Cube", "DISP_2K_METALNESS", "Flat", "METALNESS_2K_METALNESS",
              "NRM_2K_METALNESS", "ROUGHNESS_2K_METALNESS", "Sphere")]
    m = match_texture_set(files)
    stem = "d/MetalSpottyDiscoloration001_"
    assert m == {"Base Color": stem + "COL_2K_METALNESS.jpg", "Displacement": stem + "DISP_2K_METALNESS.jpg",
                 "Metallic": stem + "METALNESS_2K_METALNESS.jpg", "Normal": stem + "NRM_2K_METALNESS.jpg",
                 "Roughness": stem + "ROUGHNESS_2K_METALNESS.jpg"}


def test_ambientcg_camel_case():
    files = ["MetalPlates001_1K-JPG.usda", "MetalPlates001_1K_Color.jpg", "MetalPlates001_1K_Displacement.jpg",
             "MetalPlates001_1K_Metalness.jpg", "MetalPlates001_1K_NormalDX.jpg", "MetalPlates001_1K_NormalGL.jpg",
             "MetalPlates001_1K_Roughness.jpg", "MetalPlates001_PREVIEW.jpg"]
    m = match_texture_set(files)
    assert m["Normal"] == "MetalPlates001_1K_NormalGL.jpg"
    assert m["Base Color"] == "MetalPlates001_1K_Color.jpg"
    assert m["Metallic"] == "MetalPlates001_1K_Metalness.jpg"


def test_substance_and_single_files():
    m = match_texture_set(["Wool_BaseColor.png", "Wool_Normal.png", "Wool_Roughness.png"])
    assert m == {"Base Color": "Wool_BaseColor.png", "Normal": "Wool_Normal.png", "Roughness": "Wool_Roughness.png"}
    assert match_texture_set(["banana-color.webp"]) == {"Base Color": "banana-color.webp"}
    assert match_texture_set(["README-banana.txt"]) == {}
    assert match_texture_set([]) == {}
    assert match_texture_set(["", ".jpg", " .png", "..."]) == {}


def test_gloss_maps_go_to_roughness_and_are_marked():
    m = match_texture_set(["oak_diffuse.png", "oak_gloss.png"])
    assert m["Roughness"] == "oak_gloss.png"
    assert is_gloss_map("oak_gloss.png") and not is_gloss_map("oak_roughness.png")


def test_paths_are_returned_as_given_and_custom_tags():
    files = [Path("/x/set_a_mask.png"), Path("/x/set_a_col.png")]
    m = match_texture_set(files, tags={"Alpha": ["mask"], "Base Color": ["col"]})
    assert m == {"Alpha": files[0], "Base Color": files[1]}


def test_data_sockets():
    assert "Base Color" not in DATA_SOCKETS and "Emission Color" not in DATA_SOCKETS
    assert {"Normal", "Roughness", "Displacement", "Specular IOR Level", "Ambient Occlusion"} <= DATA_SOCKETS


def test_folder(tmp_path):
    for n in ("m_basecolor.png", "m_normal.png", "m_height.exr", "notes.txt", ".m_roughness.png"):
        (tmp_path / n).write_bytes(b"")
    found = texture_set_from_folder(tmp_path)
    assert {k: p.name for k, p in found.items()} == {"Base Color": "m_basecolor.png", "Normal": "m_normal.png",
                                                     "Displacement": "m_height.exr"}
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "photo.png").write_bytes(b"")
    with pytest.raises(BTFFormatError, match="none named like a texture map"):
        texture_set_from_folder(empty)
    with pytest.raises(BTFFormatError, match="not a folder"):
        texture_set_from_folder(tmp_path / "missing")
