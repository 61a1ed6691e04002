"""Benchmark of the silhouette proxy on real captures: the optimisation with and without it, in one run.

For each scene: the automatic cage (748 target faces → ~376 vertices), a sketch camera framing the cage from
the side at ``--resolution``², and a reachable target: the rest silhouette of the cage bent 25° (fox) or
stretched 1.15× sideways (fountain). One :class:`~warpcage.CageRig` serves both runs; ``Deformer(proxy=True)``
iterates on the proxy and ``proxy=False`` on every splat, the same number of iterations, no early stop. The
IoU is that of all splats under the final cage in both. Seconds per iteration include the loop only (the proxy
choice and the rig are reported apart); peak memory is the process's resident high-water mark.

Run:  python bench/bench_proxy.py                         (fox 300 iterations, fountain 100; needs ../shared/data)
      python bench/bench_proxy.py --scenes fox --iterations 50 --no-record
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import time

import numpy as np
import warp as wp

wp.config.quiet = True

from common import report  # noqa: E402

from warpcage import CageRig, Camera, Deformer, build_cage, load_scene  # noqa: E402
from warpcage.demo import bend_about_axis  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"
#: name → (file, up axis, deformation of the target, iterations of the full path)
SCENES = {
    "fox": ("fox_cc0.ply", (0.0, 0.0, 1.0), "bend", None),
    "fountain": ("winter_fountain.splat", (0.0, -1.0, 0.0), "stretch", 20),
}


def target_cage(vertices: np.ndarray, camera: Camera, up: np.ndarray, how: str) -> np.ndarray:
    """The deformed cage whose silhouette is the target: stretched along the image's x axis, or bent in the
    image plane (about the viewing direction) above mid-height."""
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    height = float(np.ptp(vertices @ up))
    rotation = camera.rotation  # world to camera: rows are the camera axes in world space
    if how == "stretch":
        side = rotation[0]
        offset = vertices - centre
        return centre + offset + 0.15 * np.outer(offset @ side, side)
    return bend_about_axis(
        vertices, pivot=centre, axis=rotation[2], along=up, start=0.0, end=0.3 * height, angle_degrees=25.0
    )


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kilobytes on Linux


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", default="fox,fountain")
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=None, help="default 300 (fox), 100 (fountain)")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)
    wp.init()
    device = str(wp.get_device(args.device))
    rows = []
    for name in args.scenes.split(","):
        file, up, how, full_iterations = SCENES[name]
        path = DATA / file
        if not path.is_file():
            print(f"skipping {name}: {path} not found", file=sys.stderr)
            continue
        iterations = args.iterations or (300 if name == "fox" else 100)
        splats = load_scene(path)
        start = time.perf_counter()
        cage = build_cage(splats, target_faces=748)
        cage_s = time.perf_counter() - start
        start = time.perf_counter()
        rig = CageRig(splats, cage, device=device)
        rig_s = time.perf_counter() - start
        up_axis = np.asarray(up)
        camera = Camera.framing(
            cage.vertices, up, args.resolution, args.resolution, 40.0, elevation_degrees=0.0, fill=0.9
        )
        bent, _ = rig.deform_on_device(target_cage(cage.vertices, camera, up_axis, how))
        target = np.clip(rig.render(camera, bent, alpha_only=True).alpha.numpy(), 0.0, 1.0).copy()
        results = {}
        for proxy in (True, False):
            start = time.perf_counter()
            deformer = Deformer(rig, camera, target, proxy=proxy)
            setup_s = time.perf_counter() - start
            steps = iterations if (proxy or full_iterations is None) else min(iterations, full_iterations)
            result = deformer.run(steps, patience=0, progress=False)
            results[proxy] = (deformer, result, setup_s)
        (with_proxy, r_proxy, setup_proxy), (_, r_full, _) = results[True], results[False]
        m_p, m_f = r_proxy.metrics, r_full.metrics
        speedup = m_f["seconds_per_iteration"] / m_p["seconds_per_iteration"]
        same_length = m_p["iterations"] == m_f["iterations"]
        rows.append(
            [
                name,
                f"{len(splats):,}",
                f"{m_p['proxy_splats']:,}",
                f"{args.resolution}²",
                f"{len(cage.vertices)}",
                rig.coordinates,
                f"{cage_s:.1f} / {rig_s:.1f} / {setup_proxy:.1f}",
                f"{m_p['iterations']} / {m_f['iterations']}",
                m_p["seconds_per_iteration"],
                m_f["seconds_per_iteration"],
                f"{speedup:.1f}×",
                f"{m_p['iou_before']:.4f}",
                f"{m_p['iou_after']:.4f}",
                f"{m_f['iou_after']:.4f}" + ("" if same_length else " (fewer iterations)"),
                f"{peak_rss_gib():.2f}",
            ]
        )
        print(" | ".join(str(v) for v in rows[-1]), flush=True)
        del with_proxy, results, rig
    report(
        "Silhouette proxy on real captures (bench_proxy.py)",
        [
            "scene",
            "splats",
            "proxy splats",
            "image",
            "cage V",
            "cage map",
            "cage / rig / proxy s",
            "iterations proxy / full",
            "s/iter proxy",
            "s/iter full",
            "speed-up",
            "IoU rest",
            "IoU proxy (all splats)",
            "IoU full",
            "peak RSS GiB",
        ],
        rows,
        device,
        notes="Deformer(proxy=True) against proxy=False on one CageRig, dnjf, no early stop; the IoU of both is "
        "that of all splats under the final cage. Fox: target = cage bent 25°; fountain: stretched 1.15× sideways "
        "(its full path runs fewer iterations: its speed is flat after the first few). Warp runs CPU kernels on "
        "one core.",
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
