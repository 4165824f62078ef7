"""Kill bench: SIGKILL (or Ctrl-C's SIGINT) at random moments of extrapolate, prepare, fit and the
library build's core part.

After every kill the output folder must hold either the complete previous set or a complete new one
(every member matches its manifest, :func:`btf_core.publish.verify`), or a committed publish that the
next command finishes; after the next run no temporary of ours may survive.

    python bench/bench_kill.py [--kills 100] [--seed 0] [--work DIR] [--commands extrapolate,prepare,fit,library]
                               [--signal kill|int]

Prints one row per command: kills, how many left the previous set, a new set, a committed publish
finished by the next run, a mixed set (a failure), and temporaries that survived the next run (a failure).
With ``--signal int`` also how the run ended: exit 130 with one line, exit 0 (it had finished), or
anything else (a failure of the btf command: a traceback, death by the signal, a second line; for
the library's core part, a library call, Python's own KeyboardInterrupt, counted but no failure).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from btf_core.publish import is_temporary, verify  # noqa: E402

PY = sys.executable


def btf(*args) -> list:
    return [PY, "-m", "btf_core", *map(str, args)]


def temporaries(folder: Path) -> list:
    """Our temporaries anywhere under ``folder`` (staging folders, ``.x.tmp-...`` files)."""
    out = []
    for root, dirs, files in os.walk(folder):
        for n in dirs + files:
            if is_temporary(n):
                out.append(str(Path(root, n).relative_to(folder)))
    return out


def set_state(folder: Path, name: str, old: dict | None) -> str:
    """"old", "new", "pending" (committed, not finished: the manifest's "publishing"), "none" or "mixed"."""
    v = verify(folder, name)
    if v.state == "complete":
        files = {k: e["sha256"] for k, e in v.files.items()}
        return "old" if old is not None and files == old else "new"
    return "pending" if v.state == "publishing" else v.state


def hashes(folder: Path, name: str) -> dict:
    v = verify(folder, name)
    assert v.state == "complete", (folder, name, v)
    return {k: e["sha256"] for k, e in v.files.items()}


class Case:
    """One command to kill: ``argv(variant)`` writes set ``name`` into ``folder``; variants 0 and 1
    give different outputs (so an old set can be told from a new one)."""

    def __init__(self, title, folder, name, argv, cli=True):
        # cli=False: a library call (python -c), whose Ctrl-C ends in Python's own KeyboardInterrupt;
        # its exit status is counted but is no failure
        self.title, self.folder, self.name, self.argv, self.cli = title, Path(folder), name, argv, cli


def make_cases(work: Path) -> list:
    cap = work / "capture"
    if not (cap / "sample.btf").is_file():
        subprocess.run(btf("synth", "leather", "-o", cap, "--size", "160x160", "--sample-size", "48x48",
                           "--sampling", "small2", "--k", "8", "--dpi", "300", "--supersample", "1",
                           "--lamp-samples", "4"), check=True, capture_output=True)
    prep = work / "prepared"
    if not (prep / "scanset.json").is_file():
        subprocess.run(btf("prepare", cap, "--btf", cap / "sample.btf", "-o", prep), check=True, capture_output=True)
    full = work / "ext"
    for v in (0, 1):  # two catalogs whose fits differ, so the old material folder tells from the new
        (work / f"catalog{v}.toml").write_text(
            f'[[material]]\nname = "Leather"\nbtf = "{cap / "sample.btf"}"\nscanset = "{prep}"\n'
            f'[material.fit]\niterations = {2 + v}\npairs = 96\nholdout = 32\n')
    cases = [
        Case("extrapolate", full, "full",
             lambda v: btf("extrapolate", "--btf", cap / "sample.btf", "--scans", prep, "-o", full / "full.btf",
                           "-R", 1 + v)),
        Case("prepare", work / "prep_out", "scanset",
             lambda v: btf("prepare", cap, "--btf", cap / "sample.btf", "-o", work / "prep_out",
                           "--lamp-angle", 30 + v)),
        Case("fit", work / "tex", "sample_textureset",
             lambda v: btf("fit", cap / "sample.btf", "-o", work / "tex", "--iterations", 2 + v, "--pairs", 96,
                           "--holdout", 32)),
        # the library's core part (prepare, extrapolate, fit into LIBRARY_DIR/<slug>/); its Blender part
        # writes one .blend by rename and is not part of this bench
        Case("library", work / "lib" / "leather", "material",
             lambda v: [PY, "-c", "import sys; from btf_core import workflow; "
                        f"r = workflow.library_build({str(work / f'catalog{v}.toml')!r}, {str(work / 'lib')!r}); "
                        "sys.exit(1 if r.failed else 0)"], cli=False),
    ]
    return cases


def run(argv, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


def started(p, marker: str = "_multiarray_umath", timeout_s: float = 60.0) -> None:
    """Wait until process ``p`` has loaded numpy (btf's Ctrl-C handler is in place by then)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and p.poll() is None:
        try:
            if marker in Path(f"/proc/{p.pid}/maps").read_text():
                return
        except OSError:
            pass
        time.sleep(0.005)


def bench_case(case: Case, kills: int, rng, sig=signal.SIGKILL) -> dict:
    # the previous set, and how long a run that changes it takes (an unchanged library entry is skipped)
    r = run(case.argv(0))
    assert r.returncode == 0, r.stderr
    t0 = time.perf_counter()
    r = run(case.argv(1))
    duration = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    counts = {"kills": 0, "old": 0, "new": 0, "pending": 0, "mixed": 0, "none": 0, "temps_left": 0,
              "exit_130": 0, "exit_0": 0, "exit_bad": 0}
    variant = 1
    for _ in range(kills):
        old = hashes(case.folder, case.name)
        variant = 1 - variant
        p = subprocess.Popen(case.argv(variant), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if sig == signal.SIGINT:
            # From the moment the program runs: a Ctrl-C in the interpreter's own start-up (its first
            # few tens of milliseconds) ends as Python decides, before any program can catch it.
            started(p)
        time.sleep(float(rng.uniform(0.0, 1.1 * duration)))
        p.send_signal(sig)
        err = p.communicate()[1]
        counts["kills"] += 1
        if sig == signal.SIGINT:
            lines = [line for line in err.splitlines() if line.strip()]
            if p.returncode == 130 and len(lines) == 1 and "interrupted" in lines[0]:
                counts["exit_130"] += 1
            elif p.returncode == 0:
                counts["exit_0"] += 1
            else:
                counts["exit_bad"] += 1
                if case.cli:
                    print(f"{case.title}: Ctrl-C ended it with status {p.returncode}: {err.strip()!r}",
                          file=sys.stderr)
        state = set_state(case.folder, case.name, old)
        counts[state] += 1
        # the next run finishes a committed publish, removes the dead run's temporaries and writes a set
        r = run(case.argv(variant))
        if r.returncode != 0:
            counts["mixed"] += 1
            print(f"{case.title}: the run after a kill failed: {r.stderr.strip()}", file=sys.stderr)
        elif set_state(case.folder, case.name, None) != "new":
            counts["mixed"] += 1
        left = temporaries(case.folder)
        counts["temps_left"] += bool(left)
        if left:
            print(f"{case.title}: temporaries left: {left}", file=sys.stderr)
    counts["run_s"] = round(duration, 2)
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=100, help="kills per command")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="build/bench_kill")
    ap.add_argument("--commands", default="extrapolate,prepare,fit,library")
    ap.add_argument("--signal", choices=("kill", "int"), default="kill", help="SIGKILL, or SIGINT (Ctrl-C)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    sig = signal.SIGINT if a.signal == "int" else signal.SIGKILL
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    wanted = a.commands.split(",")
    rows = {}
    print(f"{'command':<12} {'run s':>6} {'kills':>6} {'old':>5} {'new':>5} {'pending':>8} {'mixed':>6} "
          f"{'temps left':>10}" + (f" {'exit 130':>8} {'exit 0':>6} {'other':>5}" if a.signal == "int" else ""))
    cases = make_cases(work)
    for case in cases:
        if case.title not in wanted:
            continue
        c = bench_case(case, a.kills, rng, sig)
        rows[case.title] = c
        print(f"{case.title:<12} {c['run_s']:6.1f} {c['kills']:6d} {c['old']:5d} {c['new']:5d} {c['pending']:8d} "
              f"{c['mixed']:6d} {c['temps_left']:10d}"
              + (f" {c['exit_130']:8d} {c['exit_0']:6d} {c['exit_bad']:5d}" if a.signal == "int" else ""), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    cli = {case.title: case.cli for case in cases}
    return 1 if any(c["mixed"] or c["temps_left"] or (c["exit_bad"] and cli[t]) for t, c in rows.items()) else 0


if __name__ == "__main__":
    sys.exit(main())
