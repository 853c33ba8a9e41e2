"""The multiple-shooting problem of the MPC horizon: charts, segment maps, defects, objective.

Problem (``reference_expert.md`` sections 2-4, ``decisions.md`` "Expert")
-------------------------------------------------------------------------
* Decision variables ``u`` (120): the slopes [rad/s] of the piecewise-linear wing deviation on the
  20 segments (10 per period) of the horizon, segment-major: ``u[6 s + c]`` is channel ``c`` on
  segment ``s``. Per period and channel the slopes sum to zero (12 linear equalities), and
  ``|u| <= 0.5 f`` (bounds). The deviation starts at 0 at the window start (prediction).
* Objective ``sum_j w_j sqrt(||W (X(t_j) - X_ref(t_j))||^2 + ||W_x I(t_j)||^2)`` over the 20 segment
  ends ``t_j``; ``w = logspace(-0.5, 1, 20)`` normalised, ``W`` the 18 state weights (default
  ``1/PV``), ``I`` the position-error integral as a left Riemann sum on the integration grid,
  restarted at the window start. The reference is the orbit tiled over two periods.

Multiple shooting
-----------------
The shooting nodes are the 20 segment ends. Why segment ends: the slope is constant on a segment,
so each segment map depends on only 24 numbers (12 node coordinates, the 6 deviations at the
segment start, the 6 slopes); a central-difference Jacobian of all 20 segment maps then costs
``(2*24+1) * 200`` state-steps in ONE batch of ~940 states (period nodes would need
``(2*72+1) * 200``), and the objective, evaluated at exactly these instants, becomes an analytic
function of the node variables. Node ``k`` holds 12 chart coordinates in units of ``PV``:
``x = x_ref + PV_x n_x``, ``R = R_ref exp(hat(PV_theta n_theta))`` (so nodes live on SO(3)),
``xdot = xdot_ref + PV_v n_v``, ``Omega = Omega_ref + PV_w n_w``, around the reference state at the
node's time, and 3 integral coordinates ``q = W_x I``. Defects: ``n_{k+1} - chart(F_k(...))`` and
``q_{k+1} - q_k - W_x dI_k`` (300 rows).

Derivatives are supplied by the project: the defect Jacobian by batched central differences
through the vectorised core (steps well above the size of the small jumps of the map, ``model.md``
section 4), the objective gradient analytically; :meth:`ShootingProblem.mathematical_program`
hands both to Drake through the custom-gradient pattern (:mod:`expert.supplied_derivatives`), so
the solver never differences anything itself. The defects of the last evaluated points are kept,
so the final check of a solve at its last trial point costs no simulation.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.integrators import N_SEGMENTS, crouch_grossman_step, simulate_model
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_CHANNELS, N_SLOPES, project_zero_sum
from fwuav_drake.so3 import expm_so3, hat, right_jacobian_so3, so3_log
from fwuav_drake.state import pack_state, unpack_state
from fwuav_drake.tracking import state_weights

from .mpc_programs import EvaluationCounter, ShootingSolverAdapters
from .initial_sensitivity import initial_chart, initial_state_segment_maps
from .segment_tangents import tangent_segment_maps

__all__ = [
    "ShootingProblem",
    "EvaluationCounter",
    "time_weights",
    "project_horizon_zero_sum",
    "FD_SCHEMES",
    "HORIZON_PERIODS",
    "N_HORIZON_SLOPES",
    "N_NODES",
    "NODE_DIM",
    "INTEGRAL_DIM",
]

FD_SCHEMES = ("central", "forward", "tangent")
HORIZON_PERIODS = 2
#: Decision slopes of the horizon (two periods of ``slope_policies.N_SLOPES``): 120.
N_HORIZON_SLOPES = HORIZON_PERIODS * N_SLOPES
N_NODES = HORIZON_PERIODS * N_SEGMENTS  # 20
NODE_DIM = 12
INTEGRAL_DIM = 3


def time_weights(n: int = N_NODES) -> np.ndarray:
    """``logspace(-0.5, 1, n)`` normalised to sum to one."""
    w = np.logspace(-0.5, 1.0, n)
    return w / w.sum()


def project_horizon_zero_sum(slopes: np.ndarray) -> np.ndarray:
    """Horizon slopes (120,) with each channel's mean slope per period subtracted (each period
    sums to zero): :func:`fwuav_drake.slope_policies.project_zero_sum` on each period."""
    return project_zero_sum(np.asarray(slopes, float).reshape(HORIZON_PERIODS, N_SLOPES)).ravel()


class ShootingProblem(ShootingSolverAdapters):
    """The multiple-shooting NLP of the two-period horizon around one orbit (the settings are
    those of :class:`expert.mpc.MPCConfig`, which validates them).

    Args:
        orbit: the hover orbit (reference motion, model, ``PV``).
        steps_per_period: CG4 steps per period (a positive multiple of 10).
        weights: 18 state weights ``W`` on the raw state; None means ``1/PV`` of the orbit.
        slope_bound_factor: bound ``|u| <= factor * f`` [rad/s].
        fd_step_node: difference step on node coordinates [units of ``PV``].
        fd_step_slope: difference step on a slope [rad/s].
        fd_scheme: the defect Jacobian by ``"central"`` or ``"forward"`` differences of whole
            segments, or ``"tangent"`` sensitivities (:mod:`expert.segment_tangents`).
        slope_effort_weight: ``lambda`` of the slope-effort term ``lambda/2 sum u^2`` over the
            horizon's 120 slopes [objective units per (rad/s)^2]; 0 is the paper's objective.
        model: the prediction model (default ``orbit.model()``, the paper's expert); another one,
            e.g. a disturbed plant (``fwuav_drake.disturbances``), makes an expert that knows the
            disturbance. It must beat at the orbit's frequency (the horizon is the orbit's periods).
    """

    def __init__(self, orbit: HoverOrbit, *, steps_per_period: int, weights: tuple[float, ...] | None,
                 slope_bound_factor: float, fd_step_node: float, fd_step_slope: float, fd_scheme: str,
                 slope_effort_weight: float = 0.0, model: FlappingWingModel | None = None) -> None:
        self.slope_effort_weight = float(slope_effort_weight)
        self.orbit = orbit
        self.model = orbit.model() if model is None else model
        if abs(self.model.period - orbit.period) > 1e-12 * orbit.period:
            raise ValueError(f"the MPC's prediction model beats at {self.model.frequency:g} Hz, the orbit at "
                             f"{orbit.frequency:g} Hz: the horizon must be the orbit's periods")
        K = int(steps_per_period)
        self.K = K
        self.per_seg = K // N_SEGMENTS
        self.T = orbit.period
        self.dt = self.T / K
        self.h = self.T / N_SEGMENTS
        self.fd_step_node = float(fd_step_node)
        self.fd_step_slope = float(fd_step_slope)
        self.fd_scheme = fd_scheme
        self.X_ref = orbit.reference_states(K, periods=HORIZON_PERIODS)  # (2K+1, 18)
        ref = unpack_state(self.X_ref)
        self._ref_x, self._ref_R, self._ref_v, self._ref_w = ref
        self.scales = np.asarray(orbit.scales, dtype=float)
        self.weights = state_weights(self.scales) if weights is None else np.asarray(weights)
        self.w_time = time_weights(N_NODES)
        self.bound = slope_bound_factor * orbit.frequency
        self.node_rows = self.per_seg * np.arange(1, N_NODES + 1)  # reference rows of the nodes
        self.n_slopes = N_HORIZON_SLOPES
        self.n_defects = N_NODES * (NODE_DIM + INTEGRAL_DIM)
        self.n_vars = self.n_slopes + self.n_defects
        self.zero_sum_matrix = self._zero_sum_matrix()
        self._defect_cache: dict = {}

    def _zero_sum_matrix(self) -> np.ndarray:
        """``A`` (12, n_vars) with ``A v = 0`` iff each channel's slopes sum to zero per period."""
        A = np.zeros((HORIZON_PERIODS * N_CHANNELS, self.n_vars))
        for p in range(HORIZON_PERIODS):
            for s in range(N_SEGMENTS):
                A[6 * p: 6 * p + 6, 6 * (p * N_SEGMENTS + s): 6 * (p * N_SEGMENTS + s) + 6] = np.eye(6)
        return A

    def window_state(self, X: np.ndarray, t0: float) -> np.ndarray:
        """``X`` (18,) at the window start ``t0`` [s] in the frame of the reference (desired states from phase 0):
        position less ``desired_state(t0) - desired_state(0)``; a hover's ``X`` as it is (bit-identical)."""
        if not self.orbit.is_moving:
            return X
        out = np.array(X, dtype=float)
        out[..., 0:3] -= self.orbit.desired_state(float(t0))[0:3] - self.X_ref[0, 0:3]
        return out

    # -- charts -------------------------------------------------------------------------------
    def chart_to_state(self, n: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """States (B,18) from chart coordinates ``n`` (B,12) around reference rows ``rows`` (B,)."""
        pv = self.scales
        x = self._ref_x[rows] + pv[0:3] * n[:, 0:3]
        R = self._ref_R[rows] @ expm_so3(pv[3:6] * n[:, 3:6])
        v = self._ref_v[rows] + pv[6:9] * n[:, 6:9]
        w = self._ref_w[rows] + pv[9:12] * n[:, 9:12]
        return pack_state(x, R, v, w)

    def state_to_chart(self, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Chart coordinates (B,12) of states ``X`` (B,18) around reference rows ``rows`` (B,)."""
        s = unpack_state(X)
        pv = self.scales
        eta = so3_log(np.swapaxes(self._ref_R[rows], -1, -2) @ s.R)
        return np.concatenate([(s.x - self._ref_x[rows]) / pv[0:3], eta / pv[3:6],
                               (s.xdot - self._ref_v[rows]) / pv[6:9], (s.Omega - self._ref_w[rows]) / pv[9:12]], -1)

    # -- segment maps with batched central differences -----------------------------------------
    def _fd_steps(self, with_state: bool) -> np.ndarray:
        # The deviation step is h times the slope step, so the chained Jacobian column of a slope
        # equals the central difference of the whole defect vector in that slope exactly.
        parts = ([np.full(NODE_DIM, self.fd_step_node), np.full(N_CHANNELS, self.h * self.fd_step_slope)]
                 if with_state else [])
        return np.concatenate(parts + [np.full(N_CHANNELS, self.fd_step_slope)])

    def _integrate_segments(self, X: np.ndarray, d: np.ndarray, r: np.ndarray, seg: np.ndarray,
                            t0: float, counter: EvaluationCounter | None) -> np.ndarray:
        """One batched simulation (one evaluation on ``counter``) of segment starts ``X`` (B,18)
        with start deviations ``d`` (B,6) and slopes ``r`` (B,6) over their segments ``seg`` (B,);
        returns (B,15): the chart coordinates of each end state (around the next node's
        reference) and ``W_x dI``."""
        t_start = t0 + seg * self.h
        row0 = seg * self.per_seg
        integ = np.zeros((len(X), 3))
        with np.errstate(all="ignore"):
            for i in range(self.per_seg):
                integ += self.dt * (X[:, 0:3] - self._ref_x[row0 + i])  # left Riemann sum
                X = crouch_grossman_step(self.model, t_start + i * self.dt, X, self.dt, d + r * (i * self.dt), r)
            Y = np.concatenate([self.state_to_chart(X, row0 + self.per_seg), integ * self.weights[0:3]], -1)
        if counter is not None:
            counter.count += 1
        return Y

    def nominal_segment_maps(self, X0: np.ndarray, t0: float, slopes: np.ndarray, nodes: np.ndarray, *,
                             counter: EvaluationCounter | None = None) -> np.ndarray:
        """The segment maps ``Y`` (m, 20, 15) of ``m`` decision points at once (one batched
        simulation of ``20 m`` states): ``slopes`` (m, 120), ``nodes`` (m, 20, 12)."""
        m = slopes.shape[0]
        a = slopes.reshape(m, N_NODES, N_CHANNELS)
        delta0 = self.h * np.concatenate([np.zeros((m, 1, N_CHANNELS)), np.cumsum(a, 1)[:, :-1]], 1)
        seg = np.tile(np.arange(N_NODES), m)
        starts = np.empty((m, N_NODES, 18))
        starts[:, 0] = np.asarray(X0, float)
        prev = nodes[:, :-1].reshape(-1, NODE_DIM)
        starts[:, 1:] = self.chart_to_state(prev, np.tile(self.node_rows[:-1], m)).reshape(m, N_NODES - 1, 18)
        Y = self._integrate_segments(starts.reshape(-1, 18), delta0.reshape(-1, N_CHANNELS),
                                     a.reshape(-1, N_CHANNELS), seg, t0, counter)
        return Y.reshape(m, N_NODES, -1)

    def _fd_plan(self, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows of one segment's difference batch: ``signs`` (n_rows, n_cols), row 0 the
        nominal point and each other row one column perturbed by +-1 step; and ``weights``
        (n_cols, n_rows) with ``column = weights @ rows / step``: ``(f+ - f-)/2`` (central) or
        ``f+ - f0`` (forward)."""
        two_sided = np.full(n_cols, self.fd_scheme == "central")
        n_rows = 1 + n_cols + int(np.sum(two_sided))
        signs = np.zeros((n_rows, n_cols))
        weights = np.zeros((n_cols, n_rows))
        r = 1
        for j in range(n_cols):
            signs[r, j] = 1.0
            if two_sided[j]:
                signs[r + 1, j] = -1.0
                weights[j, r], weights[j, r + 1] = 0.5, -0.5
                r += 2
            else:
                weights[j, r], weights[j, 0] = 1.0, -1.0
                r += 1
        return signs, weights

    def segment_maps(self, X0: np.ndarray, t0: float, slopes: np.ndarray, nodes: np.ndarray,
                     jacobian: bool = True, *, counter: EvaluationCounter | None = None,
                     initial_state_jacobian: bool = False
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Evaluate the 20 segment maps (and their Jacobians) in one batched simulation.

        Segment 0 starts at ``X0``; segment ``k >= 1`` at ``chart_to_state(nodes[k-1])``. The
        deviation at segment ``k``'s start is ``h * sum_{j<k} slopes[j]``.

        Returns ``(Y, J0, J)``: ``Y`` (20, 15) the chart coordinates of each segment's end state
        (around the next node's reference) and ``W_x dI``; ``J0`` (15, 6) d Y_0 / d slopes_0;
        ``J`` (19, 15, 24) d Y_k / d (node_{k-1}, delta_k, slopes_k) for k >= 1. With
        ``initial_state_jacobian`` (the real-time iteration's), ``J0`` is (15, 24): segment 0 is
        differenced like the others, in the chart of ``X0`` around the reference at the window start
        (:func:`expert.initial_sensitivity.initial_chart`), its start deviation and its slopes.
        """
        if not jacobian:
            return self.nominal_segment_maps(X0, t0, slopes[None], nodes[None], counter=counter)[0], None, None
        if self.fd_scheme == "tangent":
            if counter is not None:
                counter.count += 1
            Y, J0, J = tangent_segment_maps(self, X0, t0, slopes, nodes,
                                            initial_chart=initial_chart(self, X0) if initial_state_jacobian else None)
            return Y, J0, J
        if initial_state_jacobian:
            return initial_state_segment_maps(self, X0, t0, slopes, nodes, counter)
        a = slopes.reshape(N_NODES, N_CHANNELS)
        delta0 = self.h * np.concatenate([np.zeros((1, N_CHANNELS)), np.cumsum(a, 0)[:-1]], 0)
        # Stack the inputs of every segment; row 0 of each block is the nominal point.
        eye0 = self._fd_steps(False)
        eye1 = self._fd_steps(True)
        plan0, plan1 = self._fd_plan(len(eye0)), self._fd_plan(len(eye1))
        n0, n1 = len(plan0[0]), len(plan1[0])
        # segment 0: inputs (slopes_0) only
        u0 = np.tile(a[0], (n0, 1)) + plan0[0] * eye0
        starts = [np.repeat(np.asarray(X0, float)[None], n0, 0)]
        dels = [np.zeros((n0, N_CHANNELS))]
        rates = [u0]
        seg_index = [np.zeros(n0, int)]
        for k in range(1, N_NODES):
            u = np.tile(np.concatenate([nodes[k - 1], delta0[k], a[k]]), (n1, 1)) + plan1[0] * eye1
            starts.append(self.chart_to_state(u[:, :NODE_DIM], np.full(n1, self.node_rows[k - 1])))
            dels.append(u[:, NODE_DIM:NODE_DIM + N_CHANNELS])
            rates.append(u[:, NODE_DIM + N_CHANNELS:])
            seg_index.append(np.full(n1, k))
        Yall = self._integrate_segments(np.concatenate(starts), np.concatenate(dels), np.concatenate(rates),
                                        np.concatenate(seg_index), t0, counter)
        # Nominal rows (row 0 of each block) and the differences.
        B0 = Yall[0:n0]
        B1 = Yall[n0:].reshape(N_NODES - 1, n1, -1)
        Y = np.concatenate([B0[:1], B1[:, 0]], 0)
        J0 = (plan0[1] / eye0[:, None]) @ B0  # (6, 15)
        J = np.swapaxes(np.einsum("cr,krm->kcm", plan1[1] / eye1[:, None], B1), 1, 2)  # (19, 15, 24)
        J0 = J0.T
        return Y, J0, J

    # -- the NLP pieces -----------------------------------------------------------------------
    def split(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decision vector -> (slopes (120,), nodes (20,12), integrals (20,3))."""
        s = v[:N_HORIZON_SLOPES]
        n = v[N_HORIZON_SLOPES:N_HORIZON_SLOPES + N_NODES * NODE_DIM].reshape(N_NODES, NODE_DIM)
        q = v[N_HORIZON_SLOPES + N_NODES * NODE_DIM:].reshape(N_NODES, INTEGRAL_DIM)
        return s, n, q

    def _defects_from_maps(self, v: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Defects (300,) of decision vector ``v`` from its segment maps ``Y`` (20, 15)."""
        _, n, q = self.split(v)
        q_prev = np.concatenate([np.zeros((1, 3)), q[:-1]], 0)
        return np.concatenate([n - Y[:, :NODE_DIM], q - q_prev - Y[:, NODE_DIM:]], -1).ravel()

    def defects_many(self, V: np.ndarray, X0: np.ndarray, t0: float, *,
                     counter: EvaluationCounter | None = None) -> np.ndarray:
        """Defects (m, 300) of ``m`` decision vectors ``V`` (m, n_vars) in one batched simulation."""
        V = np.atleast_2d(np.asarray(V, float))
        parts = [self.split(v) for v in V]
        Y = self.nominal_segment_maps(X0, t0, np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts]),
                                      counter=counter)
        C = np.stack([self._defects_from_maps(v, y) for v, y in zip(V, Y)])
        self._remember_defects(V, C, X0, t0)
        return C

    def _remember_defects(self, V: np.ndarray, C: np.ndarray, X0: np.ndarray, t0: float) -> None:
        """Keep the defects of the last evaluation's points (exact-match cache: the final check
        of a solve re-asks for the SQP's last trial point)."""
        ctx = (np.asarray(X0, float).tobytes(), float(t0))
        self._defect_cache = {(ctx, v.tobytes()): c.copy() for v, c in zip(V, C)}

    def defects(self, v: np.ndarray, X0: np.ndarray, t0: float, jacobian: bool = True, *,
                counter: EvaluationCounter | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Defects (300,) and their Jacobian (300, n_vars) w.r.t. the decision vector."""
        v = np.asarray(v, float)
        if not jacobian:
            key = ((np.asarray(X0, float).tobytes(), float(t0)), v.tobytes())
            cached = self._defect_cache.get(key)
            if cached is not None:
                return cached.copy(), None
            return self.defects_many(v[None], X0, t0, counter=counter)[0], None
        s, n, q = self.split(v)
        Y, J0, J = self.segment_maps(X0, t0, s, n, True, counter=counter)
        c = self._defects_from_maps(v, Y)
        self._remember_defects(v[None], c[None], X0, t0)
        return c, self._defect_jacobian(J0, J)

    def _defect_jacobian(self, J0: np.ndarray, J: np.ndarray) -> np.ndarray:
        """The defect Jacobian (300, n_vars) from the segment Jacobians of :meth:`segment_maps`."""
        m = NODE_DIM + INTEGRAL_DIM
        # Slope columns: segment k's map sees its own slopes directly and every earlier slope
        # through its start deviation delta_k = h * sum_{j<k} slopes_j.
        Jd = np.concatenate([np.zeros((1, m, N_CHANNELS)), J[:, :, NODE_DIM:NODE_DIM + N_CHANNELS]], 0)  # (20,15,6)
        Ju = np.concatenate([J0[None], J[:, :, NODE_DIM + N_CHANNELS:]], 0)  # (20,15,6)
        earlier = np.tril(np.ones((N_NODES, N_NODES)), -1)  # [k, j] = j < k
        Ds = -self.h * Jd[:, :, None, :] * earlier[:, None, :, None]
        Ds[np.arange(N_NODES), :, np.arange(N_NODES), :] -= Ju
        # Node columns: +I on node k, -d chart / d node_{k-1} on the previous node.
        Dn = np.zeros((N_NODES, m, N_NODES, NODE_DIM))
        Dn[np.arange(N_NODES), :NODE_DIM, np.arange(N_NODES), :] = np.eye(NODE_DIM)
        Dn[np.arange(1, N_NODES), :, np.arange(N_NODES - 1), :] -= J[:, :, :NODE_DIM]
        # Integral columns: q_k - q_{k-1}.
        Dq = np.zeros((N_NODES, m, N_NODES, INTEGRAL_DIM))
        Dq[np.arange(N_NODES), NODE_DIM:, np.arange(N_NODES), :] = np.eye(INTEGRAL_DIM)
        Dq[np.arange(1, N_NODES), NODE_DIM:, np.arange(N_NODES - 1), :] -= np.eye(INTEGRAL_DIM)
        D = np.concatenate([Ds.reshape(N_NODES, m, -1), Dn.reshape(N_NODES, m, -1), Dq.reshape(N_NODES, m, -1)], -1)
        return D.reshape(N_NODES * (NODE_DIM + INTEGRAL_DIM), self.n_vars)

    def _node_residuals(self, v: np.ndarray) -> tuple:
        """The weighted error at each of the 20 nodes, in parts: the integral coordinates ``q``,
        the scales and weights, the attitude chart (``phi``, ``E = exp(hat(phi))``, ``R_ref``),
        the weighted residual blocks ``DR`` (3x3), ``Dx``, ``Dv``, ``Dw`` and their norms."""
        _, n, q = self.split(v)
        pv, W = self.scales, self.weights
        phi = pv[3:6] * n[:, 3:6]
        E = expm_so3(phi)
        Rr = self._ref_R[self.node_rows]
        WR = W[3:12].reshape(3, 3).T  # weights of R entries as a matrix (column-major storage)
        DR = WR * (Rr @ E - Rr)  # (20,3,3)
        Dx = W[0:3] * pv[0:3] * n[:, 0:3]
        Dv = W[12:15] * pv[6:9] * n[:, 6:9]
        Dw = W[15:18] * pv[9:12] * n[:, 9:12]
        s2 = (Dx ** 2).sum(-1) + (DR ** 2).sum((-1, -2)) + (Dv ** 2).sum(-1) + (Dw ** 2).sum(-1) + (q ** 2).sum(-1)
        return q, pv, W, phi, E, Rr, WR, DR, Dx, Dv, Dw, np.sqrt(s2 + 1e-300)

    def objective(self, v: np.ndarray) -> tuple[float, np.ndarray]:
        """Objective and its analytic gradient (n_vars,) in terms of the node variables."""
        q, pv, W, phi, E, Rr, WR, DR, Dx, Dv, Dw, phi_j = self._node_residuals(v)
        J = float(self.w_time @ phi_j)
        g = np.zeros(self.n_vars)
        c = self.w_time / phi_j  # d sqrt(s2)/d s2 * 2 = 1/phi ; times 1/2*2
        gn = np.zeros((N_NODES, NODE_DIM))
        gn[:, 0:3] = (c[:, None] * Dx * W[0:3] * pv[0:3])
        gn[:, 6:9] = (c[:, None] * Dv * W[12:15] * pv[6:9])
        gn[:, 9:12] = (c[:, None] * Dw * W[15:18] * pv[9:12])
        Jr = right_jacobian_so3(phi)  # (20,3,3)
        RE = Rr @ E
        for k in range(3):
            dRk = RE @ hat(Jr[:, :, k]) * pv[3 + k]  # d(R_ref E)/d n_theta_k
            gn[:, 3 + k] = c * np.einsum("bij,bij->b", DR, WR * dRk)
        g[N_HORIZON_SLOPES:N_HORIZON_SLOPES + N_NODES * NODE_DIM] = gn.ravel()
        g[N_HORIZON_SLOPES + N_NODES * NODE_DIM:] = (c[:, None] * q).ravel()
        lam = self.slope_effort_weight
        if lam:
            u = v[:N_HORIZON_SLOPES]
            J += 0.5 * lam * float(u @ u)
            g[:N_HORIZON_SLOPES] += lam * u
        return J, g

    def node_residual_jacobians(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per node ``j``: ``w_j / ||r_j||`` (20,), the weighted residual ``r_j`` (20, 21: position,
        the attitude matrix's 9 entries column by column, velocity, rate, integral) and its Jacobian
        (20, 24, 12) w.r.t. the node's chart coordinates (rows 18-23 zero: the integral rows are the
        identity on ``q_j``), the rotation linearised at the node."""
        q, pv, W, phi, E, Rr, WR, DR, Dx, Dv, Dw, phi_j = self._node_residuals(v)
        c = self.w_time / phi_j
        Jr = right_jacobian_so3(phi)
        RE = Rr @ E
        Jx = np.zeros((N_NODES, 24, 12))  # residual rows: x(3), R(9), v(3), w(3), ... only 18 used
        Jx[:, 0:3, 0:3] = np.diag(W[0:3] * pv[0:3])
        for k in range(3):
            Jx[:, 3:12, 3 + k] = np.swapaxes(WR * (RE @ hat(Jr[:, :, k]) * pv[3 + k]), 1, 2).reshape(N_NODES, 9)
        Jx[:, 12:15, 6:9] = np.diag(W[12:15] * pv[6:9])
        Jx[:, 15:18, 9:12] = np.diag(W[15:18] * pv[9:12])
        r = np.concatenate([Dx, np.swapaxes(DR, 1, 2).reshape(N_NODES, 9), Dv, Dw, q], 1)
        return c, r, Jx

    def objective_hessian(self, v: np.ndarray) -> np.ndarray:
        """Convex majoriser Hessian of the objective at ``v`` (n_vars, n_vars): per node
        ``w_j / ||r_j|| J_j^T J_j`` with ``J_j = d r_j / d (n_j, q_j)`` (the rotation part
        linearised at the node), the Hessian of the quadratic upper bound
        ``||r|| <= ||r_0|| / 2 + ||r||^2 / (2 ||r_0||)`` that is tight at ``v``."""
        c, _, Jx = self.node_residual_jacobians(v)
        H = np.zeros((self.n_vars, self.n_vars))
        n0 = N_HORIZON_SLOPES
        q0 = N_HORIZON_SLOPES + N_NODES * NODE_DIM
        for j in range(N_NODES):
            H[n0 + 12 * j: n0 + 12 * j + 12, n0 + 12 * j: n0 + 12 * j + 12] = c[j] * Jx[j].T @ Jx[j]
            H[q0 + 3 * j: q0 + 3 * j + 3, q0 + 3 * j: q0 + 3 * j + 3] = c[j] * np.eye(3)
        if self.slope_effort_weight:
            i = np.arange(N_HORIZON_SLOPES)
            H[i, i] += self.slope_effort_weight
        return H

    def horizon_cost(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> float:
        """The objective by single shooting: simulate the 2-period horizon from ``X0`` with
        ``slopes`` (120,) (deviation 0 at the start) and evaluate it. Non-finite runs give inf."""
        return float(self.horizon_costs(np.asarray(X0)[None], np.asarray(slopes)[None], t0)[0])

    def horizon_costs(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> np.ndarray:
        """Batched :meth:`horizon_cost`: ``X0`` (B,18), ``slopes`` (B,120) -> (B,)."""
        B = len(X0)
        traj = simulate_model(self.model, X0, periods=HORIZON_PERIODS, steps_per_period=self.K,
                        slopes=np.asarray(slopes, float).reshape(B, HORIZON_PERIODS, N_SLOPES), t0=t0, validate=False)
        X = traj.X  # (B, 2K+1, 18)
        pos_err = X[:, :-1, 0:3] - self._ref_x[None, :-1]
        I = self.dt * np.cumsum(pos_err, 1)  # I at rows 1..2K (left sum)
        rows = self.node_rows
        D = (X[:, rows] - self.X_ref[rows][None]) * self.weights
        Iq = I[:, rows - 1] * self.weights[0:3]
        phi = np.sqrt((D ** 2).sum(-1) + (Iq ** 2).sum(-1))
        J = phi @ self.w_time
        return np.where(np.isfinite(J), J, np.inf)

    # -- building and solving ------------------------------------------------------------------
    def shift(self, v: np.ndarray) -> np.ndarray:
        """The decision vector ``v`` moved on by one period, the warm start of the next window:
        the second period's slopes and nodes first, then zero slopes and the last node repeated;
        the integrals restart at the new window's start and the last one is repeated."""
        s, n, q = self.split(np.asarray(v, float))
        half = N_SEGMENTS
        slopes = np.concatenate([s[N_SLOPES:], np.zeros(N_SLOPES)])
        nodes = np.concatenate([n[half:], np.repeat(n[-1:], half, 0)])
        q = q[half:] - q[half - 1]
        return self.initial_guess(None, slopes, nodes, np.concatenate([q, np.repeat(q[-1:], half, 0)]))

    def initial_guess(self, X0: np.ndarray, slopes: np.ndarray, nodes: np.ndarray | None = None,
                      integrals: np.ndarray | None = None) -> np.ndarray:
        """Decision vector from slopes (120,), nodes (20,12) and integrals (20,3); missing parts
        are the reference (0)."""
        v = np.zeros(self.n_vars)
        v[:N_HORIZON_SLOPES] = slopes
        if nodes is not None:
            v[N_HORIZON_SLOPES:N_HORIZON_SLOPES + N_NODES * NODE_DIM] = np.asarray(nodes, float).ravel()
        if integrals is not None:
            v[N_HORIZON_SLOPES + N_NODES * NODE_DIM:] = np.asarray(integrals, float).ravel()
        return v

    def rollout_guess(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> np.ndarray:
        """Node and integral guess by simulating ``slopes`` from ``X0`` segment by segment
        (reuses the batched segment maps, 20 sequential batch-of-one evaluations are avoided by
        one horizon simulation)."""
        traj = simulate_model(self.model, np.asarray(X0)[None], periods=HORIZON_PERIODS, steps_per_period=self.K,
                        slopes=np.asarray(slopes, float).reshape(1, HORIZON_PERIODS, N_SLOPES), t0=t0, validate=False)
        X = traj.X[0]
        rows = self.node_rows
        nodes = self.state_to_chart(X[rows], rows)
        I = self.dt * np.cumsum(X[:-1, 0:3] - self._ref_x[:-1], 0)
        q = I[rows - 1] * self.weights[0:3]
        # Beyond an attitude error of 1 rad the chart's log map nears its singularity at pi (the
        # open-loop roll-out of a poor guess can tumble): from there on, start at the reference.
        far = ~np.all(np.isfinite(nodes), axis=1) | (np.linalg.norm(self.scales[3:6] * nodes[:, 3:6], axis=1) > 1.0)
        if np.any(far):
            k = int(np.flatnonzero(far)[0])
            nodes[k:] = 0.0
            q[k:] = q[k - 1] if k > 0 else 0.0
        v = self.initial_guess(X0, slopes, nodes, q)
        if not np.all(np.isfinite(v)):
            return self.initial_guess(X0, slopes)
        return v
