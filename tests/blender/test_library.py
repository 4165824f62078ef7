"""``btf library build`` end to end on bpy 4.2 and 5.0: three small synthetic materials -> an asset library.

The core part runs in this process (as in the CLI); the Blender part runs in a subprocess of this
Python (which has bpy), exactly as ``--blender /path/to/python`` does.
"""
import json
import sys
import uuid
from pathlib import Path

import bpy
import numpy as np
import pytest

from btf_core import library as L
from btf_core import workflow
from btf_core.cli import main as btf

ROOT = Path(__file__).resolve().parents[2]
QUICK_FIT = {"pairs": 96, "holdout": 48, "iterations": 4}
NAMES = ("Raw leather", "Prepared leather", "Extrapolated leather")


def toml_table(d: dict) -> str:
    return "\n".join(f"{k} = {json.dumps(v)}" for k, v in d.items())


def write_catalog(folder: Path, ws_prepared: float = 1.0, extra: str = "") -> Path:
    text = f"""
[defaults]
author = "BTF tests"
licence = "CC0-1.0"
[defaults.fit]
{toml_table(QUICK_FIT)}
[defaults.extrapolate]
R = 0

[[material]]
name = "{NAMES[0]}"
category = "Leather/Natural"
tags = ["leather", "raw"]
description = "From the sample BTF, four scans and the ColorChecker"
copyright = "2026 BTF tests"
btf = "capture/sample.btf"
scans = "capture"

[[material]]
name = "{NAMES[1]}"
category = "Leather/Prepared"
tags = ["leather"]
btf = "capture/sample.btf"
scanset = "prepared"
[material.extrapolate]
ws = {ws_prepared}

[[material]]
name = "{NAMES[2]}"
category = "Synthetic"
tags = ["extrapolated"]
extrapolated = "full.btf"
{extra}
"""
    p = folder / "CATALOG.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("library")
    r = workflow.synth_example(d / "capture", size=(160, 160), sample_size=(48, 48))
    workflow.prepare(d / "capture", r.outputs["btf"], d / "prepared")
    workflow.extrapolate(r.outputs["btf"], d / "prepared", d / "full.btf", {"R": 0})
    cat = write_catalog(d)
    lib = d / "lib"
    code = btf(["library", "build", str(cat), "-o", str(lib), "--blender", sys.executable,
                "--json", str(d / "first.json")])
    return {"dir": d, "catalog": cat, "lib": lib, "code": code,
            "first": json.loads((d / "first.json").read_text())}


def blends(lib: Path) -> dict:
    m = L.read_manifest(lib)["materials"]
    return {rec["name"]: lib / rec["blend"] for rec in m.values()}


def test_first_build_builds_all_three(built):
    assert built["code"] == 0
    assert {r["name"]: r["status"] for r in built["first"]["rows"]} == dict.fromkeys(NAMES, "built")
    assert sorted(p.name for p in blends(built["lib"]).values()) == \
        ["extrapolated-leather.blend", "prepared-leather.blend", "raw-leather.blend"]


def test_assets_listed_with_catalogs_tags_and_previews(built):
    lib = built["lib"]
    cats = L.read_catalogs(lib / L.CATS_FILE)
    assert {"Leather", "Leather/Natural", "Leather/Prepared", "Synthetic"} <= set(cats)
    expect = {NAMES[0]: ("Leather/Natural", {"btf", "leather", "raw"}),
              NAMES[1]: ("Leather/Prepared", {"btf", "leather"}),
              NAMES[2]: ("Synthetic", {"btf", "extrapolated"})}
    for name, blend in blends(lib).items():
        bpy.ops.wm.read_factory_settings(use_empty=True)
        with bpy.data.libraries.load(str(blend), assets_only=True) as (src, _):
            assert list(src.materials) == [name]
        bpy.ops.wm.open_mainfile(filepath=str(blend))
        assert [m.name for m in bpy.data.materials] == [name]
        mat = bpy.data.materials[name]
        ad = mat.asset_data
        path, tags = expect[name]
        assert ad.catalog_id == cats[path] == str(uuid.uuid5(L.CATALOG_NAMESPACE, path))
        assert {t.name for t in ad.tags} == tags
        assert (ad.author, ad.license) == ("BTF tests", "CC0-1.0")
        if name == NAMES[0]:
            assert ad.copyright == "2026 BTF tests" and "ColorChecker" in ad.description
        prev = mat.preview
        assert prev is not None and tuple(prev.image_size) == (128, 128)
        px = np.empty(128 * 128 * 4, np.float32)
        prev.image_pixels_float.foreach_get(px)
        rgb = px.reshape(128, 128, 4)[..., :3]
        assert rgb.std() > 0.02 and 0.02 < rgb.mean() < 0.95  # a picture, not a flat or blank square
        # the material fills it: next to no pixel shows the backdrop (radiance 0.1, in display values)
        backdrop = 1.055 * 0.1 ** (1 / 2.4) - 0.055
        assert np.all(np.abs(rgb - backdrop) < 0.01, axis=-1).mean() < 0.05
        for im in bpy.data.images:  # relative, inside the library: the folder can be moved
            assert im.filepath.startswith("//") and not im.packed_file
            assert Path(bpy.path.abspath(im.filepath)).resolve().is_relative_to(lib.resolve())
            assert Path(bpy.path.abspath(im.filepath)).is_file()


def test_link_material_onto_an_object_and_render(built, tmp_path):
    from blender_addon import scene as scn
    from blender_addon.steps import scene_params
    lib = built["lib"]
    rec = next(r for r in L.read_manifest(lib)["materials"].values() if r["name"] == NAMES[0])
    with bpy.data.libraries.load(str(lib / rec["blend"]), link=True, assets_only=True) as (src, dst):
        dst.materials = [NAMES[0]]
    mat = dst.materials[0]
    assert mat.library is not None and mat.name == NAMES[0]
    s = scn.create_cylinder_scene(scene_params(str(lib / rec["textureset"]), 64), mat, segments=48, samples=1)
    img = scn.render(s, tmp_path / "linked.exr")
    linked = [im for im in bpy.data.images if im.library is not None]  # found: a missing file has size 0
    assert len(linked) >= 4, [(im.name, im.filepath) for im in bpy.data.images]
    assert all(im.size[0] > 16 for im in linked), [(im.name, tuple(im.size)) for im in linked]
    h, w = img.shape[:2]
    centre = img[h // 3: 2 * h // 3, w // 3: 2 * w // 3].reshape(-1, 3).mean(0)
    assert centre.mean() > 0.02  # not black
    r, g, b = centre
    assert not (g < 0.3 * min(r, b))  # not Blender's missing-texture magenta


def test_register_library_in_preferences():
    from blender_addon.library import register_library
    libs = bpy.context.preferences.filepaths.asset_libraries
    n = len(libs)
    folder = Path(bpy.app.tempdir or "/tmp") / "btf-test-library"
    e = register_library(folder, "BTF test")
    assert len(libs) == n + 1 and e.name == "BTF test" and Path(e.path).resolve() == folder.resolve()
    register_library(folder, "BTF test renamed")  # the same folder again: updated, not duplicated
    assert len(libs) == n + 1 and libs[-1].name == "BTF test renamed"


def test_unchanged_builds_nothing_and_one_change_rebuilds_one(built, capsys):
    lib, d = built["lib"], built["dir"]
    before = {n: p.stat().st_mtime_ns for n, p in blends(lib).items()}
    assert btf(["library", "build", str(built["catalog"]), "-o", str(lib), "--blender", sys.executable,
                "--json", str(d / "second.json")]) == 0
    rows = json.loads((d / "second.json").read_text())["rows"]
    assert {r["name"]: r["status"] for r in rows} == dict.fromkeys(NAMES, "skipped")
    assert {n: p.stat().st_mtime_ns for n, p in blends(lib).items()} == before
    # the panel's in-process path, with something of the user's in the open file that must survive
    from blender_addon.library import build_library
    mine = bpy.data.objects.new("BTF cylinder", None)
    bpy.context.scene.collection.objects.link(mine)
    theirs = bpy.data.materials.new(NAMES[1])  # the same name as the asset to rebuild
    n_materials = len(bpy.data.materials)
    report = build_library(write_catalog(d, ws_prepared=2.5), lib)
    assert {r.name: r.status for r in report.rows} == {NAMES[0]: "skipped", NAMES[1]: "built", NAMES[2]: "skipped"}
    after = {n: p.stat().st_mtime_ns for n, p in blends(lib).items()}
    assert after[NAMES[0]] == before[NAMES[0]] and after[NAMES[2]] == before[NAMES[2]]
    assert after[NAMES[1]] != before[NAMES[1]]
    assert "BTF cylinder" in bpy.data.objects and bpy.data.objects["BTF cylinder"] == mine
    assert len(bpy.data.materials) == n_materials and "BTF asset preview" not in bpy.data.scenes
    assert bpy.data.materials[NAMES[1]] == theirs and theirs.asset_data is None
    with bpy.data.libraries.load(str(blends(lib)[NAMES[1]]), assets_only=True) as (src, _):
        assert list(src.materials) == [NAMES[1]]


def test_bad_entries_reported_by_name_and_skipped(built, capsys):
    lib, d = built["lib"], built["dir"]
    extra = """
[[material]]
name = "No such file"
extrapolated = "missing/gone.btf"

[[material]]
name = "Bad radius"
btf = "capture/sample.btf"
scanset = "prepared"
[material.extrapolate]
R = -2
"""
    cat = write_catalog(d, ws_prepared=2.5, extra=extra)
    assert btf(["library", "build", str(cat), "-o", str(lib), "--blender", sys.executable,
                "--json", str(d / "bad.json")]) == 1
    rows = {r["name"]: r for r in json.loads((d / "bad.json").read_text())["rows"]}
    assert {n: rows[n]["status"] for n in NAMES} == dict.fromkeys(NAMES, "skipped")
    assert rows["No such file"]["status"] == "invalid" and "gone.btf does not exist" in rows["No such file"]["note"]
    assert rows["Bad radius"]["status"] == "invalid" and "R = -2" in rows["Bad radius"]["note"]
    out = capsys.readouterr()
    assert "'No such file'" in out.err and "'Bad radius'" in out.err
    assert "skipped 3, failed 0, invalid 2" in out.out
    assert set(blends(lib)) == set(NAMES)


def test_pack_redoes_only_the_blender_part_with_packed_images(built):
    lib, d = built["lib"], built["dir"]
    ts_before = {r["name"]: (lib / r["textureset"]).stat().st_mtime_ns for r in L.read_manifest(lib)["materials"].values()}
    assert btf(["library", "build", str(write_catalog(d, ws_prepared=2.5)), "-o", str(lib), "--pack",
                "--blender", sys.executable, "--json", str(d / "pack.json")]) == 0
    rows = json.loads((d / "pack.json").read_text())["rows"]
    assert {r["name"]: r["status"] for r in rows} == dict.fromkeys(NAMES, "assets")
    m = L.read_manifest(lib)["materials"].values()
    assert {r["name"]: (lib / r["textureset"]).stat().st_mtime_ns for r in m} == ts_before  # no refit
    bpy.ops.wm.open_mainfile(filepath=str(blends(lib)[NAMES[2]]))
    assert len(bpy.data.images) >= 4 and all(im.packed_file is not None for im in bpy.data.images)


def test_an_installed_tool_builds_a_library(tmp_path):
    """The wheel in a fresh environment (not the checkout): its btf builds a one-material library,
    the Blender half included. The environment reuses this one's installed dependencies (bpy,
    numpy, ...) through a .pth line, which does not run the checkout's editable-install hook."""
    import site
    import subprocess
    import sysconfig
    import venv
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(wheels), str(ROOT)], check=True, capture_output=True)
    wheel = next(wheels.glob("btf_extrapolation-*.whl"))
    env = tmp_path / "env"
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    dest = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (dest / "deps.pth").write_text("\n".join(site.getsitepackages() + [sysconfig.get_paths()["purelib"]]) + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True)
    where = subprocess.run([str(py), "-c", "import btf_core, blender_addon.library_script as s; "
                                           "print(btf_core.__file__); print(s.__file__)"],
                           check=True, capture_output=True, text=True, cwd=tmp_path).stdout.split()
    assert all(Path(w).is_relative_to(dest) for w in where), where  # the wheel's, not the checkout's
    r = workflow.synth_example(tmp_path / "capture", size=(96, 96), sample_size=(32, 32))
    cat = tmp_path / "CATALOG.toml"
    cat.write_text(f'[[material]]\nname = "Installed leather"\nbtf = "{r.outputs["btf"]}"\n'
                   f'scans = "{r.outputs["folder"]}"\n[material.extrapolate]\nR = 0\n'
                   f"[material.fit]\n{toml_table(QUICK_FIT)}\n")
    p = subprocess.run([str(env / "bin" / "btf"), "library", "build", str(cat), "-o", str(tmp_path / "lib"),
                        "--blender", str(py)], capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert p.returncode == 0, p.stdout + p.stderr
    m = L.read_manifest(tmp_path / "lib")
    rec = m["materials"]["installed-leather"]
    assert (tmp_path / "lib" / rec["blend"]).is_file() and (tmp_path / "lib" / rec["textureset"]).is_file()
