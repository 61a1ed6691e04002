"""Atomic output files: write to a temporary file beside the target, then rename over it.

A failure while writing (an exception, a full disk, a killed process) never leaves a half-written file at
the target path: either the old file (or nothing) is there, or the complete new one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import IO, Iterator

__all__ = ["atomic_output"]


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open ``path`` for writing atomically.

    Args:
        path: Destination file. Its parent folder is created if missing.
        mode: ``"wb"`` (binary) or ``"w"`` (text, UTF-8).

    Yields:
        A file object on a temporary file in the same folder; on normal exit of the ``with`` block it is
        flushed, synced and renamed to ``path``; on an exception it is deleted and ``path`` is untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_output mode must be 'wb' or 'w', got {mode!r}")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_output_path(path: str | os.PathLike) -> contextlib.AbstractContextManager[str]:
    """Like :func:`atomic_output` but yields a temporary *path* for libraries that write files themselves.

    The temporary path keeps the target's extension (writers such as USD pick the format from it).
    """
    return _atomic_path(os.fspath(path))


@contextlib.contextmanager
def _atomic_path(path: str) -> Iterator[str]:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    base, ext = os.path.splitext(os.path.basename(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=f".tmp{ext}", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


__all__.append("atomic_output_path")
