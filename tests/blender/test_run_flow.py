"""scenes/run_flow.py, the headless whole flow, as a user runs it: a fresh process of the bpy module."""
import json
import subprocess
import sys
from pathlib import Path

import bpy

SCRIPT = Path(__file__).resolve().parents[2] / "scenes" / "run_flow.py"


def run(*args, cwd):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=900)


def test_whole_flow_on_synthetic_data_writes_a_blend_and_a_render(tmp_path):
    r = run("--material", "wallpaper", "-R", "0", "--fit", "preview", "-o", tmp_path / "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((tmp_path / "out" / "flow.json").read_text())
    assert set(summary["steps"]) == {"synth", "prepare", "extrapolate", "material", "scene", "render"}
    from btf_core.imageio import read_image
    img, _ = read_image(summary["render"])
    assert float(img[..., :3].max()) > 0.05
    png, _ = read_image(Path(summary["render"]).with_suffix(".png"))  # a picture any viewer shows
    assert png.shape[:2] == img.shape[:2] and png[..., :3].std() > 0.02
    bpy.ops.wm.open_mainfile(filepath=summary["blend"])
    assert summary["material"] in bpy.data.materials and bpy.context.scene.camera is not None
    cyl = [o for o in bpy.data.objects if o.type == "MESH" and o.active_material is not None]
    assert cyl and cyl[0].active_material.name == summary["material"]
    # the test scene only: the startup file's cube, light and camera are gone
    from blender_addon import scene
    assert sorted(o.name for o in bpy.data.objects) == sorted([scene.CYLINDER, scene.CAMERA, scene.LIGHT])


def test_bad_input_fails_with_a_clear_message(tmp_path):
    (tmp_path / "scans").mkdir()
    r = run("--btf", tmp_path / "missing.btf", "--scans", tmp_path / "scans", "-o", tmp_path / "out", cwd=tmp_path)
    assert r.returncode == 1 and "prepare_scans" in r.stderr and "choose the sample BTF" in r.stderr
    bad = tmp_path / "bad.btf"
    bad.write_bytes(b"not a BTF at all")
    for n in ("scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif"):
        (tmp_path / "scans" / n).write_bytes(b"x")
    r = run("--btf", bad, "--scans", tmp_path / "scans", "-o", tmp_path / "out", cwd=tmp_path)
    assert r.returncode == 1 and str(bad) in r.stderr and "signature" in r.stderr  # the core's message
    r = run("--btf", tmp_path / "missing.btf", "-o", tmp_path / "out", cwd=tmp_path)
    assert r.returncode == 2 and "--btf needs --scans" in r.stderr
