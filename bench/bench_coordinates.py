"""Benchmark: cage coordinate precomputation and per-call cage map application, dense vs recompute.

Precomputation (classification + dense φ, ψ, ∇φ, ∇ψ tables) time and memory, then ``CageMap.apply`` forward
and forward + backward (``wp.Tape``) time in both modes, for random points inside a 376-vertex / 748-face
sphere cage (the paper's 268k-Gaussian scene has a 376-vertex cage).

    python bench/bench_coordinates.py                          # CPU, 50k points
    python bench/bench_coordinates.py --device cuda:0          # GPU, 268k points (target: precompute ≤ 1 s)
    python bench/bench_coordinates.py --kind mvc --points 20000 --no-record

Cold (first-call) times include Warp's module compilation and are reported apart from warm times.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np
import trimesh
import warp as wp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from common import report, time_call  # noqa: E402

from warpcage.coordinates import CageMap, cage_coordinates, dense_coordinate_bytes  # noqa: E402


class SphereCage:
    """Convex hull of a Fibonacci sphere: exactly V vertices and 2V - 4 outward faces."""

    def __init__(self, num_vertices: int):
        i = np.arange(num_vertices) + 0.5
        polar = np.arccos(1.0 - 2.0 * i / num_vertices)
        azimuth = np.pi * (1.0 + 5.0**0.5) * i
        points = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)
        hull = trimesh.convex.convex_hull(points)
        self.vertices = np.asarray(hull.vertices, dtype=np.float64)
        self.faces = np.asarray(hull.faces, dtype=np.int32)


def random_interior_points(count: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(count, 3))
    return (d * (radius * rng.uniform(size=count) ** (1.0 / 3.0) / np.linalg.norm(d, axis=1))[:, None]).astype(
        np.float32
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device, e.g. cpu or cuda:0")
    parser.add_argument("--points", type=int, default=None, help="query points (default 50k on CPU, 268k on GPU)")
    parser.add_argument("--cage-vertices", type=int, default=376)
    parser.add_argument("--kind", choices=["green", "mvc"], default="green")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (default 3 on CPU, 20 on GPU)")
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args(argv)

    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    count = args.points or (268_000 if device.is_cuda else 50_000)
    repeats = args.repeats or (20 if device.is_cuda else 3)
    rng = np.random.default_rng(0)
    cage = SphereCage(args.cage_vertices)
    num_vertices, num_faces = len(cage.vertices), len(cage.faces)
    points = random_interior_points(count, 0.8, rng)
    deformed = cage.vertices * np.array([1.3, 0.8, 1.0]) + 0.1 * np.sin(3.0 * cage.vertices[:, [2, 0, 1]])
    deformed_wp = wp.array(deformed.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    adj_means = wp.ones(count, dtype=wp.vec3, device=device)
    adj_jac = wp.array(np.tile(np.eye(3, dtype=np.float32), (count, 1, 1)), dtype=wp.mat33, device=device)

    # Cold: module compilation + first launch, on a tiny problem.
    start = time.perf_counter()
    tiny = CageMap(points[:8], cage, kind=args.kind, coordinates="dense", device=device)
    tiny.apply(deformed)
    CageMap(points[:8], cage, kind=args.kind, coordinates="recompute", device=device).apply(deformed)
    wp.synchronize_device(device)
    cold_ms = (time.perf_counter() - start) * 1e3

    rows = []
    dense_bytes = dense_coordinate_bytes(count, num_vertices, num_faces, args.kind)

    def precompute():
        return cage_coordinates(points, cage.vertices, cage.faces, kind=args.kind, device=device)

    precompute_ms = time_call(precompute, device, warmup=1, repeats=max(1, repeats // 4))
    coords_bytes = precompute().nbytes
    rows.append(
        ["precompute φ, ψ, ∇φ, ∇ψ (incl. classification)", f"{precompute_ms:.1f}", f"{coords_bytes / 2**20:.0f} MiB"]
    )

    maps = {}
    for coordinates in ("dense", "recompute"):
        start = time.perf_counter()
        maps[coordinates] = CageMap(
            points, cage, kind=args.kind, coordinates=coordinates, memory_budget_bytes=1 << 40, device=device
        )
        wp.synchronize_device(device)
        build_ms = (time.perf_counter() - start) * 1e3
        rows.append(
            [
                f"CageMap build ({coordinates})",
                f"{build_ms:.1f}",
                f"{dense_bytes / 2**20:.0f} MiB" if coordinates == "dense" else "0 MiB",
            ]
        )

    start = time.perf_counter()
    half = maps["dense"].half_tables()
    wp.synchronize_device(device)
    rows.append(
        [
            "float16 copies of the dense tables",
            f"{(time.perf_counter() - start) * 1e3:.1f}",
            f"{half.nbytes / 2**20:.0f} MiB",
        ]
    )

    def time_apply(label: str, cage_map: CageMap, tables: str) -> None:
        """Rows for the median forward and forward+backward (on a tape) of ``cage_map.apply``."""

        def forward():
            return cage_map.apply(deformed_wp, tables=tables)

        def forward_backward():
            deformed_wp.grad.zero_()
            tape = wp.Tape()
            with tape:
                means, jacobians = cage_map.apply(deformed_wp, tables=tables)
            tape.backward(grads={means: adj_means, jacobians: adj_jac})

        for name, call in (("forward", forward), ("forward+backward", forward_backward)):
            rows.append([f"apply {name} ({label})", f"{time_call(call, device, warmup=1, repeats=repeats):.2f}", ""])

    time_apply("dense", maps["dense"], "float32")
    time_apply("dense, float16 copies", maps["dense"], "float16")
    time_apply("recompute", maps["recompute"], "float32")

    means_dense, jac_dense = maps["dense"].apply(deformed_wp)
    means_re, jac_re = maps["recompute"].apply(deformed_wp)
    diff_f = float(np.abs(means_dense.numpy() - means_re.numpy()).max())
    diff_j = float(np.abs(jac_dense.numpy() - jac_re.numpy()).max())
    means_half, jac_half = maps["dense"].apply(deformed_wp, tables="float16")
    size = float(np.abs(cage.vertices).max())
    half_f = float(np.abs(means_half.numpy() - means_dense.numpy()).max()) / size
    half_j = float(np.abs(jac_half.numpy() - jac_dense.numpy()).max())
    notes = (
        f"{args.kind} coordinates, P = {count:,} points, V = {num_vertices}, F = {num_faces}; first call "
        f"(module compile, or kernel-cache load) {cold_ms:.0f} ms; dense tables {dense_bytes / 2**30:.2f} GiB; "
        f"max |dense - recompute|: f {diff_f:.1e}, J {diff_j:.1e}; float16 copies: max |Δf| / max |cage vertex| "
        f"{half_f:.1e}, max |ΔJ| {half_j:.1e}; times are medians of {repeats} runs."
    )
    report(
        f"Cage coordinates and cage map ({args.kind}, {count:,} points, {num_vertices}-vertex cage)",
        ["stage", "time (ms)", "memory"],
        rows,
        args.device,
        notes=notes,
        append=not args.no_record,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
