"""Executors: local, processes and Ray solve keys to the same cages bit for bit on the CPU; a task that raises is
retried a bounded number of times, then reported by key name with the other keys kept; a rerun solves only what
is missing; the core never imports Ray."""

from __future__ import annotations

import dataclasses
import functools
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from warpcage import Camera, WarpcageError
from warpcage.batch import solve_keys
from warpcage.cage import Cage
from warpcage.executors import LocalExecutor, ProcessExecutor, RayExecutor, make_executor
from warpcage.mesh_splats import splats_from_mesh
from warpcage.rendering import render
from warpcage.rig import deform
from warpcage.solve import KeySolve, KeyStore, SceneInputs, SolveOptions, solve_key


@pytest.fixture(scope="module")
def case():
    """A 600-splat box in a subdivided box cage, a 64² view and three keys (wider, taller, narrower)."""
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.6])
    splats = splats_from_mesh(box.vertices, box.faces, n=600, seed=2)
    mesh = trimesh.creation.box(extents=[2.6, 1.6, 1.2]).subdivide()
    cage = Cage(mesh.vertices, mesh.faces)
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 64, 64, 45.0)
    scene = SceneInputs.of(splats, cage)
    options = SolveOptions(iterations=6)
    specs = []
    for index, scale in enumerate([(1.25, 1.0, 1.0), (1.0, 1.3, 1.0), (0.8, 1.0, 1.0)]):
        target = render(deform(splats, cage, cage.vertices * scale)[0], camera).alpha
        specs.append(KeySolve(f"k{index}", 4.0 * (index + 1), camera, target, scene.digest, options))
    return scene, specs


@pytest.fixture(scope="module")
def local_cages(case):
    scene, specs = case
    outcomes = list(LocalExecutor().run(specs, {scene.digest: scene}))
    assert [o.spec.name for o in outcomes] == ["k0", "k1", "k2"] and all(o.ok and o.attempts == 1 for o in outcomes)
    cages = {o.spec.name: o.result.cage_vertices for o in outcomes}
    assert not np.array_equal(cages["k0"], scene.cage.vertices)  # the solves moved the cage
    return cages


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster of 2 CPUs for this module; the test module's functions travel by value."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False, logging_level="WARNING")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def flaky_task(marker_dir, spec, scene, device):
    """Counts its attempts in a marker file per key; the key named ``bad`` always crashes."""
    with open(os.path.join(marker_dir, spec.name), "a") as handle:
        handle.write("x")
    if spec.name == "bad":
        raise RuntimeError("simulated worker crash")
    return solve_key(spec, scene, device)


def crashing_task(marker_dir, spec, scene, device):
    """Counts its attempts, then kills its worker process outright (as an out-of-memory kill would)."""
    with open(os.path.join(marker_dir, spec.name), "a") as handle:
        handle.write("x")
    os._exit(3)


def threads_reporting_task(marker_dir, spec, scene, device):
    """Writes the worker's WARPCAGE_CPU_THREADS next to its key, then solves."""
    with open(os.path.join(marker_dir, spec.name), "w") as handle:
        handle.write(os.environ.get("WARPCAGE_CPU_THREADS", "unset"))
    return solve_key(spec, scene, device)


def _by_name(outcomes):
    return {o.spec.name: o for o in outcomes}


def test_processes_equal_local_bit_for_bit(case, local_cages):
    scene, specs = case
    executor = ProcessExecutor(workers=2)
    assert executor.worker_devices(specs) == ["cpu", "cpu"]
    outcomes = _by_name(executor.run(specs, {scene.digest: scene}))
    assert sorted(outcomes) == ["k0", "k1", "k2"]
    for name, cage in local_cages.items():
        assert outcomes[name].ok, outcomes[name].error
        np.testing.assert_array_equal(outcomes[name].result.cage_vertices, cage)


def test_ray_equals_local_bit_for_bit_and_puts_the_scene_once(case, local_cages, ray_cluster, monkeypatch):
    scene, specs = case
    puts = []
    real_put = ray_cluster.put
    monkeypatch.setattr(ray_cluster, "put", lambda value, **kw: puts.append(type(value).__name__) or real_put(value))
    outcomes = _by_name(RayExecutor().run(specs, {scene.digest: scene}))
    assert puts == ["SceneInputs"]  # one object-store copy of the scene and rest cage for all three tasks
    for name, cage in local_cages.items():
        assert outcomes[name].ok, outcomes[name].error
        np.testing.assert_array_equal(outcomes[name].result.cage_vertices, cage)
    assert ray_cluster.is_initialized()  # a cluster the executor did not start is left running


def test_cpu_workers_share_the_cores(case, tmp_path, monkeypatch):
    """Two CPU workers launch their kernels from half the driver's host threads each (no oversubscription)."""
    from warpcage.parallel import cpu_threads

    scene, specs = case
    monkeypatch.delenv("WARPCAGE_CPU_THREADS", raising=False)
    executor = ProcessExecutor(workers=2, task=functools.partial(threads_reporting_task, str(tmp_path)))
    outcomes = _by_name(executor.run(specs[:2], {scene.digest: scene}))
    assert all(o.ok for o in outcomes.values())
    share = str(max(1, cpu_threads() // 2))
    assert [(tmp_path / s.name).read_text() for s in specs[:2]] == [share, share]


def test_a_key_is_solved_only_on_its_device_kind(case):
    scene, specs = case
    on_gpu = dataclasses.replace(specs[0], device="cuda:0")
    with pytest.raises(WarpcageError, match="a cuda key cannot be solved on cpu"):
        solve_key(on_gpu, scene, device="cpu")  # its digest names CUDA results: refused before any work


@pytest.mark.parametrize("kind", ["local", "processes", "ray"])
def test_a_raising_task_is_retried_then_reported_by_key_name(kind, case, local_cages, tmp_path, request):
    scene, specs = case
    bad = KeySolve("bad", 99.0, specs[0].camera, specs[0].target, scene.digest, specs[0].options)
    task = functools.partial(flaky_task, str(tmp_path))
    if kind == "local":
        executor = LocalExecutor(retries=2, task=task)
    elif kind == "processes":
        executor = ProcessExecutor(workers=2, retries=2, task=task)
    else:
        request.getfixturevalue("ray_cluster")
        executor = RayExecutor(retries=2, task=task)
    outcomes = _by_name(executor.run([bad, specs[0], specs[1]], {scene.digest: scene}))
    assert not outcomes["bad"].ok and outcomes["bad"].attempts == 3
    assert "key bad:" in outcomes["bad"].error and "simulated worker crash" in outcomes["bad"].error
    assert (tmp_path / "bad").read_text() == "xxx"  # 1 + 2 retries, no more
    for name in ("k0", "k1"):  # the other keys are kept, tried once
        assert outcomes[name].ok and outcomes[name].attempts == 1 and (tmp_path / name).read_text() == "x"
        np.testing.assert_array_equal(outcomes[name].result.cage_vertices, local_cages[name])


def test_a_dead_worker_is_a_failed_attempt_and_the_pool_starts_again(case, tmp_path):
    scene, specs = case
    executor = ProcessExecutor(workers=1, retries=1, task=functools.partial(crashing_task, str(tmp_path)))
    (outcome,) = executor.run(specs[:1], {scene.digest: scene})
    assert not outcome.ok and outcome.attempts == 2 and (tmp_path / "k0").read_text() == "xx"
    assert outcome.error.startswith("key k0: BrokenProcessPool")


def crash_on_bad_task(marker_dir, spec, scene, device):
    """Counts its attempts; the key named ``bad`` kills its worker, the others solve."""
    with open(os.path.join(marker_dir, spec.name), "a") as handle:
        handle.write("x")
    if spec.name == "bad":
        os._exit(3)
    return solve_key(spec, scene, device)


def test_a_dead_worker_fails_only_the_key_it_was_solving(case, tmp_path):
    """Keys queued behind the one that took its worker down are not charged: they all solve, each once."""
    scene, specs = case
    bad = dataclasses.replace(specs[0], name="bad")
    executor = ProcessExecutor(workers=1, retries=1, task=functools.partial(crash_on_bad_task, str(tmp_path)))
    outcomes = _by_name(executor.run([bad, *specs], {scene.digest: scene}))
    assert not outcomes["bad"].ok and outcomes["bad"].attempts == 2 and (tmp_path / "bad").read_text() == "xx"
    for spec in specs:
        assert outcomes[spec.name].ok and outcomes[spec.name].attempts == 1, outcomes[spec.name]
        assert (tmp_path / spec.name).read_text() == "x"


def test_an_input_error_is_reported_at_once_not_retried(case):
    scene, specs = case
    calls = []

    def refuse(spec, scene, device):
        calls.append(spec.name)
        raise WarpcageError("sketch.png: the target silhouette is empty")

    (outcome,) = LocalExecutor(retries=5, task=refuse).run(specs[:1], {scene.digest: scene})
    assert (
        calls == ["k0"]
        and outcome.attempts == 1
        and outcome.error == "key k0: sketch.png: the target silhouette is empty"
    )


def test_a_rerun_after_an_interruption_solves_only_what_is_missing(case, local_cages, tmp_path):
    scene, specs = case
    ran = []

    def counting(spec, scene, device):
        ran.append(spec.name)
        return solve_key(spec, scene, device)

    store = KeyStore(tmp_path / "keys")
    results, failures = solve_keys(LocalExecutor(task=counting), specs, {scene.digest: scene}, store, progress=False)
    assert ran == ["k0", "k1", "k2"] and not failures
    assert sorted(os.listdir(store.folder)) == sorted(f"key-{s.digest}.{ext}" for s in specs for ext in ("obj", "json"))
    for path in store.paths(specs[1].digest):  # as if the run had been killed before k1 was kept
        os.remove(path)
    ran.clear()
    again, failures = solve_keys(LocalExecutor(task=counting), specs, {scene.digest: scene}, store, progress=False)
    assert ran == ["k1"] and not failures
    assert [again[s.digest].cached for s in specs] == [True, False, True]
    for spec in specs:  # the cage read back from its OBJ is the solved one, bit for bit
        np.testing.assert_array_equal(again[spec.digest].cage_vertices, local_cages[spec.name])
    ran.clear()
    solve_keys(LocalExecutor(task=counting), specs, {scene.digest: scene}, store, progress=False)
    assert ran == []


def test_the_digest_covers_the_inputs_and_options_only(case):
    scene, specs = case
    spec = specs[0]
    same = KeySolve("renamed", 7.0, spec.camera, spec.target.copy(), scene.digest, SolveOptions(iterations=6))
    assert same.digest == spec.digest  # name and frame do not change the result
    other_target = spec.target.copy()
    other_target[0, 0] = 0.5
    changed = [
        KeySolve("k", 1, spec.camera, other_target, scene.digest, spec.options),
        KeySolve("k", 1, spec.camera, spec.target, scene.digest, SolveOptions(iterations=7)),
        KeySolve("k", 1, spec.camera, spec.target, scene.digest, spec.options, device="cuda:0"),
        KeySolve(
            "k",
            1,
            spec.camera,
            spec.target,
            SceneInputs.of(scene.splats, scene.cage.with_vertices(scene.cage.vertices * 1.01)).digest,
            spec.options,
        ),
    ]
    assert len({c.digest for c in changed} | {spec.digest}) == 5


def test_executor_settings_are_checked():
    with pytest.raises(WarpcageError, match="unknown executor"):
        make_executor("threads")
    with pytest.raises(WarpcageError, match="Ray address is for the ray executor"):
        make_executor("processes", address="ray://head:10001")
    with pytest.raises(WarpcageError, match="retries"):
        LocalExecutor(retries=-1)
    with pytest.raises(WarpcageError, match="iterations"):
        SolveOptions(iterations=0)


def test_the_core_does_not_import_ray():
    code = (
        "import sys, warpcage, warpcage.cli, warpcage.solve, warpcage.executors, warpcage.batch; "
        "warpcage.cli.build_parser(); assert 'ray' not in sys.modules, 'ray was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_cli_offers_exactly_the_executors():
    from warpcage.cli import build_parser
    from warpcage.executors import EXECUTORS

    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    for command in ("animate", "batch"):
        choices = {a.dest: a.choices for a in commands[command]._actions}
        assert tuple(choices["executor"]) == EXECUTORS == ("local", "processes", "ray")  # what docs/FARM.md names
    assert {"shot", "key"} <= {a.dest for a in commands["solve-key"]._actions}
