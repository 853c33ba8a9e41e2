"""The right-hand side of the reduced Euler-Lagrange equations on NumPy (``model.md`` 5-6).

The equations live in :mod:`fwuav_drake.reduced_equations` (and the kinematics, aerodynamics and
SO(3) functions they call), written once on components. This module evaluates them for one state
on Python floats (call overhead dominates there) and for batches on batch-last NumPy rows, with
the appendages stacked on a leading axis so that one array operation serves all three; it also
assembles :class:`DynamicsTerms`. :func:`evaluate_acceleration` hands batches to the compiled
backend (:mod:`fwuav_drake.compiled_kernel`) when that is selected (``backend``).
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import NamedTuple

import numpy as np

from ._fast_ops import SCALAR, cross, drake_scalar, mtv, mv, to_batch
from .aerodynamics import blade_element_sums
from .backends import compiled_enabled
from .component_constants import core_constants
from .kinematics import abdomen_components, deviated_wing_parameters, stroke_shapes, wing_side_components
from .reduced_equations import (appendage_terms_multibody, appendage_terms_published, blade_velocity_inputs,
                                thorax_acceleration, wing_body_loads)
from .state import attitude_components

__all__ = [
    "DynamicsTerms", "evaluate_acceleration", "evaluate_dynamics", "evaluate_dynamics_parts",
    "acceleration_components", "core_constants", "with_wind", "state_components", "time_component", "deviation_components",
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


def _chunked_loads(consts, u0, u2, w0, w2) -> np.ndarray:
    """:func:`aerodynamics.blade_element_sums` over (2, B) wing inputs, ``AERO_CHUNK`` states at a time."""
    B = u0.shape[-1]
    out = np.empty((2, 2, B, 2))
    for i in range(0, B, AERO_CHUNK):
        s = slice(i, i + AERO_CHUNK)
        out[:, :, s] = blade_element_sums(consts.r_signed, consts.WM, consts.signs, u0[:, s], u2[:, s], w0[:, s], w2[:, s])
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
    sh = stroke_shapes(kin.f, kin.beta, kin.phi_K, kin.theta_m, kin.theta_C, kin.theta_a, kin.psi_N, kin.psi_a, t)
    if d is None:
        right = left = (kin.phi_m, kin.phi_0, kin.theta_0, kin.psi_m)
    else:
        right, left = deviated_wing_parameters(kin.phi_m, kin.phi_0, kin.theta_0, kin.psi_m, d)
    if scalar:
        sides = [wing_side_components(sh, *right[:3], right[3], kin.psi_0, 1.0),
                 wing_side_components(sh, *left[:3], left[3], kin.psi_0, -1.0)]  # fmt: skip
    else:
        both = right if d is None else tuple(np.stack((a, b)) for a, b in zip(right, left))
        sides = [wing_side_components(sh, both[0], both[1], both[2], both[3], kin.psi_0, consts.sgn)]
    ab = None
    if consts.has_abdomen:
        amp = 0.0 if consts.abdomen_fixed else kin.theta_A_m
        ab = abdomen_components(kin.f, amp, kin.theta_A_0, kin.theta_A_a, t)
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
    inputs = [blade_velocity_inputs(Q, W, v_air, Om, mu, consts.consistent) for (Q, W, _), mu in zip(wing_groups, consts.wing_mu)]
    if scalar:
        u = np.array(list(zip(*inputs)))
        L = blade_element_sums(consts.r_signed, consts.WM, consts.signs, u[0], u[1], u[2], u[3]).tolist()
        wing_loads = [(L[0][w][0], L[1][w][0], L[1][w][1], L[0][w][1]) for w in range(2)]
    else:
        B = np.shape(xdot[0])[0]
        u = [np.broadcast_to(x, (2, B)) for x in inputs[0]]
        L = _chunked_loads(consts, *u)
        wing_loads = [(L[0, :, :, 0], L[1, :, :, 0], L[1, :, :, 1], L[0, :, :, 1])]
    wing_parts = [wing_body_loads(Q, mu, *loads) for (Q, _, _), mu, loads in zip(wing_groups, consts.wing_mu, wing_loads)]
    wsum = _group_sum(ops, wing_parts)
    F_b, aero_W, muQF = wsum[0:3], wsum[3:6], wsum[6:9]

    # ---------------------------------------------------------------- inertial terms
    kgroups, OmG = consts.groups, Om
    if not scalar:  # full (n, B) rows: same-shape NumPy operations are faster than broadcasting
        kgroups = [_full_constants(consts, B)]
        OmG = tuple(np.broadcast_to(o, (consts.n, B)).copy() for o in Om)
    Om2 = (2.0 * OmG[0], 2.0 * OmG[1], 2.0 * OmG[2])
    parts, extras = [], []
    appendage_terms = appendage_terms_multibody if consts.multibody else appendage_terms_published
    for k, (Q, W, Wd) in zip(kgroups, groups):
        contrib, p, nb = appendage_terms(k, OmG, Om2, Q, W, Wd)
        parts.append(contrib)
        if want:
            extras.append((p, nb))
    tot = _group_sum(ops, parts)
    inner, ang, s1, snb = tot[0:3], tot[3:6], tot[6:9], tot[9:12]
    acc = thorax_acceleration(R, Om, s_g, F_b, aero_W, inner, ang, s1, snb, tot[12:21], consts.A0, consts.J_B,
                              consts.m, consts.g, consts.mg, consts.multibody)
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
    d = np.asarray(delta)
    if d.dtype != object:  # an object array: Drake scalars (scalar conversion), one state
        d = d.astype(float, copy=False)
    if consts.ops is SCALAR:
        return tuple(d.reshape(-1)[:6].tolist())
    d = np.broadcast_to(d, (B, 6))
    return tuple(np.ascontiguousarray(d.T))


#: Larger batches are evaluated in slices of this many states (their rows stay in the L2 cache).
BATCH_CHUNK = 2048


def evaluate_acceleration(model, t, X: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Only the acceleration (B,6) of :func:`evaluate_dynamics` (no intermediates, no checks), by
    the selected backend (:mod:`fwuav_drake.backends`)."""
    if compiled_enabled():
        from .compiled_kernel import batch_acceleration

        return batch_acceleration(model, t, X, delta)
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


def evaluate_dynamics(model, t, X: np.ndarray, delta: np.ndarray | None = None, *,
                      wind: tuple | None = None) -> DynamicsTerms:
    """Right-hand side at states ``X`` (B,18), times ``t`` (scalar or (B,)) [s] and deviations
    ``delta`` ((6,), (B,6) or None) [rad]. No input validation (see ``FlappingWingModel``).
    ``wind``: 3 components [m/s, inertial] replacing the model's wind (:func:`with_wind`). One
    state (B = 1) may hold Drake scalars (an object array), for scalar conversion."""
    consts, _, R, xdot, Om = state_components(X, model)
    return _terms(with_wind(consts, wind), X.shape[0], t, R, xdot, Om, delta)


def with_wind(consts: SimpleNamespace, wind) -> SimpleNamespace:
    """``consts`` with the air velocity held at ``wind`` (3 components [m/s], inertial; floats or
    Drake scalars) instead of the model's wind; ``consts`` itself when ``wind`` is None."""
    if wind is None:
        return consts
    return SimpleNamespace(**{**vars(consts), "wind": tuple(wind), "wind_const": tuple(wind)})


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
        A = np.array(per, dtype=object if any(map(drake_scalar, (v for grp in per for v in grp))) else float)[:, None, :]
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
