#!/usr/bin/env bash
# One short GPU check (under 5 minutes) for sessions lent a CUDA machine:
# the test suite on CUDA, then speed items 1, 3 and 4 on the GPU, then the neighbour searches there
# (where grid overtakes brute force: CUDA_GRID_MIN_POINTS in rpca_torch/neighbors.py).
#   bash .ci/gpu_check.sh [OUTPUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-out/gpu}}
mkdir -p "$out"
python3 -m pip install -q -e . pytest 2>&1 | tail -1
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/gpu.txt"
python3 -m pytest -q -p no:cacheprovider tests/test_cuda.py tests/test_functional.py tests/test_gradients.py tests/test_neighbors.py tests/test_grid.py tests/test_module.py 2>&1 | tee "$out/tests.txt" | tail -3
python3 benchmarks/speed.py --quick --device cuda --output "$out/speed_cuda.md" 2>&1 | tail -3
cat "$out/speed_cuda.md"
python3 benchmarks/knn_backends.py --quick --device cuda --output "$out/knn_cuda.md" 2>&1 | tail -3
cat "$out/knn_cuda.md"
