"""Builders for the usual diagrams: plant + deviation schedule + (policy controller | open-loop
slopes), with loggers and an optional Meshcat visualiser; :func:`simulate_diagram`, which runs one for
N periods and returns the physics core's :class:`~fwuav_drake.integrators.Trajectory`; and
:func:`simulate_with_replay`, the same run recorded into a standalone Meshcat page."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, TriggerType
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink

from ..disturbances import Disturbance
from ..integrators import Trajectory
from ..model import FlappingWingModel
from ..slope_policies import SlopePolicy, load_slope_policy
from ..state import validate_state
from .conditioned_controller import ConditionedPolicyController, condition_size
from .controller import PeriodicPolicyController, check_policy_belongs
from .plant import FlappingWingPlant
from .schedule import SlopeSequenceSource, WingDeviationSchedule

__all__ = ["ClosedLoop", "build_closed_loop", "simulate_diagram", "simulate_with_replay", "default_steps_per_event"]


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """A built diagram and handles to its parts (None where absent).

    Attributes:
        diagram: the Drake ``Diagram``.
        plant, schedule: the plant and its wing-deviation schedule.
        controller: the policy controller (closed loop), or None.
        slope_source: the open-loop slope source, or None.
        state_logger, deviation_logger: per-event loggers of the plant state (18) and of the
            schedule's ``[Delta, slope]`` (12); with several steps per event of the plant's
            ``step_states`` and ``step_deviations`` (every step's state and deviation); or None.
        visualizer: the Meshcat visualiser, or None.
        orbit: the orbit tracked (None for an orbit-less open loop).
        disturbance: how the plant differs from the nominal model (``fwuav_drake.disturbances``),
            or None; the controller and the orbit stay nominal.
    """

    diagram: Diagram
    plant: FlappingWingPlant
    schedule: WingDeviationSchedule
    controller: PeriodicPolicyController | None = None
    slope_source: SlopeSequenceSource | None = None
    state_logger: VectorLogSink | None = None
    deviation_logger: VectorLogSink | None = None
    visualizer: Any = None
    orbit: Any = None
    disturbance: Disturbance | None = None
    #: The Simulator of :func:`simulate_diagram`, made on its first run and reset to the diagram's
    #: default context for each further run (building one costs about 2 ms: ~0.2 ms per period of
    #: a 10-period run).
    _simulator: dict = field(default_factory=dict, repr=False)

    @property
    def model(self) -> FlappingWingModel:
        return self.plant.model

    @property
    def steps_per_period(self) -> int:
        return self.plant.steps_per_period

    def weighted_errors(self, trajectory: Trajectory) -> np.ndarray:
        """``||X - X_d||_W`` (N,) at every sample of a run of this diagram from ``t = 0``, against
        the orbit at the same phase of the *plant's* stroke (step ``i`` of a period is compared with
        the orbit's step ``i``, also when a disturbance changes the wing-beat frequency)."""
        if self.orbit is None:
            raise ValueError("an orbit-less closed loop has no orbit to measure the error against")
        phase_times = np.asarray(trajectory.t, dtype=float) * (self.orbit.period / self.model.period)
        return self.orbit.trajectory_error(phase_times, trajectory.X, steps_per_period=self.steps_per_period)

    def period_errors(self, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        """``(at_start, largest)`` (P+1,) each, of a run of P periods recorded at every step:
        :meth:`weighted_errors` at each period start ``k = 0..P`` and its largest value over the
        period from there, start and end included (the last entry: the final sample's)."""
        errors = self.weighted_errors(trajectory)
        K = self.steps_per_period
        P, rest = divmod(len(errors) - 1, K)
        if rest or P < 1:
            raise ValueError(f"period_errors needs a run recorded at every step ({len(errors)} samples "
                             f"is not P x {K} + 1)")
        at_start = errors[::K]
        largest = np.array([np.max(errors[k * K:min((k + 1) * K, P * K) + 1]) for k in range(P + 1)])
        return at_start, largest


def build_closed_loop(
    *,
    orbit: Any = None,
    model: FlappingWingModel | None = None,
    policy: SlopePolicy | str | None = "zero",
    open_loop_slopes: np.ndarray | None = None,
    steps_per_period: int | None = None,
    variant: str | None = None,
    abdomen: str | None = None,
    wind: Any = None,
    disturbance: Disturbance | None = None,
    delta0: np.ndarray | None = None,
    meshcat: Any = None,
    visualizer_options: dict[str, Any] | None = None,
    log: bool = True,
    steps_per_event: int | None = None,
    **controller_options: Any,
) -> ClosedLoop:
    """Build plant -> (controller | open-loop slopes) -> schedule -> plant.

    Args:
        orbit: the orbit tracked (reference state, scales, model: a hover or any moving orbit of a family,
            whose desired state the controller follows, docs/drake_systems.md "Moving orbits"); needed for a policy.
        model: the plant's nominal model; by default the orbit's (with ``variant``/``abdomen``/``wind``
            overrides).
        disturbance: a :class:`~fwuav_drake.disturbances.Disturbance` applied to the plant only
            (``disturbance.plant_model(model)``: wind, gusts, turbulence, parameter errors); the
            controller and the orbit stay nominal. With a wing-beat frequency error the controller
            decides once per *actual* stroke (its update period is the plant's), and its slope
            bound stays ``0.5 f`` of the orbit, as in the batched evaluator
            (``docs/evaluation.md``, "Frequency error").
        policy: a policy callable, a spec for :func:`fwuav_drake.slope_policies.load_slope_policy`
            (``"zero"``, a ``.pt``/``.npy``/``.json`` path), or None with ``open_loop_slopes``.
        open_loop_slopes: (P, 60) [rad/s] per-period slopes instead of a controller.
        steps_per_period: plant steps per period (default the orbit's, else 100).
        delta0: the schedule's deviation at ``t = 0`` [rad] (6,).
        meshcat: a ``pydrake.geometry.Meshcat`` to draw into (adds a ``FlappingWingVisualizer``).
        visualizer_options: keyword arguments of the visualiser.
        log: add per-step loggers of the state and the deviation.
        steps_per_event: CG4 steps per Drake event of plant, schedule and controller: 1 (one event
            per step), ``K / 10`` (one per control segment) or ``K`` (one per period: the plant runs
            the period's steps in one call of the compiled kernel). The loggers then record once
            per event (the plant's ``step_states`` and ``step_deviations``) and
            :func:`simulate_diagram` returns the same per-step trajectory, bit for bit. Default
            (None): ``K`` (the fastest), or 1 when a Meshcat visualiser is added (it draws the
            plant's poses, which move only at events). See ``docs/drake_systems.md``, "Cost of Drake".
        **controller_options: passed to :class:`PeriodicPolicyController` (``zero_sum_projection``,
            ``clip_slopes``, ``slope_bound``, ``noise``, ``noise_scale``, ``rng``).

    A policy that takes a condition (``condition_size``, e.g. a conditioned learned policy) gets a
    :class:`~fwuav_drake.systems.conditioned_controller.ConditionedPolicyController`, whose
    ``condition`` port is the diagram's input port ``condition`` (fix it in the diagram's context, or
    wire a source to the controller's port in a diagram of your own).
    """
    if open_loop_slopes is not None and policy not in (None, "zero"):
        raise ValueError("give either a policy or open_loop_slopes, not both")
    if open_loop_slopes is not None:
        policy = None
    if open_loop_slopes is None and policy is None:
        raise ValueError("give a policy (e.g. 'zero') or open_loop_slopes")
    if controller_options and policy is None:
        raise ValueError(f"controller options {sorted(controller_options)} need a policy")
    if model is None:
        if orbit is None:
            raise ValueError("give an orbit or a model")
        model = orbit.model(variant=variant, abdomen=abdomen, wind=wind)
    elif variant is not None or abdomen is not None or wind is not None:
        raise ValueError("variant/abdomen/wind override the orbit's model; with an explicit model set them there")
    if policy is not None and orbit is None:
        raise ValueError("a policy controller needs the orbit (its phase-0 state and scales)")
    K = int(steps_per_period or (orbit.steps_per_period if orbit is not None else 100))
    if steps_per_event is None:
        steps_per_event = default_steps_per_event(K, visualised=meshcat is not None)
    if orbit is not None and abs(orbit.period - model.period) > 1e-15 * orbit.period:
        raise ValueError(f"model period {model.period} s differs from the orbit's {orbit.period} s "
                         "(a wing-beat frequency error is a disturbance: give disturbance=)")
    if disturbance is not None:
        if not isinstance(disturbance, Disturbance):
            raise TypeError(f"disturbance must be a fwuav_drake.disturbances.Disturbance, got {type(disturbance).__name__}")
        model = disturbance.plant_model(model)

    builder = DiagramBuilder()
    plant = builder.AddNamedSystem(
        "plant", FlappingWingPlant(model, steps_per_period=K, initial_state=None if orbit is None else orbit.X0,
                                   steps_per_event=steps_per_event))
    schedule = builder.AddNamedSystem(
        "schedule", WingDeviationSchedule(period=model.period, steps_per_period=K, delta0=delta0,
                                          steps_per_event=steps_per_event))
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    controller = source = None
    if policy is not None:
        pol = load_slope_policy(policy) if isinstance(policy, str) else policy
        check_policy_belongs(pol, variant=model.variant, orbit=orbit)  # learned policies record variant and orbit
        conditioned = condition_size(pol) > 0  # a policy that takes a condition gets its input port
        controller = builder.AddNamedSystem(
            "controller", (ConditionedPolicyController if conditioned else PeriodicPolicyController).from_orbit(
                orbit, policy=pol, steps_per_period=K, period=model.period, steps_per_event=steps_per_event,
                **controller_options))
        builder.Connect(plant.state_output, controller.state_input)
        if conditioned:
            builder.ExportInput(controller.condition_input, "condition")
        builder.Connect(controller.slopes_output, schedule.slopes_input)
    else:
        source = builder.AddNamedSystem(
            "open_loop_slopes", SlopeSequenceSource(open_loop_slopes, period=model.period, steps_per_period=K))
        builder.Connect(source.slopes_output, schedule.slopes_input)
    state_logger = deviation_logger = None
    if log:
        # state output ports (C++): with several steps per event nothing is computed for the logs
        per_step = {TriggerType.kPerStep}
        several = plant.step_states_output is not None
        logged = plant.step_states_output if several else plant.state_output
        state_logger = LogVectorOutput(logged, builder, publish_triggers=per_step)
        state_logger.set_name("state_logger")
        deviation = plant.step_deviations_output if several else schedule.wing_deviation_output
        deviation_logger = LogVectorOutput(deviation, builder, publish_triggers=per_step)
        deviation_logger.set_name("deviation_logger")
    visualizer = None
    if meshcat is not None:
        from ..visualization import FlappingWingVisualizer

        visualizer = builder.AddNamedSystem(
            "visualizer", FlappingWingVisualizer(meshcat, model, steps_per_period=K, **(visualizer_options or {})))
        visualizer.connect_to(builder, plant)
    diagram = builder.Build()
    diagram.set_name("flapping_wing_closed_loop")
    return ClosedLoop(diagram, plant, schedule, controller, source, state_logger, deviation_logger, visualizer, orbit,
                      disturbance)


def default_steps_per_event(steps_per_period: int, *, visualised: bool) -> int:
    """``build_closed_loop``'s event size when none is given: one event per period (``K``), the
    fastest, whose per-step states and deviations the loggers still record; one per step when a
    visualiser draws the plant's poses (they move only at events)."""
    return 1 if visualised else int(steps_per_period)


def simulate_diagram(
    closed_loop: ClosedLoop,
    X0: np.ndarray | None = None,
    *,
    periods: int,
    record_every: int = 1,
    progress: Any = None,
    condition: Any = None,
) -> Trajectory:
    """Run ``closed_loop`` for ``periods`` flapping periods from ``X0`` (18,) (the orbit's ``X0``
    by default) at ``t = 0`` and return the trajectory.

    ``condition``: the value held on the diagram's ``condition`` input port (a controller whose
    policy takes a condition, :func:`build_closed_loop`); needed exactly when the diagram has that port.

    The returned :class:`Trajectory` has ``t`` (N,), ``X`` (N,18), ``delta`` (N,6) sampled every
    ``record_every`` steps (and at the end); ``parameters`` records the model, the engine, the
    policy and, with a controller, the per-period ``applied_slopes`` (P,60), ``raw_slopes`` and
    ``policy_errors`` (P,12), for a policy with a controller state ``policy_states`` (P,n), and
    for a disturbed plant ``disturbance`` (its JSON mapping). ``progress``: optional callable
    ``progress(period_done, periods)``.
    A diverging run carries NaN from that point on; it never raises mid-run. (The model's
    equations without Drake: ``fwuav_drake.integrators.simulate_model``.)
    """
    cl = closed_loop
    P = int(periods)
    if P != periods or P < 1:
        raise ValueError(f"periods must be a positive integer, got {periods}")
    if cl.state_logger is None:
        raise ValueError("simulate_diagram needs a closed loop built with log=True")
    if X0 is None:
        if cl.orbit is None:
            raise ValueError("give X0 (there is no orbit to start from)")
        X0 = cl.orbit.X0
    X0 = validate_state(X0, name="initial state")[0]
    simulator = cl._simulator.get("simulator")
    if simulator is None:
        simulator = cl._simulator["simulator"] = Simulator(cl.diagram)
        context = simulator.get_mutable_context()
    else:  # a fresh run: every state at its default, empty logs
        context = simulator.get_mutable_context()
        cl.diagram.SetDefaultContext(context)
        for logger in (cl.state_logger, cl.deviation_logger):
            logger.FindMutableLog(context).Clear()
    context.SetTime(0.0)
    cl.plant.SetState(cl.plant.GetMyContextFromRoot(context), X0)
    if cl.diagram.HasInputPort("condition") != (condition is not None):
        raise ValueError("this diagram's controller takes a condition: give condition=" if condition is None else
                         "condition= is for a diagram whose controller takes a condition; this one has no such port")
    if condition is not None:
        port = cl.diagram.GetInputPort("condition")
        c = np.asarray(condition, dtype=float).reshape(-1)
        if c.shape != (port.size(),) or not np.all(np.isfinite(c)):
            raise ValueError(f"condition must be {port.size()} finite numbers, got {np.shape(condition)}")
        port.FixValue(context, c)
    simulator.Initialize()
    K, h = cl.plant.steps_per_period, cl.plant.time_step
    events_per_period = K // cl.plant.steps_per_event
    applied, raw, errors, states = [], [], [], []
    ctrl_context = None if cl.controller is None else cl.controller.GetMyContextFromRoot(context)
    for p in range(P):
        # Event times are (event index) * (M h) exactly; stop at the next period start before its events.
        simulator.AdvanceTo(float((p + 1) * events_per_period) * cl.plant.event_interval)
        if ctrl_context is not None:
            applied.append(np.array(ctrl_context.get_discrete_state(cl.controller.slopes_index).get_value()))
            raw.append(np.array(ctrl_context.get_discrete_state(cl.controller.raw_slopes_index).get_value()))
            errors.append(np.array(ctrl_context.get_discrete_state(cl.controller.policy_error_index).get_value()))
            if cl.controller.policy_state_index is not None:
                states.append(np.array(ctrl_context.get_discrete_state(cl.controller.policy_state_index).get_value()))
        if progress is not None:
            progress(p + 1, P)
    t, X, D = _per_step_logs(cl, context, X0)
    n = P * K
    if len(t) != n + 1 or np.max(np.abs(t - h * np.arange(n + 1))) > 1e-9 * max(h, 1.0):
        raise RuntimeError(f"the state log has {len(t)} samples, expected {n + 1} on the step grid")
    t = h * np.arange(n + 1)  # the exact grid (the logged times equal it)
    keep = np.arange(0, n + 1, int(record_every))
    if keep[-1] != n:
        keep = np.r_[keep, n]
    params: dict[str, Any] = {
        "engine": "drake-diagram",
        "method": "cg4",
        "h": h,
        "n_steps": n,
        "t0": 0.0,
        "periods": P,
        "steps_per_period": K,
        "model": cl.model.describe(),
    }
    if cl.disturbance is not None:
        params["disturbance"] = cl.disturbance.to_dict()
    if cl.controller is not None:
        c = cl.controller
        params.update(
            policy=c.policy_label, zero_sum_projection=c.zero_sum_projection, clip_slopes=c.clip_slopes,
            slope_bound=c.slope_bound, noise=c.noise, noise_scale=c.noise_scale if c.noise else 0.0,
            noise_seed=c.noise_seed, applied_slopes=np.array(applied).tolist(),
            raw_slopes=np.array(raw).tolist(), policy_errors=np.array(errors).tolist(),
        )  # fmt: skip
        if c.policy_state is not None:
            spec = c.policy_state.to_dict() if hasattr(c.policy_state, "to_dict") else type(c.policy_state).__name__
            params.update(policy_state=spec, policy_states=np.array(states).tolist())
    else:
        params["policy"] = "open-loop-slopes"
    return Trajectory(t=t[keep], X=X[keep], variant=cl.model.variant, parameters=params, delta=D[keep])


def _per_step_logs(cl: ClosedLoop, context: Any, X0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, X, Delta)`` at every step from the loggers: as logged with one event per step; with
    several steps per event, the plant's ``step_states`` and ``step_deviations`` (what its steps
    used) unpacked, the last deviation the schedule's output at the end (what the per-step
    logger's last sample holds)."""
    slog = cl.state_logger.FindLog(context)
    dlog = cl.deviation_logger.FindLog(context)
    M, h = cl.plant.steps_per_event, cl.plant.time_step
    if M == 1:
        return slog.sample_times(), slog.data().T, dlog.data().T[:, 0:6]
    n_events = slog.num_samples() - 1  # the first sample is the initialization publish
    X = np.concatenate([X0[None], slog.data().T[1:].reshape(n_events * M, 18)])
    D = dlog.data().T[1:].reshape(n_events * M, 6)
    end = cl.schedule.wing_deviation_output.Eval(cl.schedule.GetMyContextFromRoot(context))[None, 0:6]
    t = np.r_[np.repeat(slog.sample_times()[:-1], M) + np.tile(np.arange(M) * h, n_events), slog.sample_times()[-1]]
    return t, X, np.concatenate([D, end])


def simulate_with_replay(
    closed_loop: ClosedLoop,
    X0: np.ndarray | None = None,
    *,
    periods: int,
    out: str | os.PathLike[str],
    title: str | None = None,
    frames_per_second: float = 64.0,
) -> tuple[Trajectory, Path]:
    """:func:`simulate_diagram` with the diagram's Meshcat visualiser recording, then the camera
    framed on the motion flown (:func:`~fwuav_drake.visualization.frame_insect`), the animation
    published (looping) and written as a standalone page ``out`` naming the run ``title``
    (:func:`~fwuav_drake.visualization.save_html`). The closed loop must be built with ``meshcat=``.
    Returns ``(trajectory, path of the page)``."""
    from ..visualization import frame_insect, publish_recording, save_html

    vis = closed_loop.visualizer
    if vis is None:
        raise ValueError("a replay needs a closed loop built with meshcat= (it has no visualiser)")
    vis.meshcat.DeleteRecording()
    vis.meshcat.StartRecording(frames_per_second=frames_per_second, set_visualizations_while_recording=False)
    trajectory = simulate_diagram(closed_loop, X0, periods=periods)
    frame_insect(vis.meshcat, closed_loop.model, trajectory.X[:, 0:3], prefix=vis.prefix, zoom=vis.zoom)
    publish_recording(vis.meshcat, loop=True)
    return trajectory, save_html(vis.meshcat, out, title=title)

