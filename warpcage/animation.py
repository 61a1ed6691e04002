"""Keyframe animation (paper §4.1, Fig. 1C): optimise a cage per keyframe sketch, interpolate the cages.

A keyframe is a (frame, camera, sketch) triple; each is optimised as in :class:`warpcage.Deformer` — from the
rest cage, or warm-started from the previous key's cage — on one shared :class:`~warpcage.rig.CageRig`.
In-between frames interpolate the key cages:

* ``"linear"``: vertex positions, linearly;
* ``"jacobian"``: per-face deformation gradients split into rotation × stretch, rotations slerped on SO(3),
  stretches lerped, then the Poisson solve of the rest cage — rotating parts keep their size instead of
  shrinking through the chord.

Frame ``rest_frame`` (default 0) may be the rest pose. ``Animation.export_usd`` writes one stage with time
samples on the splats (positions, orientations, scales, rotated SH), the cage points, extents and the key
cameras.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Literal, Mapping, Sequence

import numpy as np

from .atomic_file import OutputFolder
from .cage_control import ControlMode
from .cage_interpolation import interpolate_cages
from .camera import Camera
from .confine import check_confined, resolve_relative_entry
from .errors import CameraError, SketchError, WarpcageError
from .formats import format_for
from .json_io import read_json, short_value
from .limits import check_limit
from .optimize import Deformer, LossWeights, OptimizationResult
from .rig import CageRig
from .scene_io import write_ply
from .sketch import load_sketch
from .splats import GaussianSplats

__all__ = ["Keyframe", "Animation", "load_keyframes", "ply_frame_names"]

Interpolation = Literal["jacobian", "linear"]

_MAX_FPS = 1e6  # time codes per second; real stages use 24–120


@dataclasses.dataclass(frozen=True)
class Keyframe:
    """One keyframe: the silhouette the object should have from ``camera`` at time code ``frame``.

    Attributes:
        frame: Time code (frames at the stage's fps), a finite number with |frame| ≤ ``LIMITS.max_frame_number``
            (stored as float).
        camera: The sketch view.
        target: Target coverage (H, W) float32 in [0, 1] at the camera's resolution.
        name: Label used for the key camera in USD.

    Raises:
        SketchError: a frame that is not a finite number, a target whose shape is not the camera's (H, W), or
            a name that is not a string.
        CameraError: ``camera`` is not a :class:`~warpcage.camera.Camera`.
        LimitError: |frame| above ``LIMITS.max_frame_number``.
    """

    frame: float
    camera: Camera
    target: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _frame_number(self.frame, "keyframe frame"))
        if not isinstance(self.camera, Camera):
            raise CameraError(f"keyframe camera must be a warpcage Camera, got {type(self.camera).__name__}")
        shape = tuple(getattr(self.target, "shape", None) or np.shape(self.target))
        if shape != (self.camera.height, self.camera.width):
            raise SketchError(
                f"keyframe target has shape {shape}, but its camera is "
                f"{self.camera.width}x{self.camera.height} (needs shape (H, W))"
            )
        if not isinstance(self.name, str):
            raise SketchError(f"keyframe name must be a string, got {type(self.name).__name__}")


def _frame_number(value, what: str, path: str | None = None) -> float:
    """A frame number (time code) as a float: a finite int or float with |value| ≤ ``LIMITS.max_frame_number``."""

    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SketchError(f"{what} must be a number, got {short_value(value)}", path=path)
    if isinstance(value, (int, np.integer)):
        check_limit(abs(int(value)), "max_frame_number", f"{what} (absolute value)", path=path)
    value = float(value)
    if not np.isfinite(value):
        raise SketchError(f"{what} must be finite, got {value!r}", path=path)
    check_limit(abs(value), "max_frame_number", f"{what} (absolute value)", path=path)
    return value


def _file_entry(entry: dict, key: str, where: str, path: str) -> str:
    """A file name written in a keyframe entry: a non-empty string usable as a path."""
    value = entry[key]
    if not isinstance(value, str) or not value:
        raise SketchError(f"{where}.{key} must be a non-empty file name, got {short_value(value)}", path=path)
    try:
        os.fsencode(value)
    except UnicodeEncodeError:
        raise SketchError(f"{where}.{key} is not a valid file name (unencodable characters)", path=path) from None
    if "\x00" in value:
        raise SketchError(f"{where}.{key} is not a valid file name (it holds a NUL character)", path=path)
    return value


def load_keyframes(path: str | os.PathLike, *, confine: str | os.PathLike | None = None) -> tuple[list[Keyframe], dict]:
    """Read a keyframe JSON file and the cameras and sketches it names.

    Format (paths relative to the JSON file's folder)::

        {"fps": 24, "rest_frame": 0,
         "keys": [{"frame": 12, "camera": "cam.json", "sketch": "key12.svg"},
                  {"frame": 24, "camera": "cam.json", "sketch": "key24.png", "name": "up"}]}

    ``rest_frame`` (optional, null for none) is a frame held at the rest pose; ``fps`` (optional, default
    24) must be positive. Frame numbers are finite numbers with |frame| ≤ ``LIMITS.max_frame_number``; at most
    ``LIMITS.max_keyframes`` keys; no two keys (nor the rest frame) share a frame. The file is read within
    ``LIMITS.max_text_bytes`` and ``max_nesting_depth``.

    Args:
        path: The keyframe JSON file.
        confine: A folder every file read must lie in (the keyframe file, and each camera and sketch it names,
            symlinks followed); absolute entries and entries that climb out with ``..`` are errors. None:
            entries resolve relative to the file's folder (absolute ones are used as written).

    Returns:
        The keys sorted by frame, and the settings ``{"fps": float, "rest_frame": float | int | None}``.

    Raises:
        SketchError: the file is missing or not valid JSON, or a field is missing or wrongly typed; the message
            names the file and the entry (``keys[2].frame``). Errors of a named camera or sketch name that file.
        ConfinementError: a named file lies outside ``confine``.
        LimitError: too many keys, or a frame number beyond ``LIMITS.max_frame_number``.
    """
    path = os.fspath(path)
    check_confined(path, confine, what="keyframe file")
    data = read_json(path, what="keyframe file", error=SketchError)
    if not isinstance(data, dict):
        raise SketchError(f'keyframe JSON must be an object with a "keys" list, got {short_value(data)}', path=path)
    entries = data.get("keys")
    if not isinstance(entries, list) or not entries:
        raise SketchError(f'keyframe JSON needs a non-empty "keys" list, got {short_value(entries)}', path=path)
    check_limit(len(entries), "max_keyframes", "keyframes", path=path)
    fps = data.get("fps", 24.0)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps <= _MAX_FPS:
        raise SketchError(f"fps must be a positive number up to {_MAX_FPS:g}, got {short_value(fps)}", path=path)
    rest_frame = data.get("rest_frame", 0)
    if rest_frame is not None:
        checked = _frame_number(rest_frame, "rest_frame", path)
        rest_frame = rest_frame if isinstance(rest_frame, int) else checked  # an int stays an int
    parsed = []
    first_at: dict[float, int] = {}
    for index, entry in enumerate(entries):
        where = f"keys[{index}]"
        if not isinstance(entry, dict):
            raise SketchError(f"{where} must be an object, got {short_value(entry)}", path=path)
        missing = [key for key in ("frame", "camera", "sketch") if key not in entry]
        if missing:
            raise SketchError(f'{where} needs "frame", "camera" and "sketch" (missing {", ".join(missing)})', path=path)
        frame = _frame_number(entry["frame"], f"{where}.frame", path)
        if frame in first_at:
            raise SketchError(
                f"{where}.frame {frame:g} repeats keys[{first_at[frame]}].frame (two keys share a frame)", path=path
            )
        if rest_frame is not None and frame == rest_frame:
            raise SketchError(f"{where}.frame {frame:g} is also the rest_frame", path=path)
        first_at[frame] = index
        name = entry.get("name", f"key{index}")
        if not isinstance(name, str):
            raise SketchError(f"{where}.name must be a string, got {short_value(name)}", path=path)
        camera_file = resolve_relative_entry(
            _file_entry(entry, "camera", where, path), path, confine, what=f"{where}.camera"
        )
        sketch_file = resolve_relative_entry(
            _file_entry(entry, "sketch", where, path), path, confine, what=f"{where}.sketch"
        )
        parsed.append((frame, camera_file, sketch_file, name))
    cameras: dict[str, Camera] = {}
    keys = []
    for frame, camera_file, sketch_file, name in parsed:
        if camera_file not in cameras:
            cameras[camera_file] = Camera.from_json(camera_file)
        camera = cameras[camera_file]
        keys.append(Keyframe(frame, camera, load_sketch(sketch_file, camera.width, camera.height), name))
    keys.sort(key=lambda k: k.frame)
    settings = {"fps": float(fps), "rest_frame": rest_frame}
    return keys, settings


class Animation:
    """Key cages over time and the splats they produce at any frame.

    Args:
        rig: The splats bound to their rest cage (:class:`~warpcage.rig.CageRig`): its cage map and Poisson
            factorisation serve every key's optimisation and every frame, built once.

    Frames are deformed exactly (:meth:`CageRig.deform <warpcage.rig.CageRig.deform>`): a frame whose cage is
    the rest cage gives back the rest splats.
    """

    def __init__(self, rig: CageRig):
        if not isinstance(rig, CageRig):
            raise WarpcageError(f"Animation needs a CageRig (warpcage.CageRig(splats, cage)), got {type(rig).__name__}")
        self.rig = rig
        self.cage = rig.cage
        self.keys: dict[float, np.ndarray] = {}
        self.key_cameras: dict[float, tuple[str, Camera]] = {}
        self.results: dict[float, OptimizationResult] = {}

    # ------------------------------------------------------------------------------------------ keys
    def add_key(
        self, frame: float, cage_vertices: np.ndarray | None = None, *, camera: Camera | None = None, name: str = ""
    ) -> None:
        """Set the cage at ``frame`` (default: the rest cage, e.g. a rest frame), vertices (V, 3) world units."""
        vertices = self.cage.vertices if cage_vertices is None else np.asarray(cage_vertices, dtype=np.float64)
        if vertices.shape != self.cage.vertices.shape:
            raise WarpcageError(f"key cage must have shape {self.cage.vertices.shape}, got {vertices.shape}")
        self.keys[float(frame)] = vertices.copy()
        if camera is not None:
            self.key_cameras[float(frame)] = (name or f"key_{frame:g}", camera)

    @classmethod
    def from_keyframes(
        cls,
        rig: CageRig,
        keyframes: Sequence[Keyframe],
        *,
        rest_frame: float | None = 0.0,
        warm_start: bool = True,
        control: ControlMode = "dnjf",
        iterations: int = 2000,
        weights: LossWeights = LossWeights(),  # noqa: B008 - a frozen dataclass
        proxy: bool | None = None,
        pinned: np.ndarray | None = None,
        progress: bool = True,
    ) -> "Animation":
        """Optimise every keyframe on one rig and return the animation of their cages.

        Args:
            rig: The splats bound to their rest cage (shared by every key: coordinate tables built once).
            keyframes: Keys in any order (sorted by frame here).
            rest_frame: A frame held at the rest pose (None for none).
            warm_start: Start each key's optimisation from the previous key's cage (else from rest).
            control: Cage parametrisation of the optimisation (``"dnjf"``, ``"njf"``, ``"vertices"``).
            iterations: Most Adam iterations per key.
            weights: Loss weights.
            proxy: Iterate each key on a silhouette proxy of its view (see :class:`~warpcage.optimize.Deformer`;
                None: on the CPU).
            pinned: Cage vertices held exactly at rest in every key (see :class:`~warpcage.optimize.Deformer`).
            progress: Print progress lines.
        """
        animation = cls(rig)
        if rest_frame is not None:
            animation.add_key(rest_frame)
        previous = None
        for key in sorted(keyframes, key=lambda k: k.frame):
            deformer = Deformer(
                rig, key.camera, key.target, control=control, weights=weights, proxy=proxy, pinned=pinned
            )
            if warm_start and previous is not None:
                deformer.start_from(previous)
            if progress:
                print(f"keyframe {key.frame:g} ({key.name or 'unnamed'}):", flush=True)
            result = deformer.run(iterations, progress=progress)
            animation.add_key(key.frame, result.cage_vertices, camera=key.camera, name=key.name)
            animation.results[key.frame] = result
            previous = result.cage_vertices
        return animation

    @classmethod
    def from_solved_keys(
        cls,
        rig: CageRig,
        keyframes: Sequence[Keyframe],
        key_cages: Mapping[float, np.ndarray],
        *,
        rest_frame: float | None = 0.0,
    ) -> "Animation":
        """The animation of keys solved elsewhere (an executor, a farm, the studio): ``key_cages[frame]`` is the
        (V, 3) cage of each key. Keys are added in :meth:`from_keyframes`' order (the rest frame first, then by
        frame), with their cameras and names, so its stage and frames are byte for byte those of ``animate``."""
        animation = cls(rig)
        if rest_frame is not None:
            animation.add_key(rest_frame)
        for key in sorted(keyframes, key=lambda k: k.frame):
            animation.add_key(key.frame, key_cages[key.frame], camera=key.camera, name=key.name)
        return animation

    # ------------------------------------------------------------------------------------------ sampling
    @property
    def frame_range(self) -> tuple[float, float]:
        """First and last key frame."""
        if not self.keys:
            raise WarpcageError("the animation has no keys")
        frames = sorted(self.keys)
        return frames[0], frames[-1]

    def cage_at(self, frame: float, *, interpolation: Interpolation = "jacobian") -> np.ndarray:
        """Cage vertices (V, 3) at ``frame``: the key cage on a key, interpolated between keys, held outside."""
        if interpolation not in ("jacobian", "linear"):
            raise WarpcageError(f"interpolation must be 'jacobian' or 'linear', got {interpolation!r}")
        frames = sorted(self.keys)
        if not frames:
            raise WarpcageError("the animation has no keys")
        if frame <= frames[0]:
            return self.keys[frames[0]].copy()
        if frame >= frames[-1]:
            return self.keys[frames[-1]].copy()
        upper = int(np.searchsorted(frames, frame, side="right"))
        a, b = frames[upper - 1], frames[upper]
        t = (frame - a) / (b - a)
        if t == 0.0:
            return self.keys[a].copy()
        if interpolation == "linear":
            return (1.0 - t) * self.keys[a] + t * self.keys[b]
        return interpolate_cages(self.rig.poisson, self.keys[a], self.keys[b], t)

    def splats_at(self, frame: float, *, interpolation: Interpolation = "jacobian") -> GaussianSplats:
        """The deformed splats at ``frame`` (exact host deformation, SH rotated)."""
        return self.rig.deform(self.cage_at(frame, interpolation=interpolation))[0]

    def frames(self, step: float = 1.0) -> np.ndarray:
        """Time codes from the first to the last key, ``step`` apart (the last key always included).

        Raises:
            WarpcageError: ``step`` is not a positive finite number.
            LimitError: more than ``LIMITS.max_frames`` frames (checked before any is made).
        """
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not (math.isfinite(step) and step > 0):
            raise WarpcageError(f"the frame step must be a positive finite number, got {step!r}")
        first, last = self.frame_range
        check_limit(int(math.floor((last - first) / step)) + 1, "max_frames", "animation frames")
        codes = np.arange(first, last, step, dtype=np.float64)
        return np.append(codes, last) if len(codes) == 0 or codes[-1] != last else codes

    # ------------------------------------------------------------------------------------------ export
    def export_usd(
        self,
        path: str | os.PathLike,
        *,
        fps: float = 24.0,
        step: float = 1.0,
        interpolation: Interpolation = "jacobian",
        ply_sequence: str | os.PathLike | None = None,
        up_axis: str = "y",
    ) -> np.ndarray:
        """Write the animation as one USD stage (``.usda``/``.usdc``/``.usdz``), optionally also a PLY per frame.

        The stage holds the rest splats as default values and time samples per frame on positions,
        orientations, scales (and SH when rotated), the cage points (a guide mesh), extents, and the key
        cameras; ``timeCodesPerSecond``/start/end are set.

        Args:
            path: Output stage (written atomically).
            fps: Time codes per second.
            step: Frame spacing in time codes.
            interpolation: ``"jacobian"`` or ``"linear"`` in-betweens.
            ply_sequence: Folder for one PLY per frame (for tools without USD; names from :func:`ply_frame_names`),
                or None. The folder is written all or nothing, and ``frame_*.ply`` files of an earlier run that
                this one does not write are removed, so it holds exactly this animation's frames.
            up_axis: The scene's up axis, ``x`` ``y`` ``z`` ``-x`` ``-y`` ``-z`` (``"Y"``/``"Z"`` too): the stage's
                ``upAxis``, with a turn on the root prim when the up axis is not +y or +z (see
                :func:`warpcage.usd_io.stage.create_usd_stage`).

        Returns:
            The time codes written.
        """
        write_usd_animation = format_for(path, needs="write_animation")  # warpcage.usd_io's, loaded on first use

        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
            raise WarpcageError(f"fps must be a positive finite number, got {fps!r}", path=path)
        codes = self.frames(step)
        cages = [self.cage_at(t, interpolation=interpolation) for t in codes]
        frames = [self.rig.deform(vertices)[0] for vertices in cages]
        cameras = {name: camera for name, camera in self.key_cameras.values()}

        def write_stage() -> None:
            write_usd_animation(
                path,
                frames=frames,
                time_codes=codes,
                fps=fps,
                rest_splats=self.rig.bound_splats,
                cage_faces=self.cage.faces,
                cage_frames=np.stack(cages),
                rest_cage_vertices=self.cage.vertices,
                cameras=cameras or None,
                up_axis=up_axis,
            )

        if ply_sequence is None:
            write_stage()
            return codes
        names = ply_frame_names(codes)
        earlier = [n for n in _listdir(ply_sequence) if n.startswith("frame_") and n.endswith(".ply")]
        with OutputFolder(ply_sequence, [*names, *earlier]) as folder:  # the frames land together, or not at all
            for name, splats in zip(names, frames):
                write_ply(splats, folder.path(name))
            write_stage()
        return codes


def ply_frame_names(codes: np.ndarray) -> list[str]:
    """File names of per-frame PLYs: ``frame_0012.ply`` for whole time codes, ``frame_0012_500.ply`` (thousandths)
    when some are fractional, so two frames never share a name."""
    codes = np.asarray(codes, dtype=np.float64)
    if np.all(codes == np.round(codes)):
        return [f"frame_{int(t):04d}.ply" for t in codes]
    names = []
    for t in codes:
        whole = math.floor(t)
        names.append(f"frame_{whole:04d}_{int(round((t - whole) * 1000)):03d}.ply")
    if len(set(names)) != len(names):
        raise WarpcageError("frames closer than 1/1000 of a time code cannot be written as a PLY sequence")
    return names


def _listdir(folder: str | os.PathLike) -> list[str]:
    try:
        return os.listdir(folder)
    except OSError:
        return []
