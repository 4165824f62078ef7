"""Format-agnostic reading and writing: the Bonn formats by signature, ours by magic."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import BTFFormatError, BTFValueError
from .io_bonn import read_btf, write_btf
from .io_native import MAGIC, read_native, write_native
from .model import CompressedBTF

FORMATS = ("dfmf", "fmf", "native")


def read(path, *, mmap: bool = True, check_values: bool = True) -> CompressedBTF:
    """Read any supported BTF file, choosing the reader from the file's first bytes."""
    path = str(path)
    if not os.path.isfile(path):
        raise BTFFormatError("no such file", path)
    with open(path, "rb") as fp:
        head = fp.read(8)
    if head == MAGIC:
        return read_native(path, mmap=mmap, check_values=check_values)
    return read_btf(path, mmap=mmap, check_values=check_values)


def format_for(path, fmt: str | None, btf: CompressedBTF) -> str:
    """The format to write: ``fmt`` if given, else ``native`` for ``.btfn`` and the BTF's layout otherwise."""
    if fmt is None:
        return "native" if Path(path).suffix.lower() == ".btfn" else btf.layout
    if fmt not in FORMATS:
        raise BTFValueError(f"format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt in ("dfmf", "fmf") and fmt != btf.layout:
        raise BTFValueError(f"this BTF is factorised as {btf.layout.upper()}; writing it as {fmt.upper()} "
                            "would need a new factorisation (build it with btf_core.build)")
    return fmt


def write(btf: CompressedBTF, path, *, format: str | None = None, progress=None, **kwargs) -> Path:
    """Write ``btf`` to ``path`` as ``format`` ('dfmf', 'fmf' or 'native'; see :func:`format_for`)."""
    fmt = format_for(path, format, btf)
    if fmt == "native":
        return write_native(btf, path, progress=progress, **kwargs)
    return write_btf(btf, path, progress=progress, **kwargs)
