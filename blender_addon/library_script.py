"""The Blender part of ``btf library build``: assets, previews and .blend files for a built library.

Runs under Blender's Python or a Python with the ``bpy`` module; ``btf library build`` starts it
(``btf_core.cli.library.blender_command``) from wherever the tool is installed: a checkout, or the
``blender_addon`` package of an installed wheel. ``scenes/library_build.py`` runs the same from a
checkout::

    blender --background --python scenes/library_build.py -- LIBRARY_DIR [--only SLUG ...] [--pack]
        [--register [--name NAME]] [--report FILE.json]

It (re)builds the assets whose Blender part is due in LIBRARY_DIR/library.json (or those named by
--only). --register adds LIBRARY_DIR to Blender's asset libraries and saves the user preferences.
--report writes ``{"materials": {slug: {"status", "seconds", "blend" | "error"}}, "registered": bool}``.
"""

import argparse
import json
import sys
from pathlib import Path


def parse(argv):
    ap = argparse.ArgumentParser(prog="library_build", description=__doc__.split("\n\n")[0])
    ap.add_argument("library", help="the library folder (with library.json)")
    ap.add_argument("--only", nargs="*", default=None, help="these materials (slugs) only")
    ap.add_argument("--pack", action="store_true", default=None, help="pack the images into the .blend files")
    ap.add_argument("--register", action="store_true", help="register the folder as an asset library (saved)")
    ap.add_argument("--name", default=None, help="the asset library's name (default: the folder's name)")
    ap.add_argument("--report", default=None, help="write the results to this JSON file")
    return ap.parse_args(argv)


def main(argv) -> int:
    a = parse(argv)
    from blender_addon import library
    results = library.build_assets(a.library, a.only, pack=a.pack, log=lambda line: print(line, file=sys.stderr))
    registered = False
    if a.register:
        library.register_library(a.library, a.name, save=True)
        registered = True
    for slug, r in results.items():
        print(f"{slug}: {r['status']} in {r['seconds']:.1f} s" + (f" ({r['error']})" if "error" in r else ""))
    if a.report:
        from blender_addon._core import core
        with core("publish").atomic_file(a.report) as tmp:
            Path(tmp).write_text(json.dumps({"materials": results, "registered": registered}, indent=1))
    return 1 if any(r["status"] != "built" for r in results.values()) else 0


def run() -> None:
    """Entry point of ``blender ... --python-expr`` and ``python -c``: the arguments after ``--`` (or
    all of them), and the exit status Blender's ``--python-exit-code`` passes on."""
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    code = main(argv)
    if code:
        sys.exit(code)


if __name__ == "__main__":
    run()
