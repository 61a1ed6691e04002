"""Every example script runs end to end (tiny settings) through the public API and leaves its outputs."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, cwd) -> str:
    env = dict(os.environ, WARP_QUIET="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_every_example_is_tested():
    tested = {
        "example_deform_from_sketch.py",
        "example_silhouette_template.py",
        "example_compare_modes.py",
        "example_animation.py",
        "example_fountain_lean.py",
        "example_donut_squash.py",
    }
    present = {p.name for p in EXAMPLES.glob("example_*.py")}
    assert present <= tested, present - tested


def test_deform_from_sketch(tmp_path):
    out = run_example(
        "example_deform_from_sketch.py", "--out", "o", "--iterations", "5", "--resolution", "40", cwd=tmp_path
    )
    assert "IoU" in out
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["iterations"] == 5 and (tmp_path / "o_sketch.svg").is_file()


def test_silhouette_template(tmp_path):
    out = run_example(
        "example_silhouette_template.py", "--out", "o", "--iterations", "5", "--resolution", "40", cwd=tmp_path
    )
    assert "template" in out
    assert (tmp_path / "o" / "template.svg").is_file() and (tmp_path / "o" / "edited.svg").is_file()


def test_compare_modes(tmp_path):
    out = run_example(
        "example_compare_modes.py", "--iterations", "4", "--resolution", "40", "--splats", "1500", cwd=tmp_path
    )
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("control"))
    rows = [
        line.split() for line in lines[header + 1 :] if line.split() and line.split()[0] in ("dnjf", "njf", "vertices")
    ]
    assert [r[0] for r in rows] == ["dnjf", "njf", "vertices"]
    assert all(len(r) == 6 and 0.0 <= float(r[2]) <= 1.0 for r in rows)


def test_animation(tmp_path):
    out = run_example(
        "example_animation.py", "--out", "anim.usda", "--iterations", "4", "--resolution", "40", cwd=tmp_path
    )
    assert (tmp_path / "anim.usda").is_file() and "frames" in out


def _run_capture_example(name: str, data: str, tmp_path) -> dict:
    """Run an example on a capture of ../shared/data (skipped when absent) at tiny settings; its metrics."""
    from conftest import shared_file

    args = ["--scene", str(shared_file(data)), "--out", "o", "--iterations", "15", "--resolution", "96"]
    assert "IoU" in run_example(name, *args, cwd=tmp_path)
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["iou_after"] > metrics["iou_before"]
    return metrics


def test_fountain_lean_keeps_the_lower_tiers(tmp_path):
    metrics = _run_capture_example("example_fountain_lean.py", "winter_fountain.splat", tmp_path)
    assert metrics["splats_static"] > 50_000 and metrics["pinned_cage_vertices"] > 0


def test_donut_squash(tmp_path):
    metrics = _run_capture_example("example_donut_squash.py", "donut.ply", tmp_path)
    assert metrics["n_gaussians"] == 45_624
