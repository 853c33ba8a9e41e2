"""The real-time iteration of the MPC expert (``MPCConfig(mode="rti")``): prepared Gauss-Newton
steps and one feedback QP per flapping period.

Each period has two phases, as in the real-time iteration of acados and its relatives:

* **Preparation** (during the period before, while the slopes decided at its start are flown):
  predict the next period-start state by simulating the prediction model over the applied period
  (one state, one period), shift the last solution one period
  (:meth:`expert.mpc_shooting.ShootingProblem.shift`), and linearise there: the defects, their
  Jacobian (by ``rti_fd_scheme``: tangent sensitivities by default, :mod:`expert.segment_tangents`;
  or one batched simulation of difference rows,
  :func:`expert.initial_sensitivity.defects_with_initial_sensitivity`, which also gives the
  defects' sensitivity to the chart of the initial state), the objective's gradient and its
  Gauss-Newton Hessian model; then condense the QP over the 300 node and integral coordinates
  (:mod:`expert.condensed_qp`) with the initial state's chart as its parameter. The Jacobian is
  fresh every ``rti_jacobian_every``-th period; in between the previous preparation's segment
  Jacobians are shifted by a period like the solution
  (:func:`expert.initial_sensitivity.shifted_segment_jacobians`).
  Then ``rti_preparation_iterations`` Gauss-Newton steps at the predicted state (the feedback's QP
  with no deviation, full steps), each followed by a linearisation on the same Jacobian (a chord
  step: fresh defects, objective gradient and Hessian model, one nominal simulation), so that the
  converging work is done before the state arrives (the multi-level / advanced-step idea); the last
  one is the feedback's.
* **Feedback** (when the measured state arrives): the chart deviation of the measured state from
  the predicted one, then one dense QP in the 120 slopes (interior point, a few milliseconds). The
  full step is taken (no line search: one iteration per period); its first 60 slopes are applied.

The first period has no previous solution: it is a full solve (:meth:`expert.mpc.MPCProblem.solve`,
converged), as a controller started on the ground would have. The QP keeps the full solve's slope
bounds and trust region (``sqp_trust_slope``) and a fixed Levenberg-Marquardt damping
``rti_damping`` on the slopes. If the QP fails, the prepared plan's slopes are applied (status
``"rti QP failed ..."``) and the next period linearises there again.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from fwuav_drake.integrators import N_SEGMENTS, simulate_model
from fwuav_drake.slope_policies import N_SLOPES

from .condensed_qp import CondensedQP, condense, one_blas_thread, solve_box_qp
from .initial_sensitivity import (defect_jacobians_from_segments, defects_with_initial_sensitivity, initial_chart,
                                  shifted_segment_jacobians)
from .mpc_shooting import N_HORIZON_SLOPES, project_horizon_zero_sum

__all__ = ["RTIPreparation", "RealTimeIteration"]


@dataclass(frozen=True, eq=False)
class RTIPreparation:
    """The prepared linearisation of one window.

    Attributes:
        v: (n_vars,) the linearisation point (the shifted solution).
        X0_pred: (18,) the predicted window-start state the defects were linearised at.
        chart_pred: (12,) its chart (:func:`expert.initial_sensitivity.initial_chart`).
        t0: window start time [s].
        qp: the condensed QP, parameter the deviation of the measured state's chart from ``chart_pred``.
        lower, upper: (120,) bounds of the slope step (slope bounds and trust region).
        max_defect: largest defect at the linearisation point [units of PV].
        residuals: the linearised node residuals for the feedback's reweightings (None without):
            ``(w (20,), r0 (20, 21), r_param (20, 21, 12), G (20, 21, 120), H_kk, g_k)``: node ``j``'s
            weighted residual after the slope step ``d`` at parameter ``p`` is
            ``r0_j + r_param_j p + G_j d``; ``H_kk``, ``g_k`` the slopes' own Hessian and gradient.
        prepare_s: wall time of the preparation [s] (with the prediction and the shift when made
            by :meth:`RealTimeIteration.prepare_next`).
        jacobian: ``(D (300, n_vars), Dx (300, 12))``, the defect Jacobian in use and its initial-state
            part (computed at ``v``, at an earlier point of the same preparation: chord steps, or
            shifted from an earlier period's).
        segment_jacobians: ``(J0 (15, 24), J (19, 15, 24))`` the segment Jacobians it is made of.
        jacobian_age: periods since they were computed (0: in this preparation).
        iterations: Gauss-Newton steps taken at the predicted state before this linearisation.
    """

    v: np.ndarray
    X0_pred: np.ndarray
    chart_pred: np.ndarray
    t0: float
    qp: CondensedQP
    lower: np.ndarray
    upper: np.ndarray
    max_defect: float
    residuals: tuple | None
    prepare_s: float
    jacobian: tuple[np.ndarray, np.ndarray]
    segment_jacobians: tuple[np.ndarray, np.ndarray]
    jacobian_age: int = 0
    iterations: int = 0


@dataclass(frozen=True, eq=False)
class RTIStep:
    """The outcome of one feedback phase: the new solution ``v`` (n_vars,), its horizon ``slopes``
    (120,) (zero sum per period, within the bounds), ``ok`` (the QP converged), ``status`` text and
    the feedback's wall time ``feedback_s`` [s]."""

    v: np.ndarray
    slopes: np.ndarray
    ok: bool
    status: str
    feedback_s: float


class RealTimeIteration:
    """Preparation and feedback of the real-time iteration on one :class:`expert.mpc.MPCProblem`
    (its settings, charts, weights and prediction model); stateless between calls: the caller
    keeps the :class:`RTIPreparation` (the Drake system keeps it in its context)."""

    def __init__(self, problem) -> None:
        self.problem = problem
        self.eliminated = problem.defect_ordered_states()
        c = problem.config
        # The linearisation's own difference scheme (``rti_fd_scheme``): the same problem otherwise.
        self.linearised = problem if c.rti_fd_scheme == c.fd_scheme else type(problem)(
            problem.orbit, replace(c, fd_scheme=c.rti_fd_scheme), model=problem.model)

    def warm_up(self) -> None:
        """One preparation and feedback at the orbit's phase-0 state, not used: the first ones of a
        process load the compiled kernel's entry points at the difference batch's size and the
        array transcendentals' library (seconds), which a controller must not pay in its first
        period."""
        p = self.problem
        X = p.orbit.X0
        v = p.rollout_guess(X, np.zeros(N_HORIZON_SLOPES))
        self.feedback(self.prepare_next(v, X, v[:N_SLOPES], 0.0), X)

    def predict(self, X: np.ndarray, slopes: np.ndarray, t0: float) -> np.ndarray:
        """The prediction model's state (18,) one period after ``X`` (18,) at ``t0`` [s] under the
        applied ``slopes`` (60,) (deviation 0 at the start: the zero-sum slopes bring it back)."""
        p = self.problem
        traj = simulate_model(p.model, np.asarray(X, float)[None], periods=1, steps_per_period=p.K,
                        slopes=np.asarray(slopes, float).reshape(1, 1, N_SLOPES), t0=t0, validate=False, record_every=p.K)
        return traj.X[0, -1]

    def prepare(self, v: np.ndarray, X0_pred: np.ndarray, t0: float, *, chord: RTIPreparation | None = None,
                shifted_from: RTIPreparation | None = None) -> RTIPreparation:
        """Linearise and condense at the decision vector ``v`` (n_vars,) from the predicted
        window-start state ``X0_pred`` (18,) at ``t0`` [s] (module docstring); with ``chord`` (an
        earlier preparation of the same window) its Jacobian is kept, with ``shifted_from`` (the
        previous window's) its segment Jacobians moved on by a period are used, and only the
        defects are evaluated (one nominal simulation)."""
        start = time.perf_counter()
        p = self.problem
        c = p.config
        v = np.asarray(v, float).copy()
        X0_pred = p.window_state(np.asarray(X0_pred, float), t0)
        age = 0
        if chord is not None:
            (D, Dx), segments, age = chord.jacobian, chord.segment_jacobians, chord.jacobian_age
        elif shifted_from is not None:
            segments = shifted_segment_jacobians(*shifted_from.segment_jacobians, N_SEGMENTS)
            D, Dx = defect_jacobians_from_segments(p, *segments)
            age = shifted_from.jacobian_age + 1
        else:
            defects, D, Dx, segments = defects_with_initial_sensitivity(self.linearised, v, X0_pred, t0, segments=True)
        if chord is not None or shifted_from is not None:
            defects = p.defects(v, X0_pred, t0, jacobian=False)[0]
        _, g = p.objective(v)
        reg = np.full(p.n_vars, 1e-8)
        reg[:p.n_slopes] = c.rti_damping
        H = p.objective_hessian(v) + np.diag(reg)
        with one_blas_thread():
            qp = condense(H, g, D, defects, self.eliminated, C_param=Dx, same_defect_jacobian=None if chord is None else chord.qp)
            residuals = self._linearised_residuals(v, qp, H, g) if c.rti_reweightings else None
        s = v[:p.n_slopes]
        lower = np.maximum(-p.bound - s, -c.sqp_trust_slope)
        upper = np.minimum(p.bound - s, c.sqp_trust_slope)
        return RTIPreparation(v=v, X0_pred=X0_pred, chart_pred=initial_chart(p, X0_pred), t0=float(t0), qp=qp,
                              lower=lower, upper=upper, max_defect=float(np.max(np.abs(defects))),
                              residuals=residuals, prepare_s=time.perf_counter() - start, jacobian=(D, Dx),
                              segment_jacobians=segments, jacobian_age=age,
                              iterations=0 if chord is None else chord.iterations + 1)

    def _linearised_residuals(self, v: np.ndarray, qp: CondensedQP, H: np.ndarray, g: np.ndarray) -> tuple:
        """The node residuals as affine functions of the slope step and the parameter (the
        :attr:`RTIPreparation.residuals`), through the condensed node steps ``a + B d``."""
        p = self.problem
        w, r, Jx = p.node_residual_jacobians(v)
        n_nodes = len(w)
        J = np.zeros((n_nodes, 21, 15))  # d r_j / d (n_j, q_j)
        J[:, :18, :12] = Jx[:, :18]
        J[:, 18:, 12:] = np.eye(3)
        blocks = lambda M: M.reshape(n_nodes, 15, -1)  # noqa: E731 (rows of a, B: node j's 15, in order)
        return (p.w_time, r + (J @ blocks(qp.a[:, None]))[..., 0], J @ blocks(qp.a_param), J @ blocks(qp.B),
                H[np.ix_(qp.kept, qp.kept)], g[qp.kept])

    def prepare_next(self, v: np.ndarray, X: np.ndarray, applied: np.ndarray, t0: float,
                     previous: RTIPreparation | None = None) -> RTIPreparation:
        """The preparation for the window after the one that starts at ``t0`` [s] from ``X`` (18,)
        with the solution ``v`` and the ``applied`` slopes (60,): predict, shift, :meth:`prepare`
        (on ``previous``'s segment Jacobians shifted by a period, the window's preparation before,
        unless they are ``rti_jacobian_every`` periods old or there is none), then
        ``rti_preparation_iterations`` chord steps at the predicted state (module docstring; a
        failed QP ends them at the last linearisation)."""
        start = time.perf_counter()
        p = self.problem
        X_pred = self.predict(X, applied, t0)
        old = previous is not None and previous.jacobian_age + 1 >= p.config.rti_jacobian_every
        prep = self.prepare(p.shift(v), X_pred, t0 + p.T, shifted_from=None if old else previous)
        for _ in range(p.config.rti_preparation_iterations):
            step = self.feedback(prep, X_pred)
            if not step.ok:
                break
            prep = self.prepare(step.v, X_pred, t0 + p.T, chord=prep)
        return replace(prep, prepare_s=time.perf_counter() - start)

    def _reweighted(self, prep: RTIPreparation, delta: np.ndarray, step: np.ndarray, A: np.ndarray) -> np.ndarray | None:
        """``rti_reweightings`` more QPs with the node weights ``w_j / ||r_j||`` at the last step's
        linearised residuals (iteratively reweighted least squares on the linearised sum of norms,
        the objective's own form); the full step (n_vars,), or None if a QP failed."""
        w, r0, r_param, G, H_kk, g_k = prep.residuals
        qp = prep.qp
        rho = r0 + r_param @ delta
        E, e = A[:, qp.kept], -A @ prep.v
        ds = step[qp.kept]
        for _ in range(self.problem.config.rti_reweightings):
            c = w / np.maximum(np.linalg.norm(rho + G @ ds, axis=1), 1e-12)
            H = H_kk + np.einsum("j,jki,jkl->il", c, G, G)
            g = g_k + np.einsum("j,jki,jk->i", c, G, rho)
            res = solve_box_qp(0.5 * (H + H.T), g, E, e, prep.lower, prep.upper)
            if not res.ok:
                return None
            ds = res.x
        out = np.empty_like(step)
        out[qp.kept] = ds
        out[qp.eliminated] = qp.a + qp.a_param @ delta + qp.B @ ds
        return out

    def feedback(self, prep: RTIPreparation, X0: np.ndarray) -> RTIStep:
        """One QP from the measured window-start state ``X0`` (18,) with the prepared linearisation."""
        start = time.perf_counter()
        p = self.problem
        delta = initial_chart(p, p.window_state(X0, prep.t0)) - prep.chart_pred
        A = p.zero_sum_matrix
        ok = bool(np.all(np.isfinite(delta)))
        status = "rti non-finite initial state"
        step = None
        if ok:
            with one_blas_thread():
                step, _, qp_status = prep.qp.solve(A[:, prep.qp.kept], -A @ prep.v, prep.lower, prep.upper, param=delta)
                if step is not None and p.config.rti_reweightings:
                    step = self._reweighted(prep, delta, step, A)
                    qp_status = "a reweighted QP did not converge"
            ok = step is not None
            status = "rti step" if ok else f"rti QP failed ({qp_status})"
        v = prep.v + step if ok else prep.v.copy()
        slopes = project_horizon_zero_sum(np.clip(v[:N_HORIZON_SLOPES], -p.bound, p.bound))
        v[:N_HORIZON_SLOPES] = slopes
        return RTIStep(v=v, slopes=slopes, ok=ok, status=status, feedback_s=time.perf_counter() - start)

