"""Benchmark of keyframe solves on the executors: N keys, each from the rest cage, local vs processes vs Ray.

Scene: the embedded ant sampled as S splats, an automatic cage, one camera; key k's target is the render of the
scene under a cage stretched by a different factor per key. Every executor solves the same N specs (the
``warpcage.solve`` task: rig bound once per worker, Deformer.run, no files written) and is checked against the
local executor bit for bit. 'wall s' is from submitting the first spec to the last result, executor start-up
included (process spawn, Ray workers' imports; the Ray cluster itself is started before the clock and its start
is reported apart).

Run:  python bench/bench_batch.py [--keys 8] [--splats 20000] [--size 128] [--iterations 100] [--device cpu]
      [--executors local,processes,ray] [--workers 2]
GPU machine (one GPU, 16 cores; not run yet): carry the warp parts (../shared/device/README.md) with the cp312 Ray
wheel split alongside them, plus libigl, jsonschema, referencing, rpds-py and jsonschema-specifications; then
``--device cpu --keys 16 --workers 16`` and ``--device cuda:0 --keys 8 --splats 200000 --size 512 --iterations 200``.
An executor that fails (no Ray there) is a row saying so; the others still run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp
from common import report

from warpcage import Camera, build_cage
from warpcage.executors import LocalExecutor, ProcessExecutor, RayExecutor
from warpcage.mesh_splats import demo_mesh, splats_from_mesh
from warpcage.rendering import render
from warpcage.rig import deform
from warpcage.solve import KeySolve, SceneInputs, SolveOptions


def make_specs(args) -> tuple[SceneInputs, list[KeySolve]]:
    vertices, faces, colours = demo_mesh()
    splats = splats_from_mesh(vertices, faces, n=args.splats, colors=colours, seed=0)
    cage = build_cage(splats, target_faces=300)
    camera = Camera.framing(splats.means, up=(0, 1, 0), width=args.size, height=args.size, fov_y_degrees=45)
    scene = SceneInputs.of(splats, cage)
    options = SolveOptions(iterations=args.iterations, patience=0)  # every key runs all its iterations
    centre = cage.vertices.mean(axis=0)
    specs = []
    for k in range(args.keys):
        stretch = np.array([1.0 + 0.25 * np.sin(k + 1.0), 1.0 + 0.2 * np.cos(2.0 * k + 1.0), 1.0])
        goal = centre + (cage.vertices - centre) * stretch
        target = render(deform(splats, cage, goal)[0], camera).alpha
        specs.append(KeySolve(f"key{k}", k + 1, camera, target, scene.digest, options, device=args.device))
    return scene, specs


def run_executor(name: str, args, specs, scenes):
    """Run every spec on the executor ``name``; returns (name, workers, keys, wall s, s / key, ray init s), the
    cages by key, the wall time and the outcomes."""
    startup = None
    if name == "local":
        executor, workers = LocalExecutor(), 1
    elif name == "processes":
        executor = ProcessExecutor(workers=args.workers)
        workers = len(executor.worker_devices(specs))
    elif name == "ray":
        import ray

        start = time.perf_counter()
        ray.init(num_cpus=args.workers, log_to_driver=False, include_dashboard=False, logging_level="WARNING")
        startup = time.perf_counter() - start
        executor = RayExecutor()
        workers = int(ray.cluster_resources().get("GPU" if args.device.startswith("cuda") else "CPU", 0))
    else:
        raise SystemExit(f"unknown executor {name!r}")
    try:
        start = time.perf_counter()
        outcomes = {o.spec.name: o for o in executor.run(specs, scenes)}
        wall = time.perf_counter() - start
    finally:
        if name == "ray":
            ray.shutdown()
    failed = [o.error for o in outcomes.values() if not o.ok]
    if failed:
        raise RuntimeError(failed[0])
    cages = {k: o.result.cage_vertices for k, o in outcomes.items()}
    ray_init = "n/a" if startup is None else round(startup, 2)
    return (name, workers, args.keys, round(wall, 2), round(wall / args.keys, 2), ray_init), cages, wall, outcomes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keys", type=int, default=8)
    parser.add_argument("--splats", type=int, default=20_000)
    parser.add_argument("--size", type=int, default=128, help="sketch image side, pixels")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--executors", default="local,processes,ray")
    parser.add_argument("--workers", type=int, default=None, help="processes / Ray CPUs (default: all cores)")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_ERROR
    wp.init()
    args.device = wp.get_device(args.device).alias
    scene, specs = make_specs(args)
    scenes = {scene.digest: scene}
    rows, reference, notes = [], None, []
    outcomes: dict = {}
    for name in args.executors.split(","):
        try:
            row, cages, wall, outcomes_now = run_executor(name, args, specs, scenes)
        except Exception as exc:  # noqa: BLE001 - one executor failing (no Ray here) still reports the others
            rows.append((name, "-", args.keys, "-", "-", "-", "-", f"failed: {type(exc).__name__}: {exc}"[:120]))
            continue
        outcomes = outcomes_now
        reference = reference or (name, cages, wall)
        equal = all(np.array_equal(cages[k], reference[1][k]) for k in cages)
        same = f"yes (vs {reference[0]})" if equal else f"NO (vs {reference[0]})"
        rows.append((*row[:5], round(reference[2] / wall, 2), row[5], "-" if name == reference[0] else same))
    iou = np.mean([o.result.metrics["iou_after"] for o in outcomes.values()])
    notes.append(
        f"{args.keys} keys, {len(scene.splats):,} splats (ant), cage V={len(scene.cage.vertices)}, "
        f"{args.size}² sketch view, dnjf, {args.iterations} iterations per key (no early stop), proxy auto; mean "
        f"IoU after {iou:.3f}. 'wall s' includes executor start-up (pool spawn and imports, Ray workers' imports); "
        "'ray init s' = ray.init of the local cluster, before the clock. 'speed-up' and 'equal' are against the first "
        "row that ran."
    )
    report(
        f"Keyframe solves on the executors (bench_batch.py, {args.device})",
        ["executor", "workers", "keys", "wall s", "s / key", "speed-up", "ray init s", "equal bit for bit"],
        rows,
        args.device,
        notes=" ".join(notes),
        append=not args.no_record,
    )


if __name__ == "__main__":
    main()
