"""Launching the per-pixel image kernels of :mod:`warpcage.kernels.losses` (silhouette and image-target losses,
silhouette overlap counts).

Each warp of such a launch sums its pixels with shuffles before one atomic, so every warp must be whole: the
launch is sized here, the one place that does it, to the image's pixel count rounded up to a multiple of
``WARP_SIZE`` (the extra threads add nothing).
"""

from __future__ import annotations

from typing import Sequence

import warp as wp

from .kernels.lanes import WARP_SIZE

__all__ = ["launch_per_pixel"]


def launch_per_pixel(kernel: wp.Kernel, inputs: Sequence, outputs: Sequence, device=None) -> None:
    """Launch ``kernel`` (one of ``kernels.losses``' per-pixel kernels) over the pixels of its first input, an (H, W)
    image, in whole warps. It is recorded on an active ``wp.Tape`` like any launch.

    Args:
        kernel: The Warp kernel.
        inputs: Its inputs, the (H, W) image it reads first (rendered alpha or rgb) at the front.
        outputs: Its outputs.
        device: Warp device; None = the image's.
    """
    image = inputs[0]
    threads = -(-image.shape[0] * image.shape[1] // WARP_SIZE) * WARP_SIZE
    wp.launch(kernel, dim=threads, inputs=list(inputs), outputs=list(outputs), device=device or image.device)
