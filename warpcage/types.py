"""Type aliases of warpcage's public signatures (documentation for readers and type checkers)."""

from __future__ import annotations

from typing import Protocol, Union

import numpy as np
import warp as wp

__all__ = ["CageLike", "Devicelike", "PointsLike"]

#: A Warp device: a name such as ``"cpu"`` or ``"cuda:0"``, a ``wp.Device``, or None (the inputs' device, or
#: Warp's default device for host inputs).
Devicelike = Union[str, "wp.Device", None]

#: Points as a host array of shape (P, 3) or a Warp ``vec3`` array of shape [P].
PointsLike = Union[np.ndarray, "wp.array"]


class CageLike(Protocol):
    """Anything with a cage's two arrays (``warpcage.Cage`` or a caller's own mesh object).

    Attributes:
        vertices: Vertex positions, world units, shape (V, 3).
        faces: Triangles, counter-clockwise seen from outside, shape (F, 3), integer.
    """

    vertices: np.ndarray
    faces: np.ndarray
