"""Automatic parameters: the held-out retrieval never returns the query's own texel or its
neighbourhood, its score is the ABRDF error of what it retrieved, the paper's set is in the grid
and never beats the chosen one, and ``--auto`` reports, streams, cancels and falls back."""

import json
import subprocess
import sys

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
    assert set(a["chosen"]) == {"ws", "wc", "R", "descriptor"} and np.isfinite(a["held_out_log_rmse"])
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
