"""Policies for the closed loop and the output conditioning applied before slopes take effect
(``decisions.md``, "Time grid and control").

A *policy* is any callable mapping a batch of normalised 12-dim errors (B,12) (the tracking error
divided by ``PV``) to a batch of 60 slopes (B,60) [rad/s], segment-major: entry ``6 s + j`` is the
slope of channel ``j`` on segment ``s``.

Note: :func:`zero_sum_projection` and :func:`clip_slopes` are the project-wide conditioning rules.
They live here until a shared home (``fwuav_drake.policies``) exists, at which point this module
should re-export them from there.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from fwuav_drake.integrators import N_SEGMENTS

__all__ = ["Policy", "ZeroPolicy", "LinearPolicy", "zero_sum_projection", "clip_slopes", "slope_bound",
           "condition_slopes", "N_CHANNELS", "N_SLOPES"]  # fmt: skip

#: Wing-deviation channels and slopes per period.
N_CHANNELS = 6
N_SLOPES = N_CHANNELS * N_SEGMENTS


class Policy(Protocol):
    """``(B,12)`` normalised errors -> ``(B,60)`` slopes [rad/s]."""

    def __call__(self, errors: np.ndarray) -> np.ndarray: ...


class ZeroPolicy:
    """The open-loop baseline: no deviation, ever."""

    name = "zero"

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        return np.zeros((np.shape(errors)[0], N_SLOPES))

    def __repr__(self) -> str:
        return "ZeroPolicy()"


class LinearPolicy:
    """``slopes = errors @ gain.T + offset`` with a fixed (60,12) gain [rad/s per unit error]: a simple,
    picklable policy for tests and baselines."""

    name = "linear"

    def __init__(self, *, gain: np.ndarray, offset: np.ndarray | None = None) -> None:
        g = np.asarray(gain, dtype=float)
        if g.shape != (N_SLOPES, 12):
            raise ValueError(f"gain must have shape ({N_SLOPES}, 12), got {g.shape}")
        self.gain = g
        self.offset = np.zeros(N_SLOPES) if offset is None else np.asarray(offset, dtype=float).reshape(N_SLOPES)

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        return np.asarray(errors, dtype=float) @ self.gain.T + self.offset

    def __repr__(self) -> str:
        return f"LinearPolicy(|gain|={np.linalg.norm(self.gain):.3g}, |offset|={np.linalg.norm(self.offset):.3g})"


def slope_bound(frequency: float) -> float:
    """The slope bound ``0.5 f`` [rad/s] for flapping frequency ``f`` [Hz]."""
    if not (np.isfinite(frequency) and frequency > 0):
        raise ValueError(f"flapping frequency must be positive, got {frequency}")
    return 0.5 * float(frequency)


def zero_sum_projection(slopes: np.ndarray) -> np.ndarray:
    """Per channel, subtract the mean over the 10 segments, so each channel's slopes sum to zero and
    the deviation returns to its start value at the period end. (B,60) -> (B,60)."""
    s = np.asarray(slopes, dtype=float)
    per = s.reshape(s.shape[:-1] + (N_SEGMENTS, N_CHANNELS))
    return (per - per.mean(axis=-2, keepdims=True)).reshape(s.shape)


def clip_slopes(slopes: np.ndarray, bound: float) -> np.ndarray:
    """Clip every slope to ``|slope| <= bound`` [rad/s]."""
    if not (bound > 0):
        raise ValueError(f"slope bound must be positive, got {bound}")
    return np.clip(np.asarray(slopes, dtype=float), -bound, bound)


def condition_slopes(slopes: np.ndarray, *, project: bool, bound: float | None) -> np.ndarray:
    """The slopes that are applied: zero-sum projection (if ``project``), then clipping to ``bound``
    (if not None). Clipping after projection can break the zero sum slightly; this is the order of
    ``decisions.md`` (project, then clip the applied slopes)."""
    s = zero_sum_projection(slopes) if project else np.asarray(slopes, dtype=float)
    return clip_slopes(s, bound) if bound is not None else s


PolicyFn = Callable[[np.ndarray], np.ndarray]
