"""The embedded defaults: the paper's scenario on a real capture (the CC0 fox statue), and pyvista's ant.

``scene="fox"`` (the default): the fox statue on its stone pedestal, shipped as package data. The statue above
its plinth is selected, the cage is built around it, the rest of the scene is bound ``outside="static"`` (it
stays bit for bit), the cage vertices where the statue meets the plinth are pinned, and the statue is leaned
to a target silhouette at 256². Outputs: everything ``warpcage deform`` writes, colour renders before and
after from a second view, and a turntable GIF of before | after.

``scene="ant"``: pyvista's bundled ant → splats → cage → a sketch of a bent head → deformation.

Both targets are made from a known, plausible edit of the cage rendered from the sketch view, so the demos
need no drawing and their results can be checked: the optimised silhouette should match the target.
"""

from __future__ import annotations

import importlib.resources
import math
import os
import time
import warnings

import numpy as np

from .atomic_file import check_writable_folder
from .cage_build import build_cage
from .cage_control import ControlMode
from .camera import Camera
from .errors import WarpcageError
from .images import write_png
from .mesh_splats import demo_mesh, splats_from_mesh
from .optimize import Deformer
from .outputs import OUTPUT_FILES, write_deformation_outputs
from .rendering import render
from .rig import CageRig
from .scene_io import load_scene, write_ply
from .selection import select_box
from .splats import GaussianSplats

__all__ = ["DEMO_SCENES", "bend_about_axis", "fox_scene_path", "run_demo"]

#: The demo scenes.
DEMO_SCENES = ("fox", "ant")
#: Height above the fox capture's lowest splat, as a fraction of its height, where the statue meets the plinth.
_FOX_STATUE_BASE = 0.652
#: Turntable frames (one every 360 / count degrees) and their size, pixels.
_TURNTABLE_FRAMES, _TURNTABLE_SIZE = 24, 160


def fox_scene_path() -> str:
    """Path of the packaged CC0 fox capture (``warpcage/data/fox_cc0.ply``; licence note beside it)."""
    return str(importlib.resources.files("warpcage") / "data" / "fox_cc0.ply")


def bend_about_axis(
    points: np.ndarray,
    *,
    pivot: np.ndarray,
    axis: np.ndarray,
    along: np.ndarray,
    start: float,
    end: float,
    angle_degrees: float,
) -> np.ndarray:
    """Bend points past a plane: rotation about ``axis`` through ``pivot`` by an angle growing smoothly
    (smoothstep) from 0 at ``start`` to ``angle_degrees`` at ``end``, measured along the unit ``along``.

    Args:
        points: World points, shape (P, 3).
        pivot: A point on the rotation axis, (3,).
        axis: Rotation axis direction, (3,) (normalised here).
        along: Direction in which the bend grows, (3,) (normalised here).
        start: Coordinate along ``along`` (relative to ``pivot``) where the bend starts.
        end: Coordinate where it reaches its full angle (> start).
        angle_degrees: Full bend angle (right-hand rule about ``axis``).

    Returns:
        Bent points, shape (P, 3), float64.
    """
    p = np.asarray(points, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    along = np.asarray(along, dtype=np.float64) / np.linalg.norm(along)
    rel = p - np.asarray(pivot, dtype=np.float64)
    s = np.clip((rel @ along - start) / (end - start), 0.0, 1.0)
    theta = math.radians(angle_degrees) * s * s * (3.0 - 2.0 * s)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    # Rodrigues' rotation of rel about axis by theta (per point)
    cross = np.cross(axis[None, :], rel)
    dot = (rel @ axis)[:, None]
    rotated = rel * cos + cross * sin + axis[None, :] * dot * (1.0 - cos)
    return rotated + np.asarray(pivot, dtype=np.float64)


def run_demo(
    out_dir: str | os.PathLike,
    *,
    scene: str = "fox",
    n_splats: int = 8000,
    iterations: int | None = None,
    resolution: int | None = None,
    control: ControlMode = "dnjf",
    device=None,
    progress: bool = True,
) -> dict:
    """Run the whole pipeline on an embedded scene and write every output into ``out_dir``.

    Args:
        out_dir: Output folder (written all or nothing).
        scene: ``"fox"`` (the real capture, default) or ``"ant"`` (see the module docstring).
        n_splats: Splats sampled on the ant (``scene="ant"`` only).
        iterations: Most Adam iterations (default 300 for the fox, 250 for the ant).
        resolution: Sketch image size, pixels (default 256 for the fox, 128 for the ant).
        control: Cage parametrisation (``"dnjf"``, ``"njf"``, ``"vertices"``).
        device: Warp device (None = Warp's default; on the CPU the loop runs on a silhouette proxy).
        progress: Print progress.

    Returns:
        ``{"paths": {name: path}, "metrics": {...}}``; the metrics also go to ``metrics.json``.
    """
    if scene not in DEMO_SCENES:
        raise WarpcageError(f"scene must be one of {', '.join(DEMO_SCENES)}, got {scene!r}")
    if scene == "ant":
        return _run_ant(
            out_dir,
            n_splats=n_splats,
            iterations=250 if iterations is None else iterations,
            resolution=128 if resolution is None else resolution,
            control=control,
            device=device,
            progress=progress,
        )
    return _run_fox(
        out_dir,
        iterations=300 if iterations is None else iterations,
        resolution=256 if resolution is None else resolution,
        control=control,
        device=device,
        progress=progress,
    )


def _turntable_gif(rest: GaussianSplats, deformed: GaussianSplats, frame_points: np.ndarray, path: str, device) -> None:
    """A GIF orbiting the scene: each frame the rest splats (left) beside the deformed ones (right)."""
    from PIL import Image

    frames = []
    for k in range(_TURNTABLE_FRAMES):
        camera = Camera.framing(
            frame_points,
            (0.0, 0.0, 1.0),
            _TURNTABLE_SIZE,
            _TURNTABLE_SIZE,
            40.0,
            azimuth_degrees=360.0 * k / _TURNTABLE_FRAMES,
            elevation_degrees=10.0,
            fill=0.8,
        )
        pair = [np.clip(render(s, camera, device=device).rgb, 0.0, 1.0) for s in (rest, deformed)]
        frames.append(Image.fromarray((np.concatenate(pair, axis=1) * 255.0 + 0.5).astype(np.uint8)))
    frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:], duration=90, loop=0)


def _run_fox(
    out_dir: str | os.PathLike,
    *,
    iterations: int,
    resolution: int,
    control: ControlMode,
    device,
    progress: bool,
    lean_degrees: float = 22.0,
    cage_faces: int = 600,
) -> dict:
    """The fox demo (see the module docstring)."""
    say = print if progress else (lambda *a, **k: None)
    start = time.perf_counter()
    out_dir = os.fspath(out_dir)
    check_writable_folder(out_dir)
    with warnings.catch_warnings(record=True) as caught:  # the capture's 37 infinite opacity logits, clamped
        warnings.simplefilter("always")
        splats = load_scene(fox_scene_path())
    lo, hi = splats.bounds()
    base = lo[2] + _FOX_STATUE_BASE * (hi[2] - lo[2])
    say(f"[1/6] scene: the CC0 fox capture, {len(splats):,} splats (Z-up; {len(caught)} reading note(s))")

    selection = select_box(splats, [lo[0] - 1.0, lo[1] - 1.0, base], [hi[0] + 1.0, hi[1] + 1.0, hi[2] + 1.0])
    statue = splats.subset(selection.mask)
    cage = build_cage(statue, target_faces=cage_faces)
    rig = CageRig(splats, cage, outside="static", device=device)  # the pedestal and ground stay bit for bit
    statue_height = float(cage.vertices[:, 2].max() - base)
    pinned = np.flatnonzero(cage.vertices[:, 2] <= base + 0.08 * statue_height)
    say(
        f"[2/6] selection: {selection.count:,} statue splats above z = {base:.2f}; cage V={len(cage.vertices)} "
        f"F={len(cage.faces)}; {len(pinned)} cage vertices pinned at the plinth; "
        f"{rig.report.num_static:,} splats static ({time.perf_counter() - start:.1f} s)"
    )

    camera = Camera.framing(
        cage.vertices, (0.0, 0.0, 1.0), resolution, resolution, 40.0, elevation_degrees=5.0, fill=0.75
    )
    centre = 0.5 * (cage.vertices.min(axis=0) + cage.vertices.max(axis=0))
    leaned_cage = bend_about_axis(
        cage.vertices,
        pivot=np.array([centre[0], centre[1], base]),
        axis=camera.rotation[2],  # about the viewing direction: the lean is in the image plane
        along=np.array([0.0, 0.0, 1.0]),
        start=0.1 * statue_height,
        end=0.7 * statue_height,
        angle_degrees=lean_degrees,
    )
    target = np.clip(rig.render(camera, rig.deform_on_device(leaned_cage)[0], alpha_only=True).alpha.numpy(), 0, 1)
    target = target.copy()
    say(f"[3/6] target: the statue leaned by {lean_degrees:g}° in the sketch view ({resolution}x{resolution})")

    deformer = Deformer(rig, camera, target, control=control, pinned=pinned)
    proxy = deformer.proxy
    say(
        f"[4/6] optimising the cage ({control}, up to {iterations} iterations"
        + (f", on a {proxy.num_splats:,}-splat silhouette proxy" if proxy is not None else "")
        + ") ..."
    )
    result = deformer.run(iterations, patience=max(iterations // 4, 50), progress=progress)

    side = Camera.framing(
        cage.vertices,
        (0.0, 0.0, 1.0),
        resolution,
        resolution,
        40.0,
        azimuth_degrees=90.0,
        elevation_degrees=5.0,
        fill=0.75,
    )
    side_before = render(splats, side, device=device)
    side_after = render(result.splats, side, device=device)
    say("[5/6] second view and turntable renders ...")
    frame_points = np.concatenate([cage.vertices, result.cage_vertices])
    extra_metrics: dict[str, object] = {"lean_degrees": lean_degrees, "splats_selected": selection.count}
    extra_files = {
        "camera.json": camera.to_json,
        "selection.json": selection.save,
        "second_view_before.png": lambda path: write_png(np.clip(side_before.rgb, 0.0, 1.0), path),
        "second_view_after.png": lambda path: write_png(np.clip(side_after.rgb, 0.0, 1.0), path),
        "turntable.gif": lambda path: _turntable_gif(splats, result.splats, frame_points, path, device),
    }
    extra_metrics["demo_seconds_total"] = time.perf_counter() - start  # the export's own seconds excluded
    paths = write_deformation_outputs(
        out_dir, result, camera, target, up="z", extra_files=extra_files, extra_metrics=extra_metrics
    )
    metrics = {**result.metrics, **extra_metrics, "demo_seconds_total": time.perf_counter() - start}
    say(
        f"[6/6] IoU {metrics['iou_before']:.3f} -> {metrics['iou_after']:.3f}; {metrics['iterations']} iterations, "
        f"{metrics['demo_seconds_total']:.1f} s in all"
    )
    described = {
        **OUTPUT_FILES,
        "camera.json": "the sketch camera (OpenCV, JSON)",
        "selection.json": "the selected statue splats (warpcage select format)",
        "second_view_before.png": "colour render of the rest scene from a second view (90° around)",
        "second_view_after.png": "colour render of the deformed scene from the second view",
        "turntable.gif": "an orbit of the scene: rest (left) | deformed (right)",
    }
    for name in sorted(paths):
        say(f"      {paths[name]:<40s} {described[name]}")
    return {"paths": paths, "metrics": metrics}


def _run_ant(
    out_dir: str | os.PathLike,
    *,
    n_splats: int,
    iterations: int,
    resolution: int,
    control: ControlMode,
    device,
    progress: bool,
    bend_degrees: float = 35.0,
    cage_faces: int = 600,
) -> dict:
    """The ant demo (see the module docstring).

    Args:
        out_dir: Output folder.
        n_splats: Splats sampled on the ant mesh.
        iterations: Most Adam iterations.
        resolution: Sketch-camera image size (square), pixels.
        bend_degrees: Bend of the head and antennae about +x (positive bends them down, towards the legs).
        cage_faces: Target face count of the automatic cage.
        control: Cage parametrisation (``"dnjf"``, ``"njf"``, ``"vertices"``).
        device: Warp device (None = Warp's default).
        progress: Print progress.

    Returns:
        ``{"paths": {name: path}, "metrics": {...}}``; the metrics also go to ``metrics.json``.
    """
    say = print if progress else (lambda *a, **k: None)
    start = time.perf_counter()
    out_dir = os.fspath(out_dir)
    check_writable_folder(out_dir)  # before any work; every file is written at the end, all or nothing

    vertices, faces, colors = demo_mesh()
    splats = splats_from_mesh(vertices, faces, n=n_splats, colors=colors, seed=0)
    say(f"[1/5] scene: {len(splats)} splats sampled on pyvista's bundled ant mesh")

    cage = build_cage(splats, target_faces=cage_faces)
    say(f"[2/5] cage: V={len(cage.vertices)} F={len(cage.faces)} ({time.perf_counter() - start:.1f} s)")

    # The known edit: the head (+z) and antennae bend down about the x axis, starting behind the head.
    lo, hi = splats.bounds()
    length = hi[2] - lo[2]
    pivot = np.array([0.0, 0.5 * (lo[1] + hi[1]), lo[2] + 0.62 * length])
    bent_cage = bend_about_axis(
        cage.vertices,
        pivot=pivot,
        axis=np.array([1.0, 0.0, 0.0]),
        along=np.array([0.0, 0.0, 1.0]),
        start=0.0,
        end=0.25 * length,
        angle_degrees=bend_degrees,
    )
    camera = Camera.framing(
        np.concatenate([cage.vertices, bent_cage]),
        (0.0, 1.0, 0.0),
        resolution,
        resolution,
        40.0,
        azimuth_degrees=0.0,
        elevation_degrees=0.0,
        fill=0.9,
    )
    rig = CageRig(splats, cage, outside="rigid", device=device)  # one binding: the target and the optimisation
    bent, _ = rig.deform_on_device(bent_cage)
    target = np.clip(rig.render(camera, bent).alpha.numpy(), 0.0, 1.0)
    say(f"[3/5] target: the head bent by {bend_degrees:g}° seen from the side ({resolution}x{resolution})")

    say(f"[4/5] optimising the cage ({control}, up to {iterations} iterations) ...")
    deformer = Deformer(rig, camera, target, control=control)
    result = deformer.run(iterations, patience=max(iterations // 4, 50), progress=progress)

    extra_metrics = {"demo_seconds_total": time.perf_counter() - start, "bend_degrees": bend_degrees}
    paths = write_deformation_outputs(
        out_dir,
        result,
        camera,
        target,
        extra_files={"scene.ply": lambda path: write_ply(splats, path), "camera.json": camera.to_json},
        extra_metrics=extra_metrics,
    )
    metrics = {**result.metrics, **extra_metrics}
    say(
        f"[5/5] IoU {metrics['iou_before']:.3f} -> {metrics['iou_after']:.3f}; "
        f"{metrics['iterations']} iterations, {metrics['demo_seconds_total']:.1f} s in all"
    )
    described = {
        **OUTPUT_FILES,
        "scene.ply": "the rest splats (INRIA 3DGS PLY)",
        "camera.json": "the sketch camera (OpenCV, JSON)",
    }
    for name in sorted(paths):
        say(f"      {paths[name]:<40s} {described[name]}")
    return {"paths": paths, "metrics": metrics}
