"""Reading only what the user allows: keep every file an input refers to inside one folder tree.

A pipeline tool reads a scene and the files it names (USD sublayers, references and payloads; sketches and
cameras named by a keyframes file; ONNX graphs named by a guidance manifest). When warpcage is *confined* to a
folder (``--confine DIR`` on the command line, ``confine=`` in the API, always in server mode), every such path
is resolved (symlinks followed) and must lie inside that folder; an escape is a
:class:`~warpcage.errors.ConfinementError` naming the file that refers to it and the offending path, raised
before anything is read from it.
"""

from __future__ import annotations

import os

from .errors import ConfinementError, WarpcageError

__all__ = ["ConfineRoot", "confine_root", "check_confined", "resolve_relative_entry"]

#: A folder to stay inside, or None for no confinement.
ConfineRoot = str | os.PathLike | None


def confine_root(confine: ConfineRoot) -> str | None:
    """The resolved absolute folder of a ``confine=`` argument, or None when not confined.

    Raises:
        ConfinementError: ``confine`` is not an existing folder.
    """
    if confine is None:
        return None
    root = os.path.realpath(os.fspath(confine))
    if not os.path.isdir(root):
        raise ConfinementError("the confinement folder does not exist or is not a folder", path=os.fspath(confine))
    return root


def _realpath(path: str, shown: str | os.PathLike, what: str) -> str:
    """``os.path.realpath``, with names no file can have (NUL, unencodable characters) as a project error."""
    try:
        return os.path.realpath(path)
    except (ValueError, UnicodeError):
        raise WarpcageError(f"{what}: not a valid file name (a NUL or an unencodable character)", path=shown) from None


def _inside(path: str, root: str) -> bool:
    try:
        return os.path.commonpath([path, root]) == root
    except ValueError:  # different drives on Windows
        return False


def check_confined(
    path: str | os.PathLike, confine: ConfineRoot, *, source: str | os.PathLike | None = None, what: str = "file"
) -> str:
    """Return ``path`` resolved (symlinks followed) after checking that it lies inside ``confine``.

    Args:
        path: The file to be read.
        confine: The folder to stay inside, or None (no check; the path is returned resolved).
        source: The file that named ``path`` (a keyframes file, a USD layer), named in the error; None for a
            path given directly by the user.
        what: What ``path`` is, for the message ("sketch", "sublayer").

    Raises:
        ConfinementError: ``path`` resolves outside ``confine``.
    """
    resolved = _realpath(os.fspath(path), source if source is not None else path, what)
    root = confine_root(confine)
    if root is not None and not _inside(resolved, root):
        if source is None:
            raise ConfinementError(f"the {what} is outside the confined folder {root}", path=path)
        raise ConfinementError(f"{what} {os.fspath(path)!r} is outside the confined folder {root}", path=source)
    return resolved


def resolve_relative_entry(entry: str, source: str | os.PathLike, confine: ConfineRoot, *, what: str) -> str:
    """Resolve a path written inside a file (``entry``) relative to that file's folder.

    Unconfined, absolute entries are used as they are and relative ones are joined to ``source``'s folder.
    Confined, absolute entries are errors, and relative ones must resolve (``..`` and symlinks followed) inside
    ``confine``.

    Args:
        entry: The path as written in the file.
        source: The file that holds the entry (named in errors).
        confine: The folder to stay inside, or None.
        what: What the entry names, for the message ("keyframe 2 sketch").

    Raises:
        ConfinementError: a confined entry is absolute or resolves outside ``confine``.
    """
    base = os.path.dirname(os.path.abspath(os.fspath(source)))
    if confine is not None and (os.path.isabs(entry) or entry.startswith("~") or "\\" in entry[:2]):
        raise ConfinementError(f"{what} {entry!r} is an absolute path, not allowed when confined", path=source)
    joined = entry if os.path.isabs(entry) else os.path.join(base, entry)
    resolved = _realpath(joined, source, f"{what} {entry!r}")
    root = confine_root(confine)
    if root is not None and not _inside(resolved, root):
        how = "climbs out with '..' to" if ".." in entry.replace("\\", "/").split("/") else "resolves to"
        raise ConfinementError(f"{what} {entry!r} {how} {resolved}, outside the confined folder {root}", path=source)
    return resolved
