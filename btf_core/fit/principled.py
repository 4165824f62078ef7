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

For the fit (:mod:`.fit`), :func:`pair_geometry` and :func:`geometry_lobes` compute the same
model split into its material-independent part, once per normal, and the rest, per roughness,
level and sheen weight, optionally in single precision and with the exact derivatives with respect
to those and to the normal's slopes (``tests/test_fit.py`` checks both against :func:`lobes` and
central differences).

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
from ..util import matmul_rows

__all__ = ["TABLES_PATH", "F0_IOR15", "tables", "eta_from_level", "fresnel_dielectric",
           "fresnel_dielectric_fss", "ggx_lambda", "ggx_d", "sheen_ltc", "lobes", "evaluate",
           "compute_tables", "lookup", "pair_cosines", "directions", "valid_reflection_normal",
           "PairGeometry", "pair_geometry", "geometry_lobes", "LEVEL_DERIVATIVE_MIN"]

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


def _real(x) -> np.ndarray:
    """``x`` as a float array: single precision stays single (the fit's fast path), anything else double."""
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def ggx_lambda(alpha2, cos_n) -> np.ndarray:
    """Smith Lambda of GGX for squared roughness ``alpha2`` and direction cosine ``cos_n`` > 0."""
    c2 = np.maximum(_real(cos_n) ** 2, 1e-12)
    return 0.5 * (np.sqrt(1.0 + alpha2 * np.maximum(1.0 / c2 - 1.0, 0.0)) - 1.0)


def ggx_d(alpha2, cos_h) -> np.ndarray:
    """GGX normal distribution (1/sr) for squared roughness ``alpha2`` at half-vector cosine."""
    c2 = np.minimum(np.asarray(cos_h, np.float64) ** 2, 1.0)
    return alpha2 / (np.pi * ((1.0 - c2) + alpha2 * c2) ** 2)


def sheen_ltc(mu_v, roughness):
    """Zeltner et al.'s sheen: LTC coefficients ``a``, ``b`` and directional albedo ``R`` for view
    cosine ``mu_v`` and sheen roughness (the published rational and Gaussian fits)."""
    x = np.clip(_real(mu_v), 0.0, 1.0)
    y = np.clip(np.asarray(roughness, np.float64), 1e-3, 1.0)
    if y.ndim == 0:  # a Python float keeps single-precision cosines single
        y = float(y)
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
    nl, lz, nz = _real(n_dot_l), _real(l_z), _real(n_z)
    if kind is None:
        return np.ones(np.broadcast(nl, lz, nz).shape, np.result_type(nl, lz, nz))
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


def _unit_pairs(normals, light, view):
    """Unit normals (n, 3), lights and views (m, 3) in double precision and the pairs' half vectors (m, 3)."""
    N = np.asarray(normals, np.float64)
    N = N / np.linalg.norm(N, axis=1, keepdims=True)
    L = np.asarray(light, np.float64)
    V = np.asarray(view, np.float64)
    H = L + V
    return N, L, V, H / np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-300)


def pair_cosines(normals, light, view, *, sheen: bool = False) -> dict:
    """:func:`directions` for n normals (n, 3) against m (light, view) pairs (m, 3): (n, m) arrays,
    by matrix products (the fit's inner loop). The specular layer's normal is corrected only where
    Cycles would correct it."""
    N, L, V, H = _unit_pairs(normals, light, view)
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


# ---- the fit's fast path: the geometry once per normal, the lobes and their derivatives per material

#: Largest derivative of a corrected specular cosine with respect to a slope that :func:`pair_geometry`
#: keeps; beyond it (the correction's singular points) the derivative is taken as 0.
CORRECTED_DERIVATIVE_MAX = 1e6

#: Specular IOR Level below which :func:`geometry_lobes` takes the level derivatives at this level:
#: at 0 the layer is absent and its derivatives (through ``sqrt(F0)``) are infinite, while the fit
#: needs the slope of the layer appearing (the right derivative).
LEVEL_DERIVATIVE_MIN = 1e-4


class PairGeometry:
    """What :func:`lobes` computes from n shading normals against m (light, view) pairs that does not
    depend on the material: built once per normal by :func:`pair_geometry`, then reused by
    :func:`geometry_lobes` for every roughness, level and sheen weight the fit tries.

    Attributes, (n, m) arrays of ``dtype`` unless noted: ``p_geo`` the diffuse lobe per unit weight
    (``bt max(n.l, 0) / pi`` where the light is above the shading horizon, 1/sr); ``s_valid``,
    ``sv_pos`` (bool) the specular layer's light and view above its normal, its view above;
    ``svm``, ``slm`` the specular layer's view and light cosines (at least 1e-6), ``inv4sv``
    ``1 / (4 svm)``; ``tan2_v``, ``tan2_l`` the squared tangents Smith's Lambda takes; ``sh``, ``c2h``
    and ``s2h`` the half vector's cosine and its squared cosine and sine (GGX D; the sine from double
    precision, so that sharp highlights keep their peak in single precision); ``hv`` (1, m) the
    Fresnel cosine; ``idx_E``, ``f_E``, ``idx_s``, ``f_s`` (int64, float) the view cosine's flat cell
    index into per-row table slices (row * size + cell) and its fraction, on the 32- and 16-point
    grids; with sheen, ``sheen_R`` (albedo, 0 where the view is below the horizon) and ``sheen_S``
    (the lobe including the bump terminator, 0 where Cycles skips it).

    With ``slopes`` (the normal as ``normalize(sx, sy, 1)``), also their derivatives with respect
    to (sx, sy), (2, n, m) each: ``d_sv``, ``d_sl``, ``d_sh`` of the specular cosines, ``d_p_geo``
    and, with sheen, ``d_sheen_R`` and ``d_sheen_S``; else None."""

    PER_ROW = ("p_geo", "s_valid", "sv_pos", "svm", "slm", "inv4sv", "tan2_v", "tan2_l", "sh", "c2h", "s2h",
               "idx_E", "f_E", "idx_s", "f_s", "sheen_R", "sheen_S")
    PER_ROW_2 = ("d_sv", "d_sl", "d_sh", "d_p_geo", "d_sheen_R", "d_sheen_S")

    def __init__(self, n, m, dtype, **arrays):
        self.n, self.m, self.dtype = int(n), int(m), np.dtype(dtype)
        for k in ("sheen_R", "sheen_S") + self.PER_ROW_2:
            setattr(self, k, None)
        self.__dict__.update(arrays)

    @property
    def slopes(self) -> bool:
        return self.d_sv is not None

    def take(self, rows) -> "PairGeometry":
        """The geometry of rows ``rows`` (int array) only; the flat table indices are renumbered."""
        rows = np.asarray(rows, np.int64)
        out = {k: (None if getattr(self, k) is None else getattr(self, k)[rows]) for k in self.PER_ROW}
        out.update({k: (None if getattr(self, k) is None else getattr(self, k)[:, rows]) for k in self.PER_ROW_2})
        k = np.arange(rows.size)[:, None]
        for name, size in (("idx_E", E_SIZE), ("idx_s", S_SIZE)):
            out[name] = out[name] - (rows[:, None] - k) * size
        return PairGeometry(rows.size, self.m, self.dtype, hv=self.hv, **out)


def _corrected_cosines(N, L, V, H, i, j, slopes=False):
    """:func:`valid_reflection_normal` of normals ``N[i]`` (n, 3) for views ``V[j]`` (m, 3), and its
    cosines with ``L[j]``, ``V[j]``, ``H[j]`` (k,) each: the same arithmetic on components, which
    is several times faster than on (k, 3) rows for the many pairs of a steep normal.

    With ``slopes``, also the cosines' derivatives (2, k) with respect to the slopes (sx, sy) of
    ``N = normalize(sx, sy, 1)``, each, None where the normal is not corrected. The corrected normal
    depends on the normal's azimuth phi only (its tilt is set by the view): d/ds = d/dphi dphi/ds."""
    nx, ny, nz = N[i, 0], N[i, 1], N[i, 2]
    vx, vy, vz = V[j, 0], V[j, 1], V[j, 2]
    nv = nx * vx + ny * vy + nz * vz
    thr = np.minimum(0.9 * vz, 0.01)
    bad = 2.0 * nv * nz - vz < thr
    xl = np.hypot(N[:, 0], N[:, 1])
    flat = xl <= 1e-12  # no tangential part: valid_reflection_normal keeps n itself as X
    xs = np.where(flat, 1.0, xl)
    Xx = np.where(flat, N[:, 0], N[:, 0] / xs)[i]
    Xy = np.where(flat, N[:, 1], N[:, 1] / xs)[i]
    Xz = np.where(flat, N[:, 2], 0.0)[i]
    ix = vx * Xx + vy * Xy + vz * Xz
    a = ix * ix + vz * vz
    b = 2.0 * (a + vz * thr)
    c = (thr + vz) ** 2
    root = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    sign = np.where(ix < 0, 1.0, -1.0)
    num = b + sign * root
    am = np.maximum(a, 1e-300)
    nz2 = 0.25 * num / am
    sx = np.sqrt(np.maximum(1.0 - nz2, 0.0))
    sz = np.sqrt(np.maximum(nz2, 0.0))
    mx = np.where(bad, sx * Xx, nx)
    my = np.where(bad, sx * Xy, ny)
    mz = np.where(bad, sx * Xz + sz, nz)
    cos = tuple(mx * D[j, 0] + my * D[j, 1] + mz * D[j, 2] for D in (L, V, H))
    if not slopes:
        return cos
    # d/dphi of X = (cos phi, sin phi, 0) is (-X_y, X_x, 0); then ix, a, b, the root, nz2
    dix = -vx * Xy + vy * Xx
    da = 2.0 * ix * dix
    dnum = 2.0 * da + sign * 2.0 * (b - c) * da / np.maximum(root, 1e-300)
    dnz2 = 0.25 * (dnum * am - num * da) / (am * am)
    dsx = -0.5 * dnz2 / np.maximum(sx, 1e-12)
    dsz = 0.5 * dnz2 / np.maximum(sz, 1e-12)
    dmx, dmy, dmz = dsx * Xx - sx * Xy, dsx * Xy + sx * Xx, dsz
    # phi = atan2(sy, sx), sx = N_x / N_z: dphi/dsx = -N_y N_z / xl^2, dphi/dsy = N_x N_z / xl^2
    xl2 = np.maximum(xl * xl, 1e-300)[i]
    dphi = np.stack([-ny * nz / xl2, nx * nz / xl2])
    dcos = tuple(np.where(bad & ~flat[i], (dmx * D[j, 0] + dmy * D[j, 1] + dmz * D[j, 2]) * dphi, np.nan)
                 for D in (L, V, H))
    return cos, dcos, bad & ~flat[i]


def _bump_terminator_dn(nl, lz, nz, kind):
    """Partial derivatives of :func:`bump_terminator` with respect to ``n_dot_l`` and ``n_z``
    (broadcast shapes; zero where the factor is clamped)."""
    if kind is None:
        zero = np.zeros(np.broadcast(nl, lz, nz).shape, nl.dtype)
        return zero, zero
    if kind == "chiang":
        prod = nl * nz
        okp = np.abs(prod) > 1e-12
        g = lz / np.where(okp, prod, 1e-12)
        dg = np.where((g >= 0.0) & (g < 1.0) & (nz < 1.0) & okp, -3.0 * g * g + 2.0 * g + 1.0, 0.0) * -g
        return dg / np.where(nl != 0, nl, 1.0), dg / np.where(nz != 0, nz, 1.0)
    if kind == "conty":
        cos_d = np.clip(np.abs(nz), 1e-6, 1.0)
        raw = 0.125 * (1.0 / cos_d ** 2 - 1.0)
        a2 = np.clip(raw, 0.0, 1.0)
        lzc = np.maximum(np.abs(lz), 1e-6)
        t2 = np.maximum(1.0 / np.maximum(lzc * lzc, 1e-12) - 1.0, 0.0)
        q = np.sqrt(1.0 + a2 * t2)
        g1 = 2.0 / (1.0 + q)
        da2 = np.where((raw > 0.0) & (raw < 1.0) & (cos_d < 1.0), -0.25 / cos_d ** 3 * np.sign(nz), 0.0)
        dnz = np.where(np.abs(lz) < 1e-6, 0.0, -0.25 * g1 * g1 * t2 / q * da2)
        return np.zeros_like(dnz), dnz
    raise BTFValueError(f"bump terminator {kind!r}; expected one of {BUMP_TERMINATORS}")


def _sheen_ltc_rows(x, y: float, derivatives: bool = False):
    """:func:`sheen_ltc` for view cosines ``x`` in [0, 1] (any float dtype, kept) at one sheen
    roughness ``y``, with the scalar coefficients folded first (the fit's fast path: a few passes
    over the arrays per quantity); with ``derivatives`` also d/dx of ``a``, ``b`` and ``R`` (zero
    where R is clipped)."""
    y = min(max(float(y), 1e-3), 1.0)
    na = 2.58126 * y * x + 0.813703 * y * y
    da = (0.310327 * x + 2.60994 * y) * x + 1.0
    a = na / da
    sq = np.sqrt(1.0 - x)
    kb = (y - 1.0) * y ** 3
    b1c, b0c = 1.71228 - 1.71506 * y, 0.0000254053 + 1.34174 * y * y
    db = b1c * x + b0c
    b = sq * kb / db
    s = y * (0.0206607 + 1.58491 * y) / (0.0379424 + y * (1.32227 + y))
    m = y * (-0.193854 + y * (-1.14885 + y * (1.7932 - 0.95943 * y * y))) / (0.046391 + y)
    o = y * (0.000654023 + (-0.0207818 + 0.119681 * y) * y) / (1.26264 + y * (-1.92021 + y))
    u = (x - m) * (1.0 / s)
    gauss = np.exp(u * u * -0.5) * (1.0 / (s * np.sqrt(2.0 * np.pi)))
    R_raw = gauss + o
    R = np.clip(R_raw, 0.0, 1.0)
    if not derivatives:
        return a, b, R
    a1 = (2.58126 * y * da - na * (0.620654 * x + 2.60994 * y)) / (da * da)
    sqg = np.maximum(sq, 1e-3)  # b ~ sqrt(1 - x): its slope is infinite at normal view
    b1 = (-0.5 / sqg * db - sq * b1c) * kb / (db * db)
    R1 = np.where((R_raw > 0.0) & (R_raw < 1.0), u * gauss * (-1.0 / s), 0.0)
    return a, b, R, a1, b1, R1


def _sheen_lobe(Nd, lv, vxl, nl, nv, bt, valid, sheen_roughness, dbt_nl=None, dbt_nz=None, derivatives=False):
    """The sheen layer's albedo R and lobe S (n, m) of normals ``Nd`` (n, 3) with cosines ``nl``,
    ``nv`` (n, m); ``lv`` (1, m) = l.v, ``vxl`` (m, 3) = v x l; as :func:`lobes` sets them up.

    With ``derivatives`` (and the bump terminator's partials ``dbt_nl`` (None: zero), ``dbt_nz``),
    also the partial derivatives of (R, S) with respect to n.l, n.v, n.(v x l) and n_z: ``dR_nv``,
    ``dS_nl``, ``dS_nv``, ``dS_nc``, ``dS_nz`` (n, m), after the values (the jump where the view
    crosses the horizon, where Cycles switches the layer off, is left out)."""
    # T = (v - n (n.v)) / |...|, B = n x T: l.T = (l.v - (n.l)(n.v)) / s, l.B = n.(v x l) / s
    sn = np.sqrt(np.maximum(1.0 - nv * nv, 0.0))
    ok = sn > 1e-9
    inv_sn = np.where(ok, 1.0 / np.where(ok, sn, 1.0), 0.0)
    lt = (lv - nl * nv) * inv_sn
    lb = matmul_rows(Nd, vxl) * inv_sn
    x = np.clip(nv, 0.0, 1.0)
    ltc = _sheen_ltc_rows(x, sheen_roughness, derivatives)
    a, b, R = ltc[:3]
    p, q = a * lt + b * nl, a * lb
    len2 = np.maximum(p * p + q * q + nl * nl, 1e-30)
    ratio = a / len2
    per_R = np.maximum(nl, 0.0) * (ratio * ratio) * (1.0 / np.pi)
    lobe = R * per_R
    on = nv > 0
    kbt = np.where(valid & on, bt, 0.0)  # the bump terminator where Cycles evaluates the lobe, else 0
    out = (np.where(on, R, 0.0), kbt * lobe)
    if not derivatives:
        return out
    inside = on & (nv < 1.0)
    a1, b1, R1 = (np.where(inside, v, 0.0) for v in ltc[3:])
    inv_sn2 = inv_sn * inv_sn
    dlen_nl = 2.0 * p * (b - a * nv * inv_sn) + 2.0 * nl
    dlen_nv = (2.0 * p * (a1 * lt + a * (lt * nv * inv_sn2 - nl * inv_sn) + b1 * nl)
               + 2.0 * q * (a1 * lb + a * lb * nv * inv_sn2))
    dlen_nc = 2.0 * q * a * inv_sn
    two_lobe_len = 2.0 * lobe / len2
    dS_nl = kbt * (np.where(nl > 0, R * (ratio * ratio) * (1.0 / np.pi), 0.0) - two_lobe_len * dlen_nl)
    if dbt_nl is not None:
        dS_nl += np.where(valid & on, lobe * dbt_nl, 0.0)
    dS_nv = kbt * (R1 * per_R + lobe * 2.0 * a1 / a - two_lobe_len * dlen_nv)
    dS_nc = kbt * (-two_lobe_len * dlen_nc)
    dS_nz = np.where(valid & on, lobe, 0.0) * dbt_nz
    return out + (R1, dS_nl, dS_nv, dS_nc, dS_nz)


def pair_geometry(normals, light, view, *, sheen_roughness=None, bump=BUMP_TERMINATOR,
                  dtype=np.float64, slopes: bool = False) -> PairGeometry:
    """The material-independent part of :func:`lobes` for n normals (n, 3) against m pairs (m, 3)
    (the cosines of :func:`pair_cosines`), with the sheen lobe of the constant ``sheen_roughness``
    (None: no sheen), in ``dtype`` (float64, or float32 for the fit's iterations: half the memory
    traffic); with ``slopes``, also the derivatives :func:`geometry_lobes` needs for those with
    respect to the normal's slopes (see :class:`PairGeometry`).
    ``geometry_lobes(pair_geometry(N, L, V), r, lev)`` equals ``lobes`` on ``pair_cosines(N, L, V)``
    to rounding."""
    dt = np.dtype(dtype)
    N, L, V, H = _unit_pairs(normals, light, view)
    Nd, Ld, Vd, Hd = N.astype(dt), L.astype(dt), V.astype(dt), H.astype(dt)
    nl, nv = matmul_rows(Nd, Ld), matmul_rows(Nd, Vd)
    # the half vector's sine from double precision: 1 - cos^2 cancels at sharp highlights
    nh = matmul_rows(N, H)
    s2h = (1.0 - nh) * (1.0 + nh)
    sh = nh.astype(dt)
    sl, sv = nl, nv
    n, m = nl.shape
    # the bump terminator depends on the texel (n_z) and the pair (l_z) only
    lz, nz = Ld[None, :, 2], Nd[:, None, 2]
    bt = bump_terminator(nl, lz, nz, bump)
    valid = nl > 0
    p_geo = np.where(valid, bt * np.maximum(nl, 0.0) * (1.0 / np.pi), 0.0)
    if slopes:
        # d(n.x)/ds for n = normalize(sx, sy, 1): n_z (x_s - (n.x) n_s), s = x, y
        def d_cos(c, X):
            out = np.empty((2, n, m), dt)
            for k in (0, 1):
                np.multiply(c, (-Nd[:, 2] * Nd[:, k])[:, None], out=out[k])
                out[k] += Nd[:, 2:3] * X[None, :, k]
            return out
        d_sl, d_sv, d_sh = d_cos(nl, Ld), d_cos(nv, Vd), d_cos(sh, Hd)
        dbt_nl, dbt_nz = _bump_terminator_dn(nl, lz, nz, bump)
        d_nz = -(Nd[:, 2] ** 2)[None, :, None] * Nd[:, :2].T[:, :, None]  # (2, n, 1)
        # the diffuse lobe's and the sheen's (shading normal) before d_sl, d_sv take the specular
        # layer's corrections
        d_p_geo = np.where(valid, ((bt + nl * dbt_nl) * d_sl + nl * dbt_nz * d_nz) * (1.0 / np.pi), 0.0)
    if sheen_roughness is not None:
        lv = np.sum(L * V, axis=1)[None, :].astype(dt)
        vxl = np.cross(V, L).astype(dt)
        if slopes:
            R_, S_, dR_nv, dS_nl, dS_nv, dS_nc, dS_nz = _sheen_lobe(
                Nd, lv, vxl, nl, nv, bt, valid, sheen_roughness, None if bump == "conty" else dbt_nl, dbt_nz,
                derivatives=True)
            d_nc = d_cos(matmul_rows(Nd, vxl), vxl)
            d_sheen_R = dR_nv * d_sv
            d_sheen_S = dS_nl * d_sl + dS_nv * d_sv + dS_nc * d_nc + dS_nz * d_nz
        else:
            R_, S_ = _sheen_lobe(Nd, lv, vxl, nl, nv, bt, valid, sheen_roughness)
    # the specular layer's normal, where Cycles corrects it (as pair_cosines)
    bad = nv * (2.0 * Nd[:, 2:3]) - Vd[None, :, 2] < np.minimum(0.9 * Vd[None, :, 2], 0.01)
    if bad.any():
        i, j = np.nonzero(bad)
        if slopes:
            (cl, cv, ch), (dl, dv, dh), fixed = _corrected_cosines(N, L, V, H, i, j, slopes=True)
            fi, fj = i[fixed], j[fixed]
            for dst, src in ((d_sl, dl), (d_sv, dv), (d_sh, dh)):
                # where the view lies in the plane of the normal's azimuth, the corrected tilt has a
                # square-root singularity: its derivative (1e291 seen) would make the texel's whole step
                # non-finite and leave it at its start; those pairs' derivatives count as 0
                d = src[:, fixed]
                dst[:, fi, fj] = np.where(np.abs(d) <= CORRECTED_DERIVATIVE_MAX, d, 0.0)
        else:
            cl, cv, ch = _corrected_cosines(N, L, V, H, i, j)
        sl, sv, sh = nl.copy(), nv.copy(), sh.copy()
        sl[i, j], sv[i, j], sh[i, j] = cl, cv, ch
        s2h[i, j] = (1.0 - ch) * (1.0 + ch)
    s2h = np.maximum(s2h, 0.0).astype(dt)
    svm, slm = np.maximum(sv, 1e-6), np.maximum(sl, 1e-6)
    out = dict(p_geo=p_geo, s_valid=(sl > 0) & (sv > 0), sv_pos=sv > 0, svm=svm, slm=slm, inv4sv=0.25 / svm,
               tan2_v=np.maximum(1.0 / (svm * svm) - 1.0, 0.0), tan2_l=np.maximum(1.0 / (slm * slm) - 1.0, 0.0),
               sh=sh, c2h=1.0 - s2h, s2h=s2h, hv=np.abs(np.sum(H * V, axis=1))[None, :].astype(dt))
    mu = np.clip(sv, 0.0, 1.0)
    rows = np.arange(n, dtype=np.int64)[:, None]
    for name, size in (("E", E_SIZE), ("s", S_SIZE)):
        x = mu * (size - 1)
        i = np.minimum(x.astype(np.int64), size - 2)
        out["idx_" + name] = rows * size + i
        out["f_" + name] = x - i.astype(dt)
    if slopes:
        out.update(d_sv=d_sv, d_sl=d_sl, d_sh=d_sh, d_p_geo=d_p_geo)
    if sheen_roughness is not None:
        out.update(sheen_R=R_, sheen_S=S_)
        if slopes:
            out.update(d_sheen_R=d_sheen_R, d_sheen_S=d_sheen_S)
    return PairGeometry(n, m, dt, **out)


def _along_mu(slices, idx, f):
    """Per-row slices (K, n, size) read at the flat cells ``idx`` (n, m) with fractions ``f``:
    (K, n, m) values, linear between grid points (the clamped rule of :func:`lookup`), and the
    (K, n, m) differences across the cells (the slope along mu times the cell width)."""
    K = slices.shape[0]
    step = np.zeros_like(slices)
    step[..., :-1] = np.diff(slices, axis=-1)
    st = np.take(step.reshape(K, -1), idx, axis=1)
    return np.take(slices.reshape(K, -1), idx, axis=1) + f * st, st


def geometry_lobes(geo: PairGeometry, roughness, level, sheen_weight=None, *, derivatives: bool = False):
    """:func:`lobes` for the rows of ``geo`` with one roughness, level (and sheen weight) per row
    (n,), and optionally their exact derivatives, in the geometry's dtype.

    Returns ``P, Q`` (n, m), 1/sr, and with ``derivatives`` also ``dP, dQ`` (K, n, m): the
    derivatives with respect to the normal's slopes (sx, sy) when ``geo`` has them
    (``pair_geometry(..., slopes=True)``), roughness, level and (with sheen) the sheen weight, in
    that order (1/sr per unit). The tables are piecewise linear, so their derivatives are the slopes of the
    cells the values fall in; the level derivatives are taken at ``max(level,``
    :data:`LEVEL_DERIVATIVE_MIN` ``)`` and without the level-0 switch (the right derivative); the
    sheen derivative at weight 0 likewise."""
    dt = geo.dtype
    t = tables()
    n = geo.n

    def col(x):  # a per-row quantity (n,), computed in double precision, as a (n, 1) column
        return np.asarray(x, np.float64).astype(dt)[:, None]

    r = np.clip(np.asarray(roughness, np.float64).reshape(n), 0.0, 1.0)
    lev = np.maximum(np.asarray(level, np.float64).reshape(n), 0.0)
    a2 = np.maximum(r ** 4, 1e-12)
    eta = eta_from_level(lev)
    f0 = ((eta - 1.0) / (eta + 1.0)) ** 2
    z = np.sqrt(np.sqrt(f0))

    # per-row slices of the tables along mu: E and E_avg on the 32-point roughness grid ...
    x = r * (E_SIZE - 1)
    ir = np.minimum(x.astype(np.int64), E_SIZE - 2)
    fr = (x - ir)[:, None]
    E0, E1 = t["E"][ir], t["E"][ir + 1]
    Ea0, Ea1 = t["E_avg"][ir], t["E_avg"][ir + 1]
    Ea = Ea0 + fr[:, 0] * (Ea1 - Ea0)
    # ... s on the 16-point roughness and z grids (z interpolated first, as Cycles' 3-D read)
    x = r * (S_SIZE - 1)
    jr = np.minimum(x.astype(np.int64), S_SIZE - 2)
    gr = (x - jr)[:, None]
    x = np.clip(z, 0.0, 1.0) * (S_SIZE - 1)
    jz = np.minimum(x.astype(np.int64), S_SIZE - 2)
    gz = (x - jz)[:, None]
    mu_ax = np.arange(S_SIZE)[None, :]
    Ts = t["s"]
    a0, a1 = Ts[jr[:, None], mu_ax, jz[:, None]], Ts[jr[:, None], mu_ax, jz[:, None] + 1]
    b0, b1 = Ts[jr[:, None] + 1, mu_ax, jz[:, None]], Ts[jr[:, None] + 1, mu_ax, jz[:, None] + 1]
    sa, sb = a0 + gz * (a1 - a0), b0 + gz * (b1 - b0)
    if derivatives:
        (E, dE_r), (dE_mu, _) = _along_mu(np.stack([E0 + fr * (E1 - E0), (E1 - E0) * (E_SIZE - 1)]).astype(dt),
                                          geo.idx_E, geo.f_E)
        (s, ds_r, ds_z), (ds_mu, _, _) = _along_mu(
            np.stack([sa + gr * (sb - sa), (sb - sa) * (S_SIZE - 1),
                      ((a1 - a0) + gr * ((b1 - b0) - (a1 - a0))) * (S_SIZE - 1)]).astype(dt), geo.idx_s, geo.f_s)
    else:
        E = _along_mu((E0 + fr * (E1 - E0))[None].astype(dt), geo.idx_E, geo.f_E)[0][0]
        s = _along_mu((sa + gr * (sb - sa))[None].astype(dt), geo.idx_s, geo.f_s)[0][0]
    # E >= 0.31 on the whole table: lobes' max(E, 1e-6) never applies

    fss = fresnel_dielectric_fss(eta)
    den = 1.0 - fss * (1.0 - Ea)
    fms = fss * Ea / den
    # Fresnel of the per-row IOR at the per-pair cosine (fresnel_dielectric, unrolled for its
    # derivative); eta^2 - 1 from double precision keeps low levels' weak layer accurate
    c = geo.hv
    g2 = col(eta * eta - 1.0) + c * c
    g = np.sqrt(np.maximum(g2, 0.0))
    gp, gm = g + c, g - c
    fa = gm / np.maximum(gp, 1e-30)
    bden = np.maximum(c * gm + 1.0, 1e-30)
    fb = (c * gp - 1.0) / bden
    F = np.where(g2 > 0, 0.5 * fa * fa * (1.0 + fb * fb), 1.0)
    a2c = col(a2)
    qv = np.sqrt(1.0 + a2c * geo.tan2_v)
    ql = np.sqrt(1.0 + a2c * geo.tan2_l)
    G = 2.0 / (qv + ql)  # 1 / (1 + Lambda_v + Lambda_l)
    k = geo.s2h + a2c * geo.c2h  # (1 - c^2) + alpha^2 c^2
    D = a2c / (np.pi * k * k)
    omE = 1.0 - E
    fmsc = col(fms)
    comp = 1.0 + fmsc * omE / E
    sp0 = comp * D * G * geo.inv4sv
    spec = sp0 * F
    A1 = E + fmsc * omE
    f0c = col(f0)
    A2 = f0c + (1.0 - f0c) * s
    alb = A1 * A2
    has = (lev > 0)[:, None]  # Cycles skips the layer when the adjusted IOR is 1
    wmask = has & geo.sv_pos
    w = np.where(wmask, np.clip(1.0 - alb, 0.0, 1.0), 1.0)
    P = geo.p_geo * w
    Q = np.where(has & geo.s_valid, spec, 0.0)
    sheen = sheen_weight is not None and geo.sheen_R is not None
    if sheen:
        sw = col(np.maximum(np.asarray(sheen_weight, np.float64).reshape(n), 0.0))
        keep_raw = 1.0 - sw * geo.sheen_R
        keep = np.clip(keep_raw, 0.0, 1.0)
        P0, Q0 = P, Q
        P = keep * P0
        Q = keep * Q0 + sw * geo.sheen_S
    if not derivatives:
        return P, Q

    S0 = 2 if geo.slopes else 0  # the slopes' rows come first
    K = S0 + (3 if sheen else 2)
    dP = np.empty((K, n, P.shape[1]), dt)
    dQ = np.empty_like(dP)
    in_clip = (alb > 0.0) & (alb < 1.0)
    # -d P / d albedo where the diffuse weight is not clamped (and, for roughness and the slopes,
    # where the specular layer exists; the level's right derivative takes it as existing)
    pg_l = np.where(geo.sv_pos & in_clip, -geo.p_geo, 0.0)
    pg = np.where(has, pg_l, 0.0)
    Q_spec = Q0 if sheen else Q  # the specular layer's share (the sheen layer's is added below)
    if geo.slopes:
        # through the cosines: the view's (tables, Smith, 1 / 4 s.v), the light's (Smith), the half
        # vector's (GGX D) and the diffuse lobe's own (d_p_geo); the Fresnel cosine is the pair's
        dalb_mu = dE_mu * col((E_SIZE - 1) * (1.0 - fms)) * A2 + A1 * (ds_mu * col((S_SIZE - 1) * (1.0 - f0)))
        P_sv = pg * dalb_mu
        half_a2G = 0.5 * a2c * G
        isv = 4.0 * geo.inv4sv
        lnQ_sv = dE_mu * col(-(E_SIZE - 1) * fms) / (E * E * comp) + half_a2G / qv * (isv * isv * isv) - isv
        lnQ_sl = half_a2G / (ql * (geo.slm * geo.slm * geo.slm))
        lnQ_sh = geo.sh * col(4.0 * (1.0 - a2)) / k
        for j in (0, 1):
            dP[j] = w * geo.d_p_geo[j] + P_sv * geo.d_sv[j]
            dQ[j] = Q_spec * (lnQ_sv * geo.d_sv[j] + lnQ_sl * geo.d_sl[j] + lnQ_sh * geo.d_sh[j])
    # roughness: alpha^2 = r^4 and the tables' slopes
    da2 = col(4.0 * r ** 3)
    dfms_r = col(fss * (1.0 - fss) / (den * den) * (Ea1 - Ea0) * (E_SIZE - 1))
    dcomp_r = dfms_r * omE / E - fmsc * dE_r / (E * E)
    dlnD = col(1.0 / a2) - 2.0 * geo.c2h / k
    dlnG = -0.25 * G * (geo.tan2_v / qv + geo.tan2_l / ql)
    dQ[S0] = Q_spec * (dcomp_r / comp + da2 * (dlnD + dlnG))
    dalb = (dE_r * (1.0 - fmsc) + dfms_r * omE) * A2 + A1 * (1.0 - f0c) * ds_r
    dP[S0] = pg * dalb
    # level, through eta (F0 = 0.08 level exactly), taken at LEVEL_DERIVATIVE_MIN or above
    lev_d = np.maximum(lev, LEVEL_DERIVATIVE_MIN)
    f0d = np.clip(F0_IOR15 * 2.0 * lev_d, 0.0, 0.999)
    rr = np.sqrt(f0d)
    eta_d = (1.0 + rr) / (1.0 - rr)
    deta = 2.0 * F0_IOR15 / ((1.0 - rr) ** 2 * rr)  # d eta / d level = 2 / (1 - rr)^2 * 0.08 / (2 rr)
    A_FSS, B_FSS = 4.08567, 1.00071
    fss_d = fresnel_dielectric_fss(eta_d)
    den_d = 1.0 - fss_d * (1.0 - Ea)
    dfms_l = col(Ea / (den_d * den_d) * (A_FSS + B_FSS) / (A_FSS + B_FSS * eta_d) ** 2 * deta)
    def dF_deta(g, gp, fa, fb, bden):
        # dF/dg = a (1 + b^2) da/dg + a^2 b db/dg, da/dg = 2c / (g + c)^2, db/dg = 2c (1 - c^2) / bden^2;
        # dg/deta = eta / g
        return 2.0 * c * fa * ((1.0 + fb * fb) / np.maximum(gp * gp, 1e-30)
                               + fa * fb * (1.0 - c * c) / (bden * bden)) / np.maximum(g, 1e-30)

    dF_l = dF_deta(g, gp, fa, fb, bden) * col(eta_d * deta)
    low = lev < LEVEL_DERIVATIVE_MIN
    if low.any():  # those rows' derivative is taken at LEVEL_DERIVATIVE_MIN: the Fresnel term there
        g = np.sqrt(np.maximum(col(eta_d[low] * eta_d[low] - 1.0) + c * c, 0.0))
        gp, gm = g + c, g - c
        bden = np.maximum(c * gm + 1.0, 1e-30)
        dF_l[low] = dF_deta(g, gp, gm / np.maximum(gp, 1e-30), (c * gp - 1.0) / bden, bden) * col(eta_d * deta)[low]
    dz_l = col(0.25 * F0_IOR15 * 2.0 * f0d ** -0.75)
    dQ[S0 + 1] = np.where(geo.s_valid, spec * dfms_l * omE / (E * comp) + sp0 * dF_l, 0.0)
    dalb = dfms_l * omE * A2 + A1 * (F0_IOR15 * 2.0 * (1.0 - s) + (1.0 - f0c) * ds_z * dz_l)
    dP[S0 + 1] = pg_l * dalb
    if sheen:
        dP[:-1] *= keep
        dQ[:-1] *= keep
        inside = keep_raw > 0.0
        dkeep = np.where(inside, -geo.sheen_R, 0.0)
        dP[-1] = dkeep * P0
        dQ[-1] = dkeep * Q0 + geo.sheen_S
        if geo.slopes:  # the sheen lobe and albedo move with the normal too
            for j in (0, 1):
                dk = np.where(inside, -sw * geo.d_sheen_R[j], 0.0)
                dP[j] += dk * P0
                dQ[j] += dk * Q0 + sw * geo.d_sheen_S[j]
    return P, Q, dP, dQ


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
