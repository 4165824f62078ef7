"""Material libraries, core half (btf_core.library): catalog parsing, hashing, plan, catalogs file, build."""
import json
import os
import shutil
import uuid
from pathlib import Path

import pytest

from btf_core import library as L
from btf_core import workflow
from btf_core.errors import BTFFormatError

QUICK_FIT = "[material.fit]\npairs = 96\nholdout = 48\niterations = 4\n"


@pytest.fixture
def inputs(tmp_path):
    """Stand-in input files: parsing and hashing read only their bytes, never the images."""
    cap = tmp_path / "captures" / "brown"
    cap.mkdir(parents=True)
    for n in ("scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif", "colorchecker.tif"):
        (cap / n).write_bytes(n.encode() * 10)
    (cap / "sample.btf").write_bytes(b"sample" * 10)
    ss = tmp_path / "prepared"
    ss.mkdir()
    (ss / "scanset.json").write_text("{}")
    (ss / "scan_0.exr").write_bytes(b"x" * 50)
    (tmp_path / "full.btf").write_bytes(b"full" * 10)
    return tmp_path


def catalog(folder: Path, text: str) -> Path:
    p = folder / "CATALOG.toml"
    p.write_text(text)
    return p


GOOD = """
[defaults]
author = "Studio"
licence = "CC-BY-4.0"
[defaults.extrapolate]
R = 0

[[material]]
name = "Brown leather"
category = "Leather/Natural"
tags = ["leather", "brown"]
btf = "captures/brown/sample.btf"
scans = "captures/brown"
[material.extrapolate]
ws = 2.0

[[material]]
name = "Prepared one"
category = "Leather"
btf = "captures/brown/sample.btf"
scanset = "prepared"
author = "Someone else"

[[material]]
name = "Full"
extrapolated = "full.btf"
description = "already extrapolated"
[material.fit]
pairs = 96
"""


def test_catalog_parses_three_input_forms_with_defaults(inputs):
    cat = L.load_catalog(catalog(inputs, GOOD))
    assert cat.problems == []
    a, b, c = cat.entries
    assert (a.slug, a.kind, b.kind, c.kind) == ("brown-leather", "scans", "scanset", "extrapolated")
    assert [Path(p).name for p in a.inputs["scans"]] == ["scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif"]
    assert Path(a.inputs["colorchecker"]).name == "colorchecker.tif"  # found in the folder
    assert Path(b.inputs["scanset"]) == (inputs / "prepared").resolve()
    assert a.extrapolate == {"ws": 2.0, "R": 0}  # the defaults' table merged key by key
    assert (a.author, b.author, a.licence) == ("Studio", "Someone else", "CC-BY-4.0")
    assert c.fit == {"pairs": 96} and c.description == "already extrapolated"
    assert a.catalog_id == str(uuid.uuid5(L.CATALOG_NAMESPACE, "Leather/Natural"))


BAD_ENTRIES = {
    "missing file": ('btf = "captures/brown/nothing.btf"\nscans = "captures/brown"', "nothing.btf does not exist"),
    "bad R": ('extrapolated = "full.btf"\n[material.fit]\npairs = 4', "pairs = 4"),
    "negative R": ('btf = "captures/brown/sample.btf"\nscanset = "prepared"\n[material.extrapolate]\nR = -1', "R = -1"),
    "string weight": ('btf = "captures/brown/sample.btf"\nscanset = "prepared"\n[material.extrapolate]\nws = "a"',
                      "extrapolate.ws = 'a'"),
    "unknown key": ('extrapolated = "full.btf"\ncolour = "red"', "unknown key colour"),
    "two inputs": ('extrapolated = "full.btf"\nscanset = "prepared"', "expected exactly one of"),
    "bad category": ('extrapolated = "full.btf"\ncategory = "Leather//Natural"', "category"),
    "unknown fit option": ('extrapolated = "full.btf"\n[material.fit]\nspeed = 3', "unknown parameter fit.speed"),
    "three scans": ('btf = "captures/brown/sample.btf"\nscans = ["captures/brown/scan_0.tif", '
                    '"captures/brown/scan_90.tif", "captures/brown/scan_180.tif"]', "expected four"),
}


@pytest.mark.parametrize("name", sorted(BAD_ENTRIES))
def test_bad_entry_is_reported_by_name_and_the_others_stay(inputs, name):
    body, expected = BAD_ENTRIES[name]
    text = GOOD + f'\n[[material]]\nname = "{name}"\n{body}\n'
    cat = L.load_catalog(catalog(inputs, text))
    assert [e.name for e in cat.entries] == ["Brown leather", "Prepared one", "Full"]
    assert len(cat.problems) == 1
    who, msg = cat.problems[0]
    assert who == name and f"material {name!r}" in msg and expected in msg
    assert str(inputs / "CATALOG.toml") in msg


def test_duplicate_folder_names_are_reported(inputs):
    cat = L.load_catalog(catalog(inputs, GOOD + '\n[[material]]\nname = "brown  LEATHER"\nextrapolated = "full.btf"\n'))
    assert [e.name for e in cat.entries] == ["Brown leather", "Prepared one", "Full"]
    assert cat.problems[0][0] == "brown  LEATHER" and "'brown-leather' is already used" in cat.problems[0][1]


@pytest.mark.parametrize("text, expected", [("[[material]\nname=", "not a TOML catalog"),
                                            ("[defaults]\nauthor = 'x'\n", "no [[material]] entries"),
                                            ("[materials]\nname = 'x'\n", "unknown table materials")])
def test_unusable_catalog_file_raises_naming_it(inputs, text, expected):
    p = catalog(inputs, text)
    with pytest.raises(BTFFormatError) as e:
        L.load_catalog(p)
    assert str(p) in str(e.value) and expected in str(e.value)


def test_file_hash_streams_and_uses_the_cache(tmp_path, monkeypatch):
    import hashlib
    monkeypatch.setattr(L, "HASH_BLOCK", 7)  # many blocks for a small file
    p = tmp_path / "f.bin"
    data = os.urandom(1000)
    p.write_bytes(data)
    cache = {}
    h = L.file_sha256(p, cache)
    assert h == hashlib.sha256(data).hexdigest() and cache[str(p)]["sha256"] == h
    st = p.stat()
    p.write_bytes(bytes(reversed(data)))  # same size; mtime put back: the cache answers
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert L.file_sha256(p, cache) == h
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))  # touched: read again
    assert L.file_sha256(p, cache) == hashlib.sha256(bytes(reversed(data))).hexdigest()


def test_content_hash_follows_contents_and_parameters_not_metadata(inputs):
    p = catalog(inputs, GOOD)
    a = L.load_catalog(p).entries[0]
    h = L.content_hash(a)
    assert L.content_hash(L.load_catalog(p).entries[0]) == h  # deterministic
    (inputs / "captures" / "brown" / "scan_90.tif").write_bytes(b"changed")
    assert L.content_hash(a) != h
    b = L.load_catalog(catalog(inputs, GOOD.replace('tags = ["leather", "brown"]', 'tags = ["other"]'))).entries[0]
    assert L.content_hash(b) == L.content_hash(a)  # tags are not the core part's business ...
    assert L.asset_key(L.content_hash(b), b, False) != L.asset_key(L.content_hash(a), a, False)  # ... the asset's
    assert L.asset_key(h, a, True) != L.asset_key(h, a, False)


def test_content_hash_of_a_scan_set_covers_every_file(inputs):
    e = L.load_catalog(catalog(inputs, GOOD)).entries[1]
    h = L.content_hash(e)
    (inputs / "prepared" / "extra_band.exr").write_bytes(b"1")
    assert L.content_hash(e) != h


def _record(items, manifest):
    """What a build records: the keys of each entry built."""
    for it in items:
        manifest["materials"][it.entry.slug] = {"name": it.entry.name, "hash": it.hash, "asset_key": it.asset_key,
                                                "textureset": f"{it.entry.slug}/t.json",
                                                "blend": f"{it.entry.slug}/{it.entry.slug}.blend",
                                                "asset": it.entry.metadata()}


def test_plan_builds_only_what_changed(inputs):
    p = catalog(inputs, GOOD)
    m = L.read_manifest(inputs / "lib")
    first = L.plan(L.load_catalog(p), m)
    assert [(i.action, i.reason) for i in first] == [("build", "new")] * 3
    _record(first, m)
    L.write_manifest(inputs / "lib", m)
    m = L.read_manifest(inputs / "lib")
    assert [i.action for i in L.plan(L.load_catalog(p), m)] == ["skip"] * 3  # nothing changed: nothing built
    changed = GOOD.replace("ws = 2.0", "ws = 3.0")
    assert [(i.entry.name, i.action) for i in L.plan(L.load_catalog(catalog(inputs, changed)), m)] == \
        [("Brown leather", "build"), ("Prepared one", "skip"), ("Full", "skip")]
    retagged = GOOD.replace('description = "already extrapolated"', 'description = "new words"')
    assert [i.action for i in L.plan(L.load_catalog(catalog(inputs, retagged)), m)] == ["skip", "skip", "assets"]
    assert [i.action for i in L.plan(L.load_catalog(catalog(inputs, GOOD)), m, pack=True)] == ["assets"] * 3


def test_plan_rebuilds_missing_outputs(inputs):
    p = catalog(inputs, GOOD)
    lib = inputs / "lib"
    m = L.read_manifest(lib)
    items = L.plan(L.load_catalog(p), m)
    _record(items, m)
    for it in items:
        (lib / it.entry.slug).mkdir(parents=True)
        (lib / it.entry.slug / "t.json").write_text("{}")
        (lib / it.entry.slug / f"{it.entry.slug}.blend").write_bytes(b"")
    (lib / "full" / "full.blend").unlink()
    (lib / "prepared-one" / "t.json").unlink()
    assert [(i.action, i.reason) for i in L.plan(L.load_catalog(p), m, library_dir=lib)] == \
        [("skip", "unchanged"), ("build", "texture set missing"), ("assets", ".blend missing")]


def test_manifest_errors_name_the_file(tmp_path):
    (tmp_path / L.MANIFEST).write_text("{not json")
    with pytest.raises(BTFFormatError, match="library.json"):
        L.read_manifest(tmp_path)
    (tmp_path / L.MANIFEST).write_text(json.dumps({"version": 99, "materials": {}}))
    with pytest.raises(BTFFormatError, match="version 99"):
        L.read_manifest(tmp_path)


def test_catalogs_file_format_stable_ids_and_kept_lines(tmp_path):
    path = L.write_catalogs(tmp_path, ["Leather/Natural", "Leather/Dyed", "Cloth"])
    lines = [l for l in path.read_text().splitlines() if l and not l.startswith("#")]
    assert lines[0] == "VERSION 1"
    rows = [l.split(":") for l in lines[1:]]
    assert [r[1] for r in rows] == ["Cloth", "Leather", "Leather/Dyed", "Leather/Natural"]  # parents included
    assert all(str(uuid.UUID(r[0])) == r[0] and r[2] == r[1].replace("/", "-") for r in rows)
    ids = L.read_catalogs(path)
    assert ids["Leather/Natural"] == str(uuid.uuid5(L.CATALOG_NAMESPACE, "Leather/Natural"))
    with open(path, "a") as f:  # a catalog made by hand in Blender
        f.write("0b9f0a49-5c55-4a6c-9a8c-0d3a1d1b6f10:Mine/Hand made:Mine-Hand made\n")
    L.write_catalogs(tmp_path / "", ["Leather/Natural"])
    again = L.read_catalogs(path)
    assert again["Leather/Natural"] == ids["Leather/Natural"] and again["Leather"] == ids["Leather"]
    assert again["Mine/Hand made"] == "0b9f0a49-5c55-4a6c-9a8c-0d3a1d1b6f10"
    assert "Cloth" not in again


def test_build_core_part_reports_failures_by_name_and_skips_when_unchanged(capture, tmp_path):
    (tmp_path / "broken.btf").write_bytes(b"not a btf at all")
    text = f"""
[[material]]
name = "Leather A"
category = "Leather/Synthetic"
tags = ["test"]
btf = "{capture / 'sample.btf'}"
scanset = "{capture / 'prepared'}"
[material.extrapolate]
R = 0
{QUICK_FIT}
[[material]]
name = "Broken"
extrapolated = "broken.btf"

[[material]]
name = "Missing"
extrapolated = "gone.btf"
"""
    p = catalog(tmp_path, text)
    lib = tmp_path / "lib"
    r = workflow.library_build(p, lib)
    status = {row.name: (row.status, row.note) for row in r.rows}
    assert status["Leather A"][0] == "built"
    assert status["Broken"][0] == "failed" and "broken.btf" in status["Broken"][1]
    assert status["Missing"][0] == "invalid" and "'Missing'" in status["Missing"][1]
    assert r.pending == ["leather-a"] and r.failed == 2
    m = L.read_manifest(lib)
    assert set(m["materials"]) == {"leather-a"}
    ts_path = lib / m["materials"]["leather-a"]["textureset"]
    ts = json.loads(ts_path.read_text())
    assert ts["name"] == "leather-a"
    # the records name files that exist once the material is published, not its staging folder's
    from btf_core.publish import resolve_recorded
    src = resolve_recorded(ts["source"]["file"], ts_path.parent)
    assert ".staging-" not in ts["source"]["file"] and src.resolve() == (lib / "leather-a" / "leather-a.btf").resolve()
    ext = json.loads((lib / "leather-a" / "leather-a.json").read_text())
    assert ".staging-" not in json.dumps(ext)
    assert resolve_recorded(ext["output"]["file"], lib / "leather-a").resolve() == src.resolve()
    assert L.read_catalogs(lib / L.CATS_FILE)["Leather/Synthetic"] == m["materials"]["leather-a"]["asset"]["catalog_id"]
    table = L.summary_table(r)
    assert "Broken" in table and "built 1, assets only 0, skipped 0, failed 1, invalid 1" in table
    # the Blender part has not run: the next build only redoes that; once recorded, nothing at all
    again = workflow.library_build(p, lib)
    assert again.row("Leather A").status == "assets" and again.pending == ["leather-a"]
    (lib / "leather-a" / "leather-a.blend").write_bytes(b"")  # what the Blender part writes
    L.record_asset(lib, "leather-a", seconds=1.0)
    third = workflow.library_build(p, lib)
    assert third.row("Leather A").status == "skipped" and third.pending == []


def test_cli_needs_a_blender_only_when_there_is_work(tmp_path, monkeypatch, capsys):
    from btf_core.cli import main
    from btf_core.cli.library import blender_command
    monkeypatch.delenv("BTF_BLENDER", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # no blender on PATH
    with pytest.raises(L.BTFValueError, match="no Blender found"):
        blender_command(None, [])
    with pytest.raises(L.BTFValueError, match="no such program"):
        blender_command(str(tmp_path / "blender-4.2"), [])
    (tmp_path / "gone").mkdir()
    p = catalog(tmp_path, '[[material]]\nname = "Missing"\nextrapolated = "gone/x.btf"\n')
    assert main(["library", "build", str(p), "-o", str(tmp_path / "lib")]) == 1  # invalid entry, no Blender needed
    out = capsys.readouterr()
    assert "Missing" in out.out and "invalid 1" in out.out
    fake = tmp_path / "python3"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    cmd = blender_command(str(fake), ["LIB"])
    # the add-on's script, found where this tool is installed (here: the checkout)
    root = str(L.Path(__file__).resolve().parents[1])
    assert cmd[1] == "-c" and repr(root) in cmd[2] and "blender_addon.library_script" in cmd[2] and cmd[3:] == ["LIB"]
    blender = tmp_path / "blender"
    shutil.copy(fake, blender)
    cmd = blender_command(str(blender), ["LIB"])
    assert cmd[:2] == [str(blender), "--background"] and "--python-expr" in cmd and cmd[-2:] == ["--", "LIB"]


def test_catalog_takes_the_tileable_options(inputs):
    text = ('[[material]]\nname = "Tiles"\nbtf = "captures/brown/sample.btf"\nscanset = "prepared"\n'
            '[material.extrapolate]\ntileable = true\ntile_overlap = 1.5\n')
    cat = L.load_catalog(catalog(inputs, text))
    assert cat.problems == [] and cat.entries[0].extrapolate == {"tileable": True, "tile_overlap_mm": 1.5}
    cat = L.load_catalog(catalog(inputs, text.replace("1.5", "-2.0")))
    assert len(cat.problems) == 1 and "tile overlap -2.0 mm" in str(cat.problems[0])
    cat = L.load_catalog(catalog(inputs, text.replace("true", '"yes"')))
    assert len(cat.problems) == 1 and "tileable" in str(cat.problems[0])


def test_catalog_takes_the_texture_set_options(inputs):
    text = ('[[material]]\nname = "Game"\nbtf = "captures/brown/sample.btf"\nscanset = "prepared"\n'
            '[material.fit]\npreset = "gltf"\npower_of_two = true\npairs = 96\n')
    cat = L.load_catalog(catalog(inputs, text))
    assert cat.problems == [] and cat.entries[0].fit == {"preset": "gltf", "power_of_two": True, "pairs": 96}
    cat = L.load_catalog(catalog(inputs, text.replace('pairs = 96', 'format = "exr"')))
    assert len(cat.problems) == 1 and "texture format 'exr' with preset 'gltf'" in str(cat.problems[0])
