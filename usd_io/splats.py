"""Gaussian splats as ``UsdVol.ParticleField3DGaussianSplat`` prims (OpenUSD 26.03+ schema).

Mapping between ``GaussianSplats`` (raw 3DGS values) and the schema's attributes:

========================================  ==========================================================
``positions`` point3f[N]                  ``means``
``orientations`` quatf[N] (w, x, y, z)    ``quats`` (normalised on write)
``scales`` float3[N], linear σ            ``exp(log_scales)``  /  ``log(scales)``
``opacities`` float[N], linear [0, 1]     ``sigmoid(opacity_logits)``  /  ``logit(clamp(o, ε, 1 − ε))``
``radiance:sphericalHarmonicsCoefficients``  ``sh`` (N, K, 3) flattened to N·K float3, K contiguous per splat
``radiance:sphericalHarmonicsDegree``     ``sh_degree`` (always authored: the schema's fallback is 3)
``extent``                                bounds of ``means ± 3·max(scale)`` per splat (no plugin computes it)
========================================  ==========================================================

Opacities are clamped to [ε, 1 − ε] with ε = 2⁻²⁴ (the float32 spacing just below 1) before the logit, so a
stored 0 or 1 reads back as a finite logit of ∓16.64. Round trip through float32 storage: means, quaternions
and SH are bit exact; log scales agree to ~1e-7 absolute; logits to ~6e-8/(o(1 − o)) absolute (e.g. 1e-5 at
|logit| = 6); activated opacities are bit exact.

Readers accept the half-precision variants (``positionsh``, ``orientationsh``, ``scalesh``, ``opacitiesh``,
``radiance:sphericalHarmonicsCoefficientsh``), preferring the float attribute when both exist, and map the
splats into world space by the prim's local-to-world transform (see ``warpcage.usd_io.transform``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Mapping

import numpy as np
from pxr import Sdf, Usd, UsdVol, Vt

from warpcage.camera import Camera
from warpcage.confine import ConfineRoot
from warpcage.errors import SceneFormatError, SplatDataError
from warpcage.limits import check_limit
from warpcage.splats import GaussianSplats, sh_coeff_count
from warpcage.types import CageLike

from .cage import add_usd_cage
from .camera import add_usd_camera, camera_prim_names
from .diagnostics import usd_diagnostics
from .stage import (
    as_prim_path,
    authored_type,
    camera_in_stage_world,
    create_usd_stage,
    define_ancestors,
    describe_name,
    get_value,
    save_usd_stage,
    source_name,
    stage_from_source,
    stage_identifier,
    stage_up_rotation,
    time_code,
    world_matrix,
)
from .transform import transform_splats

__all__ = [
    "EXTENT_SIGMAS",
    "OPACITY_EPS",
    "add_usd_splats",
    "find_usd_splat_prims",
    "read_usd_splats",
    "splat_extent",
    "write_usd_splats",
]

#: Opacities are clamped to [OPACITY_EPS, 1 − OPACITY_EPS] before the logit when reading.
OPACITY_EPS = 2.0**-24
#: Extents pad every centre by this many times its largest standard deviation.
EXTENT_SIGMAS = 3.0

#: (float attribute, half attribute) names of the per-particle arrays.
SPLAT_ATTRIBUTES = {
    "positions": ("positions", "positionsh"),
    "orientations": ("orientations", "orientationsh"),
    "scales": ("scales", "scalesh"),
    "opacities": ("opacities", "opacitiesh"),
    "sh": ("radiance:sphericalHarmonicsCoefficients", "radiance:sphericalHarmonicsCoefficientsh"),
}
SH_DEGREE_ATTRIBUTE = "radiance:sphericalHarmonicsDegree"
#: Namespace of the custom float[] attributes that carry ``GaussianSplats.extra`` properties.
EXTRA_NAMESPACE = "warpcage:extra:"


# ---------------------------------------------------------------- splats -> USD arrays
def splat_extent(means: np.ndarray, scales: np.ndarray, sigmas: float = EXTENT_SIGMAS) -> np.ndarray:
    """Axis-aligned box of every centre padded by ``sigmas`` times its largest standard deviation.

    Args:
        means: Centres, local space, shape [N, 3].
        scales: Linear standard deviations, shape [N, 3].
        sigmas: Padding in standard deviations.

    Returns:
        [[min x, min y, min z], [max x, max y, max z]], shape [2, 3], float32 (zeros for N = 0), rounded
        outward so the float32 box still contains the float64 one.
    """
    if len(means) == 0:
        return np.zeros((2, 3), dtype=np.float32)
    # Column by column: numpy's reductions over a short trailing axis are ~10x slower.
    s = np.asarray(scales, dtype=np.float64)
    pad = sigmas * np.maximum(np.maximum(s[:, 0], s[:, 1]), s[:, 2])
    centres = np.asarray(means, dtype=np.float64)
    lo = np.array([(centres[:, i] - pad).min() for i in range(3)])
    hi = np.array([(centres[:, i] + pad).max() for i in range(3)])
    lo32 = np.nextafter(lo.astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter(hi.astype(np.float32), np.float32(np.inf))
    return np.stack([lo32, hi32])


#: Keys of :func:`usd_splat_values`, and the GaussianSplats fields each is computed from.
USD_VALUE_SOURCES = {
    "positions": ("means",),
    "orientations": ("quats",),
    "scales": ("log_scales",),
    "opacities": ("opacity_logits",),
    "sh": ("sh",),
    "extent": ("means", "log_scales"),
}


def usd_splat_values(splats: GaussianSplats, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The schema's per-particle arrays for ``splats``, as float32 numpy arrays.

    Args:
        splats: The splats.
        keys: Subset of the keys below to compute (and validate the sources of); ``None``: all.

    Returns:
        ``positions`` [N, 3], ``orientations`` [N, 4] in Vt memory order (x, y, z, w), ``scales`` [N, 3]
        linear, ``opacities`` [N] linear, ``sh`` [N·K, 3], ``extent`` [2, 3].

    Raises:
        SplatDataError: non-finite centres, quaternions, log scales or SH, zero quaternions, or log scales
            whose exponential overflows float32. Opacity logits of ±inf are allowed (opacity 1 or 0).
    """
    keys = list(USD_VALUE_SOURCES) if keys is None else list(keys)
    sources = {field for key in keys for field in USD_VALUE_SOURCES[key]}
    for name in ("means", "quats", "log_scales", "sh"):
        if name not in sources:
            continue
        bad = ~np.isfinite(getattr(splats, name))
        if bad.any():
            row = int(np.nonzero(bad)[0][0])
            raise SplatDataError(f"{name} has non-finite values (first at splat {row}); cannot write them to USD")
    if "opacity_logits" in sources and np.isnan(splats.opacity_logits).any():
        raise SplatDataError("opacity_logits has NaN values; cannot write them to USD")
    values = {}
    if "log_scales" in sources:
        with np.errstate(over="ignore"):
            scales = np.exp(splats.log_scales.astype(np.float64)).astype(np.float32)
        if not np.all(np.isfinite(scales)):
            raise SplatDataError("log_scales overflow float32 when exponentiated (scale > 3.4e38)")
    for key in keys:
        if key == "positions":
            values[key] = splats.means
        elif key == "orientations":
            try:
                values[key] = np.ascontiguousarray(_normalised(splats.quats)[:, [1, 2, 3, 0]])
            except ValueError as exc:
                raise SplatDataError(f"quats: {exc}") from None
        elif key == "scales":
            values[key] = scales
        elif key == "opacities":
            values[key] = splats.opacities
        elif key == "sh":
            values[key] = splats.sh.reshape(-1, 3)
        elif key == "extent":
            values[key] = splat_extent(splats.means, scales)
    return values


def _normalised(quats: np.ndarray) -> np.ndarray:
    """Unit quaternions, float32; rows already unit to float32 round-off (|‖q‖² − 1| ≤ 2e-6) stay bit exact,
    the others are divided by their norm in float64."""
    q = np.array(quats, dtype=np.float32)
    norm2 = np.einsum("ij,ij->i", q, q, dtype=np.float64)
    if np.any(norm2 <= 0):
        raise ValueError(f"{int((norm2 <= 0).sum())} quaternion(s) have zero norm")
    off = np.abs(norm2 - 1.0) > 2e-6
    if off.any():
        q[off] = q[off] / np.sqrt(norm2[off])[:, None]
    return q


_VT_TYPES = {
    "positions": Vt.Vec3fArray,
    "orientations": Vt.QuatfArray,
    "scales": Vt.Vec3fArray,
    "opacities": Vt.FloatArray,
    "sh": Vt.Vec3fArray,
    "extent": Vt.Vec3fArray,
}


def set_splat_values(
    field: UsdVol.ParticleField3DGaussianSplat, values: Mapping[str, np.ndarray], time: Usd.TimeCode
) -> None:
    """Author arrays from :func:`usd_splat_values` (any subset of its keys) on ``field`` at ``time``."""
    for name, array in values.items():
        attr = field.GetExtentAttr() if name == "extent" else field.GetPrim().GetAttribute(SPLAT_ATTRIBUTES[name][0])
        attr.Set(_VT_TYPES[name].FromNumpy(np.ascontiguousarray(array, dtype=np.float32)), time)


def set_splat_extra(
    field: UsdVol.ParticleField3DGaussianSplat, extra: Mapping[str, np.ndarray], time: Usd.TimeCode
) -> None:
    """Author ``GaussianSplats.extra`` properties as custom float[] attributes ``warpcage:extra:<name>``.

    Names that are not valid USD identifiers are skipped with a warning."""
    for name, values in extra.items():
        if not Sdf.Path.IsValidIdentifier(name):
            warnings.warn(f"extra property {name!r} is not a valid USD identifier; not written", stacklevel=3)
            continue
        attr = field.GetPrim().CreateAttribute(EXTRA_NAMESPACE + name, Sdf.ValueTypeNames.FloatArray, custom=True)
        attr.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32)), time)


def define_splat_prim(stage: Usd.Stage, prim_path: str, sh_degree: int) -> UsdVol.ParticleField3DGaussianSplat:
    """Define (or reuse) a 3DGS particle field prim and author its uniform attributes: SH degree and hints."""
    path = define_ancestors(stage, prim_path)
    existing = stage.GetPrimAtPath(path)
    if existing.IsValid() and not existing.IsA(UsdVol.ParticleField3DGaussianSplat):
        raise SceneFormatError(f"{path} already exists as a {existing.GetTypeName() or 'typeless'} prim")
    field = UsdVol.ParticleField3DGaussianSplat.Define(stage, path)
    degree_attr = field.GetRadianceSphericalHarmonicsDegreeAttr()
    if degree_attr.HasAuthoredValue() and degree_attr.Get() != sh_degree:
        raise SplatDataError(f"{path} already holds SH degree {degree_attr.Get()}, cannot author degree {sh_degree}")
    field.CreateRadianceSphericalHarmonicsDegreeAttr().Set(int(sh_degree))
    field.CreateProjectionModeHintAttr().Set(UsdVol.Tokens.perspective)
    field.CreateSortingModeHintAttr().Set(UsdVol.Tokens.zDepth)
    return field


# ---------------------------------------------------------------- writing
def add_usd_splats(
    stage: Usd.Stage, splats: GaussianSplats, prim_path: str = "/Scene/Splats", *, time: float | None = None
) -> Usd.Prim:
    """Author splats as a ``ParticleField3DGaussianSplat`` prim on an open stage.

    Missing ancestors are defined as ``UsdGeom.Xform``. The SH degree and the rendering hints
    (``perspective``, ``zDepth``) are uniform; all arrays and the extent are authored at ``time``; ``extra``
    properties become custom float[] attributes ``warpcage:extra:<name>``.

    Args:
        stage: Stage to author into (e.g. from :func:`create_usd_stage`).
        splats: The splats, in the prim's local space.
        prim_path: Absolute prim path.
        time: Time code for the arrays; ``None`` authors default (non-animated) values.

    Returns:
        The particle field prim.
    """
    field = define_splat_prim(stage, prim_path, splats.sh_degree)
    set_splat_values(field, usd_splat_values(splats), time_code(time))
    set_splat_extra(field, splats.extra, time_code(time))
    return field.GetPrim()


def write_usd_splats(
    splats: GaussianSplats,
    path: str | os.PathLike,
    *,
    prim_path: str = "/Scene/Splats",
    up_axis: str = "y",
    meters_per_unit: float = 1.0,
    cage: CageLike | None = None,
    cameras: Mapping[str, Camera] | None = None,
) -> None:
    """Write splats (and optionally a cage and cameras) to a USD file, atomically.

    The stage gets ``upAxis``, ``metersPerUnit`` and ``defaultPrim`` (the root of ``prim_path``). The cage
    (any object with ``.vertices`` [V, 3] and ``.faces`` [F, 3], or a ``(vertices, faces)`` tuple) becomes a
    guide mesh ``Cage`` beside the splat prim; cameras become ``Cameras/<name>`` beside it.

    Args:
        splats: The splats, world space.
        path: ``.usda``, ``.usdc``, ``.usd`` or ``.usdz`` file.
        prim_path: Absolute path of the particle field prim, at least two levels (``/Scene/Splats``).
        up_axis: The data's up axis, ``x`` ``y`` ``z`` ``-x`` ``-y`` ``-z`` (or ``"Y"``, ``"Z"``): see
            :func:`~warpcage.usd_io.stage.create_usd_stage` (a turn on the root prim for x, -x, -y, -z).
        meters_per_unit: Stage linear unit metadata.
        cage: Optional cage mesh (outward, counter-clockwise faces).
        cameras: Optional OpenCV cameras by name.

    Raises:
        SplatDataError: non-finite splat data. SceneFormatError: bad path, extension or prim path.
    """
    target = as_prim_path(prim_path)
    if target.pathElementCount < 2:
        raise SceneFormatError(f"prim_path must have a parent prim, such as '/Scene/Splats', got {prim_path!r}")
    root = target.GetPrefixes()[0]
    stage = create_usd_stage(up_axis=up_axis, meters_per_unit=meters_per_unit, default_prim=str(root))
    add_usd_splats(stage, splats, str(target))
    parent = target.GetParentPath()
    if cage is not None:
        add_usd_cage(stage, cage, str(parent.AppendChild("Cage")))
    for name, camera in camera_prim_names(cameras).items():
        add_usd_camera(
            stage,
            camera_in_stage_world(camera, stage_up_rotation(up_axis)),
            str(parent.AppendChild("Cameras").AppendChild(name)),
        )
    save_usd_stage(stage, path)


# ---------------------------------------------------------------- reading
def find_usd_splat_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    """Every particle field prim (``ParticleField3DGaussianSplat``, or a ``ParticleField`` with a positions
    schema applied) on the composed stage, in traversal order, instance proxies included."""
    prims = []
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if prim.IsA(UsdVol.ParticleField3DGaussianSplat) or (
            prim.IsA(UsdVol.ParticleField) and prim.HasAPI(UsdVol.ParticleFieldPositionAttributeAPI)
        ):
            prims.append(prim)
    return prims


def resolve_splat_prim(stage: Usd.Stage, prim_path: str | None, where: str) -> Usd.Prim:
    """The particle field prim ``prim_path`` names (the prim or an ancestor of exactly one field), or the
    stage's only one for ``None``; ``where`` names the file in errors."""
    fields = find_usd_splat_prims(stage)
    listing = ", ".join(str(p.GetPath()) for p in fields[:10]) + (" ..." if len(fields) > 10 else "")
    if prim_path is None:
        if len(fields) == 1:
            return fields[0]
        if not fields:
            raise SceneFormatError("no UsdVol.ParticleField3DGaussianSplat prim on the stage", path=where)
        raise SceneFormatError(
            f"{len(fields)} particle field prims ({listing}); pass prim_path to pick one", path=where
        )
    path = as_prim_path(prim_path)
    inside = [p for p in fields if p.GetPath().HasPrefix(path)]
    if len(inside) == 1:
        return inside[0]
    if not inside:
        found = f"particle fields on the stage: {listing}" if fields else "the stage has no particle field"
        raise SceneFormatError(f"no particle field prim at or under {path} ({found})", path=where)
    raise SceneFormatError(f"{len(inside)} particle field prims under {path} ({listing}); name one", path=where)


def read_usd_splats(
    source: str | os.PathLike | Usd.Stage,
    *,
    prim_path: str | None = None,
    time: float | None = None,
    strict: bool = True,
    apply_transforms: bool = True,
    confine: ConfineRoot = None,
) -> GaussianSplats:
    """Read a particle field as ``GaussianSplats`` (log scales, logits), in world space.

    Args:
        source: A USD file (composed with its sublayers, references and payloads) or an open stage.
        prim_path: The particle field prim, or an ancestor holding exactly one; ``None`` picks the stage's
            only particle field (an error lists them when there are several or none).
        time: Time code to sample (animated attributes are interpolated by USD: lerp for float3 arrays,
            slerp for quaternions). ``None`` reads default values, falling back to the earliest time sample
            for attributes that have no default.
        strict: Raise on data that violates the schema or warpcage's rules (array lengths that differ from
            the positions', SH shorter or longer than N·(d+1)², non-unit quaternions (|‖q‖ − 1| > 1e-3, 1e-2
            for half), non-finite values, scales ≤ 0, opacities outside [0, 1]). ``False`` follows the
            schema's lenient reading instead: long arrays are truncated, short ones ignored (identity
            rotation, unit scale, opacity 1, zero SH of degree 0), quaternions normalised, values clamped.
            Attributes authored with the wrong type (``positions`` as ``string[]``, ``scales`` as a single
            ``float``, rows of the wrong width) are errors either way; float, half and double precision
            arrays of the right width are all accepted.
        apply_transforms: Map the splats by the prim's local-to-world transform at ``time`` (ancestors'
            xforms included); SH bands ≥ 1 are rotated by the transform's rotation part.
        confine: Folder the file and every layer it composes must lie in (see :func:`open_usd_stage`); for
            an open stage, its used layers are checked. None: no confinement.

    Raises:
        SceneFormatError: missing or unreadable file, no (or an ambiguous) particle field prim, wrongly
            typed attributes, or invalid data as described for ``strict``; the message names the file, prim
            and attribute.
        LimitError: more particles than ``LIMITS.max_splats``, or a text layer above ``LIMITS.max_text_bytes``.
        ConfinementError: the file or a dependency lies outside ``confine``.
    """
    with usd_diagnostics(source_name(source)):
        stage = stage_from_source(source, confine)
        where = stage_identifier(stage)
        prim = resolve_splat_prim(stage, prim_path, where)
        tc = time_code(time)
        splats = _read_prim(prim, tc, strict, where)
        if apply_transforms:
            matrix = world_matrix(prim, tc)
            if not np.array_equal(matrix, np.eye(4)):
                try:
                    splats = transform_splats(splats, matrix)
                except SplatDataError as exc:
                    raise SceneFormatError(f"{describe_name(prim.GetPath())}: {exc.reason}", path=where) from None
    return splats


#: Row width and schema type (float, half) of each per-particle array.
SPLAT_ARRAY_TYPES = {
    "positions": (3, "point3f[]", "point3h[]"),
    "orientations": (4, "quatf[]", "quath[]"),
    "scales": (3, "float3[]", "half3[]"),
    "opacities": (1, "float[]", "half[]"),
    "sh": (3, "float3[]", "half3[]"),
}
#: Vt array classes read as arrays of rows of a width (float, half and double precision).
FLOAT_ARRAY_CLASSES = {
    1: (Vt.FloatArray, Vt.HalfArray, Vt.DoubleArray),
    3: (Vt.Vec3fArray, Vt.Vec3hArray, Vt.Vec3dArray),
    4: (Vt.QuatfArray, Vt.QuathArray, Vt.QuatdArray),
}


def read_splat_array(prim: Usd.Prim, key: str, tc: Usd.TimeCode) -> tuple[object | None, str, bool, str | None]:
    """The float attribute of ``key`` or else its half variant at ``tc``, unconverted.

    Returns:
        (Vt array or None when neither has a value, attribute name, is_half, type problem or None). The
        problem names the authored and the expected type when the value is not an array of float rows of
        the key's width.
    """
    width, float_type, half_type = SPLAT_ARRAY_TYPES[key]
    for name, half in zip(SPLAT_ATTRIBUTES[key], (False, True)):
        attr = prim.GetAttribute(name)
        value = get_value(attr, tc)
        if value is None:
            continue
        if not isinstance(value, FLOAT_ARRAY_CLASSES[width]):
            expected = half_type if half else float_type
            return value, name, half, f"authored as {authored_type(value, attr)}, expected {expected}"
        return value, name, half, None
    return None, SPLAT_ATTRIBUTES[key][0], False, None


def _rows(value, count: int, width: int) -> np.ndarray:
    """The first ``count`` entries of a Vt array as float32 rows (one copy; Vt quaternions reordered to
    w, x, y, z)."""
    view = np.asarray(value)[:count]
    if width == 4:
        view = view[:, [3, 0, 1, 2]]  # Vt memory order (x, y, z, w) -> (w, x, y, z)
    return np.array(view, dtype=np.float32)


def _read_prim(prim: Usd.Prim, tc: Usd.TimeCode, strict: bool, where: str) -> GaussianSplats:
    path = describe_name(prim.GetPath())

    def fail(message: str) -> SceneFormatError:
        return SceneFormatError(f"{path}.{message}", path=where)

    def typed(key: str) -> tuple[object | None, str, bool]:
        value, name, half, problem = read_splat_array(prim, key, tc)
        if problem:
            raise fail(f"{name}: {problem}")
        return value, name, half

    value, pos_name, _ = typed("positions")
    n = 0 if value is None else len(value)
    check_limit(n, "max_splats", f"{path}.{pos_name}: particles", path=where)
    positions = np.zeros((0, 3), np.float32) if value is None else _rows(value, n, 3)
    del value
    if not np.all(np.isfinite(positions)):
        if strict:
            raise fail(f"{pos_name}: non-finite values")
        positions = np.nan_to_num(positions, nan=0.0, posinf=0.0, neginf=0.0)

    degree_attr = prim.GetAttribute(SH_DEGREE_ATTRIBUTE)
    degree = get_value(degree_attr, Usd.TimeCode.Default()) if degree_attr else None
    degree = 3 if degree is None else degree
    if isinstance(degree, bool) or not isinstance(degree, int):
        raise fail(f"{SH_DEGREE_ATTRIBUTE}: authored as {authored_type(degree, degree_attr)}, expected int")
    if degree not in (0, 1, 2, 3):
        raise fail(f"{SH_DEGREE_ATTRIBUTE}: degree {degree} is not supported (0..3)")

    def per_particle(key: str, per_splat: int, default) -> np.ndarray:
        value, name, half = typed(key)
        rows = n * per_splat
        if value is None:
            return default()
        count = len(value)
        if count != rows:
            if strict:
                expected = f"{n}·{per_splat} = {rows}" if per_splat > 1 else f"{n} (as positions)"
                raise fail(f"{name}: has {count} entries, expected {expected}")
            if count < rows:
                return default()
        array = _rows(value, rows, SPLAT_ARRAY_TYPES[key][0])
        if not np.all(np.isfinite(array)):
            if strict:
                raise fail(f"{name}: non-finite values")
            array = np.nan_to_num(array, nan=0.0, posinf=0.0, neginf=0.0)
        return _checked(key, array, name, half)

    def _checked(key: str, array: np.ndarray, name: str, half: bool) -> np.ndarray:
        if key == "orientations":
            norms = np.linalg.norm(array.astype(np.float64), axis=1)
            bad = np.abs(norms - 1.0) > (1e-2 if half else 1e-3)
            if strict and bad.any():
                i = int(np.argmax(bad))
                raise fail(
                    f"{name}: {int(bad.sum())} quaternion(s) are not unit length (first at {i}, norm {norms[i]:.6g})"
                )
            array = array.astype(np.float64)
            array[norms <= 0] = (1.0, 0.0, 0.0, 0.0)
            norms = np.linalg.norm(array, axis=1, keepdims=True)
            return np.where(np.abs(norms - 1.0) <= 1e-6, array, array / norms)  # unit rows stay bit exact
        if key == "scales":
            if strict and np.any(array <= 0):
                raise fail(f"{name}: {int((array <= 0).sum())} scale(s) are not positive")
            return np.maximum(np.abs(array), 1e-12)
        if key == "opacities":
            if strict and np.any((array < 0) | (array > 1)):
                raise fail(f"{name}: {int(((array < 0) | (array > 1)).sum())} opacity(ies) outside [0, 1]")
            return array
        return array

    k = sh_coeff_count(degree)
    quats = per_particle("orientations", 1, lambda: np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))
    scales = per_particle("scales", 1, lambda: np.ones((n, 3)))
    opacities = per_particle("opacities", 1, lambda: np.ones(n))
    sh_flat = per_particle("sh", k, lambda: None)
    sh = np.zeros((n, 1, 3), np.float32) if sh_flat is None else sh_flat.reshape(n, k, 3)
    extra = _read_extra(prim, tc, n, strict, fail)

    o = np.clip(opacities.astype(np.float64), OPACITY_EPS, 1.0 - OPACITY_EPS)
    logits = np.log(o) - np.log1p(-o)
    log_scales = np.log(scales.astype(np.float64))
    return GaussianSplats(positions, quats, log_scales, logits, sh, extra)


def _read_extra(prim: Usd.Prim, tc: Usd.TimeCode, n: int, strict: bool, fail) -> dict[str, np.ndarray]:
    """``warpcage:extra:<name>`` float[] attributes of length N (wrong types or lengths: errors when strict,
    else skipped)."""
    try:
        names = [str(name) for name in prim.GetPropertyNames()]
    except UnicodeError:
        raise fail("(a property name) is not valid UTF-8") from None
    extra = {}
    for name in names:
        if not name.startswith(EXTRA_NAMESPACE):
            continue
        attr = prim.GetAttribute(name)
        value = get_value(attr, tc)
        problem = None
        if value is None:
            problem = "has no value"
        elif not isinstance(value, FLOAT_ARRAY_CLASSES[1]):
            problem = f"authored as {authored_type(value, attr)}, expected float[]"
        elif len(value) != n:
            problem = f"has {len(value)} entries, expected {n}"
        if problem:
            if strict:
                raise fail(f"{describe_name(name)}: {problem}")
            continue
        extra[name[len(EXTRA_NAMESPACE) :]] = np.array(value, dtype=np.float32)
    return extra
