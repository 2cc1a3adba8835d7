"""Pure Taichi field kernels (installed as ``nfd_taichi.kernels``).

One field operation a module. No torch or pybullet imports here; callers must have run
``nfd_taichi.ti_runtime.ensure_taichi()`` before launching a kernel. Kernels take
``ti.types.ndarray()`` arguments, so no Taichi fields exist at import time.
"""
