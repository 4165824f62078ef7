"""btf fit: time per texel and residuals on each synthetic family, before and after, and the Cycles calibration.

    .venv/bin/python bench/bench_fit.py [--size 24] [--families leather,cloth] [--sheen auto]
                                        [--compare REV]

For each ``btf synth`` family, a Dome I sample BTF of SIZE x SIZE texels (0.1 mm pitch, the synth
defaults for k and the colour model) is built from the ground truth, then fitted with the default
options (``--sheen auto`` by default: its trial fits are in the time); printed: fit time and time
per texel, held-out RMSE and log RMSE (log(value + 0.01)) of the fitted ABRDF against the BTF on
the fit's own held-out pairs, the same log RMSE on a fixed **evaluation set** of 2048 pairs that no
fit trains on (drawn from the seed-0 pair permutation beyond its first 2048, so that fits with
different pair counts are scored on the same pairs), the fitted material **between the samples**
(:func:`between_samples`: against the BTF interpolated at random directions, as a renderer sees it,
with the largest ratio of model to BTF there: a highlight no pair showed), the texels the peak guard
fitted again, the sheen decision, and the fitted maps' means.

``--compare REV`` also runs the fit of the git revision REV (``git archive REV btf_core`` in a
temporary folder, this script beside it, in a child process, on the very same sample BTF) and
prints both and the change: time and held-out log RMSE before and after. Last, the calibration
figures of the forward model against Cycles from btf_core/fit/principled_calibration.json (written
by bench/calibrate_principled.py in the Blender environments).

Measured on this 2-core machine (one BLAS thread, the defaults: 768 training and 512 held-out
pairs, 12 iterations at most, ``--sheen auto``), 97b15d1 (before) against issue 23's speed work
(after); ``--compare 97b15d1``, other jobs sharing the cores (leather's pair on a busier machine
than the other four's), so compare times within a row:

==========  =====  ============  ===========  ======================  =========================
family      size   before        after        held-out log RMSE       evaluation-set log RMSE
                   s (ms/texel)  s (ms/texel) before -> after         before -> after
==========  =====  ============  ===========  ======================  =========================
leather     128^2  329 (20.1)    43 (2.6)     0.2801 -> 0.2803        0.2605 -> 0.2607
wallpaper   128^2  151 (9.2)     22 (1.4)     0.2487 -> 0.2484        0.2347 -> 0.2337
wood        128^2  219 (13.3)    27 (1.6)     0.0564 -> 0.0564        0.0540 -> 0.0540
cloth       128^2  195 (11.9)    33 (2.0)     0.3207 -> 0.3201        0.3082 -> 0.3076
fibre       128^2  151 (9.2)     21 (1.3)     0.6097 -> 0.6033        0.5931 -> 0.5870
==========  =====  ============  ===========  ======================  =========================

(docs/fit.md has these with the linear errors and the 32^2 table.)
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from btf_core.build import build_compressed  # noqa: E402
from btf_core.fit import principled as pm  # noqa: E402
from btf_core.fit.fit import FitOptions, decode_block, fit_btf  # noqa: E402
from btf_core.sampling import dome1  # noqa: E402
from btf_core.synth import materials as mat  # noqa: E402
from btf_core.synth.generate import SynthOptions, material_source  # noqa: E402

#: the evaluation set: pairs of the fit's seed-0 permutation beyond this many (no fit with
#: pairs + holdout up to it trains or holds out on them), this many of them, this seed
EVAL_AFTER, EVAL_PAIRS, EVAL_SEED = 2048, 2048, 12345


def sample_btf(family: str, size: int, seed: int = 0):
    o = SynthOptions()
    s = dome1()
    m = mat.make_material(family, seed=seed, size_mm=(size * o.pitch_mm * 4, size * o.pitch_mm * 4))
    src = material_source(m, size, size, size, o.pitch_mm, s, s, dtype=np.float32)
    return build_compressed(src, size, size, s, s, list(o.k), colour_model=o.colour_model, ppmm=1.0 / o.pitch_mm,
                            seed=seed, block_size=512, power_iters=1)


def evaluation_pairs(btf) -> np.ndarray:
    """The fixed evaluation set (sorted BTF rows): see the module docstring."""
    perm = np.random.default_rng(0).permutation(btf.n_rows)
    pool = perm[EVAL_AFTER:]
    return np.sort(np.random.default_rng(EVAL_SEED).choice(pool, min(EVAL_PAIRS, pool.size), replace=False))


def fitted_values(maps: dict, texels, L, V) -> np.ndarray:
    """The fitted material (the forward model of ``maps``) of ``texels`` (n,) at directions L, V
    (m, 3): (n, m, 3)."""
    t = np.asarray(texels)
    sheen = None if maps["sheen"] is None else maps["sheen"].reshape(-1)[t, None]
    return pm.evaluate(maps["base_color"].reshape(-1, 3)[t, None], maps["roughness"].reshape(-1)[t, None],
                       maps["specular"].reshape(-1)[t, None], maps["normal"].reshape(-1, 3)[t, None], L[None],
                       V[None], sheen_weight=sheen, sheen_roughness=maps["sheen_roughness"] or 0.5)


def evaluation_log_rmse(btf, maps: dict, eps: float = 0.01, chunk: int = 256) -> float:
    """Log RMSE of the fitted maps (the forward model) against the BTF on :func:`evaluation_pairs`."""
    pairs = evaluation_pairs(btf)
    L = btf.lights.vectors[pairs % btf.n_lights].astype(np.float64)
    V = btf.views.vectors[pairs // btf.n_lights].astype(np.float64)
    n = maps["roughness"].size
    sse, count = 0.0, 0
    for s in range(0, n, chunk):
        t = np.arange(s, min(n, s + chunk))
        obs = decode_block(btf, t, pairs)
        mod = fitted_values(maps, t, L, V)
        e = np.log(np.maximum(mod, 0.0) + eps) - np.log(np.maximum(obs, 0.0) + eps)
        sse += float(np.sum(e * e))
        count += e.size
    return float(np.sqrt(sse / count))


def between_samples(btf, maps: dict, n_texels: int = 256, n_pairs: int = 512, seed: int = 0) -> dict:
    """The fitted maps against the BTF *between* its sampled directions, as a renderer sees it: the
    BTF interpolated (``decode_at``, ``beyond="cosine"``) at random (light, view) pairs uniform in the
    sampled cone, on ``n_texels`` seeded texels. Returns the linear RMSE, the log RMSE and ``spikes``:
    the share of values where the fitted model exceeds 8 times the BTF there (plus 0.01 1/sr),
    highlights the BTF does not have, and the largest such ratio."""
    rng = np.random.default_rng(seed)
    cmin = float(np.min(btf.lights.vectors[:, 2]))

    def dirs(k):
        z = rng.uniform(cmin, 1.0, k)  # uniform in solid angle over the cone
        phi = rng.uniform(0, 2 * np.pi, k)
        r = np.sqrt(1 - z * z)
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    L, V = dirs(n_pairs), dirs(n_pairs)
    texels = np.sort(rng.choice(btf.n_texels, min(n_texels, btf.n_texels), replace=False))
    ty, tx = np.divmod(texels, btf.width)
    ref = btf.decode_at(np.repeat(tx, n_pairs).astype(float), np.repeat(ty, n_pairs).astype(float),
                        np.tile(L, (texels.size, 1)), np.tile(V, (texels.size, 1)), beyond="cosine")
    if btf.cosine_flag:
        ref = ref * np.tile(L[:, 2], texels.size)[:, None]
    ref = ref.reshape(texels.size, n_pairs, 3)
    mod = fitted_values(maps, texels, L, V)
    e = np.log(np.maximum(mod, 0.0) + 0.01) - np.log(np.maximum(ref, 0.0) + 0.01)
    ratio = (mod.mean(axis=2) + 0.01) / (np.maximum(ref.mean(axis=2), 0.0) + 0.01)
    return {"rmse": float(np.sqrt(np.mean((mod - ref) ** 2))), "log_rmse": float(np.sqrt(np.mean(e * e))),
            "spikes": float(np.mean(ratio > 8.0)), "max_ratio": float(ratio.max())}


def run_fit(btf, sheen: str) -> dict:
    """Fit ``btf`` with the default options (and ``sheen``): figures and the maps."""
    t0, c0 = time.perf_counter(), time.process_time()
    res = fit_btf(btf, FitOptions(sheen=sheen))
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    st = res.stats
    return {"time_s": dt, "cpu_s": cpu, "steps": st.get("iterations", {}).get("mean"),
            "texels": int(btf.n_texels), "holdout_rmse": st["holdout"]["rmse"],
            "holdout_log_rmse": st["holdout"]["log_rmse"], "train_log_rmse": st["train"]["log_rmse"],
            "sheen": "off" if res.sheen is None else f"on (r {res.constants['sheen_roughness']})",
            "guarded": res.stats.get("peak_guard", {}).get("texels"),
            "maps": {"base_color": res.base_color, "normal": res.normal, "roughness": res.roughness,
                     "specular": res.specular, "sheen": res.sheen,
                     "sheen_roughness": res.constants.get("sheen_roughness")}}


def run_revision(rev: str, btf, sheen: str) -> dict:
    """:func:`run_fit` with btf_core of git revision ``rev`` in a child process, on ``btf``."""
    with tempfile.TemporaryDirectory(prefix="bench_fit_") as tmp:
        tmp = Path(tmp)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "btf_core"], check=True,
                                 capture_output=True).stdout
        tar_path = tmp / "tree.tar"
        tar_path.write_bytes(archive)
        with tarfile.open(tar_path) as tar:
            tar.extractall(tmp, filter="data")
        (tmp / "bench").mkdir()
        (tmp / "bench" / "bench_fit.py").write_bytes(Path(__file__).read_bytes())
        (tmp / "sample.pkl").write_bytes(pickle.dumps(btf))
        env = dict(os.environ, PYTHONPATH=str(tmp))
        subprocess.run([sys.executable, str(tmp / "bench" / "bench_fit.py"), "--worker", str(tmp), "--sheen", sheen],
                       check=True, env=env)
        return pickle.loads((tmp / "result.pkl").read_bytes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=24, help="sample texels per side (default 24)")
    ap.add_argument("--families", default=",".join(mat.FAMILIES))
    ap.add_argument("--sheen", default="auto", choices=("auto", "on", "off"))
    ap.add_argument("--compare", metavar="REV", help="also fit with btf_core of this git revision (before)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)  # the child process of --compare
    args = ap.parse_args(argv)
    if args.worker:
        folder = Path(args.worker)
        btf = pickle.loads((folder / "sample.pkl").read_bytes())
        (folder / "result.pkl").write_bytes(pickle.dumps(run_fit(btf, args.sheen)))
        return 0
    o = FitOptions()
    print(f"btf fit on {args.size}^2 Dome I samples (22,801 pairs each; defaults: {o.pairs} training, "
          f"{o.holdout} held-out pairs, at most {o.iterations} LM iterations), sheen {args.sheen}; evaluation set "
          f"{EVAL_PAIRS} pairs" + (f"; before = {args.compare}" if args.compare else ""))
    print("| family | run | fit s (CPU s) | ms / texel | LM steps / texel | held-out RMSE | held-out log RMSE | "
          "evaluation log RMSE | train log RMSE | between samples: RMSE / log RMSE / spikes (max ratio) | "
          "peak-guarded texels | sheen | mean base colour | mean roughness | mean specular |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    changes = []
    for fam in args.families.split(","):
        btf = sample_btf(fam, args.size)
        runs = [("after", run_fit(btf, args.sheen))]
        if args.compare:
            runs.insert(0, ("before", run_revision(args.compare, btf, args.sheen)))
        for label, r in runs:
            r["eval_log_rmse"] = evaluation_log_rmse(btf, r["maps"])
            r["between"] = bw = between_samples(btf, r["maps"])
            mp = r["maps"]
            steps = "-" if r["steps"] is None else f"{r['steps']:.2f}"
            print(f"| {fam} | {label} | {r['time_s']:.1f} ({r['cpu_s']:.1f}) | {1e3 * r['time_s'] / r['texels']:.1f} | "
                  f"{steps} | {r['holdout_rmse']:.4f} | {r['holdout_log_rmse']:.4f} | {r['eval_log_rmse']:.4f} | "
                  f"{r['train_log_rmse']:.4f} | {bw['rmse']:.4f} / {bw['log_rmse']:.4f} / "
                  f"{100 * bw['spikes']:.2f} % ({bw['max_ratio']:.3g}) | "
                  f"{'-' if r.get('guarded') is None else r['guarded']} | {r['sheen']} | "
                  f"{np.round(mp['base_color'].reshape(-1, 3).mean(0), 3).tolist()} | {mp['roughness'].mean():.2f} | "
                  f"{mp['specular'].mean():.2f} |", flush=True)
        if args.compare:
            (_, b), (_, a) = runs
            changes.append((fam, b, a))
    if changes:
        print("\nbefore -> after: time, held-out log RMSE, evaluation-set log RMSE (relative change)")
        for fam, b, a in changes:
            print(f"  {fam}: {b['time_s']:.1f} s -> {a['time_s']:.1f} s ({b['time_s'] / a['time_s']:.1f}x); "
                  f"{b['holdout_log_rmse']:.4f} -> {a['holdout_log_rmse']:.4f} "
                  f"({100 * (a['holdout_log_rmse'] / b['holdout_log_rmse'] - 1):+.2f} %); "
                  f"{b['eval_log_rmse']:.4f} -> {a['eval_log_rmse']:.4f} "
                  f"({100 * (a['eval_log_rmse'] / b['eval_log_rmse'] - 1):+.2f} %)")
    cal = ROOT / "btf_core" / "fit" / "principled_calibration.json"
    if cal.is_file():
        rec = json.loads(cal.read_text())
        print("\nforward model against Cycles (relative error of each plane's mean radiance):")
        for version, r in sorted(rec.items()):
            rows = r["rows"]
            for label, sel in (("no sheen", lambda x: x["material"]["sheen_weight"] == 0),
                               ("sheen", lambda x: x["material"]["sheen_weight"] > 0)):
                e = np.abs([x["rel_mean_error"] for x in rows if sel(x)])
                if e.size:
                    print(f"  Blender {version}, {label}: {e.size} planes, max {100 * e.max():.2f} %, "
                          f"median {100 * np.median(e):.3f} %")
    else:
        print("\n(no calibration record: run bench/calibrate_principled.py with .venv-blender50/bin/python)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
