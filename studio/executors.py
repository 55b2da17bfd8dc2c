"""Where a command's tasks run: local processes, or a Dask cluster.

:func:`make_executor` gives a :class:`concurrent.futures.Executor` either way,
so a stage submits its tasks (a take's chunks of frames, a session's takes)
the same way whatever runs them:

- no scheduler: one worker runs every task at once in this process
  (:class:`SerialExecutor`, nothing pickled); more, a :class:`LocalPool` of
  local processes, forked from a ``forkserver`` (a clean process that
  imported the suite's modules once: OpenCV's threads do not survive a fork
  of a process that used them, and a ``spawn`` worker imports the suite
  itself, some 2 s of CPU each) and started at once, in the background, so
  that the processes are up while the caller reads its input; or forked
  from this process (``method="fork"``: up in milliseconds, for tasks that
  use no OpenCV, as ``mocap triangulate``'s reconstruction);
- ``local:N``: a ``distributed.LocalCluster`` of N worker processes (one
  thread each) started here and closed with the executor;
- ``tcp://HOST:PORT`` (or ``tls://``): the Dask scheduler at that address
  (``dask-scheduler`` and ``dask-worker`` started by the lab). Its workers
  must see the same files at the same paths (a shared folder). An address
  that does not answer within :data:`CONNECT_TIMEOUT_S` is a
  :class:`SchedulerError`, raised before anything is written.

The Dask branches need the ``cluster`` extra (``pip install
'mocap-suite[cluster]'``, which installs ``dask[distributed]``).
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any, Callable, Sequence

from mocap.errors import MocapError

__all__ = ["CONNECT_TIMEOUT_S", "ClusterExecutor", "LocalPool", "SchedulerError", "SerialExecutor",
           "check_scheduler", "executor_workers", "make_executor"]

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 5.0
"""Seconds a scheduler address has to answer before :class:`SchedulerError`."""

_ADDRESS = re.compile(r"^(tcp|tls)://[^\s:/]+:\d{1,5}$")
_LOCAL = re.compile(r"^local:(\d+)$")


class SchedulerError(MocapError):
    """A scheduler that cannot be used: a bad address, one that does not answer, no Dask installed."""


class SerialExecutor(Executor):
    """Runs each task at once in the calling process (one worker, no pickling)."""

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        """Run ``fn(*args, **kwargs)`` now; its result (or exception) in a done future."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(e)
        return future


def _started() -> int:
    """A pool process's answer to the warm-up task: its process id."""
    return os.getpid()


class LocalPool(ProcessPoolExecutor):
    """Local worker processes, started at once in the background from a ``forkserver``.

    A ``ProcessPoolExecutor`` starts its processes at the first tasks, in
    the caller's thread, and each ``spawn`` process imports the suite itself
    (about 2 s of CPU here: pandas, scipy, pyarrow, the suite). This pool
    forks its processes from a ``forkserver`` that imported ``preload`` once
    (the server is the process's one: a later pool forks from it at once),
    in a background thread started with the pool, and sends each process a
    task that returns at once: :attr:`ready` counts the processes that
    answered. A caller that has its own work (:func:`triangulate.stream.reconstruct_chunks`)
    does it while the pool starts, and submits only to processes that are up.

    With ``method="fork"`` the processes are forked from this process at
    once, in the calling thread (milliseconds: they have the suite imported
    already); only for tasks that use no OpenCV (a process that used
    OpenCV's threads cannot be forked safely) and called when no other
    thread of this process is working.

    Parameters
    ----------
    processes : int
        Worker processes, >= 1.
    preload : sequence of str
        Modules the forkserver imports before it forks a process (those the
        tasks need). Taken by the first pool of the process only.
    method : str
        ``"forkserver"`` (default) or ``"fork"``.
    """

    def __init__(self, processes: int, preload: Sequence[str] = (), method: str = "forkserver") -> None:
        import multiprocessing as mp

        if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
            raise MocapError(f"processes must be a positive integer, got {processes!r}")
        if method not in ("forkserver", "fork"):
            raise MocapError(f"start method must be 'forkserver' or 'fork', got {method!r}")
        if method not in mp.get_all_start_methods():
            method = "spawn"
        ctx = mp.get_context(method)
        if method == "forkserver" and preload:
            ctx.set_forkserver_preload(list(preload))
        super().__init__(processes, mp_context=ctx)
        self.method = method
        """The start method used (``forkserver``, ``fork``, or ``spawn`` where neither exists)."""
        self._t0 = time.perf_counter()
        self._warm: list[Future] = []
        self.start_seconds: float | None = None
        """Wall-clock seconds from the pool's creation until every process answered (None before)."""
        self._warm_thread = threading.Thread(target=self._start_all, name="mocap-pool-start", daemon=True)
        if method == "fork":  # forked here and now, in this thread (a fork takes milliseconds)
            self._start_all()
        else:
            self._warm_thread.start()

    @property
    def processes(self) -> int:
        """Worker processes of the pool."""
        return int(self._max_workers)

    def _start_all(self) -> None:
        try:
            with self._shutdown_lock:  # every process now, not one at a time as tasks come
                if self._shutdown_thread or self._broken:
                    return
                if self.method == "fork":
                    self._launch_processes()
                else:
                    for _ in range(self._max_workers):
                        self._adjust_process_count()
            futures = [super(LocalPool, self).submit(_started) for _ in range(self._max_workers)]
        except (RuntimeError, AttributeError) as e:  # shut down meanwhile, or another Python's executor
            log.debug("pool start-up: %s", e)
            return
        self._warm = futures
        for f in futures:
            f.add_done_callback(self._one_started)

    def _one_started(self, _future: Future) -> None:
        if self.ready == self._max_workers and self.start_seconds is None:
            self.start_seconds = time.perf_counter() - self._t0
            log.debug("pool of %d processes up in %.2f s", self._max_workers, self.start_seconds)

    @property
    def ready(self) -> int:
        """Processes that answered the warm-up task (0 while they start)."""
        return sum(1 for f in self._warm if f.done() and not f.cancelled() and f.exception() is None)

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until every process is up (True), or ``timeout`` seconds (False)."""
        if self._warm_thread.ident is not None:
            self._warm_thread.join(timeout)
        if self._warm_thread.is_alive():
            return False
        from concurrent.futures import wait

        done, not_done = wait(self._warm, timeout=timeout)
        return not not_done

    def cpu_seconds(self) -> float | None:
        """CPU seconds (user + system) of the pool's processes so far, and of the forkserver's.

        A forkserver's processes are not the caller's children (the
        forkserver's), so ``getrusage(RUSAGE_CHILDREN)`` does not count them
        (a forked or spawned pool's, once shut down, it does): read from
        ``/proc`` (Linux; None elsewhere). The forkserver's (its imports) is
        the process's one: counted by every pool of the process.
        """
        pids = list(getattr(self, "_processes", None) or {})
        try:
            import multiprocessing.forkserver as fs

            server = getattr(fs._forkserver, "_forkserver_pid", None)
        except (ImportError, AttributeError):
            server = None
        if server is not None:
            pids.append(server)
        tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        total = 0.0
        for pid in pids:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                if not os.path.isdir("/proc"):
                    return None
                continue
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        return total

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Wait for the start-up thread (no process left half started), then shut the pool down."""
        if self._warm_thread.ident is not None:
            self._warm_thread.join()
        super().shutdown(wait=wait, cancel_futures=cancel_futures)


def check_scheduler(text: str) -> str:
    """``text`` if it names a scheduler (``local:N`` with N >= 1, ``tcp://HOST:PORT``, ``tls://HOST:PORT``).

    Raises
    ------
    SchedulerError
        For anything else (the text and the expected forms named).
    """
    m = _LOCAL.match(text)
    if m is not None:
        if int(m.group(1)) < 1:
            raise SchedulerError(f"scheduler {text!r}: a local cluster needs at least 1 worker")
        return text
    if _ADDRESS.match(text) is None:
        raise SchedulerError(f"scheduler {text!r}: expected local:N (N worker processes here) or "
                             "tcp://HOST:PORT (a Dask scheduler's address)")
    return text


def _distributed():
    try:
        import distributed
    except ImportError:
        raise SchedulerError("--scheduler needs Dask: pip install 'mocap-suite[cluster]' "
                             "(or pip install 'dask[distributed]')") from None
    return distributed


class ClusterExecutor(Executor):
    """A Dask client's executor that also closes the client (and the local cluster it started).

    Parameters
    ----------
    client : distributed.Client
    cluster : distributed.LocalCluster, optional
        Closed with the executor.
    """

    def __init__(self, client: Any, cluster: Any = None) -> None:
        self.client = client
        self.cluster = cluster
        self._executor = client.get_executor(pure=False)  # a take run twice runs twice

    @property
    def workers(self) -> int:
        """Threads of the cluster's workers (tasks it runs at once), at least 1."""
        info = self.client.scheduler_info()
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        """Run ``fn(*args, **kwargs)`` on the cluster (a ``concurrent.futures.Future``)."""
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Wait for (or cancel) the tasks, then close the client and the local cluster."""
        try:
            self._executor.shutdown(wait=wait and not cancel_futures)
        finally:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _local_cluster(n: int) -> ClusterExecutor:
    distributed = _distributed()
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       # a free port for the scheduler's HTTP server (None still takes
                                       # 8787, and a second cluster on the machine then fails to start)
                                       dashboard_address=":0", silence_logs=logging.ERROR)
    try:
        return ClusterExecutor(distributed.Client(cluster), cluster)
    except BaseException:
        cluster.close()
        raise


def _remote(address: str) -> ClusterExecutor:
    distributed = _distributed()
    try:
        client = distributed.Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as e:
        raise SchedulerError(f"scheduler {address} cannot be reached ({e}); is dask-scheduler running "
                             "there, and its port open?") from None
    return ClusterExecutor(client)


def make_executor(workers: int | None = None, scheduler: str | None = None, *,
                  preload: Sequence[str] = ()) -> Executor:
    """An executor for a command's tasks: local processes, a local Dask cluster, or a Dask scheduler.

    Parameters
    ----------
    workers : int or None
        Local processes when there is no scheduler (None: one per core; 1:
        this process, :class:`SerialExecutor`). Ignored with a scheduler (its
        workers are the cluster's).
    scheduler : str or None
        None, ``local:N`` or ``tcp://HOST:PORT`` (:func:`check_scheduler`).
    preload : sequence of str
        Modules a local pool's processes import before their first task
        (:class:`LocalPool`).

    Returns
    -------
    concurrent.futures.Executor
        Shut it down (``with make_executor(...) as ex:``) to free the processes
        or close the cluster.

    Raises
    ------
    SchedulerError
        A bad scheduler text, an address that does not answer within
        :data:`CONNECT_TIMEOUT_S`, or Dask not installed.
    MocapError
        ``workers`` below 1.
    """
    if scheduler is None:
        if workers is None:
            try:
                workers = len(os.sched_getaffinity(0))
            except AttributeError:
                workers = os.cpu_count() or 1
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise MocapError(f"workers must be a positive integer or None, got {workers!r}")
        if workers == 1:
            return SerialExecutor()
        return LocalPool(workers, preload)
    check_scheduler(scheduler)
    m = _LOCAL.match(scheduler)
    if m is not None:
        return _local_cluster(int(m.group(1)))
    return _remote(scheduler)


def executor_workers(executor: Executor) -> int:
    """Tasks an executor runs at once (its processes, or its cluster's worker threads)."""
    if isinstance(executor, ClusterExecutor):
        return executor.workers
    if isinstance(executor, LocalPool):
        return executor.processes
    return max(1, int(getattr(executor, "_max_workers", 1)))
