"""Cage control by (decomposed) Neural Jacobian Fields and the cage Poisson solve.

References are float64 numpy twins written from the formulas (not from warpcage's code): hat-function
gradients g_k = n × (P_(k+2) − P_(k+1)) / (2A), the weighted least-squares problem solved by a dense
minimum-norm ``lstsq``, Zhou et al.'s 6D rotation, and each regulariser's sum.
"""

from __future__ import annotations

from types import SimpleNamespace

import igl
import numpy as np
import pytest
import trimesh
import warp as wp
import warp.optim

from warpcage.cage_control import CageControl, cage_quality, count_flipped_faces, face_jacobians, polar_decompose
from warpcage.cage_interpolation import interpolate_cages, slerp_rotations
from warpcage.errors import CageError, WarpcageError
from warpcage.poisson import PoissonSolver
from warpcage.rotation import quat_wxyz_to_matrix

CONTROLS = ["dnjf", "njf", "vertices"]


# ---------------------------------------------------------------------------------------------- fixtures


def ellipsoid_cage(subdivisions: int = 1, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A slightly irregular closed cage (no symmetry hides layout bugs), float64 / int32."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    noise = np.random.default_rng(seed).normal(scale=0.03, size=mesh.vertices.shape)
    vertices = np.asarray(mesh.vertices) * [1.0, 0.7, 1.3] + [0.3, -0.2, 0.5] + noise
    return vertices, np.asarray(mesh.faces, np.int32)


@pytest.fixture(scope="module")
def cage():
    return ellipsoid_cage()


@pytest.fixture(scope="module")
def solvers(cage):
    """One PoissonSolver per device, shared by the tests of this module (construction factors L)."""
    cache = {}

    def get(device: str) -> PoissonSolver:
        if device not in cache:
            cache[device] = PoissonSolver(*cage, device=device)
        return cache[device]

    return get


# ------------------------------------------------------------------------------------ float64 references


def gradients_ref(vertices, faces):
    """Hat-function gradients g[i, k] (F, 3, 3) from g_k = n × (P_(k+2) − P_(k+1)) / (2A)."""
    p = vertices[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    double_area = np.linalg.norm(normal, axis=1)
    unit = normal / double_area[:, None]
    return np.stack(
        [np.cross(unit, p[:, (k + 2) % 3] - p[:, (k + 1) % 3]) / double_area[:, None] for k in range(3)], axis=1
    )


def components_ref(vertex_count, faces):
    labels = np.arange(vertex_count)
    changed = True
    while changed:  # label propagation: each vertex takes the smallest label of its faces
        low = np.minimum.reduce([labels[faces[:, k]] for k in range(3)])
        new = labels.copy()
        for k in range(3):
            np.minimum.at(new, faces[:, k], low)
        changed = not np.array_equal(new, labels)
        labels = new
    return labels


def solver_ref(vertices, faces):
    """x(T) = argmin Σ w_i ‖x ∇_iᵀ − T_i‖² with every component's vertex mean kept at rest (dense lstsq)."""
    g = gradients_ref(vertices, faces)
    weights = np.linalg.norm(
        np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1
    )
    vertex_count, face_count = len(vertices), len(faces)
    operator = np.zeros((face_count, 3, vertex_count))  # ∂(grad on face i, direction d)/∂x_v
    for k in range(3):
        np.add.at(operator, (np.arange(face_count), slice(None), faces[:, k]), g[:, k])
    operator = operator.reshape(3 * face_count, vertex_count) * np.repeat(np.sqrt(weights), 3)[:, None]
    pseudo_inverse = np.linalg.pinv(operator, rcond=1e-10)
    labels = components_ref(vertex_count, faces)
    means = np.stack([vertices[labels == label].mean(axis=0) for label in labels])

    def solve(targets):
        # rows (i, d), columns a: T_i[a, d], weighted by sqrt(w_i)
        rhs = targets.transpose(0, 2, 1).reshape(3 * face_count, 3) * np.repeat(np.sqrt(weights), 3)[:, None]
        return pseudo_inverse @ rhs + means

    return solve


def rotation_6d_ref(a1, a2):
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def symmetric_ref(stretches):
    d, o = stretches[0::2], stretches[1::2]
    return np.stack(
        [
            np.stack([d[:, 0], o[:, 0], o[:, 1]], -1),
            np.stack([o[:, 0], d[:, 1], o[:, 2]], -1),
            np.stack([o[:, 1], o[:, 2], d[:, 2]], -1),
        ],
        axis=1,
    )


def rest_jacobians_ref(vertices, faces):
    p = vertices[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.eye(3) - n[:, :, None] * n[:, None, :]


def dnjf_targets_ref(rotations, stretches, rest_jacobians):
    return rotation_6d_ref(rotations[0::2], rotations[1::2]) @ symmetric_ref(stretches) @ rest_jacobians


def face_pairs_ref(vertices, faces):
    owners = {}
    for face_index, face in enumerate(faces):
        for k in range(3):
            owners.setdefault(tuple(sorted((face[k], face[(k + 1) % 3]))), []).append(face_index)
    centroids = vertices[faces].mean(axis=1)
    pairs = []
    for (a, b), group in owners.items():
        for i in range(len(group)):
            for j in range(i + 1, len(group)):
                f, h = group[i], group[j]
                pairs.append(
                    (f, h, np.linalg.norm(vertices[a] - vertices[b]) / np.linalg.norm(centroids[f] - centroids[h]))
                )
    return pairs


def finite_difference_gradient(function, x, step=1e-6):
    gradient = np.zeros_like(x)
    flat, out = x.reshape(-1), gradient.reshape(-1)
    for i in range(flat.size):
        saved = flat[i]
        flat[i] = saved + step
        up = function(x)
        flat[i] = saved - step
        down = function(x)
        flat[i] = saved
        out[i] = (up - down) / (2 * step)
    return gradient


def assert_gradient_close(actual, expected, rtol=2e-3):
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape
    assert np.linalg.norm(expected) > 0
    assert np.linalg.norm(actual - expected) <= rtol * np.linalg.norm(expected), (
        f"relative gradient error {np.linalg.norm(actual - expected) / np.linalg.norm(expected):.2e}"
    )


def random_rotation(rng):
    return quat_wxyz_to_matrix(rng.normal(size=4))


# ----------------------------------------------------------------------------------------------- tests


def test_face_gradients_match_formula_and_cotmatrix(cage):
    vertices, faces = cage
    solver = PoissonSolver(vertices, faces, device="cpu", device_inverse=False)
    np.testing.assert_allclose(solver.face_gradients_numpy, gradients_ref(vertices, faces), atol=1e-12)
    cot = igl.cotmatrix(vertices, faces.astype(np.int64)).toarray()
    np.testing.assert_allclose(solver.laplacian.toarray(), -2.0 * cot, atol=1e-10)
    # the rest cage's own Jacobians Σ_k x_k g_kᵀ are I − n nᵀ
    rest = np.einsum("fka,fkd->fad", vertices[faces], solver.face_gradients_numpy)
    np.testing.assert_allclose(rest, rest_jacobians_ref(vertices, faces), atol=1e-12)


@pytest.mark.parametrize("parametrisation", CONTROLS)
def test_identity_parameters_reproduce_rest_exactly(cage, solvers, device, parametrisation):
    solver = solvers(device) if parametrisation != "vertices" else None
    control = CageControl(*cage, control=parametrisation, solver=solver, device=device)
    assert control.control == parametrisation
    deformed = control.deformed_vertices().numpy()
    np.testing.assert_array_equal(deformed, cage[0].astype(np.float32))
    control.set_from_vertices(cage[0] + 0.1)
    control.reset()
    np.testing.assert_array_equal(control.deformed_vertices().numpy(), cage[0].astype(np.float32))


def test_global_rotation_rotates_about_centroid(cage, solvers, device, rng):
    vertices, faces = cage
    control = CageControl(vertices, faces, solver=solvers(device))
    rotation = random_rotation(rng)
    control.rotations.assign(np.tile(rotation[:, :2].T, (len(faces), 1)).astype(np.float32))
    centroid = vertices.mean(axis=0)
    expected = centroid + (vertices - centroid) @ rotation.T
    np.testing.assert_allclose(control.deformed_vertices_numpy(), expected, atol=2e-5)


@pytest.mark.parametrize("kind", ["uniform", "symmetric"])
def test_global_stretch_scales_about_centroid(cage, solvers, device, rng, kind):
    vertices, faces = cage
    control = CageControl(vertices, faces, solver=solvers(device))
    if kind == "uniform":
        stretch = 1.7 * np.eye(3)
    else:
        q = random_rotation(rng)
        stretch = q @ np.diag([0.6, 1.0, 1.8]) @ q.T
    packed = [stretch[[0, 1, 2], [0, 1, 2]], stretch[[0, 0, 1], [1, 2, 2]]]
    control.stretches.assign(np.tile(np.array(packed), (len(faces), 1)).astype(np.float32))
    centroid = vertices.mean(axis=0)
    np.testing.assert_allclose(
        control.deformed_vertices_numpy(), centroid + (vertices - centroid) @ stretch.T, atol=2e-5
    )


def test_solve_matches_dense_least_squares(cage, solvers, device, rng):
    vertices, faces = cage
    solver = solvers(device)
    targets = rng.normal(size=(len(faces), 3, 3))
    expected = solver_ref(vertices, faces)(targets)
    np.testing.assert_allclose(solver.solve_numpy(targets), expected, atol=1e-10)
    actual = solver.solve(wp.array(targets, dtype=wp.mat33, device=device)).numpy()
    np.testing.assert_allclose(actual, expected, atol=2e-5 * np.abs(expected).max())


def pinned_solver_ref(vertices, faces, pinned):
    """x(T) with the pinned vertices held at rest: weighted least squares over the free vertices (dense lstsq)."""
    g = gradients_ref(vertices, faces)
    weights = np.linalg.norm(
        np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1
    )
    vertex_count, face_count = len(vertices), len(faces)
    operator = np.zeros((face_count, 3, vertex_count))
    for k in range(3):
        np.add.at(operator, (np.arange(face_count), slice(None), faces[:, k]), g[:, k])
    operator = operator.reshape(3 * face_count, vertex_count) * np.repeat(np.sqrt(weights), 3)[:, None]
    free = np.setdiff1d(np.arange(vertex_count), pinned)

    def solve(targets):
        rhs = targets.transpose(0, 2, 1).reshape(3 * face_count, 3) * np.repeat(np.sqrt(weights), 3)[:, None]
        rhs = rhs - operator[:, pinned] @ vertices[pinned]
        x = vertices.copy()
        x[free] = np.linalg.lstsq(operator[:, free], rhs, rcond=None)[0]
        return x

    return solve


def test_pinned_vertices_stay_exactly_at_rest(cage, device, rng):
    """A hard constraint: pinned vertices never move, the free ones solve the constrained least squares, and
    the device adjoint matches finite differences through the pinned solve."""
    vertices, faces = cage
    pinned = np.flatnonzero(vertices[:, 2] < np.percentile(vertices[:, 2], 25))  # the bottom quarter
    solver = PoissonSolver(vertices, faces, device=device, pinned=pinned)
    np.testing.assert_array_equal(solver.pinned, pinned)
    targets = rng.normal(size=(len(faces), 3, 3))
    expected = pinned_solver_ref(vertices, faces, pinned)(targets)
    host = solver.solve_numpy(targets)
    np.testing.assert_allclose(host, expected, atol=1e-9)
    np.testing.assert_array_equal(host[pinned], vertices[pinned])
    device_targets = wp.array(targets, dtype=wp.mat33, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        moved = solver.solve(device_targets)
    actual = moved.numpy()
    np.testing.assert_allclose(actual, expected, atol=2e-5 * np.abs(expected).max())
    np.testing.assert_allclose(actual[pinned], vertices[pinned], atol=1e-6)
    weights = rng.normal(size=(len(vertices), 3))
    tape.backward(grads={moved: wp.array(weights, dtype=wp.vec3, device=device)})
    solve = pinned_solver_ref(vertices, faces, pinned)
    fd = finite_difference_gradient(lambda t: float(np.sum(weights * solve(t))), targets.copy(), step=1e-4)
    assert_gradient_close(device_targets.grad.numpy(), fd)
    with pytest.raises(CageError, match="pinned vertex indices"):
        PoissonSolver(vertices, faces, pinned=[len(vertices)])


def test_product_layouts_agree(cage, device, rng):
    """The CUDA layout (column reads, short chunks) and the CPU one (row reads, one chunk) on any device."""
    vertices, faces = cage
    solver = PoissonSolver(vertices, faces, device=device)
    targets = wp.array(rng.normal(size=(len(faces), 3, 3)), dtype=wp.mat33, device=device)
    results = []
    for chunk_length, read_columns in [(len(vertices), False), (7, True), (5, False)]:
        solver._configure_product(chunk_length, read_columns=read_columns)
        results.append(solver.solve(targets).numpy())
    np.testing.assert_allclose(results[1], results[0], atol=1e-5 * np.abs(results[0]).max())
    np.testing.assert_allclose(results[2], results[0], atol=1e-5 * np.abs(results[0]).max())


def test_two_components_keep_their_own_centroids(device, rng):
    tetra = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet_faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    vertices = np.vstack([tetra, 2.0 * tetra + 5.0])
    faces = np.vstack([tet_faces, tet_faces + 4])
    solver = PoissonSolver(vertices, faces, device=device)
    assert solver.component_count == 2
    targets = rng.normal(size=(len(faces), 3, 3))
    expected = solver_ref(vertices, faces)(targets)
    np.testing.assert_allclose(solver.solve_numpy(targets), expected, atol=1e-10)
    actual = solver.solve(wp.array(targets, dtype=wp.mat33, device=device)).numpy()
    np.testing.assert_allclose(actual, expected, atol=2e-5 * np.abs(expected).max())
    np.testing.assert_allclose(actual[4:].mean(axis=0), vertices[4:].mean(axis=0), atol=1e-5)


@pytest.mark.parametrize("parametrisation", CONTROLS)
def test_gradients_match_finite_differences(cage, solvers, device, rng, parametrisation):
    vertices, faces = cage
    solver = solvers(device) if parametrisation != "vertices" else None
    control = CageControl(vertices, faces, control=parametrisation, device=device, solver=solver)
    solve = solver_ref(vertices, faces)
    rest_jacobians = rest_jacobians_ref(vertices, faces)
    weights = rng.normal(size=vertices.shape)  # loss = Σ_v c_v · x_v

    params = [p.numpy().astype(np.float64) + 0.2 * rng.normal(size=(p.shape[0], 3)) for p in control.parameters]
    for array, value in zip(control.parameters, params):
        array.assign(value.astype(np.float32))

    def deformed_ref(values):
        if parametrisation == "dnjf":
            return solve(dnjf_targets_ref(values[0], values[1], rest_jacobians))
        if parametrisation == "njf":
            return solve(values[0].reshape(-1, 3, 3))
        return vertices + values[0]

    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    with wp.Tape() as tape:
        deformed = control.deformed_vertices()
        wp.launch(
            weighted_sum_kernel,
            dim=len(vertices),
            inputs=[deformed, wp.array(weights, dtype=wp.vec3, device=device)],
            outputs=[loss],
            device=device,
        )
    np.testing.assert_allclose(deformed.numpy(), deformed_ref(params), atol=2e-5 * np.abs(vertices).max())
    tape.backward(loss)
    for index, array in enumerate(control.parameters):

        def loss_of(value, index=index):
            values = list(params)
            values[index] = value
            return float(np.sum(weights * deformed_ref(values)))

        assert_gradient_close(array.grad.numpy(), finite_difference_gradient(loss_of, params[index].copy()))
    tape.zero()
    assert all(not np.any(p.grad.numpy()) for p in control.parameters)


@wp.kernel
def weighted_sum_kernel(values: wp.array(dtype=wp.vec3), weights: wp.array(dtype=wp.vec3), loss: wp.array(dtype=float)):
    i = wp.tid()
    wp.atomic_add(loss, 0, wp.dot(values[i], weights[i]))


def _regularizer(control, term, device, vertices=None):
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    with wp.Tape() as tape:
        if term == "laplacian":
            control.add_laplacian_smoothness(loss, vertices, weight=0.5)
        else:
            getattr(control, term)(loss, weight=0.5)
    tape.backward(loss)
    return float(loss.numpy()[0])


def test_regularizers_values_and_gradients(cage, solvers, device, rng):
    vertices, faces = cage
    areas = 0.5 * np.linalg.norm(
        np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1
    )
    fractions = areas / areas.sum()
    dnjf = CageControl(vertices, faces, solver=solvers(device))
    assert _regularizer(dnjf, "add_rotation_smoothness", device) == pytest.approx(0.0, abs=1e-6)
    assert _regularizer(dnjf, "add_stretch_penalty", device) == 0.0

    rotations = dnjf.rotations.numpy() + 0.3 * rng.normal(size=(2 * len(faces), 3))
    stretches = dnjf.stretches.numpy() + 0.3 * rng.normal(size=(2 * len(faces), 3))
    dnjf.rotations.assign(rotations.astype(np.float32))
    dnjf.stretches.assign(stretches.astype(np.float32))
    pairs = face_pairs_ref(vertices, faces)

    def smoothness_ref(values):
        r = rotation_6d_ref(values[0::2], values[1::2])
        return 0.5 * sum(w * np.sum((r[f] - r[h]) ** 2) for f, h, w in pairs)

    def stretch_ref(values):
        return 0.5 * np.sum(fractions * np.sum((symmetric_ref(values) - np.eye(3)) ** 2, axis=(1, 2)))

    for term, reference, array, value in [
        ("add_rotation_smoothness", smoothness_ref, dnjf.rotations, rotations),
        ("add_stretch_penalty", stretch_ref, dnjf.stretches, stretches),
    ]:
        assert _regularizer(dnjf, term, device) == pytest.approx(reference(value), rel=1e-4)
        assert_gradient_close(array.grad.numpy(), finite_difference_gradient(reference, value.copy()))

    free = CageControl(vertices, faces, control="njf", solver=solvers(device))
    rows = free.jacobian_rows.numpy() + 0.3 * rng.normal(size=(3 * len(faces), 3))
    free.jacobian_rows.assign(rows.astype(np.float32))
    rest_jacobians = rest_jacobians_ref(vertices, faces)

    def jacobian_ref(values):
        return 0.5 * np.sum(fractions * np.sum((values.reshape(-1, 3, 3) - rest_jacobians) ** 2, axis=(1, 2)))

    assert _regularizer(free, "add_jacobian_penalty", device) == pytest.approx(jacobian_ref(rows), rel=1e-4)
    assert_gradient_close(free.jacobian_rows.grad.numpy(), finite_difference_gradient(jacobian_ref, rows.copy()))

    # Laplacian smoothness = tr(Dᵀ L D) / (2 ΣA) with L = −2 cotmatrix, gradient L D / ΣA (times weight 0.5)
    displacement = 0.1 * rng.normal(size=vertices.shape)
    deformed = wp.array(vertices + displacement, dtype=wp.vec3, device=device, requires_grad=True)
    displacement = deformed.numpy().astype(np.float64) - vertices
    laplacian = -2.0 * igl.cotmatrix(vertices, faces.astype(np.int64)).toarray()
    expected = 0.5 * np.trace(displacement.T @ laplacian @ displacement) / (2.0 * areas.sum())
    assert _regularizer(free, "laplacian", device, deformed) == pytest.approx(expected, rel=1e-4)
    assert_gradient_close(deformed.grad.numpy(), 0.5 * laplacian @ displacement / areas.sum())
    shifted = wp.array(vertices + [0.3, -1.0, 2.0], dtype=wp.vec3, device=device, requires_grad=True)
    assert _regularizer(free, "laplacian", device, shifted) == pytest.approx(0.0, abs=1e-8)

    with pytest.raises(WarpcageError, match="needs control 'dnjf'"):
        free.add_rotation_smoothness(wp.zeros(1, dtype=float, device=device))
    with pytest.raises(WarpcageError, match="shape"):
        dnjf.add_stretch_penalty(wp.zeros(2, dtype=float, device=device))


def test_poisson_round_trip(cage, solvers, device, rng):
    vertices, faces = cage
    solver = solvers(device)
    shape = vertices @ random_rotation(rng).T * [1.2, 0.8, 1.0] + 0.05 * rng.normal(size=vertices.shape) + 3.0
    gauge = shape - shape.mean(axis=0) + vertices.mean(axis=0)
    gradients = face_jacobians(vertices, faces, shape)
    assert np.all(np.linalg.det(gradients) > 0)
    np.testing.assert_allclose(solver.solve_numpy(gradients), gauge, atol=1e-10)
    for parametrisation in CONTROLS:
        shared = solver if parametrisation != "vertices" else None
        control = CageControl(vertices, faces, control=parametrisation, solver=shared, device=device)
        control.set_from_vertices(shape)
        expected = shape if parametrisation == "vertices" else gauge
        np.testing.assert_allclose(control.deformed_vertices_numpy(), expected, atol=5e-5)


def test_polar_decompose_and_slerp(rng):
    matrices = rng.normal(size=(20, 3, 3))
    rotations, stretches = polar_decompose(matrices)
    np.testing.assert_allclose(rotations @ stretches, matrices, atol=1e-12)
    np.testing.assert_allclose(
        rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    np.testing.assert_allclose(stretches, stretches.transpose(0, 2, 1), atol=1e-12)
    positive = np.linalg.det(matrices) > 0
    assert np.all(np.linalg.eigvalsh(stretches[positive]) > 0)

    axis = np.array([0.0, 0.0, 1.0])
    turn = lambda angle: quat_wxyz_to_matrix(np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis])  # noqa: E731
    np.testing.assert_allclose(slerp_rotations(np.eye(3), turn(2.0), 0.25), turn(0.5), atol=1e-12)
    np.testing.assert_allclose(slerp_rotations(turn(1.0), turn(1.0), 0.7), turn(1.0), atol=1e-12)


def test_interpolate_cages(cage, solvers, rng):
    vertices, faces = cage
    solver = solvers("cpu")
    key_a = vertices + 0.05 * rng.normal(size=vertices.shape)
    axis = np.array([1.0, 0.0, 0.0])
    rotation = quat_wxyz_to_matrix(np.r_[np.cos(0.6), np.sin(0.6) * axis])  # 1.2 rad about x
    key_b = vertices @ rotation.T + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(interpolate_cages(solver, key_a, key_b, 0.0), key_a, atol=1e-10)
    np.testing.assert_allclose(interpolate_cages(solver, key_a, key_b, 1.0), key_b, atol=1e-10)
    half_turn = quat_wxyz_to_matrix(np.r_[np.cos(0.3), np.sin(0.3) * axis])
    centroid = vertices.mean(axis=0)
    middle = interpolate_cages(solver, vertices, key_b, 0.5)
    middle_centroid = 0.5 * (centroid + key_b.mean(axis=0))  # component means move linearly
    expected = middle_centroid + (vertices - centroid) @ half_turn.T
    np.testing.assert_allclose(middle, expected, atol=1e-10)


def test_count_flipped_faces_and_quality(cage):
    vertices, faces = cage
    assert count_flipped_faces(vertices, faces, vertices) == 0
    quality = cage_quality(vertices, faces, 2.0 * vertices)
    assert quality.flipped_faces == 0
    assert quality.min_area_ratio == pytest.approx(4.0) and quality.max_area_ratio == pytest.approx(4.0)
    assert quality.volume_ratio == pytest.approx(8.0) and quality.max_anisotropy == pytest.approx(1.0)
    # a rough random deformation flips some faces: compare with the normal-dot count written out here
    rough = vertices + 0.4 * np.random.default_rng(3).normal(size=vertices.shape)
    p, q = vertices[faces], rough[faces]
    dots = np.sum(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) * np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]), 1)
    assert 0 < count_flipped_faces(vertices, faces, rough) == int(np.sum(dots < 0)) < len(faces)
    # a tetrahedron with its apex pushed through the base: the three side faces are inverted on purpose
    tetra = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet_faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    pushed = tetra.copy()
    pushed[3, 2] = -1.0
    assert count_flipped_faces(tetra, tet_faces, pushed) == 3
    assert cage_quality(tetra, tet_faces, pushed).volume_ratio == pytest.approx(-1.0)
    # a point reflection keeps every normal (not a flip by this test) but turns the cage inside out
    inside_out = cage_quality(vertices, faces, -vertices)
    assert inside_out.flipped_faces == 0 and inside_out.volume_ratio == pytest.approx(-1.0)


def test_single_triangle(device, rng):
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.9, 0.1]])
    faces = np.array([[0, 1, 2]], np.int32)
    control = CageControl(SimpleNamespace(vertices=vertices, faces=faces), device=device)  # a Cage-like object
    np.testing.assert_array_equal(control.deformed_vertices().numpy(), vertices.astype(np.float32))
    rotation = random_rotation(rng)
    control.rotations.assign(rotation[:, :2].T.astype(np.float32))
    centroid = vertices.mean(axis=0)
    np.testing.assert_allclose(
        control.deformed_vertices_numpy(), centroid + (vertices - centroid) @ rotation.T, atol=1e-5
    )
    loss = wp.full(1, 2.5, dtype=float, device=device)
    control.add_rotation_smoothness(loss)  # no adjacent pairs: nothing added
    assert loss.numpy()[0] == 2.5


def test_optimisation_with_adam_reaches_a_rotated_cage(cage, solvers, device):
    vertices, faces = cage
    control = CageControl(vertices, faces, solver=solvers(device))
    centroid = vertices.mean(axis=0)
    target = wp.array(
        centroid + (vertices - centroid) @ quat_wxyz_to_matrix(np.array([0.95, 0.0, 0.3, 0.0])).T,
        dtype=wp.vec3,
        device=device,
    )
    optimizer = warp.optim.Adam(control.parameters, lr=0.02)
    losses = []
    for _ in range(40):
        loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
        with wp.Tape() as tape:
            deformed = control.deformed_vertices()
            wp.launch(
                squared_distance_kernel, dim=len(vertices), inputs=[deformed, target], outputs=[loss], device=device
            )
            control.add_stretch_penalty(loss, weight=0.1)
        tape.backward(loss)
        optimizer.step([p.grad for p in control.parameters])
        tape.zero()
        losses.append(float(loss.numpy()[0]))
    assert losses[-1] < 0.05 * losses[0]


@wp.kernel
def squared_distance_kernel(
    values: wp.array(dtype=wp.vec3), targets: wp.array(dtype=wp.vec3), loss: wp.array(dtype=float)
):
    i = wp.tid()
    wp.atomic_add(loss, 0, wp.length_sq(values[i] - targets[i]))


def test_invalid_input_raises(cage):
    vertices, faces = cage
    with pytest.raises(CageError, match="no faces"):
        PoissonSolver(vertices, np.zeros((0, 3), np.int32), device="cpu")
    with pytest.raises(CageError, match="indices"):
        PoissonSolver(vertices, faces + 1000, device="cpu")
    with pytest.raises(CageError, match="zero area"):
        PoissonSolver(np.vstack([vertices, vertices[:1]]), np.vstack([faces, [[0, 1, len(vertices)]]]), device="cpu")
    bad = vertices.copy()
    bad[3, 1] = np.nan
    with pytest.raises(CageError, match="non-finite"):
        PoissonSolver(bad, faces, device="cpu")
    with pytest.raises(CageError, match="repeats"):
        PoissonSolver(vertices, np.vstack([faces, [[0, 0, 1]]]), device="cpu")
    with pytest.raises(CageError, match="limited"):
        PoissonSolver(vertices, faces, device="cpu", max_dense_vertices=10)
    with pytest.raises(WarpcageError, match="control must be one of"):
        CageControl(vertices, faces, control="bones")
    solver = PoissonSolver(vertices, faces, device="cpu", device_inverse=False)
    with pytest.raises(WarpcageError, match="shape"):
        solver.solve(wp.zeros(3, dtype=wp.mat33, device="cpu"))
    with pytest.raises(WarpcageError, match="another cage"):
        CageControl(vertices + 1.0, faces, solver=solver)
