#!/usr/bin/env bash
# Run the GPU benchmarks and the CUDA tests in one call on the device machine (see ../shared/device/README.md).
# Expects warp-lang (and optionally gsplat + torch) installed under /tmp/site and PYTHONPATH pointing there.
# Writes logs and the updated RESULTS.md to $OUT.
set -u
cd "$(dirname "$0")"
out=${OUT:-/tmp/out}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
step() { local name=$1 limit=$2; shift 2; echo "== $name" >&2; timeout "$limit" "$@" > "$out/$name.txt" 2>&1; echo "rc=$?" >> "$out/$name.txt"; }
step raster 180 python3 bench_rasterize.py --device cuda:0 ${GSPLAT:+--gsplat}
step iteration 140 python3 bench_iteration.py --device cuda:0
step coordinates 70 python3 bench_coordinates.py --device cuda:0
step control 30 python3 bench_cage_control.py --device cuda:0
step guidance 40 python3 bench_guidance.py --device cuda:0
(cd ../tests && step pytest 90 python3 -m pytest -q -x -k cuda test_rasterize.py test_coordinates.py test_deform.py \
    test_cage_control.py test_optimize.py test_splats.py test_guidance.py)
cp RESULTS.md "$out/RESULTS.md"
for f in "$out"/*.txt; do echo "=== $f"; tail -n 25 "$f"; done
