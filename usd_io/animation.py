"""Time-sampled animation of splats, cage and cameras in one USD stage.

Layout written by :func:`write_usd_animation` (``/Scene`` is the stage's default prim)::

    /Scene/Splats        ParticleField3DGaussianSplat: positions, orientations, scales, extent time-sampled
                         (opacities and SH too when any frame changes them); rest pose as default values
    /Scene/Cage          guide Mesh: fixed topology, points and extent time-sampled; rest cage as default
    /Scene/Cameras/<n>   Camera: static, or time-sampled pose and intrinsics

Stage metadata: ``timeCodesPerSecond`` = ``framesPerSecond`` = fps, ``startTimeCode`` / ``endTimeCode`` = the
first / last time code. Between samples USD interpolates (lerp of positions and scales, slerp of
orientations). A frame is read back with ``read_usd_splats(path, time=t)``; the rest pose (default values)
with ``time=None``.

All arrays go through ``Vt.*Array.FromNumpy``; there is no per-element Python. Large animations should be
written as ``.usdc`` (or ``.usdz``): a ``.usda`` text file of 100k splats × 100 frames is gigabytes.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
from pxr import Usd, UsdGeom

from warpcage.camera import Camera
from warpcage.confine import ConfineRoot
from warpcage.errors import CageError, CameraError, SceneFormatError, SplatDataError
from warpcage.limits import check_limit
from warpcage.splats import GaussianSplats

from .cage import add_usd_cage, cage_arrays, set_usd_cage_points
from .camera import add_usd_camera, camera_prim_names
from .diagnostics import usd_diagnostics
from .splats import (
    define_splat_prim,
    read_usd_splats,
    resolve_splat_prim,
    set_splat_extra,
    set_splat_values,
    usd_splat_values,
)
from .stage import (
    as_prim_path,
    camera_in_stage_world,
    create_usd_stage,
    describe_name,
    save_usd_stage,
    source_name,
    stage_from_source,
    stage_identifier,
    stage_up_rotation,
)

__all__ = ["iter_usd_frames", "read_usd_time_codes", "write_usd_animation"]

#: Keys a mapping of stacked frame arrays may hold, with the per-frame shape tail after (T, N).
_FRAME_KEYS = {"means": (3,), "quats": (4,), "log_scales": (3,), "opacity_logits": (), "sh": None}


class _Frames:
    """Uniform per-frame access to a sequence of GaussianSplats or a mapping of stacked [T, N, ...] arrays."""

    def __init__(self, frames, rest: GaussianSplats | None):
        if isinstance(frames, Mapping):
            unknown = set(frames) - set(_FRAME_KEYS)
            if unknown:
                raise SplatDataError(f"unknown frame array key(s) {sorted(unknown)}; use {sorted(_FRAME_KEYS)}")
            if "means" not in frames:
                raise SplatDataError("frame arrays need at least 'means' of shape (T, N, 3)")
            missing = set(_FRAME_KEYS) - set(frames)
            if missing and rest is None:
                raise SplatDataError(f"frame arrays lack {sorted(missing)}: pass rest_splats to supply them")
            self.arrays = {key: np.asarray(value) for key, value in frames.items()}
            self.count = len(self.arrays["means"])
            for key, value in self.arrays.items():
                if value.ndim < 2 or len(value) != self.count:
                    raise SplatDataError(
                        f"frame array {key!r} must have shape (T={self.count}, N, ...), got {value.shape}"
                    )
            self.sequence = None
        else:
            self.arrays = None
            self.sequence = frames
            self.count = len(frames)
        if self.count == 0:
            raise SplatDataError("an animation needs at least one frame")
        self.rest = rest

    def varying(self, key: str) -> bool:
        """Whether ``key`` is given per frame (mapping input) — it then may differ between frames."""
        return self.arrays is None or key in self.arrays

    def __getitem__(self, t: int) -> GaussianSplats:
        if self.sequence is not None:
            frame = self.sequence[t]
            if not isinstance(frame, GaussianSplats):
                raise SplatDataError(f"frame {t} is a {type(frame).__name__}, expected GaussianSplats")
            return frame
        rest = self.rest
        fields = {key: (self.arrays[key][t] if key in self.arrays else getattr(rest, key)) for key in _FRAME_KEYS}
        return GaussianSplats(**fields)


def _time_codes(time_codes, count: int) -> np.ndarray:
    times = np.arange(count, dtype=np.float64) if time_codes is None else np.asarray(time_codes, dtype=np.float64)
    if times.shape != (count,):
        raise SceneFormatError(f"time_codes must have one entry per frame ({count}), got shape {times.shape}")
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise SceneFormatError("time_codes must be finite and strictly increasing")
    return times


def write_usd_animation(
    path: str | os.PathLike,
    *,
    frames: Sequence[GaussianSplats] | Mapping[str, np.ndarray],
    time_codes: Sequence[float] | np.ndarray | None = None,
    fps: float = 24.0,
    rest_splats: GaussianSplats | None = None,
    cage_faces: np.ndarray | None = None,
    cage_frames: Sequence[np.ndarray] | np.ndarray | None = None,
    rest_cage_vertices: np.ndarray | None = None,
    cameras: Mapping[str, Camera | Sequence[Camera]] | None = None,
    prim_path: str = "/Scene/Splats",
    up_axis: str = "y",
    meters_per_unit: float = 1.0,
) -> None:
    """Write deformed splats (and optionally the cage and cameras) per frame as one time-sampled stage.

    Args:
        path: ``.usdc`` / ``.usd`` / ``.usdz`` (or ``.usda`` for small tests); written atomically.
        frames: T frames of the same N splats and SH degree, world space: a sequence of ``GaussianSplats``
            (anything with ``len`` and indexing, so it may build frames lazily), or a mapping of stacked
            arrays ``{"means": [T, N, 3], "quats": [T, N, 4], "log_scales": [T, N, 3],
            "opacity_logits": [T, N], "sh": [T, N, K, 3]}`` of which only ``means`` is required; missing
            keys are constant and taken from ``rest_splats``.
        time_codes: T strictly increasing time codes; ``None`` means 0, 1, ..., T − 1.
        fps: Time codes per second (``timeCodesPerSecond`` and ``framesPerSecond``).
        rest_splats: Undeformed splats, authored as the attributes' default values (read with
            ``time=None``); without it the defaults of the non-animated attributes come from frame 0.
            Its ``extra`` properties (else frame 0's) are written once, not animated.
        cage_faces: Cage triangles [F, 3] (counter-clockwise seen from outside), required with cage_frames.
        cage_frames: Deformed cage vertices per frame, [T, V, 3] (array or sequence of [V, 3]).
        rest_cage_vertices: Rest cage vertices [V, 3], authored as the default ``points``.
        cameras: Cameras by name: a ``Camera`` is static, a sequence of T cameras is time-sampled.
        prim_path: Particle field prim; the cage is its sibling ``Cage``, cameras go to sibling ``Cameras``.
        up_axis: The data's up axis (``x`` … ``-z``, or ``"Y"``, ``"Z"``; see
            :func:`~warpcage.usd_io.stage.create_usd_stage`).
        meters_per_unit: Stage ``metersPerUnit`` metadata.

    Raises:
        SplatDataError: frames with different N or SH degree, or non-finite data. CageError: cage arrays
            of wrong shapes or a V that changes. CameraError: a camera sequence of the wrong length.
        SceneFormatError: bad path, prim path or time codes.
    """
    source = _Frames(frames, rest_splats)
    times = _time_codes(time_codes, source.count)
    if not (np.isfinite(fps) and fps > 0):
        raise SceneFormatError(f"fps must be positive, got {fps!r}")
    target = as_prim_path(prim_path)
    if target.pathElementCount < 2:
        raise SceneFormatError(f"prim_path must have a parent prim, such as '/Scene/Splats', got {prim_path!r}")
    stage = create_usd_stage(
        up_axis=up_axis, meters_per_unit=meters_per_unit, default_prim=str(target.GetPrefixes()[0])
    )
    turn = stage_up_rotation(up_axis)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(float(times[0]))
    stage.SetEndTimeCode(float(times[-1]))

    _author_splat_frames(stage, str(target), source, times)
    parent = target.GetParentPath()
    if cage_frames is not None or cage_faces is not None:
        _author_cage_frames(stage, str(parent.AppendChild("Cage")), cage_faces, cage_frames, rest_cage_vertices, times)
    for name, value in camera_prim_names(cameras).items():
        camera_path = str(parent.AppendChild("Cameras").AppendChild(name))
        if isinstance(value, Camera):
            add_usd_camera(stage, camera_in_stage_world(value, turn), camera_path)
            continue
        sequence = list(value)
        if len(sequence) != len(times) or not all(isinstance(c, Camera) for c in sequence):
            raise CameraError(f"camera {name!r} must be a Camera or a sequence of {len(times)} Cameras")
        for camera, t in zip(sequence, times):
            add_usd_camera(stage, camera_in_stage_world(camera, turn), camera_path, time=float(t))
    save_usd_stage(stage, path)


def _author_splat_frames(stage: Usd.Stage, prim_path: str, source: _Frames, times: np.ndarray) -> None:
    first = source[0]
    n, degree = len(first), first.sh_degree
    reference = source.rest if source.rest is not None else first
    if len(reference) != n or reference.sh_degree != degree:
        raise SplatDataError(
            f"rest_splats has N={len(reference)}, degree {reference.sh_degree}; frames have N={n}, degree {degree}"
        )

    # Opacities and SH are time-sampled only when some frame differs from the default value.
    sampled = {"positions", "orientations", "scales", "extent"}
    for key, field in (("opacities", "opacity_logits"), ("sh", "sh")):
        if source.varying(field):
            ref = getattr(reference, field)
            for t in range(source.count):
                if not np.array_equal(getattr(source[t], field), ref):
                    sampled.add(key)
                    break

    field = define_splat_prim(stage, prim_path, degree)
    defaults = usd_splat_values(reference)
    if source.rest is None:
        defaults = {key: value for key, value in defaults.items() if key not in sampled}
    set_splat_values(field, defaults, Usd.TimeCode.Default())
    set_splat_extra(field, reference.extra, Usd.TimeCode.Default())
    for t, time in enumerate(times):
        frame = source[t]
        if len(frame) != n or frame.sh_degree != degree:
            raise SplatDataError(
                f"frame {t} has N={len(frame)}, degree {frame.sh_degree}; frame 0 has N={n}, degree {degree}"
            )
        set_splat_values(field, usd_splat_values(frame, sampled), Usd.TimeCode(float(time)))


def _author_cage_frames(stage, prim_path, faces, cage_frames, rest_vertices, times) -> None:
    if faces is None or cage_frames is None:
        raise CageError("an animated cage needs both cage_faces and cage_frames")
    if len(cage_frames) != len(times):
        raise CageError(f"cage_frames has {len(cage_frames)} frames, expected {len(times)}")
    first, faces = cage_arrays((cage_frames[0], faces))
    if rest_vertices is not None:
        rest, _ = cage_arrays((rest_vertices, faces))
        if len(rest) != len(first):
            raise CageError(f"rest_cage_vertices has {len(rest)} vertices, cage_frames have {len(first)}")
        prim = add_usd_cage(stage, (rest, faces), prim_path)
    else:
        prim = add_usd_cage(stage, (first, faces), prim_path, time=float(times[0]))
    mesh = UsdGeom.Mesh(prim)
    for t, time in enumerate(times):
        vertices, _ = cage_arrays((cage_frames[t], faces))
        if len(vertices) != len(first):
            raise CageError(f"cage frame {t} has {len(vertices)} vertices, frame 0 has {len(first)}")
        set_usd_cage_points(mesh, vertices, Usd.TimeCode(float(time)))


def read_usd_time_codes(
    source: str | os.PathLike | Usd.Stage, *, prim_path: str | None = None, confine: ConfineRoot = None
) -> np.ndarray:
    """Sorted time codes at which the particle field's positions, orientations or scales are sampled
    (float64, shape [T]; empty for a static field).

    Args:
        source: USD file or open stage.
        prim_path: The particle field prim (see :func:`~warpcage.usd_io.read_usd_splats`).
        confine: Folder the file and every layer it composes must lie in; None: no confinement.

    Raises:
        SceneFormatError: as :func:`~warpcage.usd_io.read_usd_splats`.
        LimitError: an attribute with more time samples than ``LIMITS.max_frames``.
        ConfinementError: the file or a dependency lies outside ``confine``.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
        where = stage_identifier(stage)
        prim = resolve_splat_prim(stage, prim_path, where)
        times: set[float] = set()
        for name in ("positions", "positionsh", "orientations", "orientationsh", "scales", "scalesh"):
            attr = prim.GetAttribute(name)
            if attr:
                check_limit(
                    attr.GetNumTimeSamples(), "max_frames", f"{describe_name(attr.GetPath())}: time samples", path=where
                )
                times.update(attr.GetTimeSamples())
        return np.array(sorted(times), dtype=np.float64)


def iter_usd_frames(
    source: str | os.PathLike | Usd.Stage,
    *,
    prim_path: str | None = None,
    strict: bool = True,
    confine: ConfineRoot = None,
) -> Iterator[tuple[float, GaussianSplats]]:
    """Yield (time code, splats in world space) for every time sample of an animated particle field, opening
    the file once.

    Args:
        source: USD file or open stage.
        prim_path: The particle field prim (see :func:`~warpcage.usd_io.read_usd_splats`).
        strict: As for :func:`~warpcage.usd_io.read_usd_splats`.
        confine: Folder the file and every layer it composes must lie in; None: no confinement.

    Raises:
        SceneFormatError, LimitError, ConfinementError: as :func:`read_usd_time_codes` and
            :func:`~warpcage.usd_io.read_usd_splats`.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
    for time in read_usd_time_codes(stage, prim_path=prim_path):
        frame = read_usd_splats(stage, prim_path=prim_path, time=float(time), strict=strict)
        yield float(time), frame  # outside any diagnostics block: the consumer's output is not captured
