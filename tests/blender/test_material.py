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


def mapping_node(mat):
    return next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeMapping")


_MATH = {"MULTIPLY": lambda a, b: a * b, "DIVIDE": lambda a, b: a / b, "ADD": lambda a, b: a + b,
         "SUBTRACT": lambda a, b: a - b}


def evaluate(socket):
    """What an input socket receives, following links through the node kinds a Mapping's Scale may
    come from (Value, Math, Combine XYZ): the tree's own arithmetic, independent of material.py's."""
    if not socket.is_linked:
        v = socket.default_value
        return tuple(v) if hasattr(v, "__len__") else float(v)
    node = socket.links[0].from_node
    if node.bl_idname == "ShaderNodeValue":
        return float(node.outputs[0].default_value)
    if node.bl_idname == "ShaderNodeMath":
        return _MATH[node.operation](evaluate(node.inputs[0]), evaluate(node.inputs[1]))
    if node.bl_idname == "ShaderNodeCombineXYZ":
        return tuple(evaluate(node.inputs[k]) for k in "XYZ")
    raise AssertionError(f"unexpected node {node.bl_idname} before the Mapping")


def effective_scale(mat):
    return evaluate(mapping_node(mat).inputs["Scale"])


def srgb_to_linear(x):
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def bilinear_repeat(img, s, t):
    """Blender's Linear, Repeat image lookup at image coordinates (s, t) (0..1 a repeat, t up); ``img``
    (H, W, C) with row 0 at the bottom; texel centres at (i + 0.5) / W."""
    h, w = img.shape[:2]
    x, y = s * w - 0.5, t * h - 0.5
    i, j = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - i)[..., None], (y - j)[..., None]
    at = lambda jj, ii: img[jj % h, ii % w]
    return (1 - fy) * ((1 - fx) * at(j, i) + fx * at(j, i + 1)) + fy * ((1 - fx) * at(j + 1, i) + fx * at(j + 1, i + 1))


def bake_base_colour(obj, mat, w=40, h=20) -> np.ndarray:
    """The material's base colour over the UV square 0..1 of ``obj``, baked by Cycles at each pixel's
    centre ((h, w, 3), row 0 at v = 0): the base-colour map routed to an Emission shader, baked EMIT,
    so nothing but the texture lookup (the Mapping) shapes it. Rewires ``mat``."""
    tree = mat.node_tree
    out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    em = tree.nodes.new("ShaderNodeEmission")
    tree.links.new(tex_nodes(mat)["Base Color"].outputs["Color"], em.inputs["Color"])
    tree.links.new(em.outputs["Emission"], out.inputs["Surface"])
    img = bpy.data.images.new(f"bake {mat.name}", w, h, float_buffer=True)
    target = tree.nodes.new("ShaderNodeTexImage")
    target.image = img
    tree.nodes.active = target  # the bake's target
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1  # one sample: at the pixel's centre
    for ob in scene.objects:
        ob.select_set(ob == obj)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.object.bake(type="EMIT", margin=0) == {"FINISHED"}
    return pixels(img)[::-1, :, :3]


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
    mapping = mapping_node(mat)
    assert effective_scale(mat) == pytest.approx((1000 / (W * TEXEL_MM), 1000 / (H * TEXEL_MM), 1))
    assert tuple(mapping.inputs["Location"].default_value) == pytest.approx((0, 1, 0))
    # the Scale's factors are inputs the artist can edit, in the coordinates' frame
    assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((W * TEXEL_MM, H * TEXEL_MM)),
                                         "uv_span_m": pytest.approx((1, 1))}
    for name in (bmat.SIZE_W, bmat.SIZE_H, bmat.SPAN_U, bmat.SPAN_V):
        assert nodes[name].bl_idname == "ShaderNodeValue" and nodes[name].label == name
        assert nodes[name].parent == nodes["Texture coordinates"]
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
    assert effective_scale(mat)[:2] == pytest.approx((25.0, 1000 / 30))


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


# ---- real-world size -----------------------------------------------------------------------------

def test_size_inputs_render_exactly_as_the_constant_scale_did(tmp_path):
    """Metric UVs (span 1): the Cycles bake through the size inputs is the bake through the constant
    Scale (1000 / w, 1000 / h, 1) materials had before the inputs, to the bit."""
    mat = bmat.build_material(make_texture_set(tmp_path / "set"), size_mm=(300.0, 170.0))  # 1000 / size inexact
    before = mat.copy()
    tree = before.node_tree
    scale = mapping_node(before).inputs["Scale"]
    tree.links.remove(scale.links[0])
    scale.default_value = (1000 / 300.0, 1000 / 170.0, 1.0)
    obj = grid_plane(1.0, 1.0)  # 1 x 1 m with UVs 0..1: metric UVs
    now = bake_base_colour(obj, mat)
    assert np.array_equal(now, bake_base_colour(obj, before))
    assert np.ptp(now) > 0.1  # the texture, not a constant


def test_uv_span_of_a_plane_with_0_1_uvs():
    obj = grid_plane(2.0, 1.0)  # a 2 m x 1 m plane, its UVs 0..1
    assert bmat.uv_span(obj) == pytest.approx((2.0, 1.0), abs=1e-6)
    obj.rotation_euler = (0.3, 0.2, 0.1)  # rigid motions change nothing
    bpy.context.view_layer.update()
    assert bmat.uv_span(obj) == pytest.approx((2.0, 1.0), abs=1e-6)
    obj.rotation_euler = (0, 0, 0)
    bpy.context.view_layer.update()
    bmat.set_metric_uvs(obj, "BOX")  # metric UVs (a projection, isometric on a face along the axes)
    assert bmat.uv_span(obj) == pytest.approx((1.0, 1.0), abs=1e-6)


def test_real_world_size_on_0_1_uvs_puts_each_texel_where_its_size_says(tmp_path):
    """A 2 x 1 m plane with UVs 0..1 and a 400 x 250 mm texture: the bake at UV (u, v), the surface
    point (2u, v) m, shows the texture at (x / 0.4 m, 1 + y / 0.25 m) repeats (top left at the UV origin)."""
    mat = bmat.build_material(make_texture_set(tmp_path / "set"))
    obj = grid_plane(2.0, 1.0)
    line = bmat.set_real_world_size(mat, (400.0, 250.0), obj=obj)
    assert "400 x 250 mm" in line and "2 x 1 m" in line
    assert effective_scale(mat) == pytest.approx((5.0, 4.0, 1.0))
    assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((400, 250)), "uv_span_m": pytest.approx((2, 1))}
    assert tuple(mat["btf_size_mm"]) == pytest.approx((400, 250))
    assert tuple(mat["btf_uv_span_m"]) == pytest.approx((2, 1), abs=1e-6)
    got = bake_base_colour(obj, mat)
    h, w = got.shape[:2]
    v, u = np.mgrid[0:h, 0:w]
    x_m, y_m = 2.0 * (u + 0.5) / w, 1.0 * (v + 0.5) / h
    written = np.round(srgb(texture_maps()["basecolor"]) * 65535) / 65535  # the PNG, row 0 at the top
    # Cycles filters this 16-bit sRGB map in sRGB and converts the result to linear
    expect = srgb_to_linear(bilinear_repeat(written[::-1], x_m / 0.4, 1 + y_m / 0.25))
    assert np.abs(got - expect).max() < 2e-3
    wrong = srgb_to_linear(bilinear_repeat(written[::-1], x_m / 0.4 * 1.01, 1 + y_m / 0.25))
    assert np.abs(got - wrong).max() > 0.05  # the check sees a 1 % error in the span


def test_real_world_size_keeps_what_is_not_given_and_updates_the_size(tmp_path):
    mat = bmat.build_material(make_texture_set(tmp_path / "set"))
    bmat.set_real_world_size(mat, uv_span_m=(3.0, 0.5))
    assert bmat.real_world_size(mat)["size_mm"] == pytest.approx((W * TEXEL_MM, H * TEXEL_MM))
    bmat.set_real_world_size(mat, size_mm=(120.0, 80.0))
    assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((120, 80)), "uv_span_m": pytest.approx((3, 0.5))}
    nodes = mat.node_tree.nodes
    assert nodes[bmat.SIZE_W].outputs[0].default_value == pytest.approx(120.0)
    assert nodes[bmat.SIZE_H].outputs[0].default_value == pytest.approx(80.0)
    assert tuple(mat["btf_size_mm"]) == pytest.approx((120, 80))
    assert effective_scale(mat) == pytest.approx((3 * 1000 / 120, 0.5 * 1000 / 80, 1))
    assert effective_scale(mat)[:2] == pytest.approx(bmat.mapping_scale((120, 80), (3, 0.5))[:2])
    # an artist's edit in the Shader Editor is what the material holds, and what a later call keeps
    nodes[bmat.SPAN_U].outputs[0].default_value = 1.5
    bmat.set_real_world_size(mat, size_mm=(60.0, 80.0))
    assert bmat.real_world_size(mat)["uv_span_m"] == pytest.approx((1.5, 0.5))


def test_real_world_size_on_a_material_built_before_the_inputs(tmp_path):
    """A .blend of an earlier version: a constant Scale. It gets the inputs, its size kept."""
    mat = bmat.build_material(make_texture_set(tmp_path / "set"), size_mm=(40.0, 30.0))
    nodes = mat.node_tree.nodes
    for n in [n for n in nodes if n.bl_idname in ("ShaderNodeValue", "ShaderNodeMath", "ShaderNodeCombineXYZ")]:
        nodes.remove(n)
    mapping_node(mat).inputs["Scale"].default_value = (25.0, 1000 / 30, 1.0)
    assert bmat.real_world_size(mat) is None
    bmat.set_real_world_size(mat, uv_span_m=(2.0, 2.0))
    assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((40, 30)), "uv_span_m": pytest.approx((2, 2))}
    assert effective_scale(mat) == pytest.approx((50.0, 2000 / 30, 1.0))
    assert nodes[bmat.SIZE_W].parent == nodes["Texture coordinates"]


def test_real_world_size_errors_change_nothing(tmp_path):
    mat = bmat.build_material(make_texture_set(tmp_path / "set"))
    before = bmat.real_world_size(mat)
    plain = bpy.data.materials.new("plain")
    with pytest.raises(BTFValueError, match="material 'plain': not built by the BTF add-on"):
        bmat.set_real_world_size(plain, (100.0, 100.0))
    for bad in ((0.0, 10.0), (-5.0, 10.0), (float("nan"), 10.0), (10.0,), "wide"):
        with pytest.raises(BTFValueError, match=r"size_mm .*; expected two positive numbers in mm"):
            bmat.set_real_world_size(mat, bad)
    with pytest.raises(BTFValueError, match=r"uv_span_m \(1.0, 0.0\); expected two positive numbers in metres"):
        bmat.set_real_world_size(mat, uv_span_m=(1.0, 0.0))
    me = bpy.data.meshes.new("bare")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0)], [], [(0, 1, 2)])
    bare = bpy.data.objects.new("bare", me)
    with pytest.raises(BTFValueError, match="object 'bare': no UV map; unwrap it first"):
        bmat.set_real_world_size(mat, (100.0, 100.0), obj=bare)
    empty = bpy.data.objects.new("empty", None)
    with pytest.raises(BTFValueError, match="object 'empty': not a mesh with faces"):
        bmat.set_real_world_size(mat, obj=empty)
    with pytest.raises(BTFValueError, match="expected one of them"):
        bmat.set_real_world_size(mat, uv_span_m=(1.0, 1.0), obj=grid_plane(1.0, 1.0))
    assert bmat.real_world_size(mat) == before
    assert tuple(mat["btf_size_mm"]) == pytest.approx(before["size_mm"])


def test_real_world_size_operator_on_the_active_object(tmp_path):
    import blender_addon
    blender_addon.register()
    try:
        mat = bmat.build_material(make_texture_set(tmp_path / "set"))
        obj = grid_plane(2.0, 1.0)
        obj.data.materials.append(mat)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.btf.real_world_size(mode="OBJECT", width_mm=400.0, height_mm=250.0) == {"FINISHED"}
        assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((400, 250)), "uv_span_m": pytest.approx((2, 1))}
        assert bpy.ops.btf.real_world_size(mode="METRIC") == {"FINISHED"}  # size 0 x 0: kept
        assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((400, 250)), "uv_span_m": pytest.approx((1, 1))}
        assert bpy.ops.btf.real_world_size(mode="SPAN", span_u=0.5, span_v=0.25, width_mm=100.0,
                                           height_mm=50.0) == {"FINISHED"}
        assert bmat.real_world_size(mat) == {"size_mm": pytest.approx((100, 50)),
                                             "uv_span_m": pytest.approx((0.5, 0.25))}
        assert tuple(mat["btf_size_mm"]) == pytest.approx((100, 50))
        with pytest.raises(RuntimeError, match="size_mm"):  # one of the two given: the other is not a size
            bpy.ops.btf.real_world_size(mode="METRIC", width_mm=100.0)
        obj.data.materials[0] = bpy.data.materials.new("plain")
        with pytest.raises(RuntimeError, match="not built by the BTF add-on"):
            bpy.ops.btf.real_world_size(mode="METRIC")
        obj.data.materials.clear()
        assert not bpy.ops.btf.real_world_size.poll()  # no material to size
    finally:
        blender_addon.unregister()
