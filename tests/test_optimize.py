"""Optimisation: Adam against a float64 reference, the silhouette loss, end-to-end gradients and convergence."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from warpcage import Camera, GaussianSplats, SketchError, WarpcageError
from warpcage.cage import Cage
from warpcage.mesh_splats import splats_from_mesh
from warpcage.optimize import Adam, Deformer, LossWeights, count_needle_splats
from warpcage.rendering import Rasterizer, render
from warpcage.rig import CageRig, deform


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


@pytest.fixture(scope="module")
def rig(scene):
    splats, cage, _ = scene
    return CageRig(splats, cage, device="cpu")


def test_bad_arguments_raise(scene, rig):
    splats, cage, camera = scene
    with pytest.raises(SketchError, match="shape"):
        Deformer(rig, camera, np.zeros((10, 10)))
    with pytest.raises(SketchError, match="empty"):
        Deformer(rig, camera, np.zeros((40, 40)))
    with pytest.raises(SketchError, match="in \\[0, 1\\]"):
        Deformer(rig, camera, np.full((40, 40), 2.0))
    target = render(splats, camera).alpha
    with pytest.raises(WarpcageError, match="CageRig"):
        Deformer(splats, camera, target)  # type: ignore[arg-type]
    with pytest.raises(WarpcageError, match="control must be"):
        Deformer(rig, camera, target, control="bones")  # type: ignore[arg-type]
    with pytest.raises(WarpcageError, match="loss terms"):
        Deformer(rig, camera, target, loss_terms=[lambda deformer, loss: None])  # type: ignore[list-item]
    with pytest.raises(WarpcageError, match="cuda_graph=True"):
        Deformer(rig, camera, target, cuda_graph=True)  # the CPU has no graphs


def _few_splat_scene():
    """Eight large, fairly opaque splats inside a coarse sphere cage, and a smooth target blob: the loss is
    smooth at small steps (few alpha-cutoff crossings), so plain central differences are meaningful."""
    rng = np.random.default_rng(5)
    n = 8
    splats = GaussianSplats(
        rng.uniform(-0.5, 0.5, (n, 3)),
        np.tile([1.0, 0, 0, 0], (n, 1)),
        np.log(rng.uniform(0.15, 0.3, (n, 3))),
        np.full(n, 1.0),
        np.zeros((n, 1, 3)),
    )
    cage_mesh = trimesh.creation.icosphere(subdivisions=1, radius=1.6)
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 32, 32, 45.0)
    y, x = np.mgrid[0:32, 0:32] + 0.5
    target = 0.9 * np.exp(-((x - 18) ** 2 + (y - 14) ** 2) / (2 * 7.0**2))
    return splats, Cage(cage_mesh.vertices, cage_mesh.faces), camera, target


@pytest.mark.parametrize("control", ["dnjf", "njf", "vertices"])
def test_loss_gradient_matches_finite_differences(control):
    """d(loss)/d(cage parameters) through control → cage map → J Σ Jᵀ → rasterizer → silhouette loss."""
    splats, cage, camera, target = _few_splat_scene()
    weights = LossWeights(silhouette=1.0, rotation_smoothness=0.0, stretch=0.0, jacobian=0.0, laplacian=0.0)
    d = Deformer(CageRig(splats, cage, device="cpu"), camera, target, control=control, weights=weights)
    rng = np.random.default_rng(0)
    params = list(d.cage_control.parameters) + ([d.translation] if control != "vertices" else [])
    for p in params:  # a generic point, not the rest pose
        p.assign(p.numpy() + rng.normal(0, 0.02, p.numpy().shape).astype(np.float32))

    def loss() -> float:  # the same loss, summed in float64 on the host (float32 atomics are too coarse for FD)
        alpha = d.render(rasterizer=Rasterizer()).alpha.numpy().astype(np.float64)
        return float(np.mean((alpha - target) ** 2))

    tape = wp.Tape()
    with tape:
        d._forward()
    np.testing.assert_allclose(d.loss.numpy()[0], loss(), rtol=1e-4)
    tape.backward(d.loss)
    analytic = [p.grad.numpy().astype(np.float64).copy() for p in params]
    tape.zero()
    checked = 0
    for p, grad in zip(params, analytic):
        base = p.numpy().copy()
        flat_grad = grad.reshape(-1)
        for index in np.argsort(-np.abs(flat_grad))[:3]:  # the three largest entries of each parameter
            estimates = []
            for h in (1e-3, 5e-4, 2.5e-4):  # median over steps: a step may straddle an alpha-cutoff jump
                bumped = base.reshape(-1).copy()
                bumped[index] += h
                p.assign(bumped.reshape(base.shape))
                plus = loss()
                bumped[index] -= 2 * h
                p.assign(bumped.reshape(base.shape))
                minus = loss()
                estimates.append((plus - minus) / (2 * h))
            p.assign(base)
            np.testing.assert_allclose(
                flat_grad[index], np.median(estimates), rtol=0.05, atol=0.02 * np.abs(flat_grad).max()
            )
            checked += 1
    assert checked >= 3 and max(np.abs(g).max() for g in analytic) > 1e-3


@pytest.mark.parametrize("control", ["dnjf", "njf", "vertices"])
def test_controls_recover_a_known_stretch(scene, rig, control):
    splats, cage, camera = scene
    goal = deform(splats, cage, cage.vertices * [1.5, 0.75, 1.0])[0]
    target = render(goal, camera).alpha
    result = Deformer(rig, camera, target, control=control).run(100, progress=False)
    m = result.metrics
    assert m["iou_before"] < 0.85 and m["iou_after"] > 0.95, m
    assert m["sil_loss_after"] < 0.2 * m["sil_loss_before"]
    assert m["flipped_cage_faces"] == 0 and m["needle_splats"] == 0
    assert result.loss_history.shape == (100,) and result.loss_history[-1] < result.loss_history[0]
    assert len(result.splats) == len(splats) and result.cage_vertices.shape == cage.vertices.shape
    assert m["control"] == control and m["cuda_graph"] is False
    # the result's renders are the rest and the deformed splats seen from the sketch camera
    np.testing.assert_allclose(result.before.alpha, render(splats, camera).alpha, atol=1e-5)
    np.testing.assert_allclose(result.after.alpha, render(result.splats, camera).alpha, atol=2e-3)
    np.testing.assert_allclose(result.after.rgb, render(result.splats, camera).rgb, atol=2e-3)


@pytest.mark.parametrize("control", ["dnjf", "njf", "vertices"])
def test_pinned_cage_vertices_never_move(scene, rig, control):
    """Pins are hard: the bottom of the cage stays at rest while the rest of it stretches to the target."""
    splats, cage, camera = scene
    goal = deform(splats, cage, cage.vertices * [1.5, 0.75, 1.0])[0]
    target = render(goal, camera).alpha
    pinned = np.flatnonzero(cage.vertices[:, 1] < -0.9)
    assert 0 < len(pinned) < len(cage.vertices) // 3
    deformer = Deformer(rig, camera, target, control=control, pinned=pinned)
    assert deformer.translation_optimizer is None and rig.pinned_poisson(pinned) is deformer.cage_control.solver
    result = deformer.run(40, progress=False, patience=0)
    np.testing.assert_allclose(result.cage_vertices[pinned], cage.vertices[pinned], atol=1e-6)
    free = np.setdiff1d(np.arange(len(cage.vertices)), pinned)
    assert np.abs(result.cage_vertices[free] - cage.vertices[free]).max() > 0.05
    assert result.metrics["pinned_cage_vertices"] == len(pinned)
    assert result.metrics["iou_after"] > result.metrics["iou_before"]


def test_rest_target_keeps_rest_cage_and_run_is_deterministic(scene, rig):
    splats, cage, camera = scene
    target = render(splats, camera).alpha
    runs = [Deformer(rig, camera, target).run(15, progress=False) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].cage_vertices, runs[1].cage_vertices)
    np.testing.assert_array_equal(runs[0].loss_history, runs[1].loss_history)
    assert np.abs(runs[0].cage_vertices - cage.vertices).max() < 0.02
    assert runs[0].metrics["iou_after"] > 0.99


def test_early_stop_on_plateau(scene, rig):
    splats, cage, camera = scene
    target = render(splats, camera).alpha
    result = Deformer(rig, camera, target).run(400, patience=20, check_every=10, progress=False)
    assert result.metrics["iterations"] < 400


def test_count_needle_splats(scene):
    splats = scene[0]
    stretched = splats.subset(np.arange(len(splats)))
    stretched.log_scales[:7, 0] += np.log(10.0)
    assert count_needle_splats(splats, stretched) == 7
    assert count_needle_splats(splats, splats) == 0


def test_needle_guard_is_applied_to_the_result(scene, rig):
    splats, cage, camera = scene
    goal = deform(splats, cage, cage.vertices * [1.5, 0.75, 1.0])[0]
    target = render(goal, camera).alpha
    result = Deformer(rig, camera, target, max_anisotropy=1.05).run(20, progress=False)
    assert result.metrics["needle_guard_clamped"] > 0
    spread = lambda s: s.log_scales.max(axis=1) - s.log_scales.min(axis=1)  # noqa: E731
    assert np.all(spread(result.splats) <= spread(splats) + np.log(1.05) + 1e-4)
    # the after render shows the guarded splats
    np.testing.assert_allclose(result.after.alpha, render(result.splats, camera).alpha, atol=2e-3)
