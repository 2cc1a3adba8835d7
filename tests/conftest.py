import os

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("NFD_TAICHI_ARCH", "cpu")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """Initialise Taichi once per test session on the CPU backend."""
    from nfd_taichi.ti_runtime import ensure_taichi

    ensure_taichi()
    yield
