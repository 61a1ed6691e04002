"""``warpcage batch`` and ``solve-key``: a JOBS.json of shots solved key by key, merged exactly as ``animate``
writes; the jobs reader's errors (schema, confinement, sizes), fuzzed."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warpcage import Camera, ConfinementError, LimitError, WarpcageError, write_png
from warpcage.batch import read_jobs, run_batch, solve_task, task_commands
from warpcage.cage import Cage
from warpcage.cli import main
from warpcage.limits import limits_overridden
from warpcage.mesh_splats import splats_from_mesh
from warpcage.rendering import render
from warpcage.rig import deform
from warpcage.scene_io import write_ply

ITERATIONS = 6


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A box scene and cage, one 64² camera, sketches for three keys, two keyframe files and a jobs file."""
    folder = tmp_path_factory.mktemp("batch")
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.6])
    splats = splats_from_mesh(box.vertices, box.faces, n=600, seed=2)
    mesh = trimesh.creation.box(extents=[2.6, 1.6, 1.2]).subdivide()
    cage = Cage(mesh.vertices, mesh.faces)
    camera = Camera.look_at([0, 0, -5], [0, 0, 0], [0, 1, 0], 64, 64, 45.0)
    write_ply(splats, folder / "scene.ply")
    cage.save(folder / "cage.obj")
    camera.to_json(folder / "cam.json")
    for name, scale in {"wide": (1.25, 1, 1), "tall": (1, 1.3, 1), "thin": (0.8, 1, 1)}.items():
        write_png(render(deform(splats, cage, cage.vertices * scale)[0], camera).alpha, folder / f"{name}.png")
    keys = {
        "fps": 12,
        "rest_frame": 0,
        "keys": [
            {"frame": 3, "camera": "cam.json", "sketch": "wide.png"},
            {"frame": 6, "camera": "cam.json", "sketch": "tall.png", "name": "up"},
        ],
    }
    (folder / "keys_a.json").write_text(json.dumps(keys))
    keys_b = {
        "fps": 24,
        "rest_frame": None,
        "keys": [
            {"frame": 2, "camera": "cam.json", "sketch": "thin.png"},
            {"frame": 4, "camera": "cam.json", "sketch": "wide.png"},
        ],
    }
    (folder / "keys_b.json").write_text(json.dumps(keys_b))
    jobs = {
        "keys_dir": "keys",
        "options": {"iterations": ITERATIONS},
        "shots": [
            {
                "name": "sh010",
                "scene": "scene.ply",
                "cage": "cage.obj",
                "keyframes": "keys_a.json",
                "out": "sh010.usda",
                "ply_sequence": "sh010_frames",
            },
            {
                "name": "sh020",
                "scene": "scene.ply",
                "cage": "cage.obj",
                "keyframes": "keys_b.json",
                "out": "sh020.usda",
                "interp": "linear",
                "options": {"control": "vertices"},
            },
        ],
    }
    (folder / "jobs.json").write_text(json.dumps(jobs))
    return folder


def _write(folder, name: str, data) -> str:
    path = os.path.join(folder, name)
    with open(path, "w") as handle:
        handle.write(data if isinstance(data, str) else json.dumps(data))
    return path


def _frames(folder) -> dict[str, bytes]:
    return {name: open(os.path.join(folder, name), "rb").read() for name in sorted(os.listdir(folder))}


def _animate_args(workdir, name: str, *extra: str) -> list[str]:
    """``warpcage animate`` of shot sh010's keys into ``name``.usda and ``name``_frames/."""
    return [
        "animate",
        str(workdir / "scene.ply"),
        "--keyframes",
        str(workdir / "keys_a.json"),
        "--cage",
        str(workdir / "cage.obj"),
        "--out",
        str(workdir / f"{name}.usda"),
        "--ply-sequence",
        str(workdir / f"{name}_frames"),
        "--iterations",
        str(ITERATIONS),
        *extra,
    ]


def test_batch_merge_equals_animate(workdir):
    from warpcage.usd_io import read_usd_time_codes

    assert main(["batch", str(workdir / "jobs.json"), "--quiet"]) == 0
    assert len(os.listdir(workdir / "keys")) == 8  # 4 keys × (cage OBJ + metrics JSON)
    assert main(_animate_args(workdir, "animate", "--from-rest", "--quiet")) == 0
    np.testing.assert_array_equal(read_usd_time_codes(workdir / "sh010.usda"), np.arange(7.0))
    batch_frames, animate_frames = _frames(workdir / "sh010_frames"), _frames(workdir / "animate_frames")
    assert list(batch_frames) == [f"frame_{i:04d}.ply" for i in range(7)]
    assert batch_frames == animate_frames  # every PLY frame byte for byte
    assert (workdir / "sh010.usda").read_bytes() == (workdir / "animate.usda").read_bytes()  # every time sample
    np.testing.assert_array_equal(read_usd_time_codes(workdir / "sh020.usda"), np.arange(2.0, 5.0))


def test_animate_on_an_executor_equals_batch_and_resumes(workdir, capsys):
    args = _animate_args(workdir, "exec", "--executor", "local", "--keys-dir", str(workdir / "keys"))
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "solved from the rest cage" in out and out.count("already solved") == 2  # batch's keys, found again
    assert (workdir / "exec.usda").read_bytes() == (workdir / "sh010.usda").read_bytes()
    assert _frames(workdir / "exec_frames") == _frames(workdir / "sh010_frames")


def test_a_ray_address_without_the_ray_executor_is_refused_before_any_work(workdir, capsys):
    common = ["--ray-address", "ray://127.0.0.1:10001", "--quiet"]
    out = workdir / "never.usda"
    keys = ["--keyframes", str(workdir / "keys_a.json"), "--out", str(out)]
    assert main(["animate", str(workdir / "scene.ply"), *keys, *common]) == 1
    assert main(["batch", str(workdir / "jobs.json"), "--executor", "processes", *common]) == 1
    errors = capsys.readouterr().err.splitlines()
    assert errors == [
        "warpcage: error: --ray-address needs --executor ray (got --executor none)",
        "warpcage: error: --ray-address needs --executor ray (got --executor processes)",
    ]
    assert not out.exists()


def test_solve_key_and_merge_only_as_farm_jobs(workdir, tmp_path):
    farm = tmp_path / "farm"
    shutil.copytree(workdir, farm, ignore=shutil.ignore_patterns("keys", "*_frames", "*.usda"))
    jobs_path = farm / "jobs.json"
    jobs = read_jobs(jobs_path)
    commands = task_commands(jobs)
    assert [c[1] for c in commands] == ["solve-key"] * 4 + ["batch"] and commands[-1][-1] == "--merge-only"
    assert commands[1][3:] == ["--shot", "sh010", "--key", "up"]
    assert all(os.path.isabs(c[2]) and os.path.samefile(c[2], jobs_path) for c in commands)  # runs from any folder
    with pytest.raises(WarpcageError, match="4 key\\(s\\) not solved yet: sh010/key0, sh010/up, sh020"):
        run_batch(jobs, solve=False, progress=False, say=lambda line: None)
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    command = [sys.executable, "-m", "warpcage", "solve-key", str(jobs_path), "--shot", "sh010", "--key", "up"]
    proc = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert proc.stdout.startswith("key sh010/up: IoU ") and proc.stdout.strip().endswith(".obj")
    obj = proc.stdout.strip().rsplit(": ", 1)[1]
    assert os.path.isfile(obj) and os.path.isfile(obj[: -len(".obj")] + ".json")
    lines = []
    assert solve_task(jobs, "sh010", "up", say=lines.append) == (obj, False)  # a rerun of the task does nothing
    assert "already solved" in lines[0]
    for shot, key in [("sh010", "key0"), ("sh020", "key0"), ("sh020", "key1")]:
        assert solve_task(jobs, shot, key, say=lines.append)[1]
    with pytest.raises(WarpcageError, match="no key named 'nope'"):
        solve_task(jobs, "sh010", "nope")
    assert main(["batch", str(jobs_path), "--merge-only", "--quiet"]) == 0  # the dependent job
    assert (farm / "sh010.usda").read_bytes() == (workdir / "sh010.usda").read_bytes()
    assert _frames(farm / "sh010_frames") == _frames(workdir / "sh010_frames")


def test_a_failing_key_is_named_and_the_other_shots_are_kept(workdir, tmp_path):
    folder = tmp_path / "fail"
    shutil.copytree(workdir, folder, ignore=shutil.ignore_patterns("keys", "*_frames", "*.usda"))
    small = trimesh.creation.box(extents=[1.0, 0.5, 0.3])  # leaves most splats outside: an error with outside=error
    Cage(small.vertices, small.faces).save(folder / "small.obj")
    jobs = json.loads((folder / "jobs.json").read_text())
    bad = {"name": "sh030", "scene": "scene.ply", "cage": "small.obj", "keyframes": "keys_b.json", "out": "sh030.usda"}
    jobs["shots"].append({**bad, "options": {"outside": "error"}})
    _write(folder, "jobs.json", jobs)
    with pytest.raises(
        WarpcageError,
        match="2 of 6 key\\(s\\) failed: sh030/key0, sh030/key1 .*; first error: key sh030/key0: .*small.obj",
    ) as error:
        run_batch(read_jobs(folder / "jobs.json"), progress=False, say=lambda line: None)
    assert "rerun solves only the missing" in str(error.value)
    assert "\n" not in str(error.value)
    assert (folder / "sh010.usda").is_file() and (folder / "sh020.usda").is_file()  # the other shots are merged
    assert not (folder / "sh030.usda").exists() and len(os.listdir(folder / "keys")) == 8


GOOD_SHOT = {"name": "a", "scene": "scene.ply", "cage": "cage.obj", "keyframes": "keys_a.json", "out": "a.usda"}


@pytest.mark.parametrize(
    "jobs, message",
    [
        ([GOOD_SHOT], 'object with a "shots" list'),
        ({"shots": []}, 'non-empty "shots" list'),
        ({"shots": [GOOD_SHOT], "shot": 1}, "unknown field 'shot'"),
        ({"shots": [{**GOOD_SHOT, "scene": 3}]}, "shots\\[0\\].scene must be a non-empty file name"),
        ({"shots": [{k: v for k, v in GOOD_SHOT.items() if k != "out"}]}, "missing out"),
        ({"shots": [GOOD_SHOT, GOOD_SHOT]}, "shots\\[1\\].name 'a' repeats shots\\[0\\].name"),
        ({"shots": [{**GOOD_SHOT, "name": "../x"}]}, "shots\\[0\\].name must be letters"),
        ({"shots": [{**GOOD_SHOT, "interp": "cubic"}]}, "interp must be 'jacobian' or 'linear'"),
        ({"shots": [GOOD_SHOT], "options": {"iterationz": 3}}, "unknown option 'iterationz'"),
        ({"shots": [{**GOOD_SHOT, "options": {"control": "bones"}}]}, "shots\\[0\\].options: control must be one of"),
        ({"shots": [{**GOOD_SHOT, "options": {"pin_box": [0, 0, 0]}}]}, "pin_box must be 6 finite numbers"),
        ({"shots": [{**GOOD_SHOT, "options": {"proxy": "yes"}}]}, "proxy must be None, True or False"),
    ],
)
def test_jobs_reader_errors_name_the_file_and_the_entry(workdir, tmp_path, jobs, message):
    path = _write(tmp_path, "jobs.json", jobs)
    with pytest.raises(WarpcageError, match=message) as error:
        read_jobs(path)
    assert str(error.value).startswith(path + ": ") and "\n" not in str(error.value)


def test_jobs_reader_confines_every_path_and_bounds_sizes(workdir, tmp_path):
    inside = tmp_path / "project"
    inside.mkdir()
    escape = {"shots": [{**GOOD_SHOT, "scene": "../elsewhere/scene.ply"}]}
    with pytest.raises(ConfinementError, match="shots\\[0\\].scene '../elsewhere/scene.ply' climbs out"):
        read_jobs(_write(inside, "jobs.json", escape), confine=inside)
    absolute = {"shots": [{**GOOD_SHOT, "out": str(tmp_path / "a.usda")}]}
    with pytest.raises(ConfinementError, match="shots\\[0\\].out .* is an absolute path"):
        read_jobs(_write(inside, "jobs.json", absolute), confine=inside)
    with pytest.raises(ConfinementError, match="outside the confined folder"):
        read_jobs(_write(tmp_path, "jobs.json", {"shots": [GOOD_SHOT]}), confine=inside)
    read_jobs(_write(inside, "jobs.json", {"shots": [GOOD_SHOT]}), confine=inside)  # relative and inside: fine
    two = {"shots": [GOOD_SHOT, {**GOOD_SHOT, "name": "b"}]}
    with (
        limits_overridden(max_keyframes=1),
        pytest.raises(LimitError, match="shots: 2 is above the limit max_keyframes"),
    ):
        read_jobs(_write(tmp_path, "jobs.json", two))
    with limits_overridden(max_iterations=10), pytest.raises(LimitError, match="max_iterations"):
        read_jobs(_write(tmp_path, "jobs.json", {"shots": [GOOD_SHOT], "options": {"iterations": 11}}))
    with limits_overridden(max_text_bytes=64), pytest.raises(LimitError, match="max_text_bytes"):
        read_jobs(_write(tmp_path, "jobs.json", two))
    with pytest.raises(WarpcageError, match="not valid JSON|invalid JSON|JSON"):
        read_jobs(_write(tmp_path, "jobs.json", '{"shots": [}'))


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 10**6) | st.floats(allow_nan=False) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=20,
)
_FIELDS = st.sampled_from([*GOOD_SHOT, "ply_sequence", "interp", "up", "options"])


@settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    top=st.dictionaries(st.sampled_from(["shots", "keys_dir", "options", "x"]), _JSON, max_size=3),
    shot=st.dictionaries(_FIELDS, _JSON, max_size=9),
    base=st.booleans(),
)
def test_fuzz_jobs_reader_fails_only_with_one_line_project_errors(top, shot, base):
    with tempfile.TemporaryDirectory() as folder:
        data = {**top, "shots": [{**GOOD_SHOT, **shot} if base else shot]} if "shots" not in top or base else top
        path = _write(folder, "jobs.json", data)
        try:
            jobs = read_jobs(path, confine=folder)
        except WarpcageError as exc:
            assert "\n" not in str(exc)
        else:
            assert all(s.scene.startswith(os.path.realpath(folder)) for s in jobs.shots)
