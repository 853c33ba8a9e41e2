"""Fly a learned policy through a 1-cosine gust in the closed-loop Drake Diagram, with a Meshcat replay.

The plant (``FlappingWingPlant``) meets a gust: its air velocity is
``v(t) = peak (1 - cos(2 pi (t - start)/duration)) / 2`` on ``[start, start + duration]`` and zero
outside (``fwuav_drake.disturbances.OneCosineGust``; inertial axes x forward, y right, z down),
while the policy controller (``PeriodicPolicyController``, one decision per period as a periodic
discrete update) and the orbit it tracks stay nominal: the Diagram is
``build_closed_loop(orbit=..., policy=..., disturbance=Disturbance(gusts=(gust,)))``.
The run starts on the orbit (``X0``); per period the weighted error ``||X - X_d||_W`` against the
orbit at the same phase is printed (at the period start and its largest value within the period),
with the largest air speed the plant meets in that period. The run is recorded in Meshcat (bound to
localhost) and written as a standalone HTML page that names the run (policy, variant, gust,
periods). The Diagram's period errors equal the batched evaluator's
(``learn.evaluation.simulate_closed_loop(..., disturbance=...)``) to round-off
(``tests/test_gust_example.py``).

``--policy`` is a checkpoint (default the best committed one, COIL of the smooth-expert recipe);
it is flown on the shipped orbit it was trained on. An error-integral checkpoint
(``format_version`` 2, ``docs/learning.md``) works too: its integral ``z`` is discrete state of
the controller, and its last value is printed.

The default gust (lateral, 0.05 m/s peak, from 0.1 s for 0.25 s: periods 1-4) is one the shipped
COIL survives: its error reaches 1.4 at the start of period 3 (1.7 within period 2) and it is back
on the orbit (below 1e-6) by period 9. Measured with the same gust window (0.1 s, 0.25 s), 30
periods: a stronger *lateral* (y) gust raises the peak error about in proportion (0.2 m/s: 5.4; 0.3
m/s: 8.2, still back on the orbit by period 11), and 0.5 m/s makes it diverge (error 1e3 at period
30). The policy is far less tolerant along the other axes: a *forward* (x) gust of 0.03 m/s is
survived (peak 1.7), one of 0.04 m/s diverges (error 1e3 at period 22), and so does a *vertical*
(z) gust of 0.1 m/s (0.05 m/s is survived), as a steady forward wind of 0.05 m/s does
(``docs/learning.md``, "Robustness"). The robust policy
(``--policy data/policies/consistent/robust/train-dagger/policy.pt``, DAgger on randomised windy
plants) survives a forward gust of 0.1 m/s (``--gust-peak 0.1,0,0``: error peak 5.5, back at its
nominal error 0.0082 by period 8) and of 0.2 m/s, a lateral one of 0.5 m/s and a vertical one of
0.1 m/s (30 periods). The Diagram has no divergence threshold: a
diverging run flies on (the errors print past 1e3, the evaluator's divergence mark) and the camera
frames the whole flight, so the insect ends up small in the view.

Run:  python examples/gust_in_drake.py [--policy P.pt] [--gust-peak 0,0.05,0] [--gust-start 0.1]
      [--gust-duration 0.25] [--periods 12] [--slowdown 10] [--out gust_replay.html]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fwuav_drake.disturbances import Disturbance, OneCosineGust
from fwuav_drake.orbit import shipped_orbit_name
from fwuav_drake.systems import build_closed_loop, simulate_with_replay
from fwuav_drake.visualization import make_meshcat
from learn.checkpoints import load_policy_on_its_orbit, recommended_policy

#: The recommended committed COIL of the consistent variant (data/policies/recommended.json).
DEFAULT_POLICY = recommended_policy("consistent", "coil")


def parse_peak(text: str) -> tuple[float, float, float]:
    """``"VX,VY,VZ"`` [m/s] -> a 3-tuple; ``ValueError`` (one line) otherwise."""
    try:
        peak = tuple(float(v) for v in text.split(","))
    except ValueError:
        peak = ()
    if len(peak) != 3:
        raise ValueError(f"--gust-peak must be three numbers VX,VY,VZ [m/s], got {text!r}")
    return peak  # finiteness is OneCosineGust's check


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy checkpoint (.pt)")
    parser.add_argument("--gust-peak", default="0,0.05,0", help="peak air velocity VX,VY,VZ [m/s] (x forward, y right, z down)")
    parser.add_argument("--gust-start", type=float, default=0.1, help="gust start [s] (t = 0: the run's start)")
    parser.add_argument("--gust-duration", type=float, default=0.25, help="gust duration [s]")
    parser.add_argument("--periods", type=int, default=12)
    parser.add_argument("--slowdown", type=float, default=10.0, help="replay this many times slower than real time")
    parser.add_argument("--out", default="gust_replay.html")
    args = parser.parse_args(argv)

    try:  # every input checked before any work: one line each
        if args.periods < 1:
            raise ValueError(f"--periods must be a positive integer, got {args.periods}")
        if not (np.isfinite(args.slowdown) and args.slowdown > 0):
            raise ValueError(f"--slowdown must be positive, got {args.slowdown}")
        gust = OneCosineGust(start=args.gust_start, duration=args.gust_duration, peak=parse_peak(args.gust_peak))
        policy, orbit = load_policy_on_its_orbit(args.policy)
    except (ValueError, FileNotFoundError) as err:
        sys.exit(f"{parser.prog}: error: {err}")  # no traceback
    disturbance = Disturbance(gusts=(gust,))
    integral = policy.controller_state  # a stateful policy's state (lab's error integral), None: state feedback
    print(f"loaded {policy!r} ({orbit.variant} model) on the shipped orbit {shipped_orbit_name(orbit.fingerprint())!r}: "
          f"{policy.network.n_parameters} parameters, "
          + ("state feedback" if integral is None else f"controller state {integral.kind} {integral.to_dict()}"))

    meshcat = make_meshcat()  # localhost only; watch live at meshcat.web_url()
    closed_loop = build_closed_loop(orbit=orbit, policy=policy, disturbance=disturbance, meshcat=meshcat,
                                    visualizer_options={"playback_slowdown": args.slowdown})
    name = "/".join(Path(args.policy).resolve().parts[-4:])  # e.g. consistent/smooth-expert/train-coil/policy.pt
    title = f"{policy.algorithm} policy {name}, {orbit.variant} model, {disturbance.describe()}, {args.periods} periods"
    trajectory, page = simulate_with_replay(closed_loop, periods=args.periods, out=args.out, title=title)
    at_start, largest = closed_loop.period_errors(trajectory)

    K, T = closed_loop.steps_per_period, closed_loop.model.period
    air = np.linalg.norm(closed_loop.model.wind_velocity(trajectory.t), axis=1)
    print(f"plant: {disturbance.describe()}; period T = {T * 1e3:.2f} ms (controller and orbit nominal)")
    print("period  t [s]   air speed [m/s]   ||X - X_d||_W at the start (largest in the period)")
    for p in range(args.periods + 1):
        window = air[p * K:min((p + 1) * K, args.periods * K) + 1]
        print(f"{p:6d}  {p * T:5.3f}   {np.max(window):15.4f}   {at_start[p]:.6e} ({largest[p]:.6e})")
    if integral is not None:
        z = trajectory.parameters["policy_states"][-1]
        print(f"error integral z at the last decision: [{', '.join(f'{v:.4g}' for v in z)}]")
    print(f"wrote the Meshcat replay to {page} ({page.stat().st_size / 1e6:.1f} MB, {args.slowdown:g}x slower than real time)")
    return {"closed_loop": closed_loop, "trajectory": trajectory, "period_errors": at_start, "largest_errors": largest,
            "page": page, "title": title, "disturbance": disturbance}


if __name__ == "__main__":
    main()
