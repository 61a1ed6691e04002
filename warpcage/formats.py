"""File formats that plug into warpcage, looked up by file extension.

warpcage reads and writes PLY, ``.splat``, OBJ, OFF and STL with its own code (:mod:`warpcage.scene_io`,
:mod:`warpcage.cage_files`). Other formats live in their own package and :func:`register_format` what they
offer when imported; the core asks :func:`format_for` for the callable it needs and never imports them. Which
package provides an extension is data here (:data:`FORMAT_MODULES`): the package is imported by name the first
time a file of that extension is used, so OpenUSD (``pxr``, through :mod:`warpcage.usd_io`) loads only for USD
files.

Contract of each :class:`FileFormat` entry (paths are ``str``; ``confine`` as in :mod:`warpcage.confine`):

* ``read_scene(path, *, confine)`` → :class:`~warpcage.splats.GaussianSplats` (world space, raw 3DGS values).
* ``write_scene(splats, path, *, up=...)`` → None, written atomically; ``up`` (the scene's up axis word) only
  where the format records one.
* ``read_cage(path, *, confine)`` → (vertices [V, 3] float64, faces [F, 3] int32), faces counter-clockwise seen
  from outside, world space.
* ``write_animation(path, **options)`` → None: one time-sampled file; options as
  :func:`warpcage.usd_io.write_usd_animation`.
* ``write_deformation_stage(path, *, splats, cages, cameras)`` → None: splats, cages by name and OpenCV cameras
  by name in one file (the ``deformed.usda`` of :func:`warpcage.write_deformation_outputs`).
* ``layer_files(path, *, confine)`` → every file that reading ``path`` opens (itself included), real paths.
* ``validate(path, *, builtin, confine)`` → a report with ``ok`` and ``format()``.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from typing import TYPE_CHECKING, Any, Callable, Iterable, Literal, Protocol

from .errors import SceneFormatError, WarpcageError

if TYPE_CHECKING:
    from .splats import GaussianSplats

__all__ = [
    "FORMAT_MODULES",
    "FileFormat",
    "FormatNeed",
    "ValidationResult",
    "format_for",
    "format_offers",
    "input_files",
    "register_format",
]

#: Extension (lower case) → (package that registers its format on import, the pip package that package needs).
FORMAT_MODULES: dict[str, tuple[str, str]] = {
    ext: ("warpcage.usd_io", "usd-core") for ext in (".usd", ".usda", ".usdc", ".usdz")
}

#: What a caller can ask a format for: the names of :class:`FileFormat`'s optional fields.
FormatNeed = Literal[
    "read_scene", "write_scene", "read_cage", "write_animation", "write_deformation_stage", "layer_files", "validate"
]

_NEED_WORDS: dict[str, str] = {
    "read_scene": "read splats from",
    "write_scene": "write splats to",
    "read_cage": "read a cage from",
    "write_animation": "write an animation to",
    "write_deformation_stage": "write a deformation stage to",
    "layer_files": "list the files composed by",
    "validate": "validate",
}


class ValidationResult(Protocol):
    """What a format's ``validate`` returns: ``ok`` (no error found) and ``format()`` (the report as text)."""

    @property
    def ok(self) -> bool: ...

    def format(self) -> str: ...


@dataclasses.dataclass(frozen=True)
class FileFormat:
    """What a file format offers for its extensions; every callable is optional (None: not offered).

    The call signatures are listed in the docstring of :mod:`warpcage.formats`.

    Attributes:
        name: Human-readable format name, for messages (``"OpenUSD"``).
        extensions: Lower-case extensions with the dot (``(".usd", ".usda")``).
    """

    name: str
    extensions: tuple[str, ...]
    read_scene: Callable[..., GaussianSplats] | None = None
    write_scene: Callable[[GaussianSplats, str], None] | None = None
    read_cage: Callable[..., tuple[Any, Any]] | None = None
    write_animation: Callable[..., None] | None = None
    write_deformation_stage: Callable[..., None] | None = None
    layer_files: Callable[..., list[str]] | None = None
    validate: Callable[..., ValidationResult] | None = None


_REGISTRY: dict[str, FileFormat] = {}


def register_format(file_format: FileFormat) -> None:
    """Make ``file_format`` the format of each of its extensions (replacing an earlier registration).

    Raises:
        WarpcageError: an extension that is not lower case with a leading dot.
    """
    for ext in file_format.extensions:
        if not (ext.startswith(".") and len(ext) > 1 and ext == ext.lower()):
            raise WarpcageError(f"format {file_format.name!r}: extensions look like '.usda', got {ext!r}")
    for ext in file_format.extensions:
        _REGISTRY[ext] = file_format


def _registered(ext: str, path: str) -> FileFormat | None:
    """The format of ``ext``, importing the package :data:`FORMAT_MODULES` names for it the first time."""
    if ext not in _REGISTRY and ext in FORMAT_MODULES:
        module, package = FORMAT_MODULES[ext]
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name is None or exc.name == module or exc.name.split(".")[0] == "warpcage":
                raise  # a broken install of warpcage itself, not a missing optional package
            raise SceneFormatError(
                f"{ext} files need the {package!r} package (pip install {package})", path=path
            ) from None
    return _REGISTRY.get(ext)


def format_for(path: str | os.PathLike, *, needs: FormatNeed) -> Callable[..., Any]:
    """The callable the format of ``path``'s extension (case-insensitive) offers for ``needs``.

    Args:
        path: The file to be read or written (only its extension is used here).
        needs: Which callable: a field name of :class:`FileFormat`.

    Returns:
        The callable, with the signature listed in :mod:`warpcage.formats`.

    Raises:
        SceneFormatError: no format of that extension offers ``needs`` (the message lists the extensions
            that do), or the package providing the format needs a pip package that is not installed.
    """
    shown = os.fspath(path)
    ext = os.path.splitext(shown)[1].lower()
    file_format = _registered(ext, shown)
    offered = None if file_format is None else getattr(file_format, needs)
    if offered is None:
        raise SceneFormatError(
            f"cannot {_NEED_WORDS[needs]} {ext or '(no extension)'!r} files; use one of {_offering(needs)}", path=shown
        )
    return offered


def _offering(needs: str) -> str:
    """The extensions whose format offers ``needs``, for an error message (installed formats only)."""
    for ext in FORMAT_MODULES:
        try:
            _registered(ext, ext)
        except SceneFormatError:
            pass  # its pip package is missing: not offered here
    able = sorted(e for e, f in _REGISTRY.items() if getattr(f, needs) is not None)
    return ", ".join(able) or "(none installed)"


def format_offers(path: str | os.PathLike, needs: FormatNeed) -> bool:
    """Whether the format of ``path``'s extension offers ``needs`` (see :func:`format_for`).

    Raises:
        SceneFormatError: the extension's format needs a pip package that is not installed.
    """
    shown = os.fspath(path)
    file_format = _registered(os.path.splitext(shown)[1].lower(), shown)
    return file_format is not None and getattr(file_format, needs) is not None


def input_files(paths: Iterable[str | os.PathLike | None], *, confine: str | os.PathLike | None = None) -> list[str]:
    """The files a command reads: ``paths`` (Nones dropped), each checked against ``confine``, plus every file an
    input of a composing format (USD sublayers, references, payloads) brings in, so that no output of the command
    can overwrite any of them (:func:`~warpcage.atomic_file.check_outputs`).

    Raises:
        ConfinementError: a path, or a file it composes, lies outside ``confine``.
    """
    from .confine import check_confined

    kept = [os.fspath(p) for p in paths if p is not None]
    for path in kept:
        check_confined(path, confine, what="input")
    for path in list(kept):
        if os.path.isfile(path) and format_offers(path, "layer_files"):
            kept.extend(format_for(path, needs="layer_files")(path, confine=confine))
    return kept
