"""Benchmark of automatic cage building (warpcage.cage): stages, whole build, validation, result size.

Scenes: the fox capture (``../shared/data/fox_cc0.ply``, 50k splats, when present) and generated scenes
of flat discs on a torus and a sphere. Stages, timed separately: density field + core surface
(marching cubes, floater removal), offset surface + decimation, validation against every splat
(winding numbers, distances, self-intersection test); then the whole ``build_cage`` and, once, the
fTetWild envelope (``robust=True``) on top of it. Every stage runs on the host (numpy and libigl): the
device column says ``cpu`` whatever ``--device`` names.

Run:  python bench/bench_cage.py            (--no-record to skip RESULTS.md, --repeats N, --faces N)
"""

from __future__ import annotations

import argparse
import pathlib
import time
import warnings

import numpy as np
from common import report

from warpcage.cage import Cage
from warpcage.cage_build import (
    DEFAULT_DENSITY_THRESHOLD,
    DEFAULT_MARGIN_FRACTION,
    DEFAULT_MIN_COMPONENT_FRACTION,
    DEFAULT_OPACITY_THRESHOLD,
    DEFAULT_RESOLUTION,
    _core_surface,
    _offset_and_decimate,
    build_cage,
)
from warpcage.rotation import matrix_to_quat_wxyz
from warpcage.splats import GaussianSplats

FOX = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "fox_cc0.ply"


def disc_splats(points: np.ndarray, normals: np.ndarray, radius: float) -> GaussianSplats:
    """Flat Gaussians tangent to a surface (σ = radius, radius, radius/10), opacity 0.9."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(helper, normals)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    frames = np.stack([t1, np.cross(normals, t1), normals], axis=2)
    n = len(points)
    return GaussianSplats(
        points,
        matrix_to_quat_wxyz(frames),
        np.log(np.tile([radius, radius, radius / 10], (n, 1))),
        np.full(n, np.log(9.0)),
        np.zeros((n, 1, 3)),
    )


def torus(n: int) -> GaussianSplats:
    nv = int(np.sqrt(n / 2.86))
    nu = n // nv
    u, v = (
        g.ravel()
        for g in np.meshgrid(
            np.linspace(0, 2 * np.pi, nu, endpoint=False), np.linspace(0, 2 * np.pi, nv, endpoint=False)
        )
    )
    normals = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    centres = np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], axis=1) + 0.35 * normals
    return disc_splats(centres, normals, 2 * np.pi / nu)


def sphere(n: int) -> GaussianSplats:
    k = np.arange(n) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / n), np.pi * (1 + 5**0.5) * k
    normals = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
    return disc_splats(normals, normals, np.sqrt(4 * np.pi / n))


def fox() -> GaussianSplats | None:
    if not FOX.is_file():
        return None
    from warpcage.scene_io import read_ply

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_ply(FOX)


def median_seconds(fn, repeats: int) -> tuple[float, object]:
    samples, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        samples.append(time.perf_counter() - start)
    return float(np.median(samples)), result


def bench_scene(name: str, splats: GaussianSplats, faces: int, repeats: int) -> list:
    log: list[str] = []
    kwargs = {
        "resolution": DEFAULT_RESOLUTION,
        "density_threshold": DEFAULT_DENSITY_THRESHOLD,
        "opacity_threshold": DEFAULT_OPACITY_THRESHOLD,
        "required": None,
        "log": log,
        "min_component_fraction": DEFAULT_MIN_COMPONENT_FRACTION,
    }
    t_core, (core_v, core_f) = median_seconds(lambda: _core_surface(splats, **kwargs), repeats)
    margin = DEFAULT_MARGIN_FRACTION * float(np.linalg.norm(core_v.max(axis=0) - core_v.min(axis=0)))
    t_offset, (cage_v, cage_f) = median_seconds(
        lambda: _offset_and_decimate(core_v, core_f, margin, DEFAULT_RESOLUTION, faces, log), repeats
    )
    cage = Cage(cage_v, cage_f)
    t_validate, _ = median_seconds(lambda: cage.validate(splats), repeats)
    t_build, built = median_seconds(lambda: build_cage(splats, target_faces=faces), repeats)
    t_robust, robust = median_seconds(lambda: build_cage(splats, target_faces=faces, robust=True), 1)
    r = built.build_report
    return [
        name,
        len(splats),
        len(core_f),
        1e3 * t_core,
        1e3 * t_offset,
        1e3 * t_validate,
        1e3 * t_build,
        f"{len(built.vertices)}/{len(built.faces)}",
        f"{r.num_inside}/{r.num_splats}",
        "yes" if r.ok else "NO",
        1e3 * t_robust,
        f"{len(robust.vertices)}/{len(robust.faces)}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="ignored: cage building runs on the host")
    parser.add_argument("--faces", type=int, default=1000, help="target face count (default 1000)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per timing, median reported (default 3)")
    parser.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    args = parser.parse_args()

    scenes = {"torus 20k": lambda: torus(20_000), "sphere 100k": lambda: sphere(100_000), "fox 50k": fox}
    rows = []
    for name, make in scenes.items():
        splats = make()
        if splats is None:
            print(f"skipping {name}: {FOX} is absent")
            continue
        rows.append(bench_scene(name, splats, args.faces, args.repeats))
        print(rows[-1], flush=True)
    report(
        "Cage building (build_cage)",
        [
            "scene",
            "N",
            "core F",
            "field+core ms",
            "offset+decimate ms",
            "validate ms",
            "build_cage ms",
            "cage V/F",
            "inside",
            "valid",
            "robust=True ms",
            "robust V/F",
        ],
        rows,
        "cpu",
        append=not args.no_record,
        notes=(
            f"Target {args.faces} faces, resolution {DEFAULT_RESOLUTION}, default margin "
            f"{DEFAULT_MARGIN_FRACTION} x core diagonal; median of {args.repeats} runs (robust: 1 run). "
            "Host-only stages (numpy + libigl + pytetwild); machine shared with other jobs."
        ),
    )


if __name__ == "__main__":
    main()
