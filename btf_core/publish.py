"""Output sets: files written together and published as one, without touching anyone else's files.

A step's output is a *set* of files (a BTF with its index map, distance map and record; a scan set;
a texture set; a material folder of a library). :func:`output_set` lets a step write the set into a
private staging folder and then publishes it into the destination folder in three moves:

1. every member is checked: a file already at a member's path must be one this tool wrote (listed
   in the set's manifest, unchanged since) or one the user named on the command line; anything
   else, and any of the step's inputs, is refused before a byte is moved;
2. the manifest ``.<name>.btfset.json`` is written with ``"state": "publishing"``, the members'
   sizes and SHA-256 and the members of the previous set to remove. Its rename is the commit point;
3. the members are renamed into place, the previous set's leftovers removed and the manifest
   marked ``"complete"``.

A kill before the commit point leaves the previous set as it was (and a staging folder that the
next run removes); a kill after it leaves a manifest that says what is still to do, and the next
``btf`` command that writes or reads the folder finishes it (:func:`recover`), as a database replays
its journal. A reader can tell a complete set from a mixed one with :func:`verify`. Temporaries are
named with the host and process id, so a later run removes those of dead processes of this host
and never those of a run still going (on this machine or another one sharing the folder).

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> with output_set(d, "demo") as tmp:
...     _ = (tmp / "a.txt").write_text("one")
...     _ = (tmp / "b.txt").write_text("two")
>>> sorted(p.name for p in d.iterdir())
['.demo.btfset.json', 'a.txt', 'b.txt']
>>> verify(d, "demo").state
'complete'
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from .errors import BTFError, BTFValueError

FORMAT = "btf-output-set"
VERSION = 1
SUFFIX = ".btfset.json"

_HOST = re.sub(r"[^A-Za-z0-9]+", "", socket.gethostname())[:24] or "host"
#: temporaries of this tool: ``.<stem>.tmp-<host>-<pid>[...]<suffix>`` and staging folders
#: ``.<name>.staging-<host>-<pid>-<hex>``; the older ``.<stem>.tmp<pid>...`` form too
_TEMP = re.compile(r"^\..+?\.(?:tmp|staging)-(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)(?:[-.][^/]*)?$")
_LEGACY = re.compile(r"^\..+?\.tmp(?P<pid>\d+)(?:\.|$)")


class BTFWriteError(BTFError, OSError):
    """Writing an output failed (a full disk, no permission); nothing of the set was published."""


def host() -> str:
    """This machine's name as temporaries carry it (letters and digits)."""
    return _HOST


def temp_name(path: Path, tag: str = "tmp") -> Path:
    """The temporary name of ``path`` in its folder: ``.<stem>.tmp-<host>-<pid>-<thread><suffix>``.

    The suffix stays last because OpenImageIO picks the image format from it.
    """
    path = Path(path)
    return path.with_name(f".{path.stem}.{tag}-{_HOST}-{os.getpid()}-{threading.get_ident() % 100000}"
                          f"{path.suffix}")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    except OSError:
        return True
    return True


def is_temporary(name: str) -> bool:
    """Whether ``name`` (a file or folder name) is one of this tool's temporaries."""
    return bool(_TEMP.match(name) or _LEGACY.match(name))


def recorded_path(path, record_dir) -> str:
    """How a record written into ``record_dir`` names ``path``: relative to ``record_dir`` where both lie
    inside one of this tool's staging folders (the set is renamed when it is published, so the
    staging path would name a folder that no longer exists: a library's material whose texture set
    names its BTF), else absolute. :func:`resolve_recorded` reads it back.

    >>> recorded_path("/lib/.m.staging-h-1-ab/m.btf", "/lib/.m.staging-h-1-ab/textures")
    '../m.btf'
    >>> recorded_path("/data/sample.btf", "/lib/.m.staging-h-1-ab")
    '/data/sample.btf'
    """
    p, d = Path(os.path.abspath(path)), Path(os.path.abspath(record_dir))
    for anchor in (d, *d.parents):
        if _TEMP.match(anchor.name) and ".staging-" in anchor.name:
            if p.is_relative_to(anchor):
                return os.path.relpath(p, d)
            break
    return str(p)


def resolve_recorded(value, record_dir) -> Path:
    """A path a record names (:func:`recorded_path`): relative ones against the record's folder (records
    of earlier versions could name one relative to where the command ran: kept where only that exists)."""
    p = Path(value)
    if p.is_absolute():
        return p
    mine = Path(record_dir) / p
    return mine if mine.exists() or not p.exists() else p


def legacy_target(name: str) -> str:
    """The file an earlier version's temporary ``.<stem>.tmp<pid><suffix>`` was to become (nested ones
    too: ``..full_index.tmp12.tmp12.png`` -> ``full_index.png``)."""
    return re.sub(r"\.tmp\d+", "", name[1:]).lstrip(".")


def is_stale_temporary(name: str, ours=None) -> bool:
    """Whether ``name`` is a temporary of this tool left by a dead process of this host.

    The earlier versions' names (``.<stem>.tmp<pid><suffix>``) are plain enough for a user's file to
    have one, so they count only when the file they were to become is in ``ours`` (names this tool
    recorded in the folder's manifests)."""
    m = _TEMP.match(name)
    if m:
        return m["host"] == _HOST and not _alive(int(m["pid"]))
    m = _LEGACY.match(name)
    return bool(m) and ours is not None and legacy_target(name) in ours and not _alive(int(m["pid"]))


def write_error(path, err: OSError) -> BTFWriteError:
    """A :class:`BTFWriteError` naming ``path`` for an ``OSError`` raised while writing it."""
    why = err.strerror or str(err) or type(err).__name__
    if err.errno == errno.ENOSPC or "requested" in str(err):  # numpy's tofile reports a short write so
        why = "no space left on the device"
    return BTFWriteError(f"{path}: cannot write it ({why}); nothing was published")


def image_write_error(path, detail: str) -> BTFWriteError:
    """A :class:`BTFWriteError` for an image library's failed write of ``path``: such libraries say
    "failed to write" without the system's reason, so a nearly full file system is named as the cause."""
    path = Path(path)
    try:
        st = os.statvfs(path.parent)
        full = st.f_bavail * st.f_frsize < (1 << 20)
    except (OSError, AttributeError):
        full = False
    detail = " ".join(str(detail).split())
    why = "no space left on the device" if full else (detail.split(". ")[0][:200] or "failed")
    return BTFWriteError(f"{path}: cannot write it ({why}); nothing was published")


def fsync_file(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path) -> None:
    with contextlib.suppress(OSError):  # not every file system (or OS) syncs a folder
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_file(path, *, fsync: bool = True):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    An ``OSError`` (a full disk) becomes a :class:`BTFWriteError` naming ``path``; the temporary is
    removed on any error or interrupt. Stale temporaries of dead runs in the folder are removed first.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(path.parent, e) from None
    clean_temporaries(path.parent)
    tmp = temp_name(path)
    try:
        yield tmp
        if fsync:
            fsync_file(tmp)
        with deferred_interrupts():
            os.replace(tmp, path)
        if fsync:
            fsync_dir(path.parent)
    except OSError as e:
        _unlink(tmp)
        if isinstance(e, BTFError):
            raise
        raise write_error(path, e) from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(p) -> None:
    with contextlib.suppress(FileNotFoundError, IsADirectoryError, PermissionError):
        os.unlink(p)


@contextlib.contextmanager
def deferred_interrupts():
    """Hold SIGINT (Ctrl-C) back until the block ends, so a commit's renames run to the end.

    Only the main thread receives signals in Python; elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    try:
        old = signal.signal(signal.SIGINT, lambda *a: got.append(a))
    except (ValueError, OSError):
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if got and callable(old):
            old(*got[0])
        elif got and old == signal.SIG_DFL:
            raise KeyboardInterrupt


def sha256(path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


def manifest_path(folder, name: str) -> Path:
    return Path(folder) / f".{name}{SUFFIX}"


def read_manifest(folder, name: str) -> dict | None:
    """The manifest of set ``name`` in ``folder``; None when there is none or it is not one of ours."""
    path = manifest_path(folder, name)
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(m, dict) or m.get("format") != FORMAT or not isinstance(m.get("files"), dict):
        return None
    return m


def manifests(folder) -> list:
    """``(name, manifest)`` of the output sets whose manifests lie in ``folder`` (ours and readable)."""
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return []
    out = []
    for n in names:
        if n.startswith(".") and n.endswith(SUFFIX):
            m = read_manifest(folder, n[1:-len(SUFFIX)])
            if m is not None:
                out.append((n[1:-len(SUFFIX)], m))
    return out


def _owned(path: Path, entry) -> bool:
    """Whether the file at ``path`` is the one the manifest ``entry`` recorded (size and time, or hash)."""
    if not isinstance(entry, dict):
        return False
    try:
        st = path.stat()
    except OSError:
        return False
    if st.st_size != entry.get("bytes"):
        return False
    if st.st_mtime_ns == entry.get("mtime_ns"):
        return True
    return sha256(path) == entry.get("sha256")  # copied (cp without -p): same content, ours still


def _files_under(folder: Path, *, skip_ours: bool = True):
    """Relative paths of the files under ``folder``, without this tool's manifests and temporaries."""
    out = []
    for root, dirs, files in os.walk(folder):
        r = Path(root)
        if skip_ours:
            dirs[:] = [d for d in dirs if not (_TEMP.match(d) or _LEGACY.match(d))]
        for f in files:
            if skip_ours and (f.endswith(SUFFIX) and f.startswith(".") or _TEMP.match(f) or _LEGACY.match(f)):
                continue
            out.append((r / f).relative_to(folder).as_posix())
    return sorted(out)


@dataclass
class SetState:
    """What :func:`verify` found: ``state`` is "complete", "publishing" (a commit not yet finished:
    :func:`recover` finishes it), "mixed" (members differ from the manifest) or "none"."""
    state: str
    files: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)


def verify(folder, name: str, *, hashes: bool = True) -> SetState:
    """Whether set ``name`` in ``folder`` is complete: every member present with its recorded hash."""
    folder = Path(folder)
    m = read_manifest(folder, name)
    if m is None:
        return SetState("none")
    if m.get("state") != "complete":
        return SetState("publishing", m["files"])
    problems = []
    for rel, e in m["files"].items():
        p = folder / rel
        if not p.is_file():
            problems.append(f"{rel}: missing")
        elif p.stat().st_size != e.get("bytes") or (hashes and sha256(p) != e.get("sha256")):
            problems.append(f"{rel}: differs from the record")
    return SetState("mixed" if problems else "complete", m["files"], problems)


def owned_files(folder) -> set:
    """Relative paths (POSIX) of the files under ``folder`` that a manifest in it records as ours and
    that are unchanged since, with the manifests of nested sets that those list."""
    folder = Path(folder)
    return {rel for _, m in manifests(folder) for rel, e in m["files"].items() if _owned(folder / rel, e)}


def foreign_files(folder) -> list:
    """Files under ``folder`` that this tool did not write (no manifest of ours records them)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    ours = owned_files(folder)
    return [rel for rel in _files_under(folder) if rel not in ours]


def clean_temporaries(folder) -> list:
    """Remove the temporaries (files and staging folders) that dead runs of this tool left in
    ``folder``; those of live runs, and staging folders a pending manifest still needs, stay."""
    folder = Path(folder)
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    found = manifests(folder)
    needed = {m.get("staging") for _, m in found if m.get("state") == "publishing"}
    ours = {rel for _, m in found for rel in m["files"]}
    for n in names:
        if n in needed or not is_stale_temporary(n, ours):
            continue
        p = folder / n
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(n)
        except OSError:
            pass
    return removed


def _finish(folder: Path, name: str, m: dict) -> None:
    """Roll a committed manifest forward: move what is still staged, remove the old leftovers."""
    staging = folder / str(m.get("staging", ""))
    for rel in m["files"]:
        src, dst = staging / rel, folder / rel
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.replace(src, dst)
            except FileNotFoundError:  # moved meanwhile by another process finishing the same set
                if not dst.is_file():
                    raise
    for rel in m.get("remove", []):
        _unlink(folder / rel)
        _prune_empty(folder, (folder / rel).parent)
    for rel, e in m["files"].items():
        with contextlib.suppress(OSError):
            e["mtime_ns"] = (folder / rel).stat().st_mtime_ns
    done = {k: v for k, v in m.items() if k not in ("staging", "remove")}
    done["state"] = "complete"
    _write_manifest(folder, name, done)
    if m.get("staging") and staging.is_dir():
        shutil.rmtree(staging, ignore_errors=True)


def _prune_empty(top: Path, d: Path) -> None:
    while d != top and top in d.parents:
        try:
            d.rmdir()
        except OSError:
            return
        d = d.parent


def _write_manifest(folder: Path, name: str, m: dict) -> None:
    path = manifest_path(folder, name)
    tmp = temp_name(path)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(m, f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    fsync_dir(folder)


def recover(folder) -> list:
    """Finish the publishes that a killed run committed in ``folder`` and remove dead runs' temporaries.

    Returns the names of the sets finished. Quiet where the folder cannot be written (read-only media):
    a reader then sees the state as it is, which :func:`verify` reports.
    """
    folder = Path(folder)
    done = []
    for name, m in manifests(folder):
        if m.get("state") == "publishing" and _abandoned(manifest_path(folder, name), m):
            try:
                with deferred_interrupts():
                    _finish(folder, name, m)
                done.append(name)
            except OSError:
                pass
    clean_temporaries(folder)
    return done


def _abandoned(path: Path, m: dict) -> bool:
    """Whether the run that committed manifest ``m`` is gone: a dead process of this host, or (another
    host's, whose processes cannot be seen from here) committed over a minute ago, while its renames
    take milliseconds."""
    t = _TEMP.match(str(m.get("staging", "")))
    if t and t["host"] == _HOST:
        return int(t["pid"]) != os.getpid() and not _alive(int(t["pid"]))
    try:
        return time.time() - path.stat().st_mtime > 60
    except OSError:
        return False


def settle(path) -> None:
    """:func:`recover` the folder of an input (the file's folder, or the folder itself)."""
    p = Path(path)
    recover(p if p.is_dir() else p.parent)


@contextlib.contextmanager
def output_set(folder, name: str, *, named=(), inputs=(), fsync: bool = True):
    """Stage the files of set ``name`` and publish them into ``folder`` as one (see the module's text).

    Parameters
    ----------
    folder : path
        The destination folder (made, with the umask's mode, when missing).
    name : str
        The set's name; its manifest is ``folder/.<name>.btfset.json``.
    named : iterable of str
        Member paths (relative to ``folder``) the user named on the command line: a file there that
        this tool did not write may be replaced, as the user asked.
    inputs : iterable of paths
        The step's inputs: a member that is one of them is refused.

    Yields
    ------
    Path
        An empty staging folder on the same file system; write the members there under their final
        relative paths (subfolders allowed).

    Raises
    ------
    BTFValueError
        A member's path holds a file this tool did not write, or one of the inputs.
    BTFWriteError
        Writing failed (a full disk): the staging folder is removed and nothing is published.
    """
    folder = Path(folder)
    created = []
    try:
        p = folder
        while not p.exists():
            created.append(p)
            p = p.parent
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(folder, e) from None
    recover(folder)
    _clean_legacy_siblings(folder)
    staging = folder / f".{name}.staging-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    committed = False
    try:
        try:
            staging.mkdir()
            yield staging
            members = _files_under(staging, skip_ours=False)
            prev = read_manifest(folder, name) or {"files": {}}
            _check_members(folder, name, members, prev, set(named), inputs)
            files = {}
            for rel in members:
                p = staging / rel
                if fsync:
                    fsync_file(p)
                files[rel] = {"bytes": p.stat().st_size, "sha256": sha256(p)}
            remove = [rel for rel, e in prev["files"].items()
                      if rel not in files and _owned(folder / rel, e)]
            from . import __version__
            m = {"format": FORMAT, "version": VERSION, "name": name, "tool": __version__,
                 "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "state": "publishing",
                 "staging": staging.name, "files": files, "remove": remove}
            with deferred_interrupts():
                _write_manifest(folder, name, m)
                committed = True
                _finish(folder, name, m)
            clean_temporaries(folder)  # an earlier version's temporaries of the members just recorded
        except BTFError as e:
            if committed or str(staging) not in str(e):
                raise
            raise _unstaged(e, staging, folder) from None
        except OSError as e:
            if committed:
                raise
            where = Path(e.filename) if getattr(e, "filename", None) else folder
            if staging in where.parents:
                where = folder / where.relative_to(staging)
            raise write_error(where, e) from None
    except BaseException:
        if not committed:
            shutil.rmtree(staging, ignore_errors=True)
            for p in created:  # folders made for this set and still empty
                with contextlib.suppress(OSError):
                    p.rmdir()
        raise


def _unstaged(e: BTFError, staging: Path, folder: Path) -> BTFError:
    """The same error naming the member's final path instead of its staging path (and temporary)."""
    text = re.sub(rf"{re.escape(str(staging))}/(?:[^\s:]*/)?\.([^\s/:]+?)\.tmp-[A-Za-z0-9]+-\d+-\d+(\.[^\s/:]*)?",
                  lambda m: f"{staging}/{m[1]}{m[2] or ''}", str(e))
    text = text.replace(str(staging), str(folder))
    try:
        return type(e)(text)
    except TypeError:
        return BTFWriteError(text)


def _clean_legacy_siblings(folder: Path) -> None:
    """Remove what the folder-swapping writer of earlier versions left beside ``folder`` when killed:
    ``.<name>.tmpXXXXXXXX/`` (tempfile's) and ``.<name>.old<pid>/`` of dead processes."""
    pat = re.compile(rf"^\.{re.escape(folder.name)}\.(tmp[a-z0-9_]{{8}}|old(\d+))$")
    with contextlib.suppress(OSError):
        for n in os.listdir(folder.parent):
            m = pat.match(n)
            if m and (folder.parent / n).is_dir() and not (m[2] and _alive(int(m[2]))):
                shutil.rmtree(folder.parent / n, ignore_errors=True)


def _check_members(folder: Path, name: str, members, prev: dict, named: set, inputs) -> None:
    mpath = manifest_path(folder, name)
    ins = []
    for q in inputs or ():
        with contextlib.suppress(OSError):
            ins.append(Path(q).resolve())
    for rel in members:
        dst = folder / rel
        if any(dst.resolve() == q for q in ins):
            raise BTFValueError(f"{dst}: it is an input of this step; write the output elsewhere")
        if dst.is_dir():
            raise BTFValueError(f"{dst}: a folder where the output file {rel} goes; move it away")
        if not dst.exists() and not dst.is_symlink():
            continue
        if rel in named:
            continue
        e = prev["files"].get(rel)
        if e is not None and _owned(dst, e):
            continue
        why = ("changed since this tool wrote it" if e is not None else
               f"not written by this tool (no record of it in {mpath.name})")
        raise BTFValueError(f"{dst}: exists and was {why}; move it away or choose another output, "
                            "nothing was written")


def adopt(folder, name: str, members) -> None:
    """Record files this tool has just written in ``folder`` (e.g. by Blender) as set ``name``."""
    folder = Path(folder)
    files = {}
    for rel in members:
        p = folder / rel
        st = p.stat()
        files[Path(rel).as_posix()] = {"bytes": st.st_size, "sha256": sha256(p), "mtime_ns": st.st_mtime_ns}
    from . import __version__
    _write_manifest(folder, name, {"format": FORMAT, "version": VERSION, "name": name, "tool": __version__,
                                   "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "state": "complete",
                                   "files": files})


__all__ = ["BTFWriteError", "SetState", "adopt", "atomic_file", "clean_temporaries", "deferred_interrupts",
           "foreign_files", "is_temporary", "manifests", "output_set", "owned_files", "read_manifest", "recover",
           "settle", "verify", "write_error"]
