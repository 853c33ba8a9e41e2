"""Fixed-step integrators on ``R^3 x SO(3) x R^6``, batched over trajectories.

* :func:`crouch_grossman_step`: the explicit 5-stage, 4th-order Crouch-Grossman method of
  Jackiewicz, Marthinsen and Owren (2000), ``model.md`` section 7. ``R`` is advanced by products
  of exponentials, so it stays on SO(3) to round-off.
* :func:`rk4_step`: classical RK4 on the flattened 18-vector, for comparison only (``R`` drifts).

Wing deviations are piecewise linear in time: within a step starting at ``t0`` the deviation is
``delta + delta_rate * (t - t0)``, evaluated at every stage time. :func:`simulate` integrates
whole periods from the 60 slopes per period of ``model.md`` section 8.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .dynamics import evaluate_dynamics_parts
from .model import FlappingWingModel
from .so3 import expm_so3, hat
from .state import as_state_batch, pack_state, validate_state

__all__ = [
    "CG4_A",
    "CG4_B",
    "CG4_C",
    "N_SEGMENTS",
    "Trajectory",
    "crouch_grossman_step",
    "rk4_step",
    "integrate",
    "simulate",
    "deviation_from_slopes",
]

CG4_A = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [0.8177227988124852, 0.0, 0.0, 0.0],
        [0.3199876375476427, 0.0659864263556022, 0.0, 0.0],
        [0.9214417194464946, 0.4997857776773573, -1.0969984448371582, 0.0],
        [0.3552358559023322, 0.2390958372307326, 1.3918565724203246, -1.1092979392113465],
    ]
)
CG4_B = np.array([0.1370831520630755, -0.0183698531564020, 0.7397813985370780, -0.1907142565505889, 0.3322195591068374])
CG4_C = np.array([0.0, 0.8177227988124852, 0.3859740639032449, 0.3242290522866937, 0.8768903263420429])

#: Control segments per flapping period (``model.md`` section 8).
N_SEGMENTS = 10
METHODS = ("cg4", "rk4")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated trajectory.

    Attributes:
        t: sample times [s], shape (N,).
        X: states in the 18-vector layout, (N,18) for one trajectory or (B,N,18) for a batch.
        variant: model variant the trajectory was made with.
        parameters: JSON-ready description: model, method, step, steps per period.
        delta: wing deviations [rad] at the sample times, same leading shape as ``X`` with 6
            channels, or None for an undeviated run.
    """

    t: np.ndarray
    X: np.ndarray
    variant: str
    parameters: dict[str, Any] = field(default_factory=dict)
    delta: np.ndarray | None = None

    @property
    def final_state(self) -> np.ndarray:
        """State(s) at the last sample: (18,) or (B,18)."""
        return self.X[..., -1, :]


def _stage_deviation(delta, rate, tau):
    if delta is None:
        return None
    return delta if rate is None else delta + rate * tau


def crouch_grossman_step(
    model: FlappingWingModel,
    t0: float,
    X: np.ndarray,
    h: float,
    delta: np.ndarray | None = None,
    delta_rate: np.ndarray | None = None,
) -> np.ndarray:
    """One CG4 step of length ``h`` [s] from states ``X`` (B,18) at time ``t0`` [s].

    ``delta`` (B,6) [rad] and ``delta_rate`` (B,6) [rad/s] give the deviation at the step start
    and its slope; the stage ``i`` sees ``delta + delta_rate c_i h``. No input validation.
    """
    B = X.shape[0]
    x0 = X[:, 0:3]
    R0 = X[:, 3:12].reshape(B, 3, 3).swapaxes(1, 2)
    xi0 = X[:, 12:18]
    xis, zetas = [], []
    R = R0
    for i in range(5):
        if i == 0:
            xi = xi0
            R = R0
        else:
            a = CG4_A[i, :i]
            xi = xi0 + h * np.tensordot(a, np.stack(zetas), 1)
            E = expm_so3((h * a)[:, None, None] * np.stack([z[:, 3:6] for z in xis]))
            R = R0
            for j in range(i):
                R = R @ E[j]
        d = _stage_deviation(delta, delta_rate, CG4_C[i] * h)
        zeta = evaluate_dynamics_parts(model, t0 + CG4_C[i] * h, R, xi[:, 0:3], xi[:, 3:6], d).acceleration
        xis.append(xi)
        zetas.append(zeta)
    xi_stack = np.stack(xis)
    x1 = x0 + h * np.tensordot(CG4_B, xi_stack[:, :, 0:3], 1)
    E = expm_so3((h * CG4_B)[:, None, None] * xi_stack[:, :, 3:6])
    R1 = R0
    for j in range(5):
        R1 = R1 @ E[j]
    xi1 = xi0 + h * np.tensordot(CG4_B, np.stack(zetas), 1)
    return pack_state(x1, R1, xi1[:, 0:3], xi1[:, 3:6])


def rk4_step(
    model: FlappingWingModel,
    t0: float,
    X: np.ndarray,
    h: float,
    delta: np.ndarray | None = None,
    delta_rate: np.ndarray | None = None,
) -> np.ndarray:
    """One classical RK4 step on the flattened 18-vector (``R`` is not kept on SO(3))."""

    def f(tau: float, Y: np.ndarray) -> np.ndarray:
        B = Y.shape[0]
        R = Y[:, 3:12].reshape(B, 3, 3).swapaxes(1, 2)
        Om = Y[:, 15:18]
        acc = evaluate_dynamics_parts(
            model, t0 + tau, R, Y[:, 12:15], Om, _stage_deviation(delta, delta_rate, tau)
        ).acceleration
        Rdot = R @ hat(Om)
        return np.concatenate([Y[:, 12:15], Rdot.swapaxes(1, 2).reshape(B, 9), acc], -1)

    k1 = f(0.0, X)
    k2 = f(0.5 * h, X + 0.5 * h * k1)
    k3 = f(0.5 * h, X + 0.5 * h * k2)
    k4 = f(h, X + h * k3)
    return X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


_STEPPERS = {"cg4": crouch_grossman_step, "rk4": rk4_step}


def integrate(
    model: FlappingWingModel,
    X0: np.ndarray,
    *,
    h: float,
    n_steps: int,
    t0: float = 0.0,
    delta: np.ndarray | None = None,
    delta_rate: np.ndarray | None = None,
    method: str = "cg4",
    record_every: int = 1,
    validate: bool = True,
) -> Trajectory:
    """Integrate ``n_steps`` fixed steps of ``h`` [s] from ``X0`` ((18,) or (B,18)).

    ``delta``/``delta_rate`` are per-step deviations and slopes, (n_steps, 6) or
    (n_steps, B, 6), or None. States are recorded every ``record_every`` steps (and at the end).
    A trajectory that diverges carries NaN from that point on; it never raises mid-run.
    """
    if method not in _STEPPERS:
        raise ValueError(f"unknown integration method {method!r}; expected one of {METHODS}")
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"step h must be positive and finite, got {h}")
    if n_steps < 0 or int(n_steps) != n_steps:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps}")
    X, single = as_state_batch(X0, name="initial state")
    if validate:
        X = validate_state(X, name="initial state")
    B = X.shape[0]

    def per_step(arr, name):
        if arr is None:
            return None
        arr = np.asarray(arr, dtype=float)
        if arr.ndim == 2:
            arr = arr[:, None, :]
        if arr.shape[0] != n_steps or arr.shape[-1] != 6 or arr.shape[1] not in (1, B):
            raise ValueError(f"{name} must have shape ({n_steps}, 6) or ({n_steps}, {B}, 6), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains non-finite values")
        return np.broadcast_to(arr, (n_steps, B, 6))

    delta = per_step(delta, "delta")
    delta_rate = per_step(delta_rate, "delta_rate")
    if delta_rate is not None and delta is None:
        raise ValueError("delta_rate needs delta (the deviation at each step start)")
    step = _STEPPERS[method]
    ts, Xs, Ds = [t0], [X], []
    if delta is not None:
        Ds.append(delta[0])
    with np.errstate(all="ignore"):  # divergence shows as NaN, it never raises
        for k in range(n_steps):
            tk = t0 + k * h
            d = None if delta is None else delta[k]
            r = None if delta_rate is None else delta_rate[k]
            X = step(model, tk, X, h, d, r)
            if (k + 1) % record_every == 0 or k + 1 == n_steps:
                ts.append(t0 + (k + 1) * h)
                Xs.append(X)
                if delta is not None:
                    Ds.append(d if r is None else d + r * h)
    Xt = np.stack(Xs, axis=1)
    Dt = None if delta is None else np.stack(Ds, axis=1)
    params = {"method": method, "h": h, "n_steps": int(n_steps), "t0": t0, "model": model.describe()}
    if single:
        Xt = Xt[0]
        Dt = None if Dt is None else Dt[0]
    return Trajectory(t=np.asarray(ts), X=Xt, variant=model.variant, parameters=params, delta=Dt)


def deviation_from_slopes(
    slopes: np.ndarray, steps_per_period: int, period: float, delta0: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step deviations and slopes of the continuous, piecewise-linear ``Delta(t)``.

    Args:
        slopes: (P, 60) or (B, P, 60) [rad/s], segment-major: entry ``6 s + j`` is the slope of
            channel ``j`` on segment ``s`` (10 equal segments per period).
        steps_per_period: integration steps per period (a multiple of 10).
        period: flapping period ``T`` [s].
        delta0: deviation at the start [rad], (6,) or (B,6); zero by default.

    Returns:
        ``(delta, rate, delta_end)``: (P K, B, 6) deviation at each step start, (P K, B, 6)
        slope on each step, and (B, 6) the deviation at the end.
    """
    s = np.asarray(slopes, dtype=float)
    if s.ndim == 2:
        s = s[None]
    if s.ndim != 3 or s.shape[-1] != 6 * N_SEGMENTS:
        raise ValueError(f"slopes must have shape (P, 60) or (B, P, 60), got {np.shape(slopes)}")
    if not np.all(np.isfinite(s)):
        raise ValueError("slopes contain non-finite values")
    if steps_per_period <= 0 or steps_per_period % N_SEGMENTS:
        raise ValueError(f"steps_per_period must be a positive multiple of {N_SEGMENTS}, got {steps_per_period}")
    B, P = s.shape[:2]
    per_seg = steps_per_period // N_SEGMENTS
    dt = period / steps_per_period
    rate = np.repeat(s.reshape(B, P * N_SEGMENTS, 6), per_seg, axis=1).swapaxes(0, 1)  # (PK,B,6)
    d0 = np.zeros((B, 6)) if delta0 is None else np.broadcast_to(np.asarray(delta0, float), (B, 6))
    # Knot values per segment (exact sums of slopes), then linear within the segment, so that
    # zero-sum slopes bring Delta back to delta0 at every period end up to round-off of one sum.
    seg_rate = s.reshape(B, P * N_SEGMENTS, 6)
    h_seg = period / N_SEGMENTS
    knots = d0[:, None, :] + h_seg * np.concatenate(
        [np.zeros((B, 1, 6)), np.cumsum(seg_rate, axis=1)], axis=1
    )  # (B, P*10+1, 6)
    frac = (np.arange(per_seg) * dt)[None, None, :, None]
    delta = knots[:, :-1, None, :] + seg_rate[:, :, None, :] * frac  # (B, P*10, per_seg, 6)
    delta = delta.reshape(B, P * steps_per_period, 6).swapaxes(0, 1)
    return delta, rate, knots[:, -1, :]


def simulate(
    model: FlappingWingModel,
    X0: np.ndarray,
    *,
    periods: int,
    steps_per_period: int = 100,
    slopes: np.ndarray | None = None,
    delta0: np.ndarray | None = None,
    t0: float = 0.0,
    method: str = "cg4",
    record_every: int = 1,
    validate: bool = True,
) -> Trajectory:
    """Simulate ``periods`` flapping periods from ``X0`` ((18,) or (B,18)).

    ``slopes`` (P, 60) or (B, P, 60) [rad/s] give the piecewise-linear deviation of each period
    (:func:`deviation_from_slopes`); None is the open-loop nominal kinematics.
    """
    T = model.period
    h = T / steps_per_period
    n_steps = int(periods) * int(steps_per_period)
    delta = rate = None
    if slopes is not None:
        s = np.asarray(slopes, dtype=float)
        if s.shape[-2] != periods:
            raise ValueError(f"slopes cover {s.shape[-2]} periods but periods={periods}")
        delta, rate, _ = deviation_from_slopes(s, steps_per_period, T, delta0)
        single = np.asarray(X0).ndim == 1
        if single and s.ndim == 2:
            delta, rate = delta[:, 0], rate[:, 0]
    elif delta0 is not None:
        raise ValueError("delta0 needs slopes")
    traj = integrate(
        model, X0, h=h, n_steps=n_steps, t0=t0, delta=delta, delta_rate=rate,
        method=method, record_every=record_every, validate=validate,
    )  # fmt: skip
    traj.parameters.update({"periods": int(periods), "steps_per_period": int(steps_per_period)})
    return traj
