#!/usr/bin/env bash
# The GPU checks in one run, for a machine whose Python has torch with CUDA (no Blender
# needed, nor the project's .venv): the CUDA tests, then the benchmark on CUDA.
#
#   bash bench/gpu.sh [OUT [BENCH ARGS...]]   # OUT (default out/gpu): gpu.txt, tests.log,
#                                             # bench.log, bench.json
#
# PYTHON picks the Python (default python3); it needs torch, numba, scipy, scikit-image,
# trimesh, libigl and pytest. BENCH ARGS go to bench/run.py (--skip-paper, --only ...).
# Exits 2 where that Python's torch sees no CUDA device or a package is missing, else
# non-zero where the tests or the benchmark failed.
set -uo pipefail
out=$(realpath -m "${1:-out/gpu}")  # from where it was called
cd "$(dirname "$0")/.."
py=${PYTHON:-python3}
if ! "$py" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())' 2>/dev/null; then
    echo "error: $py has no torch that sees a CUDA device (set PYTHON to one that has)" >&2
    exit 2
fi
# Every package, before minutes of tests: a missing one would show as collection errors.
if ! missing=$("$py" -c '
import importlib.util, sys
names = ("numba", "scipy", "skimage", "trimesh", "igl", "pytest")
missing = [n for n in names if importlib.util.find_spec(n) is None]
print(" ".join(missing))
sys.exit(bool(missing))' 2>&1); then
    echo "error: $py lacks $missing (requirements.txt has the versions)" >&2
    exit 2
fi
mkdir -p "$out"
export PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  "$py" -c 'import sys, torch; print(sys.version.split()[0], "torch", torch.__version__)'
  "$py" -c 'import numpy, numba, scipy, skimage, trimesh, igl
print(*(m.__name__ + " " + getattr(m, "__version__", "?")
        for m in (numpy, numba, scipy, skimage, trimesh, igl)))'
} > "$out/gpu.txt" 2>&1
cat "$out/gpu.txt"
"$py" -m pytest -q -p no:cacheprovider tests/test_cuda.py 2>&1 | tee "$out/tests.log"
tests=${PIPESTATUS[0]}
"$py" bench/run.py --device cuda --json "$out/bench.json" "${@:2}" 2>&1 | tee "$out/bench.log"
bench=${PIPESTATUS[0]}
exit $((tests || bench))
