"""The project's native BTF format (``.btfn``): lossless, memory-mappable, self-describing.

Layout (all little-endian)::

    bytes 0-7    magic  b"BTFNATV1"
    bytes 8-15   uint64 H: length of the JSON header in bytes
    bytes 16-    the JSON header (UTF-8), padded with spaces so that data starts 64-byte aligned
    then         raw arrays, each starting at a multiple of 64 bytes from the file start

The JSON header holds every scalar (size, colour model, pitch, directions in radians, the Bonn
header fields, with byte strings in base64) and, under ``"arrays"``, one entry per array:
``{"dtype": "<f2", "shape": [rows, k], "offset": bytes_from_file_start}``. Any language can read
it with a JSON parser and a memory map; see docs/native-format.md for a ten-line numpy reader.

An extrapolated BTF may be stored as the sample's factors plus ``index_map`` (int32 or int64,
one entry per target texel), or materialised (target-size SxV), at the writer's choice.
"""

from __future__ import annotations

import base64
import json
import os
import struct
from pathlib import Path

import numpy as np

from .errors import BTFFormatError, BTFValueError
from .io_bonn import SIG_DFMF, SIG_FMF06, SIG_FMF06R, SIG_FMF12
from .jsonfile import Fields, parse_json, show
from .model import BonnHeader, CompressedBTF, Factor
from .sampling import Sampling
from .util import atomic_output, check_finite_bits

MAGIC = b"BTFNATV1"
FORMAT_VERSION = 1
ALIGN = 64
ALLOWED_DTYPES = {"<f2", "<f4", "<f8", "<i4", "<i8", "<u4"}
# A header holds directions and small fields: 100,000 directions per sampling take 11 MB at indent 1.
# Bounded because the parsed objects take up to ~15 times the text (lists of short numbers).
MAX_HEADER = 16 << 20
# Limits well beyond any BTF, so that a corrupt field is caught before it is used.
MAX_SIDE = 1 << 24  # texels per side (an extrapolated target may be far larger than a measured sample)
MAX_DIRECTIONS = 100_000
MAX_CHANNELS = 1024
MAX_DIM = 1 << 40  # per array dimension; the file size bounds their product anyway
MIN_PPMM, MAX_PPMM = 1e-6, 1e6  # texels per mm: a pitch from 1 km to 1 nm; 0 means unknown
ANGLE_TOL = 1e-5  # radians: float32 directions of a Bonn file rounded across the bounds


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def write_native(btf: CompressedBTF, path, *, materialise: bool = False, progress=None) -> Path:
    """Write ``btf`` in the native format.

    With ``materialise=False`` an extrapolated BTF is stored as the sample's SxV plus its index
    map (small); with ``materialise=True`` the target-size SxV is written tile by tile.
    """
    h = btf.header
    keep_map = btf.index_map is not None and not materialise
    arrays = []  # (name, dtype, shape, writer) in file order

    def add(name, a_dtype, shape, writer):
        arrays.append((name, np.dtype(a_dtype).str, [int(s) for s in shape], writer))

    factor_meta = []
    for fi, f in enumerate(btf.factors):
        dt = np.dtype(f.U.dtype).newbyteorder("<")
        add(f"U{fi}", dt, f.U.shape, lambda fp, f=f, dt=dt: _dump(fp, f.U, dt))
        add(f"S{fi}", dt, f.S.shape, lambda fp, f=f, dt=dt: _dump(fp, f.S, dt))
        n = f.SxV.shape[0] if keep_map else btf.n_texels
        if keep_map or btf.index_map is None:
            add(f"SxV{fi}", dt, (n, f.k), lambda fp, f=f, dt=dt: _dump(fp, f.SxV, dt))
        else:
            add(f"SxV{fi}", dt, (n, f.k), lambda fp, fi=fi, dt=dt: [
                _dump(fp, block, dt) for _, block in btf.iter_sxv_tiles(fi)])
        factor_meta.append({"U": f"U{fi}", "S": f"S{fi}", "SxV": f"SxV{fi}"})
    if keep_map:
        im = np.asarray(btf.index_map)
        idt = np.dtype("<i4") if btf.n_sample_texels < 2**31 else np.dtype("<i8")
        add("index_map", idt, im.shape, lambda fp: _dump(fp, im, idt))
    if h.height_map is not None:
        add("height_map", "<f2", h.height_map.shape, lambda fp: _dump(fp, h.height_map, np.dtype("<f2")))

    meta = {
        "format": "btf-native", "version": FORMAT_VERSION,
        "layout": btf.layout, "width": btf.width, "height": btf.height,
        "channel_names": list(btf.channel_names), "ks": list(btf.ks),
        "colour_model": btf.colour_model, "dynamic_range": btf.dynamic_range,
        "cosine_flag": bool(btf.cosine_flag), "ppmm": float(btf.ppmm), "pitch_mm": btf.pitch_mm,
        "lights": {"theta": btf.lights.theta.tolist(), "phi": btf.lights.phi.tolist(), "name": btf.lights.name},
        "views": {"theta": btf.views.theta.tolist(), "phi": btf.views.phi.tolist(), "name": btf.views.name},
        "row_order": "view * n_lights + light", "texel_order": "y * width + x, row 0 at the top",
        "factors": factor_meta,
        "index_map": ({"array": "index_map", "sample_width": int(btf.sample_width),
                       "sample_height": int(btf.sample_height)} if keep_map else None),
        "bonn": {
            "signature": h.signature, "meta_version": h.meta_version,
            "measurement_setup": _b64(h.measurement_setup), "image_sensor": _b64(h.image_sensor),
            "light_source": _b64(h.light_source), "rgb_scale_factor": list(h.rgb_scale_factor),
            "xml": _b64(h.xml),
            "channel_names": None if h.channel_names is None else [_b64(n) for n in h.channel_names],
            "rotations": np.asarray(h.rotations, np.float64).tolist(),
            "colour_mean": list(h.colour_mean), "colour_matrix": np.asarray(h.colour_matrix, np.float64).tolist(),
            "fmf_header_version": h.fmf_header_version,
            "height_map": "height_map" if h.height_map is not None else None,
            "scalar_sizes": None if h.scalar_sizes is None else list(h.scalar_sizes),
            "transposed": None if h.transposed is None else list(h.transposed),
        },
        "arrays": {},
    }
    # Offsets depend on the header length, which depends on the offsets' digits: iterate.
    header_len = 4096
    while True:
        pos = _align(16 + header_len)
        for name, dt, shape, _ in arrays:
            meta["arrays"][name] = {"dtype": dt, "shape": shape, "offset": pos}
            pos = _align(pos + int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize)
        text = json.dumps(meta, indent=1).encode("utf-8")
        if len(text) > MAX_HEADER:
            raise BTFValueError(f"write_native {path}: the header takes {len(text)} bytes; the format allows "
                                f"{MAX_HEADER} (too many directions or rotations)")
        if len(text) <= header_len:
            break
        header_len = len(text) + 1024
    text = text.ljust(_align(16 + len(text)) - 16, b" ")
    with atomic_output(path) as tmp, open(tmp, "wb") as fp:
        fp.write(MAGIC + struct.pack("<Q", len(text)) + text)
        for i, (name, dt, shape, writer) in enumerate(arrays):
            _pad_to(fp, meta["arrays"][name]["offset"])
            writer(fp)
            if progress:
                progress(i + 1, len(arrays))
        _pad_to(fp, _align(fp.tell()))
    return Path(path)


def _dump(fp, a, dtype: np.dtype, chunk: int = 1 << 16):
    a = np.asarray(a) if not hasattr(a, "shape") else a
    if a.ndim == 0:
        np.asarray(a, dtype).tofile(fp)
        return
    for s in range(0, a.shape[0], chunk):
        np.ascontiguousarray(a[s:s + chunk], dtype=dtype).tofile(fp)


def _pad_to(fp, offset: int):
    gap = offset - fp.tell()
    if gap < 0:
        raise AssertionError("native writer: array offsets out of order")
    fp.write(b"\0" * gap)


def is_native(path) -> bool:
    with open(path, "rb") as fp:
        return fp.read(8) == MAGIC


# ---- reading -------------------------------------------------------------------------------
# Every header field is checked for type and range before it is used: a corrupt header must end in
# one BTFFormatError naming the field, and no size in it may make us allocate more than the file holds.

_ROW_ORDER = "view * n_lights + light"
_TEXEL_ORDER = "y * width + x, row 0 at the top"


def read_native(path, *, mmap: bool = True, check_values: bool = True) -> CompressedBTF:
    """Read a native ``.btfn`` file; arrays are memory-mapped read-only unless ``mmap=False``.

    Raises :class:`~btf_core.errors.BTFFormatError` naming the file and the field for anything that
    is not a valid file of this format: every header field is checked for type and range, and every
    array's extent against the file size before it is mapped.
    """
    path = str(path)
    size = os.path.getsize(path)
    with open(path, "rb") as fp:
        head = fp.read(16)
        if len(head) < 16 or head[:8] != MAGIC:
            raise BTFFormatError(f"signature {head[:8]!r}; expected {MAGIC!r}", path, "magic")
        (hlen,) = struct.unpack("<Q", head[8:])
        if hlen > min(size - 16, MAX_HEADER):
            raise BTFFormatError(f"{hlen} bytes; expected at most {min(size - 16, MAX_HEADER)} (the file has "
                                 f"{size} bytes; headers are at most {MAX_HEADER})", path, "header length")
        text = fp.read(hlen)
    meta = parse_json(text, path, field="header", allow_nan=False, what="the JSON header of a .btfn file")
    return _from_meta(meta, path, size, 16 + hlen, mmap, check_values)


def _from_meta(meta, path, size, data_start, mmap, check_values) -> CompressedBTF:
    H = Fields(path)
    H.dict(meta, "header")
    if meta.get("format") != "btf-native":
        H.fail("format", meta.get("format"), "'btf-native'")
    version = H.get(meta, "version", "version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= FORMAT_VERSION:
        raise BTFFormatError(f"{show(version)}; expected 1 to {FORMAT_VERSION}, the versions this tool reads",
                             path, "version")
    for key, want in (("row_order", _ROW_ORDER), ("texel_order", _TEXEL_ORDER)):
        if key in meta:
            H.str(meta[key], key, (want,))
    layout = H.str(H.get(meta, "layout", "layout"), "layout", ("dfmf", "fmf"))
    width = H.int(H.get(meta, "width", "width"), "width", 1, MAX_SIDE)
    height = H.int(H.get(meta, "height", "height"), "height", 1, MAX_SIDE)
    names = H.list(H.get(meta, "channel_names", "channel_names"), "channel_names", 1, MAX_CHANNELS)
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n or len(n) > 256:
            H.fail(f"channel_names[{i}]", n, "a non-empty string of at most 256 characters")
    colour_model = H.int(H.get(meta, "colour_model", "colour_model"), "colour_model", -2**31, 2**31 - 1)
    dynamic_range = H.int(H.get(meta, "dynamic_range", "dynamic_range"), "dynamic_range", 0, 2**32 - 1)
    cosine_flag = H.bool(H.get(meta, "cosine_flag", "cosine_flag"), "cosine_flag")
    ppmm = H.real(H.get(meta, "ppmm", "ppmm"), "ppmm", 0.0, MAX_PPMM, "texels per millimetre")
    if 0 < ppmm < MIN_PPMM:  # 1 / ppmm must stay a finite pitch
        H.fail("ppmm", ppmm, f"0 (unknown) or texels per millimetre from {MIN_PPMM:g} to {MAX_PPMM:g}")

    specs = H.dict(H.get(meta, "arrays", "arrays"), "arrays")
    buf = []

    def arr(name, field, kinds, ndim):
        if not isinstance(name, str) or not isinstance(specs.get(name), dict):
            H.fail(field, name, "the name of an array described under 'arrays'")
        spec, f = specs[name], f"arrays.{name}"
        dt = H.get(spec, "dtype", f"{f}.dtype")
        if not isinstance(dt, str) or dt not in ALLOWED_DTYPES:
            H.fail(f"{f}.dtype", dt, f"one of {', '.join(sorted(ALLOWED_DTYPES))}")
        dtype = np.dtype(dt)
        if dtype.kind not in kinds:
            H.fail(f"{f}.dtype", dt, "a float type (<f2, <f4 or <f8)" if kinds == "f" else
                   "an integer type (<i4, <i8 or <u4)")
        shape = H.get(spec, "shape", f"{f}.shape")
        if not isinstance(shape, list) or len(shape) != ndim or not all(
                isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIM for s in shape):
            H.fail(f"{f}.shape", shape, f"{ndim} integers from 0 to {MAX_DIM}")
        off = H.get(spec, "offset", f"{f}.offset")
        if not isinstance(off, int) or isinstance(off, bool) or off < data_start or off % ALIGN:
            H.fail(f"{f}.offset", off, f"a multiple of {ALIGN} after the header (at or after byte {data_start})")
        count = 1
        for s in shape:
            count *= s
        nbytes = count * dtype.itemsize
        if off + nbytes > size:  # Python integers: no overflow, checked before anything is mapped
            raise BTFFormatError(f"bytes {off} to {off + nbytes} lie outside the file of {size} bytes "
                                 "(truncated, or a corrupt shape or offset)", path, f)
        if count == 0:
            return np.zeros(shape, dtype)
        if not buf:
            buf.append(np.memmap(path, dtype=np.uint8, mode="r") if mmap else np.fromfile(path, dtype=np.uint8))
        a = np.frombuffer(buf[0], dtype=dtype, count=count, offset=off).reshape(shape)
        if check_values:
            bad = check_finite_bits(a)
            if bad is not None:
                raise BTFFormatError(f"non-finite value at flat index {bad}; expected finite numbers", path, f)
        return a

    def sampling(key):
        d = H.dict(H.get(meta, key, key), key)
        th = H.reals(H.get(d, "theta", f"{key}.theta"), f"{key}.theta", (-1,), -ANGLE_TOL, np.pi / 2 + ANGLE_TOL,
                     "directions' polar angles (radians)")
        ph = H.reals(H.get(d, "phi", f"{key}.phi"), f"{key}.phi", (-1,), -4 * np.pi, 4 * np.pi,
                     "directions' azimuths (radians)")
        if not 1 <= th.size <= MAX_DIRECTIONS or ph.size != th.size:
            raise BTFFormatError(f"{th.size} polar angles and {ph.size} azimuths; expected 1 to {MAX_DIRECTIONS} "
                                 "directions, as many of each", path, key)
        name = H.str(d.get("name", "file"), f"{key}.name")
        return Sampling(th, ph, name)

    lights, views = sampling("lights"), sampling("views")
    n_factors = len(names) if layout == "dfmf" else 1
    factor_list = H.get(meta, "factors", "factors")
    if not isinstance(factor_list, list) or len(factor_list) != n_factors:
        H.fail("factors", factor_list, f"a list of {n_factors} factors (layout {layout}: "
                                       + ("one per channel)" if layout == "dfmf" else "one for all channels)"))
    factors = []
    for i, fm in enumerate(factor_list):
        H.dict(fm, f"factors[{i}]")
        U, SxV, S = (arr(H.get(fm, key, f"factors[{i}].{key}"), f"factors[{i}].{key}", "f", nd)
                     for key, nd in (("U", 2), ("SxV", 2), ("S", 1)))
        if U.shape[1] < 1:
            H.fail(f"factors[{i}].U", list(U.shape), "at least one component (column)")
        try:
            factors.append(Factor(U, SxV, S))
        except BTFValueError as e:
            raise BTFFormatError(str(e), path, f"factors[{i}]") from None
    if "ks" in meta:
        want = [f.k for f in factors] if layout == "dfmf" else [factors[0].k] * len(names)
        if meta["ks"] != want:
            H.fail("ks", meta["ks"], f"{want}, the components of the factors' arrays")

    bonn = H.dict(H.get(meta, "bonn", "bonn"), "bonn")
    sig = H.get(bonn, "signature", "bonn.signature", None)
    sigs = (SIG_DFMF,) if layout == "dfmf" else (SIG_FMF12, SIG_FMF06R, SIG_FMF06)
    if sig is not None and sig not in sigs:
        H.fail("bonn.signature", sig, f"null or one of {', '.join(sigs)} (layout {layout})")
    bonn_names = bonn.get("channel_names")
    if bonn_names is not None:
        H.list(bonn_names, "bonn.channel_names", len(names), len(names))
        bonn_names = tuple(H.b64(n, f"bonn.channel_names[{i}]", 1 << 16) for i, n in enumerate(bonn_names))
    hm_name = bonn.get("height_map")
    sizes, transposed = bonn.get("scalar_sizes"), bonn.get("transposed")
    if sizes is not None:
        H.list(sizes, "bonn.scalar_sizes", len(factors), len(factors))
        for i, s in enumerate(sizes):
            if s not in (2, 4, 8) or isinstance(s, bool):
                H.fail(f"bonn.scalar_sizes[{i}]", s, "2, 4 or 8 bytes")
        sizes = tuple(sizes)
    if transposed is not None:
        H.list(transposed, "bonn.transposed", len(factors), len(factors))
        transposed = tuple(H.bool(t, f"bonn.transposed[{i}]") for i, t in enumerate(transposed))
    header = BonnHeader(
        signature=sig, meta_version=H.int(bonn.get("meta_version", 4), "bonn.meta_version", 1, 4),
        measurement_setup=H.b64(bonn.get("measurement_setup", ""), "bonn.measurement_setup", 80),
        image_sensor=H.b64(bonn.get("image_sensor", ""), "bonn.image_sensor", 80),
        light_source=H.b64(bonn.get("light_source", ""), "bonn.light_source", 80),
        rgb_scale_factor=tuple(H.reals(bonn.get("rgb_scale_factor", [1, 1, 1]), "bonn.rgb_scale_factor",
                                       (3,)).tolist()),
        xml=H.b64(bonn.get("xml", ""), "bonn.xml"),
        channel_names=bonn_names,
        rotations=H.reals(bonn.get("rotations", []), "bonn.rotations", (-1, 3, 3)).astype(np.float32),
        colour_mean=tuple(H.reals(bonn.get("colour_mean", [0, 0, 0]), "bonn.colour_mean", (3,)).tolist()),
        colour_matrix=H.reals(bonn.get("colour_matrix", np.eye(3).tolist()), "bonn.colour_matrix",
                              (3, 3)).astype(np.float32),
        fmf_header_version=H.int(bonn.get("fmf_header_version", 2), "bonn.fmf_header_version", 0, 2),
        height_map=None if hm_name is None else np.asarray(arr(hm_name, "bonn.height_map", "f", 2)),
        scalar_sizes=sizes, transposed=transposed)

    im_meta = meta.get("index_map")
    kwargs = {}
    if im_meta is not None:
        H.dict(im_meta, "index_map")
        kwargs = dict(index_map=arr(H.get(im_meta, "array", "index_map.array"), "index_map.array", "iu", 1),
                      sample_width=H.int(H.get(im_meta, "sample_width", "index_map.sample_width"),
                                         "index_map.sample_width", 1, MAX_SIDE),
                      sample_height=H.int(H.get(im_meta, "sample_height", "index_map.sample_height"),
                                          "index_map.sample_height", 1, MAX_SIDE))
    try:
        return CompressedBTF(layout, factors, width, height, lights, views, colour_model=colour_model,
                             dynamic_range=dynamic_range, cosine_flag=cosine_flag, ppmm=ppmm,
                             channel_names=tuple(names), header=header, source=path, **kwargs)
    except BTFValueError as e:
        raise BTFFormatError(str(e), path, "header") from None
