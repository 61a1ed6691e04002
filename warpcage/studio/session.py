"""One studio session: the project, the scene on the device, renders, and the jobs' work.

Renders use warpcage's own rasterizer (:class:`~warpcage.rendering.Rasterizer`), the one the loss sees; each
pose (rest, the last deformation, an animation frame) is uploaded to the device once and rendered at the size
the page asks for (bounded by :data:`MAX_VIEW_SIDE` and :data:`MAX_VIEW_PIXELS`).
"""

from __future__ import annotations

import functools
import io
import os
import shutil
import threading
from typing import Any, Callable, Literal, TypeVar

import numpy as np

from ..animation import Animation, Keyframe, load_keyframes
from ..atomic_file import atomic_output, atomic_output_path, check_outputs
from ..cage import Cage
from ..cage_build import build_cage
from ..camera import UP_AXES, Camera
from ..errors import LimitError, OutputError, SketchError, WarpcageError
from ..formats import input_files
from ..limits import check_limit
from ..optimize import Deformer
from ..outputs import OPTIONAL_OUTPUT_FILES, OUTPUT_FILES, write_deformation_outputs
from ..rendering import Rasterizer, RenderedImage
from ..rig import CageRig
from ..scene_io import load_scene, save_scene
from ..selection import Selection, select_box, select_lasso
from ..sketch import load_sketch, mask_outline_loops, rasterize_loops
from ..splats import DeviceSplats, GaussianSplats
from .jobs import Job, JobRunner, optimize_with_progress
from .project import Project, key_name

__all__ = ["MAX_VIEW_SIDE", "MAX_VIEW_PIXELS", "MAX_SKETCH_SIDE", "Pose", "StudioSession", "encode_image"]

#: Largest width or height of a view render, pixels (a CPU render of one view stays well under a second).
MAX_VIEW_SIDE = 1024
#: Largest width × height of a view render, pixels.
MAX_VIEW_PIXELS = 1024 * 768
#: Largest width or height of the sketch view (and so of sketches and the optimisation's images), pixels.
MAX_SKETCH_SIDE = 1024
#: Which splats a render shows: the rest scene, the last deformation, or an animation frame.
Pose = Literal["rest", "deformed", "frame"]
#: Export formats: file written under ``export/``.
EXPORTS = {
    "ply": "deformed.ply",
    "spz": "deformed.spz",
    "usd": "deformed.usda",
    "cage": "cage_deformed.obj",
    "anim": "anim.usda",
}


_Method = TypeVar("_Method", bound=Callable[..., Any])


def _while_no_job(method: _Method) -> _Method:
    """Run a :class:`StudioSession` method under ``self.jobs.reserved()``: refused (JobBusyError) while a job runs,
    and no job starts until it returns — edits of a job's inputs and a job's set-up do not interleave."""

    @functools.wraps(method)
    def reserved(self: StudioSession, *args: Any, **kwargs: Any) -> Any:
        with self.jobs.reserved():
            return method(self, *args, **kwargs)

    return reserved  # type: ignore[return-value]


def encode_image(rgb: np.ndarray, fmt: str = "png", quality: int = 85) -> bytes:
    """An (H, W, 3) linear image in [0, 1] (clipped) as PNG or JPEG bytes, quantised as :func:`write_png` does."""
    from PIL import Image

    array = np.round(np.clip(np.nan_to_num(rgb), 0.0, 1.0) * 255.0).astype(np.uint8)
    buffer = io.BytesIO()
    if fmt == "jpeg":
        Image.fromarray(array).save(buffer, format="JPEG", quality=int(quality))
    else:
        Image.fromarray(array).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def check_view_size(width: object, height: object, *, side: int = MAX_VIEW_SIDE, pixels: int = MAX_VIEW_PIXELS) -> None:
    """Raise :class:`LimitError` (or :class:`WarpcageError` for a non-integer) unless 1 ≤ size ≤ the bounds."""
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise WarpcageError(f"{name} must be a positive integer, got {value!r}")
        if value > side:
            raise LimitError(f"{name} {value} is above the studio's limit of {side} pixels")
    if int(width) * int(height) > pixels:  # type: ignore[call-overload]
        raise LimitError(f"{width}x{height} is above the studio's limit of {pixels:,} pixels")


class StudioSession:
    """The project, its scene on the device and the work the page starts.

    Args:
        project: The project folder.
        device: Warp device for renders and jobs (None: Warp's default).
    """

    def __init__(self, project: Project, device: str | None = None):
        import warp as wp

        self.project = project
        self.device = wp.get_device(device)
        self.lock = threading.RLock()  # every Warp call of a render or a job step holds it
        self.jobs = JobRunner()
        # server mode: a USD scene's composition stays inside the scene's folder tree
        self.splats: GaussianSplats = load_scene(project.scene_path, confine=os.path.dirname(project.scene_path))
        self._poses: dict[Any, DeviceSplats] = {}
        self._rasterizers: dict[tuple[int, int], Rasterizer] = {}
        self._rig: tuple[Any, CageRig] | None = None
        self._deformed: GaussianSplats | None = None
        self.deformed_cage: Cage | None = None  # the latest deformation's cage (its own faces: a rebuilt rest
        # cage may have as many vertices)
        self.metrics: dict[str, Any] | None = None
        self._animation: Animation | None = None
        self._restore()

    @property
    def deformed(self) -> GaussianSplats | None:
        """The latest deformation of the whole scene, or None."""
        return self._deformed

    @deformed.setter
    def deformed(self, value: GaussianSplats | None) -> None:
        self._deformed = value
        self._poses.pop("deformed", None)  # its device copy is stale

    @property
    def animation(self) -> Animation | None:
        """The solved animation, or None."""
        return self._animation

    @animation.setter
    def animation(self, value: Animation | None) -> None:
        self._animation = value
        self._poses = {key: splats for key, splats in self._poses.items() if key in ("rest", "deformed")}

    # ------------------------------------------------------------------------------------------ state
    def _restore(self) -> None:
        """Load what a previous session left in the folder: the last deformation and solved key cages."""
        folder = self.project.path("deform")
        if os.path.isfile(os.path.join(folder, "deformed.ply")):
            deformed = load_scene(os.path.join(folder, "deformed.ply"), confine=self.project.root)
            # the results of another scene (a project reopened on a new SCENE) are not restored
            self.deformed = deformed if len(deformed) == len(self.splats) else None
        if self.deformed is not None:
            if os.path.isfile(os.path.join(folder, "cage_deformed.obj")):
                self.deformed_cage = Cage.load(os.path.join(folder, "cage_deformed.obj"), confine=self.project.root)
            if os.path.isfile(os.path.join(folder, "metrics.json")):
                from ..json_io import read_json

                metrics = read_json(os.path.join(folder, "metrics.json"), what="metrics file")
                self.metrics = metrics if isinstance(metrics, dict) else None
        cage = self.project.cage()
        if cage is not None and self.project.keyframes():
            solved = self.project.key_cages(cage)
            if solved and len(solved) == len(self.project.keyframes()):
                keys = self._keyframes()
                if sorted(solved) == sorted(key.frame for key in keys):
                    self.animation = Animation.from_solved_keys(self.rig(), keys, solved)

    def _keyframes(self) -> list[Keyframe]:
        """The project's keys as ``warpcage animate`` reads ``keyframes.json`` (cameras, sketches, names)."""
        return load_keyframes(self.project.path("keyframes.json"), confine=self.project.root)[0]

    def state(self) -> dict[str, Any]:
        """Everything the page shows, JSON-ready (see docs/STUDIO.md, ``GET /api/state``)."""
        project = self.project
        means = self.splats.means
        lo, hi = means.min(axis=0), means.max(axis=0)
        centre = 0.5 * (lo + hi)
        camera = project.camera()
        selection = project.selection()
        cage = project.cage()
        pinned = project.pinned_vertices(cage) if cage is not None else None
        job = self.jobs.current
        return {
            "scene": {
                "path": project.scene_path,
                "splats": len(self.splats),
                "bounds": [lo.tolist(), hi.tolist()],
                "center": centre.tolist(),
                "radius": float(np.linalg.norm(means - centre, axis=1).max()),
            },
            "project": project.root,
            "settings": project.settings,
            "up_vector": list(UP_AXES[project.settings["up"]]),
            "sketch_camera": None if camera is None else camera.to_dict(),
            "sketch": project.settings["sketch"] if project.sketch_file() else None,
            "selection": None if selection is None else {"count": selection.count, "file": "selection.json"},
            "cage": None
            if cage is None
            else {
                "file": "cage.obj",
                "vertices": len(cage.vertices),
                "faces": len(cage.faces),
                "pinned": None if pinned is None else len(pinned),
            },
            "deformed": None if self.deformed is None else {"metrics": self.metrics},
            "keyframes": project.keyframes(),
            "animation": None
            if self.animation is None
            else {"keys": sorted(self.animation.keys), "frame_range": list(self.animation.frame_range)},
            "job": None if job is None else job.snapshot(),
        }

    # ------------------------------------------------------------------------------------------ rendering
    def view_camera(self, view: Any, width: int, height: int) -> Camera:
        """The camera of an orbit view: ``{"azimuth", "elevation"`` (degrees), ``"distance"`` (world units),
        ``"target"`` ([x, y, z] world), ``"fov"`` (vertical, degrees)``}`` around the project's up axis."""
        if not isinstance(view, dict):
            raise WarpcageError("view must be an object with azimuth, elevation, distance, target, fov")
        try:
            azimuth = float(view.get("azimuth", 0.0))
            elevation = float(np.clip(float(view.get("elevation", 15.0)), -89.0, 89.0))
            distance = float(view["distance"])
            fov = float(view.get("fov", 45.0))
            target = np.asarray(view["target"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError):
            raise WarpcageError("view needs numbers azimuth, elevation, distance, fov and a 3-vector target") from None
        if not (np.all(np.isfinite(target)) and np.isfinite([azimuth, distance, fov]).all()):
            raise WarpcageError("view values must be finite")
        if not (distance > 0 and 1.0 <= fov <= 170.0):
            raise WarpcageError("view distance must be positive and fov in [1, 170] degrees")
        up = UP_AXES[self.project.settings["up"]]
        return Camera.orbit(
            1, target, distance, up, width, height, fov, elevation_degrees=elevation, start_azimuth_degrees=azimuth
        )[0]

    def _pose_splats(self, pose: Pose, frame: float | None) -> DeviceSplats:
        if pose == "rest":
            key: Any = "rest"
            host = self.splats
        elif pose == "deformed":
            if self.deformed is None:
                raise WarpcageError("there is no deformation yet: press Deform first")
            key, host = "deformed", self.deformed
        elif pose == "frame":
            if self.animation is None:
                raise WarpcageError("there is no solved animation yet: add keyframes and solve them")
            if frame is None or not np.isfinite(frame):
                raise WarpcageError("a frame render needs a finite frame number")
            key = ("frame", round(float(frame), 3))
            host = None
        else:
            raise WarpcageError(f"pose must be rest, deformed or frame, got {pose!r}")
        if key not in self._poses:
            if len(self._poses) > 8:
                self._poses = {k: v for k, v in self._poses.items() if k in ("rest", "deformed")}
            if host is None:
                assert self.animation is not None
                host = self.animation.splats_at(float(frame))  # type: ignore[arg-type]
            self._poses[key] = host.to_device(self.device)
        return self._poses[key]

    def render(self, camera: Camera, pose: Pose = "rest", frame: float | None = None) -> RenderedImage:
        """Render a pose from ``camera`` (its size bounded by :data:`MAX_VIEW_SIDE` / :data:`MAX_VIEW_PIXELS`)."""
        check_view_size(camera.width, camera.height)
        with self.lock:
            splats = self._pose_splats(pose, frame)
            size = (camera.width, camera.height)
            if size not in self._rasterizers:
                if len(self._rasterizers) > 6:
                    self._rasterizers.clear()
                self._rasterizers[size] = Rasterizer()
            out = self._rasterizers[size](
                splats.means, splats.covariances, splats.opacities, splats.sh, camera, sh_degree=splats.sh_degree
            )
            return out.numpy(depth=False)

    # ------------------------------------------------------------------------------------------ edits
    @_while_no_job
    def update_settings(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Change project settings (``Project.update_settings``: validated, written atomically); returns them."""
        self.project.update_settings(changes)
        return self.project.settings

    @_while_no_job
    def set_pin_box(self, box: Any) -> int | None:
        """Set (six numbers, world units) or clear (None) the pin box; returns how many cage vertices it pins
        (None without a cage or a box)."""
        self.project.update_settings({"pin_box": box})
        cage = self.project.cage()
        pinned = None if cage is None else self.project.pinned_vertices(cage)
        return None if pinned is None else len(pinned)

    @_while_no_job
    def set_sketch_camera(self, camera: Camera, view: Any = None) -> None:
        """Fix the sketch view: write ``camera.json`` (a sketch of another size is kept; deform resamples it when
        its aspect matches), and record the named ``view`` it came from in the settings when given."""
        check_view_size(camera.width, camera.height, side=MAX_SKETCH_SIDE, pixels=MAX_SKETCH_SIDE**2)
        camera.to_json(self.project.path("camera.json"))
        if view is not None:
            self.project.update_settings({"view": view})

    def _require_camera(self) -> Camera:
        camera = self.project.camera()
        if camera is None:
            raise WarpcageError("fix the sketch view first (no camera.json in the project)")
        return camera

    @_while_no_job
    def set_sketch(self, data: bytes, kind: Literal["png", "json"]) -> dict[str, Any]:
        """Store a sketch (mask PNG or polyline JSON bytes) after checking that ``warpcage deform`` reads it at
        the sketch view's size; returns its file name and covered fraction."""
        camera = self._require_camera()
        name = "sketch.png" if kind == "png" else "sketch.json"
        # staged beside the target with its extension, so it is read exactly as `deform` will read the file
        with atomic_output_path(self.project.path(name)) as staging:
            with open(staging, "wb") as handle:
                handle.write(data)
            coverage = load_sketch(staging, camera.width, camera.height, confine=self.project.root)
        other = self.project.path("sketch.json" if kind == "png" else "sketch.png")
        if os.path.isfile(other):
            os.unlink(other)
        self.project.update_settings({"sketch": name})
        return {"file": name, "coverage": float((coverage >= 0.5).mean())}

    def sketch_mask(self) -> np.ndarray:
        """The current sketch as coverage at the sketch view's size (as ``deform`` reads it)."""
        camera = self._require_camera()
        file = self.project.sketch_file()
        if file is None:
            raise SketchError("there is no sketch yet: draw one and save it")
        return load_sketch(file, camera.width, camera.height, confine=self.project.root)

    def outline(self, source: Literal["sketch", "silhouette"], tolerance: float = 1.0) -> dict[str, Any]:
        """The outline loops of the sketch or of the rest silhouette from the sketch view, as polyline JSON
        ``{"width", "height", "loops"}`` (pixel coordinates of the sketch view)."""
        camera = self._require_camera()
        mask = self.sketch_mask() if source == "sketch" else self.render(camera).alpha
        loops = mask_outline_loops(mask, 0.5, tolerance=float(tolerance))
        return {"width": camera.width, "height": camera.height, "loops": [loop.tolist() for loop in loops]}

    @_while_no_job
    def select(self, request: dict[str, Any]) -> int:
        """Set (``{"box": [6]}``, ``{"lasso": {"camera": {...}, "loops": [...]}, "front": bool}``) or clear
        (``{"clear": true}``) the selection; returns the selected count (0 when cleared)."""
        path = self.project.path("selection.json")
        if request.get("clear"):
            if os.path.isfile(path):
                os.unlink(path)
            self._rig = None
            return 0
        if "box" in request:
            try:
                box = np.asarray(request["box"], dtype=np.float64).reshape(6)
            except (TypeError, ValueError):
                raise WarpcageError("box must be 6 numbers X0 Y0 Z0 X1 Y1 Z1") from None
            selection = select_box(self.splats, box[:3], box[3:])
        elif "lasso" in request:
            lasso = request["lasso"]
            if not isinstance(lasso, dict):
                raise WarpcageError('lasso must be an object {"camera": {...}, "loops": [[[x, y], ...], ...]}')
            camera = Camera.from_dict(lasso.get("camera") or {})
            check_view_size(camera.width, camera.height)
            raw = lasso.get("loops")
            if not isinstance(raw, list) or not raw:
                raise WarpcageError('a lasso needs "loops": a list of [[x, y], ...] polygons')
            try:  # the request body is bounded, so are these arrays
                loops = [np.asarray(loop, dtype=np.float64).reshape(-1, 2) for loop in raw]
            except (TypeError, ValueError):
                raise WarpcageError("lasso loops must be lists of [x, y] pixel coordinates") from None
            check_limit(sum(len(loop) for loop in loops), "max_polyline_vertices", "lasso vertices")
            if any(len(loop) < 3 or not np.all(np.isfinite(loop)) for loop in loops):
                raise WarpcageError("each lasso loop needs at least 3 finite points")
            region = rasterize_loops(loops, camera.width, camera.height)
            with self.lock:
                selection = select_lasso(
                    self.splats, camera, region, front_only=bool(request.get("front")), device=self.device
                )
        else:
            raise WarpcageError('a selection request needs "box", "lasso" or "clear"')
        if not selection.count:
            raise WarpcageError("the selection is empty: nothing of the scene lies in it")
        selection.save(path)
        self._rig = None
        return selection.count

    # ------------------------------------------------------------------------------------------ rig
    def _outside(self, selection: Selection | None) -> str:
        return "static" if selection is not None else "auto"

    def rig(self) -> CageRig:
        """The rig of the project's cage and selection, bound once and kept while neither file changes."""
        cage_file = self.project.path("cage.obj")
        if not os.path.isfile(cage_file):
            raise WarpcageError("there is no cage yet: press Rebuild cage")
        stamp = tuple(
            os.stat(p).st_mtime_ns if os.path.isfile(p) else None
            for p in (cage_file, self.project.path("selection.json"))
        )
        if self._rig is None or self._rig[0] != stamp:
            cage = self.project.cage()
            selection = self.project.selection()
            if selection is not None:
                selection.check_scene(self.splats, path=self.project.path("selection.json"))
            with self.lock:
                rig = CageRig(self.splats, cage, outside=self._outside(selection), device=self.device)  # type: ignore[arg-type]
            self._rig = (stamp, rig)
        return self._rig[1]

    # ------------------------------------------------------------------------------------------ jobs
    def _inputs(self) -> list[str]:
        """The files the session reads (the scene and what it composes): no output may be one of them."""
        return input_files([self.project.scene_path], confine=os.path.dirname(self.project.scene_path))

    @_while_no_job
    def start_cage(self, faces: int | None = None) -> Job:
        """Start a job that builds the cage around the selection (or the scene) and writes ``cage.obj``."""
        if faces is not None:
            self.project.update_settings({"faces": faces})

        def work(job: Job) -> dict[str, Any]:
            selection = self.project.selection()
            around = self.splats if selection is None else self.splats.subset(selection.mask)
            job.stage = f"building a cage around {len(around):,} splats"
            cage = build_cage(around, target_faces=self.project.settings["faces"])
            job.check_cancel()
            cage.save(self.project.path("cage.obj"))
            self._rig = None
            return {"vertices": len(cage.vertices), "faces": len(cage.faces)}

        return self.jobs.start("cage", work)

    def _preview_camera(self, camera: Camera) -> Camera:
        scale = min(1.0, 256.0 / max(camera.width, camera.height))
        return camera.resized(max(1, round(camera.width * scale)), max(1, round(camera.height * scale)))

    def _preview(self, camera: Camera):
        preview_camera = self._preview_camera(camera)

        def render(deformer: Deformer) -> bytes:
            return encode_image(deformer.render(preview_camera).numpy(depth=False).rgb)

        return render

    @_while_no_job
    def start_deform(self, iterations: int | None = None, control: str | None = None) -> Job:
        """Start a deformation job of the project's scene, sketch, cage, selection and pins; it writes
        ``deform/`` (the files of ``warpcage deform``) when it finishes."""
        changes = {k: v for k, v in (("iterations", iterations), ("control", control)) if v is not None}
        if changes:
            self.project.update_settings(changes)
        camera = self._require_camera()
        target = self.sketch_mask()
        settings = dict(self.project.settings)
        deform_files = [*OUTPUT_FILES, *OPTIONAL_OUTPUT_FILES]
        check_outputs({n: self.project.path(f"deform/{n}") for n in deform_files}, self._inputs())

        def work(job: Job) -> dict[str, Any]:
            job.stage = "binding the cage"
            rig = self.rig()
            pinned = self.project.pinned_vertices(rig.cage)
            with self.lock:
                deformer = Deformer(rig, camera, target, control=settings["control"], pinned=pinned)
            result = optimize_with_progress(
                deformer, settings["iterations"], job, lock=self.lock, preview=self._preview(camera)
            )
            job.stage = "writing deform/"
            selection = self.project.selection()
            extra = {} if selection is None else {"splats_selected": selection.count}
            write_deformation_outputs(
                self.project.path("deform"), result, camera, target, up=settings["up"], extra_metrics=extra
            )
            job.preview = encode_image(result.after.rgb)
            job.preview_version += 1
            with self.lock:
                self.deformed, self.deformed_cage = result.splats, Cage(result.cage_vertices, result.faces)
                self.metrics = dict(result.metrics)
            return {
                "iou_before": result.metrics["iou_before"],
                "iou_after": result.metrics["iou_after"],
                "iterations": result.metrics["iterations"],
                "seconds": result.metrics["seconds"],
            }

        return self.jobs.start("deform", work)

    @_while_no_job
    def add_keyframe(self, frame: float) -> list[dict[str, Any]]:
        """Add (or replace) the key at ``frame`` from the current sketch view and sketch: copies them to
        ``keys/<frame>_camera.json`` and ``keys/<frame>_sketch.*`` and lists them in ``keyframes.json``."""
        from ..animation import _frame_number

        frame = _frame_number(frame, "keyframe frame")
        if frame == 0:
            raise WarpcageError("frame 0 is the rest frame; give a key another frame")
        camera = self._require_camera()
        sketch = self.project.sketch_file()
        if sketch is None:
            raise SketchError("there is no sketch yet: draw one and save it")
        name = key_name(frame)
        extension = os.path.splitext(sketch)[1]
        camera_rel = f"keys/{name}_camera.json"
        sketch_rel = f"keys/{name}_sketch{extension}"
        os.makedirs(self.project.path("keys"), exist_ok=True)
        camera.to_json(self.project.path(camera_rel))
        with open(sketch, "rb") as source, atomic_output(self.project.path(sketch_rel)) as copy:
            shutil.copyfileobj(source, copy)
        keys = [k for k in self.project.keyframes() if float(k["frame"]) != frame]
        keys.append({"frame": int(frame) if frame == int(frame) else frame, "camera": camera_rel, "sketch": sketch_rel})
        self.project.write_keyframes(keys)
        self.animation = None
        return self.project.keyframes()

    @_while_no_job
    def remove_keyframe(self, frame: float) -> list[dict[str, Any]]:
        """Remove the key at ``frame`` from ``keyframes.json`` (its files stay)."""
        keys = [k for k in self.project.keyframes() if float(k["frame"]) != float(frame)]
        self.project.write_keyframes(keys)
        self.animation = None
        return self.project.keyframes()

    @_while_no_job
    def start_animate(self, iterations: int | None = None) -> Job:
        """Start a job that solves every key (warm-started from the previous key, as ``warpcage animate``) and
        writes the key cages to ``anim/``; the animation can then be scrubbed and exported."""
        if iterations is not None:
            self.project.update_settings({"iterations": iterations})
        if not self.project.keyframes():
            raise WarpcageError("add a keyframe first")
        keys = self._keyframes()
        settings = dict(self.project.settings)
        inputs_digest = self.project.animation_inputs_digest()  # of what the keys are solved from, now

        def work(job: Job) -> dict[str, Any]:
            rig = self.rig()
            pinned = self.project.pinned_vertices(rig.cage)
            solved: dict[float, np.ndarray] = {}
            previous = None
            ious = {}
            for key in keys:
                job.stage = f"key {key.frame:g}: binding"
                with self.lock:
                    deformer = Deformer(rig, key.camera, key.target, control=settings["control"], pinned=pinned)
                    if previous is not None:
                        deformer.start_from(previous)
                result = optimize_with_progress(
                    deformer,
                    settings["iterations"],
                    job,
                    lock=self.lock,
                    preview=self._preview(key.camera),
                    label=f"key {key.frame:g}: ",
                )
                solved[key.frame] = previous = result.cage_vertices
                ious[f"{key.frame:g}"] = result.metrics["iou_after"]
            self.project.write_key_cages(rig.cage, solved, inputs_digest)
            with self.lock:
                self.animation = Animation.from_solved_keys(rig, keys, solved)
            return {"keys": sorted(solved), "iou_after": ious}

        return self.jobs.start("animate", work)

    # ------------------------------------------------------------------------------------------ export
    def export(self, formats: list[str]) -> list[str]:
        """Write the chosen exports under ``export/`` (see :data:`EXPORTS`); returns the files written,
        relative to the project folder. ``anim`` also writes ``export/frames/`` (one PLY per frame)."""
        unknown = [f for f in formats if f not in EXPORTS]
        if unknown or not formats:
            raise WarpcageError(f"formats must be some of {', '.join(EXPORTS)}, got {formats!r}")
        wants_deformed = [f for f in formats if f != "anim"]
        if wants_deformed and self.deformed is None:
            raise WarpcageError("there is no deformation to export yet: press Deform first")
        if "anim" in formats and self.animation is None:
            raise WarpcageError("there is no solved animation to export yet")
        outputs = {EXPORTS[f]: self.project.path(f"export/{EXPORTS[f]}") for f in formats}
        check_outputs(outputs, self._inputs())
        up = self.project.settings["up"]
        written = []
        with self.lock:
            for fmt in formats:
                path = outputs[EXPORTS[fmt]]
                if fmt in ("ply", "spz"):
                    save_scene(self.deformed, path)  # type: ignore[arg-type]
                elif fmt == "usd":
                    save_scene(self.deformed, path, up=up)  # type: ignore[arg-type]
                elif fmt == "cage":
                    if self.deformed_cage is None:
                        raise OutputError("the deformed cage is missing (deform/cage_deformed.obj)", path=path)
                    self.deformed_cage.save(path)
                else:
                    assert self.animation is not None
                    self.animation.export_usd(
                        path,
                        fps=self.project.settings["fps"],
                        interpolation=self.project.settings["interpolation"],
                        ply_sequence=self.project.path("export/frames"),
                        up_axis=up,
                    )
                    written.append("export/frames/")
                written.append(f"export/{EXPORTS[fmt]}")
        return written
