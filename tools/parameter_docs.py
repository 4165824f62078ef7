"""Regenerate the tables of docs/parameters.md from btf_core.params (tests/test_params.py checks them).

    python tools/parameter_docs.py
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from btf_core import params  # noqa: E402
from btf_core.synth.generate import SynthOptions  # noqa: E402

TABLES = {"prepare": params.PrepareOptions, "extrapolate": params.ExtrapolationParams, "fit": params.FitOptions,
          "synth": SynthOptions, "capture": params.CaptureOptions, "cluster": params.ClusterOptions,
          "textures": params.TextureSetOptions}


def main() -> int:
    path = ROOT / "docs" / "parameters.md"
    text = path.read_text()
    for step, cls in TABLES.items():
        new, n = re.subn(rf"<!-- {step} -->\n.*?<!-- /{step} -->",
                         lambda m: f"<!-- {step} -->\n{params.markdown_table(cls)}<!-- /{step} -->", text, flags=re.S)
        if n != 1:
            print(f"{path}: no <!-- {step} --> table; add one", file=sys.stderr)
            return 1
        text = new
    path.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
