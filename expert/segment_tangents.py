"""Segment maps with tangent (forward-sensitivity) Jacobians: the linearisation of the CG4 step.

The MPC's segment map ``F_k`` (:mod:`expert.mpc_shooting`) runs ``per_seg`` CG4 steps from a node
with a start deviation and constant slopes. Instead of differencing whole segments (49 simulations
of 24 perturbed inputs each), the tangent ``S = d state / d inputs`` (12 x 24 per segment, the
state's tangent as ``(dx, dtheta, dxdot, dOmega)`` with ``R -> R exp(hat(dtheta))``) is carried
through every stage of :func:`fwuav_drake.integrators.crouch_grossman_step` (same tableau, same
stage order): the stage sums are linear, each product of exponentials is differentiated with the
right Jacobian of SO(3), and each stage acceleration's derivative is
``d acc / d (theta, xdot, Omega, delta) @ S``. That 6 x 15 acceleration Jacobian is the only
numerical part: forward differences of the selected backend's acceleration
(:func:`fwuav_drake.dynamics.evaluate_acceleration`) at tiny steps (``ACCELERATION_STEP`` of each
input's scale), ``1 + 15`` states per segment and stage, all 20 segments of a CG4 stage in one batch:
``16 * 20 * 50`` accelerations per Jacobian against ``49 * 20 * 50`` for central differences of
whole segments.

The map's small jumps (``model.md`` section 4: a station's lift jumps where ``U_1 U_3`` changes
sign) make a tiny difference step useless when it straddles a sign change: the change is then the
jump, not ``step x slope``. A straddled jump does not shrink with the step, so at these steps it is
~1e5 times a smooth change; a state whose change in some input exceeds ``JUMP_FACTOR`` times that
input's median over the batch is redone by backward differences (which cannot straddle the same
jump) and each entry takes the smaller of the two: the derivative of the smooth piece with ``sgn``
held locally constant, the sensitivity ``model.md`` names as valid. The nominal values are this
module's own stage evaluation of the same tableau and acceleration, equal to the integrator's to
round-off (tested).
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.backends import PARALLEL_MIN_BATCH
from fwuav_drake.dynamics import evaluate_acceleration
from fwuav_drake.integrators import CG4_A, CG4_B, CG4_C
from fwuav_drake.slope_policies import N_CHANNELS
from fwuav_drake.so3 import expm_so3, right_jacobian_so3, so3_log
from fwuav_drake.state import pack_state, unpack_state

__all__ = ["tangent_segment_maps", "propagate_segment_tangents", "ACCELERATION_STEP", "JUMP_FACTOR"]

#: Difference step of the acceleration Jacobian, relative to each input's scale (``PV`` for the
#: attitude, velocity and rate; 1 rad for the deviation): truncation and round-off both ~1e-8
#: (the node columns of the map come out within ~1e-7 of the Richardson truth, measured).
ACCELERATION_STEP = 1e-8
#: A state whose forward difference in some input changes the acceleration by more than this
#: factor times that input's median change over the batch (the 20 segments) straddled a jump (a jump's change does
#: not shrink with the step: at these steps it is ~1e5 times a smooth one; smooth changes spread
#: < 200x over the stroke, measured).
JUMP_FACTOR = 1e3

_N_ACC_INPUTS = 15  # dtheta (3), xdot (3), Omega (3), delta (6)
#: The state tangent ``(dx, dtheta, dxdot, dOmega)``: also the node chart's dimension.
_TANGENT_DIM = 12


def _accelerations(model, t: np.ndarray, X: np.ndarray, d: np.ndarray) -> np.ndarray:
    """:func:`fwuav_drake.dynamics.evaluate_acceleration` in slices below the compiled backend's
    threading threshold: at these sizes (a few hundred states, 50 calls per Jacobian) waking the
    thread pool cost more CPU than it saved (measured, ``docs/expert.md``)."""
    n = PARALLEL_MIN_BATCH - 1
    if len(X) <= n:
        return evaluate_acceleration(model, t, X, d)
    return np.concatenate([evaluate_acceleration(model, t[i:i + n], X[i:i + n], d[i:i + n])
                           for i in range(0, len(X), n)])


def _acceleration_jacobian(model, t: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, d: np.ndarray,
                           steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration (S,6) and its Jacobian (S,6,15) w.r.t. ``(dtheta, xdot, Omega, delta)`` at ``S``
    states (attitude ``R`` (S,3,3), velocity ``v``, rate ``w`` (S,3), deviation ``d`` (S,6), times
    ``t`` (S,)): forward differences, one batch of ``16 S`` states (nominal, then +step per input);
    the states with a straddled jump (module docstring) are redone by backward differences."""
    S = len(t)
    n = _N_ACC_INPUTS
    E = np.concatenate([np.zeros((1, n)), np.diag(steps)])  # (16, 15): row 0 nominal
    a0, Dp = _differences(model, t, R, v, w, d, E)
    fwd = Dp / steps[None, :, None]  # (S,15,6)
    size = np.max(np.abs(Dp), axis=2)  # (S,15): each input's largest change of an acceleration
    bad = np.any(size > JUMP_FACTOR * np.median(size, axis=0) + 1e-300, axis=1)
    if np.any(bad):
        _, Dm = _differences(model, t[bad], R[bad], v[bad], w[bad], d[bad], -E)
        bwd = -Dm / steps[None, :, None]
        fwd[bad] = np.where(np.abs(fwd[bad]) <= np.abs(bwd), fwd[bad], bwd)
    return a0, np.swapaxes(fwd, 1, 2)


def _differences(model, t, R, v, w, d, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Accelerations ``a0`` (S,6) at the states and their changes (S,15,6) under the input offsets
    ``E[1:]`` (rows of ``E`` (16,15): ``(dtheta, dxdot, dOmega, ddelta)``, row 0 zero)."""
    S, m = len(t), len(E)
    Rp = R[:, None] @ expm_so3(E[:, 0:3])[None]  # (S,16,3,3)
    vp = v[:, None] + E[None, :, 3:6]
    wp = w[:, None] + E[None, :, 6:9]
    dp = (d[:, None] + E[None, :, 9:15]).reshape(-1, 6)
    X = pack_state(np.zeros((S, m, 3)), Rp, vp, wp).reshape(-1, 18)
    acc = _accelerations(model, np.repeat(t, m), X, dp).reshape(S, m, 6)
    return acc[:, 0], acc[:, 1:] - acc[:, :1]


def _rotate_tangent(theta: np.ndarray, phi: np.ndarray, dphi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R E`` with ``E = exp(hat(phi))``: the exponential ``E`` (S,3,3) and the new attitude tangent
    ``E^T theta + J_r(phi) dphi`` (S,3,P) from the old one ``theta`` (S,3,P) and ``dphi`` (S,3,P)."""
    E = expm_so3(phi)
    return E, np.swapaxes(E, 1, 2) @ theta + right_jacobian_so3(phi) @ dphi


def propagate_segment_tangents(model, t_start: np.ndarray, x: np.ndarray, R: np.ndarray, v: np.ndarray,
                               w: np.ndarray, d: np.ndarray, rate: np.ndarray, tangent: np.ndarray,
                               d_tangent: np.ndarray, rate_tangent: np.ndarray, *, dt: float, steps: int,
                               ref_x: np.ndarray, acc_steps: np.ndarray) -> tuple:
    """Integrate ``S`` segments ``steps`` CG4 steps of ``dt`` [s] with their tangents.

    Args:
        t_start: (S,) segment start times [s]; ``x, R, v, w`` the start states ((S,3), (S,3,3), ...).
        d, rate: (S,6) start deviation [rad] and slopes [rad/s] (deviation ``d + rate tau``).
        tangent: (S,12,P) the start state's tangent w.r.t. the ``P`` inputs; ``d_tangent``,
            ``rate_tangent`` (S,6,P) those of ``d`` and ``rate``.
        ref_x: (S, steps, 3) the reference positions of the left Riemann sum of the position error.
        acc_steps: (15,) difference steps of :func:`_acceleration_jacobian`.

    Returns ``(x, R, v, w, tangent, integral, integral_tangent)`` at the segment ends: the integral
    ``sum dt (x - ref_x)`` (S,3) and its tangent (S,3,P).
    """
    S, _, P = tangent.shape
    integ = np.zeros((S, 3))
    dinteg = np.zeros((S, 3, P))
    Tx, Tth, Tv, Tw = (tangent[:, 0:3], tangent[:, 3:6], tangent[:, 6:9], tangent[:, 9:12])
    dd = d_tangent.copy()
    for i in range(steps):
        integ += dt * (x - ref_x[:, i])
        dinteg += dt * Tx
        t0 = t_start + i * dt
        d_i = d + rate * (i * dt)
        xi = []      # stage (v, w, dv, dw, R, dtheta)
        zetas = []   # stage (acc, dacc) with acc (S,6), dacc (S,6,P)
        for s in range(5):
            if s == 0:
                vs, ws, Tvs, Tws, Rs, Tths = v, w, Tv, Tw, R, Tth
            else:
                vs, ws, Tvs, Tws = v.copy(), w.copy(), Tv.copy(), Tw.copy()
                Rs, Tths = R, Tth
                for j in range(s):
                    a = dt * CG4_A[s, j]
                    vs = vs + a * zetas[j][0][:, 0:3]
                    ws = ws + a * zetas[j][0][:, 3:6]
                    Tvs = Tvs + a * zetas[j][1][:, 0:3]
                    Tws = Tws + a * zetas[j][1][:, 3:6]
                    E, Tths = _rotate_tangent(Tths, a * xi[j][1], a * xi[j][3])
                    Rs = Rs @ E
            tau = CG4_C[s] * dt
            ds = d_i + rate * tau
            Tds = dd + tau * rate_tangent
            acc, A = _acceleration_jacobian(model, t0 + tau, Rs, vs, ws, ds, acc_steps)
            dacc = A[:, :, 0:3] @ Tths + A[:, :, 3:6] @ Tvs + A[:, :, 6:9] @ Tws + A[:, :, 9:15] @ Tds
            xi.append((vs, ws, Tvs, Tws, Rs, Tths))
            zetas.append((acc, dacc))
        x = x + dt * sum(CG4_B[j] * xi[j][0] for j in range(5))
        Tx = Tx + dt * sum(CG4_B[j] * xi[j][2] for j in range(5))
        for j in range(5):
            b = dt * CG4_B[j]
            E, Tth = _rotate_tangent(Tth, b * xi[j][1], b * xi[j][3])
            R = R @ E
        v = v + dt * sum(CG4_B[j] * zetas[j][0][:, 0:3] for j in range(5))
        w = w + dt * sum(CG4_B[j] * zetas[j][0][:, 3:6] for j in range(5))
        Tv = Tv + dt * sum(CG4_B[j] * zetas[j][1][:, 0:3] for j in range(5))
        Tw = Tw + dt * sum(CG4_B[j] * zetas[j][1][:, 3:6] for j in range(5))
        dd = dd + dt * rate_tangent
    return x, R, v, w, np.concatenate([Tx, Tth, Tv, Tw], 1), integ, dinteg


def tangent_segment_maps(problem, X0: np.ndarray, t0: float, slopes: np.ndarray, nodes: np.ndarray,
                         initial_chart: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`expert.mpc_shooting.ShootingProblem.segment_maps` of ``problem`` (its charts,
    reference and weights) with the Jacobians by tangent propagation: ``(Y, J0, J)``, the 24 inputs
    of every segment in the order of ``J`` (node, start deviation, slopes). With ``initial_chart``
    (12,), the chart of ``X0`` around reference row 0, ``J0`` is (15, 24) in the same inputs."""
    pv = problem.scales
    n_nodes = len(problem.node_rows)
    a = slopes.reshape(n_nodes, N_CHANNELS)
    delta0 = problem.h * np.concatenate([np.zeros((1, N_CHANNELS)), np.cumsum(a, 0)[:-1]], 0)
    starts = np.empty((n_nodes, 18))
    starts[0] = np.asarray(X0, float)
    starts[1:] = problem.chart_to_state(nodes[:-1], problem.node_rows[:-1])
    st = unpack_state(starts)
    P = _TANGENT_DIM + 2 * N_CHANNELS
    T = np.zeros((n_nodes, _TANGENT_DIM, P))  # d start state / d (node_{k-1}, delta_k, slopes_k)
    T[1:, 0:3, 0:3] = np.diag(pv[0:3])
    T[1:, 3:6, 3:6] = right_jacobian_so3(pv[3:6] * nodes[:-1, 3:6]) * pv[3:6]
    T[1:, 6:9, 6:9] = np.diag(pv[6:9])
    T[1:, 9:12, 9:12] = np.diag(pv[9:12])
    if initial_chart is not None:  # segment 0's start X0 = chart_to_state(initial_chart) at row 0
        T[0, 0:3, 0:3] = np.diag(pv[0:3])
        T[0, 3:6, 3:6] = right_jacobian_so3(pv[3:6] * np.asarray(initial_chart)[None, 3:6])[0] * pv[3:6]
        T[0, 6:9, 6:9] = np.diag(pv[6:9])
        T[0, 9:12, 9:12] = np.diag(pv[9:12])
    Td = np.zeros((n_nodes, N_CHANNELS, P))
    Td[1:, :, _TANGENT_DIM:_TANGENT_DIM + N_CHANNELS] = np.eye(N_CHANNELS)
    Tr = np.zeros((n_nodes, N_CHANNELS, P))
    Tr[:, :, _TANGENT_DIM + N_CHANNELS:] = np.eye(N_CHANNELS)
    seg = np.arange(n_nodes)
    rows = seg[:, None] * problem.per_seg + np.arange(problem.per_seg)[None]
    acc_steps = ACCELERATION_STEP * np.concatenate([pv[3:12], np.ones(N_CHANNELS)])
    with np.errstate(all="ignore"):
        x, R, v, w, Tend, integ, dinteg = propagate_segment_tangents(
            problem.model, t0 + seg * problem.h, st.x, st.R, st.xdot, st.Omega, delta0, a, T, Td, Tr, dt=problem.dt,
            steps=problem.per_seg, ref_x=problem._ref_x[rows], acc_steps=acc_steps)
        end_rows = (seg + 1) * problem.per_seg
        X_end = pack_state(x, R, v, w)
        eta = so3_log(np.swapaxes(problem._ref_R[end_rows], -1, -2) @ R)
        Y = np.concatenate([problem.state_to_chart(X_end, end_rows), integ * problem.weights[0:3]], -1)
        dY = np.concatenate([Tend[:, 0:3] / pv[0:3, None],
                             np.linalg.solve(right_jacobian_so3(eta), Tend[:, 3:6]) / pv[3:6, None],
                             Tend[:, 6:9] / pv[6:9, None], Tend[:, 9:12] / pv[9:12, None],
                             dinteg * problem.weights[0:3, None]], 1)  # (20, 15, 24)
    return Y, (dY[0] if initial_chart is not None else dY[0, :, _TANGENT_DIM + N_CHANNELS:]), dY[1:]
