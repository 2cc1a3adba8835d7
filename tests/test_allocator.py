"""keep_freed_memory: large blocks come from the heap, not from fresh mmaps (glibc)."""

import ctypes.util
import os
import subprocess
import sys

import pytest

from nfd_taichi import allocator

# prints glibc's bytes in mmapped blocks while a 64 MiB block (above glibc's largest mmap
# threshold, 32 MiB) is held, in a fresh process: with the freed memory kept if argv[1]
PROBE = """
import ctypes, ctypes.util, sys
from nfd_taichi.allocator import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.mallinfo2.restype = Info
block = bytearray(64 * 2**20)
print(libc.mallinfo2().hblkhd)
"""


def _has_mallinfo2() -> bool:
    name = ctypes.util.find_library("c")
    return name is not None and hasattr(ctypes.CDLL(name), "mallinfo2")


def _mmapped_bytes(mode: str) -> int:
    env = {k: v for k, v in os.environ.items() if k != allocator.ENV}
    run = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         env=env, check=True)  # fmt: skip
    return int(run.stdout.split()[-1])


@pytest.mark.skipif(not _has_mallinfo2(), reason="needs glibc's mallinfo2")
def test_a_large_block_is_mmapped_by_default_and_from_the_heap_once_kept():
    assert _mmapped_bytes("default") >= 64 * 2**20
    assert _mmapped_bytes("keep") < 64 * 2**20


def test_the_environment_leaves_malloc_as_it_is(monkeypatch):
    monkeypatch.setenv(allocator.ENV, "default")
    assert allocator.keep_freed_memory() is False
