"""Blender extension for the BTF extrapolation tool.

The panels, operators and node builders arrive with the Blender issues; all computing lives
in ``btf_core`` (never in this package), which the extension build stages beside it.
"""


def register():
    pass


def unregister():
    pass
