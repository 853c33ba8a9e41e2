"""The offset-free expert's re-plan within a period (``OffsetFreeConfig.replan_segment``): the horizon
problem with the slopes already flown held, its solve with the expert's fallback, and the period's
slopes spliced from the first plan and the re-plan."""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from fwuav_drake.integrators import N_SEGMENTS

from .mpc import MPCConfig, MPCProblem, MPCSolution

__all__ = ["PinnedStartProblem", "replanned_solution", "spliced_slopes", "heading_axes", "mostly_across",
           "replanned_model_wind"]


class PinnedStartProblem(MPCProblem):
    """``base``'s horizon problem with its first ``len(pinned)`` slopes held at ``pinned`` [rad/s] (to
    ``1e-9``): the re-plan of a period whose first segments have been flown (``replan_segment``)."""

    def __init__(self, base: MPCProblem, pinned: np.ndarray, config: MPCConfig | None = None) -> None:
        super().__init__(base.orbit, config or base.config, model=base.model)
        self.pinned = np.asarray(pinned, dtype=float)

    def sqp_problem(self, X0: np.ndarray, t0: float, *, counter: Any = None) -> Any:
        q = super().sqp_problem(X0, t0, counter=counter)
        lower, upper = q.lower.copy(), q.upper.copy()
        n = len(self.pinned)
        lower[:n], upper[:n] = self.pinned - 1e-9, self.pinned + 1e-9
        return replace(q, lower=lower, upper=upper)

    def mathematical_program(self, X0: np.ndarray, t0: float, *, counter: Any = None) -> tuple[Any, Any]:
        prog, v = super().mathematical_program(X0, t0, counter=counter)
        prog.AddBoundingBoxConstraint(self.pinned - 1e-9, self.pinned + 1e-9, v[:len(self.pinned)])
        return prog, v


def replanned_solution(solver: Any, key: tuple, X_translated: np.ndarray, flown: np.ndarray,
                       guess: MPCSolution, *, rng: np.random.Generator, first_period: bool) -> MPCSolution:
    """The solve of ``solver``'s problem ``key`` from the period-start state with the slopes ``flown``
    (6 m,) of the segments already flown held, from ``guess``'s slopes, with the expert's fallback
    (:meth:`expert.offset_free.CommandedSolver.with_fallback`)."""
    base = solver.problems[key]
    slopes = np.array(guess.slopes)
    slopes[:len(flown)] = flown
    sol = PinnedStartProblem(base, flown).solve(X_translated, rng=rng, first_period=first_period, guess_slopes=slopes)
    return solver.with_fallback(lambda: PinnedStartProblem(base, flown, solver.fallback_config()), X_translated, sol,
                                rng=rng, first_period=first_period, guess_slopes=slopes)


def spliced_slopes(first: np.ndarray, second: np.ndarray, segments: int) -> np.ndarray:
    """A period's slopes (60,) [rad/s]: ``first``'s on its first ``segments`` segments, then ``second``'s,
    each channel's remaining slopes shifted alike so that its slopes sum to zero over the period as
    both inputs' do (the deviation returns to zero at the period end)."""
    a, b = np.asarray(first, float).reshape(N_SEGMENTS, 6), np.asarray(second, float).reshape(N_SEGMENTS, 6)
    out = np.vstack([a[:segments], b[segments:]])
    out[segments:] -= out.sum(0) / (N_SEGMENTS - segments)
    return out.ravel()


def heading_axes(heading: float) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal unit vectors along and across the heading [rad] (3,) each."""
    return np.array([np.cos(heading), np.sin(heading), 0.0]), np.array([-np.sin(heading), np.cos(heading), 0.0])


def mostly_across(change: np.ndarray, heading: float) -> bool:
    """Whether the estimate's ``change`` [m/s] (3,) is larger across the heading than along it
    (``OffsetFreeConfig.lateral_gate``: a crosswind's first estimate, not a gust along the heading)."""
    along, across = heading_axes(heading)
    return abs(float(change @ across)) > abs(float(change @ along))


def replanned_model_wind(told: np.ndarray, estimate: np.ndarray, change: np.ndarray, heading: float,
                         offset_free: Any) -> tuple[np.ndarray, float] | None:
    """``(model wind [m/s] (3,), its part across the heading before rounding)`` of a re-plan within
    the period, or None for no re-plan: the wind ``told`` with its part across the heading moved to
    the part-period ``estimate``'s (by at most ``schedule_step``, rounded to 1 mm/s as the period's),
    when the two differ by more than ``steady_tolerance`` (and, with ``lateral_gate``, the estimate's
    ``change`` is mostly across)."""
    of = offset_free
    across = heading_axes(heading)[1]
    gap = float(estimate @ across) - float(told @ across)
    if abs(gap) <= of.steady_tolerance or (of.lateral_gate and not mostly_across(change, heading)):
        return None
    lateral = float(told @ across) + float(np.clip(gap, -of.schedule_step, of.schedule_step))
    return np.round(told + (lateral - float(told @ across)) * across, 3), lateral
