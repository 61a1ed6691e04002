"""Row-parallel kernel launches on the CPU, and the size of launches made of whole CUDA warps.

Warp runs a CPU launch on one core. A kernel whose thread r reads and writes only row r of some arrays (and reads
the others whole, with no atomics) can instead be launched on contiguous slices of its rows from several host
threads at once: the native launch releases the GIL. :func:`launch_rows` does that on the CPU and is one plain
launch on CUDA; each row is computed exactly as in one launch, so the results are the same bit for bit
(:func:`split_launch` is the same for a launch that takes its slice as arguments).

A kernel that accumulates (atomic adds, which Warp's CPU launch does one thread after another) goes through
:func:`split_sums`: its rows are cut into chunks whose number depends on the problem's size alone
(:func:`sum_chunks`), each chunk adds into zeroed arrays of its own, the chunks run on the host threads at once,
and their sums are added up in chunk order. So the result is the same bit for bit on any number of threads.

The number of host threads is :func:`cpu_threads`: the cores this process may run on, or the environment variable
``WARPCAGE_CPU_THREADS`` (1 … ``MAX_CPU_THREADS``).

Kernels whose warps share work (shuffle sums, staged rows) are launched over :func:`whole_warps` threads.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from typing import Any, Callable, NamedTuple, Sequence

import warp as wp

from .errors import WarpcageError
from .kernels.lanes import WARP_SIZE

__all__ = [
    "MAX_CPU_THREADS",
    "MAX_SUM_CHUNKS",
    "MIN_ROWS_PER_THREAD",
    "SUM_CHUNK_MEMORY",
    "Rows",
    "cpu_threads",
    "launch_row_sums",
    "launch_rows",
    "split_launch",
    "split_sums",
    "sum_chunks",
    "whole_warps",
]

#: Most host threads a CPU launch is split over.
MAX_CPU_THREADS = 64
#: Fewest rows a host thread is given: a smaller launch runs in fewer pieces (one below twice this).
MIN_ROWS_PER_THREAD = 512
#: Most chunks :func:`split_sums` cuts a CPU reduction into.
MAX_SUM_CHUNKS = 16
#: Most memory the chunks' own sums of one CPU reduction take together, bytes.
SUM_CHUNK_MEMORY = 256 * 2**20

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


class Rows(NamedTuple):
    """Marks a launch argument whose rows ``per_thread`` · r … ``per_thread`` · (r + 1) − 1 (first index) belong to
    thread r (the last thread's may be fewer): :func:`launch_rows` hands each piece of the launch its own slice of
    it."""

    array: wp.array
    per_thread: int = 1


def whole_warps(count: int) -> int:
    """``count`` rounded up to a multiple of ``WARP_SIZE`` (32): the launch size of a kernel whose warps share work,
    so that every warp is whole; the lanes past ``count`` take part in the warp's shuffles and barriers and write
    nothing."""
    return -(-count // WARP_SIZE) * WARP_SIZE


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
    if first == 0 and last == array.shape[0]:  # the whole array (CUDA's one launch): no view
        return array
    if array.size == 0:  # e.g. the (P, 0) face table of MVC: Warp slices no empty array
        return wp.empty((last - first, *array.shape[1:]), dtype=array.dtype, device=array.device)
    return array[first:last]


def _check_rows(rows: int, arguments: Sequence[Any]) -> None:
    """Every :class:`Rows` argument has rows for exactly ``rows`` threads."""
    for argument in arguments:
        if isinstance(argument, Rows) and -(-argument.array.shape[0] // argument.per_thread) != rows:
            raise WarpcageError(
                f"a Rows argument has {argument.array.shape[0]} rows, {argument.per_thread} a thread, "
                f"the launch {rows} threads"
            )


def split_launch(
    rows: int,
    launch_piece: Callable[[int, int], None],
    device: wp.Device,
    kernel: wp.Kernel,
    *,
    min_rows: int = MIN_ROWS_PER_THREAD,
    pieces_per_thread: int = 1,
) -> None:
    """Call ``launch_piece(start, stop)`` on contiguous slices that cover rows [0, ``rows``): once on CUDA; on the
    CPU in ``pieces_per_thread`` pieces per host thread (:func:`cpu_threads`; more pieces balance rows of uneven
    cost), at least ``min_rows`` rows each, run on the host threads at once. The pieces must write disjoint parts
    of their outputs (no accumulation). ``kernel`` (the one the pieces launch) is compiled or loaded first, once."""
    threads = 1 if device.is_cuda else min(cpu_threads(), rows // max(min_rows, 1))
    if threads <= 1:
        launch_piece(0, rows)
        return
    pieces = min(threads * max(pieces_per_thread, 1), rows // max(min_rows, 1))
    wp.load_module(kernel.module, device=device)
    bounds = [rows * k // pieces for k in range(pieces + 1)]
    list(_thread_pool(cpu_threads()).map(launch_piece, bounds[:-1], bounds[1:]))  # re-raises a piece's exception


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

    Arguments wrapped in :class:`Rows` have one row (or ``per_thread`` rows) per thread; all others are passed
    whole. On the CPU the threads are cut into contiguous slices, one per host thread (:func:`split_launch`),
    launched at once, each with its slices of the :class:`Rows` arguments; so the kernel must write nothing but its
    own rows of those and whole-array outputs at rows no other thread writes (no atomics, no accumulation). On CUDA
    it is one launch.
    """
    _check_rows(rows, list(inputs) + list(outputs))

    def launch_piece(start: int, stop: int) -> None:
        wp.launch(
            kernel,
            dim=stop - start if lanes is None else (stop - start, lanes),
            inputs=[_piece(a, start, stop) for a in inputs],
            outputs=[_piece(a, start, stop) for a in outputs],
            device=device,
            record_tape=False,
        )

    split_launch(rows, launch_piece, device, kernel)


def sum_chunks(rows: int, min_rows: int, chunk_bytes: int) -> int:
    """How many chunks :func:`split_sums` cuts a CPU reduction over ``rows`` rows into: at least ``min_rows`` rows
    each, at most ``MAX_SUM_CHUNKS``, and their own sums (``chunk_bytes`` each) within ``SUM_CHUNK_MEMORY``; at
    least 1. It depends on the problem's size alone, never on the thread count."""
    return max(1, min(MAX_SUM_CHUNKS, rows // max(min_rows, 1), SUM_CHUNK_MEMORY // max(chunk_bytes, 1)))


def split_sums(
    rows: int,
    chunks: int,
    sums: Sequence[wp.array],
    launch_piece: Callable[[int, int, Sequence[wp.array]], None],
    device: wp.Device,
    kernel: wp.Kernel,
) -> None:
    """Add to ``sums`` what ``launch_piece(start, stop, outputs)`` adds to ``outputs`` for rows [start, stop) (a
    launch that accumulates, with atomics).

    On CUDA, or with one chunk: one call with ``sums`` themselves. On the CPU: the rows are cut into ``chunks``
    contiguous chunks (:func:`sum_chunks`); each chunk's call adds into zeroed arrays of its own, the chunks run on
    the host threads at once, and then their arrays are added to ``sums`` in chunk order (in place: CPU arrays
    are host memory). The result depends on ``chunks``, not on the number of threads. ``kernel`` (the one the
    pieces launch) is compiled or loaded first, once.
    """
    chunks = min(chunks, rows)
    if device.is_cuda or chunks <= 1:
        launch_piece(0, rows, sums)
        return
    wp.load_module(kernel.module, device=device)
    bounds = [rows * k // chunks for k in range(chunks + 1)]
    own = [[wp.zeros(s.shape, dtype=s.dtype, device=device) for s in sums] for _ in range(chunks)]

    def run(k: int) -> None:
        launch_piece(bounds[k], bounds[k + 1], own[k])

    list(_thread_pool(cpu_threads()).map(run, range(chunks)))  # re-raises a chunk's exception
    for index, total in enumerate(sums):
        view = total.numpy()  # the array's own memory on the CPU
        for arrays in own:
            view += arrays[index].numpy()


def launch_row_sums(
    kernel: wp.Kernel,
    rows: int,
    inputs: Sequence[Any],
    sums: Sequence[wp.array],
    device: wp.Device,
    *,
    chunks: int,
    columns: int | None = None,
) -> None:
    """Launch ``kernel`` over ``rows`` threads (``dim=(rows, columns)`` when ``columns`` is given), not recorded on
    a tape, for a kernel that adds into ``sums`` (its outputs, with atomics): on the CPU through :func:`split_sums`
    in ``chunks`` chunks (:func:`sum_chunks`), each launch with its slices of the :class:`Rows` inputs."""
    _check_rows(rows, inputs)

    def launch_piece(start: int, stop: int, outputs: Sequence[wp.array]) -> None:
        wp.launch(
            kernel,
            dim=stop - start if columns is None else (stop - start, columns),
            inputs=[_piece(a, start, stop) for a in inputs],
            outputs=list(outputs),
            device=device,
            record_tape=False,
        )

    split_sums(rows, chunks, sums, launch_piece, device, kernel)
