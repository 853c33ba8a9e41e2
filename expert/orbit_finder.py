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
from .orbit_program import SNOPT_INFO
from .orbit_solve_options import FORMULATIONS, ORBIT_SOLVERS, OrbitSolveOptions
from .orbit_variables import F0, RESIDUAL_SCALES, VARIABLE_INDEX, VARIABLE_NAMES, unscaled_residuals, variables_from_orbit
from .orbit_variables import initial_state_from_variables, kinematics_from_variables

# The orbit finder's public names, wherever they live (the command line and the pipeline import them here).
__all__ = ["OrbitSolveOptions", "OrbitSolution", "OrbitSolveError", "solve_orbit", "prepare_orbit_program",
           "OrbitProgramSetup", "check_guess", "perturbed_guess",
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
    """One-period residuals (scaled and unscaled; the translation ``v T`` removed) and the objective
    of an existing orbit, as stored in orbit files (``residuals`` and ``objective`` entries)."""
    K = steps_per_period or orbit.steps_per_period
    p = OrbitProblem(variant=orbit.variant, abdomen=orbit.abdomen, morphology=orbit.morphology, steps_per_period=K,
                     objective=objective, psi_N=float(orbit.kinematics.psi_N), velocity=orbit.velocity,
                     wind=orbit.wind)  # fmt: skip
    z = variables_from_orbit(orbit.kinematics, orbit.X0)
    ev = p.evaluate(z, derivatives=False)
    target = p.translated(ev.X_start[:1], z[None])[0]  # X0 advanced by v T
    return {
        "objective": {"name": objective, "value": ev.objective},
        "residuals": _residual_record(K, ev.residual, unscaled_residuals(ev.X_end[0], target)),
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


def solve_orbit(init: HoverOrbit, **settings: Any) -> OrbitSolution:
    """Solve for a periodic orbit from ``init``: ``prepare_orbit_program(init, **settings).solve()``.

    Keyword arguments (those of :func:`prepare_orbit_program`):
        variant: the model variant (default: the initial orbit's).
        options: :class:`OrbitSolveOptions` (default: its defaults).
        guess: overrides the 20 orbit variables of ``init`` as the initial guess (in ``init``'s air frame:
            its start velocity minus its wind).
        velocity: mean inertial velocity ``v`` [m/s] of the orbit, ``x(T) = x(0) + v T`` (default 0:
            a hover).
        wind: steady inertial wind ``w`` [m/s] (default still air); the orbit is the one whose
            air-relative mean velocity is ``v - w``.

    ``init`` gives the initial guess (kinematics and ``X0``), the abdomen mode and, when its variant
    is the target variant, the morphology. Returns the solution record with ``orbit`` set. Raises
    ``ValueError`` for bad input and :class:`OrbitSolveError` if the solve does not end on a periodic
    orbit within tolerance.
    """
    return prepare_orbit_program(init, **settings).solve()


def prepare_orbit_program(
    init: HoverOrbit,
    *,
    variant: str | None = None,
    options: OrbitSolveOptions | None = None,
    guess: np.ndarray | None = None,
    velocity: Any = None,
    wind: Any = None,
) -> "OrbitProgramSetup":
    """Everything :func:`solve_orbit` does before the optimiser: checks, the continuation in the
    air-relative velocity from ``init``'s to ``v - w`` (steps of at most 0.1 m/s, each from its
    neighbour; :func:`expert.orbit_continuation.continue_family`), the Gauss-Newton warm start, and the
    finder's ``MathematicalProgram`` at the warm-started point with its scaling and independent
    defect rows. Add costs or constraints to ``setup.prog`` (orbit variables by name with
    :meth:`OrbitProgramSetup.orbit_variable`), then :meth:`OrbitProgramSetup.solve` runs the solver,
    the projection, the polish and the verification exactly as :func:`solve_orbit` does, and also
    checks the added constraints (docs/orbits.md, "Adding your own constraint")."""
    from .orbit_continuation import continue_family
    from .orbit_program import finder_program

    from fwuav_drake.periodic_orbit import orbit_in_wind
    from fwuav_drake.validation import three_numbers

    opts = options or OrbitSolveOptions()
    v = three_numbers(velocity, "velocity")
    w = three_numbers(wind, "wind")
    variant = variant or init.variant
    morphology = init.morphology if variant == init.variant else None
    air_init = orbit_in_wind(init, -init.wind)  # the initial orbit in its air's frame
    z0 = variables_from_orbit(air_init.kinematics, air_init.X0) if guess is None else np.asarray(guess, float)
    lb20, ub20 = opts.bounds if opts.bounds is not None else default_bounds(F0)
    lb20, ub20 = np.asarray(lb20, float).copy(), np.asarray(ub20, float).copy()
    check_guess(z0, lb20, ub20)
    log: list[str] = []
    t0 = time.perf_counter()
    common = dict(variant=variant, abdomen=init.abdomen, morphology=morphology, steps_per_period=opts.steps_per_period,
                  objective=opts.objective, psi_N=float(init.kinematics.psi_N), velocity=v, wind=w)
    problem = OrbitProblem(nodes=opts.n_nodes, progress=_progress_printer(opts.verbose, log, t0), **common)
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
    a_init, a = air_init.velocity, v - w
    if np.any(a != a_init):
        gap = float(np.linalg.norm(a - a_init))
        start = air_init if guess is None else HoverOrbit(
            variant=air_init.variant, kinematics=kinematics_from_variables(z0, float(init.kinematics.psi_N)),
            X0=initial_state_from_variables(z0), morphology=air_init.morphology, abdomen=air_init.abdomen,
            velocity=a_init)
        fam = continue_family(start, (a - a_init) / gap, [0.0, gap], origin=a_init, log=say)
        last = fam.members[-1]
        z = variables_from_orbit(last.orbit.kinematics, last.orbit.X0)
        iterations["continuation_members"] = len(fam.members) - 1
        status_parts.append(f"continuation in air velocity from {a_init.tolist()} m/s: "
                            + ("reached" if fam.end is None else f"ended at {np.linalg.norm(last.orbit.velocity - a_init):.4g} "
                               f"of {gap:.4g} m/s"))
    if np.any(w != 0):  # from the air's frame into the ground frame
        z[VARIABLE_INDEX["xdot0_x"] : VARIABLE_INDEX["xdot0_z"] + 1] += w
    if opts.warm_start and opts.solver != "newton":
        p1 = OrbitProblem(nodes=1, progress=problem.progress, **common)
        lb1, ub1 = p1.bounds()
        lb1[:20], ub1[:20] = lb20, ub20
        warm = newton_solve(p1, np.clip(z, lb20, ub20), lower=lb1, upper=ub1, free=opts.newton_free, tol=1e-6,
                            max_iterations=15, inequalities=linear_inequalities()[:2], log=say)  # fmt: skip
        z = warm.x
        iterations["warm_start_newton"] = warm.iterations
        status_parts.append(f"warm start: newton {warm.message}")
    x0 = problem.initial_guess(np.clip(z, lb20, ub20))
    lower, upper = problem.bounds(F0)
    lower[:20], upper[:20] = lb20, ub20
    if opts.solver == "newton":  # no optimiser, no program: Newton works on the problem itself
        prog, pvars, scale = None, np.empty(0, dtype=object), np.ones(problem.n_variables)
    else:
        prog, pvars, scale = finder_program(problem, x0, lower, upper, opts, say, iterations)
    return OrbitProgramSetup(prog=prog, variables=pvars, scale=scale, problem=problem, x0=x0, lower=lower,
                             upper=upper, options=opts, init=init, variant=variant, log=log, say=say,
                             iterations=iterations, status_parts=status_parts, t0=t0,
                             n_finder_constraints=0 if prog is None else len(prog.GetAllConstraints()))


@dataclass
class OrbitProgramSetup:
    """The finder's program, warm-started, ready for a user's costs and constraints
    (:func:`prepare_orbit_program`).

    Attributes:
        prog: the ``MathematicalProgram``; its variables are ``x / scale`` (``x`` the decision vector:
            20 orbit variables, then the node variables). None for ``solver="newton"``, which
            solves the problem without a program.
        variables: the program's decision variables (n,).
        scale: (n,) the variables' scales (ones unless ``scale_variables``).
        problem: the :class:`OrbitProblem` whose batched simulation gives defects and cost.
        x0: the warm-started decision vector (the initial guess set in ``prog``).
        lower, upper: the finder's bounds on the decision vector.
    """

    prog: Any
    variables: np.ndarray
    scale: np.ndarray
    problem: OrbitProblem
    x0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    options: OrbitSolveOptions
    init: HoverOrbit
    variant: str
    log: list[str]
    say: Callable[[str], None]
    iterations: dict[str, Any]
    status_parts: list[str]
    t0: float
    n_finder_constraints: int

    def orbit_variable(self, name: str) -> Any:
        """The orbit variable ``name`` (:data:`expert.orbit_variables.VARIABLE_NAMES`, in its own
        units: rad, m/s, Hz, rad/s) as an expression of the program's variables."""
        if name not in VARIABLE_INDEX:
            raise ValueError(f"no orbit variable is named {name!r}; expected one of {', '.join(VARIABLE_NAMES)}")
        if self.prog is None:
            raise ValueError("solver 'newton' builds no program: choose snopt or ipopt to add costs or constraints")
        i = VARIABLE_INDEX[name]
        return float(self.scale[i]) * self.variables[i]

    def added_constraints(self) -> list[Any]:
        """The constraint bindings added to ``prog`` after the finder built it (none without a program)."""
        return [] if self.prog is None else list(self.prog.GetAllConstraints())[self.n_finder_constraints:]

    def added_violations(self, x: np.ndarray, tol: float = 1e-7) -> list[str]:
        """The added constraints violated by more than ``tol`` at the decision vector ``x``."""
        out = []
        for b in self.added_constraints():
            idx = [self.prog.FindDecisionVariableIndex(var) for var in b.variables()]
            val = np.asarray(b.evaluator().Eval(np.asarray(x)[idx] / self.scale[idx]), float)
            lo, hi = b.evaluator().lower_bound(), b.evaluator().upper_bound()
            worst = float(np.max(np.maximum(lo - val, val - hi), initial=0.0))
            if worst > tol:
                out.append(f"added constraint {b.evaluator().get_description() or type(b.evaluator()).__name__} "
                           f"violated by {worst:.3g}")
        return out

    def _added_linear_rows(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The added linear and bounding-box constraints on the 20 orbit variables as ``A z <= b``
        rows, so the Newton polish keeps them (other added constraints are only checked)."""
        from pydrake.solvers import BoundingBoxConstraint, LinearConstraint

        rows, rhs = [], []
        for b in self.added_constraints():
            ev = b.evaluator()
            if not isinstance(ev, (LinearConstraint, BoundingBoxConstraint)):
                continue
            idx = np.array([self.prog.FindDecisionVariableIndex(var) for var in b.variables()])
            if np.any(idx >= 20):
                continue
            A = ev.GetDenseA() if isinstance(ev, LinearConstraint) else np.eye(len(idx))
            A = A / self.scale[idx]  # in orbit variables
            for r in range(A.shape[0]):
                full = np.zeros(20)
                full[idx] = A[r]
                if np.isfinite(ev.upper_bound()[r]):
                    rows.append(full), rhs.append(ev.upper_bound()[r])
                if np.isfinite(ev.lower_bound()[r]):
                    rows.append(-full), rhs.append(-ev.lower_bound()[r])
        return (np.array(rows), np.array(rhs)) if rows else None

    def solve(self) -> OrbitSolution:
        """Run the solver (or Newton) on ``prog``, project, polish and verify; see :func:`solve_orbit`."""
        from .orbit_program import run_orbit_program

        opts, problem, say = self.options, self.problem, self.say
        lower, upper, iterations, status_parts = self.lower, self.upper, self.iterations, self.status_parts
        ineq = linear_inequalities()[:2]
        added = self._added_linear_rows()
        if added is not None:
            ineq = (np.vstack([ineq[0], added[0]]), np.concatenate([ineq[1], added[1]]))
        if opts.solver == "newton":
            res = newton_solve(problem, self.x0, lower=lower, upper=upper, free=opts.newton_free,
                               tol=opts.tolerance * 1e-2, max_iterations=opts.max_iterations,
                               inequalities=ineq, log=say)  # fmt: skip
            x = res.x
            iterations["newton"] = res.iterations
            status_parts.append(f"newton: {res.message}")
            solver_ok = res.converged
        else:
            admissible = (lambda xx: not self.added_violations(xx, 1e-6)) if self.added_constraints() else None
            x, solver_status, solver_ok, its = run_orbit_program(problem, self.prog, self.variables, self.scale, self.x0,
                                                                 opts, say, iterations, admissible=admissible)
            iterations.update(its)
            status_parts.append(solver_status)
        return _finish(self, x, solver_ok, ineq)


def _finish(setup: OrbitProgramSetup, x: np.ndarray, solver_ok: bool, ineq: tuple[np.ndarray, np.ndarray]) -> OrbitSolution:
    """Projection, polish and verification of the solver's answer ``x``; the solution record."""
    opts, problem, say, init, variant = setup.options, setup.problem, setup.say, setup.init, setup.variant
    lower, upper, iterations, status_parts = setup.lower, setup.upper, setup.iterations, setup.status_parts
    iterations["solver_converged"] = bool(solver_ok)
    # The solvers keep bounds and linear rows to their own feasibility tolerances (~1e-9..1e-7):
    # project onto them (reported, never silent) and let the polish restore periodicity.
    x, moved = project_feasible(x, lower, upper)
    if moved > 0:
        status_parts.append(f"projected onto bounds and inequalities (max move {moved:.1e})")
    ev = problem.evaluate(x, derivatives=False)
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
                         psi_N=float(init.kinematics.psi_N), velocity=problem.velocity, wind=problem.wind)  # fmt: skip
    evs = check.evaluate(zf, derivatives=False)
    violated = _violations(check, evs, lower[:20], upper[:20], opts.tolerance)
    if problem.nodes > 1:
        violated += [v for v in _violations(problem, ev, lower, upper, opts.tolerance) if "defect" in v]
    violated += setup.added_violations(x)
    success = not violated
    target = check.translated(evs.X_start[:1], zf[None])[0]
    residuals = {"steps_per_period": opts.steps_per_period, **unscaled_residuals(evs.X_end[0], target)}
    status = "; ".join(status_parts)
    sol = OrbitSolution(
        success=success, status=status, solver=opts.solver, formulation=opts.formulation, nodes=problem.nodes,
        variant=variant, z=zf.copy(), x=x.copy(), objective_name=opts.objective, objective=evs.objective,
        residual_scaled=evs.residual.copy(), residuals=residuals, iterations=iterations,
        wall_s=time.perf_counter() - setup.t0, violated=violated, log=setup.log,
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
                           steps_per_period=opts.steps_per_period, info=info, velocity=problem.velocity,
                           wind=problem.wind)  # fmt: skip
    return sol
