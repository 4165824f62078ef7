"""Export a compressed BTF for the exact OSL preview in Blender (``blender_addon/preview.py``).

The shader (``blender_addon/osl/btf_preview.osl``) evaluates the BTF with *the core's own
interpolation*, so that Cycles reproduces :func:`btf_core.render.render_btf` to float precision:
bilinear over texels (wrapped), barycentric over the Delaunay triangulations of the light and view
samplings in the parabolic plane, nearest boundary point beyond the outermost ring, where a light
keeps the boundary's BRDF and its own cosine (``beyond="cosine"``, the renderer's default), and
each of the 4 x 9 neighbouring samples fully decoded (colour model, dynamic range, cosine) before
weighting, exactly as :meth:`~btf_core.model.CompressedBTF.decode_at` does. Nothing
is resampled onto a coarser grid, so there is no resampling error to trade against memory: a 4-D
(light x view) grid fine enough for a specular lobe would take gigabytes, whereas the eigen-ABRDFs
at their sampled rows plus a triangle look-up take a few MB.

Files written to the output folder (all float32 OpenEXR; OSL reads them with ``texture()`` in
``"closest"`` mode at texel centres, so every value is read back exactly):

``<name>_osl.json``
    What the shader needs besides the images (see :func:`export_osl` for the keys).
``<name>_sxv_<c>.exr``
    Eigentextures ``SxV`` of channel ``c`` (DFMF: one file per channel; FMF: one file shared by all
    channels), ``sample_width x sample_height`` pixels, one image channel per component, padded with
    zeros to a multiple of 4 so that the shader reads them four at a time (``"firstchannel"``).
    Pixel (x, y) is sample texel ``y * sample_width + x``.
``<name>_u_<c>.exr``
    Eigen-ABRDFs ``U`` of channel ``c``: ``n_lights x n_views`` pixels, pixel (light, view) holds row
    ``view * n_lights + light``; channels as above.
``<name>_index.exr`` (only for a BTF with an index map, e.g. an extrapolation)
    ``width x height`` pixels, 2 channels: the column and row of the sample texel that target texel
    (x, y) copies. The eigentextures then stay at sample size, as in the core.
``<name>_lights.exr``, ``<name>_views.exr`` (one file when the samplings are equal)
    The direction look-up of one sampling, :func:`direction_table`.

Channels are named ``k000``, ``k001``, ... so that OpenEXR's alphabetical channel order is the
component order.

Example
-------
>>> import tempfile
>>> from btf_core.sampling import small_sampling
>>> from btf_core.model import CompressedBTF, Factor
>>> s = small_sampling(1)
>>> rng = np.random.default_rng(0)
>>> f = [Factor(rng.random((s.count ** 2, 3)), rng.random((12, 3)), np.ones(3)) for _ in range(3)]
>>> btf = CompressedBTF("dfmf", f, 4, 3, s, s, colour_model=1, ppmm=10.0)
>>> with tempfile.TemporaryDirectory() as d:
...     info = read_osl_export(export_osl(btf, d, "demo", lookup_size=64))
>>> info["k"], info["kmax"], info["files"]["sxv"]
([3, 3, 3], 4, ['demo_sxv_0.exr', 'demo_sxv_1.exr', 'demo_sxv_2.exr'])
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from . import colour
from .errors import BTFFormatError, BTFUnsupportedError, BTFValueError
from .interp import DirectionInterpolator, parabolic_projection
from .publish import image_write_error
from .util import atomic_output

__all__ = ["FORMAT", "VERSION", "KMAX", "DirectionTable", "direction_table", "table_weights", "export_osl",
           "read_osl_export", "evaluate_export"]

FORMAT = "btf-osl"
VERSION = 1
#: Components per channel the shader holds in its arrays (btf_preview.osl's KMAX).
KMAX = 256
#: Default look-up resolution over the parabolic square [-1, 1]^2: 512 px is 0.004 units a pixel
#: (0.2 degrees at the zenith), against ~0.1 units between Dome I directions.
LOOKUP_SIZE = 512
#: Barycentric tolerance of the table walk (float32 round-off of the shader, with a margin).
WALK_EPS = 1e-6
#: Steps of the table walk; a start in the right triangle or a neighbour needs 1-2.
WALK_STEPS = 8

_HEADER_ROWS = 5  # rows below the look-up: vertices, triangles, neighbours, edges (2 rows)


class DirectionTable:
    """The look-up image of one angular sampling, as the shader reads it.

    ``image`` (H, W, 4) float32 with ``R = size`` look-up rows and five table rows below them
    (``W = max(R, vertices, triangles, hull edges)``); integers are stored as exact floats:

    * rows ``0 .. R-1``, columns ``0 .. R-1`` (channel 0): the start of the walk for parabolic
      point ``p`` in pixel ``(i, j) = floor((p + 1) / 2 * R)`` (column from x, row from y):
      ``t >= 0`` the triangle holding the pixel's centre, or ``-(e + 1)`` for the hull edge ``e``
      nearest to a centre outside the hull;
    * row ``R``: vertex ``i``: parabolic ``x, y`` and ``cos theta`` (what decoding divides out);
    * row ``R + 1``: triangle ``t``: its vertices ``v0, v1, v2``;
    * row ``R + 2``: triangle ``t``: across the edge opposite ``v_j``, the neighbouring triangle
      (``>= 0``) or ``-(e + 1)`` for hull edge ``e``;
    * row ``R + 3``: hull edge ``e``: its vertices ``a, b``, the triangle it bounds and the slot
      (0-2) of that triangle's third vertex;
    * row ``R + 4``: hull edge ``e``: the other hull edge at ``a`` and the one at ``b``.

    The hull edges are the core's (:class:`~btf_core.interp.DirectionInterpolator`): facet ``j``
    of simplex ``s`` without a neighbour, ``a, b = s[(j + 1) % 3], s[(j + 2) % 3]``.
    """

    def __init__(self, directions, size: int = LOOKUP_SIZE):
        size = int(size)
        if size < 8:
            raise BTFValueError(f"direction table: look-up size {size}; expected at least 8 pixels")
        theta = getattr(directions, "theta", None)
        interp = DirectionInterpolator(directions)
        tri = interp.triangulation
        pts = interp.points
        simp = tri.simplices.astype(np.int64)
        nbr = tri.neighbors.astype(np.int64)
        s_idx, j_idx = np.nonzero(nbr == -1)
        edges = np.stack([simp[s_idx, (j_idx + 1) % 3], simp[s_idx, (j_idx + 2) % 3], s_idx, j_idx], axis=1)
        n_e = edges.shape[0]
        codes = nbr.copy()
        codes[s_idx, j_idx] = -(np.arange(n_e) + 1)
        # The other hull edge at each end: every vertex of a convex polygon has exactly two.
        at_vertex: dict[int, list[int]] = {}
        for e, (a, b) in enumerate(edges[:, :2]):
            at_vertex.setdefault(int(a), []).append(e)
            at_vertex.setdefault(int(b), []).append(e)
        if any(len(v) != 2 for v in at_vertex.values()):
            raise BTFValueError("direction table: the sampling's hull is not a simple polygon")
        other = lambda v, e: next(x for x in at_vertex[int(v)] if x != e)
        adj = np.array([[other(a, e), other(b, e)] for e, (a, b) in enumerate(edges[:, :2])], np.int64)

        c = (np.arange(size) + 0.5) * (2.0 / size) - 1.0
        py, px = np.meshgrid(c, c, indexing="ij")  # row j <- y, column i <- x
        centres = np.stack([px.ravel(), py.ravel()], axis=1)
        start = tri.find_simplex(centres).astype(np.int64)
        out = start < 0
        if out.any():
            ei, _ = interp._nearest_edge(centres[out])  # the core's own choice of boundary edge
            start[out] = -(ei + 1)

        n_v, n_t = pts.shape[0], simp.shape[0]
        if max(n_v, n_t, n_e) >= 1 << 24:
            raise BTFValueError("direction table: more than 2^24 entries cannot be stored as exact floats")
        width = max(size, n_v, n_t, n_e)
        img = np.zeros((size + _HEADER_ROWS, width, 4), np.float32)
        img[:size, :size, 0] = start.reshape(size, size)
        # What decoding divides out: cos(theta) of the sampled light, as CompressedBTF._finish.
        cos = np.cos(np.asarray(theta, np.float64)) if theta is not None else interp.directions[:, 2]
        img[size, :n_v, 0:2] = pts
        img[size, :n_v, 2] = cos
        img[size + 1, :n_t, 0:3] = simp
        img[size + 2, :n_t, 0:3] = codes
        img[size + 3, :n_e, 0:4] = edges
        img[size + 4, :n_e, 0:2] = adj
        self._set(size, img, (n_v, n_t, n_e))

    def _set(self, size, img, counts):
        n_v, n_t, n_e = (int(x) for x in counts)
        self.size = int(size)
        self.image = img
        self.counts = {"vertices": n_v, "triangles": n_t, "edges": n_e}
        self.points = img[size, :n_v, 0:2].astype(np.float64)
        self.cos_theta = img[size, :n_v, 2].astype(np.float64)
        self.simplices = img[size + 1, :n_t, 0:3].astype(np.int64)
        self.codes = img[size + 2, :n_t, 0:3].astype(np.int64)
        self.edges = img[size + 3, :n_e, 0:4].astype(np.int64)
        self.adjacent = img[size + 4, :n_e, 0:2].astype(np.int64)

    @classmethod
    def from_image(cls, image, size: int, counts: dict) -> "DirectionTable":
        """The table read back from its image and the counts of :attr:`counts` (in the json)."""
        t = cls.__new__(cls)
        t._set(int(size), np.asarray(image, np.float32), (counts["vertices"], counts["triangles"], counts["edges"]))
        return t


def direction_table(directions, size: int = LOOKUP_SIZE) -> np.ndarray:
    """The (size + 5, W, 4) float32 look-up image of a sampling; see :class:`DirectionTable`."""
    return DirectionTable(directions, size).image


def _bary(table: DirectionTable, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (m, 3) of points p (m, 2) in triangles t (m,)."""
    v = table.points[table.simplices[t]]  # (m, 3, 2)
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    cross = lambda u, w: u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    area = cross(b - a, c - a)
    w0 = cross(b - p, c - p) / area
    w1 = cross(c - p, a - p) / area
    return np.stack([w0, w1, 1.0 - w0 - w1], axis=1)


def _project(table: DirectionTable, e: np.ndarray, p: np.ndarray):
    a = table.points[table.edges[e, 0]]
    d = table.points[table.edges[e, 1]] - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
    r = p - (a + t[:, None] * d)
    return t, np.einsum("ij,ij->i", r, r)


def table_weights(table: DirectionTable, queries) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices (m, 3) and weights (m, 3) of query directions (m, 3), found the way the shader
    finds them: start at the look-up pixel, walk across triangle edges while a barycentric
    coordinate is negative, and outside the hull move along the hull to the nearest boundary point.

    A numpy transcription of ``btf_weights`` in ``btf_preview.osl``: the tests check it against
    :meth:`~btf_core.interp.DirectionInterpolator.weights` (``beyond="clamp"``).
    """
    q = np.asarray(queries, np.float64).reshape(-1, 3)
    m = q.shape[0]
    idx = np.zeros((m, 3), np.int64)
    w = np.zeros((m, 3))
    up = q[:, 2] > 0
    if not up.any():
        return idx, w
    qn = q[up] / np.linalg.norm(q[up], axis=1, keepdims=True)
    p = parabolic_projection(qn)
    R = table.size
    ij = np.clip(np.floor((p + 1.0) * 0.5 * R).astype(np.int64), 0, R - 1)
    code = table.image[ij[:, 1], ij[:, 0], 0].astype(np.int64)
    done = np.zeros(p.shape[0], bool)
    out_i = np.zeros((p.shape[0], 3), np.int64)
    out_w = np.zeros((p.shape[0], 3))
    for _ in range(WALK_STEPS):
        todo = ~done
        if not todo.any():
            break
        tri_mode = todo & (code >= 0)
        if tri_mode.any():
            k = np.flatnonzero(tri_mode)
            b = _bary(table, code[k], p[k])
            j = np.argmin(b, axis=1)
            inside = b[np.arange(k.size), j] >= -WALK_EPS
            ki = k[inside]
            bi = np.maximum(b[inside], 0.0)
            out_i[ki] = table.simplices[code[ki]]
            out_w[ki] = bi / bi.sum(axis=1, keepdims=True)
            done[ki] = True
            ko = k[~inside]
            code[ko] = table.codes[code[ko], j[~inside]]
        edge_mode = todo & (code < 0) & ~done
        if edge_mode.any():
            k = np.flatnonzero(edge_mode)
            e = -code[k] - 1
            tri_e = table.edges[e, 2]
            # Back inside across this edge (the third vertex's coordinate >= 0): a triangle walk again.
            b = _bary(table, tri_e, p[k])
            third = table.edges[e, 3]
            back = b[np.arange(k.size), third] >= -WALK_EPS
            code[k[back]] = tri_e[back]
            k, e = k[~back], e[~back]
            if k.size:
                t0, d0 = _project(table, e, p[k])
                ea, eb = table.adjacent[e, 0], table.adjacent[e, 1]
                ta, da = _project(table, ea, p[k])
                tb, db = _project(table, eb, p[k])
                go_a = (da < d0) & (da <= db)
                go_b = (db < d0) & ~go_a
                stay = ~(go_a | go_b)
                code[k[go_a]] = -(ea[go_a] + 1)
                code[k[go_b]] = -(eb[go_b] + 1)
                ks, es, ts = k[stay], e[stay], t0[stay]
                out_i[ks] = np.column_stack([table.edges[es, 0], table.edges[es, 1], table.edges[es, 0]])
                out_w[ks] = np.column_stack([1.0 - ts, ts, np.zeros_like(ts)])
                done[ks] = True
    if not done.all():
        raise BTFValueError(f"direction table: {int((~done).sum())} queries did not settle in {WALK_STEPS} steps")
    idx[up], w[up] = out_i, out_w
    return idx, w


def _write_exr(path: Path, data: np.ndarray, attributes: dict | None = None) -> None:
    """float32 EXR of (H, W, C) with channels k000, k001, ... (alphabetical = component order)."""
    import OpenImageIO as oiio
    h, w, c = data.shape
    with atomic_output(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise BTFValueError(f"{path}: OpenImageIO cannot write EXR ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
        spec.channelnames = tuple(f"k{i:03d}" for i in range(c))
        spec.attribute("compression", "zip")
        for k, v in (attributes or {}).items():
            spec.attribute(k, v)
        if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(data, np.float32)) \
                or not out.close():
            raise image_write_error(path, out.geterror())


def _pad4(a: np.ndarray) -> np.ndarray:
    c = a.shape[-1]
    pad = (-c) % 4
    if pad == 0:
        return a
    return np.concatenate([a, np.zeros(a.shape[:-1] + (pad,), a.dtype)], axis=-1)


def export_osl(btf, out_dir, name: str | None = None, *, lookup_size: int = LOOKUP_SIZE) -> Path:
    """Write the images and ``<name>_osl.json`` of ``btf`` for the OSL preview; returns the json path.

    Parameters
    ----------
    btf : :class:`~btf_core.model.CompressedBTF` with 3 channels and a texel pitch.
    out_dir : output folder (created).
    name : file-name stem (default: the BTF file's stem, else ``"btf"``).
    lookup_size : pixels per side of the direction look-ups (:class:`DirectionTable`).

    The json holds ``format`` ("btf-osl"), ``version``, ``name``, ``width``, ``height`` (texels),
    ``sample_width``, ``sample_height`` (of the eigentextures), ``texel_mm`` [du, dv], ``size_mm``,
    ``layout``, ``k`` (per channel), ``kmax`` (padded to 4), ``colour_model``, ``colour_mean`` (3),
    ``colour_matrix`` (3 x 3, rows; PCA: rgb = v @ matrix + mean), ``dynamic_range``,
    ``cosine_flag``, ``n_lights``, ``n_views``, ``lookup_size``, ``files`` {``sxv``: 3 names,
    ``u``: 3 names, ``index``: name or null, ``lights``, ``views``} and ``source``. Every file is
    written under a temporary name and renamed when complete.
    """
    nc = btf.n_channels
    src = btf.source or "BTF"
    if nc != 3:
        raise BTFValueError(f"{src}: {nc} channels; the OSL preview expects RGB (3 channels)")
    if btf.pitch_mm is None:
        raise BTFValueError(f"{src}: no texel pitch (ppmm is 0); the preview needs the texture's physical size")
    if int(btf.colour_model) not in colour.SUPPORTED_MODELS:
        raise BTFUnsupportedError(f"{src}: colour model {btf.colour_model} ({colour.model_name(btf.colour_model)}) "
                                  "cannot be decoded; supported: " + ", ".join(map(str, colour.SUPPORTED_MODELS)))
    ks = list(btf.ks)
    if max(ks) > KMAX:
        raise BTFValueError(f"{src}: {max(ks)} components in a channel; the OSL preview holds at most {KMAX}")
    if btf.header.rotations is not None and len(btf.header.rotations):
        raise BTFUnsupportedError(f"{src}: per-texel local frames (rotations) are not supported by the preview")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if name is None:
        name = Path(btf.source).stem if btf.source else "btf"
    name = str(name)
    if not name or os.sep in name or name.startswith("."):
        raise BTFValueError(f"export name {name!r}: expected a plain file-name stem")
    sw = int(btf.sample_width or btf.width) if btf.index_map is not None else btf.width
    sh = int(btf.sample_height or btf.height) if btf.index_map is not None else btf.height
    kmax = int(max(ks) + (-max(ks)) % 4)

    files: dict = {"sxv": [], "u": [], "index": None}
    written = []
    if btf.layout == "fmf":
        fn = f"{name}_sxv_0.exr"
        _write_exr(out_dir / fn, _pad4(np.asarray(btf.factors[0].SxV, np.float32).reshape(sh, sw, -1)))
        files["sxv"] = [fn] * nc
        written.append(fn)
    else:
        for c in range(nc):
            fn = f"{name}_sxv_{c}.exr"
            _write_exr(out_dir / fn, _pad4(np.asarray(btf.channel_SxV(c), np.float32).reshape(sh, sw, -1)))
            files["sxv"].append(fn)
            written.append(fn)
    for c in range(nc):
        fn = f"{name}_u_{c}.exr"
        U = btf.channel_U(c).reshape(btf.n_views, btf.n_lights, -1)  # row = view * n_lights + light
        _write_exr(out_dir / fn, _pad4(U))
        files["u"].append(fn)
        written.append(fn)
    if btf.index_map is not None:
        im = np.asarray(btf.index_map, np.int64).reshape(btf.height, btf.width)
        if sw * sh >= 1 << 24:
            raise BTFValueError(f"{src}: a {sw} x {sh} sample cannot be indexed with exact floats")
        xy = np.stack([im % sw, im // sw], axis=-1).astype(np.float32)
        fn = f"{name}_index.exr"
        _write_exr(out_dir / fn, xy)
        files["index"] = fn
        written.append(fn)
    lights = DirectionTable(btf.lights, lookup_size)
    files["lights"] = f"{name}_lights.exr"
    _write_exr(out_dir / files["lights"], lights.image)
    tables = {"lights": lights.counts}
    if btf.views.same_as(btf.lights):
        files["views"] = files["lights"]
        tables["views"] = lights.counts
    else:
        views = DirectionTable(btf.views, lookup_size)
        files["views"] = f"{name}_views.exr"
        _write_exr(out_dir / files["views"], views.image)
        tables["views"] = views.counts
    p = float(btf.pitch_mm)
    info = {
        "format": FORMAT, "version": VERSION, "name": name, "width": btf.width, "height": btf.height,
        "sample_width": sw, "sample_height": sh, "texel_mm": [p, p], "size_mm": [btf.width * p, btf.height * p],
        "layout": btf.layout, "k": ks, "kmax": kmax, "colour_model": int(btf.colour_model),
        "colour_mean": [float(x) for x in btf.header.colour_mean],
        "colour_matrix": np.asarray(btf.header.colour_matrix, np.float64).reshape(3, 3).tolist(),
        "dynamic_range": int(btf.dynamic_range), "cosine_flag": bool(btf.cosine_flag),
        "n_lights": btf.n_lights, "n_views": btf.n_views, "lookup_size": int(lookup_size), "tables": tables,
        "files": files,
        "source": str(btf.source) if btf.source else None,
        "evaluation": "CompressedBTF.decode_at: bilinear over texels (wrapped), barycentric over the Delaunay "
                      "triangulations in the parabolic plane (clamped beyond the hull, a light there with the "
                      "boundary's BRDF and its own cosine: beyond='cosine'), samples decoded "
                      "before weighting",
    }
    path = out_dir / f"{name}_osl.json"
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(info, indent=1))
    return path


_KEYS = ("format", "version", "name", "width", "height", "sample_width", "sample_height", "texel_mm", "k",
         "kmax", "colour_model", "colour_mean", "colour_matrix", "dynamic_range", "cosine_flag", "n_lights",
         "n_views", "lookup_size", "tables", "files")


def read_osl_export(path) -> dict:
    """Read and check ``<name>_osl.json``; adds ``folder`` (absolute) and ``paths`` (absolute file
    paths: ``sxv``, ``u`` lists, ``index`` or None, ``lights``, ``views``)."""
    path = Path(path)
    try:
        info = json.loads(path.read_text())
    except OSError as e:
        raise BTFFormatError(f"cannot read ({e.strerror})", path) from None
    except json.JSONDecodeError as e:
        raise BTFFormatError(f"not valid JSON ({e})", path) from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise BTFFormatError(f"format {info.get('format') if isinstance(info, dict) else None!r}; expected "
                             f"{FORMAT!r} (written by btf_core.osl_export)", path, "format")
    if info.get("version") != VERSION:
        raise BTFFormatError(f"version {info.get('version')!r}; expected {VERSION}", path, "version")
    missing = [k for k in _KEYS if k not in info]
    if missing:
        raise BTFFormatError(f"missing keys {missing}", path)
    if len(info["k"]) != 3 or max(info["k"]) > KMAX or min(info["k"]) < 1:
        raise BTFFormatError(f"k {info['k']}: expected 3 channels of 1 to {KMAX} components", path, "k")
    folder = path.parent.resolve()
    f = info["files"]
    paths = {"sxv": [folder / n for n in f["sxv"]], "u": [folder / n for n in f["u"]],
             "index": folder / f["index"] if f.get("index") else None,
             "lights": folder / f["lights"], "views": folder / f["views"]}
    for p in [*paths["sxv"], *paths["u"], paths["lights"], paths["views"], paths["index"]]:
        if p is not None and not p.is_file():
            raise BTFFormatError(f"file {p.name} it names is missing", path, "files")
    info["folder"] = folder
    info["paths"] = paths
    return info


def evaluate_export(info: dict, u_tex, v_tex, light_dirs, view_dirs) -> np.ndarray:
    """Values (m, 3) of an exported BTF computed from the *exported images* the way the shader does
    (texel gather, table walk, per-sample decoding), without the cosine multiplied back in.

    A numpy transcription of ``btf_preview.osl`` for tests: it must equal ``decode_at(u, v, L, V,
    wrap=True)`` of the source BTF.
    """
    from .imageio import read_image
    P = info["paths"]
    W, H, sw = info["width"], info["height"], info["sample_width"]
    u = np.asarray(u_tex, np.float64).ravel()
    v = np.asarray(v_tex, np.float64).ravel()
    L = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    V = np.asarray(view_dirs, np.float64).reshape(-1, 3)
    x0, y0 = np.floor(u), np.floor(v)
    fu, fv = u - x0, v - y0
    xs = [np.mod(x0, W).astype(np.int64), np.mod(x0 + 1, W).astype(np.int64)]
    ys = [np.mod(y0, H).astype(np.int64), np.mod(y0 + 1, H).astype(np.int64)]
    tex = [(xs[0], ys[0], (1 - fu) * (1 - fv)), (xs[1], ys[0], fu * (1 - fv)),
           (xs[0], ys[1], (1 - fu) * fv), (xs[1], ys[1], fu * fv)]
    if P["index"] is not None:
        idx = read_image(P["index"])[0].astype(np.int64)
        tex = [(idx[y, x, 0], idx[y, x, 1], w) for x, y, w in tex]
    sxv = [read_image(p)[0] for p in P["sxv"]]
    U = [read_image(p)[0] for p in P["u"]]

    def table(key):
        return DirectionTable.from_image(read_image(P[key])[0], info["lookup_size"], info["tables"][key])

    lt = table("lights")
    vt = lt if P["views"] == P["lights"] else table("views")
    li, lw = table_weights(lt, L)
    vi, vw = table_weights(vt, V)
    nl = info["n_lights"]
    out = np.zeros((u.size, 3))
    mean = np.asarray(info["colour_mean"])
    matrix = np.asarray(info["colour_matrix"])
    for tx, ty, tw in tex:
        for a in range(3):
            for b in range(3):
                w = tw * vw[:, a] * lw[:, b]
                raw = np.stack([np.einsum("ij,ij->i", sxv[c][ty, tx, :], U[c][vi[:, a], li[:, b], :])
                                for c in range(3)], axis=1)
                val = colour.to_rgb(raw, info["colour_model"], mean=mean, matrix=matrix)
                val = colour.restore_dynamic_range(val, info["dynamic_range"])
                if info["cosine_flag"]:
                    val = val / np.maximum(lt.cos_theta[li[:, b]], 1e-6)[:, None]
                out += w[:, None] * val
    return out
