"""Mutation fuzzing of every file format the tool reads, fed through the command line.

    .venv/bin/python bench/bench_fuzz.py [--mutants 10000] [--seed 0] [--formats dfmf,fmf,...] [--jobs N]
    .venv/bin/python bench/bench_fuzz.py --only native:123     # rerun one mutant, print what happened

For each format a small valid file is made, then ``--mutants`` seeded mutants of it (mutant ``i`` of a
format depends only on the seed, the format and ``i``, so any one is reproduced by ``--only``):
truncations, bit flips, byte insertions and deletions, size fields set to extremes, and for the text
formats structure-aware edits (values of another type, huge and tiny numbers, NaN, deep nesting, a
list where an object was, missing keys, long and odd strings).

Commands, one per format, each reading its file fully:

==========  =====================================================================================
dfmf, fmf   ``btf info --json FILE`` (its output must be strict JSON), then ``btf decode FILE``
native      the same, on a ``.btfn`` file
scanset     ``btf extrapolate --btf SAMPLE --scans MUTANT_DIR -R 0 -o OUT`` (the mutant is scanset.json)
textureset  :func:`btf_core.fit.textureset.read_texture_set`: no command of ``btf`` reads a texture set
            (the Blender add-on does), so the reader is called as ``main`` would call it
catalog     ``btf library build CAT -o LIB --blender /nonexistent``: the catalog is read, validated and
            planned, then the build stops at the Blender check, before any heavy work
==========  =====================================================================================

Each command runs in this process (``btf_core.cli.main(argv)``, stdout and stderr captured): a
subprocess per mutant would spend half a second on imports alone. Outcomes:

* refused: exit 2 with one line on stderr (for the catalog also exit 1, the documented status of a
  catalog whose entries are all reported invalid by name in the summary table);
* accepted: exit 0 (catalog: a buildable catalog stopped at the Blender check);
* other: any other exit status, more than one line on stderr (warnings included), or ``info --json``
  output that is not strict JSON;
* traceback: an exception other than SystemExit escaped ``main``;
* hang: the per-mutant time limit passed (SIGALRM; or the elapsed time, when C code held on);
* over-alloc: tracemalloc's peak above 2 x the mutant's size + ``--base`` (32 MiB; the valid files'
  own runs peak at a few MiB, printed beside the table).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
import tracemalloc
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMATS = ("dfmf", "fmf", "native", "scanset", "textureset", "catalog")
OUTCOMES = ("refused", "accepted", "other", "traceback", "hang", "over-alloc")
BASE_BYTES = 32 << 20


# ---- valid files ---------------------------------------------------------------------------------

def random_btf(width=6, height=5, ks=(4, 3, 2), level=0, layout="dfmf", seed=0, colour_model=11, ppmm=10.24,
               **kwargs):
    """A small BTF with random half-float factors (as tests/conftest.py makes them)."""
    from btf_core import CompressedBTF, Factor
    from btf_core.sampling import small_sampling
    rng = np.random.default_rng(seed)
    s = small_sampling(level)
    rows = s.count ** 2
    if layout == "fmf":
        ks, colour_model, rows = ks[:1], 0, rows * 3
    factors = [Factor((0.1 * rng.standard_normal((rows, k))).astype(np.float16),
                      (0.1 * rng.standard_normal((width * height, k))).astype(np.float16),
                      np.sort(rng.random(k))[::-1].astype(np.float16)) for k in ks]
    return CompressedBTF(layout, factors, width, height, s, s, colour_model=colour_model, ppmm=ppmm, **kwargs)


@dataclass
class Target:
    """One format under test: its valid file, where a mutant goes, and how the tool reads it."""
    name: str
    data: bytes
    path: Path  # the mutant is written here
    kind: str  # "bonn", "native", "json" or "toml": which mutations apply
    run: object  # run(limit) -> list of Result, one per command, stopping at the first not accepted
    size_fields: list = field(default_factory=list)  # byte offsets of uint32 size fields (Bonn)


def _bonn_size_fields(data: bytes) -> list:
    """Offsets of the uint32 size fields of a Bonn file we wrote (meta version 4)."""
    import struct
    offs = [10, 14]  # meta size, meta version
    pos = 10 + struct.unpack_from("<I", data, 10)[0]
    nv = struct.unpack_from("<I", data, pos)[0]
    nl = struct.unpack_from("<I", data, pos + 12)[0]
    offs += [pos, pos + 12]  # views, lights of view 0
    pos += 4 + nv * (12 + 8 * nl)
    offs += [pos, pos + 4, pos + 8]  # width, height, rotations
    body = pos + 12
    return offs + list(range(body, min(body + 120, len(data) - 4), 4))  # k, colour model, matrix sizes...


def _btf_commands(path: Path, out: Path):
    def run(limit):
        results = [run_cli(["info", "--json", str(path)], limit, strict_json=True)]
        if results[-1].outcome == "accepted":
            results.append(run_cli(["decode", str(path), "--light", "40,30", "--view", "10,0",
                                    "-o", str(out / "decoded.exr")], limit))
        return results
    return run


def build_targets(work: Path, formats=FORMATS) -> dict:
    """The valid file of each format in ``work``, and how to run a mutant of it."""
    from btf_core.io_bonn import write_btf
    from btf_core.io_native import write_native
    from btf_core.model import BonnHeader
    work.mkdir(parents=True, exist_ok=True)
    out = work / "out"
    out.mkdir(exist_ok=True)
    t = {}
    if "dfmf" in formats:
        p = work / "valid.btf"
        write_btf(random_btf(), p)
        data = p.read_bytes()
        t["dfmf"] = Target("dfmf", data, work / "m_dfmf.btf", "bonn", _btf_commands(work / "m_dfmf.btf", out),
                           _bonn_size_fields(data))
    if "fmf" in formats:
        p = work / "valid_fmf.btf"
        write_btf(random_btf(layout="fmf", ks=(3,), dynamic_range=1,
                             header=BonnHeader(signature="!FMF12FCER", height_map=np.ones((2, 2), np.float16))), p)
        data = p.read_bytes()
        t["fmf"] = Target("fmf", data, work / "m_fmf.btf", "bonn", _btf_commands(work / "m_fmf.btf", out),
                          _bonn_size_fields(data))
    if "native" in formats:
        p = work / "valid.btfn"
        sample = random_btf(width=3, height=2)
        im = np.random.default_rng(1).integers(0, 6, 4 * 3)
        write_native(sample.with_index_map(im, 4, 3), p)  # the extrapolated form: sample + index map
        t["native"] = Target("native", p.read_bytes(), work / "m.btfn", "native",
                             _btf_commands(work / "m.btfn", out))
    if "scanset" in formats:
        t["scanset"] = _scanset_target(work, out)
    if "textureset" in formats:
        t["textureset"] = _textureset_target(work)
    if "catalog" in formats:
        t["catalog"] = _catalog_target(work)
    for target in t.values():
        target.path.write_bytes(target.data)
    return t


def _sample_for_scans(work: Path) -> Path:
    from btf_core.io_bonn import write_btf
    p = work / "sample.btf"
    if not p.exists():
        # RGB with positive values: the extrapolation takes L* of the decoded images
        btf = random_btf(width=6, height=6, ks=(2, 2, 2), level=1, colour_model=0, ppmm=10.0)
        from btf_core import CompressedBTF, Factor
        f = [Factor(np.abs(x.U) + np.float16(0.05), np.abs(x.SxV) + np.float16(0.05), x.S) for x in btf.factors]
        write_btf(CompressedBTF("dfmf", f, 6, 6, btf.lights, btf.views, colour_model=0, ppmm=10.0), p)
    return p


def _scanset_target(work: Path, out: Path) -> Target:
    from btf_core.prepare.pipeline import FORMAT, IMAGE_NAMES, VERSION, ScanSet, write_scanset
    sample = _sample_for_scans(work)
    rng = np.random.default_rng(2)
    images = [(0.2 + 0.6 * rng.random((10, 12, 3))).astype(np.float32) for _ in range(4)]
    az = [90.0, 0.0, -90.0, 180.0]
    record = {  # the fields btf prepare writes, with plausible values
        "format": FORMAT, "version": VERSION, "pitch_mm": 0.1, "size_texels": [12, 10], "files": list(IMAGE_NAMES),
        "sources": ["scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif"], "source_dpi": 300.0,
        "frame": "scan 0's image frame: x right, y up; azimuths counter-clockwise from +x, degrees",
        "lamp": {"azimuth_deg_in_scan_0": 90.0, "angle_deg": 30.0}, "lamp_azimuths_deg": az,
        "registration": [{"method": "reference"}] + [
            {"method": "gradient", "rotation_k": k, "mirror": False, "matrix": [[0.0, 1.0, 3.5], [-1.0, 0.0, 120.25]],
             "residual_px": 0.21, "correlation": 0.93} for k in (1, 2, 3)],
        "crop_px": {"x0": 4, "y0": 8, "width": 140, "height": 118, "mode": "material"},
        "colour": {"method": "given", "offset": [0.0] * 3, "gain": [1.0] * 3, "gamma": [1.0] * 3},
        "quality": {"photometric_consistency": {"median": 0.02, "p95": 0.05}, "worst_residual_px": 0.3,
                    "source_px_per_texel": 1.18, "worst_residual_texels": 0.25, "worst_correlation": 0.9,
                    "nonrigid": None, "flow_spacing_mm": None},
    }
    folder = work / "scanset"
    write_scanset(ScanSet(images, az, 30.0, 0.1, record), folder)
    data = (folder / "scanset.json").read_bytes()

    def run(limit):
        return [run_cli(["extrapolate", "--btf", str(sample), "--scans", str(folder), "-R", "0",
                         "-o", str(out / "full.btfn")], limit)]
    return Target("scanset", data, folder / "scanset.json", "json", run)


def _textureset_target(work: Path) -> Target:
    from btf_core.fit.textureset import FORMAT, VERSION, map_files
    from btf_core.imageio import write_image
    folder = work / "textures"
    folder.mkdir(exist_ok=True)
    files = map_files("m", fmt="png", sheen=True)
    rng = np.random.default_rng(3)
    for key, fname in files.items():
        shape = (5, 6, 3) if key in ("basecolor", "normal") else (5, 6)
        write_image(folder / fname, rng.random(shape), dtype="float" if key == "height" else "uint16")
    record = {"format": FORMAT, "version": VERSION, "name": "m", "width": 6, "height": 5,
              "texel_mm": [0.1, 0.1], "size_mm": [0.6, 0.5], "maps": files,
              "colour_space": {k: "sRGB" if k == "basecolor" else "Non-Color" for k in files},
              "normal_convention": "OpenGL", "height_unit": "mm",
              "constants": {"ior": 1.5, "sheen_roughness": 0.5, "sheen_tint": [1, 1, 1]},
              "source": {"file": "full.btf", "size_bytes": 1234, "sha256": "0" * 64},
              "fit": {"texels_fitted": 30, "holdout": {"rmse": 0.01, "log_rmse": 0.1, "values": 120}}}
    path = folder / "m_textureset.json"
    path.write_text(json.dumps(record, indent=1))

    def run(limit):
        return [run_cli(None, limit, call=lambda: _read_textureset_main(path))]
    return Target("textureset", path.read_bytes(), path, "json", run)


def _read_textureset_main(path) -> int:
    """What ``btf_core.cli.main`` does with a command's errors, around the texture-set reader."""
    from btf_core.errors import BTFError
    from btf_core.fit.textureset import read_texture_set
    try:
        ts = read_texture_set(path)
    except BTFError as e:
        print(f"btf: error: {e}", file=sys.stderr)
        return 2
    print(f"{path}: {ts.base_color.shape[1]} x {ts.base_color.shape[0]} texels")
    return 0


CATALOG = """\
# a small library: the three input forms
[defaults]
author = "Fuzz Lab"
licence = "CC-BY-4.0"
[defaults.extrapolate]
R = 0

[[material]]
name = "Brown leather"
category = "Leather/Natural"
tags = ["leather", "brown"]
description = "Full-grain, measured"
btf = "sample.btf"
scanset = "scanset"
[material.extrapolate]
ws = 1.0
wc = 10.0
seed = 3
[material.fit]
pairs = 64
format = "png"

[[material]]
name = "Raw scans"
btf = "sample.btf"
scans = ["raw/a.tif", "raw/b.tif", "raw/c.tif", "raw/d.tif"]
colorchecker = "raw/cc.tif"
[material.prepare]
dpi = 300.0
lamp_angle = 30.0
crop = "material"

[[material]]
name = "Extrapolated wool"
category = "Cloth"
extrapolated = "wool.btfn"
[material.fit]
sheen = "auto"
iterations = 10
"""


def _catalog_target(work: Path) -> Target:
    from btf_core.io_native import write_native
    from btf_core.imageio import write_image
    _sample_for_scans(work)
    if not (work / "scanset").is_dir():
        _scanset_target(work, work / "out")
    raw = work / "raw"
    raw.mkdir(exist_ok=True)
    for n in ("a", "b", "c", "d", "cc"):
        write_image(raw / f"{n}.tif", np.full((4, 4, 3), 0.5), dtype="uint16", attributes={"XResolution": 300.0,
                                                                                              "ResolutionUnit": "in"})
    write_native(random_btf(width=3, height=3), work / "wool.btfn")
    path = work / "CATALOG.toml"
    path.write_text(CATALOG)
    lib = work / "library"

    def run(limit):
        shutil.rmtree(lib, ignore_errors=True)  # each mutant starts from an empty library
        return [run_cli(["library", "build", str(path), "-o", str(lib), "--blender", str(work / "no-blender")],
                        limit, catalog=True)]
    return Target("catalog", path.read_bytes(), path, "toml", run)


# ---- running one command -------------------------------------------------------------------------

@contextlib.contextmanager
def quick_parser():
    """Make ``main``'s argparse set-up cheap: it runs on every command, and per argument it looks up
    message catalogs on disk (gettext) and the terminal's size. Output is the same (English, no
    terminal); the environment is restored afterwards."""
    keys = ("LANGUAGE", "COLUMNS", "LINES")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update(LANGUAGE="C", COLUMNS="100", LINES="40")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Hang(BaseException):
    """Raised by SIGALRM: a BaseException, so that no ``except Exception`` of the tool swallows it."""


def _alarm(signum, frame):
    raise Hang()


@dataclass
class Result:
    outcome: str
    detail: str = ""
    seconds: float = 0.0
    peak: int = 0  # bytes above what was allocated before the command


def _warning_to_stderr(message, category, filename, lineno, file=None, line=None):
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _not_json(token):
    raise ValueError(f"{token} is not JSON")


def run_cli(argv, limit: float, *, call=None, strict_json=False, catalog=False) -> Result:
    """Run ``btf_core.cli.main(argv)`` (or ``call()``) with output captured, a time limit and tracemalloc."""
    from btf_core.cli import main
    out, err = io.StringIO(), io.StringIO()
    base = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, limit)
    rc, exc = None, None
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("always")  # a warning is output too: every one is counted
            warnings.showwarning = _warning_to_stderr  # also under pytest, which records them otherwise
            rc = call() if call is not None else main(argv)
    except Hang:
        exc = "hang"
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException as e:  # what the bench exists to find
        tb = traceback.extract_tb(e.__traceback__)
        where = next((f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(tb)
                      if "btf_core" in f.filename), f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?")
        exc = f"{type(e).__name__} at {where}: {str(e).splitlines()[0][:200] if str(e) else ''}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    from btf_core.util import PROGRESS_LINE
    progress = re.compile(PROGRESS_LINE)  # a piped run's progress lines are not messages
    lines = [line for line in err.getvalue().splitlines() if line.strip() and not progress.match(line)]
    if exc == "hang" or dt > limit:
        return Result("hang", f"over {limit:g} s ({dt:.1f} s)", dt, peak)
    if exc is not None:
        return Result("traceback", exc, dt, peak)
    first = lines[0][:300] if lines else ""
    if catalog and rc == 2 and len(lines) == 1 and "no such program" in first:
        return Result("accepted", "stopped at the Blender check", dt, peak)
    entries_refused = catalog and rc == 1 and all(line.startswith(("skipped:", "failed:")) for line in lines)
    if rc == 2 and len(lines) == 1 or entries_refused:
        return Result("refused", first or out.getvalue().strip().splitlines()[-1][:300], dt, peak)
    if rc == 0 and (not lines or len(lines) == 1 and ": warning: " in first):  # no output, or one clear line
        if strict_json:
            try:
                json.loads(out.getvalue(), parse_constant=_not_json)
            except ValueError as e:
                return Result("other", f"stdout is not strict JSON ({e})", dt, peak)
        return Result("accepted", "", dt, peak)
    return Result("other", f"exit {rc}, {len(lines)} lines on stderr: " + " | ".join(lines[:6])[:600], dt, peak)


# ---- mutations -----------------------------------------------------------------------------------

HUGE_INT = "9" * 5000  # beyond Python's 4300-digit limit for int(str)
_DEEP = "\x00deep{}\x00"
_BIG = "\x00bigint\x00"


def _binary(data: bytes, rng, size_fields=()) -> tuple[bytes, str]:
    n = len(data)
    kinds = ["truncate", "flip", "insert", "delete", "overwrite"] + (["size"] * 3 if size_fields else [])
    kind = kinds[rng.integers(len(kinds))]
    if kind == "truncate":
        cut = int(rng.integers(0, n))
        return data[:cut], f"truncated to {cut} bytes"
    if kind == "flip":
        b = bytearray(data)
        pos = rng.integers(0, n, int(rng.integers(1, 4)))
        for p in pos:
            b[p] ^= 1 << int(rng.integers(0, 8))
        return bytes(b), f"bits flipped at {sorted(int(p) for p in pos)}"
    if kind == "insert":
        pos, k = int(rng.integers(0, n + 1)), int(rng.choice([1, 2, 4, 8, 64, 4096]))
        extra = rng.integers(0, 256, k, dtype=np.uint8).tobytes()
        return data[:pos] + extra + data[pos:], f"{k} bytes inserted at {pos}"
    if kind == "delete":
        pos, k = int(rng.integers(0, n)), int(rng.choice([1, 2, 4, 8, 64]))
        return data[:pos] + data[pos + k:], f"{k} bytes deleted at {pos}"
    if kind == "overwrite":
        pos, k = int(rng.integers(0, n)), int(rng.choice([1, 4, 8, 16]))
        b = bytearray(data)
        b[pos:pos + k] = rng.integers(0, 256, len(b[pos:pos + k]), dtype=np.uint8).tobytes()
        return bytes(b), f"{k} random bytes at {pos}"
    off = int(rng.choice(size_fields))
    value = int(rng.choice([0, 1, 2, 3, 0xFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF,
                            int.from_bytes(data[off:off + 4], "little") + 1,
                            max(int.from_bytes(data[off:off + 4], "little") - 1, 0)]))
    b = bytearray(data)
    b[off:off + 4] = value.to_bytes(4, "little")
    return bytes(b), f"uint32 at {off} = {value}"


def _nodes(obj, path=()):
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _nodes(v, path + (i,))


def _replace(obj, path, value):
    if not path:
        return value
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    parent[path[-1]] = value
    return obj


def _odd_values(toml: bool):
    import datetime
    vals = [True, False, 0, -1, 1, 7, 2 ** 31, 2 ** 32 + 1, 2 ** 63 - 1, -2 ** 63, 10 ** 30, 0.0, -0.0, 1.5, -2.5,
            1e308, -1e308, 5e-324, 1e-300, float("nan"), float("inf"), float("-inf"), "", "x", "A" * 100_000,
            "../../outside", "/etc/passwd", "a\x00b", "\u00e9\u4e2d\U0001f600", "scan_0.exr", "NaN", "1e999", [], {},
            [1, 2, 3], {"a": 1}, _BIG]
    if toml:
        vals += [datetime.date(1979, 5, 27), datetime.datetime(1979, 5, 27, 7, 32), datetime.time(7, 32)]
    else:
        vals += [None]
    return vals


def _structured(obj, rng, toml: bool) -> tuple[object, str]:
    """Edit one node of a parsed JSON or TOML document."""
    import copy
    obj = copy.deepcopy(obj)
    nodes = list(_nodes(obj))
    path, node = nodes[int(rng.integers(len(nodes)))]
    ops = ["value", "value", "number", "deep", "swap-kind", "delete", "grow"]
    op = ops[rng.integers(len(ops))]
    where = "/".join(map(str, path)) or "(root)"
    if op == "value":
        vals = _odd_values(toml)
        v = vals[int(rng.integers(len(vals)))]
        return _replace(obj, path, v), f"{where} = {_short(v)}"
    if op == "number":
        v = [0, -1, 1, 2 ** 31 - 1, 2 ** 32, 2 ** 64, -2 ** 64, 10 ** 4000, _BIG, 1e308, 1e-320, float("nan"),
             float("inf"), -float("inf")][int(rng.integers(14))]
        if isinstance(node, (int, float)) and not isinstance(node, bool) and rng.random() < 0.3:
            v = node * float(rng.choice([-1, 0.5, 2, 1e6, 1e-6, 1 + 1e-9]))
        return _replace(obj, path, v), f"{where} = {_short(v)}"
    if op == "deep":
        depth = int(rng.choice([50, 1000, 100_000]))
        return _replace(obj, path, _DEEP.format(depth)), f"{where} nested {depth} deep"
    if op == "swap-kind":  # a list where an object was, and the other way round
        if isinstance(node, dict):
            v = list(node.values()) if rng.random() < 0.5 else [node]
        elif isinstance(node, list):
            v = {str(i): x for i, x in enumerate(node)}
        else:
            v = [node]
        return _replace(obj, path, v), f"{where} as a {type(v).__name__}"
    if op == "delete":
        if not path:
            return ({} if isinstance(obj, dict) else []), "emptied"
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        del parent[path[-1]]
        return obj, f"{where} deleted"
    # grow: a list repeated, an object with many extra keys, a string made long
    if isinstance(node, list) and node:
        n = int(rng.choice([2, 10, 100]))  # longer is linear work, not a hang
        return _replace(obj, path, node * n), f"{where} repeated {n} times"
    if isinstance(node, dict):
        return _replace(obj, path, {**node, **{f"extra{i}": i for i in range(1000)}}), f"{where} + 1000 keys"
    if isinstance(node, str):
        return _replace(obj, path, node * 1000), f"{where} repeated 1000 times"
    return _replace(obj, path, [node] * 1000), f"{where} as a list of 1000"


def _short(v) -> str:
    r = repr(v)
    return r if len(r) < 60 else r[:50] + f"... ({len(r)} chars)"


def _fill_sentinels(text: str) -> str:
    import re
    text = text.replace(json.dumps(_BIG), HUGE_INT).replace(_toml_str(_BIG), HUGE_INT)
    return re.sub(r'"\\u0000deep(\d+)\\u0000"', lambda m: "[" * int(m.group(1)) + "]" * int(m.group(1)), text)


def _json_text(obj) -> bytes:
    return _fill_sentinels(json.dumps(obj, indent=1)).encode("utf-8")


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        o = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    import datetime
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_str(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return _toml_str(repr(v))


def _toml_text(obj) -> bytes:
    """A TOML document of ``obj``: every top-level key as ``key = inline value`` (tables and arrays of
    tables inline), which TOML allows for any document; a non-table root becomes ``value = ...``."""
    if not isinstance(obj, dict):
        obj = {"value": obj}
    text = "\n".join(f"{_toml_str(str(k))} = {_toml_value(v)}" for k, v in obj.items()) + "\n"
    return _fill_sentinels(text).encode("utf-8", "surrogatepass")


def _native_parts(data: bytes):
    import struct
    (hlen,) = struct.unpack("<Q", data[8:16])
    return json.loads(data[16:16 + hlen]), data[16 + hlen:], 16 + hlen


def _native_pack(meta, body: bytes, old_start: int) -> bytes:
    """Header ``meta`` before the arrays ``body``, every offset moved by the change of the header's length,
    so that an edit of one field leaves the rest of the file consistent."""
    import re
    import struct
    text = _json_text(meta)
    L = -(-(16 + len(text) + 256) // 64) * 64 - 16  # room for the offsets' extra digits
    delta = 16 + L - old_start
    moved = re.sub(rb'("offset": )(-?\d{1,30})\b', lambda m: m.group(1) + str(int(m.group(2)) + delta).encode(), text)
    if len(moved) <= L:
        text = moved
    return b"BTFNATV1" + struct.pack("<Q", L) + text.ljust(L, b" ") + body


def mutate(target: Target, i: int, seed: int) -> tuple[bytes, str]:
    """Mutant ``i`` of ``target``: the same bytes for the same (seed, format, i) on every run."""
    rng = np.random.default_rng([seed, FORMATS.index(target.name), i])
    data = target.data
    if target.kind == "bonn":
        return _binary(data, rng, target.size_fields)
    if target.kind == "native":
        r = rng.random()
        if r < 0.45:
            meta, body, start = _native_parts(data)
            meta, what = _structured(meta, rng, toml=False)
            return _native_pack(meta, body, start), "header: " + what
        if r < 0.55:
            v = [0, 1, 15, 16, 2 ** 31, 2 ** 63, 2 ** 64 - 1, len(data), len(data) - 15][int(rng.integers(9))]
            return data[:8] + v.to_bytes(8, "little") + data[16:], f"header length = {v}"
        return _binary(data, rng)
    if rng.random() < 0.55:
        if target.kind == "json":
            obj = json.loads(data)
            obj, what = _structured(obj, rng, toml=False)
            return _json_text(obj), what
        import tomllib
        obj = tomllib.loads(data.decode())
        obj, what = _structured(obj, rng, toml=True)
        return _toml_text(obj), what
    return _binary(data, rng)


# ---- the bench -----------------------------------------------------------------------------------

def run_mutant(target: Target, i: int, seed: int, limit: float, base: int, keep: Path | None = None):
    """(outcome, detail, seconds, what) of mutant ``i``."""
    mutant, what = mutate(target, i, seed)
    target.path.write_bytes(mutant)
    try:
        results = target.run(limit)
    finally:
        target.path.write_bytes(target.data)
    res = results[-1]
    for r in results:
        if r.outcome in ("traceback", "hang"):
            res = r
    peak = max(r.peak for r in results)
    if res.outcome not in ("traceback", "hang") and peak > 2 * len(mutant) + base:
        res = Result("over-alloc", f"peak {peak / 2**20:.1f} MiB for a file of {len(mutant)} bytes", res.seconds, peak)
    if keep is not None and res.outcome in ("traceback", "hang", "over-alloc", "other"):
        keep.mkdir(parents=True, exist_ok=True)
        (keep / f"{target.name}_{i}{target.path.suffix}").write_bytes(mutant)
    return res.outcome, res.detail, sum(r.seconds for r in results), what


def _scratch() -> str | None:
    # Every accepted mutant writes outputs, and the tool fsyncs each one: on a RAM disk that costs nothing.
    return "/dev/shm" if os.access("/dev/shm", os.W_OK) else None


def _worker(args):
    fmt, start, stop, seed, limit, base, keep = args
    with tempfile.TemporaryDirectory(prefix=f"fuzz_{fmt}_", dir=_scratch()) as d:
        target = build_targets(Path(d), (fmt,))[fmt]
        warm = target.run(limit * 10)  # imports and caches are allocated here, outside the measurement
        valid = target.run(limit)
        if warm[-1].outcome != "accepted" or valid[-1].outcome != "accepted":
            raise RuntimeError(f"{fmt}: the valid file is not accepted: {valid[-1]}")
        valid_peak = max(r.peak for r in valid)
        rows = [run_mutant(target, i, seed, limit, base, keep) for i in range(start, stop)]
    return fmt, valid_peak, len(target.data), rows


def fuzz(formats=FORMATS, mutants=10_000, seed=0, limit=5.0, base=BASE_BYTES, jobs=1, keep=None, log=None):
    """Run the bench; returns {format: {"counts", "examples", "valid_peak", "size", "seconds"}}."""
    with quick_parser():
        tracing = tracemalloc.is_tracing()
        tracemalloc.start()
        try:
            return _fuzz(formats, mutants, seed, limit, base, jobs, keep, log)
        finally:
            if not tracing:
                tracemalloc.stop()


def _fuzz(formats, mutants, seed, limit, base, jobs, keep, log):
    chunk = max(1, min(500, -(-mutants // max(1, jobs * 2))))
    tasks = [(f, s, min(s + chunk, mutants), seed, limit, base, keep)
             for f in formats for s in range(0, mutants, chunk)]
    stats = {f: {"counts": dict.fromkeys(OUTCOMES, 0), "examples": {}, "valid_peak": 0, "size": 0, "seconds": 0.0}
             for f in formats}

    def collect(res):
        fmt, valid_peak, size, rows = res
        st = stats[fmt]
        st["valid_peak"], st["size"] = max(st["valid_peak"], valid_peak), size
        for outcome, detail, secs, what in rows:
            st["counts"][outcome] += 1
            st["seconds"] += secs
            ex = st["examples"].setdefault(outcome, {})
            key = detail.split(":")[0] if outcome == "traceback" else detail[:80]
            if key not in ex and len(ex) < 12:
                ex[key] = (what, detail)
        if log:
            done = sum(stats[fmt]["counts"].values())
            log(f"{fmt}: {done}/{mutants}")

    if jobs > 1:
        import importlib
        import multiprocessing as mp
        # imported before the workers fork: all of them run the same code, however long the run
        for m in ("btf_core.cli", "btf_core.prepare.pipeline", "btf_core.extrapolate.engine",
                  "btf_core.fit.textureset", "btf_core.library", "btf_core.cli.library", "btf_core.imageio"):
            importlib.import_module(m)
        with mp.get_context("fork").Pool(jobs, initializer=tracemalloc.start) as pool:
            for res in pool.imap_unordered(_worker, tasks):
                collect(res)
    else:
        for t in tasks:
            collect(_worker(t))
    return stats


def table(stats) -> str:
    cols = ("format", "mutants", *OUTCOMES, "ms/mutant", "valid peak")
    rows = [cols]
    for f, st in stats.items():
        c = st["counts"]
        n = sum(c.values())
        rows.append((f, str(n), *(str(c[o]) for o in OUTCOMES), f"{1000 * st['seconds'] / max(n, 1):.1f}",
                     f"{st['valid_peak'] / 2**20:.1f} MiB"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    return "\n".join("  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths)))
                     for r in rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mutants", type=int, default=10_000, help="mutants per format (default 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--formats", default=",".join(FORMATS), help=f"comma-separated, of {', '.join(FORMATS)}")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds per command before a mutant is a hang")
    p.add_argument("--base", type=float, default=BASE_BYTES / 2**20, help="MiB allowed beyond 2 x the file's size")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    p.add_argument("--keep", default=None, help="write every mutant that is not refused or accepted here")
    p.add_argument("--only", default=None, metavar="FORMAT:I", help="run mutant I of FORMAT and show the outcome")
    a = p.parse_args(argv)
    formats = tuple(a.formats.split(","))
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        p.error(f"unknown format {', '.join(bad)}; expected some of {', '.join(FORMATS)}")
    if a.only:
        fmt, i = a.only.split(":")
        tracemalloc.start()
        with quick_parser(), tempfile.TemporaryDirectory(dir=_scratch()) as d:
            t = build_targets(Path(d), (fmt,))[fmt]
            t.run(a.timeout * 10)
            mutant, what = mutate(t, int(i), a.seed)
            print(f"{fmt} mutant {i}: {what} ({len(mutant)} bytes)")
            if a.keep:
                Path(a.keep).write_bytes(mutant)
            print(run_mutant(t, int(i), a.seed, a.timeout, int(a.base * 2**20)))
        return 0
    t0 = time.perf_counter()
    stats = fuzz(formats, a.mutants, a.seed, a.timeout, int(a.base * 2**20), a.jobs,
                 Path(a.keep) if a.keep else None, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(f"bench_fuzz: {a.mutants} mutants per format, seed {a.seed}, limit {a.timeout:g} s per command, "
          f"over-alloc above 2 x file + {a.base:g} MiB, {a.jobs} jobs, {time.perf_counter() - t0:.0f} s")
    print(table(stats))
    for f, st in stats.items():
        for outcome in ("traceback", "hang", "over-alloc", "other"):
            for key, (what, detail) in st["examples"].get(outcome, {}).items():
                print(f"  {f} {outcome}: {detail[:300]}  [mutant: {what}]")
    bad = sum(st["counts"][o] for st in stats.values() for o in ("traceback", "hang", "over-alloc"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
