"""Keep freed memory in the process for the next allocation (glibc's malloc).

glibc serves each block above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
hands it back to the kernel on ``free``, so a search that allocates the same large batch
tensors every step (a particle model's relations over 256 candidates, a DVF's whole
fields) zero-fills new pages every step. Serving every block from the heap and never
trimming it lets those pages be reused. The heap then stays at its peak size until the
process ends. On a libc without ``mallopt`` (macOS, Windows, musl) nothing changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

# mallopt parameters of glibc's <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
NEVER_TRIM = -1  # mallopt(3): -1 turns trimming off

ENV = "NFD_TAICHI_MALLOC"  # "default" leaves glibc's settings as they are


@functools.cache  # find_library runs ldconfig; worker tasks call this every task
def _mallopt():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Serve every allocation from the heap and never trim it; ``True`` where glibc took
    both settings. ``NFD_TAICHI_MALLOC=default`` in the environment leaves malloc as it is
    (a process short of memory gives the pages back at the cost of the refaults)."""
    if os.environ.get(ENV, "").lower() == "default":
        return False
    mallopt = _mallopt()
    if mallopt is None:
        return False
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, NEVER_TRIM))


__all__ = ["ENV", "keep_freed_memory"]
