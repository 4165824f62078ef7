"""Blender extension for the BTF extrapolation tool.

Layers (as in Bonsai): all computing is in ``btf_core`` (vendored inside the installed extension, see
``_core.py``); ``steps`` maps the panel's settings to core calls and writes results back; ``jobs`` runs
them off the main thread; ``operators`` and ``panel`` are thin; ``material``, ``preview`` and ``scene``
build Blender data and can be called from headless scripts directly.
"""

import bpy
from bpy.app.handlers import persistent

from . import jobs, operators, panel, prefs, props

_modules = (props, prefs, operators, panel)


@persistent
def _cancel_jobs_on_load(*_args):
    # the results of a running job belong to the file being closed: stop it, write nothing
    jobs.cancel_all(wait=1.0)
    jobs.clear()


def register():
    for m in _modules:
        m.register()
    if _cancel_jobs_on_load not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_cancel_jobs_on_load)


def unregister():
    jobs.cancel_all(wait=2.0)
    jobs.clear()
    if _cancel_jobs_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_jobs_on_load)
    for m in reversed(_modules):
        m.unregister()
