"""What the trust guarantees cost: sketch rasterisation memory, the lossless host factorisation, confined USD reads.

Run: ``python bench/bench_trust.py [--no-record]``. CPU only (these paths run on the host). Rows:

* sketch rasterisation of a random closed polyline at 512² — time and tracemalloc peak, which must stay
  O(pixels + edges) (the scanline fill it replaced took 6 GB for 10k vertices);
* ``factor_linear_maps`` (identity-exact J·R·S factorisation of deformed splats) against the lossy
  float32-Σ eigen route it replaced, per splat count;
* reading a USD crate stage with and without ``confine=`` (the confined read first reads binary layers in a
  child process, so a corrupt file cannot crash the caller).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import report  # noqa: E402


def _seconds(fn, repeats: int = 3) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return sorted(samples)[len(samples) // 2]


def sketch_rows(vertex_counts) -> list:
    from warpcage.sketch import rasterize_loops

    rows = []
    rng = np.random.default_rng(0)
    for n in vertex_counts:
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = 200 * (0.6 + 0.4 * rng.uniform(size=n))
        loop = np.c_[256 + radius * np.cos(angles), 256 + radius * np.sin(angles)]
        tracemalloc.start()
        start = time.perf_counter()
        coverage = rasterize_loops([loop], 512, 512)
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rows.append(
            [
                "sketch 512², star polygon",
                f"{n:,} vertices",
                seconds,
                f"{peak / 2**20:.0f} MiB",
                f"coverage {coverage.mean():.3f}",
            ]
        )
    return rows


def factor_rows(counts) -> list:
    from warpcage.rotation import quat_wxyz_to_matrix
    from warpcage.splats import GaussianSplats, factor_linear_maps

    rows = []
    rng = np.random.default_rng(1)
    for n in counts:
        quats = rng.normal(size=(n, 4))
        log_scales = rng.uniform(-16, -2, size=(n, 3))  # flat splats included (scales down to 1e-7)
        jacobians = np.eye(3) + 0.05 * rng.normal(size=(n, 3, 3))
        exact = _seconds(lambda: factor_linear_maps(quats, log_scales, jacobians), repeats=1)
        r = quat_wxyz_to_matrix(quats / np.linalg.norm(quats, axis=1, keepdims=True))
        m = jacobians @ r * np.exp(log_scales)[:, None, :]
        sigma = (m @ np.swapaxes(m, 1, 2)).astype(np.float32).astype(np.float64)
        means = np.zeros((n, 3))
        lossy = _seconds(
            lambda: GaussianSplats.from_covariances(means, sigma, np.zeros(n), np.zeros((n, 1, 3))), repeats=1
        )
        rows.append(["factor J·R·S (float64 Jacobi)", f"{n:,} splats", exact, "", f"eigen route {lossy:.3f} s"])
    return rows


def usd_rows() -> list:
    from warpcage.scene_io import load_scene, save_scene
    from warpcage.splats import GaussianSplats

    rng = np.random.default_rng(2)
    n = 100_000
    splats = GaussianSplats(
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.normal(size=(n, 4)).astype(np.float32),
        rng.uniform(-5, -2, size=(n, 3)).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        rng.normal(size=(n, 16, 3)).astype(np.float32),
    )
    with tempfile.TemporaryDirectory() as folder:
        # two copies, each read once and cold (no layer registry, no canary memo): a like-for-like comparison
        plain_path, confined_path = os.path.join(folder, "plain.usdc"), os.path.join(folder, "confined.usdc")
        save_scene(splats, plain_path)
        save_scene(splats, confined_path)
        size = os.path.getsize(plain_path) / 1e6
        plain = _seconds(lambda: load_scene(plain_path), repeats=1)
        confined = _seconds(lambda: load_scene(confined_path, confine=folder), repeats=1)
    return [
        ["USD crate read", f"{n:,} splats SH3 ({size:.0f} MB)", plain, "", "unconfined"],
        ["USD crate read", f"{n:,} splats SH3 ({size:.0f} MB)", confined, "", "confined (crash canary)"],
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    args = parser.parse_args()
    rows = sketch_rows([1_000, 10_000, 50_000]) + factor_rows([100_000, 268_000]) + usd_rows()
    report(
        "Cost of the trust guarantees (host paths)",
        ["what", "size", "seconds", "peak Python memory", "note"],
        rows,
        "cpu",
        append=not args.no_record,
        notes="Sketch memory is tracemalloc's peak during rasterize_loops; times are medians of 3 runs "
        "(factorisation and USD reads: one cold run each, on two copies of one file). The confined read's "
        "extra time is the child process that reads binary layers first.",
    )


if __name__ == "__main__":
    main()
