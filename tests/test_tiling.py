"""Seamless output (``btf extrapolate --tileable``): the cuts, the tile's edges, the untouched interior,
the engine, the CLI and evaluation."""

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from btf_core.errors import BTFValueError
from btf_core.extrapolate import tiling as tl
from btf_core.extrapolate.engine import ExtrapolationParams, extrapolate, side_paths
from btf_core.files import read
from btf_core.prepare.pipeline import read_scanset


def smooth_field(h, w, d=3, seed=0):
    return ndimage.gaussian_filter(np.random.default_rng(seed).standard_normal((h, w, d)), (2, 2, 0))


def brute_cut(cost, lo, hi, up=None, down=None, closed=False):
    n, m = cost.shape
    best = None
    for start in range(lo, hi):
        for steps in itertools.product((-1, 0, 1), repeat=n - 1):
            path = np.cumsum([start, *steps])
            if path.min() < lo or path.max() >= hi or (closed and abs(path[0] - path[-1]) > 1):
                continue
            c = cost[np.arange(n), path].sum()
            for i, d in enumerate(steps):
                if d == 1 and up is not None:
                    c += up[i, path[i]]
                elif d == -1 and down is not None:
                    c += down[i, path[i]]
            if best is None or c < best[0] - 1e-12:
                best = (c, path)
    return best


def path_cost(cost, path, up, down):
    c = cost[np.arange(len(path)), path].sum()
    for i, d in enumerate(np.diff(path)):
        c += up[i, path[i]] if d == 1 else down[i, path[i]] if d == -1 else 0.0
    return c


@pytest.mark.parametrize("moves", [False, True])
def test_cut_is_the_cheapest_connected_path(moves):
    rng = np.random.default_rng(3)
    for _ in range(20):
        cost = rng.random((6, 5))
        up, down = (rng.random((5, 5)), rng.random((5, 5))) if moves else (np.zeros((5, 5)),) * 2
        path = tl._cut(cost, 1, 5, up, down)
        assert np.all(np.abs(np.diff(path)) <= 1) and path.min() >= 1
        assert path_cost(cost, path, up, down) == pytest.approx(brute_cut(cost, 1, 5, up, down)[0])


@pytest.mark.parametrize("moves", [False, True])
def test_periodic_cut_closes_on_itself_and_is_the_cheapest_that_does(moves):
    rng = np.random.default_rng(4)
    for _ in range(10):
        cost = rng.random((6, 5))
        up, down = (rng.random((5, 5)), rng.random((5, 5))) if moves else (np.zeros((5, 5)),) * 2
        path = tl._cut(cost, 1, 5, up, down, closed=True)
        assert abs(path[0] - path[-1]) <= 1 and np.all(np.abs(np.diff(path)) <= 1)
        assert path_cost(cost, path, up, down) == pytest.approx(brute_cut(cost, 1, 5, up, down, closed=True)[0])


def test_the_cut_runs_where_the_strips_agree():
    """Two strips that are the same texels on columns 3 and 4 only: the cut puts B's 3 beside A's 4,
    where the seam changes nothing, in every row (Kwatra's cost: zero there, positive elsewhere)."""
    rng = np.random.default_rng(5)
    A, B = rng.standard_normal((30, 8, 3)), rng.standard_normal((30, 8, 3))
    B[:, 3:5] = A[:, 3:5]
    step, up, down = tl._cost(A, B)
    assert np.all(step[:, 4] == 0) and np.all(np.delete(step[:, 1:], 3, axis=1) > 0)
    assert np.all(tl._cut(step, 1, 8, up, down) == 4)


def test_tile_keeps_the_interior_and_its_edges_continue_each_other():
    H, W, m = 60, 90, 12
    f = smooth_field(H, W)
    plan = tl.tile_plan(f, m)
    assert plan.shape == (H - m, W - m)
    src = plan.source
    flat = f.reshape(H * W, -1)
    tile = flat[src]
    # outside the bands, bit for bit the extrapolation's texel at the same place
    assert np.array_equal(tile[m:, m:], f[m:H - m, m:W - m])
    # the right edge continues into the left through neighbours in the extrapolation (rows below
    # the row band come straight from the column-joined image)
    ys = np.arange(m, H - m)
    assert np.all(src[ys, 0] == src[ys, -1] + 1)
    # the bottom edge into the top: the next row of the extrapolation, except where the two rows'
    # column cuts differ
    below = src[0] == src[-1] + W
    assert below.mean() > 0.9
    # what a repeat shows: the wrap-around steps are like any neighbours' (a smooth field's raw
    # edges are many times that)
    raw, joined = tl.wrap_ratio(f), tl.wrap_ratio(tile)
    assert raw["columns"] > 10 and raw["rows"] > 10
    assert joined["columns"] < 1.5 and joined["rows"] < 1.5
    # texels are chosen, never made: every tile texel is one of the extrapolation's
    assert src.min() >= 0 and src.max() < H * W
    assert tl.seam_ratio(f, np.arange(H * W).reshape(H, W), W)["ratio"] > 10  # the raw field's edges
    assert plan.cost["seam_step_ratio_x"] > 3  # and the plan says so: a smooth field's strips do not join
    # a texture (structure of a few texels, as a material's): every seam of the repeat, cuts and
    # wrap-around together, steps like the neighbours' inside; the raw edges twice those
    g = ndimage.gaussian_filter(np.random.default_rng(1).standard_normal((H, W, 3)), (0.5, 0.5, 0))
    plan = tl.tile_plan(g, m)
    assert tl.seam_ratio(g.reshape(H * W, -1)[plan.source], plan.source, W)["ratio"] < 1.2
    assert plan.cost["seam_step_ratio_x"] < 1.5 and plan.cost["seam_step_ratio_y"] < 1.5
    assert tl.seam_ratio(g, np.arange(H * W).reshape(H, W), W)["ratio"] > 1.4


def test_features_as_a_function_give_the_same_plan():
    f = smooth_field(40, 50)
    flat = f.reshape(-1, 3)
    a = tl.tile_plan(f, 8)
    b = tl.tile_plan(lambda idx: flat[idx], 8, width=50, height=40)
    assert np.array_equal(a.source, b.source)


def test_texel_features_measure_the_abrdf_difference(rbtf):
    t = np.array([0, 5, 17])
    feat = tl.texel_features(rbtf.factors, t)
    dec = [np.concatenate([np.asarray(f.U, np.float64) @ np.asarray(f.SxV[i], np.float64) for f in rbtf.factors])
           for i in t]
    for i, j in ((0, 1), (1, 2), (0, 2)):
        assert np.sum((feat[i] - feat[j]) ** 2) == pytest.approx(np.sum((dec[i] - dec[j]) ** 2), rel=1e-4)


def test_overlap_bounds():
    f = smooth_field(20, 30)
    with pytest.raises(BTFValueError, match="tile overlap 10 texels for a 30 x 20 target; expected"):
        tl.tile_plan(f, 10)
    with pytest.raises(BTFValueError, match="tile overlap 1 texels"):
        tl.tile_plan(f, 1)
    assert tl.default_overlap(160, 120) == 15 and tl.default_overlap(16, 16) == tl.MIN_OVERLAP
    with pytest.raises(BTFValueError, match="tile overlap -1"):
        ExtrapolationParams(tileable=True, tile_overlap_mm=-1.0).validate()


@pytest.fixture(scope="module")
def parts(capture):
    return read(capture / "sample.btf"), read_scanset(capture / "prepared")


@pytest.mark.parametrize("blend", [None, 2])
def test_engine_tile(parts, blend):
    btf, ss = parts
    plain = extrapolate(btf, ss, ExtrapolationParams(blend=blend))
    tile = extrapolate(btf, ss, ExtrapolationParams(blend=blend, tileable=True, tile_overlap_mm=1.6))
    H, W = plain.index_map.shape
    m = 16  # 1.6 mm at 0.1 mm
    rec = tile.record["tiling"]
    assert rec["overlap_texels"] == [m, m] and tile.index_map.shape == (H - m, W - m)
    assert tile.record["target"]["size_texels"] == [W - m, H - m] and rec["from_size_texels"] == [W, H]
    assert (tile.btf.width, tile.btf.height) == (W - m, H - m)
    assert np.array_equal(tile.index_map[m:, m:], plain.index_map[m:H - m, m:W - m])
    assert np.array_equal(tile.distance[m:, m:], plain.distance[m:H - m, m:W - m])
    if blend:
        a = np.asarray(tile.btf.factors[0].SxV).reshape(H - m, W - m, -1)
        b = np.asarray(plain.btf.factors[0].SxV).reshape(H, W, -1)
        assert np.array_equal(a[m:, m:], b[m:H - m, m:W - m])
    # the top view under the scanner-like lights: seams at the wrap-around no larger than inside
    lights = tile.record["matching_lights"]["lights"]
    view = tile.record["matching_lights"]["view"]
    for name, res in (("plain", plain), ("tile", tile)):
        img = np.stack([np.asarray(res.btf.decode_image(li, view), np.float64) for li in lights], -1)
        r = tl.wrap_ratio(img.reshape(*img.shape[:2], -1))
        if name == "tile":  # every seam of the repeat, the cuts included, like any neighbours' step
            source = _source_of(res, plain, btf)
            seams = tl.seam_ratio(img, source, W)
            assert seams["ratio"] < 1.2
            # what the record says is this measurement of the output itself, not the cut's own estimate
            assert np.array_equal(res.tile_source, source)
            for key in ("columns", "rows", "ratio", "bent_ratio"):
                assert res.record["tiling"]["seams"][key] == pytest.approx(seams[key], rel=1e-6, nan_ok=True)
            assert res.record["tiling"]["seams"]["pairs"] == seams["pairs"] > 0
        for axis in ("columns", "rows"):
            if name == "tile":  # a step like those between neighbours inside (one pair: a sample of them)
                assert r[axis] <= 1.2 * r[axis + "_max"] and r[axis] < 2.0, r
            else:  # the untreated edges do show: a step larger than any inside
                assert r[axis] > 1.2 * r[axis + "_max"], r


def _source_of(tile, plain, sample):
    """Where each tile texel sits in the plain extrapolation (the engine's plan, planned again in the
    feature space it kept)."""
    H, W = plain.index_map.shape
    rec = tile.record
    space = rec["tiling"]["features"]["chosen"]
    matching = (rec["matching_lights"]["lights"], rec["matching_lights"]["view"])
    copies = plain.btf.index_map is not None  # the sample's texels through the index map, or the blend's own
    feat = tl.feature_function(sample if copies else plain.btf, plain.index_map.reshape(-1) if copies else None,
                               space, matching)
    plan = tl.tile_plan(feat, tl.requested_overlap(rec["tiling"]), width=W, height=H, seed=0)
    assert np.array_equal(plain.index_map.reshape(-1)[plan.source], tile.index_map)  # the engine used this plan
    return plan.source


def test_the_tile_kept_is_the_one_whose_repeat_shows_less(parts):
    """Both feature spaces are tried; the record says what each one's repeat showed, and the kept one
    showed no more than the other (its figure is the reported seams' own)."""
    btf, ss = parts
    res = extrapolate(btf, ss, ExtrapolationParams(tileable=True))
    f = res.record["tiling"]["features"]
    assert set(f["tried"]) == set(tl.FEATURE_SPACES) and f["chosen"] in tl.FEATURE_SPACES
    figures = {k: v["seam_figure"] for k, v in f["tried"].items()}
    assert figures[f["chosen"]] == min(figures.values())
    seams = res.record["tiling"]["seams"]
    assert tl.seam_figure(seams) == pytest.approx(figures[f["chosen"]], rel=1e-5)
    assert seams["columns"] == pytest.approx(f["tried"][f["chosen"]]["columns"], rel=1e-5)
    assert res.record["tiling"]["overlap_texels"] == f["tried"][f["chosen"]]["overlap_texels"]


def test_seam_figure_weighs_seam_and_bent_pairs():
    assert tl.seam_figure({"pairs": 3, "ratio": 2.0, "bent_pairs": 1, "bent_ratio": 6.0}) == pytest.approx(3.0)
    assert tl.seam_figure({"pairs": 4, "ratio": 0.5, "bent_pairs": 0, "bent_ratio": float("nan")}) == 0.5
    with pytest.raises(BTFValueError, match="feature space 'cubic'"):
        tl.appearance_features(None, np.arange(3), "cubic")
    with pytest.raises(BTFValueError, match="matching lights"):
        tl.appearance_features(None, np.arange(3), "sqrt")


def test_cli_and_evaluate(capture, tmp_path):
    out = tmp_path / "tile.btf"
    # 3 mm (30 texels) leaves the cut room on this small capture: at 2 mm its rows' seams sit at the
    # warning's threshold (1.55 neighbour steps on one machine, under 1.5 on another)
    cmd = [sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
           "--scans", str(capture / "prepared"), "--tileable", "--tile-overlap", "3", "-o", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads(side_paths(out)["record"].read_text())
    assert rec["params"]["tileable"] and rec["tiling"]["overlap_texels"] == [30, 30]
    assert "tileable: " in r.stdout and "warning" not in r.stderr
    seams = rec["tiling"]["seams"]
    assert seams["columns"] < 1.5 > seams["rows"]
    assert f"{seams['columns']:.2f} (columns) and {seams['rows']:.2f} (rows)" in r.stdout
    full = read(out)
    assert [full.width, full.height] == rec["tiling"]["size_texels"]
    r = subprocess.run([sys.executable, "-m", "btf_core", "evaluate", str(out), "--truth", str(capture),
                        "--texels", "64", "--json", str(tmp_path / "e.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "e.json").read_text())
    assert rep["tiling_interior"] == {"x0": 30, "y0": 30, "x1": full.width, "y1": full.height}
    assert "a tile: the interior" in r.stdout
    # a band of 2 texels leaves a cut no room: the seams are said, with what may help
    r = subprocess.run([*cmd[:-4], "--tile-overlap", "0.2", "-o", str(tmp_path / "thin.btf")], capture_output=True,
                       text=True)
    assert r.returncode == 0 and "warning: a repeat of this tile will show its seams" in r.stderr, r.stderr
    assert "--tile-overlap may help" in r.stderr and "tileable: " in r.stdout
    rec = json.loads(side_paths(tmp_path / "thin.btf")["record"].read_text())["tiling"]["seams"]
    assert max(rec["columns"], rec["rows"]) > 1.5
    r = subprocess.run([*cmd[:-4], "--tile-overlap", "9", "-o", str(tmp_path / "big.btf")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "tile overlap 90 texels" in r.stderr and not (tmp_path / "big.btf").exists()


def test_a_sharpened_tile_reports_the_seams_of_its_sharpened_texels(parts):
    btf, ss = parts
    kw = dict(blend=2, tileable=True, tile_overlap_mm=1.6)
    soft = extrapolate(btf, ss, ExtrapolationParams(**kw))
    sharp = extrapolate(btf, ss, ExtrapolationParams(**kw, blend_sharpen=1.5))
    assert np.array_equal(soft.tile_source, sharp.tile_source)
    lights, view = sharp.record["matching_lights"]["lights"], sharp.record["matching_lights"]["view"]
    W = sharp.record["tiling"]["from_size_texels"][0]
    for res in (soft, sharp):
        img = np.concatenate([np.asarray(res.btf.decode_image(li, view), np.float64) for li in lights], -1)
        assert res.record["tiling"]["seams"]["ratio"] == pytest.approx(tl.seam_ratio(img, res.tile_source, W)["ratio"])
    assert sharp.record["tiling"]["seams"]["ratio"] != soft.record["tiling"]["seams"]["ratio"]


def test_auto_keeps_tileable(parts):
    from btf_core.extrapolate.autoparams import auto_extrapolate
    btf, ss = parts
    res = auto_extrapolate(btf, ss, ExtrapolationParams(tileable=True, tile_overlap_mm=1.2))
    H, W = ss.shape
    assert res.record["tiling"]["overlap_texels"] == [12, 12] and res.index_map.shape == (H - 12, W - 12)
    assert res.record["auto"]["params"]["tileable"] is True


def test_a_searched_overlap_joins_a_periodic_texture_in_phase():
    """A weave-like texture of period 10: the overlap searched makes the tile whole periods, so the
    tile is the texture itself and a repeat continues it exactly; the overlap given (12) cannot."""
    H, W = 64, 96
    block = ndimage.gaussian_filter(np.random.default_rng(7).standard_normal((10, 10, 3)), (1.5, 1.5, 0),
                                    mode="wrap")
    f = np.tile(block, (7, 10, 1))[:H, :W]
    plan = tl.tile_plan(f, (5, 20))
    mx, my = plan.overlap
    assert (W - mx) % 10 == 0 and (H - my) % 10 == 0 and mx <= 20 and my <= 20
    Ht, Wt = plan.shape
    tile = f.reshape(H * W, -1)[plan.source].reshape(Ht, Wt, -1)
    assert np.array_equal(tile, f[:Ht, :Wt])  # in phase: a repeat of it continues the weave exactly
    fixed = tl.tile_plan(f, 12)  # 84 x 52: no whole number of periods, so some seam must break the weave
    h2, w2 = fixed.shape
    assert not np.array_equal(f.reshape(H * W, -1)[fixed.source].reshape(h2, w2, -1), f[:h2, :w2])
    rec = plan.to_json()
    assert rec["overlap_texels"] == [mx, my] and tl.requested_overlap(rec) == (5, 20)
    assert tl.requested_overlap(fixed.to_json()) == 12
    assert plan.warp is None and rec["warp"] == {}  # joined straight: nothing to bend


def rings(H, W, drift, seed=3):
    """A wood-like field: bands along x whose height drifts by ``drift`` texels across the width (so
    the right edge meets the left that much lower), with texel noise."""
    rng = np.random.default_rng(seed)
    profile = ndimage.gaussian_filter1d(rng.standard_normal(4 * H), 2.0) * 4
    y = np.arange(H)[:, None] + drift * np.arange(W)[None, :] / W
    f = np.interp(y, np.arange(4 * H) - H, profile)[..., None] * np.array([1.0, 0.7, 0.4])
    return f + 0.1 * rng.standard_normal((H, W, 3))


@pytest.mark.parametrize("axis", ["columns", "rows"])
def test_a_bent_seam_joins_rings_that_meet_out_of_phase(axis, monkeypatch):
    """Rings across the column seam (the rows' seam: the same field transposed) that meet the opposite
    edge 5 texels off: no cut joins them; moving the band's texels along the seam does, and a repeat's
    seams step like neighbours while the interior stays the extrapolation's own. (A whole number of
    texels: what is left of a fraction is a seam no choice of texels removes.)"""
    m = 24  # a bend of at most a quarter of the overlap: 5 texels
    f = rings(96, 128, drift=5.0 * 128 / (128 - m))  # the edges of the tile meet 5 texels off
    if axis == "rows":
        f = np.ascontiguousarray(f.transpose(1, 0, 2))
    H, W = f.shape[:2]
    flat = f.reshape(H * W, -1)
    plan = tl.tile_plan(f, m)
    assert set(plan.warp) == {axis} and plan.warp[axis]["max_shift_texels"] == 5
    assert plan.to_json()["warp"] == plan.warp
    src = plan.source
    tile = flat[src]
    assert np.array_equal(tile[m:, m:], f[m:H - m, m:W - m])  # outside the bands, untouched
    assert src.min() >= 0 and src.max() < H * W  # texels moved, never made
    bent = tl.seam_ratio(tile, src, W)
    monkeypatch.setattr(tl, "WARP_GAIN", 0.0)  # the straight join, for comparison
    straight_plan = tl.tile_plan(f, m)
    assert straight_plan.warp is None
    straight = tl.seam_ratio(flat[straight_plan.source], straight_plan.source, W)

    def this_seam(plan):  # outside the other axis's band, whose cut crosses the rings where it moves
        away = (slice(m, None), slice(None)) if axis == "columns" else (slice(None), slice(m, None))
        return tl.seam_ratio(flat[plan.source][away], plan.source[away], W)[axis]
    assert this_seam(straight_plan) > 10 and this_seam(plan) < 1.5, (this_seam(straight_plan), this_seam(plan))
    assert straight[axis] > 3 * bent[axis], (straight, bent)
    assert bent["bent_pairs"] > 0 and np.isfinite(bent["bent_ratio"]) and straight["bent_pairs"] == 0
    key = "seam_step_ratio_x" if axis == "columns" else "seam_step_ratio_y"
    assert plan.cost[key] < 0.5 * straight_plan.cost[key]


def test_a_warp_that_moves_nothing_costs_what_a_straight_join_does():
    A, B = smooth_field(20, 7, seed=4), smooth_field(20, 7, seed=5)
    i = np.broadcast_to(np.arange(20)[:, None], (20, 7))
    for straight, warped in zip(tl._cost(A, B), tl._warped_cost(A, B, i, i, lambda k: np.clip(k, 0, 19))):
        assert np.allclose(straight, warped)
