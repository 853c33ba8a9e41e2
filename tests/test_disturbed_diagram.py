"""The Drake Diagram on a disturbed plant (``build_closed_loop(disturbance=)``, issue 19): a gust and
a wing-beat frequency error act on the plant only, and the Diagram's periods equal the batched
evaluator's (``learn.evaluation.simulate_closed_loop(..., disturbance=)``, its own implementation of
the loop: the core's ``advance_period``), with the controller deciding once per *actual* stroke."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fwuav_drake.disturbances import Disturbance, OneCosineGust, PlantPerturbation
from fwuav_drake.slope_policies import slope_bound
from fwuav_drake.systems import build_closed_loop, simulate_diagram
from fwuav_drake.tracking import normalised_error, perturb_states, sample_unit_blocks, weighted_error_norm
from learn.checkpoints import load_policy_on_its_orbit
from learn.evaluation import ClosedLoopConfig, simulate_closed_loop

SMOOTH_COIL = Path(__file__).resolve().parents[1] / "data" / "policies" / "consistent" / "smooth-expert" / "train-coil" / "policy.pt"
PERIODS = 3


@pytest.fixture(scope="module")
def coil():
    return load_policy_on_its_orbit(SMOOTH_COIL)


def _diagram_and_evaluator(policy, orbit, X0, disturbance):
    cl = build_closed_loop(orbit=orbit, policy=policy, disturbance=disturbance)
    traj = simulate_diagram(cl, X0, periods=PERIODS)
    ref = simulate_closed_loop(policy, orbit, X0, ClosedLoopConfig(periods=PERIODS), disturbance=disturbance)
    return cl, traj, ref


def test_a_gust_in_the_diagram_matches_the_batched_evaluator(coil):
    policy, orbit = coil
    gust = Disturbance(gusts=(OneCosineGust(start=0.02, duration=0.12, peak=(0.0, 0.05, 0.0)),))
    cl, traj, ref = _diagram_and_evaluator(policy, orbit, orbit.X0, gust)
    assert callable(cl.model.wind) and cl.controller.period == orbit.period  # the plant's wind, the nominal clock
    at_start, largest = cl.period_errors(traj)
    np.testing.assert_allclose(at_start, ref.period_errors, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.X, ref.X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(traj.parameters["applied_slopes"]), ref.slopes, rtol=0, atol=1e-9)
    # the gust pushes the insect off the orbit it holds in still air (COIL: ~1e-12 there)
    assert at_start[2] > 0.2 and np.all(largest >= at_start)
    still = simulate_diagram(build_closed_loop(orbit=orbit, policy=policy), orbit.X0, periods=PERIODS)
    assert np.max(weighted_error_norm(still.X, orbit.X0[None], orbit.scales)[::orbit.steps_per_period]) < 1e-9
    assert traj.parameters["disturbance"] == gust.to_dict()
    assert traj.parameters["model"]["wind"]["gusts"][0]["peak"] == [0.0, 0.05, 0.0]


@pytest.mark.parametrize("factor", [1.02, 0.98])
def test_a_frequency_error_makes_the_controller_decide_once_per_actual_stroke(coil, factor):
    policy, orbit = coil
    X0 = perturb_states(orbit.X0, 0.3 * sample_unit_blocks(np.random.default_rng(4), 1) * orbit.scales)[0]
    d = Disturbance(parameters=PlantPerturbation(frequency=factor))
    cl, traj, ref = _diagram_and_evaluator(policy, orbit, X0, d)
    K = cl.steps_per_period
    np.testing.assert_allclose(cl.plant.period, orbit.period / factor, rtol=1e-15)
    assert cl.controller.time_step == cl.plant.time_step and cl.controller.period == cl.plant.period
    assert cl.controller.slope_bound == slope_bound(orbit.frequency)  # post-processing keeps the nominal f
    np.testing.assert_allclose(traj.t[K::K], np.arange(1, PERIODS + 1) * orbit.period / factor, rtol=1e-12)
    # each decision saw the state at the start of the plant's stroke
    for p, e in enumerate(traj.parameters["policy_errors"]):
        np.testing.assert_allclose(e, normalised_error(traj.X[p * K], orbit.X0, orbit.scales), rtol=0, atol=1e-12)
    np.testing.assert_allclose(cl.period_errors(traj)[0], ref.period_errors, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.X, ref.X, rtol=0, atol=1e-9)


def test_a_plant_of_another_period_without_a_disturbance_is_refused_in_one_line(coil):
    _, orbit = coil
    fast = Disturbance(parameters=PlantPerturbation(frequency=1.02)).plant_model(orbit.model())
    with pytest.raises(ValueError, match=r"differs from the orbit's .*give disturbance=") as err:
        build_closed_loop(orbit=orbit, model=fast, policy="zero")
    assert "\n" not in str(err.value)
    with pytest.raises(TypeError, match="fwuav_drake.disturbances.Disturbance"):
        build_closed_loop(orbit=orbit, policy="zero", disturbance={"wind": [0.1, 0, 0]})
    with pytest.raises(ValueError, match="already has a wind"):
        build_closed_loop(orbit=orbit, policy="zero", wind=(0.1, 0, 0), disturbance=Disturbance(wind=(0.1, 0, 0)))
