"""The Gaussian splat container: host-side float32 arrays in the 3DGS parametrisation.

Letters: N splats, K = (degree + 1)² spherical-harmonic coefficients per colour channel.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Sequence

import numpy as np
import warp as wp

from .errors import SplatDataError
from .rotation import matrix_to_quat_wxyz, normalize_quats_wxyz, quat_wxyz_to_matrix
from .types import Devicelike

__all__ = [
    "GaussianSplats",
    "MIN_MAPPED_SCALE",
    "DeviceSplats",
    "SH_C0",
    "factor_linear_maps",
    "sh_coeff_count",
    "sh_degree_from_count",
]

#: Degree-0 real spherical-harmonic basis constant: rgb = SH_C0 * f_dc + 0.5.
SH_C0 = 0.28209479177387814

#: Smallest standard deviation :func:`factor_linear_maps` returns, world units: an axis that a map collapses
#: (a singular Jacobian) gets this scale, which keeps log-scales finite.
MIN_MAPPED_SCALE = 1e-30

#: Column pairs of M whose overlap |m_p·m_q| is at most this fraction of the smaller squared norm count as
#: orthogonal and are not rotated. The relative error this leaves in the Gaussian is of this order (shape) and
#: its square (variance along the thin axis); it is above the float32 noise of cage-map Jacobians (~3e-6), so
#: an identity map does not turn the frame of a nearly isotropic pair of axes.
_ORTHOGONAL_TOLERANCE = 2e-5
_MAX_JACOBI_SWEEPS = 30


def sh_coeff_count(degree: int) -> int:
    """Number K of SH coefficients per colour channel for ``degree`` in 0..3."""
    if degree not in (0, 1, 2, 3):
        raise SplatDataError(f"SH degree must be 0, 1, 2 or 3, got {degree}")
    return (degree + 1) ** 2


def sh_degree_from_count(count: int) -> int:
    """SH degree from the coefficient count K per channel (1, 4, 9 or 16)."""
    for degree in range(4):
        if (degree + 1) ** 2 == count:
            return degree
    raise SplatDataError(f"{count} SH coefficients per channel is not (d+1)² for a degree d in 0..3")


def _jacobi_orthogonalize(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sided (Hestenes) Jacobi on the columns of m (N, 3, 3), float64: w = m V with mutually orthogonal
    columns (to :data:`_ORTHOGONAL_TOLERANCE` of the smaller, or to round-off), V a product of plane rotations.

    Column scaling does not limit its accuracy (Demmel & Veselić 1992): for m = A·S the column norms of w are
    the singular values of m to about eps·cond(A) relative, however flat the diagonal S is.
    """
    w, v = m.copy(), np.broadcast_to(np.eye(3), m.shape).copy()
    eps = np.finfo(np.float64).eps
    active = np.arange(len(m))
    for _ in range(_MAX_JACOBI_SWEEPS):
        if not len(active):
            break
        ws, vs = w[active], v[active]
        rotated = np.zeros(len(active), dtype=bool)
        for p, q in ((0, 1), (0, 2), (1, 2)):
            a = np.einsum("ni,ni->n", ws[:, :, p], ws[:, :, p])
            b = np.einsum("ni,ni->n", ws[:, :, q], ws[:, :, q])
            g = np.einsum("ni,ni->n", ws[:, :, p], ws[:, :, q])
            rotate = np.abs(g) > np.maximum(_ORTHOGONAL_TOLERANCE * np.minimum(a, b), 4.0 * eps * np.sqrt(a * b))
            if not rotate.any():
                continue
            rotated |= rotate
            with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
                # ζ = ±inf for a vanishing overlap gives t = 0: no rotation; |t| ≤ 1: at most 45°
                zeta = np.where(rotate, (b - a) / (2.0 * g), np.inf)
                t = np.copysign(1.0, zeta) / (np.abs(zeta) + np.hypot(1.0, zeta))
            c = 1.0 / np.sqrt(1.0 + t * t)
            s = (c * t)[:, None]
            c = c[:, None]
            for x in (ws, vs):
                xp, xq = x[:, :, p].copy(), x[:, :, q].copy()
                x[:, :, p] = c * xp - s * xq
                x[:, :, q] = s * xp + c * xq
        w[active], v[active] = ws, vs
        active = active[rotated]
    return w, v


def _frame_to_quat_wxyz(frame: np.ndarray) -> np.ndarray:
    """Unit (w, x, y, z) quaternions of proper orthonormal frames (N, 3, 3) (orthonormal to round-off), by
    Shepperd's method: the largest of 1 + trace and 1 + 2 r_kk − trace gives the best-conditioned component."""
    r = frame
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    candidates = np.stack([trace, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    pick = np.argmax(candidates, axis=1)
    q = np.empty((len(r), 4))
    for k in range(4):
        rows = pick == k
        m = r[rows]
        if k == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + trace[rows], 0.0))
            q[rows] = np.stack(
                [0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s],
                axis=1,
            )
            continue
        i, j, l = k - 1, k % 3, (k + 1) % 3
        s = 2.0 * np.sqrt(np.maximum(1.0 + m[:, i, i] - m[:, j, j] - m[:, l, l], 0.0))
        comp = np.empty((len(m), 4))
        comp[:, 0] = (m[:, l, j] - m[:, j, l]) / s
        comp[:, 1 + i] = 0.25 * s
        comp[:, 1 + j] = (m[:, j, i] + m[:, i, j]) / s
        comp[:, 1 + l] = (m[:, l, i] + m[:, i, l]) / s
        q[rows] = comp
    return q / np.linalg.norm(q, axis=1, keepdims=True) if len(q) else q


def _unit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of x (N, 3) normalised, and a mask of the rows whose norm was too small to normalise."""
    norm = np.linalg.norm(x, axis=1)
    ok = norm > np.finfo(np.float64).tiny
    return np.divide(x, norm[:, None], out=np.zeros_like(x), where=ok[:, None]), ok


def _orthogonal_to(u: np.ndarray, candidates: list[np.ndarray]) -> np.ndarray:
    """Unit vectors orthogonal to the unit rows u (N, 3): the first candidate (N, 3) whose part orthogonal to u
    can be normalised, else the coordinate axis least aligned with u (always works)."""
    out = np.zeros_like(u)
    done = np.zeros(len(u), dtype=bool)
    axes = np.eye(3)[np.argmin(np.abs(u), axis=1)]
    for x in candidates + [axes]:
        d, ok = _unit(x - np.einsum("ni,ni->n", x, u)[:, None] * u)
        take = ok & ~done
        out[take] = d[take]
        done |= take
    return out


def factor_linear_maps(
    quats: np.ndarray, log_scales: np.ndarray, jacobians: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation and scales of Gaussians mapped by per-splat linear maps, without forming Σ' = J Σ Jᵀ.

    With R the rotation of the normalised rest quaternion and S = diag(scales), the mapped Gaussian is
    Σ' = M Mᵀ with M = J·R·S. Its scales are the singular values of M and its rotation the left singular
    vectors, found by one-sided Jacobi on M's columns in float64. Their relative accuracy does not depend on
    how flat the splat is — about eps·cond(J), and at worst 1e-5 for two nearly equal axes that J shears by
    less than 2e-5 (left unrotated, see below) — where an eigen-decomposition of a float32 Σ' loses every
    scale below ~1e-4 of the largest (1e-8 in float64).

    Conventions:

    * Axis k of the result is the image of rest axis k (scales are not sorted): the columns of M are rotated
      only as far as needed to make them orthogonal (overlaps below 2e-5 of the smaller squared norm count as
      orthogonal, above the float32 noise of cage-map Jacobians), so J = I + noise returns the rest scales
      and rotation, also for nearly isotropic splats, and a similarity λ·Q returns λ·scales and Q·R.
    * The rotation is proper (det +1): for a reflecting J (det J < 0) one axis direction is negated, which
      leaves Σ' unchanged. Quaternions are (w, x, y, z) with the sign that makes q'·q_rest ≥ 0 (the rest
      quaternion's hemisphere), so an identity map returns the input quaternions and frames of an animation do
      not flip sign.
    * A singular J (an axis collapsed, or J = 0) gives scale :data:`MIN_MAPPED_SCALE` on the collapsed axes;
      their directions complete the surviving ones to a right-handed frame, taken from the rest frame where
      possible (J = 0 keeps the rest rotation).

    Args:
        quats: Rest rotations (w, x, y, z), shape (N, 4); normalised here (any non-zero norm).
        log_scales: Rest log standard deviations, shape (N, 3).
        jacobians: Linear maps J (rows: output axes), shape (N, 3, 3).

    Returns:
        (quats (N, 4) float64 unit (w, x, y, z), log_scales (N, 3) float64, inverted (N,) bool: det J < 0).

    Raises:
        SplatDataError: mismatched shapes, non-finite values or zero quaternions.
    """
    q = np.asarray(quats, dtype=np.float64)
    ls = np.asarray(log_scales, dtype=np.float64)
    jac = np.asarray(jacobians, dtype=np.float64)
    n = q.shape[0] if q.ndim == 2 else -1
    if q.shape != (n, 4) or ls.shape != (n, 3) or jac.shape != (n, 3, 3):
        raise SplatDataError(
            f"factor_linear_maps needs quats (N, 4), log_scales (N, 3) and jacobians (N, 3, 3), "
            f"got {q.shape}, {ls.shape} and {jac.shape}"
        )
    for name, array in (("quats", q), ("log_scales", ls), ("jacobians", jac)):
        if not np.all(np.isfinite(array)):
            raise SplatDataError(f"{name} have non-finite values")
    try:
        rest_q = normalize_quats_wxyz(q)
    except ValueError as exc:
        raise SplatDataError(str(exc)) from None
    rest_r = quat_wxyz_to_matrix(rest_q)
    top = ls.max(axis=1, keepdims=True) if n else np.zeros((0, 1))
    m = jac @ rest_r * np.exp(ls - top)[:, None, :]  # columns J r_k s_k / s_max: no over- or underflow
    if not np.all(np.isfinite(m)):
        raise SplatDataError("jacobians are too large: J·R·S overflows")
    w, v = _jacobi_orthogonalize(m)
    sigma = np.linalg.norm(w, axis=1)  # (N, 3): singular values / s_max, in rest-axis order
    order = np.argsort(-sigma, axis=1, kind="stable")
    cols = np.take_along_axis(w, order[:, None, :], axis=2)
    rest_cols = np.take_along_axis(rest_r @ v, order[:, None, :], axis=2)  # rest frame, same rotations
    u0, ok0 = _unit(cols[:, :, 0])
    u0[~ok0] = rest_cols[~ok0, :, 0]
    u1 = _orthogonal_to(u0, [cols[:, :, 1], rest_cols[:, :, 1]])
    u2 = np.cross(u0, u1)
    frame = np.empty_like(w)
    np.put_along_axis(frame, order[:, None, :], np.stack([u0, u1, u2], axis=2), axis=2)
    flip = np.linalg.det(frame) < 0.0  # an odd permutation of the sorted axes: negate the smallest
    rows = np.nonzero(flip)[0]
    frame[rows, :, order[rows, 2]] *= -1.0
    out_q = _frame_to_quat_wxyz(frame)
    out_q = np.where(np.einsum("ni,ni->n", out_q, rest_q)[:, None] < 0.0, -out_q, out_q)
    with np.errstate(divide="ignore"):
        out_ls = np.maximum(np.log(sigma) + top, math.log(MIN_MAPPED_SCALE))
    return out_q, out_ls, np.linalg.det(jac) < 0.0


@dataclasses.dataclass(frozen=True)
class DeviceSplats:
    """Splats on a Warp device, in the form the kernels consume (activated values).

    Attributes:
        means: Centres in world space, shape [N], vec3.
        covariances: World-space covariance matrices Σ = R S Sᵀ Rᵀ (linear units squared), shape [N], mat33.
        opacities: Activated opacities in [0, 1], shape [N], float32.
        sh: Raw SH coefficients (renderer adds 0.5 after evaluation), shape [N, K], vec3 (RGB).
        sh_degree: SH degree d, K = (d + 1)².
    """

    means: wp.array
    covariances: wp.array
    opacities: wp.array
    sh: wp.array
    sh_degree: int

    def __len__(self) -> int:
        return self.means.shape[0]


def _as_f32(name: str, value, shape_tail: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise SplatDataError(f"{name} must be a numeric array, got dtype {array.dtype}")
    array = np.ascontiguousarray(array, dtype=np.float32)
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        raise SplatDataError(f"{name} must have shape {want}, got {array.shape}")
    return array


@dataclasses.dataclass(eq=False)
class GaussianSplats:
    """A set of N 3D Gaussians in the INRIA 3DGS parametrisation, float32 on the host.

    Attributes:
        means: Centres, world units, shape (N, 3).
        quats: Unit rotation quaternions, real first (w, x, y, z), shape (N, 4).
        log_scales: Natural log of the per-axis standard deviations (raw PLY values), shape (N, 3).
        opacity_logits: Opacity before the sigmoid (raw PLY value), shape (N,).
        sh: Raw SH coefficients, shape (N, K, 3), K = (sh_degree + 1)², coefficient-major with RGB last,
            band order of 3DGS (index 0 is DC; ``rgb = max(Σ_k sh_k Y_k(dir) + 0.5, 0)``).
        extra: Further per-splat float32 properties carried through I/O unchanged (e.g. from a PLY file's
            extra properties), name -> shape (N,). Operations that reorder splats reorder these too.

    Construction validates shapes and dtypes and stores float32 copies. ``validate()`` additionally checks
    that every value is finite and quaternions are unit length.
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh: np.ndarray
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.means = _as_f32("means", self.means, (3,))
        self.quats = _as_f32("quats", self.quats, (4,))
        self.log_scales = _as_f32("log_scales", self.log_scales, (3,))
        self.opacity_logits = _as_f32("opacity_logits", self.opacity_logits, ())
        sh = np.asarray(self.sh)
        if sh.ndim != 3 or sh.shape[2] != 3:
            raise SplatDataError(f"sh must have shape (N, K, 3), got {sh.shape}")
        sh_degree_from_count(sh.shape[1])
        self.sh = _as_f32("sh", sh, sh.shape[1:])
        n = self.means.shape[0]
        for name in ("quats", "log_scales", "opacity_logits", "sh"):
            if getattr(self, name).shape[0] != n:
                raise SplatDataError(f"{name} has {getattr(self, name).shape[0]} rows but means has {n}")
        extra = {}
        for key, value in dict(self.extra).items():
            extra[key] = _as_f32(f"extra[{key!r}]", value, ())
            if extra[key].shape[0] != n:
                raise SplatDataError(f"extra[{key!r}] has {extra[key].shape[0]} rows but means has {n}")
        self.extra = extra

    # ---------------------------------------------------------------- basic views
    def __len__(self) -> int:
        return self.means.shape[0]

    def __repr__(self) -> str:
        return f"GaussianSplats(N={len(self)}, sh_degree={self.sh_degree}, extra={sorted(self.extra)})"

    @property
    def sh_degree(self) -> int:
        """SH degree d in 0..3 (K = (d + 1)² coefficients per channel)."""
        return sh_degree_from_count(self.sh.shape[1])

    @property
    def scales(self) -> np.ndarray:
        """Activated per-axis standard deviations exp(log_scales), world units, shape (N, 3), float32."""
        return np.exp(self.log_scales)

    @property
    def opacities(self) -> np.ndarray:
        """Activated opacities sigmoid(opacity_logits) in [0, 1], shape (N,), float32."""
        with np.errstate(over="ignore"):
            return (1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))).astype(np.float32)

    def rotations(self) -> np.ndarray:
        """Rotation matrices of ``quats``, shape (N, 3, 3), float64."""
        return quat_wxyz_to_matrix(self.quats)

    def covariances(self) -> np.ndarray:
        """World-space covariances Σ = R diag(s²) Rᵀ, shape (N, 3, 3), float64 (s = activated scales)."""
        rot = self.rotations()
        s2 = np.exp(2.0 * self.log_scales.astype(np.float64))
        return np.einsum("nij,nj,nkj->nik", rot, s2, rot)

    # ---------------------------------------------------------------- checks
    def validate(self) -> None:
        """Raise :class:`SplatDataError` unless every value is finite and every quaternion is unit length.

        The shape checks already ran at construction; this is the check for data about to be rendered,
        deformed or written.
        """
        for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                rows = np.unique(np.nonzero(bad)[0])
                raise SplatDataError(
                    f"{name} has non-finite values in {rows.size} splat(s), first at index {int(rows[0])}"
                )
        norms = np.linalg.norm(self.quats.astype(np.float64), axis=1)
        bad = np.abs(norms - 1.0) > 1e-4
        if bad.any():
            raise SplatDataError(
                f"{int(bad.sum())} quaternion(s) are not unit length (first at index {int(np.argmax(bad))}, "
                f"norm {norms[np.argmax(bad)]:.6g})"
            )

    # ---------------------------------------------------------------- constructors and edits
    @classmethod
    def empty(cls, sh_degree: int = 0) -> "GaussianSplats":
        """A set of zero splats with the given SH degree."""
        k = sh_coeff_count(sh_degree)
        return cls(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0,)), np.zeros((0, k, 3)))

    @classmethod
    def from_covariances(
        cls,
        means: np.ndarray,
        covariances: np.ndarray,
        opacity_logits: np.ndarray,
        sh: np.ndarray,
        extra: dict[str, np.ndarray] | None = None,
        *,
        min_scale: float = 1e-12,
    ) -> "GaussianSplats":
        """Splats from full covariance matrices, re-extracting rotation and scales exactly.

        Σ = R diag(s²) Rᵀ is found by a symmetric eigen-decomposition in float64; R is made a proper
        rotation (det +1) and turned into a (w, x, y, z) quaternion; ``log_scales = log(sqrt(eigenvalues))``.
        Eigenvalues below ``min_scale²`` (degenerate, flattened Gaussians) are clamped to it.

        Args:
            means: Centres, shape (N, 3).
            covariances: Symmetric positive semi-definite matrices, shape (N, 3, 3), world units squared.
            opacity_logits: Raw opacities, shape (N,).
            sh: Raw SH coefficients, shape (N, K, 3).
            extra: Extra per-splat properties, as in the constructor.
            min_scale: Smallest standard deviation kept, world units.
        """
        cov = np.asarray(covariances, dtype=np.float64)
        if cov.ndim != 3 or cov.shape[1:] != (3, 3):
            raise SplatDataError(f"covariances must have shape (N, 3, 3), got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise SplatDataError("covariances have non-finite values")
        cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        eigvals, eigvecs = np.linalg.eigh(cov)
        flip = np.linalg.det(eigvecs) < 0.0
        eigvecs[flip, :, 0] *= -1.0
        eigvals = np.maximum(eigvals, min_scale * min_scale)
        quats = matrix_to_quat_wxyz(eigvecs)
        return cls(means, quats, 0.5 * np.log(eigvals), opacity_logits, sh, dict(extra or {}))

    def subset(self, index: np.ndarray | Sequence[int] | slice) -> "GaussianSplats":
        """The splats selected by a boolean mask of length N, an integer index array, or a slice."""
        sel: np.ndarray | slice
        if isinstance(index, slice):
            sel = index
        else:
            sel = np.asarray(index)
            if sel.dtype == bool and sel.shape != (len(self),):
                raise SplatDataError(f"boolean mask must have shape ({len(self)},), got {sel.shape}")
            if sel.dtype != bool and sel.dtype.kind not in "iu":
                raise SplatDataError(f"index must be a boolean mask or integer indices, got dtype {sel.dtype}")
        return GaussianSplats(
            self.means[sel],
            self.quats[sel],
            self.log_scales[sel],
            self.opacity_logits[sel],
            self.sh[sel],
            {key: value[sel] for key, value in self.extra.items()},
        )

    def with_sh_degree(self, degree: int) -> "GaussianSplats":
        """A copy with SH truncated to, or zero-padded up to, ``degree``."""
        k = sh_coeff_count(degree)
        sh = np.zeros((len(self), k, 3), dtype=np.float32)
        keep = min(k, self.sh.shape[1])
        sh[:, :keep] = self.sh[:, :keep]
        return dataclasses.replace(self, sh=sh, extra=dict(self.extra))

    @staticmethod
    def concatenate(parts: Iterable["GaussianSplats"]) -> "GaussianSplats":
        """Join splat sets in order. SH is zero-padded to the highest degree among them; ``extra``
        properties are kept only when every part has them."""
        parts = list(parts)
        if not parts:
            return GaussianSplats.empty()
        degree = max(p.sh_degree for p in parts)
        parts = [p.with_sh_degree(degree) for p in parts]
        common = set(parts[0].extra)
        for p in parts[1:]:
            common &= set(p.extra)
        return GaussianSplats(
            np.concatenate([p.means for p in parts]),
            np.concatenate([p.quats for p in parts]),
            np.concatenate([p.log_scales for p in parts]),
            np.concatenate([p.opacity_logits for p in parts]),
            np.concatenate([p.sh for p in parts]),
            {key: np.concatenate([p.extra[key] for p in parts]) for key in sorted(common)},
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box of the centres: (min (3,), max (3,)), float64. Zero for N = 0."""
        if len(self) == 0:
            return np.zeros(3), np.zeros(3)
        return self.means.min(axis=0).astype(np.float64), self.means.max(axis=0).astype(np.float64)

    # ---------------------------------------------------------------- device transfer
    def to_device(self, device: Devicelike = None, *, requires_grad: bool = False) -> DeviceSplats:
        """Copy the splats to a Warp device in activated form (covariances, opacities) for the kernels.

        Args:
            device: Warp device (``"cpu"``, ``"cuda:0"``, ...); ``None`` means Warp's default device.
            requires_grad: Allocate ``.grad`` on every array (for ``wp.Tape``).
        """
        return DeviceSplats(
            means=wp.array(self.means, dtype=wp.vec3, device=device, requires_grad=requires_grad),
            covariances=wp.array(
                self.covariances().astype(np.float32), dtype=wp.mat33, device=device, requires_grad=requires_grad
            ),
            opacities=wp.array(self.opacities, dtype=wp.float32, device=device, requires_grad=requires_grad),
            sh=wp.array(self.sh, dtype=wp.vec3, device=device, requires_grad=requires_grad),
            sh_degree=self.sh_degree,
        )
