"""Exception types of warpcage.

Every error that bad input can cause is one of these, so callers can catch ``WarpcageError`` alone.
Messages name the file (when there is one) and say what is wrong in one line.
"""

from __future__ import annotations

import os

__all__ = [
    "WarpcageError",
    "SceneFormatError",
    "SplatDataError",
    "CameraError",
    "CageError",
    "SketchError",
    "ModelError",
]


class WarpcageError(Exception):
    """Base class of every error warpcage raises on bad input or an impossible request."""

    def __init__(self, message: str, *, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class SceneFormatError(WarpcageError, ValueError):
    """A scene file (PLY, .splat, USD) is unreadable, truncated or violates its format."""


class SplatDataError(WarpcageError, ValueError):
    """Gaussian splat arrays have wrong shapes, dtypes or non-finite values."""


class CameraError(WarpcageError, ValueError):
    """A camera description (arguments or JSON file) is invalid."""


class CageError(WarpcageError, ValueError):
    """A cage mesh is missing, malformed, or not usable for deformation (not closed, splats outside, ...)."""


class SketchError(WarpcageError, ValueError):
    """A sketch or target silhouette is empty, unreadable, wrongly sized or inconsistent."""


class ModelError(WarpcageError, ValueError):
    """A guidance model directory, manifest or ONNX graph is missing or does not match its contract."""
