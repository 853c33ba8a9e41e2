"""Progress reporting for long loops: a tqdm bar on a terminal, plain lines in a log.

:func:`progress_bar` is the one place the project makes a progress bar. When the stream (standard
error by default) is a terminal it is a ``tqdm`` bar; otherwise (redirected to a file, a pipe, a CI
log) it is a :class:`LineProgress`, which prints one complete line each time another
``step_percent`` of the total is done (one line per step when the total is small, e.g. per
DAgger iteration) and a last line when closed, so that the log holds no carriage-return redraws.
Both offer the subset of tqdm's interface used here: iteration, ``update(n)``,
``set_postfix(**values)`` and ``close()`` (also as a context manager).
"""
from __future__ import annotations

import sys
import time
from typing import Any, Iterable, Iterator, TextIO

__all__ = ["progress_bar", "LineProgress", "is_terminal"]

#: Without a known total, a line at most this often [s] (and one when closed).
UNKNOWN_TOTAL_INTERVAL_S = 30.0


def is_terminal(stream: Any) -> bool:
    """Whether ``stream`` is an interactive terminal (False for files, pipes and closed streams)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class _Silent:
    """No output (``enabled=False``); iterates like the wrapped iterable."""

    def __init__(self, iterable: Iterable[Any] | None) -> None:
        self._iterable = iterable

    def __iter__(self) -> Iterator[Any]:
        return iter(self._iterable if self._iterable is not None else ())

    def update(self, n: float = 1) -> None: ...

    def set_postfix(self, **values: Any) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> "_Silent":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class LineProgress(_Silent):
    """Progress as whole lines: ``desc: 40% (120/300 IC), 35 s elapsed, about 52 s left [postfix]``,
    printed when another ``step_percent`` of ``total`` is done, and ``desc: done, N unit in T s``
    when closed (``desc: stopped at ...`` when closed before the total)."""

    def __init__(self, iterable: Iterable[Any] | None = None, *, total: float | None = None, initial: float = 0,
                 desc: str = "", unit: str = "it", stream: TextIO | None = None, step_percent: float = 10.0) -> None:
        super().__init__(iterable)
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        if not step_percent > 0:
            raise ValueError(f"step_percent must be positive, got {step_percent}")
        self.total, self.n, self.desc, self.unit = total, initial, desc or "progress", unit.strip() or "it"
        self._stream = stream if stream is not None else sys.stderr
        self._step = float(step_percent)
        self._t0 = self._last_line = time.monotonic()
        self._initial = initial
        self._postfix = ""
        self._closed = False
        self._next_percent = self._step * (int(self._percent() // self._step) + 1) if total else None

    def _percent(self) -> float:
        return 100.0 * self.n / self.total if self.total else 0.0

    def _count(self) -> str:
        n = f"{self.n:g}" if isinstance(self.n, float) else str(self.n)
        return f"{n}/{self.total:g} {self.unit}" if self.total else f"{n} {self.unit}"

    def _print(self, text: str) -> None:
        print(f"{self.desc}: {text}" + (f" [{self._postfix}]" if self._postfix else ""), file=self._stream, flush=True)
        self._last_line = time.monotonic()

    def __iter__(self) -> Iterator[Any]:
        for item in super().__iter__():
            yield item
            self.update(1)

    def update(self, n: float = 1) -> None:
        self.n += n
        now = time.monotonic()
        if self.total:
            if self._next_percent is not None and self._percent() >= self._next_percent and self.n < self.total:
                elapsed = now - self._t0
                done = self.n - self._initial
                left = elapsed * (self.total - self.n) / done if done > 0 else None
                self._print(f"{self._percent():.0f}% ({self._count()}), {elapsed:.0f} s elapsed"
                            + ("" if left is None else f", about {left:.0f} s left"))
                self._next_percent = self._step * (int(self._percent() // self._step) + 1)
        elif now - self._last_line >= UNKNOWN_TOTAL_INTERVAL_S:
            self._print(f"{self._count()}, {now - self._t0:.0f} s elapsed")

    def set_postfix(self, **values: Any) -> None:
        self._postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        elapsed = time.monotonic() - self._t0
        finished = not self.total or self.n >= self.total
        self._print(f"{'done' if finished else 'stopped at'} {self._count()} in {elapsed:.1f} s")


def progress_bar(iterable: Iterable[Any] | None = None, *, total: float | None = None, initial: float = 0,
                 desc: str = "", unit: str = "it", enabled: bool = True, stream: TextIO | None = None,
                 **tqdm_options: Any) -> Any:
    """A progress bar over ``iterable`` (or updated by hand up to ``total``) on ``stream`` (standard
    error): tqdm on a terminal, :class:`LineProgress` elsewhere, nothing when not ``enabled``.
    ``tqdm_options`` (``unit_scale``, ``smoothing``, ...) are passed to tqdm only."""
    if not enabled:
        return _Silent(iterable)
    stream = stream if stream is not None else sys.stderr
    if is_terminal(stream):
        from tqdm import tqdm

        return tqdm(iterable, total=total, initial=initial, desc=desc, unit=unit, file=stream, **tqdm_options)
    return LineProgress(iterable, total=total, initial=initial, desc=desc, unit=unit, stream=stream)
