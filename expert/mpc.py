"""The MPC expert: a two-period horizon, one applied period, solved by multiple shooting in Drake.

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

Derivatives are supplied by the project through Drake's custom-gradient pattern (a Python
function receiving ``AutoDiffXd`` and returning ``InitializeAutoDiff(value, J @ ExtractGradient(x))``):
the defect Jacobian by batched central differences through the vectorised core (steps well above
the size of the small jumps of the map, ``model.md`` section 4), the objective gradient
analytically. The solver never differences anything itself. Values and Jacobians are cached per
``x`` so repeated evaluations at one point cost one batched simulation.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fwuav_drake.integrators import N_SEGMENTS, crouch_grossman_step, deviation_from_slopes, simulate, validate_steps_per_period
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.so3 import expm_so3, hat, vee
from fwuav_drake.state import pack_state, unpack_state, validate_state
from fwuav_drake.tracking import normalised_error, state_weights, weighted_error_norm

__all__ = [
    "MPCConfig",
    "MPCProblem",
    "MPCSolution",
    "MPCRun",
    "time_weights",
    "run_mpc",
    "so3_log",
    "right_jacobian_so3",
    "REFERENCE_OLD_WEIGHTS",
]

SOLVERS = ("snopt", "ipopt", "sqp")
FD_SCHEMES = ("central", "forward")
#: Trial step lengths 1, 1/2, ..., 1/16 of the SQP's backtracking line search.
N_LINE_SEARCH_TRIALS = 5
_DEBUG = bool(int(__import__("os").environ.get("FWUAV_MPC_DEBUG", "0")))
HORIZON_PERIODS = 2
N_CHANNELS = 6
N_SLOPES = HORIZON_PERIODS * N_SEGMENTS * N_CHANNELS  # 120
N_NODES = HORIZON_PERIODS * N_SEGMENTS  # 20
NODE_DIM = 12
INTEGRAL_DIM = 3

#: The reference's hand-tuned weights of the stored run: 15 (x), 1.5 (R entries), 5 (xdot), 1 (Omega).
REFERENCE_OLD_WEIGHTS = np.concatenate([np.full(3, 15.0), np.full(9, 1.5), np.full(3, 5.0), np.full(3, 1.0)])

# SNOPT exit codes (``info``) that can give a usable label: 1 optimality conditions satisfied;
# 3 requested accuracy could not be achieved (finite-difference noise limits the attainable
# optimality); 32 major iterations limit (the reference accepts fmincon's iteration-limit exit
# too, as long as the objective is below the threshold). Feasibility is checked separately.
SNOPT_ACCEPTED_INFO = (1, 3, 32)


def time_weights(n: int = N_NODES) -> np.ndarray:
    """``logspace(-0.5, 1, n)`` normalised to sum to one."""
    w = np.logspace(-0.5, 1.0, n)
    return w / w.sum()


def so3_log(R: np.ndarray) -> np.ndarray:
    """``vee(log R)`` [rad] for rotations ``R`` (..., 3, 3) with angle below pi."""
    R = np.asarray(R, dtype=float)
    tr = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(tr)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    k = np.where(small, 0.5 + th * th / 12.0, ths / (2.0 * np.sin(ths)))
    return k[..., None] * vee(R - np.swapaxes(R, -1, -2))


def right_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian ``J_r`` with ``exp(hat(phi + e)) = exp(hat(phi)) exp(hat(J_r(phi) e)) + O(e^2)``."""
    phi = np.asarray(phi, dtype=float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    t = np.sqrt(t2)
    small = t2 < 1e-8
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts ** 3))
    P = hat(phi)
    return np.eye(3) - a[..., None, None] * P + b[..., None, None] * (P @ P)


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the MPC expert.

    Attributes:
        solver: ``"sqp"`` (default: the project's Gauss-Newton SQP, see :meth:`MPCProblem.solve_sqp`),
            ``"snopt"`` or ``"ipopt"`` (each started from the SQP point, see ``sqp_warm_start_iterations``).
        weights: 18 state weights ``W`` on the raw state; None means ``1/PV`` of the orbit.
        slope_bound_factor: bound ``|u| <= factor * f`` [rad/s] (0.5 by ``decisions.md``).
        major_iterations_limit: SQP iteration limit (solver "sqp"); SNOPT "Major iterations limit" and
            IPOPT ``max_iter`` for those solvers.
        major_optimality_tolerance: SNOPT "Major optimality tolerance" (IPOPT ``tol``).
        major_feasibility_tolerance: SNOPT "Major feasibility tolerance" (IPOPT
            ``constr_viol_tol``); defects are in units of ``PV``.
        fd_step_node: central-difference step on node coordinates [units of ``PV``].
        fd_step_slope: central-difference step on a slope [rad/s].
        fd_scheme: defect Jacobian by ``"central"`` differences (default: two simulations per
            column) or ``"forward"`` ones (one; first-order error at these large steps: on 20 bench
            problems ~10 % less time, more SQP iterations, costs +0.4 % median, up to +14 %).
        attempts: solves per MPC period before it is flagged as failed (first guess + retries).
        cost_threshold: acceptance requires a finite objective below this value.
        min_evaluations: acceptance requires at least this many problem evaluations (the analogue
            of the reference's minimum iteration count: the solver really moved).
        max_defect: acceptance requires the largest shooting defect below this [units of PV].
        retry_scale: retries perturb the guess by ``retry_scale * U(-1, 1) * bound`` (period 1,
            all slopes) or half of it on the second half (later periods), as the reference does.
        steps_per_period: CG4 steps per period (a multiple of 10).
        sqp_trust_slope: largest slope change per Gauss-Newton SQP iteration [rad/s].
        sqp_step_tolerance: SQP convergence: largest slope change of a lightly damped full step [rad/s].
        sqp_regularisation: initial Levenberg-Marquardt damping on the slopes in the SQP's QP.
        sqp_warm_start_iterations: SQP iterations run before SNOPT/IPOPT (0: none).
        sqp_cost_tolerance: SQP convergence: relative change of the objective in a full step at a
            feasible point.
        sqp_chord_slope: after a full SQP step that moved no slope by more than this [rad/s], the
            next iteration keeps the defect Jacobian (a chord step); 0 recomputes it every time.
    """

    solver: str = "sqp"
    weights: tuple[float, ...] | None = None
    slope_bound_factor: float = 0.5
    major_iterations_limit: int = 30
    major_optimality_tolerance: float = 1e-5
    major_feasibility_tolerance: float = 1e-4
    fd_step_node: float = 1e-2
    fd_step_slope: float = 3e-2
    fd_scheme: str = "central"
    attempts: int = 3
    cost_threshold: float = 2.0
    min_evaluations: int = 2
    max_defect: float = 1e-2
    retry_scale: float = 1e-2
    steps_per_period: int = 100
    sqp_trust_slope: float = 2.0
    sqp_step_tolerance: float = 1e-3
    sqp_regularisation: float = 1e-3
    sqp_warm_start_iterations: int = 30
    sqp_cost_tolerance: float = 1e-4
    sqp_chord_slope: float = 0.3

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown MPC solver {self.solver!r}; expected one of {SOLVERS}")
        if self.fd_scheme not in FD_SCHEMES:
            raise ValueError(f"unknown finite-difference scheme {self.fd_scheme!r}; expected one of {FD_SCHEMES}")
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=float)
            if w.shape != (18,) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError(f"MPC weights must be 18 non-negative finite numbers, got {self.weights!r}")
            object.__setattr__(self, "weights", tuple(float(v) for v in w))
        validate_steps_per_period(self.steps_per_period)
        for name in ("slope_bound_factor", "major_optimality_tolerance", "major_feasibility_tolerance",
                     "fd_step_node", "fd_step_slope", "cost_threshold", "max_defect"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MPC setting {name} must be positive and finite, got {v}")
        if self.attempts < 1 or self.major_iterations_limit < 1:
            raise ValueError("attempts and major_iterations_limit must be at least 1")

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["weights"] = None if self.weights is None else list(self.weights)
        return d


@dataclass(frozen=True, eq=False)
class MPCSolution:
    """One MPC solve.

    Attributes:
        slopes: (120,) optimal slopes [rad/s] of the horizon (the first 60 are applied).
        nodes: (20, 12) chart coordinates of the predicted states at the segment ends.
        integrals: (20, 3) ``W_x I`` at the segment ends.
        cost: objective at the solution (the simulated one, recomputed by single shooting).
        accepted: passed the acceptance rule (status, finite cost below threshold, evaluations).
        status: solver status text (e.g. ``"snopt info 1"``).
        solve_s: wall time of all attempts [s].
        attempts: attempts made.
        evaluations: problem evaluations (batched simulations) of the accepted/last attempt.
        max_defect: largest defect at the solution [units of PV].
    """

    slopes: np.ndarray
    nodes: np.ndarray
    integrals: np.ndarray
    cost: float
    accepted: bool
    status: str
    solve_s: float
    attempts: int
    evaluations: int
    max_defect: float


class MPCProblem:
    """The horizon problem of one orbit; :meth:`solve` optimises from a period-start state.

    Args:
        orbit: the hover orbit (reference motion, model, ``PV``).
        config: solver and problem settings.
    """

    def __init__(self, orbit: HoverOrbit, config: MPCConfig | None = None) -> None:
        self.orbit = orbit
        self.config = config or MPCConfig()
        self.model = orbit.model()
        K = self.config.steps_per_period
        self.K = K
        self.per_seg = K // N_SEGMENTS
        self.T = orbit.period
        self.dt = self.T / K
        self.h = self.T / N_SEGMENTS
        self.X_ref = orbit.reference_states(K, periods=HORIZON_PERIODS)  # (2K+1, 18)
        ref = unpack_state(self.X_ref)
        self._ref_x, self._ref_R, self._ref_v, self._ref_w = ref
        self.scales = np.asarray(orbit.scales, dtype=float)
        self.weights = state_weights(self.scales) if self.config.weights is None else np.asarray(self.config.weights)
        self.w_time = time_weights(N_NODES)
        self.bound = self.config.slope_bound_factor * orbit.frequency
        self.node_rows = self.per_seg * np.arange(1, N_NODES + 1)  # reference rows of the nodes
        self.n_vars = N_SLOPES + N_NODES * (NODE_DIM + INTEGRAL_DIM)
        self._pv_node = np.concatenate([self.scales[0:3], self.scales[3:6], self.scales[6:9], self.scales[9:12]])
        self.evaluations = 0
        self.extra_snopt: dict[str, Any] = {}
        self._defect_cache: dict = {}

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
        c = self.config
        # The deviation step is h times the slope step, so the chained Jacobian column of a slope
        # equals the central difference of the whole defect vector in that slope exactly.
        parts = ([np.full(NODE_DIM, c.fd_step_node), np.full(N_CHANNELS, self.h * c.fd_step_slope)]
                 if with_state else [])
        return np.concatenate(parts + [np.full(N_CHANNELS, c.fd_step_slope)])

    def _integrate_segments(self, X: np.ndarray, d: np.ndarray, r: np.ndarray, seg: np.ndarray,
                            t0: float) -> np.ndarray:
        """One batched simulation of segment starts ``X`` (B,18) with start deviations ``d`` (B,6)
        and slopes ``r`` (B,6) over their segments ``seg`` (B,); returns (B,15): the chart
        coordinates of each end state (around the next node's reference) and ``W_x dI``."""
        t_start = t0 + seg * self.h
        row0 = seg * self.per_seg
        integ = np.zeros((len(X), 3))
        with np.errstate(all="ignore"):
            for i in range(self.per_seg):
                integ += self.dt * (X[:, 0:3] - self._ref_x[row0 + i])  # left Riemann sum
                X = crouch_grossman_step(self.model, t_start + i * self.dt, X, self.dt, d + r * (i * self.dt), r)
            Y = np.concatenate([self.state_to_chart(X, row0 + self.per_seg), integ * self.weights[0:3]], -1)
        self.evaluations += 1
        return Y

    def nominal_segment_maps(self, X0: np.ndarray, t0: float, slopes: np.ndarray, nodes: np.ndarray) -> np.ndarray:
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
                                     a.reshape(-1, N_CHANNELS), seg, t0)
        return Y.reshape(m, N_NODES, -1)

    def _fd_plan(self, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows of one segment's difference batch: ``signs`` (n_rows, n_cols), row 0 the
        nominal point and each other row one column perturbed by +-1 step; and ``weights``
        (n_cols, n_rows) with ``column = weights @ rows / step``: ``(f+ - f-)/2`` (central) or
        ``f+ - f0`` (forward)."""
        two_sided = np.full(n_cols, self.config.fd_scheme == "central")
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
                     jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Evaluate the 20 segment maps (and their Jacobians) in one batched simulation.

        Segment 0 starts at ``X0``; segment ``k >= 1`` at ``chart_to_state(nodes[k-1])``. The
        deviation at segment ``k``'s start is ``h * sum_{j<k} slopes[j]``.

        Returns ``(Y, J0, J)``: ``Y`` (20, 15) the chart coordinates of each segment's end state
        (around the next node's reference) and ``W_x dI``; ``J0`` (15, 6) d Y_0 / d slopes_0;
        ``J`` (19, 15, 24) d Y_k / d (node_{k-1}, delta_k, slopes_k) for k >= 1.
        """
        if not jacobian:
            return self.nominal_segment_maps(X0, t0, slopes[None], nodes[None])[0], None, None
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
                                        np.concatenate(seg_index), t0)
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
        s = v[:N_SLOPES]
        n = v[N_SLOPES:N_SLOPES + N_NODES * NODE_DIM].reshape(N_NODES, NODE_DIM)
        q = v[N_SLOPES + N_NODES * NODE_DIM:].reshape(N_NODES, INTEGRAL_DIM)
        return s, n, q

    def _defects_from_maps(self, v: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Defects (300,) of decision vector ``v`` from its segment maps ``Y`` (20, 15)."""
        _, n, q = self.split(v)
        q_prev = np.concatenate([np.zeros((1, 3)), q[:-1]], 0)
        return np.concatenate([n - Y[:, :NODE_DIM], q - q_prev - Y[:, NODE_DIM:]], -1).ravel()

    def defects_many(self, V: np.ndarray, X0: np.ndarray, t0: float) -> np.ndarray:
        """Defects (m, 300) of ``m`` decision vectors ``V`` (m, n_vars) in one batched simulation."""
        V = np.atleast_2d(np.asarray(V, float))
        parts = [self.split(v) for v in V]
        Y = self.nominal_segment_maps(X0, t0, np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts]))
        C = np.stack([self._defects_from_maps(v, y) for v, y in zip(V, Y)])
        self._remember_defects(V, C, X0, t0)
        return C

    def _remember_defects(self, V: np.ndarray, C: np.ndarray, X0: np.ndarray, t0: float) -> None:
        """Keep the defects of the last evaluation's points (exact-match cache: the final check
        of a solve re-asks for the SQP's last trial point)."""
        ctx = (np.asarray(X0, float).tobytes(), float(t0))
        self._defect_cache = {(ctx, v.tobytes()): c.copy() for v, c in zip(V, C)}

    def defects(self, v: np.ndarray, X0: np.ndarray, t0: float, jacobian: bool = True
                ) -> tuple[np.ndarray, np.ndarray | None]:
        """Defects (300,) and their Jacobian (300, n_vars) w.r.t. the decision vector."""
        v = np.asarray(v, float)
        if not jacobian:
            key = ((np.asarray(X0, float).tobytes(), float(t0)), v.tobytes())
            cached = self._defect_cache.get(key)
            if cached is not None:
                return cached.copy(), None
            return self.defects_many(v[None], X0, t0)[0], None
        s, n, q = self.split(v)
        Y, J0, J = self.segment_maps(X0, t0, s, n, True)
        c = self._defects_from_maps(v, Y)
        self._remember_defects(v[None], c[None], X0, t0)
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
        return c.ravel(), D.reshape(N_NODES * (NODE_DIM + INTEGRAL_DIM), self.n_vars)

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
        g[N_SLOPES:N_SLOPES + N_NODES * NODE_DIM] = gn.ravel()
        g[N_SLOPES + N_NODES * NODE_DIM:] = (c[:, None] * q).ravel()
        return J, g

    def objective_hessian(self, v: np.ndarray) -> np.ndarray:
        """Convex majoriser Hessian of the objective at ``v`` (n_vars, n_vars): per node
        ``w_j / ||r_j|| J_j^T J_j`` with ``J_j = d r_j / d (n_j, q_j)`` (the rotation part
        linearised at the node), the Hessian of the quadratic upper bound
        ``||r|| <= ||r_0|| / 2 + ||r||^2 / (2 ||r_0||)`` that is tight at ``v``."""
        q, pv, W, phi, E, Rr, WR, DR, Dx, Dv, Dw, phi_j = self._node_residuals(v)
        c = self.w_time / phi_j
        Jr = right_jacobian_so3(phi)
        RE = Rr @ E
        H = np.zeros((self.n_vars, self.n_vars))
        n0 = N_SLOPES
        q0 = N_SLOPES + N_NODES * NODE_DIM
        for j in range(N_NODES):
            Jx = np.zeros((24, 12))  # residual rows: x(3), R(9), v(3), w(3), ... only 18 used
            Jx[0:3, 0:3] = np.diag(W[0:3] * pv[0:3])
            for k in range(3):
                Jx[3:12, 3 + k] = (WR * (RE[j] @ hat(Jr[j][:, k]) * pv[3 + k])).T.ravel()
            Jx[12:15, 6:9] = np.diag(W[12:15] * pv[6:9])
            Jx[15:18, 9:12] = np.diag(W[15:18] * pv[9:12])
            H[n0 + 12 * j: n0 + 12 * j + 12, n0 + 12 * j: n0 + 12 * j + 12] = c[j] * Jx.T @ Jx
            H[q0 + 3 * j: q0 + 3 * j + 3, q0 + 3 * j: q0 + 3 * j + 3] = c[j] * np.eye(3)
        return H

    def horizon_cost(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> float:
        """The objective by single shooting: simulate the 2-period horizon from ``X0`` with
        ``slopes`` (120,) (deviation 0 at the start) and evaluate it. Non-finite runs give inf."""
        return float(self.horizon_costs(np.asarray(X0)[None], np.asarray(slopes)[None], t0)[0])

    def horizon_costs(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> np.ndarray:
        """Batched :meth:`horizon_cost`: ``X0`` (B,18), ``slopes`` (B,120) -> (B,)."""
        B = len(X0)
        traj = simulate(self.model, X0, periods=HORIZON_PERIODS, steps_per_period=self.K,
                        slopes=np.asarray(slopes, float).reshape(B, HORIZON_PERIODS, 60), t0=t0, validate=False)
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
    def initial_guess(self, X0: np.ndarray, slopes: np.ndarray, nodes: np.ndarray | None = None,
                      integrals: np.ndarray | None = None) -> np.ndarray:
        """Decision vector from slopes (120,), nodes (20,12) and integrals (20,3); missing parts
        are the reference (0)."""
        v = np.zeros(self.n_vars)
        v[:N_SLOPES] = slopes
        if nodes is not None:
            v[N_SLOPES:N_SLOPES + N_NODES * NODE_DIM] = np.asarray(nodes, float).ravel()
        if integrals is not None:
            v[N_SLOPES + N_NODES * NODE_DIM:] = np.asarray(integrals, float).ravel()
        return v

    def rollout_guess(self, X0: np.ndarray, slopes: np.ndarray, t0: float = 0.0) -> np.ndarray:
        """Node and integral guess by simulating ``slopes`` from ``X0`` segment by segment
        (reuses the batched segment maps, 20 sequential batch-of-one evaluations are avoided by
        one horizon simulation)."""
        traj = simulate(self.model, np.asarray(X0)[None], periods=HORIZON_PERIODS, steps_per_period=self.K,
                        slopes=np.asarray(slopes, float).reshape(1, HORIZON_PERIODS, 60), t0=t0, validate=False)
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

    def _build(self, X0: np.ndarray, t0: float):
        from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
        from pydrake.solvers import MathematicalProgram

        prog = MathematicalProgram()
        v = prog.NewContinuousVariables(self.n_vars, "v")
        cache: dict[str, Any] = {"key": None}

        def values(x: np.ndarray):
            key = x.tobytes()
            if cache["key"] != key:
                c, Dc = self.defects(x, X0, t0, jacobian=True)
                cache.update(key=key, c=c, Dc=Dc)
            return cache["c"], cache["Dc"]

        def CalcDefects(x):
            if x.dtype == float:
                return values(np.asarray(x, float))[0]
            xv = ExtractValue(x).ravel()
            c, Dc = values(xv)
            return InitializeAutoDiff(c, Dc @ ExtractGradient(x)).ravel()

        def CalcObjective(x):
            if x.dtype == float:
                return self.objective(np.asarray(x, float))[0]
            xv = ExtractValue(x).ravel()
            J, g = self.objective(xv)
            return InitializeAutoDiff(np.array([J]), g[None] @ ExtractGradient(x))[0, 0]

        n_def = N_NODES * (NODE_DIM + INTEGRAL_DIM)
        prog.AddConstraint(CalcDefects, np.zeros(n_def), np.zeros(n_def), v, description="shooting defects")
        prog.AddCost(CalcObjective, v, description="MPC objective")
        A = np.zeros((12, self.n_vars))
        for p in range(HORIZON_PERIODS):
            for s in range(N_SEGMENTS):
                A[6 * p: 6 * p + 6, 6 * (p * N_SEGMENTS + s): 6 * (p * N_SEGMENTS + s) + 6] = np.eye(6)
        prog.AddLinearEqualityConstraint(A, np.zeros(12), v)
        prog.AddBoundingBoxConstraint(-self.bound * np.ones(N_SLOPES), self.bound * np.ones(N_SLOPES), v[:N_SLOPES])
        return prog, v

    def _solver_and_options(self):
        from pydrake.solvers import IpoptSolver, SnoptSolver, SolverOptions

        c = self.config
        opts = SolverOptions()
        if c.solver == "snopt":
            solver = SnoptSolver()
            sid = solver.solver_id()
            opts.SetOption(sid, "Major iterations limit", int(c.major_iterations_limit))
            opts.SetOption(sid, "Major optimality tolerance", float(c.major_optimality_tolerance))
            opts.SetOption(sid, "Major feasibility tolerance", float(c.major_feasibility_tolerance))
            opts.SetOption(sid, "Minor feasibility tolerance", float(c.major_feasibility_tolerance))
            opts.SetOption(sid, "Iterations limit", 100000)
            opts.SetOption(sid, "Verify level", -1)  # no derivative check by differences in the solver
            for k, val in self.extra_snopt.items():
                opts.SetOption(sid, k, val)
        else:
            solver = IpoptSolver()
            sid = solver.solver_id()
            opts.SetOption(sid, "max_iter", int(c.major_iterations_limit))
            opts.SetOption(sid, "tol", float(c.major_optimality_tolerance))
            opts.SetOption(sid, "constr_viol_tol", float(c.major_feasibility_tolerance))
            opts.SetOption(sid, "hessian_approximation", "limited-memory")
            opts.SetOption(sid, "print_level", 0)
            if c.sqp_warm_start_iterations > 0:  # start close to the SQP point, not far inside the bounds
                opts.SetOption(sid, "mu_init", 1e-6)
                opts.SetOption(sid, "warm_start_init_point", "yes")
                opts.SetOption(sid, "bound_push", 1e-8)
                opts.SetOption(sid, "bound_frac", 1e-8)
        if not solver.available() or not solver.enabled():
            raise RuntimeError(f"the {c.solver} solver is not available in this Drake build")
        return solver, opts

    def solve_sqp(self, X0: np.ndarray, guess: np.ndarray, t0: float = 0.0) -> tuple[np.ndarray, str, bool, int]:
        """Gauss-Newton SQP on the same NLP (the project's fast solver).

        Each iteration takes the objective's Hessian model (:meth:`objective_hessian`), solves the
        QP (Clarabel through ``MathematicalProgram``) with the linearised defects, the zero-sum and
        the bound constraints, and backtracks on the l1 merit ``J + mu ||c||_1``. The defect
        Jacobian (batched central differences, the expensive part) is recomputed only when the
        last step was long or shortened by the line search; after a full short step the previous
        Jacobian is kept (a chord step, one cheap nominal evaluation), and it is refreshed as soon
        as a chord step fails to descend. Converged: feasible to the tolerance and the objective
        changed by less than ``sqp_cost_tolerance`` (relative) in a full step, or a lightly damped
        full step moves no slope by more than ``sqp_step_tolerance``, or no descent is left.
        """
        from pydrake.solvers import ClarabelSolver

        c_cfg = self.config
        v = np.asarray(guess, float).copy()
        e0 = self.evaluations
        A = self._zero_sum_matrix()
        qp_solver = ClarabelSolver()
        mu = 1.0
        status, ok = "sqp iteration limit", False
        it_limit = True
        rho = c_cfg.sqp_regularisation
        c, C = self.defects(v, X0, t0, jacobian=True)
        fresh = True  # C was computed at v
        J, g = self.objective(v)
        for it in range(c_cfg.major_iterations_limit):
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(C))):
                status = "sqp non-finite defects"
                it_limit = False
                break
            H0 = self.objective_hessian(v)
            h0 = float(np.sum(np.abs(c)))
            accepted_step = False
            step = None
            tries = 0
            while tries < 4:
                reg = np.full(self.n_vars, 1e-8)
                reg[:N_SLOPES] = rho
                step, lam, qp_status = self._sqp_qp(H0 + np.diag(reg), g, C, c, A, v, qp_solver)
                if step is None:
                    status = f"sqp QP failed ({qp_status})"
                    it_limit = False
                    break
                mu = max(mu, 2.0 * float(np.max(np.abs(lam))) if lam.size else mu)
                merit0 = J + mu * h0
                # Backtracking on the l1 merit, every trial length in ONE batched simulation (the
                # batched core costs about the same for 20 and 100 states); the longest trial that
                # descends is taken, as a sequential backtracking would.
                alphas = 0.5 ** np.arange(N_LINE_SEARCH_TRIALS)
                trials = v[None] + alphas[:, None] * step[None]
                cts = self.defects_many(trials, X0, t0)
                for alpha, vt, ct in zip(alphas, trials, cts):
                    Jt = self.objective(vt)[0]
                    mt = Jt + mu * np.sum(np.abs(ct))
                    if _DEBUG:
                        print(f"   it {it} {'fresh' if fresh else 'chord'} rho {rho:.1e} alpha {alpha}: "
                              f"max|c| {np.max(np.abs(ct)):.2e} (from {np.max(np.abs(c)):.2e}), J {Jt:.6f} "
                              f"merit {mt:.6f} (from {merit0:.6f}) |da| {np.max(np.abs(step[:N_SLOPES])):.2e}")
                    if np.isfinite(mt) and mt < merit0:
                        accepted_step = True
                        break
                if accepted_step:
                    break
                if not fresh:  # a stale Jacobian may be the reason: refresh it before damping more
                    c, C = self.defects(v, X0, t0, jacobian=True)
                    fresh = True
                    continue
                tries += 1
                rho = min(rho * 100.0, 1e4)  # no descent: damp the slopes much more and re-solve the QP
            if accepted_step:
                # Damp the slope step more after a shortened step, less after a full one.
                rho = max(rho / 3.0, 1e-7) if alpha == 1.0 else min(rho * 10.0, 1e4)
            if step is None:
                break
            if not accepted_step:
                # No merit descent left: converged if feasible to the tolerance (the defects cannot
                # go much below the size of the map's small jumps).
                ok = bool(it > 0 and np.max(np.abs(c)) <= c_cfg.major_feasibility_tolerance)
                status = "sqp converged (no further descent)" if ok else "sqp no descent step"
                it_limit = False
                break
            v = vt.copy()
            if _DEBUG:
                print(f"  accepted it {it}: J {Jt:.6f} max|c| {np.max(np.abs(ct)):.2e} horizon cost "
                      f"{self.horizon_cost(X0, _project_zero_sum(np.clip(v[:N_SLOPES], -self.bound, self.bound)), t0):.6f}")
            da = float(np.max(np.abs(step[:N_SLOPES])))
            feasible = bool(np.max(np.abs(ct)) <= c_cfg.major_feasibility_tolerance)
            small = rho <= 1e-2 and alpha == 1.0 and da <= c_cfg.sqp_step_tolerance and feasible
            flat = alpha == 1.0 and feasible and abs(Jt - J) <= c_cfg.sqp_cost_tolerance * max(abs(Jt), 1e-12)
            if small or flat:
                status, ok = "sqp converged", True
                it_limit = False
                break
            if alpha == 1.0 and da <= c_cfg.sqp_chord_slope:
                c, fresh = ct, False  # chord step next: keep C
            else:
                c, C = self.defects(v, X0, t0, jacobian=True)
                fresh = True
            J, g = self.objective(v)
        if it_limit:  # like SNOPT's iteration-limit exit: usable if feasible (cost is checked by the caller)
            ok = bool(np.all(np.isfinite(c)) and np.max(np.abs(c)) <= c_cfg.major_feasibility_tolerance)
        return v, status, ok, self.evaluations - e0

    def _sqp_qp(self, H, g, C, c, A, v, qp_solver):
        from pydrake.solvers import MathematicalProgram

        t = self.config.sqp_trust_slope
        lo = np.maximum(-self.bound - v[:N_SLOPES], -t)
        hi = np.minimum(self.bound - v[:N_SLOPES], t)
        prog = MathematicalProgram()
        d = prog.NewContinuousVariables(self.n_vars, "d")
        prog.AddQuadraticCost(H, g, d, is_convex=True)
        lin = prog.AddLinearEqualityConstraint(C, -c, d)
        prog.AddLinearEqualityConstraint(A, -A @ v, d)
        lb = np.full(self.n_vars, -np.inf)
        ub = np.full(self.n_vars, np.inf)
        lb[:N_SLOPES], ub[:N_SLOPES] = lo, hi
        prog.AddBoundingBoxConstraint(lb, ub, d)
        res = qp_solver.Solve(prog)
        if not res.is_success():
            return None, None, res.get_solution_result().name
        return res.GetSolution(d), res.GetDualSolution(lin), "ok"

    def _zero_sum_matrix(self) -> np.ndarray:
        A = np.zeros((12, self.n_vars))
        for p in range(HORIZON_PERIODS):
            for s in range(N_SEGMENTS):
                A[6 * p: 6 * p + 6, 6 * (p * N_SEGMENTS + s): 6 * (p * N_SEGMENTS + s) + 6] = np.eye(6)
        return A

    def solve_once(self, X0: np.ndarray, guess: np.ndarray, t0: float = 0.0) -> tuple[np.ndarray, str, bool, int]:
        """One solver run from the decision-vector ``guess``; returns (solution, status, ok, evals)."""
        if self.config.solver == "sqp":
            return self.solve_sqp(X0, guess, t0)
        e_start = self.evaluations
        if self.config.sqp_warm_start_iterations > 0:
            # A few Gauss-Newton SQP iterations bring the guess close to feasibility and optimality
            # cheaply; SNOPT/IPOPT then finish (their quasi-Newton Hessian needs many iterations
            # from a poor point).
            sqp_cfg = replace(self.config, major_iterations_limit=self.config.sqp_warm_start_iterations)
            saved, self.config = self.config, sqp_cfg
            try:
                guess, _, _, _ = self.solve_sqp(X0, guess, t0)
            finally:
                self.config = saved
        prog, v = self._build(X0, t0)
        solver, opts = self._solver_and_options()
        res = solver.Solve(prog, guess, opts)
        x = res.GetSolution(v)
        if self.config.solver == "snopt":
            info = int(res.get_solver_details().info)
            status = f"snopt info {info}"
            ok = info in SNOPT_ACCEPTED_INFO
        else:
            status = f"ipopt {res.get_solution_result().name}"
            ok = bool(res.is_success())
        return np.asarray(x, float), status, ok, self.evaluations - e_start

    def solve(self, X0: np.ndarray, *, guess_slopes: np.ndarray | None = None, guess_nodes: np.ndarray | None = None,
              guess_integrals: np.ndarray | None = None, t0: float = 0.0, rng: np.random.Generator | None = None, first_period: bool = True) -> MPCSolution:
        """Solve the horizon problem from the period-start state ``X0`` (18,).

        ``guess_slopes`` (120,) warm-starts the slopes (zero by default); the nodes start from a
        roll-out of the guess (or ``guess_nodes``). A failed attempt is retried from a perturbed
        guess drawn from ``rng`` (seeded by the caller for reproducibility). The returned solution
        has ``accepted=False`` if every attempt failed the acceptance rule.
        """
        X0 = validate_state(np.asarray(X0, dtype=float), name="MPC initial state")[0]
        c = self.config
        rng = np.random.default_rng(0) if rng is None else rng
        base = np.zeros(N_SLOPES) if guess_slopes is None else np.asarray(guess_slopes, float).copy()
        if base.shape != (N_SLOPES,) or not np.all(np.isfinite(base)):
            raise ValueError(f"guess_slopes must be 120 finite numbers, got shape {base.shape}")
        base = _project_zero_sum(np.clip(base, -self.bound, self.bound))
        t_start = time.perf_counter()
        best = None
        for attempt in range(1, c.attempts + 1):
            slopes = base.copy()
            if attempt > 1:
                noise = rng.uniform(-1.0, 1.0, N_SLOPES) * self.bound
                if first_period:
                    slopes = c.retry_scale * noise
                else:
                    slopes[60:] = 0.5 * c.retry_scale * noise[60:]
                slopes = _project_zero_sum(slopes)
            if guess_nodes is not None and attempt == 1:
                guess = self.initial_guess(X0, slopes, guess_nodes, guess_integrals)
            else:
                guess = self.rollout_guess(X0, slopes, t0)
            x, status, ok, n_eval = self.solve_once(X0, guess, t0)
            s, n, q = self.split(x)
            s = _project_zero_sum(np.clip(s, -self.bound, self.bound))
            cost = self.horizon_cost(X0, s, t0) if np.all(np.isfinite(s)) else np.inf
            max_def = float(np.max(np.abs(self.defects(x, X0, t0, jacobian=False)[0]))) if np.all(np.isfinite(x)) else np.inf
            accepted = bool(ok and np.isfinite(cost) and cost < c.cost_threshold and n_eval >= c.min_evaluations
                            and max_def <= c.max_defect)
            sol = dict(slopes=s, nodes=n, integrals=q, cost=float(cost), accepted=accepted, status=status,
                       attempts=attempt, evaluations=n_eval, max_defect=max_def)
            if best is None or (accepted and not best["accepted"]) or (
                    accepted == best["accepted"] and sol["cost"] < best["cost"]):
                best = sol
            if accepted:
                break
        best["attempts"] = attempt
        return MPCSolution(solve_s=time.perf_counter() - t_start, **best)


def _project_zero_sum(slopes: np.ndarray) -> np.ndarray:
    """Subtract each channel's mean slope per period (120,) so that each period sums to zero."""
    s = np.asarray(slopes, float).reshape(HORIZON_PERIODS, N_SEGMENTS, N_CHANNELS)
    return (s - s.mean(1, keepdims=True)).ravel()


@dataclass(frozen=True, eq=False)
class MPCRun:
    """A receding-horizon run.

    Attributes:
        slopes: (P, 60) applied slopes [rad/s] per period.
        states: (P K + 1, 18) applied trajectory on the integration grid.
        period_start_states: (P + 1, 18) states at the period boundaries.
        period_errors: (P + 1,) weighted 18-dim error ``||W (X - X_d)||`` (no integral term) at
            t = 0 and each period end (with the MPC's weights).
        normalised_errors: (P + 1, 12) normalised 12-dim error at the period boundaries.
        solutions: the P :class:`MPCSolution` (status, time, cost, acceptance of every solve).
    """

    slopes: np.ndarray
    states: np.ndarray
    period_start_states: np.ndarray
    period_errors: np.ndarray
    normalised_errors: np.ndarray
    solutions: tuple[MPCSolution, ...] = field(default_factory=tuple)

    @property
    def accepted(self) -> np.ndarray:
        return np.array([s.accepted for s in self.solutions])

    @property
    def solve_times(self) -> np.ndarray:
        return np.array([s.solve_s for s in self.solutions])

    @property
    def statuses(self) -> list[str]:
        return [s.status for s in self.solutions]


def run_mpc(x0: np.ndarray, periods: int = 3, *, orbit: HoverOrbit | None = None, config: MPCConfig | None = None,
            problem: MPCProblem | None = None, rng: np.random.Generator) -> MPCRun:
    """Receding-horizon MPC from the period-start state ``x0`` (18,).

    Each period: solve the 2-period problem, apply its first 60 slopes open loop for one period
    from the true state (the core's closed-loop period,
    :func:`fwuav_drake.closed_loop_period.advance_period`, with the slopes as given: the solver's are
    already projected and clipped), warm-start the next solve by shifting the solution one period
    (second half forward, zeros after; nodes likewise). ``rng`` draws the perturbed guesses of the
    retries (:meth:`MPCProblem.solve`); pass ``np.random.default_rng(seed)``.
    """
    from fwuav_drake.closed_loop_period import OK, PeriodSettings, advance_period

    if problem is None:
        if orbit is None:
            raise ValueError("run_mpc needs an orbit or a problem")
        problem = MPCProblem(orbit, config)
    p = problem
    X = validate_state(np.asarray(x0, dtype=float), name="MPC initial state")[0]
    if int(periods) != periods or periods < 1:
        raise ValueError(f"periods must be a positive integer, got {periods}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"run_mpc needs rng, a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    as_given = PeriodSettings(steps_per_period=p.K, zero_sum_projection=False, clip=False)
    guess_s = guess_n = guess_q = None
    states, starts, applied, sols = [X[None]], [X], [], []
    delta = np.zeros(N_CHANNELS)
    for P in range(int(periods)):
        sol = p.solve(X, guess_slopes=guess_s, guess_nodes=guess_n, guess_integrals=guess_q, t0=P * p.T, rng=rng,
                      first_period=(P == 0))
        sols.append(sol)
        u = sol.slopes[:60]
        out = advance_period(p.model, X[None], delta[None], period_index=P, settings=as_given,
                             reference_state=p.orbit.X0, scales=p.scales, slopes=u[None], record_every=1)
        delta = out.deviation[0]
        X = out.X[0]
        states.append(out.trajectory.X[0, 1:])
        starts.append(X)
        applied.append(u)
        guess_s = np.concatenate([sol.slopes[60:], np.zeros(60)])
        guess_n = np.concatenate([sol.nodes[N_SEGMENTS:], np.repeat(sol.nodes[-1:], N_SEGMENTS, 0)])
        q = sol.integrals[N_SEGMENTS:] - sol.integrals[N_SEGMENTS - 1]  # the integral restarts each window
        guess_q = np.concatenate([q, np.repeat(q[-1:], N_SEGMENTS, 0)])
        if out.status[0] != OK:
            raise RuntimeError(f"the applied simulation diverged in period {P + 1}")
    starts_a = np.asarray(starts)
    X_d0 = p.orbit.X0
    errs = weighted_error_norm(starts_a, X_d0[None], weights=p.weights)
    return MPCRun(slopes=np.asarray(applied), states=np.concatenate(states), period_start_states=starts_a,
                  period_errors=errs, normalised_errors=normalised_error(starts_a, X_d0[None], p.scales),
                  solutions=tuple(sols))
