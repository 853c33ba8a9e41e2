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

The equations are written once on components (``_fast_ops``): Python floats for one state
(call overhead dominates there) and batch-last NumPy rows for batches, with the appendages
stacked on a leading axis so that one array operation serves all three.
"""
from __future__ import annotations

import threading
import weakref
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from ._fast_ops import ARRAY, SCALAR, cross, mtv, mv, sym_sandwich, symv, to_batch
from .aerodynamics import blade_element_sums, load_signs, station_weights
from .kinematics import (KINEMATICS_PARAMETERS, abdomen_components, deviated_wing_parameters, stroke_shapes,
                         wing_side_components)
from .state import attitude_components

__all__ = [
    "DynamicsTerms", "evaluate_acceleration", "evaluate_dynamics", "evaluate_dynamics_parts",
    "acceleration_components", "core_constants", "state_components", "time_component", "deviation_components",
]  # fmt: skip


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


def _sym6(J: np.ndarray) -> tuple:
    J = np.asarray(J, dtype=float)
    return (J[0, 0], J[0, 1], J[0, 2], J[1, 1], J[1, 2], J[2, 2])


#: model -> its component-core constants (kept out of the model so that pickling a model, e.g.
#: to send it to a dask worker, does not carry caches).
_FAST: "weakref.WeakKeyDictionary[Any, SimpleNamespace]" = weakref.WeakKeyDictionary()


_ALLOCATOR_WARMED = False


def _warm_allocator() -> None:
    """Allocate and free one 16 MB array, once per process.

    glibc's malloc returns freed heap memory to the OS beyond a 128 kB "trim threshold", so the
    hundreds of short-lived (B,) temporaries of a batched evaluation keep faulting fresh pages
    in (~12 % of its time). Freeing an mmapped block raises the thresholds dynamically (to that
    block's size, and twice it for trimming; glibc's documented behaviour, the same as after
    any large temporary), which ends the churn. Nothing else changes; elsewhere it is a no-op.
    """
    global _ALLOCATOR_WARMED
    if not _ALLOCATOR_WARMED:
        _ALLOCATOR_WARMED = True
        block = np.ones(2 * 1024 * 1024)  # touched, so really mapped
        del block


def core_constants(model) -> SimpleNamespace:
    """Per-model constants of the component core (built from ``model._constants`` once).

    ``.scalar`` (one state, floats; None if a kinematics parameter is an array of size > 1) and
    ``.array`` (batches) each carry the namespace ``ops``, the kinematics parameters ``kinematics``, the
    appendage constants and the blade-station tables laid out for that path.
    """
    fast = _FAST.get(model)
    if fast is not None:
        return fast
    _warm_allocator()
    c = model._constants
    n = len(c.names)
    multibody = model.mechanics == "multibody"
    apps = []
    for k, name in enumerate(c.names):
        m_k, nu_k, J_k = float(c.m_i[k, 0, 0]), np.asarray(c.nu[k, 0], float), np.asarray(c.J[k, 0], float)
        if multibody:  # inertia about the appendage's centre of mass (J is about its joint)
            J_k = J_k - m_k * (np.dot(nu_k, nu_k) * np.eye(3) - np.outer(nu_k, nu_k))
        apps.append((m_k, tuple(map(float, c.mu[k, 0])), tuple(map(float, nu_k)), tuple(map(float, _sym6(J_k)))))
    J_B = tuple(map(float, _sym6(c.J_B)))
    # constant part of the Schur block: J_B (+ sum m (|mu|^2 I - mu mu^T) for the published form)
    A0 = np.array(c.J_B, dtype=float).copy()
    if not multibody:
        for m_i, mu, _, _ in apps:
            mu = np.array(mu)
            A0 += -m_i * (np.outer(mu, mu) - np.dot(mu, mu) * np.eye(3))
    st = c.stations
    WM = station_weights(st)
    sgn = np.array([1.0, -1.0])
    wing_kinematics = model.kinematics
    kin_arrays = SimpleNamespace(**{k: np.asarray(getattr(wing_kinematics, k), dtype=float) for k in KINEMATICS_PARAMETERS})
    scalar_ok = all(getattr(kin_arrays, k).size == 1 for k in KINEMATICS_PARAMETERS)
    wind = model.wind
    common = dict(
        n=n, has_abdomen=c.has_abdomen, abdomen_fixed=c.abdomen_fixed,
        consistent=model.variant == "consistent", multibody=multibody, m=float(c.m), g=float(c.g), mg=float(c.m) * float(c.g),
        J_B=J_B, A0=tuple(A0.ravel().tolist()), WM=WM,
        wind=None if model._wind_is_zero else wind,
        wind_const=None if (model._wind_is_zero or callable(wind)) else tuple(map(float, wind)),
        model=weakref.ref(model),  # no cycle: the cache must not keep the model alive
    )  # fmt: skip

    def stacked(vals):  # per-appendage constants -> (n, 1) columns
        return np.array(vals, dtype=float).reshape(len(vals), 1)

    arr_apps = (
        stacked([a[0] for a in apps]),
        tuple(stacked([a[1][j] for a in apps]) for j in range(3)),
        tuple(stacked([a[2][j] for a in apps]) for j in range(3)),
        tuple(stacked([a[3][j] for a in apps]) for j in range(6)),
    )
    scalar = None
    if scalar_ok:
        kin_floats = SimpleNamespace(**{k: float(getattr(kin_arrays, k).reshape(-1)[0]) for k in KINEMATICS_PARAMETERS})
        scalar = SimpleNamespace(
            ops=SCALAR, kinematics=kin_floats, groups=apps, wing_mu=[apps[0][1], apps[1][1]],
            r_signed=sgn[:, None] * st.r, signs=load_signs(sgn), **common,
        )  # fmt: skip
    array = SimpleNamespace(
        ops=ARRAY, kinematics=kin_arrays, groups=[arr_apps],
        wing_mu=[tuple(x[:2] for x in arr_apps[1])],
        r_signed=(sgn[:, None] * st.r)[:, None, :], signs=load_signs(sgn)[:, :, None, :], sgn=sgn[:, None], **common,
    )  # fmt: skip
    fast = SimpleNamespace(scalar=scalar, array=array)
    _FAST[model] = fast
    return fast


def _appendage(k, Om, Om2, Q, W, Wd) -> tuple:
    """Contributions of one appendage (or a stack of them) to the reduced equations.

    Returns a flat 21-tuple: ``m inner`` (3), the angular-row term (3), ``m p`` (3), ``m nu_b``
    (3) and the Schur-block term (9, row-major); then ``p`` and ``nu_b`` (for the terms).
    """
    m, mu, nu, J = k
    nb = mv(Q, nu)  # appendage CoM offset from its joint, body frame
    Wb = mv(Q, W)
    Wdb = mv(Q, Wd)
    Jb = sym_sandwich(Q, J)
    p = (mu[0] + nb[0], mu[1] + nb[1], mu[2] + nb[2])
    n = cross(nb, Wb)
    muO = cross(mu, Om)
    c = cross(p, Om)
    a1 = cross((Om2[0] + Wb[0], Om2[1] + Wb[1], Om2[2] + Wb[2]), n)
    a2 = cross(nb, Wdb)
    a = (a1[0] + a2[0], a1[1] + a2[1], a1[2] + a2[2])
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


def _appendage_multibody(k, Om, Om2, Q, W, Wd) -> tuple:
    """Newton-Euler contributions of one appendage (or a stack) about the thorax centre of mass.

    Same layout as :func:`_appendage`; here ``J`` of ``k`` is the inertia about the appendage's
    centre of mass (appendage frame). The angular row is ``-(J_c (Omega x W_b + Wd_b) + w x J_c w
    + m p x (Omega x (Omega x p) - a))`` with ``w = Omega + W_b``, and the Schur-block term is
    ``J_c + m (|p|^2 I - p p^T)``: the free-part rows of the Euler-Lagrange equations, in which
    the joint torques do no work.
    """
    m, mu, nu, Jc = k
    nb = mv(Q, nu)
    Wb = mv(Q, W)
    Wdb = mv(Q, Wd)
    Jb = sym_sandwich(Q, Jc)
    p = (mu[0] + nb[0], mu[1] + nb[1], mu[2] + nb[2])
    n = cross(nb, Wb)
    c = cross(p, Om)
    a1 = cross((Om2[0] + Wb[0], Om2[1] + Wb[1], Om2[2] + Wb[2]), n)
    a2 = cross(nb, Wdb)
    a = (a1[0] + a2[0], a1[1] + a2[1], a1[2] + a2[2])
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


def _group_sum(ops, parts: list) -> list:
    """Sum per-appendage contributions: a list of equal-length tuples, one per group (floats
    per appendage on the scalar path; one group of (n, B) rows, summed over n, on arrays)."""
    if ops is SCALAR:
        if len(parts) == 3:
            return [x + y + z for x, y, z in zip(*parts)]
        if len(parts) == 2:
            return [x + y for x, y in zip(*parts)]
        return list(parts[0])
    out = None
    for part in parts:
        s = [x.sum(0) if np.ndim(x) > 1 else x for x in part]
        out = s if out is None else [a + b for a, b in zip(out, s)]
    return out


#: States per blade-element pass: its (2, chunk, 50) temporaries then stay in the L2 cache.
AERO_CHUNK = 128


_SCRATCH = threading.local()


def _scratch(shape: tuple) -> tuple:
    """Per-thread scratch buffers of :func:`aerodynamics.blade_element_sums` for wing inputs of ``shape``
    (stations last)."""
    cache = getattr(_SCRATCH, "work", None)
    if cache is None:
        cache = _SCRATCH.work = {}
    work = cache.get(shape)
    if work is None:
        work = cache[shape] = tuple(np.empty(shape) for _ in range(7)) + (np.empty((2,) + shape),)
    return work


def _chunked_loads(consts, u0, u2, w0, w2) -> np.ndarray:
    """:func:`aerodynamics.blade_element_sums` over (2, B) wing inputs, ``AERO_CHUNK`` states at a time,
    in reused scratch buffers."""
    B = u0.shape[-1]
    work = _scratch((2, AERO_CHUNK, consts.WM.shape[0]))
    out = np.empty((2, 2, B, 2))
    for i in range(0, B, AERO_CHUNK):
        s = slice(i, i + AERO_CHUNK)
        n = min(B, i + AERO_CHUNK) - i
        w = tuple(x[:, :n] for x in work[:7]) + (work[7][:, :, :n],)
        out[:, :, s] = blade_element_sums(consts.r_signed, consts.WM, consts.signs, u0[:, s], u2[:, s], w0[:, s], w2[:, s], w)
    return out


def _full_constants(consts, B: int) -> tuple:
    """The stacked appendage constants of ``consts.groups[0]`` broadcast to full (n, B) rows (cached)."""
    cache = consts.__dict__.setdefault("_full", {})
    full = cache.get(B)
    if full is None:
        if len(cache) > 8:
            cache.clear()
        m, mu, nu, J = consts.groups[0]
        row = lambda x: np.broadcast_to(x, (consts.n, B)).copy()  # noqa: E731
        full = cache[B] = (row(m), tuple(map(row, mu)), tuple(map(row, nu)), tuple(map(row, J)))
    return full


def acceleration_components(consts: SimpleNamespace, t, R: tuple, xdot: tuple, Om: tuple, d, want: bool = False):
    """Thorax acceleration ``(xddot, Omegadot)`` (6-tuple of components) at one time/state set.

    ``consts`` is ``core_constants(model).scalar`` or ``.array``; ``R`` a row-major 9-tuple, ``xdot``
    and ``Omega`` 3-tuples, ``d`` the six deviations (tuple) or None. With ``want`` the
    intermediates for :class:`DynamicsTerms` are returned too.
    """
    ops, kin = consts.ops, consts.kinematics
    scalar = ops is SCALAR
    v = mtv(R, xdot)
    s_g = (R[6], R[7], R[8])  # R^T e3
    if consts.wind is None:
        v_air = v
    else:
        wv = consts.wind_const
        if wv is None:
            wv = np.asarray(consts.model().wind_velocity(np.broadcast_to(np.asarray(t, float), np.shape(xdot[0]) or (1,))))
            wv = tuple(wv[0].tolist()) if scalar else (wv[..., 0], wv[..., 1], wv[..., 2])
        v_air = mtv(R, (xdot[0] - wv[0], xdot[1] - wv[1], xdot[2] - wv[2]))

    # ---------------------------------------------------------------- appendage motion
    sh = stroke_shapes(ops, kin.f, kin.beta, kin.phi_K, kin.theta_m, kin.theta_C, kin.theta_a, kin.psi_N, kin.psi_a, t)
    if d is None:
        right = left = (kin.phi_m, kin.phi_0, kin.theta_0, kin.psi_m)
    else:
        right, left = deviated_wing_parameters(kin.phi_m, kin.phi_0, kin.theta_0, kin.psi_m, d)
    if scalar:
        sides = [wing_side_components(ops, sh, *right[:3], right[3], kin.psi_0, 1.0),
                 wing_side_components(ops, sh, *left[:3], left[3], kin.psi_0, -1.0)]  # fmt: skip
    else:
        both = right if d is None else tuple(np.stack((a, b)) for a, b in zip(right, left))
        sides = [wing_side_components(ops, sh, both[0], both[1], both[2], both[3], kin.psi_0, consts.sgn)]
    ab = None
    if consts.has_abdomen:
        amp = 0.0 if consts.abdomen_fixed else kin.theta_A_m
        ab = abdomen_components(ops, kin.f, amp, kin.theta_A_0, kin.theta_A_a, t)
    if scalar:
        groups = [(s[3], s[4], s[5]) for s in sides] + ([] if ab is None else [ab[1:]])
        wing_groups = groups[:2]
    else:
        B = np.shape(xdot[0])[0]
        n = consts.n
        parts = [sides[0][3:]] + ([] if ab is None else [ab[1:]])
        stacked = []
        for kind in range(3):  # Q, W, W_dot, each component an (n, B) row block
            comps = []
            for j in range(9 if kind == 0 else 3):
                out = np.empty((n, B))
                out[:2] = parts[0][kind][j]
                if ab is not None:
                    out[2] = parts[1][kind][j]
                comps.append(out)
            stacked.append(tuple(comps))
        groups = [tuple(stacked)]
        wing_groups = [tuple(tuple(x[:2] for x in q) for q in stacked)]

    # ---------------------------------------------------------------- aerodynamics (wing frames)
    u0s, u2s, w0s, w2s = [], [], [], []
    for (Q, W, _), mu in zip(wing_groups, consts.wing_mu):
        Oxm = cross(Om, mu)
        ua = (v_air[0] + Oxm[0], v_air[1] + Oxm[1], v_air[2] + Oxm[2])
        # only the e1 and e3 components enter the blade velocity
        u0s.append(Q[0] * ua[0] + Q[3] * ua[1] + Q[6] * ua[2])
        u2s.append(Q[2] * ua[0] + Q[5] * ua[1] + Q[8] * ua[2])
        if consts.consistent:  # Q^T Omega
            w0 = Q[0] * Om[0] + Q[3] * Om[1] + Q[6] * Om[2]
            w2 = Q[2] * Om[0] + Q[5] * Om[1] + Q[8] * Om[2]
        else:  # the reference's Q Omega
            w0 = Q[0] * Om[0] + Q[1] * Om[1] + Q[2] * Om[2]
            w2 = Q[6] * Om[0] + Q[7] * Om[1] + Q[8] * Om[2]
        w0s.append(w0 + W[0])
        w2s.append(w2 + W[2])
    if scalar:
        u = np.array((u0s, u2s, w0s, w2s))
        L = blade_element_sums(consts.r_signed, consts.WM, consts.signs, u[0], u[1], u[2], u[3], _scratch(consts.r_signed.shape)).tolist()
        wing_loads = [(L[0][w][0], L[1][w][0], L[1][w][1], L[0][w][1]) for w in range(2)]
    else:
        B = np.shape(xdot[0])[0]
        u = [np.broadcast_to(x, (2, B)) for x in (u0s[0], u2s[0], w0s[0], w2s[0])]
        L = _chunked_loads(consts, *u)
        wing_loads = [(L[0, :, :, 0], L[1, :, :, 0], L[1, :, :, 1], L[0, :, :, 1])]
    wing_parts = []
    for (Q, _, _), mu, (fx, fz, mx, mz) in zip(wing_groups, consts.wing_mu, wing_loads):
        QF = (Q[0] * fx + Q[2] * fz, Q[3] * fx + Q[5] * fz, Q[6] * fx + Q[8] * fz)
        QM = (Q[0] * mx + Q[2] * mz, Q[3] * mx + Q[5] * mz, Q[6] * mx + Q[8] * mz)
        mQ = cross(mu, QF)
        wing_parts.append((*QF, mQ[0] + QM[0], mQ[1] + QM[1], mQ[2] + QM[2], *mQ))
    wsum = _group_sum(ops, wing_parts)
    F_b, aero_W, muQF = wsum[0:3], wsum[3:6], wsum[6:9]

    # ---------------------------------------------------------------- inertial terms
    kgroups, OmG = consts.groups, Om
    if not scalar:  # full (n, B) rows: same-shape NumPy operations are faster than broadcasting
        kgroups = [_full_constants(consts, B)]
        OmG = tuple(np.broadcast_to(o, (consts.n, B)).copy() for o in Om)
    Om2 = (2.0 * OmG[0], 2.0 * OmG[1], 2.0 * OmG[2])
    parts, extras = [], []
    for k, (Q, W, Wd) in zip(kgroups, groups):
        contrib, p, nb = (_appendage_multibody if consts.multibody else _appendage)(k, OmG, Om2, Q, W, Wd)
        parts.append(contrib)
        if want:
            extras.append((p, nb))
    tot = _group_sum(ops, parts)
    inner, ang, s1, snb = tot[0:3], tot[3:6], tot[6:9], tot[9:12]
    A22 = [a + b for a, b in zip(consts.A0, tot[12:21])]
    # published form: row 1 - C row 2 couples through s1 + sum m nu_b; multibody: s1 only
    s12 = s1 if consts.multibody else (s1[0] + snb[0], s1[1] + snb[1], s1[2] + snb[2])
    g = consts.g
    gs = cross(s_g, s12)
    JO = cross(Om, symv(consts.J_B, Om))
    rhs_W = (
        ang[0] + aero_W[0] - g * gs[0] - JO[0],
        ang[1] + aero_W[1] - g * gs[1] - JO[1],
        ang[2] + aero_W[2] - g * gs[2] - JO[2],
    )
    y = (F_b[0] - inner[0], F_b[1] - inner[1], F_b[2] - inner[2])
    Ry = mv(R, y)
    rhs_x = (Ry[0], Ry[1], Ry[2] + consts.mg)

    # ---------------------------------------------------------------- 3x3 Schur complement
    m = consts.m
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
    inv_det = ops.recip(r0[0] * c0[0] + r0[1] * c0[1] + r0[2] * c0[2])
    b0, b1, b2 = b
    a_W = (
        (c0[0] * b0 + c1[0] * b1 + c2[0] * b2) * inv_det,
        (c0[1] * b0 + c1[1] * b1 + c2[1] * b2) * inv_det,
        (c0[2] * b0 + c1[2] * b1 + c2[2] * b2) * inv_det,
    )
    Rs = mv(R, cross(s1, a_W))
    acc = ((rhs_x[0] + Rs[0]) / m, (rhs_x[1] + Rs[1]) / m, (rhs_x[2] + Rs[2]) / m) + a_W
    if not want:
        return acc
    return acc, SimpleNamespace(
        groups=groups, sides=sides, wing_loads=wing_loads, F_b=F_b, muQF=muQF, s_g=s_g, s1=s1,
        extras=extras,
    )  # fmt: skip


# --------------------------------------------------------------------------- array plumbing


def state_components(X: np.ndarray, model) -> tuple:
    """Split (B,18) states for :func:`acceleration_components`: ``(consts, x, R, xdot, Omega)`` as floats for B = 1
    (when the kinematics allows it) and as contiguous (B,) rows otherwise."""
    fast = core_constants(model)
    if X.shape[0] == 1 and fast.scalar is not None:
        c = X[0].tolist()
        consts = fast.scalar
    else:
        c = np.ascontiguousarray(X.T)
        consts = fast.array
    return consts, (c[0], c[1], c[2]), attitude_components(c), (c[12], c[13], c[14]), (c[15], c[16], c[17])


def time_component(consts, t, B: int):
    """``t`` as a float (scalar path, or one time for the whole batch) or a (B,) array."""
    if consts.ops is SCALAR or np.ndim(t) == 0:
        return float(np.asarray(t, dtype=float).reshape(-1)[0])
    return np.broadcast_to(np.asarray(t, dtype=float), (B,))


def deviation_components(consts, delta, B: int):
    """``delta`` ((6,), (B,6) or None) as a 6-tuple of floats or (B,) rows, or None."""
    if delta is None:
        return None
    d = np.asarray(delta, dtype=float)
    if consts.ops is SCALAR:
        return tuple(d.reshape(-1)[:6].tolist())
    d = np.broadcast_to(d, (B, 6))
    return tuple(np.ascontiguousarray(d.T))


#: Larger batches are evaluated in slices of this many states (their rows stay in the L2 cache).
BATCH_CHUNK = 2048


def evaluate_acceleration(model, t, X: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Only the acceleration (B,6) of :func:`evaluate_dynamics` (no intermediates, no checks)."""
    B = X.shape[0]
    if B > BATCH_CHUNK:
        out = np.empty((B, 6))
        tb = np.broadcast_to(np.asarray(t, dtype=float), (B,))
        db = None if delta is None else np.broadcast_to(np.asarray(delta, dtype=float), (B, 6))
        for i in range(0, B, BATCH_CHUNK):
            s = slice(i, i + BATCH_CHUNK)
            out[s] = evaluate_acceleration(model, tb[s], X[s], None if db is None else db[s])
        return out
    consts, _, R, xdot, Om = state_components(X, model)
    acc = acceleration_components(consts, time_component(consts, t, B), R, xdot, Om, deviation_components(consts, delta, B))
    return to_batch(acc, B)


def evaluate_dynamics(model, t, X: np.ndarray, delta: np.ndarray | None = None) -> DynamicsTerms:
    """Right-hand side at states ``X`` (B,18), times ``t`` (scalar or (B,)) [s] and deviations
    ``delta`` ((6,), (B,6) or None) [rad]. No input validation (see ``FlappingWingModel``)."""
    consts, _, R, xdot, Om = state_components(X, model)
    return _terms(consts, X.shape[0], t, R, xdot, Om, delta)


def evaluate_dynamics_parts(model, t, R: np.ndarray, xdot: np.ndarray, Om: np.ndarray,
                            delta: np.ndarray | None = None) -> DynamicsTerms:
    """:func:`evaluate_dynamics` on an unpacked state: ``R`` (B,3,3), ``xdot`` and ``Omega``
    (B,3). The position does not enter the dynamics."""
    B = R.shape[0]
    fast = core_constants(model)
    if B == 1 and fast.scalar is not None:
        consts = fast.scalar
        Rc, xd, om = tuple(R[0].ravel().tolist()), tuple(xdot[0].tolist()), tuple(Om[0].tolist())
    else:
        consts = fast.array
        Rc = tuple(np.ascontiguousarray(R.reshape(B, 9).T))
        xd, om = tuple(np.ascontiguousarray(xdot.T)), tuple(np.ascontiguousarray(Om.T))
    return _terms(consts, B, t, Rc, xd, om, delta)


def _terms(consts, B: int, t, R, xdot, Om, delta) -> DynamicsTerms:
    tc = time_component(consts, t, B)
    acc, T = acceleration_components(consts, tc, R, xdot, Om, deviation_components(consts, delta, B), want=True)
    scalar = consts.ops is SCALAR
    g, n = consts.g, consts.n
    # per appendage: Q (9), W (3), W_dot (3) and the gravity moment -g m (Q^T s_g) x nu (3)
    per = []
    for k, (Q, W, Wd) in zip(consts.groups, T.groups):
        m, _, nu, _ = k
        c = cross(mtv(Q, T.s_g), nu)
        gm = -g * m
        per.append((*Q, *W, *Wd, gm * c[0], gm * c[1], gm * c[2]))
    if scalar:
        A = np.array(per, dtype=float)[:, None, :]
        (FxR, FzR, MxR, MzR), (FxL, FzL, MxL, MzL) = T.wing_loads
        E_R, E_L = T.sides[0][0], T.sides[1][0]
        fg_i = [x for grp in per for x in grp[15:18]]
    else:
        A = np.empty((n, B, 18))
        for j, comp in enumerate(per[0]):
            A[:, :, j] = comp
        two = [np.broadcast_to(x, (2, B)) for x in (*T.wing_loads[0], *T.sides[0][0])]
        (FxR, FzR, MxR, MzR, *E_R), (FxL, FzL, MxL, MzL, *E_L) = [x[0] for x in two], [x[1] for x in two]
        fg_i = [A[i, :, j] for i in range(n) for j in (15, 16, 17)]
    z = 0.0
    fg_W = cross(T.s_g, T.s1)
    # one (B, 54) block; every output below is a column view of it
    flat = to_batch((
        *acc,  # 0:6
        FxR, z, FzR, FxL, z, FzL, MxR, z, MzR, MxL, z, MzL,  # 6:18 F_R, F_L, M_R, M_L
        *mv(R, T.F_b), *T.muQF, MxR, z, MzR, MxL, z, MzL, z, z, z,  # 18:33 f_a
        z, z, consts.mg, -g * fg_W[0], -g * fg_W[1], -g * fg_W[2], *fg_i, *([z] * (9 - 3 * n)),  # 33:48 f_g
        *E_R, *E_L,  # 48:54
    ), B)  # fmt: skip
    return DynamicsTerms(
        flat[:, 0:6], A[..., 0:9].reshape(n, B, 3, 3), A[..., 9:12], A[..., 12:15],
        flat[:, 6:9], flat[:, 9:12], flat[:, 12:15], flat[:, 15:18], flat[:, 18:33], flat[:, 33:48],
        flat[:, 48:51], flat[:, 51:54],
    )  # fmt: skip
