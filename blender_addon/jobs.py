"""Long steps off Blender's main thread: a worker thread per job, polled by a modal operator's timer.

No ``bpy`` here (and none may be used from a worker): a job runs a ``btf_core`` function that takes
plain paths and numbers plus ``progress(done, total)`` and ``cancel()`` callbacks, and hands back its
result object. The main thread polls :meth:`Job.poll` on each timer tick and writes results into
Blender data itself, once, at the end (see ``operators.py``). numpy and scipy release the GIL in their
heavy loops, so the UI stays responsive while a job computes.

A cancelled job stops at its next progress call (the core calls it at least once per band of rows, a
fraction of a second) and raises ``BTFCancelled``; the core's writers work on temporary names, so
nothing partial is left behind. The operator returns at once on Esc; the thread, if it is still inside
a numpy call, ends on its own shortly after and is joined when the add-on unregisters.
"""

from __future__ import annotations

import threading
import time
import traceback

RUNNING, DONE, FAILED, CANCELLED = "running", "done", "failed", "cancelled"


class Job:
    """One call of ``fn(**kwargs, progress=, cancel=)``, in a worker thread or blocking.

    Attributes read by the main thread (never written by it except through :meth:`cancel`):
    ``status`` (running, done, failed, cancelled), ``fraction`` (0-1), ``message``, ``result`` (what
    ``fn`` returned), ``error`` (the message of a failure), ``details`` (its traceback, for the console),
    ``started`` / ``seconds``.
    """

    def __init__(self, name: str, fn, kwargs: dict | None = None, *, label: str | None = None):
        self.name = name
        self.label = label or name
        self.fn = fn
        self.kwargs = dict(kwargs or {})
        self.status = RUNNING
        self.fraction = 0.0
        self.message = "starting"
        self.result = None
        self.error = ""
        self.details = ""
        self.started = None
        self.seconds = 0.0
        self._cancel = threading.Event()
        self._thread = None
        self.on_progress = None  # optional callable(job) for the blocking driver (console progress)

    # -- callbacks handed to the core ----------------------------------------------------------
    def _progress(self, done, total):
        if self._cancel.is_set():  # every core function that reports progress becomes cancellable
            from ._core import core
            raise core("errors").BTFCancelled(f"{self.label} cancelled")
        self.fraction = float(done) / float(total) if total else 0.0
        self.message = f"{self.label}: {100.0 * self.fraction:.0f}%"
        if self.on_progress is not None:
            self.on_progress(self)

    def _cancelled(self) -> bool:
        return self._cancel.is_set()

    def _run(self):
        from ._core import core
        errors = core("errors")
        self.started = time.monotonic()
        try:
            if self._cancel.is_set():
                raise errors.BTFCancelled(f"{self.label} cancelled")
            self.result = self.fn(**self.kwargs, progress=self._progress, cancel=self._cancelled)
            self.fraction, self.message, self.status = 1.0, f"{self.label}: done", DONE
        except errors.BTFCancelled:
            self.message, self.status = f"{self.label}: cancelled", CANCELLED
        except errors.BTFError as e:  # the core's own, readable message
            self.error, self.message, self.status = str(e), f"{self.label}: failed", FAILED
        except Exception as e:  # a bug or an unexpected library error: keep the traceback for the console
            self.error = f"{type(e).__name__}: {e}"
            self.details = traceback.format_exc()
            self.message, self.status = f"{self.label}: failed", FAILED
        finally:
            self.seconds = time.monotonic() - self.started

    # -- drivers -------------------------------------------------------------------------------
    def start(self) -> "Job":
        """Run in a daemon worker thread (the modal operator's path)."""
        self._thread = threading.Thread(target=self._run, name=f"btf-{self.name}", daemon=True)
        self._thread.start()
        return self

    def run_blocking(self) -> "Job":
        """Run in the calling thread (background mode and scripts)."""
        self._run()
        return self

    def poll(self) -> str:
        return self.status

    @property
    def running(self) -> bool:
        return self.status == RUNNING

    def cancel(self):
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the worker; True when it has ended."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return not self.running


# The jobs of this session, by name: what the panel shows and what unregister and file loading cancel.
_jobs: dict[str, Job] = {}


def submit(job: Job, *, blocking: bool) -> Job:
    """Register ``job`` as the current job of its name and run it (refusing if one is still running)."""
    old = _jobs.get(job.name)
    if old is not None and old.running:
        raise RuntimeError(f"{job.label} is already running; cancel it first")
    _jobs[job.name] = job
    return job.run_blocking() if blocking else job.start()


def get(name: str) -> Job | None:
    return _jobs.get(name)


def running() -> list[Job]:
    return [j for j in _jobs.values() if j.running]


def cancel_all(wait: float = 2.0) -> list[Job]:
    """Cancel every running job and wait up to ``wait`` seconds in all for the workers to end."""
    jobs = running()
    for j in jobs:
        j.cancel()
    deadline = time.monotonic() + wait
    for j in jobs:
        j.join(max(0.0, deadline - time.monotonic()))
    return jobs


def clear():
    """Forget finished jobs (after a file load: their results belong to the old file)."""
    for name in [n for n, j in _jobs.items() if not j.running]:
        del _jobs[name]
