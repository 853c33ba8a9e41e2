"""Checks of numbers given by a user (command-line flags and public API arguments).

Bad input gets one clear line naming the problem before any work starts; nothing is silently
clamped, rounded or replaced by a default. The same checks serve the API (:func:`check_int`,
:func:`check_float`, which raise ``ValueError``) and the command line (:func:`int_flag`,
:func:`float_flag`, ``argparse`` types whose refusal ``fwuav`` prints as one line with exit
status 2, ``docs/decisions.md`` "Input checks").
"""
from __future__ import annotations

import argparse
import math
import numbers
import os
from pathlib import Path
from typing import Callable

__all__ = ["check_int", "check_float", "int_flag", "float_flag", "SEED_MAX", "seed_flag", "npz_out_path"]

#: Largest seed accepted (``numpy.random.RandomState`` takes 0 .. 2**32 - 1; ``default_rng`` more).
SEED_MAX = 2**32 - 1


def _range_text(minimum: float | None, maximum: float | None, min_exclusive: bool) -> str:
    low = None if minimum is None else f"{'>' if min_exclusive else '>='} {minimum:g}"
    high = None if maximum is None else f"<= {maximum:g}"
    return " and ".join(t for t in (low, high) if t)


def check_int(value: object, name: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an ``int`` if it is an integer (``2.0`` is, ``2.5``, ``True`` and NaN are not)
    within ``[minimum, maximum]``; else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not isinstance(value, numbers.Integral):
        if not math.isfinite(float(value)) or float(value) != int(value):
            raise ValueError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
        raise ValueError(f"{name} must be an integer {_range_text(minimum, maximum, False)}, got {value!r}")
    return v


def check_float(value: object, name: str, *, minimum: float | None = None, maximum: float | None = None,
                min_exclusive: bool = False) -> float:
    """``value`` as a finite ``float`` within the bounds (``min_exclusive``: strictly above
    ``minimum``); else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    if minimum is not None and (v < minimum or (min_exclusive and v == minimum)) or (maximum is not None
                                                                                     and v > maximum):
        raise ValueError(f"{name} must be a number {_range_text(minimum, maximum, min_exclusive)}, got {value!r}")
    return v


def _flag(convert: Callable[[str], object], check: Callable[[object], object], what: str) -> Callable[[str], object]:
    def parse(text: str) -> object:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        try:
            return check(value)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err).replace("value must be", "expected", 1)) from None

    parse.__name__ = what  # argparse names the type in its own messages
    return parse


def int_flag(*, minimum: int | None = None, maximum: int | None = None) -> Callable[[str], int]:
    """An ``argparse`` type: an integer within ``[minimum, maximum]``."""
    return _flag(int, lambda v: check_int(v, "value", minimum=minimum, maximum=maximum), "an integer")  # type: ignore[return-value]


def float_flag(*, minimum: float | None = None, maximum: float | None = None,
               min_exclusive: bool = False) -> Callable[[str], float]:
    """An ``argparse`` type: a finite number within the bounds (``nan``/``inf`` refused)."""
    return _flag(float, lambda v: check_float(v, "value", minimum=minimum, maximum=maximum,
                                              min_exclusive=min_exclusive), "a number")  # type: ignore[return-value]


def seed_flag() -> Callable[[str], int]:
    """An ``argparse`` type for seeds: an integer in ``[0, SEED_MAX]``."""
    return int_flag(minimum=0, maximum=SEED_MAX)


def npz_out_path(text: str, flag: str = "--out") -> Path:
    """A result file flag's path: ending in ``.npz`` and not a directory (numpy would otherwise
    append ``.npz`` to ``out/`` and write ``./out.npz``); one ``ValueError`` line otherwise."""
    path = Path(text)
    if text.endswith(("/", os.sep)) or path.is_dir():
        raise ValueError(f"{flag} must name a .npz file, not a directory: {text!r}")
    if path.suffix != ".npz":
        raise ValueError(f"{flag} must name a .npz file (ending in .npz), got {text!r}")
    return path


def vector3_flag() -> Callable[[str], tuple[float, float, float]]:
    """An ``argparse`` type: three finite numbers ``X,Y,Z`` (e.g. a velocity or wind [m/s])."""

    def parse(text: str) -> tuple[float, float, float]:
        parts = text.split(",")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            values = ()
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
        return values  # type: ignore[return-value]

    parse.__name__ = "three numbers X,Y,Z"
    return parse


def three_numbers(value: object, name: str) -> "np.ndarray":
    """``value`` as a read-only 3-vector [m/s] (None is zeros); ``ValueError`` (one line) unless it is
    three finite numbers."""
    import numpy as np  # here, not at the top: the command line imports this module to parse flags
    if value is None:
        out = np.zeros(3)
    else:
        try:
            out = np.array(value, dtype=float)
        except (TypeError, ValueError):
            out = None
        if out is None or out.shape != (3,) or not np.all(np.isfinite(out)):
            raise ValueError(f"{name} must be three finite numbers [m/s], got {value!r}")
    out = out + 0.0  # no negative zeros
    out.setflags(write=False)
    return out
