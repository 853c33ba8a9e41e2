"""``fwuav simulate``: open-loop (and, with the Drake systems, closed-loop) hover simulation."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ..validation import float_flag, int_flag, npz_out_path, seed_flag

#: Exit status of a run whose state went non-finite (its JSON says ``"status": "diverged"``).
EXIT_DIVERGED = 3
#: Largest simulated horizon [periods x steps] per command (about 2 GB of float64 states at 18 x 8 B each).
MAX_STEPS = 10_000_000


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate the hover from an orbit file",
                       description="Simulate the flapping-wing model from an orbit's phase-0 state. Prints one JSON "
                                   "object; a run whose state goes non-finite says so (status 'diverged', the "
                                   f"step) and exits with status {EXIT_DIVERGED}.")
    p.add_argument("--orbit", default=None,
                   help="orbit file (this project's format or the reference hover_orbit.json); "
                        "default: the shipped orbit of --variant")
    p.add_argument("--variant", choices=("reference", "consistent"), default=None,
                   help="model variant (default: the orbit's own)")
    p.add_argument("--periods", type=int_flag(minimum=1), default=3, help="flapping periods to simulate (default 3)")
    p.add_argument("--steps-per-period", type=int_flag(minimum=1), default=100, help="CG4 steps per period (default 100)")
    p.add_argument("--perturb-seed", type=seed_flag(), default=None,
                   help="seed of the MATLAB-compatible stream for one initial perturbation")
    p.add_argument("--perturb-scale", type=float_flag(minimum=0.0), default=1.0,
                   help="scale s of the perturbation s * PV * block (default 1)")
    p.add_argument("--method", choices=("cg4", "rk4"), default="cg4", help="integrator (default cg4)")
    p.add_argument("--out", default=None, help="write t, X and metadata to this file (must end in .npz)")
    p.add_argument("--policy", default=None,
                   help="run the Drake closed-loop diagram with this policy: 'zero', a learned-policy "
                        "checkpoint (.pt), or 60 constant slopes (.npy/.json); default: the plain "
                        "open-loop integrator")
    p.add_argument("--no-zero-sum", action="store_true",
                   help="with --policy: do not project the slopes onto per-channel zero sum")
    p.add_argument("--html", default=None,
                   help="write a standalone Meshcat replay (HTML) of the run to this file")
    p.add_argument("--slowdown", type=float_flag(minimum=0.0, min_exclusive=True), default=50.0,
                   help="with --html: playback slow-down factor (default 50: one wing beat ~4 s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..fileio import atomic_savez, strict_json
    from ..orbit import default_orbit, load_orbit, shipped_orbit_name
    from ..integrators import simulate_model
    from ..tracking import perturb_states, sample_unit_blocks, weighted_error_norm

    if args.periods * args.steps_per_period > MAX_STEPS:
        raise ValueError(f"--periods x --steps-per-period is {args.periods * args.steps_per_period}, above the "
                         f"limit of {MAX_STEPS} steps")
    out = npz_out_path(args.out) if args.out else None
    orbit = load_orbit(args.orbit) if args.orbit else default_orbit(args.variant or "consistent")
    variant = args.variant or orbit.variant
    model = orbit.model(variant=variant)
    X0 = np.asarray(orbit.X0)
    if args.perturb_seed is not None:
        block = sample_unit_blocks(np.random.RandomState(args.perturb_seed), 1)
        X0 = perturb_states(orbit.X0, args.perturb_scale * orbit.scales * block)[0]
    t0 = time.perf_counter()
    if args.policy is not None:
        if args.method != "cg4":
            raise ValueError("--policy runs the Drake diagram, which integrates with cg4 only")
        from ..systems import build_closed_loop, simulate_diagram

        model_kw = {"variant": variant} if variant != orbit.variant else {}
        closed_loop = build_closed_loop(orbit=orbit, policy=args.policy, steps_per_period=args.steps_per_period,
                                        zero_sum_projection=not args.no_zero_sum, **model_kw)
        model = closed_loop.model
        traj = simulate_diagram(closed_loop, X0, periods=args.periods)
    else:
        traj = simulate_model(model, X0, periods=args.periods, steps_per_period=args.steps_per_period, method=args.method)
    wall = time.perf_counter() - t0
    K = args.steps_per_period
    period_ends = traj.X[::K]
    err = weighted_error_norm(period_ends, orbit.X0, orbit.scales)
    bad = np.flatnonzero(~np.all(np.isfinite(traj.X), axis=1))
    diverged_step = int(bad[0]) if bad.size else None
    meta = {
        "variant": variant,
        "orbit": str(args.orbit or f"shipped:{shipped_orbit_name(orbit.fingerprint())}"),
        "orbit_variant": orbit.variant,
        "periods": args.periods,
        "steps_per_period": K,
        "method": args.method,
        "seed": args.perturb_seed,
        "perturb_scale": args.perturb_scale if args.perturb_seed is not None else 0.0,
        "engine": "drake-diagram" if args.policy is not None else "integrator",
        "policy": traj.parameters.get("policy") if args.policy is not None else None,
        "status": "ok" if diverged_step is None else "diverged",
        "diverged_step": diverged_step,
    }
    if out is not None:
        arrays = {"t": traj.t, "X": traj.X}
        if traj.delta is not None:
            arrays["delta"] = traj.delta
        if "applied_slopes" in traj.parameters:
            arrays["applied_slopes"] = np.asarray(traj.parameters["applied_slopes"])
            arrays["policy_errors"] = np.asarray(traj.parameters["policy_errors"])
        atomic_savez(out, **arrays, metadata=strict_json(meta))
    if args.html and diverged_step is None:  # a non-finite state cannot be drawn
        from ..visualization import make_meshcat, replay_trajectory, save_html

        meshcat = make_meshcat()
        replay_trajectory(meshcat, model, traj, playback_slowdown=args.slowdown)
        start = "from the orbit's X0" if args.perturb_seed is None else \
            f"initial error {float(err[0]):.3g} (seed {args.perturb_seed}, scale {args.perturb_scale:g})"
        run = f"{meta['policy']} policy" if meta["policy"] else "open loop (nominal kinematics)"
        save_html(meshcat, args.html, title=f"{run}, {variant} model, {start}, {args.periods} periods")
    summary = dict(meta, wall_s=round(wall, 3),
                   period_end_weighted_error=[float(e) for e in err],
                   final_position_m=traj.X[-1, 0:3].tolist(),
                   closure_position_m=float(np.linalg.norm(traj.X[K, 0:3] - orbit.X0[0:3])),
                   out=str(out) if out is not None else None,
                   html=str(args.html) if args.html and diverged_step is None else None)
    print(strict_json(summary))
    if diverged_step is not None:
        print(f"fwuav simulate: error: the simulation diverged: the state is not finite from step {diverged_step} "
              f"(t = {traj.t[diverged_step]:.6g} s, period {(diverged_step - 1) // K + 1} of {args.periods})"
              + ("; no HTML replay written" if args.html else ""),
              file=sys.stderr)
        return EXIT_DIVERGED
    return 0

