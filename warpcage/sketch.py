"""Sketch input and silhouette templates: target coverage masks from drawings, and drawings from masks.

The user draws the deformed silhouette of the object as seen from one camera. :func:`load_sketch` turns that
drawing (a filled mask image, an outline drawing, a polyline JSON or an SVG) into the target coverage mask of
the silhouette loss: shape [H, W], float32 in [0, 1], 1 = object, at the camera's resolution. The other way,
:func:`mask_outline_loops` and the writers turn a rendered alpha mask into editable templates (PNG, SVG,
polyline JSON) that the user edits in any paint or vector program and feeds back through :func:`load_sketch`.

Coordinates are image pixels as in warpcage cameras (OpenCV): x right, y down, pixel (i, j) covers
[i, i+1) × [j, j+1) with its centre at (i + 0.5, j + 0.5), so a W×H image spans [0, W] × [0, H].

Loops are closed polygons, shape [M, 2] float64 (x, y), the closing point not repeated. Orientation: outer
boundaries have a positive shoelace area ½·Σ(x_k·y_{k+1} − x_{k+1}·y_k) in these y-down coordinates (they run
clockwise as displayed), holes a negative one; so both the even-odd and the nonzero fill rule fill them right.

Polygons are rasterised with anti-aliasing by exact area coverage: edges are walked through 16 sub-rows per
pixel row, each pixel gets the exact integral of the winding number over it and the fill rule folds it, which is
exact for loops that do not cross; where loops cross or overlap within a pixel, the same is done per 1 × 1/16
cell and, where even that is ambiguous, from the cell's middle line (see :func:`rasterize_loops`). Memory is
O(H·W + E) for E edges. Curves are flattened to within 0.02 pixel.

Every size read from a sketch is bounded before anything is allocated (:data:`warpcage.limits.LIMITS`): the
requested and the image's declared width, height and pixel count (``max_image_side``, ``max_image_pixels``,
checked from the image header before decoding), JSON and SVG file sizes (``max_text_bytes``), JSON and SVG
nesting depth (``max_nesting_depth``) and polyline / flattened SVG vertex counts (``max_polyline_vertices``).
"""

from __future__ import annotations

import io
import json
import os
import warnings
from typing import Literal, Sequence
from xml.sax.saxutils import quoteattr

import numpy as np
from PIL import Image, UnidentifiedImageError

from .atomic_file import atomic_output
from .confine import ConfineRoot, check_confined
from .errors import LimitError, SketchError, WarpcageError, WarpcageWarning
from .json_io import open_input_file, parse_json
from .limits import LIMITS, check_limit
from .sketch_raster import _MAX_COORDINATE, _check_loops, _check_size, _coverage, rasterize_loops
from .sketch_svg import FILL_RULES, distinct_points, svg_shapes

__all__ = [
    "load_sketch",
    "rasterize_loops",
    "mask_outline_loops",
    "write_mask_png",
    "write_outline_svg",
    "write_polyline_json",
    "silhouette_iou",
    "soft_iou",
]

SketchKind = Literal["auto", "mask", "outline", "polyline", "svg"]

_KINDS = ("auto", "mask", "outline", "polyline", "svg")
#: Image formats a sketch may be (Pillow plugins); others (EPS through Ghostscript, PSD, ...) are refused.
_IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "GIF", "TIFF", "WEBP", "PPM", "TGA")
_SNIFF_BYTES = 65536  # bytes read to tell a JSON or SVG sketch from an image


# ================================================================================================ loading
def load_sketch(
    path: str | os.PathLike,
    width: int,
    height: int,
    *,
    kind: SketchKind = "auto",
    invert: bool | None = None,
    confine: ConfineRoot = None,
) -> np.ndarray:
    """Load a silhouette sketch as a target coverage mask at the camera's resolution.

    Formats (``kind="auto"`` picks by extension ``.json`` / ``.svg``, else by content: ``{`` starts a JSON,
    ``<svg`` an SVG, anything else is read as an image):

    * **Image** (PNG, JPEG, BMP, GIF, TIFF, WebP, PPM/PGM, TGA; other formats are refused). If it has an
      alpha channel that varies (max − min > 0.5), the alpha is the mask (opaque = object) and colours are
      ignored. Otherwise its luminance is used, with polarity chosen by
      the image border: when the median of the outermost pixel ring is light, the drawing is dark-on-light
      (black shape on white paper) and is inverted. ``invert`` forces the polarity either way. Levels are then
      stretched so the border median becomes 0 and the brightest ink 1 (grey paper scans work).
      An image is a filled mask or an outline drawing of closed strokes: the background is flood-filled
      (4-connected) from the image border, and non-ink pixels it cannot reach are *enclosed*. ``"auto"``
      treats the image as an outline when the enclosed area exceeds the ink area (so filled masks with
      small holes stay masks; an annulus whose hole is larger than its ring needs ``kind="mask"``). An
      outline is filled: enclosed pixels are inside, and each stroke is split along its centre line (ink
      pixels nearer the enclosed region than the outside are inside, ties are 0.5), so the silhouette edge
      is the middle of the stroke. Strokes dangling outside are dropped, marks inside are filled. Nested
      outlines (holes) are not supported in outline drawings; draw holes in a mask, SVG or JSON. Thin open
      strokes that enclose nothing raise (a gap leaks the flood fill): close them, or pass ``kind="mask"``.
      An image of another size is accepted when its aspect ratio matches the camera's to within one pixel
      of rounding, and resampled to (width, height) after the steps above (box filter when shrinking,
      bilinear when enlarging).
    * **Polyline JSON** ``{"width": W, "height": H, "loops": [[[x, y], ...], ...], "fill_rule": "evenodd"}``:
      closed loops in pixel coordinates of this camera (centres at +0.5); ``width`` / ``height`` must equal
      the camera's. ``fill_rule`` is optional, ``"evenodd"`` (default: holes need no orientation) or
      ``"nonzero"``. A repeated closing point is allowed; each loop needs ≥ 3 distinct points.
    * **SVG**: ``path`` (M L H V C S Q T A Z, absolute and relative), ``polygon``, ``polyline`` (closed
      implicitly), ``rect`` (rounded too), ``circle`` and ``ellipse`` elements, in ``g`` groups with
      ``transform`` attributes. Every subpath is a closed region regardless of its fill or stroke colour;
      each element's ``fill-rule`` (default ``nonzero``, as in SVG) decides its holes, and the elements are
      united. The ``viewBox`` (else the root ``width`` / ``height``, else the camera size) maps to the full
      image and must have the camera's aspect ratio to within 1 %. Hidden elements (``display:none``,
      ``visibility:hidden``), ``defs``/``clipPath``/``mask`` content, ``image`` (a reference picture to trace
      over) and ``text`` are ignored; ``use`` and nested ``svg`` raise. Inline ``style`` attributes are read,
      ``<style>`` sheets are not. Encodings: UTF-8 (default), UTF-16 with a byte-order mark, US-ASCII,
      ISO-8859-1/-15, Windows-1252; DTD internal subsets and entity declarations are refused.

    Args:
        path: Sketch file.
        width: Camera image width W, pixels.
        height: Camera image height H, pixels.
        kind: ``"auto"``, or force a format: ``"mask"`` / ``"outline"`` (image, no auto-detection),
            ``"polyline"`` (JSON) or ``"svg"``.
        invert: Image polarity: ``None`` auto (see above), ``True`` dark-on-light, ``False`` light-on-dark.
        confine: A folder the sketch file must lie in (symlinks followed); None: no check.

    Returns:
        Target coverage, shape [H, W], float32 in [0, 1] (1 = object), row j = pixel row y ∈ [j, j+1).

    Raises:
        SketchError: unreadable file, wrong size or aspect, inconsistent JSON, unsupported SVG content, an
            outline that encloses nothing, or an empty / full-frame result; the message names the file.
        LimitError: the requested size, the image's declared size, the file size, the nesting depth or the
            vertex count is above its bound in :data:`warpcage.limits.LIMITS`.
        ConfinementError: the file lies outside ``confine``.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise SketchError(f"the sketch path must be a str or os.PathLike, got {type(path).__name__}")
    width, height = _check_size(width, height, path)
    check_confined(path, confine, what="sketch file")
    if kind not in _KINDS:
        raise SketchError(f"kind must be one of {_KINDS}, got {kind!r}", path=path)
    try:
        with open_input_file(path, what="sketch file", error=SketchError) as handle:
            size = os.fstat(handle.fileno()).st_size
            head = handle.read(_SNIFF_BYTES)
            fmt = _sniff_format(os.fspath(path), head) if kind == "auto" else kind
            if fmt in ("polyline", "svg"):
                check_limit(size, "max_text_bytes", f"{fmt} sketch size in bytes", path=path)
                data = head + handle.read(max(size - len(head), 0) + 1)  # read(n) allocates n up front
            else:
                # decode from memory: a chunk that declares more bytes than the file holds (a PNG IDAT of
                # length 2³²-1) then reads what is there instead of making the decoder allocate the declared size
                check_limit(size, "max_image_file_bytes", "sketch image size in bytes", path=path)
                data = head + handle.read(max(size - len(head), 0) + 1)  # read(n) allocates n up front
                check_limit(len(data), "max_image_file_bytes", "sketch image size in bytes", path=path)
                coverage = _load_image(io.BytesIO(data), width, height, path, fmt if fmt != "image" else "auto", invert)
    except OSError as exc:
        raise SketchError(f"cannot read sketch file: {exc.strerror or exc}", path=path) from None
    if fmt == "polyline":
        coverage = _load_polyline_json(data, width, height, path)
    elif fmt == "svg":
        check_limit(len(data), "max_text_bytes", "svg sketch size in bytes", path=path)
        coverage = _coverage(svg_shapes(data, width, height, path), width, height)
    if not np.any(coverage >= 0.5):
        raise SketchError("the sketch is empty: no pixel is at least half inside the silhouette", path=path)
    if np.all(coverage >= 0.5):
        raise SketchError(
            "the sketch covers the whole image; a silhouette needs background around it "
            "(was a background rectangle drawn, or is the polarity wrong?)",
            path=path,
        )
    return coverage.astype(np.float32)


def _sniff_format(path: str, head: bytes) -> str:
    extension = os.path.splitext(path)[1].lower()
    if extension == ".json":
        return "polyline"
    if extension == ".svg":
        return "svg"
    start = head[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if start.startswith(b"{"):
        return "polyline"
    if start.startswith(b"<") and b"<svg" in head:
        return "svg"
    return "image"


# ------------------------------------------------------------------------------------------------ images
def _load_image(handle, width: int, height: int, path, kind: str, invert: bool | None) -> np.ndarray:
    """Decode an image sketch after checking its declared size (the header) against the limits and the camera."""
    try:
        with warnings.catch_warnings(record=True) as decoder_warnings:
            warnings.simplefilter("always")
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the limits below are ours
            with Image.open(handle, formats=_IMAGE_FORMATS) as image:
                image_w, image_h = image.size
                check_limit(image_w, "max_image_side", "sketch image width in pixels", path=path)
                check_limit(image_h, "max_image_side", "sketch image height in pixels", path=path)
                check_limit(image_w * image_h, "max_image_pixels", "sketch image pixels", path=path)
                if min(image_w, image_h) < 1:
                    raise SketchError(f"image declares an empty size {image_w}x{image_h}", path=path)
                if (image_w, image_h) != (width, height) and not (
                    abs(image_h - image_w * height / width) <= 1.0 or abs(image_w - image_h * width / height) <= 1.0
                ):
                    raise SketchError(
                        f"image is {image_w}x{image_h} but the camera is {width}x{height}, and the "
                        "aspect ratios differ; crop or pad the drawing to the camera's aspect ratio",
                        path=path,
                    )
                image.load()
                values, from_alpha = _image_values(image)
    except WarpcageError:
        raise
    except Image.DecompressionBombError:  # Pillow refuses > 2·MAX_IMAGE_PIXELS itself, before we see the size
        pillow_bound = 2 * (Image.MAX_IMAGE_PIXELS or 0)
        if LIMITS.max_image_pixels < pillow_bound:
            raise LimitError(
                f"sketch image pixels: more than {pillow_bound:,}, above the limit max_image_pixels="
                f"{LIMITS.max_image_pixels:,}",
                path=path,
            ) from None
        raise SketchError(
            f"image declares more than {pillow_bound:,} pixels, Pillow's decompression-bomb limit", path=path
        ) from None
    except UnidentifiedImageError:
        raise SketchError(f"not a readable image (supported: {', '.join(_IMAGE_FORMATS)})", path=path) from None
    except Exception as exc:  # a third-party decoder on untrusted bytes: any failure is a bad file
        raise SketchError(f"not a readable image: {_one_line(exc)}", path=path) from None
    for message in dict.fromkeys(_one_line(w.message) for w in decoder_warnings):  # as warpcage warnings
        warnings.warn(WarpcageWarning(f"image decoder: {message}", path=path), stacklevel=3)
    if values.shape != (image_h, image_w):
        raise SketchError(
            f"image decodes to {values.shape[1]}x{values.shape[0]}, not the declared {image_w}x{image_h}", path=path
        )
    if invert is None:
        invert = not from_alpha and float(np.median(values[_border_mask(values.shape)])) > 0.5
    if invert:
        values = 1.0 - values
    background, brightest = float(np.median(values[_border_mask(values.shape)])), float(values.max())
    if brightest - background < 0.25:
        raise SketchError(
            "the image has no shape: nothing differs from the background at the border "
            f"(background {background:.2f}, brightest ink {brightest:.2f})",
            path=path,
        )
    values = np.clip((values - background) / (brightest - background), 0.0, 1.0)
    ink = values >= 0.5
    if kind != "mask":
        outside = _flood(~ink, _border_mask(ink.shape))
        enclosed = ~ink & ~outside
        if kind == "outline" or np.count_nonzero(enclosed) > np.count_nonzero(ink):
            if not enclosed.any():
                raise SketchError(
                    "outline drawing encloses no region: close the strokes (gaps leak the "
                    "background flood fill) or pass kind='mask'",
                    path=path,
                )
            values = _fill_outline(ink, outside, enclosed)
        elif not enclosed.any() and _is_thin(ink):
            raise SketchError(
                "the drawing looks like open outline strokes (thin lines enclosing nothing): "
                "close the outline, or pass kind='mask' if it is a thin filled shape",
                path=path,
            )
    if (image_w, image_h) != (width, height):
        method = Image.Resampling.BOX if image_w > width else Image.Resampling.BILINEAR
        resized = Image.fromarray(values.astype(np.float32)).resize((width, height), method)
        values = np.clip(np.asarray(resized, dtype=np.float64), 0.0, 1.0)
    return values


def _one_line(exc: BaseException | str) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _image_values(image: Image.Image) -> tuple[np.ndarray, bool]:
    """Values in [0, 1] at native size, shape [h, w] float64, and whether they come from the alpha channel."""
    if image.mode in ("P", "PA"):
        image = image.convert("RGBA" if "transparency" in image.info or image.mode == "PA" else "RGB")
    if "A" in image.getbands():
        alpha = np.asarray(image.getchannel("A"), dtype=np.float64) / 255.0
        if alpha.max() - alpha.min() > 0.5:
            return alpha, True
    if image.mode.startswith("I;16") or image.mode == "I":
        return np.clip(np.asarray(image, dtype=np.float64) / 65535.0, 0.0, 1.0), False
    if image.mode == "F":
        return np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0), False
    return np.asarray(image.convert("L"), dtype=np.float64) / 255.0, False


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


# ------------------------------------------------------------------------------------------------ polyline JSON
def _load_polyline_json(data: bytes, width: int, height: int, path) -> np.ndarray:
    doc = parse_json(data, path=path, what="polyline JSON", error=SketchError)
    if not isinstance(doc, dict):
        raise SketchError("polyline JSON must be an object with keys width, height, loops", path=path)
    for key, expected in (("width", width), ("height", height)):
        value = doc.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SketchError(f"polyline JSON needs a numeric {key!r}, got {_short(value)}", path=path)
        if value != expected:
            raise SketchError(
                f"polyline JSON is for a {_short(doc.get('width'))}x{_short(doc.get('height'))} "
                f"image but the camera is {width}x{height}",
                path=path,
            )
    rule = doc.get("fill_rule", "evenodd")
    if not isinstance(rule, str) or rule not in FILL_RULES:
        raise SketchError(f"fill_rule must be one of {FILL_RULES}, got {_short(rule)}", path=path)
    raw_loops = doc.get("loops")
    if not isinstance(raw_loops, list) or not raw_loops:
        raise SketchError("polyline JSON needs a non-empty list 'loops' of [[x, y], ...] loops", path=path)
    total = 0
    for index, raw in enumerate(raw_loops):
        if not isinstance(raw, list):
            raise SketchError(f"loops[{index}] is not a list of [x, y] number pairs", path=path)
        total += len(raw)
        check_limit(total, "max_polyline_vertices", "polyline vertices (all loops)", path=path)
    loops = []
    for index, raw in enumerate(raw_loops):
        try:
            loop = np.array(raw)
        except (TypeError, ValueError, OverflowError):
            loop = np.zeros(0)
        if loop.dtype.kind not in "iuf" or loop.ndim != 2 or loop.shape[1] != 2:
            raise SketchError(f"loops[{index}] must be a list of [x, y] number pairs", path=path)
        loop = loop.astype(np.float64)
        if not np.all(np.abs(loop) <= _MAX_COORDINATE):
            raise SketchError(f"loops[{index}] has coordinates beyond ±{_MAX_COORDINATE:g} pixels", path=path)
        loop = distinct_points(loop)
        if len(loop) < 3:
            raise SketchError(f"loops[{index}] has {len(loop)} distinct points; a loop needs at least 3", path=path)
        loops.append(loop)
    return _coverage([(loops, rule)], width, height)


def _short(value) -> str:
    """A JSON value for a one-line message (long or nested values elided)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value) if isinstance(value, (str, int, float, bool, type(None))) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


# ================================================================================================ rasterising
def mask_outline_loops(mask: np.ndarray, level: float = 0.5, *, tolerance: float = 0.0) -> list[np.ndarray]:
    """Closed sub-pixel contour loops of a coverage mask (marching squares on pixel centres).

    Values are sampled at pixel centres and interpolated linearly along cell edges; the image is padded with
    0, so shapes touching the border get closed along the image edge. Saddle cells are resolved by the mean
    of their four corners. Loops follow the module's orientation: outer boundaries positive shoelace area,
    holes negative.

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
def write_mask_png(mask: np.ndarray, path: str | os.PathLike) -> None:
    """Write a coverage mask as an 8-bit grayscale PNG (0 = background, 255 = object), atomically.

    Args:
        mask: Coverage, shape [H, W], values in [0, 1].
        path: Output PNG file.
    """
    values = _check_mask(mask, "mask")
    if values.size == 0:
        raise SketchError(f"cannot write an empty {values.shape} mask", path=path)
    buffer = io.BytesIO()
    Image.fromarray(np.round(values * 255.0).astype(np.uint8)).save(buffer, format="PNG")
    with atomic_output(path, "wb") as handle:
        handle.write(buffer.getvalue())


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


# ================================================================================================ metrics
def silhouette_iou(alpha: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> float:
    """Intersection over union of two silhouettes binarised at ``threshold`` (value > threshold is inside).

    Args:
        alpha: Rendered alpha (activated opacity accumulated), shape [H, W], in [0, 1].
        target: Target coverage, shape [H, W], in [0, 1].
        threshold: Binarisation level.

    Returns:
        |A ∩ B| / |A ∪ B| in [0, 1]; 1.0 when both silhouettes are empty.
    """
    a, b = _check_pair(alpha, target)
    a, b = a > threshold, b > threshold
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def soft_iou(alpha: np.ndarray, target: np.ndarray) -> float:
    """Soft IoU Σ a·t / Σ (a + t − a·t) of two coverage maps (equals :func:`silhouette_iou` for 0/1 maps).

    Args:
        alpha: Rendered alpha, shape [H, W], in [0, 1].
        target: Target coverage, shape [H, W], in [0, 1].

    Returns:
        Soft IoU in [0, 1]; 1.0 when both maps are all zero. Fractional pixels count as partly disjoint, so
        two identical anti-aliased maps score a little below 1.
    """
    a, b = _check_pair(alpha, target)
    intersection = float(np.sum(a * b))
    union = float(np.sum(a + b - a * b))
    return 1.0 if union == 0.0 else intersection / union


def _check_pair(alpha: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = _check_mask(alpha, "alpha"), _check_mask(target, "target")
    if a.shape != b.shape:
        raise SketchError(f"alpha has shape {a.shape} but target has shape {b.shape}")
    return a, b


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
