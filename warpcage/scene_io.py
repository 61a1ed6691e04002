"""Scene files: the INRIA 3DGS PLY layout (binary and ASCII), antimatter15 ``.splat``, and extension dispatch.

Letters: N splats, K = (d + 1)² SH coefficients per colour channel, P properties per PLY vertex.

Reading rules shared by every reader (the same rule for every file, stated once here):

* Splats whose position, log-scale or SH coefficients are non-finite (NaN or ±inf; doubles beyond float32's
  range become ±inf), or whose opacity logit is NaN, are **dropped**; one :class:`SceneDataWarning` names the
  file, the count and the first file index.
* Opacity logits of ``+inf`` / ``-inf`` are **clamped** to ``±OPACITY_LOGIT_LIMIT`` (±20, opacity 1 − 2e-9 and
  2e-9); one warning gives the count.
* Quaternions (w, x, y, z) whose norm differs from 1 by more than ``1e-6`` are divided by their norm (sign kept);
  a zero or non-finite quaternion among the kept splats raises :class:`SceneFormatError` with the count and the
  first file index. Quaternions already unit length to 1e-6 are kept bit for bit, so write → read is exact.
* Extra properties are carried as they are (no finiteness rule).

Bounds (:data:`warpcage.limits.LIMITS`): a PLY header is at most 64 KiB of ASCII (only ``comment`` / ``obj_info``
lines may hold other bytes); the vertex count (PLY) or record count (``.splat``) is checked against
``LIMITS.max_splats`` and, for binary data, against the file size before anything is allocated. Every problem is
one :class:`~warpcage.errors.SceneFormatError` (or :class:`~warpcage.errors.LimitError`) line naming the file;
every warning is a :class:`SceneDataWarning` naming the file.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import pathlib
import re
import stat
import warnings
from collections.abc import Iterator

import numpy as np
from numpy.lib.recfunctions import structured_to_unstructured

from .atomic_file import atomic_output
from .compressed_ply import is_compressed_ply, read_compressed_ply
from .confine import ConfineRoot, check_confined
from .errors import SceneFormatError, SplatDataError, WarpcageWarning
from .formats import format_for
from .limits import check_limit
from .sog import read_sog_arrays
from .splats import SH_C0, GaussianSplats
from .spz import read_spz_arrays, spz_bytes

__all__ = [
    "OPACITY_LOGIT_LIMIT",
    "SCENE_EXTENSIONS",
    "SceneDataWarning",
    "load_scene",
    "read_ply",
    "read_splat",
    "read_spz",
    "reading_notes",
    "write_spz",
    "save_scene",
    "write_ply",
    "write_splat",
]

#: Opacity logits of ±inf are clamped to ±this value on read (sigmoid(20) = 1 − 2.06e-9).
OPACITY_LOGIT_LIMIT = 20.0

#: File extensions :func:`load_scene` and :func:`save_scene` understand (lower case).
SCENE_EXTENSIONS = (".ply", ".splat", ".spz", ".json", ".usd", ".usda", ".usdc", ".usdz")

#: Quaternions within this distance of unit norm are left untouched on read.
_QUAT_NORM_TOLERANCE = 1e-6

#: Smallest linear scale a ``.splat`` file may hold; zero scales are raised to it before the log.
_MIN_SPLAT_SCALE = 1e-30

#: A PLY header (``ply`` to ``end_header``) longer than this is refused.
_MAX_HEADER_BYTES = 64 * 1024
#: Element counts with more digits are refused before conversion (10¹⁸ is far above every limit).
_MAX_COUNT_DIGITS = 18
#: ASCII PLY values longer than this many characters are refused (float repr needs at most 24).
_MAX_ASCII_TOKEN = 64
_ASCII_ROWS_PER_CHUNK = 1 << 16

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}

_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")  # fmt: skip
_NORMALS = ("nx", "ny", "nz")
_F_REST = re.compile(r"f_rest_([0-9]+)\Z")
_INDEXED_FAMILY = re.compile(r"(f_dc|f_rest|scale|rot)_([0-9]+)\Z")  # 3DGS properties with an index
_COUNT = re.compile(rb"[0-9]+\Z")  # ASCII digits only (str.isdigit() accepts '\u0661\u0662', int() reads it)
_PRINTABLE = re.compile(rb"[\t\r\n -~]*\Z")  # a header line other than a comment
_DEGREE_OF_REST_COUNT = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest_* properties -> SH degree

# antimatter15 .splat record: 32 bytes, little-endian.
_SPLAT_RECORD = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)),
                          ("rot", "u1", (4,))])  # fmt: skip


class SceneDataWarning(WarpcageWarning):
    """A scene file was readable but some values were dropped, clamped or could not be stored.

    Created as ``SceneDataWarning(message, path=file)``; ``str()`` is ``"FILE: message"`` (one line), which the
    CLI prints as ``warpcage: warning: FILE: message``.
    """


def _warn(message: str, path: str, stacklevel: int = 3) -> None:
    warnings.warn(SceneDataWarning(message, path=path), stacklevel=stacklevel)


def _show(text: bytes | str, limit: int = 60) -> str:
    """Text from a file, for a one-line message: stripped, cut to ``limit`` characters, non-printable and
    non-ASCII characters escaped (``\\xff``), in single quotes."""
    if isinstance(text, bytes):
        text = text.decode("ascii", "backslashreplace")
    text = text.strip()
    cut = re.sub(r"[^ -~]", lambda m: ascii(m.group())[1:-1], text[:limit])
    return f"'{cut}{'...' if len(text) > limit else ''}'"


def _first_line(error: BaseException, limit: int = 100) -> str:
    """An exception as one short line, for a message."""
    text = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return _show(text, limit)[1:-1]


# ============================================================================ PLY header


@dataclasses.dataclass
class _Property:
    name: str
    type_name: str  # PLY type of a scalar property, or of the items of a list property
    count_type: str | None = None  # PLY type of the length prefix of a list property; None for scalars


@dataclasses.dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property]

    def record_size(self) -> int | None:
        """Bytes per instance in a binary file, or None when a list property makes it variable."""
        if any(p.count_type is not None for p in self.properties):
            return None
        return sum(np.dtype(_PLY_TYPES[p.type_name]).itemsize for p in self.properties)


@dataclasses.dataclass
class _PlyHeader:
    format: str
    elements: list[_Element]
    size: int  # bytes up to and including the end_header line


def _read_ply_header(handle, path: str) -> _PlyHeader:
    """Parse a PLY header from ``handle`` (at byte 0), reading at most ``_MAX_HEADER_BYTES``.

    Lines must be printable ASCII (``comment`` and ``obj_info`` lines may hold any bytes); counts are ASCII
    digits; names are printable ASCII tokens. Raises :class:`SceneFormatError` naming ``path`` otherwise.
    """
    first = handle.readline(64)
    if not first:
        raise SceneFormatError("empty file, expected a PLY file", path=path)
    if first.rstrip(b"\r\n") != b"ply":
        raise SceneFormatError(f"not a PLY file: first line is {_show(first, 20)}, expected 'ply'", path=path)
    size = len(first)
    fmt = None
    elements: list[_Element] = []
    seen: dict[str, set[str]] = {}  # element name -> its property names
    number = 1
    while True:
        raw = handle.readline(_MAX_HEADER_BYTES - size + 1)
        size += len(raw)
        number += 1
        if size > _MAX_HEADER_BYTES:
            raise SceneFormatError(
                f"PLY header has no end_header line in its first {_MAX_HEADER_BYTES} bytes", path=path
            )
        if not raw.endswith(b"\n"):
            raise SceneFormatError(f"PLY header has no end_header line (the file ends at byte {size})", path=path)
        words = raw.split()
        if not words or words[0] in (b"comment", b"obj_info"):
            continue
        if not _PRINTABLE.match(raw):
            raise SceneFormatError(
                f"PLY header line {number} holds bytes that are not printable ASCII "
                f"({_show(raw)}); only comment lines may",
                path=path,
            )
        line = raw.decode("ascii").strip()
        words = line.split()
        keyword = words[0]
        if keyword == "end_header":
            break
        if keyword == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise SceneFormatError(
                    f"unsupported PLY format line {_show(line)} (expected ascii, "
                    "binary_little_endian or binary_big_endian)",
                    path=path,
                )
            if fmt is not None:
                raise SceneFormatError("PLY header has two format lines", path=path)
            fmt = words[1]
        elif keyword == "element":
            if len(words) != 3 or not _COUNT.match(words[2].encode()):
                raise SceneFormatError(
                    f"bad PLY element line {_show(line)} (expected 'element NAME COUNT' with a count of ASCII digits)",
                    path=path,
                )
            if len(words[2]) > _MAX_COUNT_DIGITS:
                raise SceneFormatError(f"element {words[1]!r} declares a count of {len(words[2])} digits", path=path)
            if words[1] in seen:
                raise SceneFormatError(f"PLY header declares element {words[1]!r} twice", path=path)
            elements.append(_Element(words[1], int(words[2]), []))
            seen[words[1]] = set()
        elif keyword == "property":
            if not elements:
                raise SceneFormatError(f"PLY property line {_show(line)} comes before any element", path=path)
            prop = _parse_property(words, line, path)
            if prop.name in seen[elements[-1].name]:
                raise SceneFormatError(f"element {elements[-1].name!r} has property {prop.name!r} twice", path=path)
            seen[elements[-1].name].add(prop.name)
            elements[-1].properties.append(prop)
        else:
            raise SceneFormatError(f"unknown PLY header line {_show(line)}", path=path)
    if fmt is None:
        raise SceneFormatError("PLY header has no format line", path=path)
    return _PlyHeader(fmt, elements, size)


def _parse_property(words: list[str], line: str, path: str) -> _Property:
    if len(words) == 3 and words[1] in _PLY_TYPES:
        return _Property(words[2], words[1])
    if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
        return _Property(words[4], words[3], count_type=words[2])
    types = [
        word for word in (words[2:4] if len(words) > 1 and words[1] == "list" else words[1:2]) if word not in _PLY_TYPES
    ]
    detail = f": unknown type {_show(types[0], 20)}" if types else " (expected 'property TYPE NAME')"
    raise SceneFormatError(f"bad PLY property line {_show(line)}{detail}", path=path)


@dataclasses.dataclass
class _VertexLayout:
    """Which vertex properties feed which splat fields."""

    rest: list[str]  # f_rest_0 .. f_rest_{3(K-1)-1}
    extra: list[str]  # further float properties, in file order
    dropped: list[str]  # further non-float properties (not kept)


def _vertex_layout(element: _Element, path: str) -> _VertexLayout:
    by_name = {p.name: p for p in element.properties}
    lists = [p.name for p in element.properties if p.count_type is not None]
    if lists:
        raise SceneFormatError(
            f"vertex element has list properties {lists}; the 3DGS layout has scalars only", path=path
        )
    missing = [name for name in _REQUIRED if name not in by_name]
    if missing:
        raise SceneFormatError(f"vertex element lacks required 3DGS properties: {' '.join(missing)}", path=path)
    for p in element.properties:
        family = _INDEXED_FAMILY.match(p.name)
        if family and family.group(2) != str(int(family.group(2))):
            canonical = f"{family.group(1)}_{int(family.group(2))}"
            raise SceneFormatError(
                f"property {p.name!r} is ambiguous: its index has a leading zero (is it "
                f"{canonical!r}?{' That property exists too.' if canonical in by_name else ''})",
                path=path,
            )
    rest_index = {int(m.group(1)): p.name for p in element.properties if (m := _F_REST.match(p.name))}
    if len(rest_index) not in _DEGREE_OF_REST_COUNT or sorted(rest_index) != list(range(len(rest_index))):
        raise SceneFormatError(
            f"vertex element has {len(rest_index)} f_rest_* properties; expected "
            "f_rest_0.. with 0, 9, 24 or 45 of them (SH degree 0..3)",
            path=path,
        )
    rest = [rest_index[i] for i in range(len(rest_index))]
    for name in (*_REQUIRED, *rest):
        if _PLY_TYPES[by_name[name].type_name][0] != "f":
            raise SceneFormatError(
                f"property {name} has type {by_name[name].type_name}, expected float "
                "(float, float32, double or float64)",
                path=path,
            )
    known = set(_REQUIRED) | set(rest) | set(_NORMALS)
    others = [p for p in element.properties if p.name not in known]
    return _VertexLayout(
        rest=rest,
        extra=[p.name for p in others if _PLY_TYPES[p.type_name][0] == "f"],
        dropped=[p.name for p in others if _PLY_TYPES[p.type_name][0] != "f"],
    )


# ============================================================================ PLY data


def _path_argument(path, what: str, error: type = SceneFormatError) -> str:
    """``path`` as a ``str``, or ``error`` when it is not a usable file system path."""
    try:
        text = os.fsdecode(path)
    except TypeError:
        raise error(f"{what} path must be a str or os.PathLike, got {type(path).__name__}") from None
    if not text or "\0" in text:
        raise error(f"{what} path {text!r} is empty or holds a NUL character")
    return text


def _open_for_read(path: str):
    """Open a regular file for binary reading, or raise :class:`SceneFormatError` naming it."""
    try:
        info = os.stat(path)
    except OSError as error:
        raise SceneFormatError(f"cannot open: {error.strerror or error}", path=path) from None
    if stat.S_ISDIR(info.st_mode):
        raise SceneFormatError("is a folder, not a scene file", path=path)
    if not stat.S_ISREG(info.st_mode):
        raise SceneFormatError("is not a regular file (a device, pipe or socket)", path=path)
    try:
        return open(path, "rb")
    except OSError as error:
        raise SceneFormatError(f"cannot open: {error.strerror or error}", path=path) from None


def _binary_vertex_table(handle, header: _PlyHeader, vertex_at: int, path: str) -> np.ndarray:
    """Read the vertex element of a binary PLY: shape [N, P] float32, columns in property order."""
    endian = _PLY_FORMATS[header.format] or ""  # "<" or ">": the format is binary
    offset = header.size
    for element in header.elements[:vertex_at]:
        size = element.record_size()
        if size is None:
            lists = [p.name for p in element.properties if p.count_type is not None]
            raise SceneFormatError(
                f"cannot skip element {element.name!r} before 'vertex': its list properties "
                f"{lists} make its size unknown",
                path=path,
            )
        offset += size * element.count
    vertex = header.elements[vertex_at]
    dtype = np.dtype([(p.name, endian + _PLY_TYPES[p.type_name]) for p in vertex.properties])
    vertex_end = offset + dtype.itemsize * vertex.count
    file_size = os.fstat(handle.fileno()).st_size
    if file_size < vertex_end:
        raise SceneFormatError(
            f"truncated: the header promises {vertex.count} vertices ({dtype.itemsize} bytes "
            f"each) ending at byte {vertex_end}, but the file has {file_size} bytes",
            path=path,
        )
    sizes = [element.record_size() for element in header.elements[vertex_at + 1 :]]
    known = [size for size in sizes if size is not None]
    if len(known) == len(sizes):
        expected = vertex_end + sum(s * e.count for s, e in zip(known, header.elements[vertex_at + 1 :]))
        if file_size < expected:
            raise SceneFormatError(
                f"truncated: the header describes {expected} bytes, the file has {file_size}", path=path
            )
        trailing = file_size - expected
        if trailing >= dtype.itemsize:
            raise SceneFormatError(
                f"{trailing} bytes follow the data the header describes (at least one more "
                f"vertex record of {dtype.itemsize} bytes): the element counts are wrong",
                path=path,
            )
        if trailing:
            handle.seek(expected)
            if handle.read(trailing).strip(b" \t\r\n"):
                _warn(f"ignored {trailing} trailing bytes after the PLY data", path, stacklevel=4)
    handle.seek(offset)
    records = np.frombuffer(handle.read(dtype.itemsize * vertex.count), dtype=dtype, count=vertex.count)
    # One pass over the records (a view when every property is little-endian float32, the usual case).
    table = structured_to_unstructured(records, dtype=np.float32)
    return table.reshape(vertex.count, len(vertex.properties))


def _ascii_vertex_table(handle, header: _PlyHeader, vertex_at: int, path: str) -> np.ndarray:
    """Read the vertex element of an ASCII PLY (one instance per line): shape [N, P] float64.

    Values are converted ``_ASCII_ROWS_PER_CHUNK`` rows at a time, so memory stays proportional to the file.
    """
    lines = [line for line in handle.read().splitlines() if line.strip()]
    total = sum(element.count for element in header.elements)
    if len(lines) < total:
        raise SceneFormatError(
            f"truncated: the header promises {total} element lines, the file has {len(lines)}", path=path
        )
    if len(lines) > total:
        raise SceneFormatError(
            f"{len(lines) - total} non-empty lines follow the data the header describes: the element counts are wrong",
            path=path,
        )
    start = sum(element.count for element in header.elements[:vertex_at])
    vertex = header.elements[vertex_at]
    width = len(vertex.properties)
    table = np.empty((vertex.count, width), dtype=np.float64)
    for first in range(0, vertex.count, _ASCII_ROWS_PER_CHUNK):
        chunk = lines[start + first : start + min(first + _ASCII_ROWS_PER_CHUNK, vertex.count)]
        rows = [line.split() for line in chunk]
        counts = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
        bad = np.nonzero(counts != width)[0]
        if bad.size:
            raise SceneFormatError(
                f"{bad.size} vertex row(s) have the wrong number of values; row "
                f"{first + int(bad[0])} has {int(counts[bad[0]])}, expected {width}",
                path=path,
            )
        flat = [token for row in rows for token in row]
        longest = max(map(len, flat), default=0)
        if longest > _MAX_ASCII_TOKEN:
            raise SceneFormatError(
                f"vertex data has a value {longest} characters long (at most {_MAX_ASCII_TOKEN})", path=path
            )
        try:
            if any(b"_" in line for line in chunk):  # Python's float() reads '1_0' as 10; PLY does not
                raise ValueError("'_' in a number")
            values = np.array(flat, dtype=f"S{max(longest, 1)}").astype(np.float64)
        except ValueError as error:
            raise SceneFormatError(
                f"vertex data has a value that is not a number ({_first_line(error)})", path=path
            ) from None
        table[first : first + len(rows)] = values.reshape(len(rows), width)
    return table


def read_ply(path: str | os.PathLike) -> GaussianSplats:
    """Read a 3D Gaussian splat scene in the INRIA 3DGS PLY layout.

    Accepts ``binary_little_endian``, ``binary_big_endian`` and ``ascii`` PLY with one ``vertex`` element holding
    ``x y z f_dc_0..2 opacity scale_0..2 rot_0..3`` and optionally ``nx ny nz`` (ignored) and ``f_rest_*`` (0, 9,
    24 or 45 of them: SH degree 0..3, channel-major, ``f_rest[c*(K-1) + j]`` = channel c of coefficient j+1).
    Those properties may be ``float``/``float32``/``double``/``float64`` and are converted to float32. Further
    float properties go to ``extra``; further non-float ones are dropped with a :class:`SceneDataWarning`.
    Other elements before the vertex element are skipped (in a binary file only when they have no list
    properties); elements after it are ignored, but must be complete when their size is known. A file with a
    ``chunk`` element is a SuperSplat / PlayCanvas compressed PLY and is decoded by
    :mod:`warpcage.compressed_ply` (quantised: positions and scales to 1/2047 of their chunk's range).

    Counts: fewer bytes or lines than the header promises is an error. Binary bytes after the described data:
    whitespace shorter than one vertex record (a stray newline) is ignored, other bytes shorter than a record give
    a warning, a record or more is an error (the element counts are wrong). ASCII: one element instance per line,
    blank lines ignored, any further non-empty line is an error.

    Non-finite values follow the module rule (drop / clamp / normalise, see the module docstring).

    Args:
        path: The ``.ply`` file.

    Returns:
        The splats: ``means`` (N, 3), ``quats`` (N, 4) wxyz unit, ``log_scales`` (N, 3) log σ, ``opacity_logits``
        (N,), ``sh`` (N, K, 3) raw with ``sh[:, 0] = f_dc``, ``extra`` name -> (N,); all float32, world units
        of the file.

    Raises:
        SceneFormatError: missing, a folder or not a regular file; not a PLY file, empty, a header longer than
            64 KiB or with non-ASCII bytes outside comments, truncated, inconsistent counts, unknown property
            types, missing, duplicated, ambiguous (``f_rest_00``) or non-float required properties, list
            properties in the vertex element, an unskippable element, ASCII rows of the wrong width or values that
            are not numbers, zero or non-finite quaternions.
        LimitError: the vertex count is above ``LIMITS.max_splats``.
    """
    path = _path_argument(path, "scene file")
    with _open_for_read(path) as handle:
        header = _read_ply_header(handle, path)
        if is_compressed_ply(header):
            arrays = read_compressed_ply(handle, header, path)
            return _clean_splats(path, **arrays, extra={})
        vertex_at = [i for i, element in enumerate(header.elements) if element.name == "vertex"]
        if len(vertex_at) != 1:
            raise SceneFormatError(
                f"expected one 'vertex' element, found {len(vertex_at)} (elements: "
                f"{_show(' '.join(e.name for e in header.elements))})",
                path=path,
            )
        check_limit(header.elements[vertex_at[0]].count, "max_splats", "splats (PLY vertex count)", path=path)
        layout = _vertex_layout(header.elements[vertex_at[0]], path)
        read = _ascii_vertex_table if header.format == "ascii" else _binary_vertex_table
        with np.errstate(over="ignore"):  # doubles beyond float32 become ±inf: dropped by the module rule
            table = read(handle, header, vertex_at[0], path)
    if layout.dropped:
        _warn(f"dropped non-float vertex properties {layout.dropped}", path)
    n = header.elements[vertex_at[0]].count
    column_of = {p.name: i for i, p in enumerate(header.elements[vertex_at[0]].properties)}

    def gather(names) -> np.ndarray:
        columns = [column_of[name] for name in names]
        with np.errstate(over="ignore"):
            if columns and columns == list(range(columns[0], columns[0] + len(columns))):  # a run: slice (fast)
                return np.array(table[:, columns[0] : columns[0] + len(columns)], dtype=np.float32)
            return table[:, columns].astype(np.float32)

    k = (_DEGREE_OF_REST_COUNT[len(layout.rest)] + 1) ** 2
    sh = np.empty((n, k, 3), dtype=np.float32)
    sh[:, 0] = gather(("f_dc_0", "f_dc_1", "f_dc_2"))
    sh[:, 1:] = gather(layout.rest).reshape(n, 3, k - 1).transpose(0, 2, 1)
    return _clean_splats(
        path,
        means=gather(("x", "y", "z")),
        quats=gather(("rot_0", "rot_1", "rot_2", "rot_3")),
        log_scales=gather(("scale_0", "scale_1", "scale_2")),
        opacity_logits=gather(("opacity",))[:, 0],
        sh=sh,
        extra={name: gather((name,))[:, 0] for name in layout.extra},
    )


_READING_NOTES: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("reading_notes", default=None)


@contextlib.contextmanager
def reading_notes() -> Iterator[list[str]]:
    """Collect, while active, what the readers did to the data that is no problem but worth knowing (quaternions
    normalised, with the range of their norms in the file): ``with reading_notes() as notes: load_scene(...)``.
    ``warpcage info`` prints them."""
    notes: list[str] = []
    token = _READING_NOTES.set(notes)
    try:
        yield notes
    finally:
        _READING_NOTES.reset(token)


def _clean_splats(path: str, *, means, quats, log_scales, opacity_logits, sh, extra) -> GaussianSplats:
    """Apply the module's reading rules (drop non-finite, clamp ±inf logits, normalise quaternions) to a
    reader's arrays, first taken to float32 (values beyond its range become ±inf, which the rules then drop)."""
    with np.errstate(over="ignore"):
        means, quats, log_scales, opacity_logits, sh = (
            np.asarray(a, dtype=np.float32) for a in (means, quats, log_scales, opacity_logits, sh)
        )
    n = means.shape[0]
    keep = (np.isfinite(means).all(axis=1) & np.isfinite(log_scales).all(axis=1)
            & np.isfinite(sh).all(axis=(1, 2)) & ~np.isnan(opacity_logits))  # fmt: skip
    file_index = np.arange(n)
    if not keep.all():
        first = int(np.argmin(keep))
        _warn(
            f"dropped {int((~keep).sum())} of {n} splats with non-finite position, scale or SH, or NaN "
            f"opacity (first at index {first})",
            path,
            stacklevel=4,
        )
        means, quats, log_scales = means[keep], quats[keep], log_scales[keep]
        opacity_logits, sh, file_index = opacity_logits[keep], sh[keep], file_index[keep]
        extra = {name: value[keep] for name, value in extra.items()}
    infinite = np.isinf(opacity_logits)
    if infinite.any():
        first = int(file_index[np.argmax(infinite)])
        _warn(
            f"clamped {int(infinite.sum())} infinite opacity logit(s) to ±{OPACITY_LOGIT_LIMIT:g} (first at "
            f"index {first})",
            path,
            stacklevel=4,
        )
        limit = np.float32(OPACITY_LOGIT_LIMIT)
        opacity_logits = np.where(infinite, np.copysign(limit, opacity_logits), opacity_logits).astype(np.float32)
    norms = np.linalg.norm(quats.astype(np.float64), axis=1)
    bad = ~np.isfinite(norms) | (norms == 0.0)
    if bad.any():
        raise SceneFormatError(
            f"{int(bad.sum())} quaternion(s) are zero or non-finite (first at splat index "
            f"{int(file_index[np.argmax(bad)])})",
            path=path,
        )
    off = np.abs(norms - 1.0) > _QUAT_NORM_TOLERANCE
    collector = _READING_NOTES.get()
    if off.any() and collector is not None:
        collector.append(
            f"{int(off.sum()):,} of {len(norms):,} quaternions were not unit length in the file (norms "
            f"{norms.min():.3g} to {norms.max():.3g}); normalised on reading"
        )
    if off.any():
        quats = quats.copy()
        quats[off] = (quats[off] / norms[off, None]).astype(np.float32)
    return GaussianSplats(means, quats, log_scales, opacity_logits, sh, extra)


# ============================================================================ PLY writing


def _ply_property_names(splats: GaussianSplats, normals: bool, path: str) -> list[str]:
    k = splats.sh.shape[1]
    standard = ["x", "y", "z", *(_NORMALS if normals else ()), "f_dc_0", "f_dc_1", "f_dc_2",
                *(f"f_rest_{i}" for i in range(3 * (k - 1))), "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]  # fmt: skip
    reserved = set(_REQUIRED) | set(_NORMALS)
    for name in splats.extra:
        if not re.fullmatch(r"[!-~]+", name):
            raise SplatDataError(
                f"extra property name {name!r} is not a PLY token (printable ASCII, no spaces)", path=path
            )
        if name in reserved or _F_REST.match(name):
            raise SplatDataError(f"extra property name {name!r} collides with a 3DGS property", path=path)
    return standard + list(splats.extra)


def write_ply(splats: GaussianSplats, path: str | os.PathLike, *, binary: bool = True, normals: bool = True) -> None:
    """Write splats as an INRIA 3DGS PLY file, atomically.

    Property order is the reference trainer's: ``x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3``,
    then ``extra`` in its dict order; all ``float`` (float32). Normals are written as zeros (tools expect them).
    Values are written as stored (raw log scales, logits, wxyz quaternions); :func:`read_ply` of the result gives
    every value back bit for bit (ASCII uses 9 significant digits, which round-trips float32), provided the
    quaternions are unit length to 1e-6 and the values are finite.

    Args:
        splats: The splats to write.
        path: Destination ``.ply`` file; its folder is created if missing.
        binary: ``binary_little_endian`` when True, ``ascii`` otherwise.
        normals: Write the ``nx ny nz`` properties (zeros).

    Raises:
        SplatDataError: ``splats`` is not a :class:`GaussianSplats`, or an extra property name is not a PLY token
            or collides with a 3DGS property.
    """
    path = _path_argument(path, "scene file")
    if not isinstance(splats, GaussianSplats):
        raise SplatDataError(f"write_ply needs GaussianSplats, got {type(splats).__name__}", path=path)
    names = _ply_property_names(splats, normals, path)
    n = len(splats)
    table = np.zeros((n, len(names)), dtype="<f4")
    column = 0

    def put(values: np.ndarray) -> None:
        nonlocal column
        values = values.reshape(n, int(np.prod(values.shape[1:])))
        table[:, column : column + values.shape[1]] = values
        column += values.shape[1]

    put(splats.means)
    column += 3 if normals else 0
    put(splats.sh[:, 0])
    put(splats.sh[:, 1:].transpose(0, 2, 1))  # channel-major f_rest
    put(splats.opacity_logits)
    put(splats.log_scales)
    put(splats.quats)
    for value in splats.extra.values():
        put(value)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment 3D Gaussian splats (INRIA 3DGS layout) written by warpcage", f"element vertex {n}",
              *(f"property float {name}" for name in names), "end_header"]  # fmt: skip
    with atomic_output(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            handle.write(table.tobytes())
        else:
            np.savetxt(handle, table, fmt="%.9g")


# ============================================================================ .splat (antimatter15)


def read_splat(path: str | os.PathLike) -> GaussianSplats:
    """Read an antimatter15 ``.splat`` file (32-byte records, no header).

    Each record: float32 position ×3, float32 **linear** scale ×3, RGBA uint8, quaternion uint8 ×4 (w first,
    ``q = (byte - 128) / 128``). Decoding: ``f_dc = (rgb/255 - 0.5) / SH_C0`` (SH degree 0), alpha is clamped to
    [0.5/255, 1 - 0.5/255] before ``logit`` so opacity logits are finite (|logit| ≤ 6.24), scales of exactly 0
    are raised to 1e-30 before ``log``; negative or non-finite scales give NaN log-scales and those splats are
    dropped by the module rule, which also normalises the quaternions.

    Args:
        path: The ``.splat`` file. A zero-byte file is a valid scene of zero splats (:func:`load_scene` refuses
            it as an empty scene).

    Returns:
        The splats (SH degree 0, no ``extra``), float32, in the file's order.

    Raises:
        SceneFormatError: missing, a folder or not a regular file; the size is not a multiple of 32 bytes; a
            quaternion is all zero (bytes 128).
        LimitError: more records than ``LIMITS.max_splats`` (checked from the file size before reading).
    """
    path = _path_argument(path, "scene file")
    with _open_for_read(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        if size % _SPLAT_RECORD.itemsize:
            raise SceneFormatError(
                f"file size {size} is not a multiple of {_SPLAT_RECORD.itemsize} bytes (antimatter15 .splat records)",
                path=path,
            )
        check_limit(size // _SPLAT_RECORD.itemsize, "max_splats", "splats (.splat records)", path=path)
        data = handle.read(size)
    if len(data) != size:
        raise SceneFormatError(f"the file changed while it was read ({size} bytes, then {len(data)})", path=path)
    records = np.frombuffer(data, dtype=_SPLAT_RECORD)
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN (signalling ones too) are dropped by _clean_splats
        scales = records["scale"].astype(np.float64)
        log_scales = np.log(np.where(scales == 0.0, _MIN_SPLAT_SCALE, scales))
    rgba = records["rgba"].astype(np.float64) / 255.0
    alpha = np.clip(rgba[:, 3], 0.5 / 255.0, 1.0 - 0.5 / 255.0)
    sh = ((rgba[:, :3] - 0.5) / SH_C0)[:, None, :]
    return _clean_splats(
        path,
        means=records["position"].astype(np.float32),  # float32 to float32: no cast, no warning
        quats=((records["rot"].astype(np.float64) - 128.0) / 128.0).astype(np.float32),
        log_scales=log_scales.astype(np.float32),
        opacity_logits=np.log(alpha / (1.0 - alpha)).astype(np.float32),
        sh=sh.astype(np.float32),
        extra={},
    )


#: log of the largest / smallest positive float32 (a linear ``.splat`` scale must lie between them).
_LOG_FLOAT32_MAX = float(np.log(np.finfo(np.float32).max))
_LOG_FLOAT32_TINY = float(np.log(np.finfo(np.float32).smallest_subnormal))


def _splat_unstorable(splats: GaussianSplats) -> list[tuple[np.ndarray, str]]:
    """(mask, reason) of every value a ``.splat`` record cannot hold."""
    quats = splats.quats.astype(np.float64)
    norms = np.linalg.norm(quats, axis=1)
    log_scales = splats.log_scales.astype(np.float64)
    return [
        (~np.isfinite(splats.means).all(axis=1), "non-finite position"),
        (~np.isfinite(log_scales).all(axis=1), "non-finite log scale"),
        (
            np.isfinite(log_scales).all(axis=1) & (log_scales.max(axis=1) > _LOG_FLOAT32_MAX),
            f"scale above float32's largest value (log scale > {_LOG_FLOAT32_MAX:.2f})",
        ),
        (
            np.isfinite(log_scales).all(axis=1) & (log_scales.min(axis=1) < _LOG_FLOAT32_TINY),
            f"scale below float32's smallest positive value (log scale < {_LOG_FLOAT32_TINY:.2f})",
        ),
        (~np.isfinite(splats.sh[:, 0]).all(axis=1), "non-finite DC colour"),
        (np.isnan(splats.opacity_logits), "NaN opacity"),
        (~np.isfinite(norms) | (norms == 0.0), "zero or non-finite quaternion"),
    ]


def write_splat(splats: GaussianSplats, path: str | os.PathLike) -> None:
    """Write splats as an antimatter15 ``.splat`` file (32-byte records), atomically, in the splats' order.

    Encoding: position float32; scale ``exp(log_scales)`` float32; ``rgb = round(255·clip(SH_C0·f_dc + 0.5,
    0, 1))``; ``alpha = round(255·sigmoid(opacity_logit))``; quaternion normalised then
    ``round(clip(q·128 + 128, 0, 255))``, w first. Quantisation error on read-back: |Δ f_dc| ≤ 0.5/255/SH_C0
    ≈ 0.007 inside the representable colour range, |Δ opacity| ≤ 0.5/255 (opacities below 0.5/255 are stored
    as alpha 0 and come back as 0.5/255, those above 1 − 0.5/255 come back there: every splat keeps its
    visibility), rotations to about 1/128 per quaternion component, scales to float32 rounding.

    What the format cannot hold is refused **before anything is written** (:class:`SceneFormatError` naming
    ``path``, counting the splats and giving the first index): non-finite positions, log scales, DC colours or
    quaternions, NaN opacities, zero quaternions, and scales that overflow float32 (log scale > 88.72) or
    underflow it to zero (log scale < −103.28) — the reader would drop or change those splats. Loss that is
    inherent to the format is a :class:`SceneDataWarning` naming ``path``: SH bands above degree 0 and ``extra``
    properties (no room in a record), and DC colours more than half a step outside [0, 1] (clipped to 8 bits).

    Args:
        splats: The splats to write.
        path: Destination ``.splat`` file; its folder is created if missing.

    Raises:
        SplatDataError: ``splats`` is not a :class:`GaussianSplats`.
        SceneFormatError: a value the format cannot hold (see above).
    """
    path = _path_argument(path, "scene file")
    if not isinstance(splats, GaussianSplats):
        raise SplatDataError(f"write_splat needs GaussianSplats, got {type(splats).__name__}", path=path)
    for bad, reason in _splat_unstorable(splats):
        if bad.any():
            raise SceneFormatError(
                f"the .splat format cannot store {int(bad.sum())} splat(s) with {reason} "
                f"(first at index {int(np.argmax(bad))}); nothing was written",
                path=path,
            )
    dc = splats.sh[:, 0].astype(np.float64)
    quats = splats.quats.astype(np.float64)
    norms = np.linalg.norm(quats, axis=1)
    colour = SH_C0 * dc + 0.5
    lost = []
    if splats.sh_degree > 0:
        lost.append(f"SH degree {splats.sh_degree} (kept degree 0)")
    if splats.extra:
        lost.append(f"extra properties {sorted(splats.extra)}")
    clipped = ((colour < -0.5 / 255.0) | (colour > 1.0 + 0.5 / 255.0)).any(axis=1)  # beyond rounding
    if clipped.any():
        lost.append(f"DC colours outside [0, 1] of {int(clipped.sum())} splat(s) (clipped)")
    if lost:
        _warn(f"the .splat format cannot store {' and '.join(lost)}", path, stacklevel=3)
    records = np.zeros(len(splats), dtype=_SPLAT_RECORD)
    records["position"] = splats.means
    with np.errstate(over="ignore"):
        records["scale"] = np.exp(splats.log_scales.astype(np.float64)).astype(np.float32)
        alpha = 1.0 / (1.0 + np.exp(-splats.opacity_logits.astype(np.float64)))
    records["rgba"][:, :3] = np.rint(np.clip(colour, 0.0, 1.0) * 255.0)
    records["rgba"][:, 3] = np.rint(alpha * 255.0)
    records["rot"] = np.rint(np.clip(quats / norms[:, None] * 128.0 + 128.0, 0.0, 255.0))
    with atomic_output(path, "wb") as handle:
        handle.write(records.tobytes())


# ============================================================================ dispatch


def read_spz(path: str | os.PathLike) -> GaussianSplats:
    """Read a Niantic SPZ file (versions 2 and 3: gzip; 4: zstd streams), turned from SPZ's RUB axes into the
    INRIA frame (see :mod:`warpcage.spz`); quantised values, then the module's reading rules.

    Raises:
        SceneFormatError: not an SPZ file, an unsupported version, inconsistent sizes, corrupt streams.
        LimitError: more points than ``LIMITS.max_splats``.
    """
    path = _path_argument(path, "scene file")
    with _open_for_read(path) as handle:  # the same checks (exists, regular file, readable) as the other readers
        arrays = read_spz_arrays(handle, path)
    return _clean_splats(path, **arrays, extra={})


def write_spz(splats: GaussianSplats, path: str | os.PathLike) -> None:
    """Write splats as a Niantic SPZ version 4 file (zstd streams, SPZ's RUB axes; lossy: see
    :func:`warpcage.spz.spz_bytes`), atomically.

    Raises:
        SplatDataError: invalid splats. SceneFormatError: positions beyond SPZ's fixed-point range.
    """
    if not isinstance(splats, GaussianSplats):
        raise SplatDataError(f"expected GaussianSplats, got {type(splats).__name__}")
    splats.validate()
    path = _path_argument(path, "SPZ file")
    try:
        data = spz_bytes(splats.means, splats.quats, splats.log_scales, splats.opacities, splats.sh)
    except SceneFormatError as error:
        raise SceneFormatError(error.reason, path=path) from None
    with atomic_output(path) as handle:
        handle.write(data)


def _extension(path: str) -> str:
    ext = pathlib.Path(path).suffix.lower()
    if ext not in SCENE_EXTENSIONS:
        raise SceneFormatError(
            f"unknown scene file extension {ext or '(none)'!r}; supported: {', '.join(SCENE_EXTENSIONS)}", path=path
        )
    return ext


def load_scene(path: str | os.PathLike, *, confine: ConfineRoot = None) -> GaussianSplats:
    """Read splats from a scene file, choosing the reader from the extension (case-insensitive).

    ``.ply`` → :func:`read_ply`, ``.splat`` → :func:`read_splat`, ``.spz`` → :func:`read_spz`, ``.json`` → a SOG
    v2 ``meta.json`` (:mod:`warpcage.sog`; its images must lie beside it), ``.usd``/``.usda``/``.usdc``/``.usdz`` →
    the reader :mod:`warpcage.formats` finds (:func:`warpcage.usd_io.read_usd_splats`, which checks every layer the
    stage composes against ``confine``).

    Args:
        path: The scene file.
        confine: A folder the scene file (and, for USD, every file it refers to) must lie in, symlinks followed;
            None reads anything the process can (:mod:`warpcage.confine`).

    Returns:
        The splats (at least one), float32, raw 3DGS parametrisation (see :class:`GaussianSplats`).

    Raises:
        SceneFormatError: an unknown extension (the message lists the supported ones), a missing or unreadable
            file, a folder, a malformed file, or an empty scene (no splats, or none left after the reading
            rules dropped the non-finite ones).
        ConfinementError: ``path`` (or a file a USD stage refers to) lies outside ``confine``.
        LimitError: the scene holds more than ``LIMITS.max_splats`` splats.
    """
    path = _path_argument(path, "scene file")
    ext = _extension(path)
    check_confined(path, confine, what="scene file")
    if ext == ".ply":
        splats = read_ply(path)
    elif ext == ".splat":
        splats = read_splat(path)
    elif ext == ".spz":
        splats = read_spz(path)
    elif ext == ".json":  # PlayCanvas SOG v2, unbundled: its meta.json beside the WebP images
        splats = _clean_splats(path, **read_sog_arrays(path, confine=confine), extra={})
    else:
        if os.path.isdir(path):  # the USD reader opens stages by name: say what is wrong before it tries
            raise SceneFormatError("is a folder, not a scene file", path=path)
        if not os.path.exists(path):
            raise SceneFormatError("cannot open: No such file or directory", path=path)
        splats = format_for(path, needs="read_scene")(path, confine=confine)
    if len(splats) == 0:
        raise SceneFormatError("the scene holds no splats (an empty scene, or every splat was dropped)", path=path)
    return splats


def save_scene(splats: GaussianSplats, path: str | os.PathLike, *, up: str | None = None) -> None:
    """Write splats to a scene file, choosing the writer from the extension (case-insensitive), atomically.

    ``.ply`` → :func:`write_ply` (binary, with zero normals; lossless), ``.splat`` → :func:`write_splat` (lossy:
    degree-0 colour, 8-bit colour/opacity/rotation; values it cannot hold are an error before writing),
    ``.spz`` → :func:`write_spz` (lossy, SPZ version 4),
    ``.usd``/``.usda``/``.usdc``/``.usdz`` → the writer :mod:`warpcage.formats` finds
    (:func:`warpcage.usd_io.write_usd_splats`).

    Args:
        splats: The splats to write.
        path: Destination file.
        up: The scene's up axis (``x`` ``y`` ``z`` ``-x`` ``-y`` ``-z``), recorded by USD stages (``upAxis``, and a
            turn on the root prim when it is not +y or +z); None means +y. PLY and ``.splat`` files have no
            place for it: giving one for them is an error.

    Raises:
        SceneFormatError: an unknown extension (the message lists the supported ones), values the target
            format cannot hold, or ``up`` for a format without an up axis.
        SplatDataError: ``splats`` is not a :class:`GaussianSplats`.
    """
    path = _path_argument(path, "scene file")
    ext = _extension(path)
    if up is not None and ext in (".ply", ".splat", ".spz"):
        raise SceneFormatError(f"{ext} files record no up axis; the up axis applies to USD outputs", path=path)
    if ext == ".ply":
        write_ply(splats, path)
    elif ext == ".splat":
        write_splat(splats, path)
    elif ext == ".spz":
        write_spz(splats, path)
    elif ext == ".json":
        raise SceneFormatError("SOG scenes are read, not written; write .ply, .splat, .spz or USD", path=path)
    elif up is None:
        format_for(path, needs="write_scene")(splats, path)
    else:
        format_for(path, needs="write_scene")(splats, path, up=up)
