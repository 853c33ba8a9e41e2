"""Array namespaces and 3-vector algebra on *components* (private).

The physics core is written once, against these helpers, on vectors stored as tuples of their
three components and 3x3 matrices as 9-tuples in row-major order. A component is either

* a Python ``float`` (one state: :data:`SCALAR`, where CPython float arithmetic is ~20x cheaper
  than a NumPy call on a 1-element array), or
* a NumPy array whose shape is the batch shape, e.g. ``(B,)`` or ``(n_appendages, B)``
  (:data:`ARRAY`; batch-last, so every operation streams over a contiguous row).

A third kind, for Drake's scalar conversion only (``fwuav_drake.systems``): a Drake scalar
(``AutoDiffXd``, ``symbolic.Expression``) or an object array of them. Floats and float arrays
never take that branch; the elementwise functions below send such components to NumPy's object
loops (which call the scalar's own ``sin``, ``sqrt``, ...), and ``sign``/``where`` on a symbolic
condition to ``if_then_else``.

Both give the same IEEE-754 double results for ``+ - * /`` and ``sqrt``; the transcendental
functions (``math`` versus NumPy) may differ in the last bit.

Large-array ``sin``/``cos`` are the single most expensive operations of a batched right-hand
side (libm, ~5-11 ns per element). By default they are evaluated by PyTorch's vectorised float64
kernels (SLEEF, ~1-4 ns per element, within 1 ulp of libm; torch is imported on first use), on
the calling thread (torch's thread count is set to 1 for the call and restored). ``FWUAV_TRANSCENDENTALS=numpy``
(set before the import) restores NumPy/libm, bit for bit the results of artifacts made before
2026-12-12 (the committed data sets). The switch changes only which library evaluates
``sin``/``cos`` of arrays, never an equation.
"""
from __future__ import annotations

import math
import os
from typing import Any, Sequence

import numpy as np

#: Which library evaluates ``sin``/``cos`` of arrays: ``"torch"`` (default) or ``"numpy"``.
TRANSCENDENTALS = os.environ.get("FWUAV_TRANSCENDENTALS", "torch").strip().lower() or "torch"
if TRANSCENDENTALS not in ("numpy", "torch"):
    raise ValueError(f"FWUAV_TRANSCENDENTALS must be 'numpy' or 'torch', got {TRANSCENDENTALS!r}")

#: Arrays smaller than this stay with NumPy (conversion overhead).
_TORCH_MIN_SIZE = 256

if TRANSCENDENTALS == "torch":
    _torch = None

    def _torch_module():
        global _torch
        if _torch is None:  # lazily: a physics-only session never pays torch's import
            import torch

            _torch = torch
        return _torch

    def _torch_unary(np_fn, name):
        def apply(x, out=None):
            x = np.asarray(x, dtype=float)
            if x.size < _TORCH_MIN_SIZE:
                return np_fn(x, out=out) if out is not None else np_fn(x)
            torch = _torch_module()
            torch_fn = getattr(torch, name)
            if out is None:
                out = np.empty_like(x)
            xs, os_ = np.ascontiguousarray(x).reshape(-1), out.reshape(-1)
            if not np.shares_memory(os_, out):  # out not contiguous: compute into a flat copy
                flat = np.empty(x.size)
                apply(x, flat)
                out[...] = flat.reshape(x.shape)
                return out
            # On the calling thread only: ATen splits these kernels over its OpenMP pool from
            # 2048 elements on, and the pool's spinning threads oversubscribe a loaded machine or
            # one process per core (measured 25x slower per element). The setting is restored.
            n_threads = torch.get_num_threads()
            if n_threads != 1:
                torch.set_num_threads(1)
            try:
                torch_fn(torch.from_numpy(xs), out=torch.from_numpy(os_))
            finally:
                if n_threads != 1:
                    torch.set_num_threads(n_threads)
            return out

        return apply

    array_sin = _torch_unary(np.sin, "sin")
    array_cos = _torch_unary(np.cos, "cos")
else:
    array_sin = np.sin
    array_cos = np.cos

__all__ = [
    "SCALAR", "ARRAY", "TRANSCENDENTALS", "array_sin", "array_cos", "cross", "dot", "mv", "mtv", "mm", "symv",
    "sym_sandwich", "stack_rows", "to_batch", "sin", "cos", "sqrt", "asin", "tanh", "sin_any", "cos_any", "span_sin", "span_cos", "atan2", "sign", "where",
    "recip", "drake_scalar", "float_or_object", "ELEMENTWISE", "SHARED_KERNEL", "kernel_function",
]  # fmt: skip


class _PathFlag:
    """Which path a component core call takes: floats (one state) or NumPy rows (batches)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind

    def __repr__(self) -> str:
        return f"<{self.kind} components>"


# --------------------------------------------------------------------------- elementwise functions
# One name per function for every kind of component: a Python float goes to ``math``, anything else
# (arrays, NumPy scalars) to NumPy (``sin``/``cos`` through ``array_sin``/``array_cos``). Inside
# the compiled kernel (``compiled_kernel``) each of them is the ``math`` function on a float.


def drake_scalar(x: Any) -> bool:
    """Whether ``x`` is a Drake scalar or an object array (no float dtype): NumPy's object loops."""
    return getattr(x, "dtype", None) is None and not isinstance(x, (int, float)) or getattr(x, "dtype", None) == object


def sin(x: Any) -> Any:
    if type(x) is float:
        return math.sin(x)
    return np.sin(x) if drake_scalar(x) else array_sin(x)


def cos(x: Any) -> Any:
    if type(x) is float:
        return math.cos(x)
    return np.cos(x) if drake_scalar(x) else array_cos(x)


def sqrt(x: Any) -> Any:
    return math.sqrt(x) if type(x) is float else np.sqrt(x)


def asin(x: Any) -> Any:
    return math.asin(x) if type(x) is float else np.arcsin(x)


def tanh(x: Any) -> Any:
    return math.tanh(x) if type(x) is float else np.tanh(x)


def sin_any(x: Any) -> Any:
    """``sin`` that returns NaN for non-finite input (``math.sin(inf)`` raises)."""
    if type(x) is float:
        return math.sin(x) if math.isfinite(x) else math.nan
    return sin(x)


def cos_any(x: Any) -> Any:
    if type(x) is float:
        return math.cos(x) if math.isfinite(x) else math.nan
    return cos(x)


def span_sin(x: Any) -> Any:
    """``sin`` inside the blade elements' span-station loop (the compiled backend vectorises it)."""
    return sin(x)


def span_cos(x: Any) -> Any:
    """``cos`` inside the blade elements' span-station loop (the compiled backend vectorises it)."""
    return cos(x)


def atan2(y: Any, x: Any) -> Any:
    return math.atan2(y, x) if type(y) is float and type(x) is float else np.arctan2(y, x)


def sign(x: Any) -> Any:
    """-1, 0 or +1 (NaN for NaN), as ``np.sign``."""
    if type(x) is float:
        return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else (0.0 if x == 0.0 else math.nan))
    if drake_scalar(x):
        return _object_sign(x)
    return np.sign(x)


def where(cond: Any, a: Any, b: Any) -> Any:
    """``a`` where ``cond`` else ``b`` (a Python ``bool`` picks one; arrays go to ``np.where``)."""
    if type(cond) is bool:
        return a if cond else b
    if drake_scalar(cond):
        return _object_where(cond, a, b)
    return np.where(cond, a, b)


def _symbolic_if(cond: Any, a: Any, b: Any) -> Any:
    from pydrake.symbolic import Expression, if_then_else

    as_expression = lambda v: v if isinstance(v, Expression) else Expression(float(v))  # noqa: E731
    return if_then_else(cond, as_expression(a), as_expression(b))


def _object_sign(x: Any) -> Any:
    """``sign`` of a Drake scalar or object array: a float (zero derivative) for ``AutoDiffXd``,
    ``if_then_else`` for an ``Expression``."""
    from pydrake.symbolic import Expression

    def one(v: Any) -> Any:
        if isinstance(v, Expression):
            return _symbolic_if(v > 0.0, 1.0, _symbolic_if(v < 0.0, -1.0, 0.0))
        return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else (0.0 if v == 0.0 else math.nan))

    if isinstance(x, np.ndarray):
        return np.frompyfunc(one, 1, 1)(x)
    return one(x)


def _object_where(cond: Any, a: Any, b: Any) -> Any:
    """``where`` on a symbolic ``Formula`` (or an object array of conditions)."""
    if isinstance(cond, np.ndarray):
        a, b = np.broadcast_to(a, cond.shape), np.broadcast_to(b, cond.shape)
        return np.frompyfunc(lambda c, x, y: where(c, x, y), 3, 1)(cond, a, b)
    if isinstance(cond, (bool, np.bool_)):
        return a if cond else b
    return _symbolic_if(cond, a, b)


def recip(x: Any) -> Any:
    """``1/x`` with IEEE semantics at zero (a diverged state gives inf/NaN, never raises)."""
    if type(x) is float:
        return 1.0 / x if x != 0.0 else math.copysign(math.inf, x)
    return 1.0 / x


#: The elementwise functions above, which the compiled kernel replaces by their ``math`` forms.
ELEMENTWISE = (sin, cos, sqrt, asin, tanh, sin_any, cos_any, span_sin, span_cos, atan2, sign, where, recip)


SCALAR = _PathFlag("scalar")
ARRAY = _PathFlag("array")

#: Functions of the component core that the compiled backend compiles as they are (the one source).
SHARED_KERNEL: list = []


def kernel_function(fn):
    """Mark ``fn`` as part of the component core shared by the NumPy and compiled backends (it
    must stay plain arithmetic on components, tuples and the elementwise functions above)."""
    SHARED_KERNEL.append(fn)
    return fn


Vec = Sequence[Any]
Mat = Sequence[Any]


@kernel_function
def cross(a: Vec, b: Vec) -> tuple:
    """``a x b``."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


@kernel_function
def dot(a: Vec, b: Vec) -> Any:
    """``a . b``."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@kernel_function
def mv(M: Mat, v: Vec) -> tuple:
    """``M v`` for a row-major 9-tuple ``M``."""
    v0, v1, v2 = v
    return (
        M[0] * v0 + M[1] * v1 + M[2] * v2,
        M[3] * v0 + M[4] * v1 + M[5] * v2,
        M[6] * v0 + M[7] * v1 + M[8] * v2,
    )


@kernel_function
def mtv(M: Mat, v: Vec) -> tuple:
    """``M^T v`` for a row-major 9-tuple ``M``."""
    v0, v1, v2 = v
    return (
        M[0] * v0 + M[3] * v1 + M[6] * v2,
        M[1] * v0 + M[4] * v1 + M[7] * v2,
        M[2] * v0 + M[5] * v1 + M[8] * v2,
    )


@kernel_function
def mm(A: Mat, B: Mat) -> tuple:
    """``A B`` for row-major 9-tuples."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )  # fmt: skip


@kernel_function
def symv(S: Sequence[Any], v: Vec) -> tuple:
    """``S v`` for a symmetric matrix stored as ``(xx, xy, xz, yy, yz, zz)``."""
    sxx, sxy, sxz, syy, syz, szz = S
    v0, v1, v2 = v
    return (sxx * v0 + sxy * v1 + sxz * v2, sxy * v0 + syy * v1 + syz * v2, sxz * v0 + syz * v1 + szz * v2)


@kernel_function
def sym_sandwich(Q: Mat, J: Sequence[Any]) -> tuple:
    """``Q J Q^T`` (symmetric, 6-tuple) for row-major ``Q`` and symmetric 6-tuple ``J``."""
    q0, q1, q2, q3, q4, q5, q6, q7, q8 = Q
    # rows of Q J
    r0 = symv(J, (q0, q1, q2))
    r1 = symv(J, (q3, q4, q5))
    r2 = symv(J, (q6, q7, q8))
    return (
        r0[0] * q0 + r0[1] * q1 + r0[2] * q2,
        r0[0] * q3 + r0[1] * q4 + r0[2] * q5,
        r0[0] * q6 + r0[1] * q7 + r0[2] * q8,
        r1[0] * q3 + r1[1] * q4 + r1[2] * q5,
        r1[0] * q6 + r1[1] * q7 + r1[2] * q8,
        r2[0] * q6 + r2[1] * q7 + r2[2] * q8,
    )


def float_or_object(a: Any) -> np.ndarray:
    """``a`` as a float array, or as it is when it is an object array (Drake scalars)."""
    a = np.asarray(a)
    return a if a.dtype == object else a.astype(float, copy=False)


def stack_rows(comps: Sequence[Any], B: int) -> np.ndarray:
    """Components -> one array: (k,) when every component is a float (one state), else (k, B)."""
    if all(type(c) is float for c in comps):
        return np.array(comps, dtype=float)
    if any(drake_scalar(c) for c in comps):  # one state of Drake scalars (scalar conversion)
        return np.array(comps, dtype=object)
    out = np.empty((len(comps), B))
    for j, c in enumerate(comps):
        out[j] = c
    return out


def to_batch(comps: Sequence[Any], B: int) -> np.ndarray:
    """Components (floats or (B,) rows) -> a (B, k) array (batch leading)."""
    rows = stack_rows(comps, B)
    return rows[None, :] if rows.ndim == 1 else rows.T
