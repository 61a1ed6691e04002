"""SVG reading for sketches: <path>, basic shapes, groups and transforms, flattened to pixel-space polygons.

Used by :func:`warpcage.sketch.load_sketch`; the polygons are rasterised there. Supported: ``path`` (M L H V C S
Q T A Z, absolute and relative), ``polygon``, ``polyline``, ``rect`` (rounded too), ``circle``, ``ellipse``,
``g`` with any ``transform``; ``viewBox`` or root width/height in px/pt/pc/mm/cm/in. Hidden elements, ``defs``,
``text`` and ``image`` are ignored; ``use`` and nested ``svg`` raise.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET

import numpy as np

from .errors import SketchError

__all__ = ["svg_shapes", "distinct_points", "FILL_RULES"]

#: Fill rules of closed loops (SVG's names).
FILL_RULES = ("evenodd", "nonzero")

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


def svg_shapes(data: bytes, width: int, height: int, path) -> list[tuple[list[np.ndarray], str]]:
    """Closed subpaths of an SVG document in camera pixels, grouped per element with its fill rule.

    Args:
        data: The SVG file's bytes.
        width: Camera width, pixels (the viewBox is mapped onto [0, width]).
        height: Camera height, pixels.
        path: The file, named in errors.

    Returns:
        ``[(loops, fill_rule), ...]``: per filled element its closed loops, shape [M, 2] float64 (x right,
        y down, pixel centres at +0.5), and ``"evenodd"`` or ``"nonzero"``.
    """
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise SketchError(f"not a well-formed SVG (XML) file: {exc}", path=path) from None
    if _local_name(root) != "svg":
        raise SketchError(f"root element is <{_local_name(root)}>, not <svg>", path=path)
    try:
        viewport = _svg_viewport(root, width, height)
        if abs((width / viewport[2]) / (height / viewport[3]) - 1.0) > 0.01:
            raise SketchError(f"SVG viewBox {viewport[2]:g}x{viewport[3]:g} does not have the camera's aspect "
                              f"ratio ({width}x{height})")
        to_pixels = np.array([[width / viewport[2], 0.0, -viewport[0] * width / viewport[2]],
                              [0.0, height / viewport[3], -viewport[1] * height / viewport[3]],
                              [0.0, 0.0, 1.0]])
        shapes: list[tuple[list[np.ndarray], str]] = []
        _walk_svg(root, to_pixels, "nonzero", shapes, is_root=True)
    except SketchError as exc:
        raise SketchError(exc.reason, path=path) from None
    if not shapes:
        raise SketchError(f"SVG has no filled shapes ({', '.join(_SVG_SHAPES)})", path=path)
    return shapes


def _local_name(element: ET.Element) -> str:
    return element.tag.rsplit("}", 1)[-1] if isinstance(element.tag, str) else ""


def _svg_viewport(root: ET.Element, width: int, height: int) -> tuple[float, float, float, float]:
    """The user-space rectangle (min x, min y, width, height) that maps onto the whole image."""
    view_box = root.get("viewBox")
    if view_box is not None:
        numbers = [float(v) for v in _NUMBER_RE.findall(view_box)]
        if len(numbers) != 4 or numbers[2] <= 0 or numbers[3] <= 0:
            raise SketchError(f"viewBox must be 'min-x min-y width height' with positive sizes, got {view_box!r}")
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
        raise SketchError(f"unsupported SVG length {text!r} (use a number with px, pt, pc, mm, cm or in)")
    return float(match.group(1)) * _UNIT_PX[match.group(2)]


def _svg_style(element: ET.Element) -> dict[str, str]:
    style = {key: element.get(key) for key in ("display", "visibility", "fill-rule") if element.get(key)}
    for declaration in (element.get("style") or "").split(";"):
        if ":" in declaration:
            key, value = declaration.split(":", 1)
            style[key.strip()] = value.strip()
    return style


def _walk_svg(element: ET.Element, ctm: np.ndarray, rule: str, shapes: list, is_root: bool = False) -> None:
    if not isinstance(element.tag, str) or (element.tag.startswith("{") and not element.tag.startswith(_SVG_NS)):
        return  # editor metadata (sodipodi:namedview, ...)
    name = _local_name(element)
    style = _svg_style(element)
    if style.get("display") == "none" or style.get("visibility") in ("hidden", "collapse"):
        return
    ctm = ctm @ _parse_transform(element.get("transform") or "")
    rule = style.get("fill-rule", rule)
    if rule not in FILL_RULES:
        raise SketchError(f"unsupported fill-rule {rule!r} on <{name}>")
    if name == "use" or (name == "svg" and not is_root):
        raise SketchError(f"unsupported SVG element <{name}>; ungroup/unlink it into plain paths")
    if name in _SVG_CONTAINERS:
        for child in element:
            _walk_svg(child, ctm, rule, shapes)
    elif name in _SVG_SHAPES:
        linear = ctm[:2, :2]
        scale = float(np.linalg.norm(linear, 2))
        if scale == 0.0:
            return
        loops = []
        for subpath in _element_subpaths(element, name, _FLATTEN_TOLERANCE_PX / scale):
            loop = distinct_points(subpath @ linear.T + ctm[:2, 2])
            if len(loop) >= 3:
                loops.append(loop)
        if loops:
            shapes.append((loops, rule))


def _parse_transform(text: str) -> np.ndarray:
    """An SVG ``transform`` list as a 3×3 matrix (applied right to left, as in SVG)."""
    matrix, position, arity = np.eye(3), 0, {"matrix": (6,), "translate": (1, 2), "scale": (1, 2),
                                             "rotate": (1, 3), "skewX": (1,), "skewY": (1,)}
    while text[position:].strip():
        match = _TRANSFORM_RE.match(text, position)
        if match is None:
            raise SketchError(f"cannot parse SVG transform {text!r}")
        position = match.end()
        name, args = match.group(1), [float(v) for v in _NUMBER_RE.findall(match.group(2))]
        if len(args) not in arity[name]:
            raise SketchError(f"SVG transform {name}() takes {' or '.join(map(str, arity[name]))} numbers, got {args}")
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


def _element_subpaths(element: ET.Element, name: str, tolerance: float) -> list[np.ndarray]:
    """The closed subpaths of one shape element in its own user space, shape [M, 2] each."""
    def get(key: str) -> float:
        return _svg_length(element.get(key))

    if name == "path":
        return _parse_path(element.get("d") or "", tolerance)
    if name in ("polygon", "polyline"):
        numbers = [float(v) for v in _NUMBER_RE.findall(element.get("points") or "")]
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
            return [np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])]
        arc = f"A {rx_v} {ry_v} 0 0 1"
        d = (f"M {x + rx_v} {y} H {x + w - rx_v} {arc} {x + w} {y + ry_v} V {y + h - ry_v} {arc} {x + w - rx_v} "
             f"{y + h} H {x + rx_v} {arc} {x} {y + h - ry_v} V {y + ry_v} {arc} {x + rx_v} {y} Z")
        return _parse_path(d, tolerance)
    cx, cy = get("cx"), get("cy")
    rx_v, ry_v = (get("r"), get("r")) if name == "circle" else (get("rx"), get("ry"))
    if rx_v <= 0 or ry_v <= 0:
        return []
    arc = f"A {rx_v} {ry_v} 0 1 1"
    return _parse_path(f"M {cx + rx_v} {cy} {arc} {cx - rx_v} {cy} {arc} {cx + rx_v} {cy} Z", tolerance)


class _PathScanner:
    """Reads numbers, flags and command letters from SVG path data."""

    def __init__(self, text: str):
        self.text, self.position = text, 0

    def at_end(self) -> bool:
        self.position = _SEPARATORS_RE.match(self.text, self.position).end()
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
            raise SketchError(f"bad SVG path data at character {self.position}: {self.text[self.position:][:20]!r}")
        self.position = match.end()
        return float(match.group())

    def point(self) -> np.ndarray:
        return np.array([self.number(), self.number()])

    def flag(self) -> bool:
        if self.at_end() or self.text[self.position] not in "01":
            raise SketchError(f"bad SVG arc flag at character {self.position} (expected 0 or 1)")
        self.position += 1
        return self.text[self.position - 1] == "1"


def _parse_path(d: str, tolerance: float) -> list[np.ndarray]:
    """Flatten SVG path data into closed subpaths (each subpath is closed implicitly), user space."""
    scanner = _PathScanner(d)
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
                current.append(target)
            elif upper in "CS":
                first = (2 * position - control if previous in "CS" else position) if upper == "S" else \
                    origin + scanner.point()
                second, target = origin + scanner.point(), origin + scanner.point()
                current.extend(_flatten_cubic(position, first, second, target, tolerance))
                control = second
            elif upper in "QT":
                middle = (2 * position - control if previous in "QT" else position) if upper == "T" else \
                    origin + scanner.point()
                target = origin + scanner.point()
                current.extend(_flatten_quadratic(position, middle, target, tolerance))
                control = middle
            else:
                rx, ry, angle = abs(scanner.number()), abs(scanner.number()), scanner.number()
                large, sweep = scanner.flag(), scanner.flag()
                target = origin + scanner.point()
                current.extend(_flatten_arc(position, rx, ry, angle, large, sweep, target, tolerance))
            position = target
        previous = upper
    if current:
        subpaths.append(current)
    return [np.array(points, dtype=np.float64) for points in subpaths]


def _flatten_cubic(p0, p1, p2, p3, tolerance: float) -> list[np.ndarray]:
    """Uniform chords within ``tolerance``: deviation ≤ max|B''|/(8n²) with max|B''| ≤ 6·max second difference."""
    second = max(np.linalg.norm(p0 - 2 * p1 + p2), np.linalg.norm(p1 - 2 * p2 + p3))
    n = int(min(max(math.ceil(math.sqrt(0.75 * second / tolerance)), 1), _MAX_CURVE_SEGMENTS))
    t = (np.arange(1, n + 1) / n)[:, None]
    s = 1.0 - t
    return list(s**3 * p0 + 3 * s**2 * t * p1 + 3 * s * t**2 * p2 + t**3 * p3)


def _flatten_quadratic(p0, p1, p2, tolerance: float) -> list[np.ndarray]:
    n = int(min(max(math.ceil(math.sqrt(np.linalg.norm(p0 - 2 * p1 + p2) / (4 * tolerance))), 1),
                _MAX_CURVE_SEGMENTS))
    t = (np.arange(1, n + 1) / n)[:, None]
    return list((1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2)


def _flatten_arc(p0, rx, ry, angle_deg, large, sweep, p1, tolerance: float) -> list[np.ndarray]:
    """Elliptical arc by the endpoint-to-centre conversion of SVG 1.1 appendix F.6.5."""
    if np.allclose(p0, p1):
        return []
    if rx == 0 or ry == 0:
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
    if sweep and delta < 0:
        delta += 2 * math.pi
    elif not sweep and delta > 0:
        delta -= 2 * math.pi
    step = 2 * math.acos(max(-1.0, 1.0 - tolerance / max(rx, ry)))
    n = int(min(max(math.ceil(abs(delta) / max(step, 1e-9)), 2), _MAX_CURVE_SEGMENTS))
    theta = theta0 + delta * np.arange(1, n + 1) / n
    points = np.stack([rx * np.cos(theta), ry * np.sin(theta)], axis=1) @ rotation.T + centre
    points[-1] = p1
    return list(points)


def distinct_points(loop: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points of a closed loop [M, 2], the repeated closing point included."""
    return loop[np.any(loop != np.roll(loop, 1, axis=0), axis=1)] if len(loop) > 1 else loop
