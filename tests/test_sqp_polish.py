"""The SQP's polish phase (chord steps with fresh defects once the objective has settled): its
fixed point against an independent solver (SciPy's SLSQP) on a small NLP, fewer Jacobians than the
plain path, and the MPC settings that switch it on."""
from __future__ import annotations

import numpy as np
import pytest

from expert.mpc import MPCConfig
from expert.sqp import SQPOptions, SQPProblem, solve_sqp

A_POINT = np.array([2.0, 1.0, 0.3, -0.4])


def _defects(v):
    c = np.array([v[0] ** 2 + v[1] ** 2 - 1.0, v[2] - v[0] * v[1] - 0.5 * np.sin(v[3])])
    C = np.array([[2 * v[0], 2 * v[1], 0.0, 0.0], [-v[1], -v[0], 1.0, -0.5 * np.cos(v[3])]])
    return c, C


def _problem(counter):
    def defects(v):
        counter[0] += 1
        return _defects(v)

    return SQPProblem(defects=defects, defects_at=lambda V: np.array([_defects(v)[0] for v in V]),
                      objective=lambda v: (0.5 * float(np.sum((v - A_POINT) ** 2)), v - A_POINT),
                      objective_hessian=lambda v: np.eye(4), equalities=np.zeros((0, 4)),
                      lower=np.full(4, -np.inf), upper=np.full(4, np.inf), damped=slice(0, 2))


def _options(polish):
    return SQPOptions(iterations_limit=60, feasibility_tolerance=1e-10, step_tolerance=1e-12, cost_tolerance=1e-13,
                      initial_damping=1e-3, trust_radius=2.0, chord_step=0.0, polish_cost_change=polish,
                      polish_defect=1e-1)


def test_polish_phase_reaches_the_constrained_optimum_with_fewer_jacobians():
    from scipy.optimize import minimize

    ref = minimize(lambda v: 0.5 * np.sum((v - A_POINT) ** 2), np.array([0.5, 0.5, 0.0, 0.0]), method="SLSQP",
                   jac=lambda v: v - A_POINT, constraints=[{"type": "eq", "fun": lambda v: _defects(v)[0],
                                                            "jac": lambda v: _defects(v)[1]}],
                   options={"ftol": 1e-14, "maxiter": 200})
    assert ref.success
    guess = np.array([0.5, 0.5, 0.0, 0.0])
    plain_count, polish_count = [0], [0]
    plain = solve_sqp(_problem(plain_count), guess, _options(0.0))
    polished = solve_sqp(_problem(polish_count), guess, _options(1e-2))
    assert plain.ok and polished.ok
    for res in (plain, polished):
        assert np.max(np.abs(_defects(res.x)[0])) <= 1e-10
    np.testing.assert_allclose(plain.x, ref.x, atol=1e-6)
    # The polish phase's fixed point solves the KKT system with an older Jacobian: feasible to the
    # tolerance, the objective settled to the polish threshold's order, near the optimum.
    J_ref = 0.5 * np.sum((ref.x - A_POINT) ** 2)
    assert abs(0.5 * np.sum((polished.x - A_POINT) ** 2) - J_ref) <= 1e-3 * J_ref
    np.testing.assert_allclose(polished.x, ref.x, atol=2e-2)
    assert polish_count[0] < plain_count[0]


def test_polish_settings_are_written_only_when_on_and_bad_ones_refused():
    d = MPCConfig().to_dict()
    assert "sqp_polish_cost_change" not in d and "sqp_polish_qp" not in d
    assert MPCConfig().sqp_options().polish_cost_change == 0.0
    on = MPCConfig(sqp_polish_cost_change=5e-3)
    d = on.to_dict()
    assert d["sqp_polish_cost_change"] == 5e-3 and d["sqp_polish_qp"] == "condensed"
    assert MPCConfig(**d) == on
    assert on.sqp_options().polish_cost_change == 5e-3 and on.sqp_options().polish_qp_method == "condensed"
    for bad in (-1e-3, np.nan, np.inf):
        with pytest.raises(ValueError, match="sqp_polish_cost_change"):
            MPCConfig(sqp_polish_cost_change=bad)
    with pytest.raises(ValueError, match="sqp_polish_qp"):
        MPCConfig(sqp_polish_qp="dense")
    with pytest.raises(ValueError, match="polish_qp_method"):
        SQPOptions(iterations_limit=1, feasibility_tolerance=1e-4, step_tolerance=1e-3, cost_tolerance=1e-4,
                   initial_damping=1e-3, trust_radius=1.0, chord_step=0.0, polish_qp_method="dense")
