"""The Blender part of ``btf library build``, run from a checkout (``blender_addon/library_script.py``).

    blender --background --python scenes/library_build.py -- LIBRARY_DIR [--only SLUG ...] [--pack]
        [--register [--name NAME]] [--report FILE.json]
    python scenes/library_build.py LIBRARY_DIR ...          # with the bpy module
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from blender_addon.library_script import run  # noqa: E402

if __name__ == "__main__":
    run()
