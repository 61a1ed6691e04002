"""Image-space losses and overlap counts, accumulated into one-element device arrays.

Every loss kernel adds ``weight · mean over pixels`` of its term into ``loss[0]`` with ``wp.atomic_add`` so
several terms can share one scalar on a ``wp.Tape`` (whose automatic adjoint of these loop-free kernels is
exact). Images are (H, W) arrays indexed [row, column].
"""

import warp as wp


@wp.kernel
def silhouette_loss_kernel(
    alpha: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss += weight · mean_p (alpha_p − target_p)²; alpha = rendered coverage, target in [0, 1]."""
    i, j = wp.tid()
    d = alpha[i, j] - target[i, j]
    scale = weight / float(alpha.shape[0] * alpha.shape[1])
    wp.atomic_add(loss, 0, scale * d * d)


@wp.kernel
def image_target_loss_kernel(
    rgb: wp.array2d(dtype=wp.vec3),
    target: wp.array2d(dtype=wp.vec3),
    weight: float,
    loss: wp.array(dtype=float),
):
    """loss += weight · ½ · mean_p ‖rgb_p − target_p‖²; ``target`` is a constant (stop-gradient) image."""
    i, j = wp.tid()
    d = rgb[i, j] - target[i, j]
    scale = 0.5 * weight / float(rgb.shape[0] * rgb.shape[1])
    wp.atomic_add(loss, 0, scale * wp.dot(d, d))


@wp.kernel
def silhouette_overlap_kernel(
    alpha: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    threshold: float,
    counts: wp.array(dtype=int),
):
    """counts[0] += |A ∩ B|, counts[1] += |A ∪ B| for A = {alpha > threshold}, B = {target > threshold}."""
    i, j = wp.tid()
    a = alpha[i, j] > threshold
    b = target[i, j] > threshold
    if a and b:
        wp.atomic_add(counts, 0, 1)
    if a or b:
        wp.atomic_add(counts, 1, 1)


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
