"""Niantic SPZ (``.spz``): quantised splats in attribute streams, versions 2 and 3 (one gzip stream) and 4 (zstd).

Layout after decompression, for N points of SH degree d (D = (d + 1)² − 1 coefficients a channel):

* positions: N × 3 signed 24-bit fixed-point integers (little-endian), value = integer / 2^fractional_bits;
* alphas: N bytes, opacity = byte / 255 (stored activated; the logit is taken here);
* colours: N × 3 bytes, f_dc = (byte / 255 − 0.5) / 0.15;
* scales: N × 3 bytes, log σ = byte / 16 − 10;
* rotations: version 3+: N × 4 bytes, a little-endian uint32 of which the top 2 bits name the largest
  component of the (x, y, z, w) quaternion and the others follow from the lowest bits up in reverse index order,
  10 bits each (a sign bit over a 9-bit magnitude, value = ±magnitude / 511 / √2); version 2: N × 3 bytes of
  x, y, z as byte / 127.5 − 1 with w ≥ 0 from the unit norm;
* sh: N × D × 3 bytes (coefficient-major, RGB inner), coefficient = (byte − 128) / 128.

Versions 2 and 3 gzip a 16-byte header (magic ``NGSP``, version, N, d, fractional bits, flags, reserved) and the
streams in that order. Version 4 has a 32-byte header (… , number of streams, byte offset of the table of
contents), optional extensions, the table (per stream: compressed and uncompressed byte counts, uint64) and the
zstd-compressed streams. SPZ stores RUB axes (x right, y up, z back); warpcage's scenes (INRIA PLY) are
x right, y down, z forward, a half turn about x: positions, rotations and SH are turned accordingly.
"""

from __future__ import annotations

import math
import os
import struct
import zlib

import numpy as np

from .errors import SceneFormatError
from .limits import check_limit
from .sh import rotate_sh_numpy

__all__ = ["SPZ_MAGIC", "read_spz_arrays", "spz_bytes"]

#: The 4 bytes every SPZ header starts with ("NGSP" read as a little-endian uint32).
SPZ_MAGIC = b"NGSP"
_COLOUR_SCALE = 0.15
_HALF_TURN_X = np.diag([1.0, -1.0, -1.0])  # RUB ↔ the INRIA frame: (x, y, z) → (x, −y, −z)
_HINT = "write it again with a current SPZ library (versions 2 to 4), or convert it to PLY"


def _fail(message: str, path: str) -> SceneFormatError:
    return SceneFormatError(f"this SPZ file {message}; {_HINT}", path=path)


def _stream_sizes(n: int, degree: int, version: int) -> list[int]:
    """Bytes of the positions, alphas, colours, scales, rotations and SH streams."""
    rest = (degree + 1) ** 2 - 1
    return [9 * n, n, 3 * n, 3 * n, (4 if version >= 3 else 3) * n, 3 * rest * n]


def _check_header(version: int, n: int, degree: int, fractional_bits: int, path: str) -> None:
    if version not in (2, 3, 4):
        raise _fail(f"is version {version} (warpcage reads 2, 3 and 4)", path)
    if degree > 3:
        raise _fail(f"declares SH degree {degree} (at most 3)", path)
    if fractional_bits > 23:
        raise _fail(f"declares {fractional_bits} fractional bits for 24-bit positions", path)
    check_limit(n, "max_splats", "splats (SPZ point count)", path=path)


def _legacy_streams(data: bytes, path: str) -> tuple[int, int, int, int, bytes]:
    """(version, N, degree, fractional bits, the concatenated streams) of a gzip (v2/v3) file, decompressing
    no more than the header says there is."""
    inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)
    try:
        head = inflater.decompress(data, 16)
        while len(head) < 16 and not inflater.eof and inflater.unconsumed_tail:
            head += inflater.decompress(inflater.unconsumed_tail, 16 - len(head))
    except zlib.error as error:
        raise _fail(f"is not a valid gzip stream ({error})", path) from None
    if len(head) < 16 or head[:4] != SPZ_MAGIC:
        raise _fail("has no NGSP header inside its gzip stream", path)
    version, n, degree, fractional_bits, _flags, _reserved = struct.unpack("<IIBBBB", head[4:16])
    _check_header(version, n, degree, fractional_bits, path)
    if version == 4:
        raise _fail("is version 4 inside gzip (version 4 files are not gzipped)", path)
    expected = sum(_stream_sizes(n, degree, version))
    try:
        body = inflater.decompress(inflater.unconsumed_tail, expected + 1)
        while len(body) <= expected and not inflater.eof and inflater.unconsumed_tail:
            body += inflater.decompress(inflater.unconsumed_tail, expected + 1 - len(body))
    except zlib.error as error:
        raise _fail(f"has a corrupt gzip stream ({error})", path) from None
    if len(body) != expected:
        raise _fail(f"holds {len(body)} bytes of streams where its header implies {expected}", path)
    return version, n, degree, fractional_bits, body


def _v4_streams(data: bytes, path: str) -> tuple[int, int, int, int, bytes]:
    """(version, N, degree, fractional bits, the concatenated streams) of a version 4 file (zstd streams)."""
    if len(data) < 32:
        raise _fail("is shorter than its 32-byte header", path)
    version, n, degree, fractional_bits, _flags, count, toc = struct.unpack("<IIBBBBI", data[4:20])
    _check_header(version, n, degree, fractional_bits, path)
    sizes = [s for s in _stream_sizes(n, degree, version) if s]
    if count != len(sizes):
        raise _fail(f"has {count} streams where its header implies {len(sizes)}", path)
    table_end = toc + 16 * count
    if toc < 32 or table_end > len(data):
        raise _fail(f"has its table of contents at byte {toc}, outside the file", path)
    import zstandard  # the only reader that needs it: imported when a version 4 file is read

    table = struct.unpack(f"<{2 * count}Q", data[toc:table_end])
    offset, parts = table_end, []
    for k, expected in enumerate(sizes):
        compressed, uncompressed = table[2 * k], table[2 * k + 1]
        if uncompressed != expected:
            raise _fail(f"stream {k} claims {uncompressed} bytes where {expected} are expected", path)
        if compressed > len(data) - offset:
            raise _fail(f"stream {k} runs past the end of the file", path)
        try:
            part = zstandard.ZstdDecompressor().decompress(data[offset : offset + compressed], max_output_size=expected)
        except zstandard.ZstdError as error:
            raise _fail(f"has a corrupt zstd stream {k} ({error})", path) from None
        if len(part) != expected:
            raise _fail(f"stream {k} decompresses to {len(part)} bytes where {expected} are expected", path)
        parts.append(part)
        offset += compressed
    if offset != len(data):
        raise _fail(f"has {len(data) - offset} bytes after its last stream", path)
    return version, n, degree, fractional_bits, b"".join(parts)


def read_spz_arrays(handle, path: str) -> dict[str, np.ndarray]:
    """Decode an SPZ file, open for reading as ``handle``, into raw 3DGS arrays in warpcage's frame (``means``,
    ``quats`` wxyz, ``log_scales``, ``opacity_logits``, ``sh``; float32), for :mod:`warpcage.scene_io`'s
    reading rules. ``path`` names the file in errors.

    Raises:
        SceneFormatError: not an SPZ file, a version other than 2–4, inconsistent sizes, corrupt streams.
        LimitError: a file larger than ``LIMITS.max_text_bytes`` (it is read whole) or more points than
            ``LIMITS.max_splats``.
    """
    check_limit(os.fstat(handle.fileno()).st_size, "max_text_bytes", "bytes of an SPZ file", path=path)
    data = handle.read()
    if data[:4] == SPZ_MAGIC:
        version, n, degree, fractional_bits, body = _v4_streams(data, path)
    elif data[:2] == b"\x1f\x8b":
        version, n, degree, fractional_bits, body = _legacy_streams(data, path)
    else:
        raise SceneFormatError("not an SPZ file: it starts with neither NGSP (version 4) nor gzip", path=path)

    sizes = _stream_sizes(n, degree, version)
    chunks, start = [], 0
    for length in sizes:
        chunks.append(np.frombuffer(body, dtype=np.uint8, count=length, offset=start))
        start += length
    positions, alphas, colours, scales, rotations, sh_bytes = chunks

    triples = positions.reshape(n, 3, 3).astype(np.int32)
    fixed = triples[:, :, 0] | (triples[:, :, 1] << 8) | (triples[:, :, 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    means = fixed.astype(np.float64) / float(1 << fractional_bits)

    if version >= 3:
        quads = rotations.reshape(n, 4).astype(np.uint32)
        word = quads[:, 0] | (quads[:, 1] << 8) | (quads[:, 2] << 16) | (quads[:, 3] << 24)
        largest = (word >> 30).astype(np.int64)
        xyzw = np.zeros((n, 4))
        squares = np.zeros(n)
        for i in range(3, -1, -1):  # the lowest bits hold the highest index other than the largest
            other = largest != i
            magnitude = (word & 0x1FF).astype(np.float64) / 511.0 * math.sqrt(0.5)
            value = np.where((word >> 9) & 1, -magnitude, magnitude)
            xyzw[other, i] = value[other]
            squares += np.where(other, value * value, 0.0)
            word = np.where(other, word >> 10, word).astype(np.uint32)
        xyzw[np.arange(n), largest] = np.sqrt(np.maximum(0.0, 1.0 - squares))
    else:
        xyz = rotations.reshape(n, 3).astype(np.float64) / 127.5 - 1.0
        xyzw = np.concatenate([xyz, np.sqrt(np.maximum(0.0, 1.0 - np.sum(xyz * xyz, axis=1)))[:, None]], axis=1)

    with np.errstate(divide="ignore"):
        alpha = np.clip(alphas.astype(np.float64) / 255.0, 0.5 / 255.0, 1.0 - 0.5 / 255.0)
        opacity_logits = np.log(alpha / (1.0 - alpha))
    rest = (degree + 1) ** 2 - 1
    sh = np.empty((n, rest + 1, 3))
    sh[:, 0] = (colours.reshape(n, 3).astype(np.float64) / 255.0 - 0.5) / _COLOUR_SCALE
    sh[:, 1:] = (sh_bytes.reshape(n, rest, 3).astype(np.float64) - 128.0) / 128.0

    # RUB → the INRIA frame: a half turn about x for positions, rotations (q' = f q f⁻¹) and the SH bands
    means = means @ _HALF_TURN_X.T
    quats = np.stack([xyzw[:, 3], xyzw[:, 0], -xyzw[:, 1], -xyzw[:, 2]], axis=1)
    sh = rotate_sh_numpy(sh, _HALF_TURN_X) if degree > 0 else sh
    return {
        "means": means.astype(np.float32),
        "quats": quats.astype(np.float32),
        "log_scales": (scales.reshape(n, 3).astype(np.float64) / 16.0 - 10.0).astype(np.float32),
        "opacity_logits": opacity_logits.astype(np.float32),
        "sh": np.asarray(sh, dtype=np.float32),
    }


def spz_bytes(
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    opacities: np.ndarray,
    sh: np.ndarray,
    *,
    fractional_bits: int = 12,
) -> bytes:
    """The SPZ version 4 encoding (zstd streams) of splats in warpcage's frame: positions to 1/2^fractional_bits,
    log σ to 1/16 in [−10, 5.94], opacities and colours to bytes, quaternions in 4 bytes, SH to 1/128 in [−1, 1).

    Args:
        means: Centres (N, 3), world units, within ±2^(23 − fractional_bits).
        quats: Rotations (N, 4) wxyz (normalised here).
        log_scales: Log σ (N, 3).
        opacities: Activated opacities (N,) in [0, 1].
        sh: Raw SH (N, K, 3), K = (d + 1)², d <= 3.

    Raises:
        SceneFormatError: positions beyond the fixed-point range, or a degree above 3.
    """
    import zstandard

    n, k = len(means), sh.shape[1]
    degree = int(round(math.sqrt(k))) - 1
    if degree > 3 or (degree + 1) ** 2 != k:
        raise SceneFormatError(f"SPZ holds SH degrees 0 to 3, not {k} coefficients a channel")
    p = np.asarray(means, dtype=np.float64) @ _HALF_TURN_X.T  # the INRIA frame → RUB
    fixed = np.round(p * float(1 << fractional_bits))
    if n and np.abs(fixed).max() >= 1 << 23:
        raise SceneFormatError(
            f"positions reach {np.abs(p).max():.4g}, beyond SPZ's ±{2.0 ** (23 - fractional_bits):g} at "
            f"{fractional_bits} fractional bits"
        )
    fixed_bits = fixed.astype(np.int64) & 0xFFFFFF
    positions = np.stack([(fixed_bits >> shift) & 0xFF for shift in (0, 8, 16)], axis=-1).astype(np.uint8)
    q = np.asarray(quats, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    xyzw = np.stack([q[:, 1], -q[:, 2], -q[:, 3], q[:, 0]], axis=1)  # f q f⁻¹ for the half turn, then xyzw
    largest = np.argmax(np.abs(xyzw), axis=1)
    xyzw *= np.where(xyzw[np.arange(n), largest] < 0, -1.0, 1.0)[:, None]  # −q is the same rotation
    word = largest.astype(np.uint64)
    for i in range(4):  # ascending index: the last one lands in the lowest bits
        field = (xyzw[:, i] < 0).astype(np.uint64) << np.uint64(9)
        field |= np.round(np.abs(xyzw[:, i]) / math.sqrt(0.5) * 511.0).astype(np.uint64)
        word = np.where(largest != i, (word << np.uint64(10)) | field, word)
    rotations = np.stack([(word >> np.uint64(8 * b)) & np.uint64(0xFF) for b in range(4)], axis=1).astype(np.uint8)

    def to_bytes(values: np.ndarray) -> np.ndarray:
        return np.clip(np.round(values), 0, 255).astype(np.uint8)

    coefficients = rotate_sh_numpy(sh, _HALF_TURN_X) if degree else np.asarray(sh, dtype=np.float64)
    streams = [
        positions.tobytes(),
        to_bytes(np.asarray(opacities, dtype=np.float64) * 255.0).tobytes(),
        to_bytes(coefficients[:, 0] * (_COLOUR_SCALE * 255.0) + 127.5).tobytes(),
        to_bytes((np.asarray(log_scales, dtype=np.float64) + 10.0) * 16.0).tobytes(),
        rotations.tobytes(),
        to_bytes(coefficients[:, 1:] * 128.0 + 128.0).tobytes(),
    ]
    streams = [s for s in streams if s]
    compressor = zstandard.ZstdCompressor(level=12)
    packed = [compressor.compress(s) for s in streams]
    header = SPZ_MAGIC + struct.pack("<IIBBBBI", 4, n, degree, fractional_bits, 0, len(packed), 32) + bytes(12)
    table = b"".join(struct.pack("<QQ", len(c), len(s)) for c, s in zip(packed, streams))
    return header + table + b"".join(packed)
