"""Building compressed BTFs from a dense source with the streamed SVD."""

import numpy as np
import pytest

from btf_core import BTFValueError
from btf_core.build import build_compressed
from btf_core.example import bumpy_material
from btf_core.io_bonn import read_btf, write_btf
from btf_core.sampling import small_sampling


def _dense(src, n, rows):
    return np.asarray(src(0, n))  # (texels, rows, 3)


@pytest.mark.parametrize("layout,model", [("dfmf", 11), ("dfmf", 0), ("fmf", 0)])
def test_build_reconstructs_the_source(tmp_path, layout, model):
    s = small_sampling(1)
    w, h = 24, 20
    src = bumpy_material(w, h, s, s, seed=4)
    dense = _dense(src, w * h, s.count ** 2)
    ks = (40,) * 3 if layout == "fmf" else (32, 24, 24)
    btf = build_compressed(src, w, h, s, s, 40 if layout == "fmf" else ks, colour_model=model,
                           layout=layout, dynamic_range=1 if layout == "fmf" else 0, block_size=100,
                           dtype=np.float32, ppmm=12.5)
    assert btf.ks == ks
    dec = btf.decode_values(np.repeat(np.arange(w * h), s.count ** 2), np.tile(np.arange(s.count), s.count * w * h),
                            np.tile(np.repeat(np.arange(s.count), s.count), w * h)).reshape(dense.shape)
    rel = np.linalg.norm(dec - dense) / np.linalg.norm(dense)
    assert rel < 0.01, rel
    if model == 0 and layout == "dfmf":  # linear: the streamed SVD must be as good as the exact one
        for c in range(3):
            sv = np.linalg.svd(dense[:, :, c], compute_uv=False)
            best = np.sqrt((sv[ks[c]:] ** 2).sum() / (sv ** 2).sum())
            A = dense[:, :, c].T
            err = np.linalg.norm(A - btf.channel_U(c) @ btf.channel_SxV(c).T) / np.linalg.norm(A)
            assert err <= 1.01 * best + 1e-7, (c, err, best)
    # the same numbers through a written file (half precision, as the Bonn files store them)
    p = tmp_path / "b.btf"
    write_btf(btf, p, scalar_size=2)
    back = read_btf(p)
    assert back.ppmm == pytest.approx(12.5)
    np.testing.assert_allclose(back.decode_image(5, 7), btf.decode_image(5, 7), rtol=0.02, atol=2e-3)


def test_more_components_reduce_the_error():
    s = small_sampling(1)
    src = bumpy_material(16, 16, s, s, seed=1)
    dense = _dense(src, 256, s.count ** 2)
    errs = []
    for k in (2, 6, 18):
        btf = build_compressed(src, 16, 16, s, s, k, colour_model=0, dtype=np.float32)
        dec = np.stack([btf.decode_abrdf(x, y) for y in range(16) for x in range(16)]).reshape(dense.shape)
        errs.append(np.linalg.norm(dec - dense) / np.linalg.norm(dense))
    assert errs[0] > errs[1] > errs[2]


def test_build_rejects_bad_sources_and_parameters():
    s = small_sampling(0)
    with pytest.raises(BTFValueError, match="returned shape"):
        build_compressed(lambda a, b: np.zeros((b - a, 3)), 4, 4, s, s, 2)
    with pytest.raises(BTFValueError, match="FMF stores RGB"):
        build_compressed(lambda a, b: np.zeros((b - a, 49, 3)), 4, 4, s, s, 2, layout="fmf", colour_model=11)
    with pytest.raises(BTFValueError, match="one k"):
        build_compressed(lambda a, b: np.zeros((b - a, 49, 3)), 4, 4, s, s, (2, 3, 4), layout="fmf", colour_model=0)
