"""Keep freed memory in the process, so that torch's CPU tensors do not page-fault on every allocation.

Torch allocates a CPU tensor with the C library's ``malloc`` and has no caching allocator of its
own on the CPU. glibc serves a block above its mmap threshold (128 KiB at the start) with a fresh
``mmap`` and gives it back to the kernel when freed, and it trims the top of its heap whenever
more than its trim threshold lies free there; either way the next tensor of that size touches new
pages, and each first touch is a page fault. This project's batched work is many calls over
tensors of 0.1-10 MB (``[1024, 101]`` float32 is 400 KB): counted on the STL benchmark's exact
step (Loop spec, B = 1,024, one thread; ``tests/test_memory.py``), glibc's defaults cost 160-1,330
minor page faults per step (up to 2-4 ms of system time on a busy machine); with the settings below,
under 50. :func:`keep_freed_memory` raises both thresholds (``mallopt``), so freed blocks stay in the
process and are reused. The cost is memory: the process keeps up to ``trim_threshold`` of freed
heap instead of returning it, so its resident size stays near its peak.

Process-wide, so dscrl never does it on import: the command-line entry points (``dscrl train``,
``eval``, ``quickstart``, ``reproduce``; the example scripts and benchmarks) call it. A script of
your own calls it once at the start. Elsewhere than Linux with glibc it does nothing, and so it
does where the environment sets ``DSCRL_KEEP_FREED_MEMORY=0`` (glibc's defaults stay).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

__all__ = ["keep_freed_memory"]

# glibc's <malloc.h> parameter numbers for mallopt.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_GLIBC_MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc's own ceiling of its adaptive threshold (64-bit)

_applied: tuple[int, int] | None = None


def keep_freed_memory(trim_threshold: int = 2**30, mmap_threshold: int = _GLIBC_MMAP_THRESHOLD_MAX) -> bool:
    """Let glibc keep freed memory for reuse: blocks below ``mmap_threshold`` bytes come from the
    heap (not a fresh ``mmap`` each), and up to ``trim_threshold`` bytes of free heap stay in the
    process. Returns whether the settings were applied (False where the C library is not glibc or
    ``DSCRL_KEEP_FREED_MEMORY=0`` is set).

    Example:
        >>> from dscrl.memory import keep_freed_memory
        >>> keep_freed_memory() in (True, False)
        True
    """
    global _applied
    for name, value in (("trim_threshold", trim_threshold), ("mmap_threshold", mmap_threshold)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 2**31:
            raise ValueError(f"keep_freed_memory: {name} must be a number of bytes in (0, 2**31), got {value!r}")
    if os.environ.get("DSCRL_KEEP_FREED_MEMORY") == "0":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    if _applied == (trim_threshold, mmap_threshold):
        return True
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    ok = libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1
    if ok:
        _applied = (trim_threshold, mmap_threshold)
    return ok
