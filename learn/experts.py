"""Cheap experts: a linear feedback on the normalised error, and its LQR design on the
linearised period map. Useful as a stand-in for the MPC expert (tests, quick experiments) and as
a baseline; the MPC expert of ``expert/`` is the real one.

Period map: with ``e_p`` the normalised error at the start of period ``p`` and ``u_p`` the 60
slopes of that period, ``e_{p+1} ~ A e_p + B u_p`` around the orbit. ``A`` (12x12) and ``B``
(12x60) come from one batch of central differences through the integrator (attitude perturbed
by ``R_d exp(hat(dtheta))``). ``B`` is taken on the zero-sum subspace, so the gain's slopes sum
to zero per channel; the LQR gain ``K`` solves the discrete Riccati equation with
``Q = I_12``, ``R = input_weight I_60``. The expert returns ``u = -K e``.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.tracking import normalised_error, perturb_states

__all__ = ["LinearFeedbackExpert", "period_map_jacobians", "lqr_expert"]


class LinearFeedbackExpert:
    """``slopes = -K e`` for normalised errors ``e`` (B,12); ``K`` (60,12) [rad/s]."""

    wants_state = False

    def __init__(self, gain: np.ndarray, *, name: str = "linear-feedback") -> None:
        K = np.array(gain, dtype=float)
        if K.shape != (60, 12) or not np.all(np.isfinite(K)):
            raise ValueError(f"gain must be a finite (60, 12) matrix, got shape {K.shape}")
        K.setflags(write=False)
        self.gain = K
        self.name = name

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        return -np.atleast_2d(np.asarray(errors, dtype=float)) @ self.gain.T


def _zero_sum_basis() -> np.ndarray:
    """Orthonormal basis (60, 54) of the slopes whose 10 segments sum to zero per channel."""
    P = np.eye(60) - np.kron(np.ones((10, 10)) / 10, np.eye(6))
    w, v = np.linalg.eigh(P)
    return v[:, w > 0.5]


def period_map_jacobians(orbit: HoverOrbit, *, model=None, steps_per_period: int | None = None,
                         state_step: float = 1e-3, slope_step: float = 1e-2) -> tuple[np.ndarray, np.ndarray]:
    """``(A (12,12), B (12,60))`` of the period map in normalised errors, by central differences
    (one batched simulation of ``2 (12 + 60)`` states plus the nominal)."""
    model = orbit.model() if model is None else model
    K = steps_per_period or orbit.steps_per_period
    E = np.eye(12)
    dX = np.concatenate([E * state_step, -E * state_step, np.zeros((120, 12))]) * orbit.scales
    X = perturb_states(orbit.X0, dX)
    S = np.concatenate([np.zeros((24, 60)), np.eye(60) * slope_step, -np.eye(60) * slope_step])
    X = np.concatenate([orbit.X0[None], X])
    S = np.concatenate([np.zeros((1, 60)), S])
    # the raw slopes (no projection or clipping: the difference steps are the point)
    raw = PeriodSettings(steps_per_period=K, zero_sum_projection=False, clip=False)
    X_end = advance_period(model, X, np.zeros((X.shape[0], 6)), period_index=0, settings=raw, reference_state=orbit.X0,
                           scales=orbit.scales, slopes=S).X
    e = normalised_error(X_end, orbit.X0, orbit.scales)
    A = (e[1:13] - e[13:25]).T / (2 * state_step)
    B = (e[25:85] - e[85:145]).T / (2 * slope_step)
    return A, B


def lqr_expert(orbit: HoverOrbit, *, model=None, steps_per_period: int | None = None,
               input_weight: float = 1.0) -> LinearFeedbackExpert:
    """The LQR feedback on the period map (see the module docstring)."""
    from scipy.linalg import solve_discrete_are

    A, B = period_map_jacobians(orbit, model=model, steps_per_period=steps_per_period)
    Z = _zero_sum_basis()
    Bz = B @ Z
    R = input_weight * np.eye(Bz.shape[1])
    P = solve_discrete_are(A, Bz, np.eye(12), R)
    Kz = np.linalg.solve(R + Bz.T @ P @ Bz, Bz.T @ P @ A)
    return LinearFeedbackExpert(Z @ Kz, name="lqr-period-map")
