"""What :func:`expert.orbit_finder.solve_orbit` is asked to do: the solvers, the shooting
formulations and the frozen options of one solve."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .orbit_newton import NEWTON_FREE_VARIABLES

__all__ = ["ORBIT_SOLVERS", "FORMULATIONS", "OrbitSolveOptions"]

ORBIT_SOLVERS = ("snopt", "ipopt", "newton")
FORMULATIONS = ("single", "multiple")


@dataclass(frozen=True)
class OrbitSolveOptions:
    """Options of :func:`expert.orbit_finder.solve_orbit`.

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
            (:func:`expert.orbit_program.independent_rows`: the dependent lateral rows of a symmetric hover are left
            out); the verification checks all rows.
        scale_variables: give SNOPT/IPOPT the variables divided by their natural sizes
            (:func:`expert.orbit_variables.variable_scales`).
        bounds: ``(lb, ub)`` over the 20 orbit variables, default :func:`expert.orbit_bounds.default_bounds`.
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
        if self.solver not in ORBIT_SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; expected one of {ORBIT_SOLVERS}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"unknown formulation {self.formulation!r}; expected one of {FORMULATIONS}")
        if not (self.tolerance > 0):
            raise ValueError(f"tolerance must be positive, got {self.tolerance}")

    @property
    def n_nodes(self) -> int:
        return self.nodes if self.formulation == "multiple" else 1
