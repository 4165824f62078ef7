"""Material libraries: a catalog of captures -> fitted texture sets -> a Blender asset library.

This is the bpy-free half of ``btf library build`` (the Blender half, which builds the materials,
marks them as assets and renders their previews, is :mod:`blender_addon.library`).

The catalog (``CATALOG.toml``) lists materials; paths are relative to the catalog's folder::

    [defaults]                      # optional: merged into every material
    author = "Studio"
    licence = "CC-BY-4.0"
    [defaults.extrapolate]
    R = 1

    [[material]]
    name = "Brown leather"          # asset name; the folder is its slug (brown-leather)
    category = "Leather/Natural"    # the asset catalog path
    tags = ["leather", "brown"]
    description = "Full-grain, measured"
    btf = "captures/brown/sample.btf"         # one of three input forms:
    scans = "captures/brown"                  #  1. sample BTF + four scans (a folder or 4 files)
    colorchecker = "captures/brown/cc.tif"    #     (+ ColorChecker; found in the folder if absent)
    # scanset = "prepared/brown"              #  2. sample BTF + a scan set of btf prepare
    # extrapolated = "brown_full.btf"         #  3. an already extrapolated BTF
    [material.prepare]                        # btf prepare: reference, lamp_azimuth, lamp_angle, dpi, ...
    [material.extrapolate]                    # ws, wc, R, theta, descriptor, search, seed, blend, ...
    [material.fit]                            # FitOptions: pairs, holdout, iterations, sheen, ...; format

Each material gets a content hash: the tool version, its parameters and the contents of its input
files (hashed in streamed blocks; a file whose size and mtime are unchanged reuses the hash cached in
the manifest). The library's manifest (``LIBRARY_DIR/library.json``) records what was built from which
hash, so :func:`plan` rebuilds only what changed. A second, *asset* key adds the asset's metadata and
the pack option: a change of tags or description redoes only the Blender part.

Layout of ``LIBRARY_DIR``::

    library.json                    manifest
    blender_assets.cats.txt         Blender's asset catalogs (stable UUIDs, uuid5 of the path)
    <slug>/scans/                   prepared scan set (input form 1)
    <slug>/<slug>.btf (+ _index.png, _distance.exr, .json)   extrapolation (forms 1 and 2)
    <slug>/textures/<slug>_*.png, <slug>_textureset.json     fitted texture set
    <slug>/<slug>.blend             the asset (Blender part), images referenced relatively
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tomllib
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__, params
from .errors import BTFError, BTFFormatError, BTFValueError
from .publish import adopt, atomic_file, foreign_files

MANIFEST = "library.json"
CATS_FILE = "blender_assets.cats.txt"
MANIFEST_VERSION = 1
#: namespace of the catalog UUIDs: uuid5(CATALOG_NAMESPACE, path) is the same on every rebuild
CATALOG_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://btf-extrapolation/asset-catalog")
HASH_BLOCK = 1 << 20  # bytes read at a time
MAX_CATALOG_BYTES = 16 << 20  # thousands of materials; bounds what parsing it takes

ENTRY_KEYS = {"name", "category", "tags", "author", "licence", "license", "copyright", "description",
              "btf", "scans", "colorchecker", "scanset", "extrapolated", "prepare", "extrapolate", "fit"}
META_KEYS = ("author", "licence", "copyright", "description")
#: catalog key -> (keyword of workflow.prepare / field of ExtrapolationParams / of FitOptions, kind):
#: the keys are the parameters' declared ones (btf_core.params), the same as the CLI's options
PREPARE_KEYS = params.catalog_keys(params.PrepareOptions)
EXTRAPOLATE_KEYS = params.catalog_keys(params.ExtrapolationParams)
#: the fit's options and how its texture set is written (format, preset, ...), in one [material.fit] table
FIT_KEYS = {**params.catalog_keys(params.FitOptions), **params.catalog_keys(params.TextureSetOptions)}


class EntryError(BTFValueError):
    """A catalog entry that cannot be built: names the catalog, the entry and what is wrong."""

    def __init__(self, catalog, entry: str, message: str):
        self.catalog, self.entry = str(catalog), entry
        super().__init__(f"{catalog}: material {entry!r}: {message}")


def slugify(name: str) -> str:
    """``'Brown leather (2)'`` -> ``'brown-leather-2'``: the material's folder and file stem."""
    s = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    return s or "material"


@dataclass
class Entry:
    """One valid catalog material (paths absolute, parameters checked).

    kind : "scans" (sample BTF + four scans), "scanset" (sample BTF + prepared scan set) or
        "extrapolated" (a whole-sample BTF).
    inputs : role -> absolute path (str); ``scans`` is a list of four paths or one folder.
    prepare, extrapolate, fit : keyword arguments of the steps (the catalog's names mapped).
    """
    name: str
    slug: str
    kind: str
    inputs: dict
    category: str = ""
    tags: list = field(default_factory=list)
    author: str = ""
    licence: str = ""
    copyright: str = ""
    description: str = ""
    prepare: dict = field(default_factory=dict)
    extrapolate: dict = field(default_factory=dict)
    fit: dict = field(default_factory=dict)

    @property
    def catalog_id(self) -> str:
        return catalog_uuid(self.category) if self.category else ""

    def metadata(self) -> dict:
        """What the Blender part writes into the asset (no effect on the core part)."""
        return {"name": self.name, "category": self.category, "catalog_id": self.catalog_id,
                "tags": list(self.tags), "author": self.author, "licence": self.licence,
                "copyright": self.copyright, "description": self.description}

    def parameters(self) -> dict:
        return {"kind": self.kind, "prepare": self.prepare, "extrapolate": self.extrapolate, "fit": self.fit}


@dataclass
class Catalog:
    """A parsed catalog: the valid entries and, per bad entry, its name and the reason."""
    path: Path
    entries: list
    problems: list  # [(entry name, message)]


# ---- parsing -------------------------------------------------------------------------------------

def _typed(catalog, name, table_name, table, spec) -> dict:
    if not isinstance(table, dict):
        raise EntryError(catalog, name, f"[{table_name}] must be a table, not {table!r:.80}")
    out = {}
    for key, value in table.items():
        if key not in spec:
            raise EntryError(catalog, name, f"unknown parameter {table_name}.{key}; expected one of "
                                            f"{', '.join(spec)}")
        target, kind = spec[key]
        ok = (isinstance(value, bool) if kind is bool else
              isinstance(value, str) if kind is str else
              isinstance(value, int) and not isinstance(value, bool) and abs(value) < 2**63 if kind is int else
              isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) < 1e300)  # NaN fails
        if not ok:
            expected = {bool: "true or false", str: "a string", int: "an integer", float: "a finite number"}[kind]
            raise EntryError(catalog, name, f"invalid parameter {table_name}.{key} = {value!r:.80}; expected "
                                            f"{expected}")
        out[target] = float(value) if kind is float else value
    return out


def _path(catalog, name, base: Path, role, value) -> Path:
    if not isinstance(value, str) or not value or "\0" in value:
        raise EntryError(catalog, name, f"{role} = {value!r:.80}; expected a file path")
    try:
        p = Path(value).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.exists():
            raise EntryError(catalog, name, f"{role}: {p} does not exist")
        return p.resolve()
    except (OSError, RuntimeError) as e:  # a name too long, ~nosuchuser
        raise EntryError(catalog, name, f"{role} = {value!r:.80}: {getattr(e, 'strerror', None) or e}; "
                                        "expected a file path") from None


def parse_entry(raw: dict, catalog, defaults: dict | None = None) -> Entry:
    """Check one ``[[material]]`` table (merged over ``[defaults]``) and return its :class:`Entry`.

    Raises :class:`EntryError` (naming the entry) for a missing file, an unknown key or a bad value.
    """
    catalog = Path(catalog)
    base = catalog.parent
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        raise EntryError(catalog, str(name), "name: expected a non-empty string")
    d = dict(defaults or {})
    own = set(raw)
    for key in ("prepare", "extrapolate", "fit"):  # tables merge key by key
        if isinstance(d.get(key), dict) and isinstance(raw.get(key), dict):
            raw = dict(raw, **{key: {**d[key], **raw[key]}})
    raw = {**d, **raw}
    unknown = sorted(set(raw) - ENTRY_KEYS)
    if unknown:
        raise EntryError(catalog, name, f"unknown key {', '.join(unknown)}; expected some of "
                                        f"{', '.join(sorted(ENTRY_KEYS))}")
    if "license" in raw:
        raw.setdefault("licence", raw.pop("license"))
    for key in META_KEYS + ("category",):
        if not isinstance(raw.get(key, ""), str):
            raise EntryError(catalog, name, f"{key} = {raw[key]!r}; expected a string")
    category = raw.get("category", "").strip().strip("/")
    parts = category.split("/") if category else []
    if any(not p.strip() for p in parts) or ":" in category or "\n" in category:
        raise EntryError(catalog, name, f"category {category!r}: expected a path like 'Leather/Natural' "
                                        "(no empty parts, no ':')")
    tags = raw.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) and t for t in tags):
        raise EntryError(catalog, name, f"tags = {tags!r}; expected a list of non-empty strings")
    forms = [k for k in ("scans", "scanset", "extrapolated") if k in raw]
    if len(forms) != 1:
        raise EntryError(catalog, name, f"inputs: found {', '.join(forms) or 'none'}; expected exactly one of "
                                        "scans (with btf), scanset (with btf) or extrapolated")
    kind = forms[0]
    inputs = {}
    if kind in ("scans", "scanset"):
        if "btf" not in raw:
            raise EntryError(catalog, name, f"{kind} needs the sample BTF (btf = ...)")
        inputs["btf"] = str(_path(catalog, name, base, "btf", raw["btf"]))
    elif "btf" in raw or "colorchecker" in raw:
        raise EntryError(catalog, name, "extrapolated is fitted as it is; remove btf / colorchecker")
    if kind == "scans":
        scans = raw["scans"]
        if isinstance(scans, list):
            if len(scans) != 4:
                raise EntryError(catalog, name, f"scans: {len(scans)} files; expected four (0, 90, 180, 270 degrees)")
            inputs["scans"] = [str(_path(catalog, name, base, f"scans[{i}]", s)) for i, s in enumerate(scans)]
        else:
            folder = _path(catalog, name, base, "scans", scans)
            from .prepare.scans import find_scans
            try:
                found, cc = find_scans(folder)
            except BTFError as e:
                raise EntryError(catalog, name, f"scans: {e}") from None
            inputs["scans"] = [str(p) for p in found]
            if cc is not None and "colorchecker" not in raw:
                inputs["colorchecker"] = str(cc)
        if "colorchecker" in raw:
            inputs["colorchecker"] = str(_path(catalog, name, base, "colorchecker", raw["colorchecker"]))
    elif kind == "scanset":
        if "colorchecker" in raw:
            raise EntryError(catalog, name, "a prepared scan set is already colour-corrected; remove colorchecker")
        p = _path(catalog, name, base, "scanset", raw["scanset"])
        if not (p / "scanset.json").is_file():
            raise EntryError(catalog, name, f"scanset: {p} has no scanset.json; expected a folder of btf prepare")
        inputs["scanset"] = str(p)
    else:
        inputs["extrapolated"] = str(_path(catalog, name, base, "extrapolated", raw["extrapolated"]))
    for key, applies in (("prepare", kind == "scans"), ("extrapolate", kind != "extrapolated")):
        if not applies and key not in own:  # a default for other input forms
            raw.pop(key, None)
    prep = _typed(catalog, name, "prepare", raw.get("prepare", {}), PREPARE_KEYS)
    extra = _typed(catalog, name, "extrapolate", raw.get("extrapolate", {}), EXTRAPOLATE_KEYS)
    fit = _typed(catalog, name, "fit", raw.get("fit", {}), FIT_KEYS)
    if kind != "scans" and prep:
        raise EntryError(catalog, name, f"[prepare] applies to raw scans only, not to {kind}")
    if kind == "extrapolated" and extra:
        raise EntryError(catalog, name, "[extrapolate] does not apply to an already extrapolated BTF")
    # the steps' own checks, so that a bad value is reported now and not halfway through a build
    from .extrapolate.engine import ExtrapolationParams
    from .fit.fit import FitOptions
    tex = {f.name for f in dataclasses.fields(params.TextureSetOptions)}
    try:
        ExtrapolationParams(**extra).validate()
        FitOptions(**{k: v for k, v in fit.items() if k not in tex}).validate()
        params.TextureSetOptions(**{k: v for k, v in fit.items() if k in tex}).validate()
    except BTFValueError as e:
        raise EntryError(catalog, name, f"invalid parameter: {e}") from None
    if prep.get("crop", "material") not in ("material", "full") or (prep.get("dpi") is not None and prep["dpi"] <= 0):
        raise EntryError(catalog, name, f"invalid parameter in [prepare] {prep}; crop is material or full, dpi > 0")
    return Entry(name=name.strip(), slug=slugify(name), kind=kind, inputs=inputs, category=category,
                 tags=list(dict.fromkeys(tags)), author=raw.get("author", ""), licence=raw.get("licence", ""),
                 copyright=raw.get("copyright", ""), description=raw.get("description", ""),
                 prepare=prep, extrapolate=extra, fit=fit)


def load_catalog(path) -> Catalog:
    """Parse ``CATALOG.toml``: the valid entries, and (name, reason) for each entry that is not.

    Raises :class:`~btf_core.errors.BTFFormatError` when the file itself is unusable (unreadable, not
    TOML, no ``[[material]]``); a bad entry is only listed in ``problems``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fp:
            size = os.fstat(fp.fileno()).st_size
            text = fp.read() if size <= MAX_CATALOG_BYTES else b""  # read(n) allocates n bytes up front
    except OSError as e:
        raise BTFFormatError(f"cannot read the catalog ({e.strerror})", path) from None
    # tomllib makes a list object (56 bytes and more) of every two-byte "[]" and recurses once per level
    containers = text.count(b"[") + text.count(b"{")
    if size > MAX_CATALOG_BYTES or containers > 256 + len(text) // 8:
        raise BTFFormatError(f"{size} bytes with {containers} arrays and tables; expected a catalog of at most "
                             f"{MAX_CATALOG_BYTES} bytes with a few tables per material", path)
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise BTFFormatError(f"byte {e.start} is not UTF-8 text; expected a TOML catalog", path) from None
    except RecursionError:
        raise BTFFormatError("nested deeper than the parser allows (about a thousand levels); expected a TOML "
                             "catalog", path) from None
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's 4300-digit limit
        msg = "a number of more than 4300 digits" if "integer string conversion" in str(e) else str(e)
        raise BTFFormatError(f"not a TOML catalog ({msg})", path) from None
    unknown = sorted(set(data) - {"material", "defaults"})
    if unknown:
        raise BTFFormatError(f"unknown table {', '.join(unknown)}; expected [defaults] and [[material]]", path)
    mats = data.get("material")
    if not isinstance(mats, list) or not mats:
        raise BTFFormatError("no [[material]] entries", path)
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict) or "name" in defaults:
        raise BTFFormatError("[defaults] must be a table without a name", path)
    entries, problems, slugs = [], [], {}
    for i, raw in enumerate(mats):
        if not isinstance(raw, dict):
            problems.append((f"#{i + 1}", str(EntryError(path, f"#{i + 1}", f"{raw!r:.60}; expected a "
                                                                             "[[material]] table"))))
            continue
        label = raw.get("name") if isinstance(raw.get("name"), str) and raw.get("name") else f"#{i + 1}"
        try:
            e = parse_entry(raw, path, defaults)
        except EntryError as err:
            problems.append((label, str(err)))
            continue
        if e.slug in slugs:
            problems.append((label, str(EntryError(path, label, f"its folder name {e.slug!r} is already used by "
                                                                f"{slugs[e.slug]!r}; expected distinct names"))))
            continue
        slugs[e.slug] = e.name
        entries.append(e)
    return Catalog(path=path.resolve(), entries=entries, problems=problems)


# ---- hashing -------------------------------------------------------------------------------------

def file_sha256(path, cache: dict | None = None) -> str:
    """SHA-256 of a file's contents, read in blocks; ``cache`` (path -> size, mtime_ns, sha256) skips
    the read when the size and mtime are unchanged, and is updated."""
    path = Path(path)
    st = path.stat()
    key = str(path)
    hit = (cache or {}).get(key)
    if hit and hit.get("size") == st.st_size and hit.get("mtime_ns") == st.st_mtime_ns:
        return hit["sha256"]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(HASH_BLOCK):
            h.update(block)
    if cache is not None:
        cache[key] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": h.hexdigest()}
    return h.hexdigest()


def _input_files(entry: Entry) -> list:
    files = []
    for role, value in sorted(entry.inputs.items()):
        if role == "scanset":
            folder = Path(value)
            files += [(f"scanset/{p.relative_to(folder).as_posix()}", p) for p in sorted(folder.rglob("*"))
                      if p.is_file()]
        elif role == "extrapolated":
            from .extrapolate.engine import side_paths
            files.append((role, Path(value)))
            files += [(f"{role}.{k}", p) for k, p in side_paths(value).items() if p.is_file()]
        elif isinstance(value, list):
            files += [(f"{role}[{i}]", Path(v)) for i, v in enumerate(value)]
        else:
            files.append((role, Path(value)))
    return files


def content_hash(entry: Entry, cache: dict | None = None) -> str:
    """The core part's key: tool version + parameters + input file contents (names do not count)."""
    rec = {"tool": __version__, "parameters": entry.parameters(),
           "files": [(role, file_sha256(p, cache)) for role, p in _input_files(entry)]}
    return hashlib.sha256(json.dumps(rec, sort_keys=True).encode()).hexdigest()


def asset_key(core_hash: str, entry: Entry, pack: bool) -> str:
    """The Blender part's key: the core hash + the asset's metadata + the pack option."""
    rec = {"core": core_hash, "meta": entry.metadata(), "pack": bool(pack)}
    return hashlib.sha256(json.dumps(rec, sort_keys=True).encode()).hexdigest()


# ---- manifest and plan ---------------------------------------------------------------------------

def read_manifest(library_dir) -> dict:
    """The manifest of ``library_dir`` (an empty one when there is none yet)."""
    path = Path(library_dir) / MANIFEST
    if not path.is_file():
        return {"version": MANIFEST_VERSION, "tool": __version__, "materials": {}, "files": {}}
    try:
        m = json.loads(path.read_text())
    except ValueError as e:
        raise BTFFormatError(f"not a library manifest ({e}); delete it to rebuild everything", path) from None
    if not isinstance(m, dict) or m.get("version") != MANIFEST_VERSION or not isinstance(m.get("materials"), dict):
        raise BTFFormatError(f"manifest version {m.get('version') if isinstance(m, dict) else m!r}; expected "
                             f"{MANIFEST_VERSION}", path)
    m.setdefault("files", {})
    return m


def write_manifest(library_dir, manifest: dict) -> Path:
    """Write the manifest atomically (temporary name, then rename)."""
    path = Path(library_dir) / MANIFEST
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(dict(manifest, tool=__version__), indent=1, sort_keys=True))
    return path


def has_work(catalog_path, library_dir, *, pack: bool = False) -> bool:
    """Whether a build of ``catalog_path`` into ``library_dir`` has anything to build (core or Blender
    part); invalid entries do not count."""
    cat = load_catalog(catalog_path)
    lib = Path(library_dir)
    items = plan(cat, read_manifest(lib), library_dir=lib, pack=pack)
    return any(it.action != "skip" for it in items)


@dataclass
class PlanItem:
    """What to do with one entry: ``action`` "build" (core + Blender), "assets" (Blender part only)
    or "skip"; ``reason`` says why; the keys to record once done."""
    entry: Entry
    action: str
    reason: str
    hash: str
    asset_key: str


def plan(catalog: Catalog, manifest: dict, *, library_dir=None, pack: bool = False) -> list:
    """Which entries to build and which to skip, from the content hashes and the manifest.

    With ``library_dir``, an entry whose recorded outputs are missing is rebuilt too. Updates the
    manifest's file-hash cache (``manifest["files"]``) in place.
    """
    cache = manifest.setdefault("files", {})
    items = []
    for e in catalog.entries:
        h = content_hash(e, cache)
        ak = asset_key(h, e, pack)
        old = manifest["materials"].get(e.slug)
        lib = Path(library_dir) if library_dir is not None else None
        if old is None:
            action, reason = "build", "new"
        elif old.get("hash") != h:
            action, reason = "build", "inputs or parameters changed"
        elif lib is not None and not (lib / old.get("textureset", "")).is_file():
            action, reason = "build", "texture set missing"
        elif old.get("asset_key") != ak:
            action, reason = "assets", "asset metadata changed" if old.get("asset_key") else "asset not built"
        elif lib is not None and not (lib / old.get("blend", "")).is_file():
            action, reason = "assets", ".blend missing"
        else:
            action, reason = "skip", "unchanged"
        items.append(PlanItem(e, action, reason, h, ak))
    return items


# ---- catalogs file -------------------------------------------------------------------------------

def catalog_uuid(path: str) -> str:
    """The stable UUID of an asset catalog path (uuid5: the same on every build and machine)."""
    return str(uuid.uuid5(CATALOG_NAMESPACE, path.strip("/")))


def catalog_lines(paths) -> list:
    """``UUID:Path/Sub:Simple-Name`` lines for the paths and all their parents, sorted by path."""
    full = set()
    for p in paths:
        parts = p.strip("/").split("/")
        full.update("/".join(parts[:i]) for i in range(1, len(parts) + 1) if parts[0])
    return [f"{catalog_uuid(p)}:{p}:{p.replace('/', '-')}" for p in sorted(full)]


def write_catalogs(library_dir, paths) -> Path:
    """Write ``blender_assets.cats.txt`` (``VERSION 1``, then one line per catalog) atomically.

    Catalogs of earlier builds no longer used are dropped (their UUID is ``catalog_uuid`` of their path);
    catalogs made by hand in Blender (other UUIDs) are kept.
    """
    path = Path(library_dir) / CATS_FILE
    ours = catalog_lines(paths)
    known = {line.split(":", 2)[1] for line in ours}
    kept = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            s = line.strip()
            if not s or s.startswith(("#", "VERSION")) or s.count(":") < 2:
                continue
            uid, cpath = s.split(":", 2)[:2]
            # ours (uuid5 of the path) are rewritten from the catalog; others were made by hand: kept
            if cpath not in known and uid != catalog_uuid(cpath):
                kept.append(s)
    text = ["# Blender asset catalogs, written by btf library build (btf_core %s)." % __version__,
            "# Lines: UUID:catalog/path:simple-name. Catalogs added here by hand are kept.",
            "", "VERSION 1", "", *ours, *kept, ""]
    with atomic_file(path) as tmp:
        tmp.write_text("\n".join(text), encoding="utf-8")
    return path


def read_catalogs(path) -> dict:
    """``blender_assets.cats.txt`` -> {catalog path: uuid}."""
    out = {}
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines()
    if "VERSION 1" not in (l.strip() for l in lines):
        raise BTFFormatError("no 'VERSION 1' line; expected a Blender asset catalog definition file", path)
    for line in lines:
        s = line.strip()
        if s and not s.startswith(("#", "VERSION")):
            parts = s.split(":", 2)
            if len(parts) != 3:
                raise BTFFormatError(f"line {s!r}; expected UUID:path:simple-name", path)
            out[parts[1]] = parts[0]
    return out


# ---- the core part -------------------------------------------------------------------------------

def check_material_folder(entry: Entry, folder) -> None:
    """Refuse to build into ``LIBRARY_DIR/<slug>/`` when it holds an input of the entry or a file this
    tool did not write: the folder is the tool's, and it never deletes or overwrites a user's file."""
    folder = Path(folder)
    inputs = [p for v in entry.inputs.values() for p in (v if isinstance(v, (list, tuple)) else [v]) if p]
    top = folder.resolve()
    for p in inputs:
        q = Path(p).resolve()
        if q == top or top in q.parents:
            raise BTFValueError(f"{p}: an input of {entry.name!r} lies inside its library folder {folder}, "
                                "which the build writes; move the captures out of the library folder (e.g. "
                                "beside it) and point the catalog there")
    foreign = foreign_files(folder)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise BTFValueError(f"{folder}: holds files this tool did not write ({shown}); move them out of the "
                            "library's material folder, nothing was changed")


@dataclass
class Row:
    """One line of the summary: status is built, assets, skipped, failed or invalid."""
    name: str
    status: str
    seconds: float = 0.0
    note: str = ""


@dataclass
class BuildReport:
    """The core part's outcome: the summary rows and the slugs whose Blender part is due."""
    library_dir: Path
    rows: list
    pending: list  # slugs needing the Blender part
    seconds: float = 0.0

    def row(self, name) -> Row:
        return next(r for r in self.rows if r.name == name)

    def merge_assets(self, results: dict, manifest: dict) -> None:
        """Fold the Blender part's results (slug -> {"status", "seconds", "error"}) into the rows."""
        for slug, res in results.items():
            name = manifest["materials"].get(slug, {}).get("name", slug)
            row = self.row(name)
            row.seconds += float(res.get("seconds", 0.0))
            if res.get("status") != "built":
                row.status, row.note = "failed", f"Blender part: {res.get('error', 'no result')}"

    @property
    def failed(self) -> int:
        return sum(r.status in ("failed", "invalid") for r in self.rows)

    def to_json(self) -> dict:
        return {"library": str(self.library_dir), "seconds": round(self.seconds, 2),
                "rows": [dataclasses.asdict(r) for r in self.rows]}


def record_asset(library_dir, slug: str, *, seconds: float) -> None:
    """Mark the Blender part of ``slug`` as done in the manifest (called by the Blender side)."""
    m = read_manifest(library_dir)
    rec = m["materials"][slug]
    blend = Path(library_dir) / rec["blend"]
    if blend.is_file():  # written by the Blender part: recorded as ours, so a rebuild may replace it
        adopt(blend.parent, "blend", [blend.name])
    rec["asset_key"] = rec.pop("pending_asset_key", rec.get("asset_key"))
    rec["asset_seconds"] = round(seconds, 2)
    write_manifest(library_dir, m)


def summary_table(report: BuildReport) -> str:
    """The table printed at the end: one row per material, then the counts and the time."""
    w = max([8] + [len(r.name) for r in report.rows])
    lines = [f"{'material':<{w}}  {'status':<8}  {'time s':>7}  note", "-" * (w + 30)]
    for r in report.rows:
        lines.append(f"{r.name:<{w}}  {r.status:<8}  {r.seconds:7.1f}  {r.note}")
    n = {s: sum(r.status == s for r in report.rows) for s in ("built", "assets", "skipped", "failed", "invalid")}
    lines.append("-" * (w + 30))
    lines.append(f"built {n['built']}, assets only {n['assets']}, skipped {n['skipped']}, failed {n['failed']}, "
                 f"invalid {n['invalid']}; {report.seconds:.1f} s")
    return "\n".join(lines)
