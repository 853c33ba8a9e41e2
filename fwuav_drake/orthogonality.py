"""Orthogonality error of the attitude: Crouch-Grossman (CG4) against classical RK4.

The paper's orthogonality-error figure. A hover is simulated with the geometric CG4 method (``R``
is updated by exponentials, so it stays on SO(3)) and with RK4 on the flattened 18-vector (``R``
drifts off SO(3)); ``||R^T R - I||_F`` is recorded against time.

Both integrations go period by period. A trajectory that turns non-finite (the open-loop reference
hover overflows in period 14) is stopped there: its later errors are NaN, and the period is
recorded in ``diverged_in_period``. The drawing is :func:`learn.report.plot_orthogonality`; the
command-line front end is ``examples/orthogonality_error.py``; the pipeline runs it as the
``orthogonality`` stage of each variant.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .fileio import atomic_savez
from .integrators import METHODS, simulate_model
from .orbit import HoverOrbit
from .so3 import orthogonality_error
from .tracking import perturb_states, sample_unit_blocks

__all__ = ["METHODS", "OrthogonalityHistory", "orthogonality_history", "orthogonality_initial_states",
           "summarise_orthogonality", "summarise_histories", "compare_orthogonality", "save_histories", "load_histories"]  # fmt: skip

# METHODS (the two integrators compared) is the integrators' own tuple, re-exported.


@dataclasses.dataclass(frozen=True)
class OrthogonalityHistory:
    """Orthogonality error of one method.

    Attributes:
        method: ``"cg4"`` or ``"rk4"``.
        t: sample times (N,) [s] from the start state.
        error: ``||R^T R - I||_F`` (B, N), NaN after a trajectory diverged.
        diverged_in_period: per trajectory, the (1-based) period in which it turned non-finite, or None.
    """

    method: str
    t: np.ndarray
    error: np.ndarray
    diverged_in_period: list[int | None]


def orthogonality_initial_states(orbit: HoverOrbit, *, batch: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """(batch, 18): the orbit's ``X0``, then ``batch - 1`` copies perturbed by ``scale * PV`` times the
    ``decisions.md`` unit blocks drawn from ``rng``."""
    if batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")
    X0 = np.asarray(orbit.X0, dtype=float)
    if batch == 1:
        return X0[None]
    dX = scale * orbit.scales * sample_unit_blocks(rng, batch - 1)
    return np.concatenate([X0[None], perturb_states(X0, dX)], 0)


def orthogonality_history(model: Any, X0: np.ndarray, *, method: str, periods: int, steps_per_period: int = 100,
                          samples_per_period: int = 10, progress: bool = False) -> OrthogonalityHistory:
    """Integrate ``X0`` (B, 18) period by period with ``method`` and record ``||R^T R - I||_F``
    ``samples_per_period`` times per period; a trajectory that turns non-finite is dropped from the
    next periods (its errors stay NaN)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if periods < 1:
        raise ValueError(f"periods must be at least 1, got {periods}")
    if samples_per_period < 1 or steps_per_period % samples_per_period:
        raise ValueError(f"samples-per-period ({samples_per_period}) must divide steps-per-period ({steps_per_period})")
    X0 = np.asarray(X0, dtype=float)
    B = X0.shape[0]
    every = steps_per_period // samples_per_period
    T = model.period
    t = np.arange(periods * samples_per_period + 1) * (T / samples_per_period)
    err = np.full((B, t.size), np.nan)
    err[:, 0] = orthogonality_error(X0[:, 3:12].reshape(B, 3, 3))
    diverged: list[int | None] = [None] * B
    X = X0.copy()
    alive = np.ones(B, dtype=bool)
    started = time.monotonic()
    for p in range(periods):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        X_end, e = _one_period(model, X[idx], p * T, method, steps_per_period, every)
        cols = slice(p * samples_per_period + 1, (p + 1) * samples_per_period + 1)
        for j, b in enumerate(idx):
            err[b, cols] = np.where(np.isfinite(e[j]), e[j], np.nan)
            if X_end[j] is None or not np.all(np.isfinite(X_end[j])) or not np.all(np.isfinite(e[j])):
                alive[b] = False
                diverged[b] = p + 1
            else:
                X[b] = X_end[j]
        if progress and ((p + 1) % max(1, periods // 20) == 0 or not alive.any()):
            worst = np.nanmax(err[:, cols]) if np.isfinite(err[:, cols]).any() else float("nan")
            print(f"  {method}: period {p + 1}/{periods}, {alive.sum()}/{B} finite, "
                  f"||R^T R - I|| = {worst:.3e}, {time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)  # fmt: skip
    return OrthogonalityHistory(method, t, err, diverged)


def _one_period(model: Any, X: np.ndarray, t0: float, method: str, steps: int, every: int):
    """One period for a batch. The core can raise on an overflowed state (a 3x3 solve), so the
    period is then re-run one trajectory at a time and only the failing one is marked."""
    try:
        traj = simulate_model(model, X, periods=1, steps_per_period=steps, t0=t0, method=method,
                        record_every=every, validate=False)  # fmt: skip
        Xs = traj.X[:, 1:]  # (B, samples, 18)
        return list(traj.X[:, -1]), orthogonality_error(Xs[..., 3:12].reshape(*Xs.shape[:2], 3, 3))
    except np.linalg.LinAlgError:
        if X.shape[0] == 1:
            return [None], np.full((1, steps // every), np.nan)
        parts = [_one_period(model, X[b : b + 1], t0, method, steps, every) for b in range(X.shape[0])]
        return [q[0][0] for q in parts], np.concatenate([q[1] for q in parts], 0)


def summarise_orthogonality(h: OrthogonalityHistory, period: float, samples_per_period: int) -> dict[str, Any]:
    """JSON-ready summary of one method, per trajectory (the first is the orbit's own ``X0``):
    where it diverged, its last finite error, its largest error, and the error at periods 1, 10, 100, ..."""
    rows = []
    for b in range(h.error.shape[0]):
        fin = np.flatnonzero(np.isfinite(h.error[b]))
        last = int(fin[-1])
        at = {}
        k = 1
        while k * samples_per_period <= last:
            at[str(k)] = float(h.error[b, k * samples_per_period])
            k *= 10
        rows.append({
            "diverged_in_period": h.diverged_in_period[b],
            "last_finite_period": round(float(h.t[last] / period), 6),
            "final_error": float(h.error[b, last]),
            "max_error": float(np.max(h.error[b, fin])),
            "error_at_period": at,
        })  # fmt: skip
    return {
        "nominal": rows[0],
        "final_error_max": max(r["final_error"] for r in rows),
        "max_error": max(r["max_error"] for r in rows),
        "all_finite": all(r["diverged_in_period"] is None for r in rows),
        "trajectories": rows,
    }


def compare_orthogonality(orbit: HoverOrbit, *, periods: int, steps_per_period: int = 100, samples_per_period: int = 10,
                          batch: int = 1, perturb_scale: float = 1e-3, rng: np.random.Generator | None = None,
                          progress: bool = False) -> tuple[dict[str, OrthogonalityHistory], dict[str, Any]]:
    """CG4 and RK4 from the orbit's ``X0`` (plus ``batch - 1`` perturbed copies, drawn from ``rng``)
    for ``periods`` periods, open loop. Returns the histories by method and a JSON-ready summary."""
    if batch > 1 and rng is None:
        raise ValueError("perturbed copies (batch > 1) need rng (a numpy Generator)")
    model = orbit.model()
    X0 = orthogonality_initial_states(orbit, batch=batch, scale=perturb_scale, rng=rng)
    histories = {m: orthogonality_history(model, X0, method=m, periods=periods, steps_per_period=steps_per_period,
                                          samples_per_period=samples_per_period, progress=progress)
                 for m in METHODS}  # fmt: skip
    summary = {
        "quantity": "||R^T R - I||_F",
        "orbit_fingerprint": orbit.fingerprint(),
        "variant": model.variant,
        "abdomen": model.abdomen,
        "batch": int(batch),
        "perturb_scale": float(perturb_scale),
        **summarise_histories(histories, period=model.period, steps_per_period=steps_per_period,
                              samples_per_period=samples_per_period, periods=periods),
    }
    return histories, summary


def summarise_histories(histories: dict[str, OrthogonalityHistory], *, period: float, steps_per_period: int,
                        samples_per_period: int, periods: int) -> dict[str, Any]:
    """The time grid (``period_s``, ``periods_requested``, steps and samples per period) and
    :func:`summarise_orthogonality` of every method, JSON-ready."""
    return {
        "period_s": float(period),
        "periods_requested": int(periods),
        "steps_per_period": int(steps_per_period),
        "samples_per_period": int(samples_per_period),
        "methods": {m: summarise_orthogonality(h, period, samples_per_period) for m, h in histories.items()},
    }


def save_histories(histories: dict[str, OrthogonalityHistory], path: str | Path, *, period: float,
                   steps_per_period: int, samples_per_period: int) -> Path:
    """The histories and their time grid (period [s], steps and samples per period) as one ``.npz``
    (written atomically); read back with :func:`load_histories`."""
    arrays: dict[str, np.ndarray] = {"period_s": np.array(float(period)), "steps_per_period": np.array(int(steps_per_period)),
                                     "samples_per_period": np.array(int(samples_per_period))}  # fmt: skip
    for m, h in histories.items():
        arrays[f"{m}_t"] = h.t
        arrays[f"{m}_error"] = h.error
        arrays[f"{m}_diverged"] = np.array([-1 if d is None else d for d in h.diverged_in_period])
    return atomic_savez(Path(path), methods=np.array(list(histories)), **arrays)


def load_histories(path: str | Path) -> tuple[dict[str, OrthogonalityHistory], dict[str, Any]]:
    """``(histories, grid)`` as written by :func:`save_histories`; ``grid`` holds ``period_s``,
    ``steps_per_period``, ``samples_per_period`` and ``periods`` (the periods of the time grid)."""
    try:
        with np.load(Path(path)) as z:
            out = {}
            for m in [str(v) for v in z["methods"]]:
                div = [None if d < 0 else int(d) for d in z[f"{m}_diverged"]]
                out[m] = OrthogonalityHistory(m, z[f"{m}_t"].copy(), z[f"{m}_error"].copy(), div)
            grid = {k: (float if k == "period_s" else int)(z[k]) for k in ("period_s", "steps_per_period", "samples_per_period")}
    except Exception as exc:  # a torn or foreign file: zipfile, pickle and key errors alike
        raise ValueError(f"{path}: unreadable orthogonality histories ({exc})") from exc
    if not out:
        raise ValueError(f"{path}: no orthogonality histories in the file")
    grid["periods"] = int(round((next(iter(out.values())).t.size - 1) / grid["samples_per_period"]))
    return out, grid
