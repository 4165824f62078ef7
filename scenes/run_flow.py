"""The whole flow headless: scans + sample BTF -> prepared scans -> extrapolated BTF -> material ->
cylinder test scene -> .blend and a render.

    blender --background --python scenes/run_flow.py -- [ARGS]
    python scenes/run_flow.py [ARGS]            # with the bpy module (make setup-blender)

With no inputs it makes a small synthetic capture first (``btf synth`` data, ``--material``). It drives the
add-on's own operators, which run blocking in background mode, so the script and the panel run the same
code. ``--installed`` uses the extension installed in Blender (``bl_ext.user_default.btf_extrapolation``)
instead of the checkout's ``blender_addon``.

Examples::

    python scenes/run_flow.py -o build/flow                         # synthetic leather
    python scenes/run_flow.py --material cloth -o build/flow_cloth
    python scenes/run_flow.py --btf sample.btf --scans scans/ --colorchecker greys.tif -o out/
"""

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse(argv):
    ap = argparse.ArgumentParser(prog="run_flow.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--btf", help="sample BTF (default: make synthetic data)")
    ap.add_argument("--scans", nargs="+", help="a folder with the four scans, or the four files (0, 90, 180, 270)")
    ap.add_argument("--colorchecker", help="scan of the grey ColorChecker row")
    ap.add_argument("--material", default="leather", help="synthetic family when no inputs are given")
    # the same declared options as btf extrapolate and btf prepare, for the ones the panel has
    params.add_arguments(ap, params.ExtrapolationParams, keys=EXTRAPOLATE_KEYS)
    ap.add_argument("--auto", action="store_true", help="choose w_s, w_c, R and the descriptor automatically")
    params.add_arguments(ap, params.PrepareOptions, keys=PREPARE_KEYS)
    params.add_arguments(ap, params.FitOptions, keys=FIT_KEYS)
    params.add_arguments(ap, params.TextureSetOptions, keys=TEXTURE_KEYS)
    params.add_arguments(ap, params.ClusterOptions, keys=CLUSTER_KEYS)
    ap.add_argument("--fit", choices=("full", "preview"), default="full",
                    help="texture-set fit: full (btf fit's defaults) or a quick preview fit")
    ap.add_argument("--no-render", action="store_true", help="stop after saving the .blend")
    ap.add_argument("--installed", action="store_true", help="use the installed extension, not the checkout")
    ap.add_argument("-o", "--output", required=True, help="output folder")
    return ap.parse_args(argv)


EXTENSION = "bl_ext.user_default.btf_extrapolation"
sys.path.insert(0, str(ROOT))  # the checkout's btf_core.params: the options, declared once
from btf_core import params  # noqa: E402
PREPARE_KEYS, EXTRAPOLATE_KEYS, FIT_KEYS, TEXTURE_KEYS, CLUSTER_KEYS = (
    params.PANEL_KEYS[k] for k in ("prepare", "extrapolate", "fit", "textures", "cluster"))


def load_addon(installed: bool):
    """Register the add-on; returns the function that unregisters it again."""
    import bpy  # noqa: F401  (first: it puts Blender's script modules, addon_utils among them, on sys.path)
    import addon_utils
    if installed:
        addon_utils.enable(EXTENSION, default_set=True)
        return lambda: addon_utils.disable(EXTENSION, default_set=True)
    sys.path.insert(0, str(ROOT))
    import blender_addon
    blender_addon.register()
    return blender_addon.unregister


def main(argv) -> int:
    a = parse(argv)
    unload = load_addon(a.installed)
    try:
        return run(a)
    finally:
        # the bpy 4.2 module crashes at exit while an operator or panel class is still registered
        unload()


def run(a) -> int:
    import bpy
    out = Path(a.output).resolve()
    out.mkdir(parents=True, exist_ok=True)
    # A headless run starts from Blender's startup file: its cube enclosed the test scene and
    # darkened the backdrop (0.012 against 0.349), and its light and camera stayed beside ours. A
    # .blend the user opened with it keeps its objects.
    if not bpy.data.filepath:
        for ob in list(bpy.data.objects):
            bpy.data.objects.remove(ob, do_unlink=True)
    s = bpy.context.scene.btf
    s.output_dir = str(out)
    s.auto = a.auto
    for cls, keys in ((params.ExtrapolationParams, EXTRAPOLATE_KEYS), (params.PrepareOptions, PREPARE_KEYS),
                      (params.FitOptions, FIT_KEYS), (params.TextureSetOptions, TEXTURE_KEYS),
                      (params.ClusterOptions, CLUSTER_KEYS)):
        table = params.by_key(cls)
        for key in keys:
            v = getattr(a, table[key].field)
            if v is None:  # the panel's stand-in for "not set": its number, or an empty text
                v = table[key].ui_default if table[key].kind is not str else ""
            setattr(s, key, v)
    s.fit_quality = a.fit.upper()
    ops = []
    if a.btf is None:
        s.example_material = a.material
        ops.append("make_example")
    else:
        s.btf_path = str(Path(a.btf).resolve())
        if not a.scans:
            print("run_flow.py: --btf needs --scans", file=sys.stderr)
            return 2
        if len(a.scans) == 1:
            s.scan_source, s.scans_dir = "FOLDER", str(Path(a.scans[0]).resolve())
        elif len(a.scans) == 4:
            s.scan_source = "FILES"
            for angle, path in zip((0, 90, 180, 270), a.scans):
                setattr(s, f"scan_{angle}", str(Path(path).resolve()))
        else:
            print(f"run_flow.py: --scans takes a folder or four files, not {len(a.scans)}", file=sys.stderr)
            return 2
        if a.colorchecker:
            s.colorchecker = str(Path(a.colorchecker).resolve())
    ops += ["prepare_scans", "extrapolate", "build_material", "create_scene"]
    t0 = time.perf_counter()
    for op in ops:
        try:
            getattr(bpy.ops.btf, op)()
        except RuntimeError as e:  # an ERROR report of the operator: the core's message
            print(f"run_flow.py: {op}: {e}", file=sys.stderr)
            return 1
    blend = out / "flow.blend"
    bpy.context.preferences.filepaths.save_version = 0  # no flow.blend1 backups in the output
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    if not a.no_render:
        try:
            bpy.ops.btf.render_preview()
        except RuntimeError as e:
            print(f"run_flow.py: render_preview: {e}", file=sys.stderr)
            return 1
        bpy.ops.wm.save_mainfile()
    summary = {"blend": str(blend), "render": s.render_path or None, "extrapolated": s.extrapolated_path,
               "textureset": s.textureset_path, "material": s.material_name, "seconds": round(time.perf_counter() - t0, 1),
               "steps": json.loads(s.results)}
    (out / "flow.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {blend}" + (f" and {s.render_path}" if s.render_path else "") + f" in {summary['seconds']} s")
    return 0


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    code = main(argv)
    if code:
        sys.exit(code)
