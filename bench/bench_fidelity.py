"""Fidelity benchmark and the paper's cage-control ablation: silhouette IoU before/after a known bend.

For each scene, a target silhouette is made by bending the upper/front part of the object's cage by a known
angle (``warpcage.demo.bend_about_axis``) and rendering it from the side; then the cage is optimised from rest
with each parametrisation (``control=``: ``dnjf``, ``njf``, ``vertices``), every run on the scene's one
``CageRig``. Reported per run: IoU before/after, final silhouette loss, cage self-intersections and flipped faces,
needle-like splats, seconds per iteration.

Scenes: ``ant`` (the demo: pyvista's bundled ant, 8000 splats) and ``fox`` (``../shared/data/fox_cc0.ply``,
50,000 captured splats, Z-up), when present.

Run:  python bench/bench_fidelity.py [--scenes ant,fox] [--controls dnjf,njf,vertices] [--iterations 300] [--device cpu]
"""

from __future__ import annotations

import argparse
import pathlib
import warnings

import numpy as np
import warp as wp

wp.config.quiet = True

from common import report  # noqa: E402

from warpcage import CageRig, Camera, Deformer, build_cage, demo_mesh, read_ply, splats_from_mesh  # noqa: E402
from warpcage.demo import bend_about_axis  # noqa: E402

FOX = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "fox_cc0.ply"


def ant_problem(resolution: int, device):
    vertices, faces, colors = demo_mesh()
    splats = splats_from_mesh(vertices, faces, n=8000, colors=colors, seed=0)
    cage = build_cage(splats, target_faces=600)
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
    up = (0.0, 1.0, 0.0)
    return splats, cage, bent, up


def fox_problem(resolution: int, device):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the file's 37 +inf opacity logits are clamped, as documented
        splats = read_ply(FOX)
    cage = build_cage(splats, target_faces=1000)
    keep = cage.build_report.inside
    splats = splats.subset(keep)  # the floaters the builder left outside are not part of the object
    lo, hi = splats.bounds()
    height = hi[2] - lo[2]
    # the statue's upper half (head and shoulders) leans forward by 25° about the x axis
    bent = bend_about_axis(
        cage.vertices,
        pivot=[0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2] + 0.55 * height],
        axis=[1, 0, 0],
        along=[0, 0, 1],
        start=0.0,
        end=0.3 * height,
        angle_degrees=25.0,
    )
    up = (0.0, 0.0, 1.0)
    return splats, cage, bent, up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="ant,fox")
    parser.add_argument("--controls", default="dnjf,njf,vertices", help="cage parametrisations to compare")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args()
    rows = []
    for scene in args.scenes.split(","):
        if scene == "fox" and not FOX.is_file():
            print(f"skipping fox: {FOX} is not present")
            continue
        splats, cage, bent, up = (ant_problem if scene == "ant" else fox_problem)(args.resolution, args.device)
        camera = Camera.framing(
            np.concatenate([cage.vertices, bent]),
            up,
            args.resolution,
            args.resolution,
            40.0,
            azimuth_degrees=0.0,
            elevation_degrees=0.0,
            fill=0.9,
        )
        rig = CageRig(splats, cage, outside="rigid", device=args.device)  # bound once, shared by every control
        target = rig.render(camera, rig.deform_on_device(bent)[0]).numpy(depth=False).alpha
        for control in args.controls.split(","):
            result = Deformer(rig, camera, target, control=control).run(args.iterations, patience=0, progress=False)
            m = result.metrics
            rows.append(
                (
                    scene,
                    len(splats),
                    len(cage.vertices),
                    control,
                    m["iterations"],
                    round(m["iou_before"], 4),
                    round(m["iou_after"], 4),
                    round(m["sil_loss_after"], 3),
                    m["cage_self_intersections"],
                    m["flipped_cage_faces"],
                    m["needle_splats"],
                    round(m["seconds_per_iteration"], 3),
                )
            )
            print(rows[-1], flush=True)
    report(
        "Fidelity: silhouette IoU after a known bend, and the cage-control ablation",
        [
            "scene",
            "splats",
            "cage V",
            "control",
            "iters",
            "IoU before",
            "IoU after",
            "L_sil after",
            "cage self-int",
            "flipped faces",
            "needles",
            "s / iter",
        ],
        rows,
        args.device,
        notes=f"{args.resolution}² sketch view, lr 0.002, default LossWeights (α = 10000), no diffusion guidance.",
        append=not args.no_record,
    )


if __name__ == "__main__":
    main()
