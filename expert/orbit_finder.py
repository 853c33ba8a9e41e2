"""Find periodic hover orbits with Drake ``MathematicalProgram`` (SNOPT by default, IPOPT selectable),
or with the plain Gauss-Newton method of :mod:`expert.orbit_newton`.

Program (see :mod:`expert.orbit_problem` for the variables, scaling and derivatives):

* variables: the 20 orbit variables, plus ``12 (K - 1)`` node variables for multiple shooting;
* bounds: the reference's box (:func:`default_bounds`), singular ends moved inside by 1e-3;
* linear inequalities ``|phi_0| + phi_m <= 75 deg``, ``|psi_0| + psi_m <= 5 deg`` (two rows each);
* equality constraints: the scaled periodicity defect (single shooting) or the ``K`` scaled
  node defects, the last one being the periodicity defect (multiple shooting), all ``= 0``; only a
  linearly independent subset goes to the solver (:func:`independent_rows`: the symmetric hover
  has 5 dependent lateral rows, which break LICQ);
* cost: the reference's energy objective (default) or the mean aerodynamic power.

Constraints and cost are Python functions that receive ``AutoDiffXd`` arrays: they evaluate the
value and the project's Jacobian (batched central differences, cached per ``x`` so cost and
constraints share one batched simulation) and return ``InitializeAutoDiff(value, J @ dx)``.
The solver never differences anything itself.

Every point the solver asks for is watched; a solve whose near-feasible objective stops improving
is ended by the stall rule (:class:`OrbitSolveOptions` ``stall_window``, ``stall_tolerance``), since
the solvers' optimality measures sit at the noise floor of the Jacobians long before that.

After the solver, the answer is checked on the exact model at the requested step count. If the
residual is above the tolerance (the map has small jumps, so an SQP line search can stall a little
above it), a few Gauss-Newton iterations on the periodicity polish it; the solution record says
so. A solve that ends infeasible raises :class:`OrbitSolveError` (status and violated constraints)
and never produces an orbit file.
"""
from __future__ import annotations

import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from fwuav_drake.orbit import HoverOrbit

from .orbit_newton import NEWTON_FREE_VARIABLES, newton_solve
from .orbit_problem import (
    F0,
    FD_STEPS,
    NODE_FD_STEPS,
    RESIDUAL_SCALES,
    VARIABLE_NAMES,
    Evaluation,
    OrbitProblem,
    default_bounds,
    initial_state_from_variables,
    kinematics_from_variables,
    linear_inequalities,
    unscaled_residuals,
    variables_from_orbit,
)
from .supplied_derivatives import with_supplied_derivatives

__all__ = ["OrbitSolveOptions", "OrbitSolution", "OrbitSolveError", "solve_orbit", "check_guess", "perturbed_guess",
           "orbit_diagnostics",
           "SOLVERS", "FORMULATIONS", "SNOPT_INFO"]  # fmt: skip

SOLVERS = ("snopt", "ipopt", "newton")
FORMULATIONS = ("single", "multiple")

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


class OrbitSolveError(RuntimeError):
    """A solve that did not end on a periodic orbit; carries the solution record."""

    def __init__(self, message: str, solution: "OrbitSolution") -> None:
        super().__init__(message)
        self.solution = solution


@dataclass(frozen=True)
class OrbitSolveOptions:
    """Options of :func:`solve_orbit`.

    Attributes:
        solver: ``"snopt"`` (default), ``"ipopt"`` or ``"newton"``.
        formulation: ``"single"`` shooting over one period or ``"multiple"`` shooting.
        nodes: shooting nodes per period for ``"multiple"`` (divides ``steps_per_period``).
        objective: ``"energy"`` (default; the reference's ``1e3 int|dE/dt| + 1e4 int|E|``),
            ``"power"`` (mean aerodynamic power of the wings [W]) or ``"none"``.
        steps_per_period: CG4 steps per period (100, the project default).
        tolerance: required ``max |scaled residual|`` (residual / RESIDUAL_SCALES).
        max_iterations: major-iteration limit (SNOPT "Major iterations limit", IPOPT ``max_iter``,
            Newton iterations).
        optimality_tolerance: SNOPT "Major optimality tolerance" / IPOPT ``tol``.
        feasibility_tolerance: SNOPT "Major feasibility tolerance" / IPOPT ``constr_viol_tol`` on
            the scaled defects (1e-5: above the ~3e-6 a jump of the map moves them; the Newton
            polish and the verification then hold the answer to ``tolerance``).
        stall_window, stall_tolerance: stall rule of SNOPT/IPOPT (None: off). The solve ends when
            the last ``stall_window`` evaluations hold at least two near-feasible points (max
            |scaled defect| <= 10 ``feasibility_tolerance``) and none improves the best
            near-feasible objective seen before them by more than ``stall_tolerance`` (relative);
            the best near-feasible point is the answer. Why: the solvers' optimality measures
            sit at the noise floor of the Jacobians (1e-3..1e-2) for tens of iterations while
            the objective no longer moves (docs/orbits.md).
        warm_start: first run Gauss-Newton on the periodicity (13 parameters) from the guess.
        polish: Gauss-Newton on the periodicity after the optimiser if its answer is above tolerance.
        newton_free: orbit variables the Newton method moves (None = all free variables).
        independent_defects: give SNOPT/IPOPT only a linearly independent set of defect rows
            (:func:`independent_rows`: the dependent lateral rows of a symmetric hover are left
            out); the verification checks all rows.
        scale_variables: give SNOPT/IPOPT the variables divided by their natural sizes
            (:func:`variable_scales`).
        bounds: ``(lb, ub)`` over the 20 orbit variables, default :func:`default_bounds`.
        solver_options: extra options by the solver's own names (e.g. SNOPT
            ``{"Major feasibility tolerance": 1e-10}``, IPOPT ``{"mu_strategy": "adaptive"}``);
            SNOPT's ``"Print file"`` is routed through Drake's ``CommonSolverOption.kPrintFileName``.
        verbose: 0 silent, 1 one progress line per new point the solver asks for, 2 also the
            solver's own console output.
    """

    solver: str = "snopt"
    formulation: str = "multiple"
    nodes: int = 10
    objective: str = "energy"
    steps_per_period: int = 100
    tolerance: float = 1e-8
    max_iterations: int = 60
    optimality_tolerance: float = 1e-3
    feasibility_tolerance: float = 1e-5
    stall_window: int | None = 20
    stall_tolerance: float = 1e-4
    warm_start: bool = True
    polish: bool = True
    newton_free: tuple[str, ...] | None = NEWTON_FREE_VARIABLES
    independent_defects: bool = True
    scale_variables: bool = False
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    verbose: int = 1

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; expected one of {SOLVERS}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"unknown formulation {self.formulation!r}; expected one of {FORMULATIONS}")
        if not (self.tolerance > 0):
            raise ValueError(f"tolerance must be positive, got {self.tolerance}")

    @property
    def n_nodes(self) -> int:
        return self.nodes if self.formulation == "multiple" else 1


@dataclass
class OrbitSolution:
    """The record of one solve (JSON-ready through :meth:`info`)."""

    success: bool
    status: str
    solver: str
    formulation: str
    nodes: int
    variant: str
    z: np.ndarray
    x: np.ndarray
    objective_name: str
    objective: float
    residual_scaled: np.ndarray
    residuals: dict[str, Any]
    iterations: dict[str, Any]
    wall_s: float
    violated: list[str]
    orbit: HoverOrbit | None = None
    log: list[str] = field(default_factory=list)

    def info(self) -> dict[str, Any]:
        """The solver part of an orbit file."""
        return {
            "objective": {"name": self.objective_name, "value": self.objective},
            "residuals": {"steps_per_period": int(self.residuals.get("steps_per_period", 100)),
                          "scaling": {"position_m": float(RESIDUAL_SCALES[0]), "attitude_rad": float(RESIDUAL_SCALES[3]),
                                      "velocity_m_s": float(RESIDUAL_SCALES[6]), "angular_velocity_rad_s": float(RESIDUAL_SCALES[9])},
                          "scaled_max_abs": float(np.max(np.abs(self.residual_scaled))),
                          **{k: v for k, v in self.residuals.items() if k != "steps_per_period"}},
            "solver": {"name": self.solver, "formulation": self.formulation, "nodes": self.nodes,
                       "status": self.status, "success": self.success, "iterations": self.iterations},
            "wall_time_s": round(self.wall_s, 3),
            "variables": dict(zip(VARIABLE_NAMES, map(float, self.z))),
        }  # fmt: skip


# ---------------------------------------------------------------------------------------------
def orbit_diagnostics(orbit: HoverOrbit, *, objective: str = "energy", steps_per_period: int | None = None) -> dict[str, Any]:
    """One-period residuals (scaled and unscaled) and the objective of an existing orbit, as stored
    in orbit files (``residuals`` and ``objective`` entries)."""
    K = steps_per_period or orbit.steps_per_period
    p = OrbitProblem(variant=orbit.variant, abdomen=orbit.abdomen, morphology=orbit.morphology, steps_per_period=K,
                     objective=objective, psi_N=float(orbit.kinematics.psi_N))  # fmt: skip
    ev = p.evaluate(variables_from_orbit(orbit.kinematics, orbit.X0), derivatives=False)
    return {
        "objective": {"name": objective, "value": ev.objective},
        "residuals": {"steps_per_period": K,
                      "scaling": {"position_m": float(RESIDUAL_SCALES[0]), "attitude_rad": float(RESIDUAL_SCALES[3]),
                                  "velocity_m_s": float(RESIDUAL_SCALES[6]), "angular_velocity_rad_s": float(RESIDUAL_SCALES[9])},
                      "scaled_max_abs": float(np.max(np.abs(ev.residual))),
                      **unscaled_residuals(ev.X_end[0], ev.X_start[0])},
    }  # fmt: skip


def check_guess(z: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
    """Raise ``ValueError`` naming the problem for a NaN guess, an infeasible bound set, or a
    guess outside the bounds or violating the linear inequalities."""
    z, lower, upper = (np.asarray(a, dtype=float) for a in (z, lower, upper))
    for name, a in (("initial guess", z), ("lower bounds", lower), ("upper bounds", upper)):
        if a.shape != (20,):
            raise ValueError(f"{name} must have 20 entries (the orbit variables), got shape {a.shape}")
    bad = [VARIABLE_NAMES[i] for i in np.flatnonzero(~np.isfinite(z))]
    if bad:
        raise ValueError(f"initial guess is not finite in: {', '.join(bad)}")
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
        raise ValueError("bounds contain NaN")
    crossed = [f"{VARIABLE_NAMES[i]} ({lower[i]:.6g} > {upper[i]:.6g})" for i in np.flatnonzero(lower > upper)]
    if crossed:
        raise ValueError(f"infeasible bounds, lower above upper for: {', '.join(crossed)}")
    A, b, names = linear_inequalities()
    for amp, off, limit, label in (("phi_m", "phi_0", 75.0, "|phi_0| + phi_m <= 75 deg"),
                                   ("psi_m", "psi_0", 5.0, "|psi_0| + psi_m <= 5 deg")):
        ia, io = VARIABLE_NAMES.index(amp), VARIABLE_NAMES.index(off)
        min_abs_off = 0.0 if lower[io] <= 0.0 <= upper[io] else min(abs(lower[io]), abs(upper[io]))
        if lower[ia] + min_abs_off > np.radians(limit) + 1e-15:
            raise ValueError(f"infeasible bounds: no point in the box satisfies {label} "
                             f"({amp} >= {lower[ia]:.6g}, |{off}| >= {min_abs_off:.6g})")
    out = [f"{VARIABLE_NAMES[i]} = {z[i]:.6g} not in [{lower[i]:.6g}, {upper[i]:.6g}]"
           for i in np.flatnonzero((z < lower) | (z > upper))]  # fmt: skip
    if out:
        raise ValueError(f"initial guess outside the bounds: {'; '.join(out)}")
    viol = [names[i] for i in np.flatnonzero(A @ z > b + 1e-12)]
    if viol:
        raise ValueError(f"initial guess violates {', '.join(viol)}")


def perturbed_guess(z: np.ndarray, fraction: float, rng: np.random.Generator, lower: np.ndarray,
                    upper: np.ndarray, *, held: tuple[str, ...] = ()) -> np.ndarray:
    """Move every orbit variable (except ``held``) by ``fraction`` of its bound range, with a random
    sign drawn from ``rng``; a move that would leave the box goes the other way instead (never
    clipped). Raises ``ValueError`` if neither direction stays inside."""
    z, lower, upper = (np.asarray(a, dtype=float) for a in (z, lower, upper))
    sign = rng.choice([-1.0, 1.0], size=20)
    out = z.copy()
    for i, name in enumerate(VARIABLE_NAMES):
        if name in held:
            continue
        d = fraction * (upper[i] - lower[i])
        for s in (sign[i], -sign[i]):
            if lower[i] <= z[i] + s * d <= upper[i]:
                out[i] = z[i] + s * d
                break
        else:
            raise ValueError(f"cannot move {name} by {fraction:g} of its range inside the bounds")
    return out


def _project_feasible(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, float]:
    """Clip to the box and pull the amplitudes ``phi_m``/``psi_m`` in until ``|offset| + amplitude``
    meets its limit; returns the point and the largest move."""
    y = np.clip(x, lower, upper)
    A, b, _ = linear_inequalities()
    for amp, off, limit in (("phi_m", "phi_0", 75.0), ("psi_m", "psi_0", 5.0)):
        ia, io = VARIABLE_NAMES.index(amp), VARIABLE_NAMES.index(off)
        excess = y[ia] + abs(y[io]) - np.radians(limit)
        if excess > 0:
            take = min(excess, y[ia] - lower[ia])
            y[ia] -= take
            y[io] -= np.sign(y[io]) * (excess - take)
    return y, float(np.max(np.abs(y - x)))


def _violations(problem: OrbitProblem, ev: Evaluation, lower: np.ndarray, upper: np.ndarray,
                tol: float) -> list[str]:
    names = problem.residual_names
    out = [f"{names[i]} = {ev.residual[i]:.3e} (scaled)" for i in np.flatnonzero(np.abs(ev.residual) > tol)]
    x = ev.x
    vn = problem.variable_names
    out += [f"bound {vn[i]} = {x[i]:.6g} not in [{lower[i]:.6g}, {upper[i]:.6g}]"
            for i in np.flatnonzero((x < lower - 1e-12) | (x > upper + 1e-12))]  # fmt: skip
    A, b, inames = linear_inequalities()
    out += [inames[i] for i in np.flatnonzero(A @ x[:20] > b + 1e-12)]
    return out


def _progress_printer(verbose: int, log: list[str], t0: float) -> Callable[[Evaluation, int], None]:
    def show(ev: Evaluation, count: int) -> None:
        line = (f"eval {count:4d}  max|r| {np.max(np.abs(ev.residual)):.3e}  objective {ev.objective:.8g}"
                f"  {'J' if ev.jacobian is not None else ' '}  t {time.perf_counter() - t0:7.1f} s")  # fmt: skip
        log.append(line)
        if verbose >= 1:
            print(line, file=sys.stderr, flush=True)

    return show


def solve_orbit(
    init: HoverOrbit,
    *,
    variant: str | None = None,
    options: OrbitSolveOptions | None = None,
    guess: np.ndarray | None = None,
) -> OrbitSolution:
    """Solve for a periodic hover orbit of ``variant`` (default: the initial orbit's) from ``init``.

    Args:
        init: orbit giving the initial guess (kinematics and ``X0``), the abdomen mode and, when its
            variant is the target variant, the morphology.
        guess: overrides the 20 orbit variables of ``init`` as the initial guess.

    Returns the solution record with ``orbit`` set. Raises ``ValueError`` for bad input and
    :class:`OrbitSolveError` if the solve does not end on a periodic orbit within tolerance.
    """
    opts = options or OrbitSolveOptions()
    variant = variant or init.variant
    morphology = init.morphology if variant == init.variant else None
    z0 = variables_from_orbit(init.kinematics, init.X0) if guess is None else np.asarray(guess, float)
    lb20, ub20 = opts.bounds if opts.bounds is not None else default_bounds(F0)
    lb20, ub20 = np.asarray(lb20, float).copy(), np.asarray(ub20, float).copy()
    check_guess(z0, lb20, ub20)
    log: list[str] = []
    t0 = time.perf_counter()
    problem = OrbitProblem(variant=variant, abdomen=init.abdomen, morphology=morphology,
                           steps_per_period=opts.steps_per_period, nodes=opts.n_nodes, objective=opts.objective,
                           psi_N=float(init.kinematics.psi_N),
                           progress=_progress_printer(opts.verbose, log, t0))  # fmt: skip
    for held in problem.fixed_variables():  # variables without effect: held at the guess
        i = VARIABLE_NAMES.index(held)
        lb20[i] = ub20[i] = z0[i]

    def say(s: str) -> None:
        log.append(s)
        if opts.verbose >= 1:
            print(s, file=sys.stderr, flush=True)

    iterations: dict[str, Any] = {}
    status_parts: list[str] = []
    z = z0.copy()
    if opts.warm_start and opts.solver != "newton":
        p1 = OrbitProblem(variant=variant, abdomen=init.abdomen, morphology=morphology,
                          steps_per_period=opts.steps_per_period, nodes=1, objective=opts.objective,
                          psi_N=float(init.kinematics.psi_N), progress=problem.progress)  # fmt: skip
        lb1, ub1 = p1.bounds()
        lb1[:20], ub1[:20] = lb20, ub20
        warm = newton_solve(p1, z, lower=lb1, upper=ub1, free=opts.newton_free, tol=1e-6, max_iterations=15,
                            inequalities=linear_inequalities()[:2], log=say)  # fmt: skip
        z = warm.x
        iterations["warm_start_newton"] = warm.iterations
        status_parts.append(f"warm start: newton {warm.message}")
    x0 = problem.initial_guess(z)
    lower, upper = problem.bounds(F0)
    lower[:20], upper[:20] = lb20, ub20

    if opts.solver == "newton":
        res = newton_solve(problem, x0, lower=lower, upper=upper, free=opts.newton_free,
                           tol=opts.tolerance * 1e-2, max_iterations=opts.max_iterations,
                           inequalities=linear_inequalities()[:2], log=say)  # fmt: skip
        x = res.x
        iterations["newton"] = res.iterations
        status_parts.append(f"newton: {res.message}")
        solver_ok = res.converged
    else:
        x, solver_status, solver_ok, its = _solve_program(problem, x0, lower, upper, opts, say)
        iterations.update(its)
        status_parts.append(solver_status)

    iterations["solver_converged"] = bool(solver_ok)
    # The solvers keep bounds and linear rows to their own feasibility tolerances (~1e-9..1e-7):
    # project onto them (reported, never silent) and let the polish restore periodicity.
    x, moved = _project_feasible(x, lower, upper)
    if moved > 0:
        status_parts.append(f"projected onto bounds and inequalities (max move {moved:.1e})")
    ev = problem.evaluate(x, derivatives=False)
    ineq = linear_inequalities()[:2]
    if opts.polish and np.max(np.abs(ev.residual)) > opts.tolerance:
        polish_its = 0
        for free in ((opts.newton_free, None) if opts.newton_free is not None else (None,)):
            pol = newton_solve(problem, x, lower=lower, upper=upper, free=free, tol=opts.tolerance * 1e-2,
                               max_iterations=8, inequalities=ineq, log=say)  # fmt: skip
            x = pol.x
            polish_its += pol.iterations
            if pol.converged:
                break
        iterations["polish_newton"] = polish_its
        status_parts.append(f"polished by newton: {pol.message}")
        ev = problem.evaluate(x, derivatives=False)

    # Verify on the exact model: one single-shooting period from the solved z.
    zf = x[:20]
    check = OrbitProblem(variant=variant, abdomen=init.abdomen, morphology=problem.morphology,
                         steps_per_period=opts.steps_per_period, nodes=1, objective=opts.objective,
                         psi_N=float(init.kinematics.psi_N))  # fmt: skip
    evs = check.evaluate(zf, derivatives=False)
    violated = _violations(check, evs, lower[:20], upper[:20], opts.tolerance)
    if problem.nodes > 1:
        violated += [v for v in _violations(problem, ev, lower, upper, opts.tolerance) if "defect" in v]
    success = not violated
    residuals = {"steps_per_period": opts.steps_per_period, **unscaled_residuals(evs.X_end[0], evs.X_start[0])}
    status = "; ".join(status_parts)
    sol = OrbitSolution(
        success=success, status=status, solver=opts.solver, formulation=opts.formulation, nodes=problem.nodes,
        variant=variant, z=zf.copy(), x=x.copy(), objective_name=opts.objective, objective=evs.objective,
        residual_scaled=evs.residual.copy(), residuals=residuals, iterations=iterations,
        wall_s=time.perf_counter() - t0, violated=violated, log=log,
    )  # fmt: skip
    say(f"{'success' if success else 'FAILED'}: max|r| {np.max(np.abs(evs.residual)):.3e} (scaled), objective "
        f"{evs.objective:.8g}, {sol.wall_s:.1f} s; {status}")  # fmt: skip
    if not success:
        raise OrbitSolveError(f"orbit solve failed ({status}); violated: {'; '.join(violated)}", sol)
    info = {"provenance": f"solved by expert.orbit_finder ({opts.solver}, {opts.formulation} shooting) from "
                          f"{init.info.get('provenance', 'an initial orbit')!s}"[:400]}  # fmt: skip
    info.update(sol.info())
    sol.orbit = HoverOrbit(variant=variant, kinematics=kinematics_from_variables(zf, float(init.kinematics.psi_N)),
                           X0=initial_state_from_variables(zf), morphology=problem.morphology, abdomen=init.abdomen,
                           steps_per_period=opts.steps_per_period, info=info)  # fmt: skip
    return sol


# ---------------------------------------------------------------------------------------------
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


def _build_program(problem: OrbitProblem, x0: np.ndarray, lower: np.ndarray | None = None,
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

def _solve_program(problem: OrbitProblem, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   opts: OrbitSolveOptions, say: Callable[[str], None]) -> tuple[np.ndarray, str, bool, dict]:
    from pydrake.solvers import CommonSolverOption, IpoptSolver, SnoptSolver, SolverOptions

    rows = None
    its: dict[str, Any] = {}
    if opts.independent_defects:
        ev0 = problem.evaluate(x0)
        rows = independent_rows(ev0.jacobian, ev0.residual)
        dropped = [problem.residual_names[i] for i in sorted(set(range(problem.n_residuals)) - set(rows.tolist()))]
        its["dependent_rows_left_out"] = dropped
        if dropped:
            say(f"{len(dropped)} dependent, satisfied defect rows left out of the program: {', '.join(dropped)}")
    scale = variable_scales(problem.nodes) if opts.scale_variables else None
    prog, pvars, _, _ = _build_program(problem, x0, lower, upper, rows, scale)
    vs = np.ones(problem.n_variables) if scale is None else scale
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
                            start=problem.evaluate(x0, derivatives=False))  # fmt: skip
    printer = problem.progress
    problem.progress = monitor.chain(printer)
    n_before = problem._count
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
    its["evaluations"] = problem._count - n_before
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


def variable_scales(nodes: int) -> np.ndarray:
    """Natural sizes of the decision variables (the Newton method's, ``1e4 x`` the central-difference
    half-steps): 1 rad for most angles, 0.2 for ``phi_K``/``psi``, 0.3 m/s, 10 Hz, 10 rad/s; nodes
    1 cm, 1 rad, 0.3 m/s, 10 rad/s. The program's variables are ``x / scale`` (O(1) moves)."""
    return np.concatenate([FD_STEPS * 1e4, np.tile(NODE_FD_STEPS * 1e4, nodes - 1)])


class _Stalled(Exception):
    """Raised from a function evaluation to end a solve whose objective has stopped improving."""


class _StallMonitor:
    """Watches every point the solver asks for. A point is near-feasible when its max |scaled
    defect| is at most ``near_feasible``. The solve is stopped (by raising :class:`_Stalled` from
    the evaluation) when the last ``window`` evaluations hold at least two near-feasible points
    and none of them improves the best near-feasible objective seen before the window by more than
    ``tolerance`` (relative). ``best_x`` is the best near-feasible point evaluated (the start
    point, periodic after the warm start, counts)."""

    def __init__(self, *, window: int | None, tolerance: float, near_feasible: float, start: Evaluation) -> None:
        self.window, self.tolerance, self.near_feasible = window, tolerance, near_feasible
        self.history: list[tuple[float, bool]] = []  # (objective, near-feasible) per evaluation
        self.best_x: np.ndarray | None = None
        self.best_objective = np.inf
        self.reason = ""
        self._observe(start)

    def _observe(self, ev: Evaluation) -> None:
        feasible = bool(np.max(np.abs(ev.residual)) <= self.near_feasible)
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
