"""Shots × keys: a JOBS.json of shots, every key solved as a task on an executor, then each shot merged.

A jobs file (paths relative to it; ``docs/FARM.md`` has the whole schema)::

    {"keys_dir": "keys",
     "options": {"iterations": 300},
     "shots": [{"name": "sh010", "scene": "fox.ply", "cage": "fox_cage.obj", "keyframes": "sh010_keys.json",
                "out": "sh010.usda", "ply_sequence": "sh010_frames", "options": {"pin_box": [-1, -1, -1, 1, 0, 1]}}]}

Each shot's ``keyframes`` file is the one ``warpcage animate --keyframes`` reads (fps, rest frame, and each key's
camera and sketch). :func:`run_batch` solves every key of every shot from its shot's rest cage
(:mod:`warpcage.solve`) on one executor (:mod:`warpcage.executors`) with one progress display across all of
them, keeping each finished key in ``keys_dir`` (a rerun solves only what is missing), then writes each shot's
time-sampled USD stage and PLY sequence exactly as ``animate`` does: :func:`merge_shot` hands the key cages to
:class:`~warpcage.animation.Animation` and its :meth:`~warpcage.animation.Animation.export_usd`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from typing import Any, Callable, Iterator, Mapping, Sequence, get_args

import numpy as np

from .animation import Animation, Interpolation, Keyframe, load_keyframes
from .atomic_file import check_outputs, check_writable_folder, recover_output_folder
from .cage import Cage
from .camera import UP_AXES
from .confine import check_confined, resolve_relative_entry
from .errors import OutputError, WarpcageError, WarpcageWarning
from .executors import Executor, LocalExecutor, TaskOutcome
from .formats import input_files
from .json_io import read_json, short_value
from .limits import check_limit
from .rig import CageRig
from .solve import KeyResult, KeySolve, KeyStore, SceneInputs, SolveOptions, bind_rig, share_rig

__all__ = [
    "Shot",
    "Jobs",
    "PreparedShot",
    "read_jobs",
    "prepare_shot",
    "pinned_in_box",
    "key_specs",
    "solve_keys",
    "solve_keyframes",
    "merge_shot",
    "run_batch",
    "solve_task",
    "task_commands",
]

#: Keys of a shot's (or the file's) ``options``: :class:`~warpcage.solve.SolveOptions` fields and ``pin_box``.
OPTION_NAMES = (
    "control",
    "iterations",
    "patience",
    "lr",
    "kind",
    "outside",
    "coordinates",
    "memory_budget_bytes",
    "proxy",
    "max_anisotropy",
    "pin_box",
)
_SHOT_FIELDS = ("name", "scene", "cage", "keyframes", "out", "ply_sequence", "interp", "up", "options")
_MAX_NAME = 200


@dataclasses.dataclass(frozen=True)
class Shot:
    """One shot of a jobs file, as read (nothing loaded yet); paths resolved.

    Attributes:
        name: Unique shot name (letters, digits, ``_ . -``).
        scene: Scene file. cage: Rest cage file. keyframes: Keyframe JSON (``animate --keyframes`` format).
        out: USD stage to write. ply_sequence: Folder for one PLY per frame, or None.
        interp: ``"jacobian"`` or ``"linear"`` in-betweens. up: The scene's up axis in the stage.
        options: The solve options (without pins). pin_box: World-axis box (x0, y0, z0, x1, y1, z1) whose cage
            vertices are held at rest, or None.
    """

    name: str
    scene: str
    cage: str
    keyframes: str
    out: str
    ply_sequence: str | None
    interp: str
    up: str
    options: SolveOptions
    pin_box: tuple[float, ...] | None


@dataclasses.dataclass(frozen=True)
class Jobs:
    """A jobs file as read: where it is, where keys are kept, its shots, and the confinement it was read under."""

    path: str
    keys_dir: str
    shots: tuple[Shot, ...]
    confine: str | None


def _options(data: Any, where: str, path: str, base: dict | None = None) -> tuple[dict, tuple[float, ...] | None]:
    """Validate an ``options`` object; returns the merged SolveOptions fields and the pin box."""
    merged = dict(base or {})
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise WarpcageError(f"{where} must be an object, got {short_value(data)}", path=path)
    unknown = sorted(set(data) - set(OPTION_NAMES))
    if unknown:
        raise WarpcageError(f"{where}: unknown option {unknown[0]!r} (known: {', '.join(OPTION_NAMES)})", path=path)
    merged.update(data)
    box = merged.pop("pin_box", None)
    if box is not None:
        if (
            not isinstance(box, list)
            or len(box) != 6
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in box)
        ):
            raise WarpcageError(
                f"{where}.pin_box must be 6 finite numbers x0 y0 z0 x1 y1 z1, got {short_value(box)}", path=path
            )
        if any(box[i] > box[i + 3] for i in range(3)):
            raise WarpcageError(f"{where}.pin_box: the lower corner exceeds the upper corner", path=path)
        box = tuple(float(v) for v in box)
    try:
        SolveOptions(**merged)
    except WarpcageError as exc:
        raise type(exc)(f"{where}: {exc.reason}", path=path) from None
    if box is not None:
        merged["pin_box"] = list(box)
    return merged, box


def _entry(shot: dict, key: str, where: str, path: str, confine: str | None, *, required: bool = True) -> str | None:
    value = shot.get(key)
    if value is None and not required:
        return None
    if not isinstance(value, str) or not value or "\x00" in value:
        raise WarpcageError(f"{where}.{key} must be a non-empty file name, got {short_value(value)}", path=path)
    return resolve_relative_entry(value, path, confine, what=f"{where}.{key}")


def read_jobs(path: str | os.PathLike, *, confine: str | os.PathLike | None = None) -> Jobs:
    """Read and check a jobs file (only the file itself: scenes, cages and keyframes load later).

    Paths inside resolve relative to the file's folder; under ``confine`` they (outputs included) may not be
    absolute nor leave that folder. At most ``LIMITS.max_keyframes`` shots; the file is read within
    ``LIMITS.max_text_bytes`` and ``max_nesting_depth``.

    Args:
        path: The jobs JSON file.
        confine: A folder every file read or written must lie in, or None.

    Returns:
        The :class:`Jobs`.

    Raises:
        WarpcageError: not valid JSON, a missing or wrongly typed field, an unknown field or option, two shots
            of one name; the message names the file and the entry (``shots[1].scene``).
        ConfinementError: a path outside ``confine``.
        LimitError: too many shots, or an option beyond its limit.
    """
    path = os.fspath(path)
    check_confined(path, confine, what="jobs file")
    confine = None if confine is None else os.fspath(confine)
    data = read_json(path, what="jobs file")
    if not isinstance(data, dict):
        raise WarpcageError(f'a jobs file must be an object with a "shots" list, got {short_value(data)}', path=path)
    unknown = sorted(set(data) - {"shots", "keys_dir", "options"})
    if unknown:
        raise WarpcageError(f"unknown field {unknown[0]!r} (want shots, keys_dir, options)", path=path)
    entries = data.get("shots")
    if not isinstance(entries, list) or not entries:
        raise WarpcageError(f'a jobs file needs a non-empty "shots" list, got {short_value(entries)}', path=path)
    check_limit(len(entries), "max_keyframes", "shots", path=path)
    defaults, _ = _options(data.get("options"), "options", path)
    keys_dir_entry = data.get("keys_dir", os.path.splitext(os.path.basename(path))[0] + "_keys")
    keys_dir = _entry({"keys_dir": keys_dir_entry}, "keys_dir", "keys_dir", path, confine)
    assert keys_dir is not None
    shots: list[Shot] = []
    names: dict[str, int] = {}
    for index, entry in enumerate(entries):
        where = f"shots[{index}]"
        if not isinstance(entry, dict):
            raise WarpcageError(f"{where} must be an object, got {short_value(entry)}", path=path)
        unknown = sorted(set(entry) - set(_SHOT_FIELDS))
        if unknown:
            raise WarpcageError(f"{where}: unknown field {unknown[0]!r} (known: {', '.join(_SHOT_FIELDS)})", path=path)
        missing = [k for k in ("name", "scene", "cage", "keyframes", "out") if k not in entry]
        if missing:
            raise WarpcageError(
                f"{where} needs name, scene, cage, keyframes and out (missing {', '.join(missing)})", path=path
            )
        name = entry["name"]
        if (
            not isinstance(name, str)
            or not name
            or len(name) > _MAX_NAME
            or not all(c.isascii() and (c.isalnum() or c in "_.-") for c in name)
        ):
            raise WarpcageError(
                f"{where}.name must be letters, digits, '_', '.' or '-', got {short_value(name)}", path=path
            )
        if name in names:
            raise WarpcageError(f"{where}.name {name!r} repeats shots[{names[name]}].name", path=path)
        names[name] = index
        interp = entry.get("interp", "jacobian")
        if not isinstance(interp, str) or interp not in get_args(Interpolation):
            choices = " or ".join(repr(c) for c in get_args(Interpolation))
            raise WarpcageError(f"{where}.interp must be {choices}, got {short_value(interp)}", path=path)
        up = entry.get("up", "y")
        if not isinstance(up, str) or up not in UP_AXES:
            raise WarpcageError(f"{where}.up must be one of {', '.join(UP_AXES)}, got {short_value(up)}", path=path)
        fields, box = _options(entry.get("options"), f"{where}.options", path, defaults)
        fields.pop("pin_box", None)
        files = {k: _entry(entry, k, where, path, confine) for k in ("scene", "cage", "keyframes", "out")}
        shots.append(
            Shot(
                name=name,
                scene=str(files["scene"]),
                cage=str(files["cage"]),
                keyframes=str(files["keyframes"]),
                out=str(files["out"]),
                ply_sequence=_entry(entry, "ply_sequence", where, path, confine, required=False),
                interp=interp,
                up=up,
                options=SolveOptions(**fields),
                pin_box=box,
            )
        )
    return Jobs(path, keys_dir, tuple(shots), confine)


# ---------------------------------------------------------------------------------------------- loading
@dataclasses.dataclass
class PreparedShot:
    """A shot loaded: its scene and cage (with their digest), keyframes and settings, options and key specs."""

    shot: Shot
    scene: SceneInputs
    keys: list[Keyframe]
    settings: dict
    options: SolveOptions
    specs: list[KeySolve]


def pinned_in_box(cage: Cage, box: Sequence[float] | None) -> tuple[int, ...] | None:
    """Indices of the cage vertices inside a world-axis box (x0, y0, z0, x1, y1, z1), or None without a box."""
    if box is None:
        return None
    return tuple(int(i) for i in cage.vertices_in_box(box))


def key_specs(
    scene: SceneInputs, keys: Sequence[Keyframe], options: SolveOptions, *, device: str, shot: str = ""
) -> list[KeySolve]:
    """One :class:`~warpcage.solve.KeySolve` per keyframe (sorted by frame)."""
    return [
        KeySolve(key.name, key.frame, key.camera, key.target, scene.digest, options, device=device, shot=shot)
        for key in sorted(keys, key=lambda k: k.frame)
    ]


def prepare_shot(shot: Shot, *, device: str = "cpu", confine: str | None = None) -> PreparedShot:
    """Load a shot's scene, cage and keyframes and make its key specs.

    Args:
        shot: The shot.
        device: Warp device alias of the solves (``"cpu"``, ``"cuda:0"``).
        confine: The confinement of every read.
    """
    from .scene_io import load_scene

    keys, settings = load_keyframes(shot.keyframes, confine=confine)
    splats = load_scene(shot.scene, confine=confine)
    cage = Cage.load(shot.cage, confine=confine)
    scene = SceneInputs.of(splats, cage)
    options = dataclasses.replace(shot.options, pinned=pinned_in_box(cage, shot.pin_box))
    return PreparedShot(
        shot, scene, keys, settings, options, key_specs(scene, keys, options, device=device, shot=shot.name)
    )


# ---------------------------------------------------------------------------------------------- solving
class _Display:
    """One progress display over all tasks: a rich bar on a terminal when rich is installed, else lines."""

    def __init__(self, total: int, enabled: bool, say: Callable[[str], None]):
        self.say, self.bar, self.task = say, None, None
        self.enabled, self.total, self.done = enabled, total, 0
        if enabled and sys.stdout.isatty():
            try:
                from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
            except ImportError:
                return
            self.bar = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()
            )
            self.task = self.bar.add_task("keys", total=total)
            self.bar.start()

    def advance(self, line: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        if self.bar is not None and self.task is not None:
            self.bar.console.print(line, markup=False, highlight=False)
            self.bar.update(self.task, advance=1)
        else:
            self.say(f"[{self.done}/{self.total}] {line}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _summary(result: KeyResult) -> str:
    before, after = result.metrics.get("iou_before"), result.metrics.get("iou_after")
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (before, after)):
        return f"IoU {before:.4f} -> {after:.4f}"
    return "solved"


def solve_keys(
    executor: Executor,
    specs: Sequence[KeySolve],
    scenes: Mapping[str, SceneInputs],
    store: KeyStore,
    *,
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> tuple[dict[str, KeyResult], list[TaskOutcome]]:
    """Solve every spec not already in ``store`` on ``executor``, keeping each result in ``store`` as it comes.

    Keys already solved are read back (``cached``); specs of one digest are solved once. One progress display
    covers all of them. Warnings of a solve are re-emitted here as :class:`~warpcage.errors.WarpcageWarning`
    naming the key.

    Returns:
        Digest → result of every key solved (now or before), and the outcomes of the keys that failed.
    """
    results: dict[str, KeyResult] = {}
    missing: dict[str, KeySolve] = {}
    for spec in specs:
        if spec.digest in results or spec.digest in missing:
            continue
        found = store.load(spec, scenes[spec.scene])
        if found is not None:
            results[spec.digest] = found
        else:
            missing[spec.digest] = spec
    display = _Display(len(results) + len(missing), progress, say)
    failures: list[TaskOutcome] = []
    first: dict[str, KeySolve] = {}
    for spec in specs:
        first.setdefault(spec.digest, spec)
    try:
        for digest, found in results.items():
            display.advance(f"key {first[digest].label}: already solved ({_summary(found)})")
        for outcome in executor.run(list(missing.values()), scenes):
            spec = outcome.spec
            if outcome.result is None:
                failures.append(outcome)
                display.advance(f"key {spec.label}: FAILED after {outcome.attempts} attempt(s): {outcome.error}")
                continue
            store.save(spec, scenes[spec.scene], outcome.result)
            results[spec.digest] = outcome.result
            for message in outcome.result.warnings:
                warnings.warn(WarpcageWarning(f"key {spec.label}: {message}"), stacklevel=2)
            retried = f" ({outcome.attempts} attempts)" if outcome.attempts > 1 else ""
            display.advance(f"key {spec.label}: {_summary(outcome.result)}{retried}")
    finally:
        display.close()
    return results, failures


def _failure_error(failures: Sequence[TaskOutcome], total: int, store: KeyStore) -> WarpcageError:
    names = ", ".join(f.spec.label for f in failures[:20]) + (", ..." if len(failures) > 20 else "")
    return WarpcageError(
        f"{len(failures)} of {total} key(s) failed: {names} (the solved keys are kept in {store.folder}; a rerun "
        f"solves only the missing ones); first error: {failures[0].error}"
    )


def merge_shot(
    rig: CageRig,
    keys: Sequence[Keyframe],
    key_cages: Mapping[float, np.ndarray],
    *,
    rest_frame: float | None,
    out: str | os.PathLike,
    fps: float,
    interpolation: str = "jacobian",
    ply_sequence: str | os.PathLike | None = None,
    up_axis: str = "y",
) -> Animation:
    """The animation of solved key cages, written as ``animate`` writes it (one time-sampled USD stage, and a
    PLY per frame with ``ply_sequence``) by :meth:`Animation.export_usd <warpcage.animation.Animation.export_usd>`.

    Args:
        rig: The shot's splats bound to its rest cage.
        keys: The keyframes (their cameras and names go into the stage).
        key_cages: Frame → solved cage vertices (V, 3) world units, for every key.
        rest_frame: A frame held at the rest pose, or None.
        out: The stage. fps: Time codes per second. interpolation: ``"jacobian"`` or ``"linear"``.
        ply_sequence: Folder of per-frame PLYs, or None. up_axis: The scene's up axis.

    Returns:
        The :class:`~warpcage.animation.Animation` (its keys in the order ``Animation.from_keyframes`` adds them).
    """
    animation = Animation.from_solved_keys(rig, keys, key_cages, rest_frame=rest_frame)
    animation.export_usd(out, fps=fps, interpolation=interpolation, ply_sequence=ply_sequence, up_axis=up_axis)  # type: ignore[arg-type]
    return animation


def solve_keyframes(
    rig: CageRig,
    keys: Sequence[Keyframe],
    options: SolveOptions,
    executor: Executor,
    store: KeyStore,
    *,
    rest_frame: float | None = 0.0,
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> Animation:
    """``Animation.from_keyframes`` (without warm start) on an executor: each key a resumable task.

    Args:
        rig: The splats bound to the rest cage; its binding must be ``options``' (it serves the local
            executor's solves and every frame).
        keys: The keyframes.
        options: The solve options.
        executor: Where the keys are solved.
        store: Where finished keys are kept (and found on a rerun).
        rest_frame: A frame held at the rest pose, or None.
        progress: Show progress.
        say: Where progress lines go.

    Raises:
        WarpcageError: some keys failed after their retries (named; the others are kept in ``store``).
    """
    scene = SceneInputs.of(rig.splats, rig.cage)
    share_rig(scene, options, rig)
    specs = key_specs(scene, keys, options, device=rig.device.alias)
    results, failures = solve_keys(executor, specs, {scene.digest: scene}, store, progress=progress, say=say)
    if failures:
        raise _failure_error(failures, len(specs), store)
    solved = {
        key.frame: results[spec.digest].cage_vertices for key, spec in zip(sorted(keys, key=lambda k: k.frame), specs)
    }
    return Animation.from_solved_keys(rig, keys, solved, rest_frame=rest_frame)


# ---------------------------------------------------------------------------------------------- batch
def _check_batch_outputs(jobs: Jobs) -> None:
    """No output is an input or another output; every output folder can be written (before any work)."""
    outputs: dict[str, str | None] = {}
    inputs: list[str] = [jobs.path]
    folders: dict[str, str] = {os.path.realpath(jobs.keys_dir): "keys_dir"}
    for index, shot in enumerate(jobs.shots):
        outputs[f"shots[{index}].out"] = shot.out
        inputs += input_files([shot.scene, shot.cage, shot.keyframes], confine=jobs.confine)  # USD layers too
        if shot.ply_sequence is not None:
            where = f"shots[{index}].ply_sequence"
            other = folders.setdefault(os.path.realpath(shot.ply_sequence), where)
            if other != where:
                raise OutputError(f"{where} is the folder of {other} too", path=shot.ply_sequence)
            if os.path.exists(shot.ply_sequence) and not os.path.isdir(shot.ply_sequence):
                raise OutputError("is a file, not a folder (ply_sequence names a folder)", path=shot.ply_sequence)
            check_writable_folder(shot.ply_sequence)
    if os.path.exists(jobs.keys_dir) and not os.path.isdir(jobs.keys_dir):
        raise OutputError("is a file, not a folder (keys_dir names a folder)", path=jobs.keys_dir)
    check_writable_folder(jobs.keys_dir)
    check_outputs(outputs, inputs)


def _each_prepared(jobs: Jobs, device: str) -> Iterator[PreparedShot]:
    total = 0
    for shot in jobs.shots:
        prepared = prepare_shot(shot, device=device, confine=jobs.confine)
        total += len(prepared.specs)
        check_limit(total, "max_keyframes", "keys of all shots", path=jobs.path)
        yield prepared


def run_batch(
    jobs: Jobs,
    executor: Executor | None = None,
    *,
    device: str | None = None,
    merge: bool = True,
    solve: bool = True,
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> dict[str, np.ndarray]:
    """Solve every key of every shot on ``executor``, then merge each shot (its stage and PLY sequence).

    Outputs are checked before any work. Keys already in ``jobs.keys_dir`` are not solved again. When some keys
    fail, the shots whose keys all succeeded are still merged, then the error names the failed keys.

    Args:
        jobs: The jobs (:func:`read_jobs`).
        executor: Where keys are solved (default: :class:`~warpcage.executors.LocalExecutor`).
        device: Warp device of the solves and the merge (None: Warp's default).
        merge: Write each shot's stage (and PLY sequence) after the solves.
        solve: Solve missing keys (False: the merge only, an error when a key is missing — the dependent
            job of a render farm).
        progress: Show progress.
        say: Where progress lines go.

    Returns:
        Shot name → the time codes written (shots merged).

    Raises:
        WarpcageError: bad inputs, missing keys with ``solve=False``, or keys that failed after their retries.
    """
    import warp as wp

    alias = wp.get_device(device).alias
    if merge:
        _check_batch_outputs(jobs)
        for folder in sorted({os.path.dirname(os.path.abspath(s.out)) for s in jobs.shots} | {jobs.keys_dir}):
            for line in recover_output_folder(folder):
                say(line)
    prepared = list(_each_prepared(jobs, alias))
    store = KeyStore(jobs.keys_dir)
    specs = [spec for shot in prepared for spec in shot.specs]
    scenes = {shot.scene.digest: shot.scene for shot in prepared}
    say(f"{len(prepared)} shot(s), {len(specs)} key(s); finished keys kept in {store.folder}")
    if solve:
        results, failures = solve_keys(executor or LocalExecutor(), specs, scenes, store, progress=progress, say=say)
    else:
        results = {s.digest: r for s in specs if (r := store.load(s, scenes[s.scene])) is not None}
        missing = [s.label for s in specs if s.digest not in results]
        if missing:
            raise WarpcageError(
                f"{len(missing)} key(s) not solved yet: {', '.join(missing[:10])}"
                + (", ..." if len(missing) > 10 else "")
                + " (run warpcage solve-key for each, or warpcage batch without --merge-only)",
                path=jobs.path,
            )
        failures = []
    written: dict[str, np.ndarray] = {}
    if merge:
        for shot in prepared:
            if any(spec.digest not in results for spec in shot.specs):
                continue
            rig = bind_rig(shot.scene, shot.options, alias)
            cages = {spec.frame: results[spec.digest].cage_vertices for spec in shot.specs}
            rest = shot.settings["rest_frame"]
            animation = merge_shot(
                rig,
                shot.keys,
                cages,
                rest_frame=rest,
                out=shot.shot.out,
                fps=shot.settings["fps"],
                interpolation=shot.shot.interp,
                ply_sequence=shot.shot.ply_sequence,
                up_axis=shot.shot.up,
            )
            codes = animation.frames()
            written[shot.shot.name] = codes
            say(
                f"shot {shot.shot.name}: wrote {len(codes)} frames ({codes[0]:g}..{codes[-1]:g}) to {shot.shot.out}"
                + (f" and PLY frames to {shot.shot.ply_sequence}" if shot.shot.ply_sequence else "")
            )
    if failures:
        raise _failure_error(failures, len(specs), store)
    return written


def solve_task(
    jobs: Jobs, shot_name: str, key_name: str, *, device: str | None = None, say: Callable[[str], None] = print
) -> tuple[str, bool]:
    """Solve one key of a jobs file in this process (``warpcage solve-key``: what a render farm runs per task).

    Args:
        jobs: The jobs.
        shot_name: The shot's name.
        key_name: The key's name (as in its keyframes file; default names are ``key0``, ``key1``, ... in file
            order).
        device: Warp device (None: Warp's default).
        say: Where the result line goes.

    Returns:
        The key's cage OBJ path and whether it was solved now (False: it was already done).

    Raises:
        WarpcageError: no such shot or key, or the solve failed.
    """
    import warp as wp

    shots = {shot.name: shot for shot in jobs.shots}
    if shot_name not in shots:
        raise WarpcageError(f"no shot {shot_name!r} (shots: {', '.join(list(shots)[:20])})", path=jobs.path)
    check_writable_folder(jobs.keys_dir)
    prepared = prepare_shot(shots[shot_name], device=wp.get_device(device).alias, confine=jobs.confine)
    matches = [spec for spec in prepared.specs if spec.name == key_name]
    if len(matches) != 1:
        names = ", ".join(spec.name for spec in prepared.specs[:20])
        how = "no key" if not matches else f"{len(matches)} keys"
        raise WarpcageError(f"shot {shot_name}: {how} named {key_name!r} (keys: {names})", path=prepared.shot.keyframes)
    spec = matches[0]
    store = KeyStore(jobs.keys_dir)
    obj, _ = store.paths(spec.digest)
    found = store.load(spec, prepared.scene)
    if found is not None:
        say(f"key {spec.label}: already solved ({_summary(found)}): {obj}")
        return obj, False
    results, failures = solve_keys(
        LocalExecutor(retries=0), [spec], {prepared.scene.digest: prepared.scene}, store, progress=False, say=say
    )
    if failures:
        raise WarpcageError(str(failures[0].error))
    say(f"key {spec.label}: {_summary(results[spec.digest])}: {obj}")
    return obj, True


def task_commands(jobs: Jobs, *, extra: Sequence[str] = ()) -> list[list[str]]:
    """The per-key ``warpcage solve-key`` command lines of a jobs file (for a render farm's submission script),
    and last the dependent merge, ``warpcage batch JOBS --merge-only``, with the jobs file as an absolute path.
    Reads every keyframes file (not the scenes)."""
    jobs_file = os.path.abspath(jobs.path)  # a farm task runs in another folder
    commands = []
    for shot in jobs.shots:
        keys, _ = load_keyframes(shot.keyframes, confine=jobs.confine)
        for key in sorted(keys, key=lambda k: k.frame):
            commands.append(["warpcage", "solve-key", jobs_file, "--shot", shot.name, "--key", key.name, *extra])
    commands.append(["warpcage", "batch", jobs_file, "--merge-only", *extra])
    return commands
