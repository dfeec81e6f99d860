#!/usr/bin/env bash
# The GPU checks in one run, for a machine whose Python has torch with CUDA (no Blender
# needed, nor the project's .venv): the CUDA tests, then the benchmark on CUDA.
#
#   bash bench/gpu.sh [OUT]     # OUT (default out/gpu): gpu.txt, tests.log, bench.log, bench.json
#
# PYTHON picks the Python (default python3); it needs torch, numba, scipy, scikit-image,
# trimesh, libigl and pytest. Exits 2 where that Python's torch sees no CUDA device, else
# non-zero where the tests or the benchmark failed.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/gpu}
py=${PYTHON:-python3}
if ! "$py" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())' 2>/dev/null; then
    echo "error: $py has no torch that sees a CUDA device (set PYTHON to one that has)" >&2
    exit 2
fi
mkdir -p "$out"
export PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  "$py" -c 'import sys, torch; print(sys.version.split()[0], "torch", torch.__version__)'
} > "$out/gpu.txt" 2>&1
cat "$out/gpu.txt"
"$py" -m pytest -q -p no:cacheprovider tests/test_cuda.py 2>&1 | tee "$out/tests.log"
tests=${PIPESTATUS[0]}
"$py" bench/run.py --device cuda --json "$out/bench.json" 2>&1 | tee "$out/bench.log"
bench=${PIPESTATUS[0]}
exit $((tests || bench))
