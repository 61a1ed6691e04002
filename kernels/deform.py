"""Applying a cage map to splats: dense map application (and its adjoint), the rigid fallback for points
outside the cage, deformed covariances Σ' = J Σ Jᵀ and the rotation part of J by polar decomposition.

Letters: P bound points (rows of the coordinate tables), V cage vertices, F cage faces.

Every cage map (dense, float16, recomputed; Green and MVC) is evaluated on the deformed vertices relative to their
centroid o (``origin[0]``, a constant to the adjoints), with o added to f at the end:
f = o + Σ_i φ_i (v'_i - o) + Σ_j ψ_j b_j is the same map (Σ_i φ_i is the winding number, 1 inside a cage that does
not overlap itself, and then Σ_i ∇φ_i = 0 leaves J unchanged), but its sums hold vectors of the cage's size rather
than of its distance from the world origin, so f and J keep their float32 precision wherever the cage is moved.
(Green coordinates of a self-overlapping cage, where a bound point can have winding number 2, are no cage map to
rely on anyway; MVC normalises by Σ_i w_i and is exact everywhere.)
"""

import warp as wp

from warpcage.kernels.lanes import load_vec4, warp_max_float, warp_sum_mat33, warp_sum_vec3


@wp.func
def triangle_frame(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.mat33:
    """Orthonormal frame of a triangle as columns (t̂, n × t̂, n): first edge direction, in-plane normal, normal."""
    t = wp.normalize(b - a)
    n = wp.normalize(wp.cross(b - a, c - a))
    return wp.matrix_from_cols(t, wp.cross(n, t), n)


@wp.func
def polar_rotation(m: wp.mat33) -> wp.mat33:
    """Rotation factor R (det +1) of the polar decomposition m = R S, the rotation closest to m.

    From ``wp.svd3`` (m = U Σ Vᵀ): R = U Vᵀ; should U Vᵀ be a reflection (det m < 0), the axis of the
    smallest singular value (last column, ``svd3`` sorts descending) is flipped.
    """
    u = wp.mat33()
    sigma = wp.vec3()
    v = wp.mat33()
    wp.svd3(m, u, sigma, v)
    r = u @ wp.transpose(v)
    if wp.determinant(r) < 0.0:
        r = u @ wp.diag(wp.vec3(1.0, 1.0, -1.0)) @ wp.transpose(v)
    return r


# ------------------------------------------------------------------------------------------------ kernels
@wp.kernel(enable_backward=False)
def cage_centroid_kernel(vertices: wp.array(dtype=wp.vec3), lanes: int, centroid: wp.array(dtype=wp.vec3)):
    """``centroid[0]`` = the mean of ``vertices``, summed in a fixed order (launched over (1, lanes): one CUDA warp
    with lanes = 32, one thread on the CPU with lanes = 1)."""
    _, lane = wp.tid()
    total = wp.vec3()
    for i in range(lane, vertices.shape[0], lanes):
        total += vertices[i]
    total = warp_sum_vec3(total)
    if lane == 0:
        centroid[0] = total / float(vertices.shape[0])


#: Table entries each thread of the dense kernels reads per loop step (the loads of one step are independent, so a
#: thread has this many in flight; past the end of a row or chunk the last entry is read with weight 0).
DENSE_UNROLL = wp.constant(4)


@wp.func
def column_terms(
    values: wp.array2d(dtype=float),
    gradients: wp.array2d(dtype=wp.vec3),
    vectors: wp.array(dtype=wp.vec3),
    offset: wp.vec3,
    r: int,
    i: int,
):
    """(c_ri u_i, u_i ∇c_riᵀ) for table column i of row r (c = φ or ψ, u = v' − offset or b), and 0 for i past the
    row's end (column V − 1 or F − 1 is read in its place)."""
    last = values.shape[1] - 1
    column = wp.min(i, last)
    weight = wp.where(i <= last, 1.0, 0.0)
    u = vectors[column] - offset
    return (weight * values[r, column]) * u, wp.outer(u, weight * gradients[r, column])


@wp.func
def row_sums(
    values: wp.array2d(dtype=float),
    gradients: wp.array2d(dtype=wp.vec3),
    vectors: wp.array(dtype=wp.vec3),
    offset: wp.vec3,
    r: int,
    lane: int,
    lanes: int,
):
    """(Σ_i c_ri u_i, Σ_i u_i ∇c_riᵀ) with u_i = ``vectors[i]`` − ``offset`` over the columns i = lane,
    lane + lanes, … of table row r (``DENSE_UNROLL`` of them per step)."""
    f = wp.vec3()
    jac = wp.mat33()
    for first in range(lane, values.shape[1], DENSE_UNROLL * lanes):
        for u in range(DENSE_UNROLL):
            value, outer = column_terms(values, gradients, vectors, offset, r, first + u * lanes)
            f += value
            jac += outer
    return f, jac


@wp.func
def row_adjoints(
    values: wp.array2d(dtype=float),
    gradients: wp.array2d(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    r: int,
    stop: int,
    k: int,
):
    """(c_rk adj_f, adj_J ∇c_rk) of table row r, column k, and 0 for r at or past ``stop`` (row stop − 1 is read
    in its place)."""
    row_index = wp.min(r, stop - 1)
    weight = wp.where(r < stop, 1.0, 0.0)
    row = target_index[row_index]
    value = weight * values[row_index, k]
    return value * adj_means[row], adj_jacobians[row] @ (weight * gradients[row_index, k])


@wp.func
def column_adjoint_sums(
    values: wp.array2d(dtype=float),
    gradients: wp.array2d(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    start: int,
    stop: int,
    k: int,
):
    """(Σ_r c_rk adj_f, Σ_r adj_J ∇c_rk) over the table rows r in [start, stop), column k (``DENSE_UNROLL`` rows
    per step)."""
    acc_value = wp.vec3()
    acc_gradient = wp.vec3()
    for first in range(start, stop, DENSE_UNROLL):
        for u in range(DENSE_UNROLL):
            r = first + u
            value, gradient = row_adjoints(values, gradients, target_index, adj_means, adj_jacobians, r, stop, k)
            acc_value += value
            acc_gradient += gradient
    return acc_value, acc_gradient


@wp.kernel(enable_backward=False)
def apply_dense_map_kernel(
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    deformed_vertices: wp.array(dtype=wp.vec3),
    face_vectors: wp.array(dtype=wp.vec3),
    origin: wp.array(dtype=wp.vec3),
    lanes: int,
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """Dense mode: f = o + Σ_i φ_i v'_i + Σ_j ψ_j b_j and J = Σ_i v'_i ∇φ_iᵀ + Σ_j b_j ∇ψ_jᵀ per point, with the
    deformed vertices v'_i relative to their centroid o = ``origin[0]`` (module doc).

    ``phi`` (P, V), ``psi`` (P, F) (F = 0 for MVC), gradients alike; ``face_vectors`` b_j (F,) (Green: s_j n'_j).
    Point r is written to row ``target_index[r]``. Launched over (P, lanes): on CUDA lanes = 32, one warp per
    point, lane l summing columns l, l + 32, … (``DENSE_UNROLL`` of them per step) so the warp reads each table
    row coalesced, then a shuffle reduction; on the CPU lanes = 1 (the reductions are the identity there).
    """
    r, lane = wp.tid()
    f_phi, jac_phi = row_sums(phi, grad_phi, deformed_vertices, origin[0], r, lane, lanes)
    f_psi, jac_psi = row_sums(psi, grad_psi, face_vectors, wp.vec3(), r, lane, lanes)
    f_x = f_phi + f_psi
    jac = jac_phi + jac_psi
    f_x = warp_sum_vec3(f_x)
    jac = warp_sum_mat33(jac)
    if lane == 0:
        means[target_index[r]] = origin[0] + f_x
        jacobians[target_index[r]] = jac


@wp.kernel(enable_backward=False)
def apply_dense_map_backward_kernel(
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    chunk_size: int,
    adj_deformed_vertices: wp.array(dtype=wp.vec3),
    adj_face_vectors: wp.array(dtype=wp.vec3),
):
    """Adjoint of :func:`apply_dense_map_kernel`: adj v'_i += Σ_p φ_pi adj_f_p + adj_J_p ∇φ_pi, likewise b_j.

    Launched over (point chunks, V + F): thread (c, k) sums column k over the points of chunk c
    (``DENSE_UNROLL`` rows per step; adjacent threads read adjacent columns) and adds the sum with one atomic.
    """
    c, k = wp.tid()
    num_vertices = phi.shape[1]
    start = c * chunk_size
    stop = wp.min(start + chunk_size, phi.shape[0])
    if k < num_vertices:
        value, gradient = column_adjoint_sums(phi, grad_phi, target_index, adj_means, adj_jacobians, start, stop, k)
        wp.atomic_add(adj_deformed_vertices, k, value + gradient)
    else:
        j = k - num_vertices
        value, gradient = column_adjoint_sums(psi, grad_psi, target_index, adj_means, adj_jacobians, start, stop, j)
        wp.atomic_add(adj_face_vectors, j, value + gradient)


@wp.kernel(enable_backward=False)
def apply_dense_map_backward_rows_kernel(
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    adj_deformed_vertices: wp.array(dtype=wp.vec3),
    adj_face_vectors: wp.array(dtype=wp.vec3),
):
    """The same adjoint as :func:`apply_dense_map_backward_kernel`, one thread per point reading its table row
    contiguously and scattering with atomics: the layout for the CPU, where threads run one after another and
    column-wise reads would stride through memory."""
    r = wp.tid()
    row = target_index[r]
    adj_f = adj_means[row]
    adj_j = adj_jacobians[row]
    for i in range(phi.shape[1]):
        adj_v = phi[r, i] * adj_f + adj_j @ grad_phi[r, i]
        wp.atomic_add(adj_deformed_vertices, i, adj_v)
    for j in range(psi.shape[1]):
        adj_b = psi[r, j] * adj_f + adj_j @ grad_psi[r, j]
        wp.atomic_add(adj_face_vectors, j, adj_b)


@wp.kernel(enable_backward=False)
def largest_magnitudes_kernel(
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
    lanes: int,
    row_largest: wp.array(dtype=wp.vec4),
):
    """row_largest[r] = (max |φ|, max |ψ|, max |∇φ| component, max |∇ψ| component) over row r. Launched over
    (P, lanes) like :func:`apply_dense_map_kernel` (a warp per row on CUDA, coalesced reads)."""
    r, lane = wp.tid()
    m = wp.vec4()
    for i in range(lane, phi.shape[1], lanes):
        g = grad_phi[r, i]
        m[0] = wp.max(m[0], wp.abs(phi[r, i]))
        m[2] = wp.max(m[2], wp.max(wp.abs(g[0]), wp.max(wp.abs(g[1]), wp.abs(g[2]))))
    for j in range(lane, psi.shape[1], lanes):
        g = grad_psi[r, j]
        m[1] = wp.max(m[1], wp.abs(psi[r, j]))
        m[3] = wp.max(m[3], wp.max(wp.abs(g[0]), wp.max(wp.abs(g[1]), wp.abs(g[2]))))
    m = wp.vec4(warp_max_float(m[0]), warp_max_float(m[1]), warp_max_float(m[2]), warp_max_float(m[3]))
    if lane == 0:
        row_largest[r] = m


# ---------------------------------------------------------------- float16 copies, packed
# The loop's float16 copies hold one 8-byte record per table entry, (∇c / s_∇, c / s), in one table of P rows: the
# V vertex columns (c = φ) then the F face columns (c = ψ), so that a single load gives an entry's value and gradient
# and every column is read the same way. Each half is divided by its largest magnitude (``scales`` =
# (s_φ, s_ψ, s_∇φ, s_∇ψ)), so that no entry overflows. The table has an even number of columns (a zero record
# pads an odd V + F), so that its forward reads two records with one 16-byte load.
#: Columns each thread of :func:`apply_packed_map_backward_kernel` sums: a row's adjoint (12 floats) is loaded once
#: for all of them.
PACKED_BACKWARD_COLUMNS = wp.constant(4)
#: Record pairs each lane of :func:`apply_packed_map_kernel` loads per row and step.
PACKED_FORWARD_UNROLL = wp.constant(2)


@wp.kernel(enable_backward=False)
def pack_half_tables_kernel(
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
    inverse_scales: wp.vec4,
    terms: wp.array2d(dtype=wp.vec4h),
):
    """The packed float16 records (∇φ/s_∇φ, φ/s_φ) in columns [0, V) and (∇ψ/s_∇ψ, ψ/s_ψ) in [V, V + F), zeros in
    the padding column (if any). Launched over the table's shape."""
    r, k = wp.tid()
    num_vertices = phi.shape[1]
    if k < num_vertices:
        g = grad_phi[r, k] * inverse_scales[2]
        terms[r, k] = wp.vec4h(wp.vec4(g[0], g[1], g[2], phi[r, k] * inverse_scales[0]))
    elif k < num_vertices + psi.shape[1]:
        g = grad_psi[r, k - num_vertices] * inverse_scales[3]
        terms[r, k] = wp.vec4h(wp.vec4(g[0], g[1], g[2], psi[r, k - num_vertices] * inverse_scales[1]))
    else:
        terms[r, k] = wp.vec4h()


@wp.func_native(
    """
    const wp::vec_t<4, wp::half>* record = wp::address(terms, r, k);
#if defined(__CUDA_ARCH__)
    const uint2 bits = *reinterpret_cast<const uint2*>(record);  // one 8-byte load (records are 8-byte aligned)
    wp::half h[4];
    h[0].u = (unsigned short)(bits.x & 0xffffu);
    h[1].u = (unsigned short)(bits.x >> 16);
    h[2].u = (unsigned short)(bits.y & 0xffffu);
    h[3].u = (unsigned short)(bits.y >> 16);
    return wp::vec_t<4, wp::float32>(wp::half_to_float(h[0]), wp::half_to_float(h[1]), wp::half_to_float(h[2]),
                                     wp::half_to_float(h[3]));
#else
    return wp::vec_t<4, wp::float32>(wp::half_to_float(record->c[0]), wp::half_to_float(record->c[1]),
                                     wp::half_to_float(record->c[2]), wp::half_to_float(record->c[3]));
#endif
"""
)
def load_record(terms: wp.array2d(dtype=wp.vec4h), r: int, k: int) -> wp.vec4:
    """Record (r, k) of a packed table as float32, read with one 8-byte load on CUDA (Warp's own vec4h read is
    four 2-byte loads). The records must be 8-byte aligned: a contiguous table from ``wp.empty``/``wp.zeros``."""


#: Two records of a packed table as float32, one a row.
record_pair = wp.types.matrix(shape=(2, 4), dtype=wp.float32)


@wp.func_native(
    """
    const wp::vec_t<4, wp::half>* record = wp::address(terms, r, k);
    wp::half h[8];
#if defined(__CUDA_ARCH__)
    const uint4 bits = *reinterpret_cast<const uint4*>(record);  // one 16-byte load
    const unsigned int words[4] = {bits.x, bits.y, bits.z, bits.w};
    for (int i = 0; i < 4; ++i) {
        h[2 * i].u = (unsigned short)(words[i] & 0xffffu);
        h[2 * i + 1].u = (unsigned short)(words[i] >> 16);
    }
#else
    for (int i = 0; i < 4; ++i) {
        h[i] = record[0].c[i];
        h[4 + i] = record[1].c[i];
    }
#endif
    wp::mat_t<2, 4, wp::float32> pair;
    for (int i = 0; i < 4; ++i) {
        pair.data[0][i] = wp::half_to_float(h[i]);
        pair.data[1][i] = wp::half_to_float(h[4 + i]);
    }
    return pair;
"""
)
def load_record_pair(terms: wp.array2d(dtype=wp.vec4h), r: int, k: int) -> record_pair:
    """Records (r, k) and (r, k + 1) of a packed table as the rows of a 2 × 4 float32 matrix, read with one 16-byte
    load on CUDA. k must be even and the table contiguous with an even number of columns (16-byte aligned pairs)."""


@wp.kernel(enable_backward=False)
def scale_cage_vectors_kernel(
    deformed_vertices: wp.array(dtype=wp.vec3),
    face_vectors: wp.array(dtype=wp.vec3),
    scales: wp.vec4,
    origin: wp.array(dtype=wp.vec3),
    scaled: wp.array(dtype=wp.vec4),
):
    """scaled[k] = (s_∇ u_k, s / s_∇) for the packed table's column k, u the deformed vertices (relative to
    ``origin[0]``) then the face vectors and (s, s_∇) the column's scales (:func:`column_scales`); zeros past the
    V + F columns, so that :func:`apply_packed_map_kernel` needs no scale and no tail test. Launched over
    ``scaled``."""
    k = wp.tid()
    num_vertices = deformed_vertices.shape[0]
    if k < num_vertices:
        u = (deformed_vertices[k] - origin[0]) * scales[2]
        scaled[k] = wp.vec4(u[0], u[1], u[2], scales[0] / scales[2])
    elif k < num_vertices + face_vectors.shape[0]:
        u = face_vectors[k - num_vertices] * scales[3]
        scaled[k] = wp.vec4(u[0], u[1], u[2], scales[1] / scales[3])
    else:
        scaled[k] = wp.vec4()


@wp.func
def column_scales(scales: wp.vec4, num_vertices: int, k: int) -> wp.vec2:
    """(value scale, gradient scale) of packed column k: (s_φ, s_∇φ) for a vertex column, (s_ψ, s_∇ψ) for a face."""
    if k < num_vertices:
        return wp.vec2(scales[0], scales[2])
    return wp.vec2(scales[1], scales[3])


@wp.func
def add_record_pair(f_x: wp.vec3, jac: wp.mat33, even: wp.vec4, odd: wp.vec4, pair: record_pair):
    """(f, J) plus the terms of two adjacent columns: f += (s/s_∇ · c) (s_∇ u), J += (s_∇ u) ∇cᵀ for each, with
    ``even``/``odd`` = (s_∇ u, s/s_∇) (:func:`scale_cage_vectors_kernel`) and the rows of ``pair`` = (∇c, c) as
    stored."""
    u = wp.vec3(even[0], even[1], even[2])
    v = wp.vec3(odd[0], odd[1], odd[2])
    # one term at a time, so that every product is fused into its sum (FMA)
    f_x += (even[3] * pair[0, 3]) * u
    f_x += (odd[3] * pair[1, 3]) * v
    jac += wp.outer(u, wp.vec3(pair[0, 0], pair[0, 1], pair[0, 2]))
    jac += wp.outer(v, wp.vec3(pair[1, 0], pair[1, 1], pair[1, 2]))
    return f_x, jac


@wp.kernel(enable_backward=False)
def apply_packed_map_kernel(
    terms: wp.array2d(dtype=wp.vec4h),
    target_index: wp.array(dtype=int),
    scaled: wp.array(dtype=wp.vec4),
    origin: wp.array(dtype=wp.vec3),
    lanes: int,
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """:func:`apply_dense_map_kernel` from the packed float16 table: f = o + Σ_k s_k c_k u_k, J = Σ_k s∇_k u_k ∇c_kᵀ
    over its columns k, with the cage vectors scaled by their column's scales (:func:`scale_cage_vectors_kernel`;
    ``scaled`` holds at least the table's columns + 2 · ``PACKED_FORWARD_UNROLL`` · ``lanes`` entries).

    Launched over (⌈P / 2⌉, lanes): the ``lanes`` threads w sum table rows 2w and 2w + 1 together, lane l reading
    the column pairs (2l, 2l + 1), (2l + 2·lanes, …), … of both, two records with one load, so that each scaled
    vector it loads serves two rows; then a shuffle reduction per row (CUDA: lanes = 32; the CPU: lanes = 1).
    """
    w, lane = wp.tid()
    last_row = terms.shape[0] - 1
    row_a = wp.min(2 * w, last_row)
    row_b = wp.min(2 * w + 1, last_row)  # an odd P's last warp sums its last row twice and writes it once
    last = terms.shape[1] - 2
    f_a = wp.vec3()
    f_b = wp.vec3()
    jac_a = wp.mat33()
    jac_b = wp.mat33()
    for first in range(2 * lane, terms.shape[1], 2 * PACKED_FORWARD_UNROLL * lanes):
        for u in range(PACKED_FORWARD_UNROLL):
            k = first + 2 * u * lanes
            column = wp.min(k, last)  # past the table: the last pair again, times zero vectors
            even = load_vec4(scaled, k)
            odd = load_vec4(scaled, k + 1)
            f_a, jac_a = add_record_pair(f_a, jac_a, even, odd, load_record_pair(terms, row_a, column))
            f_b, jac_b = add_record_pair(f_b, jac_b, even, odd, load_record_pair(terms, row_b, column))
    f_a = warp_sum_vec3(f_a)
    jac_a = warp_sum_mat33(jac_a)
    f_b = warp_sum_vec3(f_b)
    jac_b = warp_sum_mat33(jac_b)
    if lane == 0:
        means[target_index[row_a]] = origin[0] + f_a
        jacobians[target_index[row_a]] = jac_a
        if row_b != row_a:
            means[target_index[row_b]] = origin[0] + f_b
            jacobians[target_index[row_b]] = jac_b


@wp.kernel(enable_backward=False)
def gather_row_adjoints_kernel(
    target_index: wp.array(dtype=int),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    adjoint_rows: wp.array(dtype=wp.vec4),
):
    """Row r's adjoint (∂L/∂f, ∂L/∂J of point target_index[r]) as three vec4 at 3r … 3r + 2: (f0, f1, f2, J00),
    (J01, J02, J10, J11), (J12, J20, J21, J22) — in table-row order, so the backward reads it with three
    independent 16-byte loads."""
    r = wp.tid()
    row = target_index[r]
    f = adj_means[row]
    j = adj_jacobians[row]
    adjoint_rows[3 * r] = wp.vec4(f[0], f[1], f[2], j[0, 0])
    adjoint_rows[3 * r + 1] = wp.vec4(j[0, 1], j[0, 2], j[1, 0], j[1, 1])
    adjoint_rows[3 * r + 2] = wp.vec4(j[1, 2], j[2, 0], j[2, 1], j[2, 2])


@wp.func
def row_adjoint(adjoint_rows: wp.array(dtype=wp.vec4), r: int):
    """(∂L/∂f, ∂L/∂J) of table row r from :func:`gather_row_adjoints_kernel`'s records."""
    a = load_vec4(adjoint_rows, 3 * r)
    b = load_vec4(adjoint_rows, 3 * r + 1)
    c = load_vec4(adjoint_rows, 3 * r + 2)
    return wp.vec3(a[0], a[1], a[2]), wp.mat33(a[3], b[0], b[1], b[2], b[3], c[0], c[1], c[2], c[3])


@wp.kernel(enable_backward=False)
def apply_packed_map_backward_kernel(
    terms: wp.array2d(dtype=wp.vec4h),
    num_vertices: int,
    num_columns: int,
    scales: wp.vec4,
    adjoint_rows: wp.array(dtype=wp.vec4),
    chunk_size: int,
    groups: int,
    adj_deformed_vertices: wp.array(dtype=wp.vec3),
    adj_face_vectors: wp.array(dtype=wp.vec3),
):
    """Adjoint of :func:`apply_packed_map_kernel` (the sums of :func:`apply_dense_map_backward_kernel`).

    Launched over (point chunks, ``groups``): thread (c, g) sums the columns g, g + groups, …
    (``PACKED_BACKWARD_COLUMNS`` of them) over the rows of chunk c, reading each row's adjoint
    (:func:`gather_row_adjoints_kernel`) once for all of them; adjacent threads read adjacent columns, and every
    column is read the same way (one table: no branch in the loop). One atomic per column.
    """
    c, g = wp.tid()
    last = num_columns - 1  # V + F - 1: the padding column, if any, is not read
    start = c * chunk_size
    stop = wp.min(start + chunk_size, terms.shape[0])
    value_sums = wp.matrix(shape=(PACKED_BACKWARD_COLUMNS, 3), dtype=float)
    gradient_sums = wp.matrix(shape=(PACKED_BACKWARD_COLUMNS, 3), dtype=float)
    for r in range(start, stop):
        adj_f, adj_j = row_adjoint(adjoint_rows, r)
        for m in range(PACKED_BACKWARD_COLUMNS):
            entry = load_record(terms, r, wp.min(g + m * groups, last))
            value_sums[m] = value_sums[m] + entry[3] * adj_f
            gradient_sums[m] = gradient_sums[m] + adj_j @ wp.vec3(entry[0], entry[1], entry[2])
    for m in range(PACKED_BACKWARD_COLUMNS):
        k = g + m * groups
        if k <= last:
            scale = column_scales(scales, num_vertices, k)
            total = scale[0] * value_sums[m] + scale[1] * gradient_sums[m]
            if k < num_vertices:
                wp.atomic_add(adj_deformed_vertices, k, total)
            else:
                wp.atomic_add(adj_face_vectors, k - num_vertices, total)


@wp.kernel
def apply_rigid_face_map_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    face_index: wp.array(dtype=int),
    rest_vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    deformed_vertices: wp.array(dtype=wp.vec3),
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """Points outside the cage follow face ``face_index[r]`` rigidly: x' = R (x - c) + c', J = R.

    R maps the rest face frame onto the deformed one (:func:`triangle_frame`), c / c' are the face centroids.
    Loop-free, so the Tape differentiates it w.r.t. ``deformed_vertices``.
    """
    r = wp.tid()
    f = faces[face_index[r]]
    a = rest_vertices[f[0]]
    b = rest_vertices[f[1]]
    c = rest_vertices[f[2]]
    a2 = deformed_vertices[f[0]]
    b2 = deformed_vertices[f[1]]
    c2 = deformed_vertices[f[2]]
    rot = triangle_frame(a2, b2, c2) @ wp.transpose(triangle_frame(a, b, c))
    third = 1.0 / 3.0
    means[target_index[r]] = rot @ (points[r] - (a + b + c) * third) + (a2 + b2 + c2) * third
    jacobians[target_index[r]] = rot


@wp.kernel
def hold_static_points_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """Points outside the cage under the ``"static"`` policy stay where they are: x' = x, J = I."""
    r = wp.tid()
    means[target_index[r]] = points[r]
    jacobians[target_index[r]] = wp.identity(n=3, dtype=float)


@wp.kernel
def blend_into_band_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    band_weights: wp.array(dtype=float),
    band_gradients: wp.array(dtype=wp.vec3),
    mapped_means: wp.array(dtype=wp.vec3),
    mapped_jacobians: wp.array(dtype=wp.mat33),
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """The transition band of the ``"static"`` policy: x' = x + w (f(x) − x), J' = I + w (J − I) + (f(x) − x) ∇wᵀ.

    w rises smoothly from 0 at the cage surface to 1 at the band's inner edge (``band_weights``, ∇w in
    ``band_gradients``), so the map meets the static outside without a seam. Loop-free: the Tape
    differentiates it.
    """
    r = wp.tid()
    t = target_index[r]
    x = points[r]
    w = band_weights[r]
    shift = mapped_means[t] - x
    identity = wp.identity(n=3, dtype=float)
    means[t] = x + w * shift
    jacobians[t] = identity + w * (mapped_jacobians[t] - identity) + wp.outer(shift, band_gradients[r])


@wp.kernel
def deform_covariances_kernel(
    covariances: wp.array(dtype=wp.mat33),
    jacobians: wp.array(dtype=wp.mat33),
    deformed_covariances: wp.array(dtype=wp.mat33),
):
    """Σ'_n = J_n Σ_n J_nᵀ (loop-free: the Tape differentiates it w.r.t. Σ and J)."""
    n = wp.tid()
    jac = jacobians[n]
    deformed_covariances[n] = jac @ covariances[n] @ wp.transpose(jac)


@wp.kernel(enable_backward=False)
def polar_rotations_kernel(jacobians: wp.array(dtype=wp.mat33), rotations: wp.array(dtype=wp.mat33)):
    """Rotation factor of each Jacobian's polar decomposition (:func:`polar_rotation`)."""
    n = wp.tid()
    rotations[n] = polar_rotation(jacobians[n])
