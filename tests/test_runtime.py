"""geo6dpose.runtime: with glibc told to keep freed memory, large blocks come from the heap and
stay there after ``free`` (the page faults they save are counted by ``make bench``)."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")

PROBE = textwrap.dedent("""
    import ctypes, sys
    from geo6dpose.runtime import retain_freed_memory
    if sys.argv[1] == "retain":
        assert retain_freed_memory() is True and retain_freed_memory() is True  # idempotent
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]

    def heap():
        for line in open("/proc/self/maps"):
            if line.rstrip().endswith("[heap]"):
                lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
                return lo, hi
        return 0, 0

    p = libc.malloc(24 << 20)  # 24 MiB: above glibc's default mmap threshold, below the raised one
    lo, hi = heap()
    in_heap = lo <= p < hi
    libc.free(p)
    kept = heap()[1] - lo >= 24 << 20  # the freed block stays mapped (not trimmed)
    print(int(in_heap), int(kept))
""")


def _probe(mode: str) -> tuple[int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    a, b = out.stdout.split()
    return int(a), int(b)


def test_large_blocks_come_from_the_heap_and_stay_after_free():
    assert _probe("retain") == (1, 1)
    assert _probe("default") == (0, 0)  # glibc's defaults: a fresh mmap, returned on free

