"""Benchmarks of the physics core (``fwuav bench dynamics``)."""
from __future__ import annotations

import os
import platform
import time
from typing import Any, Callable

import numpy as np

from .dynamics import evaluate_dynamics
from .integrators import simulate
from .orbit import default_orbit
from .tracking import perturb_states, sample_unit_blocks


def _best_time(fn: Callable[[], Any], *, repeats: int, min_time: float) -> float:
    """Best-of-``repeats`` wall time [s] of ``fn``, each repeat looping for at least ``min_time``."""
    fn()  # warm-up
    best = np.inf
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = min(best, el / n)
    return best


def machine_info() -> dict[str, Any]:
    """What the numbers were measured on."""
    return {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
            "machine": platform.machine()}  # fmt: skip


def bench_dynamics(args: Any) -> dict[str, Any]:
    """Right-hand side cost per state and CG4 period wall time, for batches of states."""
    quick = bool(getattr(args, "quick", False))
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    model = orbit.model()
    rng = np.random.default_rng(0)
    states = perturb_states(orbit.X0, orbit.scales * sample_unit_blocks(rng, 8192))
    times = rng.uniform(0, orbit.period, 8192)
    rhs = {}
    for B in (1, 64, 1024, 8192):
        X, t = states[:B], times[:B]
        dt = _best_time(lambda: evaluate_dynamics(model, t, X), repeats=2 if quick else 5,
                        min_time=0.05 if quick else 0.3)
        rhs[str(B)] = round(dt / B * 1e6, 3)
    cg4 = {}
    for B in (1, 1024):
        X = states[:B]
        t0 = time.perf_counter()
        simulate(model, X, periods=1, steps_per_period=100, validate=False)
        cg4[str(B)] = round(time.perf_counter() - t0, 4)
    return {
        "benchmark": "dynamics",
        "variant": model.variant,
        "rhs_us_per_state": rhs,
        "cg4_period_s": cg4,
        "batch_speedup_1024_vs_1": round(rhs["1"] / rhs["1024"], 2),
        "cg4_us_per_state_step_1024": round(cg4["1024"] / (1024 * 100) * 1e6, 3),
        "machine": machine_info(),
    }
