"""Cheap experts: a linear feedback on the normalised error, and its LQR design on the
linearised period map. Useful as a stand-in for the MPC expert (tests, quick experiments) and as
a baseline; the MPC expert of ``expert/`` is the real one.

Period map: with ``e_p`` the normalised error at the start of period ``p`` and ``u_p`` the 60
slopes of that period, ``e_{p+1} ~ A e_p + B u_p`` around the orbit. ``A`` (12x12) and ``B``
(12x60) are the period-map Jacobians of their one home,
:func:`fwuav_drake.systems.period_map.period_map_jacobians` (exact, by ``AutoDiffXd`` through the
Drake plant, in the orbit's own coordinates). ``B`` is taken on the zero-sum subspace, so the gain's slopes sum
to zero per channel; the LQR gain ``K`` solves the discrete Riccati equation with
``Q = I_12``, ``R = input_weight I`` (:func:`expert.period_map_lqr.period_map_lqr`, Drake's
``DiscreteTimeLinearQuadraticRegulator``, is the one home of the design). The expert returns ``u = -K e``.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.orbit import HoverOrbit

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


def period_map_jacobians(orbit: HoverOrbit, *, model=None, steps_per_period: int | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``(A (12,12), B (12,60))`` of the period map in normalised errors: those of
    :func:`fwuav_drake.systems.period_map.period_map_jacobians` (raw slopes, no projection)."""
    from fwuav_drake.systems.period_map import period_map_jacobians as one_home

    J = one_home(orbit, model=model, steps_per_period=steps_per_period)
    return J.A, J.B


def lqr_expert(orbit: HoverOrbit, *, model=None, steps_per_period: int | None = None,
               input_weight: float = 1.0) -> LinearFeedbackExpert:
    """The LQR feedback on the period map (see the module docstring): the gain of its one home,
    :func:`expert.period_map_lqr.period_map_lqr` (Drake's discrete LQR on the zero-sum slopes), with
    ``Q = I_12`` and ``R = input_weight I``."""
    from expert.period_map_lqr import period_map_lqr

    lqr = period_map_lqr(orbit, model=model, steps_per_period=steps_per_period, slope_effort=input_weight)
    return LinearFeedbackExpert(lqr.gain, name="lqr-period-map")
