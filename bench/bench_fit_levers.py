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
* **without compression**: the same two fits on the truth's own ABRDFs at the sample's texels (a
  full-rank RGB BTF of the synthetic material, what the sample would be without its SVD), rendered
  against that BTF's rendering: what the fidelity would be if the sample held the material exactly.
* where the truth is anisotropic (the fibre's strands), how the fitted rotations lie against the
  truth's tangents.
* for scale, the fitted maps and the BTF against the synthetic truth.

Usage::

    .venv/bin/python bench/bench_fit_levers.py [--materials leather,cloth] [--work build/bench_fidelity]
        [--size 192x192] [--no-docs]

Sample BTFs are read from (or written to) ``--work/<material>/sample.btf`` with bench_fidelity's
settings. Writes ``docs/fit_levers_table.md``. About 5 minutes a family on this 2-core machine, most of
it the anisotropic refits (forward differences: a measurement, not a fit to ship).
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


def principled(base, r, lev, N, L, V, sheen=None, sheen_r=0.5, aniso=None, rotation=None):
    """The fit's Principled model (pm.lobes, Blender 5.0's bump terminator) per row: (m, 3); with
    ``aniso`` the specular layer made anisotropic (the sheen layer and the diffuse weight stay)."""
    d = pm.directions(N, L, V)
    kw = dict(s_dot_l=d["s_dot_l"], s_dot_v=d["s_dot_v"], s_dot_h=d["s_dot_h"], l_z=d["l_z"], n_z=d["n_z"])
    P, Q = pm.lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], r, lev, l_dot_t=d["l_dot_t"],
                    l_dot_b=d["l_dot_b"], sheen_weight=sheen, sheen_roughness=sheen_r, **kw)
    if aniso is not None:
        ratio = anisotropic_ratio(N, L, V, r, aniso, rotation)
        P0, Q0 = pm.lobes(d["n_dot_l"], d["n_dot_v"], d["n_dot_h"], d["h_dot_v"], r, lev, **kw)
        keep = np.where(P0 > 0, P / np.where(P0 > 0, P0, 1.0), 1.0)  # what the sheen leaves of the layers below
        Q = Q + keep * Q0 * (ratio - 1.0)
    return np.asarray(base) * P[..., None] + Q[..., None]


def fit_anisotropic(btf, res, opts, iterations=15, log=print):
    """Refit every texel of a sample BTF with anisotropic specular; returns the maps (dict) and the
    held-out log RMSE of the isotropic and the anisotropic fit on the fit's own held-out pairs."""
    train, hold = fitmod.choose_pairs(btf, opts.pairs, opts.holdout, opts.seed)
    rows = np.arange(btf.width * btf.height)
    L, V, _ = fitmod._pair_dirs(btf, train)
    Lh, Vh, _ = fitmod._pair_dirs(btf, hold)
    obs, hobs = fitmod.decode_block(btf, rows, train), fitmod.decode_block(btf, rows, hold)
    N = res.normal.reshape(-1, 3)
    n = N.shape[0]
    sw = None if res.sheen is None else res.sheen.reshape(-1)
    sr = res.constants.get("sheen_roughness", 0.5)
    eps = opts.eps

    def values(x, Ld, Vd):
        # x: base (3), roughness, level, and the anisotropy as a doubled-angle vector (a cos 2phi,
        # a sin 2phi), smooth through a = 0 where the rotation means nothing
        a = np.minimum(np.hypot(x[:, 5], x[:, 6]), 1.0)
        phi = 0.5 * np.arctan2(x[:, 6], x[:, 5])
        m = Ld.shape[0]
        rep = lambda q: np.repeat(q, m, axis=0)  # noqa: E731
        out = principled(rep(x[:, :3]), rep(x[:, 3]), rep(x[:, 4]), rep(N), np.tile(Ld, (n, 1)), np.tile(Vd, (n, 1)),
                         None if sw is None else rep(sw), sr, rep(a), rep(phi))
        return out.reshape(n, m, 3)

    def log_err(v, o):
        return np.log(np.maximum(v, 0) + eps) - np.log(np.maximum(o, 0) + eps)

    x_iso = np.column_stack([res.base_color.reshape(-1, 3), res.roughness.reshape(-1), res.specular.reshape(-1),
                             np.zeros((n, 2))])
    iso_hold = float(np.sqrt(np.mean(log_err(values(x_iso, Lh, Vh), hobs) ** 2)))
    resid = lambda x: log_err(values(x, L, V), obs).reshape(n, -1)  # noqa: E731
    lo = np.array([0, 0, 0, 0.05, 0, -1, -1.0])
    hi = np.array([1, 1, 1, 1, 1, 1, 1.0])
    x = cost = None
    for deg in (0, 45, 90, 135):
        t = x_iso.copy()
        t[:, 5], t[:, 6] = 0.6 * np.cos(np.radians(2 * deg)), 0.6 * np.sin(np.radians(2 * deg))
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
        step = -np.linalg.solve(A + (damp[:, None] * (diag + 1e-9))[:, :, None] * np.eye(7)[None], g[..., None])[..., 0]
        trial = np.clip(x + step, lo, hi)
        c = np.sum(resid(trial) ** 2, 1)
        ok = c < cost
        x[ok], cost[ok] = trial[ok], c[ok]
        damp = np.where(ok, damp / 3, damp * 4)
    an_hold = float(np.sqrt(np.mean(log_err(values(x, Lh, Vh), hobs) ** 2)))
    H, W = btf.height, btf.width
    a = np.minimum(np.hypot(x[:, 5], x[:, 6]), 1.0)
    log(f"  anisotropic refit: {iterations} iterations in {time.perf_counter() - t0:.0f} s; anisotropy median "
        f"{np.median(a):.2f}, 90th percentile {np.percentile(a, 90):.2f}")
    maps = {"base": x[:, :3].reshape(H, W, 3), "roughness": x[:, 3].reshape(H, W), "level": x[:, 4].reshape(H, W),
            "flow": x[:, 5:7].reshape(H, W, 2)}
    return maps, iso_hold, an_hold


def tangent_agreement(maps, truth, btf, min_anisotropy=0.5):
    """Mean cos(2 (phi_fit - phi_true)) over texels whose truth is anisotropic (GGX alpha along the
    tangent below that across it) and whose fit is at least ``min_anisotropy``: +1 aligned, -1
    perpendicular, 0 unrelated; and the texels counted. None where the truth is isotropic."""
    x0, y0 = truth.record["sample"]["origin_texels"]
    j, i = np.meshgrid(np.arange(btf.width), np.arange(btf.height))
    p = truth.pitch_mm
    tm = truth.material.maps(((x0 + j).ravel() + 0.5) * p, ((y0 + i).ravel() + 0.5) * p)
    strand = tm["alpha"] < 0.8 * tm["alpha_b"]
    f = maps["flow"].reshape(-1, 2)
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

    def param_filtered(self, base, rough, level, flow=None):
        res = self.res

        def fn(u, v, L, V):
            N = _bilinear(res.normal, u, v)
            N /= np.linalg.norm(N, axis=1, keepdims=True)
            sw = None if res.sheen is None else _bilinear(res.sheen, u, v)[:, 0]
            a = phi = None
            if flow is not None:
                f = _bilinear(flow, u, v)
                a, phi = np.minimum(np.hypot(f[:, 0], f[:, 1]), 1.0), 0.5 * np.arctan2(f[:, 1], f[:, 0])
            return principled(_bilinear(base, u, v), _bilinear(rough, u, v)[:, 0], _bilinear(level, u, v)[:, 0],
                              N, L, V, sw, self.sheen_r, a, phi)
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--materials", default=",".join(MATERIALS))
    p.add_argument("--work", default=str(ROOT / "build" / "bench_fidelity"))
    p.add_argument("--size", default="192x192", help="render size WxH (default 192x192, as bench_fidelity)")
    p.add_argument("--no-docs", action="store_true")
    args = p.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    from btf_core.imageio import read_image
    from btf_core.synth.generate import SynthOptions, synthesize
    from btf_core.synth.truth import load_truth
    rows = []
    for m in args.materials.split(","):
        d = Path(args.work) / m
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
        ceiling = fr.brdf_filtered()
        cycles = d / "fitted.exr"
        vs_cycles = psnr(iso, read_image(cycles)[0][..., :3]) if cycles.is_file() else None
        print(f"{m}: fitted maps (numpy) {psnr(iso, ref):.1f} dB against the BTF"
              + ("" if vs_cycles is None else f", {vs_cycles:.1f} dB against Cycles' render"), flush=True)
        maps, iso_hold, an_hold = fit_anisotropic(btf, res, opts)
        agree = tangent_agreement(maps, load_truth(d), btf)
        if agree is not None:
            print(f"  the fitted tangents against the truth's strands: mean cos 2 dphi {agree[0]:+.2f} over "
                  f"{agree[1]} anisotropic texels (-1: across them, where Cycles' rougher axis belongs)", flush=True)
        aniso = fr.param_filtered(maps["base"], maps["roughness"], maps["level"], maps["flow"])
        row = {"material": m, "iso": psnr(iso, ref), "vs_cycles": vs_cycles, "ceiling": psnr(ceiling, ref),
               "aniso": psnr(aniso, ref), "iso_hold": iso_hold, "an_hold": an_hold,
               "iso_truth": psnr(iso, truth), "aniso_truth": psnr(aniso, truth), "btf_truth": psnr(ref, truth),
               "sheen": res.sheen is not None}
        tb = truth_btf(btf, load_truth(d))
        tres = fit_btf(tb, opts)
        tref = render_btf(tb, sc)
        tex = preview_exposure(tref, sc)
        fitted_t = _FitRender(tres, sc, btf)  # the sample's pitch (the full-rank BTF has the same)
        tmaps, t_iso_hold, t_an_hold = fit_anisotropic(tb, tres, opts)
        row.update(t_iso=image_metrics(fitted_t.param_filtered(tres.base_color, tres.roughness, tres.specular),
                                       tref, tex)["psnr_db"],
                   t_an=image_metrics(fitted_t.param_filtered(tmaps["base"], tmaps["roughness"], tmaps["level"],
                                                              tmaps["flow"]), tref, tex)["psnr_db"],
                   t_iso_hold=t_iso_hold, t_an_hold=t_an_hold)
        rows.append(row)
        print(f"  BTF-filtered {row['ceiling']:.1f} dB; anisotropic {row['aniso']:.1f} dB (held-out log RMSE "
              f"{iso_hold:.3f} -> {an_hold:.3f}); against the truth: fitted {row['iso_truth']:.1f}, anisotropic "
              f"{row['aniso_truth']:.1f}, the BTF {row['btf_truth']:.1f} dB", flush=True)
        print(f"  without compression: fitted {row['t_iso']:.1f} dB, anisotropic {row['t_an']:.1f} dB (held-out "
              f"log RMSE {t_iso_hold:.3f} -> {t_an_hold:.3f})", flush=True)
    head = ("| material | fitted maps, filtered as Cycles (numpy; against Cycles' render) | the same fit, the BTF's "
            "filtering | anisotropic refit | held-out log RMSE: isotropic → anisotropic | against the truth: "
            "fitted / anisotropic / the BTF | without compression: fitted / anisotropic (held-out log RMSE) |\n"
            "|---|---|---|---|---|---|---|\n")
    body = ""
    for r in rows:
        cyc = "" if r["vs_cycles"] is None else f" ({r['vs_cycles']:.1f} dB)"
        body += (f"| {r['material']}{' (sheen)' if r['sheen'] else ''} | {r['iso']:.1f} dB{cyc} | {r['ceiling']:.1f} dB | "
                 f"{r['aniso']:.1f} dB | {r['iso_hold']:.3f} → {r['an_hold']:.3f} | "
                 f"{r['iso_truth']:.1f} / {r['aniso_truth']:.1f} / {r['btf_truth']:.1f} dB | "
                 f"{r['t_iso']:.1f} / {r['t_an']:.1f} dB ({r['t_iso_hold']:.3f} / {r['t_an_hold']:.3f}) |\n")
    note = (f"\nPSNR against the BTF's rendering (the reference renderer, {W} x {H} px, the cylinder scene of "
            "`bench/bench_fidelity.py`) unless named; 32^2-texel Dome I samples (k = 16, 8, 8), `btf fit` with its "
            "defaults. Measured with `bench/bench_fit_levers.py`.\n")
    print("\n" + head + body + note)
    if not args.no_docs and rows:
        (ROOT / "docs" / "fit_levers_table.md").write_text(head + body + note)
        print(f"wrote {ROOT / 'docs' / 'fit_levers_table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
