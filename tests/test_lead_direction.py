"""The lead-direction head (learn.lead_direction): the leading consequence direction against simulated
periods, the exact merge of the head into one network, and the learner's seeding and round trip."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.orbit import shipped_orbit
from fwuav_drake.slope_policies import project_zero_sum
from fwuav_drake.tracking import normalised_error
from learn.algorithms import BC, COIL
from learn.checkpoints import load_policy, save_policy
from learn.ensemble import EnsembleLearner
from learn.lead_direction import (LeadDirection, LeadDirectionHeadLearner, lead_direction_targets,
                                  leading_consequence_direction, merge_lead_direction_head)
from learn.learned_policy import LearnedPolicy
from learn.network import Architecture, CascadeForwardNet
from learn.trainers import BayesianLMTrainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def orbit(cg4_orbit):
    return cg4_orbit


@pytest.fixture(scope="module")
def lead(orbit):
    return leading_consequence_direction(orbit)


@pytest.fixture(scope="module")
def demos(cg4_synthetic_demos):
    return cg4_synthetic_demos


def _period_error_norms(orbit, slopes):
    """``||e||`` one period after ``X_d`` under raw slopes (B, 60), with the evaluator's zero-sum projection."""
    s = PeriodSettings(steps_per_period=orbit.steps_per_period, zero_sum_projection=True, clip=False)
    n = slopes.shape[0]
    out = advance_period(orbit.model(), np.repeat(orbit.X0[None], n, 0), np.zeros((n, 6)), period_index=0, settings=s,
                         reference_state=orbit.X0, scales=orbit.scales, slopes=slopes)
    return np.linalg.norm(normalised_error(out.X, orbit.X0, orbit.scales), axis=1)


def test_the_leading_direction_is_the_costliest_slope_error_in_simulated_periods(orbit, lead):
    v = lead.direction
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(project_zero_sum(v[None])[0], v, atol=1e-12)  # the evaluator keeps it whole
    assert v[np.argmax(np.abs(v))] > 0 and lead.singular_values[0] > 5 * lead.singular_values[1]
    # independent of the central differences inside: whole periods under small slope errors, +-, along v
    # and along random zero-sum directions orthogonal to it
    rng = np.random.default_rng(5)
    u = project_zero_sum(rng.normal(size=(6, 60)))
    u -= (u @ v)[:, None] * v
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    eps = 0.01
    dirs = np.vstack([v, u])
    base = _period_error_norms(orbit, np.zeros((1, 60)))[0]
    norms = _period_error_norms(orbit, np.vstack([eps * dirs, -eps * dirs]))
    gain = 0.5 * (norms[:7] + norms[7:]) - base
    assert gain[0] == pytest.approx(eps * lead.singular_values[0], rel=0.1)
    assert gain[0] > 4 * gain[1:].max()


def _configured_net(hidden, x, y, seed):
    net = CascadeForwardNet(Architecture(hidden=hidden)).configure(x, y)
    return net.initialise(torch.Generator().manual_seed(seed))


def _policy(net, orbit):
    return LearnedPolicy(net, scales=orbit.scales, variant=orbit.variant, orbit=orbit.fingerprint(), algorithm="coil")


def test_the_merged_network_is_the_projected_sum_exactly(orbit, lead, demos, tmp_path):
    x, y = demos.inputs, demos.targets
    main = _policy(_configured_net(7, x, y, 1), orbit)
    head = _policy(_configured_net(4, x, lead_direction_targets(demos, lead).targets, 2), orbit)
    merged = merge_lead_direction_head(main, head, lead)
    assert merged.network.hidden == 11 and merged.name == "coil-H11"
    e = np.random.default_rng(2).normal(size=(300, 12))
    P = lead.projector
    np.testing.assert_allclose(merged(e), main(e) @ (np.eye(60) - P) + head(e) @ P, rtol=0, atol=1e-11 * np.abs(main(e)).max())
    assert merged.hyperparameters["lead_direction_head"]["direction_sha256"] == lead.sha256
    save_policy(merged, tmp_path / "m.pt")
    back = load_policy(tmp_path / "m.pt")
    np.testing.assert_array_equal(back(e), merged(e))


def test_merge_refuses_mismatched_parts_in_one_line(orbit, lead, demos):
    x, y = demos.inputs, demos.targets
    main = _policy(_configured_net(5, x, y, 1), orbit)
    other_inputs = _policy(_configured_net(5, x[:100], y[:100], 2), orbit)
    with pytest.raises(ValueError, match=r"^the head's input scaling \(input_min\) differs"):
        merge_lead_direction_head(main, other_inputs, lead)
    wrong_variant = LearnedPolicy(_configured_net(5, x, y, 3), scales=orbit.scales, variant="consistent", algorithm="coil")
    with pytest.raises(ValueError, match=r"^the head was trained for the 'consistent' variant"):
        merge_lead_direction_head(main, wrong_variant, lead)
    foreign = LeadDirection(direction=lead.direction, singular_values=lead.singular_values,
                            orbit=shipped_orbit("consistent").fingerprint())
    with pytest.raises(ValueError, match=r"^the leading direction belongs to another orbit"):
        merge_lead_direction_head(main, main, foreign)


def test_coil_with_a_head_keeps_f0_and_one_seed_gives_one_policy(orbit, lead, demos, tmp_path):
    trainer = BayesianLMTrainer(epochs=3)
    learner = EnsembleLearner(learner=COIL(hidden=12, trainer=trainer, iterations=1), members=2)
    head = LeadDirectionHeadLearner(learner=learner, lead=lead)
    policy, history = head.train(demos, rng=np.random.default_rng(4), progress=False)
    assert policy.ensemble_members == 2 and policy.network.hidden == 24
    assert policy.f0_norm() < 1e-9  # COIL's constraint carries over
    assert history.final["stage"] == "lead-direction merge" and history.final["head_wall_s"] > 0
    phases = [v for k, v in history.totals.items() if k.startswith("wall_") and k != "wall_s"]
    assert phases and sum(phases) <= history.totals["wall_s"]  # both fits' phases, none counted twice
    again, _ = head.train(demos, rng=np.random.default_rng(4), progress=False)
    e = np.random.default_rng(6).normal(size=(50, 12))
    np.testing.assert_array_equal(again(e), policy(e))
    # the main fit alone with the same seed, then attach: the same policy (the pipeline's path)
    main, _ = learner.train(demos, rng=np.random.default_rng(4), progress=False)
    attached, _ = head.attach(main, demos, rng=np.random.default_rng(4), progress=False)
    np.testing.assert_array_equal(attached(e), policy(e))
    P = lead.projector
    np.testing.assert_allclose(policy(e) @ (np.eye(60) - P), main(e) @ (np.eye(60) - P), atol=1e-10)
    assert np.abs((policy(e) - main(e)) @ lead.direction).max() > 1e-6  # the head flies the leading direction
    save_policy(policy, tmp_path / "p.pt")
    np.testing.assert_array_equal(load_policy(tmp_path / "p.pt")(e), policy(e))


def test_the_head_refuses_other_learners_orbits_and_data(orbit, lead, demos):
    with pytest.raises(ValueError, match=r"^a lead-direction head completes the fits of bc or coil, got 'dagger'"):
        LeadDirectionHeadLearner(learner=type("L", (), {"name": "dagger", "train": lambda self: None})(), lead=lead)
    head = LeadDirectionHeadLearner(learner=BC(hidden=3, trainer=BayesianLMTrainer(epochs=1)), lead=lead)
    foreign = replace(demos, metadata={**demos.metadata, "orbit": shipped_orbit("consistent").fingerprint()})
    with pytest.raises(ValueError, match=r"^the leading direction belongs to another orbit than the demonstrations"):
        head.train(foreign, rng=np.random.default_rng(0), progress=False)
    main, _ = BC(hidden=3, trainer=BayesianLMTrainer(epochs=1)).train(demos, rng=np.random.default_rng(0), progress=False)
    fewer = replace(demos, inputs=demos.inputs[:100], targets=demos.targets[:100], is_zero_pair=demos.is_zero_pair[:100])
    with pytest.raises(ValueError, match=r"^the main policy was trained on other demonstrations"):
        head.attach(main, fewer, rng=np.random.default_rng(0), progress=False)


def test_train_lead_head_flag_makes_the_merged_policy(orbit, lead, demos, tmp_path, capsys):
    import json

    from fwuav_drake.cli import main
    from learn.demonstrations import save_demonstrations

    save_demonstrations(demos, tmp_path / "d.npz")
    out = tmp_path / "p.pt"
    args = ["lab", "train", "bc", "--data", str(tmp_path / "d.npz"), "--hidden", "4", "--epochs", "2", "--seed", "3", "--no-progress"]
    assert main(args + ["--out", str(out), "--lead-head"]) == 0
    summary = json.loads(capsys.readouterr().out)
    policy = load_policy(out)
    assert policy.network.hidden == 8 and summary["n_parameters"] == policy.network.n_parameters
    assert policy.hyperparameters["lead_direction_head"]["direction_sha256"] == lead.sha256
    plain = tmp_path / "plain.pt"
    assert main(args + ["--out", str(plain)]) == 0
    capsys.readouterr()
    e = np.random.default_rng(1).normal(size=(20, 12))
    off = np.eye(60) - lead.projector  # off the leading direction it flies the plain fit of the same seed
    np.testing.assert_allclose(policy(e) @ off, load_policy(plain)(e) @ off, atol=1e-10)
