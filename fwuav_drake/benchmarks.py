"""Benchmarks of the physics core (``fwuav bench dynamics``): the compiled and the NumPy backend.

The measurement runs in a child process started with one BLAS/OpenMP thread (the variables are
read when NumPy loads, so they must be set before its import), so the figures are single-core
figures whatever the parent's settings. It is not pinned to a CPU: on a shared machine pinning
makes the wall time depend on what else runs on that CPU. Every time is the best of
several repeats, as wall time and as CPU time of the process (``time.process_time``); on a
shared machine the CPU time is the steadier of the two. Ratios are taken within the same run.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from typing import Any, Callable

import numpy as np

from .machine import processor_info

#: Speed targets (one core).
TARGETS = {"rhs_us_per_state_1024": 5.0, "rhs_us_per_state_1": 100.0, "cg4_period_s_1": 0.05}
#: The compiled backend's speed-up over the NumPy backend per state (same run, CPU time).
BACKEND_SPEEDUP_TARGETS = {"1": 3.0, "64": 8.0, "1024": 4.0}

_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_CHILD_FLAG = "FWUAV_BENCH_CHILD"


def _best_time(fn: Callable[[], Any], *, repeats: int, min_time: float) -> tuple[float, float]:
    """Best-of-``repeats`` (wall, CPU) time [s] per call of ``fn``; each repeat loops for at least
    ``min_time`` of wall time."""
    fn()  # warm-up (caches, lazily built constants)
    best_wall = best_cpu = np.inf
    for _ in range(repeats):
        n, w0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            fn()
            n += 1
            wall = time.perf_counter() - w0
            if wall >= min_time:
                break
        best_wall = min(best_wall, wall / n)
        best_cpu = min(best_cpu, (time.process_time() - c0) / n)
    return best_wall, best_cpu


def machine_info() -> dict[str, Any]:
    """What the numbers were measured on: the processor (:func:`processor_info`), the thread
    settings and the machine load."""
    try:
        affinity = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        affinity = None
    try:
        import threadpoolctl  # noqa: F401

        pools = [
            {k: p.get(k) for k in ("internal_api", "num_threads")}
            for p in threadpoolctl.threadpool_info()
        ]
    except ImportError:
        pools = "threadpoolctl not installed"
    from ._fast_ops import TRANSCENDENTALS

    try:
        import numba

        numba_version = numba.__version__
    except ImportError:
        numba_version = None
    return {
        "processor": processor_info(),
        "python": platform.python_version(), "numpy": np.__version__, "numba": numba_version, "cpus": os.cpu_count(),
        "transcendentals": TRANSCENDENTALS,
        "machine": platform.machine(), "cpu_affinity": affinity,
        "thread_env": {k: os.environ.get(k) for k in _THREAD_VARS}, "threadpools": pools,
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }  # fmt: skip


def bench_dynamics(args: Any) -> dict[str, Any]:
    """Right-hand side cost per state, CG4 and RK4 period wall times, ratios, on one core."""
    quick = bool(getattr(args, "quick", False))
    variant = getattr(args, "variant", "reference") or "reference"
    if os.environ.get(_CHILD_FLAG) == "1":
        return _measure(variant=variant, quick=quick)
    env = dict(os.environ, **{k: "1" for k in _THREAD_VARS}, **{_CHILD_FLAG: "1"})
    code = (
        "import json, sys; from fwuav_drake.benchmarks import _measure; "
        f"print(json.dumps(_measure(variant={variant!r}, quick={quick!r})))"
    )
    result = _run_child(code, env)
    # The NumPy backend's batched right-hand side again under other settings (environment only):
    # glibc's heap trimming off (the many short-lived (B,) temporaries otherwise keep returning
    # pages to the OS and faulting them back in), and the sin/cos library the main run did not use.
    from ._fast_ops import TRANSCENDENTALS

    other = "numpy" if TRANSCENDENTALS == "torch" else "torch"
    options = {"malloc_tuned": MALLOC_TUNING, f"{other}_transcendentals": {"FWUAV_TRANSCENDENTALS": other}}
    result["numpy_backend_rhs_cpu_us_per_state_options"] = {}
    for name, extra in options.items():
        tuned = _run_child(
            "import json; from fwuav_drake.benchmarks import _measure_rhs; "
            f"print(json.dumps(_measure_rhs(variant={variant!r}, quick={quick!r})))",
            dict(env, FWUAV_BACKEND="numpy", **extra),
        )
        result["numpy_backend_rhs_cpu_us_per_state_options"][name] = {"env": extra, **tuned}
        result["ratios"][f"numpy_backend_rhs_1024_over_{name}"] = round(
            result["numpy_backend"]["rhs_cpu_us_per_state"]["1024"] / tuned["1024"], 3
        )
    return result


#: glibc settings that keep freed heap memory (``mallopt`` M_TRIM_THRESHOLD / M_MMAP_THRESHOLD).
MALLOC_TUNING = {"MALLOC_TRIM_THRESHOLD_": "268435456", "MALLOC_MMAP_THRESHOLD_": "67108864"}


def _run_child(code: str, env: dict) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark child process failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _bench_inputs(variant: str, n: int = 8192):
    """The benchmark's orbit, model, ``n`` seeded perturbed states and phases."""
    from .orbit import default_orbit
    from .tracking import perturb_states, sample_unit_blocks

    orbit = default_orbit(variant)
    rng = np.random.default_rng(0)
    states = perturb_states(orbit.X0, orbit.scales * sample_unit_blocks(rng, n))
    return orbit, orbit.model(), states, rng.uniform(0, orbit.period, n)


def _measure_rhs(*, variant: str, quick: bool) -> dict[str, float]:
    """CPU µs per state of the batched right-hand side (B = 1024, 8192) only."""
    from .dynamics import evaluate_acceleration

    orbit, model, states, times = _bench_inputs(variant)
    repeats, min_time = (3, 0.1) if quick else (7, 0.3)
    out = {}
    for B in (1024, 8192):
        X, t = states[:B], times[:B]
        _, cpu = _best_time(lambda: evaluate_acceleration(model, t, X), repeats=repeats, min_time=min_time)
        out[str(B)] = round(cpu / B * 1e6, 3)
    return out


def _compile_seconds(model, orbit) -> dict[str, Any]:
    """First calls of the compiled kernel in this process: compiling, or loading numba's disk cache."""
    from . import compiled_integration, compiled_kernel
    from .integrators import CG4_A, CG4_B, CG4_C

    start = time.perf_counter()
    compiled_integration.warm_up(model, (CG4_A, CG4_B, CG4_C), orbit.X0)
    return {"first_calls_s": round(time.perf_counter() - start, 3), "per_entry_point_s": dict(compiled_kernel.COMPILE_SECONDS),
            "cache_dir": os.environ.get("NUMBA_CACHE_DIR")}


def _thread_scaling(model, states, times, repeats: int, min_time: float) -> dict[str, Any]:
    """Compiled right-hand side and CG4 period, wall time with numba's 1 and 2 threads."""
    import numba

    from .dynamics import evaluate_acceleration
    from .integrators import simulate_model

    out: dict[str, Any] = {"available_threads": numba.config.NUMBA_NUM_THREADS}
    if numba.config.NUMBA_NUM_THREADS < 2:
        return out
    wall: dict[int, dict[str, float]] = {}
    for n in (1, 2):
        numba.set_num_threads(n)
        wall[n] = {}
        for B in (1024, 8192):
            X, t = states[:B], times[:B]
            wall[n][f"rhs_{B}"] = _best_time(lambda: evaluate_acceleration(model, t, X), repeats=repeats, min_time=min_time)[0]
        X = states[:1024]
        wall[n]["cg4_period_1024"] = _best_time(
            lambda: simulate_model(model, X, periods=1, steps_per_period=100, validate=False), repeats=2, min_time=0.0)[0]
    numba.set_num_threads(1)
    out["wall_s"] = {str(n): {k: round(v, 6) for k, v in w.items()} for n, w in wall.items()}
    out["speedup_2_over_1_threads"] = {k: round(wall[1][k] / wall[2][k], 2) for k in wall[1]}
    return out


def _measure(*, variant: str, quick: bool) -> dict[str, Any]:
    """The measurements (run in the single-threaded child): both backends, same process."""
    import numba

    from .backends import use_backend
    from .dynamics import evaluate_acceleration, evaluate_dynamics
    from .integrators import simulate_model

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    orbit, model, states, times = _bench_inputs(variant)
    repeats, min_time = (3, 0.1) if quick else (7, 0.3)
    compile_info = _compile_seconds(model, orbit)
    numba.set_num_threads(1)  # single-core figures; the thread scaling is measured separately

    def per_state(fn, B):
        X, t = states[:B], times[:B]
        wall, cpu = _best_time(lambda: fn(t, X), repeats=repeats, min_time=min_time)
        return round(wall / B * 1e6, 3), round(cpu / B * 1e6, 3)

    def period(method: str, B: int, reps: int) -> tuple[float, float]:
        X = states[:B]
        best_wall = best_cpu = np.inf
        for _ in range(reps):
            w0, c0 = time.perf_counter(), time.process_time()
            simulate_model(model, X, periods=1, steps_per_period=100, method=method, validate=False)
            best_wall = min(best_wall, time.perf_counter() - w0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        return round(best_wall, 4), round(best_cpu, 4)

    runs = {}
    for backend in ("numpy", "compiled"):
        with use_backend(backend):
            rhs, rhs_cpu = {}, {}
            for B in (1, 64, 1024, 8192):
                rhs[str(B)], rhs_cpu[str(B)] = per_state(lambda t, X: evaluate_acceleration(model, t, X), B)
            cg4, cg4_cpu, rk4, rk4_cpu = {}, {}, {}, {}
            for B, reps in ((1, 3 if quick else 5), (1024, 1 if quick else 2)):
                cg4[str(B)], cg4_cpu[str(B)] = period("cg4", B, reps)
                rk4[str(B)], rk4_cpu[str(B)] = period("rk4", B, reps)
            public = {}
            for name, fn in {
                "model_acceleration": lambda t, X: model.acceleration(t, X, validate=False),
                "model_acceleration_validated": lambda t, X: model.acceleration(t, X),
                "model_terms": lambda t, X: evaluate_dynamics(model, t, X),
            }.items():
                public[name] = {str(B): per_state(fn, B)[1] for B in (1, 1024)}  # CPU
            runs[backend] = {
                "rhs_us_per_state": rhs, "rhs_cpu_us_per_state": rhs_cpu, "cg4_period_s": cg4,
                "cg4_period_cpu_s": cg4_cpu, "rk4_period_s": rk4, "rk4_period_cpu_s": rk4_cpu,
                "public_api_cpu_us_per_state": public,
            }  # fmt: skip
    comp, base = runs["compiled"], runs["numpy"]
    rhs, rhs_cpu, cg4, cg4_cpu = comp["rhs_us_per_state"], comp["rhs_cpu_us_per_state"], comp["cg4_period_s"], comp["cg4_period_cpu_s"]
    public = comp["public_api_cpu_us_per_state"]
    # ratios from CPU times: on a shared machine they are steadier than wall-time ratios
    backend_speedup = {B: round(base["rhs_cpu_us_per_state"][B] / rhs_cpu[B], 2) for B in ("1", "64", "1024")}
    ratios = {
        "rhs_batch_speedup_64_vs_1": round(rhs_cpu["1"] / rhs_cpu["64"], 2),
        "rhs_batch_speedup_1024_vs_1": round(rhs_cpu["1"] / rhs_cpu["1024"], 2),
        "rhs_batch_speedup_8192_vs_1": round(rhs_cpu["1"] / rhs_cpu["8192"], 2),
        "rk4_over_cg4_period_1": round(comp["rk4_period_cpu_s"]["1"] / cg4_cpu["1"], 3),
        "rk4_over_cg4_period_1024": round(comp["rk4_period_cpu_s"]["1024"] / cg4_cpu["1024"], 3),
        # a CG4 step is 5 right-hand sides; the rest is exponentials, products and packing
        "cg4_step_over_5_rhs_1": round(cg4_cpu["1"] / 100 / (5 * rhs_cpu["1"] * 1e-6), 3),
        "cg4_step_over_5_rhs_1024": round(cg4_cpu["1024"] / 100 / (5 * 1024 * rhs_cpu["1024"] * 1e-6), 3),
        "model_acceleration_over_core_1": round(public["model_acceleration"]["1"] / rhs_cpu["1"], 3),
        "validated_over_unvalidated_1": round(
            public["model_acceleration_validated"]["1"] / public["model_acceleration"]["1"], 3
        ),
        "cg4_period_speedup_over_numpy_backend": {
            B: round(base["cg4_period_cpu_s"][B] / cg4_cpu[B], 2) for B in ("1", "1024")},
    }
    measured = {
        "rhs_us_per_state_1024": (rhs["1024"], rhs_cpu["1024"]),
        "rhs_us_per_state_1": (rhs["1"], rhs_cpu["1"]),
        "cg4_period_s_1": (cg4["1"], cg4_cpu["1"]),
    }
    targets = {
        k: {"target": v, "wall": measured[k][0], "cpu": measured[k][1],
            "met_wall": bool(measured[k][0] <= v), "met_cpu": bool(measured[k][1] <= v)}
        for k, v in TARGETS.items()
    }  # fmt: skip
    targets["backend_speedup"] = {
        B: {"target": v, "measured": backend_speedup[B], "met": bool(backend_speedup[B] >= v)}
        for B, v in BACKEND_SPEEDUP_TARGETS.items()
    }
    threads = _thread_scaling(model, states, times, repeats, min_time)
    info = machine_info()
    info["load_average_1min_before"] = round(load_before, 2) if load_before is not None else None
    return {
        "benchmark": "dynamics",
        "variant": model.variant,
        "quick": quick,
        "backend": "compiled",
        **{k: comp[k] for k in ("rhs_us_per_state", "rhs_cpu_us_per_state", "cg4_period_s", "cg4_period_cpu_s",
                                 "rk4_period_s", "rk4_period_cpu_s", "public_api_cpu_us_per_state")},
        "numpy_backend": base,
        "backend_speedup": backend_speedup,
        "thread_scaling": threads,
        "compile": compile_info,
        "ratios": ratios,
        "targets": targets,
        "notes": "rhs = fwuav_drake.dynamics.evaluate_acceleration, the right-hand side of the integrators' "
                 "NumPy backend (the compiled backend's CG4 step calls the same compiled per-state function); "
                 "model.acceleration adds validation. The top-level figures are the compiled backend's, "
                 "numpy_backend the same measurements with FWUAV_BACKEND=numpy in the same process; "
                 "backend_speedup = numpy / compiled CPU time per state. Single-thread figures (numba set to 1 "
                 "thread); thread_scaling: wall times with 1 and 2 numba threads. Times are best-of-repeats; "
                 "*_cpu_* are process CPU times of the same runs (ratios use these). Compare the load average "
                 "with the number of CPUs.",
        "machine": info,
    }  # fmt: skip
