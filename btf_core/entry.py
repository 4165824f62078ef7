"""The ``btf`` command's entry point: Ctrl-C at any moment, the imports included, ends with one line
and exit status 130.

It imports nothing heavy before it owns SIGINT: an interrupt during the imports (numpy, OpenImageIO,
OpenCV take a second or more) would otherwise print a traceback, or be swallowed by a library's
``except`` and let the command run to the end with status 0.
"""

import signal
import sys

INTERRUPTED = 130


def main(argv=None) -> int:
    """Run the ``btf`` command line as a process's entry point (it leaves SIGINT ignored on return:
    call :func:`btf_core.cli.main` to run a command inside a program of your own)."""
    hits = []

    def on_sigint(signum, frame):
        hits.append(signum)
        raise KeyboardInterrupt

    # an ignored SIGINT (a background job of a shell, nohup) stays ignored
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, on_sigint)
    args = sys.argv[1:] if argv is None else list(argv)
    command = f"btf {args[0]}" if args and not args[0].startswith("-") else "btf"
    try:
        from .cli import main as run
        if hits:  # swallowed inside an import
            raise KeyboardInterrupt
        code = run(argv)
    except BaseException as e:
        # an interrupt inside a C extension's import surfaces as an ImportError (numpy's says "do not
        # import numpy from its source directory"): after a Ctrl-C, whatever ends the run is the Ctrl-C
        if not (hits or isinstance(e, KeyboardInterrupt)):
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # as below
            raise
        code = None
    # The command is over, and a Ctrl-C can no longer change what it did: it must not interrupt the
    # message, nor the interpreter's shutdown. There, Python puts SIG_DFL back in place of a Python
    # handler, so that a Ctrl-C in the last few milliseconds of a finished run killed it by SIGINT,
    # without a word and with its output complete (3 of 19 runs interrupted 1.4-1.5 s into a 3 s
    # extrapolate).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # CPython (3.11, 3.12) marks a KeyboardInterrupt that ends code evaluated from a string (as the
    # methods of dataclasses and namedtuples are built, on import) as unhandled even when it is caught,
    # and under ``python -m`` then ends the process by SIGINT after our line and status (3 of 40 runs
    # of bench_kill --signal int). The next string evaluation clears the mark.
    exec("", {})
    if code is None or (hits and code != INTERRUPTED):
        print(f"{command}: interrupted; no output was left half-written", file=sys.stderr)
        return INTERRUPTED
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
