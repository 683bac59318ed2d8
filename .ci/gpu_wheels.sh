#!/usr/bin/env bash
# Run here (where PyPI is reachable) before .ci/gpu_check.sh: the GPU machine has torch, numpy, scipy,
# matplotlib and pytest (Python 3.12) but can fetch nothing, and lacks plyfile, which `import rpca_torch`
# needs, and pykdtree, the CPU backend the benchmarks compare with. Their wheels go to .whl (git-ignored
# locally), which the device call carries: carry=[".whl"], command "bash .ci/gpu_check.sh".
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >>.git/info/exclude
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl plyfile==1.1.5 pykdtree==1.4.3
ls .whl
