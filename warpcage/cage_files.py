"""Cage mesh files: warpcage's own strict readers of OBJ, OFF, PLY and STL (USD goes through ``warpcage.usd_io``).

:func:`read_cage_mesh` is what :meth:`warpcage.cage.Cage.load` calls. Each reader takes an open binary handle
and the path (for messages) and returns (vertices (V, 3) float64, faces (F, 3) int64, a note for the build
log). Numbers are parsed from bytes with ASCII-only patterns; vertex and face counts are checked against
:data:`warpcage.limits.LIMITS` before anything is allocated; every error is a one-line
:class:`~warpcage.errors.CageError` naming the file.
"""

from __future__ import annotations

import array
import math
import os
import re
import struct

import numpy as np

from .errors import CageError
from .limits import LIMITS, check_limit
from .scene_io import _show

__all__ = ["CAGE_MESH_READERS", "read_cage_mesh"]


_MAX_LINE_BYTES = 1 << 20
_FLOAT = re.compile(rb"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)\Z", re.IGNORECASE)
_INT = re.compile(rb"[+-]?[0-9]{1,18}\Z")
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def _lines(handle, path: str):
    """(line number, words) of each non-blank line, reading at most ``_MAX_LINE_BYTES`` a line."""
    number = 0
    while line := handle.readline(_MAX_LINE_BYTES + 1):
        number += 1
        if len(line) > _MAX_LINE_BYTES:
            raise CageError(f"line {number} is longer than {_MAX_LINE_BYTES} bytes", path=path)
        if words := line.split():
            yield number, words


def _coordinate(word: bytes, where: str, path: str) -> float:
    if len(word) > 64 or not _FLOAT.match(word):
        raise CageError(f"{where}: {_show(word, 30)} is not a number", path=path)
    value = float(word)
    if not math.isfinite(value):
        raise CageError(f"{where}: coordinate {_show(word, 30)} is not finite", path=path)
    return value


def _integer(word: bytes, where: str, path: str) -> int:
    if not _INT.match(word):
        raise CageError(f"{where}: {_show(word, 30)} is not an integer", path=path)
    return int(word)


def _add_polygon(faces: array.array, corners: list[int], where: str, path: str) -> None:
    """Append the fan triangulation of a polygon, checking its size and the face limit."""
    if len(corners) < 3:
        raise CageError(f"{where}: a face needs at least 3 vertices, got {len(corners)}", path=path)
    if len(faces) // 3 + len(corners) - 2 > LIMITS.max_cage_faces:
        check_limit(
            len(faces) // 3 + len(corners) - 2, "max_cage_faces", "cage faces (after splitting polygons)", path=path
        )
    first = corners[0]
    for k in range(1, len(corners) - 1):
        faces.extend((first, corners[k], corners[k + 1]))


def _finish(coords: array.array, faces: array.array, polygons: int) -> tuple[np.ndarray, np.ndarray, str]:
    note = f", {polygons} polygon(s) split into triangles" if polygons else ""
    return (
        np.frombuffer(coords, dtype=np.float64).reshape(-1, 3).copy(),
        np.frombuffer(faces, dtype=np.int64).reshape(-1, 3).copy(),
        note,
    )


def _read_obj(handle, path: str) -> tuple[np.ndarray, np.ndarray, str]:
    coords, faces, polygons = array.array("d"), array.array("q"), 0
    max_vertices = LIMITS.max_cage_vertices
    for number, words in _lines(handle, path):
        if words[0] == b"v":
            if len(words) < 4:
                raise CageError(f"line {number}: a vertex needs 3 coordinates", path=path)
            if len(coords) // 3 >= max_vertices:
                check_limit(len(coords) // 3 + 1, "max_cage_vertices", "cage vertices", path=path)
            coords.extend(_coordinate(w, f"line {number}", path) for w in words[1:4])
        elif words[0] == b"f":
            count, corners = len(coords) // 3, []
            for word in words[1:]:
                index = _integer(word.split(b"/")[0], f"line {number}: face corner", path)
                resolved = index - 1 if index > 0 else count + index
                if index == 0 or not 0 <= resolved < count:
                    raise CageError(
                        f"line {number}: face corner {index} names no vertex ({count} defined so far; "
                        "OBJ indices start at 1, negative ones count back)",
                        path=path,
                    )
                corners.append(resolved)
            polygons += len(corners) > 3
            _add_polygon(faces, corners, f"line {number}", path)
    return _finish(coords, faces, polygons)


def _read_off(handle, path: str) -> tuple[np.ndarray, np.ndarray, str]:
    size = os.fstat(handle.fileno()).st_size
    lines = _lines(handle, path)
    strip = ((n, line[: next((i for i, w in enumerate(line) if w.startswith(b"#")), len(line))]) for n, line in lines)
    lines = ((n, words) for n, words in strip if words)
    number, words = next(lines, (0, [b""]))
    if words[0] != b"OFF":
        raise CageError("not a plain OFF file (the first word must be OFF)", path=path)
    counts = words[1:] or next(lines, (0, []))[1]
    if len(counts) < 2:
        raise CageError("OFF header lacks the vertex and face counts", path=path)
    nv, nf = (_integer(w, "OFF header", path) for w in counts[:2])
    if nv < 0 or nf < 0:
        raise CageError(f"OFF header announces {nv} vertices and {nf} faces", path=path)
    check_limit(nv, "max_cage_vertices", "cage vertices (OFF header)", path=path)
    check_limit(nf, "max_cage_faces", "cage faces (OFF header)", path=path)
    if 6 * nv + 8 * nf - 1 > size:  # "0 0 0\n" and "3 0 0 0\n" are the shortest lines
        raise CageError(
            f"OFF file is truncated: {nv} vertices and {nf} faces announced need at least "
            f"{6 * nv + 8 * nf - 1} bytes, the file has {size}",
            path=path,
        )
    coords, faces, polygons = array.array("d"), array.array("q"), 0
    for i in range(nv + nf):
        number, words = next(lines, (0, None))
        if words is None:
            raise CageError(
                f"OFF file is truncated: {nv} vertices and {nf} faces announced, {i} lines follow", path=path
            )
        where = f"line {number}"
        if i < nv:
            if len(words) < 3:
                raise CageError(f"{where}: a vertex needs 3 coordinates", path=path)
            coords.extend(_coordinate(w, where, path) for w in words[:3])
            continue
        count = _integer(words[0], f"{where}: corner count", path)
        if count < 3 or len(words) < 1 + count:
            raise CageError(f"{where}: OFF face {i - nv} has {count} corners and {len(words) - 1} values", path=path)
        corners = [_integer(w, f"{where}: face corner", path) for w in words[1 : 1 + count]]  # then a colour
        bad = [c for c in corners if not 0 <= c < nv]
        if bad:
            raise CageError(f"{where}: OFF face {i - nv} names vertex {bad[0]}, outside [0, {nv})", path=path)
        polygons += count > 3
        _add_polygon(faces, corners, where, path)
    return _finish(coords, faces, polygons)


def _read_ply_mesh(handle, path: str) -> tuple[np.ndarray, np.ndarray, str]:
    """A PLY mesh: ``vertex`` (scalar x, y, z of any numeric type) and ``face`` (an integer list
    ``vertex_indices`` or ``vertex_index``) elements, binary or ASCII; other elements and properties are skipped."""
    from .errors import SceneFormatError
    from .scene_io import _PLY_FORMATS, _PLY_TYPES, _read_ply_header  # the PLY header parser of scene files

    try:
        header = _read_ply_header(handle, path)
    except SceneFormatError as exc:
        raise CageError(exc.reason, path=path) from None
    elements = {e.name: e for e in header.elements}
    vertex, face = elements.get("vertex"), elements.get("face")
    index = face and next((p for p in face.properties if p.name in ("vertex_indices", "vertex_index")), None)
    axes = {p.name: i for i, p in enumerate(vertex.properties) if p.name in ("x", "y", "z")} if vertex else {}
    if (
        not index
        or vertex is None
        or face is None
        or index.count_type is None
        or len(axes) != 3
        or _PLY_TYPES[index.type_name][0] not in "iu"
        or any(p.count_type is not None for p in vertex.properties)
    ):
        raise CageError(
            "a PLY cage needs a 'vertex' element of scalars x, y, z and a 'face' element with an "
            "integer list 'vertex_indices'",
            path=path,
        )
    check_limit(vertex.count, "max_cage_vertices", "cage vertices (PLY vertex count)", path=path)
    check_limit(face.count, "max_cage_faces", "cage faces (PLY face count)", path=path)
    body = handle.read()
    binary = header.format != "ascii"
    least = sum(
        e.count
        * (sum(np.dtype(_PLY_TYPES[p.count_type or p.type_name]).itemsize for p in e.properties) if binary else 2)
        for e in header.elements
    ) - (not binary)
    if least > len(body):
        raise CageError(
            f"PLY file is truncated: its header needs at least {least} bytes of data, the file has {len(body)}",
            path=path,
        )
    faces, polygons = array.array("q"), [0]
    xyz = (_ply_binary_mesh if binary else _ply_ascii_mesh)(
        body,
        header,
        _PLY_FORMATS[header.format] or "",
        _PLY_TYPES,
        [axes[a] for a in "xyz"],
        index,
        faces,
        polygons,
        path,
    )
    if not np.isfinite(xyz).all():
        raise CageError(
            f"{int((~np.isfinite(xyz)).any(axis=1).sum())} PLY vertices have non-finite coordinates", path=path
        )
    return _finish(array.array("d", xyz.tobytes()), faces, polygons[0])


def _add_ply_polygon(corners, faces: array.array, polygons: list[int], number: int, path: str) -> None:
    polygons[0] += len(corners) > 3
    _add_polygon(faces, [int(c) for c in corners], f"face {number}", path)


def _ply_binary_mesh(
    body: bytes,
    header,
    endian: str,
    types: dict,
    axes: list[int],
    index,
    faces: array.array,
    polygons: list[int],
    path: str,
) -> np.ndarray:
    """Walk the binary elements; return the vertices (V, 3) float64 and append the face triangles."""
    offset, xyz = 0, None
    for element in header.elements:
        if all(p.count_type is None for p in element.properties):
            dtype = np.dtype([(f"p{i}", endian + types[p.type_name]) for i, p in enumerate(element.properties)])
            if offset + dtype.itemsize * element.count > len(body):
                raise CageError(f"PLY file is truncated in element {element.name!r}", path=path)
            if element.name == "vertex":
                records = np.frombuffer(body, dtype, element.count, offset)
                xyz = np.stack([records[f"p{i}"].astype(np.float64) for i in axes], axis=1)
            offset += dtype.itemsize * element.count
            continue
        if element.name == "face" and element.properties == [index] and element.count:
            step = _uniform_ply_faces(body, offset, element.count, endian, types, index, faces, path)
            if step:
                polygons[0] += element.count * (step > 3)
                offset += element.count * (
                    np.dtype(types[index.count_type]).itemsize + step * np.dtype(types[index.type_name]).itemsize
                )
                continue
        codes = [
            (p, endian + _STRUCT_CODES[types[p.count_type or p.type_name]], np.dtype(types[p.type_name]))
            for p in element.properties
        ]
        for number in range(element.count):
            for p, code, item in codes:
                if offset + struct.calcsize(code) > len(body):
                    raise CageError(f"PLY file is truncated in element {element.name!r}", path=path)
                count = struct.unpack_from(code, body, offset)[0]
                offset += struct.calcsize(code)
                if p.count_type is None:
                    continue
                if count < 0 or offset + count * item.itemsize > len(body):
                    raise CageError(f"PLY file is truncated in element {element.name!r} (a list of {count})", path=path)
                if p is index and element.name == "face":
                    corners = np.frombuffer(body, item.newbyteorder(endian[:1] or "="), count, offset)
                    _add_ply_polygon(corners, faces, polygons, number, path)
                offset += count * item.itemsize
    if body[offset:].strip(b" \t\r\n"):
        raise CageError(f"{len(body) - offset} bytes follow the data the PLY header describes", path=path)
    if xyz is None:  # the caller checked for a 'vertex' element of scalars
        raise CageError("a PLY cage needs a 'vertex' element", path=path)
    return xyz


def _uniform_ply_faces(
    body: bytes, offset: int, count: int, endian: str, types: dict, index, faces: array.array, path: str
) -> int:
    """Fast path of a face element holding only the index list, every face with the same corner count c >= 3:
    append the fans and return c; return 0 (nothing appended) when the faces differ."""
    count_type = np.dtype(endian + types[index.count_type])
    item = np.dtype(endian + types[index.type_name])
    corners = int(np.frombuffer(body, count_type, 1, offset)[0])
    if corners < 3 or offset + count * (count_type.itemsize + corners * item.itemsize) > len(body):
        return 0
    records = np.frombuffer(body, np.dtype([("n", count_type), ("i", item, (corners,))]), count, offset)
    if not np.all(records["n"] == corners):
        return 0
    check_limit(count * (corners - 2), "max_cage_faces", "cage faces (after splitting polygons)", path=path)
    rows = records["i"].astype(np.int64)
    fans = np.stack([np.repeat(rows[:, :1], corners - 2, axis=1), rows[:, 1:-1], rows[:, 2:]], axis=2)
    faces.frombytes(fans.reshape(-1).tobytes())
    return corners


def _ply_ascii_mesh(
    body: bytes,
    header,
    endian: str,
    types: dict,
    axes: list[int],
    index,
    faces: array.array,
    polygons: list[int],
    path: str,
) -> np.ndarray:
    """Read the ASCII elements (one instance a line); return the vertices (V, 3) and append the face triangles."""
    lines = (words for words in map(bytes.split, body.splitlines()) if words)
    xyz = None
    for element in header.elements:
        values = array.array("d")
        for number in range(element.count):
            words, at = next(lines, None), 0
            if words is None:
                raise CageError(f"PLY file is truncated in element {element.name!r} (row {number})", path=path)
            where = f"element {element.name!r} row {number}"
            for p in element.properties:
                if at >= len(words):
                    raise CageError(f"{where}: too few values", path=path)
                if p.count_type is None:
                    if element.name == "vertex" and p.name in ("x", "y", "z"):
                        values.append(_coordinate(words[at], where, path))
                    at += 1
                    continue
                count = _integer(words[at], where, path)
                if count < 0 or at + 1 + count > len(words):
                    raise CageError(f"{where}: a list of {count} values does not fit the line", path=path)
                if p is index and element.name == "face":
                    corners = [_integer(w, where, path) for w in words[at + 1 : at + 1 + count]]
                    _add_ply_polygon(corners, faces, polygons, number, path)
                at += 1 + count
        if element.name == "vertex":  # values are in file order: put the columns in x, y, z order
            xyz = np.frombuffer(values, dtype=np.float64).reshape(element.count, 3)[:, np.argsort(np.argsort(axes))]
    if next(lines, None) is not None:
        raise CageError("lines follow the data the PLY header describes", path=path)
    if xyz is None:  # the caller checked for a 'vertex' element of scalars
        raise CageError("a PLY cage needs a 'vertex' element", path=path)
    return xyz


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])


def _read_stl(handle, path: str) -> tuple[np.ndarray, np.ndarray, str]:
    size = os.fstat(handle.fileno()).st_size
    head = handle.read(84)
    count = int.from_bytes(head[80:84], "little") if len(head) == 84 else -1
    if count >= 0 and size == 84 + 50 * count:
        check_limit(count, "max_cage_faces", "cage faces (binary STL triangle count)", path=path)
        corners = np.frombuffer(handle.read(50 * count), dtype=_STL_RECORD)["corners"].reshape(-1, 3)
        corners = corners.astype(np.float64)
        if not np.isfinite(corners).all():
            raise CageError(
                f"binary STL has {int((~np.isfinite(corners)).any(axis=1).sum())} non-finite corners", path=path
            )
    elif head.lstrip().startswith(b"solid") and b"\0" not in head:
        handle.seek(0)
        corners = _ascii_stl_corners(handle, path)
    elif count >= 0:
        raise CageError(
            f"binary STL header says {count} triangles (84 + 50 x {count} = {84 + 50 * count} bytes), "
            f"the file has {size} bytes",
            path=path,
        )
    else:
        raise CageError(f"too short for an STL file ({size} bytes; a binary STL has an 84-byte header)", path=path)
    if len(corners) == 0:
        return corners.reshape(0, 3), np.zeros((0, 3), dtype=np.int64), ""
    _, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique rows in order of first appearance
    check_limit(order.size, "max_cage_vertices", "cage vertices (distinct STL corners)", path=path)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    faces = rank[inverse.reshape(-1)].reshape(-1, 3).astype(np.int64)
    return corners[first[order]], faces, f", STL corners merged {len(corners)} -> {order.size}"


def _ascii_stl_corners(handle, path: str) -> np.ndarray:
    coords, loop = array.array("d"), 0
    for number, words in _lines(handle, path):
        if words[0] == b"vertex":
            if len(words) != 4:
                raise CageError(f"line {number}: an STL vertex needs 3 coordinates", path=path)
            coords.extend(_coordinate(w, f"line {number}", path) for w in words[1:])
            loop += 1
        elif words[0] == b"endloop":
            if loop != 3:
                raise CageError(f"line {number}: an STL facet has {loop} vertices, expected 3", path=path)
            if len(coords) // 9 > LIMITS.max_cage_faces:
                check_limit(len(coords) // 9, "max_cage_faces", "cage faces (STL facets)", path=path)
            loop = 0
    if loop:
        raise CageError("ASCII STL ends inside a facet", path=path)
    return np.frombuffer(coords, dtype=np.float64).reshape(-1, 3).copy()


#: Extension → reader, for the mesh formats warpcage parses itself.
CAGE_MESH_READERS = {".obj": _read_obj, ".off": _read_off, ".ply": _read_ply_mesh, ".stl": _read_stl}


def read_cage_mesh(path: str, ext: str) -> tuple[np.ndarray, np.ndarray, str]:
    """Read a cage mesh file of extension ``ext`` (``.obj``, ``.off``, ``.ply``, ``.stl``).

    Returns:
        (vertices (V, 3) float64, faces (F, 3) int64 triangulated counter-clockwise as stored, a note for the log).

    Raises:
        CageError: malformed file; LimitError: counts above the limits; OSError: the file cannot be read.
    """
    with open(path, "rb") as handle:
        return CAGE_MESH_READERS[ext](handle, path)
