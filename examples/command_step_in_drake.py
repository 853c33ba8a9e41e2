"""A command step in a Drake Diagram: hover, then 0.5 m/s forward, then hover, flown by the MPC expert,
with a Meshcat replay whose camera follows the insect.

The Diagram is ``expert.command_system.build_commanded_flight``: the plant flies a
``FlightPlan`` (each period its orbit's wing kinematics and length: the 0.5 m/s orbit beats at
10.87 Hz, the hover at 11.76 Hz), the deviation schedule follows the same plan, and the expert
(``CommandedExpertController``) decides once per period as an unrestricted periodic update with
discrete and abstract state: the MPC's full solve on the orbit the command selects (the offset-free
expert's scheduling with the estimate off), its reference point advancing at the command. The commands
are a schedule given when the Diagram is built (the periods' lengths follow from them).

The run starts on the hover orbit's ``X0``. Printed per period: the command, the orbit's frequency,
the weighted error (MPC weights) and the position error ``|x - r|`` at the period start, the solve's
wall time and whether it passed the MPC's acceptance test; then the largest position error within
the periods (against the period's orbit translated to ``r``), and, unless ``--no-compare``, the same
run by ``expert.offset_free.run_offset_free`` (NumPy, ``OffsetFreeConfig(estimate=False)``, the same
commands, initial state and retry seed): the two agree to about 1e-10 in the states (the Diagram
carries the deviation's knot across periods, the NumPy run restarts it at zero; the SQP amplifies
that round-off slightly). The replay (``--out``) is a standalone Meshcat page (``Meshcat`` bound to
localhost); the scene follows the insect (a moving parent frame: the insect stays in view, the ground
passes under it).

Run:  python examples/command_step_in_drake.py [--variant consistent] [--speed 0.5]
      [--before 3] [--forward 3] [--after 4] [--quick] [--no-compare] [--seed 0]
      [--slowdown 20] [--out command_step.html]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from expert.command_system import build_commanded_flight, simulate_commanded_flight
from expert.mpc import MPCConfig
from expert.offset_free import OffsetFreeConfig, run_offset_free
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.morphology import VARIANTS
from fwuav_drake.systems.flight_plan import plan_poses
from fwuav_drake.visualization import make_meshcat, replay_trajectory, save_html


def command_step(before: int, forward: int, after: int, speed: float) -> np.ndarray:
    """(P, 3) commanded velocities [m/s]: ``before`` hover periods, ``forward`` at ``speed`` along +x,
    ``after`` hover periods."""
    cmd = np.zeros((before + forward + after, 3))
    cmd[before:before + forward, 0] = speed
    return cmd


def in_period_position_errors(flight: Any, trajectory: Any) -> np.ndarray:
    """``|x - x_d|`` [m] at every step: ``x_d`` the period's orbit at the step's phase, translated to
    the period's reference point ``r``."""
    plan, refs = flight.plan, np.asarray(trajectory.parameters["reference_points"])
    out = np.empty(len(trajectory.t))
    for i, t in enumerate(trajectory.t):
        w = plan.locate(float(t))
        p = min(w.period, len(refs) - 1)
        desired = plan.orbit(p).desired_state(w.phase_time)[0:3] - plan.orbit(p).X0[0:3] + refs[p]
        out[i] = np.linalg.norm(trajectory.X[i, 0:3] - desired)
    return out


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="consistent", choices=VARIANTS)
    ap.add_argument("--speed", type=float, default=0.5, help="forward command [m/s] (within the shipped family)")
    ap.add_argument("--before", type=int, default=3, help="hover periods before the step")
    ap.add_argument("--forward", type=int, default=3, help="periods commanded forward")
    ap.add_argument("--after", type=int, default=4, help="hover periods after the step")
    ap.add_argument("--quick", action="store_true", help="one period each (3 periods)")
    ap.add_argument("--no-compare", action="store_true", help="skip the NumPy run_offset_free comparison")
    ap.add_argument("--seed", type=int, default=0, help="seed of the MPC's retry generator")
    ap.add_argument("--slowdown", type=float, default=20.0, help="replay time per simulated time")
    ap.add_argument("--out", type=Path, default=None, help="write the Meshcat replay page here")
    args = ap.parse_args(argv)
    if args.quick:
        args.before = args.forward = args.after = 1
    for name in ("before", "forward", "after"):
        if getattr(args, name) < (0 if name != "forward" else 1):
            ap.exit(2, f"error: --{name} must be a {'positive' if name == 'forward' else 'non-negative'} "
                       f"number of periods, got {getattr(args, name)}\n")
    if not (np.isfinite(args.speed) and args.speed > 0):
        ap.exit(2, f"error: --speed must be a positive speed [m/s], got {args.speed}\n")
    if not (np.isfinite(args.slowdown) and args.slowdown > 0):
        ap.exit(2, f"error: --slowdown must be positive, got {args.slowdown}\n")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    cmd = command_step(args.before, args.forward, args.after, args.speed)
    config = MPCConfig(attempts=1)  # docs/expert.md: more attempts changed nothing measurable on these runs
    try:
        flight = build_commanded_flight(start=args.variant, commands=cmd, config=config, seed=args.seed)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    plan = flight.plan
    X0 = plan.orbit(0).X0
    tic = time.perf_counter()
    traj = simulate_commanded_flight(flight, X0)
    wall = time.perf_counter() - tic
    par = traj.parameters
    refs = np.asarray(par["reference_points"])
    starts = traj.X[np.searchsorted(traj.t, [plan.period_start(p) for p in range(len(cmd) + 1)])]
    pos = np.linalg.norm(starts[:, 0:3] - refs, axis=1)
    within = in_period_position_errors(flight, traj)
    print(f"{args.variant}: hover x{args.before}, {args.speed:g} m/s forward x{args.forward}, hover x{args.after} "
          f"in a Drake Diagram ({wall:.1f} s wall)")
    print(" period  command [m/s]  f [Hz]  weighted error  pos. error [mm]  solve [s]  accepted")
    for p in range(len(cmd)):
        print(f"{p:7d}  {cmd[p, 0]:13.2f}  {plan.orbit(p).frequency:6.2f}  {par['errors'][p]:14.4g}  "
              f"{1e3 * pos[p]:15.2f}  {par['solve_s'][p]:9.2f}  {par['accepted'][p]}")
    print(f"    end  {'':13s}  {'':6s}  {'':14s}  {1e3 * pos[-1]:15.2f}")
    summary: dict[str, Any] = {
        "periods": len(cmd), "wall_s": wall, "solve_s": list(par["solve_s"]),
        "max_position_error_mm": float(1e3 * pos.max()), "final_position_error_mm": float(1e3 * pos[-1]),
        "max_in_period_position_error_mm": float(1e3 * within.max()), "trajectory": traj, "flight": flight,
    }
    print(f"position error at the period starts: max {summary['max_position_error_mm']:.2f} mm, final "
          f"{summary['final_position_error_mm']:.2f} mm; within the periods: max "
          f"{summary['max_in_period_position_error_mm']:.2f} mm")
    if not args.no_compare:
        tic = time.perf_counter()
        run = run_offset_free(X0, cmd, start=args.variant, disturbance=Disturbance(), config=config,
                              offset_free=OffsetFreeConfig(estimate=False), rng=np.random.default_rng(args.seed))
        numpy_s = time.perf_counter() - tic
        dX = float(np.max(np.abs(starts - run.period_start_states)))
        dS = max(float(np.max(np.abs(np.asarray(par["applied_slopes"][p]) - run.solutions[p].slopes[:60])))
                 for p in range(len(cmd)))
        dr = float(np.max(np.abs(refs - run.reference_points)))
        summary.update(numpy_wall_s=numpy_s, max_state_difference=dX, max_slope_difference=dS,
                       max_reference_difference=dr)
        print(f"against run_offset_free (NumPy, {numpy_s:.1f} s wall): period-start states within {dX:.2g}, "
              f"slopes within {dS:.2g} rad/s, reference points within {dr:.2g} m")
    if args.out is not None:
        meshcat = make_meshcat()
        poses = plan_poses(plan, traj.t, traj.X, traj.delta)
        replay_trajectory(meshcat, plan.orbit(0).model(), traj, poses=poses, playback_slowdown=args.slowdown,
                          follow_window=plan.steps_per_period)
        title = (f"MPC expert, {args.variant}: hover x{args.before} -> {args.speed:g} m/s forward x{args.forward} "
                 f"-> hover x{args.after} (Drake Diagram)")
        summary["page"] = save_html(meshcat, args.out, title=title)
        print(f"replay: {summary['page']}")
    return summary


if __name__ == "__main__":
    main()
