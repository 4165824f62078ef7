"""blender_addon.material on the real bpy (4.2 and 5.0): the Principled node setup of a texture set.

Texture sets are written here with OpenImageIO following the btf fit contract (16-bit sRGB base
colour, 16-bit linear data maps, float height in mm), small enough to load in milliseconds.
"""
import json
from pathlib import Path

import bpy
import numpy as np
import pytest

from blender_addon import material as bmat
from btf_core.errors import BTFFormatError, BTFValueError
from btf_core.imageio import write_image

W, H = 16, 12  # texels
TEXEL_MM = 0.25


def srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def texture_maps(w=W, h=H, seed=0):
    """Linear maps (H, W[, 3]): base colour, unit OpenGL normals, roughness, specular, height mm, AO."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    base = np.stack([0.15 + 0.6 * xx / (w - 1), 0.2 + 0.5 * yy / (h - 1), 0.3 + 0.2 * np.sin(xx) ** 2], -1)
    sx = 0.35 * np.sin(2 * np.pi * xx / w)
    sy = 0.25 * np.cos(2 * np.pi * yy / h)
    n = np.stack([-sx, -sy, np.ones_like(sx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rough = 0.3 + 0.4 * (xx + yy) / (w + h - 2)
    spec = 0.4 + 0.2 * np.cos(yy) ** 2
    height = 0.05 * np.sin(2 * np.pi * xx / w)
    ao = 0.8 + 0.2 * np.cos(xx) ** 2
    return {"basecolor": base, "normal": n, "roughness": rough, "specular": spec, "height": height, "ao": ao}


def make_texture_set(folder: Path, name="swatch", maps=None, sheen=False) -> Path:
    """A texture set in the btf fit layout; returns the json path."""
    folder.mkdir(parents=True, exist_ok=True)
    m = maps or texture_maps()
    files = {k: f"{name}_{k}.png" for k in ("basecolor", "normal", "roughness", "specular", "ao")}
    files["height"] = f"{name}_height.exr"
    write_image(folder / files["basecolor"], srgb(m["basecolor"]), dtype="uint16")
    write_image(folder / files["normal"], (m["normal"] + 1) / 2, dtype="uint16")
    for k in ("roughness", "specular", "ao"):
        write_image(folder / files[k], m[k], dtype="uint16")
    write_image(folder / files["height"], m["height"], dtype="float")
    if sheen:
        files["sheen"] = f"{name}_sheen.png"
        write_image(folder / files["sheen"], np.full((H, W), 0.5), dtype="uint16")
    h, w = m["roughness"].shape
    rec = {"format": "btf-textureset", "version": 1, "name": name, "width": w, "height": h,
           "texel_mm": [TEXEL_MM, TEXEL_MM], "size_mm": [w * TEXEL_MM, h * TEXEL_MM], "maps": files,
           "colour_space": {k: ("sRGB" if k == "basecolor" else "Non-Color") for k in files},
           "normal_convention": "OpenGL", "height_unit": "mm",
           "constants": {"ior": 1.5, **({"sheen_roughness": 0.4, "sheen_tint": [1, 1, 1]} if sheen else {})},
           "source": {}, "fit": {}}
    path = folder / f"{name}_textureset.json"
    path.write_text(json.dumps(rec))
    return path


def pixels(img) -> np.ndarray:
    """(H, W, 4) float pixels of a Blender image, row 0 at the top."""
    w, h = img.size
    a = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(a)
    return a.reshape(h, w, img.channels)[::-1]


def tex_nodes(mat):
    return {n.label: n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"}


def test_material_from_a_fitted_texture_set(tmp_path):
    maps = texture_maps()
    path = make_texture_set(tmp_path / "set", maps=maps, sheen=True)
    mat = bmat.build_material(path)
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    texs = tex_nodes(mat)
    assert set(texs) == {"Base Color", "Normal", "Roughness", "Specular IOR Level", "Displacement",
                         "Ambient Occlusion", "Sheen Weight"}
    # images load (no pink): real pixels, the values written
    for label, node in texs.items():
        img = node.image
        assert img.size[:] == (W, H), label
        px = pixels(img)
        assert img.has_data and np.isfinite(px).all(), label
    assert np.allclose(pixels(texs["Roughness"].image)[..., 0], maps["roughness"], atol=1e-4)
    assert np.allclose(pixels(texs["Displacement"].image)[..., 0], maps["height"], atol=1e-6)
    assert np.allclose(pixels(texs["Base Color"].image)[..., :3], maps["basecolor"], atol=2e-3)  # sRGB undone
    # colour spaces: base colour sRGB, every data map Non-Color
    assert not texs["Base Color"].image.colorspace_settings.is_data
    assert texs["Base Color"].image.colorspace_settings.name == "sRGB"
    for label in ("Normal", "Roughness", "Specular IOR Level", "Displacement", "Ambient Occlusion", "Sheen Weight"):
        assert texs[label].image.colorspace_settings.is_data, label
        assert texs[label].image.colorspace_settings.name == "Non-Color", label
    # wiring
    linked = lambda sock: sock.links[0].from_node if sock.is_linked else None
    assert linked(bsdf.inputs["Base Color"]) == texs["Base Color"]
    assert linked(bsdf.inputs["Roughness"]) == texs["Roughness"]
    assert linked(bsdf.inputs["Specular IOR Level"]) == texs["Specular IOR Level"]
    assert linked(bsdf.inputs["Sheen Weight"]) == texs["Sheen Weight"]
    nm = linked(bsdf.inputs["Normal"])
    assert nm.bl_idname == "ShaderNodeNormalMap" and nm.space == "TANGENT"
    assert linked(nm.inputs["Color"]) == texs["Normal"]
    out = next(n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    disp = linked(out.inputs["Displacement"])
    assert disp.bl_idname == "ShaderNodeDisplacement" and linked(disp.inputs["Height"]) == texs["Displacement"]
    assert disp.inputs["Scale"].default_value == pytest.approx(0.001)  # mm -> m
    assert not texs["Ambient Occlusion"].outputs["Color"].is_linked  # loaded, unconnected (as Node Wrangler)
    assert bsdf.inputs["Sheen Roughness"].default_value == pytest.approx(0.4)
    # metric UVs -> image coordinates: one repeat per size_mm, top-left corner at the UV origin
    mapping = next(n for n in nodes if n.bl_idname == "ShaderNodeMapping")
    assert tuple(mapping.inputs["Scale"].default_value) == pytest.approx((1000 / (W * TEXEL_MM), 1000 / (H * TEXEL_MM), 1))
    assert tuple(mapping.inputs["Location"].default_value) == pytest.approx((0, 1, 0))
    for node in texs.values():
        assert linked(node.inputs["Vector"]) == mapping and node.interpolation == "Linear"
    frames = {n.label for n in nodes if n.bl_idname == "NodeFrame"}
    assert frames == {"Texture coordinates", "Texture maps", "Surface"}
    assert all(n.parent is not None for n in nodes if n.bl_idname != "NodeFrame")
    assert Path(mat["btf_textureset"]) == path


def test_paths_absolute_unsaved_relative_when_saved_and_packed(tmp_path):
    path = make_texture_set(tmp_path / "elsewhere")
    mat = bmat.build_material(path, "unsaved")
    for node in tex_nodes(mat).values():
        assert Path(node.image.filepath).is_absolute() and Path(node.image.filepath).is_file()
    blend = tmp_path / "project" / "scene.blend"
    blend.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    mat = bmat.build_material(path, "saved")
    for node in tex_nodes(mat).values():
        fp = node.image.filepath
        assert fp.startswith("//textures/swatch/"), fp
        assert (blend.parent / fp[2:]).is_file()  # copied beside the .blend, so the folder travels
    mat = bmat.build_material(path, "packed", pack=True)
    assert all(n.image.packed_file is not None for n in tex_nodes(mat).values())


def test_folder_of_node_wrangler_named_maps(tmp_path):
    m = texture_maps()
    d = tmp_path / "polyhaven"
    d.mkdir()
    write_image(d / "rock_diff_2k.png", srgb(m["basecolor"]), dtype="uint16")
    write_image(d / "rock_nor_gl_2k.png", (m["normal"] + 1) / 2, dtype="uint16")
    write_image(d / "rock_nor_dx_2k.png", (m["normal"] * [1, -1, 1] + 1) / 2, dtype="uint16")
    write_image(d / "rock_gloss_2k.png", 1 - m["roughness"], dtype="uint16")
    write_image(d / "rock_disp_2k.png", 0.5 + m["height"], dtype="uint16")
    mat = bmat.build_material(d, size_mm=(40.0, 30.0), displacement=False)
    texs = tex_nodes(mat)
    assert Path(texs["Normal"].image.filepath).name == "rock_nor_gl_2k.png"
    assert texs["Normal"].image.colorspace_settings.is_data
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    inv = bsdf.inputs["Roughness"].links[0].from_node
    assert inv.bl_idname == "ShaderNodeInvert"  # gloss -> roughness
    assert inv.inputs["Color"].links[0].from_node == texs["Roughness"]
    out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    assert not out.inputs["Displacement"].is_linked
    mapping = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeMapping")
    assert tuple(mapping.inputs["Scale"].default_value)[:2] == pytest.approx((25.0, 1000 / 30))


def test_bad_texture_sets(tmp_path):
    path = make_texture_set(tmp_path / "set")
    rec = json.loads(path.read_text())
    (tmp_path / "set" / rec["maps"]["normal"]).unlink()
    with pytest.raises(BTFFormatError, match=r"swatch_textureset.json: maps: map 'normal': file 'swatch_normal.png'"):
        bmat.build_material(path)
    bad = tmp_path / "bad_textureset.json"
    bad.write_text(json.dumps({**rec, "format": "something"}))
    with pytest.raises(BTFFormatError, match="format 'something'; expected 'btf-textureset'"):
        bmat.build_material(bad)
    bad.write_text(json.dumps({**rec, "size_mm": [0, 3]}))
    with pytest.raises(BTFFormatError, match=r"size_mm \[0, 3\]"):
        bmat.build_material(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BTFFormatError, match="image file"):
        bmat.build_material(empty)
    assert not [m for m in bpy.data.materials]  # nothing half-built


def grid_plane(sx, sy):
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    obj = bpy.data.objects.new("plane", me)
    obj.scale = (sx, sy, 1)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    return obj


def test_metric_uvs():
    obj = grid_plane(2.0, 0.5)  # a 2 m x 0.5 m plane with a square 0..1 unwrap: not isometric
    with pytest.raises(BTFValueError, match="no UV map 'other'"):
        bmat.ensure_metric_uvs(obj, "other")
    s = bmat.ensure_metric_uvs(obj)
    assert s == pytest.approx(1.0)  # area 1 m^2 over UV area 1
    uv = np.empty(8)
    obj.data.uv_layers.active.data.foreach_get("uv", uv)
    uv = uv.reshape(4, 2)
    assert uv[:, 0].min() == pytest.approx(0) and uv[:, 1].max() == pytest.approx(0)  # top left at the origin

    # a cylinder: u = r phi from +x counter-clockwise, v = z - z_top, continuous across the seam
    n, r, h = 24, 0.03, 0.05
    phi = 2 * np.pi * np.arange(n) / n
    verts = [(r * np.cos(p), r * np.sin(p), z) for z in (-h / 2, h / 2) for p in phi]
    faces = [(i, (i + 1) % n, n + (i + 1) % n, n + i) for i in range(n)]
    me = bpy.data.meshes.new("cyl")
    me.from_pydata(verts, [], faces)
    cyl = bpy.data.objects.new("cyl", me)
    bmat.uv_unwrap_cylinder(cyl, texture_scale=2.0)
    uv = np.empty(len(me.loops) * 2)
    me.uv_layers["UVMap"].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    lv = np.empty(len(me.loops), int)
    me.loops.foreach_get("vertex_index", lv)
    co = np.array(verts)[lv]
    assert np.allclose(uv[:, 1], (co[:, 2] - h / 2) / 2.0, atol=1e-7)
    per_face = uv[:, 0].reshape(n, 4)
    assert np.ptp(per_face, axis=1).max() == pytest.approx(r * 2 * np.pi / n / 2.0, rel=1e-5)  # no face spans the seam
    assert per_face.max() == pytest.approx(r * 2 * np.pi / 2.0, rel=1e-6)
    with pytest.raises(BTFValueError, match="texture_scale"):
        bmat.uv_unwrap_cylinder(cyl, texture_scale=0)


def _uvs(obj) -> np.ndarray:
    layer = obj.data.uv_layers.active
    uv = np.empty(len(layer.data) * 2)
    layer.data.foreach_get("uv", uv)
    return uv.reshape(-1, 2)


def test_set_metric_uvs_box_keeps_metres_on_every_face_and_is_not_mirrored():
    me = bpy.data.meshes.new("box")
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(me)
    bm.free()
    obj = bpy.data.objects.new("box", me)
    obj.scale = (2.0, 0.5, 0.25)  # a 2 x 0.5 x 0.25 m box: every face a different size
    obj.location = (3.0, 0.0, 0.0)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    line = bmat.set_metric_uvs(obj, "BOX")
    assert "box" in line
    uv = _uvs(obj)
    M = np.array(obj.matrix_world)
    for poly in me.polygons:
        loops = list(poly.loop_indices)
        world = [M[:3, :3] @ np.array(me.vertices[me.loops[i].vertex_index].co) + M[:3, 3] for i in loops]
        # every edge as long in UV as on the object: metres of surface
        for a, b in zip(range(len(loops)), list(range(1, len(loops))) + [0]):
            assert np.linalg.norm(uv[loops[a]] - uv[loops[b]]) == pytest.approx(np.linalg.norm(world[a] - world[b]))
        # seen from outside, the texture is not mirrored: the UV winding follows the face's
        q = uv[loops]
        signed = 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
        assert signed > 0, poly.normal


def test_set_metric_uvs_operator_and_its_errors(tmp_path):
    import blender_addon
    blender_addon.register()
    try:
        obj = grid_plane(2.0, 0.5)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.btf.set_metric_uvs(mode="KEEP") == {"FINISHED"}
        uv = _uvs(obj)
        # the 1 m^2 plane's square unwrap: 1 m^2 of UV, its top left at the origin
        assert np.ptp(uv[:, 0]) * np.ptp(uv[:, 1]) == pytest.approx(1.0)
        assert uv[:, 0].min() == pytest.approx(0) and uv[:, 1].max() == pytest.approx(0)
        obj.scale = (4.0, 1.0, 1.0)  # 4 m^2 now: the unwrap scaled to match
        bpy.context.view_layer.update()
        assert bpy.ops.btf.set_metric_uvs(mode="KEEP") == {"FINISHED"}
        assert np.ptp(_uvs(obj)[:, 0]) * np.ptp(_uvs(obj)[:, 1]) == pytest.approx(4.0)
        assert bpy.ops.btf.set_metric_uvs(mode="CYLINDER") == {"FINISHED"}
        empty = bpy.data.objects.new("empty", None)
        bpy.context.scene.collection.objects.link(empty)
        bpy.context.view_layer.objects.active = empty
        assert not bpy.ops.btf.set_metric_uvs.poll()  # a mesh only
        with pytest.raises(BTFValueError, match="UV mode 'SPHERE'"):
            bmat.set_metric_uvs(obj, "SPHERE")
    finally:
        blender_addon.unregister()
