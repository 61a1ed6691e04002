"""The warp-lane helpers: the reduce-scatter of ten sums against numpy (CUDA), the ownership map of its sums
(a bijection onto the ten components), the CPU's warp-of-one semantics, and a warp's copy of array rows through
shared memory and back (CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warpcage.kernels.lanes import (
    block_sync,
    lane_index,
    scatter_component,
    shared_load_vec4,
    shared_store_vec4,
    stage_warp_rows,
    unstage_warp_rows,
    vec10,
    warp_scatter_sum10,
)

#: Floats between two staged rows in the tests' shared buffer (odd, as the SH kernels').
_PITCH = 49


@wp.func_native(
    f"""
#if defined(__CUDA_ARCH__)
    __shared__ float4 rows[32 * {_PITCH} / 4 + 1];
    return (uint64_t)rows;
#else
    return 0;
#endif
"""
)
def _test_stage() -> wp.uint64:
    """A block's shared buffer of 32 rows of ``_PITCH`` floats, 16-byte aligned (CUDA; 0 on the CPU)."""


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
def _copy_rows_through_the_stage_kernel(
    rows: wp.array2d(dtype=wp.vec3), count: int, floats: int, copies: wp.array2d(dtype=wp.vec3)
):
    """One warp stages the leading ``floats`` floats of rows 2 … 2 + count − 1 of ``rows`` and writes them back
    into the same rows of ``copies``."""
    stage = _test_stage()
    stage_warp_rows(rows, 2, count, floats, _PITCH, stage)
    unstage_warp_rows(copies, 2, count, floats, _PITCH, stage)


def _copy_rows_through_the_stage(rows: wp.array, count: int, floats: int, copies: wp.array) -> None:
    """Launch one warp of :func:`_copy_rows_through_the_stage_kernel` (CUDA)."""
    wp.launch(
        _copy_rows_through_the_stage_kernel,
        dim=32,
        inputs=[rows, count, floats],
        outputs=[copies],
        device="cuda:0",
        block_dim=32,
    )


@wp.kernel(enable_backward=False)
def _vec4_round_trip_kernel(values: wp.array(dtype=wp.vec4), out: wp.array(dtype=wp.vec4)):
    """Thread t stores its vec4 in 16-byte slot t of the shared buffer; after a barrier it reads slot 31 − t."""
    t = wp.tid()
    stage = _test_stage()
    shared_store_vec4(stage, t, values[t])
    block_sync()
    out[t] = shared_load_vec4(stage, 31 - t)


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


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("floats", [3, 12, 27, 48, 6])  # the SH degrees' row lengths, and one of the generic loop
@pytest.mark.parametrize("count", [1, 13, 32])
def test_a_warp_copies_rows_through_shared_memory_and_back_on_cuda(rng, floats, count):
    """stage_warp_rows then unstage_warp_rows copy exactly the leading ``floats`` floats of ``count`` rows (of a
    strided view) and nothing else."""
    wide = rng.normal(size=(40, 20, 3)).astype(np.float32)
    rows = wp.array(wide, dtype=wp.vec3, device="cuda:0")[:, 2:18]  # 16 vec3 a row, row stride 20
    start = rng.normal(size=(40, 20, 3)).astype(np.float32)
    copies_whole = wp.array(start, dtype=wp.vec3, device="cuda:0")
    copies = copies_whole[:, 2:18]
    _copy_rows_through_the_stage(rows, count, floats, copies)
    expected = start.copy()
    flat = expected[:, 2:18].reshape(40, 48)
    flat[2 : 2 + count, :floats] = wide[2 : 2 + count, 2:18].reshape(count, 48)[:, :floats]
    expected[:, 2:18] = flat.reshape(40, 16, 3)
    np.testing.assert_array_equal(copies_whole.numpy(), expected)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("floats", [12, 48])  # the row lengths whose rows, end to end, are copied as 16-byte vectors
@pytest.mark.parametrize("count", [13, 32])  # a partial warp takes the float-by-float loop
def test_a_warp_copies_contiguous_rows_in_vectors_and_back_on_cuda(rng, floats, count):
    """For a contiguous array whose rows are exactly ``floats`` floats (degree 3 or 1), the stage holds the same rows
    as the float-by-float copy does, and the copy back writes exactly those rows."""
    wide = rng.normal(size=(40, floats // 3, 3)).astype(np.float32)
    rows = wp.array(wide, dtype=wp.vec3, device="cuda:0")
    start = rng.normal(size=(40, floats // 3, 3)).astype(np.float32)
    copies = wp.array(start, dtype=wp.vec3, device="cuda:0")
    _copy_rows_through_the_stage(rows, count, floats, copies)
    expected = start.copy()
    expected[2 : 2 + count] = wide[2 : 2 + count]
    np.testing.assert_array_equal(copies.numpy(), expected)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_shared_vec4_stores_and_loads_round_trip_on_cuda(rng):
    """Each thread's 16-byte store is read back whole by another thread after a barrier."""
    values = rng.normal(size=(32, 4)).astype(np.float32)
    out = wp.zeros(32, dtype=wp.vec4, device="cuda:0")
    wp.launch(
        _vec4_round_trip_kernel,
        dim=32,
        inputs=[wp.array(values, dtype=wp.vec4, device="cuda:0")],
        outputs=[out],
        device="cuda:0",
        block_dim=32,
    )
    np.testing.assert_array_equal(out.numpy(), values[::-1])
