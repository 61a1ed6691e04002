"""The embedded default: pyvista's bundled ant → splats → cage → a sketch of a bent head → deformation.

The target silhouette is made from a known, plausible edit — the ant's head and antennae bent down by
``bend_degrees`` about a horizontal axis behind the head — applied to the cage and rendered from the side,
so the demo needs no drawing and its result can be checked: the optimised silhouette should match it.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from .atomic_file import check_writable_folder
from .cage_build import build_cage
from .cage_control import ControlMode
from .camera import Camera
from .mesh_splats import demo_mesh, splats_from_mesh
from .optimize import Deformer
from .outputs import OUTPUT_FILES, write_deformation_outputs
from .rig import CageRig
from .scene_io import write_ply

__all__ = ["bend_about_axis", "run_demo"]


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
    n_splats: int = 8000,
    iterations: int = 250,
    resolution: int = 128,
    bend_degrees: float = 35.0,
    cage_faces: int = 600,
    control: ControlMode = "dnjf",
    device=None,
    progress: bool = True,
) -> dict:
    """Run the whole pipeline on the embedded ant and write every output into ``out_dir``.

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
