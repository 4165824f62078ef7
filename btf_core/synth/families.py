"""The five procedural material families' generators (:mod:`btf_core.synth.materials`).

Each generator is built from a family's parameters and a seed and maps positions (mm) to the raw
fields of :func:`_fields`; :data:`_GENERATORS` finds a family's generator by name.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import BTFValueError
from .noise import _M32, _hash, _lerp, _noise, _salt, _smoothstep, _u01, _worley


# --------------------------------------------------------------------------------------------
# Family generators: ``gen(U, V) -> dict`` of raw fields at positions (mm) of any shape S:
#   h (S) mm, albedo (S + (3,)), alpha (S), alpha_b (S), ks (S), sheen (S), tangent angle (S)
# (the tangent angle is in the BTF frame, radians from +x towards +y).
# --------------------------------------------------------------------------------------------


def _fields(shape, albedo, h, alpha, ks, *, alpha_b=None, sheen=0.0, tangent=0.0):
    full = lambda a: np.broadcast_to(np.asarray(a, dtype=np.float64), shape)
    return {"h": full(h), "albedo": np.asarray(albedo, dtype=np.float64), "alpha": full(alpha),
            "alpha_b": full(alpha if alpha_b is None else alpha_b), "ks": full(ks),
            "sheen": full(sheen), "tangent": full(tangent)}


class _Leather:
    """Grain cells (Worley, domain-warped so cell size and stretch vary across the sample) with
    grooves between cells, domed cells, long wrinkles, a glossy finish."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "leather/" + k) for k in
                  ("wx", "wy", "cell", "depth", "wr", "wrmask", "micro", "lum", "hue", "cellc")}

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        # Displacement of amplitude A over wavelength L stretches/compresses the grain locally by
        # about 1 +- A/L * |grad noise|: the grain size changes across the sample.
        A = p["cell_warp"] * L / 2.5
        qu = U + A * _noise(U, V, L, s["wx"], 2)
        qv = V + A * _noise(U, V, L, s["wy"], 2)
        c = p["cell_mm"]
        f1, f2, cid = _worley(qu / c, qv / c, s["cell"])
        edge = f2 - f1
        groove = np.exp(-(edge / p["groove_width"]) ** 2)
        depth = p["groove_depth_mm"] * (1 + p["groove_depth_variation"] * _noise(U, V, L, s["depth"], 2))
        # Wrinkles: valleys of ridged noise stretched along a direction, present only in some areas.
        ang = 0.6
        ru, rv = math.cos(ang) * U + math.sin(ang) * V, -math.sin(ang) * U + math.cos(ang) * V
        wr = np.abs(_noise(ru / 4.0, rv, p["wrinkle_mm"] / 4.0, s["wr"], 2))
        wmask = _smoothstep(-0.1, 0.5, _noise(U, V, L * 0.6, s["wrmask"]))
        wrinkle = wmask * (1 - _smoothstep(0.0, 0.18, wr))
        h = (-depth * groove - p["dome_mm"] * f1 ** 2 - p["wrinkle_depth_mm"] * wrinkle
             + p["micro_mm"] * _noise(U, V, 0.15, s["micro"], 2))
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 3)
        hue = p["hue_variation"] * _noise(U, V, L * 1.3, s["hue"], 2)
        cellv = 1 + 0.12 * (_u01(cid, 3) - 0.5)
        dark = _lerp(1.0, p["groove_color"], np.maximum(groove, 0.7 * wrinkle))
        base = np.asarray(p["base_color"], dtype=np.float64)
        tint = np.stack([1 + hue, np.ones_like(hue), 1 - hue], axis=-1)
        albedo = base * tint * (lum * cellv * dark)[..., None]
        alpha = _lerp(p["alpha"], p["alpha_groove"], np.maximum(groove, wrinkle))
        alpha = alpha * (1 + 0.3 * _noise(U, V, L * 0.5, s["lum"] ^ 1))
        return _fields(U.shape, albedo, h, alpha, p["ks"])


class _Wallpaper:
    """Embossed stripes whose frequency drifts across the sample, with raised flower ornaments
    placed on a jittered lattice; a printed pattern (slightly misregistered) and satin paint."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "wallpaper/" + k) for k in
                  ("chirp", "orn", "paper", "lum", "micro", "inkn")}

    def _ornaments(self, U, V):
        """Height (0..1) of the ornaments, ink index (-1 none) and an inner-line mask."""
        p, s = self.p, self.s
        c = p["ornament_cell_mm"]
        x, y = U / c, V / c
        ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        height = np.zeros(U.shape)
        ink = np.full(U.shape, -1, dtype=np.int64)
        line = np.zeros(U.shape)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                h = _hash(ix + dx, iy + dy, s["orn"]).reshape(U.shape)
                present = _u01(h, 1) < p["ornament_probability"]
                cu = (ix + dx + 0.2 + 0.6 * _u01(h, 2)) * c
                cv = (iy + dy + 0.2 + 0.6 * _u01(h, 3)) * c
                R = p["ornament_radius_mm"] * (0.7 + 0.6 * _u01(h, 4))
                k = 4 + (h % np.uint32(5)).astype(np.float64)
                rot = 2 * np.pi * _u01(h, 5)
                du, dv = U - cu, V - cv
                r = np.sqrt(du * du + dv * dv)
                th = np.arctan2(dv, du)
                rho = R * (0.62 + 0.38 * np.cos(k * th + rot))
                e = p["edge_mm"]
                shape = (1 - _smoothstep(rho - e, rho + e, r)) * present
                # An engraved ring inside each ornament and a raised dot at its centre.
                shape = shape * (1 - 0.55 * np.exp(-((r - 0.45 * R) / (0.35 * e)) ** 2))
                shape = np.maximum(shape, present * (1 - _smoothstep(0.1 * R, 0.1 * R + e, r)))
                better = shape > height
                height = np.where(better, shape, height)
                ink = np.where(better & (shape > 0.5), (h >> np.uint32(20)).astype(np.int64) % 2, ink)
                line = np.maximum(line, present * np.exp(-((r - 0.8 * R) / 0.12) ** 2))
        return height, ink, line

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        lam = p["stripe_mm"]
        # Stripe phase: u / lambda plus the integral of a slowly varying frequency deviation
        # (approximated by a large-scale noise), so the period drifts and never repeats exactly.
        phase = U / lam + p["stripe_chirp"] * (L / lam) * _noise(U, 0.3 * V, L, s["chirp"], 2) / (2 * np.pi)
        t = phase - np.floor(phase)
        w, e = p["stripe_width"], p["edge_mm"] / lam
        band = _smoothstep(-e, e, t) * (1 - _smoothstep(w - e, w + e, t)) + _smoothstep(1 - e, 1 + e, t)
        orn, ink, line = self._ornaments(U, V)
        # Ornaments sit between the stripes.
        orn = orn * (1 - band)
        relief = np.maximum(band, orn)
        h = p["emboss_mm"] * relief + p["micro_mm"] * _noise(U, V, 0.12, s["micro"], 3)
        # Print: paper colour with large-scale mottling; ink on the ornaments and stripes, shifted
        # by a registration error, so colour and emboss do not coincide exactly.
        sh = p["print_shift_mm"]
        porn, pink, pline = self._ornaments(U + sh, V + 0.5 * sh)
        pphase = ((U + sh) / lam
                  + p["stripe_chirp"] * (L / lam) * _noise(U + sh, 0.3 * V, L, s["chirp"], 2) / (2 * np.pi))
        pt = pphase - np.floor(pphase)
        pband = (_smoothstep(0.02, 0.05, pt) * (1 - _smoothstep(w - 0.05, w - 0.02, pt)))
        paper = np.asarray(p["paper_color"], dtype=np.float64)
        inks = np.asarray(p["ink_colors"], dtype=np.float64)
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 3)
        albedo = paper * lum[..., None] * (1 + 0.04 * _noise(U, V, 0.4, s["paper"], 2))[..., None]
        a_ink = np.where(pink >= 0, _smoothstep(0.4, 0.6, porn), 0.0)
        ink_col = np.where((pink == 1)[..., None], inks[1], inks[0])
        albedo = _lerp(albedo, ink_col, a_ink[..., None])
        albedo = _lerp(albedo, inks[2], (0.85 * pband)[..., None])
        albedo = _lerp(albedo, inks[1], (0.7 * pline * (1 - a_ink))[..., None])
        inked = np.clip(a_ink + pband, 0, 1)
        alpha = _lerp(p["alpha"], p["alpha_ink"], inked)
        return _fields(U.shape, albedo, h, alpha, p["ks"])


class _Wood:
    """Finished wood: growth rings of a log cut by a plane (distorted by noise), pores and
    along-grain streaks in the colour, a nearly flat clear coat with a sharp specular lobe."""

    def __init__(self, p, seed):
        self.p = p
        self.s = {k: _salt(seed, "wood/" + k) for k in ("dist", "ring", "streak", "pore", "wave", "lum")}

    def __call__(self, U, V):
        p, s = self.p, self.s
        L = p["large_scale_mm"]
        # The log's axis runs along u at depth pith_depth below the surface, offset across the grain.
        dv = V - p["pith_offset_mm"] + p["distortion_mm"] * _noise(U / 5.0, V, 2.0, s["dist"], 2)
        depth = p["pith_depth_mm"] + 0.05 * U
        r = np.sqrt(dv * dv + depth * depth)
        # Ring spacing drifts with the radius (good and bad years) and a little along the board.
        ring = r / p["ring_mm"] + p["ring_variation"] * 6.0 * _noise(r, 0.02 * U, 6.0, s["ring"], 2)
        t = ring - np.floor(ring)
        late = _smoothstep(0.62, 0.82, t) * (1 - _smoothstep(0.93, 1.0, t))
        early = np.asarray(p["early_color"], dtype=np.float64)
        latec = np.asarray(p["late_color"], dtype=np.float64)
        streak = 1 + p["streak"] * _noise(U / 25.0, V, 0.12, s["streak"], 3)
        lum = 1 + p["color_variation"] * _noise(U, V, L, s["lum"], 2)
        f1, _, _ = _worley(U / 0.5, V / 0.06, s["pore"])
        pore = 1 - _smoothstep(0.08, 0.3, f1)
        albedo = _lerp(early, latec, late[..., None]) * (streak * lum * (1 - 0.5 * pore))[..., None]
        h = (-p["pore_depth_mm"] * pore + p["waviness_mm"] * _noise(U, V, 4.0, s["wave"], 2))
        return _fields(U.shape, albedo, h, p["alpha"], p["ks"])


class _Cloth:
    """Woven cloth: warp threads along v, weft along u, over-under in a plain or 2/2 twill
    pattern; thread colours in blocks of random widths (non-periodic), dyed unevenly."""

    def __init__(self, p, seed):
        self.p = p
        if p["weave"] not in ("plain", "twill"):
            raise BTFValueError(f"cloth weave {p['weave']!r}; expected 'plain' or 'twill'")
        self.s = {k: _salt(seed, "cloth/" + k) for k in
                  ("mu", "mv", "warp", "weft", "dye", "dye2", "thr", "twist")}

    def _warp_on_top(self, i, j):
        if self.p["weave"] == "plain":
            return ((i + j) % 2) == 0
        return ((i + j) % 4) < 2

    def _colours(self, idx, palette, salt):
        """Colour of threads ``idx``: blocks of ``block_threads`` split at a random thread into two
        runs of random palette colours."""
        B = int(self.p["block_threads"])
        blk = np.floor_divide(idx, B)
        hb = _hash(blk, 0, salt).reshape(idx.shape)
        split = (hb % np.uint32(B)).astype(np.int64)
        first = (idx - blk * B) < split
        pal = np.asarray(palette, dtype=np.float64)
        ca = pal[(hb >> np.uint32(8)) % np.uint32(len(pal))]
        cb = pal[(hb >> np.uint32(16)) % np.uint32(len(pal))]
        thread = 1 + 0.12 * (_u01(_hash(idx, 1, salt).reshape(idx.shape), 1) - 0.5)
        return np.where(first[..., None], ca, cb) * thread[..., None]

    def __call__(self, U, V):
        p, s = self.p, self.s
        P = p["pitch_mm"]
        qu = U + p["meander_mm"] * _noise(U, V, 4.0, s["mu"], 2)
        qv = V + p["meander_mm"] * _noise(U, V, 4.0, s["mv"], 2)
        xu, xv = qu / P, qv / P
        i = np.floor(xu).astype(np.int64)  # warp thread index (threads run along v)
        j = np.floor(xv).astype(np.int64)  # weft thread index (threads run along u)
        a = xu - i - 0.5                   # across the warp thread, pitch units
        b = xv - j - 0.5                   # across the weft thread
        lift, th, half = p["lift_mm"], p["thread_mm"], 0.5 * p["thread_width"]
        # Centre-line height of a thread follows the over/under states at the crossings on both
        # sides of the point, with a smooth (cosine) transition between them.
        cv = xv - 0.5
        j0 = np.floor(cv).astype(np.int64)
        fv = cv - j0
        wv = 0.5 - 0.5 * np.cos(np.pi * fv)
        z0 = np.where(self._warp_on_top(i, j0), lift, -lift)
        z1 = np.where(self._warp_on_top(i, j0 + 1), lift, -lift)
        warp_c = _lerp(z0, z1, wv)
        cu = xu - 0.5
        i0 = np.floor(cu).astype(np.int64)
        fu = cu - i0
        wu = 0.5 - 0.5 * np.cos(np.pi * fu)
        y0 = np.where(self._warp_on_top(i0, j), -lift, lift)
        y1 = np.where(self._warp_on_top(i0 + 1, j), -lift, lift)
        weft_c = _lerp(y0, y1, wu)
        prof_a = np.sqrt(np.clip(1 - (a / half) ** 2, 0, None))
        prof_b = np.sqrt(np.clip(1 - (b / half) ** 2, 0, None))
        # Ply twist: a diagonal ripple on each thread.
        tw_w = np.cos(2 * np.pi * (2.0 * xv + 1.5 * a))
        tw_f = np.cos(2 * np.pi * (2.0 * xu + 1.5 * b))
        warp_h = np.where(prof_a > 0, warp_c + th * prof_a * (1 + 0.08 * tw_w), -np.inf)
        weft_h = np.where(prof_b > 0, weft_c + th * prof_b * (1 + 0.08 * tw_f), -np.inf)
        floor = -lift - 0.2 * th
        on_warp = warp_h >= weft_h
        h = np.maximum(np.maximum(warp_h, weft_h), floor)
        col_w = self._colours(i, p["warp_palette"], s["warp"])
        col_f = self._colours(j, p["weft_palette"], s["weft"])
        L = p["large_scale_mm"]
        dye = p["dye_variation"]
        dye_c = np.stack([1 + dye * _noise(U, V, L, s["dye"], 2), 1 + 0.6 * dye * _noise(U, V, L, s["dye2"], 2),
                          1 - 0.5 * dye * _noise(U, V, L * 1.4, s["dye"] ^ 5, 2)], axis=-1)
        tw = np.where(on_warp, tw_w, tw_f)
        shade = (1 + 0.5 * p["twist"] * tw) * np.where(h > floor + 1e-9, 1.0, 0.35)
        albedo = np.where(on_warp[..., None], col_w, col_f) * dye_c * shade[..., None]
        # Tangent along the top thread: warp runs along v (the frame's y axis), weft along u (x).
        tangent = np.where(on_warp, 0.5 * np.pi, 0.0)
        return _fields(U.shape, albedo, h, p["alpha"], p["ks"], sheen=p["sheen"], tangent=tangent)


class _Fibre:
    """Chaotic fibres: many random curved strands (polylines) of varying direction and depth,
    seeded per lattice cell; the topmost strand at a point sets colour, tangent and roughness."""

    _SEGMENTS = 10

    def __init__(self, p, seed):
        self.p = p
        self.seed = int(seed)
        self.s = {k: _salt(seed, "fibre/" + k) for k in ("dir", "dens", "base", "mix")}
        self._cells: dict = {}
        self.reach = 0.5 * float(p["length_mm"][1]) + float(p["radius_mm"][1]) + 0.5 * p["cell_mm"]

    def _strands(self, cx: int, cy: int):
        key = (cx, cy)
        got = self._cells.get(key)
        if got is not None:
            return got
        p = self.p
        rng = np.random.default_rng([self.s["mix"], self.seed & _M32, cx + (1 << 24), cy + (1 << 24)])
        c = p["cell_mm"]
        centre = np.array([[(cx + 0.5) * c, (cy + 0.5) * c]])
        dens = 1 + p["density_variation"] * _noise(centre[:, 0], centre[:, 1], p["large_scale_mm"], self.s["dens"])[0]
        n = int(rng.poisson(max(p["strands_per_cell"] * dens, 0.0)))
        K = self._SEGMENTS
        p0 = (np.array([cx, cy]) + rng.random((n, 2))) * c
        field_dir = np.pi * _noise(p0[:, 0], p0[:, 1], p["large_scale_mm"], self.s["dir"])
        heading = field_dir + p["direction_spread"] * rng.standard_normal(n)
        length = rng.uniform(*p["length_mm"], size=n)
        k0 = p["curvature"] * rng.standard_normal(n)
        k1 = p["curvature"] * rng.standard_normal(n)
        sgrid = np.linspace(-0.5, 0.5, K + 1)[None, :] * length[:, None]  # arc length from p0
        # Heading along the strand: integrated curvature k0 + k1 * s (a slowly turning curve).
        ang = heading[:, None] + k0[:, None] * sgrid + 0.5 * k1[:, None] * sgrid ** 2
        ds = (length / K)[:, None]
        du = np.cos(ang[:, :-1] + 0.5 * (ang[:, 1:] - ang[:, :-1])) * ds
        dv = np.sin(ang[:, :-1] + 0.5 * (ang[:, 1:] - ang[:, :-1])) * ds
        pu = np.concatenate([np.zeros((n, 1)), np.cumsum(du, axis=1)], axis=1)
        pv = np.concatenate([np.zeros((n, 1)), np.cumsum(dv, axis=1)], axis=1)
        mid = K // 2
        pu = pu - pu[:, mid:mid + 1] + p0[:, :1]
        pv = pv - pv[:, mid:mid + 1] + p0[:, 1:]
        radius = rng.uniform(*p["radius_mm"], size=n)
        z0 = p["layer_mm"] * rng.random(n)
        pal = np.asarray(p["palette"], dtype=np.float64)
        col = pal[rng.integers(0, len(pal), size=n)] * rng.uniform(0.8, 1.15, size=(n, 1))
        at = p["alpha_t"] * rng.uniform(0.8, 1.25, size=n)
        bbox = np.stack([pu.min(1) - radius, pu.max(1) + radius, pv.min(1) - radius, pv.max(1) + radius], axis=1)
        got = (pu, pv, radius, z0, col, at, bbox)
        self._cells[key] = got
        return got

    def __call__(self, U, V):
        p = self.p
        shape = U.shape
        u = U.reshape(-1)
        v = V.reshape(-1)
        base = np.asarray(p["base_color"], dtype=np.float64)
        h = -0.01 + 0.01 * _noise(u, v, 0.3, self.s["base"], 2)
        albedo = np.broadcast_to(base, (u.size, 3)) * (1 + 0.2 * _noise(u, v, 1.0, self.s["base"] ^ 3))[:, None]
        alpha = np.full(u.size, float(p["alpha_base"]))
        alpha_b = alpha.copy()
        tangent = np.zeros(u.size)
        c = p["cell_mm"]
        ulo, uhi, vlo, vhi = u.min(), u.max(), v.min(), v.max()
        cxs = range(int(math.floor((ulo - self.reach) / c)), int(math.floor((uhi + self.reach) / c)) + 1)
        cys = range(int(math.floor((vlo - self.reach) / c)), int(math.floor((vhi + self.reach) / c)) + 1)
        parts = [self._strands(cx, cy) for cy in cys for cx in cxs]
        if parts:
            pu, pv, radius, z0, col, at, bbox = (np.concatenate([q[k] for q in parts]) for k in range(7))
            keep = np.nonzero((bbox[:, 1] >= ulo) & (bbox[:, 0] <= uhi) & (bbox[:, 3] >= vlo) & (bbox[:, 2] <= vhi))[0]
            albedo = albedo.copy()
            for k in keep:
                b = bbox[k]
                sel = np.nonzero((u >= b[0]) & (u <= b[1]) & (v >= b[2]) & (v <= b[3]))[0]
                if sel.size == 0:
                    continue
                su, sv = u[sel, None], v[sel, None]
                au, av = pu[k, :-1][None], pv[k, :-1][None]
                eu, ev = pu[k, 1:][None] - au, pv[k, 1:][None] - av
                t = np.clip(((su - au) * eu + (sv - av) * ev) / (eu * eu + ev * ev), 0, 1)
                du, dv = su - au - t * eu, sv - av - t * ev
                d2 = du * du + dv * dv
                seg = np.argmin(d2, axis=1)
                dmin2 = d2[np.arange(sel.size), seg]
                r = radius[k]
                inside = dmin2 < r * r
                cand = z0[k] + r * np.sqrt(np.clip(1 - dmin2 / (r * r), 0, None))
                top = inside & (cand > h[sel])
                if not top.any():
                    continue
                idx = sel[top]
                sg = seg[top]
                h[idx] = cand[top]
                # Darker towards the strand's edges (the cylinder turns away) and deeper strands.
                shade = 0.75 + 0.25 * np.sqrt(np.clip(1 - dmin2[top] / (r * r), 0, None))
                albedo[idx] = col[k] * shade[:, None] * (0.7 + 0.3 * z0[k] / max(p["layer_mm"], 1e-9))
                alpha[idx] = at[k]
                alpha_b[idx] = p["alpha_b"]
                # Segment direction (du, dv) in the BTF frame is (du, -dv).
                tangent[idx] = np.arctan2(-ev[0, sg], eu[0, sg])
        return _fields(shape, albedo.reshape(shape + (3,)), h.reshape(shape), alpha.reshape(shape), p["ks"],
                       alpha_b=alpha_b.reshape(shape), tangent=tangent.reshape(shape))


_GENERATORS = {"leather": _Leather, "wallpaper": _Wallpaper, "wood": _Wood, "cloth": _Cloth, "fibre": _Fibre}
