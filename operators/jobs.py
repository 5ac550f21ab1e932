"""Running core work off the main thread, with progress and cooperative cancel.

The pattern (Blender's own extensions add-on, ``bl_pkg``): the operator gathers on the main
thread, a :class:`Job` runs the pure-core part in a ``threading.Thread`` (numpy and embreex
release the GIL), a modal timer polls :attr:`Job.fraction` / :attr:`Job.status`, ``Esc`` sets
:attr:`Job.cancel` (a ``threading.Event`` the core checks between steps, raising
:class:`core.settings.Cancelled`), and the result is written back on the main thread in one
step. Nothing in this module's worker side touches ``bpy``.

In background mode (``blender -b``, the bpy module, the CLI) :func:`run_sync` runs the same
function on the calling thread; Ctrl-C sets the cancel event instead of killing the process.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
import traceback

from ..core.settings import stage_spans

#: The job currently running in this Blender session (one at a time).
current = None


class Progress:
    """Maps the phases of one operation onto a single 0..1 bar.

    ``weights`` is a list of (phase, weight); a core ``progress(phase, fraction)`` callback for a
    phase moves the bar within that phase's share. Unknown phases keep the bar where it is and
    only change the status text.
    """

    def __init__(self, weights, sink=None):
        self.start, self.share = stage_spans(weights)
        self.fraction = 0.0
        self.status = ""
        self.sink = sink
        self._current = None

    def phase(self, name: str):
        """A ``progress(sub_phase, fraction)`` callback for the named phase."""
        def cb(sub: str, fraction: float):
            self.update(name, sub, fraction)
        return cb

    def update(self, name: str, sub: str, fraction: float):
        f = min(max(float(fraction), 0.0), 1.0)
        if name in self.start:
            self.fraction = max(self.fraction, self.start[name] + self.share[name] * f)
        label = name if not sub or sub == name else f"{name}: {sub}"
        self.status = f"{label} {100 * f:.0f}%"
        if self.sink is not None:
            self.sink(self.fraction, self.status)


class Job:
    """``fn(progress, cancel)`` run in a worker thread; poll :attr:`done`."""

    def __init__(self, fn, progress: Progress):
        self.fn = fn
        self.progress = progress
        self.cancel = threading.Event()
        self.result = None
        self.error = None
        self.error_traceback = ""
        self.done = False
        self.started = None
        self._thread = None

    @property
    def fraction(self) -> float:
        return self.progress.fraction

    @property
    def status(self) -> str:
        return self.progress.status

    def _run(self):
        try:
            self.result = self.fn(self.progress, self.cancel)
        except BaseException as e:  # reported on the main thread, never raised in the worker
            self.error = e
            self.error_traceback = traceback.format_exc()
        finally:
            self.done = True

    def start(self) -> "Job":
        global current
        self.started = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="radiosity-job", daemon=True)
        current = self
        self._thread.start()
        return self

    def join(self, timeout=None):
        if self._thread is not None:
            self._thread.join(timeout)

    def finish(self):
        """Forget this job as the current one (main thread, after :attr:`done`)."""
        global current
        if current is self:
            current = None


def is_running() -> bool:
    return current is not None and not current.done


class _SigintCancels:
    """While active, Ctrl-C sets ``cancel`` instead of raising KeyboardInterrupt."""

    def __init__(self, cancel):
        self.cancel = cancel
        self.old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            try:
                self.old = signal.signal(signal.SIGINT, lambda *_: self.cancel.set())
            except (ValueError, OSError):
                self.old = None
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        return False


def run_sync(fn, progress: Progress, cancel=None):
    """Run ``fn(progress, cancel)`` on this thread (background mode); Ctrl-C cancels."""
    cancel = cancel if cancel is not None else threading.Event()
    with _SigintCancels(cancel):
        return fn(progress, cancel)


def printing_sink(prefix="Radiosity", stream=None, step=0.1):
    """A progress sink that prints a line whenever the phase changes or the bar moves by ``step``."""
    state = {"last": -1.0, "status": None}

    def sink(fraction, status):
        phase = status.rsplit(" ", 1)[0]
        if phase != state["status"] or fraction - state["last"] >= step or fraction >= 1.0 > state["last"]:
            state["last"] = fraction
            state["status"] = phase
            print(f"{prefix}: {100 * fraction:5.1f}% {status}", file=stream or sys.stdout,
                  flush=True)
    return sink
