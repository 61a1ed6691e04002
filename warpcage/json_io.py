"""Bounded JSON reading: every JSON file warpcage reads (cameras, polylines, keyframes, manifests) goes here.

A hostile or broken JSON file must not make warpcage allocate without bound, recurse until the interpreter's
stack runs out, or escape with a ``json.JSONDecodeError``/``RecursionError``/``UnicodeDecodeError``. So
:func:`read_json` checks the file's size against ``LIMITS.max_text_bytes`` before reading it, decodes it as
strict UTF-8 (an optional byte-order mark is allowed), measures the nesting depth of arrays and objects with a
linear scan *before* the recursive parser runs (``LIMITS.max_nesting_depth``), refuses the non-standard
constants ``NaN``, ``Infinity`` and ``-Infinity`` and numbers that overflow to infinity (``1e999``) unless
asked to allow them, and turns every failure into the caller's error class, naming the file and, where the
problem has one, the line and column. :func:`open_input_file` (used here and by the sketch reader) opens only
regular files, without blocking on a FIFO or reading a device without end.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from typing import Any, BinaryIO

import numpy as np

from .errors import WarpcageError, one_line
from .limits import LIMITS, check_limit

__all__ = ["read_json", "parse_json", "open_input_file"]

_SCAN_CHUNK = 1 << 22  # bytes per step of the nesting-depth scan
_QUOTE, _BACKSLASH = ord('"'), ord("\\")
_OPENERS, _CLOSERS = (ord("["), ord("{")), (ord("]"), ord("}"))
# a number that may overflow a float: a long exponent or a long run of digits (the check after parsing is exact)
_BIG_NUMBER = re.compile(rb"[eE][+-]?0*\d{3,}|\d{300,}")
_MAX_INT_DIGITS = 300  # a JSON integer with more digits could overflow a float (10³⁰⁸)


def short_value(value: Any) -> str:
    """A (JSON) value for a one-line message: scalars as their repr, cut to 40 characters; a huge integer by its
    size; anything else (lists, objects) by its type name."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value) if isinstance(value, (str, int, float, bool, type(None), np.generic)) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def read_json(
    path: str | os.PathLike, *, what: str, error: type[WarpcageError] = WarpcageError, allow_nonfinite: bool = False
) -> Any:
    """Read and parse a JSON file within the size and nesting limits.

    Args:
        path: The JSON file.
        what: What the file is, for messages ("camera file", "keyframe file").
        error: The :class:`~warpcage.errors.WarpcageError` subclass raised for a missing, unreadable or invalid
            file (sizes above a limit raise :class:`~warpcage.errors.LimitError`).
        allow_nonfinite: Accept ``NaN``/``Infinity`` constants and numbers overflowing to ±inf.

    Returns:
        The parsed value (dict, list, str, int, float, bool or None).

    Raises:
        LimitError: the file is larger than ``LIMITS.max_text_bytes`` or nests deeper than
            ``LIMITS.max_nesting_depth``.
        WarpcageError: (``error``) the file is missing or unreadable, not UTF-8, or not valid JSON.
    """
    with open_input_file(path, what=what, error=error) as handle:
        size = os.fstat(handle.fileno()).st_size
        check_limit(size, "max_text_bytes", f"{what} size in bytes", path=path)
        try:
            data = handle.read(size + 1)  # read(n) allocates n bytes up front: ask for what the file holds
        except OSError as exc:
            raise error(f"cannot read the {what}: {exc.strerror or exc}", path=path) from None
    check_limit(len(data), "max_text_bytes", f"{what} size in bytes", path=path)  # a file that grew meanwhile
    return parse_json(data, path=path, what=what, error=error, allow_nonfinite=allow_nonfinite)


def open_input_file(path: str | os.PathLike, *, what: str, error: type[WarpcageError] = WarpcageError) -> BinaryIO:
    """Open an input for reading in binary, refusing anything but a regular file before reading a byte.

    The file is opened without blocking (a FIFO would otherwise wait for a writer forever), then checked with
    ``fstat``: FIFOs, devices (``/dev/zero`` never ends), sockets and folders are errors.

    Args:
        path: The file.
        what: What it is, for messages.
        error: The error class raised.

    Raises:
        WarpcageError: (``error``) missing, not a regular file, or unreadable.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        raise error(f"{what} does not exist", path=path) from None
    except IsADirectoryError:
        raise error(f"{what} is a folder, not a file", path=path) from None
    except (OSError, ValueError, TypeError) as exc:  # ValueError: an embedded NUL byte; TypeError: not a path
        raise error(f"cannot open the {what}: {getattr(exc, 'strerror', None) or one_line(exc)}", path=path) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = (
                "a folder"
                if stat.S_ISDIR(mode)
                else "a pipe"
                if stat.S_ISFIFO(mode)
                else "a device"
                if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "not a regular file"
            )
            raise error(f"{what} is {kind}, not a regular file", path=path)
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def parse_json(
    data: bytes,
    *,
    path: str | os.PathLike | None,
    what: str,
    error: type[WarpcageError] = WarpcageError,
    allow_nonfinite: bool = False,
) -> Any:
    """Parse JSON bytes already read (e.g. after sniffing a file's format) with the checks of :func:`read_json`.

    Args:
        data: The file's bytes.
        path: The file they came from, named in errors.
        what: What the file is, for messages.
        error: Error class for invalid content.
        allow_nonfinite: Accept ``NaN``/``Infinity`` and overflowing numbers.

    Raises:
        LimitError: too many bytes, or nesting deeper than ``LIMITS.max_nesting_depth``.
        WarpcageError: (``error``) not UTF-8 or not valid JSON.
    """
    check_limit(len(data), "max_text_bytes", f"{what} size in bytes", path=path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line, column = _line_column(data, exc.start)
        raise error(
            f"{what} is not UTF-8 text (invalid byte 0x{data[exc.start]:02x} at line {line} column {column})", path=path
        ) from None
    depth, position = _nesting_depth(data, LIMITS.max_nesting_depth)
    if depth > LIMITS.max_nesting_depth:
        line, column = _line_column(data, position)
        check_limit(depth, "max_nesting_depth", f"{what} nesting depth (at line {line} column {column})", path=path)

    def refuse_constant(name: str):
        raise ValueError(f"{name} is not a number JSON allows here")

    def bounded_int(digits: str) -> int:  # every integer must convert to a float without overflow
        if len(digits.lstrip("-")) > _MAX_INT_DIGITS:
            raise ValueError(f"an integer of {len(digits.lstrip('-'))} digits is too large for a number here")
        return int(digits)

    try:
        value = json.loads(
            text,
            parse_constant=None if allow_nonfinite else refuse_constant,
            parse_int=None if allow_nonfinite else bounded_int,
        )
    except json.JSONDecodeError as exc:
        raise error(f"{what} is not valid JSON: {exc.msg} (line {exc.lineno} column {exc.colno})", path=path) from None
    except (ValueError, RecursionError) as exc:  # NaN/Infinity refused, integers with too many digits
        raise error(f"{what} is not valid JSON: {one_line(exc)}", path=path) from None
    if not allow_nonfinite and _BIG_NUMBER.search(data) and not _all_finite(value):
        raise error(f"{what} has a number too large for a float (it overflows to infinity)", path=path)
    return value


def _line_column(data: bytes, position: int) -> tuple[int, int]:
    """1-based line and column of byte ``position``."""
    line_start = data.rfind(b"\n", 0, position) + 1
    return data.count(b"\n", 0, position) + 1, position - line_start + 1


def _nesting_depth(data: bytes, limit: int) -> tuple[int, int]:
    """Deepest nesting of ``[``/``{`` outside strings, scanning linearly; stops early above ``limit``.

    Returns (depth, byte position where it was reached, or where it first exceeded ``limit``). A backslash
    outside a string is invalid JSON that the parser rejects before reaching anything after it, so reading
    quotes escaped by an odd run of backslashes as escaped everywhere is safe.
    """
    depth, deepest, deepest_at, in_string, backslashes = 0, 0, 0, False, 0
    for offset in range(0, len(data), _SCAN_CHUNK):
        chunk = np.frombuffer(data, dtype=np.uint8, count=min(_SCAN_CHUNK, len(data) - offset), offset=offset)
        is_backslash = chunk == _BACKSLASH
        plain = np.flatnonzero(~is_backslash)  # positions of the other bytes
        quotes = np.flatnonzero(chunk == _QUOTE)
        suspect = quotes[(quotes == 0) | is_backslash[np.maximum(quotes - 1, 0)]]
        if len(suspect):  # a quote after backslashes is escaped when their run is odd
            previous = np.searchsorted(plain, suspect) - 1
            before = np.where(previous >= 0, plain[np.maximum(previous, 0)], -1)
            run = suspect - 1 - before + np.where(before < 0, backslashes, 0)
            quotes = np.setdiff1d(quotes, suspect[run % 2 == 1], assume_unique=True)
        tail = len(chunk) - 1 - (int(plain[-1]) if len(plain) else -1)  # backslashes ending the chunk
        backslashes = tail + (backslashes if len(plain) == 0 else 0)
        brackets = np.flatnonzero(np.isin(chunk, _OPENERS + _CLOSERS))
        if len(brackets) == 0:
            in_string ^= bool(len(quotes) % 2)
            continue
        quotes_before = np.searchsorted(quotes, brackets)
        outside = (quotes_before % 2 == 1) == in_string
        brackets = brackets[outside]
        in_string ^= bool(len(quotes) % 2)
        if len(brackets) == 0:
            continue
        steps = np.where(np.isin(chunk[brackets], _OPENERS), 1, -1)
        levels = depth + np.cumsum(steps)
        peak = int(np.argmax(levels))
        if levels[peak] > deepest:
            deepest, deepest_at = int(levels[peak]), offset + int(brackets[peak])
        if deepest > limit:
            deepest_at = offset + int(brackets[np.argmax(levels > limit)])
            break
        depth = int(levels[-1])
    return deepest, deepest_at


def _all_finite(value: Any) -> bool:
    """Whether every float in a parsed JSON value is finite (iterative: no recursion)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, float):
            if not math.isfinite(item):
                return False
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return True
