"""The ``warpcage`` command line: ``warpcage <command> --help`` describes each command.

Every failure prints one line, ``warpcage: error: FILE: what is wrong``, and exits with status 1 (``--debug``
shows the traceback and Warp's log); warnings print as ``warpcage: warning: FILE: ...`` lines. Before any work a
command checks its outputs: none may be (or link to) an input, and each must be writable. ``--confine DIR`` keeps
every file read (the arguments and what they refer to: USD layers, keyframe sketches) inside ``DIR``;
``--limit NAME=N`` raises a bound of :mod:`warpcage.limits`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import warnings
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence, cast, get_args

import numpy as np

from .atomic_file import check_outputs, check_writable_folder, recover_output_folder
from .cage_control import ControlMode
from .camera import UP_AXES
from .errors import CageError, OutputError, WarpcageError, WarpcageNotice, failure_line, one_line
from .executors import EXECUTORS
from .formats import format_for, input_files
from .limits import LIMITS, check_limit, set_limits

__all__ = ["main", "build_parser"]


# ---------------------------------------------------------------------------------------------- helpers
def _say(message: str) -> None:
    print(message, flush=True)


def _inputs(args: argparse.Namespace, *paths: str | None) -> list[str]:
    """The command's input files, each checked against ``--confine``; Nones dropped. An input whose format
    composes other files (USD) adds every one of them (so no output overwrites a sublayer or a referenced asset)."""
    return input_files(paths, confine=args.confine)


def _load_scene(args: argparse.Namespace, path: str):
    from .scene_io import load_scene

    return load_scene(path, confine=args.confine)


def _load_cage(args: argparse.Namespace, path: str):
    from .cage import Cage

    return Cage.load(path, confine=args.confine)


def _device(name: str | None) -> str | None:
    """Check a ``--device`` string against the devices this machine has (one-line error otherwise)."""
    if name is None:
        return None
    import warp as wp

    try:
        return wp.get_device(name).alias
    except Exception:  # noqa: BLE001 - Warp raises ValueError/RuntimeError for unknown or absent devices
        available = ", ".join(d.alias for d in wp.get_devices())
        raise WarpcageError(f"--device {name!r} is not a device of this machine (available: {available})") from None


def _positive_int(limit_name: str | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text.strip()) if text.strip().isascii() else None
        except ValueError:
            value = None
        if value is None or value <= 0:
            raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
        if limit_name is not None and value > getattr(LIMITS, limit_name):
            raise argparse.ArgumentTypeError(
                f"{value:,} is above the limit {limit_name}="
                f"{getattr(LIMITS, limit_name):,} (raise it with --limit "
                f"{limit_name}=N)"
            )
        return value

    return parse


def _float_in(low: float, high: float, *, low_open: bool = True, high_open: bool = False) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text) if text.strip().isascii() else math.nan
        except ValueError:
            value = math.nan
        ok = (
            math.isfinite(value)
            and (value > low if low_open else value >= low)
            and (value < high if high_open else value <= high)
        )
        if not ok:
            lo_b, hi_b = ("(" if low_open else "["), (")" if high_open else "]")
            raise argparse.ArgumentTypeError(f"expected a number in {lo_b}{low:g}, {high:g}{hi_b}, got {text!r}")
        return value

    return parse


_POSITIVE = _float_in(0.0, math.inf, high_open=True)
#: ``--proxy`` → the ``Deformer(proxy=...)`` value.
_PROXY_CHOICES: dict[str, bool | None] = {"auto": None, "on": True, "off": False}
#: The cage parametrisations (``warpcage.cage_control.ControlMode``; spelled out to keep ``--help`` fast).
_CONTROLS = list(get_args(ControlMode))


def _limit_setting(text: str) -> tuple[str, int]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=N, got {text!r}")
    return name.strip(), _positive_int()(value)


def _check_outputs(outputs: Mapping[str, str | None], inputs: Iterable[str]) -> None:
    """Refuse outputs that are inputs or cannot be written, before any work; then clean what killed runs left
    in the output folders (stale temporaries, half-moved output folders)."""
    check_outputs(outputs, inputs)
    for folder in sorted({os.path.dirname(os.path.abspath(p)) for p in outputs.values() if p is not None}):
        for line in recover_output_folder(folder):
            _say(line)


def _folder_outputs(folder: str, names: Iterable[str]) -> dict[str, str]:
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise OutputError("is a file, not a folder (--out names the output folder)", path=folder)
    return {name: os.path.join(folder, name) for name in names}


# ---------------------------------------------------------------------------------------------- info
def _scene_problems(splats) -> list[str]:
    """Plain-language problems worth a user's attention in a loaded scene.

    Flat discs (one tiny scale) are normal in 3DGS captures and not reported; a *needle* here is a splat whose
    largest scale exceeds its middle one 100-fold (a line, not a disc).
    """
    problems = []
    if len(splats) == 0:
        return ["the scene has no splats"]
    opac = splats.opacities
    invisible = int(np.sum(opac < 1.0 / 255.0))
    if invisible:
        problems.append(f"{invisible} splat(s) are invisible (opacity < 1/255)")
    scales = np.sort(splats.scales.astype(np.float64), axis=1)
    needles = int(np.sum(scales[:, 2] > 100.0 * np.maximum(scales[:, 1], 1e-30)))
    if needles:
        problems.append(f"{needles} splat(s) are needles (largest scale > 100 × the middle one)")
    lo, hi = splats.bounds()
    diag = float(np.linalg.norm(hi - lo))
    if diag > 0:
        huge = int(np.sum(scales[:, 2] > 0.25 * diag))
        if huge:
            problems.append(f"{huge} splat(s) are larger than a quarter of the scene's bounding-box diagonal")
    return problems


def _effective_sh_degree(splats) -> int:
    """The highest SH band with a non-zero coefficient in any splat (0 when only the DC term is used)."""
    for degree in range(splats.sh_degree, 0, -1):
        if np.any(splats.sh[:, degree * degree : (degree + 1) ** 2] != 0.0):
            return degree
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    _inputs(args, args.scene)
    from .scene_io import reading_notes

    with warnings.catch_warnings(record=True) as caught, reading_notes() as notes:
        warnings.simplefilter("always")
        splats = _load_scene(args, args.scene)
    lo, hi = splats.bounds()
    _say(f"scene:        {args.scene}")
    _say(f"splats:       {len(splats)}")
    effective = _effective_sh_degree(splats)
    _say(
        f"SH degree:    {splats.sh_degree} ({splats.sh.shape[1]} coefficients per channel)"
        + ("" if effective == splats.sh_degree else f", {effective} effective (higher bands all zero)")
    )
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
    for note in notes:
        _say(f"note:         {note}")
    problems = [one_line(str(w.message)) for w in caught] + _scene_problems(splats)
    _say("problems:     " + ("none found" if not problems else ""))
    for p in problems:
        _say(f"  - {p}")
    return 0


# ---------------------------------------------------------------------------------------------- from-mesh
def _cmd_from_mesh(args: argparse.Namespace) -> int:
    from .mesh_splats import load_mesh, splats_from_mesh
    from .scene_io import save_scene

    _check_outputs({"--out": args.out}, _inputs(args, args.mesh))
    vertices, faces, appearance = load_mesh(args.mesh, confine=args.confine)
    splats = splats_from_mesh(vertices, faces, n=args.n, seed=args.seed, **cast(dict[str, Any], appearance))
    save_scene(splats, args.out)
    _say(f"wrote {len(splats)} splats to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- convert
def _cmd_convert(args: argparse.Namespace) -> int:
    from .scene_io import save_scene

    _check_outputs({"--out": args.out}, _inputs(args, args.scene))
    splats = _load_scene(args, args.scene)
    save_scene(splats, args.out, up=args.up)
    _say(f"wrote {len(splats)} splats to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- camera


def _attach_axis_values(argv: list[str]) -> list[str]:
    """``--up -y`` → ``--up=-y``: argparse would read a value that starts with ``-`` as the next option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] == "--up" and i + 1 < len(argv) and argv[i + 1] in UP_AXES:
            out.append(f"--up={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _cmd_camera(args: argparse.Namespace) -> int:
    from .camera import Camera

    _check_outputs({"--out": args.out}, _inputs(args, args.scene))
    check_limit(args.width * args.height, "max_image_pixels", "camera pixels (--width × --height)")
    splats = _load_scene(args, args.scene)
    camera = Camera.framing(
        splats.means,
        UP_AXES[args.up],
        args.width,
        args.height,
        args.fov,
        azimuth_degrees=args.azimuth,
        elevation_degrees=args.elevation,
        fill=args.fill,
    )
    camera.to_json(args.out)
    _say(f"wrote camera {args.width}x{args.height} at {np.array2string(camera.position, precision=4)} to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- render
def _parse_rgb(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected R,G,B floats, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three comma-separated finite values, got {text!r}")
    return values


def _cmd_render(args: argparse.Namespace) -> int:
    from .camera import Camera
    from .images import depth_to_unit, write_png
    from .rendering import render

    inputs = _inputs(args, args.scene, args.camera)
    _check_outputs({"--out": args.out, "--alpha": args.alpha, "--depth": args.depth}, inputs)
    device = _device(args.device)
    camera = Camera.from_json(args.camera, confine=args.confine)
    splats = _load_scene(args, args.scene)
    image = render(splats, camera, device=device, background=args.background)
    write_png(image.rgb, args.out)
    _say(f"wrote {args.out} ({camera.width}x{camera.height}, coverage {image.alpha.mean():.3f})")
    if args.alpha:
        write_png(image.alpha, args.alpha)
        _say(f"wrote {args.alpha}")
    if args.depth:
        write_png(depth_to_unit(cast(np.ndarray, image.depth), image.alpha), args.depth, bit_depth=16)
        _say(f"wrote {args.depth} (16-bit; near = bright, uncovered = 0)")
    return 0


# ---------------------------------------------------------------------------------------------- cage
def _cmd_cage(args: argparse.Namespace) -> int:
    from .cage_build import build_cage

    _check_outputs({"--out": args.out}, _inputs(args, args.scene, args.select))
    splats = _load_scene(args, args.scene)
    selection = _load_selection(args, splats)
    if selection is not None:
        _say(f"cage around the {selection.count:,} selected of {len(splats):,} splats")
        splats = splats.subset(selection.mask)
    kwargs = {"target_faces": args.faces, "margin": args.margin, "on_failure": "return"}
    if args.resolution:
        kwargs["resolution"] = args.resolution
    cage = build_cage(splats, **kwargs)
    for line in cage.build_log:
        _say(f"  {line}")
    report = cage.build_report if cage.build_report is not None else cage.validate(splats)
    _say(report.summary())
    if not report.ok:
        raise WarpcageError(f"the cage is not usable (see the report above); {args.out} not written", path=args.scene)
    cage.save(args.out)
    _say(f"wrote cage V={len(cage.vertices)} F={len(cage.faces)} to {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- select
def _load_selection(args: argparse.Namespace, splats):
    """The ``--select`` file checked against the scene, or None."""
    if not getattr(args, "select", None):
        return None
    from .selection import Selection

    selection = Selection.load(args.select, confine=args.confine)
    selection.check_scene(splats, path=args.select)
    return selection


def _cmd_select(args: argparse.Namespace) -> int:
    from .camera import Camera
    from .selection import select_box, select_lasso
    from .sketch import load_sketch

    if (args.box is None) == (args.lasso is None):
        raise WarpcageError("give exactly one of --box and --lasso")
    if args.lasso is not None and args.camera is None:
        raise WarpcageError("--lasso needs --camera (the view the lasso is drawn in)")
    _check_outputs({"--out": args.out}, _inputs(args, args.scene, args.lasso, args.camera))
    splats = _load_scene(args, args.scene)
    if args.box is not None:
        selection = select_box(splats, args.box[:3], args.box[3:])
    else:
        camera = Camera.from_json(args.camera, confine=args.confine)
        region = load_sketch(args.lasso, camera.width, camera.height, confine=args.confine)
        selection = select_lasso(splats, camera, region, front_only=args.front, device=_device(args.device))
    if not selection.count:
        raise WarpcageError("the selection is empty: nothing of the scene lies in it", path=args.scene)
    selection.save(args.out)
    _say(f"selected {selection.count:,} of {len(splats):,} splats; wrote {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- silhouette
def _cmd_silhouette(args: argparse.Namespace) -> int:
    from .camera import Camera
    from .images import write_png
    from .rendering import render
    from .sketch import mask_outline_loops, write_outline_svg, write_polyline_json

    inputs = _inputs(args, args.scene, args.camera)
    _check_outputs({"--out": args.out, "--svg": args.svg, "--json": args.json}, inputs)
    device = _device(args.device)
    camera = Camera.from_json(args.camera, confine=args.confine)
    splats = _load_scene(args, args.scene)
    alpha = render(splats, camera, device=device).alpha
    write_png(alpha, args.out)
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


# ---------------------------------------------------------------------------------------------- binding
def _solve_options(args: argparse.Namespace, pinned=None):
    """The :class:`~warpcage.solve.SolveOptions` of the binding options (``_add_binding_options``), ``--iterations``
    and the ``--pin-box`` vertices ``pinned``: the one reading of those flags, for the rig and for key tasks."""
    from .solve import SolveOptions

    return SolveOptions(
        control=args.control,
        iterations=args.iterations,
        kind=args.kind,
        outside=args.outside,
        coordinates=args.coordinates,
        memory_budget_bytes=None if args.memory_budget is None else int(args.memory_budget * 2**30),
        proxy=_PROXY_CHOICES[args.proxy],
        pinned=None if pinned is None else tuple(int(i) for i in pinned),
    )


def _bind(args: argparse.Namespace, splats, cage, device):
    """The CageRig of ``--kind``, ``--outside``, ``--coordinates`` and ``--memory-budget``."""
    from .rig import CageRig

    kind, outside, coordinates, budget = _solve_options(args).binding()
    return CageRig(
        splats,
        cage,
        kind=kind,
        outside=outside,
        coordinates=coordinates,
        memory_budget_bytes=budget,
        device=device,
    )


def _pinned_vertices(args: argparse.Namespace, cage):
    """Indices of the cage vertices inside ``--pin-box`` (said in one line), or None without the flag."""
    if getattr(args, "pin_box", None) is None:
        return None
    try:
        pinned = cage.vertices_in_box(args.pin_box)
    except CageError as exc:
        raise CageError(f"--pin-box: {exc}") from None
    _say(f"pinning {len(pinned)} of {len(cage.vertices)} cage vertices inside --pin-box")
    return pinned


def _say_proxy(deformer) -> None:
    proxy = deformer.proxy
    if proxy is not None:
        _say(
            f"proxy: {proxy.num_splats:,} of {len(deformer.rig.rest):,} splats keep the sketch view's silhouette "
            f"(rest IoU {proxy.rest_iou:.3f}, inflated {proxy.inflation:g}x); the result deforms all of them "
            "(--proxy off iterates on all)"
        )


# ---------------------------------------------------------------------------------------------- deform
def _cmd_deform(args: argparse.Namespace) -> int:
    from .cage_build import build_cage
    from .camera import Camera
    from .optimize import Deformer
    from .outputs import OPTIONAL_OUTPUT_FILES, OUTPUT_FILES, write_deformation_outputs
    from .sketch import load_sketch

    inputs = _inputs(
        args, args.scene, args.camera, args.sketch, args.cage, args.select, args.reference_model, args.sds_model
    )
    _check_outputs(_folder_outputs(args.out, [*OUTPUT_FILES, *OPTIONAL_OUTPUT_FILES]), inputs)
    device = _device(args.device)
    camera = Camera.from_json(args.camera, confine=args.confine)
    target = load_sketch(args.sketch, camera.width, camera.height, confine=args.confine)
    splats = _load_scene(args, args.scene)
    selection = _load_selection(args, splats)
    if selection is not None and args.outside == "auto":
        args.outside = "static"  # a selection deforms part of the scene: the rest stays where it is
    if args.cage:
        cage = _load_cage(args, args.cage)
        _say(f"cage {args.cage}: V={len(cage.vertices)} F={len(cage.faces)}")
    else:
        around = splats if selection is None else splats.subset(selection.mask)
        _say(f"building a cage around {len(around)} splats (target {args.faces} faces) ...")
        cage = build_cage(around, target_faces=args.faces)
        _say(f"cage: V={len(cage.vertices)} F={len(cage.faces)}")
    rig = _bind(args, splats, cage, device)
    pinned = _pinned_vertices(args, cage)
    loss_terms = []
    extra_files = {}
    if args.reference_model or args.sds_model:
        from .guidance import prepare_guidance
        from .images import write_png

        guidance = prepare_guidance(
            rig,
            camera,
            target,
            reference_model=args.reference_model,
            sds_model=args.sds_model,
            sds_views=args.sds_views,
            sds_weight=args.sds_weight,
            iterations=args.iterations,
        )
        for message in guidance.messages:
            _say(message)
        target = guidance.target
        loss_terms = [guidance.sds_loss] if guidance.sds_loss is not None else []
        if guidance.reference is not None and guidance.reference.generated:
            reference_image = guidance.reference.image
            extra_files["reference.png"] = lambda path: write_png(reference_image, path)
    else:
        _say("diffusion guidance off (no --reference-model / --sds-model): the sketch is the target")
    deformer = Deformer(
        rig,
        camera,
        target,
        control=args.control,
        lr=args.lr,
        loss_terms=loss_terms,
        max_anisotropy=args.max_anisotropy,
        proxy=_PROXY_CHOICES[args.proxy],
        pinned=pinned,
    )
    _say_proxy(deformer)
    _say(
        f"optimising {args.control} for up to {args.iterations} iterations on {deformer.device.alias} "
        f"({rig.coordinates} {rig.kind} coordinates; {rig.report.summary()})"
    )
    result = deformer.run(args.iterations, patience=args.patience, progress=not args.quiet)
    selected = {} if selection is None else {"splats_selected": selection.count}
    paths = write_deformation_outputs(
        args.out, result, camera, target, up=args.up or "y", extra_files=extra_files, extra_metrics=selected
    )
    m = result.metrics
    _say(
        f"IoU {m['iou_before']:.4f} -> {m['iou_after']:.4f}, silhouette loss {m['sil_loss_before']:.4g} -> "
        f"{m['sil_loss_after']:.4g}, {m['iterations']} iterations in {m['seconds']:.1f} s"
    )
    _say(f"wrote {len(paths)} files to {os.path.abspath(args.out)}")
    return 0


# ---------------------------------------------------------------------------------------------- animate
def _check_ray_address(args: argparse.Namespace) -> None:
    """``--ray-address`` means nothing without ``--executor ray``: refuse it before any work."""
    if args.ray_address is not None and args.executor != "ray":
        raise WarpcageError(f"--ray-address needs --executor ray (got --executor {args.executor or 'none'})")


def _cmd_animate(args: argparse.Namespace) -> int:
    from .animation import Animation, load_keyframes
    from .cage_build import build_cage

    _check_ray_address(args)
    inputs = _inputs(args, args.scene, args.keyframes, args.cage, args.select)
    outputs = {"--out": args.out}
    if args.ply_sequence:
        if os.path.exists(args.ply_sequence) and not os.path.isdir(args.ply_sequence):
            raise OutputError("is a file, not a folder (--ply-sequence names a folder)", path=args.ply_sequence)
        check_writable_folder(args.ply_sequence)
    if args.executor is not None:
        check_writable_folder(_keys_dir(args))
    _check_outputs(outputs, inputs)
    device = _device(args.device)
    keys, settings = load_keyframes(args.keyframes, confine=args.confine)
    splats = _load_scene(args, args.scene)
    fps = args.fps if args.fps is not None else settings["fps"]
    rest_frame = None if args.no_rest_frame else settings["rest_frame"]
    selection = _load_selection(args, splats)
    if selection is not None and args.outside == "auto":
        args.outside = "static"  # a selection animates part of the scene: the rest stays where it is
    around = splats if selection is None else splats.subset(selection.mask)
    cage = _load_cage(args, args.cage) if args.cage else build_cage(around, target_faces=args.faces)
    _say(f"{len(keys)} keyframe(s) at {[k.frame for k in keys]}, rest frame {rest_frame}, cage V={len(cage.vertices)}")
    rig = _bind(args, splats, cage, device)
    if args.executor is not None:  # each key a resumable task from the rest cage (warpcage.batch)
        animation = _solve_keys_on_executor(args, rig, keys, rest_frame, _pinned_vertices(args, cage))
    else:
        animation = Animation.from_keyframes(
            rig,
            keys,
            rest_frame=rest_frame,
            warm_start=not args.from_rest,
            control=args.control,
            iterations=args.iterations,
            proxy=_PROXY_CHOICES[args.proxy],
            pinned=_pinned_vertices(args, cage),
            progress=not args.quiet,
        )
    for frame, result in sorted(animation.results.items()):
        _say(f"key {frame:g}: IoU {result.metrics['iou_before']:.4f} -> {result.metrics['iou_after']:.4f}")
    codes = animation.export_usd(
        args.out, fps=fps, interpolation=args.interp, ply_sequence=args.ply_sequence, up_axis=args.up or "y"
    )
    _say(
        f"wrote {len(codes)} frames ({codes[0]:g}..{codes[-1]:g} at {fps:g} fps, {args.interp} in-betweens) to "
        f"{args.out}" + (f" and PLY frames to {args.ply_sequence}" if args.ply_sequence else "")
    )
    return 0


def _keys_dir(args: argparse.Namespace) -> str:
    """``animate --executor``'s folder of finished keys: ``--keys-dir``, or OUT without extension + ``_keys``."""
    return args.keys_dir or os.path.splitext(args.out)[0] + "_keys"


def _solve_keys_on_executor(args: argparse.Namespace, rig, keys, rest_frame, pinned):
    """``animate --executor``: every key a task from the rest cage, kept in ``--keys-dir`` (warpcage.batch)."""
    from .batch import solve_keyframes
    from .executors import make_executor
    from .solve import KeyStore

    keys_dir = _keys_dir(args)
    if not args.from_rest:
        _say(f"--executor {args.executor}: every key is solved from the rest cage (as with --from-rest)")
    options = _solve_options(args, pinned)
    executor = make_executor(args.executor, address=args.ray_address)
    return solve_keyframes(
        rig, keys, options, executor, KeyStore(keys_dir), rest_frame=rest_frame, progress=not args.quiet, say=_say
    )


# ---------------------------------------------------------------------------------------------- batch
def _cmd_batch(args: argparse.Namespace) -> int:
    import shlex

    from .batch import read_jobs, run_batch, task_commands
    from .executors import make_executor

    _check_ray_address(args)
    _inputs(args, args.jobs)
    jobs = read_jobs(args.jobs, confine=args.confine)
    if args.tasks:  # a render farm's submission: one solve-key per key, then the dependent merge
        extra = ["--confine", os.path.abspath(args.confine)] if args.confine else []
        extra += ["--device", args.device] if args.device else []
        for name, value in args.limit:
            extra += ["--limit", f"{name}={value}"]
        for command in task_commands(jobs, extra=extra):
            _say(shlex.join(command))
        return 0
    device = _device(args.device)
    executor = None
    if not args.merge_only:
        executor = make_executor(args.executor, retries=args.retries, device=device, address=args.ray_address)
    run_batch(jobs, executor, device=device, solve=not args.merge_only, progress=not args.quiet, say=_say)
    return 0


def _cmd_solve_key(args: argparse.Namespace) -> int:
    from .batch import read_jobs, solve_task

    _inputs(args, args.jobs)
    jobs = read_jobs(args.jobs, confine=args.confine)
    solve_task(jobs, args.shot, args.key, device=_device(args.device), say=_say)
    return 0


# ---------------------------------------------------------------------------------------------- validate
def _cmd_validate(args: argparse.Namespace) -> int:
    _inputs(args, args.file)
    validate = format_for(args.file, needs="validate")
    report = validate(args.file, builtin=not args.no_builtin, confine=args.confine)
    _say(report.format())
    return 0 if report.ok else 1


# ---------------------------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    _folder_outputs(args.out, [])
    device = _device(args.device)
    run_demo(
        args.out,
        scene=args.scene,
        n_splats=args.n,
        iterations=args.iterations,
        resolution=args.resolution,
        control=args.control,
        device=device,
    )
    _say(f"open {os.path.join(os.path.abspath(args.out), 'overlay.png')} to compare before | after with the target")
    return 0


# ---------------------------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``warpcage: error: ...`` and exit status 2, no usage dump."""

    def error(self, message: str):
        command = self.prog.removeprefix("warpcage").strip()
        self.exit(
            2, f"warpcage: error: {command + ': ' if command else ''}{one_line(message)} (see {self.prog} --help)\n"
        )


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``warpcage`` command (one subparser per command)."""
    parser = _Parser(
        prog="warpcage",
        description="Sketch-guided cage-based deformation of 3D Gaussian splats (NVIDIA Warp, OpenUSD).",
    )
    _add_common_options(parser, None)
    common = _Parser(add_help=False)
    _add_common_options(common, argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def add(name: str, handler: Callable[[argparse.Namespace], int], help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text, parents=[common])
        p.set_defaults(handler=handler)
        return p

    p = add("info", _cmd_info, "print a scene's size, SH degree, bounds, statistics and problems found")
    p.add_argument("scene", help="scene file (.ply, .splat, .usd/.usda/.usdc/.usdz)")

    p = add("from-mesh", _cmd_from_mesh, "sample flat Gaussians on a triangle mesh and write them as a scene")
    p.add_argument("mesh", help="mesh file (PLY, OBJ, OFF, STL, GLB, ...); vertex colours or a texture are used")
    p.add_argument("--out", required=True, help="output scene (.ply, .splat or USD)")
    p.add_argument("-n", type=_positive_int("max_mesh_samples"), default=20000, help="number of splats (default 20000)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")

    p = add("convert", _cmd_convert, "convert a scene between PLY, .splat and USD (chosen by the extensions)")
    p.add_argument("scene", help="input scene")
    p.add_argument("--out", required=True, help="output scene (.ply, .splat, .usd/.usda/.usdc/.usdz)")
    _add_up_option(p, "the scene's up axis, recorded in a USD output (upAxis, and a turn for x, -x, -y, -z)")

    p = add("camera", _cmd_camera, "write a camera JSON that frames a scene from a chosen direction")
    p.add_argument("scene", help="scene file")
    p.add_argument("--out", required=True, help="camera JSON to write")
    p.add_argument("--up", choices=sorted(UP_AXES), default="z", help="world up axis of the scene (default z)")
    p.add_argument(
        "--azimuth",
        type=_float_in(-1e6, 1e6, low_open=False),
        default=0.0,
        help="degrees around the up axis (default 0)",
    )
    p.add_argument(
        "--elevation",
        type=_float_in(-90.0, 90.0, low_open=False),
        default=15.0,
        help="degrees above the horizontal (default 15)",
    )
    p.add_argument(
        "--width", type=_positive_int("max_image_side"), default=512, help="image width in pixels (default 512)"
    )
    p.add_argument(
        "--height", type=_positive_int("max_image_side"), default=512, help="image height in pixels (default 512)"
    )
    p.add_argument(
        "--fov",
        type=_float_in(0.0, 180.0, high_open=True),
        default=45.0,
        help="vertical field of view in degrees (default 45)",
    )
    p.add_argument(
        "--fill", type=_float_in(0.0, 1.0), default=0.8, help="fraction of the image the scene spans (default 0.8)"
    )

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
    p.add_argument(
        "--faces", type=_positive_int("max_cage_faces"), default=1000, help="target face count (default 1000)"
    )
    p.add_argument("--margin", type=_POSITIVE, default=None, help="offset from the splats, world units (default: auto)")
    p.add_argument(
        "--resolution",
        type=_positive_int("max_grid_resolution"),
        default=None,
        help="grid cells along the longest side",
    )
    p.add_argument("--select", metavar="SEL.json", help="build the cage around these splats only (warpcage select)")

    p = add("select", _cmd_select, "choose the splats to deform: a box, or a lasso drawn from a camera")
    p.add_argument("scene", help="scene file")
    p.add_argument("--out", required=True, help="selection file to write (JSON)")
    p.add_argument(
        "--box",
        nargs=6,
        type=_float_in(-1e12, 1e12, low_open=False),
        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="splat centres inside this world-axis box (lower and upper corner)",
    )
    p.add_argument("--lasso", metavar="SKETCH", help="splat centres inside this region drawn from --camera")
    p.add_argument("--camera", help="camera JSON of the lasso's view")
    p.add_argument("--front", action="store_true", help="with --lasso: only splats on the visible front surface")
    p.add_argument("--device", default=None, help="Warp device for --front, e.g. cpu or cuda:0")

    p = add(
        "silhouette",
        _cmd_silhouette,
        "write a scene's current silhouette from a camera as a mask PNG (and an editable SVG / JSON outline)",
    )
    p.add_argument("scene", help="scene file")
    p.add_argument("--camera", required=True, help="camera JSON")
    p.add_argument("--out", required=True, help="mask PNG to write")
    p.add_argument("--svg", help="also write the outline as SVG paths (edit in Inkscape, Illustrator, ...)")
    p.add_argument("--json", help="also write the outline as polyline JSON")
    p.add_argument(
        "--tolerance",
        type=_float_in(0.0, 1e6, low_open=False),
        default=0.25,
        help="outline simplification in pixels (default 0.25)",
    )
    p.add_argument("--device", default=None, help="Warp device")

    p = add("deform", _cmd_deform, "deform a scene so its silhouette from a camera matches a sketch")
    p.add_argument("scene", help="scene file")
    _add_part_options(p)
    _add_up_option(p, "the scene's up axis, recorded in deformed.usda (default y)")
    p.add_argument("--camera", required=True, help="camera JSON of the sketch view")
    p.add_argument("--sketch", required=True, help="target silhouette: mask PNG, outline drawing, polyline JSON or SVG")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--cage", help="cage mesh (default: built automatically)")
    p.add_argument(
        "--faces",
        type=_positive_int("max_cage_faces"),
        default=1000,
        help="target faces of an automatic cage (default 1000)",
    )
    _add_binding_options(p)
    p.add_argument(
        "--iterations", type=_positive_int("max_iterations"), default=2000, help="most Adam iterations (default 2000)"
    )
    p.add_argument(
        "--patience", type=_positive_int(), default=200, help="stop after this many iterations without progress"
    )
    p.add_argument("--lr", type=_POSITIVE, default=0.002, help="Adam learning rate (default 0.002)")
    p.add_argument(
        "--max-anisotropy",
        type=_float_in(1.0, 1e12, low_open=False),
        default=None,
        help="needle guard: bound each splat's max/min scale ratio to this factor over its rest ratio",
    )
    p.add_argument(
        "--reference-model",
        help="ControlNet img2img model directory (docs/GUIDANCE.md): its deformed "
        "reference image's silhouette becomes the target",
    )
    p.add_argument("--sds-model", help="Zero123 model directory for 3D-aware score distillation on random views")
    p.add_argument(
        "--sds-views", type=_positive_int(), default=4, help="random SDS views per iteration (default 4, as the paper)"
    )
    p.add_argument(
        "--sds-weight",
        type=_float_in(0.0, 1e30, low_open=False),
        default=10000.0,
        help="weight of the SDS term (default 10000)",
    )
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = add("animate", _cmd_animate, "optimise keyframe sketches and export the interpolated animation as USD")
    p.add_argument("scene", help="scene file")
    _add_up_option(p, "the scene's up axis, recorded in the USD stage (default y)")
    _add_part_options(p)
    p.add_argument(
        "--keyframes",
        required=True,
        help='keyframe JSON: {"fps", "rest_frame", "keys": [{"frame", "camera", "sketch"}]}',
    )
    p.add_argument("--out", required=True, help="animated USD stage (.usda, .usdc, .usdz)")
    p.add_argument("--fps", type=_POSITIVE, default=None, help="time codes per second (default: the JSON's, else 24)")
    p.add_argument(
        "--interp",
        choices=["jacobian", "linear"],
        default="jacobian",
        help="in-betweens: per-face rotation/stretch + Poisson solve, or linear vertices",
    )
    p.add_argument("--ply-sequence", help="also write one PLY per frame into this folder")
    p.add_argument("--cage", help="cage mesh (default: built automatically)")
    p.add_argument(
        "--faces",
        type=_positive_int("max_cage_faces"),
        default=1000,
        help="target faces of an automatic cage (default 1000)",
    )
    _add_binding_options(p)
    p.add_argument(
        "--iterations",
        type=_positive_int("max_iterations"),
        default=2000,
        help="most Adam iterations per key (default 2000)",
    )
    p.add_argument("--from-rest", action="store_true", help="optimise every key from the rest cage (no warm start)")
    p.add_argument("--no-rest-frame", action="store_true", help="do not hold the JSON's rest frame at the rest pose")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="solve each key from the rest cage as a resumable task: in this process (local), a pool of one "
        "process per device (processes) or on Ray (ray); default: in this process, warm-started",
    )
    p.add_argument("--ray-address", metavar="A", help="--executor ray: ray://HOST:PORT (default: a local cluster)")
    p.add_argument("--keys-dir", metavar="DIR", help="--executor: finished keys kept here (default OUT_keys)")

    p = add("batch", _cmd_batch, "solve every key of every shot of a JOBS.json on an executor, then write each shot")
    p.add_argument("jobs", help="jobs JSON: shots, each with scene, cage, keyframes and output stage (docs/FARM.md)")
    p.add_argument("--executor", choices=EXECUTORS, default="local", help="where keys are solved")
    p.add_argument("--ray-address", metavar="A", help="--executor ray: ray://HOST:PORT (default: a local cluster)")
    p.add_argument("--retries", type=int, choices=range(0, 11), default=2, metavar="N", help="retries of a failed key")
    p.add_argument("--merge-only", action="store_true", help="only write the shots from solved keys (farm merge job)")
    p.add_argument("--tasks", action="store_true", help="print one solve-key command per key and the merge command")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = add("solve-key", _cmd_solve_key, "solve one key of a JOBS.json and keep it (what a render farm runs per task)")
    p.add_argument("jobs", help="jobs JSON (docs/FARM.md)")
    p.add_argument("--shot", required=True, help="the shot's name")
    p.add_argument("--key", required=True, help="the key's name in the shot's keyframes file (default names key0, ...)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")

    p = add(
        "validate", _cmd_validate, "validate a USD file: OpenUSD's validators plus warpcage's particle-field checks"
    )
    p.add_argument("file", help="USD file (.usd, .usda, .usdc, .usdz)")
    p.add_argument("--no-builtin", action="store_true", help="run only warpcage's own checks")

    p = add(
        "demo",
        _cmd_demo,
        "run warpcage on an embedded scene (default: lean the CC0 fox statue, pedestal kept still) and write the "
        "results",
    )
    p.add_argument("--out", default="warpcage_demo", help="output folder (default ./warpcage_demo)")
    p.add_argument("--scene", choices=["fox", "ant"], default="fox", help="fox (a real capture, default) or ant")
    p.add_argument("-n", type=int, default=8000, help="--scene ant: splats sampled on the ant (default 8000)")
    p.add_argument(
        "--iterations",
        type=_positive_int("max_iterations"),
        default=None,
        help="most Adam iterations (default 300 for the fox, 250 for the ant)",
    )
    p.add_argument(
        "--resolution",
        type=_positive_int("max_image_side"),
        default=None,
        help="sketch image size in pixels (default 256 for the fox, 128 for the ant)",
    )
    p.add_argument("--control", choices=_CONTROLS, default="dnjf", help="cage parametrisation (default dnjf)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")

    from .studio import cli as studio_cli  # flags only: the server stack loads when the command runs

    p = add("studio", studio_cli.run, "a local web app: look, sketch, deform, compare, animate and export")
    studio_cli.add_arguments(p)
    return parser


def _add_part_options(parser: argparse.ArgumentParser) -> None:
    """``--select`` and ``--pin-box``: deform part of a scene, hold part of the cage."""
    parser.add_argument(
        "--select",
        metavar="SEL.json",
        help="deform only these splats (warpcage select): the cage is built around them and the rest stays "
        "exactly where it is (--outside static unless given)",
    )
    parser.add_argument(
        "--pin-box",
        nargs=6,
        type=_float_in(-1e12, 1e12, low_open=False),
        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="hold the cage vertices inside this world-axis box exactly at rest (e.g. where a statue meets its "
        "pedestal)",
    )


def _add_up_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--up``: a scene's up axis, x, y, z, -x, -y or -z (``--up -y`` works: see :func:`_attach_axis_values`)."""
    parser.add_argument("--up", choices=list(UP_AXES), default=None, help=help_text)


def _add_binding_options(parser: argparse.ArgumentParser) -> None:
    """``--control``, ``--kind``, ``--coordinates``, ``--memory-budget``, ``--outside`` and ``--proxy``: the same
    words as the Python API."""
    parser.add_argument(
        "--control",
        choices=_CONTROLS,
        default="dnjf",
        help="cage parametrisation: dnjf (the paper's decomposed NJF, default), njf, or vertices",
    )
    parser.add_argument("--kind", choices=["green", "mvc"], default="green", help="cage coordinates (default green)")
    parser.add_argument(
        "--coordinates",
        choices=["auto", "dense", "recompute"],
        default="auto",
        help="cage map: precomputed dense tables, recomputed every step, or auto (dense when the tables fit "
        "the memory budget; a note says when they do not)",
    )
    parser.add_argument(
        "--memory-budget",
        metavar="GIB",
        type=_POSITIVE,
        default=None,
        help="memory the dense cage tables may take with --coordinates auto, GiB (default: half of what the "
        "device or host has available)",
    )
    parser.add_argument(
        "--proxy",
        choices=list(_PROXY_CHOICES),
        default="auto",
        help="optimise against the few splats that keep the sketch view's silhouette, then deform all of them "
        "once: auto (default: on the CPU), on, or off",
    )
    parser.add_argument(
        "--outside",
        choices=["auto", "error", "rigid", "drop", "static"],
        default="auto",
        help="splats outside the cage: follow the nearest face rigidly (rigid), error, drop, stay exactly where "
        "they are with a smooth transition band inside the cage (static), or auto (default: rigid, but an error "
        "when most of the splats, opacity-weighted, lie outside)",
    )


def _add_common_options(parser: argparse.ArgumentParser, default) -> None:
    """``--debug``, ``--confine`` and ``--limit``, accepted before the command and after it."""
    parser.add_argument(
        "--debug",
        action="store_true",
        default=False if default is None else default,
        help="show tracebacks on errors and Warp's log",
    )
    parser.add_argument(
        "--confine",
        metavar="DIR",
        default=default,
        help="read only files inside DIR: the arguments and everything they refer to (USD "
        "sublayers, references and payloads, keyframe sketches and cameras)",
    )
    parser.add_argument(
        "--limit",
        metavar="NAME=N",
        type=_limit_setting,
        action="append",
        default=[] if default is None else default,
        help="raise a size bound of warpcage.limits for this run, e.g. max_image_pixels=100000000",
    )


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as ``warpcage: warning: FILE: ...`` lines (notices as ``warpcage: note: ...``), without Python's
    source location."""
    label = "note" if issubclass(category, WarpcageNotice) else "warning"
    print(f"warpcage: {label}: {one_line(str(message))}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _quiet_stderr(enabled: bool) -> Iterator[None]:
    """Hide what native code writes to stderr (Warp's CUDA-driver probe on CPU-only hosts) unless debugging."""
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _init_warp(debug: bool) -> None:
    import warp as wp

    if not debug:
        if hasattr(wp.config, "log_level"):
            wp.config.log_level = wp.LOG_ERROR  # no banner or module-load lines; --debug shows them
        if hasattr(wp.config, "quiet"):  # Warp < 1.20
            wp.config.quiet = True
    with _quiet_stderr(not debug):
        wp.init()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``warpcage`` console script; returns the process exit status.

    Every failure is one ``warpcage: error: ...`` line on stderr and status 1 (130 when interrupted);
    ``--debug`` shows tracebacks instead.
    """
    argv = _attach_axis_values(list(sys.argv[1:] if argv is None else argv))
    # --limit first, so the bounds it raises apply to the other flags' checks too
    early = _Parser(add_help=False)
    early.add_argument("--limit", type=_limit_setting, action="append", default=[])
    try:
        set_limits(**dict(early.parse_known_args(argv)[0].limit))
    except WarpcageError as exc:
        print(f"warpcage: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    previous_showwarning = warnings.showwarning
    if not debug:
        warnings.showwarning = _show_warning
    try:
        if args.confine is not None:
            from .confine import confine_root

            confine_root(args.confine)
        _init_warp(debug)
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # output piped into `head` and closed early: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("warpcage: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every failure becomes one line
        if debug:
            raise
        print(f"warpcage: error: {failure_line(exc)}", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = previous_showwarning


if __name__ == "__main__":
    sys.exit(main())
