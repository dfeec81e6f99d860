"""Run a command; write its peak resident memory in MB to a file; exit with its status.

    python bench/peak.py RESULT_FILE COMMAND...

On Linux a process's peak (ru_maxrss) starts at the peak of the process it was started
from, since exec inherits the high-water mark of the memory it replaces. The benchmark
grows to gigabytes before its fits run, so each of its fits started straight from it
reported the benchmark's own peak (2.9 GB for `preview` and `paper` alike). Started from
this small process instead, a fit's figure is its own.
"""

import os
import subprocess
import sys
from pathlib import Path

if __name__ == "__main__":
    result, command = Path(sys.argv[1]), sys.argv[2:]
    child = subprocess.Popen(command)
    _, status, usage = os.wait4(child.pid, 0)
    result.write_text(f"{usage.ru_maxrss / 1024}\n")  # kB on Linux
    sys.exit(os.waitstatus_to_exitcode(status))
