"""The silhouette proxy: a few splats that keep the sketch view's silhouette, to optimise the cage against.

The cage, not the splats, is the unknown of the optimisation: its loss reads only the coverage of one view. A
proxy is the subset of the bound splats that makes that coverage, chosen once from one render of the rest
pose from the sketch camera:

* each splat's score is opacity × projected area (pixels², π·sqrt(det Σ2D)) × sqrt(its blending weight
  Σ_p α_i T_i in that render) — occluded and off-screen splats score 0 and are never chosen;
* the ``min_splats`` best splats are kept; then, while the proxy's rest silhouette (coverage > 0.5) matches
  the full one with IoU < ``min_iou``, the best-scoring splats not kept yet whose centre falls where the
  proxy misses coverage (grown by a pixel) are added, an eighth more each round (at least ``min_splats / 4``);
* at each size the kept splats are inflated by one common factor s (Σ·s², the best IoU over s in 1–2.5, refined)
  to cover what the dropped ones covered.

The proxy is a :class:`~warpcage.rig.CageRig` of its own over the same rest cage (its own small cage map,
the parent's Poisson factorisation); :class:`~warpcage.optimize.Deformer` iterates on it and applies the
final cage once to every splat of the parent rig, so the reported IoU is that of all splats.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .camera import Camera
from .errors import WarpcageError
from .rendering import Rasterizer
from .rig import CageRig
from .sketch import silhouette_iou

__all__ = ["DEFAULT_MIN_IOU", "DEFAULT_MIN_SPLATS", "SilhouetteProxy", "silhouette_proxy"]

#: Rest-silhouette IoU (proxy against all splats, threshold 0.5) a proxy must reach.
DEFAULT_MIN_IOU = 0.985
#: Smallest proxy tried; scenes with fewer bound splats than twice this are not worth a proxy.
DEFAULT_MIN_SPLATS = 4096
#: The common inflation factors of the kept splats' standard deviations tried first (geometric, 1 to 2.5); the best
#: is then refined by :data:`INFLATION_REFINEMENT` on either side.
INFLATION_FACTORS = tuple(float(f) for f in np.geomspace(1.0, 2.5, 9))
#: Relative steps of the refinement around the best coarse factor.
INFLATION_REFINEMENT = (0.94, 0.97, 1.03, 1.06)


@dataclasses.dataclass(frozen=True)
class SilhouetteProxy:
    """A proxy of a rig for one view (see the module docstring).

    Attributes:
        parent: The rig the proxy stands for.
        camera: The view whose silhouette it keeps.
        rig: The proxy :class:`~warpcage.rig.CageRig` (the kept splats, inflated), same cage and device.
        index: Indices of the kept splats into the parent's ``bound_splats``, increasing, shape (K,).
        inflation: The common factor applied to the kept splats' standard deviations (Σ·s²).
        rest_iou: IoU of the proxy's rest silhouette against the full one (coverage > 0.5).
    """

    parent: CageRig
    camera: Camera
    rig: CageRig
    index: np.ndarray
    inflation: float
    rest_iou: float

    @property
    def num_splats(self) -> int:
        """Splats in the proxy."""
        return int(len(self.index))


def _scaled_covariances(covariances: np.ndarray, factor: float, device: wp.Device) -> wp.array:
    return wp.array((covariances * factor**2).astype(np.float32), dtype=wp.mat33, device=device)


def _dilate(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one pixel in the 8-neighbourhood."""
    grown = mask.copy()
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    rows = grown.copy()
    grown[:, 1:] |= rows[:, :-1]
    grown[:, :-1] |= rows[:, 1:]
    return grown


def _calibrate(
    rig: CageRig,
    camera: Camera,
    rasterizer: Rasterizer,
    index: np.ndarray,
    covariances: np.ndarray,
    full_alpha: np.ndarray,
) -> tuple[float, float, np.ndarray]:
    """(best IoU, its inflation factor, its coverage) of the splats ``index`` over :data:`INFLATION_FACTORS`,
    refined by :data:`INFLATION_REFINEMENT` around the best."""
    splats = rig.bound_splats
    means = wp.array(splats.means[index], dtype=wp.vec3, device=rig.device)
    opacities = wp.array(splats.opacities[index], dtype=wp.float32, device=rig.device)
    sh = wp.array(splats.sh[index, :1], dtype=wp.vec3, device=rig.device)
    best: tuple[float, float, np.ndarray] = (-1.0, 1.0, full_alpha)

    def trial(factor: float) -> None:
        nonlocal best
        alpha = rasterizer(
            means,
            _scaled_covariances(covariances[index], factor, rig.device),
            opacities,
            sh,
            camera,
            sh_degree=0,
            alpha_only=True,
        ).alpha.numpy()
        iou = silhouette_iou(alpha, full_alpha)
        if iou > best[0]:
            best = (iou, factor, alpha.copy())

    for factor in INFLATION_FACTORS:
        trial(factor)
    coarse = best[1]
    for step in INFLATION_REFINEMENT:
        if coarse * step >= 1.0:
            trial(coarse * step)
    return best


def silhouette_proxy(
    rig: CageRig,
    camera: Camera,
    *,
    min_iou: float = DEFAULT_MIN_IOU,
    min_splats: int = DEFAULT_MIN_SPLATS,
    max_splats: int | None = None,
) -> SilhouetteProxy | None:
    """Choose the proxy of ``rig`` for ``camera``'s silhouette, or None when none is smaller than half the
    rig (too few splats, or no subset up to ``max_splats`` reaches ``min_iou``): then use the rig itself.

    Args:
        rig: The full rig (its rest pose is rendered once from ``camera``).
        camera: The sketch view, at the sketch resolution.
        min_iou: Rest-silhouette IoU the proxy must reach, in (0, 1].
        min_splats: First proxy size tried (grown by an eighth, at least ``min_splats / 4``, until ``min_iou``
            is reached).
        max_splats: Largest proxy size tried (default: half the rig's bound splats).

    Returns:
        The :class:`SilhouetteProxy`, or None.
    """
    if not 0.0 < min_iou <= 1.0:
        raise WarpcageError(f"min_iou must be in (0, 1], got {min_iou}")
    if min_splats < 1:
        raise WarpcageError(f"min_splats must be positive, got {min_splats}")
    n = len(rig.rest)
    limit = n // 2 if max_splats is None else min(int(max_splats), n // 2)
    if limit < min_splats:
        return None

    rasterizer = Rasterizer()
    rest = rig.render(camera, rasterizer=rasterizer)
    full_alpha = rest.alpha.numpy().copy()  # on the CPU a view of buffers rendered into again
    if not np.any(full_alpha > 0.5):
        return None  # nothing of the scene is seen: nothing to keep
    weights = rasterizer.blending_weights().numpy()
    conics = rest.conics.numpy().copy()
    visible = rest.tile_counts.numpy() > 0  # before the next render
    det_conic = conics[:, 0] * conics[:, 2] - conics[:, 1] ** 2
    area = np.zeros(n)
    area[visible] = np.pi / np.sqrt(np.maximum(det_conic[visible], 1e-30))  # π·sqrt(det Σ2D)
    score = rig.bound_splats.opacities.astype(np.float64) * area * np.sqrt(np.maximum(weights, 0.0))
    order = np.argsort(-score, kind="stable")
    order = order[score[order] > 0.0]

    covariances = rig.bound_splats.covariances()
    pixel = np.floor(rest.means2d.numpy()).astype(np.int64)  # the pixel under each projected centre
    height, width = full_alpha.shape
    np.clip(pixel[:, 0], 0, width - 1, out=pixel[:, 0])
    np.clip(pixel[:, 1], 0, height - 1, out=pixel[:, 1])
    inside = full_alpha > 0.5
    chosen = np.zeros(n, dtype=bool)
    chosen[order[: min(min_splats, limit)]] = True
    batch = max(min_splats // 4, 1)
    while True:
        index = np.flatnonzero(chosen)
        best_iou, best_factor, best_alpha = _calibrate(rig, camera, rasterizer, index, covariances, full_alpha)
        if best_iou >= min_iou:
            break
        room = limit - len(index)
        if room <= 0:
            return None
        # next: the best-scoring splats not chosen yet whose centre falls where the proxy misses coverage
        missing = _dilate(inside & (best_alpha <= 0.5))
        candidates = order[~chosen[order]]
        if not len(candidates):
            return None
        hits = candidates[missing[pixel[candidates, 1], pixel[candidates, 0]]]
        grow = min(max(batch, len(index) // 8), room)  # at least an eighth more each round
        added = hits[:grow] if len(hits) else candidates[:grow]
        chosen[added] = True

    kept = rig.bound_splats.subset(index)
    kept = dataclasses.replace(kept, log_scales=kept.log_scales + np.float32(np.log(best_factor)))
    proxy_rig = CageRig(
        kept,
        rig.cage,
        kind=rig.kind,  # type: ignore[arg-type]  # a CoordinateKind
        # the parent applied its policy already: only "static" must hold the same splats still
        outside="static" if rig.report.policy == "static" else "rigid",
        margin=rig.margin,
        band=rig.band,
        device=rig.device,
        poisson=rig.poisson,
    )
    return SilhouetteProxy(
        parent=rig,
        camera=camera,
        rig=proxy_rig,
        index=index,
        inflation=float(best_factor),
        rest_iou=float(best_iou),
    )
