"""Shared benchmark plumbing: timing between device synchronisations and the RESULTS.md log.

Every benchmark prints a table and appends it to ``bench/RESULTS.md`` with the date, device, Warp version
and commit, so numbers can be traced to the code and card that produced them.
"""

from __future__ import annotations

import datetime
import os
import pathlib
import subprocess
import time
from typing import Callable, Sequence

import warp as wp

RESULTS = pathlib.Path(__file__).resolve().parent / "RESULTS.md"


def commit() -> str:
    """Short hash of HEAD (with ``+dirty`` when the tree has changes), or ``unknown`` outside git."""
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("WARPCAGE_COMMIT", "unknown")


def device_name(device: str) -> str:
    """Human-readable name of a Warp device, e.g. ``cuda:0 (NVIDIA H100 80GB HBM3)`` or ``cpu (2 cores)``."""
    d = wp.get_device(device)
    if d.is_cuda:
        return f"{d.alias} ({d.name})"
    return f"cpu ({os.cpu_count()} cores)"


def time_call(fn: Callable[[], object], device: str, *, warmup: int = 2, repeats: int = 10) -> float:
    """Median wall time of ``fn()`` in milliseconds, measured between ``wp.synchronize_device`` calls."""
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        samples.append((time.perf_counter() - start) * 1e3)
    samples.sort()
    return samples[len(samples) // 2]


def report(
    title: str,
    columns: Sequence[str],
    rows: Sequence[Sequence[object]],
    device: str,
    *,
    notes: str = "",
    append: bool = True,
) -> str:
    """Print a markdown table and append it, with date, device, Warp version and commit, to RESULTS.md."""
    header = (
        f"### {title}\n\n{datetime.date.today().isoformat()} · {device_name(device)} · "
        f"warp {wp.__version__} · commit {commit()}\n"
    )
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in row) + " |")
    text = header + "\n" + "\n".join(lines) + ("\n\n" + notes if notes else "") + "\n"
    print(text)
    if append:
        with open(RESULTS, "a", encoding="utf-8") as handle:
            handle.write("\n" + text)
    return text
