"""Reading the tool's JSON documents (the native BTF header, ``scanset.json``, texture-set records)
and TOML catalogs: anything that is not a document of the expected shape ends in one
:class:`~btf_core.errors.BTFFormatError` that names the file, the field, the value and what was expected.

A file may have been cut short, edited by hand or damaged: every value is checked for type and
range before it is used, so that no ``TypeError`` or ``KeyError`` surfaces from deep inside a
step, and no size read from a file is used before it is checked.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import BTFFormatError

#: Bytes of the largest JSON record read whole (a scan set's record with a non-rigid flow is ~1 MB).
MAX_JSON_BYTES = 64 << 20
F32_MAX = float(np.finfo(np.float32).max)
_REQUIRED = object()


def show(v) -> str:
    """A short rendering of a parsed value for a message: a damaged file may hold megabytes in one field."""
    if v is None or isinstance(v, bool):
        return json.dumps(v)
    if isinstance(v, int):
        # str() of a 5,000-digit integer raises (Python's digit limit) and would fill the terminal
        return str(v) if v.bit_length() <= 64 else f"an integer of {v.bit_length()} bits"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return repr(v) if len(v) <= 40 else f"{v[:40]!r}... ({len(v)} characters)"
    if isinstance(v, list):
        if len(v) <= 6 and all(x is None or isinstance(x, (bool, int, float)) for x in v):
            return "[" + ", ".join(show(x) for x in v) + "]"
        return f"a list of {len(v)} item{'' if len(v) == 1 else 's'}"
    if isinstance(v, dict):
        return f"an object of {len(v)} key{'' if len(v) == 1 else 's'}"
    return type(v).__name__


def _reject_constant(name):
    raise ValueError(f"{name} is not a number in JSON")


def parse_json(data: bytes, path, *, field: str | None = None, allow_nan: bool = True,
               what: str = "a JSON document"):
    """Parse ``data`` (UTF-8 JSON); any failure is a BTFFormatError naming ``path`` (and ``field``).

    ``allow_nan``: accept the NaN and Infinity tokens Python writes (standard JSON has none).
    """
    # JSON's parser makes a list object (56 bytes and more) of every two-byte "[]" and recurses once
    # per level: a document of many tiny containers is refused before it is parsed.
    containers = data.count(b"[") + data.count(b"{")
    if containers > 256 + len(data) // 8:
        raise BTFFormatError(f"{containers} arrays and objects in {len(data)} bytes; expected {what}", path, field)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BTFFormatError(f"byte {e.start} is not UTF-8 text; expected {what}", path, field) from None
    try:
        return json.loads(text, parse_constant=None if allow_nan else _reject_constant)
    except RecursionError:
        raise BTFFormatError(f"nested deeper than the parser allows (about a thousand levels); expected {what}",
                             path, field) from None
    except ValueError as e:  # JSONDecodeError, NaN when refused, integers beyond Python's digit limit
        msg = ("a number of more than 4300 digits" if "integer string conversion" in str(e) else
               str(e).splitlines()[0][:200])
        raise BTFFormatError(f"not valid JSON ({msg}); expected {what}", path, field) from None


def read_json(path, *, what: str, max_bytes: int = MAX_JSON_BYTES, allow_nan: bool = True):
    """Read and parse the JSON file ``path`` (at most ``max_bytes``); errors name the file."""
    p = Path(path)
    try:
        with open(p, "rb") as fp:
            size = os.fstat(fp.fileno()).st_size
            if size > max_bytes:
                raise BTFFormatError(f"{size} bytes; expected {what} of at most {max_bytes} bytes", p)
            data = fp.read()  # read(n) would allocate n bytes up front
    except OSError as e:
        raise BTFFormatError(f"cannot read it ({e.strerror or e}); expected {what}", p) from None
    return parse_json(data, p, allow_nan=allow_nan, what=what)


class Fields:
    """Typed, range-checked access to the values of one parsed document; every failure names the file
    and the field (``a.b[2]``)."""

    def __init__(self, path):
        self.path = None if path is None else str(path)

    def fail(self, field, value, expected):
        raise BTFFormatError(f"{show(value)}; expected {expected}", self.path, field)

    def get(self, d, key, field, default=_REQUIRED):
        """``d[key]``; ``d`` must be an object, ``key`` present unless a default is given."""
        if not isinstance(d, dict):
            self.fail(field.rsplit(".", 1)[0] if "." in field else None, d, "an object")
        if key not in d:
            if default is _REQUIRED:
                raise BTFFormatError("missing; expected it in the file", self.path, field)
            return default
        return d[key]

    def dict(self, v, field):
        if not isinstance(v, dict):
            self.fail(field, v, "an object")
        return v

    def int(self, v, field, lo, hi):
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            self.fail(field, v, f"an integer from {lo} to {hi}")
        return v

    def real(self, v, field, lo=-F32_MAX, hi=F32_MAX, what="a finite number"):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        if ok and isinstance(v, int):
            ok = v.bit_length() <= 1024  # float() of larger integers overflows
        if not ok or not (lo <= float(v) <= hi):  # NaN fails both comparisons
            self.fail(field, v, f"{what} from {lo:g} to {hi:g}")
        return float(v)

    def bool(self, v, field):
        if not isinstance(v, bool):
            self.fail(field, v, "true or false")
        return v

    def str(self, v, field, choices=None, max_len=256):
        if not isinstance(v, str) or len(v) > max_len or (choices is not None and v not in choices):
            self.fail(field, v, f"one of {', '.join(map(repr, choices))}" if choices else
                      f"a string of at most {max_len} characters")
        return v

    def list(self, v, field, lo, hi):
        if not isinstance(v, list) or not lo <= len(v) <= hi:
            self.fail(field, v, f"a list of {lo} items" if lo == hi else f"a list of {lo} to {hi} items")
        return v

    def file_name(self, v, field):
        """A plain file name inside the document's folder: a record may only point beside itself."""
        if (not isinstance(v, str) or not v or len(v.encode("utf-8", "surrogatepass")) > 255 or v in (".", "..")
                or any(c in v for c in "/\\\0")):
            self.fail(field, v, "the name of a file beside this one (no folders, at most 255 bytes)")
        return v

    def reals(self, v, field, shape, lo=-F32_MAX, hi=F32_MAX, what="finite numbers") -> np.ndarray:
        """Nested lists of numbers of ``shape`` (the first may be -1: any length) as float64, all in [lo, hi]."""
        flat = []

        def walk(x, dims, where):
            if not dims:
                if not isinstance(x, (int, float)) or isinstance(x, bool) or (
                        isinstance(x, int) and x.bit_length() > 1024):
                    self.fail(f"{field}{where}", x, what)
                flat.append(x)
                return
            if not isinstance(x, list) or (dims[0] >= 0 and len(x) != dims[0]):
                n = "any number of" if dims[0] < 0 else str(dims[0])
                self.fail(f"{field}{where}", x, f"a list of {n} {'lists' if len(dims) > 1 else what}")
            for i, y in enumerate(x):
                walk(y, dims[1:], f"{where}[{i}]")

        walk(v, list(shape), "")
        dims = [len(v) if s < 0 else s for s in shape]
        a = np.array(flat, dtype=np.float64).reshape(dims)
        bad = np.argwhere(~((a >= lo) & (a <= hi)))  # NaN fails both comparisons
        if bad.size:
            where = "".join(f"[{i}]" for i in bad[0])
            self.fail(f"{field}{where}", float(a[tuple(bad[0])]), f"{what} from {lo:g} to {hi:g}")
        return a

    def b64(self, v, field, max_bytes=None) -> bytes:
        import base64
        if not isinstance(v, str):
            self.fail(field, v, "base64 text")
        try:
            out = base64.b64decode(v.encode("ascii"), validate=True)
        except (ValueError, UnicodeEncodeError):
            raise BTFFormatError("invalid base64 text; expected base64 of the field's bytes", self.path,
                                 field) from None
        if max_bytes is not None and len(out) > max_bytes:
            raise BTFFormatError(f"{len(out)} bytes; expected at most {max_bytes}", self.path, field)
        return out

