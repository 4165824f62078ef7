"""The ``btf`` command-line tool, one module per command or group of commands.

Each command parses its arguments, calls the library (the steps of the flow through
:mod:`btf_core.workflow`) and prints what it returns; :func:`main` turns every error into one line
and an exit status (2, or 130 on Ctrl-C). Options that set a parameter are generated from its one
declaration (:mod:`btf_core.params`); argument types are in :mod:`.args`.
"""

from .files import make_example, summary
from .main import build_parser, main

__all__ = ["build_parser", "main", "make_example", "summary"]
