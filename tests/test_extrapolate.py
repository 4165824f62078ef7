"""The extrapolation engine on ``btf synth`` data: identity on the sample's own region, better than
tiling, streaming equals in-memory, the output files, cancel, and bad input."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from btf_core.errors import BTFCancelled, BTFFormatError, BTFValueError
from btf_core.publish import verify
from btf_core.evaluate import evaluate
from btf_core.extrapolate.compare import tiling_index_map
from btf_core.extrapolate.matching import btf_images, matching_lights
from btf_core.extrapolate.engine import (ExtrapolationParams, extrapolate, read_index_map, side_paths,
                                         write_extrapolation)
from btf_core.files import read
from btf_core.imageio import read_image
from btf_core.prepare.pipeline import ScanSet, open_scanset, read_scanset
from btf_core.synth.truth import load_truth


@pytest.fixture(scope="module")
def parts(capture):
    return read(capture / "sample.btf"), read_scanset(capture / "prepared"), load_truth(capture)


@pytest.fixture(scope="module")
def result(parts):
    btf, ss, _ = parts
    return extrapolate(btf, ss, ExtrapolationParams())


def own_region_scans(btf, ss, truth) -> ScanSet:
    """The prepared scans resampled onto the sample's own texel grid: a target that *is* the sample."""
    u, v = truth.target_positions_mm(ss.record)
    h, w = u.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    A = np.stack([jj.ravel(), ii.ravel(), np.ones(h * w)], 1)
    coef, *_ = np.linalg.lstsq(A, np.stack([u.ravel(), v.ravel()], 1), rcond=None)  # (j, i, 1) -> (u, v)
    x0, y0, sw, sh = truth.sample_region
    p = truth.pitch_mm
    sy, sx = np.mgrid[0:sh, 0:sw]
    mu, mv = (x0 + sx + 0.5) * p, (y0 + sy + 0.5) * p
    M = coef[:2].T  # [u, v] = M [j, i] + coef[2]
    ji = np.linalg.solve(M, np.stack([mu.ravel() - coef[2, 0], mv.ravel() - coef[2, 1]]))
    images = [np.stack([ndimage.map_coordinates(im[..., c], [ji[1], ji[0]], order=1).reshape(sh, sw)
                        for c in range(3)], -1).astype(np.float32) for im in ss.images]
    return ScanSet(images, ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm, ss.record)


def _identity_stats(btf, index_map):
    w, h = btf.width, btf.height
    yy, xx = np.mgrid[1:h - 1, 1:w - 1]  # border texels are no candidates at R = 1
    ident = (yy * w + xx).reshape(-1)
    chosen = index_map[1:-1, 1:-1].reshape(-1)
    return ident, chosen


def test_own_images_as_target_give_the_identity(parts):
    """Target = the sample's own four BTF images with another gain per channel and 0.5 % noise:
    colour alignment, descriptors, light pairing, border handling and search must give the identity."""
    btf, ss, _ = parts
    match = matching_lights(btf, ss.lamp_azimuths_deg)
    rng = np.random.default_rng(0)
    images = [(b * np.float32([1.3, 1.2, 1.1]) * (1 + 0.005 * rng.standard_normal(b.shape))).astype(np.float32)
              for b in btf_images(btf, match)]
    theta = np.degrees(np.arccos(match.directions[:, 2]))
    phi = np.degrees(np.arctan2(match.directions[:, 1], match.directions[:, 0]))
    target = ScanSet(images, list(phi), float(theta.mean()), ss.pitch_mm, ss.record)
    for R, want in ((0, 0.95), (1, 0.99)):  # with noise, 14 values per texel leave a few look-alikes
        ident, chosen = _identity_stats(btf, extrapolate(btf, target, ExtrapolationParams(R=R)).index_map)
        assert np.mean(chosen == ident) > want, (R, np.mean(chosen == ident))


def test_own_region_scans_give_almost_the_identity(parts):
    """Target = the realistic scans of the sample's own region (line lamp at 30 deg, scanner blur and
    noise, against dome images at 22 deg): the texels chosen are the true ones or look-alikes."""
    btf, ss, truth = parts
    res = extrapolate(btf, own_region_scans(btf, ss, truth), ExtrapolationParams(R=1))
    ident, chosen = _identity_stats(btf, res.index_map)
    w = btf.width
    near = np.mean(np.maximum(abs(chosen % w - ident % w), abs(chosen // w - ident // w)) <= 1)
    assert near > 20 * 9 / btf.n_texels, near  # within one texel of the truth far more often than by chance
    # U is orthonormal, so distances of SxV rows are ABRDF distances (in the factor space)
    S = np.concatenate([np.asarray(btf.factors[c].SxV, np.float64) for c in range(3)], axis=1)
    rnd = np.random.default_rng(0).integers(0, btf.n_texels, ident.size)
    ratio = np.median(np.linalg.norm(S[chosen] - S[ident], axis=1)) / np.median(np.linalg.norm(S[rnd] - S[ident], axis=1))
    assert ratio < 0.4, ratio


def test_better_than_tiling(parts, result):
    """On a structured material the extrapolation is closer to the ground truth than the sample tiled."""
    btf, ss, truth = parts
    u, v = truth.target_positions_mm(ss.record)
    W, H = result.btf.width, result.btf.height
    tiled = btf.with_index_map(tiling_index_map(btf.width, btf.height, W, H), W, H)
    r = evaluate(btf, {"full": result.btf, "tiled": tiled}, truth, u, v, n_texels=256)
    e_full, e_tile = r["methods"]["full"], r["methods"]["tiled"]
    assert e_full["rmse"] < 0.8 * e_tile["rmse"], (e_full, e_tile)
    assert e_full["log_rmse"] < 0.8 * e_tile["log_rmse"], (e_full, e_tile)


def test_normals_descriptor_is_better_than_tiling(parts):
    btf, ss, truth = parts
    res = extrapolate(btf, ss, ExtrapolationParams(descriptor="normals"))
    u, v = truth.target_positions_mm(ss.record)
    W, H = res.btf.width, res.btf.height
    tiled = btf.with_index_map(tiling_index_map(btf.width, btf.height, W, H), W, H)
    r = evaluate(btf, {"full": res.btf, "tiled": tiled}, truth, u, v, n_texels=256)["methods"]
    assert r["full"]["rmse"] < 0.8 * r["tiled"]["rmse"]
    assert res.record["params"]["descriptor"] == "normals"


def test_streamed_from_files_in_small_bands_equals_in_memory(parts, result, capture):
    btf, ss, _ = parts
    with open_scanset(capture / "prepared") as files:
        streamed = extrapolate(btf, files, ExtrapolationParams(), band_texels=3 * ss.shape[1] + 5)
    np.testing.assert_array_equal(streamed.index_map, result.index_map)
    np.testing.assert_allclose(streamed.distance, result.distance, rtol=1e-5)


def test_progress_and_record(parts):
    btf, ss, _ = parts
    seen = []
    res = extrapolate(btf, ss, ExtrapolationParams(R=0), progress=lambda d, t: seen.append((d, t)))
    assert seen[-1][0] == seen[-1][1] and all(a[0] <= b[0] for a, b in zip(seen, seen[1:]))
    r = res.record
    assert r["search"]["method"] == "kdtree" and r["dimension"] == 14
    assert len(r["matching_lights"]["lights"]) == 4
    assert max(r["matching_lights"]["angular_error_deg"]) < 5
    json.dumps(r)


def test_output_files(result, parts, tmp_path):
    btf, ss, _ = parts
    out = tmp_path / "full.btf"
    paths = write_extrapolation(result, out)
    full = read(out)
    assert (full.width, full.height) == ss.shape[::-1] and full.index_map is None
    assert full.ppmm == btf.ppmm and full.colour_model == btf.colour_model and full.ks == btf.ks
    im = result.index_map.reshape(-1)
    for c in range(3):  # U unchanged; all three channels' SxV rows from the same sample texel
        np.testing.assert_array_equal(np.asarray(full.factors[c].U), np.asarray(btf.factors[c].U))
        np.testing.assert_array_equal(np.asarray(full.factors[c].SxV), np.asarray(btf.factors[c].SxV)[im])
    np.testing.assert_array_equal(read_index_map(paths["index"], btf.width), result.index_map)
    rec = json.loads(paths["record"].read_text())
    assert rec["output"]["index_map"] == paths["index"].name
    # the pictures to look at: the source's column and row across 0..255, the distance in grey
    view, _ = read_image(paths["index_view"])
    col, row = result.index_map % btf.width, result.index_map // btf.width
    np.testing.assert_allclose(view[..., 0] * 255, col * 255 / (btf.width - 1), atol=0.51)
    np.testing.assert_allclose(view[..., 1] * 255, row * 255 / (btf.height - 1), atol=0.51)
    assert view[..., 0].max() - view[..., 0].min() > 0.5  # visible, not the near-black 16-bit map
    dist, _ = read_image(paths["distance_view"])
    white = rec["output"]["distance_view_white"]
    np.testing.assert_allclose(dist[..., 0], np.clip(result.distance / white, 0, 1), atol=0.51 / 255)
    # an independent Bonn reader reads it, with the same values
    from pysmtb.btf import read_ubo_btf_dfmf
    meta, data = read_ubo_btf_dfmf(str(out))
    assert (meta.width, meta.height) == (full.width, full.height) and meta.ppmm == pytest.approx(btf.ppmm)
    for c in range(3):
        np.testing.assert_array_equal(data.SxV[c], np.asarray(btf.factors[c].SxV)[im])
    native = tmp_path / "full.btfn"
    write_extrapolation(result, native, format="native")
    nb = read(native)
    assert nb.index_map is not None
    np.testing.assert_allclose(nb.decode_image(3, 0), full.decode_image(3, 0), rtol=1e-6)


def test_cancel_leaves_nothing(parts, result, tmp_path):
    btf, ss, _ = parts
    calls = []

    def cancel_after(n):
        return lambda: calls.append(1) or len(calls) > n

    with pytest.raises(BTFCancelled):
        extrapolate(btf, ss, ExtrapolationParams(), cancel=cancel_after(3))
    out = tmp_path / "full.btf"
    calls.clear()
    with pytest.raises(BTFCancelled):
        write_extrapolation(result, out, cancel=cancel_after(0))
    assert list(tmp_path.iterdir()) == []
    # an existing output survives a cancelled rewrite
    write_extrapolation(result, out)
    before = out.read_bytes()
    calls.clear()
    with pytest.raises(BTFCancelled):
        write_extrapolation(result, out, cancel=cancel_after(0))
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == \
        sorted(p.name for p in [out, *side_paths(out).values()])
    assert verify(tmp_path, "full").state == "complete"


def test_bad_input(parts):
    btf, ss, _ = parts
    with pytest.raises(BTFValueError, match="pitch 0.2 mm"):
        extrapolate(btf, replace(ss, pitch_mm=0.2))
    with pytest.raises(BTFValueError, match="frame"):
        extrapolate(btf, replace(ss, record={**ss.record, "frame": "scan 2's image frame, mirrored"}))
    rot = np.tile(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32), (1, 1, 1))
    with pytest.raises(BTFValueError, match="local frames"):
        extrapolate(replace(btf, header=replace(btf.header, rotations=rot)), ss)
    with pytest.raises(BTFValueError, match="ws = 0 and wc = 0"):
        extrapolate(btf, ss, ExtrapolationParams(ws=0, wc=0))
    with pytest.raises(BTFValueError, match="no sample texel has a full window"):
        extrapolate(btf, ss, ExtrapolationParams(R=24))
    with pytest.raises(BTFValueError, match="R = -1"):
        extrapolate(btf, ss, ExtrapolationParams(R=-1))
    with pytest.raises(BTFValueError, match="theta"):
        extrapolate(btf, ss, ExtrapolationParams(theta_deg=95))
    with pytest.raises(BTFValueError, match="expected four .H, W, 3. images of one size"):
        extrapolate(btf, replace(ss, images=ss.images[:3] + [ss.images[3][:-1]]))
    with pytest.raises(BTFValueError, match="no texel pitch"):
        extrapolate(replace(btf, ppmm=0.0), ss)


def test_cli(capture, tmp_path):
    out = tmp_path / "out" / "full.btf"
    cmd = [sys.executable, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"),
           "--scans", str(capture / "prepared"), "-R", "0", "--wc", "5", "-o", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "kdtree" in r.stdout and out.exists() and side_paths(out)["index"].exists()
    rec = json.loads(side_paths(out)["record"].read_text())
    assert rec["params"]["wc"] == 5 and rec["params"]["R"] == 0
    # a k mismatch in the sample file: a clear error naming the file, nothing written
    bad = tmp_path / "bad.btf"
    data = bytearray((capture / "sample.btf").read_bytes())
    btf = read(capture / "sample.btf")
    sxv_bytes = btf.n_texels * btf.ks[0] * 2
    u_bytes = btf.n_rows * btf.ks[0] * 2
    bad.write_bytes(bytes(data[:len(data) - sxv_bytes - u_bytes // 2]))
    out2 = tmp_path / "out2.btf"
    r = subprocess.run([*cmd[:5], str(bad), *cmd[6:-1], str(out2)], capture_output=True, text=True)
    assert r.returncode == 2 and str(bad) in r.stderr and not out2.exists()
    r = subprocess.run([*cmd[:-2], "-o", str(tmp_path / "x.btf"), "--ws", "0", "--wc", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "ws = 0 and wc = 0" in r.stderr
    r = subprocess.run([*cmd[:7], str(tmp_path), *cmd[8:]], capture_output=True, text=True)
    assert r.returncode == 2 and "scanset.json" in r.stderr


def test_fmf_sample_writes_fmf(tmp_path):
    """A sample stored as FMF (one factor, channels interleaved in U) extrapolates to an FMF file whose
    single SxV has the chosen sample rows; any scan set of arrays is accepted."""
    from btf_core import Factor
    from conftest import random_btf
    btf = random_btf(width=12, height=10, ks=(6,), level=2, layout="fmf", dtype=np.float32)
    f = btf.factors[0]
    btf = replace(btf, factors=[Factor(np.abs(f.U), np.abs(f.SxV), f.S)])  # positive RGB values
    rng = np.random.default_rng(0)
    images = [rng.uniform(0.1, 0.6, (9, 14, 3)).astype(np.float32) for _ in range(4)]
    scans = ScanSet(images, [90.0, 0.0, -90.0, 180.0], 30.0, btf.pitch_mm)
    res = extrapolate(btf, scans, ExtrapolationParams(R=1))
    assert res.index_map.shape == (9, 14)
    out = tmp_path / "full.btf"
    write_extrapolation(res, out, format="fmf")
    full = read(out)
    assert full.layout == "fmf" and (full.width, full.height) == (14, 9)
    want = np.asarray(btf.factors[0].SxV)[res.index_map.reshape(-1)].astype(np.float16)  # Bonn files: half floats
    np.testing.assert_array_equal(np.asarray(full.factors[0].SxV), want)
    with pytest.raises(BTFValueError, match="FMF"):
        write_extrapolation(res, tmp_path / "x.btf", format="dfmf")
    assert not (tmp_path / "x.btf").exists() and not side_paths(tmp_path / "x.btf")["index"].exists()
