"""Where ``btf_core`` comes from: vendored inside the installed extension, or the checkout in development.

The extension build (``tools/build_extension.py``) copies ``btf_core/`` into the extension folder, so the
installed add-on uses its private copy (``bl_ext.<repo>.btf_extrapolation.btf_core``) and never clashes
with another copy on ``sys.path``; in development and in the tests ``blender_addon`` is imported from the
checkout and uses the ``btf_core`` installed there. The choice is explicit, not a bare try/except, so a
broken vendored copy fails loudly instead of silently falling back.

Usage in add-on modules::

    from ._core import core
    fit = core("fit")            # btf_core.fit
    errors = core("errors")      # btf_core.errors
"""
import importlib
from pathlib import Path

VENDORED = (Path(__file__).parent / "btf_core").is_dir()
PACKAGE = f"{__package__}.btf_core" if VENDORED else "btf_core"


def core(module: str = ""):
    """Import ``btf_core`` (``module=""``) or one of its submodules, e.g. ``core("extrapolate.engine")``."""
    return importlib.import_module(f"{PACKAGE}.{module}" if module else PACKAGE)
