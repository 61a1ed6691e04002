"""Host image helpers of the guidance pipelines: validation, resampling, masks → control images, foregrounds.

Images are numpy arrays indexed [row, column]: RGB (H, W, 3) and masks (H, W), float in [0, 1].
Resampling uses Pillow's float ("F") mode per channel: bilinear when enlarging and Pillow's antialiased
(support-scaled) bilinear filter when shrinking, so downsampled renders do not alias.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from ..errors import WarpcageError

__all__ = ["check_mask", "check_rgb", "control_image", "foreground_mask", "resize_image", "resize_mask"]


def check_rgb(image, name: str) -> np.ndarray:
    """``image`` as float32 (H, W, 3) finite; an (H, W, 4) image is composited over white by its alpha."""
    x = np.asarray(image, dtype=np.float32)
    if x.ndim != 3 or x.shape[2] not in (3, 4) or x.shape[0] < 1 or x.shape[1] < 1:
        raise WarpcageError(f"{name} must be an (H, W, 3) or (H, W, 4) image, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise WarpcageError(f"{name} has non-finite values")
    if x.shape[2] == 4:
        alpha = np.clip(x[..., 3:], 0.0, 1.0)
        x = x[..., :3] * alpha + (1.0 - alpha)
    return np.clip(x, 0.0, 1.0)


def check_mask(mask, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``mask`` as float32 (H, W) in [0, 1]; ``shape`` (H, W) when it must match an image."""
    m = np.asarray(mask, dtype=np.float32)
    if m.ndim != 2 or m.size == 0:
        raise WarpcageError(f"{name} must be an (H, W) mask, got shape {m.shape}")
    if shape is not None and m.shape != tuple(shape):
        raise WarpcageError(f"{name} has shape {m.shape}, expected {tuple(shape)}")
    if not np.all(np.isfinite(m)) or m.min() < 0.0 or m.max() > 1.0:
        raise WarpcageError(f"{name} values must be finite and in [0, 1]")
    return m


def _resize_plane(plane: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    if plane.shape == (h, w):
        return plane.astype(np.float32, copy=True)
    out = Image.fromarray(np.ascontiguousarray(plane, dtype=np.float32)).resize((w, h), Image.Resampling.BILINEAR)
    return np.asarray(out, dtype=np.float32)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resample an (H, W, C) float image to ``size`` = (h, w); values stay in the input's range."""
    x = np.asarray(image, dtype=np.float32)
    return np.stack([_resize_plane(x[..., c], size) for c in range(x.shape[2])], axis=-1)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resample an (H, W) mask to ``size`` = (h, w), clipped to [0, 1]."""
    return np.clip(_resize_plane(np.asarray(mask, dtype=np.float32), size), 0.0, 1.0)


def control_image(mask: np.ndarray, style: str) -> np.ndarray:
    """The ControlNet conditioning image of a silhouette mask, (H, W, 3) float32 in [0, 1].

    ``"mask"``: white shape on black; ``"inverted_mask"``: black shape on white; ``"outline"``: white
    contour on black (the mask's gradient magnitude, |∂x| + |∂y| of central differences, clipped to 1).
    """
    m = np.asarray(mask, dtype=np.float32)
    if style == "mask":
        plane = m
    elif style == "inverted_mask":
        plane = 1.0 - m
    elif style == "outline":
        gy, gx = np.gradient(m)
        plane = np.clip(2.0 * (np.abs(gx) + np.abs(gy)), 0.0, 1.0)
    else:
        raise WarpcageError(f"control image style must be 'mask', 'inverted_mask' or 'outline', got {style!r}")
    return np.repeat(plane[..., None], 3, axis=2).astype(np.float32)


def foreground_mask(
    image: np.ndarray,
    *,
    background: np.ndarray | None = None,
    low: float = 0.04,
    high: float = 0.12,
    alpha: np.ndarray | None = None,
) -> np.ndarray:
    """Soft foreground of a generated image, (H, W) float32 in [0, 1].

    With ``alpha`` (an RGBA decoder), that is the mask. Otherwise the background colour b is ``background`` or
    the per-channel median of the image's one-pixel border ring (the guidance renders have a plain white
    background, which the img2img model keeps), and a pixel's foreground value ramps linearly from 0 to 1 as
    its RGB distance ‖rgb − b‖₂ / √3 goes from ``low`` to ``high`` (defaults: 4 % and 12 % of the RGB cube's
    diagonal, above JPEG-like noise and below object/background contrast).
    """
    if alpha is not None:
        return np.clip(np.asarray(alpha, dtype=np.float32), 0.0, 1.0)
    x = np.asarray(image, dtype=np.float32)
    if background is None:
        ring = np.concatenate([x[0], x[-1], x[:, 0], x[:, -1]], axis=0)
        background = np.median(ring, axis=0)
    distance = np.linalg.norm(x - np.asarray(background, dtype=np.float32), axis=-1) / np.sqrt(3.0)
    return np.clip((distance - low) / max(high - low, 1e-6), 0.0, 1.0).astype(np.float32)
