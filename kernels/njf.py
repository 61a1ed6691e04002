"""Warp kernels of cage control by (decomposed) Neural Jacobian Fields and the cage Poisson solve.

Letters: V cage vertices, F cage faces, C row chunks of the dense solve.

Per face i with corners (v0, v1, v2), ``g_k`` is the gradient of the hat function of corner k on the rest
triangle (a row of ``igl.grad``), ``w_i`` the face weight (twice the rest area, the diagonal of the mass
matrix M) and ``J_i = I - n nᵀ`` the rest per-face Jacobian. A target Jacobian ``T_i`` (3×3) enters the
Poisson system ``L x = Gᵀ M vec(T)`` through ``rhs[v] = Σ_(i ∋ v) w_i T_i g_(i,v)`` (Aigerman et al. 2022,
"Neural Jacobian Fields", eq. 3–5).

Parameter layouts (flat vec3 arrays, so the device Adam of ``warpcage.optimize`` can update them):

* 6D rotations (Zhou et al. 2019, "On the continuity of rotation representations"): ``[2F]`` vec3, the
  pair ``(a1, a2)`` of face i at ``2i, 2i + 1``; identity at ``a1 = (1, 0, 0), a2 = (0, 1, 0)``.
* Symmetric stretches: ``[2F]`` vec3, the diagonal ``(s_xx, s_yy, s_zz)`` at ``2i`` and the off-diagonal
  ``(s_xy, s_xz, s_yz)`` at ``2i + 1``; identity at ``(1, 1, 1), (0, 0, 0)``.
* Free Jacobians: ``[3F]`` vec3, the rows of face i's 3×3 matrix at ``3i .. 3i + 2``.

The Poisson kernels (``assemble_poisson_rhs_kernel``, ``multiply_symmetric_partial_kernel``,
``sum_partials_kernel``, ``assemble_poisson_rhs_adjoint_kernel``) have their adjoints written by hand in
``warpcage.cage_control`` (they loop over corners / matrix rows); every other kernel here is loop-free and
differentiated by the Tape.
"""

from __future__ import annotations

import warp as wp


@wp.func
def rotation_from_6d(a1: wp.vec3, a2: wp.vec3) -> wp.mat33:
    """Rotation [b1 b2 b3] (columns) from two 3-vectors by Gram–Schmidt (Zhou et al. 2019, eq. 15)."""
    b1 = wp.normalize(a1)
    b2 = wp.normalize(a2 - wp.dot(b1, a2) * b1)
    b3 = wp.cross(b1, b2)
    return wp.matrix_from_cols(b1, b2, b3)


@wp.func
def symmetric_from_6(diagonal: wp.vec3, off_diagonal: wp.vec3) -> wp.mat33:
    """Symmetric 3×3 matrix from its diagonal (xx, yy, zz) and off-diagonal (xy, xz, yz) entries."""
    return wp.mat33(
        diagonal[0],
        off_diagonal[0],
        off_diagonal[1],
        off_diagonal[0],
        diagonal[1],
        off_diagonal[2],
        off_diagonal[1],
        off_diagonal[2],
        diagonal[2],
    )


@wp.func
def rows_to_matrix(r0: wp.vec3, r1: wp.vec3, r2: wp.vec3) -> wp.mat33:
    """3×3 matrix with rows r0, r1, r2."""
    return wp.matrix_from_rows(r0, r1, r2)


@wp.func
def face_displacement_gradient(d0: wp.vec3, d1: wp.vec3, d2: wp.vec3, gradients: wp.mat33) -> wp.mat33:
    """Per-face gradient Σ_k d_k g_kᵀ of a piecewise-linear vector field (rows of ``gradients`` are g_k)."""
    return wp.outer(d0, gradients[0]) + wp.outer(d1, gradients[1]) + wp.outer(d2, gradients[2])


@wp.kernel
def compose_dnjf_targets_kernel(
    rotations: wp.array(dtype=wp.vec3),
    stretches: wp.array(dtype=wp.vec3),
    rest_jacobians: wp.array(dtype=wp.mat33),
    targets: wp.array(dtype=wp.mat33),
):
    """Decomposed NJF targets T_i = R(a_i) S(s_i) J_i, one thread per face (differentiated by the Tape)."""
    f = wp.tid()
    rotation = rotation_from_6d(rotations[2 * f], rotations[2 * f + 1])
    stretch = symmetric_from_6(stretches[2 * f], stretches[2 * f + 1])
    targets[f] = rotation @ stretch @ rest_jacobians[f]


@wp.kernel
def gather_jacobian_rows_kernel(
    rows: wp.array(dtype=wp.vec3),
    targets: wp.array(dtype=wp.mat33),
):
    """Free NJF targets: T_i from its three rows ``rows[3i .. 3i + 2]``, one thread per face."""
    f = wp.tid()
    targets[f] = rows_to_matrix(rows[3 * f], rows[3 * f + 1], rows[3 * f + 2])


@wp.kernel
def offset_vertices_kernel(
    rest_vertices: wp.array(dtype=wp.vec3),
    offsets: wp.array(dtype=wp.vec3),
    free: wp.array(dtype=float),
    vertices: wp.array(dtype=wp.vec3),
):
    """Direct vertex control: x_v = rest_v + free_v · offset_v (free_v = 0 pins vertex v), one thread per vertex."""
    v = wp.tid()
    vertices[v] = rest_vertices[v] + free[v] * offsets[v]


@wp.kernel
def translate_vertices_kernel(
    vertices: wp.array(dtype=wp.vec3),
    translation: wp.array(dtype=wp.vec3),
    moved: wp.array(dtype=wp.vec3),
):
    """moved_i = vertices_i + translation[0]: one rigid translation of the whole cage."""
    i = wp.tid()
    moved[i] = vertices[i] + translation[0]


@wp.kernel(enable_backward=False)
def assemble_poisson_rhs_kernel(
    targets: wp.array(dtype=wp.mat33),
    reference_targets: wp.array(dtype=wp.mat33),
    face_gradients: wp.array(dtype=wp.mat33),
    face_weights: wp.array(dtype=float),
    corner_offsets: wp.array(dtype=int),
    corner_faces: wp.array(dtype=int),
    corner_slots: wp.array(dtype=int),
    rhs: wp.array(dtype=wp.vec3),
):
    """rhs[v] = Σ_(i ∋ v) w_i (T_i − T_ref,i) g_(i,v): the Poisson right-hand side of a target change.

    One thread per vertex gathers over its incident face corners (CSR ``corner_offsets`` [V + 1] into
    ``corner_faces`` / ``corner_slots``, sorted by face), so the sum order is fixed: deterministic on
    every device. Adjoint: ``assemble_poisson_rhs_adjoint_kernel``.
    """
    v = wp.tid()
    total = wp.vec3()
    for c in range(corner_offsets[v], corner_offsets[v + 1]):
        f = corner_faces[c]
        change = targets[f] - reference_targets[f]
        total += face_weights[f] * (change @ face_gradients[f][corner_slots[c]])
    rhs[v] = total


@wp.kernel(enable_backward=False)
def assemble_poisson_rhs_adjoint_kernel(
    adj_rhs: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    face_gradients: wp.array(dtype=wp.mat33),
    face_weights: wp.array(dtype=float),
    adj_targets: wp.array(dtype=wp.mat33),
):
    """Adjoint of ``assemble_poisson_rhs_kernel``: adj_T_i += w_i Σ_k adj_rhs[v_k] g_kᵀ, one thread per face."""
    f = wp.tid()
    tri = faces[f]
    adj = face_displacement_gradient(adj_rhs[tri[0]], adj_rhs[tri[1]], adj_rhs[tri[2]], face_gradients[f])
    adj_targets[f] = adj_targets[f] + face_weights[f] * adj


@wp.kernel(enable_backward=False)
def multiply_symmetric_partial_kernel(
    matrix: wp.array2d(dtype=float),
    vector: wp.array(dtype=wp.vec3),
    chunk_length: int,
    read_columns: int,
    partial: wp.array2d(dtype=wp.vec3),
):
    """partial[c, r] = Σ_(k in chunk c) A[r, k] x_k for a symmetric V×V matrix A, thread (chunk, row).

    Because A is symmetric, A[r, k] may be read as A[k, r]: ``read_columns = 1`` makes neighbouring
    threads (neighbouring rows) read neighbouring addresses (coalesced on CUDA); ``read_columns = 0``
    walks one row contiguously (cache friendly for the one-thread CPU backend). Finish with
    ``sum_partials_kernel``; the sums are in a fixed order, so the product is deterministic.
    """
    chunk, row = wp.tid()
    count = vector.shape[0]
    start = chunk * chunk_length
    end = wp.min(start + chunk_length, count)
    total = wp.vec3()
    for k in range(start, end):
        i = wp.where(read_columns != 0, k, row)
        j = wp.where(read_columns != 0, row, k)
        total += matrix[i, j] * vector[k]
    partial[chunk, row] = total


@wp.kernel(enable_backward=False)
def sum_partials_kernel(
    partial: wp.array2d(dtype=wp.vec3),
    base: wp.array(dtype=wp.vec3),
    result: wp.array(dtype=wp.vec3),
):
    """result[r] = base[r] + Σ_c partial[c, r], one thread per row (chunks summed in order)."""
    row = wp.tid()
    total = base[row]
    for c in range(partial.shape[0]):
        total += partial[c, row]
    result[row] = total


@wp.kernel
def rotation_smoothness_loss_kernel(
    rotations: wp.array(dtype=wp.vec3),
    face_pairs: wp.array(dtype=wp.vec2i),
    pair_weights: wp.array(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss[0] += weight · w_e ‖R_i − R_j‖²_F for each pair e = (i, j) of faces sharing an edge."""
    e = wp.tid()
    pair = face_pairs[e]
    r_i = rotation_from_6d(rotations[2 * pair[0]], rotations[2 * pair[0] + 1])
    r_j = rotation_from_6d(rotations[2 * pair[1]], rotations[2 * pair[1] + 1])
    difference = r_i - r_j
    wp.atomic_add(loss, 0, weight * pair_weights[e] * wp.ddot(difference, difference))


@wp.kernel
def stretch_deviation_loss_kernel(
    stretches: wp.array(dtype=wp.vec3),
    area_fractions: wp.array(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss[0] += weight · (A_i / ΣA) ‖S_i − I‖²_F, one thread per face."""
    f = wp.tid()
    deviation = symmetric_from_6(stretches[2 * f], stretches[2 * f + 1]) - wp.identity(3, dtype=float)
    wp.atomic_add(loss, 0, weight * area_fractions[f] * wp.ddot(deviation, deviation))


@wp.kernel
def jacobian_deviation_loss_kernel(
    rows: wp.array(dtype=wp.vec3),
    rest_jacobians: wp.array(dtype=wp.mat33),
    area_fractions: wp.array(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss[0] += weight · (A_i / ΣA) ‖M_i − J_i‖²_F for free Jacobians given by rows, one thread per face."""
    f = wp.tid()
    deviation = rows_to_matrix(rows[3 * f], rows[3 * f + 1], rows[3 * f + 2]) - rest_jacobians[f]
    wp.atomic_add(loss, 0, weight * area_fractions[f] * wp.ddot(deviation, deviation))


@wp.kernel
def displacement_dirichlet_loss_kernel(
    vertices: wp.array(dtype=wp.vec3),
    rest_vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    face_gradients: wp.array(dtype=wp.mat33),
    area_fractions: wp.array(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss[0] += weight · (A_i / ΣA) ‖∇_i (x − x_rest)‖²_F, one thread per face.

    Summed over faces this is the cotangent-Laplacian energy of the displacement x − x_rest.
    """
    f = wp.tid()
    tri = faces[f]
    gradient = face_displacement_gradient(
        vertices[tri[0]] - rest_vertices[tri[0]],
        vertices[tri[1]] - rest_vertices[tri[1]],
        vertices[tri[2]] - rest_vertices[tri[2]],
        face_gradients[f],
    )
    wp.atomic_add(loss, 0, weight * area_fractions[f] * wp.ddot(gradient, gradient))
