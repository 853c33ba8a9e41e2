"""Fixed-step integrators on ``R^3 x SO(3) x R^6``, batched over trajectories.

* :func:`crouch_grossman_step`: the explicit 5-stage, 4th-order Crouch-Grossman method of
  Jackiewicz, Marthinsen and Owren (2000), ``model.md`` section 7. ``R`` is advanced by products
  of exponentials, so it stays on SO(3) to round-off.
* :func:`rk4_step`: classical RK4 on the flattened 18-vector, for comparison only (``R`` drifts).

Wing deviations are piecewise linear in time: within a step starting at ``t0`` the deviation is
``delta + delta_rate * (t - t0)``, evaluated at every stage time. :func:`simulate_model` integrates
whole periods from the 60 slopes per period of ``model.md`` section 8.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._fast_ops import SCALAR, mm, stack_rows
from .backends import compiled_enabled
from .component_constants import core_constants
from .dynamics import acceleration_components, deviation_components, state_components, time_component, with_wind
from .model import FlappingWingModel
from .so3 import expm_so3_components, rotation_derivative_components
from .state import as_state_batch, attitude_components, pack_state_components, state_from_components, validate_state
from .validation import check_int, three_numbers

__all__ = [
    "CG4_A",
    "CG4_B",
    "CG4_C",
    "N_SEGMENTS",
    "Trajectory",
    "crouch_grossman_step",
    "crouch_grossman_step_scalar",
    "rk4_step",
    "integrate",
    "simulate_model",
    "deviation_from_slopes",
    "validate_steps_per_period",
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


def validate_steps_per_period(steps_per_period: Any) -> int:
    """``steps_per_period`` as an int; ``ValueError`` unless it is a positive multiple of
    :data:`N_SEGMENTS` (every control segment holds whole integration steps)."""
    try:
        steps = int(steps_per_period)
    except (TypeError, ValueError):
        steps = None
    if steps is None or steps != steps_per_period or steps <= 0 or steps % N_SEGMENTS:
        raise ValueError(f"steps_per_period must be a positive multiple of {N_SEGMENTS}, got {steps_per_period!r}")
    return steps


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


#: Batches larger than this are stepped in slices of this many states (cache-sized rows).
STEP_CHUNK = 1024


def _in_slices(step, model, t0, X, h, delta, delta_rate) -> np.ndarray:
    """Apply ``step`` to slices of at most ``STEP_CHUNK`` states (every state is independent).

    Per-state times ``t0`` and step lengths ``h`` ((B,) arrays) are sliced with the states; a model
    whose kinematics holds per-state parameters cannot be sliced and is refused."""
    B = X.shape[0]
    copies = _kinematics_copies(model)
    if copies > 1:
        raise ValueError(f"a model with per-state kinematics ({copies} copies) takes at most {STEP_CHUNK} "
                         f"states per step, got {B}; split the batch")
    out = np.empty((B, X.shape[1]))
    for i in range(0, B, STEP_CHUNK):
        s = slice(i, i + STEP_CHUNK)
        d = None if delta is None or np.ndim(delta) < 2 else delta[s]
        r = None if delta_rate is None or np.ndim(delta_rate) < 2 else delta_rate[s]
        ts = t0[s] if np.ndim(t0) == 1 else t0
        hs = h[s] if np.ndim(h) == 1 else h
        out[s] = step(model, ts, X[s], hs, delta if d is None else d, delta_rate if r is None else r)
    return out


def _kinematics_copies(model) -> int:
    """How many per-state parameter sets the model's kinematics holds (1: one shared set)."""
    k = model.kinematics
    return max([int(np.size(getattr(k, f.name))) for f in dataclasses.fields(k)] + [1])


def _step_length(consts, h, B: int):
    """``h`` [s] as a float (one length for the batch, or the one-state path) or a (B,) array."""
    if np.ndim(h) == 0:
        return float(h)
    h = np.asarray(h, dtype=float)
    if h.shape != (B,):
        raise ValueError(f"step lengths h must be a scalar or have shape ({B},), got {h.shape}")
    return float(h[0]) if consts.ops is SCALAR else h


def _stage_deviation(d, rate, tau):
    """Deviation components ``d + rate tau`` at a stage ``tau`` [s] into the step."""
    if d is None:
        return None
    if rate is None:
        return d
    return tuple([x + r * tau for x, r in zip(d, rate)])


def _step_inputs(model, t0, X, delta, delta_rate):
    X = np.asarray(X, dtype=float)
    B = X.shape[0]
    consts, x, R, xdot, Om = state_components(X, model)
    d = deviation_components(consts, delta, B)
    r = deviation_components(consts, delta_rate, B)
    t = float(t0) if np.ndim(t0) == 0 else time_component(consts, t0, B)
    return consts, B, t, x, R, xdot, Om, d, r


def crouch_grossman_step(
    model: FlappingWingModel,
    t0: float | np.ndarray,
    X: np.ndarray,
    h: float | np.ndarray,
    delta: np.ndarray | None = None,
    delta_rate: np.ndarray | None = None,
    *,
    wind: np.ndarray | None = None,
) -> np.ndarray:
    """One CG4 step of length ``h`` [s] from states ``X`` (B,18) at time ``t0`` [s].

    ``t0`` and ``h`` are scalars or (B,) arrays (each state its own time and step length, e.g.
    copies with different flapping frequencies in one batch). ``delta`` (B,6) [rad] and
    ``delta_rate`` (B,6) [rad/s] give the deviation at the step start and its slope; the stage
    ``i`` sees ``delta + delta_rate c_i h``. No input validation beyond the shapes. The compiled
    backend (:mod:`fwuav_drake.backends`) runs the same step per state in compiled code.
    ``wind`` (3,) [m/s, inertial]: an air velocity held over the step, replacing the model's wind
    (the plant's ``wind`` input port).
    """
    if wind is not None:
        wind = three_numbers(wind, "the held wind")
    if compiled_enabled():
        from .compiled_integration import cg4_step

        return cg4_step(model, t0, X, h, delta, delta_rate, (CG4_A, CG4_B, CG4_C), wind=wind)
    if X.shape[0] > STEP_CHUNK:
        return _in_slices(lambda *a: crouch_grossman_step(*a, wind=wind), model, t0, X, h, delta, delta_rate)
    consts, B, t0, x0, R0, xdot0, Om0, d, r = _step_inputs(model, t0, X, delta, delta_rate)
    h = _step_length(consts, h, B)
    x1, R1, xi1 = _cg4_components(with_wind(consts, wind), t0, x0, R0, xdot0, Om0, d, r, h)
    return pack_state_components(x1, R1, xi1[0:3], xi1[3:6], B)


def crouch_grossman_step_scalar(model: FlappingWingModel, t0: float, X: np.ndarray, h: float,
                                delta: np.ndarray | None = None, delta_rate: np.ndarray | None = None,
                                wind: np.ndarray | None = None) -> np.ndarray:
    """:func:`crouch_grossman_step` of one state ``X`` (18,) whose entries may be Drake scalars
    (``AutoDiffXd``, ``symbolic.Expression``), as may ``delta``, ``delta_rate`` (6,) and ``wind``:
    the same equations (the component core on one state, whatever the backend), for Drake's
    scalar conversion (``fwuav_drake.systems``). ``t0`` and ``h`` [s] are floats. Returns (18,)
    (an object array unless every entry is a float)."""
    consts = core_constants(model).scalar
    if consts is None:
        raise ValueError("a model with per-state kinematics has no one-state path")
    c = list(np.asarray(X).reshape(-1))
    comps = [float(v) if isinstance(v, (float, np.floating)) else v for v in c]
    one = lambda a: None if a is None else tuple(float(v) if isinstance(v, (float, np.floating)) else v  # noqa: E731
                                                for v in np.asarray(a).reshape(-1))
    with np.errstate(divide="ignore", invalid="ignore"):  # sqrt(0)'s derivative in an unused branch (so3)
        x1, R1, xi1 = _cg4_components(with_wind(consts, one(wind)), float(t0), tuple(comps[0:3]),
                                      attitude_components(comps), tuple(comps[12:15]), tuple(comps[15:18]),
                                      one(delta), one(delta_rate), float(h))
    return stack_rows(state_from_components(x1, R1, xi1[0:3], xi1[3:6]), 1)


def _cg4_components(consts, t0, x0, R0, xdot0, Om0, d, r, h) -> tuple:
    """The five CG4 stages on components: ``(x1, R1, xi1)`` after one step of ``h`` from ``t0``."""
    xi0 = (*xdot0, *Om0)
    xis, zetas = [], []
    for i in range(5):
        if i == 0:
            xi, R = xi0, R0
        else:
            xi = _stage_sum(xi0, h, _A[i], zetas)
            R = R0
            for j in range(i):  # R0 exp(h a_i0 Omega_0) ... exp(h a_i,i-1 Omega_i-1)
                ha = h * _A[i][j]
                Omj = xis[j]
                R = mm(R, expm_so3_components(ha * Omj[3], ha * Omj[4], ha * Omj[5]))
        tau = _C[i] * h
        zetas.append(acceleration_components(consts, t0 + tau, R, xi[0:3], xi[3:6], _stage_deviation(d, r, tau)))
        xis.append(xi)
    x1 = _stage_sum(x0, h, _B, [q[0:3] for q in xis])
    R1 = R0
    for j in range(5):
        hb = h * _B[j]
        Omj = xis[j]
        R1 = mm(R1, expm_so3_components(hb * Omj[3], hb * Omj[4], hb * Omj[5]))
    xi1 = _stage_sum(xi0, h, _B, zetas)
    return x1, R1, xi1


# The tableau as Python floats (cheaper than NumPy scalars on the one-state path).
_A = [[float(a) for a in row[:i]] for i, row in enumerate(CG4_A)]
_B = [float(b) for b in CG4_B]
_C = [float(c) for c in CG4_C]


def _stage_sum(y0, h: float, coeffs, stages) -> tuple:
    """``y0 + h sum_j coeffs[j] stages[j]`` per component (``stages``: tuples of components)."""
    return tuple(
        y + h * sum([c * z for c, z in zip(coeffs, zs)]) for y, zs in zip(y0, zip(*stages))
    )


def rk4_step(
    model: FlappingWingModel,
    t0: float | np.ndarray,
    X: np.ndarray,
    h: float | np.ndarray,
    delta: np.ndarray | None = None,
    delta_rate: np.ndarray | None = None,
) -> np.ndarray:
    """One classical RK4 step on the flattened 18-vector (``R`` is not kept on SO(3)); the same
    arguments as :func:`crouch_grossman_step` (``t0`` and ``h`` scalars or (B,) arrays)."""
    if X.shape[0] > STEP_CHUNK:
        return _in_slices(rk4_step, model, t0, X, h, delta, delta_rate)
    consts, B, t0, _, _, _, _, d, r = _step_inputs(model, t0, X, delta, delta_rate)
    h = _step_length(consts, h, B)
    scalar = consts.ops is SCALAR
    X0 = np.asarray(X, dtype=float)[0] if scalar else np.ascontiguousarray(np.asarray(X, dtype=float).T)

    compiled = compiled_enabled()

    def f(tau: float, Y: np.ndarray) -> np.ndarray:
        c = Y.tolist() if scalar else Y
        R = attitude_components(c)
        xdot, Om = (c[12], c[13], c[14]), (c[15], c[16], c[17])
        if compiled:
            from .compiled_kernel import batch_acceleration

            dev = None if d is None else np.asarray(stack_rows(_stage_deviation(d, r, tau), B)).T
            a = batch_acceleration(model, t0 + tau, Y[None, :] if scalar else Y.T, dev)
            acc = tuple(a[0].tolist()) if scalar else tuple(a.T)
        else:
            acc = acceleration_components(consts, t0 + tau, R, xdot, Om, _stage_deviation(d, r, tau))
        return stack_rows(state_from_components(xdot, rotation_derivative_components(R, Om), acc[0:3], acc[3:6]), B)

    k1 = f(0.0, X0)
    k2 = f(0.5 * h, X0 + 0.5 * h * k1)
    k3 = f(0.5 * h, X0 + 0.5 * h * k2)
    k4 = f(h, X0 + h * k3)
    X1 = X0 + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return X1[None, :] if scalar else X1.T.copy()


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
        if n_steps and method == "cg4" and _compiled_trajectories(model):
            _record_compiled(model, X, h, n_steps, t0, delta, delta_rate, record_every, ts, Xs, Ds)
        else:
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


def _compiled_trajectories(model) -> bool:
    """Whether :func:`integrate` runs its CG4 steps in one compiled call (compiled backend, no callable wind)."""
    if not compiled_enabled():
        return False
    from .compiled_integration import trajectory_supported

    return trajectory_supported(model)


def _record_compiled(model, X, h, n_steps, t0, delta, delta_rate, record_every, ts, Xs, Ds) -> None:
    """:func:`integrate`'s CG4 step loop in one call of :func:`~fwuav_drake.compiled_integration.cg4_trajectory`
    (bit for bit the loop's steps): appends the loop's records to ``ts``, ``Xs``, ``Ds``."""
    from .compiled_integration import cg4_trajectory

    rec = cg4_trajectory(model, t0, X, h, n_steps, delta, delta_rate, (CG4_A, CG4_B, CG4_C), record_every)
    done = [k for k in range(n_steps) if (k + 1) % record_every == 0 or k + 1 == n_steps]
    for j, k in enumerate(done):
        ts.append(t0 + (k + 1) * h)
        Xs.append(rec[:, j])
        if delta is not None:
            Ds.append(delta[k] if delta_rate is None else delta[k] + delta_rate[k] * h)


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
    steps_per_period = validate_steps_per_period(steps_per_period)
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


def simulate_model(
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
    (:func:`deviation_from_slopes`); None is the open-loop nominal kinematics. The model's
    equations integrated directly (batched NumPy); ``fwuav_drake.systems.simulate_diagram`` runs
    a Drake closed loop instead.
    """
    periods = check_int(periods, "periods", minimum=1)  # 2.5 periods is refused, not run as 2
    steps_per_period = check_int(steps_per_period, "steps_per_period", minimum=1)
    T = model.period
    h = T / steps_per_period
    n_steps = periods * steps_per_period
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
