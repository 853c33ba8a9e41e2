"""Find periodic hover orbits with Drake ``MathematicalProgram`` (SNOPT by default, IPOPT selectable),
or with the plain Gauss-Newton method of :mod:`expert.orbit_newton`.

This module is the entry point of the orbit finder: :func:`solve_orbit` checks the guess, warms it up
with Gauss-Newton, solves, projects, polishes and verifies. Its parts, one job each:

* :mod:`expert.orbit_variables`: the 20 orbit variables, node variables, scales, conversions;
* :mod:`expert.orbit_bounds`: the reference's box (singular ends moved inside by 1e-3), the linear
  inequalities ``|phi_0| + phi_m <= 75 deg``, ``|psi_0| + psi_m <= 5 deg``, guess checks;
* :mod:`expert.orbit_problem`: the batched one-period map, defects, objectives and their
  derivatives (batched central differences, cached per ``x`` so cost and constraints share one
  batched simulation);
* :mod:`expert.orbit_program`: the Drake program (only a linearly independent subset of the defect
  rows: the symmetric hover has 5 dependent lateral rows, which break LICQ) and its SNOPT/IPOPT solve;
* :mod:`expert.orbit_solve_options`: :class:`OrbitSolveOptions`.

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

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from fwuav_drake.orbit import HoverOrbit

from .orbit_bounds import check_guess, default_bounds, linear_inequalities, perturbed_guess, project_feasible
from .orbit_newton import newton_solve
from .orbit_problem import Evaluation, OrbitProblem
from .orbit_program import SNOPT_INFO, solve_orbit_program
from .orbit_solve_options import FORMULATIONS, ORBIT_SOLVERS, OrbitSolveOptions
from .orbit_variables import F0, RESIDUAL_SCALES, VARIABLE_NAMES, unscaled_residuals, variables_from_orbit
from .orbit_variables import initial_state_from_variables, kinematics_from_variables

# The orbit finder's public names, wherever they live (the command line and the pipeline import them here).
__all__ = ["OrbitSolveOptions", "OrbitSolution", "OrbitSolveError", "solve_orbit", "check_guess", "perturbed_guess",
           "orbit_diagnostics",
           "ORBIT_SOLVERS", "FORMULATIONS", "SNOPT_INFO"]  # fmt: skip


class OrbitSolveError(RuntimeError):
    """A solve that did not end on a periodic orbit; carries the solution record."""

    def __init__(self, message: str, solution: "OrbitSolution") -> None:
        super().__init__(message)
        self.solution = solution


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
            "residuals": _residual_record(int(self.residuals.get("steps_per_period", 100)), self.residual_scaled,
                                          {k: v for k, v in self.residuals.items() if k != "steps_per_period"}),
            "solver": {"name": self.solver, "formulation": self.formulation, "nodes": self.nodes,
                       "status": self.status, "success": self.success, "iterations": self.iterations},
            "wall_time_s": round(self.wall_s, 3),
            "variables": dict(zip(VARIABLE_NAMES, map(float, self.z))),
        }  # fmt: skip


def _residual_record(steps_per_period: int, scaled: np.ndarray, unscaled: dict[str, Any]) -> dict[str, Any]:
    """The ``residuals`` entry of an orbit file: step count, the scales [m, rad, m/s, rad/s], the
    largest scaled residual, then the unscaled entries of :func:`unscaled_residuals`."""
    return {"steps_per_period": steps_per_period,
            "scaling": {"position_m": float(RESIDUAL_SCALES[0]), "attitude_rad": float(RESIDUAL_SCALES[3]),
                        "velocity_m_s": float(RESIDUAL_SCALES[6]), "angular_velocity_rad_s": float(RESIDUAL_SCALES[9])},
            "scaled_max_abs": float(np.max(np.abs(scaled))),
            **unscaled}  # fmt: skip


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
        "residuals": _residual_record(K, ev.residual, unscaled_residuals(ev.X_end[0], ev.X_start[0])),
    }  # fmt: skip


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
        x, solver_status, solver_ok, its = solve_orbit_program(problem, x0, lower, upper, opts, say)
        iterations.update(its)
        status_parts.append(solver_status)

    iterations["solver_converged"] = bool(solver_ok)
    # The solvers keep bounds and linear rows to their own feasibility tolerances (~1e-9..1e-7):
    # project onto them (reported, never silent) and let the polish restore periodicity.
    x, moved = project_feasible(x, lower, upper)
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
