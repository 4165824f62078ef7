"""Add-on preferences: the cache folder and the default parameters for new scenes."""

import tempfile
from pathlib import Path

import bpy
from bpy.props import StringProperty

from .props import EXTRAPOLATE, PARAMETERS, declared

# the add-on's package: bl_ext.<repo>.btf_extrapolation when installed, blender_addon in development
PACKAGE = __package__


def default_cache_dir() -> Path:
    """Blender's per-extension user folder (kept across upgrades), else a temporary folder.

    The extension folder itself is wiped on upgrade and may be read-only, so nothing is written there.
    ``extension_path_user`` only knows installed extensions; in development (the add-on imported from a
    checkout) there is none, and the system's temporary folder is used.
    """
    try:
        return Path(bpy.utils.extension_path_user(PACKAGE, path="cache", create=True))
    except (ValueError, KeyError, RuntimeError, AttributeError):
        path = Path(tempfile.gettempdir()) / "btf_extrapolation" / "cache"
        path.mkdir(parents=True, exist_ok=True)
        return path


class BTFPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    cache_dir: StringProperty(name="Cache folder", subtype="DIR_PATH", default="",
                              description="Where steps write their outputs when a scene names no output folder "
                                          "(empty: the extension's user folder)")
    # the scene's defaults for new scenes: the same declared parameters as the panel's
    ws: declared(EXTRAPOLATE["ws"])
    wc: declared(EXTRAPOLATE["wc"])
    R: declared(EXTRAPOLATE["R"])
    theta: declared(EXTRAPOLATE["theta"])
    descriptor: declared(EXTRAPOLATE["descriptor"])

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "cache_dir")
        row = layout.row()
        for name in PARAMETERS:
            row.prop(self, name)


def get(context=None):
    """The preferences, or None when the add-on runs unregistered with Blender's add-on list (tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(PACKAGE)
    return addon.preferences if addon is not None else None


def cache_dir(context=None) -> Path:
    p = get(context)
    if p is not None and p.cache_dir:
        path = Path(bpy.path.abspath(p.cache_dir))
        path.mkdir(parents=True, exist_ok=True)
        return path
    return default_cache_dir()


def apply_defaults(settings, context=None):
    """Copy the preferred default parameters into a scene's settings (new scenes, or the Reset button)."""
    p = get(context)
    if p is None:
        return
    for name in PARAMETERS:
        setattr(settings, name, getattr(p, name))


classes = (BTFPreferences,)


register, unregister = bpy.utils.register_classes_factory(classes)
