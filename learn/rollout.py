"""Batched closed-loop roll-outs for DAgger and DART, and the expert interface.

A roll-out advances ``B`` runs one flapping period at a time through the core's one closed-loop
period (:func:`fwuav_drake.closed_loop_period.advance_period`): at each period start ``t = p T`` the
controller sees the states, returns 60 slopes per run, those are post-processed
(``fwuav_drake.slope_policies.postprocess_slopes``: per-channel zero-sum projection and clipping to
``0.5 f``, ``decisions.md``) and integrated over the period, the wing deviation carried across
periods by the core. A run that diverges (NaN) is frozen and reported; it never raises mid-batch.

Experts. Anything callable works (see :func:`query_expert`): it is given the measured states
(B,18) if it has ``wants_state = True`` (the MPC expert), else the normalised errors (B,12), and
returns the slopes (B,60) [rad/s]; rows that are not finite count as rejected solves. An object
with a ``label(states)`` method returning ``(slopes, accepted)`` or an object with ``.slopes`` and
``.accepted`` is used through that method instead.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.slope_policies import policy_state
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import slope_bound
from fwuav_drake.tracking import normalised_error, perturb_states, sample_unit_blocks

__all__ = ["query_expert", "initial_states", "RolloutResult", "rollout"]


def query_expert(expert: Any, states: np.ndarray, errors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ask ``expert`` for labels of ``states`` (B,18) with normalised errors ``errors`` (B,12).

    Returns ``(slopes (B,60), accepted (B,) bool)``; rejected rows may hold anything."""
    B = states.shape[0]
    if B == 0:
        return np.zeros((0, 60)), np.zeros(0, bool)
    if hasattr(expert, "label"):
        out = expert.label(states)
    elif callable(expert):
        out = expert(states if getattr(expert, "wants_state", False) else errors)
    else:
        raise TypeError(f"the expert must be callable or have a label() method, got {type(expert).__name__}")
    accepted = None
    if isinstance(out, tuple) and len(out) == 2:
        out, accepted = out
    elif hasattr(out, "slopes"):
        accepted = getattr(out, "accepted", None)
        out = out.slopes
    slopes = np.asarray(out, dtype=float)
    if slopes.shape != (B, 60):
        raise ValueError(f"the expert returned slopes of shape {slopes.shape}, expected ({B}, 60)")
    ok = np.all(np.isfinite(slopes), axis=1)
    if accepted is not None:
        acc = np.asarray(accepted, dtype=bool).reshape(-1)
        if acc.shape != (B,):
            raise ValueError(f"the expert returned {acc.shape[0]} acceptance flags for {B} states")
        ok &= acc
    return np.where(ok[:, None], slopes, 0.0), ok


def initial_states(orbit: HoverOrbit, rng: np.random.Generator | np.random.RandomState, *, n_directions: int,
                   scales: tuple[float, ...]) -> np.ndarray:
    """The reference's roll-out initial states: ``n_directions`` radial-uniform directions
    (``sample_unit_blocks``) times each scale, times ``PV``, applied to ``X0``; (n_dir * n_scales, 18),
    scale-major (all directions at scale 1 first)."""
    u = sample_unit_blocks(rng, n_directions)
    dX = np.concatenate([s * u * orbit.scales for s in scales])
    return perturb_states(orbit.X0, dX)


@dataclass(frozen=True)
class RolloutResult:
    """Closed-loop roll-outs.

    Attributes:
        states: (B, P+1, 18) states at the period starts (NaN after a divergence).
        errors: (B, P+1, 12) normalised errors at the period starts.
        applied: (B, P, 60) slopes applied [rad/s]. decided: (B, P, 60) the controller's output.
        alive: (B, P+1) bool, finite state at that period start.
        wall_simulation_s, wall_controller_s: wall times [s].
        controller_states: (B, P+1, n) a stateful policy's controller state ``z_p`` at each period
            start (the one it decided with; at ``P`` the update with the last error), n = 0 without one.
    """

    states: np.ndarray
    errors: np.ndarray
    applied: np.ndarray
    decided: np.ndarray
    alive: np.ndarray
    wall_simulation_s: float
    wall_controller_s: float
    controller_states: np.ndarray


def rollout(*, model, orbit: HoverOrbit, controller: Callable[[np.ndarray, np.ndarray, int], np.ndarray] | None = None,
            policy: Any = None, X0: np.ndarray, periods: int, steps_per_period: int | None = None,
            zero_sum_projection: bool = True, clip: bool = True, bound: float | None = None) -> RolloutResult:
    """Run ``controller(states (b,18), errors (b,12), period) -> slopes (b,60)``, or a slope
    ``policy`` through the core's period (a policy with a controller state carries its ``z`` per
    run), in closed loop for ``periods`` periods from ``X0`` (B,18), batched over the runs still
    alive; ``model`` is the plant."""
    if (controller is None) == (policy is None):
        raise ValueError("give exactly one of controller and policy")
    spec = None if policy is None else policy_state(policy)
    K = steps_per_period or orbit.steps_per_period
    b = slope_bound(model.frequency) if bound is None else float(bound)
    settings = PeriodSettings(steps_per_period=K, zero_sum_projection=zero_sum_projection, clip=clip, slope_bound=b)
    X = np.array(X0, dtype=float).reshape(-1, 18)
    B = X.shape[0]
    states = np.full((B, periods + 1, 18), np.nan)
    errors = np.full((B, periods + 1, 12), np.nan)
    applied = np.zeros((B, periods, 60))
    decided = np.zeros((B, periods, 60))
    alive = np.zeros((B, periods + 1), bool)
    delta = np.zeros((B, 6))
    n_z = 0 if spec is None else spec.size
    z_record = np.full((B, periods + 1, n_z), np.nan)
    z = np.zeros((B, n_z))
    t_sim = t_ctl = 0.0
    for p in range(periods + 1):
        ok = np.all(np.isfinite(X), axis=1)
        alive[:, p] = ok
        states[ok, p] = X[ok]
        if np.any(ok):
            errors[ok, p] = normalised_error(X[ok], orbit.desired_state(p * orbit.period), orbit.scales)
        # a run whose error is not finite is frozen
        ok &= np.all(np.isfinite(errors[:, p]), axis=1)
        alive[:, p] = ok
        if spec is not None and p == periods and np.any(ok):  # the z the policy would see there
            z_record[ok, p] = spec.update(z[ok], errors[ok, p])
        if p == periods or not np.any(ok):
            break
        tic = time.perf_counter()
        if policy is not None:  # the policy's decision is inside the core's period (timed as simulation)
            out = advance_period(model, X[ok], delta[ok], period_index=p, settings=settings, orbit=orbit,
                                 policy=policy, state=None if spec is None else z[ok])
            if not np.all(out.integrated):
                raise ValueError(f"the policy returned non-finite slopes in period {p}")
            z_record[ok, p] = z[ok] = out.state
        else:
            raw = np.asarray(controller(X[ok], errors[ok, p], p), dtype=float)
            t_ctl += time.perf_counter() - tic
            if raw.shape != (int(ok.sum()), 60):
                raise ValueError(f"controller returned shape {raw.shape}, expected ({int(ok.sum())}, 60)")
            if not np.all(np.isfinite(raw)):
                raise ValueError(f"the controller returned non-finite slopes in period {p}")
            tic = time.perf_counter()
            out = advance_period(model, X[ok], delta[ok], period_index=p, settings=settings, orbit=orbit,
                                 slopes=raw)  # fmt: skip
        t_sim += time.perf_counter() - tic
        decided[ok, p] = out.raw_slopes
        applied[ok, p] = out.applied_slopes
        Xn = np.full_like(X, np.nan)
        Xn[ok] = out.X
        delta[ok] = out.deviation
        X = Xn
    return RolloutResult(states=states, errors=errors, applied=applied, decided=decided, alive=alive,
                         wall_simulation_s=t_sim, wall_controller_s=t_ctl, controller_states=z_record)
