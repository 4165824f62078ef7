"""Mutated files fail cleanly: only errors of the BTFError family, no hang, no big allocation."""

import json
import struct
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BTFError, BonnHeader, read
from btf_core.io_bonn import write_btf
from btf_core.io_native import write_native

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_fuzz  # noqa: E402  (the fuzz bench: the same code runs here at a small size)


def _valid_files(tmp_path):
    out = {}
    p = tmp_path / "dfmf.btf"
    write_btf(random_btf(width=6, height=5, level=0), p)
    out["dfmf"] = p.read_bytes()
    p = tmp_path / "fmf.btf"
    write_btf(random_btf(width=6, height=5, level=0, layout="fmf", ks=(3,), dynamic_range=1,
                         header=BonnHeader(signature="!FMF12FCER", height_map=np.ones((2, 2), np.float16))), p)
    out["fmf"] = p.read_bytes()
    p = tmp_path / "native.btfn"
    write_native(random_btf(width=6, height=5, level=0), p)
    out["native"] = p.read_bytes()
    return out


def _size_field_offsets(data: bytes):
    """Offsets of the uint32 size fields of a Bonn file written by us with meta version 4."""
    offs = [10, 14]  # meta size, meta version
    pos = 10 + struct.unpack_from("<I", data, 10)[0]
    offs.append(pos)  # num views
    nl = struct.unpack_from("<I", data, pos + 12)[0]
    offs.append(pos + 12)  # num lights of view 0
    nv = struct.unpack_from("<I", data, pos)[0]
    pos += 4 + nv * (12 + 8 * nl)
    offs += [pos, pos + 4, pos + 8]  # width, height, rotations
    return offs, pos + 12


def _mutations(name, data, rng):
    n = len(data)
    for cut in sorted(set(rng.integers(0, n, 150).tolist()) | {0, 1, 9, 10, 11, n - 1}):
        yield f"truncate {cut}", data[:cut]
    for _ in range(250):
        b = bytearray(data)
        for pos in rng.integers(0, n, rng.integers(1, 4)):
            b[pos] ^= 1 << int(rng.integers(0, 8))
        yield "bit flips", bytes(b)
    if name != "native":
        offs, body = _size_field_offsets(data)
        offs += list(range(body, min(body + 80, n - 4), 4))  # k, colour model, per-channel sizes...
        for off in offs:
            for value in (0, 1, 2, 3, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, struct.unpack_from("<I", data, off)[0] + 1):
                b = bytearray(data)
                struct.pack_into("<I", b, off, value)
                yield f"size field at {off} = {value}", bytes(b)
    for extra in (b"\0", b"\xff" * 7):
        yield "appended bytes", data + extra


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # huge-but-finite flipped values overflow exp()
@pytest.mark.parametrize("name", ["dfmf", "fmf", "native"])
def test_mutated_files_fail_cleanly(tmp_path, name):
    data = _valid_files(tmp_path)[name]
    rng = np.random.default_rng({"dfmf": 1, "fmf": 2, "native": 3}[name])
    path = tmp_path / ("m.btfn" if name == "native" else "m.btf")
    counts = {"rejected": 0, "accepted": 0}
    for what, mutated in _mutations(name, data, rng):
        path.write_bytes(mutated)
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            btf = read(path)
            btf.decode_image(0, 0)  # a file that reads must also decode (or fail cleanly)
            btf.decode_abrdf(0, 0)
            counts["accepted"] += 1
        except BTFError:
            counts["rejected"] += 1
        except Exception as e:  # pragma: no cover - this is what the test exists to catch
            raise AssertionError(f"{name}, {what}: {type(e).__name__}: {e}") from e
        finally:
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        assert time.perf_counter() - t0 < 5.0, f"{name}, {what}: took too long"
        # decoding needs a few small arrays; nothing proportional to a corrupted size field
        assert peak < 4 * len(data) + (1 << 20), f"{name}, {what}: allocated {peak} bytes"
    assert counts["rejected"] > 300
    assert counts["accepted"] > 0  # flips inside the data leave a valid file


def test_error_messages_name_file_and_field(tmp_path):
    data = _valid_files(tmp_path)["dfmf"]
    offs, _ = _size_field_offsets(data)
    b = bytearray(data)
    struct.pack_into("<I", b, offs[4], 100000)  # width
    p = tmp_path / "wide.btf"
    p.write_bytes(bytes(b))
    with pytest.raises(BTFError) as e:
        read(p)
    msg = str(e.value)
    assert "wide.btf" in msg and ("channel[0]" in msg or "width" in msg) and "expected" in msg


# ---- the fuzz bench at CI size -------------------------------------------------------------------
# bench/bench_fuzz.py feeds >= 10,000 mutants of each format through the command line; here the same
# code runs a few seconds per format on a 2-core CI machine.
CI_MUTANTS = {"dfmf": 80, "fmf": 80, "native": 120, "scanset": 40, "textureset": 300, "catalog": 80}


@pytest.mark.parametrize("fmt", bench_fuzz.FORMATS)
def test_fuzz_bench_at_ci_size(fmt):
    n = CI_MUTANTS[fmt]
    st = bench_fuzz.fuzz((fmt,), n, seed=19, jobs=1)[fmt]
    c = st["counts"]
    shown = {o: st["examples"].get(o) for o in ("traceback", "hang", "over-alloc", "other")}
    assert sum(c.values()) == n
    assert c["traceback"] == c["hang"] == c["over-alloc"] == 0, shown
    # the mutations reach both sides: refused files and files that still read (flips in the data, in
    # informative fields) -- a bench that only truncated would pass the line above trivially
    assert c["refused"] >= n // 4 and c["accepted"] >= n // 20, c
    # a command prints one line or none: a flipped exponent bit that makes the log colour models
    # overflow in btf decode is one warning line, not numpy's
    assert c["other"] == 0, shown["other"]
    assert st["valid_peak"] < bench_fuzz.BASE_BYTES / 4  # the base of the over-allocation limit is ample


def test_bench_mutants_are_reproducible():
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        t = bench_fuzz.build_targets(Path(d), ("native", "catalog"))
        for target in t.values():
            a = [bench_fuzz.mutate(target, i, 5) for i in range(20)]
            assert a == [bench_fuzz.mutate(target, i, 5) for i in range(20)]
            assert len({m for m, _ in a}) > 15 and all(m != target.data for m, _ in a[:10])


# ---- the readers of the text formats: one line naming the file and the field ---------------------

@pytest.fixture(scope="module")
def text_targets(tmp_path_factory):
    return bench_fuzz.build_targets(tmp_path_factory.mktemp("fuzz"), ("scanset", "textureset", "catalog"))


def _edited(target, edit):
    """The target's record after ``edit`` (which edits it in place, or returns ("replace", new))."""
    rec = json.loads(target.data)
    out = edit(rec)
    return json.dumps(out[1] if isinstance(out, tuple) and out[:1] == ("replace",) else rec).encode()


@pytest.mark.parametrize("edit,match", [
    (lambda r: ("replace", [r]), r"scanset.json: a list of 1 item; expected an object"),  # was AttributeError
    (lambda r: r["files"].__setitem__(2, 7), r"scanset.json: files\[2\]: 7; expected the name of a file beside"),
    (lambda r: r["files"].__setitem__(0, "../../etc/passwd"), r"files\[0\]: '../../etc/passwd'; expected"),
    (lambda r: r.update(pitch_mm="0.1"), r"pitch_mm: '0.1'; expected a texel pitch in mm"),
    (lambda r: r.update(pitch_mm=float("nan")), r"pitch_mm: nan; expected a texel pitch"),
    (lambda r: r["lamp"].update(angle_deg=95), r"lamp.angle_deg: 95; expected a lamp angle"),
    (lambda r: r.update(lamp_azimuths_deg=[0, 90, True, 270]), r"lamp_azimuths_deg\[2\]: true; expected lamp"),
    (lambda r: r.pop("files"), r"files: missing; expected it in the file"),
    (lambda r: r.update(size_texels=[12, 10.5]), r"size_texels\[1\]: 10.5; expected an integer"),
])
def test_scanset_records_are_checked(text_targets, edit, match):
    from btf_core.prepare.pipeline import open_scanset, read_scanset
    t = text_targets["scanset"]
    try:
        t.path.write_bytes(_edited(t, edit))
        for reader in (read_scanset, open_scanset):
            with pytest.raises(BTFError, match=match):
                reader(t.path.parent)
    finally:
        t.path.write_bytes(t.data)
    assert read_scanset(t.path.parent).pitch_mm == 0.1  # the valid record reads


@pytest.mark.parametrize("data,match", [
    (b"\xff\xfe{}", r"scanset.json: byte 0 is not UTF-8 text; expected the record of a scan set"),
    (b"[" * 5000 + b"]" * 5000, r"scanset.json: .*arrays and objects"),
    (b'{"a": ' + b"[" * 1500 + b"]" * 1500 + b', "b": "' + b"x" * 20000 + b'"}', r"nested deeper than the parser"),
    (b'{"format": "btf-scanset", "pitch_mm": ' + b"9" * 5000 + b"}", r"more than 4300 digits"),
    (b'{"format": "btf-scanset", "files": [', r"scanset.json: not valid JSON \(Expecting value: line 1"),
])
def test_scanset_decode_errors_name_the_file(text_targets, data, match):
    from btf_core.prepare.pipeline import read_scanset
    t = text_targets["scanset"]
    try:
        t.path.write_bytes(data)
        with pytest.raises(BTFError, match=match) as e:
            read_scanset(t.path.parent)
        assert "\n" not in str(e.value)
    finally:
        t.path.write_bytes(t.data)


@pytest.mark.parametrize("edit,match", [
    (lambda r: r["maps"].update(basecolor=["m_basecolor.png"]), r"maps.basecolor: a list of 1 item; expected the"),
    (lambda r: r["maps"].update(normal="m_normal.png" * 30), r"maps.normal: .*at most 255 bytes"),  # was OSError
    (lambda r: r.update(width="6"), r"width: '6'; expected an integer"),
    (lambda r: r.update(texel_mm=[0.1, -1]), r"texel_mm\[1\]: -1; expected a texel size in mm"),
    (lambda r: ("replace", [r]), r"format: a list of 1 item; expected 'btf-textureset'"),
])
def test_texture_set_records_are_checked(text_targets, edit, match):
    from btf_core.fit.textureset import read_texture_set
    t = text_targets["textureset"]
    try:
        t.path.write_bytes(_edited(t, edit))
        with pytest.raises(BTFError, match=match):
            read_texture_set(t.path)
    finally:
        t.path.write_bytes(t.data)
    assert read_texture_set(t.path).base_color.shape == (5, 6, 3)


@pytest.mark.parametrize("text,match", [
    ('material = [1, 2]\n', None),  # was AttributeError: each non-table is a problem of its own
    ('x = ' + "[" * 1200 + "]" * 1200 + '\n' + "#" * 20000 + '\n', "nested deeper than the parser allows"),
    ('[[material]]\nname = "a"\nextrapolated = "wool.btfn"\nseed = ' + "9" * 5000 + "\n", "more than 4300 digits"),
    ('[[material]]\nname = "a"\nextrapolated = "wool\\u0000.btfn"\n', None),  # NUL in a path: a problem
    ('[[material]]\nname = "a"\nextrapolated = "' + "w" * 5000 + '"\n', None),  # name too long: a problem
    ('[[material]]\nname = "a"\nbtf = "sample.btf"\nscanset = "scanset"\n[material.extrapolate]\nws = nan\n',
     None),
    ("\xff", "not UTF-8"),
])
def test_catalog_reader_refuses_cleanly(text_targets, text, match):
    from btf_core.library import load_catalog
    t = text_targets["catalog"]
    try:
        t.path.write_bytes(text.encode("utf-8", "surrogateescape") if text != "\xff" else b"\xff")
        if match is None:
            cat = load_catalog(t.path)
            assert cat.entries == [] and cat.problems
            for name, msg in cat.problems:
                assert "CATALOG.toml: material" in msg and "expected" in msg and "\n" not in msg, msg
        else:
            with pytest.raises(BTFError, match=match) as e:
                load_catalog(t.path)
            assert "CATALOG.toml" in str(e.value) and "\n" not in str(e.value)
    finally:
        t.path.write_bytes(t.data)
    assert len(load_catalog(t.path).entries) == 3


# ---- scans: a truncated TIFF and an all-black scan are one clear line ----------------------------

def _scan(tmp_path, image, name="s.tif"):
    from btf_core.imageio import write_image
    p = tmp_path / name
    write_image(p, image, dtype="uint16", attributes={"XResolution": 300.0, "ResolutionUnit": "in"})
    return p


def test_truncated_tiff_is_one_line(tmp_path):
    from btf_core.prepare.scans import load_scan
    p = _scan(tmp_path, np.random.default_rng(0).random((200, 300, 3)))
    raw = p.read_bytes()
    for cut in (1000, len(raw) // 2, len(raw) - 10):
        q = tmp_path / f"cut{cut}.tif"
        q.write_bytes(raw[:cut])
        with pytest.raises(BTFError) as e:
            load_scan(q)
        msg = str(e.value)
        assert msg.startswith(f"{q}: reading pixels failed") and "truncated" in msg and "\n" not in msg, msg
    q = tmp_path / "head.tif"
    q.write_bytes(raw[:100])
    with pytest.raises(BTFError, match=r"head.tif: OpenImageIO cannot read it \(.*\); expected an image file"):
        load_scan(q)


@pytest.mark.parametrize("value", [0.0, 0.5, 1e-4])
def test_blank_scan_is_refused_in_one_line(tmp_path, value):
    import warnings
    from btf_core.prepare.scans import load_scan
    p = _scan(tmp_path, np.full((20, 30, 3), value))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # was a numpy RuntimeWarning deep in the registration
        with pytest.raises(BTFError, match=r"s.tif: pixels: pixel values from .*: a blank scan"):
            load_scan(p)
    img, dpi, _ = load_scan(_scan(tmp_path, np.random.default_rng(1).random((20, 30, 3)) * 0.01, "dark.tif"))
    assert dpi == 300.0 and img.max() > 0  # a dark scan with texture is a scan
