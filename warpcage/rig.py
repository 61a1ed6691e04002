"""One binding of splats to a rest cage, made once and shared by every stage after it.

A :class:`CageRig` holds everything that depends only on the rest pose:

* the host rest splats (``splats``) and the rest :class:`~warpcage.cage.Cage`;
* the :class:`~warpcage.coordinates.CageMap`: which splats the cage encloses, the outside policy, and in dense
  mode the coordinate tables (the costly part: P·(V+F)·16 bytes);
* the bound rest splats on the device (``rest``: means, Σ, opacities, SH), uploaded once;
* the NJF Poisson factorisation of the rest cage (``poisson``), built on first use.

:class:`~warpcage.optimize.Deformer` (every key of an :class:`~warpcage.animation.Animation`), the animation's
in-betweens, :func:`~warpcage.deformation.deform`, the renders and the export all use one rig, so nothing of
the rest pose is computed or uploaded twice. Device results (``DeviceSplats``, ``DeviceRender``) stay on the
device; host results (``GaussianSplats``, ``RenderedImage``) are the exact float64 factorisation of
:func:`~warpcage.splats.factor_linear_maps`.

Transfers (host↔device copies) of the methods: :meth:`deform_on_device` with device vertices none (numpy
vertices: one upload); :meth:`deform` four (vertices up, means, Jacobians and rotated SH down; one more
when the needle guard clamps); :meth:`render` none, ``.numpy()`` of its result two or three.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import warp as wp

from .cage import Cage
from .camera import Camera
from .coordinates import (
    DEFAULT_BAND,
    DEFAULT_MARGIN,
    CageBindingReport,
    CageMap,
    CoordinateKind,
    CoordinatesMode,
    OutsidePolicy,
    TablePrecision,
)
from .deformation import (
    DeformationReport,
    check_max_anisotropy,
    deform_covariances,
    deformed_host_splats,
    polar_rotations,
    rotate_sh,
    tangle_summary,
)
from .errors import WarpcageError, WarpcageWarning
from .poisson import PoissonSolver, pinned_indices
from .rendering import DeviceRender, Rasterizer, rasterize
from .splats import DeviceSplats, GaussianSplats
from .types import CageLike, Devicelike, PointsLike

__all__ = ["CageRig", "deform"]


class CageRig:
    """Splats bound to a rest cage, once: the cage map, the device rest splats and the Poisson factorisation.

    Args:
        splats: Rest splats, world space (validated here).
        cage: Rest cage: a :class:`~warpcage.cage.Cage` or any object with ``vertices`` (V, 3) and ``faces``
            (F, 3), counter-clockwise seen from outside; its ``source_path`` names it in errors.
        kind: Cage coordinates, ``"green"`` (the paper's) or ``"mvc"``.
        outside: Splats outside (or within ``margin`` of) the cage: ``"auto"`` (default: they follow their
            nearest cage face rigidly, but a :class:`~warpcage.errors.CageError` when more than half of the
            opacity is outside — the wrong cage), ``"error"``, ``"rigid"``, ``"drop"`` or ``"static"`` (they
            stay bit for bit where they are, and the splats within ``band`` of them blend into them smoothly:
            deform part of a scene, keep the rest still).
        coordinates: ``"auto"`` (dense tables when they fit the memory budget), ``"dense"`` or ``"recompute"``.
        margin: Inside margin as a fraction of the cage's bounding-box diagonal.
        band: Width of the ``"static"`` policy's transition band around the static splats, a fraction of the
            cage's bounding-box diagonal.
        memory_budget_bytes: Budget of the dense tables for ``coordinates="auto"`` (None: see
            :class:`~warpcage.coordinates.CageMap`).
        device: Warp device of everything on the device; None = Warp's default device.
        poisson: A Poisson factorisation of this same rest cage on this device to share (a proxy rig shares
            its parent's); None builds one on first use.

    Attributes:
        splats: The rest splats given (host, all of them).
        bound_splats: The splats the map outputs (all, or the kept ones with ``outside="drop"``), host.
        cage: The rest cage as a :class:`~warpcage.cage.Cage` (vertices float64, faces int32).
        cage_map: The :class:`~warpcage.coordinates.CageMap` of the rest centres.
        margin: The inside margin, a fraction of the cage's bounding-box diagonal.
        band: The ``"static"`` policy's transition band, a fraction of the cage's bounding-box diagonal.
        rest: ``bound_splats`` on the device (:class:`~warpcage.splats.DeviceSplats`, activated values).
        device: The Warp device.
    """

    def __init__(
        self,
        splats: GaussianSplats,
        cage: CageLike,
        *,
        kind: CoordinateKind = "green",
        outside: OutsidePolicy = "auto",
        coordinates: CoordinatesMode = "auto",
        margin: float = DEFAULT_MARGIN,
        band: float = DEFAULT_BAND,
        memory_budget_bytes: int | None = None,
        device: Devicelike = None,
        poisson: PoissonSolver | None = None,
    ):
        splats.validate()
        self.device = wp.get_device(device)
        self.margin = float(margin)
        self.band = float(band)
        self._pinned_solvers: dict[tuple[int, ...], PoissonSolver] = {}  # by pin set, built on first use
        self.splats = splats
        self.cage = (
            cage
            if isinstance(cage, Cage)
            else Cage(np.asarray(cage.vertices), np.asarray(cage.faces), source_path=getattr(cage, "source_path", None))
        )
        # the map first: it validates the cage and names its file in errors
        self.cage_map = CageMap(
            splats.means,
            self.cage,
            kind=kind,
            outside=outside,
            coordinates=coordinates,
            margin=margin,
            band=band,
            memory_budget_bytes=memory_budget_bytes,
            device=self.device,
            weights=splats.opacities,
        )
        kept = self.cage_map.report.kept_index
        self.bound_splats = splats if len(kept) == len(splats) else splats.subset(kept)
        self.rest: DeviceSplats = self.bound_splats.to_device(self.device)
        if poisson is not None:
            if poisson.device != self.device or poisson.vertex_count != len(self.cage.vertices):
                raise WarpcageError("the shared Poisson factorisation belongs to another cage or device")
            self.__dict__["poisson"] = poisson  # the cached property's slot

    def __repr__(self) -> str:
        return f"CageRig({self.cage_map!r}, sh_degree={self.rest.sh_degree})"

    # ------------------------------------------------------------------------------------------ facts
    @property
    def kind(self) -> str:
        """The coordinate kind, ``"green"`` or ``"mvc"``."""
        return self.cage_map.kind

    @property
    def coordinates(self) -> str:
        """The resolved coordinates mode, ``"dense"`` or ``"recompute"``."""
        return self.cage_map.coordinates

    @property
    def report(self) -> CageBindingReport:
        """How the splats were bound (inside / outside / near counts, policy, kept indices)."""
        return self.cage_map.report

    @property
    def rest_vertices(self) -> np.ndarray:
        """Rest cage vertices, world units, (V, 3) float64."""
        return self.cage.vertices

    @property
    def faces(self) -> np.ndarray:
        """Cage triangles (F, 3) int32, counter-clockwise seen from outside."""
        return self.cage.faces

    def pinned_poisson(self, pinned: np.ndarray) -> PoissonSolver:
        """A Poisson factorisation of the rest cage whose ``pinned`` vertices (indices, or a (V,) bool mask)
        stay at rest in every solve (built once per pin set, on first use)."""
        key = tuple(pinned_indices(pinned, len(self.cage.vertices)).tolist())
        if not key:
            return self.poisson
        if key not in self._pinned_solvers:
            self._pinned_solvers[key] = PoissonSolver(
                self.cage, device=self.device, device_inverse=False, pinned=np.array(key, dtype=np.int64)
            )
        return self._pinned_solvers[key]

    @functools.cached_property
    def poisson(self) -> PoissonSolver:
        """The rest cage's NJF Poisson factorisation on the rig's device (built once, on first use; the dense
        device inverse is built by its first device solve)."""
        return PoissonSolver(self.cage, device=self.device, device_inverse=False)

    # ------------------------------------------------------------------------------------------ device
    def deform_on_device(
        self,
        cage_vertices: PointsLike,
        *,
        out: tuple[wp.array, wp.array, wp.array] | None = None,
        rotate_colors: bool = False,
        tables: TablePrecision = "float32",
    ) -> tuple[DeviceSplats, wp.array]:
        """The bound splats deformed by a cage, on the device: μ' = f(μ), Σ' = J Σ Jᵀ.

        Recorded on an active ``wp.Tape`` (gradients reach ``cage_vertices.grad`` through μ' and Σ').

        Args:
            cage_vertices: Deformed cage, world units: (V,) vec3 on the rig's device, or (V, 3) numpy (one
                upload, not differentiable).
            out: Preallocated (means (N,) vec3, Jacobians (N,) mat33, covariances (N,) mat33) to write into
                (with ``requires_grad`` when the vertices have it); None allocates.
            rotate_colors: Also rotate SH bands 1–3 by each Jacobian's polar rotation (not differentiated);
                False shares the rest SH array (the silhouette does not depend on colour).
            tables: Which dense coordinate tables the cage map reads (:meth:`CageMap.apply
                <warpcage.coordinates.CageMap.apply>`): ``"float32"``, or ``"float16"`` copies for an
                optimisation loop (half the memory traffic, ~1e-4 relative error).

        Returns:
            (deformed :class:`DeviceSplats` — opacities are the rest array, shared —, Jacobians (N,) mat33).
        """
        means, jacobians = self.cage_map.apply(
            cage_vertices, out=None if out is None else (out[0], out[1]), tables=tables
        )
        covariances = deform_covariances(self.rest.covariances, jacobians, out=None if out is None else out[2])
        sh = self.rest.sh
        if rotate_colors and self.rest.sh_degree > 0 and len(self.rest):
            sh = rotate_sh(self.rest.sh, polar_rotations(jacobians))
        splats = DeviceSplats(means, covariances, self.rest.opacities, sh, self.rest.sh_degree)
        return splats, jacobians

    def render(
        self,
        camera: Camera,
        splats: DeviceSplats | None = None,
        *,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rasterizer: Rasterizer | None = None,
        alpha_only: bool = False,
    ) -> DeviceRender:
        """Render device splats of this rig (default: the rest pose) from ``camera``, on the device.

        Args:
            camera: OpenCV pinhole view (its size is the image size).
            splats: Deformed splats from :meth:`deform_on_device`; None renders ``rest``.
            background: Linear RGB behind the splats.
            rasterizer: Buffers to render into (reuse one per view in a loop); None uses :func:`rasterize`'s cache.
            alpha_only: Coverage only (see :func:`~warpcage.rendering.rasterize`).

        Returns:
            The :class:`~warpcage.rendering.DeviceRender` (recorded on an active tape).
        """
        s = self.rest if splats is None else splats
        render_with = rasterize if rasterizer is None else rasterizer  # rasterize() reuses cached buffers
        return render_with(
            s.means,
            s.covariances,
            s.opacities,
            s.sh,
            camera,
            sh_degree=s.sh_degree,
            background=background,
            alpha_only=alpha_only,
        )

    # ------------------------------------------------------------------------------------------ host
    def deform(
        self, cage_vertices: PointsLike, *, max_anisotropy: float | None = None
    ) -> tuple[GaussianSplats, DeformationReport, DeviceSplats]:
        """The bound splats deformed by a cage, exactly, on the host (SH rotated), and the same on the device.

        Rotations and scales come from the float64 factorisation of M = J·R·S
        (:func:`~warpcage.splats.factor_linear_maps`): a rest cage gives back the rest splats, a similarity
        exactly rotated and scaled ones. No tangle warning (see :func:`~warpcage.deformation.deform`).

        Args:
            cage_vertices: Deformed cage, world units: (V, 3) numpy or (V,) vec3 on the rig's device.
            max_anisotropy: Needle guard (≥ 1, see :func:`~warpcage.deformation.clamp_anisotropy`); None off.

        Returns:
            (host splats — the subset ``report.kept_index`` with ``outside="drop"`` —, the
            :class:`~warpcage.deformation.DeformationReport`, the device splats of the same deformation for renders:
            Σ' of the guarded scales when the guard clamped any).
        """
        device_splats, jacobians = self.deform_on_device(cage_vertices, rotate_colors=True)
        splats, report = deformed_host_splats(
            self.bound_splats,
            self.report,
            means=device_splats.means.numpy().reshape(-1, 3),
            jacobians=jacobians.numpy().reshape(-1, 3, 3),
            sh=device_splats.sh.numpy() if device_splats.sh is not self.rest.sh else None,
            kind=self.kind,
            coordinates=self.coordinates,
            max_anisotropy=max_anisotropy,
        )
        if report.num_anisotropy_clamped:
            covariances = wp.array(splats.covariances().astype(np.float32), dtype=wp.mat33, device=self.device)
            device_splats = DeviceSplats(
                device_splats.means, covariances, device_splats.opacities, device_splats.sh, device_splats.sh_degree
            )
        return splats, report, device_splats


def deform(
    splats: GaussianSplats,
    cage: CageLike,
    deformed_vertices: PointsLike,
    *,
    kind: CoordinateKind = "green",
    outside: OutsidePolicy = "auto",
    coordinates: CoordinatesMode = "auto",
    margin: float = DEFAULT_MARGIN,
    band: float = DEFAULT_BAND,
    max_anisotropy: float | None = None,
    memory_budget_bytes: int | None = None,
    device: Devicelike = None,
) -> tuple[GaussianSplats, DeformationReport]:
    """Deform splats by a cage once: μ' = f(μ), Σ' = J Σ Jᵀ (J at μ), SH bands 1–3 rotated by J's polar rotation.

    The one-shot form of ``CageRig(splats, cage, ...).deform(deformed_vertices)``; build a :class:`CageRig`
    yourself to deform one scene by many cages. Rotations and scales are exact (float64 factorisation of
    M = J·R·S): a rest cage gives back every splat, a similarity exactly rotated and scaled ones. Opacities
    and extra properties are carried unchanged. A deformed cage that self-intersects, turns inside out or
    inverts splats emits one :class:`~warpcage.errors.WarpcageWarning` naming the cage's file.

    Args:
        splats: Rest splats (world space), validated first.
        cage: Rest cage (``vertices`` (V, 3), ``faces`` (F, 3), counter-clockwise seen from outside) enclosing
            the splat centres; its ``source_path`` (if any) names it in errors.
        deformed_vertices: Deformed cage vertices, world units, (V, 3), same order as the rest cage.
        kind, outside, coordinates, margin, band, memory_budget_bytes, device: As for :class:`CageRig`.
        max_anisotropy: Needle guard (≥ 1): bound the growth of each splat's max/min scale ratio over its rest
            ratio to this factor, keeping volume and rotation; None (default) off.

    Returns:
        (deformed splats, :class:`~warpcage.deformation.DeformationReport`); with ``outside="drop"`` the splats are
        the subset ``report.binding.kept_index`` of the input, in input order.

    Raises:
        CageError: malformed cage or deformed vertices, splats outside with ``outside="error"``, or most of
            the opacity outside with ``"auto"`` (naming the cage's file).
        SplatDataError: invalid splats or ``max_anisotropy``.
    """
    check_max_anisotropy(max_anisotropy)
    rig = CageRig(
        splats,
        cage,
        kind=kind,
        outside=outside,
        coordinates=coordinates,
        margin=margin,
        band=band,
        memory_budget_bytes=memory_budget_bytes,
        device=device,
    )
    out, report, _ = rig.deform(deformed_vertices, max_anisotropy=max_anisotropy)
    vertices = deformed_vertices.numpy() if isinstance(deformed_vertices, wp.array) else deformed_vertices
    tangle = tangle_summary(
        rig.rest_vertices,
        rig.faces,
        np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
        num_inverted=report.num_inverted,
        num_splats=len(out),
    )
    if tangle is not None:
        warnings.warn(WarpcageWarning(tangle, path=rig.cage.source_path), stacklevel=2)
    return out, report
