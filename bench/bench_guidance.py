"""Overhead of Zero123 score distillation per optimisation iteration, excluding the diffusion models' own time.

The models are the exact weight-free oracles of ``warpcage.guidance.oracle`` (a few tiny ONNX ops), so what is
measured is warpcage's side of the guidance: rendering the extra views (forward + backward), one device→host
readback per view, host resampling, VAE/UNet feeds and CFG/x̂0 arithmetic in numpy, the target upload and the
image-loss kernel. The oracle models' own time (``GuidanceModels.seconds``, wall time inside ``session.run``) is
subtracted; with real Zero123-XL graphs add their measured time per call on top.

Scene: N flat splats sampled on a unit sphere (``splats_from_mesh``), an icosphere cage (162 vertices, 320
faces), ``dnjf`` control, sketch camera at distance 4.5; both deformers share one ``CageRig``. Columns: a plain
Deformer step; the step with ``loss_terms=[SDSLoss]`` (V views at S×S, guidance scale 5 → batch 2V through the
UNet); the oracle model time; overhead = with − plain − model; overhead per view; the host part of the targets
(numpy, outside onnxruntime). Both steps launch kernel by kernel (``cuda_graph=False``: the SDS step cannot be a
CUDA graph, so the plain one is not either). Times are medians between device synchronisations
(bench/common.time_call).

Run:  python bench/bench_guidance.py --device cuda:0     (or --device cpu; --no-record to skip RESULTS.md)
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

import numpy as np
import trimesh
import warp as wp

wp.config.quiet = True

from common import report, time_call  # noqa: E402

from warpcage.cage import Cage  # noqa: E402
from warpcage.camera import Camera  # noqa: E402
from warpcage.guidance import ScoreDistillation, SDSLoss  # noqa: E402
from warpcage.guidance.oracle import write_oracle_model  # noqa: E402
from warpcage.mesh_splats import splats_from_mesh  # noqa: E402
from warpcage.optimize import Deformer  # noqa: E402
from warpcage.rig import CageRig  # noqa: E402

#: (splats, views, view size) → repeats of the warm timings.
CPU_CASES = {(2_000, 1, 64): 5, (2_000, 4, 64): 5, (2_000, 4, 128): 3}
GPU_CASES = {(100_000, 1, 256): 20, (100_000, 4, 256): 20, (268_000, 4, 256): 10}


def _scene(n: int):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    splats = splats_from_mesh(
        sphere.vertices, sphere.faces, n=n, seed=0, colors=np.tile([0.8, 0.3, 0.2], (len(sphere.vertices), 1))
    )
    cage_mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.4)
    return splats, Cage(cage_mesh.vertices, cage_mesh.faces)


def run_case(n: int, views: int, size: int, repeats: int, device: str, model_root: pathlib.Path) -> list:
    """Time one case; returns the table row."""
    splats, cage = _scene(n)
    camera = Camera.look_at([0, 0, -4.5], [0, 0, 0], [0, 1, 0], size, size, 49.1)
    target = np.zeros((size, size), np.float32)
    target[size // 4 : 3 * size // 4, size // 4 : 3 * size // 4] = 1.0
    model_dir = model_root / f"zero123_{size}"
    if not model_dir.exists():
        write_oracle_model(model_dir, resolution=(size, size), downsampling=8)
    sd = ScoreDistillation(
        model_dir,
        reference_image=np.ones((size, size, 3)),
        reference_camera=camera,
        guidance_scale=5.0,
        views_per_iteration=views,
        seed=0,
    )
    host = {"seconds": 0.0}
    targets = sd.targets

    def timed_targets(*args, **kwargs):  # host side of the guidance: resampling, feeds, CFG/x̂0, decode
        began = time.perf_counter()
        result = targets(*args, **kwargs)
        host["seconds"] += time.perf_counter() - began
        return result

    sd.targets = timed_targets
    rig = CageRig(splats, cage, device=device)
    plain = Deformer(rig, camera, target, cuda_graph=False)
    guided = Deformer(rig, camera, target, loss_terms=[SDSLoss(sd, weight=1000.0)], cuda_graph=False)
    plain_ms = time_call(plain.step, device, repeats=repeats)
    warmup = 2
    for role in sd.models.seconds:
        sd.models.seconds[role] = 0.0
    host["seconds"] = 0.0
    guided_ms = time_call(guided.step, device, warmup=warmup, repeats=repeats)
    calls = warmup + repeats
    model_ms = sd.models.model_seconds * 1e3 / calls
    host_ms = host["seconds"] * 1e3 / calls - model_ms
    overhead = guided_ms - plain_ms - model_ms
    return [n, views, f"{size}x{size}", plain_ms, guided_ms, model_ms, overhead, overhead / views, host_ms]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="Warp device (default: Warp's default device)")
    parser.add_argument("--cases", default=None, help="comma-separated NxVxS list (splats x views x size)")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)
    device = str(wp.get_device(args.device))
    if args.cases:
        cases = {tuple(int(v) for v in c.split("x")): 5 for c in args.cases.split(",")}
    else:
        cases = GPU_CASES if wp.get_device(device).is_cuda else CPU_CASES
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for (n, views, size), repeats in cases.items():
            rows.append(run_case(n, views, size, repeats, device, pathlib.Path(tmp)))
            print(rows[-1], flush=True)
    report(
        "Score-distillation overhead per iteration (oracle Zero123, model time excluded)",
        [
            "splats",
            "views",
            "view size",
            "plain step ms",
            "step + SDS ms",
            "oracle model ms",
            "overhead ms",
            "overhead / view ms",
            "host targets ms",
        ],
        rows,
        device,
        notes="Overhead = (step + SDS) − plain step − time inside onnxruntime; it covers the extra renders "
        "(forward + backward), one readback per view, host resampling and CFG math, target upload and "
        "the loss kernel. 'host targets' is the part spent in ScoreDistillation.targets outside "
        "onnxruntime (numpy resampling, feeds, CFG and x̂0 arithmetic). Each view renders the iteration's "
        "deformed splats once more (no second cage map). Guidance scale 5 (2V UNet batch), dnjf control, "
        "162-vertex cage, both steps without CUDA graph.",
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
