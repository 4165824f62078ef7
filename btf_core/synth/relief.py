"""Low-frequency relief (wrinkles) on top of a family's heights (:mod:`btf_core.synth.materials`)."""

from __future__ import annotations

import math

import numpy as np

from .noise import _noise, _salt

#: Steepest relief (``relief_slope_deg``) a material accepts, degrees.
RELIEF_MAX_DEG = 70.0


class _Relief:
    """A family's generator with low-frequency wrinkles added to its heights.

    Two octaves of gradient noise, scaled so that the steepest slope over the first 48 mm (sampled
    every ``relief_mm / 16``) is ``relief_slope_deg``: slopes of up to about 40 degrees under a lamp
    30 degrees from the normal shade whole wrinkles, and move shading edges with the lamp, which is
    what biases a registration of scans under different lamps. Being part of the height field, the
    wrinkles also tilt the normals, cast shadows (through the horizon maps) and appear in the
    measured sample as they would on a real piece.
    """

    def __init__(self, base, p, seed):
        self.base = base
        self.scale = float(p["relief_mm"])
        self.salt = _salt(seed, "relief")
        step = self.scale / 16.0
        g = np.arange(0.0, 48.0 + step, step)
        U, V = np.meshgrid(g, g)
        r = self._raw(U, V)
        slope = np.hypot(*np.gradient(r, step))
        self.amplitude_mm = math.tan(math.radians(float(p["relief_slope_deg"]))) / float(slope.max())
        self.range_mm = (self.amplitude_mm * float(r.min()), self.amplitude_mm * float(r.max()))

    def _raw(self, U, V):
        return _noise(U, V, self.scale, self.salt, 2)

    def __call__(self, U, V):
        f = self.base(U, V)
        f["h"] = f["h"] + self.amplitude_mm * self._raw(U, V)
        return f
