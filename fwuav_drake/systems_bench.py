"""``fwuav bench diagram``: the cost of running the model as a Drake Diagram.

Simulates the same periods of one trajectory (a constant slope schedule given explicitly, so
the deviation path of the core is exercised) through the closed-loop Diagram (plant, schedule,
policy controller, two per-step loggers) with one Drake event per CG4 step, through the same
Diagram with one event per control segment (``steps_per_event = K / 10``, keys ``segment_*``) and
with one event per period (``steps_per_event = K``, ``build_closed_loop``'s default without a
visualiser, keys ``period_*``), and through the plain integrator, interleaved in the same run, and
reports the ratios and the absolute times per period.
Figures of diagrams that higher layers build (the expert's real-time MPC controller) are added
under ``"extensions"`` (entry points of :data:`DIAGRAM_EXTENSION_GROUP`).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from .benchmarks import machine_info
from .integrators import simulate_model as integrate_periods
from .orbit import default_orbit
from .slope_policies import ConstantSchedulePolicy


def bench_diagram(args: Any) -> dict[str, Any]:
    """Diagram vs plain single-trajectory integrator, 10 periods at 100 steps, 5 interleaved
    repeats (2 periods, 1 repeat with --quick), after one warm-up period of each; best times and
    the median ratio of the pairs."""
    from .systems import build_closed_loop, simulate_diagram

    quick = bool(getattr(args, "quick", False))
    periods, K, repeats = (2, 100, 1) if quick else (10, 100, 5)
    orbit = default_orbit(getattr(args, "variant", "reference") or "reference")
    # Zero slopes given explicitly: both engines take the deviation code path (Delta and its rate
    # at every stage) while the run stays finite (the open-loop hover is unstable: the reference
    # variant diverges within 10 periods under slopes of 0.01 rad/s).
    slopes = np.zeros(60)
    t0 = time.perf_counter()
    closed_loop = build_closed_loop(orbit=orbit, policy=ConstantSchedulePolicy(slopes), steps_per_period=K,
                                    steps_per_event=1)
    build_s = time.perf_counter() - t0
    segment_loop = build_closed_loop(orbit=orbit, policy=ConstantSchedulePolicy(slopes), steps_per_period=K,
                                     steps_per_event=K // 10)
    period_loop = build_closed_loop(orbit=orbit, policy=ConstantSchedulePolicy(slopes), steps_per_period=K,
                                    steps_per_event=K)
    model = closed_loop.model
    tiled = np.tile(slopes, (periods, 1))
    # Interleaved, so that load from other processes hits both engines alike; CPU time of this
    # process is the primary figure (robust on a shared machine), wall time is reported too.
    cpu = {"diagram": [], "segment": [], "period": [], "plain": []}
    wall = {"diagram": [], "segment": [], "period": [], "plain": []}
    max_diff = max_segment_diff = max_period_diff = 0.0
    runs = {
        "diagram": lambda: simulate_diagram(closed_loop, periods=periods),
        "segment": lambda: simulate_diagram(segment_loop, periods=periods),
        "period": lambda: simulate_diagram(period_loop, periods=periods),
        "plain": lambda: integrate_periods(model, orbit.X0, periods=periods, steps_per_period=K, slopes=tiled),
    }
    # Warm both engines first (the compiled kernel loads or compiles on its first call, the
    # diagram's Python callbacks are imported and cached): only steady-state runs are timed.
    t0 = time.perf_counter()
    simulate_diagram(closed_loop, periods=1)
    simulate_diagram(segment_loop, periods=1)
    simulate_diagram(period_loop, periods=1)
    integrate_periods(model, orbit.X0, periods=1, steps_per_period=K, slopes=tiled[:1])
    warm_s = time.perf_counter() - t0
    for rep in range(repeats):
        out = {}
        order = ("diagram", "segment", "period", "plain") if rep % 2 == 0 else ("plain", "period", "segment", "diagram")
        for name in order:
            fn = runs[name]
            c0, w0 = time.process_time(), time.perf_counter()
            out[name] = fn()
            cpu[name].append(time.process_time() - c0)
            wall[name].append(time.perf_counter() - w0)
        max_diff = max(max_diff, float(np.max(np.abs(out["diagram"].X - out["plain"].X))))
        max_segment_diff = max(max_segment_diff, float(np.max(np.abs(out["segment"].X - out["diagram"].X))))
        max_period_diff = max(max_period_diff, float(np.max(np.abs(out["period"].X - out["diagram"].X))))
    ref = out["plain"]
    overhead = _framework_overhead_per_step(closed_loop, periods)
    d, p = min(cpu["diagram"]), min(cpu["plain"])
    dw, pw = min(wall["diagram"]), min(wall["plain"])
    return {
        "benchmark": "diagram",
        "variant": model.variant,
        "periods": periods,
        "steps_per_period": K,
        "repeats": repeats,
        "diagram_cpu_s_per_period": round(d / periods, 5),
        "plain_integrator_cpu_s_per_period": round(p / periods, 5),
        "ratio_diagram_over_plain_cpu": round(d / p, 4),
        "ratio_cpu_median_of_pairs": round(float(np.median(np.divide(cpu["diagram"], cpu["plain"]))), 4),
        "diagram_wall_s_per_period": round(dw / periods, 5),
        "plain_integrator_wall_s_per_period": round(pw / periods, 5),
        "ratio_diagram_over_plain_wall": round(dw / pw, 4),
        "ratio_wall_median_of_pairs": round(float(np.median(np.divide(wall["diagram"], wall["plain"]))), 4),
        **_mode_figures("segment", cpu, wall, periods, periods * K, max_segment_diff),
        **_mode_figures("period", cpu, wall, periods, periods * K, max_period_diff),
        "overhead_cpu_us_per_step": round((d - p) / (periods * K) * 1e6, 2),
        "framework_cpu_us_per_step_noop_physics": round(overhead * 1e6, 2),
        "plain_cpu_us_per_step": round(p / (periods * K) * 1e6, 2),
        "ratio_from_framework_overhead": round(1.0 + overhead / (p / (periods * K)), 4),
        "diagram_build_s": round(build_s, 4),
        "warm_up_s": round(warm_s, 4),
        "max_abs_state_difference": max_diff,
        "max_abs_state": float(np.max(np.abs(ref.X))),
        "targets": {"ratio_max": 1.5, "s_per_period_max": 0.05},
        "machine": machine_info(),
        "extensions": _extensions(args),
    }


def _mode_figures(mode: str, cpu: dict, wall: dict, periods: int, steps: int, max_diff: float) -> dict[str, Any]:
    """The keys ``MODE_*`` of one event mode's runs against the plain integrator's of the same run:
    best times per period, ratios of the best times and medians of the interleaved pairs' ratios."""
    out: dict[str, Any] = {}
    for clock, times in (("cpu", cpu), ("wall", wall)):
        best, plain = min(times[mode]), min(times["plain"])
        out[f"{mode}_diagram_{clock}_s_per_period"] = round(best / periods, 5)
        out[f"ratio_{mode}_over_plain_{clock}"] = round(best / plain, 4)
        out[f"ratio_{mode}_{clock}_median_of_pairs"] = round(float(np.median(np.divide(times[mode], times["plain"]))), 4)
    out[f"{mode}_overhead_cpu_us_per_step"] = round((min(cpu[mode]) - min(cpu["plain"])) / steps * 1e6, 2)
    out[f"max_abs_{mode}_minus_per_step"] = max_diff
    return out


#: Entry-point group of further diagram figures (name -> function(args) -> JSON-ready dict), which
#: higher layers register (e.g. the expert's real-time controller): the core never imports them.
DIAGRAM_EXTENSION_GROUP = "fwuav.diagram_benchmarks"


def _extensions(args: Any) -> dict[str, Any]:
    """The figures of every installed :data:`DIAGRAM_EXTENSION_GROUP` entry point, by name."""
    from importlib.metadata import entry_points

    return {ep.name: ep.load()(args) for ep in sorted(entry_points(group=DIAGRAM_EXTENSION_GROUP), key=lambda e: e.name)}


def _framework_overhead_per_step(closed_loop: Any, periods: int) -> float:
    """CPU time per step [s] of the Diagram with the CG4 step replaced by a copy: what Drake,
    the schedule, the controller and the loggers cost on top of the physics (noise-robust)."""
    from .systems import plant as plant_module, simulate_diagram

    real_step = plant_module.crouch_grossman_step
    plant_module.crouch_grossman_step = lambda model, t0, X, h, delta=None, rate=None, **_: X.copy()
    try:
        simulate_diagram(closed_loop, periods=1)
        c0 = time.process_time()
        simulate_diagram(closed_loop, periods=periods)
        return (time.process_time() - c0) / (periods * closed_loop.steps_per_period)
    finally:
        plant_module.crouch_grossman_step = real_step
