"""Where key solves run: in this process, in a local pool of processes, or on a Ray cluster — one interface.

An :class:`Executor` takes many :class:`~warpcage.solve.KeySolve` specs and the
:class:`~warpcage.solve.SceneInputs` they name, runs each as a task (:func:`~warpcage.solve.solve_key` unless
told otherwise) and yields a :class:`TaskOutcome` per spec *as it finishes*: the result, or the error of its last
attempt, named by the key. A task that raises anything but a :class:`~warpcage.errors.WarpcageError` (an input
error, the same on every attempt) is tried again, at most ``retries`` more times; one key's failure never stops
the others.

* :class:`LocalExecutor` (``local``): one after another in this process (keys of a shot share one rig).
* :class:`ProcessExecutor` (``processes``): a pool of spawned processes, one per device (``cuda:0``,
  ``cuda:1``, ...; on the CPU one per core, Warp's CPU kernels being single-threaded); the scenes travel to
  each worker once, when it starts.
* :class:`RayExecutor` (``ray``): tasks on a Ray cluster (``ray://ADDRESS``, or a local one started for the
  run); each asks for one GPU on CUDA and one CPU otherwise; every scene goes into the object store once
  (``ray.put``) and tasks get it by reference. Ray is imported only here, when such an executor runs
  (``pip install "warpcage[ray]"``).

Results are returned, never written by a task: the driver keeps them (:class:`~warpcage.solve.KeyStore`), so a
remote worker needs no access to the driver's files.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import sys
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator, Literal, Mapping, Protocol, Sequence

from .errors import WarpcageError
from .limits import LIMITS, set_limits
from .parallel import cpu_threads
from .solve import KeyResult, KeySolve, SceneInputs, solve_key

__all__ = [
    "ExecutorName",
    "EXECUTORS",
    "Executor",
    "TaskOutcome",
    "Task",
    "LocalExecutor",
    "ProcessExecutor",
    "RayExecutor",
    "make_executor",
]

ExecutorName = Literal["local", "processes", "ray"]
#: The executor names of ``--executor``.
EXECUTORS: tuple[str, ...] = ("local", "processes", "ray")

#: A task: (spec, its scene, a device or None) → result. :func:`~warpcage.solve.solve_key` by default.
Task = Callable[[KeySolve, SceneInputs, "str | None"], KeyResult]


@dataclasses.dataclass(frozen=True)
class TaskOutcome:
    """What became of one spec.

    Attributes:
        spec: The spec.
        result: Its result, or None when every attempt failed.
        error: One line: the last attempt's error (``key shot/name: ...``), or None.
        attempts: Attempts made (1 when the first succeeded).
    """

    spec: KeySolve
    result: KeyResult | None
    error: str | None
    attempts: int

    @property
    def ok(self) -> bool:
        """True when the key was solved."""
        return self.result is not None


class Executor(Protocol):
    """Runs key solves; see the module docstring."""

    name: str
    retries: int

    def run(self, specs: Sequence[KeySolve], scenes: Mapping[str, SceneInputs]) -> Iterator[TaskOutcome]:
        """Run every spec (its scene is ``scenes[spec.scene]``); yield one outcome per spec as each finishes."""
        ...


def _check_retries(retries: int) -> int:
    if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 100:
        raise WarpcageError(f"retries must be an integer in [0, 100], got {retries!r}")
    return retries


def _retryable(exc: BaseException) -> bool:
    """Another attempt may succeed: anything but an input error (which would fail the same way again)."""
    return not isinstance(exc, WarpcageError)


def _describe(spec: KeySolve, exc: BaseException | str) -> str:
    text = (
        exc
        if isinstance(exc, str)
        else (str(exc) if isinstance(exc, WarpcageError) else f"{type(exc).__name__}: {exc}")
    )
    return f"key {spec.label}: " + " ".join(text.split())


def _scene_of(spec: KeySolve, scenes: Mapping[str, SceneInputs]) -> SceneInputs:
    if spec.scene not in scenes:
        raise WarpcageError(f"key {spec.label}: its scene {spec.scene[:12]} was not given to the executor")
    return scenes[spec.scene]


# ---------------------------------------------------------------------------------------------- local
class LocalExecutor:
    """Solve keys one after another in this process (today's behaviour of ``warpcage animate``).

    Args:
        retries: Further attempts of a task that raised (not for input errors).
        device: Warp device of every solve; None = each spec's ``device``.
        task: The task function (tests and custom solvers; default :func:`~warpcage.solve.solve_key`).
    """

    name = "local"

    def __init__(self, *, retries: int = 2, device: str | None = None, task: Task = solve_key):
        self.retries = _check_retries(retries)
        self.device = device
        self.task = task

    def run(self, specs: Sequence[KeySolve], scenes: Mapping[str, SceneInputs]) -> Iterator[TaskOutcome]:
        """Run the specs in order, yielding each outcome when it is done."""
        for spec in specs:
            scene = _scene_of(spec, scenes)
            attempts = 0
            while True:
                attempts += 1
                try:
                    result = self.task(spec, scene, self.device)
                except Exception as exc:  # noqa: BLE001 - a failed key is reported, the others go on
                    if _retryable(exc) and attempts <= self.retries:
                        continue
                    yield TaskOutcome(spec, None, _describe(spec, exc), attempts)
                    break
                yield TaskOutcome(spec, result, None, attempts)
                break


# ---------------------------------------------------------------------------------------------- processes
_WORKER: dict[str, Any] = {}  # in a pool worker: its device, scenes and task


def _quiet_warp() -> None:
    """Initialise Warp in a worker without its banner or the CUDA-driver probe's message on stderr."""
    import tempfile

    import warp as wp

    if hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_ERROR
    if hasattr(wp.config, "quiet"):  # Warp < 1.20
        wp.config.quiet = True
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _worker_start(
    devices, started, scenes: Mapping[str, SceneInputs], task: Task, limits: dict, cpu_threads: int
) -> None:
    """Pool initializer: take a device, keep the scenes, the task and the queue that names the tasks begun,
    apply the driver's limits; a CPU worker launches its kernels from ``cpu_threads`` host threads (its share of
    the cores, unless ``WARPCAGE_CPU_THREADS`` was set for the driver)."""
    set_limits(**limits)
    os.environ.setdefault("WARPCAGE_CPU_THREADS", str(cpu_threads))
    _quiet_warp()
    _WORKER.update(device=devices.get(), started=started, scenes=scenes, task=task)


def _worker_solve(index: int, spec: KeySolve) -> KeyResult:
    _WORKER["started"].put(index)  # before any work: a worker that dies was on the tasks it named and never finished
    return _WORKER["task"](spec, _scene_of(spec, _WORKER["scenes"]), _WORKER["device"])


def _failure(future: concurrent.futures.Future) -> BaseException | None:
    """What a finished task raised (None on success); a task cancelled with its broken pool counts as broken."""
    if future.cancelled():
        return BrokenProcessPool("its pool broke before it ran")
    return future.exception()


def _drain(queue) -> set[int]:
    """The task indices a queue of begun tasks holds now."""
    indices = set()
    while not queue.empty():
        indices.add(queue.get())
    return indices


class ProcessExecutor:
    """Solve keys in a pool of spawned worker processes on this machine, one per device.

    Args:
        devices: One worker per entry (``["cuda:0", "cuda:1"]``; ``"cpu"`` may repeat). None: every CUDA device
            when the specs are for CUDA, else ``workers`` CPU workers.
        workers: CPU workers when ``devices`` is None (default: the cores this process may use).
        retries: Further attempts of a task that raised (not for input errors). A worker that died counts as
            a failed attempt of the tasks that had begun and not finished (the workers name each task as they
            begin it); tasks queued behind them are submitted again without counting, and the pool starts again.
        task: The task function, a module-level callable (it is pickled by reference into the workers).
    """

    name = "processes"

    def __init__(
        self,
        *,
        devices: Sequence[str] | None = None,
        workers: int | None = None,
        retries: int = 2,
        task: Task = solve_key,
    ):
        if devices is not None and (isinstance(devices, str) or not devices):
            raise WarpcageError(f"devices must be a non-empty list of device names, got {devices!r}")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise WarpcageError(f"workers must be a positive integer, got {workers!r}")
        self.devices = None if devices is None else list(devices)
        self.workers = workers
        self.retries = _check_retries(retries)
        self.task = task

    def worker_devices(self, specs: Sequence[KeySolve]) -> list[str]:
        """The device of each worker for these specs (see ``devices``)."""
        if self.devices is not None:
            return self.devices
        if specs and specs[0].device_kind == "cuda":
            import warp as wp

            cuda = [d.alias for d in wp.get_cuda_devices()]
            if cuda:
                return cuda[: max(1, len(specs))]
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        count = self.workers or cores
        return ["cpu"] * max(1, min(count, len(specs)))

    def _pool(self, ctx, devices: list[str], started, scenes: Mapping[str, SceneInputs]):
        queue = ctx.Queue()
        for device in devices:
            queue.put(device)
        share = max(1, cpu_threads() // max(1, sum(d == "cpu" for d in devices)))  # host threads per CPU worker
        return concurrent.futures.ProcessPoolExecutor(
            max_workers=len(devices),
            mp_context=ctx,
            initializer=_worker_start,
            initargs=(queue, started, dict(scenes), self.task, dataclasses.asdict(LIMITS), share),
        )

    def run(self, specs: Sequence[KeySolve], scenes: Mapping[str, SceneInputs]) -> Iterator[TaskOutcome]:
        """Submit every spec to the pool; yield outcomes as tasks finish."""
        if not specs:
            return
        for spec in specs:
            _scene_of(spec, scenes)
        needed = {spec.scene: scenes[spec.scene] for spec in specs}
        ctx = multiprocessing.get_context("spawn")
        devices = self.worker_devices(specs)
        started = ctx.SimpleQueue()  # workers name each task as they begin it (a synchronous write)
        pool = self._pool(ctx, devices, started, needed)
        attempts = {index: 0 for index in range(len(specs))}  # attempts begun, as the workers name them
        begun: set[int] = set()  # tasks begun since they were last submitted
        index_of: dict[concurrent.futures.Future, int] = {}
        try:
            for index, spec in enumerate(specs):
                index_of[pool.submit(_worker_solve, index, spec)] = index
            while index_of:
                done, _ = concurrent.futures.wait(index_of, return_when=concurrent.futures.FIRST_COMPLETED)
                broken = any(isinstance(_failure(f), BrokenProcessPool) for f in done)
                if broken:  # a worker died: the pool is unusable and every unfinished task fails with it
                    concurrent.futures.wait(index_of)
                    pool.shutdown(wait=True)
                    done = set(index_of)
                newly = _drain(started)
                for index in newly:
                    attempts[index] += 1
                begun |= newly
                again: list[int] = []
                for future in sorted(done, key=index_of.__getitem__):
                    index = index_of.pop(future)
                    spec, exc = specs[index], _failure(future)
                    if exc is None:
                        yield TaskOutcome(spec, future.result(), None, attempts[index])
                        continue
                    if isinstance(exc, BrokenProcessPool) and index not in begun:
                        if newly:  # queued behind the task that took its worker down: not an attempt of its own
                            again.append(index)
                            continue
                        attempts[index] += 1  # the pool broke before any task began: count it against all
                    if _retryable(exc) and attempts[index] <= self.retries:
                        again.append(index)
                        continue
                    yield TaskOutcome(spec, None, _describe(spec, exc), attempts[index])
                if broken:
                    pool = self._pool(ctx, devices, started, needed)
                for index in again:
                    begun.discard(index)
                    index_of[pool.submit(_worker_solve, index, specs[index])] = index
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------------------------- ray
def _ray_solve(task: Task, spec: KeySolve, scene: SceneInputs, limits: dict) -> KeyResult:
    """The Ray task: the scene arrives from the object store (Ray resolves the reference). A CPU task holds one
    of the cluster's CPUs, so it launches its kernels from one host thread."""
    set_limits(**limits)
    _quiet_warp()
    device = "cuda:0" if spec.device_kind == "cuda" else "cpu"  # Ray gives the task its GPU as CUDA device 0
    if device == "cpu":
        os.environ["WARPCAGE_CPU_THREADS"] = "1"
    return task(spec, scene, device)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise WarpcageError('the ray executor needs Ray: pip install "warpcage[ray]"') from None
    return ray


class RayExecutor:
    """Solve keys as Ray tasks.

    Args:
        address: ``ray://HOST:PORT`` (Ray Client) or ``auto`` / a GCS address of a running cluster; None: the
            cluster this process is already connected to, else a local one started for the run (and shut
            down after it).
        num_cpus: CPUs of a local cluster started here (None: all).
        retries: Further attempts of a task that raised (not for input errors); a worker lost by Ray is
            retried by Ray itself up to the same count (``max_retries``).
        task: The task function (cloudpickled to the workers).
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: int | None = None,
        retries: int = 2,
        task: Task = solve_key,
    ):
        if address is not None and (not isinstance(address, str) or not address.strip()):
            raise WarpcageError(f"the Ray address must be a non-empty string, got {address!r}")
        self.address = address
        self.num_cpus = num_cpus
        self.retries = _check_retries(retries)
        self.task = task

    def _connect(self, ray) -> bool:
        """Connect (or start a local cluster); True when this call started it."""
        if ray.is_initialized():
            return False
        try:
            if self.address is None:
                ray.init(num_cpus=self.num_cpus, log_to_driver=False, include_dashboard=False, logging_level="WARNING")
            else:
                ray.init(address=self.address, log_to_driver=False, logging_level="WARNING")
        except Exception as exc:  # noqa: BLE001 - a cluster that cannot be reached is one line
            where = self.address or "a local cluster"
            raise WarpcageError(f"cannot start or reach Ray at {where}: {' '.join(str(exc).split())[:300]}") from None
        return True

    def run(self, specs: Sequence[KeySolve], scenes: Mapping[str, SceneInputs]) -> Iterator[TaskOutcome]:
        """Put each scene in the object store once, submit every spec, yield outcomes as tasks finish."""
        if not specs:
            return
        for spec in specs:
            _scene_of(spec, scenes)
        ray = _import_ray()
        started = self._connect(ray)
        try:
            kind = "GPU" if any(spec.device_kind == "cuda" for spec in specs) else "CPU"
            if ray.cluster_resources().get(kind, 0) < 1:  # the tasks would wait for ever
                raise WarpcageError(
                    f"the Ray cluster has no {kind} for the keys' tasks (resources: "
                    f"{', '.join(sorted(ray.cluster_resources()))})"
                )
            refs = {digest: ray.put(scenes[digest]) for digest in dict.fromkeys(spec.scene for spec in specs)}
            limits = dataclasses.asdict(LIMITS)
            remote = ray.remote(_ray_solve)

            def submit(spec: KeySolve):
                gpu = spec.device_kind == "cuda"
                # the driver counts every attempt (a raised error or a lost worker) and resubmits: Ray's own
                # retries stay off, so a key runs at most retries + 1 times
                options = remote.options(num_gpus=1 if gpu else 0, num_cpus=1, max_retries=0, retry_exceptions=False)
                return options.remote(self.task, spec, refs[spec.scene], limits)

            attempts = dict.fromkeys(range(len(specs)), 1)
            pending = {submit(spec): index for index, spec in enumerate(specs)}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                index = pending.pop(ready[0])
                spec = specs[index]
                try:
                    result = ray.get(ready[0])
                except Exception as exc:  # noqa: BLE001 - reported by key name, the others go on
                    cause = getattr(exc, "cause", None)
                    error = cause if isinstance(cause, BaseException) else exc
                    if _retryable(error) and attempts[index] <= self.retries:
                        attempts[index] += 1
                        pending[submit(spec)] = index
                        continue
                    yield TaskOutcome(spec, None, _describe(spec, error), attempts[index])
                    continue
                yield TaskOutcome(spec, result, None, attempts[index])
        finally:
            if started:
                ray.shutdown()


def make_executor(
    name: str,
    *,
    retries: int = 2,
    device: str | None = None,
    devices: Sequence[str] | None = None,
    workers: int | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
) -> LocalExecutor | ProcessExecutor | RayExecutor:
    """The executor called ``name`` (``local``, ``processes`` or ``ray``) with its settings.

    Args:
        name: One of :data:`EXECUTORS`.
        retries: Further attempts of a failed task.
        device: ``local``: the device of every solve (None: each spec's).
        devices: ``processes``: one worker per device.
        workers: ``processes``: CPU workers.
        address: ``ray``: the cluster's address (None: a local cluster).
        num_cpus: ``ray``: CPUs of a local cluster.

    Raises:
        WarpcageError: an unknown name, or ``address`` for an executor other than ``ray``.
    """
    if name not in EXECUTORS:
        raise WarpcageError(f"unknown executor {name!r} (want {', '.join(EXECUTORS)})")
    if address is not None and name != "ray":
        raise WarpcageError(f"a Ray address is for the ray executor, not {name!r}")
    if name == "local":
        return LocalExecutor(retries=retries, device=device)
    if name == "processes":
        return ProcessExecutor(devices=devices, workers=workers, retries=retries)
    return RayExecutor(address, num_cpus=num_cpus, retries=retries)
