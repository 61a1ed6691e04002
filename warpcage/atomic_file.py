"""Safe outputs: atomic files, all-or-nothing output folders, and checks made before any work is done.

Guarantees (the README's "What warpcage guarantees" lists them for users):

- **Atomic files.** :func:`atomic_output` / :func:`atomic_output_path` write to a temporary file beside the
  target and rename it over the target, so a failure (an exception, a full disk, a killed process) never leaves a
  half-written file: the target holds the old file (or nothing) or the complete new one. New files get the
  permissions the user's umask gives (``0o666 & ~umask``), as ``open()`` would. A target that is a symbolic link is
  written *through* the link (the file it points to is replaced; the link stays a link).
- **All-or-nothing folders.** :class:`OutputFolder` stages every file of a run in a hidden folder inside the output
  folder and moves them into place only when all of them are written. A failure removes the staged files and
  leaves the folder as it was. The move is journalled: a run killed while moving is completed by the next run that
  writes to the folder (or by :func:`recover_output_folder`), so the folder never stays a mix of two runs.
- **Stale temporaries** of killed runs (this host's processes that no longer exist) are removed by the next run.
- **Checks first.** :func:`check_outputs` refuses, before any work, an output that is (or links to, or is a hard
  link of) one of the command's inputs, an output that is a folder, two outputs that are one file, and a folder
  that cannot be written.

Every failure is an :class:`~warpcage.errors.OutputError` naming the target (never a hidden temporary file).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import socket
from typing import IO, Iterable, Iterator, Mapping

from .errors import OutputError

__all__ = [
    "atomic_output",
    "atomic_output_path",
    "OutputFolder",
    "recover_output_folder",
    "check_outputs",
    "check_writable_folder",
    "default_file_mode",
]

#: Marks warpcage's temporaries: ``.<name>.warpcage-tmp-<host>-<pid>-<token>[.<ext>]`` files and
#: ``.warpcage-tmp-<host>-<pid>-<token>`` staging folders.
_TAG = "warpcage-tmp"
_OWNER = re.compile(rf"{_TAG}-(?P<host>[A-Za-z0-9]+)-(?P<pid>[0-9]+)-[0-9a-f]+")
_COMMIT_FILE = "COMMIT.json"


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:32] or "host"


def _token() -> str:
    return f"{_TAG}-{_host()}-{os.getpid()}-{secrets.token_hex(4)}"


def default_file_mode() -> int:
    """The permission bits a new file gets from the process umask (``0o666 & ~umask``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:  # Linux: read without changing the umask
            for line in status:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _owner_is_gone(name: str) -> bool:
    """True for a warpcage temporary of this host whose process no longer exists."""
    match = _OWNER.search(name)
    if match is None or match["host"] != _host():
        return False
    pid = int(match["pid"])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # exists but belongs to someone else
        return False
    return False


def _write_target(path: str) -> str:
    """The file that writing ``path`` replaces: ``path`` itself, or what a symbolic link at ``path`` points to."""
    if os.path.isdir(path):
        raise OutputError("is a folder, not a file", path=path)
    target = os.path.realpath(path) if os.path.islink(path) else os.path.abspath(path)
    if os.path.isdir(target):
        raise OutputError(f"links to a folder ({target}), not a file", path=path)
    return target


def _make_folder(folder: str, shown: str) -> None:
    try:
        os.makedirs(folder, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"cannot create the folder {folder}: a file is in the way", path=shown) from None
    except OSError as exc:
        raise OutputError(f"cannot create the folder {folder}: {exc.strerror or exc}", path=shown) from None


def _temporary_beside(target: str, shown: str, keep_extension: bool) -> tuple[int, str]:
    folder, name = os.path.split(target)
    _make_folder(folder, shown)
    base, ext = os.path.splitext(name)
    temp = os.path.join(folder, f".{base}.{_token()}{ext if keep_extension else ''}")
    try:
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, default_file_mode())
    except OSError as exc:
        raise OutputError(f"cannot write into {folder}: {exc.strerror or exc}", path=shown) from None
    return fd, temp


def _replace(temp: str, target: str, shown: str) -> None:
    try:
        os.replace(temp, target)
    except OSError as exc:
        raise OutputError(f"cannot replace the file: {exc.strerror or exc}", path=shown) from None


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open ``path`` for writing atomically.

    Args:
        path: Destination file. Its parent folder is created if missing; a symbolic link is written through.
        mode: ``"wb"`` (binary) or ``"w"`` (text, UTF-8).

    Yields:
        A file object on a temporary file beside the target; on normal exit of the ``with`` block it is flushed,
        synced and renamed over the target; on an exception it is deleted and the target is untouched.

    Raises:
        OutputError: the target is a folder or its folder cannot be created or written.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_output mode must be 'wb' or 'w', got {mode!r}")
    shown = os.fspath(path)
    target = _write_target(shown)
    fd, temp = _temporary_beside(target, shown, keep_extension=False)
    try:
        with os.fdopen(fd, mode, encoding="utf-8" if mode == "w" else None) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        _replace(temp, target, shown)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


@contextlib.contextmanager
def atomic_output_path(path: str | os.PathLike) -> Iterator[str]:
    """Like :func:`atomic_output` but yields a temporary *path* for libraries that write files themselves.

    The temporary path keeps the target's extension (writers such as USD and matplotlib pick the format from
    it). The library must write the file at that path; it is then renamed over the target.

    Raises:
        OutputError: the target is a folder, its folder cannot be written, or the library wrote nothing.
    """
    shown = os.fspath(path)
    target = _write_target(shown)
    fd, temp = _temporary_beside(target, shown, keep_extension=True)
    os.close(fd)
    try:
        yield temp
        if not os.path.isfile(temp):
            raise OutputError("the writer produced no file", path=shown)
        os.chmod(temp, default_file_mode())  # libraries may recreate the file with their own mode
        _replace(temp, target, shown)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


# ---------------------------------------------------------------------------------------------- folders
def recover_output_folder(folder: str | os.PathLike) -> list[str]:
    """Finish or undo what killed warpcage runs left in ``folder``; return what was done, one line each.

    A staging folder whose run had started moving its files (a commit journal is present) is moved into place
    (roll forward: the folder then holds that run's complete outputs); one without a journal is deleted (roll
    back), as are stale temporary files. Only temporaries of this host's processes that no longer exist are
    touched. A missing folder is not an error.
    """
    folder = os.fspath(folder)
    done: list[str] = []
    try:
        entries = sorted(os.listdir(folder))
    except OSError:
        return done
    for name in entries:
        if not name.startswith(".") or not _owner_is_gone(name):
            continue
        path = os.path.join(folder, name)
        if os.path.isdir(path) and not os.path.islink(path):
            journal = os.path.join(path, _COMMIT_FILE)
            if os.path.isfile(journal):
                _roll_forward(folder, path, journal)
                done.append(f"completed the outputs of an interrupted run in {folder}")
            else:
                done.append(f"removed the partial outputs of an interrupted run in {folder}")
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                os.unlink(path)
                done.append(f"removed a stale temporary file {path}")
    return done


def _roll_forward(folder: str, staging: str, journal: str) -> None:
    with open(journal, encoding="utf-8") as handle:
        plan = json.load(handle)
    for name in plan["write"]:
        staged = os.path.join(staging, name)
        if os.path.lexists(staged):
            final = os.path.join(folder, name)
            _move_into_place(staged, final)
    for name in plan["remove"]:
        with contextlib.suppress(FileNotFoundError, IsADirectoryError):
            os.unlink(os.path.join(folder, name))
    os.unlink(journal)


def _move_into_place(staged: str, final: str) -> None:
    target = _write_target(final)
    try:
        os.replace(staged, target)
    except OSError:  # a link to another file system: copy beside the target, then rename there
        with open(staged, "rb") as source, atomic_output(final, "wb") as handle:
            shutil.copyfileobj(source, handle)
        os.unlink(staged)


class OutputFolder:
    """All-or-nothing writing of one run's files into a folder.

    Use as a context manager; write each file at :meth:`path` (a staged path), and on a normal exit of the
    ``with`` block all of them move into the folder together. On an exception nothing in the folder changes
    (a folder this object created is removed again). Files of earlier runs that this run's ``managed`` names
    include but this run did not write are removed at commit, so the folder holds exactly this run's outputs.

    Args:
        folder: The output folder (created if missing).
        managed: Every file name a run of this kind may write (e.g. ``OUTPUT_FILES``), plain names, no folders.

    Raises:
        OutputError: the folder cannot be created or written, or a name is not a plain file name.
    """

    def __init__(self, folder: str | os.PathLike, managed: Iterable[str]):
        self.folder = os.path.abspath(os.fspath(folder))
        self.managed = list(dict.fromkeys(managed))
        for name in self.managed:
            if not name or os.path.basename(name) != name or name in (".", ".."):
                raise OutputError(f"output name {name!r} is not a plain file name", path=self.folder)
        self._created = not os.path.exists(self.folder)
        self._staging: str | None = None
        self.recovered: list[str] = []

    def __enter__(self) -> "OutputFolder":
        check_writable_folder(self.folder)
        self.recovered = recover_output_folder(self.folder)
        _make_folder(self.folder, self.folder)
        self._staging = os.path.join(self.folder, "." + _token())
        try:
            os.mkdir(self._staging)
        except OSError as exc:
            raise OutputError(f"cannot write into the folder: {exc.strerror or exc}", path=self.folder) from None
        return self

    def path(self, name: str) -> str:
        """The staged path to write the output ``name`` at (one of the ``managed`` names)."""
        if self._staging is None:
            raise OutputError("the output folder is not open (use it in a with block)", path=self.folder)
        if name not in self.managed:
            raise OutputError(f"{name!r} is not one of this run's outputs", path=self.folder)
        return os.path.join(self._staging, name)

    def final_path(self, name: str) -> str:
        """Where the output ``name`` lies after the commit."""
        return os.path.join(self.folder, name)

    def __exit__(self, exc_type, exc, tb) -> None:
        staging, self._staging = self._staging, None
        if staging is None:
            return
        if exc_type is not None:
            shutil.rmtree(staging, ignore_errors=True)
            if self._created:
                with contextlib.suppress(OSError):
                    os.rmdir(self.folder)  # only if still empty
            return
        written = [n for n in self.managed if os.path.lexists(os.path.join(staging, n))]
        stale = [n for n in self.managed if n not in written and os.path.isfile(self.final_path(n))]
        journal = os.path.join(staging, _COMMIT_FILE)
        with atomic_output(journal, "w") as handle:  # from here on, a killed run is completed by the next one
            json.dump({"write": written, "remove": stale}, handle)
        _roll_forward(self.folder, staging, journal)
        shutil.rmtree(staging, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- checks
def check_writable_folder(folder: str | os.PathLike) -> None:
    """Check, before any work, that files can be created in ``folder`` (or in the nearest existing ancestor
    when it does not exist yet); a probe file is created and removed.

    Raises:
        OutputError: a file is in the way of the folder, or the folder cannot be written.
    """
    shown = os.fspath(folder)
    probe_in = os.path.abspath(shown)
    while not os.path.exists(probe_in):
        parent = os.path.dirname(probe_in)
        if parent == probe_in:
            break
        probe_in = parent
    if not os.path.isdir(probe_in):
        raise OutputError(f"{probe_in} is a file, not a folder", path=shown)
    probe = os.path.join(probe_in, f".probe.{_token()}")
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as exc:
        raise OutputError(f"cannot write into {probe_in}: {exc.strerror or exc}", path=shown) from None
    with contextlib.suppress(OSError):
        os.unlink(probe)


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(outputs: Mapping[str, str | os.PathLike | None], inputs: Iterable[str | os.PathLike | None]) -> None:
    """Refuse, before any work is done, outputs that would damage an input or cannot be written.

    Args:
        outputs: What each output is (``"--out"``, ``"deformed.ply"``) → its file path; None entries are skipped.
        inputs: Every file the command reads (scene, camera, sketch, cage, layers, ...); None entries skipped.

    Raises:
        OutputError: an output is, links to or is a hard link of an input; two outputs are one file; an output
            is a folder; an output's folder cannot be written.
    """
    input_paths = [os.fspath(p) for p in inputs if p is not None]
    seen: dict[str, str] = {}
    for label, path in outputs.items():
        if path is None:
            continue
        path = os.fspath(path)
        if os.path.isdir(path):
            raise OutputError(f"the output {label} is a folder, not a file", path=path)
        final = os.path.realpath(path)
        if final in seen:
            raise OutputError(f"the outputs {seen[final]} and {label} are the same file", path=path)
        seen[final] = label
        for source in input_paths:
            if final == os.path.realpath(source) or (os.path.exists(path) and _same_file(path, source)):
                raise OutputError(f"the output {label} would overwrite the input {source}", path=path)
        check_writable_folder(os.path.dirname(final) or ".")
