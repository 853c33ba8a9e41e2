"""Damped Gauss-Newton on the periodicity defects: the warm-up (and stand-alone "newton" method) of
the orbit finder.

Each iteration takes the minimum-norm step (in variables scaled by their natural sizes) that zeroes
the linearised scaled residual, over the free variables not held at an active bound, truncating
singular values below ``rcond`` times the largest (the lateral rows of a symmetric hover are zero to
round-off and carry no information). The step is halved while it does not reduce the residual norm.
Near the jump scale of the map (max |scaled residual| below ``JUMP_REGIME``) a step that does not
decrease the residual is taken anyway, a few times: it lands in a neighbouring smooth cell, where
the next steps usually converge. It does not look at the objective: it finds the periodic orbit
nearest the guess.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .orbit_problem import Evaluation, OrbitProblem
from .orbit_variables import VARIABLE_NAMES, variable_scales

__all__ = ["NewtonResult", "newton_solve", "NEWTON_FREE_VARIABLES"]

#: The parameters the warm-up moves by default: all but the abdomen (3) and the wing-deviation
#: parameters (psi_m, psi_a, psi_0). These are the hint's 13 plus the lateral velocity xdot0_y,
#: which alone closes the lateral rows when the guess is not symmetric (it stays ~1e-14 otherwise).
NEWTON_FREE_VARIABLES = ("beta", "phi_m", "phi_K", "phi_0", "theta_m", "theta_C", "theta_0", "theta_a",
                         "xdot0_x", "xdot0_y", "xdot0_z", "f", "theta_B0", "W")  # fmt: skip

#: Below this max |scaled residual| the map's jumps (~2e-5 per crossing) dominate: a full step
#: that does not decrease the residual is taken anyway (it lands in a neighbouring smooth cell).
JUMP_REGIME = 1e-3


@dataclass
class NewtonResult:
    """Outcome of :func:`newton_solve`."""

    x: np.ndarray
    evaluation: Evaluation
    converged: bool
    iterations: int
    history: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    message: str = ""


def newton_solve(
    problem: OrbitProblem,
    x0: np.ndarray,
    *,
    lower: np.ndarray,
    upper: np.ndarray,
    free: Sequence[str] | None = NEWTON_FREE_VARIABLES,
    tol: float = 1e-10,
    max_iterations: int = 20,
    rcond: float = 1e-9,
    inequalities: tuple[np.ndarray, np.ndarray] | None = None,
    log: Callable[[str], None] | None = None,
) -> NewtonResult:
    """Drive the scaled residual of ``problem`` to ``max|r| <= tol`` from ``x0``.

    Args:
        free: names of the orbit variables to move (None: all 20); node variables always move.
        lower, upper: bounds on the full decision vector; steps are clipped to them and variables
            held at a bound with an outward step are frozen for that iteration.
        inequalities: ``(A, b)`` with ``A z[:20] <= b``; rows within 1e-9 of active (or violated)
            are added to the step equations as ``A_i dz = b_i - A_i z`` (held on their boundary).
    """
    t_start = time.perf_counter()
    x = np.asarray(x0, dtype=float).copy()
    n = problem.n_variables
    names = set(VARIABLE_NAMES if free is None else free)
    mask = np.array([nm in names for nm in VARIABLE_NAMES] + [True] * (n - 20))
    for held in problem.fixed_variables():
        mask[VARIABLE_NAMES.index(held)] = False
    scale = variable_scales(problem.nodes)
    ev = problem.evaluate(x)
    history = [float(np.max(np.abs(ev.residual)))]
    say = log or (lambda s: None)
    say(f"newton it 0: max|r| {history[-1]:.3e}  objective {ev.objective:.6g}  ({ev.wall_s:.1f} s)")
    converged = history[-1] <= tol
    it = 0
    forced, max_forced = 0, 6
    while not converged and it < max_iterations:
        it += 1
        J = ev.jacobian
        active = mask.copy()
        rows, rhs = J, -ev.residual
        if inequalities is not None:
            Ai, bi = inequalities
            slack = bi - Ai @ x[:20]
            act = slack < 1e-9
            if np.any(act):
                Ax = np.zeros((int(act.sum()), n))
                Ax[:, :20] = Ai[act]
                w = 1e3  # rows of the same order as the scaled residual rows
                rows, rhs = np.vstack([J, w * Ax]), np.concatenate([-ev.residual, w * slack[act]])
        for _ in range(3):
            A = rows[:, active] * scale[active]
            dz = np.zeros(n)
            dz[active] = np.linalg.lstsq(A, rhs, rcond=rcond)[0] * scale[active]
            out = ((x + dz < lower) & (dz < 0)) | ((x + dz > upper) & (dz > 0))
            at_bound = out & ((x <= lower + 1e-15) | (x >= upper - 1e-15))
            if not np.any(at_bound):
                break
            active &= ~at_bound
        step, accepted = 1.0, False
        r0 = np.linalg.norm(ev.residual)
        for _ in range(6):
            x_try = np.clip(x + step * dz, lower, upper)
            ev_try = problem.evaluate(x_try, derivatives=False)
            if np.linalg.norm(ev_try.residual) < r0:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            if history[-1] < JUMP_REGIME and forced < max_forced:
                forced += 1
                step = 1.0
                x_try = np.clip(x + dz, lower, upper)
                say(f"newton it {it}: no decrease (jump regime); full step taken ({forced}/{max_forced})")
            else:
                say(f"newton it {it}: no decrease along the step; stopping")
                break
        x = x_try
        ev = problem.evaluate(x)
        history.append(float(np.max(np.abs(ev.residual))))
        say(f"newton it {it}: max|r| {history[-1]:.3e}  step {step:g}  objective {ev.objective:.6g}")
        converged = history[-1] <= tol
    msg = "converged" if converged else f"not converged after {it} iterations (max|r| {history[-1]:.3e})"
    return NewtonResult(x=x, evaluation=ev, converged=converged, iterations=it, history=history,
                        wall_s=time.perf_counter() - t_start, message=msg)  # fmt: skip
