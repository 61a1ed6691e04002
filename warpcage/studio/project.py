"""The studio's project folder: every piece of state as the file the CLI reads, so reopening restores it.

Layout (all paths relative to the project folder; each file is what the matching ``warpcage`` flag takes)::

    project.json        studio settings: the scene (referenced read-only), up axis, pin box, sketch file name,
                        control, iterations, the last view
    camera.json         the sketch view (``deform --camera``)
    sketch.png|.json    the target silhouette (``deform --sketch``): a mask PNG or a polyline JSON
    selection.json      the part to deform (``deform --select``)
    cage.obj            the rest cage (``deform --cage``)
    deform/             the last deformation (``write_deformation_outputs``: deformed.ply, cage_deformed.obj, ...)
    keyframes.json      keys (``animate --keyframes``) naming keys/<frame>_camera.json and keys/<frame>_sketch.*
    anim/key_<f>.obj    the solved key cages of the animation
    export/             what Export wrote (deformed.ply/.spz/.usda, cage.obj, anim.usda, frames/)

Every file is written atomically and read back confined to the folder (:mod:`warpcage.confine`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from typing import Any, get_args

import numpy as np

from ..atomic_file import atomic_output
from ..cage import Cage
from ..cage_control import ControlMode
from ..camera import UP_AXES, Camera
from ..confine import check_confined
from ..errors import WarpcageError
from ..json_io import open_input_file, read_json
from ..selection import Selection

__all__ = ["PROJECT_FORMAT", "Project", "DEFAULT_SETTINGS", "key_name"]

#: ``format`` entry of ``project.json``.
PROJECT_FORMAT = "warpcage-studio"
#: Settings a new project starts with (``project.json`` keys besides format, version and scene).
DEFAULT_SETTINGS: dict[str, Any] = {
    "up": "y",
    "control": "dnjf",
    "iterations": 200,
    "faces": 300,
    "pin_box": None,
    "sketch": None,
    "fps": 24.0,
    "interpolation": "jacobian",
    "view": None,
}
_CONTROLS = get_args(ControlMode)


def key_name(frame: float) -> str:
    """The file stem of a keyframe's files, distinct for distinct frames: ``12`` for frame 12, ``12.5`` for 12.5,
    ``-3`` for −3 (integers in full, other frames as the shortest float text that reads back exactly)."""
    value = float(frame)
    return str(int(value)) if value.is_integer() else repr(value)


class Project:
    """A studio project folder (see the module docstring for its files).

    Args:
        folder: The project folder (created if missing).
        scene: The scene file; None takes the one ``project.json`` names. It is read, never written.

    Raises:
        WarpcageError: no scene given and none recorded, or an invalid ``project.json``.
    """

    def __init__(self, folder: str | os.PathLike, scene: str | os.PathLike | None = None):
        self.root = os.path.realpath(os.fspath(folder))
        self.settings: dict[str, Any] = dict(DEFAULT_SETTINGS)
        recorded = None
        if os.path.isfile(self.path("project.json")):
            data = read_json(self.path("project.json"), what="studio project file")
            if not isinstance(data, dict) or data.get("format") != PROJECT_FORMAT:
                raise WarpcageError(
                    f'not a studio project (expected "format": "{PROJECT_FORMAT}")', path=self.path("project.json")
                )
            recorded = data.get("scene")
            for key in DEFAULT_SETTINGS:
                if key in data:
                    self.settings[key] = data[key]
            self.check_settings(self.settings, path=self.path("project.json"))
        if scene is None and not isinstance(recorded, str):
            raise WarpcageError("give the scene: this project folder records none", path=self.root)
        self.scene_path = os.path.realpath(os.fspath(scene)) if scene is not None else str(recorded)
        if not os.path.isfile(self.scene_path):
            raise WarpcageError("the scene file does not exist", path=self.scene_path)
        os.makedirs(self.root, exist_ok=True)
        self.save_settings()

    # ------------------------------------------------------------------------------------------ paths
    def path(self, relative: str) -> str:
        """The absolute path of the project file ``relative`` (a name of the studio's own), confined: a link that
        leads out of the project folder is refused, so nothing is read or written outside it.

        Raises:
            ConfinementError: the path resolves outside the project folder.
        """
        joined = os.path.join(self.root, relative)
        if not os.path.isdir(self.root):  # a project not created yet holds no links
            return joined
        return check_confined(joined, self.root, what="project file")

    def inside(self, relative: str, *, what: str = "project file") -> str:
        """``relative`` resolved inside the project folder (symlinks followed).

        Raises:
            ConfinementError: the path is absolute or resolves outside the project folder.
            WarpcageError: an empty or invalid name.
        """
        if not relative or os.path.isabs(relative) or relative.startswith("~") or "\x00" in relative:
            raise WarpcageError(f"{what}: {relative!r} is not a path relative to the project folder")
        return check_confined(os.path.join(self.root, relative), self.root, what=what)

    # ------------------------------------------------------------------------------------------ settings
    @staticmethod
    def check_settings(settings: dict[str, Any], *, path: str | None = None) -> None:
        """Raise :class:`WarpcageError` for a setting of the wrong type or value (naming ``path``)."""
        for key in ("up", "control", "interpolation"):
            if not isinstance(settings[key], str):
                raise WarpcageError(f"{key} must be a string, got {settings[key]!r}", path=path)
        if settings["up"] not in UP_AXES:
            raise WarpcageError(f"up must be one of {', '.join(UP_AXES)}, got {settings['up']!r}", path=path)
        if settings["control"] not in _CONTROLS:
            raise WarpcageError(f"control must be one of {', '.join(_CONTROLS)}", path=path)
        for key, low, high in (("iterations", 1, 100_000), ("faces", 20, 100_000)):
            value = settings[key]
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise WarpcageError(f"{key} must be an integer in [{low}, {high}], got {value!r}", path=path)
        fps = settings["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and 0 < fps <= 1000):
            raise WarpcageError(f"fps must be a number in (0, 1000], got {fps!r}", path=path)
        if settings["interpolation"] not in ("jacobian", "linear"):
            raise WarpcageError("interpolation must be 'jacobian' or 'linear'", path=path)
        box = settings["pin_box"]
        if box is not None:
            if not (isinstance(box, list) and len(box) == 6 and all(_finite_number(v) for v in box)):
                raise WarpcageError("pin_box must be null or 6 finite numbers X0 Y0 Z0 X1 Y1 Z1", path=path)
            if any(box[i] > box[i + 3] for i in range(3)):
                raise WarpcageError("pin_box: the lower corner exceeds the upper corner", path=path)
        if settings["sketch"] not in (None, "sketch.png", "sketch.json"):
            raise WarpcageError("sketch must be null, 'sketch.png' or 'sketch.json'", path=path)
        view = settings["view"]
        if view is not None and not (isinstance(view, dict) and len(json.dumps(view)) < 4096):
            raise WarpcageError("view must be null or a small object", path=path)

    def update_settings(self, changes: dict[str, Any]) -> None:
        """Change settings (unknown keys and invalid values raise; nothing changes then) and save them."""
        unknown = sorted(set(changes) - set(DEFAULT_SETTINGS))
        if unknown:
            raise WarpcageError(f"unknown setting(s): {', '.join(unknown)}")
        merged = {**self.settings, **changes}
        self.check_settings(merged)
        self.settings = merged
        self.save_settings()

    def save_settings(self) -> None:
        """Write ``project.json`` atomically."""
        data = {"format": PROJECT_FORMAT, "version": 1, "scene": self.scene_path, **self.settings}
        with atomic_output(self.path("project.json"), "w") as handle:
            json.dump(data, handle, indent=2)
            handle.write("\n")

    # ------------------------------------------------------------------------------------------ state files
    def camera(self) -> Camera | None:
        """The sketch view (``camera.json``), or None."""
        if not os.path.isfile(self.path("camera.json")):
            return None
        return Camera.from_json(self.path("camera.json"), confine=self.root)

    def sketch_file(self) -> str | None:
        """The absolute path of the current sketch file, or None."""
        name = self.settings["sketch"]
        return self.path(name) if name and os.path.isfile(self.path(name)) else None

    def selection(self) -> Selection | None:
        """The selection (``selection.json``), or None."""
        if not os.path.isfile(self.path("selection.json")):
            return None
        return Selection.load(self.path("selection.json"), confine=self.root)

    def cage(self) -> Cage | None:
        """The rest cage (``cage.obj``), or None."""
        if not os.path.isfile(self.path("cage.obj")):
            return None
        return Cage.load(self.path("cage.obj"), confine=self.root)

    def pinned_vertices(self, cage: Cage) -> np.ndarray | None:
        """Indices of the cage vertices inside the pin box (as ``deform --pin-box``), or None without one."""
        box = self.settings["pin_box"]
        return None if box is None else cage.vertices_in_box(box)

    def keyframes(self) -> list[dict[str, Any]]:
        """The entries of ``keyframes.json`` (``frame``, ``camera``, ``sketch``), sorted by frame; [] when none."""
        if not os.path.isfile(self.path("keyframes.json")):
            return []
        data = read_json(self.path("keyframes.json"), what="keyframe file")
        keys = data.get("keys", []) if isinstance(data, dict) else []
        return sorted(
            (k for k in keys if isinstance(k, dict) and _finite_number(k.get("frame"))), key=lambda k: k["frame"]
        )

    def write_keyframes(self, keys: list[dict[str, Any]]) -> None:
        """Write ``keyframes.json`` (rest frame 0, the project's fps) with these entries; none removes it."""
        if not keys:
            if os.path.isfile(self.path("keyframes.json")):
                os.unlink(self.path("keyframes.json"))
            return
        data = {"fps": self.settings["fps"], "rest_frame": 0, "keys": sorted(keys, key=lambda k: k["frame"])}
        with atomic_output(self.path("keyframes.json"), "w") as handle:
            json.dump(data, handle, indent=2)
            handle.write("\n")

    def animation_inputs_digest(self) -> str:
        """SHA-256 (hex) of what the key solves depend on: the rest cage, the keyframe file and each key's camera
        and sketch files (their bytes), the scene's path, the selection and the solve settings."""
        digest = hashlib.sha256()
        settings = {k: self.settings[k] for k in ("control", "iterations", "pin_box", "up")}
        digest.update(json.dumps([self.scene_path, settings], sort_keys=True).encode())
        files = ["cage.obj", "keyframes.json", "selection.json"]
        key_files = (k.get(name) for k in self.keyframes() for name in ("camera", "sketch"))
        files += [f for f in key_files if isinstance(f, str)]
        for relative in files:
            path = self.path(relative)
            digest.update(relative.encode() + b"\0")
            if os.path.isfile(path):
                file_digest = hashlib.sha256()
                with open_input_file(path, what="project file") as handle:  # a regular file, read in chunks
                    for chunk in iter(lambda: handle.read(1 << 20), b""):
                        file_digest.update(chunk)
                digest.update(file_digest.digest())
        return digest.hexdigest()

    def write_key_cages(self, cage: Cage, solved: dict[float, np.ndarray], inputs_digest: str) -> None:
        """Write the solved key cages (``anim/key_<frame>.obj``) and the digest of the inputs they were solved
        from (``anim/inputs.sha256``, written last: :meth:`key_cages` trusts the cages only when it matches)."""
        for frame, vertices in solved.items():
            cage.with_vertices(vertices).save(self.path(f"anim/key_{key_name(frame)}.obj"))
        with atomic_output(self.path("anim/inputs.sha256"), "w") as handle:
            handle.write(inputs_digest + "\n")

    def key_cages(self, cage: Cage) -> dict[float, np.ndarray]:
        """The solved key cages (``anim/key_<frame>.obj``) of the current keys with this rest cage's shape, when
        they were solved from the project's current inputs (:meth:`animation_inputs_digest`); else none."""
        out: dict[float, np.ndarray] = {}
        stamp = self.path("anim/inputs.sha256")
        if not os.path.isfile(stamp) or os.path.getsize(stamp) > 100:
            return out
        with open(stamp, encoding="ascii", errors="replace") as handle:
            if handle.read().strip() != self.animation_inputs_digest():
                return out  # a key, the cage or a setting changed since: solve again
        for key in self.keyframes():
            file = self.path(os.path.join("anim", f"key_{key_name(key['frame'])}.obj"))
            if os.path.isfile(file):
                solved = Cage.load(file, confine=self.root)
                if solved.vertices.shape == cage.vertices.shape:
                    out[float(key["frame"])] = solved.vertices
        return out


def _finite_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
