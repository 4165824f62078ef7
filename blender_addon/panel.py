"""The sidebar panel (3D viewport, tab "BTF"). It draws; it never computes.

Everything shown comes from ``scene.btf`` (inputs, parameters, results stored as JSON by the operators)
and from the job registry (progress of a running step). The parsed results are cached by their JSON text
(:class:`PanelData`), so a redraw parses nothing unless a step has finished since.
"""

import json

import bpy

from . import jobs, steps
from . import material as material_mod
from .props import PARAMETERS

STEP_ORDER = ("prepare", "extrapolate", "material", "scene", "render")


class PanelData:
    """What the panels show, parsed from the JSON the operators store in ``scene.btf``; each text is
    parsed again only when it has changed (Bonsai's data-class pattern), so a redraw computes nothing."""
    _cache = {}

    @classmethod
    def _parsed(cls, key, text, default):
        if cls._cache.get(key, (None,))[0] != text:
            try:
                cls._cache[key] = (text, json.loads(text) if text else default)
            except ValueError:
                cls._cache[key] = (text, default)
        return cls._cache[key][1]

    @classmethod
    def load(cls, settings) -> dict:
        """The step results: step name -> lines, figures, seconds."""
        return cls._parsed("results", settings.results, {})

    @classmethod
    def capture_state(cls, settings) -> list:
        state = cls._parsed("capture", settings.capture_state, [])
        if not state:  # nothing scanned yet: the sequence itself
            from ._core import core
            state = [{"name": st.name, "title": st.title, "instruction": st.instruction, "captured": False}
                     for st in core("capture.session").STEPS]
        return state

    @classmethod
    def scanners(cls, settings) -> dict:
        return cls._parsed("scanners", settings.scanners, {})


def _size(n) -> str:
    from ._core import core
    return core("workflow").human_size(int(n))


class SidebarPanel:
    """Where every panel of the add-on lives: the 3D viewport's sidebar, tab BTF."""
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF"


class BTF_PT_main(SidebarPanel, bpy.types.Panel):
    bl_idname = "BTF_PT_main"
    bl_label = "BTF Extrapolation"

    def draw(self, context):
        layout = self.layout
        s = context.scene.btf
        running = jobs.running()
        for job in running:
            box = layout.box()
            box.progress(factor=job.fraction, type="BAR", text=job.message)
            box.operator("btf.cancel", text="Cancel", icon="CANCEL").step = job.name
        if not running:
            layout.operator("btf.make_example", icon="FILE_NEW")
            layout.prop(s, "example_material")


class BTF_PT_inputs(SidebarPanel, bpy.types.Panel):
    bl_idname = "BTF_PT_inputs"
    bl_label = "Inputs"
    bl_parent_id = "BTF_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s = context.scene.btf
        layout.prop(s, "btf_path")
        layout.prop(s, "scan_source", expand=True)
        if s.scan_source == "FOLDER":
            layout.prop(s, "scans_dir")
        else:
            col = layout.column(align=True)
            for a in (0, 90, 180, 270):
                col.prop(s, f"scan_{a}")
        layout.prop(s, "colorchecker")
        layout.prop(s, "output_dir")


class BTF_PT_parameters(SidebarPanel, bpy.types.Panel):
    bl_idname = "BTF_PT_parameters"
    bl_label = "Parameters"
    bl_parent_id = "BTF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s = context.scene.btf
        layout.prop(s, "auto")
        layout.prop(s, "blend")
        col = layout.column(align=True)
        col.prop(s, "tileable")
        row = col.row()
        row.active = s.tileable
        row.prop(s, "tile_overlap")
        col = layout.column(align=True)
        col.active = not s.auto  # only the fallback when the parameters are chosen automatically
        for name in PARAMETERS:
            col.prop(s, name)
        col = layout.column(align=True)
        for name in ("lamp_azimuth", "lamp_angle", "nonrigid"):
            col.prop(s, name)
        row = col.row()
        row.active = s.nonrigid
        row.prop(s, "flow_spacing")
        # the ways forward when a registration is refused (its message names them)
        col.prop(s, "max_residual")
        col.prop(s, "region")
        col = layout.column(align=True)
        col.prop(s, "fit_quality")
        col.prop(s, "sheen")
        col.prop(s, "preset")
        col.prop(s, "power_of_two")
        if s.preset == "blender":  # Build Material sets this; Node Wrangler's own setup keeps the node's defaults
            box = col.box().column(align=True)
            box.label(text="Heights are mm, mean zero: with Node", icon="INFO")
            box.label(text="Wrangler, set Displacement Midlevel 0, Scale 0.001")
        col = layout.column(align=True)  # where Extrapolate and Build library run
        col.prop(s, "scheduler")
        row = col.row()
        row.active = not s.scheduler.strip()
        row.prop(s, "workers")
        layout.operator("btf.use_default_parameters", icon="LOOP_BACK")


class BTF_PT_steps(SidebarPanel, bpy.types.Panel):
    bl_idname = "BTF_PT_steps"
    bl_label = "Steps"
    bl_parent_id = "BTF_PT_main"

    def draw(self, context):
        layout = self.layout
        s = context.scene.btf
        results = PanelData.load(s)
        for name in STEP_ORDER:
            step = steps.STEPS[name]
            col = layout.column(align=True)
            ok, why = step.ready(s)
            row = col.row()
            row.enabled = ok  # the operator's poll says the same; this greys the button and its result
            row.operator(step.operator, text=step.label)
            r = results.get(name)
            if not ok and why:
                col.label(text=why, icon="INFO")
            elif r:
                box = col.box()
                for line in r.get("lines", [])[:6]:
                    box.label(text=line)
                extra = [f"{r.get('seconds', 0):.1f} s"]
                size = r.get("figures", {}).get("output_bytes")
                if size:
                    extra.append(_size(size))
                box.label(text=", ".join(extra), icon="TIME")


class BTF_PT_capture(SidebarPanel, bpy.types.Panel):
    """The guided scanner capture: one button per scan, each scan's thumbnail as it arrives."""
    bl_idname = "BTF_PT_capture"
    bl_label = "Scanner Capture"
    bl_parent_id = "BTF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        s = context.scene.btf
        row = layout.row(align=True)
        row.prop(s, "capture_device", text="")
        row.operator("btf.find_scanners", text="", icon="VIEWZOOM")
        report = PanelData.scanners(s)
        for line in report.get("lines", [])[:4]:
            layout.label(text=line)
        row = layout.row(align=True)
        row.prop(s, "capture_dir")
        row.operator("btf.capture_refresh", text="", icon="FILE_REFRESH")
        layout.prop(s, "capture_dpi")
        layout.prop(s, "capture_area")
        ok, why = steps.STEPS["capture"].ready(s)
        if not ok:
            layout.label(text=why, icon="INFO")
        nxt = next((st for st in PanelData.capture_state(s) if not st["captured"]), None)
        for st in PanelData.capture_state(s):
            box = layout.box()
            row = box.row()
            row.enabled = ok
            op = row.operator("btf.capture_scan", text=("Scan again: " if st["captured"] else "Scan: ") + st["title"],
                              icon="CHECKMARK" if st["captured"] else "BLANK1", depress=st is nxt)
            op.scan = st["name"]
            if st is nxt:
                for line in _wrap(st["instruction"], 60):
                    box.label(text=line)
            img = bpy.data.images.get(f"BTF capture {st['name']}")
            if img is not None and img.preview is not None:
                box.template_icon(icon_value=img.preview.icon_id, scale=5.0)


class BTF_PT_library(SidebarPanel, bpy.types.Panel):
    """Batch processing of a catalog of materials into an asset library."""
    bl_idname = "BTF_PT_library"
    bl_label = "Asset Library"
    bl_parent_id = "BTF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        s = context.scene.btf
        for name in ("library_catalog", "library_dir", "library_pack", "library_register"):
            layout.prop(s, name)
        ok, why = steps.STEPS["library"].ready(s)
        row = layout.row()
        row.enabled = ok
        row.operator("btf.build_library", icon="ASSET_MANAGER")
        r = PanelData.load(s).get("library")
        if not ok:
            layout.label(text=why, icon="INFO")
        elif r:
            box = layout.box()
            for line in r.get("lines", [])[:8]:
                box.label(text=line)
            box.label(text=f"{r.get('seconds', 0):.1f} s", icon="TIME")


def _wrap(text: str, width: int) -> list:
    import textwrap
    return textwrap.wrap(text, width)


def _draw_metric_uvs(layout, context):
    """The three ways to give the active object metric UVs (shared by both sidebars)."""
    ob = context.active_object
    col = layout.column(align=True)
    col.label(text=f"Active: {ob.name}" if ob is not None else "No active object", icon="OBJECT_DATA")
    for mode, label, _ in material_mod.UV_MODES:
        col.operator("btf.set_metric_uvs", text=f"Set Metric UVs: {label}").mode = mode


def _draw_real_world_size(layout, context):
    """The active object's BTF material: its size inputs as they are, and the ways to set them (shared
    by both sidebars)."""
    ob = context.active_object
    mat = ob.active_material if ob is not None else None
    now = material_mod.real_world_size(mat) if mat is not None else None  # reads four nodes by name
    col = layout.column(align=True)
    if now is None:
        col.label(text="No BTF material on the active object", icon="INFO")
    else:
        (w, h), (u, v) = now["size_mm"], now["uv_span_m"]
        col.label(text=f"{mat.name}: {w:g} x {h:g} mm", icon="MATERIAL")
        col.label(text=f"One UV unit: {u:.4g} x {v:.4g} m of surface")
    for mode, label, _ in material_mod.SPAN_MODES:
        col.operator("btf.real_world_size", text=f"Real-world Size: {label}").mode = mode


def _draw_object(layout, context):
    _draw_metric_uvs(layout, context)
    layout.separator()
    _draw_real_world_size(layout, context)


class BTF_PT_object(SidebarPanel, bpy.types.Panel):
    """The BTF material on any object: the UVs it expects (metres of surface) and its real-world size."""
    bl_idname = "BTF_PT_object"
    bl_label = "Object"
    bl_parent_id = "BTF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        _draw_object(self.layout, context)


class BTF_PT_node_editor(bpy.types.Panel):
    """The same, in the Shader Editor's sidebar, where the material is edited."""
    bl_idname = "BTF_PT_node_editor"
    bl_label = "BTF Material"
    bl_space_type = "NODE_EDITOR"
    bl_region_type = "UI"
    bl_category = "BTF"

    @classmethod
    def poll(cls, context):
        return getattr(context.space_data, "tree_type", "") == "ShaderNodeTree"

    def draw(self, context):
        _draw_object(self.layout, context)


classes = (BTF_PT_main, BTF_PT_inputs, BTF_PT_parameters, BTF_PT_steps, BTF_PT_capture, BTF_PT_library,
           BTF_PT_object, BTF_PT_node_editor)


register, unregister = bpy.utils.register_classes_factory(classes)
