"""3D-aware score distillation with Zero123 (paper §3.3) as image-space targets, and the Deformer loss term.

onnxruntime runs the models forward only, so the SDS gradient is obtained without differentiating them
(HiFA, Zhu et al. 2023; DreamGaussian stage 2, Tang et al. 2024): with z the VAE latent of a rendering, noise
ε, z_t = α_t z + σ_t ε and ẑ0 the denoiser's clean estimate,

    ε̂ − ε = (α_t/σ_t)(z − ẑ0),   so   w(t)(ε̂ − ε) ∂z/∂x  ∝  ∇_z ½ ‖z − sg(ẑ0)‖².

warpcage decodes ẑ0 to a target image x̂ and adds ½ · w(t) · mean_p ‖x_p − sg(x̂_p)‖² to the loss (image
space, so no VAE Jacobian is needed). ``refine_steps = k > 1`` replaces the one-step ẑ0 by k DDIM steps
from t down to 0 (a multi-step refined target). Zero123 (Liu et al. 2023) is conditioned on the CLIP image
embedding of the reference image and the relative camera [Δpolar (rad), sin Δaz, cos Δaz, Δradius], projected by
``camera_projection``, and on the *unscaled* VAE latent of the reference concatenated to the noisy latent as
extra UNet channels; the unconditional branch gets zeros for both (threestudio / DreamGaussian). It expects
white backgrounds and a 49.1° field of view.

Pose convention (threestudio's): polar = angle from the up axis (90° − elevation), azimuth counter-clockwise
about up, measured in the basis of :meth:`warpcage.Camera.orbit`; ``conditioning.azimuth_sign = −1`` flips it.
"""

from __future__ import annotations

import math
import os
from typing import Literal, Sequence, cast

import numpy as np
import warp as wp

from warpcage.kernels import losses as loss_kernels

from ..camera import Camera
from ..errors import CameraError, ModelError, WarpcageError
from ..image_losses import launch_per_pixel
from ..rendering import Rasterizer
from ..rig import CageRig
from ..splats import DeviceSplats
from .images import check_rgb, resize_image
from .manifest import Zero123Conditioning
from .models import GuidanceModels, load_models
from .schedule import (
    TimestepSchedule,
    annealed_timestep_fraction,
    classifier_free_guidance,
    ddim_step,
    sds_weight,
    x0_and_epsilon,
)

__all__ = ["SDSLoss", "ScoreDistillation", "camera_pose", "orbit_basis"]

WHITE = (1.0, 1.0, 1.0)


def orbit_basis(up: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, a, b): unit up and the in-plane axes of :meth:`Camera.orbit` (azimuth 0 along a, 90° along b = up × a)."""
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) == 0:
        raise CameraError(f"up must be a finite non-zero 3-vector, got {up!r}")
    u = u / np.linalg.norm(u)
    seed = np.eye(3)[int(np.argmin(np.abs(u)))]
    a = seed - u * (seed @ u)
    a /= np.linalg.norm(a)
    return u, a, np.cross(u, a)


def camera_pose(
    camera: Camera, center: Sequence[float] | np.ndarray, up: Sequence[float] | np.ndarray
) -> tuple[float, float, float]:
    """Spherical pose of a camera centre about ``center``: (polar°, azimuth°, radius).

    Polar is the angle between ``up`` and the direction centre → camera (0° above, 90° on the horizon);
    azimuth is atan2(d·b, d·a) in the :func:`orbit_basis` (so ``Camera.orbit(..., start_azimuth_degrees=φ)``
    gives azimuth φ); radius is the distance in world units.
    """
    u, a, b = orbit_basis(up)
    d = camera.position - np.asarray(center, dtype=np.float64)
    radius = float(np.linalg.norm(d))
    if radius < 1e-12:
        raise CameraError("the camera sits on the orbit centre")
    polar = math.degrees(math.acos(float(np.clip(d @ u / radius, -1.0, 1.0))))
    return polar, math.degrees(math.atan2(float(d @ b), float(d @ a))), radius


def _float_pair(values: Sequence[float]) -> tuple[float, float]:
    """A (min, max) range as a tuple of floats."""
    return cast(tuple[float, float], tuple(map(float, values)))


def _world_up_of(camera: Camera) -> np.ndarray:
    """The signed world axis closest to the camera's image-up direction (−y of the OpenCV camera)."""
    image_up = -camera.rotation[1]
    axis = int(np.argmax(np.abs(image_up)))
    up = np.zeros(3)
    up[axis] = math.copysign(1.0, image_up[axis])
    return up


class ScoreDistillation:
    """Zero123 score-distillation targets for renderings of the deformed scene (forward passes only).

    Args:
        model_dir: A ``zero123`` model directory (see :mod:`warpcage.guidance.manifest`); may be None when
            ``models`` is given.
        reference_image: The reference view I^CN (or the rest rendering), (H, W, 3) float in [0, 1] on white
            (RGBA is composited over white).
        reference_camera: The camera of ``reference_image``.
        center: Orbit centre of the relative poses, world space (e.g. the cage's bounding-box centre).
        up: World up direction; None picks the world axis nearest the reference camera's image-up.
        views_per_iteration: Views the :class:`SDSLoss` renders each iteration (paper: 4).
        guidance_scale: Classifier-free guidance scale (1 evaluates only the conditional branch).
        t_range: (min, max) diffusion time as fractions of T (default 0.02–0.98).
        t_schedule: ``"random"`` (uniform in t_range), ``"linear"`` or ``"sqrt"`` annealing from max to min
            over ``total_iterations``.
        total_iterations: Length of the run, for the annealed schedules.
        weighting: ``"sds"`` (w = α_t σ_t, see :func:`~warpcage.guidance.schedule.sds_weight`) or ``"uniform"``.
        refine_steps: 0 or 1: one-step x̂0 target; k > 1: k DDIM steps from t to 0.
        seed: Seeds the timesteps and noise; iteration i uses ``default_rng([seed, i])``, so targets are
            deterministic for a fixed seed.
        providers: onnxruntime execution providers (default: CUDA when available, else CPU).
        models: Already loaded :class:`GuidanceModels` (instead of ``model_dir``).
    """

    def __init__(
        self,
        model_dir: str | os.PathLike | None,
        *,
        reference_image: np.ndarray,
        reference_camera: Camera,
        center: Sequence[float] = (0.0, 0.0, 0.0),
        up: Sequence[float] | None = None,
        views_per_iteration: int = 4,
        guidance_scale: float = 5.0,
        t_range: tuple[float, float] = (0.02, 0.98),
        t_schedule: TimestepSchedule = "random",
        total_iterations: int = 2000,
        weighting: Literal["sds", "uniform"] = "sds",
        refine_steps: int = 0,
        seed: int = 0,
        providers: Sequence[str] | None = None,
        models: GuidanceModels | None = None,
    ):
        if models is None:
            if model_dir is None:
                raise ModelError("ScoreDistillation needs a model directory (or loaded models)")
            models = load_models(model_dir, providers=providers)
        manifest = models.manifest
        if manifest.kind != "zero123":
            raise ModelError(
                f"score distillation needs a 'zero123' model, this one is {manifest.kind!r}", path=manifest.path
            )
        if not isinstance(reference_camera, Camera):
            raise CameraError(f"reference_camera must be a warpcage Camera, got {type(reference_camera).__name__}")
        if views_per_iteration < 1:
            raise WarpcageError(f"views_per_iteration must be >= 1, got {views_per_iteration}")
        if refine_steps < 0:
            raise WarpcageError(f"refine_steps must be >= 0, got {refine_steps}")
        if weighting not in ("sds", "uniform"):
            raise WarpcageError(f"weighting must be 'sds' or 'uniform', got {weighting!r}")
        if t_schedule not in ("random", "linear", "sqrt"):
            raise WarpcageError(f"t_schedule must be 'random', 'linear' or 'sqrt', got {t_schedule!r}")
        if not 0.0 <= t_range[0] <= t_range[1] <= 1.0:
            raise WarpcageError(f"t_range must satisfy 0 <= min <= max <= 1, got {t_range}")
        self.models = models
        self.manifest = manifest
        self.conditioning_spec: Zero123Conditioning = manifest.conditioning  # type: ignore[assignment]
        self.center = np.asarray(center, dtype=np.float64)
        if self.center.shape != (3,) or not np.all(np.isfinite(self.center)):
            raise CameraError(f"center must be a finite 3-vector, got {center!r}")
        self.up = orbit_basis(_world_up_of(reference_camera) if up is None else up)[0]
        self.reference_camera = reference_camera
        self.reference_pose = camera_pose(reference_camera, self.center, self.up)
        self.views_per_iteration = int(views_per_iteration)
        self.guidance_scale = float(guidance_scale)
        self.t_range = (float(t_range[0]), float(t_range[1]))
        self.t_schedule = t_schedule
        self.total_iterations = int(total_iterations)
        self.weighting = weighting
        self.refine_steps = int(refine_steps)
        self.seed = int(seed)

        reference = check_rgb(reference_image, "reference_image")
        self.reference_latent = models.encode_unscaled(resize_image(reference, manifest.resolution)[None])
        self.reference_embedding = self._clip_embedding(reference)

    # ------------------------------------------------------------------------------------------ conditioning
    def _clip_embedding(self, image: np.ndarray) -> np.ndarray:
        """CLIP image embedding of an (H, W, 3) image, shape (1, 1, D)."""
        spec = self.conditioning_spec
        pixels = resize_image(image, (spec.image_size, spec.image_size))
        pixels = (pixels - np.asarray(spec.image_mean, np.float32)) / np.asarray(spec.image_std, np.float32)
        out = self.models.run(
            "image_encoder", {"pixel_values": np.transpose(pixels, (2, 0, 1))[None]}, ["image_embeds"]
        )["image_embeds"]
        return out.reshape(1, 1, -1)

    def relative_pose(self, camera: Camera) -> np.ndarray:
        """Zero123's camera conditioning of ``camera`` relative to the reference: [Δpolar (radians),
        sin Δazimuth, cos Δazimuth, Δradius · radius_scale], shape (4,), float64."""
        polar, azimuth, radius = camera_pose(camera, self.center, self.up)
        ref_polar, ref_azimuth, ref_radius = self.reference_pose
        d_az = math.radians(self.conditioning_spec.azimuth_sign * (azimuth - ref_azimuth))
        return np.array(
            [
                math.radians(polar - ref_polar),
                math.sin(d_az),
                math.cos(d_az),
                (radius - ref_radius) * self.conditioning_spec.radius_scale,
            ]
        )

    def conditioning(self, cameras: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray]:
        """Cross-attention conditioning of the views: (conditional [V, 1, D′], unconditional = zeros).

        The conditional one is ``camera_projection([clip, pose])`` (or ``[clip, pose]`` itself when the
        projection is fused into the UNet).
        """
        poses = np.stack([self.relative_pose(c) for c in cameras])[:, None, :].astype(np.float32)
        clip = np.repeat(self.reference_embedding, len(cameras), axis=0)
        clip_and_pose = np.concatenate([clip, poses], axis=-1)
        if self.conditioning_spec.camera_projection == "graph":
            cond = self.models.run("camera_projection", {"clip_and_pose": clip_and_pose}, ["encoder_hidden_states"])[
                "encoder_hidden_states"
            ]
        else:
            cond = clip_and_pose
        return cond, np.zeros_like(cond)

    # ------------------------------------------------------------------------------------------ denoising
    def _predict(
        self, z_t: np.ndarray, timesteps: np.ndarray, cond: np.ndarray, uncond: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(x̂0, ε̂) with classifier-free guidance, float64."""
        v = z_t.shape[0]
        reference = np.repeat(self.reference_latent, v, axis=0)
        z32 = z_t.astype(np.float32)
        if self.guidance_scale == 1.0:
            sample = np.concatenate([z32, reference], axis=1)
            prediction = self.models.unet(sample, timesteps, cond).astype(np.float64)
        else:
            sample = np.concatenate(
                [np.concatenate([z32, np.zeros_like(reference)], axis=1), np.concatenate([z32, reference], axis=1)],
                axis=0,
            )
            out = self.models.unet(sample, np.concatenate([timesteps, timesteps]), np.concatenate([uncond, cond]))
            prediction = classifier_free_guidance(out[:v], out[v:], self.guidance_scale)
        alpha_bar = self.manifest.schedule.alpha_bar(timesteps)
        return x0_and_epsilon(prediction, z_t, alpha_bar, self.manifest.prediction_type)

    def timesteps(self, iteration: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """Integer diffusion timesteps of ``count`` views at ``iteration`` (from ``t_range``/``t_schedule``)."""
        fractions = annealed_timestep_fraction(
            iteration, self.total_iterations, self.t_range, self.t_schedule, rng, size=count
        )
        return self.manifest.schedule.timestep_from_fraction(fractions)

    def targets(
        self, renders: Sequence[np.ndarray], cameras: Sequence[Camera], iteration: int
    ) -> list[tuple[np.ndarray, float]]:
        """Score-distillation targets of the current renderings.

        Args:
            renders: One rendering per view, each (H, W, 3) float (white background; values are clipped to
                [0, 1]); resized to the model resolution.
            cameras: The views' cameras, same order.
            iteration: Optimisation step (seeds the noise and picks the timestep).

        Returns:
            Per view (target image (H, W, 3) float32 in [0, 1] at the render's resolution, weight w(t)).
        """
        if len(renders) != len(cameras) or not renders:
            raise WarpcageError(
                f"targets needs one camera per render and at least one, got {len(renders)} "
                f"renders and {len(cameras)} cameras"
            )
        schedule = self.manifest.schedule
        images = [check_rgb(r, f"renders[{k}]") for k, r in enumerate(renders)]
        z = self.models.encode(np.stack([resize_image(x, self.manifest.resolution) for x in images]))
        z = z.astype(np.float64)
        rng = np.random.default_rng([self.seed, max(int(iteration), 0)])
        t = self.timesteps(iteration, len(images), rng)
        z_t = schedule.add_noise(z, rng.standard_normal(z.shape), t)
        cond, uncond = self.conditioning(cameras)
        steps = max(self.refine_steps, 1)
        for k in range(steps):
            current = np.round(t * (steps - k) / steps).astype(np.int64)
            x0, eps = self._predict(z_t, current, cond, uncond)
            if k + 1 < steps:
                following = np.round(t * (steps - k - 1) / steps).astype(np.int64)
                z_t = ddim_step(x0, eps, schedule.alpha_bar(current), schedule.alpha_bar(following))
        decoded, _ = self.models.decode(x0.astype(np.float32))
        weights = sds_weight(schedule.alpha_bar(t), self.weighting)
        return [
            (np.clip(resize_image(decoded[k], images[k].shape[:2]), 0.0, 1.0).astype(np.float32), float(weights[k]))
            for k in range(len(images))
        ]


class SDSLoss:
    """Score distillation as a :class:`warpcage.optimize.LossTerm` of a :class:`warpcage.optimize.Deformer`.

    Each :meth:`add_to` (inside the Deformer's ``wp.Tape``) samples ``views`` cameras on an orbit around
    ``score_distillation.center``, renders the deformed splats from each on white (one :class:`Rasterizer` per
    view, reused across iterations), reads each RGB image back to the host (**one device→host copy per view
    per iteration**: the models run on the host through onnxruntime anyway), computes the targets with
    :meth:`ScoreDistillation.targets`, uploads them and adds

        weight / views · Σ_views w(t_v) · ½ · mean_p ‖rgb_p − target_p‖²

    into ``loss`` with ``warpcage.kernels.losses.image_target_loss_kernel`` (the targets are constants, so the
    gradient flows through the renders only).

    Args:
        score_distillation: The target generator.
        weight: Weight of the term relative to the Deformer's other terms (its silhouette weight is 10000
            times a per-pixel mean, so comparable values are in the thousands; untuned without real models).
        views: Views per iteration (default ``score_distillation.views_per_iteration``).
        radius_range: (min, max) camera distance from the centre (default: the reference camera's distance).
        elevation_range: (min, max) elevation in degrees above the plane ⟂ up (default: the reference
            elevation ± 30°, within ±80°).
        azimuth_range: (min, max) azimuth in degrees (default the full circle).
        image_size: (H, W) of the renders (default: the model resolution).
        fov_degrees: Vertical field of view (default: the manifest's, 49.1° for Zero123).
        every: Apply the term on every ``every``-th call only (1: every iteration).
        seed: Seeds the camera sampling (call i uses ``default_rng([seed, i])``).
    """

    def __init__(
        self,
        score_distillation: ScoreDistillation,
        *,
        weight: float = 1.0,
        views: int | None = None,
        radius_range: tuple[float, float] | None = None,
        elevation_range: tuple[float, float] | None = None,
        azimuth_range: tuple[float, float] = (0.0, 360.0),
        image_size: tuple[int, int] | None = None,
        fov_degrees: float | None = None,
        every: int = 1,
        seed: int = 0,
    ):
        sd = score_distillation
        if not isinstance(sd, ScoreDistillation):
            raise WarpcageError(f"score_distillation must be a ScoreDistillation, got {type(sd).__name__}")
        self.score_distillation = sd
        self.weight = float(weight)
        self.views = int(views if views is not None else sd.views_per_iteration)
        if self.views < 1:
            raise WarpcageError(f"views must be >= 1, got {self.views}")
        if every < 1:
            raise WarpcageError(f"every must be >= 1, got {every}")
        ref_polar, _, ref_radius = sd.reference_pose
        ref_elevation = 90.0 - ref_polar
        self.radius_range = _float_pair(radius_range or (ref_radius, ref_radius))
        self.elevation_range = _float_pair(
            elevation_range or (max(ref_elevation - 30.0, -80.0), min(ref_elevation + 30.0, 80.0))
        )
        self.azimuth_range = _float_pair(azimuth_range)
        if not 0.0 < self.radius_range[0] <= self.radius_range[1]:
            raise WarpcageError(f"radius_range must satisfy 0 < min <= max, got {self.radius_range}")
        if not -90.0 < self.elevation_range[0] <= self.elevation_range[1] < 90.0:
            raise WarpcageError(f"elevation_range must satisfy -90 < min <= max < 90, got {self.elevation_range}")
        h, w = image_size or sd.manifest.resolution
        self.image_size = (int(h), int(w))
        self.fov_degrees = float(fov_degrees or sd.conditioning_spec.fov_degrees)
        self.every = int(every)
        self.seed = int(seed)
        self.calls = 0
        self.last_cameras: list[Camera] = []
        self.last_weights: list[float] = []
        self.last_targets: list[np.ndarray] = []
        self._rasterizers: list[Rasterizer] = []
        self._target_arrays: list[wp.array] = []

    def sample_cameras(self, iteration: int) -> list[Camera]:
        """The ``views`` random cameras of call ``iteration`` (deterministic for a fixed seed), all looking at
        the centre with ``up`` up in the image."""
        sd = self.score_distillation
        rng = np.random.default_rng([self.seed, max(int(iteration), 0)])
        h, w = self.image_size
        cameras = []
        for _ in range(self.views):
            radius = rng.uniform(*self.radius_range)
            elevation = rng.uniform(*self.elevation_range)
            azimuth = rng.uniform(*self.azimuth_range)
            cameras.append(
                Camera.orbit(
                    1,
                    sd.center,
                    radius,
                    sd.up,
                    w,
                    h,
                    self.fov_degrees,
                    elevation_degrees=elevation,
                    start_azimuth_degrees=azimuth,
                )[0]
            )
        return cameras

    #: Runs the models on the host every call: an iteration with this term is never a CUDA graph.
    capturable = False

    def add_to(self, loss: wp.array, splats: DeviceSplats, rig: CageRig) -> None:
        """Add the score-distillation term of the iteration's deformed ``splats`` into ``loss`` (on the active
        tape): render ``views`` random views on white, one readback each, targets from the models, one upload
        each."""
        iteration = self.calls
        self.calls += 1
        if iteration % self.every:
            return
        device = rig.device
        while len(self._rasterizers) < self.views:
            self._rasterizers.append(Rasterizer())
        cameras = self.sample_cameras(iteration)
        outputs, renders = [], []
        for k, camera in enumerate(cameras):
            # the iteration's deformed splats are already on the tape: each view only adds a render
            rgb = rig.render(camera, splats, rasterizer=self._rasterizers[k], background=WHITE).rgb
            assert rgb is not None  # a colour render
            outputs.append(rgb)
            renders.append(rgb.numpy())  # the one readback per view
        targets = self.score_distillation.targets(renders, cameras, iteration)
        self.last_cameras, self.last_weights = cameras, [w for _, w in targets]
        self.last_targets = [t for t, _ in targets]
        for k, ((target, w), rgb) in enumerate(zip(targets, outputs)):
            if (
                k >= len(self._target_arrays)
                or self._target_arrays[k].shape != rgb.shape
                or self._target_arrays[k].device != device
            ):
                array = wp.array(target, dtype=wp.vec3, device=device)
                if k < len(self._target_arrays):
                    self._target_arrays[k] = array
                else:
                    self._target_arrays.append(array)
            else:
                self._target_arrays[k].assign(target)
            launch_per_pixel(
                loss_kernels.image_target_loss_kernel,
                inputs=[rgb, self._target_arrays[k], self.weight * w / self.views],
                outputs=[loss],
                device=device,
            )
