"""The MPC expert: supplied derivatives vs the extrapolated derivative, objective vs single shooting,
time weights, bad input, the reference case (slow)."""
from __future__ import annotations

import numpy as np
import pytest

from expert.mpc import MPCConfig, MPCProblem, REFERENCE_OLD_WEIGHTS, run_mpc
from expert.mpc_shooting import N_HORIZON_SLOPES, time_weights
from fwuav_drake.so3 import expm_so3, right_jacobian_so3, so3_log

REFERENCE_CASE = np.array([
    -3.1317992893656744e-04, 3.6775957009925865e-04, -3.9440628208955222e-04, 7.3646466905999430e-01,
    -1.2960984719971636e-02, -6.7635183455169379e-01, 1.6340944866072266e-02, 9.9986554309258968e-01,
    -1.3672077547370052e-03, 6.7627861473451689e-01, -1.0045327831847415e-02, 7.3657744103489442e-01,
    -2.4119963338588060e-01, 1.0013732386000703e-02, -7.8693592035200557e-02, -4.3679478358124219e-02,
    -2.2906877470109390e+00, -4.8664239571593507e-02])


@pytest.fixture(scope="module")
def problem(reference_orbit):
    return MPCProblem(reference_orbit, MPCConfig())


@pytest.fixture(scope="module")
def point(problem):
    """A generic decision vector: random slopes, nodes from their roll-out plus noise."""
    rng = np.random.default_rng(3)
    s = rng.uniform(-0.3, 0.3, N_HORIZON_SLOPES)
    v = problem.rollout_guess(REFERENCE_CASE, s)
    v[N_HORIZON_SLOPES:] += 0.05 * rng.standard_normal(len(v) - N_HORIZON_SLOPES)
    return v


def test_time_weights_match_the_reference_values():
    w = time_weights()
    assert w.sum() == pytest.approx(1.0)
    assert w[0] == pytest.approx(0.005399, abs=1e-6) and w[-1] == pytest.approx(0.170719, abs=1e-6)
    assert w[:10].sum() == pytest.approx(0.1397, abs=1e-4)


def test_so3_log_inverts_exp_and_right_jacobian_matches_differences():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(5, 3)) * 0.4
    np.testing.assert_allclose(so3_log(expm_so3(phi)), phi, atol=1e-12)
    e = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = e
        lhs = so3_log(np.swapaxes(expm_so3(phi), -1, -2) @ expm_so3(phi + d)) / e
        np.testing.assert_allclose(lhs, right_jacobian_so3(phi)[:, :, k], atol=1e-6)


#: Columns checked: slopes of segment 0 (its own path), later segments and both periods; node
#: coordinates of several nodes and blocks (position, attitude, velocity, rate); integrals.
JACOBIAN_COLUMNS = [0, 5, 33, 59, 60, 65, 119] + [120, 127, 131, 250, 359] + [360, 400, 419]


@pytest.fixture(scope="module")
def true_jacobian_columns(problem, point):
    """The defect Jacobian's columns by Richardson extrapolation of central differences of the
    nominal defect function (the value path, not the Jacobian's batched assembly) at the steps
    h, h/2, h/4 (h the configured step of the column): ``{col: (truth, spread)}`` with ``spread``
    the relative change between the two first-order extrapolations (how well the truth is resolved).
    Smaller steps would resolve the map's small jumps (``model.md`` section 4) instead of its slope."""
    steps = []
    for col in JACOBIAN_COLUMNS:
        h0 = problem.fd_step_slope if col < N_HORIZON_SLOPES else problem.fd_step_node
        steps += [(col, h0 * 0.5 ** k) for k in range(3)]
    V = np.repeat(point[None], 2 * len(steps), 0)
    for i, (col, h) in enumerate(steps):
        V[2 * i, col] += h
        V[2 * i + 1, col] -= h
    C = problem.defects_many(V, REFERENCE_CASE, 0.0)
    D = [(C[2 * i] - C[2 * i + 1]) / (2 * h) for i, (_, h) in enumerate(steps)]
    out = {}
    for j, col in enumerate(JACOBIAN_COLUMNS):
        d0, d1, d2 = D[3 * j: 3 * j + 3]
        r0, r1 = (4 * d1 - d0) / 3, (4 * d2 - d1) / 3  # cancel the h^2 term
        truth = (16 * r1 - r0) / 15  # and the h^4 term
        out[col] = truth, np.linalg.norm(r1 - r0) / np.linalg.norm(truth)
    return out


def _column_errors(J: np.ndarray, truth: dict) -> dict[int, float]:
    return {col: float(np.linalg.norm(J[:, col] - t) / np.linalg.norm(t)) for col, (t, _) in truth.items()}


def test_defect_jacobian_through_drake_matches_the_extrapolated_derivative(problem, point, true_jacobian_columns):
    """The Jacobian SNOPT receives (through the AutoDiffXd custom-gradient pattern) is the
    derivative of the defect function: within 1e-6 of the extrapolated truth on node and integral
    columns (the map is smooth in the node coordinates), within 5 % on slope columns (the map's
    small jumps in the slopes limit both the supplied central differences and the truth)."""
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

    prog, v = problem.mathematical_program(REFERENCE_CASE, 0.0)
    binding = prog.generic_constraints()[0]
    ad = binding.evaluator().Eval(InitializeAutoDiff(point))
    value, J = ExtractValue(ad).ravel(), ExtractGradient(ad)
    c_ref, _ = problem.defects(point, REFERENCE_CASE, 0.0, jacobian=False)
    np.testing.assert_allclose(value, c_ref, rtol=0, atol=1e-12)
    assert max(spread for _, spread in true_jacobian_columns.values()) < 2e-2  # the truth is resolved
    for col, err in _column_errors(J, true_jacobian_columns).items():
        assert err < (5e-2 if col < N_HORIZON_SLOPES else 1e-6), f"column {col}: relative error {err:.2e}"


def test_forward_difference_jacobian_matches_the_extrapolated_derivative(reference_orbit, point,
                                                                         true_jacobian_columns):
    """fd_scheme="forward": the same nominal defects, and a Jacobian within first-order accuracy
    of the extrapolated truth (5 % on slope columns, 1e-4 on node and integral columns), not the
    central one's numbers."""
    fwd = MPCProblem(reference_orbit, MPCConfig(fd_scheme="forward"))
    cen = MPCProblem(reference_orbit, MPCConfig())
    c0, J = fwd.defects(point, REFERENCE_CASE, 0.0)
    c_cen, J_cen = cen.defects(point, REFERENCE_CASE, 0.0)
    np.testing.assert_allclose(c0, c_cen, rtol=0, atol=1e-12)  # same nominal defects
    for col, err in _column_errors(J, true_jacobian_columns).items():
        assert err < (5e-2 if col < N_HORIZON_SLOPES else 1e-4), f"column {col}: relative error {err:.2e}"
    assert np.linalg.norm(J - J_cen) / np.linalg.norm(J_cen) > 1e-6  # a different scheme


def test_tangent_jacobian_matches_the_extrapolated_derivative(reference_orbit, point, true_jacobian_columns):
    """fd_scheme="tangent" (forward sensitivities through the CG4 stages): the same nominal
    defects as the integrator's, and the derivative of the defect function: within 1e-5 of the
    extrapolated truth on node and integral columns (the map is smooth there) and within 1e-3 on
    slope columns whose truth is resolved (spread < 1e-3). Where the map's jumps make the truth
    itself spread by > 1e-3, the tangent (the derivative of the smooth pieces, ``sgn`` held) and the
    large-step differences part by up to ~30 % (measured); only a gross error is caught there."""
    tan = MPCProblem(reference_orbit, MPCConfig(fd_scheme="tangent"))
    cen = MPCProblem(reference_orbit, MPCConfig())
    c0, J = tan.defects(point, REFERENCE_CASE, 0.0)
    np.testing.assert_allclose(c0, cen.defects(point, REFERENCE_CASE, 0.0, jacobian=False)[0], rtol=0, atol=1e-12)
    resolved = 0
    for col, err in _column_errors(J, true_jacobian_columns).items():
        spread = true_jacobian_columns[col][1]
        if col >= N_HORIZON_SLOPES:
            assert err < 1e-5, f"column {col}: relative error {err:.2e}"
        elif spread < 1e-3:
            resolved += 1
            assert err < 1e-3, f"slope column {col}: relative error {err:.2e} (truth spread {spread:.1e})"
        else:
            assert err < 0.5, f"slope column {col}: relative error {err:.2e} (truth spread {spread:.1e})"
    assert resolved >= 1


def test_tangent_acceleration_differences_step_around_a_jump(monkeypatch):
    """A forward difference that straddles a jump of the acceleration is redone backwards: the
    acceleration Jacobian is the smooth derivative (a jump in one input just above one state)."""
    import expert.segment_tangents as st
    from fwuav_drake.state import unpack_state

    slope = np.arange(1.0, 7.0)

    def fake_acceleration(model, t, X, d):
        s = unpack_state(X)
        smooth = np.outer(s.xdot[:, 0] + 2.0 * s.Omega[:, 1] + d[:, 0], slope)
        return smooth + 1e-3 * (s.xdot[:, 0] > 0.1 + 0.5e-8)[:, None]  # the jump: just above state 0

    monkeypatch.setattr(st, "evaluate_acceleration", fake_acceleration)
    S = 8
    R = np.repeat(np.eye(3)[None], S, 0)
    v = np.zeros((S, 3))
    v[:, 0] = np.linspace(0.1, 0.5, S)
    steps = np.full(15, 1e-8)
    a0, A = st._acceleration_jacobian(None, np.zeros(S), R, v, np.zeros((S, 3)), np.zeros((S, 6)), steps)
    expected = np.zeros((6, 15))
    expected[:, 3], expected[:, 7], expected[:, 9] = slope, 2.0 * slope, slope
    for k in range(S):
        np.testing.assert_allclose(A[k], expected, rtol=1e-6, atol=1e-6)


def test_batched_nominal_defects_equal_single_point_evaluations(problem, point):
    """defects_many (the SQP's batched line search) gives, row by row, the defects that the
    Jacobian evaluation computes for each point on its own (a different batch composition)."""
    rng = np.random.default_rng(11)
    V = point[None] + 0.02 * rng.standard_normal((3, len(point)))
    many = problem.defects_many(V, REFERENCE_CASE, 0.0)
    assert many.shape == (3, 300)
    for v, row in zip(V, many):
        np.testing.assert_allclose(row, problem.defects(v, REFERENCE_CASE, 0.0, jacobian=True)[0], rtol=0, atol=1e-12)


def test_unknown_difference_scheme_is_refused(reference_orbit):
    with pytest.raises(ValueError, match="finite-difference scheme"):
        MPCConfig(fd_scheme="backward")


def test_defect_jacobian_is_stable_under_step_changes_near_the_orbit(reference_orbit):
    """Physics check of the difference steps: halving them changes the Jacobian little (the
    map's small jumps stay well below the steps)."""
    X0 = reference_orbit.X0.copy()
    X0[15:18] += [0.05, -0.1, 0.05]
    a = MPCProblem(reference_orbit, MPCConfig())
    b = MPCProblem(reference_orbit, MPCConfig(fd_step_node=a.config.fd_step_node / 2,
                                              fd_step_slope=a.config.fd_step_slope / 2))
    v = a.rollout_guess(X0, np.zeros(N_HORIZON_SLOPES))
    Ja = a.defects(v, X0, 0.0)[1]
    Jb = b.defects(v, X0, 0.0)[1]
    rel = np.linalg.norm(Ja - Jb) / np.linalg.norm(Ja)
    assert rel < 2e-2


def test_objective_gradient_matches_central_differences(problem, point):
    J, g = problem.objective(point)
    rng = np.random.default_rng(1)
    scale = np.max(np.abs(g))
    for col in list(rng.choice(np.arange(N_HORIZON_SLOPES, problem.n_vars), 25, replace=False)):
        e = 1e-5
        vp, vm = point.copy(), point.copy()
        vp[col] += e
        vm[col] -= e
        fd = (problem.objective(vp)[0] - problem.objective(vm)[0]) / (2 * e)
        assert abs(fd - g[col]) <= 1e-6 * scale, f"column {col}"
    assert np.all(g[:N_HORIZON_SLOPES] == 0)  # slopes enter only through the defects


def test_multiple_shooting_objective_equals_single_shooting_at_a_rollout(problem, reference_orbit):
    """At nodes taken from a roll-out (zero defects), the analytic node objective equals the cost
    computed independently by simulating the whole horizon (cumulative left Riemann integral)."""
    rng = np.random.default_rng(5)
    s = rng.uniform(-0.05, 0.05, N_HORIZON_SLOPES)
    s = (s.reshape(2, 10, 6) - s.reshape(2, 10, 6).mean(1, keepdims=True)).ravel()
    X0 = reference_orbit.X0.copy()
    X0[15:18] += [0.01, -0.02, 0.01]  # small: the open-loop roll-out must stay within 1 rad
    v = problem.rollout_guess(X0, s)
    c, _ = problem.defects(v, X0, 0.0, jacobian=False)
    assert np.max(np.abs(c)) < 1e-8
    assert problem.objective(v)[0] == pytest.approx(problem.horizon_cost(X0, s), rel=1e-9)


def test_orbit_with_zero_slopes_has_a_small_cost(problem, reference_orbit):
    assert problem.horizon_cost(reference_orbit.X0, np.zeros(N_HORIZON_SLOPES)) < 0.05


def test_bad_inputs_give_clear_errors(problem, reference_orbit):
    X = REFERENCE_CASE.copy()
    X[4] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        problem.solve(X, rng=np.random.default_rng(0))
    X = REFERENCE_CASE.copy()
    X[3:12] = 2 * X[3:12]
    with pytest.raises(ValueError, match="rotation"):
        run_mpc(X, 1, problem=problem, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="solver"):
        MPCConfig(solver="fmincon")
    with pytest.raises(ValueError, match="weights"):
        MPCConfig(weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="guess_slopes"):
        problem.solve(REFERENCE_CASE, guess_slopes=np.zeros(7), rng=np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng"):
        problem.solve(REFERENCE_CASE, rng=None)
    with pytest.raises(ValueError, match="snopt_options"):
        MPCConfig(snopt_options=(("Scale option",),))


def test_one_solve_reduces_the_horizon_cost_and_respects_constraints(reference_orbit):
    p = MPCProblem(reference_orbit, MPCConfig(solver="sqp", major_iterations_limit=6))
    sol = p.solve(REFERENCE_CASE, rng=np.random.default_rng(0))
    s = sol.slopes.reshape(2, 10, 6)
    assert np.max(np.abs(s.sum(1))) < 1e-9
    assert np.max(np.abs(sol.slopes)) <= p.bound + 1e-12
    assert sol.cost < 0.1 * p.horizon_cost(REFERENCE_CASE, np.zeros(N_HORIZON_SLOPES))


@pytest.mark.slow
def test_default_solve_converges_to_a_feasible_point_whose_simulation_has_its_cost(reference_orbit):
    """The default SQP ends feasible to its tolerance, so the multiple-shooting objective and the
    cost of simulating the returned slopes (what the plant sees) agree; reusing the defect
    Jacobian after short steps (chord steps) reaches the same cost as recomputing it every time."""
    from dataclasses import replace

    cfg = MPCConfig()
    p = MPCProblem(reference_orbit, cfg)
    sol = p.solve(REFERENCE_CASE, rng=np.random.default_rng(0))
    assert sol.accepted and sol.status == "sqp converged", sol.status
    assert sol.max_defect <= cfg.major_feasibility_tolerance
    v = p.initial_guess(REFERENCE_CASE, sol.slopes, sol.nodes, sol.integrals)
    assert abs(p.objective(v)[0] - sol.cost) <= 1e-2 * sol.cost
    fresh = MPCProblem(reference_orbit, replace(cfg, sqp_chord_slope=0.0)).solve(
        REFERENCE_CASE, rng=np.random.default_rng(0))
    assert fresh.accepted and abs(fresh.cost - sol.cost) <= 2e-2 * fresh.cost, (fresh.cost, sol.cost)


@pytest.mark.slow
@pytest.mark.parametrize("weights", ["reference-old", "default"])
def test_reference_case_error_falls_every_period(reference_orbit, weights):
    cfg = MPCConfig(weights=tuple(REFERENCE_OLD_WEIGHTS)) if weights == "reference-old" else MPCConfig()
    run = run_mpc(REFERENCE_CASE, 3, orbit=reference_orbit, config=cfg, rng=np.random.default_rng(0))
    e = run.period_errors
    if weights == "reference-old":
        assert np.all(np.diff(e) < 0), e
    else:
        # With W = 1/PV the error is ~1e-3 after two periods, below the reference orbit's own
        # one-period closure under this integrator (0.0149 in this norm): the tiled reference is not
        # exactly periodic, so only a floor is asserted there.
        assert e[1] < e[0] and e[2] < e[1] and e[3] < 1e-2 * e[0], e
    assert run.slopes.shape == (3, 60) and run.states.shape == (301, 18)
    # The deviation returns to zero every period: each applied period's slopes sum to zero.
    assert np.max(np.abs(run.slopes.reshape(3, 10, 6).sum(1))) < 1e-9


@pytest.mark.slow
def test_bench_expert_solves_the_same_problems_with_the_previous_default():
    """`fwuav bench expert` holds the NumPy backend with central differences next to ours, on the
    same problem: with the default scheme (central) the two backends reach the same cost."""
    import argparse

    from expert.bench import bench_expert
    from fwuav_drake.backends import get_backend

    before = get_backend()
    out = bench_expert(argparse.Namespace(problems=1, baseline_problems=0, quick=True, variant="reference",
                                          baseline_cap_s=None))
    assert get_backend() == before
    assert out["baseline_problems"] == 0 and out["numpy_backend_fd_scheme"] == "central"
    assert len(out["ours"]) == len(out["numpy_backend_runs"]) == 1
    assert out["numpy_backend_runs"][0]["accepted"] and out["ours"][0]["accepted"]
    assert out["cost_ratio_vs_numpy_backend"] == pytest.approx(1.0, abs=1e-6)
    assert out["numpy_backend_median_solve_s"] > 0 and out["cpu_speedup_vs_numpy_backend"] > 0
    # both QP methods and the real-time iteration on the same problem, in the same run
    assert out["condensed_qp_acceptance_rate"] == out["sparse_qp_acceptance_rate"] == 1.0
    assert out["rti_diverged"] == 0 and out["rti_qp_failures"] == 0 and len(out["rti_runs"][0]["period_s"]) == 3
    assert 0 < out["rti_feedback_s"] < out["rti_period_s"] < out["median_solve_s"]
    # the polish phase on the same problem: accepted, at the default's cost (bench problem 0: +1 %)
    assert out["polish_acceptance_rate"] == 1.0 and len(out["polish_runs"]) == 1
    assert out["cost_ratio_polish_vs_default"] == pytest.approx(1.0, abs=0.02)
