"""The Drake event grid shared by the plant, the wing-deviation schedule and the controller: how
many CG4 steps one event takes (one step, one control segment or one period), the events' period,
the size of the ``wing_deviation`` signal, the steps of one event in one kernel call, and the
scalar types the systems' templates offer (``symbolic.Expression`` refused in one line, why:
:data:`SYMBOLIC_REFUSAL`)."""
from __future__ import annotations

from typing import Any

import numpy as np
from pydrake.autodiffutils import AutoDiffXd

from ..backends import compiled_enabled
from ..integrators import CG4_A, CG4_B, CG4_C, N_SEGMENTS, crouch_grossman_step
from ..model import FlappingWingModel

__all__ = ["WING_DEVIATION_SIZE", "SCALAR_TYPES", "SYMBOLIC_REFUSAL", "validate_steps_per_event",
           "wing_deviation_size", "event_interval", "crouch_grossman_steps", "refuse_symbolic"]

#: Size of the ``wing_deviation`` input: six deviations [rad] then their six slopes [rad/s].
WING_DEVIATION_SIZE = 12

#: The scalar types of the systems' templates. Not ``symbolic.Expression`` (:data:`SYMBOLIC_REFUSAL`).
SCALAR_TYPES = (float, AutoDiffXd)

#: Why the plant and the schedule refuse ``ToSymbolic`` (``docs/drake_systems.md``): both measured.
SYMBOLIC_REFUSAL = (
    "does not support symbolic.Expression: its outputs need the concrete event time (the kinematics' phase, "
    "the step index), which DiagramBuilder.Build's symbolic sparsity pass replaces by a variable, and one "
    "CG4 step's Expression is a graph Drake evaluates as a tree (one step, evaluated at a point, did not "
    "finish in 10 minutes); use ToAutoDiffXd for derivatives")

def validate_steps_per_event(steps_per_event: Any, steps_per_period: int) -> int:
    """The CG4 steps per Drake event: 1 (one event per step), ``steps_per_period / 10`` (one event
    per control segment, in which the deviation is linear) or ``steps_per_period`` (one event per
    period); anything else is refused."""
    per_segment = int(steps_per_period) // N_SEGMENTS
    if isinstance(steps_per_event, bool) or not isinstance(steps_per_event, (int, np.integer)) \
            or int(steps_per_event) not in (1, per_segment, int(steps_per_period)):
        raise ValueError(f"steps_per_event must be 1 or the steps of one control segment ({per_segment}) or of one "
                         f"period ({int(steps_per_period)}), got {steps_per_event!r}")
    return int(steps_per_event)


def wing_deviation_size(steps_per_period: int, steps_per_event: int) -> int:
    """Size of the plant's ``wing_deviation`` input (and the schedule's output): 12 (``[Delta,
    slope]`` at the event's start), or ``12 K`` with one event per period (the rows ``[Delta_j,
    slope_j]`` of the period's ``K`` steps, the schedule's arithmetic done once per period)."""
    return WING_DEVIATION_SIZE * (int(steps_per_event) if int(steps_per_event) == int(steps_per_period) else 1)


def event_interval(period: float, steps_per_period: int, steps_per_event: int) -> float:
    """The period [s] of the systems' periodic events: ``(T / K) M``, the same float in the plant,
    the schedule and the controller, so that their events fall on the same instants."""
    return (float(period) / int(steps_per_period)) * int(steps_per_event)


def crouch_grossman_steps(model: FlappingWingModel, t0: float, X: np.ndarray, h: float, n_steps: int,
                          delta: np.ndarray | None = None, delta_rate: np.ndarray | None = None, *,
                          wind: np.ndarray | None = None, first_step: int = 0) -> np.ndarray:
    """``n_steps`` CG4 steps of :func:`~fwuav_drake.integrators.crouch_grossman_step` from states
    ``X`` (B,18), step ``j`` at ``t0 + (first_step + j) h`` [s] (the time the plain integrator and
    Drake's per-step events give step ``first_step + j`` of a run from ``t0``) with ``delta[j]``,
    ``delta_rate[j]`` ((n_steps, 6) [rad], [rad/s], or None) and the held ``wind`` (3,) [m/s] (or
    the model's). Returns the states after every step, (B, n_steps, 18). The compiled backend runs
    them in one call (:func:`~fwuav_drake.compiled_integration.cg4_trajectory`, bit for bit the
    single steps); otherwise (or with a time-dependent model wind and no held wind) one step at a time."""
    n, k0 = int(n_steps), int(first_step)
    if compiled_enabled():
        from ..compiled_integration import cg4_trajectory, trajectory_supported

        if wind is not None or trajectory_supported(model):
            return cg4_trajectory(model, t0, X, h, n, delta, delta_rate, (CG4_A, CG4_B, CG4_C), 1, wind=wind,
                                  first_step=k0)
    out = np.empty((X.shape[0], n, 18))
    for j in range(n):
        X = crouch_grossman_step(model, t0 + (k0 + j) * h, X, h, None if delta is None else delta[j][None],
                                 None if delta_rate is None else delta_rate[j][None], wind=wind)
        out[:, j] = X
    return out


def refuse_symbolic(template: Any, name: str) -> None:
    """Give every instantiation of ``template`` a ``ToSymbolic`` that refuses in one line naming why
    (:data:`SYMBOLIC_REFUSAL`; ``TemplateSystem`` installs its own generic one when it instantiates)."""
    def to_symbolic(self: Any) -> Any:
        raise RuntimeError(f"{name} {SYMBOLIC_REFUSAL}")

    for T in SCALAR_TYPES:
        template[T].ToSymbolic = to_symbolic
