"""GaussianSplats container: validation, activated views, covariances, subset/concatenate, device transfer."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warpcage import GaussianSplats, SplatDataError
from warpcage.rotation import matrix_to_quat_wxyz, normalize_quats_wxyz, quat_wxyz_to_matrix


def random_splats(rng: np.random.Generator, n: int, degree: int = 1) -> GaussianSplats:
    k = (degree + 1) ** 2
    return GaussianSplats(
        rng.normal(size=(n, 3)),
        normalize_quats_wxyz(rng.normal(size=(n, 4))),
        rng.normal(-2.0, 0.5, size=(n, 3)),
        rng.normal(size=n),
        rng.normal(size=(n, k, 3)),
        {"label": rng.normal(size=n)},
    )


def test_shapes_and_views(rng):
    s = random_splats(rng, 7, degree=2)
    assert len(s) == 7 and s.sh_degree == 2 and s.sh.shape == (7, 9, 3)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert getattr(s, name).dtype == np.float32
    np.testing.assert_allclose(s.scales, np.exp(s.log_scales), rtol=1e-6)
    np.testing.assert_allclose(s.opacities, 1 / (1 + np.exp(-s.opacity_logits.astype(np.float64))), rtol=1e-6)
    s.validate()


def test_covariance_matches_rotation_and_scales(rng):
    s = random_splats(rng, 20)
    cov = s.covariances()
    r = quat_wxyz_to_matrix(s.quats)
    for i in range(20):
        ref = r[i] @ np.diag(np.exp(2 * s.log_scales[i].astype(np.float64))) @ r[i].T
        np.testing.assert_allclose(cov[i], ref, rtol=1e-12, atol=1e-14)
    # Σ is symmetric positive definite with eigenvalues = squared scales
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvalsh(cov), axis=1),
        np.sort(np.exp(2 * s.log_scales.astype(np.float64)), axis=1),
        rtol=1e-6,
    )


def test_from_covariances_recovers_rotation_and_scales(rng):
    s = random_splats(rng, 50)
    back = GaussianSplats.from_covariances(s.means, s.covariances(), s.opacity_logits, s.sh, s.extra)
    np.testing.assert_allclose(back.covariances(), s.covariances(), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(back.quats, axis=1), 1.0, atol=1e-6)
    assert back.extra.keys() == s.extra.keys()


@pytest.mark.parametrize(
    "field, value",
    [
        ("means", np.zeros((3, 2))),
        ("quats", np.zeros((3, 3))),
        ("log_scales", np.zeros((4, 3))),
        ("opacity_logits", np.zeros((3, 1))),
        ("sh", np.zeros((3, 5, 3))),
        ("sh", np.zeros((3, 4))),
        ("means", np.array([["a", "b", "c"]] * 3)),
    ],
)
def test_bad_shapes_raise(rng, field, value):
    s = random_splats(rng, 3, degree=0)
    kwargs = dict(means=s.means, quats=s.quats, log_scales=s.log_scales, opacity_logits=s.opacity_logits, sh=s.sh)
    kwargs[field] = value
    with pytest.raises(SplatDataError):
        GaussianSplats(**kwargs)


def test_validate_rejects_nonfinite_and_nonunit(rng):
    s = random_splats(rng, 4)
    s.means[2, 1] = np.nan
    with pytest.raises(SplatDataError, match="means.*index 2"):
        s.validate()
    s = random_splats(rng, 4)
    s.quats[1] *= 2.0
    with pytest.raises(SplatDataError, match="unit length"):
        s.validate()


def test_subset_and_concatenate(rng):
    a = random_splats(rng, 5, degree=0)
    b = random_splats(rng, 3, degree=2)
    joined = GaussianSplats.concatenate([a, b])
    assert len(joined) == 8 and joined.sh_degree == 2
    np.testing.assert_array_equal(joined.sh[:5, 0], a.sh[:, 0])
    np.testing.assert_array_equal(joined.sh[:5, 1:], 0.0)
    np.testing.assert_array_equal(joined.sh[5:], b.sh)
    np.testing.assert_array_equal(joined.extra["label"][5:], b.extra["label"])
    part = joined.subset(np.array([7, 0]))
    np.testing.assert_array_equal(part.means, joined.means[[7, 0]])
    mask = np.zeros(8, bool)
    mask[2] = True
    assert len(joined.subset(mask)) == 1
    assert len(joined.subset(slice(0, 0))) == 0
    with pytest.raises(SplatDataError):
        joined.subset(np.zeros(3, bool))
    assert len(GaussianSplats.concatenate([])) == 0


def test_empty_and_single():
    e = GaussianSplats.empty(3)
    assert len(e) == 0 and e.sh_degree == 3 and e.covariances().shape == (0, 3, 3)
    e.validate()


def test_quaternion_matrix_roundtrip(rng):
    q = normalize_quats_wxyz(rng.normal(size=(100, 4)))
    np.testing.assert_allclose(matrix_to_quat_wxyz(quat_wxyz_to_matrix(q)), q, atol=1e-12)
    with pytest.raises(ValueError):
        normalize_quats_wxyz(np.zeros((1, 4)))


def test_to_device(device, rng):
    s = random_splats(rng, 6, degree=3)
    arrays = s.to_device(device)
    assert len(arrays) == 6 and arrays.sh.shape == (6, 16) and arrays.sh_degree == 3
    assert arrays.means.device == wp.get_device(device)
    np.testing.assert_allclose(arrays.covariances.numpy(), s.covariances(), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(arrays.sh.numpy(), s.sh)
    np.testing.assert_allclose(arrays.opacities.numpy(), s.opacities, rtol=1e-6)
