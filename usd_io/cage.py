"""Deformation cages as guide ``UsdGeom.Mesh`` prims (``purpose = guide``), and back.

A cage is a closed triangle mesh: vertices [V, 3] (float64 in warpcage) and faces [F, 3] (int32), counter-
clockwise seen from outside. USD's default ``orientation = rightHanded`` means the same thing: a face's
vertices run counter-clockwise seen from the side its right-hand-rule normal (p1 − p0) × (p2 − p0) points
to, which is its front ("UsdGeomMesh: orientation"). So faces are written as they are. Reading flips the
winding of ``leftHanded`` meshes and of meshes under a mirroring transform, and fan-triangulates polygons.

An animated cage keeps its topology (``faceVertexCounts``, ``faceVertexIndices`` authored once) and time-
samples ``points`` and ``extent``.
"""

from __future__ import annotations

import os

import numpy as np
from pxr import Usd, UsdGeom, Vt

from warpcage.confine import ConfineRoot
from warpcage.errors import CageError, SceneFormatError
from warpcage.limits import LIMITS, check_limit
from warpcage.types import CageLike

from .diagnostics import usd_diagnostics
from .stage import (
    as_prim_path,
    authored_type,
    define_ancestors,
    describe_name,
    get_value,
    source_name,
    stage_from_source,
    stage_identifier,
    time_code,
    world_matrix,
)

__all__ = ["add_usd_cage", "cage_arrays", "read_usd_cage", "set_usd_cage_points"]


def cage_arrays(cage) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float64, faces [F, 3] int32) of a cage object or a ``(vertices, faces)`` pair.

    Raises:
        CageError: wrong shapes, non-finite vertices, or face indices out of range.
    """
    if hasattr(cage, "vertices") and hasattr(cage, "faces"):
        vertices, faces = cage.vertices, cage.faces
    else:
        try:
            vertices, faces = cage
        except (TypeError, ValueError):
            raise CageError("a cage must have .vertices and .faces or be a (vertices, faces) pair") from None
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise CageError(f"cage vertices must have shape (V, 3), got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise CageError("cage vertices have non-finite values")
    if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and faces.dtype.kind not in "iu"):
        raise CageError(f"cage faces must be integer triangles of shape (F, 3), got {faces.shape} {faces.dtype}")
    faces = faces.astype(np.int32)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise CageError(f"cage face indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
    return vertices, faces


def _points_extent(points: np.ndarray) -> np.ndarray:
    if len(points) == 0:
        return np.zeros((2, 3), dtype=np.float32)
    lo = np.nextafter(points.min(axis=0).astype(np.float32), np.float32(-np.inf))
    hi = np.nextafter(points.max(axis=0).astype(np.float32), np.float32(np.inf))
    return np.stack([lo, hi])


def set_usd_cage_points(mesh: UsdGeom.Mesh, vertices: np.ndarray, time: Usd.TimeCode) -> None:
    """Author cage ``points`` [V, 3] and the matching ``extent`` on a mesh at ``time``."""
    points = np.ascontiguousarray(vertices, dtype=np.float32)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points), time)
    mesh.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(_points_extent(points)), time)


def add_usd_cage(
    stage: Usd.Stage, cage: CageLike, prim_path: str = "/Scene/Cage", *, time: float | None = None
) -> Usd.Prim:
    """Author a cage as a guide ``UsdGeom.Mesh`` (right-handed, subdivision ``none``) on an open stage.

    Args:
        stage: Stage to author into.
        cage: Object with ``.vertices`` [V, 3] and ``.faces`` [F, 3], or a ``(vertices, faces)`` pair; faces
            counter-clockwise seen from outside.
        prim_path: Absolute prim path; missing ancestors become ``UsdGeom.Xform``.
        time: Time code for ``points`` and ``extent`` (``None``: default values). Topology is not animated:
            a second call on the same prim must pass the same faces.

    Raises:
        CageError: invalid cage arrays, or faces that differ from those already on the prim.
    """
    vertices, faces = cage_arrays(cage)
    path = define_ancestors(stage, prim_path)
    mesh = UsdGeom.Mesh.Define(stage, path)
    indices = mesh.GetFaceVertexIndicesAttr()
    if indices.HasAuthoredValue():
        if not np.array_equal(np.array(indices.Get(), dtype=np.int64), faces.reshape(-1)):
            raise CageError(f"{path} already holds a cage with other faces; cage topology cannot be animated")
    else:
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1))))
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr().Set(True)
        mesh.CreatePurposeAttr().Set(UsdGeom.Tokens.guide)
    set_usd_cage_points(mesh, vertices, time_code(time))
    return mesh.GetPrim()


def _guide_meshes(stage: Usd.Stage) -> tuple[list[Usd.Prim], list[Usd.Prim]]:
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    meshes = [p for p in Usd.PrimRange.Stage(stage, predicate) if p.IsA(UsdGeom.Mesh)]
    guides = [p for p in meshes if UsdGeom.Imageable(p).ComputePurpose() == UsdGeom.Tokens.guide]
    return guides, meshes


def read_usd_cage(
    source: str | os.PathLike | Usd.Stage,
    *,
    prim_path: str | None = None,
    time: float | None = None,
    apply_transforms: bool = True,
    confine: ConfineRoot = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Read a cage mesh as (vertices [V, 3] float64, faces [F, 3] int32), faces counter-clockwise seen from
    outside, vertices in world space.

    Args:
        source: USD file or open stage.
        prim_path: The mesh prim; ``None`` picks the stage's only guide-purpose mesh.
        time: Time code for the points (``None``: default value, else the earliest time sample).
        apply_transforms: Map the points by the prim's local-to-world transform (a mirroring transform
            also flips the winding, so faces stay outward).
        confine: Folder the file and every layer it composes must lie in (see
            :func:`~warpcage.usd_io.open_usd_stage`); None: no confinement.

    Raises:
        SceneFormatError: missing file, no such (or an ambiguous) mesh, or malformed mesh data (no points,
            wrongly typed ``points`` / ``faceVertexCounts`` / ``faceVertexIndices``, indices out of range,
            faces with fewer than three vertices, counts that do not add up, non-finite points).
        LimitError: more points than ``LIMITS.max_cage_vertices`` or more polygons (or triangles after fan
            triangulation) than ``LIMITS.max_cage_faces``, checked before the arrays are converted.
        ConfinementError: the file or a dependency lies outside ``confine``.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
        where = stage_identifier(stage)
        guides, meshes = _guide_meshes(stage)
        if prim_path is None:
            if len(guides) != 1:
                found = guides or meshes
                listing = _listing(found)
                if not guides:
                    listing = f"meshes of other purposes: {listing}"
                raise SceneFormatError(
                    f"expected exactly one guide-purpose mesh as the cage, found {len(guides)} ({listing}); "
                    "pass prim_path",
                    path=where,
                )
            prim = guides[0]
        else:
            prim = stage.GetPrimAtPath(as_prim_path(prim_path))
            if not prim.IsValid() or not prim.IsA(UsdGeom.Mesh):
                raise SceneFormatError(f"no mesh prim at {prim_path} (meshes: {_listing(meshes)})", path=where)
        return _read_cage_prim(prim, time_code(time), apply_transforms, where)


def _listing(prims: list[Usd.Prim], limit: int = 10) -> str:
    names = ", ".join(describe_name(p.GetPath()) for p in prims[:limit])
    return (names + (" ..." if len(prims) > limit else "")) or "none"


def _read_cage_prim(prim: Usd.Prim, tc: Usd.TimeCode, apply_transforms: bool, where: str):
    mesh = UsdGeom.Mesh(prim)
    path = describe_name(prim.GetPath())

    def fail(message: str) -> SceneFormatError:
        return SceneFormatError(f"{path}: {message}", path=where)

    points = get_value(mesh.GetPointsAttr(), tc)
    counts = get_value(mesh.GetFaceVertexCountsAttr(), tc)
    indices = get_value(mesh.GetFaceVertexIndicesAttr(), tc)
    if points is None or counts is None or indices is None:
        raise fail("mesh needs points, faceVertexCounts and faceVertexIndices")
    for attr, value, classes, expected in (
        (mesh.GetPointsAttr(), points, _POINT_ARRAYS, "point3f[]"),
        (mesh.GetFaceVertexCountsAttr(), counts, (Vt.IntArray,), "int[]"),
        (mesh.GetFaceVertexIndicesAttr(), indices, (Vt.IntArray,), "int[]"),
    ):
        if not isinstance(value, classes):
            raise fail(f"{attr.GetName()}: authored as {authored_type(value, attr)}, expected {expected}")
    check_limit(len(points), "max_cage_vertices", f"{path}.points: cage vertices", path=where)
    check_limit(len(counts), "max_cage_faces", f"{path}.faceVertexCounts: cage faces", path=where)
    if len(indices) - 2 * len(counts) > LIMITS.max_cage_faces:
        check_limit(
            len(indices) - 2 * len(counts),
            "max_cage_faces",
            f"{path}: cage triangles after fan triangulation",
            path=where,
        )
    vertices = np.array(points, dtype=np.float64).reshape(-1, 3)
    counts = np.array(counts, dtype=np.int64)
    indices = np.array(indices, dtype=np.int64)
    if not np.all(np.isfinite(vertices)):
        raise fail("points have non-finite values")
    if np.any(counts < 3) or counts.sum() != len(indices):
        raise fail(f"faceVertexCounts must be ≥ 3 each and sum to len(faceVertexIndices) = {len(indices)}")
    if indices.size and (indices.min() < 0 or indices.max() >= len(vertices)):
        raise fail(f"faceVertexIndices out of range [0, {len(vertices)})")
    faces = _fan_triangulate(counts, indices)
    flip = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    if apply_transforms:
        matrix = world_matrix(prim, tc)
        if not np.all(np.isfinite(matrix)):
            raise fail("the prim's transform has non-finite values")
        if not np.array_equal(matrix, np.eye(4)):
            vertices = vertices @ matrix[:3, :3].T + matrix[:3, 3]
            flip ^= bool(np.linalg.det(matrix[:3, :3]) < 0)
    if flip:
        faces = faces[:, ::-1]
    return vertices, np.ascontiguousarray(faces, dtype=np.int32)


#: Vt arrays accepted for a cage's points (float, double and half precision).
_POINT_ARRAYS = (Vt.Vec3fArray, Vt.Vec3dArray, Vt.Vec3hArray)


def _fan_triangulate(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Triangles (first, k, k + 1) of every polygon, keeping its winding, shape [Σ(count − 2), 3]."""
    if counts.size and np.all(counts == 3):
        return indices.reshape(-1, 3)
    if counts.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    per_polygon = counts - 2
    polygon = np.repeat(np.arange(len(counts)), per_polygon)
    first_triangle = np.concatenate([[0], np.cumsum(per_polygon)[:-1]])
    k = np.arange(len(polygon)) - first_triangle[polygon] + 1  # 1 .. count - 2 within each polygon
    base = starts[polygon]
    return np.stack([indices[base], indices[base + k], indices[base + k + 1]], axis=1)
