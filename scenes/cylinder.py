"""The paper's cylinder test scene, headless: a texture set or a BTF on a cylinder, a .blend and a render.

Runs inside Blender or with the ``bpy`` module::

    blender --background --python scenes/cylinder.py -- INPUT -o OUT_DIR [options]
    python scenes/cylinder.py INPUT -o OUT_DIR [options]

INPUT is a texture set (``<name>_textureset.json`` of ``btf fit``, or a folder of maps named as Node
Wrangler expects) -> the Principled material, or a BTF file (``.btf``, ``.btfn``) -> the exact OSL
preview (Cycles CPU; exported to ``OUT_DIR/<name>_osl/``). Writes ``OUT_DIR/<name>.blend`` and, unless
``--no-render``, ``OUT_DIR/<name>.exr`` (linear float, with the scene in its ``render:scene``
attribute when OpenImageIO is importable, plus an sRGB ``<name>.png``). The scene is that of the
core's reference renderer (``btf render``): the same defaults, or ``--scene`` with a scene JSON or a
reference render's EXR, so that the two images compare pixel for pixel. See scenes/README.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the checkout's blender_addon and btf_core
    sys.path.insert(0, str(ROOT))

BTF_SUFFIXES = (".btf", ".btfn", ".ubo", ".bdi")


def _size(text):
    from btf_core.cli.args import size as parse  # the same WxH parser and messages as btf render --size
    return parse(text)


def parser():
    p = argparse.ArgumentParser(
        prog="scenes/cylinder.py",
        description="Build the reference renderer's cylinder scene in Blender for a texture set (Principled "
                    "material) or a BTF (exact OSL preview, Cycles CPU), save it as a .blend and render it to a "
                    "linear EXR.")
    p.add_argument("input", help="<name>_textureset.json, a folder of maps, or a BTF file (.btf, .btfn)")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR", help="folder for <name>.blend and <name>.exr")
    p.add_argument("--name", default=None, help="output name (default: the input's stem)")
    p.add_argument("--scene", metavar="JSON|EXR", help="the scene: a Scene JSON or a reference render (btf render)")
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="image size (default 512x512)")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="N x N samples per pixel (default: the scene's, 1 for a new scene)")
    p.add_argument("--smooth", action="store_true",
                   help="average N x N jittered samples over each pixel (default: pixel centres, as the "
                        "reference renderer with one sample)")
    p.add_argument("--fov", type=float, default=30.0, metavar="DEG", help="vertical field of view (default 30)")
    p.add_argument("--light-azimuth", type=float, default=45.0, metavar="DEG",
                   help="light round the axis from the camera, positive to its left (default 45)")
    p.add_argument("--light-elevation", type=float, default=30.0, metavar="DEG",
                   help="light above the horizontal plane through the cylinder's centre (default 30)")
    p.add_argument("--background", type=float, default=0.1, help="background grey radiance (default 0.1)")
    p.add_argument("--segments", type=int, default=512, help="quads round the cylinder (default 512)")
    p.add_argument("--pack", action="store_true", help="pack the texture maps into the .blend")
    p.add_argument("--no-displacement", action="store_true", help="leave the height map unconnected")
    p.add_argument("--no-render", action="store_true", help="only build and save the .blend")
    return p


def _args(argv):
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    return parser().parse_args(argv)


def main(argv=None) -> int:
    args = _args(argv)
    import bpy

    from blender_addon import material as bmat
    from blender_addon import preview as bprev
    from blender_addon import scene as bscene
    from blender_addon._core import core
    errors = core("errors")
    render = core("render")

    src = Path(args.input).resolve()
    is_btf = src.is_file() and src.suffix.lower() in BTF_SUFFIXES
    name = args.name or (src.stem.replace("_textureset", "") if src.suffix else src.name)
    out = Path(args.output).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backups of the temporary file
    blend = out / f"{name}.blend"
    tmp_blend = core("publish").temp_name(blend)  # the tool's temporary name: a dead run's is cleaned up
    # Saved first, so that the maps can be stored relative to the .blend's folder.
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_blend))
    try:
        if is_btf:
            btf = core("files").read(src)
            size_mm = (btf.width * btf.pitch_mm, btf.height * btf.pitch_mm) if btf.pitch_mm else None
            if size_mm is None:
                raise errors.BTFValueError(f"{src}: no texel pitch (ppmm is 0); the scene needs the texture's size")
            export = core("osl_export").export_osl(btf, out / f"{name}_osl", name)
            mat = bprev.build_preview_material(export, f"{name} (BTF preview)")
        else:
            mat = bmat.build_material(src, name, pack=args.pack, displacement=not args.no_displacement)
            size_mm = tuple(mat["btf_size_mm"])
        if args.scene:
            params = bscene.as_scene(args.scene)
            changes = {}
            if args.size:
                changes.update(width_px=args.size[0], height_px=args.size[1])
            if args.samples:
                changes["samples"] = args.samples
            params = params.with_(**changes) if changes else params
        else:
            params = render.Scene.default_for(size_mm[0], size_mm[1], size=args.size or (512, 512), fov_deg=args.fov,
                                              light_azimuth_deg=args.light_azimuth,
                                              light_elevation_deg=args.light_elevation, background=args.background,
                                              samples=args.samples or 1)
        scene = bscene.create_cylinder_scene(params, mat, segments=args.segments, exact_pixels=not args.smooth)
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_blend))
        os.replace(tmp_blend, blend)
    except BaseException:
        if tmp_blend.exists():
            tmp_blend.unlink()
        raise
    print(f"wrote {blend} ({'OSL preview of ' if is_btf else 'texture set '}{src.name}; cylinder r = "
          f"{params.radius_mm:.4g} mm, h = {params.height_mm:.4g} mm; light {bpy.data.objects[bscene.LIGHT].data.energy:.4g} W)")
    if not args.no_render:
        exr = out / f"{name}.exr"
        t1 = time.perf_counter()
        img = bscene.render(scene, exr)
        dt = time.perf_counter() - t1
        try:  # the scene in the EXR's attributes and an sRGB preview, as btf render writes them
            _, png, _ = render.write_render(img, exr, params, extra={
                "source": str(src), "evaluation": "Blender Cycles " + ("OSL preview (exact BTF)" if is_btf
                                                                       else "Principled BSDF (fitted texture set)"),
                "blender": bpy.app.version_string})
            also = f" and {png.name}"
        except ImportError:
            also = ""
        print(f"wrote {exr}{also} ({params.width_px} x {params.height_px}, {scene.cycles.samples} samples, "
              f"{dt:.1f} s render, {time.perf_counter() - t0:.1f} s in all)")
    return 0


if __name__ == "__main__":
    try:
        code = main()
    except Exception as e:  # one line naming the file and the value, as the btf command does
        from blender_addon._core import core
        if isinstance(e, core("errors").BTFError):
            print(f"error: {e}", file=sys.stderr)
            code = 2
        else:
            raise
    if "bpy" in sys.modules and sys.modules["bpy"].app.background and "--" in sys.argv:
        sys.stdout.flush()
        os._exit(code)  # inside `blender --background --python`: exit with the status, not Blender's 0
    sys.exit(code)
