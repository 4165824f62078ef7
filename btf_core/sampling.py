"""Angular samplings: sets of directions on the upper hemisphere.

Convention (see docs/conventions.md and docs/method.md 4): right-handed frame, x = increasing
texel column, y = up in the image (decreasing row), z = surface normal. theta is the polar angle
from +z, phi = atan2(y, x), both in radians inside the core; files of the Bonn database store
radians too.

Example
-------
>>> s = dome1()
>>> s.count
151
>>> round(float(np.degrees(s.theta[7])), 1)
23.5
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import BTFValueError

# Bonn "Dome I" (UBO2014): rings, samples per ring and azimuth offset per ring, in degrees.
DOME1_RINGS_DEG = (0.0, 11.0, 23.5, 30.0, 37.5, 45.0, 52.5, 60.0, 67.5, 75.0)
DOME1_COUNTS = (1, 6, 12, 12, 12, 18, 18, 24, 24, 24)
DOME1_OFFSETS_DEG = (0.0, 15.0, 0.0, 15.0, 0.0, 0.0, 7.5, 0.0, 7.5, 0.0)


def spherical_to_cartesian(theta, phi) -> np.ndarray:
    """Unit vectors (..., 3) from polar angle ``theta`` and azimuth ``phi`` (radians)."""
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def cartesian_to_spherical(v) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) in radians of vectors (..., 3); the vectors need not be unit length.

    phi is in (-pi, pi], as the Bonn writers store it; phi of the zenith is 0.
    """
    v = np.asarray(v, dtype=np.float64)
    r = np.linalg.norm(v, axis=-1)
    if np.any(r == 0):
        raise BTFValueError("cartesian_to_spherical: a zero-length vector has no direction")
    theta = np.arccos(np.clip(v[..., 2] / r, -1.0, 1.0))
    phi = np.arctan2(v[..., 1], v[..., 0])
    phi = np.where(np.isclose(phi, -np.pi), np.pi, phi)
    return theta, phi


def wrap_phi(phi) -> np.ndarray:
    """Wrap azimuths (radians) to (-pi, pi]."""
    phi = np.asarray(phi, dtype=np.float64)
    out = np.mod(phi + np.pi, 2 * np.pi) - np.pi
    return np.where(out <= -np.pi + 1e-12, np.pi, out)


@dataclass(frozen=True)
class Sampling:
    """A list of directions on the hemisphere, in the order a BTF file stores them.

    Attributes
    ----------
    theta, phi : (n,) float64 arrays, radians.
    name : a label for humans ("dome1", "rings(...)", "file").
    """

    theta: np.ndarray
    phi: np.ndarray
    name: str = "custom"

    def __post_init__(self):
        theta = np.asarray(self.theta, dtype=np.float64).reshape(-1)
        phi = np.asarray(self.phi, dtype=np.float64).reshape(-1)
        if theta.shape != phi.shape:
            raise BTFValueError(f"Sampling: theta has {theta.size} values, phi {phi.size}; expected equal counts")
        if theta.size == 0:
            raise BTFValueError("Sampling: expected at least one direction")
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
            raise BTFValueError("Sampling: directions must be finite")
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "phi", phi)

    @property
    def count(self) -> int:
        return int(self.theta.size)

    @property
    def vectors(self) -> np.ndarray:
        """(n, 3) unit vectors."""
        return spherical_to_cartesian(self.theta, self.phi)

    def nearest(self, directions) -> np.ndarray:
        """Index of the sampled direction with the smallest angle to each of ``directions`` (..., 3)."""
        d = np.asarray(directions, dtype=np.float64)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        return np.argmax(d @ self.vectors.T, axis=-1)

    def same_as(self, other: "Sampling", atol: float = 1e-6) -> bool:
        return (
            self.count == other.count
            and bool(np.allclose(self.theta, other.theta, atol=atol))
            and bool(np.allclose(np.cos(self.phi), np.cos(other.phi), atol=atol))
            and bool(np.allclose(np.sin(self.phi), np.sin(other.phi), atol=atol))
        )


def ring_sampling(rings_deg, counts, offsets_deg=None, name: str | None = None) -> Sampling:
    """Rings of evenly spaced azimuths, ordered ring by ring from the zenith, counter-clockwise.

    Parameters
    ----------
    rings_deg : polar angle of each ring, degrees.
    counts : number of samples on each ring.
    offsets_deg : azimuth of each ring's first sample, degrees (default 0).
    """
    rings_deg = list(rings_deg)
    counts = list(counts)
    offsets_deg = [0.0] * len(rings_deg) if offsets_deg is None else list(offsets_deg)
    if not (len(rings_deg) == len(counts) == len(offsets_deg)):
        raise BTFValueError("ring_sampling: rings, counts and offsets must have the same length")
    thetas, phis = [], []
    for t, n, off in zip(rings_deg, counts, offsets_deg):
        if n < 1 or not 0.0 <= t < 90.0:
            raise BTFValueError(f"ring_sampling: ring at {t} deg with {n} samples; expected 0 <= theta < 90 and n >= 1")
        phi = np.radians(off + 360.0 * np.arange(n) / n)
        thetas.append(np.full(n, np.radians(t)))
        phis.append(wrap_phi(phi))
    label = name or f"rings({','.join(f'{t:g}x{n}' for t, n in zip(rings_deg, counts))})"
    return Sampling(np.concatenate(thetas), np.concatenate(phis), label)


def dome1() -> Sampling:
    """The Bonn Dome I sampling of UBO2014: 151 directions up to 75 degrees."""
    return ring_sampling(DOME1_RINGS_DEG, DOME1_COUNTS, DOME1_OFFSETS_DEG, name="dome1")


def small_sampling(level: int = 1) -> Sampling:
    """Small samplings for tests and demos, with the same extent (0 to 75 deg) as Dome I.

    level 0: 7 directions; level 1: 19; level 2: 43.
    """
    layouts = {
        0: ((0.0, 45.0), (1, 6), (0.0, 0.0)),
        1: ((0.0, 22.0, 45.0, 75.0), (1, 6, 6, 6), (0.0, 0.0, 30.0, 0.0)),
        2: ((0.0, 11.0, 22.0, 37.5, 52.5, 75.0), (1, 6, 8, 8, 8, 12), (0.0, 15.0, 0.0, 22.5, 0.0, 15.0)),
    }
    if level not in layouts:
        raise BTFValueError(f"small_sampling: level {level}; expected one of {sorted(layouts)}")
    rings, counts, offsets = layouts[level]
    return ring_sampling(rings, counts, offsets, name=f"small{level}")


SAMPLINGS = {"dome1": dome1, "small0": lambda: small_sampling(0), "small1": lambda: small_sampling(1),
             "small2": lambda: small_sampling(2)}


def sampling_by_name(name: str) -> Sampling:
    try:
        return SAMPLINGS[name]()
    except KeyError:
        raise BTFValueError(f"unknown sampling {name!r}; expected one of {', '.join(SAMPLINGS)}") from None
