"""Tile binning and front-to-back alpha compositing of projected Gaussians, forward and hand-written backward.

Compositing (3DGS, Kerbl et al. 2023, with gsplat's conventions): for pixel centre p and the splats of its
tile (``TILE_SIZE`` × ``TILE_SIZE`` pixels) in increasing depth,

    α_i = min(0.999, o_i · exp(−½ dᵢᵀ Σ2D,i⁻¹ dᵢ)),  dᵢ = μ2D,i − p,   splats with α_i < 1/255 are skipped,
    T_0 = 1,  T_{i+1} = T_i (1 − α_i),  and compositing stops before the splat that would make T < 1e-4;
    rgb = Σ α_i T_i c_i + T_final·background,  alpha = 1 − T_final,  depth = Σ α_i T_i z_i.

Warp's automatic adjoint does not differentiate the loop-carried compositing loop correctly, so every kernel
here is forward-only (``enable_backward=False``); ``composite_tiles_backward_kernel`` is the exact adjoint,
walking each pixel's splats back to front and recovering T_i = T_{i+1} / (1 − α_i).

Thread layout of the compositing kernels: the forward is one launch of tiles × ``PIXELS_PER_TILE`` threads with
``block_dim = PIXELS_PER_TILE``, thread ``tid`` shading pixel ``tid % PIXELS_PER_TILE`` (row-major in its tile) of
tile ``tid / PIXELS_PER_TILE``; the backward runs ``BACKWARD_THREADS_PER_TILE`` threads a tile, each shading a
column of ``PIXELS_PER_THREAD`` pixels (:func:`tile_pixel_column`) and adding their sum (fewer reductions and
atomics). A
tile's sorted splats are read in batches of ``PIXELS_PER_TILE``: on CUDA the block first stages a batch in shared
memory, so each splat's record (``projection.SPLAT_RECORD_FLOATS``) is read from global memory once per tile; on the CPU
each thread reads the sorted copy of the splats that ``gather_sorted_splats_kernel`` lays out. On CUDA the backward
sums each warp's per-pixel gradients of a splat with a reduce-scatter over the lanes (:func:`warp_scatter_sum10`),
and ten lanes then add one field each to the splat's gradient record (six for an alpha-only render); on the CPU
every thread is a warp of one and adds them all.
"""

import warp as wp

from warpcage.kernels.lanes import (
    block_all,
    block_max,
    block_sync,
    lane_index,
    on_cuda,
    scatter_component,
    shared_load_int,
    shared_load_vec4,
    shared_store_int,
    shared_store_vec4,
    vec10,
    warp_any,
    warp_broadcast,
    warp_max,
    warp_scatter_sum10,
)
from warpcage.kernels.projection import ALPHA_MIN, SPLAT_RECORD_VECTORS, TILE_SIZE

# CUDA builds of this module use fast math (nvcc --use_fast_math: exp as __expf, approximate division, denormals
# flushed to zero), as gsplat's compositing does: 6-8 % off a forward+backward at 1M splats (H100, session 12),
# within the tests' tolerances against the float64 reference. Warp's CPU builds ignore the option (the CPU results
# stay bit for bit the same on any number of threads).
wp.set_module_options({"fast_math": True})

#: Pixels per tile, also the threads per block of the compositing forward (the backward runs 1 / PIXELS_PER_THREAD
#: as many).
PIXELS_PER_TILE = wp.constant(TILE_SIZE * TILE_SIZE)
#: Pixels a thread of the compositing backward shades: a column of them, one above the other.
PIXELS_PER_THREAD = wp.constant(2)
#: Threads per tile (and block) of the compositing backward.
BACKWARD_THREADS_PER_TILE = wp.constant(TILE_SIZE * TILE_SIZE // PIXELS_PER_THREAD)
#: One float, int or RGB per pixel of a backward thread's column.
column_float = wp.types.vector(length=PIXELS_PER_THREAD, dtype=float)
column_int = wp.types.vector(length=PIXELS_PER_THREAD, dtype=int)
column_rgb = wp.types.matrix(shape=(PIXELS_PER_THREAD, 3), dtype=float)
#: Compositing stops before T would fall below this.
TRANSMITTANCE_MIN = wp.constant(1.0e-4)
#: Largest α of one splat.
ALPHA_MAX = wp.constant(0.999)
#: ln(1/255): below this exponent α = o·exp(exponent) < 1/255 for every opacity o <= 1, so exp is skipped.
LOG_ALPHA_MIN = wp.constant(-5.541263545158426)


@wp.struct
class Splat2D:
    """One projected splat as the compositing loop reads it.

    Attributes:
        mean: Pixel position of the centre (u, v).
        conic: Inverse 2D covariance (xx, xy, yy), 1/pixels².
        opacity: Activated opacity in [0, 1].
        color: View-dependent RGB.
        depth: Camera-space z of the centre.
        reach_y: Pixels from the centre in y beyond which no pixel centre gets α >= 1/255 in float32
            (:func:`alpha_reach_y`): a backward warp whose rows all lie farther skips the splat.
    """

    mean: wp.vec2
    conic: wp.vec3
    opacity: float
    color: wp.vec3
    depth: float
    reach_y: float


# ---------------------------------------------------------------- math blocks
@wp.func
def gaussian_exponent(conic: wp.vec3, offset: wp.vec2) -> float:
    """−½ dᵀ Σ⁻¹ d for d = ``offset`` and Σ⁻¹ = [[xx, xy], [xy, yy]] given as ``conic`` (xx, xy, yy)."""
    return (
        -0.5 * (conic[0] * offset[0] * offset[0] + conic[2] * offset[1] * offset[1]) - conic[1] * offset[0] * offset[1]
    )


#: float32's unit roundoff, 2⁻²⁴.
FLOAT32_ROUNDOFF = wp.constant(5.9604645e-08)


@wp.func
def alpha_reach_y(conic: wp.vec3, opacity: float) -> float:
    """Half-height in pixels beyond which no pixel centre gets α >= 1/255 from the splat, as the compositing
    computes α in float32: the exact half-height of the ellipse ½ dᵀ Σ⁻¹ d <= ln(255 o), sqrt(2 ln(255 o) Σ_yy)
    with Σ_yy = conic xx / det(conic), widened for rounding. The widening grows with s = xx·yy / det, by how much
    the conic's float32 terms cancel (a thin splat seen edge-on: s ~ its anisotropy²/4), because there the pixel
    test takes offsets outside the exact ellipse: × (1.001 + 16 s ε) + 0.01 px, with 10⁻⁵ added to 2 ln(255 o) for
    the fast-math logarithm and exponential. Unbounded (1e30) for a conic that is not positive definite or so thin
    (s > 10⁶) that its float32 determinant means little."""
    det = conic[0] * conic[2] - conic[1] * conic[1]
    if det <= 0.0 or conic[0] <= 0.0:
        return 1.0e30
    spread = conic[0] * conic[2] / det
    if spread > 1.0e6:
        return 1.0e30
    k_sq = 2.0 * wp.log(wp.max(opacity, ALPHA_MIN) / ALPHA_MIN) + 1.0e-5
    return wp.sqrt(k_sq * conic[0] / det) * (1.001 + 16.0 * FLOAT32_ROUNDOFF * spread) + 0.01


@wp.func
def rows_miss(s_mean_y: float, reach_y: float, first_row: int, last_row: int) -> bool:
    """True when no pixel centre of rows ``first_row`` … ``last_row`` (y = row + 0.5) lies within ``reach_y`` of
    a splat centre at height ``s_mean_y``: none of those pixels composites the splat."""
    return s_mean_y + reach_y < float(first_row) + 0.5 or s_mean_y - reach_y > float(last_row) + 0.5


@wp.func
def tile_pixel(tid: int, tiles_x: int) -> wp.vec3i:
    """(tile index, pixel x, pixel y) shaded by compositing thread ``tid``."""
    tile = tid / PIXELS_PER_TILE
    local = tid - tile * PIXELS_PER_TILE
    px = (tile % tiles_x) * TILE_SIZE + local % TILE_SIZE
    py = (tile / tiles_x) * TILE_SIZE + local / TILE_SIZE
    return wp.vec3i(tile, px, py)


@wp.func
def tile_pixel_column(tid: int, tiles_x: int) -> wp.vec3i:
    """(tile index, pixel x, pixel y) of the top of the column of ``PIXELS_PER_THREAD`` pixels, (x, y), (x, y + 1),
    …, that backward thread ``tid`` shades (``BACKWARD_THREADS_PER_TILE`` threads a tile): a warp covers
    2 · ``PIXELS_PER_THREAD`` rows of its tile."""
    tile = tid / BACKWARD_THREADS_PER_TILE
    local = tid - tile * BACKWARD_THREADS_PER_TILE
    px = (tile % tiles_x) * TILE_SIZE + local % TILE_SIZE
    py = (tile / tiles_x) * TILE_SIZE + PIXELS_PER_THREAD * (local / TILE_SIZE)
    return wp.vec3i(tile, px, py)


# ---------------------------------------------------------------- binning
# Pairs are ordered by (tile, depth) in two stable radix sorts: the splats by depth (N keys of 32 bits, which the
# projection writes), then the pairs, emitted in that depth order, by tile index alone (a few bits each), which
# keeps the depth order inside every tile. Ties in depth keep the splats' index order.
@wp.kernel(enable_backward=False)
def gather_tile_counts_kernel(
    order: wp.array(dtype=int),
    tile_counts: wp.array(dtype=int),
    ordered_counts: wp.array(dtype=int),
):
    """ordered_counts[k] = tile count of the k-th nearest splat."""
    k = wp.tid()
    ordered_counts[k] = tile_counts[order[k]]


@wp.func
def rect_tiles(rect: wp.vec4i) -> int:
    """Number of tiles in the half-open tile rectangle ``rect`` (x0, y0, x1, y1); 0 when empty."""
    columns = rect[2] - rect[0]
    rows = rect[3] - rect[1]
    if columns > 0 and rows > 0:
        return columns * rows
    return 0


@wp.func
def emit_pair(
    slot: int,
    i: int,
    rect: wp.vec4i,
    local: int,
    tiles_x: int,
    capacity: int,
    keys: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
):
    """Write pair ``slot``: tile ``local`` (row-major) of splat ``i``'s rectangle ``rect``. Slots outside
    [0, ``capacity``) are dropped (negative where the int32 prefix sums wrapped: more than 2^31 pairs)."""
    if slot >= 0 and slot < capacity:
        columns = rect[2] - rect[0]
        row = local / columns
        keys[slot] = (rect[1] + row) * tiles_x + rect[0] + local - row * columns
        splat_ids[slot] = i


@wp.kernel(enable_backward=False)
def emit_tile_keys_kernel(
    order: wp.array(dtype=int),
    tile_rects: wp.array(dtype=wp.vec4i),
    ordered_ends: wp.array(dtype=int),
    n: int,
    tiles_x: int,
    capacity: int,
    keys: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
    overflow: wp.array(dtype=int),
):
    """For the k-th nearest splat i = order[k], write one (tile index, i) pair per tile it touches at
    [ordered_ends[k−1], ordered_ends[k]).

    ``ordered_ends`` is the inclusive prefix sum of the tile counts in depth order. Pairs past ``capacity``
    are dropped and ``overflow[0]`` is set to 1. Launch with n rounded up to a multiple of 32 threads: on CUDA
    a warp's 32 splats own consecutive slots, and the warp writes them 32 at a time, lane l the slot l of each
    round, from the splat that owns it (a binary search over the lanes' ends: no lane waits on the warp's largest
    splat, the stores are coalesced); on the CPU each thread writes its own splat's pairs.
    """
    k = wp.tid()
    i = int(0)
    end = int(0)
    rect = wp.vec4i(0, 0, 0, 0)
    if k < n:
        i = order[k]
        end = ordered_ends[k]
        rect = tile_rects[i]
        if end > capacity:
            overflow[0] = 1
    count = rect_tiles(rect)
    if on_cuda():
        lane = lane_index()
        stop = warp_max(end)  # lane 0 holds a splat (whole warps of n): the warp's slots are [its begin, stop)
        if k >= n:
            end = stop  # past n: no pairs, and the ends stay sorted for the search
        base = warp_broadcast(end - count, 0)
        # slots at or past the capacity are dropped: stop there (and short of int32's end, where more than 2^31
        # pairs wrapped the prefix sums: those slots are negative, dropped too)
        limit = wp.min(stop, capacity)
        while base < limit:  # the same rounds on every lane
            slot = base + lane
            owner = int(0)  # the first lane whose end is past the slot (31 at most)
            for step in range(5):
                width = 16 >> step
                if warp_broadcast(end, owner + width - 1) <= slot:
                    owner += width
            owner_end = warp_broadcast(end, owner)
            owner_rect = wp.vec4i(
                warp_broadcast(rect[0], owner),
                warp_broadcast(rect[1], owner),
                warp_broadcast(rect[2], owner),
                warp_broadcast(rect[3], owner),
            )
            owner_i = warp_broadcast(i, owner)
            if slot < limit:
                local = slot - (owner_end - rect_tiles(owner_rect))
                emit_pair(slot, owner_i, owner_rect, local, tiles_x, capacity, keys, splat_ids)
            base += 32
    elif k < n:
        for local in range(count):
            emit_pair(end - count + local, i, rect, local, tiles_x, capacity, keys, splat_ids)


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
    records: wp.array(dtype=wp.vec4),
    sorted_splats: wp.array(dtype=Splat2D),
):
    """sorted_splats[j] = the projected splat of sorted pair j (from its record, ``projection.SPLAT_RECORD_FLOATS``), so
    that CPU compositing reads the splats of a tile one after another (on CUDA, the tile's block stages the records
    in shared memory instead)."""
    j = wp.tid()
    if keys[j] >= num_tiles:
        return
    i = splat_ids[j]
    q0 = records[SPLAT_RECORD_VECTORS * i]
    q1 = records[SPLAT_RECORD_VECTORS * i + 1]
    q2 = records[SPLAT_RECORD_VECTORS * i + 2]
    s = Splat2D()
    s.mean = wp.vec2(q0[0], q0[1])
    s.conic = wp.vec3(q0[2], q0[3], q1[0])
    s.opacity = q1[1]
    s.color = wp.vec3(q1[2], q1[3], q2[0])
    s.depth = q2[1]
    s.reach_y = alpha_reach_y(s.conic, s.opacity)
    sorted_splats[j] = s


# ---------------------------------------------------------------- batches of a tile's splats
# A tile's sorted splats are composited in batches of PIXELS_PER_TILE. On CUDA the threads of the tile's block
# copy the batch's records (one each in the forward, PIXELS_PER_THREAD in the backward) into shared memory as 16-byte
# vectors, the record's two unused floats taking the splat index and the reach in y, then every thread reads the whole
# batch from there, a splat in two or three 16-byte loads (all lanes read the same splat: a broadcast); on the CPU
# each thread reads the splats that gather_sorted_splats_kernel laid out in sorted order.
#: 16-byte vectors of one staged splat: (mean u, v, conic xx, xy), (conic yy, opacity, colour r, g),
#: (colour b, depth, splat index as int bits, reach in y).
STAGE_VECTORS = wp.constant(3)
#: Float slot of the splat index in a staged splat (the third vector's third float).
STAGE_ID_FLOAT = wp.constant(10)


@wp.func_native(
    f"""
#if defined(__CUDA_ARCH__)
    __shared__ float4 stage[{STAGE_VECTORS * TILE_SIZE * TILE_SIZE}];
    return (uint64_t)stage;
#else
    return 0;
#endif
"""
)
def splat_stage() -> wp.uint64:
    """Address of this block's shared buffer for one batch of splats, 16-byte aligned (CUDA; 0 on the CPU)."""


@wp.func
def stage_splat(
    stage: wp.uint64,
    slot: int,
    i: int,
    records: wp.array(dtype=wp.vec4),
    with_color: int,
    with_reach: int,
):
    """Copy splat ``i``'s record into batch slot ``slot`` of the shared buffer (its colour and depth only
    ``with_color``), with the splat index and, only ``with_reach``, its reach in y in the record's two unused
    floats."""
    q0 = records[SPLAT_RECORD_VECTORS * i]
    q1 = records[SPLAT_RECORD_VECTORS * i + 1]
    q2 = wp.vec4(0.0, 0.0, 0.0, 0.0)
    if with_color != 0:
        q2 = records[SPLAT_RECORD_VECTORS * i + 2]
    reach = float(0.0)
    if with_reach != 0:
        reach = alpha_reach_y(wp.vec3(q0[2], q0[3], q1[0]), q1[1])
    record = STAGE_VECTORS * slot
    shared_store_vec4(stage, record, q0)
    shared_store_vec4(stage, record + 1, q1)
    shared_store_vec4(stage, record + 2, wp.vec4(q2[0], q2[1], 0.0, reach))
    shared_store_int(stage, 4 * record + STAGE_ID_FLOAT, i)


@wp.func
def stage_batch(
    stage: wp.uint64,
    rank: int,
    threads: int,
    first: int,
    count: int,
    splat_ids: wp.array(dtype=int),
    records: wp.array(dtype=wp.vec4),
    with_color: int,
    with_reach: int,
):
    """On CUDA, thread ``rank`` of a block of ``threads`` (``PIXELS_PER_TILE`` or a fraction of it) stages sorted
    entries ``first + rank``, ``first + rank + threads``, … below ``first + count`` (``count`` <=
    ``PIXELS_PER_TILE``), and the block waits until the batch is in shared memory. Nothing on the CPU."""
    if on_cuda():
        if rank < count:
            i = splat_ids[first + rank]
            stage_splat(stage, rank, i, records, with_color, with_reach)
        if threads < PIXELS_PER_TILE:  # a constant where the kernel passes one: no loop in the forward
            second = rank + threads
            while second < count:
                i = splat_ids[first + second]
                stage_splat(stage, second, i, records, with_color, with_reach)
                second += threads
        block_sync()


@wp.func
def batch_splat(
    stage: wp.uint64, slot: int, j: int, sorted_splats: wp.array(dtype=Splat2D), with_color: int, with_reach: int
) -> Splat2D:
    """The splat of sorted entry ``j``, batch slot ``slot``: from shared memory on CUDA (in two 16-byte loads, three
    for the colour, depth or reach), from the sorted records on the CPU."""
    s = Splat2D()
    if on_cuda():
        record = STAGE_VECTORS * slot
        q0 = shared_load_vec4(stage, record)
        q1 = shared_load_vec4(stage, record + 1)
        s.mean = wp.vec2(q0[0], q0[1])
        s.conic = wp.vec3(q0[2], q0[3], q1[0])
        s.opacity = q1[1]
        if with_color != 0 or with_reach != 0:
            q2 = shared_load_vec4(stage, record + 2)
            s.reach_y = q2[3]
            if with_color != 0:
                s.color = wp.vec3(q1[2], q1[3], q2[0])
                s.depth = q2[1]
        return s
    return sorted_splats[j]


@wp.func
def batch_splat_id(stage: wp.uint64, slot: int, j: int, splat_ids: wp.array(dtype=int)) -> int:
    """The splat index of sorted entry ``j``, batch slot ``slot`` (from shared memory on CUDA)."""
    if on_cuda():
        return shared_load_int(stage, 4 * STAGE_VECTORS * slot + STAGE_ID_FLOAT)
    return splat_ids[j]


# ---------------------------------------------------------------- per-splat gradient records
#: Fields of one splat's gradient record: ∂L/∂μ2D (2), ∂L/∂conic (3), ∂L/∂o, ∂L/∂c (3), ∂L/∂z (the leading floats
#: of a record, ``projection.SPLAT_RECORD_FLOATS``).
SPLAT_GRADIENT_FIELDS = wp.constant(vec10._length_)
#: The leading fields that an alpha-only render has (mean, conic, opacity).
SPLAT_GEOMETRY_FIELDS = wp.constant(6)


@wp.func
def splat_gradient(v_mean: wp.vec2, v_conic: wp.vec3, v_opacity: float, v_color: wp.vec3, v_depth: float) -> vec10:
    """One splat's gradient record (mean x, y; conic xx, xy, yy; opacity; colour r, g, b; depth)."""
    return vec10(
        v_mean[0], v_mean[1], v_conic[0], v_conic[1], v_conic[2], v_opacity, v_color[0], v_color[1], v_color[2], v_depth
    )


# ---------------------------------------------------------------- compositing
@wp.kernel(enable_backward=False)
def composite_tiles_forward_kernel(
    tile_starts: wp.array(dtype=int),
    tile_ends: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
    records: wp.array(dtype=wp.vec4),
    sorted_splats: wp.array(dtype=Splat2D),
    background: wp.vec3,
    width: int,
    height: int,
    tiles_x: int,
    with_color: int,
    first_tile: int,
    rgb: wp.array2d(dtype=wp.vec3),
    alpha: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    final_transmittance: wp.array2d(dtype=float),
    contributor_end: wp.array2d(dtype=int),
):
    """Composite one pixel front to back. Besides the images, stores T_final and ``contributor_end`` (one
    past the sorted index of the last splat composited) for the backward pass. With ``with_color`` = 0 only
    coverage is composited: ``rgb`` and ``depth`` are neither read nor written (the colours need not exist).
    A block stops when all its pixels are done (a pixel's early exits make a warp-wide skip of splats, as in the
    backward, a loss here: +6 % at 1M splats, H200). The launch covers the tiles from ``first_tile`` on (0 on CUDA;
    a slice of them per host thread on the CPU)."""
    tid = wp.tid()
    where = tile_pixel(tid + first_tile * PIXELS_PER_TILE, tiles_x)
    tile = where[0]
    px = where[1]
    py = where[2]
    rank = tid % PIXELS_PER_TILE
    pixel = wp.vec2(float(px) + 0.5, float(py) + 0.5)
    start = tile_starts[tile]
    end = tile_ends[tile]
    stage = splat_stage()
    transmittance = float(1.0)
    color = wp.vec3(0.0, 0.0, 0.0)
    z = float(0.0)
    end_used = start
    done = px >= width or py >= height
    first = start
    while first < end:
        if block_all(done):
            break
        count = wp.min(PIXELS_PER_TILE, end - first)
        stage_batch(
            stage,
            rank,
            PIXELS_PER_TILE,
            first,
            count,
            splat_ids,
            records,
            with_color,
            0,
        )
        if not done:
            for k in range(count):
                s = batch_splat(stage, k, first + k, sorted_splats, with_color, 0)
                power = gaussian_exponent(s.conic, s.mean - pixel)
                if power > 0.0 or power < LOG_ALPHA_MIN:
                    continue
                a = wp.min(ALPHA_MAX, s.opacity * wp.exp(power))
                if a < ALPHA_MIN:
                    continue
                next_transmittance = transmittance * (1.0 - a)
                if next_transmittance < TRANSMITTANCE_MIN:
                    done = True
                    break
                if with_color != 0:
                    weight = a * transmittance
                    color += weight * s.color
                    z += weight * s.depth
                transmittance = next_transmittance
                end_used = first + k + 1
        first += PIXELS_PER_TILE  # block_all() above is the barrier before the next batch is staged
    if px < width and py < height:
        if with_color != 0:
            rgb[py, px] = color + transmittance * background
            depth[py, px] = z
        alpha[py, px] = 1.0 - transmittance
        final_transmittance[py, px] = transmittance
        contributor_end[py, px] = end_used


@wp.func
def pixel_splat_adjoint(
    s: Splat2D,
    pixel: wp.vec2,
    active: bool,
    t_final: float,
    g_rgb: wp.vec3,
    g_alpha: float,
    g_depth: float,
    transmittance: float,
    behind_rgb: wp.vec3,
    behind_depth: float,
):
    """One step of a pixel's walk back to front over its splats: splat ``s``'s gradient record for pixel centre
    ``pixel`` (zero unless ``active`` — the pixel is in the image and composited the splat — and the splat
    counts there) and the pixel's state behind the next splat. ``transmittance`` is T after the splat,
    ``behind_rgb`` / ``behind_depth`` the colour and depth composited behind it (T_final·background included).

    Returns (gradient record, counts, T before the splat, colour behind it, depth behind it)."""
    offset = s.mean - pixel
    power = gaussian_exponent(s.conic, offset)
    gauss = float(0.0)
    if power >= LOG_ALPHA_MIN:
        gauss = wp.exp(power)
    a = wp.min(ALPHA_MAX, s.opacity * gauss)
    valid = active and power <= 0.0 and a >= ALPHA_MIN
    gradient = vec10()
    if valid:
        inv_one_minus = 1.0 / (1.0 - a)
        t_before = transmittance * inv_one_minus
        weight = a * t_before
        v_alpha = (
            wp.dot(g_rgb, t_before * s.color - inv_one_minus * behind_rgb)
            + g_depth * (t_before * s.depth - inv_one_minus * behind_depth)
            + g_alpha * t_final * inv_one_minus
        )
        v_mean = wp.vec2(0.0, 0.0)
        v_conic = wp.vec3(0.0, 0.0, 0.0)
        v_opacity = float(0.0)
        if s.opacity * gauss <= ALPHA_MAX:
            v_opacity = gauss * v_alpha
            v_power = a * v_alpha
            v_conic = v_power * wp.vec3(
                -0.5 * offset[0] * offset[0], -offset[0] * offset[1], -0.5 * offset[1] * offset[1]
            )
            v_mean = -v_power * wp.vec2(
                s.conic[0] * offset[0] + s.conic[1] * offset[1],
                s.conic[1] * offset[0] + s.conic[2] * offset[1],
            )
        gradient = splat_gradient(v_mean, v_conic, v_opacity, weight * g_rgb, weight * g_depth)
        return gradient, True, t_before, behind_rgb + weight * s.color, behind_depth + weight * s.depth
    return gradient, False, transmittance, behind_rgb, behind_depth


#: Blocks of the compositing backward that its register budget lets share a multiprocessor: at 6, 80 registers a
#: thread (82 unbounded): 0.480 → 0.434 ms at 268k splats 512², 1.114 → 1.086 at 1M 1080p (H100, session 13).
BACKWARD_BLOCKS_PER_SM = 6


@wp.kernel(enable_backward=False, launch_bounds=(int(BACKWARD_THREADS_PER_TILE), BACKWARD_BLOCKS_PER_SM))
def composite_tiles_backward_kernel(
    tile_starts: wp.array(dtype=int),
    splat_ids: wp.array(dtype=int),
    records: wp.array(dtype=wp.vec4),
    sorted_splats: wp.array(dtype=Splat2D),
    background: wp.vec3,
    width: int,
    height: int,
    tiles_x: int,
    with_color: int,
    first_tile: int,
    final_transmittance: wp.array2d(dtype=float),
    contributor_end: wp.array2d(dtype=int),
    adj_rgb: wp.array2d(dtype=wp.vec3),
    adj_alpha: wp.array2d(dtype=float),
    adj_depth: wp.array2d(dtype=float),
    adj_splats: wp.array2d(dtype=float),
):
    """Add ∂L/∂(μ2D, conic, o, c, z) per splat from ∂L/∂(rgb, alpha, depth) per pixel to row i of ``adj_splats``,
    the gradient records (N × ``projection.SPLAT_RECORD_FLOATS``, fields 0–9 in the layout of :func:`splat_gradient`).

    With S_i the colour composited behind splat i (including T_final·background),
    ∂rgb/∂α_i = c_i T_i − S_i / (1 − α_i), ∂alpha/∂α_i = T_final / (1 − α_i), ∂depth/∂α_i likewise with z and
    no background; ∂α/∂o = G and ∂α/∂(exponent) = α unless α was clamped at 0.999. With ``with_color`` = 0
    (an alpha-only render) ``adj_rgb`` and ``adj_depth`` are not read and no colour or depth gradient is added.

    Each thread shades a column of ``PIXELS_PER_THREAD`` pixels of its tile (:func:`tile_pixel_column`;
    ``BACKWARD_THREADS_PER_TILE`` threads a tile and a block; its per-pixel state is one vector or matrix row per
    pixel) and adds their sum: 1 / ``PIXELS_PER_THREAD`` of the reductions and atomics of one pixel a thread. The
    splats are walked back to front in batches, from the last one any pixel of the block composited; every lane of
    a warp runs the same iterations (no early exit) because of the warp reductions, and a warp skips the splats that
    none of its rows can take (:func:`rows_miss`). On CUDA a
    warp's ten sums are reduce-scattered over its lanes and ten lanes (six alpha-only) add one each, in one atomic
    instruction. The launch covers the tiles from ``first_tile`` on (0 on CUDA; a chunk
    of them per host thread on the CPU, each into its own ``adj_splats``).
    """
    tid = wp.tid()
    where = tile_pixel_column(tid + first_tile * BACKWARD_THREADS_PER_TILE, tiles_x)
    tile = where[0]
    px = where[1]
    py = where[2]  # the top pixel of the thread's column
    rank = tid % BACKWARD_THREADS_PER_TILE
    start = tile_starts[tile]
    stage = splat_stage()

    ends = column_int()
    t_final = column_float()
    g_rgb = column_rgb()
    g_alpha = column_float()
    g_depth = column_float()
    behind_rgb = column_rgb()
    thread_end = start
    for p in range(PIXELS_PER_THREAD):
        ends[p] = start  # no splat for a pixel outside the image
        t_final[p] = 1.0
        if px < width and py + p < height:
            ends[p] = contributor_end[py + p, px]
            t_final[p] = final_transmittance[py + p, px]
            g_alpha[p] = adj_alpha[py + p, px]
            if with_color != 0:
                g_rgb[p] = adj_rgb[py + p, px]
                g_depth[p] = adj_depth[py + p, px]
        behind_rgb[p] = t_final[p] * background
        thread_end = wp.max(thread_end, ends[p])
    transmittance = t_final
    behind_depth = column_float()

    component = scatter_component(lane_index())  # the warp sum this lane adds (CUDA)
    fields = SPLAT_GRADIENT_FIELDS if with_color != 0 else SPLAT_GEOMETRY_FIELDS
    warp_end = warp_max(thread_end)
    first_row = -warp_max(-py)  # the rows of this thread's warp (of this thread's column on the CPU)
    last_row = warp_max(py + PIXELS_PER_THREAD - 1)
    last = block_max(thread_end)
    while last > start:
        first = wp.max(start, last - PIXELS_PER_TILE)
        stage_batch(
            stage,
            rank,
            BACKWARD_THREADS_PER_TILE,
            first,
            last - first,
            splat_ids,
            records,
            with_color,
            1,
        )
        for step in range(last - first):
            k = last - first - 1 - step
            j = first + k
            if j >= warp_end:
                continue
            s = batch_splat(stage, k, j, sorted_splats, with_color, 1)
            if rows_miss(s.mean[1], s.reach_y, first_row, last_row):
                continue  # the same on every lane of the warp: no pixel of the warp takes the splat
            gradient = vec10()
            any_valid = False
            for p in range(PIXELS_PER_THREAD):
                pixel_gradient, valid, t, rgb_behind, depth_behind = pixel_splat_adjoint(
                    s,
                    wp.vec2(float(px) + 0.5, float(py + p) + 0.5),
                    j < ends[p],
                    t_final[p],
                    g_rgb[p],
                    g_alpha[p],
                    g_depth[p],
                    transmittance[p],
                    behind_rgb[p],
                    behind_depth[p],
                )
                gradient += pixel_gradient
                any_valid = any_valid or valid
                transmittance[p] = t
                behind_rgb[p] = rgb_behind
                behind_depth[p] = depth_behind
            if warp_any(any_valid):
                i = batch_splat_id(stage, k, j, splat_ids)
                if on_cuda():
                    total = warp_scatter_sum10(gradient)
                    if component >= 0 and component < fields:
                        wp.atomic_add(adj_splats, i, component, total)
                elif with_color != 0:  # constant trip counts: unrolled
                    for c in range(SPLAT_GRADIENT_FIELDS):
                        wp.atomic_add(adj_splats, i, c, gradient[c])
                else:
                    for c in range(SPLAT_GEOMETRY_FIELDS):
                        wp.atomic_add(adj_splats, i, c, gradient[c])
        block_sync()  # the batch is read before the next one overwrites it
        last = first
