"""Host geometry of triangle meshes (numpy, float64): normals, areas, volumes, degeneracy, adjacency.

Every module that measures a cage on the host uses these functions, so one face is degenerate, or one
normal points outward, by one definition everywhere.

Conventions: ``vertices`` (V, 3) float, world units; ``faces`` (F, 3) integer vertex indices,
counter-clockwise seen from outside, so (P1 − P0) × (P2 − P0) points outward. Nothing here validates its
input: :func:`warpcage.cage.cage_arrays` does.
"""

from __future__ import annotations

import math

import igl
import numpy as np

from .errors import CageError

__all__ = [
    "DEGENERATE_AREA_FRACTION",
    "bbox_diagonal",
    "degenerate_faces",
    "double_areas",
    "edge_adjacent_faces",
    "edge_face_slots",
    "face_normals",
    "signed_volumes",
    "triangle_quality",
    "unit_face_normals",
]

#: A face is degenerate (zero area) when twice its area is at most this fraction of the squared
#: bounding-box diagonal of the mesh's vertices (:func:`degenerate_faces`).
DEGENERATE_AREA_FRACTION = 1.0e-12


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted face normals (P1 − P0) × (P2 − P0), shape (F, 3) float64; length = twice the area."""
    p0, p1, p2 = (np.asarray(vertices, dtype=np.float64)[faces[:, k]] for k in range(3))
    return np.cross(p1 - p0, p2 - p0)


def unit_face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit outward face normals, shape (F, 3) float64; a zero row for a face of exactly zero area."""
    normals = face_normals(vertices, faces)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0.0)


def double_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice the area of every face, world units², shape (F,) float64 (the NJF face weights)."""
    return np.linalg.norm(face_normals(vertices, faces), axis=1)


def signed_volumes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed volume P0 · (P1 × P2) / 6 of the tetrahedron of each face with the origin, world units³, (F,).

    Their sum over a closed surface is its enclosed volume, positive when the faces point outward.
    """
    p0, p1, p2 = (np.asarray(vertices, dtype=np.float64)[faces[:, k]] for k in range(3))
    return np.einsum("ij,ij->i", p0, np.cross(p1, p2)) / 6.0


def bbox_diagonal(vertices: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``vertices`` (V ≥ 1), world units."""
    vertices = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Mask of the zero-area faces, shape (F,) bool: twice the area ≤ ``DEGENERATE_AREA_FRACTION`` ×
    (bounding-box diagonal of all vertices)². Faces repeating a vertex index are always degenerate."""
    if len(faces) == 0:
        return np.zeros(0, dtype=bool)
    return double_areas(vertices, faces) <= DEGENERATE_AREA_FRACTION * bbox_diagonal(vertices) ** 2


def edge_adjacent_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of faces sharing an edge, and that edge.

    A non-manifold edge used by k faces gives all k (k − 1) / 2 pairs.

    Returns:
        pairs: Face indices (i, j), i < j in the order the faces list them, shape (E, 2) int32.
        edges: The shared edge of each pair as vertex indices (low, high), shape (E, 2) int64.
    """
    faces = np.asarray(faces, dtype=np.int64)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owners = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((owners, edges[:, 1], edges[:, 0]))
    edges, owners = edges[order], owners[order]
    starts = np.flatnonzero(np.r_[True, np.any(edges[1:] != edges[:-1], axis=1)])
    sizes = np.diff(np.r_[starts, len(edges)])
    pairs, pair_edges = [], []
    for start, size in zip(starts[sizes >= 2], sizes[sizes >= 2]):
        group = owners[start : start + size]
        for a in range(size):
            for b in range(a + 1, size):
                pairs.append((group[a], group[b]))
                pair_edges.append(edges[start])
    if not pairs:
        return np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int64)
    return np.asarray(pairs, np.int32), np.asarray(pair_edges, np.int64)


def edge_face_slots(faces: np.ndarray) -> np.ndarray:
    """Each edge of a closed, consistently oriented, edge-manifold mesh with the two faces that share it.

    Edge k of face j runs from ``faces[j, k]`` to ``faces[j, (k + 1) % 3]``. Row e is (j, k, j', k'): edge k of
    face j runs from the lower vertex index to the higher, edge k' of face j' back. Rows sorted by (low, high).

    Returns:
        Shape (3F / 2, 4) int32.

    Raises:
        CageError: some directed edge does not have its reverse exactly once (the mesh is not closed and
            consistently oriented; :func:`warpcage.cage.cage_arrays` with ``require="closed"`` rules that out).
    """
    faces = np.asarray(faces, dtype=np.int64)
    starts, ends = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    rising = np.flatnonzero(starts < ends)
    falling = np.flatnonzero(starts > ends)
    rising = rising[np.lexsort((ends[rising], starts[rising]))]
    falling = falling[np.lexsort((starts[falling], ends[falling]))]
    matched = len(rising) == len(falling) and np.array_equal(starts[rising], ends[falling])
    if not (matched and np.array_equal(ends[rising], starts[falling])):
        raise CageError("the mesh is not closed and consistently oriented: an edge lacks its reverse")
    if np.any((np.diff(starts[rising]) == 0) & (np.diff(ends[rising]) == 0)):
        raise CageError("the mesh is not edge-manifold: a directed edge is used twice")
    return np.stack([rising // 3, rising % 3, falling // 3, falling % 3], axis=1).astype(np.int32)


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """(smallest interior angle in degrees, largest aspect ratio) over non-degenerate ``faces``.

    The aspect ratio is circumradius / (2 · inradius): 1 for an equilateral triangle. With no faces the
    result is (0, inf).
    """
    if len(faces) == 0:
        return 0.0, math.inf
    vertices = np.asarray(vertices, dtype=np.float64)
    p0, p1, p2 = (vertices[faces[:, k]] for k in range(3))
    a, b, c = (np.linalg.norm(p1 - p2, axis=1), np.linalg.norm(p2 - p0, axis=1), np.linalg.norm(p0 - p1, axis=1))
    area = 0.5 * double_areas(vertices, faces)
    angles = igl.internal_angles(vertices, np.asarray(faces, dtype=np.int64))
    circumradius = a * b * c / (4.0 * area)
    inradius = 2.0 * area / (a + b + c)
    return float(np.degrees(angles.min())), float((circumradius / (2.0 * inradius)).max())
