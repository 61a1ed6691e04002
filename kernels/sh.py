"""Real spherical harmonics of the 3DGS renderer, degrees 0–3, and the view-dependent colour kernel.

Basis and band order are those of the reference 3DGS code (Kerbl et al. 2023, ``forward.cu``
``computeColorFromSH``): index 0 is the DC term, band 1 is ordered (−y, +z, −x), bands 2 and 3 follow the
same real-SH convention. Coefficients are raw: colour = max(Σ_k c_k Y_k(dir) + 0.5, 0).

The colour kernel has a hand-written adjoint, ``evaluate_sh_colors_backward_kernel`` (gradients flow to the
coefficients and, through the view direction, to the splat centres): each thread owns its splat's row of
coefficients, so it accumulates their gradients with plain loads and stores instead of the atomics of Warp's
generated adjoint. On CUDA both kernels read (and the adjoint writes) the rows through shared memory, a warp's 32
rows at a time (see "coefficient rows" below).
"""

import warp as wp

from warpcage.kernels.lanes import (
    WARP_SIZE,
    lane_index,
    on_cuda,
    shared_load,
    shared_store,
    stage_warp_rows,
    unstage_warp_rows,
)

SH_C0 = wp.constant(0.28209479177387814)
SH_C1 = wp.constant(0.4886025119029199)
SH_C2_0 = wp.constant(1.0925484305920792)
SH_C2_1 = wp.constant(-1.0925484305920792)
SH_C2_2 = wp.constant(0.31539156525252005)
SH_C2_3 = wp.constant(-1.0925484305920792)
SH_C2_4 = wp.constant(0.5462742152960396)
SH_C3_0 = wp.constant(-0.5900435899266435)
SH_C3_1 = wp.constant(2.890611442640554)
SH_C3_2 = wp.constant(-0.4570457994644658)
SH_C3_3 = wp.constant(0.3731763325901154)
SH_C3_4 = wp.constant(-0.4570457994644658)
SH_C3_5 = wp.constant(1.445305721320277)
SH_C3_6 = wp.constant(-0.5900435899266435)


vec5 = wp.types.vector(length=5, dtype=float)
vec7 = wp.types.vector(length=7, dtype=float)


@wp.func
def sh_band1(d: wp.vec3) -> wp.vec3:
    """Band-1 basis values (Y_1, Y_2, Y_3) of the 3DGS real SH at unit direction d."""
    return wp.vec3(-SH_C1 * d[1], SH_C1 * d[2], -SH_C1 * d[0])


@wp.func
def sh_band2(d: wp.vec3) -> vec5:
    """Band-2 basis values (Y_4 … Y_8) at unit direction d."""
    x = d[0]
    y = d[1]
    z = d[2]
    return vec5(
        SH_C2_0 * x * y,
        SH_C2_1 * y * z,
        SH_C2_2 * (2.0 * z * z - x * x - y * y),
        SH_C2_3 * x * z,
        SH_C2_4 * (x * x - y * y),
    )


@wp.func
def sh_band3(d: wp.vec3) -> vec7:
    """Band-3 basis values (Y_9 … Y_15) at unit direction d."""
    x = d[0]
    y = d[1]
    z = d[2]
    xx = x * x
    yy = y * y
    zz = z * z
    return vec7(
        SH_C3_0 * y * (3.0 * xx - yy),
        SH_C3_1 * x * y * z,
        SH_C3_2 * y * (4.0 * zz - xx - yy),
        SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        SH_C3_4 * x * (4.0 * zz - xx - yy),
        SH_C3_5 * z * (xx - yy),
        SH_C3_6 * x * (xx - 3.0 * yy),
    )


@wp.func
def sh_band1_gradient(d: wp.vec3, w: wp.vec3) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 1 (k = 1 … 3), the gradient with respect to d of the weighted basis."""
    return wp.vec3(-SH_C1 * w[2], -SH_C1 * w[0], SH_C1 * w[1])


@wp.func
def sh_band2_gradient(d: wp.vec3, w: vec5) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 2 (k = 4 … 8)."""
    x = d[0]
    y = d[1]
    z = d[2]
    return (
        w[0] * SH_C2_0 * wp.vec3(y, x, 0.0)
        + w[1] * SH_C2_1 * wp.vec3(0.0, z, y)
        + w[2] * SH_C2_2 * wp.vec3(-2.0 * x, -2.0 * y, 4.0 * z)
        + w[3] * SH_C2_3 * wp.vec3(z, 0.0, x)
        + w[4] * SH_C2_4 * wp.vec3(2.0 * x, -2.0 * y, 0.0)
    )


@wp.func
def sh_band3_gradient(d: wp.vec3, w: vec7) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 3 (k = 9 … 15)."""
    x = d[0]
    y = d[1]
    z = d[2]
    xx = x * x
    yy = y * y
    zz = z * z
    return (
        w[0] * SH_C3_0 * wp.vec3(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0)
        + w[1] * SH_C3_1 * wp.vec3(y * z, x * z, x * y)
        + w[2] * SH_C3_2 * wp.vec3(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z)
        + w[3] * SH_C3_3 * wp.vec3(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy)
        + w[4] * SH_C3_4 * wp.vec3(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z)
        + w[5] * SH_C3_5 * wp.vec3(2.0 * x * z, -2.0 * y * z, xx - yy)
        + w[6] * SH_C3_6 * wp.vec3(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0)
    )


@wp.func
def view_direction(mean: wp.vec3, camera_position: wp.vec3) -> wp.vec3:
    """normalise(mean − camera_position); +z for a splat exactly at the camera centre."""
    offset = mean - camera_position
    distance = wp.length(offset)
    if distance > 1.0e-20:
        return offset / distance
    return wp.vec3(0.0, 0.0, 1.0)


# ---------------------------------------------------------------- coefficient rows, staged per warp on CUDA
# A splat's degree-3 row is 16 vec3 = 192 bytes, so a warp whose lanes read or write their own rows k by k touches 32
# cache lines an access. On CUDA each warp of both colour kernels therefore first copies its 32 splats' rows (the
# (degree + 1)² coefficients in use) into shared memory, coalesced, and reads its coefficients from there; the
# adjoint then does the same with the gradient rows, adds to them in shared memory and writes them back coalesced.
# Where a warp's rows lie end to end, 16-byte aligned (a contiguous degree-3 or degree-1 array), the copies move
# 16-byte vectors, all of a lane's at once: the adjoint took 0.483 ms at 1M splats with copies of one float a lane
# and eight in flight, 0.237 with them (H100, session 13), and the forward 0.123 ms staged against 0.156 reading its
# rows in place. On the CPU each thread reads and writes its row in place. Launch both colour kernels over N rounded
# up to a multiple of 32 threads (whole warps) with block_dim ``SH_BLOCK_THREADS`` (their launch bounds refuse
# larger blocks).
#: Threads of a block of the colour kernels on CUDA (four warps).
SH_BLOCK_THREADS = wp.constant(128)
# also the module's default block size, the one Warp loads before a CUDA graph capture
wp.set_module_options({"block_dim": SH_BLOCK_THREADS})
#: Floats between two staged rows: the 48 of a degree-3 row, plus one so that the pitch is odd (lane l's float c
#: then sits in bank (17 l + c) mod 32: the 32 lanes reading one column hit 32 banks).
SH_ROW_PITCH = wp.constant(49)


@wp.func_native(
    f"""
#if defined(__CUDA_ARCH__)
    __shared__ float rows[{SH_BLOCK_THREADS} * {SH_ROW_PITCH}];
    return (uint64_t)(rows + (threadIdx.x / 32u) * {32 * SH_ROW_PITCH}u);
#else
    return 0;
#endif
"""
)
def warp_coefficient_stage() -> wp.uint64:
    """This warp's 32 rows of ``SH_ROW_PITCH`` floats in its block's shared buffer (CUDA, blocks of at most
    ``SH_BLOCK_THREADS`` threads); 0 on the CPU."""


@wp.func
def staged_floats(degree: int) -> int:
    """Floats of a splat's row that the colour kernels stage: 3 (degree + 1)², degrees above 3 read as 3 (at most 48:
    the stage's rows hold ``SH_ROW_PITCH`` = 49)."""
    used = wp.min(degree, 3) + 1
    return 3 * used * used


@wp.func
def coefficient(coeffs: wp.array2d(dtype=wp.vec3), i: int, k: int, stage: wp.uint64, lane: int) -> wp.vec3:
    """Coefficient k of splat i: from row ``lane`` of the warp's stage on CUDA, from ``coeffs`` on the CPU."""
    if on_cuda():
        b = lane * SH_ROW_PITCH + 3 * k
        return wp.vec3(shared_load(stage, b), shared_load(stage, b + 1), shared_load(stage, b + 2))
    return coeffs[i, k]


@wp.func
def add_to_coefficient(
    adj_coeffs: wp.array2d(dtype=wp.vec3), i: int, k: int, stage: wp.uint64, lane: int, value: wp.vec3
):
    """Gradient k of splat i += value, non-atomically (the calling thread owns row i): in the warp's stage on CUDA,
    in ``adj_coeffs`` on the CPU."""
    if on_cuda():
        b = lane * SH_ROW_PITCH + 3 * k
        shared_store(stage, b, shared_load(stage, b) + value[0])
        shared_store(stage, b + 1, shared_load(stage, b + 1) + value[1])
        shared_store(stage, b + 2, shared_load(stage, b + 2) + value[2])
    else:
        adj_coeffs[i, k] = adj_coeffs[i, k] + value


@wp.func
def sh_radiance(
    coeffs: wp.array2d(dtype=wp.vec3), i: int, degree: int, d: wp.vec3, stage: wp.uint64, lane: int
) -> wp.vec3:
    """Σ_k c_k Y_k(d) for splat ``i`` (without the +0.5 offset and clamp), its coefficients read from row ``lane`` of
    the warp's stage on CUDA (:func:`coefficient`).

    Args:
        coeffs: Raw SH coefficients, shape [N, K], vec3 (RGB), K >= (degree + 1)².
        i: Splat index.
        degree: SH degree in 0..3.
        d: Unit view direction (splat centre minus camera centre, normalised), world space.
        stage: The warp's staged rows (:func:`warp_coefficient_stage`; 0 on the CPU).
        lane: The calling lane.
    """
    result = SH_C0 * coefficient(coeffs, i, 0, stage, lane)
    if degree > 0:
        band1 = sh_band1(d)
        for k in range(3):
            result = result + band1[k] * coefficient(coeffs, i, 1 + k, stage, lane)
        if degree > 1:
            band2 = sh_band2(d)
            for k in range(5):
                result = result + band2[k] * coefficient(coeffs, i, 4 + k, stage, lane)
            if degree > 2:
                band3 = sh_band3(d)
                for k in range(7):
                    result = result + band3[k] * coefficient(coeffs, i, 9 + k, stage, lane)
    return result


@wp.kernel(enable_backward=False, launch_bounds=SH_BLOCK_THREADS)
def evaluate_sh_colors_kernel(
    means: wp.array(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    degree: int,
    camera_position: wp.vec3,
    colors: wp.array(dtype=wp.vec3),
):
    """colors[i] = max(Σ_k c_k Y_k(normalise(means[i] − camera_position)) + 0.5, 0), shape [N], vec3.

    A splat exactly at the camera centre uses the direction +z (its colour is never seen: it is culled). On CUDA
    each warp first stages its 32 rows of coefficients (:func:`stage_warp_rows`). Launch over N rounded up to a
    multiple of 32 threads, block_dim ``SH_BLOCK_THREADS`` (as the adjoint; the threads past N do nothing).
    """
    t = wp.tid()
    n = means.shape[0]
    lane = lane_index()
    first = t - lane
    floats = staged_floats(degree)
    stage = warp_coefficient_stage()
    stage_warp_rows(coeffs, first, wp.min(WARP_SIZE, n - first), floats, SH_ROW_PITCH, stage)
    if t < n:
        direction = view_direction(means[t], camera_position)
        rgb = sh_radiance(coeffs, t, degree, direction, stage, lane) + wp.vec3(0.5, 0.5, 0.5)
        colors[t] = wp.vec3(wp.max(rgb[0], 0.0), wp.max(rgb[1], 0.0), wp.max(rgb[2], 0.0))


@wp.kernel(enable_backward=False, launch_bounds=SH_BLOCK_THREADS)
def evaluate_sh_colors_backward_kernel(
    means: wp.array(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    degree: int,
    camera_position: wp.vec3,
    colors: wp.array(dtype=wp.vec3),
    adj_colors: wp.array(dtype=wp.vec3),
    adj_means: wp.array(dtype=wp.vec3),
    adj_coeffs: wp.array2d(dtype=wp.vec3),
):
    """Adjoint of :func:`evaluate_sh_colors_kernel`: adds ∂L/∂c_k = Y_k(d) g and ∂L/∂mean = (I − d dᵀ) ∇_d / |mean −
    camera| to the gradients, with g = ∂L/∂colour where the colour was not clamped at 0 and
    ∇_d = Σ_k (c_k · g) ∇Y_k(d). The camera position gets no gradient. An empty ``adj_means`` or ``adj_coeffs``
    (an input that takes no gradient) is skipped. Launch over N rounded up to a multiple of 32 threads (whole warps
    stage their rows), block_dim ``SH_BLOCK_THREADS``; degrees above 3 are read as 3."""
    t = wp.tid()
    n = means.shape[0]
    lane = lane_index()
    first = t - lane
    rows = wp.min(WARP_SIZE, n - first)
    floats = staged_floats(degree)
    stage = warp_coefficient_stage()
    stage_warp_rows(coeffs, first, rows, floats, SH_ROW_PITCH, stage)
    i = wp.min(t, n - 1)  # the lanes past the end keep the warp whole for its barriers; they write nothing
    offset = means[i] - camera_position
    distance = wp.length(offset)
    direction = view_direction(means[i], camera_position)
    color = colors[i]
    g = adj_colors[i]
    g = wp.vec3(
        wp.where(color[0] > 0.0, g[0], 0.0), wp.where(color[1] > 0.0, g[1], 0.0), wp.where(color[2] > 0.0, g[2], 0.0)
    )
    grad_direction = wp.vec3(0.0, 0.0, 0.0)
    if degree > 0:
        w1 = wp.vec3(0.0)
        for k in range(3):
            w1[k] = wp.dot(coefficient(coeffs, i, 1 + k, stage, lane), g)
        grad_direction += sh_band1_gradient(direction, w1)
        if degree > 1:
            w2 = vec5(0.0)
            for k in range(5):
                w2[k] = wp.dot(coefficient(coeffs, i, 4 + k, stage, lane), g)
            grad_direction += sh_band2_gradient(direction, w2)
            if degree > 2:
                w3 = vec7(0.0)
                for k in range(7):
                    w3[k] = wp.dot(coefficient(coeffs, i, 9 + k, stage, lane), g)
                grad_direction += sh_band3_gradient(direction, w3)
    if t < n and distance > 1.0e-20 and adj_means.shape[0] > 0:
        adj_means[i] = adj_means[i] + (grad_direction - direction * wp.dot(direction, grad_direction)) / distance
    if adj_coeffs.shape[0] > 0:  # the stage now takes the coefficients' gradients
        stage_warp_rows(adj_coeffs, first, rows, floats, SH_ROW_PITCH, stage)
        if t < n:
            add_to_coefficient(adj_coeffs, i, 0, stage, lane, SH_C0 * g)
            if degree > 0:
                band1 = sh_band1(direction)
                for k in range(3):
                    add_to_coefficient(adj_coeffs, i, 1 + k, stage, lane, band1[k] * g)
                if degree > 1:
                    band2 = sh_band2(direction)
                    for k in range(5):
                        add_to_coefficient(adj_coeffs, i, 4 + k, stage, lane, band2[k] * g)
                    if degree > 2:
                        band3 = sh_band3(direction)
                        for k in range(7):
                            add_to_coefficient(adj_coeffs, i, 9 + k, stage, lane, band3[k] * g)
        unstage_warp_rows(adj_coeffs, first, rows, floats, SH_ROW_PITCH, stage)
