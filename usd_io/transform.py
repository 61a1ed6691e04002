"""Affine transforms of Gaussian splats on the host (numpy, float64 internally), as USD xforms need them.

A splat read from a prim under transformed ancestors is mapped to world space by the prim's local-to-world
matrix x' = A x + t:

* a similarity A = s·R (s > 0, R a proper rotation) moves centres, rotates orientations (q' = q_R ⊗ q) and
  adds log s to the log scales, exactly;
* any other invertible A (non-uniform scale, shear, reflection) maps each Gaussian's factor A·R·S and takes
  rotation and scales from its singular value decomposition (:func:`warpcage.splats.factor_linear_maps`:
  float64, exact for flat splats, Σ' = A Σ Aᵀ never formed).

View-dependent colour transforms with the rotation part of A: f'(d) = f(Qᵀ d), Q the orthogonal polar factor
of A (Q = R for a similarity). Each SH band l is an invariant subspace of O(3), so the coefficients of band l
map by one (2l+1)×(2l+1) matrix (:func:`warpcage.sh.rotate_sh_numpy`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from warpcage.errors import SplatDataError
from warpcage.rotation import matrix_to_quat_wxyz, normalize_quats_wxyz
from warpcage.sh import rotate_sh_numpy
from warpcage.splats import GaussianSplats, factor_linear_maps

__all__ = ["transform_splats"]


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions, broadcasting over leading axes."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def transform_splats(splats: GaussianSplats, matrix: np.ndarray, *, rotate_colours: bool = True) -> GaussianSplats:
    """Map splats by the affine transform x' = A x + t given as a 4×4 matrix acting on column vectors.

    Args:
        splats: Splats in the source frame.
        matrix: 4×4 float matrix [[A, t], [0, 1]]; A must be invertible.
        rotate_colours: Rotate SH bands 1..3 by the orthogonal polar factor of A (see module docstring).

    Returns:
        New splats in the target frame (the input is not modified). The identity returns an equal copy.

    Raises:
        SplatDataError: a non-finite, non-affine or singular matrix.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise SplatDataError("transform must be a finite affine 4x4 matrix with last row [0, 0, 0, 1]")
    a, t = m[:3, :3], m[:3, 3]
    det = np.linalg.det(a)
    if not abs(det) > 1e-300 or np.linalg.cond(a) > 1e12:
        raise SplatDataError(f"transform's 3x3 part is singular (det {det:.3g})")
    if np.array_equal(a, np.eye(3)) and not t.any():
        return dataclasses.replace(splats, extra=dict(splats.extra))
    means = splats.means.astype(np.float64) @ a.T + t
    u, _, vt = np.linalg.svd(a)
    polar_rotation = u @ vt
    sh = rotate_sh_numpy(splats.sh, polar_rotation) if rotate_colours else splats.sh
    scale = np.cbrt(det)
    if det > 0 and np.allclose(a.T @ a, scale * scale * np.eye(3), rtol=0.0, atol=1e-9 * scale * scale):
        q_rot = matrix_to_quat_wxyz(a / scale)
        quats = normalize_quats_wxyz(_quat_multiply(q_rot, normalize_quats_wxyz(splats.quats)))
        log_scales = splats.log_scales.astype(np.float64) + np.log(scale)
        return GaussianSplats(means, quats, log_scales, splats.opacity_logits, sh, dict(splats.extra))
    quats, log_scales, _ = factor_linear_maps(splats.quats, splats.log_scales, np.broadcast_to(a, (len(splats), 3, 3)))
    return GaussianSplats(means, quats, log_scales, splats.opacity_logits, sh, dict(splats.extra))
