"""Launching the per-pixel image kernels of :mod:`warpcage.kernels.losses` (silhouette and image-target losses,
silhouette overlap counts).

Each warp of such a launch sums its pixels with shuffles before one atomic, so every warp must be whole: the
launch is sized here to the image's pixel count in :func:`~warpcage.parallel.whole_warps` (the extra threads add
nothing).
"""

from __future__ import annotations

from typing import Sequence

import warp as wp

from .parallel import whole_warps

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
    threads = whole_warps(image.shape[0] * image.shape[1])
    wp.launch(kernel, dim=threads, inputs=list(inputs), outputs=list(outputs), device=device or image.device)
