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

The previous default, measured in the same run on the same problems: the NumPy backend
(:mod:`fwuav_drake.backends`) with the central-difference Jacobian (``fd_scheme="central"``),
solved right after ours on each problem (interleaved, so load changes hit both alike):
``numpy_backend_median_solve_s`` next to ``median_solve_s``, the CPU times of both
(``time.process_time``, all threads), their ratios and ``cost_ratio_vs_numpy_backend`` (median cost
of ours over the previous default's). Both are warmed up first (one Jacobian each, not timed: the
compiled kernel's first call loads its disk cache). The long-run baseline keeps its meaning: it
solves its QPs by Clarabel (``sqp_qp="sparse"``), as it did then.

Both QP methods of the SQP (``MPCConfig.sqp_qp``), in the same run and interleaved the same way:
ours with the default method and the same settings with the other one (``condensed_qp_*``,
``sparse_qp_*``, ``speedup_condensed_vs_sparse_qp``, ``cost_ratio_condensed_vs_sparse_qp`` (median
cost over median cost), ``median_per_problem_cost_ratio_condensed_vs_sparse_qp``; ``sparse`` is the
default before the condensed QP existed).

The SQP's polish phase (``MPCConfig(sqp_polish_cost_change=POLISH_COST_CHANGE)``: chord steps and
the condensed QP once the cost has settled, the path before it the default's), interleaved the same
way: ``polish_median_solve_s``, ``speedup_polish_vs_default``, ``cost_ratio_polish_vs_default``
(median over median), ``median_per_problem_cost_ratio_polish_vs_default``.

The real-time iteration (``MPCConfig(mode="rti")``, :mod:`expert.mpc_rti`), right after ours on each
problem: from ours' converged solve, ``RTI_PERIODS`` closed-loop periods each with its prepared
Gauss-Newton steps and one feedback QP; ``rti_period_s`` is the median wall time of a period's work (preparation plus
feedback) over all of them, next to ``median_solve_s``; ``rti_feedback_s`` the feedback phase alone;
``rti_speedup_vs_full_solve`` their same-run ratio. ``load_average_1min_start`` and the
``machine`` block (at the end) give the load the figures were measured under.
"""
from __future__ import annotations

import argparse
import os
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


def _timed_solve(problem, X0: np.ndarray, i: int) -> tuple[dict[str, Any], Any]:
    cpu = time.process_time()
    sol = problem.solve(X0, rng=np.random.default_rng([2026, i]))
    return {"solve_s": sol.solve_s, "solve_cpu_s": time.process_time() - cpu, "cost": sol.cost,
            "accepted": sol.accepted, "status": sol.status, "evaluations": sol.evaluations}, sol


def _rti_run(problem, X0: np.ndarray, i: int, first) -> dict[str, Any]:
    """The real-time iteration's periods after the converged first solve ``first`` from ``X0``."""
    from .mpc import run_mpc

    cpu = time.process_time()
    try:
        run = run_mpc(X0, RTI_PERIODS + 1, problem=problem, rng=np.random.default_rng([2026, i]), initial=first)
    except RuntimeError as err:
        return {"diverged": True, "status": str(err)}
    rti = run.solutions[1:]
    return {"diverged": False, "period_s": [s.solve_s for s in rti], "feedback_s": [s.feedback_s for s in rti],
            "cpu_s_per_period": (time.process_time() - cpu) / RTI_PERIODS, "accepted": [s.accepted for s in rti],
            "weighted_errors": run.period_errors.tolist()}


#: Real-time-iteration periods flown after each bench problem's first (full) solve.
RTI_PERIODS = 3

#: The polish candidate's ``MPCConfig.sqp_polish_cost_change``.
POLISH_COST_CHANGE = 5e-3


def bench_expert(args: argparse.Namespace) -> dict[str, Any]:
    from fwuav_drake.backends import get_backend, use_backend
    from fwuav_drake.orbit import default_orbit

    from .mpc_dataset import sample_initial_conditions
    from .mpc import MPCConfig, MPCProblem
    from .mpc_rti import RealTimeIteration

    quick = bool(getattr(args, "quick", False))
    n = int(getattr(args, "problems", None) or (3 if quick else 20))
    n_base = getattr(args, "baseline_problems", None)
    n_base = 1 if n_base is None else int(n_base)
    cap = float(getattr(args, "baseline_cap_s", None) or (120.0 if quick else 900.0))
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    load_start = round(os.getloadavg()[0], 2)
    config = MPCConfig()
    p = MPCProblem(orbit, config)
    # The long-run baseline: the starting point of the compiled kernel's work (NumPy backend, central differences, the QP
    # by Clarabel); and the default before the condensed QP (compiled backend, same otherwise).
    previous = MPCProblem(orbit, replace(config, fd_scheme="central", sqp_qp="sparse"))
    other_qp = "sparse" if config.sqp_qp == "condensed" else "condensed"
    other = MPCProblem(orbit, replace(config, sqp_qp=other_qp))
    p_rti = MPCProblem(orbit, replace(config, mode="rti"))
    polish = MPCProblem(orbit, replace(config, sqp_polish_cost_change=POLISH_COST_CHANGE))
    X0s = sample_initial_conditions(orbit, n, 2026)
    backend = get_backend()
    guess = p.rollout_guess(X0s[0], np.zeros(120))
    p.defects(guess, X0s[0], 0.0)
    with use_backend("numpy"):
        previous.defects(guess, X0s[0], 0.0)
    RealTimeIteration(p_rti).warm_up()  # not timed
    ours, old, other_runs, rti_runs, polish_runs = [], [], [], [], []
    for i, X0 in enumerate(X0s):  # interleaved, so that load changes hit every candidate alike
        res, sol = _timed_solve(p, X0, i)
        ours.append(res)
        rti_runs.append(_rti_run(p_rti, X0, i, sol))
        other_runs.append(_timed_solve(other, X0, i)[0])
        polish_runs.append(_timed_solve(polish, X0, i)[0])
        with use_backend("numpy"):
            old.append(_timed_solve(previous, X0, i)[0])
    base = [solve_baseline(p, X0s[i], cap_s=cap) for i in range(min(n_base, n))]
    t_ours = np.array([o["solve_s"] for o in ours])
    t_base = np.array([b["solve_s"] for b in base])
    ratio = np.array([ours[i]["cost"] / base[i]["cost"] for i in range(len(base))])
    med_base = float(np.median(t_base)) if base else float("nan")
    med_ours_subset = float(np.median(t_ours[: len(base)])) if base else float("nan")
    med = {k: float(np.median([o[k] for o in ours])) for k in ("solve_s", "solve_cpu_s", "cost")}
    med_old = {k: float(np.median([o[k] for o in old])) for k in ("solve_s", "solve_cpu_s", "cost")}
    by_qp = {config.sqp_qp: ours, other_qp: other_runs}
    med_qp = {m: {k: float(np.median([o[k] for o in runs])) for k in ("solve_s", "solve_cpu_s", "cost")}
              for m, runs in by_qp.items()}
    cond, spar = med_qp["condensed"], med_qp["sparse"]
    med_pol = {k: float(np.median([o[k] for o in polish_runs])) for k in ("solve_s", "solve_cpu_s", "cost")}
    flown = [r for r in rti_runs if not r["diverged"]]
    periods = np.concatenate([r["period_s"] for r in flown]) if flown else np.array([np.nan])
    feedback = np.concatenate([r["feedback_s"] for r in flown]) if flown else np.array([np.nan])
    rti_period = float(np.median(periods))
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
        "sqp_qp": config.sqp_qp,
        "qp_methods": "condensed: the QP over the 120 slopes (expert.condensed_qp); sparse: all 420 variables by "
                      "Clarabel (the default before); both with the compiled backend and central differences",
        "condensed_qp_median_solve_s": cond["solve_s"],
        "sparse_qp_median_solve_s": spar["solve_s"],
        "condensed_qp_median_solve_cpu_s": cond["solve_cpu_s"],
        "sparse_qp_median_solve_cpu_s": spar["solve_cpu_s"],
        "speedup_condensed_vs_sparse_qp": spar["solve_s"] / cond["solve_s"],
        "cpu_speedup_condensed_vs_sparse_qp": spar["solve_cpu_s"] / cond["solve_cpu_s"],
        "condensed_qp_median_cost": cond["cost"],
        "sparse_qp_median_cost": spar["cost"],
        "cost_ratio_condensed_vs_sparse_qp": cond["cost"] / spar["cost"],
        "median_per_problem_cost_ratio_condensed_vs_sparse_qp": float(np.median(
            [a["cost"] / b["cost"] for a, b in zip(by_qp["condensed"], by_qp["sparse"])])),
        "condensed_qp_acceptance_rate": float(np.mean([o["accepted"] for o in by_qp["condensed"]])),
        "sparse_qp_acceptance_rate": float(np.mean([o["accepted"] for o in by_qp["sparse"]])),
        "polish_cost_change": POLISH_COST_CHANGE,
        "polish_median_solve_s": med_pol["solve_s"],
        "polish_median_solve_cpu_s": med_pol["solve_cpu_s"],
        "speedup_polish_vs_default": med["solve_s"] / med_pol["solve_s"],
        "cpu_speedup_polish_vs_default": med["solve_cpu_s"] / med_pol["solve_cpu_s"],
        "cost_ratio_polish_vs_default": med_pol["cost"] / med["cost"],
        "median_per_problem_cost_ratio_polish_vs_default": float(np.median(
            [a["cost"] / b["cost"] for a, b in zip(polish_runs, ours)])),
        "polish_acceptance_rate": float(np.mean([o["accepted"] for o in polish_runs])),
        "polish_runs": polish_runs,
        "rti_period_s": rti_period,
        "rti_p90_period_s": float(np.percentile(periods, 90)),
        "rti_max_period_s": float(np.max(periods)),
        "rti_feedback_s": float(np.median(feedback)),
        "rti_speedup_vs_full_solve": med["solve_s"] / rti_period,
        "rti_periods_per_problem": RTI_PERIODS,
        "rti_fd_scheme": p_rti.config.rti_fd_scheme,
        "rti_diverged": int(sum(r["diverged"] for r in rti_runs)),
        "rti_qp_failures": int(sum(not a for r in flown for a in r["accepted"])),
        "rti_median_weighted_error_final": float(np.median([r["weighted_errors"][-1] for r in flown])) if flown else float("nan"),
        "rti_runs": rti_runs,
        f"{other_qp}_qp_runs": other_runs,
        "load_average_1min_start": load_start,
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
