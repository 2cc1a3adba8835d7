import contextlib
import os
import re
import resource
from pathlib import Path

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("NFD_TAICHI_ARCH", "cpu")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """Initialise Taichi once per test session on the CPU backend."""
    from nfd_taichi.ti_runtime import ensure_taichi

    ensure_taichi()
    yield


@pytest.fixture(scope="module")
def model():
    """The shipped checkpoint, frozen as the planners use it: a missing or broken one fails
    every test that uses it."""
    from nfd_taichi.models import load_model

    m = load_model()
    for p in m.parameters():
        p.requires_grad_(False)
    return m


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine two threads stall each other (measured
    4x slower for the U-Net's forward+backward)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@contextlib.contextmanager
def _disk_full_after(nbytes: int):
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


@pytest.fixture
def disk_full():
    """``with disk_full(n):`` makes writes past byte ``n`` of any file fail with EFBIG, as on a
    full disk, whatever the writer (Python ignores SIGXFSZ, so the write raises instead of
    killing the process)."""
    return _disk_full_after


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", Path(path).read_text(), re.S)


@pytest.fixture(scope="session")
def python_blocks():
    """``python_blocks(path)``: the ```python code blocks of a markdown file, in order (the
    docs' examples, which their tests run as written)."""
    return _python_blocks
