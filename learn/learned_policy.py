"""A learned policy: the trained network plus what it belongs to (orbit, variant, scales).

:class:`LearnedPolicy` is the callable the Drake ``PeriodicPolicyController`` and the batched evaluators
take (``fwuav_drake.slope_policies``): normalised errors ``(B,12)`` -> raw slopes ``(B,60)`` [rad/s],
NumPy in and out. A policy with a ``controller_state`` (the core's hook for a stateful policy,
``fwuav_drake.slope_policies.policy_state``; a kind registered in :mod:`learn.checkpoint_kinds`)
takes ``[e, z]`` ``(B,12+n)``; the closed loops carry its state ``z``. The controller applies the zero-sum projection and clipping of
``decisions.md``; :meth:`LearnedPolicy.applied_slopes` does the same for code that integrates directly.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fwuav_drake.slope_policies import policy_state, postprocess_slopes
from fwuav_drake.tracking import normalised_error

from .checkpoint_kinds import state_kind_of
from .ensemble_net import EnsembleNet
from .network import CascadeForwardNet
from .trainers import DEFAULT_THREADS, torch_threads

__all__ = ["LearnedPolicy"]


class LearnedPolicy:
    """A trained cascade network with its metadata.

    Args:
        network: the trained, configured network (it is put in eval mode and not copied), or an
            :class:`~learn.ensemble_net.EnsembleNet` of several (the policy is then their mean).
        scales: perturbation scales ``PV`` (12,) [m, rad, m/s, rad/s] of the training data.
        variant: model variant of the expert data.
        orbit: orbit fingerprint (``HoverOrbit.fingerprint()``) of the expert data, or None.
        algorithm: ``"bc"``, ``"dagger"``, ``"dart"``, ``"coil"`` (or any label).
        hyperparameters: JSON-ready settings of the algorithm and trainer.
        dataset_fingerprint: SHA-256 of the final training set.
        history: JSON-ready training history.
        controller_state: the state ``z`` (``n`` entries) of a stateful policy, an instance of a
            kind registered in :mod:`learn.checkpoint_kinds` (the network then has ``12 + n``
            inputs ``[e, z]``), or None (the paper's state feedback).
    """

    wants_state = False
    #: Entries of a flight condition after the errors (0: none; :class:`learn.conditioned_policy.ConditionedPolicy`).
    condition_size = 0

    def __init__(self, network: CascadeForwardNet, *, scales: np.ndarray | None, variant: str | None,
                 orbit: dict[str, Any] | None = None, algorithm: str = "bc",
                 hyperparameters: dict[str, Any] | None = None, dataset_fingerprint: str | None = None,
                 history: dict[str, Any] | None = None, controller_state: Any = None) -> None:
        if not isinstance(network, (CascadeForwardNet, EnsembleNet)):
            raise TypeError(f"network must be a CascadeForwardNet or an EnsembleNet, got {type(network).__name__}")
        if isinstance(network, EnsembleNet) and controller_state is not None:
            raise ValueError("an ensemble policy takes the 12 errors only (no controller state)")
        if not bool(network.configured):
            raise ValueError("the network's scalings are not configured")
        if controller_state is not None:
            state_kind_of(controller_state)  # a kind a checkpoint can say, so a saved policy loads
        self._controller_state = controller_state
        policy_state(self)  # the core's checks of the hook
        self.n_inputs = 12 + self.condition_size + (0 if controller_state is None else int(controller_state.size))
        if network.architecture.n_inputs != self.n_inputs:
            raise ValueError(f"the network has {network.architecture.n_inputs} inputs, the policy needs {self.n_inputs} "
                             f"({'12 errors' if controller_state is None else f'12 errors + {controller_state.size} state entries'}"
                             f"{f' + {self.condition_size} condition entries' if self.condition_size else ''})")
        self.network = network.eval()
        self.scales = None if scales is None else np.array(scales, dtype=float)
        if self.scales is not None and (self.scales.shape != (12,) or np.any(self.scales <= 0)):
            raise ValueError(f"scales must be 12 positive numbers, got {scales!r}")
        self.variant = variant
        self.orbit = orbit
        self.algorithm = algorithm
        self.hyperparameters = dict(hyperparameters or {})
        self.dataset_fingerprint = dataset_fingerprint
        self.history = history

    @property
    def controller_state(self) -> Any:
        """The core's hook for a stateful policy (:func:`fwuav_drake.slope_policies.policy_state`):
        the state ``z`` of the policy's kind, or None for state feedback."""
        return self._controller_state

    @property
    def ensemble_members(self) -> int:
        """How many networks the policy averages (1: a single network, the paper's)."""
        return self.network.n_members if isinstance(self.network, EnsembleNet) else 1

    @property
    def name(self) -> str:
        members = self.ensemble_members
        return f"{self.algorithm}-H{self.network.hidden}" + (f"x{members}" if members > 1 else "")

    def __repr__(self) -> str:
        members = "" if self.ensemble_members == 1 else f", ensemble_members={self.ensemble_members}"
        return f"LearnedPolicy(algorithm={self.algorithm!r}, hidden={self.network.hidden}{members}, variant={self.variant!r})"

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        """Raw slopes (B,60) [rad/s] for normalised errors (B,12) (``tracking_error / PV``), or
        ``[e, z]`` (B,12+n) for a policy with a controller state."""
        e = np.asarray(errors, dtype=float)
        single = e.ndim == 1
        e = np.atleast_2d(e)
        if e.shape[-1] != self.n_inputs:
            what = "normalised errors with 12 entries" if self.controller_state is None else \
                f"[normalised errors, controller state] with {self.n_inputs} entries"
            raise ValueError(f"policy input must be {what}, got shape {np.shape(errors)}")
        if not np.all(np.isfinite(e)):
            raise ValueError("policy input contains non-finite errors")
        with torch.no_grad(), torch_threads(DEFAULT_THREADS):
            y = self.network(torch.from_numpy(np.array(e, dtype=np.float64))).numpy()
        return y[0] if single else y

    def from_tracking_error(self, errors: np.ndarray) -> np.ndarray:
        """Raw slopes for physical 12-dim errors [m, rad, m/s, rad/s] (divided by ``PV`` here)."""
        self._state_feedback_only("from_tracking_error")
        if self.scales is None:
            raise ValueError("this policy has no perturbation scales; pass normalised errors")
        return self(np.asarray(errors, dtype=float) / self.scales)

    def from_states(self, X: np.ndarray, X_d: np.ndarray) -> np.ndarray:
        """Raw slopes for states (B,18) against the desired state ``X_d`` (18,)."""
        self._state_feedback_only("from_states")
        if self.scales is None:
            raise ValueError("this policy has no perturbation scales")
        return self(normalised_error(X, X_d, self.scales))

    def applied_slopes(self, errors: np.ndarray, *, bound: float | None, zero_sum_projection: bool = True,
                       clip: bool = True) -> np.ndarray:
        """The slopes actually applied: raw output, then the zero-sum projection and clipping."""
        return postprocess_slopes(self(errors), bound=bound, zero_sum_projection=zero_sum_projection, clip=clip)

    def _state_feedback_only(self, what: str) -> None:
        if self.controller_state is not None:
            raise ValueError(f"{what} needs the controller state too for this policy: call it on [e, z]")

    def f0_norm(self) -> float:
        """``||f(0; theta)||_2`` [rad/s], the raw output at zero error (and zero controller state)."""
        return float(np.linalg.norm(self(np.zeros((1, self.n_inputs)))))

    def as_controller(self, orbit: Any, **controller_options: Any) -> Any:
        """This policy in a Drake ``PeriodicPolicyController`` for ``orbit`` (options: ``steps_per_period``,
        ``zero_sum_projection``, ``clip_slopes``, ``noise``, ...). Refuses an orbit of another variant."""
        from fwuav_drake.systems import PeriodicPolicyController

        if self.variant is not None and orbit.variant != self.variant:
            raise ValueError(f"this policy was trained for the {self.variant!r} variant, the orbit is {orbit.variant!r}")
        return PeriodicPolicyController.from_orbit(orbit, policy=self, **controller_options)

    def metadata(self) -> dict[str, Any]:
        """JSON-ready description (what ``fwuav policy info`` prints)."""
        from fwuav_drake import __version__

        return {
            "algorithm": self.algorithm,
            "architecture": self.network.architecture.to_dict(),
            "n_parameters": self.network.n_parameters,
            **({} if self.ensemble_members == 1 else {"ensemble_members": self.ensemble_members}),
            "variant": self.variant,
            "orbit": self.orbit,
            "scales": None if self.scales is None else self.scales.tolist(),
            **({} if self.controller_state is None else
               {self.controller_state.record_key: self.controller_state.to_dict()}),
            "hyperparameters": self.hyperparameters,
            "dataset_fingerprint": self.dataset_fingerprint,
            "f0_norm": self.f0_norm(),
            "package_version": __version__,
        }

