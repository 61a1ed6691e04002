"""Automatic cage building: splat density field → marching cubes → libigl offset surface → decimation →
validation, with retries (larger margin, shifted grid) and a fTetWild envelope as the robust fallback.

The result is a :class:`warpcage.cage.Cage` whose ``build_report`` validates it against the splats it was built
for.

The builder (:func:`build_cage`) follows the paper's recipe (§ implementation: "a triangulated offset
surface using a function from Libigl that applies marching cubes on a grid of signed distance values"), with the
SuGaR mesh replaced by a surface of the splats' own density:

1. **Density field.** On a grid whose cell h is the longest side of the centres' quantile box over
   ``resolution``, every Gaussian with opacity ≥ ``opacity_threshold`` adds ``o·exp(-½ dᵀ Σ'⁻¹ d)``
   truncated at 3σ (Mahalanobis distance 3; a Warp kernel on the CPU device, in float64), where
   Σ' = Σ + (h/2)² I is the covariance low-passed by half a cell so that splats thinner than a cell still
   register (the peak ``o`` is kept, so the field can only grow). Splats with σ above 8 cells (haze,
   background) are left out.
2. **Core surface.** ``igl.marching_cubes`` at ``density_threshold`` (the field is negated so faces come
   out outward). Floaters are removed: connected components with non-positive volume (cavities, which
   are filled, as are shells nested in others) or a volume below ``min_component_fraction`` of the largest
   are dropped, and splats whose centres lie outside the grid box (the 0.1 %..99.9 % quantile box of the
   centres, widened by a quarter of its size) are ignored.
3. **Offset.** ``igl.offset_surface`` at ``margin`` (default ``DEFAULT_MARGIN_FRACTION`` of the core's
   bounding-box diagonal): marching cubes on the winding-number signed distance, watertight and outward.
4. **Decimation** to ``target_faces`` with ``igl.decimate`` (shortest edge first, midpoint placement) with
   intersection blocking. On the fox scene it gives a smallest angle of ~18° and aspect ratio ~5 at 1000
   faces, where ``igl.qslim`` (Garland & Heckbert 1997) keeps 3 % more volume but leaves 2–3° slivers that
   condition Green coordinates and Jacobian fields badly; the volume lost is checked by the enclosure test.
5. **Validation and repair** (:meth:`warpcage.cage.Cage.validate`): closed, edge- and vertex-manifold,
   consistently outward, no self-intersections (``igl.predicates.find_self_intersections``, exact predicates), no
   degenerate faces, every *required* splat centre inside (generalised winding number > ½, Jacobson et al.
   2013) and at least ``min_clearance`` from the surface. Enclosure failures retry with the margin ×1.5;
   surface failures retry with a shifted grid and, when ``robust`` allows, wrap the cage in a fTetWild
   envelope (``pytetwild``; Hu et al. 2020): tetrahedralise, take the boundary, orient it outward.

Required splats (unless the caller passes its own mask): opacity ≥ ``opacity_threshold`` and centre no
farther than ``margin / 2`` outside the core surface. Every other splat is an outlier; the builder's final
report (``cage.build_report``) still says, for *every* splat, whether its centre is inside
(``report.inside``), so a caller can keep exactly the splats the cage can deform:
``splats.subset(cage.build_report.inside)``. A cage that leaves more than half of the scene's opacity outside
is not valid (``report.ok`` is False). The grid resolution is bounded by ``LIMITS.max_grid_resolution``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from typing import Iterator, Literal

import igl
import igl.predicates
import numpy as np
import warp as wp

from warpcage.kernels import density as density_kernels

from .cage import Cage
from .errors import CageError, LimitError, SplatDataError
from .geometry import bbox_diagonal, signed_volumes
from .limits import LIMITS, check_limit
from .splats import GaussianSplats

__all__ = [
    "DEFAULT_DENSITY_THRESHOLD",
    "DEFAULT_MARGIN_FRACTION",
    "DEFAULT_MIN_COMPONENT_FRACTION",
    "DEFAULT_OPACITY_THRESHOLD",
    "DEFAULT_RESOLUTION",
    "DEFAULT_TARGET_FACES",
    "build_cage",
    "envelope_cage",
]

#: Default face count of a built cage (the paper's cages have 376–1343 vertices, i.e. ~750–2700 faces).
DEFAULT_TARGET_FACES = 1000
#: Default offset margin as a fraction of the core surface's bounding-box diagonal.
DEFAULT_MARGIN_FRACTION = 0.03
#: Default grid cells along the longest side, for both the density field and the offset surface.
DEFAULT_RESOLUTION = 64
#: Default iso level of the density field Σ o·exp(-½ dᵀΣ'⁻¹d) (activated opacity units).
DEFAULT_DENSITY_THRESHOLD = 0.3
#: Default smallest activated opacity of a splat that contributes to the field (and may be required).
DEFAULT_OPACITY_THRESHOLD = 0.05
#: Default smallest component volume kept, as a fraction of the largest component's volume.
DEFAULT_MIN_COMPONENT_FRACTION = 0.02

_LOWPASS_CELLS = 0.5  # Σ' = Σ + (0.5 h)² I
_MAX_REACH_CELLS = 24  # a Gaussian's box reaches at most this many cells from its centre (larger ones are cut)
_OVERSIZED_CELLS = 8.0  # splats with σ above this many cells (1/8 of the scene at 64) are ignored
_QUANTILE = 1e-3  # grid box: quantile box of the centres …
_BOX_WIDEN = 0.25  # … widened by this fraction of its size on each side


@contextlib.contextmanager
def _working_directory(path: str) -> Iterator[None]:
    """Run the block in ``path``, then go back (``contextlib.chdir`` is Python 3.11+)."""
    previous = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(previous)


def _splat_covariances(splats: GaussianSplats) -> np.ndarray:
    try:
        covariances = splats.covariances()
    except ValueError as exc:  # zero or non-finite quaternions
        raise SplatDataError(f"cannot build covariances: {exc}") from exc
    if not np.all(np.isfinite(covariances)):
        raise SplatDataError("splat scales give non-finite covariances")
    return covariances


def _density_field(
    means: np.ndarray,
    covariances: np.ndarray,
    opacities: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    h: float,
    lowpass: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Σ_i o_i exp(-½ dᵀ Σ_i'⁻¹ d) truncated at 3σ on the nodes of a grid of cell ``h`` covering [lo, hi].

    Σ_i' = Σ_i + (lowpass_i)² I, with ``lowpass`` (N,) in world units defaulting to half a cell; a Gaussian
    reaching more than ``_MAX_REACH_CELLS`` cells from its centre is cut there. Evaluated by
    :func:`warpcage.kernels.density.splat_density_kernel` on Warp's CPU device in float64 (deterministic).
    Returns (field of shape (nx, ny, nz) indexed [i, j, k], origin (3,) of node [0, 0, 0]).
    """
    if lowpass is None:
        lowpass = np.full(len(means), _LOWPASS_CELLS * h)
    low_passed = covariances + (lowpass**2)[:, None, None] * np.eye(3)
    precision = np.linalg.inv(low_passed)
    precision = 0.5 * (precision + np.transpose(precision, (0, 2, 1)))  # exactly symmetric quadratic form
    # the 3σ ellipsoid spans ±3√Σ'_aa along axis a; the nearest node is at most half a cell from the centre
    reach = np.ceil(3.0 * np.sqrt(np.diagonal(low_passed, axis1=1, axis2=2)) / h + 0.5)
    reach = np.minimum(reach, _MAX_REACH_CELLS).astype(np.int32)
    pad = 2  # empty cells around [lo, hi]: closed surface
    origin = lo - pad * h
    shape = np.ceil((hi - lo) / h).astype(np.int64) + 2 * pad + 1
    _check_grid(shape)
    centre_node = np.rint((means - origin) / h).astype(np.int32)
    centre_offset = origin + centre_node * h - means  # node minus centre, shape (N, 3)
    field = wp.zeros(tuple(int(k) for k in shape), dtype=wp.float64, device="cpu")
    if len(means):
        wp.launch(
            density_kernels.splat_density_kernel,
            dim=len(means),
            inputs=[
                wp.array(centre_node, dtype=wp.vec3i, device="cpu"),
                wp.array(centre_offset, dtype=wp.vec3d, device="cpu"),
                wp.array(precision, dtype=wp.mat33d, device="cpu"),
                wp.array(np.asarray(opacities, dtype=np.float64), dtype=wp.float64, device="cpu"),
                wp.array(reach, dtype=wp.vec3i, device="cpu"),
                float(h),
            ],
            outputs=[field],
            device="cpu",
        )
    return field.numpy(), origin


def _real(value) -> float:
    """``value`` as a float, NaN when it is not a real number (so every range check fails)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _check_grid(shape: np.ndarray) -> None:
    """Refuse a density grid longer than twice ``LIMITS.max_grid_resolution`` along a side (the widened box is
    1.5 × the resolution; more means required splats far outside the quantile box) before it is allocated."""
    bound = 2 * LIMITS.max_grid_resolution
    if int(shape.max()) > bound:
        raise LimitError(
            f"the density grid would be {' x '.join(str(int(n)) for n in shape)} nodes: more than "
            f"2 x max_grid_resolution={LIMITS.max_grid_resolution} along a side (required splats far "
            "from the others stretch the grid; raise it with --limit max_grid_resolution=N)"
        )


def _grid_box(
    means: np.ndarray, required: np.ndarray | None, resolution: int, typical_sigma: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """(lo, hi, cell size h) of the density grid.

    The box is the quantile box of the centres widened by ``_BOX_WIDEN`` of its size on each side (every
    side at least as long as the longest quantile side, or 6 typical σ for a single splat) and grown to
    hold every required centre; h is that longest quantile side over ``resolution``.
    """
    lo, hi = np.quantile(means, [_QUANTILE, 1.0 - _QUANTILE], axis=0)
    extent = max(float((hi - lo).max()), 6.0 * typical_sigma)
    widen = np.maximum(_BOX_WIDEN * (hi - lo), 0.5 * (extent - (hi - lo)))
    lo, hi = lo - widen, hi + widen
    if required is not None and required.any():
        lo = np.minimum(lo, means[required].min(axis=0))
        hi = np.maximum(hi, means[required].max(axis=0))
    return lo, hi, extent / resolution


def _marching_cubes(field: np.ndarray, origin: np.ndarray, h: float, iso: float) -> tuple[np.ndarray, np.ndarray]:
    nx, ny, nz = field.shape
    ii, jj, kk = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    nodes = np.stack([g.reshape(-1, order="F") for g in (ii, jj, kk)], axis=1) * h + origin  # x fastest
    # Negated field: igl orients faces toward increasing values, so -density gives outward faces.
    vertices, faces, _ = igl.marching_cubes(-field.reshape(-1, order="F"), nodes, nx, ny, nz, -iso)
    return vertices, faces


# ====================================================================================== builder
def _components(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(count, component id per face (F,), signed volume per component) of a triangle mesh."""
    count, component = igl.facet_components(faces)
    return int(count), component, np.bincount(component, weights=signed_volumes(vertices, faces), minlength=count)


def _outer_shells(vertices: np.ndarray, faces: np.ndarray, component: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """``keep`` (per component) without cavities (non-positive volume) and shells nested inside another
    kept component, so the kept shells bound the filled solid."""
    volumes = np.bincount(component, weights=signed_volumes(vertices, faces), minlength=len(keep))
    keep = keep & (volumes > 0.0)
    if keep.sum() > 1:
        largest = int(np.argmax(np.where(keep, volumes, -np.inf)))
        for c in np.nonzero(keep)[0]:
            if c == largest:
                continue
            probe = vertices[faces[component == c][0, 0]][None]
            others = faces[(component != c) & keep[component]]
            if igl.winding_number(vertices, others, probe)[0] > 0.5:
                keep[c] = False
    return keep


def _core_surface(
    splats: GaussianSplats,
    *,
    resolution: int,
    density_threshold: float,
    opacity_threshold: float,
    min_component_fraction: float,
    required: np.ndarray | None,
    log: list[str],
) -> tuple[np.ndarray, np.ndarray]:
    """The density iso-surface (outward) with cavities and floaters dropped."""
    means = splats.means.astype(np.float64)
    opacities = splats.opacities.astype(np.float64)
    candidate = opacities >= opacity_threshold
    if required is not None:
        candidate |= required
        opacities = np.where(required, np.maximum(opacities, 2.0 * density_threshold), opacities)
    if not candidate.any():
        raise CageError(
            f"no splat has opacity >= {opacity_threshold} (highest {opacities.max():.3g}); lower opacity_threshold"
        )
    sigma = np.exp(splats.log_scales.astype(np.float64).max(axis=1))
    lo, hi, h = _grid_box(
        means[candidate],
        None if required is None else required[candidate],
        resolution,
        float(np.median(sigma[candidate])),
    )
    in_box = candidate & np.all((means >= lo) & (means <= hi), axis=1)
    oversized = in_box & (sigma > _OVERSIZED_CELLS * h)
    if required is not None:
        oversized &= ~required
    if oversized.sum() < in_box.sum():  # haze and background splats would fill the grid with boxes
        in_box &= ~oversized
    else:
        oversized[:] = False
    log.append(
        f"density field: {int(in_box.sum())} of {len(splats)} splats ({int((~candidate).sum())} below "
        f"opacity {opacity_threshold}, {int((candidate & ~in_box & ~oversized).sum())} far outside the "
        f"quantile box, {int(oversized.sum())} with sigma > {_OVERSIZED_CELLS} cells)"
    )
    covariances = _splat_covariances(splats.subset(in_box))
    lowpass = np.full(int(in_box.sum()), _LOWPASS_CELLS * h)
    if required is not None:  # required splats, however small or faint, must occupy their nearest nodes
        lowpass[required[in_box]] = h
    field, origin = _density_field(means[in_box], covariances, opacities[in_box], lo, hi, h, lowpass)
    iso = density_threshold
    if field.max() <= iso:
        iso = 0.5 * float(field.max())
        log.append(f"peak density {field.max():.3g} is below the threshold {density_threshold}; using {iso:.3g}")
    vertices, faces = _marching_cubes(field, origin, h, iso)
    if len(faces) == 0:
        raise CageError("the density field has no iso-surface (no splat is visible enough)")
    num_components, component, volumes = _components(vertices, faces)
    floater = (volumes > 0.0) & (volumes < min_component_fraction * volumes.max())
    if required is not None and required.any():  # a component around a required centre is no floater
        _, nearest, _ = igl.point_mesh_squared_distance(means[required], vertices, faces)
        floater[component[nearest]] = False
    keep = _outer_shells(vertices, faces, component, ~floater)
    log.append(
        f"core surface: grid {field.shape} (cell {h:.4g}), iso {iso:.3g}, {num_components} component(s): "
        f"kept {int(keep.sum())}, dropped {int(floater.sum())} floaters, filled "
        f"{int((~keep & ~floater).sum())} cavities or nested shells"
    )
    vertices, faces, _, _ = igl.remove_unreferenced(vertices, faces[keep[component]])
    return vertices, faces


def _offset_and_decimate(
    core_v: np.ndarray, core_f: np.ndarray, margin: float, resolution: int, target_faces: int, log: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, _, side, _ = igl.offset_surface(
        core_v, core_f, margin, resolution, igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    )
    if len(faces) == 0:
        raise CageError(f"offset surface at margin {margin:.4g} is empty")
    message = f"offset surface: margin {margin:.4g}, grid {tuple(int(s) for s in side)}, {len(faces)} faces"
    count, component, _ = _components(vertices, faces)
    keep = _outer_shells(vertices, faces, component, np.ones(count, dtype=bool))
    if not keep.all():
        vertices, faces, _, _ = igl.remove_unreferenced(vertices, faces[keep[component]])
        message += f" (filled {int((~keep).sum())} cavities)"
    if len(faces) > target_faces:
        vertices, faces, _, _ = igl.decimate(
            np.asfortranarray(vertices), np.asfortranarray(faces, dtype=np.int32), target_faces, True
        )
        vertices, faces, _, _ = igl.remove_unreferenced(np.ascontiguousarray(vertices), np.ascontiguousarray(faces))
        message += f" -> decimated to {len(faces)} faces"
    log.append(message)
    return vertices, faces


def envelope_cage(cage: Cage, *, edge_length: float | None = None, epsilon: float = 1e-3) -> Cage:
    """Wrap a (possibly broken) cage in the boundary of a fTetWild tetrahedralisation (``pytetwild``).

    The result is the surface of the solid fTetWild recovers from the input's generalised winding number,
    within ``epsilon`` of it: closed, free of self-intersections, oriented outward here (fTetWild's boundary
    faces point inward). Its face count follows ``edge_length``, not the input's. fTetWild writes a scratch
    file into the working directory, so the call briefly changes the process's directory to a temporary one.

    Args:
        cage: Input mesh; self-intersecting or open meshes are fine.
        edge_length: Target tetrahedron edge length, world units; None uses the input's mean edge length.
        epsilon: Envelope size relative to the bounding-box diagonal.

    Raises:
        CageError: when fTetWild returns no tetrahedra.
    """
    import pytetwild  # imports pyvista: kept out of module import

    faces = cage.faces.astype(np.int64)
    if edge_length is None:
        edges = cage.vertices[faces[:, [1, 2, 0]]] - cage.vertices[faces]
        edge_length = float(np.linalg.norm(edges, axis=2).mean())
    # fTetWild writes "__tracked_surface.stl" into the working directory: run it in a scratch folder.
    with tempfile.TemporaryDirectory(prefix="warpcage_tetwild_") as scratch, _working_directory(scratch):
        tet_vertices, tets = pytetwild.tetrahedralize(
            cage.vertices,
            cage.faces.astype(np.int32),
            edge_length_abs=edge_length,
            epsilon=epsilon,
            coarsen=True,
            quiet=True,
        )
    if len(tets) == 0:
        raise CageError("fTetWild envelope produced no tetrahedra")
    boundary, _, _ = igl.boundary_facets(np.asarray(tets, dtype=np.int64))
    vertices, boundary, _, _ = igl.remove_unreferenced(np.asarray(tet_vertices, dtype=np.float64), boundary)
    if signed_volumes(vertices, boundary).sum() < 0.0:
        boundary = boundary[:, [0, 2, 1]]
    line = (
        f"fTetWild envelope: edge length {edge_length:.4g}, epsilon {epsilon:g}, {len(tets)} tets -> "
        f"{len(boundary)} boundary faces"
    )
    log = [*cage.build_log, line]
    return Cage(vertices, boundary, log)


def build_cage(
    splats: GaussianSplats,
    *,
    target_faces: int = DEFAULT_TARGET_FACES,
    margin: float | None = None,
    resolution: int = DEFAULT_RESOLUTION,
    density_threshold: float = DEFAULT_DENSITY_THRESHOLD,
    opacity_threshold: float = DEFAULT_OPACITY_THRESHOLD,
    min_component_fraction: float = DEFAULT_MIN_COMPONENT_FRACTION,
    required: np.ndarray | None = None,
    min_clearance: float | None = None,
    robust: bool | Literal["auto"] = "auto",
    max_retries: int = 3,
    on_failure: Literal["raise", "return"] = "raise",
) -> Cage:
    """Build a closed, outward, intersection-free cage around a splat scene (pipeline: module docstring).

    Args:
        splats: The scene (host container; activated opacities and covariances are derived from it).
        target_faces: Face count the decimation aims at (the result has at most this many unless the
            fTetWild envelope ran, which follows an edge length instead).
        margin: Offset distance of the cage from the density surface, world units; None means
            ``DEFAULT_MARGIN_FRACTION`` × the core surface's bounding-box diagonal.
        resolution: Grid cells along the longest side, for the density field and the offset surface; at most
            ``LIMITS.max_grid_resolution``.
        density_threshold: Iso level of Σ o·exp(-½ dᵀΣ'⁻¹d), activated opacity units.
        opacity_threshold: Splats with a lower activated opacity neither feed the field nor are required.
        min_component_fraction: Density components smaller than this fraction of the largest (by volume)
            are floaters and are dropped.
        required: Boolean mask, shape (N,), of splats the cage must enclose whatever their opacity or
            isolation; None selects them automatically (module docstring).
        min_clearance: Smallest distance from a required centre to the cage, world units; None means
            a fifth of the margin.
        robust: ``"auto"`` wraps the cage in a fTetWild envelope when a surface check still fails after
            a retry; True always does; False never does.
        max_retries: Rebuilds allowed after the first attempt (margin ×1.5 for enclosure failures, a
            shifted offset grid for surface failures).
        on_failure: ``"raise"`` raises :class:`CageError` with the report when no attempt is valid;
            ``"return"`` returns the last cage anyway (check ``cage.build_report.ok``).

    Returns:
        The cage; ``cage.build_report`` validates it against ``splats`` (``inside`` is the mask of enclosed
        splats) and ``cage.build_report.ok`` is False when a check failed, including a cage that leaves more
        than half of the scene's opacity outside (:data:`warpcage.cage.MIN_INSIDE_FRACTION`); no retry is made
        for that one, as neither a larger margin nor a shifted grid changes which splats are required.
        ``cage.build_log`` says what each stage did.

    Raises:
        CageError: bad arguments, no usable splats, or (with ``on_failure="raise"``) no valid cage.
        LimitError: ``resolution`` above ``LIMITS.max_grid_resolution``, or required splats so far apart that
            the density grid would exceed twice that along a side.
        SplatDataError: non-finite centres or covariances.
    """
    if not isinstance(splats, GaussianSplats):
        raise CageError(f"build_cage needs GaussianSplats, got {type(splats).__name__}")
    n = len(splats)
    if n == 0:
        raise CageError("cannot build a cage around zero splats")
    if isinstance(target_faces, bool) or not isinstance(target_faces, (int, np.integer)) or target_faces < 20:
        raise CageError(f"target_faces must be an integer >= 20, got {target_faces!r}")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 8:
        raise CageError(f"resolution must be an integer >= 8, got {resolution!r}")
    check_limit(int(resolution), "max_grid_resolution", "cage grid resolution (cells along the longest side)")
    if isinstance(max_retries, bool) or not isinstance(max_retries, (int, np.integer)) or not 0 <= max_retries <= 20:
        raise CageError(f"max_retries must be an integer in [0, 20], got {max_retries!r}")
    if margin is not None and not (np.isfinite(_real(margin)) and _real(margin) > 0.0):
        raise CageError(f"margin must be a positive finite distance, got {margin!r}")
    if min_clearance is not None and not (np.isfinite(_real(min_clearance)) and _real(min_clearance) >= 0.0):
        raise CageError(f"min_clearance must be a finite distance >= 0, got {min_clearance!r}")
    if (
        not _real(density_threshold) > 0.0
        or not 0.0 <= _real(opacity_threshold) < 1.0
        or not 0.0 <= _real(min_component_fraction) <= 1.0
    ):
        raise CageError("density_threshold must be > 0, opacity_threshold in [0, 1), min_component_fraction in [0, 1]")
    if robust not in (True, False, "auto") or on_failure not in ("raise", "return"):
        raise CageError(
            f"robust must be True, False or 'auto' and on_failure 'raise' or 'return'; got {robust!r}, {on_failure!r}"
        )
    if required is not None:
        required = np.asarray(required)
        if required.dtype != bool or required.shape != (n,):
            raise CageError(f"required must be a boolean mask of shape ({n},), got {required.dtype} {required.shape}")
    means = splats.means.astype(np.float64)
    if not np.all(np.isfinite(means)):
        raise SplatDataError("splat centres have non-finite values")

    log: list[str] = []
    started = time.perf_counter()
    core_v, core_f = _core_surface(
        splats,
        resolution=resolution,
        density_threshold=density_threshold,
        opacity_threshold=opacity_threshold,
        min_component_fraction=min_component_fraction,
        required=required,
        log=log,
    )
    if margin is None:
        margin = DEFAULT_MARGIN_FRACTION * bbox_diagonal(core_v)
        log.append(f"margin {margin:.4g} = {DEFAULT_MARGIN_FRACTION} x core bounding-box diagonal")
    if required is None:
        required = splats.opacities >= opacity_threshold
        distance, _, _, _ = igl.signed_distance(
            means[required], core_v, core_f, igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
        )
        required[np.nonzero(required)[0][distance > 0.5 * margin]] = False
        log.append(
            f"required splats: {int(required.sum())} of {n} (the rest: opacity below {opacity_threshold} "
            f"or centre more than margin/2 outside the core surface)"
        )
    clearance = 0.2 * margin if min_clearance is None else float(min_clearance)
    log.append(f"field, core surface and required splats took {time.perf_counter() - started:.2f} s")

    offset_margin, offset_resolution = margin, int(resolution)
    cage = report = None
    for attempt in range(max_retries + 1):
        started = time.perf_counter()
        vertices, faces = _offset_and_decimate(core_v, core_f, offset_margin, offset_resolution, target_faces, log)
        cage = Cage(vertices, faces)
        report = cage.validate(splats, required=required, min_clearance=clearance)
        log[-1] += f" ({time.perf_counter() - started:.2f} s with validation)"
        last = attempt == max_retries
        if robust is True or (robust == "auto" and not report.surface_ok and (attempt > 0 or last)):
            wrapped = envelope_cage(cage)
            log.append(wrapped.build_log[-1])
            wrapped_report = wrapped.validate(splats, required=required, min_clearance=clearance)
            if wrapped_report.ok or robust is True:
                cage, report = wrapped, wrapped_report
        if report.ok:
            break
        log.append(f"attempt {attempt + 1} failed: " + "; ".join(report.problems))
        if report.surface_ok and report.encloses_required:  # most of the scene is outside: no retry changes that
            break
        if not report.encloses_required:
            offset_margin *= 1.5
        if not report.surface_ok:
            offset_resolution += 5
    if cage is None or report is None:  # max_retries >= 0: the loop ran at least once
        raise CageError("no cage was built")
    log.append(f"cage: {len(cage.vertices)} vertices, {len(cage.faces)} faces, {'valid' if report.ok else 'INVALID'}")
    cage.build_log = log
    cage.build_report = report
    if not report.ok and on_failure == "raise":
        raise CageError("could not build a valid cage:\n" + report.summary())
    return cage
