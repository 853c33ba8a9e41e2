"""A conditioned policy flown with the offset-free expert's wind estimator and orbit schedule.

:class:`PolicyDecider` is a decider of :func:`expert.offset_free.fly_scheduled` (the loop the MPC
expert's :class:`~expert.offset_free.MPCDecider` also runs in): each period the estimate ``w_hat``
schedules the orbit (:func:`expert.orbit_schedule.commanded_orbit`), the policy decides the slopes from
the normalised errors ``e`` to that orbit (in the frame translated to the reference point) and the
condition ``[v, w_c]`` (commanded velocity, a wind [m/s]), the plant flies them post-processed as the
evaluator does (zero-sum projection and clipping), and the estimator corrects ``w_hat`` from the
slopes applied. :func:`run_scheduled_policy` is that loop with the settings a conditioned policy
needs.

Which wind ``w_c`` the condition carries (``condition``):

* ``"estimate"``: the horizontal estimate itself; the policy is called on ``[e, v, w_hat]`` as the
  Drake :class:`~fwuav_drake.systems.conditioned_controller.ConditionedPolicyController` calls it
  (its heading frame is the direction of ``v - w_hat``).
* ``"orbit"``: the scheduled orbit's own wind, and the errors and condition turned into the orbit's
  heading frame (``R_z(-psi_orbit)``, exact by the heading symmetry): the policy sees the condition
  of the orbit it tracks, as in training. A scheduled forward orbit flies its air velocity along its
  heading, so there the turn equals the policy's own heading frame (that of ``v - w``); it changes the
  input only for a turned hover (no air speed, hence heading 0 in the policy's frame), which the
  schedule flies while it turns into the air.

The policy's training conditions fly along their air velocity; the offset-free expert keeps its
heading and meets a crosswind through its model. The policy's schedule therefore turns the orbit into
the air (``NewtonSchedule(forward_only=True)``, at most ``max_turn_deg`` per period); what was
measured is in ``lab/NOTES.md`` ("A conditioned policy in wind").
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from expert.offset_free import OffsetFreeConfig, OffsetFreeRun, PeriodDecision, fly_scheduled
from expert.orbit_schedule import NewtonSchedule
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.orbit import shipped_orbit, start_orbit_name
from fwuav_drake.periodic_orbit import orbit_heading
from fwuav_drake.tracking import normalised_error, state_weights

from .conditioned_policy import ConditionedPolicy
from .flight_condition import _rot_z_t

__all__ = ["CONDITIONS", "PolicyDecider", "policy_offset_free_config", "run_scheduled_policy"]

CONDITIONS = ("estimate", "orbit")
#: Default largest turn of the policy's scheduled orbit per period [deg] (lab/NOTES.md).
DEFAULT_MAX_TURN_DEG = 15.0


class PolicyDecider:
    """A conditioned policy as a decider of :func:`expert.offset_free.fly_scheduled` (module docstring).

    Args:
        policy: a :class:`~learn.conditioned_policy.ConditionedPolicy` (18 inputs).
        condition: ``"estimate"`` or ``"orbit"``: the wind of the condition.
        steps_per_period: CG4 steps per period ``K``.

    The recorded weighted error uses ``1/PV`` of the orbit (the evaluator's and the MPC's default);
    each period's record is the policy's raw slopes (60,)."""

    zero_sum_projection = True
    clip = True

    def __init__(self, policy: ConditionedPolicy, *, condition: str = "orbit", steps_per_period: int = 100) -> None:
        if not isinstance(policy, ConditionedPolicy):
            raise TypeError(f"a scheduled policy is a ConditionedPolicy, got {type(policy).__name__}")
        if condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
        self.policy, self.condition, self.steps_per_period = policy, condition, int(steps_per_period)

    def inputs(self, X_translated: np.ndarray, orbit: Any, velocity: np.ndarray, wind_estimate: np.ndarray) -> np.ndarray:
        """The policy's input ``[e, v, w_c]`` (18,) of a period (see the module docstring)."""
        e = normalised_error(np.asarray(X_translated, float)[None], orbit.X0, orbit.scales)[0]
        v = np.asarray(velocity, dtype=float)
        if self.condition == "estimate":
            w = np.array([wind_estimate[0], wind_estimate[1], 0.0])
            return np.concatenate([e, v, w])
        Rt = _rot_z_t(np.array(orbit_heading(orbit)))
        e = np.array(e)
        e[0:3], e[6:9] = Rt @ e[0:3], Rt @ e[6:9]
        return np.concatenate([e, Rt @ v, Rt @ np.asarray(orbit.wind, float)])

    def decide(self, period: int, X_translated: np.ndarray, orbit: Any, model_wind: np.ndarray,
               velocity: np.ndarray, wind_estimate: np.ndarray, *, rng: np.random.Generator) -> PeriodDecision:
        slopes = np.asarray(self.policy(self.inputs(X_translated, orbit, velocity, wind_estimate)), dtype=float)
        return PeriodDecision(slopes=slopes, weights=state_weights(orbit.scales), record=slopes)


def policy_offset_free_config(max_turn_deg: float = DEFAULT_MAX_TURN_DEG, **changes: Any) -> OffsetFreeConfig:
    """The offset-free settings a scheduled policy flies with: the expert's estimator and Newton
    schedule, the orbit turned into the air by at most ``max_turn_deg`` per period."""
    return replace(OffsetFreeConfig(), max_turn_deg=float(max_turn_deg), **changes)


def run_scheduled_policy(policy: ConditionedPolicy, x0: np.ndarray, commands: Any, *, start: str,
                         disturbance: Disturbance, offset_free: OffsetFreeConfig | None = None,
                         condition: str = "orbit", newton: NewtonSchedule | None = None,
                         divergence_threshold: float | None = None, steps_per_period: int = 100,
                         initial_estimate: Any = None, initial_heading: float = 0.0) -> OffsetFreeRun:
    """Fly ``policy`` from the period-start state ``x0`` (18,) for ``len(commands)`` periods ((P, 3)
    commanded velocities [m/s]) in the plant ``disturbance``, with the offset-free expert's estimator
    and schedule (``offset_free``, default :func:`policy_offset_free_config`). ``newton``: a
    ``NewtonSchedule(start, forward_only=True)`` to share solved orbits across runs (None: a new one).
    ``initial_estimate``, ``initial_heading``: as :func:`~expert.offset_free.fly_scheduled`'s. The run's
    ``solutions`` are the policy's raw slopes per period."""
    variant = shipped_orbit(start_orbit_name(start)).variant
    if variant != policy.variant:
        raise ValueError(f"policy {policy.name} was trained for the {policy.variant!r} variant, the run starts "
                         f"from the {variant!r} one")
    of = policy_offset_free_config() if offset_free is None else offset_free
    if newton is None and of.schedule == "newton":
        newton = NewtonSchedule(start, forward_only=True)
    decider = PolicyDecider(policy, condition=condition, steps_per_period=steps_per_period)
    return fly_scheduled(x0, commands, start=start, disturbance=disturbance, decider=decider, offset_free=of,
                         rng=np.random.default_rng(0), divergence_threshold=divergence_threshold, newton=newton,
                         initial_estimate=initial_estimate, initial_heading=initial_heading)
