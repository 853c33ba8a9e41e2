"""Prescribed wing and abdomen kinematics (``model.md`` section 3) and the control deviations
(section 8), with analytic first and second time derivatives.

Every parameter may be a float or an array broadcastable to the batch shape, so parameters can
differ per batch element and per evaluation time. Angles in rad, frequency in Hz, time in s.
Wing angular rates use the frozen-parameter formulas: a time-varying deviation ``Delta(t)`` enters
the angles, but its ``dDelta/dt`` terms are dropped from the rates, as in the reference.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import numpy as np

from ._fast_ops import asin, cos, kernel_function, sin, sqrt, tanh

__all__ = [
    "WingKinematics",
    "WingMotion",
    "AbdomenMotion",
    "DEVIATION_CHANNELS",
    "KINEMATICS_PARAMETERS",
    "deviated_wing_parameters",
    "StrokeShapes",
    "stroke_shapes",
    "wing_side_components",
    "abdomen_components",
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

#: The parameters of :class:`WingKinematics`, in order.
KINEMATICS_PARAMETERS = (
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
        for name in KINEMATICS_PARAMETERS:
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
        return {k: float(getattr(self, k)) for k in KINEMATICS_PARAMETERS}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "WingKinematics":
        """Read the reference JSON field names; unknown fields (labels, limits) are ignored."""
        missing = [k for k in KINEMATICS_PARAMETERS[:12] if k not in data]
        if missing:
            raise ValueError(f"wing kinematics is missing parameters: {', '.join(missing)}")
        return cls(**{k: float(data[k]) for k in KINEMATICS_PARAMETERS if k in data})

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
        sides = deviated_wing_parameters(self.phi_m, self.phi_0, self.theta_0, self.psi_m, [d[..., k] for k in range(6)])
        return tuple(
            dataclasses.replace(self, phi_m=phi_m, phi_0=phi_0, theta_0=theta_0, psi_m=psi_m)
            for phi_m, phi_0, theta_0, psi_m in sides
        )


@kernel_function
def deviated_wing_parameters(phi_m, phi_0, theta_0, psi_m, delta) -> tuple[tuple, tuple]:
    """The one home of the deviation mapping of ``model.md`` section 8, on components.

    ``delta`` holds the six deviations ``D1..D6`` [rad] (floats or arrays); returns the right- and
    left-wing ``(phi_m, phi_0, theta_0, psi_m)``: ``phi_m + D1 +- D3``, ``phi_0 + D4``,
    ``theta_0 + D2 +- D5``, ``psi_m +- D6`` (+ right, - left).
    """
    d1, d2, d3, d4, d5, d6 = delta
    right = (phi_m + d1 + d3, phi_0 + d4, theta_0 + d2 + d5, psi_m + d6)
    left = (phi_m + d1 - d3, phi_0 + d4, theta_0 + d2 - d5, psi_m - d6)
    return right, left


class WingAngles(NamedTuple):
    """Euler angles ``E = (phi, theta, psi)`` and their first two derivatives, each (..., 3)."""

    E: np.ndarray
    E_dot: np.ndarray
    E_ddot: np.ndarray


# --------------------------------------------------------------------------- component core
# Written once on components (floats for one state, arrays for batches; see ``_fast_ops``) and
# shared by the public functions below and by the right-hand side in ``dynamics``.


class StrokeShapes(NamedTuple):
    """The parts of the wing angles shared by both wings at one time (deviations excluded)."""

    inv_asin_K: Any  # 1 / asin(phi_K)
    asin_Kc: Any  # asin(phi_K cos(w t))
    Pd: Any  # d/dt asin(phi_K cos(w t))
    Pdd: Any  # d2/dt2 asin(phi_K cos(w t))
    theta_shape: Any  # theta_m / tanh(theta_C) tanh(theta_C sin(w t + theta_a))
    theta_d: Any
    theta_dd: Any
    psi_cos: Any  # cos(psi_N w t + psi_a)
    psi_sd: Any  # d/dt of psi_cos
    psi_sdd: Any  # d2/dt2 of psi_cos
    cos_beta: Any
    sin_beta: Any


@kernel_function
def stroke_shapes(f, beta, phi_K, theta_m, theta_C, theta_a, psi_N, psi_a, t) -> StrokeShapes:
    """The wing-angle parts shared by both wings at time ``t`` [s] (components, see ``_fast_ops``)."""
    w = 2.0 * math.pi * f
    wt = w * t
    c, s = cos(wt), sin(wt)
    D = 1.0 - phi_K * phi_K * c * c
    sqD = sqrt(D)
    Pd = -phi_K * w * s / sqD
    Pdd = -phi_K * w * w * c * (1.0 - phi_K * phi_K) / (D * sqD)
    ph = wt + theta_a
    sp, cp = sin(ph), cos(ph)
    th = tanh(theta_C * sp)
    sech2 = 1.0 - th * th
    Bt = theta_m / tanh(theta_C)
    BCw = Bt * theta_C * w
    pn = psi_N * w
    pa = pn * t + psi_a
    cpa, spa = cos(pa), sin(pa)
    return StrokeShapes(
        1.0 / asin(phi_K), asin(phi_K * c), Pd, Pdd,
        Bt * th, BCw * cp * sech2, BCw * w * sech2 * (-sp - 2.0 * theta_C * cp * cp * th),
        cpa, -pn * spa, -pn * pn * cpa, cos(beta), sin(beta),
    )  # fmt: skip


@kernel_function
def wing_side_components(sh: StrokeShapes, phi_m, phi_0, theta_0, psi_m, psi_0, sgn) -> tuple:
    """Angles, attitude and rates of one wing (``sgn`` = +1 right, -1 left; may be stacked).

    Returns ``(E, E_dot, E_ddot, Q, W, W_dot)``: 3-tuples, ``Q`` a row-major 9-tuple.
    """
    A = phi_m * sh.inv_asin_K
    phi = A * sh.asin_Kc + phi_0
    pd = A * sh.Pd
    pdd = A * sh.Pdd
    theta = sh.theta_shape + theta_0
    td, tdd = sh.theta_d, sh.theta_dd
    psi = psi_m * sh.psi_cos + psi_0
    sd = psi_m * sh.psi_sd
    sdd = psi_m * sh.psi_sdd
    cf, sf = cos(phi), sin(phi)
    ct, st = cos(theta), sin(theta)
    cs, ss = cos(psi), sin(psi)
    # Q = exp(beta e2^) exp(sgn phi e1^) exp(-sgn psi e3^) exp(theta e2^)
    sa = sgn * sf
    sb = -sgn * ss
    m00, m01, m02 = cs * ct, -sb, cs * st
    m10, m11, m12 = cf * sb * ct + sa * st, cf * cs, cf * sb * st - sa * ct
    m20, m21, m22 = sa * sb * ct - cf * st, sa * cs, sa * sb * st + cf * ct
    cB, sB = sh.cos_beta, sh.sin_beta
    Q = (
        cB * m00 + sB * m20, cB * m01 + sB * m21, cB * m02 + sB * m22,
        m10, m11, m12,
        cB * m20 - sB * m00, cB * m21 - sB * m01, cB * m22 - sB * m02,
    )  # fmt: skip
    # Right-wing T applied to E_dot and E_ddot, with the dT/dtheta and dT/dpsi terms; the
    # left wing's T has its first and third rows negated (factor sgn).
    csct, csst = cs * ct, cs * st
    W = (sgn * (csct * pd + st * sd), ss * pd + td, sgn * (csst * pd - ct * sd))
    W_dot = (
        sgn * (csct * pdd + st * sdd + (ct * sd - csst * pd) * td - ss * ct * pd * sd),
        ss * pdd + tdd + cs * pd * sd,
        sgn * (csst * pdd - ct * sdd + (csct * pd + st * sd) * td - ss * st * pd * sd),
    )
    return (phi, theta, psi), (pd, td, sd), (pdd, tdd, sdd), Q, W, W_dot


@kernel_function
def abdomen_components(f, theta_A_m, theta_A_0, theta_A_a, t) -> tuple:
    """Abdomen pitch ``theta_A``, attitude ``Q_A`` (9-tuple), ``W_A`` and ``W_A_dot`` (3-tuples)."""
    w = 2.0 * math.pi * f
    ph = w * t + theta_A_a
    c, s = cos(ph), sin(ph)
    theta = theta_A_m * c + theta_A_0
    theta_d = -theta_A_m * w * s
    theta_dd = -theta_A_m * w * w * c
    ca, sa = cos(theta), sin(theta)
    Q = (ca, 0.0, sa, 0.0, 1.0, 0.0, -sa, 0.0, ca)
    return theta, Q, (0.0, theta_d, 0.0), (0.0, theta_dd, 0.0)


def _arr(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _shapes_of(k: WingKinematics, t: np.ndarray) -> StrokeShapes:
    return stroke_shapes(
        _arr(k.f), _arr(k.beta), _arr(k.phi_K), _arr(k.theta_m), _arr(k.theta_C),
        _arr(k.theta_a), _arr(k.psi_N), _arr(k.psi_a), t,
    )  # fmt: skip


def _stack(comps) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*comps), -1)


def wing_angles(k: WingKinematics, t: np.ndarray) -> WingAngles:
    """Flapping, pitch and deviation angles and their analytic derivatives at time ``t`` [s]."""
    t = _arr(t)
    E, Ed, Edd, _, _, _ = wing_side_components(
        _shapes_of(k, t), _arr(k.phi_m), _arr(k.phi_0), _arr(k.theta_0), _arr(k.psi_m), _arr(k.psi_0), 1.0
    )
    return WingAngles(_stack(E), _stack(Ed), _stack(Edd))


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
    t = _arr(t)
    sgn = 1.0 if side == "right" else -1.0
    E, Ed, Edd, Q, W, Wd = wing_side_components(
        _shapes_of(k, t), _arr(k.phi_m), _arr(k.phi_0), _arr(k.theta_0), _arr(k.psi_m), _arr(k.psi_0), sgn
    )
    Qa = _stack(Q)
    return WingMotion(Qa.reshape(Qa.shape[:-1] + (3, 3)), _stack(W), _stack(Wd),
                      WingAngles(_stack(E), _stack(Ed), _stack(Edd)))  # fmt: skip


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
    t = _arr(t)
    amp = 0.0 if fixed else _arr(k.theta_A_m)
    theta, Q, W, Wd = abdomen_components(_arr(k.f), amp, _arr(k.theta_A_0), _arr(k.theta_A_a), t)
    theta = np.broadcast_arrays(theta, *W, *Wd)[0]
    shape = theta.shape
    Qa = np.stack(np.broadcast_arrays(*Q, np.zeros(shape)), -1)[..., :9]
    return AbdomenMotion(np.array(theta, dtype=float), Qa.reshape(shape + (3, 3)),
                         np.stack(np.broadcast_arrays(*W, np.zeros(shape)), -1)[..., :3].copy(),
                         np.stack(np.broadcast_arrays(*Wd, np.zeros(shape)), -1)[..., :3].copy())  # fmt: skip
