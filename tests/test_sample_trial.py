"""The registration tried on the sample's own images: a material whose shading fools it is not
accepted with a residual that hides the error (issue 20)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from btf_core.errors import BTFValueError
from btf_core.prepare import sample_trial
from btf_core.prepare.register import base
from btf_core.synth.generate import SynthOptions

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_registration import true_error  # noqa: E402

SMALL = ["--size", "160x160", "--sample-size", "48x48", "--sampling", "small2", "--k", "8", "--dpi", "300",
         "--supersample", "1", "--lamp-samples", "4"]


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_turned_points_land_where_numpy_turns_the_pixels(turns):
    a = np.arange(5 * 3).reshape(3, 5)  # 5 wide, 3 high: the sides swap on odd turns
    b = np.rot90(a, turns)
    ys, xs = np.mgrid[0:3, 0:5]
    tx, ty, _ = np.rint(sample_trial._turn(a.shape, turns) @ np.vstack([xs.ravel(), ys.ravel(), np.ones(15)]))
    assert np.array_equal(b[ty.astype(int), tx.astype(int)], a.ravel())


@pytest.mark.parametrize("turns", [{1: 1, 2: 2, 3: 3}, {1: 3, 2: 2, 3: 1}])
def test_the_lamps_part_is_one_displacement_and_the_rest_is_left_out(turns):
    D = np.array([0.1, -0.4])
    rng = np.random.default_rng(0)
    lamp = {k: (np.eye(2) - sample_trial._turn((2, 2), q)[:2, :2]) @ D for k, q in turns.items()}
    # a sample's own imprecision: offsets no single displacement explains
    noise = {k: rng.normal(0, 0.05, 2) for k in turns}
    d, misfit, parts = sample_trial.lamp_part(turns, {k: lamp[k] + noise[k] for k in turns})
    assert np.allclose(d, D, atol=0.06) and misfit < 0.08
    assert parts[2] == pytest.approx(2 * np.hypot(*D), abs=0.1)  # the half turn errs by twice D
    assert parts[1] == pytest.approx(np.sqrt(2) * np.hypot(*D), abs=0.1)
    # the same offset in every scan (a stripe's length left open) is mostly not the lamp's
    _, misfit, parts = sample_trial.lamp_part(turns, {k: np.array([0.5, 0.0]) for k in turns})
    assert max(parts.values()) < 0.5 and misfit > 0.2


def test_the_turns_linear_part_does_not_depend_on_the_image_size():
    for q in range(4):
        x, y, _ = sample_trial._turn((5, 7), q) @ np.array([[2.0, 3.0, 2.0], [1.0, 1.0, 2.0], [1, 1, 1]])
        A = np.array([[x[1] - x[0], x[2] - x[0]], [y[1] - y[0], y[2] - y[0]]])
        assert np.allclose(A, sample_trial._turn((2, 2), q)[:2, :2])


def test_only_a_fooled_trial_sets_floors_and_then_on_every_scan():
    scans = {"1": {"error_texels": 0.9, "lamp_part_texels": 0.7, "residual_texels": 0.3, "fooled": True},
             "2": {"error_texels": 0.5, "lamp_part_texels": 0.2, "residual_texels": 0.3, "fooled": False},
             "3": {"error_texels": None, "residual_texels": 0.3, "note": "found another quarter turn"}}
    # one displacement errs every scan: where it shows in one, it is a floor for all it was fitted on,
    # with a margin for a sample that shows the lamp's displacement weaker than the scans do
    m = sample_trial.FLOOR_MARGIN
    assert m > 1.0
    assert sample_trial.floors_px({"scans": scans, "lamp_fools": True}, 2.0) == {1: pytest.approx(1.4 * m),
                                                                                   2: pytest.approx(0.4 * m)}
    assert sample_trial.floors_px({"scans": scans, "lamp_fools": True}, 2.0, margin=1.0) == {
        1: pytest.approx(1.4), 2: pytest.approx(0.4)}
    assert sample_trial.floors_px({"scans": scans, "lamp_fools": False}, 2.0) == {}
    assert sample_trial.floors_px({"skipped": "a mirrored scan"}, 2.0) == {}


def capture(tmp_path, *extra):
    d = tmp_path / "capture"
    r = subprocess.run([PY, "-m", "btf_core", "synth", "leather", "-o", str(d), *SMALL, *extra],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return d


def prepare(d, out, *extra):
    return subprocess.run([PY, "-m", "btf_core", "prepare", str(d), "--btf", str(d / "sample.btf"), "-o",
                           str(d / out), *extra], capture_output=True, text=True)


def test_a_matte_leather_filling_the_scan_is_refused_with_the_samples_figure(tmp_path):
    """Its grooves' shadows move with the lamp as its texture would: the four scans fit together a
    texel off as well as in place (every residual of the scans alone read 0.07 texel where the
    truth was 0.7-1.0 off). The sample's own images, registered the same way, are that far off too."""
    d = capture(tmp_path, "--fill", "--gloss", "0")
    r = prepare(d, "p")
    assert r.returncode == 2, r.stdout
    assert "the sample's own images" in r.stderr and "lid or a printed carrier" in r.stderr, r.stderr
    assert not (d / "p").exists()
    # Accepted anyway, every residual bounds its scan's true error, the floor being the trial's.
    r = prepare(d, "q", "--max-residual", "1e6")
    assert r.returncode == 0, r.stderr
    rec = json.loads((d / "q" / "scanset.json").read_text())
    truth = json.loads((d / "truth.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    trial = rec["quality"]["sample_trial"]
    assert trial["run"] is True and trial["px_per_texel"] == pytest.approx(texel)  # at the scans' resolution
    worst = []
    for k in (1, 2, 3):
        reg, t = rec["registration"][k], trial["scans"][str(k)]
        err = true_error(truth, rec, k)[1]
        worst.append(err / texel)
        assert trial["lamp_fools"] and t["lamp_part_texels"] > 0.3
        assert reg["residual_px"] >= 0.5 * err
        assert reg["details"]["sample_trial_floor_px"] == pytest.approx(
            sample_trial.FLOOR_MARGIN * t["lamp_part_texels"] * texel)
    # the displacement in the scanner's frame: along the lamp (towards the top of the image, y up)
    dx, dy = trial["displacement_texels"]
    assert abs(dy) > 0.3 and abs(dx) < 0.5 * abs(dy)
    assert max(worst) > 0.5  # what the trial is there for: the scans alone would not show it


def test_with_a_lid_the_outline_anchors_the_scans_and_no_trial_runs(tmp_path):
    d = capture(tmp_path, "--gloss", "0")
    r = prepare(d, "p")
    assert r.returncode == 0, r.stderr
    rec = json.loads((d / "p" / "scanset.json").read_text())
    truth = json.loads((d / "truth.json").read_text())
    assert rec["quality"]["sample_trial"] == {"run": False, "why_not": "the lid around the sample anchors the fit"}
    texel = rec["quality"]["source_px_per_texel"]
    for k in (1, 2, 3):
        assert "sample_trial_floor_px" not in rec["registration"][k]["details"]
        assert true_error(truth, rec, k)[1] / texel <= 0.25


def test_a_woven_cloth_filling_the_scan_is_not_made_to_look_worse_than_it_is(tmp_path):
    """The trial finds no bias the cloth's own residual does not already cover: its figures stay."""
    d = tmp_path / "cloth"
    r = subprocess.run([PY, "-m", "btf_core", "synth", "cloth", "-o", str(d), *SMALL, "--fill"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = prepare(d, "p")
    assert r.returncode == 0, r.stderr
    rec = json.loads((d / "p" / "scanset.json").read_text())
    truth = json.loads((d / "truth.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    assert rec["quality"]["sample_trial"]["run"] is True
    for k in (1, 2, 3):
        assert true_error(truth, rec, k)[1] / texel <= 0.25
        assert rec["registration"][k]["residual_px"] / texel < 0.5


def test_gloss_scales_the_families_specular_weight(tmp_path):
    from btf_core.synth import materials as mat
    from btf_core.synth.generate import _material_overrides
    assert _material_overrides("wood", SynthOptions(gloss=0.0))["ks"] == 0.0
    assert _material_overrides("wood", SynthOptions(gloss=0.5))["ks"] == 0.5 * mat.family_defaults("wood")["ks"]
    assert "ks" not in _material_overrides("wood", SynthOptions())
    # a ks given with the material's own parameters is kept
    assert _material_overrides("wood", SynthOptions(gloss=0.0, material_overrides={"ks": 0.3}))["ks"] == 0.3


@pytest.mark.parametrize("gloss", [-0.1, float("nan"), 5.0])
def test_a_bad_gloss_is_refused_with_its_range(gloss):
    with pytest.raises(BTFValueError, match="gloss"):
        SynthOptions(gloss=gloss).validate()


@pytest.mark.parametrize("told", [False, True])
def test_a_lamp_steeper_than_assumed_or_a_trial_that_fails_at_first_hides_no_error(tmp_path, told):
    """A matte leather with relief filling the scan under a lamp 45 degrees from the normal was
    accepted 1.03-1.43 texels off. Taken for the default 30 degrees, the sample's images showed the
    lamp's part at 0.46-0.65 texel; told 45, the trial's registration did not converge at the scans'
    1.18 pixels a texel and set no floor, and the residuals read 0.26-0.31. With a margin on the
    part and the trial run again at more pixels a texel, each residual bounds its error, and none
    is within the default limit."""
    d = tmp_path / "capture"
    r = subprocess.run([PY, "-m", "btf_core", "synth", "leather", "-o", str(d), "--size", "256x256", "--sample-size",
                        "64x64", "--sampling", "small2", "--k", "8", "--dpi", "300", "--supersample", "1",
                        "--lamp-samples", "4", "--relief", "40", "--fill", "--gloss", "0", "--lamp-angle", "45"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = prepare(d, "q", "--max-residual", "1e6", *(["--lamp-angle", "45"] if told else []))
    assert r.returncode == 0, r.stderr
    rec = json.loads((d / "q" / "scanset.json").read_text())
    truth = json.loads((d / "truth.json").read_text())
    texel = rec["quality"]["source_px_per_texel"]
    trial = rec["quality"]["sample_trial"]
    assert trial["run"] is True and "scans" in trial and trial["lamp_fools"], trial
    if "failed_first" in trial:
        assert trial["px_per_texel"] > texel
    residuals = []
    for k in (1, 2, 3):
        reg = rec["registration"][k]
        err = true_error(truth, rec, k)[1]
        assert reg["residual_px"] >= 0.5 * err, (k, reg["residual_px"] / texel, err / texel)
        residuals.append(reg["residual_px"])
    assert max(residuals) > base.residual_limit_px(texel)  # over the default limit: refused
