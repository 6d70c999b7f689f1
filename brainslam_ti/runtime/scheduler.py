"""Where independent runs execute: a local process pool or a Dask cluster, behind one small interface.

`open_scheduler(spec, shared=...)` gives a context manager whose `map(fn, tasks)` yields `fn(*task, **shared)`
for every task as each finishes (any order). `shared` (large read-only inputs: the decode stream, the maze) is
sent to every worker once: through the pool's initializer, or scattered to every Dask worker. The caller is the
only writer of results, so a worker that dies loses at most its unfinished task: Dask reruns it on another
worker, the process pool stops and the caller resumes on the next run.

spec: 'processes' (a spawned ProcessPoolExecutor, no extra dependency), 'dask' (a LocalCluster of worker
processes, one thread each) or a scheduler address such as tcp://HOST:PORT (an existing cluster, e.g. from
`dask scheduler` / `dask worker` or dask-jobqueue). Dask is imported only on those paths (the dask extra).
Each worker process runs Taichi with TI_CPU_MAX_NUM_THREADS = its share of the usable CPUs (one per worker of
an existing cluster, whose workers are sized by whoever started them).
"""

from __future__ import annotations

import os
import signal
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Iterator

from .cpus import usable_cpus

#: The spec names that are not an address.
LOCAL_SPECS = ("processes", "dask")


class SchedulerError(ValueError):
    """A scheduler that cannot be used: unknown spec, dask not installed, no cluster at the address."""


def check_spec(spec: str) -> str:
    """spec unchanged if it names a scheduler ('processes', 'dask' or an address SCHEME://HOST:PORT)."""
    if spec in LOCAL_SPECS or ("://" in spec and spec.split("://", 1)[1]):
        return spec
    raise SchedulerError(f"unknown scheduler {spec!r}: use processes, dask or a Dask scheduler address such as "
                         "tcp://HOST:8786")


_SHARED: dict = {}


def _init_process(shared: dict, threads: int) -> None:
    os.environ["TI_CPU_MAX_NUM_THREADS"] = str(threads)
    _SHARED.update(shared)


def _call_with_shared(fn: Callable, task: tuple) -> Any:
    return fn(*task, **_SHARED)


@contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT blocked in this thread for the block, so processes started in it inherit it blocked: Ctrl-C reaches
    the terminal's whole process group, and the workers stay quiet (no KeyboardInterrupt tracebacks, at any
    point of their start-up) while the caller, which gets it once the block ends, stops the pool."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class ProcessScheduler:
    """A spawned process pool of `workers` processes, started on the first task."""

    def __init__(self, workers: int, shared: dict, threads: int):
        self.workers = workers
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_init_process,
                                         initargs=(shared, threads))

    def map(self, fn: Callable, tasks: Iterable[tuple]) -> Iterator[Any]:
        with _sigint_blocked():  # the pool starts its workers here
            futures = [self._pool.submit(_call_with_shared, fn, task) for task in tasks]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()

    def close(self, abort: bool = False) -> None:
        """Wait for the running tasks, or with abort (the caller was interrupted) end the workers at once."""
        if abort:
            for process in list((getattr(self._pool, "_processes", None) or {}).values()):  # no public accessor
                process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)


def _taichi_threads_plugin(threads: int):
    from distributed import WorkerPlugin

    class TaichiThreads(WorkerPlugin):
        """Sets TI_CPU_MAX_NUM_THREADS in each worker process (before a task first imports Taichi)."""

        name = "brainslam-taichi-threads"

        def __init__(self, threads: int):
            self.threads = threads

        def setup(self, worker) -> None:
            os.environ["TI_CPU_MAX_NUM_THREADS"] = str(self.threads)

    return TaichiThreads(threads)


class DaskScheduler:
    """A Dask client: a new LocalCluster ('dask') or an existing cluster (an address)."""

    def __init__(self, spec: str, workers: int | None, shared: dict, timeout_s: float):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise SchedulerError(f"--scheduler {spec} needs Dask: pip install -e '.[dask]'") from None
        self._cluster = None
        if spec == "dask":
            n = workers or usable_cpus()
            self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
            threads = max(1, usable_cpus() // n)
            try:
                self._client = Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
        else:
            try:
                self._client = Client(spec, timeout=f"{timeout_s}s")
            except (OSError, TimeoutError) as exc:
                raise SchedulerError(f"no Dask scheduler answers at {spec}: {exc}") from None
            threads = 1
        try:
            self._client.register_plugin(_taichi_threads_plugin(threads))
            self.workers = sum(self._client.nthreads().values()) or 1
            self._shared = {k: self._client.scatter(v, broadcast=True) for k, v in shared.items()}
        except BaseException:
            self.close()
            raise

    def map(self, fn: Callable, tasks: Iterable[tuple]) -> Iterator[Any]:
        from distributed import as_completed as dask_completed

        futures = [self._client.submit(fn, *task, **self._shared, pure=False) for task in tasks]
        try:
            for fut in dask_completed(futures):
                yield fut.result()
        finally:
            self._client.cancel(futures)

    def close(self, abort: bool = False) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


@contextmanager
def open_scheduler(spec: str = "processes", workers: int | None = None, shared: dict | None = None,
                   timeout_s: float = 10.0) -> Iterator[ProcessScheduler | DaskScheduler]:
    """A scheduler for `spec` (see the module docstring); workers: processes of the pool or of the LocalCluster
    (default: the usable CPUs; ignored for an existing cluster); timeout_s: how long to wait for an existing
    cluster's scheduler to answer."""
    check_spec(spec)
    shared = shared or {}
    if spec == "processes":
        n = workers or usable_cpus()
        sched = ProcessScheduler(n, shared, max(1, usable_cpus() // n))
    else:
        sched = DaskScheduler(spec, workers, shared, timeout_s)
    try:
        yield sched
    except BaseException:
        sched.close(abort=True)
        raise
    sched.close()
