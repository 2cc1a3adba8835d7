"""keep_freed_memory: large blocks come from the heap, not from fresh mmaps (glibc)."""

import ctypes
import ctypes.util

import pytest

from nfd_taichi import allocator

LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
HAS_MALLINFO2 = hasattr(LIBC, "mallinfo2")


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]  # fmt: skip


def _mmapped_bytes_while_holding(nbytes: int) -> int:
    """glibc's bytes in mmapped blocks while a block of ``nbytes`` is held."""
    LIBC.mallinfo2.restype = _Mallinfo2
    block = bytearray(nbytes)  # CPython takes a block this large from malloc
    held = LIBC.mallinfo2().hblkhd
    del block
    return held


@pytest.fixture
def glibc_defaults():
    yield
    allocator.return_freed_memory()


@pytest.mark.skipif(not HAS_MALLINFO2, reason="needs glibc's mallinfo2")
def test_a_large_block_is_mmapped_by_default_and_from_the_heap_once_kept(glibc_defaults):
    size = 64 * 2**20  # above glibc's largest mmap threshold (32 MiB)
    assert allocator.return_freed_memory()
    assert _mmapped_bytes_while_holding(size) >= size
    assert allocator.keep_freed_memory()
    assert _mmapped_bytes_while_holding(size) < size


def test_the_environment_leaves_malloc_as_it_is(monkeypatch, glibc_defaults):
    monkeypatch.setenv(allocator.ENV, "default")
    assert allocator.keep_freed_memory() is False
