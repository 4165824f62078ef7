"""The add-on on the real bpy module: registration, the panel, the operators, the modal path, errors."""
import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest

import blender_addon
from blender_addon import jobs, operators, panel, steps

OPERATORS = ("make_example", "prepare_scans", "extrapolate", "build_material", "create_scene", "render_preview",
             "find_scanners", "capture_scan", "capture_refresh", "build_library", "use_default_parameters", "cancel",
             "set_metric_uvs", "real_world_size")


PANELS = ("BTF_PT_main", "BTF_PT_inputs", "BTF_PT_parameters", "BTF_PT_steps", "BTF_PT_capture", "BTF_PT_library",
          "BTF_PT_object", "BTF_PT_node_editor")


def registered() -> dict:
    return {"scene_prop": hasattr(bpy.types.Scene, "btf"),
            "operators": [n for n in OPERATORS if hasattr(bpy.types, f"BTF_OT_{n}")],
            "panels": [p for p in PANELS if hasattr(bpy.types, p)]}


@pytest.fixture
def addon():
    blender_addon.register()
    yield
    blender_addon.unregister()


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """One synthetic capture for the module (btf synth data: 160 x 160 texels, a 48 x 48 sample)."""
    from btf_core import workflow
    return workflow.synth_example(tmp_path_factory.mktemp("capture") / "leather")


def use_example(settings, example, out, auto=False):
    settings.auto = auto  # the panel's default is True; most tests pin the parameters instead
    settings.btf_path = example.outputs["btf"]
    settings.scan_source = "FOLDER"
    settings.scans_dir = example.outputs["folder"]
    settings.output_dir = str(out)


def test_register_and_unregister_cleanly_twice():
    for _ in range(2):
        blender_addon.register()
        r = registered()
        assert r["scene_prop"] and len(r["operators"]) == len(OPERATORS) and len(r["panels"]) == len(PANELS)
        assert any(h.__name__ == "_cancel_jobs_on_load" for h in bpy.app.handlers.load_pre)
        blender_addon.unregister()
        assert registered() == {"scene_prop": False, "operators": [], "panels": []}
        assert not any(h.__name__ == "_cancel_jobs_on_load" for h in bpy.app.handlers.load_pre)


# ---- the panel ---------------------------------------------------------------------------------------

class CheckedLayout:
    """Stands in for ``bpy.types.UILayout``, which only exists while Blender draws a window (never in
    background mode), and checks every call against the real one's RNA: the function exists, its keyword
    arguments are real parameters, required ones are given, enum values (icons, types) are valid, the
    properties drawn exist on their data, the operators drawn are registered. Records what was drawn."""

    FUNCTIONS = bpy.types.UILayout.bl_rna.functions
    ATTRIBUTES = {p.identifier for p in bpy.types.UILayout.bl_rna.properties}

    def __init__(self, log):
        object.__setattr__(self, "log", log)

    def __setattr__(self, name, value):
        assert name in self.ATTRIBUTES, f"UILayout has no attribute {name!r}"
        object.__setattr__(self, name, value)

    def __getattr__(self, name):
        assert name in self.FUNCTIONS, f"UILayout has no function {name!r}"
        fn = self.FUNCTIONS[name]
        params = {p.identifier: p for p in fn.parameters}

        def call(*args, **kwargs):
            given = dict(zip([p.identifier for p in fn.parameters if not p.is_output], args), **kwargs)
            for key, value in given.items():
                assert key in params, f"UILayout.{name}() has no parameter {key!r}"
                p = params[key]
                if p.type == "ENUM" and not p.is_enum_flag:
                    assert value in {e.identifier for e in p.enum_items}, f"{name}({key}={value!r}): not an item"
            missing = {p.identifier for p in fn.parameters if p.is_required and not p.is_output} - set(given)
            assert not missing, f"UILayout.{name}() misses {missing}"
            if name in ("prop", "prop_enum", "props_enum", "prop_menu_enum"):
                data, prop = given["data"], given["property"]
                assert prop in data.bl_rna.properties, f"{type(data).__name__} has no property {prop!r}"
            if name.startswith("operator"):
                mod, _, op = given["operator"].partition(".")
                assert hasattr(getattr(bpy.ops, mod), op) and getattr(getattr(bpy.ops, mod), op).idname(), \
                    f"operator {given['operator']} is not registered"
            self.log.append((name, given))
            outputs = [p.identifier for p in fn.parameters if p.is_output]
            if "layout" in outputs:
                return CheckedLayout(self.log)
            if "properties" in outputs:
                return OperatorProperties(given["operator"])
            return None
        return call


class OperatorProperties:
    """The properties object ``layout.operator()`` returns: only the operator's real properties can be set."""

    def __init__(self, idname):
        mod, _, op = idname.partition(".")
        object.__setattr__(self, "rna", getattr(getattr(bpy.ops, mod), op).get_rna_type())

    def __setattr__(self, name, value):
        assert name in self.rna.properties, f"{self.rna.identifier} has no property {name!r}"


def draw_all(context, log):
    for cls in panel.classes:
        cls.draw(SimpleNamespace(layout=CheckedLayout(log)), context)  # draw() only uses self.layout


def test_panel_draws_with_every_call_valid(addon, example, tmp_path):
    s = bpy.context.scene.btf
    log = []
    draw_all(bpy.context, log)  # empty inputs: steps greyed, with the reason
    labels = [kw.get("text") for name, kw in log if name == "label"]
    assert "choose the sample BTF" in labels
    ops = [kw["operator"] for name, kw in log if name == "operator"]
    assert ops[:1] == ["btf.make_example"] and "btf.prepare_scans" in ops and "btf.render_preview" in ops
    assert ops.count("btf.set_metric_uvs") == 6  # three ways, in the 3D view's and the Shader Editor's sidebars
    assert ops.count("btf.real_world_size") == 6  # three UV spans, in both sidebars too
    assert labels.count("No BTF material on the active object") == 2
    use_example(s, example, tmp_path)
    s.scan_source = "FILES"
    log.clear()
    draw_all(bpy.context, log)
    drawn = [kw["property"] for name, kw in log if name == "prop"]
    assert {"scan_0", "scan_90", "scan_180", "scan_270", "ws", "wc", "R", "theta", "descriptor"} <= set(drawn)
    assert "scans_dir" not in drawn


def test_panel_shows_the_real_world_size_of_the_active_material(addon, tmp_path):
    import numpy as np
    from blender_addon import material
    from btf_core.imageio import write_image
    (tmp_path / "maps").mkdir()
    write_image(tmp_path / "maps" / "cloth_diff.png", np.full((4, 4, 3), 0.5), dtype="uint16")
    mat = material.build_material(tmp_path / "maps", "cloth", size_mm=(40.0, 30.0))
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0)], [], [(0, 1, 2)])
    me.materials.append(mat)
    obj = bpy.data.objects.new("plane", me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    material.set_real_world_size(mat, uv_span_m=(2.0, 1.0))
    log = []
    draw_all(bpy.context, log)
    labels = [kw.get("text") for name, kw in log if name == "label"]
    assert labels.count("cloth: 40 x 30 mm") == 2  # both sidebars
    assert labels.count("One UV unit: 2 x 1 m of surface") == 2


def test_panel_shows_progress_and_results(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    bpy.ops.btf.prepare_scans()
    log = []
    draw_all(bpy.context, log)
    labels = [kw.get("text", "") for name, kw in log if name == "label"]
    assert any("residual" in t and "px" in t for t in labels)  # registration quality
    assert any("dL*" in t for t in labels)  # colour-fit residual
    assert any(t.endswith(" s") or " s, " in t for t in labels)  # time taken, output size
    job = jobs.Job("extrapolate", lambda progress, cancel: time.sleep(0.01), label="Extrapolate")
    job.fraction, job.message = 0.4, "Extrapolate: 40%"
    jobs._jobs["extrapolate"] = job  # a job in the registry, as the panel sees it while it runs
    try:
        log.clear()
        draw_all(bpy.context, log)
        bars = [kw for name, kw in log if name == "progress"]
        assert bars and bars[0]["factor"] == pytest.approx(0.4) and "40%" in bars[0]["text"]
        assert any(kw.get("operator") == "btf.cancel" for name, kw in log if name == "operator")
    finally:
        job.status = jobs.DONE


# ---- operators in background mode ----------------------------------------------------------------------

def test_background_flow_prepare_and_extrapolate(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    assert not bpy.ops.btf.extrapolate.poll()  # not before the scans are prepared
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    assert (tmp_path / "prepared" / "scanset.json").is_file()
    assert Path(s.prepared_dir) == tmp_path / "prepared"
    s.R = 0
    assert bpy.ops.btf.extrapolate.poll()
    assert bpy.ops.btf.extrapolate() == {"FINISHED"}
    full = Path(s.extrapolated_path)
    assert full == tmp_path / "full.btf" and full.is_file() and (tmp_path / "full_index.png").is_file()
    from btf_core.files import read
    btf = read(full)
    assert (btf.width, btf.height) == tuple(json.loads((tmp_path / "prepared" / "scanset.json").read_text())
                                            ["size_texels"])
    rec = json.loads((tmp_path / "full.json").read_text())
    assert rec["params"]["R"] == 0 and rec["params"]["wc"] == pytest.approx(s.wc)
    r = steps.results(s)
    assert set(r) == {"prepare", "extrapolate"} and r["extrapolate"]["figures"]["output_bytes"] > 0
    # on a local Dask cluster of two workers: the same index map
    index = (tmp_path / "full_index.png").read_bytes()
    s.output_dir = str(tmp_path / "on_cluster")
    s.prepared_dir = str(tmp_path / "prepared")
    s.workers = 2
    try:
        assert bpy.ops.btf.extrapolate() == {"FINISHED"}
    finally:
        s.workers = 0
    assert (tmp_path / "on_cluster" / "full_index.png").read_bytes() == index
    s.scheduler, s.workers = "tcp://127.0.0.1:9", 2  # both: refused before anything runs, naming them
    try:
        with pytest.raises(RuntimeError, match="--scheduler tcp://127.0.0.1:9 and --workers 2"):
            bpy.ops.btf.extrapolate()
    finally:
        s.scheduler, s.workers = "", 0


def test_prepare_takes_the_non_rigid_settings(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    s.nonrigid, s.flow_spacing = True, 6.0
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    rec = json.loads((tmp_path / "prepared" / "scanset.json").read_text())
    assert rec["quality"]["flow_spacing_mm"] == pytest.approx(6.0)
    assert rec["quality"]["nonrigid"] is not None  # the lamp-model test ran


def test_prepare_takes_the_ways_forward_of_a_refusal(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    # unset (0 and empty) is the method's own limit and the whole scan, as on the command line
    assert props_values(s)["max_residual_px"] is None and props_values(s)["region"] is None
    s.max_residual, s.region = 2.5, "1,1,19,19mm"  # the sample and its outline
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    q = json.loads((tmp_path / "prepared" / "scanset.json").read_text())["quality"]
    assert q["max_residual_px"] == pytest.approx(2.5)
    assert q["registration_region"][-1] == "mm" and q["registration_region"][2] == pytest.approx(19.0)


def props_values(s):
    from blender_addon import props
    return props.values(s, props.PREPARE, ("max_residual", "region"))


def test_automatic_parameters_are_the_default_and_reported(addon, example, tmp_path):
    s = bpy.context.scene.btf
    assert s.auto  # the panel offers --auto by default
    use_example(s, example, tmp_path, auto=True)
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"} and bpy.ops.btf.extrapolate() == {"FINISHED"}
    rec = json.loads((tmp_path / "full.json").read_text())
    r = steps.results(s)["extrapolate"]
    assert "auto" in rec and r["figures"]["auto_found"]  # the sample was cut from the scanned piece
    assert r["figures"]["R"] == rec["params"]["R"] and any(l.startswith("auto: held-out") for l in r["lines"])


def test_make_example_fills_the_inputs(addon, tmp_path):
    s = bpy.context.scene.btf
    s.output_dir = str(tmp_path)
    s.example_material = "wallpaper"
    assert bpy.ops.btf.make_example() == {"FINISHED"}
    assert Path(s.btf_path).is_file() and Path(s.scans_dir).name == "example_wallpaper"
    assert bpy.ops.btf.prepare_scans.poll()


def test_invalid_input_is_a_blender_error_report(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path / "out")
    bad = tmp_path / "not_a.btf"
    bad.write_bytes(b"this is no BTF")
    s.btf_path = str(bad)
    with pytest.raises(RuntimeError) as e:  # bpy.ops turns an ERROR report into RuntimeError("Error: ...")
        bpy.ops.btf.prepare_scans()
    msg = str(e.value)  # the core's message: the file and what was expected
    assert msg.startswith("Error:") and "Prepare scans" in msg and str(bad) in msg
    assert not (tmp_path / "out" / "prepared").exists()
    s.btf_path = example.outputs["btf"]
    s.scans_dir = str(tmp_path / "nowhere")
    with pytest.raises(RuntimeError, match="choose the scan folder"):  # the poll message says why
        bpy.ops.btf.prepare_scans()


# ---- the modal path, driven tick by tick ------------------------------------------------------------------

def test_modal_extrapolation_cancelled_halfway_leaves_no_output(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    before = sorted(os.listdir(tmp_path))
    # one target row per band: many progress calls, so the job is still running when Esc comes
    step, job = operators.start(bpy.context, "extrapolate", blocking=False, band_texels=160)
    driver = operators.ModalDriver(step, job)
    assert not bpy.ops.btf.extrapolate.poll()  # greyed while it runs
    seen = []
    deadline = time.monotonic() + 60
    while job.fraction < 0.2 and time.monotonic() < deadline:
        status, reports = driver.tick(bpy.context, "TIMER")
        assert status == {"RUNNING_MODAL"} and reports == []
        seen.append(job.fraction)
        time.sleep(0.002)
    assert 0.2 <= job.fraction < 1.0 and job.running, "the job ended before it could be cancelled"
    assert driver.tick(bpy.context, "MOUSEMOVE")[0] == {"PASS_THROUGH"}
    t0 = time.monotonic()
    status, reports = driver.tick(bpy.context, "ESC")
    assert status == {"CANCELLED"} and reports[0][0] == {"WARNING"} and "cancelled" in reports[0][1]
    assert job.join(timeout=5.0)
    stopped_s = time.monotonic() - t0
    assert job.status == jobs.CANCELLED
    assert sorted(os.listdir(tmp_path)) == before  # no BTF, no index map, no temporary file
    assert s.extrapolated_path == "" and "extrapolate" not in steps.results(s)
    print(f"stopped {stopped_s:.3f} s after Esc")


def test_modal_job_runs_to_completion_and_finishes_on_the_main_thread(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    s.R = 0
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    step, job = operators.start(bpy.context, "extrapolate", blocking=False)
    driver = operators.ModalDriver(step, job)
    ticks = 0
    while True:
        status, reports = driver.tick(bpy.context, "TIMER")
        ticks += 1
        if status != {"RUNNING_MODAL"}:
            break
        assert s.extrapolated_path == ""  # nothing written into Blender data while it runs
        time.sleep(0.01)
    assert status == {"FINISHED"} and reports[0][0] == {"INFO"} and "Extrapolate" in reports[0][1]
    assert Path(s.extrapolated_path).is_file() and "extrapolate" in steps.results(s)


def test_cancel_operator_and_unregister_stop_running_jobs(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    step, job = operators.start(bpy.context, "extrapolate", blocking=False, band_texels=160)
    assert bpy.ops.btf.cancel.poll()
    bpy.ops.btf.cancel()
    assert job.join(timeout=5.0) and job.status == jobs.CANCELLED
    assert not (tmp_path / "full.btf").exists()
    step, job = operators.start(bpy.context, "extrapolate", blocking=False, band_texels=160)
    blender_addon.unregister()  # must stop the worker: a thread must not outlive the add-on
    try:
        assert not job.running and job.status in (jobs.CANCELLED, jobs.DONE)
    finally:
        blender_addon.register()


def test_file_load_cancels_running_jobs(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"}
    step, job = operators.start(bpy.context, "extrapolate", blocking=False, band_texels=160)
    bpy.ops.wm.read_factory_settings(use_empty=True)  # load_pre runs
    assert job.join(timeout=5.0) and job.status == jobs.CANCELLED
    assert not (tmp_path / "full.btf").exists()


def test_background_material_scene_and_render(addon, example, tmp_path):
    s = bpy.context.scene.btf
    use_example(s, example, tmp_path)
    s.R = 0
    assert bpy.ops.btf.prepare_scans() == {"FINISHED"} and bpy.ops.btf.extrapolate() == {"FINISHED"}
    assert bpy.ops.btf.build_material.poll() and not bpy.ops.btf.create_scene.poll()
    s.fit_quality = "PREVIEW"
    assert bpy.ops.btf.build_material() == {"FINISHED"}
    mat = bpy.data.materials[s.material_name]
    ts = json.loads(Path(s.textureset_path).read_text())
    assert (ts["width"], ts["height"]) == (159, 155)  # the extrapolation's size, gathered from the sample
    images = [n.image for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert images and all(im.has_data or im.size[0] > 0 for im in images)
    assert bpy.ops.btf.create_scene() == {"FINISHED"}
    obj = bpy.data.objects[s.object_name]
    assert obj.active_material == mat and bpy.context.scene.camera is not None
    bpy.context.scene.cycles.samples = 4
    assert bpy.ops.btf.render_preview() == {"FINISHED"}
    from btf_core.imageio import read_image
    img, _ = read_image(s.render_path)
    assert img.shape[2] >= 3 and float(img[..., :3].max()) > 0.05  # lit, not black
    lines = steps.results(s)["render"]["lines"]
    assert "preview.exr" in lines[0]


def test_build_library_button(addon, example, tmp_path):
    from btf_core import library, workflow
    workflow.prepare(example.outputs["folder"], example.outputs["btf"], tmp_path / "prepared")
    workflow.extrapolate(example.outputs["btf"], tmp_path / "prepared", tmp_path / "full.btf", {"R": 0})
    catalog = tmp_path / "CATALOG.toml"
    catalog.write_text('[[material]]\nname = "Leather"\ncategory = "Leather/Synthetic"\ntags = ["test"]\n'
                       'extrapolated = "full.btf"\n[material.fit]\npairs = 96\nholdout = 48\niterations = 4\n')
    s = bpy.context.scene.btf
    assert not bpy.ops.btf.build_library.poll()
    s.library_catalog, s.library_dir = str(catalog), str(tmp_path / "lib")
    assert bpy.ops.btf.build_library() == {"FINISHED"}
    m = library.read_manifest(tmp_path / "lib")["materials"]
    blend = tmp_path / "lib" / next(iter(m.values()))["blend"]
    with bpy.data.libraries.load(str(blend), assets_only=True) as (src, _):
        assert list(src.materials) == ["Leather"]
    assert (tmp_path / "lib" / "blender_assets.cats.txt").is_file()
    assert steps.results(s)["library"]["lines"] == ["Leather: built (new)"]
    assert bpy.ops.btf.build_library() == {"FINISHED"}  # nothing changed: nothing rebuilt
    assert steps.results(s)["library"]["lines"][0].startswith("Leather: skipped")


def test_panel_and_preferences_take_the_declared_parameters(addon):
    from btf_core import params
    from blender_addon import prefs, props
    tables = {"prepare": params.PrepareOptions, "extrapolate": params.ExtrapolationParams, "fit": params.FitOptions,
              "textures": params.TextureSetOptions, "cluster": params.ClusterOptions}

    def check(rna, p):
        prop = rna[p.key]
        default = p.ui_default if p.default is None else p.default
        if p.choices:
            assert [i.identifier for i in prop.enum_items] == list(p.values) and prop.default == default, p.key
            return
        if p.kind is str:
            assert prop.type == "STRING" and prop.default == (default or ""), p.key
            return
        assert prop.default == pytest.approx(default), p.key
        if p.maximum is not None:
            assert prop.hard_max == pytest.approx(p.maximum), p.key
        if p.minimum is not None:
            assert prop.hard_min <= p.minimum, p.key

    rna = props.BTFSettings.bl_rna.properties
    for step, keys in params.PANEL_KEYS.items():
        table = params.by_key(tables[step])
        for key in keys:
            check(rna, table[key])
    # the capture's resolution, under the panel's own name
    dpi = params.by_key(params.CaptureOptions)["dpi"]
    assert rna["capture_dpi"].default == dpi.default and rna["capture_dpi"].hard_max == dpi.maximum
    pref_rna = prefs.BTFPreferences.bl_rna.properties
    for key in props.PARAMETERS:
        check(pref_rna, params.by_key(params.ExtrapolationParams)[key])
    # the panel's values come back as the core's fields: theta as theta_deg, a blend of 0 as None
    s = bpy.context.scene.btf
    s.theta, s.blend = 30.0, 0
    values = props.values(s, props.EXTRAPOLATE, params.PANEL_KEYS["extrapolate"])
    p = params.ExtrapolationParams(**values)
    assert p.theta_deg == 30.0 and p.blend is None
    s.blend = 4
    assert props.values(s, props.EXTRAPOLATE, ("blend",)) == {"blend": 4}
    # tileable off by default; its overlap of 0 is the core's default (None or 0)
    assert p.tileable is False and p.tile_overlap_mm == 0.0
    s.tileable, s.tile_overlap = True, 1.5
    assert props.values(s, props.EXTRAPOLATE, ("tileable", "tile_overlap")) == {"tileable": True,
                                                                                "tile_overlap_mm": 1.5}
    # the fit's sheen default is the CLI's
    assert s.sheen == params.FitOptions().sheen == "auto"
