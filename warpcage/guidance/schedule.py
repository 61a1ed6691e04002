"""Noise schedules and sampler steps of latent diffusion models, in numpy (float64 math).

Notation (Ho et al. 2020; Song et al. 2021, DDIM): β_t the noise schedule over ``T = num_train_timesteps``
training steps t = 0 … T − 1, ᾱ_t = Π_{s≤t} (1 − β_s), α_t = √ᾱ_t and σ_t = √(1 − ᾱ_t) (the signal and noise
scales of the variance-preserving forward process z_t = α_t x0 + σ_t ε, ε ~ N(0, I)).

A denoiser predicts one of (``prediction_type``):

* ``"epsilon"``: ε̂;  x̂0 = (z_t − σ_t ε̂) / α_t.
* ``"v_prediction"``: v̂ = α_t ε − σ_t x0 (Salimans & Ho 2022);  x̂0 = α_t z_t − σ_t v̂, ε̂ = σ_t z_t + α_t v̂.
* ``"sample"``: x̂0;  ε̂ = (z_t − α_t x̂0) / σ_t.

Timestep -1 stands for "after the last step": its ᾱ is ``final_alpha_cumprod`` (1 when
``set_alpha_to_one``, else ᾱ_0), as in diffusers' DDIM scheduler. Arrays of timesteps broadcast against the
leading (batch) axis of latents shaped [B, C, h, w].
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import numpy as np

from ..errors import ModelError
from ..limits import check_limit

__all__ = [
    "BetaSchedule",
    "NoiseSchedule",
    "PredictionType",
    "TimestepSchedule",
    "annealed_timestep_fraction",
    "classifier_free_guidance",
    "ddim_invert_step",
    "ddim_step",
    "ddpm_posterior",
    "ddpm_step",
    "prediction_from_x0",
    "sds_weight",
    "x0_and_epsilon",
]

BetaSchedule = Literal["scaled_linear", "linear"]
PredictionType = Literal["epsilon", "v_prediction", "sample"]
TimestepSchedule = Literal["random", "linear", "sqrt"]
PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
BETA_SCHEDULES = ("scaled_linear", "linear")


def _check_steps(value, name: str, *, minimum: int = 1, limit: str = "max_schedule_steps") -> int:
    """A schedule length as an int: an integer ≥ ``minimum`` and ≤ ``LIMITS.<limit>``.

    Raises:
        ModelError: not an integer, or below ``minimum``.
        LimitError: above the limit.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ModelError(f"{name} must be an integer >= {minimum}, got {value!r}")
    check_limit(int(value), limit, name)
    return int(value)


def _per_sample(values, ndim: int) -> np.ndarray:
    """Reshape per-sample scalars [B] (or a scalar) so they broadcast over [B, ...] arrays of rank ``ndim``."""
    a = np.asarray(values, dtype=np.float64)
    return a.reshape(a.shape + (1,) * max(ndim - a.ndim, 0)) if a.ndim else a


@dataclasses.dataclass(frozen=True)
class NoiseSchedule:
    """The training noise schedule of a diffusion model (diffusers' scheduler config fields).

    Attributes:
        num_train_timesteps: T, number of training timesteps (Stable Diffusion: 1000).
        beta_start: β_0.
        beta_end: β_{T−1}.
        beta_schedule: ``"scaled_linear"`` (β = linspace(√β_start, √β_end, T)², Stable Diffusion / Zero123) or
            ``"linear"`` (β = linspace(β_start, β_end, T)).
        steps_offset: Added to every inference timestep (Stable Diffusion configs use 1).
        set_alpha_to_one: ᾱ after the last DDIM step is 1 (else ᾱ_0).
    """

    num_train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012
    beta_schedule: BetaSchedule = "scaled_linear"
    steps_offset: int = 1
    set_alpha_to_one: bool = False
    # Set per instance by __post_init__; declared ClassVar only to keep them out of the dataclass fields.
    _betas: ClassVar[np.ndarray]
    _alphas_cumprod: ClassVar[np.ndarray]

    def __post_init__(self) -> None:
        _check_steps(self.num_train_timesteps, "num_train_timesteps", minimum=2)
        if not isinstance(self.beta_schedule, str) or self.beta_schedule not in BETA_SCHEDULES:
            raise ModelError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        for name in ("beta_start", "beta_end"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ModelError(f"{name} must be a number, got {value!r}")
        if not (0.0 < self.beta_start < 1.0 and 0.0 < self.beta_end < 1.0):
            raise ModelError(f"beta_start and beta_end must be in (0, 1), got {self.beta_start}, {self.beta_end}")
        if (
            isinstance(self.steps_offset, bool)
            or not isinstance(self.steps_offset, (int, np.integer))
            or not 0 <= self.steps_offset < self.num_train_timesteps
        ):
            raise ModelError(f"steps_offset must be an integer in [0, num_train_timesteps), got {self.steps_offset!r}")
        if not isinstance(self.set_alpha_to_one, (bool, np.bool_)):
            raise ModelError(f"set_alpha_to_one must be a bool, got {self.set_alpha_to_one!r}")
        n = int(self.num_train_timesteps)
        if self.beta_schedule == "scaled_linear":
            betas = np.linspace(math.sqrt(self.beta_start), math.sqrt(self.beta_end), n, dtype=np.float64) ** 2
        else:
            betas = np.linspace(self.beta_start, self.beta_end, n, dtype=np.float64)
        alphas_cumprod = np.cumprod(1.0 - betas)
        betas.setflags(write=False)
        alphas_cumprod.setflags(write=False)
        object.__setattr__(self, "num_train_timesteps", n)
        object.__setattr__(self, "steps_offset", int(self.steps_offset))
        object.__setattr__(self, "set_alpha_to_one", bool(self.set_alpha_to_one))
        object.__setattr__(self, "_betas", betas)
        object.__setattr__(self, "_alphas_cumprod", alphas_cumprod)

    @property
    def betas(self) -> np.ndarray:
        """β_t, shape [T], float64 (read-only)."""
        return self._betas

    @property
    def alphas_cumprod(self) -> np.ndarray:
        """ᾱ_t = Π_{s≤t}(1 − β_s), shape [T], float64 (read-only)."""
        return self._alphas_cumprod

    @property
    def final_alpha_cumprod(self) -> float:
        """ᾱ of timestep −1 (after the last DDIM step)."""
        return 1.0 if self.set_alpha_to_one else float(self._alphas_cumprod[0])

    def alpha_bar(self, timesteps: int | np.ndarray) -> np.ndarray:
        """ᾱ at integer ``timesteps`` (any shape; −1 or below gives :attr:`final_alpha_cumprod`), float64."""
        t = np.asarray(timesteps)
        if not np.issubdtype(t.dtype, np.integer):
            raise ModelError(f"timesteps must be integers, got dtype {t.dtype}")
        if np.any(t >= self.num_train_timesteps):
            raise ModelError(f"timesteps must be < {self.num_train_timesteps}, got max {int(t.max())}")
        return np.where(t >= 0, self._alphas_cumprod[np.clip(t, 0, None)], self.final_alpha_cumprod)

    def add_noise(self, x0: np.ndarray, noise: np.ndarray, timesteps: int | np.ndarray) -> np.ndarray:
        """Forward process z_t = √ᾱ_t x0 + √(1 − ᾱ_t) ε; x0 and noise [B, ...], timesteps [B] or scalar."""
        ab = _per_sample(self.alpha_bar(timesteps), np.ndim(x0))
        return np.sqrt(ab) * x0 + np.sqrt(1.0 - ab) * noise

    def timestep_from_fraction(self, fraction: float | np.ndarray) -> np.ndarray:
        """Integer timesteps ⌊fraction · T⌋ clipped to [0, T − 1] (threestudio's min/max_step convention)."""
        f = np.asarray(fraction, dtype=np.float64)
        return np.clip(np.floor(f * self.num_train_timesteps), 0, self.num_train_timesteps - 1).astype(np.int64)

    def ddim_timesteps(self, num_inference_steps: int) -> np.ndarray:
        """Descending inference timesteps with "leading" spacing: (arange(n) · ⌊T/n⌋)[::-1] + steps_offset.

        This is diffusers' default for Stable Diffusion pipelines (e.g. 50 steps: 981, 961, …, 1).
        """
        n = _check_steps(num_inference_steps, "num_inference_steps")
        if n > self.num_train_timesteps:
            raise ModelError(f"num_inference_steps must be in [1, {self.num_train_timesteps}], got {n}")
        ratio = self.num_train_timesteps // n
        steps = np.arange(n, dtype=np.int64)[::-1] * ratio + self.steps_offset
        return np.minimum(steps, self.num_train_timesteps - 1)

    def previous_timestep(self, timestep: int, num_inference_steps: int) -> int:
        """The DDIM step's target timestep t − ⌊T/n⌋ (negative after the last step)."""
        return int(timestep) - self.num_train_timesteps // _check_steps(num_inference_steps, "num_inference_steps")

    def img2img_timesteps(self, num_inference_steps: int, strength: float) -> np.ndarray:
        """The last ⌊n · strength⌋ of :meth:`ddim_timesteps` (diffusers' img2img): strength 1 starts from
        (almost) pure noise, strength 0 runs no step."""
        if (
            isinstance(strength, bool)
            or not isinstance(strength, (int, float, np.integer, np.floating))
            or not 0.0 <= strength <= 1.0
        ):
            raise ModelError(f"strength must be a number in [0, 1], got {strength!r}")
        steps = self.ddim_timesteps(num_inference_steps)
        keep = min(int(num_inference_steps * strength), num_inference_steps)
        return steps[len(steps) - keep :]


def x0_and_epsilon(
    prediction: np.ndarray, z_t: np.ndarray, alpha_bar, prediction_type: PredictionType
) -> tuple[np.ndarray, np.ndarray]:
    """Convert a model output to the clean-sample estimate x̂0 and the noise estimate ε̂.

    Args:
        prediction: Model output, [B, ...].
        z_t: The noisy input it was computed from, [B, ...].
        alpha_bar: ᾱ_t per sample, [B] (or a scalar).
        prediction_type: What the model predicts (see the module docstring).

    Returns:
        (x̂0, ε̂), float64, same shape as ``z_t``.
    """
    ab = _per_sample(alpha_bar, np.ndim(z_t))
    a, s = np.sqrt(ab), np.sqrt(1.0 - ab)
    p = np.asarray(prediction, dtype=np.float64)
    z = np.asarray(z_t, dtype=np.float64)
    if prediction_type == "epsilon":
        return (z - s * p) / a, p
    if prediction_type == "v_prediction":
        return a * z - s * p, s * z + a * p
    if prediction_type == "sample":
        return p, (z - a * p) / s
    raise ModelError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


def prediction_from_x0(x0: np.ndarray, z_t: np.ndarray, alpha_bar, prediction_type: PredictionType) -> np.ndarray:
    """The model output that corresponds to a clean estimate ``x0`` at noisy ``z_t`` (inverse of
    :func:`x0_and_epsilon`): ε = (z_t − α x0)/σ, v = α ε − σ x0, or x0 itself."""
    ab = _per_sample(alpha_bar, np.ndim(z_t))
    a, s = np.sqrt(ab), np.sqrt(1.0 - ab)
    eps = (np.asarray(z_t, np.float64) - a * x0) / s
    if prediction_type == "epsilon":
        return eps
    if prediction_type == "v_prediction":
        return a * eps - s * x0
    if prediction_type == "sample":
        return np.asarray(x0, dtype=np.float64)
    raise ModelError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


def classifier_free_guidance(unconditional: np.ndarray, conditional: np.ndarray, scale: float) -> np.ndarray:
    """Classifier-free guidance (Ho & Salimans 2022): u + scale · (c − u). Scale 1 returns ``conditional``.

    It is linear, so it may be applied to ε, v or x0 predictions alike (they are affine in each other at fixed
    z_t and t).
    """
    u = np.asarray(unconditional, dtype=np.float64)
    return u + float(scale) * (np.asarray(conditional, dtype=np.float64) - u)


def ddim_step(
    x0: np.ndarray,
    epsilon: np.ndarray,
    alpha_bar_t,
    alpha_bar_prev,
    *,
    eta: float = 0.0,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """One DDIM update z_t → z_prev (Song et al. 2021, eq. 12).

    σ = η √((1 − ᾱ_prev)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_prev);  z_prev = √ᾱ_prev x̂0 + √(1 − ᾱ_prev − σ²) ε̂ + σ ξ.

    Args:
        x0: Clean estimate x̂0 at t, [B, ...].
        epsilon: Noise estimate ε̂ at t, [B, ...].
        alpha_bar_t: ᾱ_t per sample [B] or scalar.
        alpha_bar_prev: ᾱ of the target timestep (``final_alpha_cumprod`` after the last step).
        eta: 0 is deterministic DDIM, 1 is DDPM-like ancestral sampling.
        noise: ξ ~ N(0, I), same shape as x0; required when eta > 0.
    """
    nd = np.ndim(x0)
    ab_t, ab_p = _per_sample(alpha_bar_t, nd), _per_sample(alpha_bar_prev, nd)
    sigma = eta * np.sqrt((1.0 - ab_p) / (1.0 - ab_t)) * np.sqrt(np.maximum(1.0 - ab_t / ab_p, 0.0))
    z = np.sqrt(ab_p) * x0 + np.sqrt(np.maximum(1.0 - ab_p - sigma**2, 0.0)) * epsilon
    if eta > 0.0:
        if noise is None:
            raise ModelError("ddim_step with eta > 0 needs noise")
        z = z + sigma * noise
    return z


def ddim_invert_step(x0: np.ndarray, epsilon: np.ndarray, alpha_bar_next) -> np.ndarray:
    """One DDIM inversion update z_t → z_next at a *larger* timestep (deterministic, η = 0):
    z_next = √ᾱ_next x̂0 + √(1 − ᾱ_next) ε̂, with x̂0, ε̂ predicted at z_t."""
    ab = _per_sample(alpha_bar_next, np.ndim(x0))
    return np.sqrt(ab) * x0 + np.sqrt(1.0 - ab) * epsilon


def ddpm_posterior(
    schedule: NoiseSchedule, x0: np.ndarray, z_t: np.ndarray, timesteps
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of q(z_{t−1} | z_t, x0) (Ho et al. 2020, eq. 6–7).

    mean = √ᾱ_{t−1} β_t/(1 − ᾱ_t) · x0 + √α_t (1 − ᾱ_{t−1})/(1 − ᾱ_t) · z_t,
    variance = β_t (1 − ᾱ_{t−1})/(1 − ᾱ_t), with ᾱ_{−1} = 1 (so t = 0 has zero variance).

    Returns:
        (mean [B, ...], variance broadcastable to it), float64.
    """
    t = np.asarray(timesteps, dtype=np.int64)
    nd = np.ndim(z_t)
    ab_t = _per_sample(schedule.alpha_bar(t), nd)
    ab_p = _per_sample(np.where(t > 0, schedule.alphas_cumprod[np.clip(t - 1, 0, None)], 1.0), nd)
    beta = _per_sample(schedule.betas[t], nd)
    mean = (np.sqrt(ab_p) * beta / (1.0 - ab_t)) * x0 + (np.sqrt(1.0 - beta) * (1.0 - ab_p) / (1.0 - ab_t)) * z_t
    return mean, beta * (1.0 - ab_p) / (1.0 - ab_t)


def ddpm_step(schedule: NoiseSchedule, x0: np.ndarray, z_t: np.ndarray, timesteps, noise: np.ndarray) -> np.ndarray:
    """Ancestral DDPM step z_t → z_{t−1}: posterior mean + √variance · noise (no noise at t = 0)."""
    mean, variance = ddpm_posterior(schedule, x0, z_t, timesteps)
    return mean + np.sqrt(variance) * noise


def annealed_timestep_fraction(
    iteration: int,
    total_iterations: int,
    t_range: tuple[float, float],
    schedule: TimestepSchedule,
    rng: np.random.Generator | None = None,
    size: int | None = None,
) -> np.ndarray | float:
    """Diffusion time, as a fraction of T, for optimisation step ``iteration`` of ``total_iterations``.

    * ``"random"``: uniform in [t_min, t_max] (DreamFusion), drawn from ``rng``.
    * ``"linear"``: t_max → t_min linearly over the run (DreamGaussian's annealing).
    * ``"sqrt"``: t_max − (t_max − t_min) √(iteration / total) (fast early decay, DreamTime-like).

    Args:
        iteration: Current step, 0-based (clipped to [0, total_iterations]).
        total_iterations: Length of the run (>= 1).
        t_range: (t_min, t_max), fractions with 0 <= t_min <= t_max <= 1.
        schedule: One of the above.
        rng: Generator for ``"random"``.
        size: Number of samples (None: a scalar).
    """
    t_min, t_max = float(t_range[0]), float(t_range[1])
    if not 0.0 <= t_min <= t_max <= 1.0:
        raise ModelError(f"t_range must satisfy 0 <= min <= max <= 1, got {t_range}")
    _check_steps(total_iterations, "total_iterations", limit="max_iterations")
    progress = min(max(iteration, 0), total_iterations) / total_iterations
    if schedule == "random":
        if rng is None:
            raise ModelError("the random timestep schedule needs an rng")
        return rng.uniform(t_min, t_max, size=size)
    if schedule == "linear":
        value = t_max - (t_max - t_min) * progress
    elif schedule == "sqrt":
        value = t_max - (t_max - t_min) * math.sqrt(progress)
    else:
        raise ModelError(f"timestep schedule must be 'random', 'linear' or 'sqrt', got {schedule!r}")
    return value if size is None else np.full(size, value)


def sds_weight(alpha_bar, weighting: Literal["sds", "uniform"]) -> np.ndarray:
    """Per-sample weight w of the image-space score-distillation loss ½ · w · ‖x − sg(x̂)‖².

    ``"sds"``: w = α_t σ_t = √ᾱ_t √(1 − ᾱ_t). DreamFusion's gradient σ_t² (ε̂ − ε) equals
    σ_t² (α_t/σ_t)(z − ẑ0) = α_t σ_t (z − ẑ0), i.e. the gradient of ½ α_t σ_t ‖z − sg(ẑ0)‖²; the same weight
    is used for the decoded (image-space) target. ``"uniform"``: w = 1.
    """
    ab = np.asarray(alpha_bar, dtype=np.float64)
    if weighting == "sds":
        return np.sqrt(ab) * np.sqrt(1.0 - ab)
    if weighting == "uniform":
        return np.ones_like(ab)
    raise ModelError(f"weighting must be 'sds' or 'uniform', got {weighting!r}")
