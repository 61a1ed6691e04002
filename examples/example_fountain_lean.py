"""Example: lean the top tier of a real capture and keep the rest of it exactly where it was.

The winter fountain (93,713 splats, antimatter15 ``.splat``, up is −y) has three tiers. This selects the top tier
with a box, builds the cage around it alone, binds the whole scene with ``outside="static"`` (the lower tiers
come back bit for bit), pins the cage where the top tier sits on the one below, and leans the top tier to a
target silhouette made from a known 20° lean. On the CPU the loop runs on a silhouette proxy.

Run:
    python examples/example_fountain_lean.py --scene ../shared/data/winter_fountain.splat --out out_fountain
"""

from __future__ import annotations

import argparse

import numpy as np

import warpcage as wc
from warpcage.demo import bend_about_axis
from warpcage.selection import select_box


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="winter_fountain.splat", help="the fountain capture (.splat)")
    parser.add_argument("--out", default="out_fountain", help="output folder")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    args = parser.parse_args(argv)

    splats = wc.load_scene(args.scene)
    up = np.array([0.0, -1.0, 0.0])  # this capture's up axis
    height = splats.means @ up
    top, bottom = height.max(), height.min()
    cut = bottom + 0.7 * (top - bottom)  # the top tier: the upper 30 % of the fountain
    lo, hi = splats.bounds()
    selection = select_box(splats, [lo[0] - 1, lo[1] - 1, lo[2] - 1], [hi[0] + 1, -cut, hi[2] + 1])  # −y >= cut
    print(f"top tier: {selection.count:,} of {len(splats):,} splats")

    cage = wc.build_cage(splats.subset(selection.mask), target_faces=600)
    rig = wc.CageRig(splats, cage, outside="static", device=args.device)  # lower tiers stay bit for bit
    pinned = np.flatnonzero(cage.vertices @ up <= cut + 0.05 * (top - cut))  # where the tier sits
    camera = wc.Camera.framing(cage.vertices, up, args.resolution, args.resolution, 40.0, elevation_degrees=5.0)

    centre = 0.5 * (cage.vertices.min(axis=0) + cage.vertices.max(axis=0))
    leaned = bend_about_axis(
        cage.vertices,
        pivot=centre - ((centre @ up) - cut) * up,
        axis=camera.rotation[2],  # about the viewing direction: a lean in the image plane
        along=up,
        start=0.05 * (top - cut),
        end=0.8 * (top - cut),
        angle_degrees=20.0,
    )
    target = rig.render(camera, rig.deform_on_device(leaned)[0], alpha_only=True).alpha.numpy().clip(0, 1).copy()

    deformer = wc.Deformer(rig, camera, target, pinned=pinned)
    result = deformer.run(args.iterations)
    wc.write_deformation_outputs(args.out, result, camera, target, up="-y")
    m = result.metrics
    print(
        f"IoU {m['iou_before']:.3f} -> {m['iou_after']:.3f}; {m['splats_static']:,} splats static, "
        f"{m['pinned_cage_vertices']} cage vertices pinned; outputs in {args.out}/"
    )


if __name__ == "__main__":
    main()
