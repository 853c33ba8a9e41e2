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

import asyncio
import contextlib
import multiprocessing
import multiprocessing.context
import os
import socket
import sys
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any, Callable, Iterator

__all__ = ["ParallelExecutor", "open_executor", "require_distributed", "check_scheduler", "check_scheduler_address",
           "scheduler_flag", "add_scheduler_args", "check_scheduler_args", "SCHEDULER_CONNECT_TIMEOUT_S"]


def require_distributed() -> None:
    """Raise one clear ``RuntimeError`` line when Dask's ``distributed`` package cannot be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise RuntimeError("a Dask scheduler needs the 'distributed' package, which is missing: "
                           "pip install 'dask[distributed]' (a dependency of fwuav-drake)") from None


#: seconds a scheduler has to answer Dask's handshake (``--connect-timeout``)
SCHEDULER_CONNECT_TIMEOUT_S = 30.0


def check_scheduler_address(address: object) -> str:
    """``address`` if it is a ``tcp://HOST:PORT`` Dask address, else one ``ValueError`` line.

    Only ``tcp://`` is taken: ``tls://`` needs certificates this project does not configure
    (tunnel a plain scheduler over SSH instead), and an empty address is refused rather than read
    as "no scheduler"."""
    text = address if isinstance(address, str) else ""
    if not text.strip():
        raise ValueError(f"the Dask scheduler address is empty: give tcp://HOST:PORT, or leave --scheduler out "
                         f"to work locally")
    scheme, sep, rest = text.partition("://")
    if not sep:
        raise ValueError(f"the Dask scheduler address {text!r} has no scheme: give tcp://HOST:PORT")
    if scheme == "tls":
        raise ValueError(f"the Dask scheduler address {text!r} is tls://, which needs TLS certificates that fwuav "
                         "does not configure: give tcp://HOST:PORT (over an SSH tunnel for a remote cluster)")
    if scheme != "tcp":
        raise ValueError(f"the Dask scheduler address {text!r} is not tcp://HOST:PORT (scheme {scheme!r})")
    host, colon, port = rest.rpartition(":")
    if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535 or "/" in rest or any(
            ch.isspace() for ch in rest):
        raise ValueError(f"the Dask scheduler address {text!r} is not tcp://HOST:PORT with a port in 1 .. 65535")
    return text


def scheduler_flag(text: str) -> str:
    """``argparse`` type of ``--scheduler``: :func:`check_scheduler_address`."""
    import argparse

    try:
        return check_scheduler_address(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_scheduler_args(parser: Any, help: str) -> None:
    """``--scheduler ADDRESS`` and ``--connect-timeout SECONDS`` on a command's parser."""
    from .validation import float_flag

    parser.add_argument("--scheduler", type=scheduler_flag, default=None, metavar="ADDRESS", help=help)
    parser.add_argument("--connect-timeout", type=float_flag(minimum=0.0, maximum=3600.0, min_exclusive=True),
                        default=SCHEDULER_CONNECT_TIMEOUT_S, metavar="SECONDS",
                        help=f"with --scheduler: seconds the scheduler has to answer Dask's handshake before the run "
                             f"is refused (default {SCHEDULER_CONNECT_TIMEOUT_S:g})")


def check_scheduler_args(args: Any) -> None:
    """A command's up-front scheduler check (:func:`check_scheduler`), before any work."""
    if getattr(args, "scheduler", None) is not None:
        check_scheduler(args.scheduler, timeout=args.connect_timeout)


async def _handshake(scheduler: str, timeout: float) -> None:
    from distributed import Client

    client = Client(scheduler, asynchronous=True, timeout=timeout)
    try:
        await asyncio.wait_for(client, timeout)  # the whole handshake, not only the TCP connect
    finally:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.close(), 5.0)


def _probe(scheduler: str, timeout: float) -> None:
    """Shake hands with ``scheduler`` under a hard deadline: one ``RuntimeError`` line for a silent
    server (an HTTP server waits for a request that never comes), one that answers in another
    protocol (Dask then reads a frame length out of foreign bytes), or a refused connection."""
    host, _, port = scheduler.partition("://")[2].rpartition(":")
    try:  # a plain TCP connect first: a refused or unroutable address is named as such, at once
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        reason = "no answer" if isinstance(err, TimeoutError) else (err.strerror or type(err).__name__)
        raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler!r}: {reason}") from None
    try:
        asyncio.run(_handshake(scheduler, timeout))
    except (TimeoutError, asyncio.TimeoutError):
        raise RuntimeError(f"no Dask scheduler answered at {scheduler!r} within {timeout:g} s "
                           "(--connect-timeout; is it a Dask scheduler?)") from None
    except (MemoryError, ValueError, TypeError, KeyError, UnicodeDecodeError, EOFError) as err:
        raise RuntimeError(f"{scheduler!r} did not answer as a Dask scheduler (another service on that port?): "
                           f"{type(err).__name__}") from None
    except OSError as err:
        raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler!r}: "
                           f"{' '.join(str(err).split()) or type(err).__name__}") from None


def _connect(scheduler: str, timeout: float = SCHEDULER_CONNECT_TIMEOUT_S) -> Any:
    check_scheduler(scheduler, timeout=timeout)
    from distributed import Client

    try:
        return Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError, ValueError, MemoryError) as err:
        raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler!r}: {err}") from None


def check_scheduler(scheduler: str, *, timeout: float = SCHEDULER_CONNECT_TIMEOUT_S) -> None:
    """Shake hands with ``scheduler`` once (at most ``timeout`` s): one clear line (``RuntimeError``,
    ``ValueError`` for a malformed address) now, when the address is unreachable, is not a Dask
    scheduler or ``distributed`` is missing, instead of in the middle of a long run."""
    check_scheduler_address(scheduler)
    require_distributed()
    if not (isinstance(timeout, (int, float)) and 0 < timeout < float("inf")):
        raise ValueError(f"the scheduler connect timeout must be a positive number of seconds, got {timeout!r}")
    _probe(scheduler, float(timeout))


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
                  pool_of_one: bool = False,
                  connect_timeout: float = SCHEDULER_CONNECT_TIMEOUT_S) -> Iterator[ParallelExecutor | None]:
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
        connect_timeout: seconds the scheduler has to answer the handshake (:func:`check_scheduler`).
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if scheduler is not None:
        check_scheduler_address(scheduler)  # '' is refused, not read as "work locally"
    if scheduler is None and int(workers) == 1 and not pool_of_one:
        yield None
        return
    if scheduler is not None:
        client = _connect(scheduler, connect_timeout)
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
