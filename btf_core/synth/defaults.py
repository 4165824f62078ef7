"""The material families and their default generator parameters (:mod:`btf_core.synth.materials`)."""

from __future__ import annotations

import numpy as np

from ..errors import BTFValueError

FAMILIES = ("leather", "wallpaper", "wood", "cloth", "fibre")

# --------------------------------------------------------------------------------------------
# Default parameters. Lengths in mm, colours linear RGB, roughness as the GGX alpha.
# --------------------------------------------------------------------------------------------

_COMMON = {
    "grid_mm": 0.05,            # pitch of the cached height / parameter grid
    "f0": 0.04,                 # Fresnel reflectance at normal incidence of the dielectric top layer
    "n_azimuths": 16,           # azimuths of the horizon (shadow) maps
    "shadow_soft_deg": 4.0,     # width of the shadow terminator (light source size + penumbra)
    "interreflection": 0.5,     # strength of the one-bounce term in concavities
    "parallax_steps": 128,      # most linear-search steps of the view ray (grazing views)
    # Relief: low-frequency wrinkles (a hide lying unevenly) on top of any family's mesostructure;
    # their steepest slope in the first 48 mm is relief_slope_deg. 0: flat, as measured samples are.
    "relief_slope_deg": 0.0,
    "relief_mm": 4.0,           # feature size of the wrinkles (about a third of their wavelength)
}

_DEFAULTS = {
    "leather": {
        "base_color": [0.22, 0.105, 0.05],
        "groove_color": 0.5,          # albedo factor at the bottom of the grain grooves
        "color_variation": 0.45,      # large-scale lightness variation (relative, +-)
        "hue_variation": 0.18,        # large-scale variation of the red/blue balance
        "large_scale_mm": 28.0,       # wavelength of the large-scale variations
        "cell_mm": 0.85,              # mean grain cell size
        "cell_warp": 0.45,            # strength of the domain warp: grain size/stretch variation
        "groove_depth_mm": 0.085,
        "groove_width": 0.11,         # groove half-width in cell units
        "groove_depth_variation": 0.4,
        "dome_mm": 0.025,             # cells bulge up by this much at their centres
        "wrinkle_depth_mm": 0.05,
        "wrinkle_mm": 3.5,            # along-wrinkle length scale
        "micro_mm": 0.004,
        "alpha": 0.16, "alpha_groove": 0.4, "ks": 1.0,
    },
    "wallpaper": {
        "paper_color": [0.62, 0.56, 0.42],
        "ink_colors": [[0.38, 0.07, 0.06], [0.06, 0.16, 0.12], [0.55, 0.40, 0.12]],
        "stripe_mm": 7.0,             # mean stripe period
        "stripe_chirp": 0.3,          # relative variation of the stripe frequency across the sample
        "stripe_width": 0.22,         # raised fraction of each stripe period
        "ornament_cell_mm": 6.0,      # mean spacing of the ornaments (jittered, not periodic)
        "ornament_radius_mm": 1.6,
        "ornament_probability": 0.75,
        "emboss_mm": 0.2,
        "edge_mm": 0.25,              # width of the rounded emboss edges
        "print_shift_mm": 0.15,       # registration error between print and emboss
        "color_variation": 0.12, "large_scale_mm": 35.0,
        "micro_mm": 0.006,
        "alpha": 0.3, "alpha_ink": 0.2, "ks": 0.7,
    },
    "wood": {
        "early_color": [0.50, 0.28, 0.12],
        "late_color": [0.22, 0.09, 0.03],
        "ring_mm": 1.2,               # mean growth-ring spacing (measured in the log)
        "ring_variation": 0.35,       # relative variation of the ring spacing
        "pith_depth_mm": 22.0,        # depth of the log's axis below the board surface
        "pith_offset_mm": 18.0,       # offset of the axis across the grain from the sample centre
        "distortion_mm": 0.8,         # noise displacement of the rings
        "streak": 0.18,               # along-grain colour streaks
        "pore_depth_mm": 0.004,
        "waviness_mm": 0.003,         # clear-coat waviness
        "color_variation": 0.12, "large_scale_mm": 40.0,
        "f0": 0.05, "alpha": 0.035, "ks": 1.0,
    },
    "cloth": {
        "warp_palette": [[0.45, 0.05, 0.04], [0.05, 0.07, 0.25], [0.55, 0.48, 0.30], [0.04, 0.16, 0.07]],
        "weft_palette": [[0.60, 0.55, 0.42], [0.30, 0.04, 0.05], [0.06, 0.06, 0.08], [0.20, 0.30, 0.45]],
        "weave": "twill",             # "plain" (1/1) or "twill" (2/2)
        "pitch_mm": 0.45,             # thread spacing
        "thread_width": 0.9,          # thread width as a fraction of the pitch
        "thread_mm": 0.09,            # vertical semi-axis of a thread's cross-section
        "lift_mm": 0.045,             # how far a thread rises over / dips under a crossing
        "block_threads": 9,           # threads per colour block (each block splits into two runs)
        "meander_mm": 0.08,           # threads are not straight: displacement amplitude
        "twist": 0.35,                # brightness modulation of the ply twist
        "dye_variation": 0.25, "large_scale_mm": 30.0,
        "alpha": 0.45, "ks": 0.3, "sheen": 0.6,
    },
    "fibre": {
        "palette": [[0.70, 0.66, 0.58], [0.52, 0.38, 0.22], [0.25, 0.27, 0.36], [0.80, 0.78, 0.74]],
        "base_color": [0.05, 0.04, 0.035],
        "cell_mm": 1.5,               # strands are seeded per cell of this size
        "strands_per_cell": 9,        # mean (varies across the sample)
        "density_variation": 0.5,
        "length_mm": [2.0, 7.0],
        "radius_mm": [0.03, 0.06],
        "layer_mm": 0.12,             # spread of the strands' depths
        "curvature": 0.35,            # rad/mm, standard deviation
        "direction_spread": 0.9,      # rad, around a direction field varying across the sample
        "large_scale_mm": 25.0,
        "f0": 0.07, "alpha_t": 0.07, "alpha_b": 0.45, "alpha_base": 0.6, "ks": 1.2,
    },
}


def family_defaults(family: str) -> dict:
    """Default generator parameters of ``family`` (a fresh, JSON-serialisable dict).

    Examples
    --------
    >>> family_defaults("wood")["alpha"]
    0.035
    """
    if family not in FAMILIES:
        raise BTFValueError(f"material family {family!r}; expected one of {', '.join(FAMILIES)}")
    d = dict(_COMMON)
    d.update(_DEFAULTS[family])
    return _plain(d)


def _plain(x):
    """Deep copy with numpy scalars and tuples turned into JSON types."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x)
    return x
