"""Cage coordinates (Green, MVC) and the cage map: Warp kernels vs float64 numpy twins, exact invariants,
finite-difference gradients, dense == recompute, Tape adjoints, outside policies, edge cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import warp as wp
from ref_cage import (
    SimpleCage,
    face_rigid_transforms_ref,
    face_stretch_normals_ref,
    green_coordinates_ref,
    green_map_ref,
    interior_points,
    make_cage,
    mvc_coordinates_ref,
    mvc_map_ref,
    mvc_weights_ju_ref,
    random_rotation,
    winding_numbers_ref,
)

from warpcage.coordinates import (
    CageMap,
    available_memory_bytes,
    cage_coordinates,
    classify_points,
    default_memory_budget_bytes,
    dense_coordinate_bytes,
)
from warpcage.errors import CageError, SplatDataError, WarpcageNotice


def _face_normals(cage: SimpleCage) -> np.ndarray:
    v, f = cage.vertices, cage.faces
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return cross / np.linalg.norm(cross, axis=1, keepdims=True)


def _deformed(cage: SimpleCage, rng: np.random.Generator) -> np.ndarray:
    """A smooth non-affine deformation plus noise of the cage vertices."""
    v = cage.vertices
    bent = v * np.array([1.25, 0.85, 1.0]) + 0.2 * np.sin(2.0 * v[:, [1, 2, 0]])
    return bent + 0.03 * rng.normal(size=v.shape)


# ---------------------------------------------------------------------------------------------- references
def test_reference_gradients_match_finite_differences(rng):
    """The float64 twins' closed-form gradients (used as ground truth below) agree with central differences."""
    cage = make_cage("bump")
    x = interior_points("bump", 6, rng)
    _, _, grad_phi, grad_psi = green_coordinates_ref(x, cage.vertices, cage.faces)
    _, grad_w = mvc_coordinates_ref(x[:3], cage.vertices, cage.faces)
    eps = 1e-6
    for axis in range(3):
        dx = np.zeros(3)
        dx[axis] = eps
        hi = green_coordinates_ref(x + dx, cage.vertices, cage.faces)
        lo = green_coordinates_ref(x - dx, cage.vertices, cage.faces)
        np.testing.assert_allclose((hi[0] - lo[0]) / (2 * eps), grad_phi[..., axis], atol=1e-8)
        np.testing.assert_allclose((hi[1] - lo[1]) / (2 * eps), grad_psi[..., axis], atol=1e-8)
        w_hi = mvc_coordinates_ref(x[:3] + dx, cage.vertices, cage.faces)[0]
        w_lo = mvc_coordinates_ref(x[:3] - dx, cage.vertices, cage.faces)[0]
        np.testing.assert_allclose((w_hi - w_lo) / (2 * eps), grad_w[..., axis], atol=1e-8)
    # Two independent MVC transcriptions agree (mean-vector form vs Ju et al.'s robust pseudo-code).
    np.testing.assert_allclose(
        mvc_coordinates_ref(x, cage.vertices, cage.faces)[0],
        mvc_weights_ju_ref(x, cage.vertices, cage.faces),
        atol=1e-12,
    )


# ---------------------------------------------------------------------------------------------- kernels vs twins
@pytest.mark.parametrize("cage_name", ["sphere", "bump"])
def test_green_coordinates_match_reference(device, rng, cage_name):
    cage = make_cage(cage_name)
    x = interior_points(cage_name, 40, rng)
    coords = cage_coordinates(x, cage.vertices, cage.faces, kind="green", device=device).numpy()
    phi, psi, grad_phi, grad_psi = green_coordinates_ref(x, cage.vertices, cage.faces)
    np.testing.assert_allclose(coords.phi, phi, atol=2e-6)
    np.testing.assert_allclose(coords.psi, psi, atol=2e-6)
    np.testing.assert_allclose(coords.grad_phi, grad_phi, atol=1e-5)
    np.testing.assert_allclose(coords.grad_psi, grad_psi, atol=1e-5)
    np.testing.assert_allclose(coords.winding, 1.0, atol=1e-5)


@pytest.mark.parametrize("cage_name", ["sphere", "bump"])
def test_mvc_coordinates_match_reference(device, rng, cage_name):
    cage = make_cage(cage_name)
    x = interior_points(cage_name, 20, rng)
    coords = cage_coordinates(x, cage.vertices, cage.faces, kind="mvc", device=device).numpy()
    w, grad_w = mvc_coordinates_ref(x, cage.vertices, cage.faces)
    assert coords.psi.shape == (20, 0) and coords.grad_psi.shape == (20, 0, 3)
    np.testing.assert_allclose(coords.phi, w, atol=1e-6)
    np.testing.assert_allclose(coords.grad_phi, grad_w, atol=1e-5)


def test_mvc_is_accurate_next_to_the_plane_of_a_face(device):
    """Points on (and 1e-7..1e-4 off) the interior extension of a bump face's plane, where det[u0,u1,u2] → 0."""
    cage = make_cage("bump")
    v, f = cage.vertices, cage.faces
    centroids = v[f].mean(axis=1)
    normals = _face_normals(cage)
    # A bump face whose plane cuts through the box interior, and a point of that plane well inside.
    rng = np.random.default_rng(3)
    samples = rng.uniform(-0.35, 0.35, size=(200, 3))
    j, base = None, None
    for j in np.nonzero(centroids[:, 2] > 0.52)[0]:
        on_plane = samples - np.outer((samples - centroids[j]) @ normals[j], normals[j])
        ok = np.all(np.abs(on_plane) < 0.35, axis=1)
        if ok.any():
            base = on_plane[np.argmax(ok)]
            break
    assert base is not None
    x = np.array([base + s * normals[j] for s in (0.0, 1e-7, -1e-6, 1e-5, -1e-4)])
    # The kernels take float32 points: compare at the rounded points, and also exactly on the plane.
    x = np.concatenate([x, base[None]]).astype(np.float32).astype(np.float64)
    v = v.astype(np.float32).astype(np.float64)
    x[-1] -= normals[j] * ((x[-1] - v[f[j, 0]]) @ normals[j])
    assert np.all(winding_numbers_ref(x, v, f) > 0.99)
    coords = cage_coordinates(x, v, f, kind="mvc", device=device).numpy()
    w, grad_w = mvc_coordinates_ref(x, v, f)
    np.testing.assert_allclose(coords.phi, w, atol=1e-6)
    np.testing.assert_allclose(coords.grad_phi, grad_w, atol=1e-5)
    # Independent check: values of Ju et al.'s formula (accurate near the plane) and their central differences.
    np.testing.assert_allclose(coords.phi, mvc_weights_ju_ref(x, v, f), atol=1e-6)
    step = 1e-4
    for axis in range(3):
        dx = np.zeros(3)
        dx[axis] = step
        fd = (mvc_weights_ju_ref(x + dx, v, f) - mvc_weights_ju_ref(x - dx, v, f)) / (2 * step)
        np.testing.assert_allclose(coords.grad_phi[..., axis], fd, atol=1e-5)


def test_green_is_accurate_close_to_an_edge(device):
    """1e-3 of the cage size (the default margin) from an edge midpoint, inside: the rearranged log terms
    keep float32 accuracy (the plain forms lose it as (size/distance)²)."""
    cage = make_cage("sphere")
    v = cage.vertices.astype(np.float32).astype(np.float64)
    f = cage.faces
    mid = 0.5 * (v[f[0, 0]] + v[f[0, 1]])
    x = (mid * (1.0 - np.array([1e-3, 3e-3, 1e-2]))[:, None]).astype(np.float32).astype(np.float64)
    coords = cage_coordinates(x, v, f, kind="green", device=device).numpy()
    phi, psi, grad_phi, grad_psi = green_coordinates_ref(x, v, f)
    np.testing.assert_allclose(coords.phi, phi, atol=5e-6)
    np.testing.assert_allclose(coords.psi, psi, atol=5e-6)
    np.testing.assert_allclose(coords.phi.sum(axis=1), 1.0, atol=5e-6)
    # Gradients near an edge cancel strongly; CUDA's fused multiply-adds round differently from the CPU build:
    # measured on an H100, 6e-5 of the largest gradient (CPU: < 2e-5).
    grad_tolerance = 1e-4 if device.startswith("cuda") else 2e-5
    np.testing.assert_allclose(coords.grad_phi, grad_phi, atol=grad_tolerance * np.abs(grad_phi).max())
    np.testing.assert_allclose(coords.grad_psi, grad_psi, atol=grad_tolerance * np.abs(grad_psi).max())


# ---------------------------------------------------------------------------------------------- invariants
@pytest.mark.parametrize("kind", ["green", "mvc"])
@pytest.mark.parametrize("cage_name", ["cube", "bump"])
def test_partition_of_unity_and_linear_reproduction(device, rng, kind, cage_name):
    cage = make_cage(cage_name)
    x = interior_points(cage_name, 30, rng)
    c = cage_coordinates(x, cage.vertices, cage.faces, kind=kind, device=device).numpy()
    normals = _face_normals(cage)
    np.testing.assert_allclose(c.phi.sum(axis=1), 1.0, atol=2e-6)
    np.testing.assert_allclose(c.phi @ cage.vertices + c.psi @ normals[: c.psi.shape[1]], x, atol=2e-6)
    # Gradient identities: Σ∇φ = 0 and Σ v ∇φᵀ + Σ n ∇ψᵀ = I.
    np.testing.assert_allclose(c.grad_phi.sum(axis=1), 0.0, atol=2e-5)
    jac = np.einsum("vi,pvj->pij", cage.vertices, c.grad_phi)
    jac += np.einsum("fi,pfj->pij", normals[: c.psi.shape[1]], c.grad_psi)
    np.testing.assert_allclose(jac, np.broadcast_to(np.eye(3), jac.shape), atol=2e-5)


def test_green_coordinates_vanish_outside(device, rng):
    cage = make_cage("sphere")
    x = rng.normal(size=(10, 3))
    x *= (1.5 + rng.uniform(size=10) / np.linalg.norm(x, axis=1))[:, None]
    c = cage_coordinates(x, cage.vertices, cage.faces, device=device, gradients=False).numpy()
    assert c.grad_phi is None and c.grad_psi is None
    np.testing.assert_allclose(c.phi.sum(axis=1), 0.0, atol=1e-6)
    np.testing.assert_allclose(c.winding, 0.0, atol=1e-6)
    winding, distance, nearest = classify_points(x, cage.vertices, cage.faces, device=device)
    np.testing.assert_allclose(winding, winding_numbers_ref(x, cage.vertices, cage.faces), atol=1e-6)
    assert np.all(distance > 0.0) and nearest.min() >= 0


def test_classify_points_distance_and_nearest_face(device, rng):
    import igl

    cage = make_cage("bump")
    v, f = cage.vertices, cage.faces
    x = np.concatenate([interior_points("bump", 20, rng), rng.uniform(-1.0, 1.0, size=(20, 3))])
    winding, distance, nearest = classify_points(x, v, f, device=device)
    sq_distance, _, _ = igl.point_mesh_squared_distance(x, v, f.astype(np.int64))
    np.testing.assert_allclose(distance, np.sqrt(sq_distance), atol=1e-6)
    # The reported face is a nearest one (ties between faces sharing the closest point are allowed).
    sq_nearest = np.array(
        [
            igl.point_mesh_squared_distance(x[i : i + 1], v, f[nearest[i]][None].astype(np.int64))[0][0]
            for i in range(len(x))
        ]
    )
    np.testing.assert_allclose(np.sqrt(sq_nearest), np.sqrt(sq_distance), atol=1e-6)
    np.testing.assert_allclose(winding, winding_numbers_ref(x, v, f), atol=1e-5)


# ---------------------------------------------------------------------------------------------- the map
@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_dense_equals_recompute_and_reference(device, rng, kind):
    cage = make_cage("bump")
    x = interior_points("bump", 25, rng)
    deformed = _deformed(cage, rng)
    ref = green_map_ref if kind == "green" else mvc_map_ref
    f_ref, j_ref = ref(x, cage.vertices, cage.faces, deformed)
    out = {}
    for mode in ("dense", "recompute"):
        cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device=device)
        assert cage_map.coordinates == mode
        means, jacobians = cage_map.apply(deformed)
        out[mode] = means.numpy(), jacobians.numpy()
        np.testing.assert_allclose(out[mode][0], f_ref, atol=2e-6)
        np.testing.assert_allclose(out[mode][1], j_ref, atol=2e-5)
    np.testing.assert_allclose(out["dense"][0], out["recompute"][0], atol=1e-6)
    np.testing.assert_allclose(out["dense"][1], out["recompute"][1], atol=1e-5)


def test_recompute_map_of_a_paper_sized_cage_matches_the_reference(device, rng):
    """At the paper's cage size (376 vertices, 748 faces: the convex hull of a Fibonacci sphere) the recomputed
    Green map is within ~1e-6 of the float64 reference, like the dense one: with 1,870 face and edge terms a point, a
    sum that rounds the small edge terms against the faces' large one loses about half that (f 2e-6, J 5e-6)."""
    import trimesh

    i = np.arange(376) + 0.5
    polar, azimuth = np.arccos(1.0 - 2.0 * i / 376), np.pi * (1.0 + 5.0**0.5) * i
    hull = trimesh.convex.convex_hull(
        np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)
    )
    cage = SimpleCage(np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int32))
    assert cage.faces.shape == (748, 3)
    direction = rng.normal(size=(60, 3))
    x = direction * (0.8 * rng.uniform(size=60) ** (1 / 3) / np.linalg.norm(direction, axis=1))[:, None]
    deformed = _deformed(cage, rng)
    f_ref, j_ref = green_map_ref(x, cage.vertices, cage.faces, deformed)
    means, jacobians = CageMap(x, cage, coordinates="recompute", device=device).apply(deformed)
    np.testing.assert_allclose(means.numpy(), f_ref, atol=1.6e-6)
    np.testing.assert_allclose(jacobians.numpy(), j_ref, atol=2.5e-6)


@pytest.mark.parametrize("kind", ["green", "mvc"])
@pytest.mark.parametrize("mode", ["dense", "recompute", "float16"])
def test_maps_keep_their_precision_far_from_the_origin(device, rng, kind, mode):
    """Every map sums the deformed vertices relative to their centroid: moved 60 units away (40× its size), f keeps
    float32's relative precision and J its absolute one, and the float16 tables' error stays ~1e-4 of the cage's
    size (summing world positions lost ~8× in float32 and ~50× with float16 tables here)."""
    cage = make_cage("sphere")
    x = interior_points("sphere", 30, rng)
    deformed = _deformed(cage, rng) + np.array([50.0, -30.0, 20.0])
    f_ref, j_ref = (green_map_ref if kind == "green" else mvc_map_ref)(x, cage.vertices, cage.faces, deformed)
    cage_map = CageMap(x, cage, kind=kind, coordinates="dense" if mode == "float16" else mode, device=device)
    means, jacobians = cage_map.apply(deformed, tables="float16" if mode == "float16" else "float32")
    f_tol, j_tol = (3e-4, 1e-3) if mode == "float16" else (6e-6, 5e-6)  # float32's spacing at |f| ≈ 62: 3.8e-6
    np.testing.assert_allclose(means.numpy(), f_ref, atol=f_tol)
    np.testing.assert_allclose(jacobians.numpy(), j_ref, atol=j_tol)


@pytest.mark.parametrize("cage_name", ["bump", "tent"])
@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_float16_tables_track_the_float32_map_and_its_gradient(device, rng, kind, cage_name):
    """The loop's float16 copies: f and J within ~1e-4 of the cage's size, gradients within ~1e-3 of the float32
    ones (a scale missing in the adjoint would be off by orders of magnitude); the copies are made once. The tent
    cage's V + F (and V) is odd: its table has a zero padding column."""
    cage = make_cage(cage_name)
    x = interior_points(cage_name, 25, rng)
    deformed = _deformed(cage, rng)
    f_ref, j_ref = (green_map_ref if kind == "green" else mvc_map_ref)(x, cage.vertices, cage.faces, deformed)
    cage_map = CageMap(x, cage, kind=kind, coordinates="dense", device=device)
    means, jacobians = cage_map.apply(deformed, tables="float16")
    size = np.abs(cage.vertices).max()
    np.testing.assert_allclose(means.numpy(), f_ref, atol=5e-4 * size)
    np.testing.assert_allclose(jacobians.numpy(), j_ref, atol=5e-3)
    assert np.abs(means.numpy() - f_ref).max() > 1e-7  # float16 tables indeed (not the float32 ones)
    half = cage_map.half_tables()
    assert half is cage_map.half_tables() and half.nbytes == cage_map.half_table_bytes
    assert half.nbytes == cage_map.tables.nbytes // 2 + (25 * 8 if cage_name == "tent" else 0)  # + padding column
    num_vertices = cage.vertices.shape[0]
    assert half.num_vertices == num_vertices and np.abs(half.terms.numpy()).max() <= 1.0
    # each record is (∇c / s_∇, c / s), vertex columns then face columns: scaled back, the float32 tables to
    # float16's rounding
    full = cage_map.tables.numpy()
    s_phi, s_psi, s_grad_phi, s_grad_psi = half.scales
    table = half.terms.numpy().astype(np.float64)
    columns = num_vertices + full.psi.shape[1]
    assert half.num_columns == columns and table.shape == (25, columns + columns % 2, 4)
    assert (cage_name == "tent") == (columns % 2 == 1)
    assert np.all(table[:, columns:] == 0.0)  # the padding column, if any
    for records, values, gradients, s_value, s_gradient in (
        (table[:, :num_vertices], full.phi, full.grad_phi, s_phi, s_grad_phi),
        (table[:, num_vertices:columns], full.psi, full.grad_psi, s_psi, s_grad_psi),
    ):
        np.testing.assert_allclose(records[..., 3] * s_value, values, atol=1e-3 * s_value)
        np.testing.assert_allclose(records[..., :3] * s_gradient, gradients, atol=1e-3 * s_gradient)

    weight_f, weight_j = rng.normal(size=(25, 3)), rng.normal(size=(25, 3, 3))
    grads = {}
    for precision in ("float32", "float16"):
        dv = wp.array(deformed.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            f, j = cage_map.apply(dv, tables=precision)
        tape.backward(
            grads={
                f: wp.array(weight_f.astype(np.float32), dtype=wp.vec3, device=device),
                j: wp.array(weight_j.astype(np.float32), dtype=wp.mat33, device=device),
            }
        )
        grads[precision] = dv.grad.numpy()
    np.testing.assert_allclose(grads["float16"], grads["float32"], atol=2e-3 * np.abs(grads["float32"]).max())
    with pytest.raises(CageError, match="'float32' or 'float16'"):
        cage_map.apply(deformed, tables="bfloat16")
    with pytest.raises(CageError, match="coordinates='dense'"):
        CageMap(x, cage, kind=kind, coordinates="recompute", device=device).apply(deformed, tables="float16")


@pytest.mark.parametrize("kind", ["green", "mvc"])
@pytest.mark.parametrize("mode", ["dense", "recompute"])
def test_identity_and_similarity_maps_are_exact(device, rng, kind, mode):
    cage = make_cage("sphere")
    x = interior_points("sphere", 20, rng)
    cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device=device)
    means, jacobians = cage_map.apply(cage.vertices)
    np.testing.assert_allclose(means.numpy(), x, atol=1e-6)
    np.testing.assert_allclose(jacobians.numpy(), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-5)
    rot, scale, shift = random_rotation(rng), 1.7, np.array([0.3, -1.0, 2.0])
    means, jacobians = cage_map.apply(scale * cage.vertices @ rot.T + shift)
    np.testing.assert_allclose(means.numpy(), scale * x @ rot.T + shift, atol=5e-6)
    np.testing.assert_allclose(jacobians.numpy(), np.broadcast_to(scale * rot, (20, 3, 3)), atol=2e-5)


def _central_differences(loss, deformed: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """∂loss/∂v' by float64 central differences over every coordinate of the deformed vertices."""
    fd = np.zeros_like(deformed)
    for i in range(len(deformed)):
        for a in range(3):
            d = np.zeros_like(deformed)
            d[i, a] = eps
            fd[i, a] = (loss(deformed + d) - loss(deformed - d)) / (2 * eps)
    return fd


def _tape_gradient(cage_map: CageMap, deformed: np.ndarray, weight_f: np.ndarray, weight_j: np.ndarray, device):
    """∂/∂v' of L = Σ weight_f·f + Σ weight_j:J through CageMap.apply on a wp.Tape."""
    dv = wp.array(deformed.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        means, jacobians = cage_map.apply(dv)
    tape.backward(
        grads={
            means: wp.array(weight_f.astype(np.float32), dtype=wp.vec3, device=device),
            jacobians: wp.array(weight_j.astype(np.float32), dtype=wp.mat33, device=device),
        }
    )
    return dv.grad.numpy()


@pytest.mark.parametrize("shift", [0.0, 40.0])
@pytest.mark.parametrize("mode", ["dense", "recompute"])
def test_green_tape_gradient_matches_finite_differences(device, rng, mode, shift):
    """Through means and J, including the deformed face normals and stretch factors s_j n'_j; also with the
    deformed cage far from the origin (the adjoints hold the vertices' centroid constant: f does not depend on it)."""
    cage = make_cage("sphere")
    x = interior_points("sphere", 12, rng)
    deformed = _deformed(cage, rng) + shift * np.array([1.0, -0.5, 0.25])
    weight_f, weight_j = rng.normal(size=(12, 3)), rng.normal(size=(12, 3, 3))

    def loss(vd):
        f, j = green_map_ref(x, cage.vertices, cage.faces, vd)
        return np.sum(weight_f * f) + np.sum(weight_j * j)

    fd = _central_differences(loss, deformed)
    grad = _tape_gradient(
        CageMap(x, cage, kind="green", coordinates=mode, device=device), deformed, weight_f, weight_j, device
    )
    np.testing.assert_allclose(grad, fd, atol=2e-5 * np.abs(fd).max())


@pytest.mark.parametrize("mode", ["dense", "recompute"])
def test_mvc_tape_gradient_matches_reference(device, rng, mode):
    """MVC maps are linear in v': ∂L/∂v'_i = Σ_p w_pi weight_f_p + weight_J_p ∇w_pi exactly (float64 twin)."""
    cage = make_cage("bump")
    x = interior_points("bump", 10, rng)
    deformed = _deformed(cage, rng)
    weight_f, weight_j = rng.normal(size=(10, 3)), rng.normal(size=(10, 3, 3))
    w, grad_w = mvc_coordinates_ref(x, cage.vertices, cage.faces)
    expected = w.T @ weight_f + np.einsum("pij,pvj->vi", weight_j, grad_w)
    grad = _tape_gradient(
        CageMap(x, cage, kind="mvc", coordinates=mode, device=device), deformed, weight_f, weight_j, device
    )
    np.testing.assert_allclose(grad, expected, atol=2e-5 * np.abs(expected).max())


def test_face_stretch_normals_match_reference(device, rng):
    cage = make_cage("bump")
    deformed = _deformed(cage, rng)
    from warpcage.kernels import green as green_kernels

    out = wp.zeros(len(cage.faces), dtype=wp.vec3, device=device)
    wp.launch(
        green_kernels.compute_face_stretch_normals_kernel,
        dim=len(cage.faces),
        inputs=[
            wp.array(cage.vertices.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(cage.faces, dtype=wp.vec3i, device=device),
            wp.array(deformed.astype(np.float32), dtype=wp.vec3, device=device),
        ],
        outputs=[out],
        device=device,
    )
    np.testing.assert_allclose(out.numpy(), face_stretch_normals_ref(cage.vertices, cage.faces, deformed), atol=2e-6)


# ---------------------------------------------------------------------------------------------- outside policy
def _mixed_points(rng):
    """8 interior, 3 outside and 2 near-surface points for the unit cube (margin 1e-3 · √3)."""
    inside = interior_points("cube", 8, rng)
    outside = np.array([[0.9, 0.0, 0.0], [0.0, -0.7, 0.2], [0.3, 0.3, 0.51]])
    near = np.array([[0.4999, 0.1, 0.1], [-0.1, 0.2, -0.49995]])
    points = np.concatenate([inside[:4], outside, inside[4:], near])
    kind_of = np.array(["in"] * 4 + ["out"] * 3 + ["in"] * 4 + ["near"] * 2)
    return points, kind_of


def test_outside_policy_error_reports_counts(device, rng):
    cage = make_cage("cube")
    points, _ = _mixed_points(rng)
    with pytest.raises(CageError, match="3 point.* outside .* 2 within"):
        CageMap(points, cage, outside="error", device=device)


def test_outside_policy_drop(device, rng):
    cage = make_cage("cube")
    points, kind_of = _mixed_points(rng)
    cage_map = CageMap(points, cage, outside="drop", device=device)
    r = cage_map.report
    assert (r.num_points, r.num_inside, r.num_outside, r.num_near, r.num_rigid, r.num_dropped) == (13, 8, 3, 2, 0, 5)
    np.testing.assert_array_equal(r.kept_index, np.nonzero(kind_of == "in")[0])
    deformed = _deformed(cage, rng)
    means, _ = cage_map.apply(deformed)
    np.testing.assert_allclose(
        means.numpy(), green_map_ref(points[r.kept_index], cage.vertices, cage.faces, deformed)[0], atol=2e-6
    )
    assert "dropped" in r.summary()


@pytest.mark.parametrize("mode", ["dense", "recompute"])
def test_outside_policy_rigid(device, rng, mode):
    cage = make_cage("cube")
    points, kind_of = _mixed_points(rng)
    cage_map = CageMap(points, cage, outside="rigid", coordinates=mode, device=device)
    r = cage_map.report
    assert (r.num_inside, r.num_rigid, r.num_dropped) == (8, 5, 0)
    np.testing.assert_array_equal(r.kept_index, np.arange(13))
    # A rigid motion of the cage moves every point, bound or rigid, by exactly that motion.
    rot, shift = random_rotation(rng), np.array([0.5, 0.2, -0.3])
    means, jacobians = cage_map.apply(cage.vertices @ rot.T + shift)
    np.testing.assert_allclose(means.numpy(), points @ rot.T + shift, atol=2e-6)
    np.testing.assert_allclose(jacobians.numpy(), np.broadcast_to(rot, (13, 3, 3)), atol=2e-5)
    # A general deformation: rigid points follow their nearest face's frame.
    deformed = _deformed(cage, rng)
    means, jacobians = cage_map.apply(deformed)
    _, _, nearest = classify_points(points, cage.vertices, cage.faces)
    rots, c_rest, c_new = face_rigid_transforms_ref(cage.vertices, cage.faces, deformed)
    rigid = kind_of != "in"
    j = nearest[rigid]
    expected = np.einsum("pij,pj->pi", rots[j], points[rigid] - c_rest[j]) + c_new[j]
    np.testing.assert_allclose(means.numpy()[rigid], expected, atol=2e-6)
    np.testing.assert_allclose(jacobians.numpy()[rigid], rots[j], atol=2e-6)
    f_ref, _ = green_map_ref(points[~rigid], cage.vertices, cage.faces, deformed)
    np.testing.assert_allclose(means.numpy()[~rigid], f_ref, atol=2e-6)


def test_rigid_points_tape_gradient(device, rng):
    """Gradient of the rigid fallback (Warp autodiff of a loop-free kernel) vs float64 central differences."""
    cage = make_cage("cube")
    points = np.array([[0.8, 0.1, 0.0], [0.1, 0.2, 0.7], [0.3, 0.3, 0.4]])
    cage_map = CageMap(points, cage, outside="rigid", device=device)
    assert cage_map.report.num_rigid == 2
    deformed = _deformed(cage, rng)
    weight_f, weight_j = rng.normal(size=(3, 3)), rng.normal(size=(3, 3, 3))
    _, _, nearest = classify_points(points, cage.vertices, cage.faces)

    def loss(vd):
        rots, c_rest, c_new = face_rigid_transforms_ref(cage.vertices, cage.faces, vd)
        f_in, j_in = green_map_ref(points[2:], cage.vertices, cage.faces, vd)
        j = nearest[:2]
        f = np.concatenate([np.einsum("pij,pj->pi", rots[j], points[:2] - c_rest[j]) + c_new[j], f_in])
        jac = np.concatenate([rots[j], j_in])
        return np.sum(weight_f * f) + np.sum(weight_j * jac)

    fd = _central_differences(loss, deformed)
    grad = _tape_gradient(cage_map, deformed, weight_f, weight_j, device)
    np.testing.assert_allclose(grad, fd, atol=2e-5 * np.abs(fd).max())


def _static_band_ref(points, static_points, cage, deformed, band):
    """Float64 reference of the "static" policy's band: w = smoothstep(d / (band · diagonal)), d the distance
    to the nearest static point, x' = x + w (f − x), J' = I + w (J − I) + (f − x) ∇wᵀ."""
    b = band * np.sqrt(3.0)  # the unit cube's diagonal
    f, jac = green_map_ref(points, cage.vertices, cage.faces, deformed)
    offsets = points[:, None, :] - static_points[None, :, :]
    distances = np.linalg.norm(offsets, axis=2)
    nearest = np.argmin(distances, axis=1)
    depth = distances[np.arange(len(points)), nearest]
    grad_depth = offsets[np.arange(len(points)), nearest] / depth[:, None]
    t = np.clip(depth / b, 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)
    grad_w = (6.0 * t * (1.0 - t) / b)[:, None] * grad_depth
    shift = f - points
    f_out = points + w[:, None] * shift
    j_out = np.eye(3) + w[:, None, None] * (jac - np.eye(3)) + np.einsum("pi,pj->pij", shift, grad_w)
    return f_out, j_out


@pytest.mark.parametrize("mode", ["dense", "recompute"])
def test_outside_policy_static(device, rng, mode):
    """Outside (and near) points stay bit for bit; inside points near them blend smoothly into them."""
    cage = make_cage("cube")
    points, kind_of = _mixed_points(rng)
    band_points = np.array([[0.42, 0.05, -0.1], [0.1, -0.45, 0.2], [0.3, 0.25, 0.4], [0.0, 0.0, 0.0]])
    points = np.concatenate([points, band_points])
    kind_of = np.concatenate([kind_of, ["in"] * 4])
    cage_map = CageMap(points, cage, outside="static", band=0.3, coordinates=mode, device=device)
    r = cage_map.report
    static = kind_of != "in"
    np.testing.assert_array_equal(r.static_index, np.nonzero(static)[0])
    assert (r.num_static, r.num_rigid, r.num_dropped) == (5, 0, 0) and r.num_band >= 3
    assert "5 static" in r.summary()
    deformed = _deformed(cage, rng)
    means, jacobians = cage_map.apply(deformed)
    means, jacobians = means.numpy(), jacobians.numpy()
    np.testing.assert_array_equal(means[static], points[static].astype(np.float32))
    np.testing.assert_array_equal(jacobians[static], np.broadcast_to(np.eye(3, dtype=np.float32), (5, 3, 3)))
    f_ref, j_ref = _static_band_ref(points[~static], points[static], cage, deformed, 0.3)
    np.testing.assert_allclose(means[~static], f_ref, atol=3e-6)
    np.testing.assert_allclose(jacobians[~static], j_ref, atol=3e-5)
    # the rest cage is the identity everywhere, band included
    rest_means, rest_jacobians = cage_map.apply(cage.vertices)
    np.testing.assert_allclose(rest_means.numpy(), points, atol=2e-6)
    np.testing.assert_allclose(rest_jacobians.numpy(), np.broadcast_to(np.eye(3), (len(points), 3, 3)), atol=2e-5)

    # the gradient through the blend matches central differences of the reference
    weight_f, weight_j = rng.normal(size=(len(points), 3)), rng.normal(size=(len(points), 3, 3))

    def loss(vd):
        f, jac = _static_band_ref(points[~static], points[static], cage, vd, 0.3)
        return np.sum(weight_f[~static] * f) + np.sum(weight_j[~static] * jac)

    fd = _central_differences(loss, deformed)
    grad = _tape_gradient(cage_map, deformed, weight_f, weight_j, device)
    np.testing.assert_allclose(grad, fd, atol=3e-5 * np.abs(fd).max())
    with pytest.raises(CageError, match="band"):
        CageMap(points, cage, outside="static", band=0.0, device=device)


# ---------------------------------------------------------------------------------------------- modes, edge cases
def test_auto_mode_follows_memory_budget(rng):
    cage = make_cage("sphere")
    x = interior_points("sphere", 10, rng)
    need = dense_coordinate_bytes(10, 42, 80, "green")
    assert need == 10 * (42 + 80) * 16 and dense_coordinate_bytes(10, 42, 80, "mvc") == 10 * 42 * 16
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no notice when the tables fit
        assert CageMap(x, cage, memory_budget_bytes=need, device="cpu").coordinates == "dense"
    with pytest.warns(WarpcageNotice, match=r"recomputed every step.*budget") as notices:
        cage_map = CageMap(x, cage, memory_budget_bytes=need - 1, device="cpu")
    assert len(notices) == 1
    assert cage_map.coordinates == "recompute" and cage_map.tables is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an explicit choice says nothing
        dense = CageMap(x, cage, coordinates="dense", device="cpu")
        CageMap(x, cage, coordinates="recompute", device="cpu")
    assert dense.tables.nbytes == need


def test_default_budget_is_half_the_available_memory():
    available = available_memory_bytes("cpu")
    assert 0 < available < 2**50
    assert default_memory_budget_bytes("cpu") == pytest.approx(available / 2, rel=0.05)


@pytest.mark.parametrize("kind", ["green", "mvc"])
@pytest.mark.parametrize("mode", ["dense", "recompute"])
@pytest.mark.parametrize("count", [0, 1])
def test_zero_and_one_point(device, rng, kind, mode, count):
    cage = make_cage("sphere")
    x = interior_points("sphere", count, rng)
    coords = cage_coordinates(x, cage.vertices, cage.faces, kind=kind, device=device).numpy()
    assert coords.phi.shape == (count, 42) and coords.grad_phi.shape == (count, 42, 3)
    cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device=device)
    deformed = _deformed(cage, rng)
    grad = _tape_gradient(cage_map, deformed, rng.normal(size=(count, 3)), rng.normal(size=(count, 3, 3)), device)
    means, jacobians = cage_map.apply(deformed)
    assert means.shape == (count,) and jacobians.shape == (count,)
    if count == 0:
        np.testing.assert_array_equal(grad, 0.0)
    else:
        ref = green_map_ref if kind == "green" else mvc_map_ref
        np.testing.assert_allclose(means.numpy(), ref(x, cage.vertices, cage.faces, deformed)[0], atol=2e-6)
        assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0.0


def test_points_on_the_cage_are_reported_not_nan(rng):
    cage = make_cage("sphere")
    x = np.concatenate(
        [interior_points("sphere", 3, rng), cage.vertices[:1], cage.vertices[cage.faces[5]].mean(axis=0, keepdims=True)]
    )
    with pytest.raises(CageError, match="2 point.* on the cage surface.*index 3"):
        cage_coordinates(x, cage.vertices, cage.faces, device="cpu")
    cage_map = CageMap(x, cage, outside="rigid", device="cpu")
    assert cage_map.report.num_rigid == 2 and cage_map.report.num_inside == 3
    means, jacobians = cage_map.apply(cage.vertices * 1.1)
    assert np.all(np.isfinite(means.numpy())) and np.all(np.isfinite(jacobians.numpy()))


def test_bad_inputs_raise_clear_errors(rng):
    cage = make_cage("cube")
    x = interior_points("cube", 4, rng)
    with pytest.raises(CageError, match="not closed"):
        cage_coordinates(x, cage.vertices, cage.faces[:-1], device="cpu")
    with pytest.raises(CageError, match="inward"):
        cage_coordinates(x, cage.vertices, cage.faces[:, ::-1], device="cpu")
    with pytest.raises(CageError, match="indices"):
        cage_coordinates(x, cage.vertices, cage.faces + 10, device="cpu")
    with pytest.raises(CageError, match="kind"):
        cage_coordinates(x, cage.vertices, cage.faces, kind="harmonic", device="cpu")
    with pytest.raises(SplatDataError, match="non-finite"):
        cage_coordinates(np.full((2, 3), np.nan), cage.vertices, cage.faces, device="cpu")
    with pytest.raises(SplatDataError, match="shape"):
        cage_coordinates(np.zeros((2, 2)), cage.vertices, cage.faces, device="cpu")
    with pytest.raises(CageError, match="vertices"):
        CageMap(x, object(), device="cpu")
    cage_map = CageMap(x, cage, device="cpu")
    with pytest.raises(CageError, match=r"shape \(8, 3\)"):
        cage_map.apply(np.zeros((7, 3)))
    with pytest.raises(CageError, match="outside"):
        CageMap(x, cage, outside="clamp", device="cpu")


@pytest.mark.parametrize("cage_name", ["bump", "tent"])
@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_packed_forward_equals_the_dense_forward_on_the_rounded_tables(device, rng, kind, cage_name):
    """The packed float16 forward (one table, scaled cage vectors, two rows a warp and 32 lanes on CUDA, an odd
    number of rows) gives what the float32 dense forward gives on float32 tables holding the float16-rounded
    values, to float32 summation order: a scale on the wrong columns, a dropped or doubled tail column or row would
    be far outside it. The tent cage's table has a padding column."""
    from warpcage.kernels import deform as deform_kernels

    cage = make_cage(cage_name)
    x = interior_points(cage_name, 37, rng)
    cage_map = CageMap(x, cage, kind=kind, coordinates="dense", device=device)
    half = cage_map.half_tables()
    num_vertices, count = half.num_vertices, x.shape[0]
    num_faces = half.num_columns - num_vertices
    s_phi, s_psi, s_grad_phi, s_grad_psi = half.scales
    table = half.terms.numpy().astype(np.float32)
    vertex, face = table[:, :num_vertices], table[:, num_vertices : half.num_columns]
    rounded = [
        wp.array(np.ascontiguousarray(vertex[..., 3] * s_phi), device=device),
        wp.array(np.ascontiguousarray(face[..., 3] * s_psi).reshape(count, num_faces), device=device),
        wp.array(np.ascontiguousarray(vertex[..., :3] * s_grad_phi), dtype=wp.vec3, device=device),
        wp.array(
            np.ascontiguousarray(face[..., :3] * s_grad_psi).reshape(count, num_faces, 3), dtype=wp.vec3, device=device
        ),
    ]
    target = wp.array(rng.permutation(count).astype(np.int32), device=device)
    vertices = wp.array(_deformed(cage, rng).astype(np.float32), dtype=wp.vec3, device=device)
    face_vectors = wp.array(rng.normal(size=(num_faces, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    lanes = 32 if wp.get_device(device).is_cuda else 1
    origin = wp.array([[0.3, -0.2, 0.5]], dtype=wp.vec3, device=device)  # added to f by both
    results = []
    for packed in (False, True):
        out = (wp.zeros(count, dtype=wp.vec3, device=device), wp.zeros(count, dtype=wp.mat33, device=device))
        if packed:
            length = half.terms.shape[1] + 2 * deform_kernels.PACKED_FORWARD_UNROLL * lanes
            scaled = wp.empty(length, dtype=wp.vec4, device=device)
            wp.launch(
                deform_kernels.scale_cage_vectors_kernel,
                dim=scaled.shape[0],
                inputs=[vertices, face_vectors, half.scales, origin],
                outputs=[scaled],
                device=device,
            )
            kernel, inputs = deform_kernels.apply_packed_map_kernel, [half.terms, target, scaled, origin, lanes]
            dim = (-(-count // 2), lanes)  # two rows a thread (warp on CUDA)
        else:
            kernel = deform_kernels.apply_dense_map_kernel
            inputs = rounded + [target, vertices, face_vectors, origin, lanes]
            dim = (count, lanes)
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(out), device=device)
        results.append([a.numpy() for a in out])
    for got, want in zip(results[1], results[0]):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert np.abs(results[1][0]).max() > 0.1  # the points moved: the sums are not trivially zero


def test_column_and_row_adjoint_kernels_agree(rng):
    """The dense map's two adjoint layouts — columns per thread (CUDA's) and rows per thread with atomics (the
    CPU's) — give the same ∂L/∂v' and ∂L/∂b, run side by side on the CPU; so does the packed float16 one against
    the rows kernel on the same float16-rounded tables."""
    from warpcage.kernels import deform as deform_kernels

    cage = make_cage("bump")
    x = interior_points("bump", 70, rng)  # 70 rows: the last chunk step is partial
    cage_map = CageMap(x, cage, kind="green", coordinates="dense", device="cpu")
    tables = cage_map.tables
    count, num_vertices, num_faces = x.shape[0], tables.phi.shape[1], tables.psi.shape[1]
    target = wp.array(rng.permutation(count).astype(np.int32), device="cpu")  # rows scattered, as after binding
    adj_f = wp.array(rng.normal(size=(count, 3)).astype(np.float32), dtype=wp.vec3, device="cpu")
    adj_j = wp.array(rng.normal(size=(count, 3, 3)).astype(np.float32), dtype=wp.mat33, device="cpu")

    def rows(phi, psi, grad_phi, grad_psi):
        out = (wp.zeros(num_vertices, dtype=wp.vec3, device="cpu"), wp.zeros(num_faces, dtype=wp.vec3, device="cpu"))
        wp.launch(
            deform_kernels.apply_dense_map_backward_rows_kernel,
            dim=count,
            inputs=[phi, psi, grad_phi, grad_psi, target, adj_f, adj_j],
            outputs=list(out),
            device="cpu",
        )
        return [a.numpy() for a in out]

    columns = (wp.zeros(num_vertices, dtype=wp.vec3, device="cpu"), wp.zeros(num_faces, dtype=wp.vec3, device="cpu"))
    wp.launch(
        deform_kernels.apply_dense_map_backward_kernel,
        dim=(-(-count // 32), num_vertices + num_faces),
        inputs=[tables.phi, tables.psi, tables.grad_phi, tables.grad_psi, target, adj_f, adj_j, 32],
        outputs=list(columns),
        device="cpu",
    )
    for got, want in zip(columns, rows(tables.phi, tables.psi, tables.grad_phi, tables.grad_psi)):
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())

    half = cage_map.half_tables()
    s_phi, s_psi, s_grad_phi, s_grad_psi = half.scales
    table = half.terms.numpy().astype(np.float32)
    vertex, face = table[:, :num_vertices], table[:, num_vertices : half.num_columns]
    rounded = [
        wp.array(np.ascontiguousarray(vertex[..., 3] * s_phi), device="cpu"),
        wp.array(np.ascontiguousarray(face[..., 3] * s_psi), device="cpu"),
        wp.array(np.ascontiguousarray(vertex[..., :3] * s_grad_phi), dtype=wp.vec3, device="cpu"),
        wp.array(np.ascontiguousarray(face[..., :3] * s_grad_psi), dtype=wp.vec3, device="cpu"),
    ]
    adjoint_rows = wp.empty(3 * count, dtype=wp.vec4, device="cpu")
    wp.launch(
        deform_kernels.gather_row_adjoints_kernel,
        dim=count,
        inputs=[target, adj_f, adj_j],
        outputs=[adjoint_rows],
        device="cpu",
    )
    groups = -(-(num_vertices + num_faces) // deform_kernels.PACKED_BACKWARD_COLUMNS)
    packed = (wp.zeros(num_vertices, dtype=wp.vec3, device="cpu"), wp.zeros(num_faces, dtype=wp.vec3, device="cpu"))
    wp.launch(
        deform_kernels.apply_packed_map_backward_kernel,
        dim=(-(-count // 33), groups),
        inputs=[half.terms, half.num_vertices, half.num_columns, half.scales, adjoint_rows, 33, groups],
        outputs=list(packed),
        device="cpu",
    )
    for got, want in zip(packed, rows(*rounded)):
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
