"""Example: the paper's ablation — optimise the same sketch with the three cage parametrisations.

``dnjf`` (per-face rotation × stretch, Poisson solve: the paper's method), ``njf`` (free per-face Jacobians) and
``vertices`` (cage vertices directly) — the Deformer's ``control=`` — start from the same rest cage and target,
on one ``CageRig``; the table reports the final silhouette loss, IoU and cage quality (flipped faces,
self-intersections) of each.

Run:
    python examples/example_compare_modes.py --iterations 200
"""

from __future__ import annotations

import argparse

import numpy as np

import warpcage as wc
from warpcage.demo import bend_about_axis


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--resolution", type=int, default=96)
    parser.add_argument("--splats", type=int, default=4000)
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)

    vertices, faces, colors = wc.demo_mesh()
    splats = wc.splats_from_mesh(vertices, faces, n=args.splats, colors=colors)
    cage = wc.build_cage(splats, target_faces=500)
    lo, hi = splats.bounds()
    length = hi[2] - lo[2]
    bent = bend_about_axis(
        cage.vertices,
        pivot=[0.0, 0.5 * (lo[1] + hi[1]), lo[2] + 0.62 * length],
        axis=[1, 0, 0],
        along=[0, 0, 1],
        start=0.0,
        end=0.25 * length,
        angle_degrees=35.0,
    )
    camera = wc.Camera.framing(
        np.concatenate([cage.vertices, bent]),
        (0, 1, 0),
        args.resolution,
        args.resolution,
        40.0,
        elevation_degrees=0.0,
        fill=0.9,
    )
    rig = wc.CageRig(splats, cage, outside="rigid", device=args.device)  # bound once, shared by the three runs
    target = rig.render(camera, rig.deform_on_device(bent)[0]).numpy(depth=False).alpha

    print(f"{'control':<9} {'sil loss':>10} {'IoU':>7} {'flipped':>8} {'self-int':>9} {'s/iter':>7}")
    for control in ("dnjf", "njf", "vertices"):
        result = wc.Deformer(rig, camera, target, control=control).run(args.iterations, progress=False)
        report = cage.with_vertices(result.cage_vertices).validate()
        m = result.metrics
        print(
            f"{control:<9} {m['sil_loss_after']:10.4g} {m['iou_after']:7.4f} {m['flipped_cage_faces']:8d} "
            f"{report.self_intersections:9d} {m['seconds_per_iteration']:7.3f}"
        )


if __name__ == "__main__":
    main()
