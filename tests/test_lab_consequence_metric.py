"""Consequence-weighted fits (lab.consequence_metric): the metric against a simulated period, the
exact fold of the transform into the network, and what the weighting does to a fit."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.orbit import shipped_orbit
from fwuav_drake.slope_policies import project_zero_sum
from fwuav_drake.tracking import normalised_error
from learn.algorithms import BC, COIL
from learn.checkpoints import load_policy, save_policy
from lab.consequence_metric import ConsequenceWeightedLearner, consequence_metric, fold_output_transform
from learn.ensemble import EnsembleLearner
from learn.ensemble_net import EnsembleNet
from learn.network import Architecture, CascadeForwardNet
from learn.trainers import BayesianLMTrainer, normalised_mse

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def orbit(cg4_orbit):
    return cg4_orbit


@pytest.fixture(scope="module")
def metric(orbit):
    return consequence_metric(orbit, kappa=50.0)


@pytest.fixture(scope="module")
def demos(cg4_synthetic_demos):
    return cg4_synthetic_demos


def _one_period_errors(orbit, slopes):
    """Normalised errors one period after ``X_d`` under the given raw slopes (B, 60), the evaluator's
    zero-sum projection on and no clipping."""
    s = PeriodSettings(steps_per_period=orbit.steps_per_period, zero_sum_projection=True, clip=False)
    n = slopes.shape[0]
    out = advance_period(orbit.model(), np.repeat(orbit.X0[None], n, 0), np.zeros((n, 6)), period_index=0, settings=s,
                         reference_state=orbit.X0, scales=orbit.scales, slopes=slopes)
    return normalised_error(out.X, orbit.X0, orbit.scales)


def test_the_sensitivity_predicts_a_simulated_period(orbit, metric):
    # independent of the central differences inside: whole periods flown with small random slopes
    rng = np.random.default_rng(3)
    u = rng.normal(size=(4, 60)) * 0.01
    e = _one_period_errors(orbit, np.concatenate([np.zeros((1, 60)), u, -u]))
    linear = 0.5 * (e[1:5] - e[5:9])  # the odd part: the linear term up to third order
    # J is the exact derivative of the smooth piece the orbit lies on (period_map_jacobians' one home,
    # fwuav_drake.systems.period_map); the stations' lift switches make the response only piecewise
    # smooth, so J predicts small slopes' effect to ~4 % of its size (3.9 % here, 5.2 % at a fifth of
    # these slopes; the former 1e-2 rad/s secant did 2.1 %): plenty for a weighting
    np.testing.assert_allclose(linear, u @ metric.sensitivity.T, rtol=0, atol=5e-2 * np.abs(linear).max())
    # the slopes' per-channel means do nothing: the evaluator projects them away
    np.testing.assert_allclose(metric.sensitivity @ (np.eye(60) - project_zero_sum(np.eye(60))), 0, atol=1e-12)


def test_the_metric_weights_the_leading_direction_kappa_times(metric):
    T = metric.transform
    np.testing.assert_allclose(T, T.T, atol=0)
    M = T @ T
    _, s, Vt = np.linalg.svd(metric.sensitivity)
    assert s[0] > 5 * s[1]  # one dominant direction on the reference orbit
    assert Vt[0] @ M @ Vt[0] == pytest.approx(50.0, rel=1e-10)
    null = np.linalg.svd(metric.sensitivity, full_matrices=True)[2][-1]  # no consequence
    assert null @ M @ null == pytest.approx(1.0, abs=1e-10)
    assert np.linalg.eigvalsh(T).min() >= 1.0 - 1e-12


def test_the_fold_is_exact_for_a_network_and_an_ensemble(demos):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(60, 60))
    T = np.eye(60) + 0.2 * (A + A.T) / np.sqrt(60) + 2.0 * np.eye(60)
    x = np.array(demos.inputs[:25])
    for n_members in (1, 3):
        nets = []
        for i in range(n_members):
            net = CascadeForwardNet(Architecture(hidden=7, n_inputs=12)).configure(demos.inputs, demos.targets)
            nets.append(net.initialise(torch.Generator().manual_seed(i)))
        network = nets[0] if n_members == 1 else EnsembleNet(nets)
        with torch.no_grad():
            before = network(torch.as_tensor(x)).numpy() @ np.linalg.inv(T).T
        scale = CascadeForwardNet(Architecture(hidden=1, n_inputs=12)).configure(demos.inputs, 3 * demos.targets)
        fold_output_transform(network, np.linalg.inv(T), output_min=scale.output_min, output_gain=scale.output_gain)
        with torch.no_grad():
            after = network(torch.as_tensor(x)).numpy()
        np.testing.assert_allclose(after, before, rtol=0, atol=1e-12 * np.abs(before).max())
        for net in nets:  # the scaling asked for
            assert torch.equal(net.output_gain, scale.output_gain) and torch.equal(net.output_min, scale.output_min)


def test_a_weighted_fit_has_smaller_consequences_than_a_plain_one(orbit, demos):
    metric = consequence_metric(orbit, kappa=1000.0)
    trainer = BayesianLMTrainer(epochs=25)
    plain, _ = BC(hidden=6, trainer=trainer).train(demos, rng=np.random.default_rng(2), progress=False)
    weighted, history = ConsequenceWeightedLearner(learner=BC(hidden=6, trainer=trainer), metric=metric).train(
        demos, rng=np.random.default_rng(2), progress=False)
    J = metric.sensitivity
    x, y = demos.inputs, demos.targets
    consequence = {name: float(np.sqrt(np.mean(np.sum(((p(x) - y) @ J.T) ** 2, 1)))) for name, p in
                   (("plain", plain), ("weighted", weighted))}
    assert consequence["weighted"] < 0.85 * consequence["plain"], consequence  # measured 4.54 against 5.96
    rms = {name: float(np.sqrt(np.mean((p(x) - y) ** 2))) for name, p in (("plain", plain), ("weighted", weighted))}
    assert rms["weighted"] < 1.1 * rms["plain"], rms  # at little cost in the plain error (0.220 against 0.210)
    assert history.final["stage"] == "consequence fold"
    assert weighted.hyperparameters["consequence_metric"] == {"kappa": 1000.0, "transform_sha256": metric.sha256}
    assert weighted.dataset_fingerprint == demos.fingerprint
    # the normalised MSE of the folded fit is on the plain fit's scale: the same network scaling
    assert torch.equal(weighted.network.output_gain, plain.network.output_gain)
    assert history.final["train_mse"] == pytest.approx(normalised_mse(weighted.network, x, y), rel=1e-12)


def test_coil_keeps_its_constraint_and_the_checkpoint_round_trips(demos, metric, tmp_path):
    learner = EnsembleLearner(learner=ConsequenceWeightedLearner(
        learner=COIL(hidden=5, iterations=1, trainer=BayesianLMTrainer(epochs=3)), metric=metric), members=2)
    policy, _ = learner.train(demos, rng=np.random.default_rng(4), progress=False)
    assert policy.f0_norm() < 1e-9
    assert policy.hyperparameters["consequence_metric"]["kappa"] == 50.0
    path = save_policy(policy, tmp_path / "coil.pt")
    again = load_policy(path)
    np.testing.assert_array_equal(again(demos.inputs[:7]), policy(demos.inputs[:7]))


def test_bad_settings_are_refused_in_one_line(orbit, metric, demos):
    with pytest.raises(ValueError, match="kappa .* must be a number > 1"):
        consequence_metric(orbit, kappa=1.0)
    with pytest.raises(ValueError, match="wraps bc or coil, got 'dagger'"):
        ConsequenceWeightedLearner(learner=type("Run", (), {"name": "dagger"})(), metric=metric)
    with pytest.raises(TypeError, match="must be a ConsequenceMetric"):
        ConsequenceWeightedLearner(learner=BC(hidden=3), metric=np.eye(60))
    other = consequence_metric(shipped_orbit("consistent"), kappa=50.0)
    with pytest.raises(ValueError, match="another orbit than the demonstrations"):
        ConsequenceWeightedLearner(learner=BC(hidden=3), metric=other).train(demos, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="inverse transform must be a finite"):
        fold_output_transform(CascadeForwardNet(Architecture(hidden=3, n_inputs=12)), np.eye(59),
                              output_min=torch.zeros(60), output_gain=torch.ones(60))
    with pytest.raises(ValueError, match="60 positive gains"):
        fold_output_transform(CascadeForwardNet(Architecture(hidden=3, n_inputs=12)), np.eye(60),
                              output_min=torch.zeros(60), output_gain=torch.zeros(60))
