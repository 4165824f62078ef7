"""Operators: one per step, each blocking in background mode and modal with a timer in the UI.

The pattern of Blender's own extension manager: ``execute`` runs the step to completion (background
mode, scripts, ``bpy.ops.btf.x()``); ``invoke`` in an interactive session starts the step's job in a
worker thread and returns ``RUNNING_MODAL``; a 0.1 s timer polls it (:class:`ModalDriver`), updating the
panel's progress bar and the status bar; Esc or the Cancel button stops it. Blender data is written only
in the step's ``finish``, on the main thread, when the job has ended, inside the operator's single undo
step; between ticks the operator keeps the job (plain Python) and no Blender data references.
"""

from __future__ import annotations

import sys

import bpy

from . import jobs, steps
from . import material as material_mod
from ._core import core

TIMER_S = 0.1


def _console_progress(job):
    # blocking runs print at most every 5 % so that background logs stay readable
    pct = int(100 * job.fraction)
    if pct >= getattr(job, "_printed", -5) + 5:
        job._printed = pct
        print(f"{job.label}: {pct}%", file=sys.stderr, flush=True)


def start(context, name: str, *, blocking: bool, **overrides):
    """Gather the step's inputs (main thread) and start its job; returns ``(step, job)``.

    ``overrides`` replace keyword arguments of the core call (scripts and tests: e.g. ``band_texels``).
    Raises the core's ``BTFError`` when the inputs are missing or wrong (the operator reports it).
    """
    step = steps.STEPS[name]
    kwargs = {**step.inputs(context), **overrides}
    job = jobs.Job(step.name, step.run, kwargs, label=step.label)
    if blocking:
        job.on_progress = _console_progress
    jobs.submit(job, blocking=blocking)
    return step, job


def complete(context, step, job) -> tuple[set, list]:
    """Finish an ended job on the main thread: returns the operator status and the reports to give."""
    if job.status == jobs.CANCELLED:
        return {"CANCELLED"}, [({"WARNING"}, f"{step.label} cancelled; nothing was written")]
    if job.status == jobs.FAILED:
        if job.details:
            print(job.details, file=sys.stderr)
        return {"CANCELLED"}, [({"ERROR"}, f"{step.label} failed: {job.error}")]
    return finish(context, step, job.result, job.seconds)


def finish(context, step, result, seconds: float) -> tuple[set, list]:
    """Run the step's main-thread part; ``seconds`` is the time its job took (added to the total)."""
    import time
    t0 = time.perf_counter()
    try:
        lines = step.finish(context, result)
    except core("errors").BTFError as e:
        return {"CANCELLED"}, [({"ERROR"}, f"{step.label} failed: {e}")]
    except Exception as e:  # a bug on the Blender side: a report for the user, the traceback for us
        import traceback
        traceback.print_exc()
        return {"CANCELLED"}, [({"ERROR"}, f"{step.label} failed: {type(e).__name__}: {e}")]
    seconds += time.perf_counter() - t0
    record = result.to_json() if hasattr(result, "to_json") else {}
    record.update(lines=list(lines), seconds=round(float(seconds), 3))
    steps.store_result(context.scene.btf, step.name, record)
    return {"FINISHED"}, [({"INFO"}, f"{step.label}: {lines[0] if lines else 'done'} ({seconds:.1f} s)")]


def _set_status(context, text):
    ws = getattr(context, "workspace", None)
    if ws is not None:
        ws.status_text_set(text)
    screen = getattr(context, "screen", None)
    if screen is not None:
        for area in screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


class ModalDriver:
    """The modal loop of one running job, free of operator and event objects so a test can drive it.

    ``tick(context, event_type)`` returns the operator's status set and the reports to give.
    """

    def __init__(self, step, job):
        self.step = step
        self.job = job

    def tick(self, context, event_type: str) -> tuple[set, list]:
        if self.job.running and (event_type == "ESC" or self.job.cancel_requested):
            self.job.cancel()
            _set_status(context, None)
            return {"CANCELLED"}, [({"WARNING"}, f"{self.step.label} cancelled; nothing was written")]
        if event_type != "TIMER":
            return {"PASS_THROUGH"}, []
        if self.job.running:
            _set_status(context, f"{self.job.message}   (Esc to cancel)")
            return {"RUNNING_MODAL"}, []
        _set_status(context, None)
        return complete(context, self.step, self.job)


class StepOperator:
    """Mixin of the step operators; ``step`` names an entry of :data:`steps.STEPS`."""

    bl_options = {"REGISTER", "UNDO"}
    step = ""

    def overrides(self) -> dict:
        """Keyword arguments of the core call that come from the operator's own properties."""
        return {}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "btf", None)
        if s is None:
            return False
        job = jobs.get(cls.step)
        if job is not None and job.running:
            cls.poll_message_set(f"{job.label} is running")
            return False
        ok, why = steps.STEPS[cls.step].ready(s)
        if not ok:
            cls.poll_message_set(why)
        return ok

    def _report_all(self, reports):
        for kind, text in reports:
            self.report(kind, text)

    def execute(self, context):
        step = steps.STEPS[self.step]
        try:
            if step.run is None:
                return self._main_thread(context, step)
            step, job = start(context, self.step, blocking=True, **self.overrides())
        except (core("errors").BTFError, RuntimeError) as e:
            self.report({"ERROR"}, f"{step.label}: {e}")
            return {"CANCELLED"}
        status, reports = complete(context, step, job)
        self._report_all(reports)
        return status

    def _main_thread(self, context, step):
        import time
        t0 = time.perf_counter()
        kwargs = step.inputs(context)
        status, reports = finish(context, step, kwargs, time.perf_counter() - t0)
        self._report_all(reports)
        return status

    def invoke(self, context, event):
        step = steps.STEPS[self.step]
        if bpy.app.background or step.run is None or context.window is None:
            return self.execute(context)
        try:
            step, job = start(context, self.step, blocking=False, **self.overrides())
        except (core("errors").BTFError, RuntimeError) as e:
            self.report({"ERROR"}, f"{step.label}: {e}")
            return {"CANCELLED"}
        self._driver = ModalDriver(step, job)
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_S, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        status, reports = self._driver.tick(context, event.type)
        self._report_all(reports)
        if status & {"FINISHED", "CANCELLED"}:
            context.window_manager.event_timer_remove(self._timer)
            self._driver = None
        return status

    def cancel(self, context):  # Blender calls this when it ends a modal operator itself (file load, quit)
        if getattr(self, "_driver", None) is not None:
            self._driver.job.cancel()
            context.window_manager.event_timer_remove(self._timer)
            self._driver = None


class BTF_OT_make_example(StepOperator, bpy.types.Operator):
    """Write a small synthetic capture (sample BTF, four scans, ColorChecker) and use it as the inputs"""
    bl_idname = "btf.make_example"
    bl_label = "Make Example Data"
    step = "synth"


class BTF_OT_prepare_scans(StepOperator, bpy.types.Operator):
    """Register, colour-correct and resample the four scans to the BTF's texel pitch"""
    bl_idname = "btf.prepare_scans"
    bl_label = "Prepare Scans"
    step = "prepare"


class BTF_OT_extrapolate(StepOperator, bpy.types.Operator):
    """Make the BTF of the whole sample from the sample BTF and the prepared scans"""
    bl_idname = "btf.extrapolate"
    bl_label = "Extrapolate"
    step = "extrapolate"


class BTF_OT_build_material(StepOperator, bpy.types.Operator):
    """Fit a texture set to the BTF and build a Principled BSDF material from it"""
    bl_idname = "btf.build_material"
    bl_label = "Build Material"
    step = "material"


class BTF_OT_create_scene(StepOperator, bpy.types.Operator):
    """Add the cylinder test scene (the paper's kind of rendering) with the material, a light and a camera"""
    bl_idname = "btf.create_scene"
    bl_label = "Create Cylinder Test Scene"
    step = "scene"


class BTF_OT_render_preview(StepOperator, bpy.types.Operator):
    """Render the test scene to the output folder and show it"""
    bl_idname = "btf.render_preview"
    bl_label = "Render Preview"
    step = "render"

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        # in the UI Blender's own render job does the work: non-blocking, with its progress and Esc
        try:
            path = steps.STEPS["render"].inputs(context)["path"]
        except core("errors").BTFError as e:
            self.report({"ERROR"}, f"Render preview: {e}")
            return {"CANCELLED"}
        context.scene.render.filepath = path
        context.scene.btf.render_path = path
        return bpy.ops.render.render("INVOKE_DEFAULT", write_still=True)


class BTF_OT_find_scanners(StepOperator, bpy.types.Operator):
    """List the scanners SANE sees, and USB scanners that are plugged in but have no working SANE backend"""
    bl_idname = "btf.find_scanners"
    bl_label = "Find Scanners"
    bl_options = {"REGISTER"}
    step = "scanners"


class BTF_OT_capture_scan(StepOperator, bpy.types.Operator):
    """Scan one step of the guided capture (the sample at 0, 90, 180, 270 degrees, then the ColorChecker)"""
    bl_idname = "btf.capture_scan"
    bl_label = "Scan"
    bl_options = {"REGISTER"}  # writes files, not Blender data worth an undo step
    step = "capture"

    scan: bpy.props.EnumProperty(name="Step", items=[
        ("scan_000", "0°", "The sample as placed first"), ("scan_090", "90°", "Turned 90° clockwise"),
        ("scan_180", "180°", "Turned 180°"), ("scan_270", "270°", "Turned 270°"),
        ("colorchecker", "ColorChecker", "The grey row of the ColorChecker")], default="scan_000")

    def overrides(self):
        return {"step": self.scan}


class BTF_OT_capture_refresh(bpy.types.Operator):
    """Read which scans the capture folder already holds (an unfinished capture resumes)"""
    bl_idname = "btf.capture_refresh"
    bl_label = "Refresh Capture"
    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            steps.refresh_capture_state(context)
        except core("errors").BTFError as e:
            self.report({"ERROR"}, f"Capture folder: {e}")
            return {"CANCELLED"}
        return {"FINISHED"}


class BTF_OT_build_library(StepOperator, bpy.types.Operator):
    """Build or update an asset library from a catalog: only new or changed materials are rebuilt"""
    bl_idname = "btf.build_library"
    bl_label = "Build Library"
    bl_options = {"REGISTER"}  # writes .blend files of the library, not this file's data
    step = "library"


class BTF_OT_use_default_parameters(bpy.types.Operator):
    """Set this scene's parameters to the defaults of the add-on preferences"""
    bl_idname = "btf.use_default_parameters"
    bl_label = "Use Default Parameters"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from . import prefs
        if prefs.get(context) is None:
            self.report({"WARNING"}, "the add-on's preferences are not available (it is not enabled as an add-on)")
            return {"CANCELLED"}
        prefs.apply_defaults(context.scene.btf, context)
        return {"FINISHED"}


class BTF_OT_cancel(bpy.types.Operator):
    """Stop the running step; it writes nothing"""
    bl_idname = "btf.cancel"
    bl_label = "Cancel"
    bl_options = {"INTERNAL"}

    step: bpy.props.StringProperty(name="Step", description="The step to stop (empty: all)")

    @classmethod
    def poll(cls, context):
        return bool(jobs.running())

    def execute(self, context):
        for job in jobs.running():
            if not self.step or job.name == self.step:
                job.cancel()
        return {"FINISHED"}


class BTF_OT_set_metric_uvs(bpy.types.Operator):
    """Give the active object the UVs the BTF materials expect: metres of surface"""
    bl_idname = "btf.set_metric_uvs"
    bl_label = "Set Metric UVs"
    bl_options = {"REGISTER", "UNDO"}

    mode: bpy.props.EnumProperty(name="Mode", items=[tuple(m) for m in material_mod.UV_MODES], default="KEEP")

    @classmethod
    def poll(cls, context):
        ob = context.active_object
        return ob is not None and ob.type == "MESH" and context.mode == "OBJECT"

    def execute(self, context):
        try:
            line = material_mod.set_metric_uvs(context.active_object, self.mode)
        except core("errors").BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, line)
        return {"FINISHED"}


class BTF_OT_real_world_size(bpy.types.Operator):
    """Set the real-world size of the active object's BTF material: its texture's size, the surface a UV unit spans"""
    bl_idname = "btf.real_world_size"
    bl_label = "Real-world Size"
    bl_options = {"REGISTER", "UNDO"}

    mode: bpy.props.EnumProperty(name="UV Span", items=[tuple(m) for m in material_mod.SPAN_MODES], default="METRIC")
    width_mm: bpy.props.FloatProperty(name="Texture Width (mm)", min=0.0, soft_max=10000.0, default=0.0,
                                      options={"SKIP_SAVE"},
                                      description="Width of one texture repeat in mm (0: keep the material's)")
    height_mm: bpy.props.FloatProperty(name="Texture Height (mm)", min=0.0, soft_max=10000.0, default=0.0,
                                       options={"SKIP_SAVE"},
                                       description="Height of one texture repeat in mm (0: keep the material's)")
    span_u: bpy.props.FloatProperty(name="UV Span u (m)", min=1e-6, soft_max=100.0, default=1.0,
                                    description="Metres of surface one UV unit spans along u (mode Given Span)")
    span_v: bpy.props.FloatProperty(name="UV Span v (m)", min=1e-6, soft_max=100.0, default=1.0,
                                    description="Metres of surface one UV unit spans along v (mode Given Span)")

    @classmethod
    def poll(cls, context):
        ob = context.active_object
        return ob is not None and ob.active_material is not None and context.mode == "OBJECT"

    def invoke(self, context, event):
        # the dialog opens on the material's current size (and span, to edit it), not on zeros
        now = material_mod.real_world_size(context.active_object.active_material)
        if now is not None:
            self.width_mm, self.height_mm = now["size_mm"]
            if self.mode == "SPAN":
                self.span_u, self.span_v = now["uv_span_m"]
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "mode")
        col = layout.column(align=True)
        col.prop(self, "width_mm", text="Texture Width (mm)")
        col.prop(self, "height_mm", text="Height (mm)")
        if self.mode == "SPAN":
            col = layout.column(align=True)
            col.prop(self, "span_u", text="UV Span u (m)")
            col.prop(self, "span_v", text="v (m)")

    def execute(self, context):
        ob = context.active_object
        size = (self.width_mm, self.height_mm) if self.width_mm or self.height_mm else None
        how = {"METRIC": {"uv_span_m": (1.0, 1.0)}, "OBJECT": {"obj": ob},
               "SPAN": {"uv_span_m": (self.span_u, self.span_v)}}[self.mode]
        try:
            line = material_mod.set_real_world_size(ob.active_material, size, **how)
        except core("errors").BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, line)
        return {"FINISHED"}


classes = (BTF_OT_make_example, BTF_OT_prepare_scans, BTF_OT_extrapolate, BTF_OT_build_material,
           BTF_OT_create_scene, BTF_OT_render_preview, BTF_OT_find_scanners, BTF_OT_capture_scan, BTF_OT_capture_refresh,
           BTF_OT_build_library,
           BTF_OT_use_default_parameters, BTF_OT_cancel, BTF_OT_set_metric_uvs,
           BTF_OT_real_world_size)


register, unregister = bpy.utils.register_classes_factory(classes)
