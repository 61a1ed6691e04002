"""Images on the host: the one PNG writer, and the depth image for viewing.

Every PNG warpcage writes (renders, masks, depth, overlays, the loss plot's frame) goes through
:func:`write_png`, atomically.
"""

from __future__ import annotations

import io
import os

import numpy as np

from .atomic_file import atomic_output
from .errors import OutputError, WarpcageError

__all__ = ["depth_to_unit", "write_png"]


def write_png(image: np.ndarray, path: str | os.PathLike, *, bit_depth: int = 8) -> None:
    """Write an image with values in [0, 1] (clipped) as a PNG, atomically.

    A coverage mask is a grayscale image: 0 = background, 1 (255) = object.

    Args:
        image: (H, W, 3) RGB or (H, W) grayscale, float, linear values in [0, 1] (values outside are clipped).
        path: Destination ``.png`` file.
        bit_depth: 8, or 16 (grayscale only, e.g. for depth).

    Raises:
        OutputError: an empty or wrongly shaped image, a non-finite value, or a bad ``bit_depth`` (naming the
            file); the file is then not written.
    """
    from PIL import Image

    array = np.asarray(image, dtype=np.float64)
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise OutputError(f"image must be (H, W) or (H, W, 3), got shape {array.shape}", path=path)
    if array.size == 0:
        raise OutputError(f"cannot write an empty {array.shape} image", path=path)
    if not np.isfinite(array).all():
        raise OutputError("image has non-finite values", path=path)
    if bit_depth not in (8, 16) or (bit_depth == 16 and array.ndim != 2):
        raise OutputError("bit_depth must be 8, or 16 for a grayscale image", path=path)
    array = np.clip(array, 0.0, 1.0)
    if bit_depth == 8:
        picture = Image.fromarray(np.round(array * 255.0).astype(np.uint8))
    else:
        picture = Image.fromarray(np.round(array * 65535.0).astype(np.uint16))
    buffer = io.BytesIO()
    picture.save(buffer, format="PNG")
    with atomic_output(path, "wb") as handle:
        handle.write(buffer.getvalue())


def depth_to_unit(depth: np.ndarray, alpha: np.ndarray, *, min_alpha: float = 0.05) -> np.ndarray:
    """Depth image for viewing: the expected depth depth/alpha mapped linearly to [0.1, 1] (near = 1,
    far = 0.1) over the pixels with alpha >= ``min_alpha``; other pixels are 0.

    Args:
        depth: Alpha-weighted camera-space depth of a render (world units), shape (H, W).
        alpha: Coverage of the same render, shape (H, W).
        min_alpha: Coverage below which a pixel counts as empty.

    Returns:
        Shape (H, W) float32 in [0, 1].
    """
    depth = np.asarray(depth, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    if depth.shape != alpha.shape or depth.ndim != 2:
        raise WarpcageError(f"depth and alpha must be (H, W) arrays of one shape, got {depth.shape}, {alpha.shape}")
    covered = alpha >= min_alpha
    out = np.zeros(depth.shape, dtype=np.float32)
    if covered.any():
        expected = depth[covered] / alpha[covered]
        lo, hi = expected.min(), expected.max()
        t = (expected - lo) / (hi - lo) if hi > lo else np.zeros_like(expected)
        out[covered] = (1.0 - 0.9 * t).astype(np.float32)
    return out
