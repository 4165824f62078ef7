"""The compressed BTF model: eigen-ABRDFs U and eigentextures SxV, per colour channel.

Layouts (see docs/sources.md, BTF formats 1 and 1.5):

* ``"dfmf"`` (Bonn DFMF): one factor pair per decorrelated channel c, ``U_c`` (rows x k_c) and
  ``SxV_c`` (texels x k_c); each channel has its own k_c.
* ``"fmf"`` (Bonn FMF): one factor pair for all channels; U has ``rows * n_channels`` rows with the
  channel index fastest, and all channels share SxV.

Rows are ``view * n_lights + light`` (light index fastest); texels are row-major, ``y * width + x``,
row 0 at the top. Decoded values are linear: factor product, then the colour model is undone,
then the dynamic-range reduction, then the cosine of the light's polar angle is divided out when
the file says it is in the data (as btflib does).

An extrapolated BTF can be held as the sample's factors plus an integer ``index_map``
(target texel -> sample texel); every decoder gathers through it, so nothing of target size is
materialised until a file format needs it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from . import colour
from .errors import BTFValueError
from .sampling import Sampling
from .util import matmul_rows

#: ``decode_at``'s modes beyond the outermost sampled ring, the renderer's default first
BEYOND_MODES = ("cosine", "clamp", "zero")

# Texels per chunk when streaming over eigentextures; 64k x k=64 float32 is 16 MB.
CHUNK_TEXELS = 1 << 16


@dataclass(frozen=True, eq=False)
class Factor:
    """One factorised matrix: ``A ~= U @ SxV.T``.

    U : (rows, k) eigen-ABRDFs; SxV : (texels, k) eigentextures times singular values;
    S : (k,) singular values (informative only; decoding does not use them). Arrays keep the
    dtype they were stored with (float16 in Bonn files) and may be read-only memory maps.
    """

    U: np.ndarray
    SxV: np.ndarray
    S: np.ndarray

    def __post_init__(self):
        if self.U.ndim != 2 or self.SxV.ndim != 2 or self.S.ndim != 1:
            raise BTFValueError("Factor: expected U and SxV as 2-D arrays and S as a 1-D array")
        k = self.U.shape[1]
        if self.SxV.shape[1] != k or self.S.shape[0] != k:
            raise BTFValueError(
                f"Factor: U has {k} components, SxV {self.SxV.shape[1]}, S {self.S.shape[0]}; expected equal")

    @property
    def k(self) -> int:
        return int(self.U.shape[1])


@dataclass(frozen=True, eq=False)
class BonnHeader:
    """Header fields of a Bonn file that the model keeps only so that a rewrite is faithful."""

    signature: str | None = None
    meta_version: int = 4
    measurement_setup: bytes = b""
    image_sensor: bytes = b""
    light_source: bytes = b""
    rgb_scale_factor: tuple[float, float, float] = (1.0, 1.0, 1.0)
    xml: bytes = b""
    channel_names: tuple[bytes, ...] | None = None
    rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))
    colour_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    colour_matrix: np.ndarray = field(default_factory=lambda: np.eye(3, dtype=np.float32))
    fmf_header_version: int = 2
    height_map: np.ndarray | None = None  # (h, w) float16, FMF12 header version >= 2
    scalar_sizes: tuple[int, ...] | None = None  # per factor, as stored
    transposed: tuple[bool, ...] | None = None  # per factor: file stored (texels x k) first


@dataclass(frozen=True, eq=False)
class CompressedBTF:
    """An SVD-compressed BTF.

    Attributes
    ----------
    layout : "dfmf" or "fmf".
    factors : list of :class:`Factor` (one per channel for DFMF, one for FMF).
    width, height : size in texels of the BTF (of the target when ``index_map`` is set).
    lights, views : :class:`~btf_core.sampling.Sampling` of the light and view directions.
    colour_model : Bonn colour-model id (0 RGB, 1 YUV, 11 Ylog/U÷Y/V÷Y, ...).
    dynamic_range : FMF dynamic-range reduction method (0 none, else log(x + 1e-5)).
    cosine_flag : the data includes cos(theta_light); decoding divides it out.
    ppmm : texels per millimetre (the Bonn field), 0 when unknown.
    channel_names : names of the channels (R, G, B unless multispectral).
    index_map : optional (height * width,) integer array of sample texels; then SxV has
        ``sample_width * sample_height`` rows.
    header : Bonn header fields kept for faithful rewriting.

    Example
    -------
    >>> from btf_core.sampling import small_sampling
    >>> s = small_sampling(0)
    >>> rng = np.random.default_rng(0)
    >>> f = [Factor(rng.random((49, 2)), rng.random((12, 2)), np.ones(2)) for _ in range(3)]
    >>> btf = CompressedBTF("dfmf", f, 4, 3, s, s, colour_model=0)
    >>> btf.decode_image(light=0, view=0).shape
    (3, 4, 3)
    """

    layout: str
    factors: list
    width: int
    height: int
    lights: Sampling
    views: Sampling
    colour_model: int = colour.RGB
    dynamic_range: int = 0
    cosine_flag: bool = False
    ppmm: float = 0.0
    channel_names: tuple = ("R", "G", "B")
    index_map: np.ndarray | None = None
    sample_width: int | None = None
    sample_height: int | None = None
    header: BonnHeader = field(default_factory=BonnHeader)
    source: str | None = None

    def __post_init__(self):
        if self.layout not in ("dfmf", "fmf"):
            raise BTFValueError(f"layout {self.layout!r}; expected 'dfmf' or 'fmf'")
        if self.width < 1 or self.height < 1:
            raise BTFValueError(f"size {self.width} x {self.height}; expected positive")
        nc = len(self.channel_names)
        if self.layout == "dfmf" and len(self.factors) != nc:
            raise BTFValueError(f"DFMF needs one factor per channel: {len(self.factors)} factors, {nc} channels")
        if self.layout == "fmf" and len(self.factors) != 1:
            raise BTFValueError(f"FMF has exactly one factor; got {len(self.factors)}")
        rows = self.n_rows * (nc if self.layout == "fmf" else 1)
        for c, f in enumerate(self.factors):
            if f.U.shape[0] != rows:
                raise BTFValueError(f"factor {c}: U has {f.U.shape[0]} rows; expected {rows} "
                                    f"({self.views.count} views x {self.lights.count} lights"
                                    + (f" x {nc} channels)" if self.layout == "fmf" else ")"))
            if f.SxV.shape[0] != self.n_sample_texels:
                raise BTFValueError(f"factor {c}: SxV has {f.SxV.shape[0]} rows; expected {self.n_sample_texels} texels")
        if self.index_map is not None:
            im = np.asarray(self.index_map)
            if im.shape != (self.width * self.height,) or not np.issubdtype(im.dtype, np.integer):
                raise BTFValueError(f"index_map: shape {im.shape}, dtype {im.dtype}; expected "
                                    f"({self.width * self.height},) integers")
            if im.size and (im.min() < 0 or im.max() >= self.n_sample_texels):
                raise BTFValueError(f"index_map: values in [{im.min()}, {im.max()}]; expected "
                                    f"0 to {self.n_sample_texels - 1}")

    # ---- sizes ---------------------------------------------------------------------------
    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    @property
    def n_lights(self) -> int:
        return self.lights.count

    @property
    def n_views(self) -> int:
        return self.views.count

    @property
    def n_rows(self) -> int:
        """Rows per channel: one per (view, light) pair."""
        return self.n_lights * self.n_views

    @property
    def n_texels(self) -> int:
        return self.width * self.height

    @property
    def n_sample_texels(self) -> int:
        if self.index_map is None:
            return self.n_texels
        return int(self.sample_width) * int(self.sample_height)

    @property
    def ks(self) -> tuple[int, ...]:
        """Components per channel."""
        if self.layout == "fmf":
            return (self.factors[0].k,) * self.n_channels
        return tuple(f.k for f in self.factors)

    @property
    def pitch_mm(self) -> float | None:
        """Texel pitch in millimetres, or None when the file does not say."""
        return 1.0 / self.ppmm if self.ppmm > 0 else None

    def row(self, light, view) -> np.ndarray:
        """Row index of (light, view) index pairs: ``view * n_lights + light``."""
        light = np.asarray(light)
        view = np.asarray(view)
        if np.any((light < 0) | (light >= self.n_lights)) or np.any((view < 0) | (view >= self.n_views)):
            raise BTFValueError(f"light or view index out of range; expected 0 <= light < {self.n_lights}, "
                                f"0 <= view < {self.n_views}")
        return view * self.n_lights + light

    # ---- channel access ------------------------------------------------------------------
    @cached_property
    def _U32(self) -> list[np.ndarray]:
        # U is small (rows x k); a float32 copy per channel makes every decode a BLAS call.
        nc = self.n_channels
        if self.layout == "fmf":
            U = np.asarray(self.factors[0].U, dtype=np.float32)
            return [np.ascontiguousarray(U[c::nc]) for c in range(nc)]
        return [np.asarray(f.U, dtype=np.float32) for f in self.factors]

    def channel_U(self, c: int) -> np.ndarray:
        """(n_rows, k_c) float32 eigen-ABRDFs of channel ``c``."""
        return self._U32[c]

    def channel_SxV(self, c: int) -> np.ndarray:
        """(n_sample_texels, k_c) eigentextures of channel ``c``, as stored (no copy)."""
        return self.factors[0 if self.layout == "fmf" else c].SxV

    def sample_texel(self, texels) -> np.ndarray:
        """Map texel indices of this BTF to rows of SxV (identity unless there is an index map)."""
        t = np.asarray(texels, dtype=np.int64)
        if np.any((t < 0) | (t >= self.n_texels)):
            raise BTFValueError(f"texel index out of range; expected 0 to {self.n_texels - 1}")
        return t if self.index_map is None else np.asarray(self.index_map)[t].astype(np.int64)

    def _distinct_factors(self):
        """(factor index, channels it serves) pairs, so FMF's shared SxV is gathered once."""
        if self.layout == "fmf":
            return [(0, list(range(self.n_channels)))]
        return [(c, [c]) for c in range(self.n_channels)]

    # ---- decoding ------------------------------------------------------------------------
    def _finish(self, raw: np.ndarray, lights: np.ndarray | None) -> np.ndarray:
        """Factor-space values (..., C) -> linear values (..., C); lights broadcast to raw[..., 0]."""
        v = colour.to_rgb(raw, self.colour_model, mean=self.header.colour_mean, matrix=self.header.colour_matrix)
        v = colour.restore_dynamic_range(v, self.dynamic_range)
        if self.cosine_flag and lights is not None:
            cos = np.cos(self.lights.theta)[lights]
            v = v / np.maximum(cos, 1e-6)[..., None]
        return v

    def decode_raw(self, texels, rows) -> np.ndarray:
        """Factor-space values (m, C) of ``texels`` (m,) at ``rows`` (m,) (no colour model undone)."""
        t = self.sample_texel(texels)
        r = np.asarray(rows, dtype=np.int64)
        t, r = np.broadcast_arrays(t, r)
        out = np.empty(t.shape + (self.n_channels,), np.float64)
        for fi, chans in self._distinct_factors():
            sxv = np.asarray(self.factors[fi].SxV[t.reshape(-1)], dtype=np.float32)
            for c in chans:
                u = self.channel_U(c)[r.reshape(-1)]
                out[..., c] = np.einsum("ij,ij->i", u, sxv, dtype=np.float64).reshape(t.shape)
        return out

    def decode_sxv_rows(self, sxv_rows, rows=None) -> np.ndarray:
        """Linear values (n, m, C) of SxV rows ``sxv_rows`` (n,) (sample texels: no index map) at the
        BTF rows ``rows`` (m,) (``view * n_lights + light``; every row by default): one matrix
        product per channel (:func:`~btf_core.util.matmul_rows`: a texel decodes alike whatever
        block it is in), then the file's colour model, dynamic range and cosine convention."""
        t = np.asarray(sxv_rows, np.int64).reshape(-1)
        r = np.arange(self.n_rows) if rows is None else np.asarray(rows, np.int64).reshape(-1)
        raw = np.empty((t.size, r.size, self.n_channels), np.float64)
        for fi, chans in self._distinct_factors():
            sxv = np.asarray(self.factors[fi].SxV[t], np.float32)
            for c in chans:
                raw[:, :, c] = matmul_rows(sxv, self.channel_U(c) if rows is None else self.channel_U(c)[r])
        return self._finish(raw, (r % self.n_lights)[None, :])

    def decode_values(self, texels, lights, views) -> np.ndarray:
        """Linear values (m, C) for arrays of texel, light and view indices (broadcast together)."""
        texels, lights, views = np.broadcast_arrays(np.asarray(texels), np.asarray(lights), np.asarray(views))
        raw = self.decode_raw(texels, self.row(lights, views))
        return self._finish(raw, lights)

    def decode_abrdf(self, x: int, y: int) -> np.ndarray:
        """The full ABRDF of texel (x, y): (n_views, n_lights, C) linear values."""
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise BTFValueError(f"texel ({x}, {y}) outside {self.width} x {self.height}")
        t = int(self.sample_texel(y * self.width + x))
        return self.decode_sxv_rows([t])[0].reshape(self.n_views, self.n_lights, self.n_channels)

    def decode_image(self, light: int, view: int) -> np.ndarray:
        """The image for one (light, view) index pair: (height, width, C) float32, linear."""
        r = int(self.row(light, view))
        ns = self.n_sample_texels
        raw = np.empty((ns, self.n_channels), np.float32)
        for fi, chans in self._distinct_factors():
            SxV = self.factors[fi].SxV
            us = [self.channel_U(c)[r] for c in chans]
            for s in range(0, ns, CHUNK_TEXELS):
                block = np.asarray(SxV[s:s + CHUNK_TEXELS], dtype=np.float32)
                for c, u in zip(chans, us):
                    raw[s:s + CHUNK_TEXELS, c] = block @ u
        if self.index_map is not None:
            raw = raw[np.asarray(self.index_map)]
        img = self._finish(raw, np.full(1, light))
        return img.astype(np.float32).reshape(self.height, self.width, self.n_channels)

    def decode_image_at(self, light_dir, view_dir) -> np.ndarray:
        """The image (height, width, C) for one light and one view direction (3,) in the BTF frame:
        exact for sampled directions, else the barycentric blend of up to 3 x 3 sampled images
        (the same angular interpolation as :meth:`decode_at`, without spatial filtering)."""
        li, lw = self._light_interp.weights(np.asarray(light_dir, dtype=np.float64).reshape(1, 3))
        vi, vw = self._view_interp.weights(np.asarray(view_dir, dtype=np.float64).reshape(1, 3))
        img = np.zeros((self.height, self.width, self.n_channels), np.float64)
        for a in range(3):
            for b in range(3):
                w = lw[0, a] * vw[0, b]
                if w > 0:
                    img += w * self.decode_image(int(li[0, a]), int(vi[0, b]))
        return img.astype(np.float32)

    def decode_at(self, u, v, light_dirs, view_dirs, *, beyond: str = "clamp", wrap: bool = False,
                  chunk: int = 4096) -> np.ndarray:
        """Values at continuous texel positions and arbitrary directions: (m, C) linear.

        Parameters
        ----------
        u, v : (m,) texel coordinates (column, row; texel centres at integers, row 0 at top),
            filtered bilinearly (edges clamped, or wrapped with ``wrap=True``).
        light_dirs, view_dirs : (m, 3) directions in the BTF frame, interpolated barycentrically
            over a Delaunay triangulation of each sampling in the parabolic plane (as the Bonn
            and Tempest readers do). Beyond the outermost ring (75 deg for Dome I),
            ``beyond="clamp"`` uses the nearest point of the sampled region's boundary and
            ``beyond="zero"`` returns 0; directions below the horizon give 0 in every mode.
            ``beyond="cosine"`` clamps too, but a light beyond the ring keeps the boundary's
            BRDF rather than its value: for a file whose values hold ``cos theta_light`` (no
            cosine flag) the clamped value is divided by the interpolated cosine of the sampled
            lights and multiplied by the light's own, so that the reflection falls to 0 at the
            horizon as the cosine does (with the cosine flag, decoding has divided it out and
            the caller multiplies the true cosine back in: the same as ``"clamp"``).

        Each of the 4 x 9 neighbouring samples is fully decoded before weighting, because the
        colour models are non-linear (log) in the factor space.
        """
        from .interp import bilinear_texels, combine_weights
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        L = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        V = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        m = u.size
        if not (v.size == m and L.shape[0] == m and V.shape[0] == m):
            raise BTFValueError(f"decode_at: u, v, light_dirs, view_dirs have {u.size}, {v.size}, "
                                f"{L.shape[0]}, {V.shape[0]} entries; expected equal counts")
        out = np.empty((m, self.n_channels), np.float64)
        if beyond not in BEYOND_MODES:
            raise BTFValueError(f"decode_at: beyond={beyond!r}; expected one of {', '.join(BEYOND_MODES)}")
        li, lw, far = self._light_interp.weights(L, beyond="zero" if beyond == "zero" else "clamp",
                                                 return_outside=True)
        vi, vw = self._view_interp.weights(V, beyond="zero" if beyond == "zero" else "clamp")
        light_scale = None
        if beyond == "cosine" and not self.cosine_flag and far.any():
            cos_sampled = np.sum(lw[far] * np.cos(self.lights.theta)[li[far]], axis=1)
            cos_own = L[far, 2] / np.linalg.norm(L[far], axis=1)
            light_scale = (far, cos_own / np.maximum(cos_sampled, 1e-6))
        rows, rw = combine_weights(li, lw, vi, vw, self.n_lights)
        lights_of_rows = rows % self.n_lights
        tex, tw = bilinear_texels(u, v, self.width, self.height, wrap=wrap)
        for s in range(0, m, chunk):
            sl = slice(s, s + chunk)
            n = rows[sl].shape[0]
            # (n, 4 texels, 9 rows) triples, decoded in one gather.
            T = np.broadcast_to(tex[sl][:, :, None], (n, 4, 9))
            R = np.broadcast_to(rows[sl][:, None, :], (n, 4, 9))
            Ls = np.broadcast_to(lights_of_rows[sl][:, None, :], (n, 4, 9))
            vals = self._finish(self.decode_raw(T, R), Ls)
            w = tw[sl][:, :, None] * rw[sl][:, None, :]
            out[sl] = np.einsum("nab,nabc->nc", w, vals)
        if light_scale is not None:
            out[light_scale[0]] *= light_scale[1][:, None]
        return out

    @cached_property
    def _light_interp(self):
        from .interp import DirectionInterpolator
        return DirectionInterpolator(self.lights.vectors)

    @cached_property
    def _view_interp(self):
        from .interp import DirectionInterpolator
        if self.views.same_as(self.lights):
            return self._light_interp
        return DirectionInterpolator(self.views.vectors)

    # ---- derived BTFs --------------------------------------------------------------------
    def crop(self, x0: int, y0: int, width: int, height: int) -> "CompressedBTF":
        """A sample cut out of this BTF: the same U, the SxV rows of the window (a copy)."""
        if width < 1 or height < 1 or x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise BTFValueError(f"crop ({x0}, {y0}, {width} x {height}) does not fit in "
                                f"{self.width} x {self.height}")
        yy, xx = np.mgrid[y0:y0 + height, x0:x0 + width]
        texels = (yy * self.width + xx).reshape(-1)
        if self.index_map is not None:
            return replace(self, width=width, height=height, index_map=np.asarray(self.index_map)[texels].copy(),
                           source=None)
        factors = [Factor(f.U, np.ascontiguousarray(f.SxV[texels]), f.S) for f in self.factors]
        return replace(self, factors=factors, width=width, height=height, source=None)

    def with_index_map(self, index_map, width: int, height: int) -> "CompressedBTF":
        """A BTF of ``width x height`` texels whose texel i copies texel ``index_map[i]`` of this one."""
        im = np.asarray(index_map)
        if self.index_map is not None:  # compose, so the result still points at real SxV rows
            im = np.asarray(self.index_map)[im]
        return replace(self, width=int(width), height=int(height), index_map=im,
                       sample_width=self.sample_width or self.width,
                       sample_height=self.sample_height or self.height, source=None)

    def iter_sxv_tiles(self, factor: int, chunk: int = CHUNK_TEXELS):
        """Yield (start, block) of the target-size SxV of ``factor`` in texel order, gathering
        through the index map; used by writers to stream large outputs."""
        SxV = self.factors[factor].SxV
        for s in range(0, self.n_texels, chunk):
            if self.index_map is None:
                yield s, SxV[s:s + chunk]
            else:
                yield s, SxV[np.asarray(self.index_map[s:s + chunk], dtype=np.int64)]

    def materialise(self) -> "CompressedBTF":
        """The same BTF with the index map applied to SxV (target-size eigentextures in memory)."""
        if self.index_map is None:
            return self
        im = np.asarray(self.index_map, dtype=np.int64)
        factors = [Factor(f.U, np.ascontiguousarray(f.SxV[im]), f.S) for f in self.factors]
        return replace(self, factors=factors, index_map=None, sample_width=None, sample_height=None, source=None)
