"""Cage coordinates (Green, 3D mean value) and the cage map x ↦ (f(x), J(x)) from a rest to a deformed cage.

Letters: P query points, V cage vertices, F cage faces (counter-clockwise seen from outside).

Two coordinate kinds, both with closed-form gradients evaluated in Warp kernels:

* ``"green"``: Green coordinates (Lipman, Levin, Cohen-Or 2008), the Variational Harmonic Maps member the
  paper uses: f(x) = Σ_i φ_i(x) v'_i + Σ_j ψ_j(x) s_j n'_j, with s_j n'_j the deformed face normal times the
  face's stretch factor (it depends on the deformed cage, and the gradient flows through it).
  Quasi-conformal; a similarity of the cage maps every interior point by exactly that similarity.
* ``"mvc"``: 3D mean value coordinates (Ju, Schaefer, Warren 2005): f(x) = Σ_i w_i(x) v'_i, affine-exact.

Both are defined for points strictly inside the cage (Σφ = 1 inside; Σφ = 0 outside for Green). Points
outside, or closer to the cage surface than a margin, follow an explicit policy (:class:`CageMap`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from typing import Callable, Literal, NamedTuple, cast

import numpy as np
import scipy.spatial
import warp as wp

from warpcage.kernels import deform as deform_kernels
from warpcage.kernels import green as green_kernels
from warpcage.kernels import mvc as mvc_kernels
from warpcage.kernels.lanes import WARP_SIZE

from .cage import cage_arrays
from .errors import CageError, SplatDataError, WarpcageNotice
from .geometry import bbox_diagonal, edge_face_slots
from .parallel import MIN_ROWS_PER_THREAD, Rows, launch_row_sums, launch_rows, sum_chunks
from .tape import active_tape
from .types import CageLike, Devicelike, PointsLike

__all__ = [
    "DEFAULT_MARGIN",
    "MAX_OUTSIDE_FRACTION",
    "MEMORY_BUDGET_FRACTION",
    "available_memory_bytes",
    "default_memory_budget_bytes",
    "CageBindingReport",
    "CageCoordinates",
    "CageMap",
    "CoordinateKind",
    "HalfTables",
    "HostCageCoordinates",
    "CoordinatesMode",
    "OutsidePolicy",
    "TablePrecision",
    "cage_coordinates",
    "classify_points",
    "dense_coordinate_bytes",
]

CoordinateKind = Literal["green", "mvc"]
#: What happens to splats outside the cage (see :class:`CageMap`); ``"auto"`` is the default everywhere.
OutsidePolicy = Literal["auto", "error", "rigid", "drop", "static"]
#: How the cage map evaluates coordinates: precomputed tables, recomputed per call, or chosen by memory.
CoordinatesMode = Literal["auto", "dense", "recompute"]
#: Which dense tables :meth:`CageMap.apply` reads: the float32 tables, or their float16 copies (half the memory
#: traffic, about 1e-4 relative error; an optimisation loop's choice on CUDA).
TablePrecision = Literal["float32", "float16"]

#: Share of the memory available when a map is built that its dense tables may take in ``"auto"`` mode.
MEMORY_BUDGET_FRACTION = 0.5
#: Available host memory assumed where the system does not say (bytes).
_UNKNOWN_HOST_MEMORY_BYTES = 4 * 1024**3
#: Default inside margin, as a fraction of the cage's bounding-box diagonal.
DEFAULT_MARGIN = 1.0e-3
#: Default width of the ``"static"`` policy's transition band: bound points closer than this to a static point
#: blend towards staying still (a fraction of the cage's bounding-box diagonal).
DEFAULT_BAND = 0.03
#: Points closer than this fraction of the bounding-box diagonal are "on the cage" for cage_coordinates().
ON_CAGE_TOLERANCE = 1.0e-6
#: With the default outside policy (``outside="auto"``), the largest weighted fraction of points that may lie
#: outside the cage (winding number ≤ ½); a cage that leaves more outside is taken for the wrong cage.
MAX_OUTSIDE_FRACTION = 0.5
#: Points per thread in the chunked adjoint kernels (one atomic per chunk and cage element).
BACKWARD_CHUNK = 256


# ---------------------------------------------------------------------------------------------- inputs
def _resolve_device(device, *arrays):
    if device is not None:
        return wp.get_device(device)
    for array in arrays:
        if isinstance(array, wp.array):
            return array.device
    return wp.get_device()


def _points_to_host(points, name: str = "points") -> np.ndarray:
    """Query points as a float32 (P, 3) host array; accepts numpy (P, 3) or a Warp vec3 array."""
    if isinstance(points, wp.array):
        if points.dtype == wp.vec3:
            array = points.numpy().reshape(-1, 3)
        elif points.ndim == 2 and points.shape[1] == 3:
            array = points.numpy()
        else:
            raise SplatDataError(f"{name} must be a Warp vec3 array of shape (P,), got {points.dtype} {points.shape}")
    else:
        array = np.asarray(points)
        if array.dtype.kind not in "fiu":
            raise SplatDataError(f"{name} must be a numeric array, got dtype {array.dtype}")
        if array.ndim != 2 or array.shape[1] != 3:
            raise SplatDataError(f"{name} must have shape (P, 3), got {array.shape}")
    array = np.ascontiguousarray(array, dtype=np.float32)
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        raise SplatDataError(f"{name} has {int(bad.sum())} non-finite row(s), first at index {int(np.argmax(bad))}")
    return array


def dense_coordinate_bytes(
    num_points: int, num_vertices: int, num_faces: int, kind: CoordinateKind = "green", *, gradients: bool = True
) -> int:
    """Bytes of dense coordinate tables: P·(V + F)·4 floats (×4 with gradients); F counts only for Green."""
    columns = num_vertices + (num_faces if kind == "green" else 0)
    return 4 * num_points * columns * (4 if gradients else 1)


def available_memory_bytes(device: Devicelike = None) -> int:
    """Memory free for new arrays on ``device``, bytes: a CUDA device's free memory, or the host's available
    memory (``MemAvailable`` of ``/proc/meminfo``, else free pages from ``os.sysconf``; 4 GiB where neither
    exists)."""
    dev = wp.get_device(device)
    if dev.is_cuda:
        return int(dev.free_memory)
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return _UNKNOWN_HOST_MEMORY_BYTES


def default_memory_budget_bytes(device: Devicelike = None) -> int:
    """The dense tables' budget of ``coordinates="auto"``: :data:`MEMORY_BUDGET_FRACTION` of
    :func:`available_memory_bytes` on ``device``, bytes."""
    return int(MEMORY_BUDGET_FRACTION * available_memory_bytes(device))


def _check_kind(kind: str) -> None:
    if kind not in ("green", "mvc"):
        raise CageError(f"kind must be 'green' or 'mvc', got {kind!r}")


# ---------------------------------------------------------------------------------------------- classify
def classify_points(points, vertices, faces, *, device=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Generalised winding number, distance to the cage surface and nearest face of every point.

    Args:
        points: Query points, world space, shape (P, 3) numpy or (P,) Warp vec3.
        vertices: Cage vertices, shape (V, 3).
        faces: Cage faces, shape (F, 3), counter-clockwise seen from outside.
        device: Warp device; ``None`` means the device of ``points`` (Warp's default for host arrays).

    Returns:
        winding (P,) float32 (Σ_faces Ω/4π: 1 inside, 0 outside), distance (P,) float32 (world units),
        nearest_face (P,) int32.
    """
    device = _resolve_device(device, points)
    host = _points_to_host(points)
    v, f = cage_arrays(vertices, faces, require="closed")
    return _classify(host, v, f, device)


def _classify(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, device) -> tuple:
    count = len(points)
    winding = wp.empty(count, dtype=float, device=device)
    distance = wp.empty(count, dtype=float, device=device)
    nearest = wp.empty(count, dtype=wp.int32, device=device)
    launch_rows(
        green_kernels.classify_points_kernel,
        count,
        inputs=[
            Rows(wp.array(points, dtype=wp.vec3, device=device)),
            wp.array(vertices.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(faces, dtype=wp.vec3i, device=device),
        ],
        outputs=[Rows(winding), Rows(distance), Rows(nearest)],
        device=wp.get_device(device),
    )
    return winding.numpy(), distance.numpy(), nearest.numpy()


# ---------------------------------------------------------------------------------------------- coordinates
class HostCageCoordinates(NamedTuple):
    """Host (numpy float32) copies of :class:`CageCoordinates`; gradients are None when not computed."""

    phi: np.ndarray  # (P, V)
    psi: np.ndarray  # (P, F); (P, 0) for MVC
    grad_phi: np.ndarray | None  # (P, V, 3)
    grad_psi: np.ndarray | None  # (P, F, 3)
    winding: np.ndarray  # (P,)


@dataclasses.dataclass(frozen=True)
class CageCoordinates:
    """Dense cage coordinates of P points on a Warp device (rest cage only; no deformed cage involved).

    Attributes:
        kind: ``"green"`` or ``"mvc"``.
        phi: Vertex coordinates φ_i(x_p), shape (P, V), float32 (MVC: normalised weights w_i).
        psi: Face coordinates ψ_j(x_p), shape (P, F), float32; shape (P, 0) for MVC.
        grad_phi: ∇_x φ_i (world units⁻¹), shape (P, V), vec3; None without gradients.
        grad_psi: ∇_x ψ_j, shape (P, F), vec3 ((P, 0) for MVC); None without gradients.
        winding: Generalised winding number of each point (1 inside, 0 outside), shape (P,), float32
            (for Green Σ_i φ_i equals it).
    """

    kind: str
    phi: wp.array
    psi: wp.array
    grad_phi: wp.array | None
    grad_psi: wp.array | None
    winding: wp.array

    @property
    def num_points(self) -> int:
        return self.phi.shape[0]

    @property
    def nbytes(self) -> int:
        """Device memory held by the coordinate tables, bytes."""
        arrays = [self.phi, self.psi, self.grad_phi, self.grad_psi]
        return sum(a.capacity for a in arrays if a is not None)

    def numpy(self) -> HostCageCoordinates:
        """Host copies: phi (P, V), psi (P, F), grad_phi (P, V, 3), grad_psi (P, F, 3), winding (P,)."""
        p = self.num_points

        def grads(a):
            return None if a is None else a.numpy().reshape(p, a.shape[1], 3)

        return HostCageCoordinates(
            self.phi.numpy(), self.psi.numpy(), grads(self.grad_phi), grads(self.grad_psi), self.winding.numpy()
        )


class HalfTables(NamedTuple):
    """float16 copies of a dense map's tables, packed one 8-byte record per entry in one table (vertex columns,
    then face columns), each half divided by its largest magnitudes (every entry in [-1, 1], so none overflows;
    :meth:`CageMap.half_tables`).

    Attributes:
        terms: (P, V + F rounded up to even) vec4h: (∇φ / s_∇φ, φ / s_φ) per point and cage vertex in columns
            [0, V), then (∇ψ / s_∇ψ, ψ / s_ψ) per point and face (F = 0 for MVC), then a zero record where V + F
            is odd (so that record pairs are 16-byte aligned).
        num_vertices: V, where the face columns begin.
        scales: (s_φ, s_ψ, s_∇φ, s_∇ψ): the factors that give back the float32 values.
        num_columns: V + F, the columns that hold terms.
    """

    terms: wp.array
    num_vertices: int
    scales: wp.vec4
    num_columns: int

    @property
    def nbytes(self) -> int:
        """Device memory held by the copies, bytes."""
        return self.terms.capacity


def _packed_width(columns: int) -> int:
    """Records a row of the packed float16 table holds for V + F = ``columns``: rounded up to even (16-byte pairs)."""
    return columns + columns % 2


def _half_tables(tables: CageCoordinates) -> HalfTables:
    """The packed float16 copies of ``tables`` (with gradients), on their device; one read-back (each row's
    largest magnitudes, 16 bytes a row)."""
    dev = wp.get_device(tables.phi.device)
    full = [tables.phi, tables.psi, tables.grad_phi, tables.grad_psi]
    rows, num_vertices = tables.phi.shape
    columns = num_vertices + tables.psi.shape[1]
    lanes = WARP_SIZE if dev.is_cuda else 1
    row_largest = wp.zeros(rows, dtype=wp.vec4, device=dev)
    wp.launch(
        deform_kernels.largest_magnitudes_kernel,
        dim=(rows, lanes),
        inputs=full + [lanes],
        outputs=[row_largest],
        device=dev,
        record_tape=False,  # a copy of constant tables: nothing to differentiate
    )
    largest = row_largest.numpy().max(axis=0) if rows else np.zeros(4)
    scales = [float(m) if m > 0.0 else 1.0 for m in largest]
    terms = wp.empty((rows, _packed_width(columns)), dtype=wp.vec4h, device=dev)
    half = HalfTables(terms, num_vertices, wp.vec4(*scales), columns)
    if rows:
        wp.launch(
            deform_kernels.pack_half_tables_kernel,
            dim=terms.shape,
            inputs=full + [wp.vec4(*(1.0 / x for x in scales))],
            outputs=[half.terms],
            device=dev,
            record_tape=False,
        )
    return half


def _green_faces(vertices: wp.array, faces: wp.array) -> wp.array:
    """Per-face constants of the rest cage for the Green kernels, shape (F,), GreenFace."""
    green_faces = wp.empty(faces.shape[0], dtype=green_kernels.GreenFace, device=faces.device)
    wp.launch(
        green_kernels.compute_green_faces_kernel,
        dim=faces.shape[0],
        inputs=[vertices, faces],
        outputs=[green_faces],
        device=faces.device,
        record_tape=False,
    )
    return green_faces


def _green_rest_records(
    vertices: np.ndarray, faces: np.ndarray, edge_faces: np.ndarray, device
) -> tuple[wp.array, wp.array]:
    """The recompute kernels' rest records (:mod:`warpcage.kernels.green`): face corners (3F,) vec4 (P_k, 0) and
    edges (2E,) vec4 (P_a, ℓ), (P_b, 0), edge e running along edge ``edge_faces[e, 1]`` of face ``edge_faces[e, 0]``."""
    points = vertices.astype(np.float32)
    corners = np.zeros((len(faces), 3, 4), dtype=np.float32)
    corners[:, :, :3] = points[faces]
    face, slot = edge_faces[:, 0], edge_faces[:, 1]
    start, end = points[faces[face, slot]], points[faces[face, (slot + 1) % 3]]
    edges = np.zeros((len(edge_faces), 2, 4), dtype=np.float32)
    edges[:, 0, :3], edges[:, 1, :3] = start, end
    edges[:, 0, 3] = np.linalg.norm(end - start, axis=1)
    return (
        wp.array(corners.reshape(-1, 4), dtype=wp.vec4, device=device),
        wp.array(edges.reshape(-1, 4), dtype=wp.vec4, device=device),
    )


def _compute_coordinates(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, kind: str, gradients: bool, device, winding: np.ndarray
) -> CageCoordinates:
    count, num_vertices = len(points), len(vertices)
    num_faces = len(faces) if kind == "green" else 0
    # the kernels accumulate φ and ∇φ (a face adds to each of its corners) and write ψ and ∇ψ once per face
    phi = wp.zeros((count, num_vertices), dtype=float, device=device)
    psi = wp.empty((count, num_faces), dtype=float, device=device)
    grad_shape = (count, num_vertices) if gradients else (0, 0)
    grad_phi = wp.zeros(grad_shape, dtype=wp.vec3, device=device)
    grad_psi = wp.empty((count, num_faces) if gradients else (0, 0), dtype=wp.vec3, device=device)
    cage = [
        wp.array(vertices.astype(np.float32), dtype=wp.vec3, device=device),
        wp.array(faces, dtype=wp.vec3i, device=device),
    ]
    points_wp = Rows(wp.array(points, dtype=wp.vec3, device=device))
    grad_outputs = [Rows(grad_phi), Rows(grad_psi)] if gradients else [grad_phi, grad_psi]  # (0, 0) without
    dev = wp.get_device(device)
    if kind == "green":
        launch_rows(
            green_kernels.compute_green_coordinates_kernel,
            count,
            inputs=[points_wp, cage[1], _green_faces(*cage), int(gradients)],
            outputs=[Rows(phi), Rows(psi), *grad_outputs],
            device=dev,
        )
    else:
        launch_rows(
            mvc_kernels.compute_mvc_coordinates_kernel,
            count,
            inputs=[points_wp, *cage, int(gradients)],
            outputs=[Rows(phi), grad_outputs[0]],
            device=dev,
        )
    return CageCoordinates(
        kind,
        phi,
        psi,
        grad_phi if gradients else None,
        grad_psi if gradients else None,
        wp.array(winding, dtype=float, device=device),
    )


def cage_coordinates(
    points: PointsLike,
    vertices: PointsLike,
    faces: np.ndarray,
    *,
    kind: CoordinateKind = "green",
    gradients: bool = True,
    device: Devicelike = None,
) -> CageCoordinates:
    """Dense cage coordinates of points w.r.t. a rest cage, with their gradients, on a Warp device.

    One thread per point loops over the faces and accumulates its own row (no atomics). Green coordinates
    are evaluated in float32 with cancellation-free edge terms; MVC per-face terms in float64.

    Args:
        points: Query points, world space, shape (P, 3) numpy or (P,) Warp vec3. Points outside the cage get
            well-defined values (Green: Σφ = 0 there), but only interior points reproduce the map.
        vertices: Rest cage vertices, world space, shape (V, 3).
        faces: Cage faces, shape (F, 3) int, counter-clockwise seen from outside; closed and manifold.
        kind: ``"green"`` (φ and ψ) or ``"mvc"`` (normalised mean value weights in ``phi``, ``psi`` empty).
        gradients: Also compute ∇φ and ∇ψ (4× the memory).
        device: Warp device; ``None`` means the device of ``points`` (Warp's default for host arrays).

    Returns:
        CageCoordinates with float32 tables phi (P, V), psi (P, F) and, with gradients, vec3 tables.

    Raises:
        CageError: for a malformed cage, or when a point lies on the cage surface (closer than 1e-6 of the
            bounding-box diagonal), where the coordinates are singular; :class:`CageMap` handles such
            points with an explicit policy.
        SplatDataError: for malformed or non-finite points.
    """
    _check_kind(kind)
    device = _resolve_device(device, points, vertices)
    host = _points_to_host(points)
    v, f = cage_arrays(vertices, faces, require="closed")
    winding, distance, _ = _classify(host, v, f, device)
    tolerance = ON_CAGE_TOLERANCE * bbox_diagonal(v)
    on_cage = distance <= tolerance
    if on_cage.any():
        raise CageError(
            f"{int(on_cage.sum())} point(s) lie on the cage surface (within {tolerance:.3g}), first "
            f"at index {int(np.argmax(on_cage))}: cage coordinates are singular there; move them off "
            "the cage or use CageMap(..., outside='rigid' or 'drop')"
        )
    return _compute_coordinates(host, v, f, kind, gradients, device, winding)


# ---------------------------------------------------------------------------------------------- the map
@dataclasses.dataclass(frozen=True)
class CageBindingReport:
    """How the points of a :class:`CageMap` were bound to the cage.

    Attributes:
        policy: The outside policy applied (``"error"``, ``"rigid"``, ``"drop"`` or ``"static"``; the default
            ``"auto"`` binds as ``"rigid"``).
        margin: Inside margin in world units (points closer to the cage surface count as outside).
        num_points: Points given.
        num_inside: Points bound by cage coordinates (winding number > ½ and farther than ``margin``).
        num_outside: Points with winding number ≤ ½.
        num_near: Points inside but within ``margin`` of the cage surface.
        num_rigid: Points that follow their nearest cage face rigidly (policy ``"rigid"``).
        num_dropped: Points removed (policy ``"drop"``).
        kept_index: Indices (into the given points) of the map's output rows, shape (P_out,), int64.
        static_index: Output rows that stay exactly where they are (policy ``"static"``: outside or within
            ``margin``), shape (S,), int64; empty for the other policies.
        num_band: Bound points in the ``"static"`` policy's transition band (blended towards staying still).
        outside_fraction: Weighted fraction of the points outside the cage (winding number ≤ ½), with the
            map's ``weights`` (splat opacities from :func:`~warpcage.deformation.deform`), else by count.
    """

    policy: str
    margin: float
    num_points: int
    num_inside: int
    num_outside: int
    num_near: int
    num_rigid: int
    num_dropped: int
    kept_index: np.ndarray
    outside_fraction: float = 0.0
    static_index: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    num_band: int = 0

    @property
    def num_static(self) -> int:
        """Points that stay exactly where they are (policy ``"static"``)."""
        return int(len(self.static_index))

    def summary(self) -> str:
        """One line for logs and the CLI."""
        return (
            f"{self.num_points} point(s): {self.num_inside} inside, {self.num_outside} outside, "
            f"{self.num_near} within {self.margin:.3g} of the cage; policy {self.policy!r}: "
            + (
                f"{self.num_static} static, {self.num_band} in the transition band"
                if self.policy == "static"
                else f"{self.num_rigid} rigid, {self.num_dropped} dropped"
            )
        )


def _point_weights(weights, count: int) -> np.ndarray | None:
    """Validated point weights as float64 (P,), or None."""
    if weights is None:
        return None
    array = np.asarray(weights.numpy() if isinstance(weights, wp.array) else weights)
    if array.dtype.kind not in "fiub" or array.shape != (count,):
        raise SplatDataError(f"weights must be a numeric array of shape ({count},), got {array.dtype} {array.shape}")
    array = array.astype(np.float64)
    if not (np.all(np.isfinite(array)) and np.all(array >= 0.0)):
        raise SplatDataError("weights must be finite and non-negative")
    return array


def _weighted_fraction(mask: np.ndarray, weights: np.ndarray | None) -> float:
    """Fraction of the points in ``mask``, weighted (by count when there are no weights or they sum to 0)."""
    if not len(mask):
        return 0.0
    total = 0.0 if weights is None else float(weights.sum())
    if weights is not None and total > 0.0:
        return float(weights[mask].sum()) / total
    return float(mask.mean())


class CageMap:
    """The cage map x ↦ f(x) with Jacobian J(x) for fixed rest points, as a function of the deformed cage.

    Construction binds the points to the rest cage (classification, outside policy, and in dense mode the
    coordinate tables); :meth:`apply` then evaluates the deformed means and Jacobians for any deformed
    vertices, on the device, differentiably under ``wp.Tape``.

    Coordinates (``coordinates=``): ``"dense"`` precomputes φ, ψ and gradients (P·(V+F)·16 bytes; MVC P·V·16)
    and applies them as sums; ``"recompute"`` evaluates f and J straight from the rest cage on every call (no
    memory, more arithmetic); ``"auto"`` picks dense when its tables fit ``memory_budget_bytes``. Both give the same
    results to float32 rounding.

    Outside policy, for points with winding number ≤ ½ or closer than ``margin`` to the cage surface: ``"error"`` raises
    :class:`CageError`; ``"rigid"`` makes them follow their nearest cage face by its rotation + translation from rest to
    deformed (J = that rotation); ``"drop"`` leaves them out of the output (``report.kept_index`` says which points
    remain); ``"static"`` keeps them exactly where they are (x' = x, J = I: a ground or background does not move) and
    blends the bound points within ``band`` of a static point towards staying still, x' = x + w (f(x) − x) with w a
    smoothstep of that distance (0 at a static point, 1 from ``band`` away), so there is no seam where the deformed part
    meets the still one. The default ``"auto"`` is ``"rigid"`` for a few strays (floaters an automatic cage left out)
    but raises :class:`CageError` when the ``weights``-weighted fraction of points outside exceeds
    :data:`MAX_OUTSIDE_FRACTION` (a cage of another scene, or of the wrong units or place); pass ``"rigid"`` or
    ``"drop"`` explicitly to deform such a scene anyway. Cage errors name the cage's file (``cage.source_path``) when it
    has one.

    Args:
        points: Rest points (splat centres), world space, shape (P, 3) numpy or (P,) Warp vec3. Constant.
        cage: Rest cage: any object with ``vertices`` (V, 3) and ``faces`` (F, 3), faces counter-clockwise
            seen from outside. Constant.
        kind: ``"green"`` or ``"mvc"``.
        outside: Policy for points outside or too close to the cage: ``"auto"`` (default: rigid, unless most of
            the weight is outside), ``"error"``, ``"rigid"`` or ``"drop"``.
        margin: Inside margin as a fraction of the cage's bounding-box diagonal.
        coordinates: ``"auto"``, ``"dense"`` or ``"recompute"``.
        band: Width of the ``"static"`` policy's transition band around the static points, as a fraction of the
            cage's bounding-box diagonal (> 0; ignored by the other policies).
        memory_budget_bytes: Budget for the dense tables in ``"auto"`` mode; None means
            :func:`default_memory_budget_bytes` (half the memory the device or host has available now).
            When ``"auto"`` picks ``"recompute"`` it emits one :class:`~warpcage.errors.WarpcageNotice`.
        device: Warp device; ``None`` means the device of ``points`` (Warp's default for host arrays).
        weights: Non-negative weight of each point for the outside fraction of the default policy, shape
            (P,): the splats' activated opacities (so transparent haze outside counts little; the error message
            calls the fraction opacity-weighted); None weighs every point 1. Constant, not differentiated.

    Attributes:
        kind: Coordinate kind.
        coordinates: Resolved mode, ``"dense"`` or ``"recompute"``.
        device: The Warp device everything lives on.
        report: :class:`CageBindingReport` (counts, kept indices).
        num_points: Output rows P_out (all points, or the kept ones with ``outside="drop"``).
        num_vertices, num_faces: V and F of the cage.
        tables: :class:`CageCoordinates` of the bound (inside) points in dense mode, else None.

    Points just inside the margin use coordinates and points within it the policy, so with ``"rigid"`` the
    map is discontinuous across that thin shell (keep the margin small; the cage builder keeps splats well
    inside).
    """

    def __init__(
        self,
        points: PointsLike,
        cage: CageLike,
        *,
        kind: CoordinateKind = "green",
        outside: OutsidePolicy = "auto",
        margin: float = DEFAULT_MARGIN,
        coordinates: CoordinatesMode = "auto",
        memory_budget_bytes: int | None = None,
        device: Devicelike = None,
        weights: np.ndarray | None = None,
        band: float = DEFAULT_BAND,
    ):
        _check_kind(kind)
        if outside not in ("auto", "error", "rigid", "drop", "static"):
            raise CageError(f"outside must be 'auto', 'error', 'rigid', 'drop' or 'static', got {outside!r}")
        if not (math.isfinite(band) and band > 0.0):
            raise CageError(f"band must be a finite positive fraction, got {band!r}")
        if coordinates not in ("auto", "dense", "recompute"):
            raise CageError(f"coordinates must be 'auto', 'dense' or 'recompute', got {coordinates!r}")
        if not (math.isfinite(margin) and margin >= 0.0):
            raise CageError(f"margin must be a finite non-negative fraction, got {margin!r}")
        self.kind = kind
        self.device = _resolve_device(device, points)
        host = _points_to_host(points)
        vertices, faces = cage_arrays(cage, require="closed")
        self.num_vertices, self.num_faces = len(vertices), len(faces)

        weights = _point_weights(weights, len(host))
        source = getattr(cage, "source_path", None)  # the cage's file, named by the errors below

        winding, distance, nearest = _classify(host, vertices, faces, self.device)
        margin_abs = max(margin, ON_CAGE_TOLERANCE) * bbox_diagonal(vertices)
        is_out = ~(winding > 0.5)
        is_near = ~is_out & (distance <= margin_abs)
        inside = ~is_out & ~is_near
        num_bad = int((~inside).sum())
        outside_fraction = _weighted_fraction(is_out, weights)
        if outside == "error" and num_bad:
            first = int(np.argmax(~inside))
            raise CageError(
                f"{int(is_out.sum())} point(s) outside the cage and {int(is_near.sum())} within "
                f"{margin_abs:.3g} of it (first at index {first}, winding number {winding[first]:.3g},"
                f" distance {distance[first]:.3g}); use outside='rigid', 'drop' or 'static', or a larger cage",
                path=source,
            )
        if outside == "auto" and outside_fraction > MAX_OUTSIDE_FRACTION:
            what = "points" if weights is None else "splats (opacity-weighted)"
            raise CageError(
                f"{100.0 * outside_fraction:.0f}% of the {what} lie outside the cage "
                f"({int(is_out.sum())} of {len(host)}); pass outside='rigid', 'drop' or 'static' to deform "
                "them anyway",
                path=source,
            )
        outside = "rigid" if outside == "auto" else outside
        bound = np.nonzero(inside)[0]
        others = np.nonzero(~inside)[0]
        static = others[:0]
        if outside == "drop":
            kept = bound
            bound_target = np.arange(len(bound))
            others = others[:0]
        else:
            kept = np.arange(len(host))
            bound_target = bound
        if outside == "static":
            static, others = others, others[:0]
        # the transition band of "static": w = smoothstep(d / band), d the distance to the nearest static point
        band_weights = np.ones(len(bound), dtype=np.float32)
        band_gradients = np.zeros((len(bound), 3), dtype=np.float32)
        num_band = 0
        if outside == "static" and len(static) and len(bound):
            band_abs = band * bbox_diagonal(vertices)
            bound_points = host[bound].astype(np.float64)
            static_points = host[static].astype(np.float64)
            depth, nearest_static = scipy.spatial.cKDTree(static_points).query(bound_points)
            t = np.clip(depth / band_abs, 0.0, 1.0)
            num_band = int((t < 1.0).sum())
            band_weights = (t * t * (3.0 - 2.0 * t)).astype(np.float32)
            away = (bound_points - static_points[nearest_static]) / np.maximum(depth, 1e-30)[:, None]  # ∇d
            band_gradients = ((6.0 * t * (1.0 - t) / band_abs)[:, None] * away).astype(np.float32)
        self.report = CageBindingReport(
            policy=outside,
            margin=margin_abs,
            num_points=len(host),
            num_inside=len(bound),
            num_outside=int(is_out.sum()),
            num_near=int(is_near.sum()),
            num_rigid=len(others),
            num_dropped=len(host) - len(kept),
            kept_index=kept.astype(np.int64),
            outside_fraction=outside_fraction,
            static_index=static.astype(np.int64),
            num_band=num_band,
        )
        self.num_points = len(kept)

        dev = self.device
        self._rest_vertices = wp.array(vertices.astype(np.float32), dtype=wp.vec3, device=dev)
        self._faces = wp.array(faces, dtype=wp.vec3i, device=dev)
        self._bound_points = wp.array(host[bound], dtype=wp.vec3, device=dev)
        self._bound_target = wp.array(bound_target.astype(np.int32), dtype=wp.int32, device=dev)
        self._rigid_points = wp.array(host[others], dtype=wp.vec3, device=dev)
        self._rigid_target = wp.array(others.astype(np.int32), dtype=wp.int32, device=dev)
        self._rigid_face = wp.array(nearest[others].astype(np.int32), dtype=wp.int32, device=dev)
        self._static_points = wp.array(host[static], dtype=wp.vec3, device=dev)
        self._static_target = wp.array(static.astype(np.int32), dtype=wp.int32, device=dev)
        self._band: tuple[wp.array, wp.array] | None = None
        if num_band:
            self._band = (
                wp.array(band_weights, dtype=wp.float32, device=dev),
                wp.array(band_gradients, dtype=wp.vec3, device=dev),
            )

        dense_bytes = dense_coordinate_bytes(len(bound), len(vertices), len(faces), kind)
        mode = coordinates
        if mode == "auto":
            if memory_budget_bytes is None:
                memory_budget_bytes = default_memory_budget_bytes(dev)
            mode = "dense" if dense_bytes <= memory_budget_bytes else "recompute"
            if mode == "recompute":
                warnings.warn(
                    WarpcageNotice(
                        f"cage coordinates are recomputed every step (slower): their dense tables would take "
                        f"{dense_bytes / 2**30:.2f} GiB, over the {memory_budget_bytes / 2**30:.2f} GiB budget "
                        f"(--memory-budget / memory_budget_bytes; --coordinates dense forces them)"
                    ),
                    stacklevel=3,
                )
        self.coordinates: str = mode
        if kind == "green" and mode == "recompute":  # the recompute kernels' rest data (kernels.green)
            self._green_faces = _green_faces(self._rest_vertices, self._faces)
            edge_faces = edge_face_slots(faces)  # a closed cage: E = 3F/2 edges, two faces each
            self._edge_faces = wp.array(edge_faces, dtype=wp.vec4i, device=dev)
            self._green_corners, self._green_edges = _green_rest_records(vertices, faces, edge_faces, dev)
        self.tables = (
            _compute_coordinates(host[bound], vertices, faces, kind, True, dev, winding[bound])
            if mode == "dense"
            else None
        )
        self._half_tables: HalfTables | None = None

    def __repr__(self) -> str:
        return (
            f"CageMap(kind={self.kind!r}, coordinates={self.coordinates!r}, points={self.num_points}, "
            f"V={self.num_vertices}, F={self.num_faces}, device={self.device.alias!r})"
        )

    @property
    def half_table_bytes(self) -> int:
        """Bytes the float16 copies of the dense tables take (8 bytes a record, V + F rounded up to even records a
        point: about half of ``tables.nbytes``; 0 in recompute mode)."""
        if self.tables is None:
            return 0
        rows, columns = self.tables.phi.shape[0], self.tables.phi.shape[1] + self.tables.psi.shape[1]
        return rows * _packed_width(columns) * 8

    def half_tables(self) -> HalfTables:
        """The float16 copies of the dense tables (:class:`HalfTables`), made on the first call and kept.

        Raises:
            CageError: in recompute mode (there are no tables to copy).
        """
        if self.tables is None:
            raise CageError("float16 tables need coordinates='dense' (this map recomputes its coordinates)")
        if self._half_tables is None:
            self._half_tables = _half_tables(self.tables)
        return self._half_tables

    # ------------------------------------------------------------------------------------------ apply
    def _vertex_array(self, deformed_vertices) -> wp.array:
        if isinstance(deformed_vertices, wp.array):
            if deformed_vertices.dtype != wp.vec3 or deformed_vertices.shape != (self.num_vertices,):
                raise CageError(
                    f"deformed vertices must be a vec3 array of shape ({self.num_vertices},), got "
                    f"{deformed_vertices.dtype.__name__} {deformed_vertices.shape}"
                )
            if deformed_vertices.device != self.device:
                raise CageError(f"deformed vertices are on {deformed_vertices.device}, the map on {self.device}")
            return deformed_vertices
        array = np.asarray(deformed_vertices, dtype=np.float64)
        if array.shape != (self.num_vertices, 3):
            raise CageError(f"deformed vertices must have shape ({self.num_vertices}, 3), got {array.shape}")
        if not np.isfinite(array).all():
            raise CageError("deformed vertices have non-finite values")
        return wp.array(array.astype(np.float32), dtype=wp.vec3, device=self.device)

    def apply(
        self,
        deformed_vertices: PointsLike,
        *,
        out: tuple[wp.array, wp.array] | None = None,
        tables: TablePrecision = "float32",
    ) -> tuple[wp.array, wp.array]:
        """Deformed points f(x) and Jacobians J(x) for a deformed cage.

        Works inside a ``wp.Tape``: when ``deformed_vertices.requires_grad``, the outputs require grad and
        ``tape.backward`` accumulates ∂L/∂v' into ``deformed_vertices.grad`` through both outputs (for
        Green including the deformed face normals and stretch factors). The coordinate sums have
        hand-written adjoints (``Tape.record_func``); the rest is differentiated by the Tape.

        Args:
            deformed_vertices: Deformed cage vertices, world space, shape (V,) Warp vec3 on this map's device
                (same vertex order as the rest cage), or a (V, 3) numpy array (then not differentiable).
            out: Preallocated (means (P_out,) vec3, jacobians (P_out,) mat33) on this map's device to write
                into (an optimisation loop reuses them every step; they need ``requires_grad`` when the
                vertices have it); None allocates new ones.
            tables: Dense mode: read the float32 tables (default) or their float16 copies
                (:meth:`half_tables`, made on first use): half the memory traffic, relative error about 1e-4 of
                the cage's size in f and of J — for an optimisation loop, not for the final result. Recompute
                mode takes only ``"float32"``.

        Returns:
            means: Deformed points, shape (P_out,), vec3 (rows follow ``report.kept_index``).
            jacobians: ∂f/∂x at each rest point, shape (P_out,), mat33 (rows: output axes).
        """
        if tables not in ("float32", "float16"):
            raise CageError(f"tables must be 'float32' or 'float16', got {tables!r}")
        half = self.half_tables() if tables == "float16" else None
        dv = self._vertex_array(deformed_vertices)
        requires_grad = dv.requires_grad
        dev = self.device
        if out is None:
            means = wp.zeros(self.num_points, dtype=wp.vec3, device=dev, requires_grad=requires_grad)
            jacobians = wp.zeros(self.num_points, dtype=wp.mat33, device=dev, requires_grad=requires_grad)
        else:
            means, jacobians = out
            for array, dtype in ((means, wp.vec3), (jacobians, wp.mat33)):
                if array.dtype != dtype or array.shape != (self.num_points,) or array.device != dev:
                    raise CageError(
                        f"out arrays must be ({self.num_points},) {dtype.__name__} on {dev}, got "
                        f"{array.dtype.__name__} {array.shape} on {array.device}"
                    )
                if requires_grad and not array.requires_grad:
                    raise CageError("out arrays need requires_grad=True when the deformed vertices have it")
                array.zero_()
        face_vectors = wp.zeros(
            self.num_faces if self.kind == "green" else 0, dtype=wp.vec3, device=dev, requires_grad=requires_grad
        )
        if self.kind == "green":
            wp.launch(
                green_kernels.compute_face_stretch_normals_kernel,
                dim=self.num_faces,
                inputs=[self._rest_vertices, self._faces, dv],
                outputs=[face_vectors],
                device=dev,
                record_tape=requires_grad,
            )
        # the coordinate part runs on the vertices relative to their centroid (kernels.deform's module doc)
        origin = wp.empty(1, dtype=wp.vec3, device=dev)
        lanes = WARP_SIZE if dev.is_cuda else 1  # one warp sums the vertices in a fixed order
        wp.launch(
            deform_kernels.cage_centroid_kernel,
            dim=(1, lanes),
            inputs=[dv, lanes],
            outputs=[origin],
            device=dev,
            record_tape=False,
        )
        # with a transition band the coordinate part writes into its own rows, blended into the outputs below
        mapped = (means, jacobians)
        if self._band is not None:
            mapped = (wp.zeros_like(means), wp.zeros_like(jacobians))
        backward, maps = self._launch_forward(dv, face_vectors, origin, *mapped, half)
        tape = active_tape()
        if tape is not None and requires_grad and len(self._bound_points):
            arrays = [dv, *mapped, *maps] + ([face_vectors] if self.kind == "green" else [])
            tape.record_func(backward=backward, arrays=arrays)
        if self._band is not None:
            wp.launch(
                deform_kernels.blend_into_band_kernel,
                dim=len(self._bound_points),
                inputs=[self._bound_points, self._bound_target, *self._band, *mapped],
                outputs=[means, jacobians],
                device=dev,
                record_tape=requires_grad,
            )
        if len(self._static_points):
            wp.launch(
                deform_kernels.hold_static_points_kernel,
                dim=len(self._static_points),
                inputs=[self._static_points, self._static_target],
                outputs=[means, jacobians],
                device=dev,
                record_tape=False,
            )
        if len(self._rigid_points):
            wp.launch(
                deform_kernels.apply_rigid_face_map_kernel,
                dim=len(self._rigid_points),
                inputs=[self._rigid_points, self._rigid_target, self._rigid_face, self._rest_vertices, self._faces, dv],
                outputs=[means, jacobians],
                device=dev,
                record_tape=requires_grad,
            )
        return means, jacobians

    def _green_maps(self, dv: wp.array, face_vectors: wp.array, origin: wp.array) -> list[wp.array]:
        """The face and edge map records of the deformed cage ``dv`` relative to ``origin[0]`` for the recompute
        kernels (:mod:`warpcage.kernels.green`): face maps (3F,) and edge maps (5E,) vec4, from one launch that is
        recorded on the active tape when ``dv`` requires grad."""
        dev, requires_grad = self.device, dv.requires_grad
        num_edges = self._edge_faces.shape[0]
        maps = [
            wp.empty(3 * self.num_faces, dtype=wp.vec4, device=dev, requires_grad=requires_grad),
            wp.empty(5 * num_edges, dtype=wp.vec4, device=dev, requires_grad=requires_grad),
        ]
        wp.launch(
            green_kernels.compute_green_maps_kernel,
            dim=self.num_faces + num_edges,
            inputs=[self._faces, self._edge_faces, self._green_faces, dv, face_vectors, origin],
            outputs=maps,
            device=dev,
            record_tape=requires_grad,
        )
        return maps

    def _launch_forward(
        self, dv, face_vectors, origin, means, jacobians, half: HalfTables | None
    ) -> tuple[Callable[[], None], list[wp.array]]:
        """Launch the coordinate part of the map for the deformed vertices ``dv`` relative to ``origin[0]``, from the
        ``half`` tables when given; return its adjoint as a closure (for ``Tape.record_func``), and the arrays
        (beside the vertices, face vectors and outputs) whose gradients it writes. Its sums are not recorded on the
        tape; the Green recompute path's face and edge maps are (``_green_maps``), so the closure's gradients flow
        back to the vertices through them."""
        dev, count = self.device, len(self._bound_points)
        chunks = -(-count // BACKWARD_CHUNK)
        if self.coordinates == "dense" and half is not None:
            lanes = WARP_SIZE if dev.is_cuda else 1  # one CUDA warp per two points: coalesced reads of their rows
            scaled = wp.empty(
                half.terms.shape[1] + 2 * deform_kernels.PACKED_FORWARD_UNROLL * lanes, dtype=wp.vec4, device=dev
            )
            wp.launch(
                deform_kernels.scale_cage_vectors_kernel,
                dim=scaled.shape[0],
                inputs=[dv, face_vectors, half.scales, origin],
                outputs=[scaled],
                device=dev,
                record_tape=False,
            )
            launch_rows(
                deform_kernels.apply_packed_map_kernel,
                -(-count // 2),
                inputs=[Rows(half.terms, 2), Rows(self._bound_target, 2), scaled, origin, lanes],
                outputs=[means, jacobians],  # rows target_index[r]
                device=dev,
                lanes=lanes,
            )
            packed = [half.terms, half.num_vertices, half.num_columns, half.scales]
            groups = -(-half.num_columns // deform_kernels.PACKED_BACKWARD_COLUMNS)

            def packed_backward():
                adj_faces = face_vectors.grad if self.kind == "green" else face_vectors
                adjoint_rows = wp.empty(3 * count, dtype=wp.vec4, device=dev)
                wp.launch(
                    deform_kernels.gather_row_adjoints_kernel,
                    dim=count,
                    inputs=[self._bound_target, means.grad, jacobians.grad],
                    outputs=[adjoint_rows],
                    device=dev,
                    record_tape=False,
                )
                wp.launch(
                    deform_kernels.apply_packed_map_backward_kernel,
                    dim=(chunks, groups),
                    inputs=packed + [adjoint_rows, BACKWARD_CHUNK, groups],
                    outputs=[dv.grad, adj_faces],
                    device=dev,
                    record_tape=False,
                )

            return packed_backward, []
        if self.coordinates == "dense":
            c = cast(CageCoordinates, self.tables)  # computed in dense mode
            tables = [c.phi, c.psi, c.grad_phi, c.grad_psi, self._bound_target]
            lanes = WARP_SIZE if dev.is_cuda else 1  # one CUDA warp per point: coalesced reads of its table row
            launch_rows(
                deform_kernels.apply_dense_map_kernel,
                count,
                inputs=[Rows(a) for a in tables] + [dv, face_vectors, origin, lanes],
                outputs=[means, jacobians],  # rows target_index[r]
                device=dev,
                lanes=lanes,
            )
            columns = self.num_vertices + c.psi.shape[1]

            def backward():
                adj_faces = face_vectors.grad if self.kind == "green" else face_vectors
                if dev.is_cuda:  # columns per thread: coalesced reads, one atomic per chunk
                    wp.launch(
                        deform_kernels.apply_dense_map_backward_kernel,
                        dim=(chunks, columns),
                        inputs=tables + [means.grad, jacobians.grad, BACKWARD_CHUNK],
                        outputs=[dv.grad, adj_faces],
                        device=dev,
                        record_tape=False,
                    )
                else:  # rows per thread: contiguous reads on the CPU, in row chunks over the host threads
                    launch_row_sums(
                        deform_kernels.apply_dense_map_backward_rows_kernel,
                        count,
                        inputs=[Rows(a) for a in tables] + [means.grad, jacobians.grad],
                        sums=[dv.grad, adj_faces],
                        device=dev,
                        chunks=sum_chunks(count, MIN_ROWS_PER_THREAD, 12 * columns),
                    )

            return backward, []
        if self.kind == "green":
            maps = self._green_maps(dv, face_vectors, origin)
            points, target = self._bound_points, self._bound_target
            rest = [self._green_corners, self._green_edges]
            launch_rows(
                green_kernels.apply_green_map_kernel,
                count,
                inputs=[Rows(points), Rows(target), rest[0], maps[0], rest[1], maps[1], origin],
                outputs=[means, jacobians],  # rows target_index[r]
                device=dev,
            )
            columns = self.num_faces + self._edge_faces.shape[0]

            def backward():
                launch_row_sums(
                    green_kernels.apply_green_map_backward_kernel,
                    chunks,
                    inputs=[Rows(points, BACKWARD_CHUNK), Rows(target, BACKWARD_CHUNK), *rest]
                    + [means.grad, jacobians.grad, BACKWARD_CHUNK],
                    sums=[m.grad for m in maps],
                    device=dev,
                    chunks=sum_chunks(chunks, 2, 16 * (maps[0].shape[0] + maps[1].shape[0])),
                    columns=columns,
                )

            return backward, maps
        cage = [self._bound_points, self._bound_target, self._rest_vertices, self._faces]
        weight_sums = wp.empty(count, dtype=float, device=dev)
        weight_sum_grads = wp.empty(count, dtype=wp.vec3, device=dev)
        launch_rows(
            mvc_kernels.apply_mvc_map_kernel,
            count,
            inputs=[Rows(cage[0]), Rows(cage[1]), *cage[2:], dv, origin],
            outputs=[means, jacobians, Rows(weight_sums), Rows(weight_sum_grads)],  # f, J at rows target_index[r]
            device=dev,
        )

        def mvc_backward():
            adj_vector = wp.empty(count, dtype=wp.vec3, device=dev)
            adj_matrix = wp.empty(count, dtype=wp.mat33, device=dev)
            wp.launch(
                mvc_kernels.seed_mvc_map_adjoint_kernel,
                dim=count,
                inputs=[self._bound_target, weight_sums, weight_sum_grads, means.grad, jacobians.grad],
                outputs=[adj_vector, adj_matrix],
                device=dev,
                record_tape=False,
            )
            launch_row_sums(
                mvc_kernels.apply_mvc_map_backward_kernel,
                chunks,
                inputs=[
                    Rows(self._bound_points, BACKWARD_CHUNK),
                    self._rest_vertices,
                    self._faces,
                    Rows(adj_vector, BACKWARD_CHUNK),
                    Rows(adj_matrix, BACKWARD_CHUNK),
                    BACKWARD_CHUNK,
                ],
                sums=[dv.grad],
                device=dev,
                chunks=sum_chunks(chunks, 2, 12 * self.num_vertices),
                columns=self.num_faces,
            )

        return mvc_backward, []
