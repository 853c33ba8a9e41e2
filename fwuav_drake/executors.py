"""Where parallel work runs: this process, a local process pool, or a Dask cluster, behind one
``concurrent.futures`` executor (:func:`open_executor`), used by every command that fans out work
(the expert data set, the Monte-Carlo evaluation, the DAgger/DART expert labels).

* ``scheduler=None, workers=1``: no executor; the caller works in this process (or, with
  ``pool_of_one``, a pool of one process).
* ``scheduler=None, workers=K > 1``: a ``ProcessPoolExecutor`` of K processes that end with this
  one (:func:`~fwuav_drake.processes.exit_with_parent`), started by ``spawn``: a ``fork`` after
  the compiled kernel has run is killed by its OpenMP threading layer ("fork() called from a
  process already using GNU OpenMP").
* ``scheduler="tcp://host:8786"``: ``distributed.Client(scheduler).get_executor()``. The workers
  need the installed package and nothing else: tasks name their functions by module, their
  arguments and results travel through the scheduler, and files are written by the caller only.
  Dask workers are long-lived services, so there is no exit-with-parent; when this process goes,
  the scheduler forgets its queued tasks.

Every task runs with PyTorch limited to one thread once it is loaded (one task per core, as the
pool's processes): set in the task itself, after its arguments are unpickled, since a learned
policy brings torch along with it. A task run in the submitting process itself (a
``LocalCluster(processes=False)``) leaves this process's setting alone.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.context
import os
import sys
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any, Callable, Iterator

__all__ = ["ParallelExecutor", "open_executor", "require_distributed", "check_scheduler"]


def require_distributed() -> None:
    """Raise one clear ``RuntimeError`` line when Dask's ``distributed`` package cannot be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise RuntimeError("a Dask scheduler needs the 'distributed' package, which is missing: "
                           "pip install 'dask[distributed]' (a dependency of fwuav-drake)") from None


def _connect(scheduler: str) -> Any:
    require_distributed()
    from distributed import Client

    try:
        return Client(scheduler)
    except (OSError, TimeoutError, ValueError) as err:
        raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler!r}: {err}") from None


def check_scheduler(scheduler: str) -> None:
    """Connect to ``scheduler`` once and disconnect: one clear line (``RuntimeError``) now, when the
    address is unreachable or ``distributed`` is missing, instead of in the middle of a long run."""
    _connect(scheduler).close()


def _one_torch_thread_call(submitter_pid: int, fn: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> Any:
    if os.getpid() != submitter_pid and "torch" in sys.modules:
        torch = sys.modules["torch"]
        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)
    return fn(*args, **kwargs)


class ParallelExecutor(Executor):
    """A ``concurrent.futures`` executor over a process pool or a Dask client.

    Attributes:
        n_parallel: tasks that run at once (the pool's processes; the cluster's worker threads
            when it was opened, at least 1).
        where: what runs the tasks, for messages and metadata (``"process pool"`` or the address).
    """

    def __init__(self, inner: Executor, *, n_parallel: int, where: str,
                 processes: Callable[[], list[Any]] = list) -> None:
        self._inner = inner
        self._pid = os.getpid()
        self._processes = processes
        self.n_parallel = int(n_parallel)
        self.where = where

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        # the task's own keywords travel inside: Dask's submit would take e.g. ``workers=`` or ``key=``
        return self._inner.submit(_one_torch_thread_call, self._pid, fn, args, kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if isinstance(self._inner, ProcessPoolExecutor):
            self._inner.shutdown(wait=wait, cancel_futures=cancel_futures)
        else:  # Dask's executor cancels what it has not finished when it does not wait
            self._inner.shutdown(wait=wait and not cancel_futures)

    def stop_now(self) -> None:
        """Cancel queued tasks and end the running ones (interrupt or error; finished results are kept)."""
        for proc in self._processes():
            proc.terminate()
        self.shutdown(wait=False, cancel_futures=True)


@contextlib.contextmanager
def open_executor(*, workers: int, scheduler: str | None = None,
                  mp_context: multiprocessing.context.BaseContext | None = None,
                  pool_of_one: bool = False) -> Iterator[ParallelExecutor | None]:
    """The executor of ``(workers, scheduler)`` for a ``with`` block (None: work in this process).

    On leaving the block normally, queued tasks are cancelled and the executor is shut down
    without waiting for running ones; on an exception (Ctrl-C included) the pool's processes are
    ended at once. A Dask client is closed in both cases.

    Args:
        workers: local processes (``>= 1``); ignored when ``scheduler`` is given.
        scheduler: Dask scheduler address (``tcp://host:8786``); None for the local pool.
        mp_context: start method of the local pool (default ``spawn``, see the module docstring).
        pool_of_one: with ``workers=1`` and no scheduler, still a pool of one process instead of
            None (work apart from the process that writes the results).
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not scheduler and int(workers) == 1 and not pool_of_one:
        yield None
        return
    if scheduler:
        client = _connect(scheduler)
        try:
            threads = sum(client.nthreads().values())
            yield from _run(ParallelExecutor(client.get_executor(), n_parallel=max(1, threads), where=scheduler))
        finally:
            client.close()
        return
    from .processes import exit_with_parent

    pool = ProcessPoolExecutor(max_workers=int(workers), mp_context=mp_context or multiprocessing.get_context("spawn"),
                               initializer=exit_with_parent, initargs=(os.getpid(),))
    processes = lambda: list((getattr(pool, "_processes", None) or {}).values())  # noqa: E731
    yield from _run(ParallelExecutor(pool, n_parallel=int(workers), where="process pool", processes=processes))


def _run(ex: ParallelExecutor) -> Iterator[ParallelExecutor]:
    """Yield ``ex``; stop it at once on an exception, else shut it down cancelling what is queued."""
    try:
        yield ex
    except BaseException:
        ex.stop_now()
        raise
    ex.shutdown(wait=False, cancel_futures=True)
