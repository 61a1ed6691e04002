"""Deforming Gaussian splats with a cage: μ' = f(μ), Σ' = J Σ Jᵀ, SH rotated by the rotation part of J.

Letters: N splats, V cage vertices, F cage faces, K = (d + 1)² SH coefficients per channel.

On the device (rendering, the optimisation loop) the deformed Gaussians are covariances Σ' = J Σ Jᵀ. The host
result (:func:`deform`, :func:`deform_with_map`, the optimiser's and the animation's splats) never goes through
Σ': it factors M = J·R·S (:func:`warpcage.splats.factor_linear_maps`) in float64, so an identity map returns
every splat as it was — including discs 1e-10 thick — and a similarity returns exactly rotated, scaled splats.

The device-side pieces are separate so the optimiser can chain them under a ``wp.Tape``:
:meth:`CageMap.apply <warpcage.coordinates.CageMap.apply>` (means and Jacobians, differentiable w.r.t. the
deformed cage), :func:`deform_covariances` (differentiable w.r.t. Σ and J), :func:`polar_rotations` and
:func:`rotate_sh` (not differentiated: the colour's dependence on the rotation is treated as constant).
:func:`deform` runs the whole chain once and returns host splats; :func:`deform_with_map` does the same with a
prebuilt :class:`CageMap` (one binding, many deformed cages: animation frames).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import cast

import numpy as np
import warp as wp

from warpcage.kernels import deform as deform_kernels
from warpcage.kernels import sh_rotation as sh_kernels

from .cage import Cage
from .coordinates import (
    DEFAULT_MARGIN,
    CageBindingReport,
    CageMap,
    CoordinateKind,
    MapMode,
    OutsidePolicy,
)
from .errors import SplatDataError, WarpcageWarning
from .sh import sh_basis
from .splats import GaussianSplats, factor_linear_maps
from .types import CageLike, Devicelike

__all__ = [
    "NEEDLE_GROWTH",
    "SH_SAMPLE_DIRECTIONS",
    "DeformReport",
    "clamp_anisotropy",
    "deform",
    "deform_covariances",
    "deform_with_map",
    "needle_mask",
    "polar_rotations",
    "rotate_sh",
    "sh_band_solve_table",
    "tangle_summary",
]

#: A splat is a *needle* when the deformation multiplied its largest/smallest scale ratio by more than this
#: factor (its anisotropy at rest does not count: a disc that was flat at rest is not a needle).
NEEDLE_GROWTH = 3.0
#: Growth of log(max/min scale) below which the needle guard leaves a splat alone (float32 noise of J).
_CLAMP_TOLERANCE = 1e-5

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


@functools.cache
def sh_band_solve_table() -> np.ndarray:
    """The (15, S) table of per-band pseudo-inverses Q_l = pinv(B_lᵀ) for :data:`SH_SAMPLE_DIRECTIONS`.

    Row k - 1 belongs to SH coefficient k (bands 1, 2, 3 = rows 0–2, 3–7, 8–14); c'_k = Σ_s Q[k-1, s] e_s where
    e_s is the band's old function value at Rᵀ d_s (see ``warpcage.kernels.sh_rotation``).
    """
    basis = sh_basis(SH_SAMPLE_DIRECTIONS, 3)[:, 1:]  # bands 1–3, (S, 15)
    table = np.zeros((15, len(SH_SAMPLE_DIRECTIONS)))
    for lo, hi in ((0, 3), (3, 8), (8, 15)):
        table[lo:hi] = np.linalg.pinv(basis[:, lo:hi])  # pinv(B_lᵀ) with B_lᵀ = basis[:, band]
    return table.astype(np.float32)


@functools.cache
def _sh_constants(device_alias: str) -> tuple[wp.array, wp.array]:
    """The sample directions (S,) vec3 and the band solve table (15, S) on a device, uploaded once."""
    return (
        wp.array(SH_SAMPLE_DIRECTIONS.astype(np.float32), dtype=wp.vec3, device=device_alias),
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
class DeformReport:
    """Counts from one :func:`deform` call.

    Attributes:
        binding: How splats were bound to the cage (inside / outside / near counts, policy, kept indices).
        kind: Coordinate kind used.
        mode: Map mode used (``"dense"`` or ``"recompute"``).
        max_anisotropy: The needle guard's bound (None when off).
        num_anisotropy_clamped: Splats whose anisotropy growth the guard clamped.
        num_needles: Splats of the result whose max/min scale ratio is more than :data:`NEEDLE_GROWTH` times
            their rest ratio (after the guard).
        num_inverted: Splats where the map turns space inside out (det J < 0).
    """

    binding: CageBindingReport
    kind: str
    mode: str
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
            f"{self.kind}/{self.mode}: {self.binding.summary()}; {guard}; {self.num_needles} needle(s), "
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
    _check_max_anisotropy(max_anisotropy)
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
        num_inverted: Splats with det J < 0 (from :class:`DeformReport`).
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


def deform(
    splats: GaussianSplats,
    cage: CageLike,
    deformed_vertices: np.ndarray,
    *,
    kind: CoordinateKind = "green",
    outside: OutsidePolicy | None = None,
    margin: float = DEFAULT_MARGIN,
    max_anisotropy: float | None = None,
    mode: MapMode = "auto",
    memory_budget_bytes: int | None = None,
    device: Devicelike = None,
) -> tuple[GaussianSplats, DeformReport]:
    """Deform splats by a cage: μ' = f(μ), Σ' = J Σ Jᵀ (J at μ), SH bands 1–3 rotated by J's polar rotation.

    Rotations and scales come from the exact factorisation of M = J·R·S (:func:`factor_linear_maps`, float64):
    axis k of a result is the image of rest axis k, an identity map gives back every splat (scales to ~1e-6
    relative however flat), a similarity gives exactly rotated and scaled splats. Opacities and extra
    properties are carried unchanged. A deformed cage that self-intersects, turns inside out or inverts splats
    emits one :class:`~warpcage.errors.WarpcageWarning` naming the cage's file.

    Args:
        splats: Rest splats (world space), validated first.
        cage: Rest cage, any object with ``vertices`` (V, 3) and ``faces`` (F, 3) (counter-clockwise seen
            from outside) enclosing the splat centres; its ``source_path`` (if any) names it in errors.
        deformed_vertices: Deformed cage vertices, world space, shape (V, 3), same order as the rest cage.
        kind: ``"green"`` (Green coordinates, the paper's choice) or ``"mvc"`` (mean value coordinates).
        outside: Policy for centres outside or within ``margin`` of the cage: None (default: ``"rigid"``, but a
            :class:`CageError` when more than half of the opacity is outside), ``"error"``, ``"rigid"``
            (follow the nearest cage face rigidly) or ``"drop"`` (remove those splats).
        margin: Inside margin as a fraction of the cage's bounding-box diagonal.
        max_anisotropy: Needle guard (≥ 1): bound the growth of each splat's max/min scale ratio over its rest
            ratio to this factor, keeping volume and rotation (:func:`clamp_anisotropy`); None (default) off.
        mode: Cage map mode (``"auto"``, ``"dense"``, ``"recompute"``; see :class:`CageMap`).
        memory_budget_bytes: Budget for dense coordinate tables in ``"auto"`` mode (None: see :class:`CageMap`).
        device: Warp device for the computation; None means Warp's default device.

    Returns:
        (deformed splats, :class:`DeformReport`). With ``outside="drop"`` the splats are the subset
        ``report.binding.kept_index`` of the input, in input order.

    Raises:
        CageError: malformed cage or deformed vertices, splats outside with ``outside="error"``, or most of
            the splats outside with the default policy (naming the cage's file).
        SplatDataError: invalid splats or ``max_anisotropy``.
    """
    splats.validate()
    _check_max_anisotropy(max_anisotropy)
    cage_map = CageMap(
        splats.means,
        cage,
        kind=kind,
        outside=outside,
        margin=margin,
        mode=mode,
        memory_budget_bytes=memory_budget_bytes,
        device=device,
        weights=splats.opacities,
    )
    out, report = deform_with_map(splats, cage_map, deformed_vertices, max_anisotropy=max_anisotropy)
    vertices = deformed_vertices.numpy() if isinstance(deformed_vertices, wp.array) else deformed_vertices
    tangle = tangle_summary(
        cage.vertices,
        cage.faces,
        np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
        num_inverted=report.num_inverted,
        num_splats=len(out),
    )
    if tangle is not None:
        warnings.warn(WarpcageWarning(tangle, path=getattr(cage, "source_path", None)), stacklevel=2)
    return out, report


def _check_max_anisotropy(max_anisotropy: float | None) -> None:
    if max_anisotropy is not None and not (
        isinstance(max_anisotropy, (int, float)) and math.isfinite(max_anisotropy) and max_anisotropy >= 1.0
    ):
        raise SplatDataError(f"max_anisotropy must be a finite number ≥ 1 or None, got {max_anisotropy!r}")


def deform_with_map(
    splats: GaussianSplats, cage_map: CageMap, deformed_vertices: np.ndarray, *, max_anisotropy: float | None = None
) -> tuple[GaussianSplats, DeformReport]:
    """:func:`deform` with a prebuilt :class:`CageMap`, for many deformed cages of one rest scene (animation).

    Emits no tangle warning (a caller deforming many frames checks its cages once).

    Args:
        splats: The rest splats whose centres ``cage_map`` was built on (same count and order).
        cage_map: The map of those centres to the rest cage (kind, outside policy and mode are its own).
        deformed_vertices: Deformed cage vertices, world space, shape (V, 3) (numpy or Warp vec3 (V,)).
        max_anisotropy: Needle guard, as in :func:`deform`.

    Returns:
        (deformed splats, :class:`DeformReport`); with ``outside="drop"`` the subset ``kept_index``.
    """
    _check_max_anisotropy(max_anisotropy)
    if len(splats) != cage_map.report.num_points:
        raise SplatDataError(
            f"the cage map was built on {cage_map.report.num_points} points but {len(splats)} splats were given"
        )
    kept = cage_map.report.kept_index
    rest = splats if len(kept) == len(splats) else splats.subset(kept)
    dev = cage_map.device

    means, jacobians = cage_map.apply(deformed_vertices)
    sh = rest.sh
    if rest.sh_degree > 0 and len(rest):
        rotations = polar_rotations(jacobians)
        sh = rotate_sh(wp.array(rest.sh, dtype=wp.vec3, device=dev), rotations).numpy()
    quats, log_scales, inverted = factor_linear_maps(rest.quats, rest.log_scales, jacobians.numpy().reshape(-1, 3, 3))
    num_clamped = 0
    if max_anisotropy is not None and len(rest):
        log_scales, clamped = clamp_anisotropy(log_scales, rest.log_scales, max_anisotropy)
        num_clamped = int(clamped.sum())
    out = GaussianSplats(
        means.numpy().reshape(-1, 3),
        quats,
        log_scales,
        rest.opacity_logits.copy(),
        sh.copy() if sh is rest.sh else sh,
        {k: v.copy() for k, v in rest.extra.items()},
    )
    report = DeformReport(
        binding=cage_map.report,
        kind=cage_map.kind,
        mode=cage_map.mode,
        max_anisotropy=max_anisotropy,
        num_anisotropy_clamped=num_clamped,
        num_needles=int(needle_mask(rest.log_scales, out.log_scales).sum()),
        num_inverted=int(inverted.sum()),
    )
    return out, report
