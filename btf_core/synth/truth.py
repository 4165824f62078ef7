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

    def target_positions_mm(self, scanset_record: dict) -> tuple[np.ndarray, np.ndarray]:
        """Material positions (u, v) in mm, each (H, W), of the texel centres of a scan set prepared
        from this folder's scans (``scanset.json``'s record): the crop and the resampling grid in
        scan 0, then scan 0's true transform and warp inverted. This is where the ground truth of
        an extrapolation's target texels lies (registration errors aside, which belong to it)."""
        from .scanner import WarpField
        try:
            w, h = scanset_record["size_texels"]
            crop = scanset_record["crop_px"]
            dpi, pitch = float(scanset_record["source_dpi"]), float(scanset_record["pitch_mm"])
            scan0 = self.record["scans"][0]
        except (KeyError, TypeError, IndexError) as e:
            raise BTFFormatError(f"scan set record or truth lacks {e}", self.folder) from None
        s = pitch * dpi / 25.4  # scan pixels per texel
        jj, ii = np.meshgrid(np.arange(int(w)), np.arange(int(h)))
        x = float(crop["x0"]) + (jj + 0.5) * s - 0.5  # pixel-centre coordinates (resample_to_pitch)
        y = float(crop["y0"]) + (ii + 0.5) * s - 0.5
        T = np.asarray(scan0["transform"], np.float64)
        inv = np.linalg.inv(T[:2, :2])
        wu = inv[0, 0] * (x - T[0, 2]) + inv[0, 1] * (y - T[1, 2])
        wv = inv[1, 0] * (x - T[0, 2]) + inv[1, 1] * (y - T[1, 2])
        if scan0.get("warp"):
            return WarpField.from_json(scan0["warp"]).invert(wu, wv)
        return wu, wv

    def values_mm(self, u, v, lights, views) -> np.ndarray:
        """True values (m, n_views, n_lights, 3) at material positions (u, v) in mm (m,)."""
        return self.material.evaluate_grid(np.asarray(u, np.float64).reshape(-1), np.asarray(v, np.float64).reshape(-1),
                                           np.asarray(lights), np.asarray(views))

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
