"""The multiple-shooting problem handed to a solver: a Drake ``MathematicalProgram`` (SNOPT,
IPOPT) or the project's SQP (:mod:`expert.sqp`).

:class:`ShootingSolverAdapters` is a mixin of :class:`expert.mpc_shooting.ShootingProblem`; it uses
only the problem's ``n_vars``, ``n_slopes`` (the slopes lead the decision vector),
``n_defects``, ``bound``, ``zero_sum_matrix``, ``defects``, ``defects_many``,
``objective`` and ``objective_hessian``, and keeps no state of its own.
"""
from __future__ import annotations

import numpy as np

from .sqp import SQPProblem
from .supplied_derivatives import with_supplied_derivatives

__all__ = ["ShootingSolverAdapters", "EvaluationCounter", "drake_solver"]


class EvaluationCounter:
    """Counts the problem evaluations of one solve: batched simulations of segment maps (one per
    defect evaluation, with or without Jacobian). The solver passes it to every evaluation it asks
    for and reads :attr:`count` afterwards (the acceptance rule's ``min_evaluations``)."""

    def __init__(self) -> None:
        self.count = 0


class ShootingSolverAdapters:
    """The two ways to hand the shooting NLP to a solver (see the module docstring)."""

    def mathematical_program(self, X0: np.ndarray, t0: float, *, counter: EvaluationCounter | None = None):
        """The NLP from the period-start state ``X0`` at time ``t0`` [s] as a ``MathematicalProgram``:
        ``(prog, v)`` with the 300 defects (Jacobian supplied), the objective (gradient supplied),
        the 12 zero-sum equalities and the slope bounds. Values and Jacobians are kept per ``x``,
        so Drake asking for the value and then the gradient at one point costs one evaluation."""
        from pydrake.solvers import MathematicalProgram

        prog = MathematicalProgram()
        v = prog.NewContinuousVariables(self.n_vars, "v")
        last: dict = {"key": None}

        def defects_and_jacobian(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = x.tobytes()
            if last["key"] != key:
                c, Dc = self.defects(x, X0, t0, jacobian=True, counter=counter)
                last.update(key=key, c=c, Dc=Dc)
            return last["c"], last["Dc"]

        n_def = self.n_defects
        prog.AddConstraint(with_supplied_derivatives(lambda x: defects_and_jacobian(x)[0], defects_and_jacobian),
                           np.zeros(n_def), np.zeros(n_def), v, description="shooting defects")
        prog.AddCost(with_supplied_derivatives(lambda x: self.objective(x)[0], self.objective), v,
                     description="MPC objective")
        prog.AddLinearEqualityConstraint(self.zero_sum_matrix, np.zeros(len(self.zero_sum_matrix)), v)
        prog.AddBoundingBoxConstraint(-self.bound * np.ones(self.n_slopes), self.bound * np.ones(self.n_slopes),
                                      v[:self.n_slopes])
        return prog, v

    def defect_ordered_states(self) -> np.ndarray:
        """Indices of the node and integral coordinates in the order of the defect rows (node ``k``'s
        12 coordinates, then its 3 integrals, for k = 0..19): the defect Jacobian's block on them is
        lower triangular with unit diagonal."""
        n_nodes = self.n_defects // 15
        nodes = self.n_slopes + 12 * np.arange(n_nodes)[:, None] + np.arange(12)
        integrals = self.n_slopes + 12 * n_nodes + 3 * np.arange(n_nodes)[:, None] + np.arange(3)
        return np.concatenate([nodes, integrals], 1).ravel()

    def sqp_problem(self, X0: np.ndarray, t0: float, *, counter: EvaluationCounter | None = None) -> SQPProblem:
        """The NLP from ``X0`` at ``t0`` [s] for :func:`expert.sqp.solve_sqp`: the slopes are its
        damped variables (bounded by ``bound``), the zero-sum rows its linear equalities, and the
        node and integral coordinates the variables its QP is condensed over (node ``k``'s defects
        hold ``+I`` on node ``k`` and the map's Jacobian on node ``k - 1``: lower triangular)."""
        lower = np.full(self.n_vars, -np.inf)
        upper = np.full(self.n_vars, np.inf)
        lower[:self.n_slopes], upper[:self.n_slopes] = -self.bound, self.bound
        return SQPProblem(
            defects=lambda v: self.defects(v, X0, t0, jacobian=True, counter=counter),
            defects_at=lambda V: self.defects_many(V, X0, t0, counter=counter),
            objective=self.objective,
            objective_hessian=self.objective_hessian,
            equalities=self.zero_sum_matrix,
            lower=lower,
            upper=upper,
            damped=slice(0, self.n_slopes),
            eliminated=self.defect_ordered_states(),
        )


def drake_solver(c):
    """The Drake solver of ``c.solver`` (``"snopt"`` or ``"ipopt"``) and its ``SolverOptions`` under the
    settings ``c`` (an :class:`expert.mpc.MPCConfig`)."""
    from pydrake.solvers import IpoptSolver, SnoptSolver, SolverOptions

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
        for name, val in c.snopt_options:
            opts.SetOption(sid, name, val)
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
