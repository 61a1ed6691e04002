"""Outputs never damage data: atomic files with the umask's permissions, links written through, inputs never
overwritten, output folders all or nothing (also across a SIGKILL), stale temporaries cleaned."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from warpcage.atomic_file import (
    OutputFolder,
    atomic_output,
    atomic_output_path,
    check_outputs,
    default_file_mode,
    recover_output_folder,
)
from warpcage.errors import OutputError


@pytest.fixture
def umask():
    """Set a umask for one test and restore the previous one after it."""
    saved = os.umask(0o022)
    os.umask(saved)

    def set_mask(mask: int) -> None:
        os.umask(mask)

    yield set_mask
    os.umask(saved)


def _listing(folder) -> dict[str, bytes]:
    """Every entry of a folder (hidden ones too) → its bytes (folders → b'<dir>')."""
    out = {}
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        out[name] = b"<dir>" if os.path.isdir(path) else open(path, "rb").read()
    return out


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


# ---------------------------------------------------------------------------------------------- atomic files
@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_new_files_get_the_umask_permissions(tmp_path, umask, mask):
    umask(mask)
    assert default_file_mode() == 0o666 & ~mask
    with atomic_output(tmp_path / "a.bin") as handle:
        handle.write(b"x")
    with atomic_output_path(tmp_path / "b.usda") as tmp:
        with open(tmp, "w") as handle:
            handle.write("#usda 1.0\n")
        os.chmod(tmp, 0o600)  # a library that creates its file with its own mode
    for name in ("a.bin", "b.usda"):
        assert os.stat(tmp_path / name).st_mode & 0o777 == 0o666 & ~mask


def test_a_symlinked_output_is_written_through(tmp_path):
    real = tmp_path / "store" / "real.json"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "out.json"
    link.symlink_to(real)
    with atomic_output(link, "w") as handle:
        handle.write("new")
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["out.json", "store"]  # no temporary left anywhere
    assert os.listdir(real.parent) == ["real.json"]


def test_a_failed_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "scene.ply"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as handle:
            handle.write(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["scene.ply"]


def test_unwritable_targets_name_the_target_not_a_temporary(tmp_path):
    (tmp_path / "folder.ply").mkdir()
    with pytest.raises(OutputError, match="folder.ply: is a folder"):
        with atomic_output(tmp_path / "folder.ply"):
            pass
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError) as info:
        with atomic_output(tmp_path / "file" / "out.ply"):
            pass
    assert str(info.value).startswith(str(tmp_path / "file" / "out.ply")) and "warpcage-tmp" not in str(info.value)
    if os.path.isdir("/proc/self"):  # a folder nobody may create files in, not even root
        with pytest.raises(OutputError) as info:
            with atomic_output("/proc/self/out.ply"):
                pass
        assert str(info.value).startswith("/proc/self/out.ply:") and "warpcage-tmp" not in str(info.value)


# ---------------------------------------------------------------------------------------------- input checks
def test_outputs_that_are_inputs_are_refused(tmp_path):
    scene = tmp_path / "scene.ply"
    scene.write_bytes(b"scene")
    with pytest.raises(OutputError, match="would overwrite the input"):
        check_outputs({"--out": str(scene)}, [str(scene)])
    with pytest.raises(OutputError, match="would overwrite the input"):  # the same file by another path
        check_outputs({"--out": str(tmp_path / "sub" / ".." / "scene.ply")}, [str(scene)])
    (tmp_path / "link.ply").symlink_to(scene)
    with pytest.raises(OutputError, match="would overwrite the input"):
        check_outputs({"--out": str(tmp_path / "link.ply")}, [str(scene)])
    os.link(scene, tmp_path / "hard.ply")
    with pytest.raises(OutputError, match="would overwrite the input"):
        check_outputs({"--out": str(tmp_path / "hard.ply")}, [str(scene)])
    with pytest.raises(OutputError, match="are the same file"):
        check_outputs({"--out": str(tmp_path / "a.png"), "--alpha": str(tmp_path / "a.png")}, [])
    with pytest.raises(OutputError, match="is a folder"):
        check_outputs({"--out": str(tmp_path)}, [])
    check_outputs({"--out": str(tmp_path / "new.ply"), "--depth": None}, [str(scene)])  # fine
    assert scene.read_bytes() == b"scene"


# ---------------------------------------------------------------------------------------------- folders
def test_output_folder_is_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old a")
    (out / "b.txt").write_text("old b")
    (out / "notes.md").write_text("the user's own file")
    before = _listing(out)
    with pytest.raises(RuntimeError):
        with OutputFolder(out, ["a.txt", "b.txt", "c.txt"]) as folder:
            with open(folder.path("a.txt"), "w") as handle:
                handle.write("new a")
            raise RuntimeError("failed half way")
    assert _listing(out) == before
    with OutputFolder(out, ["a.txt", "b.txt", "c.txt"]) as folder:
        for name in ("a.txt", "c.txt"):
            with atomic_output(folder.path(name), "w") as handle:
                handle.write("new " + name[0])
    # b.txt was the earlier run's; this run wrote none, so it is gone: the folder holds exactly this run
    assert _listing(out) == {"a.txt": b"new a", "c.txt": b"new c", "notes.md": b"the user's own file"}


def test_a_failed_run_removes_the_folder_it_created(tmp_path):
    with pytest.raises(RuntimeError):
        with OutputFolder(tmp_path / "fresh", ["a.txt"]) as folder:
            open(folder.path("a.txt"), "w").close()
            raise RuntimeError
    assert not (tmp_path / "fresh").exists()


def test_recovery_rolls_killed_runs_back_or_forward(tmp_path):
    from warpcage import atomic_file

    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old a")
    host, pid = atomic_file._host(), _dead_pid()
    # a run killed while writing (no journal): its files are removed, the folder keeps the old outputs
    writing = out / f".warpcage-tmp-{host}-{pid}-0000aaaa"
    writing.mkdir()
    (writing / "a.txt").write_text("half")
    stale_file = out / f".a.warpcage-tmp-{host}-{pid}-0000bbbb"
    stale_file.write_text("half a")
    # a run killed while moving its files into place (journal written, a.txt not yet moved)
    moving = out / f".warpcage-tmp-{host}-{pid}-0000cccc"
    moving.mkdir()
    (moving / "b.txt").write_text("new b")
    (moving / "COMMIT.json").write_text(json.dumps({"write": ["a.txt", "b.txt"], "remove": []}))
    (out / "a.txt").write_text("new a")  # moved already
    # a live process's temporaries are never touched
    live = out / f".x.warpcage-tmp-{host}-{os.getpid()}-0000dddd"
    live.write_text("mine")
    done = recover_output_folder(out)
    assert len(done) == 3
    assert _listing(out) == {"a.txt": b"new a", "b.txt": b"new b", live.name: b"mine"}


# ---------------------------------------------------------------------------------------------- killed CLI runs
def _run_killed(driver: str, tmp_path) -> subprocess.CompletedProcess:
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(driver))
    proc = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, PYTHONWARNINGS="ignore"),
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    return proc


def _small_scene(folder) -> str:
    from warpcage.mesh_splats import demo_mesh, splats_from_mesh
    from warpcage.scene_io import write_ply

    v, f, c = demo_mesh()
    path = os.path.join(folder, "scene.ply")
    write_ply(splats_from_mesh(v, f, n=600, colors=c, seed=0), path)
    return path


def test_convert_killed_mid_write_keeps_the_old_file(tmp_path):
    scene = _small_scene(tmp_path)
    out = tmp_path / "out" / "scene.splat"
    out.parent.mkdir()
    out.write_bytes(b"the previous conversion")
    _run_killed(
        f"""
        import os, signal
        real_fsync = os.fsync
        def killed(fd):  # the new file is written in full, but not yet renamed over the target
            os.kill(os.getpid(), signal.SIGKILL)
        os.fsync = killed
        from warpcage.cli import main
        main(["convert", {scene!r}, "--out", {str(out)!r}])
    """,
        tmp_path,
    )
    assert out.read_bytes() == b"the previous conversion"
    leftovers = [n for n in os.listdir(out.parent) if n != "scene.splat"]
    assert leftovers and all("warpcage-tmp" in n for n in leftovers)
    from warpcage.cli import main

    assert main(["convert", scene, "--out", str(out)]) == 0  # the next run cleans up and writes
    assert os.listdir(out.parent) == ["scene.splat"] and out.read_bytes()[:4] != b"the "


@pytest.fixture(scope="module")
def deform_inputs(tmp_path_factory):
    """A tiny scene, camera, sketch and cage for CLI deform runs."""
    from warpcage.cli import main

    folder = str(tmp_path_factory.mktemp("deform_inputs"))
    scene = _small_scene(folder)
    cam, sketch, cage = (os.path.join(folder, n) for n in ("cam.json", "sketch.png", "cage.obj"))
    assert main(["camera", scene, "--out", cam, "--up", "y", "--width", "32", "--height", "32"]) == 0
    assert main(["silhouette", scene, "--camera", cam, "--out", sketch]) == 0
    assert main(["cage", scene, "--out", cage, "--faces", "200"]) == 0
    return ["deform", scene, "--camera", cam, "--sketch", sketch, "--cage", cage, "--iterations", "3", "--quiet"]


@pytest.mark.parametrize("kill_in", ["writing", "moving"])
def test_deform_killed_mid_output_leaves_no_mixed_folder(tmp_path, deform_inputs, kill_in):
    from warpcage.cli import main
    from warpcage.outputs import OUTPUT_FILES

    out = tmp_path / "out"
    out.mkdir()
    for name in OUTPUT_FILES:
        (out / name).write_bytes(b"previous run: " + name.encode())
    (out / "reference.png").write_bytes(b"previous guided run")
    previous = _listing(out)
    hook = (
        "import warpcage.outputs as o\n        o.write_loss_plot = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)"
        if kill_in == "writing"
        else "import warpcage.atomic_file as af\n        real = af._move_into_place\n        count = [0]\n"
        "        def moving(*a):\n            count[0] += 1\n"
        "            if count[0] == 4: os.kill(os.getpid(), signal.SIGKILL)\n            real(*a)\n"
        "        af._move_into_place = moving"
    )
    _run_killed(
        f"""
        import os, signal
        {hook}
        from warpcage.cli import main
        main({[*deform_inputs, "--out", str(out)]!r})
    """,
        tmp_path,
    )
    visible = {k: v for k, v in _listing(out).items() if not k.startswith(".")}
    if kill_in == "writing":
        assert visible == previous  # not one file of the killed run is visible
    else:
        assert visible != previous  # killed half way through moving: the next run must finish the move
    assert main([*deform_inputs, "--out", str(out)]) == 0  # recovers, then writes a complete new run
    after = _listing(out)
    assert sorted(after) == sorted(OUTPUT_FILES)  # reference.png of the earlier run is gone, no temporaries
    assert all(not v.startswith(b"previous run") for v in after.values())
    metrics = json.loads(after["metrics.json"])
    assert metrics["iterations"] >= 1 and np.isfinite(metrics["iou_after"])


def test_deform_refuses_to_write_over_its_inputs_before_any_work(tmp_path, deform_inputs):
    from warpcage.cli import main

    scene = deform_inputs[1]
    folder = os.path.dirname(scene)
    link_dir = tmp_path / "out"
    link_dir.mkdir()
    (link_dir / "deformed.ply").symlink_to(scene)
    before = open(scene, "rb").read()
    assert main([*deform_inputs, "--out", str(link_dir)]) == 1
    assert open(scene, "rb").read() == before
    a_file = tmp_path / "not_a_folder"
    a_file.write_text("x")
    assert main([*deform_inputs, "--out", str(a_file)]) == 1
    assert a_file.read_text() == "x" and os.path.isdir(folder)


def test_an_output_may_not_overwrite_a_usd_sublayer(tmp_path):
    from warpcage.cli import main
    from warpcage.scene_io import load_scene, save_scene

    splats = load_scene(_small_scene(tmp_path))
    save_scene(splats, tmp_path / "layer.usda")
    (tmp_path / "shot.usda").write_text("#usda 1.0\n(\n    subLayers = [@./layer.usda@]\n)\n")
    before = (tmp_path / "layer.usda").read_bytes()
    assert main(["convert", str(tmp_path / "shot.usda"), "--out", str(tmp_path / "layer.usda")]) == 1
    assert (tmp_path / "layer.usda").read_bytes() == before
    assert main(["convert", str(tmp_path / "shot.usda"), "--out", str(tmp_path / "flat.ply")]) == 0
    assert len(load_scene(tmp_path / "flat.ply")) == len(splats)
