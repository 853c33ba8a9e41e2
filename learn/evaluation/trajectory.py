"""One closed-loop run recorded at every integration step (the hover-control figure), through the
same core period as the evaluator (:func:`fwuav_drake.closed_loop_period.advance_period`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from fwuav_drake.closed_loop_period import OK, advance_period
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.slope_policies import policy_state
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.tracking import tracking_error, weighted_error_norm

from .closed_loop import ClosedLoopConfig, plant_model
from .control import N_CHANNELS, N_SLOPES

__all__ = ["ClosedLoopTrajectory", "simulate_closed_loop"]


@dataclass(frozen=True, eq=False)
class ClosedLoopTrajectory:
    """A closed-loop run recorded at every integration step.

    Attributes:
        t: times [s] (N,).
        X: states (N,18).
        delta: wing deviations [rad] at the sample times (N,6) (channel order of ``DEVIATION_CHANNELS``).
        slopes: applied slopes per period [rad/s] (P,60).
        tracking_error: the 12-dim error against the orbit sampled at the same phase (N,12)
            [m, rad, m/s, rad/s].
        period_errors: ``||X(kT) - X_d||_W`` (P+1,).
    """

    t: np.ndarray
    X: np.ndarray
    delta: np.ndarray
    slopes: np.ndarray
    tracking_error: np.ndarray
    period_errors: np.ndarray


def simulate_closed_loop(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    X0: np.ndarray,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    model: FlappingWingModel | None = None,
    disturbance: Disturbance | None = None,
    rng: np.random.Generator | None = None,
) -> ClosedLoopTrajectory:
    """One closed-loop run from ``X0`` (18,), recorded at every step, with the same loop as
    :func:`evaluate_batch` (stops early if the run diverges). ``model`` is the plant before
    ``disturbance`` (default ``orbit.model()``); the policy and the orbit stay nominal."""
    model = plant_model(orbit, model, disturbance)
    X = np.asarray(X0, dtype=float).reshape(1, 18)
    K = config.steps_per_period
    Xd, pv = np.asarray(orbit.X0), np.asarray(orbit.scales)
    run_seed = None
    if config.noise is not None:
        if rng is None:
            raise ValueError("measurement noise needs rng (a numpy Generator)")
        run_seed = int(rng.integers(0, 2**63 - 1))
    settings = config.controller_settings(orbit)
    ts, Xs, Ds, S, E = [0.0], [X[0]], [np.zeros(N_CHANNELS)], [], [float(weighted_error_norm(X[0], Xd, pv))]
    delta = np.zeros((1, N_CHANNELS))
    spec = policy_state(policy)
    z_state = None if spec is None else spec.initial(1)
    with np.errstate(all="ignore"):
        for k in range(config.periods):
            out = advance_period(model, X, delta, period_index=k, settings=settings, orbit=orbit,
                                 policy=policy, noise_seeds=None if run_seed is None else [run_seed], record_every=1,
                                 state=z_state)
            if not out.integrated[0]:
                break
            traj = out.trajectory
            ts.extend(traj.t[1:])
            Xs.extend(traj.X[0, 1:])
            Ds.extend(list(out.step_deviations[1:, 0]) + [out.deviation[0]])
            S.append(out.applied_slopes[0])
            X, delta = out.X, out.deviation
            z_state = None if spec is None else out.state
            E.append(float(weighted_error_norm(X[0], orbit.desired_state((k + 1) * orbit.period), pv)))  # NaN once diverged
            if out.status[0] != OK:
                break
    Xs = np.asarray(Xs)
    steps = np.arange(len(Xs))  # the orbit at the same step (phase) and translation
    return ClosedLoopTrajectory(
        t=np.asarray(ts), X=Xs, delta=np.asarray(Ds), slopes=np.asarray(S).reshape(-1, N_SLOPES),
        tracking_error=tracking_error(Xs, orbit.desired_state(steps * (orbit.period / K), steps_per_period=K)), period_errors=np.asarray(E),
    )  # fmt: skip
