"""Affine transforms of Gaussian splats on the host (numpy, float64 internally), as USD xforms need them.

A splat read from a prim under transformed ancestors is mapped to world space by the prim's local-to-world
matrix x' = A x + t:

* a similarity A = s·R (s > 0, R a proper rotation) moves centres, rotates orientations (q' = q_R ⊗ q) and
  adds log s to the log scales, exactly;
* any other invertible A (non-uniform scale, shear, reflection) maps covariances Σ' = A Σ Aᵀ and re-extracts
  rotation and scales with ``GaussianSplats.from_covariances``.

View-dependent colour transforms with the rotation part of A: f'(d) = f(Qᵀ d), Q the orthogonal polar factor
of A (Q = R for a similarity). Each SH band l is an invariant subspace of O(3), so the coefficients of band l
map by one (2l+1)×(2l+1) matrix, found here by least squares over fixed sample directions (exact up to
round-off, ~1e-14). The real SH basis and band order are those of the 3DGS reference code.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from warpcage.errors import SplatDataError
from warpcage.rotation import matrix_to_quat_wxyz, normalize_quats_wxyz
from warpcage.splats import GaussianSplats

__all__ = ["rotate_sh", "sh_basis", "transform_splats"]

# Real SH basis constants of the 3DGS reference implementation (utils/sh_utils.py of graphdeco-inria).
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(directions: np.ndarray, degree: int) -> np.ndarray:
    """The 3DGS real SH basis Y_k(d) for unit directions, shape [M, 3] -> [M, (degree + 1)²], float64.

    Band 1 is ordered (−y, +z, −x) times C1, as in the reference code; bands 2 and 3 follow its polynomials.
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    cols = [np.full_like(x, _C0)]
    if degree >= 1:
        cols += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        cols += [
            _C2[0] * x * y,
            _C2[1] * y * z,
            _C2[2] * (2.0 * zz - xx - yy),
            _C2[3] * x * z,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        cols += [
            _C3[0] * y * (3.0 * xx - yy),
            _C3[1] * x * y * z,
            _C3[2] * y * (4.0 * zz - xx - yy),
            _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            _C3[4] * x * (4.0 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3.0 * yy),
        ]
    return np.stack(cols, axis=1)


def _sample_directions(count: int = 64) -> np.ndarray:
    """Deterministic, well-spread unit directions (Fibonacci sphere), shape [count, 3]."""
    i = np.arange(count, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def rotate_sh(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """SH coefficients of the colour function rotated by an orthogonal matrix: f'(d) = f(Qᵀ d).

    Args:
        sh: Raw SH coefficients, shape [N, K, 3] (K = (d + 1)², RGB last), 3DGS band order.
        rotation: Orthogonal 3×3 matrix Q acting on column vectors; det −1 (reflections) is allowed.

    Returns:
        Rotated coefficients, shape [N, K, 3], float32. The DC band is unchanged.
    """
    sh = np.asarray(sh)
    q = np.asarray(rotation, dtype=np.float64)
    k = sh.shape[1]
    degree = round(np.sqrt(k)) - 1
    out = sh.astype(np.float64, copy=True)
    if degree == 0 or len(sh) == 0:
        return out.astype(np.float32)
    dirs = _sample_directions()
    basis = sh_basis(dirs, degree)
    basis_rotated = sh_basis(dirs @ q, degree)  # row m is Y(Qᵀ d_m)
    for band in range(1, degree + 1):
        cols = slice(band * band, (band + 1) * (band + 1))
        # Σ_k c'_k Y_k(d) = Σ_k c_k Y_k(Qᵀ d) for all d: c' = M c with M = pinv(B) B_rot.
        band_matrix = np.linalg.lstsq(basis[:, cols], basis_rotated[:, cols], rcond=None)[0]
        out[:, cols] = np.einsum("ij,njc->nic", band_matrix, out[:, cols])
    return out.astype(np.float32)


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
    sh = rotate_sh(splats.sh, polar_rotation) if rotate_colours else splats.sh
    scale = np.cbrt(det)
    if det > 0 and np.allclose(a.T @ a, scale * scale * np.eye(3), rtol=0.0, atol=1e-9 * scale * scale):
        q_rot = matrix_to_quat_wxyz(a / scale)
        quats = normalize_quats_wxyz(_quat_multiply(q_rot, normalize_quats_wxyz(splats.quats)))
        log_scales = splats.log_scales.astype(np.float64) + np.log(scale)
        return GaussianSplats(means, quats, log_scales, splats.opacity_logits, sh, dict(splats.extra))
    cov = np.einsum("ij,njk,lk->nil", a, splats.covariances(), a)
    return GaussianSplats.from_covariances(means, cov, splats.opacity_logits, sh, dict(splats.extra))
