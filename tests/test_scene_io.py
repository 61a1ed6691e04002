"""Tests of warpcage.scene_io: PLY (binary / ASCII) and .splat readers and writers, dispatch, real files.

Malformed and edge-case files are built here byte by byte with an independent numpy writer (``ply_bytes``), so
the reader is never checked only against its own writer.
"""

from __future__ import annotations

import contextlib
import re
import warnings

import numpy as np
import pytest
from conftest import shared_file

import warpcage.usd_io
from warpcage import scene_io
from warpcage.errors import SceneFormatError, SplatDataError
from warpcage.scene_io import (
    OPACITY_LOGIT_LIMIT,
    SceneDataWarning,
    load_scene,
    read_ply,
    read_splat,
    save_scene,
    write_ply,
    write_splat,
)
from warpcage.splats import SH_C0, GaussianSplats

FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh")


# ============================================================================ helpers


def random_splats(rng: np.random.Generator, n: int, degree: int, extra: tuple[str, ...] = ()) -> GaussianSplats:
    """Splats with unit quaternions (in float32 to 1e-6) and values of widely varying magnitude."""
    k = (degree + 1) ** 2
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    means = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-6, 6, size=(n, 3))
    if n:
        means[0, 0] = -0.0
    return GaussianSplats(
        means,
        quats,
        rng.normal(size=(n, 3)) * 3.0,
        rng.normal(size=n) * 5.0,
        rng.normal(size=(n, k, 3)),
        {name: rng.normal(size=n) for name in extra},
    )


def inria_columns(rng: np.random.Generator, n: int, degree: int, *, normals: bool) -> dict[str, np.ndarray]:
    """Property name -> float32 column in the reference trainer's order; quaternion norms in [1.1, 2]."""
    names = ["x", "y", "z", *(("nx", "ny", "nz") if normals else ()), "f_dc_0", "f_dc_1", "f_dc_2",
             *(f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))), "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]  # fmt: skip
    columns = {name: rng.normal(size=n).astype(np.float32) for name in names}
    scale = rng.uniform(1.1, 2.0, size=n) / np.sqrt(sum(columns[f"rot_{i}"].astype(np.float64) ** 2 for i in range(4)))
    for i in range(4):
        columns[f"rot_{i}"] = (columns[f"rot_{i}"] * scale).astype(np.float32)
    return columns


def ply_bytes(
    vertex: dict[str, np.ndarray],
    *,
    fmt: str = "binary_little_endian",
    types: dict | None = None,
    before: tuple = (),
    after: tuple = (),
    comments: tuple = (),
    newline: str = "\n",
) -> bytes:
    """An independent PLY writer. ``before`` / ``after``: (header lines of an element, body bytes) pairs."""
    types = types or {}
    n = len(next(iter(vertex.values()))) if vertex else 0
    lines = ["ply", f"format {fmt} 1.0", *comments]
    for element_lines, _ in before:
        lines += element_lines
    lines.append(f"element vertex {n}")
    lines += [f"property {types.get(name, 'float')} {name}" for name in vertex]
    for element_lines, _ in after:
        lines += element_lines
    lines.append("end_header")
    head = (newline.join(lines) + newline).encode("ascii")
    if fmt == "ascii":
        rows = [" ".join(repr(float(vertex[name][i])) for name in vertex) for i in range(n)]
        body = "".join(row + "\n" for row in rows).encode("ascii")
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        codes = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "int": "i4"}
        dtype = np.dtype([(name, endian + codes[types.get(name, "float")]) for name in vertex])
        records = np.zeros(n, dtype=dtype)
        for name, column in vertex.items():
            records[name] = column
        body = records.tobytes()
    return head + b"".join(b for _, b in before) + body + b"".join(b for _, b in after)


def write_bytes(tmp_path, name: str, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def assert_splats_equal(a: GaussianSplats, b: GaussianSplats) -> None:
    for field in FIELDS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        assert getattr(a, field).dtype == np.float32
    assert list(a.extra) == list(b.extra)
    for name in a.extra:
        np.testing.assert_array_equal(a.extra[name], b.extra[name], err_msg=name)


@contextlib.contextmanager
def warnings_as_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


@contextlib.contextmanager
def raises_format_error(path, pattern: str):
    """Expect a SceneFormatError whose message names ``path`` and matches ``pattern``."""
    with pytest.raises(SceneFormatError, match=pattern) as info:
        yield info
    assert info.value.path == str(path)
    assert str(path) in str(info.value)


# ============================================================================ PLY round trips


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("normals", [True, False])
def test_ply_round_trip_is_bit_exact(tmp_path, rng, degree, binary, normals):
    splats = random_splats(rng, 7, degree, extra=("f_extra", "semantic_id") if degree % 2 else ())
    path = tmp_path / "scene.ply"
    write_ply(splats, path, binary=binary, normals=normals)
    back = read_ply(path)
    assert back.sh_degree == degree and len(back) == 7
    assert_splats_equal(back, splats)


@pytest.mark.parametrize("n", [0, 1])
@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_tiny_scenes(tmp_path, rng, n, binary):
    splats = random_splats(rng, n, 2, extra=("confidence",))
    write_ply(splats, tmp_path / "s.ply", binary=binary)
    back = read_ply(tmp_path / "s.ply")
    assert len(back) == n and back.sh_degree == 2
    assert_splats_equal(back, splats)


def test_write_ply_uses_the_inria_property_order_and_zero_normals(tmp_path, rng):
    splats = random_splats(rng, 4, 1, extra=("w_extra",))
    path = tmp_path / "s.ply"
    write_ply(splats, path)
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    names = re.findall(r"property float (\S+)", head.decode())
    expected = [
        "x",
        "y",
        "z",
        "nx",
        "ny",
        "nz",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        *(f"f_rest_{i}" for i in range(9)),
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
        "w_extra",
    ]
    assert names == expected
    assert b"format binary_little_endian 1.0" in head and b"element vertex 4" in head
    table = np.frombuffer(body, dtype="<f4").reshape(4, len(expected))
    np.testing.assert_array_equal(table[:, 3:6], 0.0)
    np.testing.assert_array_equal(table[:, 0:3], splats.means)
    # f_rest is channel-major: f_rest[c*(K-1) + j] = channel c of coefficient j+1.
    for c in range(3):
        for j in range(3):
            np.testing.assert_array_equal(table[:, 9 + c * 3 + j], splats.sh[:, 1 + j, c])
    np.testing.assert_array_equal(table[:, 18], splats.opacity_logits)
    np.testing.assert_array_equal(table[:, 22:26], splats.quats)
    np.testing.assert_array_equal(table[:, 26], splats.extra["w_extra"])


@pytest.mark.parametrize("degree", [1, 3])
@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_read_ply_places_sh_rest_channel_major(tmp_path, rng, degree, fmt):
    columns = inria_columns(rng, 5, degree, normals=True)
    path = write_bytes(tmp_path, "s.ply", ply_bytes(columns, fmt=fmt))
    splats = read_ply(path)
    k = (degree + 1) ** 2
    assert splats.sh.shape == (5, k, 3) and splats.extra == {}
    for c in range(3):
        np.testing.assert_array_equal(splats.sh[:, 0, c], columns[f"f_dc_{c}"])
        for j in range(k - 1):
            np.testing.assert_array_equal(splats.sh[:, 1 + j, c], columns[f"f_rest_{c * (k - 1) + j}"])
    np.testing.assert_array_equal(splats.means, np.stack([columns[a] for a in "xyz"], axis=1))
    np.testing.assert_array_equal(splats.opacity_logits, columns["opacity"])


def test_read_ply_converts_double_properties_and_keeps_float_extras(tmp_path, rng):
    columns = inria_columns(rng, 4, 0, normals=False)
    columns["x"] = rng.normal(size=4)  # float64 values
    columns["my_float"] = rng.normal(size=4).astype(np.float32)
    columns["label"] = np.array([1, 2, 3, 4])
    types = {"x": "double", "scale_1": "float64", "my_float": "float32", "label": "uchar"}
    path = write_bytes(tmp_path, "s.ply", ply_bytes(columns, types=types))
    with pytest.warns(SceneDataWarning, match=r"dropped non-float vertex properties \['label'\]"):
        splats = read_ply(path)
    np.testing.assert_array_equal(splats.means[:, 0], columns["x"].astype(np.float32))
    assert list(splats.extra) == ["my_float"]
    np.testing.assert_array_equal(splats.extra["my_float"], columns["my_float"])


def test_read_ply_property_order_in_file_does_not_matter(tmp_path, rng):
    columns = inria_columns(rng, 3, 1, normals=False)
    shuffled = dict(reversed(list(columns.items())))
    a = read_ply(write_bytes(tmp_path, "a.ply", ply_bytes(columns)))
    b = read_ply(write_bytes(tmp_path, "b.ply", ply_bytes(shuffled)))
    assert_splats_equal(a, b)


def test_read_ply_header_variants(tmp_path, rng):
    """CRLF line ends, comment / obj_info lines, a fixed-size element before and a list element after vertex."""
    columns = inria_columns(rng, 3, 0, normals=True)
    reference = read_ply(write_bytes(tmp_path, "plain.ply", ply_bytes(columns)))
    camera = np.arange(2 * 5, dtype="<f4").reshape(2, 5)
    before = ((["element camera 2", *(f"property float c{i}" for i in range(5))], camera.tobytes()),)
    faces = bytes([3]) + np.array([0, 1, 2], dtype="<i4").tobytes()
    after = ((["element face 1", "property list uchar int vertex_indices"], faces),)
    data = ply_bytes(
        columns,
        before=before,
        after=after,
        newline="\r\n",
        comments=("comment made by hand", "obj_info anything at all", "comment"),
    )
    assert_splats_equal(read_ply(write_bytes(tmp_path, "variant.ply", data)), reference)
    # ASCII: elements are one instance a line, so even list elements before the vertex are skipped.
    ascii_before = ((["element face 2", "property list uchar int vertex_indices"], b"3 0 1 2\n4 0 1 2 3\n"),)
    data = ply_bytes(columns, fmt="ascii", before=ascii_before, newline="\r\n")
    assert_splats_equal(read_ply(write_bytes(tmp_path, "variant_ascii.ply", data)), reference)


def test_read_ply_ignores_a_trailing_newline_but_warns_on_other_short_trailing_bytes(tmp_path, rng):
    data = ply_bytes(inria_columns(rng, 2, 0, normals=False))
    with warnings_as_errors():
        read_ply(write_bytes(tmp_path, "newline.ply", data + b"\n"))
    with pytest.warns(SceneDataWarning, match="ignored 3 trailing bytes"):
        read_ply(write_bytes(tmp_path, "junk.ply", data + b"abc"))


# ============================================================================ value rules


def test_unnormalised_quaternions_are_normalised_keeping_sign(tmp_path, rng):
    columns = inria_columns(rng, 6, 0, normals=False)
    columns["rot_0"][0] = -abs(columns["rot_0"][0])
    raw = np.stack([columns[f"rot_{i}"] for i in range(4)], axis=1).astype(np.float64)
    splats = read_ply(write_bytes(tmp_path, "q.ply", ply_bytes(columns)))
    assert np.all(np.abs(np.linalg.norm(raw, axis=1) - 1.0) > 0.05)
    np.testing.assert_allclose(np.linalg.norm(splats.quats.astype(np.float64), axis=1), 1.0, atol=2e-7)
    np.testing.assert_allclose(splats.quats, raw / np.linalg.norm(raw, axis=1, keepdims=True), rtol=0, atol=2e-7)
    assert splats.quats[0, 0] < 0.0
    splats.validate()


@pytest.mark.parametrize("bad_value", [0.0, np.nan, np.inf])
def test_zero_or_non_finite_quaternion_is_an_error(tmp_path, rng, bad_value):
    columns = inria_columns(rng, 6, 0, normals=False)
    for index in (2, 4):
        for i in range(4):
            columns[f"rot_{i}"][index] = 0.0
        columns["rot_1"][index] = bad_value
    path = write_bytes(tmp_path, "q.ply", ply_bytes(columns))
    with raises_format_error(path, r"2 quaternion\(s\) are zero or non-finite \(first at splat index 2\)"):
        read_ply(path)


def test_infinite_opacity_logits_are_clamped_with_a_counted_warning(tmp_path, rng):
    columns = inria_columns(rng, 8, 0, normals=False)
    columns["opacity"][[1, 3, 6]] = [np.inf, -np.inf, np.inf]
    columns["opacity"][0] = 35.0  # finite logits beyond the limit are kept as they are
    path = write_bytes(tmp_path, "o.ply", ply_bytes(columns))
    with pytest.warns(SceneDataWarning, match=r"clamped 3 infinite opacity logit\(s\).*first at index 1") as record:
        splats = read_ply(path)
    assert len(record) == 1 and str(path) in str(record[0].message)
    assert len(splats) == 8
    np.testing.assert_array_equal(
        splats.opacity_logits[[1, 3, 6]], [OPACITY_LOGIT_LIMIT, -OPACITY_LOGIT_LIMIT, OPACITY_LOGIT_LIMIT]
    )
    keep = [0, 2, 4, 5, 7]
    np.testing.assert_array_equal(splats.opacity_logits[keep], columns["opacity"][keep])
    assert 1.0 - splats.opacities[1] < 1e-8
    splats.validate()


def test_non_finite_splats_are_dropped_with_a_counted_warning(tmp_path, rng):
    columns = inria_columns(rng, 10, 1, normals=True)
    columns["marker"] = np.arange(10, dtype=np.float32)
    columns["x"][2] = np.nan
    columns["scale_1"][4] = np.inf
    columns["f_rest_7"][5] = -np.inf
    columns["opacity"][7] = np.nan
    columns["opacity"][8] = -np.inf
    columns["nx"][9] = np.nan  # ignored property: no effect
    path = write_bytes(tmp_path, "d.ply", ply_bytes(columns))
    with pytest.warns(SceneDataWarning) as record:
        splats = read_ply(path)
    messages = [str(w.message) for w in record]
    assert len(messages) == 2, messages
    assert f"{path}: dropped 4 of 10 splats" in messages[0] and "first at index 2" in messages[0]
    assert "clamped 1 infinite opacity" in messages[1] and "first at index 8" in messages[1]
    kept = [0, 1, 3, 6, 8, 9]
    assert len(splats) == 6
    np.testing.assert_array_equal(splats.extra["marker"], kept)
    np.testing.assert_array_equal(splats.means[:, 1], columns["y"][kept])
    assert splats.opacity_logits[4] == -OPACITY_LOGIT_LIMIT
    splats.validate()


# ============================================================================ malformed PLY files


def valid_ply(rng) -> bytes:
    return ply_bytes(inria_columns(rng, 4, 1, normals=True))


MALFORMED = {
    "empty": (lambda rng: b"", "empty file"),
    "not_ply": (lambda rng: b"solid cube\nfacet normal 0 0 1\n", "not a PLY file"),
    "no_end_header": (lambda rng: b"ply\nformat ascii 1.0\nelement vertex 0\n", "no end_header"),
    "no_format": (lambda rng: valid_ply(rng).replace(b"format binary_little_endian 1.0\n", b""), "no format line"),
    "bad_format": (
        lambda rng: valid_ply(rng).replace(b"binary_little_endian", b"binary_middle_endian"),
        "unsupported PLY format",
    ),
    "unknown_keyword": (
        lambda rng: valid_ply(rng).replace(b"element vertex", b"elephant vertex"),
        "unknown PLY header line",
    ),
    "bad_count": (
        lambda rng: valid_ply(rng).replace(b"element vertex 4", b"element vertex -4"),
        "bad PLY element line",
    ),
    "bad_type": (
        lambda rng: valid_ply(rng).replace(b"property float opacity", b"property half opacity"),
        "bad PLY property line",
    ),
    "truncated": (lambda rng: valid_ply(rng)[:-5], r"truncated: the header promises 4 vertices"),
    "count_too_small": (
        lambda rng: valid_ply(rng).replace(b"element vertex 4", b"element vertex 3"),
        r"bytes follow the data the header describes",
    ),
    "count_too_large": (lambda rng: valid_ply(rng).replace(b"element vertex 4", b"element vertex 5"), "truncated"),
    "no_vertex": (
        lambda rng: valid_ply(rng).replace(b"element vertex", b"element points"),
        "expected one 'vertex' element, found 0",
    ),
    "missing_required": (
        lambda rng: ply_bytes(
            {k: v for k, v in inria_columns(rng, 2, 0, normals=False).items() if k not in ("opacity", "rot_3")}
        ),
        "lacks required 3DGS properties: opacity rot_3",
    ),
    "integer_required": (
        lambda rng: ply_bytes(inria_columns(rng, 2, 0, normals=False), types={"scale_1": "int"}),
        "property scale_1 has type int, expected float",
    ),
    "integer_rest": (
        lambda rng: ply_bytes(inria_columns(rng, 2, 1, normals=False), types={"f_rest_3": "uchar"}),
        "property f_rest_3 has type uchar, expected float",
    ),
    "odd_rest_count": (
        lambda rng: ply_bytes(
            {**inria_columns(rng, 2, 0, normals=False), **{f"f_rest_{i}": np.zeros(2) for i in range(10)}}
        ),
        "10 f_rest_\\* properties",
    ),
    "gap_in_rest": (
        lambda rng: ply_bytes(
            {**inria_columns(rng, 2, 0, normals=False), **{f"f_rest_{i + 1}": np.zeros(2) for i in range(9)}}
        ),
        "expected\\s+f_rest_0",
    ),
    "duplicate_property": (
        lambda rng: valid_ply(rng).replace(b"property float nz", b"property float ny"),
        "property 'ny' twice",
    ),
    "property_before_element": (
        lambda rng: valid_ply(rng).replace(
            b"format binary_little_endian 1.0\n", b"format binary_little_endian 1.0\nproperty float q\n"
        ),
        "comes before any element",
    ),
    "list_in_vertex": (
        lambda rng: valid_ply(rng).replace(b"property float nz", b"property list uchar float nz"),
        "vertex element has list properties \\['nz'\\]",
    ),
    "list_element_before_vertex": (
        lambda rng: ply_bytes(
            inria_columns(rng, 2, 0, normals=False),
            before=((["element face 1", "property list uchar int vertex_indices"], bytes([3]) + bytes(12)),),
        ),
        "cannot skip element 'face' before 'vertex'",
    ),
    "truncated_later_element": (
        lambda rng: ply_bytes(
            inria_columns(rng, 2, 0, normals=False), after=((["element camera 2", "property double fov"], bytes(8)),)
        ),
        "truncated: the header describes",
    ),
    "ascii_short_row": (
        lambda rng: _edit_ascii_row(rng, lambda row: row.rsplit(b" ", 1)[0]),
        r"1 vertex row\(s\) have the wrong number of values; row 1 has 22, expected 23",
    ),
    "ascii_long_row": (lambda rng: _edit_ascii_row(rng, lambda row: row + b" 1.0"), "row 1 has 24, expected 23"),
    "ascii_not_a_number": (
        lambda rng: _edit_ascii_row(rng, lambda row: b"abc " + row.split(b" ", 1)[1]),
        "not a number",
    ),
    "ascii_truncated": (
        lambda rng: ply_bytes(inria_columns(rng, 3, 1, normals=False), fmt="ascii").rsplit(b"\n", 2)[0] + b"\n",
        "promises 3 element lines, the file has 2",
    ),
    "ascii_extra_rows": (
        lambda rng: ply_bytes(inria_columns(rng, 3, 1, normals=False), fmt="ascii") + b"1 2 3\n",
        "1 non-empty lines follow",
    ),
}


def _edit_ascii_row(rng, edit) -> bytes:
    lines = ply_bytes(inria_columns(rng, 3, 1, normals=False), fmt="ascii").split(b"\n")
    row = lines.index(b"end_header") + 2
    lines[row] = edit(lines[row])
    return b"\n".join(lines)


@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_ply_files_raise_scene_format_error_naming_the_file(tmp_path, rng, kind):
    make, pattern = MALFORMED[kind]
    path = write_bytes(tmp_path, f"{kind}.ply", make(rng))
    with raises_format_error(path, pattern):
        read_ply(path)


def test_missing_file_is_a_scene_format_error(tmp_path):
    path = tmp_path / "nope.ply"
    with raises_format_error(path, "cannot open"):
        read_ply(path)
    with raises_format_error(tmp_path / "nope.splat", "cannot open"):
        read_splat(tmp_path / "nope.splat")


def test_write_ply_rejects_bad_extra_names_and_non_splats(tmp_path, rng):
    splats = random_splats(rng, 2, 1)
    for name in ("opacity", "f_rest_99", "nx", "two words", ""):
        bad = GaussianSplats(
            splats.means, splats.quats, splats.log_scales, splats.opacity_logits, splats.sh, {name: np.zeros(2)}
        )
        with pytest.raises(SplatDataError, match="extra property name"):
            write_ply(bad, tmp_path / "bad.ply")
    with pytest.raises(SplatDataError, match="needs GaussianSplats"):
        write_ply({"means": splats.means}, tmp_path / "bad.ply")
    assert not (tmp_path / "bad.ply").exists()


# ============================================================================ atomic writes


class _FailingHandle:
    """Writes the first half of whatever it is given, then raises, like a disk filling up mid-write."""

    def __init__(self, handle):
        self._handle = handle

    def write(self, data):
        self._handle.write(data[: len(data) // 2])
        raise OSError("disk full (simulated)")


@pytest.mark.parametrize("writer", ["ply_binary", "ply_ascii", "splat"])
@pytest.mark.filterwarnings("ignore::warpcage.scene_io.SceneDataWarning")  # .splat clips the random DC colours
def test_a_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, rng, monkeypatch, writer):
    real = scene_io.atomic_output

    @contextlib.contextmanager
    def failing_output(path, mode="wb"):
        with real(path, mode) as handle:
            yield _FailingHandle(handle)

    monkeypatch.setattr(scene_io, "atomic_output", failing_output)
    splats = random_splats(rng, 50, 0)
    write = {
        "ply_binary": lambda p: write_ply(splats, p),
        "ply_ascii": lambda p: write_ply(splats, p, binary=False),
        "splat": lambda p: write_splat(splats, p),
    }[writer]
    fresh, existing = tmp_path / "fresh.out", tmp_path / "existing.out"
    existing.write_bytes(b"old content")
    for path in (fresh, existing):
        with pytest.raises(OSError):
            write(path)
    assert not fresh.exists()
    assert existing.read_bytes() == b"old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.out"]  # no temporary left behind


# ============================================================================ .splat


def test_splat_round_trip_within_quantisation(tmp_path, rng):
    n = 200
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    rgb = rng.uniform(0.0, 1.0, size=(n, 3))
    opacity = rng.uniform(0.01, 0.99, size=n)
    splats = GaussianSplats(
        rng.normal(size=(n, 3)) * 5.0,
        quats,
        rng.normal(size=(n, 3)),
        np.log(opacity / (1.0 - opacity)),
        ((rgb - 0.5) / SH_C0)[:, None, :],
    )
    path = tmp_path / "s.splat"
    write_splat(splats, path)
    assert path.stat().st_size == 32 * n
    back = read_splat(path)
    assert len(back) == n and back.sh_degree == 0 and back.extra == {}
    np.testing.assert_array_equal(back.means, splats.means)  # float32 exact
    np.testing.assert_allclose(back.log_scales, splats.log_scales, rtol=0, atol=1e-6)
    dc_step = 1.0 / 255.0 / SH_C0
    dc_error = np.abs(back.sh[:, 0] - splats.sh[:, 0])
    assert dc_error.max() <= 0.5 * dc_step + 1e-6
    assert dc_error.max() > 0.1 * dc_step  # the quantisation is real, so the bound above is the one that binds
    assert np.abs(back.opacities - splats.opacities).max() <= 0.5 / 255.0 + 1e-6
    np.testing.assert_allclose(np.linalg.norm(back.quats.astype(np.float64), axis=1), 1.0, atol=1e-6)
    sign = np.sign(np.sum(back.quats * splats.quats, axis=1))[:, None]
    assert np.abs(back.quats * sign - splats.quats).max() < 2.0 / 128.0
    back.validate()


def test_splat_record_layout_matches_antimatter15(tmp_path):
    splats = GaussianSplats(
        [[1.0, -2.0, 3.5]],
        [[1.0, 0.0, 0.0, 0.0]],
        np.log([[0.5, 1.0, 2.0]]),
        [0.0],
        np.array([[[0.0, 0.5 / SH_C0, -0.5 / SH_C0]]]),
    )
    path = tmp_path / "one.splat"
    write_splat(splats, path)
    data = path.read_bytes()
    assert len(data) == 32
    np.testing.assert_array_equal(np.frombuffer(data[:12], "<f4"), [1.0, -2.0, 3.5])
    np.testing.assert_allclose(np.frombuffer(data[12:24], "<f4"), [0.5, 1.0, 2.0], rtol=1e-6)
    assert list(data[24:28]) == [128, 255, 0, 128]  # rgb 0.5, 1, 0; alpha sigmoid(0) = 0.5
    assert list(data[28:32]) == [255, 128, 128, 128]  # w = 1 clipped to 255, w first


def test_read_splat_clamps_alpha_and_zero_scales_and_checks_quaternions(tmp_path):
    record = np.zeros(3, dtype=scene_io._SPLAT_RECORD)
    record["rot"] = [[200, 128, 128, 128], [128, 200, 128, 128], [128, 128, 128, 60]]
    record["rgba"][:, 3] = [0, 255, 128]
    record["scale"] = [[0.0, 1.0, 2.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    path = write_bytes(tmp_path, "c.splat", record.tobytes())
    splats = read_splat(path)
    assert np.all(np.isfinite(splats.opacity_logits))
    np.testing.assert_allclose(splats.opacities[:2], [0.5 / 255, 1 - 0.5 / 255], rtol=1e-5)
    np.testing.assert_allclose(splats.scales[0, 0], 1e-30, rtol=1e-5)
    np.testing.assert_allclose(splats.quats, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, -1]], atol=0)
    record["rot"][1] = 128
    zero = write_bytes(tmp_path, "z.splat", record.tobytes())
    with raises_format_error(zero, r"1 quaternion\(s\) are zero.*index 1"):
        read_splat(zero)


def test_read_splat_drops_negative_or_non_finite_scales(tmp_path):
    record = np.zeros(4, dtype=scene_io._SPLAT_RECORD)
    record["rot"][:, 0] = 255
    record["scale"] = 1.0
    record["scale"][1, 2] = -1.0
    record["position"][3, 0] = np.nan
    record["position"][:, 1] = np.arange(4)
    path = write_bytes(tmp_path, "neg.splat", record.tobytes())
    with pytest.warns(SceneDataWarning, match="dropped 2 of 4 splats.*first at index 1"):
        splats = read_splat(path)
    np.testing.assert_array_equal(splats.means[:, 1], [0, 2])


def test_splat_size_errors_and_empty_file(tmp_path):
    bad = write_bytes(tmp_path, "bad.splat", bytes(33))
    with raises_format_error(bad, "file size 33 is not a multiple of 32"):
        read_splat(bad)
    empty = read_splat(write_bytes(tmp_path, "empty.splat", b""))
    assert len(empty) == 0 and empty.sh_degree == 0


def test_write_splat_warns_about_lost_data_and_rejects_unencodable_values(tmp_path, rng):
    splats = random_splats(rng, 3, 2, extra=("e",))
    with pytest.warns(SceneDataWarning, match=r"cannot store SH degree 2 \(kept degree 0\) and extra properties"):
        write_splat(splats, tmp_path / "lossy.splat")
    assert len(read_splat(tmp_path / "lossy.splat")) == 3
    bad = splats.with_sh_degree(0)
    bad.extra = {}
    bad.sh[1, 0, 2] = np.nan
    with raises_format_error(
        tmp_path / "nan.splat",
        r"cannot store 1 splat\(s\) with non-finite DC colour "
        r"\(first at index 1\); nothing was written",
    ):
        write_splat(bad, tmp_path / "nan.splat")
    assert not (tmp_path / "nan.splat").exists()


# ============================================================================ dispatch


@pytest.mark.filterwarnings("ignore::warpcage.scene_io.SceneDataWarning")  # .splat clips the random DC colours
def test_load_and_save_scene_dispatch_on_extension(tmp_path, rng, monkeypatch):
    splats = random_splats(rng, 5, 1, extra=("e",))
    save_scene(splats, tmp_path / "a.PLY")
    assert_splats_equal(load_scene(tmp_path / "a.PLY"), splats)
    assert (tmp_path / "a.PLY").read_bytes().startswith(b"ply\nformat binary_little_endian")
    degree0 = splats.with_sh_degree(0)
    degree0.extra = {}
    save_scene(degree0, str(tmp_path / "a.splat"))
    assert (tmp_path / "a.splat").stat().st_size == 5 * 32
    np.testing.assert_array_equal(load_scene(tmp_path / "a.splat").means, splats.means)

    calls = []
    monkeypatch.setattr(
        warpcage.usd_io,
        "read_usd_splats",
        lambda p, confine=None: calls.append(("read", p, confine)) or splats,
        raising=False,
    )
    monkeypatch.setattr(
        warpcage.usd_io, "write_usd_splats", lambda s, p, **options: calls.append(("write", p)), raising=False
    )
    for ext in (".usd", ".usda", ".usdc", ".USDZ"):
        path = tmp_path / f"scene{ext}"
        path.write_bytes(b"")  # load_scene checks that the file exists before handing it to the USD reader
        assert load_scene(path) is splats
        save_scene(splats, path)
    assert [c[0] for c in calls] == ["read", "write"] * 4
    assert calls[0][2] is None
    assert calls[-1][1] == str(tmp_path / "scene.USDZ")
    assert load_scene(tmp_path / "scene.usda", confine=tmp_path) is splats
    assert calls[-1] == ("read", str(tmp_path / "scene.usda"), tmp_path)  # the confinement reaches the USD reader


@pytest.mark.parametrize("name", ["scene.obj", "scene", "scene.ply.gz"])
def test_unknown_scene_extension_lists_supported_ones(tmp_path, rng, name):
    path = tmp_path / name
    supported = r"\.ply, \.splat, \.spz, \.json, \.usd, \.usda, \.usdc, \.usdz"
    with raises_format_error(path, r"unknown scene file extension.*" + supported):
        load_scene(path)
    with raises_format_error(path, "unknown scene file extension"):
        save_scene(random_splats(rng, 1, 0), path)
    assert not path.exists()


# ============================================================================ real files


def _raw_ply_table(path) -> tuple[list[str], np.ndarray]:
    """Independent parse of a binary little-endian all-float PLY with one element: (names, table [N, P])."""
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    head = head.decode()
    assert "format binary_little_endian 1.0" in head
    n = int(re.search(r"element vertex (\d+)", head).group(1))
    names = re.findall(r"property float (\S+)", head)
    return names, np.frombuffer(body[: n * 4 * len(names)], "<f4").reshape(n, len(names))


def test_real_fox_scene(tmp_path):
    path = shared_file("fox_cc0.ply")
    names, table = _raw_ply_table(path)
    with pytest.warns(SceneDataWarning, match=r"clamped 37 infinite opacity logit") as record:
        splats = read_ply(path)
    assert len(record) == 1
    assert len(splats) == 50_000 and splats.sh_degree == 0 and splats.extra == {}
    col = {name: table[:, i] for i, name in enumerate(names)}
    assert int(np.isposinf(col["opacity"]).sum()) == 37
    np.testing.assert_array_equal(splats.means, np.stack([col[a] for a in "xyz"], axis=1))
    np.testing.assert_array_equal(splats.sh[:, 0], np.stack([col[f"f_dc_{c}"] for c in range(3)], axis=1))
    np.testing.assert_array_equal(splats.log_scales, np.stack([col[f"scale_{i}"] for i in range(3)], axis=1))
    finite = np.isfinite(col["opacity"])
    np.testing.assert_array_equal(splats.opacity_logits[finite], col["opacity"][finite])
    np.testing.assert_array_equal(splats.opacity_logits[~finite], OPACITY_LOGIT_LIMIT)
    raw_q = np.stack([col[f"rot_{i}"] for i in range(4)], axis=1).astype(np.float64)
    np.testing.assert_allclose(splats.quats, raw_q / np.linalg.norm(raw_q, axis=1, keepdims=True), atol=3e-7)
    splats.validate()
    # Written back (with normals, as the trainer does) and re-read: identical.
    write_ply(splats, tmp_path / "fox.ply")
    assert_splats_equal(read_ply(tmp_path / "fox.ply"), splats)


def test_real_three_points_sh3_scene():
    path = shared_file("three_points_sh3.ply")
    names, table = _raw_ply_table(path)
    assert len(names) == 62 and names[3:6] == ["nx", "ny", "nz"]
    splats = read_ply(path)
    assert len(splats) == 3 and splats.sh_degree == 3 and splats.extra == {}
    rest = table[:, 9:54]
    for c in range(3):
        np.testing.assert_array_equal(splats.sh[:, 0, c], table[:, 6 + c])
        for j in range(15):
            np.testing.assert_array_equal(splats.sh[:, 1 + j, c], rest[:, c * 15 + j])
    raw_q = table[:, 58:62].astype(np.float64)
    norms = np.linalg.norm(raw_q, axis=1)
    assert np.all(np.abs(norms - 1.0) > 1e-3)  # the file's quaternions really are unnormalised
    np.testing.assert_allclose(splats.quats, raw_q / norms[:, None], rtol=0, atol=2e-7)
    np.testing.assert_array_equal(splats.opacity_logits, table[:, 54])
    np.testing.assert_array_equal(splats.log_scales, table[:, 55:58])
