"""Tile binning and front-to-back alpha compositing of projected Gaussians, forward and hand-written backward.

Compositing (3DGS, Kerbl et al. 2023, with gsplat's conventions): for pixel centre p and the splats of its
tile (``TILE_SIZE`` × ``TILE_SIZE`` pixels) in increasing depth,

    α_i = min(0.999, o_i · exp(−½ dᵢᵀ Σ2D,i⁻¹ dᵢ)),  dᵢ = μ2D,i − p,   splats with α_i < 1/255 are skipped,
    T_0 = 1,  T_{i+1} = T_i (1 − α_i),  and compositing stops before the splat that would make T < 1e-4;
    rgb = Σ α_i T_i c_i + T_final·background,  alpha = 1 − T_final,  depth = Σ α_i T_i z_i.

Warp's automatic adjoint does not differentiate the loop-carried compositing loop correctly, so every kernel
here is forward-only (``enable_backward=False``); ``composite_tiles_backward_kernel`` is the exact adjoint,
walking each pixel's splats back to front and recovering T_i = T_{i+1} / (1 − α_i).

Thread layout of the compositing kernels: one launch of tiles × ``PIXELS_PER_TILE`` threads with
``block_dim = PIXELS_PER_TILE``; thread ``tid`` shades pixel ``tid % PIXELS_PER_TILE`` (row-major in its tile)
of tile ``tid / PIXELS_PER_TILE``. On CUDA the backward sums each warp's 32 per-pixel gradients with shuffles
before one lane does the atomics; on the CPU every thread is its own lane 0.
"""

import warp as wp

from warpcage.kernels.lanes import lane_index, warp_any, warp_max, warp_sum
from warpcage.kernels.projection import ALPHA_MIN, TILE_SIZE

#: Pixels per tile, also the threads per block of the compositing kernels.
PIXELS_PER_TILE = wp.constant(TILE_SIZE * TILE_SIZE)
#: Compositing stops before T would fall below this.
TRANSMITTANCE_MIN = wp.constant(1.0e-4)
#: Largest α of one splat.
ALPHA_MAX = wp.constant(0.999)
#: ln(1/255): below this exponent α = o·exp(exponent) < 1/255 for every opacity o <= 1, so exp is skipped.
LOG_ALPHA_MIN = wp.constant(-5.541263545158426)


@wp.struct
class Splat2D:
    """One projected splat as the compositing loop reads it (one record per tile intersection).

    Attributes:
        mean: Pixel position of the centre (u, v).
        conic: Inverse 2D covariance (xx, xy, yy), 1/pixels².
        opacity: Activated opacity in [0, 1].
        color: View-dependent RGB.
        depth: Camera-space z of the centre.
    """

    mean: wp.vec2
    conic: wp.vec3
    opacity: float
    color: wp.vec3
    depth: float


# ---------------------------------------------------------------- native helpers (CUDA intrinsics / CPU no-ops)
@wp.func_native(
    """
    union { float f; int i; } bits;
    bits.f = x;
    return bits.i;
"""
)
def float_bits(x: float) -> int:
    """The IEEE-754 bit pattern of ``x`` as an int32 (monotonic in x for x >= 0)."""


# ---------------------------------------------------------------- math blocks
@wp.func
def gaussian_exponent(conic: wp.vec3, offset: wp.vec2) -> float:
    """−½ dᵀ Σ⁻¹ d for d = ``offset`` and Σ⁻¹ = [[xx, xy], [xy, yy]] given as ``conic`` (xx, xy, yy)."""
    return (
        -0.5 * (conic[0] * offset[0] * offset[0] + conic[2] * offset[1] * offset[1]) - conic[1] * offset[0] * offset[1]
    )


@wp.func
def tile_pixel(tid: int, tiles_x: int) -> wp.vec3i:
    """(tile index, pixel x, pixel y) shaded by compositing thread ``tid``."""
    tile = tid / PIXELS_PER_TILE
    local = tid - tile * PIXELS_PER_TILE
    px = (tile % tiles_x) * TILE_SIZE + local % TILE_SIZE
    py = (tile / tiles_x) * TILE_SIZE + local / TILE_SIZE
    return wp.vec3i(tile, px, py)


# ---------------------------------------------------------------- binning
# Pairs are ordered by (tile, depth) in two stable radix sorts: the splats by depth (N keys of 32 bits), then
# the pairs, emitted in that depth order, by tile index alone (a few bits each), which keeps the depth order
# inside every tile. Ties in depth keep the splats' index order.
@wp.kernel(enable_backward=False)
def depth_sort_keys_kernel(
    depths: wp.array(dtype=float),
    tile_counts: wp.array(dtype=int),
    keys: wp.array(dtype=int),
    order: wp.array(dtype=int),
):
    """keys[i] = the float bits of splat i's depth (> 0, so they sort like the depths; culled splats last),
    order[i] = i."""
    i = wp.tid()
    key = int(0x7F800000)  # +inf
    if tile_counts[i] > 0:
        key = float_bits(depths[i])
    keys[i] = key
    order[i] = i


@wp.kernel(enable_backward=False)
def gather_tile_counts_kernel(
    order: wp.array(dtype=int),
    tile_counts: wp.array(dtype=int),
    ordered_counts: wp.array(dtype=int),
):
    """ordered_counts[k] = tile count of the k-th nearest splat."""
    k = wp.tid()
    ordered_counts[k] = tile_counts[order[k]]


@wp.kernel(enable_backward=False)
def emit_tile_keys_kernel(
    order: wp.array(dtype=int),
    tile_rects: wp.array(dtype=wp.vec4i),
    ordered_ends: wp.array(dtype=int),
    tiles_x: int,
    capacity: int,
    keys: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
    overflow: wp.array(dtype=int),
):
    """For the k-th nearest splat i = order[k], write one (tile index, i) pair per tile it touches at
    [ordered_ends[k−1], ordered_ends[k]).

    ``ordered_ends`` is the inclusive prefix sum of the tile counts in depth order. Pairs past ``capacity``
    are dropped and ``overflow[0]`` is set to 1.
    """
    k = wp.tid()
    i = order[k]
    end = ordered_ends[k]
    rect = tile_rects[i]
    count = (rect[2] - rect[0]) * (rect[3] - rect[1])
    if count <= 0:
        return
    if end > capacity:
        overflow[0] = 1
    slot = end - count
    for ty in range(rect[1], rect[3]):
        for tx in range(rect[0], rect[2]):
            if slot < capacity:
                keys[slot] = ty * tiles_x + tx
                splat_ids[slot] = i
            slot += 1


@wp.kernel(enable_backward=False)
def find_tile_ranges_kernel(
    keys: wp.array(dtype=int),
    count: int,
    num_tiles: int,
    tile_starts: wp.array(dtype=int),
    tile_ends: wp.array(dtype=int),
):
    """For the tile indices keys[0:count], sorted, record where each tile's run starts and ends (half-open).
    Keys >= ``num_tiles`` (padding) are ignored; tiles with no pairs keep the zeros they had."""
    j = wp.tid()
    tile = keys[j]
    if tile >= num_tiles:
        return
    if j == 0:
        tile_starts[tile] = j
    elif keys[j - 1] != tile:
        tile_starts[tile] = j
    if j == count - 1:
        tile_ends[tile] = j + 1
    elif keys[j + 1] != tile:
        tile_ends[tile] = j + 1


@wp.kernel(enable_backward=False)
def gather_sorted_splats_kernel(
    keys: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
    num_tiles: int,
    means2d: wp.array(dtype=wp.vec2),
    conics: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    colors: wp.array(dtype=wp.vec3),
    depths: wp.array(dtype=float),
    sorted_splats: wp.array(dtype=Splat2D),
):
    """sorted_splats[j] = the projected splat of sorted pair j, so compositing reads records contiguously."""
    j = wp.tid()
    if keys[j] >= num_tiles:
        return
    i = splat_ids[j]
    s = Splat2D()
    s.mean = means2d[i]
    s.conic = conics[i]
    s.opacity = opacities[i]
    s.color = colors[i]
    s.depth = depths[i]
    sorted_splats[j] = s


# ---------------------------------------------------------------- compositing
@wp.kernel(enable_backward=False)
def composite_tiles_forward_kernel(
    tile_starts: wp.array(dtype=int),
    tile_ends: wp.array(dtype=int),
    sorted_splats: wp.array(dtype=Splat2D),
    background: wp.vec3,
    width: int,
    height: int,
    tiles_x: int,
    with_color: int,
    rgb: wp.array2d(dtype=wp.vec3),
    alpha: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    final_transmittance: wp.array2d(dtype=float),
    contributor_end: wp.array2d(dtype=int),
):
    """Composite one pixel front to back. Besides the images, stores T_final and ``contributor_end`` (one
    past the sorted index of the last splat composited) for the backward pass. With ``with_color`` = 0 only
    coverage is composited: ``rgb`` and ``depth`` are neither read nor written (the colours need not exist)."""
    where = tile_pixel(wp.tid(), tiles_x)
    tile = where[0]
    px = where[1]
    py = where[2]
    if px >= width or py >= height:
        return
    pixel = wp.vec2(float(px) + 0.5, float(py) + 0.5)
    start = tile_starts[tile]
    transmittance = float(1.0)
    color = wp.vec3(0.0, 0.0, 0.0)
    z = float(0.0)
    end_used = start
    for j in range(start, tile_ends[tile]):
        s = sorted_splats[j]
        power = gaussian_exponent(s.conic, s.mean - pixel)
        if power > 0.0 or power < LOG_ALPHA_MIN:
            continue
        a = wp.min(ALPHA_MAX, s.opacity * wp.exp(power))
        if a < ALPHA_MIN:
            continue
        next_transmittance = transmittance * (1.0 - a)
        if next_transmittance < TRANSMITTANCE_MIN:
            break
        if with_color != 0:
            weight = a * transmittance
            color += weight * s.color
            z += weight * s.depth
        transmittance = next_transmittance
        end_used = j + 1
    if with_color != 0:
        rgb[py, px] = color + transmittance * background
        depth[py, px] = z
    alpha[py, px] = 1.0 - transmittance
    final_transmittance[py, px] = transmittance
    contributor_end[py, px] = end_used


@wp.kernel(enable_backward=False)
def composite_tiles_backward_kernel(
    tile_starts: wp.array(dtype=int),
    sorted_splats: wp.array(dtype=Splat2D),
    splat_ids: wp.array(dtype=int),
    background: wp.vec3,
    width: int,
    height: int,
    tiles_x: int,
    with_color: int,
    final_transmittance: wp.array2d(dtype=float),
    contributor_end: wp.array2d(dtype=int),
    adj_rgb: wp.array2d(dtype=wp.vec3),
    adj_alpha: wp.array2d(dtype=float),
    adj_depth: wp.array2d(dtype=float),
    adj_means2d: wp.array(dtype=wp.vec2),
    adj_conics: wp.array(dtype=wp.vec3),
    adj_opacities: wp.array(dtype=float),
    adj_colors: wp.array(dtype=wp.vec3),
    adj_depths: wp.array(dtype=float),
):
    """Accumulate ∂L/∂(μ2D, conic, o, c, z) per splat from ∂L/∂(rgb, alpha, depth) per pixel.

    With S_i the colour composited behind splat i (including T_final·background),
    ∂rgb/∂α_i = c_i T_i − S_i / (1 − α_i), ∂alpha/∂α_i = T_final / (1 − α_i), ∂depth/∂α_i likewise with z and
    no background; ∂α/∂o = G and ∂α/∂(exponent) = α unless α was clamped at 0.999. With ``with_color`` = 0
    (an alpha-only render) ``adj_rgb`` and ``adj_depth`` are not read and no colour or depth gradient is added.
    Every lane of a warp runs the same iterations (no early exit) because of the warp reductions.
    """
    where = tile_pixel(wp.tid(), tiles_x)
    tile = where[0]
    px = where[1]
    py = where[2]
    inside = px < width and py < height
    pixel = wp.vec2(float(px) + 0.5, float(py) + 0.5)
    start = tile_starts[tile]

    end_used = start
    t_final = float(1.0)
    g_rgb = wp.vec3(0.0, 0.0, 0.0)
    g_alpha = float(0.0)
    g_depth = float(0.0)
    if inside:
        end_used = contributor_end[py, px]
        t_final = final_transmittance[py, px]
        g_alpha = adj_alpha[py, px]
        if with_color != 0:
            g_rgb = adj_rgb[py, px]
            g_depth = adj_depth[py, px]

    lane = lane_index()
    transmittance = t_final
    behind_rgb = t_final * background
    behind_depth = float(0.0)
    j = warp_max(end_used) - 1
    while j >= start:
        s = sorted_splats[j]
        offset = s.mean - pixel
        power = gaussian_exponent(s.conic, offset)
        gauss = float(0.0)
        if power >= LOG_ALPHA_MIN:
            gauss = wp.exp(power)
        a = wp.min(ALPHA_MAX, s.opacity * gauss)
        valid = inside and j < end_used and power <= 0.0 and a >= ALPHA_MIN

        v_mean = wp.vec2(0.0, 0.0)
        v_conic = wp.vec3(0.0, 0.0, 0.0)
        v_opacity = float(0.0)
        v_color = wp.vec3(0.0, 0.0, 0.0)
        v_depth = float(0.0)
        if valid:
            inv_one_minus = 1.0 / (1.0 - a)
            t_before = transmittance * inv_one_minus
            weight = a * t_before
            v_color = weight * g_rgb
            v_depth = weight * g_depth
            v_alpha = (
                wp.dot(g_rgb, t_before * s.color - inv_one_minus * behind_rgb)
                + g_depth * (t_before * s.depth - inv_one_minus * behind_depth)
                + g_alpha * t_final * inv_one_minus
            )
            behind_rgb += weight * s.color
            behind_depth += weight * s.depth
            transmittance = t_before
            if s.opacity * gauss <= ALPHA_MAX:
                v_opacity = gauss * v_alpha
                v_power = a * v_alpha
                v_conic = v_power * wp.vec3(
                    -0.5 * offset[0] * offset[0], -offset[0] * offset[1], -0.5 * offset[1] * offset[1]
                )
                v_mean = -v_power * wp.vec2(
                    s.conic[0] * offset[0] + s.conic[1] * offset[1], s.conic[1] * offset[0] + s.conic[2] * offset[1]
                )

        if warp_any(valid):
            v_mean = wp.vec2(warp_sum(v_mean[0]), warp_sum(v_mean[1]))
            v_conic = wp.vec3(warp_sum(v_conic[0]), warp_sum(v_conic[1]), warp_sum(v_conic[2]))
            v_opacity = warp_sum(v_opacity)
            if with_color != 0:
                v_color = wp.vec3(warp_sum(v_color[0]), warp_sum(v_color[1]), warp_sum(v_color[2]))
                v_depth = warp_sum(v_depth)
            if lane == 0:
                i = splat_ids[j]
                wp.atomic_add(adj_means2d, i, v_mean)
                wp.atomic_add(adj_conics, i, v_conic)
                wp.atomic_add(adj_opacities, i, v_opacity)
                if with_color != 0:
                    wp.atomic_add(adj_colors, i, v_color)
                    wp.atomic_add(adj_depths, i, v_depth)
        j -= 1
