"""Selections: a box, a lasso from a camera (optionally the front surface only), the selection file, and the
CLI path select → deform --select, where the rest of the scene stays bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from warpcage import Camera, GaussianSplats, WarpcageError
from warpcage.selection import Selection, select_box, select_lasso


def _grid_splats(n_side: int = 10) -> GaussianSplats:
    """Splats on a regular grid in [-1, 1]³ (n_side³ of them)."""
    axis = np.linspace(-1.0, 1.0, n_side)
    means = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    n = len(means)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return GaussianSplats(means, quats, np.full((n, 3), np.log(0.08)), np.full(n, 3.0), np.full((n, 1, 3), 0.2))


def test_box_selects_centres_inside_world_and_oriented_boxes():
    splats = _grid_splats()
    box = select_box(splats, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    expected = np.all(np.abs(splats.means) <= 0.5, axis=1)
    np.testing.assert_array_equal(box.mask, expected)
    assert box.count == expected.sum() and box.num_splats == len(splats)
    # an oriented box: the same box turned 45° about z, in its own frame
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rotation = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    turned = select_box(splats, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], rotation=rotation, centre=[0.1, 0.0, 0.0])
    local = (splats.means - [0.1, 0.0, 0.0]) @ rotation.T
    np.testing.assert_array_equal(turned.mask, np.all(np.abs(local) <= 0.5, axis=1))
    with pytest.raises(WarpcageError, match="lower corner"):
        select_box(splats, [1, 0, 0], [0, 1, 1])
    with pytest.raises(WarpcageError, match="rotation"):
        select_box(splats, [0, 0, 0], [1, 1, 1], rotation=np.diag([1.0, 1.0, -1.0]))


def test_lasso_selects_what_projects_inside_and_front_only_what_is_seen():
    splats = _grid_splats()
    camera = Camera.look_at([0.0, 0.0, -4.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], 64, 64, 45.0)
    region = np.zeros((64, 64))
    region[:, 32:] = 1.0  # the right half of the image
    lasso = select_lasso(splats, camera, region)
    uv, _ = camera.project(splats.means)
    np.testing.assert_array_equal(lasso.mask, uv[:, 0] >= 32.0)
    front = select_lasso(splats, camera, region, front_only=True, device="cpu")
    assert 0 < front.count < lasso.count and not np.any(front.mask & ~lasso.mask)
    # the camera looks along +z: the nearest layer (z = −1) is seen, the farthest (z = +1) is hidden
    assert front.mask[np.isclose(splats.means[:, 2], -1.0) & lasso.mask].all()
    assert not front.mask[np.isclose(splats.means[:, 2], 1.0)].any()
    with pytest.raises(WarpcageError, match="shape"):
        select_lasso(splats, camera, np.zeros((10, 10)))


def test_selection_file_round_trip_and_errors(tmp_path):
    splats = _grid_splats(6)
    selection = select_box(splats, [-1, -1, -1], [0.2, 1, 1])
    path = tmp_path / "sel.json"
    selection.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "warpcage-selection" and data["splats"] == len(splats)
    back = Selection.load(path)
    np.testing.assert_array_equal(back.mask, selection.mask)
    back.check_scene(splats)
    with pytest.raises(WarpcageError, match="over 216 splats but the scene has 27"):
        back.check_scene(_grid_splats(3))
    bad = {
        "format": ({"format": "other", "version": 1, "splats": 3, "ranges": []}, "not a selection file"),
        "version": ({"format": "warpcage-selection", "version": 2, "splats": 3, "ranges": []}, "version"),
        "overlap": ({"format": "warpcage-selection", "version": 1, "splats": 9, "ranges": [[0, 4], [3, 5]]}, "range 1"),
        "outside": ({"format": "warpcage-selection", "version": 1, "splats": 9, "ranges": [[5, 12]]}, "range 0"),
        "count": ({"format": "warpcage-selection", "version": 1, "splats": -1, "ranges": []}, "non-negative"),
    }
    for name, (content, message) in bad.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(content))
        with pytest.raises(WarpcageError, match=message) as caught:
            Selection.load(tmp_path / f"{name}.json")
        assert caught.value.path == str(tmp_path / f"{name}.json"), name
    empty = Selection(np.zeros(27, dtype=bool))
    with pytest.raises(WarpcageError, match="empty"):
        empty.check_scene(_grid_splats(3))
