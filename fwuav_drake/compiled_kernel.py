"""The compiled backend's right-hand side: the component core (:mod:`fwuav_drake.compiled_source`)
run on chunks of states side by side.

Nothing here restates an equation. What this module adds is the data movement: a batch is cut
into chunks of :data:`LANES` states whose quantities are rows of one scratch buffer (row ``r`` of
lane ``l`` at ``r * LANES + l``), and every stage of the right-hand side is a pass over the
chunk's lanes that calls the kernel functions (inlined), so LLVM vectorises it across the
states, as NumPy's batch-last rows do: the time-only kinematics (when the states do not share
their time), the wings' attitudes and blade inputs, the blade elements (the loop over the lanes
innermost, each wing's 50 stations summed in order; a chunk of at most 4 states runs each state's
stations as the vector instead, the same sums in the same order), the wing loads, appendage
terms and the thorax's 3x3 solve. A partial chunk repeats its last state in the spare lanes.
Every lane runs the same code, so a state's result does not depend on its batch (bit for bit).
The chunks are split over numba's threads
(``prange``) from :data:`~fwuav_drake.backends.PARALLEL_MIN_BATCH` states on. The
Crouch-Grossman steps built on the same passes are :mod:`fwuav_drake.compiled_integration`'s.
:data:`COMPILE_SECONDS` holds what this process spent compiling or loading each entry point.
"""
from __future__ import annotations

import multiprocessing
import threading
import time
import weakref
from typing import Any

import numpy as np

from .backends import PARALLEL_MIN_BATCH
from .compiled_source import (
    _INLINE, _OPTIONS, _TIME_WIDTH, _appendage_multibody, _appendage_published, _attitude, _blade_inputs,
    _deviated, _integrands, _mtv, _StrokeShapes, _thorax_acceleration, _time_kinematics, _time_table, _wing_body_loads,
    _wing_side, njit, prange, register_jitable,
)
from .component_constants import core_constants
from .kinematics import KINEMATICS_PARAMETERS

__all__ = ["batch_acceleration", "COMPILE_SECONDS", "LANES"]


# --------------------------------------------------------------------------- lanes
#: States evaluated side by side: each pass below is a loop over the lanes of a chunk whose body
#: (the kernel functions, inlined) LLVM vectorises across the states, as NumPy's rows do.
LANES = 16

# Rows of a chunk's scratch buffer: row ``r`` of lane ``l`` is ``buf[r * LANES + l]`` (one flat
# array with a constant row length, so LLVM sees that the rows do not overlap: no runtime checks).
_S_R = 0  # attitude R (9, row-major)
_S_XD = 9  # xdot (3)
_S_OM = 12  # Omega (3)
_S_D = 15  # deviations (6)
_S_WIND = 21  # wind (3)
_S_KIN = 24  # phi_m, phi_0, theta_0, psi_m, psi_0 (5)
_S_TAB = 29  # the time-only kinematics, a row of the time table (_TIME_WIDTH)
_S_WING = 57  # per wing (right, left): Q (9), W (3), W_dot (3)
_S_BLADE = 87  # per wing: u0, u2, w0, w2 of the blade elements
_S_LOAD = 95  # per wing: F_x, F_z, M_x, M_z
_S_ACC = 103  # (xddot, Omegadot) (6)
_S_TIME = 109  # the time of the evaluation (per lane, when the batch does not share one)
RHS_ROWS = 110


@register_jitable(**_INLINE)
def _get3(buf, r, l):
    return buf[r * LANES + l], buf[(r + 1) * LANES + l], buf[(r + 2) * LANES + l]


@register_jitable(**_INLINE)
def _get4(buf, r, l):
    return buf[r * LANES + l], buf[(r + 1) * LANES + l], buf[(r + 2) * LANES + l], buf[(r + 3) * LANES + l]


@register_jitable(**_INLINE)
def _get6(buf, r, l):
    a, b = _get3(buf, r, l), _get3(buf, r + 3, l)
    return a[0], a[1], a[2], b[0], b[1], b[2]


@register_jitable(**_INLINE)
def _get9(buf, r, l):
    a, b, c = _get3(buf, r, l), _get3(buf, r + 3, l), _get3(buf, r + 6, l)
    return a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]


@register_jitable(**_INLINE)
def _put(buf, r, l, values):
    """Rows ``r, r + 1, ...`` of lane ``l`` := the float tuple ``values`` (the loop unrolls)."""
    for k in range(len(values)):
        buf[(r + k) * LANES + l] = values[k]


@register_jitable(**_INLINE)
def _lane_shapes(buf, l):
    """The stroke shapes of lane ``l`` (the first 12 entries of its time-table row)."""
    a, b = _get6(buf, _S_TAB, l), _get6(buf, _S_TAB + 6, l)
    return _StrokeShapes(a[0], a[1], a[2], a[3], a[4], a[5], b[0], b[1], b[2], b[3], b[4], b[5])


@register_jitable(**_INLINE)
def _add9(a, b):
    return a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6], a[7] + b[7], a[8] + b[8]


@register_jitable(**_INLINE)
def _add21(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6],
            a[7] + b[7], a[8] + b[8], a[9] + b[9], a[10] + b[10], a[11] + b[11], a[12] + b[12], a[13] + b[13],
            a[14] + b[14], a[15] + b[15], a[16] + b[16], a[17] + b[17], a[18] + b[18], a[19] + b[19], a[20] + b[20])


@njit(cache=True, **_OPTIONS)
def _row(a, i):
    """Row ``i`` of a per-state table, or its only row when it is shared by the batch."""
    return a[min(np.int64(i), a.shape[0] - 1)]  # (prange indices are unsigned)


@register_jitable(**_INLINE)
def _lane_state(i0, l, n):
    """The state of lane ``l`` of a chunk of ``n`` states from ``i0``: padded lanes repeat the last."""
    return i0 + min(l, n - 1)


@njit(cache=True, **_OPTIONS)
def _put_time_row(buf, row):
    """Every lane's time-only kinematics := ``row`` (a batch that shares its time)."""
    for k in range(_TIME_WIDTH):
        v = row[k]
        for l in range(LANES):
            buf[(_S_TAB + k) * LANES + l] = v


@register_jitable(**_INLINE)
def _put_time(buf, l, t, kin, abdomen_fixed):
    """Lane ``l``'s time-only kinematics at its own time ``t`` [s] for the 16 parameters ``kin``."""
    sh, ab = _time_kinematics(t, kin, abdomen_fixed)
    _put(buf, _S_TAB, l, sh)
    buf[(_S_TAB + 12) * LANES + l] = ab[0]
    _put(buf, _S_TAB + 13, l, ab[1])
    _put(buf, _S_TAB + 22, l, ab[2])
    _put(buf, _S_TAB + 25, l, ab[3])


@njit(cache=True, **_OPTIONS)
def _time_pass(buf, K, abdomen_fixed):
    """Every lane's time-only kinematics at its own time (rows ``_S_TIME``): one pass over the lanes
    when they share the parameters ``K`` (1, 16), else lane by lane (``K`` (LANES, 16) rows)."""
    if K.shape[0] == 1:
        k = K[0]
        kin = (k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8], k[9], k[10], k[11], k[12], k[13], k[14],
               k[15])  # a tuple: loop invariants, no memory accesses in the loop
        for l in range(LANES):
            _put_time(buf, l, buf[_S_TIME * LANES + l], kin, abdomen_fixed)
    else:
        for l in range(LANES):
            _put_time(buf, l, buf[_S_TIME * LANES + l], K[l], abdomen_fixed)


@njit(cache=True, **_OPTIONS)
def _lane_parameters(i0, n, K):
    """The kinematics parameters of the chunk's lanes: ``K`` (1, 16) when shared, else (LANES, 16)."""
    if K.shape[0] == 1:
        return K
    out = np.empty((LANES, K.shape[1]))
    for l in range(LANES):
        out[l] = K[_lane_state(i0, l, n)]
    return out


@njit(cache=True, **_OPTIONS)
def _put_kinematics_parameters(buf, l, kin):
    _put(buf, _S_KIN, l, (kin[2], kin[4], kin[7], kin[9], kin[11]))  # phi_m, phi_0, theta_0, psi_m, psi_0


@njit(cache=True, **_OPTIONS)
def _wing_pass(buf, has_d, consistent, mu_R, mu_L):
    """Both wings' attitudes and rates (deviated) and their blade-element inputs, every lane."""
    for l in range(LANES):
        R, xd, Om, v = _get9(buf, _S_R, l), _get3(buf, _S_XD, l), _get3(buf, _S_OM, l), _get3(buf, _S_WIND, l)
        kin, psi_0 = _get4(buf, _S_KIN, l), buf[(_S_KIN + 4) * LANES + l]
        sh = _lane_shapes(buf, l)
        v_air = _mtv(R, (xd[0] - v[0], xd[1] - v[1], xd[2] - v[2]))
        if has_d:
            right, left = _deviated(kin[0], kin[1], kin[2], kin[3], _get6(buf, _S_D, l))
        else:
            right = left = (kin[0], kin[1], kin[2], kin[3])
        sR = _wing_side(sh, right[0], right[1], right[2], right[3], psi_0, 1.0)
        sL = _wing_side(sh, left[0], left[1], left[2], left[3], psi_0, -1.0)
        _put(buf, _S_WING, l, sR[3])
        _put(buf, _S_WING + 9, l, sR[4])
        _put(buf, _S_WING + 12, l, sR[5])
        _put(buf, _S_WING + 15, l, sL[3])
        _put(buf, _S_WING + 24, l, sL[4])
        _put(buf, _S_WING + 27, l, sL[5])
        _put(buf, _S_BLADE, l, _blade_inputs(sR[3], sR[4], v_air, Om, mu_R, consistent))
        _put(buf, _S_BLADE + 4, l, _blade_inputs(sL[3], sL[4], v_air, Om, mu_L, consistent))


#: Chunks of at most this many states evaluate each state's blade elements along its span (as
#: vectors of stations), larger ones along the lanes (as vectors of states): same sums, same order.
_FEW_STATES = 4


@njit(cache=True, **_OPTIONS)
def _station_pass(buf, n, r_signed, WM, signs):
    """The blade elements of both wings of the ``n`` live lanes: each wing's ``(F_x, F_z, M_x, M_z)``,
    its stations summed in order (NumPy: ``G @ WM``); ``r_signed`` (2, N), ``WM`` (2, N) (weights,
    moment weights), ``signs`` (2, 2, 2) of ``load_signs``. Padded lanes get zero loads."""
    for w in range(2):
        o = _S_LOAD + 4 * w
        for k in range(4):
            for l in range(LANES):
                buf[(o + k) * LANES + l] = 0.0
        if n <= _FEW_STATES:
            _span_sums(buf, n, w, r_signed, WM)
        else:
            _lane_sums(buf, w, r_signed, WM)
        sg = (signs[0, w, 0], signs[0, w, 1], signs[1, w, 0], signs[1, w, 1])
        for l in range(LANES):
            sx0, sx1, sz0, sz1 = _get4(buf, o, l)
            _put(buf, o, l, (sx0 * sg[0], sz0 * sg[2], sz1 * sg[3], sx1 * sg[1]))


@register_jitable(**_INLINE)  # (inlined: with the wing a constant its rows' offsets are, and the loop vectorises)
def _lane_sums(buf, w, r_signed, WM):
    """Wing ``w``'s station sums ``(g_x w, g_x w_M, g_z w, g_z w_M)`` of every lane into its load rows:
    the loop over the lanes innermost (it vectorises)."""
    b, o = _S_BLADE + 4 * w, _S_LOAD + 4 * w
    for j in range(r_signed.shape[1]):
        r, weight, moment_weight = r_signed[w, j], WM[0, j], WM[1, j]
        for l in range(LANES):  # (a constant trip count: LLVM then never leaves lanes to a scalar remainder)
            gx, gz = _integrands(r, buf[b * LANES + l], buf[(b + 1) * LANES + l], buf[(b + 2) * LANES + l],
                                 buf[(b + 3) * LANES + l])
            buf[o * LANES + l] += gx * weight
            buf[(o + 1) * LANES + l] += gx * moment_weight
            buf[(o + 2) * LANES + l] += gz * weight
            buf[(o + 3) * LANES + l] += gz * moment_weight


@register_jitable(**_INLINE)
def _span_sums(buf, n, w, r_signed, WM):
    """The sums of :func:`_lane_sums` for a few lanes: each lane's integrands along the span (the
    loop over the stations vectorises), then summed in the same order."""
    b, o = _S_BLADE + 4 * w, _S_LOAD + 4 * w
    g = np.empty((2, r_signed.shape[1]))
    for l in range(n):
        u0, u2, w0, w2 = _get4(buf, b, l)
        for j in range(r_signed.shape[1]):
            g[0, j], g[1, j] = _integrands(r_signed[w, j], u0, u2, w0, w2)
        sx0 = sx1 = sz0 = sz1 = 0.0
        for j in range(r_signed.shape[1]):
            sx0 += g[0, j] * WM[0, j]
            sx1 += g[0, j] * WM[1, j]
            sz0 += g[1, j] * WM[0, j]
            sz1 += g[1, j] * WM[1, j]
        _put(buf, o, l, (sx0, sx1, sz0, sz1))


@register_jitable(**_INLINE)
def _appendage(multibody, consts, Om, Om2, Q, W, Wd):
    if multibody:
        return _appendage_multibody(consts, Om, Om2, Q, W, Wd)[0]
    return _appendage_published(consts, Om, Om2, Q, W, Wd)[0]


@njit(cache=True, **_OPTIONS)
def _body_pass(buf, apps, n_apps, multibody, A0, J_B, mass):
    """``(xddot, Omegadot)`` of every lane from its wing loads and the appendages' terms
    (``apps``: the three appendages' ``(m, mu, nu, J)``, the abdomen's used when ``n_apps == 3``)."""
    c0, c1, c2 = apps
    for l in range(LANES):
        R, Om = _get9(buf, _S_R, l), _get3(buf, _S_OM, l)
        QR, WR, WdR = _get9(buf, _S_WING, l), _get3(buf, _S_WING + 9, l), _get3(buf, _S_WING + 12, l)
        QL, WL, WdL = _get9(buf, _S_WING + 15, l), _get3(buf, _S_WING + 24, l), _get3(buf, _S_WING + 27, l)
        fR, fL = _get4(buf, _S_LOAD, l), _get4(buf, _S_LOAD + 4, l)
        wing_sum = _add9(_wing_body_loads(QR, c0[1], fR[0], fR[1], fR[2], fR[3]),
                         _wing_body_loads(QL, c1[1], fL[0], fL[1], fL[2], fL[3]))
        Om2 = (2.0 * Om[0], 2.0 * Om[1], 2.0 * Om[2])
        tot = _add21(_appendage(multibody, c0, Om, Om2, QR, WR, WdR), _appendage(multibody, c1, Om, Om2, QL, WL, WdL))
        if n_apps > 2:
            QA, WA, WdA = _get9(buf, _S_TAB + 13, l), _get3(buf, _S_TAB + 22, l), _get3(buf, _S_TAB + 25, l)
            tot = _add21(tot, _appendage(multibody, c2, Om, Om2, QA, WA, WdA))
        acc = _thorax_acceleration(
            R, Om, (R[6], R[7], R[8]), (wing_sum[0], wing_sum[1], wing_sum[2]), (wing_sum[3], wing_sum[4], wing_sum[5]),
            (tot[0], tot[1], tot[2]), (tot[3], tot[4], tot[5]), (tot[6], tot[7], tot[8]), (tot[9], tot[10], tot[11]),
            (tot[12], tot[13], tot[14], tot[15], tot[16], tot[17], tot[18], tot[19], tot[20]),
            A0, J_B, mass[0], mass[1], mass[2], multibody,
        )  # fmt: skip
        _put(buf, _S_ACC, l, acc)


@njit(cache=True, **_OPTIONS)
def _lanes_acceleration(buf, n, has_d, consts):
    """``(xddot, Omegadot)`` into rows ``_S_ACC`` of the lanes' inputs (rows ``_S_R`` .. ``_S_TAB``),
    ``n`` of them live; ``consts`` from :func:`_lane_constants`."""
    apps, n_apps, flags, A0, J_B, mass, r_signed, WM, signs = consts
    _wing_pass(buf, has_d, flags[0], apps[0][1], apps[1][1])
    _station_pass(buf, n, r_signed, WM, signs)
    _body_pass(buf, apps, n_apps, flags[1], A0, J_B, mass)


@njit(cache=True, **_OPTIONS)
def _app_tuple(a):
    return a[0], (a[1], a[2], a[3]), (a[4], a[5], a[6]), (a[7], a[8], a[9], a[10], a[11], a[12])


@njit(cache=True, **_OPTIONS)
def _lane_constants(apps, flags, A0, J_B, mass, r_signed, WM, signs):
    """The model's constants as the passes take them (tuples: loop invariants, no memory accesses)."""
    n = apps.shape[0]
    a = (_app_tuple(apps[0]), _app_tuple(apps[1]), _app_tuple(apps[min(2, n - 1)]))
    return (a, n, flags, (A0[0], A0[1], A0[2], A0[3], A0[4], A0[5], A0[6], A0[7], A0[8]),
            (J_B[0], J_B[1], J_B[2], J_B[3], J_B[4], J_B[5]), (mass[0], mass[1], mass[2]), r_signed, WM, signs)


@njit(cache=True, **_OPTIONS)
def _shared_table(t, K, flags):
    """The time table of one evaluation time ``t`` (1,) when the batch shares it and the kinematics
    ``K`` (1, 16); otherwise empty (each state computes its own)."""
    if t.shape[0] == 1 and K.shape[0] == 1:
        return _time_table(t, K[0], flags[2])
    return np.empty((0, _TIME_WIDTH))


@njit(cache=True, **_OPTIONS)
def _open_chunk(i0, B, rows, apps, flags, A0, J_B, mass, r_signed, WM, signs):
    """``(consts, n, buf)`` of the chunk of states ``i0 ..``: the constants of :func:`_lane_constants`,
    its number of states (at most ``LANES``) and a scratch buffer of ``rows``."""
    return (_lane_constants(apps, flags, A0, J_B, mass, r_signed, WM, signs), min(LANES, B - i0),
            np.empty(rows * LANES))


@njit(cache=True, **_OPTIONS)
def _chunk_acceleration(i0, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, table, out):
    """The accelerations of states ``i0 .. i0 + LANES - 1`` (those that exist) into ``out``."""
    consts, n, buf = _open_chunk(i0, X.shape[0], RHS_ROWS, apps, flags, A0, J_B, mass, r_signed, WM, signs)
    for l in range(LANES):
        i = _lane_state(i0, l, n)
        c = X[i]
        _put(buf, _S_R, l, _attitude(c))
        _put(buf, _S_XD, l, (c[12], c[13], c[14], c[15], c[16], c[17]))  # xdot, Omega
        d, v, kin = _row(D, i), _row(V, i), _row(K, i)
        _put(buf, _S_D, l, (d[0], d[1], d[2], d[3], d[4], d[5]))
        _put(buf, _S_WIND, l, (v[0], v[1], v[2]))
        _put_kinematics_parameters(buf, l, kin)
        buf[_S_TIME * LANES + l] = _row(t, i)
    if table.shape[0] > 0:
        _put_time_row(buf, table[0])
    else:
        _time_pass(buf, _lane_parameters(i0, n, K), consts[2][2])
    _lanes_acceleration(buf, n, has_d, consts)
    for l in range(n):
        for k in range(6):
            out[i0 + l, k] = buf[(_S_ACC + k) * LANES + l]


@njit(cache=True, **_OPTIONS)
def _accelerations_serial(t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, out):
    table = _shared_table(t, K, flags)
    for c in range((X.shape[0] + LANES - 1) // LANES):
        _chunk_acceleration(c * LANES, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, table, out)


@njit(cache=True, parallel=True, **_OPTIONS)
def _accelerations_parallel(t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, out):
    table = _shared_table(t, K, flags)
    for c in prange((X.shape[0] + LANES - 1) // LANES):  # (np.int64: prange indices are unsigned)
        _chunk_acceleration(np.int64(c) * LANES, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs,
                            table, out)


# --------------------------------------------------------------------------- Python entry points
#: model -> its constants laid out for the kernel (kept out of the model, as in ``dynamics``).
_TABLES: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()

#: Seconds this process spent on the first call of each entry point (compiling, or loading the
#: disk cache), e.g. ``{"acceleration": 2.1}``.
COMPILE_SECONDS: dict[str, float] = {}


def _tables(model) -> tuple:
    """``(K, apps, flags, A0, J_B, mass, r_signed, WM, signs)`` of ``model`` (cached)."""
    tables = _TABLES.get(model)
    if tables is not None:
        return tables
    arr = core_constants(model).array
    m, mu, nu, J = arr.groups[0]
    apps = np.ascontiguousarray(np.hstack([m, *mu, *nu, *J]))  # (n, 13)
    kin = model.kinematics
    params = np.broadcast_arrays(*[np.asarray(getattr(kin, k), dtype=float).reshape(-1) for k in KINEMATICS_PARAMETERS])
    K = np.ascontiguousarray(np.stack(params, -1))  # (1 or P, 16)
    flags = (bool(arr.consistent), bool(arr.multibody), bool(arr.abdomen_fixed))
    tables = (K, apps, flags, np.array(arr.A0), np.array(arr.J_B), np.array([arr.m, arr.g, arr.mg]),
              np.ascontiguousarray(arr.r_signed.reshape(2, -1)), np.ascontiguousarray(arr.WM.T),
              np.ascontiguousarray(arr.signs[:, :, 0, :]))  # fmt: skip
    _TABLES[model] = tables
    return tables


def _per_state(a, B: int, name: str, width: int | None = None) -> np.ndarray:
    """A value shared by the batch or one per state as a C-contiguous (1 or B[, width]) float array."""
    a = np.asarray(a, dtype=float)
    rows = a.reshape(-1) if width is None else a.reshape(-1, width)
    if rows.shape[0] not in (1, B):
        raise ValueError(f"{name} must be one value or one per state ({B}), got shape {a.shape}")
    return np.ascontiguousarray(rows)


def _wind(model, t: np.ndarray, B: int) -> np.ndarray:
    if model._wind_is_zero:
        return np.zeros((1, 3))
    if not callable(model.wind):
        return np.asarray(model.wind, dtype=float).reshape(1, 3)
    return np.ascontiguousarray(model.wind_velocity(np.broadcast_to(t, (B,))), dtype=float)


def _threaded(B: int) -> bool:
    """Split a batch over numba's threads: large batches, from the main thread of the main process
    only (no oversubscription under a process pool, no concurrent launches from Python threads;
    a forked worker must not touch the OpenMP pool it inherited). Checked per call: a forked
    child inherits this module already imported."""
    return (B >= PARALLEL_MIN_BATCH and threading.current_thread() is threading.main_thread()
            and multiprocessing.parent_process() is None)


def _timed(name: str, call) -> Any:
    if name in COMPILE_SECONDS:
        return call()
    start = time.perf_counter()
    out = call()
    COMPILE_SECONDS[name] = round(time.perf_counter() - start, 3)
    return out


def batch_acceleration(model, t, X: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """``(xddot, Omegadot)`` (B,6) at states ``X`` (B,18), times ``t`` (scalar or (B,)) [s] and
    deviations ``delta`` ((6,), (B,6) or None) [rad]: :func:`fwuav_drake.dynamics.evaluate_acceleration`
    compiled. No input validation."""
    X = np.ascontiguousarray(X, dtype=float)
    B = X.shape[0]
    K, apps, flags, A0, J_B, mass, r_signed, WM, signs = _tables(model)
    tt = _per_state(t, B, "t")
    D = np.zeros((1, 6)) if delta is None else _per_state(delta, B, "delta", 6)
    V = _wind(model, tt, B)
    out = np.empty((B, 6))
    run = _accelerations_parallel if _threaded(B) else _accelerations_serial
    _timed("acceleration", lambda: run(tt, X, D, delta is not None, K, V, apps, flags, A0, J_B, mass, r_signed, WM,
                                       signs, out))
    return out
