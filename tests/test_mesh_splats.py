"""Mesh → splats: sampling density, normal alignment, sizes, colours, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warpcage import SplatDataError
from warpcage.mesh_splats import DEFAULT_SPLAT_COLOR, demo_mesh, splats_from_mesh
from warpcage.splats import SH_C0


def test_sphere_splats_lie_on_surface_and_align_with_normals():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    s = splats_from_mesh(sphere.vertices, sphere.faces, n=3000, seed=3)
    assert len(s) == 3000 and s.sh_degree == 0
    s.validate()
    r = np.linalg.norm(s.means, axis=1)
    assert r.max() <= 2.0 + 1e-5 and r.min() > 1.95  # on the faceted sphere
    axis3 = s.rotations()[:, :, 2]  # the flat axis
    radial = s.means / r[:, None]
    assert np.min(np.sum(axis3 * radial, axis=1)) > 0.98  # outward normals, CCW faces
    sc = s.scales
    assert np.allclose(sc[:, 0], sc[:, 1]) and np.all(sc[:, 2] < 0.1 * sc[:, 0])
    expected_sigma = 1.6 * np.sqrt(sphere.area / (np.pi * 3000))
    np.testing.assert_allclose(sc[0, 0], expected_sigma, rtol=1e-5)


def test_stratified_counts_follow_area():
    # two triangles, the second with 3x the area: the split is 1:3 up to one sample
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    s = splats_from_mesh(v, f, n=401, seed=0)
    in_first = np.sum(s.means[:, 2] < 0.5)
    assert abs(in_first - 401 / 4) <= 1


def test_vertex_colors_and_texture_and_default():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2]])
    red = np.array([[255, 0, 0, 255]] * 3, np.uint8)
    s = splats_from_mesh(v, f, n=10, colors=red)
    np.testing.assert_allclose(s.sh[:, 0] * SH_C0 + 0.5, np.tile([1.0, 0.0, 0.0], (10, 1)), atol=1e-6)
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[...] = (0, 255, 0)
    s = splats_from_mesh(v, f, n=10, uv=np.array([[0, 0], [1, 0], [0, 1]], float), texture=tex)
    np.testing.assert_allclose(s.sh[:, 0] * SH_C0 + 0.5, np.tile([0.0, 1.0, 0.0], (10, 1)), atol=1e-6)
    s = splats_from_mesh(v, f, n=5)
    np.testing.assert_allclose(s.sh[:, 0] * SH_C0 + 0.5, np.tile(DEFAULT_SPLAT_COLOR, (5, 1)), atol=1e-6)


def test_same_seed_same_splats():
    v, f, c = demo_mesh()
    a = splats_from_mesh(v, f, n=500, colors=c, seed=7)
    b = splats_from_mesh(v, f, n=500, colors=c, seed=7)
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.quats, b.quats)


@pytest.mark.parametrize(
    "vertices, faces, kwargs",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), {}),
        (np.zeros((3, 3)), np.array([[0, 1, 5]]), {}),
        (np.eye(3), np.array([[0, 1, 2]]), {"n": 0}),
        (np.eye(3), np.array([[0.0, 1.0, 2.0]]), {}),
        (np.eye(3), np.array([[0, 1, 2]]), {"colors": np.zeros((2, 3))}),
        (np.eye(3), np.array([[0, 1, 2]]), {"texture": np.zeros((2, 2, 3))}),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), {}),
    ],
)
def test_bad_meshes_raise(vertices, faces, kwargs):
    with pytest.raises(SplatDataError):
        splats_from_mesh(vertices, faces, **kwargs)


def test_sampled_surface_renders_closed():
    """Splats on a sphere render as a closed surface: full coverage inside the silhouette, none outside."""
    from warpcage import Camera, render

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    s = splats_from_mesh(sphere.vertices, sphere.faces, n=4000, seed=0)
    camera = Camera.look_at([0, 0, -4], [0, 0, 0], [0, 1, 0], 64, 64, 40.0)
    alpha = render(s, camera).alpha
    v, u = np.mgrid[0:64, 0:64] + 0.5
    # the sphere's silhouette radius in pixels: tangent cone from distance 4
    radius_px = camera.fy * np.tan(np.arcsin(1.0 / 4.0))
    r = np.hypot(u - camera.cx, v - camera.cy)
    assert alpha[r < 0.92 * radius_px].min() > 0.99  # no holes
    assert alpha[r > 1.1 * radius_px].max() < 0.05  # nothing outside
