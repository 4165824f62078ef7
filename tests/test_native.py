"""The native .btfn format: lossless, self-describing, readable without our code."""

import json
import struct

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BTFFormatError, BonnHeader, read, write
from btf_core.io_bonn import write_btf
from btf_core.io_native import read_native, write_native


def test_bonn_to_native_and_back_is_byte_identical(tmp_path):
    btf = random_btf(header=BonnHeader(xml=b"<m/>", measurement_setup=b"dome", rgb_scale_factor=(1.5, 1, 0.5)),
                     cosine_flag=True)
    a, n, b = tmp_path / "a.btf", tmp_path / "a.btfn", tmp_path / "b.btf"
    write_btf(btf, a)
    write(read(a), n)
    assert n.read_bytes()[:8] == b"BTFNATV1"
    write(read(n), b, format="dfmf")
    assert a.read_bytes() == b.read_bytes()


def test_native_is_self_describing_and_aligned(tmp_path):
    btf = random_btf(width=5, height=4)
    p = tmp_path / "x.btfn"
    write_native(btf, p)
    raw = p.read_bytes()
    (hlen,) = struct.unpack("<Q", raw[8:16])
    h = json.loads(raw[16:16 + hlen])
    assert h["width"] == 5 and h["height"] == 4 and h["ks"] == [4, 3, 2] and h["colour_model"] == 11
    assert h["ppmm"] == pytest.approx(10.24)
    assert len(h["lights"]["theta"]) == btf.n_lights
    for name, spec in h["arrays"].items():
        assert spec["offset"] % 64 == 0
    # the README's ten-line reader, verbatim in spirit: JSON + offsets
    spec = h["arrays"][h["factors"][1]["SxV"]]
    a = np.frombuffer(raw, spec["dtype"], int(np.prod(spec["shape"])), spec["offset"]).reshape(spec["shape"])
    np.testing.assert_array_equal(a, btf.factors[1].SxV)


def test_index_map_stored_or_materialised(tmp_path):
    sample = random_btf(width=4, height=4)
    rng = np.random.default_rng(2)
    im = rng.integers(0, 16, 30 * 20)
    big = sample.with_index_map(im, 30, 20)
    small, full = tmp_path / "map.btfn", tmp_path / "full.btfn"
    write_native(big, small)
    write_native(big, full, materialise=True)
    a, b = read_native(small), read_native(full)
    assert a.index_map is not None and (a.sample_width, a.sample_height) == (4, 4)
    assert b.index_map is None and b.factors[0].SxV.shape[0] == 600
    assert small.stat().st_size < full.stat().st_size
    np.testing.assert_array_equal(a.decode_image(3, 1), b.decode_image(3, 1))
    np.testing.assert_array_equal(a.decode_image(3, 1), big.decode_image(3, 1))
    np.testing.assert_array_equal(np.asarray(a.index_map), im)


def test_fmf_with_height_map_in_native(tmp_path):
    hm = np.arange(6, dtype=np.float16).reshape(2, 3)
    btf = random_btf(layout="fmf", ks=(3,), dynamic_range=1, header=BonnHeader(signature="!FMF12FCER", height_map=hm))
    p = tmp_path / "f.btfn"
    write_native(btf, p)
    back = read_native(p)
    assert back.layout == "fmf" and back.dynamic_range == 1
    np.testing.assert_array_equal(back.header.height_map, hm)
    np.testing.assert_allclose(back.decode_values([3], [2], [1]), btf.decode_values([3], [2], [1]))


def _rewrite_header(path, edit):
    raw = bytearray(path.read_bytes())
    (hlen,) = struct.unpack("<Q", raw[8:16])
    h = json.loads(raw[16:16 + hlen])
    edit(h)
    text = json.dumps(h).encode().ljust(hlen, b" ")
    assert len(text) == hlen
    raw[16:16 + hlen] = text
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("edit,match", [
    (lambda h: h["arrays"]["SxV0"].update(offset=10 ** 9), "outside the file"),
    (lambda h: h["arrays"]["U0"].update(dtype="object"), "dtype"),
    (lambda h: h.update(width=99), "SxV has"),
    (lambda h: h.update(version=7), "version 7"),
    (lambda h: h.pop("layout"), "layout: missing"),
    (lambda h: h["lights"].update(theta=["x"] * 19), "directions"),
])
def test_corrupt_native_headers_are_clear_errors(tmp_path, edit, match):
    p = tmp_path / "x.btfn"
    write_native(random_btf(), p)
    _rewrite_header(p, edit)
    with pytest.raises(BTFFormatError, match=match):
        read_native(p)
