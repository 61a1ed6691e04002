"""Benchmark of the OpenUSD exchange: static write/read of a splat scene and a time-sampled animation export.

Scene: N random splats of SH degree 3; animation: T frames of the same splats moved and rotated per frame (as an
``Animation`` export produces them), written with ``write_usd_animation`` (positions, orientations, scales and SH
sampled per frame, extents per frame), then one frame read back and the stage validated.

Run:  python bench/bench_usd.py [--splats 100000] [--frames 100]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
from common import report

from warpcage import GaussianSplats
from warpcage.rotation import normalize_quats_wxyz
from warpcage.usd_io import read_usd_splats, validate_usd, write_usd_animation, write_usd_splats


def seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--splats", type=int, default=100_000)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    n, t = args.splats, args.frames
    splats = GaussianSplats(
        rng.normal(size=(n, 3)),
        normalize_quats_wxyz(rng.normal(size=(n, 4))),
        rng.normal(-3, 0.3, (n, 3)),
        rng.normal(size=n),
        rng.normal(0, 0.2, (n, 16, 3)),
    )
    frames = {
        "means": splats.means[None] + 0.01 * np.arange(t, dtype=np.float32)[:, None, None],
        "quats": np.repeat(splats.quats[None], t, axis=0),
        "log_scales": np.repeat(splats.log_scales[None], t, axis=0),
        "sh": np.repeat(splats.sh[None], t, axis=0) * (1.0 + 0.001 * np.arange(t))[:, None, None, None],
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        static = os.path.join(tmp, "scene.usdc")
        rows.append(
            (
                "static write .usdc",
                n,
                1,
                round(seconds(lambda: write_usd_splats(splats, static)), 3),
                round(os.path.getsize(static) / 2**20, 1),
            )
        )
        rows.append(("static read .usdc", n, 1, round(seconds(lambda: read_usd_splats(static)), 3), ""))
        anim = os.path.join(tmp, "anim.usdc")
        rows.append(
            (
                "animation write .usdc",
                n,
                t,
                round(seconds(lambda: write_usd_animation(anim, frames=frames, rest_splats=splats, fps=24)), 3),
                round(os.path.getsize(anim) / 2**20, 1),
            )
        )
        rows.append(("read one frame", n, 1, round(seconds(lambda: read_usd_splats(anim, time=t // 2)), 3), ""))
        rows.append(("validate all frames", n, t, round(seconds(lambda: validate_usd(anim)), 3), ""))
    report(
        "OpenUSD exchange (ParticleField3DGaussianSplat, SH degree 3)",
        ["operation", "splats", "frames", "seconds", "MiB"],
        rows,
        "cpu",
        append=not args.no_record,
        notes="The animation samples positions, orientations, scales and all 16×3 SH coefficients every frame "
        "(SH change when rotated), so its size is dominated by SH.",
    )


if __name__ == "__main__":
    main()
