"""``fwuav bench expert``: solve time and cost of the MPC expert against the reference's approach.

Ours: :meth:`expert.mpc.MPCProblem.solve` (multiple shooting, project-supplied derivatives) on
``n`` seeded one-period MPC problems (the first solve of a run from ``n`` initial conditions drawn
by the data-set rule, seed 2026).

Baseline, measured in the same run: the same objective by single shooting over the 120 slopes with
solver-side finite differences, the reference's approach (``fmincon`` SQP without a gradient):
``scipy.optimize.minimize(method="SLSQP")`` with no ``jac`` for the objective, so SLSQP differences
every slope itself, one serial horizon simulation per evaluation; the zero-sum equalities (linear,
exact Jacobian) and the bounds as constraints. It is very slow (about 121 horizon simulations per
iteration), so it runs on the first ``--baseline-problems`` problems only, each capped at
``--baseline-cap-s`` seconds; a capped run reports its time as a lower bound (``baseline_capped``)
and the cost it had reached.
"""
from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

__all__ = ["bench_expert", "solve_baseline"]


class _Cap(Exception):
    pass


def solve_baseline(problem, X0: np.ndarray, *, cap_s: float, maxiter: int = 400) -> dict[str, Any]:
    """Single-shooting SLSQP with solver-side forward differences (see module docstring)."""
    from scipy.optimize import minimize

    from .mpc_shooting import N_HORIZON_SLOPES

    p = problem
    A = p.zero_sum_matrix[:, :N_HORIZON_SLOPES]
    t0 = time.perf_counter()
    n_eval = [0]
    best = {"x": np.zeros(120), "f": p.horizon_cost(X0, np.zeros(120))}

    def f(u: np.ndarray) -> float:
        n_eval[0] += 1
        val = p.horizon_cost(X0, u)
        if val < best["f"] and np.max(np.abs(A @ u)) < 1e-8:
            best.update(x=u.copy(), f=val)
        if time.perf_counter() - t0 > cap_s:
            raise _Cap()
        return val if np.isfinite(val) else 1e10

    capped = False
    try:
        res = minimize(f, np.zeros(120), method="SLSQP", bounds=[(-p.bound, p.bound)] * 120,
                       constraints=[{"type": "eq", "fun": lambda u: A @ u, "jac": lambda u: A}],
                       options={"maxiter": maxiter, "ftol": 1e-10})
        x, status = res.x, f"slsqp {res.status}: {res.message}"
    except _Cap:
        capped = True
        x, status = best["x"], f"capped at {cap_s:.0f} s"
    elapsed = time.perf_counter() - t0
    return {"solve_s": elapsed, "cost": p.horizon_cost(X0, x), "evaluations": n_eval[0], "capped": capped,
            "status": status}


def bench_expert(args: argparse.Namespace) -> dict[str, Any]:
    from fwuav_drake.orbit import default_orbit

    from .mpc_dataset import sample_initial_conditions
    from .mpc import MPCConfig, MPCProblem

    quick = bool(getattr(args, "quick", False))
    n = int(getattr(args, "problems", None) or (3 if quick else 20))
    n_base = int(getattr(args, "baseline_problems", None) or 1)
    cap = float(getattr(args, "baseline_cap_s", None) or (120.0 if quick else 900.0))
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    p = MPCProblem(orbit, MPCConfig())
    X0s = sample_initial_conditions(orbit, n, 2026)
    ours = []
    for i, X0 in enumerate(X0s):
        sol = p.solve(X0, rng=np.random.default_rng([2026, i]))
        ours.append({"solve_s": sol.solve_s, "cost": sol.cost, "accepted": sol.accepted, "status": sol.status,
                     "evaluations": sol.evaluations})
    base = [solve_baseline(p, X0s[i], cap_s=cap) for i in range(min(n_base, n))]
    t_ours = np.array([o["solve_s"] for o in ours])
    t_base = np.array([b["solve_s"] for b in base])
    ratio = np.array([ours[i]["cost"] / base[i]["cost"] for i in range(len(base))])
    med_base = float(np.median(t_base))
    med_ours_subset = float(np.median(t_ours[: len(base)]))
    return {
        "benchmark": "expert",
        "variant": orbit.variant,
        "n_problems": n,
        "median_solve_s": float(np.median(t_ours)),
        "p90_solve_s": float(np.percentile(t_ours, 90)),
        "acceptance_rate": float(np.mean([o["accepted"] for o in ours])),
        "median_cost": float(np.median([o["cost"] for o in ours])),
        "median_evaluations": float(np.median([o["evaluations"] for o in ours])),
        "baseline": "scipy SLSQP, single shooting over 120 slopes, solver-side forward differences",
        "baseline_problems": len(base),
        "baseline_median_solve_s": med_base,
        "baseline_capped": bool(any(b["capped"] for b in base)),
        "baseline_cap_s": cap,
        "baseline_median_evaluations": float(np.median([b["evaluations"] for b in base])),
        "speedup_vs_baseline_same_problems": med_base / med_ours_subset,
        "cost_ratio_vs_baseline": float(np.median(ratio)),
        "ours": ours,
        "baseline_runs": base,
    }
