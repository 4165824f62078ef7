"""``btf``'s parser and its one-line error handling."""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import BTFError
from ..util import set_verbosity
from . import capture, demo, evaluate, extrapolate, files, fit, library, prepare, render, synth


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="btf", description="Extrapolate and handle SVD-compressed BTFs.")
    p.add_argument("--version", action="version", version=f"btf {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for m in (files, synth, prepare, extrapolate, evaluate, render, library, fit, capture, demo):
        m.add_parsers(sub)
    _add_verbosity(p, top=True)
    return p


def _add_verbosity(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """``-q`` / ``-v`` on ``btf`` and on every command, so that either place works (``btf -q fit ...``,
    ``btf fit ... -q``); below the top the defaults are suppressed so a command's parser does not reset
    what was given before it."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for a in subs:
        for child in dict.fromkeys(a.choices.values()):  # aliases name the same parser
            _add_verbosity(child)
    if subs and not top:
        return
    g = parser.add_mutually_exclusive_group()
    default = {} if top else {"default": argparse.SUPPRESS}
    g.add_argument("-q", "--quiet", action="store_true", **default,
                   help="no progress and no step messages: results, warnings and errors only")
    g.add_argument("-v", "--verbose", action="store_true", **default,
                   help="every step's messages, and progress lines every tenth when not on a terminal")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.quiet and args.verbose:
        build_parser().error("-q and -v: give one")
    set_verbosity(0 if args.quiet else 2 if args.verbose else 1)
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
