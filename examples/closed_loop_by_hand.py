"""Compose the flapping-wing closed loop by hand from the Drake systems (no builder).

    plant.state --> controller --> slopes --> schedule --> [Delta, slope] --> plant.wing_deviation

This is the pattern to copy when you want your own diagram: swap the policy, add loggers or a
visualiser, or replace the controller by any system that outputs 60 slopes at each period start.

Run:  python examples/closed_loop_by_hand.py [--periods 2] [--steps-per-period 100] [--variant consistent]
"""
from __future__ import annotations

import argparse

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, TriggerType
from pydrake.systems.primitives import LogVectorOutput

from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import ConstantSchedulePolicy
from fwuav_drake.systems import FlappingWingPlant, PeriodicPolicyController, WingDeviationSchedule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=2)
    parser.add_argument("--steps-per-period", type=int, default=100)
    parser.add_argument("--variant", choices=("reference", "consistent"), default="consistent")
    args = parser.parse_args()
    K = args.steps_per_period

    orbit = default_orbit(args.variant)  # the shipped hover orbit of the variant
    model = orbit.model()

    # A policy is any callable (B, 12) normalised errors -> (B, 60) slopes [rad/s]. Here: a fixed
    # schedule that raises the symmetric flapping amplitude in the first half period and lowers it
    # back in the second half (zero sum per channel, so Delta returns to 0 every period).
    slopes = np.zeros((10, 6))
    slopes[:5, 0], slopes[5:, 0] = 0.2, -0.2
    policy = ConstantSchedulePolicy(slopes.reshape(60), name="amplitude-pulse")

    builder = DiagramBuilder()
    plant = builder.AddNamedSystem(
        "plant", FlappingWingPlant(model, steps_per_period=K, initial_state=orbit.X0))
    schedule = builder.AddNamedSystem(
        "schedule", WingDeviationSchedule(period=model.period, steps_per_period=K))
    controller = builder.AddNamedSystem(
        "controller", PeriodicPolicyController(
            policy=policy, reference_state=orbit.X0, scales=orbit.scales, period=orbit.period,
            steps_per_period=K, zero_sum_projection=True, clip_slopes=True))
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    state_log = LogVectorOutput(plant.state_output, builder, publish_triggers={TriggerType.kPerStep})
    deviation_log = LogVectorOutput(schedule.wing_deviation_output, builder, publish_triggers={TriggerType.kPerStep})
    diagram = builder.Build()

    simulator = Simulator(diagram)
    simulator.Initialize()
    # Event times are k * dt exactly; advance to the end of the last period.
    simulator.AdvanceTo(float(args.periods * K) * plant.time_step)

    context = simulator.get_context()
    t, X = state_log.FindLog(context).sample_times(), state_log.FindLog(context).data().T
    delta = deviation_log.FindLog(context).data().T[:, :6]
    print(f"simulated {args.periods} periods ({len(X) - 1} CG4 steps of {plant.time_step * 1e3:.3f} ms)")
    print("max |Delta_1| (symmetric flapping amplitude) [rad]:", float(np.max(np.abs(delta[:, 0]))))
    print("Delta at the period ends [rad]:", np.abs(delta[::K]).max(axis=1).tolist())
    error = orbit.trajectory_error(t, X, steps_per_period=K)  # against the orbit at the same phase, every step
    print("weighted error to the orbit at the period ends:", error[::K].round(4).tolist())
    print("largest weighted error within each period:",
          [round(float(error[p * K:(p + 1) * K + 1].max()), 4) for p in range(args.periods)])


if __name__ == "__main__":
    main()
