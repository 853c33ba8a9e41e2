"""One closed-loop flapping period, batched: the one home of the period the evaluator
(``learn.evaluation``), the DAgger/DART roll-outs (``learn.rollout``), the receding-horizon MPC
(``expert.mpc.run_mpc``) and the period-map Jacobians walk. The Drake Diagram
(:mod:`fwuav_drake.systems`) runs the same period the Drake way; ``tests/test_closed_loop_period.py``
pins the two against each other.

:func:`advance_period` takes states ``X`` (B,18) at the period start ``t0 = k T`` and the wing
deviation ``Delta`` (B,6) [rad] carried from the previous period, and for every row:

1. *measures*: ``X_meas = X (+) noise`` with the period's noise of the row's stream
   (:mod:`fwuav_drake.measurement_noise`), or ``X`` without noise;
2. *decides*: the policy's slopes from the normalised error ``e = tracking_error(X_meas, X_d) / PV``
   (from ``X_meas`` itself for a policy with ``wants_state = True``; from ``[e, z]`` for a policy
   with a controller state, which is updated first and carried like ``Delta``,
   :func:`fwuav_drake.slope_policies.policy_state`), or the slopes given;
   a row whose slopes are not finite gets status ``POLICY_NONFINITE`` and is not integrated;
3. *post-processes* them (:func:`fwuav_drake.slope_policies.postprocess_slopes`: zero-sum
   projection and clipping to the bound, each switchable);
4. *integrates* ``K`` fixed steps (:func:`fwuav_drake.integrators.integrate`) with the continuous,
   piecewise-linear deviation that starts from the carried ``Delta``
   (:func:`~fwuav_drake.integrators.deviation_from_slopes`), and returns ``Delta`` at the period end
   for the next period;
5. *detects divergence* (:func:`divergence_status`): a non-finite state or weighted error
   ``||X - X_d||_W`` is ``DIVERGED_NONFINITE``, an error above ``divergence_threshold`` is
   ``DIVERGED_THRESHOLD``.

It never raises mid-batch on a diverging row; a policy returning the wrong shape (a programming
error) raises ``ValueError``. The integration only ever sees the rows it integrates, so a row's
result does not depend on the others.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .integrators import METHODS, Trajectory, deviation_from_slopes, integrate, validate_steps_per_period
from .measurement_noise import MeasurementNoise, measured_states
from .model import FlappingWingModel
from .slope_policies import N_CHANNELS, N_SLOPES, SlopePolicy, policy_name, policy_state, postprocess_slopes, project_zero_sum
from .slope_policies import slope_bound as default_slope_bound
from .tracking import normalised_error, weighted_error_norm

__all__ = [
    "OK",
    "DIVERGED_THRESHOLD",
    "DIVERGED_NONFINITE",
    "POLICY_NONFINITE",
    "STATUS_NAMES",
    "PeriodSettings",
    "PeriodOutcome",
    "advance_period",
    "policy_slopes",
    "divergence_status",
    "state_in_orbit_frame",
]

#: Row status codes after a period.
OK, DIVERGED_THRESHOLD, DIVERGED_NONFINITE, POLICY_NONFINITE = 0, 1, 2, 3
STATUS_NAMES = {OK: "ok", DIVERGED_THRESHOLD: "diverged (error above threshold)",
                DIVERGED_NONFINITE: "diverged (non-finite state)", POLICY_NONFINITE: "policy returned non-finite slopes"}  # fmt: skip


@dataclass(frozen=True)
class PeriodSettings:
    """How a closed-loop period is run.

    Attributes:
        steps_per_period: integration steps per period ``K`` (a positive multiple of 10).
        zero_sum_projection: subtract each channel's mean slope before applying (``decisions.md``).
        clip: clip applied slopes to ``|slope| <= slope_bound``.
        slope_bound: the bound [rad/s]; None means ``0.5 f`` of the model.
        method: ``"cg4"`` (Crouch-Grossman) or ``"rk4"``.
        divergence_threshold: weighted error above which a row is ``DIVERGED_THRESHOLD``; None:
            only non-finite states count as diverged.
        noise: measurement noise on the policy input, or None.
    """

    steps_per_period: int = 100
    zero_sum_projection: bool = True
    clip: bool = True
    slope_bound: float | None = None
    method: str = "cg4"
    divergence_threshold: float | None = None
    noise: MeasurementNoise | None = None

    def __post_init__(self) -> None:
        validate_steps_per_period(self.steps_per_period)
        if self.slope_bound is not None and not (self.slope_bound > 0):
            raise ValueError(f"slope_bound must be positive, got {self.slope_bound}")
        if self.divergence_threshold is not None and not (self.divergence_threshold > 0):
            raise ValueError(f"divergence_threshold must be positive, got {self.divergence_threshold}")
        if self.method not in METHODS:
            raise ValueError(f"unknown integration method {self.method!r}; expected one of {METHODS}")
        if self.noise is not None and not isinstance(self.noise, MeasurementNoise):
            raise TypeError(f"noise must be a MeasurementNoise or None, got {type(self.noise).__name__}")

    def bound_for(self, model: FlappingWingModel) -> float | None:
        """The clipping bound [rad/s] used with ``model`` (None when clipping is off)."""
        if not self.clip:
            return None
        return float(self.slope_bound) if self.slope_bound is not None else default_slope_bound(model.frequency)


@dataclass(frozen=True, eq=False)
class PeriodOutcome:
    """One period of a batch of ``B`` rows.

    Attributes:
        X: states at the period end (B,18); the start state for rows not integrated
            (``POLICY_NONFINITE``), NaN/inf where the integration diverged.
        deviation: ``Delta`` at the period end (B,6) [rad], to carry into the next period (the
            start deviation for rows not integrated).
        raw_slopes: the policy's (or given) slopes (B,60) [rad/s].
        applied_slopes: the post-processed slopes integrated (B,60) [rad/s]; zero where not integrated.
        clipped: the bound was active in this period (B,) bool.
        error: ``||X_end - X_d||_W`` (B,); inf where non-finite or not integrated.
        status: (B,) int8 codes (``STATUS_NAMES``).
        trajectory: the integrated rows' trajectory (:class:`~fwuav_drake.integrators.Trajectory`,
            ``X`` (b, n_rec, 18), recorded every ``record_every`` steps), b = rows integrated.
        step_deviations: ``Delta`` at every step start of the integrated rows (K, b, 6) [rad].
        integrated: which rows were integrated (B,) bool.
        state: the policy's controller state after this period's update (B, n), to carry into
            the next period; (B, 0) for a state-feedback policy or for given slopes.
    """

    X: np.ndarray
    deviation: np.ndarray
    raw_slopes: np.ndarray
    applied_slopes: np.ndarray
    clipped: np.ndarray
    error: np.ndarray
    status: np.ndarray
    trajectory: Trajectory | None
    step_deviations: np.ndarray
    integrated: np.ndarray
    state: np.ndarray


def policy_slopes(policy: SlopePolicy, X_meas: np.ndarray, reference_state: np.ndarray, scales: np.ndarray,
                  period_index: int, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(raw slopes (n,60) [rad/s], controller state (n,m))`` of the policy for measured states
    ``X_meas`` (n,18) at the start of period ``period_index``: it sees the normalised error ``e``
    against ``reference_state`` (18,) with scales ``PV`` (12,), or the states themselves when it
    has ``wants_state = True``, or its ``policy_input(e, z)`` with ``z`` its controller state updated
    from ``state`` (its value before the period, (n,m)) when it has one (m = 0 without one). A torch
    tensor output is converted; a wrong shape raises ``ValueError`` naming the policy and period."""
    n = X_meas.shape[0]
    spec = policy_state(policy)
    if spec is None:
        if state is not None and np.size(state):
            raise ValueError(f"policy {policy_name(policy)!r} has no controller state, but one was given")
        inp = X_meas if getattr(policy, "wants_state", False) else normalised_error(X_meas, reference_state, scales)
        z = np.zeros((n, 0))
    else:
        if state is None:
            raise ValueError(f"policy {policy_name(policy)!r} has a controller state: give it "
                             "(its initial(B) at t = 0)")
        e = normalised_error(X_meas, reference_state, scales)
        z = spec.update(state, e)
        inp = spec.policy_input(e, z)
    out = policy(inp)
    if hasattr(out, "detach"):  # a torch tensor
        out = out.detach().cpu().numpy()
    s = np.asarray(out, dtype=float)
    if s.shape != (n, N_SLOPES):
        raise ValueError(f"policy {policy_name(policy)!r} returned shape {s.shape} at period {period_index}; "
                         f"expected ({n}, {N_SLOPES})")
    return s, z


def state_in_orbit_frame(X: np.ndarray, orbit: Any, t: Any) -> np.ndarray:
    """States ``X`` (..., 18) at time ``t`` [s] (a period start ``k T``) in the frame of ``orbit``'s
    phase-0 state: the position less ``desired_state(t) - X0`` (the translation ``v t``), so that a
    policy fed states (``wants_state = True``) sees a moving orbit as it sees a hover. ``t`` may also
    be an array of period starts (P,), one per entry of the states' second-to-last axis (..., P, 18).
    A hover's states are returned as they are (the same array)."""
    if not orbit.is_moving:
        return X
    out = np.array(X, dtype=float)
    out[..., 0:3] -= orbit.desired_state(t if np.ndim(t) else float(t))[..., 0:3] - orbit.X0[0:3]
    return out


def divergence_status(X: np.ndarray, reference_state: np.ndarray, scales: np.ndarray,
                      threshold: float | None) -> tuple[np.ndarray, np.ndarray]:
    """``(error (B,), status (B,) int8)`` of states ``X`` (B,18): the weighted error
    ``||X - X_d||_W`` (inf where not finite) and ``OK``, ``DIVERGED_NONFINITE`` (a non-finite state
    or error) or ``DIVERGED_THRESHOLD`` (error above ``threshold``; None: no threshold)."""
    thr = np.inf if threshold is None else float(threshold)
    with np.errstate(all="ignore"):
        e = weighted_error_norm(X, reference_state, scales)
        nonfinite = ~(np.all(np.isfinite(X), axis=1) & np.isfinite(e))
        status = np.full(X.shape[0], OK, dtype=np.int8)
        status[~nonfinite & (e > thr)] = DIVERGED_THRESHOLD
    status[nonfinite] = DIVERGED_NONFINITE
    return np.where(nonfinite, np.inf, e), status


def _apply(raw: np.ndarray, settings: PeriodSettings, bound: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(applied slopes, whether the bound was active) for finite raw slopes (n,60)."""
    applied = postprocess_slopes(raw, bound=bound, zero_sum_projection=settings.zero_sum_projection,
                                 clip=bound is not None)  # fmt: skip
    if bound is None:
        return applied, np.zeros(raw.shape[0], bool)
    centred = project_zero_sum(raw) if settings.zero_sum_projection else raw
    return applied, np.any(np.abs(centred) > bound, axis=1)


def advance_period(
    model: FlappingWingModel,
    X: np.ndarray,
    deviation: np.ndarray,
    *,
    period_index: int,
    settings: PeriodSettings,
    reference_state: np.ndarray | None = None,
    scales: np.ndarray | None = None,
    orbit: Any = None,
    slopes: np.ndarray | None = None,
    policy: SlopePolicy | None = None,
    noise_seeds: Sequence[int] | None = None,
    record_every: int | None = None,
    state: np.ndarray | None = None,
) -> PeriodOutcome:
    """Advance the states ``X`` (B,18) by one flapping period (see the module docstring).

    Args:
        model: the plant; the period starts at ``t0 = period_index * model.period``.
        X: finite states at the period start (B,18) (rows that diverged earlier are the caller's to drop).
        deviation: ``Delta`` at the period start (B,6) [rad] (zeros at ``t = 0``).
        period_index: ``k``, the period's index since ``t = 0`` (selects the noise of the period).
        settings: post-processing, integration, divergence and noise settings.
        reference_state: ``X_d`` (18,), a hover orbit's phase-0 state; scales: ``PV`` (12,).
        orbit: instead of ``reference_state`` and ``scales``: the orbit tracked (a
            :class:`~fwuav_drake.orbit.HoverOrbit`); the policy sees the error against its desired
            state at the period start, ``orbit.desired_state(k T)``, and divergence is judged against
            ``orbit.desired_state((k + 1) T)`` (the position advancing at the orbit's velocity); a
            policy with ``wants_state = True`` sees the states in the orbit's phase-0 frame
            (:func:`state_in_orbit_frame`).
        slopes: the raw slopes (B,60) [rad/s]; give exactly one of ``slopes`` and ``policy``.
        policy: a slope policy, called once on the batch of measured inputs.
        noise_seeds: one noise stream seed per row (needed when ``settings.noise`` is set).
        record_every: record the trajectory every this many steps (default: the period end only).
        state: for a policy with a controller state (:func:`~fwuav_drake.slope_policies.policy_state`):
            its value before this period (B, n), its ``initial(B)`` at ``t = 0``; the updated one
            is the outcome's ``state``.
    """
    X = np.asarray(X, dtype=float)
    B = X.shape[0]
    if X.ndim != 2 or X.shape[1] != 18:
        raise ValueError(f"states must have shape (B, 18), got {X.shape}")
    delta = np.asarray(deviation, dtype=float)
    if delta.shape != (B, N_CHANNELS):
        raise ValueError(f"deviation must have shape ({B}, {N_CHANNELS}), got {delta.shape}")
    if (slopes is None) == (policy is None):
        raise ValueError("give exactly one of slopes and policy")
    K = int(settings.steps_per_period)
    k = int(period_index)
    if orbit is not None:
        if reference_state is not None or scales is not None:
            raise ValueError("give either orbit or reference_state and scales, not both")
        reference_state, reference_end = orbit.desired_state(k * orbit.period), orbit.desired_state((k + 1) * orbit.period)
        scales = orbit.scales
    elif reference_state is None or scales is None:
        raise ValueError("give the orbit tracked (orbit=) or its reference_state and scales")
    else:
        reference_end = reference_state
    if settings.noise is not None and policy is None:
        raise ValueError("measurement noise acts on the policy input: it needs a policy, not given slopes")
    if settings.noise is not None and noise_seeds is None:
        raise ValueError("measurement noise needs noise_seeds (one per state)")
    if policy is not None:
        Xm = X if settings.noise is None else measured_states(X, settings.noise, noise_seeds, k, scales)
        if orbit is not None and getattr(policy, "wants_state", False):  # a moving orbit seen from its phase 0
            Xm = state_in_orbit_frame(Xm, orbit, k * orbit.period)
        raw, z = policy_slopes(policy, Xm, reference_state, scales, k, state)
    else:
        if state is not None:
            raise ValueError("a controller state belongs to a policy, not to given slopes")
        raw = np.asarray(slopes, dtype=float)
        if raw.shape != (B, N_SLOPES):
            raise ValueError(f"slopes must have shape ({B}, {N_SLOPES}), got {raw.shape}")
        z = np.zeros((B, 0))
    X_end, d_end = X.copy(), delta.copy()
    applied = np.zeros((B, N_SLOPES))
    clipped = np.zeros(B, bool)
    error = np.full(B, np.inf)
    status = np.full(B, POLICY_NONFINITE, dtype=np.int8)
    integrated = np.all(np.isfinite(raw), axis=1)
    if not np.any(integrated):
        return PeriodOutcome(X=X_end, deviation=d_end, raw_slopes=raw, applied_slopes=applied, clipped=clipped,
                             error=error, status=status, trajectory=None, step_deviations=np.zeros((K, 0, N_CHANNELS)),
                             integrated=integrated, state=z)  # fmt: skip
    rows = None if np.all(integrated) else np.flatnonzero(integrated)
    take = (lambda a: a) if rows is None else (lambda a: a[rows])  # noqa: E731
    u, active = _apply(take(raw), settings, settings.bound_for(model))
    T = model.period
    d_steps, rates, d_next = deviation_from_slopes(u[:, None, :], K, T, take(delta))
    traj = integrate(model, take(X), h=T / K, n_steps=K, t0=k * T, delta=d_steps, delta_rate=rates,
                     method=settings.method, record_every=K if record_every is None else int(record_every),
                     validate=False)  # fmt: skip
    Xn = traj.X[:, -1, :]
    e, st = divergence_status(Xn, reference_end, scales, settings.divergence_threshold)
    sel = slice(None) if rows is None else rows
    X_end[sel], d_end[sel], applied[sel], clipped[sel], error[sel], status[sel] = Xn, d_next, u, active, e, st
    return PeriodOutcome(X=X_end, deviation=d_end, raw_slopes=raw, applied_slopes=applied, clipped=clipped,
                         error=error, status=status, trajectory=traj, step_deviations=d_steps, integrated=integrated,
                         state=z)
