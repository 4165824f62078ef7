"""Install the built extension zip into an isolated Blender user folder and run the flow with it.

Run by tests/blender/test_extension.py in a fresh process (BLENDER_USER_RESOURCES must be set before
bpy is imported):  python install_and_run.py EXTENSION.zip WORK_DIR
Prints one JSON line, prefixed with RESULT=, describing what happened.
"""
import json
import sys
from pathlib import Path

import bpy
import addon_utils

zip_path, work = Path(sys.argv[1]), Path(sys.argv[2])
out = {"blender": bpy.app.version_string}
bpy.ops.wm.read_factory_settings(use_empty=True)
# Blender's own install operator: unpacks the zip, installs its wheels, enables the add-on
r = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
out["install"] = sorted(r)
module = "bl_ext.user_default.btf_extrapolation"
out["enabled"] = module in bpy.context.preferences.addons
mod = sys.modules[module]
core = sys.modules[f"{module}._core"].core()
out["core_file"] = core.__file__
out["vendored_core"] = Path(core.__file__).is_relative_to(Path(mod.__file__).parent)
# Real Blender's own site-packages has no scipy, cv2 or OpenImageIO (4.2), so the extension's copies are
# the ones found. The bpy module lives in a venv that has them too, and Blender appends the extensions'
# site-packages after it; put it first, as the only copy would be in Blender, before anything imports them.
ext_site = [p for p in sys.path if p.endswith("site-packages") and "extensions" in p]
out["extension_site"] = ext_site
sys.path[:0] = ext_site
import importlib  # noqa: E402
out["bundled"] = {name: importlib.import_module(name).__file__ for name in ("scipy", "cv2", "OpenImageIO",
                                                                             "threadpoolctl")}
out["prefs"] = bpy.context.preferences.addons[module].preferences is not None

s = bpy.context.scene.btf
s.output_dir = str(work)
s.R, s.fit_quality = 0, "PREVIEW"
bpy.context.preferences.addons[module].preferences.wc = 20.0
bpy.ops.btf.use_default_parameters()  # the preferences' defaults reach the scene
out["wc_from_prefs"] = s.wc
s.R = 0
s.tileable, s.tile_overlap = True, 2.0  # this session's options through the installed extension too
s.preset = "gltf"
steps = []
for op in ("make_example", "prepare_scans", "extrapolate", "build_material", "create_scene", "render_preview"):
    steps.append([op, sorted(getattr(bpy.ops.btf, op)())])
obj = bpy.data.objects[s.object_name]
bpy.context.view_layer.objects.active = obj
steps.append(["real_world_size", sorted(bpy.ops.btf.real_world_size(mode="SPAN", width_mm=30.0, height_mm=20.0,
                                                                     span_u=2.0, span_v=1.0))])
mat = obj.active_material
out["real_world"] = [list(mat["btf_size_mm"]), list(mat["btf_uv_span_m"])]
out["steps"] = steps
ext_rec = json.loads(Path(s.extrapolated_path).with_suffix(".json").read_text())
out["tiling"] = ext_rec.get("tiling", {}).get("overlap_texels")
ts = json.loads(Path(s.textureset_path).read_text())
out["preset"] = ts.get("preset")
out["extrapolated"] = s.extrapolated_path
out["render"] = s.render_path
out["material"] = s.material_name
out["cache_dir"] = str(sys.modules[f"{module}.prefs"].default_cache_dir())
addon_utils.disable(module, default_set=True)
out["disabled"] = module not in bpy.context.preferences.addons and not hasattr(bpy.types.Scene, "btf")
print("RESULT=" + json.dumps(out))
