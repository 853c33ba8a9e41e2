"""The offset-free expert's wind estimator as a Drake system, feeding a conditioned policy's
``condition`` port, and the Diagram that flies a policy on a flight plan with it.

:class:`WindEstimator` holds the estimate ``w_hat`` [m/s] (3) and the last period's start state as
discrete state. At the start of each period ``p > 0`` it corrects ``w_hat`` by
:func:`expert.offset_free.wind_correction` from the start state of period ``p - 1``, the slopes
applied in it (input ``slopes``, the controller's applied slopes, still those of ``p - 1`` at that
instant) and the state now (its end); its output ``condition`` is ``[v_p, w_hat_x, w_hat_y, 0]``
(6): the period's commanded velocity (its orbit's) and the horizontal estimate, the input
``learn.scheduled_policy.PolicyDecider`` builds with ``condition="estimate"``. The output at a period
start already holds that period's correction (computed from the inputs, cached), so the controller
deciding at the same instant sees it, as in :func:`expert.offset_free.fly_scheduled`.

The limit: a Diagram's event times are fixed when it is built (:mod:`fwuav_drake.systems.flight_plan`),
and the orbit the offset-free schedule picks from the estimate changes the period's length
(``f`` falls from 11.76 Hz at hover to 9.6 Hz at 1.0 m/s), so the full loop (the estimate scheduling
the orbit) cannot run in a Diagram of Drake's Python systems (``DoCalcNextUpdateTime`` is not
bound). Here the estimator feeds the condition while the orbits stay those of the plan;
:class:`PlanSchedule` is the NumPy loop's schedule that does the same, so
``fly_scheduled(..., newton=PlanSchedule(plan))`` is this Diagram's NumPy twin.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import (BasicVector, Context, Diagram, DiagramBuilder, EventStatus, LeafSystem, State,
                                       ValueProducer)
from pydrake.systems.primitives import VectorLogSink

from fwuav_drake.integrators import Trajectory
from fwuav_drake.periodic_orbit import orbit_heading
from fwuav_drake.state import STATE_SIZE
from fwuav_drake.systems import FlappingWingPlant, WingDeviationSchedule
from fwuav_drake.systems.flight_plan import FlightPlan, log_plan_steps, simulate_plan
from fwuav_drake.systems.planned_controller import PlannedPolicyController
from fwuav_drake.validation import three_numbers

from .offset_free import OffsetFreeConfig, wind_correction

__all__ = ["WindEstimator", "PlanSchedule", "PlannedFlight", "build_planned_flight", "simulate_planned_flight"]


class WindEstimator(LeafSystem):
    """The wind estimator of the offset-free expert (module docstring).

    Args:
        plan: the flight plan (each period's orbit: its still-air model predicts, its ``PV`` weighs).
        initial_estimate: ``w_hat`` at ``t = 0`` [m/s] (3,).
        estimate: False: hold the initial estimate (the output is then the plan's command and a
            fixed wind, the condition of a command step in still air).
        offset_free: the estimator's ``gain`` and ``wind_step`` (:class:`~expert.offset_free.OffsetFreeConfig`).

    Ports: inputs ``state`` (18), ``slopes`` (60, applied) [rad/s]; outputs ``condition`` (6)
    ``[v_p, w_hat_x, w_hat_y, 0]`` [m/s] and ``wind_estimate`` (3, discrete state: the estimate after
    the last period-start update).
    """

    def __init__(self, *, plan: FlightPlan, initial_estimate: Any = (0.0, 0.0, 0.0), estimate: bool = True,
                 offset_free: OffsetFreeConfig | None = None) -> None:
        super().__init__()
        if not isinstance(plan, FlightPlan):
            raise TypeError(f"plan must be a FlightPlan, got {type(plan).__name__}")
        self.plan, self.estimate = plan, bool(estimate)
        of = OffsetFreeConfig() if offset_free is None else offset_free
        self.gain, self.wind_step = of.gain, of.wind_step
        w0 = three_numbers(initial_estimate, "initial wind estimate")
        self._still = {b: blk.orbit.model(wind=np.zeros(3)) for b, blk in enumerate(plan.blocks)}
        self.state_input = self.DeclareVectorInputPort("state", STATE_SIZE)
        self.slopes_input = self.DeclareVectorInputPort("slopes", 60)
        self.estimate_index = self.DeclareDiscreteState(w0)
        self.start_index = self.DeclareDiscreteState(STATE_SIZE)
        self.period_index = self.DeclareDiscreteState(np.array([-1.0]))  # the period X_start began
        # One wind correction per period start feeds both the condition and the update.
        self.estimate_cache = self.DeclareCacheEntry(
            "current_estimate", ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros(3)),
                                              calc=lambda context, value: value.set_value(self.current_estimate(context))),
            prerequisites_of_calc={self.all_sources_ticket()})
        self.condition_output = self.DeclareVectorOutputPort("condition", BasicVector(6), self.CalcCondition,
                                                             prerequisites_of_calc={self.estimate_cache.ticket()})
        self.estimate_output = self.DeclareStateOutputPort("wind_estimate", self.estimate_index)
        for b, blk in enumerate(plan.blocks):
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                blk.time_step, blk.start_time, lambda context, state, b=b: self.DoCalcUpdate(context, state, b))
        self.DeclareInitializationPublishEvent(lambda context: plan.check_start("WindEstimator", context.get_time()))

    def current_estimate(self, context: Context) -> np.ndarray:
        """``w_hat`` [m/s] (3,) of the period at the context's time: at a period start not yet updated,
        the stored estimate corrected by the period just ended."""
        w = np.array(context.get_discrete_state(self.estimate_index).get_value())
        where = self.plan.locate(context.get_time())
        last = int(context.get_discrete_state(self.period_index).get_value()[0])
        if not self.estimate or where.step or where.period == 0 or last != where.period - 1:
            return w
        X = np.asarray(self.state_input.Eval(context), dtype=float)
        X_start = np.array(context.get_discrete_state(self.start_index).get_value())
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(X_start))):
            return w
        u = np.asarray(self.slopes_input.Eval(context), dtype=float)
        orbit = self.plan.orbit(last)
        block = self.plan.locate(self.plan.period_start(last)).block
        dw, _ = wind_correction(self._still[block], X_start, u, X, w, orbit.scales,
                                steps_per_period=self.plan.steps_per_period, wind_step=self.wind_step)
        return w + self.gain * dw

    def CalcCondition(self, context: Context, output: BasicVector) -> None:
        w = self.estimate_cache.Eval(context)
        v = np.asarray(self.plan.orbit(self.plan.locate(context.get_time()).period).velocity, dtype=float)
        output.SetFromVector(np.concatenate([v, [w[0], w[1], 0.0]]))

    def DoCalcUpdate(self, context: Context, state: State, block: int) -> EventStatus:
        """At each period start of ``block``: store the corrected estimate and the period's start state."""
        p = self.plan.period_starting(context.get_time(), block)
        if p is None:
            return EventStatus.DidNothing()
        w = self.estimate_cache.Eval(context)
        discrete = state.get_mutable_discrete_state
        discrete(self.estimate_index).SetFromVector(w)
        discrete(self.start_index).SetFromVector(np.asarray(self.state_input.Eval(context), dtype=float))
        discrete(self.period_index).SetFromVector([float(p)])
        return EventStatus.Succeeded()


class PlanSchedule:
    """The NumPy loop's schedule of a fixed plan: ``orbit(...)`` (the :class:`~expert.orbit_schedule.NewtonSchedule`
    call of :func:`~expert.orbit_schedule.commanded_orbit`) returns the plan's orbit of each period in turn,
    whatever the estimate, and its heading (``fly_scheduled(..., newton=PlanSchedule(plan))``)."""

    def __init__(self, plan: FlightPlan) -> None:
        if not isinstance(plan, FlightPlan):
            raise TypeError(f"plan must be a FlightPlan, got {type(plan).__name__}")
        self.plan, self.period = plan, 0

    def orbit(self, velocity: np.ndarray, wind: np.ndarray, heading: float, max_turn: float = np.pi) -> tuple[Any, float]:
        """The plan's orbit of the next period and its heading [rad] (the arguments are not used)."""
        o = self.plan.orbit(self.period)
        self.period += 1
        return o, orbit_heading(o)


@dataclass(frozen=True, eq=False)
class PlannedFlight:
    """A built plan Diagram with a conditioned policy and a wind estimator, and handles to its parts."""

    diagram: Diagram
    plant: Any
    schedule: Any
    controller: PlannedPolicyController
    estimator: WindEstimator
    plan: FlightPlan
    state_logger: VectorLogSink
    deviation_logger: VectorLogSink


def build_planned_flight(*, plan: FlightPlan, policy: Any, initial_estimate: Any = (0.0, 0.0, 0.0),
                         estimate: bool = True, offset_free: OffsetFreeConfig | None = None) -> PlannedFlight:
    """Plant (the plan's orbits, each period in its orbit's wind) -> schedule -> :class:`PlannedPolicyController`
    -> plant, with the :class:`WindEstimator` reading the plant's state and the controller's applied
    slopes and feeding the controller's ``condition``; a per-step state logger. Run it with
    :func:`simulate_planned_flight`. Loggers: the state and the wing deviation, per step."""
    K = plan.steps_per_period
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", FlappingWingPlant(plan=plan, steps_per_period=K, initial_state=plan.orbit(0).X0))
    schedule = builder.AddNamedSystem("schedule", WingDeviationSchedule(plan=plan, steps_per_period=K))
    controller = builder.AddNamedSystem("controller", PlannedPolicyController(plan=plan, policy=policy))
    estimator = builder.AddNamedSystem("estimator", WindEstimator(plan=plan, initial_estimate=initial_estimate,
                                                                  estimate=estimate, offset_free=offset_free))
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(plant.state_output, estimator.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    builder.Connect(controller.slopes_output, estimator.slopes_input)
    builder.Connect(estimator.condition_output, controller.condition_input)
    loggers = log_plan_steps(builder, plant, schedule)
    diagram = builder.Build()
    diagram.set_name("flapping_wing_planned_policy")
    return PlannedFlight(diagram, plant, schedule, controller, estimator, plan, *loggers)


def simulate_planned_flight(flight: PlannedFlight, X0: np.ndarray | None = None, *, periods: int | None = None) -> Trajectory:
    """Run ``flight`` from ``X0`` (18,) (the first orbit's ``X0`` by default) for ``periods`` (default the
    plan's); the trajectory at every step of the plan, with ``parameters``: per period start the
    ``period_start_states`` (P+1, 18), ``reference_points`` (P+1, 3), ``wind_estimates`` (P+1, 3, the
    estimate each decision saw, then the last correction), ``conditions`` and ``applied_slopes`` (P, ...)."""
    plan, c, e = flight.plan, flight.controller, flight.estimator
    refs, conds, slopes, ests = [], [], [], []

    def at_period_end(context: Any) -> None:  # period p's decision is the controller's state
        cc, ec = c.GetMyContextFromRoot(context), e.GetMyContextFromRoot(context)
        refs.append(np.array(cc.get_discrete_state(c.reference_index).get_value()))
        conds.append(np.array(cc.get_discrete_state(c.condition_index).get_value()))
        slopes.append(np.array(cc.get_discrete_state(c.slopes_index).get_value()))
        ests.append(np.array(ec.get_discrete_state(e.estimate_index).get_value()))

    P, context, t, X, D = simulate_plan(flight.diagram, flight.plant, plan, X0, periods, state_logger=flight.state_logger,
                                        deviation_logger=flight.deviation_logger, at_period_end=at_period_end)
    ests.append(e.current_estimate(e.GetMyContextFromRoot(context)))  # the correction by the last period
    end = plan.orbit(P - 1)
    refs.append(refs[-1] + np.asarray(end.velocity) * end.period)
    starts = X[np.searchsorted(t, [plan.period_start(p) for p in range(P + 1)])]
    params = {"engine": "drake-diagram", "periods": P, "steps_per_period": plan.steps_per_period,
              "period_start_states": starts.tolist(), "reference_points": np.array(refs).tolist(),
              "wind_estimates": np.array(ests).tolist(), "conditions": np.array(conds).tolist(),
              "applied_slopes": np.array(slopes).tolist()}
    return Trajectory(t=t, X=X, variant=plan.orbit(0).variant, parameters=params, delta=D)
