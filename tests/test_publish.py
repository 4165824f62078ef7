"""Output sets never lose a user's file and never leave a mix of two runs: kills, full disks, Ctrl-C."""

import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import messages
from btf_core.errors import BTFValueError
from btf_core.publish import (foreign_files, is_temporary, output_set, read_manifest, recover,
                              verify)

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


def publish(folder, name, files: dict, **kw):
    with output_set(folder, name, **kw) as tmp:
        for rel, text in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)


def visible(folder):
    return sorted(p.relative_to(folder).as_posix() for p in Path(folder).rglob("*")
                  if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def temporaries(folder):
    return [p.name for p in Path(folder).rglob("*") if is_temporary(p.name)]


def test_a_set_replaces_only_its_own_files(tmp_path):
    publish(tmp_path, "s", {"a.txt": "1", "sub/b.txt": "1", "gone.txt": "1"})
    (tmp_path / "NOTES.txt").write_text("the user's")
    publish(tmp_path, "s", {"a.txt": "2", "sub/b.txt": "2"})
    assert visible(tmp_path) == ["NOTES.txt", "a.txt", "sub/b.txt"]  # gone.txt was ours: removed
    assert (tmp_path / "a.txt").read_text() == "2" and (tmp_path / "NOTES.txt").read_text() == "the user's"
    assert verify(tmp_path, "s").state == "complete" and foreign_files(tmp_path) == ["NOTES.txt"]
    m = read_manifest(tmp_path, "s")
    assert m["state"] == "complete" and sorted(m["files"]) == ["a.txt", "sub/b.txt"]


def test_a_file_the_tool_did_not_write_is_refused_and_kept(tmp_path):
    (tmp_path / "a.txt").write_text("the user's")
    with pytest.raises(BTFValueError, match=r"a.txt: exists and was not written by this tool"):
        publish(tmp_path, "s", {"a.txt": "1", "b.txt": "1"})
    assert visible(tmp_path) == ["a.txt"] and (tmp_path / "a.txt").read_text() == "the user's"
    assert temporaries(tmp_path) == []
    publish(tmp_path, "s", {"a.txt": "1", "b.txt": "1"}, named={"a.txt"})  # named by the user: replaced
    assert (tmp_path / "a.txt").read_text() == "1"
    # edited by the user since: theirs now
    time.sleep(0.01)
    (tmp_path / "b.txt").write_text("edited")
    with pytest.raises(BTFValueError, match="b.txt: exists and was changed since this tool wrote it"):
        publish(tmp_path, "s", {"a.txt": "2", "b.txt": "2"})
    assert (tmp_path / "b.txt").read_text() == "edited"


def test_a_copied_set_is_still_ours(tmp_path):
    publish(tmp_path / "a", "s", {"x.txt": "1"})
    (tmp_path / "b").mkdir()
    for p in (tmp_path / "a").iterdir():  # a copy without the times (cp without -p)
        (tmp_path / "b" / p.name).write_bytes(p.read_bytes())
    publish(tmp_path / "b", "s", {"x.txt": "2"})
    assert (tmp_path / "b" / "x.txt").read_text() == "2"


def test_an_input_is_never_written_over(tmp_path):
    (tmp_path / "sample.btf").write_text("input")
    with pytest.raises(BTFValueError, match="it is an input of this step"):
        publish(tmp_path, "sample", {"sample.btf": "out"}, named={"sample.btf"}, inputs=[tmp_path / "sample.btf"])
    assert (tmp_path / "sample.btf").read_text() == "input"


def test_a_failed_set_leaves_nothing_not_even_its_folder(tmp_path):
    with pytest.raises(RuntimeError):
        with output_set(tmp_path / "new" / "deeper", "s") as tmp:
            (tmp / "a.txt").write_text("1")
            raise RuntimeError("half way")
    assert list(tmp_path.iterdir()) == []


def test_folders_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        publish(tmp_path / "out", "s", {"sub/a.txt": "1"})
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "out" / "sub").stat().st_mode & 0o777 == 0o755


KILLER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from btf_core.publish import output_set
    folder, n = Path(sys.argv[1]), int(sys.argv[2])
    calls = [0]
    real = os.replace
    def replace(a, b):
        calls[0] += 1
        if calls[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        real(a, b)
    os.replace = replace
    with output_set(folder, "s") as tmp:
        for name in ("a.txt", "b.txt", "c.txt"):
            (tmp / name).write_text("new")
    print(calls[0])
""")


def test_a_kill_at_every_rename_leaves_the_old_set_or_one_the_next_run_completes(tmp_path):
    script = tmp_path / "killer.py"
    script.write_text(KILLER)
    out = tmp_path / "out"
    n_calls = None
    n = 1
    while n_calls is None or n <= n_calls:
        publish(out, "s", {"a.txt": "old", "b.txt": "old", "c.txt": "old", "d.txt": "old"})
        r = subprocess.run([PY, str(script), str(out), str(n)], capture_output=True, text=True)
        if r.returncode == 0:  # fewer renames than n: the whole count is known now
            n_calls = int(r.stdout)
            assert verify(out, "s").state == "complete"
            break
        assert r.returncode == -signal.SIGKILL, r.stderr
        state = verify(out, "s").state
        texts = {p.name: p.read_text() for p in out.iterdir() if p.is_file() and not p.name.startswith(".")}
        if state == "complete":  # killed before the commit point: the previous set, whole
            assert texts == {f"{k}.txt": "old" for k in "abcd"}
        else:
            assert state == "publishing"
            # the kill bench counts it as a set the next run completes (a KeyError there once failed CI)
            sys.path.insert(0, str(ROOT / "bench"))
            import bench_kill
            assert bench_kill.set_state(out, "s", None) == "pending"
        recover(out)
        assert verify(out, "s").state == "complete" and temporaries(out) == []
        texts = {p.name: p.read_text() for p in out.iterdir() if p.is_file() and not p.name.startswith(".")}
        assert texts in ({f"{k}.txt": "old" for k in "abcd"}, {f"{k}.txt": "new" for k in "abc"}), (n, texts)
        n += 1
    assert n_calls is not None and n_calls >= 5  # temporaries, the manifest twice, three members


def test_stale_temporaries_of_dead_runs_are_removed_and_live_ones_kept(tmp_path):
    dead = subprocess.run([PY, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    from btf_core.publish import _HOST
    # an earlier version's temporaries of the set's members, and this version's
    names = [f".full.tmp{pid}.btf", f"..full_index.tmp{pid}.tmp{pid}.png", f".x.tmp-{_HOST}-{pid}-1.exr"]
    for n in names:
        (tmp_path / n).write_text("stale")
    (tmp_path / f".s.staging-{_HOST}-{pid}-abcd").mkdir()
    (tmp_path / f".y.tmp-{_HOST}-{os.getpid()}-1.exr").write_text("live")  # this process: still running
    (tmp_path / f".z.tmp-otherhost-{pid}-1.exr").write_text("another machine's")
    (tmp_path / f".notes.tmp{pid}.txt").write_text("the user's, named like an old temporary")
    (tmp_path.parent / f".{tmp_path.name}.tmpx9g3ahi5").mkdir(exist_ok=True)  # an older version's
    publish(tmp_path, "full", {"full.btf": "1", "full_index.png": "1"})
    left = sorted(p.name for p in tmp_path.iterdir() if is_temporary(p.name))
    assert left == sorted([f".y.tmp-{_HOST}-{os.getpid()}-1.exr", f".z.tmp-otherhost-{pid}-1.exr",
                           f".notes.tmp{pid}.txt"])
    assert not (tmp_path.parent / f".{tmp_path.name}.tmpx9g3ahi5").exists()


# ---- the command line on a full disk, Ctrl-C, kills ------------------------------------------------

def btf(*args, **kw):
    return subprocess.run([PY, "-m", "btf_core", *map(str, args)], capture_output=True, text=True, **kw)


@pytest.fixture
def small_disk(tmp_path):
    """``(folder, fill, limit)``: a folder on a 2 MB tmpfs where one can be mounted (as root), and
    ``fill(leave_bytes)`` that fills it with a file of the user's (``NOTES.txt``) up to ``leave_bytes``
    free. Where mounting is refused, ``limit`` caps the size of every file a child process writes at
    4 KB (RLIMIT_FSIZE: such writes fail with EFBIG, through the same paths as a full disk)."""
    d = tmp_path / "disk"
    d.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(d)],
                             capture_output=True).returncode == 0
    limit = {}

    def fill(leave_bytes):
        notes = d / "NOTES.txt"
        notes.write_bytes(b"")
        if mounted:
            st = os.statvfs(d)
            notes.write_bytes(b"n" * max(0, st.f_bavail * st.f_frsize - leave_bytes))
        else:
            notes.write_bytes(b"the user's notes")

    if not mounted:
        def cap():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        limit["preexec_fn"] = cap
    yield d, fill, limit
    if mounted:
        subprocess.run(["umount", str(d)])


def one_line_error(r, *words):
    lines = messages(r.stderr)
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_a_full_disk_gives_one_line_and_nothing_partial(capture, small_disk, tmp_path):
    disk, fill, limit = small_disk
    r = btf("extrapolate", "--btf", capture / "sample.btf", "--scans", capture / "prepared", "-o",
            tmp_path / "full.btf")
    assert r.returncode == 0, r.stderr
    size = (tmp_path / "full.btf").stat().st_size
    # room for the small side files but not for the BTF; then room for nothing
    for leave in (size // 2, 16 << 10):
        fill(leave)
        r = btf("extrapolate", "--btf", capture / "sample.btf", "--scans", capture / "prepared", "-o",
                disk / "full.btf", **limit)
        one_line_error(r, "no space left" if not limit else "cannot write", str(disk))
        assert visible(disk) == ["NOTES.txt"] and temporaries(disk) == []
    for args in (("convert", tmp_path / "full.btf", "-o", disk / "c.btf"),
                 ("crop", tmp_path / "full.btf", "--origin", "0,0", "--size", "100x100", "-o", disk / "c.btf"),
                 ("example", "-o", disk / "e.btf"),
                 ("fit", capture / "sample.btf", "-o", disk / "textures", "--iterations", "2")):
        r = btf(*args, **limit)
        one_line_error(r, "no space left" if not limit else "cannot write")
        assert visible(disk) == ["NOTES.txt"] and temporaries(disk) == [], args
        assert not (disk / "textures").exists()


def default_sigint():
    """Children of a background job start with SIGINT ignored, which btf keeps (as nohup wants)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_after(p, marker: str, seconds: float):
    """SIGINT ``seconds`` after the process has loaded the shared library ``marker`` (past Python's own
    start-up, in which no program can catch a Ctrl-C)."""
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_kill import started
    started(p, marker)
    time.sleep(seconds)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    return p.returncode, err


# in the imports (numpy loaded, OpenImageIO and scipy still to come), reading, searching, writing
@pytest.mark.parametrize("delay_s", [0.0, 0.3, 1.0, 2.5])
def test_ctrl_c_at_any_moment_exits_130_with_one_line(capture, tmp_path, delay_s):
    out = tmp_path / "full.btf"
    r = btf("extrapolate", "--btf", capture / "sample.btf", "--scans", capture / "prepared", "-o", out, "-R", "2")
    assert r.returncode == 0
    before = {k: e["sha256"] for k, e in verify(tmp_path, "full").files.items()}
    p = subprocess.Popen([PY, "-m", "btf_core", "extrapolate", "--btf", str(capture / "sample.btf"), "--scans",
                          str(capture / "prepared"), "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=default_sigint)
    code, err = interrupt_after(p, "_multiarray_umath", delay_s)
    lines = messages(err)
    state = verify(tmp_path, "full")
    if code == 0:  # it finished before the signal
        assert state.state == "complete"
        return
    # a Ctrl-C during the shutdown of a finished run once killed it by SIGINT without a word (Python
    # restores SIG_DFL there): btf_core.entry ignores SIGINT once the command has returned
    assert code == 130 and len(lines) == 1 and "interrupted" in lines[0], (code, err)
    assert state.state == "complete" and {k: e["sha256"] for k, e in state.files.items()} == before
    assert temporaries(tmp_path) == []


def test_a_ctrl_c_after_the_command_has_returned_changes_nothing(capture):
    """A Ctrl-C in the interpreter's shutdown, once the run is complete: its status and output stand
    (Python restores SIG_DFL there, which killed finished runs by SIGINT)."""
    code = textwrap.dedent(f"""
        import atexit, os, signal, sys, time
        from btf_core.entry import main
        atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(0.2)))
        sys.exit(main(["info", {str(capture / "sample.btf")!r}]))
    """)
    r = subprocess.run([PY, "-c", code], capture_output=True, text=True, preexec_fn=default_sigint, timeout=60)
    assert r.returncode == 0 and r.stderr == "" and "texels" in r.stdout, (r.returncode, r.stderr)


def test_a_ctrl_c_inside_string_evaluated_code_exits_130_under_python_m(tmp_path):
    """A KeyboardInterrupt raised in code evaluated from a string (a dataclass being built on import)
    and caught: CPython's ``python -m`` killed the process by SIGINT after btf's line."""
    (tmp_path / "interrupted_btf").mkdir()
    (tmp_path / "interrupted_btf" / "__main__.py").write_text(textwrap.dedent("""
        import sys
        import btf_core.cli
        btf_core.cli.main = lambda argv=None: exec("raise KeyboardInterrupt", {})
        from btf_core.entry import main
        sys.exit(main(["info"]))
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    r = subprocess.run([PY, "-m", "interrupted_btf"], capture_output=True, text=True, env=env, cwd=tmp_path,
                       preexec_fn=default_sigint, timeout=60)
    assert r.returncode == 130 and r.stderr.strip() == "btf info: interrupted; no output was left half-written", \
        (r.returncode, r.stderr)


@pytest.mark.parametrize("command", ["prepare", "fit", "synth"])
def test_ctrl_c_in_other_commands_exits_130_and_leaves_no_output(capture, tmp_path, command):
    out = tmp_path / "out"
    argv = {"prepare": ["prepare", capture, "--btf", capture / "sample.btf", "-o", out],
            "fit": ["fit", capture / "sample.btf", "-o", out, "--iterations", "50"],
            # about 9 s on a 2-core machine: one several times faster is still at work after 1.5 s
            "synth": ["synth", "wood", "-o", out, "--size", "256x256", "--sample-size", "32x32", "--sampling",
                      "small1", "--k", "4", "--dpi", "300"]}[command]
    # a faster or idler machine finishes sooner: interrupt earlier until the signal lands in the run
    # (at 0 s it lands in the imports, which also must leave nothing)
    for delay_s in (1.5, 0.7, 0.3, 0.0):
        p = subprocess.Popen([PY, "-m", "btf_core", *map(str, argv)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
        code, err = interrupt_after(p, "_multiarray_umath", delay_s)
        if code != 0:
            break
        shutil.rmtree(out)
    else:
        pytest.fail(f"btf {command} finished before any interrupt: make its data larger")
    lines = messages(err)
    assert code == 130 and len(lines) == 1 and "interrupted" in lines[0], (code, err)
    assert not out.exists() and temporaries(tmp_path) == []


def test_a_kill_bench_round(tmp_path):
    """Three SIGKILLs at random moments of extrapolate (bench/bench_kill.py at a small size)."""
    sys.path.insert(0, str(ROOT / "bench"))
    import bench_kill
    r = subprocess.run([PY, str(ROOT / "bench" / "bench_kill.py"), "--kills", "3", "--work", str(tmp_path),
                        "--commands", "extrapolate"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    row = next(line for line in r.stdout.splitlines() if line.startswith("extrapolate")).split()
    assert int(row[2]) == 3 and int(row[-2]) == 0 and int(row[-1]) == 0  # kills, mixed, temporaries left
    assert bench_kill.temporaries(tmp_path / "ext") == []


def test_library_refuses_inputs_inside_its_material_folder_and_foreign_files(capture, tmp_path):
    from btf_core import workflow
    lib = tmp_path / "lib"
    mine = lib / "leather"
    mine.mkdir(parents=True)
    for name in ("sample.btf", "NOTES.txt"):
        (mine / name).write_bytes((capture / name).read_bytes() if name == "sample.btf" else b"my notes")
    cat = tmp_path / "catalog.toml"
    cat.write_text(f'[[material]]\nname = "Leather"\nbtf = "{mine / "sample.btf"}"\n'
                   f'scanset = "{capture / "prepared"}"\n[material.fit]\niterations = 2\n')
    rep = workflow.library_build(cat, lib)
    assert rep.row("Leather").status == "failed" and "lies inside its library folder" in rep.row("Leather").note
    assert sorted(p.name for p in mine.iterdir()) == ["NOTES.txt", "sample.btf"]
    # inputs outside, but a foreign file in the material folder
    cat.write_text(f'[[material]]\nname = "Leather"\nbtf = "{capture / "sample.btf"}"\n'
                   f'scanset = "{capture / "prepared"}"\n[material.fit]\niterations = 2\n')
    rep = workflow.library_build(cat, lib)
    assert rep.row("Leather").status == "failed" and "holds files this tool did not write" in rep.row("Leather").note
    assert (mine / "NOTES.txt").read_bytes() == b"my notes"
    for p in list(mine.iterdir()):
        p.unlink()
    rep = workflow.library_build(cat, lib)
    assert rep.row("Leather").status == "built", rep.row("Leather").note
    assert foreign_files(mine) == [] and verify(mine, "material").state == "complete"
    rep = workflow.library_build(cat, lib)  # unchanged: nothing refused, only the Blender part (not run here) is due
    assert rep.row("Leather").status == "assets"
