"""The trainer's process keeps freed memory for its next tensors (glibc)."""

import platform
import resource

import pytest
import torch

from core.device import keep_freed_memory


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="a glibc setting")
def test_large_tensors_reuse_freed_memory_without_page_faults():
    assert keep_freed_memory()
    # 32 MB: glibc would map each one afresh and unmap it when freed. The heap takes a few
    # rounds to hold a free block of the size with torch's alignment.
    for _ in range(8):
        torch.ones(2**23).sum()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        torch.ones(2**23).sum()
    # Faulted in afresh, each would cost 8192 faults of 4 kB pages.
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 8192
