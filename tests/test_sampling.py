"""The Bonn Dome I sampling and the small test samplings."""

import io

import numpy as np
import pytest

from btf_core import BTFValueError
from btf_core.sampling import cartesian_to_spherical, dome1, ring_sampling, sampling_by_name, small_sampling
from btf_core.util import Progress


def test_dome1_rings_counts_and_offsets():
    s = dome1()
    assert s.count == 151
    deg_t, deg_p = np.degrees(s.theta), np.degrees(s.phi)
    rings, counts = np.unique(np.round(deg_t, 6), return_counts=True)
    np.testing.assert_allclose(rings, [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75])
    assert counts.tolist() == [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]
    assert np.all(deg_p > -180) and np.all(deg_p <= 180)
    # ring 1 (11 deg) starts at the 15 deg offset; ring 6 (52.5 deg) at 7.5 deg
    assert deg_p[1] == pytest.approx(15.0) and deg_p[61] == pytest.approx(7.5)
    # Tempest's regression directions: light 48 = (45, 100), view 56 = (45, 260 = -100)
    assert (deg_t[48], deg_p[48]) == pytest.approx((45.0, 100.0))
    assert (deg_t[56], deg_p[56]) == pytest.approx((45.0, -100.0))


def test_vectors_round_trip_and_nearest():
    s = dome1()
    t, p = cartesian_to_spherical(s.vectors)
    np.testing.assert_allclose(t, s.theta, atol=1e-12)
    np.testing.assert_allclose(np.cos(p[1:]), np.cos(s.phi[1:]), atol=1e-12)
    assert s.nearest(s.vectors[[5, 77, 150]] * 3.0).tolist() == [5, 77, 150]


def test_small_samplings_span_the_same_cone():
    for level, n in ((0, 7), (1, 19), (2, 43)):
        s = small_sampling(level)
        assert s.count == n and np.degrees(s.theta.max()) <= 75.0 + 1e-9
    assert sampling_by_name("small1").count == 19
    with pytest.raises(BTFValueError, match="unknown sampling"):
        sampling_by_name("dome2")
    with pytest.raises(BTFValueError, match="theta < 90"):
        ring_sampling([95.0], [3])


def test_progress_bar_appears_only_after_the_delay():
    out = io.StringIO()
    bar = Progress("work", delay=0.0, force=True, stream=out)
    bar(1, 4)
    bar(4, 4)
    bar.close()
    assert "work" in out.getvalue() and "4/4" in out.getvalue()
    quiet = io.StringIO()
    bar = Progress("work", delay=60.0, force=True, stream=quiet)
    bar(1, 4)
    bar.close()
    assert quiet.getvalue() == ""


def test_progress_off_a_terminal_prints_lines_and_the_end_once(monkeypatch):
    from btf_core import util
    out = io.StringIO()  # not a terminal: lines, not a bar
    bar = Progress("work", delay=0.0, stream=out)
    for done in range(0, 101):
        bar(done, 100)
    bar(100, 100)
    bar.close()
    lines = out.getvalue().splitlines()
    assert [l.split(":")[1].split("%")[0].strip() for l in lines[:-1]] == ["25", "50", "75"]
    assert lines[-1].startswith("work: done (100) in ") and len(lines) == 4
    monkeypatch.setattr(util, "VERBOSITY", 2)
    out = io.StringIO()
    bar = Progress("work", delay=0.0, stream=out)
    for done in range(0, 101):
        bar(done, 100)
    assert len(out.getvalue().splitlines()) == 10  # each tenth, then done
    monkeypatch.setattr(util, "VERBOSITY", 0)
    out = io.StringIO()
    bar = Progress("work", delay=0.0, force=True, stream=out)
    bar(100, 100)
    assert out.getvalue() == ""


def test_progress_bar_rate_counts_from_where_it_appears():
    out = io.StringIO()
    bar = Progress("work", delay=0.0, force=True, stream=out)
    bar(9_000_000, 10_000_000)  # work done before the bar shows (the fit's sheen trials) is no rate
    assert bar._bar.format_dict["initial"] == 9_000_000
    assert "?it/s" in out.getvalue() or " 0.00it/s" in out.getvalue()
    bar.close()
