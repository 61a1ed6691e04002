"""Key-cage interpolation for animation: in-between cages from per-face rotations and stretches (host, float64).

Two key cages of one rest topology are blended per face, not per vertex: each face's deformation gradient
is split into a rotation and a stretch (:func:`warpcage.cage_control.polar_decompose`), rotations are slerped
along the shorter arc and stretches blended linearly, and the NJF Poisson solve
(:class:`warpcage.poisson.PoissonSolver`) puts the faces back together. Large rotations therefore stay rigid
instead of shrinking through the middle as a linear blend of positions would.
"""

from __future__ import annotations

import numpy as np

from .cage_control import face_jacobians, polar_decompose
from .poisson import PoissonSolver
from .rotation import matrix_to_quat_wxyz, quat_wxyz_to_matrix

__all__ = ["interpolate_cages", "slerp_rotations"]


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
    means = [solver.component_means(key) for key in keys]
    vertices = solver.solve_numpy(rotations @ stretches)
    return vertices - solver.component_means(vertices) + (1.0 - t) * means[0] + t * means[1]
