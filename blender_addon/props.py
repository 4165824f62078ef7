"""The panel's inputs, parameters and step results, stored on the scene (``scene.btf``).

Everything is a plain property (paths as strings, numbers, JSON text for results), so it is saved with
the .blend, survives undo, and no Python object keeps a reference to Blender data between timer ticks.
Defaults are the paper's parameters; the add-on preferences can override them for new scenes.
"""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

DESCRIPTORS = [
    ("difference", "L* differences", "The paper's surface descriptors: differences of CIELAB L* between "
                                     "opposite scans (eq. 6-10)"),
    ("normals", "Photometric normals", "Least-squares photometric stereo with the four lamp directions"),
]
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
    blend: IntProperty(name="Blend", default=0, min=0, max=16,
                       description="Combine the coefficients of the K nearest sample texels instead of copying one "
                                   "(0: copy, as the paper; 4 is a good start). The output then stores "
                                   "eigentextures for every texel")
    ws: FloatProperty(name="w_s", default=1.0, min=0.0, soft_max=20.0,
                      description="Weight of the surface descriptors in the constraint vectors (paper: 1)")
    wc: FloatProperty(name="w_c", default=10.0, min=0.0, soft_max=50.0,
                      description="Weight of the colours under the four lights in the constraint vectors (paper: 10)")
    R: IntProperty(name="R", default=1, min=0, max=4,
                   description="Neighbourhood radius: constraint vectors over (2R+1)² texels; 0 is fastest, "
                               "1 removes most noise")
    theta: FloatProperty(name="θ", default=22.0, min=0.0, max=80.0, subtype="NONE",
                         description="Zenith angle (degrees) of the BTF lights that stand in for the scanner lamp")
    descriptor: EnumProperty(name="Descriptor", items=DESCRIPTORS, default="difference",
                             description="Surface descriptor used in the matching")
    lamp_azimuth: FloatProperty(name="Lamp azimuth", default=90.0, min=-360.0, max=360.0,
                                description="Azimuth of the scanner lamp in the first scan (degrees; x right, "
                                            "y up; 90 = the lamp is at the top of the image)")
    lamp_angle: FloatProperty(name="Lamp angle", default=30.0, min=0.0, max=80.0,
                              description="Angle of the scanner lamp from the glass normal (degrees)")
    nonrigid: BoolProperty(name="Non-rigid", default=False,
                           description="Also fit a smooth non-rigid residual in the registration (cloth, leather)")
    flow_spacing: FloatProperty(name="Flow spacing", default=4.5, min=0.5, soft_max=20.0,
                                description="Node spacing of the non-rigid flow on the sample (mm): smaller follows "
                                            "tighter deformation, larger is steadier (btf prepare --flow-spacing)")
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
    capture_dpi: IntProperty(name="Resolution", default=1200, min=50, max=4800, subtype="NONE",
                             description="Scan resolution in dots per inch (the method: 1200)")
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
