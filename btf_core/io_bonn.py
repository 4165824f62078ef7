"""Read and write the Bonn BTF database's ``.btf`` files (DFMF and FMF).

Layout and sources: docs/sources.md, BTF formats 1. Little-endian throughout, arrays contiguous.
Reading memory-maps the file: U and SxV stay on disk in their stored dtype until decoded, and
every size in the header is checked against the file length before anything is mapped, so a
corrupt header cannot make us allocate more than the file holds.
"""

from __future__ import annotations

import functools
import os
import struct
from pathlib import Path

import numpy as np

from . import colour
from .errors import BTFFormatError, BTFUnsupportedError, BTFValueError
from .model import BonnHeader, CompressedBTF, Factor
from .sampling import SAMPLINGS, Sampling
from .util import atomic_output, check_finite_bits

SIG_DFMF = "!DFMF08FCR"
SIG_FMF12 = "!FMF12FCER"
SIG_FMF06R = "!FMF06FCR"
SIG_FMF06 = "!FMF06FC"
# Recognised so that the error says what the file is, not just "bad signature".
LEGACY_SIGNATURES = {"!PVF06FCR": "PVF (per-view factorisation)", "!PVF06FC": "PVF (per-view factorisation)",
                     "!BDIF06R2!": "BDI (uncompressed)"}
SCALAR_DTYPES = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
# Limits well beyond any measured BTF, so that a flipped bit in a size field is caught early.
MAX_DIRECTIONS = 100_000
MAX_CHANNELS = 1024
MAX_SIDE = 1 << 20


class _Reader:
    """A cursor over the file's bytes that checks every read against the file length."""

    def __init__(self, buf, path: str):
        self.buf = buf
        self.size = len(buf)
        self.pos = 0
        self.path = path

    def need(self, nbytes: int, field: str) -> None:
        if nbytes < 0 or self.pos + nbytes > self.size:
            raise BTFFormatError(
                f"needs {nbytes} bytes at offset {self.pos}, but the file has {self.size} bytes "
                f"(truncated, or a corrupt size field)", self.path, field)

    def bytes(self, n: int, field: str) -> bytes:
        self.need(n, field)
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def unpack(self, fmt: str, field: str):
        n = struct.calcsize(fmt)
        self.need(n, field)
        out = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += n
        return out

    def u8(self, field):
        return self.unpack("<B", field)[0]

    def u32(self, field):
        return self.unpack("<I", field)[0]

    def i32(self, field):
        return self.unpack("<i", field)[0]

    def floats(self, n, field):
        vals = self.unpack(f"<{n}f", field)
        if not all(np.isfinite(vals)):
            raise BTFFormatError(f"non-finite value in {list(vals)}; expected finite floats", self.path, field)
        return vals

    def array(self, dtype, shape, field) -> np.ndarray:
        dtype = np.dtype(dtype)
        count = int(np.prod(shape, dtype=np.int64)) if len(shape) else 1
        self.need(count * dtype.itemsize, field)
        a = np.frombuffer(self.buf, dtype=dtype, count=count, offset=self.pos).reshape(shape)
        self.pos += count * dtype.itemsize
        return a


def _open_buffer(path: str, mmap: bool):
    size = os.path.getsize(path)
    if size < 10:
        raise BTFFormatError(f"file has {size} bytes; a BTF file has at least a 10-byte signature", path, "signature")
    if mmap:
        return np.memmap(path, dtype=np.uint8, mode="r")
    return np.fromfile(path, dtype=np.uint8)


def _read_signature(r: _Reader) -> str:
    head = bytes(r.buf[:10])
    for sig in (SIG_DFMF, SIG_FMF12, SIG_FMF06R, SIG_FMF06):
        if head.startswith(sig.encode()):
            r.pos = len(sig)
            return sig
    for sig, what in LEGACY_SIGNATURES.items():
        if head.startswith(sig.encode()):
            raise BTFUnsupportedError(f"{r.path}: signature {sig!r} is the Bonn {what} format; this tool reads "
                                      f"DFMF ({SIG_DFMF}) and FMF ({SIG_FMF12}, {SIG_FMF06R}, {SIG_FMF06})")
    raise BTFFormatError(f"signature {head!r}; expected one of {SIG_DFMF}, {SIG_FMF12}, {SIG_FMF06R}, {SIG_FMF06}",
                         r.path, "signature")


def _read_meta(r: _Reader) -> dict:
    start = r.pos
    size = r.u32("meta.size")
    version = r.u32("meta.version")
    if not 1 <= version <= 4:
        raise BTFFormatError(f"version {version}; expected 1 to 4", r.path, "meta.version")
    r.need(max(size - 8, 0), "meta block")
    m = {"meta_version": version,
         "measurement_setup": r.bytes(80, "meta.measurement_setup"),
         "image_sensor": r.bytes(80, "meta.image_sensor"),
         "light_source": r.bytes(80, "meta.light_source")}
    (ppmm,) = r.floats(1, "meta.ppmm")
    if ppmm < 0:
        raise BTFFormatError(f"{ppmm}; expected texels per millimetre >= 0", r.path, "meta.ppmm")
    m["ppmm"] = ppmm
    m["rgb_scale_factor"] = r.floats(3, "meta.rgb_scale_factor")
    m["cosine_flag"] = bool(r.u32("meta.cosine_flag")) if version > 1 else False
    if version > 2:
        n = r.u32("meta.xml_length")
        m["xml"] = r.bytes(n, "meta.xml")
    else:
        m["xml"] = b""
    if version > 3:
        nc = r.u32("meta.num_channels")
        if not 1 <= nc <= MAX_CHANNELS:
            raise BTFFormatError(f"{nc}; expected 1 to {MAX_CHANNELS}", r.path, "meta.num_channels")
        names = []
        for c in range(nc):
            n = r.u32(f"meta.channel_name[{c}].length")
            names.append(r.bytes(n, f"meta.channel_name[{c}]"))
        m["channel_names"] = tuple(names)
    else:
        m["channel_names"] = None
    if start + size != r.pos:
        raise BTFFormatError(f"block declares {size} bytes but its fields take {r.pos - start}", r.path, "meta.size")
    return m


def _read_sampling(r: _Reader) -> tuple[Sampling, Sampling]:
    nv = r.u32("sampling.num_views")
    if not 1 <= nv <= MAX_DIRECTIONS:
        raise BTFFormatError(f"{nv}; expected 1 to {MAX_DIRECTIONS}", r.path, "sampling.num_views")
    r.need(12, "sampling.view[0]")
    nl = struct.unpack_from("<I", r.buf, r.pos + 8)[0]
    if not 1 <= nl <= MAX_DIRECTIONS:
        raise BTFFormatError(f"{nl}; expected 1 to {MAX_DIRECTIONS}", r.path, "sampling.view[0].num_lights")
    rec = np.dtype([("theta", "<f4"), ("phi", "<f4"), ("nl", "<u4"), ("lights", "<f4", (nl, 2))])
    recs = r.array(rec, (nv,), "sampling (views x lights)")
    bad = np.flatnonzero(recs["nl"] != nl)
    if bad.size:
        raise BTFFormatError(f"view {bad[0]} has {recs['nl'][bad[0]]} lights, view 0 has {nl}; every view must "
                             "share one light list", r.path, "sampling")
    lights = recs["lights"]
    if not (np.all(np.isfinite(lights)) and np.all(np.isfinite(recs["theta"])) and np.all(np.isfinite(recs["phi"]))):
        raise BTFFormatError("non-finite direction angle; expected finite radians", r.path, "sampling")
    if np.any(np.abs(lights - lights[0]) > 1e-5):
        v = int(np.flatnonzero(np.any(np.abs(lights - lights[0]) > 1e-5, axis=(1, 2)))[0])
        raise BTFFormatError(f"view {v} has a different light list from view 0; every view must share one "
                             "light list", r.path, "sampling")
    views = _named(Sampling(recs["theta"].astype(np.float64), recs["phi"].astype(np.float64), "file"))
    lights_s = _named(Sampling(lights[0, :, 0].astype(np.float64), lights[0, :, 1].astype(np.float64), "file"))
    # float32 -> float64 -> float32 is exact, so a rewrite reproduces the angles bit for bit.
    return lights_s, views


@functools.lru_cache(maxsize=1)
def _builtin_samplings() -> tuple:
    # made once: every file read compares its directions with each of them
    return tuple((name, make()) for name, make in SAMPLINGS.items())


def _named(s: Sampling) -> Sampling:
    """Give a file's sampling the name of the built-in one it matches (to float32 precision)."""
    for name, ref in _builtin_samplings():
        if ref.count == s.count and ref.same_as(s, atol=1e-5):
            return Sampling(s.theta, s.phi, name)
    return s


def _read_size_and_rotations(r: _Reader, signature: str):
    w = r.u32("width")
    h = r.u32("height")
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise BTFFormatError(f"{w} x {h} texels; expected 1 to {MAX_SIDE} per side", r.path, "width/height")
    rotations = np.zeros((0, 3, 3), np.float32)
    if signature.endswith("R"):
        n = r.u32("num_rotations")
        rotations = r.array("<f4", (n, 3, 3), "rotations").copy()
    return w, h, rotations


def _check_k(k: int, r: _Reader, field: str) -> None:
    if not 1 <= k <= MAX_DIRECTIONS:
        raise BTFFormatError(f"{k} components; expected 1 to {MAX_DIRECTIONS}", r.path, field)


def _read_factor(r: _Reader, dtype, k, rows, cols, n_rows, n_texels, field, check_values) -> tuple[Factor, bool]:
    # Every size is multiplied out in Python integers and checked before mapping.
    if {rows, cols} != {n_rows, n_texels} or (rows != n_rows and cols != n_rows):
        raise BTFFormatError(f"matrix is {rows} x {cols}; expected {n_rows} (views x lights) x {n_texels} "
                             "(texels)", r.path, field)
    transposed = rows != n_rows  # btflib accepts either order; see docs/sources.md, BTF formats 1.3
    r.need((k + rows * k + cols * k) * dtype.itemsize, field)
    S = r.array(dtype, (k,), f"{field}.S")
    A = r.array(dtype, (rows, k), f"{field}.U")
    B = r.array(dtype, (cols, k), f"{field}.SxV")
    U, SxV = (B, A) if transposed else (A, B)
    if check_values:
        for name, a in (("S", S), ("U", U), ("SxV", SxV)):
            bad = check_finite_bits(a)
            if bad is not None:
                raise BTFFormatError(f"non-finite value at flat index {bad}; expected finite numbers",
                                     r.path, f"{field}.{name}")
    return Factor(U, SxV, S), transposed


def _scalar_dtype(size: int, r: _Reader, field: str):
    if size not in SCALAR_DTYPES:
        raise BTFFormatError(f"scalar size {size}; expected 2 (half), 4 (float) or 8 (double)", r.path, field)
    return SCALAR_DTYPES[size]


def read_btf(path, *, mmap: bool = True, check_values: bool = True) -> CompressedBTF:
    """Read a Bonn ``.btf`` file (DFMF ``!DFMF08FCR``; FMF ``!FMF12FCER``, ``!FMF06FCR``, ``!FMF06FC``).

    Parameters
    ----------
    path : file name.
    mmap : map the file instead of reading it; U and SxV then stay on disk in their stored
        dtype until decoded (a 70 MB Dome I file opens in milliseconds).
    check_values : scan every stored number for NaN and infinity (an integer bit test, a few
        tens of milliseconds per 100 MB).

    Raises
    ------
    BTFFormatError : the file is truncated, inconsistent or not a BTF; the message names the
        file, the field and what was expected.
    """
    path = str(path)
    buf = _open_buffer(path, mmap)
    r = _Reader(buf, path)
    sig = _read_signature(r)
    meta = _read_meta(r)
    lights, views = _read_sampling(r)
    w, h, rotations = _read_size_and_rotations(r, sig)
    nc = len(meta["channel_names"]) if meta["channel_names"] else 3
    n_rows = lights.count * views.count
    n_tex = w * h
    hdr = dict(signature=sig, rotations=rotations, **{k: meta[k] for k in (
        "meta_version", "measurement_setup", "image_sensor", "light_source", "rgb_scale_factor", "xml",
        "channel_names")})
    if sig == SIG_DFMF:
        layout = "dfmf"
        kmax = r.u32("num_components")
        model = r.i32("color_model")
        hdr["colour_mean"] = r.floats(3, "color_mean")
        hdr["colour_matrix"] = np.array(r.floats(9, "color_transformation_matrix"), np.float32).reshape(3, 3)
        drr = 0
        factors, sizes, transposed = [], [], []
        for c in range(nc):
            f = f"channel[{c}]"
            size = r.u8(f"{f}.scalar_size")
            dtype = _scalar_dtype(size, r, f"{f}.scalar_size")
            k, rows, cols = r.unpack("<3I", f"{f}.k/rows/cols")
            _check_k(k, r, f"{f}.k")
            if k > kmax:
                raise BTFFormatError(f"{k} components but the header's maximum is {kmax}", r.path, f"{f}.k")
            fac, tr = _read_factor(r, dtype, k, rows, cols, n_rows, n_tex, f, check_values)
            factors.append(fac)
            sizes.append(size)
            transposed.append(tr)
        if max(fac.k for fac in factors) != kmax:
            raise BTFFormatError(f"{kmax}; expected the largest channel k, {max(fac.k for fac in factors)}",
                                 r.path, "num_components")
    else:
        layout = "fmf"
        model = colour.RGB
        drr = 0
        hdr["fmf_header_version"] = 0
        if sig == SIG_FMF12:
            hv = r.u8("fmf.header_version")
            if hv > 2:
                raise BTFFormatError(f"{hv}; expected 0 to 2", r.path, "fmf.header_version")
            hdr["fmf_header_version"] = hv
            if hv >= 1:
                drr = r.u32("fmf.dynamic_range_reduction_method")
            if hv >= 2:
                hw, hh = r.unpack("<2I", "fmf.height_map size")
                if hw * hh:
                    hdr["height_map"] = r.array("<f2", (hh, hw), "fmf.height_map").copy()
                elif hw or hh:
                    raise BTFFormatError(f"{hw} x {hh}; expected both zero or both positive", r.path,
                                         "fmf.height_map size")
        k = r.u32("fmf.num_components")
        _check_k(k, r, "fmf.num_components")
        size = r.u8("fmf.scalar_size")
        dtype = _scalar_dtype(size, r, "fmf.scalar_size")
        k2, rows, cols = r.unpack("<3I", "fmf.k/rows/cols")
        if k2 != k:
            raise BTFFormatError(f"{k2}; expected the same component count as the header, {k}", r.path, "fmf.k")
        fac, tr = _read_factor(r, dtype, k, rows, cols, n_rows * nc, n_tex, "fmf", check_values)
        factors, sizes, transposed = [fac], [size], [tr]
    if r.pos != r.size:
        raise BTFFormatError(f"{r.size - r.pos} bytes follow the last matrix; expected the file to end at byte "
                             f"{r.pos}", path, "end of file")
    names = tuple(n.rstrip(b"\0").decode("latin-1") for n in meta["channel_names"]) if meta["channel_names"] \
        else ("R", "G", "B")
    header = BonnHeader(scalar_sizes=tuple(sizes), transposed=tuple(transposed), **hdr)
    return CompressedBTF(layout, factors, w, h, lights, views, colour_model=model, dynamic_range=drr,
                         cosine_flag=meta["cosine_flag"], ppmm=meta["ppmm"], channel_names=names,
                         header=header, source=path)


# ---- writing -------------------------------------------------------------------------------

def _angles_f32(s: Sampling):
    return s.theta.astype(np.float32), s.phi.astype(np.float32)


def _pad80(b: bytes, field: str) -> bytes:
    if len(b) > 80:
        raise BTFValueError(f"{field}: {len(b)} bytes; the Bonn header holds at most 80")
    return b.ljust(80, b"\0")


def _meta_bytes(btf: CompressedBTF) -> bytes:
    h = btf.header
    v = h.meta_version
    body = [struct.pack("<I", v), _pad80(h.measurement_setup, "measurement_setup"),
            _pad80(h.image_sensor, "image_sensor"), _pad80(h.light_source, "light_source"),
            struct.pack("<f", btf.ppmm), struct.pack("<3f", *h.rgb_scale_factor)]
    if v > 1:
        body.append(struct.pack("<I", int(btf.cosine_flag)))
    if v > 2:
        body.append(struct.pack("<I", len(h.xml)) + h.xml)
    if v > 3:
        names = h.channel_names or tuple(n.encode("latin-1") for n in btf.channel_names)
        body.append(struct.pack("<I", len(names)))
        for n in names:
            body.append(struct.pack("<I", len(n)) + n)
    elif btf.n_channels != 3:
        raise BTFValueError(f"meta version {v} implies 3 channels; this BTF has {btf.n_channels}")
    payload = b"".join(body)
    return struct.pack("<I", len(payload) + 4) + payload


def _sampling_bytes(btf: CompressedBTF) -> bytes:
    lt, lp = _angles_f32(btf.lights)
    vt, vp = _angles_f32(btf.views)
    nl = btf.n_lights
    rec = np.dtype([("theta", "<f4"), ("phi", "<f4"), ("nl", "<u4"), ("lights", "<f4", (nl, 2))])
    recs = np.zeros(btf.n_views, rec)
    recs["theta"], recs["phi"], recs["nl"] = vt, vp, nl
    recs["lights"][:] = np.stack([lt, lp], axis=-1)
    return struct.pack("<I", btf.n_views) + recs.tobytes()


def _write_array(fp, a: np.ndarray, dtype: np.dtype, field: str, chunk_rows: int = 1 << 16) -> None:
    """Write ``a`` converted to ``dtype`` in chunks (memory-mapped sources stay on disk)."""
    n = a.shape[0] if a.ndim else 1
    for s in range(0, max(n, 1), chunk_rows):
        block = np.asarray(a[s:s + chunk_rows] if a.ndim else a)
        _to_dtype(block, dtype, field).tofile(fp)


def _to_dtype(block: np.ndarray, dtype: np.dtype, field: str) -> np.ndarray:
    if block.dtype == dtype:
        return np.ascontiguousarray(block)
    with np.errstate(over="ignore"):
        out = block.astype(dtype)
    if dtype.itemsize == 2 and not np.all(np.isfinite(out)) and np.all(np.isfinite(block)):
        raise BTFValueError(f"{field}: values up to {np.abs(block).max():g} overflow half floats (max 65504); "
                            "write with scalar_size=4")
    return out


def write_btf(btf: CompressedBTF, path, *, scalar_size: int | None = None, progress=None) -> Path:
    """Write ``btf`` as a Bonn file in its own layout (DFMF or FMF).

    Parameters
    ----------
    scalar_size : 2 (half, what btflib writes), 4 or 8 bytes per number; default: as the
        source file stored it, else 2.
    progress : optional ``progress(done, total)`` callback over texel tiles.

    An extrapolated BTF (with an index map) is materialised tile by tile while writing, so its
    target-size eigentextures never sit in memory. The file is written under a temporary
    name and renamed at the end.
    """
    h = btf.header
    sizes = [scalar_size] * len(btf.factors) if scalar_size else list(h.scalar_sizes or [2] * len(btf.factors))
    for s in sizes:
        if s not in SCALAR_DTYPES:
            raise BTFValueError(f"scalar_size {s}; expected 2, 4 or 8")
    if btf.layout == "dfmf":
        sig = SIG_DFMF
    else:
        sig = h.signature if h.signature in (SIG_FMF12, SIG_FMF06R, SIG_FMF06) else SIG_FMF12
        if len(set(sizes)) != 1:
            raise BTFValueError("FMF stores one scalar size")
    if btf.layout == "dfmf" and btf.n_channels != 3 and btf.colour_model not in (colour.RGB, colour.LOG_RGB):
        raise BTFValueError(f"colour model {btf.colour_model} needs 3 channels")
    transposed = h.transposed or (False,) * len(btf.factors)
    total = sum(btf.n_texels for _ in btf.factors)
    done = 0
    with atomic_output(path) as tmp, open(tmp, "wb") as fp:
        fp.write(sig.encode())
        fp.write(_meta_bytes(btf))
        fp.write(_sampling_bytes(btf))
        fp.write(struct.pack("<2I", btf.width, btf.height))
        if sig.endswith("R"):
            rot = np.asarray(h.rotations, np.float32).reshape(-1, 3, 3)
            fp.write(struct.pack("<I", rot.shape[0]) + rot.astype("<f4").tobytes())
        if btf.layout == "dfmf":
            fp.write(struct.pack("<Ii", max(btf.ks), btf.colour_model))
            fp.write(struct.pack("<3f", *h.colour_mean))
            fp.write(np.asarray(h.colour_matrix, "<f4").reshape(9).tobytes())
        else:
            if sig == SIG_FMF12:
                hv = h.fmf_header_version
                fp.write(struct.pack("<B", hv))
                if hv >= 1:
                    fp.write(struct.pack("<I", btf.dynamic_range))
                elif btf.dynamic_range:
                    raise BTFValueError("FMF header version 0 cannot store a dynamic-range method")
                if hv >= 2:
                    hm = h.height_map
                    if hm is None:
                        fp.write(struct.pack("<2I", 0, 0))
                    else:
                        fp.write(struct.pack("<2I", hm.shape[1], hm.shape[0]) + np.asarray(hm, "<f2").tobytes())
            elif btf.dynamic_range:
                raise BTFValueError(f"{sig} cannot store a dynamic-range method; it needs {SIG_FMF12}")
            fp.write(struct.pack("<I", btf.factors[0].k))
        for fi, f in enumerate(btf.factors):
            dtype = SCALAR_DTYPES[sizes[fi]]
            rows = f.U.shape[0]
            field = f"channel[{fi}]" if btf.layout == "dfmf" else "fmf"
            fp.write(struct.pack("<B", sizes[fi]))
            dims = (rows, btf.n_texels) if not transposed[fi] else (btf.n_texels, rows)
            fp.write(struct.pack("<3I", f.k, *dims))
            _write_array(fp, f.S, dtype, f"{field}.S")
            if transposed[fi]:
                done = _write_sxv(fp, btf, fi, dtype, field, progress, done, total)
                _write_array(fp, f.U, dtype, f"{field}.U")
            else:
                _write_array(fp, f.U, dtype, f"{field}.U")
                done = _write_sxv(fp, btf, fi, dtype, field, progress, done, total)
    return Path(path)


def _write_sxv(fp, btf, fi, dtype, field, progress, done, total):
    for s, block in btf.iter_sxv_tiles(fi):
        _to_dtype(np.asarray(block), dtype, f"{field}.SxV").tofile(fp)
        done += block.shape[0]
        if progress:
            progress(done, total)
    return done
