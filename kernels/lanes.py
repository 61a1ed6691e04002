"""CUDA warp-lane and thread-block helpers: lane index, warp-wide sum / max / any through shuffles and ballots, a
warp reduce-scatter of ten sums, block barriers, block-wide ``and`` and ``max``, loads and stores through a
block's shared memory, a warp's coalesced copy of array rows to and from shared memory, and 16-byte vector loads.

On the CPU every thread is a warp of one and a block of one: the lane index is 0, the reductions are the
identity and the barriers do nothing, so a kernel written with them computes the same sums on both devices, in
another order (launch it with one lane per item on the CPU). Shared memory exists only on CUDA: :func:`on_cuda` tells a
kernel which path to take.
"""

import warp as wp

#: Threads of a CUDA warp; a kernel that reduces over warps is launched over a multiple of it.
WARP_SIZE = wp.constant(32)

#: Ten floats, the values that :func:`warp_scatter_sum10` sums over a warp.
vec10 = wp.types.vector(length=10, dtype=wp.float32)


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
""",
    adj_snippet="""
#if defined(__CUDA_ARCH__)
    float g = adj_ret;
    for (int offset = 16; offset > 0; offset >>= 1)
        g += __shfl_xor_sync(0xffffffffu, g, offset);
    adj_x += g;
#else
    adj_x += adj_ret;
#endif
""",
)
def warp_sum(x: float) -> float:
    """Sum of ``x`` over the 32 lanes of the warp, returned to every lane (identity on the CPU).
    Every lane of the warp must call it. Differentiable: each lane's adjoint is the warp's sum of the result's
    adjoints (a Tape's backward needs whole warps too)."""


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
    float v = x;
    for (int offset = 16; offset > 0; offset >>= 1)
        v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, offset));
    return v;
#else
    return x;
#endif
"""
)
def warp_max_float(x: float) -> float:
    """Maximum of the float ``x`` over the warp, returned to every lane (identity on the CPU)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return __popc(__ballot_sync(0xffffffffu, flag ? 1 : 0));
#else
    return flag ? 1 : 0;
#endif
"""
)
def warp_count(flag: bool) -> int:
    """Number of lanes of the warp whose ``flag`` is true, returned to every lane (0 or 1 on the CPU).
    Every lane of the warp must call it."""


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


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return true;
#else
    return false;
#endif
"""
)
def on_cuda() -> bool:
    """True when the kernel runs on a CUDA device, False on the CPU."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    __syncthreads();
#endif
"""
)
def block_sync():
    """Barrier of the thread block (no-op on the CPU). Every thread of the block must reach it."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return __syncthreads_and(flag ? 1 : 0) != 0;
#else
    return flag;
#endif
"""
)
def block_all(flag: bool) -> bool:
    """True on every thread when ``flag`` is true on all threads of the block; also a barrier (identity on the
    CPU). Every thread of the block must call it."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    __shared__ int block_maximum;
    int v = x;
    for (int offset = 16; offset > 0; offset >>= 1) {
        int other = __shfl_xor_sync(0xffffffffu, v, offset);
        v = other > v ? other : v;
    }
    if (threadIdx.x == 0)
        block_maximum = v;
    __syncthreads();
    if ((threadIdx.x & 31u) == 0u && threadIdx.x != 0u)
        atomicMax(&block_maximum, v);
    __syncthreads();
    int result = block_maximum;
    __syncthreads();
    return result;
#else
    return x;
#endif
"""
)
def block_max(x: int) -> int:
    """Maximum of ``x`` over the thread block, returned to every thread (identity on the CPU). Every thread of
    the block must call it; the block size must be a multiple of 32."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    ((float*)stage)[index] = value;
#endif
"""
)
def shared_store(stage: wp.uint64, index: int, value: float):
    """Write ``value`` at float ``index`` of a shared-memory buffer whose address is ``stage`` (CUDA only)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return ((const float*)stage)[index];
#else
    return 0.0f;
#endif
"""
)
def shared_load(stage: wp.uint64, index: int) -> float:
    """The float at ``index`` of a shared-memory buffer whose address is ``stage`` (CUDA only; 0 on the CPU)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    reinterpret_cast<float4*>(stage)[index] = make_float4(value.c[0], value.c[1], value.c[2], value.c[3]);
#endif
"""
)
def shared_store_vec4(stage: wp.uint64, index: int, value: wp.vec4):
    """Write ``value`` at 16-byte slot ``index`` of a 16-byte aligned shared-memory buffer at ``stage``, in one
    store (CUDA only)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    const float4 q = reinterpret_cast<const float4*>(stage)[index];
    return wp::vec_t<4, wp::float32>(q.x, q.y, q.z, q.w);
#else
    return wp::vec_t<4, wp::float32>();
#endif
"""
)
def shared_load_vec4(stage: wp.uint64, index: int) -> wp.vec4:
    """The vec4 at 16-byte slot ``index`` of a 16-byte aligned shared-memory buffer at ``stage``, in one load (CUDA
    only; zeros on the CPU)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    ((int*)stage)[index] = value;
#endif
"""
)
def shared_store_int(stage: wp.uint64, index: int, value: int):
    """Write the int ``value`` at slot ``index`` of a shared-memory buffer at ``stage`` (CUDA only)."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return ((const int*)stage)[index];
#else
    return 0;
#endif
"""
)
def shared_load_int(stage: wp.uint64, index: int) -> int:
    """The int at slot ``index`` of a shared-memory buffer at ``stage`` (CUDA only; 0 on the CPU)."""


@wp.func_native(
    r"""
#if defined(__CUDA_ARCH__)
    __syncwarp();  // every lane is done with what the stage held
    const char* data = (const char*)rows.data;
    float* s = (float*)stage;
    const int lane = (int)(threadIdx.x & 31u);
    // Rows that lie end to end, 16-byte aligned (a contiguous array of degree-3 or degree-1 rows, all 32 of the warp):
    // lane l loads 16-byte vectors l, l + 32, ... of the warp's span, all at once (F / 4 loads in flight a lane),
    // then spreads them over the stage's rows (a vector never straddles two rows: F is a multiple of 4).
    const char* span = data + (size_t)first * rows.strides[0];
    const bool packed = count == 32 && rows.strides[1] == 12 && rows.strides[0] == 4 * floats &&
                        (((unsigned long long)span) & 15ull) == 0;
#define WARPCAGE_STAGE_VECTORS(F)                                                                                \
    {                                                                                                            \
        float4 v[(F) / 4];                                                                                       \
        _Pragma("unroll") for (int m = 0; m < (F) / 4; ++m) v[m] = ((const float4*)span)[lane + 32 * m];          \
        _Pragma("unroll") for (int m = 0; m < (F) / 4; ++m) {                                                     \
            const int q = 4 * (lane + 32 * m), row = q / (F);                                                    \
            float* d = s + row * pitch + (q - row * (F));                                                        \
            d[0] = v[m].x; d[1] = v[m].y; d[2] = v[m].z; d[3] = v[m].w;                                          \
        }                                                                                                        \
    }
    if (packed && floats == 48) WARPCAGE_STAGE_VECTORS(48)
    else if (packed && floats == 12) WARPCAGE_STAGE_VECTORS(12)
    else  // lane l copies floats l, l + 32, ... of the rows laid end to end (a loop unrolled by eight for each
          // row length was slower: 0.131 against 0.096 ms at 268k splats, H100, session 13)
        for (int q = lane; q < count * floats; q += 32) {
            const int row = q / floats, column = q - row * floats, k = column / 3;
            const char* entry = data + (size_t)(first + row) * rows.strides[0] + (size_t)k * rows.strides[1];
            s[row * pitch + column] = ((const float*)entry)[column - 3 * k];
        }
#undef WARPCAGE_STAGE_VECTORS
    __syncwarp();
#endif
"""
)
def stage_warp_rows(rows: wp.array2d(dtype=wp.vec3), first: int, count: int, floats: int, pitch: int, stage: wp.uint64):
    """After a warp barrier (the lanes are done with what the stage held), the warp copies the leading ``floats``
    floats (``floats`` / 3 vec3 entries) of rows ``first`` … ``first + count − 1`` of ``rows`` into shared memory at
    ``stage``, row r at float r · ``pitch`` (an odd pitch puts the 32 lanes' reads of one column in 32 banks), then
    waits for the warp again. Every lane must call it; reads and writes are coalesced for a contiguous array.
    Nothing on the CPU."""


@wp.func_native(
    r"""
#if defined(__CUDA_ARCH__)
    __syncwarp();
    char* data = (char*)rows.data;
    const float* s = (const float*)stage;
    const int lane = (int)(threadIdx.x & 31u);
    char* span = data + (size_t)first * rows.strides[0];  // the rows laid end to end: as stage_warp_rows does
    const bool packed = count == 32 && rows.strides[1] == 12 && rows.strides[0] == 4 * floats &&
                        (((unsigned long long)span) & 15ull) == 0;
#define WARPCAGE_UNSTAGE_VECTORS(F)                                                                              \
    {                                                                                                            \
        float4 v[(F) / 4];                                                                                       \
        _Pragma("unroll") for (int m = 0; m < (F) / 4; ++m) {                                                     \
            const int q = 4 * (lane + 32 * m), row = q / (F);                                                    \
            const float* d = s + row * pitch + (q - row * (F));                                                  \
            v[m] = make_float4(d[0], d[1], d[2], d[3]);                                                          \
        }                                                                                                        \
        _Pragma("unroll") for (int m = 0; m < (F) / 4; ++m) ((float4*)span)[lane + 32 * m] = v[m];                \
    }
    if (packed && floats == 48) WARPCAGE_UNSTAGE_VECTORS(48)
    else if (packed && floats == 12) WARPCAGE_UNSTAGE_VECTORS(12)
    else
        for (int q = lane; q < count * floats; q += 32) {
            const int row = q / floats, column = q - row * floats, k = column / 3;
            char* entry = data + (size_t)(first + row) * rows.strides[0] + (size_t)k * rows.strides[1];
            ((float*)entry)[column - 3 * k] = s[row * pitch + column];
        }
#undef WARPCAGE_UNSTAGE_VECTORS
#endif
"""
)
def unstage_warp_rows(
    rows: wp.array2d(dtype=wp.vec3), first: int, count: int, floats: int, pitch: int, stage: wp.uint64
):
    """The inverse of :func:`stage_warp_rows`: after a warp barrier, the warp writes its staged rows back to
    ``rows``. Every lane must call it. Nothing on the CPU."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    return __shfl_sync(0xffffffffu, x, lane);
#else
    return x;
#endif
"""
)
def warp_broadcast(x: int, lane: int) -> int:
    """The value of ``x`` held by lane ``lane`` of the warp, returned to every lane (identity on the CPU).
    Every lane of the warp must call it."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    // Butterfly reduce-scatter: at each step a lane keeps one half of its partial sums and adds its partner's
    // copy of that half (sending the other half), so 10 sums take 5 + 3 + 2 + 1 + 1 shuffles, not 50.
    const unsigned lane = threadIdx.x & 31u;
    const unsigned full = 0xffffffffu;
    float h[5];
    const bool b4 = (lane & 16u) != 0u;
    for (int k = 0; k < 5; ++k) {
        float keep = b4 ? values.c[5 + k] : values.c[k];
        float send = b4 ? values.c[k] : values.c[5 + k];
        h[k] = keep + __shfl_xor_sync(full, send, 16);
    }
    float q[3];
    const bool b3 = (lane & 8u) != 0u;
    for (int k = 0; k < 3; ++k) {
        float low = h[k];
        float high = k + 3 < 5 ? h[k + 3] : 0.0f;
        float keep = b3 ? high : low;
        float send = b3 ? low : high;
        q[k] = keep + __shfl_xor_sync(full, send, 8);
    }
    float r[2];
    const bool b2 = (lane & 4u) != 0u;
    for (int k = 0; k < 2; ++k) {
        float low = q[k];
        float high = k + 2 < 3 ? q[k + 2] : 0.0f;
        float keep = b2 ? high : low;
        float send = b2 ? low : high;
        r[k] = keep + __shfl_xor_sync(full, send, 4);
    }
    const bool b1 = (lane & 2u) != 0u;
    float s = (b1 ? r[1] : r[0]) + __shfl_xor_sync(full, b1 ? r[0] : r[1], 2);
    return s + __shfl_xor_sync(full, s, 1);
#else
    return values.c[0];
#endif
"""
)
def warp_scatter_sum10(values: vec10) -> float:
    """Reduce-scatter of ten sums over the 32 lanes of a warp: returns the warp's sum of component
    :func:`scatter_component` (lane) of ``values`` (meaningless where that is -1). Every lane must call it.
    On the CPU (a warp of one) it returns ``values[0]``; sum every component there instead. Forward only: it
    has no adjoint (use it in ``enable_backward=False`` kernels)."""


@wp.func
def scatter_component(lane: int) -> int:
    """Which component's warp sum :func:`warp_scatter_sum10` returns on ``lane``, -1 for none: the even lanes
    of the 16 pairs, 10 of which hold a real component (component = 5·b4 + 3·b3 + 2·b2 + b1 of the lane's bits
    b4…b0; the others hold padding), so that each sum is owned by exactly one lane."""
    if lane % 2 != 0:
        return -1
    b1 = (lane / 2) % 2
    b2 = (lane / 4) % 2
    b3 = (lane / 8) % 2
    b4 = (lane / 16) % 2
    within = 3 * b3 + 2 * b2 + b1
    if 2 * b2 + b1 >= 3 or within >= 5:
        return -1
    return 5 * b4 + within


@wp.func
def warp_sum_vec3(v: wp.vec3) -> wp.vec3:
    """:func:`warp_sum` of each component of ``v``."""
    return wp.vec3(warp_sum(v[0]), warp_sum(v[1]), warp_sum(v[2]))


@wp.func
def warp_sum_mat33(m: wp.mat33) -> wp.mat33:
    """:func:`warp_sum` of each entry of ``m``."""
    return wp.matrix_from_rows(warp_sum_vec3(m[0]), warp_sum_vec3(m[1]), warp_sum_vec3(m[2]))


@wp.func_native(
    """
    const wp::vec_t<4, wp::float32>* v = wp::address(vectors, i);
#if defined(__CUDA_ARCH__)
    const float4 q = *reinterpret_cast<const float4*>(v);  // one 16-byte load (the array is 16-byte aligned)
    return wp::vec_t<4, wp::float32>(q.x, q.y, q.z, q.w);
#else
    return *v;
#endif
"""
)
def load_vec4(vectors: wp.array(dtype=wp.vec4), i: int) -> wp.vec4:
    """``vectors[i]`` read with one 16-byte load on CUDA (Warp's own vec4 read is four 4-byte loads); the array must
    be 16-byte aligned (a contiguous one from ``wp.empty``/``wp.zeros``)."""
