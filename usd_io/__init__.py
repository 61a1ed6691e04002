"""OpenUSD exchange for warpcage: the only part of the project that imports ``pxr``.

* Splats ↔ ``UsdVol.ParticleField3DGaussianSplat`` (:mod:`.splats`), with ancestor transforms applied on read
  (:mod:`.transform`, SH rotated too).
* Cages ↔ guide ``UsdGeom.Mesh`` (:mod:`.cage`); OpenCV cameras ↔ ``UsdGeom.Camera`` (:mod:`.camera`).
* Time-sampled animation of splats, cage and cameras (:mod:`.animation`).
* Validation with ``pxr.UsdValidation`` plus warpcage's registered particle-field validator (:mod:`.validate`).

Readers compose a file's sublayers, references and payloads as every USD tool does, after checking and
opening its layers one by one (:mod:`.dependencies`): with ``confine=DIR`` every file (value clips included)
must lie inside ``DIR``, symlinks and ``..`` followed, or a :class:`warpcage.ConfinementError` names the stage
and the entry; text layers are bounded by ``LIMITS.max_text_bytes`` and ``LIMITS.max_usd_nesting_depth`` before
they are parsed; under confinement, binary layers are first read in a child process so that a corrupt crate
file that crashes OpenUSD cannot end this one. OpenUSD's diagnostics are captured (:mod:`.diagnostics`):
nothing it prints reaches the terminal, its failures are one-line :class:`warpcage.SceneFormatError` messages
and its warnings one-line :class:`warpcage.WarpcageWarning` warnings, both naming the file. Wrongly typed
attributes, counts that disagree, non-finite values and sizes above ``LIMITS`` are one-line errors naming the
file, prim and attribute.

Writers save atomically (temporary file beside the target, then rename; ``.usdz`` via
``UsdUtils.CreateNewUsdzPackage``).

Importing this package registers the OpenUSD format for ``.usd``/``.usda``/``.usdc``/``.usdz`` with
:func:`warpcage.formats.register_format`; the core (``load_scene``, ``Cage.load``, ``export_usd``, the CLI)
reaches these functions only through that registry and never imports this package.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from warpcage.camera import Camera
from warpcage.confine import ConfineRoot
from warpcage.formats import FileFormat, register_format
from warpcage.splats import GaussianSplats
from warpcage.types import CageLike

from .animation import iter_usd_frames, read_usd_time_codes, write_usd_animation
from .cage import add_usd_cage, read_usd_cage
from .camera import (
    UsdCameraParameters,
    add_usd_camera,
    opencv_to_usd_camera,
    read_usd_camera,
    read_usd_cameras,
    usd_to_opencv_camera,
)
from .splats import OPACITY_EPS, add_usd_splats, find_usd_splat_prims, read_usd_splats, write_usd_splats
from .stage import (
    USD_EXTENSIONS,
    camera_in_stage_world,
    create_usd_stage,
    open_usd_stage,
    save_usd_stage,
    stage_up_rotation,
    usd_layer_files,
)
from .transform import transform_splats
from .validate import ValidationIssue, ValidationReport, validate_usd

__all__ = [
    "OPACITY_EPS",
    "UsdCameraParameters",
    "ValidationIssue",
    "ValidationReport",
    "add_usd_cage",
    "add_usd_camera",
    "add_usd_splats",
    "create_usd_stage",
    "find_usd_splat_prims",
    "iter_usd_frames",
    "open_usd_stage",
    "opencv_to_usd_camera",
    "read_usd_cage",
    "read_usd_camera",
    "read_usd_cameras",
    "read_usd_splats",
    "read_usd_time_codes",
    "save_usd_stage",
    "transform_splats",
    "usd_layer_files",
    "usd_to_opencv_camera",
    "validate_usd",
    "write_usd_animation",
    "write_usd_splats",
]


# ---------------------------------------------------------------- registration with warpcage.formats
# Thin wrappers that look the public functions up at call time, so a test patching
# ``warpcage.usd_io.read_usd_splats`` reaches the core's dispatch too.
def _read_scene(path: str, *, confine: ConfineRoot = None) -> GaussianSplats:
    return read_usd_splats(path, confine=confine)


def _write_scene(splats: GaussianSplats, path: str, *, up: str = "y") -> None:
    write_usd_splats(splats, path, up_axis=up)


def _write_deformation_stage(
    path: str | os.PathLike,
    *,
    splats: GaussianSplats,
    cages: Mapping[str, CageLike],
    cameras: Mapping[str, Camera],
    up: str = "y",
) -> None:
    """Splats at ``/Scene/Splats``, each cage at ``/Scene/<name>`` (guide mesh), each camera at
    ``/Scene/Cameras/<name>``, in one stage saved atomically at ``path``; ``up`` is the data's up axis
    (:func:`~warpcage.usd_io.stage.create_usd_stage`)."""
    stage = create_usd_stage(up_axis=up)
    turn = stage_up_rotation(up)
    add_usd_splats(stage, splats, "/Scene/Splats")
    for name, cage in cages.items():
        add_usd_cage(stage, cage, f"/Scene/{name}")
    for name, camera in cameras.items():
        add_usd_camera(stage, camera_in_stage_world(camera, turn), f"/Scene/Cameras/{name}")
    save_usd_stage(stage, path)


register_format(
    FileFormat(
        name="OpenUSD",
        extensions=USD_EXTENSIONS,
        read_scene=_read_scene,
        write_scene=_write_scene,
        read_cage=read_usd_cage,
        write_animation=write_usd_animation,
        write_deformation_stage=_write_deformation_stage,
        layer_files=usd_layer_files,
        validate=validate_usd,
    )
)
