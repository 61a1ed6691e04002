"""Sketch readers: :func:`load_sketch` sniffs the format and reads images and polyline JSON (SVG: :mod:`.svg`).

Every size read from a sketch is bounded before anything is allocated (:data:`warpcage.limits.LIMITS`): the
requested and the image's declared width, height and pixel count (``max_image_side``, ``max_image_pixels``,
checked from the image header before decoding), JSON and SVG file sizes (``max_text_bytes``), JSON and SVG
nesting depth (``max_nesting_depth``) and polyline / flattened SVG vertex counts (``max_polyline_vertices``).
"""

from __future__ import annotations

import io
import os
import warnings
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..confine import ConfineRoot, check_confined
from ..errors import LimitError, SketchError, WarpcageError, WarpcageWarning, one_line
from ..json_io import open_input_file, parse_json, short_value
from ..limits import LIMITS, check_limit
from .fill import (
    _MAX_COORDINATE,
    FILL_RULES,
    _border_mask,
    _check_size,
    _coverage,
    _fill_outline,
    _flood,
    _is_thin,
    distinct_points,
)
from .svg import svg_shapes

__all__ = ["SketchKind", "load_sketch"]

SketchKind = Literal["auto", "mask", "outline", "polyline", "svg"]

_KINDS = ("auto", "mask", "outline", "polyline", "svg")
#: Image formats a sketch may be (Pillow plugins); others (EPS through Ghostscript, PSD, ...) are refused.
_IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "GIF", "TIFF", "WEBP", "PPM", "TGA")
_SNIFF_BYTES = 65536  # bytes read to tell a JSON or SVG sketch from an image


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
        raise SketchError(f"not a readable image: {one_line(exc)}", path=path) from None
    for message in dict.fromkeys(one_line(w.message) for w in decoder_warnings):  # as warpcage warnings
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


# ------------------------------------------------------------------------------------------------ polyline JSON
def _load_polyline_json(data: bytes, width: int, height: int, path) -> np.ndarray:
    doc = parse_json(data, path=path, what="polyline JSON", error=SketchError)
    if not isinstance(doc, dict):
        raise SketchError("polyline JSON must be an object with keys width, height, loops", path=path)
    for key, expected in (("width", width), ("height", height)):
        value = doc.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SketchError(f"polyline JSON needs a numeric {key!r}, got {short_value(value)}", path=path)
        if value != expected:
            raise SketchError(
                f"polyline JSON is for a {short_value(doc.get('width'))}x{short_value(doc.get('height'))} "
                f"image but the camera is {width}x{height}",
                path=path,
            )
    rule = doc.get("fill_rule", "evenodd")
    if not isinstance(rule, str) or rule not in FILL_RULES:
        raise SketchError(f"fill_rule must be one of {FILL_RULES}, got {short_value(rule)}", path=path)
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
