"""Bonn .btf reading and writing: byte-faithful round trips, an independent reader, hand-built files."""

import struct
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BTFFormatError, BonnHeader, colour
from btf_core.io_bonn import read_btf, write_btf
from btf_core.sampling import small_sampling


def _bytes(path):
    return path.read_bytes()


@pytest.mark.parametrize("scalar_size", [2, 4, 8])
def test_dfmf_round_trip_is_byte_faithful(tmp_path, scalar_size):
    dtype = {2: np.float16, 4: np.float32, 8: np.float64}[scalar_size]
    btf = random_btf(dtype=dtype, header=BonnHeader(
        measurement_setup=b"Dome I", image_sensor=b"sensor", light_source=b"LEDs", xml=b"<measurement/>",
        rgb_scale_factor=(0.5, 1.25, 2.0), colour_mean=(0.1, 0.2, 0.3),
        colour_matrix=np.arange(9, dtype=np.float32).reshape(3, 3) / 7, scalar_sizes=(scalar_size,) * 3))
    a, b = tmp_path / "a.btf", tmp_path / "b.btf"
    write_btf(btf, a)
    back = read_btf(a)
    write_btf(back, b)
    assert _bytes(a) == _bytes(b)
    assert back.ks == (4, 3, 2) and back.width == 8 and back.height == 6
    assert back.header.xml == b"<measurement/>" and back.header.rgb_scale_factor == (0.5, 1.25, 2.0)
    assert back.header.measurement_setup.rstrip(b"\0") == b"Dome I"
    assert np.float32(back.ppmm) == np.float32(10.24)
    for f0, f1 in zip(btf.factors, back.factors):
        assert f1.U.dtype == dtype
        np.testing.assert_array_equal(f0.U, f1.U)
        np.testing.assert_array_equal(f0.SxV, f1.SxV)
        np.testing.assert_array_equal(f0.S, f1.S)
    np.testing.assert_array_equal(back.lights.theta, btf.lights.theta.astype(np.float32))


@pytest.mark.parametrize("meta_version", [1, 2, 3, 4])
def test_older_meta_versions_round_trip(tmp_path, meta_version):
    btf = random_btf(header=BonnHeader(meta_version=meta_version, xml=b"<x/>" if meta_version > 2 else b""),
                     cosine_flag=meta_version > 1)
    a, b = tmp_path / "a.btf", tmp_path / "b.btf"
    write_btf(btf, a)
    back = read_btf(a)
    write_btf(back, b)
    assert _bytes(a) == _bytes(b)
    assert back.header.meta_version == meta_version
    assert back.cosine_flag == (meta_version > 1)
    assert back.channel_names == ("R", "G", "B")


def test_pysmtb_reads_our_dfmf_and_gets_the_same_values(tmp_path):
    btf_mod = pytest.importorskip("pysmtb.btf")
    btf = random_btf(width=10, height=7, ks=(5, 4, 3), level=2)
    path = tmp_path / "ours.btf"
    write_btf(btf, path)
    meta, data = btf_mod.read_ubo_btf_dfmf(str(path))
    assert (meta.width, meta.height, meta.num_views, meta.num_lights) == (10, 7, 43, 43)
    assert meta.ppmm == pytest.approx(10.24, rel=1e-6)
    assert meta.cosine_in_data == 0
    ours = read_btf(path)
    rng = np.random.default_rng(1)
    texels = rng.integers(0, 70, 200)
    lights = rng.integers(0, 43, 200)
    views = rng.integers(0, 43, 200)
    rows = views * 43 + lights
    # Decode from pysmtb's arrays with the published model-11 formula, independently of our code.
    raw = np.stack([np.einsum("ij,ij->i", data.U[c][rows].astype(np.float64), data.SxV[c][texels].astype(np.float64))
                    for c in range(3)], axis=-1)
    y = np.exp(raw[:, 0]) - 1e-5
    u = raw[:, 1] * (y + 1e-5)
    v = raw[:, 2] * (y + 1e-5)
    M = np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])
    expected = np.stack([y, u, v], -1) @ M.T
    np.testing.assert_allclose(ours.decode_values(texels, lights, views), expected, rtol=2e-5, atol=1e-6)
    for c in range(3):
        np.testing.assert_array_equal(data.U[c], btf.factors[c].U)
        np.testing.assert_array_equal(data.SxV[c], btf.factors[c].SxV)


def _fmf12_by_hand(path, U, SxV, S, s, width, height, drr, height_map):
    """An FMF12 file assembled from the format description alone, not by our writer."""
    meta = struct.pack("<I", 4) + b"setup".ljust(80, b"\0") + b"\0" * 160 + struct.pack("<f3f", 20.0, 1, 1, 1)
    meta += struct.pack("<I", 1) + struct.pack("<I", 0)
    meta += struct.pack("<I", 3) + b"".join(struct.pack("<I", 1) + c for c in (b"R", b"G", b"B"))
    out = b"!FMF12FCER" + struct.pack("<I", len(meta) + 4) + meta
    out += struct.pack("<I", s.count)
    for t, p in zip(s.theta, s.phi):
        out += struct.pack("<ffI", t, p, s.count)
        out += np.stack([s.theta, s.phi], -1).astype("<f4").tobytes()
    out += struct.pack("<II", width, height) + struct.pack("<I", 0)
    out += struct.pack("<BI", 2, drr) + struct.pack("<II", height_map.shape[1], height_map.shape[0])
    out += height_map.astype("<f2").tobytes()
    k = U.shape[1]
    out += struct.pack("<IBIII", k, 4, k, U.shape[0], SxV.shape[0])
    out += S.astype("<f4").tobytes() + U.astype("<f4").tobytes() + SxV.astype("<f4").tobytes()
    path.write_bytes(out)


def test_fmf12_from_the_format_description(tmp_path):
    s = small_sampling(1)
    rng = np.random.default_rng(3)
    w, h, k = 5, 4, 6
    U = rng.standard_normal((s.count ** 2 * 3, k)).astype(np.float32) * 0.1
    SxV = rng.standard_normal((w * h, k)).astype(np.float32) * 0.1
    S = np.arange(k, 0, -1).astype(np.float32)
    hm = rng.random((3, 2)).astype(np.float16)
    path = tmp_path / "hand.btf"
    _fmf12_by_hand(path, U, SxV, S, s, w, h, drr=1, height_map=hm)
    btf = read_btf(path)
    assert btf.layout == "fmf" and btf.dynamic_range == 1 and btf.cosine_flag
    np.testing.assert_array_equal(btf.header.height_map, hm)
    texel, light, view = 13, 5, 11
    row = view * s.count + light
    raw = np.array([U[row * 3 + c] @ SxV[texel] for c in range(3)], np.float64)
    expected = (np.exp(raw) - 1e-5) / np.cos(np.float32(s.theta[light]))
    np.testing.assert_allclose(btf.decode_values([texel], [light], [view])[0], expected, rtol=1e-5)
    np.testing.assert_allclose(btf.decode_image(light, view)[texel // w, texel % w], expected, rtol=1e-5)
    np.testing.assert_allclose(btf.decode_abrdf(texel % w, texel // w)[view, light], expected, rtol=1e-5)
    # and our writer reproduces the hand-built bytes exactly
    out = tmp_path / "ours.btf"
    write_btf(btf, out)
    assert out.read_bytes() == path.read_bytes()


@pytest.mark.parametrize("signature", ["!FMF12FCER", "!FMF06FCR", "!FMF06FC"])
def test_fmf_variants_round_trip(tmp_path, signature):
    btf = random_btf(layout="fmf", ks=(5,), header=BonnHeader(signature=signature))
    if signature == "!FMF12FCER":
        btf = replace(btf, dynamic_range=1)
    a, b = tmp_path / "a.btf", tmp_path / "b.btf"
    write_btf(btf, a)
    assert a.read_bytes().startswith(signature.encode())
    back = read_btf(a)
    assert back.header.signature == signature and back.layout == "fmf"
    write_btf(back, b)
    assert a.read_bytes() == b.read_bytes()
    np.testing.assert_allclose(back.decode_image(2, 3), btf.decode_image(2, 3), rtol=1e-6)


def test_transposed_dfmf_matrices_are_accepted(tmp_path):
    btf = random_btf()
    normal = tmp_path / "n.btf"
    write_btf(btf, normal)
    t = replace(btf, header=replace(btf.header, transposed=(True, False, True)))
    tp = tmp_path / "t.btf"
    write_btf(t, tp)
    assert normal.read_bytes() != tp.read_bytes()
    back = read_btf(tp)
    assert back.header.transposed == (True, False, True)
    np.testing.assert_array_equal(back.decode_image(1, 2), read_btf(normal).decode_image(1, 2))
    again = tmp_path / "t2.btf"
    write_btf(back, again)
    assert again.read_bytes() == tp.read_bytes()


def test_cosine_flag_divides_by_cos_theta_light(tmp_path):
    plain = random_btf(colour_model=0)
    flagged = replace(plain, cosine_flag=True)
    light = 10  # on the 45 degree ring of small_sampling(1)
    ratio = plain.decode_image(light, 0) / flagged.decode_image(light, 0)
    np.testing.assert_allclose(ratio, np.cos(plain.lights.theta[light]), rtol=1e-5)


def test_index_mapped_btf_is_materialised_when_written(tmp_path):
    sample = random_btf(width=4, height=3)
    rng = np.random.default_rng(0)
    im = rng.integers(0, 12, 10 * 9)
    big = sample.with_index_map(im, 10, 9)
    path = tmp_path / "big.btf"
    write_btf(big, path)
    back = read_btf(path)
    assert (back.width, back.height) == (10, 9) and back.index_map is None
    for c in range(3):
        np.testing.assert_array_equal(back.factors[c].SxV, sample.factors[c].SxV[im])
    np.testing.assert_array_equal(back.decode_image(4, 7), big.decode_image(4, 7))


def test_half_overflow_is_a_clear_error(tmp_path):
    btf = random_btf(dtype=np.float32)
    btf.factors[0].SxV[0, 0] = 1e6
    with pytest.raises(ValueError, match="overflow half"):
        write_btf(btf, tmp_path / "x.btf", scalar_size=2)
    assert not list(tmp_path.iterdir())  # nothing half-written left behind
    write_btf(btf, tmp_path / "x.btf", scalar_size=4)
    assert read_btf(tmp_path / "x.btf").factors[0].SxV[0, 0] == 1e6


def test_unsupported_colour_model_reads_but_does_not_decode(tmp_path):
    btf = random_btf(colour_model=2)
    write_btf(btf, tmp_path / "lab.btf")
    back = read_btf(tmp_path / "lab.btf")
    assert back.colour_model == 2
    with pytest.raises(NotImplementedError, match="Lab"):
        back.decode_image(0, 0)


def test_dome1_sampling_is_recognised(tmp_path):
    from btf_core.sampling import dome1
    rng = np.random.default_rng(0)
    from btf_core import CompressedBTF, Factor
    s = dome1()
    f = [Factor(rng.random((s.count ** 2, 1)).astype(np.float16), rng.random((4, 1)).astype(np.float16),
                np.ones(1, np.float16)) for _ in range(3)]
    write_btf(CompressedBTF("dfmf", f, 2, 2, s, s, colour_model=colour.RGB), tmp_path / "d.btf")
    back = read_btf(tmp_path / "d.btf")
    assert back.lights.name == "dome1" and back.n_rows == 22801


def test_not_memory_mapped_reading_gives_the_same(tmp_path, rbtf):
    write_btf(rbtf, tmp_path / "a.btf")
    a = read_btf(tmp_path / "a.btf", mmap=True)
    b = read_btf(tmp_path / "a.btf", mmap=False)
    np.testing.assert_array_equal(a.decode_image(3, 4), b.decode_image(3, 4))


def test_trailing_bytes_and_truncation_name_the_problem(tmp_path, rbtf):
    p = tmp_path / "a.btf"
    write_btf(rbtf, p)
    data = p.read_bytes()
    (tmp_path / "long.btf").write_bytes(data + b"\0")
    with pytest.raises(BTFFormatError, match="1 bytes follow the last matrix"):
        read_btf(tmp_path / "long.btf")
    (tmp_path / "short.btf").write_bytes(data[:-1])
    with pytest.raises(BTFFormatError, match=r"short\.btf.*channel\[2\].*truncated"):
        read_btf(tmp_path / "short.btf")
    (tmp_path / "sig.btf").write_bytes(b"!XYZ" + data[4:])
    with pytest.raises(BTFFormatError, match="signature"):
        read_btf(tmp_path / "sig.btf")
