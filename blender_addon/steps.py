"""The panel's steps: what each needs, what it runs, and what it writes back into Blender.

A step has three parts, so that the heavy work never touches ``bpy`` and Blender data is written once:

* ``inputs(context)`` (main thread): reads ``scene.btf`` and returns plain keyword arguments (paths as
  strings, numbers) for the core, or raises ``BTFValueError`` with a message for the user;
* ``run`` (worker thread or blocking): a ``btf_core.workflow`` function of those arguments plus
  ``progress`` and ``cancel``; it returns a ``StepResult``; steps that only build Blender data have none;
* ``finish(context, result)`` (main thread, at the end, inside the operator's one undo step): stores
  paths and figures in ``scene.btf`` and builds Blender data.

``ready(settings)`` tells the panel whether a step's inputs are there (so its button can be enabled)
and, if not, what is missing; it only looks at paths and names, never computes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from . import prefs, props
from ._core import core

#: the declared parameters (btf_core.params) that the panel sets, by step
PREPARE_KEYS, EXTRAPOLATE_KEYS, FIT_KEYS, TEXTURE_KEYS, CLUSTER_KEYS = (
    props.params.PANEL_KEYS[k] for k in ("prepare", "extrapolate", "fit", "textures", "cluster"))


def abspath(path: str) -> str:
    """A Blender path (``//`` = next to the .blend) as an absolute, normalised file-system path."""
    return os.path.normpath(bpy.path.abspath(path)) if path else ""


def output_dir(context) -> Path:
    """The scene's output folder, else ``<cache>/<blend name>`` (created)."""
    s = context.scene.btf
    if s.output_dir:
        out = Path(abspath(s.output_dir))
    else:
        stem = Path(bpy.data.filepath).stem if bpy.data.filepath else "untitled"
        out = prefs.cache_dir(context) / stem
    out.mkdir(parents=True, exist_ok=True)
    return out


def results(settings) -> dict:
    try:
        return json.loads(settings.results or "{}")
    except ValueError:
        return {}


def store_result(settings, name: str, result: dict):
    r = results(settings)
    r[name] = result
    settings.results = json.dumps(r)


def _error(message):
    return core("errors").BTFValueError(message)


def _file(path: str, what: str) -> str:
    p = abspath(path)
    if not p:
        raise _error(f"no {what} given")
    if not os.path.isfile(p):
        raise _error(f"{what} {p}: no such file")
    return p


def scan_inputs(settings) -> tuple:
    """``(scans, colorchecker)``: a folder or four paths, and the ColorChecker path (or None)."""
    cc = abspath(settings.colorchecker) or None
    if cc and not os.path.isfile(cc):
        raise _error(f"ColorChecker scan {cc}: no such file")
    if settings.scan_source == "FOLDER":
        d = abspath(settings.scans_dir)
        if not d or not os.path.isdir(d):
            raise _error(f"scan folder {d or '(none)'}: not a folder")
        return d, cc
    return [_file(getattr(settings, f"scan_{a}"), f"{a}° scan") for a in (0, 90, 180, 270)], cc


@dataclass(frozen=True)
class Step:
    name: str
    label: str
    operator: str
    inputs: object
    run: object  # None: the step only builds Blender data, in finish
    finish: object
    ready: object


# ---- example data ------------------------------------------------------------------------------

def _synth_inputs(context):
    s = context.scene.btf
    return {"output": str(output_dir(context) / f"example_{s.example_material}"), "material": s.example_material}


def _synth_run(**kw):
    return core("workflow").synth_example(**kw)


def _synth_finish(context, result):
    s = context.scene.btf
    s.btf_path = result.outputs["btf"]
    s.scan_source = "FOLDER"
    s.scans_dir = result.outputs["folder"]
    s.colorchecker = result.outputs["colorchecker"]
    return result.lines


# ---- prepare -----------------------------------------------------------------------------------

def _prepare_ready(s):
    if not os.path.isfile(abspath(s.btf_path)):
        return False, "choose the sample BTF"
    if s.scan_source == "FOLDER":
        return (True, "") if os.path.isdir(abspath(s.scans_dir)) else (False, "choose the scan folder")
    missing = [a for a in (0, 90, 180, 270) if not os.path.isfile(abspath(getattr(s, f"scan_{a}")))]
    return (not missing, f"choose the {', '.join(f'{a}°' for a in missing)} scan(s)" if missing else "")


def _prepare_inputs(context):
    s = context.scene.btf
    scans, cc = scan_inputs(s)
    return {"scans": scans, "btf": _file(s.btf_path, "sample BTF"), "output": str(output_dir(context) / "prepared"),
            "colorchecker": cc, **props.values(s, props.PREPARE, PREPARE_KEYS)}


def _prepare_run(**kw):
    return core("workflow").prepare(**kw)


def _prepare_finish(context, result):
    context.scene.btf.prepared_dir = result.outputs["scans"]
    return result.lines


# ---- extrapolate -------------------------------------------------------------------------------

def _extrapolate_ready(s):
    if not os.path.isfile(abspath(s.btf_path)):
        return False, "choose the sample BTF"
    if not os.path.isfile(os.path.join(abspath(s.prepared_dir), "scanset.json")):
        return False, "prepare the scans first"
    return True, ""


def _extrapolate_inputs(context):
    s = context.scene.btf
    prepared = abspath(s.prepared_dir)
    if not os.path.isfile(os.path.join(prepared, "scanset.json")):
        raise _error(f"prepared scans {prepared or '(none)'}: no scanset.json; run Prepare scans first")
    return {"btf": _file(s.btf_path, "sample BTF"), "scans": prepared,
            "output": str(output_dir(context) / "full.btf"), "auto": s.auto,
            "params": props.values(s, props.EXTRAPOLATE, EXTRAPOLATE_KEYS), **_where(s)}


def _where(s) -> dict:
    """Where the heavy steps run (``scheduler``, ``workers``), checked as the command line checks them."""
    kw = props.values(s, props.CLUSTER, CLUSTER_KEYS)
    props.params.ClusterOptions(**kw).validate()
    return kw


def _extrapolate_run(**kw):
    return core("workflow").extrapolate(**kw)


def _extrapolate_finish(context, result):
    context.scene.btf.extrapolated_path = result.outputs["btf"]
    return result.lines


# ---- material ----------------------------------------------------------------------------------

def material_source(s) -> str:
    """The BTF the material is fitted to: the extrapolation when there is one, else the sample."""
    full = abspath(s.extrapolated_path)
    return full if os.path.isfile(full) else abspath(s.btf_path)


def _material_ready(s):
    return (True, "") if os.path.isfile(material_source(s)) else (False, "choose a BTF or extrapolate first")


def _material_inputs(context):
    s = context.scene.btf
    src = _file(material_source(s), "BTF")
    name = Path(src).stem if Path(src).stem not in ("full", "sample") else \
        f"{Path(abspath(s.btf_path)).parent.name or 'btf'}_{Path(src).stem}"
    kwargs = {"btf": src, "output": str(output_dir(context) / "textures"), "name": bpy.path.clean_name(name)}
    fit = props.values(s, props.FIT, FIT_KEYS)
    if s.fit_quality == "PREVIEW":
        fit.update(pairs=128, holdout=64, iterations=6)
    kwargs["options"] = core("params").FitOptions(**fit)
    kwargs["textures"] = core("params").TextureSetOptions(**props.values(s, props.TEXTURES, TEXTURE_KEYS))
    return kwargs


def _material_run(**kw):
    return core("workflow").fit(**kw)


def _material_finish(context, result):
    from . import material
    mat = material.build_material(result.outputs["textureset"])
    s = context.scene.btf
    s.textureset_path = result.outputs["textureset"]
    s.material_name = mat.name
    return result.lines + [f"material {mat.name}"]


# ---- test scene and preview --------------------------------------------------------------------

def _scene_ready(s):
    return (True, "") if s.material_name in bpy.data.materials else (False, "build the material first")


def _scene_inputs(context):
    s = context.scene.btf
    if s.material_name not in bpy.data.materials:
        raise _error(f"material {s.material_name or '(none)'} not found; run Build material first")
    textureset = abspath(s.textureset_path)
    if not os.path.isfile(textureset):
        raise _error(f"texture set {textureset or '(none)'}: no such file; run Build material first")
    return {"material": s.material_name, "textureset": textureset}


def scene_params(textureset: str, height_px: int = 320):
    """The core's reference scene (``btf_core.render.Scene``) for a texture set: the texture wraps the
    cylinder once at its physical size, so Blender's render and ``btf render`` can be compared. The
    image is ``height_px`` high and as wide as the cylinder's outline needs (96 to 640 px)."""
    import math
    w_mm, h_mm = (float(v) for v in json.loads(Path(textureset).read_text())["size_mm"])
    aspect = (w_mm / math.pi) / h_mm  # diameter / height
    width_px = int(min(640, max(96, round(height_px * aspect * 1.4))))
    return core("render").Scene.default_for(w_mm, h_mm, size=(width_px, int(height_px)))


def _scene_finish(context, result):
    from . import scene
    params = scene_params(result["textureset"])
    scene.create_cylinder_scene(params, bpy.data.materials[result["material"]], scene=context.scene)
    obj = next(o for o in context.scene.objects if o.type == "MESH" and o.active_material is not None
               and o.active_material.name == result["material"])
    context.scene.btf.object_name = obj.name
    return [f"cylinder {obj.name}: radius {params.radius_mm:.1f} mm, height {params.height_mm:.1f} mm, "
            f"material {result['material']}, one point light"]


def _render_ready(s):
    return (True, "") if s.object_name in bpy.data.objects and bpy.context.scene.camera is not None else \
        (False, "create the test scene first")


def _render_inputs(context):
    if context.scene.camera is None:
        raise _error("the scene has no camera; run Create cylinder test scene first")
    return {"path": str(output_dir(context) / "preview.exr")}


def _render_finish(context, result):
    from . import scene
    image = scene.render(context.scene, result["path"])
    context.scene.btf.render_path = result["path"]
    img = bpy.data.images.load(result["path"], check_existing=True)
    img.reload()
    # and a PNG beside the linear EXR, exposed as btf render's preview, for any image viewer
    render = core("render")
    params = render.Scene.from_json(context.scene["btf_scene"]) if "btf_scene" in context.scene else None
    exposure = render.preview_exposure(image, params) if params is not None else 1.0
    png = Path(result["path"]).with_suffix(".png")
    core("imageio").write_image(png, core("colour").linear_to_srgb(np.clip(image * exposure, 0.0, 1.0)),
                                dtype="uint8")
    return [f"rendered {Path(result['path']).name} and {png.name}: {image.shape[1]} x {image.shape[0]} px, "
            f"largest value {float(image.max()):.3g}"]


# ---- scanner capture ----------------------------------------------------------------------------

def _scanners_inputs(context):
    return {}


def _scanners_run(**kw):
    return core("workflow").list_scanners(**kw)


def _scanners_finish(context, result):
    s = context.scene.btf
    s.scanners = json.dumps({"devices": result.figures["devices"], "lines": result.lines})
    if not s.capture_device and len(result.figures["devices"]) == 1:
        s.capture_device = result.figures["devices"][0]
    return result.lines


def capture_folder(context) -> str:
    s = context.scene.btf
    return abspath(s.capture_dir) or str(output_dir(context) / "capture")


def refresh_capture_state(context):
    """Re-read the capture folder's manifest into ``scene.btf.capture_state`` (for the panel)."""
    state = core("workflow").capture_status(capture_folder(context))
    context.scene.btf.capture_state = json.dumps(state)
    return state


def _capture_ready(s):
    return (True, "") if s.capture_device else (False, "find or name a scanner first")


def _capture_inputs(context):
    s = context.scene.btf
    if not s.capture_device:
        raise _error("no scanner given; run Find scanners or type the SANE device name")
    area = tuple(float(v) for v in s.capture_area)
    return {"device": s.capture_device, "output": capture_folder(context), "dpi": float(s.capture_dpi),
            "area_mm": area if area[2] > 0 and area[3] > 0 else None,
            **props.values(s, props.PREPARE, ("lamp_azimuth", "lamp_angle"))}


def _capture_run(**kw):
    return core("workflow").capture_scan(**kw)


def preview_image(name: str, rgb):
    """A Blender image ``name`` holding ``rgb`` ((H, W, 3) float, row 0 at the top), replaced if present."""
    import numpy as np
    h, w = rgb.shape[:2]
    img = bpy.data.images.get(name)
    if img is not None and tuple(img.size) != (w, h):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, float_buffer=True)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb[::-1]  # Blender's rows go bottom up
    img.pixels.foreach_set(rgba.reshape(-1))
    img.update()
    return img


def _capture_finish(context, result):
    step = result.figures["step"]
    preview_image(f"BTF capture {step}", result.data["preview"]).preview_ensure()  # the panel's thumbnail
    state = refresh_capture_state(context)
    if all(st["captured"] for st in state if st["name"] != "colorchecker"):
        s = context.scene.btf  # a complete capture is the input of Prepare scans
        s.scan_source, s.scans_dir = "FOLDER", result.outputs["folder"]
        cc = next(st for st in state if st["name"] == "colorchecker")
        s.colorchecker = cc["file"] if cc["captured"] else ""
    return result.lines


# ---- asset library --------------------------------------------------------------------------------

def _library_ready(s):
    if not os.path.isfile(abspath(s.library_catalog)):
        return False, "choose a catalog file"
    return (True, "") if abspath(s.library_dir) else (False, "choose the library folder")


def _library_inputs(context):
    s = context.scene.btf
    if not abspath(s.library_dir):
        raise _error("no library folder given")
    return {"catalog": _file(s.library_catalog, "catalog"), "output": abspath(s.library_dir),
            "pack": s.library_pack, **_where(s)}


def _library_run(**kw):
    return core("workflow").library_core(**kw)


def _library_finish(context, result):
    from . import library
    report = result.data["report"]
    # the Blender part needs bpy: materials, previews and .blend files, here on the main thread
    assets = library.build_assets(report.library_dir, report.pending, pack=context.scene.btf.library_pack)
    report.merge_assets(assets, core("library").read_manifest(report.library_dir))
    if context.scene.btf.library_register:
        library.register_library(report.library_dir, save=False)
    return [f"{r.name}: {r.status}" + (f" ({r.note})" if r.note else "") for r in report.rows] or \
        ["the catalog lists no material"]


STEPS = {st.name: st for st in (
    Step("synth", "Example data", "btf.make_example", _synth_inputs, _synth_run, _synth_finish,
         lambda s: (True, "")),
    Step("prepare", "Prepare scans", "btf.prepare_scans", _prepare_inputs, _prepare_run, _prepare_finish,
         _prepare_ready),
    Step("extrapolate", "Extrapolate", "btf.extrapolate", _extrapolate_inputs, _extrapolate_run,
         _extrapolate_finish, _extrapolate_ready),
    Step("material", "Build material", "btf.build_material", _material_inputs, _material_run,
         _material_finish, _material_ready),
    Step("scene", "Create cylinder test scene", "btf.create_scene", _scene_inputs, None, _scene_finish,
         _scene_ready),
    Step("render", "Render preview", "btf.render_preview", _render_inputs, None, _render_finish, _render_ready),
    Step("scanners", "Find scanners", "btf.find_scanners", _scanners_inputs, _scanners_run, _scanners_finish,
         lambda s: (True, "")),
    Step("capture", "Scan", "btf.capture_scan", _capture_inputs, _capture_run, _capture_finish, _capture_ready),
    Step("library", "Build library", "btf.build_library", _library_inputs, _library_run, _library_finish,
         _library_ready),
)}
