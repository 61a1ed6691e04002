"""Tests of warpcage.sketch: rasterising, contours, sketch formats, writers and IoU metrics."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from PIL import Image, ImageDraw

from warpcage.errors import OutputError, SketchError
from warpcage.images import write_png
from warpcage.sketch import (
    load_sketch,
    mask_outline_loops,
    rasterize_loops,
    silhouette_iou,
    soft_iou,
    write_outline_svg,
    write_polyline_json,
)


# ------------------------------------------------------------------------------------------------ references
def shoelace_area(loop: np.ndarray) -> float:
    """Signed area ½Σ(x_k y_{k+1} − x_{k+1} y_k), float64 (positive for outer loops in y-down pixels)."""
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def clip_polygon_to_box(polygon: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Sutherland–Hodgman clipping of a convex polygon against an axis-aligned box, float64."""
    points = list(map(tuple, polygon))
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        keeps = [(p[axis] <= bound) if keep_less else (p[axis] >= bound) for p in points]
        clipped = []
        for i, current in enumerate(points):
            previous = points[i - 1]
            if keeps[i] != keeps[i - 1]:
                t = (bound - previous[axis]) / (current[axis] - previous[axis])
                clipped.append(tuple(np.add(previous, t * np.subtract(current, previous))))
            if keeps[i]:
                clipped.append(current)
        points = clipped
        if not points:
            break
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def coverage_ref(polygon: np.ndarray, width: int, height: int) -> np.ndarray:
    """Exact per-pixel area of a convex polygon (clip against each pixel square), float64 twin."""
    out = np.zeros((height, width))
    for j in range(height):
        for i in range(width):
            piece = clip_polygon_to_box(polygon, i, j, i + 1, j + 1)
            out[j, i] = abs(shoelace_area(piece)) if len(piece) >= 3 else 0.0
    return out


def regular_polygon(cx: float, cy: float, radius: float, count: int = 1024, phase: float = 0.0) -> np.ndarray:
    """Regular polygon with positive shoelace area in y-down pixel coordinates."""
    theta = phase + 2 * np.pi * np.arange(count) / count
    return np.stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta)], axis=1)


def star(cx: float, cy: float, outer: float, inner: float, points: int = 5) -> np.ndarray:
    theta = np.pi * np.arange(2 * points) / points
    radius = np.where(np.arange(2 * points) % 2 == 0, outer, inner)
    return np.stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta)], axis=1)


def disc_mask(width: int, height: int, cx: float, cy: float, radius: float) -> np.ndarray:
    """Disc coverage by 8×8 supersampling, float64 (independent of the rasteriser)."""
    s = (np.arange(8) + 0.5) / 8
    ys = (np.arange(height)[:, None] + s[None, :]).ravel()
    xs = (np.arange(width)[:, None] + s[None, :]).ravel()
    inside = (xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2 <= radius**2
    return inside.reshape(height, 8, width, 8).mean(axis=(1, 3))


SHAPES = {
    "disc": [regular_polygon(40, 30, 17.3)],
    "star": [star(40, 32, 24, 10)],
    "annulus": [regular_polygon(40, 32, 22), regular_polygon(41, 31, 9)[::-1]],
}


def raises_for(path):
    return pytest.raises(SketchError, match=re.escape(os.fspath(path)))


# ------------------------------------------------------------------------------------------------ rasteriser
def test_rasterize_rectangle_has_exact_fractional_edges():
    coverage = rasterize_loops([np.array([[2.3, 1.5], [7.6, 1.5], [7.6, 6.5], [2.3, 6.5]])], 10, 8)
    expected = np.zeros((8, 10))
    expected[2:6, 3:7] = 1.0
    expected[2:6, 2], expected[2:6, 7] = 0.7, 0.6
    expected[1, 3:7] = expected[6, 3:7] = 0.5
    expected[1, 2] = expected[6, 2] = 0.35
    expected[1, 7] = expected[6, 7] = 0.3
    np.testing.assert_allclose(coverage, expected, atol=1e-12)


def test_rasterize_convex_polygon_matches_exact_clipping():
    polygon = np.array([[1.2, 2.7], [9.9, 0.4], [13.3, 7.1], [6.6, 11.8], [0.7, 9.1]])
    coverage = rasterize_loops([polygon], 14, 12)
    reference = coverage_ref(polygon, 14, 12)
    np.testing.assert_allclose(coverage, reference, atol=0.005)
    assert abs(coverage.sum() - shoelace_area(polygon)) < 1e-9  # midpoint rule between vertex heights is exact
    assert np.count_nonzero((coverage > 0.02) & (coverage < 0.98)) > 20  # anti-aliased edge pixels


def test_rasterize_nonconvex_area_and_orientation():
    shape = star(20.2, 19.7, 15.5, 6.1, points=7)
    for loop in (shape, shape[::-1]):
        for rule in ("evenodd", "nonzero"):
            assert abs(rasterize_loops([loop], 40, 40, fill_rule=rule).sum() - abs(shoelace_area(shape))) < 1e-9


def test_rasterize_disc_area_and_soft_edge():
    radius = 13.7
    polygon = regular_polygon(20.4, 19.1, radius, count=4096)
    coverage = rasterize_loops([polygon], 40, 40)
    assert abs(coverage.sum() - shoelace_area(polygon)) < 1e-9
    assert abs(coverage.sum() - np.pi * radius**2) < 1e-3  # the 4096-gon is 2.3e-4 px² short of the disc
    j, i = np.nonzero((coverage > 0.01) & (coverage < 0.99))
    distance = np.hypot(i + 0.5 - 20.4, j + 0.5 - 19.1)
    assert len(i) > 50 and np.all(np.abs(distance - radius) < 0.75)
    np.testing.assert_allclose(coverage, disc_mask(40, 40, 20.4, 19.1, radius), atol=0.07)


def test_fill_rules_overlap_and_holes():
    a = np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 12.0], [2.0, 12.0]])
    b = a + 5.0
    nonzero = rasterize_loops([a, b], 20, 20, fill_rule="nonzero")
    evenodd = rasterize_loops([a, b], 20, 20, fill_rule="evenodd")
    assert nonzero[9, 9] == 1.0 and evenodd[9, 9] == 0.0
    assert nonzero.sum() == pytest.approx(175.0) and evenodd.sum() == pytest.approx(150.0)
    hole = np.array([[5.0, 5.0], [5.0, 9.0], [9.0, 9.0], [9.0, 5.0]])  # opposite orientation
    for rule in ("evenodd", "nonzero"):
        holed = rasterize_loops([a, hole], 20, 20, fill_rule=rule)
        assert holed[6, 6] == 0.0 and holed.sum() == pytest.approx(84.0)


def test_rasterize_clips_to_image_and_handles_no_loops():
    big = np.array([[-5.0, -3.0], [8.5, -3.0], [8.5, 4.25], [-5.0, 4.25]])
    coverage = rasterize_loops([big], 6, 6)
    assert coverage.sum() == pytest.approx(6 * 4.25)
    assert coverage[4, 0] == pytest.approx(0.25)
    assert np.array_equal(rasterize_loops([], 6, 5), np.zeros((5, 6)))
    with pytest.raises(SketchError):
        rasterize_loops([np.array([[0.0, 0.0], [1.0, 1.0]])], 6, 6)
    with pytest.raises(SketchError):
        rasterize_loops([big], 6, 6, fill_rule="winding")


# ------------------------------------------------------------------------------------------------ contours
def test_outline_loops_are_oriented_and_subpixel():
    mask = disc_mask(64, 64, 31.3, 33.8, 19.4)
    loops = mask_outline_loops(mask)
    assert len(loops) == 1 and shoelace_area(loops[0]) > 0
    assert np.abs(np.hypot(*(loops[0] - [31.3, 33.8]).T) - 19.4).max() < 0.15  # linear interpolation bias
    holed = rasterize_loops(SHAPES["annulus"], 80, 64)
    areas = sorted(shoelace_area(loop) for loop in mask_outline_loops(holed))
    assert len(areas) == 2 and areas[0] < 0 < areas[1]
    assert areas[0] == pytest.approx(-np.pi * 81, rel=0.02) and areas[1] == pytest.approx(np.pi * 484, rel=0.01)


def test_outline_loops_edge_cases():
    assert mask_outline_loops(np.zeros((5, 7))) == []
    assert mask_outline_loops(np.zeros((0, 0))) == []
    single = np.zeros((5, 7))
    single[2, 3] = 1.0
    (diamond,) = mask_outline_loops(single)
    assert shoelace_area(diamond) == pytest.approx(0.5)
    np.testing.assert_allclose(diamond.mean(axis=0), [3.5, 2.5])
    (border,) = mask_outline_loops(np.ones((4, 6)))  # closed along the image edge, corners cut by 1/8 each
    assert shoelace_area(border) == pytest.approx(24.0 - 0.5)
    assert border[:, 0].min() == 0.0 and border[:, 0].max() == 6.0
    assert len(mask_outline_loops(np.array([[1.0, 0.0], [0.0, 1.0]]))) == 2  # saddle, centre outside
    assert len(mask_outline_loops(np.array([[1.0, 0.4], [0.4, 1.0]]))) == 1  # saddle, centre inside
    with pytest.raises(SketchError):
        mask_outline_loops(np.ones((3, 3)), level=1.0)
    with pytest.raises(SketchError):
        mask_outline_loops(np.full((3, 3), 2.0))


def test_outline_loop_simplification_keeps_shape():
    mask = rasterize_loops(SHAPES["star"], 80, 64)
    dense, sparse = mask_outline_loops(mask)[0], mask_outline_loops(mask, tolerance=0.3)[0]
    assert len(sparse) < len(dense) / 2
    assert silhouette_iou(rasterize_loops([sparse], 80, 64), mask) > 0.97


# ------------------------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_svg_and_json_round_trips(tmp_path, name):
    mask = rasterize_loops(SHAPES[name], 80, 64)
    loops = mask_outline_loops(mask)
    write_outline_svg(loops, 80, 64, tmp_path / "t.svg")
    write_polyline_json(loops, 80, 64, tmp_path / "t.json")
    for file in ("t.svg", "t.json"):
        loaded = load_sketch(tmp_path / file, 80, 64)
        assert loaded.dtype == np.float32 and loaded.shape == (64, 80)
        assert silhouette_iou(loaded, mask) > 0.98
        assert np.abs(loaded - mask).mean() < 0.005 and abs(loaded.sum() - mask.sum()) < 0.01 * mask.sum()


def test_png_round_trip_and_writer(tmp_path):
    mask = disc_mask(48, 40, 22.2, 19.9, 12.5)
    write_png(mask, tmp_path / "m.png")
    with Image.open(tmp_path / "m.png") as image:
        assert image.mode == "L" and image.size == (48, 40)
        np.testing.assert_array_equal(np.asarray(image), np.round(mask * 255).astype(np.uint8))
    np.testing.assert_allclose(load_sketch(tmp_path / "m.png", 48, 40), mask, atol=0.6 / 255)
    assert sorted(os.listdir(tmp_path)) == ["m.png"]  # no temporary leftovers


def test_svg_template_with_reference_image(tmp_path):
    mask = rasterize_loops(SHAPES["disc"], 80, 64)
    write_png(mask, tmp_path / "render.png")
    write_outline_svg(
        mask_outline_loops(mask, tolerance=0.1),
        80,
        64,
        tmp_path / "sub" / "t.svg",
        reference_image=tmp_path / "render.png",
    )
    assert 'href="../render.png"' in (tmp_path / "sub" / "t.svg").read_text()
    assert silhouette_iou(load_sketch(tmp_path / "sub" / "t.svg", 80, 64), mask) > 0.98
    write_outline_svg([], 80, 64, tmp_path / "empty.svg")  # N = 0 loops: a blank template
    with raises_for(tmp_path / "empty.svg"):
        load_sketch(tmp_path / "empty.svg", 80, 64)
    with pytest.raises(SketchError):
        write_outline_svg([np.array([[0.0, 0.0], [np.nan, 1.0], [2.0, 0.0]])], 80, 64, tmp_path / "x.svg")
    with pytest.raises(OutputError, match="non-finite"):
        write_png(np.full((4, 4), np.nan), tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------------------------ images
def save(array: np.ndarray, path, mode: str | None = None, **kwargs):
    image = Image.fromarray(np.round(np.clip(array, 0, 1) * 255).astype(np.uint8))
    (image.convert(mode) if mode else image).save(path, **kwargs)
    return path


def test_image_polarities_and_alpha(tmp_path, rng):
    mask = disc_mask(48, 40, 20.5, 21.0, 11.0)
    colour = rng.uniform(0, 1, (40, 48, 3))
    rgba = np.dstack([colour, mask])
    cases = {
        "white_on_black.png": save(mask, tmp_path / "white_on_black.png"),
        "black_on_white.png": save(np.dstack([1 - mask] * 3), tmp_path / "black_on_white.png"),
        "alpha.png": save(rgba, tmp_path / "alpha.png"),
        "opaque_rgba.png": save(np.dstack([mask, mask, mask, np.ones_like(mask)]), tmp_path / "opaque_rgba.png"),
        "grey_paper.png": save(0.8 - 0.7 * mask, tmp_path / "grey_paper.png"),
    }
    Image.fromarray(np.round(mask * 65535).astype(np.uint16)).save(tmp_path / "grey16.png")
    Image.fromarray(np.dstack([np.full_like(mask, 128), np.round(mask * 255)]).astype(np.uint8), "LA").save(
        tmp_path / "grey_alpha.png"
    )
    palette = Image.fromarray((mask > 0.5).astype(np.uint8), "P")
    palette.putpalette([0, 0, 0, 255, 0, 0])
    palette.save(tmp_path / "palette.png", transparency=0)  # index 0 transparent: alpha mask, both red and black
    cases.update({name: tmp_path / name for name in ("grey16.png", "grey_alpha.png")})
    for name, path in cases.items():
        np.testing.assert_allclose(load_sketch(path, 48, 40), mask, atol=2.5 / 255, err_msg=name)
    np.testing.assert_array_equal(load_sketch(tmp_path / "palette.png", 48, 40), mask > 0.5)
    jpeg = save(np.dstack([1 - mask] * 3), tmp_path / "photo.jpg", quality=90)
    assert silhouette_iou(load_sketch(jpeg, 48, 40), mask) > 0.97


def test_image_forced_polarity(tmp_path):
    mask = np.zeros((30, 40))
    mask[5:, 8:] = 1.0  # object touching three borders: auto polarity would call it the background
    path = save(mask, tmp_path / "big.png")
    np.testing.assert_array_equal(load_sketch(path, 40, 30, invert=False), mask)
    np.testing.assert_array_equal(load_sketch(save(1 - mask, tmp_path / "inv.png"), 40, 30, invert=True), mask)


def test_image_resampled_when_aspect_matches(tmp_path):
    reference = disc_mask(64, 36, 30.0, 18.0, 11.0)
    big = save(disc_mask(128, 72, 60.0, 36.0, 22.0), tmp_path / "big.png")
    near = save(disc_mask(100, 56, 46.875, 28.0, 17.1875), tmp_path / "near.png")  # 64/36·56 = 99.6
    small = save(disc_mask(32, 18, 15.0, 9.0, 5.5), tmp_path / "small.png")
    assert silhouette_iou(load_sketch(big, 64, 36), reference) > 0.98
    assert silhouette_iou(load_sketch(near, 64, 36), reference) > 0.95
    assert silhouette_iou(load_sketch(small, 64, 36), reference) > 0.9
    wrong = save(disc_mask(64, 64, 30, 30, 10), tmp_path / "square.png")
    with raises_for(wrong):
        load_sketch(wrong, 64, 36)


def ring_image(size: int, radius: float, stroke: int, gap: bool = False, dark_on_light: bool = False) -> Image.Image:
    image = Image.new("L", (size, size), 255 if dark_on_light else 0)
    draw = ImageDraw.Draw(image)
    box = [size / 2 - radius, size / 2 - radius, size / 2 + radius, size / 2 + radius]
    ink = 0 if dark_on_light else 255
    if gap:
        draw.arc(box, 20, 340, fill=ink, width=stroke)
    else:
        draw.ellipse(box, outline=ink, width=stroke)
    return image


@pytest.mark.parametrize("dark_on_light", [False, True])
def test_outline_drawing_is_filled_to_stroke_centre(tmp_path, dark_on_light):
    image = ring_image(64, 22, 3, dark_on_light=dark_on_light)
    ImageDraw.Draw(image).line([(2, 60), (12, 52)], fill=0 if dark_on_light else 255, width=2)  # stray stroke
    image.save(tmp_path / "ring.png")
    filled = load_sketch(tmp_path / "ring.png", 64, 64)
    centre_line = disc_mask(64, 64, 32.5, 32.5, 22 - 1.0)
    assert silhouette_iou(filled, centre_line) > 0.97
    assert filled[32, 32] == 1.0 and filled[58, 5] == 0.0 and filled[1, 1] == 0.0
    as_mask = load_sketch(tmp_path / "ring.png", 64, 64, kind="mask")
    assert as_mask[32, 32] == 0.0 and silhouette_iou(as_mask, centre_line) < 0.3


def test_mask_with_small_hole_stays_a_mask(tmp_path):
    mask = rasterize_loops([regular_polygon(32, 32, 20), regular_polygon(32, 32, 6)[::-1]], 64, 64)
    loaded = load_sketch(save(mask, tmp_path / "holed.png"), 64, 64)
    assert loaded[32, 32] == 0.0
    np.testing.assert_allclose(loaded, mask, atol=0.6 / 255)


def test_open_outline_is_rejected(tmp_path):
    ring_image(64, 22, 2, gap=True).save(tmp_path / "open.png")
    for kind in ("auto", "outline"):
        with raises_for(tmp_path / "open.png"):
            load_sketch(tmp_path / "open.png", 64, 64, kind=kind)


# ------------------------------------------------------------------------------------------------ SVG
def svg(tmp_path, body: str, view_box: str | None = "0 0 64 64", attributes: str = ""):
    path = tmp_path / "s.svg"
    view = f' viewBox="{view_box}"' if view_box is not None else ""
    path.write_text(f'<svg xmlns="http://www.w3.org/2000/svg"{view} {attributes}>{body}</svg>')
    return path


def test_svg_shapes_areas(tmp_path):
    cases = {
        '<circle cx="30" cy="31" r="14.5"/>': np.pi * 14.5**2,
        '<ellipse cx="32" cy="30" rx="20" ry="9"/>': np.pi * 180,
        '<rect x="10" y="12" width="30" height="20" rx="5"/>': 600 - (4 - np.pi) * 25,
        '<rect x="10.5" y="12" width="30" height="20"/>': 600.0,
        '<polygon points="10,10 50,12 30,50"/>': abs(shoelace_area(np.array([[10, 10], [50, 12], [30, 50.0]]))),
        '<path d="M 12 32 A 20 20 0 0 1 52 32 Z"/>': np.pi * 200,
        '<path d="M12,32a20,20,0,0140,0z"/>': np.pi * 200,  # compact arc flags, as Inkscape writes them
        '<path d="M12 32 A 10 10 0 0 0 52 32 Z"/>': np.pi * 200,  # radii too small: scaled up to 20
    }
    for body, area in cases.items():
        assert load_sketch(svg(tmp_path, body), 64, 64).sum() == pytest.approx(area, rel=2e-3), body


def test_svg_path_commands_absolute_relative_and_curves(tmp_path):
    polygon = rasterize_loops([np.array([[10, 10], [40, 10], [40, 30], [25, 45], [10, 30.0]])], 64, 64)
    for d in (
        "M10 10 L40 10 L40 30 L25 45 L10 30 Z",
        "m10,10 30,0 0,20 -15,15 -15-15z",
        "M10 10H40V30L25 45L10 30z",
        "M 10 10 h 30 v 20 l -15 15 l -15 -15 Z",
    ):
        np.testing.assert_allclose(load_sketch(svg(tmp_path, f'<path d="{d}"/>'), 64, 64), polygon, atol=1e-6)
    p = np.array([[8.0, 40.0], [15.0, 5.0], [50.0, 5.0], [56.0, 30.0]])
    t = np.linspace(0, 1, 20001)[:, None]
    dense = (1 - t) ** 3 * p[0] + 3 * (1 - t) ** 2 * t * p[1] + 3 * (1 - t) * t**2 * p[2] + t**3 * p[3]
    cubic = load_sketch(svg(tmp_path, '<path d="M8 40 C15 5 50 5 56 30 Z"/>'), 64, 64)
    assert cubic.sum() == pytest.approx(abs(shoelace_area(dense)), rel=3e-3)
    q = (1 - t) ** 2 * p[0] + 2 * (1 - t) * t * np.array([30.0, -5.0]) + t**2 * np.array([56.0, 20.0])
    quadratic = load_sketch(svg(tmp_path, '<path d="M8 40 q22 -45 48 -20 z"/>'), 64, 64)
    assert quadratic.sum() == pytest.approx(abs(shoelace_area(q)), rel=3e-3)
    smooth = load_sketch(svg(tmp_path, '<path d="M8 30 C8 10 28 10 28 30 S48 50 48 30 V60 H8 Z"/>'), 64, 64)
    explicit = load_sketch(svg(tmp_path, '<path d="M8 30 C8 10 28 10 28 30 C28 50 48 50 48 30 V60 H8 Z"/>'), 64, 64)
    np.testing.assert_allclose(smooth, explicit, atol=1e-9)
    smooth_q = load_sketch(svg(tmp_path, '<path d="M8 30 Q18 10 28 30 T48 30 V60 H8 Z"/>'), 64, 64)
    explicit_q = load_sketch(svg(tmp_path, '<path d="M8 30 Q18 10 28 30 Q38 50 48 30 V60 H8 Z"/>'), 64, 64)
    np.testing.assert_allclose(smooth_q, explicit_q, atol=1e-9)


def test_svg_viewbox_transforms_and_fill_rule(tmp_path):
    scaled = load_sketch(svg(tmp_path, '<rect x="8" y="8" width="16" height="8"/>', "0 0 32 32"), 64, 64)
    assert scaled.sum() == pytest.approx(512.0) and scaled[16:32, 16:48].min() == 1.0
    grouped = (
        '<g transform="translate(16 0) scale(2)"><g transform="rotate(90 8 8)">'
        '<rect x="4" y="6" width="8" height="4"/></g></g>'
    )
    expected = np.zeros((64, 64))
    expected[8:24, 28:36] = 1.0  # rotate about (8, 8): x' = 16 - y, y' = x; then ×2 and +16 in x
    np.testing.assert_allclose(load_sketch(svg(tmp_path, grouped), 64, 64), expected, atol=1e-9)
    matrix = load_sketch(
        svg(tmp_path, '<rect transform="matrix(1 0 0.5 1 0 0)" x="10" y="10" width="20" height="20"/>'), 64, 64
    )
    assert matrix.sum() == pytest.approx(400.0)
    chain = "translate(30 28) rotate(30) skewX(10) skewY(-5) scale(1.5 0.75)"
    c30, s30, t10, t5 = np.cos(np.pi / 6), np.sin(np.pi / 6), np.tan(np.radians(10)), np.tan(np.radians(-5))
    composed = (
        np.array([[1, 0, 30], [0, 1, 28], [0, 0, 1.0]])
        @ np.array([[c30, -s30, 0], [s30, c30, 0], [0, 0, 1]])
        @ np.array([[1, t10, 0], [0, 1, 0], [0, 0, 1]])
        @ np.array([[1, 0, 0], [t5, 1, 0], [0, 0, 1]])
        @ np.diag([1.5, 0.75, 1.0])
    )
    values = " ".join(f"{v:.12f}" for v in composed[:2].T.ravel())
    rect = 'x="-8" y="-10" width="16" height="20"/>'
    np.testing.assert_allclose(
        load_sketch(svg(tmp_path, f'<rect transform="{chain}" {rect}'), 64, 64),
        load_sketch(svg(tmp_path, f'<rect transform="matrix({values})" {rect}'), 64, 64),
        atol=1e-9,
    )
    rings = "M10 10 H54 V54 H10 Z M20 20 H44 V44 H20 Z"
    assert load_sketch(svg(tmp_path, f'<path d="{rings}"/>'), 64, 64).sum() == pytest.approx(44**2)
    evenodd = load_sketch(svg(tmp_path, f'<g style="fill-rule:evenodd"><path d="{rings}"/></g>'), 64, 64)
    assert evenodd.sum() == pytest.approx(44**2 - 24**2) and evenodd[32, 32] == 0.0


def test_svg_ignores_hidden_reference_and_metadata(tmp_path):
    body = (
        '<sodipodi:namedview xmlns:sodipodi="http://sodipodi.sourceforge.net/DTD/sodipodi-0.dtd"/>'
        '<defs><rect id="r" width="64" height="64"/></defs>'
        '<image href="render.png" x="0" y="0" width="64" height="64"/>'
        '<text x="5" y="5">note</text>'
        '<g style="display:none"><rect width="64" height="64"/></g>'
        '<rect width="64" height="64" visibility="hidden"/>'
        '<g><rect x="10" y="10" width="20" height="20" fill="none" stroke="black"/></g>'
    )
    assert load_sketch(svg(tmp_path, body), 64, 64).sum() == pytest.approx(400.0)
    rect = '<rect x="4" y="4" width="20" height="20"/>'
    mm = 96 / 25.4  # no viewBox: user units are px of a 32 mm wide document
    sized = svg(tmp_path, rect, view_box=None, attributes='width="32mm" height="32mm"')
    assert load_sketch(sized, 64, 64).sum() == pytest.approx(400 * (64 / (32 * mm)) ** 2)
    assert load_sketch(svg(tmp_path, rect, view_box=None), 64, 64).sum() == pytest.approx(400.0)


# ------------------------------------------------------------------------------------------------ errors
def test_every_bad_input_raises_sketch_error_naming_the_file(tmp_path):
    polyline = {"width": 32, "height": 24, "loops": [[[2, 2], [20, 2], [20, 20]]]}
    bad_json = {
        "syntax.json": "{not json",
        "array.json": "[1, 2]",
        "no_loops.json": json.dumps({"width": 32, "height": 24}),
        "empty_loops.json": json.dumps({**polyline, "loops": []}),
        "size.json": json.dumps({**polyline, "width": 64}),
        "no_height.json": json.dumps({"width": 32, "loops": polyline["loops"]}),
        "short.json": json.dumps({**polyline, "loops": [[[1, 1], [5, 5], [1, 1]]]}),
        "nan.json": '{"width": 32, "height": 24, "loops": [[[1, 1], [NaN, 5], [9, 1]]]}',
        "text.json": json.dumps({**polyline, "loops": [[[1, 1], ["a", 5], [9, 1]]]}),
        "triples.json": json.dumps({**polyline, "loops": [[[1, 1, 0], [5, 5, 0], [9, 1, 0]]]}),
        "rule.json": json.dumps({**polyline, "fill_rule": "winding"}),
        "outside.json": json.dumps({**polyline, "loops": [[[40, 2], [50, 2], [50, 20]]]}),
    }
    rect = '<rect x="2" y="2" width="10" height="10"/>'
    bad_svg = {
        "xml.svg": "<svg><path d='M0 0'",
        "root.svg": '<html xmlns="http://www.w3.org/2000/svg"></html>',
        "command.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><path d="M1 1 B 5 5"/></svg>',
        "number.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><path d="M1 1 L x 5"/></svg>',
        "flag.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><path d="M1 1 A5 5 0 2 1 9 9"/></svg>',
        "use.svg": f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24">{rect}<use href="#r"/></svg>',
        "nothing.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><g/></svg>',
        "aspect.svg": f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 32">{rect}</svg>',
        "transform.svg": f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><g transform="shear(2)">'
        f"{rect}</g></svg>",
        "percent.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><rect width="50%" height="5"/>'
        "</svg>",
        "full.svg": '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24"><rect width="32" height="24"/></svg>',
    }
    files = {**bad_json, **bad_svg}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG not really an image")
    save(np.zeros((24, 32)), tmp_path / "black.png")
    save(np.ones((24, 32)), tmp_path / "white.png")
    for name in [*files, "garbage.png", "black.png", "white.png", "missing.png"]:
        with raises_for(tmp_path / name):
            load_sketch(tmp_path / name, 32, 24)
    json_path = tmp_path / "good.json"
    json_path.write_text(json.dumps(polyline))
    assert load_sketch(json_path, 32, 24).sum() == pytest.approx(162.0)
    for kwargs in ({"kind": "bitmap"}, {"width": 0}):
        with raises_for(json_path):
            load_sketch(json_path, **{"width": 32, "height": 24, **kwargs})
    with raises_for(json_path):
        load_sketch(json_path, 32, 24, kind="svg")


# ------------------------------------------------------------------------------------------------ metrics
def test_iou_known_cases():
    a = np.zeros((10, 10))
    b = np.zeros((10, 10))
    a[0:4, 0:4] = 1.0
    b[0:4, 2:6] = 1.0
    assert silhouette_iou(a, b) == pytest.approx(1 / 3)
    assert soft_iou(a, b) == pytest.approx(1 / 3)
    assert silhouette_iou(a, a) == 1.0 and silhouette_iou(a, np.roll(a, 5, axis=1)) == 0.0
    empty = np.zeros((3, 3))
    assert silhouette_iou(empty, empty) == 1.0 and soft_iou(empty, empty) == 1.0
    assert silhouette_iou(np.full((4, 4), 0.6), np.ones((4, 4))) == 1.0
    assert silhouette_iou(np.full((4, 4), 0.6), np.ones((4, 4)), threshold=0.7) == 0.0
    assert soft_iou(np.full((4, 4), 0.5), np.ones((4, 4))) == pytest.approx(0.5)
    assert soft_iou(np.full((4, 4), 0.5), np.full((4, 4), 0.5)) == pytest.approx(0.25 / 0.75)
    with pytest.raises(SketchError):
        silhouette_iou(a, np.zeros((10, 11)))
    with pytest.raises(SketchError):
        soft_iou(a, np.full((10, 10), np.nan))
    with pytest.raises(SketchError):
        silhouette_iou(np.zeros(10), np.zeros(10))


def test_iou_accepts_warp_host_arrays():
    import warp as wp

    a = np.zeros((6, 6), dtype=np.float32)
    a[1:4, 1:4] = 1.0
    assert silhouette_iou(wp.array(a, device="cpu"), a) == 1.0
