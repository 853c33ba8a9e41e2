"""The real-time iteration: its initial-state sensitivity against differences of the defects, the
closed loop by run_mpc and as a Drake controller (the same slopes), the preparation's chord steps
against a converged solve, the reweighted feedback, and the committed data set's initial
conditions in closed loop against its full solves (slow)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from expert.initial_sensitivity import defects_with_initial_sensitivity, initial_chart
from expert.mpc import MPCConfig, MPCProblem, run_mpc
from expert.mpc_dataset import sample_initial_conditions
from expert.mpc_shooting import N_HORIZON_SLOPES, project_horizon_zero_sum


@pytest.fixture(scope="module")
def start(reference_orbit):
    """A bench initial condition and a generic decision vector from it."""
    X0 = sample_initial_conditions(reference_orbit, 1, 2026)[0]
    rng = np.random.default_rng(5)
    p = MPCProblem(reference_orbit, MPCConfig())
    v = p.rollout_guess(X0, rng.uniform(-0.3, 0.3, N_HORIZON_SLOPES))
    v[N_HORIZON_SLOPES:] += 0.02 * rng.standard_normal(len(v) - N_HORIZON_SLOPES)
    return X0, v


@pytest.mark.parametrize("scheme", ["central", "forward", "tangent"])
def test_initial_state_sensitivity_matches_differences_of_the_defects(reference_orbit, start, scheme):
    """d defects / d chart(X0) against central differences of the nominal defects in the chart of
    X0 (the map is smooth in the node coordinates); the other columns are those of the solve's
    Jacobian; only node 0's rows depend on X0."""
    X0, v = start
    p = MPCProblem(reference_orbit, MPCConfig(fd_scheme=scheme))
    c, D, Dx = defects_with_initial_sensitivity(p, v, X0, 0.0)
    c_ref, D_ref = p.defects(v, X0, 0.0)
    np.testing.assert_allclose(c, c_ref, atol=1e-12)
    np.testing.assert_allclose(D, D_ref, atol=1e-7 * np.max(np.abs(D_ref)))
    assert not np.any(Dx[15:])
    chart = initial_chart(p, X0)
    np.testing.assert_allclose(p.chart_to_state(chart[None], np.zeros(1, int))[0], X0, atol=1e-14)
    eps = 1e-4
    tol = 1e-4 if scheme != "forward" else 2e-2  # forward: first order in its 1e-2 step
    for j in range(12):
        e = np.zeros(12)
        e[j] = eps
        plus, minus = (p.chart_to_state((chart + s * e)[None], np.zeros(1, int))[0] for s in (1, -1))
        col = (p.defects(v, plus, 0.0, jacobian=False)[0] - p.defects(v, minus, 0.0, jacobian=False)[0]) / (2 * eps)
        err = np.linalg.norm(Dx[:, j] - col) / np.linalg.norm(col)
        assert err < tol, f"chart column {j}: relative error {err:.2e}"


@pytest.fixture(scope="module")
def bench_orbit():
    """The bench's orbit (the reference variant's default, CG4-periodic: the real-time iteration's
    shift assumes a periodic reference)."""
    from fwuav_drake.orbit import default_orbit

    return default_orbit("reference")


def test_rti_closed_loop_and_its_drake_controller(bench_orbit):
    """Mode "rti": a full solve, then one prepared step per period; the error falls every period;
    the Drake controller (a Diagram with the plant) applies the same slopes."""
    from fwuav_drake.systems import simulate_diagram
    from expert.rti_system import build_rti_closed_loop

    reference_orbit = bench_orbit
    X0 = sample_initial_conditions(reference_orbit, 1, 2026)[0]
    config = MPCConfig(mode="rti")
    run = run_mpc(X0, 3, problem=MPCProblem(reference_orbit, config), rng=np.random.default_rng([0, 0]))
    assert run.statuses[0].startswith("sqp") and run.statuses[1:] == ["rti step", "rti step"]
    assert np.all(run.accepted)
    assert np.all(np.diff(run.period_errors) < 0) and run.period_errors[-1] < 1e-3 * run.period_errors[0]
    for sol in run.solutions[1:]:
        assert 0 < sol.feedback_s < sol.solve_s and sol.evaluations == 1
        assert np.max(np.abs(sol.slopes)) <= 0.5 * reference_orbit.frequency + 1e-12
        np.testing.assert_allclose(sol.slopes.reshape(2, 10, 6).sum(1), 0.0, atol=1e-9)
    closed_loop = build_rti_closed_loop(orbit=reference_orbit, config=config, seed=0)
    traj = simulate_diagram(closed_loop, X0, periods=3)
    np.testing.assert_allclose(np.array(traj.parameters["applied_slopes"]), run.slopes, atol=1e-5)
    assert [d[0] for d in closed_loop.controller.decisions] == [0, 1, 2]
    assert traj.parameters["policy"] == "mpc-expert-rti"


def test_preparation_iterations_approach_the_converged_solve(bench_orbit):
    """The feedback after the preparation's chord steps at the predicted state decides nearly what
    the converged solve of the same problem does (a full SQP solve from the predicted state,
    warm-started from the shifted plan: the independent truth): its state error after the period
    (measured 5.2e-5 against the solve's 1.4e-5) is within a tenth of the way from the solve's to
    that of the feedback without them (8.7e-4), and its objective lies between the two. (The slopes
    themselves are far from unique.)"""
    from expert.mpc_rti import RealTimeIteration

    X0 = sample_initial_conditions(bench_orbit, 1, 2026)[0]
    p = MPCProblem(bench_orbit, MPCConfig(mode="rti"))
    first = p.solve(X0, rng=np.random.default_rng(0))
    v = p.initial_guess(X0, first.slopes, first.nodes, first.integrals)
    rti = RealTimeIteration(p)
    none = RealTimeIteration(MPCProblem(bench_orbit, MPCConfig(mode="rti", rti_preparation_iterations=0)))
    prep0 = none.prepare_next(v, X0, first.slopes[:60], 0.0)
    prep2 = rti.prepare_next(v, X0, first.slopes[:60], 0.0)
    X1, t1 = prep2.X0_pred, p.T
    np.testing.assert_allclose(prep0.X0_pred, X1, atol=0)
    np.testing.assert_allclose(prep0.v, p.shift(v), atol=0)
    assert prep2.iterations == 2 and prep2.jacobian[0] is not prep0.jacobian[0]
    s, n, q = p.split(prep0.v)
    truth = p.solve(X1, rng=np.random.default_rng(1), guess_slopes=s, guess_nodes=n, guess_integrals=q, t0=t1,
                    first_period=False)
    assert truth.accepted
    truth_v = p.initial_guess(X1, truth.slopes, truth.nodes, truth.integrals)
    from fwuav_drake.tracking import weighted_error_norm

    def error_after_one_period(slopes):
        X2 = rti.predict(X1, slopes[:60], t1)
        return float(weighted_error_norm(X2[None], p.orbit.desired_state(np.array([2 * p.T]), steps_per_period=p.K),
                                         weights=p.weights)[0])

    step0, step2 = none.feedback(prep0, X1), rti.feedback(prep2, X1)
    e0, e2, e_truth = (error_after_one_period(s) for s in (step0.v, step2.v, truth.slopes))
    J0, J2, J_truth = (p.objective(x)[0] for x in (step0.v, step2.v, truth_v))
    assert e2 - e_truth < 0.1 * (e0 - e_truth), (e0, e2, e_truth)
    assert J_truth < J2 < J0, (J0, J2, J_truth)  # measured: 2.6e-4, 2.2e-4, 1.8e-4


def test_shifted_jacobian_equals_a_fresh_one_on_the_first_period(bench_orbit):
    """The previous window's tangent Jacobians shifted by a period (``rti_jacobian_every``): on the
    new first period, whose segments are the old second period's (same points, same phase of the
    periodic orbit, segment 0 from the old node 9's state), they are the fresh linearisation of
    the shifted point, to the tangents' round-off; on the new second period they stand in for a
    fresh one (different points). Near the orbit the run with a fresh one every period
    (``rti_jacobian_every=1``) and the default decide nearly the same."""
    from expert.mpc_rti import RealTimeIteration

    p = MPCProblem(bench_orbit, MPCConfig(mode="rti"))
    rti = RealTimeIteration(p)
    rng = np.random.default_rng(2)
    v = np.zeros(p.n_vars)
    v[:N_HORIZON_SLOPES] = project_horizon_zero_sum(rng.uniform(-0.3, 0.3, N_HORIZON_SLOPES))
    v[N_HORIZON_SLOPES:] = 0.05 * rng.standard_normal(p.n_vars - N_HORIZON_SLOPES)
    first = rti.prepare(v, bench_orbit.X0, 0.0)
    _, nodes, _ = p.split(v)
    X1 = p.chart_to_state(nodes[9:10], p.node_rows[9:10])[0]  # where the old segment 10 starts
    shifted = rti.prepare(p.shift(v), X1, p.T, shifted_from=first)
    fresh = rti.prepare(p.shift(v), X1, p.T)
    assert shifted.jacobian_age == 1 and fresh.jacobian_age == 0
    half = 10 * 15  # the defect rows of the first period's 10 nodes
    (D_s, Dx_s), (D_f, Dx_f) = shifted.jacobian, fresh.jacobian
    np.testing.assert_allclose(D_s[:half], D_f[:half], atol=1e-6 * np.max(np.abs(D_f)))
    np.testing.assert_allclose(Dx_s, Dx_f, atol=1e-6 * np.max(np.abs(Dx_f)))
    assert np.max(np.abs(D_s[half:] - D_f[half:])) > 1e-3 * np.max(np.abs(D_f))  # a stand-in there
    X1 = sample_initial_conditions(bench_orbit, 1, 2026)[0]
    runs = [run_mpc(X1, 6, problem=MPCProblem(bench_orbit, MPCConfig(mode="rti", rti_jacobian_every=k)),
                    rng=np.random.default_rng(0)) for k in (1, 4)]
    assert all(np.all(r.accepted) for r in runs)
    np.testing.assert_allclose(runs[1].period_errors, runs[0].period_errors, rtol=0.2, atol=1e-11)


COMMITTED_SET = Path(__file__).resolve().parents[1] / "data" / "expert" / "reference"


@pytest.mark.slow
def test_rti_closed_loop_from_the_committed_initial_conditions(bench_orbit):
    """The first 10 initial conditions of the committed reference data set (its shards hold them
    with the full solve's closed-loop errors, the independent truth), 3 periods: the real-time
    iteration never diverges, every QP converges, its first period is the committed label's (the
    same full solve), and its period-3 error is within 2x of the full solve's in the median and
    3x on each (measured 0.00-2.3x, median 0.40x: docs/expert.md, "The real-time iteration")."""
    shards = sorted((COMMITTED_SET / "shards").glob("ic_*.npz"))[:10]
    if not shards:
        pytest.skip("no committed reference data set")
    p = MPCProblem(bench_orbit, MPCConfig(mode="rti"))
    ratios = []
    for path in shards:
        with np.load(path) as shard:
            X0, full, index = shard["period_states"][0], shard["weighted_errors"], int(shard["ic_index"])
        run = run_mpc(X0, 3, problem=p, rng=np.random.default_rng([0, index]))
        assert np.all(run.accepted), run.statuses
        assert run.period_errors[1] == pytest.approx(full[1], rel=1e-6)
        ratios.append(run.period_errors[3] / full[3])
    assert np.median(ratios) <= 2.0 and np.max(ratios) <= 3.0, ratios


def test_reweighted_feedback_lowers_the_linearised_sum_of_norms(bench_orbit):
    """rti_reweightings: each QP reweighted at the last step's residuals is a majorise-minimise
    step on the linearised objective (a sum of norms plus the slopes' quadratic), so that objective
    does not rise; the node residuals it uses are those of the objective (checked at the point)."""
    from expert.mpc_rti import RealTimeIteration

    X0 = sample_initial_conditions(bench_orbit, 1, 2026)[0]
    one = MPCProblem(bench_orbit, MPCConfig(mode="rti"))
    p = MPCProblem(bench_orbit, MPCConfig(mode="rti", rti_reweightings=3))
    w, r, _ = p.node_residual_jacobians(np.linspace(-0.1, 0.1, p.n_vars))
    assert p.objective(np.linspace(-0.1, 0.1, p.n_vars))[0] == pytest.approx(float(np.linalg.norm(r, axis=1) @ p.w_time))
    v = p.rollout_guess(X0, np.zeros(N_HORIZON_SLOPES))
    prep = RealTimeIteration(p).prepare_next(v, X0, np.zeros(60), 0.0)
    X1 = RealTimeIteration(p).predict(X0, np.zeros(60), 0.0) + 1e-4 * np.r_[np.ones(3), np.zeros(15)]
    w, r0, r_param, G, H_kk, g_k = prep.residuals
    delta = p.state_to_chart(X1[None], np.zeros(1, int))[0] - prep.chart_pred

    def model(step):
        d = step[prep.qp.kept]
        return float(w @ np.linalg.norm(r0 + r_param @ delta + G @ d, axis=1) + 0.5 * d @ H_kk @ d + g_k @ d)

    single = RealTimeIteration(one).feedback(prep, X1)
    again = RealTimeIteration(p).feedback(prep, X1)
    assert single.ok and again.ok
    assert model(again.v - prep.v) <= model(single.v - prep.v) + 1e-12
    with pytest.raises(ValueError, match="rti_reweightings"):
        MPCConfig(mode="rti", rti_reweightings=-1)


def test_rti_feedback_from_a_non_finite_state_keeps_the_prepared_plan(bench_orbit):
    """A NaN measurement gives no QP: the status says so and the slopes are the prepared (shifted,
    with no preparation iterations) plan's, projected and within the bounds; the run goes on from
    there. With preparation iterations the prepared plan is the last of their points."""
    from expert.mpc_rti import RealTimeIteration

    default = RealTimeIteration(MPCProblem(bench_orbit, MPCConfig(mode="rti")))
    prep = default.prepare_next(default.problem.rollout_guess(bench_orbit.X0, np.zeros(N_HORIZON_SLOPES)),
                                bench_orbit.X0, np.zeros(60), 0.0)
    step = default.feedback(prep, np.full(18, np.nan))
    assert not step.ok and prep.iterations == 2
    np.testing.assert_allclose(step.slopes, project_horizon_zero_sum(prep.v[:N_HORIZON_SLOPES]), atol=1e-12)
    p = MPCProblem(bench_orbit, MPCConfig(mode="rti", rti_preparation_iterations=0))
    X0 = bench_orbit.X0
    rti = RealTimeIteration(p)
    v = p.rollout_guess(X0, np.zeros(N_HORIZON_SLOPES))
    prep = rti.prepare_next(v, X0, np.zeros(60), 0.0)
    step = rti.feedback(prep, np.full(18, np.nan))
    assert not step.ok and step.status == "rti non-finite initial state"
    v[:N_HORIZON_SLOPES] = np.linspace(-1.0, 1.0, N_HORIZON_SLOPES)  # the plan after shifting: the second half
    prep = rti.prepare_next(v, X0, np.zeros(60), 0.0)
    step = rti.feedback(prep, np.full(18, np.nan))
    planned = np.r_[v[60:N_HORIZON_SLOPES], np.zeros(60)]
    np.testing.assert_allclose(step.slopes, project_horizon_zero_sum(planned), atol=1e-12)
    np.testing.assert_allclose(step.v, np.r_[step.slopes, prep.v[N_HORIZON_SLOPES:]], atol=0)
