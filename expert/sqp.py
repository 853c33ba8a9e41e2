"""A Gauss-Newton SQP for a smooth NLP with expensive equality constraints ("defects").

The NLP: ``min J(v)`` subject to ``c(v) = 0`` (the defects, with a supplied Jacobian), the linear
equalities ``A v = 0`` and the bounds ``lower <= v <= upper``. Each iteration takes a convex model
of the objective's Hessian, solves the QP (Clarabel through Drake's ``MathematicalProgram``, or
condensed over the variables the defects determine, :mod:`expert.condensed_qp`) with the
linearised defects, the linear equalities and the bounds, and backtracks on the l1 merit
``J + mu ||c||_1``. A Levenberg-Marquardt damping ``rho`` and a trust region act on a block of
"damped" variables (the MPC's slopes): the variables whose steps move the simulation a lot.

The defect Jacobian (the expensive part) is recomputed only when the last step was long or
shortened by the line search; after a full short step the previous Jacobian is kept (a chord step,
one cheap evaluation of the defects), and it is refreshed as soon as a chord step fails to descend.

Converged: feasible to the tolerance and the objective changed by less than ``cost_tolerance``
(relative) in a full step, or a lightly damped full step moves no damped variable by more than
``step_tolerance``, or no descent is left at a feasible point.

An optional polish phase (``SQPOptions.polish_cost_change``): once a full step near feasibility
changed the objective by little, the rest of the iterations only restore feasibility, so they keep
the Jacobian (chord steps) and may solve a cheaper QP; the path to that point is unchanged. The iteration-limit exit is usable if
the last iterate is feasible (as SNOPT's): the caller judges the objective.

Debug output (every trial of the line search, every accepted iterate) goes to the ``logging``
logger ``expert.sqp`` at level DEBUG.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .condensed_qp import condense, one_blas_thread

__all__ = ["SQPOptions", "SQPProblem", "SQPResult", "solve_sqp", "QP_METHODS"]

QP_METHODS = ("condensed", "sparse")

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SQPOptions:
    """Settings of :func:`solve_sqp`, each documented below its field.

    The fields without a default are the caller's settings (for the MPC: ``MPCConfig``'s
    ``major_iterations_limit``, ``major_feasibility_tolerance`` and ``sqp_*``, through
    :meth:`expert.mpc.MPCConfig.sqp_options`); the defaults are the SQP's fixed constants.
    """

    # Stopping.
    iterations_limit: int
    """SQP iterations at most."""
    feasibility_tolerance: float
    """Largest defect ``max |c|`` of a feasible point."""
    step_tolerance: float
    """Convergence: largest change of a damped variable in a lightly damped full step."""
    light_damping: float = 1e-2
    """``rho`` at or below this makes a step "lightly damped" (``step_tolerance``)."""
    cost_tolerance: float
    """Convergence: relative change of the objective in a full step at a feasible point."""
    cost_tolerance_floor: float = 1e-12
    """The relative cost test divides by ``max(|J|, this)``."""

    # The l1 merit.
    initial_merit_weight: float = 1.0
    """``mu`` of the l1 merit at the start."""
    merit_weight_factor: float = 2.0
    """``mu`` is raised to at least this times the largest defect multiplier."""

    # Levenberg-Marquardt damping of the damped variables.
    initial_damping: float
    """Levenberg-Marquardt damping ``rho`` on the damped variables at the start."""
    damping_increase: float = 100.0
    """Factor on ``rho`` after a QP step with no descending trial."""
    damping_after_short_step: float = 10.0
    """Factor on ``rho`` after the line search shortened the step."""
    damping_decrease: float = 3.0
    """Divisor of ``rho`` after a full step."""
    max_damping: float = 1e4
    """``rho`` never exceeds this."""
    min_damping: float = 1e-7
    """``rho`` never falls below this."""

    # The QP step and the line search.
    trust_radius: float
    """Largest change of a damped variable per iteration."""
    base_regularisation: float = 1e-8
    """Diagonal added to the Hessian model on the undamped variables (keeps the QP strictly convex where
    the model is singular)."""
    qp_attempts: int = 4
    """QP solves with a fresh Jacobian per iteration that find no descending trial step before the
    iteration stops (each raises the damping by ``damping_increase``)."""
    line_search_trials: int = 5
    """Trial step lengths ``1, f, f^2, ...`` of the backtracking line search, all evaluated in one
    batched defect evaluation; the longest that descends is taken."""
    backtracking_factor: float = 0.5
    """The ratio ``f`` of successive trial lengths."""
    chord_step: float
    """After a full step that moved no damped variable by more than this, the next iteration keeps the
    defect Jacobian (a chord step); 0 recomputes it every time."""
    qp_method: str = "sparse"
    """``"sparse"``: the whole QP by Clarabel through Drake's ``MathematicalProgram``;
    ``"condensed"``: for a problem with ``eliminated`` variables, the same QP condensed over them and
    solved densely (:mod:`expert.condensed_qp`; a problem without them gets ``"sparse"``)."""
    polish_cost_change: float = 0.0
    """The polish phase: after the first full step at ``max |c| <= polish_defect`` that changed the
    objective by at most this (relative), every later iteration keeps the defect Jacobian after a full
    step whatever its length (chord steps with fresh defects; refreshed when one fails to descend) and
    solves its QP by ``polish_qp_method``; 0: no polish phase."""
    polish_defect: float = 1e-2
    """The polish phase starts only at points with ``max |c|`` at or below this."""
    polish_qp_method: str = "condensed"
    """The QP method of the polish phase (``qp_method``'s choices)."""

    def __post_init__(self) -> None:
        if self.iterations_limit < 1 or self.qp_attempts < 1 or self.line_search_trials < 1:
            raise ValueError("SQP iterations_limit, qp_attempts and line_search_trials must be at least 1")
        if self.qp_method not in QP_METHODS:
            raise ValueError(f"unknown SQP qp_method {self.qp_method!r}; expected one of {QP_METHODS}")
        if self.polish_qp_method not in QP_METHODS:
            raise ValueError(f"unknown SQP polish_qp_method {self.polish_qp_method!r}; expected one of {QP_METHODS}")
        if not (np.isfinite(self.polish_cost_change) and self.polish_cost_change >= 0):
            raise ValueError(f"SQP polish_cost_change must be non-negative and finite, got {self.polish_cost_change}")
        if not 0.0 < self.backtracking_factor < 1.0:
            raise ValueError(f"SQP backtracking_factor must be in (0, 1), got {self.backtracking_factor}")


@dataclass(frozen=True)
class SQPProblem:
    """The NLP of :func:`solve_sqp` (``n`` variables, ``m`` defects).

    Attributes:
        defects: ``v`` (n,) -> ``(c (m,), C (m, n))``: the defects and their Jacobian.
        defects_at: ``V`` (k, n) -> (k, m): the defects at ``k`` points (one batched evaluation,
            the line search's).
        objective: ``v`` -> ``(J, g (n,))``: the objective and its gradient.
        objective_hessian: ``v`` -> (n, n): a convex model of the objective's Hessian.
        equalities: ``A`` (p, n) of the linear equalities ``A v = 0``.
        lower, upper: (n,) bounds (``-inf`` / ``inf`` where none).
        damped: the damped variables (the damping, the trust region and the step tests act on them).
        eliminated: indices of the variables the linearised defects determine, in the order that
            makes their defect block (rows in order, columns these) square and lower triangular with a nonzero diagonal, no bounds, not in ``equalities``): the QP is
            condensed over them (:mod:`expert.condensed_qp`); None: no condensing.
    """

    defects: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    defects_at: Callable[[np.ndarray], np.ndarray]
    objective: Callable[[np.ndarray], tuple[float, np.ndarray]]
    objective_hessian: Callable[[np.ndarray], np.ndarray]
    equalities: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    damped: slice
    eliminated: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SQPResult:
    """The end of :func:`solve_sqp`.

    Attributes:
        x: (n,) the last iterate.
        status: how it stopped (``"sqp converged"``, ``"sqp iteration limit"``, ...).
        ok: a usable stopping point (converged, or feasible at the iteration limit).
        iterations: SQP iterations started.
    """

    x: np.ndarray
    status: str
    ok: bool
    iterations: int


@dataclass(frozen=True)
class _Linearisation:
    """The defects ``c`` at the iterate and the Jacobian ``C`` in use; ``fresh``: ``C`` was computed
    at the iterate (else it is a chord step's older one)."""

    c: np.ndarray
    C: np.ndarray
    fresh: bool


@dataclass(frozen=True)
class _Trial:
    """The accepted trial point of a line search: length ``alpha`` of ``step``, the point ``x``, its
    defects ``c`` and objective ``J``."""

    alpha: float
    step: np.ndarray
    x: np.ndarray
    c: np.ndarray
    J: float


def solve_sqp(problem: SQPProblem, guess: np.ndarray, options: SQPOptions) -> SQPResult:
    """Run the Gauss-Newton SQP (module docstring) from ``guess`` (n,)."""
    from pydrake.solvers import ClarabelSolver

    o = options
    qp_solver = ClarabelSolver()
    d = problem.damped
    v = np.asarray(guess, float).copy()
    rho, mu = o.initial_damping, o.initial_merit_weight
    lin = _Linearisation(*problem.defects(v), fresh=True)
    J, g = problem.objective(v)
    polish = False
    for it in range(o.iterations_limit):
        if not (np.all(np.isfinite(lin.c)) and np.all(np.isfinite(lin.C))):
            return SQPResult(v, "sqp non-finite defects", False, it)
        trial, lin, rho, mu, qp_failure = _line_search(problem, o, qp_solver, v, J, g, lin, rho, mu, it,
                                                       o.polish_qp_method if polish else o.qp_method)
        if qp_failure is not None:
            return SQPResult(v, qp_failure, False, it)
        if trial is None:
            # No merit descent left: converged if feasible to the tolerance (the defects cannot
            # go much below the size of the map's small jumps).
            ok = bool(it > 0 and np.max(np.abs(lin.c)) <= o.feasibility_tolerance)
            return SQPResult(v, "sqp converged (no further descent)" if ok else "sqp no descent step", ok, it)
        full = trial.alpha == 1.0
        # Damp the step more after a shortened step, less after a full one.
        rho = max(rho / o.damping_decrease, o.min_damping) if full else min(rho * o.damping_after_short_step,
                                                                             o.max_damping)
        v = trial.x.copy()
        log.debug("  accepted it %d: J %.6f max|c| %.2e", it, trial.J, np.max(np.abs(trial.c)))
        da = float(np.max(np.abs(trial.step[d])))
        feasible = bool(np.max(np.abs(trial.c)) <= o.feasibility_tolerance)
        small = rho <= o.light_damping and full and da <= o.step_tolerance and feasible
        flat = full and feasible and abs(trial.J - J) <= o.cost_tolerance * max(abs(trial.J), o.cost_tolerance_floor)
        if small or flat:
            return SQPResult(v, "sqp converged", True, it + 1)
        if (not polish and o.polish_cost_change > 0 and full and np.max(np.abs(trial.c)) <= o.polish_defect
                and abs(trial.J - J) <= o.polish_cost_change * max(abs(trial.J), o.cost_tolerance_floor)):
            polish = True
            log.debug("  polish phase from it %d", it + 1)
        if full and (polish or da <= o.chord_step):
            lin = _Linearisation(trial.c, lin.C, fresh=False)  # chord step next: keep C
        else:
            lin = _Linearisation(*problem.defects(v), fresh=True)
        J, g = problem.objective(v)
    # Like SNOPT's iteration-limit exit: usable if feasible (the caller checks the objective).
    ok = bool(np.all(np.isfinite(lin.c)) and np.max(np.abs(lin.c)) <= o.feasibility_tolerance)
    return SQPResult(v, "sqp iteration limit", ok, o.iterations_limit)


def _line_search(problem: SQPProblem, o: SQPOptions, qp_solver, v: np.ndarray, J: float, g: np.ndarray,
                 lin: _Linearisation, rho: float, mu: float, it: int, qp_method: str
                 ) -> tuple[_Trial | None, _Linearisation, float, float, str | None]:
    """One iteration's search for a descending step: QP step, then backtracking on the merit; with
    no descent, refresh a chord Jacobian or raise the damping and solve the QP again.

    Returns ``(trial or None, linearisation, rho, mu, QP failure status or None)``.
    """
    d = problem.damped
    n = len(v)
    H0 = problem.objective_hessian(v)
    h0 = float(np.sum(np.abs(lin.c)))
    qp_solves = 0
    while qp_solves < o.qp_attempts:
        reg = np.full(n, o.base_regularisation)
        reg[d] = rho
        step, lam, qp_status = _solve_qp(problem, H0 + np.diag(reg), g, lin, v, o.trust_radius, qp_solver,
                                         qp_method)
        if step is None:
            return None, lin, rho, mu, f"sqp QP failed ({qp_status})"
        mu = max(mu, o.merit_weight_factor * float(np.max(np.abs(lam))) if lam.size else mu)
        merit0 = J + mu * h0
        # Every trial length in ONE batched evaluation (the batched core costs about the same for
        # 20 and 100 states); the longest trial that descends is taken, as a sequential
        # backtracking would.
        alphas = o.backtracking_factor ** np.arange(o.line_search_trials)
        trials = v[None] + alphas[:, None] * step[None]
        cts = problem.defects_at(trials)
        for alpha, vt, ct in zip(alphas, trials, cts):
            Jt = problem.objective(vt)[0]
            mt = Jt + mu * np.sum(np.abs(ct))
            if log.isEnabledFor(logging.DEBUG):
                log.debug("   it %d %s rho %.1e alpha %s: max|c| %.2e (from %.2e), J %.6f merit %.6f (from %.6f) "
                          "|d| %.2e", it, "fresh" if lin.fresh else "chord", rho, alpha, np.max(np.abs(ct)),
                          np.max(np.abs(lin.c)), Jt, mt, merit0, np.max(np.abs(step[d])))
            if np.isfinite(mt) and mt < merit0:
                return _Trial(alpha, step, vt, ct, Jt), lin, rho, mu, None
        if not lin.fresh:  # a stale Jacobian may be the reason: refresh it before damping more
            lin = _Linearisation(*problem.defects(v), fresh=True)
            continue
        qp_solves += 1
        rho = min(rho * o.damping_increase, o.max_damping)  # no descent: damp much more, solve again
    return None, lin, rho, mu, None


def _solve_qp(problem: SQPProblem, H: np.ndarray, g: np.ndarray, lin: _Linearisation, v: np.ndarray,
              trust: float, qp_solver, method: str) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """The QP step ``d`` with its defect multipliers, or ``(None, None, solver status)``: condensed
    (``method="condensed"`` and a problem with ``eliminated`` variables) or by Clarabel."""
    from pydrake.solvers import MathematicalProgram

    n = len(v)
    damped = problem.damped
    A = problem.equalities
    lb = problem.lower - v
    ub = problem.upper - v
    lb[damped] = np.maximum(lb[damped], -trust)
    ub[damped] = np.minimum(ub[damped], trust)
    if method == "condensed" and problem.eliminated is not None:
        with one_blas_thread():
            qp = condense(H, g, lin.C, lin.c, problem.eliminated)
            return qp.solve(A[:, qp.kept], -A @ v, lb[qp.kept], ub[qp.kept])
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(n, "d")
    prog.AddQuadraticCost(H, g, x, is_convex=True)
    defect_rows = prog.AddLinearEqualityConstraint(lin.C, -lin.c, x)
    prog.AddLinearEqualityConstraint(A, -A @ v, x)
    prog.AddBoundingBoxConstraint(lb, ub, x)
    res = qp_solver.Solve(prog)
    if not res.is_success():
        return None, None, res.get_solution_result().name
    return res.GetSolution(x), res.GetDualSolution(defect_rows), "ok"
