"""SuperSplat / PlayCanvas compressed PLY: per-256-splat chunks of min/max ranges and 32-bit packed splats.

Layout (binary PLY; :func:`warpcage.scene_io.read_ply` hands such files here):

* ``element chunk C``: float ``min_x min_y min_z max_x max_y max_z``, ``min_scale_x … max_scale_z`` (log σ),
  optionally ``min_r min_g min_b max_r max_g max_b``; chunk c holds the ranges of splats 256c … 256c + 255,
  so C = ⌈N / 256⌉.
* ``element vertex N``: uint ``packed_position packed_rotation packed_scale packed_color``:

  - position and scale: 11 / 10 / 11 bits (x high, z low), each a fraction t of its chunk range, value
    = lerp(min, max, t) with t = bits / (2^b − 1);
  - rotation: the top 2 bits name the largest quaternion component (in ``rot_0 … rot_3`` order, w first), the
    three others follow in 10 bits each, value = (bits / 1023 − 0.5) · √2; the largest is sqrt(1 − Σ others²);
  - colour: 8 bits each of r, g, b, a (r high); r, g, b are lerped into the chunk's colour range when it has
    one, then f_dc = (c − 0.5) / C0; the opacity logit is −ln(1/a − 1).
* optionally ``element sh N``: uchar ``f_rest_0 … f_rest_{K−1}`` (K = 9, 24 or 45, the INRIA channel-major
  order); byte n gives t = 0 (n = 0), 1 (n = 255) or (n + 0.5) / 256, coefficient = (t − 0.5) · 8.

Anything else that declares a ``chunk`` element is refused with a message naming what the file seems to be.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import SceneFormatError
from .limits import check_limit

__all__ = ["CHUNK_SPLATS", "is_compressed_ply", "read_compressed_ply"]

#: Splats per chunk.
CHUNK_SPLATS = 256
_SH_C0 = 0.28209479177387814
_CHUNK_RANGES = ("min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                 "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z")  # fmt: skip
_CHUNK_COLOURS = ("min_r", "min_g", "min_b", "max_r", "max_g", "max_b")
_PACKED = ("packed_position", "packed_rotation", "packed_scale", "packed_color")
_REST_COUNTS = {9: 1, 24: 2, 45: 3}  # f_rest_* bytes → SH degree
#: Bytes 0 and 255 of the opacity (exactly 0 and 1, infinite logits) decode as these fractions from the ends.
_ALPHA_EDGE = 0.5 / 255.0
_HINT = "re-export it from SuperSplat, or decompress it to a plain 3DGS PLY with PlayCanvas splat-transform"


def is_compressed_ply(header) -> bool:
    """True when a parsed PLY header (of :mod:`warpcage.scene_io`) declares a ``chunk`` element."""
    return any(element.name == "chunk" for element in header.elements)


def _fail(message: str, path: str) -> SceneFormatError:
    return SceneFormatError(f"looks like a SuperSplat compressed PLY, but {message}; {_HINT}", path=path)


def _check_layout(header, path: str) -> tuple[int, int, bool, int]:
    """(splats N, chunks C, chunk colour ranges present, f_rest bytes per splat K or 0) of a valid layout."""
    if header.format == "ascii":
        raise _fail("it is ASCII (compressed PLY is binary)", path)
    names = [element.name for element in header.elements]
    if names not in (["chunk", "vertex"], ["chunk", "vertex", "sh"]):
        raise _fail(f"its elements are {names} (expected chunk, vertex and optionally sh)", path)
    chunk, vertex = header.elements[0], header.elements[1]
    chunk_props = [(p.name, p.type_name, p.count_type) for p in chunk.properties]
    ranges = [(name, "float", None) for name in _CHUNK_RANGES]
    colours = [(name, "float", None) for name in _CHUNK_COLOURS]
    normalise = [(n, "float" if t in ("float", "float32") else t, c) for n, t, c in chunk_props]
    if normalise not in (ranges, ranges + colours):
        raise _fail(
            f"its chunk properties are {[p[0] for p in chunk_props]} (expected the 12 or 18 float ranges)", path
        )
    vertex_props = [(p.name, "uint" if p.type_name in ("uint", "uint32") else p.type_name, p.count_type)
                    for p in vertex.properties]  # fmt: skip
    if vertex_props != [(name, "uint", None) for name in _PACKED]:
        raise _fail(f"its vertex properties are {[p.name for p in vertex.properties]} (expected {list(_PACKED)})", path)
    n = vertex.count
    check_limit(n, "max_splats", "splats (compressed PLY vertex count)", path=path)
    if chunk.count != -(-n // CHUNK_SPLATS):
        raise _fail(f"it has {chunk.count} chunks for {n} splats (expected {-(-n // CHUNK_SPLATS)})", path)
    rest = 0
    if len(header.elements) == 3:
        sh = header.elements[2]
        rest = len(sh.properties)
        expected = [(f"f_rest_{k}", "uchar", None) for k in range(rest)]
        sh_props = [(p.name, "uchar" if p.type_name in ("uchar", "uint8") else p.type_name, p.count_type)
                    for p in sh.properties]  # fmt: skip
        if rest not in _REST_COUNTS or sh_props != expected:
            raise _fail(f"its sh element has properties {[p.name for p in sh.properties][:6]}… ({rest})", path)
        if sh.count != n:
            raise _fail(f"its sh element has {sh.count} rows for {n} splats", path)
    return n, chunk.count, len(chunk_props) == len(_CHUNK_RANGES) + len(_CHUNK_COLOURS), rest


def _unorm(bits: np.ndarray, shift: int, width: int) -> np.ndarray:
    return ((bits >> np.uint32(shift)) & np.uint32((1 << width) - 1)).astype(np.float64) / float((1 << width) - 1)


def _unpack_111011(bits: np.ndarray) -> np.ndarray:
    return np.stack([_unorm(bits, 21, 11), _unorm(bits, 11, 10), _unorm(bits, 0, 11)], axis=1)


def read_compressed_ply(handle, header, path: str) -> dict[str, np.ndarray]:
    """Decode a compressed PLY whose header :func:`is_compressed_ply` accepted.

    Returns the raw 3DGS arrays (``means``, ``quats`` wxyz, ``log_scales``, ``opacity_logits``, ``sh``), float64,
    for :mod:`warpcage.scene_io`'s reading rules (non-finite values, quaternion normalisation).

    Raises:
        SceneFormatError: another layout (naming what differs), truncated data or trailing records.
        LimitError: more splats than ``LIMITS.max_splats``.
    """
    n, chunks, has_colour, rest = _check_layout(header, path)
    endian = "<" if header.format == "binary_little_endian" else ">"
    chunk_dtype = np.dtype([(p.name, endian + "f4") for p in header.elements[0].properties])
    vertex_dtype = np.dtype([(name, endian + "u4") for name in _PACKED])
    sizes = [chunk_dtype.itemsize * chunks, vertex_dtype.itemsize * n, rest * n]
    expected = header.size + sum(sizes)
    file_size = os.fstat(handle.fileno()).st_size
    if file_size < expected:
        raise SceneFormatError(
            f"truncated: the compressed PLY header describes {expected} bytes, the file has {file_size}", path=path
        )
    if file_size - expected >= vertex_dtype.itemsize:
        raise SceneFormatError(
            f"{file_size - expected} bytes follow the data the header describes: the element counts are wrong",
            path=path,
        )
    handle.seek(header.size)
    chunk = np.frombuffer(handle.read(sizes[0]), dtype=chunk_dtype, count=chunks)
    packed = np.frombuffer(handle.read(sizes[1]), dtype=vertex_dtype, count=n)
    sh_bytes = np.frombuffer(handle.read(sizes[2]), dtype=np.uint8, count=rest * n).reshape(n, rest)

    of_splat = np.arange(n) // CHUNK_SPLATS

    def ranged(prefix_lo: str, prefix_hi: str, axes: tuple[str, str, str], t: np.ndarray) -> np.ndarray:
        lo = np.stack([chunk[f"{prefix_lo}{a}"] for a in axes], axis=1).astype(np.float64)[of_splat]
        hi = np.stack([chunk[f"{prefix_hi}{a}"] for a in axes], axis=1).astype(np.float64)[of_splat]
        return lo * (1.0 - t) + hi * t

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        means = ranged("min_", "max_", ("x", "y", "z"), _unpack_111011(packed["packed_position"]))
        log_scales = ranged("min_scale_", "max_scale_", ("x", "y", "z"), _unpack_111011(packed["packed_scale"]))

        rotation = packed["packed_rotation"]
        others = np.stack([_unorm(rotation, s, 10) for s in (20, 10, 0)], axis=1)
        others = (others - 0.5) * np.sqrt(2.0)
        largest = np.sqrt(np.maximum(0.0, 1.0 - np.sum(others * others, axis=1)))
        which = (rotation >> np.uint32(30)).astype(np.int64)
        quats = np.empty((n, 4))
        for slot in range(4):
            rows = which == slot
            columns = [c for c in range(4) if c != slot]
            quats[np.ix_(rows, columns)] = others[rows]
            quats[rows, slot] = largest[rows]

        colour = packed["packed_color"]
        rgb = np.stack([_unorm(colour, s, 8) for s in (24, 16, 8)], axis=1)
        if has_colour:
            rgb = ranged("min_", "max_", ("r", "g", "b"), rgb)
        alpha = np.clip(_unorm(colour, 0, 8), _ALPHA_EDGE, 1.0 - _ALPHA_EDGE)  # bytes 0 and 255: finite logits
        opacity_logits = -np.log(1.0 / alpha - 1.0)

        degree = _REST_COUNTS.get(rest, 0)
        k = (degree + 1) ** 2
        sh = np.empty((n, k, 3))
        sh[:, 0] = (rgb - 0.5) / _SH_C0
        if rest:
            t = np.where(sh_bytes == 0, 0.0, np.where(sh_bytes == 255, 1.0, (sh_bytes + 0.5) / 256.0))
            sh[:, 1:] = ((t - 0.5) * 8.0).reshape(n, 3, k - 1).transpose(0, 2, 1)
    # float64; the reading rules take them to float32 (values beyond it become ±inf and are dropped)
    return {"means": means, "quats": quats, "log_scales": log_scales, "opacity_logits": opacity_logits, "sh": sh}
