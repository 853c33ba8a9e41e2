"""Quasi-steady blade-element aerodynamics of one wing (``model.md`` section 4).

The wing is cut into ``N_r = 50`` span stations ``r_k = linspace(0, l, 50)`` with a plain sum of
width ``dr = l/49``. Inputs are in the wing frame; the forces come back in the wing frame [N],
moments about the wing root [N m].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._fast_ops import array_cos, array_sin
from .morphology import Morphology

__all__ = [
    "BladeStations", "WingLoads", "blade_stations", "blade_element_loads", "lift_drag_coefficients",
    "station_weights", "load_signs", "blade_element_sums",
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
    CD = np.array(alpha, dtype=float)
    CL = np.empty_like(CD)
    _coefficients_into(CD, CL)
    return CL, CD


def _coefficients_into(alpha: np.ndarray, CL: np.ndarray) -> None:
    """The fit of :func:`lift_drag_coefficients` in place: ``CL <- C_L``, ``alpha <- C_D``."""
    np.multiply(alpha, 2.13, out=CL)
    CL -= _CL_PHASE
    array_sin(CL, out=CL)
    CL *= 1.58
    CL += 0.225
    alpha *= 2.04
    alpha -= _CD_PHASE
    array_cos(alpha, out=alpha)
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
    u_root, omega = np.asarray(u_root, dtype=float), np.asarray(omega, dtype=float)
    S = np.broadcast_shapes(u_root.shape[:-1], omega.shape[:-1], np.shape(side_sign))
    sgn = np.broadcast_to(np.asarray(side_sign, dtype=float), S)
    L = blade_element_sums(sgn[..., None] * stations.r, station_weights(stations), load_signs(sgn),
               np.broadcast_to(u_root[..., 0], S), np.broadcast_to(u_root[..., 2], S),
               np.broadcast_to(omega[..., 0], S), np.broadcast_to(omega[..., 2], S))  # fmt: skip
    L = np.moveaxis(L, -1, 1)  # (component pair, (force, moment)) + S
    zero = np.zeros(S)
    return WingLoads(np.stack([L[0, 0], zero, L[1, 0]], -1), np.stack([L[1, 1], zero, L[0, 1]], -1))


def station_weights(stations: BladeStations) -> np.ndarray:
    """The (N_r, 2) matrix ``[weight, moment_weight]``: one product gives a force and a moment."""
    return np.stack([stations.weight, stations.moment_weight], -1)


def load_signs(sgn: np.ndarray) -> np.ndarray:
    """Signs (2,) + shape(sgn) + (2,) that turn the station sums of :func:`blade_element_sums` into
    ``[[F_x, M_z], [F_z, M_x]]`` for wings of side signs ``sgn``."""
    sgn = np.asarray(sgn, dtype=float)
    one = np.ones_like(sgn)
    return np.stack([np.stack([one, -sgn], -1), np.stack([-one, -sgn], -1)])


def blade_element_sums(r_signed, WM, signs, u0, u2, w0, w2, work: tuple | None = None) -> np.ndarray:
    """Blade-element loads of wings stacked on the leading axes S of ``u0 .. w2``.

    ``u0, u2`` are the root velocity's e1 and e3 components and ``w0, w2`` the angular
    velocity's (wing frame, shape S); the element velocity is ``U1 = u0 - side_sign r w2``,
    ``U3 = u2 + side_sign r w0`` (U has no e2 component: ``omega x e2 = (-omega_3, 0, omega_1)``).
    ``r_signed = side_sign r`` broadcastable to ``S + (N_r,)`` (stations last: the span is smooth,
    which keeps the branches of libm's ``sin``/``cos`` predictable); ``WM`` from
    :func:`station_weights`; ``signs`` from :func:`load_signs`, broadcastable to ``(2,) + S + (2,)``;
    ``work``: optional scratch, 7 arrays of shape ``S + (N_r,)`` and one of ``(2,) + S + (N_r,)``
    (no allocation then: large temporaries cost page faults).

    Returns ``L`` of shape ``(2,) + S + (2,)``: ``L[0] = (F_x, M_z)``, ``L[1] = (F_z, M_x)``,
    forces [N] and root moments [N m] in the wing frame (``F_y = M_y = 0``).
    """
    if work is None:
        shape = np.broadcast_shapes(np.shape(u0), np.shape(w2)) + (np.shape(r_signed)[-1],)
        work = tuple(np.empty(shape) for _ in range(7)) + (np.empty((2,) + shape),)
    U1, U3, a1, a3, speed, CL, CD, G = work
    np.multiply(w2[..., None], r_signed, out=U1)
    np.subtract(u0[..., None], U1, out=U1)
    np.multiply(w0[..., None], r_signed, out=U3)
    U3 += u2[..., None]
    np.abs(U1, out=a1)
    np.abs(U3, out=a3)
    np.multiply(a1, a1, out=speed)
    np.multiply(a3, a3, out=CL)
    speed += CL
    np.sqrt(speed, out=speed)
    # acos(|U1|/|U|) written as atan2 (exact at |U| = 0, where it gives 0)
    np.arctan2(a3, a1, out=CD)
    _coefficients_into(CD, CL)  # CL <- C_L(alpha), CD <- C_D(alpha)
    np.multiply(U1, U3, out=a1)
    np.sign(a1, out=a1)
    CL *= a1  # signed lift coefficient C_L sign(U1 U3)
    CL *= speed  # |U| times both
    CD *= speed
    np.multiply(CL, U3, out=G[0])
    np.multiply(CD, U1, out=a3)
    G[0] -= a3  # g_x = |U| (lift U3 - C_D U1)
    U1 *= CL
    U3 *= CD
    np.add(U1, U3, out=G[1])  # -g_z = |U| (lift U1 + C_D U3)
    L = G @ WM  # sums over the stations
    L *= signs
    return L
