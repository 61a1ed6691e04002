"""Deforming Gaussian splats by a cage map: μ' = f(μ), Σ' = J Σ Jᵀ, SH rotated by the rotation part of J.

Letters: N splats, V cage vertices, F cage faces, K = (d + 1)² SH coefficients per channel.

On the device (rendering, the optimisation loop) the deformed Gaussians are covariances Σ' = J Σ Jᵀ:
:func:`deform_covariances` (differentiable w.r.t. Σ and J, chained under a ``wp.Tape`` after
:meth:`CageMap.apply <warpcage.coordinates.CageMap.apply>`), :func:`polar_rotations` and :func:`rotate_sh`
(not differentiated: the colour's dependence on the rotation is treated as constant).

The host result never goes through Σ': :func:`deformed_host_splats` factors M = J·R·S
(:func:`warpcage.splats.factor_linear_maps`) in float64, so an identity map returns every splat as it was —
including discs 1e-10 thick — and a similarity returns exactly rotated, scaled splats. The needle guard
(:func:`needle_mask`, :func:`clamp_anisotropy`) and the tangle check (:func:`tangle_summary`) live here too.
:class:`warpcage.rig.CageRig` chains these pieces; :func:`warpcage.rig.deform` is the one-shot entry point.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import cast

import numpy as np
import warp as wp

from warpcage.kernels import deform as deform_kernels
from warpcage.kernels import sh_rotation as sh_kernels

from .cage import Cage
from .coordinates import CageBindingReport
from .errors import SplatDataError
from .sh import SH_SAMPLE_DIRECTIONS, sh_band_solve_table
from .splats import GaussianSplats, factor_linear_maps

__all__ = [
    "NEEDLE_GROWTH",
    "DeformationReport",
    "clamp_anisotropy",
    "deform_covariances",
    "deformed_host_splats",
    "needle_mask",
    "polar_rotations",
    "rotate_sh",
    "tangle_summary",
]

#: A splat is a *needle* when the deformation multiplied its largest/smallest scale ratio by more than this
#: factor (its anisotropy at rest does not count: a disc that was flat at rest is not a needle).
NEEDLE_GROWTH = 3.0
#: Growth of log(max/min scale) below which the needle guard leaves a splat alone (float32 noise of J).
_CLAMP_TOLERANCE = 1e-5


@functools.cache
def _sh_constants(device_alias: str) -> tuple[wp.array, wp.array]:
    """The sample directions (S,) vec3 and the band solve table (15, S) on a device, uploaded once."""
    return (
        wp.array(SH_SAMPLE_DIRECTIONS.astype(np.float32), dtype=wp.vec3, device=device_alias),  # once per device
        wp.array(sh_band_solve_table(), dtype=float, device=device_alias),
    )


# ---------------------------------------------------------------------------------------------- device pieces
def deform_covariances(covariances: wp.array, jacobians: wp.array, *, out: wp.array | None = None) -> wp.array:
    """Deformed covariances Σ' = J Σ Jᵀ on the device; recorded on an active ``wp.Tape``.

    Args:
        covariances: Rest world-space covariances Σ (world units²), shape (N,), mat33.
        jacobians: Cage-map Jacobians J at the rest centres, shape (N,), mat33 (e.g. from ``CageMap.apply``).
        out: Optional output array, shape (N,), mat33; allocated (with grad when an input has one) if None.

    Returns:
        Σ', shape (N,), mat33, on the inputs' device. Gradients flow to both Σ and J.
    """
    if covariances.dtype != wp.mat33 or jacobians.dtype != wp.mat33 or covariances.shape != jacobians.shape:
        raise SplatDataError(
            f"covariances and jacobians must be mat33 arrays of one shape (N,), got "
            f"{covariances.shape} and {jacobians.shape}"
        )
    if out is None:
        out = wp.zeros(
            covariances.shape,
            dtype=wp.mat33,
            device=covariances.device,
            requires_grad=covariances.requires_grad or jacobians.requires_grad,
        )
    wp.launch(
        deform_kernels.deform_covariances_kernel,
        dim=covariances.shape[0],
        inputs=[covariances, jacobians],
        outputs=[out],
        device=covariances.device,
    )
    return out


def polar_rotations(jacobians: wp.array) -> wp.array:
    """Rotation part R (det +1) of each Jacobian's polar decomposition J = R S, via ``wp.svd3``.

    For det J < 0 (an inverted splat) R is the closest proper rotation (the smallest singular axis flipped).
    Not recorded on a Tape (no gradient to J).

    Args:
        jacobians: Shape (N,), mat33.

    Returns:
        Rotations, shape (N,), mat33, on the inputs' device.
    """
    rotations = wp.empty(jacobians.shape, dtype=wp.mat33, device=jacobians.device)
    wp.launch(
        deform_kernels.polar_rotations_kernel,
        dim=jacobians.shape[0],
        inputs=[jacobians],
        outputs=[rotations],
        device=jacobians.device,
        record_tape=False,
    )
    return rotations


def rotate_sh(sh: wp.array, rotations: wp.array) -> wp.array:
    """Rotate raw SH coefficients (3DGS basis, bands 1–3) by per-splat rotations, on the device.

    The result c' satisfies Σ_k c'_k Y_k(d) = Σ_k c_k Y_k(Rᵀ d): a splat turned by R shows in direction d the
    colour it showed in Rᵀ d. DC is unchanged. Not recorded on a Tape: no gradient flows to ``sh`` or to the
    rotations (the cage optimiser does not optimise colours; treat the rotated SH as a constant per step).

    Args:
        sh: Raw SH coefficients, shape (N, K), vec3 (RGB), K in {1, 4, 9, 16}.
        rotations: Rotation matrices, shape (N,), mat33 (e.g. :func:`polar_rotations` of the Jacobians).

    Returns:
        Rotated coefficients, shape (N, K), vec3, on the inputs' device.
    """
    if sh.ndim != 2 or sh.dtype != wp.vec3 or sh.shape[1] not in (1, 4, 9, 16):
        raise SplatDataError(f"sh must be a (N, K) vec3 array with K in 1, 4, 9, 16, got {sh.dtype} {sh.shape}")
    if rotations.dtype != wp.mat33 or rotations.shape != (sh.shape[0],):
        raise SplatDataError(f"rotations must be a mat33 array of shape ({sh.shape[0]},), got {rotations.shape}")
    out = wp.empty(sh.shape, dtype=wp.vec3, device=sh.device)
    dirs, table = _sh_constants(cast(wp.Device, sh.device).alias)  # an array's device is set
    wp.launch(
        sh_kernels.rotate_sh_kernel,
        dim=sh.shape[0],
        inputs=[sh, rotations, dirs, table],
        outputs=[out],
        device=sh.device,
        record_tape=False,
    )
    return out


# ---------------------------------------------------------------------------------------------- host entry
@dataclasses.dataclass(frozen=True)
class DeformationReport:
    """Counts from one :func:`deform` call.

    Attributes:
        binding: How splats were bound to the cage (inside / outside / near counts, policy, kept indices).
        kind: Coordinate kind used.
        coordinates: Coordinates mode used (``"dense"`` or ``"recompute"``).
        max_anisotropy: The needle guard's bound (None when off).
        num_anisotropy_clamped: Splats whose anisotropy growth the guard clamped.
        num_needles: Splats of the result whose max/min scale ratio is more than :data:`NEEDLE_GROWTH` times
            their rest ratio (after the guard).
        num_inverted: Splats where the map turns space inside out (det J < 0).
    """

    binding: CageBindingReport
    kind: str
    coordinates: str
    max_anisotropy: float | None
    num_anisotropy_clamped: int
    num_needles: int = 0
    num_inverted: int = 0

    def summary(self) -> str:
        """One line for logs and the CLI."""
        guard = (
            "needle guard off"
            if self.max_anisotropy is None
            else f"needle guard ×{self.max_anisotropy:g}: {self.num_anisotropy_clamped} clamped"
        )
        return (
            f"{self.kind}/{self.coordinates}: {self.binding.summary()}; {guard}; {self.num_needles} needle(s), "
            f"{self.num_inverted} inverted"
        )


def needle_mask(rest_log_scales: np.ndarray, log_scales: np.ndarray, *, growth: float = NEEDLE_GROWTH) -> np.ndarray:
    """Splats whose largest/smallest scale ratio the deformation multiplied by more than ``growth``.

    The ratio is compared with the splat's own rest ratio, so anisotropy a splat already had (flat discs,
    needles of the capture) never counts, nor does any uniform scaling or rotation.

    Args:
        rest_log_scales: Rest log standard deviations, shape (N, 3).
        log_scales: Deformed log standard deviations of the same splats, shape (N, 3) (any axis order).
        growth: Factor (> 0) by which the ratio may grow before a splat counts.

    Returns:
        Boolean mask, shape (N,).
    """
    rest = np.asarray(rest_log_scales, dtype=np.float64)
    new = np.asarray(log_scales, dtype=np.float64)
    if rest.shape != new.shape or rest.ndim != 2 or rest.shape[1:] != (3,):
        raise SplatDataError(f"log scales must be two (N, 3) arrays of one shape, got {rest.shape} and {new.shape}")
    if not (math.isfinite(growth) and growth > 0.0):
        raise SplatDataError(f"growth must be a finite positive factor, got {growth!r}")
    if not len(rest):
        return np.zeros(0, dtype=bool)
    spread = lambda x: x.max(axis=1) - x.min(axis=1)  # noqa: E731  log(max / min)
    return spread(new) - spread(rest) > math.log(growth)


def clamp_anisotropy(
    log_scales: np.ndarray, rest_log_scales: np.ndarray, max_anisotropy: float
) -> tuple[np.ndarray, np.ndarray]:
    """The needle guard: bound the growth of each splat's max/min scale ratio to ``max_anisotropy``.

    Axis k of ``log_scales`` must be the image of rest axis k (as :func:`warpcage.splats.factor_linear_maps`
    returns them). Let ρ_k = ℓ_k + (Σλ − Σℓ)/3 be the rest log-scales ℓ under the rotation and volume change
    of the map alone (the splat's rest shape, scaled to its deformed volume) and δ = λ − ρ what the map did
    beyond that. A splat whose ratio grew more than allowed gets λ' = ρ + t·δ with the largest t ∈ [0, 1] for
    which log(max/min) of λ' ≤ log(rest max/min) + log(max_anisotropy): the shape change is scaled back
    towards the rest shape, never past it. So the volume and the rotation are kept, every axis lies between
    its deformed and its rest-shape value (an axis the map stretched is never made smaller than the rest axis
    under the map's rotation and volume, one it compressed only grows back), an identity map or a similarity
    (flat discs scaled isotropically) is never clamped, and the rest anisotropy (a flat disc) is never
    reduced.

    Args:
        log_scales: Deformed log standard deviations, shape (N, 3), axis-matched to the rest ones.
        rest_log_scales: Rest log standard deviations, shape (N, 3).
        max_anisotropy: Allowed growth factor of max/min (≥ 1).

    Returns:
        (guarded log-scales (N, 3) float64, clamped mask (N,) bool).
    """
    new = np.asarray(log_scales, dtype=np.float64)
    rest = np.asarray(rest_log_scales, dtype=np.float64)
    if rest.shape != new.shape or rest.ndim != 2 or rest.shape[1:] != (3,):
        raise SplatDataError(f"log scales must be two (N, 3) arrays of one shape, got {rest.shape} and {new.shape}")
    check_max_anisotropy(max_anisotropy)
    if not len(new):
        return new.copy(), np.zeros(0, dtype=bool)
    allowed = rest.max(axis=1) - rest.min(axis=1) + math.log(max_anisotropy)
    clamped = new.max(axis=1) - new.min(axis=1) > allowed + _CLAMP_TOLERANCE
    out = new.copy()
    if clamped.any():
        ls, ref_rest = new[clamped], rest[clamped]
        reference = ref_rest + ((ls.sum(axis=1) - ref_rest.sum(axis=1)) / 3.0)[:, None]
        delta = ls - reference
        # log(λ'_i / λ'_j) = (ρ_i − ρ_j) + t (δ_i − δ_j) ≤ allowed for every ordered pair (i, j)
        gap = allowed[clamped, None, None] - (reference[:, :, None] - reference[:, None, :])
        growth = delta[:, :, None] - delta[:, None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.where(growth > 0.0, gap / growth, np.inf)
        t = np.clip(limits.min(axis=(1, 2)), 0.0, 1.0)
        out[clamped] = reference + t[:, None] * delta
    return out, clamped


def tangle_summary(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    deformed_vertices: np.ndarray,
    *,
    num_inverted: int = 0,
    num_splats: int = 0,
) -> str | None:
    """One line saying how a deformed cage is tangled, or None when it is not.

    Tangled means: face pairs that self-intersect (``Cage.validate``'s exact predicates) beyond those of the
    rest cage, a cage turned inside out (signed volume ≤ 0 where the rest volume is positive), or splats where
    the map inverts space (det J < 0, ``num_inverted`` of ``num_splats``).

    Args:
        rest_vertices: Rest cage vertices, shape (V, 3).
        faces: Cage triangles, shape (F, 3).
        deformed_vertices: Deformed cage vertices, shape (V, 3).
        num_inverted: Splats with det J < 0 (from :class:`DeformationReport`).
        num_splats: Splats deformed, for the message.
    """
    rest = Cage(np.asarray(rest_vertices, dtype=np.float64), faces)
    deformed = rest.with_vertices(np.asarray(deformed_vertices, dtype=np.float64))
    report = deformed.validate()
    parts = []
    crossing = report.self_intersections
    if crossing:
        crossing -= rest.validate().self_intersections
    if crossing > 0:
        parts.append(f"{crossing} self-intersecting face pair(s)")
    if report.volume <= 0.0 < rest.volume():
        parts.append(f"turned inside out (volume {report.volume:.3g})")
    if num_inverted:
        parts.append(f"{num_inverted} of {num_splats} splat(s) inverted (det J < 0)")
    if not parts:
        return None
    return "the deformed cage is tangled: " + ", ".join(parts) + "; splats fold through each other there"


def check_max_anisotropy(max_anisotropy: float | None) -> None:
    """Raise :class:`SplatDataError` unless the needle guard bound is None or a finite number ≥ 1."""
    if max_anisotropy is not None and not (
        isinstance(max_anisotropy, (int, float)) and math.isfinite(max_anisotropy) and max_anisotropy >= 1.0
    ):
        raise SplatDataError(f"max_anisotropy must be a finite number ≥ 1 or None, got {max_anisotropy!r}")


def deformed_host_splats(
    rest: GaussianSplats,
    binding: CageBindingReport,
    *,
    means: np.ndarray,
    jacobians: np.ndarray,
    sh: np.ndarray | None,
    kind: str,
    coordinates: str,
    max_anisotropy: float | None = None,
) -> tuple[GaussianSplats, DeformationReport]:
    """Assemble host splats from a cage map's device results, with the exact factorisation of M = J·R·S.

    Args:
        rest: The bound rest splats (the map's output rows, in order), host.
        binding: The map's :class:`~warpcage.coordinates.CageBindingReport`.
        means: Deformed centres f(μ), world units, (N, 3).
        jacobians: The map's Jacobians J at the rest centres, (N, 3, 3).
        sh: Rotated SH coefficients (N, K, 3), or None to keep the rest ones (degree 0, or not rotated).
        kind: Coordinate kind, for the report.
        coordinates: Resolved coordinates mode, for the report.
        max_anisotropy: Needle guard, as in :func:`clamp_anisotropy`; None off.

    Returns:
        (deformed splats: quaternions wxyz and log-scales from :func:`~warpcage.splats.factor_linear_maps`,
        opacities and extra properties copied; :class:`DeformationReport`).
    """
    check_max_anisotropy(max_anisotropy)
    quats, log_scales, inverted = factor_linear_maps(rest.quats, rest.log_scales, jacobians)
    num_clamped = 0
    if max_anisotropy is not None and len(rest):
        log_scales, clamped = clamp_anisotropy(log_scales, rest.log_scales, max_anisotropy)
        num_clamped = int(clamped.sum())
    sh = rest.sh.copy() if sh is None else sh
    static = binding.static_index
    if len(static):  # splats the "static" policy holds still come back bit for bit
        means = np.array(means, dtype=np.float32)
        means[static] = rest.means[static]
        quats[static] = rest.quats[static]
        log_scales[static] = rest.log_scales[static]
        inverted[static] = False
        sh[static] = rest.sh[static]
    out = GaussianSplats(
        means,
        quats,
        log_scales,
        rest.opacity_logits.copy(),
        sh,
        {k: v.copy() for k, v in rest.extra.items()},
    )
    report = DeformationReport(
        binding=binding,
        kind=kind,
        coordinates=coordinates,
        max_anisotropy=max_anisotropy,
        num_anisotropy_clamped=num_clamped,
        num_needles=int(needle_mask(rest.log_scales, out.log_scales).sum()),
        num_inverted=int(inverted.sum()),
    )
    return out, report
