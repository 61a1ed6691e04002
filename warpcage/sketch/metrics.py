"""Silhouette metrics: IoU of a rendered alpha against a target coverage mask."""

from __future__ import annotations

import numpy as np

from ..errors import SketchError
from .fill import _check_mask

__all__ = ["silhouette_iou", "soft_iou"]


def silhouette_iou(alpha: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> float:
    """Intersection over union of two silhouettes binarised at ``threshold`` (value > threshold is inside).

    Args:
        alpha: Rendered alpha (activated opacity accumulated), shape [H, W], in [0, 1].
        target: Target coverage, shape [H, W], in [0, 1].
        threshold: Binarisation level.

    Returns:
        |A ∩ B| / |A ∪ B| in [0, 1]; 1.0 when both silhouettes are empty.
    """
    a, b = _check_pair(alpha, target)
    a, b = a > threshold, b > threshold
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def soft_iou(alpha: np.ndarray, target: np.ndarray) -> float:
    """Soft IoU Σ a·t / Σ (a + t − a·t) of two coverage maps (equals :func:`silhouette_iou` for 0/1 maps).

    Args:
        alpha: Rendered alpha, shape [H, W], in [0, 1].
        target: Target coverage, shape [H, W], in [0, 1].

    Returns:
        Soft IoU in [0, 1]; 1.0 when both maps are all zero. Fractional pixels count as partly disjoint, so
        two identical anti-aliased maps score a little below 1.
    """
    a, b = _check_pair(alpha, target)
    intersection = float(np.sum(a * b))
    union = float(np.sum(a + b - a * b))
    return 1.0 if union == 0.0 else intersection / union


def _check_pair(alpha: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = _check_mask(alpha, "alpha"), _check_mask(target, "target")
    if a.shape != b.shape:
        raise SketchError(f"alpha has shape {a.shape} but target has shape {b.shape}")
    return a, b
