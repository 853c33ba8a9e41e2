"""``fwuav bench expert-envelope``: the MPC's solve time on a moving orbit against hover, same run.

For each variant, ``n`` one-period MPC problems (``--problems``, default 8; 2 with ``--quick``) from
the same perturbations of each orbit's start state (``U(-1, 1) * 0.5 PV``, seed 2026), solved with
the default settings on the hover orbit and on the shipped forward orbit at 0.5 m/s, interleaved
problem by problem so that load hits both alike, after one untimed warm-up solve each. Reports the
median wall and CPU time per solve, the accepted count and ``ratio_forward_over_hover`` (median wall
over median wall), and the 1-minute load average at the start and end.
"""
from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

__all__ = ["bench_envelope_expert", "FORWARD_SPEED"]

#: the forward orbit timed against hover [m/s]
FORWARD_SPEED = 0.5


def bench_envelope_expert(args: Any) -> dict[str, Any]:
    """Median MPC solve on the 0.5 m/s forward orbit against hover (see the module docstring)."""
    from fwuav_drake.orbit import default_orbit, shipped_orbit
    from fwuav_drake.tracking import perturb_states

    from .mpc import MPCProblem

    quick = bool(getattr(args, "quick", False))
    n = int(getattr(args, "problems", None) or (2 if quick else 8))
    variants = (args.variant,) if getattr(args, "variant", None) else ("consistent", "reference")
    out: dict[str, Any] = {"load_average_1min_start": os.getloadavg()[0], "problems": n,
                           "forward_speed_m_s": FORWARD_SPEED}
    for variant in variants:
        orbits = {"hover": default_orbit(variant), "forward": shipped_orbit(variant, velocity=(FORWARD_SPEED, 0.0, 0.0))}
        problems = {k: MPCProblem(o) for k, o in orbits.items()}
        d = np.random.default_rng(2026).uniform(-1.0, 1.0, (n, 12)) * 0.5 * orbits["hover"].scales
        for k, p in problems.items():  # warm-up: the compiled kernel's cache and the problem's buffers
            p.solve(perturb_states(orbits[k].X0, d[:1])[0], rng=np.random.default_rng(0))
        wall: dict[str, list[float]] = {k: [] for k in problems}
        cpu: dict[str, list[float]] = {k: [] for k in problems}
        accepted = {k: 0 for k in problems}
        for i in range(n):
            for k, p in problems.items():
                c0 = time.process_time()
                sol = p.solve(perturb_states(orbits[k].X0, d[i:i + 1])[0], rng=np.random.default_rng(i))
                cpu[k].append(time.process_time() - c0)
                wall[k].append(sol.solve_s)
                accepted[k] += int(sol.accepted)
        row = {k: {"median_solve_s": float(np.median(wall[k])), "median_cpu_s": float(np.median(cpu[k])),
                   "accepted": accepted[k]} for k in problems}
        row["ratio_forward_over_hover"] = row["forward"]["median_solve_s"] / row["hover"]["median_solve_s"]
        out[variant] = row
    out["load_average_1min_end"] = os.getloadavg()[0]
    return out
