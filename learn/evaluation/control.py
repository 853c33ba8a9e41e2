"""Policies for the closed loop. The slope post-processing (zero-sum projection, clipping to
``|slope| <= 0.5 f``) and the standard policies live in :mod:`fwuav_drake.slope_policies`, shared with
the Drake ``PeriodicPolicyController``; this module re-exports them and adds a linear policy.

A *policy* maps a batch of normalised 12-dim errors (B,12) to a batch of 60 slopes (B,60)
[rad/s], segment-major (entry ``6 s + j`` is channel ``j`` on segment ``s``); one with
``wants_state = True`` receives the measured states (B,18) instead (the MPC expert).
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.slope_policies import (
    N_CHANNELS,
    N_SLOPES,
    ConstantSchedulePolicy,
    SlopePolicy,
    ZeroPolicy,
    clip_slopes,
    load_slope_policy,
    policy_name,
    postprocess_slopes,
    project_zero_sum,
    slope_bound,
)

__all__ = ["SlopePolicy", "ZeroPolicy", "ConstantSchedulePolicy", "LinearPolicy", "project_zero_sum", "clip_slopes",
           "postprocess_slopes", "slope_bound", "load_slope_policy", "policy_name", "N_CHANNELS", "N_SLOPES"]  # fmt: skip


class LinearPolicy:
    """``slopes = errors @ gain.T + offset`` with a fixed (60,12) gain [rad/s per unit normalised
    error]: a simple, picklable policy for tests and baselines."""

    wants_state = False

    def __init__(self, *, gain: np.ndarray, offset: np.ndarray | None = None, name: str = "linear") -> None:
        g = np.asarray(gain, dtype=float)
        if g.shape != (N_SLOPES, 12):
            raise ValueError(f"gain must have shape ({N_SLOPES}, 12), got {g.shape}")
        self.gain = g
        self.offset = np.zeros(N_SLOPES) if offset is None else np.asarray(offset, dtype=float).reshape(N_SLOPES)
        self.name = name

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        return np.asarray(errors, dtype=float) @ self.gain.T + self.offset

    def __repr__(self) -> str:
        return f"LinearPolicy(name={self.name!r})"
