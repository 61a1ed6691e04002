"""The ``warpcage`` command line: ``warpcage <command> --help`` describes each command.

Errors print one line (``warpcage: error: ...``) and exit with status 1; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import Callable, Sequence

import numpy as np

from .errors import WarpcageError

__all__ = ["main"]


# ---------------------------------------------------------------------------------------------- helpers
def _load_scene(path: str):
    from .scene_io import load_scene

    return load_scene(path)


def _say(message: str) -> None:
    print(message, flush=True)


# ---------------------------------------------------------------------------------------------- info
def _scene_problems(splats) -> list[str]:
    """Plain-language problems worth a user's attention in a loaded scene."""
    problems = []
    if len(splats) == 0:
        return ["the scene has no splats"]
    opac = splats.opacities
    invisible = int(np.sum(opac < 1.0 / 255.0))
    if invisible:
        problems.append(f"{invisible} splat(s) are invisible (opacity < 1/255)")
    scales = splats.scales.astype(np.float64)
    ratio = scales.max(axis=1) / np.maximum(scales.min(axis=1), 1e-30)
    needles = int(np.sum(ratio > 100.0))
    if needles:
        problems.append(f"{needles} splat(s) are needle-like (largest/smallest scale > 100)")
    lo, hi = splats.bounds()
    diag = float(np.linalg.norm(hi - lo))
    if diag > 0:
        huge = int(np.sum(scales.max(axis=1) > 0.25 * diag))
        if huge:
            problems.append(f"{huge} splat(s) are larger than a quarter of the scene's bounding-box diagonal")
    return problems


def _cmd_info(args: argparse.Namespace) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        splats = _load_scene(args.scene)
    lo, hi = splats.bounds()
    _say(f"scene:        {args.scene}")
    _say(f"splats:       {len(splats)}")
    _say(f"SH degree:    {splats.sh_degree} ({splats.sh.shape[1]} coefficients per channel)")
    if splats.extra:
        _say(f"extra props:  {', '.join(sorted(splats.extra))}")
    if len(splats):
        _say(f"bounds min:   {np.array2string(lo, precision=4)}")
        _say(f"bounds max:   {np.array2string(hi, precision=4)}")
        _say(f"size:         {np.array2string(hi - lo, precision=4)}")
        q = np.percentile(splats.opacities, [0, 5, 50, 95, 100])
        _say("opacity:      min {:.4g}  p5 {:.4g}  median {:.4g}  p95 {:.4g}  max {:.4g}".format(*q))
        q = np.percentile(splats.scales.max(axis=1), [0, 5, 50, 95, 100])
        _say("largest σ:    min {:.4g}  p5 {:.4g}  median {:.4g}  p95 {:.4g}  max {:.4g}".format(*q))
    problems = [str(w.message) for w in caught] + _scene_problems(splats)
    _say("problems:     " + ("none found" if not problems else ""))
    for p in problems:
        _say(f"  - {p}")
    return 0


# ---------------------------------------------------------------------------------------------- from-mesh
def _cmd_from_mesh(args: argparse.Namespace) -> int:
    from .mesh_splats import load_mesh, splats_from_mesh
    from .scene_io import save_scene

    vertices, faces, appearance = load_mesh(args.mesh)
    splats = splats_from_mesh(vertices, faces, n=args.n, seed=args.seed, **appearance)
    save_scene(splats, args.out)
    _say(f"wrote {len(splats)} splats to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- convert
def _cmd_convert(args: argparse.Namespace) -> int:
    from .scene_io import save_scene

    splats = _load_scene(args.scene)
    save_scene(splats, args.out)
    _say(f"wrote {len(splats)} splats to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- camera
_UP_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}


def _cmd_camera(args: argparse.Namespace) -> int:
    from .camera import Camera

    splats = _load_scene(args.scene)
    camera = Camera.framing(splats.means, _UP_AXES[args.up], args.width, args.height, args.fov,
                            azimuth_degrees=args.azimuth, elevation_degrees=args.elevation, fill=args.fill)
    camera.to_json(args.out)
    _say(f"wrote camera {args.width}x{args.height} at {np.array2string(camera.position, precision=4)} "
         f"to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- render
def _parse_rgb(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected R,G,B floats, got {text!r}") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated values, got {text!r}")
    return values  # type: ignore[return-value]


def _cmd_render(args: argparse.Namespace) -> int:
    from .camera import Camera
    from .rasterize import depth_to_unit, render, save_png

    splats = _load_scene(args.scene)
    camera = Camera.from_json(args.camera)
    image = render(splats, camera, device=args.device, background=args.background)
    save_png(image.rgb, args.out)
    _say(f"wrote {args.out} ({camera.width}x{camera.height}, coverage {image.alpha.mean():.3f})")
    if args.alpha:
        save_png(image.alpha, args.alpha)
        _say(f"wrote {args.alpha}")
    if args.depth:
        save_png(depth_to_unit(image.depth, image.alpha), args.depth, bit_depth=16)
        _say(f"wrote {args.depth} (16-bit; near = bright, uncovered = 0)")
    return 0


# ---------------------------------------------------------------------------------------------- cage
def _cmd_cage(args: argparse.Namespace) -> int:
    from .cage_build import build_cage

    splats = _load_scene(args.scene)
    kwargs = {"target_faces": args.faces, "margin": args.margin, "on_failure": "return"}
    if args.resolution:
        kwargs["resolution"] = args.resolution
    cage = build_cage(splats, **kwargs)
    for line in cage.build_log:
        _say(f"  {line}")
    report = cage.build_report if cage.build_report is not None else cage.validate(splats)
    _say(report.summary())
    if not report.ok:
        print(f"warpcage: error: the cage is not usable (see the report above); {args.out} not written",
              file=sys.stderr)
        return 1
    cage.save(args.out)
    _say(f"wrote cage V={len(cage.vertices)} F={len(cage.faces)} to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- silhouette
def _cmd_silhouette(args: argparse.Namespace) -> int:
    from .camera import Camera
    from .rasterize import render
    from .sketch import mask_outline_loops, write_mask_png, write_outline_svg, write_polyline_json

    splats = _load_scene(args.scene)
    camera = Camera.from_json(args.camera)
    alpha = render(splats, camera, device=args.device).alpha
    write_mask_png(alpha, args.out)
    _say(f"wrote silhouette mask {args.out} ({camera.width}x{camera.height})")
    if args.svg or args.json:
        loops = mask_outline_loops(alpha, 0.5, tolerance=args.tolerance)
        if args.svg:
            write_outline_svg(loops, camera.width, camera.height, args.svg, reference_image=args.out)
            _say(f"wrote outline {args.svg} ({len(loops)} loop(s)); edit it and pass it to `warpcage deform --sketch`")
        if args.json:
            write_polyline_json(loops, camera.width, camera.height, args.json)
            _say(f"wrote outline {args.json}")
    return 0


# ---------------------------------------------------------------------------------------------- deform
def _cmd_deform(args: argparse.Namespace) -> int:
    from .cage import Cage
    from .cage_build import build_cage
    from .camera import Camera
    from .optimize import Deformer
    from .outputs import write_deformation_outputs
    from .sketch import load_sketch

    splats = _load_scene(args.scene)
    camera = Camera.from_json(args.camera)
    target = load_sketch(args.sketch, camera.width, camera.height)
    if args.cage:
        cage = Cage.load(args.cage)
        _say(f"cage {args.cage}: V={len(cage.vertices)} F={len(cage.faces)}")
    else:
        _say(f"building a cage around {len(splats)} splats (target {args.faces} faces) ...")
        cage = build_cage(splats, target_faces=args.faces)
        _say(f"cage: V={len(cage.vertices)} F={len(cage.faces)}")
    extra_loss = None
    if args.reference_model or args.sds_model:
        from .guidance import prepare_guidance
        from .rasterize import save_png

        guidance = prepare_guidance(splats, cage, camera, target, reference_model=args.reference_model,
                                    sds_model=args.sds_model, sds_views=args.sds_views, sds_weight=args.sds_weight,
                                    iterations=args.iterations, device=args.device)
        for message in guidance.messages:
            _say(message)
        target, extra_loss = guidance.target, guidance.extra_loss
        if guidance.reference is not None and guidance.reference.generated:
            save_png(guidance.reference.image, os.path.join(args.out, "reference.png"))
    else:
        _say("diffusion guidance off (no --reference-model / --sds-model): the sketch is the target")
    deformer = Deformer(splats, cage, camera, target, mode=args.mode, kind=args.kind, lr=args.lr,
                        outside=args.outside, device=args.device, extra_loss=extra_loss,
                        max_anisotropy=args.max_anisotropy)
    _say(f"optimising {args.mode} for up to {args.iterations} iterations on {deformer.device.alias} "
         f"({deformer.cage_map.report.summary()})")
    result = deformer.run(args.iterations, patience=args.patience, progress=not args.quiet)
    paths = write_deformation_outputs(args.out, result, splats, camera, target, device=args.device)
    m = result.metrics
    _say(f"IoU {m['iou_before']:.4f} -> {m['iou_after']:.4f}, silhouette loss {m['sil_loss_before']:.4g} -> "
         f"{m['sil_loss_after']:.4g}, {m['iterations']} iterations in {m['seconds']:.1f} s")
    _say(f"wrote {len(paths)} files to {os.path.abspath(args.out)}")
    return 0


# ---------------------------------------------------------------------------------------------- animate
def _cmd_animate(args: argparse.Namespace) -> int:
    from .animation import Animation, load_keyframes
    from .cage import Cage
    from .cage_build import build_cage

    splats = _load_scene(args.scene)
    keys, settings = load_keyframes(args.keyframes)
    fps = args.fps if args.fps is not None else settings["fps"]
    rest_frame = None if args.no_rest_frame else settings["rest_frame"]
    cage = Cage.load(args.cage) if args.cage else build_cage(splats, target_faces=args.faces)
    _say(f"{len(keys)} keyframe(s) at {[k.frame for k in keys]}, rest frame {rest_frame}, cage V={len(cage.vertices)}")
    animation = Animation.from_keyframes(splats, cage, keys, rest_frame=rest_frame, warm_start=not args.from_rest,
                                         mode=args.mode, iterations=args.iterations, device=args.device,
                                         progress=not args.quiet)
    for frame, result in sorted(animation.results.items()):
        _say(f"key {frame:g}: IoU {result.metrics['iou_before']:.4f} -> {result.metrics['iou_after']:.4f}")
    codes = animation.export_usd(args.out, fps=fps, interpolation=args.interp, ply_sequence=args.ply_sequence)
    _say(f"wrote {len(codes)} frames ({codes[0]:g}..{codes[-1]:g} at {fps:g} fps, {args.interp} in-betweens) to "
         f"{args.out}" + (f" and PLY frames to {args.ply_sequence}" if args.ply_sequence else ""))
    return 0


# ---------------------------------------------------------------------------------------------- validate
def _cmd_validate(args: argparse.Namespace) -> int:
    from .usd_io import validate_usd

    report = validate_usd(args.file, builtin=not args.no_builtin)
    _say(report.format())
    return 0 if report.ok else 1


# ---------------------------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(args.out, n_splats=args.n, iterations=args.iterations, resolution=args.resolution,
             mode=args.mode, device=args.device)
    _say(f"open {os.path.join(os.path.abspath(args.out), 'overlay.png')} to compare before | after with the target")
    return 0


# ---------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``warpcage`` command (one subparser per command)."""
    parser = argparse.ArgumentParser(
        prog="warpcage",
        description="Sketch-guided cage-based deformation of 3D Gaussian splats (NVIDIA Warp, OpenUSD).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors and Warp's log")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def add(name: str, handler: Callable[[argparse.Namespace], int], help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=handler)
        return p

    p = add("info", _cmd_info, "print a scene's size, SH degree, bounds, statistics and problems found")
    p.add_argument("scene", help="scene file (.ply, .splat, .usd/.usda/.usdc/.usdz)")

    p = add("from-mesh", _cmd_from_mesh, "sample flat Gaussians on a triangle mesh and write them as a scene")
    p.add_argument("mesh", help="mesh file (PLY, OBJ, OFF, STL, GLB, ...); vertex colours or a texture are used")
    p.add_argument("--out", required=True, help="output scene (.ply, .splat or USD)")
    p.add_argument("-n", type=int, default=20000, help="number of splats (default 20000)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")

    p = add("convert", _cmd_convert, "convert a scene between PLY, .splat and USD (chosen by the extensions)")
    p.add_argument("scene", help="input scene")
    p.add_argument("--out", required=True, help="output scene (.ply, .splat, .usd/.usda/.usdc/.usdz)")

    p = add("camera", _cmd_camera, "write a camera JSON that frames a scene from a chosen direction")
    p.add_argument("scene", help="scene file")
    p.add_argument("--out", required=True, help="camera JSON to write")
    p.add_argument("--up", choices=sorted(_UP_AXES), default="z", help="world up axis of the scene (default z)")
    p.add_argument("--azimuth", type=float, default=0.0, help="degrees around the up axis (default 0)")
    p.add_argument("--elevation", type=float, default=15.0, help="degrees above the horizontal (default 15)")
    p.add_argument("--width", type=int, default=512, help="image width in pixels (default 512)")
    p.add_argument("--height", type=int, default=512, help="image height in pixels (default 512)")
    p.add_argument("--fov", type=float, default=45.0, help="vertical field of view in degrees (default 45)")
    p.add_argument("--fill", type=float, default=0.8, help="fraction of the image the scene spans (default 0.8)")

    p = add("render", _cmd_render, "render a scene from a camera to PNG (colour, and optionally alpha and depth)")
    p.add_argument("scene", help="scene file")
    p.add_argument("--camera", required=True, help="camera JSON (OpenCV convention)")
    p.add_argument("--out", required=True, help="colour PNG to write")
    p.add_argument("--alpha", help="also write the coverage as a grey PNG")
    p.add_argument("--depth", help="also write depth as a 16-bit PNG (near = bright)")
    p.add_argument("--background", type=_parse_rgb, default=(0.0, 0.0, 0.0), help="R,G,B in [0,1] (default 0,0,0)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")

    p = add("cage", _cmd_cage, "build a watertight cage around a scene, print its report, write it")
    p.add_argument("scene", help="scene file")
    p.add_argument("--out", required=True, help="cage mesh to write (.obj, .ply, .off)")
    p.add_argument("--faces", type=int, default=1000, help="target face count (default 1000)")
    p.add_argument("--margin", type=float, default=None, help="offset from the splats, world units (default: auto)")
    p.add_argument("--resolution", type=int, default=None, help="grid cells along the longest side")

    p = add("silhouette", _cmd_silhouette,
            "write a scene's current silhouette from a camera as a mask PNG (and an editable SVG / JSON outline)")
    p.add_argument("scene", help="scene file")
    p.add_argument("--camera", required=True, help="camera JSON")
    p.add_argument("--out", required=True, help="mask PNG to write")
    p.add_argument("--svg", help="also write the outline as SVG paths (edit in Inkscape, Illustrator, ...)")
    p.add_argument("--json", help="also write the outline as polyline JSON")
    p.add_argument("--tolerance", type=float, default=0.25, help="outline simplification in pixels (default 0.25)")
    p.add_argument("--device", default=None, help="Warp device")

    p = add("deform", _cmd_deform, "deform a scene so its silhouette from a camera matches a sketch")
    p.add_argument("scene", help="scene file")
    p.add_argument("--camera", required=True, help="camera JSON of the sketch view")
    p.add_argument("--sketch", required=True, help="target silhouette: mask PNG, outline drawing, polyline JSON or SVG")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--cage", help="cage mesh (default: built automatically)")
    p.add_argument("--faces", type=int, default=1000, help="target faces of an automatic cage (default 1000)")
    p.add_argument("--mode", choices=["dnjf", "njf", "vertices"], default="dnjf",
                   help="cage parametrisation (default dnjf, the paper's decomposed NJF)")
    p.add_argument("--kind", choices=["green", "mvc"], default="green", help="cage coordinates (default green)")
    p.add_argument("--iterations", type=int, default=2000, help="most Adam iterations (default 2000)")
    p.add_argument("--patience", type=int, default=200, help="stop after this many iterations without progress")
    p.add_argument("--lr", type=float, default=0.002, help="Adam learning rate (default 0.002)")
    p.add_argument("--outside", choices=["error", "rigid", "drop"], default="rigid",
                   help="splats outside the cage: error, follow the nearest face rigidly, or drop (default rigid)")
    p.add_argument("--max-anisotropy", type=float, default=None,
                   help="needle guard: bound each splat's max/min scale ratio to this factor over its rest ratio")
    p.add_argument("--reference-model", help="ControlNet img2img model directory (docs/GUIDANCE.md): its deformed "
                   "reference image's silhouette becomes the target")
    p.add_argument("--sds-model", help="Zero123 model directory for 3D-aware score distillation on random views")
    p.add_argument("--sds-views", type=int, default=4, help="random SDS views per iteration (default 4, as the paper)")
    p.add_argument("--sds-weight", type=float, default=10000.0, help="weight of the SDS term (default 10000)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = add("animate", _cmd_animate, "optimise keyframe sketches and export the interpolated animation as USD")
    p.add_argument("scene", help="scene file")
    p.add_argument("--keyframes", required=True, help='keyframe JSON: {"fps", "rest_frame", "keys": [{"frame", '
                   '"camera", "sketch"}]}')
    p.add_argument("--out", required=True, help="animated USD stage (.usda, .usdc, .usdz)")
    p.add_argument("--fps", type=float, default=None, help="time codes per second (default: the JSON's, else 24)")
    p.add_argument("--interp", choices=["jacobian", "linear"], default="jacobian",
                   help="in-betweens: per-face rotation/stretch + Poisson solve, or linear vertices")
    p.add_argument("--ply-sequence", help="also write one PLY per frame into this folder")
    p.add_argument("--cage", help="cage mesh (default: built automatically)")
    p.add_argument("--faces", type=int, default=1000, help="target faces of an automatic cage (default 1000)")
    p.add_argument("--mode", choices=["dnjf", "njf", "vertices"], default="dnjf", help="cage parametrisation")
    p.add_argument("--iterations", type=int, default=2000, help="most Adam iterations per key (default 2000)")
    p.add_argument("--from-rest", action="store_true", help="optimise every key from the rest cage (no warm start)")
    p.add_argument("--no-rest-frame", action="store_true", help="do not hold the JSON's rest frame at the rest pose")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = add("validate", _cmd_validate, "validate a USD file: OpenUSD's validators plus warpcage's particle-field checks")
    p.add_argument("file", help="USD file (.usd, .usda, .usdc, .usdz)")
    p.add_argument("--no-builtin", action="store_true", help="run only warpcage's own checks")

    p = add("demo", _cmd_demo, "run warpcage on the embedded default scene (pyvista's ant) and write the results")
    p.add_argument("--out", default="warpcage_demo", help="output folder (default ./warpcage_demo)")
    p.add_argument("-n", type=int, default=8000, help="number of splats in the demo scene (default 8000)")
    p.add_argument("--iterations", type=int, default=250, help="most Adam iterations (default 250)")
    p.add_argument("--resolution", type=int, default=128, help="sketch image size in pixels (default 128)")
    p.add_argument("--mode", choices=["dnjf", "njf", "vertices"], default="dnjf", help="cage parametrisation")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``warpcage`` console script; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    import warp as wp

    if not args.debug:
        wp.config.quiet = True  # no kernel-cache chatter on the command line; --debug shows it
    try:
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # output piped into `head` and closed early: not an error of ours
        sys.stderr.close()
        return 0
    except (WarpcageError, OSError) as exc:
        if args.debug:
            raise
        print(f"warpcage: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("warpcage: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
