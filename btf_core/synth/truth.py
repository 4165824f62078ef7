"""The ground truth of a ``btf synth`` folder: the true ABRDF of any texel of the whole sample.

Example (on a folder written by ``btf synth``)::

    t = load_truth("build/demo/leather")
    values = t.abrdf(x=[10, 400], y=[20, 300], lights=L, views=V)   # (2, n_views, n_lights, 3)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BTFFormatError
from . import materials as mat


@dataclass(frozen=True)
class Truth:
    folder: Path
    record: dict
    material: object

    @property
    def pitch_mm(self) -> float:
        return float(self.record["pitch_mm"])

    @property
    def size(self) -> tuple[int, int]:
        w, h = self.record["size_texels"]
        return int(w), int(h)

    @property
    def sample_region(self) -> tuple[int, int, int, int]:
        """(x0, y0, width, height) of the measured patch, in texels of the whole sample."""
        (x0, y0), (w, h) = self.record["sample"]["origin_texels"], self.record["sample"]["size_texels"]
        return int(x0), int(y0), int(w), int(h)

    def abrdf(self, x, y, lights, views) -> np.ndarray:
        """True values (m, n_views, n_lights, 3) at whole-sample texels (x, y) (m,), for unit
        direction arrays ``lights`` (nl, 3) and ``views`` (nv, 3) in the BTF frame."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        p = self.pitch_mm
        return self.material.evaluate_grid((x + 0.5) * p, (y + 0.5) * p, np.asarray(lights), np.asarray(views))


def load_truth(folder) -> Truth:
    """Read ``truth.json`` in ``folder`` and rebuild its material (deterministic for its seed)."""
    folder = Path(folder)
    path = folder / "truth.json"
    try:
        rec = json.loads(path.read_text())
        m = rec["material"]
        material = mat.make_material(m["family"], seed=int(m["seed"]), size_mm=tuple(m["size_mm"]),
                                     **m.get("overrides", {}))
    except FileNotFoundError:
        raise BTFFormatError("no truth.json: not a folder written by btf synth", folder) from None
    except (KeyError, TypeError, ValueError) as e:
        raise BTFFormatError(f"malformed ground truth record ({e})", path) from None
    return Truth(folder, rec, material)
