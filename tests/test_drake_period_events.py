"""One Drake event per flapping period (``steps_per_event = K``): plant, schedule and controller
fire once per period, the plant runs the period's steps in one call of the compiled kernel at
Drake's per-step times; the results equal one event per step bit for bit (open loop with a
drifting deviation, closed loop with a state-dependent policy, a wind source), and
``build_closed_loop`` picks this mode unless a visualiser needs the poses at every step."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.primitives import ConstantVectorSource
from test_drake_segment_events import _wind_driven  # plant, schedule, zero controller, a wind source

from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import ConstantSchedulePolicy, project_zero_sum
from fwuav_drake.systems import FlappingWingPlant, WingDeviationSchedule, build_closed_loop
from fwuav_drake.systems import simulate_diagram
from fwuav_drake.systems.builders import default_steps_per_event

PERIODS = 2


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


def _gain_policy(rng: np.random.Generator):
    G = project_zero_sum(rng.normal(size=(12, 60)) * 2e-3).T  # (60, 12)

    def policy(e):
        return np.asarray(e) @ G.T

    policy.name = "gain"
    return policy


def test_one_event_per_period_equals_one_per_step_bit_for_bit_in_closed_loop(orbit):
    K = orbit.steps_per_period
    policy = _gain_policy(np.random.default_rng(5))
    X0 = orbit.X0.copy()
    X0[15:18] += 0.05 * orbit.scales[9:12]  # off the orbit: the decisions differ per period
    runs = {}
    for m in (1, K // 10, K):
        loop = build_closed_loop(orbit=orbit, policy=policy, steps_per_event=m, delta0=np.full(6, 1e-3))
        assert loop.plant.steps_per_event == m
        runs[m] = simulate_diagram(loop, X0, periods=PERIODS)
    a = runs[1]
    assert np.max(np.abs(np.diff(np.array(a.parameters["applied_slopes"]), axis=0))) > 1e-6
    for m in (K // 10, K):
        b = runs[m]
        np.testing.assert_array_equal(b.t, a.t)
        np.testing.assert_array_equal(b.X, a.X)
        np.testing.assert_array_equal(b.delta, a.delta)
        np.testing.assert_array_equal(b.parameters["applied_slopes"], a.parameters["applied_slopes"])
        np.testing.assert_array_equal(b.parameters["policy_errors"], a.parameters["policy_errors"])


def test_open_loop_non_zero_sum_slopes_equal_the_plain_integrator_bit_for_bit(orbit):
    """The schedule's per-period rows carry the running sum of non-zero-sum slopes across periods."""
    K = orbit.steps_per_period
    slopes = np.random.default_rng(7).uniform(-2e-2, 2e-2, (PERIODS, 60))
    delta0 = np.linspace(-1e-3, 1e-3, 6)
    loop = build_closed_loop(orbit=orbit, policy=None, open_loop_slopes=slopes, delta0=delta0)
    assert loop.plant.steps_per_event == K  # the default without a visualiser
    drake = simulate_diagram(loop, periods=PERIODS)
    plain = simulate_model(orbit.model(), orbit.X0, periods=PERIODS, steps_per_period=K, slopes=slopes, delta0=delta0)
    np.testing.assert_array_equal(drake.X, plain.X)
    per_step = simulate_diagram(build_closed_loop(orbit=orbit, policy=None, open_loop_slopes=slopes, delta0=delta0,
                                                  steps_per_event=1), periods=PERIODS)
    np.testing.assert_array_equal(drake.delta, per_step.delta)  # the schedule's arithmetic, bit for bit
    # the plain integrator records Delta(t_k+1) as Delta_k + slope h: the same to round-off
    np.testing.assert_allclose(drake.delta, plain.delta, rtol=0, atol=1e-17)
    assert np.max(np.abs(drake.delta[-1] - delta0)) > 1e-4  # the deviation drifted


def test_a_second_run_of_the_same_loop_is_the_first(orbit):
    """simulate_diagram reuses the loop's Simulator, reset to the default context: nothing leaks."""
    policy = _gain_policy(np.random.default_rng(2))
    loop = build_closed_loop(orbit=orbit, policy=policy)
    X0 = orbit.X0.copy()
    X0[15] += 0.1 * orbit.scales[9]
    first = simulate_diagram(loop, X0, periods=PERIODS)
    simulate_diagram(loop, periods=1)  # another start and length in between
    again = simulate_diagram(loop, X0, periods=PERIODS)
    np.testing.assert_array_equal(again.X, first.X)
    np.testing.assert_array_equal(again.delta, first.delta)
    np.testing.assert_array_equal(again.parameters["applied_slopes"], first.parameters["applied_slopes"])


def test_a_wind_source_by_hand_gives_the_per_step_result(orbit):
    w = np.array([0.2, -0.1, 0.05])
    K = orbit.steps_per_period
    np.testing.assert_array_equal(_wind_driven(orbit, ConstantVectorSource(w), K),
                                  _wind_driven(orbit, ConstantVectorSource(w), 1))


def test_the_default_event_size_and_the_period_ports(orbit):
    K = orbit.steps_per_period
    assert default_steps_per_event(K, visualised=False) == K and default_steps_per_event(K, visualised=True) == 1
    loop = build_closed_loop(orbit=orbit, policy="zero")
    assert loop.plant.steps_per_event == loop.schedule.steps_per_event == loop.controller.steps_per_event == K
    assert loop.plant.wing_deviation_input.size() == loop.schedule.wing_deviation_output.size() == 12 * K
    assert loop.plant.step_states_output.size() == 18 * K and loop.plant.step_deviations_output.size() == 6 * K
    assert loop.plant.event_interval == pytest.approx(orbit.period, rel=1e-15)
    plant = FlappingWingPlant.from_orbit(orbit, steps_per_event=K)
    assert plant.Clone().unwrap().steps_per_event == K and plant.ToAutoDiffXd().steps_per_event == K
    sim = Simulator(plant)
    sim.get_mutable_context().SetTime(10 * plant.time_step)  # a segment start, not a period start
    with pytest.raises(ValueError, match="start time .* is not a period boundary p T"):
        sim.Initialize()


def test_symbolic_conversion_is_refused_in_one_line_naming_why(orbit):
    for system in (FlappingWingPlant.from_orbit(orbit), WingDeviationSchedule(period=orbit.period)):
        with pytest.raises(RuntimeError, match="does not support symbolic.Expression: its outputs need the concrete"):
            system.ToSymbolic()
