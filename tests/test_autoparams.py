"""Automatic parameters: the held-out retrieval never returns the query's own texel or its
neighbourhood, its score is the ABRDF error of what it retrieved, the paper's set is in the grid
and never beats the chosen one, and ``--auto`` reports, streams, cancels and falls back."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from btf_core.errors import BTFCancelled, BTFValueError
from btf_core.extrapolate import descriptors as desc
from btf_core.extrapolate.autoparams import auto_extrapolate, choose_parameters
from btf_core.extrapolate.calibrate import calibrate
from btf_core.extrapolate.engine import ExtrapolationParams, write_extrapolation
from btf_core.extrapolate.locate import locate_sample
from btf_core.extrapolate.matching import btf_images, matching_lights
from btf_core.files import read
from btf_core.prepare.pipeline import ScanSet, read_scanset


@pytest.fixture(scope="module")
def parts(capture):
    btf, ss = read(capture / "sample.btf"), read_scanset(capture / "prepared")
    match = matching_lights(btf, ss.lamp_azimuths_deg)
    B = btf_images(btf, match)
    loc = locate_sample(B, ss)
    cal = calibrate(B, ss, loc, match.directions, desc.light_vectors(ss.lamp_azimuths_deg, ss.lamp_angle_deg))
    return btf, ss, loc, cal


@pytest.mark.parametrize("exclusion,blend", [(0, None), (3, None), (5, 3)])
def test_held_out_never_returns_the_query_or_its_neighbourhood(parts, exclusion, blend):
    btf, ss, loc, cal = parts
    res = choose_parameters(btf, ss, loc, cal, n_queries=200, exclusion=exclusion, blend=blend, rows=64)
    t = res.truth_texels
    ti, tj = t % btf.width, t // btf.width
    assert len(res.retrieved) == 2 * 3 * 10  # descriptors x R x ratios
    for key, got in res.retrieved.items():
        assert got.shape == (t.size, blend or 1)
        gi, gj = got % btf.width, got // btf.width
        cheb = np.maximum(np.abs(gi - ti[:, None]), np.abs(gj - tj[:, None]))
        assert cheb.min() > exclusion, (key, cheb.min())
    # the queries' true texels come from the location: they lie inside the sample, spread over it
    assert t.min() >= 0 and t.max() < btf.n_texels and np.unique(t).size > 150


def test_the_score_is_the_abrdf_error_of_what_was_retrieved(parts):
    btf, ss, loc, cal = parts
    from btf_core.evaluate import decode_rows
    res = choose_parameters(btf, ss, loc, cal, n_queries=64, rows=btf.n_rows, radii=(1,), kinds=("difference",),
                            ratios=(0.1,))
    got = res.retrieved[("difference", 1, 0.1)][:, 0]
    a, b = decode_rows(btf, got), decode_rows(btf, res.truth_texels)
    lg = np.sqrt(np.mean((np.log(np.maximum(a, 0) + 0.01) - np.log(np.maximum(b, 0) + 0.01)) ** 2))
    assert res.score == pytest.approx(lg, rel=1e-5)
    assert res.linear == pytest.approx(np.sqrt(np.mean((a - b) ** 2)), rel=1e-5)
    assert (res.params.R, res.params.ws, res.params.wc, res.params.descriptor) == (1, 1.0, 10.0, "difference")


def test_the_chosen_set_is_the_best_of_a_grid_that_holds_the_papers(parts):
    btf, ss, loc, cal = parts
    base = ExtrapolationParams(theta_deg=25.0, search="kdtree")
    res = choose_parameters(btf, ss, loc, cal, base, n_queries=200, rows=64)
    paper = res.record["paper_defaults_held_out_log_rmse"]
    assert paper is not None and res.score <= paper + 1e-12
    assert res.score == pytest.approx(min(r["log_rmse"] for r in res.table))
    p = res.params
    assert p.theta_deg == 25.0 and p.search == "kdtree"  # the base's other fields are kept
    assert p.R in (0, 1, 2) and p.descriptor in desc.KINDS and (p.ws > 0 or p.wc > 0)
    json.dumps(res.record)


def test_blend_bandwidth_is_chosen(parts):
    btf, ss, loc, cal = parts
    res = choose_parameters(btf, ss, loc, cal, n_queries=100, rows=64, blend=4, radii=(0, 1))
    assert res.params.blend == 4 and res.params.blend_bandwidth in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4)
    scores = res.record["bandwidth_scores"]
    assert res.record["held_out_log_rmse"] == pytest.approx(min(v[0] for v in scores.values()), abs=1e-5)


def test_auto_extrapolate_reports_streams_and_cancels(parts, tmp_path):
    btf, ss, _, _ = parts
    seen = []
    res = auto_extrapolate(btf, ss, progress=lambda d, t: seen.append((d, t)), n_queries=128)
    assert seen[-1][0] == seen[-1][1] and all(a[0] <= b[0] for a, b in zip(seen, seen[1:]))
    a = res.record["auto"]
    assert not a["fallback"] and a["location"]["found"]
    assert set(a["chosen"]) == {"ws", "wc", "R", "descriptor", "appearance_weight"}
    assert np.isfinite(a["held_out_log_rmse"])
    assert res.record["params"]["R"] == a["chosen"]["R"] and "calibration" in res.record
    assert set(a["timing_s"]) == {"locate_s", "calibrate_s", "choose_s", "extrapolate_s"}
    calls = []
    auto_extrapolate(btf, ss, cancel=lambda: calls.append(1) and False, n_queries=128)
    total = len(calls)  # cancel is asked in every step: stop in the locating, the choosing, the engine
    for n in (1, total // 2, total - 1):
        calls.clear()
        with pytest.raises(BTFCancelled):
            auto_extrapolate(btf, ss, cancel=lambda: calls.append(1) or len(calls) > n, n_queries=128)
    paths = write_extrapolation(res, tmp_path / "full.btf")
    assert json.loads(paths["record"].read_text())["auto"]["chosen"] == a["chosen"]


def test_falls_back_to_the_paper_where_the_sample_is_not_found(parts):
    btf, ss, loc, cal = parts
    top = int(loc.origin[1]) - 2
    strip = ScanSet([im[:top] for im in ss.images], ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm, ss.record)
    given = ExtrapolationParams(R=0, wc=5.0)
    res = auto_extrapolate(btf, strip, given)
    a = res.record["auto"]
    assert a["fallback"] and not a["location"]["found"] and "calibration" not in res.record
    assert res.record["params"]["R"] == 0 and res.record["params"]["wc"] == 5.0
    with pytest.raises(BTFValueError, match="not found"):
        choose_parameters(btf, strip, a and locate_sample(btf_images(btf, matching_lights(btf, strip.lamp_azimuths_deg)),
                                                          strip), None)


def test_cli_auto(capture, tmp_path):
    out = tmp_path / "full.btf"
    r = subprocess.run([sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
                        "--scans", str(capture / "prepared"), "--auto", "--blend", "2", "-o", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads(out.with_suffix(".json").read_text())
    c = rec["auto"]["chosen"]
    assert f"auto: chosen ws = {c['ws']:g}, wc = {c['wc']:g}, R = {c['R']}, descriptor {c['descriptor']}" in r.stdout
    assert f"held-out score (log RMSE) {rec['auto']['held_out_log_rmse']:.4f}" in r.stdout
    assert c["blend"] == 2 and rec["blend"]["K"] == 2 and read(out).index_map is None


def test_the_appearance_weight_is_chosen_by_error_among_those_that_keep_the_contrast(parts):
    btf, ss, loc, cal = parts
    plain = choose_parameters(btf, ss, loc, cal, n_queries=200, rows=64, appearance_weights=(0.0,))
    res = choose_parameters(btf, ss, loc, cal, n_queries=200, rows=64)
    a = res.record["appearance"]
    scores = {float(k): v for k, v in a["scores_by_weight"].items()}
    assert set(scores) == {0.0, 0.25, 0.5, 0.75, 0.9}
    # weight 0 is the paper's search on the same queries: the two folds hold every held-out query
    assert scores[0.0]["log_rmse"] == pytest.approx(plain.score, abs=1e-4)
    c0 = scores[0.0]["copy_contrast"]
    eligible = [w for w, v in scores.items() if v["copy_contrast"] >= c0]
    assert a["weight"] == min(eligible, key=lambda w: (scores[w]["log_rmse"], w))
    assert res.params.appearance_weight == a["weight"]
    assert res.score == pytest.approx(scores[a["weight"]]["log_rmse"], abs=1e-5)
    assert (res.appearance is None) == (a["weight"] == 0)
    assert "appearance" not in plain.record and plain.params.appearance_weight is None


def test_a_given_appearance_weight_is_learned_and_searched(parts):
    btf, ss, _, _ = parts
    res = auto_extrapolate(btf, ss, ExtrapolationParams(appearance_weight=0.5), n_queries=128)
    a = res.record["auto"]["appearance"]
    assert a["weight"] == 0.5 and a["chosen_by"] == "given" and set(a["scores_by_weight"]) == {"0", "0.5"}
    assert res.record["params"]["appearance_weight"] == 0.5 and res.record["appearance"]["weight"] == 0.5
    assert res.record["auto"]["held_out_log_rmse"] == pytest.approx(a["scores_by_weight"]["0.5"]["log_rmse"],
                                                                    abs=1e-5)
    assert a["training_pairs"] > 1000
    off = auto_extrapolate(btf, ss, ExtrapolationParams(appearance_weight=0.0), n_queries=128)
    assert "appearance" not in off.record and "appearance" not in off.record["auto"]
    assert not np.array_equal(res.index_map, off.index_map)


def test_the_engine_searches_the_joined_vectors(parts):
    """A model that predicts one texel's features for every scan texel, weighted far above the
    constraint vectors, makes every target texel copy that texel; at weight 0 nothing changes."""
    from btf_core.extrapolate import appearance as apm
    from btf_core.extrapolate.engine import extrapolate
    btf, ss, _, _ = parts
    p = ExtrapolationParams(R=0, search="exact")
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(btf.n_texels, 4)).astype(np.float32)
    star = btf.n_texels // 2 + btf.width // 2
    model = apm.AppearanceModel(0.5, 1e4, np.zeros(14, np.float32), np.zeros((14, 4), np.float32), feats[star],
                                feats)
    got = extrapolate(btf, ss, replace(p, appearance_weight=0.5), appearance=model)
    assert np.all(got.index_map == star) and got.record["appearance"]["weight"] == 0.5
    zero = apm.AppearanceModel(0.5, 0.0, model.x_mean, model.coef, model.y_mean, feats)
    plain = extrapolate(btf, ss, p)
    np.testing.assert_array_equal(extrapolate(btf, ss, replace(p, appearance_weight=0.5), appearance=zero).index_map,
                                  plain.index_map)
    with pytest.raises(BTFValueError, match="needs --auto"):
        extrapolate(btf, ss, replace(p, appearance_weight=0.5))
    with pytest.raises(BTFValueError, match="0 <= ALPHA <= 0.95"):
        extrapolate(btf, ss, replace(p, appearance_weight=1.0))


def test_cli_appearance_weight_without_auto_is_refused(capture, tmp_path):
    out = tmp_path / "full.btf"
    r = subprocess.run([sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
                        "--scans", str(capture / "prepared"), "--appearance-weight", "0.5", "-o", str(out)],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "needs --auto" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


def test_the_overlap_contrast_is_one_for_the_truth_and_zero_for_one_texel(parts):
    from btf_core.extrapolate.autoparams import _block, _copy_contrast
    btf = parts[0]
    jj, ii = np.mgrid[5:21, 7:23]
    truth = jj * btf.width + ii  # a 16 x 16 block of the sample
    assert _copy_contrast(btf, truth, truth) == pytest.approx(1.0)
    assert _copy_contrast(btf, np.full_like(truth, truth[3, 3]), truth) == pytest.approx(0.0, abs=1e-9)
    assert 0.2 < _copy_contrast(btf, truth[::-1, ::-1], truth) < 5  # another arrangement, its own contrast
    # the blocks lie in one half of the sample's columns, as the folds' queries do
    h, w = 40, 30
    ti = np.tile(np.arange(w), h)
    grid = np.arange(h * w).reshape(h, w)
    for left in (True, False):
        b = _block(grid, ti, w // 2, left, 48)
        assert b is not None and b.shape[0] == b.shape[1] >= 8
        assert np.all((ti[b] < w // 2) == left)
