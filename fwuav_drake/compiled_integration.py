"""The compiled backend's integration steps: Crouch-Grossman steps of the compiled per-state
right-hand side (:mod:`fwuav_drake.compiled_kernel`), one step per call or a whole run of steps
per call.

:func:`cg4_step` is :func:`fwuav_drake.integrators.crouch_grossman_step` compiled: the five
stages of one step per state. :func:`cg4_trajectory` runs ``n`` such steps per state in one
compiled call, each state's steps in a loop (no Python, no batch array round trip and no thread
launch per step): bit for bit ``n`` calls of :func:`cg4_step`. ``integrators.integrate`` uses
it for CG4 on the compiled backend (the evaluator's, DAgger/DART's and the MPC's periods through
``closed_loop_period.advance_period``). When the batch shares its times, step length and
kinematics, the time-only kinematics of all stage times are computed once for the batch (a
table) instead of once per state. Nothing here restates an equation.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .compiled_kernel import (
    _OPTIONS, _TIME_WIDTH, _attitude, _expm, _kinematics_at, _layout, _mm, _per_state, _row, _state_acceleration,
    _tables, _threaded, _time_table, _timed, _wind, batch_acceleration, COMPILE_SECONDS, njit, prange,
)
from .backends import PARALLEL_MIN_BATCH

__all__ = ["cg4_step", "cg4_trajectory", "trajectory_supported", "warm_up"]


@njit(cache=True, **_OPTIONS)
def _stage_sum(y0, h, A, i, Z, k):
    s = 0.0
    for j in range(i):
        s += A[j] * Z[j, k]
    return y0 + h * s


@njit(cache=True, **_OPTIONS)
def _stage_table(t0, h, K, flags, tableau, n_steps):
    """The time table of the ``5 n_steps`` stage times ``(t0 + k h) + c_s h`` of ``n_steps`` CG4
    steps when the batch shares ``t0``, ``h`` (1,) and the kinematics ``K`` (1, 16); else empty."""
    if t0.shape[0] != 1 or h.shape[0] != 1 or K.shape[0] != 1:
        return np.empty((0, _TIME_WIDTH))
    cc = tableau[2]
    times = np.empty(5 * n_steps)
    for k in range(n_steps):
        tk = t0[0] + k * h[0]
        for s in range(5):
            times[5 * k + s] = tk + cc[s] * h[0]
    return _time_table(times, K[0], flags[2])


@njit(cache=True, **_OPTIONS)
def _cg4_state(c, i, ti, hi, d0, r0, has_d, kin, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table, j0,
               out):
    """One Crouch-Grossman step of the state ``c`` (18,) (batch row ``i``) from ``ti`` by ``hi`` into
    ``out`` (18,): ``tableau = (A (5, 4), b (5,), c (5,))`` of ``integrators``; the deviation is
    ``d0 + r0 tau``; ``V`` the wind at the stage times (5 or 1, P, 3); the stage kinematics are rows
    ``j0 .. j0 + 4`` of ``table`` (or computed, when it is empty)."""
    A, b, cc = tableau
    R0 = _attitude(c)
    xi0 = (c[12], c[13], c[14], c[15], c[16], c[17])
    XI = np.empty((5, 6))
    Z = np.empty((5, 6))
    for s in range(5):
        R = R0
        for j in range(s):  # R0 exp(h a_s0 Omega_0) ... exp(h a_s,s-1 Omega_s-1)
            ha = hi * A[s, j]
            R = _mm(R, _expm(ha * XI[j, 3], ha * XI[j, 4], ha * XI[j, 5]))
        for k in range(6):
            XI[s, k] = _stage_sum(xi0[k], hi, A[s], s, Z, k)
        tau = cc[s] * hi
        d = (d0[0] + r0[0] * tau, d0[1] + r0[1] * tau, d0[2] + r0[2] * tau,
             d0[3] + r0[3] * tau, d0[4] + r0[4] * tau, d0[5] + r0[5] * tau)  # fmt: skip
        v = _row(_row(V, s), i)
        sh, ab = _kinematics_at(table, j0 + s, ti + tau, kin, flags[2])
        acc = _state_acceleration(sh, ab, R, (XI[s, 0], XI[s, 1], XI[s, 2]), (XI[s, 3], XI[s, 4], XI[s, 5]), d,
                                  has_d, kin, (v[0], v[1], v[2]), apps, flags, A0, J_B, mass, r_signed, WM, signs)
        for k in range(6):
            Z[s, k] = acc[k]
    R1 = R0
    for j in range(5):
        hb = hi * b[j]
        R1 = _mm(R1, _expm(hb * XI[j, 3], hb * XI[j, 4], hb * XI[j, 5]))
    x1 = (_stage_sum(c[0], hi, b, 5, XI, 0), _stage_sum(c[1], hi, b, 5, XI, 1),
          _stage_sum(c[2], hi, b, 5, XI, 2))  # fmt: skip
    v1 = (_stage_sum(xi0[0], hi, b, 5, Z, 0), _stage_sum(xi0[1], hi, b, 5, Z, 1),
          _stage_sum(xi0[2], hi, b, 5, Z, 2))  # fmt: skip
    w1 = (_stage_sum(xi0[3], hi, b, 5, Z, 3), _stage_sum(xi0[4], hi, b, 5, Z, 4),
          _stage_sum(xi0[5], hi, b, 5, Z, 5))  # fmt: skip
    X1 = _layout(x1, R1, v1, w1)
    for k in range(18):
        out[k] = X1[k]


@njit(cache=True, **_OPTIONS)
def _cg4_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table, out):
    _cg4_state(X[i], i, _row(t0, i), _row(h, i), _row(D, i), _row(rate, i), has_d, _row(K, i), V, apps, flags, A0, J_B,
               mass, r_signed, WM, signs, tableau, table, 0, out[i])


@njit(cache=True, **_OPTIONS)
def _cg4_serial(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, out):
    table = _stage_table(t0, h, K, flags, tableau, 1)
    for i in range(X.shape[0]):
        _cg4_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table, out)


@njit(cache=True, parallel=True, **_OPTIONS)
def _cg4_parallel(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, out):
    table = _stage_table(t0, h, K, flags, tableau, 1)
    for i in prange(X.shape[0]):
        _cg4_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table, out)


@njit(cache=True, **_OPTIONS)
def _trajectory_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table,
                   every, out):
    """``n_steps = D.shape[0]`` CG4 steps of state ``i`` (the steps of :func:`_cg4_state`, as
    ``integrators.integrate`` takes them one call per step), recording every ``every`` steps and
    at the end into ``out[i]`` (n_rec, 18)."""
    n_steps = D.shape[0]
    cur = X[i].copy()
    nxt = np.empty(18)
    ti, hi, kin = _row(t0, i), _row(h, i), _row(K, i)
    r = 0
    for k in range(n_steps):
        _cg4_state(cur, i, ti + k * hi, hi, _row(D[k], i), _row(rate[k], i), has_d, kin, V, apps, flags, A0, J_B, mass,
                   r_signed, WM, signs, tableau, table, 5 * k, nxt)
        cur, nxt = nxt, cur
        if (k + 1) % every == 0 or k + 1 == n_steps:
            out[i, r, :] = cur
            r += 1


@njit(cache=True, **_OPTIONS)
def _trajectory_serial(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, every, out):
    table = _stage_table(t0, h, K, flags, tableau, D.shape[0])
    for i in range(X.shape[0]):
        _trajectory_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table,
                       every, out)


@njit(cache=True, parallel=True, **_OPTIONS)
def _trajectory_parallel(t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, every,
                         out):
    table = _stage_table(t0, h, K, flags, tableau, D.shape[0])
    for i in prange(X.shape[0]):
        _trajectory_of(i, t0, X, h, D, rate, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, tableau, table,
                       every, out)



# --------------------------------------------------------------------------- Python entry points
def cg4_step(model, t0, X: np.ndarray, h, delta: np.ndarray | None, delta_rate: np.ndarray | None,
             tableau: tuple) -> np.ndarray:
    """:func:`fwuav_drake.integrators.crouch_grossman_step` compiled: one CG4 step per state, with
    that module's ``tableau = (CG4_A, CG4_B, CG4_C)``."""
    X = np.ascontiguousarray(X, dtype=float)
    B = X.shape[0]
    K, apps, flags, A0, J_B, mass, r_signed, WM, signs = _tables(model)
    tt, hh = _per_state(t0, B, "t0"), _per_state(h, B, "step lengths h")
    D = np.zeros((1, 6)) if delta is None else _per_state(delta, B, "delta", 6)
    rate = np.zeros((1, 6)) if delta_rate is None else _per_state(delta_rate, B, "delta_rate", 6)
    tableau = tuple(np.ascontiguousarray(x, dtype=float) for x in tableau)
    if model._wind_is_zero or not callable(model.wind):
        V = _wind(model, tt, B)[None]
    else:
        V = np.ascontiguousarray(np.stack([_wind(model, tt + c * hh, B) for c in tableau[2]]))
    out = np.empty((B, 18))
    run = _cg4_parallel if _threaded(B) else _cg4_serial
    _timed("cg4_step", lambda: run(tt, X, hh, D, rate, delta is not None, K, V, apps, flags, A0, J_B, mass, r_signed,
                                   WM, signs, tableau, out))
    return out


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
                   delta_rate: np.ndarray | None, tableau: tuple, record_every: int) -> np.ndarray:
    """``n_steps`` CG4 steps of ``h`` [s] from states ``X`` (B,18) at ``t0`` [s] in one compiled call,
    each state's steps in a loop (no Python per step): bit for bit what ``n_steps`` calls of
    :func:`cg4_step` at ``t0 + k h`` give. ``delta``/``delta_rate`` are the per-step deviations and
    slopes ((n_steps, 6) or (n_steps, B, 6), or None). Returns the states after every
    ``record_every``-th step and after the last, (B, n_rec, 18). A callable wind is not supported
    (:func:`trajectory_supported`)."""
    if not trajectory_supported(model):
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
    V = _wind(model, tt, B)[None]
    out = np.empty((B, n_steps // every + (1 if n_steps % every else 0), 18))
    run = _trajectory_parallel if _threaded(B) else _trajectory_serial
    _timed("cg4_trajectory", lambda: run(tt, X, hh, D, rate, delta is not None, K, V, apps, flags, A0, J_B, mass,
                                         r_signed, WM, signs, tableau, every, out))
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

