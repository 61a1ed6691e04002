"""Benchmark of the differentiable splat rasterizer (forward, forward+backward), optionally against gsplat.

Scenes are random splats in the cube [-1, 1]³ seen from 3 units away with a 50° vertical FOV (so the cube fills
the image): linear scales log-uniform in [σ/5, σ] (σ = 0.02, and 0.05 for the dense 1M-splat case), random unit
quaternions, opacities sigmoid(U(-2, 2)),
degree-3 SH with DC ~ N(0, 0.5) and higher bands ~ N(0, 0.1). Times are medians between device
synchronisations of a reused ``Rasterizer`` (the optimisation-loop path, one int32 read back per call); the
first call (module load / compile) is reported apart. Forward+backward = tape forward + ``tape.backward`` with
unit gradients on rgb, alpha and depth + ``tape.zero()``. On CUDA a "graph" column replays forward+backward of a
sync-free Rasterizer from a CUDA graph.

``--gsplat`` (GPU machine only; needs torch and gsplat 1.5.3) times ``gsplat.rasterization`` on the same scenes
in the same process (quats/scales input, ``render_mode="RGB"`` unless ``--gsplat-mode``; forward+backward =
``(rgb.sum() + alpha.sum()).backward()``) and reports the largest pixel difference between the two renders, and
gsplat's GPU time (its kernels summed from torch's profiler) against warpcage's graph replay: the comparison that a
slow host does not skew.
``--breakdown`` prints per-kernel CUDA times of one forward+backward.

Run:  python bench/bench_rasterize.py --device cuda:0 [--gsplat]      (or --device cpu; --no-record to skip RESULTS.md)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp

wp.config.quiet = True

from common import report, time_call  # noqa: E402

from warpcage.camera import Camera  # noqa: E402
from warpcage.rendering import Rasterizer, rasterize  # noqa: E402
from warpcage.rotation import quat_wxyz_to_matrix  # noqa: E402

#: (splat count, width, height, largest linear scale) → repeats of the warm timings. The last GPU case is the dense
#: one: 2.5× larger splats, tens of millions of (tile, splat) pairs.
CPU_CASES = {
    (20_000, 256, 256, 0.02): 3,
    (20_000, 512, 512, 0.02): 3,
    (100_000, 256, 256, 0.02): 2,
    (100_000, 512, 512, 0.02): 2,
}
GPU_CASES = {
    (100_000, 512, 512, 0.02): 50,
    (268_000, 512, 512, 0.02): 50,
    (268_000, 1024, 1024, 0.02): 30,
    (1_000_000, 1920, 1080, 0.02): 20,
    (1_000_000, 1920, 1080, 0.05): 10,
}
SH_DEGREE = 3


def random_scene(n: int, seed: int = 0, largest_scale: float = 0.02) -> dict:
    """Host float32 arrays of a random splat scene in [-1, 1]³ (see the module docstring; linear scales
    log-uniform in [largest_scale / 5, largest_scale])."""
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    scales = np.exp(rng.uniform(np.log(largest_scale / 5.0), np.log(largest_scale), (n, 3)))
    rot = quat_wxyz_to_matrix(quats)
    covs = np.einsum("nij,nj,nkj->nik", rot, scales**2, rot)
    sh = rng.normal(size=(n, (SH_DEGREE + 1) ** 2, 3)) * 0.1
    sh[:, 0] = rng.normal(size=(n, 3)) * 0.5
    return {
        "means": rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32),
        "quats": quats.astype(np.float32),
        "scales": scales.astype(np.float32),
        "covs": covs.astype(np.float32),
        "opacities": (1.0 / (1.0 + np.exp(-rng.uniform(-2.0, 2.0, n)))).astype(np.float32),
        "sh": sh.astype(np.float32),
    }


def scene_camera(width: int, height: int) -> Camera:
    return Camera.look_at([0.0, 0.0, -3.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], width, height, 50.0)


class WarpCase:
    """Device arrays, a Rasterizer and unit output gradients for one benchmark case."""

    def __init__(self, scene: dict, cam: Camera, device: str, *, sync_free: bool = False):
        kw = {"device": device, "requires_grad": True}
        self.inputs = (
            wp.array(scene["means"], dtype=wp.vec3, **kw),
            wp.array(scene["covs"], dtype=wp.mat33, **kw),
            wp.array(scene["opacities"], dtype=wp.float32, **kw),
            wp.array(scene["sh"], dtype=wp.vec3, **kw),
        )
        self.cam = cam
        self.plan = Rasterizer(sync_free=sync_free)
        shape = (cam.height, cam.width)
        self.adj = (
            wp.ones(shape, dtype=wp.vec3, device=device),
            wp.ones(shape, dtype=float, device=device),
            wp.ones(shape, dtype=float, device=device),
        )

    def forward(self):
        return self.plan(*self.inputs, self.cam, sh_degree=SH_DEGREE)

    def one_shot_forward(self):
        return rasterize(*self.inputs, self.cam, sh_degree=SH_DEGREE)

    def forward_backward(self) -> None:
        tape = wp.Tape()
        with tape:
            out = self.forward()
        tape.backward(grads={out.rgb: self.adj[0], out.alpha: self.adj[1], out.depth: self.adj[2]})
        tape.zero()


def graph_time(case: WarpCase, device: str, repeats: int) -> str:
    """Median ms of a sync-free forward+backward replayed from a CUDA graph ("n/a" on the CPU)."""
    if not wp.get_device(device).is_cuda:
        return "n/a"
    try:
        for _ in range(4):  # size the pair buffers before capture
            case.forward()
            if not case.plan.overflowed():
                break
        with wp.ScopedCapture(device=device) as capture:
            case.forward_backward()
        if case.plan.overflowed():
            return "n/a (overflow)"
    except Exception as error:  # capture needs the CUDA mempool; report instead of failing the benchmark
        return f"n/a ({type(error).__name__})"
    return f"{time_call(lambda: wp.capture_launch(capture.graph), device, repeats=repeats):.3f}"


def torch_device_ms(fn, repeats: int) -> float:
    """GPU time per call of ``fn`` (a torch CUDA workload): the summed durations of its kernels, memsets and copies
    in torch's profiler trace, i.e. what it takes on a host fast enough to keep the GPU busy; nan when the
    profiler is unavailable."""
    import json
    import os
    import tempfile

    import torch
    from torch.profiler import ProfilerActivity, profile

    try:
        fn()
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            for _ in range(repeats):
                fn()
            torch.cuda.synchronize()
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, "trace.json")
            prof.export_chrome_trace(path)
            with open(path) as trace:
                events = json.load(trace)["traceEvents"]
    except Exception as error:  # noqa: BLE001 — a profiler problem must not end the benchmark
        print(f"torch profiler unavailable: {type(error).__name__}: {error}")
        return float("nan")
    busy_us = sum(
        float(e.get("dur", 0.0))
        for e in events
        if e.get("ph") == "X" and e.get("cat") in ("kernel", "gpu_memset", "gpu_memcpy")
    )
    if busy_us <= 0.0:  # a trace without device events: no GPU time to report
        print("torch profiler recorded no kernels")
        return float("nan")
    return busy_us / 1e3 / repeats


def gsplat_times(
    scene: dict, cam: Camera, warp_rgb: np.ndarray, repeats: int, mode: str, packed: bool
) -> tuple[float, float, float, float]:
    """(forward ms, forward+backward ms, max |rgb_gsplat − rgb_warp|, forward+backward GPU ms) for gsplat on the
    same scene."""
    import gsplat
    import torch

    dev = torch.device("cuda:0")
    means = torch.tensor(scene["means"], device=dev, requires_grad=True)
    quats = torch.tensor(scene["quats"], device=dev, requires_grad=True)  # gsplat quats are (w, x, y, z)
    scales = torch.tensor(scene["scales"], device=dev, requires_grad=True)
    opacities = torch.tensor(scene["opacities"], device=dev, requires_grad=True)
    sh = torch.tensor(scene["sh"], device=dev, requires_grad=True)
    viewmats = torch.tensor(cam.world_to_camera, dtype=torch.float32, device=dev)[None]
    ks = torch.tensor(cam.intrinsics, dtype=torch.float32, device=dev)[None]

    def forward():
        return gsplat.rasterization(
            means,
            quats,
            scales,
            opacities,
            sh,
            viewmats,
            ks,
            cam.width,
            cam.height,
            sh_degree=SH_DEGREE,
            render_mode=mode,
            packed=packed,
        )

    def forward_backward():
        colors, alphas, _ = forward()
        (colors.sum() + alphas.sum()).backward()
        for t in (means, quats, scales, opacities, sh):
            t.grad = None

    def timed(fn):
        for _ in range(3):
            fn()
        torch.cuda.synchronize()
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            torch.cuda.synchronize()
            samples.append((time.perf_counter() - start) * 1e3)
        return sorted(samples)[len(samples) // 2]

    with torch.no_grad():
        rgb = forward()[0][0, ..., :3].cpu().numpy()
    with torch.no_grad():  # gsplat's fastest forward (warpcage's forward runs without a tape too)
        forward_ms = timed(forward)
    return (
        forward_ms,
        timed(forward_backward),
        float(np.abs(rgb - warp_rgb).max()),
        torch_device_ms(forward_backward, repeats),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="Warp device (default: Warp's default device)")
    parser.add_argument("--gsplat", action="store_true", help="also time gsplat 1.5.3 (torch, CUDA only)")
    parser.add_argument("--gsplat-mode", default="RGB", help="gsplat render_mode (RGB, RGB+D, ...)")
    parser.add_argument("--breakdown", action="store_true", help="print per-kernel CUDA times")
    parser.add_argument("--cases", default=None, help="comma-separated NxWxH list overriding the default cases")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)
    wp.init()
    device = str(wp.get_device(args.device))
    is_cuda = wp.get_device(device).is_cuda
    cases = GPU_CASES if is_cuda else CPU_CASES
    if args.cases:
        default_repeats = 20 if is_cuda else 2
        cases = {}
        for item in args.cases.split(","):
            n, w, h, *scale = item.split("x")
            cases[(int(n), int(w), int(h), float(scale[0]) if scale else 0.02)] = default_repeats

    rows = []
    for (n, width, height, largest_scale), repeats in cases.items():
        scene = random_scene(n, largest_scale=largest_scale)
        cam = scene_camera(width, height)
        if is_cuda:
            wp.synchronize_device(device)
            base_mem = wp.get_mempool_used_mem_current(device)
        case = WarpCase(scene, cam, device)
        wp.synchronize_device(device)
        start = time.perf_counter()
        out = case.forward()
        wp.synchronize_device(device)
        cold_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        case.forward_backward()
        wp.synchronize_device(device)
        cold_ms += (time.perf_counter() - start) * 1e3
        fwd = time_call(case.forward, device, warmup=1, repeats=repeats)
        fwd_bwd = time_call(case.forward_backward, device, warmup=1, repeats=repeats)
        one_shot = time_call(case.one_shot_forward, device, warmup=1, repeats=repeats)
        out = case.forward()
        pairs = out.num_intersections
        warp_rgb = out.numpy().rgb
        peak = f"{(wp.get_mempool_used_mem_high(device) - base_mem) / 2**20:.0f}" if is_cuda else "n/a"
        graph = graph_time(WarpCase(scene, cam, device, sync_free=True), device, repeats)
        row = [
            f"{n:,}",
            f"{width}×{height}",
            f"{largest_scale:g}",
            f"{pairs:,}",
            f"{cold_ms:.0f}",
            fwd,
            fwd_bwd,
            graph,
            one_shot,
            peak,
        ]
        if args.gsplat:
            timings = [gsplat_times(scene, cam, warp_rgb, repeats, args.gsplat_mode, p) for p in (True, False)]
            for g_fwd, g_fwd_bwd, _, g_gpu in timings:
                row += [g_fwd, g_fwd_bwd, f"{g_gpu:.3f}"]
            best_fwd = min(t[0] for t in timings)  # each ratio against gsplat's faster setting for that pass
            best_fwd_bwd = min(t[1] for t in timings)
            measured_gpu = [t[3] for t in timings if t[3] == t[3]]  # the settings whose GPU time was measured
            best_gpu = min(measured_gpu) if measured_gpu else float("nan")
            row += [f"{fwd / best_fwd:.2f}", f"{fwd_bwd / best_fwd_bwd:.2f}"]
            has_ratio = graph[0].isdigit() and measured_gpu
            row += [f"{float(graph) / best_gpu:.2f}" if has_ratio else "n/a", f"{timings[0][2]:.1e}"]
        rows.append(row)
        print(" | ".join(str(v) for v in row), flush=True)
        if args.breakdown and is_cuda:
            wp.timing_begin(cuda_filter=wp.TIMING_ALL)
            case.forward_backward()
            wp.timing_print(wp.timing_end())
        del case, out

    columns = [
        "N",
        "image",
        "largest σ",
        "pairs",
        "first call ms",
        "fwd ms",
        "fwd+bwd ms",
        "graph fwd+bwd ms",
        "one-shot rasterize() fwd ms",
        "peak MiB",
    ]
    if args.gsplat:
        columns += [
            "gsplat packed fwd ms",
            "gsplat packed fwd+bwd ms",
            "gsplat packed fwd+bwd GPU ms",
            "gsplat unpacked fwd ms",
            "gsplat unpacked fwd+bwd ms",
            "gsplat unpacked fwd+bwd GPU ms",
            "fwd / gsplat best",
            "fwd+bwd / gsplat best",
            "graph / gsplat best GPU",
            "max |Δrgb|",
        ]
    report(
        "Rasterizer (bench_rasterize.py)",
        columns,
        rows,
        device,
        notes="Random splats in [-1,1]³, SH degree 3, camera 3 units away, 50° FOV. 'first call' = first "
        "forward + first forward+backward (includes module load/compile). fwd/fwd+bwd: reused "
        "Rasterizer, one int32 readback per call. 'graph' = sync-free Rasterizer, CUDA-graph replay. "
        "'one-shot' = warpcage.rasterize() per call. 'peak MiB' = Warp mempool high-water mark above the "
        "scene's own arrays (CUDA). gsplat 1.5.3 runs in the same process with packed=True and packed=False at "
        "the same SH degree (its forward under torch.no_grad); each ratio is against the faster of the two for that "
        "pass. 'GPU ms' = gsplat's kernels, memsets and copies summed from torch's profiler (its time on a host that "
        "keeps the GPU busy; gsplat's Python launches ~115 kernels a forward+backward, so a slow host slows its wall "
        "time); 'graph / gsplat best GPU' sets warpcage's graph replay (gaps between kernels included) against it.",
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
