"""Tests on the real Blender Python module (``bpy`` from PyPI).

This folder runs only in the Blender environments (``.venv-blender42``, ``.venv-blender50``; see the
Makefile), never in the core environment, which has no ``bpy``.
"""
import sys
from pathlib import Path

import bpy
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # blender_addon is imported from the checkout, as in development
    sys.path.insert(0, str(ROOT))

BLENDER = bpy.app.version


@pytest.fixture(autouse=True)
def empty_blender():
    """Every test starts from Blender's factory settings and an empty file, as MolecularNodes' tests do."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    bpy.ops.wm.read_factory_settings(use_empty=True)
