"""Lazy, one-time Taichi initialisation shared by every kernel wrapper.

Taichi must be initialised before any field or kernel is used, and only once per process.
No module of this package touches Taichi at import time; wrappers call ``ensure_taichi()``
first. ``NFD_TAICHI_ARCH`` (cpu|cuda|vulkan|gpu) picks the backend (default cpu) and
``NFD_TAICHI_THREADS`` the CPU thread count (default: all cores).
"""

from __future__ import annotations

import os

_initialised = False
_cpu_threads = 1


def ensure_taichi() -> None:
    """Initialise Taichi on first use; later calls are free."""
    global _initialised, _cpu_threads
    if _initialised:
        return
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # no network check at init
    import taichi as ti

    arch_name = os.environ.get("NFD_TAICHI_ARCH", "cpu").lower()
    archs = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "gpu": ti.gpu}
    if arch_name not in archs:
        raise ValueError(f"NFD_TAICHI_ARCH={arch_name!r}: expected one of {sorted(archs)}")
    threads = int(os.environ.get("NFD_TAICHI_THREADS", os.cpu_count() or 1))
    ti.init(
        arch=archs[arch_name],
        cpu_max_num_threads=threads,
        default_fp=ti.f64,  # kernels take explicit dtypes; f64 default keeps gradchecks exact
        log_level=ti.WARN,
        offline_cache=True,
    )
    _cpu_threads = threads if archs[arch_name] == ti.cpu else 1
    _initialised = True



def cpu_threads() -> int:
    """The threads Taichi's CPU backend runs kernels on (1 on a GPU backend, where a
    kernel's loop is not split into CPU blocks)."""
    ensure_taichi()
    return _cpu_threads
