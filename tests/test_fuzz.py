"""Mutated files fail cleanly: only errors of the BTFError family, no hang, no big allocation."""

import struct
import time
import tracemalloc

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BTFError, BonnHeader, read
from btf_core.io_bonn import write_btf
from btf_core.io_native import write_native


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
