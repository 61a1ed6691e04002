"""Example: squash a real capture to a target silhouette drawn from the side.

The donut (45,624 splats, Z-up, saved by Mip-Splatting) is squashed to 70 % of its height and widened 15 %:
the target silhouette is rendered from that known edit of its cage, so the result can be checked. The whole
donut is deformed (its cage encloses every splat). On the CPU the loop runs on a silhouette proxy.

Run:
    python examples/example_donut_squash.py --scene ../shared/data/donut.ply --out out_donut
"""

from __future__ import annotations

import argparse

import numpy as np

import warpcage as wc


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="donut.ply", help="the donut capture (.ply)")
    parser.add_argument("--out", default="out_donut", help="output folder")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    args = parser.parse_args(argv)

    splats = wc.load_scene(args.scene)
    cage = wc.build_cage(splats, target_faces=600)
    rig = wc.CageRig(splats, cage, device=args.device)
    camera = wc.Camera.framing(
        cage.vertices, (0, 0, 1), args.resolution, args.resolution, 40.0, elevation_degrees=0.0, fill=0.7
    )
    centre = 0.5 * (cage.vertices.min(axis=0) + cage.vertices.max(axis=0))
    squashed = centre + (cage.vertices - centre) * np.array([1.15, 1.15, 0.7])
    target = rig.render(camera, rig.deform_on_device(squashed)[0], alpha_only=True).alpha.numpy().clip(0, 1).copy()

    result = wc.Deformer(rig, camera, target).run(args.iterations)
    wc.write_deformation_outputs(args.out, result, camera, target, up="z")
    m = result.metrics
    print(f"IoU {m['iou_before']:.3f} -> {m['iou_after']:.3f} in {m['iterations']} iterations; outputs in {args.out}/")


if __name__ == "__main__":
    main()
