"""Optimisation: Adam against a float64 reference, the silhouette loss, end-to-end gradients and convergence."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from warpcage import Camera, SketchError
from warpcage.cage import Cage
from warpcage.deform import deform
from warpcage.mesh_splats import splats_from_mesh
from warpcage.optimize import Adam, Deformer, LossWeights, count_needle_splats
from warpcage.rasterize import render


def adam_reference(x0, grads, lr, b1, b2, eps):
    x, m, v = x0.astype(np.float64).copy(), 0.0, 0.0
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        x = x - lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
    return x


def test_adam_matches_reference(device, rng):
    x0 = rng.normal(size=(5, 3)).astype(np.float32)
    grads = [rng.normal(size=(5, 3)).astype(np.float32) for _ in range(4)]
    param = wp.array(x0, dtype=wp.vec3, device=device, requires_grad=True)
    opt = Adam([param], lr=0.01, betas=(0.8, 0.95), eps=1e-6)
    for g in grads:
        param.grad.assign(g)
        opt.step()
    np.testing.assert_allclose(param.numpy(), adam_reference(x0, grads, 0.01, 0.8, 0.95, 1e-6), rtol=1e-5, atol=1e-6)
    opt.reset()
    assert opt.step_count.numpy()[0] == 0


def _scene():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    splats = splats_from_mesh(sphere.vertices, sphere.faces, n=1200, seed=1)
    cage_mesh = trimesh.creation.icosphere(subdivisions=1, radius=1.35)
    cage = Cage(cage_mesh.vertices, cage_mesh.faces)
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 40, 40, 45.0)
    return splats, cage, camera


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_bad_targets_raise(scene):
    splats, cage, camera = scene
    with pytest.raises(SketchError, match="shape"):
        Deformer(splats, cage, camera, np.zeros((10, 10)), device="cpu")
    with pytest.raises(SketchError, match="empty"):
        Deformer(splats, cage, camera, np.zeros((40, 40)), device="cpu")
    with pytest.raises(SketchError, match="in \\[0, 1\\]"):
        Deformer(splats, cage, camera, np.full((40, 40), 2.0), device="cpu")


def test_silhouette_gradient_matches_finite_differences(scene):
    """d(total loss)/d(global translation) through control → cage map → covariances → rasterizer."""
    splats, cage, camera = scene
    shifted = deform(splats, cage, cage.vertices + [0.15, -0.1, 0.0])[0]
    target = render(shifted, camera).alpha
    weights = LossWeights(silhouette=1.0, rotation_smoothness=0.0, stretch=0.0, laplacian=0.0)
    d = Deformer(splats, cage, camera, target, weights=weights, device="cpu")

    def loss_at(t):
        d.translation.assign(np.array([t], np.float32))
        tape = wp.Tape()
        with tape:
            d._forward()
        value = float(d.loss.numpy()[0])
        return tape, value

    t0 = np.array([0.03, -0.02, 0.01])
    tape, _ = loss_at(t0)
    tape.backward(d.loss)
    analytic = d.translation.grad.numpy()[0].astype(np.float64)
    tape.zero()
    h = 2e-3
    numeric = np.array([(loss_at(t0 + h * e)[1] - loss_at(t0 - h * e)[1]) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(analytic, numeric, rtol=0.05, atol=1e-3 * np.abs(numeric).max())
    assert np.abs(numeric[:2]).min() > 1e-3  # the check is not vacuous


@pytest.mark.parametrize("mode", ["dnjf", "njf", "vertices"])
def test_modes_recover_a_known_stretch(scene, mode):
    splats, cage, camera = scene
    goal = deform(splats, cage, cage.vertices * [1.5, 0.75, 1.0])[0]
    target = render(goal, camera).alpha
    result = Deformer(splats, cage, camera, target, mode=mode, device="cpu").run(100, progress=False)
    m = result.metrics
    assert m["iou_before"] < 0.85 and m["iou_after"] > 0.95, m
    assert m["sil_loss_after"] < 0.2 * m["sil_loss_before"]
    assert m["flipped_cage_faces"] == 0 and m["needle_splats"] == 0
    assert result.loss_history.shape == (100,) and result.loss_history[-1] < result.loss_history[0]
    assert len(result.splats) == len(splats) and result.cage_vertices.shape == cage.vertices.shape


def test_rest_target_keeps_rest_cage_and_run_is_deterministic(scene):
    splats, cage, camera = scene
    target = render(splats, camera).alpha
    runs = [Deformer(splats, cage, camera, target, device="cpu").run(15, progress=False) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].cage_vertices, runs[1].cage_vertices)
    np.testing.assert_array_equal(runs[0].loss_history, runs[1].loss_history)
    assert np.abs(runs[0].cage_vertices - cage.vertices).max() < 0.02
    assert runs[0].metrics["iou_after"] > 0.99


def test_early_stop_on_plateau(scene):
    splats, cage, camera = scene
    target = render(splats, camera).alpha
    result = Deformer(splats, cage, camera, target, device="cpu").run(400, patience=20, check_every=10,
                                                                     progress=False)
    assert result.metrics["iterations"] < 400


def test_count_needle_splats(scene):
    splats = scene[0]
    stretched = splats.subset(np.arange(len(splats)))
    stretched.log_scales[:7, 0] += np.log(10.0)
    assert count_needle_splats(splats, stretched) == 7
    assert count_needle_splats(splats, splats) == 0
