"""The committed robust policy (``data/policies/consistent/robust/``, issue 19): it loads for its
orbit, records how it was trained, flies a windy period in the Drake Diagram as the batched
evaluator does, and holds a forward wind in which the smooth-expert COIL diverges."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fwuav_drake.disturbances import Disturbance
from fwuav_drake.systems import build_closed_loop, simulate_diagram
from learn.checkpoints import load_policy_on_its_orbit, read_policy_metadata
from learn.evaluation import ClosedLoopConfig, simulate_closed_loop
from learn.training_disturbances import SteadyDisturbanceBox

POLICIES = Path(__file__).resolve().parents[1] / "data" / "policies"
ROBUST = POLICIES / "consistent" / "robust" / "train-dagger" / "policy.pt"
SMOOTH_COIL = POLICIES / "consistent" / "smooth-expert" / "train-coil" / "policy.pt"
WIND_X = Disturbance(wind=(0.1, 0.0, 0.0))  # forward, m/s


@pytest.fixture(scope="module")
def robust():
    return load_policy_on_its_orbit(ROBUST)


def test_the_robust_checkpoint_records_its_training_plants(robust):
    policy, orbit = robust
    meta = read_policy_metadata(ROBUST)
    assert meta["algorithm"] == "dagger" and orbit.variant == "consistent"
    hp = policy.hyperparameters
    box = SteadyDisturbanceBox.from_dict(hp["disturbances"])
    assert box == SteadyDisturbanceBox(horizontal_wind_max=0.15, thorax_mass_range=0.04)
    assert hp["expert_knows_disturbance"] is False and hp["label_radius"] == 8.0
    assert policy.controller_state is None  # state feedback: the nominal teacher's labels depend on the state alone


def test_the_robust_policy_flies_a_windy_period_in_the_diagram_as_the_evaluator(robust):
    policy, orbit = robust
    cl = build_closed_loop(orbit=orbit, policy=policy, disturbance=WIND_X)
    traj = simulate_diagram(cl, orbit.X0, periods=1)
    ref = simulate_closed_loop(policy, orbit, orbit.X0, ClosedLoopConfig(periods=1), disturbance=WIND_X)
    at_start, _ = cl.period_errors(traj)
    np.testing.assert_allclose(at_start, ref.period_errors, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(traj.parameters["applied_slopes"]), ref.slopes, rtol=0, atol=1e-9)
    assert at_start[1] > 0.5  # the wind pushed it off the orbit


def test_the_robust_policy_holds_a_forward_wind_that_the_smooth_expert_coil_does_not(robust):
    policy, orbit = robust
    coil, _ = load_policy_on_its_orbit(SMOOTH_COIL)
    config = ClosedLoopConfig(periods=40)
    held = simulate_closed_loop(policy, orbit, orbit.X0, config, disturbance=WIND_X).period_errors
    lost = simulate_closed_loop(coil, orbit, orbit.X0, config, disturbance=WIND_X).period_errors
    assert len(held) == 41 and np.max(held) < 20.0
    assert not np.all(np.isfinite(lost)) or len(lost) < 41 or np.max(lost) > 1e3
