"""The paper's cylinder test scene in Blender: the same scene as the core's reference renderer.

:func:`create_cylinder_scene` builds, from a :class:`btf_core.render.Scene` (read its module
docstring: world units there are millimetres, here metres; world z up in both), exactly that scene:

* **Cylinder** ``BTF cylinder``: side surface only (open caps), axis = world z through the origin,
  radius and height from the scene, ``segments`` quads round it (smooth normals; 512 by default,
  so the silhouette is within 2e-5 r of the true cylinder), metric UVs with the reference
  renderer's mapping (``u = r phi`` counter-clockwise from +x seen from above, ``v`` down from the top
  edge; :func:`blender_addon.material.uv_unwrap_cylinder`), divided by the scene's texture scale.
  The seam (+x) faces away from the camera, which the default scene puts on the -x side.
* **Camera** ``BTF camera``: pinhole at the scene's position looking at its look-at point, world z
  up, vertical field of view ``fov_deg`` (sensor fit vertical), ``width_px x height_px``.
* **Light** ``BTF light``: a point light of radius 0 at the light position. The core's intensity
  ``I`` (radiance = ABRDF * I / d_mm^2) becomes ``P = 4 pi I * 1e-6`` watts
  (:func:`light_power_watts`): a Blender point light of ``P`` W gives irradiance
  ``P / (4 pi d_m^2)``, and ``d_m^2 = 1e-6 d_mm^2``.
* **World** ``BTF background``: grey radiance ``background`` seen by camera rays only (Light Path
  "Is Camera Ray" drives its strength), so it lights nothing, like the reference renderer's
  background; no ambient light.

Render settings (:func:`configure_render`): Cycles on the CPU, direct light only (no bounces: the
reference renderer has no interreflection, and a convex cylinder has none), no denoising, no
adaptive sampling, no clamping, light threshold 0, fixed seed, *Standard* view transform, 32-bit
float EXR. ``exact_pixels=True`` (the default) samples pixel centres (box filter 0.01 px wide) with
``samples x samples`` Cycles samples, which is what the reference renderer does with ``samples = 1``:
both images then sample the same points and are compared pixel for pixel. With
``exact_pixels=False`` the filter is a 1-pixel box and Cycles averages ``samples^2`` jittered
samples per pixel (the reference renderer's stratified ``samples x samples`` grid).

A preview material (:mod:`.preview`) is hooked to the scene's light and switches Cycles to OSL
(CPU only). :func:`render` writes a linear EXR (under a temporary name, renamed at the end) and
returns the image.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import bpy
import numpy as np

from ._core import core

__all__ = ["CYLINDER", "CAMERA", "LIGHT", "WORLD", "as_scene", "light_power_watts", "create_cylinder_scene",
           "configure_render", "render", "read_exr"]

CYLINDER, CAMERA, LIGHT, WORLD = "BTF cylinder", "BTF camera", "BTF light", "BTF background"
MM = 1e-3  # metres per millimetre


def _errors():
    return core("errors")


def as_scene(scene_params):
    """A :class:`btf_core.render.Scene` from a Scene, a dict (Scene.to_dict), JSON text, or the path
    of a JSON file or of a reference render's EXR (its ``render:scene`` attribute)."""
    render = core("render")
    if isinstance(scene_params, render.Scene):
        return scene_params
    if isinstance(scene_params, dict):
        return render.Scene.from_json(scene_params)
    text = str(scene_params)
    if not text.lstrip().startswith("{"):
        path = Path(text)
        if path.suffix.lower() == ".exr":
            attrs = core("imageio").read_image(path)[1]
            if "render:scene" not in attrs:
                raise _errors().BTFFormatError("no render:scene attribute; expected a render of btf render", path)
            text = attrs["render:scene"]
        else:
            try:
                text = path.read_text()
            except OSError as e:
                raise _errors().BTFFormatError(f"cannot read the scene ({e.strerror})", path) from None
    return render.Scene.from_json(text)


def light_power_watts(intensity: float) -> float:
    """Blender point-light power (W) of the core's intensity ``I`` (radiance x mm^2 per sr)."""
    return 4.0 * math.pi * float(intensity) * MM * MM


def _remove(name: str) -> None:
    obj = bpy.data.objects.get(name)
    if obj is None:
        return
    data = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    if data is not None and data.users == 0:
        for kind, coll in ((bpy.types.Mesh, bpy.data.meshes), (bpy.types.Camera, bpy.data.cameras),
                           (bpy.types.Light, bpy.data.lights)):
            if isinstance(data, kind):
                coll.remove(data)
                break


def _cylinder_mesh(name, radius_m, height_m, segments):
    n = int(segments)
    phi = 2.0 * math.pi * np.arange(n) / n
    ring = np.stack([radius_m * np.cos(phi), radius_m * np.sin(phi)], axis=1)
    top = np.column_stack([ring, np.full(n, height_m / 2)])
    bottom = np.column_stack([ring, np.full(n, -height_m / 2)])
    verts = np.concatenate([bottom, top])
    i = np.arange(n)
    j = (i + 1) % n
    # Counter-clockwise seen from outside (phi grows to the right, z up): outward normals.
    faces = np.stack([i, j, n + j, n + i], axis=1)
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts.tolist(), [], faces.tolist())
    me.polygons.foreach_set("use_smooth", np.ones(n, bool))
    me.update()
    return me


def _world(scene, background: float):
    world = bpy.data.worlds.get(WORLD) or bpy.data.worlds.new(WORLD)
    if world.node_tree is None:
        world.use_nodes = True
    tree = world.node_tree
    tree.nodes.clear()
    bg = tree.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (background, background, background, 1.0)
    path = tree.nodes.new("ShaderNodeLightPath")
    out = tree.nodes.new("ShaderNodeOutputWorld")
    path.location, bg.location, out.location = (-300, 0), (0, 0), (250, 0)
    # Strength 1 for camera rays, 0 otherwise: a backdrop that lights nothing.
    tree.links.new(path.outputs["Is Camera Ray"], bg.inputs["Strength"])
    tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    if hasattr(world, "cycles") and hasattr(world.cycles, "sampling_method"):
        world.cycles.sampling_method = "NONE"
    scene.world = world
    return world


def configure_render(scene, params, *, samples: int | None = None, exact_pixels: bool = True) -> None:
    """Cycles CPU settings for a clean, comparable image in seconds (see the module docstring).
    ``samples`` per axis defaults to the scene's ``samples``."""
    s = int(samples if samples is not None else params.samples)
    if s < 1:
        raise _errors().BTFValueError(f"samples {samples!r}: expected a positive integer")
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y = params.width_px, params.height_px
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.use_border = False
    c = scene.cycles
    c.device = "CPU"
    c.samples = s * s
    c.use_adaptive_sampling = False
    c.use_denoising = False
    if hasattr(c, "use_preview_denoising"):
        c.use_preview_denoising = False
    c.max_bounces = 0
    for k in ("diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces"):
        setattr(c, k, 0)
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.light_sampling_threshold = 0.0
    c.blur_glossy = 0.0
    c.seed = 0
    c.use_animated_seed = False
    c.pixel_filter_type = "BOX"
    c.filter_width = 0.01 if exact_pixels else 1.0
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    im = r.image_settings
    if hasattr(im, "media_type"):  # 5.0+
        im.media_type = "IMAGE"
    im.file_format = "OPEN_EXR"
    im.color_mode = "RGB"
    im.color_depth = "32"
    im.exr_codec = "ZIP"


def create_cylinder_scene(scene_params, material, *, scene=None, segments: int = 512, samples: int | None = None,
                          exact_pixels: bool = True):
    """Build the reference renderer's cylinder scene in ``scene`` (default: the current scene).

    Parameters
    ----------
    scene_params : :class:`btf_core.render.Scene` or anything :func:`as_scene` reads.
    material : the cylinder's material (:func:`.material.build_material`, or a preview material of
        :func:`.preview.build_preview_material`, which is then driven by the scene's light and
        switches the scene to Cycles OSL on the CPU).
    segments : quads round the cylinder (>= 8).
    samples, exact_pixels : :func:`configure_render`.

    Returns
    -------
    bpy.types.Scene, with objects ``BTF cylinder``, ``BTF camera`` (the scene's camera) and
    ``BTF light`` (replaced if present), world ``BTF background`` and the scene as JSON in
    ``scene["btf_scene"]``.
    """
    params = as_scene(scene_params)
    if int(segments) < 8:
        raise _errors().BTFValueError(f"segments {segments!r}: expected at least 8 quads round the cylinder")
    scene = scene or bpy.context.scene
    for name in (CYLINDER, CAMERA, LIGHT):
        _remove(name)
    from .material import uv_unwrap_cylinder

    me = _cylinder_mesh(CYLINDER, params.radius_mm * MM, params.height_mm * MM, segments)
    cyl = bpy.data.objects.new(CYLINDER, me)
    scene.collection.objects.link(cyl)
    uv_unwrap_cylinder(cyl, uv_map="UVMap", texture_scale=params.texture_scale)
    if material is not None:
        me.materials.append(material)

    cam_data = bpy.data.cameras.new(CAMERA)
    cam_data.type = "PERSP"
    cam_data.sensor_fit = "VERTICAL"
    cam_data.angle_y = math.radians(params.fov_deg)
    cam_data.shift_x = cam_data.shift_y = 0.0
    pos = np.asarray(params.camera_position_mm) * MM
    look = np.asarray(params.camera_look_at_mm) * MM
    dist = float(np.linalg.norm(look - pos))
    cam_data.clip_start = min(1e-3, dist / 100.0)
    cam_data.clip_end = max(100.0, dist * 100.0)
    cam = bpy.data.objects.new(CAMERA, cam_data)
    cam.location = tuple(pos)
    from mathutils import Vector
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = Vector(tuple(look - pos)).to_track_quat("-Z", "Y")
    scene.collection.objects.link(cam)
    scene.camera = cam

    light_data = bpy.data.lights.new(LIGHT, "POINT")
    light_data.energy = light_power_watts(params.light_intensity)
    light_data.color = (1.0, 1.0, 1.0)
    light_data.shadow_soft_size = 0.0
    if hasattr(light_data, "use_soft_falloff"):
        light_data.use_soft_falloff = False
    light = bpy.data.objects.new(LIGHT, light_data)
    light.location = tuple(np.asarray(params.light_position_mm) * MM)
    scene.collection.objects.link(light)

    _world(scene, params.background)
    configure_render(scene, params, samples=samples, exact_pixels=exact_pixels)
    if scene == bpy.context.scene:
        bpy.context.view_layer.update()  # world matrices of the new objects
    if material is not None and "btf_osl_export" in material:
        from . import preview
        preview.enable_osl(scene)
        preview.update_preview_light(material, light)
        # Past the neighbouring facets, which shadow grazing rays on a tessellated cylinder.
        material.node_tree.nodes[preview.SCRIPT_NODE].inputs["ShadowOffset"].default_value = \
            4.0 * 2.0 * math.pi * params.radius_mm * MM / int(segments)
    scene["btf_scene"] = params.to_json()
    return scene


def read_exr(path) -> np.ndarray:
    """(H, W, 3) float32 linear pixels of an EXR, row 0 at the top, read through Blender's loader."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        img.colorspace_settings.is_data = True  # raw values, no colour-space conversion
        w, h = img.size
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
        return px.reshape(h, w, img.channels)[::-1, :, :3].copy()
    finally:
        bpy.data.images.remove(img)


def render(scene, path) -> np.ndarray:
    """Render ``scene`` to the linear float EXR ``path`` and return the image (H, W, 3) float32.

    The file is written under a temporary name beside ``path`` and renamed when complete.
    """
    path = Path(bpy.path.abspath(str(path)))
    if path.suffix.lower() != ".exr":
        raise _errors().BTFValueError(f"{path}: expected an .exr output")
    if scene.camera is None:
        raise _errors().BTFValueError(f"scene {scene.name!r}: no camera; build it with create_cylinder_scene")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = core("publish").temp_name(path)
    old = scene.render.filepath
    scene.render.filepath = str(tmp)
    scene.render.use_file_extension = True
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
        if not tmp.is_file():
            raise _errors().BTFError(f"{path}: Blender wrote no image (render failed; see the console)")
        img = read_exr(tmp)
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    finally:
        scene.render.filepath = old
    return img
