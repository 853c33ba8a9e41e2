"""Ensemble policies (learn.ensemble): the mean of independently trained BC/COIL networks."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch

from learn.algorithms import BC, COIL
from learn.checkpoints import load_policy, read_policy_metadata, save_policy
from learn.demonstrations import save_demonstrations, synthetic_demonstrations
from learn.ensemble import EnsembleLearner, EnsembleNet
from learn.trainers import BayesianLMTrainer, torch_threads


@pytest.fixture(autouse=True)
def _one_torch_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def demos(reference_orbit):
    meta = {"variant": reference_orbit.variant, "orbit": reference_orbit.fingerprint(),
            "scales": reference_orbit.scales.tolist()}
    return synthetic_demonstrations(np.random.default_rng(0), n_expert=160, n_zero=20, metadata=meta)


@pytest.fixture(scope="module")
def coil_ensemble(demos):
    learner = EnsembleLearner(learner=COIL(hidden=6, iterations=1, trainer=BayesianLMTrainer(epochs=4)), members=3)
    return learner.train(demos, rng=np.random.default_rng(5), progress=False)


def test_the_policy_is_the_mean_of_its_members_and_keeps_coils_constraint(coil_ensemble, demos):
    policy, history = coil_ensemble
    members = policy.network.members
    assert policy.ensemble_members == 3 and policy.name == "coil-H6x3"
    x = demos.inputs[:9]
    with torch.no_grad():
        each = np.stack([m(torch.as_tensor(np.array(x))).numpy() for m in members])
    np.testing.assert_allclose(policy(x), each.mean(0), rtol=0, atol=1e-13)
    assert np.ptp(each, axis=0).max() > 1e-3  # the members differ (their own generators)
    assert policy.f0_norm() < 1e-9  # the mean of f(0) = 0 networks
    assert [r["member"] for r in history.records] == [0, 1, 2, "mean"]
    assert history.final["f0_norm"] == pytest.approx(policy.f0_norm(), abs=1e-12)
    assert policy.hyperparameters["ensemble_members"] == 3


def test_same_seed_same_ensemble_other_seed_other(demos):
    def train(seed):
        learner = EnsembleLearner(learner=BC(hidden=5, trainer=BayesianLMTrainer(epochs=3)), members=2)
        return learner.train(demos, rng=np.random.default_rng(seed), progress=False)[0](demos.inputs[:5])

    np.testing.assert_array_equal(train(1), train(1))
    assert not np.allclose(train(1), train(2))


def test_checkpoint_round_trip_and_version(coil_ensemble, demos, reference_orbit, tmp_path):
    policy, _ = coil_ensemble
    path = save_policy(policy, tmp_path / "ens.pt")
    back = load_policy(path, orbit=reference_orbit)
    np.testing.assert_array_equal(back(demos.inputs[:11]), policy(demos.inputs[:11]))
    meta = read_policy_metadata(path)
    assert meta["format_version"] == 4 and meta["kind"] == "ensemble" and meta["ensemble_members"] == 3
    assert meta["n_parameters"] == policy.network.n_parameters == 3 * policy.network.members[0].n_parameters
    # a single network: kind network, with no ensemble key
    single, _ = BC(hidden=5, trainer=BayesianLMTrainer(epochs=2)).train(demos, rng=np.random.default_rng(0), progress=False)
    meta1 = read_policy_metadata(save_policy(single, tmp_path / "one.pt"))
    assert meta1["kind"] == "network" and "ensemble_members" not in meta1


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.pop("ensemble_members"), "needs ensemble_members >= 2"),
    (lambda p: p.update(ensemble_members=1), "needs ensemble_members >= 2"),
    (lambda p: p.update(kind="network"), "ensemble_members in a network checkpoint"),
    (lambda p: (p.pop("kind"), p.update(format_version=1)), "ensemble_members in a network checkpoint"),
    (lambda p: p.update(kind="forest"), "is a policy of kind 'forest', which no installed package provides"),
    (lambda p: p.pop("kind"), "has format_version 4 and kind None"),
])
def test_a_mangled_ensemble_checkpoint_is_refused_in_one_line(coil_ensemble, tmp_path, edit, message):
    path = save_policy(coil_ensemble[0], tmp_path / "ens.pt")
    payload = torch.load(path, weights_only=True)
    edit(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match=message) as err:
        load_policy(path)
    assert "\n" not in str(err.value)


def test_bad_ensembles_are_refused(demos):
    with pytest.raises(ValueError, match="members >= 2"):
        EnsembleLearner(learner=BC(hidden=4), members=1)
    with pytest.raises(ValueError, match="bc or coil or dagger or dart"):
        EnsembleLearner(learner=object(), members=2)
    with pytest.raises(ValueError, match="checkpoint_dir is for dagger/dart"):
        EnsembleLearner(learner=BC(hidden=4), members=2).train(demos, rng=np.random.default_rng(0), checkpoint_dir="x")
    net = BC(hidden=4)._network(demos)
    with pytest.raises(ValueError, match="one architecture"):
        EnsembleNet([net, BC(hidden=5)._network(demos)])
    with pytest.raises(ValueError, match="members >= 2"):
        EnsembleNet([net])


def test_an_ensemble_flies_as_a_drake_controller(coil_ensemble, reference_orbit):
    from fwuav_drake.systems import PeriodicPolicyController

    controller = coil_ensemble[0].as_controller(reference_orbit, steps_per_period=20)
    assert isinstance(controller, PeriodicPolicyController)


def test_train_cli_ensemble(demos, tmp_path, capsys):
    from fwuav_drake.cli import main

    data = save_demonstrations(demos, tmp_path / "d.npz")
    out = tmp_path / "e.pt"
    assert main(["lab", "train", "bc", "--data", str(data), "--hidden", "4", "--epochs", "2", "--ensemble", "2",
                 "--out", str(out), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["ensemble_members"] == 2 and read_policy_metadata(out)["ensemble_members"] == 2
    capsys.readouterr()
    assert main(["lab", "train", "bc", "--data", str(data), "--ensemble", "1", "--out", str(out)]) == 2
    assert "--ensemble: expected an integer >= 2, got 1" in capsys.readouterr().err
    assert main(["lab", "train", "coil", "--data", str(data), "--ensemble", "3", "--error-integral", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no --error-integral" in err and len(err.strip().splitlines()) == 1


def test_a_dagger_ensemble_reuses_the_plain_runs_labels_and_fits_the_aggregated_data(demos, reference_orbit, tmp_path):
    from learn.experts import LinearFeedbackExpert
    from learn.interactive_learners import DAgger
    from learn.learning_progress import aggregated_demonstrations

    K = np.random.default_rng(4).normal(size=(60, 12)) * 0.05
    K = (K.reshape(10, 6, 12) - K.reshape(10, 6, 12).mean(0)).reshape(60, 12)
    calls = []

    class Counting(LinearFeedbackExpert):
        def __call__(self, *a, **k):
            calls.append(1)
            return super().__call__(*a, **k)

    def dagger():
        return DAgger(expert=Counting(K, name="stand-in"), orbit=reference_orbit, hidden=5,
                      trainer=BayesianLMTrainer(epochs=2), iterations=2, periods=1, n_directions=2,
                      perturbation_scales=(0.05,), steps_per_period=20, label_radius=50.0)

    plain, _ = dagger().train(demos, rng=np.random.default_rng(3), progress=False, checkpoint_dir=tmp_path / "p")
    n_calls = len(calls)
    assert n_calls > 0
    with pytest.raises(ValueError, match="needs the run's checkpoint_dir"):
        EnsembleLearner(learner=dagger(), members=2).train(demos, rng=np.random.default_rng(3), progress=False)
    ens, history = EnsembleLearner(learner=dagger(), members=2).train(demos, rng=np.random.default_rng(3), progress=False,
                                                                       checkpoint_dir=tmp_path / "p")
    assert len(calls) == n_calls  # the finished run is resumed: no new expert label
    aggregated = aggregated_demonstrations(tmp_path / "p")
    assert len(aggregated) > len(demos) and ens.dataset_fingerprint == aggregated.fingerprint
    assert ens.algorithm == "dagger" and ens.ensemble_members == 2 and ens.network.hidden == 5
    assert [r["member"] for r in history.records][-3:] == [0, 1, "mean"] and history.records[0]["member"] == "run"
    assert history.final["n_pairs"] == len(aggregated)
