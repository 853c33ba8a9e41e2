"""One Drake event per control segment (``steps_per_event = K / 10``, issue 32 item 6): the same
numbers as one event per CG4 step, with the schedule's deviation, a policy's decisions, a wind
source on the plant's port (sampled at each segment start and held), AutoDiffXd, Clone and the
refusals of a bad event size or a start off the event grid."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, Sine

from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import ConstantSchedulePolicy, project_zero_sum
from fwuav_drake.systems import FlappingWingPlant, PeriodicPolicyController, WingDeviationSchedule, build_closed_loop
from fwuav_drake.systems import simulate_diagram

PERIODS = 2


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


@pytest.fixture(scope="module")
def slopes(orbit):
    """Small zero-sum slopes [rad/s], seeded: the deviation moves while the hover stays near the orbit."""
    return project_zero_sum(np.random.default_rng(3).uniform(-5e-4, 5e-4, 60) / orbit.period)


def test_a_segment_per_event_equals_a_step_per_event_in_closed_loop(orbit, slopes):
    per_step = build_closed_loop(orbit=orbit, policy=ConstantSchedulePolicy(slopes))
    per_segment = build_closed_loop(orbit=orbit, policy=ConstantSchedulePolicy(slopes),
                                    steps_per_event=orbit.steps_per_period // 10)
    a = simulate_diagram(per_step, periods=PERIODS)
    b = simulate_diagram(per_segment, periods=PERIODS)
    assert b.X.shape == a.X.shape == (PERIODS * orbit.steps_per_period + 1, 18)
    np.testing.assert_array_equal(b.t, a.t)
    np.testing.assert_allclose(b.X, a.X, rtol=0, atol=1e-11 * np.max(np.abs(a.X)))
    np.testing.assert_array_equal(b.delta, a.delta)  # the schedule's arithmetic, bit for bit
    assert np.max(np.abs(a.delta)) > 1e-6  # the deviation moves
    np.testing.assert_array_equal(b.parameters["applied_slopes"], a.parameters["applied_slopes"])
    # the physics: the per-step diagram equals the plain integrator (tested elsewhere), so both do
    assert per_segment.plant.event_interval == pytest.approx(orbit.period / 10, rel=1e-15)


def _wind_driven(orbit, source, steps_per_event: int) -> np.ndarray:
    """Plant, schedule and a zero controller at ``steps_per_event``, ``source`` on the wind port:
    the states at every step (n+1, 18)."""
    K = orbit.steps_per_period
    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant.from_orbit(orbit, steps_per_event=steps_per_event))
    schedule = builder.AddSystem(WingDeviationSchedule(period=orbit.period, steps_per_period=K,
                                                       steps_per_event=steps_per_event))
    controller = builder.AddSystem(PeriodicPolicyController.from_orbit(
        orbit, policy=ConstantSchedulePolicy(np.zeros(60)), steps_per_event=steps_per_event))
    wind = builder.AddSystem(source)
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    builder.Connect(wind.get_output_port(0), plant.wind_input)
    log = LogVectorOutput(plant.step_states_output if steps_per_event > 1 else plant.state_output, builder)
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(PERIODS * (K // steps_per_event) * plant.event_interval)
    data = log.FindLog(sim.get_context()).data().T
    return np.concatenate([orbit.X0[None], data[1:].reshape(-1, 18)])


def test_a_constant_wind_source_gives_the_per_step_result(orbit):
    w = np.array([0.2, -0.1, 0.05])
    a = _wind_driven(orbit, ConstantVectorSource(w), 1)
    b = _wind_driven(orbit, ConstantVectorSource(w), orbit.steps_per_period // 10)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-11 * np.max(np.abs(a)))
    calm = _wind_driven(orbit, ConstantVectorSource(np.zeros(3)), 1)
    assert np.max(np.abs(a - calm)) > 1e-4  # the wind acts


class _HeldSine:
    """A ``Sine`` source's value held from each segment start, as a model wind ``v(t) -> (B,3)``."""

    def __init__(self, amplitude, frequency, hold: float) -> None:
        self.a, self.w, self.hold = np.asarray(amplitude), np.asarray(frequency), hold

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        held = np.floor(t / self.hold + 1e-9) * self.hold
        return self.a * np.sin(self.w * held[..., None])


def test_a_varying_wind_source_is_sampled_at_each_segment_start_and_held(orbit):
    amplitude, frequency = np.array([0.3, 0.1, -0.2]), np.full(3, 2 * np.pi / orbit.period)
    M = orbit.steps_per_period // 10
    ported = _wind_driven(orbit, Sine(amplitude, frequency, np.zeros(3)), M)
    # the model's own wind, held per segment, through the per-step diagram: the same numbers
    held = simulate_diagram(build_closed_loop(model=orbit.model(wind=_HeldSine(amplitude, frequency, orbit.period / 10)),
                                              orbit=orbit, policy=ConstantSchedulePolicy(np.zeros(60))),
                            periods=PERIODS).X
    np.testing.assert_allclose(ported, held, rtol=0, atol=1e-11 * np.max(np.abs(held)))
    per_step = _wind_driven(orbit, Sine(amplitude, frequency, np.zeros(3)), 1)
    assert np.max(np.abs(ported - per_step)) > 1e-9  # the per-step plant samples at every step


def test_the_segment_plant_converts_to_autodiff_and_matches_the_per_step_plant(orbit, slopes):
    M = orbit.steps_per_period // 10
    deviation = np.r_[np.full(6, 1e-3), slopes[:6]]
    out = {}
    for m in (1, M):
        plant = FlappingWingPlant.from_orbit(orbit, steps_per_event=m).ToAutoDiffXd()
        assert plant.steps_per_event == m
        ctx = plant.CreateDefaultContext()
        ctx.SetDiscreteState(plant.state_index, InitializeAutoDiff(orbit.X0)[:, 0])
        if m == 1:
            for j in range(M):  # the schedule's deviation at each step of the segment
                ctx.SetTime(j * plant.time_step)
                plant.wing_deviation_input.FixValue(ctx, np.r_[deviation[:6] + deviation[6:] * (j * plant.time_step),
                                                               deviation[6:]])
                ctx.SetDiscreteState(plant.state_index, plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(
                    plant.state_index).CopyToVector())
            X = ctx.get_discrete_state(plant.state_index).CopyToVector()
        else:
            plant.wing_deviation_input.FixValue(ctx, deviation)
            X = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(plant.state_index).CopyToVector()
        out[m] = (ExtractValue(X)[:, 0], ExtractGradient(X))
    np.testing.assert_allclose(out[M][0], out[1][0], rtol=0, atol=1e-13)
    np.testing.assert_allclose(out[M][1], out[1][1], rtol=0, atol=1e-10 * np.max(np.abs(out[1][1])))


def test_clone_keeps_the_event_size_and_bad_sizes_or_starts_are_refused(orbit):
    M = orbit.steps_per_period // 10
    plant = FlappingWingPlant.from_orbit(orbit, steps_per_event=M)
    assert plant.Clone().unwrap().steps_per_event == M and plant.step_states_output.size() == 18 * M
    for bad in (0, 3, M * 5, M * 20, True, 2.0):
        with pytest.raises(ValueError, match="steps_per_event must be 1 or the steps of one control segment"):
            FlappingWingPlant.from_orbit(orbit, steps_per_event=bad)
        with pytest.raises(ValueError, match="steps_per_event"):
            WingDeviationSchedule(period=orbit.period, steps_per_period=orbit.steps_per_period, steps_per_event=bad)
    sim = Simulator(plant)
    sim.get_mutable_context().SetTime(3 * plant.time_step)  # on the step grid, not on the event grid
    with pytest.raises(ValueError, match="is not on the event grid"):
        sim.Initialize()


@pytest.mark.parametrize("wind", [None, np.array([0.2, -0.1, 0.05])])
def test_the_segment_steps_are_the_single_steps_bit_for_bit(orbit, slopes, wind):
    from fwuav_drake.integrators import crouch_grossman_step
    from fwuav_drake.systems.plant import crouch_grossman_steps

    m, M = orbit.model(), orbit.steps_per_period // 10
    h, t0 = orbit.period / orbit.steps_per_period, 3 * orbit.period / 10
    rate = np.repeat(slopes[None, 6:12], M, axis=0)
    D = 1e-3 + rate * (np.arange(M) * h)[:, None]
    Xs = crouch_grossman_steps(m, t0, orbit.X0[None], h, M, D, rate, wind=wind)[0]
    X = orbit.X0[None]
    for j in range(M):
        X = crouch_grossman_step(m, t0 + j * h, X, h, D[j][None], rate[j][None], wind=wind)
        np.testing.assert_array_equal(Xs[j], X[0])
