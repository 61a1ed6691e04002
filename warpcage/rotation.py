"""Host-side (numpy) rotation conversions, float64 internally.

Quaternions are (w, x, y, z), real first, everywhere in warpcage's arrays and files. Rotation matrices act
on column vectors (``x' = R @ x``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["quat_wxyz_to_matrix", "matrix_to_quat_wxyz", "normalize_quats_wxyz"]


def normalize_quats_wxyz(quats: np.ndarray) -> np.ndarray:
    """Return unit quaternions with a non-negative real part; shape [..., 4] (w, x, y, z).

    Raises:
        ValueError: if a quaternion has zero (or non-finite) norm.
    """
    q = np.asarray(quats, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~np.isfinite(norm[..., 0]) | (norm[..., 0] <= 0.0)
    if np.any(bad):
        raise ValueError(f"{int(bad.sum())} quaternion(s) have zero or non-finite norm")
    q = q / norm
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_wxyz_to_matrix(quats: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] (w, x, y, z); normalises first."""
    q = normalize_quats_wxyz(quats)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat_wxyz(matrices: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] (w, x, y, z), w >= 0, from rotation matrices [..., 3, 3].

    Uses the symmetric 4x4 (Bar-Itzhack 2000) eigenvector method, which is robust for every rotation
    and returns the nearest rotation for slightly non-orthogonal input.
    """
    m = np.asarray(matrices, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    xx, xy, xz = flat[:, 0, 0], flat[:, 0, 1], flat[:, 0, 2]
    yx, yy, yz = flat[:, 1, 0], flat[:, 1, 1], flat[:, 1, 2]
    zx, zy, zz = flat[:, 2, 0], flat[:, 2, 1], flat[:, 2, 2]
    k = np.empty((flat.shape[0], 4, 4), dtype=np.float64)
    k[:, 0, 0] = xx + yy + zz
    k[:, 0, 1] = k[:, 1, 0] = zy - yz
    k[:, 0, 2] = k[:, 2, 0] = xz - zx
    k[:, 0, 3] = k[:, 3, 0] = yx - xy
    k[:, 1, 1] = xx - yy - zz
    k[:, 1, 2] = k[:, 2, 1] = xy + yx
    k[:, 1, 3] = k[:, 3, 1] = xz + zx
    k[:, 2, 2] = yy - xx - zz
    k[:, 2, 3] = k[:, 3, 2] = yz + zy
    k[:, 3, 3] = zz - xx - yy
    _, vecs = np.linalg.eigh(k / 3.0)
    q = vecs[:, :, -1]
    q = np.where(q[:, :1] < 0.0, -q, q)
    return q.reshape(m.shape[:-2] + (4,))
