"""Where a run's chunk tasks execute: one function choosing the executor.

:func:`make_executor` returns a :class:`concurrent.futures.Executor`; the
stages submit their chunks of frames to it and collect the results in
submission order, so the output does not depend on the executor.
"""

from __future__ import annotations

import concurrent.futures
import os

from mocap.errors import MocapError

__all__ = ["ExecutorError", "SerialExecutor", "make_executor"]


class ExecutorError(MocapError):
    """A number of workers or a scheduler that cannot be used."""


class SerialExecutor(concurrent.futures.Executor):
    """Runs each task at once in the calling process (one worker, no pickling)."""

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        """Run ``fn(*args, **kwargs)`` now; its result (or exception) in a done future."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(e)
        return future


def make_executor(workers: int | None = None, scheduler: str | None = None) -> concurrent.futures.Executor:
    """The executor of a run's chunk tasks.

    Parameters
    ----------
    workers : int or None
        Local processes: 1 runs every task in this process
        (:class:`SerialExecutor`), more a process pool of that size; None:
        one per core.
    scheduler : str or None
        Only None (the local processes) here.

    Returns
    -------
    concurrent.futures.Executor
        Use it as a context manager (it is shut down at the end).

    Raises
    ------
    ExecutorError
        ``workers`` below 1, or a scheduler given.
    """
    if scheduler is not None:
        raise ExecutorError(f"scheduler {scheduler!r}: only local workers (scheduler=None) are available")
    n = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ExecutorError(f"workers must be a positive integer or None, got {workers!r}")
    if n == 1:
        return SerialExecutor()
    return concurrent.futures.ProcessPoolExecutor(max_workers=n)
