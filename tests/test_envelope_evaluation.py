"""The evaluation over the flight envelope: the evaluator on a forward orbit against a direct loop
of the core period, the period map's LQR against an independent Riccati iteration, the command
line's family members, the envelope study's stages and its committed reports."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fwuav_drake.cli import main
from fwuav_drake.closed_loop_period import advance_period
from fwuav_drake.orbit import default_orbit, shipped_orbit
from fwuav_drake.tracking import normalised_error, weighted_error_norm
from learn.evaluation import ClosedLoopConfig, LinearPolicy, evaluate_batch, evaluation_initial_conditions
from learn.evaluation.envelope import DATA_DIR, envelope_report, load_envelope_data

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
ENVELOPE_REPORTS = sorted(p.parent.parent for p in RESULTS.glob("*/envelope*/" + DATA_DIR + "/envelope.json"))


class Recording(LinearPolicy):
    """A linear policy that keeps every batch of inputs it was called on."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.inputs = []

    def __call__(self, errors):
        self.inputs.append(np.array(errors))
        return super().__call__(errors)


@pytest.fixture(scope="module")
def forward():
    return shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))


def _desired(orbit, t):
    """The desired state written out: the phase-0 state, its position moved by ``v t``."""
    X = np.array(orbit.X0)
    X[0:3] += np.asarray(orbit.velocity) * t
    return X


def test_forward_orbit_evaluation_agrees_with_a_direct_advance_period_loop(forward):
    ics = evaluation_initial_conditions(forward).kept_only().subsample(4)
    gain = np.random.default_rng(0).normal(scale=0.05, size=(60, 12))
    policy = Recording(gain=gain)
    P = 3
    res = evaluate_batch(policy, forward, ics.X0, ClosedLoopConfig(periods=P))
    seen, policy.inputs = policy.inputs, []
    X, delta = ics.X0.copy(), np.zeros((4, 6))
    settings = ClosedLoopConfig(periods=P).controller_settings(forward)
    T = forward.period
    for k in range(P):
        e_in = normalised_error(X, _desired(forward, k * T), forward.scales)
        np.testing.assert_allclose(seen[k], e_in, rtol=0, atol=1e-12)  # the policy saw the advancing orbit
        out = advance_period(forward.model(), X, delta, period_index=k, settings=settings, orbit=forward, policy=policy)
        X, delta = out.X, out.deviation
        np.testing.assert_array_equal(res.errors[:, k + 1], out.error)
        np.testing.assert_allclose(out.error, weighted_error_norm(X, _desired(forward, (k + 1) * T), forward.scales),
                                   rtol=1e-13)
    assert np.all(res.status == 0)
    # without the translation removed the error would grow by |v| T / PV_x per period
    assert forward.velocity[0] * P * T / forward.scales[0] > 10 * res.errors[:, -1].max()


def test_hover_evaluation_is_the_phase_zero_loop_bit_for_bit():
    hover = default_orbit("consistent")
    ics = evaluation_initial_conditions(hover).kept_only().subsample(3)
    policy = LinearPolicy(gain=np.random.default_rng(1).normal(scale=0.05, size=(60, 12)))
    res = evaluate_batch(policy, hover, ics.X0, ClosedLoopConfig(periods=2))
    X, delta = ics.X0.copy(), np.zeros((3, 6))
    for k in range(2):
        out = advance_period(hover.model(), X, delta, period_index=k, settings=ClosedLoopConfig().controller_settings(hover),
                             reference_state=hover.X0, scales=hover.scales, policy=policy)
        X, delta = out.X, out.deviation
        np.testing.assert_array_equal(res.errors[:, k + 1], out.error)


def _riccati_gain(A, B, Q, R, iterations=5000):
    """The infinite-horizon discrete LQR gain by value iteration of the Riccati recursion (numpy only)."""
    P = Q.copy()
    for _ in range(iterations):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_next = Q + A.T @ P @ (A - B @ K)
        P_next = 0.5 * (P_next + P_next.T)
        if np.max(np.abs(P_next - P)) <= 1e-13 * np.max(np.abs(P)):
            break
        P = P_next
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


@pytest.mark.parametrize("speed", [0.0, 1.0])
def test_the_period_map_lqr_is_the_riccati_gain_and_stabilises_the_linear_map(speed):
    from expert.period_map_lqr import period_map_lqr, zero_sum_basis
    from fwuav_drake.systems.period_map import period_map_jacobians

    orbit = default_orbit("consistent") if speed == 0 else shipped_orbit("consistent", velocity=(speed, 0.0, 0.0))
    lqr = period_map_lqr(orbit, slope_effort=1e-3)
    J = period_map_jacobians(orbit)
    Z = zero_sum_basis()
    assert Z.shape == (60, 54)
    np.testing.assert_allclose(Z.T @ Z, np.eye(54), atol=1e-12)
    K_ref = Z @ _riccati_gain(J.A, J.B @ Z, np.eye(12), 1e-3 * np.eye(54))
    np.testing.assert_allclose(lqr.gain, K_ref, rtol=0, atol=1e-6 * np.abs(K_ref).max())
    closed = np.abs(np.linalg.eigvals(J.A - J.B @ lqr.gain))
    assert np.abs(J.multipliers[0]) > 1.0 > closed.max()  # an unstable orbit made stable
    assert lqr.design["closed_loop_spectral_radius"] == pytest.approx(closed.max(), rel=1e-9)
    u = lqr(np.random.default_rng(0).normal(size=(5, 12)))
    np.testing.assert_allclose(u.reshape(5, 10, 6).sum(axis=1), 0.0, atol=1e-12)  # zero-sum per channel
    with pytest.raises(ValueError, match="slope_effort"):
        period_map_lqr(orbit, slope_effort=0.0)


def test_evaluate_policy_flies_a_family_member_by_its_velocity(tmp_path, capsys):
    out = tmp_path / "lqr.npz"
    assert main(["evaluate", "policy", "--policy", "lqr", "--variant", "consistent", "--velocity", "1,0,0",
                 "--n-ics", "3", "--periods", "3", "--no-progress", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["status_counts"] == {"ok": 3}
    from learn.evaluation import EvaluationResult

    meta = EvaluationResult.load(out).metadata
    assert meta["orbit"]["velocity"] == [1.0, 0.0, 0.0]
    assert meta["orbit_path"] == "shipped:consistent velocity 1,0,0"
    assert meta["policy"]["spec"] == "period-map-lqr"


@pytest.mark.parametrize("argv, message", [
    (["--velocity", "0.35,0,0"], "outside the shipped"),
    (["--velocity", "0.5,0,0", "--orbit", "x.json"], "either --orbit or --velocity"),
    (["--velocity", "nan,0,0"], "three finite numbers"),
])
def test_evaluate_refuses_a_velocity_that_names_no_member(argv, message, tmp_path, capsys):
    assert main(["evaluate", "ics", "--variant", "consistent", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_hover_checkpoint_is_refused_on_a_forward_orbit(tmp_path, capsys):
    policy = Path(__file__).resolve().parents[1] / "data/policies/consistent/smooth-expert/train-coil/policy.pt"
    if not policy.exists():
        pytest.skip("no committed consistent COIL policy")
    assert main(["evaluate", "policy", "--policy", str(policy), "--velocity", "0.5,0,0", "--n-ics", "2",
                 "--periods", "1", "--out", str(tmp_path / "r.npz"), "--no-progress"]) == 2
    assert "another orbit" in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists()


def test_the_envelope_study_reuses_verified_cells_and_reports_from_its_data(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["evaluate", "envelope", "--variant", "consistent", "--controller", "zero", "--controller", "lqr",
            "--speeds", "0,1", "--n-ics", "3", "--periods", "3", "--wind-periods", "2", "--test", "table1",
            "--test", "wind-y-0.5", "--workdir", "work", "--out", "report", "--no-progress"]
    assert main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert (first["cells_run"], first["cells_reused"]) == (8, 0)
    report = (tmp_path / "report/report.md").read_bytes()
    assert main(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert (again["cells_run"], again["cells_reused"]) == (0, 8)
    assert (tmp_path / "report/report.md").read_bytes() == report
    # a changed result is not reused: that cell alone runs again
    victim = tmp_path / "work/consistent/v1/lqr/table1/result.npz"
    victim.write_bytes(victim.read_bytes()[:-10])
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["cells_run"] == 1
    assert "no longer matches" in captured.err
    # the stage records hold no absolute path
    for rec in (tmp_path / "work").rglob("stage.json"):
        assert str(tmp_path) not in rec.read_text()
    data = load_envelope_data(tmp_path / "report" / DATA_DIR)
    rows = {(r["speed"], r["controller"], r["test"]): r for r in data["rows"]}
    lqr = rows[(1.0, "lqr", "table1")]["statistics"]
    assert lqr.n_runs == 3 and lqr.periods == 3 and np.all(lqr.kept)
    assert main(["evaluate", "envelope-report", "report"]) == 0
    assert (tmp_path / "report/report.md").read_bytes() == report


@pytest.mark.parametrize("folder", ENVELOPE_REPORTS, ids=[p.relative_to(RESULTS).as_posix() for p in ENVELOPE_REPORTS])
def test_a_committed_envelope_report_regenerates_byte_for_byte(folder, tmp_path, capsys):
    work = tmp_path / folder.name
    shutil.copytree(folder / DATA_DIR, work / DATA_DIR)
    assert main(["evaluate", "envelope-report", str(work)]) == 0
    capsys.readouterr()
    assert (work / "report.md").read_bytes() == (folder / "report.md").read_bytes()
    assert envelope_report(load_envelope_data(work / DATA_DIR)) == (folder / "report.md").read_text()


def test_every_variant_has_a_committed_envelope_report():
    assert {p.relative_to(RESULTS).parts[0] for p in ENVELOPE_REPORTS} >= {"consistent", "reference"}
