"""Measured quality of an extrapolated BTF against the ground truth of ``btf synth`` data.

Errors are taken over a seeded random subset of target texels (all of them when
``n_texels >= W H``) and **all** light-view pairs of the BTF's sampling:

* ``rmse``: root mean square of decoded linear RGB minus the true values;
* ``log_rmse``: the same on ``log(value + 0.01)`` (0.01 is about 3 % of a white Lambertian's
  1/pi: closer to what the eye sees, and not dominated by highlights);
* both also split into near-specular pairs (the view within ``specular_deg``, default 15 degrees,
  of the light's mirror direction) and the rest (diffuse).

**The oracle**: for every target texel, the sample texel whose decoded ABRDF is nearest to the true
one. No method that copies sample texels can beat it. For colour models that are affine in the
factors (RGB, YUV, PCA, YCoCg; no dynamic-range reduction) it is exact in linear RGB, found in the
sample's eigen-space without decoding a single sample ABRDF: with ``x_c(s) = U_c SxV_c(s)`` and
``rgb = M x + m``, ``|rgb(s) - t|^2 = q(s) - 2 p(t) . SxV(s) + |t - m|^2``, where ``q(s)`` is a
quadratic form in ``SxV(s)`` with the Gram matrices ``U_c^T W U_c'`` (W: the cosine weights when the
file stores the cosine) and ``p_c(t) = U_c^T W (M^T (t - m))_c``. For logarithmic models the search
uses the factor space (nearest ``SxV`` to the projection of the true values), which the record says.

**Contrast** (beside every error: a method that averages sample texels lowers the error and flattens
the texture, which the error rewards): on the central ``contrast_window`` x ``contrast_window``
target texels (default 32, so 1024 texels, the oracle's cost of the default error subset), the top
view (the sampled view nearest the normal) under :func:`contrast_pairs`' lights (the sampled light
nearest theta = 37.5 deg at azimuths 0, 90, 180, 270 deg, and the one nearest the normal; fewer
where two coincide) is decoded for every method, the oracle and the truth; each image's linear
luminance is high-passed (minus a Gaussian of ``highpass_sigma`` = 2 texels, edges reflected) and
its standard deviation taken. ``contrast`` = the method's std / the truth's, per light, then the
mean over the lights (each light counts the same; a sum of squares would let the bright light near
the normal, with its highlight, decide alone). 1 is the truth's contrast; below 1, flatter.
:func:`rendering_metrics` does the same on the cylinder renderings (inside the fully covered lit
cylinder), next to PSNR, SSIM and MS-SSIM.
"""

from __future__ import annotations

import numpy as np

from . import colour
from .errors import BTFValueError
from .metrics import LOG_EPS, highpass_std, log_error, luminance, ms_ssim

SPECULAR_DEG = 15.0
#: side of the central window of target texels whose top view gives the contrast (texels)
CONTRAST_WINDOW = 32
#: sigma of the Gaussian subtracted before the contrast's standard deviation (texels)
HIGHPASS_SIGMA = 2.0
#: polar angle (deg) and azimuths (deg) of the contrast's oblique lights; a light near the normal too
CONTRAST_THETA_DEG = 37.5
CONTRAST_AZIMUTHS_DEG = (0.0, 90.0, 180.0, 270.0)
AFFINE_MODELS = (colour.RGB, colour.YUV, colour.PCA, colour.YCOCG)


def subset_texels(width: int, height: int, n_texels: int | None, seed: int = 0) -> np.ndarray:
    """Sorted target texel indices: all when ``n_texels`` is None or >= W H, else a seeded subset."""
    n = width * height
    if n_texels is None or n_texels >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, int(n_texels), replace=False))


def specular_mask(btf, specular_deg: float = SPECULAR_DEG) -> np.ndarray:
    """(n_rows,) bool: the view lies within ``specular_deg`` of the light's mirror direction."""
    L, V = btf.lights.vectors, btf.views.vectors
    mirror = L * np.array([-1.0, -1.0, 1.0])
    cos = np.clip(V @ mirror.T, -1, 1)  # (nv, nl)
    return (np.degrees(np.arccos(cos)) < specular_deg).reshape(-1)


def contrast_pairs(btf, theta_deg: float = CONTRAST_THETA_DEG,
                   azimuths_deg=CONTRAST_AZIMUTHS_DEG) -> tuple[np.ndarray, int]:
    """The (light, view) pairs of the top-view contrast: the sampled lights (n,) nearest to
    ``(theta_deg, azimuth)`` for each azimuth and then to the normal, duplicates dropped (first kept),
    and the sampled view nearest the normal. Directions in the BTF frame, degrees."""
    from .sampling import spherical_to_cartesian
    t = np.radians(np.r_[np.full(len(azimuths_deg), float(theta_deg)), 0.0])
    p = np.radians(np.r_[np.asarray(azimuths_deg, np.float64), 0.0])
    near = btf.lights.nearest(spherical_to_cartesian(t, p))
    lights = np.array([li for i, li in enumerate(near) if li not in near[:i]], np.int64)
    return lights, int(btf.views.nearest(np.array([0.0, 0.0, 1.0])))


def top_view_highpass_std(vals, n: int, sigma: float = HIGHPASS_SIGMA) -> np.ndarray:
    """The fine contrast of an n x n window's top views: linear values ``vals`` (n*n, pairs, 3) of its
    texels (row-major) at :func:`contrast_pairs`' rows -> (pairs,) the high-pass standard deviation
    of each pair's luminance image."""
    vals = np.asarray(vals)
    return highpass_std(luminance(np.moveaxis(vals.reshape(n, n, vals.shape[1], 3), 2, 0)), sigma)


def central_window(width: int, height: int, size: int) -> tuple[int, int, int]:
    """(x0, y0, n): the central n x n texels of a W x H target, n = min(size, W, H)."""
    n = int(min(size, width, height))
    return (width - n) // 2, (height - n) // 2, n


def decode_pairs(btf, sample_texels, rows) -> np.ndarray:
    """Decoded linear values (n, len(rows), C) of the SxV rows ``sample_texels`` (n,) of ``btf`` (no
    index map), at its (light, view) rows ``rows`` only (``view * n_lights + light``)."""
    return btf.decode_sxv_rows(sample_texels, rows)


def decode_rows(btf, sample_texels) -> np.ndarray:
    """Decoded linear ABRDFs (n, n_rows, 3) of rows ``sample_texels`` of ``btf``'s SxV (no index map)."""
    return btf.decode_sxv_rows(sample_texels)


class Oracle:
    """For true ABRDFs, the nearest sample texel (see the module docstring)."""

    def __init__(self, sample, chunk: int = 4096):
        self.sample = sample
        self.exact = int(sample.colour_model) in AFFINE_MODELS and not sample.dynamic_range
        nc = sample.n_channels
        self.U = [sample.channel_U(c).astype(np.float64) for c in range(nc)]
        w = np.ones(sample.n_rows)
        if sample.cosine_flag:
            cos = np.tile(np.cos(sample.lights.theta), sample.n_views)
            w = 1.0 / np.maximum(cos, 1e-6) ** 2
        self.w = w
        S = [np.asarray(sample.channel_SxV(c), np.float64) for c in range(nc)]
        self.S = np.concatenate(S, axis=1)  # (n_sample, sum k)
        self.splits = np.cumsum([u.shape[1] for u in self.U])[:-1]
        if self.exact:
            h = sample.header
            zero = colour.to_rgb(np.zeros((1, nc)), sample.colour_model, mean=h.colour_mean, matrix=h.colour_matrix)[0]
            M = np.stack([colour.to_rgb(np.eye(nc)[c:c + 1], sample.colour_model, mean=h.colour_mean,
                                        matrix=h.colour_matrix)[0] - zero for c in range(nc)], axis=1)  # rgb = M x + m
            self.M, self.m = M, zero
            G = M.T @ M
            blocks = [[G[c, d] * (self.U[c].T * w) @ self.U[d] for d in range(nc)] for c in range(nc)]
            Q = np.block(blocks)
            self.q = np.einsum("ij,jk,ik->i", self.S, Q, self.S)  # |M x(s)|^2 summed over rows
        self.chunk = chunk

    @property
    def space(self) -> str:
        return "linear RGB (exact)" if self.exact else "factor space (log colour model)"

    def nearest(self, truth_values) -> np.ndarray:
        """Sample texel (n,) nearest to each true ABRDF (n, n_rows, 3)."""
        t = np.asarray(truth_values, np.float64)
        if self.exact:
            tt = (t - self.m) @ self.M  # (n, rows, nc): M^T (t - m) per row
            p = np.concatenate([np.einsum("nr,rk->nk", tt[:, :, c] * self.w, self.U[c]) for c in range(len(self.U))],
                               axis=1)
            score = self.q[None, :] - 2.0 * p @ self.S.T
        else:
            raw = colour.from_rgb(np.maximum(t, 0), self.sample.colour_model)
            p = np.concatenate([np.einsum("nr,rk->nk", raw[:, :, c], self.U[c]) for c in range(len(self.U))], axis=1)
            score = -2.0 * p @ self.S.T + np.einsum("ij,ij->i", self.S, self.S)[None, :]
        return np.argmin(score, axis=1)


def _ratio(a: float, b: float) -> float:
    if b > 0:
        return a / b
    return 1.0 if a == 0 else float("inf")


class _Acc:
    def __init__(self, spec):
        self.spec = spec
        self.sums = {k: 0.0 for k in ("lin", "log", "lin_s", "log_s", "lin_d", "log_d")}
        self.n = {"all": 0, "s": 0, "d": 0}

    def add(self, dec, truth):
        e = (dec - truth) ** 2
        g = log_error(dec, truth) ** 2
        self.sums["lin"] += float(e.sum())
        self.sums["log"] += float(g.sum())
        self.sums["lin_s"] += float(e[:, self.spec].sum())
        self.sums["log_s"] += float(g[:, self.spec].sum())
        self.sums["lin_d"] += float(e[:, ~self.spec].sum())
        self.sums["log_d"] += float(g[:, ~self.spec].sum())
        n = dec.shape[0] * dec.shape[2]
        self.n["all"] += n * dec.shape[1]
        self.n["s"] += n * int(self.spec.sum())
        self.n["d"] += n * int((~self.spec).sum())

    def result(self) -> dict:
        r = lambda s, n: float(np.sqrt(s / n)) if n else float("nan")  # noqa: E731
        return {"rmse": r(self.sums["lin"], self.n["all"]), "log_rmse": r(self.sums["log"], self.n["all"]),
                "rmse_specular": r(self.sums["lin_s"], self.n["s"]), "rmse_diffuse": r(self.sums["lin_d"], self.n["d"]),
                "log_rmse_specular": r(self.sums["log_s"], self.n["s"]),
                "log_rmse_diffuse": r(self.sums["log_d"], self.n["d"])}


def evaluate(sample, methods: dict, truth, u_mm, v_mm, *, n_texels: int | None = 1024, seed: int = 0,
             specular_deg: float = SPECULAR_DEG, chunk: int = 32, contrast_window: int | None = CONTRAST_WINDOW,
             highpass_sigma: float = HIGHPASS_SIGMA, progress=None) -> dict:
    """ABRDF errors and top-view contrast of several methods against the truth, with the oracle.

    Parameters
    ----------
    sample : the sample BTF (the oracle's candidates; its U and sampling).
    methods : name -> either an index map (W H,) of sample texels (a copying method) or a
        target-size CompressedBTF (decoded as it is).
    truth : :class:`~btf_core.synth.truth.Truth`, :class:`BTFTruth`, or anything with
        ``values_mm(u, v, lights, views) -> (m, n_views, n_lights, 3)``.
    u_mm, v_mm : (H, W) material positions of the target texels (``Truth.target_positions_mm``).
    n_texels, seed : the seeded subset of target texels (None: all).
    contrast_window : side (texels) of the central window of the contrast; None or 0: no contrast.
    highpass_sigma : the contrast's Gaussian (texels).

    Returns ``{"methods": {name: metrics, ...}, "oracle": metrics, "ratio_to_oracle": {name: rmse ratio},
    "oracle_space": ..., "texels": n, "pairs": n_rows, "contrast": {...}, ...}``; metrics as in the
    module docstring, each with ``contrast`` (the ratio to the truth's) unless ``contrast_window`` is
    0; ``contrast`` holds the window, the (light, view) pairs, sigma, the truth's stds and each
    method's and the oracle's per-light ratios.
    """
    H, W = np.shape(u_mm)
    if contrast_window is not None and contrast_window < 0:
        raise BTFValueError(f"contrast window of {contrast_window} texels; expected 0 (none) or a positive size")
    if not highpass_sigma > 0:
        raise BTFValueError(f"high-pass sigma {highpass_sigma} texels; expected a positive value")
    tex = subset_texels(W, H, n_texels, seed)
    spec = specular_mask(sample, specular_deg)
    oracle = Oracle(sample)
    L, V = sample.lights.vectors, sample.views.vectors
    uu, vv = np.asarray(u_mm).reshape(-1)[tex], np.asarray(v_mm).reshape(-1)[tex]
    for name, m in methods.items():
        if isinstance(m, np.ndarray):
            if m.shape != (W * H,):
                raise BTFValueError(f"method {name}: index map of shape {m.shape}; expected ({W * H},)")
        elif (m.width, m.height) != (W, H) or m.n_rows != sample.n_rows:
            raise BTFValueError(f"method {name}: {m.width} x {m.height} texels, {m.n_rows} rows; expected {W} x {H}, "
                                f"{sample.n_rows} rows like the sample")
    accs = {name: _Acc(spec) for name in methods}
    acc_oracle = _Acc(spec)
    oracle_idx = np.empty(tex.size, np.int64)
    x0, y0, nw = central_window(W, H, contrast_window or 0)
    total = tex.size + nw * nw
    for s in range(0, tex.size, chunk):
        sl = slice(s, s + chunk)
        tv = truth.values_mm(uu[sl], vv[sl], L, V).reshape(-1, sample.n_rows, 3)
        o = oracle.nearest(tv)
        oracle_idx[sl] = o
        acc_oracle.add(decode_rows(sample, o), tv)
        for name, m in methods.items():
            if isinstance(m, np.ndarray):
                dec = decode_rows(sample, m[tex[sl]])
            else:
                dec = decode_rows(m, m.sample_texel(tex[sl]))
            accs[name].add(dec, tv)
        if progress is not None:
            progress(min(s + chunk, tex.size), total)
    res_o = acc_oracle.result()
    out = {name: a.result() for name, a in accs.items()}
    contrast = None
    if nw:
        contrast = _top_view_contrast(sample, methods, truth, u_mm, v_mm, oracle, (x0, y0, nw), highpass_sigma,
                                      chunk, None if progress is None else (lambda d, t: progress(tex.size + d, total)))
        for name, m in out.items():
            m["contrast"] = contrast["per_method"][name]["contrast"]
        res_o["contrast"] = contrast["oracle"]["contrast"]
    return {"methods": out, "oracle": res_o, "contrast": contrast,
            "ratio_to_oracle": {n: _ratio(r["rmse"], res_o["rmse"]) for n, r in out.items()},
            "log_ratio_to_oracle": {n: _ratio(r["log_rmse"], res_o["log_rmse"]) for n, r in out.items()},
            "oracle_space": oracle.space, "texels": int(tex.size), "pairs": int(sample.n_rows), "seed": seed,
            "specular_deg": specular_deg, "specular_pairs": int(spec.sum()), "log_eps": LOG_EPS,
            "oracle_index": oracle_idx, "texel_subset": tex}


def _top_view_contrast(sample, methods, truth, u_mm, v_mm, oracle, window, sigma, chunk, progress) -> dict:
    """The contrast record of :func:`evaluate` (see the module docstring) on ``window`` (x0, y0, n)."""
    H, W = np.shape(u_mm)
    x0, y0, n = window
    yy, xx = np.mgrid[y0:y0 + n, x0:x0 + n]
    win = (yy * W + xx).reshape(-1)
    lights, view = contrast_pairs(sample)
    rows = sample.row(lights, np.full(lights.size, view))
    L, V = sample.lights.vectors, sample.views.vectors
    uu, vv = np.asarray(u_mm).reshape(-1)[win], np.asarray(v_mm).reshape(-1)[win]
    tvals = np.empty((win.size, rows.size, 3))
    o_idx = np.empty(win.size, np.int64)
    for s in range(0, win.size, chunk):
        sl = slice(s, s + chunk)
        # the oracle needs each window texel's whole true ABRDF; the contrast only the pairs' rows
        tv = truth.values_mm(uu[sl], vv[sl], L, V).reshape(-1, sample.n_rows, 3)
        o_idx[sl] = oracle.nearest(tv)
        tvals[sl] = tv[:, rows]
        if progress is not None:
            progress(min(s + chunk, win.size), win.size)

    st = top_view_highpass_std(tvals, n, sigma)

    def record(vals):
        sd = top_view_highpass_std(vals, n, sigma)
        per = [_ratio(float(a), float(b)) for a, b in zip(sd, st)]
        return {"contrast": float(np.mean(per)), "per_light": per, "highpass_std": [float(x) for x in sd]}

    per_method = {}
    for name, m in methods.items():
        if isinstance(m, np.ndarray):
            per_method[name] = record(decode_pairs(sample, m[win], rows))
        else:
            per_method[name] = record(decode_pairs(m, m.sample_texel(win), rows))
    th, ph = np.degrees(sample.lights.theta), np.degrees(sample.lights.phi)
    return {"window": {"x0": x0, "y0": y0, "size": n}, "highpass_sigma_texels": float(sigma),
            "view": {"index": view, "theta_deg": float(np.degrees(sample.views.theta[view])),
                     "phi_deg": float(np.degrees(sample.views.phi[view]))},
            "lights": [{"index": int(i), "theta_deg": round(float(th[i]), 4), "phi_deg": round(float(ph[i]), 4)}
                       for i in lights],
            "truth_highpass_std": [float(x) for x in st], "luminance": "Rec. 709, linear",
            "ratio": "per light the method's std / the truth's, then the mean over the lights",
            "oracle": record(decode_pairs(sample, o_idx, rows)), "per_method": per_method}


class BTFTruth:
    """A BTF used as the ground truth (e.g. a large measured BTF with a patch cut out of it, as in
    Steinhausen et al. 2014): the value at material position (u, v) mm is that of the texel holding
    it (nearest, wrapping around the BTF), for the BTF's own sampled directions only."""

    def __init__(self, btf):
        if btf.pitch_mm is None:
            raise BTFValueError(f"{btf.source or 'BTF'}: no pitch; a ground truth needs positions in mm")
        self.btf = btf

    def values_mm(self, u, v, lights, views) -> np.ndarray:
        b = self.btf
        if not (np.array_equal(np.asarray(lights), b.lights.vectors) and np.array_equal(np.asarray(views), b.views.vectors)):
            raise BTFValueError("BTFTruth: only the BTF's own sampled light and view directions are available")
        x = np.floor(np.asarray(u, np.float64) / b.pitch_mm).astype(np.int64) % b.width
        y = np.floor(np.asarray(v, np.float64) / b.pitch_mm).astype(np.int64) % b.height
        dec = decode_rows(b, b.sample_texel(y * b.width + x))
        return dec.reshape(-1, b.n_views, b.n_lights, b.n_channels)


def image_metrics(image, reference, exposure: float = 1.0, *, mask=None,
                  highpass_sigma: float = HIGHPASS_SIGMA) -> dict:
    """Metrics of a rendering against the reference rendering, both (H, W, 3) linear.

    ``psnr_db``, ``ssim`` (scikit-image) and ``ms_ssim`` (:func:`~btf_core.metrics.ms_ssim`, which
    penalises blur and lost contrast) compare them as the previews show them: scaled by ``exposure``,
    clipped to [0, 1], sRGB-encoded. ``contrast``: the high-passed (``highpass_sigma`` px) linear
    luminance's std of ``image`` / the reference's, within ``mask`` (H, W) bool (default: all).
    """
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity
    a = colour.linear_to_srgb(np.clip(np.asarray(image, np.float64) * exposure, 0, 1))
    b = colour.linear_to_srgb(np.clip(np.asarray(reference, np.float64) * exposure, 0, 1))
    s_img = float(highpass_std(luminance(image), highpass_sigma, mask))
    s_ref = float(highpass_std(luminance(reference), highpass_sigma, mask))
    return {"psnr_db": float(peak_signal_noise_ratio(b, a, data_range=1.0)),
            "ssim": float(structural_similarity(b, a, data_range=1.0, channel_axis=2)),
            "ms_ssim": ms_ssim(a, b, data_range=1.0), "contrast": _ratio(s_img, s_ref),
            "highpass_std": s_img, "reference_highpass_std": s_ref}


def cylinder_px_per_texel(scene, pitch_mm: float) -> float:
    """Pixels per texel at the front of the cylinder (the point nearest the camera), along its axis."""
    cam = np.asarray(scene.camera_position_mm, np.float64)
    d = float(np.hypot(cam[0], cam[1])) - scene.radius_mm  # the camera looks horizontally at the axis
    px_mm = 2 * d * np.tan(np.radians(scene.fov_deg) / 2) / scene.height_px
    return float(pitch_mm) * scene.texture_scale / px_mm


def contrast_mask(scene, reference) -> np.ndarray:
    """(H, W) bool: the pixels the cylinder covers fully and the light reaches in ``reference``
    (the background and the self-shadowed side would only add the same flat pixels to both)."""
    from .render import coverage
    return (coverage(scene) >= 1.0) & (luminance(reference) > 0)


def rendering_metrics(btfs: dict, truth, u_mm, v_mm, pitch_mm: float, *, size=(256, 256),
                      highpass_sigma: float = HIGHPASS_SIGMA, settings: dict | None = None) -> dict:
    """:func:`image_metrics` of the reference renderer's cylinder images of each BTF in ``btfs``
    (name -> target-size CompressedBTF) against the same scene rendered from the truth, at the
    exposure of the truth's preview; the contrast within :func:`contrast_mask`, its Gaussian
    ``highpass_sigma`` texels converted to pixels at the cylinder's front (at least 1 px).
    ``settings``, a dict, receives the exposure, sigma in pixels and the mask's size."""
    from .render import Scene, grid_texel_to_mm, preview_exposure, render_btf, render_truth
    H, W = np.shape(u_mm)
    scene = Scene.default_for(W * pitch_mm, H * pitch_mm, size=tuple(size))
    ref = render_truth(truth, scene, texel_to_mm=grid_texel_to_mm(u_mm, v_mm), width_texels=W, height_texels=H,
                       pitch_mm=pitch_mm)
    exposure = preview_exposure(ref, scene)
    mask = contrast_mask(scene, ref)
    sigma_px = max(1.0, highpass_sigma * cylinder_px_per_texel(scene, pitch_mm))
    if settings is not None:
        settings.update(exposure=exposure, highpass_sigma_texels=float(highpass_sigma), highpass_sigma_px=sigma_px,
                        contrast_pixels=int(mask.sum()), size=[scene.width_px, scene.height_px],
                        contrast_mask="fully covered, lit cylinder pixels")
    return {name: image_metrics(render_btf(b, scene), ref, exposure, mask=mask, highpass_sigma=sigma_px)
            for name, b in btfs.items()}


def baseline_maps(sample, width: int, height: int, seed: int = 0) -> dict:
    """Index maps of the baselines that need no scans: the sample tiled, a random texel per target."""
    from .extrapolate.compare import tiling_index_map
    rng = np.random.default_rng(seed)
    return {"tiled": tiling_index_map(sample.width, sample.height, width, height),
            "random": rng.integers(0, sample.n_texels, width * height)}
