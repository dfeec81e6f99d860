"""Which device and number format a fit runs on."""

from __future__ import annotations

import re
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
    return torch.device(name)


def cpu_has_fast_bf16() -> bool:
    """AMX or AVX512-BF16: where bf16 matmuls run several times faster than fp32."""
    import torch

    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


def resolve_precision(name: str, device: torch.device) -> str:
    """``auto`` uses bf16 autocast only where the hardware makes it pay; else fp32."""
    if name == "auto":
        import torch

        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if cpu_has_fast_bf16() else "fp32"
    if name not in ("fp32", "bf16"):
        raise UserError(f"unknown precision {name!r} (use auto, fp32 or bf16)")
    return name


def emulated_bf16_warning(precision: str, device: torch.device) -> str | None:
    """What to say when bf16 was asked for on a CPU that only emulates it: it runs several
    times slower than fp32 there, which ``auto`` would have picked."""
    if precision == "bf16" and device.type == "cpu" and not cpu_has_fast_bf16():
        return ("this CPU has no AMX or AVX512-BF16, so bf16 is emulated and runs several "
                "times slower than fp32; precision fp32 (or auto) is faster here")
    return None


def autocast(device: torch.device, precision: str) -> torch.autocast:
    import torch

    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
