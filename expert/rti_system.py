"""The MPC expert in real-time mode as a Drake system: :class:`RTIExpertController`.

It is a :class:`fwuav_drake.systems.PeriodicPolicyController` (the learned controllers' system:
the same ports, the decision as an unrestricted periodic update gated to the first step of each
period, the same measurement noise) whose decision is the real-time iteration
(:mod:`expert.mpc_rti`) instead of a policy call:

* the first period: a full, converged solve (:meth:`expert.mpc.MPCProblem.solve`, retries seeded
  from ``(seed, 0)``), as :func:`expert.mpc.run_mpc` does in mode ``"rti"``;
* every later period: the feedback phase from the measured state with the preparation made at
  the period before;
* then, in the same update, the preparation for the next period (prediction, shift,
  linearisation, condensing) from the measured state and the slopes just decided.

The constructor warms the iteration up (:meth:`expert.mpc_rti.RealTimeIteration.warm_up`: the
first preparation of a process loads compiled code and libraries for seconds), so the periods
after the first take their usual time. Everything the iteration carries lives in the context: the preparation as abstract state
(:class:`expert.mpc_rti.RTIPreparation`, None before the first period), and the last decision's
wall times ``[period work, feedback]`` [s] and QP status (1 ok, 0 failed) as discrete state on the
output port ``rti_timing`` (and, for benchmarks, appended to :attr:`RTIExpertController.decisions`). :func:`build_rti_closed_loop` assembles plant, schedule, this
controller and the per-step loggers as :func:`fwuav_drake.systems.build_closed_loop` does, so
:func:`fwuav_drake.systems.simulate_diagram` runs it.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, DiagramBuilder, EventStatus, State, TriggerType
from pydrake.systems.primitives import LogVectorOutput

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_SLOPES, postprocess_slopes
from fwuav_drake.systems import ClosedLoop, FlappingWingPlant, PeriodicPolicyController, WingDeviationSchedule
from fwuav_drake.systems.schedule import step_index
from fwuav_drake.tracking import normalised_error

from .expert_policy import ExpertPolicy
from .mpc import MPCConfig, MPCProblem
from .mpc_rti import RealTimeIteration

__all__ = ["RTIExpertController", "build_rti_closed_loop"]


class _Holder:
    """A mutable box for the preparation in the context's abstract state (Drake copies abstract
    values by Python's ``copy``; the preparation itself is never mutated, only replaced)."""

    def __init__(self, prep: Any = None) -> None:
        self.prep = prep

    def __copy__(self) -> "_Holder":
        return _Holder(self.prep)

    def __deepcopy__(self, memo: dict) -> "_Holder":
        return _Holder(self.prep)


class RTIExpertController(PeriodicPolicyController):
    """The real-time-iteration MPC expert as a periodic controller (module docstring).

    Args:
        orbit: the orbit tracked (reference, scales, period, steps per period); on a moving orbit the
            MPC's window and the recorded ``policy_error`` follow ``orbit.desired_state(k T)``.
        config: MPC settings; the mode is set to ``"rti"``.
        seed: seed of the first period's retries (``numpy.random.default_rng((seed, 0))``).
        steps_per_period: the plant's steps per period (default the orbit's); the MPC's own
            integration grid is ``config.steps_per_period``.
        **options: :class:`fwuav_drake.systems.PeriodicPolicyController` options (``noise``,
            ``noise_scale``, ``rng``); the slopes are already within the bounds and of zero sum.
    """

    def __init__(self, *, orbit: HoverOrbit, config: MPCConfig | None = None, seed: int = 0,
                 steps_per_period: int | None = None, **options: Any) -> None:
        config = replace(config or MPCConfig(), mode="rti")
        # The controller's "policy" (its name in the run's records, the error convention) is the
        # converged expert; the decisions here are the real-time iteration's.
        super().__init__(policy=ExpertPolicy(orbit=orbit, config=replace(config, mode="full"), seed=seed),
                         orbit=orbit, period=orbit.period,
                         steps_per_period=steps_per_period or orbit.steps_per_period, **options)
        self.policy_label = "mpc-expert-rti"
        self.problem = MPCProblem(orbit, config)
        self.rti = RealTimeIteration(self.problem)
        self.rti.warm_up()  # here, not in the first period (module docstring)
        self.seed = int(seed)
        self.preparation_index = self.DeclareAbstractState(AbstractValue.Make(_Holder()))
        self.timing_index = self.DeclareDiscreteState(3)
        self.timing_output = self.DeclareStateOutputPort("rti_timing", self.timing_index)
        #: ``(period, work_s, feedback_s, ok)`` of every decision made by this system (a diagnostic
        #: record for benchmarks, across contexts; the context's own copy is ``rti_timing``).
        self.decisions: list[tuple[int, float, float, bool]] = []

    def preparation(self, context: Context):
        """The preparation in ``context`` for the next decision (None before the first)."""
        return context.get_abstract_state(self.preparation_index).get_value().prep

    def DoCalcPolicyDecision(self, context: Context, state: State) -> EventStatus:
        """At the first step of each period: feedback (or the first full solve), then prepare."""
        k = step_index(context.get_time(), self.time_step)
        if k % self.steps_per_period:
            return EventStatus.DidNothing()
        p = self.problem
        period = k // self.steps_per_period
        t = context.get_time()
        X = np.asarray(self.state_input.Eval(context), dtype=float)
        discrete = state.get_mutable_discrete_state
        if not np.all(np.isfinite(X)):  # diverged: no decision, NaN propagates as in the base class
            for index in (self.slopes_index, self.raw_slopes_index):
                discrete(index).SetFromVector(np.full(N_SLOPES, np.nan))
            discrete(self.policy_error_index).SetFromVector(np.full(12, np.nan))
            return EventStatus.Succeeded()
        X = self.measured_state(X, period)
        prep = self.preparation(context)
        if prep is None:
            sol = p.solve(X, rng=np.random.default_rng([self.seed, period]), t0=t, first_period=True)
            if not sol.accepted:
                raise RuntimeError(f"the RTI expert's first solve failed at t = {t:.6g} s ({sol.status})")
            slopes, v, ok, feedback_s = sol.slopes, p.initial_guess(X, sol.slopes, sol.nodes, sol.integrals), 1.0, sol.solve_s
            work_s = sol.solve_s
        else:
            step = self.rti.feedback(prep, X)
            slopes, v, ok, feedback_s = step.slopes, step.v, float(step.ok), step.feedback_s
            work_s = prep.prepare_s + step.feedback_s
        raw = slopes[:N_SLOPES]
        applied = postprocess_slopes(raw, bound=self.slope_bound, zero_sum_projection=self.zero_sum_projection,
                                     clip=self.clip_slopes)
        nxt = self.rti.prepare_next(v, X, applied, t, prep)
        state.get_mutable_abstract_state(self.preparation_index).set_value(_Holder(nxt))
        discrete(self.policy_error_index).SetFromVector(normalised_error(X, self.reference_at(period), self.scales))
        discrete(self.raw_slopes_index).SetFromVector(raw)
        discrete(self.slopes_index).SetFromVector(applied)
        discrete(self.timing_index).SetFromVector([work_s, feedback_s, ok])
        self.decisions.append((period, work_s, feedback_s, bool(ok)))
        return EventStatus.Succeeded()


def build_rti_closed_loop(*, orbit: HoverOrbit, config: MPCConfig | None = None, seed: int = 0,
                          steps_per_period: int | None = None, log: bool = True,
                          **controller_options: Any) -> ClosedLoop:
    """Plant -> :class:`RTIExpertController` -> schedule -> plant on the orbit's nominal model, with
    per-step loggers of the state and the deviation (``log``), as a
    :class:`fwuav_drake.systems.ClosedLoop` (run it with :func:`fwuav_drake.systems.simulate_diagram`)."""
    K = int(steps_per_period or orbit.steps_per_period)
    model = orbit.model()
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", FlappingWingPlant(model, steps_per_period=K, initial_state=orbit.X0))
    schedule = builder.AddNamedSystem("schedule", WingDeviationSchedule(period=model.period, steps_per_period=K))
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    controller = builder.AddNamedSystem("controller", RTIExpertController(
        orbit=orbit, config=config, seed=seed, steps_per_period=K, **controller_options))
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    loggers = [None, None]  # the per-step state and deviation loggers simulate_diagram reads
    for i, (port, name) in enumerate(((plant.state_output, "state_logger"),
                                      (schedule.wing_deviation_output, "deviation_logger")) if log else ()):
        loggers[i] = LogVectorOutput(port, builder, publish_triggers={TriggerType.kPerStep})
        loggers[i].set_name(name)
    diagram = builder.Build()
    diagram.set_name("flapping_wing_rti_closed_loop")
    return ClosedLoop(diagram, plant, schedule, controller, None, *loggers, None, orbit, None)
