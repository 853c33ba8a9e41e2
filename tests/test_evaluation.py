"""The closed-loop evaluator: evaluation set, loop semantics against the plain integrator,
divergence handling, measurement noise, resumable chunked runs."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fwuav_drake.integrators import simulate_model
from fwuav_drake.tracking import normalised_error, perturb_states, weighted_error_norm
from learn.evaluation import (
    ClosedLoopConfig,
    EvaluationResult,
    LinearPolicy,
    MeasurementNoise,
    ZeroPolicy,
    evaluate_batch,
    evaluation_initial_conditions,
    run_evaluation,
    simulate_closed_loop,
    postprocess_slopes,
)
from learn.evaluation.closed_loop import DIVERGED_NONFINITE, DIVERGED_THRESHOLD, OK, POLICY_NONFINITE


@pytest.fixture(scope="module")
def ics(reference_orbit):
    return evaluation_initial_conditions(reference_orbit)


@pytest.fixture(scope="module")
def few(ics):
    return ics.kept_only().subsample(3)  # scales 5.6, 0.1 and 0.01


def test_matlab_stream_first_number():
    assert np.random.RandomState(1).random_sample() == 0.417022004702574


def test_unit_blocks_follow_the_reference_draw_order():
    from fwuav_drake.tracking import sample_unit_blocks

    u = np.random.RandomState(1).random_sample(16 * 5)
    expected = []
    for i in range(5):  # per sample: blocks x, theta, xdot, Omega; each 3 numbers c then r
        row = []
        for b in range(4):
            c = 2 * u[16 * i + 4 * b: 16 * i + 4 * b + 3] - 1
            r = u[16 * i + 4 * b + 3]
            row.extend(r * c / np.linalg.norm(c))
        expected.append(row)
    np.testing.assert_allclose(sample_unit_blocks(np.random.RandomState(1), 5), np.array(expected), rtol=1e-14, atol=1e-16)


def test_evaluation_set_is_12291_on_the_reference_orbit(ics, reference_orbit):
    assert len(ics) == 19500
    assert int(ics.kept.sum()) == 12291
    assert ics.per_scale_counts() == [0, 1, 3, 35, 320, 1432] + [1500] * 7
    np.testing.assert_allclose(ics.info["scales"], np.logspace(1, -2, 13))
    # the stored error is the weighted norm of the stored state, recomputed independently
    i = 7 * 1500 + 42
    pv = reference_orbit.scales
    W = np.concatenate([1 / pv[0:3], np.full(9, 1 / pv[3]), 1 / pv[6:9], 1 / pv[9:12]])
    assert ics.initial_error[i] == pytest.approx(np.linalg.norm(W * (ics.X0[i] - reference_orbit.X0)), rel=1e-12)
    assert ics.scale[i] == pytest.approx(np.logspace(1, -2, 13)[7]) and ics.base_index[i] == 42


def test_subsample_spreads_over_scales(ics):
    sub = ics.kept_only().subsample(50)
    assert len(sub) == 50 and len(set(sub.scale_index.tolist())) >= 7
    assert np.all(np.diff(sub.run_index) > 0)


def test_zero_policy_loop_equals_open_loop_integration(reference_orbit, reference_model, few):
    cfg = ClosedLoopConfig(periods=2)
    res = evaluate_batch(ZeroPolicy(), reference_orbit, few.X0, cfg)
    traj = simulate_model(reference_model, few.X0, periods=2, record_every=100)
    expected = weighted_error_norm(traj.X, reference_orbit.X0, reference_orbit.scales)
    np.testing.assert_allclose(res.errors, expected, rtol=1e-12, atol=0)
    assert np.all(res.status == OK) and np.all(res.diverged_period == -1)


def test_deviation_carries_over_without_projection_and_resets_with_it(reference_orbit, reference_model, few):
    X0 = few.X0[1:2]
    offset = np.tile([0.8, -0.5, 0.3, 0.0, 0.2, -0.4], 10)  # constant, non-zero-sum slopes
    policy = LinearPolicy(gain=np.zeros((60, 12)), offset=offset)
    raw = evaluate_batch(policy, reference_orbit, X0, ClosedLoopConfig(periods=2, zero_sum_projection=False))
    plain = simulate_model(reference_model, X0, periods=2, slopes=np.tile(offset, (1, 2, 1)), record_every=100)
    np.testing.assert_allclose(raw.errors[0], weighted_error_norm(plain.X[0], reference_orbit.X0,
                                                                  reference_orbit.scales), rtol=1e-11)
    proj = evaluate_batch(policy, reference_orbit, X0, ClosedLoopConfig(periods=2))
    zero = evaluate_batch(ZeroPolicy(), reference_orbit, X0, ClosedLoopConfig(periods=2))
    np.testing.assert_allclose(proj.errors, zero.errors, rtol=1e-12)  # constant per channel projects to zero
    assert abs(raw.errors[0, 2] - zero.errors[0, 2]) > 1e-3


def test_clipping_to_half_the_frequency(reference_orbit, reference_model, few):
    X0 = few.X0[2:3]
    rng = np.random.default_rng(5)
    offset = rng.normal(0, 8.0, 60)  # many entries beyond 0.5 f = 5.88, not zero-sum
    policy = LinearPolicy(gain=np.zeros((60, 12)), offset=offset)
    f = reference_model.frequency
    assert np.any(np.abs(offset) > 0.5 * f)
    res = evaluate_batch(policy, reference_orbit, X0, ClosedLoopConfig(periods=1, zero_sum_projection=False))
    plain = simulate_model(reference_model, X0, periods=1, slopes=np.clip(offset, -0.5 * f, 0.5 * f)[None, None, :],
                     record_every=100)
    np.testing.assert_allclose(res.errors[0], weighted_error_norm(plain.X[0], reference_orbit.X0,
                                                                  reference_orbit.scales), rtol=1e-11)
    assert res.clipped_periods[0] == 1
    # with the projection too, the applied slopes are the shared post-processing: zero-sum and in the box
    both = postprocess_slopes(offset, bound=0.5 * f)
    assert np.all(np.abs(both) <= 0.5 * f + 1e-12)
    np.testing.assert_allclose(both.reshape(10, 6).sum(0), 0.0, atol=1e-12)
    res2 = evaluate_batch(policy, reference_orbit, X0, ClosedLoopConfig(periods=1))
    plain2 = simulate_model(reference_model, X0, periods=1, slopes=both[None, None, :], record_every=100)
    np.testing.assert_allclose(res2.errors[0], weighted_error_norm(plain2.X[0], reference_orbit.X0,
                                                                   reference_orbit.scales), rtol=1e-11)
    unclipped = evaluate_batch(policy, reference_orbit, X0, ClosedLoopConfig(periods=1, clip=False,
                                                                             zero_sum_projection=False))
    assert unclipped.clipped_periods[0] == 0 and abs(unclipped.errors[0, 1] - res.errors[0, 1]) > 1e-6


class RecordingPolicy:
    """Records its inputs; returns the inner policy's slopes (or zeros), NaN for rows whose first input is above ``nan_above``."""

    def __init__(self, nan_above: float = np.inf, inner=None):
        self.inputs: list[np.ndarray] = []
        self.nan_above = nan_above
        self.inner = inner  # a policy whose slopes are returned (zeros if None)

    def __call__(self, e: np.ndarray) -> np.ndarray:
        self.inputs.append(np.array(e))
        out = np.zeros((e.shape[0], 60)) if self.inner is None else np.array(self.inner(e), dtype=float)
        out[np.abs(e[:, 0]) > self.nan_above] = np.nan
        return out


def test_policy_sees_the_normalised_error_each_period(reference_orbit, few):
    pol = RecordingPolicy()
    evaluate_batch(pol, reference_orbit, few.X0, ClosedLoopConfig(periods=1))
    assert len(pol.inputs) == 1
    np.testing.assert_allclose(pol.inputs[0], normalised_error(few.X0, reference_orbit.X0, reference_orbit.scales))


def test_divergence_is_recorded_never_dropped(reference_orbit, few):
    X0 = np.array(few.X0)
    X0[0, 12] = np.nan  # a broken initial state
    pol = RecordingPolicy(nan_above=1.0)  # the 5.6-scale run has |e_x| > 1 at some point
    res = evaluate_batch(pol, reference_orbit, X0, ClosedLoopConfig(periods=3, divergence_threshold=2.0))
    assert res.errors.shape == (3, 4)
    assert res.status[0] == DIVERGED_NONFINITE and res.diverged_period[0] == 0 and np.all(np.isinf(res.errors[0]))
    # remaining runs: either the policy returned NaN or the open-loop error passed the threshold 2
    for i in (1, 2):
        assert res.status[i] in (POLICY_NONFINITE, DIVERGED_THRESHOLD), res.status
        k = res.diverged_period[i]
        assert np.all(np.isfinite(res.errors[i, :k + 1])) and np.all(np.isinf(res.errors[i, k + 2:]))
        if res.status[i] == DIVERGED_THRESHOLD:
            assert res.errors[i, k] > 2.0 and np.all(res.errors[i, :k] <= 2.0)
    assert all(len(x) <= 3 for x in pol.inputs)  # diverged rows are not asked again


def test_wrong_policy_shape_is_a_clear_error(reference_orbit, few):
    with pytest.raises(ValueError, match="period 0"):
        evaluate_batch(lambda e: np.zeros((e.shape[0], 59)), reference_orbit, few.X0[:1], ClosedLoopConfig(periods=1))


def test_noise_is_on_the_policy_input_only(reference_orbit, few):
    cfg = ClosedLoopConfig(periods=2, noise=MeasurementNoise(scale=1e-3))
    pol = RecordingPolicy()
    noisy = evaluate_batch(pol, reference_orbit, few.X0, cfg, run_index=few.run_index, noise_seed=7)
    clean = evaluate_batch(ZeroPolicy(), reference_orbit, few.X0, ClosedLoopConfig(periods=2))
    np.testing.assert_array_equal(noisy.errors, clean.errors)  # the true state is not touched
    d = pol.inputs[0] - normalised_error(few.X0, reference_orbit.X0, reference_orbit.scales)
    for b in (0, 2):  # position and velocity blocks are additive: norm <= 1e-3 exactly
        n = np.linalg.norm(d[:, 3 * b:3 * b + 3], axis=1)
        assert np.all(n <= 1e-3 + 1e-12) and np.all(n > 0)
    assert np.all(np.linalg.norm(d, axis=1) < 5e-3)
    again = RecordingPolicy()
    evaluate_batch(again, reference_orbit, few.X0, cfg, run_index=few.run_index, noise_seed=7)
    np.testing.assert_array_equal(again.inputs[1], pol.inputs[1])  # seeded
    other = RecordingPolicy()
    evaluate_batch(other, reference_orbit, few.X0, cfg, run_index=few.run_index, noise_seed=8)
    assert not np.array_equal(other.inputs[0], pol.inputs[0])


def test_noise_kinds_and_perturbed_states():
    rng = np.random.default_rng(0)
    u = MeasurementNoise(kind="radial", scale=1e-3).draw_normalised(rng, 4000).reshape(4000, 4, 3)
    assert np.all(np.linalg.norm(u, axis=-1) <= 1e-3)
    g = MeasurementNoise(kind="gaussian", scale=1e-3).draw_normalised(rng, 4000)
    assert np.std(g) == pytest.approx(1e-3, rel=0.03)
    with pytest.raises(ValueError):
        MeasurementNoise(kind="laplace")
    from fwuav_drake.so3 import expm_so3

    X = np.concatenate([[1, 2, 3], np.eye(3).ravel(), [4, 5, 6], [7, 8, 9]])[None]
    dX = np.array([[0.1, 0, 0, 0, 0, 0.2, 0, 0.3, 0, 0, 0, 0.4]])
    Y = perturb_states(X, dX)[0]
    np.testing.assert_allclose(Y[3:12].reshape(3, 3).T, expm_so3(np.array([0, 0, 0.2])))
    np.testing.assert_allclose(Y[[0, 13, 17]], [1.1, 5.3, 9.4])


def test_chunked_resumable_run_is_chunk_invariant(reference_orbit, few, tmp_path):
    cfg = ClosedLoopConfig(periods=1, noise=MeasurementNoise(scale=1e-2))
    policy = LinearPolicy(gain=np.random.default_rng(1).normal(0, 0.05, (60, 12)))
    a = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=3, rng=np.random.default_rng(3), progress=False)
    parts = tmp_path / "parts"
    b = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=1, rng=np.random.default_rng(3),
                       parts_dir=parts, progress=False)
    np.testing.assert_allclose(a.errors, b.errors, rtol=1e-12)  # batch size changes only round-off
    assert sorted(p.name for p in parts.glob("chunk_*.npz")) == ["chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz"]
    (parts / "chunk_000001.npz").unlink()
    (parts / "chunk_000002.npz").write_bytes(b"torn")  # an interrupted write
    c = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=1, rng=np.random.default_rng(3),
                       parts_dir=parts, progress=False)
    assert c.metadata["chunks_reused"] == 1
    np.testing.assert_array_equal(c.errors, b.errors)
    with pytest.raises(ValueError, match="other settings"):
        run_evaluation(policy, reference_orbit, few, ClosedLoopConfig(periods=2), chunk_size=1, parts_dir=parts,
                       progress=False)
    path = c.save(tmp_path / "res.npz")
    d = EvaluationResult.load(path)
    np.testing.assert_array_equal(d.errors, c.errors)
    assert d.metadata["digest"] == c.metadata["digest"] and d.metadata["config"]["noise"]["scale"] == 1e-2
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        EvaluationResult.load(tmp_path / "bad.npz")


class _Interrupt(Exception):
    pass


def _interrupt_at(period):
    def on_period(k):
        if k == period:
            raise _Interrupt
    return on_period


def test_interrupted_batch_resumes_from_its_checkpoint_bit_for_bit(reference_orbit, few, tmp_path):
    cfg = ClosedLoopConfig(periods=5, divergence_threshold=20.0, noise=MeasurementNoise(scale=1e-2))
    policy = LinearPolicy(gain=np.random.default_rng(4).normal(0, 0.05, (60, 12)))
    kw = dict(run_index=np.array([7, 8, 9]), noise_seed=11)
    seen = RecordingPolicy(inner=policy)
    whole = evaluate_batch(seen, reference_orbit, few.X0, cfg, **kw)
    assert whole.status[0] == DIVERGED_THRESHOLD and whole.diverged_period[0] <= 2  # dies before the checkpoint
    ck = tmp_path / "batch.partial.npz"
    with pytest.raises(_Interrupt):
        evaluate_batch(policy, reference_orbit, few.X0, cfg, checkpoint=ck, checkpoint_every=2,
                       on_period=_interrupt_at(3), **kw)
    with np.load(ck) as z:
        assert int(z["periods_done"]) == 2
    counting = RecordingPolicy(inner=policy)
    resumed = evaluate_batch(counting, reference_orbit, few.X0, cfg, checkpoint=ck, checkpoint_every=2, **kw)
    assert len(seen.inputs) > 3 and len(counting.inputs) == len(seen.inputs) - 2  # periods 0 and 1 skipped
    for a, b in zip(counting.inputs, seen.inputs[2:]):
        np.testing.assert_array_equal(a, b)
    for name in ("errors", "status", "diverged_period", "clipped_periods"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(whole, name))
    # the checkpoint names what it belongs to
    with pytest.raises(ValueError, match="other initial states"):
        evaluate_batch(policy, reference_orbit, few.X0[::-1], cfg, checkpoint=ck, **kw)
    ck.write_bytes(b"torn")
    with pytest.warns(UserWarning, match="starts over"):
        again = evaluate_batch(policy, reference_orbit, few.X0, cfg, checkpoint=ck, checkpoint_every=2, **kw)
    np.testing.assert_array_equal(again.errors, whole.errors)
    with pytest.raises(ValueError, match="checkpoint_every"):
        evaluate_batch(policy, reference_orbit, few.X0, cfg, checkpoint=ck, checkpoint_every=0, **kw)


def test_checkpoint_restores_the_carried_deviation_and_names_its_batch(reference_orbit, few, tmp_path):
    from learn.evaluation import closed_loop

    # without the zero-sum projection the deviation carried between periods is not zero
    cfg = ClosedLoopConfig(periods=3, zero_sum_projection=False, noise=MeasurementNoise(scale=1e-3))
    policy = LinearPolicy(gain=np.random.default_rng(7).normal(0, 0.05, (60, 12)), offset=np.full(60, 0.3))
    X0, kw = few.X0[1:], dict(run_index=np.array([4, 5]), noise_seed=2)
    whole = evaluate_batch(policy, reference_orbit, X0, cfg, **kw)
    ck = tmp_path / "b.partial.npz"
    with pytest.raises(_Interrupt):
        evaluate_batch(policy, reference_orbit, X0, cfg, checkpoint=ck, checkpoint_every=1, on_period=_interrupt_at(1), **kw)
    with np.load(ck) as z:
        assert np.abs(z["delta"]).max() > 1e-3  # a real deviation is carried over
        saved = {k: z[k] for k in z.files}
    resumed = evaluate_batch(policy, reference_orbit, X0, cfg, checkpoint=ck, **kw)
    np.testing.assert_array_equal(resumed.errors, whole.errors)
    # another noise seed is another batch
    closed_loop.atomic_savez(ck, **saved)
    with pytest.raises(ValueError, match="noise seed"):
        evaluate_batch(policy, reference_orbit, X0, cfg, checkpoint=ck, run_index=kw["run_index"], noise_seed=3)
    # a checkpoint of the first version (fingerprint of the batch only) is still resumed
    legacy = closed_loop.settings_digest({"X0": closed_loop.array_sha256(X0), "run_index": [4, 5], "config": cfg.to_dict()})
    closed_loop.atomic_savez(ck, **(saved | {"fingerprint": np.array(legacy)}))
    again = evaluate_batch(policy, reference_orbit, X0, cfg, checkpoint=ck, **kw)
    np.testing.assert_array_equal(again.errors, whole.errors)


def test_run_evaluation_resumes_a_chunk_in_progress(reference_orbit, few, tmp_path, monkeypatch):
    from learn.evaluation import runner

    cfg = ClosedLoopConfig(periods=4)
    policy = LinearPolicy(gain=np.random.default_rng(5).normal(0, 0.05, (60, 12)))
    fresh = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, progress=False)
    parts = tmp_path / "parts"
    original = runner._chunk_worker

    def interrupted_last_chunk(*args, **kwargs):
        if args[3].shape[0] == 1:  # chunk 2 (one run): stop it after 3 periods
            kwargs["on_period"] = _interrupt_at(3)
        return original(*args, **kwargs)

    monkeypatch.setattr(runner, "_chunk_worker", interrupted_last_chunk)
    with pytest.raises(_Interrupt):
        run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, parts_dir=parts, checkpoint_every=1,
                       progress=False)
    monkeypatch.setattr(runner, "_chunk_worker", original)
    assert (parts / "chunk_000000.npz").exists() and (parts / "chunk_000002.partial.npz").exists()
    counting = RecordingPolicy(inner=policy)
    resumed = run_evaluation(counting, reference_orbit, few, cfg, chunk_size=2, parts_dir=parts, progress=False)
    assert len(counting.inputs) == 1  # only the last period of the interrupted chunk ran again
    np.testing.assert_array_equal(resumed.errors, fresh.errors)
    assert resumed.metadata["chunks_reused"] == 1 and not list(parts.glob("*.partial.npz"))
    # a partial left next to a finished chunk (killed between the two writes) is removed
    (parts / "chunk_000002.partial.npz").write_bytes(b"stale")
    run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, parts_dir=parts, progress=False)
    assert not list(parts.glob("*.partial.npz"))
    # the manifest knows the initial states (a manifest without the hash, older, is accepted)
    manifest = json.loads((parts / "manifest.json").read_text())
    (parts / "manifest.json").write_text(json.dumps(manifest | {"initial_states_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="initial states"):
        run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, parts_dir=parts, progress=False)
    del manifest["initial_states_sha256"]
    (parts / "manifest.json").write_text(json.dumps(manifest))
    assert run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, parts_dir=parts,
                          progress=False).metadata["chunks_reused"] == 2


def test_recorded_trajectory_matches_the_batched_errors(reference_orbit, few):
    X0 = few.X0[2]
    policy = LinearPolicy(gain=np.random.default_rng(2).normal(0, 0.2, (60, 12)))
    cfg = ClosedLoopConfig(periods=2)
    tr = simulate_closed_loop(policy, reference_orbit, X0, cfg)
    res = evaluate_batch(policy, reference_orbit, X0[None], cfg)
    np.testing.assert_allclose(tr.period_errors, res.errors[0], rtol=1e-12)
    assert tr.X.shape == (201, 18) and tr.delta.shape == (201, 6) and tr.slopes.shape == (2, 60)
    np.testing.assert_allclose(tr.delta[100], 0.0, atol=1e-14)  # zero-sum projection
    np.testing.assert_allclose(tr.tracking_error[0] / reference_orbit.scales,
                               normalised_error(X0, reference_orbit.X0, reference_orbit.scales), rtol=1e-12)
    # Delta is continuous and its knot increments are the applied slopes times T/10
    T = reference_orbit.period
    np.testing.assert_allclose(tr.delta[10] - tr.delta[0], tr.slopes[0, 0:6] * T / 10, atol=1e-15)


def test_process_pool_gives_the_same_errors(reference_orbit, few, tmp_path):
    cfg = ClosedLoopConfig(periods=2)
    policy = LinearPolicy(gain=np.random.default_rng(1).normal(0, 0.05, (60, 12)))
    serial = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, progress=False)
    pooled = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, workers=2, progress=False,
                            parts_dir=tmp_path, checkpoint_every=1)  # fmt: skip
    np.testing.assert_allclose(serial.errors, pooled.errors, rtol=1e-13)
    assert sorted(p.name for p in tmp_path.glob("chunk_*")) == ["chunk_000000.npz", "chunk_000002.npz"]
    assert pooled.metadata["workers"] == 2 and json.dumps(pooled.metadata)


def test_cli_ics_and_policy_run(tmp_path, capsys, reference_dir):
    from fwuav_drake.cli import main

    assert main(["evaluate", "ics", "--orbit", str(reference_dir / "hover_orbit.json")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["n_total"], out["n_kept"]) == (19500, 12291)
    assert out["per_scale"] == [0, 1, 3, 35, 320, 1432] + [1500] * 7
    res = tmp_path / "zero.npz"
    args = ["evaluate", "policy", "--policy", "zero", "--variant", "reference", "--n-ics", "2", "--periods", "1",
            "--chunk-size", "1", "--out", str(res), "--no-progress"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_runs"] == 2 and summary["periods"] == 1 and summary["status_counts"] == {"ok": 2}
    assert res.exists() and not (tmp_path / "zero.npz.parts").exists()
    saved = EvaluationResult.load(res)
    assert saved.errors.shape == (2, 2) and saved.metadata["policy"] == {"spec": "zero"}
    assert main(["evaluate", "summary", str(res)]) == 0
    assert json.loads(capsys.readouterr().out)["metrics"]["n_runs"] == 2
    assert main(["evaluate", "policy", "--policy", str(tmp_path / "missing.pt"), "--variant", "reference",
                 "--out", str(tmp_path / "x.npz")]) == 2
    assert "not found" in capsys.readouterr().err


def small_bc_policy(orbit):
    """BC on a small synthetic set tagged with the orbit (a real torch policy, trained in < 1 s)."""
    from learn.algorithms import BC
    from learn.demonstrations import synthetic_demonstrations

    demos = synthetic_demonstrations(np.random.default_rng(0), n_expert=120, n_zero=30, metadata={
        "variant": "reference", "orbit": orbit.fingerprint(), "scales": orbit.scales.tolist()})
    policy, _ = BC(hidden=6).train(demos, rng=np.random.default_rng(0), progress=False)
    return policy, demos


@pytest.mark.slow
def test_torch_policy_pickles_to_worker_processes(reference_orbit, few):
    policy, _ = small_bc_policy(reference_orbit)
    cfg = ClosedLoopConfig(periods=1)
    direct = evaluate_batch(policy, reference_orbit, few.X0, cfg)
    pooled = run_evaluation(policy, reference_orbit, few, cfg, chunk_size=2, workers=2, progress=False)
    np.testing.assert_allclose(pooled.errors, direct.errors, rtol=1e-12)


def test_learned_checkpoint_through_cli_and_report(tmp_path, capsys, reference_orbit, few):
    """A torch policy evaluates from its checkpoint through the CLI, and the report is built from the files."""
    from fwuav_drake.cli import main
    from learn.checkpoints import save_policy

    policy, demos = small_bc_policy(reference_orbit)
    path = save_policy(policy, tmp_path / "bc.pt")
    direct = evaluate_batch(policy, reference_orbit, few.X0, ClosedLoopConfig(periods=1))
    out = tmp_path / "bc_eval.npz"
    assert main(["evaluate", "policy", "--policy", str(path), "--variant", "reference", "--n-ics", "3",
                 "--periods", "1", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["policy"]["algorithm"] == "bc" and len(summary["policy"]["sha256"]) == 64
    np.testing.assert_allclose(EvaluationResult.load(out).errors, direct.errors, rtol=1e-12)
    # the report from those files: table row from the checkpoint, trajectory from the policy
    rep = tmp_path / "report"
    assert main(["evaluate", "report", "--eval", f"BC={out}", "--policy-file", f"BC={path}", "--noise-result",
                 f"BC={out}", "--trajectory", f"BC:{few.run_index[2]}", "--variant", "reference", "--out", str(rep)]) == 0
    written = json.loads(capsys.readouterr().out)
    assert {"performance", "noise", "trajectory", "report", "results"} <= set(written)
    row = [r for r in (rep / "report.md").read_text().splitlines() if r.startswith("| BC |")][0]
    assert f"| {len(demos)} |" in row  # N from the checkpoint's history
