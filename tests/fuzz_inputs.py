"""Seed files and hypothesis strategies for the reader fuzz suite (``tests/test_fuzz.py``).

Every strategy starts from a VALID file of its format (written by warpcage's own writers, or by hand where there
is no writer) and mutates it the way broken or hostile files differ from good ones: truncation, flipped and
inserted bytes, header counts replaced by huge / negative / non-ASCII digits, changed types, deep nesting,
overflowing or non-finite numbers, duplicated names, odd text encodings, and (for formats that name other files)
paths that leave the input's folder. Raw random bytes complete each format's mix.

Seeds are small (a few splats, a cube cage, 16×12 sketches) so one example reads in milliseconds. They are built
once per process and cached; ``test_fuzz.test_seeds_are_valid`` checks that each still reads, so a reader change
that rejects a seed is noticed instead of silently turning the suite into an error-path-only test.
"""

from __future__ import annotations

import functools
import io
import json
import math
import os
import re
import struct
import sys
import tempfile

import numpy as np
from hypothesis import strategies as st

#: Camera / sketch size every sketch seed is drawn for, pixels.
SKETCH_W, SKETCH_H = 16, 12

# ============================================================================================ hostile values
#: Replacements for a number token in a text format: overflow, non-finite, signs, non-ASCII digits
#: (``str.isdigit`` accepts them, ``int`` does not always), separators and malformed literals.
HOSTILE_NUMBERS = (
    "-1", "0", "-0", "1", "2", "1e999", "-1e999", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308",
    "-1e308", "1e-320", "3.5", "99999999999999999999999", "4294967295", "4294967296", "2147483648",
    "9223372036854775808", "18446744073709551616", "100000000", "٣", "²", "１２", "১২৩", "1_000", "0x10",
    "+5", "1.", ".5", "1e", "--1", "", "1e+", "0777", "1" * 400,
)  # fmt: skip

#: JSON values that are wrong in type or size for any field.
HOSTILE_JSON_VALUES = (
    None, True, False, 0, -1, 1, 2.5, 10**30, -(10**30), 2**63, 1e308, -1e308, float("nan"), float("inf"),
    float("-inf"), "", "x", "\u00e9\u0000\ud7ff", "12", [], {}, [1, 2], [[1, 2]], {"a": 1}, [None], "1e999",
    10**400, -(10**400), "x" * 5000, list(range(3000)), "\x1b[31m\n\r",
)  # fmt: skip

#: Path entries that are not usable file names (embedded NUL, too long, folders, empty).
HOSTILE_PATHS = (
    "",
    ".",
    "..",
    "/",
    "\x00",
    "a\x00b",
    "x" * 5000,
    "d/" * 300 + "f",
    "nonexistent.json",
    "\udcff.json",
    "C:\\x.json",
    "~/x.json",
    "file:///etc/hostname",
)

#: Ways a path written inside a file can leave the input folder (see :func:`escape_entry`).
ESCAPES = ("absolute", "dotdot", "dotdot_via_sub", "symlink_file", "symlink_dir", "double_slash")

_NUMBER_RE = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


class Blob(bytes):
    """File contents whose repr stays readable in hypothesis' falsifying examples (long files are elided in
    the middle; set ``WARPCAGE_FUZZ_SAVE=DIR`` to keep every failing input whole)."""

    def __repr__(self) -> str:
        data = bytes(self)
        if len(data) <= 1200:
            return repr(data)
        return f"<{len(data)} bytes: {data[:700]!r} ... {data[-200:]!r}>"


def blobs(strategy):
    """``strategy`` with its bytes wrapped in :class:`Blob`."""
    return strategy.map(Blob)


def deep(depth: int, opener: str = "[", closer: str = "]") -> str:
    """A JSON text nested ``depth`` levels deep (``[[[...]]]``)."""
    return opener * depth + closer * depth


# ============================================================================================ generic mutations
_SPECIAL_WORDS = (
    struct.pack("<I", 0xFFFFFFFF), struct.pack("<I", 0x7FFFFFFF), struct.pack("<I", 0x80000000),
    struct.pack("<f", math.nan), struct.pack("<f", math.inf), struct.pack("<f", -math.inf), struct.pack("<f", 3e38),
    struct.pack("<q", -1), struct.pack("<Q", 2**63), b"\x00" * 8, b"\xff" * 8, struct.pack("<d", 1e308),
)  # fmt: skip


@st.composite
def byte_mutations(draw, seed: bytes, max_ops: int = 3) -> bytes:
    """``seed`` with 1..max_ops byte-level edits: truncate, flip, overwrite with special words, insert, delete,
    duplicate a range."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_ops))):
        op = draw(st.sampled_from(("truncate", "flip", "special", "insert", "delete", "duplicate", "set")))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "truncate":
            del data[at:]
        elif op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[at] = draw(st.sampled_from((0x00, 0xFF, 0x80, 0x7F, 0x0A, 0x20, 0x2D, 0x39)))
        elif op == "special":
            word = draw(st.sampled_from(_SPECIAL_WORDS))
            data[at : at + len(word)] = word
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 64))]
        elif op == "duplicate":
            data[at:at] = data[at : at + draw(st.integers(1, 256))] * draw(st.integers(1, 4))
    return bytes(data)


@st.composite
def number_token_mutations(draw, seed: bytes, max_ops: int = 2, replacements=HOSTILE_NUMBERS) -> bytes:
    """``seed`` (a text format) with 1..max_ops of its number tokens replaced by hostile numbers."""
    data = seed
    for _ in range(draw(st.integers(1, max_ops))):
        matches = list(_NUMBER_RE.finditer(data))
        if not matches:
            break
        match = matches[draw(st.integers(0, len(matches) - 1))]
        new = draw(st.sampled_from(replacements)).encode("utf-8", "surrogatepass")
        data = data[: match.start()] + new + data[match.end() :]
    return data


@st.composite
def word_swaps(draw, seed: bytes, words: tuple[bytes, ...], alternatives: tuple[bytes, ...]) -> bytes:
    """One occurrence of one of ``words`` in ``seed`` replaced by one of ``alternatives``."""
    present = [w for w in words if w in seed]
    if not present:
        return seed
    word = draw(st.sampled_from(present))
    starts = [m.start() for m in re.finditer(re.escape(word), seed)]
    at = draw(st.sampled_from(starts))
    return seed[:at] + draw(st.sampled_from(alternatives)) + seed[at + len(word) :]


@st.composite
def line_edits(draw, seed: bytes, max_ops: int = 2) -> bytes:
    """``seed`` with whole lines deleted, duplicated (many times) or swapped."""
    lines = seed.split(b"\n")
    for _ in range(draw(st.integers(1, max_ops))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(("delete", "duplicate", "swap", "repeat")))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "repeat":
            lines[i:i] = [lines[i]] * draw(st.sampled_from((10, 100, 1000)))
        else:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines)


@st.composite
def encoding_mutations(draw, seed: bytes) -> bytes:
    """The text ``seed`` in another encoding, with a BOM, or with invalid UTF-8 bytes inserted."""
    text = seed.decode("utf-8")
    op = draw(st.sampled_from(("utf16", "utf32", "utf16be", "bom8", "latin1", "invalid", "nul", "surrogate")))
    if op == "utf16":
        return text.encode("utf-16")
    if op == "utf32":
        return text.encode("utf-32")
    if op == "utf16be":
        return text.encode("utf-16-be")
    if op == "bom8":
        return b"\xef\xbb\xbf" + seed
    at = draw(st.integers(0, len(seed)))
    insert = {
        "latin1": "\u00e9\u00ff".encode("latin-1"),
        "invalid": draw(
            st.sampled_from((b"\xff\xfe", b"\xc3\x28", b"\xa0\xa1", b"\xe2\x28\xa1", b"\xf0\x28\x8c\x28", b"\x80"))
        ),
        "nul": b"\x00",
        "surrogate": b"\xed\xa0\x80",
    }[op]
    return seed[:at] + insert + seed[at:]


def text_mutations(seed: bytes, *, words: tuple[bytes, ...] = (), alternatives: tuple[bytes, ...] = ()):
    """The mix of mutations for a text format: numbers, words, lines, encodings, bytes."""
    options = [number_token_mutations(seed), line_edits(seed), encoding_mutations(seed), byte_mutations(seed)]
    if words:
        options.append(word_swaps(seed, words, alternatives))
    return st.one_of(options)


# ============================================================================================ JSON mutations
def _json_paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _json_paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value[:8]):
            yield from _json_paths(item, prefix + (index,))


def _set_path(value, path, new):
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        out = dict(value)
        out[head] = _set_path(value[head], rest, new)
        return out
    out = list(value)
    out[head] = _set_path(value[head], rest, new)
    return out


_DEEP_MARK = "__warpcage_fuzz_deep__"


@st.composite
def json_mutations(draw, seed: object, extra_values: tuple = ()) -> bytes:
    """``seed`` (a JSON value) with a value replaced, a key removed or added, deep nesting inserted, a list
    made huge, keys duplicated at the text level, then serialised (NaN and Infinity as Python's json writes
    them)."""
    doc = seed
    deep_text = None
    for _ in range(draw(st.integers(1, 2))):
        path = draw(st.sampled_from(list(_json_paths(doc))))
        target = _get(doc, path)
        op = draw(st.sampled_from(("replace", "replace", "delete", "add", "deep", "list_wrap", "huge_list")))
        if op == "replace":
            doc = _set_path(doc, path, draw(st.sampled_from(HOSTILE_JSON_VALUES + tuple(extra_values))))
        elif op == "delete" and path:
            parent = _get(doc, path[:-1])
            if isinstance(parent, dict):
                doc = _set_path(doc, path[:-1], {k: v for k, v in parent.items() if k != path[-1]})
            else:
                doc = _set_path(doc, path[:-1], [v for i, v in enumerate(parent) if i != path[-1]])
        elif op == "add" and isinstance(target, dict):
            doc = _set_path(doc, path, {**target, draw(st.sampled_from(("extra", "", "\u00e9", "keys"))): 1})
        elif op == "add" and isinstance(target, list):
            doc = _set_path(doc, path, target + [draw(st.sampled_from(HOSTILE_JSON_VALUES))])
        elif op == "deep" and deep_text is None:
            depth = draw(st.sampled_from((65, 1000, 5000)))
            deep_text = deep(depth) if draw(st.booleans()) else '{"a":' * depth + "0" + "}" * depth
            doc = _set_path(doc, path, _DEEP_MARK)
        elif op == "list_wrap":
            doc = _set_path(doc, path, [target])
        elif op == "huge_list" and isinstance(target, list) and target:
            doc = _set_path(doc, path, target * draw(st.sampled_from((100, 5000))))
    text = json.dumps(doc, ensure_ascii=draw(st.booleans()))
    if deep_text is not None:
        text = text.replace(json.dumps(_DEEP_MARK), deep_text, 1)
    if draw(st.booleans()) and isinstance(doc, dict) and doc:  # duplicate a key at the text level
        key = json.dumps(next(iter(doc)))
        text = text.replace("{" + key, "{" + key + ": null, " + key, 1)
    return text.encode("utf-8", "surrogatepass")


def _get(value, path):
    for key in path:
        value = value[key]
    return value


def json_file_mutations(seed: object):
    """Structured JSON mutations plus byte, number and encoding mutations of the serialised seed."""
    data = json.dumps(seed).encode()
    return st.one_of(
        json_mutations(seed),
        json_mutations(seed),
        number_token_mutations(data),
        encoding_mutations(data),
        byte_mutations(data),
    )


# ============================================================================================ seeds
@functools.lru_cache(maxsize=None)
def _seed_dir() -> str:
    return tempfile.mkdtemp(prefix="warpcage_fuzz_seeds_")


def _written(name: str, write) -> bytes:
    path = os.path.join(_seed_dir(), name)
    write(path)
    with open(path, "rb") as handle:
        return handle.read()


def seed_splats(n: int = 4, degree: int = 1, extra: bool = False):
    """A few random splats with unit quaternions (deterministic)."""
    from warpcage.rotation import normalize_quats_wxyz
    from warpcage.splats import GaussianSplats

    rng = np.random.default_rng(7)
    extras = {"confidence": rng.uniform(0, 1, n).astype(np.float32)} if extra else {}
    return GaussianSplats(
        rng.standard_normal((n, 3)),
        normalize_quats_wxyz(rng.standard_normal((n, 4))),
        rng.uniform(-4.0, -1.0, (n, 3)),
        rng.uniform(-3.0, 3.0, n),
        rng.standard_normal((n, (degree + 1) ** 2, 3)) * 0.3,
        extras,
    )


def seed_camera():
    from warpcage.camera import Camera

    return Camera.look_at((0.0, 0.5, 6.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), SKETCH_W, SKETCH_H, 45.0)


def seed_cage():
    from warpcage.cage import Cage

    v = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64) - 0.5) * 6.0
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return Cage(v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32))


@functools.lru_cache(maxsize=None)
def ply_seed(binary: bool = True, degree: int = 1, extra: bool = True) -> bytes:
    from warpcage.scene_io import write_ply

    return _written(
        f"s_{binary}_{degree}_{extra}.ply", lambda p: write_ply(seed_splats(3, degree, extra), p, binary=binary)
    )


@functools.lru_cache(maxsize=None)
def splat_seed() -> bytes:
    from warpcage.scene_io import write_splat

    return _written("s.splat", lambda p: write_splat(seed_splats(4, 0), p))


@functools.lru_cache(maxsize=None)
def usd_seed(ext: str = ".usda") -> bytes:
    """A stage with a particle field (3 splats, SH degree 1, one extra), a guide cage and a camera."""
    from warpcage.usd_io import write_usd_splats

    cage = seed_cage()
    return _written(
        "s" + ext, lambda p: write_usd_splats(seed_splats(3, 1, True), p, cage=cage, cameras={"cam": seed_camera()})
    )


@functools.lru_cache(maxsize=None)
def camera_seed() -> bytes:
    return _written("cam.json", lambda p: seed_camera().to_json(p))


def _square(w=SKETCH_W, h=SKETCH_H):
    return [np.array([[3.0, 2.0], [w - 3.0, 2.5], [w - 4.0, h - 3.0], [3.5, h - 2.0]])]


@functools.lru_cache(maxsize=None)
def polyline_seed() -> bytes:
    from warpcage.sketch import write_polyline_json

    return _written("poly.json", lambda p: write_polyline_json(_square(), SKETCH_W, SKETCH_H, p))


#: A hand-written SVG with every supported element and path command, groups and transforms.
SVG_SEED = f"""<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{SKETCH_W}" height="{SKETCH_H}"
     viewBox="0 0 {2 * SKETCH_W} {2 * SKETCH_H}">
  <g transform="translate(1 1) scale(1.0)">
    <path fill-rule="evenodd" d="M 4 4 L 12 4 l 2 3 H 16 V 10 h -2 v 2 C 12 14 8 14 6 12 S 4 8 4 6 Q 3 5 4 4 z
      M 6 6 q 1 1 2 0 t 2 0 a 2 1.5 30 0 1 -4 0 Z"/>
    <rect x="18" y="3" width="8" height="6" rx="1.5" ry="1" transform="rotate(10 22 6)"/>
  </g>
  <circle cx="24" cy="16" r="3"/>
  <ellipse cx="8" cy="18" rx="3" ry="2" transform="matrix(1 0 0.2 1 0 0) skewX(5) skewY(-5)"/>
  <polygon points="14,16 18,15 17,20"/>
  <polyline points="20,18 23,19 21,22" style="fill: red; fill-rule: nonzero"/>
  <defs><rect x="0" y="0" width="1" height="1"/></defs>
  <text x="1" y="1">ignored</text>
</svg>
""".encode()


@functools.lru_cache(maxsize=None)
def png_seeds() -> tuple[bytes, ...]:
    """Sketch images: a grey mask PNG (warpcage's writer), an RGBA alpha mask, an outline drawing (dark on
    light), a 1-bit PNG, a 16-bit PNG, a palette GIF, a BMP, a JPEG and a TIFF."""
    from PIL import Image

    from warpcage.images import write_png

    yy, xx = np.mgrid[0:SKETCH_H, 0:SKETCH_W]
    disc = ((xx - SKETCH_W / 2) ** 2 + (yy - SKETCH_H / 2) ** 2 < 16).astype(np.float32)
    out = [_written("mask.png", lambda p: write_png(disc, p))]

    def encoded(image, fmt, **kw):
        buffer = io.BytesIO()
        image.save(buffer, format=fmt, **kw)
        return buffer.getvalue()

    rgba = np.zeros((SKETCH_H, SKETCH_W, 4), np.uint8)
    rgba[..., :3] = 90
    rgba[..., 3] = disc * 255
    out.append(encoded(Image.fromarray(rgba, "RGBA"), "PNG"))
    ring = np.abs(np.hypot(xx - SKETCH_W / 2, yy - SKETCH_H / 2) - 4) < 0.8
    out.append(encoded(Image.fromarray(np.where(ring, 0, 255).astype(np.uint8)), "PNG"))
    out.append(encoded(Image.fromarray(disc > 0.5), "PNG"))
    out.append(encoded(Image.fromarray((disc * 65535).astype(np.uint16)), "PNG"))
    grey = Image.fromarray((disc * 255).astype(np.uint8))
    out.append(encoded(grey.convert("P"), "GIF"))
    out.append(encoded(grey, "BMP"))
    out.append(encoded(grey, "JPEG", quality=95))
    out.append(encoded(grey, "TIFF"))
    return tuple(out)


def png_with_size(seed: bytes, width: int, height: int) -> bytes:
    """A PNG whose IHDR declares ``width`` × ``height`` (CRC fixed, so decoders believe it)."""
    import zlib

    if not seed.startswith(b"\x89PNG\r\n\x1a\n"):
        return seed
    ihdr = bytearray(seed[8 + 8 : 8 + 8 + 13])
    ihdr[0:8] = struct.pack(">II", width & 0xFFFFFFFF, height & 0xFFFFFFFF)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + bytes(ihdr)) & 0xFFFFFFFF)
    return seed[:16] + bytes(ihdr) + crc + seed[16 + 13 + 4 :]


@functools.lru_cache(maxsize=None)
def cage_seeds() -> dict[str, bytes]:
    """The cube cage as OBJ, OFF, binary PLY (warpcage's writer), ASCII PLY, binary and ASCII STL."""
    import trimesh

    cage = seed_cage()
    seeds = {ext: _written("cage" + ext, cage.save) for ext in (".obj", ".off", ".ply")}
    mesh = trimesh.Trimesh(cage.vertices, cage.faces, process=False)
    seeds[".ply_ascii"] = trimesh.exchange.ply.export_ply(mesh, encoding="ascii")
    seeds[".stl"] = trimesh.exchange.stl.export_stl(mesh)
    seeds[".stl_ascii"] = trimesh.exchange.stl.export_stl_ascii(mesh).encode()
    return seeds


def manifest_seed() -> dict:
    """A valid Zero123 manifest at 32×32 (graph files are stubbed as empty files by the test)."""
    return {
        "format": "warpcage-guidance/1", "kind": "zero123", "resolution": [32, 32],
        "latent": {"channels": 4, "downsampling": 8, "scaling_factor": 0.18215},
        "schedule": {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
                     "beta_schedule": "scaled_linear", "steps_offset": 1, "set_alpha_to_one": False},
        "prediction_type": "epsilon",
        "graphs": {
            "vae_encoder": {"file": "vae_encoder/model.onnx",
                            "inputs": {"sample": {"shape": ["batch", 3, 32, 32], "dtype": "float32"}},
                            "outputs": {"latent_parameters": {"shape": ["batch", 8, 4, 4], "dtype": "float32"}}},
            "vae_decoder": {"file": "vae_decoder/model.onnx",
                            "inputs": {"latent_sample": {"shape": ["batch", 4, 4, 4], "dtype": "float32"}},
                            "outputs": {"sample": {"shape": ["batch", 3, 32, 32], "dtype": "float32"}}},
            "unet": {"file": "unet/model.onnx",
                     "inputs": {"sample": {"shape": ["batch", 8, 4, 4], "dtype": "float32"},
                                "timestep": {"shape": ["batch"], "dtype": "int64"},
                                "encoder_hidden_states": {"shape": ["batch", 1, 768], "dtype": "float32"}},
                     "outputs": {"out_sample": {"shape": ["batch", 4, 4, 4], "dtype": "float32"}}},
            "image_encoder": {"file": "image_encoder/model.onnx",
                              "inputs": {"pixel_values": {"shape": ["batch", 3, 224, 224], "dtype": "float32"}},
                              "outputs": {"image_embeds": {"shape": ["batch", 768], "dtype": "float32"}}},
            "camera_projection": {"file": "camera_projection/model.onnx",
                                  "inputs": {"clip_and_pose": {"shape": ["batch", 1, 772], "dtype": "float32"}},
                                  "outputs": {"encoder_hidden_states": {"shape": ["batch", 1, 768],
                                                                        "dtype": "float32"}}},
        },
        "conditioning": {"camera_projection": "graph", "image_size": 224,
                         "image_mean": [0.48145466, 0.4578275, 0.40821073],
                         "image_std": [0.26862954, 0.26130258, 0.27577711],
                         "fov_degrees": 49.1, "radius_scale": 1.0, "azimuth_sign": 1},
    }  # fmt: skip


def manifest_graph_files(manifest: object) -> list[str]:
    """Relative graph file names a (possibly mutated) manifest lists, to stub in the model folder."""
    files = []
    graphs = manifest.get("graphs") if isinstance(manifest, dict) else None
    if isinstance(graphs, dict):
        for entry in graphs.values():
            if isinstance(entry, dict) and isinstance(entry.get("file"), str):
                files.append(entry["file"])
    return files


def keyframe_seed_files() -> dict[str, bytes]:
    """A keyframes file and the cameras and sketches (SVG, polyline JSON, PNG) it names, by file name."""
    keys = {
        "fps": 24,
        "rest_frame": 0,
        "keys": [
            {"frame": 12, "camera": "cam.json", "sketch": "k12.svg", "name": "bend"},
            {"frame": 24, "camera": "cam.json", "sketch": "k24.json"},
            {"frame": 36, "camera": "cam.json", "sketch": "k36.png"},
        ],
    }
    return {
        "keys.json": json.dumps(keys, indent=1).encode(),
        "cam.json": camera_seed(),
        "k12.svg": SVG_SEED,
        "k24.json": polyline_seed(),
        "k36.png": png_seeds()[0],
    }


# ============================================================================================ PLY structure
PLY_TYPE_ALTERNATIVES = (
    b"float",
    b"double",
    b"uchar",
    b"int",
    b"float16",
    b"list uchar float",
    b"list int int",
    b"bogus",
    b"",
    b"float float",
    b"int8",
    b"uint32",
)
PLY_WORDS = (
    b"float",
    b"vertex",
    b"binary_little_endian",
    b"ascii",
    b"end_header",
    b"property",
    b"element",
    b"f_rest_0",
    b"f_dc_0",
    b"rot_0",
    b"scale_0",
    b"opacity",
    b"format",
    b"1.0",
)
PLY_WORD_ALTERNATIVES = (b"double", b"uchar", b"list uchar int", b"face", b"binary_big_endian", b"ascii",
                         b"binary_little_endian", b"f_rest_00", b"f_rest_0", b"x", b"\xff\xfe", b"\xc3\xa9",
                         b"element vertex 99999999999", b"", b"end_header\nend_header", b"comment", b"2.0",
                         b"property float f_rest_44")  # fmt: skip


@st.composite
def ply_header_count_mutations(draw, seed: bytes) -> bytes:
    """``seed`` with the vertex count (or an added element's count) replaced by a hostile number."""
    match = re.search(rb"element vertex (\d+)", seed)
    count = draw(st.sampled_from(HOSTILE_NUMBERS)).encode("utf-8")
    if draw(st.booleans()) or match is None:
        return seed[: match.start(1)] + count + seed[match.end(1) :] if match else seed
    extra = b"element face " + count + b"\nproperty list uchar int vertex_indices\n"
    before = draw(st.booleans())
    at = match.start() if before else seed.index(b"end_header")
    return seed[:at] + extra + seed[at:]


@st.composite
def ply_binary_values(draw, seed: bytes) -> bytes:
    """A binary ``seed`` with some float32 values of its body set to NaN, ±inf, huge, tiny or zero."""
    end = seed.index(b"end_header\n") + len(b"end_header\n")
    body = bytearray(seed[end:])
    values = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 0.0, -0.0, 1e30)
    for _ in range(draw(st.integers(1, 6))):
        at = draw(st.integers(0, max(len(body) // 4 - 1, 0))) * 4
        body[at : at + 4] = struct.pack("<f", draw(st.sampled_from(values)))
    return seed[:end] + bytes(body)


def ply_mutations(seed: bytes):
    return st.one_of(
        ply_header_count_mutations(seed),
        ply_binary_values(seed) if b"binary" in seed[:64] else number_token_mutations(seed, 3),
        word_swaps(seed, PLY_WORDS, PLY_WORD_ALTERNATIVES),
        word_swaps(seed, (b"float",), PLY_TYPE_ALTERNATIVES),
        line_edits(seed[: seed.index(b"end_header")]).map(
            lambda head, seed=seed: head + seed[seed.index(b"end_header") :]
        ),
        byte_mutations(seed),
    )


# ============================================================================================ USD text structure
USD_WORDS = (b"float3[]", b"quatf[]", b"float[]", b"int", b"point3f[]", b"int[]", b"token", b"uniform",
             b"def ", b"ParticleField3DGaussianSplat", b"Mesh", b"Camera", b"#usda 1.0", b"positions",
             b"orientations", b"scales", b"opacities", b"radiance:sphericalHarmonicsCoefficients",
             b"radiance:sphericalHarmonicsDegree", b"faceVertexCounts", b"faceVertexIndices", b"points",
             b"warpcage:imageWidth", b"guide", b"matrix4d", b"xformOpOrder", b"double3", b"(")  # fmt: skip
USD_ALTERNATIVES = (b"int[]", b"string[]", b"half3[]", b"double3[]", b"float3", b"float2[]", b"quath[]",
                    b"bool[]", b"token", b"asset", b"string", b"float", b"int64", b"uchar[]", b"matrix4d",
                    b"over ", b"class ", b"Xform", b"Sphere", b"\xff\xfe", b"\xc3\xa9", b"#usda 9.0", b"",
                    b"opacities", b"positions", b"(((", b"\"\\x00\"", b"point3f[]", b"texCoord2f[]")  # fmt: skip


@st.composite
def usda_deep_nesting(draw, seed: bytes) -> bytes:
    """The seed with a chain of nested prims (or a deeply nested dictionary) added."""
    depth = draw(st.sampled_from((65, 200, 1000, 5000)))
    if draw(st.booleans()):
        block = ('def Xform "n" {\n' * depth) + ("}\n" * depth)
    else:
        block = 'def Xform "d" (\n customData = ' + "{ dictionary a = " * depth + "{}" + " }" * depth + "\n) {}\n"
    return seed + block.encode()


@st.composite
def usda_big_arrays(draw, seed: bytes) -> bytes:
    """The seed's positions array repeated many times (lengths that disagree with the other arrays)."""
    match = re.search(rb"(positions = \[)([^\]]*)\]", seed)
    if match is None:
        return seed
    items = match.group(2)
    factor = draw(st.sampled_from((2, 100, 10_000)))
    return seed[: match.start(2)] + b", ".join([items] * factor) + seed[match.end(2) :]


def usda_mutations(seed: bytes):
    return st.one_of(
        number_token_mutations(seed, 3),
        word_swaps(seed, USD_WORDS, USD_ALTERNATIVES),
        line_edits(seed),
        encoding_mutations(seed),
        usda_deep_nesting(seed),
        usda_big_arrays(seed),
        byte_mutations(seed),
    )


# ============================================================================================ format strategies
@st.composite
def splat_files(draw):
    """``.splat`` files: the seed mutated, whole records of hostile words (NaN, signalling NaN, ±inf, huge,
    denormal), or random bytes."""
    choice = draw(st.sampled_from(("mutated", "records", "random")))
    if choice == "mutated":
        return draw(byte_mutations(splat_seed()))
    if choice == "records":
        words = st.sampled_from(
            [struct.pack("<f", v) for v in (0.0, -0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 3.4e38, 1e-45, 0.05)]
            + [struct.pack("<I", w) for w in (0x7F800001, 0xFF800001, 0x7FBFFFFF, 0xFFFFFFFF)]
        )
        return b"".join(
            b"".join(draw(words) for _ in range(6)) + draw(st.binary(min_size=8, max_size=8))
            for _ in range(draw(st.integers(0, 8)))
        )
    return draw(st.binary(max_size=200))


USD_ESCAPE_SITES = (
    "sublayer",
    "reference",
    "payload",
    "clip",
    "nested_sublayer",
    "variant_reference",
    "specializes_reference",
)


def usd_with_dependency(site: str, folder: str, sentinel: str, how: str) -> bytes:
    """The seed stage with one dependency (``site``) that resolves to ``sentinel`` outside ``folder``."""
    seed = usd_seed(".usda").decode()
    entry = escape_entry(how, folder, sentinel)
    if site == "sublayer":
        return seed.replace('upAxis = "Y"\n', f'upAxis = "Y"\n    subLayers = [@{entry}@]\n', 1).encode()
    if site == "nested_sublayer":  # an inner layer (inside the folder) sublayers the outside one
        inner_dir = os.path.join(folder, "layers")
        os.makedirs(inner_dir, exist_ok=True)
        inner_entry = escape_entry(how, folder, sentinel, base=inner_dir)
        with open(os.path.join(inner_dir, "inner.usda"), "w") as handle:
            handle.write(f"#usda 1.0\n(\n    subLayers = [@{inner_entry}@]\n)\n")
        return seed.replace('upAxis = "Y"\n', 'upAxis = "Y"\n    subLayers = [@./layers/inner.usda@]\n', 1).encode()
    prim = {
        "reference": f'def Xform "Ref" (\n    prepend references = @{entry}@\n)\n{{\n}}\n',
        "payload": f'def Xform "Pay" (\n    prepend payload = @{entry}@\n)\n{{\n}}\n',
        "clip": (
            'def Xform "Clipped" (\n    clips = {\n        dictionary default = {\n'
            f'            asset[] assetPaths = [@{entry}@]\n            string primPath = "/Scene"\n'
            "            double2[] active = [(0, 0)]\n            double2[] times = [(0, 0)]\n"
            f"            asset manifestAssetPath = @{entry}@\n        }}\n    }}\n)\n{{\n}}\n"
        ),
        "variant_reference": (
            'def Xform "Var" (\n    variants = {\n        string look = "a"\n    }\n'
            '    prepend variantSets = "look"\n)\n{\n    variantSet "look" = {\n'
            f'        "a" (\n            prepend references = @{entry}@\n        ) {{\n'
            "        }\n    }\n}\n"
        ),
        "specializes_reference": (
            f'class "Base" (\n    prepend references = @{entry}@\n)\n{{\n}}\n'
            'def Xform "Special" (\n    specializes = </Base>\n)\n{\n}\n'
        ),
    }[site]
    return (seed + "\n" + prim).encode()


@st.composite
def big_polylines(draw):
    """Valid-looking polyline JSON with many vertices, extreme coordinates or many loops."""
    n = draw(st.sampled_from((3, 600, 12_000)))
    coordinate = st.sampled_from((0.0, 5.5, -1e308, 1e308, 1e-300, 8.0, 1e15, -3.0))
    point = [draw(coordinate), draw(coordinate)]
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    loop = np.stack([8 + 5 * np.cos(angles), 6 + 4 * np.sin(angles)], 1).round(3).tolist()
    loop[draw(st.integers(0, n - 1))] = point
    loops = [loop] * draw(st.sampled_from((1, 3, 20) if n < 1000 else (1,)))
    return json.dumps({"width": SKETCH_W, "height": SKETCH_H, "loops": loops}).encode()


SVG_WORDS = (
    b"<g",
    b"<path",
    b"<rect",
    b"<circle",
    b"viewBox",
    b"transform",
    b"fill-rule",
    b"M ",
    b"C ",
    b"a 2",
    b"UTF-8",
    b"<svg",
    b"</g>",
    b"points",
)
SVG_ALTERNATIVES = (
    b"<use",
    b"<svg",
    b"<image",
    b"<text",
    b"<g><g><g>",
    b"<!-- x -->",
    b"viewbox",
    b'transform="scale(1e308)"',
    b'fill-rule="bogus"',
    b"A 1e308 1e308 0 1 1 ",
    b"Q",
    b"UTF-7",
    b"x-unknown",
    b"latin-1",
    b"UTF-16",
    b"<svg:svg",
    b"\xff\xfe",
    b"</g></g>",
)


@st.composite
def svg_hazards(draw):
    """SVG documents built around one hazard: deep groups, entities, encodings, extreme numbers and viewBoxes."""
    hazard = draw(
        st.sampled_from(
            ("deep", "laughs", "external", "encoding", "viewbox", "number", "many", "arc", "transform", "doctype")
        )
    )
    w, h = SKETCH_W, SKETCH_H
    body = '<path d="M 2 2 L 12 2 L 10 9 Z"/>'
    head = f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}">'
    if hazard == "deep":
        depth = draw(st.sampled_from((65, 500, 5000)))
        return (head + "<g>" * depth + body + "</g>" * depth + "</svg>").encode()
    if hazard == "laughs":
        ents = '<!ENTITY a0 "lol">' + "".join(
            f'<!ENTITY a{i} "{("&a" + str(i - 1) + ";") * 10}">' for i in range(1, 10)
        )
        return f'<?xml version="1.0"?><!DOCTYPE svg [{ents}]>{head}<text>&a9;</text>{body}</svg>'.encode()
    if hazard == "external":
        target = draw(st.sampled_from(("file:///etc/passwd", "../outside/sentinel.svg", "http://127.0.0.1:9/x")))
        return (
            f'<?xml version="1.0"?><!DOCTYPE svg [<!ENTITY x SYSTEM "{target}">]>{head}<text>&x;</text>{body}</svg>'
        ).encode()
    if hazard == "doctype":
        return (
            f'<?xml version="1.0"?><!DOCTYPE svg PUBLIC "-//W3C//DTD SVG 1.1//EN" '
            f'"http://www.w3.org/Graphics/SVG/1.1/DTD/svg11.dtd">{head}{body}</svg>'
        ).encode()
    if hazard == "encoding":
        name = draw(
            st.sampled_from(("x-unknown", "UTF-7", "EBCDIC", "utf-16", "utf-32", "shift_jis", "", "latin-1", "\u00e9"))
        )
        doc = f'<?xml version="1.0" encoding="{name}"?>{head}{body}</svg>'
        return doc.encode(draw(st.sampled_from(("utf-8", "utf-16", "latin-1"))), "replace")
    if hazard == "viewbox":
        box = draw(
            st.sampled_from(
                (
                    "0 0 0 0",
                    "0 0 -16 -12",
                    "0 0 1e-300 0.75e-300",
                    "0 0 1e308 0.75e308",
                    "nan nan nan nan",
                    "0 0 inf inf",
                    "1e308 1e308 16 12",
                    "0 0 16",
                    "",
                    "0,0,16,12",
                    "0 0 16 12 99",
                    "0 0 1e999 1e999",
                )
            )
        )
        size = draw(
            st.sampled_from(
                (
                    "",
                    'width="1e999" height="1e999"',
                    'width="-5" height="0"',
                    'width="16in" height="12in"',
                    'width="100%" height="nan"',
                )
            )
        )
        return (f'<svg xmlns="http://www.w3.org/2000/svg" {size} viewBox="{box}">{body}</svg>').encode()
    if hazard == "number":
        value = draw(st.sampled_from(HOSTILE_NUMBERS))
        return (
            head + f'<path d="M {value} 2 L 12 {value} L 10 9 Z"/><circle cx="5" cy="5" r="{value}"/>'
            f'<rect x="1" y="1" width="{value}" height="3" rx="{value}"/></svg>'
        ).encode()
    if hazard == "many":
        n = draw(st.sampled_from((1000, 12_000)))
        return (head + '<path d="M 2 2 ' + "l 0.00001 0.00001 " * n + 'Z"/></svg>').encode()
    if hazard == "arc":
        arc = draw(
            st.sampled_from(
                (
                    "A 1e308 1e308 0 1 1 10 9",
                    "A 0 0 0 0 0 10 9",
                    "A 1e-300 1e-300 1e308 1 1 10 9",
                    "A nan 1 0 1 1 10 9",
                    "A 5 5 0 2 1 10 9",
                    "C 1e308 -1e308 1e308 1e308 10 9",
                )
            )
        )
        return (head + f'<path d="M 2 2 L 12 2 {arc} Z"/></svg>').encode()
    matrix = draw(
        st.sampled_from(
            (
                "matrix(1e308 0 0 1e308 0 0)",
                "matrix(0 0 0 0 0 0)",
                "scale(nan)",
                "rotate(1e308)",
                "translate(1e999)",
                "matrix(1 2 3)",
                "skewX(90)",
                "scale(" + "1 " * 10000 + ")",
                "rotate(" * 1000,
            )
        )
    )
    return (head + f'<g transform="{matrix}">{body}</g></svg>').encode()


@st.composite
def images(draw):
    seed = draw(st.sampled_from(png_seeds()))
    choice = draw(st.sampled_from(("bytes", "bytes", "size", "eps", "header")))
    if choice == "bytes":
        return draw(byte_mutations(seed, max_ops=4))
    if choice == "size":
        side = st.sampled_from((0, 1, 8, 16, 32, 4097, 65535, 100_000, 2**31 - 1, 2**32 - 1))
        return png_with_size(png_seeds()[draw(st.integers(0, 4))], draw(side), draw(side))
    if choice == "eps":  # Pillow hands EPS to Ghostscript (a subprocess)
        return (
            b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 16 12\n%%EndComments\n"
            b"newpath 2 2 moveto 10 2 lineto 6 9 lineto closepath fill\nshowpage\n%%EOF\n"
        )
    magic = draw(
        st.sampled_from(
            (
                b"\x89PNG\r\n\x1a\n",
                b"GIF89a",
                b"BM",
                b"II*\x00",
                b"\xff\xd8\xff",
                b"RIFF",
                b"8BPS",
                b"P5\n99999 99999\n255\n",
                b"P6\n16 12\n255\n",
                b"\x00\x00\x01\x00",
                b"DDS ",
                b"qoif",
                b"#define x_width 99999\n",
            )
        )
    )
    return magic + draw(st.binary(max_size=200))


def forget_ghostscript() -> None:
    """Pillow looks for Ghostscript once per process and caches the answer; forget it, so that every EPS
    example shows whether the sketch reader would start it (deterministic results)."""
    eps = sys.modules.get("PIL.EpsImagePlugin")
    if eps is not None and hasattr(eps, "gs_binary"):
        eps.gs_binary = None


CAGE_WORDS = (
    b"v ",
    b"f ",
    b"OFF",
    b"element vertex",
    b"element face",
    b"property",
    b"solid",
    b"facet",
    b"vertex ",
    b"endloop",
    b"list uchar int",
    b"double",
    b"format",
)
CAGE_ALTERNATIVES = (b"vt ", b"f 1/1/1 ", b"COFF", b"element vertex 99999999999", b"element face -1",
                      b"property list uint int", b"solid \xff", b"facet normal nan nan nan", b"vertex 1e999 ",
                      b"list uchar float", b"float", b"format binary_big_endian", b"comment TextureFile x.png\n",
                      b"l ", b"f -99 ", b"f 0 ")  # fmt: skip


@st.composite
def cage_files(draw):
    ext = draw(st.sampled_from(sorted(cage_seeds())))
    seed = cage_seeds()[ext]
    text = ext in (".obj", ".off", ".ply_ascii", ".stl_ascii")
    options = [byte_mutations(seed)]
    if text:
        options += [
            number_token_mutations(seed, 3),
            line_edits(seed),
            encoding_mutations(seed),
            word_swaps(seed, CAGE_WORDS, CAGE_ALTERNATIVES),
        ]
    else:
        options += [
            word_swaps(seed, CAGE_WORDS, CAGE_ALTERNATIVES),
            ply_header_count_mutations(seed) if ext == ".ply" else byte_mutations(seed, max_ops=6),
        ]
    return ext.split("_")[0], Blob(draw(st.one_of(options)))


# ============================================================================================ escapes
def escape_entry(how: str, folder: str, sentinel: str, *, base: str | None = None) -> str:
    """A path, as written in a file inside ``folder``, that resolves to ``sentinel`` outside it.

    ``base`` is the folder relative entries are resolved from (the writing file's folder; ``folder`` by default).
    Symlinks are created inside ``folder`` as needed.
    """
    base = base or folder
    if how == "absolute":
        return sentinel
    if how == "double_slash":
        return "/" + sentinel
    if how == "dotdot":
        return os.path.relpath(sentinel, base)
    if how == "dotdot_via_sub":  # down into a real sub-folder first, then up and out
        os.makedirs(os.path.join(base, "sub"), exist_ok=True)
        return "sub/" + os.path.relpath(sentinel, os.path.join(base, "sub"))
    if how == "symlink_file":
        link = os.path.join(folder, "link_" + os.path.basename(sentinel))
        if not os.path.lexists(link):
            os.symlink(sentinel, link)
        return os.path.relpath(link, base)
    if how == "symlink_dir":
        link = os.path.join(folder, "linkdir")
        if not os.path.lexists(link):
            os.symlink(os.path.dirname(sentinel), link)
        return os.path.relpath(os.path.join(link, os.path.basename(sentinel)), base)
    raise ValueError(how)


def compressed_ply_bytes(
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    rgb: np.ndarray,
    alpha: np.ndarray,
    *,
    colour_ranges: bool = True,
    sh_bytes: np.ndarray | None = None,
) -> bytes:
    """A SuperSplat compressed PLY of these splats (quantised the way the format does; wxyz quaternions,
    colours and alpha in [0, 1]); ``sh_bytes`` (N, 9|24|45) uint8 adds an ``sh`` element."""
    n = len(means)
    chunks = -(-n // 256)
    names = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z"]
    names += ["min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z"]
    names += ["min_r", "min_g", "min_b", "max_r", "max_g", "max_b"] if colour_ranges else []
    chunk_rows = np.zeros((chunks, len(names)), dtype="<f4")
    packed = np.zeros((n, 4), dtype="<u4")

    def quantise(values, lo, hi, bits):
        span = np.where(hi > lo, hi - lo, 1.0)
        return np.round(np.clip((values - lo) / span, 0.0, 1.0) * ((1 << bits) - 1)).astype(np.uint32)

    def pack_111011(values, lo, hi):
        return (
            (quantise(values[:, 0], lo[0], hi[0], 11) << 21)
            | (quantise(values[:, 1], lo[1], hi[1], 10) << 11)
            | (quantise(values[:, 2], lo[2], hi[2], 11))
        )

    for c in range(chunks):
        rows = slice(256 * c, min(256 * (c + 1), n))
        m, s, col = means[rows], log_scales[rows], rgb[rows]
        ranges = [m.min(0), m.max(0), s.min(0), s.max(0)] + ([col.min(0), col.max(0)] if colour_ranges else [])
        chunk_rows[c] = np.concatenate(ranges)
        packed[rows, 0] = pack_111011(m, m.min(0), m.max(0))
        packed[rows, 2] = pack_111011(s, s.min(0), s.max(0))
        q = quats[rows] / np.linalg.norm(quats[rows], axis=1, keepdims=True)
        largest = np.argmax(np.abs(q), axis=1)
        q = q * np.sign(q[np.arange(len(q)), largest])[:, None]
        word = largest.astype(np.uint32) << 30
        for k, shift in enumerate((20, 10, 0)):
            other = np.array([[j for j in range(4) if j != big][k] for big in largest])
            value = q[np.arange(len(q)), other] / np.sqrt(2.0) + 0.5
            word |= np.round(np.clip(value, 0, 1) * 1023).astype(np.uint32) << shift
        packed[rows, 1] = word
        lo, hi = (col.min(0), col.max(0)) if colour_ranges else (np.zeros(3), np.ones(3))
        channels = [quantise(col[:, k], lo[k], hi[k], 8) for k in range(3)]
        a = np.round(np.clip(alpha[rows], 0, 1) * 255).astype(np.uint32)
        packed[rows, 3] = (channels[0] << 24) | (channels[1] << 16) | (channels[2] << 8) | a
    header = ["ply", "format binary_little_endian 1.0", f"element chunk {chunks}"]
    header += [f"property float {name}" for name in names]
    header += [f"element vertex {n}"] + [
        f"property uint {name}" for name in ("packed_position", "packed_rotation", "packed_scale", "packed_color")
    ]
    if sh_bytes is not None:
        header += [f"element sh {n}"] + [f"property uchar f_rest_{k}" for k in range(sh_bytes.shape[1])]
    header += ["end_header"]
    body = chunk_rows.tobytes() + packed.tobytes()
    if sh_bytes is not None:
        body += np.ascontiguousarray(sh_bytes, dtype=np.uint8).tobytes()
    return ("\n".join(header) + "\n").encode() + body


@functools.lru_cache(maxsize=None)
def compressed_ply_seed() -> bytes:
    """300 random splats (two chunks) with colour ranges and SH degree 1 bytes."""
    rng = np.random.default_rng(7)
    n = 300
    return compressed_ply_bytes(
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 4)),
        rng.uniform(-6, -2, (n, 3)),
        rng.uniform(0, 1, (n, 3)),
        rng.uniform(0, 1, n),
        sh_bytes=rng.integers(0, 256, (n, 9), dtype=np.uint8),
    )


def spz_bytes(
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    alpha: np.ndarray,
    sh: np.ndarray,
    *,
    version: int = 3,
    fractional_bits: int = 12,
) -> bytes:
    """An SPZ file of these splats (warpcage's frame, wxyz quaternions, activated alpha, sh (N, K, 3) raw),
    quantised as the format does and turned into SPZ's RUB axes; version 2/3 gzip, 4 zstd streams."""
    import gzip
    import struct

    from warpcage.sh import rotate_sh_numpy

    n, k = len(means), sh.shape[1]
    degree = int(round(np.sqrt(k))) - 1
    flip = np.diag([1.0, -1.0, -1.0])
    p = np.asarray(means, np.float64) @ flip.T
    q = np.asarray(quats, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    xyzw = np.stack([q[:, 1], -q[:, 2], -q[:, 3], q[:, 0]], axis=1)
    coefficients = rotate_sh_numpy(sh, flip) if degree else np.asarray(sh, np.float32)
    fixed = np.round(p * (1 << fractional_bits)).astype(np.int64) & 0xFFFFFF
    positions = np.stack([fixed & 0xFF, (fixed >> 8) & 0xFF, (fixed >> 16) & 0xFF], axis=-1).astype(np.uint8)
    alphas = np.clip(np.round(np.asarray(alpha) * 255), 0, 255).astype(np.uint8)
    colours = np.clip(np.round(coefficients[:, 0] * (0.15 * 255) + 127.5), 0, 255).astype(np.uint8)
    scales = np.clip(np.round((np.asarray(log_scales) + 10.0) * 16.0), 0, 255).astype(np.uint8)
    if version >= 3:
        largest = np.argmax(np.abs(xyzw), axis=1)
        sign = np.where(xyzw[np.arange(n), largest] < 0, -1.0, 1.0)
        word = largest.astype(np.uint64)
        for i in range(4):
            use = largest != i
            v = xyzw[:, i] * sign
            magnitude = np.round(511 * np.abs(v) / np.sqrt(0.5)).astype(np.uint64)
            field = ((v < 0).astype(np.uint64) << np.uint64(9)) | magnitude
            word = np.where(use, (word << np.uint64(10)) | field, word)
        rotations = np.stack([(word >> np.uint64(8 * b)) & np.uint64(0xFF) for b in range(4)], axis=1).astype(np.uint8)
    else:
        v = xyzw[:, :3] * np.where(xyzw[:, 3:] < 0, -1.0, 1.0)
        rotations = np.clip(np.round((v + 1.0) * 127.5), 0, 255).astype(np.uint8)
    rest = np.clip(np.round(coefficients[:, 1:] * 128.0 + 128.0), 0, 255).astype(np.uint8)
    streams = [positions.tobytes(), alphas.tobytes(), colours.tobytes(), scales.tobytes(), rotations.tobytes()]
    streams += [rest.tobytes()] if degree else []
    if version < 4:
        header = b"NGSP" + struct.pack("<IIBBBB", version, n, degree, fractional_bits, 0, 0)
        return gzip.compress(header + b"".join(streams))
    import zstandard

    packed = [zstandard.ZstdCompressor().compress(s) for s in streams]
    header = b"NGSP" + struct.pack("<IIBBBBI", 4, n, degree, fractional_bits, 0, len(packed), 32) + bytes(12)
    table = b"".join(struct.pack("<QQ", len(c), len(s)) for c, s in zip(packed, streams))
    return header + table + b"".join(packed)


@functools.lru_cache(maxsize=None)
def spz_seed(version: int = 3) -> bytes:
    """40 random splats of SH degree 1 as an SPZ file of this version."""
    rng = np.random.default_rng(11)
    n = 40
    sh = rng.normal(0, 0.3, (n, 4, 3))
    return spz_bytes(
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 4)),
        rng.uniform(-6, -2, (n, 3)),
        rng.uniform(0, 1, n),
        sh,
        version=version,
    )


def sog_folder(folder: str, n: int = 20, *, meta: dict | None = None, seed: int = 5) -> str:
    """Write a small SOG v2 scene (meta.json and lossless WebP images, SH bands 1) into ``folder``; returns
    the meta.json path. ``meta`` replaces the generated meta.json contents."""
    import json
    import os

    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))

    def save(name: str, texels: np.ndarray, width: int | None = None) -> None:
        width = width or side
        rows = -(-len(texels) // width)
        full = np.zeros((rows * width, 4), dtype=np.uint8)
        full[: len(texels)] = texels
        Image.fromarray(full.reshape(rows, width, 4), "RGBA").save(os.path.join(folder, name), "WEBP", lossless=True)

    texels = lambda: rng.integers(0, 256, (n, 4), dtype=np.uint8)  # noqa: E731
    quats = texels()
    quats[:, 3] = rng.integers(252, 256, n)
    labels = np.zeros((n, 4), dtype=np.uint8)
    labels[:, 0] = rng.integers(0, 64, n)
    for name, data in (("means_l.webp", texels()), ("means_u.webp", texels()), ("quats.webp", quats),
                       ("scales.webp", texels()), ("sh0.webp", texels()), ("shN_labels.webp", labels)):  # fmt: skip
        save(name, data)
    save("shN_centroids.webp", rng.integers(0, 256, (64 * 3, 4), dtype=np.uint8), width=64 * 3)
    codebook = lambda lo, hi: sorted(float(v) for v in rng.uniform(lo, hi, 256))  # noqa: E731
    content = meta or {
        "version": 2,
        "count": n,
        "means": {"mins": [-1.0, -1.0, -1.0], "maxs": [1.0, 1.0, 1.0], "files": ["means_l.webp", "means_u.webp"]},
        "scales": {"codebook": codebook(-8, -2), "files": ["scales.webp"]},
        "quats": {"files": ["quats.webp"]},
        "sh0": {"codebook": codebook(-2, 2), "files": ["sh0.webp"]},
        "shN": {
            "count": 64,
            "bands": 1,
            "codebook": codebook(-1, 1),
            "files": ["shN_centroids.webp", "shN_labels.webp"],
        },
    }
    path = os.path.join(folder, "meta.json")
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(content, handle)
    return path


@functools.lru_cache(maxsize=None)
def sog_seed_meta() -> dict:
    """The meta.json contents :func:`sog_folder` writes (n = 20, seed 5)."""
    import json
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        with open(sog_folder(folder, n=20), encoding="utf-8") as handle:
            return json.load(handle)
