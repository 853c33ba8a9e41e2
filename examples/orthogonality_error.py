"""Orthogonality error of the attitude: Crouch-Grossman (CG4) versus classical RK4.

The paper's orthogonality-error figure: the open-loop reference hover is simulated with the
geometric CG4 method (``R`` updated by exponentials, so it stays on SO(3)) and with RK4 on the
flattened 18-vector (``R`` drifts off SO(3)), and ``||R^T R - I||_F`` is plotted against time on a
log scale.

The open-loop reference hover (the paper's orbit, the default) is unstable: from its ``X0`` it
leaves the orbit after about 11 periods and the state overflows to NaN in period 14 (at 100 steps
per period). The script integrates period by period, stops a trajectory at its first non-finite
state, plots up to that point and records where it diverged. The packaged ``consistent`` orbit
(``--variant consistent``) stays finite for the full 1000 periods.

Outputs: the PNG at ``--out`` and a JSON summary next to it (same name, ``.json``).

    python examples/orthogonality_error.py --out runs/orthogonality.png
    python examples/orthogonality_error.py --variant consistent --out runs/orthogonality_consistent.png
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes
from fwuav_drake.integrators import simulate
from fwuav_drake.orbit import HoverOrbit, default_orbit, load_orbit
from fwuav_drake.so3 import orthogonality_error
from fwuav_drake.tracking import perturb_states, sample_unit_blocks

METHODS = ("cg4", "rk4")


@dataclasses.dataclass(frozen=True)
class ErrorHistory:
    """Orthogonality error of one method: ``t`` (N,) [s], ``error`` (B, N) (NaN after divergence)
    and, per trajectory, the period in which it diverged (None if it stayed finite)."""

    method: str
    t: np.ndarray
    error: np.ndarray
    diverged_in_period: list[int | None]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--orbit", type=Path, default=None,
                   help="orbit file (our format or the reference hover_orbit.json); default: the packaged orbit of --variant")
    p.add_argument("--variant", choices=("reference", "consistent"), default="reference",
                   help="packaged orbit to use when --orbit is not given (default: reference, the paper's)")
    p.add_argument("--periods", type=int, default=1000, help="flapping periods to simulate (default 1000)")
    p.add_argument("--steps-per-period", type=int, default=100, help="fixed steps per period (default 100)")
    p.add_argument("--samples-per-period", type=int, default=10,
                   help="recorded states per period (must divide --steps-per-period; default 10)")
    p.add_argument("--batch", type=int, default=1,
                   help="trajectories: the orbit's X0 plus batch-1 perturbed copies (default 1)")
    p.add_argument("--perturb-scale", type=float, default=1e-3,
                   help="size of the perturbations in units of the orbit's scales PV (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (default 0)")
    p.add_argument("--out", type=Path, default=Path("runs/orthogonality.png"), help="PNG path (JSON alongside)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def initial_states(orbit: HoverOrbit, *, batch: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """(batch, 18): ``X0`` then ``batch - 1`` perturbed copies (``decisions.md`` sampling rule)."""
    if batch < 1:
        raise ValueError(f"--batch must be at least 1, got {batch}")
    X0 = np.asarray(orbit.X0, dtype=float)
    if batch == 1:
        return X0[None]
    dX = scale * orbit.scales * sample_unit_blocks(rng, batch - 1)
    return np.concatenate([X0[None], perturb_states(X0, dX)], 0)


def error_history(model, X0: np.ndarray, *, method: str, periods: int, steps_per_period: int,
                  samples_per_period: int, progress: bool = True) -> ErrorHistory:
    """Integrate period by period and record ``||R^T R - I||_F``; a trajectory that turns
    non-finite is dropped from the next periods (its errors stay NaN)."""
    if periods < 1:
        raise ValueError(f"--periods must be at least 1, got {periods}")
    if samples_per_period < 1 or steps_per_period % samples_per_period:
        raise ValueError(
            f"--samples-per-period ({samples_per_period}) must divide --steps-per-period ({steps_per_period})"
        )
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
    return ErrorHistory(method, t, err, diverged)


def _one_period(model, X: np.ndarray, t0: float, method: str, steps: int, every: int):
    """One period for a batch; the core may raise on an overflowed state, so retry one by one."""
    try:
        traj = simulate(model, X, periods=1, steps_per_period=steps, t0=t0, method=method,
                        record_every=every, validate=False)  # fmt: skip
        Xs = traj.X[:, 1:]  # (B, samples, 18)
        return list(traj.X[:, -1]), orthogonality_error(Xs[..., 3:12].reshape(*Xs.shape[:2], 3, 3))
    except np.linalg.LinAlgError:
        if X.shape[0] == 1:
            return [None], np.full((1, steps // every), np.nan)
        parts = [_one_period(model, X[b : b + 1], t0, method, steps, every) for b in range(X.shape[0])]
        return [q[0][0] for q in parts], np.concatenate([q[1] for q in parts], 0)


def summarise(h: ErrorHistory, period: float, samples_per_period: int) -> dict[str, Any]:
    """JSON-ready summary of one method, per trajectory (the first is the orbit's own ``X0``):
    where it diverged, its last finite error, and the error at periods 1, 10, 100, ..."""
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


def plot(histories: dict[str, ErrorHistory], period: float, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"cg4": "tab:blue", "rk4": "tab:red"}
    labels = {"cg4": "Crouch-Grossman CG4 (on SO(3))", "rk4": "RK4 on the 18-vector"}
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for m, h in histories.items():
        for b in range(h.error.shape[0]):
            e = h.error[b]
            keep = np.isfinite(e) & (e > 0)  # log axis: the exact zeros of an orthogonal X0 are not drawn
            ax.semilogy(h.t[keep], e[keep], color=colours[m], lw=1.6 if b == 0 else 0.6,
                        alpha=1.0 if b == 0 else 0.5, label=labels[m] if b == 0 else None)  # fmt: skip
        if h.diverged_in_period[0] is not None:
            t_div = h.diverged_in_period[0] * period
            ax.axvline(t_div, color=colours[m], ls="--", lw=0.8)
            ax.annotate(f"{m.upper()}: state non-finite in period {h.diverged_in_period[0]} ",
                        (t_div, 0.62 if m == "cg4" else 0.38), xycoords=("data", "axes fraction"),
                        color=colours[m], fontsize=8, ha="right", va="center")  # fmt: skip
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\|R^T R - I\|_F$")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    top = ax.secondary_xaxis("top", functions=(lambda t: t / period, lambda k: k * period))
    top.set_xlabel("flapping periods")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison, write the PNG and JSON, and return the JSON summary."""
    args = build_parser().parse_args(argv)
    orbit = load_orbit(args.orbit) if args.orbit is not None else default_orbit(args.variant)
    model = orbit.model()
    X0 = initial_states(orbit, batch=args.batch, scale=args.perturb_scale, rng=np.random.default_rng(args.seed))
    histories = {}
    for m in METHODS:
        histories[m] = error_history(model, X0, method=m, periods=args.periods,
                                     steps_per_period=args.steps_per_period,
                                     samples_per_period=args.samples_per_period, progress=not args.quiet)  # fmt: skip
    T = model.period
    summary = {
        "quantity": "||R^T R - I||_F",
        "orbit": str(args.orbit) if args.orbit is not None else f"packaged {args.variant} orbit",
        "orbit_fingerprint": orbit.fingerprint(),
        "variant": model.variant,
        "abdomen": model.abdomen,
        "periods_requested": args.periods,
        "steps_per_period": args.steps_per_period,
        "samples_per_period": args.samples_per_period,
        "batch": args.batch,
        "perturb_scale": args.perturb_scale,
        "seed": args.seed,
        "methods": {m: summarise(h, T, args.samples_per_period) for m, h in histories.items()},
    }
    title = (f"Orthogonality error, open-loop hover\n{model.variant} variant, {args.steps_per_period} steps per period, "
             f"{args.batch} {'trajectory' if args.batch == 1 else 'trajectories'}")  # fmt: skip
    plot(histories, T, title, args.out)
    json_path = args.out.with_suffix(".json")
    atomic_write_bytes(json_path, (json.dumps(summary, indent=2) + "\n").encode())
    if not args.quiet:
        for m in METHODS:
            s = summary["methods"][m]
            n = s["nominal"]
            print(f"{m}: X0 run: last finite period {n['last_finite_period']:.1f}, final ||R^T R - I|| = "
                  f"{n['final_error']:.3e} (max {n['max_error']:.3e}); all finite: {s['all_finite']}",
                  file=sys.stderr)  # fmt: skip
        print(f"wrote {args.out} and {json_path}", file=sys.stderr)
    return summary


if __name__ == "__main__":
    main()
