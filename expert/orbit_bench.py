"""``fwuav bench orbit``: orbit-solve wall time per variant, formulation and solver, from the
reference initial guess (the shipped verbatim reference orbit ``reference-verbatim``), with iteration counts."""
from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np


def bench_orbit(args: argparse.Namespace) -> dict[str, Any]:
    """Solve from the verbatim reference orbit for each case; ``--quick`` runs only the ``--variant`` with
    the Newton method and SNOPT on multiple shooting (10 major iterations)."""
    from fwuav_drake.orbit import shipped_orbit

    from .orbit_finder import OrbitSolveError, OrbitSolveOptions, solve_orbit
    from .orbit_problem import OrbitProblem
    from .orbit_variables import VARIABLE_NAMES, variables_from_orbit

    init = shipped_orbit("reference-verbatim")  # not the reference default: that one is already periodic
    z0 = variables_from_orbit(init.kinematics, init.X0)
    quick = bool(getattr(args, "quick", False))
    variants = [getattr(args, "variant", None) or "reference"] if quick else ["reference", "consistent"]
    cases = [("newton", "single", 1)]
    if quick:
        cases += [("snopt", "multiple", 10)]
    else:
        cases += [("snopt", "single", 1), ("snopt", "multiple", 10), ("ipopt", "single", 1), ("ipopt", "multiple", 10)]
    # Baseline measured in the same run: one value + Jacobian evaluation of single shooting.
    p = OrbitProblem(variant="reference", morphology=init.morphology)
    p.evaluate(z0 + 1e-9)  # untimed, at another point (evaluations are memoised): the first call loads the compiled kernel (~1 s)
    t, c = time.perf_counter(), time.process_time()
    p.evaluate(z0)
    t_eval = time.perf_counter() - t
    c_eval = time.process_time() - c
    out: dict[str, Any] = {"benchmark": "orbit", "initial_guess": "shipped verbatim reference orbit",
                           "steps_per_period": 100, "cpu_count": os.cpu_count(),
                           "load_average_1_5_15_min": [round(a, 2) for a in os.getloadavg()],
                           "baseline_single_shooting_value_and_jacobian_s": round(t_eval, 3),
                           "baseline_cpu_s": round(c_eval, 3), "cases": []}  # fmt: skip
    for variant in variants:
        for solver, formulation, nodes in cases:
            opts = OrbitSolveOptions(solver=solver, formulation=formulation, nodes=max(nodes, 2) if formulation == "multiple" else 5,
                                     max_iterations=10 if (quick and solver != "newton") else 60, verbose=0)  # fmt: skip
            t, c = time.perf_counter(), time.process_time()
            row: dict[str, Any] = {"variant": variant, "solver": solver, "formulation": formulation,
                                   "nodes": nodes}  # fmt: skip
            try:
                sol = solve_orbit(init, variant=variant, options=opts)
                row.update(success=True, status=sol.status, objective=sol.objective,
                           max_scaled_residual=float(np.max(np.abs(sol.residual_scaled))),
                           iterations={k: v for k, v in sol.iterations.items() if k != "solver_log"},
                           max_parameter_change=dict(zip(VARIABLE_NAMES, np.round(sol.z - z0, 8).tolist())))  # fmt: skip
            except OrbitSolveError as err:
                s = err.solution
                row.update(success=False, status=s.status, violated=s.violated[:6],
                           iterations={k: v for k, v in s.iterations.items() if k != "solver_log"})  # fmt: skip
            row["wall_s"] = round(time.perf_counter() - t, 2)
            row["cpu_s"] = round(time.process_time() - c, 2)  # this process only (the machine is shared)
            row["wall_over_baseline_eval"] = round(row["wall_s"] / t_eval, 1)
            row["cpu_over_baseline_eval"] = round(row["cpu_s"] / c_eval, 1)
            row["meets_60_s_cpu_target"] = bool(row["cpu_s"] <= 60.0)
            out["cases"].append(row)
    out["load_average_at_end"] = [round(a, 2) for a in os.getloadavg()]
    return out


def bench_orbit_family(args: argparse.Namespace) -> dict[str, Any]:
    """Every member of the shipped families re-solved from its neighbours (the family's own predictor
    and Newton with its fallbacks, :func:`expert.orbit_continuation.solve_step`), timed in CPU seconds of this process; ``--quick``: the consistent forward family
    up to 0.5 m/s only. The baseline is one single-shooting value + Jacobian evaluation."""
    from fwuav_drake.orbit import orbit_from_dict, shipped_orbit
    from fwuav_drake.orbit_families import FAMILY_DIRECTIONS, family_path, load_family

    from .orbit_continuation import secant_guess, solve_step
    from .orbit_problem import OrbitProblem
    from .orbit_variables import variables_from_orbit

    quick = bool(getattr(args, "quick", False))
    hover = shipped_orbit("consistent")
    z_h = variables_from_orbit(hover.kinematics, hover.X0)
    p = OrbitProblem(variant="consistent", morphology=hover.morphology)
    p.evaluate(z_h + 1e-9)  # untimed: loads the compiled kernel
    c = time.process_time()
    p.evaluate(z_h)
    c_eval = time.process_time() - c
    out: dict[str, Any] = {"benchmark": "orbit-family", "cpu_count": os.cpu_count(),
                           "load_average_1_5_15_min": [round(a, 2) for a in os.getloadavg()],
                           "baseline_cpu_s": round(c_eval, 3), "families": []}
    starts = ("consistent",) if quick else ("consistent", "reference-cg4")
    for start in starts:
        for family in (("forward",) if quick else tuple(FAMILY_DIRECTIONS)):
            members = load_family(family_path(start, family))["members"]
            orbits = [orbit_from_dict(m["orbit"], f"member {i}") for i, m in enumerate(members)]
            if quick:
                orbits = [o for o in orbits if np.linalg.norm(o.velocity) <= 0.5 + 1e-9]
            zs = [(float(np.linalg.norm(o.velocity)), variables_from_orbit(o.kinematics, o.X0)) for o in orbits]
            cpu, failed = [], []
            for k in range(1, len(orbits)):
                c = time.process_time()
                res = solve_step(orbits[0], secant_guess(zs[max(0, k - 2):k], zs[k][0]), orbits[k].velocity)
                cpu.append(time.process_time() - c)
                if not res.converged:
                    failed.append(zs[k][0])
            out["families"].append({"family": f"{start}_{family}", "members_re_solved": len(cpu),
                                    "cpu_s_median": round(float(np.median(cpu)), 3), "cpu_s_max": round(max(cpu), 3),
                                    "cpu_s_each": [round(x, 3) for x in cpu], "not_converged_at_m_s": failed,
                                    "max_over_baseline_eval": round(max(cpu) / c_eval, 1),
                                    "meets_10_s_cpu_target": bool(max(cpu) <= 10.0)})
    out["load_average_at_end"] = [round(a, 2) for a in os.getloadavg()]
    return out
