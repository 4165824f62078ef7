"""Ground-truth metrics: the oracle, baselines, invariances."""

import numpy as np
import pytest

from btf_core.evaluate import BTFTruth, Oracle, baseline_maps, decode_rows, evaluate, specular_mask
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset
from btf_core.synth.truth import load_truth

from conftest import random_btf


@pytest.fixture(scope="module")
def setup(capture):
    btf, ss, truth = read(capture / "sample.btf"), read_scanset(capture / "prepared"), load_truth(capture)
    u, v = truth.target_positions_mm(ss.record)
    return btf, ss, truth, u, v


def test_oracle_is_never_worse_than_any_method(setup):
    btf, ss, truth, u, v = setup
    H, W = u.shape
    methods = baseline_maps(btf, W, H)
    for name, p in (("paper", ExtrapolationParams()), ("colour only", ExtrapolationParams(ws=0, wc=1)),
                    ("surface only", ExtrapolationParams(ws=1, wc=0)), ("R0", ExtrapolationParams(R=0))):
        methods[name] = extrapolate(btf, ss, p).index_map.reshape(-1)
    r = evaluate(btf, methods, truth, u, v, n_texels=200)
    for name, m in r["methods"].items():
        assert m["rmse"] >= r["oracle"]["rmse"] and r["ratio_to_oracle"][name] >= 1.0, name
    # and per texel: no copied texel is nearer to the truth than the oracle's
    tex = r["texel_subset"][:20]
    tv = truth.values_mm(u.reshape(-1)[tex], v.reshape(-1)[tex], btf.lights.vectors, btf.views.vectors)
    tv = tv.reshape(len(tex), btf.n_rows, 3)
    every = decode_rows(btf, np.arange(btf.n_texels))
    for i in range(len(tex)):
        d = ((every - tv[i]) ** 2).sum(axis=(1, 2))
        assert d[r["oracle_index"][i]] == pytest.approx(d.min(), rel=1e-9)
    # the paper's method is much better than the baselines on leather
    assert r["methods"]["paper"]["rmse"] < 0.8 * r["methods"]["tiled"]["rmse"]


def test_tiling_against_its_own_tiled_truth_is_exact():
    btf = random_btf(width=6, height=5, ks=(3, 2, 2), level=1, colour_model=1, dtype=np.float32)
    W, H = 15, 11
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    u, v = (jj + 0.5) * btf.pitch_mm, (ii + 0.5) * btf.pitch_mm
    maps = baseline_maps(btf, W, H)
    r = evaluate(btf, maps, BTFTruth(btf), u, v, n_texels=None)
    assert r["methods"]["tiled"]["rmse"] < 1e-6 and r["oracle"]["rmse"] < 1e-6
    assert r["methods"]["random"]["rmse"] > 1e-3
    assert r["texels"] == W * H


def test_metrics_do_not_depend_on_texel_order(setup):
    btf, ss, truth, u, v = setup
    H, W = 12, 10  # a small target: every texel counts
    uu, vv = u[:H, :W], v[:H, :W]
    tiled = baseline_maps(btf, W, H)["tiled"]
    perm = np.random.default_rng(1).permutation(W * H)
    a = evaluate(btf, {"m": tiled}, truth, uu, vv, n_texels=None)
    b = evaluate(btf, {"m": tiled[perm]}, truth, uu.reshape(-1)[perm].reshape(H, W), vv.reshape(-1)[perm].reshape(H, W),
                 n_texels=None)
    for key in ("rmse", "log_rmse", "rmse_specular", "rmse_diffuse"):
        assert a["methods"]["m"][key] == pytest.approx(b["methods"]["m"][key], rel=1e-9)
    assert a["oracle"]["rmse"] == pytest.approx(b["oracle"]["rmse"], rel=1e-9)


def test_oracle_of_a_log_model_uses_the_factor_space():
    btf = random_btf(width=5, height=4, ks=(3, 2, 2), level=1, colour_model=11, dtype=np.float32)
    o = Oracle(btf)
    assert not o.exact and "factor" in o.space
    vals = decode_rows(btf, np.arange(btf.n_texels))
    assert (o.nearest(vals[[3, 7]]) == [3, 7]).all()


def test_specular_mask():
    btf = random_btf(level=2)
    m = specular_mask(btf).reshape(btf.n_views, btf.n_lights)
    L, V = btf.lights.vectors, btf.views.vectors
    top = int(np.argmax(V[:, 2]))
    assert m[top, int(np.argmax(L[:, 2]))]  # light and view at the normal: the mirror configuration
    assert not m[top, int(np.argmin(L[:, 2]))]


def test_cli(capture, tmp_path):
    import json
    import subprocess
    import sys
    out = tmp_path / "full.btf"
    base = [sys.executable, "-m", "btf_core"]
    r = subprocess.run([*base, "extrapolate", "--btf", str(capture / "sample.btf"), "--scans",
                        str(capture / "prepared"), "-R", "0", "-o", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    js = tmp_path / "eval.json"
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "64", "--json", str(js),
                        "--render", "96x96"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads(js.read_text())
    assert rec["texels"] == 64
    assert set(rec["methods"]) == {"extrapolated", "tiled", "random", "colour only", "surface only"}
    assert rec["ratio_to_oracle"]["extrapolated"] < rec["ratio_to_oracle"]["tiled"]
    assert "oracle" in r.stdout and "extrapolated" in r.stdout
    ren = rec["rendering"]
    assert ren["extrapolated"]["ssim"] > ren["tiled"]["ssim"] and ren["extrapolated"]["psnr_db"] > 10
    # the record beside the BTF is what locates its texels; without it, --scans is needed
    out.with_suffix(".json").unlink()
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "8"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--scans" in r.stderr
    r = subprocess.run([*base, "evaluate", str(out), "--truth", str(capture), "--texels", "8", "--scans",
                        str(capture / "prepared")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
