"""3D mean value coordinates of a closed triangle cage, with analytic gradients, in Warp.

Ju, Schaefer, Warren, "Mean Value Coordinates for Closed Triangular Meshes", SIGGRAPH 2005, with a robust
treatment of faces coplanar with the query point (see :func:`mvc_face_terms`). Per face (p0, p1, p2) and
query x, with u_i = (p_i - x)/d_i:

    mean vector  m = ½ Σ_edges θ_ab (u_a × u_b)/|u_a × u_b|      (θ_ab = ∠(u_a, u_b))
    λ = [u0 u1 u2]⁻¹ m,   ŵ_i = λ_i / d_i,   w_i = ŵ_i / Σ ŵ      (normalised over the whole cage)

The orientation of u_a × u_b makes the contribution of a back-facing triangle negative, as in Ju's
sign(det[u0, u1, u2]). Gradients follow by the chain rule with ∂u_i/∂x = -(I - u_i u_iᵀ)/d_i,
∇θ_ab = (n × u_a)/d_a + (u_b × n)/d_b, ∂n/∂x = (I - n nᵀ) ∂(u_a × u_b)/∂x / |u_a × u_b|,
∂λ/∂x = M⁻¹ (∂m/∂x - Σ_i λ_i ∂u_i/∂x) (cf. Thiery, Tierny, Boubekeur 2013 for another derivation).

Per-face terms are evaluated in float64: λ divides by det[u0, u1, u2], which vanishes on the face's plane,
so the terms cancel near it (float32 loses them entirely). Results are stored as float32.
"""

import warp as wp

#: Plane offset |h| / min_i d_i at or below which a face is treated as coplanar with the query point.
MVC_COPLANAR_TOLERANCE = wp.constant(wp.float64(3.0e-4))
#: Step δ / min_i d_i of the off-plane evaluations used for (nearly) coplanar faces.
MVC_COPLANAR_OFFSET = wp.constant(wp.float64(1.0e-3))


@wp.struct
class MvcFaceTerms:
    """Unnormalised MVC contributions of one face at a query point (float64).

    Attributes:
        weights: ŵ contributions of the face's vertices 0, 1, 2.
        grad_weights: Row i is ∇_x of ``weights[i]``.
    """

    weights: wp.vec3d
    grad_weights: wp.mat33d


@wp.func
def mvc_edge_terms(u_a: wp.vec3d, u_b: wp.vec3d, d_a: wp.float64, d_b: wp.float64, du_a: wp.mat33d, du_b: wp.mat33d):
    """One edge's part ½ θ n of the mean vector and its Jacobian ∂/∂x (3×3)."""
    half = wp.float64(0.5)
    w = wp.cross(u_a, u_b)
    s = wp.length(w)
    theta = wp.atan2(s, wp.dot(u_a, u_b))
    n = w / s
    grad_theta = wp.cross(n, u_a) / d_a + wp.cross(u_b, n) / d_b
    dw = wp.skew(u_a) @ du_b - wp.skew(u_b) @ du_a
    dn = (wp.identity(n=3, dtype=wp.float64) - wp.outer(n, n)) @ dw / s
    return half * theta * n, half * (wp.outer(n, grad_theta) + theta * dn)


@wp.func
def unit_direction_jacobian(u: wp.vec3d, d: wp.float64) -> wp.mat33d:
    """∂u/∂x for u = (p - x)/|p - x|: -(I - u uᵀ)/d."""
    return (wp.outer(u, u) - wp.identity(n=3, dtype=wp.float64)) / d


@wp.func
def mvc_face_terms_at(x: wp.vec3d, p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d) -> MvcFaceTerms:
    """Unnormalised MVC weights ŵ of the face (p0, p1, p2) at x and their gradients, for x off the face's plane."""
    terms = MvcFaceTerms()
    e0 = p0 - x
    e1 = p1 - x
    e2 = p2 - x
    d0 = wp.length(e0)
    d1 = wp.length(e1)
    d2 = wp.length(e2)
    u0 = e0 / d0
    u1 = e1 / d1
    u2 = e2 / d2
    c12 = wp.cross(u1, u2)
    det = wp.dot(u0, c12)
    du0 = unit_direction_jacobian(u0, d0)
    du1 = unit_direction_jacobian(u1, d1)
    du2 = unit_direction_jacobian(u2, d2)
    m01, dm01 = mvc_edge_terms(u0, u1, d0, d1, du0, du1)
    m12, dm12 = mvc_edge_terms(u1, u2, d1, d2, du1, du2)
    m20, dm20 = mvc_edge_terms(u2, u0, d2, d0, du2, du0)
    m = m01 + m12 + m20
    # Rows of M⁻¹ for M = [u0 u1 u2] (Cramer).
    r0 = c12 / det
    r1 = wp.cross(u2, u0) / det
    r2 = wp.cross(u0, u1) / det
    lam0 = wp.dot(r0, m)
    lam1 = wp.dot(r1, m)
    lam2 = wp.dot(r2, m)
    t = dm01 + dm12 + dm20 - lam0 * du0 - lam1 * du1 - lam2 * du2
    t_transposed = wp.transpose(t)
    grad0 = (t_transposed @ r0) / d0 + (lam0 / (d0 * d0)) * u0
    grad1 = (t_transposed @ r1) / d1 + (lam1 / (d1 * d1)) * u1
    grad2 = (t_transposed @ r2) / d2 + (lam2 / (d2 * d2)) * u2
    terms.weights = wp.vec3d(lam0 / d0, lam1 / d1, lam2 / d2)
    terms.grad_weights = wp.matrix_from_rows(grad0, grad1, grad2)
    return terms


@wp.func
def mvc_face_terms(x: wp.vec3, p0: wp.vec3, p1: wp.vec3, p2: wp.vec3) -> MvcFaceTerms:
    """Unnormalised MVC weights ŵ of the face (p0, p1, p2) at x and their gradients (see module doc).

    Next to the face's plane (x outside the face, |h| ≤ ``MVC_COPLANAR_TOLERANCE`` · min d_i for the plane
    offset h) λ = M⁻¹ m is 0/0 and its rounding error grows like ε (d/h)² in the gradient. The face's
    contribution is smooth across the plane (it vanishes on it, its normal derivative does not, so
    skipping the face as Ju et al. do would drop a gradient term). There it is evaluated at x ± δn and
    x ± 2δn, δ = ``MVC_COPLANAR_OFFSET`` · min d_i, and Richardson-extrapolated to x (error O(δ⁴)).
    """
    xd = wp.vec3d(x)
    q0 = wp.vec3d(p0)
    q1 = wp.vec3d(p1)
    q2 = wp.vec3d(p2)
    n = wp.normalize(wp.cross(q1 - q0, q2 - q0))
    h = wp.dot(n, q0 - xd)
    d_min = wp.min(wp.min(wp.length(q0 - xd), wp.length(q1 - xd)), wp.length(q2 - xd))
    if wp.abs(h) > MVC_COPLANAR_TOLERANCE * d_min:
        return mvc_face_terms_at(xd, q0, q1, q2)
    offset = (MVC_COPLANAR_OFFSET * d_min) * n
    near_a = mvc_face_terms_at(xd + offset, q0, q1, q2)
    near_b = mvc_face_terms_at(xd - offset, q0, q1, q2)
    far_a = mvc_face_terms_at(xd + wp.float64(2.0) * offset, q0, q1, q2)
    far_b = mvc_face_terms_at(xd - wp.float64(2.0) * offset, q0, q1, q2)
    # (4 mean(±δ) - mean(±2δ)) / 3 cancels the δ² term.
    c_near = wp.float64(2.0 / 3.0)
    c_far = wp.float64(-1.0 / 6.0)
    terms = MvcFaceTerms()
    terms.weights = c_near * (near_a.weights + near_b.weights) + c_far * (far_a.weights + far_b.weights)
    terms.grad_weights = c_near * (near_a.grad_weights + near_b.grad_weights) + c_far * (
        far_a.grad_weights + far_b.grad_weights
    )
    return terms


# ------------------------------------------------------------------------------------------------ kernels
@wp.kernel(enable_backward=False)
def compute_mvc_coordinates_kernel(
    points: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    store_gradients: int,
    weights: wp.array2d(dtype=float),
    grad_weights: wp.array2d(dtype=wp.vec3),
):
    """Dense normalised MVC w (P, V) and, with ``store_gradients`` != 0, ∇w (P, V); one thread per point.

    The thread accumulates ŵ into its own (zero-initialised) row, then normalises the row:
    w_i = ŵ_i / W and ∇w_i = ∇ŵ_i / W - ŵ_i ∇W / W² with W = Σ ŵ.
    """
    p = wp.tid()
    x = points[p]
    total = wp.float64(0.0)
    grad_total = wp.vec3d()
    for j in range(faces.shape[0]):
        f = faces[j]
        t = mvc_face_terms(x, vertices[f[0]], vertices[f[1]], vertices[f[2]])
        total += t.weights[0] + t.weights[1] + t.weights[2]
        grad_total += t.grad_weights[0] + t.grad_weights[1] + t.grad_weights[2]
        for c in range(3):
            weights[p, f[c]] = weights[p, f[c]] + float(t.weights[c])
            if store_gradients != 0:
                grad_weights[p, f[c]] = grad_weights[p, f[c]] + wp.vec3(t.grad_weights[c])
    inv_total = 1.0 / float(total)
    grad_scale = wp.vec3(grad_total) * (inv_total * inv_total)
    for i in range(vertices.shape[0]):
        raw = weights[p, i]
        weights[p, i] = raw * inv_total
        if store_gradients != 0:
            grad_weights[p, i] = grad_weights[p, i] * inv_total - raw * grad_scale


@wp.kernel(enable_backward=False)
def apply_mvc_map_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    rest_vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    deformed_vertices: wp.array(dtype=wp.vec3),
    origin: wp.array(dtype=wp.vec3),
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
    weight_sums: wp.array(dtype=float),
    weight_sum_grads: wp.array(dtype=wp.vec3),
):
    """Recompute mode: f = o + A/W and J = (B - (A/W) ∇Wᵀ)/W with A = Σ ŵ_i v'_i, B = Σ v'_i ∇ŵ_iᵀ, W = Σ ŵ_i,
    the deformed vertices v'_i relative to their centroid o = ``origin[0]``.

    Point r is written to row ``target_index[r]``; W and ∇W are kept per point r for the backward pass.
    """
    r = wp.tid()
    x = points[r]
    total = wp.float64(0.0)
    grad_total = wp.vec3d()
    acc_f = wp.vec3d()
    acc_j = wp.mat33d()
    for j in range(faces.shape[0]):
        f = faces[j]
        t = mvc_face_terms(x, rest_vertices[f[0]], rest_vertices[f[1]], rest_vertices[f[2]])
        for c in range(3):
            v = wp.vec3d(deformed_vertices[f[c]]) - wp.vec3d(origin[0])  # in double, like the sums
            total += t.weights[c]
            grad_total += t.grad_weights[c]
            acc_f += t.weights[c] * v
            acc_j += wp.outer(v, t.grad_weights[c])
    f_x = acc_f / total
    means[target_index[r]] = origin[0] + wp.vec3(f_x)
    jacobians[target_index[r]] = wp.mat33((acc_j - wp.outer(f_x, grad_total)) / total)
    weight_sums[r] = float(total)
    weight_sum_grads[r] = wp.vec3(grad_total)


@wp.kernel(enable_backward=False)
def seed_mvc_map_adjoint_kernel(
    target_index: wp.array(dtype=int),
    weight_sums: wp.array(dtype=float),
    weight_sum_grads: wp.array(dtype=wp.vec3),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    adj_sum_vector: wp.array(dtype=wp.vec3),
    adj_sum_matrix: wp.array(dtype=wp.mat33),
):
    """Per point: ∂L/∂A = adj_f/W - adj_J ∇W/W² and ∂L/∂B = adj_J/W (A, B, W: see apply_mvc_map_kernel)."""
    r = wp.tid()
    row = target_index[r]
    inv_total = 1.0 / weight_sums[r]
    g_j = adj_jacobians[row]
    adj_sum_vector[r] = inv_total * adj_means[row] - (inv_total * inv_total) * (g_j @ weight_sum_grads[r])
    adj_sum_matrix[r] = inv_total * g_j


@wp.kernel(enable_backward=False)
def apply_mvc_map_backward_kernel(
    points: wp.array(dtype=wp.vec3),
    rest_vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    adj_sum_vector: wp.array(dtype=wp.vec3),
    adj_sum_matrix: wp.array(dtype=wp.mat33),
    chunk_size: int,
    adj_deformed_vertices: wp.array(dtype=wp.vec3),
):
    """Adjoint of the MVC recompute map w.r.t. v': adj v'_i += Σ_p ŵ_i ∂L/∂A + (∂L/∂B) ∇ŵ_i.

    Launched over (point chunks, F); thread (c, j) sums face j's terms over chunk c, then three atomics.
    """
    c, j = wp.tid()
    f = faces[j]
    p0 = rest_vertices[f[0]]
    p1 = rest_vertices[f[1]]
    p2 = rest_vertices[f[2]]
    acc0 = wp.vec3()
    acc1 = wp.vec3()
    acc2 = wp.vec3()
    start = c * chunk_size
    stop = wp.min(start + chunk_size, points.shape[0])
    for r in range(start, stop):
        t = mvc_face_terms(points[r], p0, p1, p2)
        g_a = adj_sum_vector[r]
        g_b = adj_sum_matrix[r]
        acc0 += float(t.weights[0]) * g_a + g_b @ wp.vec3(t.grad_weights[0])
        acc1 += float(t.weights[1]) * g_a + g_b @ wp.vec3(t.grad_weights[1])
        acc2 += float(t.weights[2]) * g_a + g_b @ wp.vec3(t.grad_weights[2])
    wp.atomic_add(adj_deformed_vertices, f[0], acc0)
    wp.atomic_add(adj_deformed_vertices, f[1], acc1)
    wp.atomic_add(adj_deformed_vertices, f[2], acc2)
