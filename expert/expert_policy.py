"""The MPC expert as a policy: period-start states (or normalised errors) -> 60 slopes.

It follows the policy convention of :mod:`fwuav_drake.slope_policies`: ``wants_state = True``, so the
Drake ``PeriodicPolicyController`` and the evaluators pass measured 18-vector states (B,18) at the
period start. Normalised 12-dim errors (B,12) are accepted too; they are turned into the state at
phase 0 they describe (``x = x_d + PV e_x``, ``R = R_d exp(hat(phi))`` with
``sin|phi| phi/|phi| = PV e_R``, ``xdot = xdot_d + PV e_v``, ``Omega = PV e_W + R^T R_d Omega_d``).

Labels of a batch are solved in parallel through any ``concurrent.futures`` executor (a process
pool, or a Dask ``Client.get_executor()``); each state's retries are seeded from
``(seed, index)`` so a batch gives the same labels in any executor and any order.
"""
from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np

from fwuav_drake.disturbances import Disturbance
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.so3 import expm_so3
from fwuav_drake.state import pack_state, unpack_state, validate_state

from .mpc import MPCConfig, MPCSolution, cached_problem

__all__ = ["ExpertPolicy", "ExpertLabels", "states_from_errors", "solve_label"]


def states_from_errors(errors: np.ndarray, orbit: HoverOrbit) -> np.ndarray:
    """Phase-0 states (B,18) whose normalised 12-dim error against ``orbit.X0`` is ``errors`` (B,12)."""
    e = np.atleast_2d(np.asarray(errors, dtype=float))
    if e.shape[-1] != 12 or e.ndim != 2:
        raise ValueError(f"normalised errors must have shape (B, 12), got {np.shape(errors)}")
    if not np.all(np.isfinite(e)):
        raise ValueError("normalised errors contain non-finite values")
    pv = np.asarray(orbit.scales, float)
    d = unpack_state(orbit.X0[None])
    eR = e[:, 3:6] * pv[3:6]
    s = np.linalg.norm(eR, axis=-1, keepdims=True)
    if np.any(s >= 1.0):
        raise ValueError("attitude error |e_R| >= 1 does not correspond to a rotation within 90 deg")
    k = np.where(s > 1e-12, np.arcsin(np.minimum(s, 1.0)) / np.where(s > 1e-12, s, 1.0), 1.0)
    R = d.R @ expm_so3(k * eR)
    Om_d = (np.swapaxes(R, -1, -2) @ d.R @ d.Omega[..., None])[..., 0]
    return pack_state(d.x + pv[0:3] * e[:, 0:3], R, d.xdot + pv[6:9] * e[:, 6:9], pv[9:12] * e[:, 9:12] + Om_d)


@dataclass(frozen=True, eq=False)
class ExpertLabels:
    """Labels of a batch: ``slopes`` (B,60), ``accepted`` (B,), ``status`` list, ``solve_s`` (B,),
    ``cost`` (B,). A rejected label must not be used for training."""

    slopes: np.ndarray
    accepted: np.ndarray
    status: list[str]
    solve_s: np.ndarray
    cost: np.ndarray


def solve_label(orbit: HoverOrbit, config: dict[str, Any], state: np.ndarray, seed: int,
                index: int, model_disturbance: dict[str, Any] | None = None) -> dict[str, Any]:
    """Solve one MPC problem from ``state`` (picklable worker function); retries seeded by (seed, index).
    ``model_disturbance``: the disturbance the prediction model has (None: the nominal model)."""
    p = cached_problem(orbit, config, model_disturbance)
    sol: MPCSolution = p.solve(state, rng=np.random.default_rng([int(seed), int(index)]), first_period=True)
    return {"slopes": sol.slopes[:60], "accepted": sol.accepted, "status": sol.status, "solve_s": sol.solve_s,
            "cost": sol.cost}


class ExpertPolicy:
    """The MPC expert as a policy callable.

    Args:
        orbit: hover orbit the expert tracks.
        config: MPC settings.
        executor: optional ``concurrent.futures`` executor to label batches in parallel.
        seed: base seed of the retries.
        strict: raise ``RuntimeError`` from :meth:`__call__` when a solve fails every attempt
            (default); with ``strict=False`` the failed label is returned as zeros.
        model_disturbance: a :class:`fwuav_drake.disturbances.Disturbance` the MPC's prediction
            model has (an expert that knows the plant it labels for: the teacher of a policy with
            an error integral); None (default) is the paper's nominal model.

    ``name`` (recorded in a learner's hyperparameters, its checkpoints and progress files) is
    ``"mpc-expert"`` for the paper's objective and names a slope-effort weight when one is set,
    so a learner's records say which objective labelled for it.
    """

    wants_state = True
    name = "mpc-expert"

    def __init__(self, *, orbit: HoverOrbit, config: MPCConfig | None = None, executor: Executor | None = None,
                 seed: int = 0, strict: bool = True, model_disturbance: Any = None) -> None:
        self.orbit = orbit
        self.config = config or MPCConfig()
        if self.config.mode != "full":
            raise ValueError(f"the expert's labels are converged solves: MPC mode {self.config.mode!r} is not allowed "
                             "(the real-time iteration is expert.rti_system.RTIExpertController)")
        self.executor = executor
        self.seed = int(seed)
        self.strict = bool(strict)
        self._config_dict = self.config.to_dict()
        if self.config.slope_effort_weight:
            self.name = f"mpc-expert (slope_effort_weight {self.config.slope_effort_weight:g})"
        self.model_disturbance = None
        if model_disturbance is not None and not isinstance(model_disturbance, Disturbance):
            raise TypeError(f"model_disturbance must be a Disturbance or None, got {type(model_disturbance).__name__}")
        if model_disturbance is not None and not model_disturbance.is_zero:
            self.model_disturbance = model_disturbance.to_dict()
            self.name += f" knowing {model_disturbance.describe()}"
            cached_problem(orbit, self._config_dict, self.model_disturbance)  # a bad model is refused here, once
        self._calls = 0
        #: The :class:`ExpertLabels` of the last ``__call__`` (acceptance flags of every label).
        self.last_labels: ExpertLabels | None = None

    def knowing(self, disturbance: Disturbance) -> "ExpertPolicy":
        """This expert (orbit, settings, executor, seed, strictness) with ``disturbance`` in its
        prediction model: the teacher for states of that disturbed plant."""
        return ExpertPolicy(orbit=self.orbit, config=self.config, executor=self.executor, seed=self.seed,
                            strict=self.strict, model_disturbance=disturbance)

    def label(self, states: np.ndarray, *, seed: int | None = None) -> ExpertLabels:
        """Solve the MPC from each period-start state (B,18) (or normalised errors (B,12))."""
        X = np.atleast_2d(np.asarray(states, dtype=float))
        if X.ndim == 2 and X.shape[1] == 12:
            X = states_from_errors(X, self.orbit)
        X = validate_state(X, name="expert input state")
        seed = self.seed if seed is None else int(seed)
        args = [(self.orbit, self._config_dict, X[i], seed, i, self.model_disturbance) for i in range(len(X))]
        if self.executor is None:
            out = [solve_label(*a) for a in args]
        else:
            futs = [self.executor.submit(solve_label, *a) for a in args]
            out = [f.result() for f in futs]
        return ExpertLabels(slopes=np.array([o["slopes"] for o in out]).reshape(len(X), 60),
                            accepted=np.array([o["accepted"] for o in out], bool),
                            status=[o["status"] for o in out], solve_s=np.array([o["solve_s"] for o in out]),
                            cost=np.array([o["cost"] for o in out]))

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        """Slopes (B,60) [rad/s] for states (B,18) or normalised errors (B,12)."""
        self._calls += 1
        lab = self.label(inputs, seed=self.seed + 100003 * self._calls)
        self.last_labels = lab
        if self.strict and not np.all(lab.accepted):
            bad = int(np.flatnonzero(~lab.accepted)[0])
            raise RuntimeError(f"MPC expert failed every attempt for batch element {bad} ({lab.status[bad]})")
        return np.where(lab.accepted[:, None], lab.slopes, 0.0)
