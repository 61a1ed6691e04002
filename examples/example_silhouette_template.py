"""Example: export a silhouette template, edit it, and feed the edited drawing back.

The loop a TD runs with a paint or vector program: ``write_outline_svg`` writes the scene's current outline as
SVG paths; the user moves them (here: the script itself widens the outline horizontally about its centre, as
an edit would); ``load_sketch`` turns the edited SVG into the target silhouette of the deformation.

Run:
    python examples/example_silhouette_template.py --out out_template
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import warpcage as wc


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="out_template", help="output folder")
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--resolution", type=int, default=96)
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    vertices, faces, colors = wc.demo_mesh()
    splats = wc.splats_from_mesh(vertices, faces, n=4000, colors=colors)
    camera = wc.Camera.framing(
        splats.means,
        (0, 1, 0),
        args.resolution,
        args.resolution,
        40.0,
        azimuth_degrees=90.0,
        elevation_degrees=20.0,
        fill=0.7,
    )

    rig = wc.CageRig(splats, wc.build_cage(splats, target_faces=500), device=args.device)  # bind once

    # 1. the template: the current silhouette as editable outlines
    alpha = rig.render(camera).numpy(depth=False).alpha
    loops = wc.mask_outline_loops(alpha, tolerance=0.25)
    template = os.path.join(args.out, "template.svg")
    wc.write_outline_svg(loops, camera.width, camera.height, template)

    # 2. the "edit": widen every outline by 20 % about the image centre (what a user would drag in Inkscape)
    centre = np.array([camera.cx, camera.cy])
    edited_loops = [centre + (loop - centre) * np.array([1.2, 1.0]) for loop in loops]
    edited = os.path.join(args.out, "edited.svg")
    wc.write_outline_svg(edited_loops, camera.width, camera.height, edited)

    # 3. feed it back as the target
    target = wc.load_sketch(edited, camera.width, camera.height)
    result = wc.Deformer(rig, camera, target).run(args.iterations)
    wc.write_deformation_outputs(args.out, result, camera, target)
    print(
        f"template {template}, edited {edited}: IoU {result.metrics['iou_before']:.3f} -> "
        f"{result.metrics['iou_after']:.3f}"
    )


if __name__ == "__main__":
    main()
