"""Row-parallel CPU launches (warpcage.parallel): the same results bit for bit as one launch, and the thread
count's one setting."""

from __future__ import annotations

import numpy as np
import pytest
from ref_cage import interior_points, make_cage

from warpcage.coordinates import CageMap, cage_coordinates, classify_points
from warpcage.errors import WarpcageError
from warpcage.parallel import MAX_CPU_THREADS, MIN_ROWS_PER_THREAD, cpu_threads


def test_cpu_threads_reads_the_environment(monkeypatch):
    monkeypatch.delenv("WARPCAGE_CPU_THREADS", raising=False)
    assert 1 <= cpu_threads() <= MAX_CPU_THREADS
    monkeypatch.setenv("WARPCAGE_CPU_THREADS", "3")
    assert cpu_threads() == 3
    for bad in ("0", "-2", "two", "1.5", str(MAX_CPU_THREADS + 1)):
        monkeypatch.setenv("WARPCAGE_CPU_THREADS", bad)
        with pytest.raises(WarpcageError, match="WARPCAGE_CPU_THREADS"):
            cpu_threads()


@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_split_launches_equal_one_launch(monkeypatch, rng, kind):
    """Classification, the dense tables, and the dense (float32 and float16) and recomputed maps, on 3 host
    threads (rows cut into 3 uneven slices; the float16 map's threads have two rows each, the last one) against 1:
    equal bit for bit."""
    cage = make_cage("bump")
    count = 6 * MIN_ROWS_PER_THREAD + 7
    x = interior_points("bump", count, rng)
    deformed = cage.vertices * np.array([1.2, 0.9, 1.0]) + 0.05 * rng.normal(size=cage.vertices.shape)
    results = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("WARPCAGE_CPU_THREADS", threads)
        winding, distance, nearest = classify_points(x, cage.vertices, cage.faces, device="cpu")
        tables = cage_coordinates(x, cage.vertices, cage.faces, kind=kind, device="cpu").numpy()
        maps = []
        for mode in ("dense", "recompute"):
            cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device="cpu")
            maps += [a.numpy() for a in cage_map.apply(deformed)]
            if mode == "dense":  # and the packed float16 copies
                maps += [a.numpy() for a in cage_map.apply(deformed, tables="float16")]
        results[threads] = [winding, distance, nearest, tables.phi, tables.psi, tables.grad_phi, tables.grad_psi, *maps]
    for one, split in zip(results["1"], results["3"]):
        assert one.shape == split.shape and np.array_equal(one, split)
    assert np.abs(results["3"][-1]).max() > 0.5  # the Jacobians are there, not zeros


def _cage_map_gradients(cage_map, deformed, weights, tables="float32"):
    """∂(Σ w_f·f + Σ w_J·J)/∂(deformed cage vertices) through the map's taped apply."""
    import warp as wp

    dv = wp.array(deformed.astype(np.float32), dtype=wp.vec3, device="cpu", requires_grad=True)
    tape = wp.Tape()
    with tape:
        means, jacobians = cage_map.apply(dv, tables=tables)
    tape.backward(
        grads={
            means: wp.array(weights[0], dtype=wp.vec3, device="cpu"),
            jacobians: wp.array(weights[1], dtype=wp.mat33, device="cpu"),
        }
    )
    return dv.grad.numpy().copy()


@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_split_sums_are_the_same_on_any_number_of_threads(monkeypatch, rng, kind):
    """The CPU adjoints that accumulate (the dense map's row kernel, the recomputed map's chunk kernels, the
    compositing backward) run in chunks set by the problem's size alone, each into its own sums: 1, 2 and 3 host
    threads give the same gradients bit for bit, and they match one unchunked launch to float32 summation order."""
    import warp as wp

    from warpcage import Camera, GaussianSplats
    from warpcage.parallel import MAX_SUM_CHUNKS, sum_chunks
    from warpcage.rendering import Rasterizer

    cage = make_cage("bump")
    count = 4 * MIN_ROWS_PER_THREAD + 3
    x = interior_points("bump", count, rng)
    deformed = cage.vertices * np.array([1.2, 0.9, 1.0]) + 0.05 * rng.normal(size=cage.vertices.shape)
    weights = (rng.normal(size=(count, 3)).astype(np.float32), rng.normal(size=(count, 3, 3)).astype(np.float32))
    n = 300
    splats = GaussianSplats(
        rng.uniform(-1, 1, (n, 3)),
        rng.normal(size=(n, 4)),
        np.log(rng.uniform(0.05, 0.2, (n, 3))),
        rng.uniform(-1, 1, n),
        0.3 * rng.normal(size=(n, 16, 3)),
    )
    cam = Camera.look_at([0.3, 0.2, -4.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], 128, 96, 50.0)  # 8 × 6 tiles
    assert sum_chunks(48, 8, 1) == 6 and sum_chunks(10**6, 1, 1) == MAX_SUM_CHUNKS

    def render_with_gradients() -> list[np.ndarray]:
        """rgb, alpha, depth, the four inputs' gradients for unit image adjoints, and the blending weights."""
        arrays = [
            wp.array(a.astype(np.float32), dtype=t, device="cpu", requires_grad=True)
            for a, t in (
                (splats.means, wp.vec3),
                (splats.covariances(), wp.mat33),
                (splats.opacities, wp.float32),
                (splats.sh, wp.vec3),
            )
        ]
        rasterizer = Rasterizer()
        tape = wp.Tape()
        with tape:
            out = rasterizer(*arrays, cam, sh_degree=3)
        tape.backward(
            grads={
                out.rgb: wp.ones((96, 128), dtype=wp.vec3, device="cpu"),
                out.alpha: wp.ones((96, 128), dtype=float, device="cpu"),
                out.depth: wp.ones((96, 128), dtype=float, device="cpu"),
            }
        )
        images = [out.rgb.numpy().copy(), out.alpha.numpy().copy(), out.depth.numpy().copy()]
        return images + [a.grad.numpy().copy() for a in arrays] + [rasterizer.blending_weights().numpy()]

    results = {}
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("WARPCAGE_CPU_THREADS", threads)
        grads = []
        for mode in ("dense", "recompute"):
            cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device="cpu")
            grads.append(_cage_map_gradients(cage_map, deformed, weights))
        results[threads] = grads + render_with_gradients()
    for threads in ("2", "3"):
        for one, split in zip(results["1"], results[threads]):
            assert one.shape == split.shape and np.array_equal(one, split)
    assert np.abs(results["1"][-5]).max() > 0.0  # the means' gradients are there

    # and the chunked sums are those of one launch, to rounding (the images exactly)
    monkeypatch.setattr("warpcage.parallel.MAX_SUM_CHUNKS", 1)
    for mode, chunked in zip(("dense", "recompute"), results["3"][:2]):
        whole = _cage_map_gradients(CageMap(x, cage, kind=kind, coordinates=mode, device="cpu"), deformed, weights)
        np.testing.assert_allclose(chunked, whole, rtol=1e-4, atol=1e-4 * np.abs(whole).max())
    whole = render_with_gradients()
    for index, (chunked, one) in enumerate(zip(results["3"][2:], whole)):
        if index < 3:
            assert np.array_equal(chunked, one)
        else:
            np.testing.assert_allclose(chunked, one, rtol=1e-4, atol=1e-5 * np.abs(one).max())
