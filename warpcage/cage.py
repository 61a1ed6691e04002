"""Cages: closed triangle meshes around a splat scene — the ``Cage`` type, its files and its validation.

The automatic builder is :func:`warpcage.cage_build.build_cage` (its module describes the pipeline).

Letters: N splats, V cage vertices, F cage faces. Faces are counter-clockwise seen from outside (outward
normals, positive signed volume), as everywhere in warpcage.

Cage files (:meth:`Cage.load`) are read by warpcage's own strict parsers (OBJ, OFF, PLY, STL; USD through
:mod:`warpcage.usd_io`): ASCII-only numbers, finite coordinates, valid indices, and vertex / face counts checked
against :data:`warpcage.limits.LIMITS` before anything is allocated. Every error names the file
(:attr:`Cage.source_path`). A cage is usable only when it encloses most of the scene: at least
:data:`MIN_INSIDE_FRACTION` of the splats' total opacity (:meth:`Cage.validate`).

:func:`cage_arrays` is warpcage's one check of cage arrays: :class:`Cage`, the Poisson solve, the cage control
and the cage coordinates all call it, each with the level it needs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import stat
from typing import Literal, Sequence

import igl
import igl.predicates
import numpy as np
import warp as wp

from .atomic_file import atomic_output
from .cage_files import read_cage_mesh
from .confine import ConfineRoot, check_confined
from .errors import CageError, ConfinementError, LimitError, SplatDataError, WarpcageError
from .formats import format_for
from .geometry import degenerate_faces, double_areas, signed_volumes, triangle_quality, unit_face_normals
from .scene_io import _first_line, _path_argument
from .splats import GaussianSplats
from .types import CageLike

__all__ = ["Cage", "CageCheck", "CageReport", "CAGE_EXTENSIONS", "MIN_INSIDE_FRACTION", "cage_arrays"]

_MIN_ANGLE_WARN_DEG = 2.0
_ASPECT_WARN = 30.0

#: File extensions :meth:`Cage.load` reads (lower case); :meth:`Cage.save` writes the first three.
CAGE_EXTENSIONS = (".obj", ".off", ".ply", ".stl", ".usd", ".usda", ".usdc", ".usdz")
#: Smallest opacity-weighted fraction of the splats a usable cage must enclose (:meth:`Cage.validate`).
MIN_INSIDE_FRACTION = 0.5
#: How much :func:`cage_arrays` checks: ``"arrays"`` what a :class:`Cage` holds, ``"triangles"`` what the
#: Poisson solve needs, ``"closed"`` what cage coordinates need.
CageCheck = Literal["arrays", "triangles", "closed"]


# ====================================================================================== report
@dataclasses.dataclass(eq=False)
class CageReport:
    """What :meth:`Cage.validate` found. ``ok`` is True exactly when ``problems`` is empty.

    Attributes:
        num_vertices, num_faces: Sizes V and F.
        num_components: Connected components (by shared edges).
        boundary_edges: Edges used by one face (0 for a closed mesh).
        nonmanifold_edges: Edges used by more than two faces.
        nonmanifold_vertices: Referenced vertices whose faces do not form a single fan.
        misoriented_edges: Edges shared by two faces that traverse them in the same direction.
        unreferenced_vertices: Vertices used by no face (they would make the NJF Laplacian singular).
        degenerate_faces: Faces with (near) zero area (:func:`warpcage.geometry.degenerate_faces`).
        self_intersections: Pairs of faces that intersect other than at shared vertices or edges.
        volume: Signed enclosed volume, world units³ (positive when outward).
        inward_components: Components with non-positive signed volume.
        min_angle_deg: Smallest interior angle over all faces, degrees.
        max_aspect_ratio: Largest circumradius / (2 · inradius) over non-degenerate faces (1 = equilateral).
        num_splats: N (0 when validated without splats).
        num_required: Splats that must be inside.
        num_inside: Splats whose centre is inside (winding number > ½).
        inside_opacity_fraction: Σ opacity of the inside splats / Σ opacity of all splats (1.0 without splats;
            the plain fraction when every opacity is 0).
        min_inside_fraction: The smallest ``inside_opacity_fraction`` the check demanded.
        required_outside: Required splats whose centre is outside.
        min_clearance: Smallest distance from a required, inside centre to the cage surface, world units
            (``inf`` without such centres).
        required_clearance: The clearance the check demanded, world units.
        too_close: Required, inside centres nearer the surface than ``required_clearance``.
        inside: Per-splat mask of centres inside, shape (N,), bool; None without splats.
        required: Per-splat mask of the splats that had to be inside, shape (N,), bool; None without splats.
            For a built cage, ``~required`` marks the outliers the builder left out.
        problems: One line per failed check.
        warnings: One line per soft finding (poor triangles, several components).
    """

    num_vertices: int
    num_faces: int
    num_components: int
    boundary_edges: int
    nonmanifold_edges: int
    nonmanifold_vertices: int
    misoriented_edges: int
    unreferenced_vertices: int
    degenerate_faces: int
    self_intersections: int
    volume: float
    inward_components: int
    min_angle_deg: float
    max_aspect_ratio: float
    num_splats: int = 0
    num_required: int = 0
    num_inside: int = 0
    inside_opacity_fraction: float = 1.0
    min_inside_fraction: float = 0.0
    required_outside: int = 0
    min_clearance: float = math.inf
    required_clearance: float = 0.0
    too_close: int = 0
    inside: np.ndarray | None = None
    required: np.ndarray | None = None
    problems: list[str] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when the cage is usable: a valid outward surface enclosing every required splat."""
        return not self.problems

    @property
    def closed(self) -> bool:
        """No boundary edges."""
        return self.boundary_edges == 0

    @property
    def manifold(self) -> bool:
        """Edge- and vertex-manifold."""
        return self.nonmanifold_edges == 0 and self.nonmanifold_vertices == 0

    @property
    def oriented_outward(self) -> bool:
        """Consistently oriented, and every component has positive volume."""
        return self.misoriented_edges == 0 and self.inward_components == 0

    @property
    def surface_ok(self) -> bool:
        """The mesh alone is a valid cage (ignoring the splats)."""
        return (
            self.num_faces > 0
            and self.closed
            and self.manifold
            and self.oriented_outward
            and self.self_intersections == 0
            and self.degenerate_faces == 0
            and self.unreferenced_vertices == 0
        )

    @property
    def encloses_required(self) -> bool:
        """Every required centre is inside with the demanded clearance."""
        return self.required_outside == 0 and self.too_close == 0

    @property
    def encloses_most(self) -> bool:
        """The inside splats carry at least ``min_inside_fraction`` of the total opacity."""
        return self.inside_opacity_fraction >= self.min_inside_fraction

    @property
    def inside_fraction(self) -> float:
        """Fraction of all splat centres inside (1.0 without splats)."""
        return self.num_inside / self.num_splats if self.num_splats else 1.0

    def summary(self) -> str:
        """A multi-line human-readable account of every check, ending with OK or the problems."""
        yes = {True: "yes", False: "NO"}
        lines = [
            (
                f"cage: {self.num_vertices} vertices, {self.num_faces} faces, {self.num_components} component(s), "
                f"volume {self.volume:.6g}"
            ),
            (
                f"  closed: {yes[self.closed]} ({self.boundary_edges} boundary edges)   "
                f"manifold: {yes[self.manifold]} ({self.nonmanifold_edges} edges, {self.nonmanifold_vertices} "
                f"vertices)   outward: {yes[self.oriented_outward]}"
            ),
            (
                f"  self-intersecting face pairs: {self.self_intersections}   degenerate faces: "
                f"{self.degenerate_faces}   unreferenced vertices: {self.unreferenced_vertices}"
            ),
            f"  triangles: min angle {self.min_angle_deg:.2f} deg, max aspect ratio {self.max_aspect_ratio:.2f}",
        ]
        if self.num_splats:
            lines.append(
                f"  splats: {self.num_inside} of {self.num_splats} centres inside "
                f"({100 * self.inside_fraction:.2f} %, {100 * self.inside_opacity_fraction:.2f} % of the opacity; "
                f"at least {100 * self.min_inside_fraction:.0f} % demanded); required {self.num_required}, of "
                f"which {self.required_outside} outside"
            )
            lines.append(
                f"  clearance of required centres: min {self.min_clearance:.6g} "
                f"(demanded {self.required_clearance:.6g}, {self.too_close} too close)"
            )
        for warning in self.warnings:
            lines.append(f"  warning: {warning}")
        if self.ok:
            lines.append("OK")
        else:
            lines.append("NOT OK:")
            lines.extend(f"  - {problem}" for problem in self.problems)
        return "\n".join(lines)


# ====================================================================================== cage
@dataclasses.dataclass(eq=False)
class Cage:
    """A triangle cage mesh.

    Attributes:
        vertices: Vertex positions, world units, shape (V, 3), float64.
        faces: Vertex indices of each triangle, counter-clockwise seen from outside, shape (F, 3), int32.
        build_log: What produced this cage, one line a step (builder stages, repairs, the file it came from).
        build_report: The builder's final :class:`CageReport` against the splats it was built for, or None.
            It describes the cage as built; re-run :meth:`validate` after editing ``vertices``.
        source_path: The file :meth:`load` read the cage from (kept by :meth:`with_vertices`), named by every
            :class:`CageError` about this cage; None for cages made in code. Not part of equality.

    Construction checks shapes, finiteness and index range (:func:`cage_arrays` with ``require="arrays"``,
    raising :class:`CageError`), not the surface: purpose-built invalid meshes can be held and validated.
    """

    vertices: np.ndarray
    faces: np.ndarray
    build_log: list[str] = dataclasses.field(default_factory=list)
    build_report: CageReport | None = None
    source_path: str | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self) -> None:
        self.source_path = None if self.source_path is None else os.fspath(self.source_path)
        self.vertices, self.faces = cage_arrays(self, require="arrays")
        self.build_log = list(self.build_log)

    def __repr__(self) -> str:
        return f"Cage(V={len(self.vertices)}, F={len(self.faces)})"

    # ------------------------------------------------------------------ geometry
    def face_normals(self) -> np.ndarray:
        """Unit outward face normals, shape (F, 3), float64 (zero for zero-area faces)."""
        return unit_face_normals(self.vertices, self.faces)

    def face_areas(self) -> np.ndarray:
        """Triangle areas, world units², shape (F,), float64."""
        return 0.5 * double_areas(self.vertices, self.faces)

    def volume(self) -> float:
        """Signed enclosed volume Σ_f p0·(p1×p2)/6, world units³ (positive for an outward closed cage)."""
        return float(signed_volumes(self.vertices, self.faces).sum())

    def vertices_in_box(self, box: Sequence[float]) -> np.ndarray:
        """Indices of the vertices inside the world-axis box ``box`` = (x0, y0, z0, x1, y1, z1), bounds included
        (what ``--pin-box`` pins), ascending int64.

        Raises:
            CageError: ``box`` is not 6 finite numbers, or its lower corner exceeds the upper one.
        """
        try:
            corners = np.asarray(box, dtype=np.float64).reshape(2, 3)
        except (TypeError, ValueError):
            raise CageError("a box is 6 numbers X0 Y0 Z0 X1 Y1 Z1") from None
        lower, upper = corners
        if not np.isfinite(corners).all():
            raise CageError(f"a box needs finite numbers, got {corners.ravel().tolist()}")
        if np.any(lower > upper):
            raise CageError(f"the box's lower corner {lower.tolist()} exceeds its upper corner {upper.tolist()}")
        inside = np.all((self.vertices >= lower) & (self.vertices <= upper), axis=1)
        return np.flatnonzero(inside).astype(np.int64)

    def with_vertices(self, vertices: np.ndarray) -> Cage:
        """The same topology with new positions (e.g. a deformed cage), shape (V, 3); ``build_log`` is kept."""
        try:
            vertices = np.asarray(vertices, dtype=np.float64)
        except (TypeError, ValueError):
            raise CageError("new cage vertices must be a numeric (V, 3) array", path=self.source_path) from None
        if vertices.shape != self.vertices.shape:
            raise CageError(
                f"new cage vertices must have shape {self.vertices.shape}, got {vertices.shape}", path=self.source_path
            )
        return Cage(vertices, self.faces.copy(), list(self.build_log), source_path=self.source_path)

    # ------------------------------------------------------------------ validation
    def validate(
        self,
        splats: GaussianSplats | None = None,
        *,
        required: np.ndarray | None = None,
        min_clearance: float = 0.0,
        min_inside_fraction: float = MIN_INSIDE_FRACTION,
    ) -> CageReport:
        """Check that this cage can deform ``splats``: see :class:`CageReport` for every quantity.

        Args:
            splats: Scene whose Gaussian centres must be enclosed; None checks the mesh alone.
            required: Boolean mask, shape (N,), of the splats that must be inside; None means all of them.
            min_clearance: Smallest allowed distance from a required centre to the surface, world units.
            min_inside_fraction: Smallest opacity-weighted fraction of all splats that must be inside, in
                [0, 1]; a cage leaving most of the scene outside is not usable. Pass 0 when an explicit
                outside policy handles the splats left out.

        Returns:
            The report; ``report.ok`` tells whether the cage is usable, ``report.summary()`` explains.

        Raises:
            CageError: a bad ``required`` mask or ``min_inside_fraction`` (naming :attr:`source_path`).
        """
        try:
            fraction, clearance = float(min_inside_fraction), float(min_clearance)
        except (TypeError, ValueError):
            fraction = clearance = math.nan
        if not (0.0 <= fraction <= 1.0 and clearance >= 0.0):
            raise CageError(
                f"min_inside_fraction must lie in [0, 1] and min_clearance be >= 0, got "
                f"{min_inside_fraction!r} and {min_clearance!r}",
                path=self.source_path,
            )
        return _validate(self.vertices, self.faces, splats, required, clearance, fraction, self.source_path)

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, path: str | os.PathLike, *, confine: ConfineRoot = None) -> Cage:
        """Read a triangle cage from OBJ, OFF, PLY (binary or ASCII) or STL (binary or ASCII) with warpcage's own
        strict parsers, or the guide ``UsdGeom.Mesh`` of a USD stage (``.usd/.usda/.usdc/.usdz``, via
        :mod:`warpcage.usd_io`).

        Vertex order is kept exactly as in the file (unreferenced vertices included), so a rest cage and a
        deformed cage written by :meth:`save` keep their vertex correspondence. Polygons are split into
        triangle fans (which adds faces but never moves vertices) and logged; STL, a triangle soup, has its
        bit-identical corner positions merged in order of first appearance.

        Numbers are ASCII only (``'\u0661'`` is no digit here), coordinates must be finite, face indices integers
        naming existing vertices (OBJ: 1-based, negative ones count back), polygons have at least 3 corners.
        Vertex and face counts are checked against ``LIMITS.max_cage_vertices`` / ``LIMITS.max_cage_faces``
        before anything is allocated (OFF and PLY headers are also checked against the file size; OBJ and ASCII
        files are counted as they are read).

        Args:
            path: The cage file.
            confine: A folder the file (and, for USD, every layer it composes) must lie in; None: no check.

        Returns:
            The cage, with :attr:`source_path` set to ``path``.

        Raises:
            CageError: a missing, unreadable or malformed file, an unknown extension, no faces, bad indices or
                non-finite positions; the message names the file.
            LimitError: more vertices or faces than the limits allow.
            ConfinementError: ``path`` (or a layer of a USD stage) lies outside ``confine``.
        """
        path = _path_argument(path, "cage file", CageError)
        ext = pathlib.Path(path).suffix.lower()
        if ext not in CAGE_EXTENSIONS:
            raise CageError("unknown cage file extension (want .obj, .off, .ply, .stl or a USD stage)", path=path)
        check_confined(path, confine, what="cage file")
        try:
            info = os.stat(path)
        except OSError as error:
            missing = isinstance(error, FileNotFoundError)
            raise CageError(
                "cage file does not exist" if missing else f"cannot open: {error.strerror or error}", path=path
            ) from None
        if not stat.S_ISREG(info.st_mode):
            raise CageError(
                "is a folder, not a cage file"
                if stat.S_ISDIR(info.st_mode)
                else "is not a regular file (a device, pipe or socket)",
                path=path,
            )
        try:
            if ext.startswith(".usd"):
                vertices, faces = format_for(path, needs="read_cage")(path, confine=confine)  # from warpcage.usd_io
                note = ", the guide mesh of a USD stage"
            else:
                vertices, faces, note = read_cage_mesh(path, ext)
        except (CageError, LimitError, ConfinementError):
            raise
        except WarpcageError as exc:  # the USD reader's SceneFormatError: a cage file problem
            raise CageError(exc.reason, path=exc.path or path) from exc
        except OSError as exc:
            raise CageError(f"cannot read: {exc.strerror or _first_line(exc)}", path=path) from None
        except Exception as exc:  # a parser bug must still be one line naming the file
            raise CageError(f"unreadable cage file: {type(exc).__name__}: {_first_line(exc)}", path=path) from exc
        if len(vertices) == 0:
            raise CageError("cage file has no vertices", path=path)
        if len(faces) == 0:
            raise CageError("cage file has no triangle faces", path=path)
        line = f"loaded {ext[1:].upper()} {path} ({len(vertices)} vertices, {len(faces)} faces){note}"
        return cls(vertices, faces, [line], source_path=path)

    def save(self, path: str | os.PathLike) -> None:
        """Write the cage atomically as OBJ or OFF (text, 17 significant digits: exact round trip) or
        binary little-endian PLY (float64 positions). Vertex order and face winding are kept."""
        path = pathlib.Path(_path_argument(path, "cage file", CageError))
        ext = path.suffix.lower()
        if ext == ".ply":
            header = (
                f"ply\nformat binary_little_endian 1.0\ncomment warpcage cage\nelement vertex "
                f"{len(self.vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
                f"element face {len(self.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
            )
            face_rows = np.zeros(len(self.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
            face_rows["n"] = 3
            face_rows["idx"] = self.faces
            with atomic_output(path, "wb") as handle:
                handle.write(header.encode("ascii"))
                handle.write(self.vertices.astype("<f8").tobytes())
                handle.write(face_rows.tobytes())
        elif ext in (".obj", ".off"):
            verts = "\n".join(f"{x!r} {y!r} {z!r}" for x, y, z in self.vertices.tolist())
            if ext == ".obj":
                text = (
                    "# warpcage cage\n"
                    + "\n".join("v " + line for line in verts.split("\n"))
                    + "\n"
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in self.faces.tolist())
                )
            else:
                text = f"OFF\n{len(self.vertices)} {len(self.faces)} 0\n{verts}\n" + "".join(
                    f"3 {a} {b} {c}\n" for a, b, c in self.faces.tolist()
                )
            with atomic_output(path, "w") as handle:
                handle.write(text)
        else:
            raise CageError("cannot write this cage format (want .obj, .off or .ply)", path=path)


# ====================================================================================== arrays
def cage_arrays(
    cage_or_vertices: CageLike | np.ndarray | wp.array,
    faces: np.ndarray | wp.array | None = None,
    *,
    require: CageCheck,
) -> tuple[np.ndarray, np.ndarray]:
    """A cage's arrays, checked: warpcage's one validator of cage vertices and faces.

    Checks by level (each includes the ones before):

    * ``"arrays"``: vertices a numeric (V, 3) array, faces an integer (F, 3) array with F ≥ 1, every
      vertex finite, every index in [0, V). What a :class:`Cage` holds (it may still be an invalid surface,
      for :meth:`Cage.validate` to report).
    * ``"triangles"``: no face repeats a vertex index or has zero area
      (:func:`warpcage.geometry.degenerate_faces`). What the NJF Poisson solve and the cage control need.
    * ``"closed"``: V ≥ 4 and F ≥ 4, every directed edge used once and its reverse once (closed,
      consistently oriented, edge-manifold), positive signed volume (faces point outward). What cage
      coordinates need.

    Args:
        cage_or_vertices: A cage object with ``.vertices`` and ``.faces`` (a :class:`Cage`; leave ``faces``
            out), or the vertex positions, world units, shape (V, 3) numpy or a Warp vec3 array of shape [V].
        faces: Vertex indices of each triangle, counter-clockwise seen from outside, shape (F, 3) integer
            numpy or a Warp vec3i array of shape [F]; None when ``cage_or_vertices`` is a cage object.
        require: ``"arrays"``, ``"triangles"`` or ``"closed"``, as above.

    Returns:
        (vertices, faces): contiguous host copies, (V, 3) float64 and (F, 3) int32.

    Raises:
        CageError: naming what is wrong, and the cage's file when the object has a ``source_path``.
    """
    if require not in ("arrays", "triangles", "closed"):
        raise CageError(f"require must be 'arrays', 'triangles' or 'closed', got {require!r}")
    source = None
    if faces is None:
        if not (hasattr(cage_or_vertices, "vertices") and hasattr(cage_or_vertices, "faces")):
            raise CageError(
                "give cage vertices and faces, or an object with .vertices (V, 3) and .faces (F, 3); got "
                f"{type(cage_or_vertices).__name__}"
            )
        source = getattr(cage_or_vertices, "source_path", None)
        vertices, faces = cage_or_vertices.vertices, cage_or_vertices.faces
    else:
        vertices = cage_or_vertices
    path = None if source is None else os.fspath(source)
    try:
        v = np.asarray(vertices.numpy() if isinstance(vertices, wp.array) else vertices)
        f = np.asarray(faces.numpy() if isinstance(faces, wp.array) else faces)
    except (TypeError, ValueError):
        raise CageError("cage vertices and faces must be arrays", path=path) from None
    if v.dtype.kind not in "fiu" or v.ndim != 2 or v.shape[1] != 3:
        raise CageError(
            f"cage vertices must be a numeric (V, 3) array, got shape {v.shape}, dtype {v.dtype}", path=path
        )
    if f.ndim != 2 or f.shape[1] != 3 or (len(f) and f.dtype.kind not in "iu"):
        raise CageError(f"cage faces must be an integer (F, 3) array, got shape {f.shape}, dtype {f.dtype}", path=path)
    if len(f) == 0:
        raise CageError("the cage has no faces", path=path)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise CageError(
            f"{int(bad.sum())} cage vertices have non-finite coordinates, first is vertex {int(np.argmax(bad))}",
            path=path,
        )
    if f.min() < 0 or f.max() >= len(v):
        raise CageError(f"cage face indices must lie in [0, {len(v)}), got [{int(f.min())}, {int(f.max())}]", path=path)
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int32)
    if require == "arrays":
        return v, f
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    if repeated.any():
        raise CageError(f"cage face {int(np.argmax(repeated))} repeats a vertex index", path=path)
    degenerate = degenerate_faces(v, f)
    if degenerate.any():
        raise CageError(
            f"{int(degenerate.sum())} cage face(s) have zero area, first is face {int(np.argmax(degenerate))}",
            path=path,
        )
    if require == "closed":
        problem = _closed_surface_problem(v, f)
        if problem:
            raise CageError(problem, path=path)
    return v, f


def _closed_surface_problem(vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """Why the triangles are not a closed, consistently oriented, outward surface; None when they are."""
    if len(vertices) < 4 or len(faces) < 4:
        return f"a closed cage needs at least 4 vertices and 4 faces, got {len(vertices)} and {len(faces)}"
    n = np.int64(len(vertices))
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    keys = directed[:, 0] * n + directed[:, 1]
    unique, counts = np.unique(keys, return_counts=True)
    if (counts > 1).any():
        a, b = divmod(int(unique[np.argmax(counts > 1)]), int(n))
        return (
            f"cage is not consistently oriented or not manifold: directed edge ({a}, {b}) "
            f"appears in {int(counts.max())} faces"
        )
    missing = ~np.isin(directed[:, 1] * n + directed[:, 0], unique)
    if missing.any():
        a, b = directed[np.argmax(missing)]
        return (
            f"cage is not closed: edge ({int(a)}, {int(b)}) has no opposite face "
            f"({int(missing.sum())} boundary or inconsistently oriented edge(s))"
        )
    volume = float(signed_volumes(vertices, faces).sum())
    if volume <= 0.0:
        return (
            f"cage faces point inward (signed volume {volume:.6g} ≤ 0); faces must be counter-clockwise seen "
            "from outside"
        )
    return None


def _edge_counts(faces: np.ndarray, num_vertices: int) -> tuple[int, int, int]:
    """(boundary, non-manifold, misoriented) undirected edge counts of a triangle list."""
    tail = faces.reshape(-1)
    head = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(tail, head).astype(np.int64), np.maximum(tail, head).astype(np.int64)
    _, edge_of, uses = np.unique(lo * num_vertices + hi, return_inverse=True, return_counts=True)
    direction = np.bincount(edge_of.reshape(-1), weights=np.where(tail < head, 1.0, -1.0))
    return int((uses == 1).sum()), int((uses > 2).sum()), int(((uses == 2) & (direction != 0.0)).sum())


def _validate(
    vertices: np.ndarray,
    faces: np.ndarray,
    splats: GaussianSplats | None,
    required: np.ndarray | None,
    min_clearance: float,
    min_inside_fraction: float = MIN_INSIDE_FRACTION,
    path: str | None = None,
) -> CageReport:
    faces64 = faces.astype(np.int64)
    nv, nf = len(vertices), len(faces)
    boundary, nonmanifold, misoriented = _edge_counts(faces64, nv)
    referenced = np.zeros(nv, dtype=bool)
    referenced[faces64.reshape(-1)] = True
    vertex_ok = igl.is_vertex_manifold(faces64)
    nonmanifold_vertices = int((~vertex_ok[:nv] & referenced[: len(vertex_ok)]).sum()) if len(vertex_ok) else 0
    degenerate = degenerate_faces(vertices, faces64)
    num_components, component = igl.facet_components(faces64)
    volumes = np.bincount(component, weights=signed_volumes(vertices, faces64), minlength=num_components)
    found, pairs, _ = igl.predicates.find_self_intersections(vertices, faces64, False)
    min_angle, max_aspect = triangle_quality(vertices, faces64[~degenerate])
    report = CageReport(
        num_vertices=nv,
        num_faces=nf,
        num_components=int(num_components),
        boundary_edges=boundary,
        nonmanifold_edges=nonmanifold,
        nonmanifold_vertices=nonmanifold_vertices,
        misoriented_edges=misoriented,
        unreferenced_vertices=int((~referenced).sum()),
        degenerate_faces=int(degenerate.sum()),
        self_intersections=len(pairs) if found else 0,
        volume=float(volumes.sum()),
        inward_components=int((volumes <= 0.0).sum()),
        min_angle_deg=min_angle,
        max_aspect_ratio=max_aspect,
        required_clearance=min_clearance,
    )
    checks = [
        (report.boundary_edges, "edges on a boundary: the cage is not closed"),
        (report.nonmanifold_edges, "non-manifold edges (shared by more than two faces)"),
        (report.nonmanifold_vertices, "non-manifold vertices"),
        (report.misoriented_edges, "edges with inconsistent face orientation"),
        (report.inward_components, "component(s) with non-positive volume: faces point inward"),
        (report.self_intersections, "self-intersecting face pairs"),
        (report.degenerate_faces, "degenerate (zero-area) faces"),
        (report.unreferenced_vertices, "unreferenced vertices"),
    ]
    report.problems.extend(f"{count} {what}" for count, what in checks if count)
    if report.min_angle_deg < _MIN_ANGLE_WARN_DEG or report.max_aspect_ratio > _ASPECT_WARN:
        report.warnings.append(
            f"poor triangles: min angle {report.min_angle_deg:.2f} deg, max aspect ratio {report.max_aspect_ratio:.1f}"
        )
    if report.num_components > 1:
        report.warnings.append(
            f"{report.num_components} components: a Jacobian-field solve needs one pinned vertex per component"
        )
    if splats is not None:
        _check_enclosure(report, vertices, faces64, splats, required, min_clearance, min_inside_fraction, path)
    return report


def _check_enclosure(
    report: CageReport,
    vertices: np.ndarray,
    faces: np.ndarray,
    splats: GaussianSplats,
    required: np.ndarray | None,
    min_clearance: float,
    min_inside_fraction: float,
    path: str | None,
) -> None:
    if not isinstance(splats, GaussianSplats):
        raise CageError(f"validate needs GaussianSplats, got {type(splats).__name__}", path=path)
    n = len(splats)
    if required is None:
        required = np.ones(n, dtype=bool)
    required = np.asarray(required)
    if required.dtype != bool or required.shape != (n,):
        raise CageError(
            f"required must be a boolean mask of shape ({n},), got {required.dtype} {required.shape}", path=path
        )
    means = splats.means.astype(np.float64)
    if not np.all(np.isfinite(means)):
        raise SplatDataError("splat centres have non-finite values")
    inside = np.zeros(n, dtype=bool)
    if n:
        inside = igl.winding_number(vertices, faces, means) > 0.5
    report.num_splats, report.num_required, report.num_inside = n, int(required.sum()), int(inside.sum())
    report.inside, report.required = inside, required.copy()
    opacity = splats.opacities.astype(np.float64)
    total = float(opacity.sum())
    report.inside_opacity_fraction = float(opacity[inside].sum()) / total if total > 0.0 else report.inside_fraction
    report.min_inside_fraction = min_inside_fraction
    report.required_outside = int((required & ~inside).sum())
    near = required & inside
    if near.any():
        squared, _, _ = igl.point_mesh_squared_distance(means[near], vertices, faces)
        distance = np.sqrt(squared)
        report.min_clearance = float(distance.min())
        report.too_close = int((distance < min_clearance).sum())
    if report.required_outside:
        report.problems.append(
            f"{report.required_outside} of {report.num_required} required splat centres are outside the cage"
        )
    if report.too_close:
        report.problems.append(
            f"{report.too_close} required splat centres are closer than {min_clearance:.4g} "
            f"to the cage surface (min {report.min_clearance:.4g})"
        )
    if not report.encloses_most:
        report.problems.append(
            f"the cage leaves most of the scene outside: only "
            f"{100 * report.inside_opacity_fraction:.1f} % of the splats' opacity is inside "
            f"(at least {100 * min_inside_fraction:.0f} % must be)"
        )
