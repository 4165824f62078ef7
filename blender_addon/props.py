"""The panel's inputs, parameters and step results, stored on the scene (``scene.btf``).

Everything is a plain property (paths as strings, numbers, JSON text for results), so it is saved with
the .blend, survives undo, and no Python object keeps a reference to Blender data between timer ticks.
Defaults are the paper's parameters; the add-on preferences can override them for new scenes.
"""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ._core import core

params = core("params")
#: the panel's parameters, each declared once in btf_core.params (key -> Param)
EXTRAPOLATE = params.by_key(params.ExtrapolationParams)
PREPARE = params.by_key(params.PrepareOptions)
FIT = params.by_key(params.FitOptions)
TEXTURES = params.by_key(params.TextureSetOptions)
CAPTURE = params.by_key(params.CaptureOptions)
CLUSTER = params.by_key(params.ClusterOptions)


def declared(p, **overrides):
    """The bpy property of a declared parameter: its label, help, default (``ui_default`` for a None
    default), bounds and choices."""
    default = p.ui_default if p.default is None else p.default
    kw = {"name": p.label, "description": p.help[:1].upper() + p.help[1:], "default": default}
    if p.choices:
        return EnumProperty(items=[tuple(c) for c in p.choices], **{**kw, **overrides})
    if p.kind is bool:
        return BoolProperty(**{**kw, **overrides})
    if p.kind is str:  # an optional text: empty for None
        return StringProperty(**{**kw, "default": default or "", **overrides})
    if p.minimum is not None:
        kw["min"] = min(p.minimum, default) if default is not None else p.minimum
    if p.maximum is not None:
        kw["max"] = p.maximum
    if p.soft_maximum is not None:
        kw["soft_max"] = p.soft_maximum
    kind = IntProperty if p.kind is int else FloatProperty
    return kind(**{**kw, **overrides})


def values(settings, table, keys) -> dict:
    """``{field: value}`` of the declared parameters ``keys`` of ``table`` (``EXTRAPOLATE``, ...) as the
    core takes them: a property holding its None stand-in below the declared minimum (a blend of 0)
    gives None, and so does an empty optional text."""
    out = {}
    for key in keys:
        p = table[key]
        v = getattr(settings, key)
        if p.default is None and p.minimum is not None and p.ui_default is not None and v < p.minimum:
            v = None
        elif p.default is None and p.kind is str and not v.strip():
            v = None
        out[p.field] = v
    return out


SCAN_SOURCES = [
    ("FOLDER", "Folder", "One folder with the four scans (and the ColorChecker): a btf capture folder, "
                         "btf synth names, or names ending in 0, 90, 180, 270"),
    ("FILES", "Files", "Four scan files, one per turn of the sample"),
]
#: the matching parameters that the add-on preferences give defaults for
PARAMETERS = ("ws", "wc", "R", "theta", "descriptor")
EXAMPLE_MATERIALS = [
    ("leather", "Leather", "Synthetic leather"),
    ("wallpaper", "Wallpaper", "Synthetic embossed wallpaper"),
    ("wood", "Wood", "Synthetic finished wood"),
    ("cloth", "Cloth", "Synthetic woven cloth"),
    ("fibre", "Fibre", "Synthetic chaotic fibre cloth"),
]


class BTFSettings(bpy.types.PropertyGroup):
    # ---- inputs
    btf_path: StringProperty(name="Sample BTF", subtype="FILE_PATH",
                             description="The measured sample: a Bonn .btf file (DFMF or FMF) or a native .btfn")
    scan_source: EnumProperty(name="Scans", items=SCAN_SOURCES, default="FOLDER",
                              description="Give the four scans as one folder or as four files")
    scans_dir: StringProperty(name="Scan folder", subtype="DIR_PATH",
                              description="Folder with the four scans (0, 90, 180, 270 degrees) and the ColorChecker")
    scan_0: StringProperty(name="0°", subtype="FILE_PATH", description="Scan of the sample as placed first")
    scan_90: StringProperty(name="90°", subtype="FILE_PATH", description="Scan after turning it 90° clockwise")
    scan_180: StringProperty(name="180°", subtype="FILE_PATH", description="Scan after turning it 180°")
    scan_270: StringProperty(name="270°", subtype="FILE_PATH", description="Scan after turning it 270°")
    colorchecker: StringProperty(name="ColorChecker", subtype="FILE_PATH",
                                 description="Scan of the six grey ColorChecker patches in a row, for the colour "
                                             "fit of eq. 2 (optional: found in the scan folder when empty)")
    output_dir: StringProperty(name="Output folder", subtype="DIR_PATH",
                               description="Where the prepared scans, the extrapolated BTF and the textures go "
                                           "(empty: a folder in the add-on's cache)")
    # ---- parameters
    auto: BoolProperty(name="Automatic parameters", default=True,
                       description="Find the sample in the scans, calibrate the scanner to the BTF on that overlap "
                                   "and choose w_s, w_c, R and the descriptor by held-out retrieval (btf "
                                   "extrapolate --auto). The values below are used where the sample is not found")
    blend: declared(EXTRAPOLATE["blend"])
    ws: declared(EXTRAPOLATE["ws"])
    wc: declared(EXTRAPOLATE["wc"])
    R: declared(EXTRAPOLATE["R"])
    theta: declared(EXTRAPOLATE["theta"])
    descriptor: declared(EXTRAPOLATE["descriptor"])
    tileable: declared(EXTRAPOLATE["tileable"])
    tile_overlap: declared(EXTRAPOLATE["tile_overlap"])
    lamp_azimuth: declared(PREPARE["lamp_azimuth"])
    lamp_angle: declared(PREPARE["lamp_angle"])
    nonrigid: declared(PREPARE["nonrigid"])
    flow_spacing: declared(PREPARE["flow_spacing"])
    max_residual: declared(PREPARE["max_residual"])
    region: declared(PREPARE["region"])
    sheen: declared(FIT["sheen"])
    preset: declared(TEXTURES["preset"])
    power_of_two: declared(TEXTURES["power_of_two"])
    # where Extrapolate and Build library run: here, a running Dask cluster, or N local workers
    scheduler: declared(CLUSTER["scheduler"])
    workers: declared(CLUSTER["workers"])
    fit_quality: EnumProperty(name="Fit", default="FULL", items=[
        ("PREVIEW", "Preview", "A quick fit of the texture set: fewer light and view pairs and iterations"),
        ("FULL", "Full", "The full fit of the texture set (btf fit's defaults)"),
    ], description="How thoroughly Build material fits the texture set to the BTF")
    example_material: EnumProperty(name="Example", items=EXAMPLE_MATERIALS, default="leather",
                                   description="Material of the built-in synthetic capture")
    # ---- scanner capture
    capture_device: StringProperty(name="Scanner", description="SANE device name (Find Scanners lists them, "
                                                               "e.g. epkowa:interpreter:001:005)")
    # no update callback here: a Python update function makes the bpy 4.2.0 module crash at exit (measured);
    # the Refresh button next to the field re-reads the folder instead
    capture_dir: StringProperty(name="Capture folder", subtype="DIR_PATH",
                                description="Where the four scans and the ColorChecker are written (a capture "
                                            "folder that Prepare scans accepts directly; an unfinished capture "
                                            "resumes)")
    capture_dpi: declared(CAPTURE["dpi"], subtype="NONE")  # the same declaration as btf capture --dpi
    capture_area: bpy.props.FloatVectorProperty(
        name="Scan area", size=4, default=(0.0, 0.0, 0.0, 0.0), min=0.0, soft_max=300.0, subtype="NONE",
        description="Left, top, width and height of the scanned area on the glass in mm (width 0: the whole "
                    "bed). A smaller area gives smaller files and faster scans")
    scanners: StringProperty(name="Scanners", default="", options={"HIDDEN"},
                             description="JSON: the last scanner report")
    capture_state: StringProperty(name="Capture state", default="[]", options={"HIDDEN"},
                                  description="JSON: the capture's steps and which are captured")
    # ---- asset library
    library_catalog: StringProperty(name="Catalog", subtype="FILE_PATH",
                                    description="CATALOG.toml listing the materials of the library (see "
                                                "docs/library.md)")
    library_dir: StringProperty(name="Library folder", subtype="DIR_PATH",
                                description="Where the library's .blend files, images and catalogs go")
    library_pack: BoolProperty(name="Pack images", default=False,
                               description="Pack the images into the .blend files instead of relative paths")
    library_register: BoolProperty(name="Register in Preferences", default=False,
                                   description="Add the folder to Blender's asset libraries (File Paths)")
    # ---- results (set by the operators on the main thread at the end of each step)
    prepared_dir: StringProperty(name="Prepared scans", subtype="DIR_PATH", options={"HIDDEN"})
    extrapolated_path: StringProperty(name="Extrapolated BTF", subtype="FILE_PATH", options={"HIDDEN"})
    textureset_path: StringProperty(name="Texture set", subtype="FILE_PATH", options={"HIDDEN"})
    material_name: StringProperty(name="Material", options={"HIDDEN"})
    object_name: StringProperty(name="Test object", options={"HIDDEN"})
    render_path: StringProperty(name="Preview", subtype="FILE_PATH", options={"HIDDEN"})
    results: StringProperty(name="Results", default="{}", options={"HIDDEN"},
                            description="JSON: step name -> what it wrote and measured")


classes = (BTFSettings,)


_register, _unregister = bpy.utils.register_classes_factory(classes)


def register():
    _register()
    bpy.types.Scene.btf = bpy.props.PointerProperty(type=BTFSettings)


def unregister():
    del bpy.types.Scene.btf
    _unregister()
