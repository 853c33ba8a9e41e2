"""Drake conventions of the systems (issue 32, items 4 and 5): the plant's optional ``wind`` input
port, the named state, ``Clone``, a start off the period grid refused in one line, and the one
policy check shared by the controller and ``build_closed_loop``."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from fwuav_drake.disturbances import Disturbance, OneCosineGust
from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import ZeroPolicy
from fwuav_drake.state import STATE_NAMES
from fwuav_drake.systems import (FlappingWingPlant, PeriodicPolicyController, WingDeviationSchedule, build_closed_loop,
                                 simulate_diagram)
from fwuav_drake.systems.plant import FlappingWingState

PERIODS = 2


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


class _GustSource(LeafSystem):
    """A Drake source of a 1-cosine gust's air velocity (3) [m/s] at the context time."""

    def __init__(self, gust: OneCosineGust) -> None:
        super().__init__()
        self.gust = gust
        self.DeclareVectorOutputPort("wind", 3, lambda c, out: out.SetFromVector(gust.velocity(c.get_time())),
                                     prerequisites_of_calc={self.time_ticket()})


class _HeldGust:
    """The gust held over each step (the wind port's sampling), as a model wind ``v(t) -> (B,3)``."""

    def __init__(self, gust: OneCosineGust, h: float) -> None:
        self.gust, self.h = gust, h

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        return self.gust.velocity(np.floor(t / self.h + 1e-9) * self.h)


def _run_with_wind_source(orbit, source: LeafSystem, periods: int = PERIODS) -> np.ndarray:
    """The zero-policy closed loop with ``source`` wired to the plant's wind port; states (n+1, 18)."""
    builder = DiagramBuilder()
    K = orbit.steps_per_period
    # build_closed_loop's systems wired by hand, plus the wind source
    plant = builder.AddSystem(FlappingWingPlant.from_orbit(orbit))
    schedule = builder.AddSystem(WingDeviationSchedule(period=orbit.period, steps_per_period=K))
    controller = builder.AddSystem(PeriodicPolicyController.from_orbit(orbit, policy=ZeroPolicy()))
    wind = builder.AddSystem(source)
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    builder.Connect(plant.state_output, controller.state_input)
    builder.Connect(controller.slopes_output, schedule.slopes_input)
    builder.Connect(wind.get_output_port(0), plant.wind_input)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = plant.GetMyContextFromRoot(sim.get_mutable_context())
    states = [plant.GetState(ctx)]
    sim.Initialize()
    for k in range(1, periods * K + 1):
        sim.AdvanceTo(k * plant.time_step)
        states.append(plant.GetState(ctx))
    return np.array(states)


def test_a_constant_wind_on_the_port_equals_the_disturbance_path(orbit):
    w = np.array([0.2, -0.1, 0.05])
    ported = _run_with_wind_source(orbit, ConstantVectorSource(w))
    today = simulate_diagram(build_closed_loop(orbit=orbit, policy="zero", disturbance=Disturbance(wind=tuple(w))),
                             periods=PERIODS).X
    np.testing.assert_allclose(ported, today, rtol=0, atol=1e-12)
    still = simulate_diagram(build_closed_loop(orbit=orbit, policy="zero"), periods=PERIODS).X
    assert np.max(np.abs(ported - still)) > 1e-4  # the wind acts


def test_a_gust_from_a_drake_source_equals_the_disturbance_path_held_per_step(orbit):
    gust = OneCosineGust(start=0.3 * orbit.period, duration=orbit.period, peak=(0.0, 0.3, 0.1))
    ported = _run_with_wind_source(orbit, _GustSource(gust))
    h = orbit.period / orbit.steps_per_period
    held = simulate_diagram(build_closed_loop(model=orbit.model(wind=_HeldGust(gust, h)), orbit=orbit, policy="zero"),
                            periods=PERIODS).X
    np.testing.assert_allclose(ported, held, rtol=0, atol=1e-12)
    # against the gust evaluated at every stage time (today's Disturbance): the hold's O(h) difference
    staged = simulate_diagram(build_closed_loop(orbit=orbit, policy="zero", disturbance=Disturbance(gusts=(gust,))),
                              periods=PERIODS).X
    effect = np.max(np.abs(staged - simulate_diagram(build_closed_loop(orbit=orbit, policy="zero"), periods=PERIODS).X))
    assert np.max(np.abs(ported - staged)) < 0.05 * effect


def test_an_unconnected_wind_port_is_the_models_wind(orbit):
    plant = FlappingWingPlant.from_orbit(orbit, wind=np.array([0.1, 0.0, 0.0]))
    ctx = plant.CreateDefaultContext()
    assert plant.wind_input.size() == 3 and not plant.wind_input.HasValue(ctx)
    own = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).CopyToVector()
    plant.wind_input.FixValue(ctx, np.array([0.1, 0.0, 0.0]))
    np.testing.assert_array_equal(plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).CopyToVector(), own)
    plant.wind_input.FixValue(ctx, np.zeros(3))
    assert np.max(np.abs(plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).CopyToVector() - own)) > 1e-9
    plant.wind_input.FixValue(ctx, np.array([0.1, 0.0, 0.0]))
    forces = plant.aerodynamic_forces_output.Eval(ctx)
    plant.wind_input.FixValue(ctx, np.zeros(3))
    assert np.max(np.abs(plant.aerodynamic_forces_output.Eval(ctx) - forces)) > 1e-9  # the port feeds the outputs


def test_the_state_has_names_and_the_plant_clones(orbit):
    plant = FlappingWingPlant.from_orbit(orbit)
    ctx = plant.CreateDefaultContext()
    view = plant.GetStateView(ctx)
    assert tuple(view.get_fields()) == STATE_NAMES
    assert view.z == orbit.X0[2] and view.Omega_3 == orbit.X0[17]
    assert view.R_21 == orbit.X0[4]  # R stored column-major: entry (2, 1) is the second stored
    np.testing.assert_array_equal(FlappingWingState(orbit.X0)[:], orbit.X0)
    clone = plant.Clone().unwrap()  # pydrake wraps a Python system that C++ copied
    assert type(clone) is type(plant) and clone.model is plant.model and clone.steps_per_period == plant.steps_per_period
    np.testing.assert_array_equal(clone.GetState(clone.CreateDefaultContext()), orbit.X0)
    cl = build_closed_loop(orbit=orbit, policy="zero")
    copy = cl.diagram.Clone()
    assert len(copy.GetSystems()) == len(cl.diagram.GetSystems())
    noisy = PeriodicPolicyController.from_orbit(orbit, policy=ZeroPolicy(), noise="radial", rng=np.random.default_rng(3))
    twin = noisy.Clone().unwrap()  # through AutoDiffXd and back: the options survive
    assert (twin.noise, twin.noise_seed, twin.slope_bound) == (noisy.noise, noisy.noise_seed, noisy.slope_bound)
    np.testing.assert_array_equal(twin.measurement_noise(4), noisy.measurement_noise(4))


def test_a_start_off_a_period_boundary_is_refused_in_one_line(orbit):
    cl = build_closed_loop(orbit=orbit, policy="zero")
    sim = Simulator(cl.diagram)
    sim.get_mutable_context().SetTime(0.5 * orbit.period)
    with pytest.raises(Exception, match=r"start time .* is not a period boundary") as info:
        sim.Initialize()
    assert "\n" not in str(info.value).strip()
    plant = FlappingWingPlant.from_orbit(orbit)
    sim = Simulator(plant)
    sim.get_mutable_context().SetTime(0.5 * plant.time_step)
    with pytest.raises(Exception, match=r"not on the step grid"):
        sim.Initialize()
    sim = Simulator(build_closed_loop(orbit=orbit, policy="zero").diagram)  # a whole period is fine
    sim.get_mutable_context().SetTime(3 * orbit.period)
    sim.Initialize()
    sim.AdvanceTo(3.1 * orbit.period)


class _RecordedPolicy(ZeroPolicy):
    def __init__(self, variant: str, orbit: dict | None = None) -> None:
        self.variant, self.orbit = variant, orbit


def test_the_controller_refuses_a_policy_of_another_variant_as_build_closed_loop_does(orbit):
    other = _RecordedPolicy("reference")
    with pytest.raises(ValueError) as by_builder:
        build_closed_loop(orbit=orbit, policy=other)
    with pytest.raises(ValueError) as by_controller:
        PeriodicPolicyController.from_orbit(orbit, policy=other)
    assert str(by_builder.value) == str(by_controller.value)
    assert "trained for the 'reference' model variant" in str(by_controller.value)
    fingerprint = default_orbit("reference").fingerprint() | {"variant": orbit.variant}
    wrong_orbit = _RecordedPolicy(orbit.variant, fingerprint)
    with pytest.raises(ValueError, match="another orbit") as by_controller:
        PeriodicPolicyController.from_orbit(orbit, policy=wrong_orbit)
    with pytest.raises(ValueError, match="another orbit") as by_builder:
        build_closed_loop(orbit=orbit, policy=wrong_orbit)
    assert str(by_builder.value) == str(by_controller.value)
    PeriodicPolicyController.from_orbit(orbit, policy=_RecordedPolicy(orbit.variant, orbit.fingerprint()))
