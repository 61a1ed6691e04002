"""Opening, creating and atomically saving USD stages, with warpcage's error types.

Writers author into an in-memory stage and save it in one step at the end: the root layer is exported to a
temporary file beside the target (same extension, so USD picks the same file format) and renamed over it;
``.usdz`` targets are packed with ``UsdUtils.CreateNewUsdzPackage`` from a temporary ``.usdc``. A failed
write never leaves a half-written file at the target path.
"""

from __future__ import annotations

import os
import tempfile
from typing import Literal

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdUtils

from warpcage.atomic_file import atomic_output_path
from warpcage.errors import SceneFormatError

__all__ = [
    "USD_EXTENSIONS",
    "create_usd_stage",
    "open_usd_stage",
    "save_usd_stage",
    "stage_identifier",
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


def open_usd_stage(path: str | os.PathLike) -> Usd.Stage:
    """Open a USD file (``.usd``, ``.usda``, ``.usdc``, ``.usdz``) as a fully loaded, composed stage.

    Sublayers, references and payloads are composed by USD. A layer of this path already held in memory
    (by another open stage) is reloaded from disk first, so a file rewritten since is read afresh.

    Raises:
        SceneFormatError: the file does not exist, has another extension, or is not a readable USD layer.
    """
    path = os.fspath(path)
    _extension(path)
    if not os.path.isfile(path):
        raise SceneFormatError("file does not exist", path=path)
    held = Sdf.Layer.Find(path)
    if held is not None and not held.dirty:
        held.Reload(force=True)
    try:
        stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        detail = " ".join(str(exc).split())
        raise SceneFormatError(f"not a readable USD layer ({detail[-300:]})", path=path) from None
    if stage is None:
        raise SceneFormatError("not a readable USD layer", path=path)
    return stage


def create_usd_stage(
    *,
    up_axis: Literal["Y", "Z"] = "Y",
    meters_per_unit: float = 1.0,
    default_prim: str = "/Scene",
) -> Usd.Stage:
    """A new in-memory stage with the stage metadata every warpcage file carries.

    Args:
        up_axis: ``"Y"`` or ``"Z"``: the stage's ``upAxis`` metadata. Data is not rotated; it only states
            which world axis is up.
        meters_per_unit: The stage's ``metersPerUnit`` (1.0: world units are metres; 0.01: centimetres).
        default_prim: Absolute path of a root prim, defined as a ``UsdGeom.Xform`` and set as ``defaultPrim``.

    Raises:
        SceneFormatError: an invalid argument (up axis, unit, prim path).
    """
    if up_axis not in ("Y", "Z"):
        raise SceneFormatError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise SceneFormatError(f"meters_per_unit must be a positive number, got {meters_per_unit!r}")
    root = as_prim_path(default_prim)
    if root.pathElementCount != 1:
        raise SceneFormatError(f"default_prim must be a root prim path such as '/Scene', got {default_prim!r}")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, root).GetPrim())
    return stage


def save_usd_stage(stage: Usd.Stage, path: str | os.PathLike) -> None:
    """Write a stage's root layer to ``path`` atomically; the extension picks the format.

    ``.usda`` is text, ``.usdc`` and ``.usd`` are binary crate files, ``.usdz`` is a USDZ package holding a
    ``.usdc`` layer named after the target (plus any files the layer references).

    Raises:
        SceneFormatError: unsupported extension or a USD error while writing.
    """
    path = os.fspath(path)
    ext = _extension(path)
    try:
        with atomic_output_path(path) as tmp:
            if ext == ".usdz":
                stem = os.path.splitext(os.path.basename(path))[0] or "scene"
                with tempfile.TemporaryDirectory(dir=os.path.dirname(os.path.abspath(path))) as folder:
                    layer_path = os.path.join(folder, f"{stem}.usdc")
                    _export(stage, layer_path)
                    if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(layer_path), tmp):
                        raise SceneFormatError("UsdUtils.CreateNewUsdzPackage failed", path=path)
            else:
                _export(stage, tmp)
    except Tf.ErrorException as exc:
        raise SceneFormatError(
            f"USD could not write the file ({' '.join(str(exc).split())[-300:]})", path=path
        ) from None


def _export(stage: Usd.Stage, path: str) -> None:
    if not stage.GetRootLayer().Export(path, comment="written by warpcage"):
        raise SceneFormatError("USD could not export the layer", path=path)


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
