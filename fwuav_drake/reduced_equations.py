"""Reduced Euler-Lagrange equations of the thorax with prescribed appendages (``model.md`` 5-6).

The appendages (right wing, left wing, abdomen) move with prescribed attitudes ``Q_i`` relative to
the body; the free part is the thorax pose ``(x, R)`` with velocity ``xi1 = (xdot, Omega)``.
The equation of ``model.md`` section 6,

    (J11 - C J21) xi1dot = [ad J xi - L xi - J (0, xi2dot) + f]_1 - C [ . ]_2 ,

is evaluated without forming any 15x15 matrix: every product ``J xi``, ``K xi``, ``K^T xi`` is
written block by block as cross products of 3-vectors in the body frame, and the 6x6 system is
reduced to a 3x3 Schur complement (its ``(xdot, xdot)`` block is ``m I``), solved in closed form.

Written out block by block, the right-hand side simplifies a lot (``docs/performance.md``):
with, per appendage, the body-frame offsets ``nu_b = Q nu``, ``p = mu + nu_b``, the rates
``W_b = Q W``, ``Wd_b = Q W_dot``, the inertia ``J_b = Q J Q^T``, ``n = nu_b x W_b``,
``c = p x Omega`` and ``a = (2 Omega + W_b) x n + nu_b x Wd_b``,

* the body velocity ``v = R^T xdot`` drops out of every inertial term (it enters only the
  aerodynamics), as Galilean invariance demands;
* linear row: ``g_x = f_x - R sum m (c x Omega - a)``;
* angular row plus ``-C`` times the appendage rows:
  ``sum m [Omega x (mu x c + nu_b x (mu x Omega)) + nu_b x (Omega x (mu x Omega)) + mu x a]
  + 2 [(J_b w) x w - J_b (Omega x W_b + Wd_b)] - Omega x J_B Omega - g s_g x s_12
  + sum_wings (mu x Q F + Q M)`` with ``w = Omega + W_b`` and ``s_g = R^T e_3``.

The equations are written once, here and in ``kinematics``/``aerodynamics``/``so3``, as functions
on components (``_fast_ops``, marked ``@kernel_function``): they run as Python on floats (one
state), as NumPy on batch-last rows (``dynamics``, appendages stacked on a leading axis) and,
compiled by numba, inside a per-state loop (``compiled_kernel``). Only the data movement around
them differs between the backends.
"""
from __future__ import annotations

from ._fast_ops import cross, kernel_function, mtv, mv, recip, sym_sandwich, symv

__all__ = [
    "appendage_motion", "appendage_terms_published", "appendage_terms_multibody", "blade_velocity_inputs", "wing_body_loads",
    "thorax_acceleration",
]  # fmt: skip


@kernel_function
def appendage_motion(mu, nu, J, Om, Om2, Q, W, Wd) -> tuple:
    """An appendage's attitude-dependent quantities in the body frame: ``nu_b = Q nu`` (its centre
    of mass from its joint), ``W_b = Q W``, ``Wd_b = Q W_dot``, ``J_b = Q J Q^T``, ``p = mu + nu_b``,
    ``c = p x Omega`` and ``a = (2 Omega + W_b) x (nu_b x W_b) + nu_b x Wd_b`` (``Om2 = 2 Omega``)."""
    nb = mv(Q, nu)
    Wb = mv(Q, W)
    Wdb = mv(Q, Wd)
    Jb = sym_sandwich(Q, J)
    p = (mu[0] + nb[0], mu[1] + nb[1], mu[2] + nb[2])
    n = cross(nb, Wb)
    c = cross(p, Om)
    a1 = cross((Om2[0] + Wb[0], Om2[1] + Wb[1], Om2[2] + Wb[2]), n)
    a2 = cross(nb, Wdb)
    a = (a1[0] + a2[0], a1[1] + a2[1], a1[2] + a2[2])
    return nb, Wb, Wdb, Jb, p, c, a


@kernel_function
def appendage_terms_published(k, Om, Om2, Q, W, Wd) -> tuple:
    """Contributions of one appendage (or a stack of them) to the reduced equations.

    Returns a flat 21-tuple: ``m inner`` (3), the angular-row term (3), ``m p`` (3), ``m nu_b``
    (3) and the Schur-block term (9, row-major); then ``p`` and ``nu_b`` (for the terms).
    """
    m, mu, nu, J = k
    nb, Wb, Wdb, Jb, p, c, a = appendage_motion(mu, nu, J, Om, Om2, Q, W, Wd)
    muO = cross(mu, Om)
    cO = cross(c, Om)
    t1 = cross(mu, c)
    t2 = cross(nb, muO)
    t3 = cross(Om, (t1[0] + t2[0], t1[1] + t2[1], t1[2] + t2[2]))
    t4 = cross(nb, cross(Om, muO))
    t5 = cross(mu, a)
    w = (Om[0] + Wb[0], Om[1] + Wb[1], Om[2] + Wb[2])
    hw = cross(symv(Jb, w), w)
    OW = cross(Om, Wb)
    jd = symv(Jb, (OW[0] + Wdb[0], OW[1] + Wdb[1], OW[2] + Wdb[2]))
    # Schur block: m (-nb mu^T - 2 mu nb^T + 3 (mu . nb) I) + 2 J_b
    d3 = 3.0 * (mu[0] * nb[0] + mu[1] * nb[1] + mu[2] * nb[2])
    n0, n1, n2 = nb
    u0, u1, u2 = mu
    Jxx, Jxy, Jxz, Jyy, Jyz, Jzz = Jb
    return (
        m * (cO[0] - a[0]), m * (cO[1] - a[1]), m * (cO[2] - a[2]),
        m * (t3[0] + t4[0] + t5[0]) + 2.0 * (hw[0] - jd[0]),
        m * (t3[1] + t4[1] + t5[1]) + 2.0 * (hw[1] - jd[1]),
        m * (t3[2] + t4[2] + t5[2]) + 2.0 * (hw[2] - jd[2]),
        m * p[0], m * p[1], m * p[2], m * n0, m * n1, m * n2,
        m * (d3 - n0 * u0 - 2.0 * u0 * n0) + 2.0 * Jxx,
        m * (-n0 * u1 - 2.0 * u0 * n1) + 2.0 * Jxy,
        m * (-n0 * u2 - 2.0 * u0 * n2) + 2.0 * Jxz,
        m * (-n1 * u0 - 2.0 * u1 * n0) + 2.0 * Jxy,
        m * (d3 - n1 * u1 - 2.0 * u1 * n1) + 2.0 * Jyy,
        m * (-n1 * u2 - 2.0 * u1 * n2) + 2.0 * Jyz,
        m * (-n2 * u0 - 2.0 * u2 * n0) + 2.0 * Jxz,
        m * (-n2 * u1 - 2.0 * u2 * n1) + 2.0 * Jyz,
        m * (d3 - n2 * u2 - 2.0 * u2 * n2) + 2.0 * Jzz,
    ), p, nb  # fmt: skip


@kernel_function
def appendage_terms_multibody(k, Om, Om2, Q, W, Wd) -> tuple:
    """Newton-Euler contributions of one appendage (or a stack) about the thorax centre of mass.

    Same layout as :func:`appendage_terms_published`; here ``J`` of ``k`` is the inertia about the appendage's
    centre of mass (appendage frame). The angular row is ``-(J_c (Omega x W_b + Wd_b) + w x J_c w
    + m p x (Omega x (Omega x p) - a))`` with ``w = Omega + W_b``, and the Schur-block term is
    ``J_c + m (|p|^2 I - p p^T)``: the free-part rows of the Euler-Lagrange equations, in which
    the joint torques do no work.
    """
    m, mu, nu, Jc = k
    nb, Wb, Wdb, Jb, p, c, a = appendage_motion(mu, nu, Jc, Om, Om2, Q, W, Wd)
    cO = cross(c, Om)  # Omega x (Omega x p)
    w = (Om[0] + Wb[0], Om[1] + Wb[1], Om[2] + Wb[2])
    hw = cross(w, symv(Jb, w))
    OW = cross(Om, Wb)
    jd = symv(Jb, (OW[0] + Wdb[0], OW[1] + Wdb[1], OW[2] + Wdb[2]))
    pa = cross(p, (cO[0] - a[0], cO[1] - a[1], cO[2] - a[2]))
    pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
    p0, p1, p2 = p
    n0, n1, n2 = nb
    Jxx, Jxy, Jxz, Jyy, Jyz, Jzz = Jb
    return (
        m * (cO[0] - a[0]), m * (cO[1] - a[1]), m * (cO[2] - a[2]),
        -(jd[0] + hw[0] + m * pa[0]), -(jd[1] + hw[1] + m * pa[1]), -(jd[2] + hw[2] + m * pa[2]),
        m * p0, m * p1, m * p2, m * n0, m * n1, m * n2,
        Jxx + m * (pp - p0 * p0), Jxy - m * p0 * p1, Jxz - m * p0 * p2,
        Jxy - m * p1 * p0, Jyy + m * (pp - p1 * p1), Jyz - m * p1 * p2,
        Jxz - m * p2 * p0, Jyz - m * p2 * p1, Jzz + m * (pp - p2 * p2),
    ), p, nb  # fmt: skip


@kernel_function
def blade_velocity_inputs(Q, W, v_air, Om, mu, consistent):
    """Inputs of the blade elements of one wing (or a stack): the root velocity's e1 and e3
    components and the wing's angular velocity's (wing frame).

    ``Q`` (9-tuple) and ``W`` (3-tuple) the wing's attitude and rate, ``v_air = R^T (xdot - v_wind)``
    and ``Om`` (body frame), ``mu`` its root; ``consistent`` selects the body rate ``Q^T Omega``
    (the reference's is ``Q Omega``).
    """
    Oxm = cross(Om, mu)
    ua = (v_air[0] + Oxm[0], v_air[1] + Oxm[1], v_air[2] + Oxm[2])
    # only the e1 and e3 components enter the blade velocity
    u0 = Q[0] * ua[0] + Q[3] * ua[1] + Q[6] * ua[2]
    u2 = Q[2] * ua[0] + Q[5] * ua[1] + Q[8] * ua[2]
    if consistent:  # Q^T Omega
        w0 = Q[0] * Om[0] + Q[3] * Om[1] + Q[6] * Om[2]
        w2 = Q[2] * Om[0] + Q[5] * Om[1] + Q[8] * Om[2]
    else:  # the reference's Q Omega
        w0 = Q[0] * Om[0] + Q[1] * Om[1] + Q[2] * Om[2]
        w2 = Q[6] * Om[0] + Q[7] * Om[1] + Q[8] * Om[2]
    return u0, u2, w0 + W[0], w2 + W[2]


@kernel_function
def wing_body_loads(Q, mu, fx, fz, mx, mz):
    """A wing's loads in the body frame from its wing-frame force ``(fx, 0, fz)`` and root moment
    ``(mx, 0, mz)``: ``Q F`` (3), the moment about the thorax ``mu x Q F + Q M`` (3) and ``mu x Q F`` (3)."""
    QF = (Q[0] * fx + Q[2] * fz, Q[3] * fx + Q[5] * fz, Q[6] * fx + Q[8] * fz)
    QM = (Q[0] * mx + Q[2] * mz, Q[3] * mx + Q[5] * mz, Q[6] * mx + Q[8] * mz)
    mQ = cross(mu, QF)
    return (QF[0], QF[1], QF[2], mQ[0] + QM[0], mQ[1] + QM[1], mQ[2] + QM[2], mQ[0], mQ[1], mQ[2])


@kernel_function
def thorax_acceleration(R, Om, s_g, F_b, aero_W, inner, ang, s1, snb, schur, A0, J_B, m, g, mg, multibody):
    """``(xddot, Omegadot)`` (6-tuple) from the summed appendage and wing contributions.

    ``inner``, ``ang``, ``s1 = sum m p``, ``snb = sum m nu_b`` and ``schur`` (9, row-major) are the
    sums of :func:`appendage_terms_published` / :func:`appendage_terms_multibody`; ``F_b`` and
    ``aero_W`` the summed wing loads of :func:`wing_body_loads`; ``s_g = R^T e3``; ``A0`` the
    constant part of the Schur block, ``J_B`` the thorax inertia (6-tuple), ``m`` the total mass
    [kg], ``g`` [m/s^2], ``mg = m g``. The 6x6 system is reduced to a 3x3 Schur complement
    (its ``(xdot, xdot)`` block is ``m I``), solved in closed form.
    """
    A22 = (
        A0[0] + schur[0], A0[1] + schur[1], A0[2] + schur[2], A0[3] + schur[3], A0[4] + schur[4],
        A0[5] + schur[5], A0[6] + schur[6], A0[7] + schur[7], A0[8] + schur[8],
    )  # fmt: skip
    # published form: row 1 - C row 2 couples through s1 + sum m nu_b; multibody: s1 only
    s12 = s1 if multibody else (s1[0] + snb[0], s1[1] + snb[1], s1[2] + snb[2])
    gs = cross(s_g, s12)
    JO = cross(Om, symv(J_B, Om))
    rhs_W = (
        ang[0] + aero_W[0] - g * gs[0] - JO[0],
        ang[1] + aero_W[1] - g * gs[1] - JO[1],
        ang[2] + aero_W[2] - g * gs[2] - JO[2],
    )
    y = (F_b[0] - inner[0], F_b[1] - inner[1], F_b[2] - inner[2])
    Ry = mv(R, y)
    rhs_x = (Ry[0], Ry[1], Ry[2] + mg)
    # R^T R kept literal: stored reference states are orthogonal only to ~3e-7
    S00 = R[0] * R[0] + R[3] * R[3] + R[6] * R[6]
    S01 = R[0] * R[1] + R[3] * R[4] + R[6] * R[7]
    S02 = R[0] * R[2] + R[3] * R[5] + R[6] * R[8]
    S11 = R[1] * R[1] + R[4] * R[4] + R[7] * R[7]
    S12 = R[1] * R[2] + R[4] * R[5] + R[7] * R[8]
    S22 = R[2] * R[2] + R[5] * R[5] + R[8] * R[8]
    # hat(s12) S hat(s1) / m: rows of S hat(s1) are (S_i x s1), then columns get s12 x
    T0 = cross((S00, S01, S02), s1)
    T1 = cross((S01, S11, S12), s1)
    T2 = cross((S02, S12, S22), s1)
    C0 = cross(s12, (T0[0], T1[0], T2[0]))
    C1 = cross(s12, (T0[1], T1[1], T2[1]))
    C2 = cross(s12, (T0[2], T1[2], T2[2]))
    r0 = (A22[0] + C0[0] / m, A22[1] + C1[0] / m, A22[2] + C2[0] / m)
    r1 = (A22[3] + C0[1] / m, A22[4] + C1[1] / m, A22[5] + C2[1] / m)
    r2 = (A22[6] + C0[2] / m, A22[7] + C1[2] / m, A22[8] + C2[2] / m)
    rtx = mtv(R, rhs_x)
    sx = cross(s12, rtx)
    b = (rhs_W[0] - sx[0] / m, rhs_W[1] - sx[1] / m, rhs_W[2] - sx[2] / m)
    c0, c1, c2 = cross(r1, r2), cross(r2, r0), cross(r0, r1)
    inv_det = recip(r0[0] * c0[0] + r0[1] * c0[1] + r0[2] * c0[2])
    b0, b1, b2 = b
    a_W = (
        (c0[0] * b0 + c1[0] * b1 + c2[0] * b2) * inv_det,
        (c0[1] * b0 + c1[1] * b1 + c2[1] * b2) * inv_det,
        (c0[2] * b0 + c1[2] * b1 + c2[2] * b2) * inv_det,
    )
    Rs = mv(R, cross(s1, a_W))
    return ((rhs_x[0] + Rs[0]) / m, (rhs_x[1] + Rs[1]) / m, (rhs_x[2] + Rs[2]) / m, a_W[0], a_W[1], a_W[2])
