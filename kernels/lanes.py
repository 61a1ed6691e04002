"""CUDA warp-lane helpers: lane index, warp-wide sum / max / any through shuffles and ballots.

On the CPU every thread is a warp of one: the lane index is 0 and the reductions are the identity, so a kernel
written with them gives the same result on both devices (launch it with one lane per item on the CPU).
"""

import warp as wp


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return (int)(threadIdx.x & 31u);
#else
    return 0;
#endif
"""
)
def lane_index() -> int:
    """Index of this thread in its 32-wide CUDA warp; 0 on the CPU (each CPU thread is a warp of one)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    float v = x;
    for (int offset = 16; offset > 0; offset >>= 1)
        v += __shfl_xor_sync(0xffffffffu, v, offset);
    return v;
#else
    return x;
#endif
"""
)
def warp_sum(x: float) -> float:
    """Sum of ``x`` over the 32 lanes of the warp, returned to every lane (identity on the CPU).
    Every lane of the warp must call it."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    int v = x;
    for (int offset = 16; offset > 0; offset >>= 1) {
        int other = __shfl_xor_sync(0xffffffffu, v, offset);
        v = other > v ? other : v;
    }
    return v;
#else
    return x;
#endif
"""
)
def warp_max(x: int) -> int:
    """Maximum of ``x`` over the warp, returned to every lane (identity on the CPU)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return __ballot_sync(0xffffffffu, flag ? 1 : 0) != 0u;
#else
    return flag;
#endif
"""
)
def warp_any(flag: bool) -> bool:
    """True on every lane when ``flag`` is true on any lane of the warp (identity on the CPU)."""
