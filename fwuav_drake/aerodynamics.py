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

__all__ = ["BladeStations", "WingLoads", "blade_stations", "blade_element_loads", "lift_drag_coefficients"]

N_STATIONS = 50
_DEG = np.pi / 180.0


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
    CL = 0.225 + 1.58 * np.sin(2.13 * alpha - 7.2 * _DEG)
    CD = 1.92 - 1.55 * np.cos(2.04 * alpha - 9.82 * _DEG)
    return CL, CD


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
    sgn = np.asarray(side_sign, dtype=float)[..., None]
    r = stations.r
    # U has no e2 component: omega x e2 = (-omega_3, 0, omega_1).
    U1 = u_root[..., 0:1] - sgn * omega[..., 2:3] * r
    U3 = u_root[..., 2:3] + sgn * omega[..., 0:1] * r
    speed = np.sqrt(U1 * U1 + U3 * U3)
    # acos(|U1|/|U|) written as atan2 (exact at |U| = 0, where it gives 0)
    alpha = np.arctan2(np.abs(U3), np.abs(U1))
    CL, CD = lift_drag_coefficients(alpha)
    lift = CL * np.sign(U1 * U3)
    gx = speed * (lift * U3 - CD * U1)
    gz = speed * (-lift * U1 - CD * U3)
    Fx = gx @ stations.weight
    Fz = gz @ stations.weight
    Mx = gz @ stations.moment_weight
    Mz = -(gx @ stations.moment_weight)
    zero = np.zeros_like(Fx)
    s = sgn[..., 0]
    return WingLoads(np.stack([Fx, zero, Fz], -1), s[..., None] * np.stack([Mx, zero, Mz], -1))
