"""The fox demo: the packaged capture, the statue selected and leaned, the pedestal kept bit for bit."""

from __future__ import annotations

import json
import os

import numpy as np
from PIL import Image

from warpcage import read_ply
from warpcage.demo import fox_scene_path, run_demo
from warpcage.selection import Selection


def test_fox_is_package_data_with_its_licence():
    path = fox_scene_path()
    assert os.path.isfile(path) and os.path.getsize(path) == 2_800_452
    licence = open(os.path.join(os.path.dirname(path), "fox_cc0.LICENSE.txt"), encoding="utf-8").read()
    assert "CC0-1.0" in licence and "wakufactory" in licence


def test_fox_demo_leans_the_statue_and_keeps_the_pedestal(tmp_path):
    out = run_demo(tmp_path / "fox", iterations=30, resolution=96, progress=False)
    m = out["metrics"]
    assert m["iou_after"] > m["iou_before"] + 0.05, m
    assert m["splats_static"] > 20_000 and m["pinned_cage_vertices"] > 0 and m["inverted_splats"] == 0
    assert m["splats_selected"] == Selection.load(tmp_path / "fox" / "selection.json").count
    for name in ("turntable.gif", "second_view_before.png", "second_view_after.png", "deformed.usda", "overlay.png"):
        assert (tmp_path / "fox" / name).is_file(), name
    gif = Image.open(tmp_path / "fox" / "turntable.gif")
    assert gif.n_frames == 24 and gif.size == (320, 160)
    # every splat the static policy held comes back exactly as the capture has it
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rest = read_ply(fox_scene_path())
    deformed = read_ply(tmp_path / "fox" / "deformed.ply")
    still = np.all(deformed.means == rest.means, axis=1)
    assert still.sum() >= m["splats_static"]
    for name in ("quats", "log_scales", "sh"):
        np.testing.assert_array_equal(getattr(deformed, name)[still], getattr(rest, name)[still])
    assert json.loads((tmp_path / "fox" / "metrics.json").read_text())["demo_seconds_total"] > 0
