"""Deforming Gaussian splats with a cage: μ' = f(μ), Σ' = J Σ Jᵀ, SH rotated by the rotation part of J.

Letters: N splats, V cage vertices, F cage faces, K = (d + 1)² SH coefficients per channel.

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

import numpy as np
import warp as wp

from warpcage.kernels import deform as deform_kernels
from warpcage.kernels import sh_rotation as sh_kernels

from .coordinates import (
    DEFAULT_MARGIN,
    CageBindingReport,
    CageMap,
    CoordinateKind,
    MapMode,
    OutsidePolicy,
)
from .errors import SplatDataError
from .sh import sh_basis
from .splats import GaussianSplats
from .types import CageLike, Devicelike

__all__ = [
    "SH_SAMPLE_DIRECTIONS",
    "DeformReport",
    "deform",
    "deform_covariances",
    "deform_with_map",
    "polar_rotations",
    "rotate_sh",
    "sh_band_solve_table",
]

#: Fixed unit directions at which band l ≤ 3 of a rotated SH function is matched (condition number of every
#: band's basis matrix ≤ 2.2; found by a seeded random search).
SH_SAMPLE_DIRECTIONS = np.array([
    [0.933885, 0.113732, -0.339005],
    [0.655863, 0.723747, 0.214556],
    [0.821234, 0.083632, 0.564429],
    [0.336986, -0.565092, 0.753068],
    [-0.500193, 0.431301, 0.750857],
    [-0.294741, -0.135358, 0.945942],
    [0.177511, -0.957179, -0.228686],
])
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
    return (wp.array(SH_SAMPLE_DIRECTIONS.astype(np.float32), dtype=wp.vec3, device=device_alias),
            wp.array(sh_band_solve_table(), dtype=float, device=device_alias))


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
        raise SplatDataError(f"covariances and jacobians must be mat33 arrays of one shape (N,), got "
                             f"{covariances.shape} and {jacobians.shape}")
    if out is None:
        out = wp.zeros(covariances.shape, dtype=wp.mat33, device=covariances.device,
                       requires_grad=covariances.requires_grad or jacobians.requires_grad)
    wp.launch(deform_kernels.deform_covariances_kernel, dim=covariances.shape[0], inputs=[covariances, jacobians],
              outputs=[out], device=covariances.device)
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
    wp.launch(deform_kernels.polar_rotations_kernel, dim=jacobians.shape[0], inputs=[jacobians], outputs=[rotations],
              device=jacobians.device, record_tape=False)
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
    dirs, table = _sh_constants(sh.device.alias)
    wp.launch(sh_kernels.rotate_sh_kernel, dim=sh.shape[0], inputs=[sh, rotations, dirs, table], outputs=[out],
              device=sh.device, record_tape=False)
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
        num_anisotropy_clamped: Splats whose max/min scale ratio was clamped by the guard.
    """

    binding: CageBindingReport
    kind: str
    mode: str
    max_anisotropy: float | None
    num_anisotropy_clamped: int

    def summary(self) -> str:
        """One line for logs and the CLI."""
        guard = ("needle guard off" if self.max_anisotropy is None else
                 f"needle guard ×{self.max_anisotropy:g}: {self.num_anisotropy_clamped} clamped")
        return f"{self.kind}/{self.mode}: {self.binding.summary()}; {guard}"


def _clamp_anisotropy(log_scales: np.ndarray, rest_log_scales: np.ndarray, max_anisotropy: float):
    """Bound each splat's log(max/min scale) by log(max_anisotropy) + its rest value.

    Violating splats have their log-scale deviations from their mean shrunk by a common factor, which keeps
    the volume (product of scales) and the orientation. Returns (log_scales, clamped mask).
    """
    spread = log_scales.max(axis=1) - log_scales.min(axis=1)
    allowed = rest_log_scales.max(axis=1) - rest_log_scales.min(axis=1) + math.log(max_anisotropy)
    clamped = spread > allowed + 1e-6
    if clamped.any():
        mean = log_scales[clamped].mean(axis=1, keepdims=True)
        factor = (allowed[clamped] / spread[clamped])[:, None]
        log_scales = log_scales.copy()
        log_scales[clamped] = mean + (log_scales[clamped] - mean) * factor
    return log_scales, clamped


def deform(splats: GaussianSplats, cage: CageLike, deformed_vertices: np.ndarray, *, kind: CoordinateKind = "green",
           outside: OutsidePolicy = "error", margin: float = DEFAULT_MARGIN, max_anisotropy: float | None = None,
           mode: MapMode = "auto", memory_budget_bytes: int | None = None,
           device: Devicelike = None) -> tuple[GaussianSplats, DeformReport]:
    """Deform splats by a cage: μ' = f(μ), Σ' = J Σ Jᵀ (J at μ), SH bands 1–3 rotated by J's polar rotation.

    Orientation and scales are re-extracted exactly from Σ' (:meth:`GaussianSplats.from_covariances`);
    opacities and extra properties are carried unchanged.

    Args:
        splats: Rest splats (world space), validated first.
        cage: Rest cage, any object with ``vertices`` (V, 3) and ``faces`` (F, 3) (counter-clockwise seen
            from outside) enclosing the splat centres.
        deformed_vertices: Deformed cage vertices, world space, shape (V, 3), same order as the rest cage.
        kind: ``"green"`` (Green coordinates, the paper's choice) or ``"mvc"`` (mean value coordinates).
        outside: Policy for centres outside or within ``margin`` of the cage: ``"error"``, ``"rigid"``
            (follow the nearest cage face rigidly) or ``"drop"`` (remove those splats).
        margin: Inside margin as a fraction of the cage's bounding-box diagonal.
        max_anisotropy: Needle guard: bound the growth of each splat's max/min scale ratio to this factor
            over its rest ratio (≥ 1), preserving volume; None (default) leaves Σ' as is.
        mode: Cage map mode (``"auto"``, ``"dense"``, ``"recompute"``; see :class:`CageMap`).
        memory_budget_bytes: Budget for dense coordinate tables in ``"auto"`` mode (None: see :class:`CageMap`).
        device: Warp device for the computation; None means Warp's default device.

    Returns:
        (deformed splats, :class:`DeformReport`). With ``outside="drop"`` the splats are the subset
        ``report.binding.kept_index`` of the input, in input order.

    Raises:
        CageError: malformed cage or deformed vertices, or splats outside with ``outside="error"``.
        SplatDataError: invalid splats or ``max_anisotropy``.
    """
    splats.validate()
    _check_max_anisotropy(max_anisotropy)
    cage_map = CageMap(splats.means, cage, kind=kind, outside=outside, margin=margin, mode=mode,
                       memory_budget_bytes=memory_budget_bytes, device=device)
    return deform_with_map(splats, cage_map, deformed_vertices, max_anisotropy=max_anisotropy)


def _check_max_anisotropy(max_anisotropy: float | None) -> None:
    if max_anisotropy is not None and not (math.isfinite(max_anisotropy) and max_anisotropy >= 1.0):
        raise SplatDataError(f"max_anisotropy must be a finite number ≥ 1 or None, got {max_anisotropy!r}")


def deform_with_map(splats: GaussianSplats, cage_map: CageMap, deformed_vertices: np.ndarray, *,
                    max_anisotropy: float | None = None) -> tuple[GaussianSplats, DeformReport]:
    """:func:`deform` with a prebuilt :class:`CageMap`, for many deformed cages of one rest scene (animation).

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
        raise SplatDataError(f"the cage map was built on {cage_map.report.num_points} points but "
                             f"{len(splats)} splats were given")
    kept = cage_map.report.kept_index
    rest = splats if len(kept) == len(splats) else splats.subset(kept)
    dev = cage_map.device

    means, jacobians = cage_map.apply(deformed_vertices)
    covariances = wp.array(rest.covariances().astype(np.float32), dtype=wp.mat33, device=dev)
    new_covariances = deform_covariances(covariances, jacobians)
    sh = rest.sh
    if rest.sh_degree > 0 and len(rest):
        rotations = polar_rotations(jacobians)
        sh = rotate_sh(wp.array(rest.sh, dtype=wp.vec3, device=dev), rotations).numpy()

    out = GaussianSplats.from_covariances(means.numpy(), new_covariances.numpy().astype(np.float64),
                                          rest.opacity_logits, sh, rest.extra)
    num_clamped = 0
    if max_anisotropy is not None and len(out):
        log_scales, clamped = _clamp_anisotropy(out.log_scales.astype(np.float64),
                                                rest.log_scales.astype(np.float64), max_anisotropy)
        num_clamped = int(clamped.sum())
        out = dataclasses.replace(out, log_scales=log_scales, extra=dict(out.extra))
    report = DeformReport(binding=cage_map.report, kind=cage_map.kind, mode=cage_map.mode,
                          max_anisotropy=max_anisotropy, num_anisotropy_clamped=num_clamped)
    return out, report
