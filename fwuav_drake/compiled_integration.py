"""The compiled backend's integration steps: Crouch-Grossman steps of the compiled right-hand side
(:mod:`fwuav_drake.compiled_kernel`), one step per call or a whole run of steps per call.

:func:`cg4_step` is :func:`fwuav_drake.integrators.crouch_grossman_step` compiled, and
:func:`cg4_trajectory` runs ``n`` such steps in one compiled call (no Python, no batch array
round trip and no thread launch per step): bit for bit ``n`` calls of :func:`cg4_step`.
``integrators.integrate`` uses it for CG4 on the compiled backend (the evaluator's, DAgger/DART's
and the MPC's periods through ``closed_loop_period.advance_period``). The states are stepped in
chunks of ``LANES`` side by side, every stage as passes over the chunk's lanes (as the right-hand
side is), each chunk through all its steps before the next. When the batch shares its times, step
length and kinematics, the time-only kinematics of all stage times are computed once for the
batch (a table) instead of once per state. Nothing here restates an equation.
"""
from __future__ import annotations


import numpy as np

from .compiled_kernel import (
    _S_ACC, _S_D, _S_R, _S_TIME, _S_WIND, _S_XD, LANES, RHS_ROWS, _get3, _get6, _get9, _lane_parameters, _lane_state,
    _lanes_acceleration, _open_chunk, _per_state, _put, _put_kinematics_parameters, _put_time_row, _row, _tables,
    _threaded, _time_pass, _timed, _wind, batch_acceleration, COMPILE_SECONDS,
)
from .compiled_source import _OPTIONS, _TIME_WIDTH, _attitude, _expm, _layout, _mm, _time_table, njit, prange
from .backends import PARALLEL_MIN_BATCH

__all__ = ["cg4_step", "cg4_trajectory", "trajectory_supported", "warm_up"]

# Rows of a chunk's scratch buffer after the right-hand side's (compiled_kernel): row r of lane l
# is buf[r * LANES + l].
_S_T = RHS_ROWS  # the time of the step's start
_S_H = RHS_ROWS + 1  # the step length
_S_X = RHS_ROWS + 2  # the state (18, the layout of state.py)
_S_D0 = RHS_ROWS + 20  # the deviation at the step's start (6)
_S_DR = RHS_ROWS + 26  # its slope (6)
_S_XI = RHS_ROWS + 32  # the stage velocities (5 x 6)
_S_Z = RHS_ROWS + 62  # the stage accelerations (5 x 6)
_S_SUM = RHS_ROWS + 92  # the final sums (x, xdot, Omega: 9)
ROWS = RHS_ROWS + 101


@njit(cache=True, **_OPTIONS)
def _stage_table(t0, h, K, flags, tableau, n_steps, k0):
    """The time table of the ``5 n_steps`` stage times ``(t0 + k h) + c_s h`` of the CG4 steps
    ``k = k0 .. k0 + n_steps - 1`` when the batch shares ``t0``, ``h`` (1,) and the kinematics
    ``K`` (1, 16); else empty."""
    if t0.shape[0] != 1 or h.shape[0] != 1 or K.shape[0] != 1:
        return np.empty((0, _TIME_WIDTH))
    cc = tableau[2]
    times = np.empty(5 * n_steps)
    for k in range(n_steps):
        tk = t0[0] + (k0 + k) * h[0]
        for s in range(5):
            times[5 * k + s] = tk + cc[s] * h[0]
    return _time_table(times, K[0], flags[2])


@njit(cache=True, **_OPTIONS)
def _set_rows(buf, dst, src, n_rows):
    """Rows ``dst ..`` := rows ``src ..`` (``n_rows``), every lane."""
    for k in range(n_rows):
        for l in range(LANES):
            buf[(dst + k) * LANES + l] = buf[(src + k) * LANES + l]


@njit(cache=True, **_OPTIONS)
def _zero_rows(buf, dst, n_rows):
    for k in range(n_rows):
        for l in range(LANES):
            buf[(dst + k) * LANES + l] = 0.0


@njit(cache=True, **_OPTIONS)
def _accumulate(buf, dst, src, coef, n_rows):
    """Rows ``dst ..`` += ``coef`` rows ``src ..``: one term of a stage sum (in the order of ``j``)."""
    for k in range(n_rows):
        for l in range(LANES):
            buf[(dst + k) * LANES + l] += coef * buf[(src + k) * LANES + l]


@njit(cache=True, **_OPTIONS)
def _finish_sum(buf, dst, y0, n_rows):
    """Rows ``dst ..`` := rows ``y0 ..`` + h rows ``dst ..``: ``y0 + h sum_j a_j z_j``."""
    for k in range(n_rows):
        for l in range(LANES):
            buf[(dst + k) * LANES + l] = buf[(y0 + k) * LANES + l] + buf[_S_H * LANES + l] * buf[(dst + k) * LANES + l]


@njit(cache=True, **_OPTIONS)
def _rotate(buf, xi, coef):
    """The attitude rows ``R`` := ``R exp(h coef Omega)``, ``Omega`` the rows ``xi + 3 ..`` of a stage."""
    for l in range(LANES):
        ha = buf[_S_H * LANES + l] * coef
        w = _get3(buf, xi + 3, l)
        _put(buf, _S_R, l, _mm(_get9(buf, _S_R, l), _expm(ha * w[0], ha * w[1], ha * w[2])))


@njit(cache=True, **_OPTIONS)
def _start_attitude(buf):
    """The attitude rows := the state's ``R`` (row-major from its column-major layout)."""
    for l in range(LANES):
        _put(buf, _S_R, l, _attitude(_get9(buf, _S_X, l) + _get3(buf, _S_X + 9, l)))


@njit(cache=True, **_OPTIONS)
def _stage_inputs(buf, xi, c):
    """The right-hand side's velocity rows := the stage's ``xi``, deviations := ``d0 + r0 c h``."""
    for l in range(LANES):
        tau = c * buf[_S_H * LANES + l]
        d0, r0 = _get6(buf, _S_D0, l), _get6(buf, _S_DR, l)
        _put(buf, _S_D, l, (d0[0] + r0[0] * tau, d0[1] + r0[1] * tau, d0[2] + r0[2] * tau,
                            d0[3] + r0[3] * tau, d0[4] + r0[4] * tau, d0[5] + r0[5] * tau))  # fmt: skip
        _put(buf, _S_XD, l, _get6(buf, xi, l))


@njit(cache=True, **_OPTIONS)
def _stage_times(buf, k, c):
    """The time rows := the stage time ``(t + k h) + c h`` of step ``k`` of a run from ``t``."""
    for l in range(LANES):
        h = buf[_S_H * LANES + l]
        buf[_S_TIME * LANES + l] = (buf[_S_T * LANES + l] + k * h) + c * h


@njit(cache=True, **_OPTIONS)
def _new_state(buf):
    """The state rows := ``(x1, R1, xdot1, Omega1)`` from the attitude and sum rows."""
    for l in range(LANES):
        _put(buf, _S_X, l, _layout(_get3(buf, _S_SUM, l), _get9(buf, _S_R, l), _get3(buf, _S_SUM + 3, l),
                                   _get3(buf, _S_SUM + 6, l)))


@njit(cache=True, **_OPTIONS)
def _lanes_step(buf, k, i0, n, has_d, K, V, consts, tableau, table, j0):
    """One Crouch-Grossman step (step ``k`` of the run) of the chunk's lanes (their state, time, step
    length, deviation and slope rows), ``tableau = (A (5, 4), b (5,), c (5,))`` of ``integrators``;
    the stage kinematics are rows ``j0 .. j0 + 4`` of ``table`` (or computed per lane for the
    parameters ``K`` of :func:`_lane_parameters` when it is empty); ``V`` the wind at the stage
    times (5 or 1, 1 or B, 3)."""
    A, b, cc = tableau
    for s in range(5):
        _start_attitude(buf)  # R0 exp(h a_s0 Omega_0) ... exp(h a_s,s-1 Omega_s-1)
        for j in range(s):
            _rotate(buf, _S_XI + 6 * j, A[s, j])
        xi = _S_XI + 6 * s  # xi0 + h sum_j a_sj z_j
        _zero_rows(buf, xi, 6)
        for j in range(s):
            _accumulate(buf, xi, _S_Z + 6 * j, A[s, j], 6)
        _finish_sum(buf, xi, _S_X + 12, 6)
        _stage_inputs(buf, xi, cc[s])
        if table.shape[0] > 0:
            _put_time_row(buf, table[j0 + s])
        else:
            _stage_times(buf, k, cc[s])
            _time_pass(buf, K, consts[2][2])
        if V.shape[0] > 1:
            for l in range(LANES):
                v = _row(V[s], _lane_state(i0, l, n))
                _put(buf, _S_WIND, l, (v[0], v[1], v[2]))
        _lanes_acceleration(buf, n, has_d, consts)
        _set_rows(buf, _S_Z + 6 * s, _S_ACC, 6)
    _start_attitude(buf)
    for j in range(5):
        _rotate(buf, _S_XI + 6 * j, b[j])
    _zero_rows(buf, _S_SUM, 9)
    for j in range(5):
        _accumulate(buf, _S_SUM, _S_XI + 6 * j, b[j], 3)
        _accumulate(buf, _S_SUM + 3, _S_Z + 6 * j, b[j], 6)
    _finish_sum(buf, _S_SUM, _S_X, 3)
    _finish_sum(buf, _S_SUM + 3, _S_X + 12, 6)
    _new_state(buf)


@njit(cache=True, **_OPTIONS)
def _chunk_steps(i0, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table,
                 every, out, k0):
    """``n_steps = D.shape[0]`` CG4 steps (steps ``k0 ..`` of a run from ``t0``) of the states ``i0 .. i0 + LANES - 1`` (those that exist),
    as ``integrators.integrate`` takes them one call per step, recording every ``every`` steps and
    at the end into ``out[i]`` (n_rec, 18)."""
    consts, n, buf = _open_chunk(i0, X.shape[0], ROWS, apps, flags, A0, J_B, mass, r_signed, WM, signs)
    for l in range(LANES):
        i = _lane_state(i0, l, n)
        for k in range(18):
            buf[(_S_X + k) * LANES + l] = X[i, k]
        buf[_S_T * LANES + l] = _row(t0, i)
        buf[_S_H * LANES + l] = _row(h, i)
        _put_kinematics_parameters(buf, l, _row(K, i))
        v = _row(V[0], i)
        _put(buf, _S_WIND, l, (v[0], v[1], v[2]))
    Kl = _lane_parameters(i0, n, K)
    r = 0
    for k in range(D.shape[0]):
        for l in range(LANES):
            i = _lane_state(i0, l, n)
            d0, r0 = _row(D[k], i), _row(rate[k], i)
            _put(buf, _S_D0, l, (d0[0], d0[1], d0[2], d0[3], d0[4], d0[5]))
            _put(buf, _S_DR, l, (r0[0], r0[1], r0[2], r0[3], r0[4], r0[5]))
        _lanes_step(buf, k0 + k, i0, n, has_d, Kl, V, consts, tableau, table, 5 * k)
        if (k + 1) % every == 0 or k + 1 == D.shape[0]:
            for l in range(n):
                for j in range(18):
                    out[i0 + l, r, j] = buf[(_S_X + j) * LANES + l]
            r += 1


@njit(cache=True, **_OPTIONS)
def _steps_serial(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, every, out,
                  k0):
    table = _stage_table(t0, h, K, flags, tableau, D.shape[0], k0)
    for c in range((X.shape[0] + LANES - 1) // LANES):
        _chunk_steps(c * LANES, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau,
                     table, every, out, k0)


@njit(cache=True, parallel=True, **_OPTIONS)
def _steps_parallel(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, every,
                    out, k0):
    table = _stage_table(t0, h, K, flags, tableau, D.shape[0], k0)
    for c in prange((X.shape[0] + LANES - 1) // LANES):  # (np.int64: prange indices are unsigned)
        _chunk_steps(np.int64(c) * LANES, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM,
                     signs, tableau, table, every, out, k0)


# --------------------------------------------------------------------------- Python entry points
def cg4_step(model, t0, X: np.ndarray, h, delta: np.ndarray | None, delta_rate: np.ndarray | None,
             tableau: tuple, wind: np.ndarray | None = None) -> np.ndarray:
    """:func:`fwuav_drake.integrators.crouch_grossman_step` compiled: one CG4 step per state, with
    that module's ``tableau = (CG4_A, CG4_B, CG4_C)``; ``wind`` (3,) a held wind replacing the model's."""
    X = np.ascontiguousarray(X, dtype=float)
    B = X.shape[0]
    K, apps, flags, A0, J_B, mass, r_signed, WM, signs = _tables(model)
    tt, hh = _per_state(t0, B, "t0"), _per_state(h, B, "step lengths h")
    D = np.zeros((1, 1, 6)) if delta is None else _per_state(delta, B, "delta", 6)[None]
    rate = np.zeros((1, 1, 6)) if delta_rate is None else _per_state(delta_rate, B, "delta_rate", 6)[None]
    tableau = tuple(np.ascontiguousarray(x, dtype=float) for x in tableau)
    if wind is not None:
        V = np.ascontiguousarray(wind, dtype=float).reshape(1, 1, 3)
    elif model._wind_is_zero or not callable(model.wind):
        V = _wind(model, tt, B)[None]
    else:
        V = np.ascontiguousarray(np.stack([_wind(model, tt + c * hh, B) for c in tableau[2]]))
    out = np.empty((B, 1, 18))
    run = _steps_parallel if _threaded(B) else _steps_serial
    _timed("cg4_step", lambda: run(tt, X, hh, D, rate, delta is not None, K, V, apps, flags, A0, J_B, mass, r_signed,
                                   WM, signs, tableau, 1, out, np.int64(0)))
    return out[:, 0]


def trajectory_supported(model) -> bool:
    """Whether :func:`cg4_trajectory` takes ``model``: any but a time-dependent (callable) wind."""
    return model._wind_is_zero or not callable(model.wind)


def _per_step(a, n_steps: int, B: int, name: str) -> np.ndarray:
    """Per-step deviations or slopes, (n_steps, 6) or (n_steps, 1 or B, 6), as C-contiguous (n_steps, 1 or B, 6)."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 2:
        a = a[:, None, :]
    if a.ndim == 3 and a.shape[1] == B and a.strides[1] == 0:  # broadcast view of one row per step
        a = a[:, :1, :]
    if a.ndim != 3 or a.shape[0] != n_steps or a.shape[1] not in (1, B) or a.shape[2] != 6:
        raise ValueError(f"{name} must have shape ({n_steps}, 6) or ({n_steps}, {B}, 6), got {a.shape}")
    return np.ascontiguousarray(a)


def cg4_trajectory(model, t0: float, X: np.ndarray, h: float, n_steps: int, delta: np.ndarray | None,
                   delta_rate: np.ndarray | None, tableau: tuple, record_every: int,
                   wind: np.ndarray | None = None, first_step: int = 0) -> np.ndarray:
    """``n_steps`` CG4 steps of ``h`` [s] from states ``X`` (B,18) in one compiled call, steps
    ``k = first_step ..`` of a run from ``t0`` [s], each chunk of states through all its steps (no
    Python per step): bit for bit what ``n_steps`` calls of :func:`cg4_step` at ``t0 + k h`` give. ``delta``/``delta_rate`` are the per-step deviations and
    slopes ((n_steps, 6) or (n_steps, B, 6), or None). Returns the states after every
    ``record_every``-th step and after the last, (B, n_rec, 18). ``wind`` (3,): a held wind replacing
    the model's (as in :func:`cg4_step`); without it a callable model wind is not supported
    (:func:`trajectory_supported`)."""
    if wind is None and not trajectory_supported(model):
        raise ValueError("cg4_trajectory does not take a time-dependent (callable) wind; step with cg4_step")
    X = np.ascontiguousarray(X, dtype=float)
    B, n_steps, every = X.shape[0], int(n_steps), int(record_every)
    if n_steps < 1 or every < 1:
        raise ValueError(f"n_steps and record_every must be positive, got {n_steps} and {record_every}")
    K, apps, flags, A0, J_B, mass, r_signed, WM, signs = _tables(model)
    tt, hh = np.array([float(t0)]), np.array([float(h)])
    D = np.zeros((n_steps, 1, 6)) if delta is None else _per_step(delta, n_steps, B, "delta")
    rate = np.zeros((n_steps, 1, 6)) if delta_rate is None else _per_step(delta_rate, n_steps, B, "delta_rate")
    tableau = tuple(np.ascontiguousarray(x, dtype=float) for x in tableau)
    V = _wind(model, tt, B)[None] if wind is None else np.ascontiguousarray(wind, dtype=float).reshape(1, 1, 3)
    out = np.empty((B, n_steps // every + (1 if n_steps % every else 0), 18))
    run = _steps_parallel if _threaded(B) else _steps_serial
    _timed("cg4_trajectory", lambda: run(tt, X, hh, D, rate, delta is not None, K, V, apps, flags, A0, J_B, mass,
                                         r_signed, WM, signs, tableau, every, out, np.int64(first_step)))
    return out


def warm_up(model, tableau: tuple, state: np.ndarray) -> dict[str, float]:
    """Compile (or load from the disk cache) every entry point for ``model`` at ``state`` (18,);
    returns :data:`COMPILE_SECONDS`."""
    X = np.repeat(np.asarray(state, dtype=float)[None], PARALLEL_MIN_BATCH, 0)
    for B in (1, PARALLEL_MIN_BATCH):
        batch_acceleration(model, 0.0, X[:B], np.zeros(6))
        batch_acceleration(model, 0.0, X[:B])
        cg4_step(model, 0.0, X[:B], 1e-4, np.zeros((B, 6)), np.zeros((B, 6)), tableau)
        cg4_step(model, 0.0, X[:B], 1e-4, None, None, tableau)
        cg4_trajectory(model, 0.0, X[:B], 1e-4, 2, np.zeros((2, B, 6)), np.zeros((2, B, 6)), tableau, 1)
        cg4_trajectory(model, 0.0, X[:B], 1e-4, 2, None, None, tableau, 1)
    return dict(COMPILE_SECONDS)

