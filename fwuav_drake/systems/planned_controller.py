"""``PlannedPolicyController``: a conditioned policy flying a :class:`~fwuav_drake.systems.flight_plan.FlightPlan`
(a command step, say), deciding once per period from the error to the period's orbit and the
condition read from its input port.

The periodic controller (:class:`~fwuav_drake.systems.controller.PeriodicPolicyController`) decides
on one orbit at one period; a plan's periods differ in length and orbit (the 0.5 m/s forward orbit
beats at 10.87 Hz, the hover at 11.76 Hz). This controller declares one periodic unrestricted
update per block of the plan (gated to the block's period starts, as the plan's plant and schedule
do) and, at the start of period ``p``:

1. advances the reference point ``r`` (discrete state): ``r_0`` (the first orbit's phase-0
   position by default), then ``r_p = r_{p-1} + v_{p-1} T_{p-1}`` with ``v`` the orbit's mean inertial
   velocity (a hover holds its place);
2. reads the condition ``c`` (input port ``condition``, n_c entries: e.g. ``[v, w_hat]`` from a wind
   estimator, ``expert.wind_estimator_system``);
3. calls the policy on ``[e, c]`` (1, 12 + n_c), ``e`` the normalised error of the state translated
   by ``r`` against the period's orbit's ``X0`` and ``PV``;
4. post-processes the slopes as the evaluator does (zero-sum projection, clipping to ``0.5 f`` of
   the period's orbit; each switchable) and holds them (output ``slopes``).

The same period as :func:`fwuav_drake.closed_loop_period.advance_period` with the reference point
translated out (``expert.offset_free.fly_scheduled``, its NumPy twin). Float only.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State

from ..slope_policies import N_SLOPES, policy_name, postprocess_slopes, slope_bound
from ..state import STATE_SIZE
from ..tracking import normalised_error
from .conditioned_controller import condition_size
from .flight_plan import FlightPlan

__all__ = ["PlannedPolicyController"]


class PlannedPolicyController(LeafSystem):
    """A conditioned policy on a flight plan (module docstring).

    Args:
        plan: the flight plan (the orbit of each period).
        policy: a callable on ``[e, c]`` (B, 12 + n_c) -> raw slopes (B, 60) [rad/s] with an integer
            ``condition_size = n_c > 0`` (a ``learn.conditioned_policy.ConditionedPolicy``).
        reference_point: ``r_0`` [m] (3,) (default: the first orbit's phase-0 position).
        zero_sum_projection, clip_slopes: the post-processing of the slopes.

    Ports: inputs ``state`` (18), ``condition`` (n_c); outputs (from discrete state) ``slopes`` (60,
    applied) [rad/s], ``reference_point`` (3) [m], ``policy_error`` (12) and ``policy_condition``
    (n_c): what the last decision saw.
    """

    def __init__(self, *, plan: FlightPlan, policy: Any, reference_point: Any = None,
                 zero_sum_projection: bool = True, clip_slopes: bool = True) -> None:
        super().__init__()
        if not isinstance(plan, FlightPlan):
            raise TypeError(f"plan must be a FlightPlan, got {type(plan).__name__}")
        n = condition_size(policy)
        if n == 0:
            raise TypeError(f"policy {policy_name(policy)} declares no condition_size: it needs no condition port")
        variant = getattr(policy, "variant", None)
        if isinstance(variant, str) and variant != plan.orbit(0).variant:
            raise ValueError(f"policy {policy_name(policy)} was trained for the {variant!r} model variant, "
                             f"the plan flies {plan.orbit(0).variant!r}")
        self.plan, self.policy, self.n_condition = plan, policy, n
        r0 = plan.orbit(0).X0[0:3] if reference_point is None else np.asarray(reference_point, dtype=float)
        if r0.shape != (3,) or not np.all(np.isfinite(r0)):
            raise ValueError(f"reference_point must be three finite numbers [m], got {reference_point!r}")
        self.zero_sum_projection, self.clip_slopes = bool(zero_sum_projection), bool(clip_slopes)
        self.state_input = self.DeclareVectorInputPort("state", STATE_SIZE)
        self.condition_input = self.DeclareVectorInputPort("condition", n)
        self.slopes_index = self.DeclareDiscreteState(N_SLOPES)
        self.reference_index = self.DeclareDiscreteState(np.array(r0, dtype=float))
        self.error_index = self.DeclareDiscreteState(12)
        self.condition_index = self.DeclareDiscreteState(n)
        self.slopes_output = self.DeclareStateOutputPort("slopes", self.slopes_index)
        self.reference_output = self.DeclareStateOutputPort("reference_point", self.reference_index)
        self.policy_error_output = self.DeclareStateOutputPort("policy_error", self.error_index)
        self.condition_output = self.DeclareStateOutputPort("policy_condition", self.condition_index)
        for b, blk in enumerate(plan.blocks):
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                blk.time_step, blk.start_time, lambda context, state, b=b: self.DoCalcDecision(context, state, b))
        self.DeclareInitializationPublishEvent(lambda context: plan.check_start("PlannedPolicyController", context.get_time()))

    def DoCalcDecision(self, context: Context, state: State, block: int) -> EventStatus:
        """At the first step of each period of ``block``: advance ``r``, read the condition, decide."""
        p = self.plan.period_starting(context.get_time(), block)
        if p is None:
            return EventStatus.DidNothing()
        r = np.array(context.get_discrete_state(self.reference_index).get_value())
        if p > 0:
            last = self.plan.orbit(p - 1)
            r = r + np.asarray(last.velocity, dtype=float) * last.period
        discrete = state.get_mutable_discrete_state
        discrete(self.reference_index).SetFromVector(r)
        X = np.array(self.state_input.Eval(context), dtype=float)
        c = np.array(self.condition_input.Eval(context), dtype=float)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"PlannedPolicyController: the condition {c.tolist()} at t = {context.get_time():.6g} s "
                             "is not finite")
        discrete(self.condition_index).SetFromVector(c)
        if not np.all(np.isfinite(X)):  # diverged: NaN propagates
            discrete(self.slopes_index).SetFromVector(np.full(N_SLOPES, np.nan))
            return EventStatus.Succeeded()
        orbit = self.plan.orbit(p)
        X[0:3] -= r
        e = normalised_error(X, orbit.X0, orbit.scales)
        raw = np.asarray(self.policy(np.concatenate([e, c])[None]), dtype=float).reshape(1, N_SLOPES)
        if not np.all(np.isfinite(raw)):
            raise ValueError(f"PlannedPolicyController: policy {policy_name(self.policy)} returned non-finite slopes "
                             f"in period {p}")
        u = postprocess_slopes(raw, bound=slope_bound(orbit.frequency) if self.clip_slopes else None,
                               zero_sum_projection=self.zero_sum_projection, clip=self.clip_slopes)[0]
        discrete(self.error_index).SetFromVector(e)
        discrete(self.slopes_index).SetFromVector(u)
        return EventStatus.Succeeded()
