"""The one source registered with numba: the configuration of the compiled backend and the
kernel functions it compiles.

Nothing here restates an equation. The functions marked ``@kernel_function`` (the reduced
equations, kinematics, blade elements, SO(3) exponential, state layout) are registered with numba
as they are (``register_jitable``), inlined by LLVM into every caller, and the elementwise
functions of ``_fast_ops`` become their compiled forms on floats (:func:`_math_forms`). The
loops that call them (over the lanes of a chunk of states) are
:mod:`fwuav_drake.compiled_kernel`'s and :mod:`fwuav_drake.compiled_integration`'s. Also here:
the kinematics that depend on the time only, evaluated once for a batch that shares its time
(a table), not once per state.

Compiled code is cached on disk (``cache=True``) in a folder named after a hash of the kernel's
source files, so an edit of any of them compiles afresh (numba itself only watches the file of
the jitted function). The folder is ``$FWUAV_KERNEL_CACHE`` or ``~/.cache/fwuav_drake/numba``.
"""
from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import numpy as np

from . import _fast_ops, aerodynamics, kernel_math, kinematics, reduced_equations, so3, state
from .kernel_math import halfperiod_cos, halfperiod_sin, vector_asin, vector_atan2, vector_cos, vector_sin, vector_tanh

#: The files whose functions are compiled (an edit of any of them compiles afresh).
KERNEL_SOURCES = ("_fast_ops.py", "aerodynamics.py", "kernel_math.py", "kinematics.py", "reduced_equations.py",
                  "so3.py", "state.py", "compiled_source.py", "compiled_kernel.py", "compiled_integration.py")


def _source_hash() -> str:
    h = hashlib.sha256()
    for name in KERNEL_SOURCES:
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:16]


def _cache_dir() -> str:
    root = os.environ.get("FWUAV_KERNEL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "fwuav_drake", "numba")
    return os.path.join(root, _source_hash())


os.environ.setdefault("NUMBA_CACHE_DIR", _cache_dir())


def _prefer_512_bit_vectors() -> bool:
    """Let LLVM vectorise with 512-bit registers on an AVX-512 host, unless the user chose the CPU
    features (``NUMBA_CPU_FEATURES``): LLVM's tuning for these processors prefers 256 bits, half
    the width of the station loop. Set in the environment before numba is imported (numba
    re-reads its configuration from there), so worker processes inherit it."""
    chosen = os.environ.get("NUMBA_CPU_FEATURES")
    if chosen is not None:
        return "-prefer-256-bit" in chosen.split(",")
    import llvmlite.binding as llvm

    try:
        features = llvm.get_host_cpu_features()
    except RuntimeError:  # no feature detection on this host
        return False
    if not features.get("avx512f", False):
        return False
    os.environ["NUMBA_CPU_FEATURES"] = features.flatten() + ",-prefer-256-bit"
    return True


#: Whether the compiled loops use 512-bit vectors (8 doubles).
VECTOR_512 = _prefer_512_bit_vectors()

import numba  # noqa: E402  (the cache folder must be set first)
from numba import njit, prange  # noqa: E402
from numba.extending import overload, register_jitable  # noqa: E402

# numba's built-in work queue for the batch loops, unless the user chose a layer: the OpenMP layer
# (picked by default where libgomp is present) aborts a process forked after it ran, which every
# fork-based pool (the data-set workers, a test run) does. The work queue is fork-safe; it is not
# safe for concurrent launches from several threads, which _threaded() excludes.
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")
# Also into numba's configuration, in case numba was imported before this module: it re-reads the
# environment only at its next compilation, after this module's functions have fixed their code
# generator (and with it the CPU features).
numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
numba.config.THREADING_LAYER = os.environ["NUMBA_THREADING_LAYER"]
if os.environ.get("NUMBA_CPU_FEATURES"):
    numba.config.CPU_FEATURES = os.environ["NUMBA_CPU_FEATURES"]


__all__ = ["KERNEL_SOURCES", "VECTOR_512"]

#: IEEE semantics (a diverged state gives inf/NaN, never raises), no fast-math reordering.
_OPTIONS = {"error_model": "numpy"}
#: Inlined by LLVM into every caller (``alwaysinline``; numba's own IR inlining compiles ~50x
#: slower): the loops over the lanes are then straight-line code without calls, which LLVM vectorises.
_INLINE = {**_OPTIONS, "forceinline": True}
#: The same with contraction (FMAs) for the polynomial math and the station integrands: every lane
#: runs the same vector code, so a state's result does not depend on its batch.
_INLINE_FMA = {**_INLINE, "fastmath": {"contract"}}


# --------------------------------------------------------------------------- the one source, compiled
def _math_forms() -> None:
    """``_fast_ops``' elementwise functions on floats inside compiled code: the transcendental ones
    are the branch-free forms of :mod:`fwuav_drake.kernel_math` (no libm call, so every loop that
    uses them vectorises), the small ones plain arithmetic, all inlined."""
    inlined = {
        _fast_ops.sin: vector_sin,
        _fast_ops.cos: vector_cos,
        _fast_ops.sin_any: vector_sin,  # NaN for inf, as math.sin in compiled code
        _fast_ops.cos_any: vector_cos,
        _fast_ops.span_sin: halfperiod_sin,  # one polynomial each: the station loop's cost
        _fast_ops.span_cos: halfperiod_cos,
        _fast_ops.atan2: vector_atan2,
        _fast_ops.asin: vector_asin,
        _fast_ops.tanh: vector_tanh,
        _fast_ops.sqrt: lambda x: math.sqrt(x),
        _fast_ops.sign: lambda x: 1.0 if x > 0.0 else (-1.0 if x < 0.0 else (0.0 if x == 0.0 else math.nan)),
        _fast_ops.where: lambda cond, a, b: a if cond else b,
        _fast_ops.recip: lambda x: 1.0 / x,
    }
    missing = set(_fast_ops.ELEMENTWISE) - set(inlined)
    if missing:
        raise RuntimeError(f"no compiled form for {sorted(f.__name__ for f in missing)}")
    for fn, impl in inlined.items():
        overload(fn, jit_options=_INLINE_FMA, strict=False)(_typer(impl))


def _typer(impl):
    return lambda *args: impl


for _fn in (kernel_math._octant, kernel_math._exp_below_64_ln2, kernel_math._sin_halfturn, kernel_math.vector_sin,
            kernel_math.vector_cos, kernel_math.halfperiod_sin, kernel_math.halfperiod_cos, kernel_math.vector_atan2,
            kernel_math.vector_asin, kernel_math.vector_tanh):
    register_jitable(**_INLINE_FMA)(_fn)
_math_forms()
_STATION_FUNCTIONS = (aerodynamics.blade_element_integrands, aerodynamics.lift_drag_components)
for _fn in _fast_ops.SHARED_KERNEL:
    register_jitable(**(_INLINE_FMA if _fn in _STATION_FUNCTIONS else _INLINE))(_fn)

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

# --------------------------------------------------------------------------- time-only kinematics
#: Width of a row of the time table: the stroke shapes (12) and the abdomen's ``(theta, Q, W, W_dot)`` (16).
_TIME_WIDTH = 28


@njit(cache=True, **_INLINE)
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
