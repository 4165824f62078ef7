"""A realised non-rigid warp of the sample (:class:`WarpField`, :mod:`btf_core.synth.scanner`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scanner_model import Warp


# ----------------------------------------------------------------------------------------------
# warp


@dataclass(frozen=True, eq=False)
class WarpField:
    """One realised warp: material point (u, v) lies at (u, v) + D(u, v) before the rigid transform,

        D_c(u, v) = sum_k A[k, c] sin(2 pi (f[k, 0] u + f[k, 1] v) + phase[k, c]),   c = u, v.

    Attributes
    ----------
    freqs : (K, 2) ndarray, cycles per mm
    phases : (K, 2) ndarray, radians
    amplitudes : (K, 2) ndarray, mm
    """

    freqs: np.ndarray
    phases: np.ndarray
    amplitudes: np.ndarray

    @classmethod
    def random(cls, warp: Warp, size_mm, rng: np.random.Generator) -> "WarpField":
        k = warp.modes
        lam = np.exp(rng.uniform(math.log(warp.min_wavelength_mm), math.log(warp.max_wavelength_mm), k))
        psi = rng.uniform(0, 2 * math.pi, k)
        freqs = np.stack([np.cos(psi), np.sin(psi)], axis=1) / lam[:, None]
        phases = rng.uniform(0, 2 * math.pi, (k, 2))
        amps = rng.standard_normal((k, 2))
        f = cls(freqs, phases, amps)
        # Scale so that the largest displacement over the sample is exactly amplitude_mm.
        w, h = size_mm
        gu, gv = np.meshgrid(np.linspace(0, w, 65), np.linspace(0, h, 65))
        du, dv = f.displacement(gu.ravel(), gv.ravel())
        peak = float(np.max(np.hypot(du, dv)))
        scale = warp.amplitude_mm / peak if peak > 0 else 0.0
        return cls(freqs, phases, amps * scale)

    def _arg(self, u, v):
        return 2 * math.pi * (np.multiply.outer(u, self.freqs[:, 0]) + np.multiply.outer(v, self.freqs[:, 1]))

    def displacement(self, u, v):
        """D(u, v): two arrays like ``u``, mm."""
        arg = self._arg(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        du = np.sin(arg + self.phases[:, 0]) @ self.amplitudes[:, 0]
        dv = np.sin(arg + self.phases[:, 1]) @ self.amplitudes[:, 1]
        return du, dv

    def jacobian(self, u, v):
        """Derivatives (dDu/du, dDu/dv, dDv/du, dDv/dv) of the displacement, each like ``u``."""
        arg = self._arg(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        cu, cv = np.cos(arg + self.phases[:, 0]), np.cos(arg + self.phases[:, 1])
        g = 2 * math.pi * self.freqs
        return (cu @ (self.amplitudes[:, 0] * g[:, 0]), cu @ (self.amplitudes[:, 0] * g[:, 1]),
                cv @ (self.amplitudes[:, 1] * g[:, 0]), cv @ (self.amplitudes[:, 1] * g[:, 1]))

    def rotation(self, u, v):
        """Local rotation of the material by the warp, radians, CCW in the image (y up): the
        rotation of the polar decomposition of the warp's Jacobian."""
        uu, uv, vu, vv = self.jacobian(u, v)
        # atan2(J10 - J01, J00 + J11) is the angle in (u, v) with v down, i.e. clockwise on screen.
        return -np.arctan2(vu - uv, 2.0 + uu + vv)

    def invert(self, wu, wv, iterations: int = 12, guess=None):
        """Material (u, v) whose warped position is (wu, wv): fixed-point iteration, which converges
        because |grad D| <= 2 pi amplitude / wavelength <= 0.5 (checked by :class:`Warp`);
        typically |grad D| < 0.1, so 12 iterations reach 1e-12 of the amplitude."""
        wu, wv = np.asarray(wu, dtype=np.float64), np.asarray(wv, dtype=np.float64)
        u, v = (wu, wv) if guess is None else guess
        for _ in range(iterations):
            du, dv = self.displacement(u, v)
            u, v = wu - du, wv - dv
        return u, v

    def fast_inverse(self, box, spacing: float = 0.25, iterations: int = 2):
        """A faster :meth:`invert` for many points inside ``box`` = (u0, u1, v0, v1) mm.

        The inverse offset is tabulated on a grid of ``spacing`` mm and interpolated bilinearly
        (error about spacing^2 |D''| / 8, < 1e-3 mm for the default warps), then refined by
        ``iterations`` exact fixed-point steps, each of which multiplies the error by |grad D|.
        """
        from scipy.ndimage import map_coordinates

        u0, u1, v0, v1 = box
        gu = u0 + spacing * np.arange(int(math.ceil((u1 - u0) / spacing)) + 2)
        gv = v0 + spacing * np.arange(int(math.ceil((v1 - v0) / spacing)) + 2)
        guu, gvv = np.meshgrid(gu, gv)
        iu, iv = self.invert(guu, gvv)
        off_u, off_v = iu - guu, iv - gvv

        def inverse(wu, wv):
            wu, wv = np.asarray(wu, dtype=np.float64), np.asarray(wv, dtype=np.float64)
            coords = np.stack([(wv - v0) / spacing, (wu - u0) / spacing])
            ou = map_coordinates(off_u, coords, order=1, mode="nearest")
            ov = map_coordinates(off_v, coords, order=1, mode="nearest")
            return self.invert(wu, wv, iterations, guess=(wu + ou, wv + ov))
        return inverse

    def to_json(self) -> dict:
        return {"formula": "D_c(u,v) = sum_k A[k,c] sin(2 pi (f[k,0] u + f[k,1] v) + phase[k,c]); "
                           "material point (u,v) [mm] lies at (u,v) + D before the rigid transform",
                "freqs_per_mm": self.freqs.tolist(), "phases_rad": self.phases.tolist(),
                "amplitudes_mm": self.amplitudes.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "WarpField":
        return cls(np.asarray(d["freqs_per_mm"], float), np.asarray(d["phases_rad"], float),
                   np.asarray(d["amplitudes_mm"], float))
