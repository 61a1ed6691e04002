"""Spherical harmonics on the host (numpy, float64): the 3DGS real basis and the rotation of coefficients.

The basis and band order are those of the 3DGS reference code (band 1 is (−y, +z, −x)·C1). A colour function
f(d) = Σ_k c_k Y_k(d) rotated by an orthogonal Q is f'(d) = f(Qᵀ d); each band l is an invariant subspace of
O(3), so its coefficients map by one (2l+1)×(2l+1) matrix, found by least squares over fixed sample
directions (exact up to round-off). The device counterpart is ``warpcage.deform.rotate_sh``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sh_basis", "rotate_sh_numpy"]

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


def rotate_sh_numpy(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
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
