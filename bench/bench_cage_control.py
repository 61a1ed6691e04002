"""Benchmark of cage control (decomposed NJF) and the cage Poisson solve.

For cages of about 400, 1500 and 4000 vertices (a decimated icosphere, stretched) it reports:
construction time (host float64 factorisation of L and the dense pseudo-inverse, upload included), the
first forward call (module load / compile), and the warm forward and forward+backward times of the
``dnjf`` control (targets → rhs → dense product; backward = the same product + per-face adjoint), plus
forward+backward replayed from a CUDA graph on CUDA devices.

Run:  python bench/bench_cage_control.py --device cuda:0      (or --device cpu; --no-record to skip RESULTS.md)
"""

from __future__ import annotations

import argparse
import time

import igl
import numpy as np
import trimesh
import warp as wp

wp.config.quiet = True

from common import report, time_call  # noqa: E402

from warpcage.cage_control import CageControl  # noqa: E402

#: Cage sizes (target vertex counts) → repeats of the warm timings.
SIZES = {400: 20, 1500: 10, 4000: 5}


def make_cage(vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed genus-0 cage with about ``vertex_count`` vertices (decimated, anisotropically stretched)."""
    sphere = trimesh.creation.icosphere(subdivisions=5)
    vertices, faces = np.asarray(sphere.vertices, np.float64), np.asarray(sphere.faces, np.int64)
    if vertex_count < len(vertices):
        vertices, faces = igl.decimate(vertices, faces, 2 * vertex_count - 4)[:2]
    return np.asarray(vertices) * [1.0, 0.6, 1.4], np.asarray(faces, np.int32)


def forward_backward(control: CageControl, loss: wp.array) -> None:
    loss.zero_()
    tape = wp.Tape()
    with tape:
        vertices = control.deformed_vertices()
        control.add_laplacian_smoothness(loss, vertices)
        control.add_rotation_smoothness(loss, weight=0.1)
    tape.backward(loss)
    tape.zero()


def graph_time(control: CageControl, loss: wp.array, device: str, repeats: int) -> str:
    """Median ms of forward+backward replayed from a CUDA graph, or ``n/a`` where graphs are unavailable."""
    if not wp.get_device(device).is_cuda:
        return "n/a"
    try:
        with wp.ScopedCapture(device=device) as capture:
            forward_backward(control, loss)
    except Exception as error:  # capture needs the CUDA mempool; report instead of failing the benchmark
        return f"n/a ({type(error).__name__})"
    return f"{time_call(lambda: wp.capture_launch(capture.graph), device, repeats=repeats):.3f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="Warp device (default: Warp's default device)")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)
    wp.init()
    device = str(wp.get_device(args.device))

    rows = []
    for target, repeats in SIZES.items():
        vertices, faces = make_cage(target)
        wp.synchronize_device(device)
        start = time.perf_counter()
        control = CageControl(vertices, faces, control="dnjf", device=device)
        wp.synchronize_device(device)
        construct_s = time.perf_counter() - start

        start = time.perf_counter()
        control.deformed_vertices()
        wp.synchronize_device(device)
        first_ms = (time.perf_counter() - start) * 1e3

        loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
        forward_ms = time_call(control.deformed_vertices, device, repeats=repeats)
        solve_ms = time_call(lambda: control.solver.solve(control.solver.rest_jacobians), device, repeats=repeats)
        both_ms = time_call(lambda: forward_backward(control, loss), device, repeats=repeats)
        rows.append(
            [
                len(vertices),
                len(faces),
                construct_s,
                first_ms,
                solve_ms,
                forward_ms,
                both_ms,
                graph_time(control, loss, device, repeats),
                f"{4 * len(vertices) ** 2 / 2**20:.1f}",
            ]
        )

    report(
        "Cage control (dnjf) and Poisson solve",
        [
            "V",
            "F",
            "construct s",
            "first call ms",
            "solve ms",
            "forward ms",
            "fwd+bwd ms",
            "fwd+bwd graph ms",
            "L⁺ MiB",
        ],
        rows,
        device,
        notes="construct = igl.grad + sparse LU + dense float64 Cholesky inverse + upload; forward = 6D "
        "rotation/stretch targets + Poisson solve; fwd+bwd adds Laplacian + rotation smoothness "
        "losses, tape.backward and tape.zero.",
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
