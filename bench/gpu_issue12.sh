#!/usr/bin/env bash
# Issue 12's GPU runs on the device machine (warp wheel parts: ../shared/device/README.md), in two calls.
#
# Here:   bash ../shared/device/prepare-warp-parts.sh 1.20.1                  (.wA .wB .wC .wD)
#         pip download --no-deps -d .wE gsplat==1.5.3; pip download --no-deps --only-binary=:all: \
#           --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 -d .wE libigl==2.6.3 trimesh
#         git archive --format=tar --prefix=base/ <baseline commit> > .wE/base.tar     (add /.wE/ to .git/info/exclude)
# Calls, back to back (the machine stays warm 30 s): carry .wA: `mkdir -p /tmp/parts && cp .wA/* /tmp/parts/`,
# the same for .wB and .wC; then carry [.wD, .wE] and run
#   cp .wD/* /tmp/parts/ && W=$(cat .wD/WHEEL_NAME) && cat /tmp/parts/warp.part.0* > /tmp/parts/$W &&
#   python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/parts/$W .wE/*.whl &&
#   python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site . &&
#   mkdir -p /tmp/base /tmp/basepkg && tar -xf .wE/base.tar -C /tmp/base && cp -r /tmp/base/base/warpcage /tmp/basepkg/ &&
#   cp -r /tmp/base/base/kernels /tmp/basepkg/warpcage/kernels && cp -r /tmp/base/base/usd_io /tmp/basepkg/warpcage/usd_io &&
#   STEPS="raster base" bash bench/gpu_issue12.sh
# and at once a last call (no carry): STEPS="tests iteration memory" bash bench/gpu_issue12.sh
# Two calls instead (warp as one xz archive, ~99 MB, cut in two): here
#   (cd <wheel's unzipped tree without warp/examples, warp/tests> && tar -cf - . | xz -9e) | split -b 61500000 -d -a 1 - warpxz.part.
# into .wX1 (part 0) and .wX2 (part 1 + the .wE wheels); carry .wX1: `mkdir -p /tmp/parts && cp .wX1/* /tmp/parts/`;
# then carry .wX2: `cat /tmp/parts/warpxz.part.0 .wX2/warpxz.part.1 | python3 -c "import lzma, sys, tarfile;
#   tarfile.open(fileobj=lzma.open(sys.stdin.buffer), mode='r|').extractall('/tmp/site')"` and the two pip installs.
# The baseline (step base: its rasterizer and cage map benches) comes as base.tar (~5 MB), unpacked as above; it does
# not fit beside .wX2 (a call carries 64 MiB in all): send it in a call of its own, or trim .wX2's wheels.
# .wX2 also holds pyvista's ant.ply (the device has no pyvista) for step memory.
# STEPS picks what runs (raster base tests iteration coords memory, and big: 1M splats / ~1000-vertex cage / 1024²,
# breakdown: per-kernel times of one iteration); RECORD=1 appends the tables to bench/RESULTS.md (copied to $OUT). A short table is printed last.
set -u
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
out=${OUT:-/tmp/out}
mkdir -p "$out"
root=$(pwd)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
python3 -c "import warp; print('warp', warp.__version__)" >> "$out/gpu.txt" 2>&1
rec=--no-record; [ -n "${RECORD:-}" ] && rec=""
step() { local name=$1 limit=$2; shift 2; echo "== $name $(date +%T)"; (cd "$root/bench" && timeout "$limit" "$@") > "$out/$name.txt" 2>&1; echo "rc=$?" >> "$out/$name.txt"; }
for s in ${STEPS:-raster base tests iteration memory}; do
  case $s in
    raster) step raster 300 python3 bench_rasterize.py --device cuda:0 --gsplat --breakdown $rec ;;
    base) (cd /tmp/base/base/bench && PYTHONPATH=/tmp/basepkg:/tmp/site timeout 150 python3 bench_rasterize.py \
        --device cuda:0 --breakdown --no-record && PYTHONPATH=/tmp/basepkg:/tmp/site timeout 100 python3 \
        bench_coordinates.py --device cuda:0 --no-record) > "$out/base.txt" 2>&1; echo "rc=$?" >> "$out/base.txt" ;;
    tests) (cd "$root/tests" && timeout 120 python3 -m pytest -q -x -p no:cacheprovider test_rig.py test_rasterize.py \
        test_proxy.py test_deform.py test_coordinates.py test_cage_control.py test_lanes.py test_losses.py -k "cuda or graph") \
        > "$out/tests.txt" 2>&1; echo "rc=$?" >> "$out/tests.txt" ;;  # from tests/: the repo root's warpcage/ lacks kernels/
    iteration) step iteration 200 python3 bench_iteration.py --device cuda:0 --controls dnjf \
        --coordinates dense,recompute --tables float32,float16 --cuda-graph both $rec ;;
    big) step big 300 python3 bench_iteration.py --device cuda:0 --splats 1000000 --faces 1996 --resolution 1024 \
        --controls dnjf --coordinates recompute --proxy off,on --cuda-graph both --repeats 10 $rec ;;
    breakdown) step breakdown 200 python3 bench_iteration.py --device cuda:0 --controls dnjf \
        --coordinates dense,recompute --cuda-graph off --breakdown --no-record ;;
    hostprof) (cd "$root" && timeout 120 python3 .wprof/host_profile.py) > "$out/hostprof.txt" 2>&1 ;;  # ad hoc, carried
    coords) step coords 150 python3 bench_coordinates.py --device cuda:0 $rec ;;
    memory) step memory 250 python3 bench_memory.py --device cuda:0 --splats 1000000 --iterations 200 --no-usd \
        $([ -f "$root/.wX2/ant.ply" ] && echo --mesh "$root/.wX2/ant.ply") $rec ;;  # no pyvista on the device: carry its ant.ply
  esac
done
[ -n "${RECORD:-}" ] && cp "$root/bench/RESULTS.md" "$out/RESULTS.md"
for f in "$out"/*.txt; do echo "=== $f"; grep -v "^Warp\|^Module\|^ \|^$" "$f" | tail -n 30; done
