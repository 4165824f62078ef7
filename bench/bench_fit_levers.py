"""What limits the fitted material's fidelity (issue 23, part 4): each lever measured on its own.

``bench/bench_fidelity.py`` renders the fitted Principled material in Cycles and compares it with
the BTF's own rendering (the core's reference renderer). Its figures for cloth and fibre stay below
the goal (32 dB). This bench takes them apart, in numpy, on the same 32^2 sample BTFs, scene and
metric (``btf_core.evaluate.image_metrics`` at the reference's preview exposure):

* **fitted maps, filtered as Cycles filters them**: the fitted maps bilinearly interpolated (what an
  image texture's Linear interpolation does), the Principled model (:mod:`btf_core.fit.principled`)
  evaluated on the interpolated parameters. Beside it, against Cycles' own render of the texture set
  where ``bench_fidelity.py`` left one (``fitted.exr``): how well the numpy render stands for Cycles.
* **the same fit, the BTF's filtering**: the Principled model evaluated at the four texels around a
  point and blended with the bilinear weights, as the reference blends the BTF's ABRDFs. The gap to
  the line above is what filtering the parameters instead of the reflectance costs when a 32-texel
  sample is magnified to 6 pixels a texel; the figure is what this very fit would score if it
  were filtered as the BTF is.
* **anisotropic specular**: each texel fitted again with Principled's Anisotropic and Anisotropic
  Rotation as Cycles maps them (``svm/closure.h``: ``alpha_x = r^2 / aspect``, ``alpha_y = r^2 *
  aspect``, ``aspect = sqrt(1 - 0.9 anisotropic)``, the tangent rotated about the normal; anisotropic
  GGX D and Smith Lambda as ``bsdf_microfacet.h``; the energy compensation reads its tables at
  ``sqrt(sqrt(alpha_x alpha_y)) = r``, so it is unchanged), base colour, roughness and level free
  with it, the normal kept; a Levenberg-Marquardt with forward differences, from four rotations.
  Its held-out log RMSE beside the isotropic fit's, and its rendering.
* **a coat**: each texel fitted again with Principled's Coat Weight and Coat Roughness (a dielectric
  GGX lobe of IOR 1.5 on the surface's own normal, the layers below attenuated by one minus its
  directional albedo for the view, as Cycles layers a white-tinted coat; not checked against Cycles
  renders), the same way.
* **without compression**: the fit on the truth's own ABRDFs at the sample's texels (a full-rank
  RGB BTF of the synthetic material, what the sample would be without its SVD), rendered against that
  BTF's rendering: what the fidelity would be if the sample held the material exactly.
* where the truth is anisotropic (the fibre's strands), how the fitted rotations lie against the
  truth's tangents.
* for scale, the fitted maps and the BTF against the synthetic truth.

Usage::

    .venv/bin/python bench/bench_fit_levers.py [--materials leather,cloth] [--levers coat,filtering]
        [--work build/bench_fidelity] [--size 192x192] [--no-docs]

Sample BTFs are read from (or written to) ``--work/<material>/sample.btf`` with bench_fidelity's
settings. Each run keeps its figures in ``<work>/<material>/fit_levers.json`` (levers not run keep
their last figures) and writes ``docs/fit_levers_table.md`` from all of them. About 6 minutes a
family on this 2-core machine, most of it the two refits (forward differences: a measurement, not a
fit to ship).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from btf_core.evaluate import image_metrics  # noqa: E402
from btf_core.files import read  # noqa: E402
from btf_core.fit import fit as fitmod  # noqa: E402
from btf_core.fit import principled as pm  # noqa: E402
from btf_core.fit.fit import FitOptions, fit_btf  # noqa: E402
from btf_core.render import Scene, preview_exposure, render_btf, render_function, render_truth  # noqa: E402

MATERIALS = ("leather", "wallpaper", "wood", "cloth", "fibre")
#: Cycles' Principled: the roughness aspect at Anisotropic 1 is sqrt(0.1)
ANISO_SPAN = 0.9


def _corners(u, v, H, W):
    """The four texels around texel coordinates (u, v) (centres at integers, wrapped) and their
    bilinear weights: list of (row, column, weight)."""
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fx, fy = u - x0, v - y0
    return [((y0 + dy) % H, (x0 + dx) % W, (fx if dx else 1 - fx) * (fy if dy else 1 - fy))
            for dy in (0, 1) for dx in (0, 1)]


def _bilinear(M, u, v):
    """Map ``M`` (H, W) or (H, W, c) read bilinearly at (u, v): (m, c)."""
    H, W = M.shape[:2]
    Mf = M.reshape(H, W, -1)
    return sum(w[:, None] * Mf[y, x] for y, x, w in _corners(u, v, H, W))


def _rotate(p, axis, angle):
    """Rodrigues' rotation of vectors ``p`` (n, 3) about unit ``axis`` (n, 3) by ``angle`` (n,)
    (Cycles' ``rotate_around_axis``)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return p * c + np.cross(axis, p) * s + axis * np.sum(axis * p, axis=1, keepdims=True) * (1 - c)


def _lambda(ax2, ay2, w):
    """Anisotropic GGX Smith Lambda of local directions ``w`` (..., 3)."""
    return 0.5 * (np.sqrt(1 + (ax2 * w[..., 0] ** 2 + ay2 * w[..., 1] ** 2) / np.maximum(w[..., 2] ** 2, 1e-12)) - 1)


def anisotropic_ratio(normal, light, view, roughness, anisotropy, rotation_rad):
    """How much Cycles' anisotropic GGX changes the isotropic specular lobe: D_a / D_iso times
    (1 + Lambda_iso) / (1 + Lambda_a), in the specular layer's frame (the normal Cycles corrects for
    the view; X from the tangent, +x of the texture rotated about the shading normal).

    ``normal`` (..., 3), ``light``, ``view`` (..., 3), ``roughness``, ``anisotropy`` in [0, 1],
    ``rotation_rad`` (...) all broadcast to one shape (..., 3) / (...). Returns (...)."""
    N, L, V = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (normal, light, view)))
    shape = N.shape[:-1]
    r, a, phi = (np.broadcast_to(np.asarray(x, np.float64), shape).reshape(-1)
                 for x in (roughness, anisotropy, rotation_rad))
    N, L, V = (x.reshape(-1, 3) for x in (N, L, V))
    Ns = pm.valid_reflection_normal(N, V)
    T = _rotate(np.tile([1.0, 0.0, 0.0], (N.shape[0], 1)), N, phi)
    Y = np.cross(Ns, T)
    Y /= np.linalg.norm(Y, axis=1, keepdims=True)
    X = np.cross(Y, Ns)
    Hh = L + V
    Hh /= np.linalg.norm(Hh, axis=1, keepdims=True)

    def local(w):
        return np.stack([np.sum(X * w, 1), np.sum(Y * w, 1), np.sum(Ns * w, 1)], -1)

    h, v, l_ = local(Hh), local(V), local(L)
    aspect = np.sqrt(1 - ANISO_SPAN * np.clip(a, 0, 1))
    r2 = np.clip(r, 0, 1) ** 2
    ax, ay = r2 / aspect, r2 * aspect
    d_a = 1 / (np.pi * ax * ay * ((h[:, 0] / ax) ** 2 + (h[:, 1] / ay) ** 2 + h[:, 2] ** 2) ** 2)
    al2 = np.maximum(r2 * r2, 1e-12)
    c2 = np.minimum(h[:, 2] ** 2, 1)
    d_i = al2 / (np.pi * ((1 - c2) + al2 * c2) ** 2)
    lam_i = _lambda(al2, al2, v) + _lambda(al2, al2, l_)
    lam_a = _lambda(ax * ax, ay * ay, v) + _lambda(ax * ax, ay * ay, l_)
    return (d_a / d_i * (1 + lam_i) / (1 + lam_a)).reshape(shape)


def coat_albedo(mu, roughness):
    """Directional albedo of Principled's coat (dielectric GGX, IOR 1.5) for view cosines ``mu``: the
    same tables and energy compensation as the specular layer (:func:`btf_core.fit.principled.lobes`)."""
    t = pm.tables()
    f0 = pm.F0_IOR15
    r = np.clip(np.asarray(roughness, np.float64), 0.0, 1.0)
    mu = np.clip(np.asarray(mu, np.float64), 0.0, 1.0)
    E = np.maximum(pm.lookup(t["E"], r, mu), 1e-6)
    sfr = pm.lookup(t["s"], r, mu, np.sqrt(np.sqrt(f0)))
    e_avg = pm.lookup(t["E_avg"], r)
    fss = pm.fresnel_dielectric_fss(1.5)
    fms = fss * e_avg / (1.0 - fss * (1.0 - e_avg))
    return (E + fms * (1.0 - E)) * (f0 + (1.0 - f0) * sfr)


def principled(base, r, lev, N, L, V, sheen=None, sheen_r=0.5, aniso=None, rotation=None, coat=None, coat_r=None):
    """The fit's Principled model (pm.lobes, Blender 5.0's bump terminator) per row: (m, 3); with
    ``aniso`` the specular layer made anisotropic (the sheen layer and the diffuse weight stay); with
    ``coat`` (weight) and ``coat_r`` (roughness) a coat on top, on the surface's own normal (the
    material leaves Coat Normal unconnected): its GGX lobe (IOR 1.5), and everything below it
    attenuated by ``1 - coat * albedo(view)``, as Cycles layers it (white Coat Tint)."""
    d = pm.directions(N, L, V)
    kw = dict(s_dot_l=d["s_dot_l"], s_dot_v=d["s_dot_v"], s_dot_h=d["s_dot_h"], l_z=d["l_z"], n_z=d["n_z"])
    P, Q = pm.lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], r, lev, l_dot_t=d["l_dot_t"],
                    l_dot_b=d["l_dot_b"], sheen_weight=sheen, sheen_roughness=sheen_r, **kw)
    if aniso is not None:
        ratio = anisotropic_ratio(N, L, V, r, aniso, rotation)
        P0, Q0 = pm.lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], r, lev, **kw)
        keep = np.where(P0 > 0, P / np.where(P0 > 0, P0, 1.0), 1.0)  # what the sheen leaves of the layers below
        Q = Q + keep * Q0 * (ratio - 1.0)
    out = np.asarray(base) * P[..., None] + Q[..., None]
    if coat is not None:
        z = np.zeros_like(np.asarray(N, np.float64))
        z[..., 2] = 1.0
        dz = pm.directions(z, L, V)
        _, Qc = pm.lobes(dz["n_dot_l"], dz["n_dot_v"], dz["n_dot_h"], dz["h_dot_v"], coat_r, 0.5)
        below = 1.0 - coat * coat_albedo(np.asarray(V)[..., 2], coat_r)
        out = below[..., None] * out + (coat * Qc)[..., None]
    return out


class _Refit:
    """Every texel of a sample BTF fitted again with two more parameters, from the isotropic fit: base
    colour, roughness and level free with them, the normal and the sheen kept; a Levenberg-Marquardt
    with forward differences (a measurement, not a fit to ship)."""

    def __init__(self, btf, res, opts):
        train, hold = fitmod.choose_pairs(btf, opts.pairs, opts.holdout, opts.seed)
        rows = np.arange(btf.width * btf.height)
        self.L, self.V, _ = fitmod._pair_dirs(btf, train)
        self.Lh, self.Vh, _ = fitmod._pair_dirs(btf, hold)
        self.obs, self.hobs = fitmod.decode_block(btf, rows, train), fitmod.decode_block(btf, rows, hold)
        self.N = res.normal.reshape(-1, 3)
        self.n = self.N.shape[0]
        self.sw = None if res.sheen is None else res.sheen.reshape(-1)
        self.sr = res.constants.get("sheen_roughness", 0.5)
        self.eps = opts.eps
        self.shape = (btf.height, btf.width)
        self.x_iso = np.column_stack([res.base_color.reshape(-1, 3), res.roughness.reshape(-1),
                                      res.specular.reshape(-1), np.zeros((self.n, 2))])

    def values(self, x, lever, Ld, Vd):
        n, m = self.n, Ld.shape[0]
        rep = lambda q: np.repeat(q, m, axis=0)  # noqa: E731
        kw = {}
        if lever == "anisotropy":
            # the anisotropy as a doubled-angle vector (a cos 2phi, a sin 2phi): smooth through a = 0,
            # where the rotation means nothing
            kw = dict(aniso=rep(np.minimum(np.hypot(x[:, 5], x[:, 6]), 1.0)),
                      rotation=rep(0.5 * np.arctan2(x[:, 6], x[:, 5])))
        elif lever == "coat":
            kw = dict(coat=rep(x[:, 5]), coat_r=rep(x[:, 6]))
        out = principled(rep(x[:, :3]), rep(x[:, 3]), rep(x[:, 4]), rep(self.N), np.tile(Ld, (n, 1)),
                         np.tile(Vd, (n, 1)), None if self.sw is None else rep(self.sw), self.sr, **kw)
        return out.reshape(n, m, 3)

    def _log_err(self, v, o):
        return np.log(np.maximum(v, 0) + self.eps) - np.log(np.maximum(o, 0) + self.eps)

    def held_out(self, x, lever):
        return float(np.sqrt(np.mean(self._log_err(self.values(x, lever, self.Lh, self.Vh), self.hobs) ** 2)))

    def fit(self, lever, starts, lo2, hi2, iterations=15):
        """(x (n, 7), seconds) from the best of ``starts`` ((2,) values of the two parameters)."""
        n = self.n
        resid = lambda x: self._log_err(self.values(x, lever, self.L, self.V), self.obs).reshape(n, -1)  # noqa: E731
        lo = np.array([0, 0, 0, 0.05, 0, *lo2])
        hi = np.array([1, 1, 1, 1, 1, *hi2])
        x = cost = None
        for st in starts:
            t = self.x_iso.copy()
            t[:, 5], t[:, 6] = st
            c = np.sum(resid(t) ** 2, 1)
            if x is None:
                x, cost = t, c
            else:
                b = c < cost
                x[b], cost[b] = t[b], c[b]
        damp = np.full(n, 1e-2)
        t0 = time.perf_counter()
        for _ in range(iterations):
            r0 = resid(x)
            J = np.empty(r0.shape + (7,))
            for k in range(7):
                xp = x.copy()
                xp[:, k] += 1e-4
                J[..., k] = (resid(xp) - r0) / 1e-4
            A = np.einsum("nmi,nmj->nij", J, J)
            g = np.einsum("nmi,nm->ni", J, r0)
            diag = np.einsum("nii->ni", A)
            step = -np.linalg.solve(A + (damp[:, None] * (diag + 1e-9))[:, :, None] * np.eye(7)[None],
                                    g[..., None])[..., 0]
            trial = np.clip(x + step, lo, hi)
            c = np.sum(resid(trial) ** 2, 1)
            ok = c < cost
            x[ok], cost[ok] = trial[ok], c[ok]
            damp = np.where(ok, damp / 3, damp * 4)
        return x, time.perf_counter() - t0

    def maps(self, x):
        H, W = self.shape
        return {"base": x[:, :3].reshape(H, W, 3), "roughness": x[:, 3].reshape(H, W),
                "level": x[:, 4].reshape(H, W), "extra": x[:, 5:7].reshape(H, W, 2)}


def fit_anisotropic(btf, res, opts, iterations=15, log=print):
    """The anisotropic refit (Cycles' Anisotropic and Anisotropic Rotation, from four rotations):
    its maps (``extra``: the doubled-angle vector), and the held-out log RMSE before and after."""
    rf = _Refit(btf, res, opts)
    starts = [(0.6 * np.cos(np.radians(2 * d)), 0.6 * np.sin(np.radians(2 * d))) for d in (0, 45, 90, 135)]
    x, sec = rf.fit("anisotropy", starts, (-1, -1), (1, 1), iterations)
    a = np.minimum(np.hypot(x[:, 5], x[:, 6]), 1.0)
    log(f"  anisotropic refit: {iterations} iterations in {sec:.0f} s; anisotropy median {np.median(a):.2f}, "
        f"90th percentile {np.percentile(a, 90):.2f}")
    return rf.maps(x), rf.held_out(rf.x_iso, "iso"), rf.held_out(x, "anisotropy")


def fit_coat(btf, res, opts, iterations=15, log=print):
    """The coat refit (Coat Weight and Coat Roughness per texel, from three coat roughnesses): its
    maps (``extra``: weight, roughness), and the held-out log RMSE before and after."""
    rf = _Refit(btf, res, opts)
    x, sec = rf.fit("coat", [(0.3, 0.05), (0.3, 0.15), (0.3, 0.4)], (0.0, 0.02), (1.0, 1.0), iterations)
    log(f"  coat refit: {iterations} iterations in {sec:.0f} s; coat weight median {np.median(x[:, 5]):.2f}, "
        f"90th percentile {np.percentile(x[:, 5], 90):.2f}; coat roughness median {np.median(x[:, 6]):.2f}")
    return rf.maps(x), rf.held_out(rf.x_iso, "iso"), rf.held_out(x, "coat")


def tangent_agreement(maps, truth, btf, min_anisotropy=0.5):
    """Mean cos(2 (phi_fit - phi_true)) over texels whose truth is anisotropic (GGX alpha along the
    tangent below that across it) and whose fit is at least ``min_anisotropy``: +1 aligned, -1
    perpendicular, 0 unrelated; and the texels counted. None where the truth is isotropic."""
    x0, y0 = truth.record["sample"]["origin_texels"]
    j, i = np.meshgrid(np.arange(btf.width), np.arange(btf.height))
    p = truth.pitch_mm
    tm = truth.material.maps(((x0 + j).ravel() + 0.5) * p, ((y0 + i).ravel() + 0.5) * p)
    strand = tm["alpha"] < 0.8 * tm["alpha_b"]
    f = maps["extra"].reshape(-1, 2)
    a, phi = np.hypot(f[:, 0], f[:, 1]), 0.5 * np.arctan2(f[:, 1], f[:, 0])
    sel = strand & (a >= min_anisotropy)
    if not sel.any():
        return None
    true_phi = np.arctan2(tm["tangent"][:, 1], tm["tangent"][:, 0])
    return float(np.mean(np.cos(2 * (phi[sel] - true_phi[sel])))), int(sel.sum())


class _FitRender:
    """Renderings of a fit's maps on a scene, the parameters filtered or the reflectance."""

    def __init__(self, res, scene, btf):
        self.res, self.scene, self.btf = res, scene, btf
        self.sheen_r = res.constants.get("sheen_roughness", 0.5)

    def _render(self, fn):
        b = self.btf
        return render_function(fn, self.scene, b.width, b.height, b.pitch_mm)

    def param_filtered(self, base, rough, level, extra=None, lever=None):
        """The maps bilinearly interpolated, the model on the result; ``extra`` (H, W, 2): the
        refit's two maps for ``lever`` ("anisotropy": the doubled-angle vector; "coat")."""
        res = self.res

        def fn(u, v, L, V):
            N = _bilinear(res.normal, u, v)
            N /= np.linalg.norm(N, axis=1, keepdims=True)
            sw = None if res.sheen is None else _bilinear(res.sheen, u, v)[:, 0]
            kw = {}
            if extra is not None:
                f = _bilinear(extra, u, v)
                if lever == "anisotropy":
                    kw = dict(aniso=np.minimum(np.hypot(f[:, 0], f[:, 1]), 1.0),
                              rotation=0.5 * np.arctan2(f[:, 1], f[:, 0]))
                else:
                    kw = dict(coat=f[:, 0], coat_r=f[:, 1])
            return principled(_bilinear(base, u, v), _bilinear(rough, u, v)[:, 0], _bilinear(level, u, v)[:, 0],
                              N, L, V, sw, self.sheen_r, **kw)
        return self._render(fn)

    def brdf_filtered(self):
        res = self.res

        def fn(u, v, L, V):
            out = 0.0
            for y, x, w in _corners(u, v, self.btf.height, self.btf.width):
                sw = None if res.sheen is None else res.sheen[y, x]
                out = out + w[:, None] * principled(res.base_color[y, x], res.roughness[y, x], res.specular[y, x],
                                                    res.normal[y, x], L, V, sw, self.sheen_r)
            return out
        return self._render(fn)


def truth_btf(btf, truth):
    """The truth's ABRDFs at the sample's texels as a full-rank RGB BTF (exact to rounding)."""
    from btf_core.model import CompressedBTF, Factor
    x0, y0 = truth.record["sample"]["origin_texels"]
    j, i = np.meshgrid(np.arange(btf.width), np.arange(btf.height))
    vals = truth.abrdf((x0 + j).ravel(), (y0 + i).ravel(), btf.lights.vectors, btf.views.vectors)
    vals = vals.reshape(vals.shape[0], -1, 3)  # (texels, views x lights, 3): lights fastest
    factors = []
    for c in range(3):
        U, S, Vt = np.linalg.svd(vals[..., c].T.astype(np.float64), full_matrices=False)
        factors.append(Factor(U, Vt.T * S, S))
    return CompressedBTF("dfmf", factors, btf.width, btf.height, btf.lights, btf.views, colour_model=0,
                         ppmm=btf.ppmm)


LEVERS = ("filtering", "anisotropy", "coat", "uncompressed")


def _measure(m, d, levers, W, H, log=print):
    """The figures of one material (dict), for the levers asked."""
    from btf_core.imageio import read_image
    from btf_core.synth.generate import SynthOptions, synthesize
    from btf_core.synth.truth import load_truth
    if not (d / "sample.btf").is_file():  # bench_fidelity's settings
        synthesize(m, d, SynthOptions(size=(32, 32), sample_size=(32, 32), k=(16, 8, 8), dpi=100.0,
                                      supersample=1, lamp_samples=2), log=lambda *a: None)
    btf = read(d / "sample.btf")
    opts = FitOptions()
    res = fit_btf(btf, opts)
    sc = Scene.default_for(btf.width * btf.pitch_mm, btf.height * btf.pitch_mm, size=(W, H))
    ref = render_btf(btf, sc)
    ex = preview_exposure(ref, sc)
    truth = render_truth(load_truth(d), sc)
    fr = _FitRender(res, sc, btf)
    psnr = lambda a, b: image_metrics(a, b, ex)["psnr_db"]  # noqa: E731
    iso = fr.param_filtered(res.base_color, res.roughness, res.specular)
    cycles = d / "fitted.exr"
    row = {"iso": psnr(iso, ref), "vs_cycles": psnr(iso, read_image(cycles)[0][..., :3]) if cycles.is_file() else None,
           "iso_truth": psnr(iso, truth), "btf_truth": psnr(ref, truth), "sheen": res.sheen is not None,
           "iso_hold": res.stats["holdout"]["log_rmse"]}
    log(f"{m}: fitted maps (numpy) {row['iso']:.1f} dB against the BTF"
        + ("" if row["vs_cycles"] is None else f", {row['vs_cycles']:.1f} dB against Cycles' render"))
    if "filtering" in levers:
        row["ceiling"] = psnr(fr.brdf_filtered(), ref)
        log(f"  the BTF's filtering: {row['ceiling']:.1f} dB")
    for lever, fit in (("anisotropy", fit_anisotropic), ("coat", fit_coat)):
        if lever not in levers:
            continue
        maps, iso_hold, hold = fit(btf, res, opts, log=log)
        img = fr.param_filtered(maps["base"], maps["roughness"], maps["level"], maps["extra"], lever)
        row[lever] = {"psnr": psnr(img, ref), "truth": psnr(img, truth), "iso_hold": iso_hold, "hold": hold}
        if lever == "anisotropy":
            agree = tangent_agreement(maps, load_truth(d), btf)
            if agree is not None:
                row[lever]["tangent_agreement"] = list(agree)
                log(f"  the fitted tangents against the truth's strands: mean cos 2 dphi {agree[0]:+.2f} over "
                    f"{agree[1]} anisotropic texels (-1: across them, where Cycles' rougher axis belongs)")
        log(f"  {lever}: {row[lever]['psnr']:.1f} dB (held-out log RMSE {iso_hold:.3f} -> {hold:.3f}); against "
            f"the truth {row[lever]['truth']:.1f} dB (fitted {row['iso_truth']:.1f}, the BTF {row['btf_truth']:.1f})")
    if "uncompressed" in levers:
        tb = truth_btf(btf, load_truth(d))
        tres = fit_btf(tb, opts)
        tref = render_btf(tb, sc)
        ft = _FitRender(tres, sc, btf)  # the sample's pitch (the full-rank BTF has the same)
        img = ft.param_filtered(tres.base_color, tres.roughness, tres.specular)
        row["uncompressed"] = {"iso": image_metrics(img, tref, preview_exposure(tref, sc))["psnr_db"],
                               "iso_hold": tres.stats["holdout"]["log_rmse"]}
        u = row["uncompressed"]
        log(f"  without compression: fitted {u['iso']:.1f} dB (held-out log RMSE {u['iso_hold']:.3f})")
    return row


def table(results: dict) -> str:
    dash = "—"
    f1 = lambda v: dash if v is None else f"{v:.1f} dB"  # noqa: E731
    head = ("| material | fitted maps, filtered as Cycles (numpy; against Cycles' render) | the same fit, the BTF's "
            "filtering | anisotropic refit (held-out log RMSE) | coat refit (held-out log RMSE) | isotropic "
            "held-out log RMSE | against the truth: fitted / anisotropic / coat / the BTF | without compression: "
            "fitted (held-out log RMSE) |\n|---|---|---|---|---|---|---|---|\n")
    body = ""
    for m in [k for k in MATERIALS if k in results] + [k for k in results if k not in MATERIALS]:
        r = results[m]
        an, co, un = r.get("anisotropy"), r.get("coat"), r.get("uncompressed")
        lever = lambda x: dash if x is None else f"{x['psnr']:.1f} dB ({x['hold']:.3f})"  # noqa: E731
        iso_hold = r.get("iso_hold")
        cyc = "" if r.get("vs_cycles") is None else f" ({r['vs_cycles']:.1f} dB)"
        unc = dash if un is None else f"{un['iso']:.1f} dB ({un['iso_hold']:.3f})"
        body += (f"| {m}{' (sheen)' if r['sheen'] else ''} | {r['iso']:.1f} dB{cyc} | {f1(r.get('ceiling'))} | "
                 f"{lever(an)} | {lever(co)} | {dash if iso_hold is None else format(iso_hold, '.3f')} | "
                 f"{r['iso_truth']:.1f} / {dash if an is None else format(an['truth'], '.1f')} / "
                 f"{dash if co is None else format(co['truth'], '.1f')} / {r['btf_truth']:.1f} dB | {unc} |\n")
    note = ("\nPSNR against the BTF's rendering (the reference renderer, the cylinder scene of "
            "`bench/bench_fidelity.py`, 192 x 192 px) unless named; 32^2-texel Dome I samples (k = 16, 8, 8), `btf "
            "fit` with its defaults, then each lever on its own. Measured with `bench/bench_fit_levers.py` (each "
            "run updates its materials' figures in `<work>/<material>/fit_levers.json`).\n")
    return head + body + note


def main(argv=None) -> int:
    import json
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--materials", default=",".join(MATERIALS))
    p.add_argument("--levers", default=",".join(LEVERS), help=f"any of {', '.join(LEVERS)}")
    p.add_argument("--work", default=str(ROOT / "build" / "bench_fidelity"))
    p.add_argument("--size", default="192x192", help="render size WxH (default 192x192, as bench_fidelity)")
    p.add_argument("--no-docs", action="store_true")
    args = p.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    levers = [v for v in args.levers.split(",") if v]
    bad = [v for v in levers if v not in LEVERS]
    if bad:
        p.error(f"--levers {','.join(bad)}: expected any of {', '.join(LEVERS)}")
    for m in args.materials.split(","):
        store = Path(args.work) / m / "fit_levers.json"
        row = _measure(m, Path(args.work) / m, levers, W, H, log=lambda s: print(s, flush=True))
        old = json.loads(store.read_text()) if store.is_file() else {}
        store.write_text(json.dumps({**old, **row}, indent=1))
    results = {m: json.loads((Path(args.work) / m / "fit_levers.json").read_text()) for m in MATERIALS
               if (Path(args.work) / m / "fit_levers.json").is_file()}
    out = table(results)
    print("\n" + out)
    if not args.no_docs:
        (ROOT / "docs" / "fit_levers_table.md").write_text(out)
        print(f"wrote {ROOT / 'docs' / 'fit_levers_table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
