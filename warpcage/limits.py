"""Bounds on every size that comes from a file or a flag, checked before memory is allocated.

A hostile or broken file must not make warpcage allocate gigabytes or recurse until the stack runs out: each
reader checks the sizes it reads against :data:`LIMITS` *before* it allocates, and raises
:class:`~warpcage.errors.LimitError` naming the file, the value and the limit. The defaults are generous (well
above any real capture or sketch); raise one for a session with :func:`set_limits`, for a block with
:func:`limits_overridden`, or on the command line with ``--limit NAME=VALUE``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Iterator

from .errors import LimitError

__all__ = ["Limits", "LIMITS", "set_limits", "limits_overridden", "check_limit"]


@dataclasses.dataclass
class Limits:
    """The bounds in force (all counts are inclusive upper bounds).

    Attributes:
        max_splats: Splats in one scene file (PLY vertex count, ``.splat`` records, USD points).
        max_image_side: Width or height of a camera image, sketch PNG or rendered view, pixels.
        max_image_pixels: Width × height of a camera image, sketch PNG or rendered view, pixels.
        max_polyline_vertices: Vertices in all loops of one polyline JSON or SVG sketch together.
        max_nesting_depth: Nesting depth of JSON values and of SVG/XML elements.
        max_usd_nesting_depth: Bracket nesting depth of a USD text layer (each prim level adds one; OpenUSD's
            parser overflows its stack on very deep layers, so this is checked before USD parses the file).
        max_text_bytes: Size of one JSON, SVG or USD text file read whole, bytes.
        max_image_file_bytes: Size of one sketch image file (PNG, JPEG, ...), bytes; it is decoded from memory.
        max_keyframes: Keyframes in one keyframes file.
        max_frame_number: Absolute value of a keyframe's frame number (time code).
        max_frames: Frames one animation export may write, and time samples a USD animation may hold.
        max_cage_vertices: Vertices of a cage mesh file.
        max_cage_faces: Faces of a cage mesh file.
        max_grid_resolution: Density-grid cells along the longest side when building a cage (the grid may
            grow to twice this along a side to reach required splats far from the rest).
        max_mesh_samples: Splats ``from-mesh`` may sample (``-n``).
        max_schedule_steps: Diffusion schedule length (train steps, inference steps, iterations).
        max_iterations: Optimisation iterations of one run.
    """

    max_splats: int = 50_000_000
    max_image_side: int = 16_384
    max_image_pixels: int = 67_108_864  # 8192²
    max_polyline_vertices: int = 2_000_000
    max_nesting_depth: int = 64
    max_usd_nesting_depth: int = 1_000
    max_text_bytes: int = 256 * 1024 * 1024
    max_image_file_bytes: int = 1024 * 1024 * 1024
    max_keyframes: int = 10_000
    max_frame_number: int = 10_000_000
    max_frames: int = 100_000
    max_cage_vertices: int = 1_000_000
    max_cage_faces: int = 2_000_000
    max_grid_resolution: int = 1024
    max_mesh_samples: int = 50_000_000
    max_schedule_steps: int = 100_000
    max_iterations: int = 10_000_000


#: The bounds in force for this process. Read ``LIMITS.max_...``; change them with :func:`set_limits`.
LIMITS = Limits()


def set_limits(**values: int) -> None:
    """Change bounds for the rest of the process, e.g. ``set_limits(max_image_pixels=2**28)``.

    Raises:
        LimitError: an unknown limit name or a value that is not a positive integer.
    """
    names = {f.name for f in dataclasses.fields(Limits)}
    for name, value in values.items():
        if name not in names:
            raise LimitError(f"unknown limit {name!r}; known limits: {', '.join(sorted(names))}")
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise LimitError(f"limit {name} must be a positive integer, got {value!r}")
    for name, value in values.items():
        setattr(LIMITS, name, value)


@contextlib.contextmanager
def limits_overridden(**values: int) -> Iterator[Limits]:
    """Change bounds inside a ``with`` block and restore them after it (tests, one generous call)."""
    saved = dataclasses.asdict(LIMITS)
    set_limits(**values)
    try:
        yield LIMITS
    finally:
        for name, value in saved.items():
            setattr(LIMITS, name, value)


def check_limit(value: int | float, limit_name: str, what: str, *, path: str | os.PathLike | None = None) -> None:
    """Raise :class:`LimitError` when ``value`` exceeds ``LIMITS.<limit_name>``.

    Args:
        value: The size read from the file or flag.
        limit_name: A field of :class:`Limits`, e.g. ``"max_image_pixels"``.
        what: What the value counts, for the message ("sketch pixels", "keyframes").
        path: The file the value came from, if any (named in the message).
    """
    bound = getattr(LIMITS, limit_name)
    if value > bound:
        raise LimitError(
            f"{what}: {value:,} is above the limit {limit_name}={bound:,} "
            f"(raise it with --limit {limit_name}=N or warpcage.limits.set_limits)",
            path=path,
        )
