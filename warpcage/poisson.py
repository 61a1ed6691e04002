"""The cage's NJF Poisson system: per-face target Jacobians → cage vertices, on the device and differentiable.

The paper (§3.2.2) positions the cage vertices V' from per-face 3×3 targets T_i by the least-squares
problem of Neural Jacobian Fields (Aigerman et al. 2022)::

    V' = argmin_X Σ_i w_i ‖X ∇_iᵀ − T_i‖²_F   ⇔   L X = Gᵀ M vec(T),   L = Gᵀ M G

with G = ``igl.grad`` (3F × V, rows blocked all-x, all-y, all-z faces), M = diag(w) repeated ×3 and
w_i = twice the rest area of face i (L = −2 · cotmatrix). :class:`warpcage.cage_control.CageControl` makes
the targets; its device kernels are in :mod:`warpcage.kernels.njf`.

Gauge. L is singular: its null space is the constants on each connected component (translation).
The solve returns the least-squares solution whose per-component *vertex mean* equals the rest cage's,
i.e. the rest centroid (unweighted mean of the vertices) of every component is pinned.

Pins. Vertices given as ``pinned`` stay at their rest positions exactly — a hard constraint, not a penalty:
the free vertices solve L_ff x_f = rhs_f − L_fp x_p, and a component with a pinned vertex needs no gauge.
The device inverse then holds L_ff⁻¹ on the free rows and columns and zeros on the pinned ones (still
symmetric, so the adjoint is the same product). On the device,
x = x_rest + L⁺ (rhs(T) − rhs(J)), where L⁺ = P K P is the pseudo-inverse (K the inverse of L with one
vertex per component pinned, P the per-component centring projector), factored once on the host in
float64 and stored dense in float32. Identity parameters give rhs(T) − rhs(J) = 0 exactly, so they
reproduce the rest vertices bit for bit. L⁺ is symmetric, so the adjoint of the solve is the same
product; it is written by hand and recorded with ``wp.Tape.record_func``.

Letters: V cage vertices, F cage faces.
"""

from __future__ import annotations

import igl
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
import warp as wp

from warpcage.kernels import njf

from .cage import cage_arrays
from .errors import CageError, WarpcageError
from .geometry import double_areas, unit_face_normals
from .tape import active_tape
from .types import CageLike, Devicelike

__all__ = ["PoissonSolver", "pinned_indices"]

#: Rows per chunk of the dense product on CUDA (more chunks → more threads; summed in a fixed order).
_CUDA_CHUNK_LENGTH = 64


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


def pinned_indices(pinned, vertex_count: int) -> np.ndarray:
    """Validated pinned vertex indices (from indices or a (V,) bool mask), increasing and unique, int64."""
    if pinned is None:
        return np.zeros(0, dtype=np.int64)
    index = np.asarray(pinned)
    if index.dtype == bool:
        if index.shape != (vertex_count,):
            raise CageError(f"a pin mask must have shape ({vertex_count},), got {index.shape}")
        index = np.flatnonzero(index)
    if index.ndim != 1 or (len(index) and index.dtype.kind not in "iu"):
        raise CageError(f"pinned must be vertex indices or a (V,) bool mask, got {index.dtype} {index.shape}")
    index = np.unique(index.astype(np.int64))
    if len(index) and (index[0] < 0 or index[-1] >= vertex_count):
        raise CageError(f"pinned vertex indices must lie in [0, {vertex_count}), got {index[0]}..{index[-1]}")
    return index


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


class PoissonSolver:
    """The cage's NJF Poisson system, factored once: per-face targets → cage vertices.

    Construction (host, float64): G = ``igl.grad``, w = twice the face areas, L = Gᵀ M G; a sparse LU of L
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
        pinned: Indices of vertices held at their rest positions by every solve (see Pins in the module
            docstring); None or empty for none.

    Attributes:
        rest_vertices: Rest vertices (V, 3) float64; ``faces``: (F, 3) int32.
        double_areas: Face weights w_i = twice the rest areas, (F,) float64.
        laplacian: L = Gᵀ M G (= −2 · cotmatrix), sparse (V, V) float64.
        face_gradients_numpy: Hat-function gradients g[i, k] of corner k on face i, (F, 3, 3) float64.
        rest_jacobians_numpy: J_i = I − n_i n_iᵀ, (F, 3, 3) float64.
        component_count, component_labels: Connected components of the cage (an unreferenced vertex is
            one of its own and stays at rest).
        pinned: The pinned vertex indices, increasing, int64 (empty for none).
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
        pinned: np.ndarray | None = None,
    ):
        if device is None:
            device = vertices.device if isinstance(vertices, wp.array) else None
        self.rest_vertices, self.faces = cage_arrays(vertices, faces, require="triangles")
        self.pinned = pinned_indices(pinned, len(self.rest_vertices))
        self.device = wp.get_device(device)
        self.max_dense_vertices = int(max_dense_vertices)
        vertex_count, face_count = len(self.rest_vertices), len(self.faces)

        faces64 = self.faces.astype(np.int64)
        gradient_operator = igl.grad(self.rest_vertices, faces64)
        self.double_areas = double_areas(self.rest_vertices, self.faces)
        #: Gᵀ M, shape (V, 3F) sparse: rhs = Gᵀ M vec(T) with vec(T)[d·F + i, a] = T_i[a, d].
        self._grad_t_mass = (gradient_operator.T @ scipy.sparse.diags(np.tile(self.double_areas, 3))).tocsr()
        self.laplacian = (self._grad_t_mass @ gradient_operator).tocsc()
        self.face_gradients_numpy = _face_gradients(gradient_operator, self.faces)
        normals = unit_face_normals(self.rest_vertices, self.faces)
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
        self._pinned_component = np.zeros(self.component_count, dtype=bool)
        self._pinned_component[self.component_labels[self.pinned]] = True
        gauge = first[~self._pinned_component[self.component_labels[first]]]  # one per unpinned component
        self._free = np.setdiff1d(np.arange(vertex_count), np.union1d(gauge, self.pinned))
        self._rest_means = self.component_means(self.rest_vertices)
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

    def component_means(self, points: np.ndarray) -> np.ndarray:
        """The mean of ``points`` (V, 3) over each vertex's connected component, per vertex, shape (V, 3) float64.

        The gauge of the solves: their results have ``component_means`` equal to the rest cage's.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (self.vertex_count, 3):
            raise WarpcageError(f"points must have shape ({self.vertex_count}, 3), got {points.shape}")
        labels, count = self.component_labels, self.component_count
        sums = np.zeros((count, 3))
        np.add.at(sums, labels, points)
        return (sums / np.bincount(labels, minlength=count)[:, None])[labels]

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
            if self._pinned_component[component]:  # L_ff⁻¹ on the free vertices, zeros on the pinned ones
                free = members[~np.isin(members, self.pinned)]
                if len(free):
                    inner = self.laplacian[free][:, free].toarray()
                    try:
                        factor = scipy.linalg.cho_factor(inner, lower=True, check_finite=False)
                    except np.linalg.LinAlgError as error:
                        raise CageError(f"the pinned cage Laplacian is not positive definite ({error})") from error
                    solved = scipy.linalg.cho_solve(factor, np.eye(len(free)), check_finite=False)
                    inverse[np.ix_(free, free)] = 0.5 * (solved + solved.T)
                continue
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
        vertices[self.pinned] = self.rest_vertices[self.pinned]
        if len(self.pinned):
            rhs = rhs - self.laplacian[:, self.pinned] @ self.rest_vertices[self.pinned]
        if len(self._free):
            vertices[self._free] = self._host_factor.solve(np.ascontiguousarray(rhs[self._free]))
        gauged = ~self._pinned_component[self.component_labels]  # components without pins: the mean gauge
        vertices[gauged] += (self._rest_means - self.component_means(vertices))[gauged]
        return vertices
