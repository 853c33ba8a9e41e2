"""Learned policies with an error integral (issue 19): a state-feedback policy with zero integral
weights is that policy, the checkpoint of the new kind round-trips with its metadata, the data
with ``z`` along each expert run, the training disturbances, and DAgger on disturbed plants."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fwuav_drake.disturbances import Disturbance
from lab.error_integral import ErrorIntegral
from learn.algorithms import BC, DART, DAgger
from learn.checkpoints import load_policy, read_policy_metadata, save_policy
from learn.demonstrations import Demonstrations, load_demonstrations, save_demonstrations, synthetic_demonstrations
from learn.evaluation import ClosedLoopConfig, evaluate_batch, evaluation_initial_conditions
from learn.experts import LinearFeedbackExpert
from lab.integral_policy import integral_demonstrations, with_error_integral
from learn.checkpoint_kinds import state_record
from learn.training_disturbances import SteadyDisturbanceBox
from learn.trainers import BayesianLMTrainer

DATA = Path(__file__).resolve().parents[1] / "data" / "expert" / "consistent"


@pytest.fixture(scope="module")
def state_policy(reference_orbit):
    meta = {"variant": reference_orbit.variant, "orbit": reference_orbit.fingerprint(),
            "scales": reference_orbit.scales.tolist()}
    demos = synthetic_demonstrations(np.random.default_rng(0), n_expert=120, n_zero=20, metadata=meta)
    return BC(hidden=5, trainer=BayesianLMTrainer(epochs=3)).train(demos, rng=np.random.default_rng(0), progress=False)[0]


def _integral_demos(orbit, n=120, spec=ErrorIntegral()):
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (n, spec.n_inputs))
    y = x @ rng.normal(0, 0.05, (spec.n_inputs, 60))
    meta = {"variant": orbit.variant, "orbit": orbit.fingerprint(), "scales": orbit.scales.tolist(),
            "controller_state": state_record(spec)}
    return Demonstrations(inputs=x, targets=y, metadata=meta).with_zero_pairs(10)


def test_zero_integral_weights_give_the_state_feedback_policy(state_policy, reference_orbit):
    spec = ErrorIntegral()
    wide = with_error_integral(state_policy, spec)
    e = np.random.default_rng(1).uniform(-1, 1, (40, 12))
    z = np.random.default_rng(2).normal(0, 30, (40, 3))  # any z, also far outside the data
    np.testing.assert_allclose(wide(spec.policy_input(e, z)), state_policy(e), rtol=1e-13, atol=1e-13)
    assert wide.f0_norm() == pytest.approx(state_policy.f0_norm(), rel=1e-13)
    # the closed loop too: same errors period after period
    X0 = evaluation_initial_conditions(reference_orbit).kept_only().subsample(3).X0
    cfg = ClosedLoopConfig(periods=4, steps_per_period=20)
    np.testing.assert_allclose(evaluate_batch(wide, reference_orbit, X0, cfg).errors,
                               evaluate_batch(state_policy, reference_orbit, X0, cfg).errors, rtol=1e-10)
    with pytest.raises(ValueError, match=r"\[normalised errors, controller state\] with 15 entries"):
        wide(e)
    with pytest.raises(ValueError, match="needs the controller state too"):
        wide.from_states(X0, reference_orbit.X0)
    with pytest.raises(ValueError, match="already has a controller state"):
        with_error_integral(wide, spec)


def test_the_integral_checkpoint_round_trips_with_its_metadata(state_policy, tmp_path):
    spec = ErrorIntegral(channels=(0, 1, 2, 5), leak=0.1)
    wide = with_error_integral(state_policy, spec)
    with torch.no_grad():  # non-zero integral weights, so the round trip checks them too
        wide.network.W1[:, 12:] = 0.3
        wide.network.Wd[:, 12:] = -0.2
    path = save_policy(wide, tmp_path / "p.pt")
    meta = read_policy_metadata(path)
    assert meta["kind"] == "integral" and meta["error_integral"] == {"channels": [0, 1, 2, 5], "leak": 0.1}
    assert meta["architecture"]["n_inputs"] == 16
    back = load_policy(path)
    assert back.controller_state == spec and back.n_inputs == 16
    x = np.random.default_rng(0).normal(size=(9, 16))
    np.testing.assert_array_equal(back(x), wide(x))
    assert back.metadata()["error_integral"] == spec.to_dict()
    # a state-feedback policy: kind network, no error_integral key
    plain = read_policy_metadata(save_policy(state_policy, tmp_path / "s.pt"))
    assert plain["kind"] == "network" and "error_integral" not in plain
    payload = torch.load(path, weights_only=True)
    del payload["error_integral"]
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="a checkpoint of kind 'integral' without its error_integral"):
        load_policy(tmp_path / "bad.pt")


def test_demonstrations_with_an_integral_and_bc_on_them(reference_orbit, tmp_path):
    demos = _integral_demos(reference_orbit)
    assert demos.n_inputs == 15 and demos.controller_state == ErrorIntegral()
    more = demos.append(np.ones((2, 15)), np.zeros((2, 60)))
    assert more.inputs.shape == (len(demos) + 2, 15)
    with pytest.raises(ValueError, match=r"shape \(N, 15\)"):
        Demonstrations(inputs=np.zeros((3, 12)), targets=np.zeros((3, 60)), metadata=demos.metadata)
    back = load_demonstrations(save_demonstrations(demos, tmp_path / "d.npz"))
    assert back.fingerprint == demos.fingerprint and back.controller_state == demos.controller_state
    policy, _ = BC(hidden=4, trainer=BayesianLMTrainer(epochs=2)).train(demos, rng=np.random.default_rng(0), progress=False)
    assert policy.controller_state == ErrorIntegral() and policy.network.architecture.n_inputs == 15
    with pytest.raises(ValueError, match="train a policy with a controller state by DAgger"):
        DART(orbit=reference_orbit, expert=lambda e: np.zeros((len(e), 60)), iterations=1).train(
            demos, rng=np.random.default_rng(0), progress=False)


@pytest.mark.skipif(not (DATA / "manifest.json").exists(), reason="the committed data set is not in this checkout")
def test_z_of_the_expert_data_is_accumulated_along_each_run():
    from expert.mpc_dataset import load_dataset

    spec = ErrorIntegral()
    demos = integral_demonstrations(DATA, spec)
    ds = load_dataset(DATA)
    assert len(demos) == ds.n_pairs and demos.n_inputs == 15 and demos.metadata["controller_state"] == {"kind": "integral", "settings": spec.to_dict()}
    np.testing.assert_array_equal(demos.inputs[:, :12], ds.inputs)
    np.testing.assert_array_equal(demos.targets, ds.targets)
    assert not np.any(demos.inputs[ds.is_zero])
    # independent truth: the cumulative sum of the run's position errors, read from its shard
    for j in np.flatnonzero(~ds.is_zero)[::97]:
        shard = np.load(DATA / "shards" / f"ic_{int(ds.ic_index[j]):06d}.npz")
        k = int(ds.period[j])
        np.testing.assert_allclose(demos.inputs[j, 12:], shard["normalised_errors"][: k + 1, :3].sum(0), rtol=1e-14)


def test_training_disturbances_are_drawn_from_the_box():
    box = SteadyDisturbanceBox(horizontal_wind_max=0.1, thorax_mass_range=0.03)
    draws = box.draw(np.random.default_rng(0), 200)
    speed = np.array([np.hypot(*d.wind[:2]) for d in draws])
    mass = np.array([d.parameters.thorax_mass for d in draws])
    assert speed.max() <= 0.1 and speed.min() >= 0 and all(d.wind[2] == 0 for d in draws)
    assert mass.min() >= 0.97 and mass.max() <= 1.03 and mass.std() > 0.01
    assert box.draw(np.random.default_rng(0), 3) == draws[:3]
    assert SteadyDisturbanceBox.from_dict(box.to_dict()) == box
    with pytest.raises(ValueError, match="thorax_mass_range must be below 1"):
        SteadyDisturbanceBox(thorax_mass_range=1.5)
    assert all(d.parameters.frequency == 1.0 for d in draws) and "frequency_range" not in box.to_dict()


def test_a_box_with_a_frequency_range_draws_the_wing_beat_frequency_too():
    box = SteadyDisturbanceBox(horizontal_wind_max=0.1, thorax_mass_range=0.03, frequency_range=0.02)
    draws = box.draw(np.random.default_rng(0), 200)
    u = np.random.default_rng(0).uniform(size=(200, 5))  # the documented order: speed, angle, vertical, mass, frequency
    np.testing.assert_allclose([d.parameters.frequency for d in draws], 1.0 + 0.02 * (2 * u[:, 4] - 1), rtol=0, atol=1e-15)
    np.testing.assert_allclose([d.parameters.thorax_mass for d in draws], 1.0 + 0.03 * (2 * u[:, 3] - 1), rtol=0, atol=1e-15)
    np.testing.assert_allclose([np.hypot(*d.wind[:2]) for d in draws], 0.1 * u[:, 0], rtol=0, atol=1e-15)
    assert box.to_dict()["frequency_range"] == 0.02 and SteadyDisturbanceBox.from_dict(box.to_dict()) == box
    with pytest.raises(ValueError, match="frequency_range must be below 1"):
        SteadyDisturbanceBox(frequency_range=1.0)


class KnowingExpert(LinearFeedbackExpert):
    """A stand-in teacher that knows the plant: linear feedback plus a per-disturbance offset."""

    def __init__(self, gain, asked):
        super().__init__(gain, name="knowing-stand-in")
        self.asked, self.offset = asked, np.zeros(60)

    def knowing(self, d: Disturbance):
        other = KnowingExpert(self.gain, self.asked)
        other.offset = np.tile(np.r_[d.wind[0], -d.wind[0], d.wind[1], -d.wind[1], 0, 0], 10) * 0.1
        self.asked.append(d)
        return other

    def __call__(self, errors):
        return super().__call__(errors) + self.offset


def test_dagger_on_disturbed_plants_labels_each_plant_with_its_own_teacher(reference_orbit, tmp_path):
    gain = np.random.default_rng(4).normal(size=(60, 12)) * 0.05
    gain = (gain.reshape(10, 6, 12) - gain.reshape(10, 6, 12).mean(0)).reshape(60, 12)
    asked: list[Disturbance] = []
    box = SteadyDisturbanceBox(horizontal_wind_max=0.05, thorax_mass_range=0.02)
    demos = _integral_demos(reference_orbit)
    learner = DAgger(expert=KnowingExpert(gain, asked), orbit=reference_orbit, hidden=4, iterations=1, periods=2,
                     n_directions=2, perturbation_scales=(0.1,), trainer=BayesianLMTrainer(epochs=2),
                     steps_per_period=20, disturbances=box, n_disturbances=2, expert_knows_disturbance=True)
    policy, hist = learner.train(demos, rng=np.random.default_rng(7), progress=False, checkpoint_dir=tmp_path / "pr")
    assert len(asked) == 2 and asked[0] != asked[1]
    # a rerun resumes from the progress (the aggregated [e, z] pairs and the rng) to the same policy
    again, _ = learner.train(demos, rng=np.random.default_rng(7), progress=False, checkpoint_dir=tmp_path / "pr")
    assert len(asked) == 2  # no new labels
    x = np.random.default_rng(0).normal(size=(5, 15))
    np.testing.assert_array_equal(again(x), policy(x))
    rec = hist.final
    assert rec["candidates"] == 2 * 2 and rec["labelled"] == rec["in_ball"] > 0
    assert rec["n_pairs_after"] == len(demos) + rec["labelled"]
    assert policy.controller_state == ErrorIntegral()
    hp = policy.hyperparameters
    assert hp["disturbances"] == box.to_dict() and hp["expert_knows_disturbance"] is True
    # the paper's DAgger records none of it
    plain = DAgger(expert=KnowingExpert(gain, []), orbit=reference_orbit, iterations=1)
    assert "disturbances" not in plain.hyperparameters()
    with pytest.raises(ValueError, match="belong to disturbances"):
        DAgger(expert=KnowingExpert(gain, []), orbit=reference_orbit, n_disturbances=3)
    with pytest.raises(TypeError, match="knowing"):
        DAgger(expert=LinearFeedbackExpert(gain), orbit=reference_orbit, disturbances=box, expert_knows_disturbance=True)
