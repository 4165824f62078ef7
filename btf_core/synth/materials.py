"""Procedural material families whose true ABRDF can be evaluated anywhere.

Five families stand in for the paper's Bonn materials (docs/method.md 8): ``leather``, ``wallpaper``,
``wood``, ``cloth`` and ``fibre``. Each is a deterministic function of its seed: a mesoscale height
field (mm) and per-texel reflectance parameters (albedo, GGX roughness, specular weight, sheen,
fibre tangent), built from hashed gradient noise, Worley cells, weave patterns and random strands,
with structure at scales larger than a 12.8 mm patch (so extrapolating needs more than tiling).

The ABRDF follows the convention of measured BTFs: reflected radiance for unit irradiance from a
light at normal incidence,

    ABRDF(u, v, l, o) = f_r(p, l, o) * max(0, n(p) . l) * V(p, l)  (+ a small interreflection term)

where ``p`` is the point of the height field that the view ray through the top-down position
``(u, v)`` hits first (parallax and masking), ``n(p)`` the height-field normal there and ``V`` the
soft self-shadowing of the light by the height field. A white Lambertian facet facing the light
gives ``1 / pi``. ``f_r`` is Lambert plus GGX (anisotropic GGX for ``fibre``, plus a Charlie sheen
lobe for ``cloth``).

Coordinates follow :mod:`btf_core.synth`: positions ``(u, v)`` in mm from the top-left corner of
the whole sample, ``u`` along texel columns and ``v`` along rows (down); directions in the BTF frame
``x = +u``, ``y = -v``, ``z`` = normal. Heights are in mm above the reference plane ``z = 0`` (the
mean surface), which is the plane the top-down image is rectified to: a camera looking from
direction ``o`` sees at ``(u, v)`` the surface point at ``(u + z o_x / o_z, v - z o_y / o_z)``
where ``z`` is the height there.

Everything per texel is cached on a grid (default pitch 0.05 mm) covering the sample plus a margin,
filled lazily tile by tile, and looked up bilinearly; self-shadowing uses horizon maps (the
horizon elevation along 16 azimuths, found by marching the height grid), so that a shadow test is a
lookup instead of a march per light.

Example
-------
>>> import numpy as np
>>> m = make_material("leather", seed=1, size_mm=(12.8, 12.8))
>>> u = v = np.array([3.0, 6.0])
>>> val = m.evaluate(u, v, [0.0, 0.0, 1.0], [0.3, 0.0, 0.954])
>>> val.shape, bool(np.all(val >= 0))
((2, 3), True)
"""

from __future__ import annotations

# The implementation lives in topic modules; this module is the public face:
#   defaults.py   FAMILIES, the default parameters, family_defaults
#   noise.py      hashed gradient noise, Worley cells
#   families.py   the five family generators
#   relief.py     low-frequency wrinkles, RELIEF_MAX_DEG
#   grid.py       the lazily filled grid cache (heights, parameters, horizon maps)
#   directions.py direction arguments, the lights' soft-shadow quantities
#   material.py   Material (parallax, shading, shadowing) and make_material
from .defaults import FAMILIES, family_defaults
from .material import Material, make_material
from .relief import RELIEF_MAX_DEG

__all__ = ["FAMILIES", "Material", "make_material", "family_defaults", "RELIEF_MAX_DEG"]
