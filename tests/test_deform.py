"""Deforming splats by a cage: identity and similarity maps, Σ' = J Σ Jᵀ and its gradient, polar rotations,
SH rotation in the 3DGS basis, the needle guard, outside policies, N = 0 and 1."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from ref_cage import (
    SH_C1,
    green_map_ref,
    icosphere_cage,
    interior_points,
    make_cage,
    polar_rotation_ref,
    random_rotation,
    rotate_sh_ref,
    sh_basis_ref,
)

from warpcage.deformation import deform_covariances, polar_rotations, rotate_sh
from warpcage.errors import CageError, SplatDataError
from warpcage.rig import CageRig, deform
from warpcage.sh import SH_SAMPLE_DIRECTIONS, sh_band_solve_table
from warpcage.splats import GaussianSplats


def _random_splats(rng, count: int, degree: int = 3, cage_name: str = "sphere") -> GaussianSplats:
    quats = rng.normal(size=(count, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    return GaussianSplats(
        means=interior_points(cage_name, count, rng),
        quats=quats,
        log_scales=np.log(rng.uniform(0.01, 0.05, size=(count, 3))),
        opacity_logits=rng.normal(size=count),
        sh=rng.normal(size=(count, (degree + 1) ** 2, 3)) * 0.3,
        extra={"tag": np.arange(count, dtype=np.float32)},
    )


def _sh_device(sh: np.ndarray, device) -> wp.array:
    return wp.array(sh.astype(np.float32), dtype=wp.vec3, device=device)


def _mat_device(mats: np.ndarray, device, requires_grad: bool = False) -> wp.array:
    return wp.array(np.asarray(mats, dtype=np.float32), dtype=wp.mat33, device=device, requires_grad=requires_grad)


# ---------------------------------------------------------------------------------------------- SH rotation
@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotate_sh_matches_reference_and_rotates_the_function(device, rng, degree):
    count = 16
    sh = rng.normal(size=(count, (degree + 1) ** 2, 3))
    rotations = np.stack([random_rotation(rng) for _ in range(count)])
    out = rotate_sh(_sh_device(sh, device), _mat_device(rotations, device)).numpy()
    np.testing.assert_allclose(out, rotate_sh_ref(sh, rotations), atol=2e-5)
    # Σ c'_k Y_k(R d) = Σ c_k Y_k(d) on random directions: the colour follows the rotation.
    dirs = rng.normal(size=(32, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for n in range(count):
        np.testing.assert_allclose(
            sh_basis_ref(dirs @ rotations[n].T, degree) @ out[n], sh_basis_ref(dirs, degree) @ sh[n], atol=5e-5
        )


def test_rotate_sh_band1_closed_form(device, rng):
    """Band 1 of the 3DGS basis is C1·(-y, z, -x) = C1 P d, so c' = P R Pᵀ c exactly (checks the signs)."""
    perm = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    dirs = rng.normal(size=(5, 3))
    np.testing.assert_allclose(sh_basis_ref(dirs, 1)[:, 1:], SH_C1 * dirs @ perm.T, atol=1e-15)
    sh = rng.normal(size=(8, 4, 3))
    rotations = np.stack([random_rotation(rng) for _ in range(8)])
    out = rotate_sh(_sh_device(sh, device), _mat_device(rotations, device)).numpy()
    expected = np.einsum("ij,njk,kl,nlc->nic", perm, rotations, perm.T, sh[:, 1:])
    np.testing.assert_allclose(out[:, 1:], expected, atol=2e-6)
    np.testing.assert_array_equal(out[:, 0], sh[:, 0].astype(np.float32))


def test_rotate_sh_composes_and_keeps_identity(device, rng):
    sh = rng.normal(size=(6, 16, 3))
    r1 = np.stack([random_rotation(rng) for _ in range(6)])
    r2 = np.stack([random_rotation(rng) for _ in range(6)])
    once = rotate_sh(rotate_sh(_sh_device(sh, device), _mat_device(r1, device)), _mat_device(r2, device)).numpy()
    direct = rotate_sh(_sh_device(sh, device), _mat_device(r2 @ r1, device)).numpy()
    np.testing.assert_allclose(once, direct, atol=2e-5)
    same = rotate_sh(_sh_device(sh, device), _mat_device(np.broadcast_to(np.eye(3), (6, 3, 3)), device)).numpy()
    np.testing.assert_allclose(same, sh, atol=2e-6)
    dc_only = rotate_sh(_sh_device(sh[:, :1], device), _mat_device(r1, device)).numpy()
    np.testing.assert_array_equal(dc_only, sh[:, :1].astype(np.float32))
    empty = rotate_sh(_sh_device(np.zeros((0, 16, 3)), device), _mat_device(np.zeros((0, 3, 3)), device))
    assert empty.shape == (0, 16)


def test_sh_band_solve_table_inverts_the_sampled_bases():
    basis = sh_basis_ref(SH_SAMPLE_DIRECTIONS, 3)[:, 1:]  # (S, 15)
    table = sh_band_solve_table().astype(np.float64)
    for lo, hi in ((0, 3), (3, 8), (8, 15)):
        np.testing.assert_allclose(table[lo:hi] @ basis[:, lo:hi], np.eye(hi - lo), atol=1e-6)
        assert np.linalg.cond(basis[:, lo:hi]) < 3.0


# ---------------------------------------------------------------------------------------------- J pieces
def test_polar_rotations_match_reference(device, rng):
    count = 20
    rots = np.stack([random_rotation(rng) for _ in range(count)])
    # Well separated singular values: the polar factor (and, for det < 0, the flipped axis) is well defined.
    stretch = np.stack(
        [
            q @ np.diag(rng.uniform(0.9, 1.1, 3) * [0.5, 1.0, 2.0]) @ q.T
            for q in (random_rotation(rng) for _ in range(count))
        ]
    )
    jac = rots @ stretch
    jac[::4] = jac[::4] @ np.diag([1.0, 1.0, -1.0])  # inverted (det < 0)
    out = polar_rotations(_mat_device(jac, device)).numpy()
    np.testing.assert_allclose(out, polar_rotation_ref(jac), atol=2e-5)
    np.testing.assert_allclose(np.linalg.det(out), 1.0, atol=1e-5)
    np.testing.assert_allclose(out[1::4], rots[1::4], atol=2e-5)


def test_deform_covariances_value_and_tape_gradient(device, rng):
    count = 12
    a = rng.normal(size=(count, 3, 3))
    cov = a @ np.transpose(a, (0, 2, 1)) + 0.1 * np.eye(3)
    jac = rng.normal(size=(count, 3, 3))
    weight = rng.normal(size=(count, 3, 3))
    cov_d, jac_d = _mat_device(cov, device, True), _mat_device(jac, device, True)
    tape = wp.Tape()
    with tape:
        out = deform_covariances(cov_d, jac_d)
    np.testing.assert_allclose(out.numpy(), jac @ cov @ np.transpose(jac, (0, 2, 1)), rtol=1e-5, atol=1e-5)
    tape.backward(grads={out: _mat_device(weight, device)})
    # L = Σ W : J Σ Jᵀ → ∂L/∂J = (W + Wᵀ) J Σ (Σ symmetric), ∂L/∂Σ = Jᵀ W J.
    wt = np.transpose(weight, (0, 2, 1))
    np.testing.assert_allclose(jac_d.grad.numpy(), (weight + wt) @ jac @ cov, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cov_d.grad.numpy(), np.transpose(jac, (0, 2, 1)) @ weight @ jac, rtol=1e-4, atol=1e-4)
    with pytest.raises(SplatDataError, match="mat33"):
        deform_covariances(cov_d, wp.zeros(3, dtype=wp.vec3, device=device))


# ---------------------------------------------------------------------------------------------- deform()
@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_identity_cage_gives_identity_deformation(device, rng, kind):
    cage = make_cage("sphere")
    splats = _random_splats(rng, 30)
    out, report = deform(splats, cage, cage.vertices, kind=kind, device=device)
    assert report.binding.num_inside == 30 and report.num_anisotropy_clamped == 0
    np.testing.assert_allclose(out.means, splats.means, atol=1e-6)
    np.testing.assert_allclose(out.covariances(), splats.covariances(), atol=1e-6 * 0.05**2 * 100)
    np.testing.assert_allclose(out.sh, splats.sh, atol=5e-6)
    np.testing.assert_array_equal(out.opacity_logits, splats.opacity_logits)
    np.testing.assert_array_equal(out.extra["tag"], splats.extra["tag"])


@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_similarity_cage_gives_that_similarity_of_every_splat(device, rng, kind):
    cage = make_cage("sphere")
    splats = _random_splats(rng, 30)
    rot, scale, shift = random_rotation(rng), 1.6, np.array([0.5, -2.0, 1.0])
    out, _ = deform(splats, cage, scale * cage.vertices @ rot.T + shift, kind=kind, device=device)
    np.testing.assert_allclose(out.means, scale * splats.means @ rot.T + shift, atol=5e-6)
    expected_cov = scale**2 * rot @ splats.covariances() @ rot.T
    np.testing.assert_allclose(out.covariances(), expected_cov, atol=3e-5 * np.abs(expected_cov).max())
    # The factorisation keeps every rest axis: scales ×1.6 in rest order, orientation rot · R (up to sign).
    np.testing.assert_allclose(out.scales, scale * splats.scales, rtol=2e-5)
    np.testing.assert_allclose(out.rotations(), rot @ splats.rotations(), atol=2e-5)
    np.testing.assert_allclose(out.sh, rotate_sh_ref(splats.sh, np.broadcast_to(rot, (30, 3, 3))), atol=3e-5)


def test_deform_matches_reference_for_a_general_cage_deformation(device, rng):
    cage = make_cage("sphere")
    splats = _random_splats(rng, 20, degree=2)
    deformed = cage.vertices * np.array([1.3, 0.8, 1.0]) + 0.1 * np.sin(3.0 * cage.vertices[:, [2, 0, 1]])
    out, report = deform(splats, cage, deformed, device=device)
    f_ref, j_ref = green_map_ref(splats.means, cage.vertices, cage.faces, deformed)
    np.testing.assert_allclose(out.means, f_ref, atol=2e-6)
    cov_ref = j_ref @ splats.covariances() @ np.transpose(j_ref, (0, 2, 1))
    np.testing.assert_allclose(out.covariances(), cov_ref, atol=2e-5 * np.abs(cov_ref).max())
    np.testing.assert_allclose(out.sh, rotate_sh_ref(splats.sh, polar_rotation_ref(j_ref)), atol=5e-5)
    assert report.coordinates == "dense" and "guard off" in report.summary()


def test_needle_guard_bounds_anisotropy_growth_and_keeps_volume(device, rng):
    """MVC reproduces affine maps, so stretching the cage ×3 along x gives J = diag(3, 1, 1) exactly."""
    cage = make_cage("sphere")
    splats = _random_splats(rng, 20)
    splats.log_scales[:10] = np.log(0.02)  # isotropic: rest ratio 1
    deformed = cage.vertices * np.array([3.0, 1.0, 1.0])
    free, free_report = deform(splats, cage, deformed, kind="mvc", device=device)
    guarded, report = deform(splats, cage, deformed, kind="mvc", max_anisotropy=1.5, device=device)
    assert free_report.num_anisotropy_clamped == 0
    rest_ratio = splats.scales.max(axis=1) / splats.scales.min(axis=1)
    free_ratio = free.scales.max(axis=1) / free.scales.min(axis=1)
    ratio = guarded.scales.max(axis=1) / guarded.scales.min(axis=1)
    touched = free_ratio > 1.5 * rest_ratio * (1 + 1e-6)
    assert report.num_anisotropy_clamped == int(touched.sum()) and touched[:10].all()
    np.testing.assert_allclose(ratio[touched], 1.5 * rest_ratio[touched], rtol=1e-5)
    np.testing.assert_allclose(guarded.log_scales[~touched], free.log_scales[~touched], atol=1e-6)
    np.testing.assert_allclose(guarded.log_scales.sum(axis=1), free.log_scales.sum(axis=1), atol=1e-5)
    np.testing.assert_allclose(np.abs(np.einsum("ni,ni->n", guarded.quats, free.quats)), 1.0, atol=1e-6)
    assert f"{report.num_anisotropy_clamped} clamped" in report.summary()


def test_deform_outside_policies(device, rng):
    cage = make_cage("sphere")
    splats = _random_splats(rng, 12)
    splats.means[[2, 7]] = [[1.5, 0.0, 0.0], [0.0, 0.0, -2.0]]
    with pytest.raises(CageError, match="2 point.* outside"):
        deform(splats, cage, cage.vertices * 1.1, outside="error", device=device)
    default, report = deform(splats, cage, cage.vertices + 0.5, device=device)  # a few strays: rigid
    assert report.binding.policy == "rigid" and report.binding.num_rigid == 2
    np.testing.assert_allclose(
        report.binding.outside_fraction, splats.opacities[[2, 7]].sum() / splats.opacities.sum(), rtol=1e-6
    )
    np.testing.assert_allclose(default.means, splats.means + 0.5, atol=5e-6)
    dropped, report = deform(splats, cage, cage.vertices * 1.1, outside="drop", device=device)
    assert len(dropped) == 10 and report.binding.num_dropped == 2
    np.testing.assert_array_equal(dropped.extra["tag"], np.delete(np.arange(12), [2, 7]))
    np.testing.assert_allclose(dropped.means, 1.1 * np.delete(splats.means, [2, 7], axis=0), atol=5e-6)
    rigid, report = deform(splats, cage, cage.vertices + 0.5, outside="rigid", device=device)
    assert len(rigid) == 12 and report.binding.num_rigid == 2
    np.testing.assert_allclose(rigid.means, splats.means + 0.5, atol=5e-6)
    np.testing.assert_allclose(rigid.sh, splats.sh, atol=5e-6)


def test_deform_with_a_rig_matches_deform(device, rng):
    """One CageRig reused for several deformed cages (animation frames) gives deform()'s results."""
    cage = make_cage("sphere")
    splats = _random_splats(rng, 15, degree=2)
    splats.means[3] = [0.0, 1.4, 0.0]
    rig = CageRig(splats, cage, outside="drop", coordinates="recompute", device=device)
    for scale in (1.2, 0.7):
        deformed = cage.vertices * np.array([scale, 1.0, 1.0 / scale])
        frame, report, _ = rig.deform(deformed)
        expected, _ = deform(splats, cage, deformed, outside="drop", device=device)
        assert len(frame) == 14 and report.binding.num_dropped == 1 and report.coordinates == "recompute"
        np.testing.assert_allclose(frame.means, expected.means, atol=1e-6)
        np.testing.assert_allclose(
            frame.covariances(), expected.covariances(), atol=1e-5 * np.abs(expected.covariances()).max()
        )  # recompute vs dense
        np.testing.assert_allclose(frame.sh, expected.sh, atol=1e-6)
    with pytest.raises(CageError, match="shape"):
        rig.deform(cage.vertices[:-1])


@pytest.mark.parametrize("count", [0, 1])
def test_deform_zero_and_one_splat(device, rng, count):
    cage = make_cage("sphere")
    splats = _random_splats(rng, count, degree=1)
    out, report = deform(splats, cage, cage.vertices * 2.0, max_anisotropy=2.0, device=device)
    assert len(out) == count and out.sh_degree == 1 and report.binding.num_points == count
    np.testing.assert_allclose(out.means, 2.0 * splats.means, atol=5e-6)
    empty, _ = deform(GaussianSplats.empty(2), cage, cage.vertices, device=device)
    assert len(empty) == 0 and empty.sh_degree == 2


def test_deform_rejects_bad_arguments(rng):
    cage = make_cage("sphere")
    splats = _random_splats(rng, 4)
    with pytest.raises(CageError, match=r"shape \(42, 3\)"):
        deform(splats, cage, cage.vertices[:-1], device="cpu")
    with pytest.raises(SplatDataError, match="max_anisotropy"):
        deform(splats, cage, cage.vertices, max_anisotropy=0.5, device="cpu")
    bad = _random_splats(rng, 4)
    bad.quats[0] = [2.0, 0.0, 0.0, 0.0]
    with pytest.raises(SplatDataError, match="unit length"):
        deform(bad, cage, cage.vertices, device="cpu")


def test_rigidly_rotated_cage_renders_like_a_rotated_camera():
    """End to end: rotate the cage rigidly, render from the camera rotated with it: the image is unchanged.

    View-dependent colour (SH degree 3) only matches if the deformer rotated the SH bands; the same render with
    the unrotated SH differs, which shows the check is not vacuous.
    """
    import dataclasses

    from warpcage import Camera, GaussianSplats, render
    from warpcage.rotation import normalize_quats_wxyz

    rng = np.random.default_rng(11)
    n = 400
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    means = directions * rng.uniform(0.2, 0.8, (n, 1))
    sh = rng.normal(0.0, 0.35, (n, 16, 3))
    sh[:, 0] = rng.normal(0.0, 0.5, (n, 3))
    splats = GaussianSplats(
        means,
        normalize_quats_wxyz(rng.normal(size=(n, 4))),
        np.log(rng.uniform(0.05, 0.12, (n, 3))),
        rng.normal(1.0, 0.5, n),
        sh,
    )
    cage = icosphere_cage(subdivisions=2, radius=1.2)

    angle = np.radians(50.0)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    translation = np.array([0.3, -0.2, 0.1])
    moved, _ = deform(splats, cage, cage.vertices @ rotation.T + translation)

    camera = Camera.look_at([0.4, 0.3, -3.5], [0, 0, 0], [0, 1, 0], 48, 40, 45.0)
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = rotation, translation
    moved_camera = Camera(
        48, 40, camera.fx, camera.fy, camera.cx, camera.cy, camera.world_to_camera @ np.linalg.inv(rigid)
    )

    reference = render(splats, camera)
    image = render(moved, moved_camera)
    np.testing.assert_allclose(image.alpha, reference.alpha, atol=2e-4)
    np.testing.assert_allclose(image.rgb, reference.rgb, atol=2e-3)
    unrotated = render(dataclasses.replace(moved, sh=splats.sh.copy()), moved_camera)
    assert np.abs(unrotated.rgb - reference.rgb).max() > 0.05


@pytest.mark.parametrize("coordinates", ["dense", "recompute"])
def test_static_policy_keeps_the_rest_of_the_scene_bit_for_bit(rng, coordinates):
    """A cage around part of a scene: with outside="static" every splat outside comes back exactly as it was
    (means, rotations, scales, opacities, SH), splats deep inside follow the cage, the band blends between."""
    cage = make_cage("cube")  # |x| < 0.5
    splats = _random_splats(rng, 300, degree=3, cage_name="cube")
    splats = GaussianSplats(
        np.concatenate([splats.means * 2.0]),  # half of them now lie outside the cube
        splats.quats,
        splats.log_scales,
        splats.opacity_logits,
        splats.sh,
        splats.extra,
    )
    bent = cage.vertices * np.array([1.3, 0.8, 1.0]) + 0.1 * np.sin(3.0 * cage.vertices[:, [1, 2, 0]])
    rig = CageRig(splats, cage, outside="static", band=0.3, coordinates=coordinates, device="cpu")
    out, report, _ = rig.deform(bent)
    binding = report.binding
    static = binding.static_index
    assert binding.policy == "static" and 50 < len(static) < 300 and binding.num_band > 0
    assert len(out) == len(splats)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(out, name)[static], getattr(splats, name)[static], err_msg=name)
    np.testing.assert_array_equal(out.extra["tag"], splats.extra["tag"])
    moved = np.linalg.norm(out.means - splats.means, axis=1)
    deep = np.max(np.abs(splats.means), axis=1) < 0.3
    assert deep.any() and np.all(moved[deep] > 1e-4)
    # the rest cage gives back every splat
    same, _, _ = rig.deform(cage.vertices)
    np.testing.assert_allclose(same.means, splats.means, atol=2e-6)
    np.testing.assert_array_equal(same.means[static], splats.means[static])
