"""Diffusion guidance through onnxruntime (forward passes only): ControlNet reference images and Zero123 SDS.

* :class:`ReferenceGenerator` (paper §3.4): the sketch view's rendering → ControlNet img2img conditioned on the
  sketched silhouette → reference image and its foreground, the target silhouette. :func:`reference_target`
  is the one-call form; with no model the sketch is the target. :func:`prepare_guidance` builds a Deformer's
  target and SDS loss term in one call (what ``warpcage deform --reference-model/--sds-model`` runs).
* :class:`ScoreDistillation` (paper §3.3): Zero123 targets for renderings of random views (one-step x̂0 or
  a multi-step refined target), and :class:`SDSLoss`, a :class:`warpcage.optimize.LossTerm` of
  :class:`warpcage.optimize.Deformer` that renders the views, computes the targets and adds
  ½ · w(t) · mean ‖render − sg(target)‖² on the tape.
* Models live in a directory with a ``manifest.json`` (:mod:`.manifest`, ``docs/GUIDANCE.md``); loading checks
  every ONNX graph's signature (:func:`load_models`). :mod:`.schedule` holds the numpy noise schedules and
  sampler steps; :mod:`.oracle` writes tiny exact stand-in models (needs ``onnx``).
"""

from .manifest import ModelManifest, load_manifest
from .models import GuidanceModels, default_providers, describe_graph, load_models
from .pipeline import GuidanceSetup, prepare_guidance
from .reference import PromptEmbeddings, ReferenceGenerator, ReferenceResult, reference_target
from .schedule import NoiseSchedule
from .sds import ScoreDistillation, SDSLoss, camera_pose

__all__ = [
    "GuidanceModels",
    "GuidanceSetup",
    "ModelManifest",
    "NoiseSchedule",
    "PromptEmbeddings",
    "ReferenceGenerator",
    "ReferenceResult",
    "SDSLoss",
    "ScoreDistillation",
    "camera_pose",
    "default_providers",
    "describe_graph",
    "load_manifest",
    "load_models",
    "prepare_guidance",
    "reference_target",
]
