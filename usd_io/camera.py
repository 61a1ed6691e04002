"""OpenCV pinhole cameras (``warpcage.Camera``) as ``UsdGeom.Camera`` prims, and back.

Frames. OpenCV cameras look down +z with x right and y down; USD cameras look down −z with x right and y up.
Both share the camera centre, so (column vectors)

    camera_to_world_usd = camera_to_world_cv · diag(1, −1, −1, 1).

Intrinsics. A USD perspective camera with focal length f and film back H × V offset by (oₓ, o_y) (all in
the same "tenths of a scene unit", conventionally mm) sees the image-plane window
[oₓ − H/2, oₓ + H/2] × [o_y − V/2, o_y + V/2] at distance f (``GfCamera::GetFrustum``), NDC y up. Matching
pixel coordinates u = fx·x/z + cx, v = fy·y/z + cy of a width × height image gives

    fx = f·width / H,    cx = width/2 − oₓ·width / H,
    fy = f·height / V,   cy = height/2 + o_y·height / V.

The writer fixes H = 20.955 (USD's default) and solves for f, V, oₓ, o_y. The image size, which USD cameras
do not carry, is stored in the custom uniform attributes ``warpcage:imageWidth`` / ``warpcage:imageHeight``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom

from warpcage.camera import Camera
from warpcage.confine import ConfineRoot
from warpcage.errors import CameraError, SceneFormatError
from warpcage.limits import check_limit

from .diagnostics import usd_diagnostics
from .stage import (
    as_prim_path,
    authored_type,
    define_ancestors,
    describe_name,
    get_value,
    set_matrix_xform,
    source_name,
    stage_from_source,
    stage_identifier,
    time_code,
    world_matrix,
)

__all__ = [
    "CV_TO_USD_CAMERA_AXES",
    "UsdCameraParameters",
    "add_usd_camera",
    "camera_prim_names",
    "opencv_to_usd_camera",
    "read_usd_camera",
    "read_usd_cameras",
    "usd_to_opencv_camera",
]

#: diag(1, −1, −1, 1): flips the y and z axes between the OpenCV and USD camera frames (its own inverse).
CV_TO_USD_CAMERA_AXES = np.diag([1.0, -1.0, -1.0, 1.0])
#: Horizontal aperture the writer uses, USD's default (tenths of a scene unit).
DEFAULT_HORIZONTAL_APERTURE = 20.955
_WIDTH_ATTR = "warpcage:imageWidth"
_HEIGHT_ATTR = "warpcage:imageHeight"


@dataclasses.dataclass(frozen=True)
class UsdCameraParameters:
    """The attributes of a ``UsdGeom.Camera`` that describe a pinhole camera.

    Attributes:
        focal_length: ``focalLength``, tenths of a scene unit.
        horizontal_aperture: ``horizontalAperture``, same unit.
        vertical_aperture: ``verticalAperture``, same unit.
        horizontal_aperture_offset: ``horizontalApertureOffset``, same unit (+ shifts the window right).
        vertical_aperture_offset: ``verticalApertureOffset``, same unit (+ shifts the window up).
        camera_to_world: USD camera frame (x right, y up, looking down −z) to world, 4×4 float64 acting on
            column vectors.
    """

    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    horizontal_aperture_offset: float
    vertical_aperture_offset: float
    camera_to_world: np.ndarray


def opencv_to_usd_camera(
    camera: Camera, *, horizontal_aperture: float = DEFAULT_HORIZONTAL_APERTURE
) -> UsdCameraParameters:
    """USD camera parameters that reproduce ``camera``'s projection exactly (see the module docstring).

    Args:
        camera: OpenCV pinhole camera.
        horizontal_aperture: Film back width H to use; f, V and the offsets follow from it.
    """
    h_ap = float(horizontal_aperture)
    focal = camera.fx * h_ap / camera.width
    v_ap = focal * camera.height / camera.fy
    return UsdCameraParameters(
        focal_length=focal,
        horizontal_aperture=h_ap,
        vertical_aperture=v_ap,
        horizontal_aperture_offset=(camera.width / 2.0 - camera.cx) * h_ap / camera.width,
        vertical_aperture_offset=(camera.cy - camera.height / 2.0) * v_ap / camera.height,
        camera_to_world=camera.camera_to_world @ CV_TO_USD_CAMERA_AXES,
    )


def usd_to_opencv_camera(params: UsdCameraParameters, width: int, height: int) -> Camera:
    """The OpenCV camera of a width × height image seen through a USD camera (inverse of
    :func:`opencv_to_usd_camera`).

    A uniform scale in ``camera_to_world`` is removed (it does not change the projection).

    Raises:
        CameraError: non-positive focal length or apertures, or a camera transform that is not a rotation
            and translation up to uniform scale.
    """
    for name in ("focal_length", "horizontal_aperture", "vertical_aperture"):
        value = getattr(params, name)
        if not (np.isfinite(value) and value > 0):
            raise CameraError(f"USD camera {name} must be positive, got {value!r}")
    c2w = np.asarray(params.camera_to_world, dtype=np.float64) @ CV_TO_USD_CAMERA_AXES
    rot = c2w[:3, :3]
    scale = np.cbrt(np.linalg.det(rot))
    if not scale > 0 or not np.allclose(rot.T @ rot, scale * scale * np.eye(3), atol=1e-6 * scale * scale):
        raise CameraError("USD camera transform is not a rotation and translation (up to uniform scale)")
    rot = rot / scale
    w2c = np.eye(4)
    w2c[:3, :3] = rot.T
    w2c[:3, 3] = -rot.T @ c2w[:3, 3]
    return Camera(
        width=int(width),
        height=int(height),
        fx=params.focal_length * width / params.horizontal_aperture,
        fy=params.focal_length * height / params.vertical_aperture,
        cx=width / 2.0 - params.horizontal_aperture_offset * width / params.horizontal_aperture,
        cy=height / 2.0 + params.vertical_aperture_offset * height / params.vertical_aperture,
        world_to_camera=w2c,
    )


def camera_prim_names(cameras: Mapping[str, object] | None) -> dict[str, object]:
    """Map camera names to valid, distinct USD prim names (``Tf.MakeValidIdentifier``), keeping order.

    Raises:
        SceneFormatError: two names map to the same prim name.
    """
    named: dict[str, object] = {}
    original: dict[str, str] = {}
    for name, value in (cameras or {}).items():
        valid = Tf.MakeValidIdentifier(str(name))
        if valid in named:
            raise SceneFormatError(f"camera names {original[valid]!r} and {name!r} map to the same prim name {valid!r}")
        named[valid], original[valid] = value, str(name)
    return named


def add_usd_camera(
    stage: Usd.Stage,
    camera: Camera,
    prim_path: str = "/Scene/Cameras/Camera",
    *,
    time: float | None = None,
    clipping_range: tuple[float, float] = (0.01, 10000.0),
) -> Usd.Prim:
    """Author an OpenCV camera as a perspective ``UsdGeom.Camera`` on an open stage.

    The world pose is one ``xformOp:transform`` (compensating any transform of the parent prim). Authored at
    ``time`` (``None``: default values), so calling it once per time code animates the camera; the image
    size is uniform and must stay the same.

    Args:
        stage: Stage to author into.
        camera: The camera (world-to-camera in the stage's world space).
        prim_path: Absolute prim path; missing ancestors become ``UsdGeom.Xform``.
        time: Time code, or ``None`` for default values.
        clipping_range: (near, far) clipping distances, scene units.

    Raises:
        CameraError: a clipping range that is not 0 < near < far, or an image size that differs from the
            size already authored on the prim.
    """
    near, far = (float(v) for v in clipping_range)
    if not (0.0 < near < far and np.isfinite(far)):
        raise CameraError(f"clipping_range must satisfy 0 < near < far, got {clipping_range!r}")
    path = define_ancestors(stage, prim_path)
    usd_camera = UsdGeom.Camera.Define(stage, path)
    prim = usd_camera.GetPrim()
    for name, value in ((_WIDTH_ATTR, camera.width), (_HEIGHT_ATTR, camera.height)):
        attr = prim.GetAttribute(name)
        if attr and attr.HasAuthoredValue() and attr.Get() != value:
            raise CameraError(f"{path} already has {name} = {attr.Get()}, cannot author {value}")
        prim.CreateAttribute(name, Sdf.ValueTypeNames.Int, custom=True, variability=Sdf.VariabilityUniform).Set(value)
    params = opencv_to_usd_camera(camera)
    tc = time_code(time)
    usd_camera.CreateProjectionAttr().Set(UsdGeom.Tokens.perspective)
    usd_camera.CreateFocalLengthAttr().Set(params.focal_length, tc)
    usd_camera.CreateHorizontalApertureAttr().Set(params.horizontal_aperture, tc)
    usd_camera.CreateVerticalApertureAttr().Set(params.vertical_aperture, tc)
    usd_camera.CreateHorizontalApertureOffsetAttr().Set(params.horizontal_aperture_offset, tc)
    usd_camera.CreateVerticalApertureOffsetAttr().Set(params.vertical_aperture_offset, tc)
    usd_camera.CreateClippingRangeAttr().Set(Gf.Vec2f(near, far), tc)
    set_matrix_xform(prim, params.camera_to_world, tc)
    return prim


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _image_size(prim: Usd.Prim, given: tuple[int | None, int | None], where: str) -> tuple[int, int]:
    """(width, height) of the camera's image: the arguments, else ``warpcage:imageWidth/Height``, checked
    against ``LIMITS.max_image_side`` and ``LIMITS.max_image_pixels``."""
    path = describe_name(prim.GetPath())
    size = []
    for value, name in zip(given, (_WIDTH_ATTR, _HEIGHT_ATTR)):
        source = "argument " + ("width" if name == _WIDTH_ATTR else "height")
        attr = None
        if value is None:
            attr = prim.GetAttribute(name)
            value = attr.Get() if attr and attr.HasAuthoredValue() else None
            source = f"{path}.{name}"
            if value is None:
                raise SceneFormatError(f"{path}: has no {name}; pass width and height", path=where)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            got = f"authored as {authored_type(value, attr)}" if attr is not None else f"got {value!r}"
            raise SceneFormatError(f"{source}: {got}, expected an int", path=where)
        if value <= 0:
            raise SceneFormatError(f"{source}: image size must be positive, got {int(value)}", path=where)
        check_limit(int(value), "max_image_side", f"{source}: camera image side, pixels", path=where)
        size.append(int(value))
    check_limit(size[0] * size[1], "max_image_pixels", f"{path}: camera image pixels ({size[0]}x{size[1]})", path=where)
    return size[0], size[1]


def _camera_from_prim(prim: Usd.Prim, tc: Usd.TimeCode, width, height, where: str) -> Camera:
    usd_camera = UsdGeom.Camera(prim)
    path = describe_name(prim.GetPath())
    if usd_camera.GetProjectionAttr().Get(tc) != UsdGeom.Tokens.perspective:
        raise SceneFormatError(f"{path}: only perspective cameras can be read", path=where)
    size = _image_size(prim, (width, height), where)
    values = {}
    for key, attr in (
        ("focal_length", usd_camera.GetFocalLengthAttr()),
        ("horizontal_aperture", usd_camera.GetHorizontalApertureAttr()),
        ("vertical_aperture", usd_camera.GetVerticalApertureAttr()),
        ("horizontal_aperture_offset", usd_camera.GetHorizontalApertureOffsetAttr()),
        ("vertical_aperture_offset", usd_camera.GetVerticalApertureOffsetAttr()),
    ):
        value = get_value(attr, tc)  # schema fallbacks make these always resolvable
        if not _number(value):
            raise SceneFormatError(
                f"{path}.{attr.GetName()}: authored as {authored_type(value, attr)}, expected float", path=where
            )
        if not np.isfinite(value):
            raise SceneFormatError(f"{path}.{attr.GetName()}: must be finite, got {value!r}", path=where)
        values[key] = float(value)
    matrix = world_matrix(prim, tc)
    if not np.all(np.isfinite(matrix)):
        raise SceneFormatError(f"{path}: the camera transform has non-finite values", path=where)
    params = UsdCameraParameters(camera_to_world=matrix, **values)
    try:
        return usd_to_opencv_camera(params, *size)
    except CameraError as exc:
        raise SceneFormatError(f"{path}: {exc.reason}", path=where) from None


def _camera_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    return [p for p in Usd.PrimRange.Stage(stage, predicate) if p.IsA(UsdGeom.Camera)]


def _listing(prims: list[Usd.Prim], limit: int = 10) -> str:
    names = ", ".join(describe_name(p.GetPath()) for p in prims[:limit])
    return (names + (" ..." if len(prims) > limit else "")) or "none"


def read_usd_camera(
    source: str | os.PathLike | Usd.Stage,
    *,
    prim_path: str | None = None,
    time: float | None = None,
    width: int | None = None,
    height: int | None = None,
    confine: ConfineRoot = None,
) -> Camera:
    """Read a ``UsdGeom.Camera`` as an OpenCV camera (world-to-camera in the stage's world space).

    Args:
        source: USD file or open stage.
        prim_path: The camera prim; ``None`` picks the stage's only camera.
        time: Time code (``None``: default values, else the earliest time sample).
        width: Image width in pixels; ``None`` reads ``warpcage:imageWidth``.
        height: Image height in pixels; ``None`` reads ``warpcage:imageHeight``.
        confine: Folder the file and every layer it composes must lie in (see
            :func:`~warpcage.usd_io.open_usd_stage`); None: no confinement.

    Raises:
        SceneFormatError: missing file, no such (or an ambiguous) camera, no image size, wrongly typed
            camera attributes, an orthographic camera, or a camera transform with non-uniform scale or shear.
        LimitError: an image side above ``LIMITS.max_image_side`` or more pixels than
            ``LIMITS.max_image_pixels``.
        ConfinementError: the file or a dependency lies outside ``confine``.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
        where = stage_identifier(stage)
        if prim_path is None:
            prims = _camera_prims(stage)
            if len(prims) != 1:
                raise SceneFormatError(
                    f"expected exactly one camera, found {len(prims)} ({_listing(prims)}); pass prim_path", path=where
                )
            prim = prims[0]
        else:
            prim = stage.GetPrimAtPath(as_prim_path(prim_path))
            if not prim.IsValid() or not prim.IsA(UsdGeom.Camera):
                raise SceneFormatError(
                    f"no camera prim at {prim_path} (cameras: {_listing(_camera_prims(stage))})", path=where
                )
        return _camera_from_prim(prim, time_code(time), width, height, where)


def read_usd_cameras(
    source: str | os.PathLike | Usd.Stage, *, time: float | None = None, confine: ConfineRoot = None
) -> dict[str, Camera]:
    """Every camera on the stage that carries its image size, by prim name (full prim path where two
    cameras share a name), in traversal order. Cameras without ``warpcage:imageWidth/Height`` are skipped.

    Args:
        source: USD file or open stage.
        time: Time code (``None``: default values, else the earliest time sample).
        confine: Folder the file and every layer it composes must lie in; None: no confinement.

    Raises:
        SceneFormatError, LimitError, ConfinementError: as :func:`read_usd_camera`, for any of the cameras.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
        where = stage_identifier(stage)
        prims = [p for p in _camera_prims(stage) if p.GetAttribute(_WIDTH_ATTR) and p.GetAttribute(_HEIGHT_ATTR)]
        names = [p.GetName() for p in prims]
        tc = time_code(time)
        return {
            (p.GetName() if names.count(p.GetName()) == 1 else str(p.GetPath())): _camera_from_prim(
                p, tc, None, None, where
            )
            for p in prims
        }
