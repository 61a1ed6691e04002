"""Trust (issue 10) for scene files, cage files and cage building: bounded sizes, strict parsing, one-line errors
naming the file, confinement, no silent loss.

Hostile files are built byte by byte here. Every rejection is checked for its class (a ``WarpcageError``
subclass), its message (one line, naming the file) and, for absurd declared sizes, for bounded memory
(``tracemalloc`` traces numpy's allocations too).
"""

from __future__ import annotations

import contextlib
import os
import tracemalloc
import warnings

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warpcage.cage import MIN_INSIDE_FRACTION, Cage
from warpcage.cage_build import build_cage
from warpcage.errors import (
    CageError,
    ConfinementError,
    LimitError,
    SceneFormatError,
    SplatDataError,
    WarpcageError,
    WarpcageWarning,
)
from warpcage.limits import limits_overridden
from warpcage.mesh_splats import load_mesh, splats_from_mesh
from warpcage.rotation import matrix_to_quat_wxyz
from warpcage.scene_io import SceneDataWarning, load_scene, read_ply, read_splat, save_scene, write_ply, write_splat
from warpcage.splats import SH_C0, GaussianSplats

_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]  # fmt: skip
_MiB = 1 << 20


# ============================================================================ helpers


def ply_header(count, names=_REQUIRED, *, fmt: str = "binary_little_endian", extra_lines: tuple = ()) -> bytes:
    """A 3DGS PLY header with float properties ``names``; ``count`` is written as given (str or int)."""
    lines = ["ply", f"format {fmt} 1.0", *extra_lines, f"element vertex {count}",
             *(f"property float {name}" for name in names), "end_header"]  # fmt: skip
    return ("\n".join(lines) + "\n").encode("utf-8")


def ply_rows(n: int, names=_REQUIRED) -> np.ndarray:
    """n valid rows (identity quaternion, unit-ish values) in the order of ``names``, float32."""
    rows = np.zeros((n, len(names)), dtype="<f4")
    rows[:, names.index("rot_0")] = 1.0
    rows[:, names.index("x")] = np.arange(n)
    return rows


def write(tmp_path, name: str, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


@contextlib.contextmanager
def one_line_error(cls, path, pattern: str | None = None, *, max_bytes: int | None = None):
    """Expect ``cls`` (a WarpcageError) with a one-line message naming ``path``; optionally bound the peak traced
    memory of the block."""
    if max_bytes is not None:
        tracemalloc.start()
    try:
        with pytest.raises(cls, match=pattern) as info:
            yield info
    finally:
        if max_bytes is not None:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    message = str(info.value)
    assert isinstance(info.value, WarpcageError)
    assert "\n" not in message and len(message) < 400, message
    assert info.value.path == str(path) and message.startswith(f"{path}: "), message
    if max_bytes is not None:
        assert peak < max_bytes, f"peak traced memory {peak / _MiB:.1f} MiB"


def disc_splats(n: int, rng) -> GaussianSplats:
    """n flat discs on a unit sphere (a scene the cage builder handles in well under a second)."""
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(helper, normals)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    frames = np.stack([t1, np.cross(normals, t1), normals], axis=2)
    radius = np.sqrt(4.0 * np.pi / n)
    return GaussianSplats(
        normals,
        matrix_to_quat_wxyz(frames),
        np.log(np.tile([radius, radius, radius / 10], (n, 1))),
        np.full(n, 2.0),
        np.zeros((n, 1, 3)),
    )


def cube_cage(half: float = 1.0) -> Cage:
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * half
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
    return Cage(v, f)


# ============================================================================ PLY headers


HOSTILE_PLY = {
    # non-ASCII digits: str.isdigit() accepts them and int() reads '\u0661' as 1
    "arabic_indic_count": (ply_header("\u0661") + ply_rows(1).tobytes(), SceneFormatError, "not printable ASCII"),
    "superscript_count": (ply_header("\u00b2") + ply_rows(1).tobytes(), SceneFormatError, "not printable ASCII"),
    "fullwidth_count": (ply_header("\uff11") + ply_rows(1).tobytes(), SceneFormatError, "not printable ASCII"),
    "count_with_40_digits": (ply_header("9" * 40) + ply_rows(1).tobytes(), SceneFormatError, "count of 40 digits"),
    "negative_count": (ply_header(-1), SceneFormatError, "bad PLY element line"),
    "non_utf8_property_name": (
        ply_header(1).replace(b"float z\n", b"float z\xff\xfe\n"),
        SceneFormatError,
        r"line \d+ holds bytes that are not printable ASCII",
    ),
    "nul_in_header": (ply_header(1).replace(b"float z\n", b"float z\x00\n"), SceneFormatError, "not printable"),
    "unknown_type": (ply_header(1).replace(b"float opacity", b"half opacity"), SceneFormatError, "unknown type 'half'"),
    "unknown_list_type": (
        ply_header(1).replace(b"float opacity", b"list uchar quad opacity"),
        SceneFormatError,
        "unknown type 'quad'",
    ),
    "list_in_vertex": (
        ply_header(1).replace(b"float opacity", b"list uchar float opacity"),
        SceneFormatError,
        "list properties",
    ),
    "f_rest_0_next_to_f_rest_00": (
        ply_header(1, _REQUIRED + [f"f_rest_{i}" for i in range(9)] + ["f_rest_00"]),
        SceneFormatError,
        r"'f_rest_00' is ambiguous.*exists too",
    ),
    "zero_padded_rest": (
        ply_header(1, _REQUIRED + [f"f_rest_{i:02d}" for i in range(9)]),
        SceneFormatError,
        "'f_rest_00' is ambiguous",
    ),
    "zero_padded_scale": (ply_header(1, _REQUIRED + ["scale_01"]), SceneFormatError, "'scale_01' is ambiguous"),
    "scale_0_twice": (ply_header(1, _REQUIRED + ["scale_0"]), SceneFormatError, "property 'scale_0' twice"),
    "vertex_element_twice": (
        ply_header(1).replace(b"end_header", b"element vertex 1\nproperty float x\nend_header"),
        SceneFormatError,
        "element 'vertex' twice",
    ),
    "header_line_without_end": (b"ply\nformat ascii 1.0\nelement vertex 1", SceneFormatError, "no end_header"),
    "no_end_header_in_64_KiB": (
        b"ply\nformat ascii 1.0\n" + b"comment padding padding\n" * 4000,
        SceneFormatError,
        "no end_header line in its first 65536 bytes",
    ),
    "one_endless_header_line": (
        b"ply\nformat ascii 1.0\ncomment " + b"x" * 200_000 + b"\nend_header\n",
        SceneFormatError,
        "first 65536 bytes",
    ),
    "above_max_splats": (ply_header(50_000_001) + ply_rows(1).tobytes(), LimitError, "max_splats=50,000,000"),
    "far_above_max_splats": (ply_header(10**17) + ply_rows(1).tobytes(), LimitError, "max_splats"),
    # within the limit, but the binary data cannot hold it: refused before anything is allocated
    "count_beyond_file_size": (
        ply_header(40_000_000) + ply_rows(2).tobytes(),
        SceneFormatError,
        "truncated: the header promises 40000000 vertices",
    ),
    "ascii_count_beyond_lines": (
        ply_header(40_000_000, fmt="ascii") + b"0 " * 13 + b"1\n",
        SceneFormatError,
        "truncated: the header promises 40000000 element lines",
    ),
    "ascii_huge_token": (
        ply_header(2, fmt="ascii") + b"0 " * 13 + b"1\n" + b"1" * 2_000_000 + b" 0" * 13 + b"\n",
        SceneFormatError,
        "2000000 characters long",
    ),
    "ascii_non_ascii_digit": (
        ply_header(1, fmt="ascii") + "\u0663 ".encode() + b"0 " * 12 + b"1\n",
        SceneFormatError,
        "not a number",
    ),
    "ascii_underscore_number": (
        ply_header(1, fmt="ascii") + b"1_000 " + b"0 " * 12 + b"1\n",
        SceneFormatError,
        "not a number",
    ),
}


@pytest.mark.parametrize("kind", sorted(HOSTILE_PLY))
def test_hostile_ply_files_give_one_line_errors_with_bounded_memory(tmp_path, kind):
    data, cls, pattern = HOSTILE_PLY[kind]
    path = write(tmp_path, f"{kind}.ply", data)
    with one_line_error(cls, path, pattern, max_bytes=48 * _MiB):
        read_ply(path)
    with pytest.raises(cls):
        load_scene(path)


def test_comments_may_hold_any_bytes_and_the_header_limit_is_64_KiB(tmp_path):
    comments = ("comment caf\u00e9 made by \u00c5ngstr\u00f6m", "obj_info \u2603")
    path = write(tmp_path, "ok.ply", ply_header(3, extra_lines=comments) + ply_rows(3).tobytes())
    np.testing.assert_array_equal(read_ply(path).means[:, 0], [0, 1, 2])
    latin1 = write(
        tmp_path,
        "latin1.ply",
        ply_header(1).replace(b"end_header", b"comment \xe9t\xe9\nend_header") + ply_rows(1).tobytes(),
    )
    assert len(read_ply(latin1)) == 1
    padding = tuple("comment " + "p" * 70 for _ in range(800))  # ~62 KiB of comments: still allowed
    big = write(tmp_path, "big.ply", ply_header(1, extra_lines=padding) + ply_rows(1).tobytes())
    assert len(read_ply(big)) == 1


def test_doubles_beyond_float32_are_dropped_by_the_rule_without_numpy_warnings(tmp_path):
    names = _REQUIRED
    body = (
        " ".join(["1e300"] + ["0"] * 9 + ["1", "0", "0", "0"])
        + "\n"
        + " ".join(["0"] * 10 + ["1", "0", "0", "0"])
        + "\n"
    ).encode()
    header = ply_header(2, names, fmt="ascii").replace(b"property float x", b"property double x")
    path = write(tmp_path, "wide.ply", header + body)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        splats = read_ply(path)
    assert len(splats) == 1
    assert [type(w.message) for w in caught] == [SceneDataWarning], [str(w.message) for w in caught]
    assert str(caught[0].message).startswith(f"{path}: dropped 1 of 2 splats")


# ============================================================================ warnings


def test_scene_data_warnings_are_project_warnings_naming_the_file(tmp_path):
    assert issubclass(SceneDataWarning, WarpcageWarning) and issubclass(SceneDataWarning, UserWarning)
    rows = ply_rows(3)
    rows[1, _REQUIRED.index("opacity")] = np.inf
    path = write(tmp_path, "w.ply", ply_header(3) + rows.tobytes())
    with pytest.warns(SceneDataWarning) as record:
        read_ply(path)
    (warning,) = record
    assert warning.message.path == str(path)
    assert str(warning.message) == f"{path}: {warning.message.reason}" and "\n" not in str(warning.message)


# ============================================================================ empty scenes


def test_an_empty_scene_is_an_error_for_load_scene_but_readable_by_the_readers(tmp_path):
    empty_ply = write(tmp_path, "empty.ply", ply_header(0))
    assert len(read_ply(empty_ply)) == 0
    with one_line_error(SceneFormatError, empty_ply, "holds no splats"):
        load_scene(empty_ply)
    empty_splat = write(tmp_path, "empty.splat", b"")
    assert len(read_splat(empty_splat)) == 0
    with one_line_error(SceneFormatError, empty_splat, "holds no splats"):
        load_scene(empty_splat)
    rows = ply_rows(2)
    rows[:, 0] = np.nan
    all_dropped = write(tmp_path, "dropped.ply", ply_header(2) + rows.tobytes())
    with pytest.warns(SceneDataWarning, match="dropped 2 of 2"):
        with one_line_error(SceneFormatError, all_dropped, "every splat was dropped"):
            load_scene(all_dropped)


# ============================================================================ .splat


def test_splat_record_count_is_bounded_from_the_file_size(tmp_path):
    path = write(tmp_path, "three.splat", bytes(3 * 32))
    with limits_overridden(max_splats=2):
        with one_line_error(LimitError, path, "max_splats=2"):
            read_splat(path)
    with one_line_error(SceneFormatError, write(tmp_path, "odd.splat", bytes(65)), "not a multiple of 32"):
        read_splat(tmp_path / "odd.splat")


def _splats(n=4, **changes) -> GaussianSplats:
    arrays = dict(
        means=np.zeros((n, 3)),
        quats=np.tile([1.0, 0, 0, 0], (n, 1)),
        log_scales=np.full((n, 3), -2.0),
        opacity_logits=np.zeros(n),
        sh=np.zeros((n, 1, 3)),
    )
    for name, (index, value) in changes.items():
        arrays[name][index] = value
    return GaussianSplats(**arrays)


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"means": ((2, 0), np.nan)}, "non-finite position"),
        ({"means": ((1, 2), np.inf)}, "non-finite position"),
        ({"log_scales": ((2, 1), np.inf)}, "non-finite log scale"),
        ({"log_scales": ((1, 0), 100.0)}, "scale above float32's largest value"),
        ({"log_scales": ((1, 2), -200.0)}, "scale below float32's smallest positive value"),
        ({"opacity_logits": (3, np.nan)}, "NaN opacity"),
        ({"sh": ((1, 0, 1), np.inf)}, "non-finite DC colour"),
    ],
)
def test_write_splat_refuses_values_it_cannot_hold_before_writing(tmp_path, change, reason):
    target = tmp_path / "out.splat"
    target.write_bytes(b"previous")
    splats = _splats(**change)
    index = next(iter(change.values()))[0]
    first = index if isinstance(index, int) else index[0]
    with one_line_error(
        SceneFormatError,
        target,
        rf"cannot store 1 splat\(s\) with {reason}.*first at index "
        rf"{first}\); nothing was written",
    ):
        save_scene(splats, target)
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.splat"]


def test_write_splat_keeps_visibility_and_warns_about_inherent_loss(tmp_path):
    logits = np.log(np.array([1e-6, 0.3 / 255, 0.5, 1 - 1e-7]) / (1 - np.array([1e-6, 0.3 / 255, 0.5, 1 - 1e-7])))
    splats = GaussianSplats(
        np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)), np.full((4, 3), -88.0), logits, np.zeros((4, 4, 3))
    )
    path = tmp_path / "a.splat"
    with pytest.warns(SceneDataWarning, match=r"cannot store SH degree 1 \(kept degree 0\)") as record:
        write_splat(splats, path)
    assert all(w.message.path == str(path) for w in record)
    back = read_splat(path)
    assert np.all(np.abs(back.opacities - splats.opacities) <= 0.5 / 255 + 1e-7)
    np.testing.assert_allclose(back.log_scales, -88.0, atol=1e-5)  # tiny but representable scales survive
    bright = GaussianSplats(
        np.zeros((2, 3)),
        np.tile([1.0, 0, 0, 0], (2, 1)),
        np.zeros((2, 3)),
        np.zeros(2),
        np.array([[[0.0, 0.0, 0.0]], [[3.0 / SH_C0, 0.0, 0.0]]]),
    )
    with pytest.warns(SceneDataWarning, match=r"DC colours outside \[0, 1\] of 1 splat\(s\) \(clipped\)"):
        write_splat(bright, tmp_path / "bright.splat")


# ============================================================================ load_scene paths


def test_load_scene_paths_give_one_line_errors(tmp_path):
    good = tmp_path / "good.ply"
    write_ply(_splats(2), good)
    (tmp_path / "folder.ply").mkdir()
    with one_line_error(SceneFormatError, tmp_path / "folder.ply", "is a folder"):
        load_scene(tmp_path / "folder.ply")
    (tmp_path / "folder.usda").mkdir()
    with one_line_error(SceneFormatError, tmp_path / "folder.usda", "is a folder"):
        load_scene(tmp_path / "folder.usda")
    for name in ("missing.ply", "missing.splat", "missing.usdc"):
        with one_line_error(SceneFormatError, tmp_path / name, "No such file"):
            load_scene(tmp_path / name)
    with one_line_error(SceneFormatError, tmp_path / "scene.obj", "unknown scene file extension"):
        load_scene(tmp_path / "scene.obj")
    for bad in (None, 5, "", "a\0b.ply"):
        with pytest.raises(SceneFormatError):
            load_scene(bad)
    fifo = tmp_path / "pipe.splat"
    os.mkfifo(fifo)
    with one_line_error(SceneFormatError, fifo, "not a regular file"):
        load_scene(fifo)  # never blocks waiting for a writer
    assert len(load_scene(good)) == 2


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_scene_file(tmp_path):
    path = tmp_path / "locked.ply"
    write_ply(_splats(2), path)
    path.chmod(0)
    with one_line_error(SceneFormatError, path, "cannot open: Permission denied"):
        load_scene(path)


def test_load_scene_confinement(tmp_path):
    inside, outside = tmp_path / "project", tmp_path / "elsewhere"
    inside.mkdir()
    outside.mkdir()
    write_ply(_splats(2), outside / "secret.ply")
    write_ply(_splats(3), inside / "scene.ply")
    (inside / "link.ply").symlink_to(outside / "secret.ply")
    assert len(load_scene(inside / "scene.ply", confine=inside)) == 3
    for path in (outside / "secret.ply", inside / "link.ply", inside / ".." / "elsewhere" / "secret.ply"):
        with pytest.raises(ConfinementError, match="outside the confined folder") as info:
            load_scene(path, confine=inside)
        assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert len(load_scene(inside / "link.ply")) == 2  # not confined: symlinks are followed as usual


def test_usd_scenes_and_cages_are_confined_too(tmp_path):
    project, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    project.mkdir()
    elsewhere.mkdir()
    save_scene(_splats(3), project / "scene.usda")
    save_scene(_splats(2), elsewhere / "other.usda")
    assert len(load_scene(project / "scene.usda", confine=project)) == 3
    with pytest.raises(ConfinementError):
        load_scene(elsewhere / "other.usda", confine=project)
    from warpcage.usd_io import add_usd_cage, create_usd_stage, save_usd_stage

    stage = create_usd_stage()
    add_usd_cage(stage, cube_cage(), "/Scene/Cage")
    save_usd_stage(stage, elsewhere / "cage.usda")
    assert Cage.load(elsewhere / "cage.usda").source_path == str(elsewhere / "cage.usda")
    with pytest.raises(ConfinementError):
        Cage.load(elsewhere / "cage.usda", confine=project)
    with one_line_error(CageError, elsewhere / "other.usda"):  # a stage without a cage mesh
        Cage.load(elsewhere / "other.usda")


# ============================================================================ cage files


def _obj(vertices: str, faces: str) -> bytes:
    return (vertices + faces).encode("utf-8")


_TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
HOSTILE_CAGES = {
    "arabic_digit.obj": (_obj("v \u0661 0 0\n" + _TRI, "f 1 2 3\n"), CageError, "is not a number"),
    "arabic_index.obj": (_obj(_TRI, "f 1 2 \u0663\n"), CageError, "is not an integer"),
    "underscore.obj": (_obj("v 1_0 0 0\n" + _TRI, "f 1 2 3\n"), CageError, "is not a number"),
    "nan.obj": (_obj("v nan 0 0\n" + _TRI, "f 1 2 3\n"), CageError, "line 1: coordinate 'nan' is not finite"),
    "overflow.obj": (_obj("v 1e999 0 0\n" + _TRI, "f 1 2 3\n"), CageError, "'1e999' is not finite"),
    "index_zero.obj": (_obj(_TRI, "f 0 1 2\n"), CageError, "line 5: face corner 0 names no vertex"),
    "index_too_large.obj": (_obj(_TRI, "f 1 2 9\n"), CageError, "face corner 9 names no vertex"),
    "negative_too_far.obj": (_obj(_TRI, "f -1 -2 -5\n"), CageError, "face corner -5 names no vertex"),
    "fraction_index.obj": (_obj(_TRI, "f 1 2 3.5\n"), CageError, "'3.5' is not an integer"),
    "huge_index.obj": (_obj(_TRI, "f 1 2 " + "9" * 30 + "\n"), CageError, "is not an integer"),
    "two_corners.obj": (_obj(_TRI, "f 1 2\n"), CageError, "at least 3 vertices"),
    "no_faces.obj": (_obj(_TRI, ""), CageError, "no triangle faces"),
    "empty.obj": (b"", CageError, "no vertices"),
    "binary.obj": (bytes(range(256)) * 4, CageError, None),
    "huge_count.off": (b"OFF\n99999999999 12 0\n", LimitError, "max_cage_vertices"),
    "huge_faces.off": (b"OFF\n4 99999999999 0\n", LimitError, "max_cage_faces"),
    "count_beyond_size.off": (b"OFF\n900000 1800000 0\n0 0 0\n", CageError, "truncated.*need at least"),
    "digits.off": ("OFF\n\u0664 4 0\n".encode() + _TRI[2:].replace("v ", "").encode(), CageError, "not an integer"),
    "negative.off": (b"OFF\n-4 4 0\n", CageError, "announces -4 vertices"),
    "bad_corner.off": (b"OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 4\n", CageError, "names vertex 4"),
    "two_corner_face.off": (b"OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n2 0 1\n", CageError, "has 2 corners"),
    "nan.off": (b"OFF\n4 1 0\n0 0 0\n1 0 inf\n0 1 0\n0 0 1\n3 0 1 2\n", CageError, "'inf' is not finite"),
    "stl_count_mismatch.stl": (
        bytes(80) + (1000).to_bytes(4, "little") + bytes(100),
        CageError,
        r"header says 1000 triangles \(84 \+ 50 x 1000 = 50084 bytes\), the file has 184",
    ),
    "stl_too_short.stl": (b"abc", CageError, "too short"),
    "stl_too_many.stl": (bytes(80) + (3_000_000).to_bytes(4, "little") + bytes(50), CageError, "header says"),
    "stl_nan.stl": (
        bytes(80)
        + (1).to_bytes(4, "little")
        + bytes(12)
        + np.array([np.nan, 0, 0, 1, 0, 0, 0, 1, 0], "<f4").tobytes()
        + bytes(2),
        CageError,
        "non-finite corners",
    ),
    "stl_ascii_two_corners.stl": (
        b"solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\nendfacet\nendsolid s\n",
        CageError,
        "has 2 vertices, expected 3",
    ),
    "ply_count.ply": (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        b"end_header\n",
        LimitError,
        "max_cage_vertices",
    ),
    "ply_beyond_size.ply": (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 900000\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 1\nproperty list uchar int "
        b"vertex_indices\nend_header\n" + bytes(40),
        CageError,
        "truncated",
    ),
    "ply_digits.ply": (
        "ply\nformat ascii 1.0\nelement vertex \u0663\nend_header\n".encode(),
        CageError,
        "not printable ASCII",
    ),
    "ply_no_faces.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n0 0 0\n",
        CageError,
        "needs a 'vertex' element",
    ),
    "ply_float_indices.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 1\nproperty list uchar float vertex_indices\n"
        b"end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
        CageError,
        "integer list",
    ),
    "ply_ascii_nan.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        b"end_header\n0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n",
        CageError,
        "'nan' is not finite",
    ),
    "ply_index_range.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        b"end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
        CageError,
        r"must lie in \[0, 3\)",
    ),
}


@pytest.mark.parametrize("name", sorted(HOSTILE_CAGES))
def test_hostile_cage_files_give_one_line_errors_naming_the_file(tmp_path, name):
    data, cls, pattern = HOSTILE_CAGES[name]
    path = write(tmp_path, name, data)
    with one_line_error(cls, path, pattern, max_bytes=48 * _MiB):
        Cage.load(path)


def test_obj_vertex_and_face_counts_are_bounded_as_they_are_read(tmp_path):
    path = write(tmp_path, "c.obj", _obj(_TRI, "f 1 2 3\nf 1 3 4\nf 1 2 3 4\n"))
    assert len(Cage.load(path).faces) == 4
    with limits_overridden(max_cage_vertices=3):
        with one_line_error(LimitError, path, "max_cage_vertices=3"):
            Cage.load(path)
    with limits_overridden(max_cage_faces=3):
        with one_line_error(LimitError, path, "max_cage_faces=3"):
            Cage.load(path)


def test_cage_files_with_latin1_comments_polygons_and_every_ply_variant_load(tmp_path, rng):
    obj = write(tmp_path, "c.obj", b"# cr\xe9\xe9 par moi\n" + _TRI.encode() + b"vn 0 0 1\nf 1//1 2//1 3//1\nf 1 3 4\n")
    assert Cage.load(obj).faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    cage = cube_cage()
    for binary, name in ((True, "b.ply"), (False, "a.ply")):
        trimesh.Trimesh(cage.vertices, cage.faces, process=False).export(
            tmp_path / name, encoding=("binary" if binary else "ascii")
        )
        loaded = Cage.load(tmp_path / name)
        np.testing.assert_allclose(loaded.vertices, cage.vertices)
        np.testing.assert_array_equal(loaded.faces, cage.faces)
    # triangles and quads mixed (binary, big-endian, double coordinates, a face flag after the list)
    header = (
        b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
        b"property double z\nproperty uchar red\nelement face 2\nproperty list uchar uint vertex_indices\n"
        b"property uchar flag\nend_header\n"
    )
    records = np.zeros(4, dtype=[("p", ">f8", (3,)), ("red", "u1")])
    records["p"] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 1]]
    faces = (
        bytes([4])
        + np.array([0, 1, 2, 3], ">u4").tobytes()
        + bytes([7])
        + bytes([3])
        + np.array([0, 1, 3], ">u4").tobytes()
        + bytes([7])
    )
    mixed = Cage.load(write(tmp_path, "mixed.ply", header + records.tobytes() + faces))
    assert mixed.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3]]
    assert "1 polygon(s) split" in mixed.build_log[0]
    np.testing.assert_array_equal(mixed.vertices, records["p"])
    stl = tmp_path / "c.stl"
    trimesh.Trimesh(cage.vertices, cage.faces, process=False).export(stl, file_type="stl_ascii")
    assert Cage.load(stl).validate().ok


def test_loaded_cages_carry_their_source_path_into_errors(tmp_path, rng):
    path = tmp_path / "cube.obj"
    cube_cage().save(path)
    cage = Cage.load(path)
    assert cage.source_path == str(path) and cube_cage().source_path is None
    moved = cage.with_vertices(cage.vertices * 2.0)
    assert moved.source_path == str(path)
    with one_line_error(CageError, path, "required must be a boolean mask"):
        cage.validate(disc_splats(10, rng), required=np.ones(3, dtype=bool))
    with one_line_error(CageError, path, "must have shape"):
        cage.with_vertices(cage.vertices[:3])
    with one_line_error(CageError, path, "non-finite"):
        Cage(np.full((8, 3), np.nan), cage.faces, source_path=path)
    assert Cage(cage.vertices, cage.faces, source_path=path).source_path == str(path)


def test_cage_load_paths_and_confinement(tmp_path):
    project, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    project.mkdir()
    elsewhere.mkdir()
    cube_cage().save(elsewhere / "cage.obj")
    cube_cage().save(project / "cage.off")
    (project / "link.obj").symlink_to(elsewhere / "cage.obj")
    assert len(Cage.load(project / "cage.off", confine=project).faces) == 12
    for path in (elsewhere / "cage.obj", project / "link.obj"):
        with pytest.raises(ConfinementError, match="outside the confined folder"):
            Cage.load(path, confine=project)
    (project / "dir.obj").mkdir()
    with one_line_error(CageError, project / "dir.obj", "is a folder"):
        Cage.load(project / "dir.obj")
    with one_line_error(CageError, project / "nothing.obj", "does not exist"):
        Cage.load(project / "nothing.obj")
    for bad in (None, 3.5):
        with pytest.raises(CageError):
            Cage.load(bad)


# a tiny mutation fuzzer of the cage readers (the project-wide suite is tests/test_fuzz.py)
_VALID_CAGES = {
    ".obj": _obj(_TRI, "f 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"),
    ".off": b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n3 0 3 1\n3 1 3 2\n",
}


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    ext=st.sampled_from([".obj", ".off", ".ply", ".stl"]),
    cuts=st.lists(st.tuples(st.integers(0, 400), st.binary(max_size=6)), max_size=4),
)
def test_mutated_cage_files_only_raise_project_errors(tmp_path, ext, cuts):
    data = _VALID_CAGES.get(ext)
    if data is None:
        target = tmp_path / f"valid{ext}"
        cube_cage().save(target) if ext == ".ply" else trimesh.Trimesh(
            cube_cage().vertices, cube_cage().faces, process=False
        ).export(target)
        data = target.read_bytes()
    data = bytearray(data)
    for at, insert in cuts:
        at = min(at, len(data))
        data[at : at + len(insert)] = insert
    path = write(tmp_path, f"mutated{ext}", bytes(data))
    try:
        Cage.load(path)
    except WarpcageError as error:
        assert "\n" not in str(error) and str(path) in str(error)


# ============================================================================ cage building


def test_build_cage_resolution_is_bounded(rng):
    splats = disc_splats(200, rng)
    with limits_overridden(max_grid_resolution=16):
        with pytest.raises(LimitError, match="max_grid_resolution=16"):
            build_cage(splats, target_faces=100, resolution=24)
    for bad in (True, 12.0, "24"):
        with pytest.raises(CageError, match="resolution"):
            build_cage(splats, resolution=bad)
    with pytest.raises(CageError, match="max_retries"):
        build_cage(splats, max_retries=-1)
    with pytest.raises(CageError, match="needs GaussianSplats"):
        build_cage(np.zeros((4, 3)))


def test_required_splats_far_apart_cannot_blow_up_the_density_grid(rng):
    splats = disc_splats(2000, rng)  # enough that the 0.1 % quantile box leaves the far splat out
    far = GaussianSplats.concatenate(
        [
            splats,
            GaussianSplats(
                np.array([[1e4, 0.0, 0.0]]), [[1.0, 0, 0, 0]], np.full((1, 3), -3.0), [3.0], np.zeros((1, 1, 3))
            ),
        ]
    )
    required = np.ones(len(far), dtype=bool)
    tracemalloc.start()
    try:
        with pytest.raises(LimitError, match="density grid would be"):
            build_cage(far, target_faces=100, resolution=24, required=required)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 64 * _MiB


def test_validate_demands_most_of_the_opacity_inside(rng):
    cage = cube_cage(1.5)
    inside = disc_splats(100, rng)
    outside = GaussianSplats(inside.means + 10.0, inside.quats, inside.log_scales, inside.opacity_logits, inside.sh)
    faint = GaussianSplats(outside.means, outside.quats, outside.log_scales, np.full(100, -6.0), outside.sh)
    # 100 inside, 100 outside with equal opacity: exactly half inside, which is enough
    half = cage.validate(
        GaussianSplats.concatenate([inside, outside]), required=np.r_[np.ones(100, bool), np.zeros(100, bool)]
    )
    assert MIN_INSIDE_FRACTION == 0.5 and half.ok and half.inside_opacity_fraction == pytest.approx(0.5)
    mostly_out = cage.validate(
        GaussianSplats.concatenate([inside.subset(slice(0, 40)), outside]),
        required=np.r_[np.ones(40, bool), np.zeros(100, bool)],
    )
    assert not mostly_out.ok and mostly_out.inside_fraction == pytest.approx(40 / 140)
    assert any("leaves most of the scene outside" in p for p in mostly_out.problems)
    assert "of the opacity" in mostly_out.summary() and "NOT OK" in mostly_out.summary()
    # many splats outside but faint: weighted by opacity, most of the scene is inside
    weighted = cage.validate(
        GaussianSplats.concatenate([inside.subset(slice(0, 40)), faint]),
        required=np.r_[np.ones(40, bool), np.zeros(100, bool)],
    )
    assert weighted.ok and weighted.inside_fraction < 0.5 < weighted.inside_opacity_fraction
    # an explicit outside policy opts out
    assert cage.validate(
        GaussianSplats.concatenate([inside.subset(slice(0, 40)), outside]),
        required=np.r_[np.ones(40, bool), np.zeros(100, bool)],
        min_inside_fraction=0.0,
    ).ok
    with pytest.raises(CageError, match="min_inside_fraction"):
        cage.validate(inside, min_inside_fraction=1.5)


def test_a_built_cage_that_leaves_most_splats_outside_is_not_ok(tmp_path, rng):
    """Opaque haze (σ far above 8 grid cells) all around a small sphere is left out of the cage: the report
    says so, the builder does not retry in vain, and ``warpcage cage`` exits non-zero without writing the cage."""
    sphere = disc_splats(700, rng)
    core = GaussianSplats(sphere.means, sphere.quats, sphere.log_scales, np.full(700, 0.4), sphere.sh)  # o = 0.6
    haze = GaussianSplats(
        rng.uniform(-30.0, 30.0, size=(500, 3)),
        np.tile([1.0, 0, 0, 0], (500, 1)),
        np.full((500, 3), np.log(40.0)),
        np.full(500, 5.0),
        np.zeros((500, 1, 3)),
    )  # o = 0.99
    scene = GaussianSplats.concatenate([core, haze])
    cage = build_cage(scene, target_faces=100, resolution=24, on_failure="return")
    report = cage.build_report
    assert not report.ok and report.inside_opacity_fraction < 0.5
    assert sum(line.startswith("attempt") for line in cage.build_log) == 1
    with pytest.raises(CageError, match="leaves most of the scene outside"):
        build_cage(scene, target_faces=100, resolution=24)

    from warpcage.cli import main

    scene_path, out = tmp_path / "scene.ply", tmp_path / "cage.obj"
    write_ply(scene, scene_path)
    assert main(["cage", str(scene_path), "--out", str(out), "--faces", "100", "--resolution", "24"]) != 0
    assert not out.exists()


# ============================================================================ mesh → splats


def test_splats_from_mesh_bounds_n_before_allocating():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    with limits_overridden(max_mesh_samples=10):
        with pytest.raises(LimitError, match="max_mesh_samples=10"):
            splats_from_mesh(sphere.vertices, sphere.faces, n=11)
        assert len(splats_from_mesh(sphere.vertices, sphere.faces, n=10)) == 10
    tracemalloc.start()
    try:
        with pytest.raises(LimitError):
            splats_from_mesh(sphere.vertices, sphere.faces, n=10**15)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 8 * _MiB
    for bad in (0, -3, True, 2.5, "100", None):
        with pytest.raises(SplatDataError, match="positive integer"):
            splats_from_mesh(sphere.vertices, sphere.faces, n=bad)
    assert len(splats_from_mesh(sphere.vertices, sphere.faces, n=np.int64(7))) == 7
    with pytest.raises(SplatDataError, match="opacity"):
        splats_from_mesh(sphere.vertices, sphere.faces, n=5, opacity="high")


def test_load_mesh_errors_are_one_line_naming_the_file(tmp_path):
    project = tmp_path / "project"
    project.mkdir()
    for name, data in (
        ("garbage.ply", b"ply\nformat ascii 1.0\nelement vertex 99\nend_header\n\x00\x01"),
        ("garbage.glb", b"glTF" + bytes(40)),
        ("empty.obj", b""),
        ("text.stl", b"solid\n"),
    ):
        path = write(project, name, data)
        with one_line_error(SceneFormatError, path):
            load_mesh(path)
    (project / "dir.obj").mkdir()
    with one_line_error(SceneFormatError, project / "dir.obj", "is a folder"):
        load_mesh(project / "dir.obj")
    with one_line_error(SceneFormatError, project / "none.obj", "does not exist"):
        load_mesh(project / "none.obj")
    mesh = trimesh.creation.icosphere(subdivisions=1)
    mesh.export(tmp_path / "outside.ply")
    with pytest.raises(ConfinementError):
        load_mesh(tmp_path / "outside.ply", confine=project)
    vertices, faces, _ = load_mesh(tmp_path / "outside.ply")
    assert len(faces) == len(mesh.faces)
