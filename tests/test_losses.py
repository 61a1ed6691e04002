"""The image loss kernels: values, Tape gradients and overlap counts against numpy, on images whose pixel count is
not a multiple of a warp (the launch's extra threads must add nothing)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warpcage.image_losses import launch_per_pixel
from warpcage.kernels import losses

SHAPES = [(7, 9), (32, 33), (64, 64)]  # 63, 1056 and 4096 pixels


@pytest.mark.parametrize("shape", SHAPES)
def test_silhouette_loss_and_its_gradient(device, rng, shape):
    """loss = w · mean (alpha − target)², ∂loss/∂alpha = 2w (alpha − target) / count."""
    alpha, target = rng.random(shape), (rng.random(shape) > 0.5).astype(np.float64)
    weight = 0.7
    alpha_wp = wp.array(alpha.astype(np.float32), dtype=float, device=device, requires_grad=True)
    target_wp = wp.array(target.astype(np.float32), dtype=float, device=device)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        launch_per_pixel(
            losses.silhouette_loss_kernel,
            inputs=[alpha_wp, target_wp, weight],
            outputs=[loss],
            device=device,
        )
    tape.backward(loss)
    np.testing.assert_allclose(loss.numpy()[0], weight * np.mean((alpha - target) ** 2), rtol=1e-5)
    np.testing.assert_allclose(alpha_wp.grad.numpy(), 2 * weight * (alpha - target) / alpha.size, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("shape", SHAPES)
def test_image_target_loss_and_its_gradient(device, rng, shape):
    """loss = w · ½ mean ‖rgb − target‖², ∂loss/∂rgb = w (rgb − target) / count."""
    rgb, target = rng.random(shape + (3,)), rng.random(shape + (3,))
    weight = 1.3
    rgb_wp = wp.array(rgb.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    target_wp = wp.array(target.astype(np.float32), dtype=wp.vec3, device=device)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        launch_per_pixel(
            losses.image_target_loss_kernel,
            inputs=[rgb_wp, target_wp, weight],
            outputs=[loss],
            device=device,
        )
    tape.backward(loss)
    expected = weight * 0.5 * np.mean(np.sum((rgb - target) ** 2, axis=-1))
    np.testing.assert_allclose(loss.numpy()[0], expected, rtol=1e-5)
    np.testing.assert_allclose(
        rgb_wp.grad.numpy(), weight * (rgb - target) / (shape[0] * shape[1]), rtol=1e-5, atol=1e-9
    )


@pytest.mark.parametrize("shape", SHAPES)
def test_silhouette_overlap_counts(device, rng, shape):
    """counts = (|A ∩ B|, |A ∪ B|) of the thresholded images, exactly."""
    alpha, target = rng.random(shape), rng.random(shape)
    counts = wp.zeros(2, dtype=int, device=device)
    alpha_wp = wp.array(alpha.astype(np.float32), device=device)
    launch_per_pixel(
        losses.silhouette_overlap_kernel,
        inputs=[alpha_wp, wp.array(target.astype(np.float32), device=device), 0.5],
        outputs=[counts],
        device=device,
    )
    a, b = alpha > 0.5, target > 0.5
    assert counts.numpy().tolist() == [int(np.sum(a & b)), int(np.sum(a | b))]
