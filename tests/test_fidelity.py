"""Data fidelity of deformation (issue 10): identity and similarity maps give splats back exactly, flat ones
included; the exact factorisation of M = J·R·S; needles are anisotropy the map created and the needle guard
clamps only that; a cage that leaves most of the opacity outside is an error naming its file; a tangled
deformed cage is one warning line naming its file.

The real capture is ``flower_tile.ply`` (6,831 splats, smallest scale ~1e-10, quaternions not normalised in the
file), bound to a box cage.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import trimesh
from conftest import shared_file
from hypothesis import given, settings
from hypothesis import strategies as st
from ref_cage import icosphere_cage, interior_points, make_cage, random_rotation

from warpcage import Camera
from warpcage.animation import Animation
from warpcage.cage import Cage
from warpcage.coordinates import MAX_OUTSIDE_FRACTION, CageMap
from warpcage.deformation import NEEDLE_GROWTH, clamp_anisotropy, needle_mask
from warpcage.errors import CageError, SplatDataError, WarpcageWarning
from warpcage.optimize import Deformer, count_needle_splats
from warpcage.rendering import render
from warpcage.rig import CageRig, deform
from warpcage.rotation import normalize_quats_wxyz, quat_wxyz_to_matrix
from warpcage.splats import MIN_MAPPED_SCALE, GaussianSplats, factor_linear_maps


# ---------------------------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def flower():
    """The flower tile and a box cage 20 % larger than its centres' bounding box."""
    from warpcage.scene_io import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        splats = load_scene(shared_file("flower_tile.ply"))
    lo, hi = splats.bounds()
    box = trimesh.creation.box(extents=(hi - lo) * 1.2 + 2e-3)
    box.apply_translation((lo + hi) / 2)
    cage = Cage(box.vertices, box.faces, source_path="flower_cage.obj")
    return splats, cage


def assert_same_splats(out: GaussianSplats, rest: GaussianSplats, *, scale_rtol: float = 1e-4) -> None:
    """The issue's identity criterion: means, rotations (up to sign), opacities and SH within float32
    round-off, every scale within ``scale_rtol`` relative."""
    extent = float(np.abs(rest.means).max())
    np.testing.assert_allclose(out.means, rest.means, atol=2e-6 * max(extent, 1.0))
    np.testing.assert_allclose(np.abs(np.einsum("ni,ni->n", out.quats.astype(np.float64), rest.quats)), 1.0, atol=2e-6)
    np.testing.assert_array_equal(out.opacity_logits, rest.opacity_logits)
    np.testing.assert_allclose(out.sh, rest.sh, atol=2e-6 * max(float(np.abs(rest.sh).max()), 1.0))
    np.testing.assert_allclose(out.scales.astype(np.float64) / rest.scales, 1.0, rtol=0, atol=scale_rtol)


def covariance_error(quats, log_scales, jacobians, rest_quats, rest_log_scales) -> np.ndarray:
    """Per splat: largest |Σ̂ − Σ'| entry over the largest |Σ'| entry, Σ' = M Mᵀ in float64."""
    m = jacobians @ quat_wxyz_to_matrix(rest_quats) * np.exp(rest_log_scales)[:, None, :]
    exact = m @ np.transpose(m, (0, 2, 1))
    r = quat_wxyz_to_matrix(quats)
    got = np.einsum("nij,nj,nkj->nik", r, np.exp(2.0 * log_scales), r)
    return np.abs(got - exact).max(axis=(1, 2)) / np.abs(exact).max(axis=(1, 2))


# ---------------------------------------------------------------------------------------------- identity
@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_identity_deformation_of_the_flower_tile_is_lossless(flower, kind):
    splats, cage = flower
    assert splats.scales.min() < 1e-7  # the very flat splats the issue is about are there
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an identity map is not tangled: no warning
        out, report = deform(splats, cage, cage.vertices, kind=kind, max_anisotropy=1.0, device="cpu")
    assert_same_splats(out, splats)
    np.testing.assert_array_equal(out.extra.get("nx", np.zeros(0)), splats.extra.get("nx", np.zeros(0)))
    assert report.num_needles == 0 and report.num_anisotropy_clamped == 0 and report.num_inverted == 0
    assert count_needle_splats(splats, out) == 0
    assert out.opacity_logits is not splats.opacity_logits  # the result never aliases the input


def test_the_eigen_route_would_lose_the_flat_splats(flower):
    """Guards the test above from being vacuous: Σ in float32 and an eigen-decomposition lose the flat axes."""
    splats, _ = flower
    lossy = GaussianSplats.from_covariances(
        splats.means, splats.covariances().astype(np.float32), splats.opacity_logits, splats.sh
    )
    error = np.abs(np.sort(lossy.scales, axis=1) / np.sort(splats.scales, axis=1) - 1.0)
    assert (error > 1e-4).sum() > 100


def test_deformer_animation_and_usd_paths_are_lossless_at_rest(flower):
    splats, cage = flower
    camera = Camera.framing(splats.means, up=(0, 0, 1), width=24, height=24, fov_y_degrees=45.0)
    target = render(splats, camera).alpha
    deformer = Deformer(CageRig(splats, cage, device="cpu"), camera, target, control="vertices", max_anisotropy=1.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = deformer.run(0, progress=False)
    assert_same_splats(result.splats, splats)
    m = result.metrics
    assert m["needle_splats"] == 0 and m["needle_guard_clamped"] == 0 and m["inverted_splats"] == 0
    assert m["outside_fraction"] == 0.0

    animation = Animation(CageRig(splats, cage, device="cpu"))
    animation.add_key(0)
    animation.add_key(8, cage.vertices.copy())
    assert_same_splats(animation.splats_at(3.0), splats)


def test_similarity_gives_exactly_rotated_and_scaled_splats(flower):
    """A similarity (rotation, uniform scale, translation) keeps every axis, flat ones too, and the guard
    leaves flat discs scaled isotropically alone."""
    splats, cage = flower
    rotation = random_rotation(np.random.default_rng(3))
    scale, shift = 1.7, np.array([0.3, -1.0, 2.0])
    moved = scale * cage.vertices @ rotation.T + shift
    out, report = deform(splats, cage, moved, max_anisotropy=1.0, device="cpu")
    np.testing.assert_allclose(out.means, scale * splats.means.astype(np.float64) @ rotation.T + shift, atol=3e-5)
    np.testing.assert_allclose(out.scales / splats.scales, scale, rtol=1e-4)
    np.testing.assert_allclose(out.rotations(), rotation @ splats.rotations(), atol=3e-6)
    assert report.num_anisotropy_clamped == 0 and report.num_needles == 0


# ---------------------------------------------------------------------------------------------- needles
def test_one_axis_stretch_counts_needles_and_the_guard_clamps_growth_only(flower):
    """MVC reproduces affine maps: stretching the box ×4 along x gives J = diag(4, 1, 1) at every splat."""
    splats, cage = flower
    stretch = np.array([4.0, 1.0, 1.0])
    free, free_report = deform(splats, cage, cage.vertices * stretch, kind="mvc", device="cpu")
    # float64 reference: singular values of diag(4, 1, 1)·R·S
    m = stretch[None, :, None] * splats.rotations() * splats.scales.astype(np.float64)[:, None, :]
    expected = np.linalg.svd(m, compute_uv=False)
    np.testing.assert_allclose(np.sort(free.scales, axis=1)[:, ::-1], expected, rtol=1e-4)
    growth = (expected[:, 0] / expected[:, 2]) / (splats.scales.max(axis=1) / splats.scales.min(axis=1))

    # needles: the ratio grew more than NEEDLE_GROWTH; discs stretched along their normal or in a round
    # direction do not count, whatever their flatness at rest
    needles = needle_mask(splats.log_scales, free.log_scales)
    assert free_report.num_needles == needles.sum() == count_needle_splats(splats, free)
    assert np.all(needles[growth > NEEDLE_GROWTH * 1.001]) and not np.any(needles[growth < NEEDLE_GROWTH * 0.999])
    assert 0 < needles.sum() < len(splats)
    flat = splats.scales.max(axis=1) / splats.scales.min(axis=1) > 1e4
    assert (flat & ~needles).sum() > 100  # flat at rest is not a needle

    guard = 2.0
    guarded, report = deform(splats, cage, cage.vertices * stretch, kind="mvc", max_anisotropy=guard, device="cpu")
    clamped = (
        free.log_scales.max(axis=1) - free.log_scales.min(axis=1)
        > splats.log_scales.max(axis=1) - splats.log_scales.min(axis=1) + math.log(guard) + 1e-5
    )
    assert report.num_anisotropy_clamped == clamped.sum() > 0 and report.num_needles == 0
    assert np.all(clamped[growth > guard * 1.001]) and not np.any(clamped[growth < guard * 0.999])
    # untouched splats are exactly the free result; clamped ones keep rotation and volume …
    np.testing.assert_array_equal(guarded.log_scales[~clamped], free.log_scales[~clamped])
    np.testing.assert_array_equal(guarded.quats, free.quats)
    np.testing.assert_allclose(guarded.log_scales.sum(axis=1), free.log_scales.sum(axis=1), atol=2e-5)
    # … and end exactly at the allowed growth
    spread = lambda ls: ls.max(axis=1).astype(np.float64) - ls.min(axis=1)  # noqa: E731
    np.testing.assert_allclose(
        spread(guarded.log_scales[clamped]), spread(splats.log_scales[clamped]) + math.log(guard), atol=2e-5
    )
    # every axis between its free value and its rest shape at the deformed volume: never below the rest shape
    # along an axis the map stretched
    rest = splats.log_scales.astype(np.float64)
    reference = rest + ((free.log_scales.sum(axis=1) - rest.sum(axis=1)) / 3.0)[:, None]
    low = np.minimum(free.log_scales, reference) - 2e-5
    high = np.maximum(free.log_scales, reference) + 2e-5
    assert np.all((guarded.log_scales >= low) & (guarded.log_scales <= high))


def test_clamp_anisotropy_properties():
    rng = np.random.default_rng(7)
    rest = np.log(rng.uniform(1e-3, 1.0, (200, 3)))
    rest[:50, 2] = np.log(1e-9)  # flat discs
    # identity and isotropic scaling never clamp, whatever the bound
    for new in (rest, rest + 0.7):
        out, clamped = clamp_anisotropy(new, rest, 1.0)
        assert not clamped.any()
        np.testing.assert_array_equal(out, new)
    new = rest + rng.normal(0.0, 1.5, rest.shape)
    out, clamped = clamp_anisotropy(new, rest, 1.2)
    spread = lambda ls: ls.max(axis=1) - ls.min(axis=1)  # noqa: E731
    assert np.all(spread(out) <= spread(rest) + math.log(1.2) + 1e-9)
    np.testing.assert_allclose(out.sum(axis=1), new.sum(axis=1), atol=1e-12)
    np.testing.assert_array_equal(out[~clamped], new[~clamped])
    with pytest.raises(SplatDataError, match="max_anisotropy"):
        clamp_anisotropy(new, rest, 0.5)
    with pytest.raises(SplatDataError, match="shape"):
        needle_mask(rest, rest[:3])


# ---------------------------------------------------------------------------------------------- factorisation
def test_factor_linear_maps_special_cases():
    rng = np.random.default_rng(2)
    quats = normalize_quats_wxyz(rng.normal(size=(6, 4)))
    log_scales = np.log(np.array([[0.1, 0.05, 1e-10]] * 6))
    jac = np.zeros((6, 3, 3))
    jac[1] = np.diag([1.0, 1.0, 0.0])  # rank 2: a flattening
    jac[2] = np.outer([1.0, 2.0, 0.5], [0.3, -1.0, 0.2])  # rank 1
    jac[3] = np.diag([1.0, 1.0, -1.0])  # a mirror: inverted
    jac[4] = random_rotation(rng) * 2.5
    jac[5] = np.eye(3)
    q, ls, inverted = factor_linear_maps(2.0 * quats, log_scales, jac)  # any quaternion norm
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(ls))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(quat_wxyz_to_matrix(q)), 1.0, atol=1e-12)
    np.testing.assert_array_equal(inverted, [False, False, False, True, False, False])
    # J = 0 collapses every axis and keeps the rest rotation
    np.testing.assert_allclose(np.exp(ls[0]), MIN_MAPPED_SCALE, rtol=1e-12)
    np.testing.assert_allclose(q[0], quats[0], atol=1e-12)
    # every other case reproduces Σ' = M Mᵀ; identity and similarity keep the axes
    assert covariance_error(q[1:], ls[1:], jac[1:], quats[1:], log_scales[1:]).max() < 1e-12
    np.testing.assert_allclose(ls[5], log_scales[5], atol=1e-14)
    np.testing.assert_allclose(q[5], quats[5], atol=1e-14)
    np.testing.assert_allclose(ls[4], log_scales[4] + np.log(2.5), atol=1e-12)
    assert np.sum(np.exp(ls[2]) > 1e-20) == 1 and np.sum(np.exp(ls[1]) > 1e-20) == 2
    empty = factor_linear_maps(np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    assert [a.shape for a in empty] == [(0, 4), (0, 3), (0,)]
    with pytest.raises(SplatDataError, match="jacobians"):
        factor_linear_maps(quats, log_scales, jac[:, :2])
    with pytest.raises(SplatDataError, match="non-finite"):
        factor_linear_maps(quats, log_scales, np.full((6, 3, 3), np.nan))
    with pytest.raises(SplatDataError, match="zero"):
        factor_linear_maps(np.zeros((6, 4)), log_scales, jac)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), flatness=st.floats(0.0, 8.0), shear=st.floats(0.0, 3.0))
def test_factor_linear_maps_matches_the_singular_values(seed, flatness, shear):
    """Random maps: the scales are the singular values of M = J·R·S (LAPACK, float64, accurate for anisotropy
    up to ~1e8) to 2e-5 relative, the rotation is proper and Σ' = M Mᵀ is reproduced."""
    rng = np.random.default_rng(seed)
    count = 64
    quats = normalize_quats_wxyz(rng.normal(size=(count, 4)))
    log_scales = rng.uniform(-3.0, 0.0, (count, 3))
    log_scales[:, 2] -= flatness * math.log(10.0)
    jac = np.eye(3) + shear * rng.normal(size=(count, 3, 3))
    q, ls, inverted = factor_linear_maps(quats, log_scales, jac)
    m = jac @ quat_wxyz_to_matrix(quats) * np.exp(log_scales)[:, None, :]
    singular = np.linalg.svd(m, compute_uv=False)
    well_posed = singular[:, 2] > 1e-8 * singular[:, 0]  # LAPACK's own accuracy limit
    np.testing.assert_allclose(np.sort(np.exp(ls), axis=1)[:, ::-1][well_posed], singular[well_posed], rtol=2e-5)
    np.testing.assert_allclose(np.linalg.det(quat_wxyz_to_matrix(q)), 1.0, atol=1e-9)
    np.testing.assert_array_equal(inverted, np.linalg.det(jac) < 0)
    assert covariance_error(q, ls, jac, quats, log_scales).max() < 5e-5
    assert np.all(np.einsum("ni,ni->n", q, quats) >= 0.0)  # the rest quaternion's hemisphere


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), flatness=st.floats(0.0, 14.0), noise=st.floats(0.0, 5e-6))
def test_near_identity_maps_keep_every_axis(seed, flatness, noise):
    """J = I + float32-level noise (what a cage map gives for its rest cage) returns the rest splats: scales to
    1e-4 relative however flat (down to 1e-14 of the largest), rotations to round-off."""
    rng = np.random.default_rng(seed)
    count = 64
    quats = normalize_quats_wxyz(rng.normal(size=(count, 4)))
    log_scales = rng.uniform(-4.0, 0.0, (count, 3))
    log_scales[: count // 2, 2] = log_scales[: count // 2, 0]  # some exactly equal pairs
    log_scales[count // 2 :, 1] -= flatness * math.log(10.0)
    jac = np.eye(3) + rng.uniform(-noise, noise, (count, 3, 3))
    q, ls, _ = factor_linear_maps(quats, log_scales, jac)
    np.testing.assert_allclose(np.exp(ls - log_scales), 1.0, rtol=0, atol=1e-4)
    np.testing.assert_allclose(np.einsum("ni,ni->n", q, quats), 1.0, atol=2e-9 + 0.1 * noise)


# ---------------------------------------------------------------------------------------------- binding
def _sphere_splats(rng, count: int, opacity_logit: float = 2.0) -> GaussianSplats:
    return GaussianSplats(
        interior_points("sphere", count, rng),
        normalize_quats_wxyz(rng.normal(size=(count, 4))),
        np.log(rng.uniform(0.01, 0.03, (count, 3))),
        np.full(count, opacity_logit),
        np.zeros((count, 1, 3)),
    )


def test_a_cage_that_leaves_most_of_the_opacity_outside_is_an_error_naming_it(rng):
    cage = make_cage("sphere")
    cage = Cage(cage.vertices, cage.faces, source_path="wrong_cage.obj")
    splats = _sphere_splats(rng, 40)
    far = cage.with_vertices(cage.vertices + [2.5, 0.0, 0.0])  # a cage of another place: ~all outside
    with pytest.raises(
        CageError,
        match=r"^wrong_cage\.obj: \d+% of the splats \(opacity-weighted\) lie outside "
        r"the cage .*pass outside='rigid', 'drop' or 'static'",
    ) as caught:
        deform(splats, far, far.vertices, device="cpu")
    assert "\n" not in str(caught.value) and caught.value.path == "wrong_cage.obj"
    for policy in ("rigid", "drop"):  # an explicit policy deforms them anyway
        out, report = deform(splats, far, far.vertices + 0.1, outside=policy, device="cpu")
        assert report.binding.outside_fraction > MAX_OUTSIDE_FRACTION and report.binding.policy == policy
    with pytest.raises(CageError, match="^wrong_cage.obj: "):
        deform(splats, far, far.vertices, outside="error", device="cpu")
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 16, 16, 45.0)
    target = np.ones((16, 16), np.float32)
    with pytest.raises(CageError, match="^wrong_cage.obj: .*opacity-weighted"):
        CageRig(splats, far, device="cpu")  # the one binding every Deformer and Animation uses
    Deformer(CageRig(splats, far, outside="rigid", device="cpu"), camera, target)  # explicit: allowed

    # weighted by opacity: 60 % of the splats outside but nearly transparent is fine, 40 % opaque is not
    outside = np.arange(40) < 24
    haze = GaussianSplats(
        np.where(outside[:, None], splats.means + [2.5, 0, 0], splats.means),
        splats.quats,
        splats.log_scales,
        np.where(outside, -8.0, 2.0),
        splats.sh,
    )
    _, report = deform(haze, cage, cage.vertices, device="cpu")
    assert report.binding.num_outside == 24 and report.binding.outside_fraction < 0.01
    opaque = np.arange(40) < 16
    heavy = GaussianSplats(
        np.where(opaque[:, None], splats.means + [2.5, 0, 0], splats.means),
        splats.quats,
        splats.log_scales,
        np.where(opaque, 4.0, -3.0),
        splats.sh,
    )
    with pytest.raises(CageError, match=r"^wrong_cage\.obj: 9\d% of the splats"):
        deform(heavy, cage, cage.vertices, device="cpu")
    # without weights a CageMap counts points; weights are checked
    with pytest.raises(CageError, match="of the points lie outside"):
        CageMap(heavy.means[:30] + [2.5, 0, 0], cage)
    for bad in (np.ones(3), -np.ones(40), np.full(40, np.nan)):
        with pytest.raises(SplatDataError, match="weights"):
            CageMap(heavy.means, cage, weights=bad)


def test_a_malformed_cage_names_its_file(rng):
    cage = make_cage("sphere")
    broken = Cage(cage.vertices, cage.faces[:-1], source_path="open_cage.obj")  # one face missing: open
    with pytest.raises(CageError, match=r"^open_cage\.obj: cage is not closed"):
        deform(_sphere_splats(rng, 5), broken, broken.vertices, device="cpu")


# ---------------------------------------------------------------------------------------------- tangle
def _caught(call):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = call()
    return result, [w for w in caught if issubclass(w.category, WarpcageWarning)]


def test_a_tangled_deformed_cage_warns_once_naming_the_cage(rng):
    cage = icosphere_cage(subdivisions=1, radius=1.0)
    cage = Cage(cage.vertices, cage.faces, source_path="my_cage.obj")
    splats = _sphere_splats(rng, 30)
    _, caught = _caught(lambda: deform(splats, cage, cage.vertices * 1.3, device="cpu"))
    assert caught == []
    poked = cage.vertices.copy()
    poked[0] = -1.8 * poked[0]  # one vertex pushed through the far side
    _, caught = _caught(lambda: deform(splats, cage, poked, device="cpu"))
    assert len(caught) == 1
    message = str(caught[0].message)
    assert message.startswith("my_cage.obj: the deformed cage is tangled: ") and "self-intersecting" in message
    assert "\n" not in message and caught[0].filename == __file__  # stacklevel points at the caller
    # a mirrored cage turns inside out and inverts every splat; the splats are still mirrored exactly
    mirror = np.array([-1.0, 1.0, 1.0])
    out, caught = _caught(lambda: deform(splats, cage, cage.vertices * mirror, kind="mvc", device="cpu"))
    assert len(caught) == 1 and "inside out" in str(caught[0].message)
    assert f"{len(splats)} of {len(splats)} splat(s) inverted" in str(caught[0].message)
    out_splats, report = out
    assert report.num_inverted == len(splats)
    j = np.diag(mirror)
    np.testing.assert_allclose(out_splats.covariances(), j @ splats.covariances() @ j, atol=1e-9)
    np.testing.assert_allclose(out_splats.scales, splats.scales, rtol=1e-5)


def test_deformer_run_warns_on_a_tangled_result(rng):
    cage = icosphere_cage(subdivisions=1, radius=1.0)
    cage = Cage(cage.vertices, cage.faces, source_path="opt_cage.obj")
    splats = _sphere_splats(rng, 30)
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 16, 16, 45.0)
    target = render(splats, camera).alpha
    deformer = Deformer(CageRig(splats, cage, device="cpu"), camera, target, control="vertices")
    poked = cage.vertices.copy()
    poked[0] = -1.8 * poked[0]
    deformer.start_from(poked)
    result, caught = _caught(lambda: deformer.run(0, progress=False))
    assert len(caught) == 1 and str(caught[0].message).startswith("opt_cage.obj: the deformed cage is tangled")
    assert result.metrics["cage_self_intersections"] > 0


def test_usd_ancestor_transforms_keep_flat_splats(flower):
    """A non-uniform ancestor scale and its inverse (USD xforms) give the flower tile back, flat splats and all."""
    from warpcage.usd_io.transform import transform_splats

    splats, _ = flower
    shear = np.array([[2.0, 0.3, 0.0, 0.1], [0.0, 1.0, 0.0, -0.2], [0.0, 0.0, 0.5, 0.3], [0.0, 0.0, 0.0, 1.0]])
    there = transform_splats(splats, shear)
    back = transform_splats(there, np.linalg.inv(shear))
    # splats with two equal axes may come back turned about their symmetry axis: compare shapes, not quaternions
    np.testing.assert_allclose(np.sort(back.scales, axis=1) / np.sort(splats.scales, axis=1), 1.0, rtol=0, atol=1e-4)
    sigma, sigma_back = splats.covariances(), back.covariances()
    scale2 = np.max(splats.scales.astype(np.float64), axis=1) ** 2
    assert float(np.max(np.abs(sigma_back - sigma).max(axis=(1, 2)) / scale2)) < 5e-5  # Jacobi tolerance 2e-5
    assert float(there.scales.min()) > 0.2 * float(splats.scales.min())  # not driven to a floor on the way
