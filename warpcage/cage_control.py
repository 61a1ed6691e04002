"""Cage control by (decomposed) Neural Jacobian Fields: per-face targets → Poisson solve → cage vertices.

The paper (§3.2.2) positions the cage vertices V' from per-face 3×3 targets T_i by the least-squares
problem of Neural Jacobian Fields (Aigerman et al. 2022)::

    V' = argmin_X Σ_i w_i ‖X ∇_iᵀ − T_i‖²_F   ⇔   L X = Gᵀ M vec(T),   L = Gᵀ M G

with G = ``igl.grad`` (3F × V, rows blocked all-x, all-y, all-z faces), M = diag(w) repeated ×3 and
w_i = twice the rest area of face i (L = −2 · cotmatrix). Three parametrisations of the targets:

* ``dnjf`` (the paper's decomposed NJF, default): T_i = R_i S_i J_i with R_i from a 6D vector
  (Zhou et al. 2019), S_i symmetric from 6 numbers, J_i = I − n_i n_iᵀ the rest per-face Jacobian.
* ``njf``: free per-face 3×3 matrices M_i = T_i, starting at J_i.
* ``vertices``: the cage vertices themselves (offsets from the rest cage), no solve.

Gauge. L is singular: its null space is the constants on each connected component (translation).
The solve returns the least-squares solution whose per-component *vertex mean* equals the rest cage's,
i.e. the rest centroid (unweighted mean of the vertices) of every component is pinned. On the device,
x = x_rest + L⁺ (rhs(T) − rhs(J)), where L⁺ = P K P is the pseudo-inverse (K the inverse of L with one
vertex per component pinned, P the per-component centring projector), factored once on the host in
float64 and stored dense in float32. Identity parameters give rhs(T) − rhs(J) = 0 exactly, so they
reproduce the rest vertices bit for bit. L⁺ is symmetric, so the adjoint of the solve is the same
product; it is written by hand and recorded with ``wp.Tape.record_func``.

Letters: V cage vertices, F cage faces.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import igl
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
import warp as wp

from warpcage.kernels import njf

from .errors import CageError, WarpcageError
from .rotation import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from .tape import active_tape
from .types import CageLike, Devicelike

__all__ = [
    "CageControl",
    "CageQuality",
    "PoissonSolver",
    "cage_quality",
    "count_flipped_faces",
    "face_jacobians",
    "interpolate_cages",
    "polar_decompose",
    "slerp_rotations",
]

ControlMode = Literal["dnjf", "njf", "vertices"]
_MODES = ("dnjf", "njf", "vertices")

#: Rows per chunk of the dense product on CUDA (more chunks → more threads; summed in a fixed order).
_CUDA_CHUNK_LENGTH = 64


# ----------------------------------------------------------------------------------------------------
# Host-side validation and geometry (float64)
# ----------------------------------------------------------------------------------------------------


def _host(value) -> np.ndarray:
    return value.numpy() if isinstance(value, wp.array) else np.asarray(value)


def _cage_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validated (V, 3) float64 vertices and (F, 3) int32 faces; accepts an object with .vertices/.faces."""
    if faces is None:
        if not (hasattr(vertices, "vertices") and hasattr(vertices, "faces")):
            raise CageError("give cage vertices and faces, or an object with .vertices and .faces")
        vertices, faces = vertices.vertices, vertices.faces
    v = _host(vertices)
    f = _host(faces)
    if v.dtype.kind not in "fiu" or v.ndim != 2 or v.shape[1] != 3:
        raise CageError(f"cage vertices must be a numeric (V, 3) array, got shape {v.shape} dtype {v.dtype}")
    if f.dtype.kind not in "iu" or f.ndim != 2 or f.shape[1] != 3:
        raise CageError(f"cage faces must be an integer (F, 3) array, got shape {f.shape} dtype {f.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if len(f) == 0:
        raise CageError("the cage has no faces")
    if not np.all(np.isfinite(v)):
        raise CageError(f"{int((~np.isfinite(v)).any(axis=1).sum())} cage vertices are not finite")
    if f.min() < 0 or f.max() >= len(v):
        raise CageError(f"cage face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    f = np.ascontiguousarray(f, dtype=np.int32)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    if np.any(repeated):
        raise CageError(f"cage face {int(np.flatnonzero(repeated)[0])} repeats a vertex index")
    double_areas = _double_areas(v, f)
    extent = float(np.ptp(v[np.unique(f)], axis=0).max())
    degenerate = double_areas <= 1e-12 * max(extent, 1e-300) ** 2
    if np.any(degenerate):
        raise CageError(
            f"{int(degenerate.sum())} cage face(s) have zero area, first is face {int(np.flatnonzero(degenerate)[0])}"
        )
    return v, f


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised face normals (P1 − P0) × (P2 − P0), shape (F, 3); length = twice the area."""
    p0, p1, p2 = (vertices[faces[:, k]] for k in range(3))
    return np.cross(p1 - p0, p2 - p0)


def _double_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return np.linalg.norm(_face_normals(vertices, faces), axis=1)


def _unit_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    normals = _face_normals(vertices, faces)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _face_gradients(gradient_operator: scipy.sparse.spmatrix, faces: np.ndarray) -> np.ndarray:
    """Per-face hat-function gradients g[i, k] = ∇φ_(faces[i, k]) on face i, shape (F, 3 corners, 3 xyz).

    Read from ``igl.grad`` (rows d·F + i hold the d-th derivative on face i).
    """
    count = len(faces)
    operator = scipy.sparse.csr_matrix(gradient_operator)
    gradients = np.empty((count, 3, 3))
    rows = np.arange(count)
    for d in range(3):
        block = operator[d * count : (d + 1) * count]
        for k in range(3):
            gradients[:, k, d] = np.asarray(block[rows, faces[:, k]]).ravel()
    return gradients


def _face_pairs(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge (E, 2) int32 and their weights ℓ_e / d_e (edge length over centroid
    distance, the finite-volume discretisation of ∫|∇·|² dA), float64."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owners = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((owners, edges[:, 1], edges[:, 0]))
    edges, owners = edges[order], owners[order]
    starts = np.flatnonzero(np.r_[True, np.any(edges[1:] != edges[:-1], axis=1)])
    sizes = np.diff(np.r_[starts, len(edges)])
    pairs, pair_edges = [], []
    for start, size in zip(starts[sizes >= 2], sizes[sizes >= 2]):
        group = owners[start : start + size]
        for a in range(size):
            for b in range(a + 1, size):
                pairs.append((group[a], group[b]))
                pair_edges.append(edges[start])
    if not pairs:
        return np.zeros((0, 2), np.int32), np.zeros(0)
    pair_array = np.asarray(pairs, np.int32)
    edge_array = np.asarray(pair_edges)
    lengths = np.linalg.norm(vertices[edge_array[:, 0]] - vertices[edge_array[:, 1]], axis=1)
    centroids = vertices[faces].mean(axis=1)
    distances = np.linalg.norm(centroids[pair_array[:, 0]] - centroids[pair_array[:, 1]], axis=1)
    return pair_array, lengths / np.maximum(distances, 1e-12 * lengths.max())


def _component_means(points: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    """Per-vertex mean of each vertex's connected component, shape (V, 3)."""
    sums = np.zeros((count, 3))
    np.add.at(sums, labels, points)
    return (sums / np.bincount(labels, minlength=count)[:, None])[labels]


def _check_device_array(name: str, array, dtype, shape: tuple[int, ...], device) -> None:
    if not isinstance(array, wp.array):
        raise WarpcageError(f"{name} must be a wp.array, got {type(array).__name__}")
    if array.dtype != dtype or array.shape != shape:
        raise WarpcageError(
            f"{name} must have shape {shape} and dtype {wp.types.type_repr(dtype)}, got "
            f"shape {array.shape} dtype {wp.types.type_repr(array.dtype)}"
        )
    if array.device != device:
        raise WarpcageError(f"{name} is on {array.device}, expected {device}")


# ----------------------------------------------------------------------------------------------------
# Poisson solver
# ----------------------------------------------------------------------------------------------------


class PoissonSolver:
    """The cage's NJF Poisson system, factored once: per-face targets → cage vertices.

    Construction (host, float64): G = ``igl.grad``, w = ``igl.doublearea``, L = Gᵀ M G; a sparse LU of L
    with one vertex pinned per connected component (for ``solve_numpy``), and the dense pseudo-inverse
    L⁺ (V × V float32 on the device, for ``solve``). See the module docstring for the gauge: each
    component's vertex mean stays at its rest value.

    Args:
        vertices: Rest cage vertices, world units, shape (V, 3) (float64 recommended), or an object with
            ``.vertices`` / ``.faces`` (then leave ``faces`` out).
        faces: Triangles as vertex indices, counter-clockwise seen from outside, shape (F, 3) int.
        device: Warp device of the device arrays; ``None`` = the device of a ``wp.array`` input, else
            Warp's default device.
        device_inverse: Build the dense device inverse now (``True``) or on the first ``solve`` call.
        max_dense_vertices: Largest V for which the dense V×V inverse may be built (memory 4·V² bytes).

    Attributes:
        rest_vertices: Rest vertices (V, 3) float64; ``faces``: (F, 3) int32.
        double_areas: Face weights w_i = twice the rest areas, (F,) float64.
        laplacian: L = Gᵀ M G (= −2 · cotmatrix), sparse (V, V) float64.
        face_gradients_numpy: Hat-function gradients g[i, k] of corner k on face i, (F, 3, 3) float64.
        rest_jacobians_numpy: J_i = I − n_i n_iᵀ, (F, 3, 3) float64.
        component_count, component_labels: Connected components of the cage (an unreferenced vertex is
            one of its own and stays at rest).
        rest_vertices_device, faces_device, face_gradients, face_weights, rest_jacobians: The same on
            ``device`` (vec3, vec3i, mat33, float32, mat33); ``inverse``: L⁺, (V, V) float32 (4·V² bytes,
            61 MiB at V = 4000).

    Raises:
        CageError: malformed arrays, zero-area faces, or a cage too large for the dense inverse.
    """

    def __init__(
        self,
        vertices: np.ndarray | CageLike,
        faces: np.ndarray | None = None,
        *,
        device: Devicelike = None,
        device_inverse: bool = True,
        max_dense_vertices: int = 8192,
    ):
        if device is None:
            device = vertices.device if isinstance(vertices, wp.array) else None
        self.rest_vertices, self.faces = _cage_arrays(vertices, faces)
        self.device = wp.get_device(device)
        self.max_dense_vertices = int(max_dense_vertices)
        vertex_count, face_count = len(self.rest_vertices), len(self.faces)

        faces64 = self.faces.astype(np.int64)
        gradient_operator = igl.grad(self.rest_vertices, faces64)
        self.double_areas = igl.doublearea(self.rest_vertices, faces64).ravel()
        #: Gᵀ M, shape (V, 3F) sparse: rhs = Gᵀ M vec(T) with vec(T)[d·F + i, a] = T_i[a, d].
        self._grad_t_mass = (gradient_operator.T @ scipy.sparse.diags(np.tile(self.double_areas, 3))).tocsr()
        self.laplacian = (self._grad_t_mass @ gradient_operator).tocsc()
        self.face_gradients_numpy = _face_gradients(gradient_operator, self.faces)
        normals = _unit_normals(self.rest_vertices, self.faces)
        #: Rest per-face Jacobians J_i = I − n nᵀ (rank 2), shape (F, 3, 3) float64.
        self.rest_jacobians_numpy = np.eye(3)[None] - normals[:, :, None] * normals[:, None, :]

        adjacency = scipy.sparse.coo_matrix(
            (np.ones(3 * face_count), (self.faces.ravel(), np.roll(self.faces, 1, axis=1).ravel())),
            shape=(vertex_count, vertex_count),
        )
        self.component_count, self.component_labels = scipy.sparse.csgraph.connected_components(
            adjacency, directed=False
        )
        first = np.unique(self.component_labels, return_index=True)[1]
        self._free = np.setdiff1d(np.arange(vertex_count), first)
        self._rest_means = _component_means(self.rest_vertices, self.component_labels, self.component_count)
        if len(self._free):
            pinned = self.laplacian[self._free][:, self._free].tocsc()
            self._host_factor = scipy.sparse.linalg.splu(pinned)

        d = self.device
        self.rest_vertices_device = wp.array(self.rest_vertices, dtype=wp.vec3, device=d)
        self.faces_device = wp.array(self.faces, dtype=wp.vec3i, device=d)
        self.face_gradients = wp.array(self.face_gradients_numpy, dtype=wp.mat33, device=d)
        self.face_weights = wp.array(self.double_areas, dtype=float, device=d)
        self.rest_jacobians = wp.array(self.rest_jacobians_numpy, dtype=wp.mat33, device=d)
        # Vertex → (face, corner) CSR, sorted by vertex then face: a fixed summation order.
        corner_vertices = self.faces.ravel()
        order = np.argsort(corner_vertices, kind="stable")
        self._corner_offsets = wp.array(
            np.r_[0, np.cumsum(np.bincount(corner_vertices, minlength=vertex_count))], dtype=int, device=d
        )
        self._corner_faces = wp.array((order // 3).astype(np.int32), dtype=int, device=d)
        self._corner_slots = wp.array((order % 3).astype(np.int32), dtype=int, device=d)

        if d.is_cuda:
            self._configure_product(_CUDA_CHUNK_LENGTH, read_columns=True)
        else:
            self._configure_product(vertex_count, read_columns=False)
        self._rhs = wp.empty(vertex_count, dtype=wp.vec3, device=d)
        self._adj_rhs = wp.empty(vertex_count, dtype=wp.vec3, device=d)
        self._zeros = wp.zeros(vertex_count, dtype=wp.vec3, device=d)
        self.inverse: wp.array | None = None
        if device_inverse:
            self._build_inverse()

    @property
    def vertex_count(self) -> int:
        """V, the number of cage vertices."""
        return len(self.rest_vertices)

    @property
    def face_count(self) -> int:
        """F, the number of cage faces."""
        return len(self.faces)

    def _build_inverse(self) -> None:
        vertex_count = self.vertex_count
        if vertex_count > self.max_dense_vertices:
            raise CageError(
                f"the cage has {vertex_count} vertices; the dense Poisson inverse is limited to "
                f"{self.max_dense_vertices} (simplify the cage or raise max_dense_vertices)"
            )
        inverse = np.zeros((vertex_count, vertex_count))
        for component in range(self.component_count):
            members = np.flatnonzero(self.component_labels == component)
            if len(members) < 2:
                continue
            block = self.laplacian[members][:, members].toarray()
            try:
                factor = scipy.linalg.cho_factor(block[1:, 1:], lower=True, check_finite=False)
            except np.linalg.LinAlgError as error:
                raise CageError(
                    f"the cage Laplacian is not positive definite ({error}); check for degenerate faces"
                ) from error
            pinned = np.zeros_like(block)
            pinned[1:, 1:] = scipy.linalg.cho_solve(factor, np.eye(len(members) - 1), check_finite=False)
            pinned = 0.5 * (pinned + pinned.T)
            row_means = pinned.mean(axis=1)
            pinned -= row_means[:, None]
            pinned -= row_means[None, :]
            pinned += row_means.mean()
            inverse[np.ix_(members, members)] = pinned
        self.inverse = wp.array(inverse.astype(np.float32), dtype=float, device=self.device)

    def _configure_product(self, chunk_length: int, *, read_columns: bool) -> None:
        """Layout of the dense product: rows per chunk and whether threads read A by columns (CUDA) or
        rows (CPU); both give the same result because A is symmetric."""
        self._chunk_length = max(int(chunk_length), 1)
        self._read_columns = int(read_columns)
        chunks = max(-(-self.vertex_count // self._chunk_length), 1)
        self._partial = wp.empty((chunks, self.vertex_count), dtype=wp.vec3, device=self.device)

    def _multiply_inverse(self, vector: wp.array, base: wp.array, result: wp.array) -> None:
        """result = base + L⁺ vector (all shape [V] vec3), not recorded on the tape."""
        vertex_count = self.vertex_count
        wp.launch(
            njf.multiply_symmetric_partial_kernel,
            dim=(self._partial.shape[0], vertex_count),
            inputs=[self.inverse, vector, self._chunk_length, self._read_columns],
            outputs=[self._partial],
            device=self.device,
            record_tape=False,
        )
        wp.launch(
            njf.sum_partials_kernel,
            dim=vertex_count,
            inputs=[self._partial, base],
            outputs=[result],
            device=self.device,
            record_tape=False,
        )

    def solve(self, targets: wp.array) -> wp.array:
        """Cage vertices whose per-face Jacobians best fit ``targets`` (device, differentiable).

        Records its hand-written adjoint on the active ``wp.Tape`` when ``targets.requires_grad``; the
        adjoint accumulates into ``targets.grad``.

        Args:
            targets: Per-face target Jacobians T_i (row a, column d = ∂x_a/∂X_d), shape [F], mat33, on
                ``self.device``. Only the tangential part T_i (I − n_i n_iᵀ) of each matters.

        Returns:
            Deformed cage vertices, world units, shape [V], vec3; each component's vertex mean equals
            the rest one. A new array (``requires_grad`` like ``targets``).
        """
        _check_device_array("targets", targets, wp.mat33, (self.face_count,), self.device)
        if self.inverse is None:
            self._build_inverse()
        vertices = wp.empty(self.vertex_count, dtype=wp.vec3, device=self.device, requires_grad=targets.requires_grad)
        wp.launch(
            njf.assemble_poisson_rhs_kernel,
            dim=self.vertex_count,
            inputs=[
                targets,
                self.rest_jacobians,
                self.face_gradients,
                self.face_weights,
                self._corner_offsets,
                self._corner_faces,
                self._corner_slots,
            ],
            outputs=[self._rhs],
            device=self.device,
            record_tape=False,
        )
        self._multiply_inverse(self._rhs, self.rest_vertices_device, vertices)
        tape = active_tape()
        if tape is not None and targets.requires_grad:
            tape.record_func(backward=lambda: self._solve_adjoint(targets, vertices), arrays=[targets, vertices])
        return vertices

    def _solve_adjoint(self, targets: wp.array, vertices: wp.array) -> None:
        """targets.grad += ∂(vertices)/∂(targets)ᵀ vertices.grad (L⁺ is symmetric: the same product)."""
        self._multiply_inverse(vertices.grad, self._zeros, self._adj_rhs)
        wp.launch(
            njf.assemble_poisson_rhs_adjoint_kernel,
            dim=self.face_count,
            inputs=[self._adj_rhs, self.faces_device, self.face_gradients, self.face_weights],
            outputs=[targets.grad],
            device=self.device,
            record_tape=False,
        )

    def solve_numpy(self, targets: np.ndarray) -> np.ndarray:
        """Host float64 solve with the sparse factor: the same least-squares problem and gauge as ``solve``.

        Args:
            targets: Per-face target Jacobians, shape (F, 3, 3) (row a, column d = ∂x_a/∂X_d).

        Returns:
            Cage vertices, shape (V, 3) float64, each component's vertex mean equal to the rest one.
        """
        targets = np.asarray(targets, dtype=np.float64)
        if targets.shape != (self.face_count, 3, 3):
            raise WarpcageError(f"targets must have shape ({self.face_count}, 3, 3), got {targets.shape}")
        rhs = self._grad_t_mass @ targets.transpose(2, 0, 1).reshape(3 * self.face_count, 3)
        vertices = np.zeros((self.vertex_count, 3))
        if len(self._free):
            vertices[self._free] = self._host_factor.solve(np.ascontiguousarray(rhs[self._free]))
        labels, count = self.component_labels, self.component_count
        return vertices - _component_means(vertices, labels, count) + self._rest_means


# ----------------------------------------------------------------------------------------------------
# Cage control
# ----------------------------------------------------------------------------------------------------


def _identity_rotations_6d(face_count: int) -> np.ndarray:
    return np.tile(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32), (face_count, 1))


def _identity_stretches(face_count: int) -> np.ndarray:
    return np.tile(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], np.float32), (face_count, 1))


class CageControl:
    """Differentiable parameters that position the cage (paper §3.2.2).

    ``parameters`` are flat vec3 arrays with ``requires_grad`` (for :class:`warpcage.optimize.Adam`):

    * ``dnjf``: ``[rotations, stretches]``: 6D rotations [2F] vec3 (pair (a1, a2) of face i at 2i, 2i+1,
      identity (1,0,0), (0,1,0)) and symmetric stretches [2F] vec3 (diagonal xx, yy, zz at 2i,
      off-diagonal xy, xz, yz at 2i+1, identity (1,1,1), (0,0,0)); targets T_i = R_i S_i J_i.
    * ``njf``: ``[jacobian_rows]``: the rows of free per-face matrices M_i, [3F] vec3, start J_i.
    * ``vertices``: ``[offsets]``: vertex offsets from the rest cage, [V] vec3, start 0.

    All start exactly at the rest cage. ``dnjf`` and ``njf`` go through ``PoissonSolver.solve`` and so
    keep each connected component's vertex mean at its rest value; ``vertices`` can translate.

    Args:
        vertices: Rest cage vertices (V, 3), or an object with ``.vertices`` / ``.faces`` (``warpcage.Cage``).
        faces: Triangles (F, 3) int, counter-clockwise seen from outside; leave out with a cage object.
        mode: Parametrisation, ``"dnjf"`` (default), ``"njf"`` or ``"vertices"``.
        device: Warp device; ``None`` = the inputs' device (Warp's default for host arrays).
        solver: A ``PoissonSolver`` of the same rest cage to share (its factorisation is the costly part).

    Raises:
        CageError: bad cage arrays; WarpcageError: unknown mode or a solver of another cage.
    """

    def __init__(
        self,
        vertices: np.ndarray | CageLike,
        faces: np.ndarray | None = None,
        *,
        mode: ControlMode = "dnjf",
        device: Devicelike = None,
        solver: PoissonSolver | None = None,
    ):
        if mode not in _MODES:
            raise WarpcageError(f"mode must be one of {_MODES}, got {mode!r}")
        self.mode = mode
        if solver is None:
            solver = PoissonSolver(vertices, faces, device=device, device_inverse=mode != "vertices")
        else:
            rest, tris = _cage_arrays(vertices, faces)
            if rest.shape != solver.rest_vertices.shape or not (
                np.array_equal(rest, solver.rest_vertices) and np.array_equal(tris, solver.faces)
            ):
                raise WarpcageError("the given PoissonSolver was built for another cage")
            if device is not None and wp.get_device(device) != solver.device:
                raise WarpcageError(f"the given PoissonSolver lives on {solver.device}, not {device}")
        self.solver = solver
        self.device = solver.device
        self.rest_vertices = solver.rest_vertices
        self.faces = solver.faces

        areas = 0.5 * solver.double_areas
        self._area_fractions = wp.array(areas / areas.sum(), dtype=float, device=self.device)
        pairs, pair_weights = _face_pairs(self.rest_vertices, self.faces)
        self._face_pairs = wp.array(pairs, dtype=wp.vec2i, device=self.device)
        self._pair_weights = wp.array(pair_weights, dtype=float, device=self.device)

        face_count, vertex_count = solver.face_count, solver.vertex_count
        make = lambda count: wp.zeros(count, dtype=wp.vec3, device=self.device, requires_grad=True)  # noqa: E731
        if mode == "dnjf":
            self.rotations, self.stretches = make(2 * face_count), make(2 * face_count)
            self.parameters: list[wp.array] = [self.rotations, self.stretches]
        elif mode == "njf":
            self.jacobian_rows = make(3 * face_count)
            self.parameters = [self.jacobian_rows]
        else:
            self.offsets = make(vertex_count)
            self.parameters = [self.offsets]
        self.reset()

    def reset(self) -> None:
        """Set the parameters back to the rest cage, in place (the arrays stay the same objects), and
        zero their gradients. An optimiser's own state (Adam moments) is not touched."""
        face_count = self.solver.face_count
        if self.mode == "dnjf":
            self.rotations.assign(_identity_rotations_6d(face_count))
            self.stretches.assign(_identity_stretches(face_count))
        elif self.mode == "njf":
            self.jacobian_rows.assign(self.solver.rest_jacobians_numpy.reshape(-1, 3).astype(np.float32))
        else:
            self.offsets.zero_()
        for parameter in self.parameters:
            parameter.grad.zero_()

    def set_from_vertices(self, vertices: np.ndarray) -> None:
        """Set the parameters so the control reproduces a given cage (up to the gauge translation).

        ``dnjf``: the polar decomposition R S of each face's deformation gradient; ``njf``: its NJF
        Jacobian F_i J_i; ``vertices``: the offsets.

        Args:
            vertices: A deformed cage with the rest topology, world units, shape (V, 3).
        """
        deformed = np.asarray(vertices, dtype=np.float64)
        if deformed.shape != self.rest_vertices.shape:
            raise WarpcageError(f"vertices must have shape {self.rest_vertices.shape}, got {deformed.shape}")
        if self.mode == "vertices":
            self.offsets.assign((deformed - self.rest_vertices).astype(np.float32))
            return
        gradients = face_jacobians(self.rest_vertices, self.faces, deformed)
        if self.mode == "njf":
            rows = gradients @ self.solver.rest_jacobians_numpy
            self.jacobian_rows.assign(rows.reshape(-1, 3).astype(np.float32))
            return
        rotations, stretches = polar_decompose(gradients)
        self.rotations.assign(rotations[:, :, :2].transpose(0, 2, 1).reshape(-1, 3).astype(np.float32))
        packed = np.stack([stretches[:, [0, 1, 2], [0, 1, 2]], stretches[:, [0, 0, 1], [1, 2, 2]]], axis=1)
        self.stretches.assign(packed.reshape(-1, 3).astype(np.float32))

    def face_targets(self) -> wp.array:
        """Per-face target Jacobians T_i of the current parameters, shape [F], mat33 (``dnjf``/``njf``).

        Recorded on the active ``wp.Tape``.
        """
        if self.mode == "vertices":
            raise WarpcageError("mode 'vertices' has no face targets")
        targets = wp.empty(self.solver.face_count, dtype=wp.mat33, device=self.device, requires_grad=True)
        if self.mode == "dnjf":
            wp.launch(
                njf.compose_dnjf_targets_kernel,
                dim=self.solver.face_count,
                inputs=[self.rotations, self.stretches, self.solver.rest_jacobians],
                outputs=[targets],
                device=self.device,
            )
        else:
            wp.launch(
                njf.gather_jacobian_rows_kernel,
                dim=self.solver.face_count,
                inputs=[self.jacobian_rows],
                outputs=[targets],
                device=self.device,
            )
        return targets

    def deformed_vertices(self) -> wp.array:
        """The cage positioned by the current parameters, world units, shape [V], vec3 (a new array).

        Every launch is recorded on the active ``wp.Tape``, so ``tape.backward`` reaches
        ``parameters[i].grad``. Arrays stay on the device (no host round trip).
        """
        if self.mode == "vertices":
            vertices = wp.empty(self.solver.vertex_count, dtype=wp.vec3, device=self.device, requires_grad=True)
            wp.launch(
                njf.offset_vertices_kernel,
                dim=self.solver.vertex_count,
                inputs=[self.solver.rest_vertices_device, self.offsets],
                outputs=[vertices],
                device=self.device,
            )
            return vertices
        return self.solver.solve(self.face_targets())

    def deformed_vertices_numpy(self) -> np.ndarray:
        """``deformed_vertices()`` copied to the host, shape (V, 3) float64 (do not call inside a Tape)."""
        return self.deformed_vertices().numpy().astype(np.float64)

    # --- regularisers: each adds weight · E to loss[0] (shape [1] float32), recorded on the Tape -------

    def _check_loss(self, loss: wp.array) -> None:
        _check_device_array("loss", loss, wp.float32, (1,), self.device)

    def _require_mode(self, term: str, mode: str) -> None:
        if self.mode != mode:
            raise WarpcageError(f"{term} needs mode {mode!r}, this control is {self.mode!r}")

    def add_rotation_smoothness(self, loss: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_e (ℓ_e / d_e) ‖R_i − R_j‖²_F over faces i, j sharing edge e (``dnjf``).

        ℓ_e is the rest edge length, d_e the rest distance of the two face centroids: a discrete Dirichlet
        energy ∫ |∇R|² dA of the rotation field, independent of cage scale. Zero at the rest cage.
        """
        self._require_mode("rotation smoothness", "dnjf")
        self._check_loss(loss)
        wp.launch(
            njf.rotation_smoothness_loss_kernel,
            dim=self._face_pairs.shape[0],
            inputs=[self.rotations, self._face_pairs, self._pair_weights, float(weight)],
            outputs=[loss],
            device=self.device,
        )

    def add_stretch_penalty(self, loss: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_i (A_i / ΣA) ‖S_i − I‖²_F, the area-weighted mean stretch deviation.

        Needs mode ``dnjf``. Zero at the rest cage; keeps S near identity (it does not force S to be SPD).
        """
        self._require_mode("the stretch penalty", "dnjf")
        self._check_loss(loss)
        wp.launch(
            njf.stretch_deviation_loss_kernel,
            dim=self.solver.face_count,
            inputs=[self.stretches, self._area_fractions, float(weight)],
            outputs=[loss],
            device=self.device,
        )

    def add_jacobian_penalty(self, loss: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_i (A_i / ΣA) ‖M_i − J_i‖²_F, the deviation of free Jacobians from rest.

        Needs mode ``njf``. Zero at the rest cage.
        """
        self._require_mode("the Jacobian penalty", "njf")
        self._check_loss(loss)
        wp.launch(
            njf.jacobian_deviation_loss_kernel,
            dim=self.solver.face_count,
            inputs=[self.jacobian_rows, self.solver.rest_jacobians, self._area_fractions, float(weight)],
            outputs=[loss],
            device=self.device,
        )

    def add_laplacian_smoothness(self, loss: wp.array, vertices: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_i (A_i / ΣA) ‖∇_i (x − x_rest)‖²_F (any mode).

        The cotangent-Laplacian quadratic form tr(Dᵀ L D) / (2 ΣA) of the displacement D = x − x_rest
        (L = Gᵀ M G of the rest cage): zero for translations, large for rough offsets.

        Args:
            loss: Scalar loss, shape [1] float32, accumulated into.
            vertices: Deformed cage vertices (e.g. ``deformed_vertices()``), shape [V], vec3.
            weight: Multiplier of the term.
        """
        self._check_loss(loss)
        _check_device_array("vertices", vertices, wp.vec3, (self.solver.vertex_count,), self.device)
        wp.launch(
            njf.displacement_dirichlet_loss_kernel,
            dim=self.solver.face_count,
            inputs=[
                vertices,
                self.solver.rest_vertices_device,
                self.solver.faces_device,
                self.solver.face_gradients,
                self._area_fractions,
                float(weight),
            ],
            outputs=[loss],
            device=self.device,
        )

    def quality(self, vertices: np.ndarray | None = None) -> CageQuality:
        """Quality measures of a deformed cage (default: the current one), host side."""
        deformed = self.deformed_vertices_numpy() if vertices is None else vertices
        return cage_quality(self.rest_vertices, self.faces, deformed)


# ----------------------------------------------------------------------------------------------------
# Host helpers: per-face deformation gradients, polar decomposition, interpolation, quality
# ----------------------------------------------------------------------------------------------------


def face_jacobians(rest_vertices: np.ndarray, faces: np.ndarray, deformed_vertices: np.ndarray) -> np.ndarray:
    """Per-face 3×3 deformation gradients of a deformed cage, host float64.

    F_i maps the rest edge vectors of face i to the deformed ones and the rest unit normal to the deformed
    unit normal: F_i = [e1' e2' n'] [e1 e2 n]⁻¹, so det F_i > 0. F_i (I − n nᵀ) is the NJF Jacobian
    Σ_k x'_k g_kᵀ, and ``PoissonSolver.solve_numpy(F)`` gives back the deformed cage (up to the gauge).

    Args:
        rest_vertices: Rest cage vertices, shape (V, 3).
        faces: Triangles, shape (F, 3) int.
        deformed_vertices: Deformed cage vertices, same topology, shape (V, 3).

    Returns:
        Deformation gradients, shape (F, 3, 3) float64 (row a, column d = ∂x'_a/∂x_d).
    """
    rest, faces = _cage_arrays(rest_vertices, faces)
    deformed = np.asarray(deformed_vertices, dtype=np.float64)
    if deformed.shape != rest.shape:
        raise CageError(f"deformed vertices must have shape {rest.shape}, got {deformed.shape}")

    def frames(points: np.ndarray, fallback: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        p0, p1, p2 = (points[faces[:, k]] for k in range(3))
        normal = np.cross(p1 - p0, p2 - p0)
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        unit = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
        if fallback is not None:
            unit = np.where(length > 0, unit, fallback)
        return np.stack([p1 - p0, p2 - p0, unit], axis=2), unit

    rest_frames, rest_normals = frames(rest, None)
    deformed_frames, _ = frames(deformed, rest_normals)
    return deformed_frames @ np.linalg.inv(rest_frames)


def polar_decompose(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar decomposition M = R S with R a proper rotation and S symmetric (SPD when det M > 0).

    Args:
        matrices: Shape (..., 3, 3).

    Returns:
        (rotations, stretches), each shape (..., 3, 3) float64.
    """
    m = np.asarray(matrices, dtype=np.float64)
    u, sigma, vt = np.linalg.svd(m)
    sign = np.sign(np.linalg.det(u @ vt))
    sign = np.where(sign == 0, 1.0, sign)
    u[..., :, 2] *= sign[..., None]
    sigma[..., 2] *= sign
    rotations = u @ vt
    stretches = np.swapaxes(vt, -1, -2) @ (sigma[..., :, None] * vt)
    return rotations, 0.5 * (stretches + np.swapaxes(stretches, -1, -2))


def slerp_rotations(rotations_a: np.ndarray, rotations_b: np.ndarray, t: float) -> np.ndarray:
    """Spherical linear interpolation of rotation matrices along the shorter arc, per item.

    Args:
        rotations_a: Rotations at t = 0, shape (..., 3, 3).
        rotations_b: Rotations at t = 1, same shape.
        t: Interpolation parameter (0 → a, 1 → b; values outside extrapolate).

    Returns:
        Rotations, shape (..., 3, 3) float64.
    """
    qa = matrix_to_quat_wxyz(rotations_a)
    qb = matrix_to_quat_wxyz(rotations_b)
    dot = np.sum(qa * qb, axis=-1, keepdims=True)
    qb = np.where(dot < 0.0, -qb, qb)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    angle = np.arccos(dot)
    sin = np.sin(angle)
    small = sin < 1e-8
    safe = np.where(small, 1.0, sin)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * angle) / safe)
    wb = np.where(small, t, np.sin(t * angle) / safe)
    return quat_wxyz_to_matrix(wa * qa + wb * qb)


def interpolate_cages(solver: PoissonSolver, key_a: np.ndarray, key_b: np.ndarray, t: float) -> np.ndarray:
    """In-between cage of two keys by interpolating per-face Jacobians, then a Poisson solve (host float64).

    Each key's deformation gradients are split R S (``polar_decompose``); rotations are slerped, stretches
    and component vertex means interpolated linearly. t = 0 and t = 1 reproduce the keys.

    Args:
        solver: The Poisson solver of the rest cage.
        key_a: Cage vertices at t = 0, shape (V, 3).
        key_b: Cage vertices at t = 1, shape (V, 3).
        t: Interpolation parameter in [0, 1].

    Returns:
        Cage vertices, shape (V, 3) float64.
    """
    keys = [np.asarray(key, dtype=np.float64) for key in (key_a, key_b)]
    splits = [polar_decompose(face_jacobians(solver.rest_vertices, solver.faces, key)) for key in keys]
    rotations = slerp_rotations(splits[0][0], splits[1][0], t)
    stretches = (1.0 - t) * splits[0][1] + t * splits[1][1]
    labels, count = solver.component_labels, solver.component_count
    means = [_component_means(key, labels, count) for key in keys]
    vertices = solver.solve_numpy(rotations @ stretches)
    return vertices - solver._rest_means + (1.0 - t) * means[0] + t * means[1]


def count_flipped_faces(rest_vertices: np.ndarray, faces: np.ndarray, deformed_vertices: np.ndarray) -> int:
    """Number of faces flipped or collapsed by a deformation: deformed normal · rest normal ≤ 0.

    Args:
        rest_vertices: Rest cage vertices, shape (V, 3).
        faces: Triangles, shape (F, 3) int.
        deformed_vertices: Deformed cage vertices, shape (V, 3).
    """
    rest, faces = _cage_arrays(rest_vertices, faces)
    deformed = np.asarray(deformed_vertices, dtype=np.float64)
    if deformed.shape != rest.shape:
        raise CageError(f"deformed vertices must have shape {rest.shape}, got {deformed.shape}")
    dots = np.sum(_face_normals(rest, faces) * _face_normals(deformed, faces), axis=1)
    return int(np.count_nonzero(~(dots > 0.0)))


@dataclasses.dataclass(frozen=True)
class CageQuality:
    """Quality of a deformed cage relative to its rest pose.

    Attributes:
        flipped_faces: Faces whose normal turned by ≥ 90° or collapsed (``count_flipped_faces``).
        min_area_ratio: Smallest deformed / rest face area.
        max_area_ratio: Largest deformed / rest face area.
        max_anisotropy: Largest ratio of the two in-plane singular values of a face's deformation.
        volume_ratio: Signed enclosed volume deformed / rest (negative: turned inside out; meaningful
            for closed cages).
    """

    flipped_faces: int
    min_area_ratio: float
    max_area_ratio: float
    max_anisotropy: float
    volume_ratio: float


def cage_quality(rest_vertices: np.ndarray, faces: np.ndarray, deformed_vertices: np.ndarray) -> CageQuality:
    """Quality measures of a deformed cage for reports (host, float64); see ``CageQuality``."""
    rest, faces = _cage_arrays(rest_vertices, faces)
    deformed = np.asarray(deformed_vertices, dtype=np.float64)
    area_ratio = _double_areas(deformed, faces) / _double_areas(rest, faces)
    normals = _unit_normals(rest, faces)
    tangential = face_jacobians(rest, faces, deformed) @ (np.eye(3)[None] - normals[:, :, None] * normals[:, None, :])
    singular = np.linalg.svd(tangential, compute_uv=False)[:, :2]
    anisotropy = singular[:, 0] / np.maximum(singular[:, 1], 1e-300)

    def volume(points: np.ndarray) -> float:
        p0, p1, p2 = (points[faces[:, k]] for k in range(3))
        return float(np.sum(p0 * np.cross(p1, p2)) / 6.0)

    rest_volume = volume(rest)
    return CageQuality(
        flipped_faces=count_flipped_faces(rest, faces, deformed),
        min_area_ratio=float(area_ratio.min()),
        max_area_ratio=float(area_ratio.max()),
        max_anisotropy=float(anisotropy.max()),
        volume_ratio=volume(deformed) / rest_volume if rest_volume != 0.0 else float("nan"),
    )
