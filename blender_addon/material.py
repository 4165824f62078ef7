"""Build a Blender material from a fitted texture set (``btf fit``) or any folder of Node-Wrangler-named maps.

Node setup (one Principled BSDF, Cycles and EEVEE, Blender 4.2 to 5.x)::

    UV Map ------> Mapping -> Image Textures -> Principled BSDF -> Material Output
    size inputs --/                         \\-> Normal Map --/           /
                                             \\-> Displacement ----------/
                                              (AO loaded, not connected, as Node Wrangler does;
                                               presets: linked to a glTF Material Output node)

with frames "Texture coordinates", "Texture maps" and "Surface".

UV convention: metric UVs
-------------------------
The material expects **UVs in metres of surface**: ``u`` along the texture's columns, ``v`` up the
texture, and the texture's **top-left corner at the UV origin** (the texture then lies at
``v <= 0``; it repeats in every direction). The Mapping node turns them into image coordinates::

    image (s, t) = (u * 1000 / width_mm, 1 + v * 1000 / height_mm)

so a 20 cm sample is 20 cm on the object whatever its size. :func:`uv_unwrap_cylinder` writes such
UVs for a cylinder (``u = r phi`` counter-clockwise from +x seen from above, ``v = z - z_top``: the
reference renderer's mapping, btf_core/render.py); :func:`ensure_metric_uvs` rescales an object's
existing unwrap to metres (uniformly, from the ratio of surface area to UV area) and moves the top
left of its UV bounds to the origin.

Real-world size: the Mapping's Scale is not a constant but comes from four Value nodes in the
"Texture coordinates" frame, which an artist can edit in the Shader Editor: *Texture width (mm)*
and *Texture height (mm)* (the texture set's ``size_mm``) and *UV span u (m)*, *UV span v (m)*, the
metres of surface one UV unit spans (1 for metric UVs, the default)::

    Scale = (span_u * 1000 / width_mm, span_v * 1000 / height_mm, 1)     (Math nodes, Combine XYZ)

so for metric UVs the image coordinates are the formula above, as the constant Scale of earlier
versions made them (bit for bit where the sizes are exact in float32). An object with 0-1 UVs
keeps them and gets span = its size instead: :func:`set_real_world_size` (the operator *Real-world
Size*) sets the size and/or the span, given or measured on the object (:func:`uv_span`: surface
over UV area per axis, a 2 x 1 m plane with 0-1 UVs spans 2 x 1 m), and the material's
``btf_size_mm``; :func:`real_world_size` reads the nodes back.

Images: 8/16-bit base colour is sRGB, every other map is data (``colorspace_settings.is_data``,
robust to renamed OCIO colour spaces); normal maps are OpenGL (+Y), as ``btf fit`` writes them and
Node Wrangler expects. With ``relative=True`` and a saved .blend, maps outside the .blend's folder
are copied to ``//textures/<name>/`` beside it and referenced relatively, so the folder travels with
the file; an unsaved .blend gets absolute paths (as Node Wrangler and Import Images as Planes do);
``pack=True`` packs them into the .blend instead.

Height: the Displacement node turns the height map into metres, ``(value - Midlevel) * Scale``,
with the Midlevel and Scale of the record's ``height_encoding``: for the default mm map 0 and
0.001; for ``btf fit --height-encoding node-wrangler-5`` / ``-4`` 0.5 and 0.01 / 1, the values
Node Wrangler's own Principled setup leaves on its Displacement node in Blender 5 / 4 (the node's
defaults), so both give the same displacement. Node Wrangler on the default mm map does not: it
displaces by ``(h_mm - 0.5) * Scale`` (docs/fit.md). The material's displacement method is
*Displacement only*: the normal map already holds the fitted slopes, and the default *Bump* would
apply them a second time. True displacement needs geometry (subdivision); on a plain mesh it has
no visible effect.

Presets (``btf fit --preset gltf|unreal|unity``): a packed map (ORM, HDRP's mask map) is one Image
Texture and a Separate Color node whose channels feed Roughness (through ``1 - x`` for smoothness),
Metallic and the AO; DirectX normals get their green flipped back before the Normal Map node. For
these presets the material is also ready for Blender's glTF exporter: the AO goes to the Occlusion
input of a "glTF Material Output" node group (where io_scene_gltf2 looks for it; it renders
nothing), and Specular IOR Level passes a Math node x 1 that makes the exporter write
KHR_materials_specular's factor right (:func:`_gltf_specular`). The blender preset's material is
unchanged.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import bpy
import numpy as np

from ._core import core

__all__ = ["TEXTURESET_FORMAT", "load_textureset", "build_material", "uv_unwrap_cylinder", "ensure_metric_uvs",
           "uv_box_metric", "set_metric_uvs", "UV_MODES", "SPAN_MODES", "mapping_scale", "real_world_size",
           "set_real_world_size", "span_of_triangles", "uv_span", "principled_input"]

TEXTURESET_FORMAT = "btf-textureset"
_KEY_TO_SOCKET = {"basecolor": "Base Color", "normal": "Normal", "roughness": "Roughness",
                  "specular": "Specular IOR Level", "height": "Displacement", "ao": "Ambient Occlusion",
                  "sheen": "Sheen Weight", "metallic": "Metallic"}
#: the Displacement node's (Midlevel, Scale) for a folder of maps without a record: a 0..1 height map
#: centred on 0.5, 10 cm from black to white (a guess; the map's own unit is unknown)
_FOLDER_DISPLACEMENT = (0.5, 0.1)
# Colour spaces a texture set may name -> Blender colour-space names to try (4.2 and 5.x configs).
_SPACES = {"sRGB": ("sRGB",), "Linear Rec.709": ("Linear Rec.709", "Linear"), "Linear": ("Linear Rec.709", "Linear"),
           "Non-Color": ()}


def _errors():
    return core("errors")


# ---- texture sets ------------------------------------------------------------------------

def load_textureset(textureset, *, size_mm=None) -> dict:
    """Read a texture set: a ``<name>_textureset.json`` or a folder (with one such json, else
    Node-Wrangler-named maps).

    Returns a dict with ``name``, ``maps`` (socket name -> absolute Path), ``data`` (socket ->
    True for Non-Color maps, else the colour-space name: "sRGB" or "Linear Rec.709"), ``size_mm`` (w, h) of one texture repeat, ``constants`` (dict) and
    ``json`` (the json path or None). ``size_mm`` overrides the json's; a folder without a json
    gets ``size_mm`` or 1000 x 1000 (one repeat per metre). Also ``packed`` (record key -> ``{"path",
    "data", "channels": {index: (socket, inverted)}}``: the ORM or mask map of a preset, its channels
    wired through a Separate Color node), ``normal_convention`` ("OpenGL" or "DirectX"),
    ``displacement`` ``(midlevel, scale)``: the Displacement node's inputs that turn the height map
    into metres (the record's ``height_encoding``) and ``preset``.
    """
    E = _errors()
    path = Path(bpy.path.abspath(str(textureset)))
    if path.is_dir():
        found = sorted(path.glob("*_textureset.json"))
        if len(found) > 1:
            raise E.BTFFormatError(f"{len(found)} *_textureset.json files ({', '.join(p.name for p in found)}); "
                                   "expected one, or pass the json itself", path)
        if found:
            path = found[0]
        else:
            names = core("texture_names")
            maps = {s: Path(p).resolve() for s, p in names.texture_set_from_folder(path).items()}
            data = {s: True if s in names.DATA_SOCKETS else "sRGB" for s in maps}
            gloss = {s for s, p in maps.items() if s == "Roughness" and names.is_gloss_map(p.name)}
            return {"name": path.name, "maps": maps, "data": data, "gloss": gloss,
                    "size_mm": tuple(float(x) for x in (size_mm or (1000.0, 1000.0))), "constants": {},
                    "json": None, "normal_convention": "OpenGL", "height_unit": None, "packed": {},
                    "displacement": _FOLDER_DISPLACEMENT, "preset": None}
    if not path.is_file():
        raise E.BTFFormatError("no such file or folder; expected a *_textureset.json or a folder of maps", path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise E.BTFFormatError(f"not valid JSON ({e})", path) from None
    if not isinstance(doc, dict) or doc.get("format") != TEXTURESET_FORMAT:
        raise E.BTFFormatError(f"format {doc.get('format') if isinstance(doc, dict) else None!r}; expected "
                               f"{TEXTURESET_FORMAT!r}", path, "format")
    if doc.get("version") != 1:
        raise E.BTFFormatError(f"version {doc.get('version')!r}; expected 1", path, "version")
    maps_doc = doc.get("maps")
    if not isinstance(maps_doc, dict):
        raise E.BTFFormatError("expected an object of map files", path, "maps")
    ts_core = core("fit.textureset")
    sources = ts_core.texture_sources(doc, path)  # which file (and channel) holds each map, checked
    convention = doc.get("normal_convention", "OpenGL")
    if convention not in ts_core.NORMAL_CONVENTIONS:
        raise E.BTFFormatError(f"normal convention {convention!r}; expected 'OpenGL' (+Y up) or 'DirectX' (-Y)",
                               path, "normal_convention")
    displacement = ts_core.height_encoding_of(doc, path)
    size = _pair_or_none(size_mm or doc.get("size_mm"))
    if size is None:
        raise E.BTFFormatError(f"size_mm {doc.get('size_mm')!r}; expected two positive sizes in mm", path, "size_mm")
    spaces = doc.get("colour_space") or {}
    files, maps, data, packed = {}, {}, {}, {}
    for key, fn in maps_doc.items():
        p = (path.parent / str(fn)).resolve()
        if not p.is_file():
            raise E.BTFFormatError(f"map {key!r}: file {fn!r} is missing", path, "maps")
        files[key] = p
        space = spaces.get(key, "sRGB" if key == "basecolor" else "Non-Color")
        if space not in _SPACES:
            raise E.BTFFormatError(f"colour space {space!r} of map {key!r}; expected one of {sorted(_SPACES)}",
                                   path, "colour_space")
        data[key] = space if space != "Non-Color" else True
    for logical, (key, channel, inverted) in sources.items():
        sock = _KEY_TO_SOCKET[logical]
        if channel is None:
            maps[sock] = files[key]
            data[sock] = data[key]
        else:  # a channel of a packed map (ORM, HDRP's mask map)
            packed.setdefault(key, {"path": files[key], "data": data[key], "channels": {}})
            packed[key]["channels"][channel] = (sock, inverted)
    data = {sock: data[sock] for sock in maps}
    return {"name": str(doc.get("name") or path.stem.replace("_textureset", "")), "maps": maps, "data": data,
            "gloss": set(), "size_mm": size, "constants": dict(doc.get("constants") or {}), "json": path,
            "normal_convention": convention, "height_unit": doc.get("height_unit", "mm"),
            "packed": packed, "displacement": displacement, "preset": str(doc.get("preset", "blender"))}


# ---- images ------------------------------------------------------------------------------

def _image(path: Path, *, is_data, pack: bool, relative: bool, folder_name: str):
    """Load (or reuse) an image, with its colour space, stored relatively / absolutely / packed."""
    target = path
    if relative and bpy.data.is_saved and not pack:
        blend_dir = Path(bpy.path.abspath("//")).resolve()
        try:
            target.relative_to(blend_dir)
        except ValueError:  # outside the .blend's folder: copy it beside the .blend
            dest = blend_dir / "textures" / folder_name
            dest.mkdir(parents=True, exist_ok=True)
            target = dest / path.name
            if not target.exists() or target.stat().st_mtime < path.stat().st_mtime:
                with core("publish").atomic_file(target) as tmp:
                    shutil.copy2(path, tmp)
    img = bpy.data.images.load(str(target), check_existing=True)
    if is_data is True:
        img.colorspace_settings.is_data = True
    else:
        img.colorspace_settings.is_data = False
        # Names of the stock OCIO configs; a renamed space (custom config) keeps Blender's guess.
        for cs in _SPACES.get(is_data, ("sRGB",)):
            try:
                img.colorspace_settings.name = cs
                break
            except TypeError:
                continue
    if pack:
        img.pack()
    elif relative and bpy.data.is_saved:
        try:
            img.filepath = bpy.path.relpath(str(target))
        except ValueError:  # another drive (Windows): stay absolute
            pass
    return img


def principled_input(node, name: str):
    """The Principled BSDF input ``name`` or None (sockets differ between versions, e.g. 'Diffuse
    Roughness' is 5.0+)."""
    return node.inputs.get(name)


# ---- the material ------------------------------------------------------------------------

def build_material(textureset, name=None, *, pack: bool = False, relative: bool = True, displacement: bool = True,
                   uv_map: str | None = None, size_mm=None):
    """A Principled BSDF material of a texture set.

    Parameters
    ----------
    textureset : ``<name>_textureset.json`` (btf fit), or a folder holding one, or a folder of maps
        named as Node Wrangler expects (``_diff``, ``_nor_gl``, ``_rough``, ...).
    name : material name (default: the texture set's name).
    pack : pack the images into the .blend.
    relative : relative image paths (maps copied beside a saved .blend; absolute when unsaved).
    displacement : add the Displacement node (the height map -> m) and connect it to the output.
    uv_map : UV map of the metric UVs (default: the object's active one).
    size_mm : (w, h) of one texture repeat in mm, overriding the json's ``size_mm`` (a folder without
        a json defaults to 1 m).

    Returns
    -------
    bpy.types.Material with custom properties ``btf_textureset`` (the source) and ``btf_size_mm``.
    """
    ts = load_textureset(textureset, size_mm=size_mm)
    mat = bpy.data.materials.new(name or ts["name"])
    if mat.node_tree is None:  # 4.2: no tree until use_nodes; 5.0: always a tree, use_nodes deprecated
        mat.use_nodes = True
    tree = mat.node_tree
    tree.nodes.clear()
    nodes, links = tree.nodes, tree.links

    def frame(label, loc):
        f = nodes.new("NodeFrame")
        f.label = f.name = label
        f.location = loc
        f.label_size = 20
        f.shrink = True
        return f

    f_coord = frame("Texture coordinates", (0, 0))
    f_maps = frame("Texture maps", (0, 0))
    f_surf = frame("Surface", (0, 0))

    uv = nodes.new("ShaderNodeUVMap")
    uv.location = (-1100, 120)
    uv.parent = f_coord
    if uv_map:
        uv.uv_map = uv_map
    mapping = nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.location = (-900, 0)
    mapping.parent = f_coord
    mapping.inputs["Location"].default_value = (0.0, 1.0, 0.0)  # top-left corner at the UV origin
    mapping.label = "UV -> image"
    links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    _add_size_inputs(tree, mapping, f_coord)
    _write_size_inputs(tree, ts["size_mm"], (1.0, 1.0))

    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.location = (300, 0)
    bsdf.parent = f_surf
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (700, 0)
    out.parent = f_surf
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])

    order = ["Base Color", "Metallic", "Roughness", "Specular IOR Level", "Sheen Weight", "Normal", "Bump",
             "Displacement", "Transmission Weight", "Emission Color", "Alpha", "Ambient Occlusion"]
    y = 300
    texs = {}
    src = {}  # Principled socket (or "Ambient Occlusion", "Normal", ...) -> the output that carries it
    for sock in [s for s in order if s in ts["maps"]]:
        img = _image(ts["maps"][sock], is_data=ts["data"][sock], pack=pack, relative=relative,
                     folder_name=ts["name"])
        texs[sock] = tex = _tex_node(nodes, links, mapping, img, sock, f"map: {sock}", (-600, y), f_maps)
        src[sock] = tex.outputs["Color"]
        y -= 280
    for key, pk in ts.get("packed", {}).items():
        img = _image(pk["path"], is_data=pk["data"], pack=pack, relative=relative, folder_name=ts["name"])
        if img.channels == 4 or any(i == 3 for i in pk["channels"]):
            img.alpha_mode = "CHANNEL_PACKED"  # the alpha is a map of its own (HDRP's smoothness)
        label = f"{key}: " + ", ".join(f"{'RGBA'[i]} {_PACKED_LABEL.get(s, s)}{' (1 - x)' if inv else ''}"
                                       for i, (s, inv) in sorted(pk["channels"].items()))
        tex = _tex_node(nodes, links, mapping, img, label, f"map: {key}", (-600, y), f_maps)
        sep = nodes.new("ShaderNodeSeparateColor")
        sep.mode = "RGB"
        sep.name = sep.label = f"{key}: channels"
        sep.location = (-300, y)
        sep.parent = f_maps
        links.new(tex.outputs["Color"], sep.inputs["Color"])
        for i, (sock, inverted) in sorted(pk["channels"].items()):
            out_sock = tex.outputs["Alpha"] if i == 3 else sep.outputs[i]
            if inverted:  # smoothness -> roughness
                inv = nodes.new("ShaderNodeMath")
                inv.operation = "SUBTRACT"
                inv.inputs[0].default_value = 1.0
                inv.name = inv.label = f"{sock} = 1 - {key}.{'RGBA'[i]}"
                inv.location = (-120, y - 60 * i)
                inv.parent = f_maps
                links.new(out_sock, inv.inputs[1])
                out_sock = inv.outputs[0]
            src[sock] = out_sock
        y -= 280
    gltf_ready = ts.get("preset") not in (None, "blender")  # presets for other tools: what glTF export keeps

    for sock, out_sock in src.items():
        if sock in ("Normal", "Bump", "Displacement", "Ambient Occlusion"):
            continue
        target = principled_input(bsdf, sock)
        if target is None:
            continue
        tex = texs.get(sock)
        if sock == "Roughness" and sock in ts["gloss"]:
            inv = nodes.new("ShaderNodeInvert")
            inv.location = (0, tex.location.y)
            inv.parent = f_surf
            links.new(out_sock, inv.inputs["Color"])
            out_sock = inv.outputs["Color"]
        if sock == "Specular IOR Level" and gltf_ready:
            out_sock = _gltf_specular(nodes, links, tex, out_sock, f_surf)
        links.new(out_sock, target)
        if sock == "Emission Color" and principled_input(bsdf, "Emission Strength") is not None:
            bsdf.inputs["Emission Strength"].default_value = 1.0
    if gltf_ready and "Ambient Occlusion" in src:
        _gltf_occlusion(nodes, links, src["Ambient Occlusion"], f_surf)

    normal_out = None
    if "Normal" in src:
        nm = nodes.new("ShaderNodeNormalMap")
        nm.space = "TANGENT"
        if uv_map:
            nm.uv_map = uv_map
        nm.location = (0, texs["Normal"].location.y)
        nm.parent = f_surf
        colour = src["Normal"]
        if ts.get("normal_convention") == "DirectX":
            colour = _flip_green(nodes, links, colour, texs["Normal"].location.y, f_surf)
        links.new(colour, nm.inputs["Color"])
        normal_out = nm.outputs["Normal"]
    if "Bump" in texs:
        bump = nodes.new("ShaderNodeBump")
        bump.location = (100, texs["Bump"].location.y)
        bump.parent = f_surf
        links.new(texs["Bump"].outputs["Color"], bump.inputs["Height"])
        if normal_out is not None:
            links.new(normal_out, bump.inputs["Normal"])
        normal_out = bump.outputs["Normal"]
    if normal_out is not None:
        links.new(normal_out, bsdf.inputs["Normal"])
    if "Displacement" in texs and displacement:
        disp = nodes.new("ShaderNodeDisplacement")
        disp.location = (300, -650)
        disp.parent = f_surf
        # height in metres = (value - Midlevel) * Scale: the record's height encoding (mm: 0 and 0.001)
        midlevel, scale = ts.get("displacement") or _FOLDER_DISPLACEMENT
        disp.inputs["Scale"].default_value = scale
        disp.inputs["Midlevel"].default_value = midlevel
        links.new(texs["Displacement"].outputs["Color"], disp.inputs["Height"])
        links.new(disp.outputs["Displacement"], out.inputs["Displacement"])
        # The normal map carries the slopes already; bump from the height would double them.
        if hasattr(mat, "displacement_method"):
            mat.displacement_method = "DISPLACEMENT"
        elif hasattr(mat, "cycles") and hasattr(mat.cycles, "displacement_method"):
            mat.cycles.displacement_method = "DISPLACEMENT"

    c = ts["constants"]
    for key, sock in (("ior", "IOR"), ("sheen_roughness", "Sheen Roughness"), ("metallic", "Metallic"),
                      ("sheen_weight", "Sheen Weight"), ("coat_weight", "Coat Weight")):
        if key in c and principled_input(bsdf, sock) is not None and not bsdf.inputs[sock].is_linked:
            bsdf.inputs[sock].default_value = float(c[key])
    if "sheen_tint" in c and principled_input(bsdf, "Sheen Tint") is not None:
        tint = c["sheen_tint"]
        tint = [float(tint)] * 3 if np.ndim(tint) == 0 else [float(x) for x in tint][:3]
        bsdf.inputs["Sheen Tint"].default_value = (*tint, 1.0)
    if "Diffuse Roughness" in bsdf.inputs:  # 5.0+: Lambert, as the fit's forward model
        bsdf.inputs["Diffuse Roughness"].default_value = float(c.get("diffuse_roughness", 0.0))

    mat["btf_textureset"] = str(ts["json"] or Path(bpy.path.abspath(str(textureset))))
    mat["btf_size_mm"] = list(ts["size_mm"])
    mat["btf_uv_span_m"] = [1.0, 1.0]
    return mat


# ---- node helpers ------------------------------------------------------------------------

_PACKED_LABEL = {"Ambient Occlusion": "AO", "Specular IOR Level": "Specular"}
#: the node group Blender's glTF exporter takes the occlusion from (io_scene_gltf2's
#: get_gltf_node_name(); its importer and the Shader Editor's Add > Output make the same)
GLTF_OUTPUT_GROUP = "glTF Material Output"
#: the factor on Specular IOR Level in a material for glTF export: the float32 after 1 (see _gltf_specular)
GLTF_SPECULAR_FACTOR = 1.0 + 2.0 ** -23


def _tex_node(nodes, links, mapping, img, label, name, location, frame):
    """An Image Texture node of ``img`` (Linear, Repeat) fed by the Mapping."""
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = img
    tex.label = label
    tex.name = name
    tex.interpolation = "Linear"
    tex.extension = "REPEAT"
    tex.location = location
    tex.parent = frame
    tex.hide = False
    links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    return tex


def _gltf_output_group():
    """The "glTF Material Output" node group, made as the glTF add-on makes it (inputs Occlusion and
    Thickness, no nodes inside: it renders nothing, the exporter reads what is linked to it)."""
    group = bpy.data.node_groups.get(GLTF_OUTPUT_GROUP)
    if group is not None and group.bl_idname == "ShaderNodeTree" and "Occlusion" in [
            i.name for i in group.interface.items_tree if getattr(i, "in_out", None) == "INPUT"]:
        return group
    group = bpy.data.node_groups.new(GLTF_OUTPUT_GROUP, "ShaderNodeTree")
    group.interface.new_socket("Occlusion", in_out="INPUT", socket_type="NodeSocketFloat")
    thickness = group.interface.new_socket("Thickness", in_out="INPUT", socket_type="NodeSocketFloat")
    thickness.default_value = 0.0
    group.nodes.new("NodeGroupOutput")
    group.nodes.new("NodeGroupInput").location = (-200, 0)
    return group


def _gltf_occlusion(nodes, links, ao, frame):
    """Link the AO channel to a glTF Material Output node: Blender's glTF exporter writes it as the
    material's occlusionTexture (the R channel of the ORM image it comes from), Cycles and EEVEE
    ignore it (as Node Wrangler leaves AO unconnected)."""
    node = nodes.new("ShaderNodeGroup")
    node.node_tree = _gltf_output_group()
    node.name = node.label = GLTF_OUTPUT_GROUP
    node.location = (700, -300)
    node.parent = frame
    links.new(ao, node.inputs["Occlusion"])
    return node


def _gltf_specular(nodes, links, tex, level, frame):
    """``level`` times :data:`GLTF_SPECULAR_FACTOR` (1 + 2^-23, a Math node): Blender renders the
    same (to 1e-7), and its glTF exporter, seeing a constant factor, writes KHR_materials_specular
    with specularTexture = the level and specularColorFactor 2 x that factor, so that glTF's F0 is
    0.04 x 2 x level at IOR 1.5, as Blender's (F0 x 2 x Specular IOR Level). A factor of exactly 1
    the exporter drops without doubling it (io_scene_gltf2 4.2 and 5.0, extensions/specular.py), and
    glTF would reflect half. A grey map goes through its Separate Color's Red: linked straight, the
    exporter takes the image's Alpha (1 in a grey PNG)."""
    y = tex.location.y if tex is not None else 0
    if tex is not None and level == tex.outputs["Color"]:
        sep = nodes.new("ShaderNodeSeparateColor")
        sep.mode = "RGB"
        sep.name = sep.label = "Specular: channels"
        sep.location = (-300, y)
        sep.parent = tex.parent
        links.new(level, sep.inputs["Color"])
        level = sep.outputs["Red"]
    mul = nodes.new("ShaderNodeMath")
    mul.operation = "MULTIPLY"
    mul.inputs[1].default_value = GLTF_SPECULAR_FACTOR
    mul.name = mul.label = "Specular IOR Level x 1 (for glTF export: specularColorFactor 2)"
    mul.location = (0, y)
    mul.parent = frame
    links.new(level, mul.inputs[0])
    return mul.outputs[0]


def _flip_green(nodes, links, colour, y, frame):
    """A DirectX normal map's colour (green = -y) as OpenGL's, for the Normal Map node: G -> 1 - G."""
    sep = nodes.new("ShaderNodeSeparateColor")
    sep.mode = "RGB"
    sep.name = sep.label = "Normal: DirectX channels"
    flip = nodes.new("ShaderNodeMath")
    flip.operation = "SUBTRACT"
    flip.inputs[0].default_value = 1.0
    flip.name = flip.label = "Normal: G = 1 - G (DirectX to OpenGL)"
    comb = nodes.new("ShaderNodeCombineColor")
    comb.mode = "RGB"
    comb.name = comb.label = "Normal: OpenGL"
    for i, n in enumerate((sep, flip, comb)):
        n.location = (-300 + 100 * i, y - 120)
        n.parent = frame
    links.new(colour, sep.inputs["Color"])
    links.new(sep.outputs["Red"], comb.inputs["Red"])
    links.new(sep.outputs["Green"], flip.inputs[1])
    links.new(flip.outputs[0], comb.inputs["Green"])
    links.new(sep.outputs["Blue"], comb.inputs["Blue"])
    return comb.outputs["Color"]


# ---- real-world size ---------------------------------------------------------------------

# The editable inputs of the Mapping's Scale (node names and labels), in the "Texture coordinates" frame.
SIZE_W, SIZE_H = "Texture width (mm)", "Texture height (mm)"
SPAN_U, SPAN_V = "UV span u (m)", "UV span v (m)"

#: how :func:`set_real_world_size` (the operator *Real-world Size*) sets the UV span
SPAN_MODES = (("METRIC", "Metric UVs", "UV units are metres of surface (span 1 x 1 m): Set Metric UVs, "
               "cylinder and box UVs"),
              ("OBJECT", "Object's 0-1 UVs", "One UV unit spans the active object: its surface over its UV "
               "area, per axis (a 2 x 1 m plane with 0-1 UVs: 2 x 1 m)"),
              ("SPAN", "Given Span", "One UV unit spans the metres of surface given"))


def mapping_scale(size_mm, uv_span_m=(1.0, 1.0)) -> tuple:
    """The Mapping's Scale the size inputs make (bpy-free): image repeats per UV unit,
    ``span * 1000 / size`` on each axis (``size_mm`` in mm, ``uv_span_m`` in metres of surface per UV
    unit), and 1 on z.

    >>> mapping_scale((400.0, 250.0), (2.0, 1.0))
    (5.0, 4.0, 1.0)
    """
    return (uv_span_m[0] * 1000.0 / size_mm[0], uv_span_m[1] * 1000.0 / size_mm[1], 1.0)


def _pair_or_none(value) -> tuple | None:
    """``value`` as two finite positive floats, or None (bpy-free)."""
    try:
        pair = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        return None
    return pair if len(pair) == 2 and all(math.isfinite(x) and x > 0 for x in pair) else None


def _positive_pair(value, what: str, unit: str) -> tuple:
    """``value`` as two finite positive floats, else a BTFValueError naming ``what`` (bpy-free)."""
    pair = _pair_or_none(value)
    if pair is None:
        raise _errors().BTFValueError(f"{what} {value!r}; expected two positive numbers in {unit}")
    return pair


def _add_size_inputs(tree, mapping, frame):
    """Value nodes for the texture's size (mm) and the UV span (m), combined into the Mapping's Scale
    as ``span * 1000 / size`` (one Math chain per axis, so the artist sees and edits each factor)."""
    nodes, links = tree.nodes, tree.links

    def node(kind, name, loc):
        n = nodes.new(kind)
        n.name = n.label = name
        n.location = loc
        n.parent = frame
        return n

    combine = node("ShaderNodeCombineXYZ", "Repeats per UV unit", (-1100, -280))
    combine.inputs["Z"].default_value = 1.0
    for axis, span_name, size_name, y in (("X", SPAN_U, SIZE_W, -160), ("Y", SPAN_V, SIZE_H, -400)):
        span = node("ShaderNodeValue", span_name, (-1700, y))
        size = node("ShaderNodeValue", size_name, (-1700, y - 110))
        # span * 1000 first, then / size: for span 1 that is 1000 / size in one rounding, the constant
        # Scale of materials built before these inputs existed
        mul = node("ShaderNodeMath", f"{axis}: span (m) x 1000", (-1500, y))
        mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = 1000.0
        div = node("ShaderNodeMath", f"{axis}: / size (mm)", (-1300, y))
        div.operation = "DIVIDE"
        links.new(span.outputs[0], mul.inputs[0])
        links.new(mul.outputs[0], div.inputs[0])
        links.new(size.outputs[0], div.inputs[1])
        links.new(div.outputs[0], combine.inputs[axis])
    links.new(combine.outputs[0], mapping.inputs["Scale"])


def _size_nodes(tree) -> dict | None:
    """The four size inputs by name, or None when the tree lacks any."""
    found = {name: tree.nodes.get(name) for name in (SIZE_W, SIZE_H, SPAN_U, SPAN_V)}
    ok = all(n is not None and n.bl_idname == "ShaderNodeValue" for n in found.values())
    return found if ok else None


def _write_size_inputs(tree, size_mm, uv_span_m):
    n = _size_nodes(tree)
    n[SIZE_W].outputs[0].default_value, n[SIZE_H].outputs[0].default_value = size_mm
    n[SPAN_U].outputs[0].default_value, n[SPAN_V].outputs[0].default_value = uv_span_m


def _btf_tree(material):
    """The node tree of a material of :func:`build_material`; raises for any other material."""
    E = _errors()
    tree = getattr(material, "node_tree", None)
    if tree is None or "btf_size_mm" not in material:
        raise E.BTFValueError(f"material {getattr(material, 'name', None)!r}: not built by the BTF add-on (no "
                              "btf_size_mm); expected a material of Build Material (build_material)")
    if _size_nodes(tree) is None:
        mappings = [n for n in tree.nodes if n.bl_idname == "ShaderNodeMapping"]
        if len(mappings) != 1 or mappings[0].inputs["Scale"].is_linked:
            raise E.BTFValueError(f"material {material.name!r}: {len(mappings)} Mapping nodes and no size inputs; "
                                  "expected the node setup of build_material (build it again)")
    return tree


def _upgrade(material, tree):
    """Give a material built before the size inputs existed (a constant Scale) its size inputs."""
    if _size_nodes(tree) is not None:
        return
    mapping = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeMapping")
    frame = tree.nodes.get("Texture coordinates")
    _add_size_inputs(tree, mapping, frame if frame is not None and frame.bl_idname == "NodeFrame" else None)
    _write_size_inputs(tree, tuple(material["btf_size_mm"]), (1.0, 1.0))


def real_world_size(material) -> dict | None:
    """What a material's size inputs hold: ``{"size_mm": (w, h), "uv_span_m": (u, v)}``, read from
    the nodes (what renders, edits in the Shader Editor included); None for a material without them."""
    tree = getattr(material, "node_tree", None)
    n = _size_nodes(tree) if tree is not None else None
    if n is None:
        return None
    value = lambda name: float(n[name].outputs[0].default_value)
    return {"size_mm": (value(SIZE_W), value(SIZE_H)), "uv_span_m": (value(SPAN_U), value(SPAN_V))}


def set_real_world_size(material, size_mm=None, uv_span_m=None, obj=None, uv_map: str | None = None) -> str:
    """Set the real-world size of a material of :func:`build_material` (the headless form of the
    operator *Real-world Size*): the texture repeat's ``size_mm`` (w, h) in mm and/or the UV span, how
    many metres of surface one UV unit covers on each axis. ``uv_span_m`` gives it; ``obj`` measures it
    on an object's unwrap (:func:`uv_span`; ``uv_map`` or the material's UV map, else the active one):
    for 0-1 UVs the object's size, for metric UVs 1 x 1. What is not given stays. Updates the
    material's ``btf_size_mm`` and ``btf_uv_span_m``; returns a line saying what was done."""
    E = _errors()
    tree = _btf_tree(material)
    if obj is not None and uv_span_m is not None:
        raise E.BTFValueError(f"material {material.name!r}: a UV span and an object to measure it on; "
                              "expected one of them")
    size = None if size_mm is None else _positive_pair(size_mm, "size_mm", "mm")
    span = None if uv_span_m is None else _positive_pair(uv_span_m, "uv_span_m", "metres")
    if obj is not None:
        uv_node = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeUVMap"), None)
        span = uv_span(obj, uv_map or (uv_node.uv_map if uv_node is not None else "") or None)
    _upgrade(material, tree)  # only once every argument has passed: an error changes nothing
    now = real_world_size(material)
    size, span = size or now["size_mm"], span or now["uv_span_m"]
    _write_size_inputs(tree, size, span)
    material["btf_size_mm"] = list(size)
    material["btf_uv_span_m"] = list(span)
    return (f"{material.name}: texture {size[0]:g} x {size[1]:g} mm, one UV unit spans {span[0]:.4g} x "
            f"{span[1]:.4g} m of surface")


# ---- metric UVs --------------------------------------------------------------------------

def _uv_layer(mesh, uv_map):
    if uv_map is None:
        layer = mesh.uv_layers.active or mesh.uv_layers.new(name="UVMap")
    else:
        layer = mesh.uv_layers.get(uv_map) or mesh.uv_layers.new(name=uv_map)
    return layer


def uv_unwrap_cylinder(obj, *, uv_map: str | None = "UVMap", texture_scale: float = 1.0):
    """Metric UVs of a cylinder round the object's local z axis, the reference renderer's mapping:
    ``u = r phi`` (``phi = atan2(y, x)`` in [0, 2 pi), counter-clockwise seen from above, so the
    seam is at +x) and ``v = z - z_top`` (metres; the top edge at v = 0), both divided by
    ``texture_scale`` (surface mm per texture mm). ``r`` is each vertex's distance from the axis.
    Faces across the seam are unwrapped continuously. Returns the UV layer."""
    E = _errors()
    me = obj.data
    if not hasattr(me, "loops") or len(me.polygons) == 0:
        raise E.BTFValueError(f"object {obj.name!r}: not a mesh with faces; expected a cylinder mesh")
    if not (texture_scale > 0 and math.isfinite(texture_scale)):
        raise E.BTFValueError(f"texture_scale {texture_scale!r}: expected a positive number")
    n_loops = len(me.loops)
    co = np.empty(len(me.vertices) * 3, np.float64)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    lv = np.empty(n_loops, np.int64)
    me.loops.foreach_get("vertex_index", lv)
    start = np.empty(len(me.polygons), np.int64)
    total = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    p = co[lv]
    phi = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * math.pi)
    r = np.hypot(p[:, 0], p[:, 1])
    # A face across the seam has corners near 0 and near 2 pi: lift the small ones by 2 pi.
    order = np.argsort(start)  # a face's loops are contiguous: [loop_start, loop_start + loop_total)
    face_of_loop = np.repeat(order, total[order])
    s_sorted = start[order]
    across = np.empty(len(order), bool)
    across[order] = (np.maximum.reduceat(phi, s_sorted) - np.minimum.reduceat(phi, s_sorted)) > math.pi
    phi = phi + 2 * math.pi * (across[face_of_loop] & (phi < math.pi))
    z_top = co[:, 2].max()
    uv = np.stack([r * phi, p[:, 2] - z_top], axis=1) / float(texture_scale)
    layer = _uv_layer(me, uv_map)
    layer.data.foreach_set("uv", uv.astype(np.float32).ravel())
    me.uv_layers.active = layer
    me.update()
    return layer


def _uv_triangles(obj, uv_map):
    """An object's triangles on its surface, world coordinates in metres (t, 3, 3), and in its UV map
    (t, 3, 2), with the UV layer and its UVs per loop (n, 2). Raises for a non-mesh or no UV map."""
    E = _errors()
    me = getattr(obj, "data", None)
    if not hasattr(me, "uv_layers") or len(me.polygons) == 0:
        raise E.BTFValueError(f"object {getattr(obj, 'name', None)!r}: not a mesh with faces; expected a mesh object")
    layer = me.uv_layers.get(uv_map) if uv_map else me.uv_layers.active
    if layer is None:
        raise E.BTFValueError(f"object {obj.name!r}: no UV map {uv_map!r}; unwrap it first (or use "
                              "uv_unwrap_cylinder)" if uv_map else f"object {obj.name!r}: no UV map; unwrap it first")
    me.calc_loop_triangles()
    n_t = len(me.loop_triangles)
    tv = np.empty(n_t * 3, np.int64)
    tl = np.empty(n_t * 3, np.int64)
    me.loop_triangles.foreach_get("vertices", tv)
    me.loop_triangles.foreach_get("loops", tl)
    co = np.empty(len(me.vertices) * 3, np.float64)
    me.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world)
    co = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    uv = np.empty(len(me.loops) * 2, np.float64)
    layer.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    return layer, uv, co[tv].reshape(-1, 3, 3), uv[tl].reshape(-1, 3, 2)


def _triangle_areas(P, Q):
    """Per triangle: surface area (m^2) of ``P`` (t, 3, 3) and UV area of ``Q`` (t, 3, 2) (bpy-free)."""
    a3 = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    d1, d2 = Q[:, 1] - Q[:, 0], Q[:, 2] - Q[:, 0]
    return a3, 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def _area_ratio(obj, P, Q) -> float:
    """Surface area over UV area (m^2 per UV unit^2); raises when either is zero (no real unwrap)."""
    a3, a2 = (a.sum() for a in _triangle_areas(P, Q))
    if not (a2 > 0 and a3 > 0):
        raise _errors().BTFValueError(f"object {obj.name!r}: UV area {a2:g} and surface area {a3:g} m^2; expected "
                                      "both positive (unwrap the mesh first)")
    return float(a3 / a2)


def ensure_metric_uvs(obj, uv_map: str | None = None) -> float:
    """Rescale an object's existing UVs to metres of surface (uniformly: the square root of world
    surface area over UV area) and move the top left of their bounds to the origin; returns the
    scale applied. Assumes a roughly area-preserving unwrap (as Blender's unwrappers make)."""
    layer, uv, P, Q = _uv_triangles(obj, uv_map)
    s = math.sqrt(_area_ratio(obj, P, Q))
    uv = uv * s
    uv -= [uv[:, 0].min(), uv[:, 1].max()]
    layer.data.foreach_set("uv", uv.astype(np.float32).ravel())
    obj.data.update()
    return s


def span_of_triangles(P, Q, area_ratio: float) -> tuple:
    """Metres of surface one UV unit spans along u and along v (bpy-free), for triangles ``P`` (t, 3, 3)
    in metres and their UVs ``Q`` (t, 3, 2): the product is ``area_ratio`` (surface over UV area, as
    :func:`ensure_metric_uvs` uses), the ratio the surface-weighted mean stretch of u over v (the
    lengths of the unwrap's Jacobian columns), so a 2 x 1 m rectangle with 0-1 UVs spans (2, 1).

    >>> P = np.array([[[0, 0, 0], [2, 0, 0], [2, 1, 0]], [[0, 0, 0], [2, 1, 0], [0, 1, 0]]], float)
    >>> Q = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    >>> [round(x, 9) for x in span_of_triangles(P, Q, 2.0)]
    [2.0, 1.0]
    """
    a3, a2 = _triangle_areas(P, Q)
    ok = a2 > 1e-12 * a2.max()  # triangles collapsed in UV have no stretch to measure
    dP = np.stack([P[ok, 1] - P[ok, 0], P[ok, 2] - P[ok, 0]], axis=2)  # (t, 3, 2)
    dQ = np.stack([Q[ok, 1] - Q[ok, 0], Q[ok, 2] - Q[ok, 0]], axis=2)  # (t, 2, 2)
    J = dP @ np.linalg.inv(dQ)  # d(surface) / d(u, v): metres per UV unit along each UV axis
    stretch = np.linalg.norm(J, axis=1)  # (t, 2)
    aspect = float((a3[ok] @ stretch[:, 0]) / (a3[ok] @ stretch[:, 1]))
    return math.sqrt(area_ratio * aspect), math.sqrt(area_ratio / aspect)


def uv_span(obj, uv_map: str | None = None) -> tuple:
    """Metres of surface one unit of ``obj``'s UVs spans along u and v (:func:`span_of_triangles`):
    an object's size for 0-1 UVs, (1, 1) for metric UVs. World scale counts."""
    _, _, P, Q = _uv_triangles(obj, uv_map)
    span = span_of_triangles(P, Q, _area_ratio(obj, P, Q))
    if not all(math.isfinite(x) and x > 0 for x in span):  # the unwrapped faces have no area on the surface
        raise _errors().BTFValueError(f"object {obj.name!r}: UV span {span}; expected a positive span (unwrap the "
                                      "mesh's visible faces)")
    return span


def box_uvs(points, normals) -> np.ndarray:
    """Metric UVs of a box projection (bpy-free): each point (n, 3) in metres onto the world axis
    plane its face's normal (n, 3) is nearest to, seen from outside (not mirrored: u x v is the
    normal's side), v up the world z on the side faces. Returns (n, 2) UVs in metres.

    >>> box_uvs(np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 0.0, 1.0]])).tolist()
    [[1.0, 2.0]]
    """
    p, n = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    axis = np.argmax(np.abs(n), axis=1)
    sign = np.where(n[np.arange(len(n)), axis] >= 0, 1.0, -1.0)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    u = np.select([axis == 0, axis == 1], [sign * y, -sign * x], x)
    v = np.select([axis == 2], [sign * y], z)
    return np.stack([u, v], axis=1)


def uv_box_metric(obj, uv_map: str | None = None):
    """Metric UVs of a box projection in world axes (:func:`box_uvs`): faces of one orientation
    continue each other across the object, and across objects. Returns the UV layer."""
    E = _errors()
    me = obj.data
    if not hasattr(me, "loops") or len(me.polygons) == 0:
        raise E.BTFValueError(f"object {obj.name!r}: not a mesh with faces")
    co = np.empty(len(me.vertices) * 3, np.float64)
    me.vertices.foreach_get("co", co)
    lv = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", lv)
    start = np.empty(len(me.polygons), np.int64)
    total = np.empty(len(me.polygons), np.int64)
    normal = np.empty(len(me.polygons) * 3, np.float64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    me.polygons.foreach_get("normal", normal)
    M = np.array(obj.matrix_world)
    world = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    nw = normal.reshape(-1, 3) @ np.linalg.inv(M[:3, :3])  # normals: the inverse transpose
    face = np.empty(len(me.loops), np.int64)
    for f, (a, b) in enumerate(zip(start, total)):
        face[a:a + b] = f
    uv = box_uvs(world[lv], nw[face])
    layer = _uv_layer(me, uv_map)
    layer.data.foreach_set("uv", uv.astype(np.float32).ravel())
    me.uv_layers.active = layer
    me.update()
    return layer


#: the ways :func:`set_metric_uvs` (the operator *Set Metric UVs*) gives an object metric UVs
UV_MODES = (("KEEP", "Keep Unwrap", "Keep the object's own unwrap and rescale it to metres of surface"),
            ("BOX", "Box", "Project each face onto the world axis plane it faces most, in metres"),
            ("CYLINDER", "Cylinder", "Unwrap round the object's local z axis, in metres"))


def set_metric_uvs(obj, mode: str = "KEEP", uv_map: str | None = None) -> str:
    """Give ``obj`` the metric UVs the material expects (module notes): ``mode`` one of
    :data:`UV_MODES`. Returns a line saying what was done (the headless form of the operator)."""
    E = _errors()
    if obj is None or obj.type != "MESH":
        raise E.BTFValueError(f"object {getattr(obj, 'name', None)!r}: expected a mesh object")
    if mode == "KEEP":
        s = ensure_metric_uvs(obj, uv_map)
        return f"{obj.name}: its unwrap scaled by {s:.4g} to metres of surface"
    if mode == "BOX":
        uv_box_metric(obj, uv_map)
        return f"{obj.name}: box-projected UVs in metres"
    if mode == "CYLINDER":
        uv_unwrap_cylinder(obj, uv_map=uv_map or "UVMap")
        return f"{obj.name}: cylinder UVs in metres round its z axis"
    raise E.BTFValueError(f"UV mode {mode!r}; expected one of {', '.join(m for m, _, _ in UV_MODES)}")
