"""The warp-lane helpers: the reduce-scatter of ten sums against numpy (CUDA), the ownership map of its sums
(a bijection onto the ten components), and the CPU's warp-of-one semantics."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warpcage.kernels.lanes import lane_index, scatter_component, vec10, warp_scatter_sum10


@wp.kernel(enable_backward=False)
def _scatter_sums_kernel(values: wp.array2d(dtype=float), sums: wp.array(dtype=float), owners: wp.array(dtype=int)):
    """Thread t reduce-scatters row t of ``values``; records its sum and the component it owns."""
    t = wp.tid()
    row = vec10(
        values[t, 0],
        values[t, 1],
        values[t, 2],
        values[t, 3],
        values[t, 4],
        values[t, 5],
        values[t, 6],
        values[t, 7],
        values[t, 8],
        values[t, 9],
    )
    sums[t] = warp_scatter_sum10(row)
    owners[t] = scatter_component(lane_index())


@wp.kernel(enable_backward=False)
def _components_kernel(owners: wp.array(dtype=int)):
    lane = wp.tid()
    owners[lane] = scatter_component(lane)


def test_each_component_has_exactly_one_owning_lane():
    """Over the 32 lanes the owned components are 0…9, each once; the other 22 lanes own none (-1)."""
    owners = wp.zeros(32, dtype=int, device="cpu")
    wp.launch(_components_kernel, dim=32, outputs=[owners], device="cpu")
    owned = owners.numpy()
    assert sorted(owned[owned >= 0].tolist()) == list(range(10))
    assert set(owned.tolist()) <= set(range(-1, 10))
    assert np.all(owned[1::2] == -1)  # the odd lane of each pair holds the same sum as its even partner


def test_a_cpu_thread_is_a_warp_of_one():
    """On the CPU the reduce-scatter returns the thread's own first component (sum over a warp of one)."""
    values = np.arange(20, dtype=np.float32).reshape(2, 10)
    sums = wp.zeros(2, dtype=float, device="cpu")
    owners = wp.zeros(2, dtype=int, device="cpu")
    wp.launch(
        _scatter_sums_kernel, dim=2, inputs=[wp.array(values, device="cpu")], outputs=[sums, owners], device="cpu"
    )
    np.testing.assert_array_equal(sums.numpy(), values[:, 0])
    np.testing.assert_array_equal(owners.numpy(), [0, 0])


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_warp_scatter_sums_equal_the_column_sums_on_cuda(rng):
    """Each owning lane of every warp returns that warp's column sum of its component (float64 reference)."""
    warps = 8
    values = rng.normal(size=(32 * warps, 10)).astype(np.float32)
    sums = wp.zeros(32 * warps, dtype=float, device="cuda:0")
    owners = wp.zeros(32 * warps, dtype=int, device="cuda:0")
    wp.launch(
        _scatter_sums_kernel,
        dim=32 * warps,
        inputs=[wp.array(values, device="cuda:0")],
        outputs=[sums, owners],
        device="cuda:0",
        block_dim=64,
    )
    got, owned = sums.numpy().reshape(warps, 32), owners.numpy().reshape(warps, 32)
    expected = values.astype(np.float64).reshape(warps, 32, 10).sum(axis=1)  # (warps, 10)
    for w in range(warps):
        lanes = np.flatnonzero(owned[w] >= 0)
        assert sorted(owned[w, lanes].tolist()) == list(range(10))
        np.testing.assert_allclose(got[w, lanes], expected[w, owned[w, lanes]], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got[w, lanes + 1], got[w, lanes])  # the odd partner holds the same sum
