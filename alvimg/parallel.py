"""Parallel work, one place for every command: worker counts, process pools, worker setup.

- :func:`resolve_workers` maps a user's ``-j`` to a count (0 or -1: every core);
- :func:`process_pool` forks a pool safely next to OpenCV's threads; :func:`worker_pool`
  adds the inline executor for one worker and the imports the workers share;
  :class:`LazyPool` forks at the first job (a warm rerun forks nothing);
- :func:`single_threaded_worker` is the setup every worker runs (one OpenCV / OpenBLAS
  thread, freed memory kept);
- :func:`parallel_map` is an ordered map over a pool with a progress bar;
- :func:`in_background` runs one call in a thread (a method that mostly waits on a pool);
- :class:`SerialBackend` and :class:`DaskBackend` (:func:`make_backend`) run the sweep's
  tasks in this process or on ``dask.distributed``, and lend ``evaluate`` an executor.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import TypeVar

import numpy as np

from alvimg.errors import AlvimgError
from alvimg.utils import progress

T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    """Worker processes when none are asked for: one per core."""
    return max(1, os.cpu_count() or 1)


def resolve_workers(n: int | None) -> int:
    """The worker count of a user's ``-j``: None, 0 or -1 mean every core; else ``n`` >= 1.

    Raises
    ------
    AlvimgError
        ``n`` below -1.
    """
    from alvimg.validate import WORKERS

    if n is None or n in (0, -1):
        return default_workers()
    return int(WORKERS.check(n, "-j/--workers"))


def process_pool(workers: int, initializer: Callable[[], None] | None = None):
    """A process pool of ``workers`` processes, all started before this returns.

    Workers are forked (cheap, and they inherit what this process has loaded). Forking while
    OpenCV's thread pool runs leaves the child a pool without threads, which hangs at its first
    use or ``cv2.setNumThreads`` (seen here), so OpenCV is set to one thread while the workers
    are forked, then set back. Where fork does not exist, workers are spawned.
    """
    import multiprocessing

    if "fork" not in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("spawn")
        return ProcessPoolExecutor(workers, mp_context=context, initializer=initializer)
    cv2 = sys.modules.get("cv2")
    threads = cv2.getNumThreads() if cv2 is not None else None
    if cv2 is not None:
        cv2.setNumThreads(1)
    try:
        pool = ProcessPoolExecutor(
            workers,
            mp_context=multiprocessing.get_context("fork"),
            initializer=_worker_init,
            initargs=(os.getpid(), initializer),
        )
        pool.submit(int).result()  # with fork, the first job starts every worker
    finally:
        if cv2 is not None:
            cv2.setNumThreads(threads)
    return pool


def _worker_init(parent_pid: int, initializer: Callable[[], None] | None) -> None:
    """In a forked worker: exit when the parent dies, then run the caller's initializer.

    A pool's workers outlive a parent killed with SIGKILL (nothing runs in the parent to stop
    them). On Linux the kernel sends them SIGTERM instead (prctl PR_SET_PDEATHSIG); elsewhere
    a daemon thread polls the parent's pid.
    """
    import signal
    import threading

    armed = False
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(1, signal.SIGTERM, 0, 0, 0) == 0  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    if not armed:

        def watch() -> None:
            import time

            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if initializer is not None:
        initializer()


def parallel_map(
    fn: Callable[[T], R],
    items: Sequence[T],
    workers: int | None = None,
    desc: str = "",
    chunksize: int = 1,
    initializer: Callable[[], None] | None = None,
) -> list[R]:
    """``[fn(x) for x in items]`` over a process pool, in order, with a progress bar.

    ``workers`` <= 1 (or a single item) runs in this process, which keeps tracebacks and
    profiling simple. ``fn`` (and ``initializer``, run once in each worker) must be picklable:
    a module-level function or a partial of one.
    """
    workers = default_workers() if workers is None else workers
    if workers <= 1 or len(items) <= 1:
        return list(progress(map(fn, items), total=len(items), desc=desc))
    with process_pool(workers, initializer) as pool:
        return list(progress(pool.map(fn, items, chunksize=chunksize), total=len(items), desc=desc))


_WORKER_THREADS_SET = {"done": False}


def single_threaded_worker() -> None:
    """In a pool worker process, make OpenCV and OpenBLAS use one thread each (and keep
    freed memory, :func:`keep_freed_memory`).

    The pool already puts a process on every core; library threads on top of that contend
    (measured on office_grid: matching took 2-3x longer with OpenBLAS's default threads). A
    no-op in the main process, whose settings belong to the caller.
    """
    import multiprocessing

    if _WORKER_THREADS_SET["done"] or multiprocessing.parent_process() is None:
        return
    _WORKER_THREADS_SET["done"] = True
    import ctypes
    import glob

    import cv2

    keep_freed_memory()

    cv2.setNumThreads(1)
    libs = glob.glob(
        os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")
    )
    for lib in libs:
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for symbol in (
            "scipy_openblas_set_num_threads64_",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            if hasattr(handle, symbol):
                getattr(handle, symbol)(1)
                return


WORKER_MMAP_THRESHOLD = 32 << 20  # bytes: smaller blocks come from the heap (glibc's max)
WORKER_TRIM_THRESHOLD = 64 << 20  # bytes of freed heap a worker keeps instead of returning


def keep_freed_memory() -> None:
    """In a worker process on glibc: keep freed memory for the next job instead of returning
    it to the system.

    OpenCV's SIFT allocates and frees its whole scale space (about 25 MB for a 1024 x 512
    panorama) on every call; with glibc's default thresholds those pages go back to the
    system each time and are faulted in again by the next image: 280,000 page faults and
    0.5 s of system time over office_grid's 35 images (a fifth of the extraction's CPU),
    none with these settings. The features are the same; only where memory comes from
    changes. A no-op where the C library has no ``mallopt``.
    """
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    mallopt(-3, WORKER_MMAP_THRESHOLD)  # M_MMAP_THRESHOLD
    mallopt(-1, WORKER_TRIM_THRESHOLD)  # M_TRIM_THRESHOLD


class InlineExecutor:
    """The part of ``concurrent.futures.Executor`` the stages use, running calls at once here.

    With ``workers <= 1`` everything stays in this process (simple tracebacks, profiling).
    """

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:  # delivered by future.result(), as a pool would
            future.set_exception(exc)
        return future

    def map(self, fn, *iterables):
        return map(fn, *iterables)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


def worker_pool(workers: int | None = None):
    """A process pool of ``workers`` (default: every core), or an inline one for <= 1.

    The pool comes from :func:`process_pool`, which starts every worker before it
    returns and keeps OpenCV's thread pool out of the fork.
    """
    workers = default_workers() if workers is None else workers
    if workers <= 1:
        return InlineExecutor()
    _import_worker_modules()
    return process_pool(workers)


def _import_worker_modules() -> None:
    """Import what the workers' first jobs need, once, here: forked workers inherit it.

    Each worker imported OpenCV, PIL's image plugins (image headers) and numpy's random
    generators (RANSAC) itself, about 0.1 s of CPU per worker on the critical path of a
    cold evaluate, and the report's matplotlib import finds PIL loaded.
    """
    import cv2  # noqa: F401
    import numpy.random  # noqa: F401
    from PIL import Image

    Image.preinit()  # the common formats' plugins, as the first Image.open would load


class LazyPool:
    """A worker pool (:func:`worker_pool`) forked at its first job.

    A rerun that finds everything in its caches submits nothing and forks nothing. Submit
    from the main thread only (a fork copies just the thread that forks).
    """

    def __init__(self, workers: int | None = None):
        self.workers = workers
        self._pool = None

    def start(self) -> None:
        """Fork the workers now if they are not running yet."""
        if self._pool is None:
            self._pool = worker_pool(self.workers)

    def submit(self, fn, *args, **kwargs):
        self.start()
        return self._pool.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)
            self._pool = None


def in_background(fn: Callable[[], R], name: str) -> Callable[[], R]:
    """Start ``fn()`` in a thread now; the function returned waits for its result.

    For work that mostly waits on a pool's workers (the epipolar method's batches), so the
    caller computes something else meanwhile.
    """
    from concurrent.futures import ThreadPoolExecutor

    thread = ThreadPoolExecutor(1, thread_name_prefix=f"alvimg-{name}")
    future = thread.submit(fn)
    thread.shutdown(wait=False)  # the thread ends with its one job
    return future.result


CONNECT_TIMEOUT_S = 10.0  # how long to try a scheduler address before giving up


class _Done:
    """A computed value standing in for a future (the serial backend)."""

    def __init__(self, value):
        self.value = value


class SerialBackend:
    """Everything in this process, in submission order (the reference for Dask runs)."""

    workers = 1
    dashboard_link = ""

    def executor(self):
        return None  # run_evaluate then uses its own process pool

    def put(self, obj):
        return obj

    def submit(self, fn, *args, priority=0):
        args = [a.value if isinstance(a, _Done) else a for a in args]
        args = [
            [x.value if isinstance(x, _Done) else x for x in a] if isinstance(a, list) else a
            for a in args
        ]
        return _Done(fn(*args))

    def completions(self, futures):
        """The futures in the order they finish (here: as given); more can be ``add``-ed."""
        return _InOrder(futures)

    def result(self, future):
        return future.value

    def as_completed(self, futures):
        for f in futures:
            yield f, f.value

    def close(self):
        pass


class _InOrder:
    def __init__(self, futures):
        self._queue = list(futures)

    def add(self, future) -> None:
        self._queue.append(future)

    def __iter__(self):
        while self._queue:
            yield self._queue.pop(0)


# A LocalCluster's scheduler (in this process) and workers share the cores with the cells.
# Dask's defaults poll for an interactive session: a 20 ms event-loop tick, a memory monitor
# every 100 ms, a statistical profiler sampling each worker's stack every 10 ms. Measured on
# an idle LocalCluster(1) over 20 s: 0.55 CPU-s in this process and 0.52 in the worker with
# the defaults, 0.14 and 0.08 with these. The profiler only feeds the dashboard's Profile
# tab; the task stream, progress and worker pages stay.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.work-stealing-interval": "1s",
}


def worker_environ() -> dict:
    """The environment a LocalCluster's nanny sets before it spawns a worker process.

    Dask's default (``distributed.nanny.pre-spawn-environ``) sets ``MALLOC_TRIM_THRESHOLD_``
    to 64 KiB, which also fixes glibc's mmap threshold at 128 KiB: every array larger than
    that (matching's 1500 x 1500 similarity matrix is 9 MB) is then a fresh mmap whose pages
    fault in one by one. Profiled on office_grid, that was about 750 page faults per matched
    pair and 25-40% more CPU per cell in a worker than the same code in the main process. The
    sweep's workers keep glibc's default (a dynamic threshold, so big blocks are reused) and
    one thread each for OpenMP / OpenBLAS / MKL.
    """
    import dask
    import distributed  # noqa: F401 - registers distributed's config defaults

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    env.update({"OMP_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1, "MKL_NUM_THREADS": 1})
    return env


class DaskBackend:
    """A ``dask.distributed`` client: a LocalCluster (``"local"``) or a scheduler address.

    Raises :class:`AlvimgError` (one line) when the scheduler cannot be reached.
    """

    def __init__(self, scheduler: str = "local", workers: int | None = None, timeout_s=None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - a dependency
            raise AlvimgError(f"Dask runs need dask[distributed] ({exc})") from None
        import logging

        self.cluster = None
        if scheduler == "local":
            import dask

            n = resolve_workers(workers)
            quiet = {
                **LOCAL_CLUSTER_CONFIG,
                "distributed.nanny.pre-spawn-environ": worker_environ(),
            }
            with dask.config.set(quiet):
                self.cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",
                    silence_logs=logging.ERROR,
                )
            self.client = Client(self.cluster)
        else:
            if not scheduler.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
                raise AlvimgError(
                    f"--scheduler {scheduler!r}: expected 'local' or an address like "
                    f"tcp://HOST:8786"
                )
            timeout_s = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
            try:
                self.client = Client(scheduler, timeout=f"{timeout_s}s")
            except (OSError, TimeoutError) as exc:
                raise AlvimgError(
                    f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})"
                ) from None
        self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        self.dashboard_link = self.client.dashboard_link or ""

    def executor(self):
        """A ``concurrent.futures`` executor on this cluster for ``run_evaluate(executor=)``;
        shutting it down cancels its work and leaves the client open."""
        return _BorrowedExecutor(self.client)

    def put(self, obj):
        """One future for ``obj`` on every worker (a list too: as one object, so a task that
        takes it has one dependency, not one per item)."""
        import uuid

        key = f"{type(obj).__name__.lower()}-{uuid.uuid4().hex}"
        return self.client.scatter({key: obj}, broadcast=True)[key]

    def submit(self, fn, *args, priority=0):
        """A task; among those ready, the highest ``priority`` runs first."""
        return self.client.submit(fn, *args, pure=False, priority=priority)

    def completions(self, futures):
        """The futures as they finish (results stay on the workers); ``add`` more."""
        from dask.distributed import as_completed

        return as_completed(futures)

    def result(self, future):
        return future.result()

    def as_completed(self, futures):
        for f in self.completions(futures):
            yield f, self.result(f)

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


class _BorrowedExecutor:
    def __init__(self, client):
        self._executor = client.get_executor(pure=False)

    def submit(self, fn, *args, **kwargs):
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        self._executor.shutdown(wait=wait and not cancel_futures)


def make_backend(scheduler: str = "local", workers: int | None = None):
    """``"serial"`` (this process), ``"local"`` (a LocalCluster) or a scheduler address."""
    if scheduler == "serial":
        return SerialBackend()
    return DaskBackend(scheduler, workers)
