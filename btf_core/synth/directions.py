"""Direction arguments and the per-call light quantities of the soft self-shadowing
(:mod:`btf_core.synth.materials`)."""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError


# --------------------------------------------------------------------------------------------
# Directions
# --------------------------------------------------------------------------------------------


def _unit_rows(d, m: int | None, name: str) -> np.ndarray:
    """``d`` as unit row vectors (m, 3) (a single (3,) is broadcast to m rows)."""
    a = np.asarray(d, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3 or (m is not None and a.shape[0] not in (1, m)):
        want = "(3,) or (m, 3)" if m is not None else "(n, 3)"
        raise BTFValueError(f"{name} has shape {np.shape(d)}; expected {want}"
                            + (f" with m = {m}" if m is not None else ""))
    r = np.linalg.norm(a, axis=1, keepdims=True)
    if not np.all(np.isfinite(a)) or np.any(r == 0):
        raise BTFValueError(f"{name}: directions must be finite and non-zero")
    a = a / r
    if m is not None and a.shape[0] != m:
        a = np.broadcast_to(a, (m, 3))
    return a


class _Light:
    """What the shading needs of a set of light directions, computed once per call."""

    def __init__(self, L, n_az: int, soft_rad: float):
        self.L = L
        lz = L[:, 2]
        self.valid = lz > 0
        self.lz = np.maximum(lz, 0.0)
        elev = np.arcsin(np.clip(lz, -1.0, 1.0))
        # Soft shadow: visibility = clip((elev_light - elev_horizon) / soft + 1/2, 0, 1); a light
        # below the horizon gets an offset of -inf, hence visibility 0.
        self.offset = np.where(self.valid, elev / soft_rad + 0.5, -1e30)
        self.inv_soft = 1.0 / soft_rad
        a = np.mod(np.arctan2(L[:, 1], L[:, 0]) / (2 * np.pi) * n_az, n_az)
        a0 = np.floor(a).astype(np.intp) % n_az
        self.a0, self.a1, self.w1 = a0, (a0 + 1) % n_az, a - np.floor(a)

    def azimuth_matrix(self, n_az: int) -> np.ndarray:
        """(n_az, n) weights that interpolate horizon elevations to the lights' azimuths, scaled by
        -1 / soft so that ``elev @ W + offset`` is the unclipped visibility."""
        n = self.L.shape[0]
        W = np.zeros((n_az, n))
        cols = np.arange(n)
        np.add.at(W, (self.a0, cols), 1 - self.w1)
        np.add.at(W, (self.a1, cols), self.w1)
        return -W * self.inv_soft
