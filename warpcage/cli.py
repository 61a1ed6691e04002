"""The ``warpcage`` command line: ``warpcage <command> --help`` describes each command.

Errors print one line (``warpcage: error: ...``) and exit with status 1; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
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


# ---------------------------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from .mesh_splats import demo_mesh, splats_from_mesh
    from .scene_io import save_scene

    start = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    vertices, faces, colors = demo_mesh()
    splats = splats_from_mesh(vertices, faces, n=args.n, colors=colors, seed=0)
    scene_path = os.path.join(args.out, "scene.ply")
    save_scene(splats, scene_path)
    _say(f"demo scene: {len(splats)} splats from pyvista's bundled ant mesh -> {scene_path}")
    _say(f"done in {time.perf_counter() - start:.1f} s; outputs are in {os.path.abspath(args.out)}")
    return 0


# ---------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``warpcage`` command (one subparser per command)."""
    parser = argparse.ArgumentParser(
        prog="warpcage",
        description="Sketch-guided cage-based deformation of 3D Gaussian splats (NVIDIA Warp, OpenUSD).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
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

    p = add("demo", _cmd_demo, "run warpcage on the embedded default scene (pyvista's ant) and write the results")
    p.add_argument("--out", default="warpcage_demo", help="output folder (default ./warpcage_demo)")
    p.add_argument("-n", type=int, default=12000, help="number of splats in the demo scene (default 12000)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``warpcage`` console script; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
