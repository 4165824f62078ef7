"""The reference renderer: closed-form radiance of a Lambertian cylinder, the local frame and
texture orientation, metadata, the ground truth and the command."""

import argparse
import json
import math
import warnings

import numpy as np
import pytest

from btf_core.errors import BTFError, BTFValueError
from btf_core.files import write
from btf_core.imageio import read_image
from btf_core.model import CompressedBTF, Factor
from btf_core.cli.render import add_parsers, cmd_render
from btf_core.render import (Scene, coverage, grid_texel_to_mm, preview_exposure,
                             render_btf, render_function, render_truth, truth_texel_mapping, write_render)
from btf_core.sampling import dome1, small_sampling

RHO = np.array([0.8, 0.5, 0.2])


def lambertian_btf(sampling, rho=RHO, size=(16, 16), ppmm=2.5, cosine_flag=False, texture=None):
    """A DFMF RGB BTF (k = 1, float32) whose stored values are ``rho / pi * cos(theta_light)`` times
    ``texture`` (H, W, 3) (default 1): the Bonn convention, values including the cosine. With
    ``cosine_flag`` decoding divides the sampled lights' cosine out, giving exactly rho / pi."""
    w, h = size
    cos_l = np.tile(np.cos(sampling.theta), sampling.count)  # row = view * n_lights + light
    tex = np.ones((h, w, 3)) if texture is None else np.asarray(texture, np.float64)
    factors = [Factor((rho[c] / np.pi * cos_l)[:, None].astype(np.float32),
                      tex[:, :, c].reshape(-1, 1).astype(np.float32), np.ones(1, np.float32)) for c in range(3)]
    return CompressedBTF("dfmf", factors, w, h, sampling, sampling, colour_model=0, cosine_flag=cosine_flag,
                         ppmm=ppmm)


def closed_form(scene, rho=RHO):
    """Independent expected image (H, W, 3) at pixel centres and the hit mask (H, W): the pinhole
    rays, the textbook ray-cylinder intersection and rho / pi * max(0, n . l) * I / d^2."""
    W, H = scene.width_px, scene.height_px
    cam = np.array(scene.camera_position_mm)
    fwd = np.array(scene.camera_look_at_mm) - cam
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    t = math.tan(math.radians(scene.fov_deg) / 2)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = (fwd + ((2 * jj / W - 1) * t * W / H)[..., None] * right + ((1 - 2 * ii / H) * t)[..., None] * up)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (cam[0] * d[..., 0] + cam[1] * d[..., 1])
    c = cam[0] ** 2 + cam[1] ** 2 - scene.radius_mm ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        tt = (-b - np.sqrt(disc)) / (2 * a)
    p = cam + tt[..., None] * d
    hit = (disc >= 0) & (tt > 0) & (np.abs(p[..., 2]) <= scene.height_mm / 2)
    n = p * [1, 1, 0]
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-300
    L = np.array(scene.light_position_mm) - p
    d2 = np.sum(L * L, axis=-1)
    cos = np.maximum(0.0, np.sum(n * L, axis=-1) / np.sqrt(d2))
    img = np.where(hit[..., None], rho / np.pi * (cos * scene.light_intensity / d2)[..., None], scene.background)
    return img, hit, np.where(hit, cos, 0.0)


@pytest.fixture(scope="module")
def scene():
    return Scene.default_for(6.4, 6.4, size=(96, 128))


# ---- Lambertian closed form ----------------------------------------------------------------

def test_lambertian_exact_with_cosine_flag(scene):
    """Decoding divides the cosine out and the renderer multiplies the true one back: exact."""
    img = render_btf(lambertian_btf(small_sampling(2), cosine_flag=True), scene)
    exp, hit, cos = closed_form(scene)
    assert img.shape == (128, 96, 3) and img.dtype == np.float32
    assert hit.sum() > 1500 and (cos > 0.5).sum() > 500
    agree = (coverage(scene) > 0.5) == hit
    assert (~agree).sum() <= 2  # silhouette round-off only
    np.testing.assert_allclose(img[agree], exp[agree], rtol=1e-5, atol=1e-6)
    assert np.all(img[hit & (cos == 0)] == 0)  # the cylinder's own shadow
    assert np.all(img[~hit & agree] == np.float32(scene.background))


def test_lambertian_interpolated_cosine(scene):
    """Without the flag the cosine itself is interpolated over Dome I: a few per cent off."""
    img = render_btf(lambertian_btf(dome1()), scene)
    exp, hit, cos = closed_form(scene)
    agree = (coverage(scene) > 0.5) == hit
    inside = hit & agree & (cos > math.cos(math.radians(70)))  # within the sampled 75 deg
    rel = np.abs(img[inside] - exp[inside]) / exp[inside]
    assert inside.sum() > 500 and rel.max() < 0.03 and np.median(rel) < 0.01
    assert np.all(img[hit & agree & (cos == 0)] == 0)


def test_beyond_the_outer_ring_the_cosine_follows_the_light(scene):
    """Past Dome I's 75 deg ring, "clamp" holds the ring's value (cosine included) up to the
    horizon and then drops to 0; "cosine" (the default) holds the BRDF and follows the light's
    cosine, as the closed form does; inside the ring the two are the same."""
    btf = lambertian_btf(dome1())
    clamp, cosine = render_btf(btf, scene, beyond="clamp"), render_btf(btf, scene)
    exp, hit, cos = closed_form(scene)
    agree = hit & (coverage(scene) > 0.5)
    inside, grazing = agree & (cos > math.cos(math.radians(70))), agree & (cos > 0) & (cos < math.cos(math.radians(80)))
    assert grazing.sum() > 50
    np.testing.assert_array_equal(cosine[inside], clamp[inside])
    rel = lambda img: np.abs(img[grazing] - exp[grazing]) / exp[grazing]
    assert rel(cosine).max() < 0.03 and np.median(rel(clamp)) > 0.5  # clamp: the ring's cos(75) for cos(85)
    assert np.all(cosine[agree & (cos == 0)] == 0)
    # with the cosine flag, decoding divides the sampled cosine out and the renderer multiplies
    # the true one in: the modes agree
    flagged = lambertian_btf(dome1(), cosine_flag=True)
    np.testing.assert_array_equal(render_btf(flagged, scene), render_btf(flagged, scene, beyond="clamp"))
    with pytest.raises(BTFValueError, match="beyond"):
        btf.decode_at([0.0], [0.0], [[0, 0, 1.0]], [[0, 0, 1.0]], beyond="extrapolate")


def test_supersampling_averages_the_rays(scene):
    """4 x 4 rays per pixel: the mean of the closed form over the sub-pixel grid."""
    sc = scene.with_(width_px=24, height_px=32, samples=4)
    img = render_btf(lambertian_btf(small_sampling(1), cosine_flag=True), sc)
    fine, _, _ = closed_form(sc.with_(width_px=96, height_px=128, samples=1))
    exp = fine.reshape(32, 4, 24, 4, 3).mean(axis=(1, 3))
    # a sub-ray on the silhouette may hit in one and miss in the other: at most 1/16 of a pixel.
    err = np.abs(img - exp).max(axis=2)
    assert np.median(err) < 1e-6 and err.max() < 1.1 * exp.max() / 16
    cov = coverage(sc)
    assert np.any((cov > 0) & (cov < 1)) and set(np.unique(cov * 16)) <= set(range(17))


# ---- frame and texture orientation ----------------------------------------------------------

def _frame_probe(u, v, L, V):
    return np.stack([L[:, 0], L[:, 1], V[:, 0]], axis=1)


def test_local_frame_with_light_at_the_camera(scene):
    """x = image right, y = up: with the light at the camera, points left of the centre see it
    towards +x, points above mid-height see it towards -y; the view direction likewise."""
    sc = scene.with_(light_position_mm=scene.camera_position_mm, light_intensity=1.0, background=0.0)
    img = render_function(_frame_probe, sc, 16, 16, 0.4)
    _, hit, _ = closed_form(sc)
    lit = hit & (coverage(sc) == 1)
    cols = np.arange(sc.width_px)[None, :] + 0.5
    rows = np.arange(sc.height_px)[:, None] + 0.5
    left, right = lit & (cols < sc.width_px / 2 - 1), lit & (cols > sc.width_px / 2 + 1)
    top, bottom = lit & (rows < sc.height_px / 2 - 1), lit & (rows > sc.height_px / 2 + 1)
    assert left.sum() > 200 and right.sum() > 200
    assert np.all(img[left, 0] > 0) and np.all(img[right, 0] < 0)  # light x
    assert np.all(img[left, 2] > 0) and np.all(img[right, 2] < 0)  # view x
    assert np.all(img[top, 1] < 0) and np.all(img[bottom, 1] > 0)  # light y


def test_light_on_the_left_lights_the_left(scene):
    """The default light (45 deg to the camera's left, 30 deg up) comes from the image's upper left."""
    assert scene.light_azimuth_deg == pytest.approx(45) and scene.light_elevation_deg == pytest.approx(30)
    sc = scene.with_(background=0.0)
    img = render_btf(lambertian_btf(small_sampling(1), cosine_flag=True), sc)
    lum = img.mean(axis=2)
    half = sc.width_px // 2
    assert lum[:, :half].sum() > 2 * lum[:, half:].sum()
    probe = render_function(_frame_probe, sc, 16, 16, 0.4)
    _, hit, cos = closed_form(sc)
    centre = hit[:, half - 1] & (cos[:, half - 1] > 0)
    assert centre.sum() > 50 and np.all(probe[centre, half - 1, 0] < 0)  # towards the left: -x
    assert np.all(probe[centre, half - 1, 1] > 0)  # from above: +y


def test_texture_coordinates_run_right_and_down(scene):
    """u increases to the right, v downwards (row 0 at the top), the centre faces u = W / 2."""
    W, H, p = 16, 16, 0.4  # 6.4 mm: the default scene wraps it round once
    tc = render_function(lambda u, v, L, V: np.stack([u, v, np.ones_like(u)], axis=1),
                         scene.with_(light_position_mm=scene.camera_position_mm, light_intensity=1.0),
                         W, H, p)
    _, hit, _ = closed_form(scene)
    uv = tc[:, :, :2] / tc[:, :, 2:3]  # the light at the camera lights every visible point
    mid_row, mid_col = scene.height_px // 2, scene.width_px // 2
    row = hit[mid_row] & (coverage(scene)[mid_row] == 1)
    u_row = uv[mid_row, row, 0]
    assert np.all(np.diff(u_row) > 0) and u_row[0] > 0 and u_row[-1] < W - 1
    assert np.interp(mid_col, np.nonzero(row)[0] + 0.5, u_row) == pytest.approx(W / 2 - 0.5, abs=0.3)
    col = hit[:, mid_col]
    v_col = uv[col, mid_col, 1]
    assert np.all(np.diff(v_col) > 0) and v_col[0] < -0.3 and v_col[-1] > H - 0.7  # top edge to bottom edge


def test_btf_texture_orientation(scene):
    """Through decode_at: a BTF bright in its top rows and left columns is bright at the top and
    on the left of the cylinder's front."""
    W, H, p = 16, 16, 0.4
    tex = np.ones((H, W, 3))
    tex[:, :, 0] = (np.arange(W) < W // 2)[None, :]  # R: left half of the texture
    tex[:, :, 1] = (np.arange(H) < H // 4)[:, None]  # G: top quarter
    btf = lambertian_btf(small_sampling(1), rho=np.ones(3), size=(W, H), ppmm=1 / p, cosine_flag=True,
                         texture=tex)
    img = render_btf(btf, scene)
    uv = render_function(lambda u, v, L, V: np.stack([u, v, np.ones_like(u)], axis=1),
                         scene.with_(light_intensity=1.0, background=0.0), W, H, p)
    uv = uv[:, :, :2] / np.where(uv[:, :, 2:3] > 0, uv[:, :, 2:3], np.nan)
    lit = (img[:, :, 2] > 1e-3) & (coverage(scene) == 1) & np.isfinite(uv[:, :, 0])
    u, v = uv[:, :, 0], uv[:, :, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        r, g = img[:, :, 0] / img[:, :, 2], img[:, :, 1] / img[:, :, 2]
    sel = lambda m: lit & m
    for m in (sel((u > 0.5) & (u < W / 2 - 1.5)), sel((u > W / 2 + 0.5) & (u < W - 1.5)),
              sel((v > 0.5) & (v < H / 4 - 1.5)), sel((v > H / 4 + 0.5) & (v < H - 1.5))):
        assert m.sum() > 20
    np.testing.assert_allclose(r[sel((u > 0.5) & (u < W / 2 - 1.5))], 1, atol=1e-5)
    np.testing.assert_allclose(r[sel((u > W / 2 + 0.5) & (u < W - 1.5))], 0, atol=1e-5)
    np.testing.assert_allclose(g[sel((v > 0.5) & (v < H / 4 - 1.5))], 1, atol=1e-5)
    np.testing.assert_allclose(g[sel((v > H / 4 + 0.5) & (v < H - 1.5))], 0, atol=1e-5)
    # in image terms: the cylinder's top eighth (the middle of the texture's top quarter) is green,
    # its bottom eighth is not
    rows = np.nonzero(lit.any(axis=1))[0]
    top, bottom = rows[rows.size // 8], rows[-rows.size // 8]
    assert g[top, lit[top]].min() > 0.99 and g[bottom, lit[bottom]].max() < 0.01


# ---- scene, metadata, output -----------------------------------------------------------------

def test_default_scene_frames_the_cylinder():
    sc = Scene.default_for(25.6, 25.6, size=(64, 64))
    assert sc.radius_mm == pytest.approx(25.6 / (2 * math.pi)) and sc.height_mm == 25.6
    cov = coverage(sc) > 0
    assert cov.any() and not (cov[0].any() or cov[-1].any() or cov[:, 0].any() or cov[:, -1].any())
    rows = np.nonzero(cov.any(axis=1))[0]
    assert rows.size > 0.75 * 64  # the cylinder fills most of the height
    assert sc.light_intensity == pytest.approx(math.pi * sum(x * x for x in sc.light_position_mm))
    assert Scene.from_json(sc.to_json()) == sc


def test_scene_errors():
    sc = Scene.default_for(6.4, 6.4, size=(8, 8))
    with pytest.raises(BTFValueError, match="inside the cylinder"):
        sc.with_(camera_position_mm=(0.5, 0, 0))
    with pytest.raises(BTFValueError, match="non-vertical"):
        sc.with_(camera_look_at_mm=(sc.camera_position_mm[0], 0, -5))
    with pytest.raises(BTFValueError, match="width_px"):
        sc.with_(width_px=0)
    with pytest.raises(BTFValueError, match="unknown fields"):
        Scene.from_json(json.dumps({**sc.to_dict(), "spot": 1}))
    btf = lambertian_btf(small_sampling(0), ppmm=0.0)
    with pytest.raises(BTFValueError, match="no texel pitch"):
        render_btf(btf, sc)


def test_write_render_metadata_round_trip(tmp_path, scene):
    sc = scene.with_(width_px=32, height_px=40)
    img = render_btf(lambertian_btf(small_sampling(1), cosine_flag=True), sc)
    exr, png, exposure = write_render(img, tmp_path / "out" / "cyl.exr", sc,
                                      texture={"width_texels": 16, "height_texels": 16, "pitch_mm": 0.4},
                                      extra={"source": "lambert"})
    assert exr.is_file() and png == tmp_path / "out" / "cyl.png" and png.is_file()
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]
    back, attrs = read_image(exr)
    np.testing.assert_array_equal(back, img)  # float EXR: bit-exact
    assert attrs["oiio:format"] == "float"
    assert Scene.from_json(attrs["render:scene"]) == sc
    assert attrs["render:cylinder_radius_mm"] == pytest.approx(sc.radius_mm)
    assert attrs["render:camera_fov_deg"] == pytest.approx(sc.fov_deg)
    cam = [float(x) for x in attrs["render:camera_position_mm"].split(",")]
    np.testing.assert_allclose(cam, sc.camera_position_mm, atol=1e-6)
    light = [float(x) for x in attrs["render:light_position_mm"].split(",")]
    np.testing.assert_allclose(light, sc.light_position_mm, atol=1e-6)
    assert attrs["render:light_intensity"] == pytest.approx(sc.light_intensity, rel=1e-6)
    assert attrs["render:light_elevation_deg"] == pytest.approx(30, abs=1e-4)
    assert attrs["render:texels_per_mm"] == pytest.approx(2.5)
    assert attrs["render:texture_repeats_around"] == pytest.approx(1.0, rel=1e-6)
    assert attrs["render:source"] == "lambert"
    prev, pattrs = read_image(png)
    assert prev.shape == (40, 32, 3) and pattrs["oiio:format"] == "uint8"
    assert Scene.from_json(pattrs["render:scene"]) == sc
    # the exposure maps the 99th percentile of the lit pixels to 0.8
    lit = (coverage(sc) >= 0.5) & (img.max(axis=2) > 0)
    assert exposure * np.percentile(img.max(axis=2)[lit], 99) == pytest.approx(0.8)
    assert exposure == pytest.approx(preview_exposure(img, sc))
    with pytest.raises(BTFValueError, match="expected an .exr"):
        write_render(img, tmp_path / "x.png", sc)


def test_grid_texel_to_mm_is_exact_for_an_affine_grid():
    jj, ii = np.meshgrid(np.arange(7.0), np.arange(5.0))
    f = lambda x, y: (1.0 + 0.1 * x - 0.02 * y, 2.0 + 0.03 * x + 0.1 * y)
    m = grid_texel_to_mm(*f(jj, ii))
    u = np.array([-0.5, 0.0, 2.3, 6.49, 5.9])
    v = np.array([-0.5, 4.49, 1.7, 0.2, 3.3])
    np.testing.assert_allclose(np.stack(m(u, v)), np.stack(f(u, v)), atol=1e-12)


# ---- ground truth and command ----------------------------------------------------------------

def _shading_residual(img, mask):
    """Luminance divided by its column mean over ``mask``: the texture, without the cylinder's shading."""
    lum = np.where(mask, img.mean(axis=2), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return (lum / np.nanmean(lum, axis=0, keepdims=True))[mask]


def test_render_truth_of_the_capture(capture):
    from btf_core.files import read
    from btf_core.synth.truth import load_truth
    truth = load_truth(capture)
    w, h = truth.size
    sc = Scene.default_for(w * truth.pitch_mm, h * truth.pitch_mm, size=(32, 48))
    img = render_truth(truth, sc)
    cov = coverage(sc)
    assert img.shape == (48, 32, 3) and np.all(np.isfinite(img)) and img.min() >= 0
    assert np.all(img[cov == 0] == np.float32(sc.background))
    assert (img[cov == 1].max(axis=1) > 2 * sc.background).sum() > 50  # a lit cylinder

    # the sample BTF and the truth of the patch it was measured from agree in their texture
    btf = read(capture / "sample.btf")
    sc = Scene.default_for(btf.width * btf.pitch_mm, btf.height * btf.pitch_mm, size=(48, 64))
    mapping, how = truth_texel_mapping(truth, btf.width, btf.height)
    assert how == "sample"
    a = render_btf(btf, sc)
    b = render_truth(truth, sc, texel_to_mm=mapping, width_texels=btf.width, height_texels=btf.height)
    mask = (coverage(sc) == 1) & (a.mean(axis=2) > 1e-2) & (b.mean(axis=2) > 1e-2)
    assert mask.sum() > 300
    assert 0.8 < a[mask].mean() / b[mask].mean() < 1.25
    assert np.corrcoef(_shading_residual(a, mask), _shading_residual(b, mask))[0, 1] > 0.6


def _parser():
    p = argparse.ArgumentParser(prog="btf")
    sub = p.add_subparsers(dest="command", required=True)
    add_parsers(sub)
    return p


def test_cmd_render_btf_and_truth(tmp_path, capture, capsys):
    out = tmp_path / "r" / "cyl.exr"
    args = _parser().parse_args(["render", str(capture / "sample.btf"), "-o", str(out), "--size", "24x32",
                                 "--truth", str(capture), "--light-azimuth", "-30", "--radius", "2"])
    assert cmd_render(args) == 0
    for name in ("cyl.exr", "cyl.png", "cyl_truth.exr", "cyl_truth.png"):
        assert (tmp_path / "r" / name).is_file()
    img, attrs = read_image(out)
    timg, tattrs = read_image(tmp_path / "r" / "cyl_truth.exr")
    assert img.shape == timg.shape == (32, 24, 3)
    sc = Scene.from_json(attrs["render:scene"])
    assert sc.radius_mm == 2.0 and sc.light_azimuth_deg == pytest.approx(-30)
    assert tattrs["render:truth_texels"] == "sample" and tattrs["render:scene"] == attrs["render:scene"]
    assert tattrs["render:preview_exposure"] == attrs["render:preview_exposure"]  # comparable previews
    assert "wrote" in capsys.readouterr().out
    assert attrs["render:beyond"] == "cosine"
    # --beyond clamp: the renderer of before, recorded as such; the image differs only past the ring
    args = _parser().parse_args(["render", str(capture / "sample.btf"), "-o", str(tmp_path / "c.exr"), "--size",
                                 "24x32", "--light-azimuth", "-30", "--radius", "2", "--beyond", "clamp",
                                 "--exposure", str(attrs["render:preview_exposure"])])
    assert cmd_render(args) == 0
    cimg, cattrs = read_image(tmp_path / "c.exr")
    assert cattrs["render:beyond"] == "clamp" and "clamp" in cattrs["render:evaluation"]
    assert not np.array_equal(cimg, img) and np.mean(cimg == img) > 0.5
    with pytest.raises(SystemExit):
        _parser().parse_args(["render", str(capture / "sample.btf"), "-o", str(out), "--beyond", "extrapolate"])

    # a scene file, and the truth alone (its whole sample)
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(sc.with_(background=0.25).to_json())
    args = _parser().parse_args(["render", "--truth", str(capture), "--scene", str(scene_file), "-o",
                                 str(tmp_path / "t.exr")])
    assert cmd_render(args) == 0
    img, attrs = read_image(tmp_path / "t.exr")
    assert img.shape == (32, 24, 3) and attrs["render:background"] == pytest.approx(0.25)
    assert attrs["render:truth_texels"] == "whole"


def test_cmd_render_errors(tmp_path, capture):
    with pytest.raises(BTFValueError, match="give a BTF file"):
        cmd_render(_parser().parse_args(["render", "-o", str(tmp_path / "x.exr")]))
    with pytest.raises(BTFValueError, match="expected an .exr"):
        cmd_render(_parser().parse_args(["render", str(capture / "sample.btf"), "-o", str(tmp_path / "x.png")]))
    nopitch = tmp_path / "nopitch.btf"
    write(lambertian_btf(small_sampling(0), ppmm=0.0), nopitch)
    with pytest.raises(BTFValueError, match="nopitch.btf: no texel pitch"):
        cmd_render(_parser().parse_args(["render", str(nopitch), "-o", str(tmp_path / "x.exr")]))
    with pytest.raises(BTFError, match="scan set of"):
        cmd_render(_parser().parse_args(["render", str(capture / "sample.btf"), "--truth", str(capture),
                                         "--scans", str(capture / "prepared"), "--size", "8x8",
                                         "-o", str(tmp_path / "x.exr")]))
    assert not list(tmp_path.glob("x*"))
    with pytest.raises(SystemExit):
        _parser().parse_args(["render", "f.btf", "-o", "x.exr", "--size", "12"])


@pytest.mark.parametrize("size_mm", [(16.0, 16.0), (25.6, 16.0), (100.0, 5.0), (5.0, 100.0)])
def test_the_asset_preview_framing_fills_the_thumbnail(size_mm):
    from btf_core.render import Scene, coverage
    default = Scene.default_for(*size_mm, size=(48, 48))
    full = Scene.filling_for(*size_mm, size=(48, 48))
    assert coverage(default).mean() < 0.5  # the whole cylinder, with the backdrop round it
    assert coverage(full).min() == 1.0  # the material everywhere
    # the light is where the test scene has it: the irradiance at the axis is the same
    assert np.linalg.norm(full.light_position_mm) == pytest.approx(np.linalg.norm(default.light_position_mm))
    assert full.light_intensity == pytest.approx(default.light_intensity)
