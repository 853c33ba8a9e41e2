"""A learned policy that knows its flight condition, and the same policy bound to one orbit.

:class:`ConditionedPolicy` is a :class:`~learn.learned_policy.LearnedPolicy` whose network takes 18
inputs: the 12 normalised errors to the scheduled orbit and the flight condition ``[v, w_hat]`` [m/s]
(:mod:`learn.flight_condition`: commanded inertial velocity and steady-wind estimate, turned into the
heading frame inside the policy). Called on ``[e, v, w_hat]`` (B, 18) it returns raw slopes (B, 60).
Its checkpoint is of kind ``"conditioned"`` and records its :class:`~learn.flight_condition.FlightEnvelope`
instead of an orbit fingerprint; it declares which orbits it flies (``orbit_refusal``, the core's
generic belongs-check :func:`fwuav_drake.systems.controller.check_policy_belongs`).

Two ways to fly it:

* numpy (the Monte Carlo evaluator, ``advance_period``): ``policy.bound(orbit=orbit, wind_estimate=None)``
  (or ``learn.checkpoints.load_policy(path, orbit=orbit)``, which binds) is a
  :class:`BoundConditionedPolicy`, an ordinary 12-input slope policy whose condition is the orbit's
  velocity and the estimate (default: the wind the orbit is scheduled on); it records the bound
  orbit's fingerprint, so it flies that orbit and no other.
* Drake: :meth:`ConditionedPolicy.as_controller` is a
  :class:`fwuav_drake.systems.conditioned_controller.ConditionedPolicyController` with an input port
  ``condition`` (6) read once per period.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .flight_condition import CONDITION_SIZE, FlightEnvelope, condition_features, condition_of_orbit
from .learned_policy import LearnedPolicy

__all__ = ["ConditionedPolicy", "BoundConditionedPolicy"]


class ConditionedPolicy(LearnedPolicy):
    """A trained network of ``12 + 6`` inputs (errors, flight condition) with the envelope it was
    trained on.

    Args:
        network: the configured :class:`~learn.network.CascadeForwardNet` (18 inputs, heading-frame
            features of :func:`learn.flight_condition.condition_features`).
        envelope: the flight envelope of its training conditions (its variant is the policy's).
        algorithm, hyperparameters, dataset_fingerprint, history: as for :class:`LearnedPolicy`.
    """

    condition_size = CONDITION_SIZE

    def __init__(self, network: Any, *, envelope: FlightEnvelope, algorithm: str = "bc",
                 hyperparameters: dict[str, Any] | None = None, dataset_fingerprint: str | None = None,
                 history: dict[str, Any] | None = None) -> None:
        from .network import CascadeForwardNet

        if not isinstance(envelope, FlightEnvelope):
            raise TypeError(f"envelope must be a FlightEnvelope, got {type(envelope).__name__}")
        if not isinstance(network, CascadeForwardNet):
            raise TypeError(f"a conditioned policy flies one CascadeForwardNet, got {type(network).__name__}")
        self.envelope = envelope
        super().__init__(network, scales=None, variant=envelope.variant, orbit=None, algorithm=algorithm,
                         hyperparameters=hyperparameters, dataset_fingerprint=dataset_fingerprint, history=history)

    @property
    def name(self) -> str:
        return f"{self.algorithm}-H{self.network.hidden}-conditioned"

    def __repr__(self) -> str:
        return (f"ConditionedPolicy(algorithm={self.algorithm!r}, hidden={self.network.hidden}, "
                f"envelope={self.envelope.to_dict()!r})")

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        """Raw slopes (B, 60) [rad/s] for ``[e, v, w_hat]`` (B, 18): normalised errors to the scheduled
        orbit, commanded velocity and wind estimate [m/s], inertial."""
        x = np.asarray(inputs, dtype=float)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.shape[-1] != self.n_inputs or x.ndim != 2:
            raise ValueError(f"a conditioned policy's input is [normalised errors (12), velocity (3), wind estimate (3)] "
                             f"with {self.n_inputs} entries, got shape {np.shape(inputs)} (bind it to an orbit with "
                             "policy.bound(orbit=...) to fly it on the 12 errors)")
        if not np.all(np.isfinite(x)):
            raise ValueError("policy input contains non-finite errors or condition")
        y = super().__call__(condition_features(x[:, :12], x[:, 12:]))
        return y[0] if single else y

    def orbit_refusal(self, orbit: Any) -> str | None:
        """Why this policy does not fly ``orbit`` (one clause), or None when the orbit is inside its
        envelope: the hook of the core's belongs-check."""
        return self.envelope.refusal(orbit)

    def bound(self, *, orbit: Any, wind_estimate: Any = None) -> "BoundConditionedPolicy":
        """This policy on ``orbit`` with the condition ``[orbit.velocity, wind_estimate]`` (the estimate
        [m/s] defaults to the orbit's own wind): an ordinary 12-input slope policy. ``ValueError``
        (one line) for an orbit or estimate outside the envelope."""
        return BoundConditionedPolicy(self, orbit=orbit, wind_estimate=wind_estimate)

    def from_tracking_error(self, errors: np.ndarray) -> np.ndarray:
        raise ValueError("a conditioned policy needs its condition: bind it to an orbit (policy.bound(orbit=...))")

    from_states = from_tracking_error

    def as_controller(self, orbit: Any, **controller_options: Any) -> Any:
        """This policy in a Drake :class:`~fwuav_drake.systems.conditioned_controller.ConditionedPolicyController`
        tracking ``orbit`` (inside the envelope), with the input port ``condition`` [v, w_hat] (6) [m/s]."""
        from fwuav_drake.systems.conditioned_controller import ConditionedPolicyController

        return ConditionedPolicyController.from_orbit(orbit, policy=self, **controller_options)

    def metadata(self) -> dict[str, Any]:
        return {**super().metadata(), "kind": "conditioned", "envelope": self.envelope.to_dict()}


class BoundConditionedPolicy:
    """A :class:`ConditionedPolicy` with its condition fixed to one orbit's: normalised errors (B, 12)
    -> raw slopes (B, 60) [rad/s], an ordinary slope policy (``fwuav_drake.slope_policies``).

    Attributes:
        policy: the conditioned policy. condition: ``[v, w_hat]`` (6,) [m/s]. orbit: the bound orbit's
        fingerprint (what the core's belongs-check compares). variant, scales: the orbit's.
    """

    wants_state = False
    controller_state = None
    n_inputs = 12

    def __init__(self, policy: ConditionedPolicy, *, orbit: Any, wind_estimate: Any = None) -> None:
        if not isinstance(policy, ConditionedPolicy):
            raise TypeError(f"only a ConditionedPolicy is bound to an orbit, got {type(policy).__name__}")
        why = policy.envelope.refusal(orbit, wind_estimate)
        if why is not None:
            raise ValueError(f"policy {policy.name} does not fly this orbit: {why}")
        c = condition_of_orbit(orbit, wind_estimate)
        c.setflags(write=False)
        self.policy, self.condition = policy, c
        self.variant, self.algorithm = policy.variant, policy.algorithm
        self.orbit = orbit.fingerprint()
        self.scales = np.array(orbit.scales, dtype=float)

    @property
    def name(self) -> str:
        v, w = (np.round(self.condition[i:i + 3], 4).tolist() for i in (0, 3))
        return f"{self.policy.name}(v={v},w={w})"

    def __repr__(self) -> str:
        return f"BoundConditionedPolicy({self.policy!r}, condition={self.condition.tolist()})"

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        e = np.asarray(errors, dtype=float)
        single = e.ndim == 1
        e = np.atleast_2d(e)
        if e.ndim != 2 or e.shape[1] != 12:
            raise ValueError(f"a bound conditioned policy takes normalised errors (B, 12), got shape {np.shape(errors)}")
        y = self.policy(np.concatenate([e, np.broadcast_to(self.condition, (e.shape[0], CONDITION_SIZE))], 1))
        return y[0] if single else y

    def f0_norm(self) -> float:
        """``||f(0, c)||_2`` [rad/s], the raw output at zero error in the bound condition."""
        return float(np.linalg.norm(self(np.zeros((1, 12)))))
