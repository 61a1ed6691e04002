"""Sketch-conditioned reference images (paper §3.4, Fig. 2 B→D): ControlNet img2img through onnxruntime.

The rendering of the sketch view I_vp is encoded by the VAE, noised to the img2img strength, denoised by DDIM
with classifier-free guidance while a ControlNet sees the user's silhouette S_vp, and decoded to I^CN_vp.
Its foreground (decoder alpha, else the distance from the background colour: see
:func:`warpcage.guidance.images.foreground_mask`) is the target silhouette of the silhouette loss.

Without a model directory the generator is a pass-through: the rendering is the reference image and the
sketch itself is the target silhouette (``ReferenceResult.generated`` is False and ``message`` says so).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Sequence

import numpy as np

from ..errors import ModelError, SketchError, WarpcageError
from .images import check_mask, check_rgb, control_image, foreground_mask, resize_image, resize_mask
from .manifest import ControlNetConditioning
from .models import GuidanceModels, load_models
from .schedule import classifier_free_guidance, ddim_step, x0_and_epsilon

__all__ = ["PromptEmbeddings", "ReferenceGenerator", "ReferenceResult", "reference_target"]


@dataclasses.dataclass(frozen=True)
class PromptEmbeddings:
    """Text conditioning of an SD / SDXL UNet (diffusers' ``encode_prompt`` outputs).

    Attributes:
        hidden: Per-token embeddings ``prompt_embeds``, shape (1, L, D), float32.
        pooled: Pooled embedding ``pooled_prompt_embeds`` (SDXL ``text_embeds``), shape (1, P), or None.
        negative_hidden: ``negative_prompt_embeds`` (1, L, D), or None for zeros (SDXL's empty negative prompt).
        negative_pooled: ``negative_pooled_prompt_embeds`` (1, P), or None for zeros.
    """

    hidden: np.ndarray
    pooled: np.ndarray | None = None
    negative_hidden: np.ndarray | None = None
    negative_pooled: np.ndarray | None = None

    def __post_init__(self) -> None:
        hidden = np.asarray(self.hidden, dtype=np.float32)
        if hidden.ndim == 2:
            hidden = hidden[None]
        if hidden.ndim != 3 or hidden.shape[0] != 1 or not np.all(np.isfinite(hidden)):
            raise ModelError(f"prompt embeddings must be finite, shape (1, L, D), got {hidden.shape}")
        object.__setattr__(self, "hidden", hidden)
        for name, like in (("pooled", None), ("negative_hidden", hidden.shape), ("negative_pooled", None)):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float32)
            if name.endswith("pooled") and value.ndim == 1:
                value = value[None]
            if like is not None and value.reshape((1,) + value.shape[-2:]).shape != like:
                raise ModelError(f"{name} has shape {value.shape}, expected {like}")
            if not np.all(np.isfinite(value)):
                raise ModelError(f"{name} has non-finite values")
            object.__setattr__(self, name, value.reshape(like) if like is not None else value)
        if (
            self.negative_pooled is not None
            and self.pooled is not None
            and self.negative_pooled.shape != self.pooled.shape
        ):
            raise ModelError(f"negative_pooled has shape {self.negative_pooled.shape}, pooled {self.pooled.shape}")

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PromptEmbeddings":
        """Read an ``.npz`` with ``prompt_embeds`` and optionally ``pooled_prompt_embeds``,
        ``negative_prompt_embeds``, ``negative_pooled_prompt_embeds`` (diffusers' names)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError) as exc:
            raise ModelError(f"cannot read prompt embeddings: {exc}", path=path) from None
        if "prompt_embeds" not in arrays:
            raise ModelError(f"prompt embeddings file has no 'prompt_embeds' (keys: {sorted(arrays)})", path=path)
        try:
            return cls(
                arrays["prompt_embeds"],
                arrays.get("pooled_prompt_embeds"),
                arrays.get("negative_prompt_embeds"),
                arrays.get("negative_pooled_prompt_embeds"),
            )
        except ModelError as exc:
            raise ModelError(exc.reason, path=path) from None

    def batch(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(hidden, pooled) stacked as [unconditional, conditional], shapes (2, L, D) and (2, P) or None."""
        negative = self.negative_hidden if self.negative_hidden is not None else np.zeros_like(self.hidden)
        hidden = np.concatenate([negative, self.hidden], axis=0)
        if self.pooled is None:
            return hidden, None
        negative_pooled = self.negative_pooled if self.negative_pooled is not None else np.zeros_like(self.pooled)
        return hidden, np.concatenate([negative_pooled, self.pooled], axis=0)


@dataclasses.dataclass(frozen=True)
class ReferenceResult:
    """Output of :meth:`ReferenceGenerator.generate`, at the camera's resolution.

    Attributes:
        image: Reference image I^CN, (H, W, 3) float32 in [0, 1] (the rendering itself when not generated).
        foreground: Foreground of ``image``, (H, W) float32 in [0, 1].
        silhouette: Target silhouette for the silhouette loss, (H, W) float32 in [0, 1].
        generated: True when a model produced ``image``; False for the pass-through (sketch as target).
        message: One line saying what was done.
    """

    image: np.ndarray
    foreground: np.ndarray
    silhouette: np.ndarray
    generated: bool
    message: str


class ReferenceGenerator:
    """ControlNet img2img of the sketch view's rendering, conditioned on the sketched silhouette.

    Args:
        model_dir: A ``controlnet_img2img`` model directory (see :mod:`warpcage.guidance.manifest`), or None
            for the pass-through.
        steps: DDIM inference steps of a full (strength 1) run.
        strength: img2img strength in [0, 1]: the run starts at the last ⌊steps·strength⌋ timesteps.
        guidance_scale: Classifier-free guidance scale (1 disables the unconditional branch).
        controlnet_scale: ControlNet conditioning scale (fed as ``conditioning_scale`` when the graph has that
            input; a separate ControlNet without it has its residuals multiplied on the host).
        eta: DDIM η (0: deterministic apart from the img2img noise).
        seed: Seed of the img2img noise; the same seed gives the same image.
        providers: onnxruntime execution providers (default: CUDA when available, else CPU).
        models: Already loaded :class:`GuidanceModels` (instead of ``model_dir``).
    """

    def __init__(
        self,
        model_dir: str | os.PathLike | None = None,
        *,
        steps: int = 30,
        strength: float = 0.75,
        guidance_scale: float = 7.5,
        controlnet_scale: float = 1.0,
        eta: float = 0.0,
        seed: int = 0,
        providers: Sequence[str] | None = None,
        models: GuidanceModels | None = None,
    ):
        if models is None and model_dir is not None:
            models = load_models(model_dir, providers=providers)
        if models is not None and models.manifest.kind != "controlnet_img2img":
            raise ModelError(
                f"a reference model must be of kind 'controlnet_img2img', this one is {models.manifest.kind!r}",
                path=models.manifest.path,
            )
        if steps < 1:
            raise WarpcageError(f"steps must be >= 1, got {steps}")
        if not 0.0 <= strength <= 1.0:
            raise WarpcageError(f"strength must be in [0, 1], got {strength}")
        self.models = models
        self.steps, self.strength, self.eta, self.seed = int(steps), float(strength), float(eta), int(seed)
        self.guidance_scale, self.controlnet_scale = float(guidance_scale), float(controlnet_scale)

    @property
    def available(self) -> bool:
        """True when a model is loaded (False: :meth:`generate` passes the sketch through)."""
        return self.models is not None

    def _loaded(self) -> GuidanceModels:
        """The loaded models (callers check :attr:`available` first)."""
        if self.models is None:
            raise ModelError("no reference model is loaded")
        return self.models

    # ------------------------------------------------------------------------------------------ prompts
    def prompt_embeddings(self, given: PromptEmbeddings | None = None) -> PromptEmbeddings:
        """The text conditioning: ``given``, else the manifest's embeddings file, else its text-encoder graphs
        run on the manifest's token ids."""
        if given is not None:
            return given
        manifest = self._loaded().manifest
        cond: ControlNetConditioning = manifest.conditioning  # type: ignore[assignment]
        if cond.text_embeddings is not None:
            return PromptEmbeddings.load(cond.text_embeddings)
        if cond.text_encoders:
            hidden, pooled = self._encode_text(cond, cond.prompt_token_ids)
            negative = self._encode_text(cond, cond.negative_token_ids) if cond.negative_token_ids else (None, None)
            return PromptEmbeddings(hidden, pooled, negative[0], negative[1])
        raise ModelError(
            "the model has no prompt embeddings file or text encoder: pass prompt_embeddings", path=manifest.path
        )

    def _encode_text(self, cond: ControlNetConditioning, token_ids) -> tuple[np.ndarray, np.ndarray | None]:
        ids = np.asarray(token_ids, dtype=np.int64)
        hidden, pooled = [], None
        for encoder in cond.text_encoders:
            names = [encoder.hidden_output] + ([encoder.pooled_output] if encoder.pooled_output else [])
            out = self._loaded().run(encoder.graph, {"input_ids": ids}, names)
            hidden.append(out[encoder.hidden_output])
            if encoder.pooled_output:
                pooled = out[encoder.pooled_output]
        return np.concatenate(hidden, axis=-1), pooled

    # ------------------------------------------------------------------------------------------ generate
    def generate(
        self, rendering: np.ndarray, sketch: np.ndarray, prompt_embeddings: PromptEmbeddings | None = None
    ) -> ReferenceResult:
        """Produce the reference image and the target silhouette.

        Args:
            rendering: The sketch view rendered on a white background, (H, W, 3) float in [0, 1] (RGBA is
                composited over white).
            sketch: The user's silhouette S_vp, (H, W) float in [0, 1] (``warpcage.sketch.load_sketch``).
            prompt_embeddings: Text conditioning (default: from the model directory).

        Returns:
            :class:`ReferenceResult` at (H, W). Inputs are resampled to the model resolution and results back.
        """
        image = check_rgb(rendering, "rendering")
        mask = check_mask(sketch, "sketch", image.shape[:2])
        if self.models is None:
            return ReferenceResult(
                image.copy(), mask.copy(), mask.copy(), False, "no reference model: the sketch is the target silhouette"
            )
        models = self.models
        manifest = models.manifest
        cond: ControlNetConditioning = manifest.conditioning  # type: ignore[assignment]
        size = manifest.resolution
        control = control_image(resize_mask(mask, size), cond.control_image)
        prompt = self.prompt_embeddings(prompt_embeddings)
        hidden, pooled = prompt.batch()
        use_cfg = self.guidance_scale != 1.0
        if not use_cfg:
            hidden, pooled = hidden[1:], None if pooled is None else pooled[1:]
        batch = hidden.shape[0]
        extra = self._extra_inputs(control, pooled, batch)

        schedule = manifest.schedule
        rng = np.random.default_rng(self.seed)
        z = models.encode(resize_image(image, size)[None]).astype(np.float64)
        timesteps = schedule.img2img_timesteps(self.steps, self.strength)
        if len(timesteps):
            z = schedule.add_noise(z, rng.standard_normal(z.shape), timesteps[:1])
        for t in timesteps:
            t_batch = np.full(batch, t, dtype=np.int64)
            z_in = np.repeat(z, batch, axis=0).astype(np.float32)
            inputs = dict(extra)
            if cond.controlnet == "separate":
                inputs.update(self._controlnet_residuals(z_in, t_batch, hidden, extra))
            prediction = models.unet(
                z_in, t_batch, hidden, **{k: v for k, v in inputs.items() if k in manifest.graphs["unet"].inputs}
            )
            if use_cfg:
                prediction = classifier_free_guidance(prediction[:1], prediction[1:], self.guidance_scale)
            alpha_bar = schedule.alpha_bar(np.array([t]))
            x0, eps = x0_and_epsilon(prediction, z, alpha_bar, manifest.prediction_type)
            previous = schedule.alpha_bar(np.array([schedule.previous_timestep(t, self.steps)]))
            z = ddim_step(
                x0, eps, alpha_bar, previous, eta=self.eta, noise=rng.standard_normal(z.shape) if self.eta > 0 else None
            )
        rgb, alpha = models.decode(z.astype(np.float32))
        foreground = foreground_mask(rgb[0], alpha=None if alpha is None else alpha[0])
        h, w = mask.shape
        result_image = np.clip(resize_image(rgb[0], (h, w)), 0.0, 1.0)
        silhouette = resize_mask(foreground, (h, w))
        message = (
            f"reference image generated with {manifest.directory.name} ({len(timesteps)} DDIM steps, "
            f"strength {self.strength}, guidance {self.guidance_scale})"
        )
        return ReferenceResult(result_image, silhouette.copy(), silhouette, True, message)

    def _extra_inputs(self, control: np.ndarray, pooled: np.ndarray | None, batch: int) -> dict[str, np.ndarray]:
        """ControlNet image, conditioning scale and SDXL added conditions for every graph that takes them."""
        manifest = self._loaded().manifest
        wanted = set(manifest.graphs["unet"].inputs)
        if "controlnet" in manifest.graphs:
            wanted |= set(manifest.graphs["controlnet"].inputs)
        h, w = manifest.resolution
        extra: dict[str, np.ndarray] = {}
        if "controlnet_cond" in wanted:
            extra["controlnet_cond"] = np.repeat(np.transpose(control, (2, 0, 1))[None], batch, axis=0)
        if "text_embeds" in wanted:
            if pooled is None:
                raise ModelError(
                    "the unet takes text_embeds (SDXL) but the prompt has no pooled embedding", path=manifest.path
                )
            extra["text_embeds"] = pooled
        if "time_ids" in wanted:  # SDXL micro-conditioning: original size, crop (0, 0), target size
            extra["time_ids"] = np.tile(np.array([[h, w, 0, 0, h, w]], dtype=np.float32), (batch, 1))
        for role in ("unet", "controlnet"):
            spec = manifest.graphs.get(role)
            if spec is not None and "conditioning_scale" in spec.inputs:
                shape = spec.inputs["conditioning_scale"].shape
                extra["conditioning_scale"] = np.full(
                    tuple(d if isinstance(d, int) else 1 for d in shape), self.controlnet_scale, dtype=np.float32
                )
        return extra

    def _controlnet_residuals(
        self, z: np.ndarray, t: np.ndarray, hidden: np.ndarray, extra: dict[str, np.ndarray]
    ) -> dict[str, np.ndarray]:
        models = self._loaded()
        spec = models.manifest.graphs["controlnet"]
        residuals = models.controlnet(z, t, hidden, **{k: v for k, v in extra.items() if k in spec.inputs})
        if "conditioning_scale" not in spec.inputs and self.controlnet_scale != 1.0:
            residuals = {k: v * np.float32(self.controlnet_scale) for k, v in residuals.items()}
        return residuals


def reference_target(
    model_dir: str | os.PathLike | pathlib.Path | None, render: np.ndarray, sketch: np.ndarray, **options
) -> np.ndarray:
    """The Deformer's target silhouette from a reference model (or the sketch itself without one).

    Args:
        model_dir: ``controlnet_img2img`` model directory, or None (the sketch is returned).
        render: The sketch view of the rest scene on a white background, (H, W, 3) float in [0, 1].
        sketch: The user's silhouette, (H, W) float in [0, 1].
        **options: Keyword arguments of :class:`ReferenceGenerator` (steps, strength, seed, ...).

    Returns:
        Target silhouette (H, W) float32 in [0, 1], for ``Deformer(..., target=...)``.

    Raises:
        SketchError: the generated image has no foreground (nothing above 0.5).
    """
    result = ReferenceGenerator(model_dir, **options).generate(render, sketch)
    if result.silhouette.max() < 0.5:
        raise SketchError(
            f"the reference image has no foreground ({result.message}); check the model's "
            "control_image style and the white background of the rendering"
        )
    return result.silhouette
