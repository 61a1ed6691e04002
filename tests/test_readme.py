"""The README's Python snippets run as written, on the fountain capture of ``../shared/data`` (when present)."""

from __future__ import annotations

import os
import pathlib
import re
import runpy

import numpy as np
from conftest import shared_file

import warpcage as wc
from warpcage.sketch import mask_outline_loops

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def python_snippets() -> str:
    """Every ```python block of the README's "Python API" section, in order, as one script."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Python API") :]
    section = section[: section.index("\n## ", 1)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) >= 3, "the README's Python API section lost its snippets"
    return "\n\n".join(blocks)


def test_readme_snippets_run_on_the_fountain(tmp_path, monkeypatch):
    scene = shared_file("winter_fountain.splat")
    os.symlink(scene, tmp_path / "winter_fountain.splat")
    # the sketch: the fountain's own silhouette from the README's camera, 15 % wider about its centre
    splats = wc.load_scene(scene)
    camera = wc.Camera.framing(splats.means, up=(0, -1, 0), width=128, height=128, fov_y_degrees=45)
    centre = np.median(splats.means, axis=0)
    wider = wc.GaussianSplats(
        centre + (splats.means - centre) * [1.15, 1.0, 1.0],
        splats.quats,
        splats.log_scales,
        splats.opacity_logits,
        splats.sh,
    )
    alpha = wc.render(wider, camera).alpha
    wc.write_outline_svg(mask_outline_loops(alpha, 0.5, tolerance=0.5), 128, 128, tmp_path / "sketch.svg")
    script = tmp_path / "readme_snippets.py"
    script.write_text(python_snippets(), encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    names = runpy.run_path(str(script), run_name="__readme__")
    result = names["result"]
    assert result.metrics["iou_after"] > result.metrics["iou_before"]
    assert result.metrics["splats_outside_cage"] < 0.05 * len(splats)  # the automatic cage's few floaters
    assert (tmp_path / "out" / "deformed.usda").is_file() and (tmp_path / "anim.usda").is_file()
    assert len(os.listdir(tmp_path / "frames")) == 25  # the rest frame 0, then up to the last key, 24
    assert np.abs(names["vertices"].grad.numpy()).max() > 0.0
