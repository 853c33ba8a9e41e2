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

The previous default, measured in the same run on the same problems (issue 17): the NumPy backend
(:mod:`fwuav_drake.backends`) with the central-difference Jacobian (``fd_scheme="central"``),
solved right after ours on each problem (interleaved, so load changes hit both alike):
``numpy_backend_median_solve_s`` next to ``median_solve_s``, the CPU times of both
(``time.process_time``, all threads), their ratios and ``cost_ratio_vs_numpy_backend`` (median cost
of ours over the previous default's). Both are warmed up first (one Jacobian each, not timed: the
compiled kernel's first call loads its disk cache).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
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


def _timed_solve(problem, X0: np.ndarray, i: int) -> dict[str, Any]:
    cpu = time.process_time()
    sol = problem.solve(X0, rng=np.random.default_rng([2026, i]))
    return {"solve_s": sol.solve_s, "solve_cpu_s": time.process_time() - cpu, "cost": sol.cost,
            "accepted": sol.accepted, "status": sol.status, "evaluations": sol.evaluations}


def bench_expert(args: argparse.Namespace) -> dict[str, Any]:
    from fwuav_drake.backends import get_backend, use_backend
    from fwuav_drake.orbit import default_orbit

    from .mpc_dataset import sample_initial_conditions
    from .mpc import MPCConfig, MPCProblem

    quick = bool(getattr(args, "quick", False))
    n = int(getattr(args, "problems", None) or (3 if quick else 20))
    n_base = getattr(args, "baseline_problems", None)
    n_base = 1 if n_base is None else int(n_base)
    cap = float(getattr(args, "baseline_cap_s", None) or (120.0 if quick else 900.0))
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    config = MPCConfig()
    p = MPCProblem(orbit, config)
    previous = MPCProblem(orbit, replace(config, fd_scheme="central"))
    X0s = sample_initial_conditions(orbit, n, 2026)
    backend = get_backend()
    guess = p.rollout_guess(X0s[0], np.zeros(120))
    p.defects(guess, X0s[0], 0.0)
    with use_backend("numpy"):
        previous.defects(guess, X0s[0], 0.0)
    ours, old = [], []
    for i, X0 in enumerate(X0s):
        ours.append(_timed_solve(p, X0, i))
        with use_backend("numpy"):
            old.append(_timed_solve(previous, X0, i))
    base = [solve_baseline(p, X0s[i], cap_s=cap) for i in range(min(n_base, n))]
    t_ours = np.array([o["solve_s"] for o in ours])
    t_base = np.array([b["solve_s"] for b in base])
    ratio = np.array([ours[i]["cost"] / base[i]["cost"] for i in range(len(base))])
    med_base = float(np.median(t_base)) if base else float("nan")
    med_ours_subset = float(np.median(t_ours[: len(base)])) if base else float("nan")
    med = {k: float(np.median([o[k] for o in ours])) for k in ("solve_s", "solve_cpu_s", "cost")}
    med_old = {k: float(np.median([o[k] for o in old])) for k in ("solve_s", "solve_cpu_s", "cost")}
    return {
        "benchmark": "expert",
        "variant": orbit.variant,
        "n_problems": n,
        "backend": backend,
        "fd_scheme": config.fd_scheme,
        "median_solve_s": med["solve_s"],
        "median_solve_cpu_s": med["solve_cpu_s"],
        "numpy_backend_median_solve_s": med_old["solve_s"],
        "numpy_backend_median_solve_cpu_s": med_old["solve_cpu_s"],
        "numpy_backend_fd_scheme": previous.config.fd_scheme,
        "speedup_vs_numpy_backend": med_old["solve_s"] / med["solve_s"],
        "cpu_speedup_vs_numpy_backend": med_old["solve_cpu_s"] / med["solve_cpu_s"],
        "cost_ratio_vs_numpy_backend": med["cost"] / med_old["cost"],
        "numpy_backend_median_cost": med_old["cost"],
        "median_per_problem_cost_ratio_vs_numpy_backend": float(np.median([o["cost"] / b["cost"]
                                                                           for o, b in zip(ours, old)])),
        "numpy_backend_acceptance_rate": float(np.mean([o["accepted"] for o in old])),
        "p90_solve_s": float(np.percentile(t_ours, 90)),
        "acceptance_rate": float(np.mean([o["accepted"] for o in ours])),
        "median_cost": float(np.median([o["cost"] for o in ours])),
        "median_evaluations": float(np.median([o["evaluations"] for o in ours])),
        "baseline": "scipy SLSQP, single shooting over 120 slopes, solver-side forward differences",
        "baseline_problems": len(base),
        "baseline_median_solve_s": med_base,
        "baseline_capped": bool(any(b["capped"] for b in base)),
        "baseline_cap_s": cap,
        "baseline_median_evaluations": float(np.median([b["evaluations"] for b in base])) if base else float("nan"),
        "speedup_vs_baseline_same_problems": med_base / med_ours_subset,
        "cost_ratio_vs_baseline": float(np.median(ratio)) if base else float("nan"),
        "ours": ours,
        "numpy_backend_runs": old,
        "baseline_runs": base,
    }
