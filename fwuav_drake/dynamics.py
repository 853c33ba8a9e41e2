"""Reduced Euler-Lagrange equations of the thorax with prescribed appendages (``model.md`` 5-6).

The appendages (right wing, left wing, abdomen) move with prescribed attitudes ``Q_i`` relative to
the body; the free part is the thorax pose ``(x, R)`` with velocity ``xi1 = (xdot, Omega)``.
The equation of ``model.md`` section 6,

    (J11 - C J21) xi1dot = [ad J xi - L xi - J (0, xi2dot) + f]_1 - C [ . ]_2 ,

is evaluated without forming any 15x15 matrix: every product ``J xi``, ``K xi``, ``K^T xi`` is
written block by block as cross products and rotations of 3-vectors, and the 6x6 system is
reduced to a 3x3 Schur complement (its ``(xdot, xdot)`` block is ``m I``). The appendages are
stacked on a leading axis so that one array operation serves all three.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .aerodynamics import blade_element_loads
from .kinematics import abdomen_motion, wing_motion
from .so3 import cross, hat

__all__ = ["DynamicsTerms", "evaluate_dynamics", "evaluate_dynamics_parts"]


class DynamicsTerms(NamedTuple):
    """Everything the right-hand side computes at a batch of states (B leading).

    ``acceleration`` is ``(xddot, Omegadot)`` (B,6). Appendage quantities are in their own frames:
    ``Q`` (n,B,3,3), ``W``/``W_dot`` (n,B,3) in the order right wing, left wing, abdomen (the
    abdomen is absent when the model has none). ``F_R, F_L, M_R, M_L`` (B,3) are the wing-frame
    aerodynamic loads; ``f_a``, ``f_g`` (B,15) the generalised aerodynamic and gravity forces
    over ``(xdot, Omega, Omega_R, Omega_L, Omega_A)`` (zeros in the abdomen slots when absent).
    """

    acceleration: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    W_dot: np.ndarray
    F_R: np.ndarray
    F_L: np.ndarray
    M_R: np.ndarray
    M_L: np.ndarray
    f_a: np.ndarray
    f_g: np.ndarray
    euler_R: np.ndarray
    euler_L: np.ndarray


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (M @ v[..., None])[..., 0]


def _mtv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (v[..., None, :] @ M)[..., 0, :]


def evaluate_dynamics(model, t, X: np.ndarray, delta: np.ndarray | None = None) -> DynamicsTerms:
    """Right-hand side at states ``X`` (B,18), times ``t`` (scalar or (B,)) [s] and deviations
    ``delta`` ((6,), (B,6) or None) [rad]. No input validation (see ``FlappingWingModel``)."""
    B = X.shape[0]
    R = X[:, 3:12].reshape(B, 3, 3).swapaxes(1, 2)
    return evaluate_dynamics_parts(model, t, R, X[:, 12:15], X[:, 15:18], delta)


def evaluate_dynamics_parts(model, t, R: np.ndarray, xdot: np.ndarray, Om: np.ndarray,
                            delta: np.ndarray | None = None) -> DynamicsTerms:
    """:func:`evaluate_dynamics` on an unpacked state: ``R`` (B,3,3), ``xdot`` and ``Omega``
    (B,3). The position does not enter the dynamics."""
    c = model._constants
    B = R.shape[0]
    t = np.broadcast_to(np.asarray(t, dtype=float), (B,))
    x_R = R.swapaxes(1, 2)  # R^T
    v = _mv(x_R, xdot)  # R^T xdot
    RtR = x_R @ R  # kept literal: stored reference states are orthogonal only to ~3e-7
    s_g = x_R[:, :, 2]  # R^T e3

    # ---------------------------------------------------------------- appendage motion
    kin = model.kinematics
    if delta is not None:
        delta = np.broadcast_to(np.asarray(delta, dtype=float), (B, 6))
    k_right, k_left = kin.deviated(delta)
    right = wing_motion(k_right, t, "right")
    left = wing_motion(k_left, t, "left")
    Qs = [right.Q, left.Q]
    Ws = [right.W, left.W]
    Wds = [right.W_dot, left.W_dot]
    if c.has_abdomen:
        ab = abdomen_motion(kin, t, fixed=c.abdomen_fixed)
        Qs.append(ab.Q)
        Ws.append(ab.W)
        Wds.append(ab.W_dot)
    Q = np.stack(Qs)  # (n,B,3,3)
    Wi = np.stack(Ws)  # (n,B,3)
    Wid = np.stack(Wds)
    Qt = Q.swapaxes(-1, -2)
    m_i, mu, nu, J = c.m_i, c.mu, c.nu, c.J  # (n,1,1), (n,1,3), (n,1,3), (n,1,3,3)

    # ---------------------------------------------------------------- aerodynamics
    v_air = v if model._wind_is_zero else _mv(x_R, xdot - model.wind_velocity(t))
    Qw, Qwt = Q[:2], Qt[:2]
    u_root = _mv(Qwt, v_air[None] + cross(Om[None], c.mu[:2]))
    w_body = _mv(Qwt if model.variant == "consistent" else Qw, np.broadcast_to(Om, (2, B, 3)))
    loads = blade_element_loads(c.stations, u_root, w_body + Wi[:2], c.side_sign)
    QF = _mv(Qw, loads.F)  # wing forces in the body frame (2,B,3)

    # ---------------------------------------------------------------- common vectors
    Qnu = _mv(Q, nu)  # appendage CoM offset from the joint, body frame
    p = mu + Qnu
    Omq = _mv(Qt, Om[None])  # Q^T Omega
    sn = cross(nu, Wi)  # nu x Omega_i
    n = _mv(Q, sn)  # Q (nu x Omega_i)
    q = cross(p, Om[None]) + n
    muO = cross(mu, Om[None])  # mu x Omega
    sn_W = cross(sn, Wi)  # (nu x Omega_i) x Omega_i
    Q_snW = _mv(Q, sn_W)
    nu_Wd = cross(nu, Wid)
    Q_nuWd = _mv(Q, nu_Wd)
    JOi = _mv(J, Omq + Wi)  # J (Q^T Omega + Omega_i)
    vxO = cross(v, Om)
    c_i = _mv(Qt, v[None] - muO)  # Q^T (v - mu x Omega)

    # ---------------------------------------------------------------- gravity
    g = c.g
    fg_x = np.zeros((B, 3))
    fg_x[:, 2] = c.m * g
    fg_W = -g * np.sum(m_i * cross(s_g[None], p), 0)
    fg_i = -g * m_i * cross(_mv(Qt, s_g[None]), nu)

    # ---------------------------------------------------------------- generalised forces
    fa_x = _mv(R, QF[0] + QF[1])
    fa_W = cross(c.mu[0], QF[0]) + cross(c.mu[1], QF[1])
    f_x = fa_x + fg_x
    f_W = fa_W + fg_W
    f_i = fg_i.copy()
    f_i[0] += loads.M[0]
    f_i[1] += loads.M[1]

    # ---------------------------------------------------------------- linear row (ad_x = 0)
    # g_x = -(K xi)_x - (J (0, xi2dot))_x + f_x ; (K^T xi)_x = 0
    inner = np.sum(m_i * (cross(q, Om[None]) - cross(Om[None], n) + Q_snW - Q_nuWd), 0)
    g_x = f_x - _mv(R, inner)

    # ---------------------------------------------------------------- angular row
    QJ = Q @ J
    Jxi_W = _mv(c.J_B, Om) + np.sum(
        m_i * (cross(p, v[None]) - cross(mu, cross(p, Om[None])) - cross(Qnu, muO) - cross(mu, n))
        + _mv(QJ, Omq + Wi),
        0,
    )
    Kxi_W = np.sum(
        m_i * (cross(p, vxO[None]) + cross(v[None], n) - cross(mu, cross(Om[None], n)) - cross(muO, n)
               + cross(mu, Q_snW))
        + _mv(Q, -cross(JOi, Wi) + _mv(J, cross(Omq, Wi))),
        0,
    )  # fmt: skip
    KTxi_W = np.sum(m_i * (-cross(q, v[None]) + cross(v[None], cross(p, Om[None])) + cross(v[None], n)), 0)
    Jdd_W = np.sum(_mv(QJ, Wid) - m_i * cross(mu, Q_nuWd), 0)
    g_W = -cross(Om, Jxi_W) - Kxi_W + 0.5 * KTxi_W - Jdd_W + f_W

    # ---------------------------------------------------------------- appendage rows
    Jxi_i = m_i * cross(nu, c_i) + JOi
    Kxi_i = m_i * (cross(nu, _mv(Qt, vxO[None])) + cross(nu, cross(c_i, Wi))) + _mv(J, cross(Omq, Wi))
    half_KTxi_i = (
        m_i * (cross(nu, _mv(Qt, vxO[None] + cross(Om[None], muO))) - cross(sn, c_i)) + cross(JOi, Omq)
    )
    g_i = -cross(Wi, Jxi_i) - Kxi_i + half_KTxi_i - _mv(J, Wid) + f_i

    # ---------------------------------------------------------------- solve (J11 - C J21) a = rhs
    rhs_x = g_x
    rhs_W = g_W + np.sum(_mv(Q, g_i), 0)  # -C g_2 = +sum Q_i g_i
    s1 = np.sum(m_i * p, 0)
    s12 = s1 + np.sum(m_i * Qnu, 0)
    A22 = c.J_B + np.sum(
        -m_i[..., None] * (_outer(p, mu) - _dot(mu, p)[..., None, None] * np.eye(3))
        - 2.0 * m_i[..., None] * (_outer(mu, Qnu) - _dot(Qnu, mu)[..., None, None] * np.eye(3))
        + 2.0 * QJ @ Qt,
        0,
    )
    H12, H1 = hat(s12), hat(s1)
    M3 = A22 + (H12 @ RtR @ H1) / c.m
    b3 = rhs_W - cross(s12, _mtv(R, rhs_x)) / c.m
    a_W = np.linalg.solve(M3, b3[..., None])[..., 0]
    a_x = (rhs_x + _mv(R, cross(s1, a_W))) / c.m
    acc = np.concatenate([a_x, a_W], -1)

    f_a = np.zeros((B, 15))
    f_a[:, 0:3], f_a[:, 3:6], f_a[:, 6:9], f_a[:, 9:12] = fa_x, fa_W, loads.M[0], loads.M[1]
    f_g = np.zeros((B, 15))
    f_g[:, 0:3], f_g[:, 3:6] = fg_x, fg_W
    for k in range(len(Qs)):
        f_g[:, 6 + 3 * k : 9 + 3 * k] = fg_i[k]
    return DynamicsTerms(
        acc, Q, Wi, Wid, loads.F[0], loads.F[1], loads.M[0], loads.M[1], f_a, f_g,
        right.angles.E, left.angles.E,
    )  # fmt: skip


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., :, None] * b[..., None, :]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, -1)

