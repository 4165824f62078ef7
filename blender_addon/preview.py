"""Exact single-light preview of a compressed BTF in Cycles: an OSL Script node that evaluates the BTF.

Blender has no BTF material, and OSL cannot define new closures or loop over lights. The preview
therefore computes its own lighting for **one named point light** and emits the result: the OSL
shader (``osl/btf_preview.osl``) evaluates ``f_btf(uv, wi, wo) = sum_k SxV_k(uv) U_k(wi, wo)`` with
the core's own interpolation and colour-model decoding, multiplies by ``P / (4 pi d^2)`` (``P``
the light's power in watts, ``d`` its distance in metres) and by a ``trace()`` shadow ray, and
emits that radiance. This equals what the real point light would reflect off the BTF, so the
image matches :func:`btf_core.render.render_btf` of the same scene (``tests/blender/test_preview.py``
checks PSNR >= 35 dB; ``bench/bench_fidelity.py`` measures it for every synthetic material).

Limits (by design of OSL in Cycles):

* **Cycles on the CPU only**: OSL needs the CPU device (``trace()`` and file textures do not run on
  GPUs); :func:`enable_osl` sets ``scene.cycles.shading_system`` and the CPU device.
* **One point light**: the material ignores every other light and the world; it emits, so it
  lights other objects (its emission sampling is off, so Cycles does not treat it as a lamp).
* **Metric UVs** (see :mod:`.material`): UV units are metres of surface with the texture's top-left
  at the UV origin; the Tangent node gives the frame's x axis (increasing u).
* The images are read by OpenImageIO straight from the export folder (absolute paths in the
  node): moving the folder needs :func:`relink_preview`.

Light position and power follow the light through drivers (simple expressions, which Blender
evaluates without Python, so they work with auto-run scripts disabled); :func:`update_preview_light`
sets them directly (and retargets the drivers) for another light.

Public functions: :func:`export_for_preview`, :func:`build_preview_material`,
:func:`update_preview_light`, :func:`relink_preview`, :func:`enable_osl`, :func:`compile_script_node`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import bpy

from ._core import core

__all__ = ["OSL_SOURCE", "TEXT_NAME", "export_for_preview", "build_preview_material", "update_preview_light",
           "relink_preview", "enable_osl", "compile_script_node"]

#: The shader source shipped with the add-on, loaded into an internal text block.
OSL_SOURCE = Path(__file__).parent / "osl" / "btf_preview.osl"
TEXT_NAME = "btf_preview.osl"
SCRIPT_NODE = "BTF preview (OSL)"

_PROP_EXPORT = "btf_osl_export"  # material custom property: the export json
_PROP_LIGHT = "btf_preview_light"  # material custom property: the light object's name


def _errors():
    return core("errors")


def export_for_preview(btf_path, out_dir=None, name=None):
    """Export the BTF file ``btf_path`` for the preview (``btf_core.osl_export.export_osl``) into
    ``out_dir`` (default: ``<btf stem>_osl/`` beside the file); returns the json path."""
    btf_path = Path(btf_path)
    btf = core("files").read(btf_path)
    out_dir = Path(out_dir) if out_dir is not None else btf_path.with_name(btf_path.stem + "_osl")
    return core("osl_export").export_osl(btf, out_dir, name or btf_path.stem)


def enable_osl(scene) -> None:
    """Cycles with OSL on the CPU: what the preview needs."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.shading_system = True


def _text_block():
    """The shader source as an internal text block (reused when its contents are current)."""
    src = OSL_SOURCE.read_text()
    text = bpy.data.texts.get(TEXT_NAME)
    if text is None or text.as_string().rstrip() != src.rstrip():
        text = text or bpy.data.texts.new(TEXT_NAME)
        text.from_string(src)
    return text


_OSO_PARAM = re.compile(r"^(o?param)\t(closure color|\w+)\t(\w+)\t([^\t%]*)(.*)$")
_SOCKET_TYPES = {"float": "NodeSocketFloat", "int": "NodeSocketInt", "string": "NodeSocketString",
                 "color": "NodeSocketColor", "point": "NodeSocketVector", "vector": "NodeSocketVector",
                 "normal": "NodeSocketVector", "closure color": "NodeSocketShader"}


def _oso_parameters(bytecode: str):
    """(is_output, type, name, default values, is_bool) of every parameter of compiled OSL (.oso)."""
    out = []
    for line in bytecode.splitlines():
        m = _OSO_PARAM.match(line)
        if m:
            kind, typ, name, default, rest = m.groups()
            is_bool = typ == "int" and ('widget,"checkBox"' in rest or 'widget,"boolean"' in rest)
            out.append((kind == "oparam", typ, name, default.split(), is_bool))
    return out


def _sockets_from_oso(node, bytecode: str) -> None:
    """Create the Script node's sockets from the compiled shader's parameters, as Cycles'
    ``shader_param_ensure`` does from oslquery (same socket types, names and defaults)."""
    wanted = {False: [], True: []}
    for is_out, typ, name, default, is_bool in _oso_parameters(bytecode):
        stype = "NodeSocketBool" if is_bool else _SOCKET_TYPES.get(typ)
        if stype is None:
            continue
        socks = node.outputs if is_out else node.inputs
        sock = socks.get(name)
        if sock is not None and sock.bl_idname != stype:
            socks.remove(sock)
            sock = None
        if sock is None:
            sock = socks.new(type=stype, name=name, identifier=name)
            if not is_out and default:
                if stype == "NodeSocketBool":
                    sock.default_value = bool(int(default[0]))
                elif stype == "NodeSocketInt":
                    sock.default_value = int(default[0])
                elif stype == "NodeSocketFloat":
                    sock.default_value = float(default[0])
                elif stype == "NodeSocketString":
                    sock.default_value = default[0].strip('"')
                elif stype == "NodeSocketColor":
                    sock.default_value = (*[float(x) for x in default[:3]], 1.0)
                elif stype == "NodeSocketVector":
                    sock.default_value = [float(x) for x in default[:3]]
        wanted[is_out].append(name)
    for is_out, socks in ((False, node.inputs), (True, node.outputs)):
        for sock in [x for x in socks if x.identifier not in wanted[is_out]]:
            socks.remove(sock)


def compile_script_node(node) -> None:
    """Compile the node's internal OSL text and create its sockets.

    Blender 4.2 does it all in C++ (``cycles.osl.update_script_node``). From 4.4 that function reads
    the parameters through the ``oslquery`` Python module, whose types belong to Blender's own
    OpenImageIO bindings and fail when another OpenImageIO module is already loaded in the process
    (the pip one, in the ``bpy``-module environments); so there the text is compiled with Cycles'
    ``update_internal_script`` and the sockets are made from the compiled parameters here, the way
    Cycles makes them.

    Raises :class:`btf_core.errors.BTFError` with Cycles' messages when compilation fails.
    """
    import cycles.osl

    messages = []
    report = lambda kind, msg: messages.append((set(kind), msg))
    name = node.script.name if node.script else node.filepath
    if hasattr(cycles.osl, "update_internal_script") and node.mode == "INTERNAL":
        ok, oso_path, bytecode, bytecode_hash = cycles.osl.update_internal_script(report, node.script)
        if ok and bytecode:
            node.bytecode = bytecode
            node.bytecode_hash = bytecode_hash
            _sockets_from_oso(node, bytecode)
        if oso_path and os.path.exists(oso_path):
            os.remove(oso_path)
    else:
        cycles.osl.update_script_node(node, report)
    errors = [m for k, m in messages if "ERROR" in k]
    if errors or "UV" not in node.inputs or "Emission" not in node.outputs:
        raise _errors().BTFError(f"{name}: OSL compilation failed ({'; '.join(errors) or 'no sockets'}); "
                                 "oslc's messages are on the console")


def _stored_path(path: Path) -> str:
    """Relative to the .blend when saved (so a moved project keeps working), else absolute."""
    if bpy.data.is_saved:
        try:
            return bpy.path.relpath(str(path))
        except ValueError:  # another drive
            pass
    return str(path)


def _set_files(node, info) -> None:
    paths = info["paths"]
    for c in range(3):
        node.inputs[f"SxV{c}"].default_value = str(paths["sxv"][c])
        node.inputs[f"U{c}"].default_value = str(paths["u"][c])
    node.inputs["IndexMap"].default_value = str(paths["index"]) if paths["index"] is not None else ""
    node.inputs["LightTable"].default_value = str(paths["lights"])
    node.inputs["ViewTable"].default_value = str(paths["views"])


def _table_width(info, key) -> int:
    t = info["tables"][key]
    return max(int(info["lookup_size"]), t["vertices"], t["triangles"], t["edges"])


def build_preview_material(export, name: str | None = None, *, light=None, uv_map: str | None = None,
                           shadows: bool = True, drivers: bool = True):
    """The emission material that shows the BTF exactly under one point light.

    Parameters
    ----------
    export : path of ``<name>_osl.json`` (:func:`btf_core.osl_export.export_osl`,
        :func:`export_for_preview`).
    name : material name (default ``"<export name> (BTF preview)"``).
    light : the point-light object (or its name) whose position and power drive the shader; None
        leaves the defaults (origin + 1 m up, 1 W) until :func:`update_preview_light`.
    uv_map : the UV map holding metric UVs (default: the object's active UV map).
    shadows : trace a shadow ray towards the light.
    drivers : follow the light with drivers (else the values are set once).

    Returns
    -------
    bpy.types.Material
        Its node tree: UV Map and Tangent (UV) -> Script node (internal text ``btf_preview.osl``)
        -> Material Output; custom properties ``btf_osl_export`` and ``btf_preview_light``.
    """
    osl = core("osl_export")
    info = osl.read_osl_export(Path(bpy.path.abspath(str(export))))
    mat = bpy.data.materials.new(name or f"{info['name']} (BTF preview)")
    if mat.node_tree is None:  # 4.2: materials start without a tree; 5.0 deprecates use_nodes
        mat.use_nodes = True
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    out.target = "CYCLES"
    out.location = (600, 0)
    uv = tree.nodes.new("ShaderNodeUVMap")
    uv.location = (-400, 100)
    tan = tree.nodes.new("ShaderNodeTangent")
    tan.direction_type = "UV_MAP"
    tan.location = (-400, -100)
    if uv_map:
        uv.uv_map = uv_map
        tan.uv_map = uv_map
    node = tree.nodes.new("ShaderNodeScript")
    node.name = node.label = SCRIPT_NODE
    node.mode = "INTERNAL"
    node.script = _text_block()
    node.location = (0, 0)
    node.width = 300
    compile_script_node(node)
    tree.links.new(uv.outputs["UV"], node.inputs["UV"])
    tree.links.new(tan.outputs["Tangent"], node.inputs["Tangent"])
    tree.links.new(node.outputs["Emission"], out.inputs["Surface"])

    ints = {"K0": info["k"][0], "K1": info["k"][1], "K2": info["k"][2], "Width": info["width"],
            "Height": info["height"], "SampleWidth": info["sample_width"], "SampleHeight": info["sample_height"],
            "NLights": info["n_lights"], "NViews": info["n_views"], "LookupSize": info["lookup_size"],
            "LightTableWidth": _table_width(info, "lights"), "ViewTableWidth": _table_width(info, "views"),
            "ColourModel": info["colour_model"], "DynamicRange": info["dynamic_range"]}
    for k, v in ints.items():
        node.inputs[k].default_value = int(v)
    _set_flag(node.inputs["CosineFlag"], info["cosine_flag"])
    _set_flag(node.inputs["Shadows"], shadows)
    node.inputs["TexelU"].default_value = float(info["texel_mm"][0])
    node.inputs["TexelV"].default_value = float(info["texel_mm"][1])
    node.inputs["ColourMean"].default_value = [float(x) for x in info["colour_mean"]]
    for r in range(3):
        node.inputs[f"ColourMatrix{r}"].default_value = [float(x) for x in info["colour_matrix"][r]]
    _set_files(node, info)
    mat[_PROP_EXPORT] = _stored_path(Path(info["folder"]) / f"{info['name']}_osl.json")
    if hasattr(mat, "cycles") and hasattr(mat.cycles, "emission_sampling"):
        mat.cycles.emission_sampling = "NONE"  # it emits, but it is not a lamp
    if light is not None:
        update_preview_light(mat, light, drivers=drivers)
    return mat


def _set_flag(sock, value) -> None:
    sock.default_value = bool(value) if sock.bl_idname == "NodeSocketBool" else int(bool(value))


def _script_node(material):
    node = material.node_tree.nodes.get(SCRIPT_NODE) if material.node_tree else None
    if node is None:
        raise _errors().BTFValueError(f"material {material.name!r}: no {SCRIPT_NODE!r} node; expected a "
                                      "material made by build_preview_material")
    return node


def update_preview_light(material, light, *, drivers: bool = True) -> None:
    """Make ``light`` (a point-light object or its name) the preview's light: its world position
    (metres) and power (watts) are set now and, with ``drivers``, followed by drivers."""
    if isinstance(light, str):
        obj = bpy.data.objects.get(light)
        if obj is None:
            raise _errors().BTFValueError(f"light {light!r}: no such object")
        light = obj
    if light.type != "LIGHT" or light.data.type != "POINT":
        raise _errors().BTFValueError(f"light {light.name!r}: a {light.type.lower()}"
                                      + (f" ({light.data.type.lower()} light)" if light.type == "LIGHT" else "")
                                      + "; the BTF preview expects a point light")
    node = _script_node(material)
    pos = node.inputs["LightPosition"]
    power = node.inputs["LightPower"]
    pos.default_value = tuple(light.matrix_world.translation)
    power.default_value = float(light.data.energy)
    tree = material.node_tree
    for sock, n in ((pos, 3), (power, 1)):
        for i in range(n):
            try:
                sock.driver_remove("default_value", i if n > 1 else -1)
            except TypeError:
                pass
    if drivers:
        for i, axis in enumerate("XYZ"):
            fc = pos.driver_add("default_value", i)
            d = fc.driver
            d.type = "SCRIPTED"
            var = d.variables.new()
            var.name = "loc"
            var.type = "TRANSFORMS"
            var.targets[0].id = light
            var.targets[0].transform_type = f"LOC_{axis}"
            var.targets[0].transform_space = "WORLD_SPACE"
            d.expression = "loc"
        fc = power.driver_add("default_value")
        d = fc.driver
        d.type = "SCRIPTED"
        var = d.variables.new()
        var.name = "power"
        var.type = "SINGLE_PROP"
        var.targets[0].id_type = "LIGHT"
        var.targets[0].id = light.data
        var.targets[0].data_path = "energy"
        d.expression = "power"
    material[_PROP_LIGHT] = light.name
    tree.update_tag()


def relink_preview(material, export) -> None:
    """Point the preview at the export ``<name>_osl.json`` in its new place (same BTF, moved folder)."""
    osl = core("osl_export")
    info = osl.read_osl_export(Path(bpy.path.abspath(str(export))))
    node = _script_node(material)
    if (node.inputs["Width"].default_value, node.inputs["Height"].default_value) != (info["width"], info["height"]):
        raise _errors().BTFValueError(f"{export}: a {info['width']} x {info['height']} BTF; the material shows a "
                                      f"{node.inputs['Width'].default_value} x {node.inputs['Height'].default_value} "
                                      "one (build a new preview material instead)")
    _set_files(node, info)
    material[_PROP_EXPORT] = _stored_path(Path(info["folder"]) / f"{info['name']}_osl.json")
