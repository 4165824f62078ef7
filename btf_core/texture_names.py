"""Texture-set file names -> Principled BSDF sockets, the way Blender's Node Wrangler matches them.

Pure Python (no bpy), so that the add-on can build a material from any folder of maps that has no
``<name>_textureset.json`` (artist maps, Poly Haven or Substance exports), and so that the matching
is unit-tested without Blender.

The algorithm is Node Wrangler's (``scripts/addons_core/node_wrangler/utils/paths.py``, Blender 4.2
to 5.0), so a folder that Node Wrangler's *Add Principled Setup* (Ctrl+Shift+T) understands maps to
the same sockets here:

1. each file name is split into lower-case components: the extension and all digits removed,
   CamelCase split, ``_ . - #`` treated as separators (``WallTexture_diff_2k.jpg`` ->
   ``wall, texture, diff, k``);
2. while more than one file is left: a component that *every* name starts with (or ends with) is
   removed, as it says nothing about the socket, and names that match no tag at all are dropped;
3. for each socket in the order of :data:`SOCKET_TAGS`, the first file (in the given order) with a
   component among that socket's tags is chosen. Files tagged ``dx`` / ``directx`` are never taken
   for ``Normal``, because Blender expects OpenGL (+Y up) normal maps.

Tags are Node Wrangler's defaults (``NWPrincipledPreferences``), with one addition: ``Sheen Weight``
(tag ``sheen``) for the fitted cloth maps of ``btf fit``. As in Node Wrangler, gloss maps are matched
to ``Roughness`` (the builder inverts them; see :func:`is_gloss_map`) and ``Ambient Occlusion`` is a
map that is loaded but not connected.

Example
-------
>>> m = match_texture_set(["wool_basecolor.png", "wool_normal.png", "wool_roughness.png",
...                        "wool_specular.png", "wool_height.exr", "wool_ao.png"])
>>> m["Base Color"], m["Normal"], m["Specular IOR Level"], m["Displacement"]
('wool_basecolor.png', 'wool_normal.png', 'wool_specular.png', 'wool_height.exr')
>>> m = match_texture_set(["rock_diff_2k.jpg", "rock_nor_dx_2k.exr", "rock_nor_gl_2k.exr", "rock_rough_2k.jpg"])
>>> m["Normal"], m["Roughness"]
('rock_nor_gl_2k.exr', 'rock_rough_2k.jpg')
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import BTFFormatError

__all__ = ["SOCKET_TAGS", "GLOSS_TAGS", "DATA_SOCKETS", "IMAGE_EXTENSIONS", "split_into_components",
           "match_texture_set", "is_gloss_map", "is_directx_normal", "texture_set_from_folder"]

#: Socket (Principled BSDF input, or a node the builder adds) -> naming tags, in Node Wrangler's
#: matching order. The roughness entry holds the gloss tags too, as in Node Wrangler.
SOCKET_TAGS: dict[str, tuple[str, ...]] = {
    "Displacement": ("displacement", "displace", "disp", "dsp", "height", "heightmap"),
    "Base Color": ("diffuse", "diff", "albedo", "base", "col", "color", "basecolor"),
    "Metallic": ("metallic", "metalness", "metal", "mtl"),
    "Specular IOR Level": ("specularity", "specular", "spec", "spc"),
    "Roughness": ("roughness", "rough", "rgh", "gloss", "glossy", "glossiness"),
    "Bump": ("bump", "bmp"),
    "Normal": ("normal", "nor", "nrm", "nrml", "norm"),
    "Transmission Weight": ("transmission", "transparency"),
    "Emission Color": ("emission", "emissive", "emit"),
    "Alpha": ("alpha", "opacity"),
    "Ambient Occlusion": ("ao", "ambient", "occlusion"),
    "Sheen Weight": ("sheen",),  # not in Node Wrangler: the fitted cloth maps of btf fit
}

#: Tags that mark a gloss map (1 - roughness): matched to Roughness and inverted by the builder.
GLOSS_TAGS = frozenset(("gloss", "glossy", "glossiness"))

#: Sockets whose maps hold colours (sRGB); every other map is data (Non-Color), as in Node Wrangler.
COLOUR_SOCKETS = frozenset(("Base Color", "Emission Color"))
DATA_SOCKETS = frozenset(SOCKET_TAGS) - COLOUR_SOCKETS

#: File extensions that Blender's image loader reads (case-insensitive), for folder scans.
IMAGE_EXTENSIONS = frozenset((".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr", ".hdr", ".tga", ".bmp",
                              ".webp", ".dpx", ".cin", ".jp2", ".j2c"))

_SEPARATORS = ("_", ".", "-", "__", "--", "#")


def split_into_components(fname: str) -> list[str]:
    """Lower-case name components of a file name (Node Wrangler's ``split_into_components``).

    >>> split_into_components("WallTexture_diff_2k.jpg")
    ['wall', 'texture', 'diff', 'k']
    >>> split_into_components("WallTexture_diff_2k.002.jpg")  # digits go, the separator stays
    ['wall', 'texture', 'diff', 'k', '']
    """
    stem = os.path.splitext(os.path.basename(str(fname)))[0]
    stem = "".join(ch for ch in stem if not ch.isdigit())
    stem = re.sub(r"([a-z])([A-Z])", r"\g<1> \g<2>", stem)
    for sep in _SEPARATORS:
        stem = stem.replace(sep, " ")
    return [c.lower() for c in stem.split(" ")]


def _strip_common(tags: dict[str, list[str]], end: int) -> bool:
    """Drop the first (end=0) or last (end=-1) component when every name shares it."""
    lists = list(tags.values())
    if not lists or not lists[0]:
        return False
    common = lists[0][end]
    if any(not t or t[end] != common for t in lists):
        return False
    for name, t in tags.items():
        tags[name] = t[1:] if end == 0 else t[:-1]
    return True


def _clean(names: list[str], all_tags: set[str]) -> dict[str, list[str]]:
    tags = {n: split_into_components(n) for n in names}
    while len(tags) > 1:
        changed = _strip_common(tags, 0)
        changed |= _strip_common(tags, -1)
        useless = [n for n, t in tags.items() if not any(c in all_tags for c in t)]
        for n in useless:
            del tags[n]
        changed |= bool(useless)
        if not changed:
            break
    return tags


def is_directx_normal(fname: str) -> bool:
    """True when the name marks a DirectX (-Y) normal map (component ``dx`` or ``directx``)."""
    return bool({"dx", "directx"} & set(split_into_components(fname)))


def is_gloss_map(fname: str) -> bool:
    """True when the name marks a gloss map (to be inverted into roughness)."""
    return bool(GLOSS_TAGS & set(split_into_components(fname))) and not (
        {"roughness", "rough", "rgh"} & set(split_into_components(fname)))


def match_texture_set(filenames, tags: dict | None = None) -> dict[str, str]:
    """Map a texture set's files to Principled sockets.

    Parameters
    ----------
    filenames : iterable of str or path-like
        The maps (bare names or paths; only the file name is matched). Order matters only when two
        files match one socket: the first one wins, as in Node Wrangler.
    tags : dict, optional
        Socket -> iterable of tags, replacing :data:`SOCKET_TAGS` (e.g. a user's Node Wrangler
        preferences); matching order is the dict's order.

    Returns
    -------
    dict
        Socket name -> the entry of ``filenames`` (unchanged, as given) chosen for it; sockets with
        no file are absent. Keys are those of :data:`SOCKET_TAGS` (Principled input names, plus
        ``Displacement``, ``Bump``, ``Normal`` and ``Ambient Occlusion``, which the builder routes
        through their own nodes).
    """
    tags = SOCKET_TAGS if tags is None else {str(k): tuple(v) for k, v in tags.items()}
    entries = list(filenames)
    by_name: dict[str, object] = {}
    for e in entries:
        by_name.setdefault(os.path.basename(os.fspath(e)), e)
    all_tags = {t for ts in tags.values() for t in ts}
    cleaned = _clean(list(by_name), all_tags)
    result: dict[str, str] = {}
    for socket, socket_tags in tags.items():
        st = set(socket_tags)
        for name, comps in cleaned.items():
            if socket == "Normal" and {"dx", "directx"} & set(comps):
                continue
            if st & set(comps):
                result[socket] = by_name[name]
                break
    return result


def texture_set_from_folder(folder) -> dict[str, Path]:
    """Match the image files of ``folder`` (sorted by name; hidden files skipped) to sockets.

    Raises :class:`~btf_core.errors.BTFFormatError` naming the folder when it does not exist or
    holds no image that matches a socket.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BTFFormatError("not a folder; expected a folder of texture maps or a *_textureset.json", folder)
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS)
    found = match_texture_set(files)
    if not found:
        raise BTFFormatError(f"{len(files)} image file(s), none named like a texture map; expected names with "
                             "tags such as _basecolor, _diff, _normal, _nor_gl, _roughness, _height (Node "
                             "Wrangler's)", folder)
    return found
