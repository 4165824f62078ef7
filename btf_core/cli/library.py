"""``btf library build CATALOG.toml -o LIBRARY_DIR [--pack] [--register] [--blender PATH]``.

The core part (prepare, extrapolate, fit) runs in this process, or with ``--scheduler ADDRESS`` /
``--workers N`` one task per material on a Dask cluster (docs/cluster.md); the Blender part (materials, asset
marks, previews, .blend files) runs in a subprocess, ``blender_addon.library_script``, under the
Blender named by ``--blender``: a ``blender`` binary (run ``--background``) or a Python with the
``bpy`` module. The script is found where this tool is installed (the wheel ships ``blender_addon``
beside ``btf_core``; a checkout has both at its top), so an installed tool builds libraries too.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .. import params
from ..errors import BTFError, BTFValueError
from ..util import info

SCRIPT_MODULE = "blender_addon.library_script"


def addon_root() -> Path | None:
    """The folder that holds the ``blender_addon`` package of this installation (found without
    importing it: it needs ``bpy``), or None."""
    import importlib.util
    try:
        spec = importlib.util.find_spec("blender_addon")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        return Path(spec.origin).resolve().parents[1]
    beside = Path(__file__).resolve().parents[2]  # a checkout run without installing the add-on package
    return beside if (beside / "blender_addon" / "library_script.py").is_file() else None


def blender_command(blender: str | None, args: list, *, factory: bool = True) -> list:
    """The command line that runs ``blender_addon.library_script ARGS`` under ``blender``.

    blender : a Blender binary or a Python with ``bpy``; None: ``$BTF_BLENDER``, else ``blender`` on PATH.
    factory : start Blender with factory settings (user add-ons off); off when the user preferences
        are to be changed (``--register``).
    """
    exe = blender or os.environ.get("BTF_BLENDER") or shutil.which("blender")
    if not exe:
        raise BTFValueError("no Blender found: pass --blender PATH (a blender binary or a Python with the bpy "
                            "module) or set BTF_BLENDER")
    found = shutil.which(exe) or (exe if Path(exe).is_file() else None)
    if not found:
        raise BTFValueError(f"--blender {exe}: no such program; expected a blender binary or a Python with bpy")
    root = addon_root()
    if root is None:
        raise BTFError("the Blender add-on package (blender_addon) is not installed beside btf_core; reinstall "
                       "the tool")
    # Appended, not prepended: Blender's own numpy must win over an installation's site-packages.
    expr = (f"import sys; sys.path.append({str(root)!r}); "
            f"from {SCRIPT_MODULE} import run; run()")
    if re.match(r"python[0-9.]*(\.exe)?$", Path(found).name, re.I):
        return [found, "-c", expr, *args]
    return [found, "--background", *(["--factory-startup"] if factory else []), "--python-exit-code", "1",
            "--python-expr", expr, "--", *args]


def _library_log(line: str) -> None:
    """A material that failed or was skipped always shows; where it runs unless -q; the rest with -v."""
    from ..util import VERBOSITY
    if line.startswith(("failed", "skipped")) or (VERBOSITY >= 1 and line.startswith(("cluster", "local cluster"))) \
            or VERBOSITY >= 2:
        print(line, file=sys.stderr, flush=True)


def cmd_build(args) -> int:
    from .. import library, workflow
    t0 = time.perf_counter()
    where = params.from_namespace(params.ClusterOptions, args)
    where.validate()
    if args.register or library.has_work(args.catalog, args.output, pack=args.pack):
        blender_command(args.blender, [])  # no Blender: say so before the core part runs for minutes
    report = workflow.library_build(
        args.catalog, args.output, pack=args.pack, scheduler=where.scheduler, workers=where.workers,
        progress=lambda done, total, name: name and info(f"[{done + 1}/{total}] {name}"),
        log=_library_log)
    slugs = list(report.pending)
    if slugs or args.register:
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "assets.json"
            cmd = blender_command(args.blender, [str(report.library_dir), "--report", str(out), "--only", *slugs]
                                  + (["--register"] if args.register else []), factory=not args.register)
            proc = subprocess.run(cmd)
            results = json.loads(out.read_text()) if out.is_file() else {}
        manifest = library.read_manifest(report.library_dir)
        missing = {s: {"status": "failed", "error": f"Blender exited with status {proc.returncode} and no result"}
                   for s in slugs if s not in results.get("materials", {})}
        report.merge_assets({**results.get("materials", {}), **missing}, manifest)
        if args.register and not results.get("registered"):
            print(f"btf library: could not register {report.library_dir} as an asset library", file=sys.stderr)
            report.seconds = time.perf_counter() - t0
            print(library.summary_table(report))
            return 1
    report.seconds = time.perf_counter() - t0
    print(library.summary_table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_json(), indent=1))
    return 1 if report.failed else 0


def add_parsers(sub) -> None:
    p = sub.add_parser("library", help="batch-process a catalog of captures into a Blender asset library",
                       description="Material libraries for artists: see docs/library.md.")
    lsub = p.add_subparsers(dest="library_command", required=True)
    s = lsub.add_parser("build", help="build (or update) an asset library from CATALOG.toml",
                        description="For each material of the catalog that is new or whose inputs or parameters "
                                    "changed (a content hash in LIBRARY_DIR/library.json), run prepare, extrapolate "
                                    "and fit, then in Blender build the material, mark it as an asset (catalog, tags, "
                                    "author, licence, description, preview of the cylinder test scene) and save "
                                    "LIBRARY_DIR/<material>/<material>.blend with blender_assets.cats.txt at the top. "
                                    "A failing or invalid entry is reported by name and the others go on; the exit "
                                    "status is 1 when any failed.")
    s.add_argument("catalog", help="the catalog (TOML; paths relative to it)")
    s.add_argument("-o", "--output", required=True, help="the library folder (LIBRARY_DIR)")
    s.add_argument("--pack", action="store_true", help="pack the images into the .blend files")
    s.add_argument("--register", action="store_true",
                   help="register LIBRARY_DIR as an asset library in Blender's preferences and save them")
    s.add_argument("--blender", default=None,
                   help="a blender binary or a Python with bpy (default: $BTF_BLENDER, else blender on PATH)")
    s.add_argument("--json", default=None, help="also write the summary to this JSON file")
    params.add_arguments(s, params.ClusterOptions)
    s.set_defaults(func=cmd_build)
