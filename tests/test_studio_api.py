"""The studio's JSON API, called directly through Starlette's test client on a tiny scene (Warp CPU)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx")

import warnings  # noqa: E402

from PIL import Image  # noqa: E402

with warnings.catch_warnings():  # Starlette >= 1.0 suggests httpx2 for its test client; httpx still works
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient  # noqa: E402

from warpcage import Cage, Camera, ConfinementError, load_scene, save_scene, splats_from_mesh  # noqa: E402
from warpcage.animation import load_keyframes  # noqa: E402
from warpcage.mesh_splats import demo_mesh  # noqa: E402
from warpcage.selection import Selection  # noqa: E402
from warpcage.sketch import load_sketch  # noqa: E402
from warpcage.studio import Project, StudioSession, create_app  # noqa: E402
from warpcage.studio.project import key_name  # noqa: E402
from warpcage.studio.server import MAX_BODY_BYTES  # noqa: E402

TOKEN = "test-token-0123456789"
HEADERS = {"X-Warpcage-Token": TOKEN}


def png_bytes(mask: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.round(np.clip(mask, 0, 1) * 255).astype(np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def wait_job(client: TestClient, timeout: float = 60.0) -> dict:
    start = time.time()
    while time.time() - start < timeout:
        job = client.get("/api/job", headers=HEADERS).json()
        if job["status"] != "running":
            return job
        time.sleep(0.05)
    raise AssertionError("the job did not finish")


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """A project on a 2,000-splat ant with a 64² sketch view, its cage built through the API."""
    folder = tmp_path_factory.mktemp("studio")
    vertices, faces, colors = demo_mesh()
    save_scene(splats_from_mesh(vertices, faces, n=2000, colors=colors, seed=0), folder / "scene.ply")
    project = Project(folder / "project", folder / "scene.ply")
    project.update_settings({"up": "y", "iterations": 12, "faces": 200})
    session = StudioSession(project, device="cpu")
    client = TestClient(create_app(session, TOKEN))
    state = client.get("/api/state", headers=HEADERS).json()
    view = {
        "azimuth": 0,
        "elevation": 0,
        "distance": 3.2 * state["scene"]["radius"],
        "target": state["scene"]["center"],
        "fov": 45,
    }
    response = client.put("/api/sketch-camera", headers=HEADERS, json={"view": view, "width": 64, "height": 64})
    assert response.status_code == 200, response.text
    job = client.post("/api/cage/rebuild", headers=HEADERS, json={"faces": 200})
    assert job.status_code == 202 and job.json()["kind"] == "cage"
    assert wait_job(client)["status"] == "done"
    return folder, session, client, view


def test_token_required(studio):
    _, _, client, _ = studio
    assert client.get("/api/state").status_code == 401
    assert client.get("/api/state", headers={"X-Warpcage-Token": "wrong"}).status_code == 403
    assert client.get("/api/state", headers={"Authorization": "Bearer wrong"}).status_code == 403
    assert client.get(f"/api/state?token={TOKEN}").status_code == 200
    assert client.get("/api/state", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    denied = client.post("/api/deform", json={})
    assert denied.status_code == 401 and "token" in denied.json()["error"]
    assert client.get("/").status_code == 200  # the page itself holds no data


def test_path_escapes_refused(studio):
    folder, _, client, _ = studio
    (folder / "secret.txt").write_text("outside the project")
    for path in ("../secret.txt", "..%2Fsecret.txt", "keys/../../secret.txt", "%2Fetc%2Fpasswd"):
        response = client.get(f"/api/files/{path}", headers=HEADERS)
        assert response.status_code in (400, 403, 404), (path, response.status_code)
        assert "outside the project" not in response.text
    (folder / "project" / "link.txt").symlink_to(folder / "secret.txt")
    response = client.get("/api/files/link.txt", headers=HEADERS)
    assert response.status_code == 403 and "outside" in response.json()["error"]
    assert client.get("/api/files/camera.json", headers=HEADERS).json()["width"] == 64


def test_writes_never_follow_a_link_out_of_the_project(tmp_path):
    vertices, faces, colors = demo_mesh()
    save_scene(splats_from_mesh(vertices, faces, n=200, colors=colors, seed=0), tmp_path / "scene.ply")
    project = Project(tmp_path / "project", tmp_path / "scene.ply")
    outside = tmp_path / "outside.txt"
    outside.write_text("not the studio's")
    (tmp_path / "project" / "camera.json").symlink_to(outside)
    camera = Camera.look_at([0.0, 0.0, -4.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], 64, 64, 45.0)
    with pytest.raises(ConfinementError, match="outside"):
        project.path("camera.json")
    session = StudioSession(project, device="cpu")
    with pytest.raises(ConfinementError):
        session.set_sketch_camera(camera)
    assert outside.read_text() == "not the studio's"


def test_key_names_are_distinct_for_distinct_frames():
    assert [key_name(f) for f in (12, 12.0, 12.5, -3, 1_000_000)] == ["12", "12", "12.5", "-3", "1000000"]
    assert key_name(1_000_000) != key_name(1_000_001) and key_name(12.345678) != key_name(12.3456789)


def test_oversized_and_bad_bodies_refused(studio):
    _, _, client, view = studio
    big = b"\x89PNG" + b"0" * (MAX_BODY_BYTES + 10)
    response = client.put("/api/sketch", headers={**HEADERS, "Content-Type": "image/png"}, content=big)
    assert response.status_code == 413 and "limit" in response.json()["error"]
    response = client.post("/api/render", headers=HEADERS, json={"view": view, "width": 5000, "height": 64})
    assert response.status_code == 413 and "limit" in response.json()["error"]
    response = client.post("/api/render", headers=HEADERS, json={"view": view, "width": 1024, "height": 1024})
    assert response.status_code == 413
    # the sketch view has its own bound, 1024 px a side (it is stored, not rendered at once)
    response = client.put("/api/sketch-camera", headers=HEADERS, json={"view": view, "width": 1025, "height": 64})
    assert response.status_code == 413 and "limit" in response.json()["error"]
    square = {"view": view, "width": 1024, "height": 1024}
    assert client.put("/api/sketch-camera", headers=HEADERS, json=square).status_code == 200
    small = {"view": view, "width": 64, "height": 64}
    assert client.put("/api/sketch-camera", headers=HEADERS, json=small).status_code == 200  # the fixture's again
    huge = Camera.look_at([0.0, 0.0, -4.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], 8000, 8000, 45.0)
    response = client.post("/api/render", headers=HEADERS, json={"camera": huge.to_dict()})
    assert response.status_code == 413 and "limit" in response.json()["error"]  # a given camera is bounded too
    response = client.post("/api/render", headers={**HEADERS, "Content-Type": "application/json"}, content=b"{oops")
    assert response.status_code == 400 and "\n" not in response.json()["error"]
    response = client.put("/api/sketch", headers={**HEADERS, "Content-Type": "image/png"}, content=b"not a png")
    assert response.status_code == 400 and "sketch" in response.json()["error"]
    assert client.put("/api/settings", headers=HEADERS, json={"up": "w"}).status_code == 400
    for body in ({"up": ["y"]}, {"control": {}}, {"interpolation": 3}):  # wrong types: 400, never a 500
        assert client.put("/api/settings", headers=HEADERS, json=body).status_code == 400
    assert client.put("/api/selection", headers=HEADERS, json={"lasso": 5}).status_code == 400
    response = client.post("/api/render", headers=HEADERS, json={"view": view, "quality": [1]})
    assert response.status_code == 400 and "quality" in response.json()["error"]


def test_render_views_and_poses(studio):
    _, _, client, view = studio
    response = client.post("/api/render", headers=HEADERS, json={"view": view, "width": 48, "height": 32})
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    image = np.asarray(Image.open(io.BytesIO(response.content)))
    assert image.shape == (32, 48, 3) and image.max() > 100  # the ant's colours are there
    camera = Camera.from_dict(json.loads(response.headers["X-Warpcage-Camera"]))
    assert (camera.width, camera.height) == (48, 32)
    turned = client.post(
        "/api/render",
        headers=HEADERS,
        json={"view": {**view, "azimuth": 90}, "width": 48, "height": 32, "format": "jpeg"},
    )
    assert turned.headers["content-type"] == "image/jpeg"
    assert np.abs(np.asarray(Image.open(io.BytesIO(turned.content))).astype(float) - image).mean() > 1.0
    response = client.post("/api/render", headers=HEADERS, json={"view": view, "pose": "frame", "frame": 3})
    assert response.status_code == 400 and "animation" in response.json()["error"]


def test_sketch_selection_pins_deform_cancel_export_keyframes_reopen(studio):
    folder, session, client, view = studio
    project = folder / "project"
    camera = Camera.from_json(project / "camera.json")
    rest = client.post("/api/render", headers=HEADERS, json={"camera": camera.to_dict()})
    assert rest.status_code == 200
    silhouette = client.get("/api/outline?source=silhouette", headers=HEADERS).json()
    assert silhouette["width"] == 64 and len(silhouette["loops"]) >= 1
    # the target: the rest silhouette, widened to the right
    alpha = session.render(camera).alpha
    target = np.maximum(alpha, np.roll(alpha, 4, axis=1)) >= 0.5
    response = client.put("/api/sketch", headers={**HEADERS, "Content-Type": "image/png"}, content=png_bytes(target))
    assert response.status_code == 200 and response.json()["file"] == "sketch.png"
    np.testing.assert_array_equal(load_sketch(project / "sketch.png", 64, 64) >= 0.5, target)  # what deform reads
    mask = np.asarray(Image.open(io.BytesIO(client.get("/api/sketch/mask.png", headers=HEADERS).content)))
    assert mask.shape[:2] == (64, 64) and (mask[..., 0] > 127).sum() == target.sum()
    # a polyline JSON sketch is accepted too, and replaces the PNG
    loops = client.get("/api/outline?source=sketch", headers=HEADERS).json()
    response = client.put(
        "/api/sketch", headers={**HEADERS, "Content-Type": "application/json"}, content=json.dumps(loops).encode()
    )
    assert response.status_code == 200 and (project / "sketch.json").is_file() and not (project / "sketch.png").exists()
    # a sketch is stored only as `deform` reads its file: an SVG sent as polyline JSON is refused, nothing changes
    svg = (
        b'<svg xmlns="http://www.w3.org/2000/svg" width="64" height="64"><rect x="8" y="8" width="9" height="9"/></svg>'
    )
    response = client.put("/api/sketch", headers={**HEADERS, "Content-Type": "application/json"}, content=svg)
    assert response.status_code == 400 and (project / "sketch.json").is_file()
    assert sorted(p.name for p in project.iterdir() if "sketch" in p.name) == ["sketch.json"]  # no staging left
    client.put("/api/sketch", headers={**HEADERS, "Content-Type": "image/png"}, content=png_bytes(target))

    # selection by lasso: everything in the view; pins: a box around nothing → 0 pinned
    lasso = {"camera": camera.to_dict(), "loops": [[[0, 0], [64, 0], [64, 64], [0, 64]]]}
    count = client.put("/api/selection", headers=HEADERS, json={"lasso": lasso}).json()["count"]
    assert count == len(session.splats)
    assert Selection.load(project / "selection.json").count == count
    assert client.put("/api/selection", headers=HEADERS, json={"clear": True}).json()["count"] == 0
    pins = client.put("/api/pins", headers=HEADERS, json={"box": [90, 90, 90, 91, 91, 91]}).json()
    assert pins["pinned"] == 0
    assert client.put("/api/pins", headers=HEADERS, json={"box": [1, 0, 0, 0, 1, 1]}).status_code == 400
    client.put("/api/pins", headers=HEADERS, json={"box": None})
    cage = client.get("/api/cage", headers=HEADERS).json()
    assert len(cage["vertices"]) == len(Cage.load(project / "cage.obj").vertices) and cage["deformed"] is None

    # deform, then cancel a second run: the first run's files stay
    job = client.post("/api/deform", headers=HEADERS, json={"iterations": 12})
    assert job.status_code == 202
    done = wait_job(client)
    assert done["status"] == "done", done
    assert done["iteration"] == 12 and len(done["loss"]) == 12 and len(done["iou"]) == 12
    assert done["result"]["iou_after"] > done["result"]["iou_before"]
    events = client.get("/api/events?once=1", headers=HEADERS)
    assert events.headers["content-type"].startswith("text/event-stream")
    assert json.loads(events.text.removeprefix("data: "))["status"] == "done"
    assert client.get("/api/job/preview.png", headers=HEADERS).content.startswith(b"\x89PNG")
    first = (project / "deform" / "deformed.ply").read_bytes()
    before = client.post("/api/render", headers=HEADERS, json={"camera": camera.to_dict()}).content
    after = client.post("/api/render", headers=HEADERS, json={"camera": camera.to_dict(), "pose": "deformed"}).content
    assert before != after

    assert client.post("/api/deform", headers=HEADERS, json={"iterations": 5000}).status_code == 202
    deadline = time.time() + 120
    while client.get("/api/job", headers=HEADERS).json()["iteration"] < 2:
        assert time.time() < deadline, "the deform job made no progress"
        time.sleep(0.02)
    settings_before = (project / "project.json").read_bytes()
    busy = client.post("/api/deform", headers=HEADERS, json={"iterations": 7})  # one job at a time
    assert busy.status_code == 409 and "running" in busy.json()["error"]
    assert (project / "project.json").read_bytes() == settings_before  # a refused request changes nothing
    assert client.post("/api/job/cancel", headers=HEADERS).status_code == 200
    cancelled = wait_job(client)
    assert cancelled["status"] == "cancelled" and cancelled["iteration"] < 5000
    assert (project / "deform" / "deformed.ply").read_bytes() == first
    assert client.post("/api/job/cancel", headers=HEADERS).status_code == 409
    client.put("/api/settings", headers=HEADERS, json={"iterations": 12})

    # exports load back with warpcage's readers
    files = client.post("/api/export", headers=HEADERS, json={"formats": ["ply", "spz", "usd", "cage"]}).json()
    assert files["files"] == [
        "export/deformed.ply",
        "export/deformed.spz",
        "export/deformed.usda",
        "export/cage_deformed.obj",
    ]
    exported = load_scene(project / "export" / "deformed.ply")
    np.testing.assert_allclose(exported.means, session.deformed.means, atol=1e-6)
    assert len(load_scene(project / "export" / "deformed.spz")) == len(exported)
    assert len(load_scene(project / "export" / "deformed.usda")) == len(exported)
    exported_cage = Cage.load(project / "export" / "cage_deformed.obj")
    np.testing.assert_allclose(exported_cage.vertices, session.deformed_cage.vertices, atol=1e-5)
    np.testing.assert_array_equal(exported_cage.faces, Cage.load(project / "deform" / "cage_deformed.obj").faces)
    assert client.post("/api/export", headers=HEADERS, json={"formats": ["anim"]}).status_code == 400

    # keyframes: the CLI's keyframes.json; solve, scrub, export the animation
    assert client.post("/api/keyframes", headers=HEADERS, json={"frame": 0}).status_code == 400
    keys = client.post("/api/keyframes", headers=HEADERS, json={"frame": 6}).json()
    assert [k["frame"] for k in keys] == [6]
    parsed, settings = load_keyframes(project / "keyframes.json", confine=project)
    assert parsed[0].frame == 6 and parsed[0].camera.to_dict() == camera.to_dict() and settings["rest_frame"] == 0
    assert client.post("/api/animate", headers=HEADERS, json={"iterations": 8}).status_code == 202
    assert wait_job(client)["status"] == "done"
    mid = client.post("/api/render", headers=HEADERS, json={"camera": camera.to_dict(), "pose": "frame", "frame": 3})
    end = client.post("/api/render", headers=HEADERS, json={"camera": camera.to_dict(), "pose": "frame", "frame": 6})
    assert mid.status_code == end.status_code == 200 and mid.content != end.content
    files = client.post("/api/export", headers=HEADERS, json={"formats": ["anim"]}).json()["files"]
    assert "export/anim.usda" in files and len(list((project / "export" / "frames").glob("frame_*.ply"))) == 7

    # reopen: a new session on the folder finds it all
    state_before = client.get("/api/state", headers=HEADERS).json()
    reopened = StudioSession(Project(project), device="cpu")
    state = reopened.state()
    for key in ("sketch_camera", "sketch", "cage", "keyframes", "settings"):
        assert state[key] == state_before[key], key
    assert state["deformed"]["metrics"]["iou_after"] == pytest.approx(done["result"]["iou_after"])
    assert state["animation"]["keys"] == [0.0, 6.0]
    np.testing.assert_allclose(reopened.deformed.means, session.deformed.means, atol=1e-6)
    np.testing.assert_allclose(reopened.deformed_cage.vertices, session.deformed_cage.vertices, atol=1e-5)
    # the keys changed since the solve (another key's camera): the old cages are not passed off as the animation
    keys_file = json.loads((project / "keyframes.json").read_text())
    keys_file["keys"][-1]["camera"] = keys_file["keys"][0]["camera"]
    (project / "keyframes.json").write_text(json.dumps(keys_file))
    assert StudioSession(Project(project), device="cpu").state()["animation"] is None
    # the solved animation carries each key's camera, as `warpcage animate` writes it
    assert reopened.animation is not None and reopened.animation.key_cameras[6.0][1].to_dict() == camera.to_dict()

    # a cage rebuilt after the deformation: the overlay no longer pairs the old deformation with it, and the
    # cage export stays the deformation's own cage (its faces)
    assert wait_job(client)["status"] != "running"
    assert client.post("/api/cage/rebuild", headers=HEADERS, json={"faces": 160}).status_code == 202
    assert wait_job(client)["status"] == "done"
    assert client.get("/api/cage", headers=HEADERS).json()["deformed"] is None
    assert client.post("/api/export", headers=HEADERS, json={"formats": ["cage"]}).status_code == 200
    np.testing.assert_array_equal(
        Cage.load(project / "export" / "cage_deformed.obj").faces,
        Cage.load(project / "deform" / "cage_deformed.obj").faces,
    )


def test_core_imports_no_studio_stack():
    code = (
        "import sys, warpcage, warpcage.cli; warpcage.cli.build_parser(); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('starlette', 'uvicorn', 'httpx', 'anyio')"
        " or m in ('warpcage.studio.server', 'warpcage.studio.session')]; print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_studio_command_refuses_bad_arguments(tmp_path):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, "-m", "warpcage", "studio", "--project", str(tmp_path / "empty")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "records none" in proc.stderr


def test_a_job_cannot_start_while_an_edit_holds_the_reservation():
    """JobRunner.reserved(): a start from another thread waits for the edit to end; an edit is refused while a job
    runs; a start inside the reservation (a job's own set-up) goes through."""
    import threading

    from warpcage.studio.jobs import JobBusyError, JobRunner

    runner = JobRunner()
    release = threading.Event()
    started: list[object] = []

    def work(job):
        release.wait(10)
        return {}

    with runner.reserved():
        starter = threading.Thread(target=lambda: started.append(runner.start("deform", work)))
        starter.start()
        starter.join(0.3)
        assert starter.is_alive() and runner.current is None  # held off by the edit
    starter.join(5)
    assert started and runner.current is started[0] and runner.current.status == "running"
    with pytest.raises(JobBusyError, match="deform job is running"):
        with runner.reserved():
            pass
    release.set()
    runner.wait(5)
    with runner.reserved():  # set-up and start of the next job, in one reservation
        job = runner.start("cage", lambda job: {"ok": True})
    runner.wait(5)
    assert job.status == "done" and job.result == {"ok": True}


def test_a_cancel_during_the_final_deformation_writes_nothing(monkeypatch):
    """optimize_with_progress checks the cancel after Deformer.run returns: a cancel that arrives once the
    iterations are over (while every splat is deformed) still ends the job as cancelled."""
    from warpcage.studio import jobs as studio_jobs

    class FinishingDeformer:
        def run(self, iterations, **kwargs):
            kwargs["on_step"](iterations, None)  # the last iteration's report passes the cancel check …
            job.cancel()  # … and the cancel arrives during the final deformation
            return object()

    job = studio_jobs.Job("deform")
    with pytest.raises(studio_jobs.JobCancelled):
        studio_jobs.optimize_with_progress(FinishingDeformer(), 3, job, lock=studio_jobs.threading.RLock())
