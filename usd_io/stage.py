"""Opening, creating and atomically saving USD stages, with warpcage's error types.

Reading: :func:`open_usd_stage` checks and opens the file's layers one by one before composing them
(:mod:`.dependencies`: confinement to a folder, text-layer size limits), with OpenUSD's diagnostics captured
(:mod:`.diagnostics`): nothing USD prints reaches the terminal, and its failures are one-line
:class:`~warpcage.errors.SceneFormatError` messages.

Writers author into an in-memory stage and save it in one step at the end: the root layer is exported to a
temporary file beside the target (same extension, so USD picks the same file format) and renamed over it;
``.usdz`` targets are packed with ``UsdUtils.CreateNewUsdzPackage`` from a temporary ``.usdc`` in a temporary
folder beside the target (named like warpcage's other temporaries, so a killed run's leftovers are cleaned by
the next run). A failed write never leaves a half-written file at the target path.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils

from warpcage.atomic_file import atomic_output_path
from warpcage.camera import UP_AXES, Camera, up_to_y_rotation
from warpcage.confine import ConfineRoot
from warpcage.errors import SceneFormatError

from .dependencies import check_stage_confined, open_checked_layers, outer_file
from .diagnostics import sanitise_text, usd_diagnostics

__all__ = [
    "USD_EXTENSIONS",
    "camera_in_stage_world",
    "create_usd_stage",
    "open_usd_stage",
    "save_usd_stage",
    "source_name",
    "usd_layer_files",
    "stage_from_source",
    "stage_identifier",
    "stage_up_rotation",
]

#: File extensions the readers and writers accept (``.usd`` is written in the binary crate format).
USD_EXTENSIONS = (".usd", ".usda", ".usdc", ".usdz")


def _extension(path: str | os.PathLike) -> str:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in USD_EXTENSIONS:
        raise SceneFormatError(
            f"unsupported USD file extension {ext or '(none)'!r}; use one of {', '.join(USD_EXTENSIONS)}", path=path
        )
    return ext


def stage_identifier(stage: Usd.Stage) -> str:
    """The file path of a stage's root layer (its identifier for in-memory stages), for error messages."""
    layer = stage.GetRootLayer()
    return layer.realPath or layer.identifier


def open_usd_stage(path: str | os.PathLike, *, confine: ConfineRoot = None) -> Usd.Stage:
    """Open a USD file (``.usd``, ``.usda``, ``.usdc``, ``.usdz``) as a fully loaded, composed stage.

    Sublayers, references and payloads are composed by USD, after every layer has been checked and opened
    one by one (:mod:`warpcage.usd_io.dependencies`). A layer already held in memory (by another open stage)
    and not edited is reloaded from disk first, so a file rewritten since is read afresh. USD's diagnostics
    are captured: its warnings (e.g. a reference that cannot be found) become one-line
    :class:`~warpcage.errors.WarpcageWarning` warnings naming the file, never text on stderr.

    Args:
        path: The root file.
        confine: Folder that the root file and every layer it composes (and value clip) must lie in,
            symlinks and ``..`` followed; None for no confinement.

    Raises:
        ConfinementError: the file or one of its dependencies lies outside ``confine``.
        LimitError: a text layer is larger than ``LIMITS.max_text_bytes``.
        SceneFormatError: the file does not exist, has another extension, or is not a readable USD layer.
    """
    path = os.fspath(path)
    _extension(path)
    with usd_diagnostics(path, failure="not a readable USD layer"):
        root, layers = open_checked_layers(path, confine)
        stage = Usd.Stage.Open(root, Usd.Stage.LoadAll)
        del layers  # the stage holds what it composed
    if stage is None:
        raise SceneFormatError("not a readable USD layer", path=path)
    return stage


def usd_layer_files(path: str | os.PathLike, *, confine: ConfineRoot = None) -> list[str]:
    """Every file a USD stage reads: its root layer and each sublayer, reference and payload it composes
    (resolved real paths; a ``.usdz`` package counts as one file). Commands treat all of them as inputs, so
    no output may overwrite one.

    The layers are walked and checked one by one as :func:`open_usd_stage` does, without composing the stage.

    Raises:
        ConfinementError, LimitError, SceneFormatError: as :func:`open_usd_stage`.
    """
    path = os.fspath(path)
    _extension(path)
    files = {os.path.realpath(path)}
    with usd_diagnostics(path, failure="not a readable USD layer"):
        _, layers = open_checked_layers(path, confine)
        for layer in layers:
            if layer.realPath:
                files.add(os.path.realpath(outer_file(layer.realPath)))
    return sorted(files)


def source_name(source: str | os.PathLike | Usd.Stage) -> str | None:
    """The file a reader's ``source`` names (a path as given, or an open stage's root layer), for messages."""
    if isinstance(source, Usd.Stage):
        return stage_identifier(source)
    return os.fspath(source) if isinstance(source, (str, os.PathLike)) else None


def stage_from_source(source: str | os.PathLike | Usd.Stage, confine: ConfineRoot = None) -> Usd.Stage:
    """The stage of a reader's ``source``: a file opened with :func:`open_usd_stage`, or an open stage whose
    used layers are checked against ``confine`` (they were read already; this only refuses to go on).

    Raises:
        ConfinementError, LimitError, SceneFormatError: as :func:`open_usd_stage`.
    """
    if isinstance(source, Usd.Stage):
        check_stage_confined(source, confine)
        return source
    if not isinstance(source, (str, os.PathLike)):
        raise SceneFormatError(f"expected a USD file path or a Usd.Stage, got {type(source).__name__}")
    return open_usd_stage(source, confine=confine)


def stage_up_rotation(up_axis: str) -> np.ndarray:
    """The rotation (3, 3) float64 from the data's frame to the world of a stage made by
    :func:`create_usd_stage` with this ``up_axis``: the identity for y and z (``upAxis`` says it all), a half
    turn about x for -z, the turn that takes the up axis to +y for x, -x and -y.

    Raises:
        SceneFormatError: an unknown up axis.
    """
    word = {"Y": "y", "Z": "z"}.get(up_axis, up_axis)
    if word not in UP_AXES:
        raise SceneFormatError(f"up_axis must be one of {', '.join(UP_AXES)}, got {up_axis!r}")
    if word in ("y", "z"):
        return np.eye(3)
    return np.diag([1.0, -1.0, -1.0]) if word == "-z" else up_to_y_rotation(word)


def camera_in_stage_world(camera: Camera, rotation: np.ndarray) -> Camera:
    """``camera`` (posed in the data's frame) posed in a stage world that is the data turned by ``rotation``."""
    if np.array_equal(rotation, np.eye(3)):
        return camera
    turn_back = np.eye(4)
    turn_back[:3, :3] = np.asarray(rotation, dtype=np.float64).T  # x_data = Rᵀ x_world
    return dataclasses.replace(camera, world_to_camera=np.asarray(camera.world_to_camera) @ turn_back)


def create_usd_stage(
    *,
    up_axis: str = "Y",
    meters_per_unit: float = 1.0,
    default_prim: str = "/Scene",
) -> Usd.Stage:
    """A new in-memory stage with the stage metadata every warpcage file carries.

    Args:
        up_axis: The data's up axis. ``"y"`` / ``"Y"`` and ``"z"`` / ``"Z"`` only set the stage's ``upAxis``
            metadata (data not rotated). ``"-z"`` sets ``upAxis`` Z, and ``"x"``, ``"-x"``, ``"-y"`` set Y, with a
            half or quarter turn on the root prim that takes the data's up to the stage's: every USD tool (and
            warpcage's reader, which applies prim transforms) sees the scene upright.
        meters_per_unit: The stage's ``metersPerUnit`` (1.0: world units are metres; 0.01: centimetres).
        default_prim: Absolute path of a root prim, defined as a ``UsdGeom.Xform`` and set as ``defaultPrim``.

    Raises:
        SceneFormatError: an invalid argument (up axis, unit, prim path).
    """
    rotation = stage_up_rotation(up_axis)
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise SceneFormatError(f"meters_per_unit must be a positive number, got {meters_per_unit!r}")
    root = as_prim_path(default_prim)
    if root.pathElementCount != 1:
        raise SceneFormatError(f"default_prim must be a root prim path such as '/Scene', got {default_prim!r}")
    stage = Usd.Stage.CreateInMemory()
    z_up = {"Y": "y", "Z": "z"}.get(up_axis, up_axis) in ("z", "-z")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if z_up else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    xform = UsdGeom.Xform.Define(stage, root)
    if not np.array_equal(rotation, np.eye(3)):
        matrix = np.eye(4)
        matrix[:3, :3] = rotation.T  # USD transforms row vectors: p' = p · M
        xform.AddTransformOp(opSuffix="upAxis").Set(Gf.Matrix4d(matrix.tolist()))
    stage.SetDefaultPrim(xform.GetPrim())
    return stage


def save_usd_stage(stage: Usd.Stage, path: str | os.PathLike) -> None:
    """Write a stage's root layer to ``path`` atomically; the extension picks the format.

    ``.usda`` is text, ``.usdc`` and ``.usd`` are binary crate files, ``.usdz`` is a USDZ package holding a
    ``.usdc`` layer named after the target (plus any files the layer references).

    Raises:
        SceneFormatError: unsupported extension or a USD error while writing.
        OutputError: the target cannot be written (a folder, an unwritable folder).
    """
    path = os.fspath(path)
    ext = _extension(path)
    with usd_diagnostics(path, failure="USD could not write the file"), atomic_output_path(path) as tmp:
        if ext == ".usdz":
            stem = os.path.splitext(os.path.basename(path))[0] or "scene"
            folder = os.path.splitext(tmp)[0] + ".d"  # a warpcage temporary: cleaned if this run is killed
            os.mkdir(folder)
            try:
                layer_path = os.path.join(folder, f"{stem}.usdc")
                _export(stage, layer_path, path)
                if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(layer_path), tmp):
                    raise SceneFormatError("UsdUtils.CreateNewUsdzPackage failed", path=path)
            finally:
                shutil.rmtree(folder, ignore_errors=True)
        else:
            _export(stage, tmp, path)


def _export(stage: Usd.Stage, path: str, shown: str) -> None:
    if not stage.GetRootLayer().Export(path, comment="written by warpcage"):
        raise SceneFormatError("USD could not export the layer", path=shown)


def authored_type(value: object, attr: Usd.Attribute | None = None) -> str:
    """The type an attribute was authored with (``string[]``, ``float``) for messages: the strongest spec's
    type name when ``attr`` is given (a schema attribute reports the schema's type, not the authored one),
    else the USD type of the value read."""
    if attr is not None:
        try:
            specs = attr.GetPropertyStack(Usd.TimeCode.Default())
            if specs and specs[0].typeName:
                return str(specs[0].typeName)
        except Exception:  # noqa: BLE001, S110 - fall back to the value's type
            pass
    try:
        name = str(Sdf.GetValueTypeNameForValue(value))
    except Exception:  # noqa: BLE001 - any value: fall back to its Python type
        name = ""
    return name or type(value).__name__


def describe_name(name: object, limit: int = 120) -> str:
    """A prim path, property or token name from a file, made printable for a one-line message."""
    return sanitise_text(str(name), limit)


# ---------------------------------------------------------------- helpers shared by the readers and writers
def as_prim_path(text: str | Sdf.Path) -> Sdf.Path:
    path = Sdf.Path(str(text))
    if path.isEmpty or not path.IsAbsolutePath() or not path.IsPrimPath():
        raise SceneFormatError(f"{str(text)!r} is not an absolute USD prim path such as '/Scene/Splats'")
    return path


def define_ancestors(stage: Usd.Stage, path: str | Sdf.Path) -> Sdf.Path:
    """Define every missing ancestor of ``path`` as a ``UsdGeom.Xform``; returns ``path`` as an ``Sdf.Path``."""
    path = as_prim_path(path)
    if path.pathElementCount < 2:
        return path
    for ancestor in path.GetParentPath().GetPrefixes():
        if not stage.GetPrimAtPath(ancestor).IsValid():
            UsdGeom.Xform.Define(stage, ancestor)
    return path


def time_code(time: float | None) -> Usd.TimeCode:
    """``Usd.TimeCode.Default()`` for ``None``, else the numeric time code."""
    if time is None:
        return Usd.TimeCode.Default()
    if not np.isfinite(time):
        raise SceneFormatError(f"time must be a finite number, got {time!r}")
    return Usd.TimeCode(float(time))


def get_value(attr: Usd.Attribute, time: Usd.TimeCode):
    """The attribute's value at ``time``; at the default time an attribute that only has time samples gives
    its earliest sample. ``None`` when it has no value at all."""
    if not attr or not attr.IsValid():
        return None
    value = attr.Get(time)
    if value is None and time.IsDefault():
        value = attr.Get(Usd.TimeCode.EarliestTime())
    return value


def world_matrix(prim: Usd.Prim, time: Usd.TimeCode) -> np.ndarray:
    """The prim's local-to-world transform as a 4×4 float64 matrix acting on column vectors (x' = M x)."""
    gf = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time) if prim.IsA(UsdGeom.Xformable) else Gf.Matrix4d(1)
    return np.array(gf, dtype=np.float64).T


def set_matrix_xform(prim: Usd.Prim, local_to_world: np.ndarray, time: Usd.TimeCode) -> None:
    """Author a single ``xformOp:transform`` making the prim's world transform ``local_to_world`` (4×4,
    column vectors), compensating for the parent's world transform."""
    xformable = UsdGeom.Xformable(prim)
    parent = UsdGeom.Xformable(prim.GetParent()) if prim.GetParent().IsA(UsdGeom.Xformable) else None
    parent_to_world = (
        np.array(parent.ComputeLocalToWorldTransform(time), dtype=np.float64).T if parent is not None else np.eye(4)
    )
    local = np.linalg.solve(parent_to_world, local_to_world)
    ops = xformable.GetOrderedXformOps()
    if len(ops) == 1 and ops[0].GetOpType() == UsdGeom.XformOp.TypeTransform:
        op = ops[0]
    else:
        xformable.ClearXformOpOrder()
        op = xformable.AddTransformOp(UsdGeom.XformOp.PrecisionDouble)
    op.Set(Gf.Matrix4d(local.T.tolist()), time)
