"""Filling: closed loops and outline drawings → coverage masks.

Polygons (:func:`rasterize_loops`) are filled with anti-aliasing in O(pixels + edges) memory. Each pixel row is
cut into :data:`_SUBROWS` sub-rows; every edge adds, per sub-row it crosses, the exact integral of its
winding-number step to the pixels it passes, and a running sum along the row gives the winding number's
coverage per pixel, folded by the fill rule (``evenodd`` or ``nonzero``). Where loops cross or overlap (three or
more winding values in a pixel) the work is refined per sub-row cell. Work is done in bands with a bounded number
of cells and edge pieces, so memory stays O(H·W + E) whatever the vertex count.

Outline drawings (images of closed strokes) are filled by a 4-connected flood fill of the background from the
image border; strokes are split along their centre line (:func:`_fill_outline`).

The checks of sizes, loops and masks shared by the sketch modules live here too.
"""

from __future__ import annotations

import math
from typing import Literal, Sequence

import numpy as np

from ..errors import SketchError
from ..limits import check_limit

__all__ = ["FILL_RULES", "FillRule", "distinct_points", "rasterize_loops"]

#: Fill rules of closed loops (SVG's names).
FILL_RULES = ("evenodd", "nonzero")
FillRule = Literal["evenodd", "nonzero"]

_MAX_COORDINATE = 1e12  # loop coordinates beyond this many pixels are refused (no shape is that far out)
_SUBROWS = 16  # sub-rows per pixel row of the rasteriser
_BAND_CELLS = 1 << 20  # rasteriser cells per band of sub-rows (8 MiB of float64)
_BAND_PIECES = 1 << 16  # edge pieces per band of sub-rows and per vectorised batch


# ================================================================================================ polygons
def rasterize_loops(
    loops: Sequence[np.ndarray], width: int, height: int, *, fill_rule: FillRule = "evenodd"
) -> np.ndarray:
    """Anti-aliased coverage of closed polygon loops.

    Each pixel's value is the fraction of its area inside the loops. It is exact (to round-off) for loops that
    do not cross or overlap — any number of outer boundaries and holes. Where loops cross or overlap inside a
    pixel, it is exact per 1 × 1/16-pixel cell crossed by one winding boundary, and elsewhere within such a
    cell's area (the inside length of the cell's middle line). Parts outside the image are clipped. Memory is
    O(H·W + E) for E edges; time grows with the sub-rows and columns the edges cross.

    Args:
        loops: Closed polygons in pixel coordinates (x right, y down, centres at +0.5), each shape [M, 2],
            M ≥ 3 (the closing point is not repeated; a repeated one is harmless).
        width: Image width W, pixels.
        height: Image height H, pixels.
        fill_rule: ``"evenodd"`` (inside = odd number of crossings) or ``"nonzero"`` (winding number ≠ 0).

    Returns:
        Coverage, shape [H, W], float64 in [0, 1].

    Raises:
        SketchError: a loop is not a finite [M, 2] array with M ≥ 3 (coordinates within ±1e12 pixels), or an
            unknown fill rule.
        LimitError: the size or the total vertex count is above its bound in :data:`warpcage.limits.LIMITS`.
    """
    width, height = _check_size(width, height)
    if fill_rule not in FILL_RULES:
        raise SketchError(f"fill_rule must be one of {FILL_RULES}, got {fill_rule!r}")
    return _coverage([(_check_loops(loops), fill_rule)], width, height)


def _coverage(shapes: Sequence[tuple[Sequence[np.ndarray], str]], width: int, height: int) -> np.ndarray:
    """Union of shapes (loops, fill rule): exact area coverage where the loops do not cross.

    Each pixel row is cut into 16 sub-rows. Every edge is walked through the sub-rows and pixel columns it
    crosses and adds, to each pixel it passes, the exact signed area between it and the pixel's right side
    (and its full height to the pixels further right, through a cumulative sum along the row): each pixel gets
    the exact integral of the winding number over it. The fill rule folds that integral (nonzero:
    min(|w|, 1), even-odd: distance of w to the nearest even number), which is exact wherever the winding
    takes two consecutive values — everywhere for loops that do not cross or overlap. Where the crossings of
    the sub-rows' middle lines show more winding values (crossing or overlapping loops), the same is done per
    1 × 1/16-pixel cell, and a cell whose middle line still shows more values gets the inside length of that
    line. Shapes are united per pixel (sum clipped at 1).

    Memory is O(H·W + E): sub-rows are processed in bands holding a bounded number of cells and edge pieces
    (a band may be a single sub-row crossed by all E edges).
    """
    prepared = [edges for edges in (_shape_edges(loops, rule) for loops, rule in shapes) if edges is not None]
    coverage = np.zeros((height, width))
    if not prepared:
        return coverage
    rows = height * _SUBROWS
    load = np.zeros(rows + 1)  # pieces per sub-row, as a difference array: 1 + columns crossed per sub-row
    for edges in prepared:
        first = np.clip(np.floor(edges.y_lo), 0, rows).astype(np.int64)
        last = np.clip(np.ceil(edges.y_hi), 0, rows).astype(np.int64)
        density = 1.0 + np.minimum(np.abs(edges.slope), width + 2.0)
        load += np.bincount(first, density, minlength=rows + 1) - np.bincount(last, density, minlength=rows + 1)
    cost = np.concatenate([[0.0], np.cumsum(np.cumsum(load)[:rows])])
    start = 0
    while start < rows:
        by_pieces = int(np.searchsorted(cost, cost[start] + _BAND_PIECES, side="right")) - 1
        end = min(rows, max(start + 1, min(by_pieces, start + max(1, _BAND_CELLS // (width + 2)))))
        band = _Band(start, end, width)
        for edges in prepared:
            if edges.y_max > start and edges.y_min < end:
                _add_shape(band, edges)
        coverage[band.first_row : band.first_row + len(band.union)] += band.union
        start = end
    return np.clip(coverage, 0.0, 1.0)


class _Edges:
    """Non-horizontal edges of one shape: x in pixels, y in sub-rows (16 per pixel row); its fill rule.

    ``data`` rows: x0, y0, dx/dy, y_lo, y_hi, direction (+1 going down, −1 up), one column per edge.
    """

    def __init__(self, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, rule: str):
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            slope = (x1 - x0) / (y1 - y0)
        slope[~np.isfinite(slope)] = 0.0  # |dy| below 1e-290 sub-rows: no area to speak of
        self.y_lo, self.y_hi, self.slope, self.rule = np.minimum(y0, y1), np.maximum(y0, y1), slope, rule
        self.data = np.stack([x0, y0, slope, self.y_lo, self.y_hi, np.where(y1 > y0, 1.0, -1.0)])
        self.y_min, self.y_max = float(self.y_lo.min()), float(self.y_hi.max())
        self.x_min, self.x_max = float(min(x0.min(), x1.min())), float(max(x0.max(), x1.max()))


class _Band:
    """Sub-rows ``start`` … ``end`` − 1 of the image and the shapes' united coverage of their pixel rows."""

    def __init__(self, start: int, end: int, width: int):
        self.start, self.end, self.width = start, end, width
        self.first_row = start // _SUBROWS
        pixel_rows = np.arange(start, end) // _SUBROWS - self.first_row
        self.share = np.bincount(pixel_rows)[:, None] / _SUBROWS  # fraction of each pixel row in the band
        self.union = np.zeros((len(self.share), width))


def _shape_edges(loops: Sequence[np.ndarray], rule: str) -> _Edges | None:
    loops = [np.asarray(loop, dtype=np.float64) for loop in loops if len(loop)]
    if not loops:
        return None
    begin = np.concatenate(loops)
    end = np.concatenate([np.roll(loop, -1, axis=0) for loop in loops])
    keep = begin[:, 1] != end[:, 1]  # horizontal edges bound no area
    if not keep.any():
        return None
    return _Edges(begin[keep, 0], begin[keep, 1] * _SUBROWS, end[keep, 0], end[keep, 1] * _SUBROWS, rule)


def _fold(winding: np.ndarray, rule: str) -> np.ndarray:
    """Coverage of a mean winding number: nonzero min(|w|, 1), even-odd distance to the nearest even."""
    if rule == "nonzero":
        return np.minimum(np.abs(winding), 1.0)
    return np.abs(winding - 2.0 * np.rint(winding / 2.0))


def _linear(low: np.ndarray | float, high: np.ndarray | float, rule: str) -> np.ndarray | bool:
    """Whether the fold is linear on the winding range [low, high] (so it commutes with the area mean)."""
    linear = high - low <= 1
    return linear | (low >= 1) | (high <= -1) if rule == "nonzero" else linear


def _add_shape(band: _Band, edges: _Edges) -> None:
    """Unite one shape's coverage of the band's sub-rows into ``band.union``."""
    width = band.width
    r0, r1 = max(band.start, int(math.floor(edges.y_min))), min(band.end, int(math.ceil(edges.y_max)))
    c0 = int(min(max(math.floor(edges.x_min), 0), width))
    c1 = int(min(max(math.ceil(edges.x_max), 0), width))
    if r1 <= r0 or c0 >= width:
        return
    columns, shown = c1 - c0 + 2, min(c1, width - 1) - c0 + 1  # cells c0 … c1 and a sink column
    active = np.flatnonzero((edges.y_hi > r0) & (edges.y_lo < r1))
    first = np.maximum(np.floor(edges.y_lo[active]), r0)
    counts = np.maximum(np.minimum(np.ceil(edges.y_hi[active]), r1) - first, 0).astype(np.int64)
    x0, y0, slope, y_lo, y_hi, direction = np.repeat(edges.data[:, active], counts, axis=1)
    row = np.repeat(first - np.cumsum(counts) + counts, counts) + np.arange(len(x0))
    ya, yb, middle = np.maximum(y_lo, row), np.minimum(y_hi, row + 1.0), row + 0.5
    crossing = (ya <= middle) & (yb > middle)  # pieces crossing their sub-row's middle line
    row = row.astype(np.int64) - band.start
    lines = _MiddleLines(row, x0 + (middle - y0) * slope, direction, crossing, width)
    xa, xb, height = x0 + (ya - y0) * slope, x0 + (yb - y0) * slope, (yb - ya) * direction
    if _linear(lines.low, lines.high, edges.rule):  # exact per pixel: integrate over whole pixel rows
        rows = len(band.share)
        area = np.zeros(rows * columns)
        _add_areas(area, (row + band.start % _SUBROWS) // _SUBROWS, xa, xb, height, c0, columns, width)
        winding = np.cumsum(area.reshape(rows, columns), axis=1)[:, :shown] / (band.share * _SUBROWS)
        folded = _fold(_snapped(winding), edges.rule) * band.share
    else:  # per cell, with the middle line's inside length where a cell's fold is not linear either
        rows = band.end - band.start
        area = np.zeros(rows * columns)
        _add_areas(area, row, xa, xb, height, c0, columns, width)
        cells = _fold(_snapped(np.cumsum(area.reshape(rows, columns), axis=1)[:, :shown]), edges.rule)
        lines.replace_nonlinear_cells(cells, edges.rule, c0)
        pixel_rows = (np.arange(rows) + band.start) // _SUBROWS - band.first_row
        firsts = np.flatnonzero(np.diff(pixel_rows, prepend=-1))
        folded = np.add.reduceat(cells, firsts, axis=0) / _SUBROWS
    target = band.union[:, c0 : c0 + shown]
    np.minimum(target + folded, band.share, out=target)


def _snapped(winding: np.ndarray) -> np.ndarray:
    """Winding integrals with cumulative-sum round-off (below 1e-11) removed at integers."""
    nearest = np.rint(winding)
    return np.where(np.abs(winding - nearest) < 1e-11, nearest, winding)


def _add_areas(
    area: np.ndarray,
    row: np.ndarray,
    xa: np.ndarray,
    xb: np.ndarray,
    height: np.ndarray,
    c0: int,
    columns: int,
    width: int,
) -> None:
    """Split sub-row pieces at pixel columns and add each part's signed area to ``area`` [row, column]."""
    lo, hi = np.minimum(xa, xb), np.maximum(xa, xb)
    left = np.clip(np.floor(lo) + 1, 0, width + 1)  # first column boundary strictly inside (lo, hi)
    splits = np.maximum(np.clip(np.ceil(hi) - 1, -1, width) - left + 1, 0).astype(np.int64)
    split = np.flatnonzero(splits)
    if len(split) == 0:
        _add_parts(area, row, lo, hi, height, c0, columns, width)
        return
    whole = np.flatnonzero(splits == 0)
    _add_parts(area, row[whole], lo[whole], hi[whole], height[whole], c0, columns, width)
    for begin, end in _chunks(splits[split] + 1, _BAND_PIECES):
        piece = split[begin:end]
        parts = splits[piece] + 1
        piece = np.repeat(piece, parts)
        j = np.arange(len(piece)) - np.repeat(np.cumsum(parts) - parts, parts)
        a = np.where(j == 0, lo[piece], left[piece] + j - 1)
        b = np.where(j == splits[piece], hi[piece], left[piece] + j)
        share = (b - a) / (hi[piece] - lo[piece])
        _add_parts(area, row[piece], a, b, height[piece] * share, c0, columns, width)


def _add_parts(
    area: np.ndarray,
    row: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    height: np.ndarray,
    c0: int,
    columns: int,
    width: int,
) -> None:
    """Add parts lying within one column each: the area right of the part to its cell, the rest to the next."""
    middle = np.minimum(np.maximum(a, 0.0), width)  # beyond the image's sides: on the side
    middle += np.minimum(np.maximum(b, 0.0), width)
    middle *= 0.5
    column = np.minimum(np.floor(middle), width)
    right = height * (column + 1.0 - middle)
    flat = row * columns + (column.astype(np.int64) - c0)
    area += np.bincount(flat, right, minlength=area.size)
    area += np.bincount(flat + 1, height - right, minlength=area.size)


class _MiddleLines:
    """Crossings of the sub-rows' middle lines, sorted along each line, with the winding after each."""

    def __init__(self, row: np.ndarray, x: np.ndarray, direction: np.ndarray, crossing: np.ndarray, width: int):
        key = row * (width + 3.0) + (np.clip(x, -1.0, width + 1.0) + 1.0)  # by row, then x
        key[~crossing] = np.inf
        order = np.argsort(key)[: np.count_nonzero(crossing)]
        self.row, self.x, self.direction = row[order], x[order], direction[order]
        self.width = width
        self.after = np.cumsum(self.direction)
        starts = np.flatnonzero(np.diff(self.row, prepend=-1))
        self.after -= np.repeat(self.after[starts] - self.direction[starts], np.diff(starts, append=len(order)))
        # winding values seen inside the image: after each crossing whose following segment meets [0, W)
        following = np.append(self.x[1:], np.inf)
        following[np.append(starts[1:], len(order)) - 1] = np.inf
        seen = self.after[(self.x < width) & (following > 0)]
        self.low = min(float(seen.min()), 0.0) if len(seen) else 0.0
        self.high = max(float(seen.max()), 0.0) if len(seen) else 0.0

    def replace_nonlinear_cells(self, cells: np.ndarray, rule: str, c0: int) -> None:
        """Where a cell's middle line shows a winding range with a non-linear fold, use its inside length."""
        inside = np.flatnonzero((self.x >= 0) & (self.x < self.width))
        column = np.floor(self.x[inside])
        cell = self.row[inside] * cells.shape[1] + (column.astype(np.int64) - c0)
        group = np.flatnonzero(np.diff(cell, prepend=-1))  # cells are contiguous: sorted by row, then x
        sizes = np.diff(group, append=len(cell))
        many = sizes >= 2
        if not many.any():
            return
        after, x = self.after[inside], self.x[inside]
        start = after[group] - self.direction[inside][group]  # winding at the cell's left side
        low = np.minimum(np.minimum.reduceat(after, group), start)
        high = np.maximum(np.maximum.reduceat(after, group), start)
        bad = many & ~_linear(low, high, rule)
        if not bad.any():
            return
        following = np.append(x[1:], 0.0)
        last = group + sizes - 1
        following[last] = column[last] + 1.0
        span = np.add.reduceat(_fold(after, rule) * (following - x), group)
        span += _fold(start, rule) * (x[group] - column[group])
        cells.reshape(-1)[cell[group[bad]]] = span[bad]


def _chunks(counts: np.ndarray, size: int):
    """(begin, end) index ranges of ``counts`` whose sums stay near ``size`` (one item may exceed it)."""
    total = np.cumsum(counts)
    begin = 0
    while begin < len(counts):
        base = total[begin - 1] if begin else 0
        end = max(int(np.searchsorted(total, base + size, side="right")), begin + 1)
        yield begin, end
        begin = end


# ================================================================================================ outline drawings
def _border_mask(shape: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    mask[0, :] = mask[-1, :] = mask[:, 0] = mask[:, -1] = True
    return mask


def _run_labels(free: np.ndarray) -> tuple[np.ndarray, int]:
    """Label the horizontal runs of ``free`` pixels (−1 elsewhere); returns labels [h, w] and the run count."""
    starts = free.copy()
    starts[:, 1:] &= ~free[:, :-1]
    labels = np.cumsum(starts.ravel()).reshape(free.shape) - 1
    return np.where(free, labels, -1), int(np.count_nonzero(starts))


def _flood(free: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Pixels of ``free`` 4-connected to ``seeds``, by alternating row-run and column-run spreading."""
    rows, row_count = _run_labels(free)
    cols_t, col_count = _run_labels(free.T)
    cols = cols_t.T
    reached = free & seeds
    count, previous = int(np.count_nonzero(reached)), -1
    while count != previous:
        for labels, runs in ((rows, row_count), (cols, col_count)):
            hit = np.bincount(labels[reached], minlength=runs) > 0
            reached = free & hit[np.maximum(labels, 0)]
        count, previous = int(np.count_nonzero(reached)), count
    return reached


def _steps_into(ink: np.ndarray, region: np.ndarray, max_steps: int | None = None) -> np.ndarray:
    """4-neighbour step count from ``region`` through ``ink`` pixels (0 on the region, inf if unreachable)."""
    steps = np.where(region, 0.0, np.inf)
    frontier, step = region, 0
    while frontier.any() and (max_steps is None or step < max_steps):
        step += 1
        grown = np.zeros_like(frontier)
        grown[1:, :] |= frontier[:-1, :]
        grown[:-1, :] |= frontier[1:, :]
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        frontier = grown & ink & np.isinf(steps)
        steps[frontier] = step
    return steps


def _fill_outline(ink: np.ndarray, outside: np.ndarray, enclosed: np.ndarray) -> np.ndarray:
    """Enclosed pixels inside, strokes split along their centre line: coverage ½ + (d_out − d_in)/2."""
    d_out, d_in = _steps_into(ink, outside), _steps_into(ink, enclosed)
    with np.errstate(invalid="ignore"):
        split = np.clip(0.5 + 0.5 * (d_out - d_in), 0.0, 1.0)
    return np.where(enclosed, 1.0, np.where(ink, np.nan_to_num(split, nan=0.0), 0.0))


def _is_thin(ink: np.ndarray) -> bool:
    """True when ≥ 90 % of the ink lies within 2 pixels of non-ink (strokes, not a filled shape)."""
    depth = _steps_into(ink, ~ink, max_steps=3)
    return bool(ink.any() and np.count_nonzero(ink & (depth > 2)) <= 0.1 * np.count_nonzero(ink))


# ================================================================================================ checks
def _check_size(width: int, height: int, path=None) -> tuple[int, int]:
    """Width and height as ints, positive and within ``LIMITS`` (errors name ``path`` when given)."""
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise SketchError(f"{name} must be a positive integer, got {value!r}", path=path)
        check_limit(int(value), "max_image_side", f"sketch {name} in pixels", path=path)
    check_limit(int(width) * int(height), "max_image_pixels", "sketch pixels (width x height)", path=path)
    return int(width), int(height)


def _check_loops(loops: Sequence[np.ndarray]) -> list[np.ndarray]:
    checked, total = [], 0
    for index, loop in enumerate(loops):
        try:
            array = np.asarray(loop, dtype=np.float64)
        except (TypeError, ValueError):
            raise SketchError(f"loop {index} is not a numeric [M, 2] array") from None
        if array.ndim != 2 or array.shape[1] != 2 or len(array) < 3:
            raise SketchError(f"loop {index} must have shape [M, 2] with M >= 3, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise SketchError(f"loop {index} has non-finite coordinates")
        if not np.all(np.abs(array) <= _MAX_COORDINATE):
            raise SketchError(f"loop {index} has coordinates beyond ±{_MAX_COORDINATE:g} pixels")
        total += len(array)
        check_limit(total, "max_polyline_vertices", "loop vertices (all loops)")
        checked.append(array)
    return checked


def _check_mask(mask: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(mask, np.ndarray) and hasattr(mask, "numpy"):
        mask = mask.numpy()
    try:
        values = np.asarray(mask, dtype=np.float64)
    except (TypeError, ValueError):
        raise SketchError(f"{name} must be a numeric [H, W] array") from None
    if values.ndim != 2:
        raise SketchError(f"{name} must have shape [H, W], got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise SketchError(f"{name} has non-finite values")
    if values.size and (values.min() < -1e-6 or values.max() > 1.0 + 1e-6):
        raise SketchError(f"{name} values must lie in [0, 1], got [{values.min():g}, {values.max():g}]")
    return np.clip(values, 0.0, 1.0)


def distinct_points(loop: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points of a closed loop [M, 2], the repeated closing point included."""
    return loop[np.any(loop != np.roll(loop, 1, axis=0), axis=1)] if len(loop) > 1 else loop
