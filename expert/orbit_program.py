"""The orbit problem as a Drake ``MathematicalProgram``, solved by SNOPT or IPOPT.

* variables: the 20 orbit variables, plus ``12 (K - 1)`` node variables for multiple shooting
  (optionally divided by their natural sizes, :func:`expert.orbit_variables.variable_scales`);
* bounds: the box of :func:`expert.orbit_bounds.default_bounds` (node variables get wide boxes);
* linear inequalities ``|phi_0| + phi_m <= 75 deg``, ``|psi_0| + psi_m <= 5 deg`` (two rows each);
* equality constraints: the scaled periodicity defect (single shooting) or the ``K`` scaled node
  defects, all ``= 0``; only a linearly independent subset goes to the solver (:func:`independent_rows`);
* cost: the problem's objective (:class:`expert.orbit_problem.OrbitProblem`).

Constraints and cost are Python functions whose value and Jacobian come from the problem's batched
central differences (:func:`expert.supplied_derivatives.with_supplied_derivatives`): the solver
never differences anything itself. Every point the solver asks for is watched by the stall rule
(:class:`_StallMonitor`).
"""
from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .orbit_bounds import linear_inequalities
from .orbit_problem import Evaluation, OrbitProblem
from .orbit_solve_options import OrbitSolveOptions
from .orbit_variables import F0, variable_scales
from .supplied_derivatives import with_supplied_derivatives

__all__ = ["SNOPT_INFO", "independent_rows", "build_orbit_program", "solve_orbit_program", "finder_program",
           "run_orbit_program"]

SNOPT_INFO = {
    1: "optimality conditions satisfied", 2: "feasible point found", 3: "requested accuracy could not be achieved",
    11: "infeasible linear constraints", 12: "infeasible linear equalities", 13: "nonlinear infeasibilities minimized",
    14: "infeasibilities minimized", 15: "infeasible linear constraints in QP subproblem",
    21: "unbounded objective", 22: "constraint violation limit reached", 31: "iteration limit reached",
    32: "major iteration limit reached", 33: "the superbasics limit is too small",
    41: "current point cannot be improved", 42: "singular basis", 43: "cannot satisfy the general constraints",
    44: "ill-conditioned null-space basis", 71: "terminated during function evaluation",
    74: "terminated from monitor routine", 81: "work arrays must have at least 500 elements",
    91: "invalid input argument",
}  # fmt: skip



def independent_rows(jacobian: np.ndarray, residual: np.ndarray, *, rcond: float = 1e-8,
                     satisfied: float = 1e-10) -> np.ndarray:
    """Indices of a maximal set of linearly independent defect rows; a row is left out only if it
    is linearly dependent on the kept ones (pivoted QR of ``J^T``, relative tolerance ``rcond``)
    and its residual is already at most ``satisfied``.

    Why: the lateral rows of a mirror-symmetric hover (y, roll, yaw, their rates) depend on the
    lateral start state only through ``xdot0_y`` (the reference's parametrisation has no lateral
    attitude or rate variables), so 5 of the 6 lateral periodicity rows are dependent (rank 7 of 12
    in single shooting, 115 of 120 with 10 nodes) and zero to round-off. Redundant equality
    constraints violate LICQ: the multipliers are not unique and IPOPT's grow without bound
    (dual infeasibility 1e7-1e10 in its log). Every row, kept or not, is checked when the answer
    is verified.
    """
    from scipy.linalg import qr

    J = np.asarray(jacobian, float)
    if J.shape[0] == 0:
        return np.arange(0)
    _, R, piv = qr(J.T, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    rank = int(np.sum(d > rcond * d[0])) if d.size and d[0] > 0 else 0
    keep = set(piv[:rank].tolist())
    keep |= {i for i in piv[rank:] if abs(residual[i]) > satisfied}  # unsatisfied rows always stay
    return np.array(sorted(keep), dtype=int)


def build_orbit_program(problem: OrbitProblem, x0: np.ndarray, lower: np.ndarray | None = None,
                   upper: np.ndarray | None = None, rows: np.ndarray | None = None,
                   scale: np.ndarray | None = None):
    """The MathematicalProgram: ``(prog, v, defect binding, cost binding or None)``.

    ``rows`` selects the defect rows put into the program (default all; see :func:`independent_rows`).
    ``scale`` (n,) makes the program's variables ``v = x / scale`` (default 1: ``v = x``).
    """
    from pydrake.solvers import MathematicalProgram

    if lower is None or upper is None:
        lower, upper = problem.bounds(F0)
    s = np.ones(problem.n_variables) if scale is None else np.asarray(scale, dtype=float)
    if s.shape != (problem.n_variables,) or not np.all(s > 0):
        raise ValueError(f"variable scales must be {problem.n_variables} positive numbers")
    prog = MathematicalProgram()
    names = problem.variable_names
    v = np.concatenate([prog.NewContinuousVariables(1, nm) for nm in names])
    prog.AddBoundingBoxConstraint(np.asarray(lower) / s, np.asarray(upper) / s, v).evaluator().set_description("bounds")
    A, b, inames = linear_inequalities()
    for i in range(4):
        prog.AddLinearConstraint(A[i : i + 1] * s[:20], [-np.inf], [b[i]], v[:20]).evaluator().set_description(inames[i])

    sel = np.arange(problem.n_residuals) if rows is None else np.asarray(rows, dtype=int)

    def defects_and_jacobian(vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ev = problem.evaluate(vv * s)
        return ev.residual[sel], ev.jacobian[sel] * s

    def cost_and_gradient(vv: np.ndarray) -> tuple[float, np.ndarray]:
        ev = problem.evaluate(vv * s)
        return ev.objective, ev.objective_gradient * s

    defects = with_supplied_derivatives(
        lambda vv: problem.evaluate(vv * s, derivatives=False).residual[sel], defects_and_jacobian)
    cost = with_supplied_derivatives(
        lambda vv: problem.evaluate(vv * s, derivatives=False).objective, cost_and_gradient)

    zeros = np.zeros(len(sel))
    defect_binding = prog.AddConstraint(defects, zeros, zeros, v,
                                        description="periodicity" if problem.nodes == 1 else "defects")
    cost_binding = None
    if problem.objective != "none":
        cost_binding = prog.AddCost(cost, v, description=f"{problem.objective} objective")
    prog.SetInitialGuess(v, np.asarray(x0) / s)
    return prog, v, defect_binding, cost_binding


def _solver_log_path(given: Any, solver: str) -> str:
    """The solver's log file: the user's, or a new temporary ``fwuav_<solver>_*.out`` kept after the
    solve (its path goes into the result, for inspection)."""
    if given is not None:
        return str(given)
    tmp = tempfile.NamedTemporaryFile(prefix=f"fwuav_{solver}_", suffix=".out", delete=False)
    tmp.close()
    return tmp.name


def solve_orbit_program(problem: OrbitProblem, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                        opts: OrbitSolveOptions, say: Callable[[str], None]) -> tuple[np.ndarray, str, bool, dict]:
    """Solve the program of ``problem`` from ``x0`` within ``[lower, upper]`` with ``opts.solver``
    (``"snopt"`` or ``"ipopt"``), under the stall rule; ``say`` receives the progress lines.

    Returns ``(x, status, solver_converged, iterations record)``; ``x`` is the solver's answer, or
    the best near-feasible point it evaluated when that is better (the status says so).
    """
    its: dict[str, Any] = {}
    prog, pvars, vs = finder_program(problem, x0, lower, upper, opts, say, its)
    return run_orbit_program(problem, prog, pvars, vs, x0, opts, say, its)


def finder_program(problem: OrbitProblem, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   opts: OrbitSolveOptions, say: Callable[[str], None], its: dict[str, Any]):
    """The finder's program at the (warm-started) ``x0``: the independent defect rows only (when
    ``opts.independent_defects``; recorded in ``its``) and the variable scaling of
    ``opts.scale_variables``. Returns ``(prog, program variables, scales)`` (orbit variable ``i`` is
    ``scales[i] * variables[i]``)."""
    rows = None
    if opts.independent_defects:
        ev0 = problem.evaluate(x0)
        rows = independent_rows(ev0.jacobian, ev0.residual)
        dropped = [problem.residual_names[i] for i in sorted(set(range(problem.n_residuals)) - set(rows.tolist()))]
        its["dependent_rows_left_out"] = dropped
        if dropped:
            say(f"{len(dropped)} dependent, satisfied defect rows left out of the program: {', '.join(dropped)}")
    scale = variable_scales(problem.nodes) if opts.scale_variables else None
    prog, pvars, _, _ = build_orbit_program(problem, x0, lower, upper, rows, scale)
    return prog, pvars, (np.ones(problem.n_variables) if scale is None else scale)


def run_orbit_program(problem: OrbitProblem, prog: Any, pvars: np.ndarray, vs: np.ndarray, x0: np.ndarray,
                      opts: OrbitSolveOptions, say: Callable[[str], None], its: dict[str, Any],
                      admissible: Callable[[np.ndarray], bool] | None = None) -> tuple[np.ndarray, str, bool, dict]:
    """Solve ``prog`` (from :func:`finder_program`, possibly with a user's costs and constraints
    added) from ``x0`` under the stall rule; see :func:`solve_orbit_program`. ``admissible(x)``
    (the user's constraints at the decision vector ``x``) must also hold for a point to count as
    near-feasible for the stall rule's best point."""
    from pydrake.solvers import CommonSolverOption, IpoptSolver, SnoptSolver, SolverOptions

    extra = dict(opts.solver_options)
    if opts.solver == "snopt":
        solver = SnoptSolver()
        print_file = _solver_log_path(extra.pop("Print file", None), "snopt")
        limit_name = "Major iterations limit"
        # Tolerances at the measured noise floor of the functions (docs/orbits.md, "Solvers"):
        # a CG4 stage crossing a jump of the map moves the scaled residual by ~3e-6 and the
        # objective by ~3e-8 relative; the Newton polish makes the answer periodic to 1e-8.
        settings = {"Major optimality tolerance": float(opts.optimality_tolerance),
                    "Major feasibility tolerance": float(opts.feasibility_tolerance),
                    "Minor feasibility tolerance": 1e-9,
                    "Function precision": 1e-7,
                    "Iterations limit": 100000,
                    "Major print level": 1}  # fmt: skip
    else:
        solver = IpoptSolver()
        print_file = _solver_log_path(extra.pop("output_file", None), "ipopt")
        limit_name = "max_iter"
        settings = {"tol": float(opts.optimality_tolerance),
                    "constr_viol_tol": float(opts.feasibility_tolerance),
                    "print_level": 5 if opts.verbose >= 2 else 0,
                    "output_file": str(print_file), "file_print_level": 5,
                    # start from the (Newton-)periodic guess: do not push it far into the interior
                    "bound_push": 1e-8, "bound_frac": 1e-8, "mu_init": 1e-5, "mu_strategy": "monotone"}  # fmt: skip
    budget = int(extra.pop(limit_name, opts.max_iterations))  # a limit given by name is the total budget
    settings.update(extra)
    if not solver.available() or not solver.enabled():
        raise RuntimeError(f"{opts.solver} is not available in this Drake build")
    sid = solver.solver_id()
    so = SolverOptions()
    if opts.solver == "snopt":
        so.SetOption(CommonSolverOption.kPrintFileName, str(print_file))
        if opts.verbose >= 2:
            so.SetOption(CommonSolverOption.kPrintToConsole, 1)
    for k, v in settings.items():
        so.SetOption(sid, k, v)
    so.SetOption(sid, limit_name, budget)
    monitor = _StallMonitor(window=opts.stall_window, tolerance=opts.stall_tolerance,
                            near_feasible=10 * opts.feasibility_tolerance,
                            start=problem.evaluate(x0, derivatives=False), admissible=admissible)  # fmt: skip
    printer = problem.progress
    problem.progress = monitor.chain(printer)
    n_before = problem.evaluation_count
    stalled = None
    try:
        result = solver.Solve(prog, x0 / vs, so)
    except _Stalled as err:
        stalled, result = err, None
    except RuntimeError as err:  # SNOPT wraps exceptions raised in the functions
        if "_Stalled" not in str(err) and "stall rule" not in str(err):
            raise
        stalled, result = err, None
    finally:
        problem.progress = printer
    its["evaluations"] = problem.evaluation_count - n_before
    text = Path(print_file).read_text(errors="replace") if Path(print_file).exists() else ""
    if opts.solver == "snopt":
        m = re.findall(r"No\. of major iterations\s+(\d+)", text)
        if not m:  # terminated from a function evaluation: count the rows of the major-iteration table
            m = re.findall(r"^\s+\d+\s+(\d+)\s+\d+\s", text, flags=re.M)
        its["snopt_major_iterations"] = int(m[-1]) if m else None
    else:
        m = re.findall(r"Number of Iterations\.+:\s+(\d+)", text) or re.findall(r"^\s*(\d+)r?\s+-?\d\.\d+e[-+]\d+\s", text, flags=re.M)
        its["ipopt_iterations"] = int(m[-1]) if m else None
    its["stopped_by"] = "stall rule" if stalled is not None else "solver"
    if stalled is not None:
        ok = False  # the solver's own test was not met (the record says what stopped it)
        status = f"{opts.solver} stopped by the stall rule: {monitor.reason}"
        xs = monitor.best_x
    else:
        xs = result.GetSolution(pvars) * vs
        details = result.get_solver_details()
        if opts.solver == "snopt":
            info = int(details.info)
            status = f"snopt info {info}: {SNOPT_INFO.get(info, 'unknown')}"
            ok = info in (1, 2)
        else:
            st = int(details.status)
            status = f"ipopt status {st}: {details.ConvertStatusToString()}"
            ok = st in (0, 4)  # Ipopt SolverReturn: SUCCESS, STOP_AT_ACCEPTABLE_POINT
        if not np.all(np.isfinite(xs)):
            xs = x0
        final = problem.evaluate(xs, derivatives=False)
        if monitor.best_x is not None and monitor.best_objective < final.objective:
            status += (f"; answer: the best near-feasible point it evaluated (objective {monitor.best_objective:.6g} "
                       f"< {final.objective:.6g} at its last point)")  # fmt: skip
            xs = monitor.best_x
    its["solver_log"] = str(print_file)
    say(f"{opts.solver}: {status}; {its['evaluations']} evaluations (log: {print_file})")
    return np.asarray(xs, float).copy(), status, ok, its


class _Stalled(Exception):
    """Raised from a function evaluation to end a solve whose objective has stopped improving."""


class _StallMonitor:
    """Watches every point the solver asks for. A point is near-feasible when its max |scaled
    defect| is at most ``near_feasible``. The solve is stopped (by raising :class:`_Stalled` from
    the evaluation) when the last ``window`` evaluations hold at least two near-feasible points
    and none of them improves the best near-feasible objective seen before the window by more than
    ``tolerance`` (relative). ``best_x`` is the best near-feasible point evaluated (the start
    point, periodic after the warm start, counts)."""

    def __init__(self, *, window: int | None, tolerance: float, near_feasible: float, start: Evaluation,
                 admissible: Callable[[np.ndarray], bool] | None = None) -> None:
        self.window, self.tolerance, self.near_feasible = window, tolerance, near_feasible
        self.admissible = admissible
        self.history: list[tuple[float, bool]] = []  # (objective, near-feasible) per evaluation
        self.best_x: np.ndarray | None = None
        self.best_objective = np.inf
        self.reason = ""
        self._observe(start)

    def _observe(self, ev: Evaluation) -> None:
        feasible = bool(np.max(np.abs(ev.residual)) <= self.near_feasible)
        if feasible and self.admissible is not None:
            feasible = bool(self.admissible(ev.x))
        self.history.append((float(ev.objective), feasible))
        if feasible and ev.objective < self.best_objective:
            self.best_objective, self.best_x = float(ev.objective), ev.x.copy()

    def chain(self, printer: Callable[[Evaluation, int], None] | None) -> Callable[[Evaluation, int], None]:
        def observe(ev: Evaluation, count: int) -> None:
            if printer is not None:
                printer(ev, count)
            self._observe(ev)
            if self.window and self._stalled():
                raise _Stalled(f"stall rule: {self.reason}")

        return observe

    def _stalled(self) -> bool:
        w = int(self.window)
        if len(self.history) <= w:
            return False
        before = [f for f, ok in self.history[:-w] if ok]
        recent = [f for f, ok in self.history[-w:] if ok]
        if not before or len(recent) < 2:
            return False
        ref = min(before)
        gain = (ref - min(recent)) / max(abs(ref), 1e-12)
        if gain < self.tolerance:
            self.reason = (f"the last {w} evaluations ({len(recent)} near-feasible, max|r| <= "
                           f"{self.near_feasible:g}) improved the objective by {gain:.1e} relative "
                           f"(< {self.tolerance:g}); best {min(ref, min(recent)):.8g}")  # fmt: skip
            return True
        return False
