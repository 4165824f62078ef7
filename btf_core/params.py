"""Every user-facing parameter, declared once: name, default, unit, bounds and help text.

The parameter dataclasses below are what the library takes (``ExtrapolationParams`` for the engine,
``FitOptions`` for the fit, ``PrepareOptions`` for ``workflow.prepare``). Each field that a user sets
carries a :class:`Param` in its metadata, and every front end is generated from it: the ``btf``
command's options (:func:`add_arguments`, :func:`from_namespace`), the Blender panel's and
preferences' properties (``blender_addon/props.py``), the library catalog's keys
(:func:`catalog_keys`) and the tables of docs/parameters.md (:func:`markdown_table`). ``tests/test_params.py`` and
the Blender tests fail when a front end drifts from this file.

This module imports nothing heavy: the Blender add-on reads it when it registers.

Example
-------
>>> import argparse
>>> ap = argparse.ArgumentParser()
>>> add_arguments(ap, ExtrapolationParams, keys=("wc", "theta"))
>>> from_namespace(ExtrapolationParams, ap.parse_args(["--theta", "30"]))
ExtrapolationParams(ws=1.0, wc=10.0, R=1, theta_deg=30.0, descriptor='difference', search='auto', nprobe=None, seed=0, blend=None, blend_bandwidth=1.0, blend_sharpen=None, appearance_weight=None, tileable=False, tile_overlap_mm=None)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass

from .errors import BTFValueError

DESCRIPTORS = (("difference", "L* differences", "The paper's surface descriptors: differences of CIELAB L* "
                                                "between opposite scans (eq. 6-10)"),
               ("normals", "Photometric normals", "Least-squares photometric stereo with the four lamp directions"))
SEARCHES = (("auto", "Automatic", "kd-tree up to 32 dimensions, else ivf"),
            ("kdtree", "kd-tree", "exact; fast up to about 32 dimensions"),
            ("exact", "Exact", "brute force"),
            ("ivf", "IVF", "approximate, recall >= 0.99 measured"))
SHEEN_MODES = (("auto", "Auto", "when it lowers the held-out error by 3 %"),
               ("on", "On", "fit a sheen weight per texel"),
               ("off", "Off", "no sheen layer"))
REFERENCES = (("paper", "Paper", "the paper's grey reflectances"),
              ("colour-science-2014", "colour-science 2014", "ColorChecker 2014 reflectances of colour-science"))
CROPS = (("material", "Material", "the material all scans cover"),
         ("overlap", "Overlap", "the scans' whole overlap"))


#: how a unit reads after a number in a message or a help text
_UNIT_WORDS = {"deg": " degrees", "mm": " mm", "px": " px"}


@dataclass(frozen=True)
class Param:
    """One user-facing parameter. ``field``, ``default``, ``kind`` and ``optional`` come from the
    dataclass field that declares it; the rest is given there.

    key : what users type and see: the CLI option's stem (``--key``, ``_`` as ``-``), the Blender
        property's name and the catalog key.
    label : a short name for user interfaces (``w_s``, ``θ``).
    help : one sentence, without the default (front ends add it).
    unit : ``deg``, ``mm``, ``px`` or ``""``.
    minimum, maximum : bounds, inclusive; ``soft_maximum`` only limits a slider.
    choices : ``(value, label, description)`` of an enumerated parameter.
    flag : the CLI option when it is not ``--key`` (``-R``).
    ui_default : what a user interface that cannot hold None shows for a None default (the lamp's
        90 degrees; a blend of 0, meaning "copy").
    cli : False where the ``btf`` command does not offer it.
    convert : the parser of the option's text for values that are not one number or word (a size
        ``WxH``: :mod:`btf_core.argtypes`).
    """

    key: str
    label: str
    help: str
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    soft_maximum: float | None = None
    choices: tuple = ()
    flag: str | None = None
    metavar: str | None = None
    ui_default: object = None
    cli: bool = True
    convert: object = None
    field: str = ""
    default: object = None
    kind: type = float
    optional: bool = False

    @property
    def option(self) -> str:
        return self.flag or "--" + self.key.replace("_", "-")

    @property
    def values(self) -> tuple:
        return tuple(c[0] for c in self.choices)

    def describe(self) -> str:
        """The help text with its default and unit, as the CLI shows it."""
        if self.default is None or self.kind is bool:
            return self.help
        if isinstance(self.default, tuple):
            sep = "x" if self.metavar == "WxH" else ","
            return f"{self.help} (default {sep.join(str(v) for v in self.default)})"
        unit = _UNIT_WORDS.get(self.unit, "")
        return f"{self.help} (default {self.default:g}{unit})" if isinstance(self.default, float) \
            else f"{self.help} (default {self.default})"


def param(default, **kw) -> dataclasses.Field:
    """A dataclass field whose metadata declares a user-facing :class:`Param`."""
    return dataclasses.field(default=default, metadata={"param": Param(**kw)})


_KINDS = {"float": float, "int": int, "str": str, "bool": bool}


def declared(cls) -> list[Param]:
    """The :class:`Param` of every declared field of a parameter dataclass, in field order."""
    out = []
    for f in dataclasses.fields(cls):
        p = f.metadata.get("param")
        if p is None:
            continue
        names = [t.strip() for t in str(f.type).split("|")]
        kind = next((_KINDS[t] for t in names if t in _KINDS), tuple)
        out.append(dataclasses.replace(p, field=f.name, default=f.default, kind=kind, optional="None" in names))
    return out


def by_key(cls) -> dict[str, Param]:
    return {p.key: p for p in declared(cls)}


def _converter(p: Param):
    def convert(text: str):
        try:
            v = p.kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {'an integer' if p.kind is int else 'a number'}"
                                             ) from None
        return v
    return convert


def add_arguments(parser, cls, keys=None) -> None:
    """Add a ``--key`` option to ``parser`` for each declared parameter of ``cls`` (those in ``keys``
    only, if given); :func:`from_namespace` reads them back. Bounds are the dataclass's ``validate``'s
    to check, in the library's words."""
    for p in declared(cls):
        if (keys is not None and p.key not in keys) or not p.cli:
            continue
        kw = dict(dest=p.field, default=p.default, help=p.describe().replace("%", "%%"))
        if p.kind is bool:
            kw["action"] = "store_false" if p.default else "store_true"
        elif p.choices:
            kw["choices"] = p.values
            if p.kind is int:
                kw["type"] = int
        else:
            kw["type"] = p.convert or _converter(p)
            kw["metavar"] = p.metavar or p.key.upper()
        parser.add_argument(p.option, **kw)


def from_namespace(cls, args, **overrides):
    """An instance of ``cls`` from parsed arguments (fields ``add_arguments`` added; the others keep
    their defaults), with ``overrides`` on top."""
    values = {p.field: getattr(args, p.field) for p in declared(cls) if hasattr(args, p.field)}
    values.update(overrides)
    return cls(**values)


def catalog_keys(cls) -> dict[str, tuple[str, type]]:
    """Catalog key -> (dataclass field, kind), for the library's ``[material.*]`` tables."""
    return {p.key: (p.field, p.kind) for p in declared(cls)}


def markdown_table(cls) -> str:
    """The docs' table of a parameter dataclass (docs/parameters.md): option, default, unit, bounds, meaning."""
    rows = ["| option | default | unit | range | meaning |", "|---|---|---|---|---|"]
    for p in declared(cls):
        if p.choices:
            rng = ", ".join(map(str, p.values))
        elif p.minimum is not None or p.maximum is not None:
            lo = "" if p.minimum is None else f"{p.minimum:g}"
            hi = "" if p.maximum is None else f"{p.maximum:g}"
            rng = f"{lo} to {hi}" if lo and hi else (f">= {lo}" if lo else f"<= {hi}")
        else:
            rng = ""
        default = "" if p.default is None else (f"{p.default:g}" if isinstance(p.default, float) else
                                                 ("x" if p.metavar == "WxH" else ",").join(map(str, p.default))
                                                 if isinstance(p.default, tuple) else str(p.default))
        if p.kind is bool:  # a flag: off unless given (--no-X for a default that is on)
            default = "off"
        rows.append(f"| `{p.option}` | {default} | {p.unit} | {rng} | {p.help} |")
    return "\n".join(rows) + "\n"


def _check_range(p: Param, v) -> None:
    if v is None and p.optional:
        return
    if p.choices:
        if v not in p.values:
            raise BTFValueError(f"{p.key} {v!r}; expected one of {', '.join(map(str, p.values))}")
        return
    if p.kind in (int, float):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise BTFValueError(f"{p.key} = {v!r}; expected a finite number")
        if p.kind is int and int(v) != v:
            raise BTFValueError(f"{p.key} = {v}; expected an integer")
        unit = _UNIT_WORDS.get(p.unit, "")
        if p.minimum is not None and v < p.minimum:
            raise BTFValueError(f"{p.key} = {v}{unit}; expected >= {p.minimum:g}")
        if p.maximum is not None and v > p.maximum:
            raise BTFValueError(f"{p.key} = {v}{unit}; expected <= {p.maximum:g}")


def check_ranges(obj) -> None:
    """Check every declared field of ``obj`` against its choices and bounds (BTFValueError)."""
    for p in declared(type(obj)):
        _check_range(p, getattr(obj, p.field))


#: the parameters that the Blender panel (and scenes/run_flow.py, which drives it) sets, by step
PANEL_KEYS = {"prepare": ("lamp_azimuth", "lamp_angle", "nonrigid", "flow_spacing", "max_residual", "region"),
              "extrapolate": ("ws", "wc", "R", "theta", "descriptor", "blend", "tileable", "tile_overlap"),
              "fit": ("sheen",), "textures": ("preset", "power_of_two"), "cluster": ("scheduler", "workers")}


# ---- the engine ---------------------------------------------------------------------------------

@dataclass
class ExtrapolationParams:
    """Parameters of the extrapolation (the paper's names; angles in degrees).

    ws, wc : weights of the surface descriptors and of the colour values (eq. 11).
    R : neighbourhood radius; constraint vectors have 14 (2R + 1)^2 values.
    theta_deg : zenith angle of the BTF lights matched to the scans (the paper: 22).
    descriptor : "difference" (the paper's L* differences) or "normals" (photometric normals).
    search : "auto", "kdtree", "ivf" or "exact" (see :mod:`.extrapolate.search`).
    nprobe : lists scanned per query by the "ivf" search (default: its own).
    seed : seeds the search's k-means (results are reproducible).
    blend : None (the paper: copy the nearest sample texel; the output is the sample plus an index
        map) or K >= 1: combine the eigentexture rows of the K nearest, weighted by constraint
        distance (:mod:`.extrapolate.blend`); the output then holds materialised eigentextures.
        K = 1 equals plain copying bit for bit.
    blend_bandwidth : the relative kernel width beta of :func:`.extrapolate.blend.blend_weights`.
    blend_sharpen : the gain of the fine detail given back to a blend (:mod:`.extrapolate.sharpen`);
        None: chosen by ``--auto`` (K >= 2) to match the contrast of the nearest texels' copy, none
        otherwise; 1: none.
    appearance_weight : the share alpha of the learned appearance term in the search's distance
        (:mod:`.extrapolate.appearance`): None: chosen by ``--auto``, which learns the term on the overlap,
        none otherwise; 0: the paper's search; > 0 needs ``--auto``.
    tileable : join the output's opposite edges (:mod:`.extrapolate.tiling`); the output is smaller by
        the overlap on each axis.
    tile_overlap_mm : the overlap band's width in mm; None or 0: searched per axis around
        :func:`.extrapolate.tiling.default_overlap`.
    """

    ws: float = param(1.0, key="ws", label="w_s", minimum=0.0, soft_maximum=20.0,
                      help="weight of the surface descriptors in the constraint vectors (the paper: 1)")
    wc: float = param(10.0, key="wc", label="w_c", minimum=0.0, soft_maximum=50.0,
                      help="weight of the colours under the four lights in the constraint vectors (the paper: 10)")
    R: int = param(1, key="R", label="R", flag="-R", minimum=0, soft_maximum=4,
                   help="neighbourhood radius: constraint vectors over (2R+1)^2 texels; 0 is fastest, 1 removes "
                        "most noise")
    theta_deg: float = param(22.0, key="theta", label="θ", unit="deg", minimum=0.0, maximum=89.9,
                             soft_maximum=80.0,
                             help="zenith angle of the BTF lights that stand in for the scanner lamp")
    descriptor: str = param("difference", key="descriptor", label="Descriptor", choices=DESCRIPTORS,
                            help="surface descriptor: the paper's L* differences or photometric normals")
    search: str = param("auto", key="search", label="Search", choices=SEARCHES,
                        help="nearest-neighbour search: auto (kd-tree up to 32 dimensions, else ivf), kdtree "
                             "(exact), ivf (approximate, recall >= 0.99 measured), exact (brute force)")
    nprobe: int | None = param(None, key="nprobe", label="Lists probed", minimum=1,
                               help="ivf: lists scanned per query (more: slower, better)")
    seed: int = param(0, key="seed", label="Seed", help="seed of the ivf index's k-means")
    blend: int | None = param(None, key="blend", label="Blend", minimum=1, soft_maximum=16, metavar="K",
                              ui_default=0,
                              help="combine the coefficients of the K nearest sample texels, weighted by "
                                   "constraint distance, instead of copying the nearest (the output stores "
                                   "materialised eigentextures); 1 equals plain copying; none or 0 in the panel: "
                                   "copy, as the paper")
    blend_bandwidth: float = param(1.0, key="blend_bandwidth", label="Blend bandwidth", metavar="BETA",
                                   help="relative kernel width of --blend, weights exp(-(d_j^2/d_1^2 - 1)/BETA); "
                                        "--auto chooses it")
    blend_sharpen: float | None = param(None, key="blend_sharpen", label="Blend sharpen", minimum=1.0, maximum=4.0,
                                        metavar="GAIN",
                                        help="give a blend back the fine detail that averaging removes: the "
                                             "coefficients' residual from a 1-texel Gaussian times GAIN; default: "
                                             "--auto chooses it (1 to 1.5) to match the top-view contrast of the "
                                             "nearest texels' copy, none without --auto; 1: none")
    appearance_weight: float | None = param(None, key="appearance_weight", label="Appearance weight", minimum=0.0,
                                            maximum=0.95, metavar="ALPHA",
                                            help="with --auto: search by what the scans predict of each "
                                                 "texel's appearance too, learned on the overlap (the nearest "
                                                 "real texel is still copied); ALPHA is the term's share of "
                                                 "the distance; default: --auto chooses it from 0, 0.25, 0.5, "
                                                 "0.75 and 0.9 by held-out error among those whose copy is no "
                                                 "flatter on the overlap; 0: the paper's search")
    tileable: bool = param(False, key="tileable", label="Tileable",
                           help="make the output tile seamlessly: minimum-error cuts join its opposite edges "
                                "through an overlap band, which the output is smaller by, bending a grain or "
                                "a print into itself where it meets out of phase")
    tile_overlap_mm: float | None = param(None, key="tile_overlap", label="Tile overlap", unit="mm", minimum=0.0,
                                          metavar="MM", ui_default=0.0,
                                          help="width of the band where --tileable joins the edges (default, or 0 "
                                               "in the panel: searched per axis from a sixteenth to a quarter of "
                                               "the shorter side, for the cut that joins best)")

    def validate(self) -> None:
        for name in ("ws", "wc"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise BTFValueError(f"weight {name} = {v}; expected a finite value >= 0")
        if self.ws == 0 and self.wc == 0:
            raise BTFValueError("weights ws = 0 and wc = 0: every sample texel would match; expected at least one > 0")
        if int(self.R) != self.R or self.R < 0:
            raise BTFValueError(f"R = {self.R}; expected an integer >= 0")
        if not (0.0 <= self.theta_deg < 90.0):
            raise BTFValueError(f"theta = {self.theta_deg} degrees; expected 0 <= theta < 90")
        if self.descriptor not in by_key(ExtrapolationParams)["descriptor"].values:
            raise BTFValueError(f"descriptor {self.descriptor!r}; expected one of "
                                f"{', '.join(v for v, _, _ in DESCRIPTORS)}")
        if self.search not in by_key(ExtrapolationParams)["search"].values:
            raise BTFValueError(f"search {self.search!r}; expected one of {', '.join(v for v, _, _ in SEARCHES)}")
        if self.nprobe is not None and self.nprobe < 1:
            raise BTFValueError(f"nprobe = {self.nprobe}; expected >= 1")
        if self.blend is not None and (int(self.blend) != self.blend or self.blend < 1):
            raise BTFValueError(f"blend K = {self.blend}; expected an integer >= 1 (or None: copy one texel)")
        if not (math.isfinite(self.blend_bandwidth) and self.blend_bandwidth > 0):
            raise BTFValueError(f"blend bandwidth {self.blend_bandwidth}; expected a finite value > 0")
        if self.blend_sharpen is not None and not (math.isfinite(self.blend_sharpen) and self.blend_sharpen >= 1.0):
            raise BTFValueError(f"blend sharpen gain {self.blend_sharpen}; expected a finite value >= 1 (1: none)")
        if self.blend_sharpen is not None and self.blend_sharpen != 1.0 and self.blend is None:
            raise BTFValueError(f"blend sharpen gain {self.blend_sharpen} without --blend; expected --blend K (it "
                                "sharpens the blended coefficients; a copy keeps the sample's own detail)")
        if self.appearance_weight is not None and not (0.0 <= self.appearance_weight <= 0.95):
            raise BTFValueError(f"appearance weight {self.appearance_weight}; expected 0 <= ALPHA <= 0.95 (0: the "
                                "paper's search)")
        if self.tile_overlap_mm is not None and not (math.isfinite(self.tile_overlap_mm) and self.tile_overlap_mm >= 0):
            raise BTFValueError(f"tile overlap {self.tile_overlap_mm} mm; expected a finite width >= 0 (0: the default)")
        check_ranges(self)


# ---- the fit ------------------------------------------------------------------------------------

@dataclass
class FitOptions:
    """Parameters of the fit.

    pairs : training (light, view) pairs per texel (a seeded subset of all sampled pairs).
    holdout : further pairs, disjoint from the training ones, for the residual statistics.
    iterations : Levenberg-Marquardt iterations.
    eps : offset of the log residuals, ``log(value + eps)`` (the ABRDF's units, 1/sr).
    sheen : "off", "on" (fit a sheen weight per texel) or "auto" (on when it lowers the held-out
        log RMSE of a subset of texels by at least 3 %).
    sheen_roughness : the material's constant Sheen Roughness; None: chosen from a grid.
    block : texels per block (memory is about 200 bytes x pairs x block).
    ao_radius_mm : reach of the horizon search of the AO map; None: 16 texels.
    seed : seeds the choice of pairs and texels.
    """

    pairs: int = param(768, key="pairs", label="Pairs", minimum=16, metavar="N",
                       help="training (light, view) pairs per texel")
    holdout: int = param(512, key="holdout", label="Held-out pairs", minimum=0, metavar="N",
                         help="held-out pairs for the residual statistics")
    iterations: int = param(12, key="iterations", label="Iterations", minimum=0, metavar="N",
                            help="Levenberg-Marquardt iterations")
    eps: float = param(0.01, key="eps", label="Log offset", cli=False,
                       help="offset of the log residuals, log(value + eps), 1/sr")
    sheen: str = param("auto", key="sheen", label="Sheen", choices=SHEEN_MODES,
                       help="fit a sheen layer: auto (when it lowers the held-out error by 3 %), on, off")
    sheen_roughness: float | None = param(None, key="sheen_roughness", label="Sheen roughness", minimum=0.0,
                                          maximum=1.0, metavar="R",
                                          help="the material's Sheen Roughness (default: chosen from 0.3, 0.5, 0.8)")
    block: int = param(512, key="block", label="Block", minimum=1, cli=False,
                       help="texels per block (memory is about 200 bytes x pairs x block)")
    ao_radius_mm: float | None = param(None, key="ao_radius_mm", label="AO radius", unit="mm", cli=False,
                                       help="reach of the horizon search of the AO map (default: 16 texels)")
    seed: int = param(0, key="seed", label="Seed", help="seeds the choice of pairs and texels")

    def validate(self) -> None:
        if int(self.pairs) < 16:
            raise BTFValueError(f"pairs = {self.pairs}; expected at least 16 training pairs per texel")
        if int(self.holdout) < 0:
            raise BTFValueError(f"holdout = {self.holdout}; expected >= 0")
        if int(self.iterations) < 0:
            raise BTFValueError(f"iterations = {self.iterations}; expected >= 0")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise BTFValueError(f"eps = {self.eps}; expected a positive log offset")
        if self.sheen not in by_key(FitOptions)["sheen"].values:
            raise BTFValueError(f"sheen {self.sheen!r}; expected one of {', '.join(v for v, _, _ in SHEEN_MODES)}")
        if self.sheen_roughness is not None and not (0.0 < self.sheen_roughness <= 1.0):
            raise BTFValueError(f"sheen roughness {self.sheen_roughness}; expected 0 < r <= 1")
        if int(self.block) < 1:
            raise BTFValueError(f"block = {self.block}; expected >= 1")
        if self.ao_radius_mm is not None and not (self.ao_radius_mm > 0):
            raise BTFValueError(f"AO radius {self.ao_radius_mm} mm; expected > 0")
        check_ranges(self)


# ---- the texture set's files --------------------------------------------------------------------

TEXTURE_FORMATS = (("png", "PNG", "16-bit PNG maps (the height: float EXR)"),
                   ("exr", "EXR", "half-float EXR maps"))
TEXTURE_PRESETS = (("blender", "Blender", "the add-on's Build Material and Node Wrangler's Principled setup"),
                   ("gltf", "glTF", "glTF 2.0: baseColor, normal, occlusionRoughnessMetallic, 8-bit"),
                   ("unreal", "Unreal", "T_<name>_BC, _N (DirectX), _ORM, 8-bit"),
                   ("unity", "Unity HDRP", "HDRP Lit: BaseColorMap, MaskMap, NormalMap, HeightMap, 8-bit"))
HEIGHT_ENCODINGS = (("mm", "mm", "float EXR, millimetres, mean zero"),
                    ("node-wrangler-5", "Node Wrangler, Blender 5", "float EXR, 0.5-centred for the Displacement "
                                                                    "node's Blender 5 defaults (Scale 0.01)"),
                    ("node-wrangler-4", "Node Wrangler, Blender 4", "float EXR, 0.5-centred for the Displacement "
                                                                    "node's Blender 4 defaults (Scale 1)"),
                    ("normalised", "Normalised", "16-bit PNG from the minimum to the maximum, range in the JSON"))


@dataclass
class TextureSetOptions:
    """How ``btf fit`` writes the texture set (:mod:`btf_core.fit.textureset`).

    format : the blender preset's map files, ``png`` or ``exr``.
    preset : the target's layout: names, packing, bit depth, normal convention.
    height_encoding : how the height map is stored; None: the preset's own.
    power_of_two : resample every map to the nearest power of two on each axis.
    """

    format: str = param("png", key="format", label="Format", choices=TEXTURE_FORMATS,
                        help="map files of the blender preset: 16-bit PNG or half-float EXR (the height is float "
                             "EXR; the other presets write 8-bit PNG)")
    preset: str = param("blender", key="preset", label="Preset", choices=TEXTURE_PRESETS,
                        help="the target the maps are laid out for: blender, gltf, unreal or unity (docs/fit.md)")
    height_encoding: str | None = param(None, key="height_encoding", label="Height encoding",
                                        choices=HEIGHT_ENCODINGS,
                                        help="how the height map is stored (default: the preset's; mm for blender "
                                             "and gltf, normalised for unreal and unity)")
    power_of_two: bool = param(False, key="power_of_two", label="Power of two",
                               help="resample every map to the nearest power of two on each axis (the texel size "
                                    "recorded changes; the set covers the same mm)")

    def validate(self) -> None:
        for key in ("format", "preset"):
            v = getattr(self, key)
            if v not in by_key(TextureSetOptions)[key].values:
                raise BTFValueError(f"texture-set {key} {v!r}; expected one of "
                                    f"{', '.join(by_key(TextureSetOptions)[key].values)}")
        if self.height_encoding is not None and self.height_encoding not in by_key(TextureSetOptions)[
                "height_encoding"].values:
            raise BTFValueError(f"height encoding {self.height_encoding!r}; expected one of "
                                f"{', '.join(v for v, _, _ in HEIGHT_ENCODINGS)}")
        if self.preset != "blender" and self.format != "png":
            raise BTFValueError(f"texture format {self.format!r} with preset {self.preset!r}; expected png (the "
                                f"{self.preset} preset writes 8-bit PNGs)")


# ---- scan preparation ---------------------------------------------------------------------------

@dataclass
class PrepareOptions:
    """The options of ``workflow.prepare`` that a user sets (its keyword arguments of these names).

    None for the lamp and the resolution: the capture folder's record, else 90 degrees, 30 degrees
    and the files' metadata.
    """

    reference: str = param("paper", key="reference", label="Grey reference", choices=REFERENCES,
                           help="grey reflectances of the ColorChecker row")
    lamp_azimuth_deg: float | None = param(None, key="lamp_azimuth", label="Lamp azimuth", unit="deg",
                                           minimum=-360.0, maximum=360.0, ui_default=90.0,
                                           help="azimuth of the lamp in the first scan's image (x right, y up; "
                                                "default: the capture folder's, else 90 = top)")
    lamp_angle_deg: float | None = param(None, key="lamp_angle", label="Lamp angle", unit="deg", minimum=0.0,
                                         maximum=89.9, soft_maximum=80.0, ui_default=30.0,
                                         help="lamp angle from the normal, 0 to below 90 degrees (default: the "
                                              "capture folder's, else 30)")
    dpi: float | None = param(None, key="dpi", label="Resolution", minimum=50.0, maximum=25600.0,
                              help="scan resolution, 50 to 25600 dpi, of both axes, overriding the files' metadata")
    nonrigid: bool = param(False, key="nonrigid", label="Non-rigid",
                           help="also fit a smooth non-rigid residual (cloth, leather)")
    mirror: bool = param(False, key="mirror", label="Mirror", help="also consider mirrored scans")
    crop: str = param("material", key="crop", label="Crop", choices=CROPS,
                      help="crop to the material all scans cover or to their whole overlap")
    flow_spacing_mm: float | None = param(None, key="flow_spacing", label="Flow spacing", unit="mm",
                                          minimum=0.5, soft_maximum=20.0, metavar="MM", ui_default=4.5,
                                          help="node spacing of the non-rigid flow on the sample (default 4.5): "
                                               "smaller follows tighter deformation, larger is steadier")
    max_residual_px: float | None = param(None, key="max_residual", label="Max residual", unit="px", metavar="PX",
                                          minimum=0.01, soft_maximum=10.0, ui_default=0.0,
                                          help="accept registration residuals up to PX scan pixels (a "
                                               "known-imperfect capture; recorded in scanset.json); default "
                                               "(0 in the panel): 1 px or half an output texel, whichever "
                                               "is more, 0.3 px on a printed carrier")
    region: str | None = param(None, key="region", label="Region", metavar="X,Y,W,H",
                               help="register on this rectangle of scan 0 only (the sample, when it lies on a "
                                    "printed board or a lid reflects): pixels, or millimetres when it ends in mm "
                                    "(e.g. 5,5,40,40mm)")

    def validate(self) -> None:
        """The checks ``btf prepare`` makes before it reads a file, in the library's words."""
        from .prepare.checks import check_options
        check_options(dpi=self.dpi, lamp_angle_deg=self.lamp_angle_deg, lamp_azimuth_deg=self.lamp_azimuth_deg,
                      max_residual_px=self.max_residual_px)
        check_ranges(self)


# ---- scanner capture ----------------------------------------------------------------------------

@dataclass
class CaptureOptions:
    """The scan settings of a guided capture (``btf capture``, the panel's Capture), as
    ``CaptureSession`` takes them."""

    dpi: float = param(1200.0, key="dpi", label="Resolution", minimum=50.0, maximum=4800.0,
                       help="scan resolution in dots per inch (the method: 1200)")
    depth: int = param(16, key="depth", label="Bits", choices=((8, "8-bit", "8 bits per sample"),
                                                              (16, "16-bit", "16 bits per sample")),
                       help="bits per sample")

    def validate(self) -> None:
        check_ranges(self)


# ---- where the heavy steps run --------------------------------------------------------------------

@dataclass
class ClusterOptions:
    """Where ``btf extrapolate`` and ``btf library build`` run (:mod:`btf_core.cluster`): in this
    process (neither given), on a running Dask cluster, or on a local one of N worker processes."""

    scheduler: str | None = param(None, key="scheduler", label="Scheduler", metavar="ADDRESS",
                                  help="run on the Dask cluster of this scheduler (e.g. tcp://host:8786); inputs "
                                       "and outputs must lie on a path that every worker sees")
    workers: int | None = param(None, key="workers", label="Workers", minimum=1, soft_maximum=64, ui_default=0,
                                metavar="N", help="run on a local Dask cluster of N worker processes on this "
                                                  "machine (0 in the panel: in this process)")

    def validate(self) -> None:
        if self.scheduler is not None and self.workers is not None:
            raise BTFValueError(f"--scheduler {self.scheduler} and --workers {self.workers}: expected one of them "
                                "(a running cluster, or a local one of N workers)")
        if isinstance(self.workers, int) and not isinstance(self.workers, bool) and self.workers < 1:
            raise BTFValueError(f"--workers {self.workers}: expected at least 1 worker process")
        check_ranges(self)
