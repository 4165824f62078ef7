"""The procedural material sample, :class:`Material`, and its true ABRDF: parallax, shading and
shadowing on the cached grid. Public through :mod:`btf_core.synth.materials`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import BTFValueError
from .defaults import FAMILIES, _plain, family_defaults
from .directions import _Light, _unit_rows
from .families import _GENERATORS
from .grid import (_C_ALBEDO, _C_ALPHA, _C_ALPHA_B, _C_GU, _C_GV, _C_HORIZON, _C_KS, _C_OCCL, _C_SHEEN, _C_TX,
                   _C_TY, _Grid)
from .noise import _salt
from .relief import RELIEF_MAX_DEG, _Relief

# Evaluation points per internal block of :meth:`Material.evaluate`, and texels per block of
# :meth:`Material.evaluate_grid`: bounds the gathered parameter arrays to a few tens of MB.
_POINT_BLOCK = 1 << 16
_GRID_TEXELS = 512

# Views steeper than this are treated as this steep for the parallax search: beyond it the ray
# runs for centimetres through the relief and the linear search would need hundreds of steps.
_MAX_TAN_VIEW = math.tan(math.radians(85.0))


# --------------------------------------------------------------------------------------------
# The material
# --------------------------------------------------------------------------------------------


def _rebuild(family, seed, size_mm, params):
    return Material(family, seed, size_mm, params)


@dataclass(frozen=True)
class Material:
    """A procedural material sample with a true, evaluable ABRDF.

    Build one with :func:`make_material`. Everything is deterministic for ``(family, seed,
    params)``; a larger ``size_mm`` extends the same infinite material (the sample is the
    rectangle ``[0, w] x [0, h]`` mm of it).

    Attributes
    ----------
    family : str
        One of :data:`FAMILIES`.
    seed : int
    size_mm : (float, float)
        Width (along u) and height (along v) of the whole sample, mm.
    params : dict
        Every generator parameter (JSON-serialisable): the family defaults updated by overrides.
    height_range : (float, float)
        Bounds of the height field, mm (heights are clipped to them; the mean is about 0).

    Notes
    -----
    Heights and parameter maps are cached on a grid of pitch ``params["grid_mm"]`` (4 bytes for
    the height and ``4 * (12 + n_azimuths)`` bytes of parameters per node, committed only where
    tiles are used: 150-200 MB for a fully used 51.2 mm sample at 0.05 mm). Pickling sends only
    the parameters; a worker rebuilds its own cache.

    Examples
    --------
    >>> m = make_material("cloth", seed=3, size_mm=(20.0, 20.0))
    >>> m.albedo([1.0], [2.0]).shape
    (1, 3)
    """

    family: str
    seed: int
    size_mm: tuple
    params: dict
    _state: dict = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise BTFValueError(f"material family {self.family!r}; expected one of {', '.join(FAMILIES)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise BTFValueError(f"material seed {self.seed!r}; expected a non-negative integer")
        try:
            w, h = (float(x) for x in self.size_mm)
        except (TypeError, ValueError):
            raise BTFValueError(f"material size_mm {self.size_mm!r}; expected (width, height) in mm") from None
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise BTFValueError(f"material size_mm ({w}, {h}); expected two positive finite sizes in mm")
        full = family_defaults(self.family)
        unknown = sorted(set(self.params) - set(full))
        if unknown:
            raise BTFValueError(f"{self.family} material: unknown parameter(s) {', '.join(unknown)}; "
                                f"expected some of {', '.join(sorted(full))}")
        full.update(_plain(dict(self.params)))
        if not full["grid_mm"] > 0 or int(full["n_azimuths"]) < 4 or int(full["parallax_steps"]) < 1:
            raise BTFValueError(f"{self.family} material: grid_mm {full['grid_mm']!r} must be > 0, n_azimuths "
                                f"{full['n_azimuths']!r} >= 4, parallax_steps {full['parallax_steps']!r} >= 1")
        if not full["shadow_soft_deg"] > 0:
            raise BTFValueError(f"{self.family} material: shadow_soft_deg {full['shadow_soft_deg']!r}; expected > 0")
        if not (0.0 <= float(full["relief_slope_deg"]) <= RELIEF_MAX_DEG and float(full["relief_mm"]) > 0):
            raise BTFValueError(f"{self.family} material: relief_slope_deg {full['relief_slope_deg']!r} must lie in "
                                f"[0, {RELIEF_MAX_DEG:g}] degrees and relief_mm {full['relief_mm']!r} be > 0")
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "size_mm", (w, h))
        object.__setattr__(self, "params", full)
        gen = _GENERATORS[self.family](full, self.seed)
        relief = _Relief(gen, full, self.seed) if float(full["relief_slope_deg"]) > 0 else None
        if relief is not None:
            gen = relief
        # Height offset (so the mean surface is z = 0) and bounds, from fixed clusters of points in
        # the first 48 mm: independent of size_mm, so a larger sample extends a smaller one.
        rng = np.random.default_rng([_salt(self.seed, "stats/" + self.family), 7])
        g = float(full["grid_mm"])
        grid = (np.arange(24) * g)
        raw = []
        for ou, ov in rng.uniform(0.0, 48.0, size=(16, 2)):
            U, V = np.meshgrid(ou + grid, ov + grid)
            raw.append(np.asarray(gen(U, V)["h"]).ravel())
        raw = np.concatenate(raw)
        offset = -float(raw.mean())
        lo, hi = float(raw.min()) + offset, float(raw.max()) + offset
        pad = 0.2 * (hi - lo) + 1e-4
        lo, hi = lo - pad, hi + pad
        if relief is not None:
            # The clusters are too small to see the wrinkles' range: theirs is known.
            r_lo, r_hi = relief.range_mm
            lo, hi = lo + 1.2 * min(r_lo, 0.0), hi + 1.2 * max(r_hi, 0.0)
        horizon = float(np.clip((hi - lo) * math.tan(math.radians(80.0)), 0.3, 3.0))
        margin = min(horizon + max(-lo, hi) * _MAX_TAN_VIEW + 3 * g, 8.0)
        object.__setattr__(self, "_state", {"gen": gen, "offset": offset, "range": (lo, hi),
                                            "horizon_mm": horizon, "margin": margin, "grid": None})

    def __reduce__(self):
        return (_rebuild, (self.family, self.seed, self.size_mm, self.params))

    def __hash__(self):
        return hash((self.family, self.seed, self.size_mm, repr(sorted(self.params.items()))))

    # -- internals ------------------------------------------------------------------------
    @property
    def height_range(self) -> tuple:
        return self._state["range"]

    @property
    def _grid(self) -> _Grid:
        st = self._state
        if st["grid"] is None:
            p = self.params
            st["grid"] = _Grid(st["gen"], self.size_mm, p["grid_mm"], st["margin"], p["n_azimuths"],
                               st["horizon_mm"], st["offset"], *st["range"])
        return st["grid"]

    @property
    def _aniso(self) -> bool:
        return self.family == "fibre"

    @property
    def _has_sheen(self) -> bool:
        return self.family == "cloth"

    def _positions(self, u, v):
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        if u.shape != v.shape:
            raise BTFValueError(f"u has {u.size} values, v {v.size}; expected equal counts")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
            raise BTFValueError("u, v must be finite (mm)")
        return u, v

    def _hits(self, u, v, view):
        """Parallax search: where the view rays through (u, v, 0) first meet the height field.

        ``view`` is (k, 3) with z > 0. Returns hit positions (hu, hv) in mm (float64).
        """
        grid = self._grid
        lo, hi = self.height_range
        oz = np.maximum(view[:, 2], 1e-12)
        du, dv = view[:, 0] / oz, -view[:, 1] / oz     # (u, v) shift per mm of height
        tan = np.hypot(du, dv)
        over = tan > _MAX_TAN_VIEW
        if np.any(over):
            s = np.where(over, _MAX_TAN_VIEW / np.maximum(tan, 1e-300), 1.0)
            du, dv, tan = du * s, dv * s, tan * s
        hu, hv = u.copy(), v.copy()
        grid.ensure(1, u, v, max(-lo, hi) * (float(tan.max()) if tan.size else 0.0))
        # Steps sized so that a step moves the ray by at most a quarter grid cell sideways: a
        # linear search misses grazing crossings thinner than about a step.
        nmax = int(self.params["parallax_steps"])
        n = np.clip(np.ceil((hi - lo) * tan / (0.25 * grid.g)), 1, nmax).astype(np.int64)
        idx = np.nonzero(tan > 1e-12)[0]     # a vertical ray hits straight below: (u, v) itself
        if idx.size == 0:
            return hu, hv
        u, v, du, dv, n = u[idx], v[idx], du[idx], dv[idx], n[idx]
        dz = (hi - lo) / n
        f_of = lambda z, k: z - grid.height(u[k] + z * du[k], v[k] + z * dv[k])
        za = np.full(idx.size, hi + 1e-9)
        fa = f_of(za, slice(None))
        zb = np.empty(idx.size)
        fb = np.empty(idx.size)
        act = np.arange(idx.size)
        step = 1
        while act.size:
            z = hi - step * dz[act]
            f = f_of(z, act)
            hit = (f <= 0) | (step >= n[act])
            h_i = act[hit]
            zb[h_i] = z[hit]
            fb[h_i] = np.minimum(f[hit], 0.0)
            miss = ~hit
            za[act[miss]] = z[miss]
            fa[act[miss]] = f[miss]
            act = act[miss]
            step += 1
        # Illinois regula falsi inside the bracket (f(za) > 0 >= f(zb)).
        side = np.zeros(idx.size, np.int8)
        zs = zb.copy()
        for _ in range(6):
            den = fb - fa
            zs = np.where(den < 0, za - fa * (zb - za) / np.where(den < 0, den, -1.0), zb)
            fs = f_of(zs, slice(None))
            up = fs > 0
            # Illinois: halve the stale end's value when the same end is replaced twice.
            fb = np.where(up & (side == 1), 0.5 * fb, fb)
            fa = np.where(~up & (side == -1), 0.5 * fa, fa)
            za, fa = np.where(up, zs, za), np.where(up, fs, fa)
            zb, fb = np.where(up, zb, zs), np.where(up, fb, np.minimum(fs, 0.0))
            side = np.where(up, 1, -1).astype(np.int8)
        hu[idx] = u + zs * du
        hv[idx] = v + zs * dv
        return hu, hv

    def _hit_params(self, hu, hv, view, dtype):
        """Per-hit shading quantities (dict of arrays with a leading axis k) from the maps at the
        hit points ``(hu, hv)`` and the view directions ``view`` (k, 3)."""
        grid = self._grid
        grid.ensure(2, hu, hv)
        P = grid.params(hu, hv, dtype)
        p = self.params
        n = np.empty((P.shape[0], 3), dtype)
        n[:, 0] = -P[:, _C_GU]
        n[:, 1] = P[:, _C_GV]
        n[:, 2] = 1.0
        n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
        V = view.astype(dtype, copy=False)
        nv = np.maximum(np.einsum("ij,ij->i", n, V), 1e-3)
        albedo = P[:, _C_ALBEDO:_C_ALBEDO + 3]
        ks = P[:, _C_KS]
        f0 = float(p["f0"])
        hp = {"n": n, "nv": nv, "alb": albedo * dtype(1 / np.pi), "fa": ks * dtype(f0), "fb": ks * dtype(1 - f0),
              "kappa": dtype(p["interreflection"]) * P[:, _C_OCCL] * albedo.mean(axis=1),
              "elev": P[:, _C_HORIZON:]}
        if self._aniso:
            # Tangent frame: the stored in-plane direction, made orthogonal to the normal.
            t = np.zeros_like(n)
            t[:, 0] = P[:, _C_TX]
            t[:, 1] = P[:, _C_TY]
            t -= np.einsum("ij,ij->i", t, n)[:, None] * n
            t /= np.maximum(np.sqrt(np.einsum("ij,ij->i", t, t)), 1e-12)[:, None]
            b = np.cross(n, t)
            at, ab = P[:, _C_ALPHA], P[:, _C_ALPHA_B]
            vt, vb = np.einsum("ij,ij->i", t, V), np.einsum("ij,ij->i", b, V)
            g1v = 2 * nv / (nv + np.sqrt(at * at * vt * vt + ab * ab * vb * vb + nv * nv))
            hp.update(t=t, b=b, at2=at * at, ab2=ab * ab, dnorm=dtype(1 / np.pi) / (at * ab),
                      iat2=1 / (at * at), iab2=1 / (ab * ab))
        else:
            a2 = P[:, _C_ALPHA] ** 2
            g1v = 2 * nv / (nv + np.sqrt(a2 + (1 - a2) * nv * nv))
            hp.update(a2=a2, a2m1=a2 - 1, one_m_a2=1 - a2, dnorm=a2 * dtype(1 / np.pi))
        hp["cv"] = g1v / (4 * nv)
        if self._has_sheen:
            hp["sheen"] = P[:, _C_SHEEN:_C_SHEEN + 1] * (0.5 + 0.5 * albedo)
        return hp

    def _lobes(self, hp, NL, NH, q5, VIS, lz, TL=None, BL=None, TH=None, BH=None):
        """Per-element diffuse factor, specular value and sheen value (``None`` without sheen).

        ``hp`` entries broadcast against the element arrays (shape (k,) with (k,) elements, or
        (k, 1) with (k, nl)); ``NL``, ``NH`` and the tangent products are overwritten.
        """
        np.maximum(NL, 0, out=NL)
        np.maximum(NH, 0, out=NH)
        if self._aniso:
            x = TH * TH
            x *= hp["iat2"]
            y = BH * BH
            y *= hp["iab2"]
            x += y
            y = np.multiply(NH, NH, out=y)
            x += y
            x *= x
            D = np.divide(hp["dnorm"], x, out=x)
            s = np.multiply(TL, TL, out=TL)
            s *= hp["at2"]
            y = np.multiply(BL, BL, out=BL)
            y *= hp["ab2"]
            s += y
            y = np.multiply(NL, NL, out=y)
            s += y
        else:
            x = NH * NH
            x *= hp["a2m1"]
            x += 1
            x *= x
            D = np.divide(hp["dnorm"], x, out=x)
            s = NL * NL
            s *= hp["one_m_a2"]
            s += hp["a2"]
        np.sqrt(s, out=s)
        s += NL
        # G1(l) = 2 NL / s; s >= alpha > 0 (iso), and s > 0 when NL = 0 (aniso).
        np.divide(NL, s, out=s)
        spec = np.multiply(D, s, out=D)
        spec *= 2
        F = q5 * hp["fb"]
        F += hp["fa"]
        spec *= F
        spec *= hp["cv"]
        spec *= VIS
        sheen = None
        if self._has_sheen:
            # Charlie sheen (Estevez & Kulla 2017) with roughness 1/2: D = 2 / pi (1 - NH^2),
            # Neubelt's visibility 1 / (4 (NL + NV - NL NV)); times NL for the ABRDF.
            nv = hp["nv"]
            d = np.multiply(NH, NH, out=NH)
            np.subtract(1, d, out=d)
            den = NL * (1 - nv)
            den += nv
            den *= 4 * np.pi / 2
            sheen = np.divide(d, den, out=d)
            sheen *= NL
            sheen *= VIS
        diff = np.multiply(NL, VIS, out=NL)
        diff += hp["kappa"] * lz
        return diff, spec, sheen

    # -- public API -----------------------------------------------------------------------
    def height(self, u, v) -> np.ndarray:
        """Height of the relief above the reference plane at top-down positions (u, v).

        Parameters
        ----------
        u, v : (m,) array_like of float
            Positions, mm.

        Returns
        -------
        h : (m,) ndarray of float64
            Heights, mm (bilinear in the cached grid; the mean surface is z = 0).

        Examples
        --------
        >>> m = make_material("wood", size_mm=(10.0, 10.0))
        >>> bool(abs(m.height([5.0], [5.0])[0]) < 0.05)
        True
        """
        u, v = self._positions(u, v)
        self._grid.ensure(1, u, v)
        return self._grid.height(u, v)

    def maps(self, u, v) -> dict:
        """Per-texel parameters at surface positions (u, v) (no parallax), bilinear in the cache.

        Returns
        -------
        maps : dict of ndarray
            ``height`` (m,) mm; ``albedo`` (m, 3) linear RGB; ``alpha``, ``alpha_b`` (m,) GGX
            roughness along / across ``tangent`` (equal except for fibre); ``specular`` (m,)
            weight of the GGX lobe; ``sheen`` (m,); ``tangent`` (m, 3) and ``normal`` (m, 3) unit
            vectors in the BTF frame; ``occlusion`` (m,) fraction of the cosine-weighted
            hemisphere the relief blocks; ``horizon`` (m, n_azimuths) horizon elevations, radians,
            at azimuths ``2 pi k / n_azimuths`` of the BTF frame.
        """
        u, v = self._positions(u, v)
        g = self._grid
        g.ensure(2, u, v)
        P = g.params(u, v)
        n = np.stack([-P[:, _C_GU], P[:, _C_GV], np.ones(u.size)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        t = np.stack([P[:, _C_TX], P[:, _C_TY], np.zeros(u.size)], axis=1)
        t -= np.sum(t * n, axis=1, keepdims=True) * n
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        return {"height": g.height(u, v), "albedo": P[:, :3].copy(), "alpha": P[:, _C_ALPHA].copy(),
                "alpha_b": P[:, _C_ALPHA_B].copy(), "specular": P[:, _C_KS].copy(), "sheen": P[:, _C_SHEEN].copy(),
                "tangent": t, "normal": n, "occlusion": P[:, _C_OCCL].copy(), "horizon": P[:, _C_HORIZON:].copy()}

    def albedo(self, u, v) -> np.ndarray:
        """Diffuse albedo (m, 3), linear RGB, at surface positions (u, v) mm (no parallax).

        Examples
        --------
        >>> m = make_material("cloth", size_mm=(10.0, 10.0))
        >>> bool(np.all(m.albedo([1.0, 2.0], [3.0, 4.0]) <= 1.0))
        True
        """
        u, v = self._positions(u, v)
        g = self._grid
        g.ensure(1, u, v)
        return g.params(u, v, channels=slice(_C_ALBEDO, _C_ALBEDO + 3))

    def normal(self, u, v) -> np.ndarray:
        """Unit normals (m, 3) of the height field in the BTF frame at positions (u, v) mm."""
        return self.maps(u, v)["normal"]

    def roughness(self, u, v) -> np.ndarray:
        """GGX alpha (m,) at positions (u, v) mm (along the tangent for fibre)."""
        return self.maps(u, v)["alpha"]

    def hit_point(self, u, v, view) -> tuple:
        """The surface point a camera in direction ``view`` sees at top-down position (u, v).

        The view ray through ``(u, v, 0)`` is followed down from above the highest relief; the
        first crossing of the height field is found by a linear search (steps of at most half a
        grid cell sideways) refined by regula falsi. A raised point at height z seen from
        direction o appears at ``(u, v) = (u' - z o_x / o_z, v' + z o_y / o_z)``.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down positions, mm.
        view : (3,) or (m, 3) array_like of float
            Directions towards the camera, BTF frame, z > 0.

        Returns
        -------
        hu, hv, hz : (m,) ndarrays of float64
            Hit position (mm) and its height (mm).

        Examples
        --------
        >>> m = make_material("wallpaper", size_mm=(20.0, 20.0))
        >>> hu, hv, hz = m.hit_point([10.0], [10.0], [0.0, 0.0, 1.0])
        >>> float(hu[0]), float(hv[0])
        (10.0, 10.0)
        """
        u, v = self._positions(u, v)
        V = _unit_rows(view, u.size, "view")
        if np.any(V[:, 2] <= 0):
            raise BTFValueError("hit_point: view directions must have z > 0")
        hu, hv = self._hits(u, v, V)
        return hu, hv, self.height(hu, hv)

    def visibility(self, u, v, light) -> np.ndarray:
        """Soft self-shadowing factor (m,) in [0, 1] of the light at surface points (u, v) mm.

        From the horizon maps: the horizon elevation along the light's azimuth (interpolated
        between the ``n_azimuths`` precomputed ones) against the light's elevation, with a
        linear terminator ``shadow_soft_deg`` wide. 0 for a light with z <= 0.
        """
        u, v = self._positions(u, v)
        L = _unit_rows(light, u.size, "light")
        p = self.params
        lt = _Light(L, int(p["n_azimuths"]), math.radians(p["shadow_soft_deg"]))
        self._grid.ensure(2, u, v)
        elev = self._grid.params(u, v)[:, _C_HORIZON:]
        return self._vis_pairs(elev, lt)

    def _vis_pairs(self, elev, lt):
        r = np.arange(elev.shape[0])
        e = elev[r, lt.a0] * (1 - lt.w1) + elev[r, lt.a1] * lt.w1
        return np.clip(lt.offset - e * lt.inv_soft, 0.0, 1.0)

    def shadow_march(self, u, v, light, step_mm: float | None = None) -> np.ndarray:
        """Reference hard shadow test (m,) of surface points (u, v): 1 lit, 0 shadowed.

        Marches the height grid from the surface point towards the light in steps of
        ``step_mm`` (default half a grid cell) out to the horizon-map distance. For checking
        :meth:`visibility`, which the ABRDF uses; slow.
        """
        u, v = self._positions(u, v)
        L = _unit_rows(light, u.size, "light")
        g = self._grid
        step = 0.5 * g.g if step_mm is None else float(step_mm)
        far = self._state["horizon_mm"]
        g.ensure(1, u, v, far + step)
        h0 = g.height(u, v)
        lxy = np.maximum(np.hypot(L[:, 0], L[:, 1]), 1e-12)
        du, dv = L[:, 0] / lxy, -L[:, 1] / lxy
        rise = L[:, 2] / lxy
        lit = L[:, 2] > 0
        for t in np.arange(step, far + 1e-9, step):
            lit &= g.height(u + t * du, v + t * dv) <= h0 + t * rise + 1e-9
        return lit.astype(np.float64)

    def evaluate(self, u, v, light, view, *, shadows: bool = True, parallax: bool = True) -> np.ndarray:
        """True ABRDF values for per-point light and view directions.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down positions, mm (e.g. texel centres ``(x + 0.5) * pitch``).
        light, view : (3,) or (m, 3) array_like of float
            Directions from the surface towards the light and the camera, BTF frame (x = +u,
            y = -v, z = normal); normalised here.
        shadows : bool
            False leaves out self-shadowing (visibility 1), for comparisons.
        parallax : bool
            False shades the point at (u, v) itself instead of the view ray's hit point.

        Returns
        -------
        values : (m, 3) ndarray of float64
            Linear RGB ``f_r * max(0, n . l) * V`` (+ interreflection); 0 where the light or the
            view has z <= 0. A white Lambertian facing the light gives 1 / pi.

        Examples
        --------
        >>> m = make_material("wood", size_mm=(10.0, 10.0))
        >>> m.evaluate([5.0], [5.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
        array([[0., 0., 0.]])
        """
        u, v = self._positions(u, v)
        m = u.size
        L = _unit_rows(light, m, "light")
        V = _unit_rows(view, m, "view")
        out = np.zeros((m, 3))
        p = self.params
        n_az, soft = int(p["n_azimuths"]), math.radians(p["shadow_soft_deg"])
        for s in range(0, m, _POINT_BLOCK):
            e = min(m, s + _POINT_BLOCK)
            ok = np.nonzero((L[s:e, 2] > 0) & (V[s:e, 2] > 0))[0] + s
            if ok.size == 0:
                continue
            uu, vv, LL, VV = u[ok], v[ok], L[ok], V[ok]
            hu, hv = self._hits(uu, vv, VV) if parallax else (uu, vv)
            hp = self._hit_params(hu, hv, VV, np.float64)
            lt = _Light(LL, n_az, soft)
            Hh = LL + VV
            Hh /= np.linalg.norm(Hh, axis=1, keepdims=True)
            q5 = (1 - np.clip(np.einsum("ij,ij->i", VV, Hh), 0, 1)) ** 5
            vis = self._vis_pairs(hp["elev"], lt) if shadows else np.where(lt.valid, 1.0, 0.0)
            dot = lambda a, b: np.einsum("ij,ij->i", a, b)
            n = hp["n"]
            extra = {}
            if self._aniso:
                extra = dict(TL=dot(hp["t"], LL), BL=dot(hp["b"], LL), TH=dot(hp["t"], Hh), BH=dot(hp["b"], Hh))
            diff, spec, sheen = self._lobes(hp, dot(n, LL), dot(n, Hh), q5, vis, lt.lz, **extra)
            val = diff[:, None] * hp["alb"] + spec[:, None]
            if sheen is not None:
                val += sheen[:, None] * hp["sheen"]
            out[ok] = val
        return out

    def evaluate_grid(self, u, v, lights, views, *, shadows: bool = True, parallax: bool = True,
                      dtype=np.float64, progress=None) -> np.ndarray:
        """True ABRDF values at texels for every (view, light) pair: the rows of a BTF.

        The view ray's hit point depends only on (texel, view) and the shadowing only on (hit
        point, light), so hit points and their parameters are found once per (texel, view) and
        all lights are shaded at once with matrix products; results equal :meth:`evaluate` to
        rounding. Internally blocks of 512 texels (about 0.4 GB of temporaries and output for
        Dome I in float64); the result itself is ``m * nv * nl * 3`` values.

        Parameters
        ----------
        u, v : (m,) array_like of float
            Top-down texel positions, mm.
        lights : (nl, 3) array_like of float
            Light directions, BTF frame (normalised here).
        views : (nv, 3) array_like of float
            View directions, BTF frame.
        shadows, parallax : bool
            As in :meth:`evaluate`.
        dtype : numpy float type
            Of the computation and the result: float64 (default) or float32 (half the memory,
            about 1.7 times faster, relative errors up to ~1e-3 at the peaks of sharp lobes).
        progress : callable ``progress(done, total)``, optional
            Called after each block of texels.

        Returns
        -------
        values : (m, nv, nl, 3) ndarray
            Linear RGB; ``values.reshape(m, nv * nl, 3)`` has the BTF's row order (view-major,
            light fastest). 0 where a light or view has z <= 0.

        Examples
        --------
        >>> from btf_core.sampling import small_sampling
        >>> s = small_sampling(0)
        >>> m = make_material("leather", size_mm=(12.8, 12.8))
        >>> m.evaluate_grid([1.0, 2.0], [1.0, 1.0], s.vectors, s.vectors).shape
        (2, 7, 7, 3)
        """
        dtype = np.dtype(dtype).type
        if dtype not in (np.float32, np.float64):
            raise BTFValueError(f"evaluate_grid: dtype {dtype!r}; expected float32 or float64")
        u, v = self._positions(u, v)
        L = _unit_rows(lights, None, "lights")
        V = _unit_rows(views, None, "views")
        m, nl, nv = u.size, L.shape[0], V.shape[0]
        out = np.zeros((m, nv, nl, 3), dtype)
        p = self.params
        n_az = int(p["n_azimuths"])
        lt = _Light(L, n_az, math.radians(p["shadow_soft_deg"]))
        Wvis = lt.azimuth_matrix(n_az).astype(dtype)
        voff = lt.offset.astype(dtype)
        valid_l = lt.valid.astype(dtype)
        lz = lt.lz.astype(dtype)
        Lt = L.T.astype(dtype).copy()
        good_v = np.nonzero(V[:, 2] > 0)[0]
        # Per view: half vectors and the Fresnel factor (1 - v.h)^5 of every light.
        Hv, Q5 = {}, {}
        for j in good_v:
            H = L + V[j]
            H /= np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-300)
            Hv[j] = H.T.astype(dtype).copy()
            Q5[j] = ((1 - np.clip(H @ V[j], 0, 1)) ** 5).astype(dtype)
        # Texels per shading block: keeps the (block, nl) temporaries inside the CPU caches.
        kb = max(16, min(_GRID_TEXELS, (1 << 15) // max(nl, 1)))
        for s in range(0, m, _GRID_TEXELS):
            e = min(m, s + _GRID_TEXELS)
            k = e - s
            if good_v.size:
                # Rays ordered view-major, so that each view's rays are a contiguous block.
                ru = np.tile(u[s:e], good_v.size)
                rv = np.tile(v[s:e], good_v.size)
                rV = np.repeat(V[good_v], k, axis=0)
                hu, hv = self._hits(ru, rv, rV) if parallax else (ru, rv)
                hp_all = self._hit_params(hu, hv, rV, dtype)
                scalars = [key for key, a in hp_all.items() if a.ndim == 1]
            for jj, j in enumerate(good_v):
                for b0 in range(0, k, kb):
                    b1 = min(k, b0 + kb)
                    rows = slice(jj * k + b0, jj * k + b1)
                    hp = {key: hp_all[key][rows, None] for key in scalars}
                    n = hp_all["n"][rows]
                    NL = n @ Lt
                    NH = n @ Hv[j]
                    if shadows:
                        VIS = hp_all["elev"][rows] @ Wvis
                        VIS += voff
                        np.clip(VIS, 0, 1, out=VIS)
                    else:
                        VIS = valid_l
                    extra = {}
                    if self._aniso:
                        t, bb = hp_all["t"][rows], hp_all["b"][rows]
                        extra = dict(TL=t @ Lt, BL=bb @ Lt, TH=t @ Hv[j], BH=bb @ Hv[j])
                    diff, spec, sheen = self._lobes(hp, NL, NH, Q5[j], VIS, lz, **extra)
                    alb = hp_all["alb"][rows]
                    O = out[s + b0:s + b1, j]
                    for c in range(3):
                        oc = O[..., c]
                        np.multiply(diff, alb[:, c:c + 1], out=oc)
                        oc += spec
                        if sheen is not None:
                            oc += sheen * hp_all["sheen"][rows, c:c + 1]
            if progress is not None:
                progress(e, m)
        return out


def make_material(family: str, *, seed: int = 0, size_mm=(51.2, 51.2), **overrides) -> Material:
    """A procedural material of ``family`` with parameters from :func:`family_defaults`.

    Parameters
    ----------
    family : str
        One of :data:`FAMILIES`: ``"leather"``, ``"wallpaper"``, ``"wood"``, ``"cloth"``,
        ``"fibre"``.
    seed : int
        Random seed; the material is a deterministic function of it.
    size_mm : (float, float)
        Width and height of the whole sample, mm.
    **overrides
        Replacement values for any of the family's parameters (unknown names are an error).

    Returns
    -------
    Material

    Examples
    --------
    >>> m = make_material("leather", seed=2, size_mm=(25.6, 25.6), cell_mm=1.2)
    >>> m.params["cell_mm"], m.size_mm
    (1.2, (25.6, 25.6))
    """
    return Material(family, seed, tuple(size_mm), dict(overrides))
