"""Which backend evaluates the right-hand side and the integration steps.

* ``"compiled"`` (default): the component core compiled by numba (:mod:`fwuav_drake.compiled_kernel`),
  chunks of states evaluated side by side as vector lanes, the chunks in parallel threads from
  :data:`PARALLEL_MIN_BATCH` states on.
* ``"numpy"``: the same functions run as Python on floats (one state) and as NumPy on batch-last
  rows: the baseline, bit for bit the results of the artefacts made before the compiled kernel.

Both evaluate the same source (``@kernel_function`` functions); they agree to round-off
(``tests/test_compiled_kernel.py``: 1e-12 relative). The environment variable ``FWUAV_BACKEND``
(read at import) sets the default; :func:`set_backend` and the context manager :func:`use_backend`
change it for the process. :class:`~fwuav_drake.dynamics.DynamicsTerms` (all intermediates) are
always assembled by NumPy.
"""
from __future__ import annotations

import contextlib
import os
from typing import Iterator

__all__ = ["BACKENDS", "PARALLEL_MIN_BATCH", "get_backend", "set_backend", "use_backend", "compiled_enabled"]

BACKENDS = ("compiled", "numpy")

#: Batches of at least this many states are split over numba's threads (smaller ones: one thread,
#: the pool's wake-up costs more than it saves), in the main thread of the main process only: a
#: worker of a process pool or a Python thread runs the loop on its own thread.
PARALLEL_MIN_BATCH = 256


def _checked(name: str, source: str) -> str:
    value = str(name).strip().lower()
    if value not in BACKENDS:
        raise ValueError(f"{source} must be one of {BACKENDS}, got {name!r}")
    return value


_backend = _checked(os.environ.get("FWUAV_BACKEND", "compiled") or "compiled", "FWUAV_BACKEND")


def get_backend() -> str:
    """The backend in use: ``"compiled"`` or ``"numpy"``."""
    return _backend


def set_backend(name: str) -> None:
    """Select the backend for this process (``"compiled"`` or ``"numpy"``)."""
    global _backend
    _backend = _checked(name, "backend")


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Run a block with ``name`` selected, then restore the previous backend."""
    previous = get_backend()
    set_backend(name)
    try:
        yield
    finally:
        set_backend(previous)


def compiled_enabled() -> bool:
    """Whether the compiled backend is selected."""
    return _backend == "compiled"
