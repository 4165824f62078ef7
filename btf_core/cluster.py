"""Run the heavy steps on a Dask cluster (``--scheduler ADDRESS`` / ``--workers N``; docs/cluster.md).

Two kinds of work go to a cluster, and nothing else changes:

* **the bands of one extrapolation** (:func:`band_runner`): the search index over the sample is built
  once here and scattered to every worker; each band of the target is a task that reads its rows of
  the prepared scans from the shared path and returns its rows of the index map, the distance map
  (and, when blending, the eigentexture rows). This process assembles them and writes the output
  with the same streaming and atomic rename as a local run, so the files are the same bytes;
* **the materials of a library build** (:func:`material_runner`): each material's core part
  (prepare, extrapolate, fit) is one task, which publishes its folder in the library as a local build
  does (staged, then renamed); the manifest, the catalogs and the Blender part stay here.

Faults: a worker that dies mid-task (killed, out of memory) is noticed by the scheduler, and its
tasks run again on another worker (``distributed.scheduler.allowed-failures`` deaths, default 3,
then the task fails). Band tasks are also retried twice on any error (``retries``): they are pure.
A material that fails for a reason of its own (a bad input) is caught inside its task and reported
as that material's failure, as in a local build, without retries. A killed material task leaves a
staging folder named after its host and process, which the next publish into that folder removes.

Cancel (``cancel()`` returning True): a material task polls a Dask ``Event`` through the same
``cancel`` hook the local steps use, stops at its next check, and leaves nothing published; the
client waits for the running tasks to stop before it returns. Band tasks write nothing; they are
cancelled.

Dask is optional (``pip install 'btf-tool[cluster]'``; pinned in requirements.lock): without it, the
options give a clear error and everything else runs as before.
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
import warnings

from .errors import BTFCancelled, BTFValueError

POLL_S = 0.2        # how often the client looks at cancel() while it waits for tasks
EVENT_POLL_S = 0.5  # how often a task asks the scheduler whether the build was cancelled
BAND_RETRIES = 2
STOP_WAIT_S = 120.0  # how long a cancel waits for running material tasks to clean up
CONNECT_TIMEOUT = "15s"


def _distributed():
    try:
        import distributed
    except ImportError:
        raise BTFValueError("--scheduler and --workers need Dask's distributed scheduler, which is not installed; "
                            "expected it installed with the tool: pip install 'btf-tool[cluster]' (or dask and "
                            "distributed)") from None
    return distributed


@contextlib.contextmanager
def session(scheduler: str | None = None, workers: int | None = None, *, log=None):
    """A Dask client for the options, or None for a local run (neither given).

    scheduler : address of a running ``dask.distributed`` scheduler, e.g. ``tcp://host:8786``.
    workers : start a local cluster of this many worker processes (one thread each) on this machine,
        closed again on exit.

    Example
    -------
    >>> with session() as client:
    ...     client is None
    True
    """
    if scheduler is None and workers is None:
        yield None
        return
    from .params import ClusterOptions
    ClusterOptions(scheduler, workers).validate()
    dist = _distributed()
    if workers is not None:
        n = int(workers)
        import logging

        import dask
        # Dask's nannies set MALLOC_TRIM_THRESHOLD_ for their workers, which turns off glibc's
        # adaptive mmap threshold: every large numpy temporary then costs page faults (a fit 4x
        # slower, 12 of its 20 s in the kernel). They also export their settings into this process,
        # where later subprocesses (the library's Blender part) would inherit them.
        environ = dict(os.environ)
        try:
            # One task at a time per worker; its search may use the worker's share of the cores.
            share = str(max(1, (os.cpu_count() or 1) // n))
            with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                                  "distributed.nanny.environ.BTF_WORKER_THREADS": share}), \
                    warnings.catch_warnings():
                # with the dashboard off, its port is still tried and a second cluster warns of it
                warnings.filterwarnings("ignore", message="Port .* is already in use")
                cluster = dist.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=None, silence_logs=logging.ERROR)
            try:
                with dist.Client(cluster) as client:
                    if log is not None:
                        log(f"local cluster: {n} worker processes at {cluster.scheduler_address}")
                    yield client
            finally:
                cluster.close()
        finally:
            os.environ.clear()
            os.environ.update(environ)
        return
    try:
        client = dist.Client(str(scheduler), timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as e:
        raise BTFValueError(f"--scheduler {scheduler}: no Dask scheduler answered ({e}); expected the address of a "
                            "running scheduler, e.g. tcp://host:8786 (dask scheduler prints it)") from None
    with client:
        if log is not None:
            log(f"cluster: {len(client.scheduler_info().get('workers', {}))} workers at {scheduler}")
        yield client


def check_visible(client, paths) -> None:
    """Refuse paths that a worker cannot see (inputs and outputs must lie on a shared path)."""
    paths = [os.path.abspath(os.fspath(p)) for p in paths]
    seen = client.run(_visible, paths)
    for worker, flags in seen.items():
        for p, ok in zip(paths, flags):
            if not ok:
                raise BTFValueError(f"{p}: not visible to the cluster's worker {worker}; expected inputs and outputs "
                                    "on a path that every worker sees (a shared file system mounted at the same "
                                    "path)")


def _visible(paths) -> list:
    return [os.path.exists(p) for p in paths]


def _collect(client, futures, cancel, *, on_cancel=None, raise_errors: bool = True):
    """Yield ``(future, result, error)`` as the futures finish. A task's error is raised here (the
    others are cancelled), or with ``raise_errors=False`` yielded as ``error``; :class:`BTFCancelled`
    is raised when ``cancel()`` says so. However it ends early, ``on_cancel(pending futures)`` runs
    first."""
    dist = _distributed()
    pending = set(futures)
    try:
        while pending:
            if cancel is not None and cancel():
                raise BTFCancelled("cancelled; the cluster's tasks were stopped")
            try:
                done, _ = dist.wait(list(pending), timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:
                continue
            for f in done:
                pending.discard(f)
                if raise_errors or f.status != "error":
                    yield f, f.result(), None
                else:
                    yield f, None, f.exception()
                f.release()
    except BaseException:
        # a cancel, Ctrl-C, a task's error or the caller giving up: the running tasks are stopped
        # (and clean up) before this returns, not left to finish and publish
        if pending and on_cancel is not None:
            on_cancel(pending)
        raise
    finally:
        if pending:
            client.cancel(list(pending), force=True)


# ---- the bands of an extrapolation --------------------------------------------------------------

def _worker_threads() -> int:
    """Threads a task's search may use: the local cluster's share of the cores per worker
    (``BTF_WORKER_THREADS``, set by :func:`session`), else the worker's own thread count."""
    given = os.environ.get("BTF_WORKER_THREADS", "")
    if given.isdigit() and int(given) > 0:
        return int(given)
    from distributed import get_worker
    w = get_worker()
    return int(getattr(getattr(w, "state", w), "nthreads", 1) or 1)


def _band_from_folder(work, folder, y0, y1):
    from .prepare.pipeline import open_scanset
    work.index.use_threads(_worker_threads())  # its share of the cores: the others are other workers'
    with open_scanset(folder) as s:
        return work.run(s.rows(*work.halo(y0, y1)), y0, y1)


def _band_from_rows(work, ims, y0, y1):
    work.index.use_threads(_worker_threads())
    return work.run(ims, y0, y1)


def band_runner(client, *, cancel=None, log=None):
    """The ``bands`` of :func:`btf_core.extrapolate.engine.extrapolate` on ``client``'s cluster.

    A scan set opened from a folder is read by the workers from that folder (which they must see);
    one held in memory is sent to them band by band.
    """
    def run(work, scans, ranges):
        folder = getattr(scans, "folder", None)
        if folder is not None:
            check_visible(client, [folder])
        t0 = time.perf_counter()
        shared = client.scatter(work, broadcast=True, hash=False)
        if log is not None:
            log(f"search index scattered to the cluster's workers in {time.perf_counter() - t0:.1f} s")
        if folder is not None:
            futures = [client.submit(_band_from_folder, shared, str(folder), y0, y1, pure=False,
                                     retries=BAND_RETRIES) for y0, y1 in ranges]
        else:
            futures = [client.submit(_band_from_rows, shared, scans.rows(*work.halo(y0, y1)), y0, y1, pure=False,
                                     retries=BAND_RETRIES) for y0, y1 in ranges]
        try:
            for _, result, _ in _collect(client, futures, cancel):
                yield result
        finally:
            client.cancel([shared], force=True)
    return run


# ---- the materials of a library build -----------------------------------------------------------

def _event_cancel(name: str):
    """A ``cancel()`` for a task: whether the client set the Event ``name`` (asked at most every
    EVENT_POLL_S seconds: each question is a round trip to the scheduler)."""
    from distributed import Event
    ev = Event(name)
    state = {"t": 0.0, "set": False}

    def cancelled() -> bool:
        now = time.monotonic()
        if now - state["t"] >= EVENT_POLL_S:
            state["t"], state["set"] = now, bool(ev.is_set())
        return state["set"]
    return cancelled


def _material_task(build, entry, library_dir, event_name):
    """One material's core part on a worker, ``build(entry, library_dir, cancel=, log=)`` returning
    ``(status, record or message, seconds)`` (the material's own failure caught, as in a local
    build, so it is not retried); returns that with the log lines before the seconds."""
    lines = []
    t0 = time.perf_counter()
    try:
        status, value, seconds = build(entry, library_dir, cancel=_event_cancel(event_name), log=lines.append)
    except BTFCancelled:
        # a result, not an error: an error is logged by the worker with its traceback, under the
        # client's one line of an interrupt
        return "cancelled", None, lines, time.perf_counter() - t0
    return status, value, lines, seconds


def material_runner(client, build, *, cancel=None):
    """Run ``build`` (:func:`btf_core.workflow.library_material_outcome`, a module-level function: the
    workers import it by name) for many entries on ``client``'s cluster.

    Returns ``run(entries, library_dir)``, which yields ``(entry, status, record or message, lines,
    seconds)`` as the materials finish, in any order.
    """
    dist = _distributed()

    def run(entries, library_dir):
        entries = list(entries)
        paths = [library_dir]
        for e in entries:
            for v in e.inputs.values():
                paths += [v] if isinstance(v, (str, os.PathLike)) else list(v or ())
        check_visible(client, paths)
        event_name = f"btf-library-cancel-{uuid.uuid4().hex}"
        event = dist.Event(event_name, client=client)
        futures = {client.submit(_material_task, build, e, str(library_dir), event_name, pure=False): e
                   for e in entries}

        def stop(pending):
            # the running tasks see the event at their next check and remove what they staged
            event.set()
            try:
                dist.wait(list(pending), timeout=STOP_WAIT_S)
            except TimeoutError:
                pass

        for f, result, error in _collect(client, list(futures), cancel, on_cancel=stop, raise_errors=False):
            if error is not None:
                if isinstance(error, BTFCancelled):
                    raise error
                # the task itself catches the material's errors: this is the cluster giving up on it
                # (its worker died allowed-failures times: KilledWorker)
                yield futures[f], "failed", f"on the cluster: {type(error).__name__}: {error}", [], 0.0
                continue
            status, value, lines, seconds = result
            if status == "cancelled":
                raise BTFCancelled("cancelled; the cluster's tasks were stopped")
            yield futures[f], status, value, lines, seconds
    return run
