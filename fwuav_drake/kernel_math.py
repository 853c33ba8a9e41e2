"""``sin``, ``cos`` and ``atan2`` for the compiled backend, written without branches or calls.

libm's functions are opaque calls that LLVM cannot vectorise, and the blade elements (three
transcendentals at each of the 100 span stations of a state) would then cost about 3 µs per
state. These are the Cephes double-precision algorithms (S. L. Moshier, Cephes Math Library:
``sin.c``, ``atan.c``) with their coefficients, written as arithmetic and selects so that the
station loop vectorises: within 2 ulp of libm (``tests/test_compiled_kernel.py``). They are
the compiled backend's forms of ``_fast_ops.sin``/``cos``/``atan2``, as SLEEF's are NumPy's.
Non-finite input gives NaN (``sin(inf)``), as ``_fast_ops.sin_any`` wants.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["vector_sin", "vector_cos", "vector_atan2"]

_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)  # fmt: skip
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)  # fmt: skip
# pi/4 in three parts (Cody-Waite reduction)
_DP1, _DP2, _DP3 = 7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15
_FOUR_OVER_PI = 4.0 / math.pi
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)  # fmt: skip
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)  # fmt: skip
_MOREBITS = 6.123233995736765886130e-17  # pi/4 - float(pi/4), doubled


def _octant(ax):
    """``|x|`` reduced to ``z`` in [-pi/4, pi/4] and the even octant ``j`` (0, 2, 4 or 6) it came from,
    with the sine and cosine polynomials of ``z``."""
    y = np.floor(ax * _FOUR_OVER_PI)
    y = y + (y - 2.0 * np.floor(y * 0.5))  # round up to even
    j = y - 8.0 * np.floor(y * 0.125)
    z = ((ax - y * _DP1) - y * _DP2) - y * _DP3
    zz = z * z
    s = z + z * zz * (((((_SIN[0] * zz + _SIN[1]) * zz + _SIN[2]) * zz + _SIN[3]) * zz + _SIN[4]) * zz + _SIN[5])
    c = 1.0 - 0.5 * zz + zz * zz * (((((_COS[0] * zz + _COS[1]) * zz + _COS[2]) * zz + _COS[3]) * zz + _COS[4]) * zz
                                    + _COS[5])
    return j, s, c


def vector_sin(x):
    j, s, c = _octant(abs(x))
    r = s if j == 0.0 else (c if j == 2.0 else (-s if j == 4.0 else -c))
    return -r if x < 0.0 else r


def vector_cos(x):
    j, s, c = _octant(abs(x))
    return c if j == 0.0 else (-s if j == 2.0 else (-c if j == 4.0 else s))


def vector_atan2(y, x):
    ax, ay = abs(x), abs(y)
    lo, hi = min(ax, ay), max(ax, ay)
    # atan(lo/hi) with lo/hi in [0, 1]; above 0.66 as pi/4 + atan(u), u = (lo - hi)/(lo + hi): one division
    big = lo > 0.66 * hi
    den = lo + hi if big else hi
    u = (lo - hi if big else lo) / (den if den > 0.0 else 1.0)  # 0 at the origin, as atan2(0, 0)
    uu = u * u
    p = (((_ATAN_P[0] * uu + _ATAN_P[1]) * uu + _ATAN_P[2]) * uu + _ATAN_P[3]) * uu + _ATAN_P[4]
    q = ((((uu + _ATAN_Q[0]) * uu + _ATAN_Q[1]) * uu + _ATAN_Q[2]) * uu + _ATAN_Q[3]) * uu + _ATAN_Q[4]
    a = u * (uu * p / q) + u
    a = (0.25 * math.pi + a) + 0.5 * _MOREBITS if big else a
    a = 0.5 * math.pi - a if ay > ax else a
    a = math.pi - a if x < 0.0 else a
    a = a if (x == x and y == y) else x + y  # NaN in, NaN out
    return math.copysign(a, y)
