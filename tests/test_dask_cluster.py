"""Work on a Dask cluster (``--scheduler``) gives what this process and the local pool give: the
Monte-Carlo evaluation (also resumed from a parts folder) and the DAgger/DART expert labels, on a
``LocalCluster`` bound to 127.0.0.1 (one in-process worker thread, so nothing to spawn)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fwuav_drake.executors import check_scheduler, open_executor

FIELDS = ("errors", "status", "diverged_period", "clipped_periods")


@pytest.fixture(scope="module")
def scheduler():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, host="127.0.0.1", protocol="tcp://",
                      dashboard_address="127.0.0.1:0") as cluster:
        yield cluster.scheduler_address


@pytest.fixture(scope="module")
def few(reference_orbit):
    from learn.evaluation import evaluation_initial_conditions

    return evaluation_initial_conditions(reference_orbit).kept_only().subsample(3)


def _same(a, b) -> None:
    for k in FIELDS:
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


def test_open_executor_places_tasks_and_reports_its_width(scheduler):
    assert scheduler.startswith("tcp://127.0.0.1:")
    with open_executor(workers=1) as none:
        assert none is None  # one worker, no scheduler: the caller works in this process
    with open_executor(workers=3, scheduler=scheduler) as ex:  # workers is ignored with a scheduler
        assert ex.n_parallel == 1 and ex.where == scheduler
        assert [f.result() for f in [ex.submit(pow, 2, k) for k in range(4)]] == [1, 2, 4, 8]
    with pytest.raises(ValueError, match="workers"):
        with open_executor(workers=0):
            pass


def test_unreachable_scheduler_is_one_clear_line():
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(RuntimeError, match="cannot connect to the Dask scheduler at 'tcp://127.0.0.1:1'"):
            check_scheduler("tcp://127.0.0.1:1")


def test_evaluation_on_the_cluster_equals_this_process_and_the_pool(reference_orbit, few, scheduler, tmp_path):
    from learn.evaluation import ClosedLoopConfig, LinearPolicy, MeasurementNoise, run_evaluation

    cfg = ClosedLoopConfig(periods=2, noise=MeasurementNoise(scale=1e-2))
    policy = LinearPolicy(gain=np.random.default_rng(1).normal(0, 0.05, (60, 12)))
    kw = dict(chunk_size=2, progress=False)
    serial = run_evaluation(policy, reference_orbit, few, cfg, rng=np.random.default_rng(3), **kw)
    pooled = run_evaluation(policy, reference_orbit, few, cfg, rng=np.random.default_rng(3), workers=2, **kw)
    dask = run_evaluation(policy, reference_orbit, few, cfg, rng=np.random.default_rng(3), scheduler=scheduler, **kw)
    _same(dask, serial)
    _same(dask, pooled)
    assert dask.metadata["scheduler"] == scheduler and dask.metadata["workers"] == 1
    assert dask.metadata["digest"] == serial.metadata["digest"] and json.dumps(dask.metadata)
    # resume: the finished chunks of a local run are kept, the missing one is computed on the cluster
    parts = tmp_path / "parts"
    run_evaluation(policy, reference_orbit, few, cfg, rng=np.random.default_rng(3), parts_dir=parts, **kw)
    (parts / "chunk_000002.npz").unlink()
    resumed = run_evaluation(policy, reference_orbit, few, cfg, rng=np.random.default_rng(3), parts_dir=parts,
                             scheduler=scheduler, checkpoint_every=1, **kw)
    assert resumed.metadata["chunks_reused"] == 1
    _same(resumed, serial)
    assert sorted(p.name for p in parts.iterdir()) == ["chunk_000000.npz", "chunk_000002.npz", "manifest.json"]


def test_resume_keeps_the_recorded_chunk_size_when_none_is_given(reference_orbit, few, tmp_path):
    from learn.evaluation import ClosedLoopConfig, LinearPolicy, run_evaluation

    policy = LinearPolicy(gain=np.random.default_rng(1).normal(0, 0.05, (60, 12)))
    cfg = ClosedLoopConfig(periods=1)
    parts = tmp_path / "parts"
    first = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=1, parts_dir=parts, progress=False)
    (parts / "chunk_000001.npz").unlink()
    # the automatic size would be 3 here: the folder's 1 is kept, so the result is the same bit for bit
    again = run_evaluation(policy, reference_orbit, few, cfg, parts_dir=parts, progress=False)
    assert again.metadata["chunk_size"] == 1 and again.metadata["chunks_reused"] == 2
    _same(again, first)


def test_torch_policy_evaluates_on_the_cluster(reference_orbit, few, scheduler):
    from learn.algorithms import BC
    from learn.demonstrations import synthetic_demonstrations
    from learn.evaluation import ClosedLoopConfig, run_evaluation

    demos = synthetic_demonstrations(np.random.default_rng(0), n_expert=60, n_zero=10, metadata={
        "variant": "reference", "orbit": reference_orbit.fingerprint(), "scales": reference_orbit.scales.tolist()})
    policy, _ = BC(hidden=4).train(demos, rng=np.random.default_rng(0), progress=False)
    cfg = ClosedLoopConfig(periods=1)
    here = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=3, progress=False)
    there = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=3, scheduler=scheduler, progress=False)
    _same(there, here)


def _fast_mpc():
    from expert.mpc import MPCConfig

    # the reduced MPC of tests/test_dataset.py: accepted from small perturbations in about a second
    return MPCConfig(solver="sqp", major_iterations_limit=8, steps_per_period=20, major_feasibility_tolerance=0.05,
                     max_defect=0.05)


def _demos(orbit):
    from learn.demonstrations import synthetic_demonstrations

    return synthetic_demonstrations(np.random.default_rng(0), n_expert=60, n_zero=10, metadata={
        "variant": "reference", "orbit": orbit.fingerprint(), "scales": orbit.scales.tolist()})


def test_expert_labels_on_the_cluster_equal_this_process(reference_orbit, scheduler):
    from expert.expert_policy import ExpertPolicy
    from expert.mpc_dataset import sample_initial_conditions

    X = sample_initial_conditions(reference_orbit, 2, 5)
    here = ExpertPolicy(orbit=reference_orbit, config=_fast_mpc(), seed=3).label(X)
    with open_executor(workers=1, scheduler=scheduler) as ex:
        there = ExpertPolicy(orbit=reference_orbit, config=_fast_mpc(), seed=3, executor=ex).label(X)
    for k in ("slopes", "accepted", "cost"):
        assert np.array_equal(getattr(here, k), getattr(there, k)), k
    assert here.status == there.status


@pytest.mark.parametrize("algorithm", ["dagger", "dart"])
def test_dagger_dart_labels_on_the_cluster_equal_this_process(algorithm, reference_orbit, scheduler, tmp_path):
    """The aggregated data (every accepted MPC label) and the policy of a DAgger/DART run whose
    expert labels on the cluster are those of the run labelling in this process."""
    import torch

    from expert.expert_policy import ExpertPolicy
    from learn.algorithms import DART, DAgger
    from learn.demonstrations import load_demonstrations
    from learn.trainers import BayesianLMTrainer

    cls = {"dagger": DAgger, "dart": DART}[algorithm]
    extra = {"label_radius": 1e3} if algorithm == "dagger" else {}
    demos = _demos(reference_orbit)
    runs = {}
    for name in ("here", "there"):
        with open_executor(workers=1, scheduler=scheduler if name == "there" else None) as ex:
            expert = ExpertPolicy(orbit=reference_orbit, config=_fast_mpc(), executor=ex, seed=0, strict=False)
            learner = cls(expert=expert, orbit=reference_orbit, hidden=4, trainer=BayesianLMTrainer(epochs=3),
                          iterations=1, periods=1, n_directions=1, perturbation_scales=(0.01,), steps_per_period=20,
                          **extra)
            policy, hist = learner.train(demos, rng=np.random.default_rng(0), progress=False,
                                         checkpoint_dir=tmp_path / name)
        runs[name] = (load_demonstrations(tmp_path / name / "aggregated.npz"), policy, hist.final)
    (d_here, p_here, r_here), (d_there, p_there, r_there) = runs["here"], runs["there"]
    assert r_here["labelled"] == r_there["labelled"] == 1  # the MPC labelled the one candidate
    assert np.array_equal(d_here.inputs, d_there.inputs) and np.array_equal(d_here.targets, d_there.targets)
    for a, b in zip(p_here.network.parameters(), p_there.network.parameters()):
        assert torch.equal(a, b)


def test_train_cli_takes_the_scheduler(reference_orbit, scheduler, tmp_path, capsys):
    """``fwuav train dart --scheduler``: the expert labels on the cluster, the policy is the in-process one's."""
    import torch

    from fwuav_drake.cli import main
    from learn.checkpoints import load_policy
    from learn.demonstrations import save_demonstrations

    data = save_demonstrations(_demos(reference_orbit), tmp_path / "demos.npz")
    args = ["train", "dart", "--data", str(data), "--hidden", "4", "--epochs", "2", "--iterations", "1",
            "--periods", "1", "--directions", "1", "--mpc-steps-per-period", "20",
            "--mpc-iterations", "3", "--no-progress"]
    nets = []
    for name, flags in (("here", []), ("there", ["--scheduler", scheduler])):
        assert main([*args, "--out", str(tmp_path / f"{name}.pt"), *flags]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["wall_expert_s"] > 0  # the expert was asked
        nets.append(load_policy(tmp_path / f"{name}.pt").network)
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        assert torch.equal(a, b)


def test_scheduler_with_bc_is_refused_in_one_line(tmp_path, capsys):
    from fwuav_drake.cli import main

    rc = main(["train", "bc", "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "p.pt"),
               "--scheduler", "tcp://127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--scheduler" in err and "bc has none" in err


def test_pipeline_evaluation_stages_on_the_cluster_equal_the_local_ones(scheduler, tmp_path, capsys):
    """``fwuav pipeline --scheduler``: evaluation and noise stages recomputed on the cluster give the
    local run's errors; an unreachable scheduler is refused in one line before any stage."""
    import dask

    from fwuav_drake.cli import main
    from learn.evaluation import EvaluationResult

    work = tmp_path / "work"
    args = ["pipeline", "--tiny", "--variant", "reference", "--methods", "bc", "--workdir", str(work), "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    local = {n: EvaluationResult.load(work / "reference" / f"{n}-bc" / f"{n}.npz") for n in ("eval", "noise")}
    for n in local:
        (work / "reference" / f"{n}-bc" / f"{n}.npz").unlink()  # these two stages run again
    assert main([*args, "--scheduler", scheduler]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    ran = {s["name"] for s in summary["stages"] if s["status"] == "run"}
    assert {"eval-bc", "noise-bc"} <= ran and "train-bc" not in ran
    for n, res in local.items():
        there = EvaluationResult.load(work / "reference" / f"{n}-bc" / f"{n}.npz")
        assert there.metadata["scheduler"] == scheduler
        _same(there, res)
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        rc = main([*args, "--workdir", str(tmp_path / "other"), "--scheduler", "tcp://127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "cannot connect to the Dask scheduler" in err
    assert not (tmp_path / "other").exists()


def test_evaluate_cli_takes_the_scheduler(scheduler, tmp_path, capsys):
    from fwuav_drake.cli import main
    from learn.evaluation import EvaluationResult

    args = ["evaluate", "policy", "--policy", "zero", "--variant", "reference", "--n-ics", "3", "--periods", "1",
            "--chunk-size", "2", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "here.npz")]) == 0
    assert main([*args, "--out", str(tmp_path / "there.npz"), "--scheduler", scheduler]) == 0
    capsys.readouterr()
    here, there = (EvaluationResult.load(tmp_path / f"{n}.npz") for n in ("here", "there"))
    _same(there, here)
    assert there.metadata["scheduler"] == scheduler and "scheduler" not in here.metadata
