"""A small analytic material for demos, tests and benchmarks of the core.

Not the project's synthetic ground truth (that is :mod:`btf_core.synth`, with self-shadowing,
masking and parallax): a bumpy, coloured, glossy surface whose ABRDF is a closed-form
function of texel and directions, cheap enough to build Dome I files of any size.
"""

from __future__ import annotations

import numpy as np

from .sampling import Sampling


def bumpy_material(width: int, height: int, lights: Sampling, views: Sampling, *, seed: int = 0,
                   bump: float = 0.6, gloss: float = 40.0):
    """Return ``source(start, stop) -> (n, n_views * n_lights, 3)`` linear RGB ABRDF values.

    The surface has random sinusoidal bumps (normal tilts up to about ``bump`` radians), a
    two-colour albedo pattern, and a Blinn-Phong lobe of exponent ``gloss``; values include the
    cosine of the light angle on the local normal, as a measured ABRDF does.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    freqs = rng.uniform(0.05, 0.4, size=(6, 2)) * rng.choice([-1, 1], size=(6, 2))
    phases = rng.uniform(0, 2 * np.pi, size=6)
    amps = rng.uniform(0.3, 1.0, size=6)
    gx = np.zeros_like(xx)
    gy = np.zeros_like(xx)
    pattern = np.zeros_like(xx)
    for (fx, fy), ph, a in zip(freqs, phases, amps):
        c = np.cos(fx * xx + fy * yy + ph)
        gx += a * fx * c
        gy += a * fy * c
        pattern += a * np.sin(fx * xx + fy * yy + ph)
    scale = bump / max(np.abs(gx).max(), np.abs(gy).max(), 1e-9)
    # y points up in the image, so a height rising with the row index slopes towards -y.
    n = np.stack([-gx * scale, gy * scale, np.ones_like(gx)], axis=-1).reshape(-1, 3)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    t = (pattern - pattern.min()) / max(np.ptp(pattern), 1e-9)
    c0, c1 = np.array([0.55, 0.32, 0.18]), np.array([0.15, 0.22, 0.40])
    albedo = (c0[None] * (1 - t.reshape(-1, 1)) + c1[None] * t.reshape(-1, 1))
    spec = 0.25 + 0.5 * t.reshape(-1)
    L = lights.vectors
    V = views.vectors
    Lr = np.tile(L, (views.count, 1))  # rows: view-major, light fastest
    Vr = np.repeat(V, lights.count, axis=0)
    H = Lr + Vr
    H /= np.linalg.norm(H, axis=-1, keepdims=True)

    def source(start, stop):
        nn = n[start:stop]
        cos_l = np.clip(nn @ Lr.T, 0.0, None)  # (texels, rows)
        cos_h = np.clip(nn @ H.T, 0.0, None)
        lobe = spec[start:stop, None] * (gloss + 2) / (8 * np.pi) * cos_h ** gloss
        diffuse = albedo[start:stop, None, :] / np.pi
        return (diffuse + lobe[..., None]) * cos_l[..., None]

    return source
