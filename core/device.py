"""Which device and number format a fit runs on."""

from __future__ import annotations

import ctypes
import os
import platform
import re
import sys
from collections.abc import Mapping
from importlib.util import find_spec
from typing import TYPE_CHECKING

from .errors import UserError

# torch is imported in the functions that use it: the command line checks a device name
# before it pays the seconds torch takes to import.
if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")


def check_device_name(name: str) -> None:
    """A device torch could mean (``cuda:1`` too); whether it exists is resolve_device's."""
    if name not in DEVICES and not re.fullmatch(r"cuda:[0-9]+", name):
        raise UserError(f"unknown device {name!r} (use auto, cpu or cuda)")


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when torch can use it; asking for CUDA without it is a user error."""
    check_device_name(name)
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(
            f"--device {name} was requested but this torch ({torch.__version__}) sees no CUDA "
            "device; use --device cpu or auto"
        )
    device = torch.device(name)
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        # Else it fails at the first tensor moved there, after sampling, as an internal error.
        raise UserError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA "
                        f"device(s), cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return device


def cuda_has_fast_bf16(device: torch.device) -> bool:
    """Ampere (compute capability 8.0) or later: bf16 on tensor cores. Earlier GPUs (T4,
    V100) only emulate it, slower than fp32, though torch can make bf16 tensors there."""
    import torch

    return torch.cuda.get_device_capability(device) >= (8, 0)


def cpu_has_fast_bf16() -> bool:
    """AMX or AVX512-BF16: where bf16 matmuls run several times faster than fp32."""
    import torch

    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


def resolve_precision(name: str, device: torch.device) -> str:
    """``auto`` uses bf16 autocast only where the hardware makes it pay; else fp32."""
    if name == "auto":
        if device.type == "cuda":
            return "bf16" if cuda_has_fast_bf16(device) else "fp32"
        return "bf16" if cpu_has_fast_bf16() else "fp32"
    if name not in ("fp32", "bf16"):
        raise UserError(f"unknown precision {name!r} (use auto, fp32 or bf16)")
    return name


def emulated_bf16_warning(precision: str, device: torch.device) -> str | None:
    """What to say when bf16 was asked for on a CPU that only emulates it: it runs several
    times slower than fp32 there, which ``auto`` would have picked."""
    if precision != "bf16":
        return None
    if device.type == "cpu" and not cpu_has_fast_bf16():
        return ("this CPU has no AMX or AVX512-BF16, so bf16 is emulated and runs several "
                "times slower than fp32; precision fp32 (or auto) is faster here")
    if device.type == "cuda" and not cuda_has_fast_bf16(device):
        return ("this GPU predates Ampere (compute capability 8.0), so bf16 is emulated and "
                "runs slower than fp32; precision fp32 (or auto) is faster here")
    return None


def autocast(device: torch.device, precision: str) -> torch.autocast:
    import torch

    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity where the system has one (a container's
    or ``taskset``'s share), else all of them."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on macOS or Windows
        return os.cpu_count() or 1


def check_threads(threads: int, label: str = "--threads", least: int = 1,
                  advice: str = "") -> None:
    """Refuse ``threads`` outside ``least``..the CPUs this process may use (``label`` names
    the setting; ``advice`` ends the line). A worker inherits this process's CPUs (its
    affinity), so a caller that starts one can refuse the number before the worker would."""
    cpus = usable_cpus()
    if not least <= threads <= cpus:
        raise UserError(f"{label} must be {least}..{cpus}, the CPUs this process may use "
                        f"(got {threads}){advice}")


def limit_threads(threads: int) -> None:
    """Run torch, numba and the BLAS libraries on at most ``threads`` threads each.

    Through the variables they read when they load, which for the command line comes after
    this: numba sizes its pool by NUMBA_NUM_THREADS once and for all, and OpenMP (torch's
    threads, BLAS) reads OMP_NUM_THREADS. They replace what the environment said: the option
    is the more explicit wish.
    """
    check_threads(threads)
    # A numba loaded already has sized its pool by the variable: changed now, its next
    # compile's config reload would see a pool size other than the one it launched, and
    # refuse to compile (once the variable is put back, say). set_num_threads below does it.
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS") + (
        () if "numba" in sys.modules else ("NUMBA_NUM_THREADS",))
    for name in names:
        os.environ[name] = str(threads)
    # A caller in this process may have loaded them already; their pools are made by now.
    # numba first: its first set_num_threads starts its pool, which under its OpenMP
    # threading layer sets the OpenMP count torch runs on to numba's whole pool.
    if "numba" in sys.modules:
        numba = sys.modules["numba"]
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


# numba's threading layers, as NUMBA_THREADING_LAYER names them.
THREADING_LAYERS = ("default", "safe", "forksafe", "threadsafe", "workqueue", "omp", "tbb")


def check_thread_environment(environ: Mapping[str, str] | None = None) -> None:
    """Refuse the numba variables that numba itself would fail on mid-run, with a traceback
    of its own: a pool of no threads, a threading layer that does not exist."""
    environ = os.environ if environ is None else environ
    count, cpus = environ.get("NUMBA_NUM_THREADS"), usable_cpus()
    # More threads than CPUs oversubscribes them; tens of thousands crashed numba.
    if count is not None and not (count.strip().isdigit() and 1 <= int(count) <= cpus):
        raise UserError(f"the environment's NUMBA_NUM_THREADS={count!r} must be a whole number "
                        f"1..{cpus}, the CPUs this process may use; unset it, or give --threads")
    layer = environ.get("NUMBA_THREADING_LAYER")
    if layer is not None and layer.lower() not in THREADING_LAYERS:
        raise UserError(f"the environment's NUMBA_THREADING_LAYER={layer!r} is none of "
                        f"{', '.join(THREADING_LAYERS)}; unset it")
    if layer is not None and layer.lower() in ("tbb", "safe") and not find_spec("tbb"):
        raise UserError(f"the environment's NUMBA_THREADING_LAYER={layer!r} needs Intel TBB "
                        "(the tbb package), which this Python does not have; unset it")


def keep_freed_memory() -> bool:
    """Keep memory that torch frees in this process for its next tensors (glibc only; False
    elsewhere, where nothing changes).

    glibc serves every allocation over 32 MB with its own mmap and unmaps it when freed, and
    gives freed heap back to the system beyond 128 kB, so each training step faulted its
    activations in again page by page: 268k page faults and 0.36 s of kernel time per fp32
    step (8×512, batch 16384), 37k and 0.05 s per bf16 step, on two cores. Serving them from
    the heap and never trimming it makes a step's memory the last step's: fp32 steps 17%
    faster, bf16 about 8%. The process keeps its peak heap until it ends, which a fit's
    worker process does.
    """
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    m_trim_threshold, m_mmap_max = -1, -4  # malloc.h
    # 2**31 - 1: mallopt takes an int, and no heap top is trimmed below that.
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


def thread_counts() -> dict[str, int]:
    """How many threads torch's operations and numba's kernels run on now."""
    import numba
    import torch

    return {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()}
