"""Validation of USD files: OpenUSD's built-in validators plus warpcage's particle-field checks.

The usd-core wheel has neither ``usdchecker`` nor ``UsdUtils.ComplianceChecker``; validation goes through
``pxr.UsdValidation``. None of the built-in validators looks at particle-field data, so this module registers
its own prim validator, ``warpcage:ParticleFieldValidator`` (``ValidationRegistry.RegisterPrimValidator``,
schema type ``UsdVolParticleField3DGaussianSplat``, time dependent), when it is imported. It then runs in any
``UsdValidation.ValidationContext`` of this process, next to the built-in ones. At the default time code
(when positions have a default value) and at every time sample in the validated range it checks:

* ``MissingPositions`` (warning): no ``positions``/``positionsh``: the field has no particles.
* ``ArrayLengthMismatch`` (error): orientations, scales, opacities or ``warpcage:extra:*`` arrays whose length
  differs from N.
* ``WrongValueType`` (error): a per-particle array (or the SH degree, or an extra property) authored with
  another type than the schema's (``string[]`` positions, a single ``float`` of scales); float, half and double
  arrays of the right width are accepted. ``TooManyParticles`` (error): more than ``LIMITS.max_splats``.
* ``ShLengthMismatch`` (error): SH coefficients that are not N·(d+1)² long (too short ones are ignored by
  renderers). ``ShDegreeNotAuthored`` (warning): the degree falls back to 3. ``UnsupportedShDegree``.
* ``NonFiniteValues``, ``NonUnitQuaternion`` (|‖q‖ − 1| > 1e-3, 1e-2 for half), ``NonPositiveScale``,
  ``OpacityOutOfRange`` (errors).
* ``ExtentTooSmall`` (error): the extent misses splat centres; ``ExtentMissesSupport`` (warning): it holds
  the centres but not their 3σ support; ``MissingExtent`` (warning).

An issue found at several time codes is reported once, with the count and the first time code.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from typing import Literal

import numpy as np
from pxr import Sdf, Usd, UsdValidation, UsdVol

from warpcage.confine import ConfineRoot
from warpcage.limits import LIMITS

from .diagnostics import describe_usd_message, sanitise_text, usd_diagnostics
from .splats import (
    EXTENT_SIGMAS,
    EXTRA_NAMESPACE,
    FLOAT_ARRAY_CLASSES,
    SH_DEGREE_ATTRIBUTE,
    SPLAT_ARRAY_TYPES,
    SPLAT_ATTRIBUTES,
    find_usd_splat_prims,
)
from .stage import authored_type, source_name, stage_from_source, stage_identifier

__all__ = [
    "ASSET_READING_VALIDATORS",
    "PARTICLE_FIELD_VALIDATOR",
    "ValidationIssue",
    "ValidationReport",
    "particle_field_issues",
    "register_usd_validators",
    "validate_usd",
]

#: Name of warpcage's particle-field validator in the ``UsdValidation`` registry.
PARTICLE_FIELD_VALIDATOR = "warpcage:ParticleFieldValidator"

Severity = Literal["error", "warning", "info"]
_SEVERITY_RANK = {"error": 0, "warning": 1, "info": 2}
_USD_TYPES = {
    "error": UsdValidation.ValidationErrorType.Error,
    "warning": UsdValidation.ValidationErrorType.Warn,
    "info": UsdValidation.ValidationErrorType.Info,
}


@dataclasses.dataclass(frozen=True)
class ValidationIssue:
    """One problem found in a USD file.

    Attributes:
        severity: ``"error"`` (the file violates a schema or warpcage rule), ``"warning"`` or ``"info"``.
        code: Short error name, e.g. ``"ShLengthMismatch"`` or a built-in one such as ``"MissingUpAxisMetadata"``.
        message: One line saying what is wrong (and at which time codes).
        site: Prim or property path (``/Scene/Splats.orientations``), or a layer identifier; may be empty.
        validator: Name of the validator that reported it.
    """

    severity: Severity
    code: str
    message: str
    site: str = ""
    validator: str = ""

    def __str__(self) -> str:
        where = f"{self.site}: " if self.site else ""
        return f"{self.severity}: {where}{self.message} [{self.validator}:{self.code}]"


@dataclasses.dataclass(frozen=True)
class ValidationReport:
    """The issues of one file, errors first.

    Attributes:
        path: The validated file (or stage identifier).
        issues: Every issue, sorted by severity, site, code.
    """

    path: str
    issues: tuple[ValidationIssue, ...]

    @property
    def errors(self) -> list[ValidationIssue]:
        """Issues of severity ``"error"``."""
        return [i for i in self.issues if i.severity == "error"]

    @property
    def warnings(self) -> list[ValidationIssue]:
        """Issues of severity ``"warning"``."""
        return [i for i in self.issues if i.severity == "warning"]

    @property
    def ok(self) -> bool:
        """True when there is no error (warnings allowed)."""
        return not self.errors

    def format(self) -> str:
        """Human-readable report: one line per issue and a summary line."""
        lines = [str(issue) for issue in self.issues]
        lines.append(f"{self.path}: {len(self.errors)} error(s), {len(self.warnings)} warning(s)")
        return "\n".join(lines)


# ---------------------------------------------------------------- the particle-field checks
def _times_to_check(prim: Usd.Prim, interval, include_default: bool) -> list[Usd.TimeCode]:
    names = [name for pair in SPLAT_ATTRIBUTES.values() for name in pair] + ["extent"]
    samples: set[float] = set()
    has_default = False
    for name in names:
        attr = prim.GetAttribute(name)
        if not attr:
            continue
        samples.update(attr.GetTimeSamplesInInterval(interval) if interval is not None else attr.GetTimeSamples())
        if name in SPLAT_ATTRIBUTES["positions"] and attr.Get(Usd.TimeCode.Default()) is not None:
            has_default = True
    times = [Usd.TimeCode.Default()] if include_default and (has_default or not samples) else []
    return times + [Usd.TimeCode(t) for t in sorted(samples)]


def particle_field_issues(prim: Usd.Prim, times: Iterable[Usd.TimeCode] | None = None) -> list[ValidationIssue]:
    """warpcage's checks of one particle field prim (see the module docstring), as a plain function.

    Args:
        prim: A ``ParticleField3DGaussianSplat`` (or ``ParticleField``) prim.
        times: Time codes to check; ``None`` checks the default time (when positions have a default value)
            and every authored time sample.

    Returns:
        Issues aggregated over the time codes (one per code and site).
    """
    times = _times_to_check(prim, None, True) if times is None else list(times)
    found: dict[tuple[str, str], list] = {}
    cache: dict = {}
    for tc in times:
        for severity, code, site, message in _issues_at(prim, tc, cache):
            found.setdefault((code, site), [severity, message, []])[2].append(tc)
    issues = []
    for (code, site), (severity, message, at) in found.items():
        labels = ["default" if tc.IsDefault() else f"{tc.GetValue():g}" for tc in at]
        when = f"at time {labels[0]}" if len(at) == 1 else f"at {len(at)} time codes (first {labels[0]})"
        issues.append(ValidationIssue(severity, code, f"{message} {when}", site, PARTICLE_FIELD_VALIDATOR))
    return issues


def _value(prim: Usd.Prim, key: str, tc: Usd.TimeCode, cache: dict):
    """(float32 array [M, width] or [M], attribute path, content issues) of the float or else the half
    attribute at ``tc``, or (None, path, []). Attributes without time samples are read and checked once."""
    for name, half in zip(SPLAT_ATTRIBUTES[key], (False, True)):
        attr = prim.GetAttribute(name)
        if not attr:
            continue
        static = attr.GetNumTimeSamples() == 0
        if static and name in cache:
            return cache[name]
        value = attr.Get(tc)
        if value is None:
            continue
        width, float_type, half_type = SPLAT_ARRAY_TYPES[key]
        if not isinstance(value, FLOAT_ARRAY_CLASSES[width]):
            expected = half_type if half else float_type
            problem = f"{name} is authored as {authored_type(value, attr)}, expected {expected}"
            entry = (None, str(attr.GetPath()), [("error", "WrongValueType", problem)])
        elif len(value) > LIMITS.max_splats * (16 if key == "sh" else 1):
            problem = f"{len(value):,} {key}: above the limit max_splats={LIMITS.max_splats:,}; not checked"
            entry = (None, str(attr.GetPath()), [("error", "TooManyParticles", problem)])
        else:
            array = np.array(value)
            array = array.reshape(-1, width) if width > 1 else array.reshape(-1)
            entry = (array, str(attr.GetPath()), list(_content_issues(key, array, half)))
        if static:
            cache[name] = entry
        return entry
    return None, str(prim.GetPath().AppendProperty(SPLAT_ATTRIBUTES[key][0])), []


def _content_issues(key: str, values: np.ndarray, half: bool) -> Iterable[tuple[str, str, str]]:
    """(severity, code, message) of checks that depend on one array alone (not on N)."""
    finite = np.isfinite(values) if values.ndim == 1 else _rows_all(np.isfinite(values))
    if not finite.all():
        yield "error", "NonFiniteValues", f"{int((~finite).sum())} non-finite {key}"
        values = values[finite]
    if key == "orientations":
        norms = np.sqrt(np.einsum("ij,ij->i", values, values, dtype=np.float64))
        bad = np.abs(norms - 1.0) > (1e-2 if half else 1e-3)
        if bad.any():
            yield (
                "error",
                "NonUnitQuaternion",
                (
                    f"{int(bad.sum())} quaternion(s) are not unit length (norms in [{norms[bad].min():.4g}, "
                    f"{norms[bad].max():.4g}])"
                ),
            )
    elif key == "scales" and len(values) and values.min() <= 0:
        yield "error", "NonPositiveScale", f"{int((~_rows_all(values > 0)).sum())} splat(s) have scales <= 0"
    elif key == "opacities" and len(values) and (values.min() < 0 or values.max() > 1):
        yield "error", "OpacityOutOfRange", f"{int(((values < 0) | (values > 1)).sum())} opacities outside [0, 1]"


def _issues_at(prim: Usd.Prim, tc: Usd.TimeCode, cache: dict) -> Iterable[tuple[str, str, str, str]]:
    """Yield (severity, code, site, message) for one time code."""
    positions, pos_site, content = _value(prim, "positions", tc, cache)
    if positions is None:
        for severity, code, message in content:
            yield severity, code, pos_site, message
        if not content:
            yield "warning", "MissingPositions", pos_site, "no positions: the particle field has no particles"
        return
    n = len(positions)
    for severity, code, message in content:
        yield severity, code, pos_site, message
    arrays = {"positions": positions}
    for key in ("orientations", "scales", "opacities"):
        values, site, content = _value(prim, key, tc, cache)
        if values is None:
            for severity, code, message in content:
                yield severity, code, site, message
            continue
        if len(values) != n:
            yield "error", "ArrayLengthMismatch", site, f"{len(values)} {key} for {n} positions"
            continue
        arrays[key] = values
        for severity, code, message in content:
            yield severity, code, site, message

    for name in prim.GetPropertyNames():
        if not name.startswith(EXTRA_NAMESPACE):
            continue
        attr = prim.GetAttribute(name)
        value = attr.Get(tc) if attr else None
        if value is None:
            continue
        if not isinstance(value, FLOAT_ARRAY_CLASSES[1]):
            message = f"{name} is authored as {authored_type(value, attr)}, expected float[]"
            yield "error", "WrongValueType", str(attr.GetPath()), message
        elif len(value) != n:
            yield "error", "ArrayLengthMismatch", str(attr.GetPath()), f"{len(value)} {name} values for {n} positions"

    degree_attr = prim.GetAttribute(SH_DEGREE_ATTRIBUTE)
    sh, sh_site, sh_content = _value(prim, "sh", tc, cache)
    degree = 3
    if sh is None:
        for severity, code, message in sh_content:
            yield severity, code, sh_site, message
    if degree_attr and degree_attr.HasAuthoredValue():
        degree = degree_attr.Get()
        if isinstance(degree, bool) or not isinstance(degree, int):
            yield (
                "error",
                "WrongValueType",
                str(degree_attr.GetPath()),
                f"{SH_DEGREE_ATTRIBUTE} is authored as {authored_type(degree, degree_attr)}, expected int",
            )
            return
    elif sh is not None:
        yield (
            "warning",
            "ShDegreeNotAuthored",
            str(prim.GetPath().AppendProperty(SH_DEGREE_ATTRIBUTE)),
            ("SH degree not authored: the schema fallback 3 applies"),
        )
    if degree < 0:
        yield "error", "UnsupportedShDegree", str(degree_attr.GetPath()), f"SH degree {degree} is negative"
    elif sh is not None:
        if degree > 3:
            yield (
                "warning",
                "UnsupportedShDegree",
                str(degree_attr.GetPath()),
                f"SH degree {degree} > 3 (warpcage reads 0..3)",
            )
        expected = n * (degree + 1) ** 2
        if len(sh) != expected:
            word = "short" if len(sh) < expected else "long"
            yield (
                "error",
                "ShLengthMismatch",
                sh_site,
                (f"{len(sh)} SH coefficients, expected N·(d+1)² = {n}·{(degree + 1) ** 2} = {expected} (too {word})"),
            )
        for severity, code, message in sh_content:
            yield severity, code, sh_site, message

    extent_attr = UsdVol.ParticleField(prim).GetExtentAttr()
    extent = extent_attr.Get(tc) if extent_attr else None
    extent_site = str(prim.GetPath().AppendProperty("extent"))
    if extent is None:
        if n:
            yield (
                "warning",
                "MissingExtent",
                extent_site,
                "no extent authored (no plugin computes it for particle fields)",
            )
        return
    box = np.array(extent, dtype=np.float64).reshape(-1, 3)
    positions = positions.astype(np.float64)
    if box.shape != (2, 3) or not np.all(np.isfinite(box)):
        yield "error", "ExtentTooSmall", extent_site, "extent is not two finite points [min, max]"
        return
    if n == 0:
        return
    ok = _rows_all(np.isfinite(positions))
    pts = positions if ok.all() else positions[ok]
    if len(pts) == 0:
        return
    tol = 1e-6 * max(1.0, float(np.abs(box).max()))
    lo, hi = _column_bounds(pts, 0.0)
    if np.any(lo < box[0] - tol) or np.any(hi > box[1] + tol):
        outside = ~_rows_all((pts >= box[0] - tol) & (pts <= box[1] + tol))
        yield (
            "error",
            "ExtentTooSmall",
            extent_site,
            (
                f"extent [{_fmt(box[0])}, {_fmt(box[1])}] misses {int(outside.sum())} of {n} splat centres "
                f"(centres span [{_fmt(lo)}, {_fmt(hi)}])"
            ),
        )
        return
    scales = arrays.get("scales")
    if scales is not None and len(scales) == n:
        s = np.abs(scales if ok.all() else scales[ok])
        pad = EXTENT_SIGMAS * np.maximum(np.maximum(s[:, 0], s[:, 1]), s[:, 2])
        lo, hi = _column_bounds(pts, pad)
        if np.all(np.isfinite(pad)) and (np.any(lo < box[0] - tol) or np.any(hi > box[1] + tol)):
            yield (
                "warning",
                "ExtentMissesSupport",
                extent_site,
                (f"extent holds the centres but not their {EXTENT_SIGMAS:g}σ support [{_fmt(lo)}, {_fmt(hi)}]"),
            )


def _rows_all(mask: np.ndarray) -> np.ndarray:
    """Row-wise all() of a [M, C] boolean array, column by column (numpy's short-axis reductions are slow)."""
    if mask.ndim == 1:
        return mask
    out = mask[:, 0].copy()
    for c in range(1, mask.shape[1]):
        out &= mask[:, c]
    return out


def _column_bounds(points: np.ndarray, pad) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis min of points − pad and max of points + pad, shape [3] each (pad: scalar or [M])."""
    lo = np.array([(points[:, i] - pad).min() for i in range(points.shape[1])])
    hi = np.array([(points[:, i] + pad).max() for i in range(points.shape[1])])
    return lo, hi


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


# ---------------------------------------------------------------- registration with UsdValidation
def _prim_task(prim: Usd.Prim, time_range: UsdValidation.ValidationTimeRange) -> list:
    if prim.IsPseudoRoot():
        return []
    stage = prim.GetStage()
    try:
        times = _times_to_check(prim, time_range.GetInterval(), time_range.IncludesTimeCodeDefault())
        issues = particle_field_issues(prim, times)
    except Exception as exc:  # noqa: BLE001 - a crash must surface as an error, not vanish in USD's task runner
        detail = sanitise_text(f"{type(exc).__name__}: {_exception_text(exc)}")
        issues = [ValidationIssue("error", "ValidatorFailed", detail, str(prim.GetPath()))]
    return [
        UsdValidation.ValidationError(
            issue.code,
            _USD_TYPES[issue.severity],
            [UsdValidation.ValidationErrorSite(stage, Sdf.Path(issue.site or str(prim.GetPath())))],
            issue.message,
        )
        for issue in issues
    ]


def _exception_text(exc: BaseException) -> str:
    try:
        return str(exc)
    except Exception:  # noqa: BLE001 - e.g. a Tf.ErrorException whose text is not valid UTF-8
        return "(no message)"


def register_usd_validators() -> UsdValidation.Validator:
    """Register ``warpcage:ParticleFieldValidator`` with the process's ``UsdValidation`` registry (once) and
    return it. Called when this module is imported."""
    registry = UsdValidation.ValidationRegistry()
    if not registry.HasValidator(PARTICLE_FIELD_VALIDATOR):
        metadata = UsdValidation.ValidatorMetadata(
            name=PARTICLE_FIELD_VALIDATOR,
            doc="warpcage: particle-field array lengths, SH length N·(d+1)², unit quaternions, finite values, "
            "positive scales, opacities in [0, 1], extent covering the splats; per time sample.",
            keywords=["warpcage", "UsdVolValidators"],
            schemaTypes=["UsdVolParticleField3DGaussianSplat"],
            isTimeDependent=True,
        )
        registry.RegisterPrimValidator(metadata, _prim_task)
    return registry.GetOrLoadValidatorByName(PARTICLE_FIELD_VALIDATOR)


register_usd_validators()


def _site_of(error) -> str:
    for site in error.GetSites():
        if site.IsProperty():
            return str(site.GetProperty().GetPath())
        if site.IsPrim():
            return str(site.GetPrim().GetPath())
        layer = site.GetLayer()
        if layer:
            return layer.identifier
    return ""


#: Built-in validators left out under confinement: they open non-layer assets (textures) named by the stage.
ASSET_READING_VALIDATORS = ("usdShadeValidators:NormalMapTextureValidator",)


def validate_usd(
    source: str | os.PathLike | Usd.Stage, *, builtin: bool = True, confine: ConfineRoot = None
) -> ValidationReport:
    """Validate a USD file with OpenUSD's validators and warpcage's particle-field validator.

    Args:
        source: USD file (``.usd``, ``.usda``, ``.usdc``, ``.usdz``) or an open stage.
        builtin: Also run every built-in ``UsdValidation`` validator (stage metadata, composition errors,
            attribute types, USDZ package rules, ...); ``False`` runs warpcage's checks only.
        confine: Folder the file and every layer it composes must lie in (see
            :func:`~warpcage.usd_io.open_usd_stage`); under confinement the built-in validators that open
            other assets (:data:`ASSET_READING_VALIDATORS`) do not run. None: no confinement.

    Returns:
        The report; ``report.ok`` is False when any error was found. A stage without any particle field
        gets a ``NoParticleField`` warning. Messages are one printable line each.

    Raises:
        SceneFormatError: the file is missing or is not a readable USD layer (nothing to validate).
        LimitError: a text layer is larger than ``LIMITS.max_text_bytes``.
        ConfinementError: the file or a dependency lies outside ``confine``.
    """
    with usd_diagnostics(source_name(source), failure="USD could not validate the file", errors_fail=False):
        stage = stage_from_source(source, confine)
        path = os.fspath(source) if not isinstance(source, Usd.Stage) else stage_identifier(stage)
        registry = UsdValidation.ValidationRegistry()
        ours = register_usd_validators()
        validators = registry.GetOrLoadAllValidators() if builtin else [ours]
        if confine is not None:
            validators = [v for v in validators if v.GetMetadata().name not in ASSET_READING_VALIDATORS]
        issues = []
        for error in UsdValidation.ValidationContext(validators).Validate(stage):
            severity = {v: k for k, v in _USD_TYPES.items()}.get(error.GetType())
            if severity is None:
                continue
            validator = error.GetValidator()
            name = validator.GetMetadata().name if validator is not None else ""
            message = _text(error.GetMessage)
            if name == PARTICLE_FIELD_VALIDATOR:
                message = sanitise_text(message, limit=1000)
            else:
                message = describe_usd_message(message, [path, stage_identifier(stage)], limit=300)
            issues.append(
                ValidationIssue(severity, _text(lambda e=error: str(e.GetName())), message, _site_of(error), name)
            )
        if not find_usd_splat_prims(stage):
            issues.append(
                ValidationIssue("warning", "NoParticleField", "the stage has no particle field prim", "", "warpcage")
            )
    issues.sort(key=lambda i: (_SEVERITY_RANK[i.severity], i.site, i.code, i.message))
    return ValidationReport(path, tuple(issues))


def _text(get) -> str:
    """A string from OpenUSD that may not be valid UTF-8 (then a placeholder)."""
    try:
        return str(get())
    except UnicodeError:
        return "(text that is not valid UTF-8)"
