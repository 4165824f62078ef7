"""The sidebar panel (3D viewport, tab "BTF"). It draws; it never computes.

Everything shown comes from ``scene.btf`` (inputs, parameters, results stored as JSON by the operators)
and from the job registry (progress of a running step). The parsed results are cached by their JSON text
(:class:`PanelData`), so a redraw parses nothing unless a step has finished since.
"""

import bpy

from . import jobs, steps

STEP_ORDER = ("prepare", "extrapolate", "material", "scene", "render")


class PanelData:
    """Parsed step results, reloaded only when the stored JSON changes (Bonsai's data-class pattern)."""
    _text = None
    results = {}

    @classmethod
    def load(cls, settings) -> dict:
        if settings.results != cls._text:
            cls._text = settings.results
            cls.results = steps.results(settings)
        return cls.results


def _size(n) -> str:
    from ._core import core
    return core("workflow").human_size(int(n))


class BTF_PT_main(bpy.types.Panel):
    bl_idname = "BTF_PT_main"
    bl_label = "BTF Extrapolation"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF"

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


class BTF_PT_inputs(bpy.types.Panel):
    bl_idname = "BTF_PT_inputs"
    bl_label = "Inputs"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF"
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


class BTF_PT_parameters(bpy.types.Panel):
    bl_idname = "BTF_PT_parameters"
    bl_label = "Parameters"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF"
    bl_parent_id = "BTF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s = context.scene.btf
        col = layout.column(align=True)
        for name in ("ws", "wc", "R", "theta", "descriptor"):
            col.prop(s, name)
        col = layout.column(align=True)
        for name in ("lamp_azimuth", "lamp_angle", "nonrigid"):
            col.prop(s, name)


class BTF_PT_steps(bpy.types.Panel):
    bl_idname = "BTF_PT_steps"
    bl_label = "Steps"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF"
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


classes = (BTF_PT_main, BTF_PT_inputs, BTF_PT_parameters, BTF_PT_steps)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
