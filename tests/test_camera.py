"""Camera: OpenCV convention, look_at, orbit, JSON round trip, projection of known points, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from warpcage import Camera, CameraError


def test_look_at_projects_target_to_centre_and_up_to_top():
    cam = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 64, 48, 60.0)
    uv, depth = cam.project(np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-12)
    np.testing.assert_allclose(depth, 5.0, atol=1e-12)
    assert uv[1, 1] < 24.0  # world up appears towards the top of the image (smaller v)
    # camera looks along +z from z=-5 with y up: world +x is on the image's left (-u) in a right-handed frame
    assert uv[2, 0] < 32.0
    f = 24.0 / math.tan(math.radians(30.0))
    np.testing.assert_allclose([cam.fx, cam.fy], [f, f])
    np.testing.assert_allclose(uv[1, 1], 24.0 - f * 1.0 / 5.0, atol=1e-9)
    np.testing.assert_allclose(cam.position, [0, 0, -5], atol=1e-12)
    np.testing.assert_allclose(cam.fov_y_degrees, 60.0)


def test_projection_matches_intrinsics(rng):
    cam = Camera(100, 80, 90.0, 95.0, 51.0, 39.5, np.eye(4))
    pts = rng.uniform(-1, 1, size=(10, 3)) + [0, 0, 4]
    uv, z = cam.project(pts)
    hom = (cam.intrinsics @ pts.T).T
    np.testing.assert_allclose(uv, hom[:, :2] / hom[:, 2:], rtol=1e-12)
    np.testing.assert_allclose(z, pts[:, 2])
    uv, _ = cam.project(np.array([[0.0, 0.0, -1.0]]))
    assert np.isnan(uv).all()


def test_orbit_cameras_look_at_target():
    cams = Camera.orbit(6, [1, 2, 3], 10.0, [0, 0, 1], 32, 32, 40.0, elevation_degrees=20.0)
    assert len(cams) == 6
    for cam in cams:
        uv, z = cam.project(np.array([[1.0, 2.0, 3.0]]))
        np.testing.assert_allclose(uv[0], [16.0, 16.0], atol=1e-9)
        np.testing.assert_allclose(z[0], 10.0, atol=1e-9)
        np.testing.assert_allclose(cam.position[2] - 3.0, 10.0 * math.sin(math.radians(20.0)), atol=1e-9)
    with pytest.raises(CameraError):
        Camera.orbit(0, [0, 0, 0], 1.0, [0, 0, 1], 8, 8, 40.0)


def test_json_roundtrip(tmp_path):
    cam = Camera.look_at([3, -2, 1], [0, 0.5, 0], [0, 0, 1], 120, 90, 45.0)
    path = tmp_path / "cam.json"
    cam.to_json(path)
    data = json.loads(path.read_text())
    assert set(data) == {"width", "height", "fx", "fy", "cx", "cy", "world_to_camera"}
    assert len(data["world_to_camera"]) == 4 and len(data["world_to_camera"][0]) == 4
    back = Camera.from_json(path)
    np.testing.assert_array_equal(back.world_to_camera, cam.world_to_camera)
    assert (back.width, back.height, back.fx, back.fy, back.cx, back.cy) == (
        cam.width,
        cam.height,
        cam.fx,
        cam.fy,
        cam.cx,
        cam.cy,
    )


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        ("[]", "must be an object"),
        ('{"width": 10}', "missing key"),
        (
            '{"width": 0, "height": 5, "fx": 1, "fy": 1, "cx": 0, "cy": 0, '
            '"world_to_camera": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "width must be a positive integer",
        ),
        (
            '{"width": 4, "height": 5, "fx": -1, "fy": 1, "cx": 0, "cy": 0, '
            '"world_to_camera": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "focal lengths",
        ),
        ('{"width": 4, "height": 5, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "world_to_camera": [[1,0,0],[0,1,0]]}', "4x4"),
        (
            '{"width": 4, "height": 5, "fx": 1, "fy": 1, "cx": 0, "cy": 0, '
            '"world_to_camera": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "rotation",
        ),
    ],
)
def test_bad_json_names_file(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(CameraError, match=match) as info:
        Camera.from_json(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        Camera.from_json(tmp_path / "nope.json")


def test_look_at_rejects_degenerate():
    with pytest.raises(CameraError):
        Camera.look_at([0, 0, 1], [0, 0, 0], [0, 0, 1], 8, 8, 40.0)
    with pytest.raises(CameraError):
        Camera.look_at([0, 0, 0], [0, 0, 0], [0, 1, 0], 8, 8, 40.0)


def test_resized_keeps_projection_fraction(rng):
    cam = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 64, 48, 60.0)
    half = cam.resized(32, 24)
    pts = rng.uniform(-1, 1, (5, 3))
    np.testing.assert_allclose(half.project(pts)[0], cam.project(pts)[0] / 2.0, atol=1e-12)
