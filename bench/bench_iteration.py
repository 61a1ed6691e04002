"""Benchmark of one full optimisation iteration (``Deformer.step``): cage control → cage map → JΣJᵀ → render →
silhouette loss → backward → Adam, the per-iteration cost of ``warpcage deform`` without diffusion guidance.

Scene: N flat splats sampled on a sphere of radius 1 (``splats_from_mesh``), an automatic cage of about F faces
(``build_cage``; F = 748 gives the paper's 376-vertex cage), a camera 3.2 units away, and the target silhouette
of the sphere stretched 1.3× along x. One ``CageRig`` is bound per cage-map mode (``coordinates``) and shared by
the deformers of every control and CUDA-graph setting. Times are medians between device synchronisations of
warm iterations; the rig binding (cage map, upload, Poisson factorisation), the Deformer construction and the
first iteration (module load / compile, allocations, graph capture) are reported apart.

Run:  python bench/bench_iteration.py --device cuda:0                        (GPU: 268k splats, 512², graph on+off)
      python bench/bench_iteration.py --device cpu --splats 8000 --resolution 128
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import warp as wp

wp.config.quiet = True

from common import report, time_call  # noqa: E402

from warpcage import CageRig, Camera, Deformer, build_cage, deform, render, splats_from_mesh  # noqa: E402

#: ``--tables`` choice → the ``Deformer(half_tables=...)`` value.
TABLE_SETTINGS = {"auto": None, "float32": False, "float16": True}
#: ``--cuda-graph`` choice → the ``Deformer(cuda_graph=...)`` values timed.
GRAPH_SETTINGS: dict[str, tuple[bool | None, ...]] = {
    "auto": (None,),
    "on": (True,),
    "off": (False,),
    "both": (False, True),
}


def make_problem(n: int, faces: int, resolution: int, device: str):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    splats = splats_from_mesh(sphere.vertices, sphere.faces, n=n, seed=0)
    start = time.perf_counter()
    cage = build_cage(splats, target_faces=faces)
    cage_seconds = time.perf_counter() - start
    camera = Camera.look_at([0.0, 0.0, -3.2], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], resolution, resolution, 45.0)
    goal, _ = deform(splats, cage, cage.vertices * np.array([1.3, 1.0, 1.0]), outside="rigid", device=device)
    target = render(goal, camera, device=device).alpha
    return splats, cage, camera, target, cage_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--splats", type=int, default=None, help="default 268000 on CUDA, 8000 on CPU")
    parser.add_argument("--faces", type=int, default=748, help="cage target faces (748 → ~376 vertices)")
    parser.add_argument("--resolution", type=int, default=None, help="default 512 on CUDA, 128 on CPU")
    parser.add_argument("--controls", default="dnjf,njf,vertices", help="cage parametrisations to time")
    parser.add_argument("--coordinates", default="dense,recompute", help="cage map modes to time")
    parser.add_argument(
        "--cuda-graph",
        choices=sorted(GRAPH_SETTINGS),
        default=None,
        help="time steps replayed from a CUDA graph (on), launched kernel by kernel (off), both, or the "
        "Deformer's choice (auto); default both on CUDA, off on CPU",
    )
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--breakdown", action="store_true", help="print per-kernel CUDA times of one step")
    parser.add_argument(
        "--proxy",
        default="off",
        help="silhouette proxy settings to time, comma separated: off (all splats), on (the proxy's splats; the "
        "final cage then deforms all of them once, timed apart)",
    )
    parser.add_argument(
        "--tables",
        default="auto",
        help="coordinate tables each iteration reads, comma separated: auto (the Deformer's choice: float16 "
        "copies on CUDA), float32, float16 (dense cage maps only)",
    )
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args()
    cuda = wp.get_device(args.device).is_cuda
    graph_choice = args.cuda_graph or ("both" if cuda else "off")
    if not cuda and graph_choice in ("on", "both"):
        parser.error(f"--cuda-graph {graph_choice} needs a CUDA device")
    n = args.splats or (268_000 if cuda else 8000)
    resolution = args.resolution or (512 if cuda else 128)
    repeats = args.repeats or (30 if cuda else 5)

    splats, cage, camera, target, cage_seconds = make_problem(n, args.faces, resolution, args.device)
    rows = []
    for coordinates in args.coordinates.split(","):
        start = time.perf_counter()
        rig = CageRig(splats, cage, outside="rigid", coordinates=coordinates, device=args.device)
        rig.poisson  # noqa: B018 - the factorisation is part of the binding every deformer shares
        wp.synchronize_device(args.device)
        rig_seconds = time.perf_counter() - start
        for control, proxy, tables, cuda_graph in itertools.product(
            args.controls.split(","), args.proxy.split(","), args.tables.split(","), GRAPH_SETTINGS[graph_choice]
        ):
            if tables == "float16" and rig.coordinates != "dense":
                continue
            start = time.perf_counter()
            deformer = Deformer(
                rig,
                camera,
                target,
                control=control,
                cuda_graph=cuda_graph,
                proxy=proxy == "on",
                half_tables=TABLE_SETTINGS[tables],
            )
            setup = time.perf_counter() - start
            start = time.perf_counter()
            deformer.step()
            wp.synchronize_device(args.device)
            first = time.perf_counter() - start
            ms = time_call(deformer.step, args.device, warmup=2, repeats=repeats)
            if args.breakdown and cuda and not deformer.cuda_graph:
                wp.timing_begin(cuda_filter=wp.TIMING_ALL)
                deformer.step()
                print(f"per-kernel CUDA times of one step, {control}, {rig.coordinates} cage map, proxy {proxy}:")
                wp.timing_print(wp.timing_end())
            graph = "on" if deformer.cuda_graph else "off"
            if deformer.rasterizer.overflowed():
                graph += " (pair overflow)"
            # with a proxy, the final cage deforms every splat once (the rig's own cage map)
            final_ms = "n/a"
            if deformer.proxy is not None:
                cage_now = deformer.deformed_cage()
                final_ms = round(time_call(lambda: deformer.deformed_splats(cage_now), args.device, repeats=3), 2)
            rows.append(
                (
                    n,
                    f"{resolution}²",
                    len(cage.vertices),
                    control,
                    rig.coordinates,
                    "off"
                    if deformer.proxy is None
                    else f"{deformer.proxy.num_splats:,} ({deformer.loop_rig.coordinates})",
                    deformer.table_precision,
                    graph,
                    round(rig_seconds, 2),
                    round(setup, 2),
                    round(first, 2),
                    round(ms, 3),
                    final_ms,
                )
            )
            print(rows[-1], flush=True)
    report(
        "Full optimisation iteration (Deformer.step, no guidance)",
        [
            "splats",
            "image",
            "cage V",
            "control",
            "cage map",
            "proxy splats (its cage map)",
            "tables",
            "CUDA graph",
            "rig s",
            "setup s",
            "first iter s",
            "ms / iter",
            "final deform of all splats ms",
        ],
        rows,
        args.device,
        notes=f"Cage built in {cage_seconds:.1f} s (host). 'rig s': CageRig binding (cage map, device splats, "
        "Poisson factorisation), once per cage map mode and shared by its rows; 'setup s': Deformer "
        "construction (with the proxy: its selection and binding); 'first iter s' includes the CUDA graph capture "
        "when the graph is on; with a proxy each iteration deforms and renders the proxy's splats only, and the "
        "final cage deforms all splats once ('final deform'); 'tables': the coordinate tables each iteration "
        "reads (float16: the loop's copies, half the memory traffic; the final cage uses float32). "
        "Target ≤ 4.0 ms/iter at 268k / 376 V / 512² on an H100.",
        append=not args.no_record,
    )


if __name__ == "__main__":
    main()
