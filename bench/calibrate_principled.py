"""Calibrate btf_core.fit.principled against Cycles: tables by quadrature, then renders.

    .venv/bin/python bench/calibrate_principled.py --tables-only          # core venv: the tables
    .venv-blender50/bin/python bench/calibrate_principled.py [--quick]     # + renders, figures, JSON

1. The lookup tables the model reads (``btf_core/fit/principled_tables.npz``: the single-scatter
   GGX albedo E(r, mu), its average E_avg(r), and the Fresnel fraction s(r, mu, F0^(1/4)) on Cycles'
   grids) are computed by deterministic quadrature over the visible-normal distribution.
2. With the real ``bpy`` module: a grid of planes, one Principled material each (known base colour,
   roughness, Specular IOR Level, optionally a tangent-space normal through a Normal Map node and
   sheen), under one point light of radius 0 (irradiance P / (4 pi d^2) facing it), seen by an
   orthographic camera from several directions; Cycles CPU, max_bounces 0 (direct light only, so a
   delta light leaves no Monte Carlo noise beyond the pixel footprint), box pixel filter, linear
   EXR. Every pixel is compared with the model at its exact (light, view) pair and irradiance.
3. The figures (relative error of each plane's mean and the per-pixel relative RMS, per parameter
   set, view and Blender version) are printed and written to
   ``btf_core/fit/principled_calibration.json``, from which the test takes its tolerance.

The scene helpers are shared with ``tests/blender/test_principled_cycles.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from btf_core.fit import principled  # noqa: E402

CALIBRATION_PATH = ROOT / "btf_core" / "fit" / "principled_calibration.json"

# plane layout: PLANE_M wide squares with GAP_M between them, in a row along world x
PLANE_M = 1.0
GAP_M = 0.25


@dataclass
class Material:
    """One plane's Principled parameters (linear base colour, tangent-space normal, +Z up)."""

    base_color: tuple = (0.5, 0.5, 0.5)
    roughness: float = 0.5
    level: float = 0.5
    normal: tuple = (0.0, 0.0, 1.0)
    sheen_weight: float = 0.0
    sheen_roughness: float = 0.5


@dataclass
class Shot:
    """Camera direction (degrees: polar angle from +z, azimuth from +x), light position (m),
    power (W), image size (px) and samples per pixel."""

    view_theta: float = 30.0
    view_phi: float = -90.0
    light: tuple = (0.4, -0.6, 1.6)
    power: float = 200.0
    size: int = 32
    samples: int = 16
    materials: list = field(default_factory=list)


def _grid(n: int) -> tuple[int, int]:
    cols = int(math.ceil(math.sqrt(n)))
    return cols, int(math.ceil(n / cols))


def layout(n: int) -> np.ndarray:
    """Centres (n, 3) of the planes on a grid (row-major from -x, +y) centred on the origin."""
    cols, rows = _grid(n)
    step = PLANE_M + GAP_M
    k = np.arange(n)
    x = (k % cols - (cols - 1) / 2.0) * step
    y = ((rows - 1) / 2.0 - k // cols) * step
    return np.stack([x, y, np.zeros(n)], axis=1)


def camera_frame(shot: Shot, n: int):
    """Camera (forward, right, up, location, ortho scale) framing the row of n planes."""
    th, ph = math.radians(shot.view_theta), math.radians(shot.view_phi)
    v = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    f = -v
    up_hint = np.array([0.0, 1.0, 0.0]) if abs(v[2]) > 0.999 else np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up_hint)
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    width = max(_grid(n)) * (PLANE_M + GAP_M)
    return f, right, up, 10.0 * v, width * 1.02


def build_scene(shot: Shot):
    """Set up the current (empty) bpy scene for ``shot``; returns the scene."""
    import bpy
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(shot.samples)
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 1.0
    scene.cycles.seed = 1
    scene.render.resolution_x = scene.render.resolution_y = int(shot.size)
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("black")
    world.color = (0.0, 0.0, 0.0)
    scene.world = world
    if world.node_tree is not None:  # 5.0 builds a Background node; make it black too
        for node in world.node_tree.nodes:
            if node.type == "BACKGROUND":
                node.inputs["Strength"].default_value = 0.0

    for i, (m, c) in enumerate(zip(shot.materials, layout(len(shot.materials)))):
        bpy.ops.mesh.primitive_plane_add(size=PLANE_M, location=tuple(c))
        obj = bpy.context.active_object
        mat = bpy.data.materials.new(f"m{i}")
        if mat.node_tree is None:
            mat.use_nodes = True
        nodes = mat.node_tree.nodes
        bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
        bsdf.distribution = "MULTI_GGX"
        bsdf.inputs["Base Color"].default_value = (*m.base_color, 1.0)
        bsdf.inputs["Roughness"].default_value = m.roughness
        bsdf.inputs["IOR"].default_value = 1.5
        bsdf.inputs["Specular IOR Level"].default_value = m.level
        bsdf.inputs["Metallic"].default_value = 0.0
        bsdf.inputs["Sheen Weight"].default_value = m.sheen_weight
        bsdf.inputs["Sheen Roughness"].default_value = m.sheen_roughness
        bsdf.inputs["Sheen Tint"].default_value = (1.0, 1.0, 1.0, 1.0)
        if "Diffuse Roughness" in bsdf.inputs:
            bsdf.inputs["Diffuse Roughness"].default_value = 0.0
        if tuple(m.normal) != (0.0, 0.0, 1.0):
            nmap = nodes.new("ShaderNodeNormalMap")
            nmap.space = "TANGENT"
            n = np.asarray(m.normal, float)
            n = n / np.linalg.norm(n)
            nmap.inputs["Color"].default_value = (*(0.5 * n + 0.5), 1.0)
            mat.node_tree.links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
        obj.data.materials.append(mat)

    light_data = bpy.data.lights.new("point", type="POINT")
    light_data.energy = shot.power
    light_data.shadow_soft_size = 0.0
    light = bpy.data.objects.new("point", light_data)
    light.location = tuple(shot.light)
    scene.collection.objects.link(light)

    from mathutils import Matrix
    f, right, up, loc, scale = camera_frame(shot, len(shot.materials))
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = scale
    cam_data.clip_end = 100.0
    cam = bpy.data.objects.new("cam", cam_data)
    cam.matrix_world = Matrix([[right[0], up[0], -f[0], loc[0]], [right[1], up[1], -f[1], loc[1]],
                               [right[2], up[2], -f[2], loc[2]], [0, 0, 0, 1]])
    scene.collection.objects.link(cam)
    scene.camera = cam
    # the camera frame spans the row's width; make the image as tall as it is wide (square pixels)
    return scene


def render(shot: Shot, path: Path) -> np.ndarray:
    """Render ``shot`` in the current bpy session to ``path`` (linear float EXR); (H, W, 3)."""
    import bpy
    from btf_core.imageio import read_image
    scene = build_scene(shot)
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img, _ = read_image(path)
    return img[:, :, :3]


def predict(shot: Shot):
    """The model's image of ``shot``: (H, W, 3) radiance, and an (H, W) plane index map
    (-1 off the planes and within 1.5 px of a plane's edge, where pixels mix)."""
    n = len(shot.materials)
    f, right, up, loc, scale = camera_frame(shot, n)
    S = int(shot.size)
    px = scale / S
    jj, ii = np.meshgrid(np.arange(S), np.arange(S))
    xc = ((jj + 0.5) / S - 0.5) * scale
    yc = (0.5 - (ii + 0.5) / S) * scale
    origin = loc[None, None, :] + xc[..., None] * right + yc[..., None] * up
    t = -origin[..., 2] / f[2]
    P = origin + t[..., None] * f
    centres = layout(n)
    which = np.full((S, S), -1)
    # keep pixels whose footprint (projected on the plane) lies inside one plane
    margin = 1.5 * px / max(abs(f[2]), 0.2)
    for k, c in enumerate(centres):
        inside = (np.abs(P[..., 0] - c[0]) < PLANE_M / 2 - margin) & (np.abs(P[..., 1] - c[1]) < PLANE_M / 2 - margin)
        which[inside] = k
    out = np.zeros((S, S, 3))
    Lpos = np.asarray(shot.light, float)
    for k, m in enumerate(shot.materials):
        sel = which == k
        if not sel.any():
            continue
        d = Lpos - P[sel]
        d2 = np.sum(d * d, axis=1)
        L = d / np.sqrt(d2)[:, None]
        V = np.broadcast_to(-f, L.shape)
        val = principled.evaluate(np.asarray(m.base_color), m.roughness, m.level, np.asarray(m.normal, float), L, V,
                                  sheen_weight=m.sheen_weight or None, sheen_roughness=m.sheen_roughness,
                                  bump=bump_terminator_of_this_blender())
        out[sel] = val * (shot.power / (4.0 * np.pi * d2))[:, None]
    return out, which


def bump_terminator_of_this_blender():
    """The bump-terminator term of the running Blender (see principled.bump_terminator): Blender 5.0
    uses Conty Estevez et al.'s, 4.2 Chiang et al.'s (the versions between are not checked here)."""
    import bpy
    return "conty" if bpy.app.version >= (5, 0, 0) else "chiang"


def compare(shot: Shot, image: np.ndarray) -> list[dict]:
    """Per plane: relative error of the mean over its interior pixels, per-pixel relative RMS."""
    pred, which = predict(shot)
    rows = []
    for k, m in enumerate(shot.materials):
        sel = which == k
        if sel.sum() < 4:
            continue
        a, b = image[sel].astype(np.float64), pred[sel]
        rows.append({"material": asdict(m), "pixels": int(sel.sum()),
                     "mean_render": float(a.mean()), "mean_model": float(b.mean()),
                     "rel_mean_error": float(b.mean() / max(a.mean(), 1e-12) - 1.0),
                     "rel_rms": float(np.sqrt(np.mean((b - a) ** 2)) / max(a.mean(), 1e-12))})
    return rows


def default_materials(quick: bool = False) -> list[Material]:
    grey = (0.5, 0.5, 0.5)
    mats = []
    for r in ((0.3, 0.6, 0.9) if quick else (0.2, 0.35, 0.5, 0.7, 0.9)):
        for lev in ((0.5, 1.0) if quick else (0.25, 0.5, 1.0)):
            mats.append(Material(grey, r, lev))
    mats += [Material((0.8, 0.3, 0.1), 0.4, 0.5), Material((0.05, 0.05, 0.05), 0.45, 0.5),
             Material(grey, 0.5, 0.0), Material(grey, 0.5, 0.5, normal=(0.3, -0.2, 0.93)),
             Material(grey, 0.3, 0.5, normal=(-0.25, 0.35, 0.9)),
             Material((0.3, 0.1, 0.1), 0.6, 0.5, sheen_weight=1.0, sheen_roughness=0.5),
             Material((0.3, 0.1, 0.1), 0.6, 0.5, sheen_weight=0.6, sheen_roughness=0.3)]
    return mats


def default_shots(quick: bool = False) -> list[Shot]:
    views = ((0.0, 0.0), (40.0, -90.0), (65.0, -60.0)) if quick else \
        ((0.0, 0.0), (25.0, -90.0), (45.0, -90.0), (60.0, -120.0), (70.0, -60.0))
    lights = ((0.0, -0.8, 1.8), (1.2, 0.9, 1.2))
    return [Shot(view_theta=t, view_phi=p, light=L, size=96 if quick else 160, samples=16)
            for (t, p) in views for L in lights]


def calibrate(quick: bool = False, log=print) -> dict:
    import bpy
    mats = default_materials(quick)
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for i, shot in enumerate(default_shots(quick)):
            # one render per shot holds every material in a row; split in chunks so pixels stay large
            for c in range(0, len(mats), 6):
                bpy.ops.wm.read_factory_settings(use_empty=True)
                s = Shot(**{**asdict(shot), "materials": mats[c:c + 6]})
                s.materials = mats[c:c + 6]
                img = render(s, Path(tmp) / f"shot{i}_{c}.exr")
                for row in compare(s, img):
                    row.update(view_theta=s.view_theta, view_phi=s.view_phi, light=list(s.light))
                    rows.append(row)
    err = np.array([r["rel_mean_error"] for r in rows])
    rms = np.array([r["rel_rms"] for r in rows])
    plain = np.array([r["material"]["sheen_weight"] == 0 and tuple(r["material"]["normal"]) == (0.0, 0.0, 1.0)
                      for r in rows])
    summary = {
        "blender": ".".join(map(str, bpy.app.version)), "renders_s": round(time.perf_counter() - t0, 1),
        "planes": len(rows),
        "abs_rel_mean_error": {"max": float(np.abs(err).max()), "p95": float(np.percentile(np.abs(err), 95)),
                               "median": float(np.median(np.abs(err)))},
        "abs_rel_mean_error_plain": float(np.abs(err[plain]).max()),
        "abs_rel_mean_error_sheen_or_normal": float(np.abs(err[~plain]).max()) if (~plain).any() else None,
        "rel_rms": {"max": float(rms.max()), "median": float(np.median(rms))},
    }
    log(json.dumps(summary, indent=1))
    return {"summary": summary, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tables-only", action="store_true", help="recompute the lookup tables and stop")
    ap.add_argument("--quadrature", type=int, default=192, help="quadrature grid per axis (default 192)")
    ap.add_argument("--quick", action="store_true", help="fewer parameter sets and views")
    ap.add_argument("--no-write", action="store_true", help="print the figures only")
    args = ap.parse_args(argv)
    if args.tables_only:
        t0 = time.perf_counter()
        tabs = principled.compute_tables(args.quadrature)
        from btf_core.util import atomic_output
        with atomic_output(principled.TABLES_PATH) as tmp:
            with open(tmp, "wb") as fp:
                np.savez_compressed(fp, **tabs)
        print(f"{principled.TABLES_PATH}: tables from a {args.quadrature}^2 quadrature "
              f"({time.perf_counter() - t0:.1f} s)")
        return 0
    result = calibrate(args.quick)
    if not args.no_write:
        try:
            record = json.loads(CALIBRATION_PATH.read_text())
        except (OSError, ValueError):
            record = {}
        record[result["summary"]["blender"]] = result
        from btf_core.util import atomic_output
        with atomic_output(CALIBRATION_PATH) as tmp:
            tmp.write_text(json.dumps(record, indent=1))
        print(f"wrote {CALIBRATION_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
