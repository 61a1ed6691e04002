"""The Gaussian splat container: host-side float32 arrays in the 3DGS parametrisation.

Letters: N splats, K = (degree + 1)² spherical-harmonic coefficients per colour channel.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import numpy as np
import warp as wp

from .errors import SplatDataError
from .rotation import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from .types import Devicelike

__all__ = ["GaussianSplats", "SplatArrays", "SH_C0", "sh_coeff_count", "sh_degree_from_count"]

#: Degree-0 real spherical-harmonic basis constant: rgb = SH_C0 * f_dc + 0.5.
SH_C0 = 0.28209479177387814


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


@dataclasses.dataclass(frozen=True)
class SplatArrays:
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
    def to_warp(self, device: Devicelike = None, *, requires_grad: bool = False) -> SplatArrays:
        """Copy the splats to a Warp device in activated form (covariances, opacities) for the kernels.

        Args:
            device: Warp device (``"cpu"``, ``"cuda:0"``, ...); ``None`` means Warp's default device.
            requires_grad: Allocate ``.grad`` on every array (for ``wp.Tape``).
        """
        return SplatArrays(
            means=wp.array(self.means, dtype=wp.vec3, device=device, requires_grad=requires_grad),
            covariances=wp.array(
                self.covariances().astype(np.float32), dtype=wp.mat33, device=device, requires_grad=requires_grad
            ),
            opacities=wp.array(self.opacities, dtype=wp.float32, device=device, requires_grad=requires_grad),
            sh=wp.array(self.sh, dtype=wp.vec3, device=device, requires_grad=requires_grad),
            sh_degree=self.sh_degree,
        )
