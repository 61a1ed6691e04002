"""Keyframe solves as pure, resumable tasks: (scene, rest cage, camera, sketch, options) → key cage + metrics.

Every key of an animation is an independent optimisation from the rest cage (paper §4.1 without warm start),
so each is a *task* any executor can run anywhere (:mod:`warpcage.executors`): :func:`solve_key` takes a
:class:`KeySolve` spec and the :class:`SceneInputs` it names and returns a :class:`KeyResult`, reading and writing
no file. A :class:`KeyStore` keeps finished keys as two small files named by the spec's :attr:`KeySolve.digest`:

* ``key-<digest>.obj``: the optimised cage (rest cage faces, exact float64 vertices: :meth:`Cage.save
  <warpcage.cage.Cage.save>` writes 17 significant digits);
* ``key-<digest>.json``: the digest, what it covers, the metrics and any warnings of the solve; written last,
  so its presence means the key is done.

The digest is a SHA-256 over the *content* of the inputs as read (the splat arrays, the rest cage's vertices
and faces, the camera's parameters, the target coverage at the camera's resolution), the canonical options,
the device kind (``cpu`` / ``cuda``) and the warpcage version: a rerun with the same inputs finds the key done
and skips it, a changed sketch, camera, option or release solves it again, and the same content saved in
another file format (or a USD scene whose sublayer changed) is covered too. On the CPU a solve is
deterministic: the same spec gives the same cage bit for bit in any process.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import warnings
from typing import TYPE_CHECKING, Any, get_args

import numpy as np

from .cage import Cage
from .cage_control import ControlMode
from .camera import Camera
from .coordinates import CoordinateKind, CoordinatesMode, OutsidePolicy
from .errors import CageError, SketchError, WarpcageError
from .json_io import read_json
from .limits import check_limit
from .splats import GaussianSplats

if TYPE_CHECKING:
    from .rig import CageRig

__all__ = ["SolveOptions", "SceneInputs", "KeySolve", "KeyResult", "KeyStore", "solve_key", "bind_rig", "share_rig"]

#: Version of the key files' layout (part of every digest).
SOLVE_FORMAT = 1

_CONTROLS = get_args(ControlMode)
_KINDS = get_args(CoordinateKind)
_OUTSIDE = get_args(OutsidePolicy)
_COORDINATES = get_args(CoordinatesMode)


def _version() -> str:
    from . import __version__

    return __version__


@dataclasses.dataclass(frozen=True)
class SolveOptions:
    """Everything besides the inputs that decides a key's result (the words of :class:`~warpcage.rig.CageRig`
    and :class:`~warpcage.optimize.Deformer`).

    Attributes:
        control: Cage parametrisation, ``"dnjf"``, ``"njf"`` or ``"vertices"``.
        iterations: Most Adam iterations (1 ≤ iterations ≤ ``LIMITS.max_iterations``).
        patience: Plateau window of the early stop, iterations (0: never stop early).
        lr: Adam learning rate (positive).
        kind: Cage coordinates, ``"green"`` or ``"mvc"``.
        outside: Policy for splats outside the cage (see :class:`~warpcage.rig.CageRig`).
        coordinates: ``"auto"``, ``"dense"`` or ``"recompute"``.
        memory_budget_bytes: Budget of the dense tables for ``coordinates="auto"``, bytes, or None.
        proxy: Iterate on a silhouette proxy: None (the Deformer's choice: on the CPU, or for a rig that
            recomputes its coordinates), True or False.
        pinned: Sorted indices of cage vertices held at rest, or None.
        max_anisotropy: Needle guard factor (≥ 1), or None.

    Raises:
        WarpcageError: an option outside its choices or range.
        LimitError: ``iterations`` above ``LIMITS.max_iterations``.
    """

    control: ControlMode = "dnjf"
    iterations: int = 2000
    patience: int = 200
    lr: float = 0.002
    kind: CoordinateKind = "green"
    outside: OutsidePolicy = "auto"
    coordinates: CoordinatesMode = "auto"
    memory_budget_bytes: int | None = None
    proxy: bool | None = None
    pinned: tuple[int, ...] | None = None
    max_anisotropy: float | None = None

    def __post_init__(self) -> None:
        for name, choices in (
            ("control", _CONTROLS),
            ("kind", _KINDS),
            ("outside", _OUTSIDE),
            ("coordinates", _COORDINATES),
        ):
            if not isinstance(getattr(self, name), str) or getattr(self, name) not in choices:
                raise WarpcageError(f"{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")
        for name, low in (("iterations", 1), ("patience", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise WarpcageError(f"{name} must be an integer >= {low}, got {value!r}")
        check_limit(self.iterations, "max_iterations", "iterations per key")
        if (
            isinstance(self.lr, bool)
            or not isinstance(self.lr, (int, float))
            or not (np.isfinite(self.lr) and self.lr > 0)
        ):
            raise WarpcageError(f"lr must be a positive finite number, got {self.lr!r}")
        object.__setattr__(self, "lr", float(self.lr))
        budget = self.memory_budget_bytes
        if budget is not None and (isinstance(budget, bool) or not isinstance(budget, int) or budget <= 0):
            raise WarpcageError(f"memory_budget_bytes must be a positive integer or None, got {budget!r}")
        if self.proxy is not None and not isinstance(self.proxy, bool):
            raise WarpcageError(f"proxy must be None, True or False, got {self.proxy!r}")
        if self.pinned is not None:
            pins = np.asarray(self.pinned)
            if pins.ndim != 1 or (pins.size and (pins.dtype.kind not in "iu" or pins.min() < 0)):
                raise WarpcageError("pinned must be a list of non-negative cage vertex indices")
            object.__setattr__(self, "pinned", tuple(sorted({int(i) for i in pins.tolist()})))
        guard = self.max_anisotropy
        if guard is not None:
            if (
                isinstance(guard, bool)
                or not isinstance(guard, (int, float))
                or not (np.isfinite(guard) and guard >= 1)
            ):
                raise WarpcageError(f"max_anisotropy must be a finite number >= 1 or None, got {guard!r}")
            object.__setattr__(self, "max_anisotropy", float(guard))

    def canonical(self) -> dict[str, Any]:
        """The options as a JSON-ready dict with sorted keys (what the digest covers)."""
        values = dataclasses.asdict(self)
        values["pinned"] = None if self.pinned is None else list(self.pinned)
        return dict(sorted(values.items()))

    def binding(self) -> tuple:
        """The options that decide the rig (cage coordinates and outside policy), a hashable tuple."""
        return (self.kind, self.outside, self.coordinates, self.memory_budget_bytes)


def _hash_arrays(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape};".encode())
        digest.update(array.data)  # contiguous: the bytes as they are, no copy
    return digest.hexdigest()


@dataclasses.dataclass(frozen=True)
class SceneInputs:
    """What every key of a shot shares: the rest splats and the rest cage, and the digest of their content.

    Executors ship it once (Ray: one ``ray.put``; a process pool: once per worker) and tasks name it by
    ``digest``.

    Attributes:
        splats: Rest splats, world space (host).
        cage: Rest cage (vertices (V, 3) float64 world units, faces (F, 3) int32, counter-clockwise from outside).
        digest: SHA-256 of the splat arrays (means, quats, log scales, opacity logits, SH, extras) and the cage's
            vertices and faces.
    """

    splats: GaussianSplats
    cage: Cage
    digest: str

    @classmethod
    def of(cls, splats: GaussianSplats, cage: Cage) -> "SceneInputs":
        """Bundle a scene and its rest cage with the digest of their content (hashes every array once)."""
        if not isinstance(splats, GaussianSplats):
            raise WarpcageError(f"SceneInputs needs GaussianSplats, got {type(splats).__name__}")
        if not isinstance(cage, Cage):
            raise CageError(f"SceneInputs needs a warpcage Cage, got {type(cage).__name__}")
        extras = [splats.extra[name] for name in sorted(splats.extra)]
        digest = _hash_arrays(
            splats.means,
            splats.quats,
            splats.log_scales,
            splats.opacity_logits,
            splats.sh,
            *extras,
            cage.vertices,
            cage.faces,
        )
        return cls(splats, cage, digest)


@dataclasses.dataclass(frozen=True)
class KeySolve:
    """One key's solve: the spec a task runs (small: the scene travels apart, named by ``scene``).

    Attributes:
        name: Key name (the USD key camera's label; reports name failed keys by ``label``).
        frame: Time code of the key.
        camera: The sketch view (OpenCV pinhole).
        target: Target coverage (H, W) float32 in [0, 1] at the camera's resolution.
        scene: :attr:`SceneInputs.digest` of the scene and rest cage this key deforms.
        options: The solve's options.
        device: Warp device to solve on (``"cpu"``, ``"cuda:0"``); executors may choose another of the same kind.
        shot: Shot name, for reports (``shot/name``).

    Raises:
        SketchError: a target that is not (H, W) at the camera's resolution.
    """

    name: str
    frame: float
    camera: Camera
    target: np.ndarray
    scene: str
    options: SolveOptions
    device: str = "cpu"
    shot: str = ""

    def __post_init__(self) -> None:
        target = np.ascontiguousarray(self.target, dtype=np.float32)
        if target.shape != (self.camera.height, self.camera.width):
            raise SketchError(
                f"key {self.name!r}: target shape {target.shape} is not the camera's "
                f"{self.camera.height}x{self.camera.width} (H x W)"
            )
        object.__setattr__(self, "target", target)
        object.__setattr__(self, "frame", float(self.frame))

    @property
    def label(self) -> str:
        """``shot/name`` (or ``name`` outside a shot), the key's name in reports."""
        return f"{self.shot}/{self.name}" if self.shot else self.name

    @property
    def device_kind(self) -> str:
        """``"cuda"`` or ``"cpu"``: the part of the device the digest covers."""
        return "cuda" if str(self.device).startswith("cuda") else "cpu"

    @functools.cached_property
    def digest(self) -> str:
        """SHA-256 (hex) of the inputs' content, the canonical options, the device kind and the version."""
        described = {
            "format": SOLVE_FORMAT,
            "warpcage": _version(),
            "scene": self.scene,
            "camera": self.camera.to_dict(),
            "target": _hash_arrays(self.target),
            "options": self.options.canonical(),
            "device": self.device_kind,
        }
        return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class KeyResult:
    """A solved key.

    Attributes:
        digest: The spec's :attr:`KeySolve.digest`.
        cage_vertices: Optimised cage vertices (V, 3) float64, world units, the rest cage's vertex order.
        metrics: JSON-ready scalar results of :attr:`OptimizationResult.metrics
            <warpcage.optimize.OptimizationResult.metrics>`.
        warnings: Warnings the solve emitted (one line each), for the driver to show.
        cached: True when read back from a :class:`KeyStore` instead of solved.
    """

    digest: str
    cage_vertices: np.ndarray
    metrics: dict
    warnings: tuple[str, ...] = ()
    cached: bool = False


# ---------------------------------------------------------------------------------------------- the task
_RIGS: dict[tuple, CageRig] = {}  # one rig per process (the last one bound): keys of a shot share it


def bind_rig(scene: SceneInputs, options: SolveOptions, device: str | None = None) -> CageRig:
    """The :class:`~warpcage.rig.CageRig` of ``scene`` under ``options``' binding, kept for the next call.

    One rig per process is kept (the last one asked for), so the keys of a shot solved one after another in
    one process (a worker, or the driver that merges) bind the splats once.

    Args:
        scene: Rest splats and cage.
        options: Their ``kind``, ``outside``, ``coordinates`` and ``memory_budget_bytes`` are used.
        device: Warp device; None = Warp's default.
    """
    import warp as wp

    from .rig import CageRig

    alias = wp.get_device(device).alias
    key = (scene.digest, options.binding(), alias)
    rig = _RIGS.get(key)
    if rig is None:
        _RIGS.clear()  # free the previous rig's device memory before binding the next
        kind, outside, coordinates, budget = options.binding()
        rig = CageRig(
            scene.splats,
            scene.cage,
            kind=kind,
            outside=outside,
            coordinates=coordinates,
            memory_budget_bytes=budget,
            device=alias,
        )
        _RIGS[key] = rig
    return rig


def share_rig(scene: SceneInputs, options: SolveOptions, rig: CageRig) -> None:
    """Keep an existing rig of ``scene`` (bound with ``options``' binding, as :func:`bind_rig` would bind it)
    for the solves of this process, so a driver that already bound the splats does not bind them again."""
    _RIGS.clear()
    _RIGS[(scene.digest, options.binding(), rig.device.alias)] = rig


def _json_ready(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    return value


def solve_key(spec: KeySolve, scene: SceneInputs, device: str | None = None) -> KeyResult:
    """Solve one key: optimise the rest cage until the splats' silhouette from ``spec.camera`` matches its target.

    Pure: reads and writes no file, and on the CPU the same spec gives the same cage bit for bit. The rig is
    shared with the previous call of this process when it was for the same scene and binding (:func:`bind_rig`).
    Warnings of the solve (a tangled cage) are returned in :attr:`KeyResult.warnings`, not shown.

    Args:
        spec: The key.
        scene: The scene and rest cage named by ``spec.scene``.
        device: Warp device to solve on; None = ``spec.device``.

    Raises:
        WarpcageError: ``scene`` is not the one the spec names, or the solve's inputs are unusable (an empty
            target, bad pins, ...).
    """
    import warp as wp

    from .optimize import Deformer

    if scene.digest != spec.scene:
        raise WarpcageError(f"key {spec.label}: given the scene {scene.digest[:12]}, but it needs {spec.scene[:12]}")
    options = spec.options
    device = spec.device if device is None else device
    if ("cuda" if wp.get_device(device).is_cuda else "cpu") != spec.device_kind:  # results differ by kind
        raise WarpcageError(f"key {spec.label}: a {spec.device_kind} key cannot be solved on {device}")
    rig = bind_rig(scene, options, device)
    pinned = None if options.pinned is None else np.asarray(options.pinned, dtype=np.int64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        deformer = Deformer(
            rig,
            spec.camera,
            spec.target,
            control=options.control,
            lr=options.lr,
            max_anisotropy=options.max_anisotropy,
            proxy=options.proxy,
            pinned=pinned,
        )
        result = deformer.run(options.iterations, patience=options.patience, progress=False)
    messages = tuple(dict.fromkeys(str(w.message) for w in caught))
    return KeyResult(
        spec.digest, np.asarray(result.cage_vertices, dtype=np.float64), _json_ready(result.metrics), messages
    )


# ---------------------------------------------------------------------------------------------- the files
class KeyStore:
    """A folder of finished keys, two files each, named by the spec's digest (see the module docstring).

    Args:
        folder: The folder (created on the first :meth:`save`).
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = os.fspath(folder)

    def paths(self, digest: str) -> tuple[str, str]:
        """The cage OBJ and metrics JSON of a digest."""
        stem = os.path.join(self.folder, f"key-{digest}")
        return stem + ".obj", stem + ".json"

    def load(self, spec: KeySolve, scene: SceneInputs) -> KeyResult | None:
        """The finished key of ``spec`` (``cached=True``), or None when it has not been solved.

        A key whose files are missing, unreadable, of another digest or whose cage does not match the rest
        cage's vertex count counts as not solved (it is solved again and its files replaced).
        """
        obj, meta = self.paths(spec.digest)
        if not (os.path.isfile(meta) and os.path.isfile(obj)):
            return None
        try:
            record = read_json(meta, what="key metrics file")
            cage = Cage.load(obj)
        except WarpcageError:
            return None
        if not isinstance(record, dict) or record.get("digest") != spec.digest or record.get("format") != SOLVE_FORMAT:
            return None
        if cage.vertices.shape != scene.cage.vertices.shape:
            return None
        metrics = record["metrics"] if isinstance(record.get("metrics"), dict) else {}
        notes = record["warnings"] if isinstance(record.get("warnings"), list) else []
        return KeyResult(spec.digest, cage.vertices, metrics, tuple(str(n) for n in notes), cached=True)

    def save(self, spec: KeySolve, scene: SceneInputs, result: KeyResult) -> tuple[str, str]:
        """Write a solved key: the cage OBJ first, then the JSON (each atomically); returns both paths."""
        from .atomic_file import atomic_output

        obj, meta = self.paths(result.digest)
        os.makedirs(self.folder, exist_ok=True)
        Cage(result.cage_vertices, scene.cage.faces).save(obj)
        record = {
            "format": SOLVE_FORMAT,
            "digest": result.digest,
            "warpcage": _version(),
            "inputs": {
                "scene_and_cage": spec.scene,
                "camera": spec.camera.to_dict(),
                "target": _hash_arrays(spec.target),
                "device": spec.device_kind,
            },
            "options": spec.options.canonical(),
            "solved_as": spec.label,
            "frame": spec.frame,
            "metrics": result.metrics,
            "warnings": list(result.warnings),
        }
        with atomic_output(meta, "w") as handle:
            json.dump(record, handle, indent=2)
            handle.write("\n")
        return obj, meta
