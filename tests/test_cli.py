"""The command line, run as a subprocess the way users run it: every command, its outputs and its errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from warpcage import read_ply
from warpcage.cli import build_parser
from warpcage.mesh_splats import demo_mesh

COMMANDS = [
    "info",
    "from-mesh",
    "convert",
    "camera",
    "render",
    "cage",
    "silhouette",
    "select",
    "deform",
    "animate",
    "validate",
    "demo",
]


def run_cli(*args: str, cwd=None, check: bool = True) -> subprocess.CompletedProcess:
    env = dict(os.environ, WARP_QUIET="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, "-m", "warpcage", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"warpcage {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A small scene from the bundled ant, its camera and cage, shared by the tests of this module."""
    folder = tmp_path_factory.mktemp("cli")
    import trimesh

    v, f, c = demo_mesh()
    mesh = trimesh.Trimesh(v, f, vertex_colors=(np.c_[c, np.ones(len(c))] * 255).astype(np.uint8), process=False)
    mesh.export(folder / "ant.ply")
    run_cli("from-mesh", str(folder / "ant.ply"), "--out", str(folder / "scene.ply"), "-n", "1500")
    run_cli(
        "camera",
        str(folder / "scene.ply"),
        "--out",
        str(folder / "cam.json"),
        "--up",
        "y",
        "--width",
        "48",
        "--height",
        "40",
        "--elevation",
        "0",
    )
    run_cli(
        "silhouette",
        str(folder / "scene.ply"),
        "--camera",
        str(folder / "cam.json"),
        "--out",
        str(folder / "sil.png"),
        "--svg",
        str(folder / "sil.svg"),
        "--json",
        str(folder / "sil.json"),
    )
    out = run_cli("cage", str(folder / "scene.ply"), "--out", str(folder / "cage.obj"), "--faces", "300").stdout
    assert "wrote cage" in out and "ok" in out.lower()
    return folder


def test_help_for_every_command(capsys):
    out = run_cli("--help").stdout  # the installed entry point, once
    for command in COMMANDS:  # each command's help from the parser itself: a process each took 25 s
        assert command in out
        with pytest.raises(SystemExit) as stop:
            build_parser().parse_args([command, "--help"])
        assert stop.value.code == 0
        assert "usage: warpcage " + command in capsys.readouterr().out


def test_info_and_convert_round_trip(workdir):
    out = run_cli("info", str(workdir / "scene.ply")).stdout
    assert "splats:       1500" in out and "SH degree:    0" in out and "problems:     none found" in out
    for ext in (".splat", ".usda"):
        run_cli("convert", str(workdir / "scene.ply"), "--out", str(workdir / f"scene{ext}"))
        assert "splats:       1500" in run_cli("info", str(workdir / f"scene{ext}")).stdout
    assert run_cli("validate", str(workdir / "scene.usda"), check=False).returncode == 0


def test_from_mesh_keeps_vertex_colours(workdir):
    splats = read_ply(workdir / "scene.ply")
    assert len(splats) == 1500
    rgb = splats.sh[:, 0] * 0.28209479177387814 + 0.5
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0 and np.ptp(rgb[:, 1]) > 0.2  # the gradient colours survived


def test_render_and_silhouette(workdir):
    from PIL import Image

    run_cli(
        "render",
        str(workdir / "scene.ply"),
        "--camera",
        str(workdir / "cam.json"),
        "--out",
        str(workdir / "r.png"),
        "--alpha",
        str(workdir / "a.png"),
        "--depth",
        str(workdir / "d.png"),
    )
    assert Image.open(workdir / "r.png").size == (48, 40)
    alpha = np.asarray(Image.open(workdir / "a.png"))
    assert 0.05 < (alpha > 127).mean() < 0.9
    assert Image.open(workdir / "d.png").mode.startswith("I")  # 16-bit depth
    assert json.loads((workdir / "sil.json").read_text())["width"] == 48
    assert "<path" in (workdir / "sil.svg").read_text()


def test_cage_and_deform(workdir):
    out_dir = workdir / "deform"
    run_cli(
        "deform",
        str(workdir / "scene.ply"),
        "--camera",
        str(workdir / "cam.json"),
        "--sketch",
        str(workdir / "sil.svg"),
        "--cage",
        str(workdir / "cage.obj"),
        "--out",
        str(out_dir),
        "--iterations",
        "3",
        "--control",
        "njf",
        "--coordinates",
        "recompute",
        "--outside",
        "rigid",
        "--quiet",
    )
    for name in (
        "deformed.ply",
        "deformed.usda",
        "cage_rest.obj",
        "cage_deformed.obj",
        "before.png",
        "after.png",
        "overlay.png",
        "loss.png",
        "metrics.json",
        "target.png",
    ):
        assert (out_dir / name).is_file(), name
    metrics = json.loads((out_dir / "metrics.json").read_text())
    for key in (
        "iou_before",
        "iou_after",
        "sil_loss_before",
        "sil_loss_after",
        "iterations",
        "seconds",
        "device",
        "control",
        "coordinates",
        "cuda_graph",
        "n_gaussians",
        "cage_vertices",
        "flipped_cage_faces",
        "needle_splats",
    ):
        assert key in metrics, key
    assert metrics["iou_before"] > 0.9  # the sketch is the scene's own silhouette
    assert (metrics["control"], metrics["coordinates"]) == ("njf", "recompute")
    assert run_cli("validate", str(out_dir / "deformed.usda"), check=False).returncode == 0


def test_flags_speak_the_api_words():
    """``--control`` offers exactly the API's parametrisations (the CLI spells them out to start fast)."""
    from typing import get_args

    from warpcage.cage_control import ControlMode
    from warpcage.cli import _CONTROLS, build_parser
    from warpcage.coordinates import CoordinatesMode, OutsidePolicy

    assert tuple(_CONTROLS) == get_args(ControlMode)
    parser = build_parser()
    for command in ("deform", "animate"):
        sub = next(a for a in parser._actions if a.dest == "command").choices[command]
        choices = {a.dest: tuple(a.choices or ()) for a in sub._actions}
        assert choices["control"] == get_args(ControlMode)
        assert choices["coordinates"] == get_args(CoordinatesMode)
        assert choices["outside"] == get_args(OutsidePolicy)
        assert "mode" not in choices


def test_demo_small(tmp_path):
    out = run_cli(
        "demo",
        "--scene",
        "ant",
        "--out",
        str(tmp_path / "demo"),
        "-n",
        "1500",
        "--iterations",
        "8",
        "--resolution",
        "48",
    ).stdout
    assert "IoU" in out and "overlay.png" in out
    metrics = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert metrics["iterations"] == 8 and metrics["iou_after"] > metrics["iou_before"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["info", "missing.ply"], "cannot open"),
        (["render", "{scene}", "--camera", "missing.json", "--out", "x.png"], "camera file does not exist"),
        (["deform", "{scene}", "--camera", "{cam}", "--sketch", "nope.png", "--out", "o"], "nope.png"),
        (["convert", "{scene}", "--out", "x.abc"], "extension"),
    ],
)
def test_errors_are_one_line_without_traceback(workdir, args, message):
    args = [a.format(scene=workdir / "scene.ply", cam=workdir / "cam.json") for a in args]
    proc = run_cli(*args, cwd=workdir, check=False)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("warpcage: error:")]
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_animate(workdir):
    from warpcage.usd_io import read_usd_time_codes

    keys = {"fps": 12, "rest_frame": 0, "keys": [{"frame": 3, "camera": "cam.json", "sketch": "sil.svg"}]}
    (workdir / "keys.json").write_text(json.dumps(keys))
    out = run_cli(
        "animate",
        str(workdir / "scene.ply"),
        "--keyframes",
        str(workdir / "keys.json"),
        "--out",
        str(workdir / "anim.usda"),
        "--cage",
        str(workdir / "cage.obj"),
        "--iterations",
        "3",
        "--ply-sequence",
        str(workdir / "frames"),
        "--quiet",
    ).stdout
    assert "wrote 4 frames" in out
    np.testing.assert_array_equal(read_usd_time_codes(workdir / "anim.usda"), [0, 1, 2, 3])
    assert len(list((workdir / "frames").glob("frame_*.ply"))) == 4
    assert run_cli("validate", str(workdir / "anim.usda"), check=False).returncode == 0


def _deep_json(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize(
    "args, message, status",
    [
        (["render", "{scene}", "--camera", "{cam}", "--out", "x.png", "--device", "cuda:7"], "not a device", 1),
        (["render", "{scene}", "--camera", "{cam}", "--out", "x.png", "--device", "gpu!"], "not a device", 1),
        (["camera", "{scene}", "--out", "c.json", "--width", "0"], "positive integer", 2),
        (["camera", "{scene}", "--out", "c.json", "--width", "١٢"], "positive integer", 2),
        (["camera", "{scene}", "--out", "c.json", "--fov", "nan"], "expected a number", 2),
        (["from-mesh", "{scene}", "--out", "m.ply", "-n", "-5"], "positive integer", 2),
        (["from-mesh", "{scene}", "--out", "m.ply", "-n", "10000000000"], "max_mesh_samples", 2),
        (["info", "{scene}", "--limit", "max_nothing=3"], "unknown limit", 2),
        (["convert", "{scene}", "--out", "{scene}"], "would overwrite the input", 1),
        (["render", "{scene}", "--camera", "{cam}", "--out", "a.png", "--alpha", "a.png"], "same file", 1),
        (["render", "{scene}", "--camera", "{cam}", "--out", "{cam}"], "would overwrite the input", 1),
        (["info", "{scene}", "--confine", "{elsewhere}"], "outside the confined folder", 1),
        (["render", "{scene}", "--camera", "{deep}", "--out", "x.png"], "deep.json", 1),
    ],
)
def test_every_failure_is_exactly_one_line(workdir, tmp_path, args, message, status):
    (tmp_path / "deep.json").write_text(_deep_json(100_000))
    args = [
        a.format(scene=workdir / "scene.ply", cam=workdir / "cam.json", elsewhere=tmp_path, deep=tmp_path / "deep.json")
        for a in args
    ]
    before = (workdir / "scene.ply").read_bytes()
    proc = run_cli(*args, cwd=tmp_path, check=False)
    assert proc.returncode == status, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warpcage: error: ") and message in lines[0], proc.stderr
    assert (workdir / "scene.ply").read_bytes() == before
    assert not (tmp_path / "x.png").exists()


def test_warp_stays_quiet_and_warnings_are_one_line_each(workdir, tmp_path):
    from warpcage.scene_io import read_ply, write_ply

    splats = read_ply(workdir / "scene.ply")
    splats.opacity_logits[:3] = np.inf  # read back as clamped, with one warning naming the file
    write_ply(splats, tmp_path / "inf.ply")
    env = {k: v for k, v in os.environ.items() if k not in ("WARP_QUIET", "PYTHONWARNINGS")}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "warpcage",
            "render",
            str(tmp_path / "inf.ply"),
            "--camera",
            str(workdir / "cam.json"),
            "--out",
            str(tmp_path / "r.png"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Warp" not in proc.stdout + proc.stderr and "Module" not in proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"warpcage: warning: {tmp_path / 'inf.ply'}: ") and ".py:" not in lines[0]
    debug = subprocess.run(
        [sys.executable, "-m", "warpcage", "--debug", "info", str(workdir / "scene.ply")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert "Warp " in debug.stdout + debug.stderr  # --debug shows Warp's banner


def test_deform_says_when_it_recomputes_and_when_it_uses_a_proxy(workdir, tmp_path):
    """A budget the dense tables exceed gives one ``note`` line; ``--proxy on`` one line naming the proxy."""
    from warpcage import splats_from_mesh, write_ply

    v, f, c = demo_mesh()
    write_ply(splats_from_mesh(v, f, n=9000, colors=c, seed=3), tmp_path / "big.ply")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    env["WARP_QUIET"] = "1"
    args = ["--camera", str(workdir / "cam.json"), "--sketch", str(workdir / "sil.svg"), "--iterations", "2"]
    proc = subprocess.run(
        [sys.executable, "-m", "warpcage", "deform", str(tmp_path / "big.ply"), *args, "--out", str(tmp_path / "a")]
        + ["--memory-budget", "0.000001", "--proxy", "on", "--faces", "300", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    notes = [line for line in proc.stderr.splitlines() if line.startswith("warpcage: note: ")]
    assert len(notes) == 1 and "recomputed every step" in notes[0] and "--memory-budget" in notes[0], proc.stderr
    assert "proxy: " in proc.stdout and "of 9,000 splats" in proc.stdout, proc.stdout
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert metrics["coordinates"] == "recompute" and 0 < metrics["proxy_splats"] <= 4500
    assert metrics["n_gaussians_deformed"] == 9000
    off = run_cli("deform", str(workdir / "scene.ply"), *args, "--out", str(tmp_path / "b"), "--proxy", "off")
    assert "proxy: " not in off.stdout
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["proxy_splats"] == 0


def test_up_takes_a_negative_axis_as_its_own_word(workdir, tmp_path):
    """``--up -y`` means the same as ``--up=-y`` (argparse alone reads ``-y`` as an option)."""
    scene = str(workdir / "scene.ply")
    run_cli("camera", scene, "--out", str(tmp_path / "a.json"), "--up", "-y")
    run_cli("camera", scene, "--out", str(tmp_path / "b.json"), "--up=-y")
    assert json.loads((tmp_path / "a.json").read_text()) == json.loads((tmp_path / "b.json").read_text())
    from warpcage.cli import _attach_axis_values

    assert _attach_axis_values(["camera", "s.ply", "--up", "-z", "--up", "x"]) == [
        "camera",
        "s.ply",
        "--up=-z",
        "--up=x",
    ]
    assert _attach_axis_values(["camera", "--up", "--width", "9"]) == ["camera", "--up", "--width", "9"]


def test_info_tells_the_effective_sh_degree(workdir, tmp_path):
    from warpcage import GaussianSplats, write_ply

    splats = read_ply(workdir / "scene.ply")
    sh = np.zeros((len(splats), 16, 3), dtype=np.float32)
    sh[:, 0] = splats.sh[:, 0]
    flat = GaussianSplats(splats.means, splats.quats, splats.log_scales, splats.opacity_logits, sh)
    write_ply(flat, tmp_path / "sh3.ply")
    out = run_cli("info", str(tmp_path / "sh3.ply")).stdout
    assert "SH degree:    3 (16 coefficients per channel), 0 effective (higher bands all zero)" in out
    sh[5, 6] = 0.1  # one band-2 coefficient
    write_ply(
        GaussianSplats(splats.means, splats.quats, splats.log_scales, splats.opacity_logits, sh), tmp_path / "b.ply"
    )
    assert "2 effective" in run_cli("info", str(tmp_path / "b.ply")).stdout


def test_convert_records_the_up_axis_in_usd_only(workdir, tmp_path):
    from pxr import Usd, UsdGeom

    scene = str(workdir / "scene.ply")
    run_cli("convert", scene, "--out", str(tmp_path / "z.usda"), "--up", "z")
    assert UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(tmp_path / "z.usda"))) == "Z"
    run_cli("convert", scene, "--out", str(tmp_path / "y.usda"))
    assert UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(tmp_path / "y.usda"))) == "Y"
    proc = run_cli("convert", scene, "--out", str(tmp_path / "a.ply"), "--up", "-y", check=False)
    assert proc.returncode == 1 and "record no up axis" in proc.stderr
    assert not (tmp_path / "a.ply").exists()


def test_select_then_deform_keeps_the_rest_still(workdir, tmp_path):
    """``select --box`` → ``deform --select``: the cage wraps the selected part, everything outside it comes back
    bit for bit in deformed.ply, and the metrics count the selected and static splats."""
    splats = read_ply(workdir / "scene.ply")
    lo, hi = splats.means.min(axis=0), splats.means.max(axis=0)
    cut = lo[2] + 0.6 * (hi[2] - lo[2])  # the front 40 % along z
    box = [*(lo - 1.0), hi[0] + 1.0, hi[1] + 1.0, hi[2] + 1.0]
    box[2] = cut
    sel = tmp_path / "sel.json"
    out = run_cli("select", str(workdir / "scene.ply"), "--out", str(sel), "--box", *[f"{v:.6f}" for v in box])
    count = int((splats.means[:, 2] >= np.float32(f"{cut:.6f}")).sum())
    assert f"selected {count:,} of {len(splats):,} splats" in out.stdout
    args = ["--camera", str(workdir / "cam.json"), "--sketch", str(workdir / "sil.svg"), "--iterations", "3"]
    run_cli(
        "deform",
        str(workdir / "scene.ply"),
        *args,
        "--select",
        str(sel),
        "--faces",
        "300",
        "--out",
        str(tmp_path / "d"),
    )
    metrics = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert metrics["splats_selected"] == count and metrics["splats_static"] > 0.3 * len(splats)
    deformed = read_ply(tmp_path / "d" / "deformed.ply")
    moved = np.any(deformed.means != splats.means, axis=1)
    assert moved.sum() <= len(splats) - metrics["splats_static"]
    behind = splats.means[:, 2] < cut - 0.2 * (hi[2] - lo[2])  # well outside the cage around the front part
    assert behind.any() and not moved[behind].any()
    np.testing.assert_array_equal(deformed.quats[behind], splats.quats[behind])
    np.testing.assert_array_equal(deformed.log_scales[behind], splats.log_scales[behind])
    wrong = run_cli(
        "cage", str(workdir / "scene.ply"), "--select", str(workdir / "sil.json"), "--out", "c.obj", check=False
    )
    assert wrong.returncode == 1 and "not a selection file" in wrong.stderr


def test_deform_pins_the_cage_vertices_in_a_box(workdir, tmp_path):
    import trimesh

    cage = trimesh.load(workdir / "cage.obj", process=False)
    lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
    top = lo[1] + 0.3 * (hi[1] - lo[1])  # the bottom 30 % along y
    box = [f"{v:.6f}" for v in (*(lo - 1.0), hi[0] + 1.0, top, hi[2] + 1.0)]
    args = ["--camera", str(workdir / "cam.json"), "--sketch", str(workdir / "sil.svg"), "--iterations", "5"]
    out = run_cli(
        "deform",
        str(workdir / "scene.ply"),
        *args,
        "--cage",
        str(workdir / "cage.obj"),
        "--outside",
        "rigid",
        "--pin-box",
        *box,
        "--out",
        str(tmp_path / "d"),
    )
    pinned = cage.vertices[:, 1] <= np.float64(box[4])
    assert f"pinning {int(pinned.sum())} of {len(cage.vertices)} cage vertices" in out.stdout
    metrics = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert metrics["pinned_cage_vertices"] == int(pinned.sum()) > 0
    deformed = trimesh.load(tmp_path / "d" / "cage_deformed.obj", process=False)
    np.testing.assert_allclose(deformed.vertices[pinned], cage.vertices[pinned], atol=1e-5)


def test_info_reports_quaternions_normalised_on_reading(workdir, tmp_path):
    from warpcage import GaussianSplats, write_ply

    splats = read_ply(workdir / "scene.ply")
    quats = splats.quats.copy()
    quats[:10] *= 2.0  # written as is: a file with unnormalised quaternions
    raw = GaussianSplats(splats.means, splats.quats, splats.log_scales, splats.opacity_logits, splats.sh)
    raw.quats[:] = quats  # bypass the constructor's checks only for the file content
    write_ply(raw, tmp_path / "q.ply")
    out = run_cli("info", str(tmp_path / "q.ply")).stdout
    assert "note:         10 of 1,500 quaternions were not unit length in the file (norms 1 to 2)" in out
    assert "quaternions were not unit length" not in run_cli("info", str(workdir / "scene.ply")).stdout


def test_animate_a_selected_part_with_pins(workdir, tmp_path):
    splats = read_ply(workdir / "scene.ply")
    lo, hi = splats.means.min(axis=0), splats.means.max(axis=0)
    cut = lo[2] + 0.6 * (hi[2] - lo[2])
    sel = tmp_path / "sel.json"
    box = [f"{v:.6f}" for v in (lo[0] - 1, lo[1] - 1, cut, hi[0] + 1, hi[1] + 1, hi[2] + 1)]
    run_cli("select", str(workdir / "scene.ply"), "--out", str(sel), "--box", *box)
    keys = {"fps": 12, "rest_frame": 0, "keys": [{"frame": 2, "camera": "cam.json", "sketch": "sil.svg"}]}
    (workdir / "keys_part.json").write_text(json.dumps(keys))
    pin = [f"{v:.6f}" for v in (lo[0] - 2, lo[1] - 2, lo[2] - 2, hi[0] + 2, hi[1] + 2, cut + 0.05 * (hi[2] - lo[2]))]
    out = run_cli(
        "animate", str(workdir / "scene.ply"), "--keyframes", str(workdir / "keys_part.json"),
        "--out", str(tmp_path / "anim.usda"), "--iterations", "3", "--faces", "300", "--select", str(sel),
        "--pin-box", *pin, "--ply-sequence", str(tmp_path / "frames"), "--quiet",
    ).stdout  # fmt: skip
    assert "pinning" in out and "wrote 3 frames" in out
    last = read_ply(sorted((tmp_path / "frames").glob("frame_*.ply"))[-1])
    behind = splats.means[:, 2] < cut - 0.2 * (hi[2] - lo[2])
    assert behind.any()
    np.testing.assert_array_equal(last.means[behind], splats.means[behind])
