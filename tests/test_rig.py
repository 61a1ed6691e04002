"""One binding of splats to a cage (``CageRig``): shared by every stage, few host↔device copies, built once."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import pytest
import trimesh
import warp as wp

import warpcage.coordinates as coordinates_module
from warpcage import CageError, Camera, Deformer, OutputError, WarpcageError, WarpcageWarning
from warpcage.animation import Animation, Keyframe
from warpcage.cage import Cage
from warpcage.mesh_splats import splats_from_mesh
from warpcage.outputs import write_deformation_outputs
from warpcage.poisson import PoissonSolver
from warpcage.rendering import render
from warpcage.rig import CageRig, deform


class TransferCounter:
    """Counts host↔device copies: Warp arrays made from host data, ``assign`` and ``numpy()`` calls.

    On the CPU device these are copies too (or zero-copy views); counting them there catches the same round
    trips a CUDA device would pay for. Nested calls (``assign`` making an array) count once.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch):
        self.count = 0
        self.calls: list[str] = []
        self._depth = 0
        self.enabled = False
        for name in ("__init__", "numpy", "assign"):
            monkeypatch.setattr(wp.array, name, self._wrap(getattr(wp.array, name), name))

    def _wrap(self, original, name):
        counter = self

        def counted(array, *args, **kwargs):
            is_transfer = name != "__init__" or (
                (args[0] if args else kwargs.get("data")) is not None
                and not isinstance(args[0] if args else kwargs.get("data"), wp.array)
            )
            if counter.enabled and is_transfer and counter._depth == 0:
                counter.count += 1
                counter.calls.append(name)
            counter._depth += 1
            try:
                return original(array, *args, **kwargs)
            finally:
                counter._depth -= 1

        return counted

    @contextlib.contextmanager
    def measure(self):
        self.count, self.calls, self.enabled = 0, [], True
        try:
            yield self
        finally:
            self.enabled = False


def _scene(n: int = 900):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    splats = splats_from_mesh(sphere.vertices, sphere.faces, n=n, seed=4).with_sh_degree(2)
    splats.sh[:, 1:] = np.random.default_rng(4).normal(0.0, 0.1, splats.sh[:, 1:].shape)  # view-dependent colour
    cage_mesh = trimesh.creation.icosphere(subdivisions=1, radius=1.35)
    cage = Cage(cage_mesh.vertices, cage_mesh.faces, source_path="sphere_cage.obj")
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 32, 32, 45.0)
    return splats, cage, camera


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_rig_deform_matches_one_shot_deform_and_names_the_cage(scene):
    splats, cage, _ = scene
    rig = CageRig(splats, cage, device="cpu")
    stretched = cage.vertices * [1.3, 0.8, 1.0]
    by_rig, report, on_device = rig.deform(stretched)
    one_shot, one_shot_report = deform(splats, cage, stretched, device="cpu")
    np.testing.assert_array_equal(by_rig.means, one_shot.means)
    np.testing.assert_array_equal(by_rig.sh, one_shot.sh)
    assert report.summary() == one_shot_report.summary()
    np.testing.assert_allclose(on_device.means.numpy(), by_rig.means, atol=1e-6)
    rest, _, _ = rig.deform(cage.vertices)  # the rest cage gives the rest splats back
    np.testing.assert_allclose(rest.means, splats.means, atol=2e-6)
    np.testing.assert_allclose(rest.log_scales, splats.log_scales, atol=1e-5)
    with pytest.raises(CageError, match="sphere_cage.obj"):
        CageRig(splats, Cage(cage.vertices + 10.0, cage.faces, source_path="sphere_cage.obj"), device="cpu")


def test_rig_render_of_the_rest_pose_is_the_host_render(scene):
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cpu")
    image = rig.render(camera).numpy()
    reference = render(splats, camera, device="cpu")
    np.testing.assert_allclose(image.rgb, reference.rgb, atol=1e-6)
    np.testing.assert_allclose(image.alpha, reference.alpha, atol=1e-6)
    assert rig.render(camera).numpy(depth=False).depth is None


def test_transfers_per_iteration_and_per_export(scene, monkeypatch, tmp_path):
    """No host round trip in an iteration on the CPU but the rasterizer's one pair count; an export (result and
    every output file) in at most eight copies; a rig deformation in four."""
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cpu")
    target = render(splats, camera, device="cpu").alpha
    deformer = Deformer(rig, camera, target)
    deformer.run(2, progress=False)  # compile and warm up
    counter = TransferCounter(monkeypatch)
    with counter.measure():
        deformer.step()
    assert counter.count <= 1, counter.calls
    with counter.measure():
        result = deformer.run(10, check_every=100, progress=False)
    # 10 iterations (a pair count each), the rest render (pair count, rgb, alpha), 1 history read, the result
    assert counter.count <= 10 + 3 + 1 + 7, counter.calls
    with counter.measure():
        deformer._result(10, 1.0, result.before, 0.0, 0.0)
        write_deformation_outputs(tmp_path / "out", result, camera, target, usd=False)
    assert counter.count <= 8, counter.calls
    with counter.measure():
        rig.deform(cage.vertices * 1.1)
    assert counter.count <= 4, counter.calls


def test_keys_share_one_binding(scene, monkeypatch):
    """An animation of K keys computes its coordinate tables and its Poisson factorisation once."""
    splats, cage, camera = scene
    tables, solvers = [], []
    compute = coordinates_module._compute_coordinates
    monkeypatch.setattr(
        coordinates_module, "_compute_coordinates", lambda *a, **k: tables.append(1) or compute(*a, **k)
    )
    solver_init = PoissonSolver.__init__
    monkeypatch.setattr(
        PoissonSolver, "__init__", lambda self, *a, **k: solvers.append(1) or solver_init(self, *a, **k)
    )
    rig = CageRig(splats, cage, coordinates="dense", device="cpu")
    keys = [
        Keyframe(float(frame), camera, render(deform(splats, cage, cage.vertices * [s, 1.0, 1.0])[0], camera).alpha)
        for frame, s in ((10, 1.15), (20, 0.9), (30, 1.25))
    ]
    tables.clear()
    solvers.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        animation = Animation.from_keyframes(rig, keys, iterations=8, progress=False)
    animation.splats_at(15.0)
    assert sorted(animation.keys) == [0.0, 10.0, 20.0, 30.0]
    assert len(tables) == 0 and len(solvers) == 1  # the rig's tables, one factorisation for keys and in-betweens


def test_write_deformation_outputs_renders_nothing(scene, monkeypatch, tmp_path):
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cpu")
    target = render(splats, camera, device="cpu").alpha
    result = Deformer(rig, camera, target).run(3, progress=False)

    def no_render(*args, **kwargs):
        raise AssertionError("the outputs must come from the result")

    monkeypatch.setattr("warpcage.rendering.Rasterizer.__call__", no_render)
    paths = write_deformation_outputs(tmp_path / "out", result, camera, target, usd=False)
    assert "after.png" in paths and "before.png" in paths
    with pytest.raises(OutputError):
        write_deformation_outputs(tmp_path / "out" / "after.png", result, camera, target, usd=False)


def test_half_tables_loop_reaches_the_float32_result(scene):
    """float16 copies of the dense tables in the loop (the CUDA default): the same optimisation to ~1e-3, and the
    final cage applied with the float32 tables; the CPU default keeps float32; recompute maps have no copies."""
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cpu", coordinates="dense")
    target = render(deform(splats, cage, cage.vertices * [1.3, 0.8, 1.0])[0], camera).alpha
    assert Deformer(rig, camera, target).table_precision == "float32"
    runs = {}
    for half in (False, True):
        deformer = Deformer(rig, camera, target, proxy=False, half_tables=half)
        assert deformer.table_precision == ("float16" if half else "float32")
        runs[half] = deformer.run(30, progress=False)
    full, half = runs[False], runs[True]
    assert half.metrics["table_precision"] == "float16" and full.metrics["table_precision"] == "float32"
    assert not np.array_equal(half.loss_history, full.loss_history)
    np.testing.assert_allclose(half.loss_history, full.loss_history, rtol=2e-2)
    np.testing.assert_allclose(half.cage_vertices, full.cage_vertices, atol=2e-3 * np.abs(cage.vertices).max())
    assert abs(half.metrics["iou_after"] - full.metrics["iou_after"]) < 0.01
    final, _, _ = rig.deform(half.cage_vertices)  # what run() returns: the float32 tables' deformation
    np.testing.assert_array_equal(half.splats.means, final.means)
    recompute = CageRig(splats, cage, device="cpu", coordinates="recompute")
    with pytest.raises(WarpcageError, match="dense coordinates"):
        Deformer(recompute, camera, target, proxy=False, half_tables=True)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_cuda_graph_step_matches_eager_launches(scene):
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cuda:0")
    target = render(deform(splats, cage, cage.vertices * [1.3, 0.8, 1.0])[0], camera).alpha
    eager = Deformer(rig, camera, target, cuda_graph=False).run(30, progress=False)
    graph = Deformer(rig, camera, target, cuda_graph=True).run(30, progress=False)
    assert graph.metrics["cuda_graph"] and not eager.metrics["cuda_graph"]
    np.testing.assert_allclose(graph.loss_history, eager.loss_history, rtol=1e-4)
    np.testing.assert_allclose(graph.cage_vertices, eager.cage_vertices, atol=1e-5)


def test_a_failed_automatic_graph_capture_falls_back_to_launches(scene, monkeypatch):
    """If capturing the step fails (an old driver, a term that syncs), the automatic choice warns once and the
    run goes on launch by launch with the same result; an explicit ``cuda_graph=True`` raises instead."""
    splats, cage, camera = scene
    rig = CageRig(splats, cage, device="cpu")
    target = render(deform(splats, cage, cage.vertices * [1.2, 1.0, 1.0])[0], camera).alpha
    expected = Deformer(rig, camera, target).run(5, progress=False)

    class FailingCapture:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            raise RuntimeError("capture not supported here")

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(wp, "ScopedCapture", FailingCapture)
    deformer = Deformer(rig, camera, target)
    deformer.cuda_graph = True  # as chosen automatically on a CUDA device
    with pytest.warns(WarpcageWarning, match="CUDA graph capture failed"):
        result = deformer.run(5, progress=False)
    assert not deformer.cuda_graph and result.metrics["cuda_graph"] is False
    np.testing.assert_array_equal(result.loss_history, expected.loss_history)
    forced = Deformer(rig, camera, target)
    forced.cuda_graph, forced._graph_chosen_automatically = True, False  # as with cuda_graph=True on CUDA
    with pytest.raises(WarpcageError, match="CUDA graph"):
        forced.step()
