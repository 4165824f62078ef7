"""Cross-device calibration on the overlap (beyond the paper's eq. 3-5).

Where :func:`~btf_core.extrapolate.locate.locate_sample` has found the sample in the scans, the
scans resampled onto the sample's texel grid (:func:`overlap_scans`) and the sample's own four
images show the same material texel for texel, once through the scanner and once through the dome.
On these pairs this module fits

* **colour**: for each of the four images its own scanner-to-dome colour transform, of the model
  chosen by held-out error among

  ==========  =================================================================  ===========
  model       per image, per output channel c                                     parameters
  ==========  =================================================================  ===========
  paper       ``f_c x_c`` with the one mean ratio of eq. 3-5 (whole images)       3 (shared)
  gain        ``g_c x_c``                                                         3 per image
  affine      ``g_c x_c + o_c``                                                   6 per image
  quadratic   ``a_c x_c^2 + g_c x_c + o_c``                                       9 per image
  matrix      ``M_c . (r, g, b) + o_c`` (a full 3 x 3 colour matrix and offset)   12 per image
  ==========  =================================================================  ===========

  The held-out error is the RMSE of the dome values predicted for texels left out of the fit, in
  four spatial folds of 16 x 16 texel blocks (neighbouring texels are correlated, so leaving out
  single texels would flatter the richer models). The chosen model is refitted on every texel of
  the overlap; the residuals of every model (fit and held out, per image) are reported.
* **descriptors**: the raw surface descriptors of the calibrated scans against the sample's, per
  descriptor kind: ``standardise`` (the paper: each side standardised with its own statistics,
  here the overlap's) or ``affine`` (a 2 x 2 matrix and offset from the scans' raw descriptors to
  the sample's, after which the scans are standardised with the *sample's* statistics), chosen by
  the same held-out error, in units of the sample's standard deviation.

* **resolution**: the scans are blurrier than the dome's images (the scanner's optics, its
  line lamp and the anti-aliased resampling to the BTF's pitch). The sample's images are blurred
  with the Gaussian (sigma in texels, from :data:`BLUR_SIGMAS`) that leaves the smallest held-out
  colour residual relative to the blurred images' spread (:func:`fit_blur`), and the sample's
  constraint vectors are built from the blurred images; the output's eigentextures are never
  blurred.

The fits are linear least squares (numpy ``lstsq``); the descriptor calibration is fitted on the
colour-calibrated scans, because the descriptors are computed from them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..errors import BTFValueError
from . import descriptors as desc
from .locate import warp_to_sample

COLOUR_MODELS = ("paper", "gain", "affine", "quadratic", "matrix")
BLUR_SIGMAS = (0.0, 0.4, 0.55, 0.7, 0.85, 1.0, 1.25)
DESCRIPTOR_MODELS = ("standardise", "affine")
FOLDS = 4
BLOCK_TEXELS = 16


def overlap_scans(scans, location, *, margin: int = 2) -> tuple[list, np.ndarray]:
    """The four scans resampled at the sample's texels (bilinear, at ``location.matrix``).

    Returns
    -------
    images : four (h, w, 3) float32 arrays on the sample's texel grid.
    valid : (h, w) bool, texels whose position lies at least ``margin`` texels inside the scans.
    """
    if location is None or not location.found:
        raise BTFValueError("overlap_scans: the sample was not found in the scans; no overlap to calibrate on")
    w, h = location.size
    H, W = scans.shape
    jj, ii = np.mgrid[0:h, 0:w]
    x, y = location.to_target(ii, jj)
    valid = (x >= margin) & (x <= W - 1 - margin) & (y >= margin) & (y <= H - 1 - margin)
    y0 = int(max(0, np.floor(y.min()) - 1))
    y1 = int(min(H, np.ceil(y.max()) + 2))
    x0 = int(max(0, np.floor(x.min()) - 1))
    x1 = int(min(W, np.ceil(x.max()) + 2))
    if y1 <= y0 or x1 <= x0 or not valid.any():
        raise BTFValueError(f"overlap_scans: the located sample {location.origin} lies outside the scans ({W} x {H})")
    images = [warp_to_sample(im[:, x0:x1], location.matrix, (w, h), x0=x0, y0=y0) for im in scans.rows(y0, y1)]
    return images, valid


# ---- colour -----------------------------------------------------------------------------------

def _basis(x: np.ndarray, model: str, c: int) -> np.ndarray:
    """(n, p) regressors of output channel ``c`` for scan colours ``x`` (n, 3)."""
    one = np.ones((x.shape[0], 1))
    if model == "gain":
        return x[:, c:c + 1]
    if model == "affine":
        return np.concatenate([x[:, c:c + 1], one], axis=1)
    if model == "quadratic":
        return np.concatenate([x[:, c:c + 1] ** 2, x[:, c:c + 1], one], axis=1)
    if model == "matrix":
        return np.concatenate([x, one], axis=1)
    raise BTFValueError(f"colour model {model!r}; expected one of {', '.join(COLOUR_MODELS)}")


@dataclass
class ColourCalibration:
    """Per-image scanner-to-dome colour transforms.

    model : one of :data:`COLOUR_MODELS`.
    coefficients : per image (4), per output channel (3), the regressors' coefficients (see
        :func:`_basis`); for "paper" the three shared factors in every entry.
    residuals : per model, the fit and held-out RMSE (overall and per image), for the record.
    """

    model: str
    coefficients: list
    residuals: dict = field(default_factory=dict)

    def apply(self, k: int, image) -> np.ndarray:
        """Image ``k`` (..., 3) of the scans mapped to the dome's colours, float32."""
        im = np.asarray(image, np.float32)
        if self.model == "paper":
            return im * np.asarray(self.coefficients[k], np.float32)
        x = im.reshape(-1, 3).astype(np.float64)
        out = np.stack([_basis(x, self.model, c) @ np.asarray(self.coefficients[k][c]) for c in range(3)], axis=1)
        return out.reshape(im.shape).astype(np.float32)

    def to_json(self) -> dict:
        return {"model": self.model, "coefficients": [[np.round(np.atleast_1d(c), 6).tolist() for c in img]
                                                      for img in self.coefficients]
                if self.model != "paper" else [np.round(c, 6).tolist() for c in self.coefficients],
                "residuals": self.residuals}


def _folds(valid: np.ndarray, folds: int = FOLDS, block: int = BLOCK_TEXELS) -> np.ndarray:
    """(h, w) fold number of each texel: blocks of ``block`` texels dealt round ``folds`` folds."""
    h, w = valid.shape
    jj, ii = np.mgrid[0:h, 0:w]
    by, bx = jj // block, ii // block
    return (bx + 2 * by + (by // 2)) % folds


def _fit_one(x: np.ndarray, t: np.ndarray, model: str) -> list:
    return [np.linalg.lstsq(_basis(x, model, c), t[:, c], rcond=None)[0] for c in range(3)]


def _predict(x: np.ndarray, coef: list, model: str) -> np.ndarray:
    return np.stack([_basis(x, model, c) @ coef[c] for c in range(3)], axis=1)


def fit_colour(btf_images, scan_images, valid=None, *, models=COLOUR_MODELS, paper_factors=None,
               folds: int = FOLDS) -> ColourCalibration:
    """Fit the scanner-to-dome colour transform of each image and choose the model by held-out error.

    Parameters
    ----------
    btf_images, scan_images : four (h, w, 3) linear images each, on the same texel grid (the
        sample's own images and :func:`overlap_scans`).
    valid : (h, w) bool, the texels to use (default all).
    models : the candidate models (see the module docstring).
    paper_factors : (3,) the engine's eq. 3-5 factors over the whole images, for the "paper"
        candidate; default: the ratio of the overlap's means.
    folds : spatial folds of the held-out error.

    Returns
    -------
    :class:`ColourCalibration` of the model with the lowest held-out RMSE.
    """
    if len(btf_images) != 4 or len(scan_images) != 4:
        raise BTFValueError(f"{len(btf_images)} BTF and {len(scan_images)} scan images; expected four of each")
    shape = np.shape(btf_images[0])[:2]
    valid = np.ones(shape, bool) if valid is None else np.asarray(valid, bool)
    if valid.sum() < 64:
        raise BTFValueError(f"colour calibration: {int(valid.sum())} overlap texels; expected at least 64")
    fold = _folds(valid, folds)[valid]
    X = [np.asarray(s, np.float64)[valid] for s in scan_images]
    T = [np.asarray(b, np.float64)[valid] for b in btf_images]
    if paper_factors is None:
        paper_factors = np.mean([t.mean(axis=0) for t in T], axis=0) / np.maximum(
            np.mean([x.mean(axis=0) for x in X], axis=0), 1e-12)
    paper_factors = np.asarray(paper_factors, np.float64)
    residuals, fitted = {}, {}
    for model in models:
        held, fit, per_h, per_f = 0.0, 0.0, [], []
        coefs = []
        for x, t in zip(X, T):
            if model == "paper":
                pred_h = pred_f = x * paper_factors
                coefs.append(paper_factors.copy())
            else:
                pred_h = np.empty_like(t)
                for f in range(folds):
                    tr, te = fold != f, fold == f
                    if te.any():
                        pred_h[te] = _predict(x[te], _fit_one(x[tr], t[tr], model), model)
                coef = _fit_one(x, t, model)
                coefs.append(coef)
                pred_f = _predict(x, coef, model)
            eh, ef = float(np.mean((pred_h - t) ** 2)), float(np.mean((pred_f - t) ** 2))
            held += eh / 4
            fit += ef / 4
            per_h.append(round(float(np.sqrt(eh)), 6))
            per_f.append(round(float(np.sqrt(ef)), 6))
        level = float(np.sqrt(np.mean([np.mean(t ** 2) for t in T])))
        residuals[model] = {"held_out_rmse": round(float(np.sqrt(held)), 6), "fit_rmse": round(float(np.sqrt(fit)), 6),
                            "held_out_relative": round(float(np.sqrt(held)) / max(level, 1e-12), 5),
                            "held_out_per_image": per_h, "fit_per_image": per_f}
        fitted[model] = coefs
    best = min(models, key=lambda m: residuals[m]["held_out_rmse"])
    residuals = {"chosen": best, "folds": folds, "block_texels": BLOCK_TEXELS, "texels": int(valid.sum()),
                 "meaning": "RMSE of the predicted dome values (linear) against the sample's, held out in spatial "
                            "folds and on the fit itself, per image in scan order", "models": residuals}
    return ColourCalibration(best, fitted[best], residuals)


# ---- descriptors ------------------------------------------------------------------------------

@dataclass
class DescriptorCalibration:
    """How the scans' surface descriptors are brought to the sample's.

    kind : the descriptor ("difference" or "normals"); model : "standardise" or "affine".
    matrix : (3, 2) for "affine": ``raw_btf ~= [raw_scan, 1] @ matrix``.
    residuals : held-out RMSE of each model in units of the sample's standard deviation.
    """

    kind: str
    model: str
    matrix: np.ndarray | None = None
    residuals: dict = field(default_factory=dict)

    def apply(self, raw) -> np.ndarray:
        """Raw scan descriptors (..., 2) in the sample's raw units ("affine") or unchanged."""
        raw = np.asarray(raw, np.float64)
        if self.model != "affine":
            return raw
        return raw @ self.matrix[:2] + self.matrix[2]

    def to_json(self) -> dict:
        return {"kind": self.kind, "model": self.model,
                "matrix": None if self.matrix is None else np.round(self.matrix, 6).tolist(),
                "residuals": self.residuals}


def fit_descriptors(btf_images, scan_images, valid, kind: str, btf_dirs, scan_dirs, *,
                    folds: int = FOLDS) -> DescriptorCalibration:
    """Fit the descriptor calibration of ``kind`` on the overlap (colour-calibrated ``scan_images``)."""
    raw_b = desc.raw_surface(btf_images, kind, btf_dirs)[valid]
    raw_s = desc.raw_surface(scan_images, kind, scan_dirs)[valid]
    sd_b = raw_b.std(axis=0, ddof=1)
    if np.any(sd_b <= 1e-12) or np.any(raw_s.std(axis=0, ddof=1) <= 1e-12):
        raise BTFValueError(f"descriptor calibration ({kind}): a flat descriptor on the overlap; expected relief")
    fold = _folds(valid, folds)[valid]
    A = np.concatenate([raw_s, np.ones((raw_s.shape[0], 1))], axis=1)

    def std_pred(tr, te):
        m_s, s_s = raw_s[tr].mean(0), raw_s[tr].std(0, ddof=1)
        m_b, s_b = raw_b[tr].mean(0), raw_b[tr].std(0, ddof=1)
        return (raw_s[te] - m_s) / s_s * s_b + m_b

    def aff_pred(tr, te):
        return A[te] @ np.linalg.lstsq(A[tr], raw_b[tr], rcond=None)[0]

    res = {}
    for name, pred in (("standardise", std_pred), ("affine", aff_pred)):
        err = np.empty_like(raw_b)
        for f in range(folds):
            tr, te = fold != f, fold == f
            if te.any():
                err[te] = pred(tr, te) - raw_b[te]
        res[name] = round(float(np.sqrt(np.mean((err / sd_b) ** 2))), 5)
    best = min(res, key=res.get)
    matrix = np.linalg.lstsq(A, raw_b, rcond=None)[0] if best == "affine" else None
    return DescriptorCalibration(kind, best, matrix, {"held_out_rmse_in_sample_std": res, "chosen": best})


def blur(images, sigma: float) -> list:
    """Four (h, w, 3) images blurred by a Gaussian of ``sigma`` texels (edges reflected), float32."""
    if sigma <= 0:
        return [np.asarray(im, np.float32) for im in images]
    return [ndimage.gaussian_filter(np.asarray(im, np.float32), (sigma, sigma, 0), mode="reflect") for im in images]


def fit_blur(btf_images, scan_images, valid, sigmas=BLUR_SIGMAS, *, model: str = "affine") -> tuple[float, dict]:
    """The Gaussian blur of the sample's images that best matches the scans' resolution.

    For each sigma the sample's blurred images are predicted from the scans by a colour fit
    (``model``), and the held-out residual is divided by the blurred images' own spread (their RMS
    about the per-channel mean): blurring alone shrinks the spread of what is predicted, and the
    plain residual with it, so the plain residual would always ask for more blur. The relative
    residual is ``sqrt(1 - r^2)`` for the held-out correlation r; the sigma with the smallest wins.
    """
    res = {}
    for s in sigmas:
        Bs = blur(btf_images, s)
        c = fit_colour(Bs, scan_images, valid, models=(model,))
        spread = np.sqrt(np.mean([np.mean((np.asarray(b)[valid] - np.asarray(b)[valid].mean(0)) ** 2) for b in Bs]))
        res[float(s)] = c.residuals["models"][model]["held_out_rmse"] / max(float(spread), 1e-12)
    best = min(res, key=res.get)
    return best, {"sigma_texels": best, "held_out_relative_residual_by_sigma": {f"{k:g}": round(v, 5)
                                                                                 for k, v in res.items()},
                  "colour_model_used": model,
                  "meaning": "held-out RMSE of the colour fit over the RMS spread of the blurred sample images"}


@dataclass
class Calibration:
    """Resolution, colour and descriptor calibration of a scan set against a sample (see the module
    docstring). ``blur_sigma``: the Gaussian (texels) applied to the sample's images before its
    constraint vectors are built."""

    colour: ColourCalibration
    descriptors: dict  # kind -> DescriptorCalibration
    location: object = None
    blur_sigma: float = 0.0
    blur_record: dict = field(default_factory=dict)

    def btf_images(self, images) -> list:
        """The sample's four images as the constraint vectors use them (blurred by ``blur_sigma``)."""
        return blur(images, self.blur_sigma)

    def to_json(self) -> dict:
        return {"blur": self.blur_record or {"sigma_texels": self.blur_sigma}, "colour": self.colour.to_json(),
                "descriptors": {k: d.to_json() for k, d in self.descriptors.items()},
                "location": None if self.location is None else self.location.to_json()}


def calibrate(btf_images, scans, location, btf_dirs, scan_dirs, *, paper_factors=None, kinds=desc.KINDS,
              colour_models=COLOUR_MODELS, blur_sigmas=BLUR_SIGMAS) -> Calibration:
    """Resolution, colour and descriptor calibration on the located overlap.

    Parameters
    ----------
    btf_images : the sample's four (h, w, 3) images (scan order); scans : the scan set.
    location : a found :class:`~btf_core.extrapolate.locate.Location`.
    btf_dirs, scan_dirs : (4, 3) light directions of the BTF images and of the scans (for "normals").
    paper_factors : (3,) eq. 3-5 factors over the whole images (the "paper" candidate).
    blur_sigmas : candidate sigmas of the resolution match; ``(0,)`` switches it off.
    """
    S, valid = overlap_scans(scans, location)
    sigma, blur_rec = fit_blur(btf_images, S, valid, blur_sigmas) if len(blur_sigmas) > 1 else \
        (float(blur_sigmas[0]), {"sigma_texels": float(blur_sigmas[0])})
    Bb = blur(btf_images, sigma)
    col = fit_colour(Bb, S, valid, models=colour_models, paper_factors=paper_factors)
    Sc = [col.apply(k, s) for k, s in enumerate(S)]
    dcal = {kind: fit_descriptors(Bb, Sc, valid, kind, btf_dirs, scan_dirs) for kind in kinds}
    return Calibration(col, dcal, location, sigma, blur_rec)
