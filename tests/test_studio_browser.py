"""The studio page in a real browser: playwright driving Debian's chromium against ``warpcage studio``.

Loads a tiny scene, orbits, fixes the sketch view, rebuilds the cage, draws a stroke, runs a short
deformation, checks that the after render differs from the rest render, exports and loads the exported files
back. Screenshots go to a temporary folder; any console error or page error fails the test. Outside CI the
test skips when playwright or chromium is missing; in CI (``CI=true``) it must run.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from warpcage import Cage, load_scene, save_scene, splats_from_mesh
from warpcage.mesh_splats import demo_mesh

CHROMIUM = os.environ.get("WARPCAGE_CHROMIUM", "/usr/bin/chromium")


def _browser_or_skip():
    in_ci = os.environ.get("CI", "").lower() in ("1", "true", "yes")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if in_ci:
            raise
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    if not (os.path.isfile(CHROMIUM) or shutil.which(CHROMIUM)):
        if in_ci:
            raise AssertionError(f"chromium is missing at {CHROMIUM} (.ci/run installs it with apt-get)")
        pytest.skip(f"chromium is not installed at {CHROMIUM} (apt-get install -y chromium)")
    pytest.importorskip("uvicorn")
    return sync_playwright


@pytest.fixture
def server(tmp_path):
    """``warpcage studio`` on a free loopback port, as a user starts it; yields (url, project folder)."""
    vertices, faces, colors = demo_mesh()
    save_scene(splats_from_mesh(vertices, faces, n=2000, colors=colors, seed=0), tmp_path / "scene.ply")
    project = tmp_path / "project"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONWARNINGS="ignore")
    command = [
        sys.executable,
        "-m",
        "warpcage",
        "studio",
        str(tmp_path / "scene.ply"),
        "--project",
        str(project),
        "--port",
        "0",
        "--device",
        "cpu",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    url = None
    lines = []
    deadline = time.time() + 60
    while time.time() < deadline and url is None:
        line = process.stdout.readline()  # type: ignore[union-attr]
        if not line:
            break
        lines.append(line)
        found = re.search(r"open (http://127\.0\.0\.1:\d+/\?token=\S+)", line)
        url = found.group(1) if found else None
    if url is None:
        process.kill()
        raise AssertionError("warpcage studio did not print its URL:\n" + "".join(lines))
    try:
        yield url, project
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()


def test_studio_in_chromium(server, tmp_path):
    sync_playwright = _browser_or_skip()
    url, project = server
    shots = tmp_path / "screenshots"
    shots.mkdir()
    problems: list[str] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.goto(url)
            page.wait_for_selector("body[data-ready='1']", timeout=30_000)
            view = page.get_by_label("view", exact=True)
            wait_view(page, 1, "single:rest")
            first = view.screenshot(path=str(shots / "1_loaded.png"))

            # orbit: drag across the view; the full-size render after release shows another side
            box = view.bounding_box()
            assert box is not None
            rendered = int(view.get_attribute("data-rendered") or 0)
            page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5)
            page.mouse.down()
            for step in range(1, 6):
                page.mouse.move(box["x"] + box["width"] * (0.3 + 0.06 * step), box["y"] + box["height"] * 0.5)
            page.mouse.up()
            wait_view(page, rendered + 1)
            orbited = view.screenshot(path=str(shots / "2_orbited.png"))
            assert orbited != first

            # fix the sketch view at 64 px, build the cage
            page.get_by_label("sketch size").select_option("64")
            page.get_by_role("button", name="Use this view for the sketch").click()
            page.wait_for_function("document.getElementById('status').textContent.startsWith('sketch view fixed')")
            assert (project / "camera.json").is_file()
            page.get_by_role("button", name="Rebuild cage", exact=True).click()
            page.wait_for_function(
                "(document.getElementById('view').dataset.job || '').startsWith('cage:done')", timeout=60_000
            )
            assert (project / "cage.obj").is_file()

            # draw one stroke on the sketch: a wide ellipse over the scene → filled, saved as sketch.png
            sketch = page.get_by_label("sketch", exact=True)
            sbox = sketch.bounding_box()
            assert sbox is not None
            cx, cy = sbox["x"] + sbox["width"] / 2, sbox["y"] + sbox["height"] / 2
            angles = np.linspace(0, 2 * np.pi, 40)
            page.mouse.move(cx + 0.45 * sbox["width"], cy)
            page.mouse.down()
            for a in angles[1:]:
                page.mouse.move(cx + 0.45 * sbox["width"] * np.cos(a), cy + 0.2 * sbox["height"] * np.sin(a))
            page.mouse.up()
            page.wait_for_function("+(document.getElementById('sketch').dataset.saved || 0) >= 1")
            assert (project / "sketch.png").is_file()

            # drag outline: the stroke becomes polygons (saved as sketch.json); drag one vertex outwards
            page.get_by_label("drag outline").check()
            page.wait_for_function("+(document.getElementById('sketch').dataset.saved || 0) >= 3")
            assert (project / "sketch.json").is_file() and not (project / "sketch.png").exists()
            before_drag = json.loads((project / "sketch.json").read_text())["loops"]
            x, y = page.evaluate("[sketch.loops[0][0][0] * sketch.scale, sketch.loops[0][0][1] * sketch.scale]")
            scale_x = sbox["width"] / float(sketch.evaluate("c => c.width"))
            page.mouse.move(sbox["x"] + x * scale_x, sbox["y"] + y * scale_x)
            page.mouse.down()
            page.mouse.move(sbox["x"] + x * scale_x + 10, sbox["y"] + y * scale_x + 12, steps=4)
            page.mouse.up()
            page.wait_for_function("+(document.getElementById('sketch').dataset.saved || 0) >= 4")
            after_drag = json.loads((project / "sketch.json").read_text())["loops"]
            assert len(after_drag[0]) == len(before_drag[0]) and after_drag[0][0] != before_drag[0][0]
            sketch.screenshot(path=str(shots / "3_sketch.png"))

            # a short deformation, watched through the progress bar
            page.get_by_label("iterations").fill("15")
            page.get_by_role("button", name="Deform", exact=True).click()
            page.wait_for_function(
                "(document.getElementById('view').dataset.job || '').startsWith('deform:done')", timeout=90_000
            )
            assert page.get_by_role("progressbar").get_attribute("aria-valuenow") == "100"
            assert page.get_by_role("button", name="Cancel").is_disabled()
            page.screenshot(path=str(shots / "4_deformed_page.png"))

            # the after render differs from the rest render of the same view
            rendered = int(view.get_attribute("data-rendered") or 0)
            page.get_by_label("compare").select_option("rest")
            wait_view(page, rendered + 1, "single:rest")
            rest = view.screenshot(path=str(shots / "5_rest.png"))
            rendered = int(view.get_attribute("data-rendered") or 0)
            page.get_by_label("compare").select_option("deformed")
            wait_view(page, rendered + 1, "single:deformed")
            after = view.screenshot(path=str(shots / "6_after.png"))
            assert after != rest
            page.get_by_label("compare").select_option("wipe")
            page.get_by_role("button", name="Export").click()
            page.wait_for_function("document.querySelectorAll('#exported li').length === 4")
            page.screenshot(path=str(shots / "7_exported.png"))
            assert page.get_by_role("alert").is_hidden()
        finally:
            browser.close()
    assert not problems, problems

    exported = load_scene(project / "export" / "deformed.ply")
    deformed = load_scene(project / "deform" / "deformed.ply")
    np.testing.assert_allclose(exported.means, deformed.means, atol=1e-6)
    assert np.abs(deformed.means - load_scene(project.parent / "scene.ply").means).max() > 1e-4
    assert len(load_scene(project / "export" / "deformed.spz")) == len(exported)
    assert len(load_scene(project / "export" / "deformed.usda")) == len(exported)
    rest_cage = Cage.load(project / "cage.obj")
    assert Cage.load(project / "export" / "cage_deformed.obj").vertices.shape == rest_cage.vertices.shape
    assert sorted(p.name for p in shots.iterdir()) == [
        "1_loaded.png",
        "2_orbited.png",
        "3_sketch.png",
        "4_deformed_page.png",
        "5_rest.png",
        "6_after.png",
        "7_exported.png",
    ]


def wait_view(page, count: int, shown: str | None = None) -> None:
    """Wait until the view has finished ``count`` renders, has none pending, and shows a full-size render
    (of ``shown``, e.g. ``"deformed:deformed"``: the compare mode and the poses on screen)."""
    view = "document.getElementById('view').dataset"
    condition = f"+({view}.rendered || 0) >= {count} && {view}.busy === '0' && {view}.quality === 'full'"
    if shown:
        condition += f" && {view}.shown === '{shown}'"
    page.wait_for_function(condition, timeout=30_000)
