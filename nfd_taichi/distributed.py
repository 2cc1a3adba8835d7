"""Task backends: run independent tasks (dataset episodes, rollout trials) here, in local
processes or as Ray tasks, and hand their results back to the caller in task order.

    backend = LocalBackend(workers=2)              # or RayBackend(address="auto")
    for result in backend.imap(fn, tasks, common=(model,)):
        ...                                        # fn(*common, *task), in the order of tasks

Only the caller writes files, so a result is written once whatever happened to the process
that computed it. ``RayBackend`` runs every task as one Ray task (``max_retries``: a task
whose worker dies is run again), starting a local Ray unless given a cluster's address;
``ray`` comes with the ``distributed`` extra (``pip install -e ".[distributed]"``). Tasks
must be deterministic functions of their arguments (seeds derived from the task, not from
the worker), so the results do not depend on the backend or the worker count.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Generator, Iterable
from typing import Any, Protocol

# driver settings a worker needs to run the package the same way (a cluster's workers do not
# inherit the driver's environment)
WORKER_ENV = ("TI_SKIP_VERSION_CHECK", "NFD_TAICHI_ARCH", "NFD_TAICHI_MALLOC", "OMP_NUM_THREADS")


class Backend(Protocol):
    """Runs ``fn(*common, *task)`` for every task and yields the results in task order."""

    def imap(
        self, fn: Callable[..., Any], tasks: Iterable[tuple], common: tuple = ()
    ) -> Generator[Any, None, None]: ...

    def describe(self) -> str: ...

    def shutdown(self) -> None: ...


def run_task(fn: Callable[..., Any], threads: int | None, *args: Any) -> Any:
    """``fn(*args)`` with ``threads`` torch threads (None: leave them) in this process,
    its freed memory kept for reuse (``allocator.keep_freed_memory``) as the command's."""
    from .allocator import keep_freed_memory

    keep_freed_memory()
    if threads:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    return fn(*args)


class LocalBackend:
    """Tasks in this process (``workers=1``, lazily, one at a time) or in a pool of
    ``workers`` spawned processes (each with ``threads`` torch threads)."""

    def __init__(self, workers: int = 1, threads: int | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be positive, got {workers}")
        self.workers, self.threads = int(workers), threads

    def describe(self) -> str:
        return f"local, {self.workers} process{'es' if self.workers > 1 else ''}"

    def imap(
        self, fn: Callable[..., Any], tasks: Iterable[tuple], common: tuple = ()
    ) -> Generator[Any, None, None]:
        if self.workers == 1:
            for task in tasks:
                yield fn(*common, *task)
            return
        import functools
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(self.workers)
        try:
            call = functools.partial(_star_call, fn, self.threads, common)
            yield from pool.imap(call, tasks)
        finally:
            pool.terminate()
            pool.join()

    def shutdown(self) -> None:
        """Nothing to stop: a pool lives as long as one ``imap``."""


def _star_call(fn: Callable[..., Any], threads: int | None, common: tuple, task: tuple) -> Any:
    return run_task(fn, threads, *common, *task)


class RayBackend:
    """Every task one Ray task of ``num_cpus=1`` with ``threads`` torch threads; at most
    ``workers`` in flight (None: one a CPU of the cluster).

    ``address``: None starts a local Ray (``num_cpus`` CPUs, None: all of this machine's);
    ``"auto"`` joins the cluster ``ray start`` runs on this machine; ``HOST:PORT`` a remote
    one. If Ray is already initialised in this process, that session is used as it is."""

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        threads: int = 1,
        max_retries: int = 3,
        num_cpus: int | None = None,
    ) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be positive, got {workers}")
        if threads < 1 or max_retries < 0:
            raise ValueError("threads must be positive and max_retries non-negative")
        if address is not None and num_cpus is not None:
            raise ValueError("num_cpus sizes a local Ray: it cannot be given with an address")
        self.address, self.workers, self.threads = address, workers, int(threads)
        self.max_retries, self.num_cpus = int(max_retries), num_cpus
        self._started = False

    def describe(self) -> str:
        where = self.address or "local"
        return f"ray ({where}), {self.workers or 'all CPUs'} in flight"

    def _ray(self):
        try:
            import ray
        except ImportError as e:
            raise ValueError('the Ray backend needs ray: pip install -e ".[distributed]"') from e
        if not ray.is_initialized():
            env = {k: os.environ[k] for k in WORKER_ENV if k in os.environ}
            try:
                ray.init(
                    address=self.address or "local",
                    num_cpus=self.num_cpus,
                    include_dashboard=False if self.address is None else None,
                    log_to_driver=False,
                    runtime_env={"env_vars": env} if env else None,
                )
            except ConnectionError as e:
                raise ValueError(f"cannot reach a Ray cluster at {self.address}: {e}") from e
            self._started = True
        return ray

    def parallelism(self) -> int:
        """Tasks in flight: ``workers``, or the cluster's CPUs."""
        ray = self._ray()
        return self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))

    def imap(
        self, fn: Callable[..., Any], tasks: Iterable[tuple], common: tuple = ()
    ) -> Generator[Any, None, None]:
        """Submits while fewer than ``parallelism()`` tasks run, buffers results that finish
        early and yields them in task order; closing the iterator cancels what is left."""
        ray = self._ray()
        remote = ray.remote(run_task).options(num_cpus=1, max_retries=self.max_retries)
        shared = [ray.put(c) for c in common]  # sent once, not with every task
        limit = self.parallelism()
        pending: deque = deque()  # refs in task order
        finished: set = set()
        it = iter(tasks)
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) - len(finished) < limit:
                    try:
                        task = next(it)
                    except StopIteration:
                        exhausted = True
                        break
                    pending.append(remote.remote(fn, self.threads, *shared, *task))
                if not pending:
                    return
                while pending and pending[0] in finished:
                    head = pending.popleft()
                    finished.discard(head)
                    yield ray.get(head)
                if pending and pending[0] not in finished:
                    running = [r for r in pending if r not in finished]
                    ready, _ = ray.wait(running, num_returns=1)
                    finished.update(ready)
        finally:
            for ref in pending:
                if ref not in finished:
                    ray.cancel(ref, force=True)

    def shutdown(self) -> None:
        """Stop the Ray this backend started (a joined cluster keeps running)."""
        if self._started:
            import ray

            ray.shutdown()
            self._started = False


def make_backend(
    ray: bool = False,
    address: str | None = None,
    workers: int | None = None,
    threads: int | None = None,
) -> LocalBackend | RayBackend:
    """The backend a command line asks for: local processes (``workers``, default 1), or
    Ray (``ray`` or an ``address``; ``workers`` caps the tasks in flight)."""
    if ray or address is not None:
        return RayBackend(address=address, workers=workers, threads=threads or 1)
    return LocalBackend(workers or 1, threads)
