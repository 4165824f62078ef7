"""The OSL export (btf_core.osl_export): the images hold the BTF exactly, and the shader's way of
reading them (look-up + table walk + per-sample decoding, transcribed in numpy) reproduces the
core's decode_at, which the reference renderer uses."""
import json
from dataclasses import replace

import numpy as np
import pytest

from btf_core import CompressedBTF, Factor
from btf_core.errors import BTFFormatError, BTFUnsupportedError, BTFValueError
from btf_core.imageio import read_image
from btf_core.interp import DirectionInterpolator
from btf_core.osl_export import (KMAX, DirectionTable, evaluate_export, export_osl, read_osl_export,
                                 table_weights)
from btf_core.sampling import dome1, small_sampling

from conftest import random_btf


def dense(idx, w, n):
    out = np.zeros((idx.shape[0], n))
    np.add.at(out, (np.arange(idx.shape[0])[:, None], idx), w)
    return out


def queries(s, n=20000, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 3))
    q[:, 2] = np.abs(q[:, 2])
    # exact sample directions, near-horizon ones (outside the hull: clamped), and below the horizon
    return np.concatenate([q, s.vectors, s.vectors * [1, 1, 0.02], [[0.3, 0.1, -0.2], [0, 0, 0]]])


@pytest.mark.parametrize("sampling", [dome1(), small_sampling(1), small_sampling(2)], ids=["dome1", "s1", "s2"])
def test_table_walk_gives_the_core_interpolation_weights(sampling):
    table = DirectionTable(sampling, 128)
    q = queries(sampling)
    ref = dense(*DirectionInterpolator(sampling).weights(q, beyond="clamp"), sampling.count)
    got = dense(*table_weights(table, q), sampling.count)
    # float32 vertex positions in the table: weights agree to ~1e-6
    assert np.abs(got - ref).max() < 5e-6
    assert np.all(got[-2:] == 0)  # below the horizon and the zero vector
    # the start pixels really are a coarse guess: at 128 px many queries need a walk step
    R = table.size
    p = q[: 20000, :2] / (1 + q[: 20000, 2:3] / np.linalg.norm(q[: 20000], axis=1, keepdims=True)) \
        / np.linalg.norm(q[: 20000], axis=1, keepdims=True)
    ij = np.clip(np.floor((p + 1) * 0.5 * R).astype(int), 0, R - 1)
    start = table.image[ij[:, 1], ij[:, 0], 0]
    found = DirectionInterpolator(sampling).triangulation.find_simplex(p)
    assert np.any((start >= 0) & (start != found))


def test_table_layout():
    s = dome1()
    t = DirectionTable(s, 64)
    assert t.counts == {"vertices": 151, "triangles": len(DirectionInterpolator(s).triangulation.simplices),
                        "edges": 24}
    assert t.image.shape == (69, 276, 4) and t.image.dtype == np.float32
    assert np.allclose(t.cos_theta, np.cos(s.theta), atol=1e-7)
    # every hull edge's two neighbours share one of its vertices
    for e, (a, b, _, _) in enumerate(t.edges):
        ea, eb = t.adjacent[e]
        assert a in t.edges[ea, :2] and b in t.edges[eb, :2]
    # the zenith pixel starts inside a triangle, the far corner on a hull edge
    assert t.image[32, 32, 0] >= 0 and t.image[0, 0, 0] < 0
    with pytest.raises(BTFValueError, match="look-up size"):
        DirectionTable(s, 4)


def check_export(btf, tmp_path, n=3000, seed=0):
    info = read_osl_export(export_osl(btf, tmp_path, "t", lookup_size=96))
    rng = np.random.default_rng(seed)
    u = rng.uniform(-3, btf.width + 3, n)  # beyond the edges: wrapped
    v = rng.uniform(-3, btf.height + 3, n)
    L = rng.standard_normal((n, 3))
    V = rng.standard_normal((n, 3))
    L[:, 2] = np.abs(L[:, 2]) + 0.05
    V[:, 2] = np.abs(V[:, 2]) + 0.05
    ref = btf.decode_at(u, v, L, V, wrap=True)
    got = evaluate_export(info, u, v, L, V)
    scale = np.abs(ref).max()
    assert np.abs(got - ref).max() < 2e-5 * scale, np.abs(got - ref).max() / scale
    return info


def test_export_dfmf_log_model_with_cosine(tmp_path):
    btf = random_btf(width=7, height=5, ks=(5, 3, 2), level=2, dtype=np.float32, colour_model=11,
                     cosine_flag=True)
    info = check_export(btf, tmp_path)
    assert info["k"] == [5, 3, 2] and info["kmax"] == 8 and info["cosine_flag"] is True
    img, _ = read_image(info["paths"]["sxv"][0])
    assert img.shape == (5, 7, 8)
    assert np.array_equal(img[..., :5].reshape(-1, 5), btf.channel_SxV(0))  # k000.. in component order
    assert np.all(img[..., 5:] == 0)
    u, _ = read_image(info["paths"]["u"][1])
    assert u.shape == (btf.n_views, btf.n_lights, 4)
    assert np.array_equal(u[2, 3, :3], btf.channel_U(1)[2 * btf.n_lights + 3])


def test_export_yuv_with_index_map(tmp_path):
    sample = random_btf(width=6, height=4, ks=(4, 4, 4), level=1, dtype=np.float32, colour_model=1)
    rng = np.random.default_rng(3)
    full = sample.with_index_map(rng.integers(0, 24, 9 * 7), 9, 7)
    info = check_export(full, tmp_path)
    assert (info["width"], info["height"], info["sample_width"], info["sample_height"]) == (9, 7, 6, 4)
    idx, _ = read_image(info["paths"]["index"])
    t = np.asarray(full.index_map).reshape(7, 9)
    assert np.array_equal(idx[..., 0], t % 6) and np.array_equal(idx[..., 1], t // 6)
    img, _ = read_image(info["paths"]["sxv"][2])
    assert img.shape == (4, 6, 4)  # eigentextures stay at sample size


def test_export_fmf_dynamic_range_shares_one_eigentexture_file(tmp_path):
    btf = random_btf(width=5, height=5, ks=(6,), level=1, layout="fmf", dtype=np.float32)
    btf = replace(btf, dynamic_range=1)
    info = check_export(btf, tmp_path)
    assert len(set(info["files"]["sxv"])) == 1 and len(set(info["files"]["u"])) == 3


def test_export_pca_model_and_other_view_sampling(tmp_path):
    rng = np.random.default_rng(5)
    L, Vs = small_sampling(1), small_sampling(2)
    f = [Factor(rng.random((L.count * Vs.count, 3)).astype(np.float32), rng.random((16, 3)).astype(np.float32),
                np.ones(3)) for _ in range(3)]
    header = replace(random_btf().header, colour_mean=(0.1, 0.2, 0.05),
                     colour_matrix=np.array([[0.9, 0.1, 0.0], [0.0, 1.1, 0.1], [0.2, 0.0, 0.8]], np.float32))
    btf = CompressedBTF("dfmf", f, 4, 4, L, Vs, colour_model=3, ppmm=5.0, header=header)
    info = check_export(btf, tmp_path)
    assert info["files"]["views"] != info["files"]["lights"]
    assert info["texel_mm"] == [0.2, 0.2] and info["size_mm"] == [0.8, 0.8]


def test_bad_input(tmp_path):
    btf = random_btf(dtype=np.float32)
    with pytest.raises(BTFValueError, match="no texel pitch"):
        export_osl(replace(btf, ppmm=0.0), tmp_path)
    big = random_btf(width=2, height=2, ks=(KMAX + 1, 1, 1), dtype=np.float32)
    with pytest.raises(BTFValueError, match=f"at most {KMAX}"):
        export_osl(big, tmp_path)
    with pytest.raises(BTFUnsupportedError, match="colour model 2"):
        export_osl(replace(btf, colour_model=2), tmp_path)
    with pytest.raises(BTFValueError, match="plain file-name stem"):
        export_osl(btf, tmp_path, name="../x")
    path = export_osl(btf, tmp_path, "ok", lookup_size=16)
    info = json.loads(path.read_text())
    bad = tmp_path / "bad_osl.json"
    bad.write_text(json.dumps({**info, "format": "other"}))
    with pytest.raises(BTFFormatError, match="format 'other'"):
        read_osl_export(bad)
    (tmp_path / info["files"]["u"][0]).unlink()
    with pytest.raises(BTFFormatError, match="ok_u_0.exr it names is missing"):
        read_osl_export(path)
    assert not list(tmp_path.glob(".*tmp*"))  # nothing half-written left behind
