"""The project's native BTF format (``.btfn``): lossless, memory-mappable, self-describing.

Layout (all little-endian)::

    bytes 0-7    magic  b"BTFNATV1"
    bytes 8-15   uint64 H: length of the JSON header in bytes
    bytes 16-    the JSON header (UTF-8), padded with spaces so that data starts 64-byte aligned
    then         raw arrays, each starting at a multiple of 64 bytes from the file start

The JSON header holds every scalar (size, colour model, pitch, directions in radians, the Bonn
header fields, with byte strings in base64) and, under ``"arrays"``, one entry per array:
``{"dtype": "<f2", "shape": [rows, k], "offset": bytes_from_file_start}``. Any language can read
it with a JSON parser and a memory map; see the README for a ten-line numpy reader.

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
from .model import BonnHeader, CompressedBTF, Factor
from .sampling import Sampling
from .util import atomic_output, check_finite_bits

MAGIC = b"BTFNATV1"
FORMAT_VERSION = 1
ALIGN = 64
ALLOWED_DTYPES = {"<f2", "<f4", "<f8", "<i4", "<i8", "<u4"}
MAX_HEADER = 256 << 20


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


def _unb64(s, path, field) -> bytes:
    try:
        return base64.b64decode(s.encode("ascii"), validate=True)
    except Exception:
        raise BTFFormatError("invalid base64 text", path, field) from None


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


def read_native(path, *, mmap: bool = True, check_values: bool = True) -> CompressedBTF:
    """Read a native ``.btfn`` file; arrays are memory-mapped read-only unless ``mmap=False``."""
    path = str(path)
    size = os.path.getsize(path)
    with open(path, "rb") as fp:
        head = fp.read(16)
        if len(head) < 16 or head[:8] != MAGIC:
            raise BTFFormatError(f"signature {head[:8]!r}; expected {MAGIC!r}", path, "magic")
        (hlen,) = struct.unpack("<Q", head[8:])
        if hlen > min(size - 16, MAX_HEADER):
            raise BTFFormatError(f"header length {hlen}; the file has {size} bytes", path, "header length")
        text = fp.read(hlen)
    try:
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BTFFormatError(f"header is not valid JSON ({e})", path, "header") from None
    return _from_meta(meta, path, size, mmap, check_values)


def _get(d, key, typ, path, field=None):
    field = field or key
    if not isinstance(d, dict) or key not in d:
        raise BTFFormatError("missing", path, field)
    v = d[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
        raise BTFFormatError(f"{v!r}; expected {typ.__name__ if isinstance(typ, type) else typ}", path, field)
    return v


def _from_meta(meta, path, size, mmap, check_values) -> CompressedBTF:
    if not isinstance(meta, dict) or meta.get("format") != "btf-native":
        raise BTFFormatError("header has no 'format': 'btf-native'", path, "format")
    if _get(meta, "version", int, path) > FORMAT_VERSION:
        raise BTFFormatError(f"version {meta['version']}; this tool reads up to {FORMAT_VERSION}", path, "version")
    buf = np.memmap(path, dtype=np.uint8, mode="r") if mmap else np.fromfile(path, dtype=np.uint8)
    specs = _get(meta, "arrays", dict, path)

    def arr(name, field):
        spec = specs.get(name)
        if not isinstance(spec, dict):
            raise BTFFormatError(f"array {name!r} is not described", path, field)
        dt = _get(spec, "dtype", str, path, f"arrays.{name}.dtype")
        if dt not in ALLOWED_DTYPES:
            raise BTFFormatError(f"dtype {dt!r}; expected one of {sorted(ALLOWED_DTYPES)}", path, f"arrays.{name}")
        shape = _get(spec, "shape", list, path, f"arrays.{name}.shape")
        off = _get(spec, "offset", int, path, f"arrays.{name}.offset")
        if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s for s in shape):
            raise BTFFormatError(f"shape {shape}; expected non-negative integers", path, f"arrays.{name}.shape")
        nbytes = int(np.prod(shape, dtype=object)) * np.dtype(dt).itemsize if shape else np.dtype(dt).itemsize
        if off < 16 or off + nbytes > size:
            raise BTFFormatError(f"bytes {off} to {off + nbytes} lie outside the file of {size} bytes", path,
                                 f"arrays.{name}")
        a = np.frombuffer(buf, dtype=dt, count=nbytes // np.dtype(dt).itemsize, offset=off).reshape(shape)
        if check_values:
            bad = check_finite_bits(a)
            if bad is not None:
                raise BTFFormatError(f"non-finite value at flat index {bad}", path, f"arrays.{name}")
        return a

    def sampling(key):
        d = _get(meta, key, dict, path)
        th = np.asarray(_get(d, "theta", list, path, f"{key}.theta"), dtype=object)
        ph = np.asarray(_get(d, "phi", list, path, f"{key}.phi"), dtype=object)
        try:
            return Sampling(th.astype(np.float64), ph.astype(np.float64), str(d.get("name", "file")))
        except (TypeError, ValueError) as e:
            raise BTFFormatError(f"directions are not finite numbers ({e})", path, key) from None

    bonn = _get(meta, "bonn", dict, path)
    names = bonn.get("channel_names")
    hm_name = bonn.get("height_map")
    try:
        header = BonnHeader(
            signature=bonn.get("signature"), meta_version=int(bonn.get("meta_version", 4)),
            measurement_setup=_unb64(bonn.get("measurement_setup", ""), path, "bonn.measurement_setup"),
            image_sensor=_unb64(bonn.get("image_sensor", ""), path, "bonn.image_sensor"),
            light_source=_unb64(bonn.get("light_source", ""), path, "bonn.light_source"),
            rgb_scale_factor=tuple(float(x) for x in bonn.get("rgb_scale_factor", (1, 1, 1))),
            xml=_unb64(bonn.get("xml", ""), path, "bonn.xml"),
            channel_names=None if names is None else tuple(_unb64(n, path, "bonn.channel_names") for n in names),
            rotations=np.asarray(bonn.get("rotations", []), np.float32).reshape(-1, 3, 3),
            colour_mean=tuple(float(x) for x in bonn.get("colour_mean", (0, 0, 0))),
            colour_matrix=np.asarray(bonn.get("colour_matrix", np.eye(3).tolist()), np.float32).reshape(3, 3),
            fmf_header_version=int(bonn.get("fmf_header_version", 2)),
            height_map=None if hm_name is None else np.asarray(arr(hm_name, "bonn.height_map")),
            scalar_sizes=None if bonn.get("scalar_sizes") is None else tuple(int(s) for s in bonn["scalar_sizes"]),
            transposed=None if bonn.get("transposed") is None else tuple(bool(t) for t in bonn["transposed"]),
        )
    except (TypeError, ValueError) as e:
        if isinstance(e, BTFFormatError):
            raise
        raise BTFFormatError(f"malformed Bonn header fields ({e})", path, "bonn") from None
    factors = []
    for i, fm in enumerate(_get(meta, "factors", list, path)):
        try:
            factors.append(Factor(arr(fm["U"], f"factors[{i}].U"), arr(fm["SxV"], f"factors[{i}].SxV"),
                                  arr(fm["S"], f"factors[{i}].S")))
        except (KeyError, TypeError):
            raise BTFFormatError("expected names of U, S and SxV arrays", path, f"factors[{i}]") from None
        except BTFValueError as e:
            raise BTFFormatError(str(e), path, f"factors[{i}]") from None
    im_meta = meta.get("index_map")
    kwargs = {}
    if im_meta is not None:
        kwargs = dict(index_map=arr(_get(im_meta, "array", str, path, "index_map.array"), "index_map"),
                      sample_width=_get(im_meta, "sample_width", int, path, "index_map.sample_width"),
                      sample_height=_get(im_meta, "sample_height", int, path, "index_map.sample_height"))
    try:
        return CompressedBTF(
            _get(meta, "layout", str, path), factors, _get(meta, "width", int, path), _get(meta, "height", int, path),
            sampling("lights"), sampling("views"), colour_model=_get(meta, "colour_model", int, path),
            dynamic_range=_get(meta, "dynamic_range", int, path), cosine_flag=_get(meta, "cosine_flag", bool, path),
            ppmm=_get(meta, "ppmm", float, path), channel_names=tuple(_get(meta, "channel_names", list, path)),
            header=header, source=path, **kwargs)
    except BTFValueError as e:
        raise BTFFormatError(str(e), path, "header") from None
