"""Keeping OpenUSD's diagnostics off the terminal and turning its failures into warpcage errors.

OpenUSD reports problems through ``TfDiagnosticMgr``: errors (which the Python bindings raise as
``Tf.ErrorException``), warnings and status lines, which it prints to stderr — a parse error echoes the line of
the file it failed on, control characters included. A few code paths also print to the C ``stderr`` directly (a
failed ``posix_madvise`` on a corrupt crate file) or through Python's ``sys.stderr`` (a token that is not valid
UTF-8). :func:`usd_diagnostics` wraps every read and write of warpcage's USD layer:

* a ``Tf.DiagnosticTrap`` captures the diagnostics of the calling thread (OpenUSD's work dispatcher carries
  those of its worker threads back to it);
* file descriptor 2 and ``sys.stderr`` point at the null device while the block runs, so nothing printed
  directly reaches the terminal either (process-wide, reference counted across threads and nesting);
* a ``Tf.ErrorException`` (or text that is not valid UTF-8) becomes one :class:`~warpcage.errors.SceneFormatError`
  line; captured warnings become :class:`~warpcage.errors.WarpcageWarning` lines naming the file.

Messages from OpenUSD are sanitised by :func:`describe_usd_message`: file paths are dropped (the warpcage message
names the file), control characters replaced, quoted snippets of the file cut to 40 characters and the whole
detail to 160, so a hostile file can never print more than a short, printable fragment of itself.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
import threading
import unicodedata
import warnings
from collections.abc import Iterable, Iterator

from pxr import Tf

from warpcage.errors import SceneFormatError, WarpcageError, WarpcageWarning

__all__ = ["MAX_USD_WARNINGS", "describe_usd_message", "quiet_stderr", "sanitise_text", "usd_diagnostics"]

#: At most this many captured USD warnings are reported per call; the rest are counted in one more line.
MAX_USD_WARNINGS = 5
#: Longest quoted snippet of a file's text kept in a message, characters.
SNIPPET_CHARS = 40
#: Longest detail taken from an OpenUSD message, characters.
DETAIL_CHARS = 160

_lock = threading.Lock()
_redirect: dict = {"depth": 0, "fd": None, "stream": None, "showwarning": None, "held": None}

_LOCATION = re.compile(r"^(?P<file>.*?):(?P<line>\d+):(?P<column>\d+): (?P<message>.*)$", re.DOTALL)
_QUOTED = re.compile(r"'([^']*)'")
_BRACKETED_PATH = re.compile(r"<(/[^<>]*?\.usd[acz]?)>")
_AT_PATH = re.compile(r"@([^@]*)@")
_SPACE_BEFORE_STOP = re.compile(r"\s+([.,;])(?=\s|$)")
_NOISE = (
    re.compile(r"\s*\(instantiating stage on stage @[^@]*@ <0x[0-9a-f]+>\)"),
    re.compile(r"\s*\(at sub-part -?\d+ if there are multiple parts\)"),
    re.compile(r"\s*\(recomposing stage on stage @[^@]*@ <0x[0-9a-f]+>\)"),
)


def sanitise_text(text: str, limit: int = DETAIL_CHARS) -> str:
    """``text`` made safe for one terminal line: control and format characters become ``?``, whitespace runs
    become one space, and the result is cut to ``limit`` characters (ending in ``...`` when cut)."""
    chars = []
    for ch in str(text):
        if ch in "\t\n\r\v\f":
            chars.append(" ")
        elif unicodedata.category(ch)[0] == "C":  # Cc control, Cf format (bidi overrides), Cs, Co, Cn
            chars.append("?")
        else:
            chars.append(ch)
    line = " ".join("".join(chars).split())
    return line if len(line) <= limit else line[: max(limit - 3, 0)] + "..."


def _shorten_snippet(match: re.Match) -> str:
    inner = match.group(1)
    return f"'{inner}'" if len(inner) <= SNIPPET_CHARS else f"'{inner[: SNIPPET_CHARS - 3]}...'"


def describe_usd_message(text: str, paths: Iterable[str] = (), limit: int = DETAIL_CHARS) -> str:
    """One short, printable line from an OpenUSD diagnostic's commentary.

    ``path:line:column: message`` becomes ``line L, column C: message``; the file paths in ``paths`` and any
    ``</abs/path.usda>`` are replaced by their base names; quoted snippets of the file are cut to
    :data:`SNIPPET_CHARS` and the line to ``limit`` characters.
    """
    text = str(text).strip()
    located = _LOCATION.match(text)
    if located:
        text = f"line {located['line']}, column {located['column']}: {located['message']}"
    for pattern in _NOISE:
        text = pattern.sub("", text)
    for path in sorted({os.fspath(p) for p in paths if p}, key=len, reverse=True):
        text = text.replace(path, os.path.basename(path))
    text = _BRACKETED_PATH.sub(lambda m: os.path.basename(m.group(1)), text)
    text = _AT_PATH.sub(
        lambda m: "@" + (os.path.basename(m.group(1)) if os.path.isabs(m.group(1)) else m.group(1)) + "@", text
    )
    text = _QUOTED.sub(_shorten_snippet, sanitise_text(text, limit=10 * limit))
    return sanitise_text(_SPACE_BEFORE_STOP.sub(r"\1", text), limit)


def _commentary(diagnostic) -> str:
    if isinstance(diagnostic, str):
        return diagnostic
    try:
        return str(diagnostic.commentary)
    except UnicodeError:
        return "USD's message is not valid UTF-8"
    except AttributeError:
        return ""


def _error_detail(exc: Tf.ErrorException, paths: Iterable[str]) -> str:
    """The most useful commentary of a ``Tf.ErrorException``: one with a line number, else the first that is not
    a generic "Failed to open layer"."""
    texts = [t for t in (_commentary(error) for error in exc.args) if t.strip()]
    located = [t for t in texts if _LOCATION.match(t.strip())]
    specific = [t for t in texts if not t.startswith(("Failed to open layer", "Failed to open stage"))]
    chosen = (located or specific or texts or ["unknown error"])[0]
    return describe_usd_message(chosen, paths) or "unknown error"


@contextlib.contextmanager
def quiet_stderr() -> Iterator[None]:
    """Point file descriptor 2 and ``sys.stderr`` at the null device inside the block.

    Process-wide: nested and concurrent blocks share one redirection, undone when the last one ends. Python
    warnings raised meanwhile are held back and shown (through ``warnings``' normal machinery, so filters,
    ``catch_warnings`` and the CLI's formatting apply) when the redirection ends. Where fd 2 cannot be
    duplicated only ``sys.stderr`` is replaced.
    """
    with _lock:
        if _redirect["depth"] == 0:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            try:
                saved = os.dup(2)
            except OSError:
                saved = None
            if saved is not None:
                null = os.open(os.devnull, os.O_WRONLY)
                try:
                    os.dup2(null, 2)
                finally:
                    os.close(null)
            held: list[warnings.WarningMessage] = []

            def hold(message, category, filename, lineno, file=None, line=None):
                held.append(warnings.WarningMessage(message, category, filename, lineno, file, line))

            _redirect.update(fd=saved, stream=sys.stderr, showwarning=warnings.showwarning, held=held)
            sys.stderr = io.StringIO()
            warnings.showwarning = hold
        _redirect["depth"] += 1
    try:
        yield
    finally:
        replay: list[warnings.WarningMessage] = []
        with _lock:
            _redirect["depth"] -= 1
            if _redirect["depth"] == 0:
                saved = _redirect["fd"]
                if saved is not None:
                    os.dup2(saved, 2)
                    os.close(saved)
                sys.stderr = _redirect["stream"]
                warnings.showwarning = _redirect["showwarning"]
                replay = _redirect["held"]
                _redirect.update(fd=None, stream=None, showwarning=None, held=None)
        show = getattr(warnings, "_showwarnmsg", None)
        for message in replay:
            if show is not None:
                show(message)
            else:  # pragma: no cover - every CPython since 3.6 has _showwarnmsg
                warnings.showwarning(message.message, message.category, message.filename, message.lineno)


class usd_diagnostics(contextlib.ContextDecorator):  # used like a function: `with usd_diagnostics(path):`
    """Run a block of OpenUSD calls with its diagnostics captured (see the module docstring).

    Args:
        path: The file the block reads or writes, named in errors and warnings.
        failure: What failed, for the error message ("not a readable USD layer").
        error: The project error class raised for a ``Tf.ErrorException`` or invalid UTF-8 in the block.
        paths: More file paths to shorten to their base names in OpenUSD's messages.
        errors_fail: Raise for errors OpenUSD reported without raising (True), or report them as warnings
            like the rest (False: validation, where validators open layers and report what they find).

    Raises:
        SceneFormatError (or ``error``): the block raised ``Tf.ErrorException`` or ``UnicodeError``, or OpenUSD
            reported an error without raising. Project errors raised in the block pass through unchanged.
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        *,
        failure: str = "USD could not read the file",
        error: type[WarpcageError] = SceneFormatError,
        paths: Iterable[str] = (),
        errors_fail: bool = True,
    ):
        self.path = None if path is None else os.fspath(path)
        self.errors_fail = errors_fail
        self.failure = failure
        self.error = error
        self.paths = [p for p in (self.path, *paths) if p]
        self._stack: list[tuple[contextlib.ExitStack, Tf.DiagnosticTrap]] = []

    def __enter__(self) -> usd_diagnostics:  # noqa: PYI034 - typing.Self needs Python 3.11
        stack = contextlib.ExitStack()
        stack.enter_context(quiet_stderr())
        trap = stack.enter_context(Tf.DiagnosticTrap())
        self._stack.append((stack, trap))
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        stack, trap = self._stack.pop()
        try:
            captured_warnings = [_commentary(w) for w in trap.GetWarnings()]
            captured_errors = [_commentary(e) for e in trap.GetErrors()]
        finally:
            trap.Clear()  # nothing is re-posted to USD's own reporting when the trap closes
            stack.close()
        absolute = [os.path.abspath(p) for p in self.paths]
        paths = self.paths + absolute + [os.path.realpath(p) for p in self.paths]
        if exc is not None:
            if isinstance(exc, Tf.ErrorException):
                raise self.error(f"{self.failure} ({_error_detail(exc, paths)})", path=self.path) from None
            if isinstance(exc, UnicodeError):
                raise self.error(
                    f"{self.failure}: it holds a name or text that is not valid UTF-8", path=self.path
                ) from None
            return False
        if captured_errors and self.errors_fail:
            raise self.error(f"{self.failure} ({describe_usd_message(captured_errors[0], paths)})", path=self.path)
        seen: list[str] = []
        for text in captured_errors + captured_warnings:
            line = describe_usd_message(text, paths)
            if line and line not in seen:
                seen.append(line)
        for line in seen[:MAX_USD_WARNINGS]:
            warnings.warn(WarpcageWarning(f"USD: {line}", path=self.path), stacklevel=3)
        if len(seen) > MAX_USD_WARNINGS:
            warnings.warn(
                WarpcageWarning(f"USD: {len(seen) - MAX_USD_WARNINGS} more warning(s) not shown", path=self.path),
                stacklevel=3,
            )
        return False
