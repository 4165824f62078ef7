"""The Blender half of ``btf library build``: materials as assets in ``.blend`` files of a library folder.

For each material the core part has built (``btf_core.library``: a texture set in
``LIBRARY_DIR/<slug>/textures``), :func:`build_asset` builds the material (:func:`.material.build_material`),
marks it as an asset (catalog id, tags, description, author, licence, copyright), sets a preview
rendered from the cylinder test scene (Cycles, a few samples, ``preview_ensure`` + ``image_pixels_float``,
which works headless and survives saving), and writes ``LIBRARY_DIR/<slug>/<slug>.blend`` holding the
material and its images only, the images referenced relatively (or packed).

One .blend per material, not one library .blend: a rebuild of one material rewrites only its file, a
failure cannot damage the others, and a single material can be copied out of the library. Blender's
asset browser reads every .blend below the library folder with the catalogs file at its top.

The work is done in the current session without touching the user's open file: the material is written
with ``bpy.data.libraries.write`` and removed again, the preview scene is a temporary scene.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

from ._core import core

PREVIEW_PX = 128
PREVIEW_SAMPLES = 2  # per axis: 4 samples per pixel


def _lib():
    return core("library")


def _srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def render_preview(material, textureset, *, size: int = PREVIEW_PX, samples: int = PREVIEW_SAMPLES) -> np.ndarray:
    """The material on the cylinder test scene, ``(size, size, 3)`` linear float32, top row first.

    Rendered in a temporary scene (removed afterwards, with its objects), so the open file keeps its
    own ``BTF cylinder`` scene if it has one.
    """
    from . import scene as scn
    from .material import load_textureset
    w_mm, h_mm = load_textureset(textureset)["size_mm"]
    # framed so that the material fills the thumbnail (the test scene's framing leaves 4/5 backdrop)
    params = core("render").Scene.filling_for(float(w_mm), float(h_mm), size=(int(size), int(size)))
    # create_cylinder_scene replaces objects of these names: keep the user's out of its way
    hidden = {}
    for name in (scn.CYLINDER, scn.CAMERA, scn.LIGHT):
        if name in bpy.data.objects:
            ob = bpy.data.objects[name]
            ob.name = f"{name} (kept)"
            hidden[ob.name] = name
    tmp_scene = bpy.data.scenes.new("BTF asset preview")
    try:
        scn.create_cylinder_scene(params, material, scene=tmp_scene, segments=96, samples=samples)
        with tempfile.TemporaryDirectory() as d:
            img = scn.render(tmp_scene, Path(d) / "preview.exr")
    finally:
        world = tmp_scene.world
        for ob in list(tmp_scene.collection.objects):
            data = ob.data
            bpy.data.objects.remove(ob)
            if data is not None and data.users == 0:
                getattr(bpy.data, {"MESH": "meshes", "CAMERA": "cameras", "LIGHT": "lights"}[data.id_type]).remove(data)
        bpy.data.scenes.remove(tmp_scene)
        if world is not None and world.users == 0:
            bpy.data.worlds.remove(world)
        for new, old in hidden.items():
            bpy.data.objects[new].name = old
    return img


def set_preview(idblock, image: np.ndarray) -> None:
    """Set ``idblock``'s preview from a linear ``(N, N, 3)`` image (top row first)."""
    n = image.shape[0]
    rgba = np.ones((n, n, 4), np.float32)
    rgba[..., :3] = _srgb(image[::-1])  # previews are bottom row first, in display (sRGB) values
    prev = idblock.preview_ensure()
    prev.image_size = (n, n)
    prev.image_pixels_float.foreach_set(rgba.ravel())


def mark_asset(material, meta: dict) -> None:
    """Mark ``material`` as an asset with the catalog id, tags and text fields of ``meta``."""
    material.asset_mark()
    ad = material.asset_data
    if meta.get("catalog_id"):
        ad.catalog_id = meta["catalog_id"]
    ad.description = meta.get("description", "")
    ad.author = meta.get("author", "")
    ad.license = meta.get("licence", "")
    ad.copyright = meta.get("copyright", "")
    for t in list(ad.tags):
        ad.tags.remove(t)
    for t in ["btf", *meta.get("tags", [])]:
        if t not in ad.tags:
            ad.tags.new(t)


def build_asset(library_dir, slug: str, *, pack: bool | None = None, preview_px: int = PREVIEW_PX,
                samples: int = PREVIEW_SAMPLES) -> Path:
    """Write ``LIBRARY_DIR/<slug>/<slug>.blend`` for a material of the manifest; return its path.

    pack : pack the images (default: what the core part recorded for this build).
    """
    from .material import build_material
    lib = Path(library_dir).resolve()
    rec = _lib().read_manifest(lib)["materials"].get(slug)
    if rec is None:
        raise core("errors").BTFValueError(f"{lib / _lib().MANIFEST}: no material {slug!r}; build it first")
    pack = bool(rec.get("pack", False)) if pack is None else bool(pack)
    ts = lib / rec["textureset"]
    blend = lib / rec["blend"]
    meta = rec["asset"]
    before = set(bpy.data.images)
    mat = None
    # a material of the open file with the asset's name would push the asset to "name.001"
    users = bpy.data.materials.get(meta["name"])
    if users is not None:
        users.name = f"{meta['name']} (kept)"
    try:
        # absolute paths here; libraries.write makes them relative to the new file ('RELATIVE_ALL')
        mat = build_material(str(ts), name=meta["name"], pack=pack, relative=False)
        mark_asset(mat, meta)
        set_preview(mat, render_preview(mat, ts, size=preview_px, samples=samples))
        tmp = core("publish").temp_name(blend)  # same folder: same relative paths
        try:
            bpy.data.libraries.write(str(tmp), {mat}, path_remap="NONE" if pack else "RELATIVE_ALL",
                                     fake_user=True, compress=True)
            os.replace(tmp, blend)
        finally:
            if tmp.exists():
                tmp.unlink()
    finally:  # the open file gets nothing of it
        if mat is not None:
            bpy.data.materials.remove(mat)
        if users is not None:
            users.name = meta["name"]
        for im in [im for im in bpy.data.images if im not in before]:
            if im.users == 0:
                bpy.data.images.remove(im)
    return blend


def build_assets(library_dir, slugs=None, *, pack: bool | None = None, preview_px: int = PREVIEW_PX,
                 samples: int = PREVIEW_SAMPLES, progress=None, cancel=None, log=None) -> dict:
    """The Blender part for ``slugs`` (default: every material of the manifest whose asset is due).

    Returns slug -> ``{"status": "built" | "failed", "seconds", "blend" | "error"}``; one failure does
    not stop the others. Each success is recorded in the manifest at once.
    """
    lib = Path(library_dir).resolve()
    manifest = _lib().read_manifest(lib)
    if slugs is None:
        slugs = [s for s, m in manifest["materials"].items() if m.get("pending_asset_key")]
    out = {}
    for i, slug in enumerate(slugs):
        if cancel is not None and cancel():
            raise core("errors").BTFCancelled("library build cancelled")
        if progress is not None:
            progress(i, len(slugs), slug)
        t0 = time.perf_counter()
        try:
            blend = build_asset(lib, slug, pack=pack, preview_px=preview_px, samples=samples)
        except Exception as e:  # reported by name; the next material goes on
            out[slug] = {"status": "failed", "seconds": time.perf_counter() - t0,
                         "error": str(e) if isinstance(e, core("errors").BTFError) else f"{type(e).__name__}: {e}"}
            if log is not None:
                log(f"failed: {slug}: {out[slug]['error']}")
            continue
        dt = time.perf_counter() - t0
        _lib().record_asset(lib, slug, seconds=dt)
        out[slug] = {"status": "built", "seconds": dt, "blend": str(blend)}
    if progress is not None:
        progress(len(slugs), len(slugs), "")
    return out


def register_library(directory, name: str | None = None, *, save: bool = False):
    """Add ``directory`` to Preferences > File Paths > Asset Libraries (or update the entry that already
    points there); ``save`` writes the user preferences. Returns the library entry."""
    directory = str(Path(directory).resolve())
    libs = bpy.context.preferences.filepaths.asset_libraries
    name = name or Path(directory).name
    entry = next((l for l in libs if Path(bpy.path.abspath(l.path)).resolve() == Path(directory)), None)
    if entry is None:
        entry = libs.new(name=name, directory=directory)
    else:
        entry.name = name
    if save:
        bpy.ops.wm.save_userpref()
    return entry


def build_library(catalog, out_dir, *, pack: bool = False, register: bool = False, save_prefs: bool = False,
                  progress=None, cancel=None, log=None):
    """``btf library build`` in this Blender session (the panel's button): the core part, then the
    Blender part, then the optional registration. Returns the core's ``BuildReport`` with the
    Blender part merged in (``btf_core.library.summary_table(report)`` prints it).

    progress : ``progress(done, total, name)``; the core part counts as the first half.
    """
    lib = _lib()
    t0 = time.perf_counter()

    report = core("workflow").library_build(
        catalog, out_dir, pack=pack, cancel=cancel, log=log,
        progress=None if progress is None else (lambda d, t, n: progress(d, 2 * max(t, 1), n)))
    results = build_assets(report.library_dir, report.pending, pack=pack, cancel=cancel, log=log,
                           progress=None if progress is None else
                           (lambda d, t, n: progress(t + d, 2 * max(t, 1), n)))
    report.merge_assets(results, lib.read_manifest(report.library_dir))
    if register:
        register_library(report.library_dir, save=save_prefs)
    report.seconds = time.perf_counter() - t0
    return report
