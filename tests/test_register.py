"""Registration of scans 1-3 onto scan 0, measured against the synthetic scanner's known transforms.

Every scan is a small sample (20 mm at 150 dpi, anti-aliased with supersampling 2: without it
the sample's outline is point-sampled and the gradient path loses a factor of 3-5 in precision).
The truth for a reference pixel is the material point it shows (scan 0's transform, with its warp
when there is one) carried into scan k by scan k's transform (and warp). Errors are RMS over a
25 x 25 grid of material points 1 mm inside the sample, in pixels. Measured values are collected
in MEASURED and printed by the last test (``pytest -s``).
"""

import json

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from btf_core.errors import BTFCancelled, BTFValueError
from btf_core.prepare.register.features import _feature
from btf_core.prepare.register import (Registration, detect_fiducial, find_rotation, flow_at, refine_flows, register,
                                       rotation_matrix, warp)
from btf_core.synth.materials import make_material
from btf_core.synth.scanner import LABEL_CARRIER, Fiducial, ScannerModel, Warp, scan

MODEL = ScannerModel(dpi=150, supersampling=2, lamp_samples=3)
SIZE = (20.0, 20.0)
SEED = 11
MEASURED: dict = {}


def _scans(family, ks, *, fiducial=False, warped=False, material_seed=1):
    m = make_material(family, seed=material_seed, size_mm=SIZE)
    return {k: scan(m, k, MODEL, seed=SEED, fiducial=Fiducial() if fiducial else None,
                    warp=Warp() if warped else None) for k in ks}


@pytest.fixture(scope="module")
def leather():
    return _scans("leather", (0, 1, 2, 3))


@pytest.fixture(scope="module")
def wallpaper_fid():
    return _scans("wallpaper", (0, 1, 2, 3), fiducial=True)


@pytest.fixture(scope="module")
def leather_fid():
    return _scans("leather", (0, 1, 2, 3), fiducial=True)


@pytest.fixture(scope="module")
def wallpaper():
    return _scans("wallpaper", (0, 1, 2))


@pytest.fixture(scope="module")
def wallpaper_fid_warp():
    return _scans("wallpaper", (0, 1, 2), fiducial=True, warped=True)


@pytest.fixture(scope="module")
def wallpaper_warp():
    return _scans("wallpaper", (0, 1, 2, 3), warped=True)


@pytest.fixture(scope="module")
def leather_warp():
    return _scans("leather", (0, 1, 2, 3), warped=True)


@pytest.fixture(scope="module")
def wood_warp():
    return _scans("wood", (0, 2), warped=True)


@pytest.fixture(scope="module")
def leather_fid_warp():
    return _scans("leather", (0, 1, 2, 3), fiducial=True, warped=True)


def _grid(s0):
    w, h = s0.size_mm
    u, v = np.meshgrid(np.linspace(1.0, w - 1.0, 25), np.linspace(1.0, h - 1.0, 25))
    return u.ravel(), v.ravel()


def mapping_error(s0, sk, reg: Registration, *, with_warp=False, mirror_width=None):
    """RMS and max distance (px) between where ``reg`` puts material points in scan k and where they are.

    ``with_warp`` False: the affine truth, transforms only (warps ignored). True: the true warped
    mapping, and ``reg.flow`` is applied. ``mirror_width``: the registered image was
    ``np.fliplr(sk.image)`` of that width.
    """
    u, v = _grid(s0)
    if with_warp:
        p0 = np.stack(s0.material_to_pixel(u, v))
        pk = np.stack(sk.material_to_pixel(u, v))
    else:
        ones = np.ones_like(u)
        p0 = (s0.transform @ np.stack([u, v, ones]))[:2]
        pk = (sk.transform @ np.stack([u, v, ones]))[:2]
    if mirror_width is not None:
        pk[0] = mirror_width - 1 - pk[0]
    q = p0.copy()
    if with_warp and reg.flow is not None:
        q[0] += map_coordinates(reg.flow[..., 0], [p0[1], p0[0]], order=1)
        q[1] += map_coordinates(reg.flow[..., 1], [p0[1], p0[0]], order=1)
    pred = reg.matrix @ np.vstack([q, np.ones(q.shape[1])])
    d = np.hypot(*(pred - pk))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def _gradmag(img):
    g = img.mean(axis=2)
    gy, gx = np.gradient(g)
    return np.hypot(gx, gy)


def _ncc(a, b, m):
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


# ----------------------------------------------------------------------------------------------
# conventions


@pytest.mark.parametrize("mirrored", [False, True])
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rotation_matrix_matches_numpy(k, mirrored):
    a = np.arange(35).reshape(5, 7)
    b = np.rot90(np.fliplr(a) if mirrored else a, k)
    m = rotation_matrix(a.shape, k, mirrored)
    ys, xs = np.mgrid[0:b.shape[0], 0:b.shape[1]]
    xa, ya, _ = np.rint(m @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])).astype(int)
    assert np.array_equal(b.ravel(), a[ya, xa])


def test_warp_samples_the_scan_at_matrix_positions():
    rng = np.random.default_rng(3)
    img = rng.random((30, 40, 3)).astype(np.float32)
    reg = Registration(0, False, np.array([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0]]), None, "test", 0.0, 1.0)
    out, valid = warp(img, reg, (20, 25), interpolation="linear")
    # Reference pixel (x, y) shows scan pixel (y + 2, x + 1).
    assert np.allclose(out[5, 7], img[8, 7])
    assert valid.all()
    flow = np.zeros((20, 25, 2), np.float32)
    flow[..., 0] = 1.0  # one pixel to the right in the reference frame, before the matrix
    reg.flow = flow
    out2, _ = warp(img, reg, (20, 25), interpolation="linear")
    assert np.allclose(out2[5, 7], img[8 + 1, 7])


# ----------------------------------------------------------------------------------------------
# rotation


@pytest.mark.parametrize("fixture", ["leather", "wallpaper_fid"])
def test_find_rotation_every_k(fixture, request):
    scans = request.getfixturevalue(fixture)
    for k in (1, 2, 3):
        rk, mirrored, score = find_rotation(scans[0].image, scans[k].image)
        assert (rk, mirrored) == ((-k) % 4, False), f"{fixture} k={k}: score {score}"
        assert score > 0.5


# ----------------------------------------------------------------------------------------------
# accuracy


@pytest.mark.parametrize("fixture, ks", [("leather", (1, 2, 3)), ("wallpaper", (1, 2))])
def test_register_without_fiducial(fixture, ks, request):
    scans = request.getfixturevalue(fixture)
    for k in ks:
        reg = register(scans[0].image, scans[k].image)
        err, worst = mapping_error(scans[0], scans[k], reg)
        MEASURED[f"no fiducial, {fixture} k={k}"] = (err, worst, reg.residual_px, reg.correlation,
                                                       reg.details["elapsed_s"])
        assert reg.rotation_k == (-k) % 4 and not reg.mirrored
        assert reg.method == "gradient-ecc"
        assert err < 0.5, f"{fixture} k={k}: RMS {err:.3f} px"
        assert np.isfinite(reg.residual_px) and reg.correlation > 0.6


@pytest.mark.parametrize("fixture, ks", [("wallpaper_fid", (1, 2, 3)), ("leather_fid", (1, 2))])
def test_register_with_fiducial(fixture, ks, request):
    scans = request.getfixturevalue(fixture)
    for k in ks:
        reg = register(scans[0].image, scans[k].image)
        err, worst = mapping_error(scans[0], scans[k], reg)
        MEASURED[f"fiducial, {fixture} k={k}"] = (err, worst, reg.residual_px, reg.correlation,
                                                    reg.details["elapsed_s"])
        assert reg.rotation_k == (-k) % 4
        assert reg.method == "fiducial"
        assert err < 0.1, f"{fixture} k={k}: RMS {err:.3f} px"
        assert reg.residual_px < 0.3


@pytest.mark.parametrize("fixture, ks", [("wallpaper_fid_warp", (1, 2)), ("wallpaper_warp", (2, 3))])
def test_nonrigid_flow_follows_the_warp(fixture, ks, request):
    scans = request.getfixturevalue(fixture)
    for k in ks:
        reg = register(scans[0].image, scans[k].image, nonrigid=True)
        err, worst = mapping_error(scans[0], scans[k], reg, with_warp=True)
        rigid = Registration(reg.rotation_k, reg.mirrored, reg.matrix, None, "", 0.0, 0.0)
        err_affine, _ = mapping_error(scans[0], scans[k], rigid, with_warp=True)
        MEASURED[f"warp + flow, {fixture} k={k}"] = (err, worst, reg.residual_px, reg.correlation,
                                                       reg.details["elapsed_s"])
        MEASURED[f"warp, affine only, {fixture} k={k}"] = (err_affine, float("nan"), float("nan"),
                                                             float("nan"), float("nan"))
        assert reg.method.endswith("+flow"), reg.details.get("flow")
        assert err < 0.5, f"{fixture} k={k}: RMS {err:.3f} px (affine only {err_affine:.3f})"
        assert err < 0.6 * err_affine
        if fixture == "wallpaper_fid_warp":
            # The carrier does not follow the material's warp: the affine is still the carrier's.
            assert mapping_error(scans[0], scans[k], reg)[0] < 0.1
            assert np.all(reg.flow[detect_fiducial(scans[0].image)] == 0)


def test_nonrigid_flow_rejected_when_chromaticity_moves_with_the_light(leather_warp):
    # Leather's chromaticity (highlights, coloured shadows in the grooves) shifts ~2 px between
    # opposite lamps, so a chromaticity flow would be wrong; its gradient cross-check says so.
    s0, s2 = leather_warp[0], leather_warp[2]
    reg = register(s0.image, s2.image, nonrigid=True, max_residual_px=5.0)
    err, worst = mapping_error(s0, s2, reg, with_warp=True)
    MEASURED["warp, leather (flow rejected) k=2"] = (err, worst, reg.residual_px, reg.correlation,
                                                      reg.details["elapsed_s"])
    assert reg.flow is None and reg.details["flow"].startswith("rejected")
    assert err < 2.0


@pytest.mark.parametrize("angle", [0.0, 30.0, 120.0])
def test_flow_aperture_finds_a_grain_and_its_direction(angle):
    # Stripes whose crests run at ``angle`` (CCW from x, y up) fix a flow only across them.
    from btf_core.prepare.register import _flow_aperture
    y, x = np.mgrid[0:200, 0:200].astype(np.float32)
    t = np.radians(angle)
    across = -x * np.sin(t) - y * np.cos(t)  # distance across crests that run along (cos t, sin t) with y up
    stripes = np.sin(2 * np.pi * across / 9.0).astype(np.float32)[..., None]
    region = np.ones((200, 200), bool)
    a = _flow_aperture(stripes, region, 40)
    assert a["flow_aperture_fraction"] > 0.95
    assert abs((a["flow_aperture_along_deg"] - angle + 90) % 180 - 90) < 2.0, a
    noise = np.random.default_rng(0).normal(size=(200, 200, 2)).astype(np.float32)
    assert _flow_aperture(noise, region, 40)["flow_aperture_fraction"] == 0.0


def test_nonrigid_flow_rejected_along_a_grain(wood_warp, wallpaper_warp, leather_warp):
    # Wood's grain fixes a flow across it only; along it the flow (and the residual) would be a
    # guess, so the flow is dropped and flagged. Wallpaper and leather have texture both ways.
    reg = register(wood_warp[0].image, wood_warp[2].image, nonrigid=True, max_residual_px=float("inf"))
    assert reg.flow is None and reg.details["flow_aperture_rejected"], reg.details.get("flow")
    assert "one direction only" in reg.details["flow"]
    assert reg.details["flow_aperture_fraction"] > 0.5
    for scans in (wallpaper_warp, leather_warp):
        other = register(scans[0].image, scans[2].image, nonrigid=True, max_residual_px=float("inf"))
        assert other.details["flow_aperture_fraction"] < 0.5
        assert not other.details.get("flow_aperture_rejected")


def _series(scans, nonrigid=True):
    return [register(scans[0].image, scans[k].image, nonrigid=nonrigid, max_residual_px=5.0) for k in (1, 2, 3)]


@pytest.mark.parametrize("fixture", ["leather_warp", "leather_fid_warp"])
def test_refine_flows_removes_the_lamp_displacement_of_the_chromaticity(fixture, request):
    # The pairwise chromaticity flow follows the lamp on leather (about 1.2 px off); the series
    # shows the displacement turning with the lamp, and the refitted flows follow the warp.
    scans = request.getfixturevalue(fixture)
    pairwise = _series(scans)
    refined = refine_flows(scans[0].image, [scans[k].image for k in (1, 2, 3)], pairwise)
    model = refined[0].details["lamp_model"]
    assert model["accepted"] and model["ratio"] > 3.0, model
    errs, affine = [], []
    for k, reg, old in zip((1, 2, 3), refined, pairwise):
        err, worst = mapping_error(scans[0], scans[k], reg, with_warp=True)
        rigid = Registration(reg.rotation_k, reg.mirrored, reg.matrix, None, "", 0.0, 0.0)
        errs.append(err)
        affine.append(mapping_error(scans[0], scans[k], rigid, with_warp=True)[0])
        MEASURED[f"warp + lamp-corrected flow, {fixture} k={k}"] = (err, worst, reg.residual_px, reg.correlation,
                                                                     float("nan"))
        MEASURED[f"warp + pairwise flow, {fixture} k={k}"] = (
            mapping_error(scans[0], scans[k], old, with_warp=True)[0], float("nan"), old.residual_px,
            old.correlation, float("nan"))
        assert reg.method.endswith("+flow") and np.array_equal(reg.matrix, old.matrix)
        assert err < 0.5, f"{fixture} k={k}: RMS {err:.3f} px (affine only {affine[-1]:.3f})"
        assert np.isfinite(reg.residual_px) and reg.correlation > 0.6
        if fixture == "leather_fid_warp":
            assert np.all(reg.flow[detect_fiducial(scans[0].image)] == 0)
    assert np.mean(errs) < 0.5 * np.mean(affine)


def test_outline_is_compared_with_the_nearest_interior_flow():
    # Outside the interior the grid's bilinear flow extrapolates the slope of the cell it
    # straddles; the outline's level is fitted against the interior's own flow there instead.
    from btf_core.prepare.register import _nearest_inside
    y, x = np.mgrid[0:6, 0:8].astype(np.float32)
    field = np.stack([x, y], axis=-1)
    inside = (x >= 2) & (x <= 5)
    out = _nearest_inside(field, inside)
    assert np.array_equal(out[inside], field[inside])
    assert np.all(out[:, :2, 0] == 2) and np.all(out[:, 6:, 0] == 5)
    assert np.array_equal(out[..., 1], y)


def test_refine_flows_keeps_a_rigid_sample_on_a_carrier_in_place(leather_fid):
    # Against the carrier the outline lies at rest while the lamp moves the leather's chromaticity.
    # Fitted jointly with the offset, the flow bulged between the two (0.28-0.33 px here, 4.6-6.8 px
    # at 1200 dpi); the outline now only sets the level, against the interior's flow at the nearest
    # interior pixel (0.21-0.24 px here, 1.5-2.5 px at 1200 dpi).
    refined = refine_flows(leather_fid[0].image, [leather_fid[k].image for k in (1, 2, 3)], _series(leather_fid))
    assert refined[0].details["lamp_model"]["accepted"]
    for k, reg in zip((1, 2, 3), refined):
        err, _ = mapping_error(leather_fid[0], leather_fid[k], reg, with_warp=True)
        assert reg.method == "fiducial+flow" and err < 0.3, (k, err)


def test_refine_flows_keeps_unbiased_flows(wallpaper_warp):
    # Wallpaper's chromaticity is its print: the offsets show no lamp structure and the
    # pairwise flows (already within 0.25 px) come back unchanged.
    pairwise = _series(wallpaper_warp)
    refined = refine_flows(wallpaper_warp[0].image, [wallpaper_warp[k].image for k in (1, 2, 3)], pairwise)
    model = refined[0].details["lamp_model"]
    assert not model["accepted"] and model["ratio"] < 3.0, model
    for old, new in zip(pairwise, refined):
        assert new.flow is old.flow and np.array_equal(new.matrix, old.matrix) and new.method == old.method


def test_refine_flows_bad_inputs(leather_warp):
    s = leather_warp
    regs = _series(s, nonrigid=False)[:2]
    with pytest.raises(BTFValueError, match="2 registrations"):
        refine_flows(s[0].image, [s[1].image, s[2].image, s[3].image], regs)
    with pytest.raises(BTFValueError, match="colour"):
        refine_flows(s[0].image.mean(axis=2), [s[1].image, s[2].image], regs)
    with pytest.raises(BTFValueError, match="Registration"):
        refine_flows(s[0].image, [s[1].image, s[2].image], [regs[0], "x"])


def test_refine_flows_residual_limit(leather_warp):
    # A refitted flow whose residual is above the limit is not used: the scan keeps its own.
    pairwise = _series(leather_warp)
    refined = refine_flows(leather_warp[0].image, [leather_warp[k].image for k in (1, 2, 3)], pairwise,
                           max_residual_px=1e-6)
    for old, new in zip(pairwise, refined):
        assert new.method == old.method and new.flow is old.flow and new.residual_px == old.residual_px
        assert not new.details["lamp_model"]["accepted"] and "max 1e-06" in new.details["lamp_model"]["reason"]


def test_flow_pyramid_levels():
    from btf_core.prepare.register import _flow_factors
    # One level where the largest flow is inside Gauss-Newton's basin or the image is small ...
    assert _flow_factors((240, 240), 600, 4.8) == [1.0]
    # ... halving levels down to 150 px for a 1200 dpi scan of 50 mm (2707 px, up to 54 px of flow).
    f = _flow_factors((2707, 2707, 3), 600, 54.0)
    assert [round(x, 3) for x in f] == [round(2707 / 600 * 4, 3), round(2707 / 600 * 2, 3), round(2707 / 600, 3)]


def test_flow_recovers_a_large_warp_coarse_to_fine(monkeypatch):
    # A 900 px colour texture with grain a few pixels wide, warped by up to 9 px: one level's
    # Gauss-Newton gets caught by the grain; the pyramid pulls the warp in.
    import cv2
    from btf_core.prepare import register as reg_mod
    rng = np.random.default_rng(3)
    n = 900
    noise = np.stack([cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 2.5)
                      for _ in range(3)], -1)
    tex = (0.3 * np.exp(0.4 * noise / noise.std())).astype(np.float32)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    d = np.stack([9.0 * np.sin(2 * np.pi * (xx / 700 + yy / 1300) + 0.3),
                  9.0 * np.cos(2 * np.pi * (yy / 800 - xx / 1500) + 1.1)], -1).astype(np.float32)
    warped = cv2.remap(tex, xx - d[..., 0], yy - d[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    # tex(p) = warped(p + f(p)) holds for f(p) = d(p + f(p)): solved by fixed-point iteration.
    tx, ty = d[..., 0].copy(), d[..., 1].copy()
    for _ in range(6):
        tx = cv2.remap(d[..., 0], xx + tx, yy + ty, cv2.INTER_LINEAR)
        ty = cv2.remap(d[..., 1], xx + tx, yy + ty, cv2.INTER_LINEAR)
    region = np.zeros((n, n), bool)
    region[40:-40, 40:-40] = True
    inner = np.zeros((n, n), bool)
    inner[100:-100, 100:-100] = True

    def rms_error():
        f, info = reg_mod._flow_field(tex, warped, region, 0.08 * n, 0.02 * n)
        return float(np.sqrt(np.mean(((f[..., 0] - tx) ** 2 + (f[..., 1] - ty) ** 2)[inner]))), info

    assert np.sqrt(np.mean((tx ** 2 + ty ** 2)[inner])) > 6.0
    err, info = rms_error()
    assert len(info["flow_level_factors"]) == 3
    monkeypatch.setattr(reg_mod.flow, "_FLOW_BASIN_PX", float("inf"))  # one level only (read in flow.py)
    err_one, info_one = rms_error()
    assert len(info_one["flow_level_factors"]) == 1
    # measured 0.19 px, one level 0.49 px
    assert err < 0.3 and err < 0.5 * err_one, (err, err_one)


def test_flow_json_samples_reproduce_the_flow(wallpaper_warp):
    reg = register(wallpaper_warp[0].image, wallpaper_warp[2].image, nonrigid=True)
    doc = json.loads(json.dumps(reg.to_json()))
    h, w = reg.flow.shape[:2]
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, w - 1, 200), rng.uniform(0, h - 1, 200)
    true = np.stack([map_coordinates(reg.flow[..., c], [y, x], order=1) for c in (0, 1)], axis=-1)
    assert np.abs(flow_at(doc, x, y) - true).max() < 0.1  # measured 0.06 (the magnitude clip bends it)
    assert np.abs(true).max() > 0.2  # a flow that could be told from zero
    rigid = register(wallpaper_warp[0].image, wallpaper_warp[2].image, max_residual_px=5.0).to_json()
    assert np.array_equal(flow_at(rigid, x, y), np.zeros((200, 2)))
    with pytest.raises(BTFValueError, match="shape"):
        flow_at(doc, x, y[:5])


# ----------------------------------------------------------------------------------------------
# mirror, unrelated content


def test_mirrored_scan_detected(leather):
    s0, s1 = leather[0], leather[1]
    flipped = np.ascontiguousarray(np.fliplr(s1.image))
    reg = register(s0.image, flipped, allow_mirror=True)
    assert reg.mirrored and reg.rotation_k == 3
    assert np.linalg.det(reg.matrix[:, :2]) < 0
    err, _ = mapping_error(s0, s1, reg, mirror_width=flipped.shape[1])
    MEASURED["mirrored, leather k=1"] = (err, float("nan"), reg.residual_px, reg.correlation,
                                         reg.details["elapsed_s"])
    assert err < 0.5
    assert find_rotation(s0.image, flipped, allow_mirror=True)[:2] == (3, True)
    with pytest.raises(BTFValueError, match="correlation"):
        register(s0.image, flipped)


def test_unrelated_content_raises_with_the_figures(leather):
    other = scan(make_material("leather", seed=2, size_mm=SIZE), 1, MODEL, seed=SEED)
    # Same family, size and outline: only the texture tells them apart.
    expected = r"correlation -?[0-9.]+ \(min 0\.6, or 0\.45 and 0\.07 above -?[0-9.]+ at wrong positions\).*residual"
    with pytest.raises(BTFValueError, match=expected):
        register(leather[0].image, other.image)
    noise = np.random.default_rng(5).random(leather[1].image.shape).astype(np.float32)
    with pytest.raises(BTFValueError, match="correlation"):
        register(leather[0].image, noise)


# ----------------------------------------------------------------------------------------------
# warp output, fiducial detection


def test_warp_output_is_aligned_with_the_reference(wallpaper_fid):
    s0, s1 = wallpaper_fid[0], wallpaper_fid[1]
    reg = register(s0.image, s1.image)
    out, valid = warp(s1.image, reg, s0.image.shape)
    assert out.shape == s0.image.shape and out.dtype == np.float32
    assert valid.mean() > 0.9
    inner = np.zeros_like(valid)
    inner[3:-3, 3:-3] = True
    m = valid & inner
    g0, g1 = _gradmag(s0.image), _gradmag(out)
    aligned = _ncc(g0, g1, m)
    shifted = _ncc(g0, np.roll(g1, 1, axis=1), m)
    MEASURED["warp output gradient NCC (aligned / 1 px off)"] = (aligned, shifted, float("nan"), float("nan"),
                                                                 float("nan"))
    assert aligned > 0.9 and aligned > shifted + 0.1
    _, valid_nan = warp(s1.image, reg, s0.image.shape, fill=np.nan)
    assert np.array_equal(valid_nan, valid)


def test_detect_fiducial(wallpaper_fid, leather_fid, leather, wallpaper):
    for scans in (wallpaper_fid, leather_fid):
        s = scans[1]
        m = detect_fiducial(s.image)
        carrier = s.labels == LABEL_CARRIER
        assert m is not None and m.shape == carrier.shape
        assert carrier[m].mean() > 0.95  # the mask is on the print...
        assert m[carrier].mean() > 0.8  # ...and covers most of it
    for scans in (leather, wallpaper):
        assert detect_fiducial(scans[0].image) is None
        # Grey input: a dark sample's outline on the light lid is a black/white band too.
        assert detect_fiducial(scans[0].image.mean(axis=2)) is None
    with pytest.raises(BTFValueError, match="no printed carrier"):
        register(leather[0].image, leather[1].image, fiducial=True)


# ----------------------------------------------------------------------------------------------
# interface


def test_progress_cancel_and_json(leather):
    calls = []
    reg = register(leather[0].image, leather[2].image, progress=lambda d, t: calls.append((d, t)))
    assert calls and calls[-1][0] == calls[-1][1] and [d for d, _ in calls] == sorted(d for d, _ in calls)
    doc = json.loads(json.dumps(reg.to_json()))
    assert doc["rotation_k"] == 2 and len(doc["matrix"]) == 2 and doc["method"] == "gradient-ecc"
    with pytest.raises(BTFCancelled):
        register(leather[0].image, leather[2].image, cancel=lambda: True)
    n = []
    with pytest.raises(BTFCancelled):
        register(leather[0].image, leather[2].image, cancel=lambda: n.append(1) or len(n) > 2)


def test_grey_input_and_mask(leather):
    s0, s3 = leather[0], leather[3]
    reg = register(s0.image.mean(axis=2), s3.image.mean(axis=2))
    assert reg.rotation_k == 1 and mapping_error(s0, s3, reg)[0] < 0.5
    mask = np.ones(s0.image.shape[:2], bool)
    mask[:45, -45:] = False  # e.g. tape over a corner
    reg = register(s0.image, s3.image, mask=mask)
    assert mapping_error(s0, s3, reg)[0] < 0.5
    # Without one whole side of the outline, leather's affine scale rests on interior texture
    # that the lamp displaces (about 1 px off): the residual says so.
    mask = np.zeros(s0.image.shape[:2], bool)
    mask[:, : int(0.7 * mask.shape[1])] = True
    with pytest.raises(BTFValueError, match="residual"):
        register(s0.image, s3.image, mask=mask)


def test_bad_inputs_raise(leather):
    img = leather[0].image
    with pytest.raises(BTFValueError, match="expected"):
        register(img, img[..., :2])
    with pytest.raises(BTFValueError, match="NaN"):
        register(img, np.full_like(img, np.nan))
    with pytest.raises(BTFValueError, match="mask"):
        register(img, img, mask=np.ones((3, 3), bool))
    with pytest.raises(BTFValueError, match="fiducial"):
        register(img, img, fiducial="yes")
    with pytest.raises(BTFValueError, match="colour"):
        register(img.mean(axis=2), img.mean(axis=2), nonrigid=True)
    reg = Registration(0, False, np.eye(2, 3), np.zeros((4, 4, 2), np.float32), "x", 0.0, 1.0)
    with pytest.raises(BTFValueError, match="flow"):
        warp(img, reg, img.shape)


def _reversed_wrinkle_shading(amp):
    """One random texture under a wrinkle field's shading, lit from either side: the shading
    reverses between the two images, and the texture does not move."""
    rng = np.random.default_rng(0)
    t = cv2.GaussianBlur(rng.random((320, 320)).astype(np.float32), (0, 0), 1.5)
    t = 0.3 + 2.0 * (t - t.mean())
    y, x = np.mgrid[0:320, 0:320].astype(np.float32)
    slope = np.cos(2 * np.pi * x / 90 + 0.7 * np.sin(2 * np.pi * y / 130))
    return t, (t * (1 + amp * slope))[20:300, 20:300], (t * (1 - amp * slope))[20:300, 20:300]


def test_the_flattened_gradient_does_not_see_slow_shading():
    _, a, b = _reversed_wrinkle_shading(0.3)
    inner = (slice(24, -24), slice(24, -24))
    corr = {kind: np.corrcoef(_feature(a, kind)[inner].ravel(), _feature(b, kind)[inner].ravel())[0, 1]
            for kind in ("gradient", "flat-gradient")}
    # measured 0.88 flattened, 0.61 plain (wrinkles of 90 px, the local mean over 16)
    assert corr["flat-gradient"] > 0.85 and corr["gradient"] < corr["flat-gradient"] - 0.15, corr


def test_registration_on_the_flattened_gradient_is_less_biased_by_reversed_shading():
    """The texture is in place in both images: every displacement found is the shading's bias
    (measured 0.048 px at the worst corner on gradient magnitude, 0.016 flattened; at 0.45 the
    plain gradient's ECC did not converge)."""
    _, a, b = _reversed_wrinkle_shading(0.3)
    corners = np.array([[0, 0, 1], [279, 0, 1], [0, 279, 1], [279, 279, 1]], float).T
    err = {}
    for kind in ("gradient", "flat-gradient"):
        r = register(a, b, fiducial=False, min_correlation=-np.inf, max_residual_px=np.inf, texture_feature=kind)
        assert r.details["ecc_feature"] == kind and r.rotation_k == 0
        err[kind] = float(np.abs(np.asarray(r.matrix) @ corners - corners[:2]).max())
    assert err["flat-gradient"] < 0.03 and err["flat-gradient"] < 0.5 * err["gradient"], err
    _, a, b = _reversed_wrinkle_shading(0.45)
    r = register(a, b, fiducial=False, min_correlation=-np.inf, max_residual_px=np.inf,
                 texture_feature="flat-gradient")
    assert float(np.abs(np.asarray(r.matrix) @ corners - corners[:2]).max()) < 0.06
    with pytest.raises(BTFValueError, match="texture_feature = 'grey'; expected 'gradient' or 'flat-gradient'"):
        register(a, b, texture_feature="grey")


def test_zz_report():
    """Print what the tests measured (run with -s)."""
    print("\nregistration error against the synthetic truth (RMS / max px), residual_px, correlation, s")
    for name, (err, worst, res, corr, t) in MEASURED.items():
        print(f"  {name:52s} {err:7.3f} {worst:7.3f}  res {res:6.3f}  corr {corr:6.3f}  {t:6.2f} s")
