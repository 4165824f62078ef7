"""The exact OSL preview (blender_addon.preview) against the core's reference renderer, on bpy 4.2 and 5.0.

Small BTFs of the core's analytic bumpy material (small sampling, a few components) cover the
decoding paths of the shader: a log colour model through an index map (an extrapolation), and FMF
with the dynamic-range reduction and the cosine flag. The criterion is the issue's: PSNR >= 35 dB
against btf_core.render.render_btf of the same scene (in practice the two agree to float round-off).
"""
import shutil
from dataclasses import replace

import bpy
import numpy as np
import pytest

from blender_addon import preview, scene as bscene
from btf_core.build import build_compressed
from btf_core.errors import BTFFormatError, BTFValueError
from btf_core.evaluate import image_metrics
from btf_core.example import bumpy_material
from btf_core.osl_export import export_osl
from btf_core.render import Scene, preview_exposure, render_btf
from btf_core.sampling import small_sampling

PSNR_DB = 35.0
SIZE = (64, 48)


def small_btf(w=16, h=12, *, colour_model=11, layout="dfmf", ks=(6, 4, 4), ppmm=4.0):
    s = small_sampling(2)
    src = bumpy_material(w, h, s, s, seed=1)
    return build_compressed(src, w, h, s, s, ks if layout == "dfmf" else ks[0], colour_model=colour_model,
                            layout=layout, ppmm=ppmm, dtype=np.float32)


def scene_for(btf, **kw):
    return Scene.default_for(btf.width * btf.pitch_mm, btf.height * btf.pitch_mm, size=SIZE, **kw)


def compare(btf, params, tmp_path, name="t"):
    mat = preview.build_preview_material(export_osl(btf, tmp_path / "osl", name))
    s = bscene.create_cylinder_scene(params, mat, segments=256)
    img = bscene.render(s, tmp_path / f"{name}.exr")
    ref = render_btf(btf, params)
    return img, ref, image_metrics(img, ref, preview_exposure(ref, params)), mat


def test_preview_matches_the_reference_through_an_index_map(tmp_path):
    sample = small_btf()
    rng = np.random.default_rng(0)
    full = sample.with_index_map(rng.integers(0, sample.n_texels, 24 * 20), 24, 20)  # an "extrapolation"
    params = scene_for(full)
    img, ref, m, mat = compare(full, params, tmp_path)
    lit = ref.max(axis=2) > 1.5 * params.background
    assert lit.sum() > 200 and img.max() > 2 * params.background  # not black, not background only
    assert m["psnr_db"] >= PSNR_DB, m
    assert np.abs(img - ref).max() < 0.02 * ref.max()
    # past the outermost light ring the shader follows the light's cosine (beyond="cosine"), not the
    # ring's clamped value: where the two references differ, it is the first
    clamp = render_btf(full, params, beyond="clamp")
    band = np.abs(clamp - ref).max(axis=2) > 0.01 * ref.max()
    assert band.sum() > 20
    assert np.abs(img - ref)[band].max() < 0.1 * np.abs(clamp - ref)[band].mean()
    assert (tmp_path / "t.exr").is_file() and not list(tmp_path.glob(".*tmp*"))
    node = mat.node_tree.nodes[preview.SCRIPT_NODE]
    assert node.mode == "INTERNAL" and node.script.name == preview.TEXT_NAME
    assert node.inputs["IndexMap"].default_value.endswith("t_index.exr")
    assert bpy.context.scene.cycles.shading_system and bpy.context.scene.cycles.device == "CPU"


def test_drivers_follow_the_light(tmp_path):
    btf = small_btf(colour_model=1)
    params = scene_for(btf)
    mat = preview.build_preview_material(export_osl(btf, tmp_path / "osl", "m"))
    s = bscene.create_cylinder_scene(params, mat, segments=256)
    light = bpy.data.objects[bscene.LIGHT]
    moved = scene_for(btf, light_azimuth_deg=-30.0, light_elevation_deg=10.0)
    light.location = tuple(np.asarray(moved.light_position_mm) * 1e-3)
    light.data.energy = bscene.light_power_watts(moved.light_intensity * 2.0)
    img = bscene.render(s, tmp_path / "moved.exr")
    moved = moved.with_(light_intensity=moved.light_intensity * 2.0)
    ref = render_btf(btf, moved)
    m = image_metrics(img, ref, preview_exposure(ref, moved))
    assert m["psnr_db"] >= PSNR_DB, m
    # and it is not the old light's image
    old = render_btf(btf, params)
    assert image_metrics(img, old, preview_exposure(ref, moved))["psnr_db"] < 25


def test_fmf_dynamic_range_and_cosine_flag(tmp_path):
    btf = small_btf(colour_model=0, layout="fmf", ks=(8,))
    # Stored as log values with the cosine divided out, as Bonn FMF files with both flags are.
    s = btf.lights
    from btf_core.model import CompressedBTF
    src = bumpy_material(btf.width, btf.height, s, s, seed=1)
    cos = np.cos(s.theta)[np.tile(np.arange(s.count), s.count)]
    logged = lambda a, b: np.log(np.maximum(src(a, b) / np.maximum(cos, 1e-6)[None, :, None], 0) + 1e-5)
    fmf = build_compressed(logged, btf.width, btf.height, s, s, 8, colour_model=0, layout="fmf", ppmm=4.0,
                           dtype=np.float32)
    fmf = replace(fmf, dynamic_range=1, cosine_flag=True)
    assert isinstance(fmf, CompressedBTF)
    img, ref, m, _ = compare(fmf, scene_for(fmf), tmp_path)
    assert m["psnr_db"] >= PSNR_DB, m


def test_errors_and_relinking(tmp_path):
    btf = small_btf(colour_model=1)
    js = export_osl(btf, tmp_path / "osl", "r")
    mat = preview.build_preview_material(js)
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    with pytest.raises(BTFValueError, match="'sun': a light \\(sun light\\); the BTF preview expects a point light"):
        preview.update_preview_light(mat, sun)
    with pytest.raises(BTFValueError, match="no such object"):
        preview.update_preview_light(mat, "nothing")
    shutil.move(tmp_path / "osl", tmp_path / "moved")
    preview.relink_preview(mat, tmp_path / "moved" / "r_osl.json")
    node = mat.node_tree.nodes[preview.SCRIPT_NODE]
    assert node.inputs["U0"].default_value == str((tmp_path / "moved" / "r_u_0.exr").resolve())
    other = export_osl(small_btf(w=8, h=8, colour_model=1), tmp_path / "other", "o")
    with pytest.raises(BTFValueError, match="a 8 x 8 BTF; the material shows a 16 x 12 one"):
        preview.relink_preview(mat, other)
    (tmp_path / "moved" / "r_lights.exr").unlink()
    with pytest.raises(BTFFormatError, match="r_lights.exr it names is missing"):
        preview.build_preview_material(tmp_path / "moved" / "r_osl.json")
