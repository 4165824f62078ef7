"""A numpy forward model of Blender's Principled BSDF (Cycles, Blender 4.2 to 5.0) for the
parameters a texture-set fit uses.

What is modelled (metallic, transmission, coat, subsurface, emission 0; IOR 1.5; specular tint
white; anisotropy 0; Diffuse Roughness 0), following the layering of Cycles' ``svm/closure.h``:

* **Sheen** (optional, on top): Zeltner, Burley and Chiang's LTC sheen (*Practical Multiple-
  Scattering Sheen Using Linearly Transformed Cosines*, 2022), with the published rational fits of
  its LTC coefficients and directional albedo ``R_s(mu_v, r_s)`` (those MaterialX uses; Cycles reads
  the same quantities from its own table). It attenuates everything below by ``1 - w_s R_s``.
* **Specular**: dielectric GGX (``alpha = roughness^2``) with the Smith height-correlated masking-
  shadowing ``1 / (1 + Lambda_v + Lambda_l)``, the exact dielectric Fresnel of
  ``eta = ior_from_F0(0.04 * 2 * level)`` (Specular IOR Level; 0.5 gives IOR 1.5), and the
  multiple-scattering energy compensation of Cycles' "Multiscatter GGX":
  ``1 + F_ms (1 - E) / E`` with the single-scatter albedo ``E(mu_v, r)``, its average ``E_avg(r)``
  and ``F_ms = F_ss E_avg / (1 - F_ss (1 - E_avg))`` (Kulla and Conty 2017), ``F_ss`` the mean
  dielectric Fresnel.
* **Diffuse**: Lambert, weighted by what the specular layer leaves for the view direction:
  ``1 - (E + F_ms (1 - E)) * mix(F0, 1, s(r, mu_v, eta))``, where ``s`` is the Fresnel-weighted
  fraction of the lobe's single-scatter albedo (the quantity Cycles tabulates). This is why a
  Principled surface is not reciprocal: the diffuse weight depends on the view only.
* **Normal maps**: the specular layer uses the normal tilted just enough that the view's mirror
  direction stays above the surface (Cycles' ``ensure_valid_specular_reflection``, on by default),
  and the diffuse-type closures get Cycles' bump-terminator factor, which differs between versions
  (:func:`bump_terminator`: Blender 5.0 ``"conty"``, the default; 4.2 ``"chiang"``).

``E``, ``E_avg`` and ``s`` are tabulated on Cycles' own grids (32 x 32, 32, 16 x 16 x 16, read with
the same clamped multilinear lookup) in ``principled_tables.npz``, computed by deterministic
quadrature over the visible-normal distribution by ``bench/calibrate_principled.py``, which also
renders planes with Cycles and records how well this model predicts them
(``principled_calibration.json``; ``tests/blender/test_principled_cycles.py`` checks it on every run).
Measured on bpy 4.2.0 and 5.0.1 alike (220 planes each: roughness 0.2-0.9, Specular IOR Level 0-1,
tilted normals, 5 views, 2 lights): the mean radiance of every plane within 0.40 % without sheen
(median 0.018 %), within 3.9 % with sheen. No correction table was needed beyond the quadrature.

Convention: every value is the **ABRDF including cos(theta_light)** (what the core's BTF values
are; :mod:`btf_core.render` multiplies the cosine back in for files with the cosine flag), i.e.
reflected radiance per unit irradiance from a light facing the surface. Directions are unit vectors
in the local frame (z = the geometric normal), pointing away from the surface; the shading
normal ``normal`` is in the same frame. Values are zero when the light or the view is below the
shading normal's horizon, as in Cycles.

Example
-------
>>> import numpy as np
>>> L = np.array([[0.0, 0.0, 1.0]]); V = np.array([[0.0, 0.0, 1.0]])
>>> val = evaluate([0.8, 0.8, 0.8], 0.5, 0.5, [0.0, 0.0, 1.0], L, V)
>>> val.shape, bool(0.2 < val[0, 0] < 0.35)
((1, 3), True)
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import BTFFormatError, BTFValueError

__all__ = ["TABLES_PATH", "F0_IOR15", "tables", "eta_from_level", "fresnel_dielectric",
           "fresnel_dielectric_fss", "ggx_lambda", "ggx_d", "sheen_ltc", "lobes", "evaluate",
           "compute_tables", "lookup", "pair_cosines", "directions", "valid_reflection_normal"]

TABLES_PATH = Path(__file__).with_name("principled_tables.npz")

#: F0 of the Principled BSDF's default IOR 1.5: ((1.5 - 1) / (1.5 + 1))^2.
F0_IOR15 = 0.04

# Cycles' table grids: ggx_E 32 (roughness) x 32 (mu), ggx_Eavg 32, ggx_gen_schlick_ior_s
# 16 (roughness) x 16 (mu) x 16 (z = F0^(1/4)).
E_SIZE = 32
S_SIZE = 16

# Squared roughness (alpha^2 in Cycles' test alpha_x * alpha_y) below which Cycles treats the
# lobe as a perfect mirror that cannot be evaluated; the fit keeps roughness well above it.
ROUGHNESS_SQ_THRESH = 2e-10


# ---- lookup tables ---------------------------------------------------------------------------

@lru_cache(maxsize=1)
def tables() -> dict:
    """The precomputed tables: ``E`` (32, 32) indexed [roughness, mu], ``E_avg`` (32,),
    ``s`` (16, 16, 16) indexed [roughness, mu, z]; grids uniform on [0, 1]."""
    try:
        with np.load(TABLES_PATH) as z:
            t = {k: np.asarray(z[k], np.float64) for k in ("E", "E_avg", "s")}
    except (OSError, KeyError, ValueError) as e:
        raise BTFFormatError(f"cannot read the Principled BSDF tables ({e}); regenerate them with "
                             "python bench/calibrate_principled.py --tables-only", TABLES_PATH) from None
    if t["E"].shape != (E_SIZE, E_SIZE) or t["E_avg"].shape != (E_SIZE,) or t["s"].shape != (S_SIZE,) * 3:
        raise BTFFormatError(f"table shapes {t['E'].shape}, {t['E_avg'].shape}, {t['s'].shape}; expected "
                             f"({E_SIZE}, {E_SIZE}), ({E_SIZE},), ({S_SIZE}, {S_SIZE}, {S_SIZE})", TABLES_PATH)
    return t


def lookup(table: np.ndarray, *coords) -> np.ndarray:
    """Clamped multilinear lookup on a table sampled uniformly on [0, 1] along every axis
    (as Cycles' ``lookup_table_read_*``): ``coords`` broadcast together, one per axis."""
    coords = np.broadcast_arrays(*[np.asarray(c, np.float64) for c in coords])
    shape = coords[0].shape
    flat_table = np.ascontiguousarray(table).reshape(-1)
    strides = np.cumprod((1,) + table.shape[::-1][:-1])[::-1]
    base = np.zeros(shape, np.int64)
    frac = []
    for c, n, st in zip(coords, table.shape, strides):
        x = np.clip(c, 0.0, 1.0) * (n - 1)
        i = np.minimum(x.astype(np.int64), n - 2)
        base += i * int(st)
        frac.append(x - i)
    out = np.zeros(shape)
    for corner in range(1 << len(coords)):
        w = None
        off = 0
        for a in range(len(coords)):
            bit = (corner >> a) & 1
            off += bit * int(strides[a])
            f = frac[a] if bit else 1.0 - frac[a]
            w = f if w is None else w * f
        out += w * np.take(flat_table, base + off)
    return out


def _lookup_rows(table: np.ndarray, mu, *per_row):
    """:func:`lookup` for coordinates ``per_row`` of shape (n, 1) (roughness, z: one per texel) and
    ``mu`` (n, m): the per-texel axes are interpolated first (small (n, size) slices), then ``mu``
    along the remaining axis, with the same clamped linear rule (the fit's fast path)."""
    t = table
    n = mu.shape[0]
    sl = None
    # collapse the per-row axes one at a time: axis 0 is roughness, axis 2 (if any) z
    axes = [0] + ([2] if len(per_row) == 2 else [])
    coords = {0: per_row[0]}
    if len(per_row) == 2:
        coords[2] = per_row[1]
    sl = np.broadcast_to(t[None], (n,) + t.shape)
    for ax in sorted(axes, reverse=True):
        size = t.shape[ax]
        x = np.clip(np.asarray(coords[ax], np.float64).reshape(n), 0.0, 1.0) * (size - 1)
        i = np.minimum(x.astype(np.int64), size - 2)
        f = x - i
        a = np.take_along_axis(sl, i.reshape((n,) + (1,) * (sl.ndim - 1)), axis=ax + 1)
        b = np.take_along_axis(sl, (i + 1).reshape((n,) + (1,) * (sl.ndim - 1)), axis=ax + 1)
        fshape = (n,) + (1,) * (sl.ndim - 1)
        sl = np.squeeze(a * (1.0 - f.reshape(fshape)) + b * f.reshape(fshape), axis=ax + 1)
    size = sl.shape[1]  # (n, size_mu)
    x = np.clip(mu, 0.0, 1.0) * (size - 1)
    i = np.minimum(x.astype(np.int64), size - 2)
    f = x - i
    return np.take_along_axis(sl, i, axis=1) * (1.0 - f) + np.take_along_axis(sl, i + 1, axis=1) * f


# ---- building blocks -------------------------------------------------------------------------

def eta_from_level(level) -> np.ndarray:
    """IOR the Principled BSDF uses for Specular IOR Level ``level`` at IOR 1.5:
    ``F0 = 0.04 * 2 * level``, ``eta = (1 + sqrt F0) / (1 - sqrt F0)`` (1 at level 0)."""
    f0 = np.clip(F0_IOR15 * 2.0 * np.asarray(level, np.float64), 0.0, 0.999)
    r = np.sqrt(f0)
    return (1.0 + r) / (1.0 - r)


def fresnel_dielectric(cos_i, eta) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric of relative IOR ``eta`` > 1 at incidence
    cosine ``cos_i`` (Cycles' ``fresnel_dielectric_cos``)."""
    c = np.abs(np.asarray(cos_i, np.float64))
    g2 = np.asarray(eta, np.float64) ** 2 - 1.0 + c * c
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - c) / np.maximum(g + c, 1e-300)
    b = (c * (g + c) - 1.0) / np.maximum(c * (g - c) + 1.0, 1e-300)
    return np.where(g2 > 0, 0.5 * a * a * (1.0 + b * b), 1.0)


def fresnel_dielectric_fss(eta) -> np.ndarray:
    """Cosine-weighted hemispherical mean of the dielectric Fresnel for ``eta`` >= 1 (Kulla and
    Conty's polynomial fit, which Cycles uses)."""
    eta = np.asarray(eta, np.float64)
    return (eta - 1.0) / (4.08567 + 1.00071 * eta)


def ggx_lambda(alpha2, cos_n) -> np.ndarray:
    """Smith Lambda of GGX for squared roughness ``alpha2`` and direction cosine ``cos_n`` > 0."""
    c2 = np.maximum(np.asarray(cos_n, np.float64) ** 2, 1e-12)
    return 0.5 * (np.sqrt(1.0 + alpha2 * np.maximum(1.0 / c2 - 1.0, 0.0)) - 1.0)


def ggx_d(alpha2, cos_h) -> np.ndarray:
    """GGX normal distribution (1/sr) for squared roughness ``alpha2`` at half-vector cosine."""
    c2 = np.minimum(np.asarray(cos_h, np.float64) ** 2, 1.0)
    return alpha2 / (np.pi * ((1.0 - c2) + alpha2 * c2) ** 2)


def sheen_ltc(mu_v, roughness):
    """Zeltner et al.'s sheen: LTC coefficients ``a``, ``b`` and directional albedo ``R`` for view
    cosine ``mu_v`` and sheen roughness (the published rational and Gaussian fits)."""
    x = np.clip(np.asarray(mu_v, np.float64), 0.0, 1.0)
    y = np.clip(np.asarray(roughness, np.float64), 1e-3, 1.0)
    a = (2.58126 * x + 0.813703 * y) * y / (1.0 + 0.310327 * x * x + 2.60994 * x * y)
    b = np.sqrt(1.0 - x) * (y - 1.0) * y ** 3 / (0.0000254053 + 1.71228 * x - 1.71506 * x * y + 1.34174 * y * y)
    s = y * (0.0206607 + 1.58491 * y) / (0.0379424 + y * (1.32227 + y))
    m = y * (-0.193854 + y * (-1.14885 + y * (1.7932 - 0.95943 * y * y))) / (0.046391 + y)
    o = y * (0.000654023 + (-0.0207818 + 0.119681 * y) * y) / (1.26264 + y * (-1.92021 + y))
    R = np.exp(-0.5 * ((x - m) / s) ** 2) / (s * np.sqrt(2.0 * np.pi)) + o
    return a, b, np.clip(R, 0.0, 1.0)


#: Blender's bump-terminator term on the diffuse-type closures (diffuse, sheen) under a normal
#: map: "conty" (Conty Estevez et al.'s GGX shadowing, Blender 5.0) or "chiang" (Chiang, Li and
#: Burley's smoothing, Blender 4.2); None leaves it out.
BUMP_TERMINATOR = "conty"
BUMP_TERMINATORS = ("conty", "chiang", None)


def bump_terminator(n_dot_l, l_z, n_z, kind=BUMP_TERMINATOR) -> np.ndarray:
    """The factor Cycles applies to diffuse-type closures whose normal ``n`` is not the surface's
    (+z): ``n_dot_l``, ``l_z`` (the light's cosine with +z) and ``n_z`` broadcast together."""
    nl = np.asarray(n_dot_l, np.float64)
    lz = np.asarray(l_z, np.float64)
    nz = np.asarray(n_z, np.float64)
    if kind is None:
        return np.ones(np.broadcast(nl, lz, nz).shape)
    if kind == "chiang":
        g = lz / np.where(np.abs(nl * nz) > 1e-12, nl * nz, 1e-12)
        out = np.where(g >= 1.0, 1.0, np.where(g < 0.0, 0.0, -g ** 3 + g * g + g))
        return np.where(nz >= 1.0, 1.0, out)
    if kind == "conty":
        cos_d = np.clip(np.abs(nz), 1e-6, 1.0)
        a2 = np.clip(0.125 * (1.0 / cos_d ** 2 - 1.0), 0.0, 1.0)
        g1 = 1.0 / (1.0 + ggx_lambda(a2, np.maximum(np.abs(lz), 1e-6)))
        out = np.where(np.abs(lz) < 1e-6, 0.0, g1)
        return np.where(cos_d >= 1.0, 1.0, out)
    raise BTFValueError(f"bump terminator {kind!r}; expected one of {BUMP_TERMINATORS}")


# ---- the model -------------------------------------------------------------------------------

def lobes(n_dot_l, n_dot_v, n_dot_h, h_dot_v, roughness, level, *, l_dot_t=None, l_dot_b=None,
          sheen_weight=None, sheen_roughness=0.5, s_dot_l=None, s_dot_v=None, s_dot_h=None,
          l_z=None, n_z=None, bump=BUMP_TERMINATOR):
    """The model split by what multiplies the base colour: ``value_c = base_c * P + Q``.

    Parameters
    ----------
    n_dot_l, n_dot_v, n_dot_h : arrays (broadcast together)
        Cosines of the light, the view and the half vector with the shading normal.
    h_dot_v : array
        Cosine between the half vector and the view (the Fresnel angle).
    roughness, level : arrays
        Principled Roughness (``alpha = roughness^2``) and Specular IOR Level.
    l_dot_t, l_dot_b : arrays, needed with sheen
        The light direction's components along ``T = normalize(v - n (n . v))`` and ``B = n x T``.
    sheen_weight : array or None
        Sheen Weight (white Sheen Tint); None or 0: no sheen layer.
    sheen_roughness : float or array
        Sheen Roughness.
    s_dot_l, s_dot_v, s_dot_h : arrays, optional
        The same cosines with the specular layer's normal (:func:`valid_reflection_normal`);
        default: the shading normal's.
    l_z, n_z : arrays, optional
        The light's and the shading normal's z (cosines with the surface normal), for the bump
        terminator term of the diffuse-type closures; default: none applied.
    bump : "conty" (Blender 5.0), "chiang" (Blender 4.2) or None; see :func:`bump_terminator`.

    Returns
    -------
    P, Q : ndarrays
        ABRDF (including cos theta_light) per unit base colour, and the base-colour-independent
        part (specular and sheen); 1/sr.
    """
    nl = np.asarray(n_dot_l, np.float64)
    nv = np.asarray(n_dot_v, np.float64)
    sl = nl if s_dot_l is None else np.asarray(s_dot_l, np.float64)
    sv = nv if s_dot_v is None else np.asarray(s_dot_v, np.float64)
    sh = n_dot_h if s_dot_h is None else s_dot_h
    r = np.clip(np.asarray(roughness, np.float64), 0.0, 1.0)
    lev = np.maximum(np.asarray(level, np.float64), 0.0)
    t = tables()
    alpha2 = np.maximum(r ** 4, 1e-12)
    valid = nl > 0  # Cycles' diffuse and sheen test the light only
    s_valid = (sl > 0) & (sv > 0)
    mu = np.clip(sv, 0.0, 1.0)  # the specular layer's view cosine

    eta = eta_from_level(lev)
    f0 = ((eta - 1.0) / (eta + 1.0)) ** 2
    z = np.sqrt(np.sqrt(f0))
    rows = mu.ndim == 2 and np.ndim(r) == 2 and np.shape(r)[1] == 1 and np.shape(r)[0] == mu.shape[0] \
        and np.shape(z) == np.shape(r)
    if rows:  # one roughness and level per row (texel): interpolate their axes once per texel
        E = np.maximum(_lookup_rows(t["E"], mu, r), 1e-6)
        s = _lookup_rows(t["s"], mu, r, z)
    else:
        E = np.maximum(lookup(t["E"], r, mu), 1e-6)
        s = lookup(t["s"], r, mu, z)
    E_avg = lookup(t["E_avg"], r)
    fss = fresnel_dielectric_fss(eta)
    fms = fss * E_avg / (1.0 - fss * (1.0 - E_avg))
    F = fresnel_dielectric(h_dot_v, eta)
    lam = ggx_lambda(alpha2, np.maximum(sv, 1e-6)) + ggx_lambda(alpha2, np.maximum(sl, 1e-6))
    spec = (1.0 + fms * (1.0 - E) / E) * F * ggx_d(alpha2, sh) / (4.0 * np.maximum(sv, 1e-6)) / (1.0 + lam)
    albedo = (E + fms * (1.0 - E)) * (f0 + (1.0 - f0) * s)
    has_spec = lev > 0  # Cycles skips the layer when the adjusted IOR is 1
    spec = np.where(has_spec & s_valid, spec, 0.0)
    w_diffuse = np.where(has_spec & (sv > 0), np.clip(1.0 - albedo, 0.0, 1.0), 1.0)
    bt = 1.0 if (l_z is None or n_z is None) else bump_terminator(nl, l_z, n_z, bump)
    P = np.where(valid, bt * w_diffuse * np.maximum(nl, 0.0) / np.pi, 0.0)
    Q = spec
    if sheen_weight is not None and np.any(np.asarray(sheen_weight) > 0):
        # Cycles sets the sheen layer up only for views above the shading normal's horizon
        if l_dot_t is None or l_dot_b is None:
            raise BTFValueError("lobes: sheen needs the light's tangent components l_dot_t and l_dot_b")
        sw = np.maximum(np.asarray(sheen_weight, np.float64), 0.0)
        a, b, R = sheen_ltc(np.clip(nv, 0.0, 1.0), sheen_roughness)
        len2 = (a * l_dot_t + b * nl) ** 2 + (a * l_dot_b) ** 2 + nl ** 2
        sheen = R * np.maximum(nl, 0.0) * (a / np.maximum(len2, 1e-30)) ** 2 / np.pi
        on = nv > 0
        keep = np.where(on, np.clip(1.0 - sw * R, 0.0, 1.0), 1.0)
        P = keep * P
        Q = keep * Q + np.where(valid & on, bt * sw * sheen, 0.0)
    return P, Q


def valid_reflection_normal(normal, view) -> np.ndarray:
    """The normal Cycles' specular layer uses (``ensure_valid_specular_reflection`` with the
    geometric normal +z, as under the material's default Bump Map Correction): the shading normal
    tilted towards +z just enough that the view's mirror direction stays above the surface.

    ``normal``, ``view`` : (..., 3) unit vectors in the local frame (broadcast). Returns (..., 3)."""
    n, v = np.broadcast_arrays(np.asarray(normal, np.float64), np.asarray(view, np.float64))
    nv = np.sum(n * v, axis=-1)
    rz = 2.0 * nv * n[..., 2] - v[..., 2]
    iz = v[..., 2]
    thr = np.minimum(0.9 * iz, 0.01)
    bad = rz < thr
    if not np.any(bad):
        return n
    X = n.copy()
    X[..., 2] = 0.0
    xl = np.linalg.norm(X, axis=-1, keepdims=True)
    X = np.where(xl > 1e-12, X / np.maximum(xl, 1e-300), n)
    ix = np.sum(v * X, axis=-1)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * thr)
    c = (thr + iz) ** 2
    root = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    nz2 = np.where(ix < 0, 0.25 * (b + root), 0.25 * (b - root)) / np.maximum(a, 1e-300)
    nx = np.sqrt(np.maximum(1.0 - nz2, 0.0))
    nz = np.sqrt(np.maximum(nz2, 0.0))
    fixed = nx[..., None] * X + nz[..., None] * np.array([0.0, 0.0, 1.0])
    return np.where(bad[..., None], fixed, n)


def directions(normal, light, view):
    """The cosines :func:`lobes` takes, from a shading normal (..., 3) and light and view
    directions (..., 3) (all broadcast): dict of arrays. The specular cosines (``s_*``) use
    :func:`valid_reflection_normal`, the diffuse and sheen ones the shading normal."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    L = np.asarray(light, np.float64)
    V = np.asarray(view, np.float64)
    H = L + V
    H = H / np.maximum(np.linalg.norm(H, axis=-1, keepdims=True), 1e-300)
    nl = np.sum(n * L, axis=-1)
    nv = np.sum(n * V, axis=-1)
    ns = valid_reflection_normal(n, V)
    T = V - n * nv[..., None]
    tl = np.linalg.norm(T, axis=-1, keepdims=True)
    # at normal incidence any tangent does: the sheen lobe is then rotationally symmetric
    fallback = np.broadcast_to(np.cross(n, [0.0, 1.0, 0.0]) + np.cross(n, [1.0, 0.0, 0.0]) * 1e-3, T.shape)
    T = np.where(tl > 1e-9, T / np.maximum(tl, 1e-300), fallback / np.linalg.norm(fallback, axis=-1, keepdims=True))
    B = np.cross(n, T)
    return {"n_dot_l": nl, "n_dot_v": nv, "n_dot_h": np.sum(n * H, axis=-1), "h_dot_v": np.sum(H * V, axis=-1),
            "l_dot_t": np.sum(L * T, axis=-1), "l_dot_b": np.sum(L * B, axis=-1),
            "s_dot_l": np.sum(ns * L, axis=-1), "s_dot_v": np.sum(ns * V, axis=-1), "s_dot_h": np.sum(ns * H, axis=-1),
            "l_z": np.broadcast_to(L[..., 2], nl.shape), "n_z": np.broadcast_to(n[..., 2], nl.shape)}


def pair_cosines(normals, light, view, *, sheen: bool = False) -> dict:
    """:func:`directions` for n normals (n, 3) against m (light, view) pairs (m, 3): (n, m) arrays,
    by matrix products (the fit's inner loop). The specular layer's normal is corrected only where
    Cycles would correct it."""
    N = np.asarray(normals, np.float64)
    N = N / np.linalg.norm(N, axis=1, keepdims=True)
    L = np.asarray(light, np.float64)
    V = np.asarray(view, np.float64)
    H = L + V
    H = H / np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-300)
    nl, nv, nh = N @ L.T, N @ V.T, N @ H.T
    hv = np.broadcast_to(np.sum(H * V, axis=1)[None, :], nl.shape)
    out = {"n_dot_l": nl, "n_dot_v": nv, "n_dot_h": nh, "h_dot_v": hv, "s_dot_l": nl, "s_dot_v": nv, "s_dot_h": nh,
           "l_z": np.broadcast_to(L[None, :, 2], nl.shape), "n_z": np.broadcast_to(N[:, None, 2], nl.shape)}
    iz = V[None, :, 2]
    bad = 2.0 * nv * N[:, None, 2] - iz < np.minimum(0.9 * iz, 0.01)
    if bad.any():
        i, j = np.nonzero(bad)
        ns = valid_reflection_normal(N[i], V[j])
        out["s_dot_l"], out["s_dot_v"], out["s_dot_h"] = nl.copy(), nv.copy(), nh.copy()
        out["s_dot_l"][i, j] = np.sum(ns * L[j], axis=1)
        out["s_dot_v"][i, j] = np.sum(ns * V[j], axis=1)
        out["s_dot_h"][i, j] = np.sum(ns * H[j], axis=1)
    if sheen:
        # T = (v - n (n.v)) / |...|, B = n x T: l.T = (l.v - (n.l)(n.v)) / s, l.B = n.(v x l) / s
        sn = np.sqrt(np.maximum(1.0 - nv * nv, 0.0))
        lv = np.sum(L * V, axis=1)[None, :]
        ok = sn > 1e-9
        sn = np.where(ok, sn, 1.0)
        out["l_dot_t"] = np.where(ok, (lv - nl * nv) / sn, 0.0)
        out["l_dot_b"] = np.where(ok, (N @ np.cross(V, L).T) / sn, 0.0)
    else:
        out["l_dot_t"] = out["l_dot_b"] = None
    return out


def evaluate(base_color, roughness, level, normal, light, view, *, sheen_weight=None, sheen_roughness=0.5,
             bump=BUMP_TERMINATOR):
    """The Principled BSDF's ABRDF including ``cos theta_light``: (..., 3), 1/sr.

    Parameters
    ----------
    base_color : (..., 3) linear RGB.
    roughness, level : (...) Roughness and Specular IOR Level.
    normal : (..., 3) shading normal in the local frame (normalised here).
    light, view : (..., 3) unit directions towards the light and the viewer, local frame.
    sheen_weight, sheen_roughness : optional sheen layer (white tint).
    bump : the bump terminator of the Blender version to match (:func:`bump_terminator`).

    All arguments broadcast against each other (e.g. parameters (n, 1, ...) against
    directions (1, m, 3)).
    """
    d = directions(normal, light, view)
    P, Q = lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], roughness, level,
                 l_dot_t=d["l_dot_t"], l_dot_b=d["l_dot_b"], sheen_weight=sheen_weight,
                 sheen_roughness=sheen_roughness, s_dot_l=d["s_dot_l"], s_dot_v=d["s_dot_v"], s_dot_h=d["s_dot_h"],
                 l_z=d["l_z"], n_z=d["n_z"], bump=bump)
    return np.asarray(base_color, np.float64) * P[..., None] + Q[..., None]


# ---- table construction (bench/calibrate_principled.py) --------------------------------------

def _vndf_quadrature(alpha, mu, n: int):
    """Half vectors (..., n*n, 3) of a midpoint grid through Heitz's (2018) visible-normal sampling
    map for the view (sqrt(1 - mu^2), 0, mu), and the matching reflected light directions."""
    a = np.asarray(alpha, np.float64)[..., None]
    m = np.asarray(mu, np.float64)[..., None]
    u = (np.arange(n) + 0.5) / n
    u1, u2 = (g.reshape(-1) for g in np.meshgrid(u, u, indexing="ij"))
    vx, vz = np.sqrt(1.0 - m * m), m
    # stretched view; with vy = 0 the basis is T1 = (0, 1, 0), T2 = Vh x T1
    hx, hz = a * vx, vz
    hn = np.sqrt(hx * hx + hz * hz)
    hx, hz = hx / hn, hz / hn
    rr = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    t1 = rr * np.cos(phi)
    t2 = rr * np.sin(phi)
    sw = 0.5 * (1.0 + hz)
    t2 = (1.0 - sw) * np.sqrt(np.maximum(1.0 - t1 * t1, 0.0)) + sw * t2
    t3 = np.sqrt(np.maximum(1.0 - t1 * t1 - t2 * t2, 0.0))
    # T2 = Vh x (0,1,0) = (-hz, 0, hx)
    Nx = -t2 * hz + t3 * hx
    Ny = t1 + 0 * hx
    Nz = t2 * hx + t3 * hz
    H = np.stack([a * Nx, a * Ny, np.maximum(Nz, 0.0)], axis=-1)
    H /= np.linalg.norm(H, axis=-1, keepdims=True)
    V = np.stack(np.broadcast_arrays(vx, 0 * vx, vz), axis=-1)
    vh = np.sum(V * H, axis=-1)
    L = 2.0 * vh[..., None] * H - V
    return H, L, vh


def compute_tables(n: int = 128) -> dict:
    """``E``, ``E_avg`` and ``s`` by deterministic quadrature (an n x n midpoint grid through the
    visible-normal sampling map; the estimator of the albedo is G2 / G1(v), exact for a mirror).

    ``E(r, mu)``: directional albedo of single-scatter GGX with F = 1; ``E_avg(r) = 2 int E mu dmu``;
    ``s(r, mu, z)``: the albedo with the Fresnel remapped to [0, 1] (``(F - F0) / (1 - F0)``, F0 = z^4)
    divided by the albedo with F = 1."""
    def albedo(r, mu, eta=None):
        alpha = np.maximum(np.asarray(r, np.float64) ** 2, 1e-4)
        mu = np.maximum(np.asarray(mu, np.float64), 1e-4)
        H, L, vh = _vndf_quadrature(alpha, mu, n)
        a2 = (alpha ** 2)[..., None]
        lz = L[..., 2]
        g1v = 1.0 / (1.0 + ggx_lambda(a2, mu[..., None]))
        g2 = 1.0 / (1.0 + ggx_lambda(a2, mu[..., None]) + ggx_lambda(a2, np.maximum(lz, 1e-9)))
        w = np.where(lz > 0, g2 / g1v, 0.0)
        plain = w.mean(axis=-1)
        if eta is None:
            return plain
        eta = np.asarray(eta, np.float64)[..., None]
        f0 = ((eta - 1) / (eta + 1)) ** 2
        sr = np.clip((fresnel_dielectric(vh, eta) - f0) / (1.0 - f0), 0.0, 1.0)
        return (w * sr).mean(axis=-1) / np.maximum(plain, 1e-12)

    g = np.linspace(0.0, 1.0, E_SIZE)
    R, M = np.meshgrid(g, g, indexing="ij")
    E = albedo(R, M)
    # E_avg from a fine Gauss-Legendre rule in mu rather than the coarse table
    x, w = np.polynomial.legendre.leggauss(48)
    mu = 0.5 * (x + 1.0)
    Ef = albedo(g[:, None] + 0 * mu, mu[None, :] + 0 * g[:, None])
    E_avg = np.sum(Ef * (mu * w)[None, :], axis=1)  # 2 int E mu dmu with dmu = dx / 2
    gs = np.linspace(0.0, 1.0, S_SIZE)
    Rs, Ms, Zs = np.meshgrid(gs, gs, gs, indexing="ij")
    f0 = np.minimum(Zs ** 4, 0.999)
    eta = (1.0 + np.sqrt(f0)) / (1.0 - np.sqrt(f0))
    eta = np.maximum(eta, 1.0 + 1e-6)
    s = np.empty(Rs.shape)
    for i in range(S_SIZE):  # one roughness slice at a time bounds the temporaries
        s[i] = albedo(Rs[i], Ms[i], eta[i])
    return {"E": np.clip(E, 0.0, 1.0), "E_avg": np.clip(E_avg, 0.0, 1.0), "s": np.clip(s, 0.0, 1.0)}
