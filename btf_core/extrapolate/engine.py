"""``btf extrapolate``: the BTF of the whole sample from a sample BTF and a prepared scan set
(docs/method.md sections 4-7).

The result keeps the sample's eigen-ABRDFs ``U`` and copies, for every target texel, the
eigentexture row of the sample texel whose constraint vector is nearest (eq. 16). It is held as the
sample plus an integer index map (:meth:`CompressedBTF.with_index_map`), which every writer
materialises tile by tile.

Everything on the target side runs in bands of rows: colour statistics, descriptor statistics and
the search each stream over the scans, so memory stays bounded by the band size, the sample and the
index map, whatever the target size.

Example (arrays; the Blender panel drives the same function)::

    from btf_core.files import read
    from btf_core.prepare.pipeline import open_scanset
    result = extrapolate(read("sample.btf"), open_scanset("prepared"), ExtrapolationParams(R=1))
    write_extrapolation(result, "full.btf")
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import BTFCancelled, BTFValueError
from ..params import ExtrapolationParams  # noqa: F401 (the engine's parameters; declared with the others)
from ..util import one_blas_thread
from . import constraints as con
from . import descriptors as desc
from .matching import btf_images, colour_factors, matching_lights
from .search import NearestSearch

BAND_TEXELS = 1 << 16
PITCH_TOLERANCE = 0.005  # relative; scan sets store the pitch they were resampled to


@dataclass
class Extrapolation:
    """The result of :func:`extrapolate`.

    btf : the extrapolated BTF (target size), the sample's factors plus ``index_map``.
    index_map : (H, W) int32, the sample texel (row-major index) each target texel copies.
    distance : (H, W) float32, Euclidean distance of the constraint vectors matched (a confidence).
    record : parameters, matched lights, colour factors, statistics, search method and timings.
    tile_source : with ``tileable``, :attr:`.tiling.TilePlan.source` (where each tile texel lies in the
        extrapolation before it was made a tile), for :func:`.tiling.measure_seams`; else None.
    """

    btf: object
    index_map: np.ndarray
    distance: np.ndarray
    record: dict
    tile_source: np.ndarray | None = None


def check_compatible(btf, scans, params: ExtrapolationParams) -> None:
    """Clear errors for a BTF and a scan set that cannot be matched."""
    if btf.n_channels != 3:
        raise BTFValueError(f"{btf.source or 'BTF'}: {btf.n_channels} channels; expected 3 (RGB) to match RGB scans")
    if btf.pitch_mm is None:
        raise BTFValueError(f"{btf.source or 'BTF'}: no texel pitch (ppmm = 0); cannot check it against the scans'")
    if abs(scans.pitch_mm - btf.pitch_mm) > PITCH_TOLERANCE * btf.pitch_mm:
        raise BTFValueError(f"scan set pitch {scans.pitch_mm:g} mm but {btf.source or 'the BTF'} has "
                            f"{btf.pitch_mm:g} mm; expected the same (prepare the scans with this BTF)")
    rec = getattr(scans, "record", {}) or {}
    frame = rec.get("frame")
    if frame is not None and not str(frame).startswith("scan 0's image frame"):
        raise BTFValueError(f"scan set frame {frame!r}; expected scan 0's image frame (x right, y up), "
                            "which is the BTF's texel frame")
    rot = np.asarray(btf.header.rotations)
    if rot.size and not np.allclose(rot, np.eye(3)[None], atol=1e-6):
        raise BTFValueError(f"{btf.source or 'BTF'}: {rot.shape[0]} non-identity local frames (rotations); "
                            "expected none: the scans' frame must be the BTF's texel frame")
    if len(scans.lamp_azimuths_deg) != 4:
        raise BTFValueError(f"{len(scans.lamp_azimuths_deg)} lamp azimuths; expected four")
    images = getattr(scans, "images", None)
    if images is not None:
        shapes = [np.shape(im) for im in images]
        if len(shapes) != 4 or any(len(sh) != 3 or sh[2] < 3 or sh[:2] != shapes[0][:2] for sh in shapes):
            raise BTFValueError(f"scan images of shapes {shapes}; expected four (H, W, 3) images of one size")
    n_cand = len(con.sample_candidates(btf.width, btf.height, int(params.R)))
    if params.blend is not None and params.blend > n_cand:
        raise BTFValueError(f"blend K = {params.blend} but only {n_cand} sample texels are candidates at R = "
                            f"{params.R}; expected K <= {n_cand}")


@one_blas_thread
def extrapolate(btf, scans, params: ExtrapolationParams | None = None, *, progress=None, cancel=None,
                log=None, band_texels: int = BAND_TEXELS, calibration=None, appearance=None,
                bands=None) -> Extrapolation:
    """Extrapolate ``btf`` (the sample) to the whole sample seen by ``scans``.

    Parameters
    ----------
    btf : :class:`~btf_core.model.CompressedBTF`, the measured sample (RGB, with a pitch).
    scans : a :class:`~btf_core.prepare.pipeline.ScanSet` (in memory) or a scan set opened with
        :func:`~btf_core.prepare.pipeline.open_scanset` (read in bands): four (H, W, 3) linear
        images at the BTF's pitch, with ``lamp_azimuths_deg``, ``lamp_angle_deg`` and ``pitch_mm``.
    params : :class:`ExtrapolationParams`.
    progress : optional ``progress(done, total)`` callback (rows of the target over the passes).
    cancel : optional callable; when it returns True the run stops with :class:`BTFCancelled`.
    log : optional callable taking one line of text.
    band_texels : target texels per band (memory per band is about 600 bytes per texel at R = 1).
    calibration : optional :class:`~.calibrate.Calibration` fitted on the overlap: the sample's images
        are blurred by its ``blur_sigma`` before the constraint vectors are built, each scan gets its
        own colour transform instead of the mean ratio of eq. 3-5, and, where its descriptor model is
        "affine", the scans' raw descriptors are mapped to the sample's and standardised with the
        sample's statistics. None: the paper's method, exactly.
    appearance : optional :class:`~.appearance.AppearanceModel` learned on the overlap (``--auto``):
        the search runs on the joined vectors ``[gamma a, v]``, the sample texels' appearance features
        beside their constraint vectors against what the scans predict of them. It needs
        ``params.appearance_weight`` > 0 (and that needs the model).
    bands : how pass 3 runs: ``bands(work, scans, ranges)`` yields a :class:`BandResult` for every
        ``(y0, y1)`` of ``ranges``, in any order, from :meth:`BandWork.run` (:func:`local_bands`, the
        default, runs them here one after another; :func:`btf_core.cluster.band_runner` as tasks of a
        Dask cluster). The result does not depend on where the bands ran, nor on BLAS's threads
        (:func:`~btf_core.util.one_blas_thread`).
    """
    p = params or ExtrapolationParams()
    p.validate()
    check_compatible(btf, scans, p)
    if bool(p.appearance_weight) != (appearance is not None and appearance.weight > 0):
        raise BTFValueError(f"appearance weight {p.appearance_weight} with {'a' if appearance else 'no'} learned "
                            "model; expected --auto to learn the term on the overlap (--appearance-weight > 0 "
                            "needs --auto), or 0")
    R = int(p.R)
    H, W = scans.shape
    band = max(1, band_texels // W)
    timings = {}
    total = 3 * H
    done = [0]

    def tick(n, what=None):
        if cancel is not None and cancel():
            raise BTFCancelled("extrapolation cancelled")
        done[0] += n
        if progress is not None:
            progress(min(done[0], total), total)
        if log is not None and what:
            log(what)

    # 1. BTF side: the four images, colour means, descriptors, constraint vectors, the index
    t0 = time.perf_counter()
    match = matching_lights(btf, scans.lamp_azimuths_deg, p.theta_deg)
    B = btf_images(btf, match)
    btf_means = np.mean([b.reshape(-1, 3).astype(np.float64).mean(axis=0) for b in B], axis=0)
    if calibration is not None:
        B = calibration.btf_images(B)
    timings["btf_images_s"] = time.perf_counter() - t0
    tick(0, f"BTF images: view {match.view}, lights {list(match.lights)}")

    # 2. scan side, pass 1: channel means for the colour alignment (eq. 3-5)
    t0 = time.perf_counter()
    sums = np.zeros(3)
    for y0 in range(0, H, band):
        ims = scans.rows(y0, min(H, y0 + band))
        sums += sum(im.reshape(-1, 3).astype(np.float64).sum(axis=0) for im in ims)
        tick(min(band, H - y0))
    scan_means = sums / (4.0 * H * W)
    f = colour_factors(btf_means, scan_means).astype(np.float32)
    dcal = None if calibration is None else calibration.descriptors.get(p.descriptor)
    scan_dirs = desc.light_vectors(scans.lamp_azimuths_deg, scans.lamp_angle_deg)
    side = ScanSide(p.descriptor, scan_dirs, f, calibration, dcal)

    # pass 2: descriptor statistics of the scans
    moments = desc.Moments(2)
    for y0 in range(0, H, band):
        ims = side.colour(scans.rows(y0, min(H, y0 + band)))
        moments.add(side.raw(ims))
        tick(min(band, H - y0))
    scan_stats = (moments.mean, moments.std)
    timings["scan_statistics_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    raw_b = desc.raw_surface(B, p.descriptor, match.directions)
    mb = desc.Moments(2)
    mb.add(raw_b)
    if calibration is not None and dcal is not None and dcal.model == "affine":
        scan_stats = (mb.mean, mb.std)  # the scans' descriptors are in the sample's raw units now
    d_b = desc.standardise(raw_b, mb.mean, mb.std, name=f"{btf.source or 'BTF'}: {p.descriptor} descriptor")
    features_b = con.texel_features(B, d_b, p.ws, p.wc)
    candidates = con.sample_candidates(btf.width, btf.height, R)
    vectors_b = con.sample_vectors(features_b, R)
    if appearance is not None:
        vectors_b = appearance.sample_vectors(vectors_b, candidates)
    index = NearestSearch(vectors_b, p.search, nprobe=p.nprobe, seed=p.seed)
    K = None if p.blend is None else int(p.blend)
    if K is not None:
        blended = [np.empty((H * W, fct.k), np.asarray(fct.SxV[:1]).dtype) for fct in btf.factors]
    timings["index_s"] = time.perf_counter() - t0
    tick(0, f"index: {index.method} over {vectors_b.shape[0]} sample vectors of {vectors_b.shape[1]} values")

    # 3. pass 3: target constraint vectors and the search, band by band (here, or as tasks of a
    # cluster: bands(work, scans, ranges) yields every band's result, in any order)
    work = BandWork(side, scan_stats, p.ws, p.wc, R, H, W, index, candidates, K, p.blend_bandwidth,
                    None if K is None else [fct.SxV for fct in btf.factors], appearance)
    ranges = [(y0, min(H, y0 + band)) for y0 in range(0, H, band)]
    t0 = time.perf_counter()
    index_map = np.empty((H, W), np.int32)
    distance = np.empty((H, W), np.float32)
    t_vec = t_search = 0.0
    for r in (bands or local_bands)(work, scans, ranges):
        y0, y1 = r.rows
        index_map[y0:y1] = r.index_rows
        distance[y0:y1] = r.distance_rows
        if K is not None:
            for fi, rows in enumerate(r.blended_rows):
                blended[fi][y0 * W:y1 * W] = rows
        t_vec += r.vectors_s
        t_search += r.search_s
        tick(y1 - y0)
    timings.update(target_vectors_s=t_vec, search_s=t_search, pass_s=time.perf_counter() - t0)

    tiling = tile_source = None
    if p.tileable:
        t0 = time.perf_counter()
        index_map, distance, blended, tiling, tile_source = _make_tileable(
            btf, index_map, distance, blended if K else None, p.tile_overlap_mm, scans.pitch_mm, p.seed, match)
        H, W = index_map.shape
        timings["tiling_s"] = time.perf_counter() - t0
        tick(0, f"tileable: {W} x {H} texels, edges joined through {tiling['overlap_texels']} texels (x, y)")

    out = _output_btf(btf, index_map, blended if K is not None else None)
    counts = np.zeros(btf.n_sample_texels, np.int64)
    for y0 in range(0, H, band):  # in bands: bincount would copy the whole map to int64
        counts += np.bincount(index_map[y0:y0 + band].reshape(-1), minlength=btf.n_sample_texels)
    used = int(np.count_nonzero(counts))
    # statistics from every 7th texel: a copy of the whole map would add 4 bytes per target texel
    dist_sub = distance.reshape(-1)[::7]
    record = {
        "format": "btf-extrapolation", "version": 1,
        "sample": {"file": btf.source, "size_texels": [btf.width, btf.height], "k": list(btf.ks)},
        "target": {"size_texels": [W, H], "pitch_mm": float(scans.pitch_mm)},
        # where the target texels lie in the scans (for evaluation against a ground truth)
        "scanset": {**{k: (getattr(scans, "record", {}) or {}).get(k)
                       for k in ("size_texels", "crop_px", "source_dpi", "pitch_mm", "lamp_azimuths_deg")},
                    "folder": str(getattr(scans, "folder", "")) or None},
        "params": asdict(p),
        "matching_lights": match.to_json(),
        "scan_lamp": {"azimuths_deg": [float(a) for a in scans.lamp_azimuths_deg],
                      "angle_deg": float(scans.lamp_angle_deg)},
        "colour_factors": f.astype(float).tolist(),
        "btf_channel_means": btf_means.tolist(), "scan_channel_means": scan_means.tolist(),
        "descriptor_stats": {"btf": {"mean": mb.mean.tolist(), "std": mb.std.tolist()},
                             "scans": {"mean": scan_stats[0].tolist(), "std": scan_stats[1].tolist()}},
        "border": {"sample": f"candidates are the {len(candidates)} texels whose full window lies inside the sample",
                   "target": "windows mirrored at the image edges (numpy 'symmetric')"},
        "dimension": con.dimension(R),
        "search": index.record,
        "distance": {"median": float(np.median(dist_sub)), "p95": float(np.percentile(dist_sub, 95)),
                     "max": float(distance.max()), "note": "median and p95 over every 7th target texel"},
        "distinct_sample_texels_used": used,
        "timing_s": {k: round(v, 3) for k, v in timings.items()},
    }
    if tiling is not None:
        record["tiling"] = tiling
    if K is not None:
        record["blend"] = {"K": K, "bandwidth": p.blend_bandwidth,
                           "weights": "w_j = exp(-(d_j^2 / d_1^2 - 1) / bandwidth), normalised; d: constraint distance",
                           "space": "the file's coefficient space (colour model "
                                    f"{btf.colour_model}{', dynamic-range reduced' if btf.dynamic_range else ''})",
                           "output": "materialised eigentextures (no index map); index map and distance: the nearest"}
    if calibration is not None:
        record["calibration"] = calibration.to_json()
    if appearance is not None:
        record["appearance"] = {**appearance.to_json(), "distance": "the search's and the distance map's: over "
                                "the joined vectors [gamma a, v] (appearance features, then the constraint vector)"}
    result = Extrapolation(out, index_map, distance, record, tile_source)
    if K is not None and p.blend_sharpen is not None and p.blend_sharpen != 1.0:
        from .sharpen import sharpen_result
        sharpen_result(result, p.blend_sharpen, periodic=p.tileable, chosen_by="given")  # measures a tile too
    return result


def _output_btf(btf, index_map, blended):
    """The output BTF: the sample through ``index_map`` (H, W), or the ``blended`` rows materialised."""
    H, W = index_map.shape
    if blended is None:
        return btf.with_index_map(index_map.reshape(-1), W, H)
    from dataclasses import replace
    from ..model import Factor
    return replace(btf, factors=[Factor(fct.U, rows, fct.S) for fct, rows in zip(btf.factors, blended)],
                   width=W, height=H, index_map=None, sample_width=None, sample_height=None, source=None)


def _make_tileable(btf, index_map, distance, blended, overlap_mm, pitch_mm, seed, match):
    """The tile of the extrapolation (:mod:`.tiling`): index map, distance, blended rows (or None)
    and the record's ``tiling``. The cut's features are those of the texels' own coefficient rows:
    the sample's rows through the index map, or the blended rows, in each of the tiling's feature
    spaces; the tile whose repeat shows the smaller steps under the matching lights is kept, and
    those steps are its record's ``seams`` (as :func:`.tiling.measure_seams` would measure them)."""
    from . import tiling as tl
    H, W = index_map.shape
    if overlap_mm:
        m = max(2, int(round(overlap_mm / pitch_mm)))
    else:  # searched: half to twice the default, so that a weave or a print can join in phase
        d = tl.default_overlap(W, H)
        m = (max(2, d // 2), max(2, min(2 * d, tl.MAX_SEARCHED_OVERLAP, (min(W, H) - 1) // 2)))
    plain = _output_btf(btf, index_map, blended)
    # copies: the sample's rows through the index map; blended: the output's own rows
    feat_btf, texels = (btf, index_map.reshape(-1)) if blended is None else (plain, None)
    matching = (list(match.lights), match.view)
    tried = {}
    for space in tl.FEATURE_SPACES:
        plan = tl.tile_plan(tl.feature_function(feat_btf, texels, space, matching), m, width=W, height=H, seed=seed)
        src = plan.source.reshape(-1)
        Ht, Wt = plan.shape
        # the candidate's top view is the plain one's texels gathered (decoding is per texel), one light
        # at a time: no copy of the blended rows, and two images in memory however large the target
        tops = (plain.decode_image(li, match.view).reshape(H * W, -1)[src].reshape(Ht, Wt, -1)
                for li in match.lights)
        seams = tl.seam_ratio(tops, plan.source, W)
        tried[space] = (tl.seam_figure(seams), plan, seams)
    chosen = min(tl.FEATURE_SPACES, key=lambda k: tried[k][0])  # ties: the first
    plan = tried[chosen][1]
    src = plan.source.reshape(-1)
    Ht, Wt = plan.shape
    index_map = index_map.reshape(-1)[src].reshape(Ht, Wt)
    distance = distance.reshape(-1)[src].reshape(Ht, Wt)
    if blended is not None:
        blended = [rows[src] for rows in blended]
    rec = plan.to_json()
    rec["overlap_mm"] = [float(v * pitch_mm) for v in plan.overlap]
    rec["from_size_texels"] = [W, H]
    # what the repeat shows, measured on these very texels; sharpening measures its own again
    rec["seams"] = tl.seams_measured(tried[chosen][2], len(match.lights))
    rec["features"] = {"chosen": chosen,
                       "tried": {k: {"seam_figure": round(v[0], 6), "overlap_texels": list(v[1].overlap),
                                     "columns": round(v[2]["columns"], 6), "rows": round(v[2]["rows"], 6)}
                                 for k, v in tried.items()},
                       "rule": "the cuts planned in each feature space; kept: the tile whose repeat shows the "
                               "smaller mean step over its seam and bent pairs (top view, matching lights)"}
    return index_map, distance, blended, rec, plan.source


@dataclass
class ScanSide:
    """The scans' colour alignment and raw descriptors (eq. 3-5; with a calibration, its own)."""

    descriptor: str
    directions: np.ndarray
    factors: np.ndarray
    calibration: object = None
    descriptor_calibration: object = None

    def colour(self, ims) -> list:
        if self.calibration is None:
            return [im * self.factors for im in ims]
        return [self.calibration.colour.apply(k, im) for k, im in enumerate(ims)]

    def raw(self, ims) -> np.ndarray:
        raw = desc.raw_surface(ims, self.descriptor, self.directions)
        d = self.descriptor_calibration
        return raw if self.calibration is None or d is None else d.apply(raw)


@dataclass
class BandResult:
    """One band of pass 3: rows ``(y0, y1)`` of the index map and distance, with the blended
    eigentexture rows (one array per factor) where blending, and the seconds spent."""

    rows: tuple
    index_rows: np.ndarray
    distance_rows: np.ndarray
    blended_rows: list | None
    vectors_s: float
    search_s: float


@dataclass
class BandWork:
    """Everything the search of one band needs besides the scan rows: the scan side, the scans'
    descriptor statistics, the weights, the index over the sample's constraint vectors and, to
    blend, the sample's eigentexture rows. Plain data, so a cluster ships it to its workers once."""

    side: ScanSide
    scan_stats: tuple
    ws: float
    wc: float
    R: int
    H: int
    W: int
    index: NearestSearch
    candidates: np.ndarray
    K: int | None = None
    bandwidth: float = 1.0
    sxv: list | None = None
    appearance: object = None

    def halo(self, y0: int, y1: int) -> tuple[int, int]:
        """The scan rows that band ``(y0, y1)`` reads: R rows of context each side."""
        return max(0, y0 - self.R), min(self.H, y1 + self.R)

    def run(self, ims, y0: int, y1: int) -> BandResult:
        """The band's matches from ``ims``, the four scans' rows :meth:`halo` ``(y0, y1)``."""
        top, _ = self.halo(y0, y1)
        ts = time.perf_counter()
        ims = self.side.colour(ims)
        d_s = desc.standardise(self.side.raw(ims), *self.scan_stats, name=f"scans: {self.side.descriptor} descriptor")
        feats = con.texel_features(ims, d_s, self.ws, self.wc)
        q = con.target_vectors(feats, self.R, y0, y1, halo=(top, self.H))
        if self.appearance is not None:
            q = self.appearance.target_vectors(q)
        t_vec = time.perf_counter() - ts
        ts = time.perf_counter()
        rows = None
        if self.K is None:
            idx, d2 = self.index.query(q)
        else:
            from . import blend as bl
            idx_k, d2_k = bl.knn_query(self.index, q, self.K)
            idx, d2 = idx_k[:, 0], d2_k[:, 0]
            wts = bl.blend_weights(d2_k, self.bandwidth)
            src = self.candidates[idx_k]
            rows = [bl.blend_rows(sxv, src, wts) for sxv in self.sxv]
        h = y1 - y0
        return BandResult((y0, y1), self.candidates[idx].reshape(h, self.W).astype(np.int32, copy=False),
                          np.sqrt(np.maximum(d2, 0)).reshape(h, self.W).astype(np.float32, copy=False), rows,
                          t_vec, time.perf_counter() - ts)


def local_bands(work: BandWork, scans, ranges):
    """Pass 3 in this process, band after band (the default of :func:`extrapolate`)."""
    for y0, y1 in ranges:
        yield work.run(scans.rows(*work.halo(y0, y1)), y0, y1)


def constraint_vectors(btf, scans, params: ExtrapolationParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``C^B_R`` of the sample's candidate texels and ``C^S_R`` of every target texel, in memory, built
    exactly as :func:`extrapolate` builds them band by band (for analysis, tests and benchmarks)."""
    p = params or ExtrapolationParams()
    p.validate()
    check_compatible(btf, scans, p)
    match = matching_lights(btf, scans.lamp_azimuths_deg, p.theta_deg)
    B = btf_images(btf, match)
    images = scans.rows(0, scans.shape[0])
    f = colour_factors(np.mean([b.reshape(-1, 3).astype(np.float64).mean(axis=0) for b in B], axis=0),
                       np.mean([im.reshape(-1, 3).astype(np.float64).mean(axis=0) for im in images], axis=0))
    S = [im * f.astype(np.float32) for im in images]
    scan_dirs = desc.light_vectors(scans.lamp_azimuths_deg, scans.lamp_angle_deg)
    fb = con.texel_features(B, desc.surface_descriptors(B, p.descriptor, match.directions), p.ws, p.wc)
    fs = con.texel_features(S, desc.surface_descriptors(S, p.descriptor, scan_dirs), p.ws, p.wc)
    return con.sample_vectors(fb, int(p.R)), con.target_vectors(fs, int(p.R))


def side_paths(output) -> dict:
    """The files written beside an extrapolated BTF ``output``: index map, distance map, record, and
    two pictures to look at (the index map colour-coded, the distance map in grey)."""
    out = Path(output)
    stem = out.with_suffix("")
    return {"index": Path(f"{stem}_index.png"), "distance": Path(f"{stem}_distance.exr"),
            "record": Path(f"{stem}.json"), "index_view": Path(f"{stem}_index_view.png"),
            "distance_view": Path(f"{stem}_distance.png")}


def index_view_image(index_map: np.ndarray, sample_width: int, sample_height: int) -> np.ndarray:
    """(H, W, 3) uint8 picture of an index map that any viewer shows: R = the source's column, G = its
    row (0 to 255 across the sample), B = 128. The 16-bit index map holds texel numbers (0 .. 48 of
    65535 for a 48-texel sample), which look black."""
    im = np.asarray(index_map)
    out = np.full(im.shape + (3,), 128, np.uint8)
    out[..., 0] = np.round((im % sample_width) * (255.0 / max(sample_width - 1, 1)))
    out[..., 1] = np.round((im // sample_width) * (255.0 / max(sample_height - 1, 1)))
    return out


def distance_view_image(distance: np.ndarray, scale: float) -> np.ndarray:
    """(H, W, 1) uint8 picture of a distance map: 0 black, ``scale`` and above white."""
    return np.round(np.clip(np.asarray(distance, np.float32) / max(scale, 1e-12), 0.0, 1.0) * 255.0
                    ).astype(np.uint8)[..., None]


def index_map_image(index_map: np.ndarray, sample_width: int) -> np.ndarray:
    """(H, W, 3) uint16 image of an index map: R = sample column x, G = sample row y, B = 0."""
    im = np.asarray(index_map)
    out = np.zeros(im.shape + (3,), np.uint16)
    out[..., 0] = im % sample_width
    out[..., 1] = im // sample_width
    return out


def read_index_map(path, sample_width: int) -> np.ndarray:
    """The (H, W) int64 index map back from the image written by :func:`write_extrapolation`."""
    from ..imageio import read_image
    img, _ = read_image(path)
    xy = np.rint(img[:, :, :2].astype(np.float64) * 65535.0).astype(np.int64)
    return xy[:, :, 1] * sample_width + xy[:, :, 0]


def write_extrapolation(result: Extrapolation, output, *, format: str | None = None, progress=None,
                        cancel=None, inputs=()) -> dict:
    """Write the extrapolated BTF to ``output`` and, beside it, ``<stem>_index.png`` (the index map:
    16-bit RGB, R = sample column, G = sample row), ``<stem>_distance.exr`` (constraint distance),
    ``<stem>.json`` (the record) and two pictures, ``<stem>_index_view.png`` (:func:`index_view_image`)
    and ``<stem>_distance.png`` (:func:`distance_view_image`). They are one output set (:func:`btf_core.publish.output_set`,
    manifest ``.<stem>.btfset.json``): they appear together or not at all, a side file this tool did
    not write is never replaced, and ``inputs`` (the sample, the scan set) are never written over.
    Returns the paths.

    A blended result (``params.blend``) is written with its materialised eigentextures (any format;
    the native one then has no ``index_map``); its index map image holds the nearest texel of each
    blend, for inspection."""
    from .. import files
    from ..imageio import write_image_rows
    from ..publish import output_set, recorded_path
    output = Path(output)
    paths = side_paths(output)
    sw = result.btf.sample_width or result.btf.width
    sh = result.btf.sample_height or result.btf.height
    if result.btf.index_map is None and "sample" in result.record:
        # blended output (materialised eigentextures): the index map still points into the sample
        sw, sh = (int(v) for v in result.record["sample"]["size_texels"])
    if max(sw, sh) > 65535:
        raise BTFValueError(f"sample of {sw} x {sh} texels: the 16-bit index map image holds at most 65535")
    if any(p.parent != output.parent for p in paths.values()):
        raise BTFValueError(f"{output}: expected a file name (the side files go beside it)")

    def prog(done, total):
        if cancel is not None and cancel():
            raise BTFCancelled("writing cancelled")
        if progress is not None:
            progress(done, total)

    t0 = time.perf_counter()
    with output_set(output.parent, output.stem, named={output.name}, inputs=inputs) as tmp:
        H = result.index_map.shape[0]
        write_image_rows(tmp / paths["index"].name, result.index_map.shape[1], H, 3,
                         ((y, index_map_image(result.index_map[y:y + 256], sw)) for y in range(0, H, 256)))
        write_image_rows(tmp / paths["distance"].name, result.distance.shape[1], H, 1,
                         ((y, result.distance[y:y + 256, :, None]) for y in range(0, H, 256)), dtype="float")
        W = result.index_map.shape[1]
        write_image_rows(tmp / paths["index_view"].name, W, H, 3,
                         ((y, index_view_image(result.index_map[y:y + 256], sw, sh)) for y in range(0, H, 256)),
                         dtype="uint8")
        # white from 1.25 x the 95th percentile: the worst-matched texels stand out, the rest keep a range
        scale = 1.25 * float(result.record.get("distance", {}).get("p95") or result.distance.max() or 1.0)
        write_image_rows(tmp / paths["distance_view"].name, W, H, 1,
                         ((y, distance_view_image(result.distance[y:y + 256], scale)) for y in range(0, H, 256)),
                         dtype="uint8")
        staged = files.write(result.btf, tmp / output.name, format=format, progress=prog)
        written = output.parent / Path(staged).name
        rec = dict(result.record, output={"file": recorded_path(written, output.parent), "format": format or "default",
                                          "index_map": paths["index"].name, "distance": paths["distance"].name,
                                          "index_view": paths["index_view"].name,
                                          "distance_view": paths["distance_view"].name,
                                          "distance_view_white": scale})
        rec["timing_s"] = dict(rec.get("timing_s", {}), write_s=round(time.perf_counter() - t0, 3))
        if (rec.get("scanset") or {}).get("folder"):  # a library's prepared scans are in its staging folder too
            rec["scanset"] = dict(rec["scanset"], folder=recorded_path(rec["scanset"]["folder"], output.parent))
        (tmp / paths["record"].name).write_text(json.dumps(rec, indent=1))
        if cancel is not None and cancel():
            raise BTFCancelled("writing cancelled")
    result.record = rec
    return {"btf": written, **paths}
