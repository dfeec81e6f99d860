"""Without --threads each library runs on its own variable's count, OMP_NUM_THREADS torch's and
NUMBA_NUM_THREADS numba's, also after sampling starts numba's threads; --threads sets both.

numba's OpenMP threading layer, when it starts its threads, sets the OpenMP count torch
shares with it to numba's own: a farm job given OMP_NUM_THREADS=4 trained on every core.
Each check runs in a fresh process, since both libraries read the variables when they load.
"""

import json
import subprocess
import sys

import pytest

from core.device import usable_cpus
from tests.helpers import ROOT, TINY, cli_argv, cli_env

CPUS = usable_cpus()
# A count of 1 is told apart from the default of one thread per CPU only where there are two.
pytestmark = pytest.mark.skipif(CPUS < 2, reason="needs two CPUs to tell the counts apart")

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                    "NUMBA_THREADING_LAYER")


def env_with(**variables: str) -> dict[str, str]:
    """The children's environment with only ``variables`` of those that set threads."""
    env = {k: v for k, v in cli_env().items() if k not in THREAD_VARIABLES}
    return {**env, **variables}


def run_python(code: str, env: dict[str, str], *args: object) -> list:
    """What ``code``, run by a fresh Python in the repository with ``args``, prints: one JSON
    value a line."""
    done = subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()]


@pytest.mark.parametrize(("variables", "options", "threads"), [
    ({"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": str(CPUS)}, (), {"torch": CPUS, "numba": 1}),
    ({"OMP_NUM_THREADS": str(CPUS), "NUMBA_NUM_THREADS": str(CPUS)}, ("--threads", "1"),
     {"torch": 1, "numba": 1}),
], ids=["each-its-own", "threads-option-over-both"])
def test_a_fit_records_the_threads_its_variables_and_option_give(tmp_path, variables, options,
                                                                 threads):
    fit = subprocess.run(
        cli_argv("fit", "builtin:sphere", "--preset", TINY, "--device", "cpu",
                 "--out", tmp_path / "fit", *options),
        cwd=ROOT, env=env_with(**variables), capture_output=True, text=True, timeout=300)
    assert fit.returncode == 0, fit.stderr
    assert json.loads((tmp_path / "fit" / "report.json").read_text())["threads"] == threads


# torch and numba loaded before core and torch used first, as a program of the user's might;
# sample_sdf's kernels are numba's first parallel ones, which start its threads; then a whole
# fit in the same process.
AFTER_SAMPLING = """
import json, sys
import numba, torch
from core.cli import main
from core.device import thread_counts
from core.samples import sample_sdf
from core.schedule import load_preset
from core.shapes import builtin_mesh

print(json.dumps(torch.get_num_threads()))
sample_sdf(builtin_mesh("builtin:sphere"), load_preset(sys.argv[1]).sampling, 0)
print(json.dumps(thread_counts()))
assert main(["fit", "builtin:sphere", "--preset", sys.argv[1], "--device", "cpu",
             "--out", sys.argv[2]]) == 0
print(json.dumps(thread_counts()))
"""


def test_omp_num_threads_holds_for_torch_after_numba_starts_its_threads(tmp_path):
    out = tmp_path / "fit"
    before, sampled, finished = run_python(AFTER_SAMPLING, env_with(OMP_NUM_THREADS="1"),
                                           TINY, out)
    assert before == 1
    assert sampled == {"torch": 1, "numba": CPUS}
    # What the worker ran on to the end is what its report says it ran on.
    assert finished == json.loads((out / "report.json").read_text())["threads"] == sampled


def test_limit_threads_holds_for_torch_under_numbas_openmp_layer():
    # A user's own choice of numba's OpenMP layer, in a process that used torch before numba
    # started its threads: starting them then must not undo the limit on torch.
    code = ("import json, numba, torch\n"
            "from core.device import limit_threads, thread_counts\n"
            "torch.get_num_threads()\n"
            "limit_threads(1)\n"
            "print(json.dumps([thread_counts(), numba.threading_layer()]))\n")
    [(threads, layer)] = run_python(code, env_with(NUMBA_THREADING_LAYER="omp"))
    assert (threads, layer) == ({"torch": 1, "numba": 1}, "omp")
