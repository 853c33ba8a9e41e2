"""Quasi-steady blade-element aerodynamics of one wing (``model.md`` section 4).

The wing is cut into ``N_r = 50`` span stations ``r_k = linspace(0, l, 50)`` with a plain sum of
width ``dr = l/49``. Inputs are in the wing frame; the forces come back in the wing frame [N],
moments about the wing root [N m].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._fast_ops import atan2, kernel_function, sign, span_cos, span_sin, sqrt
from .morphology import Morphology

__all__ = [
    "BladeStations", "WingLoads", "blade_stations", "blade_element_loads", "lift_drag_coefficients",
    "station_weights", "load_signs", "blade_element_sums", "blade_element_integrands", "lift_drag_components",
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
    CL, CD = lift_drag_components(np.array(alpha, dtype=float))
    return np.asarray(CL, dtype=float), np.asarray(CD, dtype=float)


@kernel_function
def lift_drag_components(alpha):
    """The fit of :func:`lift_drag_coefficients` on components (floats or arrays)."""
    CL = span_sin(alpha * 2.13 - _CL_PHASE) * 1.58 + 0.225
    CD = span_cos(alpha * 2.04 - _CD_PHASE) * -1.55 + 1.92
    return CL, CD


@kernel_function
def blade_element_integrands(r_signed, u0, u2, w0, w2):
    """The station integrands ``(g_x, -g_z)`` of one span station (or arrays of them).

    ``u0, u2`` are the root velocity's e1 and e3 components and ``w0, w2`` the angular
    velocity's (wing frame); ``r_signed = side_sign r``. The element velocity is
    ``U1 = u0 - side_sign r w2``, ``U3 = u2 + side_sign r w0`` (U has no e2 component:
    ``omega x e2 = (-omega_3, 0, omega_1)``); ``g = |U| (C_L sign(U1 U3) (U3, -U1) - C_D (U1, U3))``
    with the angle of attack ``acos(|U1|/|U|)`` written as ``atan2(|U3|, |U1|)`` (exact at
    ``|U| = 0``, where it gives 0).
    """
    U1 = u0 - w2 * r_signed
    U3 = w0 * r_signed + u2
    a1 = abs(U1)
    a3 = abs(U3)
    speed = sqrt(a1 * a1 + a3 * a3)
    CL, CD = lift_drag_components(atan2(a3, a1))
    CL = CL * sign(U1 * U3) * speed  # signed lift coefficient C_L sign(U1 U3), times |U|
    CD = CD * speed
    return CL * U3 - CD * U1, U1 * CL + U3 * CD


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


def blade_element_sums(r_signed, WM, signs, u0, u2, w0, w2) -> np.ndarray:
    """Blade-element loads of wings stacked on the leading axes S of ``u0 .. w2`` (NumPy).

    ``u0 .. w2`` as in :func:`blade_element_integrands` (wing frame, shape S);
    ``r_signed = side_sign r`` broadcastable to ``S + (N_r,)`` (stations last: the span is smooth,
    which keeps the branches of libm's ``sin``/``cos`` predictable); ``WM`` from
    :func:`station_weights`; ``signs`` from :func:`load_signs`, broadcastable to ``(2,) + S + (2,)``.

    Returns ``L`` of shape ``(2,) + S + (2,)``: ``L[0] = (F_x, M_z)``, ``L[1] = (F_z, M_x)``,
    forces [N] and root moments [N m] in the wing frame (``F_y = M_y = 0``).
    """
    gx, gz = blade_element_integrands(r_signed, u0[..., None], u2[..., None], w0[..., None], w2[..., None])
    G = np.empty((2,) + gx.shape, dtype=object if gx.dtype == object or gz.dtype == object else float)
    G[0] = gx
    G[1] = gz
    L = G @ WM  # sums over the stations
    L *= signs
    return L
