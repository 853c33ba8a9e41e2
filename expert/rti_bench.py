"""The real-time MPC expert as a Drake Diagram: its figure in ``fwuav bench diagram``.

Registered under the entry-point group ``fwuav.diagram_benchmarks`` (the core's diagram bench runs
every such figure and adds it under ``"extensions"``; the core never imports the expert). It flies
:func:`expert.rti_system.build_rti_closed_loop` from the first bench initial condition of
``fwuav bench expert`` (the data-set rule, seed 2026) for a few periods through
:func:`fwuav_drake.systems.simulate_diagram` and, in the same run, the same closed loop by
:func:`expert.mpc.run_mpc` in mode ``"rti"`` (the integrator, no Drake), and reports the
controller's per-period work (the first period is the full solve; the rest one prepared iteration
each), the Diagram's wall time per period and the largest difference of the applied slopes.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

__all__ = ["bench_rti_diagram"]


def bench_rti_diagram(args: Any) -> dict[str, Any]:
    from fwuav_drake.benchmarks import machine_info
    from fwuav_drake.orbit import default_orbit
    from fwuav_drake.systems import simulate_diagram

    from .mpc import MPCConfig, MPCProblem, run_mpc
    from .mpc_dataset import sample_initial_conditions
    from .rti_system import build_rti_closed_loop

    periods = 3 if getattr(args, "quick", False) else 6
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    X0 = sample_initial_conditions(orbit, 1, 2026)[0]
    config = MPCConfig(mode="rti")
    problem = MPCProblem(orbit, config)
    closed_loop = build_rti_closed_loop(orbit=orbit, config=config, seed=0)
    w0 = time.perf_counter()
    traj = simulate_diagram(closed_loop, X0, periods=periods)
    diagram_s = time.perf_counter() - w0
    decisions = closed_loop.controller.decisions
    run = run_mpc(X0, periods, problem=problem, rng=np.random.default_rng([0, 0]))
    K = closed_loop.plant.steps_per_period
    errors = np.linalg.norm((traj.X[::K] - orbit.X0) * problem.weights, axis=1)
    rti = decisions[1:]
    return {
        "benchmark": "diagram-rti-expert",
        "periods": periods,
        "first_period_full_solve_s": decisions[0][1],
        "rti_period_s": float(np.median([d[1] for d in rti])),
        "rti_max_period_s": float(np.max([d[1] for d in rti])),
        "rti_feedback_s": float(np.median([d[2] for d in rti])),
        "rti_qp_failures": int(sum(not d[3] for d in rti)),
        "diagram_wall_s_per_period_after_first": (diagram_s - decisions[0][1]) / (periods - 1),
        "weighted_errors": errors.tolist(),
        "run_mpc_weighted_errors": run.period_errors.tolist(),
        "max_abs_slope_difference_vs_run_mpc": float(np.max(np.abs(np.array(traj.parameters["applied_slopes"])
                                                                  - run.slopes))),
        "machine": machine_info(),
    }
