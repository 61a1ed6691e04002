"""Pinhole cameras in the OpenCV convention.

Camera frame: x right, y down, z forward (the camera looks along +z). ``world_to_camera`` is the 4×4 rigid
transform taking world points to camera coordinates, ``x_cam = R x_world + t``. Pixel (i, j) covers
[i, i+1) × [j, j+1) with its centre at (i + 0.5, j + 0.5); u = fx·x/z + cx, v = fy·y/z + cy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Literal, Sequence

import numpy as np

from .atomic_file import atomic_output
from .confine import ConfineRoot, check_confined
from .errors import CameraError, WarpcageError
from .json_io import read_json, short_value
from .limits import check_limit

__all__ = ["UP_AXES", "Camera", "UpAxis", "up_to_y_rotation"]

#: A scene's up axis, as the CLI's ``--up`` and the USD writers spell it.
UpAxis = Literal["x", "y", "z", "-x", "-y", "-z"]
#: Each up axis word → its unit vector.
UP_AXES: dict[str, tuple[int, int, int]] = {
    "x": (1, 0, 0),
    "y": (0, 1, 0),
    "z": (0, 0, 1),
    "-x": (-1, 0, 0),
    "-y": (0, -1, 0),
    "-z": (0, 0, -1),
}


def up_to_y_rotation(up: str) -> np.ndarray:
    """The proper rotation (3, 3) float64, a quarter or half turn, that takes the ``up`` axis to +y (the
    identity for ``"y"``): R @ UP_AXES[up] = (0, 1, 0)."""
    if up not in UP_AXES:
        raise ValueError(f"up must be one of {', '.join(UP_AXES)}, got {up!r}")
    u = np.asarray(UP_AXES[up], dtype=np.float64)
    y = np.array([0.0, 1.0, 0.0])
    if np.allclose(u, y):
        return np.eye(3)
    if np.allclose(u, -y):
        return np.diag([1.0, -1.0, -1.0])  # half turn about x
    axis = np.cross(u, y)  # a quarter turn about u × y
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + k + k @ k  # Rodrigues at 90°: sin = 1, 1 − cos = 1


_JSON_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "world_to_camera")
_MAX_MAGNITUDE = 1e12  # largest intrinsic (pixels) or pose entry (scene units) accepted


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """An OpenCV pinhole camera.

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels (image centre is width / 2).
        cy: Principal point y, pixels.
        world_to_camera: Rigid 4×4 world-to-camera transform (OpenCV camera frame), float64.

    Raises:
        CameraError: a field of the wrong type, non-positive sizes or focal lengths, non-finite intrinsics or
            pose (or beyond ±1e12), or a pose that is not rigid.
        LimitError: width or height above ``LIMITS.max_image_side``, or width × height above
            ``LIMITS.max_image_pixels`` (:data:`warpcage.limits.LIMITS`).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_to_camera: np.ndarray

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value <= 0:
                raise CameraError(f"{name} must be a positive integer, got {short_value(value)}")
            check_limit(int(value), "max_image_side", f"camera {name} in pixels")
            object.__setattr__(self, name, int(value))
        check_limit(self.width * self.height, "max_image_pixels", "camera pixels (width x height)")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise CameraError(f"{name} must be a number, got {short_value(value)}")
            try:
                value = float(value)
            except OverflowError:  # an int beyond the float range
                value = math.inf
            if not math.isfinite(value):
                raise CameraError(f"{name} must be finite, got {short_value(getattr(self, name))}")
            if abs(value) > _MAX_MAGNITUDE:
                raise CameraError(f"{name} must be within ±{_MAX_MAGNITUDE:g}, got {value:g}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        try:
            matrix = np.array(self.world_to_camera, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise CameraError(f"world_to_camera is not a numeric 4x4 matrix: {exc}") from None
        if matrix.shape != (4, 4):
            raise CameraError(f"world_to_camera must be 4x4, got shape {matrix.shape}")
        if not np.all(np.isfinite(matrix)):
            raise CameraError("world_to_camera has non-finite entries")
        if np.abs(matrix).max() > _MAX_MAGNITUDE:
            raise CameraError(
                f"world_to_camera has entries beyond ±{_MAX_MAGNITUDE:g} (a translation that far "
                "out overflows projections)"
            )
        if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise CameraError(f"world_to_camera's last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
        rot = matrix[:3, :3]
        if (
            np.abs(rot).max() > 1.0 + 1e-3
            or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4)
            or np.linalg.det(rot) < 0
        ):  # (entries of a rotation are within [-1, 1]: no overflow below)
            raise CameraError("world_to_camera's upper 3x3 block must be a rotation (orthonormal, det +1)")
        matrix.setflags(write=False)
        object.__setattr__(self, "world_to_camera", matrix)

    # ---------------------------------------------------------------- derived quantities
    @property
    def rotation(self) -> np.ndarray:
        """World-to-camera rotation R, (3, 3) float64."""
        return self.world_to_camera[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """World-to-camera translation t, (3,) float64."""
        return self.world_to_camera[:3, 3]

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world space, -Rᵀ t, (3,) float64."""
        return -self.rotation.T @ self.translation

    @property
    def camera_to_world(self) -> np.ndarray:
        """Inverse of ``world_to_camera``, (4, 4) float64."""
        inv = np.eye(4)
        inv[:3, :3] = self.rotation.T
        inv[:3, 3] = self.position
        return inv

    @property
    def intrinsics(self) -> np.ndarray:
        """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], (3, 3) float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_y_degrees(self) -> float:
        """Vertical field of view in degrees, 2·atan(height / (2 fy))."""
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (P, 3) to pixels.

        Returns:
            (uv, depth): pixel coordinates (P, 2) in the +0.5-centred convention (u right, v down) and the
            camera-space depth z (P,), both float64. Points with z <= 0 get NaN pixel coordinates.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = pts @ self.rotation.T + self.translation
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(z > 0, self.fx * cam[:, 0] / z + self.cx, np.nan)
            v = np.where(z > 0, self.fy * cam[:, 1] / z + self.cy, np.nan)
        return np.stack([u, v], axis=1), z

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return Camera(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, self.world_to_camera)

    # ---------------------------------------------------------------- constructors
    @classmethod
    def look_at(
        cls,
        eye: Sequence[float] | np.ndarray,
        target: Sequence[float] | np.ndarray,
        up: Sequence[float] | np.ndarray,
        width: int,
        height: int,
        fov_y_degrees: float,
    ) -> "Camera":
        """A camera at ``eye`` looking at ``target``, with ``up`` pointing up in the image (−y of OpenCV).

        Args:
            eye: Camera centre, world space (3,).
            target: Point the optical axis passes through, world space (3,).
            up: World direction that appears upward in the image; must not be parallel to the view.
            width: Image width, pixels.
            height: Image height, pixels.
            fov_y_degrees: Vertical field of view, degrees in (0, 180). Square pixels, centred principal point.
        """
        eye_v = np.asarray(eye, dtype=np.float64)
        target_v = np.asarray(target, dtype=np.float64)
        up_v = np.asarray(up, dtype=np.float64)
        if eye_v.shape != (3,) or target_v.shape != (3,) or up_v.shape != (3,):
            raise CameraError("eye, target and up must be 3-vectors")
        if not (0.0 < fov_y_degrees < 180.0):
            raise CameraError(f"fov_y_degrees must be in (0, 180), got {fov_y_degrees}")
        forward = target_v - eye_v
        if np.linalg.norm(forward) < 1e-12:
            raise CameraError("eye and target coincide")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up_v)
        if np.linalg.norm(right) < 1e-9 * max(float(np.linalg.norm(up_v)), 1e-300):
            raise CameraError("up is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rot = np.stack([right, down, forward])
        w2c = np.eye(4)
        w2c[:3, :3] = rot
        w2c[:3, 3] = -rot @ eye_v
        f = 0.5 * height / math.tan(math.radians(fov_y_degrees) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0, w2c)

    @classmethod
    def orbit(
        cls,
        count: int,
        target: Sequence[float] | np.ndarray,
        radius: float,
        up: Sequence[float] | np.ndarray,
        width: int,
        height: int,
        fov_y_degrees: float,
        *,
        elevation_degrees: float = 15.0,
        start_azimuth_degrees: float = 0.0,
    ) -> list["Camera"]:
        """``count`` cameras evenly spaced in azimuth on a circle around ``target``, all looking at it.

        The circle lies at ``elevation_degrees`` above the plane perpendicular to ``up`` through the target,
        at distance ``radius``. Azimuth 0 looks along the world axis most perpendicular to ``up``.
        """
        if count < 1:
            raise CameraError(f"orbit needs at least one camera, got {count}")
        if radius <= 0:
            raise CameraError(f"orbit radius must be positive, got {radius}")
        up_v = np.asarray(up, dtype=np.float64)
        if up_v.shape != (3,) or np.linalg.norm(up_v) == 0:
            raise CameraError("up must be a non-zero 3-vector")
        up_v = up_v / np.linalg.norm(up_v)
        seed = np.eye(3)[int(np.argmin(np.abs(up_v)))]
        a = seed - up_v * (seed @ up_v)
        a /= np.linalg.norm(a)
        b = np.cross(up_v, a)
        target_v = np.asarray(target, dtype=np.float64)
        elev = math.radians(elevation_degrees)
        cams = []
        for i in range(count):
            az = math.radians(start_azimuth_degrees) + 2.0 * math.pi * i / count
            direction = math.cos(elev) * (math.cos(az) * a + math.sin(az) * b) + math.sin(elev) * up_v
            cams.append(cls.look_at(target_v + radius * direction, target_v, up_v, width, height, fov_y_degrees))
        return cams

    @classmethod
    def framing(
        cls,
        points: np.ndarray,
        up: Sequence[float] | np.ndarray,
        width: int,
        height: int,
        fov_y_degrees: float,
        *,
        azimuth_degrees: float = 0.0,
        elevation_degrees: float = 15.0,
        fill: float = 0.8,
    ) -> "Camera":
        """A camera on the orbit of :meth:`orbit` (same azimuth convention) that frames ``points``.

        The target is the centre of the points' bounding box; the distance is chosen so the bounding sphere
        spans ``fill`` of the smaller image side.

        Args:
            points: World points to frame (e.g. splat centres or cage vertices), shape (P, 3).
            up: World up direction.
            width: Image width, pixels.
            height: Image height, pixels.
            fov_y_degrees: Vertical field of view, degrees.
            azimuth_degrees: Position on the orbit around ``up``.
            elevation_degrees: Height above the plane perpendicular to ``up``.
            fill: Fraction (0, 1] of the smaller image side the bounding sphere covers.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise CameraError("framing needs at least one finite point")
        if not (0.0 < fill <= 1.0):
            raise CameraError(f"fill must be in (0, 1], got {fill}")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 1e-9)
        fov_y = math.radians(fov_y_degrees)
        fov_min = min(fov_y, 2.0 * math.atan(math.tan(fov_y / 2.0) * width / height))
        distance = radius / math.sin(fill * fov_min / 2.0)
        return cls.orbit(
            1,
            centre,
            distance,
            up,
            width,
            height,
            fov_y_degrees,
            elevation_degrees=elevation_degrees,
            start_azimuth_degrees=azimuth_degrees,
        )[0]

    # ---------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        """JSON-ready dict with keys width, height, fx, fy, cx, cy, world_to_camera (row-major 4×4 list)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "world_to_camera": self.world_to_camera.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict, *, path: str | os.PathLike | None = None) -> "Camera":
        """Camera from a dict as written by :meth:`to_dict` (JSON types: ints, numbers, a 4×4 list of lists).

        Raises:
            CameraError: not an object, a missing or wrongly typed field, or invalid values; names ``path``
                (when given) and the field.
            LimitError: width, height or their product above ``LIMITS.max_image_side`` / ``max_image_pixels``.
        """
        if not isinstance(data, dict):
            raise CameraError(f"camera JSON must be an object, got {type(data).__name__}", path=path)
        missing = [key for key in _JSON_KEYS if key not in data]
        if missing:
            raise CameraError(f"camera JSON is missing key(s): {', '.join(missing)}", path=path)
        for key in ("width", "height"):
            if isinstance(data[key], bool) or not isinstance(data[key], int):
                raise CameraError(f"{key} must be a positive integer, got {short_value(data[key])}", path=path)
        for key in ("fx", "fy", "cx", "cy"):
            if isinstance(data[key], bool) or not isinstance(data[key], (int, float)):
                raise CameraError(f"{key} must be a number, got {short_value(data[key])}", path=path)
        matrix = data["world_to_camera"]
        if not (
            isinstance(matrix, list)
            and len(matrix) == 4
            and all(
                isinstance(row, list)
                and len(row) == 4
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row)
                for row in matrix
            )
        ):
            raise CameraError("world_to_camera must be 4x4: a list of 4 rows of 4 numbers", path=path)
        try:
            return cls(**{key: data[key] for key in _JSON_KEYS})
        except WarpcageError as exc:
            raise type(exc)(exc.reason, path=path) from None

    def to_json(self, path: str | os.PathLike) -> None:
        """Write the camera as JSON (atomically)."""
        with atomic_output(path, "w") as handle:
            json.dump(self.to_dict(), handle, indent=2)
            handle.write("\n")

    @classmethod
    def from_json(cls, path: str | os.PathLike, *, confine: ConfineRoot = None) -> "Camera":
        """Read a camera JSON file written by :meth:`to_json` (or by hand with the same keys).

        The file is read within ``LIMITS.max_text_bytes`` and ``max_nesting_depth`` (:mod:`warpcage.json_io`).

        Args:
            path: The camera JSON file.
            confine: A folder the file must lie in (symlinks followed); None: no check.

        Raises:
            CameraError: the file is missing, unreadable, not valid JSON, or not a valid camera; names the file.
            LimitError: the file or the image size is above its bound in :data:`warpcage.limits.LIMITS`.
            ConfinementError: the file lies outside ``confine``.
        """
        check_confined(path, confine, what="camera file")
        return cls.from_dict(read_json(path, what="camera file", error=CameraError), path=path)
