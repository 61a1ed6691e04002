"""Cage control (paper §3.2.2): differentiable parameters → deformed cage vertices, and host measures of a
deformed cage.

:class:`CageControl` has three parametrisations (``control=``) of the per-face targets that the NJF Poisson
solve (:class:`warpcage.poisson.PoissonSolver`) turns into cage vertices:

* ``dnjf`` (the paper's decomposed NJF, default): T_i = R_i S_i J_i with R_i from a 6D vector
  (Zhou et al. 2019), S_i symmetric from 6 numbers, J_i = I − n_i n_iᵀ the rest per-face Jacobian.
* ``njf``: free per-face 3×3 matrices M_i = T_i, starting at J_i.
* ``vertices``: the cage vertices themselves (offsets from the rest cage), no solve.

Host helpers (float64): :func:`face_jacobians` (per-face deformation gradients of a deformed cage),
:func:`polar_decompose`, :func:`count_flipped_faces` and :func:`cage_quality`.

Letters: V cage vertices, F cage faces.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import numpy as np
import warp as wp

from warpcage.kernels import njf

from .cage import cage_arrays
from .errors import CageError, WarpcageError
from .geometry import double_areas, edge_adjacent_faces, face_normals, signed_volumes, unit_face_normals
from .poisson import PoissonSolver, _check_device_array
from .types import CageLike, Devicelike

__all__ = [
    "CageControl",
    "CageQuality",
    "ControlMode",
    "cage_quality",
    "count_flipped_faces",
    "face_jacobians",
    "polar_decompose",
]

#: How :class:`CageControl` parametrises the cage (module docstring).
ControlMode = Literal["dnjf", "njf", "vertices"]
_CONTROLS = get_args(ControlMode)


def _face_pair_weights(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge (E, 2) int32 and their weights ℓ_e / d_e (edge length over centroid
    distance, the finite-volume discretisation of ∫|∇·|² dA), float64."""
    pairs, edges = edge_adjacent_faces(faces)
    if len(pairs) == 0:
        return pairs, np.zeros(0)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    centroids = vertices[faces].mean(axis=1)
    distances = np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1)
    return pairs, lengths / np.maximum(distances, 1e-12 * lengths.max())


def _rest_and_deformed(rest_vertices, faces, deformed_vertices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The checked rest cage (V, 3) float64, (F, 3) int32 and deformed vertices (V, 3) float64."""
    rest, faces = cage_arrays(rest_vertices, faces, require="triangles")
    deformed = np.asarray(deformed_vertices, dtype=np.float64)
    if deformed.shape != rest.shape:
        raise CageError(f"deformed vertices must have shape {rest.shape}, got {deformed.shape}")
    return rest, faces, deformed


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
        control: Parametrisation, ``"dnjf"`` (default), ``"njf"`` or ``"vertices"``.
        device: Warp device; ``None`` = the inputs' device (Warp's default for host arrays).
        solver: A ``PoissonSolver`` of the same rest cage to share (its factorisation is the costly part).

    Raises:
        CageError: bad cage arrays (:func:`warpcage.cage.cage_arrays`, ``require="triangles"``);
        WarpcageError: unknown ``control`` or a solver of another cage.

    Attributes:
        control: The parametrisation.
        parameters: The optimised arrays (above); ``solver``: the :class:`~warpcage.poisson.PoissonSolver`.
        rest_vertices, faces: The rest cage, (V, 3) float64 and (F, 3) int32.
    """

    def __init__(
        self,
        vertices: np.ndarray | CageLike,
        faces: np.ndarray | None = None,
        *,
        control: ControlMode = "dnjf",
        device: Devicelike = None,
        solver: PoissonSolver | None = None,
    ):
        if control not in _CONTROLS:
            raise WarpcageError(f"control must be one of {_CONTROLS}, got {control!r}")
        self.control: ControlMode = control
        if solver is None:
            solver = PoissonSolver(vertices, faces, device=device, device_inverse=control != "vertices")
        else:
            rest, tris = cage_arrays(vertices, faces, require="triangles")
            if rest.shape != solver.rest_vertices.shape or not (
                np.array_equal(rest, solver.rest_vertices) and np.array_equal(tris, solver.faces)
            ):
                raise WarpcageError("the given PoissonSolver was built for another cage")
            if device is not None and wp.get_device(device) != solver.device:
                raise WarpcageError(f"the given PoissonSolver lives on {solver.device}, not {device}")
        self.solver = solver
        self.device = solver.device
        free = np.ones(solver.vertex_count, dtype=np.float32)
        free[solver.pinned] = 0.0  # the solver's pins hold in every parametrisation
        self._free = wp.array(free, dtype=float, device=self.device)
        self.rest_vertices = solver.rest_vertices
        self.faces = solver.faces

        areas = 0.5 * solver.double_areas
        self._area_fractions = wp.array(areas / areas.sum(), dtype=float, device=self.device)
        pairs, pair_weights = _face_pair_weights(self.rest_vertices, self.faces)
        self._face_pairs = wp.array(pairs, dtype=wp.vec2i, device=self.device)
        self._pair_weights = wp.array(pair_weights, dtype=float, device=self.device)

        face_count, vertex_count = solver.face_count, solver.vertex_count
        make = lambda count: wp.zeros(count, dtype=wp.vec3, device=self.device, requires_grad=True)  # noqa: E731
        if control == "dnjf":
            self.rotations, self.stretches = make(2 * face_count), make(2 * face_count)
            self.parameters: list[wp.array] = [self.rotations, self.stretches]
        elif control == "njf":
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
        if self.control == "dnjf":
            self.rotations.assign(_identity_rotations_6d(face_count))
            self.stretches.assign(_identity_stretches(face_count))
        elif self.control == "njf":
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
        if self.control == "vertices":
            self.offsets.assign((deformed - self.rest_vertices).astype(np.float32))
            return
        gradients = face_jacobians(self.rest_vertices, self.faces, deformed)
        if self.control == "njf":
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
        if self.control == "vertices":
            raise WarpcageError("control 'vertices' has no face targets")
        targets = wp.empty(self.solver.face_count, dtype=wp.mat33, device=self.device, requires_grad=True)
        if self.control == "dnjf":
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
        if self.control == "vertices":
            vertices = wp.empty(self.solver.vertex_count, dtype=wp.vec3, device=self.device, requires_grad=True)
            wp.launch(
                njf.offset_vertices_kernel,
                dim=self.solver.vertex_count,
                inputs=[self.solver.rest_vertices_device, self.offsets, self._free],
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

    def _require_control(self, term: str, control: str) -> None:
        if self.control != control:
            raise WarpcageError(f"{term} needs control {control!r}, this one is {self.control!r}")

    def add_rotation_smoothness(self, loss: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_e (ℓ_e / d_e) ‖R_i − R_j‖²_F over faces i, j sharing edge e (``dnjf``).

        ℓ_e is the rest edge length, d_e the rest distance of the two face centroids: a discrete Dirichlet
        energy ∫ |∇R|² dA of the rotation field, independent of cage scale. Zero at the rest cage.
        """
        self._require_control("rotation smoothness", "dnjf")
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

        Needs control ``dnjf``. Zero at the rest cage; keeps S near identity (it does not force S to be SPD).
        """
        self._require_control("the stretch penalty", "dnjf")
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

        Needs control ``njf``. Zero at the rest cage.
        """
        self._require_control("the Jacobian penalty", "njf")
        self._check_loss(loss)
        wp.launch(
            njf.jacobian_deviation_loss_kernel,
            dim=self.solver.face_count,
            inputs=[self.jacobian_rows, self.solver.rest_jacobians, self._area_fractions, float(weight)],
            outputs=[loss],
            device=self.device,
        )

    def add_laplacian_smoothness(self, loss: wp.array, vertices: wp.array, weight: float = 1.0) -> None:
        """loss[0] += weight · Σ_i (A_i / ΣA) ‖∇_i (x − x_rest)‖²_F (any control).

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
# Host measures of a deformed cage (float64)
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
    rest, faces, deformed = _rest_and_deformed(rest_vertices, faces, deformed_vertices)
    rest_normals = unit_face_normals(rest, faces)
    deformed_normals = unit_face_normals(deformed, faces)
    collapsed = ~np.any(deformed_normals != 0.0, axis=1, keepdims=True)  # keeps the rest normal
    deformed_normals = np.where(collapsed, rest_normals, deformed_normals)

    def frames(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        p0, p1, p2 = (points[faces[:, k]] for k in range(3))
        return np.stack([p1 - p0, p2 - p0, normals], axis=2)

    return frames(deformed, deformed_normals) @ np.linalg.inv(frames(rest, rest_normals))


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


def count_flipped_faces(rest_vertices: np.ndarray, faces: np.ndarray, deformed_vertices: np.ndarray) -> int:
    """Number of faces flipped or collapsed by a deformation: deformed normal · rest normal ≤ 0.

    Args:
        rest_vertices: Rest cage vertices, shape (V, 3).
        faces: Triangles, shape (F, 3) int.
        deformed_vertices: Deformed cage vertices, shape (V, 3).
    """
    rest, faces, deformed = _rest_and_deformed(rest_vertices, faces, deformed_vertices)
    dots = np.sum(face_normals(rest, faces) * face_normals(deformed, faces), axis=1)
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
    rest, faces, deformed = _rest_and_deformed(rest_vertices, faces, deformed_vertices)
    area_ratio = double_areas(deformed, faces) / double_areas(rest, faces)
    normals = unit_face_normals(rest, faces)
    tangential = face_jacobians(rest, faces, deformed) @ (np.eye(3)[None] - normals[:, :, None] * normals[:, None, :])
    singular = np.linalg.svd(tangential, compute_uv=False)[:, :2]
    anisotropy = singular[:, 0] / np.maximum(singular[:, 1], 1e-300)
    rest_volume = float(signed_volumes(rest, faces).sum())
    deformed_volume = float(signed_volumes(deformed, faces).sum())
    return CageQuality(
        flipped_faces=count_flipped_faces(rest, faces, deformed),
        min_area_ratio=float(area_ratio.min()),
        max_area_ratio=float(area_ratio.max()),
        max_anisotropy=float(anisotropy.max()),
        volume_ratio=deformed_volume / rest_volume if rest_volume != 0.0 else float("nan"),
    )
