"""Cage building, validation and cage files (warpcage.cage)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from conftest import shared_file

from warpcage import geometry
from warpcage.cage import Cage, CageReport, cage_arrays
from warpcage.cage_build import (
    _density_field,  # the field is checked against a brute-force float64 twin
    build_cage,
    envelope_cage,
)
from warpcage.errors import CageError
from warpcage.rotation import matrix_to_quat_wxyz
from warpcage.splats import GaussianSplats


# ------------------------------------------------------------------------------------------ scenes
def _frames(normals: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) whose third column is the unit normal."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(helper, normals)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([t1, t2, normals], axis=2)


def _disc_splats(points: np.ndarray, normals: np.ndarray, radius: float, opacity: float = 0.9) -> GaussianSplats:
    """Flat discs tangent to a surface: σ = (radius, radius, radius / 10), normal along the local z."""
    n = len(points)
    log_scales = np.log(np.tile([radius, radius, radius / 10.0], (n, 1)))
    logit = np.full(n, np.log(opacity / (1.0 - opacity)))
    return GaussianSplats(points, matrix_to_quat_wxyz(_frames(normals)), log_scales, logit, np.zeros((n, 1, 3)))


def sphere_scene(n: int = 1500, radius: float = 1.0) -> GaussianSplats:
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    normals = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
    return _disc_splats(radius * normals, normals, radius * np.sqrt(4.0 * np.pi / n))


def torus_scene(major: float = 1.0, minor: float = 0.35, nu: int = 72, nv: int = 28) -> GaussianSplats:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False), np.linspace(0, 2 * np.pi, nv, endpoint=False))
    u, v = u.ravel(), v.ravel()
    normals = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    centre = np.stack([major * np.cos(u), major * np.sin(u), np.zeros_like(u)], axis=1)
    return _disc_splats(centre + minor * normals, normals, 2 * np.pi * major / nu)


def cube(half: float = 1.0, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned cube [-half, half]³ + offset, 8 vertices, 12 outward faces."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * half
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return v + np.asarray(offset), f


def points_as_splats(points: np.ndarray) -> GaussianSplats:
    n = len(points)
    return GaussianSplats(
        points, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), -4.0), np.zeros(n), np.zeros((n, 1, 3))
    )


def euler_characteristic(cage: Cage) -> int:
    edges = np.sort(cage.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return len(cage.vertices) - len(np.unique(edges, axis=0)) + len(cage.faces)


def assert_valid_enclosing(cage: Cage, splats: GaussianSplats) -> CageReport:
    report = cage.validate(splats)
    assert report.ok, report.summary()
    assert report.closed and report.manifold and report.oriented_outward and report.self_intersections == 0
    assert report.num_inside == len(splats) and report.inside.all()
    assert cage.volume() > 0.0
    return report


# ------------------------------------------------------------------------------------------ building
@pytest.fixture(scope="module")
def sphere_cage() -> tuple[GaussianSplats, Cage]:
    splats = sphere_scene()
    return splats, build_cage(splats, target_faces=400, resolution=40)


def test_sphere_cage_is_valid_and_encloses_every_splat(sphere_cage):
    splats, cage = sphere_cage
    report = assert_valid_enclosing(cage, splats)
    assert cage.build_report.ok and cage.build_report.inside.all()
    assert euler_characteristic(cage) == 2
    margin = 0.03 * np.linalg.norm([2.0, 2.0, 2.0])  # default margin on a bbox of ~2 x 2 x 2
    radii = np.linalg.norm(cage.vertices, axis=1)
    assert radii.min() > 1.0 and radii.max() < 1.0 + 3.0 * margin
    assert report.min_clearance >= cage.build_report.required_clearance
    assert report.min_clearance > 0.3 * margin
    assert report.min_angle_deg > 10.0
    assert 4.0 / 3.0 * np.pi < cage.volume() < 4.0 / 3.0 * np.pi * (1.0 + 3.0 * margin) ** 3


def test_target_face_count_is_respected(sphere_cage):
    splats, cage = sphere_cage
    assert 0.9 * 400 <= len(cage.faces) <= 400
    bigger = build_cage(splats, target_faces=1200, resolution=40)
    assert 0.9 * 1200 <= len(bigger.faces) <= 1200
    assert_valid_enclosing(bigger, splats)


def test_building_is_translation_and_scale_equivariant(sphere_cage):
    splats, cage = sphere_cage
    scale, shift = 8.0, np.array([100.0, -50.0, 3.0])
    moved = GaussianSplats(
        splats.means * scale + shift, splats.quats, splats.log_scales + np.log(scale), splats.opacity_logits, splats.sh
    )
    other = build_cage(moved, target_faces=400, resolution=40)
    assert len(other.faces) == len(cage.faces)
    assert other.volume() / scale**3 == pytest.approx(cage.volume(), rel=1e-3)
    np.testing.assert_allclose((other.vertices.mean(axis=0) - shift) / scale, cage.vertices.mean(axis=0), atol=0.02)
    assert_valid_enclosing(other, moved)


def test_torus_cage_keeps_the_hole():
    splats = torus_scene()
    cage = build_cage(splats, target_faces=600, resolution=48)
    assert_valid_enclosing(cage, splats)
    assert euler_characteristic(cage) == 0  # genus 1
    assert cage.validate(points_as_splats(np.zeros((1, 3)))).num_inside == 0  # the hole is outside


def test_margin_argument_sets_the_offset(sphere_cage):
    splats, _ = sphere_cage
    cage = build_cage(splats, target_faces=300, resolution=40, margin=0.3)
    radii = np.linalg.norm(cage.vertices, axis=1)
    assert 1.15 < np.median(radii) < 1.45
    assert_valid_enclosing(cage, splats)


def test_floaters_are_dropped_reported_and_can_be_required(sphere_cage):
    splats, _ = sphere_cage
    rng = np.random.default_rng(7)
    far = rng.normal(size=(6, 3))
    far = 3.0 * far / np.linalg.norm(far, axis=1, keepdims=True)  # isolated splats at distance 3
    floaters = points_as_splats(np.vstack([far, [[400.0, 0.0, 0.0]]]))
    scene = GaussianSplats.concatenate([splats, floaters])
    cage = build_cage(scene, target_faces=300, resolution=40)
    report = cage.build_report
    assert report.ok, report.summary()
    n = len(splats)
    assert report.inside[:n].all() and not report.inside[n:].any()
    assert report.num_required == n
    assert np.linalg.norm(cage.vertices, axis=1).max() < 1.5
    # Ask for one floater explicitly: the cage must now enclose it too.
    required = np.zeros(len(scene), dtype=bool)
    required[: n + 1] = True
    cage = build_cage(scene, target_faces=300, resolution=40, required=required)
    assert cage.build_report.ok, cage.build_report.summary()
    assert cage.build_report.inside[: n + 1].all() and not cage.build_report.inside[-1]


def test_nested_shells_are_filled_and_giant_splats_ignored():
    outer, inner = sphere_scene(1200), sphere_scene(400, radius=0.5)
    giant = GaussianSplats(
        np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.log([[3.0, 3.0, 3.0]]), np.array([3.0]), np.zeros((1, 1, 3))
    )
    scene = GaussianSplats.concatenate([outer, inner, giant])
    cage = build_cage(scene, target_faces=300, resolution=40)
    report = assert_valid_enclosing(cage, scene)
    assert report.num_components == 1 and euler_characteristic(cage) == 2  # one shell, no inner cavity
    assert np.linalg.norm(cage.vertices, axis=1).max() < 1.5  # the σ = 3 splat did not fill the grid
    assert any("1 with sigma" in line for line in cage.build_log)


def test_low_opacity_splats_are_not_required():
    splats = sphere_scene(800)
    faint = points_as_splats(np.array([[0.0, 0.0, 2.5]]))
    faint.opacity_logits[:] = -6.0  # opacity 0.0025
    cage = build_cage(GaussianSplats.concatenate([splats, faint]), target_faces=200, resolution=32)
    assert cage.build_report.ok and cage.build_report.num_required == len(splats)
    assert not cage.build_report.inside[-1]


def test_single_splat_and_empty_scene():
    one = GaussianSplats(
        np.array([[0.5, -1.0, 2.0]]),
        np.array([[1.0, 0, 0, 0]]),
        np.log([[0.2, 0.1, 0.05]]),
        np.array([3.0]),
        np.zeros((1, 1, 3)),
    )
    cage = build_cage(one, target_faces=100, resolution=24)
    report = assert_valid_enclosing(cage, one)
    assert report.min_clearance > 0.05
    with pytest.raises(CageError, match="zero splats"):
        build_cage(GaussianSplats.empty())


def test_bad_arguments_raise_cage_error(sphere_cage):
    splats, _ = sphere_cage
    for kwargs in (
        {"target_faces": 5},
        {"margin": -1.0},
        {"resolution": 2},
        {"robust": "sometimes"},
        {"required": np.ones(3, dtype=bool)},
        {"opacity_threshold": 1.5},
    ):
        with pytest.raises(CageError):
            build_cage(splats, **kwargs)
    with pytest.raises(CageError, match="opacity"):
        build_cage(splats, opacity_threshold=0.95)


def test_density_field_matches_brute_force_twin(rng):
    """The density kernel against a float64 brute-force sum over every node: round and flat splats, some with
    boxes leaving the grid, with the default and a per-splat low-pass."""
    n = 40
    means = rng.uniform(-0.1, 1.1, size=(n, 3))  # some centres outside [lo, hi]: boxes cut by the grid
    a = rng.normal(size=(n, 3, 3)) * 0.06
    a[:10, :, 2] *= 0.01  # flat splats
    covariances = a @ np.transpose(a, (0, 2, 1)) + 1e-6 * np.eye(3)
    opacities = rng.uniform(0.2, 1.0, size=n)
    lo, hi, h = np.zeros(3), np.ones(3), 0.05
    for lowpass in (None, rng.uniform(0.5, 1.0, size=n) * h):
        field, origin = _density_field(means, covariances, opacities, lo, hi, h, lowpass)
        axes = [origin[k] + h * np.arange(field.shape[k]) for k in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        expected = np.zeros(field.shape)
        widths = np.full(n, 0.5 * h) if lowpass is None else lowpass
        for mean, cov, o, width in zip(means, covariances, opacities, widths):
            precision = np.linalg.inv(cov + width**2 * np.eye(3))
            d = nodes - mean
            m2 = np.einsum("...i,ij,...j->...", d, precision, d)
            expected += np.where(m2 < 9.0, o * np.exp(-0.5 * m2), 0.0)
        assert field.shape == tuple(np.ceil((hi - lo) / h).astype(int) + 5) and expected.max() > 1.0
        np.testing.assert_allclose(field, expected, rtol=1e-12, atol=1e-12)


def test_robust_envelope_path_still_valid():
    splats = sphere_scene(600)
    cage = build_cage(splats, target_faces=200, resolution=32, robust=True)
    assert any("fTetWild" in line for line in cage.build_log)
    assert_valid_enclosing(cage, splats)


def test_enclosure_failure_retries_with_a_larger_margin(sphere_cage):
    splats, _ = sphere_cage
    cage = build_cage(splats, target_faces=300, resolution=40, margin=0.05, min_clearance=0.12)
    assert cage.build_report.ok and cage.build_report.min_clearance >= 0.12
    assert any(line.startswith("attempt 1 failed") for line in cage.build_log)
    with pytest.raises(CageError, match="could not build a valid cage"):
        build_cage(splats, target_faces=300, resolution=40, margin=0.05, min_clearance=0.12, max_retries=0)


def test_surface_failure_is_repaired_by_the_envelope_or_reported(monkeypatch, tmp_path):
    """A decimation that returns two interpenetrating boxes: "auto" repairs it, False reports it."""
    import warpcage.cage_build as cage_module

    monkeypatch.chdir(tmp_path)
    import igl

    va, fa = igl.upsample(*cube(half=1.3), 2)  # finer boxes: fTetWild is faster on them
    vb, fb = igl.upsample(*cube(half=0.8, offset=(1.0, 0.0, 0.0)), 2)
    broken = (np.vstack([va, vb]), np.vstack([fa, fb + len(va)]))
    monkeypatch.setattr(cage_module, "_offset_and_decimate", lambda *args: broken)
    splats = sphere_scene(300)
    cage = build_cage(splats, target_faces=100, resolution=24, robust="auto", max_retries=1)
    assert cage.build_report.ok and cage.build_report.self_intersections == 0
    assert any("fTetWild" in line for line in cage.build_log)
    assert cage.volume() == pytest.approx(2.6**3 + 1.6**2 * 0.5, rel=1e-3)  # the union of the boxes
    with pytest.raises(CageError, match="self-intersecting"):
        build_cage(splats, target_faces=100, resolution=24, robust=False, max_retries=1)
    returned = build_cage(splats, target_faces=100, resolution=24, robust=False, max_retries=0, on_failure="return")
    assert not returned.build_report.ok and returned.build_report.self_intersections > 0


def test_envelope_repairs_self_intersecting_cage(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    va, fa = cube()
    vb, fb = cube(offset=(1.0, 1.0, 1.0))
    broken = Cage(np.vstack([va, vb]), np.vstack([fa, fb + 8]))
    assert broken.validate().self_intersections > 0
    repaired = envelope_cage(broken, edge_length=0.8)
    report = repaired.validate()
    assert report.ok, report.summary()
    assert repaired.volume() == pytest.approx(15.0, rel=1e-3)  # 8 + 8 - 1: the union
    assert report.num_components == 1
    assert not list(tmp_path.iterdir())  # fTetWild's scratch file went elsewhere


def test_fox_scene_gets_a_valid_cage():
    path = shared_file("fox_cc0.ply")
    try:
        from warpcage.scene_io import read_ply
    except ImportError:
        read_ply = _read_inria_ply
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        splats = read_ply(path)
    cage = build_cage(splats)
    report = cage.build_report
    assert report.ok, report.summary()
    assert report.surface_ok and report.encloses_required
    assert 900 <= len(cage.faces) <= 1000
    assert report.num_required >= 0.999 * len(splats)
    assert report.num_inside >= report.num_required
    # The report the builder attached is what validate says now.
    again = cage.validate(splats, required=report.inside)
    assert again.ok and again.num_inside == report.num_inside


def _read_inria_ply(path) -> GaussianSplats:
    """Minimal binary little-endian INRIA PLY reader (float properties only), for when scene_io is absent."""
    with open(path, "rb") as handle:
        data = handle.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    names, count = [], 0
    for line in data[:end].decode("ascii").splitlines():
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[:1] == ["property"]:
            names.append(words[2])
    table = np.frombuffer(data, dtype="<f4", count=count * len(names), offset=end).reshape(count, len(names))
    col = {name: table[:, i].astype(np.float64) for i, name in enumerate(names)}

    def stack(*keys: str) -> np.ndarray:
        return np.stack([col[k] for k in keys], axis=1)

    quats = stack("rot_0", "rot_1", "rot_2", "rot_3")
    return GaussianSplats(
        stack("x", "y", "z"),
        quats / np.linalg.norm(quats, axis=1, keepdims=True),
        stack("scale_0", "scale_1", "scale_2"),
        np.clip(col["opacity"], -20, 20),
        stack("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :],
    )


# ------------------------------------------------------------------------------------------ validation
def test_valid_cube_geometry_and_report():
    v, f = cube()
    c = Cage(v, f)
    assert c.volume() == pytest.approx(8.0, abs=1e-12)
    np.testing.assert_allclose(c.face_areas(), 2.0, atol=1e-12)
    centroids = v[f].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", c.face_normals(), centroids) > 0.0)  # outward
    np.testing.assert_allclose(np.linalg.norm(c.face_normals(), axis=1), 1.0, atol=1e-12)
    points = np.array([[0.9, 0.0, 0.0], [0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, -0.75, 0.2]])
    report = c.validate(points_as_splats(points))
    assert not report.ok and report.required_outside == 1
    np.testing.assert_array_equal(report.inside, [True, True, False, True])
    assert report.min_clearance == pytest.approx(0.1, abs=1e-6)  # float32 centres
    report = c.validate(points_as_splats(points), required=np.array([True, True, False, True]), min_clearance=0.05)
    assert report.ok, report.summary()
    assert report.min_angle_deg == pytest.approx(45.0) and report.max_aspect_ratio == pytest.approx(1.2071, abs=1e-4)
    report = c.validate(points_as_splats(points), required=np.array([True, True, False, True]), min_clearance=0.2)
    assert not report.ok and report.too_close == 1
    assert "OK" in c.validate().summary().splitlines()[-1]
    empty = c.validate(GaussianSplats.empty())
    assert empty.ok and empty.num_splats == 0 and empty.inside.shape == (0,)


def test_validation_detects_open_mesh():
    v, f = cube()
    report = Cage(v, f[1:]).validate()
    assert not report.ok and not report.closed and report.boundary_edges == 3
    assert any("not closed" in p for p in report.problems)


def test_validation_detects_flipped_orientation():
    v, f = cube()
    report = Cage(v, f[:, ::-1]).validate()
    assert not report.ok and report.inward_components == 1 and report.misoriented_edges == 0
    assert report.volume == pytest.approx(-8.0)
    one_flipped = f.copy()
    one_flipped[0] = one_flipped[0, ::-1]
    report = Cage(v, one_flipped).validate()
    assert not report.ok and report.misoriented_edges == 3 and not report.oriented_outward


def test_validation_detects_self_intersection():
    va, fa = cube()
    vb, fb = cube(half=0.5, offset=(0.9, 0.2, 0.1))
    report = Cage(np.vstack([va, vb]), np.vstack([fa, fb + 8])).validate()
    assert report.closed and report.manifold and report.oriented_outward
    assert not report.ok and report.self_intersections > 0 and report.num_components == 2
    # Disjoint cubes: two components, no intersection, valid (with a warning).
    vc, fc = cube(half=0.5, offset=(3.0, 0.0, 0.0))
    report = Cage(np.vstack([va, vc]), np.vstack([fa, fc + 8])).validate()
    assert report.ok and report.warnings


def test_validation_detects_non_manifold_and_degenerate_meshes():
    va, fa = cube()
    vb, fb = cube(offset=(2.0, 2.0, 0.0))  # touches the first cube along one edge
    shared = np.vstack([va, vb])
    merged = np.unique(np.round(shared, 9), axis=0, return_inverse=True)[1].reshape(-1)
    verts = np.zeros((merged.max() + 1, 3))
    verts[merged] = shared
    report = Cage(verts, merged[np.vstack([fa, fb + 8])]).validate()
    assert not report.ok and report.nonmanifold_edges == 1
    unreferenced = Cage(np.vstack([va, [[5.0, 5.0, 5.0]]]), fa).validate()
    assert not unreferenced.ok and unreferenced.unreferenced_vertices == 1
    degenerate = Cage(np.vstack([va, [[0.0, 1.0, 1.0]]]), np.vstack([fa, [[3, 8, 7]]])).validate()  # collinear
    assert not degenerate.ok and degenerate.degenerate_faces == 1


def test_cage_constructor_rejects_bad_arrays():
    v, f = cube()
    with pytest.raises(CageError, match="shape"):
        Cage(v[:, :2], f)
    with pytest.raises(CageError, match="indices"):
        Cage(v, f + 1)
    with pytest.raises(CageError, match="non-finite"):
        Cage(np.where(np.arange(8)[:, None] == 3, np.nan, v), f)
    with pytest.raises(CageError, match="no faces"):
        Cage(v, np.zeros((0, 3), dtype=int))
    with pytest.raises(CageError, match="shape"):
        Cage(v, f).with_vertices(v[:4])
    moved = Cage(v, f).with_vertices(2.0 * v)
    assert moved.volume() == pytest.approx(64.0) and np.array_equal(moved.faces, f)


def test_cage_arrays_checks_by_level_and_names_the_file():
    v, f = cube()
    vertices, faces = cage_arrays(v, f.astype(np.int64), require="closed")
    assert vertices.dtype == np.float64 and faces.dtype == np.int32 and np.array_equal(faces, f)
    collinear_v, collinear_f = np.vstack([v, [[0.0, 1.0, 1.0]]]), np.vstack([f, [[3, 8, 7]]])
    assert len(cage_arrays(collinear_v, collinear_f, require="arrays")[1]) == 13  # what a Cage may hold
    with pytest.raises(CageError, match="1 cage face.* zero area, first is face 12"):
        cage_arrays(collinear_v, collinear_f, require="triangles")
    with pytest.raises(CageError, match="face 12 repeats a vertex"):
        cage_arrays(v, np.vstack([f, [[0, 0, 1]]]), require="triangles")
    cage_arrays(v, f[1:], require="triangles")  # an open surface is fine for the Poisson solve
    with pytest.raises(CageError, match="not closed"):
        cage_arrays(v, f[1:], require="closed")
    with pytest.raises(CageError, match="inward"):
        cage_arrays(v, f[:, ::-1], require="closed")
    with pytest.raises(CageError, match="at least 4"):
        cage_arrays(v[:3], [[0, 1, 2], [0, 2, 1]], require="closed")
    with pytest.raises(CageError, match="faces must be an integer"):
        cage_arrays(v, f.astype(float), require="arrays")
    with pytest.raises(CageError, match="require"):
        cage_arrays(v, f, require="everything")
    with pytest.raises(CageError, match="object with .vertices"):
        cage_arrays(v, require="arrays")
    cage = Cage(v, f, source_path="box.obj")
    cage.vertices[2, 1] = np.inf  # a Cage's arrays can be edited after construction
    with pytest.raises(CageError, match=r"^box\.obj: 1 cage vertices have non-finite coordinates, first is vertex 2"):
        cage_arrays(cage, require="arrays")


def test_geometry_of_a_cube():
    v, f = cube()
    np.testing.assert_allclose(geometry.double_areas(v, f), 4.0, atol=1e-12)
    normals = geometry.unit_face_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(geometry.face_normals(v, f), axis=1), 4.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", normals, v[f].mean(axis=1)) > 0.0)
    assert geometry.signed_volumes(v, f).sum() == pytest.approx(8.0, abs=1e-12)
    assert geometry.bbox_diagonal(v) == pytest.approx(2.0 * np.sqrt(3.0))
    pairs, edges = geometry.edge_adjacent_faces(f)
    assert pairs.shape == (18, 2) and edges.shape == (18, 2)  # a closed mesh: one pair per edge
    for (a, b), edge in zip(pairs, edges):
        assert set(edge) <= set(f[a]) & set(f[b])
    assert geometry.triangle_quality(v, f) == pytest.approx((45.0, 1.2071), abs=1e-4)
    # the recompute map's edges: each once, from its low vertex in face j and back in face j'
    slots = geometry.edge_face_slots(f)
    assert slots.shape == (18, 4)
    start, end = f[slots[:, 0], slots[:, 1]], f[slots[:, 0], (slots[:, 1] + 1) % 3]
    assert np.all(start < end) and len({(a, b) for a, b in zip(start, end)}) == 18
    np.testing.assert_array_equal(f[slots[:, 2], slots[:, 3]], end)
    np.testing.assert_array_equal(f[slots[:, 2], (slots[:, 3] + 1) % 3], start)
    with pytest.raises(CageError, match="lacks its reverse"):
        geometry.edge_face_slots(f[:-1])  # a hole
    with pytest.raises(CageError, match="lacks its reverse"):
        geometry.edge_face_slots(np.vstack([f[:-1], f[-1, ::-1]]))  # one face flipped
    with pytest.raises(CageError, match="edge-manifold"):
        geometry.edge_face_slots(np.vstack([f, f]))  # every edge of four faces
    # the one degeneracy threshold: 2·area ≤ DEGENERATE_AREA_FRACTION · diagonal²
    limit = geometry.DEGENERATE_AREA_FRACTION * geometry.bbox_diagonal(v) ** 2
    thin = np.vstack([v, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    for height, degenerate in [(0.5 * limit, True), (2.0 * limit, False)]:
        thin[10, 1] = height
        mask = geometry.degenerate_faces(thin, np.vstack([f, [[8, 9, 10]]]))
        assert mask[-1] == degenerate and not mask[:-1].any()
    assert not geometry.unit_face_normals(thin, np.array([[8, 9, 9]])).any()  # zero for zero area


# ------------------------------------------------------------------------------------------ files
@pytest.mark.parametrize("ext", [".obj", ".ply", ".off"])
def test_save_load_round_trip_keeps_vertex_order_exactly(tmp_path, rng, ext):
    vertices = rng.normal(size=(40, 3)) * np.array([1e-3, 1.0, 1e4])
    faces = rng.integers(0, 39, size=(30, 3))  # vertex 39 is unreferenced: order must hold
    cage = Cage(vertices, faces)
    path = tmp_path / f"cage{ext}"
    cage.save(path)
    loaded = Cage.load(path)
    np.testing.assert_array_equal(loaded.vertices, vertices)
    np.testing.assert_array_equal(loaded.faces, faces)
    assert loaded.faces.dtype == np.int32 and loaded.vertices.dtype == np.float64
    assert str(path) in loaded.build_log[0]
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temporary file


def test_load_triangulates_polygons_and_merges_stl(tmp_path):
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1/1/1 2/2/2 -1\n")
    cage = Cage.load(quad)
    np.testing.assert_array_equal(cage.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])
    assert "split into triangles" in cage.build_log[0]
    off = tmp_path / "quad.off"
    off.write_text("OFF\n# comment\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3 255 0 0\n3 0 1 4\n")
    np.testing.assert_array_equal(Cage.load(off).faces, cage.faces)
    import trimesh

    v, f = cube()
    stl = tmp_path / "cube.stl"
    trimesh.Trimesh(v, f, process=False).export(stl)
    loaded = Cage.load(stl)
    assert len(loaded.vertices) == 8 and loaded.validate().ok
    assert loaded.volume() == pytest.approx(8.0, rel=1e-6)


@pytest.mark.parametrize(
    "name, content",
    [
        ("garbage.obj", "this is not a mesh\n"),
        ("empty.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
        ("badindex.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n"),
        ("badnumber.obj", "v 0 zero 0\nf 1 2 3\n"),
        ("truncated.off", "OFF\n4 4 0\n0 0 0\n1 0 0\n"),
        ("notoff.off", "PLY\n"),
        ("garbage.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n"),
        ("mesh.xyz", "0 0 0\n"),
    ],
)
def test_unreadable_cage_files_raise_cage_error_naming_the_file(tmp_path, name, content):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(CageError) as info:
        Cage.load(path)
    assert str(path) in str(info.value)
    with pytest.raises(CageError, match="does not exist"):
        Cage.load(tmp_path / "missing.obj")
    with pytest.raises(CageError, match="format"):
        Cage(*cube()).save(tmp_path / "cage.stl")


def test_load_cage_from_usd(tmp_path):
    """A cage written into a USD stage (guide UsdGeom.Mesh) loads with the same vertices and faces."""
    from warpcage.usd_io import add_usd_cage, create_usd_stage, save_usd_stage

    mesh = trimesh.creation.icosphere(subdivisions=1)
    cage = Cage(mesh.vertices, mesh.faces)
    stage = create_usd_stage()
    add_usd_cage(stage, cage, "/Scene/Cage")
    save_usd_stage(stage, tmp_path / "cage.usda")
    loaded = Cage.load(tmp_path / "cage.usda")
    np.testing.assert_allclose(loaded.vertices, cage.vertices, atol=1e-6)  # USD points are float32
    np.testing.assert_array_equal(loaded.faces, cage.faces)
    assert loaded.validate().ok


def test_vertices_in_box_includes_the_bounds_and_refuses_bad_boxes():
    """The one pin-box rule (CLI --pin-box, batch jobs, the studio): bounds included, indices ascending."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    cage = Cage(np.asarray(box.vertices), np.asarray(box.faces))
    lower_half = cage.vertices_in_box([-1, -1, -1, 1, 1, -1])  # the z = -1 face, its vertices on the bound
    np.testing.assert_array_equal(lower_half, np.flatnonzero(cage.vertices[:, 2] == -1.0))
    assert len(lower_half) == 4 and lower_half.dtype == np.int64
    assert len(cage.vertices_in_box([5, 5, 5, 6, 6, 6])) == 0
    with pytest.raises(CageError, match="6 numbers"):
        cage.vertices_in_box([0, 0, 0])
    with pytest.raises(CageError, match="finite"):
        cage.vertices_in_box([0, 0, 0, 1, float("nan"), 1])
    with pytest.raises(CageError, match="exceeds"):
        cage.vertices_in_box([1, 0, 0, 0, 1, 1])
