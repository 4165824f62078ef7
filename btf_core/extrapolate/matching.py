"""The BTF side of the match (docs/method.md section 4): the four images for the top view and the lights
nearest to zenith angle theta at the scans' lamp azimuths, and the colour alignment of eq. 3-5."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BTFValueError
from .descriptors import light_vectors


@dataclass(frozen=True)
class MatchingLights:
    """Which sampled directions stand in for the scanner's four lamp positions.

    view : index of the view nearest to the surface normal.
    lights : (4,) light indices, one per scan, nearest (by angle) to (theta, lamp azimuth of the scan).
    directions : (4, 3) the chosen lights' unit vectors; wanted : (4, 3) the requested ones.
    """

    view: int
    lights: tuple
    directions: np.ndarray
    wanted: np.ndarray

    @property
    def angular_error_deg(self) -> np.ndarray:
        c = np.clip(np.einsum("ij,ij->i", self.directions, self.wanted), -1, 1)
        return np.degrees(np.arccos(c))

    def to_json(self) -> dict:
        th = np.degrees(np.arccos(np.clip(self.directions[:, 2], -1, 1)))
        ph = np.degrees(np.arctan2(self.directions[:, 1], self.directions[:, 0]))
        return {"view": self.view, "lights": list(self.lights),
                "light_theta_deg": np.round(th, 3).tolist(), "light_phi_deg": np.round(ph, 3).tolist(),
                "angular_error_deg": np.round(self.angular_error_deg, 3).tolist()}


def matching_lights(btf, azimuths_deg, theta_deg: float = 22.0) -> MatchingLights:
    """The top view and the four lights of ``btf`` nearest to (``theta_deg``, each azimuth)."""
    if not (0.0 <= theta_deg < 90.0):
        raise BTFValueError(f"theta {theta_deg} degrees; expected 0 <= theta < 90")
    views = btf.views.vectors
    view = int(np.argmax(views[:, 2]))
    wanted = light_vectors(azimuths_deg, theta_deg)
    L = btf.lights.vectors
    lights = tuple(int(np.argmax(L @ w)) for w in wanted)
    if len(set(lights)) < 4:
        raise BTFValueError(f"the lights nearest to theta = {theta_deg} deg at azimuths "
                            f"{np.round(azimuths_deg, 1).tolist()} are not four distinct sampled lights "
                            f"({list(lights)}); the BTF's light sampling is too coarse for this theta")
    return MatchingLights(view, lights, L[list(lights)].copy(), wanted)


def btf_images(btf, match: MatchingLights) -> list:
    """The four decoded images (H, W, 3) float32, linear, in scan order."""
    if btf.n_channels != 3:
        raise BTFValueError(f"{btf.n_channels} channels; extrapolation guided by RGB scans needs 3 (RGB)")
    return [btf.decode_image(light, match.view) for light in match.lights]


def colour_factors(btf_means, scan_means) -> np.ndarray:
    """``f_c = mean(BTF images, c) / mean(scans, c)`` (eq. 3-5), per channel (3,)."""
    b = np.asarray(btf_means, np.float64)
    s = np.asarray(scan_means, np.float64)
    if np.any(~np.isfinite(s)) or np.any(s <= 0) or np.any(~np.isfinite(b)) or np.any(b <= 0):
        raise BTFValueError(f"colour alignment: channel means {np.round(b, 6).tolist()} (BTF) and "
                            f"{np.round(s, 6).tolist()} (scans); expected positive (black or empty images?)")
    return b / s
