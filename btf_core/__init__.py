"""btf_core: compressed BTFs, their files, and the extrapolation of a small measured sample
to a whole material sample from four flatbed scans. Pure Python; never imports bpy."""

from .errors import BTFCancelled, BTFError, BTFFormatError, BTFUnsupportedError, BTFValueError

__version__ = "0.1.0"

# The model and the file functions import numpy; loaded on first use, so that the command line's
# entry point (btf_core.entry) starts in milliseconds and catches a Ctrl-C during the imports.
_LAZY = {"BonnHeader": "model", "CompressedBTF": "model", "Factor": "model", "Sampling": "sampling",
         "dome1": "sampling", "ring_sampling": "sampling", "small_sampling": "sampling", "read": "files",
         "write": "files"}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BTFCancelled", "BTFError", "BTFFormatError", "BTFUnsupportedError", "BTFValueError",
           "BonnHeader", "CompressedBTF", "Factor", "Sampling", "dome1", "ring_sampling", "small_sampling",
           "read", "write", "__version__"]
