"""Build the Blender extension: one zip per platform, validated by Blender's own tool.

    python tools/build_extension.py                      # all platforms -> dist/
    python tools/build_extension.py --platform linux-x64 # one platform (what CI tests)
    python tools/build_extension.py --lock               # re-pin the wheels (needs the network)

(``make extension`` runs the first.) Steps:

1. **Wheels.** The wheels Blender does not ship, pinned with their sha256 in
   ``tools/extension-wheels.lock``: scipy, opencv-python-headless, OpenImageIO (Blender 4.2 bundles no
   OpenImageIO module) and threadpoolctl, for linux-x64, windows-x64, macos-x64 and macos-arm64, for
   Blender's Python 3.11 (4.2-5.0) and 3.13 (5.1 and newer). Never numpy: Blender ships it. They are
   downloaded once with pip (``--require-hashes``) into ``build/extension/wheels``.
2. **Stage.** ``blender_addon/*`` at the root, ``btf_core/`` inside it (the add-on imports its private
   copy, see ``blender_addon/_core.py``), the manifest with ``platforms`` and ``wheels`` added, the
   wheels under ``wheels/``.
3. **Build and validate** with ``blender_ext.py`` (``build --split-platforms``, then ``validate`` on each
   zip), the command-line tool inside Blender (``blender --command extension ...``) and inside the bpy
   wheel, where it runs on plain Python; tags are checked against Blender's own list.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "tools" / "extension-wheels.lock"
WHEEL_CACHE = ROOT / "build" / "extension" / "wheels"

#: what the add-on needs at run time beyond Blender's own Python and numpy; the same pins as requirements.in
REQUIREMENTS = ("scipy==1.17.1", "opencv-python-headless==4.11.0.86", "OpenImageIO==3.0.21.0",
                "threadpoolctl==3.8.0")
PYTHONS = ("3.11", "3.13")
#: Blender's Python -> the Blender versions that use it (blender_version_min, blender_version_max: exclusive).
#: One zip cannot serve both: Blender 4.2 installs every wheel of a package name and keeps the last by
#: file name (cp313 over cp311), without looking at its own Python version (measured with bpy 4.2.0).
BLENDER_RANGES = {"3.11": ("4.2.0", "5.1.0"), "3.13": ("5.1.0", None)}
#: Blender platform -> pip platform tags, oldest (most compatible) first: pip prefers earlier tags, and
#: Blender 4.2 runs on macOS 11.2 and glibc 2.28
PLATFORMS = {
    "linux-x64": ("manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_28_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-x64": ("macosx_10_9_x86_64", "macosx_10_13_x86_64", "macosx_10_14_x86_64", "macosx_10_15_x86_64",
                  "macosx_11_0_x86_64", "macosx_12_0_x86_64", "macosx_13_0_x86_64", "macosx_14_0_x86_64"),
    "macos-arm64": ("macosx_11_0_arm64", "macosx_12_0_arm64", "macosx_13_0_arm64", "macosx_14_0_arm64"),
}


class BuildError(Exception):
    pass


def find_blender_ext() -> Path:
    """``blender_ext.py`` inside an installed bpy wheel: this Python's, else the Makefile's Blender venvs."""
    pattern = "lib/python3.*/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"
    for prefix in (Path(sys.prefix), ROOT / ".venv-blender50", ROOT / ".venv-blender51", ROOT / ".venv-blender42"):
        hits = sorted(prefix.glob(pattern))
        if hits:
            return hits[-1]
    raise BuildError("blender_ext.py not found: run `make setup-blender` (it comes with the bpy wheel), or "
                     "pass --blender-ext PATH")


def valid_tags_file(blender_ext: Path) -> Path | None:
    # scripts/modules/_bpy_internal/extensions/tags.py, beside addons_core in the same scripts folder
    tags = blender_ext.parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return tags if tags.is_file() else None


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pip_download(dest: Path, platform: str, python: str, requirements: list[str]) -> None:
    """Download the wheels for one (platform, Python) into ``dest``; files already there are kept.

    What pip placed is not what this returns: a wheel shared between Pythons (``abi3``, ``py3``) that is
    already in ``dest`` from the other Python is not downloaded again, so "new files" would drop it.
    """
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check", "--no-deps",
           "--only-binary=:all:", "--implementation", "cp", "--python-version", python, "--dest", str(dest)]
    for tag in PLATFORMS[platform]:
        cmd += ["--platform", tag]
    subprocess.run(cmd + requirements, check=True)


def lock(platforms, pythons) -> None:
    """Write tools/extension-wheels.lock: every wheel file of every (platform, Python) with its sha256."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for platform in platforms:
            for python in pythons:
                pip_download(tmp, platform, python, list(REQUIREMENTS))
        wheels = sorted(tmp.glob("*.whl"))
        by_name = {}
        for w in wheels:
            by_name.setdefault(w.name.split("-")[0].lower().replace("_", "-"), []).append(w)
        lines = ["# Wheels bundled into the Blender extension (tools/build_extension.py): every file, for every",
                 "# platform and Python it ships for, with its sha256. Regenerate: python tools/build_extension.py --lock"]
        for req in REQUIREMENTS:
            files = by_name.get(req.split("==")[0].lower().replace("_", "-"))
            if not files:
                raise BuildError(f"no wheel downloaded for {req}")
            lines += [""] + [f"# {w.name}" for w in files] + [req + " \\"]
            lines += [f"    --hash=sha256:{sha256(w)}" + (" \\" if i < len(files) - 1 else "")
                      for i, w in enumerate(files)]
        LOCK.write_text("\n".join(lines) + "\n")
    print(f"wrote {LOCK.relative_to(ROOT)}: {len(wheels)} wheels")


def locked_wheels() -> dict[str, list[str]]:
    """The lock's requirement -> the wheel file names it lists (the ``# name`` lines above each pin)."""
    if not LOCK.is_file():
        raise BuildError(f"{LOCK} missing: run python tools/build_extension.py --lock")
    files, out = [], {}
    for line in LOCK.read_text().splitlines():
        if line.startswith("# ") and line.endswith(".whl"):
            files.append(line[2:].strip())
        elif "==" in line and not line.startswith((" ", "#")):
            out[line.split()[0]] = files
            files = []
    return out


def locked_hashes() -> set[str]:
    if not LOCK.is_file():
        raise BuildError(f"{LOCK} missing: run python tools/build_extension.py --lock")
    return {part.split(":", 1)[1] for part in LOCK.read_text().split() if part.startswith("--hash=sha256:")}


def fetch_wheels(platforms, pythons, cache: Path = WHEEL_CACHE) -> list[Path]:
    """The locked wheels for ``platforms`` x ``pythons``: one per requirement and (platform, Python).

    Downloaded once into ``cache`` (build/extension/wheels); chosen from the lock's file list, so a
    wheel is bundled whether this run downloaded it or an earlier one did.
    """
    cache.mkdir(parents=True, exist_ok=True)
    hashes = locked_hashes()
    by_req = locked_wheels()
    wanted = []
    for platform in platforms:
        for python in pythons:
            pip_download(cache, platform, python, ["--require-hashes", "-r", str(LOCK)])
            for req in REQUIREMENTS:
                names = [n for n in by_req.get(req, []) if _wheel_matches(n, platform, python)]
                if len(names) != 1:
                    raise BuildError(f"{LOCK.name}: {req} lists {len(names)} wheels for {platform}, Python "
                                     f"{python}; expected exactly one (re-lock: --lock)")
                if not (cache / names[0]).is_file():
                    raise BuildError(f"{cache / names[0]}: pip did not download it; expected it for {req}")
                wanted.append(cache / names[0])
    wanted = sorted(set(wanted))
    for w in wanted:
        if sha256(w) not in hashes:
            raise BuildError(f"{w}: sha256 {sha256(w)} is not in {LOCK.name}; delete it and rebuild, or re-lock")
    if any(w.name.lower().startswith("numpy-") for w in wanted):
        raise BuildError("numpy must never be bundled: Blender ships its own")
    return wanted


def _wheel_matches(name: str, platform: str, python: str) -> bool:
    _, _, pytag, abi, plat = name[:-4].split("-")[-5:]
    py = "cp" + python.replace(".", "")
    if plat != "any" and not any(t in plat.split(".") for t in PLATFORMS[platform]):
        return False
    return pytag in (py, "py3") or abi == "abi3"


def stage(out: Path, wheels: list[Path], platforms, python: str) -> Path:
    """Lay out the extension's source folder: add-on at the root, btf_core inside, manifest, wheels."""
    if out.exists():
        shutil.rmtree(out)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    shutil.copytree(ROOT / "blender_addon", out, ignore=ignore)
    shutil.copytree(ROOT / "btf_core", out / "btf_core", ignore=ignore)
    (out / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, out / "wheels" / w.name)
    manifest = (ROOT / "blender_manifest.toml").read_text()
    lo, hi = BLENDER_RANGES[python]
    manifest = re.sub(r'(?m)^blender_version_min = .*$', f'blender_version_min = "{lo}"' +
                      (f'\nblender_version_max = "{hi}"' if hi else ""), manifest)
    generated = ("platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n" +
                 "wheels = [\n" + "".join(f'  "./wheels/{w.name}",\n' for w in wheels) + "]\n\n")
    head, sep, tail = manifest.partition("\n[")  # top-level keys must come before the first table
    (out / "blender_manifest.toml").write_text(head.rstrip() + "\n\n" + generated + sep.lstrip("\n") + tail
                                               if sep else manifest + "\n" + generated)
    return out


def run_ext(blender_ext: Path, *args) -> str:
    r = subprocess.run([sys.executable, str(blender_ext), *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise BuildError(f"blender_ext.py {' '.join(args[:1])} failed:\n{r.stdout}{r.stderr}")
    return r.stdout


def build(platforms, pythons, output: Path, blender_ext: Path | None = None,
          cache: Path = WHEEL_CACHE) -> list[Path]:
    """Build and validate one zip per (Blender range, platform); returns their paths.

    The names say both: ``btf_extrapolation-<version>-blender4.2-linux_x64.zip`` (Blender 4.2 to 5.0,
    Python 3.11) and ``...-blender5.1-...`` (5.1 and newer, Python 3.13).
    """
    import tomllib
    blender_ext = blender_ext or find_blender_ext()
    meta = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    tags = valid_tags_file(blender_ext)
    output.mkdir(parents=True, exist_ok=True)
    zips = []
    for python in pythons:
        wheels = fetch_wheels(platforms, (python,), cache)
        src = stage(ROOT / "build" / "extension" / f"stage-py{python}", wheels, platforms, python)
        name = f"{meta['id']}-{meta['version']}-blender{BLENDER_RANGES[python][0].rsplit('.', 1)[0]}.zip"
        args = ["build", "--source-dir", str(src), "--output-filepath", str(output / name), "--split-platforms"]
        if tags:
            args += ["--valid-tags", str(tags)]
        run_ext(blender_ext, *args)
        stem = name[:-4]
        for platform in platforms:
            z = output / f"{stem}-{platform.replace('-', '_')}.zip"
            if not z.is_file():
                raise BuildError(f"blender_ext.py build did not write {z}")
            run_ext(blender_ext, "validate", str(z))
            print(f"{z.relative_to(ROOT) if z.is_relative_to(ROOT) else z}: {z.stat().st_size / 1e6:.1f} MB, valid")
            zips.append(z)
    return zips


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                    help="build for this platform only (repeatable; default: all four)")
    ap.add_argument("--python", action="append", choices=PYTHONS,
                    help="bundle wheels for this Python only (default: 3.11 and 3.13)")
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "dist", help="output folder (default dist/)")
    ap.add_argument("--blender-ext", type=Path, help="path of blender_ext.py (default: the one in the bpy wheel)")
    ap.add_argument("--lock", action="store_true", help="re-pin the wheels into tools/extension-wheels.lock")
    a = ap.parse_args(argv)
    platforms = tuple(a.platform or PLATFORMS)
    pythons = tuple(a.python or PYTHONS)
    try:
        if a.lock:
            lock(tuple(PLATFORMS), PYTHONS)
        else:
            build(platforms, pythons, a.output, a.blender_ext)
    except (BuildError, subprocess.CalledProcessError) as e:
        print(f"build_extension: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
