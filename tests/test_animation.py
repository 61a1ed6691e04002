"""Keyframe animation: interpolation endpoints, volume-keeping Jacobian in-betweens, USD export, keyframe JSON."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

from warpcage import Camera, LimitError, SketchError, WarpcageError, write_png
from warpcage.animation import Animation, Keyframe, load_keyframes, ply_frame_names
from warpcage.cage import Cage
from warpcage.limits import limits_overridden
from warpcage.mesh_splats import splats_from_mesh
from warpcage.rendering import render
from warpcage.rig import CageRig, deform


def rotation_z(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene():
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.6])
    splats = splats_from_mesh(box.vertices, box.faces, n=600, seed=2)
    cage_mesh = trimesh.creation.box(extents=[2.6, 1.6, 1.2])
    cage_mesh = cage_mesh.subdivide()
    return splats, Cage(cage_mesh.vertices, cage_mesh.faces)


def test_interpolation_endpoints_equal_keys(scene):
    splats, cage = scene
    anim = Animation(CageRig(splats, cage))
    key = cage.vertices @ rotation_z(40).T * 1.1 + [0.2, 0, 0]
    anim.add_key(0)
    anim.add_key(10, key)
    for interp in ("linear", "jacobian"):
        np.testing.assert_allclose(anim.cage_at(0, interpolation=interp), cage.vertices, atol=1e-9)
        np.testing.assert_allclose(anim.cage_at(10, interpolation=interp), key, atol=1e-6)
        np.testing.assert_allclose(anim.cage_at(-5, interpolation=interp), cage.vertices, atol=1e-9)  # held
        np.testing.assert_allclose(anim.cage_at(25, interpolation=interp), key, atol=1e-6)
    np.testing.assert_allclose(anim.frames(), np.arange(11.0))


def test_jacobian_inbetweens_keep_volume_where_linear_shrinks(scene):
    splats, cage = scene
    anim = Animation(CageRig(splats, cage))
    anim.add_key(0)
    anim.add_key(1, cage.vertices @ rotation_z(150).T)
    rest_volume = cage.volume()
    linear = Cage(anim.cage_at(0.5, interpolation="linear"), cage.faces).volume()
    jacobian_cage = anim.cage_at(0.5, interpolation="jacobian")
    assert linear < 0.2 * rest_volume  # the chord of a 150° turn nearly collapses the shape
    np.testing.assert_allclose(Cage(jacobian_cage, cage.faces).volume(), rest_volume, rtol=1e-3)
    np.testing.assert_allclose(jacobian_cage, cage.vertices @ rotation_z(75).T, atol=1e-6)  # exactly half the turn
    mid = anim.splats_at(0.5)  # det J ≈ 1: covariance determinants are kept
    np.testing.assert_allclose(np.linalg.det(mid.covariances()), np.linalg.det(splats.covariances()), rtol=2e-3)


def test_from_keyframes_and_usd_export(scene, tmp_path):
    from warpcage.usd_io import read_usd_splats, read_usd_time_codes, validate_usd

    splats, cage = scene
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 32, 32, 45.0)
    goal_cage = cage.vertices * [1.3, 1.0, 1.0]
    target = render(deform(splats, cage, goal_cage)[0], camera).alpha
    anim = Animation.from_keyframes(
        CageRig(splats, cage, device="cpu"), [Keyframe(4.0, camera, target, "wide")], iterations=30, progress=False
    )
    assert (
        sorted(anim.keys) == [0.0, 4.0]
        and anim.results[4.0].metrics["iou_after"] > anim.results[4.0].metrics["iou_before"]
    )
    path = tmp_path / "anim.usda"
    (tmp_path / "ply").mkdir()
    for stale in ("frame_0009.ply", "frame_0002.ply"):  # an earlier, longer run's frames
        (tmp_path / "ply" / stale).write_bytes(b"earlier run")
    (tmp_path / "ply" / "notes.txt").write_text("the user's own file")
    codes = anim.export_usd(path, fps=12, ply_sequence=tmp_path / "ply")
    np.testing.assert_array_equal(codes, np.arange(5.0))
    np.testing.assert_array_equal(read_usd_time_codes(path), codes)
    # exactly this animation's frames (stale ones gone, no temporaries), the user's file kept
    assert sorted(os.listdir(tmp_path / "ply")) == [f"frame_{i:04d}.ply" for i in range(5)] + ["notes.txt"]
    assert (tmp_path / "ply" / "frame_0002.ply").read_bytes()[:3] == b"ply"
    half_steps = anim.frames(0.5)
    assert len(set(ply_frame_names(half_steps))) == len(half_steps) == 9
    with pytest.raises(WarpcageError, match="fps"):
        anim.export_usd(tmp_path / "bad.usda", fps=float("nan"))
    with limits_overridden(max_frames=3):
        with pytest.raises(LimitError, match="max_frames"):
            anim.frames(1.0)
    at_key = read_usd_splats(path, time=4.0)
    expected = deform(splats, cage, anim.keys[4.0], outside="rigid")[0]
    np.testing.assert_allclose(at_key.means, expected.means, atol=1e-5)
    np.testing.assert_allclose(at_key.covariances(), expected.covariances(), rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(read_usd_splats(path, time=0.0).means, splats.means, atol=1e-5)
    assert validate_usd(path).ok


def test_load_keyframes(tmp_path):
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 16, 16, 45.0)
    camera.to_json(tmp_path / "cam.json")
    mask = np.zeros((16, 16))
    mask[4:12, 5:11] = 1.0
    write_png(mask, tmp_path / "k.png")
    keys_file = tmp_path / "keys.json"
    keys_file.write_text(
        json.dumps(
            {
                "fps": 30,
                "keys": [
                    {"frame": 20, "camera": "cam.json", "sketch": "k.png"},
                    {"frame": 10, "camera": "cam.json", "sketch": "k.png", "name": "first"},
                ],
            }
        )
    )
    keys, settings = load_keyframes(keys_file)
    assert [k.frame for k in keys] == [10.0, 20.0] and keys[0].name == "first"
    assert settings == {"fps": 30.0, "rest_frame": 0}
    assert keys[0].target.shape == (16, 16) and keys[0].target.max() == pytest.approx(1.0)
    for bad, message in [
        ("{", "not valid JSON"),
        ('{"keys": []}', "non-empty"),
        ('{"keys": [{"frame": 1}]}', "needs"),
        (
            '{"keys": [{"frame": 1, "camera": "cam.json", "sketch": "k.png"},'
            '{"frame": 1, "camera": "cam.json", "sketch": "k.png"}]}',
            "share a frame",
        ),
    ]:
        keys_file.write_text(bad)
        with pytest.raises(SketchError, match=message):
            load_keyframes(keys_file)
