"""``ConditionedPolicyController``: the periodic policy controller of a policy that also takes a
condition vector (a flight condition: commanded velocity, wind estimate), read from an input port.

The core knows only the hook: a policy with an integer attribute ``condition_size`` (``n_c > 0``) is
called on ``[e, c]`` (B, 12 + n_c), ``e`` the normalised errors the
:class:`~fwuav_drake.systems.controller.PeriodicPolicyController` computes and ``c`` the value of the
input port ``condition`` at the period start. Everything else (measurement, noise, reference state,
post-processing, ports and timing) is the periodic controller's own: this class only feeds ``c`` to
the policy once per period, at the same event as the decision, and keeps it as discrete state
(output port ``policy_condition``: the condition the decision saw). Whatever produces ``c`` (a
constant source, an estimator with its own discrete state) is a system of its own, wired to the port.
Float only (no scalar conversion: such policies are networks called on values).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from pydrake.systems.framework import Context, EventStatus, State

from ..slope_policies import policy_name
from .controller import PeriodicPolicyController
from .schedule import step_index, time_value

__all__ = ["ConditionedPolicyController", "condition_size"]


def condition_size(policy: Any) -> int:
    """The ``condition_size`` a policy declares (0 without one); ``TypeError`` for a value that is not
    a non-negative integer, or for a conditioned policy that also wants the state or carries a
    controller state (not supported together)."""
    n = getattr(policy, "condition_size", 0)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise TypeError(f"policy {policy_name(policy)}: condition_size must be a non-negative integer, got {n!r}")
    if n and (getattr(policy, "wants_state", False) or getattr(policy, "controller_state", None) is not None):
        raise TypeError(f"policy {policy_name(policy)} takes a condition: it cannot also want the state or carry a "
                        "controller state")
    return int(n)


class _ConditionFeed:
    """The 12-input policy the periodic controller calls: the conditioned policy on ``[e, c]`` with
    the condition ``c`` of the current period (set by the controller before each decision)."""

    wants_state = False

    def __init__(self, policy: Any, size: int) -> None:
        self.policy, self.size = policy, size
        self.name = policy_name(policy)
        self.condition: np.ndarray | None = None

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        if self.condition is None:
            raise ValueError("the condition port has not been read (a decision outside the controller's event)")
        e = np.atleast_2d(np.asarray(errors, dtype=float))
        return self.policy(np.concatenate([e, np.broadcast_to(self.condition, (e.shape[0], self.size))], 1))


class ConditionedPolicyController(PeriodicPolicyController):
    """A :class:`~fwuav_drake.systems.controller.PeriodicPolicyController` whose policy takes a
    condition (see the module docstring).

    Args:
        policy: a callable on ``[e, c]`` (B, 12 + n_c) -> slopes (B, 60) [rad/s] with ``condition_size = n_c``.
        **options: the periodic controller's (``reference_state``/orbit, ``scales``, ``period``, noise, ...).

    Ports: those of the periodic controller, plus input ``condition`` (n_c) and output
    ``policy_condition`` (n_c, from discrete state). Construct with :meth:`from_orbit` to have the
    policy checked against the orbit (:func:`~fwuav_drake.systems.controller.check_policy_belongs`:
    variant, and the orbits the policy declares it flies).
    """

    def __init__(self, *, policy: Any, **options: Any) -> None:
        n = condition_size(policy)
        if n == 0:
            raise TypeError(f"policy {policy_name(policy)} declares no condition_size: use PeriodicPolicyController")
        self._feed = _ConditionFeed(policy, n)
        super().__init__(policy=self._feed, **options)
        self.conditioned_policy = policy
        self.condition_input = self.DeclareVectorInputPort("condition", n)
        self.condition_index = self.DeclareDiscreteState(n)
        self.condition_output = self.DeclareStateOutputPort("policy_condition", self.condition_index)

    def DoCalcPolicyDecision(self, context: Context, state: State) -> EventStatus:
        """At the first step of each period: read the condition, keep it, then decide as the periodic
        controller does."""
        if step_index(time_value(context), self.time_step) % self.steps_per_period:
            return EventStatus.DidNothing()
        c = np.array(self.condition_input.Eval(context), dtype=float)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"ConditionedPolicyController: the condition {c.tolist()} at t = {context.get_time():.6g} s "
                             "is not finite")
        self._feed.condition = c
        state.get_mutable_discrete_state(self.condition_index).SetFromVector(c)
        return super().DoCalcPolicyDecision(context, state)
