"""The built extension zip, installed by Blender's own operator into an isolated user folder, runs the flow."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))
import build_extension  # noqa: E402


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    """tools/build_extension.py for this machine's platform (both Pythons' wheels, as shipped).

    From an empty wheel cache, as on a fresh machine: wheels shared by both Pythons (abi3, py3) were
    once dropped from the second zip when the first had just downloaded them.
    """
    out = tmp_path_factory.mktemp("dist")
    zips = build_extension.build(("linux-x64",), build_extension.PYTHONS, out,
                                 cache=tmp_path_factory.mktemp("wheel-cache"))
    assert [z.name for z in zips] == ["btf_extrapolation-0.1.0-blender4.2-linux_x64.zip",
                                      "btf_extrapolation-0.1.0-blender5.1-linux_x64.zip"]
    return zips[1] if sys.version_info >= (3, 13) else zips[0]  # the one for this bpy: 5.1+ or 4.2-5.0


def test_zip_is_valid_and_has_no_numpy(extension_zip):
    import zipfile
    extension_zip = extension_zip.with_name(extension_zip.name.replace("blender5.1", "blender4.2"))
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "btf_core/__init__.py" in names
    wheels = [n for n in names if n.startswith("wheels/")]
    assert any(n.startswith("wheels/scipy-") and "cp311" in n for n in wheels)
    assert not any("cp313" in n for n in wheels)  # Blender 4.2 would install those over the cp311 ones
    manifest = zipfile.ZipFile(extension_zip).read("blender_manifest.toml").decode()
    assert 'blender_version_min = "4.2.0"' in manifest and 'blender_version_max = "5.1.0"' in manifest
    other = zipfile.ZipFile(extension_zip.with_name(extension_zip.name.replace("blender4.2", "blender5.1")))
    assert any("cp313" in n for n in other.namelist()) and not any("cp311" in n for n in other.namelist())
    assert 'blender_version_min = "5.1.0"' in other.read("blender_manifest.toml").decode()
    assert not any("numpy" in n for n in wheels)
    assert not any("__pycache__" in n for n in names)


def test_every_zip_bundles_each_locked_wheel_once(extension_zip):
    import hashlib
    import zipfile
    hashes = build_extension.locked_hashes()
    for python, blender in (("3.11", "blender4.2"), ("3.13", "blender5.1")):
        z = zipfile.ZipFile(extension_zip.with_name(extension_zip.name.replace("blender5.1", blender)
                                                    .replace("blender4.2", blender)))
        wheels = {n[len("wheels/"):]: hashlib.sha256(z.read(n)).hexdigest()
                  for n in z.namelist() if n.startswith("wheels/") and n.endswith(".whl")}
        expected = set()
        for req, files in build_extension.locked_wheels().items():
            mine = [f for f in files if build_extension._wheel_matches(f, "linux-x64", python)]
            assert len(mine) == 1, (req, python, files)
            expected.add(mine[0])
        assert set(wheels) == expected, (blender, sorted(set(wheels) ^ expected))
        assert all(h in hashes for h in wheels.values()), blender
        manifest = z.read("blender_manifest.toml").decode()
        assert all(f"./wheels/{w}" in manifest for w in expected), blender


def test_install_with_blenders_operator_and_run_the_flow(extension_zip, tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    env.pop("PYTHONPATH", None)
    r = subprocess.run([sys.executable, str(Path(__file__).parent / "scripts" / "install_and_run.py"),
                        str(extension_zip), str(tmp_path / "work")], env=env, capture_output=True, text=True,
                       cwd=tmp_path, timeout=900)
    lines = [l for l in r.stdout.splitlines() if l.startswith("RESULT=")]
    assert r.returncode == 0 and lines, r.stdout[-3000:] + r.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT="):])
    assert out["install"] == ["FINISHED"] and out["enabled"] and out["prefs"]
    assert out["vendored_core"], out["core_file"]
    for name, file in out["bundled"].items():  # the add-on's dependencies come from its own wheels
        assert Path(file).is_relative_to(tmp_path / "user" / "extensions" / ".local"), (name, file)
    assert all(status == ["FINISHED"] for _, status in out["steps"]), out["steps"]
    assert Path(out["extrapolated"]).is_file() and Path(out["render"]).is_file() and out["material"]
    assert out["wc_from_prefs"] == 20.0
    assert out["tiling"] == [20, 20] and out["preset"] == "gltf"  # tileable and the glTF preset, installed
    assert out["real_world"] == [[30.0, 20.0], [2.0, 1.0]]
    assert Path(out["cache_dir"]).is_relative_to(tmp_path / "user")  # the extension's user folder
    assert out["disabled"]
