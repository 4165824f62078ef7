"""Texture-set presets on the real bpy (4.2 and 5.0): the material of every preset, Blender's own glTF
exporter on it, and Node Wrangler's own Principled texture setup on a set's height map.

The sets are written by ``btf_core.fit.textureset.write_texture_set`` from a small fit result with
known maps, so each check compares with the fitted values themselves.
"""
import importlib
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from blender_addon import material as bmat
from btf_core.fit.fit import FitResult
from btf_core.fit.textureset import PRESETS, _read_map, read_texture_set, write_texture_set

W, H = 8, 4
Q8 = 0.5 / 255 + 1e-6  # an 8-bit file's quantisation
Q16 = 0.5 / 65535 + 1e-6


def srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def fitted(seed=0, sheen=False) -> FitResult:
    """A fit result with smooth, varied maps (what btf fit hands write_texture_set)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    n = np.stack([0.3 * np.sin(2 * np.pi * xx / W), -0.2 * np.cos(2 * np.pi * yy / H), np.ones((H, W))], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    h = 0.08 * np.sin(2 * np.pi * xx / W) + 0.03 * np.cos(2 * np.pi * yy / H)  # mm
    return FitResult(rng.uniform(0.05, 0.9, (H, W, 3)), n, rng.uniform(0.2, 0.9, (H, W)),
                     rng.uniform(0.1, 0.95, (H, W)), rng.uniform(0, 1, (H, W)) if sheen else None,
                     h - h.mean(), rng.uniform(0.5, 1, (H, W)), (0.25, 0.25), {"ior": 1.5},
                     {"holdout": {"rmse": 0.01, "log_rmse": 0.1, "values": 10}}, rng.gamma(2.0, 0.05, (H, W)))


def plane_with(mat):
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    me.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    obj = bpy.data.objects.new("plane", me)
    bpy.context.scene.collection.objects.link(obj)
    me.materials.append(mat)
    return obj


# The export runs in a child process: after any glTF export, the bpy 4.2.0 module crashes as its
# interpreter exits (a bare plane does it too), which would fail the whole test run; the child
# leaves with os._exit once the file is written.
_EXPORT = """
import os, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
print("EXPORT=" + ",".join(bpy.ops.export_scene.gltf(filepath=sys.argv[2], export_format="GLTF_SEPARATE")),
      flush=True)
os._exit(0)
"""


def export_gltf(folder: Path) -> tuple[dict, Path]:
    """The scene through Blender's own glTF exporter (separate files): the parsed .gltf, its folder."""
    out = folder / "scene.gltf"
    folder.mkdir(parents=True)
    blend = folder.parent / "scene_for_gltf.blend"
    # absolute image paths: the child opens the file from another folder
    assert bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True, relative_remap=False) == {"FINISHED"}
    r = subprocess.run([sys.executable, "-c", _EXPORT, str(blend), str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "EXPORT=FINISHED" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads(out.read_text()), folder


def image_of(doc, folder, info) -> tuple[np.ndarray, Path]:
    """The pixels (H, W, C) of the image a textureInfo points at, and its file."""
    source = doc["textures"][info["index"]]["source"]
    f = folder / doc["images"][source]["uri"]
    return _read_map(f).astype(np.float64), f


def bsdf_of(mat):
    return next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")


# ---- glTF: Blender's exporter keeps the material ---------------------------------------------------

def test_gltf_preset_survives_blenders_gltf_exporter(tmp_path):
    r = fitted()
    rec = write_texture_set(r, tmp_path / "set", "swatch", preset="gltf")
    mat = bmat.build_material(rec["json"])
    plane_with(mat)
    doc, folder = export_gltf(tmp_path / "gltf")
    m = doc["materials"][0]
    pbr = m["pbrMetallicRoughness"]

    base, f = image_of(doc, folder, pbr["baseColorTexture"])
    assert np.abs(base[..., :3] - srgb(r.base_color)).max() < Q8  # sRGB-encoded, 8-bit
    assert f.read_bytes() == (tmp_path / "set" / rec["maps"]["basecolor"]).read_bytes()  # the file itself
    normal, f = image_of(doc, folder, m["normalTexture"])
    assert np.abs(normal[..., :3] - (r.normal + 1) / 2).max() < Q8  # OpenGL, as glTF's normalTexture
    assert f.read_bytes() == (tmp_path / "set" / rec["maps"]["normal"]).read_bytes()
    # roughness in G, metallic in B, and the occlusion: the R of the same image (the ORM, copied as it is)
    orm, f = image_of(doc, folder, pbr["metallicRoughnessTexture"])
    assert np.abs(orm[..., 1] - r.roughness).max() < Q8
    assert np.abs(orm[..., 2]).max() == 0.0 and pbr.get("metallicFactor", 1.0) in (0.0, 1.0)
    assert m["occlusionTexture"]["index"] == pbr["metallicRoughnessTexture"]["index"]
    assert np.abs(orm[..., 0] - r.ao).max() < Q8
    assert f.read_bytes() == (tmp_path / "set" / rec["maps"]["orm"]).read_bytes()
    # Specular IOR Level: KHR_materials_specular's texture (its alpha) with specularColorFactor 2, so that
    # glTF's F0 = 0.04 x 2 x level, Blender's at IOR 1.5
    spec = m["extensions"]["KHR_materials_specular"]
    s, _ = image_of(doc, folder, spec["specularTexture"])
    assert np.abs(s[..., 3] - r.specular).max() < Q8
    assert spec["specularColorFactor"] == pytest.approx([2, 2, 2], abs=1e-6)
    assert spec.get("specularFactor", 1.0) == 1.0
    assert "KHR_materials_specular" in doc["extensionsUsed"]
    # what glTF has no place for: the height (no height map in glTF 2.0)
    assert not [i for i in doc["images"] if "height" in i["uri"]]
    # the material renders as before: Roughness and Metallic from the ORM's channels, AO not in the BSDF
    bsdf = bsdf_of(mat)
    sep = bsdf.inputs["Roughness"].links[0].from_node
    assert sep.bl_idname == "ShaderNodeSeparateColor" and bsdf.inputs["Roughness"].links[0].from_socket.name == "Green"
    assert bsdf.inputs["Metallic"].links[0].from_socket.name == "Blue"
    group = mat.node_tree.nodes[bmat.GLTF_OUTPUT_GROUP]
    assert group.inputs["Occlusion"].links[0].from_socket.name == "Red"


def test_default_preset_through_the_gltf_exporter_keeps_colour_normal_and_roughness(tmp_path):
    """The blender preset, as btf fit always wrote it: base colour and normal go over as they are (16-bit),
    roughness is repacked into an 8-bit metallicRoughness image; AO and height are dropped, and the
    specular texture glTF reads is the grey PNG's alpha, 1 everywhere (the level is lost)."""
    r = fitted()
    rec = write_texture_set(r, tmp_path / "set", "swatch")
    plane_with(bmat.build_material(rec["json"]))
    doc, folder = export_gltf(tmp_path / "gltf")
    m = doc["materials"][0]
    pbr = m["pbrMetallicRoughness"]
    base, _ = image_of(doc, folder, pbr["baseColorTexture"])
    assert np.abs(base[..., :3] - srgb(r.base_color)).max() < Q16
    normal, _ = image_of(doc, folder, m["normalTexture"])
    assert np.abs(normal[..., :3] - (r.normal + 1) / 2).max() < Q16
    mr, _ = image_of(doc, folder, pbr["metallicRoughnessTexture"])
    assert np.abs(mr[..., 1] - r.roughness).max() < Q8  # repacked to 8 bits
    assert pbr["metallicFactor"] == 0
    assert "occlusionTexture" not in m  # AO dropped
    s, _ = image_of(doc, folder, m["extensions"]["KHR_materials_specular"]["specularTexture"])
    assert s.shape[2] == 1 or np.all(s[..., 3] == 1.0)  # glTF reads the alpha: no level survives


# ---- every preset: the material and the maps read back -------------------------------------------

@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_preset_builds_a_material_that_reads_its_maps(tmp_path, preset):
    r = fitted(sheen=True)
    rec = write_texture_set(r, tmp_path / "set", "swatch", preset=preset)
    t = read_texture_set(rec["json"])  # every preset reads back into the fitted maps
    q = Q16 if preset == "blender" else Q8
    assert np.abs(t.roughness - r.roughness).max() < q and np.abs(t.ao - r.ao).max() < q
    assert np.abs(t.normal - r.normal).max() < 6 * q
    mat = bmat.build_material(rec["json"])
    nodes = mat.node_tree.nodes
    for n in nodes:
        if n.bl_idname == "ShaderNodeTexImage":
            assert n.image.size[:] == (W, H) and len(n.image.pixels) == W * H * n.image.channels, n.label
            assert n.image.has_data, n.label  # loaded: no pink
            assert n.image.colorspace_settings.is_data == (n.label != "Base Color"), n.label
    bsdf = bsdf_of(mat)
    rough = bsdf.inputs["Roughness"].links[0]
    nm = bsdf.inputs["Normal"].links[0].from_node
    assert nm.bl_idname == "ShaderNodeNormalMap"
    if preset == "unity":  # HDRP's mask map: smoothness in A, Roughness = 1 - A
        assert rough.from_node.bl_idname == "ShaderNodeMath" and rough.from_node.operation == "SUBTRACT"
        assert rough.from_node.inputs[1].links[0].from_socket.name == "Alpha"
        mask = rough.from_node.inputs[1].links[0].from_node
        assert mask.image.alpha_mode == "CHANNEL_PACKED"
        # the pixels Blender holds are the file's: RGB not multiplied by the smoothness in A
        w, h = mask.image.size
        px = np.empty(w * h * 4, np.float32)
        mask.image.pixels.foreach_get(px)
        px = px.reshape(h, w, 4)[::-1]
        assert np.abs(px[..., 1] - r.ao).max() < Q8 and np.abs(px[..., 3] - (1 - r.roughness)).max() < Q8
    elif preset in ("gltf", "unreal"):
        assert rough.from_node.bl_idname == "ShaderNodeSeparateColor" and rough.from_socket.name == "Green"
    else:
        assert rough.from_node.bl_idname == "ShaderNodeTexImage"
    colour = nm.inputs["Color"].links[0].from_node
    if preset == "unreal":  # DirectX normals: green flipped back before the Normal Map node
        assert colour.bl_idname == "ShaderNodeCombineColor"
        flip = colour.inputs["Green"].links[0].from_node
        assert flip.operation == "SUBTRACT" and flip.inputs[0].default_value == 1.0
    else:
        assert colour.bl_idname == "ShaderNodeTexImage"
    out = next(n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    disp = out.inputs["Displacement"].links[0].from_node
    mid, scale = rec["height_encoding"]["midlevel"], rec["height_encoding"]["scale_m"]
    assert disp.inputs["Midlevel"].default_value == pytest.approx(mid, abs=1e-7)
    assert disp.inputs["Scale"].default_value == pytest.approx(scale, rel=1e-6)
    tex = disp.inputs["Height"].links[0].from_node
    w, h = tex.image.size
    px = np.empty(w * h * tex.image.channels, np.float32)
    tex.image.pixels.foreach_get(px)
    v = px.reshape(h, w, -1)[::-1, :, 0]
    height_m = (v - disp.inputs["Midlevel"].default_value) * disp.inputs["Scale"].default_value
    tol = 1e-9 if preset in ("blender", "gltf") else (np.ptp(r.height_mm) / 65535 + 1e-6) / 1000
    assert np.abs(height_m - r.height_mm / 1000).max() < tol


# ---- Node Wrangler's own Principled setup on the height ------------------------------------------

def node_wrangler_setup(folder: Path):
    """Run Node Wrangler's Principled Texture Setup (Ctrl+Shift+T) on every file of ``folder``, as
    selecting all in its file browser does, on a new material's Principled BSDF; returns the material.
    The operator's own execute(), with the editor context it reads given directly (bpy has no UI)."""
    addon_utils = importlib.import_module("addon_utils")
    addon_utils.enable("node_wrangler", default_set=True)
    ops = importlib.import_module("node_wrangler.operators")
    mat = bpy.data.materials.new("nw")
    if mat.node_tree is None:
        mat.use_nodes = True
    tree = mat.node_tree
    tree.nodes.active = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    files = [SimpleNamespace(name=p.name) for p in sorted(folder.iterdir()) if not p.name.startswith(".")]
    op = SimpleNamespace(directory=str(folder) + "/", files=files, relative_path=False,
                         report=lambda kind, text: None)
    space = SimpleNamespace(edit_tree=tree, node_tree=tree)
    ctx = SimpleNamespace(space_data=space, preferences=bpy.context.preferences)
    assert ops.NWAddPrincipledSetup.execute(op, ctx) == {"FINISHED"}
    return mat


def nw_displacement_m(mat):
    """The displacement in metres that Node Wrangler's Displacement node makes of its height map:
    (pixel - Midlevel) * Scale, per texel (row 0 at the top), and the map's file name."""
    disp = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeDisplacement")
    out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    assert out.inputs["Displacement"].links[0].from_node == disp
    tex = disp.inputs["Height"].links[0].from_node
    img = tex.image
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    v = px.reshape(h, w, img.channels)[::-1, :, 0].astype(np.float64)
    mid, scale = disp.inputs["Midlevel"].default_value, disp.inputs["Scale"].default_value
    return (v - mid) * scale, Path(img.filepath).name, (mid, scale)


def test_node_wranglers_setup_displaces_by_the_fitted_height(tmp_path):
    """With --height-encoding node-wrangler-5 (Blender 5) or node-wrangler-4 (Blender 4), Node Wrangler's
    own setup, its Displacement node left at its defaults, displaces by the fitted height in metres; the
    add-on's material on the same set gives the same. The default mm map under Node Wrangler does not."""
    r = fitted()
    h_m = r.height_mm / 1000
    mine = "node-wrangler-5" if bpy.app.version >= (5, 0, 0) else "node-wrangler-4"
    rec = write_texture_set(r, tmp_path / "nw", "swatch", height_encoding=mine)
    got, name, defaults = nw_displacement_m(node_wrangler_setup(tmp_path / "nw"))
    assert name == rec["maps"]["height"]  # the height map, the only file Node Wrangler takes for it
    assert defaults == pytest.approx((rec["height_encoding"]["midlevel"], rec["height_encoding"]["scale_m"]))
    # exact to float32: the stored 0.5 + h / scale rounds by 2^-25 at most (3e-10 m in Blender 5, 3e-8 m in 4)
    assert np.abs(got - h_m).max() <= 2.0 ** -24 * rec["height_encoding"]["scale_m"] + 1e-7 * np.abs(h_m).max()
    # the add-on's material of the same set: the same displacement
    mat = bmat.build_material(rec["json"])
    disp = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeDisplacement")
    assert (disp.inputs["Midlevel"].default_value, disp.inputs["Scale"].default_value) == pytest.approx(defaults)
    # and read_texture_set reads the height back in mm
    assert np.abs(read_texture_set(rec["json"]).height_mm - r.height_mm).max() < 1e-6 * 1000 * defaults[1]
    # the other version's encoding is 100 x off here: the encoding names the Blender it is for
    other = "node-wrangler-4" if mine == "node-wrangler-5" else "node-wrangler-5"
    write_texture_set(r, tmp_path / "other", "swatch", height_encoding=other)
    wrong, _, _ = nw_displacement_m(node_wrangler_setup(tmp_path / "other"))
    ratio = np.sum(wrong * h_m) / np.sum(h_m * h_m)
    assert ratio == pytest.approx(0.01 if mine == "node-wrangler-5" else 100.0, rel=2e-3)
    # the default set (mm, midlevel 0) under Node Wrangler's defaults: off by midlevel and scale
    write_texture_set(r, tmp_path / "mm", "swatch")
    wrong, name, _ = nw_displacement_m(node_wrangler_setup(tmp_path / "mm"))
    assert name == "swatch_height.exr"
    assert np.abs(wrong - (r.height_mm - 0.5) * defaults[1]).max() < 1e-6
    assert np.abs(wrong - h_m).min() > 0.3 * defaults[1]
