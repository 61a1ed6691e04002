"""Exception types of warpcage.

Every error that bad input can cause is one of these, so callers can catch ``WarpcageError`` alone.
Messages name the file (when there is one) and say what is wrong in one line.
"""

from __future__ import annotations

import os

__all__ = [
    "MAX_REASON_CHARS",
    "printable",
    "WarpcageError",
    "SceneFormatError",
    "SplatDataError",
    "CameraError",
    "CageError",
    "SketchError",
    "ModelError",
    "LimitError",
    "ConfinementError",
    "OutputError",
    "WarpcageWarning",
    "WarpcageNotice",
    "one_line",
    "failure_line",
]


#: Longest reason kept in a message; longer ones (a value echoed from a hostile file) are cut in the middle.
MAX_REASON_CHARS = 600


def printable(text: object, limit: int | None = None) -> str:
    """``text`` as one printable line: control characters (C0, DEL, C1, line and paragraph separators) are
    escaped (``\\n``, ``\\x1b``), so a hostile file or path name cannot break a message into lines or send
    terminal escapes; with ``limit``, the middle of a longer text is replaced by ``…``."""
    text = os.fsdecode(text) if isinstance(text, bytes) else str(text)
    out = "".join(
        ch if not (ord(ch) < 32 or 127 <= ord(ch) < 160 or ch in "\u2028\u2029") else repr(ch)[1:-1] for ch in text
    )
    if limit is not None and len(out) > limit:
        half = (limit - 1) // 2
        out = out[:half] + "…" + out[len(out) - half :]
    return out


def _describe(message: object, path: str | None) -> tuple[str, str]:
    reason = printable(message, MAX_REASON_CHARS)
    return reason, (f"{printable(path)}: {reason}" if path else reason)


class WarpcageError(Exception):
    """Base class of every error warpcage raises on bad input or an impossible request.

    The message is ``"PATH: reason"`` on one line: control characters in either are escaped and a very long
    reason is shortened (:func:`printable`). ``path`` keeps the path as given; ``reason`` is the reason as shown.
    """

    def __init__(self, message: str, *, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.reason, text = _describe(message, self.path)
        super().__init__(text)


class SceneFormatError(WarpcageError, ValueError):
    """A scene file (PLY, .splat, USD) is unreadable, truncated or violates its format."""


class SplatDataError(WarpcageError, ValueError):
    """Gaussian splat arrays have wrong shapes, dtypes or non-finite values."""


class CameraError(WarpcageError, ValueError):
    """A camera description (arguments or JSON file) is invalid."""


class CageError(WarpcageError, ValueError):
    """A cage mesh is missing, malformed, or not usable for deformation (not closed, splats outside, ...)."""


class SketchError(WarpcageError, ValueError):
    """A sketch or target silhouette is empty, unreadable, wrongly sized or inconsistent."""


class ModelError(WarpcageError, ValueError):
    """A guidance model directory, manifest or ONNX graph is missing or does not match its contract."""


class LimitError(WarpcageError, ValueError):
    """A size read from a file or a flag (pixels, vertices, nesting depth, frames, ...) exceeds its bound.

    The bounds are :data:`warpcage.limits.LIMITS`; the message names the limit so a user can raise it.
    """


class ConfinementError(WarpcageError, PermissionError):
    """An input refers to a file outside the folder tree warpcage was confined to (``--confine DIR``)."""


class OutputError(WarpcageError, OSError):
    """An output cannot be written: it is (or links to) an input, its folder is not writable, or a file is
    in the way of a folder."""


class WarpcageWarning(UserWarning):
    """A recoverable problem in an input (clamped values, dropped splats, ...); the message names the file.

    The CLI prints these as one ``warpcage: warning: FILE: ...`` line each.
    """

    def __init__(self, message: str, *, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.reason, text = _describe(message, self.path)
        super().__init__(text)


class WarpcageNotice(UserWarning):
    """A choice warpcage made for you that costs speed or memory (the recompute cage map, say), and how to
    choose otherwise. The CLI prints these as one ``warpcage: note: ...`` line each."""


def one_line(text: str | BaseException) -> str:
    """``text`` folded onto one line (control characters become spaces, runs of blanks one space); for an
    exception its message, or its type's name when the message is empty."""
    if isinstance(text, BaseException):
        return one_line(str(text)) or type(text).__name__
    return " ".join("".join(c if c.isprintable() else " " for c in text).split())


def failure_line(exc: BaseException) -> str:
    """The one line a user is shown for any failure: a :class:`WarpcageError`'s message, plain words for
    exhausted memory, deep nesting and OS errors (with the file), else "internal error: ..." (a bug)."""
    if isinstance(exc, WarpcageError):
        text = str(exc)
    elif isinstance(exc, MemoryError):
        text = "out of memory (the input is too large for this machine; see --limit)"
    elif isinstance(exc, RecursionError):
        text = "the input is nested too deeply"
    elif isinstance(exc, OSError):
        what = (exc.strerror or str(exc)).rstrip(".")
        what = what[:1].lower() + what[1:]
        text = f"{exc.filename}: {what}" if exc.filename else what
    else:
        text = f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)"
    return one_line(text)
