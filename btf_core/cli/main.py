"""``btf``'s parser and its one-line error handling."""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import BTFError
from . import capture, demo, evaluate, extrapolate, files, fit, library, prepare, render, synth


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="btf", description="Extrapolate and handle SVD-compressed BTFs.")
    p.add_argument("--version", action="version", version=f"btf {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for m in (files, synth, prepare, extrapolate, evaluate, render, library, fit, capture, demo):
        m.add_parsers(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BTFError as e:
        print(f"btf {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"btf {args.command}: interrupted; no output was left half-written", file=sys.stderr)
        return 130
    except OSError as e:  # a file that cannot be read or written: one line, never a traceback
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"btf {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"btf {args.command}: error: out of memory; try a smaller input", file=sys.stderr)
        return 2
