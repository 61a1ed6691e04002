"""Background work of the studio: one job at a time, progress readable at any moment, cancel between iterations.

A job runs in a worker thread. The optimisation loops call :meth:`Deformer.step <warpcage.optimize.Deformer.step>`
one iteration at a time (the same steps as ``warpcage deform``), read the history every few iterations for the
loss and IoU curves, render the current cage every few seconds as a preview, and stop at the next iteration
boundary once :meth:`Job.cancel` is called. Every Warp call of a job holds the session's device lock for one
iteration at most, so the page's renders interleave with a running job.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import sys
import threading
import time
import traceback
from typing import Any, Callable, Iterator

import numpy as np

from ..deformation import tangle_summary
from ..errors import WarpcageError, failure_line
from ..optimize import Deformer, OptimizationResult

__all__ = ["Job", "JobRunner", "JobBusyError", "JobCancelled", "optimize_with_progress"]

_ids = itertools.count(1)


class JobBusyError(WarpcageError):
    """Another job of this project is still running (one at a time)."""


class JobCancelled(Exception):
    """Raised inside a job's work when its cancel was requested (ends it as ``cancelled``)."""


@dataclasses.dataclass
class Job:
    """One background job and its progress.

    Attributes:
        kind: ``"deform"``, ``"animate"`` or ``"cage"``.
        id: Increasing job number of this server.
        status: ``"running"``, ``"done"``, ``"cancelled"`` or ``"error"``.
        iteration: Iterations done in the current optimisation.
        iterations: Iterations asked for (0 for a job without iterations).
        loss: Total loss per iteration read so far.
        iou: Silhouette IoU (threshold 0.5) per iteration read so far.
        stage: What the job is doing now, one line ("binding the cage", "key 12: iteration 40/200").
        error: The one-line error of a failed job, else None.
        result: What a finished job reports (metrics, files), JSON-ready.
        preview: The latest PNG of the current cage's render from the sketch view, or None.
        preview_version: Increases with every new preview.
    """

    kind: str
    id: int = dataclasses.field(default_factory=lambda: next(_ids))
    status: str = "running"
    iteration: int = 0
    iterations: int = 0
    loss: list[float] = dataclasses.field(default_factory=list)
    iou: list[float] = dataclasses.field(default_factory=list)
    stage: str = ""
    error: str | None = None
    result: dict[str, Any] = dataclasses.field(default_factory=dict)
    preview: bytes | None = None
    preview_version: int = 0
    started: float = dataclasses.field(default_factory=time.time)
    finished: float | None = None
    _cancel: threading.Event = dataclasses.field(default_factory=threading.Event, repr=False)

    def cancel(self) -> None:
        """Ask the job to stop at the next iteration boundary."""
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        """Whether :meth:`cancel` was called."""
        return self._cancel.is_set()

    def check_cancel(self) -> None:
        """Raise :class:`JobCancelled` when a cancel was requested."""
        if self._cancel.is_set():
            raise JobCancelled()

    def snapshot(self) -> dict[str, Any]:
        """The job as JSON-ready data (curves included; the preview as its version number)."""
        return {
            "id": self.id,
            "kind": self.kind,
            "status": self.status,
            "iteration": self.iteration,
            "iterations": self.iterations,
            "loss": self.loss,
            "iou": self.iou,
            "stage": self.stage,
            "error": self.error,
            "result": self.result,
            "preview_version": self.preview_version,
            "seconds": (self.finished or time.time()) - self.started,
        }


class JobRunner:
    """Runs one job at a time in a worker thread."""

    def __init__(self) -> None:
        self.current: Job | None = None
        self._guard = threading.RLock()  # held by reserved() and start(): no job starts while an edit runs
        self._thread: threading.Thread | None = None

    def check_free(self) -> None:
        """Raise :class:`JobBusyError` while a job is running (before a request changes anything for a new one)."""
        current = self.current
        if current is not None and current.status == "running":
            raise JobBusyError(f"a {current.kind} job is running; cancel it or wait for it to finish")

    @contextlib.contextmanager
    def reserved(self) -> Iterator[None]:
        """Run the block while no job runs, and keep any from starting until it ends: an edit of a job's inputs
        (or a job's own set-up before :meth:`start`, which may be called inside) cannot interleave with a job.

        Raises:
            JobBusyError: a job is running.
        """
        with self._guard:
            self.check_free()
            yield

    def start(self, kind: str, work: Callable[[Job], dict[str, Any]]) -> Job:
        """Start ``work(job)`` in a thread; its returned dict becomes ``job.result``.

        Raises:
            JobBusyError: a job is still running.
        """
        with self._guard:
            self.check_free()
            job = Job(kind)
            self.current = job
            self._thread = threading.Thread(target=self._run, args=(job, work), name=f"studio-{kind}", daemon=True)
            self._thread.start()
        return job

    @staticmethod
    def _run(job: Job, work: Callable[[Job], dict[str, Any]]) -> None:
        try:
            job.result = {**job.result, **work(job)}
            job.status, job.stage = "done", "finished"
        except JobCancelled:
            job.status, job.stage = "cancelled", "cancelled; nothing written"
        except Exception as exc:  # noqa: BLE001 - every failure is one line on the page
            job.error = failure_line(exc)
            job.status = "error"
            if not isinstance(exc, (WarpcageError, MemoryError, RecursionError, OSError)):  # a bug: show the traceback
                traceback.print_exception(exc, file=sys.stderr)
        finally:
            job.finished = time.time()

    def wait(self, timeout: float | None = None) -> None:
        """Wait for the current job's thread (tests and shutdown)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)


def optimize_with_progress(
    deformer: Deformer,
    iterations: int,
    job: Job,
    *,
    lock: threading.RLock,
    preview: Callable[[Deformer], bytes] | None = None,
    check_every: int = 5,
    preview_seconds: float = 1.0,
    label: str = "",
) -> OptimizationResult:
    """Run ``deformer`` for ``iterations`` steps (:meth:`Deformer.run` without the plateau stop), reporting into
    ``job``.

    Every ``check_every`` iterations the history is read (the curves), and at most every ``preview_seconds`` a
    preview of the current cage is rendered by ``preview``. Each step holds ``lock``.

    Raises:
        JobCancelled: the job was cancelled (checked before every iteration); nothing is returned then.
    """
    job.iteration, job.iterations, job.loss, job.iou = 0, iterations, [], []
    last_preview = time.perf_counter()

    def on_step(done: int, history: np.ndarray | None) -> None:
        nonlocal last_preview
        if history is not None:
            job.loss = [float(v) for v in history[0, :done]]
            job.iou = [float(v) for v in history[2, :done]]
        job.iteration = done
        job.stage = f"{label}iteration {done}/{iterations}" if done < iterations else f"{label}deforming every splat"
        if preview is not None and done < iterations and time.perf_counter() - last_preview >= preview_seconds:
            with lock:
                job.preview = preview(deformer)
            job.preview_version += 1
            last_preview = time.perf_counter()
        job.check_cancel()

    job.check_cancel()
    result = deformer.run(iterations, patience=0, check_every=check_every, progress=False, on_step=on_step, lock=lock)
    job.check_cancel()  # a cancel during the final deformation of every splat still writes nothing
    tangle = tangle_summary(
        result.rest_cage_vertices,
        result.faces,
        result.cage_vertices,
        num_inverted=int(result.metrics["inverted_splats"]),
        num_splats=int(result.metrics["n_gaussians_deformed"]),
    )
    if tangle is not None:
        job.result["warning"] = tangle
    return result
