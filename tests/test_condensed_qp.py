"""The condensed QP of the SQP step: the dense interior point against Clarabel (an independent
solver), condensing against the full QP (the same step and multipliers), the MPC's settings."""
from __future__ import annotations

import numpy as np
import pytest

from expert.condensed_qp import condense, solve_box_qp
from expert.mpc import MPCConfig, MPCProblem


def _clarabel(H, g, E, e, lower, upper):
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(len(g))
    prog.AddQuadraticCost(H, g, x, is_convex=True)
    if len(e):
        prog.AddLinearEqualityConstraint(E, e, x)
    prog.AddBoundingBoxConstraint(lower, upper, x)
    res = ClarabelSolver().Solve(prog)
    assert res.is_success()
    return res.GetSolution(x)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_qp_matches_clarabel_with_many_active_bounds(seed):
    rng = np.random.default_rng(seed)
    n, m = 40, 4
    M = rng.normal(size=(n, n))
    H = M @ M.T / n + 1e-3 * np.eye(n)
    g = 5 * rng.normal(size=n)
    E = rng.normal(size=(m, n))
    e = rng.normal(size=m) * 0.1
    lower, upper = -np.ones(n), np.ones(n)
    res = solve_box_qp(H, g, E, e, lower, upper)
    x_ref = _clarabel(H, g, E, e, lower, upper)
    assert res.ok
    assert np.sum(np.isclose(np.abs(x_ref), 1.0, atol=1e-5)) >= 5  # bounds matter here
    np.testing.assert_allclose(res.x, x_ref, atol=1e-5)  # Clarabel's own accuracy (~3e-6 here)
    np.testing.assert_allclose(E @ res.x, e, atol=1e-9)
    cost = lambda x: 0.5 * x @ H @ x + g @ x  # noqa: E731
    assert cost(res.x) <= cost(np.clip(x_ref, lower, upper)) + 1e-9  # at least as good as Clarabel's point
    assert np.all(res.x >= lower - 1e-12) and np.all(res.x <= upper + 1e-12)


def test_box_qp_refuses_infinite_or_empty_bounds():
    H, g, E = np.eye(2), np.ones(2), np.zeros((0, 2))
    with pytest.raises(ValueError, match="finite bounds"):
        solve_box_qp(H, g, E, np.zeros(0), np.array([-np.inf, -1.0]), np.ones(2))
    with pytest.raises(ValueError, match="lower < upper"):
        solve_box_qp(H, g, E, np.zeros(0), np.ones(2), np.ones(2))


def test_condensing_gives_the_solution_of_the_full_equality_qp():
    """Without active bounds the condensed QP's step is the full KKT system's solution (exact
    linear algebra, to round-off), and the multipliers its defect multipliers."""
    rng = np.random.default_rng(4)
    nk, nz = 6, 9
    n = nk + nz
    elim = np.arange(nk, n)[rng.permutation(nz)]  # any order: the block is triangular in that order
    C = np.zeros((nz, n))
    C[:, elim] = np.tril(rng.normal(size=(nz, nz)), -1) + np.diag(rng.uniform(1, 2, nz))
    C[:, :nk] = rng.normal(size=(nz, nk))
    c = rng.normal(size=nz)
    M = rng.normal(size=(n, n))
    H = M @ M.T + np.eye(n)
    g = rng.normal(size=n)
    A = np.zeros((1, n))
    A[0, :nk] = 1.0
    K = np.block([[H, C.T, A.T], [C, np.zeros((nz, nz + 1))], [A, np.zeros((1, nz + 1))]])
    sol = np.linalg.solve(K, -np.concatenate([g, c, [0.0]]))
    qp = condense(H, g, C, c, elim)
    d, lam, status = qp.solve(A[:, qp.kept], np.zeros(1), -1e3 * np.ones(nk), 1e3 * np.ones(nk))
    assert status == "ok"
    np.testing.assert_allclose(d, sol[:n], atol=1e-8)
    np.testing.assert_allclose(lam, sol[n:n + nz], atol=1e-8)


def _block_structured_qp(rng, n_blocks: int = 3, nk: int = 5):
    """A QP with the MPC's structure: the eliminated variables in blocks of 15 (block-diagonal
    Hessian, no coupling to the kept ones), a unit lower-triangular defect block, a parameter."""
    from expert.condensed_qp import BLOCK

    nz = n_blocks * BLOCK
    n = nk + nz
    elim = np.arange(nk, n)
    C = np.zeros((nz, n))
    C[:, elim] = 0.1 * np.tril(rng.normal(size=(nz, nz)), -1) + np.eye(nz)
    C[:, :nk] = rng.normal(size=(nz, nk))
    H = np.zeros((n, n))
    H[:nk, :nk] = np.diag(rng.uniform(0.1, 1.0, nk))
    for j in range(n_blocks):
        M = rng.normal(size=(BLOCK, BLOCK))
        i = nk + BLOCK * j + np.arange(BLOCK)
        H[np.ix_(i, i)] = M @ M.T + 1e-3 * np.eye(BLOCK)
    return H, C, elim, rng.normal(size=(nz, 2))


def test_condensing_by_blocks_and_with_a_kept_jacobian_equals_the_dense_formulas():
    """The block path (the Gauss-Newton model's structure) gives the dense formulas' Hessian and
    gradients; a chord condensing (``same_defect_jacobian``) with new defects, Hessian and gradient
    equals condensing afresh; and both give the full KKT system's step."""
    rng = np.random.default_rng(7)
    H, C, elim, C_p = _block_structured_qp(rng)
    n, nk = len(H), len(H) - len(elim)
    kept = np.arange(nk)
    c, g = rng.normal(size=len(elim)), rng.normal(size=n)
    qp = condense(H, g, C, c, elim, C_param=C_p)
    B = -np.linalg.solve(C[:, elim], C[:, kept])
    a = -np.linalg.solve(C[:, elim], c)
    H_zz = H[np.ix_(elim, elim)]
    np.testing.assert_allclose(qp.H, H[:nk, :nk] + B.T @ H_zz @ B, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp.g, g[kept] + B.T @ (H_zz @ a + g[elim]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp.g_param, B.T @ H_zz @ (-np.linalg.solve(C[:, elim], C_p)), rtol=1e-10, atol=1e-12)
    H2, _, _, _ = _block_structured_qp(np.random.default_rng(8))
    c2, g2 = rng.normal(size=len(elim)), rng.normal(size=n)
    fresh = condense(H2, g2, C, c2, elim, C_param=C_p)
    chord = condense(H2, g2, C, c2, elim, C_param=C_p, same_defect_jacobian=qp)
    for name in ("H", "g", "g_param", "a", "a_param", "B"):
        np.testing.assert_allclose(getattr(chord, name), getattr(fresh, name), rtol=1e-12, atol=1e-12)
    K = np.block([[H2, C.T], [C, np.zeros((len(elim), len(elim)))]])
    p = np.array([0.3, -0.2])
    sol = np.linalg.solve(K, -np.concatenate([g2, c2 + C_p @ p]))
    d, lam, status = chord.solve(np.zeros((0, nk)), np.zeros(0), -1e3 * np.ones(nk), 1e3 * np.ones(nk), param=p)
    assert status == "ok"
    np.testing.assert_allclose(d, sol[:n], atol=1e-8)
    np.testing.assert_allclose(lam, sol[n:], atol=1e-8)


def test_box_qp_converges_with_a_badly_scaled_hessian():
    """Gauss-Newton weights ``w / ||r||`` at nearly zero node residuals make Hessian entries of
    1e10-1e14 (the real-time iteration near the orbit): the round-off of ``H x`` is then far above
    1e-10 of ``|g|``, and a tolerance relative to ``|g|`` alone never converged (the iteration
    limit, for this QP too). The solution against the KKT system's (no active bound)."""
    rng = np.random.default_rng(3)
    n, m = 30, 2
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    H = Q @ np.diag(np.logspace(0, 10, n)) @ Q.T
    H = 0.5 * (H + H.T)
    g = rng.normal(size=n)
    E = rng.normal(size=(m, n))
    e = np.zeros(m)
    res = solve_box_qp(H, g, E, e, -1e3 * np.ones(n), 1e3 * np.ones(n))
    K = np.block([[H, E.T], [E, np.zeros((m, m))]])
    x = np.linalg.solve(K, np.concatenate([-g, e]))[:n]
    assert res.ok, res.status
    assert np.max(np.abs(x)) < 1e3  # no bound active
    objective = lambda z: 0.5 * z @ H @ z + g @ z  # noqa: E731
    assert objective(res.x) == pytest.approx(objective(x), rel=1e-7)  # cond(H) = 1e10
    np.testing.assert_allclose(E @ res.x, e, atol=1e-12)
    np.testing.assert_allclose(res.x, x, atol=1e-5 * np.max(np.abs(x)))


def test_condense_refuses_a_non_triangular_block():
    C = np.ones((2, 3))
    with pytest.raises(ValueError, match="lower-triangular"):
        condense(np.eye(3), np.zeros(3), C, np.zeros(2), np.array([1, 2]))


def test_condensed_mpc_step_equals_the_sparse_clarabel_step(reference_orbit):
    """At a real MPC linearisation (trust region active): the same step and the same |multipliers|
    as Clarabel on all 420 variables, to the solvers' tolerance."""
    from pydrake.solvers import ClarabelSolver

    from expert import sqp
    from expert.mpc_dataset import sample_initial_conditions

    p = MPCProblem(reference_orbit, MPCConfig())
    X0 = sample_initial_conditions(reference_orbit, 2, 2026)[1]
    v = p.rollout_guess(X0, np.zeros(120))
    prob = p.sqp_problem(X0, 0.0)
    lin = sqp._Linearisation(*prob.defects(v), fresh=True)
    _, g = prob.objective(v)
    reg = np.full(len(v), 1e-8)
    reg[:120] = 1.0
    H = prob.objective_hessian(v) + np.diag(reg)
    d1, l1, _ = sqp._solve_qp(prob, H, g, lin, v, 2.0, ClarabelSolver(), "sparse")
    d2, l2, status = sqp._solve_qp(prob, H, g, lin, v, 2.0, ClarabelSolver(), "condensed")
    assert status == "ok"
    assert np.max(np.abs(d2[:120])) == pytest.approx(2.0, abs=1e-6)  # the trust region is active
    np.testing.assert_allclose(d2, d1, atol=1e-5 * np.max(np.abs(d1)))
    np.testing.assert_allclose(np.abs(l2), np.abs(l1), atol=1e-5 * np.max(np.abs(l1)))


def test_mpc_settings_of_the_qp_and_the_mode(reference_orbit):
    assert "sqp_qp" not in MPCConfig().to_dict() and "mode" not in MPCConfig().to_dict()
    assert MPCConfig(sqp_qp="condensed").to_dict()["sqp_qp"] == "condensed"
    d = MPCConfig(mode="rti").to_dict()
    assert d["mode"] == "rti" and d["rti_fd_scheme"] == "tangent" and d["rti_preparation_iterations"] == 2
    assert MPCConfig(**d) == MPCConfig(mode="rti")
    assert d["rti_jacobian_every"] == 4
    assert "rti_preparation_iterations" not in MPCConfig().to_dict() and "rti_jacobian_every" not in MPCConfig().to_dict()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="rti_preparation_iterations"):
            MPCConfig(mode="rti", rti_preparation_iterations=bad)
    with pytest.raises(ValueError, match="rti_jacobian_every"):
        MPCConfig(mode="rti", rti_jacobian_every=0)
    with pytest.raises(ValueError, match="QP method"):
        MPCConfig(sqp_qp="dense")
    with pytest.raises(ValueError, match="mode"):
        MPCConfig(mode="fast")
    with pytest.raises(ValueError, match="RTI difference scheme"):
        MPCConfig(mode="rti", rti_fd_scheme="backward")
    from expert.expert_policy import ExpertPolicy
    from expert.mpc_dataset import generate_dataset

    with pytest.raises(ValueError, match="converged"):
        ExpertPolicy(orbit=reference_orbit, config=MPCConfig(mode="rti"))
    with pytest.raises(ValueError, match="converged labels"):
        generate_dataset(orbit=reference_orbit, n_ics=1, seed=0, out="/nonexistent/never-written",
                         config=MPCConfig(mode="rti"))
