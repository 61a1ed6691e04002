"""Sketches: target coverage masks from drawings, and editable drawings from masks.

The user draws the deformed silhouette of the object as seen from one camera. :func:`load_sketch` turns that
drawing (a filled mask image, an outline drawing, a polyline JSON or an SVG) into the target coverage mask of
the silhouette loss. The other way, :func:`mask_outline_loops` and the writers turn a rendered alpha mask into
editable templates (SVG, polyline JSON; PNG through :func:`warpcage.images.write_png`) that the user edits in
any paint or vector program and feeds back through :func:`load_sketch`.

Conventions of the whole package:

* A **sketch** (coverage mask) has shape [H, W], float in [0, 1], 1 = object, at the camera's resolution;
  row j is pixel row y ∈ [j, j+1).
* Coordinates are image pixels as in warpcage cameras (OpenCV): x right, y down, pixel (i, j) covers
  [i, i+1) × [j, j+1) with its centre at (i + 0.5, j + 0.5), so a W×H image spans [0, W] × [0, H].
* **Loops** are closed polygons, shape [M, 2] float64 (x, y), the closing point not repeated. Outer boundaries
  have a positive shoelace area ½·Σ(x_k·y_{k+1} − x_{k+1}·y_k) in these y-down coordinates (they run clockwise
  as displayed), holes a negative one; so both the even-odd and the nonzero fill rule fill them right.
* Every size read from a file is bounded before anything is allocated (:data:`warpcage.limits.LIMITS`).

Modules: :mod:`.readers` (:func:`load_sketch`, image and polyline-JSON readers), :mod:`.svg` (the SVG reader),
:mod:`.fill` (polygon and outline-drawing filling), :mod:`.outline` (contours and template writers),
:mod:`.metrics` (IoU).
"""

from .fill import FillRule, rasterize_loops
from .metrics import silhouette_iou, soft_iou
from .outline import mask_outline_loops, write_outline_svg, write_polyline_json
from .readers import SketchKind, load_sketch

__all__ = [
    "FillRule",
    "SketchKind",
    "load_sketch",
    "mask_outline_loops",
    "rasterize_loops",
    "silhouette_iou",
    "soft_iou",
    "write_outline_svg",
    "write_polyline_json",
]
