"""Row-parallel kernel launches on the CPU.

Warp runs a CPU launch on one core. A kernel whose thread r reads and writes only row r of some arrays (and reads
the others whole, with no atomics) can instead be launched on contiguous slices of its rows from several host
threads at once: the native launch releases the GIL. :func:`launch_rows` does that on the CPU and is one plain
launch on CUDA; each row is computed exactly as in one launch, so the results are the same bit for bit.

The number of host threads is :func:`cpu_threads`: the cores this process may run on, or the environment variable
``WARPCAGE_CPU_THREADS`` (1 … ``MAX_CPU_THREADS``).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from typing import Any, NamedTuple, Sequence

import warp as wp

from .errors import WarpcageError

__all__ = ["MAX_CPU_THREADS", "MIN_ROWS_PER_THREAD", "Rows", "cpu_threads", "launch_rows"]

#: Most host threads a CPU launch is split over.
MAX_CPU_THREADS = 64
#: Fewest rows a host thread is given: a smaller launch runs in fewer pieces (one below twice this).
MIN_ROWS_PER_THREAD = 512

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


class Rows(NamedTuple):
    """Marks a launch argument whose rows ``per_thread`` · r … ``per_thread`` · (r + 1) − 1 (first index) belong to
    thread r (the last thread's may be fewer): :func:`launch_rows` hands each piece of the launch its own slice of
    it."""

    array: wp.array
    per_thread: int = 1


def cpu_threads() -> int:
    """Host threads for a row-parallel CPU launch: ``WARPCAGE_CPU_THREADS`` when set, else the number of cores
    this process may run on, at most ``MAX_CPU_THREADS``.

    Raises:
        WarpcageError: ``WARPCAGE_CPU_THREADS`` is not a whole number in 1 … ``MAX_CPU_THREADS``.
    """
    value = os.environ.get("WARPCAGE_CPU_THREADS")
    if value is not None:
        try:
            threads = int(value)
        except ValueError:
            threads = 0
        if not 1 <= threads <= MAX_CPU_THREADS:
            raise WarpcageError(f"WARPCAGE_CPU_THREADS must be a whole number in 1..{MAX_CPU_THREADS}, got {value!r}")
        return threads
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_CPU_THREADS))


def _thread_pool(size: int) -> concurrent.futures.ThreadPoolExecutor:
    """The process's pool of host threads for CPU launches, at least ``size`` threads. A larger one replaces it
    when ``WARPCAGE_CPU_THREADS`` grows; the old one is not shut down (a launch in another thread may hold it)."""
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < size:
            _pool, _pool_size = concurrent.futures.ThreadPoolExecutor(size, thread_name_prefix="warpcage-cpu"), size
        return _pool


def _piece(argument: Any, start: int, stop: int) -> Any:
    """The rows of threads ``start`` … ``stop`` - 1 of a :class:`Rows` argument (a view), any other argument as it
    is."""
    if not isinstance(argument, Rows):
        return argument
    array, per = argument.array, argument.per_thread
    first, last = start * per, min(stop * per, array.shape[0])
    if array.size == 0:  # e.g. the (P, 0) face table of MVC: Warp slices no empty array
        return wp.empty((last - first, *array.shape[1:]), dtype=array.dtype, device=array.device)
    return array[first:last]


def launch_rows(
    kernel: wp.Kernel,
    rows: int,
    inputs: Sequence[Any],
    outputs: Sequence[Any],
    device: wp.Device,
    *,
    lanes: int | None = None,
) -> None:
    """Launch ``kernel`` over ``rows`` threads (``dim=(rows, lanes)`` when ``lanes`` is given), not recorded on a
    tape.

    Arguments wrapped in :class:`Rows` have one row per thread (row r of the array belongs to thread r); all
    others are passed whole. On the CPU the rows are cut into contiguous slices, one per host thread
    (:func:`cpu_threads`, at least ``MIN_ROWS_PER_THREAD`` rows each), launched at once, each with its slices of
    the :class:`Rows` arguments; so the kernel must write nothing but its own rows of those and whole-array
    outputs at rows no other thread writes (no atomics, no accumulation). On CUDA it is one launch.
    """
    threads = 1 if device.is_cuda else min(cpu_threads(), rows // MIN_ROWS_PER_THREAD)
    if threads <= 1:
        dim = rows if lanes is None else (rows, lanes)
        wp.launch(
            kernel,
            dim=dim,
            inputs=[a.array if isinstance(a, Rows) else a for a in inputs],
            outputs=[a.array if isinstance(a, Rows) else a for a in outputs],
            device=device,
            record_tape=False,
        )
        return
    for argument in list(inputs) + list(outputs):
        if isinstance(argument, Rows) and -(-argument.array.shape[0] // argument.per_thread) != rows:
            raise WarpcageError(
                f"a Rows argument has {argument.array.shape[0]} rows, {argument.per_thread} a thread, "
                f"the launch {rows} threads"
            )
    wp.load_module(kernel.module, device=device)  # compiled (or loaded) once, before the threads launch it
    bounds = [rows * k // threads for k in range(threads + 1)]

    def launch_piece(start: int, stop: int) -> None:
        wp.launch(
            kernel,
            dim=stop - start if lanes is None else (stop - start, lanes),
            inputs=[_piece(a, start, stop) for a in inputs],
            outputs=[_piece(a, start, stop) for a in outputs],
            device=device,
            record_tape=False,
        )

    list(_thread_pool(cpu_threads()).map(launch_piece, bounds[:-1], bounds[1:]))  # re-raises a piece's exception
