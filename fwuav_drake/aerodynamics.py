"""Quasi-steady blade-element aerodynamics of one wing (``model.md`` section 4).

The wing is cut into ``N_r = 50`` span stations ``r_k = linspace(0, l, 50)`` with a plain sum of
width ``dr = l/49``. Inputs are in the wing frame; the forces come back in the wing frame [N],
moments about the wing root [N m].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .morphology import Morphology

__all__ = [
    "BladeStations", "WingLoads", "blade_stations", "blade_element_loads", "lift_drag_coefficients",
    "station_weights",
]

N_STATIONS = 50
_DEG = np.pi / 180.0
_CL_PHASE = 7.2 * _DEG
_CD_PHASE = 9.82 * _DEG


@dataclass(frozen=True, eq=False)
class BladeStations:
    """Span stations ``r`` [m] and the integration weights ``(rho/2) c dr`` and ``r (rho/2) c dr``."""

    r: np.ndarray
    weight: np.ndarray
    moment_weight: np.ndarray


def blade_stations(morph: Morphology, n: int = N_STATIONS) -> BladeStations:
    """The span stations and their quadrature weights for ``morph`` (plain sum, both ends)."""
    r = np.linspace(0.0, morph.l, n)
    dr = morph.l / (n - 1)
    w = 0.5 * morph.rho * morph.chord(r) * dr
    return BladeStations(r=r, weight=w, moment_weight=r * w)


def lift_drag_coefficients(alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``C_L, C_D`` at angle of attack ``alpha`` [rad] (fit in degrees of the reference)."""
    alpha = np.array(alpha, dtype=float)
    CL = np.empty_like(alpha)
    _coefficients_into(alpha, CL)
    return CL, alpha


def _coefficients_into(alpha: np.ndarray, CL: np.ndarray) -> None:
    """The fit of :func:`lift_drag_coefficients`, in place: ``CL <- C_L``, ``alpha <- C_D``."""
    np.multiply(alpha, 2.13, out=CL)
    CL -= _CL_PHASE
    np.sin(CL, out=CL)
    CL *= 1.58
    CL += 0.225
    alpha *= 2.04
    alpha -= _CD_PHASE
    np.cos(alpha, out=alpha)
    alpha *= -1.55
    alpha += 1.92


class WingLoads(NamedTuple):
    """Aerodynamic force ``F`` and root moment ``M`` of a wing in its own frame, each (..., 3)."""

    F: np.ndarray
    M: np.ndarray


def blade_element_loads(
    stations: BladeStations, u_root: np.ndarray, omega: np.ndarray, side_sign: np.ndarray | float
) -> WingLoads:
    """Loads of wings whose root moves with velocity ``u_root`` and rotates with ``omega``.

    ``u_root`` (..., 3): ``Q^T (R^T (xdot - v_wind) + Omega x mu)``, the root velocity in the wing
    frame; ``omega`` (..., 3): the wing's total angular velocity in the wing frame (body part plus
    ``Omega_i``); ``side_sign`` is +1 for a right wing (span along +e2) and -1 for a left wing.
    The element velocity is ``U(r) = P u_root + sign r omega x e2`` with ``P = I - e2 e2^T``.
    """
    sgn = np.asarray(side_sign, dtype=float)
    u_root, omega = np.asarray(u_root, dtype=float), np.asarray(omega, dtype=float)
    Fx, Fz, Mx, Mz = _loads(
        sgn[..., None] * stations.r, station_weights(stations), sgn,
        u_root[..., 0], u_root[..., 2], omega[..., 0], omega[..., 2],
    )  # fmt: skip
    zero = np.zeros(np.shape(Fx))
    return WingLoads(np.stack(np.broadcast_arrays(Fx, zero, Fz), -1), np.stack(np.broadcast_arrays(Mx, zero, Mz), -1))


def station_weights(stations: BladeStations) -> np.ndarray:
    """The (N_r, 2) matrix ``[weight, moment_weight]``: one product gives a force and a moment."""
    return np.stack([stations.weight, stations.moment_weight], -1)


def _loads(r_signed, WM, sgn, u0, u2, w0, w2) -> tuple:
    """Blade-element sums for wings stacked on the leading axes of ``u0 .. w2`` (shape S).

    ``r_signed`` = ``side_sign r`` broadcastable to ``S + (N_r,)``; ``WM`` from
    :func:`station_weights`; ``sgn`` broadcastable to ``S``. Returns ``(F_x, F_z, M_x, M_z)``
    in the wing frame, each of shape S (``F_y = M_y = 0``). In-place arithmetic: every
    temporary is one (S, N_r) buffer, reused (callers keep S small enough for the cache).
    """
    # U has no e2 component: omega x e2 = (-omega_3, 0, omega_1), so
    # U1 = u_1 - sign r omega_3 and U3 = u_3 + sign r omega_1.
    U1 = np.multiply(w2[..., None], r_signed)
    np.subtract(u0[..., None], U1, out=U1)
    U3 = np.multiply(w0[..., None], r_signed)
    U3 += u2[..., None]
    a1 = np.abs(U1)
    a3 = np.abs(U3)
    speed = np.multiply(a1, a1)
    CL = np.multiply(a3, a3)
    speed += CL
    np.sqrt(speed, out=speed)
    # acos(|U1|/|U|) written as atan2 (exact at |U| = 0, where it gives 0)
    CD = np.arctan2(a3, a1)
    _coefficients_into(CD, CL)  # CL <- C_L(alpha), CD <- C_D(alpha)
    np.multiply(U1, U3, out=a1)
    np.sign(a1, out=a1)
    CL *= a1  # signed lift coefficient
    CL *= speed  # |U| C_L sign(U1 U3)
    CD *= speed  # |U| C_D
    np.multiply(CL, U3, out=a1)
    np.multiply(CD, U1, out=a3)
    a1 -= a3  # g_x = |U| (lift U3 - C_D U1)
    U1 *= CL
    U3 *= CD
    U1 += U3  # -g_z = |U| (lift U1 + C_D U3)
    Gx = a1 @ WM
    Gz = U1 @ WM
    return Gx[..., 0], -Gz[..., 0], -(sgn * Gz[..., 1]), -(sgn * Gx[..., 1])
