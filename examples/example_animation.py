"""Example: a three-keyframe animation of the bundled ant, exported as one time-sampled USD stage.

Each keyframe is a (frame, camera, sketch) triple; here the sketches are generated (the head bent down, then
raised, then turned) as stand-ins for a user's drawings. Every key is optimised from the previous one, the
in-betweens interpolate the cages in Jacobian space (rotations slerped, stretches lerped, Poisson solve), all
on one ``CageRig`` (the splats bound to the rest cage once), and the stage carries time samples on the splats,
the cage and the key cameras — open it in usdview or Houdini.

Run:
    python examples/example_animation.py --out ant_anim.usda
"""

from __future__ import annotations

import argparse

import numpy as np

import warpcage as wc
from warpcage.animation import Animation, Keyframe
from warpcage.demo import bend_about_axis


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="ant_anim.usda", help="animated stage (.usda, .usdc, .usdz)")
    parser.add_argument("--iterations", type=int, default=150, help="Adam iterations per keyframe")
    parser.add_argument("--resolution", type=int, default=96)
    parser.add_argument("--fps", type=float, default=24.0)
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)

    vertices, faces, colors = wc.demo_mesh()
    splats = wc.splats_from_mesh(vertices, faces, n=4000, colors=colors)
    cage = wc.build_cage(splats, target_faces=500)
    rig = wc.CageRig(splats, cage, outside="rigid", device=args.device)  # bound once: every key and frame use it
    lo, hi = splats.bounds()
    length = hi[2] - lo[2]
    pivot = [0.0, 0.5 * (lo[1] + hi[1]), lo[2] + 0.62 * length]
    side = wc.Camera.framing(
        splats.means, (0, 1, 0), args.resolution, args.resolution, 40.0, elevation_degrees=0.0, fill=0.7
    )
    top = wc.Camera.framing(
        splats.means, (0, 1, 0), args.resolution, args.resolution, 40.0, elevation_degrees=80.0, fill=0.7
    )

    def sketch(camera: wc.Camera, axis, angle: float) -> np.ndarray:
        """Stand-in for a drawing: the silhouette of a known bend of the head."""
        bent = bend_about_axis(
            cage.vertices, pivot=pivot, axis=axis, along=[0, 0, 1], start=0.0, end=0.25 * length, angle_degrees=angle
        )
        return rig.render(camera, rig.deform_on_device(bent)[0]).numpy(depth=False).alpha

    keys = [
        Keyframe(12, side, sketch(side, [1, 0, 0], 30.0), "head_down"),
        Keyframe(24, side, sketch(side, [1, 0, 0], -25.0), "head_up"),
        Keyframe(36, top, sketch(top, [0, 1, 0], 30.0), "head_turned"),
    ]
    animation = Animation.from_keyframes(rig, keys, rest_frame=0, iterations=args.iterations, progress=False)
    for frame, result in sorted(animation.results.items()):
        print(f"key {frame:g}: IoU {result.metrics['iou_before']:.3f} -> {result.metrics['iou_after']:.3f}")
    codes = animation.export_usd(args.out, fps=args.fps)
    print(f"wrote {len(codes)} frames ({codes[0]:g}..{codes[-1]:g}) to {args.out}")


if __name__ == "__main__":
    main()
