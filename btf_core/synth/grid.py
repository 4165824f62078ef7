"""The lazily filled grid cache of a material: heights, per-texel parameters, height gradients and
horizon maps (self-shadowing) at nodes, filled tile by tile (:mod:`btf_core.synth.materials`)."""

from __future__ import annotations

import math

import numpy as np

# Grid nodes per tile side: small enough that evaluating one BTF patch fills little more than the
# patch, large enough that the Python overhead per tile stays negligible.
_TILE = 64


# --------------------------------------------------------------------------------------------
# The cached grid: heights and per-texel parameters at nodes, filled tile by tile on demand.
# --------------------------------------------------------------------------------------------

# Channels of the parameter stack; the horizon elevations (one per azimuth) follow _C_HORIZON.
_C_ALBEDO, _C_ALPHA, _C_ALPHA_B, _C_KS, _C_SHEEN, _C_TX, _C_TY = 0, 3, 4, 5, 6, 7, 8
_C_GU, _C_GV, _C_OCCL, _C_HORIZON = 9, 10, 11, 12


class _Grid:
    """Lazily filled node grid over ``[-margin, w + margin] x [-margin, h + margin]`` mm.

    Level 1 of a tile (heights and the procedural parameters) comes from the generator; level 2
    (height gradient, horizon elevations, occlusion) from the heights of the tile and its
    neighbours. Unfilled parts of the arrays are never touched, so the operating system commits
    memory only for the tiles in use.
    """

    def __init__(self, gen, size_mm, g, margin, n_az, horizon_mm, h_offset, h_lo, h_hi):
        self.gen = gen
        self.g = float(g)
        self.u0 = self.v0 = -float(margin)
        self.nx = int(math.ceil((size_mm[0] + 2 * margin) / g)) + 2
        self.ny = int(math.ceil((size_mm[1] + 2 * margin) / g)) + 2
        self.ntx = -(-self.nx // _TILE)
        self.nty = -(-self.ny // _TILE)
        self.n_az = int(n_az)
        self.h_offset, self.h_lo, self.h_hi = h_offset, h_lo, h_hi
        self.H = np.zeros((self.ny, self.nx), np.float32)
        self.S = np.zeros((self.ny, self.nx, _C_HORIZON + self.n_az), np.float32)
        self.done1 = np.zeros((self.nty, self.ntx), bool)
        self.done2 = np.zeros((self.nty, self.ntx), bool)
        # Horizon search: the distances (in nodes) along each azimuth; dense near the point, where
        # the local slope matters, then geometric out to the longest shadow that can matter.
        far = max(horizon_mm / g, 2.0)
        steps = list(np.arange(1.0, min(8.0, far + 1e-9) + 1e-9))
        while steps[-1] * 1.15 < far:
            steps.append(steps[-1] * 1.15)
        if steps[-1] < far:
            steps.append(far)
        self.steps = np.asarray(steps)
        self.reach2 = int(math.ceil(self.steps[-1])) + 2   # nodes of level 1 needed around a tile
        phi = 2 * np.pi * np.arange(self.n_az) / self.n_az
        self.az_du, self.az_dv = np.cos(phi), -np.sin(phi)   # BTF-frame azimuth -> (u, v) step

    # -- coordinates ----------------------------------------------------------------------
    def node_coords(self, u, v):
        """Fractional node coordinates, clamped into the grid (outside it, values extend the edge)."""
        gx = np.clip((np.asarray(u, np.float64) - self.u0) / self.g, 0.0, self.nx - 1.000001)
        gy = np.clip((np.asarray(v, np.float64) - self.v0) / self.g, 0.0, self.ny - 1.000001)
        return gx, gy

    # -- filling --------------------------------------------------------------------------
    def ensure(self, level: int, u, v, radius_mm: float = 0.0):
        """Fill the tiles that bilinear look-ups within ``radius_mm`` of points ``(u, v)`` touch."""
        gx, gy = self.node_coords(np.ravel(u), np.ravel(v))
        self._ensure_nodes(level, gx, gy, radius_mm / self.g + 1.0)

    def _ensure_nodes(self, level, gx, gy, radius_nodes):
        done = self.done1 if level == 1 else self.done2
        if gx.size == 0:
            return
        # Tile range of each point's box [g - r, g + r + 1] (the +1: the bilinear neighbour).
        tx0 = (np.clip(gx - radius_nodes, 0, self.nx - 1) // _TILE).astype(np.intp)
        tx1 = (np.clip(gx + radius_nodes + 1, 0, self.nx - 1) // _TILE).astype(np.intp)
        ty0 = (np.clip(gy - radius_nodes, 0, self.ny - 1) // _TILE).astype(np.intp)
        ty1 = (np.clip(gy + radius_nodes + 1, 0, self.ny - 1) // _TILE).astype(np.intp)
        need = np.zeros_like(done)
        for dy in range(int((ty1 - ty0).max()) + 1):
            for dx in range(int((tx1 - tx0).max()) + 1):
                need[np.minimum(ty0 + dy, ty1), np.minimum(tx0 + dx, tx1)] = True
        for ty, tx in np.argwhere(need & ~done):
            (self._fill1 if level == 1 else self._fill2)(int(ty), int(tx))

    def _tile_slices(self, ty, tx):
        return (slice(ty * _TILE, min((ty + 1) * _TILE, self.ny)), slice(tx * _TILE, min((tx + 1) * _TILE, self.nx)))

    def _fill1(self, ty, tx):
        sy, sx = self._tile_slices(ty, tx)
        U, V = np.meshgrid(self.u0 + self.g * np.arange(sx.start, sx.stop),
                           self.v0 + self.g * np.arange(sy.start, sy.stop))
        f = self.gen(U, V)
        self.H[sy, sx] = np.clip(f["h"] + self.h_offset, self.h_lo, self.h_hi)
        S = self.S[sy, sx]
        S[..., _C_ALBEDO:_C_ALBEDO + 3] = np.clip(f["albedo"], 0.0, 1.0)
        S[..., _C_ALPHA] = np.clip(f["alpha"], 0.02, 1.0)
        S[..., _C_ALPHA_B] = np.clip(f["alpha_b"], 0.02, 1.0)
        S[..., _C_KS] = np.clip(f["ks"], 0.0, None)
        S[..., _C_SHEEN] = np.clip(f["sheen"], 0.0, None)
        S[..., _C_TX] = np.cos(f["tangent"])
        S[..., _C_TY] = np.sin(f["tangent"])
        self.done1[ty, tx] = True

    def _fill2(self, ty, tx):
        sy, sx = self._tile_slices(ty, tx)
        r = self.reach2
        ty0, ty1 = max(0, (sy.start - r) // _TILE), min(self.nty - 1, (sy.stop - 1 + r) // _TILE)
        tx0, tx1 = max(0, (sx.start - r) // _TILE), min(self.ntx - 1, (sx.stop - 1 + r) // _TILE)
        for j in range(ty0, ty1 + 1):
            for i in range(tx0, tx1 + 1):
                if not self.done1[j, i]:
                    self._fill1(j, i)
        # Heights of the tile plus r nodes around it; beyond the grid the edge value continues.
        y0, y1, x0, x1 = sy.start - r, sy.stop + r, sx.start - r, sx.stop + r
        Hx = self.H[max(y0, 0):min(y1, self.ny), max(x0, 0):min(x1, self.nx)]
        Hx = np.pad(Hx, ((max(0, -y0), max(0, y1 - self.ny)), (max(0, -x0), max(0, x1 - self.nx))), mode="edge")
        ny, nx = sy.stop - sy.start, sx.stop - sx.start
        h0 = Hx[r:r + ny, r:r + nx]
        S = self.S[sy, sx]
        g = self.g
        # Central differences; y of the BTF frame is -v, which the normal's sign takes care of.
        S[..., _C_GU] = (Hx[r:r + ny, r + 1:r + nx + 1] - Hx[r:r + ny, r - 1:r + nx - 1]) / np.float32(2 * g)
        S[..., _C_GV] = (Hx[r + 1:r + ny + 1, r:r + nx] - Hx[r - 1:r + ny - 1, r:r + nx]) / np.float32(2 * g)
        occl = np.zeros((ny, nx), np.float32)
        f32 = np.float32
        for a in range(self.n_az):
            best = np.full((ny, nx), -np.inf, np.float32)
            for t in self.steps:
                # Bilinear sample of the heights at a fixed offset: four shifted windows.
                ou, ov = t * self.az_du[a], t * self.az_dv[a]
                iu, iv = math.floor(ou), math.floor(ov)
                fu, fv = ou - iu, ov - iv
                ya, xa = r + iv, r + iu
                w00 = Hx[ya:ya + ny, xa:xa + nx]
                w01 = Hx[ya:ya + ny, xa + 1:xa + 1 + nx]
                w10 = Hx[ya + 1:ya + 1 + ny, xa:xa + nx]
                w11 = Hx[ya + 1:ya + 1 + ny, xa + 1:xa + 1 + nx]
                hs = w00 * f32((1 - fu) * (1 - fv))
                hs += w01 * f32(fu * (1 - fv))
                hs += w10 * f32((1 - fu) * fv)
                hs += w11 * f32(fu * fv)
                hs -= h0
                hs *= f32(1 / (t * g))
                np.maximum(best, hs, out=best)
            elev = np.arctan(best)
            S[..., _C_HORIZON + a] = elev
            occl += np.sin(np.maximum(elev, 0.0)) ** 2
        # Cosine-weighted fraction of the hemisphere that the relief blocks.
        S[..., _C_OCCL] = occl / self.n_az
        self.done2[ty, tx] = True

    # -- look-ups -------------------------------------------------------------------------
    def corners(self, u, v):
        gx, gy = self.node_coords(u, v)
        x0 = gx.astype(np.intp)
        y0 = gy.astype(np.intp)
        return y0 * self.nx + x0, gx - x0, gy - y0

    def height(self, u, v):
        """Bilinear heights (float64) at (u, v); level 1 must be filled there."""
        i, fx, fy = self.corners(u, v)
        H = self.H.reshape(-1)
        a = H[i]
        b = H[i + 1]
        c = H[i + self.nx]
        d = H[i + self.nx + 1]
        ab = a + (b - a) * fx
        return ab + ((c + (d - c) * fx) - ab) * fy

    def params(self, u, v, dtype=np.float64, channels=slice(None)):
        """Bilinear parameter stack (m, C) at (u, v); the levels holding ``channels`` must be
        filled there."""
        i, fx, fy = self.corners(u, v)
        S = self.S.reshape(-1, self.S.shape[-1])[:, channels]
        fx = fx.astype(dtype)[:, None]
        fy = fy.astype(dtype)[:, None]
        a = S[i].astype(dtype, copy=False)
        b = S[i + 1].astype(dtype, copy=False)
        ab = a + (b - a) * fx
        c = S[i + self.nx].astype(dtype, copy=False)
        d = S[i + self.nx + 1].astype(dtype, copy=False)
        cd = c + (d - c) * fx
        return ab + (cd - ab) * fy
