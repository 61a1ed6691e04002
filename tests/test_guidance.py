"""Diffusion guidance: schedules against closed forms, manifest/graph validation, oracle ONNX pipelines, the SDS hook.

The oracle models (``warpcage.guidance.oracle``) are tiny ONNX graphs whose outputs are known exactly: the VAE
is block averaging plus a colour map with an exact left inverse, and the UNet's clean-latent prediction is a
known constant, so score-distillation targets and reference images have closed forms.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import trimesh
import warp as wp

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from warpcage import Camera, ModelError, SketchError  # noqa: E402
from warpcage.cage import Cage  # noqa: E402
from warpcage.guidance import (  # noqa: E402
    PromptEmbeddings,
    ReferenceGenerator,
    ScoreDistillation,
    SDSLoss,
    camera_pose,
    describe_graph,
    load_manifest,
    load_models,
    prepare_guidance,
    reference_target,
)
from warpcage.guidance import schedule as S  # noqa: E402
from warpcage.guidance.oracle import write_oracle_model  # noqa: E402
from warpcage.mesh_splats import splats_from_mesh  # noqa: E402
from warpcage.optimize import Deformer, LossTerm, LossWeights  # noqa: E402
from warpcage.rendering import Rasterizer  # noqa: E402
from warpcage.rig import CageRig  # noqa: E402

SD = S.NoiseSchedule()  # Stable Diffusion's scaled-linear schedule


# ---------------------------------------------------------------------------------------------- schedules
def test_betas_and_alphas_cumprod_closed_form():
    t = np.arange(1000)
    beta_sd = (math.sqrt(0.00085) + (math.sqrt(0.012) - math.sqrt(0.00085)) * t / 999) ** 2
    np.testing.assert_allclose(SD.betas, beta_sd, rtol=1e-12)
    product = 1.0
    for k in (0, 1, 499, 999):
        product_k = np.prod([1.0 - b for b in beta_sd[: k + 1]])
        np.testing.assert_allclose(SD.alphas_cumprod[k], product_k, rtol=1e-12)
    assert SD.alphas_cumprod[-1] == pytest.approx(0.0046600, abs=2e-6)  # diffusers' SD value
    assert np.all(np.diff(SD.alphas_cumprod) < 0) and product == 1.0
    linear = S.NoiseSchedule(beta_start=1e-4, beta_end=0.02, beta_schedule="linear")
    np.testing.assert_allclose(linear.betas, 1e-4 + (0.02 - 1e-4) * t / 999, rtol=1e-12)
    assert SD.alpha_bar(np.array([-1]))[0] == SD.alphas_cumprod[0]
    assert S.NoiseSchedule(set_alpha_to_one=True).alpha_bar(np.array([-1]))[0] == 1.0
    with pytest.raises(ModelError, match="beta_schedule"):
        S.NoiseSchedule(beta_schedule="cosine")


def test_add_noise_and_prediction_conversions(rng):
    x0 = rng.normal(size=(3, 4, 2, 2))
    eps = rng.normal(size=x0.shape)
    t = np.array([10, 500, 990])
    ab = SD.alpha_bar(t)
    z = SD.add_noise(x0, eps, t)
    a, s = np.sqrt(ab)[:, None, None, None], np.sqrt(1 - ab)[:, None, None, None]
    np.testing.assert_allclose(z, a * x0 + s * eps, rtol=1e-13)
    np.testing.assert_allclose(S.prediction_from_x0(x0, z, ab, "v_prediction"), a * eps - s * x0, atol=1e-12)
    for kind in S.PREDICTION_TYPES:
        prediction = S.prediction_from_x0(x0, z, ab, kind)
        x0_back, eps_back = S.x0_and_epsilon(prediction, z, ab, kind)
        np.testing.assert_allclose(x0_back, x0, atol=1e-10)
        np.testing.assert_allclose(eps_back, eps, atol=1e-10)
    with pytest.raises(ModelError, match="prediction_type"):
        S.x0_and_epsilon(x0, z, ab, "flow")


def test_ddpm_posterior_is_gaussian_conditioning(rng):
    """q(z_{t-1} | z_t, x0) from the joint Gaussian of (z_{t-1}, z_t) given x0."""
    x0 = rng.normal(size=(4, 3))
    z_t = rng.normal(size=(4, 3))
    t = np.array([1, 37, 400, 999])
    mean, var = S.ddpm_posterior(SD, x0, z_t, t)
    ab_t, ab_p = SD.alphas_cumprod[t], SD.alphas_cumprod[t - 1]
    cov = np.sqrt(1 - SD.betas[t]) * (1 - ab_p)  # Cov(z_{t-1}, z_t | x0)
    ref_mean = np.sqrt(ab_p)[:, None] * x0 + (cov / (1 - ab_t))[:, None] * (z_t - np.sqrt(ab_t)[:, None] * x0)
    np.testing.assert_allclose(mean, ref_mean, atol=1e-12)
    np.testing.assert_allclose(var[:, 0], (1 - ab_p) - cov**2 / (1 - ab_t), rtol=1e-9)
    mean0, var0 = S.ddpm_posterior(SD, x0, z_t, np.zeros(4, dtype=np.int64))
    np.testing.assert_allclose(mean0, x0, atol=1e-12)  # t = 0 lands on x0
    assert np.all(var0 == 0)
    noise = rng.normal(size=x0.shape)
    np.testing.assert_allclose(S.ddpm_step(SD, x0, z_t, t, noise), mean + np.sqrt(var) * noise, atol=1e-12)


def test_ddim_eta_one_is_the_ddpm_posterior(rng):
    """DDIM with η = 1 and a one-step jump has the DDPM posterior's mean and variance (Song et al. 2021)."""
    x0 = rng.normal(size=(3, 5))
    eps = rng.normal(size=x0.shape)
    t = np.array([5, 250, 800])
    z_t = SD.add_noise(x0, eps, t)
    ab_t, ab_p = SD.alpha_bar(t), SD.alpha_bar(t - 1)
    mean, var = S.ddpm_posterior(SD, x0, z_t, t)
    np.testing.assert_allclose(S.ddim_step(x0, eps, ab_t, ab_p, eta=1.0, noise=np.zeros_like(x0)), mean, atol=1e-12)
    unit = np.ones_like(x0)
    spread = S.ddim_step(x0, eps, ab_t, ab_p, eta=1.0, noise=unit) - mean
    np.testing.assert_allclose(spread**2, np.broadcast_to(var, x0.shape), rtol=1e-9)
    # η = 0 with the exact ε moves along the forward process: z_prev = √ᾱ_p x0 + √(1−ᾱ_p) ε
    np.testing.assert_allclose(S.ddim_step(x0, eps, ab_t, ab_p), SD.add_noise(x0, eps, t - 1), atol=1e-12)


def _gaussian_denoiser(mean: float, std: float):
    """Exact ε-prediction for data x0 ~ N(mean, std²): E[ε | z_t] = σ (z − α m) / (α² s² + σ²)."""

    def eps(z, ab):
        a, s = np.sqrt(ab), np.sqrt(1 - ab)
        return s * (z - a * mean) / (ab * std**2 + 1 - ab)

    return eps


def _ddim_gaussian(z_start, n, mean, std):
    """DDIM from t = T−1 down to t = 0 with the exact Gaussian denoiser; returns (z at t = 0, timesteps)."""
    eps_fn = _gaussian_denoiser(mean, std)
    sched = S.NoiseSchedule(steps_offset=0)
    steps = sched.ddim_timesteps(n)
    z = z_start.copy()
    for t in steps[:-1]:
        ab = sched.alpha_bar(np.array(t))
        x0, e = S.x0_and_epsilon(eps_fn(z, ab), z, ab, "epsilon")
        z = S.ddim_step(x0, e, ab, sched.alpha_bar(np.array(sched.previous_timestep(t, n))))
    return z, steps, sched


def test_ddim_sampling_and_inversion_closed_forms():
    """Gaussian data x0 ~ N(m, s²): in x̄ = z/α, σ̄ = σ/α the DDIM ODE is dx̄/dσ̄ = ε̂ = σ̄(x̄ − m)/(s² + σ̄²),
    solved by x̄(σ̄) − m = (x̄_T − m)·√(s² + σ̄²)/√(s² + σ̄_T²). DDIM is Euler in σ̄: it converges to that at
    first order; inversion retraces the path back to the start."""
    mean, std = 0.7, 0.3
    z_start = np.linspace(-2.5, 2.5, 11)
    errors = {}
    for n in (200, 1000):
        z, steps, sched = _ddim_gaussian(z_start, n, mean, std)
        ab_T, ab_0 = sched.alphas_cumprod[steps[0]], sched.alphas_cumprod[0]
        sig_T, sig_0 = math.sqrt((1 - ab_T) / ab_T), math.sqrt((1 - ab_0) / ab_0)
        exact = math.sqrt(ab_0) * (
            mean + (z_start / math.sqrt(ab_T) - mean) * math.sqrt(std**2 + sig_0**2) / math.sqrt(std**2 + sig_T**2)
        )
        errors[n] = np.abs(z - exact).max() / np.abs(exact - mean * math.sqrt(ab_0)).max()
    assert errors[1000] < 0.006 and 4.0 < errors[200] / errors[1000] < 6.0, errors
    eps_fn = _gaussian_denoiser(mean, std)
    ascending = steps[::-1]
    back = z.copy()
    for t, t_next in zip(ascending[:-1], ascending[1:]):
        ab = sched.alpha_bar(np.array(t))
        x0, e = S.x0_and_epsilon(eps_fn(back, ab), back, ab, "epsilon")
        back = S.ddim_invert_step(x0, e, sched.alpha_bar(np.array(t_next)))
    np.testing.assert_allclose(back, z_start, atol=0.015 * np.abs(z_start).max())  # 2 × Euler error


def test_ddim_inversion_is_exact_for_the_constant_oracle(rng):
    """With x̂0 ≡ c, a DDIM step and an inversion step are exact inverses of each other."""
    c = rng.normal(size=(2, 3))
    z = rng.normal(size=(2, 3))
    for t, t_prev in ((900, 700), (300, 10), (50, -1)):
        ab_t, ab_p = SD.alpha_bar(np.array(t)), SD.alpha_bar(np.array(t_prev))
        x0, e = S.x0_and_epsilon(S.prediction_from_x0(c, z, ab_t, "epsilon"), z, ab_t, "epsilon")
        down = S.ddim_step(x0, e, ab_t, ab_p)
        x0_d, e_d = S.x0_and_epsilon(S.prediction_from_x0(c, down, ab_p, "epsilon"), down, ab_p, "epsilon")
        np.testing.assert_allclose(S.ddim_invert_step(x0_d, e_d, ab_t), z, atol=1e-9)


def test_cfg_timestep_schedules_and_weights():
    u, c = np.array([1.0, -2.0]), np.array([3.0, 0.5])
    np.testing.assert_allclose(S.classifier_free_guidance(u, c, 1.0), c)
    np.testing.assert_allclose(S.classifier_free_guidance(u, c, 0.0), u)
    np.testing.assert_allclose(S.classifier_free_guidance(u, c, 7.5), u + 7.5 * (c - u))
    assert S.annealed_timestep_fraction(0, 100, (0.02, 0.98), "linear") == pytest.approx(0.98)
    assert S.annealed_timestep_fraction(100, 100, (0.02, 0.98), "linear") == pytest.approx(0.02)
    assert S.annealed_timestep_fraction(50, 100, (0.2, 0.6), "linear") == pytest.approx(0.4)
    assert S.annealed_timestep_fraction(25, 100, (0.2, 0.6), "sqrt") == pytest.approx(0.6 - 0.4 * 0.5)
    draws = S.annealed_timestep_fraction(3, 10, (0.3, 0.5), "random", np.random.default_rng(1), size=500)
    assert draws.min() >= 0.3 and draws.max() <= 0.5 and abs(draws.mean() - 0.4) < 0.01
    with pytest.raises(ModelError):
        S.annealed_timestep_fraction(0, 10, (0.6, 0.5), "linear")
    np.testing.assert_array_equal(SD.timestep_from_fraction([0.0, 0.02, 0.98, 1.0]), [0, 20, 980, 999])
    steps = SD.ddim_timesteps(50)
    assert steps[0] == 981 and steps[-1] == 1 and np.all(np.diff(steps) == -20)  # diffusers' leading spacing
    np.testing.assert_array_equal(SD.img2img_timesteps(50, 0.3), steps[-15:])
    assert len(SD.img2img_timesteps(50, 0.0)) == 0
    ab = SD.alphas_cumprod[[10, 500, 990]]
    np.testing.assert_allclose(S.sds_weight(ab, "sds"), np.sqrt(ab * (1 - ab)))
    np.testing.assert_allclose(S.sds_weight(ab, "uniform"), 1.0)


# ---------------------------------------------------------------------------------------------- manifests
@pytest.fixture(scope="module")
def oracles(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracles")
    return {
        "zero123": write_oracle_model(root / "zero123", clean_color=(0.8, 0.3, 0.2)),
        "zero123_v": write_oracle_model(
            root / "zero123_v", prediction_type="v_prediction", timestep_dtype="float32", clean_color=(0.6, 0.45, 0.5)
        ),
        "zero123_x0": write_oracle_model(root / "zero123_x0", prediction_type="sample", clean_color=(0.6, 0.45, 0.5)),
        "zero123_eps": write_oracle_model(root / "zero123_eps", clean_color=(0.6, 0.45, 0.5)),
        "zero123_ref": write_oracle_model(root / "zero123_ref", clean_color=(0.5, 0.5, 0.5), reference_gain=0.18215),
        "cn_fused": write_oracle_model(root / "cn_fused", kind="controlnet_img2img", downsampling=2),
        "cn_sdxl": write_oracle_model(
            root / "cn_sdxl", kind="controlnet_img2img", downsampling=2, added_conditions=True
        ),
        "cn_separate": write_oracle_model(
            root / "cn_separate", kind="controlnet_img2img", controlnet="separate", text="encoder", downsampling=2
        ),
        "cn_white": write_oracle_model(root / "cn_white", kind="controlnet_img2img", control_color=(1, 1, 1)),
    }


def test_oracle_sessions_load_on_cpu(oracles):
    models = load_models(oracles["zero123"], providers=["CPUExecutionProvider"])
    assert set(models.sessions) == {"vae_encoder", "vae_decoder", "unet", "image_encoder", "camera_projection"}
    assert all(s.get_providers() == ["CPUExecutionProvider"] for s in models.sessions.values())
    assert [i.name for i in models.sessions["unet"].get_inputs()] == ["encoder_hidden_states", "sample", "timestep"]
    image = np.random.default_rng(0).uniform(size=(2, 32, 32, 3)).astype(np.float32)
    rgb, alpha = models.decode(models.encode(image))
    blocks = image.reshape(2, 8, 4, 8, 4, 3).mean(axis=(2, 4)).repeat(4, axis=1).repeat(4, axis=2)
    np.testing.assert_allclose(rgb, blocks, atol=1e-5)  # decode ∘ encode = 4×4 block average
    assert alpha is None and models.calls["vae_encoder"] == 1
    entry = describe_graph(oracles["zero123"] / "unet" / "model.onnx", "unet/model.onnx")
    written = json.loads((oracles["zero123"] / "manifest.json").read_text())["graphs"]["unet"]
    assert entry == written  # the manifest-writing helper reproduces the oracle's own entry
    manifest = load_manifest(oracles["cn_separate"])
    assert manifest.kind == "controlnet_img2img" and manifest.conditioning.controlnet == "separate"
    assert manifest.latent_resolution == (16, 16)


def _copy(oracles, tmp_path, name="zero123"):
    target = tmp_path / name
    shutil.copytree(oracles[name], target)
    return target


def _edit_manifest(directory, edit):
    path = directory / "manifest.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _rename_graph_input(path, old, new):
    import onnx

    model = onnx.load(str(path))
    for value in model.graph.input:
        if value.name == old:
            value.name = new
    for node in model.graph.node:
        node.input[:] = [new if name == old else name for name in node.input]
    onnx.save(model, str(path))


def test_manifest_and_graph_errors_name_the_file(oracles, tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_models(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError, match="no manifest.json") as info:
        load_models(empty)
    assert info.value.path.endswith("manifest.json")

    d = _copy(oracles, tmp_path)
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON") as info:
        load_manifest(d)
    assert info.value.path == str(d / "manifest.json")

    cases = [
        (lambda m: m.update(format="other/1"), "format must be", "manifest.json"),
        (lambda m: m.update(kind="dreamfusion"), "kind must be one of", "manifest.json"),
        (lambda m: m["graphs"].pop("image_encoder"), "needs graph\\(s\\) image_encoder", "manifest.json"),
        (lambda m: m["graphs"].update(refiner=m["graphs"]["unet"]), "unknown graph role 'refiner'", "manifest.json"),
        (lambda m: m["graphs"]["unet"]["inputs"].pop("timestep"), "must declare timestep", "manifest.json"),
        (
            lambda m: m["graphs"]["unet"]["inputs"]["sample"].update(shape="batch"),
            "shape must be a list",
            "manifest.json",
        ),
        (
            lambda m: m["graphs"]["unet"]["inputs"]["sample"].update(shape=["batch", 5, 8, 8]),
            "has 5 channels",
            "manifest.json",
        ),
        (lambda m: m["latent"].update(scaling_factor=-1), "scaling_factor must be positive", "manifest.json"),
        (lambda m: m["schedule"].update(beta_schedule="cosine"), "beta_schedule", "manifest.json"),
        (lambda m: m["graphs"]["vae_decoder"].update(file="missing.onnx"), "does not exist", "missing.onnx"),
        # the graph files exist, but the manifest disagrees with the actual ONNX signature
        (
            lambda m: m["graphs"]["vae_encoder"]["inputs"]["sample"].update(shape=["batch", 3, 64, 64]),
            "size 64 on axis 2, but resolution",
            "manifest.json",
        ),
        (
            lambda m: m["graphs"]["image_encoder"]["inputs"]["pixel_values"].update(shape=["batch", 3, 64, 64]),
            "size 32 on axis 2",
            "image_encoder/model.onnx",
        ),
        (
            lambda m: m["graphs"]["vae_encoder"]["inputs"]["sample"].update(shape=["batch", 3, 32]),
            "must be 4-D",
            "manifest.json",
        ),
        (
            lambda m: m["graphs"]["image_encoder"]["outputs"]["image_embeds"].update(shape=["batch", 1, 8]),
            "has rank 2",
            "image_encoder/model.onnx",
        ),
        (
            lambda m: m["graphs"]["unet"]["inputs"]["timestep"].update(dtype="float32"),
            "element type int64",
            "unet/model.onnx",
        ),
        (
            lambda m: m["graphs"]["image_encoder"]["outputs"].update(pooled={"shape": [1], "dtype": "float32"}),
            "declares output 'pooled'",
            "image_encoder/model.onnx",
        ),
    ]
    for k, (edit, message, file) in enumerate(cases):
        d = _copy(oracles, tmp_path / f"case{k}")
        _edit_manifest(d, edit)
        with pytest.raises(ModelError, match=message) as info:
            load_models(d)
        assert info.value.path.endswith(file), (message, info.value.path)

    d = _copy(oracles, tmp_path / "renamed")  # wrong input name inside the graph
    _rename_graph_input(d / "vae_decoder" / "model.onnx", "latent_sample", "latents")
    with pytest.raises(
        ModelError, match="declares input 'latent_sample' but the graph's inputs are \\['latents'\\]"
    ) as info:
        load_models(d)
    assert info.value.path.endswith("vae_decoder/model.onnx")

    d = _copy(oracles, tmp_path / "undeclared")  # a graph input the manifest does not list
    import onnx

    path = d / "camera_projection" / "model.onnx"
    model = onnx.load(str(path))
    model.graph.input.append(onnx.helper.make_tensor_value_info("extra", onnx.TensorProto.FLOAT, [1]))
    onnx.save(model, str(path))
    with pytest.raises(ModelError, match="graph input\\(s\\) \\['extra'\\] are not declared") as info:
        load_models(d)
    assert info.value.path.endswith("camera_projection/model.onnx")

    d = _copy(oracles, tmp_path / "corrupt")
    (d / "unet" / "model.onnx").write_bytes(b"this is not a protobuf")
    with pytest.raises(ModelError, match="onnxruntime cannot load the unet graph") as info:
        load_models(d)
    assert info.value.path.endswith("unet/model.onnx")

    d = _copy(oracles, tmp_path / "wrongkind")
    with pytest.raises(ModelError, match="controlnet_img2img"):
        ReferenceGenerator(d)
    with pytest.raises(ModelError, match="zero123"):
        ScoreDistillation(
            oracles["cn_fused"],
            reference_image=np.ones((8, 8, 3)),
            reference_camera=Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 8, 8, 49.1),
        )


# ---------------------------------------------------------------------------------------------- SDS targets
def _front_camera(size=32):
    return Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], size, size, 49.1)


@pytest.mark.parametrize("name", ["zero123_eps", "zero123_v", "zero123_x0"])
@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_sds_targets_are_the_oracle_image(oracles, name, scale):
    """x̂0 = k·c on the conditional branch, 0 on the zero unconditional one, so CFG gives scale·c: the decoded
    target is the colour (scale·(2q − 1) + 1)/2 for q = (0.6, 0.45, 0.5), whatever the render and timestep."""
    sd = ScoreDistillation(
        oracles[name],
        reference_image=np.ones((20, 20, 3)),
        reference_camera=_front_camera(),
        guidance_scale=scale,
        seed=4,
    )
    rng = np.random.default_rng(2)
    renders = [rng.uniform(size=(24, 24, 3)).astype(np.float32) for _ in range(3)]
    cameras = Camera.orbit(3, [0, 0, 0], 4.0, [0, 1, 0], 24, 24, 49.1)
    expected = (scale * (2 * np.array([0.6, 0.45, 0.5]) - 1) + 1) / 2
    results = sd.targets(renders, cameras, iteration=7)
    for target, weight in results:
        assert target.shape == (24, 24, 3) and target.dtype == np.float32
        np.testing.assert_allclose(target, np.broadcast_to(expected, target.shape), atol=2e-4)
        assert 0.0 < weight <= 0.5
    # deterministic for a fixed seed and iteration; another iteration draws other timesteps
    again = sd.targets(renders, cameras, iteration=7)
    assert [w for _, w in again] == [w for _, w in results]
    assert [w for _, w in sd.targets(renders, cameras, iteration=8)] != [w for _, w in results]
    rng_t = np.random.default_rng([4, 7])
    t = sd.timesteps(7, 3, rng_t)
    np.testing.assert_allclose([w for _, w in results], S.sds_weight(SD.alphas_cumprod[t], "sds"), rtol=1e-12)


def test_sds_reference_latent_and_refinement(oracles):
    """x̂0 = g·c_concat + k·c with g = scaling_factor and c the latent of grey: the reference latent is the
    unscaled VAE mean, so with CFG scale 1 the target is the 4×4 block average of the reference image
    (grey adds (2·0.5 − 1) = 0); a k-step DDIM refinement of a constant x̂0 gives the same target."""
    yy, xx = np.mgrid[0:32, 0:32] / 31.0
    reference = np.stack([xx, yy, 0.5 * (xx + yy)], axis=-1).astype(np.float32)
    blocks = reference.reshape(8, 4, 8, 4, 3).mean(axis=(1, 3)).repeat(4, axis=0).repeat(4, axis=1)
    for refine in (0, 3):
        sd = ScoreDistillation(
            oracles["zero123_ref"],
            reference_image=reference,
            reference_camera=_front_camera(),
            guidance_scale=1.0,
            refine_steps=refine,
            t_schedule="linear",
            total_iterations=10,
        )
        ((target, weight),) = sd.targets([np.zeros((32, 32, 3))], [_front_camera()], iteration=5)
        np.testing.assert_allclose(target, blocks, atol=3e-4)
        t = SD.timestep_from_fraction(0.98 - 0.96 * 0.5)
        assert weight == pytest.approx(S.sds_weight(SD.alphas_cumprod[t], "sds"))


def test_relative_pose_and_conditioning(oracles):
    center = np.array([0.5, -0.2, 0.1])
    up = [0, 0, 1]
    reference = Camera.orbit(1, center, 3.0, up, 32, 32, 49.1, elevation_degrees=20, start_azimuth_degrees=30)[0]
    polar, azimuth, radius = camera_pose(reference, center, up)
    assert (polar, azimuth, radius) == pytest.approx((70.0, 30.0, 3.0))
    sd = ScoreDistillation(
        oracles["zero123"], reference_image=np.ones((32, 32, 3)), reference_camera=reference, center=center
    )
    np.testing.assert_allclose(sd.up, up, atol=1e-12)  # the world axis nearest the image-up direction
    view = Camera.orbit(1, center, 3.6, up, 32, 32, 49.1, elevation_degrees=-10, start_azimuth_degrees=120)[0]
    pose = sd.relative_pose(view)
    np.testing.assert_allclose(pose, [math.radians(30.0), 1.0, 0.0, 0.6], atol=1e-9)  # Δpolar = +30°, Δaz = 90°
    np.testing.assert_allclose(sd.relative_pose(reference), [0, 0, 1, 0], atol=1e-9)
    cond, uncond = sd.conditioning([reference, view])  # the oracle's projection is the identity on [clip, pose]
    assert cond.shape == (2, 1, 12) and np.all(uncond == 0)
    np.testing.assert_allclose(cond[1, 0, -4:], pose, atol=1e-6)
    np.testing.assert_allclose(cond[0, 0, :8], sd.reference_embedding[0, 0], atol=1e-6)


# ---------------------------------------------------------------------------------------------- reference images
def _disc(size=40, radius=10.0, centre=(22.0, 18.0)):
    y, x = np.mgrid[0:size, 0:size] + 0.5
    return ((x - centre[0]) ** 2 + (y - centre[1]) ** 2 < radius**2).astype(np.float32)


def test_reference_generator_without_model_passes_the_sketch():
    sketch = _disc()
    rendering = np.full((40, 40, 3), 0.7, np.float32)
    result = ReferenceGenerator().generate(rendering, sketch)
    assert not result.generated and "sketch" in result.message
    np.testing.assert_array_equal(result.silhouette, sketch)
    np.testing.assert_array_equal(result.image, rendering)
    np.testing.assert_array_equal(reference_target(None, rendering, sketch), sketch)
    with pytest.raises(Exception, match="shape"):
        ReferenceGenerator().generate(rendering, sketch[:30])


@pytest.mark.parametrize("name", ["cn_fused", "cn_separate", "cn_sdxl"])
def test_reference_generator_follows_the_sketch(oracles, name):
    """The oracle paints the control mask in q = (0.2, 0.3, 0.9) on white: after DDIM img2img the reference is
    that picture (2×2 block averaged at the model's 32² and resized to 40²), and its foreground is the sketch,
    dilated by about one model pixel (the colour-distance ramp counts pixels ~15 % covered as foreground)."""
    sketch = _disc()
    rendering = np.ones((40, 40, 3), np.float32)
    generator = ReferenceGenerator(oracles[name], steps=10, strength=0.8, guidance_scale=3.0, seed=1)
    result = generator.generate(rendering, sketch)
    assert result.generated and result.image.shape == (40, 40, 3) and result.silhouette.shape == (40, 40)
    np.testing.assert_allclose(result.image[18, 22], [0.2, 0.3, 0.9], atol=1e-4)  # centre of the disc
    np.testing.assert_allclose(result.image[1, 1], [1.0, 1.0, 1.0], atol=1e-4)
    inside, outside = result.silhouette[sketch > 0.5], result.silhouette[sketch < 0.5]
    iou = np.sum((result.silhouette > 0.5) & (sketch > 0.5)) / np.sum((result.silhouette > 0.5) | (sketch > 0.5))
    assert iou > 0.8 and inside.mean() > 0.95 and outside.mean() < 0.08, (iou, inside.mean(), outside.mean())
    if name == "cn_separate":  # a separate ControlNet graph gives the fused result
        fused = ReferenceGenerator(oracles["cn_fused"], steps=10, strength=0.8, guidance_scale=3.0, seed=1)
        np.testing.assert_allclose(result.image, fused.generate(rendering, sketch).image, atol=1e-5)
        prompt = generator.prompt_embeddings()  # from the text-encoder graph and the manifest's token ids
        np.testing.assert_allclose(prompt.hidden[0, :, 0], np.array([49406, 320, 1929, 49407]) * 0.5 / 1000, rtol=1e-6)
        np.testing.assert_array_equal(prompt.negative_hidden, 0.0)
    if name == "cn_fused":  # the fused graph's conditioning_scale halves the painted colour's contrast
        half = ReferenceGenerator(oracles[name], steps=10, strength=0.8, controlnet_scale=0.5)
        half = half.generate(rendering, sketch)
        np.testing.assert_allclose(half.image[18, 22], 1 + 0.5 * (np.array([0.2, 0.3, 0.9]) - 1), atol=1e-4)
    np.testing.assert_array_equal(
        reference_target(oracles[name], rendering, sketch, steps=10, strength=0.8, guidance_scale=3.0, seed=1),
        result.silhouette,
    )


def test_reference_errors(oracles, tmp_path):
    with pytest.raises(SketchError, match="no foreground"):
        reference_target(oracles["cn_white"], np.ones((40, 40, 3)), _disc())
    bad = tmp_path / "bad.npz"
    np.savez(bad, embeddings=np.zeros((1, 4, 8)))
    with pytest.raises(ModelError, match="no 'prompt_embeds'") as info:
        PromptEmbeddings.load(bad)
    assert info.value.path == str(bad)
    with pytest.raises(ModelError, match="shape"):
        PromptEmbeddings(np.zeros((2, 3, 4, 5)))


# ---------------------------------------------------------------------------------------------- the Deformer hook
def _sphere_scene():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    splats = splats_from_mesh(
        sphere.vertices, sphere.faces, n=300, seed=1, colors=np.tile([0.8, 0.3, 0.2], (len(sphere.vertices), 1))
    )
    cage_mesh = trimesh.creation.icosphere(subdivisions=1, radius=1.4)
    camera = Camera.look_at([0, 0, -4.5], [0, 0, 0], [0, 1, 0], 32, 32, 49.1)
    return splats, Cage(cage_mesh.vertices, cage_mesh.faces), camera


def test_sds_loss_adds_the_image_target_term(oracles, device):
    """One taped forward: the SDS hook adds weight/V · Σ_v w_v · ½ · mean ‖rgb_v − target_v‖² (host recomputation)."""
    splats, cage, camera = _sphere_scene()
    target = np.zeros((32, 32), np.float32)
    target[8:24, 8:24] = 1.0
    sd = ScoreDistillation(
        oracles["zero123"], reference_image=np.ones((32, 32, 3)), reference_camera=camera, guidance_scale=1.0, seed=3
    )
    hook = SDSLoss(sd, weight=50.0, views=2, seed=5)
    weights = LossWeights(silhouette=1.0, rotation_smoothness=0.0, stretch=0.0, laplacian=0.0)
    rig = CageRig(splats, cage, device=device)
    plain = Deformer(rig, camera, target, weights=weights)
    guided = Deformer(rig, camera, target, weights=weights, loss_terms=[hook])
    assert not guided.cuda_graph  # SDS runs models on the host: never captured
    with wp.Tape():
        plain._forward()
    with wp.Tape():
        guided._forward()
    expected = 0.0
    for view, w, image_target in zip(hook.last_cameras, hook.last_weights, hook.last_targets):
        rgb = guided.render(view, rasterizer=Rasterizer(), background=(1, 1, 1)).rgb.numpy().astype(np.float64)
        expected += 50.0 / 2 * w * 0.5 * np.mean(np.sum((rgb - image_target) ** 2, axis=-1))
        np.testing.assert_allclose(image_target, np.broadcast_to([0.8, 0.3, 0.2], image_target.shape), atol=2e-4)
    assert expected > 1e-3
    np.testing.assert_allclose(guided.loss.numpy()[0] - plain.loss.numpy()[0], expected, rtol=1e-4)
    assert [c.world_to_camera.tolist() for c in hook.sample_cameras(0)] == [
        c.world_to_camera.tolist() for c in hook.last_cameras
    ]  # deterministic camera sampling
    assert all(abs(c.fov_y_degrees - 49.1) < 1e-9 and (c.width, c.height) == (32, 32) for c in hook.last_cameras)


def test_sds_pulls_the_deformation_towards_the_oracle(oracles):
    """The oracle's target is the splats' colour over the whole frame, so SDS wants more coverage in every view:
    ten iterations with it grow the object (side and sketch views) compared with the same run without it."""
    splats, cage, camera = _sphere_scene()
    rig = CageRig(splats, cage, device="cpu")
    start = rig.render(camera).alpha.numpy()
    target = (start > 0.5).astype(np.float32)
    weights = LossWeights(silhouette=100.0)
    side = Camera.look_at([4.5, 0.5, 0], [0, 0, 0], [0, 1, 0], 32, 32, 49.1)

    def run(loss_terms):
        d = Deformer(rig, camera, target, weights=weights, lr=0.01, loss_terms=loss_terms)
        for _ in range(10):
            d.step()
        return d.render().alpha.numpy().sum(), d.render(side, rasterizer=Rasterizer()).alpha.numpy().sum()

    sd = ScoreDistillation(
        oracles["zero123"],
        reference_image=np.ones((32, 32, 3)),
        reference_camera=camera,
        guidance_scale=1.0,
        weighting="uniform",
        seed=0,
    )
    hook = SDSLoss(sd, weight=2000.0, views=2, seed=1)
    front_plain, side_plain = run([])
    front_sds, side_sds = run([hook])
    assert hook.calls == 10
    assert side_sds > side_plain * 1.15, (side_sds, side_plain)  # measured: 384 vs 279
    assert front_sds > front_plain * 1.15, (front_sds, front_plain)  # measured: 401 vs 275


def test_docs_manifests_are_valid(tmp_path):
    """The example manifests of docs/GUIDANCE.md pass the schema and cross-checks (graph files stubbed)."""
    import pathlib
    import re

    doc = pathlib.Path(__file__).resolve().parents[1] / "docs" / "GUIDANCE.md"
    if not doc.is_file():
        pytest.skip("docs/GUIDANCE.md is not present")
    blocks = [b for b in re.findall(r"```json\n(.*?)```", doc.read_text(encoding="utf-8"), re.S) if '"format"' in b]
    assert len(blocks) == 2
    kinds = set()
    for k, block in enumerate(blocks):
        data = json.loads(block)
        folder = tmp_path / f"doc{k}"
        for entry in data["graphs"].values():
            (folder / entry["file"]).parent.mkdir(parents=True, exist_ok=True)
            (folder / entry["file"]).write_bytes(b"")
        if "embeddings" in data["conditioning"].get("text", {}):
            (folder / data["conditioning"]["text"]["embeddings"]).write_bytes(b"")
        (folder / "manifest.json").write_text(block)
        kinds.add(load_manifest(folder).kind)
    assert kinds == {"zero123", "controlnet_img2img"}


def test_prepare_guidance(oracles):
    splats, cage, camera = _sphere_scene()
    sketch = np.zeros((32, 32), np.float32)
    sketch[6:26, 10:22] = 1.0
    rig = CageRig(splats, cage, device="cpu")
    plain = prepare_guidance(rig, camera, sketch)
    assert plain.sds_loss is None and not plain.reference.generated
    np.testing.assert_array_equal(plain.target, sketch)
    setup = prepare_guidance(
        rig,
        camera,
        sketch,
        reference_model=oracles["cn_fused"],
        sds_model=oracles["zero123"],
        sds_views=3,
        sds_weight=5.0,
    )
    assert setup.reference.generated and len(setup.messages) == 2
    iou = np.sum((setup.target > 0.5) & (sketch > 0.5)) / np.sum((setup.target > 0.5) | (sketch > 0.5))
    assert iou > 0.8  # the oracle ControlNet paints the sketch
    hook = setup.sds_loss
    assert isinstance(hook, LossTerm) and hook.views == 3 and hook.weight == 5.0 and hook.image_size == (32, 32)
    np.testing.assert_allclose(hook.score_distillation.center, 0.5 * (cage.vertices.min(0) + cage.vertices.max(0)))
    np.testing.assert_allclose(hook.score_distillation.up, [0, 1, 0])  # the sketch camera's look_at up
