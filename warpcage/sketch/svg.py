"""SVG reading for sketches: <path>, basic shapes, groups and transforms, flattened to pixel-space polygons.

Used by :func:`warpcage.sketch.load_sketch`; the polygons are rasterised there. Supported: ``path`` (M L H V C S
Q T A Z, absolute and relative), ``polygon``, ``polyline``, ``rect`` (rounded too), ``circle``, ``ellipse``,
``g`` with any ``transform``; ``viewBox`` or root width/height in px/pt/pc/mm/cm/in. Hidden elements, ``defs``,
``text`` and ``image`` are ignored; ``use`` and nested ``svg`` raise.

Hostile documents are answered with one :class:`~warpcage.errors.SketchError` (or
:class:`~warpcage.errors.LimitError` for sizes): the text is decoded by warpcage in a known encoding (UTF-8,
UTF-16 with a byte-order mark, US-ASCII, ISO-8859-1/-15, Windows-1252; others are refused), DTD internal
subsets and entity declarations are refused before parsing (no entity expansion, nothing fetched), elements are
handled as the parser meets them with their nesting depth checked (no tree, no recursion), vertices are counted
as curves flatten, and numbers beyond ±1e12 (``1e999``, ``1e308``) or transforms and viewBoxes whose scale
overflows are errors rather than infinities.
"""

from __future__ import annotations

import itertools
import math
import re
import xml.etree.ElementTree as ET

import numpy as np

from ..errors import SketchError, WarpcageError
from ..limits import LIMITS, check_limit
from .fill import FILL_RULES, distinct_points

__all__ = ["svg_shapes"]

_FLATTEN_TOLERANCE_PX = 0.02  # largest distance between a curve and its flattened polyline, pixels
_MAX_CURVE_SEGMENTS = 4096

_SVG_NS = "{http://www.w3.org/2000/svg}"
_SVG_CONTAINERS = ("svg", "g", "a", "switch")
_SVG_SHAPES = ("path", "polygon", "polyline", "rect", "circle", "ellipse")
_NUMBER_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_SEPARATORS_RE = re.compile(r"[\s,]*")
_LENGTH_RE = re.compile(r"\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(px|pt|pc|mm|cm|in)?\s*$")
_UNIT_PX = {None: 1.0, "px": 1.0, "pt": 4.0 / 3.0, "pc": 16.0, "mm": 96.0 / 25.4, "cm": 96.0 / 2.54, "in": 96.0}
_TRANSFORM_RE = re.compile(r"\s*(matrix|translate|scale|rotate|skewX|skewY)\s*\(([^)]*)\)\s*,?")
_PATH_COMMANDS = "MmLlHhVvCcSsQqTtAaZz"
_MAX_MAGNITUDE = 1e12  # largest SVG number accepted (user units, transform parameters)
_MAX_PIXEL_COORDINATE = 1e12  # largest shape coordinate accepted once mapped to camera pixels
#: XML declaration's encoding (ASCII-compatible documents) and the codecs accepted for it.
_DECLARATION_RE = re.compile(rb"""\s*<\?xml[^>]*?\bencoding\s*=\s*["']([^"']{0,40})["']""")
_ENCODINGS = {
    "utf-8": "utf-8",
    "utf8": "utf-8",
    "us-ascii": "ascii",
    "ascii": "ascii",
    "iso-8859-1": "latin-1",
    "latin-1": "latin-1",
    "latin1": "latin-1",
    "iso-8859-15": "iso8859-15",
    "windows-1252": "cp1252",
    "cp1252": "cp1252",
    "utf-16": "utf-16",
}
#: A DOCTYPE without an internal subset (only names the DTD, which is never fetched).
_SAFE_DOCTYPE_RE = re.compile(
    r"""<!DOCTYPE\s+[^\s\[>]+(?:\s+(?:PUBLIC\s+(?:"[^"]*"|'[^']*')\s+(?:"[^"]*"|'[^']*')"""
    r"""|SYSTEM\s+(?:"[^"]*"|'[^']*')))?\s*>"""
)


def svg_shapes(data: bytes, width: int, height: int, path) -> list[tuple[list[np.ndarray], str]]:
    """Closed subpaths of an SVG document in camera pixels, grouped per element with its fill rule.

    The document is decoded first (UTF-8, UTF-16 with a byte-order mark, US-ASCII, ISO-8859-1/-15 or
    Windows-1252, as its XML declaration says); DTD internal subsets and entity declarations are refused (a
    DOCTYPE that only names the SVG DTD is fine: it is never fetched). Elements are read as they are parsed,
    without building a tree, so nesting depth (``LIMITS.max_nesting_depth``) and vertex counts
    (``LIMITS.max_polyline_vertices``) are checked before anything grows.

    Args:
        data: The SVG file's bytes.
        width: Camera width, pixels (the viewBox is mapped onto [0, width]).
        height: Camera height, pixels.
        path: The file, named in errors.

    Returns:
        ``[(loops, fill_rule), ...]``: per filled element its closed loops, shape [M, 2] float64 (x right,
        y down, pixel centres at +0.5), and ``"evenodd"`` or ``"nonzero"``.

    Raises:
        SketchError: undecodable or malformed XML, refused DTD content, unsupported or out-of-range content.
        LimitError: nesting deeper than ``LIMITS.max_nesting_depth`` or more vertices than
            ``LIMITS.max_polyline_vertices``.
    """
    text = _decoded(data, path)
    builder = _SvgReader(width, height, path)
    parser = ET.XMLParser(target=builder)
    try:
        with np.errstate(all="ignore"):  # overflow shows up as non-finite coordinates, checked per element
            parser.feed(text)
            parser.close()
    except WarpcageError as exc:
        raise type(exc)(exc.reason, path=path) from None
    except ET.ParseError as exc:
        raise SketchError(f"not a well-formed SVG (XML) file: {exc}", path=path) from None
    if not builder.shapes:
        raise SketchError(f"SVG has no filled shapes ({', '.join(_SVG_SHAPES)})", path=path)
    return builder.shapes


def _decoded(data: bytes, path) -> str:
    """The document as text, in the encoding its byte-order mark or XML declaration names (else UTF-8)."""
    if data.startswith((b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")):
        raise SketchError("unsupported XML encoding UTF-32 (save the SVG as UTF-8)", path=path)
    codec: str | None
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        codec = "utf-16"
    elif data.startswith(b"\xef\xbb\xbf"):
        codec = "utf-8-sig"
    else:
        declared = _DECLARATION_RE.match(data)
        name = declared.group(1).decode("latin-1").lower() if declared else "utf-8"
        codec = _ENCODINGS.get(name)
        if codec is None:
            raise SketchError(f"unsupported XML encoding {name!r} (save the SVG as UTF-8)", path=path)
    try:
        text = data.decode(codec)
    except UnicodeDecodeError as exc:
        raise SketchError(f"not valid {codec} text (byte {exc.start})", path=path) from None
    if "<!ENTITY" in text:
        raise SketchError("XML entity declarations are not allowed in a sketch SVG", path=path)
    for match in re.finditer("<!DOCTYPE", text):
        if not _SAFE_DOCTYPE_RE.match(text, match.start()):
            raise SketchError("XML DTD content (an internal subset) is not allowed in a sketch SVG", path=path)
    return text


class _Context:
    """What an open element passes to its children: transform to pixels, fill rule, whether they are read."""

    __slots__ = ("ctm", "rule", "active")

    def __init__(self, ctm: np.ndarray, rule: str, active: bool):
        self.ctm, self.rule, self.active = ctm, rule, active


class _SvgReader:
    """``xml.etree.ElementTree.XMLParser`` target that flattens shapes as elements open (no tree is kept)."""

    def __init__(self, width: int, height: int, path):
        self.width, self.height, self.path = width, height, path
        self.stack: list[_Context] = []
        self.shapes: list[tuple[list[np.ndarray], str]] = []
        self.budget = _Budget()

    def start(self, tag, attrib: dict) -> None:
        check_limit(len(self.stack) + 1, "max_nesting_depth", "SVG element nesting depth", path=self.path)
        if not self.stack:
            if _local_name(tag) != "svg":
                raise SketchError(f"root element is <{_local_name(tag)}>, not <svg>")
            context = _Context(_viewport_transform(attrib, self.width, self.height), "nonzero", True)
            self.stack.append(self._open(tag, attrib, context, is_root=True))
        else:
            self.stack.append(self._open(tag, attrib, self.stack[-1]))

    def end(self, tag) -> None:
        self.stack.pop()

    def data(self, text: str) -> None:
        pass

    def close(self) -> None:
        return None

    def _open(self, tag, attrib: dict, parent: _Context, is_root: bool = False) -> _Context:
        inactive = _Context(parent.ctm, parent.rule, False)
        if not parent.active or not isinstance(tag, str) or (tag.startswith("{") and not tag.startswith(_SVG_NS)):
            return inactive  # inside ignored content, or editor metadata (sodipodi:namedview, ...)
        name = _local_name(tag)
        style = _svg_style(attrib)
        if style.get("display") == "none" or style.get("visibility") in ("hidden", "collapse"):
            return inactive
        ctm = parent.ctm @ _parse_transform(attrib.get("transform") or "")
        if not np.all(np.isfinite(ctm)):
            raise SketchError(f"the transforms of <{name}> overflow")
        rule = style.get("fill-rule", parent.rule)
        if rule not in FILL_RULES:
            raise SketchError(f"unsupported fill-rule {rule!r} on <{name}>")
        if name == "use" or (name == "svg" and not is_root):
            raise SketchError(f"unsupported SVG element <{name}>; ungroup/unlink it into plain paths")
        if name in _SVG_CONTAINERS:
            return _Context(ctm, rule, True)
        if name in _SVG_SHAPES:
            self._add_shape(attrib, name, ctm, rule)
        return inactive

    def _add_shape(self, attrib: dict, name: str, ctm: np.ndarray, rule: str) -> None:
        linear = ctm[:2, :2]
        scale = float(np.linalg.norm(linear, 2))
        if scale == 0.0:
            return
        loops = []
        for subpath in _element_subpaths(attrib, name, _FLATTEN_TOLERANCE_PX / scale, self.budget):
            loop = subpath @ linear.T + ctm[:2, 2]
            if not np.all(np.abs(loop) <= _MAX_PIXEL_COORDINATE):  # also catches inf and nan
                raise SketchError(
                    f"<{name}> lies beyond ±{_MAX_PIXEL_COORDINATE:g} pixels once transformed "
                    "(its numbers or transforms are out of range)"
                )
            loop = distinct_points(loop)
            if len(loop) >= 3:
                loops.append(loop)
        if loops:
            self.shapes.append((loops, rule))


class _Budget:
    """Vertices still allowed in this document (``LIMITS.max_polyline_vertices``), taken as curves flatten."""

    def __init__(self):
        self.used = 0

    @property
    def left(self) -> int:
        return max(LIMITS.max_polyline_vertices - self.used, 0)

    def take(self, count: int) -> None:
        self.used += count
        check_limit(self.used, "max_polyline_vertices", "SVG vertices once flattened (all elements)")


def _local_name(tag) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _number(text: str) -> float:
    """A number of the document, finite and within ±1e12 user units."""
    value = float(text)
    if not abs(value) <= _MAX_MAGNITUDE:
        raise SketchError(f"SVG number {text[:30]!r} is out of range (|x| <= {_MAX_MAGNITUDE:g})")
    return value


def _numbers(text: str, limit: int | None = None) -> list[float]:
    """The numbers in an attribute, at most ``limit`` + 1 of them read (callers check the count)."""
    matches = _NUMBER_RE.finditer(text)
    if limit is not None:
        matches = itertools.islice(matches, limit + 1)
    return [_number(match.group()) for match in matches]


def _viewport_transform(root: dict, width: int, height: int) -> np.ndarray:
    """The 3×3 map from the root's user space (viewBox, else width/height, else pixels) to camera pixels."""
    x, y, w, h = _svg_viewport(root, width, height)
    sx, sy = width / w, height / h
    if not (math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0):
        raise SketchError(f"SVG viewBox {w:g}x{h:g} gives a scale that overflows")
    if abs((sx / sy) - 1.0) > 0.01:
        raise SketchError(f"SVG viewBox {w:g}x{h:g} does not have the camera's aspect ratio ({width}x{height})")
    to_pixels = np.array([[sx, 0.0, -x * sx], [0.0, sy, -y * sy], [0.0, 0.0, 1.0]])
    if not np.all(np.isfinite(to_pixels)):
        raise SketchError("SVG viewBox offset overflows once scaled to the camera")
    return to_pixels


def _svg_viewport(root: dict, width: int, height: int) -> tuple[float, float, float, float]:
    """The user-space rectangle (min x, min y, width, height) that maps onto the whole image."""
    view_box = root.get("viewBox")
    if view_box is not None:
        numbers = _numbers(view_box, 4)
        if len(numbers) != 4 or numbers[2] <= 0 or numbers[3] <= 0:
            raise SketchError(f"viewBox must be 'min-x min-y width height' with positive sizes, got {view_box[:60]!r}")
        return tuple(numbers)  # type: ignore[return-value]
    if root.get("width") is not None and root.get("height") is not None:
        w, h = _svg_length(root.get("width")), _svg_length(root.get("height"))
        if w <= 0 or h <= 0:
            raise SketchError(f"SVG width and height must be positive, got {w:g}x{h:g}")
        return (0.0, 0.0, w, h)
    return (0.0, 0.0, float(width), float(height))


def _svg_length(text: str | None, default: float = 0.0) -> float:
    if text is None:
        return default
    match = _LENGTH_RE.match(text)
    if match is None:
        raise SketchError(f"unsupported SVG length {text[:30]!r} (use a number with px, pt, pc, mm, cm or in)")
    return _number(match.group(1)) * _UNIT_PX[match.group(2)]


def _svg_style(element: dict) -> dict[str, str]:
    style: dict[str, str] = {key: element[key] for key in ("display", "visibility", "fill-rule") if element.get(key)}
    for declaration in (element.get("style") or "").split(";"):
        if ":" in declaration:
            key, value = declaration.split(":", 1)
            style[key.strip()] = value.strip()
    return style


def _parse_transform(text: str) -> np.ndarray:
    """An SVG ``transform`` list as a 3×3 matrix (applied right to left, as in SVG)."""
    matrix, position, arity = (
        np.eye(3),
        0,
        {"matrix": (6,), "translate": (1, 2), "scale": (1, 2), "rotate": (1, 3), "skewX": (1,), "skewY": (1,)},
    )
    while text[position:].strip():
        match = _TRANSFORM_RE.match(text, position)
        if match is None:
            raise SketchError(f"cannot parse SVG transform {text[:60]!r}")
        position = match.end()
        name, args = match.group(1), _numbers(match.group(2), 6)
        if len(args) not in arity[name]:
            raise SketchError(
                f"SVG transform {name}() takes {' or '.join(map(str, arity[name]))} numbers, "
                f"got {len(args) if len(args) <= 6 else 'more'}"
            )
        step, angle = np.eye(3), math.radians(args[0])
        if name == "matrix":
            step[:2, :] = np.array(args).reshape(3, 2).T
        elif name == "translate":
            step[:2, 2] = (args[0], args[1] if len(args) == 2 else 0.0)
        elif name == "scale":
            step[0, 0], step[1, 1] = args[0], args[-1]
        elif name == "rotate":
            pivot = np.array(args[1:] if len(args) == 3 else [0.0, 0.0])
            step[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
            step[:2, 2] = pivot - step[:2, :2] @ pivot
        else:
            step[(0, 1) if name == "skewX" else (1, 0)] = math.tan(angle)
        matrix = matrix @ step
    return matrix


def _element_subpaths(element: dict, name: str, tolerance: float, budget: _Budget) -> list[np.ndarray]:
    """The closed subpaths of one shape element in its own user space, shape [M, 2] each."""

    def get(key: str) -> float:
        return _svg_length(element.get(key))

    if name == "path":
        return _parse_path(element.get("d") or "", tolerance, budget)
    if name in ("polygon", "polyline"):
        numbers = _numbers(element.get("points") or "", 2 * budget.left)
        budget.take((len(numbers) + 1) // 2)
        if len(numbers) % 2:
            raise SketchError(f"<{name}> points must be x,y pairs, got {len(numbers)} numbers")
        return [np.array(numbers).reshape(-1, 2)]
    if name == "rect":
        x, y, w, h = get("x"), get("y"), get("width"), get("height")
        if w <= 0 or h <= 0:
            return []
        rx, ry = element.get("rx"), element.get("ry")
        rx_v = _svg_length(rx if rx is not None else ry)
        ry_v = _svg_length(ry if ry is not None else rx)
        rx_v, ry_v = min(max(rx_v, 0.0), w / 2), min(max(ry_v, 0.0), h / 2)
        if rx_v == 0 or ry_v == 0:
            budget.take(4)
            return [np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])]
        arc = f"A {rx_v!r} {ry_v!r} 0 0 1"
        d = (
            f"M {x + rx_v!r} {y!r} H {x + w - rx_v!r} {arc} {x + w!r} {y + ry_v!r} V {y + h - ry_v!r} {arc} "
            f"{x + w - rx_v!r} {y + h!r} H {x + rx_v!r} {arc} {x!r} {y + h - ry_v!r} V {y + ry_v!r} {arc} "
            f"{x + rx_v!r} {y!r} Z"
        )
        return _parse_path(d, tolerance, budget, check_range=False)
    cx, cy = get("cx"), get("cy")
    rx_v, ry_v = (get("r"), get("r")) if name == "circle" else (get("rx"), get("ry"))
    if rx_v <= 0 or ry_v <= 0:
        return []
    arc = f"A {rx_v!r} {ry_v!r} 0 1 1"
    return _parse_path(
        f"M {cx + rx_v!r} {cy!r} {arc} {cx - rx_v!r} {cy!r} {arc} {cx + rx_v!r} {cy!r} Z",
        tolerance,
        budget,
        check_range=False,
    )


class _PathScanner:
    """Reads numbers, flags and command letters from SVG path data."""

    def __init__(self, text: str, check_range: bool = True):
        self.text, self.position, self.check_range = text, 0, check_range

    def at_end(self) -> bool:
        separators = _SEPARATORS_RE.match(self.text, self.position)  # [\s,]* matches everywhere
        if separators is not None:
            self.position = separators.end()
        return self.position >= len(self.text)

    def command(self) -> str | None:
        if self.at_end() or not self.text[self.position].isalpha():
            return None
        self.position += 1
        return self.text[self.position - 1]

    def number(self) -> float:
        self.at_end()
        match = _NUMBER_RE.match(self.text, self.position)
        if match is None:
            raise SketchError(f"bad SVG path data at character {self.position}: {self.text[self.position :][:20]!r}")
        self.position = match.end()
        return _number(match.group()) if self.check_range else float(match.group())

    def point(self) -> np.ndarray:
        return np.array([self.number(), self.number()])

    def flag(self) -> bool:
        if self.at_end() or self.text[self.position] not in "01":
            raise SketchError(f"bad SVG arc flag at character {self.position} (expected 0 or 1)")
        self.position += 1
        return self.text[self.position - 1] == "1"


def _parse_path(d: str, tolerance: float, budget: _Budget, check_range: bool = True) -> list[np.ndarray]:
    """Flatten SVG path data into closed subpaths (each subpath is closed implicitly), user space."""
    scanner = _PathScanner(d, check_range)
    subpaths: list[list[np.ndarray]] = []
    current: list[np.ndarray] = []
    position = start = np.zeros(2)
    command, previous, control = None, "", position
    while not scanner.at_end():
        letter = scanner.command()
        if letter is not None:
            if letter not in _PATH_COMMANDS:
                raise SketchError(f"unsupported SVG path command {letter!r}")
            command = letter
        elif command is None or command in "Zz":
            raise SketchError(f"SVG path data must continue with a command letter at character {scanner.position}")
        upper, origin = command.upper(), (position if command.islower() else np.zeros(2))
        if upper == "Z":
            if current:
                subpaths.append(current)
            current, position = [], start
        elif upper == "M":
            if current:
                subpaths.append(current)
            position = start = origin + scanner.point()
            budget.take(1)
            current = [position]
            command = "l" if command.islower() else "L"
        else:
            if not current:
                current, start = [position], position
            if upper in "LHV":
                if upper == "L":
                    target = origin + scanner.point()
                elif upper == "H":
                    target = np.array([origin[0] + scanner.number(), position[1]])
                else:
                    target = np.array([position[0], origin[1] + scanner.number()])
                budget.take(1)
                current.append(target)
            elif upper in "CS":
                first = (
                    (2 * position - control if previous in "CS" else position)
                    if upper == "S"
                    else origin + scanner.point()
                )
                second, target = origin + scanner.point(), origin + scanner.point()
                current.extend(_flatten_cubic(position, first, second, target, tolerance, budget))
                control = second
            elif upper in "QT":
                middle = (
                    (2 * position - control if previous in "QT" else position)
                    if upper == "T"
                    else origin + scanner.point()
                )
                target = origin + scanner.point()
                current.extend(_flatten_quadratic(position, middle, target, tolerance, budget))
                control = middle
            else:
                rx, ry, angle = abs(scanner.number()), abs(scanner.number()), scanner.number()
                large, sweep = scanner.flag(), scanner.flag()
                target = origin + scanner.point()
                current.extend(_flatten_arc(position, rx, ry, angle, large, sweep, target, tolerance, budget))
            position = target
            if not np.all(np.abs(position) <= 2 * _MAX_MAGNITUDE):  # relative steps add up
                raise SketchError(f"SVG path data goes beyond ±{_MAX_MAGNITUDE:g} user units")
        previous = upper
    if current:
        subpaths.append(current)
    return [np.array(points, dtype=np.float64) for points in subpaths]


def _segment_count(ratio: float, least: int) -> int:
    """⌈√ratio⌉ clipped to [least, _MAX_CURVE_SEGMENTS] (NaN and overflow give the maximum)."""
    if not ratio < float(_MAX_CURVE_SEGMENTS) ** 2:
        return _MAX_CURVE_SEGMENTS
    return int(min(max(math.ceil(math.sqrt(ratio)), least), _MAX_CURVE_SEGMENTS))


def _flatten_cubic(p0, p1, p2, p3, tolerance: float, budget: _Budget) -> list[np.ndarray]:
    """Uniform chords within ``tolerance``: deviation ≤ max|B''|/(8n²) with max|B''| ≤ 6·max second difference."""
    second = max(np.linalg.norm(p0 - 2 * p1 + p2), np.linalg.norm(p1 - 2 * p2 + p3))
    n = _segment_count(0.75 * second / tolerance, 1)
    budget.take(n)
    t = (np.arange(1, n + 1) / n)[:, None]
    s = 1.0 - t
    return list(s**3 * p0 + 3 * s**2 * t * p1 + 3 * s * t**2 * p2 + t**3 * p3)


def _flatten_quadratic(p0, p1, p2, tolerance: float, budget: _Budget) -> list[np.ndarray]:
    n = _segment_count(np.linalg.norm(p0 - 2 * p1 + p2) / (4 * tolerance), 1)
    budget.take(n)
    t = (np.arange(1, n + 1) / n)[:, None]
    return list((1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2)


def _flatten_arc(p0, rx, ry, angle_deg, large, sweep, p1, tolerance: float, budget: _Budget) -> list[np.ndarray]:
    """Elliptical arc by the endpoint-to-centre conversion of SVG 1.1 appendix F.6.5."""
    if np.allclose(p0, p1):
        return []
    if rx == 0 or ry == 0:
        budget.take(1)
        return [p1]
    cos_phi, sin_phi = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    rotation = np.array([[cos_phi, -sin_phi], [sin_phi, cos_phi]])
    x1, y1 = rotation.T @ ((p0 - p1) / 2)
    radii_scale = (x1 / rx) ** 2 + (y1 / ry) ** 2
    if radii_scale > 1:
        rx, ry = rx * math.sqrt(radii_scale), ry * math.sqrt(radii_scale)
    numerator = rx**2 * ry**2 - rx**2 * y1**2 - ry**2 * x1**2
    factor = math.sqrt(max(0.0, numerator / (rx**2 * y1**2 + ry**2 * x1**2)))
    factor = -factor if large == sweep else factor
    cx1, cy1 = factor * rx * y1 / ry, -factor * ry * x1 / rx
    centre = rotation @ np.array([cx1, cy1]) + (p0 + p1) / 2
    theta0 = math.atan2((y1 - cy1) / ry, (x1 - cx1) / rx)
    delta = math.atan2((-y1 - cy1) / ry, (-x1 - cx1) / rx) - theta0
    if not all(map(math.isfinite, (rx, ry, theta0, delta, *centre))):
        raise SketchError("an SVG arc is out of range (its radii are too small or too large for its end points)")
    if sweep and delta < 0:
        delta += 2 * math.pi
    elif not sweep and delta > 0:
        delta -= 2 * math.pi
    step = 2 * math.acos(max(-1.0, 1.0 - tolerance / max(rx, ry)))
    n = _segment_count((abs(delta) / max(step, 1e-9)) ** 2, 2)
    budget.take(n)
    theta = theta0 + delta * np.arange(1, n + 1) / n
    points = np.stack([rx * np.cos(theta), ry * np.sin(theta)], axis=1) @ rotation.T + centre
    points[-1] = p1
    return list(points)
