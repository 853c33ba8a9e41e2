"""Prescribed wing and abdomen kinematics (``model.md`` section 3) and the control deviations
(section 8), with analytic first and second time derivatives.

Every parameter may be a float or an array broadcastable to the batch shape, so parameters can
differ per batch element and per evaluation time. Angles in rad, frequency in Hz, time in s.
Wing angular rates use the frozen-parameter formulas: a time-varying deviation ``Delta(t)`` enters
the angles, but its ``dDelta/dt`` terms are dropped from the rates, as in the reference.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import numpy as np

from .so3 import rot_x, rot_y, rot_z

__all__ = [
    "WingKinematics",
    "WingMotion",
    "AbdomenMotion",
    "DEVIATION_CHANNELS",
    "wing_angles",
    "wing_motion",
    "abdomen_motion",
]

#: The six control deviations of ``decisions.md`` (``Delta`` order).
DEVIATION_CHANNELS = (
    "d_phi_m_sym",
    "d_theta_0_sym",
    "d_phi_m_asym",
    "d_phi_0_sym",
    "d_theta_0_asym",
    "d_psi_m_asym",
)

_FIELDS = (
    "f", "beta", "phi_m", "phi_K", "phi_0", "theta_m", "theta_C", "theta_0", "theta_a",
    "psi_m", "psi_a", "psi_0", "psi_N", "theta_A_m", "theta_A_0", "theta_A_a",
)  # fmt: skip


@dataclass(frozen=True)
class WingKinematics:
    """Berman-Wang wing kinematics shared by both wings, plus the abdomen oscillation.

    ``phi(t) = phi_m/asin(phi_K) asin(phi_K cos(w t)) + phi_0``,
    ``theta(t) = theta_m/tanh(theta_C) tanh(theta_C sin(w t + theta_a)) + theta_0``,
    ``psi(t) = psi_m cos(psi_N w t + psi_a) + psi_0`` and
    ``theta_A(t) = theta_A_m cos(w t + theta_A_a) + theta_A_0``, with ``w = 2 pi f``.
    """

    f: Any
    beta: Any
    phi_m: Any
    phi_K: Any
    phi_0: Any
    theta_m: Any
    theta_C: Any
    theta_0: Any
    theta_a: Any
    psi_m: Any
    psi_a: Any
    psi_0: Any
    psi_N: Any = 2
    theta_A_m: Any = 0.0
    theta_A_0: Any = 0.0
    theta_A_a: Any = 0.0

    def __post_init__(self) -> None:
        for name in _FIELDS:
            v = getattr(self, name)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"wing kinematics parameter {name} is not finite: {v!r}")
        if np.any(np.asarray(self.phi_K) <= 0) or np.any(np.asarray(self.phi_K) >= 1):
            raise ValueError(
                f"wing kinematics parameter phi_K must lie in (0, 1), got {self.phi_K!r} "
                "(at phi_K = 1 the flapping rate is 0/0 at the stroke ends)"
            )
        if np.any(np.asarray(self.theta_C) <= 0):
            raise ValueError(f"wing kinematics parameter theta_C must be positive, got {self.theta_C!r}")
        if np.any(np.asarray(self.f) <= 0):
            raise ValueError(f"flapping frequency f must be positive, got {self.f!r}")

    @property
    def period(self) -> float:
        """Flapping period ``T = 1/f`` [s] (requires a scalar ``f``)."""
        return 1.0 / float(self.f)

    def replace(self, **changes: Any) -> "WingKinematics":
        """A copy with some parameters changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """JSON-ready mapping of scalar parameters."""
        return {k: float(getattr(self, k)) for k in _FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "WingKinematics":
        """Read the reference JSON field names; unknown fields (labels, limits) are ignored."""
        missing = [k for k in _FIELDS[:12] if k not in data]
        if missing:
            raise ValueError(f"wing kinematics is missing parameters: {', '.join(missing)}")
        return cls(**{k: float(data[k]) for k in _FIELDS if k in data})

    def deviated(self, delta: np.ndarray | None) -> tuple["WingKinematics", "WingKinematics"]:
        """Right- and left-wing parameters after the six deviations ``delta`` (..., 6) [rad].

        Mapping of ``model.md`` section 8: ``phi_m += D1 +- D3``, ``theta_0 += D2 +- D5``,
        ``phi_0 += D4`` and ``psi_m += +-D6`` (+ right, - left).
        """
        if delta is None:
            return self, self
        d = np.asarray(delta, dtype=float)
        if d.shape[-1:] != (6,):
            raise ValueError(f"wing deviation must have 6 channels in its last axis, got shape {d.shape}")
        d1, d2, d3, d4, d5, d6 = (d[..., k] for k in range(6))
        right = dataclasses.replace(
            self, phi_m=self.phi_m + d1 + d3, theta_0=self.theta_0 + d2 + d5,
            phi_0=self.phi_0 + d4, psi_m=self.psi_m + d6,
        )  # fmt: skip
        left = dataclasses.replace(
            self, phi_m=self.phi_m + d1 - d3, theta_0=self.theta_0 + d2 - d5,
            phi_0=self.phi_0 + d4, psi_m=self.psi_m - d6,
        )  # fmt: skip
        return right, left


class WingAngles(NamedTuple):
    """Euler angles ``E = (phi, theta, psi)`` and their first two derivatives, each (..., 3)."""

    E: np.ndarray
    E_dot: np.ndarray
    E_ddot: np.ndarray


def wing_angles(k: WingKinematics, t: np.ndarray) -> WingAngles:
    """Flapping, pitch and deviation angles and their analytic derivatives at time ``t`` [s]."""
    t = np.asarray(t, dtype=float)
    w = 2.0 * np.pi * np.asarray(k.f, dtype=float)
    # flapping
    c, s = np.cos(w * t), np.sin(w * t)
    K = np.asarray(k.phi_K, dtype=float)
    A = k.phi_m / np.arcsin(K)
    D = 1.0 - K * K * c * c
    sqD = np.sqrt(D)
    phi = A * np.arcsin(K * c) + k.phi_0
    phi_d = -A * K * w * s / sqD
    phi_dd = -A * K * w * w * c * (1.0 - K * K) / (D * sqD)
    # pitch
    ph = w * t + k.theta_a
    C = np.asarray(k.theta_C, dtype=float)
    Bt = k.theta_m / np.tanh(C)
    sp, cp = np.sin(ph), np.cos(ph)
    th = np.tanh(C * sp)
    sech2 = 1.0 - th * th
    theta = Bt * th + k.theta_0
    theta_d = Bt * C * w * cp * sech2
    theta_dd = Bt * C * w * w * sech2 * (-sp - 2.0 * C * cp * cp * th)
    # deviation
    pn = k.psi_N * w
    pa = pn * t + k.psi_a
    psi = k.psi_m * np.cos(pa) + k.psi_0
    psi_d = -k.psi_m * pn * np.sin(pa)
    psi_dd = -k.psi_m * pn * pn * np.cos(pa)
    stack = lambda *a: np.stack(np.broadcast_arrays(*a), -1)  # noqa: E731
    return WingAngles(stack(phi, theta, psi), stack(phi_d, theta_d, psi_d), stack(phi_dd, theta_dd, psi_dd))


class WingMotion(NamedTuple):
    """Attitudes ``Q`` (..., 3, 3) of a wing relative to the body, its angular velocity ``W`` and
    acceleration ``W_dot`` (..., 3) in its own frame, and its Euler angles."""

    Q: np.ndarray
    W: np.ndarray
    W_dot: np.ndarray
    angles: WingAngles


def wing_motion(k: WingKinematics, t: np.ndarray, side: str) -> WingMotion:
    """Attitude, angular velocity and acceleration of the ``"right"`` or ``"left"`` wing.

    ``Q_R = exp(beta e2^) exp(phi e1^) exp(-psi e3^) exp(theta e2^)``; the left wing mirrors the
    flapping and deviation signs. ``W = T(theta, psi) E_dot`` with ``T`` of ``model.md`` section 3.
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    ang = wing_angles(k, t)
    phi, theta, psi = ang.E[..., 0], ang.E[..., 1], ang.E[..., 2]
    sgn = 1.0 if side == "right" else -1.0
    Q = rot_y(np.broadcast_to(k.beta, phi.shape)) @ rot_x(sgn * phi) @ rot_z(-sgn * psi) @ rot_y(theta)
    ct, st, cs, ss = np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    pd, td, sd = ang.E_dot[..., 0], ang.E_dot[..., 1], ang.E_dot[..., 2]
    pdd, tdd, sdd = ang.E_ddot[..., 0], ang.E_ddot[..., 1], ang.E_ddot[..., 2]
    # Right-wing T applied to E_dot and E_ddot, with the dT/dtheta and dT/dpsi terms.
    W = np.stack([cs * ct * pd + st * sd, ss * pd + td, cs * st * pd - ct * sd], -1)
    W_dot = np.stack(
        [
            cs * ct * pdd + st * sdd + (-cs * st * pd + ct * sd) * td - ss * ct * pd * sd,
            ss * pdd + tdd + cs * pd * sd,
            cs * st * pdd - ct * sdd + (cs * ct * pd + st * sd) * td - ss * st * pd * sd,
        ],
        -1,
    )
    if side == "left":  # T_L is T_R with its first and third rows negated
        flip = np.array([-1.0, 1.0, -1.0])
        W, W_dot = W * flip, W_dot * flip
    return WingMotion(Q, W, W_dot, ang)


class AbdomenMotion(NamedTuple):
    """Abdomen pitch ``theta_A`` and its attitude, angular velocity and acceleration."""

    theta: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    W_dot: np.ndarray


def abdomen_motion(k: WingKinematics, t: np.ndarray, *, fixed: bool = False) -> AbdomenMotion:
    """Abdomen pitching in the body x-z plane: ``Q_A = exp(theta_A e2^)``, ``W_A = theta_A' e2``.

    ``fixed=True`` is the case ``theta_A_m = 0`` (held at ``theta_A_0``).
    """
    t = np.asarray(t, dtype=float)
    w = 2.0 * np.pi * np.asarray(k.f, dtype=float)
    amp = 0.0 if fixed else k.theta_A_m
    ph = w * t + k.theta_A_a
    theta = np.asarray(amp * np.cos(ph) + k.theta_A_0, dtype=float)
    theta_d = -amp * w * np.sin(ph)
    theta_dd = -amp * w * w * np.cos(ph)
    theta, theta_d, theta_dd = np.broadcast_arrays(theta, theta_d, theta_dd)
    z = np.zeros_like(theta)
    return AbdomenMotion(
        theta, rot_y(theta), np.stack([z, theta_d, z], -1), np.stack([z, theta_dd, z], -1)
    )
