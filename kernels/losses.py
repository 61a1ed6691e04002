"""Image-space losses and overlap counts, accumulated into one-element device arrays.

Every loss kernel adds ``weight · mean over pixels`` of its term into ``loss[0]`` so several terms can share one
scalar on a ``wp.Tape`` (whose automatic adjoint of these loop-free kernels is exact). Images are (H, W) arrays
indexed [row, column]. The kernels are launched over H · W threads rounded up to whole warps, one pixel each
(row-major; the extra threads add zero; ``warpcage.image_losses.launch_per_pixel``): on CUDA each warp sums its
pixels with shuffles and one lane adds the sum with one atomic (an atomic per pixel into one address
serialises: 0.46 ms at 512² on an H200); on the CPU every thread is a warp of one.
"""

import warp as wp

from warpcage.kernels.lanes import lane_index, warp_count, warp_sum


@wp.func
def pixel_of(t: int, width: int, count: int) -> wp.vec2i:
    """(row, column) of pixel t of a row-major image of ``count`` pixels, ``width`` a row; the last pixel for
    threads past the end (they weigh 0)."""
    p = wp.min(t, count - 1)
    row = p / width
    return wp.vec2i(row, p - row * width)


@wp.kernel
def silhouette_loss_kernel(
    alpha: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss += weight · mean_p (alpha_p − target_p)²; alpha = rendered coverage, target in [0, 1]."""
    t = wp.tid()
    count = alpha.shape[0] * alpha.shape[1]
    at = pixel_of(t, alpha.shape[1], count)
    d = wp.where(t < count, alpha[at[0], at[1]] - target[at[0], at[1]], 0.0)
    total = warp_sum(weight / float(count) * d * d)
    if lane_index() == 0:
        wp.atomic_add(loss, 0, total)


@wp.kernel
def image_target_loss_kernel(
    rgb: wp.array2d(dtype=wp.vec3),
    target: wp.array2d(dtype=wp.vec3),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss += weight · ½ · mean_p ‖rgb_p − target_p‖²; ``target`` is a constant (stop-gradient) image."""
    t = wp.tid()
    count = rgb.shape[0] * rgb.shape[1]
    at = pixel_of(t, rgb.shape[1], count)
    d = wp.where(t < count, 1.0, 0.0) * (rgb[at[0], at[1]] - target[at[0], at[1]])
    total = warp_sum(0.5 * weight / float(count) * wp.dot(d, d))
    if lane_index() == 0:
        wp.atomic_add(loss, 0, total)


@wp.kernel(enable_backward=False)
def silhouette_overlap_kernel(
    alpha: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    threshold: float,
    counts: wp.array(dtype=int),
):
    """counts[0] += |A ∩ B|, counts[1] += |A ∪ B| for A = {alpha > threshold}, B = {target > threshold}."""
    t = wp.tid()
    count = alpha.shape[0] * alpha.shape[1]
    at = pixel_of(t, alpha.shape[1], count)
    a = t < count and alpha[at[0], at[1]] > threshold
    b = t < count and target[at[0], at[1]] > threshold
    both = warp_count(a and b)
    either = warp_count(a or b)
    if lane_index() == 0:
        wp.atomic_add(counts, 0, both)
        wp.atomic_add(counts, 1, either)


@wp.kernel
def accumulate_loss_kernel(term: wp.array(dtype=float), loss: wp.array(dtype=float)):
    """loss[0] += term[0] (launched with dim 1): adds a separately kept loss term into the total."""
    wp.atomic_add(loss, 0, term[0])


@wp.kernel
def record_history_kernel(
    loss: wp.array(dtype=float),
    silhouette_loss: wp.array(dtype=float),
    counts: wp.array(dtype=int),
    step: wp.array(dtype=int),
    loss_history: wp.array(dtype=float),
    silhouette_history: wp.array(dtype=float),
    iou_history: wp.array(dtype=float),
):
    """Store this iteration's losses and IoU = |A∩B| / |A∪B| at index step[0] of the history arrays."""
    k = step[0]
    if k < loss_history.shape[0]:
        loss_history[k] = loss[0]
        silhouette_history[k] = silhouette_loss[0]
        union = counts[1]
        if union > 0:
            iou_history[k] = float(counts[0]) / float(union)
        else:
            iou_history[k] = 1.0
