"""Which splats to deform: a box, a lasso drawn from a camera, or a saved selection file.

A :class:`Selection` is a boolean mask over a scene's splats. The cage is built around the selected splats
(``build_cage(splats.subset(selection.mask))``) and the whole scene is bound with ``outside="static"``, so what
lies outside the cage stays exactly where it was.

Selection file (JSON, written atomically)::

    {"format": "warpcage-selection", "version": 1, "splats": N, "ranges": [[start, stop], ...]}

``ranges`` are half-open index runs, increasing and disjoint, of the selected splats of a scene of ``N``
splats; applying a file to a scene of another size is an error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import numpy as np

from .atomic_file import atomic_output
from .camera import Camera
from .confine import ConfineRoot, check_confined
from .errors import SketchError, WarpcageError
from .json_io import read_json
from .limits import check_limit
from .splats import GaussianSplats
from .types import Devicelike

__all__ = ["SELECTION_FORMAT", "Selection", "select_box", "select_lasso"]

#: The ``format`` word of a selection file.
SELECTION_FORMAT = "warpcage-selection"
#: Blending weight (pixels of coverage, Σ_p α T) a splat needs in the lasso's view to count as on the front
#: surface with ``front_only``.
FRONT_MIN_WEIGHT = 0.05


@dataclasses.dataclass(frozen=True)
class Selection:
    """A subset of a scene's splats.

    Attributes:
        mask: True for the selected splats, shape (N,) bool.
    """

    mask: np.ndarray

    def __post_init__(self) -> None:
        mask = np.asarray(self.mask)
        if mask.ndim != 1 or mask.dtype != bool:
            raise WarpcageError(f"a selection mask must be a 1-D bool array, got {mask.dtype} {mask.shape}")

    @property
    def num_splats(self) -> int:
        """Splats of the scene the selection is over."""
        return int(len(self.mask))

    @property
    def count(self) -> int:
        """Selected splats."""
        return int(self.mask.sum())

    @property
    def indices(self) -> np.ndarray:
        """Indices of the selected splats, increasing, int64."""
        return np.flatnonzero(self.mask).astype(np.int64)

    def check_scene(self, splats: GaussianSplats, *, path: str | os.PathLike | None = None) -> None:
        """Raise :class:`~warpcage.errors.WarpcageError` unless the selection is over a scene of this size and
        selects something."""
        if self.num_splats != len(splats):
            raise WarpcageError(
                f"the selection is over {self.num_splats} splats but the scene has {len(splats)}", path=path
            )
        if not self.count:
            raise WarpcageError("the selection is empty", path=path)

    def save(self, path: str | os.PathLike) -> None:
        """Write the selection file (see the module docstring), atomically."""
        edges = np.flatnonzero(np.diff(np.r_[0, self.mask.astype(np.int8), 0]))
        ranges = edges.reshape(-1, 2).tolist()
        text = json.dumps({"format": SELECTION_FORMAT, "version": 1, "splats": self.num_splats, "ranges": ranges})
        with atomic_output(path, "w") as handle:
            handle.write(text + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike, *, confine: ConfineRoot = None) -> "Selection":
        """Read a selection file (see the module docstring).

        Raises:
            WarpcageError: not a selection file, or ranges that are not increasing, disjoint and inside
                [0, splats). LimitError: more splats than ``LIMITS.max_splats``.
        """
        check_confined(path, confine, what="selection file")
        data = read_json(path, what="selection file")
        if not isinstance(data, dict) or data.get("format") != SELECTION_FORMAT:
            raise WarpcageError(f'not a selection file (expected "format": "{SELECTION_FORMAT}")', path=path)
        if data.get("version") != 1:
            raise WarpcageError(f"unsupported selection file version {data.get('version')!r} (expected 1)", path=path)
        count, ranges = data.get("splats"), data.get("ranges")
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise WarpcageError(f'"splats" must be a non-negative integer, got {count!r}', path=path)
        check_limit(count, "max_splats", "splats in the selection", path=path)
        if not isinstance(ranges, list):
            raise WarpcageError('"ranges" must be a list of [start, stop] pairs', path=path)
        mask = np.zeros(count, dtype=bool)
        previous = 0
        for k, pair in enumerate(ranges):
            ok = isinstance(pair, list) and len(pair) == 2
            ok = ok and all(isinstance(v, int) and not isinstance(v, bool) for v in pair)
            if not ok or not (previous <= pair[0] < pair[1] <= count):
                raise WarpcageError(
                    f"range {k} ({pair!r}) must be [start, stop] with {previous} <= start < stop <= {count}, "
                    "increasing and disjoint",
                    path=path,
                )
            mask[pair[0] : pair[1]] = True
            previous = pair[1]
        return cls(mask)


def select_box(
    splats: GaussianSplats,
    lower: Sequence[float] | np.ndarray,
    upper: Sequence[float] | np.ndarray,
    *,
    rotation: np.ndarray | None = None,
    centre: Sequence[float] | np.ndarray | None = None,
) -> Selection:
    """The splats whose centres lie in a box (bounds inclusive).

    Args:
        splats: The scene.
        lower, upper: The box's corners, world units (3,), lower <= upper; with ``rotation`` they are in the
            box's own frame.
        rotation: For an oriented box: the rotation (3, 3) whose rows are the box's axes in world space
            (box coordinates = rotation @ (x − centre)); None for world axes.
        centre: Origin of the box's frame, world units (3,) (default the world origin).
    """
    lo = np.asarray(lower, dtype=np.float64).reshape(-1)
    hi = np.asarray(upper, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise WarpcageError(f"a box needs finite 3-vector corners, got {lower!r} and {upper!r}")
    if np.any(lo > hi):
        raise WarpcageError(f"the box's lower corner {lo.tolist()} exceeds its upper corner {hi.tolist()}")
    points = splats.means.astype(np.float64)
    if rotation is not None:
        r = np.asarray(rotation, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise WarpcageError("rotation must be a proper 3×3 rotation matrix")
        origin = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64).reshape(3)
        points = (points - origin) @ r.T
    return Selection(np.all((points >= lo) & (points <= hi), axis=1))


def select_lasso(
    splats: GaussianSplats,
    camera: Camera,
    region: np.ndarray,
    *,
    front_only: bool = False,
    device: Devicelike = None,
) -> Selection:
    """The splats whose centres project inside a region drawn from ``camera`` (a lasso).

    Args:
        splats: The scene.
        camera: The view the region is drawn in (OpenCV pinhole).
        region: Coverage (H, W) in [0, 1] at the camera's size (``warpcage.load_sketch`` reads a mask image,
            outline, polyline JSON or SVG); pixels above 0.5 are inside.
        front_only: Keep only splats on the visible front surface: those that make at least
            :data:`FRONT_MIN_WEIGHT` pixels of the rendered image (Σ_p α T) from this camera.
        device: Warp device for the ``front_only`` render.
    """
    inside = np.asarray(region, dtype=np.float64)
    if inside.shape != (camera.height, camera.width):
        raise SketchError(f"the lasso region has shape {inside.shape}, the camera is {camera.height}x{camera.width}")
    uv, depth = camera.project(splats.means.astype(np.float64))
    on_image = (depth > 0) & np.all(np.isfinite(uv), axis=1)
    pixel = np.zeros(uv.shape, dtype=np.int64)
    pixel[on_image] = np.floor(uv[on_image]).astype(np.int64)
    on_image &= (pixel[:, 0] >= 0) & (pixel[:, 0] < camera.width)
    on_image &= (pixel[:, 1] >= 0) & (pixel[:, 1] < camera.height)
    mask = np.zeros(len(splats), dtype=bool)
    mask[on_image] = inside[pixel[on_image, 1], pixel[on_image, 0]] > 0.5
    if front_only and mask.any():
        from .rendering import Rasterizer

        rasterizer = Rasterizer()
        device_splats = splats.to_device(device)
        rasterizer(
            device_splats.means,
            device_splats.covariances,
            device_splats.opacities,
            device_splats.sh,
            camera,
            sh_degree=device_splats.sh_degree,
        )
        mask &= rasterizer.blending_weights().numpy() >= FRONT_MIN_WEIGHT
    return Selection(mask)
