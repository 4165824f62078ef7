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
    (lambda h: h.update(version=7), "version: 7; expected 1 to 1"),
    (lambda h: h.pop("layout"), "layout: missing"),
    (lambda h: h["lights"].update(theta=["x"] * 19), "directions"),
])
def test_corrupt_native_headers_are_clear_errors(tmp_path, edit, match):
    p = tmp_path / "x.btfn"
    write_native(random_btf(), p)
    _rewrite_header(p, edit)
    with pytest.raises(BTFFormatError, match=match):
        read_native(p)


def _repack(path, edit=None, text_edit=None):
    """Rewrite the header of ``path`` (parsed, edited, or edited as text), moving the arrays behind it so
    that only the edited field is wrong."""
    raw = path.read_bytes()
    (hlen,) = struct.unpack("<Q", raw[8:16])
    h = json.loads(raw[16:16 + hlen])
    text = json.dumps(h)
    if edit:
        edit(h)
        text = json.dumps(h)
    if text_edit:
        text = text_edit(text)
    L = (16 + len(text) + 64 + 63) // 64 * 64 - 16
    delta = 16 + L - (16 + hlen)
    h2 = json.loads(text) if text_edit is None else None
    if h2 is not None:
        for spec in h2.get("arrays", {}).values():
            if isinstance(spec, dict) and isinstance(spec.get("offset"), int):
                spec["offset"] += delta
        text = json.dumps(h2)
    else:  # the text is not JSON any more: move the offsets in the text
        import re
        text = re.sub(r'("offset": )(\d+)', lambda m: m.group(1) + str(int(m.group(2)) + delta), text)
    body = text.encode("utf-8").ljust(L, b" ")
    assert len(body) == L
    path.write_bytes(raw[:8] + struct.pack("<Q", L) + body + raw[16 + hlen:])


@pytest.mark.parametrize("edit,text_edit,field,match", [
    # the cases of issue 19: tracebacks before, accepted silently before
    (None, lambda t: t.replace('"width": 6', '"width": ' + "[" * 200_000), "header", "arrays and objects"),
    (None, lambda t: t.replace('"width": 6', '"pad": "' + "x" * 20000 + '", "width": ' + "[" * 1500 + "]" * 1500),
     "header", "nested deeper than the parser allows"),
    (None, lambda t: t.replace('"width": 6', '"width": ' + "9" * 5000), "header", "more than 4300 digits"),
    (None, lambda t: t.replace('"width": 6', '"width": ' + "9" * 4000), "width", "expected an integer from 1"),
    (lambda h: h["arrays"]["U0"].update(shape=[2**32, 2**32, 0]), None, "arrays.U0.shape", "expected 2 integers"),
    (lambda h: h.update(channel_names=["R", 7, "B"]), None, "channel_names[1]", "expected a non-empty string"),
    (lambda h: h.update(ppmm=-5), None, "ppmm", "-5; expected texels per millimetre from 0"),
    (None, lambda t: t.replace('"ppmm": 10.24', '"ppmm": NaN'), "header", "NaN is not a number"),
    (None, lambda t: t.replace('"ppmm": 10.24', '"ppmm": 1e999'), "ppmm", "inf; expected texels per millimetre"),
    (lambda h: h.update(ppmm=1e-320), None, "ppmm", "expected 0 (unknown) or texels per millimetre"),
    (lambda h: h.update(version=-1), None, "version", "-1; expected 1 to 1"),
    (lambda h: h["arrays"]["U0"].update(dtype="<i4"), None, "arrays.U0.dtype", "expected a float type"),
    (lambda h: h["arrays"]["U0"].update(offset=64), None, "arrays.U0.offset", "after the header"),
    (lambda h: h["arrays"]["U0"].update(offset=h["arrays"]["U0"]["offset"] + 8), None, "arrays.U0.offset",
     "a multiple of 64"),
    (lambda h: h["bonn"].update(scalar_sizes=[2]), None, "bonn.scalar_sizes", "expected a list of 3 items"),
    (lambda h: h["bonn"].update(rgb_scale_factor=[1, 1e300, 1]), None, "bonn.rgb_scale_factor[1]", "finite numbers"),
    (lambda h: h["bonn"].update(signature="!FMF12FCER"), None, "bonn.signature", "layout dfmf"),
    (lambda h: h["lights"].update(theta=[3.0] * 7), None, "lights.theta[0]", "polar angles"),
    (lambda h: h.update(ks=[4, 3, 9]), None, "ks", "the components of the factors' arrays"),
    (lambda h: h.update(factors=h["factors"][:2], ks=[4, 3]), None, "factors", "one per channel"),
    (lambda h: h.update(cosine_flag=1), None, "cosine_flag", "1; expected true or false"),
    (lambda h: h.update(layout="pvf"), None, "layout", "expected one of 'dfmf', 'fmf'"),
])
def test_every_native_header_field_is_checked(tmp_path, edit, text_edit, field, match):
    p = tmp_path / "x.btfn"
    write_native(random_btf(width=6, height=5, level=0), p)
    _repack(p, edit, text_edit)
    with pytest.raises(BTFFormatError) as e:
        read_native(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {field}: ") and match in msg and "expected" in msg, msg
    assert "\n" not in msg and len(msg) < 400


def test_repacked_header_still_reads(tmp_path):
    # the helper above moves the arrays correctly: an unedited header reads back equal
    btf = random_btf(width=6, height=5, level=0)
    p = tmp_path / "x.btfn"
    write_native(btf, p)
    _repack(p, lambda h: h.update(extra="x" * 5000))
    np.testing.assert_array_equal(read_native(p).decode_image(2, 1), btf.decode_image(2, 1))


def test_info_json_is_strict_json(tmp_path, capsys):
    from btf_core.cli import main
    p = tmp_path / "x.btfn"
    write_native(random_btf(width=6, height=5, level=0), p)
    _repack(p, lambda h: h.update(ppmm=0))  # no pitch: the pitch and size fields are null, not NaN or inf
    assert main(["info", "--json", str(p)]) == 0
    d = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"{c} in btf info --json"))
    assert d["ppmm"] == 0 and d["pitch_mm"] is None and d["size_mm"] is None
