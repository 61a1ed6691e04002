"""Spherical harmonics on the host (numpy, float64): the 3DGS real basis and the rotation of coefficients.

The basis and band order are those of the 3DGS reference code (band 1 is (−y, +z, −x)·C1). A colour function
f(d) = Σ_k c_k Y_k(d) rotated by an orthogonal Q is f'(d) = f(Qᵀ d); each band l is an invariant subspace of
O(3), so its coefficients are matched at fixed sample directions d_s: c'_l = Q_l e_l with e_s the old band's
value at Qᵀ d_s and Q_l = pinv(B_l) the band's solve table (exact up to round-off). One table serves the host
(:func:`rotate_sh_numpy`, float64) and the device (``warpcage.deformation.rotate_sh``, float32).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["SH_SAMPLE_DIRECTIONS", "rotate_sh_numpy", "sh_band_solve_table", "sh_basis"]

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


#: Fixed unit directions at which band l ≤ 3 of a rotated SH function is matched (condition number of every
#: band's basis matrix ≤ 2.2; found by a seeded random search).
SH_SAMPLE_DIRECTIONS = np.array(
    [
        [0.933885, 0.113732, -0.339005],
        [0.655863, 0.723747, 0.214556],
        [0.821234, 0.083632, 0.564429],
        [0.336986, -0.565092, 0.753068],
        [-0.500193, 0.431301, 0.750857],
        [-0.294741, -0.135358, 0.945942],
        [0.177511, -0.957179, -0.228686],
    ]
)
SH_SAMPLE_DIRECTIONS = SH_SAMPLE_DIRECTIONS / np.linalg.norm(SH_SAMPLE_DIRECTIONS, axis=1, keepdims=True)
_BANDS = ((0, 3), (3, 8), (8, 15))  # columns of bands 1, 2, 3 among the 15 coefficients after DC


@functools.cache
def _band_solve_table64() -> np.ndarray:
    basis = sh_basis(SH_SAMPLE_DIRECTIONS, 3)[:, 1:]  # bands 1–3, (S, 15)
    table = np.zeros((15, len(SH_SAMPLE_DIRECTIONS)))
    for lo, hi in _BANDS:
        table[lo:hi] = np.linalg.pinv(basis[:, lo:hi])
    table.setflags(write=False)
    return table


def sh_band_solve_table() -> np.ndarray:
    """The (15, S) table of per-band pseudo-inverses Q_l = pinv(B_l) for :data:`SH_SAMPLE_DIRECTIONS`, float32.

    Row k - 1 belongs to SH coefficient k (bands 1, 2, 3 = rows 0–2, 3–7, 8–14); c'_k = Σ_s Q[k-1, s] e_s where
    e_s is the band's old function value at Qᵀ d_s (see ``warpcage.kernels.sh_rotation``).
    """
    return _band_solve_table64().astype(np.float32)


def rotate_sh_numpy(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """SH coefficients of the colour function rotated by an orthogonal matrix: f'(d) = f(Qᵀ d), float64 math.

    Args:
        sh: Raw SH coefficients, shape [N, K, 3] (K = (d + 1)², RGB last), 3DGS band order.
        rotation: Orthogonal 3×3 matrix Q acting on column vectors; det −1 (reflections) is allowed.

    Returns:
        Rotated coefficients, shape [N, K, 3], float32. The DC band is unchanged.
    """
    sh = np.asarray(sh)
    q = np.asarray(rotation, dtype=np.float64)
    degree = round(np.sqrt(sh.shape[1])) - 1
    out = sh.astype(np.float64, copy=True)
    if degree == 0 or len(sh) == 0:
        return out.astype(np.float32)
    rotated_basis = sh_basis(SH_SAMPLE_DIRECTIONS @ q, 3)[:, 1:]  # row s: Y(Qᵀ d_s), bands 1–3
    table = _band_solve_table64()
    for lo, hi in _BANDS[:degree]:
        band_matrix = table[lo:hi] @ rotated_basis[:, lo:hi]  # c' = Q_l (B_l(Qᵀ d) c)
        out[:, 1 + lo : 1 + hi] = np.einsum("ij,njc->nic", band_matrix, out[:, 1 + lo : 1 + hi])
    return out.astype(np.float32)
