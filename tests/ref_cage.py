"""Float64 numpy reference twins of warpcage's cage coordinates, cage maps and SH rotation (tests only).

Written to be read against the equations, not to be fast: every function is vectorised over points × faces
and evaluates the closed forms of REFERENCE §3 as written (with the plain, non-rearranged log and
denominator terms), so the Warp kernels, which use rearranged robust forms, are checked against an
independent transcription.

Letters: P query points, V cage vertices, F cage faces (counter-clockwise seen from outside).
"""

from __future__ import annotations

import numpy as np

FOUR_PI = 4.0 * np.pi

# 3DGS real SH constants (graphdeco-inria/gaussian-splatting utils/sh_utils.py).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _face_corners(vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return [v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]]


# ---------------------------------------------------------------------------------------------- Green
def green_coordinates_ref(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Green coordinates (Lipman, Levin, Cohen-Or 2008) and their gradients, float64.

    Returns:
        phi (P, V), psi (P, F), grad_phi (P, V, 3), grad_psi (P, F, 3).
    """
    x = np.asarray(points, dtype=np.float64)[:, None, :]  # (P, 1, 3)
    corners = _face_corners(vertices, faces)  # 3 × (F, 3)
    num_points, num_vertices, num_faces = x.shape[0], len(vertices), len(faces)
    cross = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    area = 0.5 * np.linalg.norm(cross, axis=-1)
    n = cross / (2.0 * area[:, None])  # (F, 3) outward unit normal
    r = [c[None, :, :] - x for c in corners]  # R_k = P_k - x, (P, F, 3)
    d = [np.linalg.norm(rk, axis=-1) for rk in r]
    h = _dot(n[None], r[0])
    omega = 2.0 * np.arctan2(
        _dot(r[0], np.cross(r[1], r[2])),
        d[0] * d[1] * d[2] + _dot(r[0], r[1]) * d[2] + _dot(r[1], r[2]) * d[0] + _dot(r[2], r[0]) * d[1],
    )
    grad_omega = np.zeros_like(r[0])
    s_vec = np.zeros_like(r[0])  # Σ_k m_k γ_k
    s_dot = np.zeros_like(h)  # Σ_k (m_k · R_k) γ_k
    m_list, grad_gamma = [], []
    for k in range(3):
        k1 = (k + 1) % 3
        edge = corners[k1] - corners[k]
        length = np.linalg.norm(edge, axis=-1)
        m = np.cross(edge / length[:, None], n)  # outward in-plane edge normal
        dsum = d[k] + d[k1]
        gamma = np.log((dsum + length) / (dsum - length))
        s_vec += m[None] * gamma[..., None]
        s_dot += _dot(m[None], r[k]) * gamma
        grad_omega += np.cross(r[k], r[k1]) * (dsum / (d[k] * d[k1] * (d[k] * d[k1] + _dot(r[k], r[k1]))))[..., None]
        unit_sum = r[k] / d[k][..., None] + r[k1] / d[k1][..., None]
        grad_gamma.append(2.0 * length[None, :, None] * unit_sum / (dsum * dsum - length * length)[..., None])
        m_list.append(m)
    psi = (s_dot - h * omega) / FOUR_PI
    grad_psi = (omega[..., None] * n[None] - s_vec) / FOUR_PI
    phi = np.zeros((num_points, num_vertices))
    grad_phi = np.zeros((num_points, num_vertices, 3))
    faces = np.asarray(faces, dtype=np.int64)
    for i in range(3):
        g = np.cross(n, corners[(i + 2) % 3] - corners[(i + 1) % 3]) / (2.0 * area[:, None])  # ∇ barycentric i
        big_n = 1.0 + _dot(g[None], x - corners[i][None])
        gs = _dot(g[None], s_vec)
        contrib = (big_n * omega - h * gs) / FOUR_PI
        grad = g[None] * omega[..., None] + big_n[..., None] * grad_omega + n[None] * gs[..., None]
        for k in range(3):
            grad -= (h * _dot(g, m_list[k])[None])[..., None] * grad_gamma[k]
        grad /= FOUR_PI
        for p in range(num_points):
            np.add.at(phi[p], faces[:, i], contrib[p])
            np.add.at(grad_phi[p], faces[:, i], grad[p])
    del num_faces
    return phi, psi, grad_phi, grad_psi


def face_stretch_normals_ref(rest_vertices: np.ndarray, faces: np.ndarray, deformed_vertices: np.ndarray):
    """Green face terms b_j = s_j n'_j (stretch factor times deformed unit normal), shape (F, 3)."""
    p = _face_corners(rest_vertices, faces)
    q = _face_corners(deformed_vertices, faces)
    u, v = p[1] - p[0], p[2] - p[0]
    u2, v2 = q[1] - q[0], q[2] - q[0]
    area = 0.5 * np.linalg.norm(np.cross(u, v), axis=-1)
    s = np.sqrt(_dot(u2, u2) * _dot(v, v) - 2.0 * _dot(u2, v2) * _dot(u, v) + _dot(v2, v2) * _dot(u, u))
    s /= np.sqrt(8.0) * area
    cross = np.cross(u2, v2)
    return s[:, None] * cross / np.linalg.norm(cross, axis=-1, keepdims=True)


def green_map_ref(points, rest_vertices, faces, deformed_vertices):
    """Green cage map f(x) and its Jacobian J(x) (P, 3), (P, 3, 3), float64."""
    phi, psi, grad_phi, grad_psi = green_coordinates_ref(points, rest_vertices, faces)
    b = face_stretch_normals_ref(rest_vertices, faces, deformed_vertices)
    vd = np.asarray(deformed_vertices, dtype=np.float64)
    f = phi @ vd + psi @ b
    jac = np.einsum("vi,pvj->pij", vd, grad_phi) + np.einsum("fi,pfj->pij", b, grad_psi)
    return f, jac


# ---------------------------------------------------------------------------------------------- MVC
def mvc_weights_ju_ref(points, vertices, faces, eps: float = 1e-12):
    """Normalised 3D mean value coordinates by the robust pseudo-code of Ju, Schaefer, Warren (2005), (P, V).

    Independent of :func:`mvc_coordinates_ref` (which uses the mean-vector form and adds gradients).
    """
    x = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    out = np.zeros((len(x), len(v)))
    for p, xp in enumerate(x):
        e = v - xp
        dist = np.linalg.norm(e, axis=1)
        u = e / dist[:, None]
        total = np.zeros(len(v))
        for tri in faces:
            uu, dd = u[tri], dist[tri]
            ll = np.array([np.linalg.norm(uu[(i + 1) % 3] - uu[(i - 1) % 3]) for i in range(3)])
            theta = 2.0 * np.arcsin(np.clip(ll / 2.0, -1.0, 1.0))
            hh = theta.sum() / 2.0
            c = np.array(
                [
                    2.0 * np.sin(hh) * np.sin(hh - theta[i]) / (np.sin(theta[(i + 1) % 3]) * np.sin(theta[(i - 1) % 3]))
                    - 1.0
                    for i in range(3)
                ]
            )
            sign = np.sign(np.linalg.det(uu))
            s = sign * np.sqrt(np.maximum(1.0 - c * c, 0.0))
            if np.any(np.abs(s) <= eps):
                continue
            w = np.array(
                [
                    (theta[i] - c[(i + 1) % 3] * theta[(i - 1) % 3] - c[(i - 1) % 3] * theta[(i + 1) % 3])
                    / (dd[i] * np.sin(theta[(i + 1) % 3]) * s[(i - 1) % 3])
                    for i in range(3)
                ]
            )
            total[tri] += w
        out[p] = total / total.sum()
    return out


def mvc_coordinates_ref(points, vertices, faces):
    """Normalised MVC weights and gradients from the mean-vector form (see kernels/mvc.py), float64.

    Per face: u_i = (p_i - x)/d_i, m = ½ Σ_edges θ_jk (u_j × u_k)/|u_j × u_k|, λ = [u0 u1 u2]⁻¹ m,
    ŵ_i = λ_i / d_i; w = ŵ / Σŵ. Gradients by the chain rule (the same derivation as the kernel, written
    with full 3×3 Jacobians here). Faces nearly coplanar with x (|h| ≤ 1e-3 d) are Richardson-extrapolated
    from x ± δn, x ± 2δn (δ = 3e-3 d), where the direct form is accurate.

    Returns:
        w (P, V), grad_w (P, V, 3).
    """
    x = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    eye = np.eye(3)

    def skew(a):
        return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])

    def face_terms(xp, tri):
        e = v[tri] - xp
        d = np.linalg.norm(e, axis=1)
        u = e / d[:, None]
        du = [-(eye - np.outer(u[i], u[i])) / d[i] for i in range(3)]
        m = np.zeros(3)
        dm = np.zeros((3, 3))
        for j in range(3):
            k = (j + 1) % 3
            wv = np.cross(u[j], u[k])
            s = np.linalg.norm(wv)
            c = u[j] @ u[k]
            theta = np.arctan2(s, c)
            nrm = wv / s
            grad_theta = np.cross(nrm, u[j]) / d[j] + np.cross(u[k], nrm) / d[k]
            dw = -skew(u[k]) @ du[j] + skew(u[j]) @ du[k]
            dn = (eye - np.outer(nrm, nrm)) @ dw / s
            m += 0.5 * theta * nrm
            dm += 0.5 * (np.outer(nrm, grad_theta) + theta * dn)
        mat = u.T  # columns u_i
        lam = np.linalg.solve(mat, m)
        dlam = np.linalg.solve(mat, dm - sum(lam[i] * du[i] for i in range(3)))
        return lam / d, dlam / d[:, None] + (lam / (d * d))[:, None] * u

    w_all = np.zeros((len(x), len(v)))
    g_all = np.zeros((len(x), len(v), 3))
    for p, xp in enumerate(x):
        wh = np.zeros(len(v))
        gh = np.zeros((len(v), 3))
        for tri in faces:
            normal = np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
            normal /= np.linalg.norm(normal)
            d_min = np.linalg.norm(v[tri] - xp, axis=1).min()
            if abs(normal @ (v[tri[0]] - xp)) > 1e-3 * d_min:
                w_face, g_face = face_terms(xp, tri)
            else:  # next to the face's plane: Richardson extrapolation from x ± δn, x ± 2δn (δ = 3e-3 d)
                step = 3e-3 * d_min * normal
                terms = [face_terms(xp + k * step, tri) for k in (1, -1, 2, -2)]
                w_face = (4 * (terms[0][0] + terms[1][0]) - (terms[2][0] + terms[3][0])) / 6
                g_face = (4 * (terms[0][1] + terms[1][1]) - (terms[2][1] + terms[3][1])) / 6
            wh[tri] += w_face
            gh[tri] += g_face
        total = wh.sum()
        grad_total = gh.sum(axis=0)
        w_all[p] = wh / total
        g_all[p] = gh / total - np.outer(wh, grad_total) / (total * total)
    return w_all, g_all


def mvc_map_ref(points, rest_vertices, faces, deformed_vertices):
    """MVC cage map f(x) = Σ w_i v'_i and J = Σ v'_i ∇w_iᵀ, (P, 3), (P, 3, 3), float64."""
    w, gw = mvc_coordinates_ref(points, rest_vertices, faces)
    vd = np.asarray(deformed_vertices, dtype=np.float64)
    return w @ vd, np.einsum("vi,pvj->pij", vd, gw)


# ---------------------------------------------------------------------------------------------- geometry
def winding_numbers_ref(points, vertices, faces):
    """Generalised winding number Σ_faces Ω/(4π), shape (P,)."""
    x = np.asarray(points, dtype=np.float64)[:, None, :]
    r = [c[None] - x for c in _face_corners(vertices, faces)]
    d = [np.linalg.norm(rk, axis=-1) for rk in r]
    omega = 2.0 * np.arctan2(
        _dot(r[0], np.cross(r[1], r[2])),
        d[0] * d[1] * d[2] + _dot(r[0], r[1]) * d[2] + _dot(r[1], r[2]) * d[0] + _dot(r[2], r[0]) * d[1],
    )
    return omega.sum(axis=1) / FOUR_PI


def face_rigid_transforms_ref(rest_vertices, faces, deformed_vertices):
    """Per-face rotation R (F, 3, 3) and centroids c, c' (F, 3) with x' = R (x - c) + c'.

    R maps the rest frame (first edge, normal × first edge, normal) onto the deformed one.
    """

    def frames(vertices):
        p = _face_corners(vertices, faces)
        e1 = p[1] - p[0]
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        e2 = np.cross(n, e1)
        return np.stack([e1, e2, n], axis=2), (p[0] + p[1] + p[2]) / 3.0

    rest_frame, rest_centroid = frames(np.asarray(rest_vertices, dtype=np.float64))
    new_frame, new_centroid = frames(np.asarray(deformed_vertices, dtype=np.float64))
    return np.einsum("fij,fkj->fik", new_frame, rest_frame), rest_centroid, new_centroid


def polar_rotation_ref(jacobians: np.ndarray) -> np.ndarray:
    """Closest proper rotation to each J (SVD, smallest singular direction flipped when det J < 0), (N, 3, 3)."""
    u, _, vt = np.linalg.svd(np.asarray(jacobians, dtype=np.float64))
    flip = np.linalg.det(u @ vt) < 0.0
    u[flip, :, 2] *= -1.0
    return u @ vt


# ---------------------------------------------------------------------------------------------- SH
def sh_basis_ref(dirs: np.ndarray, degree: int) -> np.ndarray:
    """3DGS real SH basis Y_k(d) for unit directions (M, 3), shape (M, (degree + 1)²)."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    cols = [np.full_like(x, SH_C0)]
    if degree >= 1:
        cols += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        cols += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        cols += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return np.stack(cols, axis=1)


def rotate_sh_ref(sh: np.ndarray, rotations: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """SH coefficients c' (N, K, 3) with Σ c'_k Y_k(d) = Σ c_k Y_k(Rᵀ d) for every direction d.

    Solved per splat and band by least squares over 64 random directions (independent of the kernel's
    fixed sample set).
    """
    rng = np.random.default_rng(7) if rng is None else rng
    sh = np.asarray(sh, dtype=np.float64)
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    basis = sh_basis_ref(dirs, degree)
    out = sh.copy()
    for n, rot in enumerate(np.asarray(rotations, dtype=np.float64)):
        rotated_basis = sh_basis_ref(dirs @ rot, degree)  # rows Y(Rᵀ d)
        for band in range(1, degree + 1):
            sl = slice(band * band, (band + 1) * (band + 1))
            values = rotated_basis[:, sl] @ sh[n, sl]  # (64, 3) old function at Rᵀ d
            out[n, sl] = np.linalg.lstsq(basis[:, sl], values, rcond=None)[0]
    return out


# ---------------------------------------------------------------------------------------------- test cages
class SimpleCage:
    """Stand-in for ``warpcage.cage.Cage`` in tests: only ``vertices`` (V, 3) float64 and ``faces`` (F, 3) int32."""

    def __init__(self, vertices, faces):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int32)


def icosphere_cage(subdivisions: int = 1, radius: float = 1.0) -> SimpleCage:
    """Icosphere (42 vertices / 80 faces at 1 subdivision), outward faces (trimesh)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return SimpleCage(mesh.vertices, mesh.faces)


def cube_cage(size: float = 1.0) -> SimpleCage:
    """Axis-aligned cube centred at the origin, 8 vertices / 12 faces, outward faces (trimesh)."""
    import trimesh

    mesh = trimesh.creation.box(extents=(size, size, size))
    return SimpleCage(mesh.vertices, mesh.faces)


def bump_box_cage() -> SimpleCage:
    """Unit box (98 vertices / 192 faces) whose top face has a smooth bump of height 0.3: a non-convex cage
    whose bump faces' planes cut through the interior."""
    import trimesh

    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide().subdivide()
    v = np.array(mesh.vertices, dtype=np.float64)
    top = (np.abs(v[:, 2] - 0.5) < 1e-9) & (np.abs(v[:, 0]) < 0.49) & (np.abs(v[:, 1]) < 0.49)
    v[top, 2] += 0.3 * np.exp(-(v[top, 0] ** 2 + v[top, 1] ** 2) / 0.05)
    return SimpleCage(v, mesh.faces)


def tent_cube_cage() -> SimpleCage:
    """Unit cube whose first triangle is split at its centroid, raised 0.1 outwards (9 vertices / 14 faces): an odd
    V and V + F (the Green and MVC tables' column counts)."""
    cube = cube_cage()
    a, b, c = cube.faces[0]
    corners = cube.vertices[[a, b, c]]
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    apex = corners.mean(axis=0) + 0.1 * normal / np.linalg.norm(normal)
    m = len(cube.vertices)
    faces = np.vstack([cube.faces[1:], [[a, b, m], [b, c, m], [c, a, m]]])
    return SimpleCage(np.vstack([cube.vertices, apex]), faces)


def interior_points(cage_name: str, count: int, rng: np.random.Generator) -> np.ndarray:
    """Random points safely inside the named test cage ("sphere", "cube", "tent", "bump"), shape (count, 3)."""
    if cage_name == "sphere":
        d = rng.normal(size=(count, 3))
        return d * (rng.uniform(0.0, 0.75, size=count) ** (1 / 3) * 0.75 / np.linalg.norm(d, axis=1))[:, None]
    half = 0.42 if cage_name in ("cube", "tent") else 0.4
    return rng.uniform(-half, half, size=(count, 3))


def make_cage(cage_name: str) -> SimpleCage:
    return {"sphere": icosphere_cage, "cube": cube_cage, "tent": tent_cube_cage, "bump": bump_box_cage}[cage_name]()


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation matrix (3, 3)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
