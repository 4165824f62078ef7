"""The simulated flatbed scanner and ColorChecker grey row (btf_core.synth.scanner)."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import integrate, ndimage
from scipy.optimize import least_squares

from btf_core import BTFCancelled, BTFValueError
from btf_core.imageio import read_image
from btf_core.synth.scanner import (
    COLOURCHECKER_2014_GREYS, LABEL_CARRIER, LABEL_LID, LABEL_MATERIAL, PAPER_GREYS, Fiducial, Misregistration,
    ScannerModel, Warp, apply_response, colorchecker_scan, correct_response, estimate_evaluations,
    lamp_directions, line_lamp_irradiance, line_lamp_strength, patch_boxes, read_scan_tiff, scan, write_scan_tiff)

Q16 = 1.0 / 65535


# -- stand-in materials (the duck type of btf_core.synth.materials) ---------------------------------


class Lambert:
    """Lambertian facet of normal ``normal`` (BTF frame); albedo constant or a function of (u, v)."""

    def __init__(self, size=(10.0, 10.0), albedo=(0.6, 0.4, 0.2), normal=(0.0, 0.0, 1.0)):
        self.size_mm = size
        self.albedo = albedo
        n = np.asarray(normal, float)
        self.normal = n / np.linalg.norm(n)
        self.calls = 0

    def rho(self, u, v):
        if callable(self.albedo):
            return self.albedo(u, v)
        return np.broadcast_to(np.asarray(self.albedo, float), (u.size, 3))

    def evaluate(self, u, v, light, view):
        self.calls += 1
        light = np.broadcast_to(light, (u.size, 3))
        cos = np.clip(light @ self.normal, 0.0, None)
        return self.rho(u, v) * (cos / np.pi)[:, None]


class Glossy(Lambert):
    """Flat Lambertian plus a Blinn-Phong lobe: tests specular smearing along the lamp."""

    def evaluate(self, u, v, light, view):
        light = np.broadcast_to(light, (u.size, 3))
        h = light + np.asarray(view, float)
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        spec = 0.3 * np.clip(h @ self.normal, 0, None) ** 50
        return super().evaluate(u, v, light, view) + (spec * np.clip(light @ self.normal, 0, None))[:, None]


def pattern(u, v):
    """An albedo without any rotational symmetry."""
    return np.stack([0.3 + 0.2 * np.sin(2 * np.pi * u / 4.0) * (u / 12.0),
                     0.4 + 0.3 * (v / 8.0) ** 2,
                     0.2 + 0.1 * np.cos(2 * np.pi * (u + 2 * v) / 5.0)], axis=1)


def dot(u0, v0, sigma=0.4):
    def f(u, v):
        d = np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma ** 2))
        return np.repeat((0.8 - 0.7 * d)[:, None], 3, axis=1)
    return f


EXACT = ScannerModel(dpi=150, noise=False, lamp_samples=6)


def interior(labels, label=LABEL_MATERIAL, erode=2):
    return ndimage.binary_erosion(labels == label, iterations=erode)


# -- lamp model -----------------------------------------------------------------------------------


def test_flat_uniform_lambertian_matches_analytic_lamp_model():
    m = dataclasses.replace(EXACT, exposure=0.8)
    mat = Lambert(albedo=(0.6, 0.4, 0.2))
    r = scan(mat, 0, m, seed=1, misregistration=False, margin_mm=2.0)
    e = line_lamp_irradiance([0.0, 0.0, 1.0], m)
    assert e == pytest.approx(1.0)
    expected = apply_response(0.8 * e * np.array([0.6, 0.4, 0.2]), m)
    inside = interior(r.labels)
    assert inside.sum() > 0.8 * (10 * m.px_per_mm) ** 2
    np.testing.assert_allclose(r.image[inside], np.broadcast_to(expected, (inside.sum(), 3)), atol=0.51 * Q16)
    np.testing.assert_allclose(r.image[interior(r.labels, LABEL_LID)][0],
                               apply_response(0.8 * np.asarray(m.lid_albedo), m), atol=0.51 * Q16)
    assert r.evaluations == pytest.approx(estimate_evaluations(mat.size_mm, m), rel=0.03)


@pytest.mark.parametrize("falloff", [0, 1, 2])
def test_analytic_lamp_model_equals_direct_integration(falloff):
    """line_lamp_irradiance against a brute-force integral of the lamp, lamp ends included."""
    m = dataclasses.replace(ScannerModel(), lamp_falloff=falloff)
    c, l, a, b = m.lamp_distance_mm, m.lamp_half_length_mm, m.lamp_offset_mm, m.lamp_height_mm
    n = np.array([0.15, 0.2, 0.97])
    n /= np.linalg.norm(n)
    for along in (0.0, 60.0):
        # image frame, lamp azimuth 90 deg: lamp axis along +x, lamp towards +y
        def contrib(x, nn):
            p = np.array([x - along, a, b])
            r = np.linalg.norm(p)
            return max(nn @ p / r, 0.0) * r ** -falloff  # attached shadow: far lamp end
        tot = integrate.quad(lambda x: contrib(x, n), -l, l, points=[along], limit=200)[0]
        flat = integrate.quad(lambda x: contrib(x, np.array([0, 0, 1.0])), -l, l, points=[along], limit=200)[0]
        assert line_lamp_irradiance(n, m, along_lamp_mm=along) == pytest.approx(tot / flat, rel=1e-7)
        # and the sampled lamp (what scans use) converges to it
        d, w = lamp_directions(dataclasses.replace(m, lamp_samples=256), along_lamp_mm=along)
        assert np.sum(w * np.clip(d @ n, 0, None)) == pytest.approx(tot / flat, rel=2e-3)
    # a facet that sees the whole lamp: the 8-sample lamp is exact for p = 2 (and when symmetric)
    n2 = np.array([-0.04, 0.1, 0.99])
    n2 /= np.linalg.norm(n2)
    for along in (0.0, 60.0):
        d, w = lamp_directions(m, along_lamp_mm=along)
        assert np.all(d @ n2 > 0)
        exact = falloff == 2 or along == 0.0
        assert np.sum(w * (d @ n2)) == pytest.approx(line_lamp_irradiance(n2, m, along_lamp_mm=along),
                                                     rel=1e-12 if exact else 0.05)
    if falloff == 0:  # Skala's s
        assert line_lamp_strength(m) == pytest.approx(2 * math.log((l + math.hypot(l, c)) / c))


@pytest.mark.parametrize("azimuth", [90.0, 270.0])
def test_tilted_plane_ratio_over_four_rotations(azimuth):
    """A plane facing the material's top (+y) is brighter in scan 0 when the lamp is at the image
    top (azimuth 90): pins down the lamp side and the direction in which scans turn."""
    # scans 1 and 3 see the far lamp end below the facet's tangent plane: 48 samples resolve it
    m = dataclasses.replace(EXACT, lamp_azimuth_deg=azimuth, lamp_samples=48)
    tau = math.radians(12.0)
    n = np.array([0.0, math.sin(tau), math.cos(tau)])
    mat = Lambert(albedo=(0.5, 0.5, 0.5), normal=n)
    lin = []
    for k in range(4):
        r = scan(mat, k, m, seed=2, misregistration=False, margin_mm=1.0)
        lin.append(correct_response(r.image[interior(r.labels)], m).mean(axis=0))
        assert lin[-1] == pytest.approx(0.5 * line_lamp_irradiance(n, m, rotation_index=k), rel=5e-4)
    ta = m.tan_alpha
    up = (math.cos(tau) + ta * math.sin(tau)) / (math.cos(tau) - ta * math.sin(tau))
    ratio = lin[0] / lin[2]
    np.testing.assert_allclose(ratio, up if azimuth == 90.0 else 1 / up, rtol=1e-3)
    # scans 1 and 3 light the plane from the side: equal, and (but for the far lamp end's attached
    # shadow) cos(tau) times the flat value
    np.testing.assert_allclose(lin[1], lin[3], rtol=1e-4)
    np.testing.assert_allclose(lin[1], 0.5 * math.cos(tau), rtol=6e-3)


def pixel_along_lamp(r, m):
    """Position of each pixel centre along the lamp, for the default lamp azimuth (90 deg: lamp axis
    along image x) and no misregistration."""
    h, w = r.labels.shape
    return np.broadcast_to((np.arange(w) - (w - 1) / 2) / m.px_per_mm + m.lamp_centre_offset_mm, (h, w))


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_lamp_ends_near_the_platen_edge(k):
    """Near one end of the lamp the light leans along the lamp: the analytic model's end term,
    pixel by pixel, for a plane tilted along both axes (also checks the sign of every rotation)."""
    m = dataclasses.replace(EXACT, lamp_centre_offset_mm=90.0, lamp_samples=48, bits=None)
    n = np.array([math.sin(0.2), -math.sin(0.15), 1.0])
    mat = Lambert(size=(8.0, 8.0), albedo=(0.5, 0.5, 0.5), normal=n)
    r = scan(mat, k, m, seed=0, misregistration=False, margin_mm=1.0)
    inside = interior(r.labels)
    want = 0.5 * line_lamp_irradiance(n, m, rotation_index=k, along_lamp_mm=pixel_along_lamp(r, m))
    got = correct_response(r.image, m)[..., 0]
    np.testing.assert_allclose(got[inside], want[inside], rtol=1.5e-3)
    centred = 0.5 * line_lamp_irradiance(n, m, rotation_index=k)
    assert np.abs(want[inside] / centred - 1).max() > 0.02  # the end term matters here


def test_warp_turns_the_lamp_locally():
    """A warped material is also locally rotated, so it sees the lamp from a rotated azimuth."""
    m = dataclasses.replace(EXACT, bits=None, dpi=100, lamp_samples=48)
    n = np.array([math.sin(0.3), 0.0, math.cos(0.3)])  # facing +x: lit from +y in scan 0, n.e = 0
    mat = Lambert(size=(16.0, 16.0), albedo=(0.5, 0.5, 0.5), normal=n)
    r = scan(mat, 0, m, seed=1, misregistration=False, warp=Warp(0.5, 8.0, 12.0), margin_mm=1.0)
    inside = interior(r.labels)
    yy, xx = np.nonzero(inside)
    u, v = r.pixel_to_material(xx, yy)
    omega = np.degrees(r.warp.rotation(u, v))
    assert np.abs(omega).max() > 3.0
    want = 0.5 * line_lamp_irradiance(n, m, extra_rotation_deg=omega, along_lamp_mm=pixel_along_lamp(r, m)[yy, xx])
    got = correct_response(r.image, m)[yy, xx, 0]
    np.testing.assert_allclose(got, want, rtol=1e-3)
    assert np.abs(got / (0.5 * line_lamp_irradiance(n, m)) - 1).max() > 0.01


def test_lamp_azimuth_in_material_frame():
    """Default lamp at the image top: scans 0..3 are lit from material +y, +x, -y, -x."""
    m = ScannerModel(dpi=50, noise=False)
    mat = Lambert(size=(4.0, 4.0))
    for k, want in enumerate(([0, 1], [1, 0], [0, -1], [-1, 0])):
        r = scan(mat, k, m, seed=0, misregistration=False)
        d = np.sum(r.lamp_weights[:, None] * r.lamp_directions, axis=0)
        np.testing.assert_allclose(d[:2] / np.linalg.norm(d[:2]), want, atol=1e-9)
        az = math.radians(r.lamp_azimuth_deg)
        np.testing.assert_allclose([math.cos(az), math.sin(az)], want, atol=1e-12)


def test_specular_converges_with_lamp_samples():
    # facing the lamp at half its angle, so that the lamp's middle is mirrored into the CCD
    t = math.radians(15.0)
    mat = Glossy(size=(3.0, 3.0), albedo=(0.2, 0.2, 0.2), normal=(0.0, math.sin(t), math.cos(t)))
    diffuse = 0.2 * line_lamp_irradiance(mat.normal, ScannerModel())
    vals = {}
    for n in (2, 8, 128):
        m = ScannerModel(dpi=50, noise=False, lamp_samples=n, bits=None)
        r = scan(mat, 0, m, seed=0, misregistration=False)
        vals[n] = correct_response(r.image[r.labels == LABEL_MATERIAL], m).mean()
    assert abs(vals[8] - vals[128]) < abs(vals[2] - vals[128])
    assert vals[128] > 1.5 * diffuse  # the highlight adds to the diffuse part


# -- geometry --------------------------------------------------------------------------------------


def test_rotation_turns_image_counter_clockwise():
    m = dataclasses.replace(EXACT, dpi=120)
    mat = Lambert(size=(12.0, 8.0), albedo=pattern)
    s = [scan(mat, k, m, seed=5, misregistration=False, margin_mm=1.0).image for k in range(4)]
    assert s[1].shape == (s[0].shape[1], s[0].shape[0], 3)
    for k in (1, 2, 3):
        np.testing.assert_allclose(s[k], np.rot90(s[0], k), atol=1.01 * Q16)
    assert np.abs(s[1] - np.rot90(s[0], -1)).max() > 0.05  # not clockwise


def test_a_skewed_scanner_images_a_point_where_its_transform_says():
    """The carriage 2 degrees off square: a dark dot lands at column x + tan(2 deg) y of the platen, as
    the recorded transform says; the grid is the same in every scan."""
    u0, v0 = 3.0, 5.5
    m = dataclasses.replace(ScannerModel(dpi=200, noise=False),
                            misregistration=Misregistration(rotation_deg=0.0, shift_mm=0.0, axis_scale=0.0,
                                                            axis_skew_deg=2.0))
    mat = Lambert(size=(10.0, 8.0), albedo=dot(u0, v0))
    for k in (0, 1):
        r = scan(mat, k, m, seed=3, margin_mm=3.0)
        square = scan(mat, k, m, seed=3, misregistration=False, margin_mm=3.0)
        bg = correct_response(r.image, m)[..., 1]
        wgt = np.clip(0.8 - bg, 0, None) * (r.labels == LABEL_MATERIAL)
        wgt[wgt < 0.02] = 0
        yy, xx = np.indices(wgt.shape)
        found = np.array([(wgt * xx).sum(), (wgt * yy).sum()]) / wgt.sum()
        assert np.hypot(*(found - np.array(r.material_to_pixel(u0, v0)))) < 0.05
        a, a0 = r.transform[:2, :2], square.transform[:2, :2]
        np.testing.assert_allclose(a, np.array([[1.0, np.tan(np.radians(2.0))], [0.0, 1.0]]) @ a0, atol=1e-9)
        assert r.misregistration["axis_skew_deg"] == 2.0


@pytest.mark.parametrize("warp", [None, Warp(amplitude_mm=0.2)])
def test_stored_transform_is_the_one_used(warp):
    """A dark dot at a known material point appears where result.material_to_pixel puts it."""
    u0, v0 = 3.0, 5.5
    m = ScannerModel(dpi=200, noise=False)
    mat = Lambert(size=(10.0, 8.0), albedo=dot(u0, v0))
    nominal = scan(mat, 1, m, seed=3, misregistration=False, margin_mm=3.0)
    r = scan(mat, 1, m, seed=3, warp=warp, margin_mm=3.0)
    bg = correct_response(r.image, m)[..., 1]
    wgt = np.clip(0.8 - bg, 0, None) * (r.labels == LABEL_MATERIAL)
    wgt[wgt < 0.02] = 0
    yy, xx = np.indices(wgt.shape)
    found = np.array([(wgt * xx).sum(), (wgt * yy).sum()]) / wgt.sum()
    want = np.array(r.material_to_pixel(u0, v0))
    assert np.hypot(*(found - want)) < 0.05
    # the misregistration really moved it, and is recorded
    assert np.hypot(*(want - np.array(nominal.material_to_pixel(u0, v0)))) > 2.0
    assert abs(r.misregistration["rotation_deg"]) <= 1.5 and r.misregistration["axis_scale"] == 0.003
    if warp is not None:
        assert r.warp is not None
        du, dv = r.warp.displacement(u0, v0)
        assert 0.01 < math.hypot(du, dv) <= 0.2 + 1e-9
    # inverse mapping
    uu, vv = r.pixel_to_material(*r.material_to_pixel(np.array([1.0, 7.0]), np.array([2.0, 0.5])))
    np.testing.assert_allclose([uu, vv], [[1.0, 7.0], [2.0, 0.5]], atol=1e-7)
    # the axis scale difference: x and y rows of the 2x2 part differ by 0.3 %
    a = r.transform[:2, :2]
    assert np.linalg.norm(a[1]) / np.linalg.norm(a[0]) == pytest.approx(1.003)
    # the recorded rotation is the transform's (CCW in the image, y up), and the lamp's azimuth
    # in the material frame turns the other way
    delta = r.misregistration["rotation_deg"]
    assert abs(delta) > 0.05
    ang = math.degrees(math.atan2(-a[1, 0] / 1.003, a[0, 0]))
    assert ang == pytest.approx(90.0 + delta, abs=0.01)
    assert r.lamp_azimuth_deg == pytest.approx(m.lamp_azimuth_deg - 90.0 - delta)
    if warp is not None:
        # local rotation by the warp: polar decomposition of the mapping's Jacobian, measured in
        # the image (y up, axis scale removed) by finite differences, less the rigid rotation
        us, vs = np.array([2.0, 5.0, 8.0]), np.array([1.0, 4.0, 6.0])
        h = 1e-5

        def img(du, dv):
            x, y = r.material_to_pixel(us + du, vs + dv)
            return np.stack([x, -y / 1.003])
        ju, jv = (img(h, 0) - img(0, 0)) / h, (img(0, -h) - img(0, 0)) / h  # material +x, +y (y up)
        turn = np.degrees(np.arctan2(ju[1] - jv[0], ju[0] + jv[1])) - ang
        np.testing.assert_allclose(np.degrees(r.warp.rotation(us, vs)), turn, atol=2e-4)
        assert np.abs(turn).max() > 0.05


def test_warp_inverse():
    import btf_core.synth.scanner as sc
    f = sc.WarpField.random(Warp(), (50.0, 40.0), np.random.default_rng(3))
    rng = np.random.default_rng(4)
    u, v = rng.uniform(-1, 51, 5000), rng.uniform(-1, 41, 5000)
    du, dv = f.displacement(u, v)
    assert np.hypot(du, dv).max() == pytest.approx(0.2, rel=0.05)
    for inv in (f.invert, f.fast_inverse((-2.0, 52.0, -2.0, 42.0))):
        uu, vv = inv(u + du, v + dv)
        np.testing.assert_allclose(np.stack([uu, vv]), np.stack([u, v]), atol=1e-7)


def test_fiducial_carrier_is_rigid_while_the_material_warps():
    m = ScannerModel(dpi=100, noise=False)
    mat = Lambert(size=(8.0, 8.0), albedo=pattern)
    rigid = scan(mat, 2, m, seed=7, fiducial=True, margin_mm=2.0)
    warped = scan(mat, 2, m, seed=7, fiducial=Fiducial(), warp=True, margin_mm=2.0)
    car = interior(rigid.labels, LABEL_CARRIER) & interior(warped.labels, LABEL_CARRIER)
    assert car.sum() > 500
    np.testing.assert_array_equal(rigid.image[car], warped.image[car])
    mat_px = interior(rigid.labels) & interior(warped.labels)
    assert np.abs(rigid.image[mat_px] - warped.image[mat_px]).max() > 0.01
    # the print is two-level (dark / light) and non-trivial; the lid is around it
    lin = correct_response(rigid.image[car], m)[:, 1]
    assert (np.abs(lin - 0.04) < 0.01).mean() > 0.25 and (np.abs(lin - 0.80) < 0.02).mean() > 0.25
    assert (rigid.labels == LABEL_LID).any()
    # same print in every scan: the carrier pattern turns with the sample
    r0 = scan(mat, 0, m, seed=7, fiducial=True, misregistration=False, margin_mm=2.0)
    r2 = scan(mat, 2, m, seed=7, fiducial=True, misregistration=False, margin_mm=2.0)
    np.testing.assert_allclose(np.rot90(r0.image, 2), r2.image, atol=1.01 * Q16)


# -- files, determinism, metadata --------------------------------------------------------------


def test_tiff_round_trip_keeps_16_bits_and_dpi(tmp_path):
    m = ScannerModel(dpi=300)
    r = scan(Lambert(size=(4.0, 3.0), albedo=pattern), 0, m, seed=4)
    p = write_scan_tiff(tmp_path / "scan0.tif", r)
    img, attrs = read_image(p)
    assert "uint16" in attrs["oiio:format"]
    assert attrs["XResolution"] == pytest.approx(300.0) and attrs["YResolution"] == pytest.approx(300.0)
    assert str(attrs["ResolutionUnit"]).lower() in ("in", "inch")
    np.testing.assert_array_equal(np.round(img * 65535), np.round(r.image * 65535))
    assert len(np.unique(np.round(img * 65535))) > 256  # more than 8 bits of levels survive
    img2, dpi = read_scan_tiff(p)
    assert dpi == pytest.approx(300.0) and img2.shape == r.image.shape
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary left behind


def test_deterministic_for_a_seed_and_json_metadata():
    m = ScannerModel(dpi=80)
    mat = Lambert(size=(5.0, 5.0), albedo=pattern)
    a = scan(mat, 1, m, seed=11, warp=True, fiducial=True)
    b = scan(mat, 1, m, seed=11, warp=True, fiducial=True)
    c = scan(mat, 1, m, seed=12, warp=True, fiducial=True)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.transform, b.transform)
    assert not np.array_equal(a.transform, c.transform) and np.abs(a.image - c.image).max() > 0
    d = json.loads(json.dumps(a.to_json()))
    np.testing.assert_allclose(d["transform"], a.transform)
    assert d["dpi"] == 80 and d["rotation_index"] == 1 and d["warp"] is not None
    assert ScannerModel.from_json(d["model"]) == m
    # chunking changes nothing; progress reaches the last row
    seen = []
    e = scan(mat, 1, m, seed=11, warp=True, fiducial=True, chunk=997, progress=lambda d, t: seen.append((d, t)))
    assert len(seen) > 1 and seen[-1] == (a.image.shape[0],) * 2
    np.testing.assert_array_equal(a.image, e.image)
    assert e.evaluations == a.evaluations
    assert a.evaluations == pytest.approx(estimate_evaluations((5.0, 5.0), m), rel=0.1)


def test_noise_is_shot_plus_read():
    m = ScannerModel(dpi=100, bits=None, response_offset=(0, 0, 0), response_gain=(1, 1, 1),
                     response_gamma=(1, 1, 1), full_well=10000.0, read_noise=1e-3)
    r = scan(Lambert(size=(20.0, 20.0), albedo=(0.5, 0.1, 0.0)), 0, m, seed=0, misregistration=False)
    px = r.image[interior(r.labels)]
    want = np.sqrt(np.array([0.5, 0.1, 0.0]) / 1e4 + 1e-6)
    # noise is per pixel, added after supersampling (a sensor property, not a material one)
    np.testing.assert_allclose(px[:, :2].std(axis=0), want[:2], rtol=0.1)
    assert px[:, 2].std() < 1e-3  # clipped at 0


# -- ColorChecker -------------------------------------------------------------------------------


def fit_grey_row(means, refl):
    """Fit I_cc = ((I - o) m) ** gamma to patch means, residuals in log space
    (docs/sources.md, scanner photometry 4)."""
    means = np.asarray(means, dtype=np.float64)  # float32 would defeat finite differences

    def res(p):
        o, m, g = p
        return g * np.log(np.maximum((means - o) * m, 1e-6)) - np.log(refl)
    return least_squares(res, x0=(0.0, 1.0, 2.2), bounds=([-0.2, 0.1, 0.2], [0.5, 5.0, 5.0])).x


@pytest.mark.parametrize("greys", [PAPER_GREYS, COLOURCHECKER_2014_GREYS])
def test_colorchecker_fit_recovers_response(greys):
    m = ScannerModel(dpi=150)
    r = colorchecker_scan(m, seed=0, reflectances=greys)
    boxes = patch_boxes(m)
    assert [p["box"] for p in r.extra["patches"]] == [list(b) for b in boxes]
    assert [p["name"] for p in r.extra["patches"]] == ["Black", "N3.5", "N5", "N6.5", "N8", "White"]
    means = np.array([r.image[r0:r1, c0:c1].reshape(-1, 3).mean(axis=0) for r0, r1, c0, c1 in boxes])
    assert np.all(np.diff(means, axis=0) > 0)
    for c in range(3):
        o, mm, g = fit_grey_row(means[:, c], np.asarray(greys))
        assert o == pytest.approx(m.response_offset[c], abs=1e-3)
        assert mm == pytest.approx(m.response_gain[c], rel=3e-3)
        assert g == pytest.approx(m.response_gamma[c], rel=3e-3)
    # a scanner with another response gives other values: the fit is not vacuous
    other = dataclasses.replace(m, response_gamma=(2.2, 2.2, 2.2))
    means2 = np.array([colorchecker_scan(other, seed=0).image[r0:r1, c0:c1].reshape(-1, 3).mean(axis=0)
                       for r0, r1, c0, c1 in boxes])
    assert fit_grey_row(means2[:, 0], np.asarray(PAPER_GREYS))[2] == pytest.approx(2.2, rel=3e-3)


def test_colorchecker_boxes_lie_inside_patches_and_tiff(tmp_path):
    m = ScannerModel(dpi=100, noise=False)
    r = colorchecker_scan(m, seed=0, card_albedo=0.5)  # a card unlike any patch, to see the edges
    ppm, inset = m.px_per_mm, 1.5
    grow = int(math.ceil(inset * ppm)) + 2
    for i, p in enumerate(r.extra["patches"]):
        r0, r1, c0, c1 = p["box"]
        box = r.image[r0 - 1:r1 + 1, c0 - 1:c1 + 1]  # one pixel more each side is still uniform
        np.testing.assert_allclose(box, np.broadcast_to(apply_response(np.asarray(p["reflectance"]), m), box.shape),
                                   atol=0.51 * Q16)
        for sl in ((slice(r0 - grow, r0), slice(c0, c1)), (slice(r1, r1 + grow), slice(c0, c1)),
                   (slice(r0, r1), slice(c0 - grow, c0)), (slice(r0, r1), slice(c1, c1 + grow))):
            assert np.ptp(r.image[sl][..., 1]) > 0.01  # but inset + 2 px further out reaches the card
        # centred on the patch, whose centre is at u = gap + patch/2 + i (patch + gap) on the chart
        x, y = r.material_to_pixel(3.0 + 5.0 + i * 13.0, 8.0)
        assert (c0 + c1 - 1) / 2 == pytest.approx(x, abs=0.5) and (r0 + r1 - 1) / 2 == pytest.approx(y, abs=0.5)
    write_scan_tiff(tmp_path / "cc.tif", r)
    assert read_scan_tiff(tmp_path / "cc.tif")[1] == pytest.approx(100.0)


# -- errors ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [dict(dpi=-600), dict(dpi=0), dict(dpi=float("nan")), dict(lamp_angle_deg=90),
                                    dict(lamp_angle_deg=-1), dict(lamp_samples=0), dict(supersampling=0),
                                    dict(response_gamma=(1.7, -1, 1.9)), dict(response_gain=(1, 1)),
                                    dict(bits=17), dict(exposure=0), dict(lamp_falloff=3),
                                    dict(lamp_distance_mm=0), dict(noise="yes")])
def test_bad_model_parameters(kwargs):
    with pytest.raises(BTFValueError, match=next(iter(kwargs))):
        ScannerModel(**kwargs)


def test_bad_scan_arguments():
    mat = Lambert(size=(2.0, 2.0))
    m = ScannerModel(dpi=50)
    with pytest.raises(BTFValueError, match="rotation_index"):
        scan(mat, 4, m, seed=0)
    with pytest.raises(BTFValueError, match="rotation_index"):
        scan(mat, True, m, seed=0)
    with pytest.raises(BTFValueError, match="seed"):
        scan(mat, 0, m, seed=-1)
    with pytest.raises(BTFValueError, match="size_mm"):
        scan(Lambert(size=(-2.0, 2.0)), 0, m, seed=0)
    with pytest.raises(BTFValueError, match="margin_mm"):
        scan(mat, 0, m, seed=0, margin_mm=-1)
    with pytest.raises(BTFValueError, match="amplitude"):
        Warp(amplitude_mm=2.0, min_wavelength_mm=5.0)
    with pytest.raises(BTFValueError, match="rotation_deg"):
        Misregistration(rotation_deg=-1)

    class Bad(Lambert):
        def evaluate(self, u, v, light, view):
            return np.zeros((u.size, 4))
    with pytest.raises(BTFValueError, match="shape"):
        scan(Bad(size=(2.0, 2.0)), 0, m, seed=0)
    with pytest.raises(BTFCancelled):
        scan(mat, 0, m, seed=0, cancel=lambda: True)
    with pytest.raises(BTFValueError, match="dpi"):
        write_scan_tiff("x.tif", np.zeros((2, 2, 3)))
    with pytest.raises(BTFValueError, match="reflectances"):
        colorchecker_scan(m, seed=0, reflectances=(0.5, 1.5))
