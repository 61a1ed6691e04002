"""One call that prepares a Deformer's guidance: the target silhouette and the SDS loss term (paper Fig. 2).

    rest rendering of the sketch view (white) ─ReferenceGenerator(sketch)─▶ reference image, target silhouette
    reference image + sketch camera ─ScoreDistillation─▶ SDSLoss  (Deformer(rig, camera, target, loss_terms=[...]))

This is what ``warpcage deform --reference-model DIR --sds-model DIR --sds-views N --sds-weight W`` runs.
"""

from __future__ import annotations

import dataclasses
import os
from typing import cast

import numpy as np

from ..camera import Camera
from ..errors import SketchError
from ..rig import CageRig
from .reference import ReferenceGenerator, ReferenceResult
from .sds import ScoreDistillation, SDSLoss

__all__ = ["GuidanceSetup", "prepare_guidance"]


@dataclasses.dataclass
class GuidanceSetup:
    """What :func:`prepare_guidance` built.

    Attributes:
        target: Target silhouette for the Deformer, (H, W) float32 in [0, 1] (the sketch without a reference
            model).
        reference: The reference-generation result (``generated`` False without a reference model).
        sds_loss: The :class:`SDSLoss` term (a :class:`warpcage.optimize.LossTerm`), or None without an SDS
            model.
        messages: One line per step taken, for the user.
    """

    target: np.ndarray
    reference: ReferenceResult
    sds_loss: SDSLoss | None
    messages: list[str]


def prepare_guidance(
    rig: CageRig,
    camera: Camera,
    sketch: np.ndarray,
    *,
    reference_model: str | os.PathLike | None = None,
    sds_model: str | os.PathLike | None = None,
    sds_views: int = 4,
    sds_weight: float = 10000.0,
    iterations: int = 2000,
    seed: int = 0,
) -> GuidanceSetup:
    """Build the target silhouette and the score-distillation loss term of a sketch-guided deformation.

    Args:
        rig: The splats bound to their rest cage (rendered from the sketch view on the rig's device); the rest
            cage's bounding-box centre is the SDS orbit centre.
        camera: The sketch view.
        sketch: The user's silhouette at the camera's resolution, (H, W) float in [0, 1].
        reference_model: ``controlnet_img2img`` model directory, or None (the sketch is the target).
        sds_model: ``zero123`` model directory, or None (no SDS term).
        sds_views: Random SDS views per iteration (paper: 4).
        sds_weight: Weight of the SDS term (the Deformer's silhouette weight is 10000 × a per-pixel mean).
        iterations: Planned optimisation length (for annealed timestep schedules).
        seed: Seeds the reference generation, the SDS noise/timesteps and the SDS cameras.

    Returns:
        :class:`GuidanceSetup`; pass ``target`` and ``loss_terms=[sds_loss]`` to :class:`warpcage.optimize.Deformer`.

    Raises:
        SketchError: the generated reference image has no foreground.
        ModelError: a model directory is invalid.
    """
    messages = []
    needs_render = reference_model is not None or sds_model is not None
    rest = rig.render(camera, background=(1.0, 1.0, 1.0)).numpy(depth=False).rgb if needs_render else None
    if reference_model is not None:
        reference = ReferenceGenerator(reference_model, seed=seed).generate(cast(np.ndarray, rest), sketch)  # rendered
        if reference.silhouette.max() < 0.5:
            raise SketchError(f"the reference image has no foreground ({reference.message})")
    else:
        image = rest if rest is not None else np.ones(np.shape(sketch) + (3,), np.float32)
        reference = ReferenceGenerator().generate(image, sketch)
    messages.append(reference.message)
    sds_loss = None
    if sds_model is not None:
        vertices = rig.rest_vertices
        center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        sd = ScoreDistillation(
            sds_model,
            reference_image=reference.image,
            reference_camera=camera,
            center=center,
            views_per_iteration=sds_views,
            total_iterations=iterations,
            seed=seed,
        )
        sds_loss = SDSLoss(sd, weight=sds_weight, seed=seed)
        messages.append(
            f"score distillation with {sd.manifest.directory.name}: {sds_views} views per iteration "
            f"at {sds_loss.image_size[1]}x{sds_loss.image_size[0]}, weight {sds_weight:g}"
        )
    return GuidanceSetup(reference.silhouette, reference, sds_loss, messages)
