"""A command step in a Drake Diagram flown by a learned conditioned policy: hover, then 0.5 m/s forward,
then hover (the committed envelope DAgger by default), against the same run by the NumPy loop.

The Diagram (``expert.wind_estimator_system.build_planned_flight``): the plant and the deviation
schedule fly a ``FlightPlan`` (each period its orbit's wing kinematics and length, picked by the
offset-free expert's scheduling from the commands, ``expert.command_system.commanded_flight_plan``),
the ``PlannedPolicyController`` decides once per period from the error to the period's orbit (its
reference point advancing at the command) and the condition on its input port, which a
``WindEstimator`` feeds: ``[v_p, w_hat]``, the command of the period and the wind estimate (held at
zero here, ``estimate=False``: still air). With ``--estimate`` the estimator runs (discrete state,
corrected once per period) while the orbits stay the plan's: the full offset-free loop would change
the orbit, and with it the period's length, from the estimate, which a Diagram's event times fixed
at build time cannot follow.

Unless ``--no-compare``: the same run by ``expert.offset_free.fly_scheduled`` with the policy's
decider (``learn.scheduled_policy.PolicyDecider``, ``condition="estimate"``) and the plan's orbits
(``PlanSchedule``); the two agree to round-off. ``--out`` writes a Meshcat replay (localhost) whose
camera follows the insect.

Run:  python examples/conditioned_command_step_in_drake.py [--policy PATH.pt] [--speed 0.5]
      [--before 3] [--forward 3] [--after 4] [--estimate] [--no-compare] [--out step.html]
"""
from __future__ import annotations

import argparse
import runpy
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from expert.command_system import commanded_flight_plan
from expert.offset_free import OffsetFreeConfig, fly_scheduled
from expert.wind_estimator_system import PlanSchedule, build_planned_flight, simulate_planned_flight
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.systems.flight_plan import plan_poses
from learn.checkpoints import load_policy
from learn.scheduled_policy import PolicyDecider

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_POLICY = ROOT / "data" / "policies" / "consistent" / "envelope" / "train-dagger" / "policy.pt"


#: The expert example's command step (one home of the schedule of commands).
command_step = runpy.run_path(str(Path(__file__).with_name("command_step_in_drake.py")))["command_step"]


def numpy_twin(policy: Any, plan: Any, cmd: np.ndarray, X0: np.ndarray, *, estimate: bool) -> Any:
    """The Diagram's run by the NumPy loop: the plan's orbits, the estimator on or off."""
    return fly_scheduled(X0, cmd, start=plan.orbit(0).variant, disturbance=Disturbance(),
                         decider=PolicyDecider(policy, condition="estimate"), offset_free=OffsetFreeConfig(estimate=estimate),
                         rng=np.random.default_rng(0), newton=PlanSchedule(plan))


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", type=Path, default=DEFAULT_POLICY, help="a conditioned policy checkpoint")
    ap.add_argument("--speed", type=float, default=0.5, help="forward command [m/s] (within the shipped family)")
    ap.add_argument("--before", type=int, default=3)
    ap.add_argument("--forward", type=int, default=3)
    ap.add_argument("--after", type=int, default=4)
    ap.add_argument("--estimate", action="store_true", help="run the wind estimator (the orbits stay the plan's)")
    ap.add_argument("--no-compare", action="store_true")
    ap.add_argument("--slowdown", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=None, help="write the Meshcat replay page here")
    args = ap.parse_args(argv)
    if min(args.before, args.after) < 0 or args.forward < 1:
        ap.exit(2, f"error: --before and --after must be >= 0 and --forward >= 1 periods, got {args.before}, "
                   f"{args.after} and {args.forward}\n")
    if not (np.isfinite(args.speed) and args.speed > 0):
        ap.exit(2, f"error: --speed must be a positive speed [m/s], got {args.speed}\n")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    cmd = command_step(args.before, args.forward, args.after, args.speed)
    try:
        policy = load_policy(args.policy)
        if getattr(policy, "condition_size", 0) == 0:
            raise ValueError(f"{args.policy} is not a conditioned policy (it takes no flight condition)")
        plan, _ = commanded_flight_plan(policy.variant, cmd)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    X0 = plan.orbit(0).X0
    flight = build_planned_flight(plan=plan, policy=policy, estimate=args.estimate)
    tic = time.perf_counter()
    traj = simulate_planned_flight(flight, X0)
    wall = time.perf_counter() - tic
    par = traj.parameters
    starts, refs = np.asarray(par["period_start_states"]), np.asarray(par["reference_points"])
    pos = np.linalg.norm(starts[:, 0:3] - refs, axis=1)
    print(f"{policy.name}: hover x{args.before}, {args.speed:g} m/s forward x{args.forward}, hover x{args.after} "
          f"in a Drake Diagram ({wall:.1f} s wall)")
    print(" period  command [m/s]  f [Hz]  pos. error [mm]  condition [v, w_hat] [m/s]")
    for p in range(len(cmd)):
        print(f"{p:7d}  {cmd[p, 0]:13.2f}  {plan.orbit(p).frequency:6.2f}  {1e3 * pos[p]:15.2f}  "
              f"{np.round(par['conditions'][p], 4).tolist()}")
    print(f"    end  {'':13s}  {'':6s}  {1e3 * pos[-1]:15.2f}")
    summary: dict[str, Any] = {"wall_s": wall, "max_position_error_mm": float(1e3 * pos.max()),
                               "final_position_error_mm": float(1e3 * pos[-1]), "trajectory": traj, "flight": flight}
    if not args.no_compare:
        run = numpy_twin(policy, plan, cmd, X0, estimate=args.estimate)
        summary.update(max_state_difference=float(np.max(np.abs(starts - run.period_start_states))),
                       max_reference_difference=float(np.max(np.abs(refs - run.reference_points))),
                       max_estimate_difference=float(np.max(np.abs(np.asarray(par["wind_estimates"]) - run.wind_estimates))),
                       numpy_diverged=run.diverged)
        print(f"against fly_scheduled (NumPy): period-start states within {summary['max_state_difference']:.2g}, "
              f"reference points within {summary['max_reference_difference']:.2g} m, estimates within "
              f"{summary['max_estimate_difference']:.2g} m/s")
    if args.out is not None:
        from fwuav_drake.visualization import make_meshcat, replay_trajectory, save_html

        meshcat = make_meshcat()
        replay_trajectory(meshcat, plan.orbit(0).model(), traj, poses=plan_poses(plan, traj.t, traj.X, traj.delta),
                          playback_slowdown=args.slowdown, follow_window=plan.steps_per_period)
        summary["page"] = save_html(meshcat, args.out, title=f"{policy.name}: command step (Drake Diagram)")
        print(f"replay: {summary['page']}")
    return summary


if __name__ == "__main__":
    main()
