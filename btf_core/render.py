"""A numpy reference renderer of the paper's test scene: a cylinder wrapped with a BTF.

The yardstick for the Blender approximation: every step is exact and documented, nothing is
approximated beyond the core's own interpolation of the BTF.

Scene (world units are millimetres, world z up)
-----------------------------------------------
* **Cylinder**: vertical axis through the origin, radius ``radius_mm``, side surface only, from
  ``z = +height_mm / 2`` (top edge) down to ``z = -height_mm / 2``. The caps are open and the
  inside is never shaded: a ray that misses the outer side sees the background.
* **Camera**: a pinhole at ``camera_position_mm`` looking at ``camera_look_at_mm``, vertical field of
  view ``fov_deg``, ``width_px x height_px`` square pixels; camera frame: ``forward`` towards the
  look-at point, ``right = forward x z``, ``up = right x forward`` (forward must not be vertical).
  Pixel ``(row i, column j)`` covers ``[j, j + 1] x [i, i + 1]`` of the image plane, row 0 at the
  top; ``samples`` per axis (a ``samples x samples`` stratified grid at the sub-cell centres, 1 =
  the pixel centre) are averaged.
* **Light**: one isotropic point light at ``light_position_mm`` of intensity ``light_intensity``
  (radiance units x mm^2 per steradian): a surface point at distance ``d`` mm whose ABRDF value
  (the BTF value *including* ``cos theta_light``) is ``f`` reflects radiance ``f * I / d^2``. The
  cylinder shadows itself where the light is behind the tangent plane (``n . l <= 0``); it casts
  no other shadow (it is convex). No ambient light.
* **Background**: a constant neutral grey radiance ``background`` (all three channels).

Texture mapping (texels per unit)
---------------------------------
A texture of ``width_texels x height_texels`` texels of pitch ``p = pitch_mm * texture_scale`` mm
(the BTF's own pitch by default, so 1 texel = ``pitch_mm`` of surface) is wrapped round the side:

* ``u_mm = radius_mm * phi`` with the azimuth ``phi = atan2(y, x)`` in ``[0, 2 pi)``, increasing
  counter-clockwise seen from above, so the texture's columns run along ``d/dphi``;
* ``v_mm = height_mm / 2 - z``: the distance down from the top edge (texel row 0 at the top);
* texel coordinates (the core's convention, texel centres at integers) ``u_tex = u_mm / p - 0.5``,
  ``v_tex = v_mm / p - 0.5``, repeating (wrapped) around and along: the texture tiles if the
  circumference or the height is longer than it.

:meth:`Scene.default_for` sets ``radius_mm = width_mm / (2 pi)``, so the texture wraps round
exactly once, and ``height_mm`` = the texture's height; its seam (``u = 0``, world +x) faces away
from the camera, which sits on the -x side.

Local (BTF) frame at a surface point of azimuth ``phi``: ``x = (-sin phi, cos phi, 0)`` (increasing
``u``), ``y = (0, 0, 1)`` (up in the texture image, decreasing row), ``z = (cos phi, sin phi, 0)``
(outward normal); right-handed (``x x y = z``). Seen from outside the texture is not mirrored:
columns increase to the right in the image, rows downwards. Light and view directions are the
unit vectors from the surface point towards the light and the camera, in this frame.

Evaluation
----------
:func:`render_btf` evaluates the compressed BTF exactly with
:meth:`~btf_core.model.CompressedBTF.decode_at` (bilinear over texels, wrapped; barycentric over the
Delaunay triangulations of the light and view samplings; beyond the outermost ring clamped, a
light keeping the boundary's BRDF and its own cosine by default, ``beyond="cosine"``: the clamped
value itself, cosine of the ring included, up to the horizon would light a band past the ring that
neither the material nor a BSDF has). When the file's cosine flag is set, decoding has divided
``cos theta_light`` out, so the renderer multiplies it back in (the light direction's local
``z``). :func:`render_truth` renders the same scene from a ``btf synth`` ground truth
(``Material.evaluate`` point by point), and :func:`render_function` from any function of (texel
position, light, view).

Output (:func:`write_render`): a linear float EXR with the scene in its attributes
(``render:scene`` holds the whole scene as JSON; ``render:*`` the readable parameters, see
:meth:`Scene.to_metadata`) and an 8-bit sRGB PNG preview beside it (``<stem>.png``), scaled by an
exposure that maps the 99th percentile of the lit cylinder pixels' largest channel to 0.8 (linear,
before sRGB encoding) unless given.

Example
-------
>>> from btf_core.sampling import small_sampling
>>> from btf_core.model import CompressedBTF, Factor
>>> s = small_sampling(0)
>>> cos_l = np.tile(np.cos(s.theta), s.count)[:, None]  # rows: view * n_lights + light
>>> f = [Factor((0.5 / np.pi * cos_l).astype(np.float32), np.ones((16, 1), np.float32), np.ones(1))
...      for _ in range(3)]  # a grey Lambertian, stored with the cosine (cosine_flag)
>>> btf = CompressedBTF("dfmf", f, 4, 4, s, s, colour_model=0, cosine_flag=True, ppmm=10.0)
>>> scene = Scene.default_for(0.4, 0.4, size=(32, 24))
>>> img = render_btf(btf, scene)
>>> img.shape, img.dtype.name, bool(img.max() > scene.background)
((24, 32, 3), 'float32', True)
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from .errors import BTFValueError

__all__ = ["Scene", "Hits", "trace", "coverage", "render_function", "render_btf", "render_truth",
           "truth_texel_mapping", "grid_texel_to_mm", "preview_exposure", "write_render", "MAPPING"]

#: The texture mapping in one line, written into the image metadata.
MAPPING = ("u_mm = radius * atan2(y, x) in [0, 2 pi) (counter-clockwise from above), v_mm = height/2 - z "
           "(down from the top edge); u_tex = u_mm / texel_mm - 0.5, v_tex = v_mm / texel_mm - 0.5 "
           "(texel centres at integers, row 0 at the top), wrapped; frame x = d/dphi, y = +z, z = normal")

# Rays per block: bounds the temporaries (a few tens of arrays of this length) to tens of MB.
CHUNK = 1 << 16

# Margin around the cylinder when Scene.default_for frames it (1.15 = 15 % of the half-extent).
_FRAME_MARGIN = 1.15

_VEC_FIELDS = ("camera_position_mm", "camera_look_at_mm", "light_position_mm")


def _vec3(x, name) -> tuple:
    try:
        a = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BTFValueError(f"scene {name} {x!r}: expected three numbers (mm)") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise BTFValueError(f"scene {name} {x!r}: expected three finite numbers (mm)")
    return tuple(float(v) for v in a)


@dataclass(frozen=True)
class Scene:
    """The test scene; lengths in mm, angles in degrees, radiance in arbitrary linear units.

    Attributes
    ----------
    radius_mm, height_mm : the cylinder (axis = world z through the origin, z in [-h/2, h/2]).
    camera_position_mm, camera_look_at_mm : (3,) pinhole and the point it looks at.
    fov_deg : vertical field of view.
    width_px, height_px : image size.
    light_position_mm : (3,) the isotropic point light.
    light_intensity : radiant intensity (radiance x mm^2 per sr): radiance = ABRDF * I / d_mm^2.
    background : constant grey radiance of every pixel that misses the cylinder.
    samples : supersampling, ``samples x samples`` rays per pixel (1: the pixel centre).
    texture_scale : surface mm per texel = texture pitch x this (1: true physical size).
    """

    radius_mm: float
    height_mm: float
    camera_position_mm: tuple
    camera_look_at_mm: tuple
    fov_deg: float
    width_px: int
    height_px: int
    light_position_mm: tuple
    light_intensity: float
    background: float = 0.1
    samples: int = 1
    texture_scale: float = 1.0

    def __post_init__(self):
        for name in _VEC_FIELDS:
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        for name in ("radius_mm", "height_mm", "fov_deg", "light_intensity", "background", "texture_scale"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError):
                raise BTFValueError(f"scene {name} {getattr(self, name)!r}: expected a number") from None
        for name in ("width_px", "height_px", "samples"):
            v = getattr(self, name)
            try:
                bad = isinstance(v, bool) or not float(v).is_integer() or int(v) < 1
            except (TypeError, ValueError, OverflowError):
                bad = True
            if bad:
                raise BTFValueError(f"scene {name} {v!r}: expected a positive integer")
            object.__setattr__(self, name, int(v))
        checks = [("radius_mm", self.radius_mm > 0), ("height_mm", self.height_mm > 0),
                  ("fov_deg", 0 < self.fov_deg < 180), ("light_intensity", self.light_intensity >= 0),
                  ("background", self.background >= 0), ("texture_scale", self.texture_scale > 0)]
        for name, ok in checks:
            if not (ok and math.isfinite(getattr(self, name))):
                raise BTFValueError(f"scene {name} {getattr(self, name)!r}: expected "
                                    + ("0 < fov < 180 degrees" if name == "fov_deg" else
                                       "a finite value >= 0" if name in ("light_intensity", "background") else
                                       "a finite value > 0"))
        cx, cy, _ = self.camera_position_mm
        if math.hypot(cx, cy) <= self.radius_mm:
            raise BTFValueError(f"scene camera_position_mm {self.camera_position_mm}: inside the cylinder of "
                                f"radius {self.radius_mm} mm; expected a camera outside it")
        f = np.subtract(self.camera_look_at_mm, self.camera_position_mm)
        n = np.linalg.norm(f)
        if n == 0 or math.hypot(f[0], f[1]) < 1e-9 * n:
            raise BTFValueError(f"scene camera: looking from {self.camera_position_mm} at {self.camera_look_at_mm}; "
                                "expected a non-vertical viewing direction")

    # ---- construction ------------------------------------------------------------------
    @classmethod
    def default_for(cls, width_mm: float, height_mm: float, *, size=(512, 512), fov_deg: float = 30.0,
                    radius_mm: float | None = None, cylinder_height_mm: float | None = None,
                    camera_distance_mm: float | None = None, light_azimuth_deg: float = 45.0,
                    light_elevation_deg: float = 30.0, light_distance_mm: float | None = None,
                    light_intensity: float | None = None, background: float = 0.1, samples: int = 1,
                    texture_scale: float = 1.0) -> "Scene":
        """The paper-like scene for a texture of ``width_mm x height_mm`` (at texture_scale 1).

        * cylinder: ``radius = width_mm * texture_scale / (2 pi)`` (the texture wraps round once),
          height ``height_mm * texture_scale``;
        * camera on the -x side at the cylinder's mid-height, looking horizontally at the axis, at
          the distance from the axis that frames the whole cylinder with a 15 % margin (unless
          ``camera_distance_mm``); ``size = (width_px, height_px)``;
        * light ``light_azimuth_deg`` round the axis from the camera's direction (positive: to the
          camera's left, so the default 45 lights from the upper left), ``light_elevation_deg``
          above the horizontal plane through the origin, at ``light_distance_mm`` from the origin
          (default: the camera's distance);
        * intensity (default) ``pi * light_distance^2``: the irradiance at the origin is pi, so a
          white Lambertian facing the light there has radiance 1.
        """
        s = float(texture_scale)
        r = float(radius_mm) if radius_mm is not None else float(width_mm) * s / (2 * math.pi)
        h = float(cylinder_height_mm) if cylinder_height_mm is not None else float(height_mm) * s
        if not (r > 0 and h > 0 and math.isfinite(r) and math.isfinite(h)):
            raise BTFValueError(f"scene: cylinder radius {r} mm, height {h} mm; expected positive sizes")
        w_px, h_px = (int(v) for v in size)
        tan_v = math.tan(math.radians(fov_deg) / 2)
        tan_h = tan_v * w_px / max(h_px, 1)
        if camera_distance_mm is None:
            # Near the front surface the cylinder is seen at distance >= D - r: fitting its half
            # height and its radius there fits the silhouette (asin(r / D) < atan(r / (D - r))).
            camera_distance_mm = r + _FRAME_MARGIN * max(h / 2 / tan_v, r / tan_h)
        D = float(camera_distance_mm)
        cam_az = math.pi  # -x: the texture's seam (u = 0, +x) is behind the cylinder
        cam = (-D, 0.0, 0.0)
        # Seen from the camera at azimuth pi looking at +x, its left is +y, i.e. clockwise from above.
        az = cam_az - math.radians(light_azimuth_deg)
        el = math.radians(light_elevation_deg)
        dl = D if light_distance_mm is None else float(light_distance_mm)
        light = (dl * math.cos(el) * math.cos(az), dl * math.cos(el) * math.sin(az), dl * math.sin(el))
        intensity = math.pi * dl * dl if light_intensity is None else float(light_intensity)
        return cls(radius_mm=r, height_mm=h, camera_position_mm=cam, camera_look_at_mm=(0.0, 0.0, 0.0),
                   fov_deg=float(fov_deg), width_px=w_px, height_px=h_px, light_position_mm=light,
                   light_intensity=intensity, background=float(background), samples=int(samples),
                   texture_scale=s)

    @classmethod
    def filling_for(cls, width_mm: float, height_mm: float, *, size=(128, 128), fov_deg: float = 30.0,
                    margin: float = 0.97, **kw) -> "Scene":
        """:meth:`default_for` with the camera moved in until the cylinder fills the frame (an asset
        preview shows the material, not the backdrop: the default frames the whole cylinder, which
        covers about a fifth of a square thumbnail). The light stays where the default puts it.

        The silhouette's half width, ``asin(r / D)``, reaches the frame's side at ``D = r /
        sin(fov_h / 2)``; the front surface, at ``D - r``, spans the frame's height at ``D = r + (h / 2)
        / tan(fov_v / 2)``. The nearer of the two fills both ways; ``margin`` (< 1) comes a little
        nearer still, so that no background shows at the grazing sides.

        >>> s = Scene.filling_for(16.0, 16.0, size=(32, 32))
        >>> float(coverage(s).min())
        1.0
        """
        base = cls.default_for(width_mm, height_mm, size=size, fov_deg=fov_deg, **kw)
        r, h = base.radius_mm, base.height_mm
        tan_v = math.tan(math.radians(fov_deg) / 2)
        tan_h = tan_v * base.width_px / max(base.height_px, 1)
        d = margin * min(r / math.sin(math.atan(tan_h)), r + h / 2 / tan_v)
        kw.setdefault("light_distance_mm", float(np.linalg.norm(base.light_position_mm)))
        return cls.default_for(width_mm, height_mm, size=size, fov_deg=fov_deg, camera_distance_mm=d, **kw)

    def with_(self, **changes) -> "Scene":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    # ---- derived geometry --------------------------------------------------------------
    @property
    def camera_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orthonormal (right, up, forward) unit vectors (3,) of the camera."""
        f = np.subtract(self.camera_look_at_mm, self.camera_position_mm)
        f = f / np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        return r, np.cross(r, f), f

    @property
    def light_azimuth_deg(self) -> float:
        """Angle round the axis from the camera's direction to the light's, positive to the camera's left."""
        c = math.atan2(self.camera_position_mm[1], self.camera_position_mm[0])
        l = math.atan2(self.light_position_mm[1], self.light_position_mm[0])
        return float((math.degrees(c - l) + 180.0) % 360.0 - 180.0)

    @property
    def light_elevation_deg(self) -> float:
        """Elevation of the light seen from the origin, above the horizontal plane."""
        x, y, z = self.light_position_mm
        return float(math.degrees(math.atan2(z, math.hypot(x, y))))

    # ---- serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        for name in _VEC_FIELDS:
            d[name] = list(d[name])
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text) -> "Scene":
        """A scene from :meth:`to_json`'s text (or an already parsed dict)."""
        try:
            d = json.loads(text) if isinstance(text, (str, bytes)) else dict(text)
        except (json.JSONDecodeError, TypeError, ValueError) as e:
            raise BTFValueError(f"scene JSON: not valid ({e})") from None
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        missing = sorted(f.name for f in fields(cls) if f.default is MISSING and f.name not in d)
        if unknown or missing:
            raise BTFValueError(f"scene JSON: unknown fields {unknown}, missing fields {missing}; expected "
                                f"{', '.join(sorted(names))}")
        return cls(**d)

    def to_metadata(self, prefix: str = "render:") -> dict:
        """Flat dict of image attributes (strings and floats): the whole scene as JSON under
        ``<prefix>scene`` plus readable entries (vectors as ``"x, y, z"`` strings in mm)."""
        vec = lambda v: ", ".join(f"{x:.9g}" for x in v)
        m = {
            "scene": self.to_json(), "units": "mm", "mapping": MAPPING,
            "cylinder_radius_mm": self.radius_mm, "cylinder_height_mm": self.height_mm,
            "camera_position_mm": vec(self.camera_position_mm), "camera_look_at_mm": vec(self.camera_look_at_mm),
            "camera_fov_deg": self.fov_deg, "camera_fov_axis": "vertical", "camera_model": "pinhole",
            "image_size_px": f"{self.width_px} x {self.height_px}",
            "light_position_mm": vec(self.light_position_mm), "light_intensity": self.light_intensity,
            "light_power": 4 * math.pi * self.light_intensity,
            "light_azimuth_deg": self.light_azimuth_deg, "light_elevation_deg": self.light_elevation_deg,
            "background": self.background, "samples_per_pixel": float(self.samples ** 2),
            "texture_scale": self.texture_scale,
        }
        return {prefix + k: v for k, v in m.items()}


# ---- ray casting -------------------------------------------------------------------------

@dataclass(frozen=True)
class Hits:
    """Rays of a block of pixels and what they hit; arrays over the n rays (pixel-major, then
    ``samples^2`` sub-samples) unless said otherwise.

    hit : (n,) bool, the ray meets the cylinder's outer side.
    Over the hit rays only (m = hit.sum()): ``u_mm``, ``v_mm`` (m,) texture positions (unwrapped:
    u in [0, 2 pi r), v in [0, height]); ``light``, ``view`` (m, 3) unit directions towards the
    light and the camera in the local BTF frame; ``light_d2`` (m,) squared distance to the light, mm^2;
    ``point`` (m, 3) world position, mm.
    """

    hit: np.ndarray
    u_mm: np.ndarray
    v_mm: np.ndarray
    light: np.ndarray
    view: np.ndarray
    light_d2: np.ndarray
    point: np.ndarray


def _rays(scene: Scene, pixels: np.ndarray) -> np.ndarray:
    """Unit ray directions (n * samples^2, 3) through flat pixel indices ``pixels`` (n,)."""
    s = scene.samples
    W, H = scene.width_px, scene.height_px
    i, j = np.divmod(np.asarray(pixels, np.int64), W)
    off = (np.arange(s) + 0.5) / s
    oy, ox = np.meshgrid(off, off, indexing="ij")
    x = j[:, None] + ox.reshape(1, -1)  # image-plane position in pixels, row 0 at the top
    y = i[:, None] + oy.reshape(1, -1)
    tan_v = math.tan(math.radians(scene.fov_deg) / 2)
    tan_h = tan_v * W / H
    sx = ((2.0 * x / W - 1.0) * tan_h).reshape(-1, 1)
    sy = ((1.0 - 2.0 * y / H) * tan_v).reshape(-1, 1)
    r, u, f = scene.camera_frame
    d = f + sx * r + sy * u
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def trace(scene: Scene, pixels) -> Hits:
    """Cast the camera rays of flat pixel indices ``pixels`` (n,) (``row * width_px + column``) into
    the scene: front hits on the cylinder's side and the local light and view directions there."""
    d = _rays(scene, pixels)
    o = np.asarray(scene.camera_position_mm)
    r = scene.radius_mm
    # |(o + t d)_xy|^2 = r^2 as a t^2 + b t + c = 0; c > 0 (camera outside), so both roots share a
    # sign and the front hit is the smaller positive root, taken in the cancellation-free form.
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - 4.0 * a * c
    ok = (disc >= 0) & (a > 0) & (b < 0)
    q = -0.5 * (b[ok] - np.sqrt(disc[ok]))  # b < 0 there, so q > 0
    t = np.zeros(d.shape[0])  # misses stay at the camera and are masked out below
    t[ok] = np.minimum(q / a[ok], c / q)
    p = o + t[:, None] * d
    z_top = scene.height_mm / 2
    hit = ok & (p[:, 2] <= z_top) & (p[:, 2] >= -z_top)
    p, dh = p[hit], d[hit]
    phi = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * math.pi)
    cp, sp = np.cos(phi), np.sin(phi)
    u_mm = r * phi
    v_mm = np.clip(z_top - p[:, 2], 0.0, scene.height_mm)
    L = np.asarray(scene.light_position_mm) - p
    d2 = np.einsum("ij,ij->i", L, L)
    L = L / np.sqrt(np.maximum(d2, 1e-300))[:, None]
    V = -dh
    # World -> local: x = (-sin, cos, 0), y = (0, 0, 1), z = (cos, sin, 0).
    to_local = lambda w: np.stack([-sp * w[:, 0] + cp * w[:, 1], w[:, 2], cp * w[:, 0] + sp * w[:, 1]], axis=1)
    return Hits(hit, u_mm, v_mm, to_local(L), to_local(V), d2, p)


def coverage(scene: Scene, *, chunk: int = CHUNK) -> np.ndarray:
    """(height_px, width_px) float32: the fraction of each pixel's rays that hit the cylinder."""
    n = scene.width_px * scene.height_px
    ss = scene.samples ** 2
    out = np.empty(n, np.float32)
    step = max(1, chunk // ss)
    for s in range(0, n, step):
        pix = np.arange(s, min(n, s + step))
        out[pix] = trace(scene, pix).hit.reshape(-1, ss).mean(axis=1)
    return out.reshape(scene.height_px, scene.width_px)


# ---- rendering ---------------------------------------------------------------------------

def render_function(fn, scene: Scene, width_texels: int, height_texels: int, pitch_mm: float, *,
                    chunk: int = CHUNK, progress=None) -> np.ndarray:
    """Render the scene with a texture given as a function; (height_px, width_px, 3) float32 radiance.

    Parameters
    ----------
    fn : callable ``fn(u_tex, v_tex, light, view) -> (m, 3)``: ABRDF values *including*
        ``cos theta_light`` at texel coordinates ``u_tex, v_tex`` (m,) (texel centres at integers,
        wrapped into ``[-0.5, width_texels - 0.5)`` and ``[-0.5, height_texels - 0.5)``) for unit
        local directions ``light, view`` (m, 3) (BTF frame). Only called where both have z > 0.
    width_texels, height_texels : the texture's size, texels.
    pitch_mm : the texture's texel pitch; one texel covers ``pitch_mm * scene.texture_scale`` mm.
    progress : optional callable ``progress(done_pixels, total_pixels)``.
    """
    W, H = int(width_texels), int(height_texels)
    if W < 1 or H < 1:
        raise BTFValueError(f"render: texture of {W} x {H} texels; expected positive sizes")
    if not (pitch_mm is not None and np.isfinite(pitch_mm) and pitch_mm > 0):
        raise BTFValueError(f"render: texel pitch {pitch_mm!r} mm; expected a positive value")
    texel_mm = float(pitch_mm) * scene.texture_scale
    n = scene.width_px * scene.height_px
    ss = scene.samples ** 2
    out = np.empty((n, 3), np.float32)
    step = max(1, int(chunk) // ss)
    for s in range(0, n, step):
        pix = np.arange(s, min(n, s + step))
        h = trace(scene, pix)
        rad = np.full((h.hit.size, 3), scene.background, np.float64)
        lit = (h.light[:, 2] > 0) & (h.view[:, 2] > 0)  # self-shadowing of the cylinder
        val = np.zeros((h.u_mm.size, 3))
        if lit.any():
            u = np.mod(h.u_mm[lit] / texel_mm, W) - 0.5
            v = np.mod(h.v_mm[lit] / texel_mm, H) - 0.5
            f = np.asarray(fn(u, v, h.light[lit], h.view[lit]), dtype=np.float64)
            if f.shape != (u.size, 3):
                raise BTFValueError(f"render: texture function returned shape {f.shape}; expected ({u.size}, 3)")
            val[lit] = f * (scene.light_intensity / h.light_d2[lit])[:, None]
        rad[h.hit] = val
        out[pix] = rad.reshape(-1, ss, 3).mean(axis=1)
        if progress is not None:
            progress(int(pix[-1]) + 1, n)
    return out.reshape(scene.height_px, scene.width_px, 3)




def render_btf(btf, scene: Scene, *, beyond: str = "cosine", chunk: int = CHUNK, progress=None) -> np.ndarray:
    """Render ``btf`` (a :class:`~btf_core.model.CompressedBTF`) on the scene's cylinder:
    (height_px, width_px, 3) float32 linear radiance.

    The BTF is evaluated with ``decode_at(..., wrap=True, beyond=beyond)`` at every hit (see
    :meth:`~btf_core.model.CompressedBTF.decode_at` for "cosine", "clamp" and "zero"); with the
    cosine flag set the decoded values lack ``cos theta_light``, which is multiplied back in.
    """
    pitch = btf.pitch_mm
    name = btf.source or "BTF"
    if pitch is None:
        raise BTFValueError(f"{name}: no texel pitch (ppmm is 0); rendering needs the texture's physical size")
    if btf.n_channels != 3:
        raise BTFValueError(f"{name}: {btf.n_channels} channels ({', '.join(btf.channel_names)}); "
                            "rendering expects RGB (3 channels)")

    def fn(u, v, L, V):
        val = btf.decode_at(u, v, L, V, beyond=beyond, wrap=True)
        if btf.cosine_flag:
            val *= L[:, 2:3]
        return val

    return render_function(fn, scene, btf.width, btf.height, pitch, chunk=chunk, progress=progress)


def grid_texel_to_mm(u_grid, v_grid):
    """A texel -> material-mm mapping from (H, W) grids of the material positions (mm) of texel
    centres (e.g. :meth:`Truth.target_positions_mm`): bilinear inside, linear extrapolation over the
    outer half texels (exact for an affine grid, never blending the far edges together)."""
    ug = np.asarray(u_grid, np.float64)
    vg = np.asarray(v_grid, np.float64)
    if ug.shape != vg.shape or ug.ndim != 2 or min(ug.shape) < 2:
        raise BTFValueError(f"grid_texel_to_mm: grids of shapes {ug.shape}, {vg.shape}; expected equal (H, W), "
                            "H, W >= 2")
    H, W = ug.shape

    def mapping(u_tex, v_tex):
        u = np.asarray(u_tex, np.float64)
        v = np.asarray(v_tex, np.float64)
        c0 = np.clip(np.floor(u), 0, W - 2).astype(np.int64)
        r0 = np.clip(np.floor(v), 0, H - 2).astype(np.int64)
        fu, fv = (u - c0)[..., None], (v - r0)[..., None]
        g = np.stack([ug, vg], axis=-1)
        top = g[r0, c0] * (1 - fu) + g[r0, c0 + 1] * fu
        bot = g[r0 + 1, c0] * (1 - fu) + g[r0 + 1, c0 + 1] * fu
        p = top * (1 - fv) + bot * fv
        return p[..., 0], p[..., 1]

    return mapping


def truth_texel_mapping(truth, width_texels: int, height_texels: int, scanset_record: dict | None = None):
    """The texel -> material-mm mapping of a BTF of ``width x height`` texels cut from ``truth``, and
    its name: ``"scanset"`` (the target texels of a scan set prepared from the truth's scans, i.e.
    an extrapolation, when ``scanset_record`` is given), ``"sample"`` (the measured patch, when the
    size is the truth's sample size), else ``"whole"`` (texel (x, y) at ``((x + 0.5) p, (y + 0.5) p)``
    mm from the whole sample's top-left corner)."""
    p = truth.pitch_mm
    if scanset_record is not None:
        ug, vg = truth.target_positions_mm(scanset_record)
        if ug.shape != (height_texels, width_texels):
            raise BTFValueError(f"scan set of {ug.shape[1]} x {ug.shape[0]} texels; expected the texture's "
                                f"{width_texels} x {height_texels}")
        return grid_texel_to_mm(ug, vg), "scanset"
    x0, y0, sw, sh = truth.sample_region
    if (width_texels, height_texels) == (sw, sh) and (sw, sh) != truth.size:
        return (lambda u, v: ((u + 0.5 + x0) * p, (v + 0.5 + y0) * p)), "sample"
    return (lambda u, v: ((u + 0.5) * p, (v + 0.5) * p)), "whole"


def render_truth(truth, scene: Scene, *, texel_to_mm=None, width_texels: int | None = None,
                 height_texels: int | None = None, pitch_mm: float | None = None, shadows: bool = True,
                 parallax: bool = True, chunk: int = CHUNK, progress=None) -> np.ndarray:
    """Render the scene from a ground truth (:func:`btf_core.synth.truth.load_truth`):
    (height_px, width_px, 3) float32 linear radiance.

    The texture is ``width_texels x height_texels`` texels at ``pitch_mm`` (default: the truth's
    whole sample at its pitch), wrapped; ``texel_to_mm(u_tex, v_tex) -> (u_mm, v_mm)`` maps its
    texel coordinates to material positions (default: ``((u_tex + 0.5) pitch, (v_tex + 0.5) pitch)``,
    the whole sample from its top-left corner; see :func:`truth_texel_mapping`), where
    ``truth.material.evaluate`` gives the true ABRDF (including the cosine) point by point.
    """
    W0, H0 = truth.size
    W = int(width_texels or W0)
    H = int(height_texels or H0)
    p = float(pitch_mm or truth.pitch_mm)
    if texel_to_mm is None:
        texel_to_mm = lambda u, v: ((u + 0.5) * p, (v + 0.5) * p)

    def fn(u, v, L, V):
        um, vm = texel_to_mm(u, v)
        return truth.material.evaluate(um, vm, L, V, shadows=shadows, parallax=parallax)

    return render_function(fn, scene, W, H, p, chunk=chunk, progress=progress)


# ---- output ------------------------------------------------------------------------------

def preview_exposure(image, scene: Scene, *, target: float = 0.8, percentile: float = 99.0) -> float:
    """The PNG preview's scale: ``target / P`` with ``P`` the ``percentile`` of the largest channel
    over the lit cylinder pixels (at least half covered, value > 0); 1 when nothing is lit."""
    img = np.asarray(image, np.float64)
    peak = img.max(axis=2)
    lit = (coverage(scene) >= 0.5) & (peak > 0)
    if not lit.any():
        return 1.0
    p = float(np.percentile(peak[lit], percentile))
    return target / p if p > 0 and np.isfinite(p) else 1.0


def write_render(image, path, scene: Scene, *, exposure: float | None = None, texture: dict | None = None,
                 extra: dict | None = None, dtype: str = "float") -> tuple[Path, Path, float]:
    """Write ``image`` (H, W, 3) linear to ``path`` (EXR, ``dtype`` 'float' or 'half') with the scene's
    metadata, and an 8-bit sRGB preview ``<stem>.png`` beside it; returns (exr, png, exposure).

    ``texture``: optional ``{"width_texels", "height_texels", "pitch_mm"}`` of the rendered texture,
    recorded with the texels-per-mm on the surface; ``extra``: more attributes (name -> str/float),
    stored under ``render:``. The preview is ``linear_to_srgb(image * exposure)``, exposure by
    default from :func:`preview_exposure` (99th percentile of the lit pixels -> 0.8).
    """
    from .colour import linear_to_srgb
    from .imageio import write_image
    path = Path(path)
    img = np.asarray(image, np.float32)
    if img.shape != (scene.height_px, scene.width_px, 3):
        raise BTFValueError(f"write_render: image of shape {img.shape}; expected the scene's "
                            f"({scene.height_px}, {scene.width_px}, 3)")
    if path.suffix.lower() != ".exr":
        raise BTFValueError(f"{path}: expected an .exr output (the PNG preview is written beside it)")
    if exposure is None:
        exposure = preview_exposure(img, scene)
    exposure = float(exposure)
    if not (exposure > 0 and math.isfinite(exposure)):
        raise BTFValueError(f"write_render: exposure {exposure!r}; expected a positive value")
    meta = scene.to_metadata()
    if texture is not None:
        try:
            tw, th, tp = int(texture["width_texels"]), int(texture["height_texels"]), float(texture["pitch_mm"])
        except (KeyError, TypeError, ValueError):
            raise BTFValueError(f"write_render: texture {texture!r}; expected width_texels, height_texels, "
                                "pitch_mm") from None
        texel_mm = tp * scene.texture_scale
        meta.update({"render:texture_size_texels": f"{tw} x {th}", "render:texture_pitch_mm": tp,
                     "render:texel_mm_on_surface": texel_mm, "render:texels_per_mm": 1.0 / texel_mm,
                     "render:texture_repeats_around": 2 * math.pi * scene.radius_mm / (tw * texel_mm),
                     "render:texture_repeats_along": scene.height_mm / (th * texel_mm)})
    for k, v in (extra or {}).items():
        meta["render:" + k] = v if isinstance(v, (str, float)) else (float(v) if isinstance(v, (int, np.number))
                                                                      else json.dumps(v))
    meta["render:preview_exposure"] = exposure
    png = path.with_suffix(".png")
    write_image(path, img, dtype=dtype, attributes=meta)
    # PNG text chunks hold strings only: the scene JSON and the exposure.
    write_image(png, linear_to_srgb(img * exposure), dtype="uint8",
                attributes={"render:scene": meta["render:scene"], "render:preview_exposure": f"{exposure:.9g}"})
    return path, png, exposure
