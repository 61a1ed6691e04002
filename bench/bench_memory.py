"""Peak memory (and time) of the whole pipeline on a large SH-degree-3 scene: load → cage → deform → export.

The scene: ``--splats`` flat splats sampled on pyvista's bundled ant (``splats_from_mesh``) with random degree-3
SH, written to an INRIA PLY first so the run starts from a file. Then ``load_scene`` → ``build_cage`` (748
target faces) → ``CageRig`` (coordinates ``auto``: dense when the tables fit half the available memory) →
``Deformer`` (proxy ``auto``: on the CPU) for ``--iterations`` steps against the silhouette of the cage
stretched 1.1× → ``write_deformation_outputs`` (PLY, USD unless ``--no-usd``, images, metrics). Each stage
reports its seconds and the process's resident high-water mark after it (and, on CUDA, Warp's memory-pool
high-water mark).

Run:  python bench/bench_memory.py --device cpu --splats 1000000 --iterations 20
      python bench/bench_memory.py --device cuda:0 --splats 1000000 --iterations 200
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time

import numpy as np
import warp as wp

wp.config.quiet = True

from common import report  # noqa: E402

from warpcage import (  # noqa: E402
    CageRig,
    Camera,
    Deformer,
    GaussianSplats,
    build_cage,
    demo_mesh,
    load_mesh,
    load_scene,
    splats_from_mesh,
    write_deformation_outputs,
    write_ply,
)


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kilobytes on Linux


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--splats", type=int, default=1_000_000)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--no-usd", action="store_true", help="export without deformed.usda")
    parser.add_argument(
        "--mesh", help="sample the splats on this mesh file (its colours, if any) instead of the demo ant (pyvista's)"
    )
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)
    wp.init()
    device = str(wp.get_device(args.device))
    is_cuda = wp.get_device(device).is_cuda
    rows: list[list[object]] = []

    def stage(name: str, start: float, detail: str = "") -> None:
        pool = f"{wp.get_mempool_used_mem_high(device) / 2**30:.2f}" if is_cuda else "n/a"
        rows.append([name, time.perf_counter() - start, f"{peak_rss_gib():.2f}", pool, detail])
        print(" | ".join(str(v) for v in rows[-1]), flush=True)

    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        if args.mesh:
            v, f, appearance = load_mesh(args.mesh)
            made = splats_from_mesh(v, f, n=args.splats, seed=0, **appearance)
        else:
            v, f, c = demo_mesh()
            made = splats_from_mesh(v, f, n=args.splats, colors=c, seed=0)
        rng = np.random.default_rng(0)
        sh = np.concatenate([made.sh, rng.normal(0.0, 0.05, (len(made), 15, 3)).astype(np.float32)], axis=1)
        scene = GaussianSplats(made.means, made.quats, made.log_scales, made.opacity_logits, sh)
        write_ply(scene, f"{folder}/scene.ply")
        del made, scene, sh
        stage("make + write scene", start, f"{args.splats:,} splats, SH 3")

        start = time.perf_counter()
        splats = load_scene(f"{folder}/scene.ply")
        stage("load", start)

        start = time.perf_counter()
        cage = build_cage(splats, target_faces=748)
        stage("cage", start, f"V={len(cage.vertices)} F={len(cage.faces)}")

        start = time.perf_counter()
        rig = CageRig(splats, cage, device=device)
        stage("bind (CageRig)", start, f"{rig.coordinates} coordinates")

        start = time.perf_counter()
        camera = Camera.framing(
            cage.vertices, (0.0, 1.0, 0.0), args.resolution, args.resolution, 40.0, elevation_degrees=0.0, fill=0.9
        )
        centre = 0.5 * (cage.vertices.min(axis=0) + cage.vertices.max(axis=0))
        side = camera.rotation[0]
        wide = cage.vertices + 0.1 * np.outer((cage.vertices - centre) @ side, side)
        target = np.clip(rig.render(camera, rig.deform_on_device(wide)[0], alpha_only=True).alpha.numpy(), 0, 1)
        deformer = Deformer(rig, camera, target.copy())
        stage("target + Deformer", start, f"proxy {0 if deformer.proxy is None else deformer.proxy.num_splats:,}")

        start = time.perf_counter()
        result = deformer.run(args.iterations, patience=0, progress=False)
        m = result.metrics
        stage("deform", start, f"{m['iterations']} it, {m['seconds_per_iteration']:.3f} s/it, IoU {m['iou_after']:.3f}")

        start = time.perf_counter()
        paths = write_deformation_outputs(f"{folder}/out", result, camera, target, usd=not args.no_usd)
        stage("export", start, ", ".join(sorted(p.rsplit("/", 1)[-1] for p in paths.values() if "deformed" in p)))

    report(
        f"Pipeline memory at {args.splats:,} SH-3 splats (bench_memory.py)",
        ["stage", "seconds", "peak RSS GiB", "peak Warp pool GiB", "detail"],
        rows,
        device,
        notes="Peak RSS = the process's resident high-water mark after the stage (it never goes down); the Warp pool "
        f"column is the CUDA memory-pool high-water mark. {args.resolution}² sketch view, dnjf, proxy and "
        "coordinates chosen automatically.",
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
