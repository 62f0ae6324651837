"""Process-wide settings that the command line applies once, at start-up.

A library does not change its host process behind the caller's back, so nothing here runs on
import: ``geo6dpose.cli.main`` calls :func:`retain_freed_memory`, and a script or notebook that
times onboarding or inference on the CPU can call it too.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's maximum on 64-bit Linux
TRIM_THRESHOLD_BYTES = 1 << 30
_applied: bool | None = None


def retain_freed_memory() -> bool:
    """Let glibc keep freed memory for reuse instead of handing it back to the kernel.

    PyTorch's CPU tensors come from ``malloc``. By default glibc returns large freed blocks to
    the kernel (``munmap`` and heap trimming), so the next activation of a ViT forward lands on
    fresh pages that are faulted in and zeroed one by one: 5,500-13,000 page faults per 420 px
    template for ViT-B to layer 9 in bf16 on this 2-core machine, and with
    ``M_MMAP_THRESHOLD = 32 MiB`` (every activation of a 2-crop micro-batch is smaller) and
    ``M_TRIM_THRESHOLD = 1 GiB`` none: ~10 % of the forward (A/B in separate processes, 5 pairs:
    146 vs 132 ms per template). ``make bench`` reports the page faults per template. The price
    is that the process keeps up to its peak heap until it exits.

    Returns:
        True when the settings are in effect, False where they do not apply (not Linux/glibc).
        Idempotent.
    """
    global _applied
    if _applied is None:
        _applied = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                mallopt = libc.mallopt
            except (OSError, AttributeError):  # musl and other C libraries have no mallopt
                return False
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
                bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _applied
