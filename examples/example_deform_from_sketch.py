"""Example: deform a Gaussian splat scene so its silhouette matches a sketch, with the Python API.

Shows: load a scene (or build the bundled ant), frame a camera, load a sketch, build a cage, bind the splats to
it (``CageRig``), optimise the cage with the decomposed Neural Jacobian Field (the paper's method), and write the
deformed PLY, cages, renders and metrics.

Run:
    python examples/example_deform_from_sketch.py --out out_sketch                  # ant + a generated sketch
    python examples/example_deform_from_sketch.py --scene my.ply --camera cam.json --sketch sketch.svg --out out
"""

from __future__ import annotations

import argparse

import numpy as np

import warpcage as wc
from warpcage.demo import bend_about_axis


def make_sketch_for_ant(rig: wc.CageRig, camera: wc.Camera, path: str) -> None:
    """Stand-in for the user's drawing: the silhouette with the ant's head raised, saved as an SVG outline."""
    lo, hi = rig.splats.bounds()
    length = hi[2] - lo[2]
    pivot = np.array([0.0, 0.5 * (lo[1] + hi[1]), lo[2] + 0.62 * length])
    raised = bend_about_axis(
        rig.rest_vertices,
        pivot=pivot,
        axis=[1, 0, 0],
        along=[0, 0, 1],
        start=0.0,
        end=0.25 * length,
        angle_degrees=-30.0,
    )
    alpha = rig.render(camera, rig.deform_on_device(raised)[0]).numpy(depth=False).alpha
    wc.write_outline_svg(wc.mask_outline_loops(alpha), camera.width, camera.height, path)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", help="scene file (default: 6000 splats on pyvista's bundled ant)")
    parser.add_argument("--camera", help="camera JSON (default: a side view framing the scene)")
    parser.add_argument("--sketch", help="target silhouette (default: a generated sketch of the ant)")
    parser.add_argument("--out", default="out_sketch", help="output folder")
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--resolution", type=int, default=128, help="size of the default camera's image")
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    args = parser.parse_args(argv)

    if args.scene:
        splats = wc.load_scene(args.scene)
    else:
        vertices, faces, colors = wc.demo_mesh()
        splats = wc.splats_from_mesh(vertices, faces, n=6000, colors=colors)
    camera = (
        wc.Camera.from_json(args.camera)
        if args.camera
        else wc.Camera.framing(
            splats.means, (0, 1, 0), args.resolution, args.resolution, 40.0, elevation_degrees=0.0, fill=0.75
        )
    )

    cage = wc.build_cage(splats, target_faces=600)  # watertight, validated, encloses the splats
    print(cage.build_report.summary())
    rig = wc.CageRig(splats, cage, device=args.device)  # the cage map, device splats and Poisson solve, once

    sketch_path = args.sketch
    if sketch_path is None:
        sketch_path = f"{args.out}_sketch.svg"
        make_sketch_for_ant(rig, camera, sketch_path)
    target = wc.load_sketch(sketch_path, camera.width, camera.height)  # (H, W) coverage in [0, 1]

    deformer = wc.Deformer(rig, camera, target, control="dnjf")
    result = deformer.run(args.iterations)
    wc.write_deformation_outputs(args.out, result, camera, target)
    m = result.metrics
    print(
        f"IoU {m['iou_before']:.3f} -> {m['iou_after']:.3f} in {m['iterations']} iterations "
        f"({m['seconds_per_iteration'] * 1e3:.0f} ms each); outputs in {args.out}/"
    )


if __name__ == "__main__":
    main()
