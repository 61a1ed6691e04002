"""Issue 10 "Trust" for the small readers: bounded JSON, sketches (images, polyline JSON, SVG), the rasteriser's
memory and exactness, cameras, keyframes (relative paths, confinement, typed fields), guidance manifests (paths
stay in the model folder) and schedule lengths.

Each test states a property a new instance of a known crash class would break: sizes are checked before
allocation (LimitError), parsers never recurse without bound, every failure is one project error naming the file.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import time
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import warpcage.json_io as json_io
import warpcage.sketch.fill as sketch_module
from warpcage.animation import Keyframe, load_keyframes
from warpcage.camera import Camera
from warpcage.errors import (
    CameraError,
    ConfinementError,
    LimitError,
    ModelError,
    SketchError,
    WarpcageError,
)
from warpcage.guidance import schedule as S
from warpcage.guidance.manifest import load_manifest
from warpcage.images import write_png
from warpcage.json_io import parse_json, read_json
from warpcage.limits import limits_overridden
from warpcage.sketch import load_sketch, rasterize_loops, write_polyline_json

SVG_HEAD = '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 24">'
TRIANGLE = '<path d="M 4 4 L 28 4 L 16 20 Z"/>'


def cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def shoelace(loop: np.ndarray) -> float:
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def clip_to_box(polygon: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Sutherland–Hodgman against a box (exact area for any subject polygon, the box being convex)."""
    points = list(map(tuple, polygon))
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        inside = [(p[axis] <= bound) if keep_less else (p[axis] >= bound) for p in points]
        clipped = []
        for i, current in enumerate(points):
            previous = points[i - 1]
            if inside[i] != inside[i - 1]:
                t = (bound - previous[axis]) / (current[axis] - previous[axis])
                clipped.append(tuple(np.add(previous, t * np.subtract(current, previous))))
            if inside[i]:
                clipped.append(current)
        points = clipped
        if not points:
            break
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def supersampled(loops, rule: str, width: int, height: int, samples: int = 32) -> np.ndarray:
    """Coverage by point sampling the winding number (independent of the rasteriser)."""
    offsets = (np.arange(samples) + 0.5) / samples
    px, py = np.meshgrid((np.arange(width)[:, None] + offsets).ravel(), (np.arange(height)[:, None] + offsets).ravel())
    winding = np.zeros(px.shape, dtype=np.int64)
    for loop in loops:
        for (xa, ya), (xb, yb) in zip(loop, np.roll(loop, -1, axis=0)):
            cross = (xb - xa) * (py - ya) - (px - xa) * (yb - ya)
            winding += ((ya <= py) & (yb > py) & (cross > 0)).astype(np.int64)
            winding -= ((yb <= py) & (ya > py) & (cross < 0)).astype(np.int64)
    inside = (winding != 0) if rule == "nonzero" else (winding % 2 != 0)
    return inside.reshape(height, samples, width, samples).mean(axis=(1, 3))


def png_declaring(width: int, height: int) -> bytes:
    """A tiny valid PNG whose header is patched to declare ``width`` × ``height`` (CRC fixed)."""
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(buffer, format="PNG")
    data = buffer.getvalue()
    ihdr = bytearray(data[16:29])
    ihdr[0:8] = struct.pack(">II", width, height)
    return data[:16] + bytes(ihdr) + struct.pack(">I", zlib.crc32(b"IHDR" + bytes(ihdr))) + data[33:]


@contextlib.contextmanager
def traced():
    """Trace Python allocations in the block; yields a function giving the peak in bytes."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    peak = [0]
    try:
        yield lambda: peak[0]
    finally:
        peak[0] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()


def write(folder, name: str, data) -> str:
    path = os.path.join(folder, name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as handle:
        handle.write(data.encode() if isinstance(data, str) else data)
    return path


# ============================================================================================ bounded JSON
def nesting(value) -> int:
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (list, dict)):
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.text(alphabet='ab"\\[]{}é\n', max_size=6)),
    lambda children: st.one_of(
        st.lists(children, max_size=3), st.dictionaries(st.text(alphabet='k"\\[{', max_size=3), children, max_size=3)
    ),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None)
@given(value=json_values, chunk=st.sampled_from((1, 2, 3, 5, 1 << 22)), ascii_only=st.booleans())
def test_nesting_scan_matches_the_parsed_depth(value, chunk, ascii_only):
    """The linear pre-scan counts brackets outside strings exactly, escaped quotes and chunk borders included."""
    data = json.dumps(value, ensure_ascii=ascii_only).encode()
    saved = json_io._SCAN_CHUNK
    json_io._SCAN_CHUNK = chunk
    try:
        assert json_io._nesting_depth(data, 10**6)[0] == nesting(value)
    finally:
        json_io._SCAN_CHUNK = saved


def test_deep_json_is_a_limit_error_before_the_parser_recurses():
    for text in ("[" * 200_000, '{"a":' * 50_000 + "1" + "}" * 50_000, "[\n" * 100):
        with pytest.raises(LimitError, match=r"f\.json: polyline JSON nesting depth \(at line \d+ column \d+\)"):
            parse_json(text.encode(), path="f.json", what="polyline JSON", error=SketchError)
    shallow_but_bracketed = json.dumps({"a": "[" * 10_000, "b": ['\\"[[[', "]]]"]}).encode()
    assert parse_json(shallow_but_bracketed, path="f.json", what="x")["a"] == "[" * 10_000
    with limits_overridden(max_nesting_depth=3):
        assert parse_json(b"[[[1]]]", path="f", what="x") == [[[1]]]
        with pytest.raises(LimitError, match="max_nesting_depth=3"):
            parse_json(b"[[[[1]]]]", path="f", what="x")


@pytest.mark.parametrize(
    "text, match",
    [
        (b'{"a": NaN}', "NaN is not a number"),
        (b"[Infinity]", "Infinity"),
        (b"[-Infinity]", "Infinity"),
        (b"[1e999]", "overflows to infinity"),
        (b"[-1e400]", "overflows to infinity"),
        (b"[" + b"1" * 5000 + b"]", "digits"),
        (b'{"a": [1, 2', r"line 1 column 12"),
        (b"\xef\xbb\xbf\xff{}", "not UTF-8 text"),
        (b'{"a": "\xe9"}', r"not UTF-8 text \(invalid byte 0xe9 at line 1"),
        (b"", "Expecting value"),
    ],
)
def test_invalid_json_is_the_callers_error_naming_the_file(text, match):
    with pytest.raises(CameraError, match=match) as info:
        parse_json(text, path="cam.json", what="camera file", error=CameraError)
    assert str(info.value).startswith("cam.json: ") and "\n" not in str(info.value)


def test_nonfinite_numbers_only_when_allowed_and_bom_accepted():
    assert np.isnan(parse_json(b"[NaN]", path=None, what="x", allow_nonfinite=True)[0])
    assert parse_json(b"[1e999]", path=None, what="x", allow_nonfinite=True)[0] == float("inf")
    assert parse_json(b'\xef\xbb\xbf{"frame": "e100"}', path=None, what="x") == {"frame": "e100"}


def test_read_json_checks_the_size_and_file_type_before_reading(tmp_path):
    path = write(tmp_path, "big.json", json.dumps({"pad": "x" * 500}))
    with limits_overridden(max_text_bytes=100):
        with pytest.raises(LimitError, match="big.json: keyframe file size in bytes: 5"):
            read_json(path, what="keyframe file", error=SketchError)
    with pytest.raises(SketchError, match="keyframe file does not exist"):
        read_json(tmp_path / "missing.json", what="keyframe file", error=SketchError)
    with pytest.raises(SketchError, match="is a folder"):
        read_json(tmp_path, what="keyframe file", error=SketchError)
    if hasattr(os, "mkfifo"):
        fifo = tmp_path / "pipe.json"
        os.mkfifo(fifo)
        start = time.monotonic()
        with pytest.raises(SketchError, match="pipe.json: keyframe file is a pipe"):
            read_json(fifo, what="keyframe file", error=SketchError)
        assert time.monotonic() - start < 2.0  # did not block waiting for a writer


# ============================================================================================ image sketches
def test_declared_image_size_is_checked_before_decoding(tmp_path):
    """A PNG declaring 60000² pixels is refused from its header: no decoding, no allocation."""
    for size, match in (
        ((20_000, 100), r"sketch image width in pixels: 20,000 .*max_image_side"),
        ((9_000, 9_000), r"sketch image pixels: 81,000,000 .*max_image_pixels"),
        ((60_000, 60_000), r"sketch image pixels: more than .* max_image_pixels"),
    ):
        path = write(tmp_path, "bomb.png", png_declaring(*size))
        with traced() as peak:
            with pytest.raises(LimitError, match="bomb.png: " + match):
                load_sketch(path, 16, 16)
        assert peak() < 8 * 2**20
    path = write(tmp_path, "wide.png", png_declaring(3000, 3000))
    with limits_overridden(max_image_pixels=1_000_000):
        with pytest.raises(LimitError, match="sketch image pixels: 9,000,000"):
            load_sketch(path, 16, 16)
    with limits_overridden(max_image_side=2**20, max_image_pixels=2**40):  # then Pillow's own bomb guard speaks
        with pytest.raises(SketchError, match="decompression-bomb"):
            load_sketch(write(tmp_path, "huge.png", png_declaring(200_000, 200_000)), 16, 16)


def test_image_aspect_is_checked_from_the_header(tmp_path):
    with pytest.raises(SketchError, match="image is 3000x1000 but the camera is 16x16"):
        load_sketch(write(tmp_path, "odd.png", png_declaring(3000, 1000)), 16, 16)


def test_images_in_formats_outside_the_list_are_refused(tmp_path):
    eps = b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 16 12\nnewpath 2 2 moveto 10 2 lineto fill\n%%EOF\n"
    with pytest.raises(SketchError, match="not a readable image"):
        load_sketch(write(tmp_path, "drawing.eps", eps), 16, 12)


@pytest.mark.parametrize(
    "size, error",
    [
        ((0, 5), SketchError),
        ((True, 5), SketchError),
        ((5.0, 5), SketchError),
        (("5", 5), SketchError),
        ((1e300, 5), SketchError),
        ((100_000, 5), LimitError),
        ((10**30, 5), LimitError),
        ((9000, 9000), LimitError),
    ],
)
def test_requested_size_is_a_positive_int_within_limits(tmp_path, size, error):
    mask = np.zeros((8, 8))
    mask[2:6, 2:6] = 1
    write_png(mask, tmp_path / "m.png")
    with pytest.raises(error, match="m.png"):
        load_sketch(tmp_path / "m.png", *size)
    with pytest.raises(error):
        rasterize_loops([np.array([[1.0, 1.0], [3.0, 1.0], [2.0, 3.0]])], *size)


def test_special_files_are_sketch_errors(tmp_path):
    with pytest.raises(SketchError, match="is a folder"):
        load_sketch(tmp_path, 16, 16)
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "pipe.svg")
        with pytest.raises(SketchError, match="pipe.svg: sketch file is a pipe"):
            load_sketch(tmp_path / "pipe.svg", 16, 16)


# ============================================================================================ polyline JSON
def test_polyline_vertex_count_and_depth_are_limited(tmp_path):
    loop = [[8.0 + 6 * np.cos(t), 6.0 + 4 * np.sin(t)] for t in np.linspace(0, 6.2, 50)]
    hole = [[8.0 + 2 * np.cos(t), 6.0 + np.sin(t)] for t in np.linspace(0, 6.2, 50)]
    path = write(tmp_path, "p.json", json.dumps({"width": 16, "height": 12, "loops": [loop, hole]}))
    assert load_sketch(path, 16, 12).sum() > 10
    with limits_overridden(max_polyline_vertices=99):
        with pytest.raises(LimitError, match=r"p.json: polyline vertices \(all loops\): 100 "):
            load_sketch(path, 16, 12)
    deep = write(tmp_path, "deep.json", '{"width": 16, "height": 12, "loops": ' + "[" * 5000 + "]" * 5000 + "}")
    with pytest.raises(LimitError, match="deep.json: polyline JSON nesting depth"):
        load_sketch(deep, 16, 12)


@pytest.mark.parametrize(
    "loops, match",
    [
        ([[[1, 1], [5, "2"], [3, 4]]], r"loops\[0\] must be a list of \[x, y\] number pairs"),
        ([[[1, 1], [5, None], [3, 4]]], "number pairs"),
        ([[[1, 1], [5, [2]], [3, 4]]], "number pairs"),
        ([[[1, 1], [5, 10**30], [3, 4]]], "number pairs"),
        ([[[1, 1], [5, 1e300], [3, 4]]], "beyond"),
        (["abc"], r"loops\[0\] is not a list"),
        ([{"x": 1}], "is not a list"),
    ],
)
def test_polyline_fields_of_the_wrong_type_name_the_loop(tmp_path, loops, match):
    path = write(tmp_path, "p.json", json.dumps({"width": 16, "height": 12, "loops": loops}))
    with pytest.raises(SketchError, match=match) as info:
        load_sketch(path, 16, 12)
    assert str(info.value).startswith(str(path))


# ============================================================================================ SVG
@pytest.mark.parametrize("depth", [65, 5000, 200_000])
def test_deep_svg_groups_are_a_limit_error_not_a_recursion(tmp_path, depth):
    path = write(tmp_path, "deep.svg", SVG_HEAD + "<g>" * depth + TRIANGLE + "</g>" * depth + "</svg>")
    with pytest.raises(LimitError, match="deep.svg: SVG element nesting depth: 65 is above"):
        load_sketch(path, 32, 24)
    nested = write(tmp_path, "ok.svg", SVG_HEAD + "<g>" * 60 + TRIANGLE + "</g>" * 60 + "</svg>")
    assert load_sketch(nested, 32, 24).sum() == pytest.approx(24 * 16 / 2, rel=1e-9)


@pytest.mark.parametrize(
    "prolog, match",
    [
        ('<!DOCTYPE svg [<!ENTITY a "lol"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>', "entity declarations"),
        ('<!DOCTYPE svg [<!ENTITY x SYSTEM "file:///etc/passwd">]>', "entity declarations"),
        ("<!DOCTYPE svg [<!ELEMENT svg ANY>]>", "internal subset"),
        ('<?xml version="1.0" encoding="x-foo"?>', "unsupported XML encoding 'x-foo'"),
        ('<?xml version="1.0" encoding="UTF-7"?>', "unsupported XML encoding 'utf-7'"),
    ],
)
def test_dtds_entities_and_unknown_encodings_are_refused(tmp_path, prolog, match):
    body = "<text>&a;</text>" if "ENTITY a" in prolog else ""
    path = write(tmp_path, "s.svg", prolog + SVG_HEAD + body + TRIANGLE + "</svg>")
    start = time.monotonic()
    with pytest.raises(SketchError, match=match):
        load_sketch(path, 32, 24)
    assert time.monotonic() - start < 1.0


def test_harmless_doctype_and_declared_encodings_are_read(tmp_path):
    doctype = (
        '<?xml version="1.0" standalone="no"?><!DOCTYPE svg PUBLIC "-//W3C//DTD SVG 1.1//EN" '
        '"http://www.w3.org/Graphics/SVG/1.1/DTD/svg11.dtd">'
    )
    expected = load_sketch(write(tmp_path, "plain.svg", SVG_HEAD + TRIANGLE + "</svg>"), 32, 24)
    np.testing.assert_array_equal(
        load_sketch(write(tmp_path, "d.svg", doctype + SVG_HEAD + TRIANGLE + "</svg>"), 32, 24), expected
    )
    latin = '<?xml version="1.0" encoding="ISO-8859-1"?>' + SVG_HEAD + "<!-- café -->" + TRIANGLE + "</svg>"
    np.testing.assert_array_equal(load_sketch(write(tmp_path, "l.svg", latin.encode("latin-1")), 32, 24), expected)
    utf16 = (SVG_HEAD + "<!-- ça -->" + TRIANGLE + "</svg>").encode("utf-16")
    np.testing.assert_array_equal(load_sketch(write(tmp_path, "u.svg", utf16), 32, 24), expected)
    with pytest.raises(SketchError, match="not valid latin-1|not valid utf-8"):
        load_sketch(write(tmp_path, "bad.svg", SVG_HEAD.encode() + b"\xff\xfe" + TRIANGLE.encode() + b"</svg>"), 32, 24)


@pytest.mark.parametrize(
    "body",
    [
        '<path d="M 1e999 4 L 28 4 L 16 20 Z"/>',
        '<path d="M 4 4 L 28 4 L 16 1e308 Z"/>',
        '<circle cx="5" cy="5" r="1e999"/>',
        '<rect x="1" y="1" width="1e400" height="3"/>',
        '<polygon points="4,4 28,4 16,1e999"/>',
        '<g transform="scale(1e999)">' + TRIANGLE + "</g>",
        '<g transform="matrix(1e12 0 0 1e12 0 0)"><g transform="scale(1e12)">' + TRIANGLE + "</g></g>",
        '<g transform="rotate(1e300)">' + TRIANGLE + "</g>",
        '<path d="M 4 4 L 28 4 A 1e12 1e-300 0 1 1 16 20 Z"/>',
        '<path d="M 4 4 l 9e11 0 l 9e11 0 l 9e11 0 Z"/>',
    ],
)
def test_svg_numbers_that_overflow_are_sketch_errors(tmp_path, body):
    with pytest.raises(SketchError, match="s.svg: .*(out of range|overflow|beyond)"):
        load_sketch(write(tmp_path, "s.svg", SVG_HEAD + body + "</svg>"), 32, 24)


@pytest.mark.parametrize(
    "attributes",
    [
        'viewBox="0 0 0 0"',
        'viewBox="0 0 -32 -24"',
        'viewBox="0 0 1e-300 0.75e-300"',
        'viewBox="0 0 1e308 1e308"',
        'viewBox="0 0 inf inf"',
        'viewBox="nan nan nan nan"',
        'viewBox="1e12 1e12 1e-12 0.75e-12"',
        'viewBox="0 0 32"',
        'width="1e999" height="1e999"',
        'width="-5" height="0"',
        'width="100%" height="5"',
    ],
)
def test_extreme_viewboxes_are_sketch_errors(tmp_path, attributes):
    document = f'<svg xmlns="http://www.w3.org/2000/svg" {attributes}>{TRIANGLE}</svg>'
    with pytest.raises(SketchError, match="s.svg"):
        load_sketch(write(tmp_path, "s.svg", document), 32, 24)


def test_svg_vertices_are_counted_while_flattening(tmp_path):
    path = write(tmp_path, "many.svg", SVG_HEAD + '<path d="M 2 2 ' + "l 0.001 0.001 " * 3000 + 'L 30 20 Z"/></svg>')
    with limits_overridden(max_polyline_vertices=1000):
        with pytest.raises(LimitError, match="many.svg: SVG vertices once flattened"):
            load_sketch(path, 32, 24)
    arcs = write(
        tmp_path,
        "arcs.svg",
        SVG_HEAD + '<g transform="scale(1e6)"><circle cx="1e-5" cy="1e-5" r="1e-5"/>' * 50 + "</g>" * 50 + "</svg>",
    )
    with limits_overridden(max_polyline_vertices=10_000):
        with pytest.raises(LimitError, match="arcs.svg"):
            load_sketch(arcs, 32, 24)


# ============================================================================================ rasteriser
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    count=st.integers(3, 40),
    reverse=st.booleans(),
    rule=st.sampled_from(("evenodd", "nonzero")),
)
def test_simple_polygons_have_exact_area_even_when_clipped(seed, count, reverse, rule):
    """Star-shaped (so simple) polygons reaching past the image: total coverage equals the clipped area."""
    rng = np.random.default_rng(seed)
    width, height = int(rng.integers(4, 40)), int(rng.integers(4, 40))
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radius = rng.uniform(0.3, 1.2 * max(width, height), count)
    centre = rng.uniform(0, 1, 2) * (width, height)
    loop = np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)], axis=1)
    loop = loop[::-1] if reverse else loop
    coverage = rasterize_loops([loop], width, height, fill_rule=rule)
    clipped = clip_to_box(loop, 0, 0, width, height)
    expected = abs(shoelace(clipped)) if len(clipped) >= 3 else 0.0
    assert abs(coverage.sum() - expected) < 1e-9 * max(1.0, expected)
    assert coverage.min() >= 0.0 and coverage.max() <= 1.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_convex_polygons_are_exact_per_pixel(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-2, 14, (12, 2))
    centre = points.mean(axis=0)
    hull = points[np.argsort(np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0]))]
    hull = np.array(
        [
            p
            for k, p in enumerate(hull)  # keep a convex subset: drop reflex points repeatedly
            if cross2(hull[k] - hull[k - 1], hull[(k + 1) % len(hull)] - hull[k]) > 0
        ]
    )
    if (
        len(hull) < 3
        or shoelace(hull) <= 0
        or any(cross2(hull[k] - hull[k - 1], hull[(k + 1) % len(hull)] - hull[k]) <= 0 for k in range(len(hull)))
    ):
        return
    coverage = rasterize_loops([hull], 12, 12)
    reference = np.array(
        [
            [
                abs(shoelace(clip_to_box(hull, i, j, i + 1, j + 1)))
                if len(clip_to_box(hull, i, j, i + 1, j + 1)) >= 3
                else 0.0
                for i in range(12)
            ]
            for j in range(12)
        ]
    )
    np.testing.assert_allclose(coverage, reference, atol=1e-9)


@pytest.mark.parametrize("rule", ["nonzero", "evenodd"])
def test_crossing_and_overlapping_loops_match_point_sampling(rng, rule):
    loops = [rng.uniform(-3, 27, (7, 2)), rng.uniform(0, 24, (5, 2)), np.array([[3.0, 3.0], [20.0, 4.0], [12, 20]])]
    coverage = rasterize_loops(loops, 24, 22, fill_rule=rule)
    reference = supersampled(loops, rule, 24, 22, samples=48)
    assert np.abs(coverage - reference).max() < 0.06  # the reference's own sampling error is ~0.02
    assert abs(coverage.sum() - reference.sum()) < 0.02 * reference.sum()


def test_same_orientation_holes_and_overlaps_follow_the_rule():
    outer = np.array([[2.2, 2.2], [17.7, 2.2], [17.7, 17.7], [2.2, 17.7]])
    hole = np.array([[6.4, 6.4], [12.3, 6.4], [12.3, 12.3], [6.4, 12.3]])  # same orientation as outer
    evenodd = rasterize_loops([outer, hole], 20, 20, fill_rule="evenodd")
    nonzero = rasterize_loops([outer, hole], 20, 20, fill_rule="nonzero")
    assert evenodd.sum() == pytest.approx(15.5**2 - 5.9**2, abs=1e-9)
    assert nonzero.sum() == pytest.approx(15.5**2, abs=1e-9)
    np.testing.assert_allclose(evenodd, supersampled([outer, hole], "evenodd", 20, 20, 40), atol=0.03)


def test_band_splitting_does_not_change_the_result(rng, monkeypatch):
    loops = [
        rng.uniform(-4, 36, (40, 2)),
        15 + 9 * np.stack([np.cos(np.linspace(0, 6.28, 90)), np.sin(np.linspace(0, 6.28, 90))], axis=1),
    ]
    whole = rasterize_loops(loops, 33, 29, fill_rule="nonzero")
    monkeypatch.setattr(sketch_module, "_BAND_CELLS", 50)  # bands of one sub-row, starting mid-pixel
    monkeypatch.setattr(sketch_module, "_BAND_PIECES", 7)
    np.testing.assert_allclose(rasterize_loops(loops, 33, 29, fill_rule="nonzero"), whole, atol=1e-12)


def test_rasteriser_memory_is_pixels_plus_edges(rng):
    """A random 4000-vertex polyline at 64²: the old scanline fill held every (edge, sub-scanline) crossing at
    once (about 0.5 GB here); bands bound the working set."""
    loop = rng.uniform(0, 64, (4000, 2))
    with traced() as peak:
        coverage = rasterize_loops([loop], 64, 64)
    assert peak() < 40 * 2**20, f"peak {peak() / 2**20:.0f} MiB"
    reference = supersampled([loop[:400]], "evenodd", 64, 64, 8)  # a smaller loop: a sanity check of values
    assert 0.0 <= coverage.min() and coverage.max() <= 1.0 and reference.sum() > 0


def test_loop_coordinates_are_bounded():
    with pytest.raises(SketchError, match="beyond"):
        rasterize_loops([np.array([[0.0, 0.0], [1e13, 0.0], [0.0, 5.0]])], 8, 8)
    with limits_overridden(max_polyline_vertices=5):
        with pytest.raises(LimitError, match="loop vertices"):
            rasterize_loops([np.zeros((3, 2)) + [[0, 0], [4, 0], [0, 4]]] * 2, 8, 8)


# ============================================================================================ cameras
def camera_dict(**changes) -> dict:
    data = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 64, 48, 45.0).to_dict()
    data.update(changes)
    return data


@pytest.mark.parametrize(
    "changes, error, match",
    [
        ({"width": True}, CameraError, "width must be a positive integer, got True"),
        ({"width": 64.0}, CameraError, "width must be a positive integer"),
        ({"height": 1e300}, CameraError, "height must be a positive integer"),
        ({"width": "64"}, CameraError, "width must be a positive integer, got '64'"),
        ({"width": -3}, CameraError, "width must be a positive integer"),
        ({"width": 10**40}, LimitError, "camera width in pixels.*max_image_side"),
        ({"width": 16_385}, LimitError, "max_image_side"),
        ({"width": 10_000, "height": 10_000}, LimitError, "camera pixels.*max_image_pixels"),
        ({"fx": "500"}, CameraError, "fx must be a number, got '500'"),
        ({"cy": None}, CameraError, "cy must be a number"),
        ({"fy": 10**400}, CameraError, "integer of 401 digits is too large"),
        ({"world_to_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, "5"], [0, 0, 0, 1]]}, CameraError, "4x4"),
        ({"world_to_camera": "eye"}, CameraError, "world_to_camera must be 4x4"),
        ({"world_to_camera": [[[1]] * 4] * 4}, CameraError, "world_to_camera must be 4x4"),
    ],
)
def test_camera_fields_are_typed_and_bounded(tmp_path, changes, error, match):
    path = write(tmp_path, "cam.json", json.dumps(camera_dict(**changes)))
    with pytest.raises(error, match=match) as info:
        Camera.from_json(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_camera_api_checks_limits_and_finiteness():
    pose = np.eye(4)
    with pytest.raises(LimitError):
        Camera(20_000, 10, 10.0, 10.0, 5.0, 5.0, pose)
    with pytest.raises(CameraError, match="finite"):
        Camera(10, 10, float("nan"), 10.0, 5.0, 5.0, pose)
    with pytest.raises(CameraError, match="fy must be finite"):  # an int beyond the float range, from the API
        Camera(10, 10, 10.0, 10**400, 5.0, 5.0, pose)
    bad_pose = pose.copy()
    bad_pose[0, 3] = np.inf
    with pytest.raises(CameraError, match="non-finite"):
        Camera(10, 10, 10.0, 10.0, 5.0, 5.0, bad_pose)
    with limits_overridden(max_image_side=32, max_image_pixels=600):
        with pytest.raises(LimitError, match="max_image_pixels=600"):
            Camera(30, 30, 10.0, 10.0, 5.0, 5.0, pose)


def test_camera_json_nan_and_depth_are_refused(tmp_path):
    path = write(tmp_path, "cam.json", json.dumps(camera_dict()).replace('"fx": ', '"fx": NaN, "_": '))
    with pytest.raises(CameraError, match="NaN"):
        Camera.from_json(path)
    with pytest.raises(LimitError, match="nesting depth"):
        Camera.from_json(write(tmp_path, "deep.json", '{"width": ' + "[" * 1000 + "]" * 1000 + "}"))


# ============================================================================================ keyframes
def keyframe_folder(folder, keys: list[dict] | None = None, **top) -> str:
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 16, 12, 45.0)
    camera.to_json(os.path.join(folder, "cam.json"))
    mask = np.zeros((12, 16))
    mask[3:9, 4:12] = 1.0
    write_png(mask, os.path.join(folder, "k.png"))
    write_polyline_json(
        [np.array([[3.0, 2.0], [13.0, 2.5], [12.0, 9.0], [3.5, 10.0]])], 16, 12, os.path.join(folder, "k.json")
    )
    keys = (
        keys
        if keys is not None
        else [
            {"frame": 12, "camera": "cam.json", "sketch": "k.png"},
            {"frame": 24, "camera": "cam.json", "sketch": "k.json", "name": "b"},
        ]
    )
    return write(folder, "keys.json", json.dumps({"fps": 24, "keys": keys, **top}))


def test_keyframe_paths_resolve_relative_to_the_file(tmp_path, monkeypatch):
    project = tmp_path / "project"
    project.mkdir()
    path = keyframe_folder(project)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the keyframe file's folder decides, not the working folder
    keys, settings = load_keyframes(os.path.relpath(path), confine=project)
    assert [k.frame for k in keys] == [12.0, 24.0] and [k.name for k in keys] == ["key0", "b"]
    assert settings == {"fps": 24.0, "rest_frame": 0.0}
    assert keys[0].camera is keys[1].camera  # one camera file, read once
    sub = project / "shots"
    sub.mkdir()
    nested = keyframe_folder(sub, [{"frame": 1, "camera": "../cam.json", "sketch": "../k.png"}])
    assert len(load_keyframes(nested, confine=project)[0]) == 1  # ".." that stays inside is fine


@pytest.mark.parametrize("field", ["camera", "sketch"])
@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_confined_keyframe_entries_cannot_leave_the_folder(tmp_path, field, how):
    project, outside = tmp_path / "project", tmp_path / "outside"
    project.mkdir()
    outside.mkdir()
    keyframe_folder(outside)  # a valid camera and sketch outside
    target = outside / ("cam.json" if field == "camera" else "k.png")
    entry = {"absolute": str(target), "dotdot": os.path.relpath(target, project), "symlink": "link"}[how]
    if how == "symlink":
        os.symlink(target, project / "link")
    keys = [
        {"frame": 1, "camera": "cam.json", "sketch": "k.png"},
        {"frame": 2, "camera": "cam.json", "sketch": "k.png", field: entry},
    ]
    path = keyframe_folder(project, keys)
    with pytest.raises(ConfinementError, match=rf"keys.json: keys\[1\]\.{field} ") as info:
        load_keyframes(path, confine=project)
    assert "\n" not in str(info.value)
    assert len(load_keyframes(path)[0]) == 2  # unconfined, the same file reads


@pytest.mark.parametrize(
    "keys, top, error, match",
    [
        ("not a list", {}, SketchError, r'needs a non-empty "keys" list, got \'not a list\''),
        ([], {}, SketchError, "non-empty"),
        ([5], {}, SketchError, r"keys\[0\] must be an object, got 5"),
        (
            [{"frame": "12", "camera": "cam.json", "sketch": "k.png"}],
            {},
            SketchError,
            r"keys\[0\]\.frame must be a number, got '12'",
        ),
        ([{"frame": True, "camera": "cam.json", "sketch": "k.png"}], {}, SketchError, "must be a number, got True"),
        ([{"frame": 1e300, "camera": "cam.json", "sketch": "k.png"}], {}, LimitError, r"keys\[0\]\.frame"),
        ([{"frame": 10**40, "camera": "cam.json", "sketch": "k.png"}], {}, LimitError, "max_frame_number"),
        ([{"frame": 3, "camera": "cam.json"}], {}, SketchError, r"keys\[0\] needs .*missing sketch"),
        ([{"frame": 3, "camera": 7, "sketch": "k.png"}], {}, SketchError, r"keys\[0\]\.camera must be a non-empty"),
        ([{"frame": 3, "camera": "", "sketch": "k.png"}], {}, SketchError, "non-empty file name"),
        ([{"frame": 3, "camera": "c\u0000.json", "sketch": "k.png"}], {}, SketchError, "NUL"),
        ([{"frame": 3, "camera": "cam.json", "sketch": "\ud800.png"}], {}, SketchError, "unencodable"),
        (
            [{"frame": 3, "camera": "cam.json", "sketch": "k.png", "name": ["x"]}],
            {},
            SketchError,
            r"keys\[0\]\.name must be a string",
        ),
        (
            [
                {"frame": 3, "camera": "cam.json", "sketch": "k.png"},
                {"frame": 3.0, "camera": "cam.json", "sketch": "k.png"},
            ],
            {},
            SketchError,
            r"keys\[1\]\.frame 3 repeats keys\[0\]\.frame",
        ),
        ([{"frame": 3, "camera": "cam.json", "sketch": "k.png"}], {"rest_frame": 3}, SketchError, "rest_frame"),
        ([{"frame": 3, "camera": "cam.json", "sketch": "k.png"}], {"fps": 0}, SketchError, "fps must be a positive"),
        ([{"frame": 3, "camera": "cam.json", "sketch": "k.png"}], {"fps": "24"}, SketchError, "fps"),
        ([{"frame": 3, "camera": "cam.json", "sketch": "k.png"}], {"rest_frame": "0"}, SketchError, "rest_frame must"),
    ],
)
def test_wrongly_typed_keyframe_fields_name_the_entry(tmp_path, keys, top, error, match):
    path = keyframe_folder(tmp_path, keys, **top)
    with pytest.raises(error, match=match) as info:
        load_keyframes(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_keyframe_counts_and_named_files_are_checked(tmp_path):
    keys = [{"frame": k, "camera": "cam.json", "sketch": "k.png"} for k in range(5)]
    path = keyframe_folder(tmp_path, keys)
    with limits_overridden(max_keyframes=4):
        with pytest.raises(LimitError, match="keyframes: 5 is above the limit max_keyframes=4"):
            load_keyframes(path)
    path = keyframe_folder(tmp_path, [{"frame": 1, "camera": "missing.json", "sketch": "k.png"}])
    with pytest.raises(CameraError, match="missing.json: camera file does not exist"):
        load_keyframes(path)
    with pytest.raises(SketchError, match="not valid JSON"):
        load_keyframes(write(tmp_path, "broken.json", "{"))


def test_keyframe_dataclass_validates():
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 16, 12, 45.0)
    target = np.zeros((12, 16), np.float32)
    assert Keyframe(12, camera, target).frame == 12.0
    with pytest.raises(SketchError, match="shape"):
        Keyframe(1, camera, np.zeros((16, 12)))
    with pytest.raises(SketchError, match="finite"):
        Keyframe(float("nan"), camera, target)
    with pytest.raises(LimitError):
        Keyframe(1e12, camera, target)
    with pytest.raises(CameraError):
        Keyframe(1, "cam.json", target)


# ============================================================================================ manifests
def manifest(graph_file: str = "unet/model.onnx", **changes) -> dict:
    def graph(inputs, outputs, file):
        return {"file": file, "inputs": inputs, "outputs": outputs}

    doc = {
        "format": "warpcage-guidance/1",
        "kind": "zero123",
        "resolution": [32, 32],
        "latent": {"channels": 4, "downsampling": 8, "scaling_factor": 0.18215},
        "schedule": {
            "num_train_timesteps": 1000,
            "beta_start": 0.00085,
            "beta_end": 0.012,
            "beta_schedule": "scaled_linear",
            "steps_offset": 1,
            "set_alpha_to_one": False,
        },
        "prediction_type": "epsilon",
        "graphs": {
            "vae_encoder": graph(
                {"sample": {"shape": ["b", 3, 32, 32], "dtype": "float32"}},
                {"latent_parameters": {"shape": ["b", 8, 4, 4], "dtype": "float32"}},
                "vae_e.onnx",
            ),
            "vae_decoder": graph(
                {"latent_sample": {"shape": ["b", 4, 4, 4], "dtype": "float32"}},
                {"sample": {"shape": ["b", 3, 32, 32], "dtype": "float32"}},
                "vae_d.onnx",
            ),
            "unet": graph(
                {
                    "sample": {"shape": ["b", 8, 4, 4], "dtype": "float32"},
                    "timestep": {"shape": ["b"], "dtype": "int64"},
                    "encoder_hidden_states": {"shape": ["b", 1, 768], "dtype": "float32"},
                },
                {"out_sample": {"shape": ["b", 4, 4, 4], "dtype": "float32"}},
                graph_file,
            ),
            "image_encoder": graph(
                {"pixel_values": {"shape": ["b", 3, 224, 224], "dtype": "float32"}},
                {"image_embeds": {"shape": ["b", 768], "dtype": "float32"}},
                "image.onnx",
            ),
        },
        "conditioning": {"camera_projection": "fused"},
    }
    doc.update(changes)
    return doc


def model_folder(folder, doc: dict) -> str:
    for name in ("vae_e.onnx", "vae_d.onnx", "image.onnx", "unet/model.onnx"):
        write(folder, name, b"")
    write(folder, "manifest.json", json.dumps(doc))
    return str(folder)


def test_a_valid_manifest_loads(tmp_path):
    loaded = load_manifest(model_folder(tmp_path / "model", manifest()))
    assert loaded.graphs["unet"].path == (tmp_path / "model" / "unet" / "model.onnx").resolve()


@pytest.mark.parametrize("how", ["absolute", "dotdot", "dotdot_via_sub", "symlink"])
def test_manifest_paths_always_stay_in_the_model_folder(tmp_path, how):
    folder, outside = tmp_path / "model", tmp_path / "outside.onnx"
    folder.mkdir()
    outside.write_bytes(b"")
    entry = {
        "absolute": str(outside),
        "dotdot": "../outside.onnx",
        "dotdot_via_sub": "unet/../../outside.onnx",
        "symlink": "link.onnx",
    }[how]
    if how == "symlink":
        os.symlink(outside, folder / "link.onnx")
    model_folder(folder, manifest(entry))  # not confined: the model folder is the bound anyway
    with pytest.raises(ConfinementError, match=r"manifest.json: graphs\.unet\.file ") as info:
        load_manifest(folder)
    assert "\n" not in str(info.value)


def test_manifest_embeddings_path_and_sizes(tmp_path):
    doc = manifest(kind="controlnet_img2img", conditioning={"controlnet": "fused", "text": {"embeddings": "/etc/x"}})
    doc["graphs"]["unet"]["inputs"]["controlnet_cond"] = {"shape": ["b", 3, 32, 32], "dtype": "float32"}
    doc["graphs"]["unet"]["inputs"]["sample"]["shape"] = ["b", 4, 4, 4]
    with pytest.raises(ConfinementError, match=r"conditioning\.text\.embeddings '/etc/x' is an absolute path"):
        load_manifest(model_folder(tmp_path / "a", doc))
    with pytest.raises(LimitError, match="manifest.json: resolution"):
        load_manifest(model_folder(tmp_path / "b", manifest(resolution=[32, 10**6])))
    with limits_overridden(max_schedule_steps=999):
        with pytest.raises(LimitError, match="manifest.json: schedule: num_train_timesteps: 1,000"):
            load_manifest(model_folder(tmp_path / "c", manifest()))
    bad = manifest()
    bad["schedule"]["set_alpha_to_one"] = "false"
    with pytest.raises(ModelError, match="set_alpha_to_one must be true or false"):
        load_manifest(model_folder(tmp_path / "d", bad))
    with pytest.raises(LimitError, match="manifest.json: manifest nesting depth"):
        load_manifest(
            model_folder(
                tmp_path / "e",
                manifest(
                    extra=[[[[[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]]]] * 1, deep=json.loads("[" * 70 + "]" * 70)
                ),
            )
        )


# ============================================================================================ schedules
@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"num_train_timesteps": 10**9}, LimitError),
        ({"num_train_timesteps": 1}, ModelError),
        ({"num_train_timesteps": 1000.0}, ModelError),
        ({"num_train_timesteps": True}, ModelError),
        ({"steps_offset": 0.5}, ModelError),
        ({"set_alpha_to_one": "no"}, ModelError),
        ({"beta_start": "0.1"}, ModelError),
    ],
)
def test_schedule_constructor_checks_lengths_and_types(kwargs, error):
    with pytest.raises(error):
        S.NoiseSchedule(**kwargs)


def test_schedule_step_counts_are_positive_ints_within_limits():
    schedule = S.NoiseSchedule()
    for steps in (0, -3, 2.0, True, "50"):
        with pytest.raises(ModelError):
            schedule.ddim_timesteps(steps)
    with pytest.raises(ModelError):
        schedule.previous_timestep(10, 0)  # was a ZeroDivisionError
    with limits_overridden(max_schedule_steps=10):
        with pytest.raises(LimitError):
            schedule.ddim_timesteps(20)
    assert len(schedule.ddim_timesteps(50)) == 50
    with pytest.raises(ModelError):
        S.annealed_timestep_fraction(0, 0, (0.1, 0.9), "linear")


def test_only_project_errors_escape_for_garbage_inputs(tmp_path):
    """A handful of byte strings through every reader of this slice: only WarpcageError escapes."""
    garbage = [b"", b"\x00" * 10, b"{", b"[" * 100, b"\xff\xfe\x00", b'{"keys": [{}]}', b"<svg>", b"\x89PNG\r\n\x1a\n"]
    for k, data in enumerate(garbage):
        path = write(tmp_path, f"g{k}.json", data)
        for read in (
            lambda: Camera.from_json(path),
            lambda: load_keyframes(path),
            lambda: load_sketch(path, 8, 8),
            lambda: load_sketch(write(tmp_path, f"g{k}.svg", data), 8, 8),
            lambda: load_sketch(write(tmp_path, f"g{k}.img", data), 8, 8),
        ):
            with pytest.raises(WarpcageError):
                read()
        folder = tmp_path / f"m{k}"
        write(folder, "manifest.json", data)
        with pytest.raises(WarpcageError):
            load_manifest(folder)


def test_camera_and_sketch_readers_take_confine(tmp_path):
    from warpcage.camera import Camera
    from warpcage.errors import ConfinementError
    from warpcage.sketch import load_sketch

    inside, outside = tmp_path / "inside", tmp_path / "outside"
    inside.mkdir()
    outside.mkdir()
    camera = Camera.look_at([0, 0, -3], [0, 0, 0], [0, 1, 0], 16, 12, 45.0)
    camera.to_json(outside / "cam.json")
    mask = np.zeros((12, 16))
    mask[3:9, 4:12] = 1
    write_png(mask, outside / "s.png")
    (inside / "cam.json").symlink_to(outside / "cam.json")
    with pytest.raises(ConfinementError, match="outside the confined folder"):
        Camera.from_json(inside / "cam.json", confine=inside)
    with pytest.raises(ConfinementError, match="outside the confined folder"):
        load_sketch(inside / ".." / "outside" / "s.png", 16, 12, confine=inside)
    assert Camera.from_json(inside / "cam.json").width == 16
    assert load_sketch(outside / "s.png", 16, 12, confine=outside).shape == (12, 16)
