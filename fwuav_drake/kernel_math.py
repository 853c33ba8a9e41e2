"""``sin``, ``cos``, ``atan2``, ``asin`` and ``tanh`` for the compiled backend, written without
branches or calls.

libm's functions are opaque calls that LLVM cannot vectorise, and the blade elements (three
transcendentals at each of the 100 span stations of a state) would then cost about 3 µs per
state. These are the Cephes double-precision algorithms (S. L. Moshier, Cephes Math Library:
``sin.c``, ``atan.c``, ``asin.c``, ``tanh.c``, ``exp.c``) with their coefficients, written as
arithmetic and selects so that the loops over a chunk's states vectorise: within 2 ulp of libm
(``tests/test_compiled_kernel.py``). They are the compiled backend's forms of
``_fast_ops.sin``/``cos``/``atan2``/``asin``/``tanh``, as SLEEF's are NumPy's; the blade elements'
``span_sin``/``span_cos`` are :func:`halfperiod_sin`/:func:`halfperiod_cos` (reduced by multiples
of pi, one polynomial of the sine series instead of Cephes' two: ~20 % of a right-hand side). Non-finite input
gives NaN (``sin(inf)``), as ``_fast_ops.sin_any`` wants; ``asin`` of ``|x| > 1`` is NaN in
compiled code (Python's ``math.sqrt`` raises there).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["vector_sin", "vector_cos", "halfperiod_sin", "halfperiod_cos", "vector_atan2", "vector_asin", "vector_tanh"]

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


# pi in three parts (the pi/4 parts times 4, exact), and the Taylor coefficients of sin z / z - 1 in z^2:
# on |z| <= pi/2 the series to z^21 is exact to 1.2e-18 (its next term)
_PI1, _PI2, _PI3 = 4.0 * _DP1, 4.0 * _DP2, 4.0 * _DP3
_INV_PI = 1.0 / math.pi
_SIN_SERIES = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(10, 0, -1))  # z^21 .. z^3


def _sin_halfturn(z):
    """``sin z`` for ``|z| <= pi/2`` (one polynomial)."""
    zz = z * z
    p = _SIN_SERIES[0]
    for c in _SIN_SERIES[1:]:
        p = p * zz + c
    return z + z * (zz * p)


def halfperiod_sin(x):
    """``sin x`` reduced by the nearest multiple ``q pi``: ``(-1)^q sin(x - q pi)``, one polynomial
    (:func:`vector_sin` evaluates two and picks by octant); for the blade elements' station loop."""
    q = np.floor(x * _INV_PI + 0.5)
    s = _sin_halfturn(((x - q * _PI1) - q * _PI2) - q * _PI3)
    return -s if q - 2.0 * np.floor(0.5 * q) != 0.0 else s


def halfperiod_cos(x):
    """``cos x = -(-1)^q sin(x - (q + 1/2) pi)`` with ``q = floor(x / pi)``, one polynomial."""
    q = np.floor(x * _INV_PI)
    h = q + 0.5
    s = _sin_halfturn(((x - h * _PI1) - h * _PI2) - h * _PI3)
    return s if q - 2.0 * np.floor(0.5 * q) != 0.0 else -s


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


_ASIN_P = (4.253011369004428248960e-3, -6.019598008014123785661e-1, 5.444622390564711410273e0,
           -1.626247967210700244449e1, 1.956261983317594739197e1, -8.198089802484824371615e0)  # fmt: skip
_ASIN_Q = (-1.474091372988853791896e1, 7.049610280856842141659e1, -1.471791292232726029859e2,
           1.395105614657485689735e2, -4.918853881490881290097e1)  # fmt: skip
_ASIN_R = (2.967721961301243206100e-3, -5.634242780008963776856e-1, 6.968710824104713396794e0,
           -2.556901049652824852289e1, 2.853665548261061424989e1)  # fmt: skip
_ASIN_S = (-2.194779531642920639778e1, 1.470656354026814941758e2, -3.838770957603691357202e2,
           3.424398657913078477438e2)  # fmt: skip
_PIO4 = 7.85398163397448309616e-1


def vector_asin(x):
    a = abs(x)
    # |x| > 0.625: pi/2 - sqrt(2z) (1 + z R(z)/S(z)) with z = 1 - |x| (NaN beyond 1)
    z = 1.0 - a
    p = z * ((((_ASIN_R[0] * z + _ASIN_R[1]) * z + _ASIN_R[2]) * z + _ASIN_R[3]) * z + _ASIN_R[4]) / (
        (((z + _ASIN_S[0]) * z + _ASIN_S[1]) * z + _ASIN_S[2]) * z + _ASIN_S[3])
    r = math.sqrt(z + z)
    big = ((_PIO4 - r) - (r * p - _MOREBITS)) + _PIO4
    # else |x| + |x| z P(z)/Q(z) with z = x^2
    z = a * a
    p = (((((_ASIN_P[0] * z + _ASIN_P[1]) * z + _ASIN_P[2]) * z + _ASIN_P[3]) * z + _ASIN_P[4]) * z + _ASIN_P[5]) / (
        ((((z + _ASIN_Q[0]) * z + _ASIN_Q[1]) * z + _ASIN_Q[2]) * z + _ASIN_Q[3]) * z + _ASIN_Q[4])
    small = a * (z * p) + a
    return math.copysign(big if a > 0.625 else small, x)


_TANH_P = (-9.64399179425052238628e-1, -9.92877231001918586564e1, -1.61468768441708447952e3)
_TANH_Q = (1.12811678491632931402e2, 2.23548839060100448583e3, 4.84406305325125486048e3)
_EXP_P = (1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1)
_EXP_Q = (3.00198505138664455042e-6, 2.52448340349684104192e-3, 2.27265548208155028766e-1, 2.00000000000000000009e0)
_LN2_HI, _LN2_LO = 6.93145751953125e-1, 1.42860682030941723212e-6
_LOG2E = 1.4426950408889634073599


def _exp_below_64_ln2(y):
    """``exp(y)`` for ``0 <= y < 63.5 ln 2`` (Cephes ``exp.c``; the power of two as a product of
    exact factors instead of ``ldexp``)."""
    n = np.floor(_LOG2E * y + 0.5)
    g = (y - n * _LN2_HI) - n * _LN2_LO
    gg = g * g
    px = g * ((_EXP_P[0] * gg + _EXP_P[1]) * gg + _EXP_P[2])
    e = 1.0 + 2.0 * (px / ((((_EXP_Q[0] * gg + _EXP_Q[1]) * gg + _EXP_Q[2]) * gg + _EXP_Q[3]) - px))
    for factor in (2.0, 4.0, 16.0, 256.0, 65536.0, 4294967296.0):  # n's six bits
        half = np.floor(0.5 * n)
        e = e * factor if n - 2.0 * half > 0.0 else e
        n = half
    return e


def vector_tanh(x):
    a = min(abs(x), 20.0)  # tanh(20) is 1 in double precision
    # |x| >= 0.625: 1 - 2 / (exp(2|x|) + 1)
    big = 1.0 - 2.0 / (_exp_below_64_ln2(a + a) + 1.0)
    # else x + x z P(z)/Q(z) with z = x^2
    z = x * x
    small = x * z * (((_TANH_P[0] * z + _TANH_P[1]) * z + _TANH_P[2]) / (((z + _TANH_Q[0]) * z + _TANH_Q[1]) * z
                                                                        + _TANH_Q[2])) + x
    r = math.copysign(big, x) if a >= 0.625 else small
    return r if (x == x and x != 0.0) else x  # NaN in, NaN out; tanh(-0) = -0
