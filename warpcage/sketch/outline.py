"""Outlines: sub-pixel contour loops of a coverage mask, and the templates written from them.

:func:`mask_outline_loops` runs marching squares on pixel centres; :func:`write_outline_svg` and
:func:`write_polyline_json` write the loops as editable templates that :func:`warpcage.sketch.load_sketch`
reads back.
"""

from __future__ import annotations

import json
import os
from typing import Sequence
from xml.sax.saxutils import quoteattr

import numpy as np

from ..atomic_file import atomic_output
from ..errors import SketchError
from .fill import _check_loops, _check_mask, _check_size, distinct_points

__all__ = ["mask_outline_loops", "write_outline_svg", "write_polyline_json"]


# ================================================================================================ contours
def mask_outline_loops(mask: np.ndarray, level: float = 0.5, *, tolerance: float = 0.0) -> list[np.ndarray]:
    """Closed sub-pixel contour loops of a coverage mask (marching squares on pixel centres).

    Values are sampled at pixel centres and interpolated linearly along cell edges; the image is padded with
    0, so shapes touching the border get closed along the image edge. Saddle cells are resolved by the mean
    of their four corners. Loops follow the orientation of :mod:`warpcage.sketch`: outer boundaries positive shoelace
    area, holes negative.

    Args:
        mask: Coverage, shape [H, W], values in [0, 1] (host array, or a Warp array with ``.numpy()``).
        level: Iso-value in (0, 1); pixels with value > level are inside.
        tolerance: If > 0, simplify each loop (Ramer–Douglas–Peucker) so it stays within this many pixels of
            the contour: fewer points for editing templates.

    Returns:
        Loops in pixel coordinates (x right, y down, centres at +0.5), each shape [M, 2] float64, M ≥ 3.
    """
    values = _check_mask(mask, "mask")
    if isinstance(level, bool) or not isinstance(level, (int, float, np.floating)) or not 0.0 < level < 1.0:
        raise SketchError(f"level must be a number in (0, 1), got {level!r}")
    level = float(level)
    height, width = values.shape
    grid = np.zeros((height + 2, width + 2))
    grid[1:-1, 1:-1] = values
    inside = grid > level
    corners = (inside[:-1, :-1], inside[:-1, 1:], inside[1:, 1:], inside[1:, :-1])  # TL, TR, BR, BL
    code = corners[0] * 1 + corners[1] * 2 + corners[2] * 4 + corners[3] * 8
    centre_in = (grid[:-1, :-1] + grid[:-1, 1:] + grid[1:, 1:] + grid[1:, :-1]) / 4 > level
    horizontal_ids = (height + 2) * (width + 1)
    rows, cols = np.nonzero((code != 0) & (code != 15))
    edge_ids = np.stack(
        [
            rows * (width + 1) + cols,  # e0 top: nodes (r, c)-(r, c+1)
            horizontal_ids + rows * (width + 2) + cols + 1,  # e1 right: (r, c+1)-(r+1, c+1)
            (rows + 1) * (width + 1) + cols,  # e2 bottom: (r+1, c)-(r+1, c+1)
            horizontal_ids + rows * (width + 2) + cols,
        ],
        axis=1,
    )  # e3 left: (r, c)-(r+1, c)
    sources, targets = [], []
    cell_code, cell_centre = code[rows, cols], centre_in[rows, cols]
    for case, pairs in _SEGMENT_TABLE.items():
        for centre, pair_list in pairs.items():
            selected = (cell_code == case) if centre is None else (cell_code == case) & (cell_centre == centre)
            for exit_edge, entry_edge in pair_list:
                sources.append(edge_ids[selected, exit_edge])
                targets.append(edge_ids[selected, entry_edge])
    if not sources or sum(s.size for s in sources) == 0:
        return []
    source, target = np.concatenate(sources), np.concatenate(targets)
    order = np.argsort(source)
    source, target = source[order], target[order]
    successor = np.searchsorted(source, target).tolist()
    points = _edge_crossings(source, grid, level, horizontal_ids, width)
    loops, visited = [], np.zeros(source.size, dtype=bool)
    for begin in range(source.size):
        if visited[begin]:
            continue
        chain, node = [], begin
        while not visited[node]:
            visited[node] = True
            chain.append(node)
            node = successor[node]
        loop = distinct_points(points[chain])
        if tolerance > 0:
            loop = _simplify_closed(loop, float(tolerance))
        if len(loop) >= 3:
            loops.append(loop)
    return loops


def _segment_table() -> dict[int, dict[bool | None, list[tuple[int, int]]]]:
    """Marching-squares segments (exit edge → entry edge) per corner code; corner k sits between edges k−1, k.

    Walking the cell TL → TR → BR → BL, edge k runs from corner k to corner k+1; a segment leaves through the
    edge going from an inside corner to an outside one and ends on the edge going outside → inside, which
    gives outer loops a positive shoelace area.
    """
    table: dict[int, dict[bool | None, list[tuple[int, int]]]] = {}
    for case in range(1, 15):
        corner_in = [(case >> k) & 1 for k in range(4)]
        count = sum(corner_in)
        if count == 1:
            k = corner_in.index(1)
            table[case] = {None: [(k, (k - 1) % 4)]}
        elif count == 3:
            k = corner_in.index(0)
            table[case] = {None: [((k - 1) % 4, k)]}
        elif case in (5, 10):  # saddle: centre inside cuts off the outside corners, else the inside ones
            ins = [k for k in range(4) if corner_in[k]]
            outs = [k for k in range(4) if not corner_in[k]]
            table[case] = {True: [((k - 1) % 4, k) for k in outs], False: [(k, (k - 1) % 4) for k in ins]}
        else:
            k = next(k for k in range(4) if corner_in[k] and corner_in[(k + 1) % 4])
            table[case] = {None: [((k + 1) % 4, (k - 1) % 4)]}
    return table


_SEGMENT_TABLE = _segment_table()


def _edge_crossings(ids: np.ndarray, grid: np.ndarray, level: float, horizontal_ids: int, width: int) -> np.ndarray:
    """Iso-level crossing points of grid edges, pixel coordinates (padded node (r, c) sits at (c − ½, r − ½))."""
    is_vertical = ids >= horizontal_ids
    local = np.where(is_vertical, ids - horizontal_ids, ids)
    stride = np.where(is_vertical, width + 2, width + 1)
    r, c = local // stride, local % stride
    r2, c2 = r + is_vertical, c + ~is_vertical
    v0, v1 = grid[r, c], grid[r2, c2]
    t = (level - v0) / (v1 - v0)
    return np.stack([c - 0.5 + t * ~is_vertical, r - 0.5 + t * is_vertical], axis=1)


def _simplify_closed(loop: np.ndarray, tolerance: float) -> np.ndarray:
    """Ramer–Douglas–Peucker on a closed loop, split at point 0 and the point farthest from it."""
    if len(loop) <= 4:
        return loop
    far = int(np.argmax(np.linalg.norm(loop - loop[0], axis=1)))
    chains = (loop[: far + 1], np.concatenate([loop[far:], loop[:1]]))
    kept = [chain[_douglas_peucker(chain, tolerance)][:-1] for chain in chains]
    simplified = np.concatenate(kept)
    return simplified if len(simplified) >= 3 else loop


def _douglas_peucker(chain: np.ndarray, tolerance: float) -> np.ndarray:
    keep = np.zeros(len(chain), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(chain) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b, middle = chain[i], chain[j], chain[i + 1 : j]
        direction = b - a
        length_sq = float(direction @ direction)
        t = np.clip((middle - a) @ direction / length_sq, 0.0, 1.0) if length_sq > 0 else np.zeros(len(middle))
        distance = np.linalg.norm(middle - (a + t[:, None] * direction), axis=1)
        worst = int(np.argmax(distance))
        if distance[worst] > tolerance:
            keep[i + 1 + worst] = True
            stack += [(i, i + 1 + worst), (i + 1 + worst, j)]
    return keep


# ================================================================================================ writers
def write_outline_svg(
    loops: Sequence[np.ndarray],
    width: int,
    height: int,
    path: str | os.PathLike,
    *,
    reference_image: str | os.PathLike | None = None,
) -> None:
    """Write loops as an editable SVG template (one even-odd filled path), atomically.

    The document is ``width`` × ``height`` user units with ``viewBox="0 0 W H"``, so SVG coordinates are the
    camera's pixel coordinates; :func:`load_sketch` reads the edited file back. Edit the path (or draw new
    ones) in Inkscape or Illustrator.

    Args:
        loops: Closed loops in pixel coordinates, each shape [M, 2], M ≥ 3 (e.g. from :func:`mask_outline_loops`).
        width: Camera image width W, pixels.
        height: Camera image height H, pixels.
        path: Output SVG file.
        reference_image: Optional picture (e.g. the rendered view) linked beneath the path, by a path
            relative to the SVG's folder, to trace over; :func:`load_sketch` ignores it.
    """
    width, height = _check_size(width, height, path)
    checked = _check_loops(loops)
    data = " ".join("M " + " L ".join(f"{_fmt(x)} {_fmt(y)}" for x, y in loop) + " Z" for loop in checked)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" xmlns:xlink="http://www.w3.org/1999/xlink" '
        f'width="{width}" height="{height}" viewBox="0 0 {width} {height}">',
        "  <!-- warpcage silhouette template: every path is a filled region in camera pixels -->",
    ]
    if reference_image is not None:
        folder = os.path.dirname(os.path.abspath(path))
        href = quoteattr(os.path.relpath(os.path.abspath(reference_image), folder).replace(os.sep, "/"))
        lines.append(
            f'  <image href={href} xlink:href={href} x="0" y="0" width="{width}" height="{height}" opacity="0.6"/>'
        )
    if data:
        lines.append(
            f'  <path id="silhouette" fill="#1f77b4" fill-opacity="0.4" fill-rule="evenodd" '
            f'stroke="#d62728" stroke-width="1" d="{data}"/>'
        )
    lines.append("</svg>\n")
    with atomic_output(path, "w") as handle:
        handle.write("\n".join(lines))


def write_polyline_json(loops: Sequence[np.ndarray], width: int, height: int, path: str | os.PathLike) -> None:
    """Write loops as polyline JSON ``{"width", "height", "fill_rule": "evenodd", "loops"}``, atomically.

    Args:
        loops: Closed loops in pixel coordinates, each shape [M, 2], M ≥ 3.
        width: Camera image width W, pixels.
        height: Camera image height H, pixels.
        path: Output JSON file.
    """
    width, height = _check_size(width, height, path)
    doc = {
        "width": width,
        "height": height,
        "fill_rule": "evenodd",
        "loops": [np.round(loop, 4).tolist() for loop in _check_loops(loops)],
    }
    with atomic_output(path, "w") as handle:
        json.dump(doc, handle)
        handle.write("\n")


def _fmt(value: float) -> str:
    text = f"{value:.3f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text
