#!/usr/bin/env bash
# Issue 11's GPU check, one call on the device machine (see ../shared/device/README.md for the warp wheel parts):
# the full optimisation iteration with and without the CUDA graph (this tree) beside the same bench of the
# commit before the redesign (d0d61bb, unpacked to /tmp/basepkg), and the CUDA tests of the rig and kernels.
#
# Here:   bash ../shared/device/prepare-warp-parts.sh 1.20.1      (.wA .wB .wC .wD)
#         pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#           --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .wE libigl==2.6.3 trimesh \
#           hypothesis sortedcontainers attrs && git archive --format=tar --prefix=base/ d0d61bb > .wE/base.tar
#         (add /.wE/ to .git/info/exclude)
# Calls, back to back: carry .wA: `mkdir -p /tmp/parts && cp .wA/* /tmp/parts/`; the same for .wB and .wC; then
# carry [.wD, .wE]: cp .wD/* /tmp/parts/ && W=$(cat .wD/WHEEL_NAME) && cat /tmp/parts/warp.part.0* > /tmp/parts/$W &&
#   python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/parts/$W .wE/*.whl &&
#   python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site . &&
#   mkdir -p /tmp/base /tmp/basepkg && tar -xf .wE/base.tar -C /tmp/base && cp -r /tmp/base/base/warpcage /tmp/basepkg/ &&
#   cp -r /tmp/base/base/kernels /tmp/basepkg/warpcage/kernels && cp -r /tmp/base/base/usd_io /tmp/basepkg/warpcage/usd_io &&
#   bash bench/gpu_issue11.sh
set -u
export PYTHONUNBUFFERED=1
out=${OUT:-/tmp/out}
root=$(pwd)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
PYTHONPATH=/tmp/site python3 -c "import warp; print('warp', warp.__version__)" >> "$out/gpu.txt" 2>&1
(cd bench && PYTHONPATH=/tmp/site timeout 230 python3 bench_iteration.py --device cuda:0 --controls dnjf \
    --coordinates dense,recompute --cuda-graph both --no-record) > "$out/new.txt" 2>&1; echo "rc=$?" >> "$out/new.txt"
(cd /tmp/base/base/bench && PYTHONPATH=/tmp/basepkg:/tmp/site timeout 160 python3 bench_iteration.py --device cuda:0 \
    --modes dnjf --coordinates dense,recompute --no-record) > "$out/old.txt" 2>&1; echo "rc=$?" >> "$out/old.txt"
(cd "$root" && PYTHONPATH=/tmp/site timeout 150 python3 -m pytest -q -x -p no:cacheprovider tests/test_rig.py \
    tests/test_deform.py tests/test_coordinates.py tests/test_rasterize.py -k "cuda or graph") > "$out/pytest.txt" 2>&1
echo "rc=$?" >> "$out/pytest.txt"
for f in "$out"/*.txt; do echo "=== $f"; tail -n 20 "$f"; done
