"""``fwuav bench evaluate``: closed-loop evaluator throughput (trajectory-periods per second) by batch
size, with the backend in use and the NumPy backend in the same process, against one trajectory
through the Drake Diagram in the same run, and the projected wall time of the full 12291 x 200-period
evaluation; ``fwuav bench evaluate-envelope``: the cost per trajectory-period on forward orbits of
the shipped family against hover, same process."""
from __future__ import annotations

import multiprocessing
import time
from typing import Any

import numpy as np

from fwuav_drake.backends import get_backend, use_backend
from fwuav_drake.benchmarks import machine_info
from fwuav_drake.executors import open_executor
from fwuav_drake.orbit import default_orbit

from .closed_loop import ClosedLoopConfig, evaluate_batch
from .control import ZeroPolicy
from .initial_conditions import evaluation_initial_conditions
from .runner import _chunk_worker

FULL_RUN_TRAJECTORY_PERIODS = 12291 * 200


def _states(orbit: Any, n: int) -> np.ndarray:
    """``n`` kept evaluation states of small scale (they stay finite for the few periods timed)."""
    ics = evaluation_initial_conditions(orbit).kept_only()
    small = ics.select(ics.scale <= 0.1 + 1e-12)
    return np.resize(small.X0, (n, 18)) if n > len(small) else small.X0[:n]


def _rate(fn, n_traj_periods: int) -> tuple[float, float, float]:
    """(trajectory-periods per wall second, wall seconds, trajectory-periods per CPU second of this process)."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return n_traj_periods / dt, dt, n_traj_periods / max(dc, 1e-9)


#: The evaluator's speed-up over the NumPy backend at B = 1024 (same run, per CPU second).
TARGET_BACKEND_SPEEDUP_1024 = 4.0

_BATCHES = ((1, 20), (256, 1), (1024, 1), (4096, 1))  # (runs, periods): one run of 2 periods took 3 ms, too short to time


def _rates_by_batch(policy: Any, orbit: Any, model: Any, X: np.ndarray, batches) -> tuple[dict, dict, dict]:
    """(wall rate, wall seconds, CPU rate) by batch size of :func:`evaluate_batch` with the backend in
    use; B = 1024 is timed twice and the faster run kept (the same-run backend ratio's batch)."""
    rates, seconds, cpu_rates = {}, {}, {}
    for n in (1, 256):  # warm-up (loads the compiled kernel's serial and threaded loops)
        evaluate_batch(policy, orbit, X[:n], ClosedLoopConfig(periods=1, steps_per_period=10), model=model)
    for B, periods in batches:
        cfg = ClosedLoopConfig(periods=periods, divergence_threshold=None)
        runs = [_rate(lambda: evaluate_batch(policy, orbit, X[:B], cfg, model=model), B * periods)
                for _ in range(2 if B == 1024 else 1)]  # fmt: skip
        r, dt, rc = max(runs, key=lambda run: run[2])
        rates[str(B)], seconds[str(B)], cpu_rates[str(B)] = round(r, 2), round(dt, 3), round(rc, 2)
    return rates, seconds, cpu_rates


def bench_evaluate(args: Any) -> dict[str, Any]:
    """Trajectory-periods per second of :func:`evaluate_batch` (zero policy, 100 CG4 steps per period,
    projection and clipping on) for batches of 1, 256, 1024 and 4096 runs with the backend in use and
    with the NumPy backend in the same run (``--quick``: up to 1024 for the NumPy backend); one run
    through the Drake Diagram; and (without ``--quick``) two worker processes on two chunks of 1024
    against one process on one."""
    quick = bool(getattr(args, "quick", False))
    orbit = default_orbit(getattr(args, "variant", None) or "reference")
    model = orbit.model()
    policy = ZeroPolicy()
    X = _states(orbit, 4096)
    backend = get_backend()
    rates, seconds, cpu_rates = _rates_by_batch(policy, orbit, model, X, _BATCHES)
    with use_backend("numpy"):
        np_rates, np_seconds, np_cpu = _rates_by_batch(policy, orbit, model, X, _BATCHES[:3] if quick else _BATCHES)
    backend_speedup = {B: round(cpu_rates[B] / np_cpu[B], 2) for B in np_cpu}
    diagram, reason = None, None
    try:
        from fwuav_drake.systems import build_closed_loop, simulate_diagram

        cl = build_closed_loop(orbit=orbit, policy=policy)
        simulate_diagram(cl, X[0], periods=1, record_every=100)  # warm-up (also builds caches)
        P = 2
        cl = build_closed_loop(orbit=orbit, policy=policy)
        diagram = _rate(lambda: simulate_diagram(cl, X[0], periods=P, record_every=100), P)[0]
        diagram = round(diagram, 2)
    except ImportError as err:  # pragma: no cover - depends on the Drake systems being present
        reason = f"fwuav_drake.systems is not available: {err}"
    best = max(rates.values())
    out: dict[str, Any] = {
        "benchmark": "evaluate",
        "variant": model.variant,
        "policy": "zero (projection and clipping on)",
        "steps_per_period": 100,
        "trajectory_periods_per_s": rates,
        "wall_s": seconds,
        # CPU time of this process only: robust to other jobs on the machine (wall rates are not)
        "trajectory_periods_per_cpu_s": cpu_rates,
        "backend": backend,
        "numpy_backend_trajectory_periods_per_s": np_rates,
        "numpy_backend_wall_s": np_seconds,
        "numpy_backend_trajectory_periods_per_cpu_s": np_cpu,
        # same process, per CPU second: the backend in use over the NumPy backend
        "backend_speedup": backend_speedup,
        "target_backend_speedup_1024": {"target": TARGET_BACKEND_SPEEDUP_1024, "measured": backend_speedup["1024"],
                                        "met": backend_speedup["1024"] >= TARGET_BACKEND_SPEEDUP_1024},
        "full_run_min_two_idle_cores_from_cpu_time": round(FULL_RUN_TRAJECTORY_PERIODS / (2 * max(cpu_rates.values())) / 60, 1),
        "diagram_periods_per_s": diagram,
        "diagram_unavailable_reason": reason,
        "batched_4096_vs_diagram": None if diagram is None else round(rates["4096"] / diagram, 1),
        "batched_1_vs_diagram": None if diagram is None else round(rates["1"] / diagram, 2),
        "full_run_trajectory_periods": FULL_RUN_TRAJECTORY_PERIODS,
        "full_run_min_one_process": round(FULL_RUN_TRAJECTORY_PERIODS / best / 60, 1),
        "target_trajectory_periods_per_s": round(FULL_RUN_TRAJECTORY_PERIODS / 3600, 1),
    }
    if not quick:
        ctx = multiprocessing.get_context("spawn")
        cfg = ClosedLoopConfig(periods=1, divergence_threshold=None)
        chunk = 1024  # compared with one process on one batch of 1024
        with open_executor(workers=2, mp_context=ctx) as pool:
            fresh = model.replace()  # see run_evaluation: do not pickle a used model
            warm = [pool.submit(_chunk_worker, policy, orbit, fresh, X[:1], np.arange(1), cfg, None) for _ in range(2)]
            for w in warm:
                w.result()
            t0 = time.perf_counter()
            futs = [pool.submit(_chunk_worker, policy, orbit, fresh, X[i * chunk:(i + 1) * chunk],
                                np.arange(chunk), cfg, None) for i in range(2)]  # fmt: skip
            for f in futs:
                f.result()
            dt = time.perf_counter() - t0
        pool_rate = 2 * chunk / dt
        out["two_workers_trajectory_periods_per_s"] = round(pool_rate, 2)
        speedup = pool_rate / rates["1024"]
        out["two_workers_vs_one_process_1024"] = round(speedup, 2)
        # chunks of 2048 (the automatic size for the full run) at the measured pool speed-up
        out["full_run_min_two_workers"] = round(FULL_RUN_TRAJECTORY_PERIODS / (best * speedup) / 60, 1)
    out["machine"] = machine_info()
    return out


#: The forward orbits timed against hover by ``fwuav bench evaluate-envelope`` [m/s].
ENVELOPE_BENCH_SPEEDS = (0.5, 1.0)
#: The issue's target: the cost per trajectory-period on a forward orbit within 20 % of hover's.
ENVELOPE_COST_TOLERANCE = 0.2


def bench_evaluate_envelope(args: Any) -> dict[str, Any]:
    """The evaluator's cost per trajectory-period on the forward orbits of the shipped family
    (:data:`ENVELOPE_BENCH_SPEEDS`) against the hover orbit, same process: :func:`evaluate_batch`
    with the zero policy (projection and clipping on, 100 CG4 steps per period) on a batch of 1024
    (256 with ``--quick``) small-scale evaluation states of each orbit for 2 periods, the orbits
    interleaved round by round (3 rounds, 2 with ``--quick``) so that load hits them alike, the best
    CPU rate of each kept. Also the time of the desired state per period (the only per-period work a
    moving orbit adds) and each orbit's steps per period."""
    import os

    from fwuav_drake.orbit import shipped_orbit

    quick = bool(getattr(args, "quick", False))
    B, rounds, periods = (256, 2, 2) if quick else (1024, 3, 2)
    variants = (args.variant,) if getattr(args, "variant", None) else ("consistent", "reference")
    out: dict[str, Any] = {"benchmark": "evaluate-envelope", "policy": "zero (projection and clipping on)", "batch": B,
                           "periods": periods, "rounds": rounds, "load_average_1min_start": os.getloadavg()[0],
                           "target": f"forward cost per trajectory-period within {ENVELOPE_COST_TOLERANCE:.0%} of hover's"}
    policy = ZeroPolicy()
    cfg = ClosedLoopConfig(periods=periods, divergence_threshold=None)
    for variant in variants:
        orbits = {"hover": default_orbit(variant)}
        orbits |= {f"forward {v:g} m/s": shipped_orbit(variant, velocity=(v, 0.0, 0.0)) for v in ENVELOPE_BENCH_SPEEDS}
        states = {k: _states(o, B) for k, o in orbits.items()}
        models = {k: o.model() for k, o in orbits.items()}
        for k, o in orbits.items():  # warm-up
            evaluate_batch(policy, o, states[k][:8], ClosedLoopConfig(periods=1), model=models[k])
        cpu: dict[str, list[float]] = {k: [] for k in orbits}
        for _ in range(rounds):
            for k, o in orbits.items():
                cpu[k].append(_rate(lambda: evaluate_batch(policy, o, states[k], cfg, model=models[k]), B * periods)[2])
        row: dict[str, Any] = {}
        for k, o in orbits.items():
            t0 = time.perf_counter()
            for p in range(200):
                o.desired_state(p * o.period)
            row[k] = {"trajectory_periods_per_cpu_s": round(max(cpu[k]), 1), "all_rounds": [round(c, 1) for c in cpu[k]],
                      "steps_per_period": o.steps_per_period, "frequency_hz": round(o.frequency, 4),
                      "desired_state_us_per_period": round((time.perf_counter() - t0) / 200 * 1e6, 2)}
        for k in orbits:
            if k != "hover":
                ratio = row["hover"]["trajectory_periods_per_cpu_s"] / row[k]["trajectory_periods_per_cpu_s"]
                row[k]["cost_ratio_over_hover"] = round(ratio, 3)
                row[k]["within_target"] = abs(ratio - 1.0) <= ENVELOPE_COST_TOLERANCE
        out[variant] = row
    out["load_average_1min_end"] = os.getloadavg()[0]
    out["machine"] = machine_info()
    return out
