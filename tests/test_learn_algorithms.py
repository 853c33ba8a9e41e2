"""BC, COIL, DAgger, DART, policy files and the train/policy CLI (learn/)."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from learn.algorithms import BC, COIL, DART, DAgger
from learn.demonstrations import Demonstrations, load_demonstrations, save_demonstrations, synthetic_demonstrations
from learn.experts import LinearFeedbackExpert
from learn.learned_policy import LearnedPolicy
from learn.checkpoints import load_policy, read_policy_metadata, save_policy
from learn.rollout import initial_states, query_expert, rollout
from learn.trainers import BayesianLMTrainer, torch_threads


@pytest.fixture(autouse=True)
def _one_torch_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def orbit(reference_orbit):
    return reference_orbit


@pytest.fixture(scope="module")
def demos(orbit) -> Demonstrations:
    meta = {"variant": orbit.variant, "orbit": orbit.fingerprint(), "scales": orbit.scales.tolist()}
    return synthetic_demonstrations(np.random.default_rng(0), n_expert=160, n_zero=20, metadata=meta)


@pytest.fixture(scope="module")
def stand_in_expert():
    """A cheap stand-in for the MPC: linear feedback on the normalised error with zero-sum slopes
    (random gain, small enough to keep the slopes within the bound)."""
    K = np.random.default_rng(4).normal(size=(60, 12)) * 0.05
    K = (K.reshape(10, 6, 12) - K.reshape(10, 6, 12).mean(0)).reshape(60, 12)
    return LinearFeedbackExpert(K, name="stand-in")


def test_bc_returns_policy_with_history(demos):
    policy, hist = BC(hidden=6, trainer=BayesianLMTrainer(epochs=4)).train(demos, rng=np.random.default_rng(0), progress=False)
    assert isinstance(policy, LearnedPolicy) and policy.algorithm == "bc"
    rec = hist.final
    assert rec["n_pairs"] == len(demos) and rec["f0_norm"] == pytest.approx(policy.f0_norm())
    assert rec["train_mse"] > 0 and rec["wall_train_s"] > 0 and hist.totals["wall_s"] >= rec["wall_train_s"]
    out = policy(demos.inputs[:7])
    assert out.shape == (7, 60) and out.dtype == np.float64
    assert policy.variant == "reference" and policy.dataset_fingerprint == demos.fingerprint


def test_coil_history_and_projection(demos):
    coil = COIL(hidden=6, iterations=2, trainer=BayesianLMTrainer(epochs=6))
    policy, hist = coil.train(demos, rng=np.random.default_rng(1), progress=False)
    assert [r["stage"] for r in hist.records] == ["bc", "coil", "coil"]
    for r in hist.records[1:]:
        assert r["f0_norm_projected"] <= 1e-10
        assert r["fisher_samples"] == int(np.sum((np.linalg.norm(demos.inputs, axis=1) > 1) & ~demos.is_zero_pair))
        assert r["wall_projection_s"] > 0 and r["wall_fisher_s"] > 0
    assert policy.f0_norm() == pytest.approx(hist.final["f0_norm"])
    # same seed -> same policy
    policy2, _ = coil.train(demos, rng=np.random.default_rng(1), progress=False)
    assert torch.equal(policy.network.get_theta(), policy2.network.get_theta())


def test_coil_refit_from_the_projection_keeps_the_constraint_random_refit_does_not(demos):
    """Default re-fit starts at theta_z, where it fits Z exactly, so the returned network keeps
    f(0) = 0; the reference's random restart re-learns Z only approximately and loses it."""
    kw = dict(hidden=6, iterations=1, trainer=BayesianLMTrainer(epochs=6))
    _, warm = COIL(**kw).train(demos, rng=np.random.default_rng(1), progress=False)
    _, cold = COIL(refit_from_projection=False, **kw).train(demos, rng=np.random.default_rng(1), progress=False)
    assert warm.final["f0_norm"] <= 1e-8 and warm.records[-1]["mse_to_projected_targets"] <= 1e-12
    assert cold.final["f0_norm"] > 100 * warm.final["f0_norm"]
    assert cold.records[-1]["mse_to_projected_targets"] > 1e-8


def test_policy_save_load_roundtrip_bit_exact(demos, orbit, tmp_path):
    policy, _ = BC(hidden=5, trainer=BayesianLMTrainer(epochs=2)).train(demos, rng=np.random.default_rng(2), progress=False)
    path = save_policy(policy, tmp_path / "bc.pt")
    loaded = load_policy(path, orbit=orbit, variant="reference")
    for k, v in policy.network.state_dict().items():
        assert torch.equal(v, loaded.network.state_dict()[k]), k
    assert np.array_equal(loaded(demos.inputs), policy(demos.inputs))
    meta = read_policy_metadata(path)
    assert meta["algorithm"] == "bc" and meta["variant"] == "reference" and meta["n_parameters"] == 73 * 5 + 780
    assert meta["dataset_fingerprint"] == demos.fingerprint and meta["package_version"]
    assert meta["orbit"] == orbit.fingerprint() and meta["hyperparameters"]["trainer"]["epochs"] == 2
    # through the command-line spec loader
    from learn.checkpoints import load_any_policy as load_any

    assert np.array_equal(load_any(path)(demos.inputs[:3]), policy(demos.inputs[:3]))


def test_policy_load_refuses_mismatch_and_corruption(demos, orbit, tmp_path):
    policy, _ = BC(hidden=4, trainer=BayesianLMTrainer(epochs=1)).train(demos, rng=np.random.default_rng(3), progress=False)
    path = save_policy(policy, tmp_path / "p.pt")
    with pytest.raises(ValueError, match="'reference' model variant, not 'consistent'"):
        load_policy(path, variant="consistent")
    other = dict(orbit.fingerprint(), frequency=orbit.frequency * 1.01)
    with pytest.raises(ValueError, match="another orbit: its orbit frequency"):
        load_policy(path, orbit=other)
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"^not a policy checkpoint \(or corrupt\): "):
        load_policy(tmp_path / "trunc.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"^not a policy checkpoint \(or corrupt\): "):
        load_policy(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.pt")
    # tampered weights: a valid file whose checksum does not match
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["b2"] = payload["state_dict"]["b2"] + 1.0
    torch.save(payload, tmp_path / "tampered.pt")
    with pytest.raises(ValueError, match="checksum"):
        load_policy(tmp_path / "tampered.pt")


def test_demonstrations_file_roundtrip_and_validation(demos, tmp_path):
    p = save_demonstrations(demos, tmp_path / "d.npz")
    back = load_demonstrations(p)
    assert back.fingerprint == demos.fingerprint and back.metadata["variant"] == "reference"
    with pytest.raises(ValueError, match="holds no data set"):
        load_demonstrations(tmp_path)  # a directory without demonstrations.npz
    with pytest.raises(ValueError, match="zero pairs"):
        Demonstrations(inputs=np.ones((2, 12)), targets=np.zeros((2, 60)), is_zero_pair=np.array([True, False]))
    with pytest.raises(ValueError, match=r"\(N, 12\)"):
        Demonstrations(inputs=np.ones((2, 11)), targets=np.zeros((2, 60)))


def test_query_expert_interfaces():
    states = np.zeros((3, 18))
    errors = np.arange(36.0).reshape(3, 12)

    class StateExpert:
        wants_state = True

        def __call__(self, X):
            out = np.ones((X.shape[0], 60))
            out[1] = np.nan  # a failed solve
            return out

    s, ok = query_expert(StateExpert(), states, errors)
    assert ok.tolist() == [True, False, True] and np.all(s[ok] == 1)
    s, ok = query_expert(lambda e: e @ np.ones((12, 60)), states, errors)
    assert ok.all() and np.allclose(s[0], errors[0].sum())

    class Labeller:
        def label(self, X):
            return np.zeros((X.shape[0], 60)), np.array([True, True, False])

    assert query_expert(Labeller(), states, errors)[1].tolist() == [True, True, False]
    with pytest.raises(ValueError, match="expected \\(3, 60\\)"):
        query_expert(lambda e: np.zeros((3, 59)), states, errors)


def test_rollout_applies_zero_sum_and_clipping(orbit):
    model = orbit.model()
    X0 = initial_states(orbit, np.random.default_rng(0), n_directions=2, scales=(1.0,))
    raw = np.full((2, 60), 100.0)
    ro = rollout(model=model, orbit=orbit, controller=lambda X, e, p: raw[: len(X)], X0=X0, periods=1,
                 steps_per_period=20)
    assert np.allclose(ro.applied, 0.0)  # a constant raw output projects to zero
    raw2 = np.tile(np.repeat([50.0, -50.0], 30), (2, 1))
    ro = rollout(model=model, orbit=orbit, controller=lambda X, e, p: raw2[: len(X)], X0=X0, periods=1,
                 steps_per_period=20)
    seg = ro.applied.reshape(2, 1, 10, 6)
    assert np.allclose(seg.sum(2), 0.0, atol=1e-9) and np.max(np.abs(ro.applied)) <= 0.5 * orbit.frequency + 1e-12
    assert ro.states.shape == (2, 2, 18) and np.all(ro.alive)


def test_dagger_end_to_end_small_budget(demos, orbit, stand_in_expert):
    calls = {"n": 0}

    def counting_expert(e):
        calls["n"] += len(e)
        return stand_in_expert(e)

    dagger = DAgger(expert=counting_expert, orbit=orbit, hidden=6, trainer=BayesianLMTrainer(epochs=3), iterations=2,
                    periods=2, n_directions=2, perturbation_scales=(0.05, 0.01), steps_per_period=20,
                    label_radius=50.0)  # the synthetic-data net is no controller: widen the label ball
    tic = time.perf_counter()
    policy, hist = dagger.train(demos, rng=np.random.default_rng(0), progress=False)
    elapsed = time.perf_counter() - tic
    assert [r["iteration"] for r in hist.records] == [1, 2]
    r1, r2 = hist.records
    assert r1["candidates"] == 8 and r1["labelled"] == r1["in_ball"] <= 8
    assert r2["n_pairs"] == len(demos) + r1["labelled"]
    assert calls["n"] == r1["labelled"] + r2["labelled"] and calls["n"] > 0
    # the phase times are measured (positive), add up to the totals, and fit inside the call's own wall time
    phases = ("wall_expert_s", "wall_rollout_s", "wall_train_s")
    for r in hist.records:
        assert all(r[k] > 0 for k in phases), r
    for k in phases:
        assert hist.totals[k] == pytest.approx(sum(r.get(k, 0.0) for r in hist.records), rel=1e-12)
    assert sum(hist.totals[k] for k in phases) <= hist.totals["wall_s"] <= elapsed
    assert policy.algorithm == "dagger" and policy.network.hidden == 6


def test_dart_end_to_end_small_budget(demos, orbit, stand_in_expert):
    dart = DART(expert=stand_in_expert, orbit=orbit, hidden=5, trainer=BayesianLMTrainer(epochs=3), iterations=2,
                periods=2, n_directions=2, perturbation_scales=(0.5, 0.05), steps_per_period=20)
    policy, hist = dart.train(demos, rng=np.random.default_rng(0), progress=False)
    assert [r["stage"] for r in hist.records] == ["bc", "dart", "dart"]
    r1 = hist.records[1]
    assert r1["labelled"] == r1["candidates"] == 8  # the stand-in never rejects
    assert r1["noise_trace"] > 0 and r1["n_pairs"] == len(demos) + 8
    # the labels are the clean expert at the period-start errors
    policy2, hist2 = dart.train(demos, rng=np.random.default_rng(0), progress=False)
    assert torch.equal(policy.network.get_theta(), policy2.network.get_theta())


def test_interactive_refuses_foreign_data(demos, orbit, stand_in_expert):
    bad = Demonstrations(inputs=demos.inputs, targets=demos.targets, is_zero_pair=demos.is_zero_pair,
                         metadata=dict(demos.metadata, variant="consistent"))
    with pytest.raises(ValueError, match="'consistent' variant"):
        DAgger(expert=stand_in_expert, orbit=orbit, iterations=1).train(bad, rng=np.random.default_rng(0), progress=False)


def test_cli_train_and_policy_info(demos, orbit, tmp_path, capsys):
    from fwuav_drake.cli import main
    from fwuav_drake.orbit import save_orbit

    save_demonstrations(demos, tmp_path / "data" / "demonstrations.npz")
    orbit_path = save_orbit(orbit, tmp_path / "orbit.json")
    out = tmp_path / "policy.pt"
    rc = main(["train", "bc", "--data", str(tmp_path / "data"), "--orbit", str(orbit_path), "--seed", "3",
               "--out", str(out), "--hidden", "4", "--epochs", "2", "--no-progress"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("f0_norm", "train_mse", "n_pairs", "wall_s"):
        assert key in summary
    assert summary["n_pairs"] == len(demos)
    rc = main(["policy", "info", str(out)])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and info["algorithm"] == "bc" and info["variant"] == "reference"
    assert info["dataset_fingerprint"] == demos.fingerprint


@pytest.fixture(scope="module")
def fast_mpc_expert(orbit):
    """The real MPC expert with a reduced budget (20 steps per period, 5 major iterations, one attempt)."""
    mpc = pytest.importorskip("expert.expert_policy")
    from expert.mpc import MPCConfig

    return mpc.ExpertPolicy(orbit=orbit, config=MPCConfig(steps_per_period=20, major_iterations_limit=5, attempts=1),
                            strict=False)


@pytest.mark.slow
def test_dagger_with_the_mpc_expert(demos, orbit, fast_mpc_expert):
    dagger = DAgger(expert=fast_mpc_expert, orbit=orbit, hidden=6, trainer=BayesianLMTrainer(epochs=3), iterations=1,
                    periods=1, n_directions=1, perturbation_scales=(0.01,), steps_per_period=20, label_radius=1e3)
    policy, hist = dagger.train(demos, rng=np.random.default_rng(0), progress=False)
    rec = hist.final
    assert rec["in_ball"] == 1 and rec["labelled"] in (0, 1)
    # expert time is reported on its own, next to (not inside) the training time
    assert rec["wall_expert_s"] > 0 and rec["wall_train_s"] > 0 and rec["wall_expert_s"] != rec["wall_train_s"]
    assert rec["n_pairs_after"] == len(demos) + rec["labelled"]


@pytest.mark.slow
def test_dart_with_the_mpc_expert(demos, orbit, fast_mpc_expert):
    dart = DART(expert=fast_mpc_expert, orbit=orbit, hidden=5, trainer=BayesianLMTrainer(epochs=3), iterations=1,
                periods=1, n_directions=1, perturbation_scales=(0.1,), steps_per_period=20)
    policy, hist = dart.train(demos, rng=np.random.default_rng(0), progress=False)
    rec = hist.final
    assert rec["candidates"] == 1 and rec["labelled"] in (0, 1) and rec["wall_expert_s"] > 0
    assert rec["n_pairs"] == len(demos) + rec["labelled"]


@pytest.mark.parametrize("cls", [DAgger, DART], ids=["dagger", "dart"])
def test_interrupted_run_resumes_to_the_same_policy(cls, demos, orbit, stand_in_expert, tmp_path):
    class FlakyExpert:
        """The stand-in expert, interrupted (like a killed job) at its ``fail_at``-th call."""

        name = "stand-in"
        wants_state = False

        def __init__(self, fail_at=None):
            self.calls, self.fail_at = 0, fail_at

        def __call__(self, e):
            self.calls += 1
            if self.calls == self.fail_at:
                raise KeyboardInterrupt
            return stand_in_expert(e)

    kw = dict(orbit=orbit, hidden=5, trainer=BayesianLMTrainer(epochs=2), iterations=2, periods=1,
              n_directions=2, perturbation_scales=(0.05,), steps_per_period=20)
    if cls is DAgger:
        kw["label_radius"] = 50.0
    ref, ref_hist = cls(expert=FlakyExpert(), **kw).train(demos, rng=np.random.default_rng(5), progress=False)
    ckpt = tmp_path / "progress"
    with pytest.raises(KeyboardInterrupt):  # killed during the second iteration's expert calls
        cls(expert=FlakyExpert(fail_at=2), **kw).train(demos, rng=np.random.default_rng(5), progress=False,
                                                      checkpoint_dir=ckpt)
    saved = json.loads((ckpt / "progress.json").read_text())
    assert saved["iteration"] == 1 and saved["elapsed_s"] > 0
    resumed_expert = FlakyExpert()
    pol, hist = cls(expert=resumed_expert, **kw).train(demos, rng=np.random.default_rng(5), progress=False,
                                                       checkpoint_dir=ckpt)
    assert resumed_expert.calls == 1  # only the unfinished iteration asked the expert again
    # the total wall time covers the first process's finished iteration too, so it bounds the phases
    phases = sum(v for k, v in hist.totals.items() if k.startswith("wall_") and k != "wall_s")
    assert hist.totals["wall_s"] > saved["elapsed_s"] and hist.totals["wall_s"] >= phases
    assert torch.equal(pol.network.get_theta(), ref.network.get_theta())
    assert hist.final["n_pairs"] == ref_hist.final["n_pairs"]
    # a finished run resumes to the same policy without any expert call
    again = FlakyExpert(fail_at=1)
    pol2, _ = cls(expert=again, **kw).train(demos, rng=np.random.default_rng(5), progress=False, checkpoint_dir=ckpt)
    assert torch.equal(pol2.network.get_theta(), ref.network.get_theta())
    # another run's settings are refused
    with pytest.raises(ValueError, match="another run"):
        cls(expert=FlakyExpert(), **dict(kw, periods=2)).train(demos, rng=np.random.default_rng(5), progress=False,
                                                               checkpoint_dir=ckpt)


def test_saved_policy_flies_in_the_drake_diagram_like_the_batched_rollout(demos, orbit, tmp_path):
    """The checkpoint plugs into PeriodicPolicyController unchanged, and the Drake closed loop
    applies the same slopes and reaches the same states as the batched roll-out."""
    from fwuav_drake.systems import build_closed_loop, simulate_diagram

    policy, _ = BC(hidden=5, trainer=BayesianLMTrainer(epochs=3)).train(demos, rng=np.random.default_rng(8), progress=False)
    path = save_policy(policy, tmp_path / "bc.pt")
    X0 = initial_states(orbit, np.random.default_rng(1), n_directions=1, scales=(0.05,))
    K, P = 20, 2
    loaded = load_policy(path, orbit=orbit)
    traj = simulate_diagram(build_closed_loop(orbit=orbit, policy=loaded, steps_per_period=K), X0[0], periods=P,
                    record_every=K)
    ro = rollout(model=orbit.model(), orbit=orbit, controller=lambda X, e, p: loaded(e), X0=X0, periods=P,
                 steps_per_period=K)
    assert np.allclose(np.array(traj.parameters["applied_slopes"]), ro.applied[0], rtol=0, atol=1e-9)
    assert np.allclose(traj.X, ro.states[0], rtol=0, atol=1e-9)


def test_policy_as_controller(demos, orbit):
    from fwuav_drake.systems import PeriodicPolicyController

    policy, _ = BC(hidden=3, trainer=BayesianLMTrainer(epochs=1)).train(demos, rng=np.random.default_rng(0), progress=False)
    assert isinstance(policy.as_controller(orbit, steps_per_period=20), PeriodicPolicyController)
    policy.variant = "consistent"
    with pytest.raises(ValueError, match="'consistent' variant"):
        policy.as_controller(orbit)


@pytest.mark.slow
def test_coil_paper_sized_synthetic():
    """Paper settings (H = 36, 25 trainbr epochs, 5 iterations) on a paper-sized synthetic set."""
    data = synthetic_demonstrations(np.random.default_rng(0))
    _, bc = BC().train(data, rng=np.random.default_rng(0), progress=False)
    _, coil = COIL().train(data, rng=np.random.default_rng(0), progress=False)
    assert all(r["f0_norm_projected"] <= 1e-10 for r in coil.records[1:])
    assert coil.final["f0_norm"] < 0.25 * bc.final["f0_norm"]
    assert coil.final["train_mse"] < 2.0 * bc.final["train_mse"]


@pytest.mark.slow
def test_coil_on_the_committed_consistent_data_set():
    """The must-show figure: ||f(0)|| <= 1e-3 on the committed paper-sized `consistent` set."""
    from pathlib import Path

    from learn.demonstrations import load_training_set

    d = Path(__file__).resolve().parents[1] / "data" / "expert" / "consistent"
    if not (d / "manifest.json").exists():
        pytest.skip("data/expert/consistent is not committed yet")
    data = load_training_set(d)
    if not data.metadata.get("expert_dataset", {}).get("complete"):
        pytest.skip("data/expert/consistent is not complete yet")
    _, bc = BC().train(data, rng=np.random.default_rng(0), progress=False)
    _, coil = COIL().train(data, rng=np.random.default_rng(0), progress=False)
    print(f"COIL ||f(0)|| = {coil.final['f0_norm']:.3g} (paper 7e-4), MSE {coil.final['train_mse']:.4g} "
          f"vs BC {bc.final['train_mse']:.4g} (paper 0.0083 vs 0.0062), COIL wall {coil.totals['wall_s']:.1f} s")
    assert coil.final["f0_norm"] <= 1e-3  # (time is measured by `fwuav bench coil`, not asserted)
