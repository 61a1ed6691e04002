"""Green coordinates of a closed triangle cage: per-face closed forms, precomputation and the cage map.

Lipman, Levin, Cohen-Or, "Green Coordinates", SIGGRAPH 2008, in closed form with gradients. For a query x
and a face (P0, P1, P2) counter-clockwise about its outward unit normal n, R_k = P_k - x, d_k = |R_k|,
u_k = R_k / d_k, h = n·R_0, ℓ_k = |P_{k+1} - P_k|, m_k = t̂_k × n:

    Ω   = signed solid angle of the face seen from x (Σ_faces Ω = 4π inside, 0 outside)
    γ_k = ln((d_k + d_{k+1} + ℓ_k) / (d_k + d_{k+1} - ℓ_k))
    ψ   = (Σ_k (m_k·R_k) γ_k - h Ω) / 4π                      (face coordinate)
    φ_i = (N_i Ω - h g_i·Σ_k m_k γ_k) / 4π                    (this face's part of vertex i's coordinate)

with g_i = n × (P_{i+2} - P_{i+1}) / 2A the gradient of barycentric i and N_i = 1 + g_i·(x - P_i).
The cage map is f(x) = Σ_i φ_i(x) v'_i + Σ_j ψ_j(x) s_j n'_j with Jacobian
J = Σ v'_i ∇φ_iᵀ + Σ s_j n'_j ∇ψ_jᵀ.

Robust forms: with q_k = |u_k + u_{k+1}|² = 2(1 + cos∠(R_k, R_{k+1})), the edge denominators are rewritten
without cancellation: d_k + d_{k+1} - ℓ_k = d_k d_{k+1} q_k / (d_k + d_{k+1} + ℓ_k) and
d_k d_{k+1} + R_k·R_{k+1} = d_k d_{k+1} q_k / 2, so the only small quantity is q_k itself (zero exactly on
the edge segment; such points are rejected by the orchestration before these kernels run). It is formed as
d_k d_{k+1} q_k = |w_k|² / (d_k d_{k+1}) with w_k = d_{k+1} R_k + d_k R_{k+1}, without unit vectors.

Recompute form (the map without tables, per point: a solid angle per face and a γ per edge). Collecting the
terms of f by Ω_j and by γ, each face and each edge contributes a known affine function of x:

    4π f(x) = Σ_faces Ω_j A_j(x) + Σ_edges γ_e B_e(x)
    A_j(x)  = v'_0 + Q_j (x - P_0),   Q_j = Σ_i (v'_i - v'_0) g_iᵀ + b_j nᵀ
    B_e(x)  = D_e (x - P_a),          D_e = Σ_(faces j of e) c_j nᵀ - b_j m_kᵀ,  c_j = Σ_i (g_i·m_k) v'_i

A_j is the face's own affine map (vertices to deformed vertices, normal to b_j = s_j n'_j); γ_e is the same for
both faces of edge e = P_a → P_b (k its slot in face j), and so is ∇γ_e; its term of ∇Ω is ∇Ω_e in the face
that runs it a → b and -∇Ω_e in the other, j', so

    4π J(x) = Σ_j Ω_j Q_j + Σ_e γ_e D_e + B_e(x) ∇γ_eᵀ + T_e (x - P_a) ∇Ω_eᵀ,   T_e = Q_j - Q_j'

(the two faces' maps agree on the edge, so their difference is T_e (x - P_a)). Q, D and T are computed once per
deformed cage; a point then costs one solid angle per face and one γ per edge (E = 3F/2), with nothing per
vertex. Like every cage map here it is evaluated on deformed vertices relative to their centroid o, with o added
to f at the end (:mod:`warpcage.kernels.deform`); the faces' and the edges' sums are kept apart until then (the
edge terms are small beside the faces' sum, ≈ 4π f).
"""

import warp as wp

from warpcage.kernels.lanes import load_vec4

INV_FOUR_PI = wp.constant(0.07957747154594767)
#: Floor of q_k = |u_k + u_{k+1}|² (zero only on an edge segment) so that no log/division produces inf.
EDGE_Q_FLOOR = wp.constant(1.0e-24)


@wp.struct
class GreenFaceTerms:
    """One face's contributions at a query point.

    Attributes:
        phi: Contributions to φ of the face's vertices 0, 1, 2 (vec3 of three scalars).
        psi: The face coordinate ψ_j.
        grad_phi: Row i is ∇_x of ``phi[i]`` (world units⁻¹).
        grad_psi: ∇_x ψ_j.
        omega: Signed solid angle Ω of the face (steradians).
    """

    phi: wp.vec3
    psi: float
    grad_phi: wp.mat33
    grad_psi: wp.vec3
    omega: float


@wp.func
def solid_angle(r0: wp.vec3, r1: wp.vec3, r2: wp.vec3, d0: float, d1: float, d2: float) -> float:
    """Signed solid angle of the triangle (x + r0, x + r1, x + r2) seen from x (Van Oosterom–Strackee), with
    d_k = |r_k| given.

    Positive when x lies on the side opposite to the counter-clockwise normal (inside a closed outward cage).
    """
    numer = wp.dot(r0, wp.cross(r1, r2))
    denom = d0 * d1 * d2 + wp.dot(r0, r1) * d2 + wp.dot(r1, r2) * d0 + wp.dot(r2, r0) * d1
    return 2.0 * wp.atan2(numer, denom)


@wp.func
def signed_solid_angle(r0: wp.vec3, r1: wp.vec3, r2: wp.vec3) -> float:
    """:func:`solid_angle` of (x + r0, x + r1, x + r2) seen from x."""
    return solid_angle(r0, r1, r2, wp.length(r0), wp.length(r1), wp.length(r2))


@wp.struct
class GreenFace:
    """Constants of one rest face (p0, p1, p2), shared by every query point.

    Attributes:
        vertices: Row k is P_k (world units).
        normal: Outward unit normal n.
        edge_normals: Row k is m_k = t̂_k × n, the outward in-plane normal of edge P_k → P_{k+1}.
        edge_lengths: ℓ_k = |P_{k+1} - P_k|.
        bary_grads: Row i is g_i = n × (P_{i+2} - P_{i+1}) / 2A, the gradient of barycentric coordinate i.
        bary_edge: g_i·m_k at row i, column k (``bary_grads`` @ ``edge_normals``ᵀ).
    """

    vertices: wp.mat33
    normal: wp.vec3
    edge_normals: wp.mat33
    edge_lengths: wp.vec3
    bary_grads: wp.mat33
    bary_edge: wp.mat33


@wp.func
def green_face_constants(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3) -> GreenFace:
    """The :class:`GreenFace` constants of the face (p0, p1, p2)."""
    cross = wp.cross(p1 - p0, p2 - p0)
    inv_twice_area = 1.0 / wp.length(cross)
    n = cross * inv_twice_area
    e0 = p1 - p0
    e1 = p2 - p1
    e2 = p0 - p2
    face = GreenFace()
    face.vertices = wp.matrix_from_rows(p0, p1, p2)
    face.normal = n
    face.edge_lengths = wp.vec3(wp.length(e0), wp.length(e1), wp.length(e2))
    face.edge_normals = wp.matrix_from_rows(
        wp.cross(e0, n) / face.edge_lengths[0],
        wp.cross(e1, n) / face.edge_lengths[1],
        wp.cross(e2, n) / face.edge_lengths[2],
    )
    face.bary_grads = wp.matrix_from_rows(wp.cross(n, e1), wp.cross(n, e2), wp.cross(n, e0)) * inv_twice_area
    face.bary_edge = face.bary_grads @ wp.transpose(face.edge_normals)
    return face


# ---------------------------------------------------------------- division and logarithm
# The per point-and-face loop is bound by instruction issue on a GPU, where an IEEE division expands to many
# instructions; its hardware approximation (2 ulp) is one or two, and it is applied after the cancellation-prone
# differences, so it does not limit the accuracy. The logarithm is log1p of the ratio's excess over 1: exact to
# float32 rounding near 1, where most point-and-face pairs lie (a fast ln has an absolute error of 3.6e-7 there,
# ~1e-6 of the cage's size in f).
@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return __fdividef(1.0f, x);
#else
    return 1.0f / x;
#endif
"""
)
def reciprocal(x: float) -> float:
    """1 / x for finite x != 0 below 2^126 in magnitude (the hardware approximation on CUDA)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return log1pf(x);
#else
    const float u = 1.0f + x;  // Goldberg's log1p: exact to rounding with a plain log (no log1pf on Warp's CPU)
    return u == 1.0f ? x : logf(u) * (x / (u - 1.0f));
#endif
"""
)
def log1p(x: float) -> float:
    """ln(1 + x) for x > −1, accurate to float32 rounding for small x too."""


@wp.func
def green_edge_terms(r_a: wp.vec3, r_b: wp.vec3, d_a: float, d_b: float, length: float):
    """Edge terms of Green coordinates for an edge P_a → P_b of length ℓ, seen from x.

    Args:
        r_a, r_b: P_a − x and P_b − x; d_a, d_b: their lengths.

    Returns:
        gamma: γ = ln((d_a + d_b + ℓ)/(d_a + d_b - ℓ)).
        grad_gamma: ∇_x γ.
        grad_omega_part: This edge's term of ∇_x Ω.

    With w = d_b R_a + d_a R_b = d_a d_b (u_a + u_b), the robust denominator is d_a d_b q = |w|² / (d_a d_b), so
    no unit vector is formed: ∇γ = 2ℓ w / |w|², ∇Ω part = 2 (d_a + d_b) R_a × R_b / |w|², and
    γ = ln(1 + 2ℓ (d_a + d_b + ℓ) d_a d_b / |w|²). In float32 this holds for distances from about 1e-4 to 1e9
    world units (|w|² grows as d⁴).
    """
    dd = d_a * d_b
    w = d_b * r_a + d_a * r_b
    inv_ww = reciprocal(wp.max(wp.dot(w, w), EDGE_Q_FLOOR * dd * dd))  # |w|² = (d_a d_b)² q: the floor is on q
    d_sum = d_a + d_b
    outer_sum = d_sum + length
    gamma = log1p(2.0 * length * outer_sum * dd * inv_ww)
    grad_gamma = (2.0 * length * inv_ww) * w
    grad_omega_part = (2.0 * d_sum * inv_ww) * wp.cross(r_a, r_b)
    return gamma, grad_gamma, grad_omega_part


@wp.func
def green_face_terms(x: wp.vec3, face: GreenFace) -> GreenFaceTerms:
    """Green coordinate contributions of the face ``face`` (:func:`green_face_constants`) at x, with their
    gradients (see module doc)."""
    n = face.normal
    r0 = face.vertices[0] - x
    r1 = face.vertices[1] - x
    r2 = face.vertices[2] - x
    d0 = wp.length(r0)
    d1 = wp.length(r1)
    d2 = wp.length(r2)
    h = wp.dot(n, r0)
    omega = solid_angle(r0, r1, r2, d0, d1, d2)

    gamma0, grad_gamma0, grad_omega0 = green_edge_terms(r0, r1, d0, d1, face.edge_lengths[0])
    gamma1, grad_gamma1, grad_omega1 = green_edge_terms(r1, r2, d1, d2, face.edge_lengths[1])
    gamma2, grad_gamma2, grad_omega2 = green_edge_terms(r2, r0, d2, d0, face.edge_lengths[2])
    grad_omega = grad_omega0 + grad_omega1 + grad_omega2
    m = face.edge_normals
    gamma = wp.vec3(gamma0, gamma1, gamma2)
    sum_m_gamma = wp.transpose(m) @ gamma  # Σ_k γ_k m_k

    terms = GreenFaceTerms()
    terms.omega = omega
    terms.psi = (
        wp.dot(m[0], r0) * gamma0 + wp.dot(m[1], r1) * gamma1 + wp.dot(m[2], r2) * gamma2 - h * omega
    ) * INV_FOUR_PI
    terms.grad_psi = (omega * n - sum_m_gamma) * INV_FOUR_PI

    g = face.bary_grads
    gm = face.bary_edge  # gm[i, k] = g_i · m_k
    bary = wp.vec3(1.0 - wp.dot(g[0], r0), 1.0 - wp.dot(g[1], r1), 1.0 - wp.dot(g[2], r2))  # N_i(x)
    gs = gm @ gamma  # g_i · Σ_k γ_k m_k
    terms.phi = (omega * bary - h * gs) * INV_FOUR_PI
    grad_gamma = wp.matrix_from_rows(grad_gamma0, grad_gamma1, grad_gamma2)
    # Row i: Ω g_i + N_i ∇Ω + (g_i·Σ m γ) n - h Σ_k (g_i·m_k) ∇γ_k.
    grad_phi = omega * g + wp.outer(bary, grad_omega) + wp.outer(gs, n) - h * (gm @ grad_gamma)
    terms.grad_phi = grad_phi * INV_FOUR_PI
    return terms


@wp.func
def face_stretch_normal(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, q0: wp.vec3, q1: wp.vec3, q2: wp.vec3) -> wp.vec3:
    """Green face term s_j n'_j: stretch factor of rest face (p0, p1, p2) → deformed face (q0, q1, q2) times
    the deformed unit normal. s = sqrt(|u'|²|v|² - 2(u'·v')(u·v) + |v'|²|u|²) / (sqrt(8) A) with edge
    vectors u = p1 - p0, v = p2 - p0 (Lipman et al. 2008, eq. 14); s = 1 for a rigid motion."""
    u = p1 - p0
    v = p2 - p0
    du = q1 - q0
    dv = q2 - q0
    area = 0.5 * wp.length(wp.cross(u, v))
    s2 = wp.dot(du, du) * wp.dot(v, v) - 2.0 * wp.dot(du, dv) * wp.dot(u, v) + wp.dot(dv, dv) * wp.dot(u, u)
    s = wp.sqrt(wp.max(s2, 0.0)) / (2.8284271247461903 * area)
    return s * wp.normalize(wp.cross(du, dv))


@wp.func
def face_linear_map(face: GreenFace, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, b: wp.vec3) -> wp.mat33:
    """Q_j = Σ_i (v'_i - v'_0) g_iᵀ + b nᵀ: the linear part of the face's affine map A_j(x) = v'_0 + Q_j (x - P_0)
    (deformed vertices v'_i, face vector b = s_j n'_j; see module doc)."""
    g = face.bary_grads
    return wp.outer(v1 - v0, g[1]) + wp.outer(v2 - v0, g[2]) + wp.outer(b, face.normal)


@wp.func
def edge_linear_map(face: GreenFace, k: int, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, b: wp.vec3) -> wp.mat33:
    """One face's part c nᵀ - b m_kᵀ of D_e for its edge k, with c = Σ_i (g_i·m_k) v'_i (the g_i sum to zero, so
    c is formed from differences v'_i - v'_0)."""
    gm = face.bary_edge
    c = gm[1, k] * (v1 - v0) + gm[2, k] * (v2 - v0)
    return wp.outer(c, face.normal) - wp.outer(b, face.edge_normals[k])


@wp.func
def closest_point_on_triangle(x: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """Point of triangle (a, b, c) nearest to x (Ericson, Real-Time Collision Detection, §5.1.5)."""
    ab = b - a
    ac = c - a
    ap = x - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = x - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + (d1 / (d1 - d3)) * ab
    cp = x - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + (d2 / (d2 - d6)) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + ((d4 - d3) / ((d4 - d3) + (d5 - d6))) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + (vb * denom) * ab + (vc * denom) * ac


# ------------------------------------------------------------------------------------------------ kernels
@wp.kernel(enable_backward=False)
def classify_points_kernel(
    points: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    winding: wp.array(dtype=float),
    distance: wp.array(dtype=float),
    nearest_face: wp.array(dtype=int),
):
    """Per point: generalised winding number Σ Ω/4π, distance to the cage surface and the nearest face."""
    p = wp.tid()
    x = points[p]
    omega_sum = float(0.0)
    best = float(1.0e30)
    best_face = int(-1)
    for j in range(faces.shape[0]):
        f = faces[j]
        a = vertices[f[0]]
        b = vertices[f[1]]
        c = vertices[f[2]]
        omega_sum += signed_solid_angle(a - x, b - x, c - x)
        dist = wp.length(closest_point_on_triangle(x, a, b, c) - x)
        if dist < best:
            best = dist
            best_face = j
    winding[p] = omega_sum * INV_FOUR_PI
    distance[p] = best
    nearest_face[p] = best_face


@wp.kernel(enable_backward=False)
def compute_green_faces_kernel(
    vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    green_faces: wp.array(dtype=GreenFace),
):
    """Per-face constants (:class:`GreenFace`) of the rest cage."""
    j = wp.tid()
    f = faces[j]
    green_faces[j] = green_face_constants(vertices[f[0]], vertices[f[1]], vertices[f[2]])


@wp.kernel(enable_backward=False)
def compute_green_coordinates_kernel(
    points: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    green_faces: wp.array(dtype=GreenFace),
    store_gradients: int,
    phi: wp.array2d(dtype=float),
    psi: wp.array2d(dtype=float),
    grad_phi: wp.array2d(dtype=wp.vec3),
    grad_psi: wp.array2d(dtype=wp.vec3),
):
    """Dense Green coordinates: one thread per point accumulates its own rows (zero-initialised, no atomics).

    ``phi`` (P, V), ``psi`` (P, F); with ``store_gradients`` != 0 also ``grad_phi`` (P, V), ``grad_psi`` (P, F).
    """
    p = wp.tid()
    x = points[p]
    for j in range(faces.shape[0]):
        f = faces[j]
        t = green_face_terms(x, green_faces[j])
        psi[p, j] = t.psi
        phi[p, f[0]] = phi[p, f[0]] + t.phi[0]
        phi[p, f[1]] = phi[p, f[1]] + t.phi[1]
        phi[p, f[2]] = phi[p, f[2]] + t.phi[2]
        if store_gradients != 0:
            grad_psi[p, j] = t.grad_psi
            grad_phi[p, f[0]] = grad_phi[p, f[0]] + t.grad_phi[0]
            grad_phi[p, f[1]] = grad_phi[p, f[1]] + t.grad_phi[1]
            grad_phi[p, f[2]] = grad_phi[p, f[2]] + t.grad_phi[2]


@wp.kernel
def compute_face_stretch_normals_kernel(
    rest_vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    deformed_vertices: wp.array(dtype=wp.vec3),
    stretch_normals: wp.array(dtype=wp.vec3),
):
    """b_j = s_j n'_j per face (loop-free: differentiated by the Tape w.r.t. ``deformed_vertices``)."""
    j = wp.tid()
    f = faces[j]
    stretch_normals[j] = face_stretch_normal(
        rest_vertices[f[0]],
        rest_vertices[f[1]],
        rest_vertices[f[2]],
        deformed_vertices[f[0]],
        deformed_vertices[f[1]],
        deformed_vertices[f[2]],
    )


# ------------------------------------------------------------------------------- recompute mode (module doc)
# The recompute kernels read their per-face and per-edge data as 16-byte vec4 records (one load each on CUDA):
#   corners   (3F,) rest face j:  rows 3j + k = (P_k, 0)
#   edges     (2E,) rest edge e:  row 2e = (P_a, ℓ), row 2e + 1 = (P_b, 0)
#   face_maps (3F,) per deformed cage: (v'_0 - o, Q) row-major, 12 floats (face_map_rows)
#   edge_maps (5E,) per deformed cage: (D, T) row-major and two zeros, 20 floats (edge_map_rows)
@wp.func
def face_map_rows(anchor: wp.vec3, q: wp.mat33):
    """The three vec4 rows of a face map record holding ``anchor`` then ``q`` row-major (also the layout of its
    adjoint)."""
    return (
        wp.vec4(anchor[0], anchor[1], anchor[2], q[0, 0]),
        wp.vec4(q[0, 1], q[0, 2], q[1, 0], q[1, 1]),
        wp.vec4(q[1, 2], q[2, 0], q[2, 1], q[2, 2]),
    )


@wp.func
def edge_map_rows(d: wp.mat33, t: wp.mat33):
    """The five vec4 rows of an edge map record holding ``d`` then ``t`` row-major, then two zeros."""
    return (
        wp.vec4(d[0, 0], d[0, 1], d[0, 2], d[1, 0]),
        wp.vec4(d[1, 1], d[1, 2], d[2, 0], d[2, 1]),
        wp.vec4(d[2, 2], t[0, 0], t[0, 1], t[0, 2]),
        wp.vec4(t[1, 0], t[1, 1], t[1, 2], t[2, 0]),
        wp.vec4(t[2, 1], t[2, 2], 0.0, 0.0),
    )


@wp.func
def xyz(v: wp.vec4) -> wp.vec3:
    """The first three components of ``v``."""
    return wp.vec3(v[0], v[1], v[2])


@wp.kernel
def compute_green_maps_kernel(
    faces: wp.array(dtype=wp.vec3i),
    edge_faces: wp.array(dtype=wp.vec4i),
    green_faces: wp.array(dtype=GreenFace),
    deformed_vertices: wp.array(dtype=wp.vec3),
    stretch_normals: wp.array(dtype=wp.vec3),
    origin: wp.array(dtype=wp.vec3),
    face_maps: wp.array(dtype=wp.vec4),
    edge_maps: wp.array(dtype=wp.vec4),
):
    """The face and edge map records of a deformed cage (layout above), launched over F + E: thread j < F writes
    face j's anchor v'_0 - o (o = ``origin[0]``, a constant) and Q_j; thread F + e writes edge e's D_e (summed over
    its two faces j, j' of ``edge_faces``) and T_e = Q_j - Q_j'. Differentiated by the Tape (w.r.t. the vertices
    and face vectors)."""
    t = wp.tid()
    num_faces = faces.shape[0]
    if t < num_faces:
        f = faces[t]
        v0 = deformed_vertices[f[0]]
        q = face_linear_map(green_faces[t], v0, deformed_vertices[f[1]], deformed_vertices[f[2]], stretch_normals[t])
        row0, row1, row2 = face_map_rows(v0 - origin[0], q)
        face_maps[3 * t] = row0
        face_maps[3 * t + 1] = row1
        face_maps[3 * t + 2] = row2
    else:
        e = t - num_faces
        slots = edge_faces[e]
        j = slots[0]
        other = slots[2]
        f = faces[j]
        g = faces[other]
        u0 = deformed_vertices[f[0]]
        u1 = deformed_vertices[f[1]]
        u2 = deformed_vertices[f[2]]
        w0 = deformed_vertices[g[0]]
        w1 = deformed_vertices[g[1]]
        w2 = deformed_vertices[g[2]]
        d = edge_linear_map(green_faces[j], slots[1], u0, u1, u2, stretch_normals[j]) + edge_linear_map(
            green_faces[other], slots[3], w0, w1, w2, stretch_normals[other]
        )
        jump = face_linear_map(green_faces[j], u0, u1, u2, stretch_normals[j]) - face_linear_map(
            green_faces[other], w0, w1, w2, stretch_normals[other]
        )
        row0, row1, row2, row3, row4 = edge_map_rows(d, jump)
        edge_maps[5 * e] = row0
        edge_maps[5 * e + 1] = row1
        edge_maps[5 * e + 2] = row2
        edge_maps[5 * e + 3] = row3
        edge_maps[5 * e + 4] = row4


@wp.func
def add_face_term(
    x: wp.vec3,
    corners: wp.array(dtype=wp.vec4),
    face_maps: wp.array(dtype=wp.vec4),
    j: int,
    f_x: wp.vec3,
    jac: wp.mat33,
):
    """(f_x + Ω_j A_j(x), jac + Ω_j Q_j) for face j (module doc). Returning the sums, not the terms, makes each
    product one FMA."""
    r0 = xyz(load_vec4(corners, 3 * j)) - x
    r1 = xyz(load_vec4(corners, 3 * j + 1)) - x
    r2 = xyz(load_vec4(corners, 3 * j + 2)) - x
    a = load_vec4(face_maps, 3 * j)
    b = load_vec4(face_maps, 3 * j + 1)
    c = load_vec4(face_maps, 3 * j + 2)
    q = wp.mat33(a[3], b[0], b[1], b[2], b[3], c[0], c[1], c[2], c[3])
    omega = solid_angle(r0, r1, r2, wp.length(r0), wp.length(r1), wp.length(r2))
    return f_x + omega * (xyz(a) - q @ r0), jac + omega * q


@wp.func
def add_edge_term(
    x: wp.vec3,
    edges: wp.array(dtype=wp.vec4),
    edge_maps: wp.array(dtype=wp.vec4),
    e: int,
    f_x: wp.vec3,
    jac: wp.mat33,
):
    """(f_x + γ_e B_e(x), jac + γ_e D_e + B_e(x) ∇γ_eᵀ + T_e (x − P_a) ∇Ω_eᵀ) for edge e (module doc)."""
    start = load_vec4(edges, 2 * e)
    r_a = xyz(start) - x
    r_b = xyz(load_vec4(edges, 2 * e + 1)) - x
    m0 = load_vec4(edge_maps, 5 * e)
    m1 = load_vec4(edge_maps, 5 * e + 1)
    m2 = load_vec4(edge_maps, 5 * e + 2)
    m3 = load_vec4(edge_maps, 5 * e + 3)
    m4 = load_vec4(edge_maps, 5 * e + 4)
    d = wp.mat33(m0[0], m0[1], m0[2], m0[3], m1[0], m1[1], m1[2], m1[3], m2[0])
    t = wp.mat33(m2[1], m2[2], m2[3], m3[0], m3[1], m3[2], m3[3], m4[0], m4[1])
    gamma, grad_gamma, grad_omega = green_edge_terms(r_a, r_b, wp.length(r_a), wp.length(r_b), start[3])
    along = -(d @ r_a)  # B_e(x)
    jump = -(t @ r_a)  # T_e (x - P_a)
    return f_x + gamma * along, jac + gamma * d + wp.outer(along, grad_gamma) + wp.outer(jump, grad_omega)


# The recompute kernels are built with fast_math (CUDA: approximate square roots and divisions, denormals flushed;
# the CPU ignores it): in one H100 call their forward took 3.0 ms instead of 3.4 at 268k points / 748 faces, and
# moved f and J by 4e-7, below their float32 rounding. fast_math is a module option: each gets a module of its own.
@wp.kernel(enable_backward=False, module="unique", module_options={"fast_math": True})
def apply_green_map_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    corners: wp.array(dtype=wp.vec4),
    face_maps: wp.array(dtype=wp.vec4),
    edges: wp.array(dtype=wp.vec4),
    edge_maps: wp.array(dtype=wp.vec4),
    origin: wp.array(dtype=wp.vec3),
    means: wp.array(dtype=wp.vec3),
    jacobians: wp.array(dtype=wp.mat33),
):
    """Recompute mode: f(x) and J(x) per point (inside the cage) from the face and edge records (layout above;
    :func:`compute_green_maps_kernel`) relative to the centroid ``origin[0]``, without stored coordinates. Point r
    is written to row ``target_index[r]`` of ``means`` / ``jacobians``."""
    r = wp.tid()
    x = points[r]
    f_faces = wp.vec3()
    jac_faces = wp.mat33()
    for j in range(corners.shape[0] // 3):
        f_faces, jac_faces = add_face_term(x, corners, face_maps, j, f_faces, jac_faces)
    f_edges = wp.vec3()  # summed apart: the edge terms are small beside the faces' sum (≈ 4π f), so not rounded to it
    jac_edges = wp.mat33()
    for e in range(edges.shape[0] // 2):
        f_edges, jac_edges = add_edge_term(x, edges, edge_maps, e, f_edges, jac_edges)
    means[target_index[r]] = origin[0] + (f_faces + f_edges) * INV_FOUR_PI
    jacobians[target_index[r]] = (jac_faces + jac_edges) * INV_FOUR_PI


@wp.kernel(enable_backward=False, module="unique", module_options={"fast_math": True})
def apply_green_map_backward_kernel(
    points: wp.array(dtype=wp.vec3),
    target_index: wp.array(dtype=int),
    corners: wp.array(dtype=wp.vec4),
    edges: wp.array(dtype=wp.vec4),
    adj_means: wp.array(dtype=wp.vec3),
    adj_jacobians: wp.array(dtype=wp.mat33),
    chunk_size: int,
    adj_face_maps: wp.array(dtype=wp.vec4),
    adj_edge_maps: wp.array(dtype=wp.vec4),
):
    """Hand-written adjoint of :func:`apply_green_map_kernel` (f and J are linear in the face and edge maps).

    Launched over (point chunks, F + E): thread (c, t) sums over the points of chunk c the adjoint of face t's
    map (t < F) or of edge t - F's, then adds it with atomics, in the records' layout. With g = adj f, G = adj J
    (each over 4π): face j: adj v'_0 += Ω g, adj Q += Ω (G - g r_0ᵀ); edge e, with a = γ g + G ∇γ:
    adj D += γ G - a r_aᵀ, adj T += -(G ∇Ω_e) r_aᵀ.
    """
    c, t = wp.tid()
    start = c * chunk_size
    stop = wp.min(start + chunk_size, points.shape[0])
    num_faces = corners.shape[0] // 3
    if t < num_faces:
        p0 = xyz(load_vec4(corners, 3 * t))
        p1 = xyz(load_vec4(corners, 3 * t + 1))
        p2 = xyz(load_vec4(corners, 3 * t + 2))
        acc_anchor = wp.vec3()
        acc_linear = wp.mat33()
        for r in range(start, stop):
            x = points[r]
            row = target_index[r]
            g_f = adj_means[row]
            r0 = p0 - x
            r1 = p1 - x
            r2 = p2 - x
            omega = solid_angle(r0, r1, r2, wp.length(r0), wp.length(r1), wp.length(r2))
            acc_anchor += omega * g_f
            acc_linear += omega * (adj_jacobians[row] - wp.outer(g_f, r0))
        row0, row1, row2 = face_map_rows(acc_anchor * INV_FOUR_PI, acc_linear * INV_FOUR_PI)
        wp.atomic_add(adj_face_maps, 3 * t, row0)
        wp.atomic_add(adj_face_maps, 3 * t + 1, row1)
        wp.atomic_add(adj_face_maps, 3 * t + 2, row2)
    else:
        e = t - num_faces
        first = load_vec4(edges, 2 * e)
        p_a = xyz(first)
        p_b = xyz(load_vec4(edges, 2 * e + 1))
        acc_linear = wp.mat33()
        acc_jump = wp.mat33()
        for r in range(start, stop):
            x = points[r]
            row = target_index[r]
            g_f = adj_means[row]
            g_j = adj_jacobians[row]
            r_a = p_a - x
            r_b = p_b - x
            gamma, grad_gamma, grad_omega = green_edge_terms(r_a, r_b, wp.length(r_a), wp.length(r_b), first[3])
            adj_along = gamma * g_f + g_j @ grad_gamma
            acc_linear += gamma * g_j - wp.outer(adj_along, r_a)
            acc_jump -= wp.outer(g_j @ grad_omega, r_a)
        row0, row1, row2, row3, row4 = edge_map_rows(acc_linear * INV_FOUR_PI, acc_jump * INV_FOUR_PI)
        wp.atomic_add(adj_edge_maps, 5 * e, row0)
        wp.atomic_add(adj_edge_maps, 5 * e + 1, row1)
        wp.atomic_add(adj_edge_maps, 5 * e + 2, row2)
        wp.atomic_add(adj_edge_maps, 5 * e + 3, row3)
        wp.atomic_add(adj_edge_maps, 5 * e + 4, row4)
