"""A plane three texture repeats wide, in Blender (Cycles), with the add-on's material of each texture set given.

    .venv-blender50/bin/python bench/render_tiled.py OUT.png TEXTURESET.json [TEXTURESET.json ...] [--size 480]

Each texture set becomes the add-on's material (``build_material``) on a plane of 3 x 3 repeats of
its ``size_mm`` with metric UVs (``set_metric_uvs``), seen from straight above by an orthographic
camera under a sun 40 degrees from the zenith; the renders are put side by side in OUT.png (sRGB,
left to right in the order given). It shows what an artist sees when a material repeats: with
``btf extrapolate --tileable`` no seams, without it a grid of them.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def render_one(textureset: Path, out: Path, size: int, samples: int) -> np.ndarray:
    import bpy
    from blender_addon import material as M
    from blender_addon import scene as S
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mat = M.build_material(str(textureset), displacement=False)
    w_mm, h_mm = mat["btf_size_mm"]
    w, h = 3 * w_mm / 1000.0, 3 * h_mm / 1000.0
    bpy.ops.mesh.primitive_plane_add(size=1.0)
    plane = bpy.context.active_object
    plane.scale = (w, h, 1.0)
    bpy.ops.object.transform_apply(scale=True)
    M.set_metric_uvs(plane, "KEEP")
    plane.data.materials.append(mat)
    cam_data = bpy.data.cameras.new("top")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = max(w, h)
    cam = bpy.data.objects.new("top", cam_data)
    cam.location = (0.0, 0.0, 1.0)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("sun", sun_data)
    sun.rotation_euler = (math.radians(40.0), 0.0, math.radians(30.0))
    bpy.context.scene.collection.objects.link(sun)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = samples
    sc.render.resolution_x = size
    sc.render.resolution_y = int(round(size * h / w))
    sc.render.resolution_percentage = 100
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    world = bpy.data.worlds.new("w")
    world.color = (0.05, 0.05, 0.05)
    sc.world = world
    img = S.render(sc, out.with_suffix(".exr"))
    return np.asarray(img, np.float64)[..., :3]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("output", type=Path)
    ap.add_argument("texturesets", nargs="+", type=Path)
    ap.add_argument("--size", type=int, default=480, help="width of each render in pixels")
    ap.add_argument("--samples", type=int, default=32)
    a = ap.parse_args(argv)
    from btf_core.colour import linear_to_srgb
    from btf_core.imageio import write_image
    with tempfile.TemporaryDirectory() as d:
        imgs = [render_one(ts.resolve(), Path(d) / f"r{i}.png", a.size, a.samples) for i, ts in enumerate(a.texturesets)]
    h = max(i.shape[0] for i in imgs)
    expo = 0.8 / max(np.percentile(i, 99.0) for i in imgs)
    parts = []
    for i in imgs:
        parts += [np.pad(i * expo, ((0, h - i.shape[0]), (0, 0), (0, 0)), constant_values=1.0), np.ones((h, 16, 3))]
    write_image(a.output, linear_to_srgb(np.clip(np.concatenate(parts[:-1], axis=1), 0, 1)), dtype="uint8")
    print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
