"""The compiled backend: the component core compiled by numba into a per-state loop.

Nothing here restates an equation. The functions marked ``@kernel_function`` (the reduced
equations, kinematics, blade elements, SO(3) exponential, state layout) are registered with numba
as they are (``register_jitable``), and the elementwise functions of ``_fast_ops`` become their
``math`` forms on floats. What this module adds is the data movement of one state: unpack it,
call those functions, sum the two wings' 50 stations and the appendages' contributions in
loops, and write the result; then the loop over the batch (``prange`` over numba's threads from
:data:`~fwuav_drake.backends.PARALLEL_MIN_BATCH` states on). The kinematics that depend on the time
only are evaluated once for a batch that shares its time (a table), not once per state. The
Crouch-Grossman steps built on this are :mod:`fwuav_drake.compiled_integration`'s.

Compiled code is cached on disk (``cache=True``) in a folder named after a hash of the kernel's
source files, so an edit of any of them compiles afresh (numba itself only watches the file of
the jitted function). The folder is ``$FWUAV_KERNEL_CACHE`` or ``~/.cache/fwuav_drake/numba``.
:data:`COMPILE_SECONDS` holds what this process spent compiling or loading each entry point.
"""
from __future__ import annotations

import hashlib
import math
import multiprocessing
import os
import threading
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from . import _fast_ops, aerodynamics, kernel_math, kinematics, reduced_equations, so3, state
from .backends import PARALLEL_MIN_BATCH
from .component_constants import core_constants
from .kernel_math import vector_atan2, vector_cos, vector_sin
from .kinematics import KINEMATICS_PARAMETERS

#: The files whose functions are compiled (an edit of any of them compiles afresh).
KERNEL_SOURCES = ("_fast_ops.py", "aerodynamics.py", "kernel_math.py", "kinematics.py", "reduced_equations.py",
                  "so3.py", "state.py", "compiled_kernel.py", "compiled_integration.py")


def _source_hash() -> str:
    h = hashlib.sha256()
    for name in KERNEL_SOURCES:
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:16]


def _cache_dir() -> str:
    root = os.environ.get("FWUAV_KERNEL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "fwuav_drake", "numba")
    return os.path.join(root, _source_hash())


os.environ.setdefault("NUMBA_CACHE_DIR", _cache_dir())

import numba  # noqa: E402  (the cache folder must be set first)
from numba import njit, prange  # noqa: E402
from numba.extending import overload, register_jitable  # noqa: E402

numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
# numba's built-in work queue for the batch loops, unless the user chose a layer: the OpenMP layer
# (picked by default where libgomp is present) aborts a process forked after it ran, which every
# fork-based pool (the data-set workers, a test run) does. The work queue is fork-safe; it is not
# safe for concurrent launches from several threads, which _threaded() excludes.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

__all__ = ["batch_acceleration", "COMPILE_SECONDS"]

#: IEEE semantics (a diverged state gives inf/NaN, never raises), no fast-math reordering and no
#: contraction outside the station loop (FMAs there depend on the inlining context, and a CG4 step
#: would then differ in the last bit between :func:`cg4_step` and a whole run).
_OPTIONS = {"error_model": "numpy"}


# --------------------------------------------------------------------------- the one source, compiled
def _math_forms() -> None:
    """``_fast_ops``' elementwise functions on floats inside compiled code: ``math``'s, but the
    span-station loop's ``span_sin``, ``span_cos`` and ``atan2`` are the vectorisable forms of
    :mod:`fwuav_drake.kernel_math`, inlined with the small ones so that LLVM vectorises that loop."""
    calls = {  # libm calls
        _fast_ops.sin: lambda x: math.sin(x),
        _fast_ops.cos: lambda x: math.cos(x),
        _fast_ops.asin: lambda x: math.asin(x),
        _fast_ops.tanh: lambda x: math.tanh(x),
        _fast_ops.sin_any: lambda x: math.sin(x),  # NaN for inf in compiled code
        _fast_ops.cos_any: lambda x: math.cos(x),
        _fast_ops.where: lambda cond, a, b: a if cond else b,
        _fast_ops.recip: lambda x: 1.0 / x,
    }
    inlined = {
        _fast_ops.span_sin: vector_sin,
        _fast_ops.span_cos: vector_cos,
        _fast_ops.atan2: vector_atan2,
        _fast_ops.sqrt: lambda x: math.sqrt(x),
        _fast_ops.sign: lambda x: 1.0 if x > 0.0 else (-1.0 if x < 0.0 else (0.0 if x == 0.0 else math.nan)),
    }
    missing = set(_fast_ops.ELEMENTWISE) - set(calls) - set(inlined)
    if missing:
        raise RuntimeError(f"no compiled form for {sorted(f.__name__ for f in missing)}")
    for fn, impl in calls.items():
        overload(fn, jit_options=_OPTIONS, strict=False)(_typer(impl))
    for fn, impl in inlined.items():
        overload(fn, jit_options=_OPTIONS, strict=False, inline="always")(_typer(impl))


def _typer(impl):
    return lambda *args: impl


# Inlined in numba's IR (LLVM does not inline across numba's functions): the station loop then
# is straight-line code, and LLVM vectorises it.
for _fn in (kernel_math._octant, kernel_math.vector_sin, kernel_math.vector_cos, kernel_math.vector_atan2):
    register_jitable(inline="always", **_OPTIONS)(_fn)
_math_forms()
_INLINED = (aerodynamics.blade_element_integrands, aerodynamics.lift_drag_components)
for _fn in _fast_ops.SHARED_KERNEL:
    register_jitable(**({"inline": "always"} if _fn in _INLINED else {}), **_OPTIONS)(_fn)

_appendage_published = reduced_equations.appendage_terms_published
_appendage_multibody = reduced_equations.appendage_terms_multibody
_blade_inputs = reduced_equations.blade_velocity_inputs
_wing_body_loads = reduced_equations.wing_body_loads
_thorax_acceleration = reduced_equations.thorax_acceleration
_integrands = aerodynamics.blade_element_integrands
_stroke_shapes = kinematics.stroke_shapes
_wing_side = kinematics.wing_side_components
_abdomen = kinematics.abdomen_components
_StrokeShapes = kinematics.StrokeShapes
_deviated = kinematics.deviated_wing_parameters
_expm = so3.expm_so3_components
_mm = _fast_ops.mm
_mtv = _fast_ops.mtv
_attitude = state.attitude_components
_layout = state.state_from_components

# --------------------------------------------------------------------------- one state
@njit(cache=True, fastmath={"reassoc", "contract"}, **_OPTIONS)  # the station sums vectorise, with FMAs
def _wing_loads(w, u0, u2, w0, w2, r_signed, WM, signs):
    """Wing ``w``'s ``(F_x, F_z, M_x, M_z)``: its stations summed (NumPy: ``G @ WM``); ``r_signed``
    (2, N), ``WM`` (2, N) (weights, moment weights), ``signs`` (2, 2, 2) of ``load_signs``."""
    r, weight, moment_weight = r_signed[w], WM[0], WM[1]
    sx0 = sx1 = sz0 = sz1 = 0.0
    for j in range(r.shape[0]):
        gx, gz = _integrands(r[j], u0, u2, w0, w2)
        sx0 += gx * weight[j]
        sx1 += gx * moment_weight[j]
        sz0 += gz * weight[j]
        sz1 += gz * moment_weight[j]
    return sx0 * signs[0, w, 0], sz0 * signs[1, w, 0], sz1 * signs[1, w, 1], sx1 * signs[0, w, 1]


#: Width of a row of the time table: the stroke shapes (12) and the abdomen's ``(theta, Q, W, W_dot)`` (16).
_TIME_WIDTH = 28


@njit(cache=True, **_OPTIONS)
def _time_kinematics(t, kin, abdomen_fixed):
    """The kinematics that depend on the time ``t`` only (not on the state or the deviations): the
    stroke shapes of both wings and the abdomen's motion, for the 16 parameters ``kin``."""
    sh = _stroke_shapes(kin[0], kin[1], kin[3], kin[5], kin[6], kin[8], kin[12], kin[10], t)
    return sh, _abdomen(kin[0], 0.0 if abdomen_fixed else kin[13], kin[14], kin[15], t)


@njit(cache=True, **_OPTIONS)
def _time_table(times, kin, abdomen_fixed):
    """:func:`_time_kinematics` at every time of ``times`` (n,), one row of :data:`_TIME_WIDTH` each:
    computed once for a batch that shares its times and kinematics, instead of once per state."""
    table = np.empty((times.shape[0], _TIME_WIDTH))
    for j in range(times.shape[0]):
        sh, ab = _time_kinematics(times[j], kin, abdomen_fixed)
        row = table[j]
        for k in range(12):
            row[k] = sh[k]
        row[12] = ab[0]
        for k in range(9):
            row[13 + k] = ab[1][k]
        for k in range(3):
            row[22 + k] = ab[2][k]
            row[25 + k] = ab[3][k]
    return table


@njit(cache=True, **_OPTIONS)
def _time_row(r):
    """A row of :func:`_time_table` back as :func:`_time_kinematics`' values (the same floats)."""
    sh = _StrokeShapes(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11])
    ab = (r[12], (r[13], r[14], r[15], r[16], r[17], r[18], r[19], r[20], r[21]), (r[22], r[23], r[24]),
          (r[25], r[26], r[27]))  # fmt: skip
    return sh, ab


@njit(cache=True, **_OPTIONS)
def _kinematics_at(table, j, t, kin, abdomen_fixed):
    """The time-only kinematics: row ``j`` of ``table``, or computed at ``t`` when the table is empty
    (per-state times or kinematics)."""
    if table.shape[0] > 0:
        return _time_row(table[j])
    return _time_kinematics(t, kin, abdomen_fixed)


@njit(cache=True, **_OPTIONS)
def _state_acceleration(sh, ab, R, xdot, Om, d, has_d, kin, wind, apps, flags, A0, J_B, mass, r_signed, WM, signs):
    """``(xddot, Omegadot)`` of one state: ``sh, ab`` the time-only kinematics (:func:`_time_kinematics`),
    ``R`` row-major 9-tuple, ``xdot``/``Om``/``wind`` 3-tuples, ``d`` the six deviations (``has_d``),
    ``kin`` the 16 kinematics parameters, ``apps`` (n, 13) appendage constants ``(m, mu, nu, J)``,
    ``flags = (consistent, multibody, abdomen_fixed)``, ``mass = (m, g, m g)``."""
    consistent, multibody, _ = flags
    phi_m, phi_0, theta_0, psi_m, psi_0 = kin[2], kin[4], kin[7], kin[9], kin[11]
    v_air = _mtv(R, (xdot[0] - wind[0], xdot[1] - wind[1], xdot[2] - wind[2]))
    s_g = (R[6], R[7], R[8])
    if has_d:
        right, left = _deviated(phi_m, phi_0, theta_0, psi_m, d)
    else:
        right = left = (phi_m, phi_0, theta_0, psi_m)
    sR = _wing_side(sh, right[0], right[1], right[2], right[3], psi_0, 1.0)
    sL = _wing_side(sh, left[0], left[1], left[2], left[3], psi_0, -1.0)
    wing_sum = np.zeros(9)
    for w in range(2):
        Q, W = (sR[3], sR[4]) if w == 0 else (sL[3], sL[4])
        mu = (apps[w, 1], apps[w, 2], apps[w, 3])
        u0, u2, w0, w2 = _blade_inputs(Q, W, v_air, Om, mu, consistent)
        fx, fz, mx, mz = _wing_loads(w, u0, u2, w0, w2, r_signed, WM, signs)
        part = _wing_body_loads(Q, mu, fx, fz, mx, mz)
        for j in range(9):
            wing_sum[j] += part[j]
    Om2 = (2.0 * Om[0], 2.0 * Om[1], 2.0 * Om[2])
    tot = np.zeros(21)
    for k in range(apps.shape[0]):
        if k == 0:
            Q, W, Wd = sR[3], sR[4], sR[5]
        elif k == 1:
            Q, W, Wd = sL[3], sL[4], sL[5]
        else:
            Q, W, Wd = ab[1], ab[2], ab[3]
        a = apps[k]
        consts = (a[0], (a[1], a[2], a[3]), (a[4], a[5], a[6]), (a[7], a[8], a[9], a[10], a[11], a[12]))
        if multibody:
            contrib = _appendage_multibody(consts, Om, Om2, Q, W, Wd)[0]
        else:
            contrib = _appendage_published(consts, Om, Om2, Q, W, Wd)[0]
        for j in range(21):
            tot[j] += contrib[j]
    return _thorax_acceleration(
        R, Om, s_g, (wing_sum[0], wing_sum[1], wing_sum[2]), (wing_sum[3], wing_sum[4], wing_sum[5]),
        (tot[0], tot[1], tot[2]), (tot[3], tot[4], tot[5]), (tot[6], tot[7], tot[8]), (tot[9], tot[10], tot[11]),
        (tot[12], tot[13], tot[14], tot[15], tot[16], tot[17], tot[18], tot[19], tot[20]),
        (A0[0], A0[1], A0[2], A0[3], A0[4], A0[5], A0[6], A0[7], A0[8]),
        (J_B[0], J_B[1], J_B[2], J_B[3], J_B[4], J_B[5]), mass[0], mass[1], mass[2], multibody,
    )  # fmt: skip


@njit(cache=True, **_OPTIONS)
def _row(a, i):
    """Row ``i`` of a per-state table, or its only row when it is shared by the batch."""
    return a[min(np.int64(i), a.shape[0] - 1)]  # (prange indices are unsigned)


@njit(cache=True, **_OPTIONS)
def _acceleration_of(i, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, table, out):
    c = X[i]
    d, v, kin = _row(D, i), _row(V, i), _row(K, i)
    sh, ab = _kinematics_at(table, 0, _row(t, i), kin, flags[2])
    acc = _state_acceleration(
        sh, ab, _attitude(c), (c[12], c[13], c[14]), (c[15], c[16], c[17]), (d[0], d[1], d[2], d[3], d[4], d[5]),
        has_d, kin, (v[0], v[1], v[2]), apps, flags, A0, J_B, mass, r_signed, WM, signs)
    for j in range(6):
        out[i, j] = acc[j]


@njit(cache=True, **_OPTIONS)
def _shared_table(t, K, flags):
    """The time table of one evaluation time ``t`` (1,) when the batch shares it and the kinematics
    ``K`` (1, 16); otherwise empty (each state computes its own)."""
    if t.shape[0] == 1 and K.shape[0] == 1:
        return _time_table(t, K[0], flags[2])
    return np.empty((0, _TIME_WIDTH))


@njit(cache=True, **_OPTIONS)
def _accelerations_serial(t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, out):
    table = _shared_table(t, K, flags)
    for i in range(X.shape[0]):
        _acceleration_of(i, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, table, out)


@njit(cache=True, parallel=True, **_OPTIONS)
def _accelerations_parallel(t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, out):
    table = _shared_table(t, K, flags)
    for i in prange(X.shape[0]):
        _acceleration_of(i, t, X, D, has_d, K, V, apps, flags, A0, J_B, mass, r_signed, WM, signs, table, out)


# --------------------------------------------------------------------------- Python entry points
#: model -> its constants laid out for the kernel (kept out of the model, as in ``dynamics``).
_TABLES: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()

#: Seconds this process spent on the first call of each entry point (compiling, or loading the
#: disk cache), e.g. ``{"acceleration": 2.1}``.
COMPILE_SECONDS: dict[str, float] = {}


#: The station tables are padded to a multiple of this many stations (the vector width of the
#: station loop in doubles, AVX2): no scalar remainder iterations (~7 % on a CG4 step at 50 stations).
STATION_PADDING = 4


def _padded_stations(a: np.ndarray) -> np.ndarray:
    """Per-station rows (k, N) padded with zero columns to a multiple of :data:`STATION_PADDING`: a
    padded station has ``r = 0`` and zero weights, so it adds exactly zero to the sums (of a finite state)."""
    n = -(-a.shape[1] // STATION_PADDING) * STATION_PADDING
    out = np.zeros((a.shape[0], n))
    out[:, : a.shape[1]] = a
    return out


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
              _padded_stations(arr.r_signed.reshape(2, -1)), _padded_stations(arr.WM.T),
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
