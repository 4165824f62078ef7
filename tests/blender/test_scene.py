"""blender_addon.scene and scenes/cylinder.py on bpy 4.2 and 5.0: the reference renderer's scene.

The fitted-material render is checked against the core's numpy Principled model
(btf_core.fit.principled, calibrated against Cycles: plane means within 1 % without sheen,
tests/blender/test_principled_cycles.py) rendered by the core's reference renderer on the same
cylinder, texel for texel: so the scene (camera, light units, texture mapping and orientation) and the
material's node setup (mapping scale, colour spaces, tangent-space normals) are what is tested.
"""
import math
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest

from blender_addon import material as bmat
from blender_addon import scene as bscene
from btf_core.errors import BTFValueError
from btf_core.evaluate import image_metrics
from btf_core.fit import principled
from btf_core.imageio import read_image
from btf_core.interp import bilinear_texels
from btf_core.render import Scene, preview_exposure, render_function

from test_material import TEXEL_MM, H, W, make_texture_set, texture_maps

ROOT = Path(__file__).resolve().parents[2]
SIZE = (64, 48)
# Mean over the lit cylinder: the calibration test's tolerance for plane means (1.5 %; measured here
# 0.43 % on 4.2 and 5.0); per pixel, PSNR as btf evaluate --render computes it (measured 55.7 dB).
MEAN_TOL = 0.015
PSNR_DB = 45.0


def params_for(w=W, h=H, **kw):
    return Scene.default_for(w * TEXEL_MM, h * TEXEL_MM, size=SIZE, **kw)


def test_scene_matches_the_reference_scene():
    p = params_for(light_azimuth_deg=30.0, light_elevation_deg=20.0).with_(background=0.2, texture_scale=2.0)
    scene = bscene.create_cylinder_scene(p, None, segments=64)
    cyl = bpy.data.objects[bscene.CYLINDER]
    co = np.empty(len(cyl.data.vertices) * 3)
    cyl.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    assert np.allclose(np.hypot(co[:, 0], co[:, 1]), p.radius_mm * 1e-3)
    assert np.allclose(sorted(set(np.round(co[:, 2], 9))), [-p.height_mm / 2e3, p.height_mm / 2e3])
    assert len(cyl.data.polygons) == 64 and all(poly.use_smooth for poly in cyl.data.polygons)
    uv = np.empty(len(cyl.data.loops) * 2)
    cyl.data.uv_layers["UVMap"].data.foreach_get("uv", uv)
    assert uv.reshape(-1, 2)[:, 0].max() == pytest.approx(2 * math.pi * p.radius_mm * 1e-3 / 2.0, rel=1e-6)
    cam = scene.camera
    assert cam.name == bscene.CAMERA and cam.data.sensor_fit == "VERTICAL"
    assert math.degrees(cam.data.angle_y) == pytest.approx(p.fov_deg)
    assert tuple(cam.location) == pytest.approx(tuple(np.asarray(p.camera_position_mm) * 1e-3))
    r, u, f = p.camera_frame
    m = np.array(cam.matrix_world)
    assert np.allclose(-m[:3, 2], f, atol=1e-6) and np.allclose(m[:3, 0], r, atol=1e-6)  # looks along f, right = r
    light = bpy.data.objects[bscene.LIGHT]
    assert light.data.type == "POINT" and light.data.shadow_soft_size == 0
    assert light.data.energy == pytest.approx(4 * math.pi * p.light_intensity * 1e-6)
    assert tuple(light.location) == pytest.approx(tuple(np.asarray(p.light_position_mm) * 1e-3))
    assert (scene.render.resolution_x, scene.render.resolution_y) == SIZE
    assert scene.cycles.max_bounces == 0 and not scene.cycles.use_denoising
    assert scene.world.name == bscene.WORLD
    assert Scene.from_json(scene["btf_scene"]) == p
    with pytest.raises(BTFValueError, match="segments 4"):
        bscene.create_cylinder_scene(p, None, segments=4)


def model_render(maps, params):
    """The reference renderer with the numpy Principled model of the maps (bilinear, wrapped), with
    the bump terminator of the running Blender (Chiang et al.'s on 4.2, Conty Estevez et al.'s on 5.0)."""
    h, w = maps["roughness"].shape
    bump = "chiang" if bpy.app.version < (5, 0, 0) else "conty"

    def fn(u, v, L, V):
        idx, wts = bilinear_texels(u, v, w, h, wrap=True)
        get = lambda a: np.einsum("mk,mk...->m...", wts, a.reshape(h * w, *a.shape[2:])[idx])
        n = 2 * get((maps["normal"] + 1) / 2) - 1
        return principled.evaluate(get(maps["basecolor"]), get(maps["roughness"]), get(maps["specular"]), n, L, V,
                                  bump=bump)

    return render_function(fn, params, w, h, TEXEL_MM)


def test_fitted_material_render_matches_the_calibrated_model(tmp_path):
    maps = texture_maps()
    mat = bmat.build_material(make_texture_set(tmp_path / "set", maps=maps), displacement=False)
    params = params_for()
    scene = bscene.create_cylinder_scene(params, mat, segments=256)
    img = bscene.render(scene, tmp_path / "fit.exr")
    ref = model_render(maps, params)
    assert img.shape == (SIZE[1], SIZE[0], 3) and np.isfinite(img).all()
    cover = ref.max(axis=2) != params.background
    lit = ref.max(axis=2) > 1.5 * params.background
    assert lit.sum() > 200 and img[lit].mean() > 2 * params.background  # lit, not black
    assert np.allclose(img[~cover], params.background, atol=1e-6)  # the backdrop, and only for the camera
    rel = abs(img[lit].mean() - ref[lit].mean()) / ref[lit].mean()
    m = image_metrics(img, ref, preview_exposure(ref, params))
    assert rel < MEAN_TOL and m["psnr_db"] > PSNR_DB, (rel, m)
    # the texture's orientation and scale: mirrored in u, the agreement is much worse
    mirrored = model_render({k: v[:, ::-1] for k, v in maps.items()}, params)
    assert image_metrics(img, mirrored, preview_exposure(ref, params))["psnr_db"] < m["psnr_db"] - 8


def test_cylinder_script(tmp_path):
    path = make_texture_set(tmp_path / "set")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(ROOT / "scenes" / "cylinder.py"), str(path), "-o", str(out),
                        "--size", "32x24", "--light-azimuth", "20"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "swatch.blend").is_file() and (out / "swatch.png").is_file()
    img, attrs = read_image(out / "swatch.exr")
    assert img.shape == (24, 32, 3) and img.max() > 0.2
    sc = Scene.from_json(attrs["render:scene"])
    assert (sc.width_px, sc.light_azimuth_deg) == (32, pytest.approx(20.0))
    assert not list(out.glob(".*tmp*"))
    bpy.ops.wm.open_mainfile(filepath=str(out / "swatch.blend"))
    mat = bpy.data.objects[bscene.CYLINDER].active_material
    assert all(n.image.filepath.startswith("//textures/") for n in mat.node_tree.nodes if n.type == "TEX_IMAGE")
    bad = subprocess.run([sys.executable, str(ROOT / "scenes" / "cylinder.py"), str(tmp_path / "nothing.json"),
                          "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nothing.json: no such file or folder" in bad.stderr
