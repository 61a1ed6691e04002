"""Opening a USD file's layers one by one, checking each before it is opened.

``UsdUtils.ComputeAllDependencies`` cannot be used to vet a stage: it opens every layer it finds. So
:func:`open_checked_layers` walks the dependencies itself, as USD's composition would find them:

1. the root file must lie inside the confined folder (when confined) and be a regular file;
2. every layer opened is first sized: a text layer (``.usda``, a text ``.usd``, a text layer inside a
   ``.usdz``) above ``LIMITS.max_text_bytes`` is a :class:`~warpcage.errors.LimitError`, before it is parsed;
3. each opened layer's composition dependencies (``GetCompositionAssetDependencies``: sublayers, references
   and payloads, those inside variants included) are anchored to that layer with
   ``Sdf.ComputeAssetPathRelativeToLayer`` and resolved with the stage's default resolver context, exactly as
   composition does; under confinement the resolved file (for a path inside a ``.usdz``, the package file)
   must lie inside the folder, symlinks and ``..`` followed;
4. under confinement the value-clip asset paths of every prim spec (``clips``: ``assetPaths``,
   ``manifestAssetPath``, and the files a ``templateAssetPath`` can match) are checked the same way — USD opens
   them lazily, when values are read — and asset-path expressions (```...```), whose value depends on
   stage variables, are refused;
5. the checked layer is opened (``Sdf.Layer.FindOrOpen``; a layer already held in memory and not edited is
   reloaded from disk so a rewritten file is read afresh) and walked in turn.

The layers stay open while the caller composes the stage, so ``Usd.Stage.Open`` finds them in the layer
registry and opens no file of its own. Dependencies that do not resolve, or that are not readable layers, are
left to USD, which composes without them and warns (captured by :mod:`.diagnostics`).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
import re
import subprocess
import sys
import tempfile
from collections import deque

import numpy as np
from pxr import Ar, Sdf, Usd

from warpcage.confine import ConfineRoot, confine_root
from warpcage.errors import ConfinementError, SceneFormatError
from warpcage.limits import LIMITS, check_limit

from .diagnostics import sanitise_text

__all__ = ["check_stage_confined", "crate_canary", "open_checked_layers", "outer_file", "text_nesting_depth"]

_CRATE_MAGIC = b"PXR-USDC"
_ZIP_MAGIC = b"PK\x03\x04"


def _inside(path: str, root: str) -> bool:
    try:
        return os.path.commonpath([path, root]) == root
    except ValueError:
        return False


def outer_file(path: str) -> str:
    """The filesystem file of a resolved path: the package of a package-relative path, else the path."""
    return Ar.SplitPackageRelativePathOuter(path)[0] if Ar.IsPackageRelativePath(path) else path


def _named(kind: str, entry: str) -> str:
    """``kind @entry@`` for messages (the entry as written in the file, made printable); empty for the root."""
    return "" if kind == "stage" else f"{kind} @{sanitise_text(entry, 200)}@"


def _layer_name(layer: Sdf.Layer) -> str:
    name = os.path.basename(outer_file(layer.realPath or layer.identifier))
    if Ar.IsPackageRelativePath(layer.identifier):
        name += f"[{Ar.SplitPackageRelativePathOuter(layer.identifier)[1]}]"
    return name


class _Walk:
    def __init__(self, stage_path: str, confine: ConfineRoot, *, in_child: bool = False):
        self.stage_path = stage_path
        self.root = confine_root(confine)
        self.resolver = Ar.GetResolver()
        self.layers: list[Sdf.Layer] = []
        self.seen: set[str] = set()
        self.confine = confine
        self.canary_run = in_child  # the crash canary runs (once) before the first binary layer is opened

    # ------------------------------------------------------------ checks
    def confined(self, file: str, kind: str, entry: str, layer: Sdf.Layer | None) -> None:
        """Raise ConfinementError when ``file`` (resolved, symlinks followed) is outside the folder."""
        if self.root is None:
            return
        real = os.path.realpath(file)
        if not _inside(real, self.root):
            where = "" if layer is None or layer is self.layers[0] else f" (in {_layer_name(layer)})"
            raise ConfinementError(
                f"{_named(kind, entry)}{where} resolves to {real}, outside the confined folder {self.root}",
                path=self.stage_path,
            )

    def sized(self, resolved: str, kind: str, entry: str) -> None:
        """Refuse a text layer above LIMITS.max_text_bytes, and a dependency that is not a regular file."""
        file = outer_file(resolved)
        if not os.path.isfile(file):
            raise SceneFormatError(f"{_named(kind, entry) or 'the stage'} is not a regular file", path=self.stage_path)
        if Ar.IsPackageRelativePath(resolved):
            target = resolved
        elif os.path.splitext(file)[1].lower() == ".usdz":
            try:
                package = Sdf.ZipFile.Open(file)
                names = list(package.GetFileNames()) if package else []
            except Exception:  # noqa: BLE001 - not a zip archive: USD reports it when it opens the layer
                names = []
            if not names:
                return
            target = Ar.JoinPackageRelativePath([file, names[0]])  # a package's root layer is its first file
        else:
            target = file
        asset = self.resolver.OpenAsset(Ar.ResolvedPath(target))
        if asset is None:
            return  # unreadable: USD reports it
        size = asset.GetSize()
        head = asset.Read(min(size, 8), 0) if size else b""
        if head.startswith((_CRATE_MAGIC, _ZIP_MAGIC)):
            if self.root is not None and not self.canary_run:
                self.canary_run = True
                crate_canary(self.stage_path, self.confine)
            return
        label = f"{_named(kind, entry)}: " if _named(kind, entry) else ""
        check_limit(size, "max_text_bytes", f"{label}text layer bytes", path=self.stage_path)
        depth = text_nesting_depth(asset.Read(size, 0) if size else b"")
        check_limit(depth, "max_usd_nesting_depth", f"{label}nesting depth of {{ }} [ ] ( )", path=self.stage_path)

    # ------------------------------------------------------------ opening
    def open(self, identifier: str, kind: str, entry: str) -> Sdf.Layer | None:
        layer = Sdf.Layer.Find(identifier)
        if layer is not None and not layer.dirty and not layer.anonymous:
            layer.Reload(force=True)
        elif layer is None:
            layer = Sdf.Layer.FindOrOpen(identifier)
        return layer

    def dependency(self, layer: Sdf.Layer, entry: str, kind: str) -> None:
        if not entry:
            return
        if entry.startswith("`"):
            if self.root is not None:
                raise ConfinementError(
                    f"{_named(kind, entry)} is an expression; expressions cannot be checked and are "
                    "not allowed when confined",
                    path=self.stage_path,
                )
            return
        if Sdf.Layer.IsAnonymousLayerIdentifier(entry):
            return
        identifier = Sdf.ComputeAssetPathRelativeToLayer(layer, entry)
        layer_path = Sdf.Layer.SplitIdentifier(identifier)[0]
        resolved = str(self.resolver.Resolve(layer_path))
        candidate = resolved or layer_path
        if os.path.isabs(outer_file(candidate)):
            self.confined(outer_file(candidate), kind, entry, layer)
        if not resolved or identifier in self.seen:
            return
        self.sized(resolved, kind, entry)
        self.seen.add(identifier)
        try:
            opened = self.open(identifier, kind, entry)
        except Exception:  # noqa: BLE001 - a broken dependency is composed around by USD, which warns
            return
        if opened is not None:
            self.layers.append(opened)

    def clips(self, layer: Sdf.Layer) -> None:
        """Check the value-clip files named by the layer's prim specs (under confinement only)."""
        found: list[tuple[str, str]] = []

        def visit(path: Sdf.Path) -> None:
            if not (path.IsPrimPath() or path.IsPrimVariantSelectionPath()):
                return
            spec = layer.GetObjectAtPath(path)
            if spec is None or "clips" not in spec.ListInfoKeys():
                return
            for clip_set in dict(spec.GetInfo("clips")).values():
                if not isinstance(clip_set, dict):
                    continue
                for asset in clip_set.get("assetPaths", ()) or ():
                    found.append(("value clip", getattr(asset, "authoredPath", None) or str(asset)))
                manifest = clip_set.get("manifestAssetPath")
                if manifest is not None:
                    found.append(("clip manifest", getattr(manifest, "authoredPath", None) or str(manifest)))
                template = clip_set.get("templateAssetPath")
                if isinstance(template, str) and template:
                    found.append(("clip template", template))

        layer.Traverse(Sdf.Path.absoluteRootPath, visit)
        for kind, entry in found:
            if entry.startswith("`"):
                raise ConfinementError(
                    f"{_named(kind, entry)} is an expression; not allowed when confined", path=self.stage_path
                )
            if kind != "clip template":
                identifier = Sdf.ComputeAssetPathRelativeToLayer(layer, entry)
                resolved = str(self.resolver.Resolve(Sdf.Layer.SplitIdentifier(identifier)[0])) or identifier
                if os.path.isabs(outer_file(resolved)):
                    self.confined(outer_file(resolved), kind, entry, layer)
                continue
            folder_part, name_part = os.path.split(entry)
            if "#" in folder_part:
                raise ConfinementError(
                    f"{_named(kind, entry)} has '#' in its folder; not allowed when confined", path=self.stage_path
                )
            anchored = Sdf.ComputeAssetPathRelativeToLayer(
                layer, os.path.join(folder_part, "x") if folder_part else "x"
            )
            folder = os.path.dirname(outer_file(anchored))
            if not os.path.isabs(folder):
                continue
            self.confined(folder, kind, entry, layer)
            pattern = name_part.replace("#", "[0-9]")
            with os.scandir(folder) if os.path.isdir(folder) else _empty() as files:
                for item in files:
                    if fnmatch.fnmatchcase(item.name, pattern):
                        self.confined(item.path, kind, entry, layer)

    # ------------------------------------------------------------ the walk
    def run(self) -> Sdf.Layer:
        path = self.stage_path
        if self.root is not None and not _inside(os.path.realpath(path), self.root):
            raise ConfinementError(
                f"the stage resolves to {os.path.realpath(path)}, outside the confined folder {self.root}", path=path
            )
        if not os.path.isfile(path):
            raise SceneFormatError(
                "file does not exist" if not os.path.exists(path) else "is not a regular file", path=path
            )
        self.sized(os.path.abspath(path), "stage", path)
        root = self.open(path, "stage", path)
        if root is None:
            raise SceneFormatError("not a readable USD layer", path=path)
        self.layers.append(root)
        self.seen.add(root.identifier)
        queue = deque([root])
        while queue:
            layer = queue.popleft()
            before = len(self.layers)
            for entry in layer.GetCompositionAssetDependencies():
                self.dependency(layer, entry, _dependency_kind(layer, entry))
            if self.root is not None:
                self.clips(layer)
            queue.extend(self.layers[before:])
        return root


# ---------------------------------------------------------------- text layers: bracket nesting
#: Strings, comments and asset paths of the text format, whose brackets do not nest.
_INERT = re.compile(
    rb'"""(?:[^"\\]|\\.|"(?!""))*(?:"""|\Z)'
    rb"|'''(?:[^'\\]|\\.|'(?!''))*(?:'''|\Z)"
    rb'|"(?:[^"\\\n]|\\.)*"?'
    rb"|'(?:[^'\\\n]|\\.)*'?"
    rb"|@@@.*?(?:@@@|\Z)|@[^@\n]*@?"
    rb"|#[^\n]*|//[^\n]*|/\*.*?(?:\*/|\Z)",
    re.DOTALL,
)
_BRACKETS = np.zeros(256, dtype=np.int8)
_BRACKETS[list(b"[{(")] = 1
_BRACKETS[list(b"]})")] = -1
_NOT_BRACKETS = bytes(sorted(set(range(256)) - set(b"[]{}()")))


def text_nesting_depth(text: bytes) -> int:
    """Deepest nesting of ``{ }``, ``[ ]`` and ``( )`` in a USD text layer, outside strings, comments and
    asset paths. OpenUSD's recursive-descent text parser overflows the C stack (a segmentation fault, not an
    error) on nesting in the hundreds of thousands, which a 400 KB file reaches; readers check this first.
    About 0.3 s for a 75 MB layer (100k splats with SH degree 3)."""
    pieces = []
    pos = 0
    for match in _INERT.finditer(text):
        start, end = match.span()
        if start > pos:
            pieces.append(text[pos:start].translate(None, _NOT_BRACKETS))
        pos = end
    pieces.append(text[pos:].translate(None, _NOT_BRACKETS))
    codes = np.frombuffer(b"".join(pieces), dtype=np.uint8)
    if not len(codes):
        return 0
    running = np.cumsum(_BRACKETS[codes], dtype=np.int64 if len(codes) >= 2**31 else np.int32)
    return max(int(running.max()), 0)


# ---------------------------------------------------------------- binary layers: a crash canary
#: The child process of :func:`crate_canary`: load warpcage's limits, errors and this module without the rest
#: of the package (no Warp), then run :func:`canary_child`.
_CANARY = r"""
import json, sys, types
args = json.loads(sys.stdin.buffer.read())
try:
    import resource
    resource.setrlimit(resource.RLIMIT_DATA, (args["memory"], args["memory"]))
except Exception:
    pass
for name, folder in args["packages"].items():
    module = types.ModuleType(name)
    module.__path__ = [folder]
    sys.modules[name] = module
from warpcage.limits import set_limits
set_limits(**args["limits"])
from warpcage.usd_io.dependencies import canary_child
sys.exit(canary_child(args["path"], args["confine"]))
"""
#: (root file, size, mtime, confinement) of stages the canary has read without trouble in this process.
_CANARY_PASSED: set[tuple[str, int, int, str | None]] = set()
#: Exit status of the child when it ran out of its memory bound.
_CANARY_OUT_OF_MEMORY = 7


def canary_child(path: str, confine: str) -> int:
    """In the child process: walk, compose and read every attribute value (each time sample too).

    Returns:
        0 when all went well or with an error this process reports itself (the parent's own reading meets
        it again), :data:`_CANARY_OUT_OF_MEMORY` when memory ran out. A crash ends the process instead.
    """
    try:
        walk = _Walk(path, confine, in_child=True)
        with Ar.ResolverContextBinder(walk.resolver.CreateDefaultContextForAsset(path)):
            root = walk.run()
        stage = Usd.Stage.Open(root, Usd.Stage.LoadAll)
        from pxr import UsdGeom

        xforms = UsdGeom.XformCache()
        for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
            prim.GetAppliedSchemas()
            prim.GetPropertyNames()
            if prim.IsA(UsdGeom.Imageable):
                UsdGeom.Imageable(prim).ComputePurpose()
            if prim.IsA(UsdGeom.Xformable):
                xforms.GetLocalToWorldTransform(prim)
            for attr in prim.GetAttributes():
                try:
                    attr.Get()
                    for time in attr.GetTimeSamples():
                        attr.Get(time)
                except MemoryError:
                    raise
                except Exception as exc:  # noqa: BLE001 - the parent reports data errors itself
                    if _out_of_memory(exc):
                        raise MemoryError from None
                    continue
    except MemoryError:
        return _CANARY_OUT_OF_MEMORY
    except Exception as exc:  # noqa: BLE001 - project errors and USD errors: the parent meets them again
        return _CANARY_OUT_OF_MEMORY if _out_of_memory(exc) else 0
    return 0


def _out_of_memory(exc: BaseException) -> bool:
    """True for OpenUSD's report of a failed allocation (a ``std::bad_alloc`` caught inside a reader)."""
    return "bad_alloc" in str(exc)


def crate_canary(stage_path: str, confine: ConfineRoot) -> None:
    """Walk, compose and read a confined stage in a child process before this process opens a binary layer.

    OpenUSD 26 crashes (a segmentation fault, or a fatal error that aborts) or allocates without bound on some
    corrupt crate files, in ``GetCompositionAssetDependencies``, composition and value reads alike, roughly
    once in a thousand random byte changes of a small file. A crash in the child becomes a one-line error here
    instead of the end of this process. The child applies the same confinement and limits (it reads only what
    this process would), has at most 768 MiB + 32 × the root file's size of heap (``RLIMIT_DATA``) and 120 s + 10 s per
    100 MB of root file, and prints nothing. Skipped where ``sys.executable`` is not a Python interpreter (a
    DCC's embedded Python).

    Raises:
        SceneFormatError: the child crashed, ran out of its memory bound, or timed out.
    """
    executable = sys.executable or ""
    if not os.path.basename(executable).lower().startswith("python"):
        return
    import warpcage

    outer = outer_file(os.path.abspath(stage_path))
    info = os.stat(outer)
    size = info.st_size
    passed_key = (os.path.realpath(outer), info.st_size, info.st_mtime_ns, confine_root(confine))
    if passed_key in _CANARY_PASSED:  # this file, unchanged, already read safely in a child (one command reads
        return  # a stage twice: once to list its layers as inputs, once to load it)
    memory = 768 * 2**20 + 32 * size  # heap and anonymous mappings; Python and OpenUSD start at ~160 MiB
    timeout = 120.0 + 10.0 * size / 1e8
    request = {
        "path": stage_path,
        "confine": confine_root(confine),
        "limits": dataclasses.asdict(LIMITS),
        "memory": memory,
        "packages": {"warpcage": next(iter(warpcage.__path__)), "warpcage.usd_io": os.path.dirname(__file__)},
    }
    with tempfile.TemporaryDirectory(prefix="warpcage-canary-") as scratch:  # USD's crash report lands here
        environment = dict(
            os.environ,
            TMPDIR=scratch,
            TEMP=scratch,
            TMP=scratch,
            OPENBLAS_NUM_THREADS="1",
            OMP_NUM_THREADS="1",
            PXR_WORK_THREAD_LIMIT="2",
        )
        try:
            done = subprocess.run(
                [executable, "-c", _CANARY],
                input=json.dumps(request).encode(),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env=environment,
                timeout=timeout,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise SceneFormatError(
                f"USD took more than {timeout:.0f} s to read the file in a test process; it is not read",
                path=stage_path,
            ) from None
        except OSError:
            return  # no child process here: read in this process as without confinement
    if done.returncode == 0:
        _CANARY_PASSED.add(passed_key)
    if done.returncode == _CANARY_OUT_OF_MEMORY:
        raise SceneFormatError(
            f"USD needed more than {memory / 2**30:.1f} GiB to read the file in a test process "
            "(corrupt array sizes?); it is not read",
            path=stage_path,
        )
    if done.returncode != 0:
        how = f"signal {-done.returncode}" if done.returncode < 0 else f"exit status {done.returncode}"
        raise SceneFormatError(
            f"USD crashed ({how}) reading the file in a test process: the file is corrupt; it is not read",
            path=stage_path,
        )


class _empty:
    def __enter__(self):
        return iter(())

    def __exit__(self, *exc) -> None:
        return None


def _dependency_kind(layer: Sdf.Layer, entry: str) -> str:
    return "sublayer" if entry in list(layer.subLayerPaths) else "reference or payload"


def open_checked_layers(path: str | os.PathLike, confine: ConfineRoot = None) -> tuple[Sdf.Layer, list[Sdf.Layer]]:
    """Open the root layer of a USD file and every layer it composes, checking each first (module docstring).

    Must run inside :func:`~warpcage.usd_io.diagnostics.usd_diagnostics` (it calls OpenUSD).

    Args:
        path: The root USD file.
        confine: Folder every file must lie in (symlinks followed), or None for no confinement.

    Returns:
        (root layer, every layer opened); keep the list alive until the stage is composed.

    Raises:
        ConfinementError: the root file or a dependency lies outside ``confine``, or an asset-path expression
            appears under confinement; the message names the stage and the entry as written.
        LimitError: a text layer is larger than ``LIMITS.max_text_bytes``.
        SceneFormatError: the root file is missing or not a regular file, or a dependency resolves to
            something that is not a regular file (a folder, a FIFO).
    """
    path = os.fspath(path)
    walk = _Walk(path, confine)
    context = walk.resolver.CreateDefaultContextForAsset(path)
    with Ar.ResolverContextBinder(context):
        root = walk.run()
    return root, walk.layers


def check_stage_confined(stage: Usd.Stage, confine: ConfineRoot) -> None:
    """Check that every file layer an already open stage uses lies inside ``confine`` (None: no check).

    An open stage has already read its layers, so this can only refuse to go on: pass a path instead of a
    stage to have dependencies checked before they are opened.

    Raises:
        ConfinementError: a used layer (value clips included) lies outside ``confine``.
    """
    root = confine_root(confine)
    if root is None:
        return
    stage_layer = stage.GetRootLayer()
    shown = stage_layer.realPath or stage_layer.identifier
    for layer in stage.GetUsedLayers():
        if layer.anonymous or not layer.realPath:
            continue
        real = os.path.realpath(outer_file(layer.realPath))
        if not _inside(real, root):
            raise ConfinementError(
                f"layer {layer.identifier} resolves to {real}, outside the confined folder {root}", path=shown
            )
