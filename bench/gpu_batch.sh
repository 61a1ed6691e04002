#!/usr/bin/env bash
# Run the GPU benchmarks and the CUDA tests in one call on the device machine (see ../shared/device/README.md).
#
# How this session ran it (four `run` calls back to back, the machine stays warm for 30 s between them):
#   here:   bash ../shared/device/prepare-warp-parts.sh 1.19.0 --with-gsplat
#           pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#             --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .wD \
#             libigl==2.6.3 pillow pytest pluggy iniconfig trimesh packaging onnx protobuf ml_dtypes typing_extensions
#   run 1-3 (carry .wA / .wB / .wD): mkdir -p /tmp/parts && cp .wX/* /tmp/parts/
#   run 4 (carry .wC): cp .wC/* /tmp/parts/ && W=$(cat .wC/WHEEL_NAME) && cat /tmp/parts/warp.part.0* > /tmp/$W &&
#     python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W /tmp/parts/*.whl &&
#     mkdir -p /tmp/pkg && cp -r warpcage /tmp/pkg/ && cp -r kernels /tmp/pkg/warpcage/kernels &&
#     cp -r usd_io /tmp/pkg/warpcage/usd_io && export PYTHONPATH=/tmp/pkg:/tmp/site WARPCAGE_COMMIT=<hash> GSPLAT=1 &&
#     bash bench/gpu_batch.sh
# (the /tmp/pkg copy lays out the warpcage namespace without building the project; GSPLAT=1 adds the gsplat
# comparison, whose CUDA extension builds in about 90 s.) Writes logs and the updated RESULTS.md to $OUT.
set -u
cd "$(dirname "$0")"
out=${OUT:-/tmp/out}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
step() { local name=$1 limit=$2; shift 2; echo "== $name" >&2; timeout "$limit" "$@" > "$out/$name.txt" 2>&1; echo "rc=$?" >> "$out/$name.txt"; }
step raster 180 python3 bench_rasterize.py --device cuda:0 ${GSPLAT:+--gsplat}
step iteration 240 python3 bench_iteration.py --device cuda:0  # --cuda-graph both (default): 12 rows
step coordinates 70 python3 bench_coordinates.py --device cuda:0
step control 30 python3 bench_cage_control.py --device cuda:0
step guidance 40 python3 bench_guidance.py --device cuda:0
(cd ../tests && step pytest 90 python3 -m pytest -q -x -k cuda test_rasterize.py test_coordinates.py test_deform.py \
    test_cage_control.py test_optimize.py test_splats.py test_guidance.py)
cp RESULTS.md "$out/RESULTS.md"
for f in "$out"/*.txt; do echo "=== $f"; tail -n 25 "$f"; done
