"""Keyframe animation (paper §4.1, Fig. 1C): optimise a cage per keyframe sketch, interpolate the cages.

A keyframe is a (frame, camera, sketch) triple; each is optimised as in :class:`warpcage.Deformer` — from the
rest cage, or warm-started from the previous key's cage. In-between frames interpolate the key cages:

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
import json
import os
from typing import Literal, Sequence

import numpy as np

from .cage import Cage
from .cage_control import PoissonSolver, interpolate_cages
from .camera import Camera
from .coordinates import CageMap
from .deform import deform_with_map
from .errors import SketchError, WarpcageError
from .optimize import Deformer, DeformResult, LossWeights
from .sketch import load_sketch
from .splats import GaussianSplats

__all__ = ["Keyframe", "Animation", "load_keyframes"]

Interpolation = Literal["jacobian", "linear"]


@dataclasses.dataclass(frozen=True)
class Keyframe:
    """One keyframe: the silhouette the object should have from ``camera`` at time code ``frame``.

    Attributes:
        frame: Time code (frames at the stage's fps).
        camera: The sketch view.
        target: Target coverage (H, W) float32 in [0, 1] at the camera's resolution.
        name: Label used for the key camera in USD.
    """

    frame: float
    camera: Camera
    target: np.ndarray
    name: str = ""


def load_keyframes(path: str | os.PathLike) -> tuple[list[Keyframe], dict]:
    """Read a keyframe JSON file.

    Format (paths relative to the JSON file)::

        {"fps": 24, "rest_frame": 0,
         "keys": [{"frame": 12, "camera": "cam.json", "sketch": "key12.svg"},
                  {"frame": 24, "camera": "cam.json", "sketch": "key24.png"}]}

    ``rest_frame`` (optional, null for none) is a frame held at the rest pose. Returns the keys sorted by
    frame and the remaining settings (``fps``, ``rest_frame``).
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise SketchError("keyframe file does not exist", path=path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SketchError(f"not valid JSON: {exc}", path=path) from None
    if not isinstance(data, dict) or not isinstance(data.get("keys"), list) or not data["keys"]:
        raise SketchError('keyframe JSON needs a non-empty "keys" list', path=path)
    base = os.path.dirname(os.path.abspath(path))
    keys = []
    for index, entry in enumerate(data["keys"]):
        if not isinstance(entry, dict) or not {"frame", "camera", "sketch"} <= set(entry):
            raise SketchError(f'key {index} needs "frame", "camera" and "sketch"', path=path)
        if isinstance(entry["frame"], bool) or not isinstance(entry["frame"], (int, float)):
            raise SketchError(f"key {index}: frame must be a number, got {entry['frame']!r}", path=path)
        camera = Camera.from_json(os.path.join(base, entry["camera"]))
        target = load_sketch(os.path.join(base, entry["sketch"]), camera.width, camera.height)
        keys.append(Keyframe(float(entry["frame"]), camera, target, str(entry.get("name", f"key{index}"))))
    keys.sort(key=lambda k: k.frame)
    frames = [k.frame for k in keys]
    if len(set(frames)) != len(frames):
        raise SketchError(f"two keys share a frame: {frames}", path=path)
    settings = {"fps": float(data.get("fps", 24.0)), "rest_frame": data.get("rest_frame", 0)}
    if settings["rest_frame"] is not None and settings["rest_frame"] in frames:
        raise SketchError(f"rest_frame {settings['rest_frame']} is also a keyframe", path=path)
    return keys, settings


class Animation:
    """Key cages over time and the splats they produce at any frame.

    Args:
        splats: Rest splats.
        cage: Rest cage (``vertices`` (V, 3), ``faces`` (F, 3), outward).
        kind: Cage coordinates (``"green"`` or ``"mvc"``).
        outside: Policy for splats outside the cage (see :class:`warpcage.coordinates.CageMap`).
        device: Warp device for the per-frame deformation.
    """

    def __init__(self, splats: GaussianSplats, cage, *, kind: Literal["green", "mvc"] = "green",
                 outside: Literal["error", "rigid", "drop"] = "rigid", device=None):
        self.splats = splats
        self.cage = Cage(np.asarray(cage.vertices, dtype=np.float64), np.asarray(cage.faces, dtype=np.int32))
        self.kind, self.outside, self.device = kind, outside, device
        self.keys: dict[float, np.ndarray] = {}
        self.key_cameras: dict[float, tuple[str, Camera]] = {}
        self.results: dict[float, DeformResult] = {}
        self._solver = PoissonSolver(self.cage.vertices, self.cage.faces, device="cpu", device_inverse=False)
        self._cage_map: CageMap | None = None

    # ------------------------------------------------------------------------------------------ keys
    def add_key(self, frame: float, cage_vertices: np.ndarray | None = None, *, camera: Camera | None = None,
                name: str = "") -> None:
        """Set the cage at ``frame`` (default: the rest cage, e.g. a rest frame)."""
        vertices = self.cage.vertices if cage_vertices is None else np.asarray(cage_vertices, dtype=np.float64)
        if vertices.shape != self.cage.vertices.shape:
            raise WarpcageError(f"key cage must have shape {self.cage.vertices.shape}, got {vertices.shape}")
        self.keys[float(frame)] = vertices.copy()
        if camera is not None:
            self.key_cameras[float(frame)] = (name or f"key_{frame:g}", camera)

    @classmethod
    def from_keyframes(cls, splats: GaussianSplats, cage, keyframes: Sequence[Keyframe], *,
                       rest_frame: float | None = 0.0, warm_start: bool = True, mode: str = "dnjf",
                       iterations: int = 2000, weights: LossWeights = LossWeights(), kind: str = "green",
                       outside: str = "rigid", device=None, progress: bool = True) -> "Animation":
        """Optimise every keyframe and return the animation of their cages.

        Args:
            splats: Rest splats.
            cage: Rest cage.
            keyframes: Keys in any order (sorted by frame here).
            rest_frame: A frame held at the rest pose (None for none).
            warm_start: Start each key's optimisation from the previous key's cage (else from rest).
            mode: Cage parametrisation of the optimisation (``"dnjf"``, ``"njf"``, ``"vertices"``).
            iterations: Most Adam iterations per key.
            weights: Loss weights.
            kind: Cage coordinates.
            outside: Policy for splats outside the cage.
            device: Warp device.
            progress: Print progress lines.
        """
        animation = cls(splats, cage, kind=kind, outside=outside, device=device)
        if rest_frame is not None:
            animation.add_key(rest_frame)
        previous = None
        for key in sorted(keyframes, key=lambda k: k.frame):
            deformer = Deformer(splats, animation.cage, key.camera, key.target, mode=mode, kind=kind,
                                weights=weights, outside=outside, device=device)
            if warm_start and previous is not None:
                deformer.start_from(previous)
            if progress:
                print(f"keyframe {key.frame:g} ({key.name or 'unnamed'}):", flush=True)
            result = deformer.run(iterations, progress=progress)
            animation.add_key(key.frame, result.cage_vertices, camera=key.camera, name=key.name)
            animation.results[key.frame] = result
            previous = result.cage_vertices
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
        return interpolate_cages(self._solver, self.keys[a], self.keys[b], t)

    def splats_at(self, frame: float, *, interpolation: Interpolation = "jacobian") -> GaussianSplats:
        """The deformed splats at ``frame`` (covariances J Σ Jᵀ, SH rotated), computed on the device."""
        if self._cage_map is None:
            self._cage_map = CageMap(self.splats.means, self.cage, kind=self.kind, outside=self.outside,
                                     device=self.device)
        return deform_with_map(self.splats, self._cage_map, self.cage_at(frame, interpolation=interpolation))[0]

    def frames(self, step: float = 1.0) -> np.ndarray:
        """Time codes from the first to the last key, ``step`` apart (the last key always included)."""
        first, last = self.frame_range
        codes = np.arange(first, last, step, dtype=np.float64)
        return np.append(codes, last) if len(codes) == 0 or codes[-1] != last else codes

    # ------------------------------------------------------------------------------------------ export
    def export_usd(self, path: str | os.PathLike, *, fps: float = 24.0, step: float = 1.0,
                   interpolation: Interpolation = "jacobian", ply_sequence: str | os.PathLike | None = None,
                   up_axis: Literal["Y", "Z"] = "Y") -> np.ndarray:
        """Write the animation as one USD stage (``.usda``/``.usdc``/``.usdz``), optionally also a PLY per frame.

        The stage holds the rest splats as default values and time samples per frame on positions,
        orientations, scales (and SH when rotated), the cage points (a guide mesh), extents, and the key
        cameras; ``timeCodesPerSecond``/start/end are set.

        Args:
            path: Output stage (written atomically).
            fps: Time codes per second.
            step: Frame spacing in time codes.
            interpolation: ``"jacobian"`` or ``"linear"`` in-betweens.
            ply_sequence: Folder for ``frame_XXXX.ply`` files (for tools without USD), or None.
            up_axis: Stage up axis metadata.

        Returns:
            The time codes written.
        """
        from .scene_io import write_ply
        from .usd_io import write_usd_animation

        codes = self.frames(step)
        cages = [self.cage_at(t, interpolation=interpolation) for t in codes]
        if self._cage_map is None:
            self._cage_map = CageMap(self.splats.means, self.cage, kind=self.kind, outside=self.outside,
                                     device=self.device)
        frames = [deform_with_map(self.splats, self._cage_map, vertices)[0] for vertices in cages]
        if ply_sequence is not None:
            os.makedirs(ply_sequence, exist_ok=True)
            for t, splats in zip(codes, frames):
                write_ply(splats, os.path.join(ply_sequence, f"frame_{int(round(t)):04d}.ply"))
        rest = self.splats.subset(self._cage_map.report.kept_index) \
            if len(self._cage_map.report.kept_index) != len(self.splats) else self.splats
        cameras = {name: camera for name, camera in self.key_cameras.values()}
        write_usd_animation(path, frames=frames, time_codes=codes, fps=fps, rest_splats=rest,
                            cage_faces=self.cage.faces, cage_frames=np.stack(cages),
                            rest_cage_vertices=self.cage.vertices, cameras=cameras or None, up_axis=up_axis)
        return codes
