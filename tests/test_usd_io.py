"""OpenUSD exchange: splat, cage and camera round trips, composed stages, animation, validation."""

from __future__ import annotations

import math
import os
import types

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdValidation, UsdVol, Vt

from warpcage import Camera, GaussianSplats, SceneFormatError
from warpcage.errors import CageError, SplatDataError
from warpcage.rotation import normalize_quats_wxyz, quat_wxyz_to_matrix
from warpcage.sh import rotate_sh_numpy as rotate_sh
from warpcage.sh import sh_basis
from warpcage.usd_io import (
    OPACITY_EPS,
    add_usd_camera,
    add_usd_splats,
    create_usd_stage,
    iter_usd_frames,
    opencv_to_usd_camera,
    read_usd_cage,
    read_usd_camera,
    read_usd_cameras,
    read_usd_splats,
    read_usd_time_codes,
    save_usd_stage,
    transform_splats,
    usd_to_opencv_camera,
    validate_usd,
    write_usd_animation,
    write_usd_splats,
)
from warpcage.usd_io.validate import PARTICLE_FIELD_VALIDATOR


def random_splats(rng: np.random.Generator, n: int, degree: int, logit_range: float = 6.0) -> GaussianSplats:
    quats = normalize_quats_wxyz(rng.standard_normal((n, 4)))
    return GaussianSplats(
        rng.standard_normal((n, 3)),
        quats,
        rng.uniform(-4.0, 0.0, (n, 3)),
        rng.uniform(-logit_range, logit_range, n),
        rng.standard_normal((n, (degree + 1) ** 2, 3)),
    )


def cube_cage(size: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned cube centred at 0, 12 triangles counter-clockwise seen from outside."""
    v = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64) - 0.5) * size
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)
    return v, faces


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def sh_colour(sh: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Σ_k c_k Y_k(d) per splat and direction: [N, M, 3]."""
    degree = round(math.sqrt(sh.shape[1])) - 1
    return np.einsum("mk,nkc->nmc", sh_basis(directions, degree), sh.astype(np.float64))


def assert_splats_match(actual: GaussianSplats, expected: GaussianSplats) -> None:
    """Equality up to float32 storage of linear scales and opacities (see usd_io.splats docstring)."""
    np.testing.assert_array_equal(actual.means, expected.means)
    np.testing.assert_array_equal(actual.quats, expected.quats)
    np.testing.assert_array_equal(actual.sh, expected.sh)
    np.testing.assert_allclose(actual.log_scales, expected.log_scales, rtol=0, atol=1e-6)
    o = expected.opacities.astype(np.float64)
    logit_tol = 1e-6 + 1.2e-7 / np.maximum(o * (1 - o), 1e-30)
    assert np.all(np.abs(actual.opacity_logits - expected.opacity_logits) <= logit_tol)
    np.testing.assert_allclose(actual.opacities, expected.opacities, rtol=1e-6, atol=0)


# ---------------------------------------------------------------- splat round trips
@pytest.mark.parametrize("ext", ["usda", "usdc", "usdz"])
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_splats_round_trip(tmp_path, rng, ext, degree):
    splats = random_splats(rng, 37, degree)
    splats.extra["f_extra"] = rng.standard_normal(37).astype(np.float32)
    path = tmp_path / f"scene.{ext}"
    write_usd_splats(splats, path, up_axis="Z", meters_per_unit=0.01)
    back = read_usd_splats(path)
    assert_splats_match(back, splats)
    assert list(back.extra) == ["f_extra"]
    np.testing.assert_array_equal(back.extra["f_extra"], splats.extra["f_extra"])

    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Scene")
    field = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath("/Scene/Splats"))
    assert field.GetRadianceSphericalHarmonicsDegreeAttr().HasAuthoredValue()
    assert field.GetRadianceSphericalHarmonicsDegreeAttr().Get() == degree
    assert field.GetProjectionModeHintAttr().HasAuthoredValue() and field.GetSortingModeHintAttr().HasAuthoredValue()
    assert len(field.GetRadianceSphericalHarmonicsCoefficientsAttr().Get()) == 37 * (degree + 1) ** 2
    np.testing.assert_allclose(np.array(field.GetScalesAttr().Get()), splats.scales, rtol=3e-7)
    extent = np.array(field.GetExtentAttr().Get(), dtype=np.float64)
    means, pad = (
        splats.means.astype(np.float64),
        3.0 * np.exp(splats.log_scales.astype(np.float64)).max(1, keepdims=True),
    )
    assert np.all(extent[0] <= (means - pad).min(0) + 1e-6) and np.all(extent[1] >= (means + pad).max(0) - 1e-6)
    report = validate_usd(path)
    assert report.ok and not report.warnings, report.format()


@pytest.mark.parametrize("n", [0, 1])
def test_splats_round_trip_tiny(tmp_path, rng, n):
    splats = random_splats(rng, n, 1)
    path = tmp_path / "tiny.usdc"
    write_usd_splats(splats, path)
    back = read_usd_splats(path)
    assert len(back) == n and back.sh_degree == 1
    assert_splats_match(back, splats)
    assert validate_usd(path).ok


def test_opacity_clamped_before_logit_and_quats_normalised(tmp_path, rng):
    splats = random_splats(rng, 4, 0)
    splats.opacity_logits[:] = [np.inf, -np.inf, 40.0, -40.0]
    splats.quats[:] = splats.quats * np.array([[2.0], [0.5], [1.0], [3.0]], dtype=np.float32)
    path = tmp_path / "clamp.usda"
    write_usd_splats(splats, path)
    back = read_usd_splats(path)
    limit = math.log((1 - OPACITY_EPS) / OPACITY_EPS)
    np.testing.assert_allclose(back.opacity_logits, [limit, -limit, limit, -limit], rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(back.quats, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(back.rotations(), splats.rotations(), atol=1e-6)


def test_write_rejects_non_finite_and_keeps_old_file(tmp_path, rng):
    path = tmp_path / "keep.usdc"
    good = random_splats(rng, 5, 0)
    write_usd_splats(good, path)
    before = path.read_bytes()
    bad = random_splats(rng, 5, 0)
    bad.means[2, 1] = np.nan
    with pytest.raises(SplatDataError, match="means"):
        write_usd_splats(bad, path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["keep.usdc"]


def test_half_precision_attributes(tmp_path, rng):
    splats = random_splats(rng, 20, 2)
    stage = create_usd_stage()
    field = UsdVol.ParticleField3DGaussianSplat.Define(stage, "/Scene/Half")
    half = lambda a: np.ascontiguousarray(a, dtype=np.float16)
    field.CreatePositionshAttr().Set(Vt.Vec3hArray.FromNumpy(half(splats.means)))
    field.CreateOrientationshAttr().Set(Vt.QuathArray.FromNumpy(half(splats.quats[:, [1, 2, 3, 0]])))
    field.CreateScaleshAttr().Set(Vt.Vec3hArray.FromNumpy(half(splats.scales)))
    field.CreateOpacitieshAttr().Set(Vt.HalfArray.FromNumpy(half(splats.opacities)))
    field.CreateRadianceSphericalHarmonicsCoefficientshAttr().Set(
        Vt.Vec3hArray.FromNumpy(half(splats.sh.reshape(-1, 3)))
    )
    field.CreateRadianceSphericalHarmonicsDegreeAttr().Set(2)
    lo, hi = splats.means.min(0) - 3 * splats.scales.max() - 0.01, splats.means.max(0) + 3 * splats.scales.max() + 0.01
    field.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)))
    path = tmp_path / "half.usdc"
    save_usd_stage(stage, path)

    back = read_usd_splats(path)
    np.testing.assert_array_equal(back.means, half(splats.means).astype(np.float32))
    np.testing.assert_array_equal(back.sh, half(splats.sh).astype(np.float32))
    q = half(splats.quats).astype(np.float64)
    np.testing.assert_allclose(back.quats, q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-7)
    np.testing.assert_allclose(back.scales, half(splats.scales).astype(np.float32), rtol=1e-6)
    np.testing.assert_allclose(back.opacities, half(splats.opacities).astype(np.float32), rtol=1e-5)
    report = validate_usd(path)
    assert report.ok, report.format()

    # Where both precisions are authored the float attribute wins.
    stage = Usd.Stage.Open(str(path))
    UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath("/Scene/Half")).CreatePositionsAttr().Set(
        Vt.Vec3fArray.FromNumpy(splats.means)
    )
    np.testing.assert_array_equal(read_usd_splats(stage).means, splats.means)


# ---------------------------------------------------------------- composed stages and transforms
def test_referenced_asset_under_similarity_xform(tmp_path, rng):
    splats = random_splats(rng, 25, 3)
    write_usd_splats(splats, tmp_path / "asset.usdc")
    shot = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    world = UsdGeom.Xform.Define(shot, "/World")
    q_wxyz = normalize_quats_wxyz(np.array([0.8, 0.1, -0.5, 0.3]))
    world.AddTranslateOp().Set(Gf.Vec3d(1.0, -2.0, 0.5))
    world.AddOrientOp().Set(Gf.Quatf(*q_wxyz.astype(float)))
    world.AddScaleOp().Set(Gf.Vec3f(2.5, 2.5, 2.5))
    shot.DefinePrim("/World/Instance").GetReferences().AddReference("./asset.usdc", "/Scene")
    shot.SetDefaultPrim(world.GetPrim())
    UsdGeom.SetStageUpAxis(shot, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(shot, 1.0)
    shot.GetRootLayer().Save()

    back = read_usd_splats(tmp_path / "shot.usda")
    rot = quat_wxyz_to_matrix(q_wxyz)
    a, t = 2.5 * rot, np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(back.means, splats.means @ a.T + t, atol=1e-5)
    expected = a @ splats.covariances() @ a.T
    np.testing.assert_allclose(back.covariances(), expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(back.log_scales, splats.log_scales + math.log(2.5), atol=1e-5)
    dirs = normalize_quats_wxyz(rng.standard_normal((16, 4)))[:, 1:]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    np.testing.assert_allclose(sh_colour(back.sh, dirs @ rot.T), sh_colour(splats.sh, dirs), atol=1e-5)
    assert validate_usd(tmp_path / "shot.usda").ok
    # Without transforms the prim's local data comes back unchanged.
    assert_splats_match(read_usd_splats(tmp_path / "shot.usda", apply_transforms=False), splats)


def test_sublayer_with_non_uniform_mirroring_scale(tmp_path, rng):
    splats = random_splats(rng, 25, 2)
    write_usd_splats(splats, tmp_path / "base.usdc")
    top = Usd.Stage.CreateNew(str(tmp_path / "top.usda"))
    top.GetRootLayer().subLayerPaths.append("./base.usdc")
    scene = UsdGeom.Xformable(top.OverridePrim("/Scene"))
    q_wxyz = normalize_quats_wxyz(np.array([0.3, -0.7, 0.2, 0.6]))
    scene.AddOrientOp().Set(Gf.Quatf(*q_wxyz.astype(float)))
    scene.AddScaleOp().Set(Gf.Vec3f(2.0, -1.0, 0.5))
    top.GetRootLayer().Save()

    back = read_usd_splats(tmp_path / "top.usda")
    rot = quat_wxyz_to_matrix(q_wxyz)
    a = rot @ np.diag([2.0, -1.0, 0.5])
    np.testing.assert_allclose(back.means, splats.means @ a.T, atol=1e-5)
    expected = a @ splats.covariances() @ a.T
    np.testing.assert_allclose(back.covariances(), expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    # Polar factor of A = (R·diag(1, −1, 1))·diag(2, 1, 0.5): colours follow that orthogonal map.
    q = rot @ np.diag([1.0, -1.0, 1.0])
    dirs = rng.standard_normal((16, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    np.testing.assert_allclose(sh_colour(back.sh, dirs @ q.T), sh_colour(splats.sh, dirs), atol=1e-5)


def test_sh_basis_and_rotation_properties(rng):
    c1 = 0.4886025119029199
    np.testing.assert_allclose(sh_basis(np.eye(3), 1)[:, 1:], [[0, 0, -c1], [-c1, 0, 0], [0, c1, 0]], atol=1e-15)
    # Orthonormal on the sphere (quadrature over many well-spread directions).
    i = np.arange(20000) + 0.5
    z = 1 - 2 * i / i.size
    phi = np.pi * (3 - np.sqrt(5)) * i
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    basis = sh_basis(dirs, 3)
    np.testing.assert_allclose(4 * np.pi * basis.T @ basis / len(dirs), np.eye(16), atol=2e-3)
    sh = rng.standard_normal((5, 16, 3)).astype(np.float32)
    r1, r2 = quat_wxyz_to_matrix(normalize_quats_wxyz(rng.standard_normal((2, 4))))
    np.testing.assert_allclose(rotate_sh(rotate_sh(sh, r1), r2), rotate_sh(sh, r2 @ r1), atol=1e-5)
    np.testing.assert_allclose(rotate_sh(sh, np.eye(3)), sh, atol=1e-6)
    np.testing.assert_array_equal(rotate_sh(sh, r1)[:, 0], sh[:, 0])
    identity = transform_splats(random_splats(rng, 3, 3), np.eye(4))
    assert len(identity) == 3


# ---------------------------------------------------------------- cage
def test_cage_round_trip_and_orientation(tmp_path, rng):
    vertices, faces = cube_cage()
    vertices = vertices + rng.normal(scale=0.05, size=vertices.shape)
    assert signed_volume(vertices, faces) > 0
    path = tmp_path / "with_cage.usda"
    write_usd_splats(random_splats(rng, 10, 0), path, cage=types.SimpleNamespace(vertices=vertices, faces=faces))
    back_v, back_f = read_usd_cage(path)
    np.testing.assert_array_equal(back_v, vertices.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(back_f, faces)
    assert back_f.dtype == np.int32 and signed_volume(back_v, back_f) > 0
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Scene/Cage"))
    assert mesh.GetPurposeAttr().Get() == UsdGeom.Tokens.guide
    assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    assert validate_usd(path).ok

    # A left-handed mesh of reversed quads under a mirroring xform still reads outward.
    stage = create_usd_stage()
    xform = UsdGeom.Xform.Define(stage, "/Scene/Mirror")
    xform.AddScaleOp().Set(Gf.Vec3f(-1.0, 1.0, 1.0))
    quads = np.array([(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    mesh = UsdGeom.Mesh.Define(stage, "/Scene/Mirror/Cage")
    mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(cube_cage()[0].astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(6, 4, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(quads[:, ::-1].reshape(-1).astype(np.int32)))
    mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.leftHanded)
    mesh.CreatePurposeAttr().Set(UsdGeom.Tokens.guide)
    v2, f2 = read_usd_cage(stage)
    assert f2.shape == (12, 3)
    np.testing.assert_allclose(v2, cube_cage()[0] * [-1.0, 1.0, 1.0])
    assert signed_volume(v2, f2) == pytest.approx(8.0)


def test_cage_errors(tmp_path, rng):
    path = tmp_path / "nocage.usda"
    write_usd_splats(random_splats(rng, 3, 0), path)
    with pytest.raises(SceneFormatError, match="nocage.usda.*guide"):
        read_usd_cage(path)
    with pytest.raises(CageError, match="indices"):
        write_usd_splats(random_splats(rng, 3, 0), path, cage=(np.zeros((3, 3)), [[0, 1, 3]]))


# ---------------------------------------------------------------- camera
def random_camera(rng: np.random.Generator) -> Camera:
    eye = rng.normal(size=3) * 4
    cam = Camera.look_at(eye, rng.normal(size=3) * 0.3, [0, 1, 0], 160, 90, 55.0)
    return Camera(160, 90, cam.fx * 1.1, cam.fy * 0.95, 71.3, 50.2, cam.world_to_camera)


def test_camera_conversion_is_exact(rng):
    cam = random_camera(rng)
    params = opencv_to_usd_camera(cam)
    back = usd_to_opencv_camera(params, cam.width, cam.height)
    for name in ("fx", "fy", "cx", "cy"):
        assert getattr(back, name) == pytest.approx(getattr(cam, name), rel=1e-12)
    np.testing.assert_allclose(back.world_to_camera, cam.world_to_camera, atol=1e-12)
    # USD camera frame: looks down −z, +y up; OpenCV looks down +z, +y down.
    np.testing.assert_allclose(params.camera_to_world[:3, 2], -cam.camera_to_world[:3, 2], atol=1e-12)
    np.testing.assert_allclose(params.camera_to_world[:3, 1], -cam.camera_to_world[:3, 1], atol=1e-12)


def test_camera_round_trip_projects_like_usd(tmp_path, rng):
    cams = {"front": random_camera(rng), "side view": random_camera(rng)}
    path = tmp_path / "cams.usda"
    write_usd_splats(random_splats(rng, 3, 0), path, cameras=cams)
    back = read_usd_cameras(path)
    assert sorted(back) == ["front", "side_view"]
    points = rng.normal(size=(50, 3)) * 0.5
    stage = Usd.Stage.Open(str(path))
    for name, cam in (("front", cams["front"]), ("side_view", cams["side view"])):
        uv, depth = cam.project(points)
        assert np.all(depth > 0)
        uv_back, depth_back = back[name].project(points)
        np.testing.assert_allclose(uv_back, uv, atol=1e-3)
        np.testing.assert_allclose(depth_back, depth, atol=1e-6)
        # Independent check: USD's own frustum (GfCamera) projects the points to the same pixels.
        frustum = (
            UsdGeom.Camera(stage.GetPrimAtPath(f"/Scene/Cameras/{name}")).GetCamera(Usd.TimeCode.Default()).frustum
        )
        view_proj = np.array(frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix())
        clip = np.c_[points, np.ones(len(points))] @ view_proj
        ndc = clip[:, :2] / clip[:, 3:]
        usd_uv = np.stack([(ndc[:, 0] + 1) / 2 * cam.width, (1 - ndc[:, 1]) / 2 * cam.height], axis=1)
        np.testing.assert_allclose(usd_uv, uv, atol=1e-3)
    single = read_usd_camera(path, prim_path="/Scene/Cameras/front", width=320, height=180)
    assert single.fx == pytest.approx(2 * cams["front"].fx, rel=1e-6)


def test_camera_under_transformed_parent(rng):
    stage = create_usd_stage()
    UsdGeom.Xformable(stage.GetPrimAtPath("/Scene")).AddTranslateOp().Set(Gf.Vec3d(3.0, 0.0, -1.0))
    cam = random_camera(rng)
    add_usd_camera(stage, cam, "/Scene/Rig/Cam")
    back = read_usd_camera(stage)
    np.testing.assert_allclose(back.world_to_camera, cam.world_to_camera, atol=1e-9)
    UsdGeom.Camera.Define(stage, "/Scene/Plain")  # a camera without warpcage's image size
    with pytest.raises(SceneFormatError, match="pass width and height"):
        read_usd_camera(stage, prim_path="/Scene/Plain")
    assert read_usd_camera(stage, prim_path="/Scene/Plain", width=64, height=48).width == 64


# ---------------------------------------------------------------- animation
@pytest.mark.parametrize("ext", ["usdc", "usdz"])
def test_animation_time_samples(tmp_path, rng, ext):
    n, frames_count = 30, 4
    rest = random_splats(rng, n, 1)
    times = np.array([0.0, 2.0, 5.0, 6.0])
    frames = []
    for _ in range(frames_count):
        frame = random_splats(rng, n, 1)
        frames.append(GaussianSplats(frame.means, frame.quats, frame.log_scales, rest.opacity_logits, rest.sh))
    cage_v, cage_f = cube_cage(6.0)
    cage_frames = np.stack([cage_v * (1 + 0.1 * t) for t in range(frames_count)])
    static_cam, moving = random_camera(rng), [random_camera(rng) for _ in range(frames_count)]
    path = tmp_path / f"anim.{ext}"
    write_usd_animation(
        path,
        frames=frames,
        time_codes=times,
        fps=30.0,
        rest_splats=rest,
        cage_faces=cage_f,
        cage_frames=cage_frames,
        rest_cage_vertices=cage_v,
        cameras={"static": static_cam, "orbit": moving},
    )
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 6.0)
    field = stage.GetPrimAtPath("/Scene/Splats")
    for name in ("positions", "orientations", "scales", "extent"):
        assert field.GetAttribute(name).GetTimeSamples() == list(times), name
    for name in ("opacities", "radiance:sphericalHarmonicsCoefficients"):
        assert field.GetAttribute(name).GetNumTimeSamples() == 0, name
    assert stage.GetPrimAtPath("/Scene/Cage").GetAttribute("points").GetTimeSamples() == list(times)
    np.testing.assert_array_equal(read_usd_time_codes(path), times)

    for t, (time, frame) in enumerate(iter_usd_frames(stage)):
        assert time == times[t]
        assert_splats_match(frame, frames[t])
        v, f = read_usd_cage(stage, time=time)
        np.testing.assert_allclose(v, cage_frames[t], rtol=1e-7)
        np.testing.assert_array_equal(f, cage_f)
        cam = read_usd_cameras(stage, time=time)["orbit"]
        np.testing.assert_allclose(cam.world_to_camera, moving[t].world_to_camera, atol=1e-9)
        assert cam.fx == pytest.approx(moving[t].fx, rel=1e-6)
    assert_splats_match(read_usd_splats(path), rest)  # default values hold the rest pose
    np.testing.assert_allclose(read_usd_cage(path)[0], cage_v, rtol=1e-7)
    mid = read_usd_splats(path, time=1.0)  # USD lerps positions halfway between the samples at 0 and 2
    np.testing.assert_allclose(mid.means, 0.5 * (frames[0].means + frames[1].means), atol=1e-6)
    report = validate_usd(path)
    assert report.ok and not report.warnings, report.format()


def test_animation_from_arrays_samples_changing_sh(tmp_path, rng):
    n, count = 12, 3
    rest = random_splats(rng, n, 2)
    means = (rest.means[None] + 0.25 * np.arange(count)[:, None, None]).astype(np.float32)
    sh = np.stack([rest.sh * (1 + t) for t in range(count)])
    path = tmp_path / "arrays.usda"
    write_usd_animation(path, frames={"means": means, "sh": sh}, rest_splats=rest)
    stage = Usd.Stage.Open(str(path))
    field = stage.GetPrimAtPath("/Scene/Splats")
    assert field.GetAttribute("radiance:sphericalHarmonicsCoefficients").GetNumTimeSamples() == count
    assert field.GetAttribute("opacities").GetNumTimeSamples() == 0
    frame = read_usd_splats(path, time=2)
    np.testing.assert_array_equal(frame.means, means[2])
    np.testing.assert_array_equal(frame.sh, sh[2])
    np.testing.assert_array_equal(frame.quats, rest.quats)
    with pytest.raises(SplatDataError, match="rest_splats"):
        write_usd_animation(path, frames={"means": means})
    with pytest.raises(SplatDataError, match="N="):
        write_usd_animation(path, frames=[rest, random_splats(rng, n + 1, 2)])
    with pytest.raises(SceneFormatError, match="increasing"):
        write_usd_animation(path, frames=[rest, rest], time_codes=[1.0, 1.0])


# ---------------------------------------------------------------- validation and errors
def corrupt(path, edit) -> Usd.Stage:
    """Open ``path``, apply ``edit(field)`` to the splat prim, save in place."""
    stage = Usd.Stage.Open(str(path))
    edit(UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath("/Scene/Splats")))
    stage.GetRootLayer().Save()
    return stage


CORRUPTIONS = {
    "ArrayLengthMismatch": lambda f, s: f.GetOrientationsAttr().Set(
        Vt.QuatfArray.FromNumpy(s.quats[:-1, [1, 2, 3, 0]])
    ),
    "ShLengthMismatch": lambda f, s: f.GetRadianceSphericalHarmonicsCoefficientsAttr().Set(
        Vt.Vec3fArray.FromNumpy(s.sh.reshape(-1, 3)[:-4])
    ),
    "NonUnitQuaternion": lambda f, s: f.GetOrientationsAttr().Set(
        Vt.QuatfArray.FromNumpy(1.5 * s.quats[:, [1, 2, 3, 0]])
    ),
    "ExtentTooSmall": lambda f, s: f.GetExtentAttr().Set(
        Vt.Vec3fArray.FromNumpy(0.1 * np.array(f.GetExtentAttr().Get()))
    ),
    "NonFiniteValues": lambda f, s: f.GetPositionsAttr().Set(
        Vt.Vec3fArray.FromNumpy(np.where(np.arange(len(s))[:, None] == 3, np.nan, s.means).astype(np.float32))
    ),
    "OpacityOutOfRange": lambda f, s: f.GetOpacitiesAttr().Set(Vt.FloatArray.FromNumpy(s.opacities + 1.0)),
}


@pytest.mark.parametrize("code", sorted(CORRUPTIONS))
def test_validate_reports_corruption(tmp_path, rng, code):
    splats = random_splats(rng, 9, 1)
    path = tmp_path / "bad.usda"
    write_usd_splats(splats, path)
    corrupt(path, lambda field: CORRUPTIONS[code](field, splats))
    report = validate_usd(path)
    assert not report.ok
    assert code in {issue.code for issue in report.errors}, report.format()
    if code == "ExtentTooSmall":
        read_usd_splats(path)  # readers do not depend on the extent
    else:
        with pytest.raises(SceneFormatError, match=r"bad\.usda: /Scene/Splats"):
            read_usd_splats(path)
    if code in ("ArrayLengthMismatch", "ShLengthMismatch"):
        lenient = read_usd_splats(path, strict=False)  # the schema's rule: short arrays are ignored
        assert len(lenient) == 9
        if code == "ShLengthMismatch":
            assert lenient.sh_degree == 0 and not lenient.sh.any()
        else:
            np.testing.assert_array_equal(lenient.quats, np.tile([1, 0, 0, 0], (9, 1)))


def test_validate_checks_every_time_sample(tmp_path, rng):
    frames = [random_splats(rng, 8, 0) for _ in range(3)]
    path = tmp_path / "anim.usda"
    write_usd_animation(path, frames=frames)
    assert validate_usd(path).ok
    stage = Usd.Stage.Open(str(path))
    extent = stage.GetPrimAtPath("/Scene/Splats").GetAttribute("extent")
    extent.Set(Vt.Vec3fArray.FromNumpy(np.zeros((2, 3), np.float32)), Usd.TimeCode(1))
    stage.GetRootLayer().Save()
    errors = validate_usd(path).errors
    assert [e.code for e in errors] == ["ExtentTooSmall"] and "at time 1" in errors[0].message


def test_registered_validator_runs_in_plain_usd_context(tmp_path, rng):
    splats = random_splats(rng, 6, 0)
    path = tmp_path / "plain.usda"
    write_usd_splats(splats, path)
    stage = corrupt(path, lambda f: f.GetScalesAttr().Set(Vt.Vec3fArray.FromNumpy(-splats.scales)))
    registry = UsdValidation.ValidationRegistry()
    assert registry.HasValidator(PARTICLE_FIELD_VALIDATOR)
    context = UsdValidation.ValidationContext([registry.GetOrLoadValidatorByName(PARTICLE_FIELD_VALIDATOR)])
    names = [error.GetName() for error in context.Validate(stage)]
    assert "NonPositiveScale" in names


def test_builtin_validators_flag_missing_metadata(tmp_path, rng):
    stage = Usd.Stage.CreateInMemory()
    add_usd_splats(stage, random_splats(rng, 4, 0), "/Splats")
    path = tmp_path / "bare.usda"
    stage.GetRootLayer().Export(str(path))
    codes = {issue.code for issue in validate_usd(path).errors}
    assert {"MissingDefaultPrim", "MissingUpAxisMetadata", "MissingMetersPerUnitMetadata"} <= codes
    assert validate_usd(path, builtin=False).ok


def test_read_errors_name_the_file(tmp_path, rng):
    with pytest.raises(SceneFormatError, match="missing.usda: file does not exist"):
        read_usd_splats(tmp_path / "missing.usda")
    (tmp_path / "garbage.usda").write_text("this is not usd\n")
    with pytest.raises(SceneFormatError, match="garbage.usda: not a readable USD layer"):
        read_usd_splats(tmp_path / "garbage.usda")
    with pytest.raises(SceneFormatError, match="garbage.usda"):
        validate_usd(tmp_path / "garbage.usda")
    with pytest.raises(SceneFormatError, match="extension"):
        read_usd_splats(tmp_path / "scene.ply")
    stage = create_usd_stage()
    empty = tmp_path / "empty.usda"
    save_usd_stage(stage, empty)
    with pytest.raises(SceneFormatError, match="empty.usda: no UsdVol.ParticleField3DGaussianSplat"):
        read_usd_splats(empty)
    assert "NoParticleField" in {i.code for i in validate_usd(empty).warnings}
    add_usd_splats(stage, random_splats(rng, 2, 0), "/Scene/A")
    add_usd_splats(stage, random_splats(rng, 3, 0), "/Scene/B")
    two = tmp_path / "two.usda"
    save_usd_stage(stage, two)
    with pytest.raises(SceneFormatError, match="/Scene/A, /Scene/B"):
        read_usd_splats(two)
    assert len(read_usd_splats(two, prim_path="/Scene/B")) == 3
    with pytest.raises(SceneFormatError, match="no particle field prim at or under /Scene/C"):
        read_usd_splats(two, prim_path="/Scene/C")


@pytest.mark.parametrize("up", ["y", "z", "-y", "-z", "x", "-x"])
def test_up_axis_stands_the_scene_upright(tmp_path, rng, up):
    """A stage records the data's up axis: ``upAxis`` for y and z, plus a turn on the root prim otherwise, so
    the scene's up lands on the stage's up axis; splats, cage and cameras turn together."""
    from warpcage.camera import UP_AXES
    from warpcage.usd_io.stage import stage_up_rotation

    splats = random_splats(rng, 20, 1)
    cam = random_camera(rng)
    vertices, faces = cube_cage()
    path = tmp_path / "up.usda"
    write_usd_splats(splats, path, up_axis=up, cameras={"view": cam}, cage=(vertices, faces))
    stage = Usd.Stage.Open(str(path))
    stage_up = UsdGeom.GetStageUpAxis(stage)
    assert stage_up == ("Z" if up in ("z", "-z") else "Y")
    turn = stage_up_rotation(up)
    np.testing.assert_allclose(turn @ np.array(UP_AXES[up], float), [0, 0, 1] if stage_up == "Z" else [0, 1, 0])
    back = read_usd_splats(path)
    np.testing.assert_allclose(back.means, splats.means @ turn.T, atol=1e-6)
    if up in ("y", "z"):
        assert_splats_match(back, splats)  # metadata only: the data comes back as written
    # the camera sees the turned splats where the original camera saw the original ones
    points = rng.normal(size=(30, 3)) * 0.5
    uv, depth = cam.project(points)
    uv_back, depth_back = read_usd_cameras(path)["view"].project(points @ turn.T)
    np.testing.assert_allclose(uv_back, uv, atol=1e-3)
    np.testing.assert_allclose(depth_back, depth, atol=1e-6)
    cage_back, _ = read_usd_cage(path)
    np.testing.assert_allclose(cage_back, vertices @ turn.T, atol=1e-6)
    with pytest.raises(SceneFormatError, match="up_axis"):
        write_usd_splats(splats, tmp_path / "bad.usda", up_axis="up")
