"""The command-scheduled MPC expert in a Drake ``Diagram``: :class:`CommandedExpertController` and
:func:`build_commanded_flight` (a command step hover -> 0.5 m/s forward -> hover, say).

The user gives the commanded inertial velocity of every period (a schedule, not an input port: the
orbit a command selects fixes the wing kinematics and the length of its periods, and with them the
event times of plant, schedule and controller, which Drake's Python systems must declare when the
Diagram is built; :mod:`fwuav_drake.systems.flight_plan`). The orbit of each period is picked by the
offset-free expert's own scheduling with the estimate off (:func:`expert.orbit_schedule.commanded_orbit`,
the Newton schedule by default), so the Diagram and :func:`expert.offset_free.run_offset_free` with
``OffsetFreeConfig(estimate=False)`` track the same orbits; the plant flies them through a
:class:`~fwuav_drake.systems.flight_plan.FlightPlan` (per-period models). After the last command
the last one holds.

The controller decides once per period, at its first step, with an unrestricted periodic update
(one per block of the plan, gated to its period starts): the MPC's full solve
(:class:`expert.offset_free.CommandedSolver`) from the measured state in the frame translated to the
reference point ``r`` (the start orbit's phase-0 position, advancing by ``v_p T_p`` per period), warm
started from the last period's solution. Its context holds the warm start, the solver's random
generator (retries) and ``r`` as state; the applied slopes, ``r`` and the decision's record
``[weighted error, solve wall time s, accepted]`` are output ports from discrete state. The real-time
iteration is not used: it linearises about one orbit, and the orbit changes with the command
(``docs/drake_systems.md``, "Moving orbits and command steps").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, EventStatus, LeafSystem, State
from pydrake.systems.primitives import VectorLogSink

from fwuav_drake.integrators import Trajectory
from fwuav_drake.orbit import shipped_orbit, start_orbit_name
from fwuav_drake.state import STATE_SIZE
from fwuav_drake.systems import FlappingWingPlant, WingDeviationSchedule
from fwuav_drake.systems.flight_plan import FlightPlan, log_plan_steps, simulate_plan
from fwuav_drake.tracking import weighted_error_norm

from .mpc import MPCConfig
from .offset_free import CommandedSolver, OffsetFreeConfig, translated_state, validated_commands
from .orbit_schedule import NewtonSchedule, commanded_orbit

__all__ = ["CommandedExpertController", "CommandedFlight", "build_commanded_flight", "commanded_flight_plan",
           "simulate_commanded_flight"]

N_SLOPES = 60


def commanded_flight_plan(start: str, commands: Any, *, offset_free: OffsetFreeConfig | None = None,
                          steps_per_period: int = 100) -> tuple[FlightPlan, tuple[np.ndarray, ...]]:
    """``(plan, model winds)``: the orbit of each commanded period ``commands`` (P, 3) [m/s] by the
    offset-free expert's scheduling with the estimate off, and the wind of each period's MPC model."""
    cmd = validated_commands(commands)
    of = OffsetFreeConfig(estimate=False) if offset_free is None else offset_free
    if of.estimate:
        raise ValueError("a Diagram's periods are fixed when it is built: the command schedule needs "
                         "OffsetFreeConfig(estimate=False) (the wind estimate would change the orbits while flying)")
    newton = NewtonSchedule(start) if of.schedule == "newton" else None
    heading, orbits, winds = 0.0, [], []
    for v in cmd:
        orbit, told, heading = commanded_orbit(start, newton, v, np.zeros(3), np.zeros(3), heading, of)
        orbits.append(orbit)
        winds.append(told)
    return FlightPlan.of(orbits, steps_per_period=steps_per_period), tuple(winds)


class CommandedExpertController(LeafSystem):
    """The command-scheduled MPC expert (module docstring).

    Args:
        plan: the flight plan (the orbit of each period); model_winds: the MPC model's wind of each
            period [m/s] (:func:`commanded_flight_plan`).
        commands: (P, 3) commanded inertial velocities [m/s] (the reference point advances by
            ``v_p T_p`` in period ``p``; the last one holds after the plan).
        start: the shipped orbit or variant the run starts from (its phase-0 position is ``r_0``).
        config: MPC settings (full solves).
        seed: seed of the solver's retry generator ``numpy.random.default_rng(seed)`` (the same
            sequence as :func:`~expert.offset_free.run_offset_free` given that generator).
        offset_free: the scheduling settings (default ``OffsetFreeConfig(estimate=False)``); their
            fallback solve applies here as in ``run_offset_free``.

    Ports: input ``state`` (18); outputs ``slopes`` (60) [rad/s], ``reference_point`` (3) [m] and
    ``decision`` (3): weighted error of the period-start state against the period's orbit (the MPC's
    weights, in the frame of ``r``), the solve's wall time [s] and 1/0 accepted. :attr:`decisions`
    appends ``(period, error, solve_s, accepted)`` of every decision (a diagnostic record).
    """

    def __init__(self, *, plan: FlightPlan, model_winds: Any, commands: Any, start: str,
                 config: MPCConfig | None = None, seed: int = 0, offset_free: OffsetFreeConfig | None = None) -> None:
        super().__init__()
        self.plan = plan
        self.commands = np.asarray(commands, dtype=float)
        if len(self.commands) != plan.periods or len(model_winds) != plan.periods:
            raise ValueError(f"{len(self.commands)} commands and {len(model_winds)} model winds for a plan of "
                             f"{plan.periods} periods")
        self.model_winds = tuple(np.asarray(w, dtype=float) for w in model_winds)
        self.config = MPCConfig() if config is None else config
        if self.config.mode != "full":
            raise ValueError("the command-scheduled expert re-plans on a changing orbit: it needs MPCConfig(mode='full')")
        if self.config.steps_per_period != plan.steps_per_period:
            raise ValueError(f"the MPC's {self.config.steps_per_period} steps per period differ from the plan's "
                             f"{plan.steps_per_period}")
        self.seed = int(seed)
        of = OffsetFreeConfig(estimate=False) if offset_free is None else offset_free
        # problems are built once per orbit (a cache); the fallback solve as run_offset_free's
        self.solver = CommandedSolver(self.config, fallback_solver=of.fallback_solver, fallback_cost=of.fallback_cost)
        r0 = shipped_orbit(start_orbit_name(start)).X0[0:3]
        self.state_input = self.DeclareVectorInputPort("state", STATE_SIZE)
        self.slopes_index = self.DeclareDiscreteState(N_SLOPES)
        self.reference_index = self.DeclareDiscreteState(np.array(r0, dtype=float))
        self.decision_index = self.DeclareDiscreteState(3)
        self.memory_index = self.DeclareAbstractState(AbstractValue.Make(_Memory(None, np.random.default_rng(self.seed))))
        self.slopes_output = self.DeclareStateOutputPort("slopes", self.slopes_index)
        self.reference_output = self.DeclareStateOutputPort("reference_point", self.reference_index)
        self.decision_output = self.DeclareStateOutputPort("decision", self.decision_index)
        for b, blk in enumerate(plan.blocks):
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                blk.time_step, blk.start_time, lambda context, state, b=b: self.DoCalcDecision(context, state, b))
        self.DeclareInitializationPublishEvent(
            lambda context: plan.check_start("CommandedExpertController", context.get_time()))
        self.decisions: list[tuple[int, float, float, bool]] = []

    def command(self, period: int) -> np.ndarray:
        return self.commands[min(int(period), len(self.commands) - 1)]

    def DoCalcDecision(self, context: Context, state: State, block: int) -> EventStatus:
        """At the first step of each period of ``block``: advance ``r``, solve, hold the slopes."""
        p = self.plan.period_starting(context.get_time(), block)
        if p is None:
            return EventStatus.DidNothing()
        r = np.array(context.get_discrete_state(self.reference_index).get_value())
        if p > 0:  # the reference point of this period: the last one's advanced at its command
            r = r + self.command(p - 1) * self.plan.orbit(p - 1).period
        X = np.asarray(self.state_input.Eval(context), dtype=float)
        discrete = state.get_mutable_discrete_state
        discrete(self.reference_index).SetFromVector(r)
        if not np.all(np.isfinite(X)):  # diverged: no decision, NaN propagates
            discrete(self.slopes_index).SetFromVector(np.full(N_SLOPES, np.nan))
            discrete(self.decision_index).SetFromVector([np.nan, 0.0, 0.0])
            return EventStatus.Succeeded()
        orbit = self.plan.orbit(p)
        key, problem = self.solver.problem(orbit, self.model_winds[min(p, len(self.model_winds) - 1)])
        memory = context.get_abstract_state(self.memory_index).get_value()
        rng = _copied(memory.rng)  # the context's generator is not mutated (a re-run draws the same)
        Xr = translated_state(X, r)
        error = float(weighted_error_norm(Xr, orbit.X0, weights=problem.weights))
        sol, carried = self.solver.solve(key, Xr, rng=rng, first_period=p == 0, memory=memory.carried)
        state.get_mutable_abstract_state(self.memory_index).set_value(_Memory(carried, rng))
        discrete(self.slopes_index).SetFromVector(sol.slopes[:N_SLOPES])
        discrete(self.decision_index).SetFromVector([error, sol.solve_s, float(sol.accepted)])
        self.decisions.append((p, error, float(sol.solve_s), bool(sol.accepted)))
        return EventStatus.Succeeded()


@dataclass(frozen=True)
class _Memory:
    """What a decision hands the next: the solver's warm start and the retry generator."""

    carried: tuple | None
    rng: np.random.Generator


def _copied(rng: np.random.Generator) -> np.random.Generator:
    out = np.random.default_rng()
    out.bit_generator.state = rng.bit_generator.state
    return out


@dataclass(frozen=True, eq=False)
class CommandedFlight:
    """A built command-scheduled Diagram and handles to its parts."""

    diagram: Diagram
    plant: Any
    schedule: Any
    controller: CommandedExpertController
    plan: FlightPlan
    state_logger: VectorLogSink
    deviation_logger: VectorLogSink


def build_commanded_flight(*, start: str, commands: Any, config: MPCConfig | None = None, seed: int = 0,
                           offset_free: OffsetFreeConfig | None = None) -> CommandedFlight:
    """Plant (per-period orbits) -> schedule -> :class:`CommandedExpertController` -> plant for the
    command schedule ``commands`` (P, 3) [m/s] from the shipped orbit or variant ``start``, with
    per-step loggers of the state and the deviation; run it with :func:`simulate_commanded_flight`."""
    config = MPCConfig() if config is None else config
    plan, winds = commanded_flight_plan(start, commands, offset_free=offset_free, steps_per_period=config.steps_per_period)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", FlappingWingPlant(plan=plan, steps_per_period=plan.steps_per_period,
                                                              initial_state=plan.orbit(0).X0))
    schedule = builder.AddNamedSystem("schedule", WingDeviationSchedule(plan=plan, steps_per_period=plan.steps_per_period))
    controller = builder.AddNamedSystem("controller", CommandedExpertController(
        plan=plan, model_winds=winds, commands=commands, start=start, config=config, seed=seed,
        offset_free=offset_free))
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    loggers = log_plan_steps(builder, plant, schedule)
    diagram = builder.Build()
    diagram.set_name("flapping_wing_command_step")
    return CommandedFlight(diagram, plant, schedule, controller, plan, *loggers)


def simulate_commanded_flight(flight: CommandedFlight, X0: np.ndarray | None = None, *,
                              periods: int | None = None) -> Trajectory:
    """Run ``flight`` from ``X0`` (18,) (the start orbit's ``X0`` by default) at ``t = 0`` for ``periods``
    (default: the commands') and return the trajectory at every step of the plan (``t`` (N,), ``X``
    (N, 18), ``delta`` (N, 6)); ``parameters`` records the per-period ``reference_points`` (P+1, 3),
    ``errors``, ``solve_s``, ``accepted`` and ``applied_slopes`` (P, 60). The other blocks' events
    (Drake's periodic events never end) are simulator steps too; the loggers' samples there are dropped."""
    plan, c = flight.plan, flight.controller
    refs, records, slopes = [], [], []

    def at_period_end(context: Any) -> None:  # period p's decision is the controller's state
        cc = c.GetMyContextFromRoot(context)
        refs.append(np.array(cc.get_discrete_state(c.reference_index).get_value()))
        records.append(np.array(cc.get_discrete_state(c.decision_index).get_value()))
        slopes.append(np.array(cc.get_discrete_state(c.slopes_index).get_value()))

    P, _, t, X, D = simulate_plan(flight.diagram, flight.plant, plan, X0, periods, state_logger=flight.state_logger,
                                  deviation_logger=flight.deviation_logger, at_period_end=at_period_end)
    refs.append(refs[-1] + c.command(P - 1) * plan.orbit(P - 1).period)
    rec = np.array(records)
    params = {"engine": "drake-diagram", "method": "cg4", "periods": P, "steps_per_period": plan.steps_per_period,
              "policy": "mpc-expert-commanded", "commands": c.commands.tolist(),
              "reference_points": np.array(refs).tolist(), "errors": rec[:, 0].tolist(),
              "solve_s": rec[:, 1].tolist(), "accepted": (rec[:, 2] > 0).tolist(),
              "applied_slopes": np.array(slopes).tolist()}
    return Trajectory(t=t, X=X, variant=plan.orbit(0).variant, parameters=params, delta=D)
