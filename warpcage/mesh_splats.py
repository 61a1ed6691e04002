"""Triangle mesh → Gaussian splats: flat, normal-aligned Gaussians sampled on the surface.

This is how warpcage makes scenes from meshes the dependencies ship (pyvista's bundled ``ant.ply``), so the
demo and the tests need no downloaded capture. Each splat is a thin disc tangent to the surface; their sizes are
chosen from the sampling density so neighbouring discs overlap and the surface renders closed.
"""

from __future__ import annotations

import os
from typing import Any, Literal

import numpy as np

from .confine import ConfineRoot, check_confined
from .errors import SceneFormatError, SplatDataError
from .limits import check_limit
from .rotation import matrix_to_quat_wxyz
from .splats import SH_C0, GaussianSplats

__all__ = ["splats_from_mesh", "load_mesh", "demo_mesh", "DEFAULT_SPLAT_COLOR"]

#: Linear RGB in [0, 1] used when a mesh has neither vertex colours nor a texture.
DEFAULT_SPLAT_COLOR = (0.72, 0.52, 0.32)


def _validate_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise SplatDataError(f"mesh vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise SplatDataError(f"mesh faces must have shape (F, 3) with F > 0, got {f.shape}")
    if f.dtype.kind not in "iu":
        raise SplatDataError(f"mesh faces must be integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise SplatDataError(f"mesh faces index vertices outside [0, {v.shape[0]})")
    if not np.all(np.isfinite(v)):
        raise SplatDataError("mesh vertices have non-finite coordinates")
    return v, f.astype(np.int64)


def _real(value) -> float:
    """``value`` as a float, NaN when it is not a real number (so every range check fails)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _colors_as_unit_float(colors: np.ndarray, count: int, what: str) -> np.ndarray:
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != count or c.shape[1] not in (3, 4):
        raise SplatDataError(f"{what} colours must have shape ({count}, 3) or ({count}, 4), got {c.shape}")
    c = c[:, :3].astype(np.float64)
    if np.asarray(colors).dtype.kind in "iu" or c.max(initial=0.0) > 1.0 + 1e-6:
        c = c / 255.0
    return np.clip(c, 0.0, 1.0)


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, 3|4) texture at UVs (P, 2) with v = 0 at the bottom row; RGB in [0, 1]."""
    tex = np.asarray(texture)
    scale = 255.0 if tex.dtype.kind in "iu" else 1.0
    tex = tex[..., :3].astype(np.float64) / scale
    h, w = tex.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0, x1 = np.mod(x0, w), np.mod(x0 + 1, w)
    y0, y1 = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return np.clip(top * (1 - fy) + bottom * fy, 0.0, 1.0)


def splats_from_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    n: int = 20000,
    colors: np.ndarray | None = None,
    uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    opacity: float = 0.98,
    overlap: float = 1.6,
    flatness: float = 0.08,
    seed: int = 0,
) -> GaussianSplats:
    """Sample ``n`` flat, normal-aligned Gaussians on a triangle mesh surface.

    Points are placed by stratified area-weighted sampling (each face receives ⌊n·A_f/A⌋ or one more point,
    uniformly inside it), so coverage is even without large holes. Each splat's two tangential standard
    deviations are ``overlap · sqrt(A / (π n))`` (A the total area): with the default overlap neighbouring discs
    overlap and the surface renders closed. The normal standard deviation is ``flatness`` times that. The splat
    frame's third axis is the face normal (faces counter-clockwise seen from outside give outward normals).

    Args:
        vertices: Mesh vertex positions, shape (V, 3), world units.
        faces: Triangle vertex indices, shape (F, 3), integer.
        n: Number of splats, an integer in [1, ``LIMITS.max_mesh_samples``] (checked before anything is
            allocated).
        colors: Optional per-vertex colours, shape (V, 3|4), floats in [0, 1] or uint8; interpolated
            barycentrically.
        uv: Optional per-vertex texture coordinates, shape (V, 2) (v = 0 at the image bottom), used with
            ``texture`` when ``colors`` is None.
        texture: Optional texture image, shape (H, W, 3|4), floats in [0, 1] or uint8, sampled bilinearly.
        opacity: Activated opacity of every splat, in (0, 1).
        overlap: Tangential size relative to the mean sample spacing.
        flatness: Normal-axis size relative to the tangential size, in (0, 1].
        seed: Seed of the sampler; the same seed gives the same splats.

    Returns:
        GaussianSplats of SH degree 0 whose DC colour reproduces the sampled colour
        (``f_dc = (rgb - 0.5) / SH_C0``), with unit quaternions (w, x, y, z).

    Raises:
        SplatDataError: a malformed mesh (shapes, indices, non-finite or zero-area), ``n`` not a positive
            integer, or ``opacity``/``overlap``/``flatness``/colours/texture out of range.
        LimitError: ``n`` above ``LIMITS.max_mesh_samples``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SplatDataError(f"n (the number of splats) must be a positive integer, got {n!r}")
    check_limit(int(n), "max_mesh_samples", "splats to sample on the mesh (n)")
    n = int(n)
    opacity, overlap, flatness = (_real(x) for x in (opacity, overlap, flatness))
    if not (0.0 < opacity < 1.0):
        raise SplatDataError(f"opacity must be in (0, 1), got {opacity}")
    if not (0.0 < flatness <= 1.0) or not (0.0 < overlap < np.inf):
        raise SplatDataError(f"flatness must be in (0, 1] and overlap positive, got {flatness}, {overlap}")
    v, f = _validate_mesh(vertices, faces)
    rng = np.random.default_rng(seed)

    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    double_area = np.linalg.norm(cross, axis=1)
    total_area = 0.5 * double_area.sum()
    if total_area <= 0.0:
        raise SplatDataError("mesh has zero surface area")

    # Stratified allocation: floor of the expected count per face, the remainder by weighted draws.
    expected = n * double_area / double_area.sum()
    counts = np.floor(expected).astype(np.int64)
    remainder = n - counts.sum()
    if remainder > 0:
        frac = expected - counts
        extra = rng.choice(f.shape[0], size=remainder, replace=False, p=frac / frac.sum())
        counts[extra] += 1
    face_of_sample = np.repeat(np.arange(f.shape[0]), counts)

    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    bary = np.stack([1.0 - s1, s1 * (1.0 - r2), s1 * r2], axis=1)
    tri = f[face_of_sample]
    means = np.einsum("pk,pkd->pd", bary, v[tri])

    normals = cross[face_of_sample] / np.maximum(double_area[face_of_sample], 1e-300)[:, None]
    degenerate = double_area[face_of_sample] <= 1e-300
    normals[degenerate] = (0.0, 0.0, 1.0)
    # Tangent frame: a random in-plane direction, so the splats have no preferred tangential orientation.
    seed_dir = rng.normal(size=(n, 3))
    t1 = seed_dir - normals * np.sum(seed_dir * normals, axis=1, keepdims=True)
    t1_norm = np.linalg.norm(t1, axis=1, keepdims=True)
    fallback = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.where(t1_norm > 1e-9, t1 / np.maximum(t1_norm, 1e-300), fallback)
    t1 -= normals * np.sum(t1 * normals, axis=1, keepdims=True)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    frames = np.stack([t1, t2, normals], axis=2)  # columns: tangent, bitangent, normal (det +1)
    quats = matrix_to_quat_wxyz(frames)

    sigma = overlap * np.sqrt(total_area / (np.pi * n))
    log_scales = np.log(np.array([sigma, sigma, flatness * sigma]))[None, :].repeat(n, axis=0)

    if colors is not None:
        vc = _colors_as_unit_float(colors, v.shape[0], "vertex")
        rgb = np.einsum("pk,pkc->pc", bary, vc[tri])
    elif texture is not None:
        if uv is None:
            raise SplatDataError("a texture needs per-vertex uv coordinates")
        uv_arr = np.asarray(uv, dtype=np.float64)
        if uv_arr.shape != (v.shape[0], 2):
            raise SplatDataError(f"uv must have shape ({v.shape[0]}, 2), got {uv_arr.shape}")
        rgb = _sample_texture(texture, np.einsum("pk,pkd->pd", bary, uv_arr[tri]))
    else:
        rgb = np.tile(np.asarray(DEFAULT_SPLAT_COLOR, dtype=np.float64), (n, 1))

    sh = ((rgb - 0.5) / SH_C0)[:, None, :]
    logit = float(np.log(opacity / (1.0 - opacity)))
    return GaussianSplats(means, quats, log_scales, np.full(n, logit), sh)


def load_mesh(
    path: str | os.PathLike, *, confine: ConfineRoot = None
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Read a triangle mesh file (anything trimesh reads: PLY, OBJ, OFF, STL, GLB, ...).

    Files a mesh refers to (OBJ materials, textures) are read by trimesh's resolver, which stays inside the
    mesh file's folder.

    Args:
        path: The mesh file.
        confine: A folder the mesh file must lie in (symlinks followed); None: no check.

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64, appearance)`` where ``appearance`` may hold
        ``colors`` (V, 4) uint8, or ``uv`` (V, 2) and ``texture`` (H, W, 3|4) uint8 — the keyword arguments
        of :func:`splats_from_mesh`. Vertex order is kept as in the file (no merging).

    Raises:
        SceneFormatError: the file is missing, a folder, unreadable, or holds no triangles (one line naming
            the file, whatever trimesh raised).
        ConfinementError: ``path`` lies outside ``confine``.
    """
    import trimesh

    try:
        path = os.fsdecode(path)
    except TypeError:
        raise SceneFormatError(f"mesh file path must be a str or os.PathLike, got {type(path).__name__}") from None
    check_confined(path, confine, what="mesh file")
    if os.path.isdir(path):
        raise SceneFormatError("is a folder, not a mesh file", path=path)
    if not os.path.isfile(path):
        raise SceneFormatError("mesh file does not exist", path=path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise SceneFormatError("file holds no triangle mesh", path=path)
        appearance: dict[str, np.ndarray] = {}
        visual: Any = mesh.visual  # ColorVisuals or TextureVisuals, told apart by .kind
        if visual.kind == "vertex":
            appearance["colors"] = np.asarray(visual.vertex_colors)
        elif visual.kind == "texture" and getattr(visual, "uv", None) is not None:
            image = getattr(visual.material, "image", None)
            if image is None and hasattr(visual.material, "baseColorTexture"):
                image = visual.material.baseColorTexture
            if image is not None:
                appearance["uv"] = np.asarray(visual.uv, dtype=np.float64)
                appearance["texture"] = np.asarray(image.convert("RGB"))
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    except SceneFormatError:
        raise
    except Exception as exc:  # trimesh (and PIL for textures) raise many types for unreadable files
        text = (str(exc).strip().splitlines() or [""])[0][:100]
        raise SceneFormatError(
            f"cannot read mesh: {type(exc).__name__}{': ' + text if text else ''}", path=path
        ) from None
    return vertices, faces, appearance


def demo_mesh(name: Literal["ant"] = "ant") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The embedded demo object: pyvista's bundled ``ant.ply`` (no download), with per-vertex colours.

    The ant's body runs along z (head at +z, antennae curving up towards +y), its legs spread along ±x and
    reach down to −y; it is about 32 × 19 × 34 units. Colours are a gradient along the body with darker leg
    tips, so deformations are easy to see in renders.

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64, colors (V, 3) float64 in [0, 1])``.
    """
    if name != "ant":
        raise SplatDataError(f"unknown demo mesh {name!r}; available: 'ant'")
    import pyvista.examples

    vertices, faces, _ = load_mesh(os.path.join(os.path.dirname(pyvista.examples.__file__), "ant.ply"))
    z = vertices[:, 2]
    t = (z - z.min()) / max(z.max() - z.min(), 1e-12)
    tail, head = np.array([0.85, 0.35, 0.15]), np.array([0.95, 0.78, 0.30])
    colors = tail[None] * (1 - t[:, None]) + head[None] * t[:, None]
    y = vertices[:, 1]
    legs = np.clip((y.min() + 0.45 * (y.max() - y.min()) - y) / (0.2 * (y.max() - y.min())), 0.0, 1.0)
    colors = colors * (1.0 - 0.55 * legs[:, None])
    return vertices, faces, colors
